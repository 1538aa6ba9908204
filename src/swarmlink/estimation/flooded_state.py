"""Flooded state: every robot floods its position, builds the graph it believes, and
decomposes it locally (SPEC §4.3) — the baseline a practitioner tries first.

Per robot the state is a table of the freshest ``(origin, stamp, position)`` record it
holds per robot id. Each step a robot

1. merges the records it received: flooded ones, plus what its own sensors and packet
   headers give (its own GPS position with stamp = now; each neighbour's header position
   with the stamp of its last packet) — the law program adds those as records;
2. forgets records older than ``record_max_age_steps`` (failed or departed robots leave
   its graph after that long);
3. builds the disk graph of the remembered positions (range R, Gaussian weights of SPEC
   §2, the same link model as the control law) and computes its exact eigenvalues and
   eigenvectors (batched LAPACK ``eigh``);
4. sends (:meth:`FloodedState.outgoing`) its own record and up to
   ``records_per_step − 1`` others: records that changed since it last relayed that
   origin, the origin relayed longest ago first (round-robin over the news, so far
   robots are not starved by near ones whose records change every step).

Its only error is staleness: a record ``h`` hops away is about ``h·(N − 1)/(K − 1)``
steps old with K records per packet, so λ̂2 is the λ2 of where the robots were a few
steps ago. Traffic is O(N) per robot per step; the decomposition is O(N³) per robot.

Sign convention (shared by all robots and the oracle, :func:`swarmlink.graph.fiedler`):
each eigenvector's first non-negligible entry in robot-id order is positive. u_c does not
need it: a robot reads both its own and its neighbours' entries from its own
decomposition, and u_c uses only ``(v_i − v_j)²``. When λ2 is (nearly) repeated
(``λ_k − λ2 ≤ cluster_rel_tol·λ2``, Ghedini layout 1 has λ2 ≈ λ3) the Fiedler vector is
not defined and flips between steps; :meth:`FloodedState.edge_fiedler_diff` then gives
the root-mean-square of ``v_i − v_j`` over the cluster's eigenvectors, whose square is
the gradient of the cluster's mean eigenvalue — smooth, sign-free and equal to the
simple-eigenvalue formula when there is no cluster.

Validity (:meth:`FloodedState.valid`): the robot reports its estimate usable when its
believed graph has ≥ 2 robots and is connected, and the set of origins it holds has not
changed for ``settle_steps`` steps (a rising origin count means the flood is still
arriving; a falling one, that robots left). At the start every robot is invalid until the
flood has covered the swarm.

Stamps are the origins' step counters; robots start counting together (GPS time in the
field, the common engine step here), so a receiver knows a record's age.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from swarmlink.estimation.base import Broadcast, FloodRecords, NeighborValues, any_outside
from swarmlink.radio.compact import RecordLayout, unwrap_u16
from swarmlink.radio.rng import mix64

__all__ = ["FloodedState", "FloodedStateParams", "FloodedStateState"]

#: Graphs up to this size are decomposed in one batched LAPACK call per size; larger
#: ones one at a time, lowest eigenpairs only.
_BATCH_MAX_NODES = 48

#: Sort key of an id slot that holds no record (after every held one).
_KEY_NONE = np.iinfo(np.int64).max


@dataclass(frozen=True)
class FloodedStateParams:
    """Parameters of :class:`FloodedState`.

    Attributes:
        comm_range_m: link range R of the believed graph (the control law's).
        width_m: Gaussian weight width s (SPEC §2).
        dimension: 2 or 3 (coordinates per record).
        records_per_step: K, records per packet including the robot's own (None: all it
            holds; the law program sets it to what fits its packet budget).
        record_max_age_steps: a record older than this is forgotten (its robot leaves the
            believed graph). Must exceed the flood's staleness, ~diameter·N/K steps.
        settle_steps: steps the set of held origins must stay unchanged before the
            estimate is reported valid.
        cluster_rel_tol: eigenvalues within ``tol·λ2`` of λ2 count as one cluster.
        max_cluster: most eigenvectors in a cluster.
    """

    comm_range_m: float = 16.0
    width_m: float = 8.918
    dimension: int = 2
    records_per_step: int | None = None
    record_max_age_steps: int = 30
    settle_steps: int = 10
    cluster_rel_tol: float = 0.05
    max_cluster: int = 3

    def __post_init__(self) -> None:
        if not (self.comm_range_m > 0 and np.isfinite(self.comm_range_m)):
            raise ValueError(f"comm_range_m must be finite and > 0, got {self.comm_range_m}")
        if not (self.width_m > 0 and np.isfinite(self.width_m)):
            raise ValueError(f"width_m must be finite and > 0, got {self.width_m}")
        if self.dimension not in (2, 3):
            raise ValueError(f"dimension must be 2 or 3, got {self.dimension}")
        if self.records_per_step is not None and self.records_per_step < 1:
            raise ValueError(f"records_per_step must be ≥ 1, got {self.records_per_step}")
        if self.record_max_age_steps < 1 or self.settle_steps < 0:
            raise ValueError("record_max_age_steps must be ≥ 1 and settle_steps ≥ 0")
        if not 0 <= self.cluster_rel_tol < 1 or self.max_cluster < 1:
            raise ValueError("cluster_rel_tol must lie in [0, 1) and max_cluster ≥ 1")


@dataclass(frozen=True)
class FloodedStateState:
    """Per local robot (n rows) over robot-id slots (S = id span).

    Attributes:
        robot_id: (n,) global ids.
        step: (n,) steps done.
        stamp: (n, S) origin stamp of the held record (−1: none).
        position: (n, S, m) the record's position (ENU, m).
        last_relay: (n, S) step at which the robot last sent that origin's record.
        sent_stamp: (n, S) stamp of the record it sent then (−1: never).
        n_origins: (n,) origins in the last decomposed graph.
        settled_since: (n,) step since which that set has not changed.
        origin_hash: (n,) fingerprint of that set (detects swaps at equal counts).
        lambda2: (n,) λ2 of the believed graph (NaN before the first).
        connected: (n,) the believed graph is connected.
        vectors: (n, S, c) the cluster's unit eigenvectors over id slots (0 off-graph).
        cluster: (n,) eigenvectors in the cluster (1 = simple λ2).
        mean_age: (n,) mean age of the records used (steps; a staleness diagnostic).
    """

    robot_id: NDArray[np.int64]
    step: NDArray[np.int64]
    stamp: NDArray[np.int64]
    position: NDArray[np.float64]
    last_relay: NDArray[np.int64]
    sent_stamp: NDArray[np.int64]
    n_origins: NDArray[np.int64]
    settled_since: NDArray[np.int64]
    origin_hash: NDArray[np.uint64]
    lambda2: NDArray[np.float64]
    connected: NDArray[np.bool_]
    vectors: NDArray[np.float64]
    cluster: NDArray[np.int64]
    mean_age: NDArray[np.float64]

    @property
    def n_local(self) -> int:
        return int(self.robot_id.size)

    @property
    def id_span(self) -> int:
        return int(self.stamp.shape[1])


class FloodedState:
    """Flooded positions + local exact decomposition (see the module docstring)."""

    topic = "fstate"
    record_topic = "fstate"
    message_width = 0
    wants_positions = True

    def __init__(self, params: FloodedStateParams | None = None) -> None:
        self.params = params or FloodedStateParams()
        dim = self.params.dimension
        #: Wire layout of a record: origin id, stamp (mod 2^16), position (float32).
        self.record_layout = RecordLayout(
            ("u2", "u2") + ("f4",) * dim, wrap=(False, True) + (False,) * dim
        )
        self.record_width = dim

    def with_record_budget(self, records_per_step: int) -> FloodedState:
        """The same estimator sending at most ``records_per_step`` records per step."""
        return FloodedState(replace(self.params, records_per_step=int(records_per_step)))

    # -- protocol -------------------------------------------------------------------

    def init(
        self, robot_ids: NDArray[np.int64], rng: np.random.Generator, id_span: int | None = None
    ) -> FloodedStateState:
        """Empty tables over ids ``0..id_span−1`` (default: the largest id + 1)."""
        ids = np.asarray(robot_ids, dtype=np.int64).ravel()
        if np.unique(ids).size != ids.size:
            raise ValueError("robot_ids must be unique")
        span = int(ids.max(initial=-1)) + 1 if id_span is None else int(id_span)
        if ids.size and ids.max() >= span:
            raise ValueError(f"id_span = {span} must exceed the largest robot id {ids.max()}")
        n, dim, c = ids.size, self.params.dimension, self.params.max_cluster
        minus = np.full((n, span), -1, dtype=np.int64)
        return FloodedStateState(
            robot_id=ids,
            step=np.zeros(n, dtype=np.int64),
            stamp=minus.copy(),
            position=np.zeros((n, span, dim)),
            last_relay=minus.copy(),
            sent_stamp=minus.copy(),
            n_origins=np.zeros(n, dtype=np.int64),
            settled_since=np.zeros(n, dtype=np.int64),
            origin_hash=np.zeros(n, dtype=np.uint64),
            lambda2=np.full(n, np.nan),
            connected=np.zeros(n, dtype=bool),
            vectors=np.zeros((n, span, c)),
            cluster=np.ones(n, dtype=np.int64),
            mean_age=np.full(n, np.nan),
        )

    def _selection(self, state: FloodedStateState) -> tuple[NDArray, NDArray]:
        """(robot, origin) pairs sent this step, grouped by robot, own record first.

        A pure function of the (immutable) state, asked twice per state — by
        :meth:`outgoing` and by the next :meth:`step` — so the last answer is kept
        (read-only arrays) for the state object it was computed from.
        """
        cached = getattr(self, "_selection_memo", None)
        if cached is not None and cached[0] is state:
            return cached[1], cached[2]
        robot, origin = self._select(state)
        robot.setflags(write=False)
        origin.setflags(write=False)
        self._selection_memo = (state, robot, origin)
        return robot, origin

    def _select(self, state: FloodedStateState) -> tuple[NDArray, NDArray]:
        n = state.n_local
        held = state.stamp >= 0
        count = held.sum(axis=1)
        multi = np.flatnonzero(count >= 2)
        if multi.size == n:
            return self._select_rows(state, held, multi)
        # A row holding one record sends that one (its key is below every empty slot's,
        # so the partition and the sort put it first): found without them. A robot
        # process holds every robot's row, and the others hold their own fix only.
        one = np.flatnonzero(count == 1)
        one_origin = held[one].argmax(axis=1)
        if multi.size == 0:
            return one, one_origin
        robot, origin = self._select_rows(state, held, multi)
        robot = np.concatenate([one, robot])
        origin = np.concatenate([one_origin, origin])
        order = np.argsort(robot, kind="stable")  # grouped by robot, each group's order kept
        return robot[order], origin[order]

    def _select_rows(self, state: FloodedStateState, held, rows) -> tuple[NDArray, NDArray]:
        """:meth:`_select` of the local robots ``rows`` (ascending): each row's
        partition and sort read that row alone, so a subset gets the same answer."""
        span = state.id_span
        stamp, sent, relay = state.stamp, state.sent_stamp, state.last_relay
        robot_id = state.robot_id
        if rows.size < state.n_local:
            stamp, held, sent, relay = stamp[rows], held[rows], sent[rows], relay[rows]
            robot_id = robot_id[rows]
        local = np.arange(rows.size)
        # Own first, then news relayed longest ago, then the freshest; a flat sort key.
        # Built in the precedence of the three masks: news (stamp newer than the one
        # last sent) or the freshest, then the slots that hold nothing, then the own slot.
        big = 1 << 40
        key = np.where(stamp > sent, relay, big + (big - stamp))
        key = np.where(held, key, _KEY_NONE)
        key[local, robot_id] = np.where(held[local, robot_id], -big, _KEY_NONE)
        k = self.params.records_per_step or span
        k = min(k, span)
        r = local[:, None]
        if k < span:
            part = np.argpartition(key, k - 1, axis=1)[:, :k]
        else:
            part = np.broadcast_to(np.arange(span), key.shape)
        # Fancy indexing with a row column: take_along_axis's values, without its wrapper.
        order = np.argsort(key[r, part], axis=1, kind="stable")
        origin = part[r, order]
        ok = held[r, origin]
        # Old records are still news to nobody: only news and the own record go out
        # (plus the freshest records as re-sends when there is room).
        return rows[np.nonzero(ok)[0]], origin[ok]

    def outgoing(self, state: FloodedStateState) -> Broadcast:
        """Records ``(origin, stamp mod 2^16, position)`` to send, own first (≤ K each)."""
        robot, origin = self._selection(state)
        values = state.position[robot, origin]
        stamp = state.stamp[robot, origin]
        records = FloodRecords(robot, origin, stamp, values)
        n = state.n_local
        return Broadcast(np.zeros((n, 0)), self.topic, records, self.record_topic)

    def step(
        self,
        state: FloodedStateState,
        neighbors: NeighborValues,
        records: FloodRecords,
    ) -> FloodedStateState:
        """Merge records (received, header, own), age out, decompose the believed graph.

        ``records.epoch`` may be full stamps or stamps mod 2^16 (unwrapped against the
        receiver's step). ``neighbors`` is not used (the graph comes from positions).
        """
        p = self.params
        n, span = state.n_local, state.id_span
        step = state.step
        # What was sent last step (the selection is a pure function of the state).
        robot_s, origin_s = self._selection(state)
        sent = robot_s * span + origin_s  # flat slots: 1-D fancy indexing is cheaper
        last_relay = state.last_relay.copy()
        sent_stamp = state.sent_stamp.copy()
        last_relay.ravel()[sent] = step[robot_s]
        sent_stamp.ravel()[sent] = state.stamp.ravel()[sent]

        stamp = state.stamp.copy()
        position = state.position.copy()
        if records.n_records:
            rec = np.asarray(records.receiver, dtype=np.int64)
            org = np.asarray(records.origin, dtype=np.int64)
            if any_outside(rec, n):
                raise ValueError(f"record receivers must lie in [0, {n})")
            if any_outside(org, span):
                raise ValueError(f"record origins must lie in [0, {span})")
            st = unwrap_u16(records.epoch, step[rec])
            vals = np.asarray(records.values, dtype=np.float64)[:, : p.dimension]
            flat = rec * span + org
            order = np.lexsort((st, flat))
            flat_o = flat[order]
            last = np.ones(order.size, dtype=bool)
            last[:-1] = flat_o[1:] != flat_o[:-1]
            pick = order[last]
            f = flat[pick]
            newer = st[pick] > stamp.ravel()[f]
            f, pick = f[newer], pick[newer]
            stamp.ravel()[f] = st[pick]
            position.reshape(n * span, p.dimension)[f] = vals[pick]
        stale = (stamp >= 0) & (stamp < (step - p.record_max_age_steps)[:, None])
        stamp[stale] = -1
        held = stamp >= 0
        n_origins = held.sum(axis=1)

        lam, connected, vectors, cluster, mean_age = self._decompose(
            state, stamp, held, n_origins, position
        )
        # The set's fingerprint: Σ weights of the held slots, mod 2^64 (integer matmul:
        # the same sum, exact in any order, 2× faster than the masked sum).
        origin_hash = held.astype(np.uint64) @ _slot_weights(span)
        changed = (n_origins != state.n_origins) | (origin_hash != state.origin_hash)
        # The first step at which the origin set is as it is now.
        settled_since = np.where(changed, step + 1, state.settled_since)
        return FloodedStateState(
            robot_id=state.robot_id,
            step=step + 1,
            stamp=stamp,
            position=position,
            last_relay=last_relay,
            sent_stamp=sent_stamp,
            n_origins=n_origins,
            settled_since=settled_since,
            origin_hash=origin_hash,
            lambda2=lam,
            connected=connected,
            vectors=vectors,
            cluster=cluster,
            mean_age=mean_age,
        )

    def _decompose(self, state: FloodedStateState, stamp, held, count, position):
        """Exact eigendecomposition of every robot's believed graph; robots that believe
        the same graph (same origins, same positions: e.g. a static swarm once the flood
        has settled) share one decomposition. ``held``: ``stamp >= 0``; ``count``: its
        row sums."""
        n = state.n_local
        ages = np.where(held, state.step[:, None] - stamp, 0)
        # The divisor is at least 1: no division warnings to silence.
        mean_age = np.where(count > 0, ages.sum(axis=1) / np.maximum(count, 1), np.nan)
        if np.count_nonzero(count >= 2) <= 1:
            # At most one graph to decompose (a robot process: one live row): nothing
            # to share, so no fingerprints.
            return (*self._decompose_rows(held, count, position), mean_age)
        bits = np.where(held[:, :, None], position, 0.0).view(np.uint64).reshape(n, -1)
        # Sums of products mod 2^64 (integer matmul: exact in any order).
        fingerprint = bits @ _slot_weights(bits.shape[1])
        fingerprint ^= held.astype(np.uint64) @ _slot_weights(held.shape[1])
        _, first, inverse = np.unique(fingerprint, return_index=True, return_inverse=True)
        if first.size == n:
            return (*self._decompose_rows(held, count, position), mean_age)
        lam, connected, vectors, cluster = self._decompose_rows(
            held[first], count[first], position[first]
        )
        inv = inverse.ravel()
        return lam[inv], connected[inv], vectors[inv], cluster[inv], mean_age

    def _decompose_rows(self, held, count, position):
        """Exact lowest eigenpairs of each row's believed graph (``held``: (n, S) slots
        with a record, ``count``: their row sums).

        Rows are grouped by graph size k (no padding, so a robot's result never depends
        on the others'): up to ``_BATCH_MAX_NODES`` nodes one batched LAPACK ``eigh``
        per group, above that LAPACK's ``syevr`` for the c + 2 lowest pairs only
        (~8× faster than a full decomposition at 50 nodes). Connected ⇔ λ2 above
        rounding (1e-10 × the largest degree); disconnected graphs give λ2 ≈ 1e-16.
        """
        p = self.params
        n, span = held.shape
        c = p.max_cluster
        lam = np.empty(n)
        lam.fill(np.nan)
        connected = np.zeros(n, dtype=bool)
        vectors = np.zeros((n, span, c))
        cluster = np.ones(n, dtype=np.int64)
        s2 = 2.0 * p.width_m * p.width_m
        r2 = p.comm_range_m**2
        # Rows with a graph (≥ 2 robots), grouped by size in increasing size order.
        cand = (count >= 2).nonzero()[0]
        if cand.size == 0:
            return lam, connected, vectors, cluster
        sizes = count[cand]
        if cand.size == 1:
            groups = [(int(sizes[0]), cand)]  # a robot process: its own row only
        else:
            groups = [(int(k), cand[sizes == k]) for k in np.unique(sizes)]
        for k, rows in groups:
            b = rows.size
            slots = held[rows].nonzero()[1].reshape(b, k)  # id order per row
            pos = position[rows[:, None], slots]  # (b, k, m)
            # Squared distances coordinate by coordinate, summed in coordinate order: the
            # same numbers as the einsum over a (b, k, k, m) difference it replaced in
            # 2-D, 4× faster; in 3-D that einsum summed (x² + z²) + y² (1-ulp changes).
            # The first coordinate's square is the sum's start (0 + a² is a²).
            d2 = None
            for m in range(pos.shape[2]):
                x = pos[:, :, m]
                diff = x[:, :, None] - x[:, None, :]
                np.multiply(diff, diff, out=diff)
                if d2 is None:
                    d2 = diff
                else:
                    d2 += diff
            # d2 / −s2 is −d2 / s2 to the bit (division rounds symmetrically), one pass
            # fewer.
            adj = np.where(d2 <= r2, np.exp(d2 / -s2), 0.0)
            # The diagonal as a strided view of the flat rows (no index arrays).
            adj.reshape(b, k * k)[:, :: k + 1] = 0.0
            degree = adj.sum(axis=2)
            lap = -adj
            lap.reshape(b, k * k)[:, :: k + 1] = degree
            top = min(k - 1, c + 1)
            if k <= _BATCH_MAX_NODES:
                w, v = np.linalg.eigh(lap)
                w, v = w[:, : top + 1], v[:, :, : top + 1]
            elif b == 1:
                w, v = _lowest_eigenpairs(lap[0], top)
                w, v = w[None], v[None]
            else:
                pairs = [_lowest_eigenpairs(m, top) for m in lap]
                w = np.stack([q[0] for q in pairs])
                v = np.stack([q[1] for q in pairs])
            w1 = w[:, 1]
            lam[rows] = np.maximum(w1, 0.0)
            connected[rows] = w1 > 1e-10 * np.maximum(degree.max(axis=1), 1.0)
            mc = min(c, top)
            if mc > 1:
                size = np.ones(b, dtype=np.int64)
                tol = p.cluster_rel_tol * np.maximum(w1, 0.0)
                for m in range(1, mc):
                    size += (w[:, 1 + m] - w1 <= tol) & (size == m)
                cluster[rows] = size
            if mc:
                vec = v[:, :, 1 : 1 + mc]  # (b, k, mc)
                # Sign: first non-negligible entry (id order) positive, as graph.fiedler.
                lead = (np.abs(vec) > 1e-9).argmax(axis=1)  # (b, mc)
                first = vec[np.arange(b)[:, None], lead, np.arange(mc)]  # (b, mc)
                sign = np.where(first < 0, -1.0, 1.0)
                vectors[rows[:, None], slots, :mc] = vec * sign[:, None, :]
        return lam, connected, vectors, cluster

    def lambda2(self, state: FloodedStateState) -> NDArray[np.float64]:
        """(n,) λ2 of each robot's believed graph."""
        return state.lambda2.copy()

    def valid(self, state: FloodedStateState) -> NDArray[np.bool_]:
        """(n,) the robot's own view is complete and settled (see module docs)."""
        settled = (state.step - state.settled_since) >= self.params.settle_steps
        return state.connected & settled & np.isfinite(state.lambda2)

    def fiedler_entry(self, state: FloodedStateState) -> NDArray[np.float64]:
        """(n,) the robot's own entry of its believed Fiedler vector."""
        out = state.vectors[np.arange(state.n_local), state.robot_id, 0]
        return np.where(np.isfinite(state.lambda2), out, np.nan)

    def neighbor_fiedler(self, neighbors: NeighborValues, state=None) -> NDArray[np.float64]:
        """(E,) the receiver's own decomposition's entry for each neighbour."""
        if state is None:
            raise ValueError("FloodedState.neighbor_fiedler needs the estimator state")
        return state.vectors[neighbors.receiver, neighbors.sender, 0]

    def edge_fiedler_diff(
        self, state: FloodedStateState, neighbors: NeighborValues
    ) -> NDArray[np.float64]:
        """(E,) RMS over the λ2 cluster of ``v_i − v_j`` in the receiver's decomposition."""
        rec, snd = neighbors.receiver, neighbors.sender
        own = state.robot_id[rec]
        d = state.vectors[rec, own, :] - state.vectors[rec, snd, :]
        m = np.arange(self.params.max_cluster)[None, :] < state.cluster[rec][:, None]
        return np.sqrt((d * d * m).sum(axis=1) / state.cluster[rec])

    def n_robots_estimate(self, state: FloodedStateState) -> NDArray[np.int64]:
        """(n,) robots in each robot's believed graph (itself included)."""
        return (state.stamp >= 0).sum(axis=1)


def _lowest_eigenpairs(lap: NDArray[np.float64], top: int) -> tuple[NDArray, NDArray]:
    """Eigenpairs 0..top of a symmetric matrix; LAPACK's MRRR (``evr``) can fail on
    nearly repeated eigenvalues ("Internal Error"), then the full ``eigh`` is used.

    The ``syevr`` call ``scipy.linalg.eigh(lap, subset_by_index=[0, top])`` makes (same
    routine, arguments and workspace sizes, so the same bits: tests bind the two),
    without its wrapper's per-call checks and workspace query (~15 µs a call).
    """
    lwork, liwork = _evr_workspace(lap.shape[0])
    w, v, m, _, info = scipy.linalg.lapack.dsyevr(
        lap,
        compute_v=1,
        range="I",
        lower=1,
        il=1,
        iu=top + 1,
        lwork=lwork,
        liwork=liwork,
        overwrite_a=0,
    )
    if info != 0:
        w, v = np.linalg.eigh(lap)
        return w[: top + 1], v[:, : top + 1]
    return w[:m], v[:, :m]


@functools.lru_cache(maxsize=64)
def _evr_workspace(k: int) -> tuple[int, int]:
    """``syevr``'s optimal workspace sizes for a k × k matrix, as scipy computes them."""
    work, iwork, info = scipy.linalg.lapack.dsyevr_lwork(k, lower=1)
    if info != 0:
        raise ValueError(f"syevr workspace query failed: {info}")
    return int(work), int(iwork)


@functools.lru_cache(maxsize=16)
def _slot_weights(span: int) -> NDArray[np.uint64]:
    """A fixed pseudo-random 64-bit weight per id slot (set fingerprints); computed once
    per span (read-only)."""
    weights = mix64(np.arange(span, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15))
    weights.setflags(write=False)
    return weights
