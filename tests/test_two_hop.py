"""The compiled 2-hop store and u_r (law/two_hop.py) against the reference kernels.

The reference is the NeighborCache of reports + law.robustness.robustness_control (the
numpy kernel, itself tested against hand-built graphs in test_law_robustness.py). Every
comparison here is exact (bit for bit): the compiled kernels add the same numbers in the
same order.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.law import robustness_control
from swarmlink.law.two_hop import (
    TwoHopStore,
    _build_groups,
    _build_index,
    _compacted_store,
    _first_at_least,
    _main_index,
    _slot_hash,
    merge_chunks,
    merge_chunks_and_robustness,
    robustness_from_store,
)
from swarmlink.runtime.cache import NeighborCache
from swarmlink.sim import build as sim_build
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario

# -- kernel level -----------------------------------------------------------------------


def _random_chunks(rng, n, span, m, n_msgs, nan_fraction=0.0):
    """Delivered chunks grouped by receiver: (receiver, relay, chunk row) + chunk table."""
    n_chunks = max(1, n_msgs // 3)
    reported = rng.integers(0, span, (n_chunks, m))
    reported[rng.random((n_chunks, m)) < 0.2] = -1  # empty slots
    offsets = rng.normal(0.0, 10.0, (n_chunks, m, 2))
    offsets[rng.random((n_chunks, m)) < nan_fraction] = np.nan
    receiver = np.sort(rng.integers(0, n, n_msgs))
    relay = rng.integers(0, span, n_msgs)
    chunk = rng.integers(0, n_chunks, n_msgs)
    return receiver, relay, chunk, reported, offsets


def _reference_merge(cache, span, receiver, relay, chunk, reported, offsets, step):
    """The chunks as report rows (message, then entry order) merged into the cache."""
    valid = reported[chunk] >= 0
    m = reported.shape[1]
    rec = np.repeat(receiver, m)[valid.ravel()]
    rel = np.repeat(relay, m)[valid.ravel()]
    rep = reported[chunk][valid]
    return cache.merge(rec, rel * span + rep, offsets[chunk][valid], step)


def _as_reference_rows(store: TwoHopStore, cutoff: int):
    """The store's live rows as the reference cache orders them (receiver, relay, id)."""
    full = store.compacted(cutoff)
    rec, relay, rep = full.rows()
    order = np.lexsort((rep, relay, rec))
    return rec[order], relay[order], rep[order], full.values[order], full.arrived[order]


@pytest.mark.parametrize("seed", range(6))
def test_merge_chunks_holds_what_the_reference_cache_holds(seed):
    rng = np.random.default_rng(seed)
    n, span, m, max_age = 40, 60, int(rng.integers(1, 13)), int(rng.integers(1, 6))
    store = TwoHopStore.empty(span)
    cache = NeighborCache.empty(2)
    for step in range(25):
        parts = _random_chunks(rng, n, span, m, int(rng.integers(0, 300)))
        if parts[0].size:
            store = merge_chunks(store, *parts, step, max_age)
            cache = _reference_merge(cache, span, *parts, step)
        cutoff = step - max_age
        live = cache.purge(cutoff)
        rec, relay, rep, vals, arrived = _as_reference_rows(store, cutoff)
        np.testing.assert_array_equal(rec, live.receiver)
        np.testing.assert_array_equal(relay * span + rep, live.sender)
        np.testing.assert_array_equal(vals, live.values)
        np.testing.assert_array_equal(arrived, live.arrived)


def test_a_receiver_with_more_entries_than_a_block_widens_the_row_bits():
    """6 000 chunks of 12 entries to one robot in one step (72 000 rows > 2**16)."""
    rng = np.random.default_rng(7)
    receiver, relay, chunk, reported, offsets = _random_chunks(rng, 2, 9000, 12, 6000)
    receiver[:] = 0
    store = merge_chunks(TwoHopStore.empty(9000), receiver, relay, chunk, reported, offsets, 0, 5)
    live = _reference_merge(NeighborCache.empty(2), 9000, receiver, relay, chunk, reported,
                            offsets, 0)  # fmt: skip
    _, rel, rep, vals, _ = _as_reference_rows(store, -5)
    np.testing.assert_array_equal(rel * 9000 + rep, live.sender)
    np.testing.assert_array_equal(vals, live.values)


def test_repeated_arrival_in_one_step_last_wins():
    span = 10
    reported = np.array([[3, -1], [3, -1]])
    offsets = np.array([[[1.0, 2.0], [0, 0]], [[5.0, 6.0], [0, 0]]])
    # Receiver 0 hears relay 7 twice (two packets in one step): the later one wins.
    store = merge_chunks(
        TwoHopStore.empty(span), np.array([0, 0]), np.array([7, 7]), np.array([0, 1]),
        reported, offsets, 4, 30,
    )  # fmt: skip
    assert store.size == 1
    np.testing.assert_array_equal(store.compacted().values, [[5.0, 6.0]])


def _random_table(rng, n, span, own, p_out=0.2, dim=2):
    rows = []
    for i in range(n):
        nb = rng.choice(np.delete(np.arange(span), own[i]), rng.integers(0, 8), replace=False)
        rows += [(i, j) for j in np.sort(nb)]
    rows = np.array(rows, dtype=np.int64).reshape(-1, 2)
    off = rng.normal(0.0, 8.0, (rows.shape[0], 3))
    if dim == 2:
        off[:, 2] = 0.0
    in_range = rng.random(rows.shape[0]) >= p_out
    return rows[:, 0], rows[:, 1], off, in_range


def _reference_robustness(
    cache, span, step, max_age, tab_rec, tab_snd, tab_off, in_range, own, dim, beta,
    thresholds, single, unknown,
):  # fmt: skip
    """robustness_control on the reference cache, fed as LawProgram._robustness feeds it."""
    n = own.size
    relay, reported = cache.sender // span, cache.sender % span
    key_tab = tab_rec * (1 << 32) + tab_snd
    key_rel = cache.receiver * (1 << 32) + relay
    pos = np.minimum(np.searchsorted(key_tab, key_rel), key_tab.size - 1)
    keep = np.flatnonzero((key_tab[pos] == key_rel) & (cache.arrived >= step - max_age))
    pos = pos[keep]
    offset = np.empty((keep.size, dim))
    offset[:, :2] = tab_off[pos, :2] + cache.values[keep]
    if dim == 3:
        offset[:, 2] = tab_off[pos, 2]
    return robustness_control(
        tab_rec[in_range], tab_snd[in_range], tab_off[in_range][:, :dim], own,
        cache.receiver[keep], relay[keep], reported[keep], offset, n, beta=beta,
        threshold=thresholds, single_neighbor_vulnerable=single, unknown_position=unknown,
        id_span=span,
    )  # fmt: skip


@pytest.mark.parametrize("seed", range(8))
def test_robustness_from_store_equals_robustness_control(seed):
    rng = np.random.default_rng(100 + seed)
    n, span = 30, 45
    dim = 3 if seed % 4 == 3 else 2
    own = rng.permutation(span)[:n]
    beta = int(rng.integers(0, 3))
    single = bool(seed % 2)
    unknown = "skip" if seed % 3 == 2 else "relay"
    max_age = 3
    store = TwoHopStore.empty(span)
    cache = NeighborCache.empty(2)
    for step in range(8):
        parts = _random_chunks(rng, n, span, 6, 200, nan_fraction=0.1)
        store = merge_chunks(store, *parts, step, max_age)
        cache = _reference_merge(cache, span, *parts, step)
    tab_rec, tab_snd, tab_off, in_range = _random_table(rng, n, span, own, dim=dim)
    thresholds = rng.random(n)
    u_r, nu = robustness_from_store(
        store, step, max_age, tab_rec, tab_snd, tab_off, in_range, own, dim=dim, beta=beta,
        thresholds=thresholds, single_neighbor_vulnerable=single, unknown_position=unknown,
    )  # fmt: skip

    ref = _reference_robustness(
        cache, span, step, max_age, tab_rec, tab_snd, tab_off, in_range, own, dim, beta,
        thresholds, single, unknown,
    )  # fmt: skip
    np.testing.assert_array_equal(u_r, ref.u_r)
    np.testing.assert_array_equal(nu, ref.vulnerability)
    assert np.any(u_r != 0.0)  # the case is not trivial


@pytest.mark.parametrize("beta", [0, 1, 2, 50])
@pytest.mark.parametrize("unknown", ["relay", "skip"])
def test_groups_split_between_main_and_delta_add_positions_in_relay_order(beta, unknown):
    """u_r walks main's groups merged with the delta's rows: a reported robot whose
    relays sit partly in main, partly in the delta (new relays after a compaction),
    only in the delta, or only in expired rows, sums its positions in relay order as
    the reference does (offsets of very different magnitudes: the order shows)."""
    rng = np.random.default_rng(beta + len(unknown))
    n, span, max_age = 12, 40, 4
    own = rng.permutation(span)[:n]
    store = TwoHopStore.empty(span)
    cache = NeighborCache.empty(2)
    split = 0
    for step in range(7):  # step 0 compacts; later steps' new keys stay in the delta
        parts = list(_random_chunks(rng, n, span, 8, 40, nan_fraction=0.15))
        big = rng.random(parts[4].shape) < 0.3
        parts[4] = np.where(big, parts[4] * 1e16, parts[4])
        parts = tuple(parts)
        store = merge_chunks(store, *parts, step, max_age)
        cache = _reference_merge(cache, span, *parts, step)
        split += store.delta_key.size > 0 and store.key.size > 0
        tab_rec, tab_snd, tab_off, in_range = _random_table(rng, n, span, own, p_out=0.1)
        thresholds = rng.random(n) * 0.3
        for single in (False, True):
            u_r, nu = robustness_from_store(
                store, step, max_age, tab_rec, tab_snd, tab_off, in_range, own, beta=beta,
                thresholds=thresholds, single_neighbor_vulnerable=single,
                unknown_position=unknown,
            )  # fmt: skip
            ref = _reference_robustness(
                cache, span, step, max_age, tab_rec, tab_snd, tab_off, in_range, own, 2,
                beta, thresholds, single, unknown,
            )  # fmt: skip
            np.testing.assert_array_equal(u_r, ref.u_r)
            np.testing.assert_array_equal(nu, ref.vulnerability)
    assert split >= 5


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("seed", range(4))
def test_merge_and_robustness_in_one_pass_equal_the_two_calls(seed, threads):
    """merge_chunks_and_robustness (what the law program calls) = merge_chunks, then
    robustness_from_store on the new store, bit for bit — over steps that reuse main's
    index, compact it, refresh delta rows, and repeat keys within a step."""
    rng = np.random.default_rng(500 + seed)
    n, span, max_age = 35, 50, int(rng.integers(1, 5))
    own = rng.permutation(span)[:n]
    one = two = TwoHopStore.empty(span)
    for step in range(23):
        parts = _random_chunks(rng, n, span, int(rng.integers(1, 9)), int(rng.integers(0, 250)),
                               nan_fraction=0.05)  # fmt: skip
        tab_rec, tab_snd, tab_off, in_range = _random_table(rng, n, span, own)
        kw = dict(dim=2, beta=int(rng.integers(0, 3)), thresholds=rng.random(n),
                  single_neighbor_vulnerable=bool(step % 2), threads=threads)  # fmt: skip
        table = (tab_rec, tab_snd, tab_off, in_range, own)
        one, u_r, nu = merge_chunks_and_robustness(one, *parts, step, max_age, *table, **kw)
        if parts[0].size:
            two = merge_chunks(two, *parts, step, max_age, threads=threads)
        want_u, want_nu = robustness_from_store(two, step, max_age, *table, **kw)
        np.testing.assert_array_equal(u_r, want_u)
        np.testing.assert_array_equal(nu, want_nu)
        a, b = one.compacted(step - max_age), two.compacted(step - max_age)
        np.testing.assert_array_equal(a.key, b.key)
        np.testing.assert_array_equal(a.values, b.values)
        np.testing.assert_array_equal(a.arrived, b.arrived)


@pytest.mark.parametrize("ahead", [1, 2, 5])
def test_prefetching_rows_ahead_changes_nothing(monkeypatch, ahead):
    """Prefetching rows and chunks (on for large stores and chunk tables only) is a
    hint: the same stores, u_r and ν."""
    from swarmlink.law import two_hop

    runs = []
    for on in (False, True):
        monkeypatch.setattr(two_hop, "_PREFETCH_MIN_ROWS", 0 if on else 1 << 62)
        monkeypatch.setattr(two_hop, "_PREFETCH_CHUNKS_MIN_BYTES", 0 if on else 1 << 62)
        monkeypatch.setattr(two_hop, "_PREFETCH_AHEAD", ahead)
        rng = np.random.default_rng(77)
        n, span, max_age = 30, 50, 3
        own = rng.permutation(span)[:n]
        store = TwoHopStore.empty(span)
        out = []
        for step in range(14):
            parts = _random_chunks(rng, n, span, 6, int(rng.integers(0, 200)), nan_fraction=0.05)
            table = (*_random_table(rng, n, span, own), own)
            store, u_r, nu = merge_chunks_and_robustness(
                store, *parts, step, max_age, *table, beta=1, thresholds=rng.random(n),
                threads=1 + step % 2,
            )  # fmt: skip
            full = store.compacted(step - max_age)
            out.append((u_r, nu, full.key, full.values, full.arrived))
        runs.append(out)
    for a, b in zip(*runs, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_main_index_finds_every_row_of_its_receiver():
    rng = np.random.default_rng(11)
    span = 300
    key = np.unique(rng.integers(0, 40 * span * span, 5000))
    key = key[(key // (span * span)) != 7]  # a receiver without rows
    row_start, slot_base, index = _build_index(key, span)
    receiver = key // (span * span)
    np.testing.assert_array_equal(
        row_start, np.searchsorted(key, np.arange(row_start.size) * span * span)
    )
    sizes = np.diff(slot_base)
    rows = np.diff(row_start)
    assert np.all((sizes == 0) == (rows == 0)) and np.all(sizes >= 2 * rows)
    assert np.all(sizes & (sizes - 1) == 0)  # powers of two
    for r in range(key.size):
        i = receiver[r]
        base, mask = slot_base[i], slot_base[i + 1] - slot_base[i] - 1
        h = _slot_hash(key[r] - i * span * span) & mask
        while index[base + h] != r:  # probing from the hash slot reaches the row
            assert index[base + h] >= 0
            h = (h + 1) & mask
    assert np.sort(index[index >= 0]).tolist() == list(range(key.size))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-5, 5), max_size=12),
    st.integers(-7, 7),
    st.integers(0, 13),
    st.integers(0, 13),
)
def test_first_at_least_is_searchsorted_of_the_slice(values, x, lo, hi):
    """The delta lookup's bisection: ``lo + searchsorted(a[lo:hi], x)`` (left side),
    ties, empty and out-of-range slices included."""
    a = np.sort(np.array(values, dtype=np.int64))
    lo, hi = min(lo, a.size), min(hi, a.size)
    hi = max(hi, lo)
    assert _first_at_least(a, lo, hi, np.int64(x)) == lo + np.searchsorted(a[lo:hi], x)


def _reference_groups(key, span, n_recv):
    """numpy reference of _build_groups: runs of equal (receiver, reported)."""
    pair = key // span
    starts = np.flatnonzero(np.diff(pair, prepend=-1) != 0) if key.size else np.zeros(0, int)
    receiver = pair[starts] // span
    first = np.searchsorted(receiver, np.arange(n_recv + 1))
    return first, np.append(starts, key.size), pair[starts] % span


@pytest.mark.parametrize("span", [1, 2, 7, 300, 65_537, 1 << 20])
def test_main_groups_are_the_runs_of_one_reported_robot(span):
    rng = np.random.default_rng(span)
    n_recv = 40
    if span == 1:
        key = np.arange(n_recv, dtype=np.int64)
    else:
        # Dense runs, ids at both ends of the span (0, span - 1) and empty receivers.
        rec = rng.integers(0, n_recv, 4000)
        rep = rng.choice([0, 1, span - 1, span - 2, *rng.integers(0, span, 6)], 4000) % span
        relay = rng.choice([0, span - 1, *rng.integers(0, span, 5)], 4000) % span
        key = np.unique((rec * span + rep) * span + relay)
        key = key[(key // (span * span)) % 9 != 4]
    row_start = _build_index(key, span)[0]
    got = _build_groups(key, span, row_start)
    want = _reference_groups(key, span, row_start.size - 1)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    empty = np.zeros(0, np.int64)
    for a, b in zip(_build_groups(empty, span, _build_index(empty, span)[0]),
                    _reference_groups(empty, span, 0), strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)


def _random_store(rng, span, n_recv, rows, delta_rows, steps):
    """A main table and a disjoint delta, arrival steps in [0, steps)."""
    span2 = span * span
    keys = np.unique(rng.integers(0, n_recv * span2, rows + delta_rows))
    keys = keys[(keys // span2) % 7 != 3]  # receivers without rows
    in_delta = rng.random(keys.size) < delta_rows / max(rows + delta_rows, 1)
    k, dk = keys[~in_delta], keys[in_delta]
    return TwoHopStore(
        k, rng.normal(0.0, 5.0, (k.size, 2)), rng.integers(0, steps, k.size), span,
        dk, rng.normal(0.0, 5.0, (dk.size, 2)), rng.integers(0, steps, dk.size),
    )  # fmt: skip


@pytest.mark.parametrize("in_place", [True, False])
@pytest.mark.parametrize("span", [3, 50, 1 << 20])
@pytest.mark.parametrize("expire", ["none", "few", "many", "all"])
def test_compaction_in_place_equals_union_and_a_fresh_index(monkeypatch, span, expire, in_place):
    """_compacted_store (what merges call) folds the delta in — over the store's own
    buffers, or (small tables) into fresh arrays in one call: its live rows are
    compacted()'s, its index is _main_index of its keys, and expired main rows stay
    only while they are few (skipped when read). Repeated compactions reuse and grow
    the buffers; arrays the store does not own are not written."""
    from swarmlink.law import two_hop

    monkeypatch.setattr(two_hop, "_IN_PLACE_MIN_ROWS", 0 if in_place else 1 << 62)
    rng = np.random.default_rng(span + len(expire))
    store = _random_store(rng, span, 30, 3000, 200, 100)
    given = (store.key.copy(), store.values.copy(), store.arrived.copy())
    cutoff = {"none": 0, "few": 1, "many": 30, "all": 100}[expire]
    for round_ in range(4):
        want = store.compacted(cutoff)
        got = _compacted_store(store, cutoff)
        live = got.arrived >= cutoff
        np.testing.assert_array_equal(got.key[live], want.key)
        np.testing.assert_array_equal(got.values[live], want.values)
        np.testing.assert_array_equal(got.arrived[live], want.arrived)
        assert live.sum() >= live.size - max(store.key.size // 64, 0)
        assert got.delta_key.size == 0 and (got.buffers is not None) == in_place
        for a, b in zip(got.index, _main_index(got.key, span), strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        if round_ == 0:  # the caller's arrays: read, never written
            for a, b in zip((store.key, store.values, store.arrived), given, strict=True):
                np.testing.assert_array_equal(a, b)
        # A new delta (more rows each round: the buffers grow), then compact again.
        fresh = _random_store(rng, span, 34, 0, 400 * (round_ + 1), 100)
        dk = np.setdiff1d(fresh.delta_key, got.key)
        pick = np.isin(fresh.delta_key, dk)
        store = replace(
            got, delta_key=dk, delta_values=fresh.delta_values[pick],
            delta_arrived=fresh.delta_arrived[pick],
        )  # fmt: skip
    empty = _compacted_store(TwoHopStore.empty(span), cutoff)
    assert empty.key.size == 0 and empty.index[0].tolist() == [0]


# -- in the engine: whole runs, compiled vs reference ----------------------------------

_CASES = {
    "large-swarm, loss 20 %, failures": (
        "large-swarm",
        150,
        ["radio.channel.loss_prob=0.2", "failures.kind=exponential",
         "failures.target_fraction=0.3"],
        {},
    ),
    "stochastic threshold, β = 2, single-neighbour rule, reports age out fast": (
        "large-swarm",
        120,
        ["law.threshold=\"stochastic\"", "law.beta=2", "law.single_neighbor_vulnerable=true"],
        {"report_max_age_steps": 2},
    ),
    "u_r every 3 steps, latency": (
        "large-swarm",
        100,
        ["law.robustness_every_steps=3", "radio.channel.frame_overhead_s=0.05"],
        {},
    ),
    "ghedini-2017 (flooded-state estimator), targeted failures": (
        "ghedini-2017",
        None,
        ["failures.kind=targeted", "failures.targeted_count=3", "failures.targeted_time_s=2"],
        {},
    ),
}  # fmt: skip


def _engine(monkeypatch, preset, n, overrides, law_changes):
    over = list(overrides)
    if n is not None:
        side = math.sqrt(n / (1000 / 220.0**2))
        over += [
            f"robots.count={n}",
            f"robots.arena_m=[{side:.3f}, {side:.3f}]",
            "robots.require_connected=false",
        ]
    scenario = load_scenario(preset, over)
    engines = {}
    original = sim_build._law_params
    for kernel in ("compiled", "reference"):

        def params(sc, budget, kernel=kernel):
            return replace(original(sc, budget), two_hop_kernel=kernel, **law_changes)

        monkeypatch.setattr(sim_build, "_law_params", params)
        engines[kernel] = build_engine(scenario)
    monkeypatch.setattr(sim_build, "_law_params", original)
    return engines["compiled"], engines["reference"]


@pytest.mark.parametrize("case", list(_CASES))
def test_engine_runs_identical_with_compiled_and_reference_kernels(monkeypatch, case):
    preset, n, overrides, law_changes = _CASES[case]
    fast, ref = _engine(monkeypatch, preset, n, overrides, law_changes)
    assert isinstance(fast.law_state.reports, TwoHopStore)
    assert isinstance(ref.law_state.reports, NeighborCache)
    moved = False
    for _ in range(45):
        a, b = fast.step(), ref.step()
        np.testing.assert_array_equal(a.positions_m, b.positions_m)
        np.testing.assert_array_equal(
            fast.last_law_output.velocity_mps, ref.last_law_output.velocity_mps
        )
        np.testing.assert_array_equal(
            fast.last_law_output.vulnerability, ref.last_law_output.vulnerability
        )
        moved |= bool(np.any(fast.law_state.last_u_r != 0.0))
    np.testing.assert_array_equal(fast.positions, ref.positions)
    assert moved  # u_r acted in the run


def test_ids_beyond_16_bits_run_with_32_bit_ids_on_the_wire():
    ids = list(range(100_000, 100_060))
    small = load_scenario("large-swarm", ["robots.count=60", "robots.arena_m=[54.0, 54.0]"])
    wide = load_scenario(
        "large-swarm", ["robots.count=60", "robots.arena_m=[54.0, 54.0]", f"robots.ids={ids}"]
    )
    e_small, e_wide = build_engine(small), build_engine(wide)
    assert not e_small.law.params.wide_ids and e_wide.law.params.wide_ids
    # 12-byte chunk entries instead of 10: fewer fit the same packet.
    assert e_wide.law.chunk_layout.itemsize == 12 and e_small.law.chunk_layout.itemsize == 10
    assert e_wide.law.plan.chunk_size < e_small.law.plan.chunk_size
    assert e_wide.law.plan.total_bytes <= small.radio.stack.payload_budget_bytes
    for _ in range(20):
        record = e_wide.step()
    assert record.table.count > 0 and int(record.table.sender.min()) >= 100_000
    assert np.any(e_wide.law_state.last_u_r != 0.0)
    assert e_wide.law_state.reports.size > 0


@pytest.mark.parametrize(
    "extra",
    [
        (),
        # u_r every 3rd step, a fixed threshold, robots failing: other draw orders.
        ("law.robustness_every_steps=3", "law.threshold=0.4", 'failures.kind="exponential"',
         "failures.target_fraction=0.3", "duration_s=3.0"),
    ],
)  # fmt: skip
def test_threads_give_the_same_run(extra, monkeypatch):
    """The 2-hop kernels split over threads (receivers, arrival blocks), and the step's
    2-hop pass beside the estimator, change nothing."""
    side = math.sqrt(300 / (1000 / 220.0**2))
    scenario = load_scenario(
        "large-swarm",
        ["robots.count=300", f"robots.arena_m=[{side:.3f}, {side:.3f}]",
         "robots.require_connected=false", "radio.channel.loss_prob=0.1", *extra],
    )  # fmt: skip
    import threading

    from swarmlink.runtime.law_program import LawProgram

    one, two = build_engine(scenario), build_engine(scenario, threads=2)
    assert two.law.threads == 2
    where = []
    store = LawProgram._store_reports

    def recorded(self, *args):
        where.append((self.threads, threading.current_thread().name))
        return store(self, *args)

    monkeypatch.setattr(LawProgram, "_store_reports", recorded)
    for _ in range(25):
        one.step(), two.step()
        np.testing.assert_array_equal(one.positions, two.positions)
        np.testing.assert_array_equal(one.law_state.last_u_r, two.law_state.last_u_r)
        np.testing.assert_array_equal(
            one.last_law_output.vulnerability, two.last_law_output.vulnerability
        )
    # Once chunks flow (from step 2), the threaded program's pass runs on its thread.
    beside = [name for threads, name in where if threads == 2 and name != "MainThread"]
    assert len(beside) >= 23 and all(name.startswith("two-hop-step") for name in beside)
    assert all(name == "MainThread" for threads, name in where if threads == 1)
    a, b = one.law_state.reports.compacted(), two.law_state.reports.compacted()
    np.testing.assert_array_equal(a.key, b.key)
    np.testing.assert_array_equal(a.values, b.values)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_store_compacts_from_its_own_rows_not_stale_buffers(how):
    # A large store's main lives in buffers that compactions rewrite in place. A copy
    # (pickle, deepcopy) has main and the buffers as separate arrays: merges refresh
    # the copy's main, so its next compaction must not start from the old buffers.
    import copy
    import pickle

    rng = np.random.default_rng(0)
    span, width, chunks = 300, 20, 600
    steps = []
    for _ in range(40):
        receiver = np.sort(rng.integers(0, span, chunks))
        relay = rng.integers(0, span, chunks)
        reported = rng.integers(0, span, (chunks, width))
        offsets = rng.normal(size=(chunks, width, 2))
        steps.append((receiver, relay, np.arange(chunks), reported, offsets))

    def run(copy_at=None):
        store = TwoHopStore.empty(span)
        for k, (receiver, relay, chunk, reported, offsets) in enumerate(steps, start=1):
            store = merge_chunks(store, receiver, relay, chunk, reported, offsets, k, 15)
            if k == copy_at:
                store = (
                    pickle.loads(pickle.dumps(store)) if how == "pickle" else copy.deepcopy(store)
                )
        return store.compacted()

    plain, copied = run(), run(copy_at=21)  # just after the step-20 compaction
    assert plain.key.size >= 2**14  # large enough for the in-place compaction
    np.testing.assert_array_equal(copied.key, plain.key)
    np.testing.assert_array_equal(copied.values, plain.values)
    np.testing.assert_array_equal(copied.arrived, plain.arrived)


@pytest.mark.parametrize("bad", [-1, 5])
def test_a_chunk_number_outside_the_chunk_rows_is_an_error_not_a_stray_read(bad):
    # The kernel reads chunk rows without bounds checks: the caller's numbers are checked.
    reported = np.zeros((5, 3), dtype=np.int64)
    offsets = np.zeros((5, 3, 2))
    args = (np.array([0]), np.array([1]), np.array([bad]), reported, offsets)
    with pytest.raises(ValueError, match=r"message_chunk must lie in \[0, 5\)"):
        merge_chunks(TwoHopStore.empty(8), *args, 0, 3)


@pytest.mark.parametrize("beta", [1, 2])
def test_a_group_with_one_relay_in_main_and_one_in_the_delta_counts_both(beta):
    # Robot 5 is reported by relay 1 at step 0 (step 0 compacts: main) and by relay 2 at
    # step 1 (a new key: the delta). Relays 1 and 2 are the receiver's in-range
    # neighbours, so robot 5 has c = 2 relays: a path for β = 2, none for β = 1.
    span = 10
    reported = np.array([[5]])
    offsets = np.array([[[1.0, 0.0]]])
    store = TwoHopStore.empty(span)
    for step, relay in [(0, 1), (1, 2)]:
        store = merge_chunks(
            store, np.array([0]), np.array([relay]), np.array([0]), reported, offsets, step, 5
        )
    assert store.key.size == 1 and store.delta_key.size == 1  # one relay in each
    table = (np.array([0, 0]), np.array([1, 2]), np.array([[3.0, 0.0, 0.0], [0.0, 3.0, 0.0]]))
    _, nu = robustness_from_store(
        store, 1, 5, *table, np.array([True, True]), np.array([0]),
        beta=beta, thresholds=np.array([2.0]),
    )  # fmt: skip
    # ν = paths / (1-hop neighbours + 2-hop robots) = (c <= β) / (2 + 1)
    assert nu[0] == pytest.approx((1.0 if 2 <= beta else 0.0) / 3.0)


def test_an_error_beside_the_threaded_2_hop_pass_waits_for_it(monkeypatch):
    """With threads, the 2-hop pass runs beside the estimator; if the estimator's side
    fails, the step waits for the pass (which rewrites the store's buffers) before it
    raises: nothing is left running on the state the caller still holds."""
    import threading
    import time

    from swarmlink.runtime import law_program
    from swarmlink.runtime.law_program import LawProgram

    side = math.sqrt(300 / (1000 / 220.0**2))
    scenario = load_scenario(
        "large-swarm",
        ["robots.count=300", f"robots.arena_m=[{side:.3f}, {side:.3f}]",
         "robots.require_connected=false"],
    )  # fmt: skip
    engine = build_engine(scenario, threads=2)
    for _ in range(3):
        engine.step()  # chunks are flowing: the pass goes to the thread
    ended = []
    store = LawProgram._store_reports

    def slow_store(self, *args):
        time.sleep(0.3)
        out = store(self, *args)
        ended.append(threading.current_thread().name)
        return out

    def failing(*args, **kwargs):  # a term of the estimator's side (u_LJ) fails
        raise RuntimeError("estimator failed")

    monkeypatch.setattr(LawProgram, "_store_reports", slow_store)
    monkeypatch.setattr(law_program, "coverage_control", failing)
    with pytest.raises(RuntimeError, match="estimator failed"):
        engine.step()
    assert len(ended) == 1 and ended[0].startswith("two-hop-step")  # it ran beside
