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

from concurrent.futures import Future
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from swarmlink._kernels import COMPILE_MIN_ITEMS
from swarmlink._threads import kept_pool
from swarmlink.estimation.base import (
    Broadcast,
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    any_outside,
)
from swarmlink.graph import gaussian_weights
from swarmlink.law import (
    connectivity_control,
    coverage_control,
    robustness_control,
    saturate,
)
from swarmlink.law.collision import collision_avoidance, obstacle_offsets
from swarmlink.law.combined import _weighted_terms
from swarmlink.law.goal import goal_control
from swarmlink.law.guard import link_guard
from swarmlink.law.two_hop import (
    TwoHopStore,
    merge_chunks,
    merge_chunks_and_robustness,
    robustness_from_store,
)
from swarmlink.radio import codec
from swarmlink.radio.compact import RecordLayout, float32_layout
from swarmlink.runtime.cache import NeighborCache
from swarmlink.runtime.messages import SUFFIX, VALUE_WIDTH, MessageBatch, MessageKind
from swarmlink.runtime.neighbors import NeighborEntries

__all__ = ["BudgetPlan", "LawParams", "LawProgram", "LawState", "LawStepOutput"]

#: The kinds' codes as plain ints (compared with inbox kinds every step).
_ESTIMATE = int(MessageKind.ESTIMATE)
_FLOOD = int(MessageKind.FLOOD)
_NEIGHBORS = int(MessageKind.NEIGHBORS)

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
    compact_payloads: bool = True  # estimator values, records, 2-hop chunks as binary rows
    flood_budget_fraction: float = 0.6  # with ψ > 0: share of the free bytes for records
    link_guard: str = "invalid"  # guard robots with an invalid estimate; "always"; "off"
    guard_fraction: float = 0.8  # guard radius as a fraction of comm_range_m
    dead_zone: float = 0.0  # |λ̂2 − ε| below this switches u_c off (Ghedini: 0.01)
    cap_above_epsilon: bool = True  # cap csch² at below_epsilon_gain just above ε
    goal_speed_mps: float = 0.0  # speed toward the robot's own goal (0: no goal term)
    collision_gain: float = 0.0  # Ghedini's collision avoidance (0: off; their value 1)
    collision_radius_m: float = 2.0
    goal_slowdown_m: float = 2.0  # the goal term shrinks linearly inside this distance
    # "compiled": 2-hop reports in a TwoHopStore, u_r by law.two_hop's kernels;
    # "reference": a NeighborCache and law.robustness.robustness_control (same numbers,
    # bit for bit: tests/test_two_hop.py; ~20x slower at 1 000 robots).
    two_hop_kernel: str = "compiled"
    # Robot ids ≥ 65 536 (beyond Buzz's 16-bit robot ids): compact rows carry 32-bit ids,
    # 2 bytes more per id on the wire (so fewer 2-hop entries fit a chunk).
    wide_ids: bool = False


@dataclass(frozen=True)
class BudgetPlan:
    """How one packet's bytes are shared, fixed at construction (bytes include prefixes).

    Attributes:
        estimate_bytes: the per-step estimator message (0: the estimator sends none).
        records_per_step: flood records per packet, the robot's own included (0: none).
        record_bytes: bytes the records take at that count.
        chunk_size: 2-hop neighbour entries per chunk (0 when ψ = 0).
        chunk_bytes: bytes of a full chunk.
        total_bytes: the largest packet the program makes (≤ the budget).
    """

    estimate_bytes: int
    records_per_step: int
    record_bytes: int
    chunk_size: int
    chunk_bytes: int
    total_bytes: int


@dataclass(frozen=True)
class LawState:
    """Per local robot: estimator state, received values and 2-hop reports."""

    ids: NDArray[np.int64]
    estimator: object
    estimates: NeighborCache  # (receiver, sender) → sender's last estimator values
    # (receiver, reported, relay) → relay→reported east, north; a NeighborCache keyed
    # (receiver, relay·id_span + reported) with the reference kernel.
    reports: TwoHopStore | NeighborCache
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
    estimate_valid: NDArray[np.bool_] | None = None  # (n,) the robot acted on its estimate


#: 2-hop chunk row on the wire in compact mode: neighbour id, range (m), azimuth (rad).
CHUNK_LAYOUT = RecordLayout(("u2", "f4", "f4"))
#: The same with 32-bit ids, for swarms whose ids pass Buzz's 16 bits (``wide_ids``).
WIDE_CHUNK_LAYOUT = RecordLayout(("u4", "f4", "f4"))
#: Bytes of the id column of a chunk row (CHUNK_LAYOUT / WIDE_CHUNK_LAYOUT, whose other
#: two columns are float32).
_ID_BYTES = {"u2": 2, "u4": 4}
#: Most neighbour entries per chunk: Buzz float tables (the field encoding), compact rows.
_MAX_CHUNK_BUZZ = 6
_MAX_CHUNK_COMPACT = 12
#: Worst-case decimal digits of an origin id in a Buzz record topic ("<origin>lflood").
_ID_DIGITS = 5


class LawProgram:
    """Batched step of the control-law program (see the module docstring).

    Args:
        estimator: a λ2 estimator (:mod:`swarmlink.estimation`). If it has
            ``with_record_budget``, it is specialised to the records that fit a packet.
        params: law parameters and messaging policy.
        goals_m: (n, dimension) each local robot's own goal position, or None.
        obstacles_m: (K, dimension) static obstacle points the robots know (a map), for
            collision avoidance, or None.
        threads: threads for the compiled 2-hop kernels (receivers split; the same
            numbers whatever the count). 1: no thread pool. From 2 the step's 2-hop
            pass (decode, store, u_r) also runs beside the estimator and the other
            terms, which do not read it.

    Raises:
        ValueError: when the estimator's per-step traffic cannot fit the packet budget.
    """

    def __init__(
        self,
        estimator,
        params: LawParams | None = None,
        goals_m=None,
        obstacles_m=None,
        *,
        threads: int = 1,
    ) -> None:
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        kernel = (params or LawParams()).two_hop_kernel
        if kernel not in ("compiled", "reference"):
            raise ValueError(f"two_hop_kernel must be 'compiled' or 'reference', got {kernel!r}")
        self.threads = int(threads)
        self.params = params or LawParams()
        self.chunk_layout = WIDE_CHUNK_LAYOUT if self.params.wide_ids else CHUNK_LAYOUT
        self.obstacles_m = None if obstacles_m is None else np.asarray(obstacles_m, float)
        self.plan = self._plan(estimator)
        if self.plan.records_per_step and hasattr(estimator, "with_record_budget"):
            estimator = estimator.with_record_budget(self.plan.records_per_step)
        self.estimator = estimator
        self.goals_m = None if goals_m is None else np.asarray(goals_m, dtype=np.float64)
        # kind -> (layout, message sizes of 0..VALUE_WIDTH rows): sizes are looked up, not
        # recomputed every step.
        self._size_tables: dict = {}
        self._fixed_thresholds: NDArray[np.float64] | None = None

    def _row_sizes(self, kind: MessageKind, layout: RecordLayout, rows):
        """``layout.message_size(len(SUFFIX[kind]), rows)`` for row counts 0..VALUE_WIDTH."""
        entry = self._size_tables.get(kind)
        if entry is None or entry[0] is not layout:
            table = layout.message_size(len(SUFFIX[kind]), np.arange(VALUE_WIDTH + 1))
            entry = self._size_tables[kind] = (layout, table)
        return entry[1][rows]

    # -- the packet budget ------------------------------------------------------------

    def _estimate_size(self, width: int) -> int:
        """Bytes (length prefix included) of the per-step estimator message."""
        if width == 0:
            return 0
        topic = len(SUFFIX[MessageKind.ESTIMATE])
        if self.params.compact_payloads:
            size = float32_layout(width).message_size(topic, 1)
        else:
            size = codec.float_table_message_size(topic, width)
        return int(size) + codec.MESSAGE_LENGTH_BYTES

    def _chunk_bytes(self, entries: int) -> int:
        topic = len(SUFFIX[MessageKind.NEIGHBORS])
        if self.params.compact_payloads:
            size = self.chunk_layout.message_size(topic, entries)
        else:
            size = codec.float_table_message_size(topic, 3 * entries)
        return int(size) + codec.MESSAGE_LENGTH_BYTES

    def record_layout(self, estimator=None) -> RecordLayout:
        """Wire rows of flood records in compact mode: origin, epoch, the record's floats."""
        est = estimator or self.estimator
        layout = getattr(est, "record_layout", None)
        if layout is not None:
            return layout
        width = int(getattr(est, "record_width", 0))
        return RecordLayout(("u4" if self.params.wide_ids else "u2", "u2") + ("f4",) * width)

    def _records_bytes(self, estimator, count: int) -> int:
        if count == 0:
            return 0
        topic = len(SUFFIX[MessageKind.FLOOD])
        if self.params.compact_payloads:
            size = self.record_layout(estimator).message_size(topic, count)
            return int(size) + codec.MESSAGE_LENGTH_BYTES
        width = int(getattr(estimator, "record_width", 0))
        one = codec.float_table_message_size(_ID_DIGITS + topic, width + 1)
        return count * (int(one) + codec.MESSAGE_LENGTH_BYTES)

    def _plan(self, estimator) -> BudgetPlan:
        """Share the packet: estimate first, then records and the 2-hop chunk."""
        p = self.params
        budget = int(p.payload_budget_bytes)
        width = int(getattr(estimator, "message_width", 0))
        rec_width = int(getattr(estimator, "record_width", 0))
        est_bytes = self._estimate_size(width)
        free = budget - codec.BUFFER_HEADER_BYTES - est_bytes
        name = type(estimator).__name__
        if free < 0:
            raise ValueError(
                f"payload budget {budget} B cannot carry {name}'s per-step message "
                f"({est_bytes} B + {codec.BUFFER_HEADER_BYTES} B header)"
            )
        max_chunk = _MAX_CHUNK_COMPACT if p.compact_payloads else _MAX_CHUNK_BUZZ
        if p.neighbors_per_chunk is not None:
            max_chunk = int(p.neighbors_per_chunk)
        records_room = free
        if rec_width and p.psi > 0:
            records_room = int(free * p.flood_budget_fraction)
        records = 0
        # A packed message carries at most VALUE_WIDTH values.
        most = VALUE_WIDTH // self.record_layout(estimator).width if p.compact_payloads else 255
        if rec_width:
            while records < most and self._records_bytes(estimator, records + 1) <= records_room:
                records += 1
            if records == 0:
                raise ValueError(
                    f"payload budget {budget} B leaves {records_room} B for {name}'s flood "
                    f"records, less than one record ({self._records_bytes(estimator, 1)} B)"
                )
        rec_bytes = self._records_bytes(estimator, records)
        chunk = 0
        if p.psi > 0:
            room = free - rec_bytes
            while chunk < max_chunk and self._chunk_bytes(chunk + 1) <= room:
                chunk += 1
            if chunk == 0:
                raise ValueError(
                    f"payload budget {budget} B leaves {room} B for the 2-hop chunk, less "
                    f"than one neighbour entry ({self._chunk_bytes(1)} B)"
                )
        chunk_bytes = self._chunk_bytes(chunk) if chunk else 0
        total = codec.BUFFER_HEADER_BYTES + est_bytes + rec_bytes + chunk_bytes
        return BudgetPlan(est_bytes, records, rec_bytes, chunk, chunk_bytes, total)

    # -- the program ------------------------------------------------------------------

    def init(self, ids: NDArray[np.int64], id_span: int, rng: np.random.Generator) -> LawState:
        """``id_span``: one more than the largest robot id of the experiment."""
        ids = np.asarray(ids, dtype=np.int64)
        if getattr(self.estimator, "wants_positions", False):
            est_state = self.estimator.init(ids, rng, id_span=id_span)
        else:
            est_state = self.estimator.init(ids, rng)
        width = int(getattr(self.estimator, "message_width", 0))
        compiled = self.params.two_hop_kernel == "compiled"
        if not compiled and id_span * id_span > 2**31:
            raise ValueError("2-hop report keys need robot ids below 46341")
        if compiled and ids.size * id_span * id_span >= 2**63:
            raise ValueError("2-hop report keys need robots · id_span² < 2**63")
        if self.params.compact_payloads and id_span > 65536:
            if not self.params.wide_ids:
                raise ValueError("compact payloads carry robot ids below 65536 (wide_ids off)")
            layout = getattr(self.estimator, "record_layout", None)
            if layout is not None and layout.columns[0] == "u2":
                raise ValueError(
                    f"{type(self.estimator).__name__}'s records carry 16-bit robot ids "
                    "(ids below 65536)"
                )
        if self.goals_m is not None and self.goals_m.shape != (ids.size, self.params.dimension):
            raise ValueError(
                f"goals_m must be ({ids.size}, {self.params.dimension}), got {self.goals_m.shape}"
            )
        return LawState(
            ids=ids,
            estimator=est_state,
            estimates=NeighborCache.empty(width),
            reports=TwoHopStore.empty(id_span) if compiled else NeighborCache.empty(2),
            chunk_cursor=np.zeros(ids.size, dtype=np.int64),
            id_span=int(id_span),
            record_width=int(getattr(self.estimator, "record_width", 0)),
            chunk_size=self.plan.chunk_size,
            records_per_step=self.plan.records_per_step,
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
        own_position_m: NDArray[np.float64] | None = None,
    ) -> tuple[LawState, LawStepOutput]:
        """One control step of every local robot.

        Args:
            inbox_receiver: (M,) local receiver per delivered message, in arrival order.
            inbox: the delivered messages.
            inbox_sender_id: (M,) global id of each message's immediate sender.
            table: the neighbour table after this step's receptions.
            rng: for the stochastic robustness threshold.
            alive: (n,) robots that run this step (others send nothing, do not move).
            own_position_m: (n, ≥ dimension) each robot's own GPS position (ENU, m);
                needed by position-flooding estimators and the goal term.
        """
        p = self.params
        n = state.ids.size
        dim = p.dimension
        alive = np.ones(n, dtype=bool) if alive is None else alive
        est = self.estimator
        own_pos = None
        if own_position_m is not None:
            own_pos = np.asarray(own_position_m, dtype=np.float64)[:, :dim]
        elif (
            getattr(est, "wants_positions", False)
            or self.goals_m is not None
            or (self.obstacles_m is not None and p.collision_gain > 0)
        ):
            raise ValueError(f"{type(est).__name__} and goals need own_position_m")

        # 1. store receptions.
        width = state.estimates.width
        if width:
            est_rows = (inbox.kind == _ESTIMATE).nonzero()[0]
            estimates = state.estimates.merge(
                inbox_receiver[est_rows],
                inbox_sender_id[est_rows],
                inbox.value_columns(est_rows, width),
                step_index,
            )
        else:
            estimates = state.estimates
        records = self._received_records(state, inbox_receiver, inbox)
        in_range = table.range_m <= p.comm_range_m
        # The in-range entries' columns, gathered once (they feed the view, the
        # control terms and the guard).
        tab_rec, tab_snd, tab_range, tab_off = in_range_links(table, in_range, dim)
        if own_pos is not None and getattr(est, "wants_positions", False):
            records = _with_position_records(records, state.ids, step_index, own_pos, table)
        robustness_now = p.psi > 0 and step_index % p.robustness_every_steps == 0
        # With the compiled store, u_r comes out of the same pass that stores this step's
        # reports (its thresholds are drawn first: nothing else draws from rng between).
        # With threads, that pass runs beside steps 2-3 below, which do not read it.
        store_job = self._store_reports_job(
            state, step_index, inbox_receiver, inbox, inbox_sender_id,
            (table, in_range, rng) if robustness_now else None,
        )  # fmt: skip
        try:
            # 2. estimator over the neighbour table (believed links, own range measurements).
            if width:
                neighbors = estimates.view(
                    step_index,
                    tab_rec,
                    tab_snd,
                    gaussian_weights(tab_range, p.width_m),
                    n_receivers=n,
                    # Every held value goes in; the estimator applies its own missing-value
                    # policy (it needs the whole believed neighbourhood for its degree).
                    policy=MissingPolicy.HOLD,
                    max_age_steps=p.max_age_steps,
                )
            else:
                fresh = table.age <= p.max_age_steps
                keep = in_range & fresh
                rows = keep.nonzero()[0]
                neighbors = NeighborValues(
                    table.receiver[rows],
                    table.sender[rows],
                    gaussian_weights(table.range_m[rows], p.width_m),
                    np.zeros((rows.size, 0)),
                    table.age[rows],
                    n,
                    # Each entry's place among the in-range ones (the table is sorted by
                    # receiver and sender, so this is what the key search below would find).
                    fresh[in_range].nonzero()[0],
                )
            est_state = est.step(state.estimator, neighbors, records)
            lambda2 = np.asarray(est.lambda2(est_state), dtype=np.float64)
            fiedler = np.asarray(est.fiedler_entry(est_state), dtype=np.float64)
            valid = np.isfinite(lambda2) & np.isfinite(fiedler)
            if hasattr(est, "valid"):
                valid &= np.asarray(est.valid(est_state), dtype=bool)

            # 3. control terms.
            u_lj = coverage_control(
                tab_rec, tab_off, n, a=p.lj_a, b=p.lj_b, delta_m=p.lj_delta_m, iota=p.lj_iota
            )
            # u_c over the neighbours whose estimator values the robot holds.
            if neighbors.link is not None:  # the view says which in-range entry each is
                pos = neighbors.link
            else:
                key_tab = tab_rec * (1 << 32) + tab_snd
                key_nb = neighbors.receiver * (1 << 32) + neighbors.sender
                pos = key_tab.searchsorted(key_nb)  # neighbour-table rows are sorted
            nb_off = tab_off.take(pos, axis=0)  # take(): same rows, faster than [pos]
            # u_c needs only v_i − v_j per link, as the robot believes it.
            if hasattr(est, "edge_fiedler_diff"):
                diff = np.asarray(est.edge_fiedler_diff(est_state, neighbors), dtype=np.float64)
            else:
                nb_fied = np.asarray(est.neighbor_fiedler(neighbors), dtype=np.float64)
                diff = fiedler[neighbors.receiver] - nb_fied
            # Only valid estimates act (issue 7): others get no u_c and the link guard.
            diff = np.where(np.isfinite(diff) & valid[neighbors.receiver], diff, 0.0)
            lam_safe = np.where(valid, lambda2, np.inf)
            u_c = connectivity_control(
                neighbors.receiver,
                nb_off,
                lam_safe,
                np.zeros(n),
                -diff,
                p.width_m,
                p.epsilon,
                n,
                comm_range_m=p.comm_range_m,
                below_epsilon_gain=p.below_epsilon_gain,
                dead_zone=p.dead_zone,
                cap_above_epsilon=p.cap_above_epsilon,
            )
        except BaseException:
            futures_wait([store_job])  # it rewrites the store's buffers: never left running
            raise
        reports, terms = store_job.result()
        if robustness_now:
            if terms is None:
                terms = self._robustness(state, reports, step_index, table, in_range, rng)
            u_r, vulnerability = p.robustness_gain * terms.u_r, terms.vulnerability
        else:
            u_r, vulnerability = state.last_u_r, np.full(n, np.nan)
        # Saturated once, below, after the goal and collision terms.
        u = _weighted_terms(u_c, u_r, u_lj, p.sigma, p.psi, p.zeta)
        if self.goals_m is not None and p.goal_speed_mps > 0:
            u = u + goal_control(own_pos, self.goals_m, p.goal_speed_mps, p.goal_slowdown_m)
        if p.collision_gain > 0:
            obs_rec = obs_off = None
            if self.obstacles_m is not None:
                obs_rec, obs_off = obstacle_offsets(own_pos, self.obstacles_m, p.collision_radius_m)
            u = u + collision_avoidance(
                tab_rec,
                tab_off,
                n,
                radius_m=p.collision_radius_m,
                gain=p.collision_gain,
                obstacle_receiver=obs_rec,
                obstacle_offsets_m=obs_off,
            )
        u = saturate(u, p.v_max_mps)
        if p.link_guard != "off":
            active = np.ones(n, dtype=bool) if p.link_guard == "always" else ~valid
            u = link_guard(tab_rec, tab_off, u, n, p.guard_fraction * p.comm_range_m, active=active)
        u = np.where(alive[:, None], u, 0.0)

        # 4. outgoing messages.
        messages = self._outgoing(state, est_state, table, alive)
        cursor = state.chunk_cursor + state.chunk_size
        new_state = LawState(
            ids=state.ids,
            estimator=est_state,
            estimates=(
                estimates.purge(step_index - 4 * max(p.max_age_steps, 1))
                if width and step_index % _PURGE_EVERY_STEPS == 0
                else estimates
            ),
            reports=reports,
            chunk_cursor=cursor,
            id_span=state.id_span,
            record_width=state.record_width,
            chunk_size=state.chunk_size,
            records_per_step=state.records_per_step,
            last_u_r=u_r,
        )
        return new_state, LawStepOutput(messages, u, lambda2, fiedler, vulnerability, valid)

    # -- pieces ---------------------------------------------------------------------

    def _received_records(self, state, inbox_receiver, inbox) -> FloodRecords:
        """Flood records delivered this step (one per message, or packed rows)."""
        rows = (inbox.kind == _FLOOD).nonzero()[0]
        rec_width = state.record_width
        if rows.size == 0 or rec_width == 0:
            return FloodRecords.empty(max(rec_width, 1))
        if not self.params.compact_payloads:
            return FloodRecords(
                receiver=inbox_receiver[rows],
                origin=inbox.origin[rows],
                epoch=inbox.epoch[rows],
                values=inbox.value_columns(rows, rec_width),
            )
        row_w = rec_width + 2
        per_msg = inbox.n_values[rows] // row_w
        most = int(per_msg.max())
        flat = inbox.value_columns(rows, most * row_w).reshape(rows.size, most, row_w)
        ok = np.arange(most)[None, :] < per_msg[:, None]
        packed = flat[ok]
        return FloodRecords(
            receiver=inbox_receiver[rows].repeat(per_msg),
            origin=packed[:, 0].astype(np.int64),
            epoch=packed[:, 1].astype(np.int64),
            values=packed[:, 2:],
        )

    def _store_reports_job(
        self, state, step_index, inbox_receiver, inbox, inbox_sender_id, robustness=None
    ) -> Future:
        """:meth:`_store_reports` (``robustness = (table, in_range, rng)``), run now (a
        done future), or with ``threads`` ≥ 2 and the compiled store on the 2-hop
        thread. The thresholds are drawn here, in the step's order of draws: the thread
        never touches rng.
        While it runs, the main thread must not read what it reads (the inbox, above all
        ``inbox.values``, which gathers and rewrites the batch's rows on first read)."""
        rows = (inbox.kind == _NEIGHBORS).nonzero()[0]
        compiled = isinstance(state.reports, TwoHopStore)
        if robustness is not None and compiled and rows.size:
            table, in_range, rng = robustness
            robustness = (table, in_range, self._thresholds(state.ids.size, rng))
        args = (state, step_index, inbox_receiver, inbox, inbox_sender_id, robustness, rows)
        if self.threads >= 2 and compiled and rows.size:
            return kept_pool("two-hop-step", 1).submit(self._store_reports, *args)
        done = Future()
        done.set_result(self._store_reports(*args))
        return done

    def _store_reports(
        self, state, step_index, inbox_receiver, inbox, inbox_sender_id, robustness, rows
    ):
        """This step's 2-hop reports stored: (reports, u_r terms or None). ``rows``: the
        inbox's 2-hop chunks. With the compiled store and ``robustness = (table,
        in_range, thresholds)``, u_r and ν come from the same kernel pass
        (:func:`merge_chunks_and_robustness`); it reads only its arguments (it may run on
        the 2-hop thread)."""
        reports = state.reports
        compiled = isinstance(reports, TwoHopStore)
        if not compiled and step_index % _PURGE_EVERY_STEPS == 0:
            # Expired reports are skipped when read; dropping them costs a full copy, so
            # it is done now and then.
            reports = reports.purge(step_index - self.params.report_max_age_steps)
        if rows.size == 0:
            return reports, None
        which, reported, relay_to_k = self._decode_chunks(state, rows, inbox)
        if compiled:
            chunks = (
                reports, inbox_receiver[rows], inbox_sender_id[rows], which, reported,
                relay_to_k, step_index, self.params.report_max_age_steps,
            )  # fmt: skip
            if robustness is None:
                return merge_chunks(*chunks, threads=self.threads), None
            table, in_range, thresholds = robustness
            p = self.params
            new, u_r, nu = merge_chunks_and_robustness(
                *chunks,
                table.receiver,
                table.sender,
                table.offset_m,
                in_range,
                state.ids,
                dim=p.dimension,
                beta=p.beta,
                thresholds=thresholds,
                single_neighbor_vulnerable=p.single_neighbor_vulnerable,
                threads=self.threads,
            )
            return new, _RobustnessOut(u_r, nu)
        # The reference: one report row per entry (message, then entry order).
        valid = (reported[which] >= 0).ravel()
        m = reported.shape[1]
        rec = np.repeat(inbox_receiver[rows], m)[valid]
        relay = np.repeat(inbox_sender_id[rows], m)[valid]
        rep = reported[which].ravel()[valid]
        vals = relay_to_k[which].reshape(-1, 2)[valid]
        return reports.merge(rec, relay * state.id_span + rep, vals, step_index), None

    def _thresholds(self, n: int, rng) -> NDArray[np.float64]:
        """The r each robot compares ν with: the draws robustness_control would make
        (a fixed threshold: one read-only array per size, made once)."""
        if self.params.threshold is None:
            return rng.random(n)
        cached = getattr(self, "_fixed_thresholds", None)  # (programs pickled before it)
        if cached is None or cached.size != n:
            cached = np.full(n, float(self.params.threshold))
            cached.setflags(write=False)
            self._fixed_thresholds = cached
        return cached

    def _decode_chunks(self, state, rows, inbox):
        """The distinct 2-hop chunks among the delivered messages ``rows``: each row's
        chunk index (R,), the chunks' entry ids (C, m) (−1: empty slot) and the relay's
        east/north offset to each entry (C, m, 2). Every copy of one broadcast chunk
        (same ``ref``) carries the same entries: decoded once per chunk, not per copy."""
        refs = inbox.ref[rows]
        low = int(refs.min())
        # (no max when there are no refs to share: messages decoded from the wire)
        window = int(refs.max()) - low + 1 if low >= 0 else 0
        if low >= 0 and window <= 8 * rows.size + 1024:
            # Refs are consecutive per step's batch, so a direct-address table over their
            # (short) window finds the distinct chunks without sorting.
            rel = refs - low
            slot = np.full(window, -1, dtype=np.int64)
            slot[rel] = np.arange(rel.size)  # some delivery of each chunk
            present = (slot >= 0).nonzero()[0]
            first = slot[present]
            slot[present] = np.arange(present.size)
            which = slot[rel]
        elif low >= 0:
            _, first, which = np.unique(refs, return_index=True, return_inverse=True)
        else:  # messages not from a PayloadStore: no refs to share the decoding
            first, which = np.arange(rows.size), np.arange(rows.size)
        triples = inbox.value_columns(rows[first], 3 * state.chunk_size).reshape(first.size, -1, 3)
        if triples.size >= COMPILE_MIN_ITEMS:
            reported, outside = _chunk_ids(triples, state.id_span)
        else:
            reported, outside = _chunk_ids_reference(triples, state.id_span)
        if outside:
            raise ValueError(f"2-hop chunks name robot ids outside [0, {state.id_span})")
        # Stored as the relay's east/north offset to the reported robot (bearing from
        # north toward east), converted once on receipt rather than every step.
        rng_m, azimuth = triples[:, :, 1], triples[:, :, 2]
        # numpy's sin/cos take a slow loop on strided views; a contiguous copy gives the
        # same values ~1.5x faster (~0.5 ms a step at 1 000 robots).
        azimuth = np.ascontiguousarray(azimuth)
        relay_to_k = np.empty((*rng_m.shape, 2))
        np.multiply(rng_m, np.sin(azimuth), out=relay_to_k[:, :, 0])
        np.multiply(rng_m, np.cos(azimuth), out=relay_to_k[:, :, 1])
        return which, reported, relay_to_k

    def _robustness(self, state, reports, step_index, table, in_range, rng):
        p = self.params
        n = state.ids.size
        dim = p.dimension
        if isinstance(reports, TwoHopStore):
            thresholds = self._thresholds(n, rng)
            u_r, nu = robustness_from_store(
                reports,
                step_index,
                p.report_max_age_steps,
                table.receiver,
                table.sender,
                table.offset_m,
                in_range,
                state.ids,
                dim=dim,
                beta=p.beta,
                thresholds=thresholds,
                single_neighbor_vulnerable=p.single_neighbor_vulnerable,
                threads=self.threads,
            )
            return _RobustnessOut(u_r, nu)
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
        senders = alive.nonzero()[0]
        k = out.values.shape[1]
        batches = []
        if k:
            values = out.values[senders]
            topic = len(SUFFIX[MessageKind.ESTIMATE])
            if p.compact_payloads:
                layout = float32_layout(k)
                values = layout.quantize(values)
                size = self._row_sizes(MessageKind.ESTIMATE, layout, 1)
            else:
                size = codec.float_table_message_size(topic, k)
            if p.compact_payloads:
                # Fresh arrays (quantize copies): handed over without build()'s copies.
                batch = MessageBatch._owned(
                    senders, MessageKind.ESTIMATE, state.ids[senders], values, k, size
                )
            else:
                batch = MessageBatch.build(
                    sender=senders,
                    kind=MessageKind.ESTIMATE,
                    origin=state.ids[senders],
                    values=values,
                    size=size,
                )
            batches.append(batch)
        rec = out.records
        if rec.n_records and state.records_per_step:
            batches.append(self._record_messages(state, rec, alive))
        if p.psi > 0:
            batches.append(self._neighbor_chunks(state, table, senders))
        return MessageBatch.concat(batches)

    def _record_messages(self, state, rec: FloodRecords, alive) -> MessageBatch:
        """This step's flood records, at most ``records_per_step`` per robot (own first).

        The budget plan guarantees they fit the packet beside the estimate and the 2-hop
        chunk, so nothing piles up in the FIFO; estimators that know the cap
        (``with_record_budget``) choose their own records, others are cut here.
        """
        n = state.ids.size
        own = rec.origin == state.ids[rec.receiver]
        order = np.lexsort((~own, rec.receiver))
        counts = np.bincount(rec.receiver, minlength=n)
        first = counts.cumsum() - counts
        # In sorted order: each record's rank among its robot's, own first.
        by_robot = rec.receiver[order]
        rank = np.arange(rec.n_records) - first[by_robot]
        send = alive[by_robot] & (rank < state.records_per_step)
        pick = order[send]
        sender = by_robot[send]
        # A robot sends its first ranks 0, 1, …: the rank is the slot in its message.
        slot = rank[send]
        origin, epoch = rec.origin[pick], rec.epoch[pick]
        values = rec.values[pick]
        topic = SUFFIX[MessageKind.FLOOD]
        if not self.params.compact_payloads:
            # Topic "<origin>lflood", value a table of epoch + the record's floats.
            return MessageBatch.build(
                sender=sender,
                kind=MessageKind.FLOOD,
                origin=origin,
                values=values,
                epoch=epoch,
                size=codec.float_table_message_size(
                    codec.id_topic_nbytes(origin, topic), values.shape[1] + 1
                ),
            )
        # One message per robot: its records as binary rows (origin, epoch, floats).
        layout = self.record_layout()
        table = np.empty((sender.size, 2 + values.shape[1]))
        table[:, 0], table[:, 1], table[:, 2:] = origin, epoch, values
        rows = layout.quantize(table)
        per = np.bincount(sender, minlength=n)
        who = per.nonzero()[0]
        most = int(per.max(initial=0))
        packed = np.empty((who.size, most, layout.width))
        packed.fill(np.nan)
        packed[who.searchsorted(sender), slot] = rows
        return MessageBatch._owned(
            who,
            MessageKind.FLOOD,
            state.ids[who],
            packed.reshape(who.size, most * layout.width),
            per[who] * layout.width,
            self._row_sizes(MessageKind.FLOOD, layout, per[who]),
        )

    def _neighbor_chunks(self, state, table, senders) -> MessageBatch:
        """Each sender's next ``neighbors_per_chunk`` table entries, round-robin."""
        n = state.ids.size
        m = state.chunk_size
        counts = np.bincount(table.receiver, minlength=n)
        has = senders[counts[senders] > 0]
        if has.size == 0:
            return MessageBatch.empty()
        take = np.minimum(counts[has], m)
        compact = self.params.compact_payloads
        layout = self.chunk_layout
        if has.size * m >= COMPILE_MIN_ITEMS:
            # One compiled pass gathers, rounds and pads each chunk (the numpy route makes
            # a dozen passes over the (senders, m) block: ~0.4 ms a step at 1 000 robots).
            values, highest = _chunk_values(
                counts,
                has,
                np.ascontiguousarray(state.chunk_cursor, dtype=np.int64),
                m,
                table.sender,
                table.range_m,
                table.azimuth_rad,
                compact,
            )
            if compact and highest >= 1 << (8 * _ID_BYTES[layout.columns[0]]):
                _chunk_id_error(layout)
        else:
            values = _chunk_values_reference(
                counts, has, state.chunk_cursor, m, table, layout if compact else None
            )
        if compact:
            size = self._row_sizes(MessageKind.NEIGHBORS, layout, take)
        else:
            size = codec.float_table_message_size(len(SUFFIX[MessageKind.NEIGHBORS]), 3 * take)
        return MessageBatch._owned(
            has,
            MessageKind.NEIGHBORS,
            state.ids[has],
            values.reshape(has.size, 3 * m),
            3 * take,
            np.asarray(size, dtype=np.int64),
        )


def in_range_links(
    table: NeighborEntries, in_range: NDArray[np.bool_], dim: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Receiver, sender, range (m) and (E', dim) offset of the table entries ``in_range``.

    From COMPILE_MIN_ITEMS entries one compiled pass gathers all four (the boolean masks
    make five passes, the offsets' over a strided (E, 3) view: ~0.4 ms a step at 1 000
    robots, 4 ms at 10 000); same values, the offsets as a contiguous array.
    """
    if in_range.size < COMPILE_MIN_ITEMS or table.offset_m.shape[1] < dim:
        return _in_range_links_reference(table, in_range, dim)
    return _in_range_links(
        in_range, table.receiver, table.sender, table.range_m, table.offset_m, int(dim)
    )


def _in_range_links_reference(
    table: NeighborEntries, in_range: NDArray[np.bool_], dim: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Numpy reference of :func:`in_range_links` (boolean masks)."""
    return (
        table.receiver[in_range],
        table.sender[in_range],
        table.range_m[in_range],
        table.offset_m[in_range][:, :dim],
    )


@numba.njit(cache=True)
def _in_range_links(in_range, receiver, sender, range_m, offset_m, dim):  # pragma: no cover
    """:func:`_in_range_links_reference` in two passes (count, fill), compiled."""
    count = 0
    for e in range(in_range.size):
        if in_range[e]:
            count += 1
    rec = np.empty(count, dtype=np.int64)
    snd = np.empty(count, dtype=np.int64)
    rng_m = np.empty(count, dtype=np.float64)
    off = np.empty((count, dim), dtype=np.float64)
    o = 0
    for e in range(in_range.size):
        if in_range[e]:
            rec[o] = receiver[e]
            snd[o] = sender[e]
            rng_m[o] = range_m[e]
            for c in range(dim):
                off[o, c] = offset_m[e, c]
            o += 1
    return rec, snd, rng_m, off


def _chunk_ids_reference(triples: NDArray[np.float64], span: int) -> tuple[NDArray[np.int64], bool]:
    """(C, m) entry ids of decoded chunk triples (C, m, 3) (−1: empty slot, a non-finite
    id) and whether some id lies outside ``[0, span)``. Reference of :func:`_chunk_ids`."""
    valid = np.isfinite(triples[:, :, 0])
    reported = np.where(valid, triples[:, :, 0], -1.0).astype(np.int64)
    return reported, any_outside(reported[valid], span)


@numba.njit(cache=True)
def _chunk_ids(triples, span):  # pragma: no cover - compiled
    """:func:`_chunk_ids_reference` in one pass. The range test is made on the float
    (the cast truncates toward zero: ids in (−1, span) cast into [0, span)), so a value
    the cast could not represent is flagged, never cast; the ids are only used when
    nothing is flagged."""
    c, m = triples.shape[0], triples.shape[1]
    reported = np.empty((c, m), dtype=np.int64)
    outside = False
    top = np.float64(span)
    for i in range(c):
        for j in range(m):
            v = triples[i, j, 0]
            if not np.isfinite(v):
                reported[i, j] = -1
            elif v <= -1.0 or v >= top:
                outside = True
                reported[i, j] = -1
            else:
                reported[i, j] = np.int64(v)
    return reported, outside


def _chunk_id_error(layout: RecordLayout) -> None:
    kind = layout.columns[0]
    raise ValueError(f"column 0 ({kind}) must lie in [0, {(1 << (8 * _ID_BYTES[kind])) - 1}]")


def _chunk_values_reference(
    counts: NDArray[np.int64],
    has: NDArray[np.int64],
    cursor: NDArray[np.int64],
    m: int,
    table: NeighborEntries,
    layout: RecordLayout | None,
) -> NDArray[np.float64]:
    """(senders, m, 3) chunk rows (sender id, range, azimuth) of the senders ``has``:
    entry j of sender s is its table row ``(cursor + j) mod count``, empty slots NaN;
    ``layout``: the wire's rounding (None: values as they are). Numpy reference of
    :func:`_chunk_values` (and the route below COMPILE_MIN_ITEMS)."""
    first = counts.cumsum() - counts
    slots = np.arange(m)
    # Entry j of sender s this step: (cursor + j) mod count, no repeats within a chunk.
    take = np.minimum(counts[has], m)
    local = (cursor[has, None] + slots[None, :]) % counts[has, None]
    rows = first[has, None] + local
    valid = slots[None, :] < take[:, None]
    rows = np.where(valid, rows, 0)
    sender_ids = table.sender[rows]
    values = np.empty((has.size, m, 3))
    values[:, :, 0] = sender_ids
    values[:, :, 1] = table.range_m[rows]
    values[:, :, 2] = table.azimuth_rad[rows]
    if layout is not None:
        # The wire's rounding (RecordLayout.quantize), column-wise on the (senders, m)
        # block rather than on rows of a row-major table. An id column decodes to the
        # id itself: only its range is checked (integers by construction), as
        # quantize_column would (same error). Range and azimuth are both float32
        # columns: rounded in one call.
        if any_outside(sender_ids, 1 << (8 * _ID_BYTES[layout.columns[0]])):
            _chunk_id_error(layout)
        values[:, :, 1:] = layout.quantize_column(1, values[:, :, 1:])
    if np.count_nonzero(valid) != valid.size:
        values[~valid] = np.nan
    return values


@numba.njit(cache=True)
def _chunk_values(counts, has, cursor, m, sender, range_m, azimuth, rounded):  # pragma: no cover
    """:func:`_chunk_values_reference` in one pass (compiled), and the largest id read
    as unsigned (what its range check looks at: the reference also reads table row 0
    for each empty slot)."""
    n_has = has.size
    values = np.empty((n_has, m, 3))
    first = np.empty(counts.size, dtype=np.int64)
    acc = 0
    for i in range(counts.size):
        first[i] = acc
        acc += counts[i]
    highest = np.uint64(0)
    padded = False
    for h in range(n_has):
        s = has[h]
        c = counts[s]
        for j in range(m):
            if j >= c:
                padded = True
                values[h, j, 0] = np.nan
                values[h, j, 1] = np.nan
                values[h, j, 2] = np.nan
                continue
            row = first[s] + (cursor[s] + j) % c
            sid = sender[row]
            if np.uint64(sid) > highest:
                highest = np.uint64(sid)
            values[h, j, 0] = sid
            r = range_m[row]
            a = azimuth[row]
            if rounded:
                # float64 -> float32 -> float64: the C casts astype makes.
                r = np.float64(np.float32(r))
                a = np.float64(np.float32(a))
            values[h, j, 1] = r
            values[h, j, 2] = a
    if padded and sender.size and np.uint64(sender[0]) > highest:
        highest = np.uint64(sender[0])
    return values, highest


@dataclass(frozen=True)
class _RobustnessOut:
    u_r: NDArray[np.float64]
    vulnerability: NDArray[np.float64]


def _with_position_records(
    records: FloodRecords,
    ids: NDArray[np.int64],
    step_index: int,
    own_pos: NDArray[np.float64],
    table: NeighborEntries,
) -> FloodRecords:
    """Add what the robot's own sensors give a position flood: its own GPS fix (stamp =
    now) and each neighbour's header position (own fix + measured offset, stamped with
    that packet's step)."""
    n, dim = own_pos.shape
    local = np.arange(n)
    width = records.values.shape[1] if records.n_records else dim
    if width != dim:
        raise ValueError(f"position records have {dim} values, received records have {width}")
    # Rounded as the flood carries positions (float32), so every copy of one fix is the
    # same number whether it came in a header or was relayed (own fixes and header
    # positions rounded in one call: the rounding is per value).
    sensed = np.concatenate([own_pos, own_pos[table.receiver] + table.offset_m[:, :dim]])
    now = np.empty(n, dtype=np.int64)
    now.fill(step_index)
    return FloodRecords(
        receiver=np.concatenate([records.receiver, local, table.receiver]),
        origin=np.concatenate([records.origin, ids, table.sender]),
        epoch=np.concatenate([records.epoch, now, step_index - table.age]),
        values=np.concatenate(
            [records.values.reshape(-1, dim), float32_layout(dim).quantize(sensed)]
        ),
    )
