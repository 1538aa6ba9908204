"""The control-law robot program: estimator + u_c + u_r + u_LJ, as one batched step.

Written once over per-receiver inbox arrays, so the same code steps one robot in its own
process (``n_local = 1``) or every robot of the swarm engine. Per step a robot:

1. stores what it received: neighbours' estimator values (``ESTIMATE``), flood records
   (``FLOOD``) and 2-hop neighbour-list chunks (``NEIGHBORS``);
2. steps its λ2 estimator on the neighbours in its neighbour table, with link weights
   from its own range measurements (Gaussian weights, SPEC §2);
3. computes ``u = σ·u_c + ψ·u_r + ζ·u_LJ`` (saturated to ``v_max``) from its own
   estimates, its neighbour table (range and bearing) and the 2-hop reports it holds;
4. broadcasts its estimator values, its flood records, and the next chunk of its own
   neighbour list (``neighbors_per_chunk`` entries of ``(id, range, azimuth)``,
   round-robin, so a 2-hop picture fits a byte-capped packet; 2-hop reports expire after
   ``report_max_age_steps``).

Everything it reads is its own state or something it received.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from swarmlink.estimation.base import Broadcast, FloodRecords, MissingPolicy
from swarmlink.graph import gaussian_weights
from swarmlink.law import (
    combined_control,
    connectivity_control,
    coverage_control,
    robustness_control,
)
from swarmlink.radio import codec
from swarmlink.runtime.cache import NeighborCache
from swarmlink.runtime.messages import SUFFIX, VALUE_WIDTH, MessageBatch, MessageKind
from swarmlink.runtime.neighbors import NeighborEntries

__all__ = ["LawParams", "LawProgram", "LawState", "LawStepOutput"]

#: How often old entries are dropped from the received-value caches (they are ignored
#: by age in between).
_PURGE_EVERY_STEPS = 10


@dataclass(frozen=True)
class LawParams:
    """Control-law parameters (SI units) and the program's messaging policy."""

    sigma: float = 2.0
    psi: float = 1.0
    zeta: float = 1.0
    comm_range_m: float = 16.0
    width_m: float = 8.918
    epsilon: float = 0.2
    below_epsilon_gain: float = 100.0
    lj_a: float = 4.0
    lj_b: float = 2.0
    lj_delta_m: float = 8.0
    lj_iota: float = 30.0
    beta: int = 1
    threshold: float | None = 0.5  # None: stochastic r ~ U(0, 1) per robot and step
    robustness_gain: float = 1.0
    single_neighbor_vulnerable: bool = False
    v_max_mps: float = 2.0
    dimension: int = 2
    missing_policy: MissingPolicy = MissingPolicy.HOLD
    max_age_steps: int = 20
    neighbors_per_chunk: int | None = None  # None: as many as fit beside the estimate
    payload_budget_bytes: int = 190
    report_max_age_steps: int = 30
    robustness_every_steps: int = 1


@dataclass(frozen=True)
class LawState:
    """Per local robot: estimator state, received values and 2-hop reports."""

    ids: NDArray[np.int64]
    estimator: object
    estimates: NeighborCache  # (receiver, sender) → sender's last estimator values
    reports: NeighborCache  # (receiver, relay·id_span + reported) → relay→reported east, north
    chunk_cursor: NDArray[np.int64]
    id_span: int
    record_width: int
    chunk_size: int
    records_per_step: int
    last_u_r: NDArray[np.float64]


@dataclass(frozen=True)
class LawStepOutput:
    """What one step produced, per local robot."""

    messages: MessageBatch
    velocity_mps: NDArray[np.float64]  # (n, dimension)
    lambda2_estimate: NDArray[np.float64]  # (n,)
    fiedler_estimate: NDArray[np.float64]  # (n,)
    vulnerability: NDArray[np.float64]  # (n,)


class LawProgram:
    """Batched step of the control-law program (see the module docstring)."""

    def __init__(self, estimator, params: LawParams | None = None) -> None:
        self.estimator = estimator
        self.params = params or LawParams()

    def init(self, ids: NDArray[np.int64], id_span: int, rng: np.random.Generator) -> LawState:
        """``id_span``: one more than the largest robot id of the experiment."""
        ids = np.asarray(ids, dtype=np.int64)
        est_state = self.estimator.init(ids, rng)
        first_out = self.estimator.outgoing(est_state)
        width = first_out.values.shape[1]
        if id_span * id_span > 2**31:
            raise ValueError("2-hop report keys need robot ids below 46341")
        return LawState(
            ids=ids,
            estimator=est_state,
            estimates=NeighborCache.empty(width),
            reports=NeighborCache.empty(2),
            chunk_cursor=np.zeros(ids.size, dtype=np.int64),
            id_span=int(id_span),
            record_width=int(first_out.records.values.shape[1]),
            chunk_size=(chunk := self._chunk_size(width)),
            records_per_step=self._records_per_step(
                width, int(first_out.records.values.shape[1]), chunk
            ),
            last_u_r=np.zeros((ids.size, self.params.dimension)),
        )

    def step(
        self,
        state: LawState,
        step_index: int,
        inbox_receiver: NDArray[np.int64],
        inbox: MessageBatch,
        inbox_sender_id: NDArray[np.int64],
        table: NeighborEntries,
        rng: np.random.Generator,
        alive: NDArray[np.bool_] | None = None,
    ) -> tuple[LawState, LawStepOutput]:
        """One control step of every local robot.

        Args:
            inbox_receiver: (M,) local receiver per delivered message, in arrival order.
            inbox: the delivered messages.
            inbox_sender_id: (M,) global id of each message's immediate sender.
            table: the neighbour table after this step's receptions.
            rng: for the stochastic robustness threshold.
            alive: (n,) robots that run this step (others send nothing, do not move).
        """
        p = self.params
        n = state.ids.size
        dim = p.dimension
        alive = np.ones(n, dtype=bool) if alive is None else alive

        # 1. store receptions.
        est_rows = np.flatnonzero(inbox.kind == MessageKind.ESTIMATE)
        width = state.estimates.width
        estimates = state.estimates.merge(
            inbox_receiver[est_rows],
            inbox_sender_id[est_rows],
            inbox.values[est_rows, :width],
            step_index,
        )
        flood_rows = np.flatnonzero(inbox.kind == MessageKind.FLOOD)
        rec_width = state.record_width
        records = FloodRecords(
            receiver=inbox_receiver[flood_rows],
            origin=inbox.origin[flood_rows],
            epoch=inbox.epoch[flood_rows],
            values=inbox.values[flood_rows, :rec_width],
        )
        reports = self._store_reports(state, step_index, inbox_receiver, inbox, inbox_sender_id)

        # 2. estimator over the neighbour table (believed links, own range measurements).
        in_range = table.range_m <= p.comm_range_m
        weights = gaussian_weights(table.range_m[in_range], p.width_m)
        neighbors = estimates.view(
            step_index,
            table.receiver[in_range],
            table.sender[in_range],
            weights,
            n_receivers=n,
            # Every held value goes in; the estimator applies its own missing-value
            # policy (it needs the whole believed neighbourhood for its degree).
            policy=MissingPolicy.HOLD,
            max_age_steps=p.max_age_steps,
        )
        est_state = self.estimator.step(state.estimator, neighbors, records)
        lambda2 = np.asarray(self.estimator.lambda2(est_state), dtype=np.float64)
        fiedler = np.asarray(self.estimator.fiedler_entry(est_state), dtype=np.float64)

        # 3. control terms.
        tab_rec, tab_off = table.receiver[in_range], table.offset_m[in_range][:, :dim]
        u_lj = coverage_control(
            tab_rec, tab_off, n, a=p.lj_a, b=p.lj_b, delta_m=p.lj_delta_m, iota=p.lj_iota
        )
        # u_c over the neighbours whose estimator values the robot holds.
        key_tab = table.receiver[in_range] * (1 << 32) + table.sender[in_range]
        key_nb = neighbors.receiver * (1 << 32) + neighbors.sender
        pos = np.searchsorted(key_tab, key_nb)  # neighbour-table rows are sorted by key
        nb_off = tab_off[pos]
        lam_safe = np.where(np.isfinite(lambda2), lambda2, 0.0)
        fied_safe = np.where(np.isfinite(fiedler), fiedler, 0.0)
        nb_fied = np.asarray(self.estimator.neighbor_fiedler(neighbors), dtype=np.float64)
        nb_fied = np.where(np.isfinite(nb_fied), nb_fied, 0.0)
        u_c = connectivity_control(
            neighbors.receiver,
            nb_off,
            lam_safe,
            fied_safe,
            nb_fied,
            p.width_m,
            p.epsilon,
            n,
            comm_range_m=p.comm_range_m,
            below_epsilon_gain=p.below_epsilon_gain,
        )
        if p.psi > 0 and step_index % p.robustness_every_steps == 0:
            terms = self._robustness(state, reports, step_index, table, in_range, rng)
            u_r, vulnerability = p.robustness_gain * terms.u_r, terms.vulnerability
        else:
            u_r, vulnerability = state.last_u_r, np.full(n, np.nan)
        u = combined_control(u_c, u_r, u_lj, p.sigma, p.psi, p.zeta, p.v_max_mps)
        u = np.where(alive[:, None], u, 0.0)

        # 4. outgoing messages.
        messages = self._outgoing(state, est_state, table, alive)
        cursor = state.chunk_cursor + state.chunk_size
        new_state = replace(
            state,
            estimator=est_state,
            estimates=(
                estimates.purge(step_index - 4 * max(p.max_age_steps, 1))
                if step_index % _PURGE_EVERY_STEPS == 0
                else estimates
            ),
            reports=reports,
            chunk_cursor=cursor,
            last_u_r=u_r,
        )
        return new_state, LawStepOutput(messages, u, lambda2, fiedler, vulnerability)

    # -- pieces ---------------------------------------------------------------------

    def _records_per_step(self, estimate_width: int, record_width: int, chunk: int) -> int:
        """Flood records per packet (≥ 1: the robot's own) that fit beside the rest."""
        topic_est = len(SUFFIX[MessageKind.ESTIMATE])
        topic_nb = len(SUFFIX[MessageKind.NEIGHBORS])
        used = codec.BUFFER_HEADER_BYTES + codec.MESSAGE_LENGTH_BYTES
        used += int(codec.float_table_message_size(topic_est, estimate_width))
        if self.params.psi > 0:
            used += codec.MESSAGE_LENGTH_BYTES
            used += int(codec.float_table_message_size(topic_nb, 3 * chunk))
        # Worst case: a five-digit origin id in the record's topic.
        record = codec.MESSAGE_LENGTH_BYTES + int(
            codec.float_table_message_size(5 + len(SUFFIX[MessageKind.FLOOD]), record_width + 1)
        )
        return max(1, (self.params.payload_budget_bytes - used) // record)

    def _chunk_size(self, estimate_width: int) -> int:
        """Neighbour entries per chunk: the most that fit one packet beside the estimate."""
        if self.params.neighbors_per_chunk is not None:
            return int(self.params.neighbors_per_chunk)
        topic_est = len(SUFFIX[MessageKind.ESTIMATE])
        topic_nb = len(SUFFIX[MessageKind.NEIGHBORS])
        fixed = codec.BUFFER_HEADER_BYTES + codec.MESSAGE_LENGTH_BYTES
        fixed += int(codec.float_table_message_size(topic_est, estimate_width))
        best = 1
        for m in range(1, VALUE_WIDTH // 3 + 1):
            chunk = int(codec.float_table_message_size(topic_nb, 3 * m))
            if fixed + codec.MESSAGE_LENGTH_BYTES + chunk <= self.params.payload_budget_bytes:
                best = m
        return best

    def _store_reports(self, state, step_index, inbox_receiver, inbox, inbox_sender_id):
        rows = np.flatnonzero(inbox.kind == MessageKind.NEIGHBORS)
        reports = state.reports
        if step_index % _PURGE_EVERY_STEPS == 0:
            # Expired reports are skipped when read; dropping them costs a full copy, so
            # it is done now and then.
            reports = reports.purge(step_index - self.params.report_max_age_steps)
        if rows.size == 0:
            return reports
        triples = inbox.values[rows, : 3 * state.chunk_size].reshape(rows.size, -1, 3)
        valid = np.isfinite(triples[:, :, 0])
        rec = np.repeat(inbox_receiver[rows], triples.shape[1])[valid.ravel()]
        relay = np.repeat(inbox_sender_id[rows], triples.shape[1])[valid.ravel()]
        flat = triples.reshape(-1, 3)[valid.ravel()]
        reported = flat[:, 0].astype(np.int64)
        # Stored as the relay's east/north offset to the reported robot (bearing from
        # north toward east), converted once on receipt rather than every step.
        rng_m, azimuth = flat[:, 1], flat[:, 2]
        relay_to_k = np.column_stack([rng_m * np.sin(azimuth), rng_m * np.cos(azimuth)])
        return reports.merge(rec, relay * state.id_span + reported, relay_to_k, step_index)

    def _robustness(self, state, reports, step_index, table, in_range, rng):
        p = self.params
        n = state.ids.size
        dim = p.dimension
        relay = reports.sender // state.id_span
        reported = reports.sender % state.id_span
        # Reported robot's offset = offset to the relay (own table) + relay's offset to it.
        key_tab = table.receiver * (1 << 32) + table.sender
        key_rel = reports.receiver * (1 << 32) + relay
        pos = np.minimum(np.searchsorted(key_tab, key_rel), max(key_tab.size - 1, 0))
        known = key_tab[pos] == key_rel if key_tab.size else np.zeros(relay.size, bool)
        known &= reports.arrived >= step_index - p.report_max_age_steps
        keep = np.flatnonzero(known)
        pos = pos[keep]
        offset = np.empty((keep.size, dim))
        offset[:, :2] = table.offset_m[pos, :2] + reports.values[keep]
        if dim == 3:
            offset[:, 2] = table.offset_m[pos, 2]
        threshold = rng if p.threshold is None else p.threshold
        return robustness_control(
            table.receiver[in_range],
            table.sender[in_range],
            table.offset_m[in_range][:, :dim],
            state.ids,
            reports.receiver[keep],
            relay[keep],
            reported[keep],
            offset,
            n,
            beta=p.beta,
            threshold=threshold,
            single_neighbor_vulnerable=p.single_neighbor_vulnerable,
            id_span=state.id_span,
        )

    def _outgoing(self, state, est_state, table, alive) -> MessageBatch:
        p = self.params
        out: Broadcast = self.estimator.outgoing(est_state)
        senders = np.flatnonzero(alive)
        k = out.values.shape[1]
        batches = [
            MessageBatch.build(
                sender=senders,
                kind=MessageKind.ESTIMATE,
                origin=state.ids[senders],
                values=out.values[senders],
                size=codec.float_table_message_size(len(SUFFIX[MessageKind.ESTIMATE]), k),
            )
        ]
        rec = out.records
        if rec.n_records:
            # Own record first, then relays/re-sends, at most what one packet carries
            # beside the estimate and the 2-hop chunk: the rest would only pile up in the
            # FIFO (lost relays are repaired by the estimator's round-robin re-sends).
            own = rec.origin == state.ids[rec.receiver]
            order = np.lexsort((~own, rec.receiver))
            counts = np.bincount(rec.receiver, minlength=state.ids.size)
            first = np.cumsum(counts) - counts
            rank = np.empty(rec.n_records, dtype=np.int64)
            rank[order] = np.arange(rec.n_records) - first[rec.receiver[order]]
            from_alive = alive[rec.receiver] & (rank < state.records_per_step)
            from_alive = from_alive[order]
            rec = FloodRecords(
                rec.receiver[order], rec.origin[order], rec.epoch[order], rec.values[order]
            )
            r_w = rec.values.shape[1]
            batches.append(
                MessageBatch.build(
                    sender=rec.receiver[from_alive],
                    kind=MessageKind.FLOOD,
                    origin=rec.origin[from_alive],
                    values=rec.values[from_alive],
                    epoch=rec.epoch[from_alive],
                    # Topic "<origin>lflood", value a table of epoch + the record's floats.
                    size=codec.float_table_message_size(
                        codec.id_topic_nbytes(rec.origin[from_alive], SUFFIX[MessageKind.FLOOD]),
                        r_w + 1,
                    ),
                )
            )
        if p.psi > 0:
            batches.append(self._neighbor_chunks(state, table, senders))
        return MessageBatch.concat(batches)

    def _neighbor_chunks(self, state, table, senders) -> MessageBatch:
        """Each sender's next ``neighbors_per_chunk`` table entries, round-robin."""
        n = state.ids.size
        m = state.chunk_size
        counts = np.bincount(table.receiver, minlength=n)
        first = np.cumsum(counts) - counts
        has = senders[counts[senders] > 0]
        if has.size == 0:
            return MessageBatch.empty()
        slots = np.arange(m)
        # Entry j of sender s this step: (cursor + j) mod count, no repeats within a chunk.
        take = np.minimum(counts[has], m)
        local = (state.chunk_cursor[has, None] + slots[None, :]) % counts[has, None]
        rows = first[has, None] + local
        valid = slots[None, :] < take[:, None]
        rows = np.where(valid, rows, 0)
        values = np.full((has.size, m, 3), np.nan)
        values[:, :, 0] = np.where(valid, table.sender[rows], np.nan)
        values[:, :, 1] = np.where(valid, table.range_m[rows], np.nan)
        values[:, :, 2] = np.where(valid, table.azimuth_rad[rows], np.nan)
        return MessageBatch.build(
            sender=has,
            kind=MessageKind.NEIGHBORS,
            origin=state.ids[has],
            values=values.reshape(has.size, 3 * m),
            n_values=3 * take,
            size=codec.float_table_message_size(len(SUFFIX[MessageKind.NEIGHBORS]), 3 * take),
        )
