"""Incremental 2-hop knowledge and the robustness term over it (compiled kernels).

The swarm engine's robots hold, each, the latest 2-hop report per (relay, reported
robot) they heard in the last ``report_max_age_steps``: ~1.1·d² rows per robot (d ≈ 16
neighbours: 300 000 rows at 1 000 robots, 30 M at 100 000), and ~12·d arrive every step
(every neighbour's chunk), most of them refreshing a row already held. :class:`TwoHopStore`
keeps them in a table sorted by ``(receiver, reported, relay)``, and one compiled kernel
walks the receivers in order (:func:`_advance_receivers`); per receiver it

* finds each arrival's row through main's index (a small open-addressing hash table
  per receiver) and refreshes it *in place* — no sort of the arrivals; keys not held
  go, sorted, to a small delta; rows older than the age limit leave the delta at once
  and main when the delta is folded in (every ``_COMPACT_EVERY`` steps) — nothing that
  did not change is copied;
* then, on the steps that compute u_r, walks the receiver's *groups* (its rows of one
  reported robot, listed in main's index) merged with its delta rows: a group of the
  receiver itself or of a 1-hop neighbour is skipped unread, the others' relays are
  counted from keys and ages alone (up to β + 1: the rest of the group is not read),
  and positions are read only for a group of at most β relays, relays ascending, main
  and delta merged: exactly the order in which the reference kernel
  :func:`swarmlink.law.robustness.robustness_control` adds them, so the two agree bit
  for bit (``tests/test_two_hop.py`` runs whole engines both ways
  with loss, failures, stale reports, stochastic thresholds and the single-neighbour
  rule).

A compaction (:func:`_compacted_store`) folds the delta into main *in place*, over
buffers the store owns (fresh pages for a table of 10 MB–1 GB cost more in faults than
the merge), and builds main's index and groups in the same call. From 2**16 main rows
(beyond what a core's L2 keeps between steps) the kernel prefetches each receiver's
rows two receivers ahead, and from 8 MiB of chunk rows (~60 000 robots) the chunks
its messages carry.

:func:`merge_chunks` (store only), :func:`robustness_from_store` (u_r only) and
:func:`merge_chunks_and_robustness` (both, what the law program calls) are that one
kernel. The receivers split over ``threads`` threads (the kernel releases the GIL; same
results). It is numba-compiled with an on-disk cache (the first call on a machine
compiles it: a few seconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from swarmlink._kernels import ix as _ix
from swarmlink._kernels import prefetch as _prefetch
from swarmlink._threads import kept_pool

__all__ = ["TwoHopStore", "merge_chunks", "merge_chunks_and_robustness", "robustness_from_store"]

#: Fold the delta into main every this many steps (or when it passes 1/16 of main).
_COMPACT_EVERY = 10
#: From this many main rows (2 MiB of rows: more than a core's L2 keeps between steps)
#: each receiver's rows are prefetched two receivers ahead, so its arrivals find their
#: rows without waiting on memory (in the engine: −4 % of the pass at 1 000 robots,
#: −10 % at 10 000); a node's table is cached anyway.
_PREFETCH_MIN_ROWS = 1 << 16
#: How many receivers ahead the prefetches run.
_PREFETCH_AHEAD = 2
#: From this many bytes of chunk rows (reported ids and offsets) the chunks a receiver
#: ahead reads are prefetched too: at 100 000 robots (25 MB of chunks, most reads
#: missing the caches) the kernel's pass takes −28 %; at 10 000 (2.5 MB) it gains
#: nothing.
_PREFETCH_CHUNKS_MIN_BYTES = 8 << 20
#: From this many rows a compaction writes over the store's own buffers (below, fresh
#: arrays are as cheap and the in-place route's extra calls cost more than they save).
_IN_PLACE_MIN_ROWS = 1 << 14


@dataclass(frozen=True)
class TwoHopStore:
    """The latest 2-hop report per ``(receiver, reported, relay)``.

    Rows live in a large sorted *main* table, refreshed in place, and a small sorted
    *delta* of keys main does not have; :func:`merge_chunks` folds the delta into main
    (dropping expired rows) every ``_COMPACT_EVERY`` steps or when it grows. Which rows
    sit where never changes a result.

    Attributes:
        key: (M,) int64, ``(receiver · span + reported) · span + relay``, increasing.
        values: (M, 2) float64, the relay's east/north offset to the reported robot (m).
        arrived: (M,) int64, the step at which that report arrived.
        span: one more than the largest robot id (ids lie in ``[0, span)``).
        delta_key, delta_values, delta_arrived: the delta, same layout.
        index: where each receiver's main rows are, and a hash of their keys.

    Ownership: a merge refreshes ``values``/``arrived`` of main *in place* (copying
    ~d² rows per robot every step is what made the engine slow), and a compaction of a
    large store rewrites main's own buffers; it returns the new store, and the store
    passed in must not be used afterwards (the law program never does). Arrays a store
    was built with are never rewritten by a compaction (it copies them once).
    """

    key: NDArray[np.int64]
    values: NDArray[np.float64]
    arrived: NDArray[np.int64]
    span: int
    delta_key: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    delta_values: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    delta_arrived: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    #: main's index (:func:`_main_index`: hash tables and groups), built by a compaction
    #: or on first use and kept while main's keys stay (a merge changes only its
    #: values); None: not built yet.
    index: tuple | None = field(default=None, compare=False, repr=False)
    #: the arrays main and its index are the first rows of (key, values, arrived, hash
    #: slots, group starts, group ids), which compactions rewrite in place
    #: (:func:`_compacted_store`); None: main's arrays came from elsewhere (the next
    #: compaction copies them once).
    buffers: tuple | None = field(default=None, compare=False, repr=False)

    @classmethod
    def empty(cls, span: int) -> TwoHopStore:
        if span < 1:
            raise ValueError(f"span must be >= 1, got {span}")
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros((0, 2)), z.copy(), int(span))

    @property
    def size(self) -> int:
        return int(self.key.size + self.delta_key.size)

    def compacted(self, older_than_step: int | None = None) -> TwoHopStore:
        """One sorted table (delta folded in), without rows older than the given step."""
        cutoff = np.iinfo(np.int64).min if older_than_step is None else int(older_than_step)
        key, val, arr = _union(
            self.key, self.values, self.arrived,
            self.delta_key, self.delta_values, self.delta_arrived, cutoff,
        )  # fmt: skip
        return TwoHopStore(key, val, arr, self.span)

    def rows(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """(receiver, relay, reported) of every row (main and delta, key order)."""
        key = self.compacted().key
        span = self.span
        return key // (span * span), key % span, (key // span) % span


@numba.njit(cache=True)
def _put(out_key, out_val, out_arr, m, key, v0, v1, arrived):  # pragma: no cover
    """Write one row at ``m``; returns ``m + 1``."""
    out_key[m] = key
    out_val[m, 0] = v0
    out_val[m, 1] = v1
    out_arr[m] = arrived
    return m + 1


@numba.njit(cache=True)
def _union(key, val, arr, dkey, dval, darr, cutoff):  # pragma: no cover
    """Two sorted tables with disjoint keys as one, without rows older than cutoff."""
    n_a = key.size
    n_b = dkey.size
    out_key = np.empty(n_a + n_b, dtype=np.int64)
    out_val = np.empty((n_a + n_b, 2))
    out_arr = np.empty(n_a + n_b, dtype=np.int64)
    i = 0
    j = 0
    m = 0
    while i < n_a or j < n_b:
        if j >= n_b or (i < n_a and key[i] < dkey[j]):
            if arr[i] >= cutoff:
                m = _put(out_key, out_val, out_arr, m, key[i], val[i, 0], val[i, 1], arr[i])
            i += 1
        else:
            if darr[j] >= cutoff:
                m = _put(out_key, out_val, out_arr, m, dkey[j], dval[j, 0], dval[j, 1], darr[j])
            j += 1
    return out_key[:m], out_val[:m], out_arr[:m]


@numba.njit(cache=True, inline="always")
def _slot_hash(local):  # pragma: no cover
    """Hash of a key within its receiver (Fibonacci multiplier; wraps, then bits 29+)."""
    return (local * np.int64(-7046029254386353131)) >> 29


@numba.njit(cache=True, inline="always")
def _first_at_least(a, lo, hi, x):  # pragma: no cover
    """``lo + np.searchsorted(a[lo:hi], x)`` (the first row of sorted ``a[lo:hi]`` that
    is ≥ x, else ``hi``) without making the slice: an arrival whose key main lacks is
    looked up in the receiver's delta rows this way (−2.5 ms of the 10 000-robot
    kernel while the delta holds ~120 000 rows)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True, inline="always")
def _reported_of(k, lo, span, inv_span):  # pragma: no cover
    """``(k − lo) // span`` without a 64-bit division (tens of cycles): a float
    estimate, corrected by one step (exact: the offset is far below 2**53)."""
    off = k - lo
    rep = np.int64(off * inv_span)
    if rep * span > off:
        rep -= 1
    elif (rep + 1) * span <= off:
        rep += 1
    return rep


@numba.njit(cache=True, inline="always")
def _slot_bases(row_start, n_recv):  # pragma: no cover
    """(n_recv+1,) where each receiver's hash table starts in the index: a power of two
    ≥ 2× its rows (none for a receiver without rows), so a lookup probes ~1.5 slots."""
    slot_base = np.empty(n_recv + 1, np.int64)
    total = 0
    for i in range(n_recv):
        slot_base[i] = total
        rows = row_start[i + 1] - row_start[i]
        size = 0
        if rows > 0:
            size = 2
            while size < 2 * rows:
                size *= 2
        total += size
    slot_base[n_recv] = total
    return slot_base


@numba.njit(cache=True, inline="always")
def _index_receiver(
    key, r0, r1, lo, base, top, index, grp_start, grp_rep, g, span, inv_span
):  # pragma: no cover
    """One receiver's rows ``key[r0:r1]`` (keys from ``lo``) into its hash table
    ``index[base:top]`` (empty slots −1) and its groups (one per reported robot, from
    group ``g``); returns the next group number. As :func:`_build_index` and
    :func:`_build_groups` do it, for the compactions that build both in one pass."""
    mask = top - base - 1
    end = lo
    for r in range(r0, r1):
        k = key[_ix(r)]
        h = _slot_hash(k - lo) & mask
        while index[_ix(base + h)] >= 0:
            h = (h + 1) & mask
        index[_ix(base + h)] = r
        if k >= end:
            rep = _reported_of(k, lo, span, inv_span)
            grp_start[g] = r
            grp_rep[g] = rep
            g += 1
            end = lo + (rep + 1) * span
    return g


@numba.njit(cache=True)
def _build_index(key, span):  # pragma: no cover
    """Main's index: ``row_start`` (n+1,) each receiver's first row; ``slot_base`` (n+1,)
    where its hash table starts in ``index`` (a power of two ≥ 2× its rows, so a lookup
    probes ~1.5 slots); ``index`` the tables, main row per slot, −1 where empty."""
    span2 = span * span
    n_recv = key[-1] // span2 + 1 if key.size else 0
    row_start = np.empty(n_recv + 1, np.int64)
    r = 0
    for i in range(n_recv):
        while r < key.size and key[r] < i * span2:
            r += 1
        row_start[i] = r
    row_start[n_recv] = key.size
    slot_base = _slot_bases(row_start, n_recv)
    total = slot_base[n_recv]
    index = np.full(total, -1, np.int32)
    for i in range(n_recv):
        base = slot_base[i]
        mask = slot_base[i + 1] - base - 1
        lo = i * span2
        for r in range(row_start[i], row_start[i + 1]):
            h = _slot_hash(key[r] - lo) & mask
            while index[base + h] >= 0:
                h = (h + 1) & mask
            index[base + h] = r
    return row_start, slot_base, index


@numba.njit(cache=True)
def _build_groups(key, span, row_start):  # pragma: no cover
    """Main's groups of rows by reported robot (a receiver's rows sorted by (reported,
    relay) are runs of one reported robot): ``grp_first`` (n+1,) each receiver's first
    group; ``grp_start`` (G+1,) each group's first main row (then ``key.size``);
    ``grp_rep`` (G,) its reported robot. u_r walks groups, not rows (it skips the
    groups of 1-hop neighbours and reads positions only for single-relay ones)."""
    span2 = span * span
    n_recv = row_start.size - 1
    inv_span = 1.0 / span
    grp_first = np.empty(n_recv + 1, np.int64)
    grp_start = np.empty(key.size + 1, np.int64)
    grp_rep = np.empty(key.size, np.int32)
    g = 0
    for i in range(n_recv):
        grp_first[i] = g
        lo = i * span2
        end = lo  # key past the current group: the first row always opens one
        for r in range(row_start[i], row_start[i + 1]):
            if key[r] >= end:
                rep = _reported_of(key[r], lo, span, inv_span)
                grp_start[g] = r
                grp_rep[g] = rep
                g += 1
                end = lo + (rep + 1) * span
    grp_first[n_recv] = g
    grp_start[g] = key.size
    return grp_first, grp_start[: g + 1].copy(), grp_rep[:g].copy()


def _main_index(key: NDArray[np.int64], span: int) -> tuple:
    """Main's index: :func:`_build_index`'s hash tables and :func:`_build_groups`."""
    row_start, slot_base, index = _build_index(key, span)
    return row_start, slot_base, index, *_build_groups(key, span, row_start)


@numba.njit(cache=True)
def _compact_indexed(key, val, arr, dkey, dval, darr, cutoff, span):  # pragma: no cover
    """``_union`` and then :func:`_main_index` of the result, in one call (a small
    table's compaction: a call costs more than its work). Returns the same arrays, bit
    for bit (tested): (key, values, arrived, row_start, slot_base, index, grp_first,
    grp_start, grp_rep)."""
    span2 = span * span
    inv_span = 1.0 / span
    n_a = key.size
    n_b = dkey.size
    n_recv = 0
    if n_a:
        n_recv = key[-1] // span2 + 1
    if n_b:
        n_recv = max(n_recv, dkey[-1] // span2 + 1)
    # Pass 1: each receiver's live rows, so every output has its exact size.
    row_start = np.empty(n_recv + 1, np.int64)
    a = 0
    b = 0
    m = 0
    for i in range(n_recv):
        row_start[i] = m
        hi = (i + 1) * span2
        while a < n_a and key[a] < hi:
            m += arr[a] >= cutoff
            a += 1
        while b < n_b and dkey[b] < hi:
            m += darr[b] >= cutoff
            b += 1
    row_start[n_recv] = m
    # Receivers past the last live row have no entry (as _build_index sees the result).
    while n_recv > 0 and row_start[n_recv - 1] == m:
        n_recv -= 1
    row_start = row_start[: n_recv + 1].copy()
    slot_base = _slot_bases(row_start, n_recv)
    total = slot_base[n_recv]
    out_key = np.empty(m, np.int64)
    out_val = np.empty((m, 2))
    out_arr = np.empty(m, np.int64)
    index = np.full(total, -1, np.int32)
    grp_first = np.empty(n_recv + 1, np.int64)
    grp_start = np.empty(m + 1, np.int64)
    grp_rep = np.empty(m, np.int32)
    # Pass 2: per receiver, merge (as _union), then hash and group its rows.
    a = 0
    b = 0
    m = 0
    g = 0
    for i in range(n_recv):
        lo = i * span2
        hi = lo + span2
        while a < n_a or b < n_b:
            take_a = a < n_a and key[a] < hi
            take_b = b < n_b and dkey[b] < hi
            if take_a and (not take_b or key[a] < dkey[b]):
                if arr[a] >= cutoff:
                    m = _put(out_key, out_val, out_arr, m, key[a], val[a, 0], val[a, 1], arr[a])
                a += 1
            elif take_b:
                if darr[b] >= cutoff:
                    m = _put(out_key, out_val, out_arr, m, dkey[b], dval[b, 0], dval[b, 1], darr[b])
                b += 1
            else:
                break
        grp_first[i] = g
        g = _index_receiver(
            out_key, row_start[i], row_start[i + 1], lo, slot_base[i], slot_base[i + 1],
            index, grp_start, grp_rep, g, span, inv_span,
        )  # fmt: skip
    grp_first[n_recv] = g
    grp_start[g] = m
    return (
        out_key, out_val, out_arr, row_start, slot_base, index,
        grp_first, grp_start[: g + 1].copy(), grp_rep[:g].copy(),
    )  # fmt: skip


@numba.njit(cache=True)
def _compaction_plan(arrived, row_start, dkey, darr, cutoff, span, drop):  # pragma: no cover
    """Sizes after folding the delta into main (its expired rows dropped; main's only
    with ``drop``): ``row_start`` (n+1,) of the result (receivers past its last row
    left out, as :func:`_build_index` sees a table), ``slot_base`` (n+1,) of its hash
    tables, and how many of main's rows have expired."""
    span2 = span * span
    n_old = row_start.size - 1
    n_b = dkey.size
    n_recv = n_old
    if n_b:
        n_recv = max(n_recv, dkey[-1] // span2 + 1)
    out = np.empty(n_recv + 1, np.int64)
    m = 0
    b = 0
    expired = 0
    for i in range(n_recv):
        out[i] = m
        if i < n_old:
            # Counted over a view: its indices are provably ≥ 0, so numba adds no
            # negative-index wraparound and LLVM vectorizes the loop (over
            # ``arrived[r]`` for r from ``row_start[i]`` it did not: 4.4 → 0.5 ms for the
            # 2.9 M rows of a 10 000-robot store).
            rows = arrived[row_start[i] : row_start[i + 1]]
            gone = 0
            for r in range(rows.size):
                gone += rows[r] < cutoff
            expired += gone
            m += row_start[i + 1] - row_start[i] - (gone if drop else 0)
        hi = (i + 1) * span2
        while b < n_b and dkey[b] < hi:
            m += darr[b] >= cutoff
            b += 1
    out[n_recv] = m
    while n_recv > 0 and out[n_recv - 1] == m:
        n_recv -= 1
    out = out[: n_recv + 1].copy()
    return out, _slot_bases(out, n_recv), expired


@numba.njit(cache=True)
def _compact_in_place(
    key,
    val,
    arr,
    n_a,
    dkey,
    dval,
    darr,
    cutoff,
    span,
    drop,
    row_start,
    slot_base,
    index,
    grp_start,
    grp_rep,
):  # pragma: no cover
    """Fold the delta into main's first ``n_a`` rows *in place*, then build the
    result's index and groups (as :func:`_main_index`) without allocating: fresh pages
    cost a fault each, more than the copy. Expired rows leave the delta, and main too
    with ``drop`` (kept, they are skipped when read and leave at a later compaction).

    With ``drop`` a forward pass closes the gaps from main's first expired row on;
    then one backward merge places the delta's rows (rows after the last insertion
    point do not move). ``row_start``/``slot_base`` from :func:`_compaction_plan` (same
    ``drop``); the arrays hold ``row_start[-1]`` rows, ``slot_base[-1]`` slots and one
    more group than the result has. Returns (grp_first, groups)."""
    span2 = span * span
    inv_span = 1.0 / span
    n_b = dkey.size
    n_recv = row_start.size - 1
    m = row_start[n_recv]
    a = n_a
    if drop:
        w = 0
        while w < n_a and arr[w] >= cutoff:
            w += 1
        for r in range(w, n_a):
            if arr[r] >= cutoff:
                key[w] = key[r]
                val[w, 0] = val[r, 0]
                val[w, 1] = val[r, 1]
                arr[w] = arr[r]
                w += 1
        a = w
    # Backward merge: w - a is the number of delta rows still to place (>= 0).
    w = m
    b = n_b - 1
    while b >= 0:
        if darr[b] < cutoff:
            b -= 1
            continue
        w -= 1
        uw = _ix(w)
        if a > 0 and key[_ix(a - 1)] > dkey[_ix(b)]:
            a -= 1
            ua = _ix(a)
            key[uw] = key[ua]
            val[uw, 0] = val[ua, 0]
            val[uw, 1] = val[ua, 1]
            arr[uw] = arr[ua]
        else:
            ub = _ix(b)
            key[uw] = dkey[ub]
            val[uw, 0] = dval[ub, 0]
            val[uw, 1] = dval[ub, 1]
            arr[uw] = darr[ub]
            b -= 1
    # Each receiver's hash table and groups, as _build_index and _build_groups.
    grp_first = np.empty(n_recv + 1, np.int64)
    g = 0
    for i in range(n_recv):
        index[slot_base[i] : slot_base[i + 1]] = -1
        grp_first[i] = g
        g = _index_receiver(
            key, row_start[i], row_start[i + 1], i * span2, slot_base[i], slot_base[i + 1],
            index, grp_start, grp_rep, g, span, inv_span,
        )  # fmt: skip
    grp_first[n_recv] = g
    grp_start[g] = m
    return grp_first, g


def _grown(buffer: NDArray, rows: int, keep: int) -> NDArray:
    """``buffer`` if it holds ``rows``, else a larger one (twice ``rows``, the spare capped
    below) with its first ``keep`` rows copied. A store grows until its rows reach the
    age limit (at 10 000 robots from 1.8 M rows to ~3 M over its first 30 steps): with
    1/8 spare it reallocated at every other compaction, and a fresh buffer's copy and
    page faults cost 10–200 ms a time (host-dependent) against ~33 ms for the compaction
    itself. Rows never written are never faulted in, so the spare costs address space,
    not resident memory; it is capped at 2**23 rows (a 30 M-row store at 100 000 robots
    reserves +27 %, not +100 %: allocated bytes count in tracemalloc's peak and against
    ``ulimit -v``)."""
    if buffer.shape[0] >= rows:
        return buffer
    out = np.empty((rows + min(rows, 1 << 23) + 1024, *buffer.shape[1:]), buffer.dtype)
    out[:keep] = buffer[:keep]
    return out


def _compacted_store(store: TwoHopStore, cutoff: int) -> TwoHopStore:
    """The delta folded into main, with main's index, written over ``store``'s buffers
    (a store passed to a merge is given up, as it gives up main's values). Main's
    expired rows leave it once they are 1/64 of it (until then they are skipped: what
    a store holds beyond its live rows never changes a result)."""
    span = store.span
    n_a = store.key.size
    if n_a + store.delta_key.size < _IN_PLACE_MIN_ROWS:
        # A small table (a node's): fresh arrays cost nothing to fault in, and fewer
        # calls are faster.
        key, val, arr, *index = _compact_indexed(
            store.key, store.values, store.arrived,
            store.delta_key, store.delta_values, store.delta_arrived, cutoff, span,
        )  # fmt: skip
        return TwoHopStore(key, val, arr, span, index=tuple(index))
    index = store.index if store.index is not None else _main_index(store.key, span)
    plan = _compaction_plan(
        store.arrived, index[0], store.delta_key, store.delta_arrived, cutoff, span, False
    )
    drop = plan[2] > n_a // 64
    if drop:
        plan = _compaction_plan(
            store.arrived, index[0], store.delta_key, store.delta_arrived, cutoff, span, True
        )
    row_start, slot_base, _ = plan
    rows = int(row_start[-1])
    groups = int(index[5].size) + int(store.delta_key.size) + 1  # a bound
    bufs = store.buffers if _main_is_buffered(store) else None
    if bufs is None:  # main's arrays are not ours to overwrite: copied once
        z = np.empty(0, np.int64)
        bufs = (z, np.empty((0, 2)), z, np.empty(0, np.int32), z, np.empty(0, np.int32))
        bufs = (*(_grown(bf, max(rows, n_a), 0) for bf in bufs[:3]), *bufs[3:])
        bufs[0][:n_a] = store.key
        bufs[1][:n_a] = store.values
        bufs[2][:n_a] = store.arrived
    kbuf, vbuf, abuf = (_grown(bf, max(rows, n_a), n_a) for bf in bufs[:3])
    ibuf = _grown(bufs[3], int(slot_base[-1]), 0)
    gs_buf = _grown(bufs[4], groups + 1, 0)
    gr_buf = _grown(bufs[5], groups, 0)
    grp_first, g = _compact_in_place(
        kbuf, vbuf, abuf, n_a, store.delta_key, store.delta_values, store.delta_arrived,
        cutoff, span, drop, row_start, slot_base, ibuf, gs_buf, gr_buf,
    )  # fmt: skip
    new_index = (
        row_start,
        slot_base,
        ibuf[: slot_base[-1]],
        grp_first,
        gs_buf[: g + 1],
        gr_buf[:g],
    )
    return TwoHopStore(
        kbuf[:rows], vbuf[:rows], abuf[:rows], span, index=new_index,
        buffers=(kbuf, vbuf, abuf, ibuf, gs_buf, gr_buf),
    )  # fmt: skip


def _main_is_buffered(store: TwoHopStore) -> bool:
    """Whether main's arrays are still the first rows of the store's buffers. A copy
    (pickle, deepcopy, ``dataclasses.replace``) has main and the buffers as separate
    arrays: merges then refresh the copy's main, not the buffers, and compacting from
    the buffers would bring back stale values, so such a store is copied once instead."""
    bufs = store.buffers
    if bufs is None:
        return False
    for main, buf in zip((store.key, store.values, store.arrived), bufs[:3], strict=True):
        if main.ctypes.data != buf.ctypes.data or main.shape[0] > buf.shape[0]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _advance_receivers(
    i0,
    i1,
    key,
    val,
    arrived,
    dkey,
    dval,
    darr,
    msg_rec,
    msg_relay,
    msg_chunk,
    reported,
    offsets,
    step,
    cutoff,
    span,
    do_ur,
    tab_rec,
    tab_snd,
    tab_off,
    tab_in,
    own,
    dim,
    beta,
    thresholds,
    single_rule,
    relay_fallback,
    row_start,
    slot_base,
    index,
    grp_first,
    grp_start,
    grp_rep,
    mark,
    ahead,
    chunks_ahead,
    ins_key,
    ins_val,
    ins_order,
    out_key,
    out_val,
    out_arr,
    u_r,
    nu,
):  # pragma: no cover
    """One step of receivers ``i0 ≤ i < i1``: store their arrivals, then (``do_ur``)
    their u_r and ν from what they hold (see :func:`_advance`). Returns how many rows
    of the new delta it wrote to ``out_*`` (from row 0, key order).

    Per receiver: an arrival finds its main row through the store's index (an
    open-addressing hash table per receiver, :func:`_build_index`: no search, no
    sort) or its delta row by bisection (the delta is small).
    Arrivals are applied in input order (of equal keys the last wins); keys neither
    table holds are sorted (stable) and merged with the receiver's unexpired delta rows
    into ``out_*``. u_r then walks main's groups merged with the new delta's rows by
    reported robot, and adds a group's positions relays ascending — the order in which
    :func:`swarmlink.law.robustness.robustness_control` adds the same numbers.
    ``mark`` is (span,) zeros (zeros again on return).
    """
    span2 = span * span
    big = np.iinfo(np.int64).max
    n_d = dkey.size
    n_msg = msg_rec.size
    n_tab = tab_rec.size
    slots = reported.shape[1]
    inv_span = 1.0 / span
    n_index = row_start.size - 1
    cap = max(beta, 0)  # a group's relay count is needed up to cap + 1 (see u_r)
    dq = np.searchsorted(dkey, i0 * span2)
    r = np.searchsorted(msg_rec, i0)
    t = np.searchsorted(tab_rec, i0)
    o = 0
    q = np.zeros(3)
    ra = r  # first message of the receiver ``ahead`` of the current one
    for i in range(i0, i1):
        lo = i * span2
        hi = lo + span2
        nx = i + ahead
        if ahead > 0 and nx < i1 and nx < n_index:
            # The rows (and hash table) of a receiver a little ahead: in cache by then.
            for g in range(row_start[nx], row_start[nx + 1], 8):
                _prefetch(key, g)
                _prefetch(arrived, g)
            for g in range(row_start[nx], row_start[nx + 1], 4):
                _prefetch(val, g)
            for g in range(slot_base[nx], slot_base[nx + 1], 16):
                _prefetch(index, g)
        if chunks_ahead and nx < i1:
            # ... and the chunks its messages carry: a receiver's senders' chunks lie
            # anywhere in a chunk table that outgrew the caches.
            while ra < n_msg and msg_rec[ra] < nx:
                ra += 1
            rb = ra
            while rb < n_msg and msg_rec[rb] == nx:
                cb = _ix(msg_chunk[rb])
                rep_row = reported[cb]  # views: any layout
                off_row = offsets[cb, :, 0]
                for g in range(0, slots, 8):
                    _prefetch(rep_row, g)
                for g in range(0, slots, 4):
                    _prefetch(off_row, g)
                rb += 1
        # -- the receiver's rows: main from the index, delta by a walk (it is small).
        if i < n_index:
            base = slot_base[i]
            mask = slot_base[i + 1] - base - 1
            g_beg = grp_first[i]
            g_end = grp_first[i + 1]
        else:
            base = 0
            mask = -1
            g_beg = 0
            g_end = 0
        d_beg = dq
        while dq < n_d and dkey[dq] < hi:
            dq += 1
        d_end = dq
        # -- this step's arrivals, in input order: refresh in place or collect.
        n_ins = 0
        while r < n_msg and msg_rec[r] == i:
            c = msg_chunk[r]
            head = lo + msg_relay[r]
            cu = _ix(c)
            for j in range(slots):
                k = reported[cu, j]
                if k < 0:
                    continue
                target = head + k * span
                v0 = offsets[cu, j, 0]
                v1 = offsets[cu, j, 1]
                if mask >= 0:
                    h = _slot_hash(target - lo) & mask
                    g = index[_ix(base + h)]
                    while g >= 0 and key[_ix(g)] != target:
                        h = (h + 1) & mask
                        g = index[_ix(base + h)]
                    if g >= 0:
                        u = _ix(g)
                        val[u, 0] = v0
                        val[u, 1] = v1
                        arrived[u] = step
                        continue
                if d_end > d_beg:
                    g = _first_at_least(dkey, d_beg, d_end, target)
                    if g < d_end and dkey[g] == target:
                        dval[g, 0] = v0
                        dval[g, 1] = v1
                        darr[g] = step
                        continue
                ins_key[n_ins] = target
                ins_val[n_ins, 0] = v0
                ins_val[n_ins, 1] = v1
                n_ins += 1
            r += 1
        # -- new keys, sorted (stable: equal keys keep input order; the last is kept).
        if n_ins > 32:
            ins_order[:n_ins] = np.argsort(ins_key[:n_ins], kind="mergesort")
        else:
            for a in range(n_ins):
                ka = ins_key[a]
                b = a - 1
                while b >= 0 and ins_key[ins_order[b]] > ka:
                    ins_order[b + 1] = ins_order[b]
                    b -= 1
                ins_order[b + 1] = a
        # -- the receiver's new delta: unexpired delta rows and the new keys, merged.
        o_beg = o
        a = d_beg
        b = 0
        while a < d_end or b < n_ins:
            kb = big
            ib = 0
            if b < n_ins:
                ib = ins_order[b]
                kb = ins_key[ib]
                while b + 1 < n_ins and ins_key[ins_order[b + 1]] == kb:
                    b += 1
                    ib = ins_order[b]
            if a < d_end and dkey[a] < kb:
                if darr[a] >= cutoff:
                    out_key[o] = dkey[a]
                    out_val[o, 0] = dval[a, 0]
                    out_val[o, 1] = dval[a, 1]
                    out_arr[o] = darr[a]
                    o += 1
                a += 1
            else:
                out_key[o] = kb
                out_val[o, 0] = ins_val[ib, 0]
                out_val[o, 1] = ins_val[ib, 1]
                out_arr[o] = step
                o += 1
                b += 1
        if not do_ur or i >= own.size:
            continue
        # -- u_r and ν. Mark the receiver's table: +row+1 for in-range neighbours,
        # -(row+1) for out-of-range entries (they locate relay offsets, not 1-hop).
        while t < n_tab and tab_rec[t] < i:
            t += 1
        t0 = t
        n_nb = 0
        while t < n_tab and tab_rec[t] == i:
            if tab_in[t]:
                mark[tab_snd[t]] = t + 1
                n_nb += 1
            else:
                mark[tab_snd[t]] = -(t + 1)
            t += 1
        t1 = t
        me = own[i]
        n_two = 0
        n_path = 0
        qx = 0.0
        qy = 0.0
        qz = 0.0
        q_cnt = 0
        # Main's groups (one per reported robot) and the new delta's rows, merged by
        # reported robot: each group is classified from its id alone (1-hop groups are
        # skipped unread), its relays counted from keys and ages, and positions read
        # only when it has at most β relays (c_ik > β never needs them).
        gm = g_beg
        pd = o_beg
        rep_d = _reported_of(out_key[pd], lo, span, inv_span) if pd < o else big
        while gm < g_end or rep_d != big:
            rep_m = grp_rep[_ix(gm)] if gm < g_end else big
            if rep_m <= rep_d:
                rep = rep_m
                a = grp_start[_ix(gm)]
                b = grp_start[_ix(gm + 1)]
                gm += 1
            else:
                rep = rep_d
                a = 0
                b = 0
            d0 = pd
            if rep_d == rep:
                end = lo + (rep + 1) * span
                while pd < o and out_key[pd] < end:
                    pd += 1
                rep_d = _reported_of(out_key[pd], lo, span, inv_span) if pd < o else big
            d1 = pd
            if rep == me or mark[_ix(rep)] > 0:  # itself or a 1-hop neighbour: not 2-hop
                continue
            first = lo + rep * span  # key of (i, rep, relay 0)
            # Only c == 0 and c > β decide (below): the count stops past ``cap``, and
            # a group of many relays (most of them) is read only up to its cap+1-th.
            c = 0
            for pp in range(_ix(a), _ix(b)):
                c += (arrived[pp] >= cutoff) & (mark[_ix(key[pp] - first)] > 0)
                if c > cap:
                    break
            if c <= cap:
                for pp in range(_ix(d0), _ix(d1)):
                    c += (out_arr[pp] >= cutoff) & (mark[_ix(out_key[pp] - first)] > 0)
                    if c > cap:
                        break
            if c == 0:
                continue
            n_two += 1
            if c > beta:
                continue
            n_path += 1
            # Its rows, relays ascending (main and delta merged): the reference's order.
            pm = a
            pe = d0
            cnt = 0.0
            px = 0.0
            py = 0.0
            pz = 0.0
            while pm < b or pe < d1:
                km = key[pm] if pm < b else big
                kd = out_key[pe] if pe < d1 else big
                if km < kd:
                    kk, v0, v1, age_ok = km, val[pm, 0], val[pm, 1], arrived[pm] >= cutoff
                    pm += 1
                else:
                    kk, v0, v1, age_ok = kd, out_val[pe, 0], out_val[pe, 1], out_arr[pe] >= cutoff
                    pe += 1
                if not age_ok:
                    continue
                e = mark[kk - first]
                if e <= 0:
                    continue
                e -= 1
                x = tab_off[e, 0] + v0
                y = tab_off[e, 1] + v1
                ok = np.isfinite(x) and np.isfinite(y)
                z = tab_off[e, 2] if dim == 3 else 0.0
                if not ok:
                    if relay_fallback:
                        x = tab_off[e, 0]
                        y = tab_off[e, 1]
                    else:
                        x = 0.0
                        y = 0.0
                        z = 0.0
                if ok or relay_fallback:
                    cnt += 1.0
                px += x
                py += y
                pz += z
            if cnt > 0:
                qx += px / cnt
                qy += py / cnt
                qz += pz / cnt
                q_cnt += 1
        q[0] = qx
        q[1] = qy
        q[2] = qz
        for rr in range(t0, t1):
            mark[tab_snd[rr]] = 0
        n_pi = n_nb + n_two
        v = n_path / n_pi if n_pi > 0 else 0.0
        nu[i] = v
        if single_rule and n_nb == 1:
            for rr in range(t0, t1):
                if tab_in[rr]:
                    for d in range(dim):
                        q[d] = 0.0 + tab_off[rr, d]
            q_cnt = 1
            triggered = True
        else:
            triggered = v >= thresholds[i]
            if q_cnt > 0:
                for d in range(dim):
                    q[d] = q[d] / q_cnt
        if not triggered or q_cnt == 0:
            continue
        finite = True
        biggest = 0.0
        for d in range(dim):
            if not np.isfinite(q[d]):
                finite = False
            biggest = max(biggest, abs(q[d]))
        if not finite or biggest == 0.0:
            continue
        s = 0.0
        for d in range(dim):
            scaled = q[d] / biggest
            s += scaled * scaled
        norm = np.sqrt(s)
        for d in range(dim):
            u_r[i, d] = (q[d] / biggest) / norm
    return o


@dataclass(frozen=True)
class _Table:
    """What u_r reads besides the store (see :func:`robustness_from_store`)."""

    receiver: NDArray[np.int64]
    sender: NDArray[np.int64]
    offset_m: NDArray[np.float64]  # (E, 3)
    in_range: NDArray[np.bool_]
    own_id: NDArray[np.int64]
    dim: int
    beta: int
    thresholds: NDArray[np.float64]
    single_rule: bool
    relay_fallback: bool


def _table(
    span, table_receiver, table_sender, table_offset_m, in_range, own_id, dim, beta,
    thresholds, single_neighbor_vulnerable, unknown_position,
) -> _Table:  # fmt: skip
    tab_rec = np.asarray(table_receiver, dtype=np.int64)
    tab_snd = np.asarray(table_sender, dtype=np.int64)
    if tab_snd.size and int(tab_snd.max()) >= span:
        raise ValueError(f"neighbour ids must lie in [0, {span})")
    tab_off = np.ascontiguousarray(table_offset_m, dtype=np.float64)
    if tab_off.shape[1] < 3:
        tab_off = np.column_stack([tab_off, np.zeros((tab_off.shape[0], 3 - tab_off.shape[1]))])
    return _Table(
        tab_rec, tab_snd, tab_off, np.asarray(in_range, dtype=np.bool_),
        np.asarray(own_id, dtype=np.int64), int(dim), int(beta),
        np.asarray(thresholds, dtype=np.float64), bool(single_neighbor_vulnerable),
        unknown_position == "relay",
    )  # fmt: skip


_NO_MESSAGES = (
    np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
    np.zeros((0, 1), np.int64), np.zeros((0, 1, 2)),
)  # fmt: skip


def _advance(
    store: TwoHopStore,
    messages: tuple,
    step: int,
    max_age_steps: int,
    table: _Table | None,
    threads: int,
) -> tuple[TwoHopStore, NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """Store one step's chunks, and compute u_r and ν when ``table`` is given:
    :func:`_advance_receivers` over every receiver, split in ``threads`` ranges run on
    that many threads (the kernel releases the GIL; receivers are independent)."""
    rec, relay, chunk, reported, offsets = messages
    span = store.span
    span2 = span * span
    step = int(step)
    cutoff = step - int(max_age_steps)
    if rec.size > 1 and (rec[1:] < rec[:-1]).any():
        raise ValueError("messages must be grouped by receiver (non-decreasing)")
    n_recv = 0 if table is None else int(table.own_id.size)
    if rec.size:
        n_recv = max(n_recv, int(rec[-1]) + 1)
    if store.delta_key.size:
        n_recv = max(n_recv, int(store.delta_key[-1] // span2) + 1)
    dim = 2 if table is None else table.dim
    u_r = np.zeros((n_recv if table is not None else 0, dim))
    nu = np.zeros(u_r.shape[0])
    slots = int(reported.shape[1])
    busiest = int(np.bincount(rec).max()) if rec.size else 0
    if store.index is None and store.key.size >= 2**31:
        raise ValueError("a 2-hop store holds at most 2**31 - 1 main rows")
    index = store.index if store.index is not None else _main_index(store.key, span)
    ahead = _PREFETCH_AHEAD if store.key.size >= _PREFETCH_MIN_ROWS else 0
    chunks_ahead = ahead > 0 and reported.nbytes + offsets.nbytes >= _PREFETCH_CHUNKS_MIN_BYTES
    parts = max(1, min(int(threads), n_recv))
    cut = [n_recv * h // parts for h in range(parts + 1)]
    if table is None:
        z = np.zeros(0, np.int64)
        tab = (z, z, np.zeros((0, 3)), np.zeros(0, np.bool_), z, 2, 0, np.zeros(0), False, True)
    else:
        t = table
        tab = (
            t.receiver, t.sender, t.offset_m, t.in_range, t.own_id, t.dim, t.beta,
            t.thresholds, t.single_rule, t.relay_fallback,
        )  # fmt: skip

    def part(h: int):
        i0, i1 = cut[h], cut[h + 1]
        d_rows = int(np.searchsorted(store.delta_key, i1 * span2)) - int(
            np.searchsorted(store.delta_key, i0 * span2)
        )
        n_msg = int(np.searchsorted(rec, i1)) - int(np.searchsorted(rec, i0))
        room = d_rows + n_msg * slots  # pages never written are never touched
        out = np.empty(room, np.int64), np.empty((room, 2)), np.empty(room, np.int64)
        written = _advance_receivers(
            i0, i1,
            store.key, store.values, store.arrived,
            store.delta_key, store.delta_values, store.delta_arrived,
            rec, relay, chunk, reported, offsets, step, cutoff, span,
            table is not None, *tab,
            *index, np.zeros(span, np.int32), ahead, chunks_ahead,
            np.empty(busiest * slots, np.int64), np.empty((busiest * slots, 2)),
            np.empty(busiest * slots, np.int64),
            *out, u_r, nu,
        )  # fmt: skip
        return tuple(a[:written] for a in out)

    pool = kept_pool("two-hop", parts) if parts > 1 else None
    outs = [part(0)] if pool is None else list(pool.map(part, range(parts)))
    # Copies even from one thread: views would keep the kernel's whole buffers alive.
    dkey, dval, darr = (np.concatenate([o[c] for o in outs]) for c in range(3))
    new = TwoHopStore(
        store.key, store.values, store.arrived, span, dkey, dval, darr, index, store.buffers
    )
    if rec.size and (step % _COMPACT_EVERY == 0 or dkey.size > store.key.size // 16 + 1024):
        new = _compacted_store(new, cutoff)
    if table is None:
        return new, None, None
    return new, u_r, nu


def _messages(message_receiver, message_relay, message_chunk, reported, offsets_m) -> tuple:
    chunk = np.ascontiguousarray(message_chunk, dtype=np.int64)
    rows = np.ascontiguousarray(reported, dtype=np.int64)
    # The kernel reads chunk rows unchecked (unsigned): a bad chunk number must not
    # read memory beside them.
    if chunk.size and (chunk.min() < 0 or chunk.max() >= rows.shape[0]):
        raise ValueError(
            f"message_chunk must lie in [0, {rows.shape[0]}) (the rows of reported), "
            f"got [{chunk.min()}, {chunk.max()}]"
        )
    return (
        np.ascontiguousarray(message_receiver, dtype=np.int64),
        np.ascontiguousarray(message_relay, dtype=np.int64),
        chunk,
        rows,
        np.ascontiguousarray(offsets_m, dtype=np.float64),
    )


def merge_chunks(
    store: TwoHopStore,
    message_receiver: NDArray[np.int64],
    message_relay: NDArray[np.int64],
    message_chunk: NDArray[np.int64],
    reported: NDArray[np.int64],
    offsets_m: NDArray[np.float64],
    step: int,
    max_age_steps: int,
    threads: int = 1,
) -> TwoHopStore:
    """Store the chunks delivered at ``step``: one report row per entry (last wins
    among equal ``(receiver, reported, relay)``), main rows refreshed in place, new
    keys into the delta; rows older than ``step − max_age_steps`` are dropped from the
    delta now and from main at the next compaction (they are never read again).

    Args:
        message_receiver, message_relay: (R,) each delivered chunk's receiver (grouped,
            non-decreasing, as delivered) and sender id.
        message_chunk: (R,) row of the chunk's decoded entries in ``reported``.
        reported: (C, m) ids of the chunks' entries, −1 for empty slots.
        offsets_m: (C, m, 2) the relay's east/north offset to each entry (m).
        threads: the receivers split over this many threads (same result).
    """
    msgs = _messages(message_receiver, message_relay, message_chunk, reported, offsets_m)
    if msgs[0].size == 0:
        return store
    return _advance(store, msgs, step, max_age_steps, None, threads)[0]


def merge_chunks_and_robustness(
    store: TwoHopStore,
    message_receiver: NDArray[np.int64],
    message_relay: NDArray[np.int64],
    message_chunk: NDArray[np.int64],
    reported: NDArray[np.int64],
    offsets_m: NDArray[np.float64],
    step: int,
    max_age_steps: int,
    table_receiver: NDArray[np.int64],
    table_sender: NDArray[np.int64],
    table_offset_m: NDArray[np.float64],
    in_range: NDArray[np.bool_],
    own_id: NDArray[np.int64],
    *,
    dim: int = 2,
    beta: int = 1,
    thresholds: NDArray[np.float64],
    single_neighbor_vulnerable: bool = False,
    unknown_position: str = "relay",
    threads: int = 1,
) -> tuple[TwoHopStore, NDArray[np.float64], NDArray[np.float64]]:
    """:func:`merge_chunks` then :func:`robustness_from_store` on the new store, in one
    pass over each receiver's rows (the same numbers, bit for bit: one kernel does
    both). Returns (store, u_r, ν)."""
    msgs = _messages(message_receiver, message_relay, message_chunk, reported, offsets_m)
    table = _table(
        store.span, table_receiver, table_sender, table_offset_m, in_range, own_id, dim,
        beta, thresholds, single_neighbor_vulnerable, unknown_position,
    )  # fmt: skip
    n = table.own_id.size
    if msgs[0].size == 0:
        _, u_r, nu = _advance(store, _NO_MESSAGES, step, max_age_steps, table, threads)
        return store, u_r[:n], nu[:n]
    new, u_r, nu = _advance(store, msgs, step, max_age_steps, table, threads)
    return new, u_r[:n], nu[:n]


def robustness_from_store(
    store: TwoHopStore,
    step: int,
    max_age_steps: int,
    table_receiver: NDArray[np.int64],
    table_sender: NDArray[np.int64],
    table_offset_m: NDArray[np.float64],
    in_range: NDArray[np.bool_],
    own_id: NDArray[np.int64],
    *,
    dim: int = 2,
    beta: int = 1,
    thresholds: NDArray[np.float64],
    single_neighbor_vulnerable: bool = False,
    unknown_position: str = "relay",
    threads: int = 1,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """u_r (n, dim) and ν (n,) of every receiver from its table and its held reports.

    The same quantities as :func:`swarmlink.law.robustness.robustness_control` called
    the way :class:`~swarmlink.runtime.law_program.LawProgram` does (module docstring):
    a report counts if it is at most ``max_age_steps`` old, its relay is an in-range
    entry of the receiver's table, and its robot is neither the receiver nor an in-range
    neighbour; its position is the relay's table offset plus the reported offset.

    Args:
        table_receiver, table_sender: (E,) the receivers' neighbour tables, sorted by
            (receiver, sender); table_offset_m: (E, ≥ dim) offsets (m).
        in_range: (E,) which entries are 1-hop neighbours (range ≤ comm_range_m).
        own_id: (n,) each receiver's global id.
        thresholds: (n,) the r each receiver compares ν with.
        threads: receivers split over this many threads (same result).
    """
    table = _table(
        store.span, table_receiver, table_sender, table_offset_m, in_range, own_id, dim,
        beta, thresholds, single_neighbor_vulnerable, unknown_position,
    )  # fmt: skip
    _, u_r, nu = _advance(store, _NO_MESSAGES, step, max_age_steps, table, threads)
    n = table.own_id.size
    return u_r[:n], nu[:n]
