"""Incremental 2-hop knowledge and the robustness term over it (compiled kernels).

The swarm engine's robots hold, each, the latest 2-hop report per (relay, reported
robot) they heard in the last ``report_max_age_steps``: ~1.1·d² rows per robot (d ≈ 16
neighbours: 300 000 rows at 1 000 robots, 30 M at 100 000), and ~12·d arrive every step
(every neighbour's chunk), most of them refreshing a row already held. :class:`TwoHopStore`
keeps them in a table sorted by ``(receiver, reported, relay)``, so that per step

* the arrivals are sorted once (``np.sort`` of packed keys, in blocks of whole
  receivers) and one linear pass refreshes the rows they match *in place*; keys not
  held go to a small sorted delta (:func:`merge_chunks`); rows older than the age limit
  are dropped when the delta is folded in (every ``_COMPACT_EVERY`` steps) — nothing
  that did not change is copied or re-sorted;
* u_r reads each receiver's rows grouped by reported robot with relays ascending, main
  and delta merged (:func:`robustness_from_store`): exactly the order in which the
  reference kernel :func:`swarmlink.law.robustness.robustness_control` adds them, so
  the two agree bit for bit (``tests/test_two_hop.py`` runs whole engines both ways with
  loss, failures, stale reports, stochastic thresholds and the single-neighbour rule).

Both passes split the receivers over ``threads`` threads (the kernels release the GIL;
same results). The kernels are numba-compiled with an on-disk cache (the first call on a
machine compiles them: a few seconds).
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["TwoHopStore", "merge_chunks", "robustness_from_store"]

#: Rows per sort block: the local row index takes this many low bits of a packed key
#: (more when one receiver alone gets more entries in a step).
_ROW_BITS = 16
#: Fold the delta into main every this many steps (or when it passes 1/16 of main).
_COMPACT_EVERY = 10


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

    Ownership: a merge refreshes ``values``/``arrived`` of main *in place* (copying
    ~d² rows per robot every step is what made the engine slow) and returns the new
    store; the store passed in must not be used afterwards (the law program never does).
    """

    key: NDArray[np.int64]
    values: NDArray[np.float64]
    arrived: NDArray[np.int64]
    span: int
    delta_key: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    delta_values: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    delta_arrived: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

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


@numba.njit(cache=True, nogil=True)
def _refresh_blocks(
    b0,
    b1,
    key,
    val,
    arr,
    dkey,
    dval,
    darr,
    packed,
    row_start,
    block_lo,
    new_val,
    span,
    step,
    row_bits,
    ins_key,
    ins_val,
):  # pragma: no cover
    """Refresh, in place, the main and delta rows of the block-sorted packed arrivals of
    blocks ``b0 ≤ b < b1`` (of equal keys the last in input order wins); the arrivals
    neither holds go to ``ins_key``/``ins_val`` from row 0; returns how many."""
    n_main = key.size
    n_d = dkey.size
    low = (np.int64(1) << row_bits) - 1
    span2 = span * span
    i = np.searchsorted(key, block_lo[b0] * span2) if b0 < b1 else 0
    d = np.searchsorted(dkey, block_lo[b0] * span2) if b0 < b1 else 0
    m = 0
    for b in range(b0, b1):
        base = block_lo[b] * span2
        first = row_start[b]
        end = row_start[b + 1]
        r = first
        while r < end:
            kk = (packed[r] >> row_bits) + base
            while r + 1 < end and (packed[r + 1] >> row_bits) + base == kk:
                r += 1
            src = first + (packed[r] & low)
            r += 1
            while i < n_main and key[i] < kk:
                i += 1
            if i < n_main and key[i] == kk:
                val[i, 0] = new_val[src, 0]
                val[i, 1] = new_val[src, 1]
                arr[i] = step
                continue
            while d < n_d and dkey[d] < kk:
                d += 1
            if d < n_d and dkey[d] == kk:
                dval[d, 0] = new_val[src, 0]
                dval[d, 1] = new_val[src, 1]
                darr[d] = step
                continue
            ins_key[m] = kk
            ins_val[m, 0] = new_val[src, 0]
            ins_val[m, 1] = new_val[src, 1]
            m += 1
    return m


def _refresh(args: tuple, parts: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """:func:`_refresh_blocks` over all blocks, split in ``parts`` ranges run on that
    many threads (the kernel releases the GIL; the ranges touch disjoint rows); returns
    the arrivals neither table holds, in key order."""
    packed, row_start, block_lo = args[6], args[7], args[8]
    n_blocks = block_lo.size
    parts = max(1, min(parts, n_blocks))
    cut = [n_blocks * h // parts for h in range(parts + 1)]
    first = [int(row_start[c]) for c in cut]
    ins_key = np.empty(packed.size, dtype=np.int64)
    ins_val = np.empty((packed.size, 2))

    def part(h: int) -> int:
        out = ins_key[first[h] :], ins_val[first[h] :]
        return _refresh_blocks(cut[h], cut[h + 1], *args, *out)

    found = [part(0)] if parts == 1 else list(_pool(parts).map(part, range(parts)))
    keys = [ins_key[first[h] : first[h] + found[h]] for h in range(parts)]
    vals = [ins_val[first[h] : first[h] + found[h]] for h in range(parts)]
    return np.concatenate(keys), np.concatenate(vals)


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(threads: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``threads`` workers (kept: starting threads every step
    would cost more than a small step)."""
    pool = _POOLS.get(threads)
    if pool is None:
        pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="two-hop")
    return pool


def _blocks(
    receiver: NDArray[np.int64], span: int, limit_bits: int, key_bits: int = _ROW_BITS
) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """Cut receiver-grouped messages into blocks of whole receivers, at most
    ``2**limit_bits`` messages each, whose packed keys (``key_bits`` low bits for the
    row) fit int64: (first receiver, first message) per block, the end appended. None
    when one receiver alone has more messages than a block holds."""
    n_rows = receiver.size
    limit = 1 << limit_bits
    room = (1 << (63 - key_bits)) // (span * span)  # receiver indices per block
    starts = np.flatnonzero(np.diff(receiver, prepend=-1))  # each receiver's first row
    run_end = np.append(starts[1:], n_rows)
    if room < 1 or np.any(run_end - starts > limit):
        return None
    run_rec = receiver[starts]
    cuts, firsts = [0], []
    g = 0
    while g < starts.size:
        firsts.append(int(run_rec[g]))
        by_rows = int(np.searchsorted(run_end, starts[g] + limit, side="right"))
        by_ids = int(np.searchsorted(run_rec, run_rec[g] + room, side="left"))
        g = min(by_rows, by_ids)
        cuts.append(int(starts[g]) if g < starts.size else n_rows)
    return np.asarray(firsts, dtype=np.int64), np.asarray(cuts, dtype=np.int64)


@numba.njit(cache=True)
def _pack_chunks(
    msg_rec, msg_relay, msg_chunk, reported, offsets, block_lo, block_start, span, row_bits
):  # pragma: no cover
    """Packed sort keys of every chunk entry, ``(local key << row_bits) | row in block`` (the
    low bits give the row back and order ties by input), and the rows' offsets (D, 2)
    in arrival order (consecutive rows share a chunk: read once, sequentially)."""
    # Entries per chunk first (one pass over the chunks in order): counting per
    # delivered message would read each chunk's row again at a random place.
    per_chunk = np.zeros(reported.shape[0], dtype=np.int64)
    for c in range(reported.shape[0]):
        for j in range(reported.shape[1]):
            per_chunk[c] += reported[c, j] >= 0
    n_out = 0
    for r in range(msg_rec.size):
        n_out += per_chunk[msg_chunk[r]]
    packed = np.empty(n_out, dtype=np.int64)
    vals = np.empty((n_out, 2))
    row_start = np.empty(block_start.size, dtype=np.int64)
    m = 0
    for b in range(block_start.size - 1):
        lo = block_lo[b]
        a = block_start[b]
        row_start[b] = m
        for r in range(a, block_start[b + 1]):
            c = msg_chunk[r]
            head = (msg_rec[r] - lo) * span
            for j in range(reported.shape[1]):
                k = reported[c, j]
                if k >= 0:
                    local = (head + k) * span + msg_relay[r]
                    packed[m] = (local << row_bits) | (m - row_start[b])
                    vals[m, 0] = offsets[c, j, 0]
                    vals[m, 1] = offsets[c, j, 1]
                    m += 1
    row_start[block_start.size - 1] = m
    return packed, row_start, vals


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
    keys into the delta; rows older than ``step − max_age_steps`` are dropped at the
    next compaction (they are never read again).

    Args:
        message_receiver, message_relay: (R,) each delivered chunk's receiver (grouped,
            non-decreasing, as delivered) and sender id.
        message_chunk: (R,) row of the chunk's decoded entries in ``reported``.
        reported: (C, m) ids of the chunks' entries, −1 for empty slots.
        offsets_m: (C, m, 2) the relay's east/north offset to each entry (m).
        threads: the arrivals' blocks split over this many threads (same result).
    """
    rec = np.asarray(message_receiver, dtype=np.int64)
    if rec.size == 0:
        return store
    if np.any(np.diff(rec) < 0):
        raise ValueError("messages must be grouped by receiver (non-decreasing)")
    span = store.span
    rep = np.ascontiguousarray(reported, dtype=np.int64)
    slot_bits = max(int(rep.shape[1]) - 1, 0).bit_length()
    # Low key bits carry the row in its block: 16, or enough for the busiest receiver.
    busiest = int(np.bincount(rec - rec[0]).max())
    row_bits = max(_ROW_BITS, busiest.bit_length() + slot_bits)
    blocks = _blocks(rec, span, row_bits - slot_bits, row_bits)
    if blocks is None:
        raise ValueError(
            f"2-hop keys do not fit int64: {busiest} chunks to one robot in a step with "
            f"ids below {span}"
        )
    lo, start = blocks
    packed, row_start, vals = _pack_chunks(
        rec,
        np.asarray(message_relay, dtype=np.int64),
        np.asarray(message_chunk, dtype=np.int64),
        rep,
        np.ascontiguousarray(offsets_m, dtype=np.float64),
        lo,
        start,
        span,
        row_bits,
    )
    for a, b in itertools.pairwise(row_start.tolist()):
        packed[a:b].sort()
    step = int(step)
    cutoff = step - int(max_age_steps)
    args = (
        store.key, store.values, store.arrived,
        store.delta_key, store.delta_values, store.delta_arrived,
        packed, row_start, lo, vals, span, step, row_bits,
    )  # fmt: skip
    ins_key, ins_val = _refresh(args, int(threads))
    dkey, dval, darr = store.delta_key, store.delta_values, store.delta_arrived
    if ins_key.size:
        arrived = np.full(ins_key.size, step, dtype=np.int64)
        dkey, dval, darr = _union(dkey, dval, darr, ins_key, ins_val, arrived, cutoff)
    out = TwoHopStore(store.key, store.values, store.arrived, span, dkey, dval, darr)
    if step % _COMPACT_EVERY == 0 or dkey.size > store.key.size // 16 + 1024:
        out = out.compacted(cutoff)
    return out


@numba.njit(cache=True, nogil=True)
def _robustness_rows(
    i0,
    i1,
    key,
    val,
    arrived,
    dkey,
    dval,
    darr,
    cutoff,
    span,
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
    mark,
    u_r,
    nu,
):  # pragma: no cover
    """u_r and ν of receivers ``i0 ≤ i < i1`` into ``u_r``/``nu`` (see
    robustness_from_store); ``mark`` is (span,) zeros, and zeros again on return.

    Main and delta rows are read as one sorted sequence (their keys are disjoint)."""
    span2 = span * span
    big = np.iinfo(np.int64).max
    p = np.searchsorted(key, i0 * span2)
    dq = np.searchsorted(dkey, i0 * span2)
    t = np.searchsorted(tab_rec, i0)
    n_rows = key.size
    n_d = dkey.size
    n_tab = tab_rec.size
    q = np.zeros(3)
    inv_span = 1.0 / span
    for i in range(i0, i1):
        # Mark the receiver's table: +row+1 for in-range neighbours, -(row+1) for
        # out-of-range entries (they locate relay offsets but are not 1-hop).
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
        lo = i * span2
        hi = lo + span2
        while p < n_rows and key[p] < lo:
            p += 1
        while dq < n_d and dkey[dq] < lo:
            dq += 1
        n_two = 0
        n_path = 0
        qx = 0.0
        qy = 0.0
        qz = 0.0
        q_cnt = 0
        while True:
            km = key[p] if p < n_rows and key[p] < hi else big
            kd = dkey[dq] if dq < n_d and dkey[dq] < hi else big
            if km == big and kd == big:
                break
            # rep = (key − lo) // span without a 64-bit division (tens of cycles) per
            # group: a float estimate, corrected by one step.
            off = min(km, kd) - lo
            rep = np.int64(off * inv_span)
            if rep * span > off:
                rep -= 1
            elif (rep + 1) * span <= off:
                rep += 1
            first = lo + rep * span  # key of (i, rep, relay 0)
            end = first + span
            if rep == me or mark[rep] > 0:  # itself or a 1-hop neighbour: not 2-hop
                while p < n_rows and key[p] < end:
                    p += 1
                while dq < n_d and dkey[dq] < end:
                    dq += 1
                continue
            # One reported robot: its rows, relays ascending (main and delta merged).
            c = 0
            cnt = 0.0
            px = 0.0
            py = 0.0
            pz = 0.0
            while True:
                km = key[p] if p < n_rows and key[p] < end else big
                kd = dkey[dq] if dq < n_d and dkey[dq] < end else big
                if km == big and kd == big:
                    break
                if km < kd:
                    kk, v0, v1, age_ok = km, val[p, 0], val[p, 1], arrived[p] >= cutoff
                    p += 1
                else:
                    kk, v0, v1, age_ok = kd, dval[dq, 0], dval[dq, 1], darr[dq] >= cutoff
                    dq += 1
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
                c += 1
            if c == 0:
                continue
            n_two += 1
            if c <= beta:
                n_path += 1
                if cnt > 0:
                    qx += px / cnt
                    qy += py / cnt
                    qz += pz / cnt
                    q_cnt += 1
        q[0] = qx
        q[1] = qy
        q[2] = qz
        for r in range(t0, t1):
            mark[tab_snd[r]] = 0
        n_pi = n_nb + n_two
        v = n_path / n_pi if n_pi > 0 else 0.0
        nu[i] = v
        if single_rule and n_nb == 1:
            for r in range(t0, t1):
                if tab_in[r]:
                    for d in range(dim):
                        q[d] = 0.0 + tab_off[r, d]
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


def _robustness(args: tuple, n: int, dim: int, span: int, parts: int):
    """:func:`_robustness_rows` over every receiver, split in ``parts`` ranges run on
    that many threads (the kernel releases the GIL; receivers are independent: the same
    numbers); returns (u_r, ν)."""
    u_r = np.zeros((n, dim))
    nu = np.zeros(n)

    def part(h: int) -> None:
        mark = np.zeros(span, dtype=np.int64)
        _robustness_rows(n * h // parts, n * (h + 1) // parts, *args, mark, u_r, nu)

    if parts == 1:
        part(0)
    else:
        list(_pool(parts).map(part, range(parts)))
    return u_r, nu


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
    n = int(own_id.size)
    tab_rec = np.asarray(table_receiver, dtype=np.int64)
    tab_snd = np.asarray(table_sender, dtype=np.int64)
    if tab_snd.size and int(tab_snd.max()) >= store.span:
        raise ValueError(f"neighbour ids must lie in [0, {store.span})")
    tab_off = np.ascontiguousarray(table_offset_m, dtype=np.float64)
    if tab_off.shape[1] < 3:
        tab_off = np.column_stack([tab_off, np.zeros((tab_off.shape[0], 3 - tab_off.shape[1]))])
    args = (
        store.key, store.values, store.arrived,
        store.delta_key, store.delta_values, store.delta_arrived,
        int(step) - int(max_age_steps), store.span, tab_rec, tab_snd, tab_off,
        np.asarray(in_range, dtype=np.bool_), np.asarray(own_id, dtype=np.int64),
        int(dim), int(beta), np.asarray(thresholds, dtype=np.float64),
        bool(single_neighbor_vulnerable), unknown_position == "relay",
    )  # fmt: skip
    return _robustness(args, n, int(dim), store.span, max(1, int(threads)))
