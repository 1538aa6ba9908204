"""Power iteration with flooded mean correction: accuracy, flood, policies, locality."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from swarmlink.datasets import load_a10s
from swarmlink.estimation import (
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    PowerIteration,
    PowerIterationParams,
    PowerReadout,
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


def block_diagonal(adjacencies: list[np.ndarray]) -> tuple[EdgeList, np.ndarray, list[slice]]:
    """All graphs as one swarm; returns edges, block index per robot, robot slices."""
    rec, snd, blocks, slices = [], [], [], []
    offset = 0
    for b, adj in enumerate(adjacencies):
        e = EdgeList.from_adjacency(adj)
        rec.append(e.receiver + offset)
        snd.append(e.sender + offset)
        blocks.append(np.full(e.n_nodes, b))
        slices.append(slice(offset, offset + e.n_nodes))
        offset += e.n_nodes
    edges = EdgeList(np.concatenate(rec), np.concatenate(snd), offset)
    return edges, np.concatenate(blocks), slices


def run(estimator, edges, weights=None, steps=100, seed=0, drop_prob=0.0, loss_seed=1):
    """Swarm loop: broadcast, per-link loss, NeighborCache (hold view), step."""
    weights = np.ones(edges.n_edges) if weights is None else weights
    state = estimator.init(np.arange(edges.n_nodes), np.random.default_rng(seed))
    cache = NeighborCache.empty(estimator.message_width)
    loss = np.random.default_rng(loss_seed)
    for t in range(steps):
        sent = estimator.outgoing(state)
        ok = loss.random(edges.n_edges) >= drop_prob
        r, s = edges.receiver[ok], edges.sender[ok]
        cache = cache.merge(r, s, sent.values[s], t)
        view = cache.view_edges(t, edges, weights, max_age_steps=estimator.params.max_age_steps)
        state = estimator.step(state, view, sent.records.deliver(r, s))
    return state


def median_rel_error(estimate, blocks, lambda2):
    rel = np.abs(estimate - lambda2[blocks]) / lambda2[blocks]
    return np.array([np.median(rel[blocks == b]) for b in range(lambda2.size)])


@pytest.fixture(scope="module")
def a10s():
    adjs = load_a10s()
    edges, blocks, slices = block_diagonal(adjs)
    oracle = [fiedler(EdgeList.from_adjacency(a)) for a in adjs]
    return edges, blocks, slices, np.array([o[0] for o in oracle]), [o[1] for o in oracle]


@pytest.fixture(scope="module")
def a10s_run(a10s):
    edges = a10s[0]
    est = PowerIteration()
    return est, run(est, edges, steps=700, seed=3)


def test_all_a10s_graphs_within_one_percent_without_loss(a10s, a10s_run) -> None:
    _, blocks, _, lam2, _ = a10s
    est, state = a10s_run
    err = median_rel_error(est.lambda2(state), blocks, lam2)
    assert err.max() <= 0.01, f"graphs over 1 %: {np.flatnonzero(err > 0.01)}, max {err.max()}"
    # Robots learn N from the flood table.
    assert np.all(est.n_robots_estimate(state) == 10)
    assert state.incomplete.sum() == 0


def test_fiedler_entries_match_the_oracle_up_to_sign(a10s, a10s_run) -> None:
    _, _, slices, _, vectors = a10s
    est, state = a10s_run
    v_hat = est.fiedler_entry(state)
    # Graphs whose λ2 is (nearly) repeated have no unique Fiedler vector.
    worst = 0.0
    for sl, v, adj in zip(slices, vectors, load_a10s(), strict=True):
        evals = np.linalg.eigvalsh(np.diag(adj.sum(1)) - adj)
        if evals[2] - evals[1] < 0.05:
            continue
        est_v = v_hat[sl]
        sign = np.sign(est_v @ v)
        worst = max(worst, float(np.max(np.abs(sign * est_v - v))))
    assert worst < 5e-3


def test_local_readout_fails_where_the_fiedler_vector_vanishes(a10s, a10s_run) -> None:
    # Graph 27 is symmetric: its Fiedler vector is 0 on six robots, which read λ3 locally;
    # the flooded Rayleigh quotient is exact there.
    _, blocks, _, lam2, _ = a10s
    est, state = a10s_run
    local = median_rel_error(est.lambda2_local(state), blocks, lam2)[27]
    rayleigh = median_rel_error(est.lambda2_rayleigh(state), blocks, lam2)[27]
    assert local > 0.3
    assert rayleigh < 1e-3


def test_gaussian_weighted_random_geometric_graph() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 60.0, size=(100, 2))
    edges = range_edges(pos, 16.0)
    weights = gaussian_weights(edge_distances(edges, pos), weight_width(16.0), 16.0)
    lam2, _ = fiedler(edges, weights)
    est = PowerIteration()
    state = run(est, edges, weights, steps=600)
    assert np.median(np.abs(est.lambda2(state) - lam2)) / lam2 < 0.01


def test_lossy_links_still_reach_one_percent(a10s) -> None:
    adjs = load_a10s()[:10]
    edges, blocks, _ = block_diagonal(adjs)
    lam2 = np.array([fiedler(EdgeList.from_adjacency(a))[0] for a in adjs])
    est = PowerIteration()
    state = run(est, edges, steps=600, drop_prob=0.2)
    assert median_rel_error(est.lambda2(state), blocks, lam2).mean() < 0.01
    # The snapshot-based Fiedler entries stay mean-free and unit-norm under loss.
    v_hat = est.fiedler_entry(state)
    for b, adj in enumerate(adjs):
        evals = np.linalg.eigvalsh(np.diag(adj.sum(1)) - adj)
        if evals[2] - evals[1] < 0.05:
            continue
        v = fiedler(EdgeList.from_adjacency(adj))[1]
        est_v = v_hat[blocks == b]
        assert np.max(np.abs(np.sign(est_v @ v) * est_v - v)) < 0.05


def path_graph(n: int) -> EdgeList:
    i = np.arange(n - 1)
    return EdgeList.from_pairs(np.r_[i, i + 1], np.r_[i + 1, i], n)


def test_flood_reaches_every_robot_in_diameter_steps_on_a_path() -> None:
    n = 8
    edges = path_graph(n)
    est = PowerIteration(
        PowerIterationParams(correction_period_steps=40, flood_wait_steps=30, resend_per_step=0)
    )
    hops = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    for t in range(n):
        state = run(est, edges, steps=t + 1)
        table = state.table
        known = np.zeros((n, n), dtype=bool)
        fresh = table.epoch == 0
        known[table.receiver[fresh], table.origin[fresh]] = True
        # After the snapshot step and t more steps, records have travelled t hops.
        np.testing.assert_array_equal(known, hops <= t)
    assert np.all(est.n_robots_estimate(state) == n)


def test_resend_repairs_relays_lost_on_lossy_links() -> None:
    edges = path_graph(8)
    params = PowerIterationParams(correction_period_steps=200, flood_wait_steps=150)
    complete = {}
    for resend in (0, 8):
        est = PowerIteration(replace(params, resend_per_step=resend))
        state = run(est, edges, steps=60, drop_prob=0.5, loss_seed=7)
        complete[resend] = int(np.sum(state.table.epoch == 0))
    assert complete[8] == 64
    assert complete[0] < 64


def star_state(est: PowerIteration, **overrides):
    state = est.init(np.array([0]), np.random.default_rng(0))
    base = {"x": np.array([1.0]), "step": np.array([1]), "gamma": np.array([4.0])}
    return replace(state, **{**base, **overrides})


def star_neighbors(xs, ks, ages) -> NeighborValues:
    m = len(xs)
    values = np.zeros((m, 5))
    values[:, 0] = xs
    values[:, 1] = ks
    values[:, 4] = -1
    return NeighborValues(
        receiver=np.zeros(m, dtype=np.int64),
        sender=np.arange(1, m + 1, dtype=np.int64),
        weight=np.ones(m),
        values=values,
        age=np.asarray(ages, dtype=np.int64),
        n_receivers=1,
    )


@pytest.mark.parametrize(
    ("policy", "max_age", "expected"),
    [
        # Neighbours hold 0.5 (fresh) and 0.2 (3 steps old); γ = 4.
        (MissingPolicy.HOLD, 20, 1.0 - ((1 - 0.5) + (1 - 0.2)) / 4),
        (MissingPolicy.HOLD, 2, 1.0 - (1 - 0.5) / 4),
        (MissingPolicy.DROP, 20, 1.0 - (1 - 0.5) / 4),
    ],
)
def test_hold_and_drop_on_a_hand_built_star(policy, max_age, expected) -> None:
    est = PowerIteration(PowerIterationParams(gamma=4.0, policy=policy, max_age_steps=max_age))
    state = star_state(est)
    new = est.step(state, star_neighbors([0.5, 0.2], [0, 0], [0, 3]), FloodRecords.empty(4))
    assert new.x[0] == pytest.approx(expected)
    assert new.degree[0] == (2.0 if max_age >= 3 else 1.0)


def test_held_values_from_before_a_correction_are_mapped() -> None:
    est = PowerIteration(PowerIterationParams(gamma=4.0))
    state = star_state(
        est,
        corrections=np.array([3]),
        shift=np.array([0.1]),
        scale=np.array([2.0]),
    )
    # k = 3: as is; k = 2: mapped 2·(0.3 − 0.1) = 0.4; k = 1: too old, not used.
    nb = star_neighbors([0.5, 0.3, 9.0], [3, 2, 1], [0, 2, 4])
    new = est.step(state, nb, FloodRecords.empty(4))
    assert new.x[0] == pytest.approx(1.0 - ((1 - 0.5) + (1 - 0.4)) / 4)


def lossy_views(edges: EdgeList, drop_prob: float, steps: int, seed: int):
    rng = np.random.default_rng(seed)
    return [rng.random(edges.n_edges) >= drop_prob for _ in range(steps)]


def test_stepping_the_swarm_equals_stepping_each_robot_on_its_star() -> None:
    adj = load_a10s()[4]
    edges = EdgeList.from_adjacency(adj)
    n = edges.n_nodes
    est = PowerIteration(
        PowerIterationParams(correction_period_steps=8, flood_wait_steps=5, resend_per_step=2)
    )
    masks = lossy_views(edges, 0.3, 40, seed=11)

    swarm = est.init(np.arange(n), np.random.default_rng(9))
    robots = [est.init(np.array([i]), np.random.default_rng(9)) for i in range(n)]
    swarm_cache = NeighborCache.empty(est.message_width)
    robot_cache = [NeighborCache.empty(est.message_width) for _ in range(n)]
    for t, ok in enumerate(masks):
        sent = est.outgoing(swarm)
        mine = [est.outgoing(s) for s in robots]
        values = np.concatenate([b.values for b in mine])
        np.testing.assert_array_equal(values, sent.values)
        recs = FloodRecords(
            np.concatenate([np.full(b.records.n_records, i) for i, b in enumerate(mine)]),
            np.concatenate([b.records.origin for b in mine]),
            np.concatenate([b.records.epoch for b in mine]),
            np.concatenate([b.records.values for b in mine]),
        )
        np.testing.assert_array_equal(recs.origin, sent.records.origin)
        r, s = edges.receiver[ok], edges.sender[ok]
        swarm_cache = swarm_cache.merge(r, s, sent.values[s], t)
        view = swarm_cache.view_edges(t, edges, max_age_steps=est.params.max_age_steps)
        delivered = sent.records.deliver(r, s)
        swarm = est.step(swarm, view, delivered)
        for i in range(n):
            star = edges.star_slice(i)
            got = r == i
            robot_cache[i] = robot_cache[i].merge(
                np.zeros(got.sum(), dtype=np.int64), s[got], values[s[got]], t
            )
            own_view = robot_cache[i].view(
                t,
                np.zeros(star.stop - star.start, dtype=np.int64),
                edges.sender[star],
                n_receivers=1,
                max_age_steps=est.params.max_age_steps,
            )
            to_me = delivered.receiver == i
            own_recs = FloodRecords(
                np.zeros(int(to_me.sum()), dtype=np.int64),
                delivered.origin[to_me],
                delivered.epoch[to_me],
                delivered.values[to_me],
            )
            robots[i] = est.step(robots[i], own_view, own_recs)
    for i, robot in enumerate(robots):
        for f in fields(robot):
            if f.name == "table":
                continue
            np.testing.assert_array_equal(getattr(robot, f.name), getattr(swarm, f.name)[[i]])
        rows = swarm.table.receiver == i
        np.testing.assert_array_equal(robot.table.origin, swarm.table.origin[rows])
        np.testing.assert_array_equal(robot.table.epoch, swarm.table.epoch[rows])
        np.testing.assert_array_equal(robot.table.values, swarm.table.values[rows])
    assert swarm.corrections.min() >= 4


def test_same_seed_same_bits_and_seed_matters() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[0])
    est = PowerIteration()
    a = run(est, edges, steps=120, seed=4, drop_prob=0.1)
    b = run(est, edges, steps=120, seed=4, drop_prob=0.1)
    c = run(est, edges, steps=120, seed=5, drop_prob=0.1)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.table.values, b.table.values)
    assert not np.array_equal(a.x, c.x)


def test_readout_parameter_and_fixed_gamma() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[1])
    lam2 = fiedler(edges)[0]
    est = PowerIteration(PowerIterationParams(readout="local", gamma=30.0))
    assert est.params.readout is PowerReadout.LOCAL
    state = run(est, edges, steps=1200)
    np.testing.assert_array_equal(est.lambda2(state), est.lambda2_local(state))
    assert np.all(state.gamma == 30.0)
    assert np.median(np.abs(est.lambda2_rayleigh(state) - lam2)) < 1e-3 * lam2


def test_bad_parameters_and_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="flood_wait_steps"):
        PowerIterationParams(correction_period_steps=10, flood_wait_steps=10)
    with pytest.raises(ValueError, match="resend_per_step"):
        PowerIterationParams(resend_per_step=-1)
    with pytest.raises(ValueError, match="gamma"):
        PowerIterationParams(gamma=0.0)
    with pytest.raises(ValueError):
        PowerIterationParams(policy="sometimes")
    est = PowerIteration()
    with pytest.raises(ValueError, match="unique"):
        est.init(np.array([1, 1]), np.random.default_rng(0))
    state = est.init(np.array([0, 1]), np.random.default_rng(0))
    nb = star_neighbors([0.5], [0], [0])
    with pytest.raises(ValueError, match="robots"):
        est.step(state, nb, FloodRecords.empty(4))
    bad = NeighborValues.from_edges(path_graph(2), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="floats"):
        est.step(state, bad, FloodRecords.empty(4))
