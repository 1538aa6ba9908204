"""Compiled engine kernels against their numpy references (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from swarmlink.sim.engine import arrival_order, arrival_order_reference


def _links(rng: np.random.Generator, n_links: int, n_robots: int, ties: bool):
    receiver = rng.integers(0, n_robots, n_links)
    if ties:
        # Few distinct arrival times: many equal keys that must keep input order.
        arrival = rng.integers(0, 4, n_links) * 0.013 + 7.0
    else:
        arrival = 7.0 + rng.random(n_links) * 0.3
    return receiver.astype(np.int64), arrival


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(
    ("n_links", "n_robots"),
    [(0, 1), (1, 1), (5, 3), (200, 50), (3000, 40), (2000, 2)],  # 2 robots: big buckets
)
@pytest.mark.parametrize("ties", [False, True])
def test_arrival_order_matches_reference(seed, n_links, n_robots, ties):
    rng = np.random.default_rng(seed)
    receiver, arrival = _links(rng, n_links, n_robots, ties)
    got = arrival_order(receiver, arrival, n_robots)
    want = arrival_order_reference(receiver, arrival)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)


def test_arrival_order_single_arrival_time_keeps_input_order_per_receiver():
    receiver = np.array([2, 0, 2, 1, 0, 2], dtype=np.int64)
    arrival = np.full(6, 3.5)
    np.testing.assert_array_equal(arrival_order(receiver, arrival, 4), [1, 4, 3, 0, 2, 5])


def _sorted_table(rng: np.random.Generator, size: int, width: int, key_space: int):
    key = np.unique(rng.integers(0, key_space, size)).astype(np.int64)
    values = rng.normal(size=(key.size, width))
    values[rng.random(values.shape) < 0.1] = np.nan  # NaNs are copied, never compared
    arrived = rng.integers(0, 5, key.size).astype(np.int64)
    return key, values, arrived


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize(
    ("old_size", "new_size", "width"),
    [(0, 0, 3), (0, 7, 2), (9, 0, 6), (50, 50, 1), (400, 90, 8), (30, 600, 2), (5, 5, 0)],
)
def test_merge_kernel_matches_reference(seed, old_size, new_size, width):
    from swarmlink.runtime.cache import _merge_sorted, _merge_sorted_reference

    rng = np.random.default_rng(seed)
    space = 2 * max(old_size, new_size, 1)  # many replaced and many inserted keys
    key, values, arrived = _sorted_table(rng, old_size, width, space)
    # Deliveries in any order, with repeated links (the last in stable order wins).
    new_key = rng.integers(0, space, new_size).astype(np.int64)
    new_vals = rng.normal(size=(new_size, width))
    order = np.argsort(new_key, kind="stable")
    got = _merge_sorted(key, values, arrived, new_key, new_vals, order, 7)
    want = _merge_sorted_reference(key, values, arrived, new_key, new_vals, order, 7)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def test_merge_keeps_last_delivery_and_old_cache_intact():
    from swarmlink.runtime.cache import NeighborCache

    rng = np.random.default_rng(3)
    cache = NeighborCache.empty(2)
    for step in range(6):
        d = int(rng.integers(0, 40))
        rec = rng.integers(0, 5, d)
        snd = rng.integers(0, 9, d)
        vals = rng.normal(size=(d, 2))
        before = (cache.key.copy(), cache.values.copy(), cache.arrived.copy())
        new = cache.merge(rec, snd, vals, step)
        for a, b in zip(before, (cache.key, cache.values, cache.arrived), strict=True):
            np.testing.assert_array_equal(a, b)  # merge never writes into its input
        want = {
            (int(k) >> 32, int(k) & 0xFFFFFFFF): (v, a)
            for k, v, a in zip(cache.key, cache.values, cache.arrived, strict=True)
        }
        for r, s, v in zip(rec, snd, vals, strict=True):
            want[(int(r), int(s))] = (v, step)
        keys = sorted(want)
        np.testing.assert_array_equal(new.receiver, [k[0] for k in keys])
        np.testing.assert_array_equal(new.sender, [k[1] for k in keys])
        np.testing.assert_array_equal(new.values.reshape(-1, 2), [want[k][0] for k in keys])
        np.testing.assert_array_equal(new.arrived, [want[k][1] for k in keys])
        cache = new


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(("n_robots", "n_pairs"), [(2, 0), (5, 7), (300, 2000), (40, 780)])
def test_directed_links_kernel_matches_reference(seed, n_robots, n_pairs):
    from swarmlink.sim.engine import _directed_links, _directed_links_reference

    rng = np.random.default_rng(seed)
    a = rng.integers(0, n_robots, n_pairs).astype(np.int64)
    b = rng.integers(0, n_robots, n_pairs).astype(np.int64)
    can_send = rng.random(n_robots) < 0.7
    alive = rng.random(n_robots) < 0.9
    positions = rng.normal(scale=50.0, size=(n_robots, 3))
    got = _directed_links(a, b, can_send, alive, positions)
    want = _directed_links_reference(a, b, can_send, alive, positions)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n_packets", [0, 1, 7, 1500])
def test_inbox_rows_kernel_matches_reference(seed, n_packets):
    from swarmlink.sim.engine import _inbox_rows, _inbox_rows_reference

    rng = np.random.default_rng(seed)
    receiver = rng.integers(0, 50, n_packets).astype(np.int64)
    counts = rng.integers(0, 4, n_packets).astype(np.int64)
    first = rng.integers(0, 1000, n_packets).astype(np.int64)
    got = _inbox_rows(receiver, counts, first)
    want = _inbox_rows_reference(receiver, counts, first)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == np.int64
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(
    ("n", "max_receiver", "max_sender"),
    [(0, 1, 1), (1, 3, 3), (50, 4, 3), (5000, 1000, 1000), (3000, 2**31 - 1, 2**31 - 1)],
)
def test_stable_order_is_the_stable_argsort(seed, n, max_receiver, max_sender):
    # Few distinct keys: many duplicates whose input order must be kept; the last case
    # has too many bits to pack and takes the argsort.
    from swarmlink.runtime.cache import _encode, _stable_order

    rng = np.random.default_rng(seed)
    receiver = rng.integers(0, max_receiver, n, endpoint=True).astype(np.int64)
    sender = rng.integers(0, max_sender, n, endpoint=True).astype(np.int64)
    key = _encode(receiver, sender)
    np.testing.assert_array_equal(
        _stable_order(receiver, sender, key), np.argsort(key, kind="stable")
    )


def _same_bits(got: np.ndarray, want: np.ndarray) -> None:
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n", [0, 1, 7, 1023, 1024, 5000])  # both sides of the threshold
@pytest.mark.parametrize("scale", [1e-300, 1e-3, 40.0, 1e150])
def test_planar_geometry_matches_reference(seed, n, scale):
    from swarmlink._kernels import COMPILE_MIN_ITEMS
    from swarmlink.runtime.neighbors import _relative_geometry_reference, relative_geometry

    rng = np.random.default_rng(seed)
    off = rng.normal(size=(n, 3)) * scale
    if n > 8:
        # Axis-aligned, zero, signed-zero, non-finite and subnormal offsets.
        off[:8] = [
            [0.0, 0.0, 1.0], [-0.0, 0.0, 0.0], [0.0, -0.0, 2.0], [np.nan, 1.0, 0.0],
            [np.inf, -np.inf, 0.0], [-np.inf, 3.0, np.nan], [5e-324, -5e-324, 0.0],
            [-7.0, 0.0, 0.0],
        ]  # fmt: skip
    want = _relative_geometry_reference(off, True)
    _same_bits(relative_geometry(off, True), want)
    # A strided (non-contiguous) input, as the engine never passes but callers may.
    wide = np.zeros((n, 6))
    wide[:, ::2] = off
    _same_bits(relative_geometry(wide[:, ::2], True), want)
    if n >= COMPILE_MIN_ITEMS:
        from swarmlink.runtime.neighbors import _planar_geometry

        east, north = np.empty(n), np.empty(n)
        table = _planar_geometry(np.ascontiguousarray(off), east, north)
        _same_bits(table[:, [0, 2, 3, 4, 5]], want[:, [0, 2, 3, 4, 5]])
        _same_bits(east, off[:, 0].copy())
        _same_bits(north, off[:, 1].copy())
    # The 3-D table has no kernel: the reference whatever the size.
    _same_bits(relative_geometry(off, False), _relative_geometry_reference(off, False))


@given(
    hnp.arrays(
        np.float64,
        st.tuples(st.integers(1020, 1100), st.just(3)),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
    )
)
@settings(max_examples=40, deadline=None)
def test_planar_geometry_hypothesis(off):
    from swarmlink.runtime.neighbors import _relative_geometry_reference, relative_geometry

    _same_bits(relative_geometry(off, True), _relative_geometry_reference(off, True))
