"""The vectorized swarm engine.

One global step ``k`` (time ``k·T``; robot ``i`` ticks at ``φ_i + k·T`` plus jitter) runs,
for every robot at once and in the order of the Buzz loop (SPEC §8):

1. **deliver** the packets whose arrival precedes this tick: headers fill the neighbour
   tables, messages go to the programs' listeners (arrival order, then sender id);
2. **step** the robot programs (the control law and/or the field-traffic emulation) on
   what each robot holds — never on the true state;
3. **enqueue** their broadcasts in each robot's FIFO and **pack** one byte-capped packet
   per robot (frame check, 100 ms pacing);
4. the **channel** draws, per directed link in range, whether the packet arrives (draws
   keyed by seed, step, sender and receiver — independent of processing order); the
   latency model gives each arrival its receiver step (never earlier than ``k + 1``);
5. **move**: single integrators with ``‖u‖ ≤ v_max`` (law mode) or the scripted
   trajectory; **fail** robots whose failure time has come (they stop sending,
   receiving and moving).

The engine owns no physics of its own beyond this loop: radio, runtime, law and
estimators are the library's kernels.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from swarmlink import graph
from swarmlink._kernels import COMPILE_MIN_ITEMS, ix, prefetch
from swarmlink._threads import kept_pool
from swarmlink.law import saturate
from swarmlink.radio import latency as radio_latency
from swarmlink.radio import stack as radio_stack
from swarmlink.runtime.field_traffic import FieldTraffic, LogLines
from swarmlink.runtime.messages import MessageBatch, PayloadStore
from swarmlink.runtime.neighbors import NeighborEntries, NeighborTable
from swarmlink.sim.failures import most_central_robots

__all__ = ["Engine", "StepRecord", "integrate_positions"]


def integrate_positions(
    positions_m: NDArray[np.float64],
    velocity_mps: NDArray[np.float64],
    dt_s: float,
    moving: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """One single-integrator step ``p + u·dt`` of the robots that move (the engine's rule).

    Args:
        positions_m: (N, 3) ENU positions.
        velocity_mps: (N, m) commands, m ≤ 3 (already saturated: the caller applies
            :func:`swarmlink.law.saturate`); they fill the first m coordinates, the others
            stay (2-D robots keep their altitude).
        dt_s: step length.
        moving: (N,) which robots move; the others keep their position.

    Returns:
        (N, 3) new positions (a new array). :mod:`swarmlink.fleet` flies its vehicles with
        this same function.
    """
    step = np.zeros((positions_m.shape[0], 3))
    step[:, : velocity_mps.shape[1]] = velocity_mps * dt_s
    return positions_m + np.where(moving[:, None], step, 0.0)


def arrival_order_reference(
    receiver: NDArray[np.int64], arrival_s: NDArray[np.float64]
) -> NDArray[np.int64]:
    """(L,) link order by receiver, then arrival time; ties keep input order (numpy).

    One float key (receiver + arrival as a fraction of the window) sorts like
    ``lexsort((arrival, receiver))``; :func:`arrival_order` must match it bit for bit.
    """
    if receiver.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.argsort(_arrival_key(receiver, arrival_s), kind="stable")


def _arrival_key(receiver: NDArray[np.int64], arrival_s: NDArray[np.float64]):
    t0 = float(arrival_s.min())
    span = max(float(arrival_s.max()) - t0, 1e-9) * (1.0 + 1e-6)
    return receiver + (arrival_s - t0) / span


def arrival_order(
    receiver: NDArray[np.int64], arrival_s: NDArray[np.float64], n_robots: int
) -> NDArray[np.int64]:
    """:func:`arrival_order_reference`, by a counting sort on receivers (0..n_robots-1).

    A stable argsort of L floats costs O(L log L) (20 ms at 150 000 links); the key's
    integer part is the receiver, so bucketing by receiver and sorting each (small)
    bucket by the same key gives the identical permutation in O(L).
    """
    if receiver.size == 0:
        return np.zeros(0, dtype=np.int64)
    if receiver.size < COMPILE_MIN_ITEMS:
        return arrival_order_reference(receiver, arrival_s)
    key = _arrival_key(receiver, arrival_s)
    return _bucket_order(np.ascontiguousarray(receiver, dtype=np.int64), key, int(n_robots))


#: Arrival bins of :func:`_bucket_order`'s first pass (buckets hold ~16 links at the
#: large-swarm density: two links of one receiver rarely share a bin).
_ARRIVAL_BINS = 256
#: From this many robots an engine given a second thread (:attr:`Engine.pairs_ahead`)
#: finds the step's neighbour pairs (cKDTree, which releases the GIL) on it while the
#: robots' programs run; below, the hand-off costs about what it saves.
PAIRS_AHEAD_MIN_ROBOTS = 1000
#: How many links ahead :func:`_bucket_order` prefetches the receiver it will read.
_BUCKET_AHEAD = 16


@numba.njit(cache=True)
def _bucket_order(receiver, key, n_robots):  # pragma: no cover - compiled
    # Two stable counting passes, by coarse arrival bin then by receiver, leave each
    # receiver's bucket ordered by bin: the insertion sort that finishes a bucket only
    # moves links that share a bin (random arrival order costs ~4 shifts per link).
    # Equal keys fall in one bin, so they keep their input order: the result is the
    # stable sort whatever the bins.
    n = receiver.size
    n_bins = _ARRIVAL_BINS
    by_bin = np.zeros(n_bins + 1, dtype=np.int64)
    bins = np.empty(n, dtype=np.int64)
    for i in range(n):
        b = int((key[i] - receiver[i]) * n_bins)
        b = min(max(b, 0), n_bins - 1)
        bins[i] = b
        by_bin[b + 1] += 1
    for b in range(n_bins):
        by_bin[b + 1] += by_bin[b]
    binned = np.empty(n, dtype=np.int64)
    for i in range(n):
        b = bins[i]
        binned[by_bin[b]] = i
        by_bin[b] += 1
    bound = np.zeros(n_robots + 1, dtype=np.int64)
    for i in range(n):
        bound[receiver[i] + 1] += 1
    for r in range(n_robots):
        bound[r + 1] += bound[r]
    fill = bound[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    # The links are read through ``binned`` and their keys through ``order``: scattered
    # reads over arrays that outgrow the caches from ~10 000 robots, prefetched
    # _BUCKET_AHEAD links (or two receivers) ahead.
    for t in range(n):
        if t + _BUCKET_AHEAD < n:
            prefetch(receiver, ix(binned[t + _BUCKET_AHEAD]))
        i = binned[t]
        r = receiver[i]
        order[fill[r]] = i
        fill[r] += 1
    for r in range(n_robots):
        if r + 2 < n_robots:
            for j in range(bound[r + 2], bound[r + 3]):
                prefetch(key, ix(order[j]))
        lo, hi = bound[r], bound[r + 1]
        if hi - lo > 32:
            # Big buckets (dense swarms): a stable merge sort instead of insertion.
            sub = order[lo:hi].copy()
            perm = np.argsort(key[sub], kind="mergesort")
            order[lo:hi] = sub[perm]
            continue
        for j in range(lo + 1, hi):
            v = order[j]
            kv = key[v]
            m = j - 1
            # Strictly greater: equal keys keep their input order (stable).
            while m >= lo and key[order[m]] > kv:
                order[m + 1] = order[m]
                m -= 1
            order[m + 1] = v
    return order


def _directed_links_reference(
    a: NDArray[np.int64],
    b: NDArray[np.int64],
    can_send: NDArray[np.bool_],
    alive: NDArray[np.bool_],
    positions_m: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """(L,) sender, receiver and distance (m) of the directed links of pairs ``(a, b)``.

    Links a→b (where ``a`` can send and ``b`` is alive), then b→a (likewise), each in
    pair order. ``a``, ``b``: (P,) robot indices; ``can_send``, ``alive``: (N,) flags;
    ``positions_m``: (N, 3). The distance is computed once per pair (the negated offset
    squares to the same bits). Numpy reference of :func:`_directed_links`.
    """
    fwd = can_send[a] & alive[b]
    bwd = can_send[b] & alive[a]
    off = [positions_m[a, c] - positions_m[b, c] for c in range(3)]
    pair_d = np.sqrt(off[0] * off[0] + off[1] * off[1] + off[2] * off[2])
    tx = np.concatenate([a[fwd], b[bwd]])
    rx = np.concatenate([b[fwd], a[bwd]])
    dist = np.concatenate([pair_d[fwd], pair_d[bwd]])
    return tx, rx, dist


@numba.njit(cache=True)
def _directed_links(a, b, can_send, alive, positions_m):  # pragma: no cover - compiled
    """:func:`_directed_links_reference` in two passes (count, fill), compiled.

    The numpy version gathers each coordinate and each mask over all pairs and then
    concatenates (a dozen passes over 8 000 pairs at 1 000 robots).
    """
    n_fwd = 0
    n_bwd = 0
    for p in range(a.size):
        i, j = a[p], b[p]
        if can_send[i] and alive[j]:
            n_fwd += 1
        if can_send[j] and alive[i]:
            n_bwd += 1
    n = n_fwd + n_bwd
    tx = np.empty(n, dtype=np.int64)
    rx = np.empty(n, dtype=np.int64)
    dist = np.empty(n, dtype=np.float64)
    f = 0
    g = n_fwd
    for p in range(a.size):
        i, j = a[p], b[p]
        fwd = can_send[i] and alive[j]
        bwd = can_send[j] and alive[i]
        if not (fwd or bwd):
            continue
        dx = positions_m[i, 0] - positions_m[j, 0]
        dy = positions_m[i, 1] - positions_m[j, 1]
        dz = positions_m[i, 2] - positions_m[j, 2]
        # Same operation order as the reference: ((dx² + dy²) + dz²), then sqrt.
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if fwd:
            tx[f] = i
            rx[f] = j
            dist[f] = d
            f += 1
        if bwd:
            tx[g] = j
            rx[g] = i
            dist[g] = d
            g += 1
    return tx, rx, dist


def _pairs(positions_m: NDArray[np.float64], range_m: float) -> NDArray[np.int64]:
    """(P, 2) index pairs ``i < j`` within ``range_m`` (cKDTree's order)."""
    return cKDTree(positions_m).query_pairs(range_m, output_type="ndarray")


def _inbox_rows_reference(
    receiver: NDArray[np.int64], counts: NDArray[np.int64], first: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(Σ counts,) receiver and payload row of each delivered message, packet by packet.

    Packet j (to ``receiver[j]``) carries ``counts[j]`` messages from payload row
    ``first[j]`` on (FIFO order). Numpy reference of :func:`_inbox_rows`.
    """
    return np.repeat(receiver, counts), radio_stack.message_rows(counts, first)


@numba.njit(cache=True)
def _inbox_rows(receiver, counts, first):  # pragma: no cover - compiled
    """:func:`_inbox_rows_reference` in one pass (compiled): the numpy version makes two
    repeats, a cumsum and an arange over the ~30 000 messages of a 1 000-robot step."""
    total = 0
    for j in range(counts.size):
        total += counts[j]
    msg_rx = np.empty(total, dtype=np.int64)
    rows = np.empty(total, dtype=np.int64)
    o = 0
    for j in range(counts.size):
        for m in range(counts[j]):
            msg_rx[o] = receiver[j]
            rows[o] = first[j] + m
            o += 1
    return msg_rx, rows


@dataclass
class _Transmission:
    """Packets sent at one step, waiting for their links' delivery steps."""

    result: radio_stack.PackResult
    payload: MessageBatch  # aligned with result.sent_*
    header_position_m: NDArray[np.float64]  # (N, 3) sender positions in the headers
    send_time_s: NDArray[np.float64]  # (N,)
    link_sender: NDArray[np.int64]
    link_receiver: NDArray[np.int64]
    link_deliver_step: NDArray[np.int64]
    link_arrival_s: NDArray[np.float64]
    packet_number: NDArray[np.int64]  # (N,) each sender's packet count incl. this one

    @property
    def last_step(self) -> int:
        return int(self.link_deliver_step.max(initial=-1))


@dataclass
class StepRecord:
    """What one step did (for loggers and metrics); arrays are per robot unless noted."""

    step: int
    time_s: float
    tick_time_s: NDArray[np.float64]
    positions_m: NDArray[np.float64]
    alive: NDArray[np.bool_]
    table: NeighborEntries
    inbox_receiver: NDArray[np.int64]
    inbox: MessageBatch
    packets_receiver: NDArray[np.int64]  # (P,) delivered packets this step
    packets_sender: NDArray[np.int64]
    packets_send_time_s: NDArray[np.float64]
    packets_arrival_s: NDArray[np.float64]
    packets_bytes: NDArray[np.int64]
    packets_number: NDArray[np.int64]
    pack: radio_stack.PackResult
    attempts_sender: NDArray[np.int64]  # (L,) links tried by the channel this step
    attempts_receiver: NDArray[np.int64]
    attempts_distance_m: NDArray[np.float64]
    attempts_delivered: NDArray[np.bool_]
    enqueue_rejected: NDArray[np.int64]  # per robot, this step
    enqueue_dropped: NDArray[np.int64]
    lambda2_estimate: NDArray[np.float64] | None = None
    traffic_lines: LogLines | None = None
    extra: dict = field(default_factory=dict)


class Engine:
    """Steps a swarm. Build it with :func:`swarmlink.sim.build.build_engine`.

    Args:
        ids: (N,) robot ids, the ones packets and logs carry.
        positions_m: (N, 3) initial ENU positions.
        period_s: loop period T.
        phase_s: (N,) each robot's tick offset in [0, T).
        jitter_s: std of per-tick timing jitter (clipped to ±T/4).
        stack: packet-stack configuration.
        channel: a channel model from :mod:`swarmlink.radio.channel`.
        channel_seed: seed of the channel's counter-based draws.
        latency_model: send-to-arrival delay model.
        table: neighbour-table policy.
        position_noise_m: std of the GPS noise on the header position.
        failure_time_s: (N,) when each robot fails (inf: never).
        targeted_failures: ``(count, time_s, comm_range_m)``: at ``time_s`` the ``count``
            alive robots of highest betweenness in the true disk graph fail.
        law: a :class:`~swarmlink.runtime.law_program.LawProgram` or None.
        traffic: a :class:`FieldTraffic` or None.
        traffic_start_step: (N,) step at which each robot enters the experiment state.
        trajectory: callable ``times_s -> (T, N, 3)`` for scripted mode, or None.
        script: a :class:`~swarmlink.runtime.buzz.ScriptProgram` (user scripts) or None.
        v_max_mps: speed saturation of script velocities (the law saturates its own).
        rng: generator for everything the engine draws itself (noise, jitter, thresholds).
    """

    def __init__(
        self,
        *,
        ids: NDArray[np.int64],
        positions_m: NDArray[np.float64],
        period_s: float,
        phase_s: NDArray[np.float64],
        jitter_s: float,
        stack: radio_stack.StackConfig,
        channel,
        channel_seed: int,
        latency_model: radio_latency.LatencyModel,
        table: NeighborTable,
        position_noise_m: float,
        failure_time_s: NDArray[np.float64],
        targeted_failures: tuple[int, float, float] | None = None,
        law=None,
        traffic: FieldTraffic | None = None,
        traffic_start_step: NDArray[np.int64] | None = None,
        trajectory=None,
        script=None,
        v_max_mps: float | None = None,
        dimension: int = 2,
        rng: np.random.Generator,
    ) -> None:
        self.ids = np.asarray(ids, dtype=np.int64)
        n = self.ids.size
        if np.any(np.diff(self.ids) <= 0):
            raise ValueError("robot ids must be strictly increasing")
        self.n = n
        self.period_s = float(period_s)
        self.phase_s = np.asarray(phase_s, dtype=np.float64)
        self.jitter_s = float(jitter_s)
        self.stack_config = stack
        self.channel = channel
        self.latency = latency_model
        self.table_policy = table
        self.position_noise_m = float(position_noise_m)
        self.failure_time_s = np.array(failure_time_s, dtype=np.float64)
        self.targeted_failures = targeted_failures
        self.law = law
        self.traffic = traffic
        self.trajectory = trajectory
        self.script = script
        self.v_max_mps = v_max_mps
        self.dimension = int(dimension)
        self.rng = rng
        self.step_index = 0
        self.positions = np.array(positions_m, dtype=np.float64).reshape(n, 3)
        self.alive = self.failure_time_s > 0.0
        self.stack_state = radio_stack.init_stack(n, stack)
        self.channel_state = channel.init_state(int(channel_seed))
        # Links below this delivery probability are not drawn (log-normal tails are long).
        self.candidate_range_m = float(channel.candidate_range_m(1e-4))
        self.store = PayloadStore()
        self.inflight: deque[_Transmission] = deque()
        self.table = table.empty()
        self.traffic_start_step = (
            np.zeros(n, dtype=np.int64)
            if traffic_start_step is None
            else np.asarray(traffic_start_step, dtype=np.int64)
        )
        self.traffic_state = traffic.init(self.ids, self.ids) if traffic else None
        self.law_state = law.init(self.ids, int(self.ids.max()) + 1, rng) if law else None
        self.script_state = script.init(self.ids) if script else None
        self.last_law_output = None
        #: Find each step's neighbour pairs on a second thread while the programs run
        #: (``build_engine(..., threads >= 2)`` sets it from PAIRS_AHEAD_MIN_ROBOTS
        #: robots); the same pairs in the same order either way.
        self.pairs_ahead = False
        self._pairs_job: tuple[NDArray[np.float64], Future] | None = None
        self.counters = {
            "channel_attempts": 0,
            "channel_delivered": 0,
            "delivered_to_dead": 0,
        }

    # -- the loop -------------------------------------------------------------------

    def _tick_times(self, step: int) -> NDArray[np.float64]:
        base = self.phase_s + step * self.period_s
        if self.jitter_s > 0:
            jitter = self.rng.normal(0.0, self.jitter_s, self.n)
            base = base + np.clip(jitter, -self.period_s / 4, self.period_s / 4)
        return base

    def step(self) -> StepRecord:
        """Advance every robot by one loop; returns what happened."""
        k = self.step_index
        t = k * self.period_s
        tick = self._tick_times(k)
        if self.targeted_failures is not None and t >= self.targeted_failures[1]:
            count, _, comm_range = self.targeted_failures
            edges = self.true_graph(comm_range)
            victims = most_central_robots(edges, min(count, int(self.alive.sum())))
            self.failure_time_s[victims] = t
            self.targeted_failures = None
        self.alive &= self.failure_time_s > t
        alive = self.alive
        if self.pairs_ahead and self.n >= 2:
            # Positions stay until step 5 (the move): the channel's pairs can be found now.
            # (A copy for the thread: nothing may write into the array it reads.)
            pool = kept_pool("pairs", 1)
            job = pool.submit(_pairs, self.positions.copy(), self.candidate_range_m)
            self._pairs_job = (self.positions, job)

        # 1. deliveries due now.
        (
            pk_rx,
            pk_tx,
            pk_send,
            pk_arrival,
            pk_bytes,
            pk_number,
            pk_header,
            msg_rx,
            msg_batch,
        ) = self._collect_deliveries(k, alive)
        self.table = self.table_policy.receive(
            self.table,
            k,
            pk_rx,
            self.ids[pk_tx],
            self.positions.take(pk_rx, axis=0),
            pk_header,
        )
        entries = self.table_policy.entries(self.table, k)
        # Dead robots hear nothing and keep no table.
        # (count_nonzero: the cheap reduction, twice a step)
        keep = None if np.count_nonzero(alive) == alive.size else alive[entries.receiver]
        if keep is not None and np.count_nonzero(keep) != keep.size:
            entries = NeighborEntries(
                entries.receiver[keep],
                entries.sender[keep],
                entries.range_m[keep],
                entries.azimuth_rad[keep],
                entries.elevation_rad[keep],
                entries.offset_m[keep],
                entries.age[keep],
            )

        # 2. programs.
        outgoing: list[MessageBatch] = []
        lines = None
        lambda2_est = None
        velocity = None
        if self.traffic is not None:
            started = (k >= self.traffic_start_step) & alive
            self.traffic_state, out, lines = self.traffic.step(
                self.traffic_state,
                msg_rx,
                msg_batch,
                entries.receiver,
                entries.sender,
                started,
                k,
            )
            outgoing.append(out)
        if self.law is not None:
            oracle_params = getattr(self.law.estimator, "params", None)
            if getattr(oracle_params, "true_graph", False):
                # The oracle baseline reads the truth (never a decentralized estimator).
                edges = self.true_graph(self.law.params.comm_range_m)
                pos = self.positions[:, : self.dimension]
                weights = graph.gaussian_weights(
                    graph.edge_distances(edges, pos), self.law.params.width_m
                )
                self.law_state = replace(
                    self.law_state,
                    estimator=self.law.estimator.set_graph(
                        self.law_state.estimator, edges, weights
                    ),
                )
            self.law_state, law_out = self.law.step(
                self.law_state,
                k,
                msg_rx,
                msg_batch,
                self.ids[msg_batch.sender],
                entries,
                self.rng,
                alive,
                own_position_m=self.positions,
            )
            outgoing.append(law_out.messages)
            self.last_law_output = law_out
            lambda2_est = law_out.lambda2_estimate
            velocity = law_out.velocity_mps

        if self.script is not None:
            self.script_state, out, script_v = self.script.step(
                self.script_state,
                k,
                t,
                msg_rx,
                msg_batch,
                self.ids[msg_batch.sender],
                entries,
                alive,
            )
            outgoing.append(out)
            velocity = script_v[:, : self.dimension]
            if self.v_max_mps is not None:
                velocity = saturate(velocity, self.v_max_mps)

        # 3. enqueue, pack.
        batch = self.store.add(MessageBatch.concat(outgoing))
        rejected_before = self.stack_state.counters.rejected_oversize.copy()
        dropped_before = self.stack_state.counters.dropped_queue_full.copy()
        # The programs' batches: (n,) int64 senders in [0, N), sizes ≥ 1 (codec sizes),
        # fresh refs; enqueue's input checks are for outside callers.
        self.stack_state, _ = radio_stack._enqueue_checked(
            self.stack_state, batch.sender, batch.size, batch.ref, 0, k
        )
        # Pacing runs on the nominal tick: XbeeMav queues frames instead of dropping a
        # loop's packet when the OS wakes the loop a millisecond early.
        self.stack_state, packed = radio_stack.pack(
            self.stack_state, step=k, now_s=self.phase_s + k * self.period_s, can_send=alive
        )
        sent_payload = self.store.get(packed.sent_ref)
        queued = self.stack_state.n_queued
        self.store.release_below(int(self.stack_state.ref.min()) if queued else self.store.next_ref)

        # 4. channel and latency.
        attempt_tx, attempt_rx, attempt_d, delivered = self._transmit(
            k, packed, sent_payload, tick, alive
        )

        # 5. move.
        record = StepRecord(
            step=k,
            time_s=t,
            tick_time_s=tick,
            positions_m=self.positions.copy(),
            alive=alive.copy(),
            table=entries,
            inbox_receiver=msg_rx,
            inbox=msg_batch,
            packets_receiver=pk_rx,
            packets_sender=pk_tx,
            packets_send_time_s=pk_send,
            packets_arrival_s=pk_arrival,
            packets_bytes=pk_bytes,
            packets_number=pk_number,
            pack=packed,
            attempts_sender=attempt_tx,
            attempts_receiver=attempt_rx,
            attempts_distance_m=attempt_d,
            attempts_delivered=delivered,
            enqueue_rejected=self.stack_state.counters.rejected_oversize - rejected_before,
            enqueue_dropped=self.stack_state.counters.dropped_queue_full - dropped_before,
            lambda2_estimate=lambda2_est,
            traffic_lines=lines,
        )
        self._move(k, velocity, alive)
        self.step_index += 1
        return record

    # -- pieces ---------------------------------------------------------------------

    def _transmit(
        self,
        k: int,
        packed: radio_stack.PackResult,
        sent_payload: MessageBatch,
        tick: NDArray[np.float64],
        alive: NDArray[np.bool_],
    ):
        """Put this step's packets on the air: channel draws, latency, in flight.

        Returns the links tried: (sender, receiver, distance m, delivered). A robot process
        (:mod:`swarmlink.fleet.node`) replaces this and :meth:`_collect_deliveries` with
        its network transport; everything else in :meth:`step` is the same code.
        """
        header = self.positions.copy()
        if self.position_noise_m > 0:
            header = header + self.rng.normal(0.0, self.position_noise_m, header.shape)
            if self.dimension == 2:
                header[:, 2] = self.positions[:, 2]
        attempt_tx, attempt_rx, attempt_d, delivered = self._channel(k, packed, alive)
        tx_d, rx_d = attempt_tx[delivered], attempt_rx[delivered]
        # Delay depends on the sender's packet only: computed per robot, read per link.
        sender_delay = self.latency.link_delay_s(packed.frame_bytes, packed.n_frames)
        delay, send_tick = sender_delay[tx_d], tick[tx_d]
        arrival = send_tick + delay
        deliver_at = radio_latency.delivery_step(
            send_tick, delay, self.phase_s[rx_d], self.period_s
        )
        deliver_at = np.maximum(deliver_at, k + 1)
        if tx_d.size or packed.n_sent:
            self.inflight.append(
                _Transmission(
                    packed,
                    sent_payload,
                    header,
                    tick,
                    tx_d,
                    rx_d,
                    deliver_at,
                    arrival,
                    self.stack_state.counters.packets_sent.copy(),
                )
            )
        self.counters["channel_attempts"] += int(attempt_tx.size)
        self.counters["channel_delivered"] += int(tx_d.size)
        return attempt_tx, attempt_rx, attempt_d, delivered

    def _collect_deliveries(self, k: int, alive: NDArray[np.bool_]):
        """This step's deliveries: packets (receiver, arrival, sender order) and messages.

        Messages come out grouped by receiver, in packet arrival order, each packet's
        messages in FIFO order — the order Buzz processes its incoming queue.
        """
        while self.inflight and self.inflight[0].last_step < k:
            self.inflight.popleft()
        parts = []
        for tr in self.inflight:
            due = np.flatnonzero(tr.link_deliver_step == k)
            if due.size == 0:
                continue
            live = alive[tr.link_receiver[due]]
            n_dead = due.size - int(np.count_nonzero(live))
            if n_dead:
                self.counters["delivered_to_dead"] += n_dead
                due = due[live]
            if due.size:
                parts.append((tr, due))
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            empty = MessageBatch.empty()
            return z, z, np.zeros(0), np.zeros(0), z, z, np.zeros((0, 3)), z, empty
        if len(parts) == 1:
            tr, d = parts[0]
            rx, tx, arrival = tr.link_receiver[d], tr.link_sender[d], tr.link_arrival_s[d]
        else:
            rx = np.concatenate([tr.link_receiver[d] for tr, d in parts])
            tx = np.concatenate([tr.link_sender[d] for tr, d in parts])
            arrival = np.concatenate([tr.link_arrival_s[d] for tr, d in parts])
        order = arrival_order(rx, arrival, self.n)
        # take(): ~10-20 % faster than fancy indexing on 1.6 M links, the same values.
        rx, tx, arrival = rx.take(order), tx.take(order), arrival.take(order)
        # Per-sender arrays of every part side by side: link j reads row ``flat[j]``.
        if len(parts) == 1:
            flat = tx
            tr = parts[0][0]
            send, header, number = tr.send_time_s, tr.header_position_m, tr.packet_number
            size, n_msg = tr.result.frame_bytes, tr.result.n_messages
        else:
            part = np.repeat(np.arange(len(parts)), [d.size for _, d in parts]).take(order)
            flat = part * self.n + tx
            send = np.concatenate([tr.send_time_s for tr, _ in parts])
            header = np.concatenate([tr.header_position_m for tr, _ in parts])
            number = np.concatenate([tr.packet_number for tr, _ in parts])
            size = np.concatenate([tr.result.frame_bytes for tr, _ in parts])
            n_msg = np.concatenate([tr.result.n_messages for tr, _ in parts])
        counts = n_msg[flat]
        if len(parts) == 1:
            first = tr.result.message_offsets[tx]
            payload = tr.payload
        else:
            # The parts' payloads as one batch (only those with a delivered message: the
            # inbox is as wide as the widest of them), each packet's first message in it.
            # (per part, before the reordering: whether any of its delivered packets
            # carries a message; a float bincount of the counts costs 4x as much)
            per_part = np.array(
                [np.count_nonzero(tr.result.n_messages.take(tr.link_sender[d])) > 0
                 for tr, d in parts]
            )  # fmt: skip
            base = np.zeros(len(parts), dtype=np.int64)
            used = [tr.payload for (tr, _), u in zip(parts, per_part, strict=True) if u]
            base[per_part] = np.cumsum([0] + [b.count for b in used])[:-1]
            offsets = np.concatenate([tr.result.message_offsets[:-1] for tr, _ in parts])
            first = offsets[flat] + base[part]
            payload = MessageBatch.concat(used) if used else MessageBatch.empty()
        inbox = _inbox_rows if counts.size >= COMPILE_MIN_ITEMS else _inbox_rows_reference
        msg_rx, rows = inbox(rx, counts, first)
        return (
            rx,
            tx,
            send[flat],
            arrival,
            size[flat],
            number[flat],
            # take(): a third of the time of ``header[flat]`` on (N, 3) rows, same values.
            header.take(flat, axis=0),
            msg_rx,
            payload.take(rows),
        )

    def _channel(self, k: int, packed: radio_stack.PackResult, alive: NDArray[np.bool_]):
        senders = np.flatnonzero(packed.transmitted & alive)
        z = np.zeros(0, dtype=np.int64)
        if senders.size == 0 or self.n < 2:
            self._pairs_job = None  # not needed (it ends on its own)
            return z, z, np.zeros(0), np.zeros(0, dtype=bool)
        pairs = self._pairs()
        if pairs.size == 0:
            return z, z, np.zeros(0), np.zeros(0, dtype=bool)
        a = pairs[:, 0].astype(np.int64, copy=False)
        b = pairs[:, 1].astype(np.int64, copy=False)
        can_send = packed.transmitted & alive
        links = _directed_links if a.size >= COMPILE_MIN_ITEMS else _directed_links_reference
        tx, rx, dist = links(a, b, can_send, alive, self.positions)
        self.channel_state, delivered = self.channel.deliver(
            self.channel_state, self.ids[tx], self.ids[rx], dist, k, packed.n_frames[tx]
        )
        return tx, rx, dist, np.asarray(delivered, dtype=bool)

    def _pairs(self) -> NDArray[np.int64]:
        """(P, 2) robot pairs within the candidate range, at the current positions: the
        second thread's result when it was started on these positions, else now."""
        job, self._pairs_job = self._pairs_job, None
        if job is not None:
            pos, future = job
            pairs = future.result()
            if pos is self.positions:
                return pairs
        return _pairs(self.positions, self.candidate_range_m)

    def _move(self, k: int, velocity, alive: NDArray[np.bool_]) -> None:
        if self.trajectory is not None:
            nxt = np.asarray(self.trajectory(np.array([(k + 1) * self.period_s])))[0]
            self.positions = np.where(alive[:, None], nxt, self.positions)
            return
        if velocity is not None:
            self.positions = integrate_positions(self.positions, velocity, self.period_s, alive)

    # -- oracle views (metrics only) ---------------------------------------------------

    def true_graph(self, comm_range_m: float) -> graph.EdgeList:
        """The true disk graph among alive robots (for metrics, never for robots)."""
        pos = self.positions[:, : self.dimension]
        edges = graph.range_edges(pos, comm_range_m)
        keep = self.alive[edges.receiver] & self.alive[edges.sender]
        return edges.subset(keep)


def true_lambda2(
    positions_m: NDArray[np.float64],
    alive: NDArray[np.bool_],
    comm_range_m: float,
    width_m: float,
) -> tuple[float, int]:
    """Exact weighted λ2 and component count of the alive robots' disk graph (oracle)."""
    pos = positions_m[alive]
    if pos.shape[0] < 2:
        return 0.0, int(pos.shape[0])
    edges = graph.range_edges(pos, comm_range_m)
    weights = graph.gaussian_weights(graph.edge_distances(edges, pos), width_m)
    count, _ = graph.connected_components(edges)
    if count > 1:
        return 0.0, count
    return graph.algebraic_connectivity(edges, weights), count
