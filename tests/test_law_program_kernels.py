"""The law program's compiled gathers bound bit for bit to their numpy references."""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink.runtime import law_program as lp
from swarmlink.runtime.law_program import CHUNK_LAYOUT, WIDE_CHUNK_LAYOUT
from swarmlink.runtime.neighbors import NeighborEntries


def _table(rng, n, per, *, id_high=2000, specials=False, geometry_strided=True):
    counts = rng.integers(0, per + 1, n)
    rec = np.repeat(np.arange(n), counts)
    e = rec.size
    sender = rng.integers(0, id_high, e).astype(np.int64)
    geo = rng.normal(0.0, 30.0, (e, 6))
    if specials and e:
        # Ties (a value twice), NaN/inf, values float32 rounds to inf, −0.0, subnormals.
        pick = rng.integers(0, e, 12)
        geo[pick[0:2], 0] = np.nan
        geo[pick[2], 1] = np.inf
        geo[pick[3], 0] = -np.inf
        geo[pick[4], 1] = 1e300
        geo[pick[5], 0] = -0.0
        geo[pick[6], 1] = 1e-310
        geo[pick[7], 3:] = geo[pick[8], 3:]
        geo[pick[9], 0] = 3.4028235677973366e38  # rounds up to float32 inf
    if not geometry_strided:
        geo = np.ascontiguousarray(geo)
    return NeighborEntries(
        rec, sender, geo[:, 0], geo[:, 1], geo[:, 2], geo[:, 3:6], rng.integers(0, 9, e)
    )


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("layout", [None, CHUNK_LAYOUT, WIDE_CHUNK_LAYOUT])
def test_chunk_values_kernel_matches_reference(seed, layout):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    m = int(rng.choice([1, 6, 12]))
    table = _table(rng, n, per=int(rng.integers(1, 30)), specials=seed % 2 == 1)
    counts = np.bincount(table.receiver, minlength=n)
    senders = np.flatnonzero(rng.random(n) < 0.9)
    has = senders[counts[senders] > 0]
    cursor = rng.integers(0, 10**6, n).astype(np.int64)
    want = lp._chunk_values_reference(counts, has, cursor, m, table, layout)
    got, highest = lp._chunk_values(
        counts, has, cursor, m, table.sender, table.range_m, table.azimuth_rad,
        layout is not None,
    )  # fmt: skip
    _same(got, want)
    assert highest < 2000


def test_chunk_values_kernel_empty_and_id_limits():
    rng = np.random.default_rng(1)
    table = _table(rng, 5, per=3)
    z = np.zeros(0, np.int64)
    got, highest = lp._chunk_values(
        np.zeros(5, np.int64), z, np.zeros(5, np.int64), 12, table.sender,
        table.range_m, table.azimuth_rad, True,
    )  # fmt: skip
    assert got.shape == (0, 12, 3) and highest == 0
    # The largest id is the unsigned one, as the reference's range check reads it: a
    # negative id, an id past u2/u4, and (for an empty slot) table row 0.
    for bad, limit in ((-1, 1 << 16), (70_000, 1 << 16), (1 << 40, 1 << 32)):
        sender = np.array([bad, 3, 4], np.int64)
        table = NeighborEntries(
            np.array([0, 1, 1]), sender, np.ones(3), np.ones(3), np.ones(3),
            np.ones((3, 3)), np.zeros(3, np.int64),
        )  # fmt: skip
        counts = np.array([1, 2])
        for has in (np.array([0, 1]), np.array([1])):  # row 0 read directly / as padding
            _, highest = lp._chunk_values(
                counts, has, np.zeros(2, np.int64), 4, sender, table.range_m,
                table.azimuth_rad, True,
            )  # fmt: skip
            assert highest >= limit
            layout = CHUNK_LAYOUT if limit == 1 << 16 else WIDE_CHUNK_LAYOUT
            with pytest.raises(ValueError, match="column 0"):
                lp._chunk_values_reference(counts, has, np.zeros(2, np.int64), 4, table, layout)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dim", [2, 3])
def test_in_range_links_kernel_matches_reference(seed, dim):
    rng = np.random.default_rng(100 + seed)
    table = _table(
        rng, int(rng.integers(0, 500)), per=25, id_high=1 << 40, specials=True,
        geometry_strided=seed % 2 == 0,
    )  # fmt: skip
    for in_range in (
        rng.random(table.count) < 0.97,
        np.ones(table.count, bool),
        np.zeros(table.count, bool),
        table.range_m <= 20.0,  # NaN ranges are out of range
    ):
        want = lp._in_range_links_reference(table, in_range, dim)
        got = lp._in_range_links(
            in_range, table.receiver, table.sender, table.range_m, table.offset_m, dim
        )
        for g, w in zip(got, want, strict=True):
            _same(g, w)
        # the public route (kernel from COMPILE_MIN_ITEMS, reference below)
        for g, w in zip(lp.in_range_links(table, in_range, dim), want, strict=True):
            _same(g, w)


@pytest.mark.parametrize("seed", range(4))
def test_chunk_ids_kernel_matches_reference(seed):
    rng = np.random.default_rng(200 + seed)
    span = int(rng.choice([300, 1 << 16, 1 << 32]))
    triples = rng.normal(0.0, 1.0, (int(rng.integers(0, 400)), 12, 3))
    ids = rng.integers(0, span, triples.shape[:2]).astype(np.float64)
    ids[rng.random(ids.shape) < 0.2] = np.nan  # empty slots
    ids[rng.random(ids.shape) < 0.05] = np.inf
    if ids.size:
        ids.flat[0] = span - 1  # the largest id, and fractions that truncate into range
        ids.flat[-1] = -0.75
    triples[:, :, 0] = ids
    strided = np.repeat(triples, 2, axis=0)[::2]  # a strided view, as value_columns gives
    for t in (triples, strided):
        want, want_out = lp._chunk_ids_reference(t, span)
        got, got_out = lp._chunk_ids(t, span)
        assert not want_out and not got_out
        _same(got, want)
    for bad in (-1.0, -3.5, float(span), span + 0.5, 1e300, -1e300):
        t = triples.copy()
        if not t.size:
            t = np.zeros((1, 12, 3))
        t[0, 0, 0] = bad
        with np.errstate(invalid="ignore"):  # the reference's cast of 1e300
            assert lp._chunk_ids(t, span)[1] and lp._chunk_ids_reference(t, span)[1]


def test_pi_neighbor_fiedler_kernel_matches_reference():
    from swarmlink.estimation import pi_consensus as pi

    rng = np.random.default_rng(7)
    v = rng.normal(0.0, 2.0, (5000, 10))
    v[:, pi.MSG_N_ESTIMATE] = rng.integers(-2, 2000, 5000)
    col = rng.integers(0, 5000, (8, 3))
    v[col[0], pi.MSG_Y2] = np.nan
    v[col[1], pi.MSG_N_ESTIMATE] = np.nan
    v[col[2], pi.MSG_X] = np.inf
    v[col[3], pi.MSG_Y2] = 0.0
    v[col[4], pi.MSG_Y2] = -0.0
    v[col[5], pi.MSG_N_ESTIMATE] = 1.0
    v[col[6], pi.MSG_Y2] = 1e-12
    v[col[7], pi.MSG_Y2] = np.inf
    want = pi.PIConsensus._fiedler(v[:, pi.MSG_X], v[:, pi.MSG_Y2], v[:, pi.MSG_N_ESTIMATE])
    with np.errstate(all="ignore"):
        got = pi._fiedler_rows(v, pi.MSG_X, pi.MSG_Y2, pi.MSG_N_ESTIMATE)
    _same(got, want)
    _same(pi._fiedler_rows(v[:0], 0, 2, 6), np.zeros(0))
