"""PI-consensus estimator: equilibrium read-outs, gain normalisation, policies, locality."""

from __future__ import annotations

from dataclasses import fields, replace

import networkx as nx
import numpy as np
import pytest

from swarmlink.datasets import load_a10s
from swarmlink.estimation import (
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    PIConsensus,
    PIConsensusParams,
)
from swarmlink.graph import (
    EdgeList,
    edge_distances,
    fiedler,
    gaussian_weights,
    range_edges,
    weight_width,
)
from swarmlink.runtime.cache import NeighborCache

SPEC_GAINS = {"k1": 6.0, "k2": 1.0, "k3": 3.0, "gamma": 25.0, "kp": 50.0, "ki": 50.0, "h": 0.01}


def run_lossless(est: PIConsensus, edges: EdgeList, weights=None, steps=1000, seed=0):
    state = est.init(np.arange(edges.n_nodes), np.random.default_rng(seed))
    w = np.ones(edges.n_edges) if weights is None else weights
    for _ in range(steps):
        sent = est.outgoing(state)
        state = est.step(state, NeighborValues.from_edges(edges, sent.values[edges.sender], w))
    return state


def a10s_swarm():
    adjs = load_a10s()
    rec, snd, blocks = [], [], []
    offset = 0
    for b, adj in enumerate(adjs):
        e = EdgeList.from_adjacency(adj)
        rec.append(e.receiver + offset)
        snd.append(e.sender + offset)
        blocks.append(np.full(e.n_nodes, b))
        offset += e.n_nodes
    lam2 = np.array([fiedler(EdgeList.from_adjacency(a))[0] for a in adjs])
    return EdgeList(np.concatenate(rec), np.concatenate(snd), offset), np.concatenate(blocks), lam2


def per_graph_median_error(estimate, blocks, lam2):
    rel = np.abs(estimate - lam2[blocks]) / lam2[blocks]
    return np.array([np.median(rel[blocks == b]) for b in range(lam2.size)])


def ladder(weight: float) -> tuple[EdgeList, np.ndarray]:
    edges = EdgeList.from_adjacency(nx.to_numpy_array(nx.grid_2d_graph(2, 6)))
    return edges, np.full(edges.n_edges, weight)


def test_converges_on_a_weighted_ladder_with_exact_fiedler_entries() -> None:
    edges, w = ladder(0.5)
    lam2, v = fiedler(edges, w)
    est = PIConsensus(PIConsensusParams(n_robots=12))
    state = run_lossless(est, edges, w, steps=9000)
    np.testing.assert_allclose(est.lambda2(state), lam2, rtol=1e-4)
    v_hat = est.fiedler_entry(state)
    np.testing.assert_allclose(np.sign(v_hat @ v) * v_hat, v, atol=1e-4)
    sent = est.outgoing(state)
    nb = NeighborValues.from_edges(edges, sent.values[edges.sender], w)
    np.testing.assert_allclose(est.neighbor_fiedler(nb), v_hat[edges.sender])
    # The learned degree bound is the maximum weighted degree.
    np.testing.assert_allclose(state.degree_bound, 3 * 0.5)


@pytest.mark.parametrize(("weight", "stable"), [(0.4, True), (0.5, False)])
def test_raw_spec_gains_need_small_lambda_n(weight, stable) -> None:
    # (h·K_I·μ)² < h·γ + h·K_P·μ ⇔ μ < 2.41 for the SPEC gains: λN = 2.29 vs 2.87.
    edges, w = ladder(weight)
    est = PIConsensus(PIConsensusParams(**SPEC_GAINS, degree_bound=1.0))
    with np.errstate(over="ignore", invalid="ignore"):
        state = run_lossless(est, edges, w, steps=1500)
    assert bool(np.all(np.isfinite(state.x)) and np.abs(state.x).max() < 10) is stable


def test_dense_and_tiny_graphs_are_stable_with_the_defaults() -> None:
    # Mean-loop stability needs γ, k1 > k3; k3/k2 > s·λ2 ≤ 2 (two robots).
    for graph in (
        nx.complete_graph(10),
        nx.complete_bipartite_graph(5, 5),
        nx.complete_graph(2),
        nx.complete_graph(3),
        nx.star_graph(9),
    ):
        edges = EdgeList.from_adjacency(nx.to_numpy_array(graph))
        lam2 = fiedler(edges)[0]
        est = PIConsensus()
        state = run_lossless(est, edges, steps=3000)
        np.testing.assert_allclose(est.lambda2(state), lam2, rtol=1e-3, err_msg=str(graph))


def test_most_a10s_graphs_converge_quickly() -> None:
    # Fast representative of the slow all-graphs test below.
    edges, blocks, lam2 = a10s_swarm()
    est = PIConsensus()
    state = run_lossless(est, edges, steps=6000)
    err = per_graph_median_error(est.lambda2(state), blocks, lam2)
    assert np.median(err) < 1e-3
    assert np.sum(err <= 0.01) >= 40


def test_all_a10s_graphs_within_one_percent_without_loss() -> None:
    # In the default run: the issue asks for every graph (~30 s). Graph 27
    # (λ2 = 0.382, λ3 = 0.509) sits near the λ3 saddle for ~8e4 steps.
    edges, blocks, lam2 = a10s_swarm()
    est = PIConsensus()
    state = run_lossless(est, edges, steps=110_000)
    err = per_graph_median_error(est.lambda2(state), blocks, lam2)
    assert err.max() <= 0.01, f"graphs over 1 %: {np.flatnonzero(err > 0.01)}"


def test_random_geometric_graph_of_100_robots() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 40.0, size=(100, 2))
    edges = range_edges(pos, 16.0)
    weights = gaussian_weights(edge_distances(edges, pos), weight_width(16.0), 16.0)
    lam2, v = fiedler(edges, weights)
    est = PIConsensus(PIConsensusParams(n_robots=100))
    state = run_lossless(est, edges, weights, steps=17_000, seed=1)
    assert np.median(np.abs(est.lambda2(state) - lam2)) / lam2 <= 0.01
    v_hat = est.fiedler_entry(state)
    assert np.max(np.abs(np.sign(v_hat @ v) * v_hat - v)) < 0.05


def star(values: list[list[float]], ages: list[int]) -> NeighborValues:
    m = len(values)
    return NeighborValues(
        receiver=np.zeros(m, dtype=np.int64),
        sender=np.arange(1, m + 1, dtype=np.int64),
        weight=np.array([1.0, 0.5][:m]),
        values=np.asarray(values, dtype=np.float64),
        age=np.asarray(ages, dtype=np.int64),
        n_receivers=1,
    )


@pytest.mark.parametrize("policy", [MissingPolicy.HOLD, MissingPolicy.DROP])
def test_one_euler_step_by_hand(policy) -> None:
    p = PIConsensusParams(
        k1=2, k2=3, k3=4, gamma=5, kp=6, ki=7, h=0.01, degree_bound=2.0, policy=policy
    )
    est = PIConsensus(p)
    state = est.init(np.array([0]), np.random.default_rng(0))
    state = replace(state, x=np.array([0.5]), y=np.array([[0.1, 0.3]]), w=np.array([[0.2, -0.1]]))
    nb_vals = [[0.2, 0.0, 0.25, 0.1, 0.0, 2.0], [-0.4, 0.3, 0.5, -0.2, 0.3, 2.0]]
    new = est.step(state, star(nb_vals, [0, 3]))
    a = np.array([1.0, 0.5 if policy is MissingPolicy.HOLD else 0.0])
    nb = np.array(nb_vals)
    own = np.array([0.5, 0.1, 0.3, 0.2, -0.1])
    lap = (a[:, None] * (own - nb[:, :5])).sum(0) / 2.0
    x, y1, y2, w1, w2 = own
    dx = -2 * y1 - 3 * lap[0] - 4 * (y2 - 1) * x
    dy1 = 5 * (x - y1) - 6 * lap[1] + 7 * lap[3]
    dy2 = 5 * (x * x - y2) - 6 * lap[2] + 7 * lap[4]
    np.testing.assert_allclose(new.x, [x + 0.01 * dx])
    np.testing.assert_allclose(new.y, [[y1 + 0.01 * dy1, y2 + 0.01 * dy2]])
    np.testing.assert_allclose(new.w, [[w1 - 0.01 * 7 * lap[1], w2 - 0.01 * 7 * lap[2]]])
    assert est.lambda2(new)[0] == pytest.approx((4 / 3) * 2.0 * (1 - new.y[0, 1]))


def test_learned_degree_bound_is_a_max_consensus() -> None:
    est = PIConsensus()
    state = est.init(np.array([0]), np.random.default_rng(0))
    vals = np.zeros((2, 6))
    vals[:, 5] = [4.0, 1.0]
    new = est.step(state, star(vals.tolist(), [0, 0]))
    assert new.degree_bound[0] == 4.0
    vals[:, 5] = [0.5, 0.5]
    assert est.step(new, star(vals.tolist(), [0, 0])).degree_bound[0] == 4.0


def test_stepping_the_swarm_equals_stepping_each_robot_on_its_star() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[7])
    n = edges.n_nodes
    est = PIConsensus(PIConsensusParams(policy=MissingPolicy.DROP))
    rng = np.random.default_rng(3)
    swarm = est.init(np.arange(n), np.random.default_rng(5))
    robots = [est.init(np.array([i]), np.random.default_rng(5)) for i in range(n)]
    cache = NeighborCache.empty(est.message_width)
    caches = [NeighborCache.empty(est.message_width) for _ in range(n)]
    for t in range(30):
        ok = rng.random(edges.n_edges) >= 0.3
        values = est.outgoing(swarm).values
        np.testing.assert_array_equal(
            values, np.concatenate([est.outgoing(r).values for r in robots])
        )
        r, s = edges.receiver[ok], edges.sender[ok]
        cache = cache.merge(r, s, values[s], t)
        swarm = est.step(swarm, cache.view_edges(t, edges, max_age_steps=20), None)
        for i in range(n):
            got = r == i
            caches[i] = caches[i].merge(np.zeros(got.sum(), np.int64), s[got], values[s[got]], t)
            sl = edges.star_slice(i)
            view = caches[i].view(
                t,
                np.zeros(sl.stop - sl.start, np.int64),
                edges.sender[sl],
                n_receivers=1,
                max_age_steps=20,
            )
            robots[i] = est.step(robots[i], view, FloodRecords.empty(1))
    for i, robot in enumerate(robots):
        for f in fields(robot):
            np.testing.assert_array_equal(getattr(robot, f.name), getattr(swarm, f.name)[[i]])


def test_deterministic_for_a_seed() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[0])
    est = PIConsensus()
    a = run_lossless(est, edges, steps=50, seed=1)
    b = run_lossless(est, edges, steps=50, seed=1)
    c = run_lossless(est, edges, steps=50, seed=2)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)
    assert not np.array_equal(a.x, c.x)


def test_bad_parameters_and_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="h must be"):
        PIConsensusParams(h=0.0)
    with pytest.raises(ValueError, match="degree_bound"):
        PIConsensusParams(degree_bound=-1.0)
    with pytest.raises(ValueError, match="n_robots"):
        PIConsensusParams(n_robots=0)
    est = PIConsensus()
    state = est.init(np.array([0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="n_robots"):
        est.fiedler_entry(state)
    with pytest.raises(ValueError, match="floats"):
        est.step(state, star([[0.0, 0.0]], [0]))
    with pytest.raises(ValueError, match="unique"):
        est.init(np.array([2, 2]), np.random.default_rng(0))
