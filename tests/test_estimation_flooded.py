"""Flooded-state estimator stepped directly: exactness vs the oracle, validity, budgets."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.datasets import ghedini_layout
from swarmlink.estimation.base import FloodRecords, NeighborValues
from swarmlink.estimation.flooded_state import (
    FloodedState,
    FloodedStateParams,
    _lowest_eigenpairs,
)

RANGE_M = 16.0
WIDTH_M = graph.weight_width(RANGE_M, 0.2)


def make(**kwargs) -> FloodedState:
    return FloodedState(FloodedStateParams(comm_range_m=RANGE_M, width_m=WIDTH_M, **kwargs))


def oracle(pos: np.ndarray):
    """(λ2, Fiedler vector, all eigenpairs) of the true weighted disk graph."""
    edges = graph.range_edges(pos, RANGE_M)
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M)
    lam2, vec = graph.fiedler(edges, w)
    vals, vecs = np.linalg.eigh(graph.laplacian(edges, w).toarray())
    return edges, lam2, vec, vals, vecs


def connected_layout(seed: int, n: int, side_m: float, min_gap: float = 1e-3) -> np.ndarray:
    """Random positions whose disk graph is connected with a simple λ2."""
    rng = np.random.default_rng(seed)
    for _ in range(500):
        pos = rng.uniform(0, side_m, size=(n, 2))
        edges = graph.range_edges(pos, RANGE_M)
        if graph.connected_components(edges)[0] == 1:
            vals = oracle(pos)[3]
            if vals[2] - vals[1] > min_gap * max(vals[1], 1e-3):
                return pos
    raise AssertionError("no connected layout found")


def sensor_records(ids, pos, edges, step, alive=None) -> FloodRecords:
    """What own GPS and packet headers give: own record and each neighbour's, stamp = now."""
    n = ids.size
    alive = np.ones(n, dtype=bool) if alive is None else alive
    keep = alive[edges.receiver] & alive[edges.sender]
    rec, snd = edges.receiver[keep], edges.sender[keep]
    own = np.flatnonzero(alive)
    return FloodRecords(
        receiver=np.concatenate([own, rec]),
        origin=np.concatenate([ids[own], ids[snd]]),
        epoch=np.full(own.size + rec.size, step, dtype=np.int64),
        values=np.concatenate([pos[own], pos[snd]]),
    )


def concat(*parts: FloodRecords) -> FloodRecords:
    return FloodRecords(
        np.concatenate([p.receiver for p in parts]),
        np.concatenate([p.origin for p in parts]),
        np.concatenate([p.epoch for p in parts]),
        np.concatenate([p.values.reshape(-1, 2) for p in parts]),
    )


def neighbor_view(ids, edges) -> NeighborValues:
    e = edges.n_edges
    return NeighborValues(
        edges.receiver, ids[edges.sender], np.ones(e), np.zeros((e, 0)), np.zeros(e, np.int64),
        edges.n_nodes,
    )  # fmt: skip


class Flood:
    """A static swarm flooding positions over its true disk graph (perfect links)."""

    def __init__(self, est: FloodedState, pos, ids=None, id_span=None):
        self.est = est
        self.pos = np.asarray(pos, dtype=np.float64)
        n = self.pos.shape[0]
        self.ids = np.arange(n) if ids is None else np.asarray(ids, dtype=np.int64)
        self.edges = graph.range_edges(self.pos, RANGE_M)
        self.state = est.init(self.ids, np.random.default_rng(0), id_span=id_span)
        self.alive = np.ones(n, dtype=bool)
        self.extra: FloodRecords | None = None
        self.k = 0

    def inbound(self) -> FloodRecords:
        out = self.est.outgoing(self.state)
        ok = self.alive[self.edges.receiver] & self.alive[self.edges.sender]
        relayed = out.records.deliver(self.edges.receiver[ok], self.edges.sender[ok])
        parts = [relayed, sensor_records(self.ids, self.pos, self.edges, self.k, self.alive)]
        if self.extra is not None:
            parts.append(self.extra)
        return concat(*parts)

    def step(self, records: FloodRecords | None = None):
        records = self.inbound() if records is None else records
        self.state = self.est.step(self.state, neighbor_view(self.ids, self.edges), records)
        self.k += 1
        return self.state


# --- exactness on a static graph --------------------------------------------------


@pytest.mark.parametrize(
    "pos",
    [
        pytest.param(connected_layout(3, 20, 45.0), id="random-20"),
        pytest.param(connected_layout(11, 12, 30.0), id="random-12"),
        pytest.param(ghedini_layout(3), id="ghedini-3"),
        pytest.param(ghedini_layout(4), id="ghedini-4"),
    ],
)
def test_static_flood_recovers_the_oracle_exactly(pos):
    est = make()
    flood = Flood(est, pos)
    n = pos.shape[0]
    edges, lam2, vec, vals, _ = oracle(pos)
    assert vals[2] - vals[1] > 1e-3 * lam2  # λ2 simple: the Fiedler vector is defined
    diameter = int(graph.hop_distances(edges).max())
    for _ in range(diameter + 2):
        state = flood.step()
    np.testing.assert_array_equal(est.n_robots_estimate(state), n)
    np.testing.assert_allclose(est.lambda2(state), lam2, rtol=0, atol=1e-9)
    assert np.all(state.connected) and np.all(state.cluster == 1)
    # Same sign convention as graph.fiedler: every robot's own entry is the oracle's.
    np.testing.assert_allclose(est.fiedler_entry(state), vec, rtol=0, atol=1e-9)
    # Every robot holds the whole (signed) vector.
    np.testing.assert_allclose(state.vectors[:, :, 0], np.tile(vec, (n, 1)), atol=1e-9)
    nb = neighbor_view(flood.ids, edges)
    diff = est.edge_fiedler_diff(state, nb)
    np.testing.assert_allclose(
        np.abs(diff), np.abs(vec[edges.receiver] - vec[edges.sender]), rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(est.neighbor_fiedler(nb, state), vec[edges.sender], atol=1e-9)
    # Staying put changes nothing but the steps.
    later = flood.step()
    np.testing.assert_allclose(est.lambda2(later), lam2, rtol=0, atol=1e-9)


def test_flood_takes_hop_distance_steps_to_arrive():
    """With all records relayed, robot i knows robot j after hop(i, j) steps."""
    pos = ghedini_layout(3)
    est = make()
    flood = Flood(est, pos)
    hops = graph.hop_distances(graph.range_edges(pos, RANGE_M))
    for k in range(int(hops.max()) + 1):
        state = flood.step()
        held = state.stamp >= 0
        np.testing.assert_array_equal(held, hops <= k + 1, err_msg=f"after {k + 1} steps")
        # A record from h hops is h − 1 steps old (the neighbour's own, 0).
        np.testing.assert_array_equal(state.stamp[held], (k - np.maximum(hops - 1, 0))[held])


def test_lambda2_cluster_gives_rms_over_the_eigenspace():
    """Ghedini layout 1 (λ3 ≈ 1.12 λ2): with a 15 % cluster tolerance, the diff is the
    basis-free RMS over the cluster, from the projector onto its eigenvectors."""
    pos = ghedini_layout(1)
    est = make(cluster_rel_tol=0.15)
    edges, lam2, _, vals, vecs = oracle(pos)
    in_cluster = vals[1:] - vals[1] <= 0.15 * vals[1]
    c = int(in_cluster[: est.params.max_cluster].sum())
    assert c == 2
    flood = Flood(est, pos)
    for _ in range(8):
        state = flood.step()
    np.testing.assert_array_equal(state.cluster, c)
    np.testing.assert_allclose(est.lambda2(state), lam2, atol=1e-9)
    basis = vecs[:, 1 : 1 + c]
    proj = basis @ basis.T
    i, j = edges.receiver, edges.sender
    expect = np.sqrt((proj[i, i] + proj[j, j] - 2 * proj[i, j]) / c)
    got = est.edge_fiedler_diff(state, neighbor_view(flood.ids, edges))
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-9)
    # The default 5 % tolerance sees a simple λ2 there.
    plain = Flood(make(), pos)
    for _ in range(8):
        s2 = plain.step()
    np.testing.assert_array_equal(s2.cluster, 1)


# --- validity ---------------------------------------------------------------------


def test_invalid_at_start_valid_after_settling():
    pos = connected_layout(3, 20, 45.0)
    settle = 6
    est = make(settle_steps=settle)
    flood = Flood(est, pos)
    assert not est.valid(flood.state).any()
    np.testing.assert_array_equal(est.n_robots_estimate(flood.state), 0)
    n = pos.shape[0]
    counts, valid = [], []
    for _ in range(30):
        state = flood.step()
        counts.append(est.n_robots_estimate(state))
        valid.append(est.valid(state))
    counts, valid = np.array(counts), np.array(valid)
    assert not valid[0].any()
    # Update u at which each robot's origin set last changed (it only grows here).
    last_change = np.array([np.flatnonzero(np.diff(counts[:, i], prepend=0))[-1] for i in range(n)])
    assert np.all(counts[-1] == n)
    u = np.arange(30)
    for i in range(n):
        # Invalid while the set is still changing, valid once it has held for
        # settle_steps updates.
        c = last_change[i]
        assert not valid[u < c + settle - 1, i].any(), f"robot {i}"
        assert valid[u >= c + settle, i].all(), f"robot {i}"


def test_not_valid_in_the_step_the_origin_set_changed():
    pos = connected_layout(3, 20, 45.0)
    for settle in (1, 4):
        est = make(settle_steps=settle)
        flood = Flood(est, pos)
        counts, valid = [], []
        for _ in range(15):
            state = flood.step()
            counts.append(est.n_robots_estimate(state))
            valid.append(est.valid(state))
        counts, valid = np.array(counts), np.array(valid)
        changed = np.diff(counts, axis=0, prepend=0) != 0
        for u in range(15):
            # Unchanged for settle_steps updates after the last change, not counting it.
            since = np.array([np.flatnonzero(changed[: u + 1, i])[-1] for i in range(20)])
            np.testing.assert_array_equal(valid[u], u - since >= settle, err_msg=f"{settle}")


def test_settle_steps_zero_is_valid_as_soon_as_connected():
    pos = connected_layout(3, 20, 45.0)
    est = make(settle_steps=0)
    flood = Flood(est, pos)
    for _ in range(8):
        state = flood.step()
        np.testing.assert_array_equal(est.valid(state), state.connected)


def test_disconnected_believed_graph_is_never_valid():
    pos = connected_layout(3, 12, 30.0)
    n = pos.shape[0]
    est = make(settle_steps=3)
    # Robot 0 also hears (e.g. via a stale relay) of a robot 13 far away.
    flood = Flood(est, pos, id_span=14)
    for k in range(25):
        flood.extra = FloodRecords(
            np.array([0]), np.array([13]), np.array([k]), np.array([[500.0, 500.0]])
        )
        state = flood.step()
    valid = est.valid(state)
    assert not valid[0] and not state.connected[0]
    assert est.lambda2(state)[0] == pytest.approx(0.0, abs=1e-9)
    assert est.n_robots_estimate(state)[0] == n + 1
    # The phantom is relayed: everyone's believed graph is disconnected then.
    assert not valid.any()
    # Without it, the others would all be valid.
    flood2 = Flood(est, pos, id_span=14)
    for _ in range(25):
        s2 = flood2.step()
    assert est.valid(s2).all()


def test_failed_robot_ages_out_and_estimate_resettles():
    pos = ghedini_layout(3)
    n = pos.shape[0]
    edges = graph.range_edges(pos, RANGE_M)
    cut = set(graph.articulation_points(edges).tolist())
    gone = next(i for i in range(n) if i not in cut)
    max_age, settle = 12, 5
    est = make(record_max_age_steps=max_age, settle_steps=settle)
    flood = Flood(est, pos)
    for _ in range(20):
        state = flood.step()
    assert est.valid(state).all()
    flood.alive[gone] = False
    fail_k = flood.k
    rest = np.flatnonzero(flood.alive)
    lam_rest = oracle(pos[rest])[1]
    history = []
    for _ in range(max_age + settle + 10):
        state = flood.step()
        history.append((flood.k, est.n_robots_estimate(state)[rest], est.valid(state)[rest]))
    # Its last record (stamp fail_k − 1) is forgotten once older than max_age.
    for k_after, count, _valid in history:
        step_done = k_after - 1  # the update index
        if step_done - (fail_k - 1) <= max_age:
            assert np.all(count == n), k_after
        else:
            assert np.all(count == n - 1), k_after
    drop = next(i for i, (_, c, _) in enumerate(history) if np.all(c == n - 1))
    assert not history[drop][2].any()  # the set just changed: not settled
    assert history[-1][2].all()
    np.testing.assert_allclose(est.lambda2(state)[rest], lam_rest, atol=1e-9)


# --- record budget ----------------------------------------------------------------


@pytest.mark.parametrize("budget", [1, 3, 7])
def test_record_budget_caps_outgoing_and_sends_own_first(budget):
    pos = connected_layout(3, 20, 45.0)
    base = make()
    est = base.with_record_budget(budget)
    assert est.params.records_per_step == budget
    assert base.params.records_per_step is None  # the original is unchanged
    assert isinstance(est, FloodedState)
    flood = Flood(est, pos)
    n = pos.shape[0]
    for k in range(60):
        out = est.outgoing(flood.state)
        rec = out.records
        assert np.all(np.diff(rec.receiver) >= 0)  # grouped by sender
        per = np.bincount(rec.receiver, minlength=n)
        assert per.max(initial=0) <= budget
        if k > 0:
            assert np.all(per >= 1)
            first = np.searchsorted(rec.receiver, np.arange(n))
            np.testing.assert_array_equal(rec.origin[first], flood.ids)
            np.testing.assert_array_equal(rec.epoch[first], k - 1)
            # No origin twice in one packet.
            key = rec.receiver * 1000 + rec.origin
            assert np.unique(key).size == key.size
            # What is sent is what the sender holds.
            np.testing.assert_array_equal(rec.epoch, flood.state.stamp[rec.receiver, rec.origin])
        flood.step()
    if budget == 1:
        # Own record only: a robot knows itself and the neighbours it hears.
        np.testing.assert_array_equal(
            est.n_robots_estimate(flood.state), 1 + flood.edges.in_degree()
        )
    else:
        # A few relayed records per packet cover the swarm eventually.
        np.testing.assert_array_equal(est.n_robots_estimate(flood.state), n)
        assert est.valid(flood.state).all()
        np.testing.assert_allclose(est.lambda2(flood.state), oracle(pos)[1], atol=1e-9)


# --- locality ---------------------------------------------------------------------


_EXACT_FIELDS = (
    "robot_id", "step", "stamp", "position", "last_relay", "sent_stamp", "n_origins",
    "settled_since", "origin_hash", "connected", "cluster", "mean_age",
)  # fmt: skip


@pytest.mark.parametrize("robot", [0, 7, 19])
def test_one_robot_alone_equals_its_row_of_the_swarm(robot):
    """Same inputs, same state: tables bit for bit at every step; the decomposition bit
    for bit once every robot holds the whole swarm (before that, the swarm batch pads a
    robot's Laplacian to the largest table in the batch, which moves the last bits)."""
    pos = connected_layout(3, 20, 45.0)
    est = make(settle_steps=4).with_record_budget(4)
    flood = Flood(est, pos)
    n = pos.shape[0]
    alone = est.init(np.array([robot]), np.random.default_rng(5), id_span=n)
    nb_all = neighbor_view(flood.ids, flood.edges)
    connected_seen = []
    for _ in range(40):
        records = flood.inbound()
        mine = records.receiver == robot
        own_records = FloodRecords(
            np.zeros(int(mine.sum()), dtype=np.int64),
            records.origin[mine],
            records.epoch[mine],
            records.values[mine],
        )
        out_alone = est.outgoing(alone)
        out_all = est.outgoing(flood.state)
        sel = out_all.records.receiver == robot
        np.testing.assert_array_equal(out_alone.records.origin, out_all.records.origin[sel])
        np.testing.assert_array_equal(out_alone.records.epoch, out_all.records.epoch[sel])
        np.testing.assert_array_equal(out_alone.records.values, out_all.records.values[sel])
        alone = est.step(alone, nb_all.star(robot), own_records)
        flood.step(records)
        full = bool(np.all(est.n_robots_estimate(flood.state) == n))
        connected_seen.append(bool(alone.connected[0]))
        for f in fields(alone):
            a = getattr(alone, f.name)
            b = getattr(flood.state, f.name)[robot : robot + 1]
            msg = f"{f.name} at step {flood.k}"
            if f.name in _EXACT_FIELDS or full:
                np.testing.assert_array_equal(a, b, err_msg=msg)
            elif f.name == "lambda2" or alone.connected[0]:
                # (A disconnected believed graph has no defined Fiedler vector.)
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=msg)
        assert est.valid(alone)[0] == est.valid(flood.state)[robot]
        diff_alone = est.edge_fiedler_diff(alone, nb_all.star(robot))
        diff_all = est.edge_fiedler_diff(flood.state, nb_all)[nb_all.receiver == robot]
        if full:
            np.testing.assert_array_equal(diff_alone, diff_all)
        elif alone.connected[0]:
            np.testing.assert_allclose(diff_alone, diff_all, rtol=0, atol=1e-12)
    assert full
    assert not np.all(connected_seen), "the transient should include a disconnected view"


def _chain_records(receiver: int, pos: np.ndarray) -> FloodRecords:
    k = pos.shape[0]
    return FloodRecords(np.full(k, receiver), np.arange(k), np.zeros(k, np.int64), pos)


def test_connectivity_does_not_depend_on_other_robots_tables():
    """A 45-robot chain 15.9 m apart (λ2 ≈ 9.9e-4, connected): robot 0 decides the same
    alone as in a batch beside a robot that holds one more record."""
    n = 45
    chain = np.column_stack([15.9 * np.arange(n), np.zeros(n)])
    longer = np.vstack([chain, [[-15.9, 0.0]]])
    est = make()
    lam2 = oracle(chain)[1]
    assert 5e-4 < lam2 < 1e-3
    no_nb = NeighborValues(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 0)),
        np.zeros(0, np.int64), 1,
    )  # fmt: skip
    alone = est.init(np.array([0]), np.random.default_rng(0), id_span=n + 1)
    alone = est.step(alone, no_nb, _chain_records(0, chain))
    assert alone.connected[0]
    np.testing.assert_allclose(alone.lambda2[0], lam2, rtol=1e-9)
    both = est.init(np.array([0, 1]), np.random.default_rng(0), id_span=n + 1)
    r0, r1 = _chain_records(0, chain), _chain_records(1, longer)
    both = est.step(both, no_nb, concat(r0, r1))
    np.testing.assert_allclose(both.lambda2[0], lam2, rtol=1e-9)
    assert both.connected[0] == alone.connected[0]


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**16), st.integers(5, 14), st.integers(0, 40))
def test_never_reads_the_robot_count(seed, n, extra_span):
    """Ids scattered over a span larger than the swarm: the count grows to N only as
    records arrive, and the believed graph has no phantom robots."""
    rng = np.random.default_rng(seed)
    pos = connected_layout(seed, n, 12.0 + 2.5 * n, min_gap=0.0)
    span = n + extra_span + 1
    ids = np.sort(rng.choice(span, size=n, replace=False))
    est = make(settle_steps=2)
    flood = Flood(est, pos, ids=ids, id_span=span + 3)
    hops = graph.hop_distances(flood.edges)
    assert flood.state.id_span == span + 3
    np.testing.assert_array_equal(est.n_robots_estimate(flood.state), 0)
    previous = np.zeros(n, dtype=np.int64)
    for k in range(int(hops.max()) + 3):
        state = flood.step()
        count = est.n_robots_estimate(state)
        # Exactly the robots within k + 1 hops: it learns N from the flood only.
        np.testing.assert_array_equal(count, (hops <= k + 1).sum(axis=1))
        assert np.all(count >= previous) and np.all(count <= n)
        previous = count
        if k == 0:
            np.testing.assert_array_equal(count, 1 + flood.edges.in_degree())
    np.testing.assert_array_equal(count, n)
    held = np.flatnonzero(state.stamp[0] >= 0)
    np.testing.assert_array_equal(held, ids)
    np.testing.assert_allclose(est.lambda2(state), oracle(pos)[1], atol=1e-9)


def test_init_rejects_bad_ids():
    est = make()
    with pytest.raises(ValueError):
        est.init(np.array([0, 5]), np.random.default_rng(0), id_span=5)
    with pytest.raises(ValueError):
        est.init(np.array([1, 1]), np.random.default_rng(0))
    with pytest.raises(ValueError):
        FloodedStateParams(records_per_step=0)


def test_lowest_eigenpairs_is_scipy_eigh_bit_for_bit():
    """The direct ``syevr`` call gives what ``scipy.linalg.eigh(subset_by_index)`` gives."""
    rng = np.random.default_rng(7)
    for k in (2, 3, 49, 50, 64, 97):
        pos = rng.uniform(0, 3 * RANGE_M, size=(k, 2))
        d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(axis=2)
        adj = np.where(d2 <= RANGE_M**2, np.exp(-d2 / (2 * WIDTH_M**2)), 0.0)
        np.fill_diagonal(adj, 0.0)
        lap = np.diag(adj.sum(axis=1)) - adj
        for top in sorted({1, min(k - 1, 4)}):
            w, v = _lowest_eigenpairs(lap, top)
            w_ref, v_ref = scipy.linalg.eigh(lap, subset_by_index=[0, top])
            assert w.tobytes() == w_ref.tobytes()
            assert v.shape == v_ref.shape and np.array_equal(v, v_ref)


@pytest.mark.parametrize("seed", range(6))
def test_selection_shortcuts_match_the_full_sort(seed):
    """Rows holding one record (or none) skip the partition and sort: the selection is
    the one the full per-row sort gives over every row."""
    rng = np.random.default_rng(seed)
    n, span = 9, 30
    est = make(records_per_step=int(rng.integers(1, 8)))
    ids = np.sort(rng.choice(span, n, replace=False))
    state = est.init(ids, rng, id_span=span)
    stamp = np.where(rng.random((n, span)) < 0.4, rng.integers(0, 50, (n, span)), -1)
    count = rng.integers(0, 3, n)  # some rows with 0 or 1 record, some with many
    for i in np.flatnonzero(count < 2):
        stamp[i] = -1
        if count[i] == 1:
            stamp[i, rng.integers(span)] = rng.integers(0, 50)
    sent = np.where(rng.random((n, span)) < 0.5, stamp - rng.integers(0, 3, (n, span)), -1)
    relay = rng.integers(-1, 40, (n, span))
    state = replace(state, stamp=stamp, sent_stamp=sent, last_relay=relay)
    held = stamp >= 0
    robot, origin = est._select(state)
    robot_ref, origin_ref = est._select_rows(state, held, np.arange(n))
    assert np.array_equal(robot, robot_ref) and np.array_equal(origin, origin_ref)
    assert robot.dtype == robot_ref.dtype and origin.dtype == origin_ref.dtype
