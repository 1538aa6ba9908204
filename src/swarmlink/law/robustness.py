"""Robustness term u_r (SPEC §5; Ghedini et al. 2017).

A robot i learns its 2-hop neighbourhood from its neighbours' broadcast neighbour lists
(the field's ``"<id>secondhop"`` message). Given those *reports* it computes

* ``Π_i``: robots 1 or 2 hops away (self excluded),
* for each robot k exactly 2 hops away, ``c_ik``: the number of distinct relays j
  (neighbours of i) that reported k (= common neighbours of i and k),
* ``Path_i(β) = {k exactly 2 hops away : c_ik ≤ β}`` (β = 1: a single relay),
* ``ν_i = |Path_i(β)| / |Π_i|`` (0 when Π_i is empty),
* ``q_i``: barycentre of ``Path_i(β)`` relative to i, and
* ``u_r,i = ξ_r(ν_i) q_i / ‖q_i‖`` with ``ξ_r = 1`` iff ``ν_i ≥ r``.

Inputs are grouped by *local* receiver index; robot ids (own, neighbour, relay,
reported) are *global* ints as read from packets. Decisions made here:

* A report counts only if its relay is in the receiver's current 1-hop list (a path
  i–j–k needs the link i–j); reports naming the receiver itself or the relay itself are
  ignored; repeated reports of the same (relay, robot) count once.
* A reported robot that is also a 1-hop neighbour is 1-hop, never 2-hop.
* Position of a 2-hop robot k: the mean of its finite ``reported_offset_m`` rows. The
  field messages carry ids only, so with ``unknown_position="relay"`` (default) a NaN
  offset is replaced by the relay's own offset: u_r then pulls toward the critical
  relay(s). With ``"skip"`` such robots still count in ν but not in q.
* ``q_i`` undefined (no member with a known position) or ``‖q_i‖ = 0`` gives u_r = 0.
* ``single_neighbor_vulnerable=True`` (Ghedini's reference code): a robot with exactly
  one 1-hop neighbour is always triggered (ξ = 1) and u_r is the unit vector toward that
  neighbour (its only, hence critical, link), whatever ν and q are. Zero if coincident.

Implementation (the swarm engine calls this every step for all robots): (receiver, id)
pairs become int64 keys ``receiver · span + id``; a direct-address table marks each
receiver's 1-hop neighbours and itself, so classifying a report is O(1); the 2-hop
reports are sorted once by (receiver, robot, relay), which gives the pairs, c_ik and
every report's pair; positions are then summed in input order, so results do not
depend on how the work is split. Reports grouped by receiver (as the engine and
:func:`oracle_two_hop_reports` produce them) are handled in cache-sized blocks of whole
receivers. See ``benchmarks/kernels.py`` for timings.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.graph import EdgeList, segment_sum
from swarmlink.law.connectivity import _check_star, _norm_and_unit

__all__ = [
    "RobustnessTerms",
    "TwoHopReports",
    "oracle_two_hop_reports",
    "robustness_control",
]


@dataclass(frozen=True)
class TwoHopReports:
    """Rows "receiver heard from neighbour ``relay_id`` that it has neighbour ``reported_id``".

    Attributes:
        receiver: (R,) local receiver index.
        relay_id: (R,) global id of the neighbour that sent the list.
        reported_id: (R,) global id of a robot in that list.
        reported_offset_m: (R, m) position of ``reported_id`` relative to the receiver
            (m), NaN rows where unknown.
    """

    receiver: NDArray[np.int64]
    relay_id: NDArray[np.int64]
    reported_id: NDArray[np.int64]
    reported_offset_m: NDArray[np.float64]


@dataclass(frozen=True)
class RobustnessTerms:
    """Per-receiver robustness quantities (n = n_receivers, K = number of 2-hop pairs).

    Attributes:
        u_r: (n, m) robustness term (unit vector or zero).
        vulnerability: (n,) ν_i = |Path_i(β)| / |Π_i| (0 when Π_i is empty).
        barycentre_m: (n, m) q_i relative to the receiver (m); NaN where undefined.
        threshold: (n,) the r each receiver compared ν against.
        triggered: (n,) bool, ξ_r as applied (includes the single-neighbour rule).
        single_neighbor: (n,) bool, receivers triggered by the single-neighbour rule.
        n_neighbors: (n,) int, |1-hop list|.
        n_pi: (n,) int, |Π_i|.
        n_two_hop: (n,) int, robots exactly 2 hops away.
        n_path: (n,) int, |Path_i(β)|.
        two_hop_receiver: (K,) int, local receiver of each (i, k) 2-hop pair, sorted.
        two_hop_id: (K,) int, global id k (ascending within a receiver).
        path_count: (K,) int, c_ik (distinct relays).
        in_path: (K,) bool, c_ik ≤ β.
    """

    u_r: NDArray[np.float64]
    vulnerability: NDArray[np.float64]
    barycentre_m: NDArray[np.float64]
    threshold: NDArray[np.float64]
    triggered: NDArray[np.bool_]
    single_neighbor: NDArray[np.bool_]
    n_neighbors: NDArray[np.int64]
    n_pi: NDArray[np.int64]
    n_two_hop: NDArray[np.int64]
    n_path: NDArray[np.int64]
    two_hop_receiver: NDArray[np.int64]
    two_hop_id: NDArray[np.int64]
    path_count: NDArray[np.int64]
    in_path: NDArray[np.bool_]


def _int_array(name: str, values: ArrayLike, length: int | None = None) -> NDArray[np.int64]:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size == 0:
        arr = arr.astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    if length is not None and arr.size != length:
        raise ValueError(f"{name} must have length {length}, got {arr.size}")
    return arr.astype(np.int64, copy=False)


def _thresholds(
    threshold: float | ArrayLike | np.random.Generator, n_receivers: int
) -> NDArray[np.float64]:
    if isinstance(threshold, np.random.Generator):
        # Stochastic threshold r ~ U(0, 1), one draw per receiver per call.
        return threshold.random(n_receivers)
    arr = np.asarray(threshold, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n_receivers, float(arr))
    if arr.shape != (n_receivers,):
        raise ValueError(
            f"threshold must be a float, ({n_receivers},) draws or a Generator, got {arr.shape}"
        )
    if np.any(np.isnan(arr)):
        raise ValueError("threshold contains NaN")
    return arr


_INT64_MAX = int(np.iinfo(np.int64).max)
#: Largest key window (receivers in a block · id span) given a direct-address table for
#: its membership tests (bytes, or 2 bytes with ≥ 254 neighbours); beyond it they fall
#: back to ``np.searchsorted`` (same answers, slower).
_TABLE_MAX_KEYS = 1 << 24
#: Largest sort key that may carry the row index in its low bits (see below); tests lower
#: it to exercise the argsort fallback.
_PACKED_KEY_MAX = _INT64_MAX
#: Report rows per block of whole receivers (the block's temporaries fit a core's L2).
_BLOCK_ROWS = 1 << 15


@dataclass(frozen=True)
class _Census:
    """Per-call inputs of the per-block passes of :func:`robustness_control`.

    ``table`` is scratch owned by one call, all zero between blocks. Entries are the
    receivers' 1-hop neighbours and the receivers themselves, keyed ``receiver · span +
    id`` and sorted, so each receiver's entries are contiguous; an entry's *slot* is its
    place among its receiver's entries, plus one.
    """

    rr: NDArray[np.int64]  # (R,) report receiver
    relay: NDArray[np.int64]  # (R,) relay id (key space)
    rep: NDArray[np.int64]  # (R,) reported id (key space)
    rep_off: NDArray[np.float64]  # (R, m) reported offsets
    off: NDArray[np.float64]  # (E, m) 1-hop offsets
    span: int  # key = receiver · span + id
    slot_bits: int  # a receiver's slots minus one are < 2**slot_bits
    entry_key: NDArray[np.int64]  # (M,) sorted entry keys
    entry_edge: NDArray[np.int64]  # (M,) edge index of each entry, -1 for a receiver
    entry_slot: NDArray[np.integer]  # (M,) slot of each entry, self_slot for a receiver
    self_slot: int  # the slot marking a receiver itself (the table dtype's maximum)
    first_entry: NDArray[np.int64]  # (n,) position of each receiver's first entry
    table: NDArray[np.integer] | None  # zeroed scratch over one block's key window
    relay_fallback: bool  # unknown_position == "relay"


def _two_hop_reports(
    census: _Census, rows: slice, receivers: tuple[int, int]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The reports among ``rows`` that name a robot 2 hops away through a 1-hop relay.

    ``rows`` only hold reports to ``receivers`` (a range). A report counts only if its
    robot is neither the receiver nor one of its 1-hop neighbours and its relay is a
    1-hop neighbour (so a relay reporting itself drops out too). Returns their row
    indices (ascending), their ``(receiver · span + robot) · 2**slot_bits + relay slot``
    keys, and the relay's position among the entries.
    """
    span, lo = census.span, receivers[0]
    rec, via, rep = census.rr[rows], census.relay[rows], census.rep[rows]
    window = slice(*np.searchsorted(census.entry_key, [lo * span, receivers[1] * span]))
    query = rec - lo
    query *= span
    query += rep
    table = census.table
    if table is not None:
        # Direct-address table over the block's keys holding each entry's slot (0: no
        # entry): O(1) steps per query where np.searchsorted takes ~log2(M) branchy
        # ones, and queries grouped by receiver read nearby bytes.
        local = census.entry_key[window] - lo * span
        table[local] = census.entry_slot[window]
        found = np.flatnonzero(table.take(query) == 0)
        rec, via, rep = rec.take(found), via.take(found), rep.take(found)
        query = rec - lo
        query *= span
        query += via
        slot = table.take(query).astype(np.int64)
        table[local] = 0
        is_relay = slot != census.self_slot
    else:
        found = np.flatnonzero(~_lookup(census.entry_key[window] - lo * span, query)[0])
        rec, via, rep = rec.take(found), via.take(found), rep.take(found)
        hit, pos = _lookup(census.entry_key, rec * span + via)
        slot = (pos - census.first_entry.take(rec) + 1) * hit
        is_relay = census.entry_edge.take(pos) >= 0
    is_relay &= slot != 0
    key = rec * span
    key += rep
    if not is_relay.all():
        keep = np.flatnonzero(is_relay)
        found, key, slot, rec = found.take(keep), key.take(keep), slot.take(keep), rec.take(keep)
    slot -= 1  # < 2**slot_bits
    key <<= census.slot_bits
    key |= slot
    # The relay's entry (its edge gives the offset used for unknown positions).
    relay_entry = census.first_entry.take(rec) + slot
    found += rows.start
    return found, key, relay_entry


def _pair_census(
    census: _Census, rows: slice, receivers: tuple[int, int]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """2-hop pairs from the reports ``rows``: *all* reports to the ``receivers`` range.

    Returns, per (receiver, 2-hop robot) pair in ascending key order: the key
    ``receiver · span + robot``, c_ik (distinct relays), the sum of the robot's known
    positions (m), and how many there were (as float).
    """
    found, trip, relay_entry = _two_hop_reports(census, rows, receivers)
    # Sort (receiver, 2-hop robot, relay slot) once; pairs, distinct relays per pair and
    # each row's pair index all follow from that order.
    n_rows = found.size
    row_bits = max(n_rows - 1, 0).bit_length()
    if ((receivers[1] * census.span << census.slot_bits) - 1) << row_bits <= _PACKED_KEY_MAX:
        # With the row index in its low bits, np.sort (much faster than argsort) gives
        # the permutation too. Ties need no particular order: sums run in input order.
        trip <<= row_bits
        trip |= np.arange(n_rows)
        trip.sort()
        order = trip & ((1 << row_bits) - 1)
        trip >>= row_bits
    else:
        order = np.argsort(trip)
        trip = trip.take(order)
    pair_sorted = trip >> census.slot_bits
    new_pair = np.ones(n_rows, dtype=bool)
    np.not_equal(pair_sorted[1:], pair_sorted[:-1], out=new_pair[1:])
    starts = np.flatnonzero(new_pair)
    n_pairs = starts.size
    pair_keys = pair_sorted.take(starts)
    group_size = np.diff(np.append(starts, n_rows))
    rank = _spread(np.arange(n_pairs), starts, n_rows)
    pair_idx = np.empty(n_rows, dtype=np.int64)
    pair_idx[order] = rank
    # Rows repeating the (pair, relay) of the previous sorted row: the same relay again.
    repeat = np.flatnonzero(trip[1:] == trip[:-1]) + 1
    path_count = group_size - np.bincount(rank.take(repeat), minlength=n_pairs)

    # A 2-hop robot's position: the mean of its reported offsets, in input order.
    pos = np.take(census.rep_off, found, axis=0)
    unknown = np.flatnonzero(~_rows_finite(pos))
    if census.relay_fallback:
        relay_edge = census.entry_edge.take(relay_entry.take(unknown))
        pos[unknown] = np.take(census.off, relay_edge, axis=0)
        pos_cnt = group_size.astype(np.float64)
    else:
        pos[unknown] = 0.0
        known = np.ones(n_rows)
        known[unknown] = 0.0
        pos_cnt = np.bincount(pair_idx, weights=known, minlength=n_pairs)
    return pair_keys, path_count, _row_sums(pos, pair_idx, n_pairs), pos_cnt


def _lookup(
    sorted_keys: NDArray[np.int64], keys: NDArray[np.int64]
) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Whether each key is in ``sorted_keys`` and, where it is, its position."""
    if sorted_keys.size == 0:
        return np.zeros(keys.size, dtype=bool), np.zeros(keys.size, dtype=np.int64)
    pos = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
    return sorted_keys[pos] == keys, pos


def _spread(values: NDArray[np.int64], starts: NDArray[np.int64], size: int) -> NDArray[np.int64]:
    """``np.repeat(values, run lengths)`` for runs beginning at ascending ``starts``
    (``starts[0] == 0``), as a cumulative sum of the steps (faster than np.repeat)."""
    out = np.zeros(size, dtype=np.int64)
    if size:
        out[starts] = np.diff(values, prepend=0)
        np.cumsum(out, out=out)
    return out


def _row_sums(
    values: NDArray[np.float64], index: NDArray[np.int64], size: int
) -> NDArray[np.float64]:
    """(size, m) sums of the (R, m) rows of ``values`` by ``index``, added in row order.

    The same numbers as :func:`swarmlink.graph.segment_sum` (per-column ``bincount``),
    bit for bit: each output entry is ``0.0`` plus its rows in input order. For m = 2
    one ``np.add.at`` on complex numbers adds both coordinates at once.
    """
    dim = values.shape[1]
    if dim == 2:
        out = np.zeros(size, dtype=np.complex128)
        np.add.at(out, index, np.ascontiguousarray(values).view(np.complex128).ravel())
        return out.view(np.float64).reshape(size, 2)
    cols = np.zeros((dim, size))
    for col in range(dim):
        np.add.at(cols[col], index, values[:, col])
    return np.ascontiguousarray(cols.T)


def _has_inf(values: NDArray[np.float64]) -> bool:
    """Whether any entry is ±inf (NaN entries allowed); two reductions, no temporaries."""
    if values.size == 0:
        return False
    return bool(
        np.fmax.reduce(values, axis=None) == np.inf or np.fmin.reduce(values, axis=None) == -np.inf
    )


def _rows_finite(values: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(R,) whether every entry of each row of an (R, m) array is finite."""
    # Column by column: numpy's reduction over a short last axis is very slow.
    finite = np.isfinite(values[:, 0])
    for col in range(1, values.shape[1]):
        finite &= np.isfinite(values[:, col])
    return finite


def _unsigned_max(*arrays: NDArray[np.int64]) -> int:
    """Largest entry read as uint64 (so any negative entry gives ≥ 2**63); -1 if all empty.

    One reduction per array checks ``0 ≤ a < bound`` as ``_unsigned_max(a) < bound``.
    """
    return max((int(a.view(np.uint64).max()) for a in arrays if a.size), default=-1)


def _id_range(*arrays: NDArray[np.int64]) -> tuple[int, int]:
    """(min, max) over all entries of the non-empty arrays (for error messages)."""
    full = [a for a in arrays if a.size]
    return min(int(a.min()) for a in full), max(int(a.max()) for a in full)


def _unit_rows(vectors: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows scaled to unit norm; zero (or NaN) rows become zero."""
    return _norm_and_unit(np.where(_rows_finite(vectors)[:, None], vectors, 0.0))[1]


def _key_layout(
    id_span: int | None,
    n: int,
    slots: int,
    own: NDArray[np.int64],
    nbr: NDArray[np.int64],
    relay: NDArray[np.int64],
    rep: NDArray[np.int64],
) -> tuple[int, NDArray[np.int64] | None, tuple[NDArray[np.int64], ...]]:
    """Choose the id span of the combined keys ``receiver · span + id``.

    Returns ``(span, ids, (own, nbr, relay, rep))``: with ``ids`` None the global ids are
    used as they are (all in ``[0, span)``); otherwise they were replaced by their dense
    ranks in the sorted distinct ``ids``. ``n · span · slots`` must fit in int64 (the
    (receiver, 2-hop robot, relay slot) keys).
    """
    top = _unsigned_max(own, nbr, relay, rep)  # ≥ 2**63 iff some id is negative
    if id_span is not None:
        if isinstance(id_span, bool) or int(id_span) != id_span or id_span < 1:
            raise ValueError(f"id_span must be a positive integer or None, got {id_span!r}")
        span = int(id_span)
        if top >= span:
            lo, hi = _id_range(own, nbr, relay, rep)
            raise ValueError(
                f"ids (own, neighbour, relay, reported) must lie in [0, id_span={span}), "
                f"got range [{lo}, {hi}]"
            )
        if n * span * slots > _INT64_MAX:
            raise ValueError(
                f"n_receivers·id_span·{slots} = {n}·{span}·{slots} exceeds int64 "
                f"(2**63 − 1); use a smaller id_span or id_span=None"
            )
        return span, None, (own, nbr, relay, rep)
    if n * (top + 1) * slots <= _INT64_MAX:
        return top + 1, None, (own, nbr, relay, rep)
    # Negative or huge ids: dense ranks (a sort of all ids, the slow path).
    ids = np.sort(np.concatenate([own, nbr, relay, rep]))
    distinct = np.ones(ids.size, dtype=bool)
    np.not_equal(ids[1:], ids[:-1], out=distinct[1:])
    ids = ids[distinct]
    span = max(int(ids.size), 1)
    if n * span * slots > _INT64_MAX:
        raise ValueError(
            f"n_receivers·(distinct ids)·{slots} = {n}·{span}·{slots} exceeds int64 (2**63 − 1)"
        )
    ranked = tuple(np.searchsorted(ids, a) for a in (own, nbr, relay, rep))
    return span, ids, ranked


def robustness_control(
    receiver: ArrayLike,
    neighbor_id: ArrayLike,
    offsets_m: ArrayLike,
    own_id: ArrayLike,
    report_receiver: ArrayLike,
    relay_id: ArrayLike,
    reported_id: ArrayLike,
    reported_offset_m: ArrayLike,
    n_receivers: int,
    *,
    beta: int = 1,
    threshold: float | ArrayLike | np.random.Generator = 0.5,
    single_neighbor_vulnerable: bool = False,
    unknown_position: Literal["relay", "skip"] = "relay",
    id_span: int | None = None,
) -> RobustnessTerms:
    """Robustness term of Ghedini et al. from 1-hop and 2-hop knowledge (module doc).

    Args:
        receiver: (E,) local receiver index of each 1-hop entry.
        neighbor_id: (E,) global id of the neighbour (no duplicates per receiver, never
            the receiver itself).
        offsets_m: (E, m) perceived ``p_neighbour − p_receiver`` (m).
        own_id: (n_receivers,) global id of each receiver.
        report_receiver, relay_id, reported_id, reported_offset_m: the 2-hop reports, see
            :class:`TwoHopReports` ((R,) ints and (R, m) floats, NaN = unknown).
        n_receivers: number of local robots.
        beta: β ≥ 0, the path-count bound of ``Path_i(β)``.
        threshold: fixed r (float), explicit per-receiver draws (n_receivers,), or a
            ``numpy.random.Generator`` from which r ~ U(0, 1) is drawn per receiver
            (stochastic threshold; pass the draws to keep the call pure). 0.5 is our
            default, not a value from the sources.
        single_neighbor_vulnerable: apply the single-neighbour rule (module doc).
        unknown_position: ``"relay"`` or ``"skip"`` for NaN reported offsets.
        id_span: the caller's bound on the global ids: all own, neighbour, relay and
            reported ids lie in ``[0, id_span)`` (checked, one pass each). Results are the
            same with or without it. ``None``: the span is ``max id + 1``, or dense ranks
            of the ids (an extra sort, slower) if some id is negative or huge.

    Robots are keyed internally as ``(receiver · span + id) · slots + relay slot`` in
    int64, with ``slots = 2**ceil(log2(max 1-hop degree + 1))`` (≤ 2·max degree), so
    ``n_receivers · span · slots`` must not exceed 2**63 − 1: a ValueError says so if an
    ``id_span`` breaks it (e.g. 10 000 receivers of degree < 32 allow id_span < 2.8e13).

    Returns:
        A :class:`RobustnessTerms`.
    """
    rec, off = _check_star(receiver, offsets_m, n_receivers)
    n = int(n_receivers)
    dim = off.shape[1]
    nbr = _int_array("neighbor_id", neighbor_id, rec.size)
    own = _int_array("own_id", own_id, n)
    rr = _int_array("report_receiver", report_receiver)
    n_rep = rr.size
    relay = _int_array("relay_id", relay_id, n_rep)
    rep = _int_array("reported_id", reported_id, n_rep)
    rep_off = np.asarray(reported_offset_m, dtype=np.float64)
    if rep_off.size == 0 and n_rep == 0:
        rep_off = rep_off.reshape(0, dim)
    if rep_off.shape != (n_rep, dim):
        raise ValueError(f"reported_offset_m must be ({n_rep}, {dim}), got {rep_off.shape}")
    if _has_inf(rep_off):
        raise ValueError("reported_offset_m must be finite or NaN (unknown), not inf")
    grouped = n_rep > 1 and bool(np.all(rr[1:] >= rr[:-1]))  # as sent: by receiver
    if (rr[0] < 0 or rr[-1] >= n) if grouped else _unsigned_max(rr) >= n:
        raise ValueError(f"report_receiver indices must lie in [0, {n})")
    if isinstance(beta, bool) or int(beta) != beta or beta < 0:
        raise ValueError(f"beta must be a non-negative integer, got {beta!r}")
    if unknown_position not in ("relay", "skip"):
        raise ValueError(f"unknown_position must be 'relay' or 'skip', got {unknown_position!r}")
    if np.any(nbr == own[rec]):
        bad = np.flatnonzero(nbr == own[rec])
        raise ValueError(f"a receiver lists itself as a neighbour (edges {bad[:10].tolist()})")
    thresholds = _thresholds(threshold, n)

    n_neighbors = np.bincount(rec, minlength=n).astype(np.int64)
    # A receiver's entries are its neighbours and itself: a relay's place among them
    # (< degree + 1 ≤ 2**slot_bits) tells relays apart in a combined key.
    slot_bits = int(n_neighbors.max()).bit_length() if n else 0
    span, ids, (own, nbr, relay, rep) = _key_layout(
        id_span, n, 1 << slot_bits, own, nbr, relay, rep
    )

    nkey = rec * span + nbr
    edge = np.arange(rec.size)
    if nkey.size > 1 and not np.all(nkey[1:] > nkey[:-1]):
        edge = np.argsort(nkey, kind="stable")
        nkey = nkey[edge]
        if np.any(nkey[1:] == nkey[:-1]):
            raise ValueError("a receiver's 1-hop list names the same neighbour twice")
    self_key = np.arange(n) * span + own
    at = np.searchsorted(nkey, self_key)
    entry_key = np.insert(nkey, at, self_key)  # each receiver's entries are contiguous
    entry_edge = np.insert(edge, at, -1)  # edge index of each entry, -1: the receiver
    first_entry = np.zeros(n, dtype=np.int64)
    np.cumsum(n_neighbors[:-1] + 1, out=first_entry[1:])
    slots = np.arange(entry_key.size) - np.repeat(first_entry, n_neighbors + 1) + 1
    slot_dtype = np.uint8 if slots.size == 0 or slots.max() < 255 else np.uint16
    self_slot = int(np.iinfo(slot_dtype).max)

    # Blocks of whole receivers, ~_BLOCK_ROWS report rows each, keep the per-row
    # temporaries in cache (about twice as fast for 10**6 rows); reports not grouped by
    # receiver form one block. The results are the same.
    cuts = [0, n_rep]
    if grouped and n_rep > _BLOCK_ROWS:
        first_of = np.searchsorted(rr, rr[_BLOCK_ROWS::_BLOCK_ROWS])  # receivers' first rows
        cuts = [0, *np.unique(first_of[first_of > 0]).tolist(), n_rep]
        ranges = [(int(rr[a]), int(rr[b - 1]) + 1) for a, b in itertools.pairwise(cuts)]
    else:
        ranges = [(0, n)]
    window = max(hi - lo for lo, hi in ranges) * span
    use_table = window <= _TABLE_MAX_KEYS and bool(slots.size) and slots.max() < self_slot
    census = _Census(
        rr=rr, relay=relay, rep=rep, rep_off=rep_off, off=off, span=span,
        slot_bits=slot_bits, entry_key=entry_key, entry_edge=entry_edge,
        entry_slot=np.where(entry_edge < 0, self_slot, slots).astype(slot_dtype),
        self_slot=self_slot, first_entry=first_entry,
        table=np.zeros(window, dtype=slot_dtype) if use_table else None,
        relay_fallback=unknown_position == "relay",
    )  # fmt: skip
    blocks = [
        _pair_census(census, slice(a, b), receivers)
        for (a, b), receivers in zip(itertools.pairwise(cuts), ranges, strict=True)
    ]
    pair_keys, path_count, pos_sum, pos_cnt = (np.concatenate(p) for p in zip(*blocks, strict=True))
    del blocks

    pair_rec = (pair_keys // span).astype(np.int64)
    in_path = path_count <= beta
    n_two_hop = np.bincount(pair_rec, minlength=n).astype(np.int64)
    n_path = np.bincount(pair_rec, weights=in_path, minlength=n).astype(np.int64)
    # Π_i = 1-hop neighbours ∪ robots exactly 2 hops away (disjoint).
    n_pi = n_neighbors + n_two_hop
    pair_known = pos_cnt > 0
    pair_pos = pos_sum  # the mean position, column by column (fast for short rows)
    for col in range(dim):
        pair_pos[:, col] /= np.where(pair_known, pos_cnt, 1.0)

    members = np.flatnonzero(in_path & pair_known)
    member_rec = pair_rec.take(members)
    q_sum = _row_sums(np.take(pair_pos, members, axis=0), member_rec, n)
    q_cnt = np.bincount(member_rec, minlength=n)
    barycentre = np.where((q_cnt > 0)[:, None], q_sum / np.maximum(q_cnt, 1)[:, None], np.nan)

    vulnerability = np.where(n_pi > 0, n_path / np.maximum(n_pi, 1), 0.0)
    single = np.zeros(n, dtype=bool)
    triggered = vulnerability >= thresholds
    u_r = np.where(triggered[:, None], _unit_rows(barycentre), 0.0)
    if single_neighbor_vulnerable:
        single = n_neighbors == 1
        triggered |= single
        # A single neighbour's offset is the sum over that receiver's (one) edge.
        lone_offset = segment_sum(np.where((n_neighbors[rec] == 1)[:, None], off, 0.0), rec, n)
        u_r = np.where(single[:, None], _unit_rows(lone_offset), u_r)
    two_hop_id = pair_keys - pair_rec * span
    if ids is not None:
        two_hop_id = ids[two_hop_id]
    return RobustnessTerms(
        u_r=u_r,
        vulnerability=vulnerability,
        barycentre_m=barycentre,
        threshold=thresholds,
        triggered=triggered,
        single_neighbor=single,
        n_neighbors=n_neighbors,
        n_pi=n_pi,
        n_two_hop=n_two_hop,
        n_path=n_path,
        two_hop_receiver=pair_rec,
        two_hop_id=two_hop_id.astype(np.int64),
        path_count=path_count,
        in_path=in_path,
    )


def oracle_two_hop_reports(
    edges: EdgeList, positions: ArrayLike | None = None, *, dim: int = 2
) -> TwoHopReports:
    """What every robot would hear with ideal comms: each neighbour j's full list.

    For every edge (i←j) and every edge (j←k) one row (i, j, k), including k = i
    (j does list i; the kernel ignores it). Robot index = global id. With ``positions``
    (N, m) the reported offset is ``(p_j − p_i) + (p_k − p_j)``; without, NaN rows of
    width ``dim`` (the field messages carry ids only). Oracle/test helper: it reads the
    true graph.
    """
    n = edges.n_nodes
    deg = edges.in_degree()
    start = np.concatenate([[0], np.cumsum(deg)[:-1]]) if n else np.zeros(0, np.int64)
    counts = deg[edges.sender]
    outer = np.repeat(np.arange(edges.n_edges), counts)
    within = np.arange(outer.size) - np.repeat(np.cumsum(counts) - counts, counts)
    inner = start[edges.sender[outer]] + within
    if positions is None:
        rep_off = np.full((outer.size, dim), np.nan)
    else:
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[0] != n:
            raise ValueError(f"positions must be ({n}, m), got shape {pos.shape}")
        off = pos[edges.sender] - pos[edges.receiver]
        rep_off = off[outer] + off[inner]
    return TwoHopReports(
        receiver=edges.receiver[outer],
        relay_id=edges.sender[outer],
        reported_id=edges.sender[inner],
        reported_offset_m=rep_off,
    )
