"""PI-consensus estimator: equilibrium read-outs, gain normalisation, policies, locality,
and the on-board swarm-size estimate N̂ (extrema propagation) with its validity flag."""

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
from swarmlink.estimation.pi_consensus import (
    MSG_COUNT,
    MSG_N_ESTIMATE,
    pack_minima,
    truncate_minimum,
    unpack_minima,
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


def run_lossless(est: PIConsensus, edges: EdgeList, weights=None, steps=1000, seed=0, state=None):
    if state is None:
        state = est.init(np.arange(edges.n_nodes), np.random.default_rng(seed))
    w = np.ones(edges.n_edges) if weights is None else weights
    for _ in range(steps):
        sent = est.outgoing(state)
        state = est.step(state, NeighborValues.from_edges(edges, sent.values[edges.sender], w))
    return state


def run_lossy(est: PIConsensus, edges: EdgeList, loss: float, steps: int, seed=0):
    """Bernoulli loss per link and step; receivers hold values up to 20 steps (HOLD)."""
    state = est.init(np.arange(edges.n_nodes), np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    cache = NeighborCache.empty(est.message_width)
    for t in range(steps):
        ok = rng.random(edges.n_edges) >= loss
        r, s = edges.receiver[ok], edges.sender[ok]
        cache = cache.merge(r, s, est.outgoing(state).values[s], t)
        state = est.step(state, cache.view_edges(t, edges, max_age_steps=20))
    return state


def global_count(state, blocks=None):
    """(n,) N̂ from the minima over each robot's whole graph: what extrema propagation
    converges to (computed from the robots' own samples, never from N)."""
    blocks = np.zeros(state.n_local, dtype=np.int64) if blocks is None else blocks
    k = state.samples.shape[1]
    out = np.empty(state.n_local)
    for b in np.unique(blocks):
        mins = state.samples[blocks == b].min(axis=0)
        out[blocks == b] = max(1.0, (k - 1) / mins.astype(np.float64).sum())
    return out


def global_minima(state, blocks):
    return np.stack([state.samples[blocks == b].min(axis=0) for b in blocks])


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
    # N is learned on board: v̂ = x/sqrt(N̂·y2) is the Fiedler vector scaled by
    # sqrt(N/N̂), the same factor at every robot (they all hold the same N̂).
    edges, w = ladder(0.5)
    lam2, v = fiedler(edges, w)
    est = PIConsensus()
    state = run_lossless(est, edges, w, steps=9000)  # 22 epochs of 400 steps
    np.testing.assert_allclose(est.lambda2(state), lam2, rtol=1e-4)
    n_hat = est.n_robots_estimate(state)
    np.testing.assert_array_equal(n_hat, global_count(state))
    v_hat = est.fiedler_entry(state)
    norm = np.linalg.norm(v_hat)
    np.testing.assert_allclose(np.sign(v_hat @ v) * v_hat / norm, v, atol=1e-4)
    assert norm**2 * n_hat[0] == pytest.approx(edges.n_nodes, rel=1e-4)
    sent = est.outgoing(state)
    nb = NeighborValues.from_edges(edges, sent.values[edges.sender], w)
    np.testing.assert_allclose(est.neighbor_fiedler(nb), v_hat[edges.sender])
    # The learned degree bound is the maximum weighted degree.
    np.testing.assert_allclose(state.degree_bound, 3 * 0.5)
    assert est.valid(state).all()
    # Heavier links move λ2 (and D): the estimate is unsettled while it follows.
    moved = run_lossless(est, edges, 2 * w, steps=50, state=state)
    assert not est.valid(moved).any()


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
        # λ̂2 only: N̂ does not feed back, so the override skips the on-board count.
        est = PIConsensus(PIConsensusParams(n_robots=edges.n_nodes))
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
    # (λ2 = 0.382, λ3 = 0.509) sits near the λ3 saddle for ~8e4 steps. N̂ does not
    # feed back into λ̂2, so the n_robots override (which skips the on-board count)
    # keeps this long run at its old cost; the quick test above runs the count.
    edges, blocks, lam2 = a10s_swarm()
    est = PIConsensus(PIConsensusParams(n_robots=10))
    state = run_lossless(est, edges, steps=110_000)
    err = per_graph_median_error(est.lambda2(state), blocks, lam2)
    assert err.max() <= 0.01, f"graphs over 1 %: {np.flatnonzero(err > 0.01)}"


def test_random_geometric_graph_of_100_robots() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 40.0, size=(100, 2))
    edges = range_edges(pos, 16.0)
    weights = gaussian_weights(edge_distances(edges, pos), weight_width(16.0), 16.0)
    lam2, v = fiedler(edges, weights)
    est = PIConsensus()
    state = run_lossless(est, edges, weights, steps=17_000, seed=1)
    assert np.median(np.abs(est.lambda2(state) - lam2)) / lam2 <= 0.01
    n_hat = est.n_robots_estimate(state)
    np.testing.assert_array_equal(n_hat, global_count(state))
    # One draw of N̂ (relative std 1/sqrt(K − 2) = 27 %): within 2 std of N here.
    assert abs(n_hat[0] / 100 - 1) <= 0.54
    v_hat = est.fiedler_entry(state)
    norm = np.linalg.norm(v_hat)
    assert np.max(np.abs(np.sign(v_hat @ v) * v_hat / norm - v)) < 0.05
    assert norm**2 * n_hat[0] == pytest.approx(100, rel=0.02)
    assert est.valid(state).mean() >= 0.9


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
    # N̂ columns are read only by neighbor_fiedler; packed minima of 0 carry nothing.
    nb_vals = [
        [0.2, 0.0, 0.25, 0.1, 0.0, 2.0, 9.0, 0.0],
        [-0.4, 0.3, 0.5, -0.2, 0.3, 2.0, 9.0, 0.0],
    ]
    new = est.step(state, star(nb_vals, [0, 3]))
    np.testing.assert_array_equal(new.minima, state.minima)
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
    vals = np.zeros((2, est.message_width))
    vals[:, 5] = [4.0, 1.0]
    new = est.step(state, star(vals.tolist(), [0, 0]))
    assert new.degree_bound[0] == 4.0
    vals[:, 5] = [0.5, 0.5]
    assert est.step(new, star(vals.tolist(), [0, 0])).degree_bound[0] == 4.0


def test_stepping_the_swarm_equals_stepping_each_robot_on_its_star() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[7])
    n = edges.n_nodes
    # Short epochs so the 30 steps cover restarts and matured N̂ too.
    params = PIConsensusParams(policy=MissingPolicy.DROP, epoch_steps=12, epoch_mature_steps=6)
    est = PIConsensus(params)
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
    with pytest.raises(ValueError, match="count_samples"):
        PIConsensusParams(count_samples=65)
    with pytest.raises(ValueError, match="count_per_message"):
        PIConsensusParams(count_samples=8, count_per_message=9)
    with pytest.raises(ValueError, match="epoch_mature_steps"):
        PIConsensusParams(epoch_steps=10, epoch_mature_steps=10)
    est = PIConsensus()
    state = est.init(np.array([0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="floats"):
        est.step(state, star([[0.0, 0.0]], [0]))
    with pytest.raises(ValueError, match="unique"):
        est.init(np.array([2, 2]), np.random.default_rng(0))


# ----------------------------------------------------------------- swarm size on board


def test_message_layout_and_width() -> None:
    # [x, y1, y2, w1, w2, D, N̂, packed minimum × c]: 8 floats by default, the most a
    # 190-byte Buzz packet carries as a float table beside a 2-hop chunk.
    assert PIConsensus().message_width == 8
    est = PIConsensus(PIConsensusParams(count_per_message=4))
    assert est.message_width == 11
    state = est.init(np.arange(3), np.random.default_rng(0))
    values = est.outgoing(state).values
    assert values.shape == (3, 11)
    np.testing.assert_array_equal(values[:, MSG_N_ESTIMATE], est.n_robots_estimate(state))
    minimum, slot, epoch, ok = unpack_minima(values[:, MSG_COUNT:], 16)
    assert ok.all() and np.all(epoch == 0)
    np.testing.assert_array_equal(minimum, np.take_along_axis(state.minima, slot, 1))
    # Staggered start: robot i sends samples (4i) mod 16, … first.
    np.testing.assert_array_equal(slot[:, 0], [0, 4, 8])


def test_packed_minima_survive_float32_and_reject_garbage() -> None:
    rng = np.random.default_rng(0)
    minima = truncate_minimum(rng.exponential(size=200) / 1000)
    slot = rng.integers(0, 64, size=200)
    epoch = rng.integers(0, 50, size=200)
    packed = pack_minima(minima, slot, epoch)
    np.testing.assert_array_equal(packed.astype(np.float32).astype(np.float64), packed)
    got, got_slot, got_epoch, ok = unpack_minima(packed, 64)
    assert ok.all()
    np.testing.assert_array_equal(got, minima)
    np.testing.assert_array_equal(got_slot, slot)
    np.testing.assert_array_equal(got_epoch, epoch % 4)
    # Truncation only clears the 8 tag bits: relative change below 2^-15.
    raw = rng.exponential(size=100)
    assert np.all(np.abs(truncate_minimum(raw) / raw - 1) < 2.0**-15)
    bad = np.array([0.0, -1.0, np.nan, np.inf, 1e-40, 1e40])
    assert not unpack_minima(bad, 64)[3].any()
    assert not unpack_minima(pack_minima(minima[:1], np.array([20]), 0), 16)[3].any()


def test_a_robot_alone_draws_its_swarm_samples() -> None:
    est = PIConsensus()
    swarm = est.init(np.arange(20), np.random.default_rng(4))
    alone = est.init(np.array([13]), np.random.default_rng(4))
    np.testing.assert_array_equal(alone.samples, swarm.samples[[13]])
    np.testing.assert_array_equal(alone.x, swarm.x[[13]])
    assert np.all(swarm.samples > 0)
    # The samples are Exp(1): mean 1, and the 20 robots' draws are not all alike.
    assert swarm.samples.mean() == pytest.approx(1.0, abs=0.15)
    assert np.unique(swarm.samples).size == swarm.samples.size


def test_swarm_size_on_the_a10s_graphs() -> None:
    # 50 graphs of N = 10 with independent draws. After 250 steps (the first epoch has
    # matured at step 200) every robot holds its graph's global minima, hence its
    # graph's extrema estimate; over the graphs N̂/N has mean 1 and std 1/sqrt(K − 2).
    edges, blocks, _ = a10s_swarm()
    est = PIConsensus()
    state = run_lossless(est, edges, steps=250)
    np.testing.assert_array_equal(state.minima, global_minima(state, blocks))
    n_hat = est.n_robots_estimate(state)
    np.testing.assert_array_equal(n_hat, global_count(state, blocks))
    first = np.searchsorted(blocks, np.arange(50))
    ratio = n_hat[first] / np.bincount(blocks)
    assert ratio.mean() == pytest.approx(1.0, abs=0.12)
    assert 0.17 <= ratio.std() <= 0.37
    assert np.mean(np.abs(ratio - 1) <= 0.5) >= 0.85
    assert state.n_mature.all()


def test_swarm_size_under_thirty_percent_loss() -> None:
    # HOLD, 30 % Bernoulli loss: the slowest A10s graph needs ~125 steps (module docs),
    # within the first epoch's 200 steps to maturity.
    edges, blocks, _ = a10s_swarm()
    est = PIConsensus()
    state = run_lossy(est, edges, 0.3, steps=200)
    np.testing.assert_array_equal(state.minima, global_minima(state, blocks))
    np.testing.assert_array_equal(est.n_robots_estimate(state), global_count(state, blocks))


def test_valid_is_false_at_the_start_and_true_after_convergence() -> None:
    edges = EdgeList.from_adjacency(nx.to_numpy_array(nx.cycle_graph(6)))
    lam2 = fiedler(edges)[0]
    est = PIConsensus()
    state = est.init(np.arange(6), np.random.default_rng(0))
    assert not est.valid(state).any()
    early = run_lossless(est, edges, steps=150, state=state)
    assert not early.n_mature.any() and not est.valid(early).any()
    # N̂ before maturity: the running estimate (already complete on a 6-cycle).
    np.testing.assert_array_equal(est.n_robots_estimate(early), global_count(early))
    # Settled: λ̂2 moved < 1 % over the window 400..600 and since (W = 200).
    late = run_lossless(est, edges, steps=650, state=early)
    np.testing.assert_allclose(est.lambda2(late), lam2, rtol=1e-3)
    assert est.valid(late).all()


def test_failed_robots_leave_the_count_at_the_next_matured_epoch() -> None:
    # 20 robots on a 4 × 5 grid; robots 10..19 (the last two rows) fail at step 100.
    # Epochs of 60 steps maturing after 30: the old N̂ is kept until step 150, the
    # survivors' N̂ holds from then on.
    grid = nx.convert_node_labels_to_integers(nx.grid_2d_graph(4, 5))
    edges = EdgeList.from_adjacency(nx.to_numpy_array(grid))
    est = PIConsensus(PIConsensusParams(epoch_steps=60, epoch_mature_steps=30))
    state = run_lossless(est, edges, steps=100)
    before = global_count(state)
    np.testing.assert_array_equal(est.n_robots_estimate(state), before)
    alive = np.arange(20) < 10
    survivors = EdgeList.from_adjacency(nx.to_numpy_array(grid.subgraph(range(10))))
    state10 = type(state)(
        **{name: getattr(state, name)[alive] for name in state.__dataclass_fields__}
    )
    after = global_count(state10)
    assert after[0] < before[0]
    mid = run_lossless(est, survivors, steps=49, state=state10)  # up to step 149
    np.testing.assert_array_equal(est.n_robots_estimate(mid), before[:10])
    end = run_lossless(est, survivors, steps=30, state=mid)  # step 179
    np.testing.assert_array_equal(est.n_robots_estimate(end), after)


def test_a_robot_one_epoch_behind_catches_up() -> None:
    # Robot 0 restarted its counters (epoch 0) while the others are in epoch 1: it
    # jumps to their epoch and then holds the same minima as they do.
    edges = EdgeList.from_adjacency(nx.to_numpy_array(nx.path_graph(5)))
    est = PIConsensus(PIConsensusParams(epoch_steps=40, epoch_mature_steps=20))
    state = run_lossless(est, edges, steps=50)
    assert np.all(state.epoch == 1)
    behind = replace(
        state,
        epoch=np.array([0, 1, 1, 1, 1]),
        phase=np.array([3, *state.phase[1:]]),
        minima=np.vstack([state.samples[:1], state.minima[1:]]),
    )
    after = run_lossless(est, edges, steps=1, state=behind)
    assert after.epoch[0] == 1 and after.phase[0] == 0
    later = run_lossless(est, edges, steps=25, state=after)
    np.testing.assert_array_equal(later.minima, global_minima(later, np.zeros(5, np.int64)))


def test_a_malformed_count_slot_is_ignored_not_an_index_error() -> None:
    """A packed minimum whose slot field is ≥ K (no pack_minima makes one) is dropped,
    for the last robot too (its row index would point past the table)."""
    est = PIConsensus()
    pair = est.init(np.arange(2), np.random.default_rng(1))
    msg = est.outgoing(pair).values[[1]]
    bad, dropped = msg.copy(), msg.copy()
    bits = bad[:, MSG_COUNT:].astype(np.float32).view(np.uint32)
    bits = (bits & ~np.uint32(63)) | np.uint32(63)
    bad[:, MSG_COUNT:] = bits.view(np.float32).astype(np.float64)
    dropped[:, MSG_COUNT:] = np.nan
    assert est.params.count_samples < 64
    out = []
    for values in (bad, dropped):
        robot = est.init(np.array([0]), np.random.default_rng(2))
        cache = NeighborCache.empty(est.message_width).merge([0], [1], values, 0)
        view = cache.view(0, [0], [1], n_receivers=1, max_age_steps=20)
        out.append(est.step(robot, view, None))
    np.testing.assert_array_equal(out[0].minima, out[1].minima)
    np.testing.assert_array_equal(out[0].n_running, out[1].n_running)
