"""Robustness term u_r: 2-hop census vs networkx, hand-built graphs, thresholds, purity."""

import dataclasses
from unittest import mock

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.law import RobustnessTerms, oracle_two_hop_reports, robustness, robustness_control
from swarmlink.law.connectivity import _norm_and_unit


def run(edges, pos, ids=None, known=True, **kwargs):
    """Kernel on the whole swarm with ideal reports; ``ids`` relabels robots globally."""
    n = edges.n_nodes
    ids = np.arange(n) if ids is None else np.asarray(ids)
    rep = oracle_two_hop_reports(edges, pos if known else None, dim=pos.shape[1])
    return robustness_control(
        edges.receiver,
        ids[edges.sender],
        graph.edge_offsets(edges, pos),
        ids,
        rep.receiver,
        ids[rep.relay_id],
        ids[rep.reported_id],
        rep.reported_offset_m,
        n,
        **kwargs,
    )


def brute_force(g: nx.Graph, pos: np.ndarray, i: int, beta: int):
    hops = nx.single_source_shortest_path_length(g, i, cutoff=2)
    pi = {k for k, h in hops.items() if h in (1, 2)}
    two = sorted(k for k, h in hops.items() if h == 2)
    counts = {k: len(list(nx.common_neighbors(g, i, k))) for k in two}
    path = [k for k in two if counts[k] <= beta]
    q = pos[path].mean(axis=0) - pos[i] if path else np.full(pos.shape[1], np.nan)
    return pi, two, counts, path, q


def layout(seed, n, dim, side=45.0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, side, size=(n, dim))
    return pos, graph.range_edges(pos, 16.0)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("beta", [1, 2])
@pytest.mark.parametrize("seed", range(5))
def test_matches_networkx_brute_force(dim, beta, seed):
    pos, edges = layout(seed, 30, dim)
    g = edges.to_networkx()
    res = run(edges, pos, beta=beta, threshold=0.3)
    assert res.n_path.sum() > 0  # not vacuous
    for i in range(30):
        pi, two, counts, path, q = brute_force(g, pos, i, beta)
        mine = res.two_hop_receiver == i
        assert res.n_neighbors[i] == g.degree[i]
        assert res.n_pi[i] == len(pi)
        assert res.n_two_hop[i] == len(two)
        assert res.two_hop_id[mine].tolist() == two
        assert res.path_count[mine].tolist() == [counts[k] for k in two]
        assert res.two_hop_id[mine & res.in_path].tolist() == path
        assert res.n_path[i] == len(path)
        nu = len(path) / len(pi) if pi else 0.0
        assert res.vulnerability[i] == pytest.approx(nu, abs=1e-15)
        np.testing.assert_allclose(res.barycentre_m[i], q, atol=1e-9)
        expected_u = q / np.linalg.norm(q) if (path and nu >= 0.3) else np.zeros(dim)
        np.testing.assert_allclose(res.u_r[i], expected_u, atol=1e-12)
        assert res.triggered[i] == (nu >= 0.3)


def test_path_graph():
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    edges = graph.range_edges(pos, 1.5)
    res = run(edges, pos, threshold=0.4)
    np.testing.assert_allclose(res.vulnerability, [1 / 2, 1 / 3, 2 / 4, 1 / 3, 1 / 2])
    assert res.n_pi.tolist() == [2, 3, 4, 3, 2]
    assert res.n_path.tolist() == [1, 1, 2, 1, 1]
    np.testing.assert_allclose(
        res.barycentre_m, [[2.0, 0], [2.0, 0], [0.0, 0], [-2.0, 0], [-2.0, 0]], atol=1e-15
    )
    # Robot 2: barycentre of {0, 4} is itself, so no direction: u_r = 0 though triggered.
    np.testing.assert_array_equal(res.u_r, [[1, 0], [0, 0], [0, 0], [0, 0], [-1, 0]])
    assert res.triggered.tolist() == [True, False, True, False, True]


def test_star_graph():
    leaves = np.array([[5.0, 0], [0, 5.0], [-5.0, 0], [0, -5.0]])
    pos = np.vstack([[0.0, 0.0], leaves])
    edges = graph.range_edges(pos, 6.0)
    res = run(edges, pos, threshold=0.5)
    assert res.n_pi.tolist() == [4, 4, 4, 4, 4]
    np.testing.assert_allclose(res.vulnerability, [0, 0.75, 0.75, 0.75, 0.75])
    assert np.all(np.isnan(res.barycentre_m[0]))
    np.testing.assert_array_equal(res.u_r[0], 0.0)
    q1 = pos[[2, 3, 4]].mean(axis=0) - pos[1]
    np.testing.assert_allclose(res.barycentre_m[1], q1)
    np.testing.assert_allclose(res.u_r[1], q1 / np.linalg.norm(q1))
    assert res.path_count.tolist() == [1] * 12


def test_triangle_and_square():
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.8]])
    res = run(graph.range_edges(tri, 1.5), tri, threshold=0.0)
    np.testing.assert_array_equal(res.vulnerability, 0.0)
    assert res.n_pi.tolist() == [2, 2, 2] and res.n_two_hop.tolist() == [0, 0, 0]
    np.testing.assert_array_equal(res.u_r, 0.0)  # ξ = 1 (0 ≥ 0) but Path is empty
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    edges = graph.range_edges(square, 1.1)
    res1 = run(edges, square, beta=1, threshold=0.1)
    assert res1.path_count.tolist() == [2, 2, 2, 2] and res1.n_path.tolist() == [0] * 4
    res2 = run(edges, square, beta=2, threshold=0.1)
    np.testing.assert_allclose(res2.vulnerability, 1 / 3)
    np.testing.assert_allclose(res2.u_r[0], [np.sqrt(0.5), np.sqrt(0.5)])


def test_single_neighbor_rule_points_to_neighbor():
    leaves = np.array([[5.0, 0], [0, 5.0], [-5.0, 0]])
    pos = np.vstack([[0.0, 0.0], leaves, [[9.0, 0.0], [30.0, 30.0], [33.0, 30.0]]])
    # Robot 4 hangs off leaf 1; robots 5, 6 are an isolated pair.
    edges = graph.range_edges(pos, 6.0)
    off = run(edges, pos, threshold=2.0)  # r > 1: nobody triggers by ν
    on = run(edges, pos, threshold=2.0, single_neighbor_vulnerable=True)
    assert not off.triggered.any()
    np.testing.assert_array_equal(off.u_r, 0.0)
    assert on.single_neighbor.tolist() == [False, False, True, True, True, True, True]
    assert on.triggered.tolist() == on.single_neighbor.tolist()
    np.testing.assert_allclose(on.u_r[2], [0.0, -1.0])
    np.testing.assert_allclose(on.u_r[4], [-1.0, 0.0])
    np.testing.assert_allclose(on.u_r[5], [1.0, 0.0])
    np.testing.assert_allclose(on.u_r[6], [-1.0, 0.0])
    np.testing.assert_array_equal(on.u_r[[0, 1]], 0.0)
    np.testing.assert_array_equal(on.vulnerability, off.vulnerability)


def test_stochastic_threshold_generator_equals_explicit_draws():
    pos, edges = layout(3, 25, 2)
    drawn = run(edges, pos, threshold=np.random.default_rng(42))
    draws = np.random.default_rng(42).random(25)
    explicit = run(edges, pos, threshold=draws)
    np.testing.assert_array_equal(drawn.threshold, draws)
    np.testing.assert_array_equal(drawn.u_r, explicit.u_r)
    assert drawn.triggered.tolist() == (explicit.vulnerability >= draws).tolist()
    assert 0 < drawn.triggered.sum() < 25


def test_unknown_positions_relay_fallback_and_skip():
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 0.0]])
    edges = graph.range_edges(pos, 5.5)  # path 0 - 1 - 2
    relay = run(edges, pos, known=False, threshold=0.5)
    np.testing.assert_allclose(relay.barycentre_m[0], [3.0, 4.0])  # toward the relay
    np.testing.assert_allclose(relay.u_r[0], [0.6, 0.8])
    skip = run(edges, pos, known=False, threshold=0.5, unknown_position="skip")
    assert np.all(np.isnan(skip.barycentre_m[[0, 2]]))
    np.testing.assert_array_equal(skip.u_r, 0.0)
    np.testing.assert_array_equal(skip.vulnerability, relay.vulnerability)
    known = run(edges, pos, threshold=0.5)
    np.testing.assert_allclose(known.barycentre_m[0], [6.0, 0.0])


def test_report_filtering_and_duplicates():
    # Receiver 0 (id 10) hears ids 11 and 12. Reports: 11 → 13 twice (one relay),
    # 12 → 13 (second relay), 99 → 14 (99 is no neighbour: ignored), 11 → 10 (self),
    # 11 → 11 (relay itself), 11 → 12 (a 1-hop neighbour: 1-hop, not 2-hop).
    nan = [np.nan, np.nan]
    res = robustness_control(
        [0, 0],
        [11, 12],
        [[1.0, 0.0], [0.0, 1.0]],
        [10],
        [0] * 7,
        [11, 11, 12, 99, 11, 11, 11],
        [13, 13, 13, 14, 10, 11, 12],
        [[2.0, 0.0], nan, [2.0, 2.0], nan, nan, nan, nan],
        1,
        beta=2,
        threshold=0.0,
    )
    assert res.n_pi.tolist() == [3]
    assert res.two_hop_id.tolist() == [13] and res.path_count.tolist() == [2]
    # Position of 13: mean of its finite report (2, 0), (2, 2) and the relay fallback (1, 0).
    np.testing.assert_allclose(res.barycentre_m[0], [5 / 3, 2 / 3])


def test_bad_input_is_rejected():
    base = dict(
        receiver=[0],
        neighbor_id=[1],
        offsets_m=[[1.0, 0.0]],
        own_id=[0],
        report_receiver=[0],
        relay_id=[1],
        reported_id=[2],
        reported_offset_m=[[2.0, 0.0]],
        n_receivers=1,
    )
    robustness_control(**base)
    with pytest.raises(ValueError, match="itself"):
        robustness_control(**{**base, "neighbor_id": [0]})
    with pytest.raises(ValueError, match="twice"):
        robustness_control(
            **{**base, "receiver": [0, 0], "neighbor_id": [1, 1], "offsets_m": np.ones((2, 2))}
        )
    with pytest.raises(ValueError, match="reported_offset_m"):
        robustness_control(**{**base, "reported_offset_m": [[2.0, 0.0, 0.0]]})
    for bad in (np.inf, -np.inf):  # also in a report the kernel would ignore
        offsets = [[2.0, 0.0], [0.0, bad]]
        with pytest.raises(ValueError, match="not inf"):
            robustness_control(**{**base, "report_receiver": [0, 0], "relay_id": [1, 9],
                                  "reported_id": [2, 2], "reported_offset_m": offsets})  # fmt: skip
    with pytest.raises(ValueError, match="report_receiver"):
        robustness_control(**{**base, "report_receiver": [1]})
    with pytest.raises(ValueError, match="beta"):
        robustness_control(**base, beta=-1)
    with pytest.raises(ValueError, match="threshold"):
        robustness_control(**base, threshold=[0.1, 0.2])
    with pytest.raises(ValueError, match="unknown_position"):
        robustness_control(**base, unknown_position="guess")
    with pytest.raises(ValueError, match="own_id"):
        robustness_control(**{**base, "own_id": [0, 1]})


def test_empty_inputs():
    z = np.zeros(0, np.int64)
    res = robustness_control(z, z, np.zeros((0, 3)), [5, 6], z, z, z, np.zeros((0, 3)), 2)
    np.testing.assert_array_equal(res.u_r, np.zeros((2, 3)))
    np.testing.assert_array_equal(res.vulnerability, 0.0)
    assert res.n_pi.tolist() == [0, 0] and res.two_hop_id.size == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_batched_equals_single_robot_calls(dim):
    pos, edges = layout(8, 30, dim)
    ids = np.random.default_rng(1).permutation(1000)[:30]  # arbitrary global ids
    rep = oracle_two_hop_reports(edges, pos)
    rep_off = rep.reported_offset_m.copy()
    rep_off[::3] = np.nan  # some positions unknown
    draws = np.random.default_rng(2).random(30)
    offsets = graph.edge_offsets(edges, pos)
    common = dict(beta=1, single_neighbor_vulnerable=True)
    batched = robustness_control(
        edges.receiver, ids[edges.sender], offsets, ids, rep.receiver,
        ids[rep.relay_id], ids[rep.reported_id], rep_off, 30, threshold=draws, **common,
    )  # fmt: skip
    for i in range(30):
        e = edges.receiver == i
        r = rep.receiver == i
        single = robustness_control(
            np.zeros(e.sum(), np.int64), ids[edges.sender[e]], offsets[e], ids[i : i + 1],
            np.zeros(r.sum(), np.int64), ids[rep.relay_id[r]], ids[rep.reported_id[r]],
            rep_off[r], 1, threshold=draws[i : i + 1], **common,
        )  # fmt: skip
        np.testing.assert_array_equal(single.u_r[0], batched.u_r[i])
        np.testing.assert_array_equal(single.barycentre_m[0], batched.barycentre_m[i])
        assert single.vulnerability[0] == batched.vulnerability[i]
        assert single.n_pi[0] == batched.n_pi[i]
        mine = batched.two_hop_receiver == i
        assert single.two_hop_id.tolist() == batched.two_hop_id[mine].tolist()
        assert single.path_count.tolist() == batched.path_count[mine].tolist()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), dim=st.sampled_from([2, 3]))
def test_relabel_and_row_order_do_not_matter(seed, dim):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 20))
    pos = rng.uniform(0, 35, size=(n, dim))
    edges = graph.range_edges(pos, 16.0)
    base = run(edges, pos, threshold=0.2)
    ids = rng.choice(10**9, size=n, replace=False)
    relabelled = run(edges, pos, ids=ids, threshold=0.2)
    np.testing.assert_array_equal(relabelled.vulnerability, base.vulnerability)
    np.testing.assert_allclose(relabelled.u_r, base.u_r, atol=1e-12)
    rep = oracle_two_hop_reports(edges, pos)
    pe, pr = rng.permutation(edges.n_edges), rng.permutation(rep.receiver.size)
    shuffled = robustness_control(
        edges.receiver[pe], edges.sender[pe], graph.edge_offsets(edges, pos)[pe], np.arange(n),
        rep.receiver[pr], rep.relay_id[pr], rep.reported_id[pr], rep.reported_offset_m[pr], n,
        threshold=0.2,
    )  # fmt: skip
    np.testing.assert_array_equal(shuffled.vulnerability, base.vulnerability)
    np.testing.assert_array_equal(shuffled.path_count, base.path_count)
    np.testing.assert_allclose(shuffled.u_r, base.u_r, atol=1e-12)
    assert np.all(np.isfinite(base.u_r))
    norms = np.linalg.norm(base.u_r, axis=1)
    assert np.all((np.abs(norms - 1) < 1e-12) | (norms == 0))


# --- The pre-optimisation kernel, kept as a bit-for-bit oracle -------------------------


def reference_robustness(rec, nbr, off, own, rr, relay, rep, rep_off, n, *, beta, thresholds,
                         single_neighbor_vulnerable, unknown_position):  # fmt: skip
    """The kernel as it was before it was optimised (np.unique over dense id ranks)."""
    rec, nbr, own, rr, relay, rep = (
        np.asarray(a, np.int64) for a in (rec, nbr, own, rr, relay, rep)
    )

    def lookup(sorted_keys, keys):
        if sorted_keys.size == 0:
            return np.zeros(keys.size, dtype=bool), np.zeros(keys.size, dtype=np.int64)
        pos = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
        return sorted_keys[pos] == keys, pos

    ids = np.unique(np.concatenate([own, nbr, relay, rep]))
    n_ids = max(int(ids.size), 1)
    nkey = rec * n_ids + np.searchsorted(ids, nbr)
    n_order = np.argsort(nkey, kind="stable")
    nkey_sorted = nkey[n_order]
    relay_dense = np.searchsorted(ids, relay)
    relay_found, relay_pos = lookup(nkey_sorted, rr * n_ids + relay_dense)
    relay_edge = n_order[relay_pos] if n_order.size else relay_pos
    valid = relay_found & (rep != own[rr]) & (rep != relay)
    rep_key = rr * n_ids + np.searchsorted(ids, rep)
    rep_is_one_hop, _ = lookup(nkey_sorted, rep_key)
    pi_keys = np.unique(np.concatenate([nkey, rep_key[valid]]))
    n_pi = np.bincount(pi_keys // n_ids, minlength=n).astype(np.int64)
    two = valid & ~rep_is_one_hop
    t_key = rep_key[two]
    triplets = np.unique(np.stack([t_key, relay_dense[two]], axis=1), axis=0)
    pair_keys, path_count = np.unique(triplets[:, 0], return_counts=True)
    n_pairs = pair_keys.size
    pair_rec = (pair_keys // n_ids).astype(np.int64)
    in_path = path_count <= beta
    n_two_hop = np.bincount(pair_rec, minlength=n).astype(np.int64)
    n_path = np.bincount(pair_rec[in_path], minlength=n).astype(np.int64)
    pos = rep_off[two]
    known = np.all(np.isfinite(pos), axis=1)
    if unknown_position == "relay":
        pos = np.where(known[:, None], pos, off[relay_edge[two]])
        known = np.ones_like(known)
    pair_idx = np.searchsorted(pair_keys, t_key)
    pos_sum = graph.segment_sum(np.where(known[:, None], pos, 0.0), pair_idx, n_pairs)
    pos_cnt = np.bincount(pair_idx, weights=known.astype(np.float64), minlength=n_pairs)
    pair_known = pos_cnt > 0
    pair_pos = pos_sum / np.where(pair_known, pos_cnt, 1.0)[:, None]
    members = in_path & pair_known
    q_sum = graph.segment_sum(pair_pos[members], pair_rec[members], n)
    q_cnt = np.bincount(pair_rec[members], minlength=n)
    barycentre = np.where((q_cnt > 0)[:, None], q_sum / np.maximum(q_cnt, 1)[:, None], np.nan)
    vulnerability = np.where(n_pi > 0, n_path / np.maximum(n_pi, 1), 0.0)
    n_neighbors = np.bincount(rec, minlength=n).astype(np.int64)
    single = n_neighbors == 1 if single_neighbor_vulnerable else np.zeros(n, dtype=bool)
    lone_offset = graph.segment_sum(np.where((n_neighbors[rec] == 1)[:, None], off, 0.0), rec, n)
    triggered = (vulnerability >= thresholds) | single

    def unit_rows(v):
        return _norm_and_unit(np.where(np.all(np.isfinite(v), axis=1)[:, None], v, 0.0))[1]

    u_r = np.where(
        single[:, None],
        unit_rows(lone_offset),
        np.where(triggered[:, None], unit_rows(barycentre), 0.0),
    )
    return RobustnessTerms(
        u_r, vulnerability, barycentre, thresholds, triggered, single, n_neighbors, n_pi,
        n_two_hop, n_path, pair_rec, ids[pair_keys % n_ids].astype(np.int64),
        path_count.astype(np.int64), in_path,
    )  # fmt: skip


def assert_bit_identical(mine, ref):
    for field in dataclasses.fields(RobustnessTerms):
        a, b = getattr(mine, field.name), getattr(ref, field.name)
        assert a.dtype == b.dtype and a.shape == b.shape, field.name
        if a.dtype.kind == "f":  # also tells -0.0 from 0.0 and compares NaN payloads
            assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), field.name
        else:
            assert np.array_equal(a, b), field.name


#: Internal paths the kernel may take (same answers): membership by a direct-address
#: table or by binary search; the order by a packed np.sort or by argsort; report rows
#: grouped by receiver in one block or in many.
PATHS = {
    "table": {"_TABLE_MAX_KEYS": robustness._TABLE_MAX_KEYS},
    "searchsorted": {"_TABLE_MAX_KEYS": 0},
    "argsort": {"_PACKED_KEY_MAX": 0},
    "blocks": {"_BLOCK_ROWS": 5},
    "blocks-searchsorted": {"_BLOCK_ROWS": 5, "_TABLE_MAX_KEYS": 0},
}


def messy_inputs(rng, n_max=40):
    """Random swarm with imperfect reports: lost, repeated, bogus rows, NaN offsets, any
    row order, arbitrary (also negative or huge) ids. Returns (args, kwargs)."""
    n = int(rng.integers(1, n_max))
    dim = int(rng.choice([2, 3]))
    pos = rng.uniform(0, rng.uniform(10, 80), (n, dim))
    edges = graph.range_edges(pos, 16.0)
    rep = oracle_two_hop_reports(edges, pos if rng.random() < 0.7 else None, dim=dim)
    ids = [np.arange(n), rng.choice(10**9, n, replace=False),
           rng.choice(np.arange(-50, 200), n, replace=False),
           rng.choice(2**62, n, replace=False)][int(rng.integers(4))]  # fmt: skip
    rr, relay, reported = rep.receiver, ids[rep.relay_id], ids[rep.reported_id]
    off = rep.reported_offset_m
    if rr.size:
        kept = rng.random(rr.size) < rng.uniform(0.5, 1.0)
        rr, relay, reported, off = rr[kept], relay[kept], reported[kept], off[kept]
    if rr.size and rng.random() < 0.5:  # the same report twice, maybe with another offset
        again = rng.integers(0, rr.size, int(rng.integers(1, rr.size + 1)))
        rr, relay, reported = (np.concatenate([a, a[again]]) for a in (rr, relay, reported))
        noise = rng.normal(0, 1, (again.size, dim)) * (rng.random((again.size, 1)) < 0.5)
        off = np.concatenate([off, off[again] + noise])
    if rng.random() < 0.5:  # relays that are no neighbour, arbitrary reported robots
        k = int(rng.integers(1, 10))
        rr = np.concatenate([rr, rng.integers(0, n, k)])
        relay = np.concatenate([relay, rng.choice(ids, k)])
        reported = np.concatenate([reported, rng.choice(ids, k)])
        off = np.concatenate([off, rng.normal(0, 5, (k, dim))])
    off = off.copy()
    off[rng.random(rr.size) < rng.uniform(0, 0.5)] = np.nan
    off[rng.random(rr.size) < 0.05, 0] = -0.0
    e_rec, e_nbr, e_off = edges.receiver, ids[edges.sender], graph.edge_offsets(edges, pos)
    if rng.random() < 0.5:
        pe = rng.permutation(e_rec.size)
        e_rec, e_nbr, e_off = e_rec[pe], e_nbr[pe], e_off[pe]
    order = rng.integers(3)  # rows as built, shuffled, or grouped by receiver again
    if order:
        pr = rng.permutation(rr.size) if order == 1 else np.argsort(rr, kind="stable")
        rr, relay, reported, off = rr[pr], relay[pr], reported[pr], off[pr]
    kwargs = dict(
        beta=int(rng.integers(0, 4)),
        threshold=rng.random(n),
        single_neighbor_vulnerable=bool(rng.random() < 0.5),
        unknown_position=str(rng.choice(["relay", "skip"])),
    )
    return (e_rec, e_nbr, e_off, ids, rr, relay, reported, off, n), kwargs


def reference_of(args, kwargs):
    kw = dict(kwargs, thresholds=kwargs["threshold"])
    del kw["threshold"]
    return reference_robustness(*args, **kw)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_bit_identical_to_reference_on_every_path(seed):
    args, kwargs = messy_inputs(np.random.default_rng(seed))
    ref = reference_of(args, kwargs)
    for patches in PATHS.values():
        with mock.patch.multiple(robustness, **patches):
            assert_bit_identical(robustness_control(*args, **kwargs), ref)
    ids = args[3]
    if ids.min() >= 0 and ids.max() < 2**40:
        span = int(ids.max()) + 1 + int(np.random.default_rng(seed).integers(0, 100))
        assert_bit_identical(robustness_control(*args, **kwargs, id_span=span), ref)


@pytest.mark.parametrize("path", list(PATHS))
@pytest.mark.parametrize("known", [True, False])
def test_bit_identical_to_reference_on_a_dense_swarm(path, known):
    n = 400  # uniform, ~15 neighbours each, as in benchmarks/kernels.py
    pos = np.random.default_rng(7).uniform(0, np.sqrt(n * np.pi * 256 / 15), (n, 2))
    edges = graph.range_edges(pos, 16.0)
    rep = oracle_two_hop_reports(edges, pos if known else None)
    args = (edges.receiver, edges.sender, graph.edge_offsets(edges, pos), np.arange(n),
            rep.receiver, rep.relay_id, rep.reported_id, rep.reported_offset_m, n)  # fmt: skip
    kwargs = dict(beta=1, threshold=0.5, single_neighbor_vulnerable=True, unknown_position="relay")
    ref = reference_of(args, {**kwargs, "threshold": np.full(n, 0.5)})
    assert ref.n_path.sum() > 0 and ref.path_count.max() > 1  # not vacuous
    with mock.patch.multiple(robustness, **PATHS[path]):
        assert_bit_identical(robustness_control(*args, **kwargs), ref)
        assert_bit_identical(robustness_control(*args, **kwargs, id_span=n), ref)


def test_hundreds_of_neighbours():
    # A hub hearing 300 robots (slots beyond a byte), each of which hears 2 more.
    angle = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    ring = 10.0 * np.column_stack([np.cos(angle), np.sin(angle)])
    outer = np.concatenate([ring * 1.05, ring * 1.1])
    pos = np.vstack([[0.0, 0.0], ring, outer])
    rec = np.concatenate([np.zeros(300, np.int64), 1 + np.arange(300), 1 + np.arange(300)])
    snd = np.concatenate([1 + np.arange(300), 301 + np.arange(300), 601 + np.arange(300)])
    edges = graph.EdgeList.from_pairs(np.r_[rec, snd], np.r_[snd, rec], pos.shape[0])
    args = (edges.receiver, edges.sender, graph.edge_offsets(edges, pos), np.arange(901))
    rep = oracle_two_hop_reports(edges, pos)
    args += (rep.receiver, rep.relay_id, rep.reported_id, rep.reported_offset_m, 901)
    kwargs = dict(beta=1, threshold=0.5, single_neighbor_vulnerable=False, unknown_position="relay")
    ref = reference_of(args, {**kwargs, "threshold": np.full(901, 0.5)})
    assert ref.n_two_hop[0] == 600 and ref.n_neighbors[0] == 300
    for patches in PATHS.values():
        with mock.patch.multiple(robustness, **patches):
            assert_bit_identical(robustness_control(*args, **kwargs), ref)


def test_id_span_is_checked():
    base = dict(
        receiver=[0, 0], neighbor_id=[1, 2], offsets_m=[[1.0, 0.0], [0.0, 1.0]], own_id=[0],
        report_receiver=[0, 0], relay_id=[1, 2], reported_id=[3, 3],
        reported_offset_m=[[2.0, 0.0], [1.0, 1.0]], n_receivers=1,
    )  # fmt: skip
    plain = robustness_control(**base)
    assert plain.two_hop_id.tolist() == [3] and plain.path_count.tolist() == [2]
    assert_bit_identical(robustness_control(**base, id_span=4), plain)
    assert_bit_identical(robustness_control(**base, id_span=10**12), plain)
    with pytest.raises(ValueError, match=r"id_span=3\).*\[0, 3\]"):
        robustness_control(**base, id_span=3)  # reported id 3 is outside [0, 3)
    with pytest.raises(ValueError, match="id_span"):
        robustness_control(**{**base, "relay_id": [1, -2]}, id_span=4)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="id_span must be a positive integer"):
            robustness_control(**base, id_span=bad)
    # 1 receiver · 2**62 ids · 4 relay slots (degree 2) overflows int64.
    with pytest.raises(ValueError, match="exceeds int64"):
        robustness_control(**base, id_span=2**62)
    assert_bit_identical(robustness_control(**base, id_span=2**60), plain)


def test_negative_and_huge_ids_use_dense_ranks():
    pos, edges = layout(11, 25, 2)
    base = run(edges, pos, threshold=0.3)
    extreme = np.concatenate([[-(2**63)], np.arange(23), [2**63 - 1]])  # increasing
    for ids in (np.arange(25) - 12, 2**62 + 7 * np.arange(25), -(2**62) + np.arange(25), extreme):
        relabelled = run(edges, pos, ids=ids, threshold=0.3)
        assert relabelled.two_hop_id.tolist() == ids[base.two_hop_id].tolist()
        np.testing.assert_array_equal(relabelled.path_count, base.path_count)
        np.testing.assert_array_equal(relabelled.u_r, base.u_r)
