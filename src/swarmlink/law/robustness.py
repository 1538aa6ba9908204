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
"""

from __future__ import annotations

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


def _lookup(
    sorted_keys: NDArray[np.int64], keys: NDArray[np.int64]
) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Whether each key is in ``sorted_keys`` and, where it is, its position."""
    if sorted_keys.size == 0:
        return np.zeros(keys.size, dtype=bool), np.zeros(keys.size, dtype=np.int64)
    pos = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
    return sorted_keys[pos] == keys, pos


def _unit_rows(vectors: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows scaled to unit norm; zero (or NaN) rows become zero."""
    finite = np.all(np.isfinite(vectors), axis=1)
    return _norm_and_unit(np.where(finite[:, None], vectors, 0.0))[1]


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
    if np.any(np.isinf(rep_off)):
        raise ValueError("reported_offset_m must be finite or NaN (unknown), not inf")
    if n_rep and (rr.min() < 0 or rr.max() >= n):
        raise ValueError(f"report_receiver indices must lie in [0, {n})")
    if isinstance(beta, bool) or int(beta) != beta or beta < 0:
        raise ValueError(f"beta must be a non-negative integer, got {beta!r}")
    if unknown_position not in ("relay", "skip"):
        raise ValueError(f"unknown_position must be 'relay' or 'skip', got {unknown_position!r}")
    if np.any(nbr == own[rec]):
        bad = np.flatnonzero(nbr == own[rec])
        raise ValueError(f"a receiver lists itself as a neighbour (edges {bad[:10].tolist()})")
    thresholds = _thresholds(threshold, n)

    # Dense ranks of all global ids, so (receiver, id) pairs become single int64 keys.
    ids = np.unique(np.concatenate([own, nbr, relay, rep]))
    n_ids = max(int(ids.size), 1)
    nkey = rec * n_ids + np.searchsorted(ids, nbr)
    n_order = np.argsort(nkey, kind="stable")
    nkey_sorted = nkey[n_order]
    if nkey_sorted.size > 1 and np.any(nkey_sorted[1:] == nkey_sorted[:-1]):
        raise ValueError("a receiver's 1-hop list names the same neighbour twice")

    relay_dense = np.searchsorted(ids, relay)
    relay_found, relay_pos = _lookup(nkey_sorted, rr * n_ids + relay_dense)
    relay_edge = n_order[relay_pos] if n_order.size else relay_pos
    valid = relay_found & (rep != own[rr]) & (rep != relay)
    rep_key = rr * n_ids + np.searchsorted(ids, rep)
    rep_is_one_hop, _ = _lookup(nkey_sorted, rep_key)

    pi_keys = np.unique(np.concatenate([nkey, rep_key[valid]]))
    n_pi = np.bincount(pi_keys // n_ids, minlength=n).astype(np.int64)

    two = valid & ~rep_is_one_hop
    t_key = rep_key[two]
    # Distinct (receiver, k, relay) triplets, then relays per (receiver, k).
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
    pos_sum = segment_sum(np.where(known[:, None], pos, 0.0), pair_idx, n_pairs)
    pos_cnt = np.bincount(pair_idx, weights=known.astype(np.float64), minlength=n_pairs)
    pair_known = pos_cnt > 0
    pair_pos = pos_sum / np.where(pair_known, pos_cnt, 1.0)[:, None]

    members = in_path & pair_known
    q_sum = segment_sum(pair_pos[members], pair_rec[members], n)
    q_cnt = np.bincount(pair_rec[members], minlength=n)
    barycentre = np.where((q_cnt > 0)[:, None], q_sum / np.maximum(q_cnt, 1)[:, None], np.nan)

    vulnerability = np.where(n_pi > 0, n_path / np.maximum(n_pi, 1), 0.0)
    n_neighbors = np.bincount(rec, minlength=n).astype(np.int64)
    single = np.zeros(n, dtype=bool)
    if single_neighbor_vulnerable:
        single = n_neighbors == 1
    # A single neighbour's offset is the sum over that receiver's (one) edge.
    lone_offset = segment_sum(np.where((n_neighbors[rec] == 1)[:, None], off, 0.0), rec, n)
    triggered = (vulnerability >= thresholds) | single
    u_r = np.where(
        single[:, None],
        _unit_rows(lone_offset),
        np.where(triggered[:, None], _unit_rows(barycentre), 0.0),
    )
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
        two_hop_id=ids[pair_keys % n_ids].astype(np.int64),
        path_count=path_count.astype(np.int64),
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
