"""Power iteration with periodic, flooded mean correction (Bertrand & Moonen 2013).

Each robot i holds one entry ``x_i`` of a vector that the swarm iterates with
``x ← (I − L/γ) x``: robot i needs only its neighbours' current ``x_j`` and its own
link weights. The iteration keeps the mean of ``x`` (eigenvalue 1) and shrinks the
Fiedler component least among the others, so the mean must be removed periodically:

* every ``correction_period_steps`` (T) steps (the snapshot step ``s_e = e·T``) each
  robot makes a *flood record* ``(origin=i, epoch=e, values)`` of its current value;
* records spread by a max-flood: a robot keeps the freshest record per origin, repeats
  its own latest record every step and relays another robot's record once, the step
  after it learned it (the field ``floatcounter`` flood, SPEC §9); on top,
  ``resend_per_step`` table records are re-sent round-robin every step so that a relay
  lost on a lossy link is repaired later;
* ``flood_wait_steps`` (W) steps after the snapshot every robot applies the same affine
  map ``x ← c (x − m)`` with the mean ``m`` and ``c = 1/‖x(s_e) − m‖`` of the epoch's
  records in its table. Because ``I − L/γ`` preserves the mean, the snapshot mean is the
  current mean. If every robot had every record, all apply the same map, which is what
  keeps the iteration a global linear power iteration.

Messages carry ``[x_i, k_i, v̂_i, x_i(s_e), e]``: ``k_i`` counts the corrections robot i
has applied; a held value from before the receiver's last correction (``k_j = k_i − 1``)
is mapped with the receiver's own last map ``c (x_j − m)``, so holding a value across a
correction does not mix the old and the new scale (values two or more corrections
behind are not used). The last two fields repeat the sender's latest snapshot value
every step, so by the next snapshot a robot has its neighbours' snapshot values *exactly*
(any one of T messages suffices) and can form ``(L x(s_e))_i`` without stale terms.

Read-outs:

* ``rayleigh`` (default): records of epoch e carry ``x_i(s_{e−1})`` and the exact
  ``(L x(s_{e−1}))_i``, so at each correction every robot forms the Rayleigh quotient
  ``Σ (x − m)(Lx) / Σ (x − m)²`` of the previous snapshot over its table. It is exact for
  the iterated vector (error quadratic in its angle to the Fiedler vector) and immune
  to held/dropped values; it lags by T + W steps. A robot whose table lacks some
  origin's record for the epoch keeps its previous value (a partial sum is no Rayleigh
  quotient). Before the first one exists the local read-out is reported.
* ``local``: ``(Lx)_i / x_i`` with the current step's neighbour values (what the field
  study and the Octave study used). It needs ``x_i`` far from 0 (robots where the
  Fiedler vector vanishes read λ3 or worse) and suffers from held/dropped values.

N is never given: robots count the origins in their flood table
(:meth:`PowerIteration.n_robots_estimate`).

γ must be ≥ λN for ``I − L/γ`` to rank the Fiedler mode first: a fixed ``gamma`` or,
by default, ``gamma_degree_factor × max weighted degree`` where the maximum is over the
robot's own degree and the degrees carried by the records in its table (λN ≤ 2·d_max).

Assumption: robots start the estimator on the same step (their step counters agree),
as the swarm engine does; the epochs are counted from it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from swarmlink.estimation.base import (
    Broadcast,
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    per_robot_uniform,
    usable_edges,
)
from swarmlink.graph import segment_sum

__all__ = [
    "MOVING_SWARM_PARAMS",
    "FloodTable",
    "PowerIteration",
    "PowerIterationParams",
    "PowerIterationState",
    "PowerReadout",
]

_SHIFT = np.int64(32)

#: Columns of a flood record of epoch e: the snapshot value x_i(s_e), the previous
#: snapshot value x_i(s_{e−1}) with its exact (L x(s_{e−1}))_i, and the weighted degree.
RECORD_X, RECORD_PREV_X, RECORD_PREV_LX, RECORD_DEGREE = 0, 1, 2, 3
RECORD_WIDTH = 4
#: Columns of the per-step message: current value, corrections applied, Fiedler-entry
#: estimate, and the sender's last snapshot value with its epoch.
MSG_X, MSG_CORRECTIONS, MSG_FIEDLER, MSG_SNAP_X, MSG_SNAP_EPOCH = 0, 1, 2, 3, 4
MSG_WIDTH = 5


class PowerReadout(StrEnum):
    """Which λ2 read-out :meth:`PowerIteration.lambda2` reports."""

    LOCAL = "local"
    RAYLEIGH = "rayleigh"


@dataclass(frozen=True)
class PowerIterationParams:
    """Parameters of :class:`PowerIteration` (steps are estimator iterations).

    Defaults were chosen with ``benchmarks/estimators.py --variants`` on the 50 A10s
    graphs (10 robots, diameter ≤ 6) under per-link i.i.d. loss; numbers below are the
    mean over graphs of the median relative λ2 error at iteration 2000 (see
    ``benchmarks/ESTIMATORS.md``).

    Attributes:
        correction_period_steps: T, steps between snapshots (mean corrections); the
            Rayleigh read-out refreshes every T steps and lags T + W. T = 20…100 give
            the same loss floor; 50 is the default.
        flood_wait_steps: W, steps from a snapshot to its correction; must be at least
            the diameter in hops, under loss a few times it (retries), and < T.
            (T = 20, W = 10 measured the same as 50/25 on A10s; 25 leaves room for
            larger diameters.)
        resend_per_step: records of its table each robot re-sends per step, round-robin,
            on top of repeating its own record and relaying new ones once (0 = the pure
            field flood). With 0, relays lost on a link are never repaired: 0.85 % error
            at p = 0.2 with spikes to ~4 % when a flood misses robots; 1 already removes
            them on A10s, 2 is the default for margin. Each re-sent record costs packet
            bytes (4 floats + origin + epoch).
        gamma: fixed γ (must be ≥ λN); None chooses it decentrally (below). A large γ
            (the Octave study's 3K = 30) lowers the loss floor (0.006 % at p = 0.2) but
            converges slower (0.28 % at iteration 500 without loss, vs 0.015 %).
        gamma_degree_factor: decentralized γ = factor × max weighted degree known; 2 is
            safe for every graph (λN ≤ 2·d_max). 1.5 converges faster but roughly
            triples the loss floor (0.16 % vs 0.06 % at p = 0.2).
        readout: ``rayleigh`` (flooded Rayleigh quotient, default) or ``local``
            ((Lx)_i/x_i, tens of % under loss; wrong where the Fiedler entry is ~0).
        policy: what to do with a neighbour whose value did not arrive this step
            (``HOLD`` is better by a factor ~25: 0.06 % vs 1.5 % at p = 0.2).
        max_age_steps: oldest held value used under ``HOLD``; also how long a silent
            neighbour still counts in the robot's weighted degree (both policies) and
            how old a neighbour's snapshot value may be. 2 is too short (1.3 % at p=0.2).
        table_keep_epochs: records older than this many epochs are purged (a robot that
            left the swarm stops counting toward N after that).
        records_per_step: K, records a robot sends per step (own, then pending relays,
            then re-sends); None = no cap. Relays that do not fit stay pending for the
            next steps. The law program sets it to what fits its packet budget.
        settle_rel_tol: :meth:`PowerIteration.valid` needs the last two Rayleigh
            read-outs within this fraction of each other.
        fiedler_readout: ``snapshot`` (default): ``c·(x_i(s_e) − m)`` of the last
            correction, exactly mean-free but up to T + W steps old; ``current``: the
            running ``x_i`` rescaled by ``(1 − λ̂2/γ)^{-(t − s_e)}``, the entry *now* —
            but the rescaling also amplifies the mean that loss adds between
            corrections (by ~10³ over 75 steps at λ2/γ = 0.1), so under loss it is
            only usable with short periods (see benchmarks/closed_loop.py).
    """

    correction_period_steps: int = 50
    flood_wait_steps: int = 25
    resend_per_step: int = 2
    gamma: float | None = None
    gamma_degree_factor: float = 2.0
    readout: PowerReadout = PowerReadout.RAYLEIGH
    policy: MissingPolicy = MissingPolicy.HOLD
    max_age_steps: int = 20
    table_keep_epochs: int = 3
    records_per_step: int | None = None
    fiedler_readout: str = "snapshot"
    settle_rel_tol: float = 0.05

    def __post_init__(self) -> None:
        if self.correction_period_steps < 2:
            raise ValueError(
                f"correction_period_steps must be >= 2, got {self.correction_period_steps}"
            )
        if not 1 <= self.flood_wait_steps < self.correction_period_steps:
            raise ValueError(
                "flood_wait_steps must lie in [1, correction_period_steps), got "
                f"{self.flood_wait_steps} with period {self.correction_period_steps}"
            )
        if self.resend_per_step < 0:
            raise ValueError(f"resend_per_step must be >= 0, got {self.resend_per_step}")
        if self.gamma is not None and not self.gamma > 0:
            raise ValueError(f"gamma must be > 0, got {self.gamma}")
        if not self.gamma_degree_factor > 0:
            raise ValueError(f"gamma_degree_factor must be > 0, got {self.gamma_degree_factor}")
        if self.max_age_steps < 0:
            raise ValueError(f"max_age_steps must be >= 0, got {self.max_age_steps}")
        if self.records_per_step is not None and self.records_per_step < 1:
            raise ValueError(f"records_per_step must be >= 1, got {self.records_per_step}")
        if self.fiedler_readout not in ("current", "snapshot"):
            raise ValueError(
                f"fiedler_readout must be 'current' or 'snapshot', got {self.fiedler_readout!r}"
            )
        if self.table_keep_epochs < 1:
            raise ValueError(f"table_keep_epochs must be >= 1, got {self.table_keep_epochs}")
        object.__setattr__(self, "readout", PowerReadout(self.readout))
        object.__setattr__(self, "policy", MissingPolicy(self.policy))


#: Defaults for robots that move (the scenario's defaults): the snapshot Fiedler entries
#: u_c reads lag up to T + W steps, so T = 16, W = 10 (2.6 s at 10 Hz) instead of the
#: static-graph 50 / 25 (7.5 s, which lets Ghedini layout 3 split at 2 m/s). Measured in
#: the closed loop (benchmarks/closed_loop.py): T = 10…16 keep layouts 1, 3, 4 connected
#: at 10 % and 50 % loss over the 190-byte stack; 50 / 25 splits layout 3 at 10 %.
MOVING_SWARM_PARAMS = PowerIterationParams(correction_period_steps=16, flood_wait_steps=10)


@dataclass(frozen=True)
class FloodTable:
    """Each local robot's freshest flood record per origin.

    Attributes:
        receiver: (M,) local robot index owning the entry.
        origin: (M,) global id of the robot the record is about.
        epoch: (M,) the origin's epoch when the record was made.
        values: (M, RECORD_WIDTH) ``[x(s_e), x(s_{e−1}), (L x(s_{e−1})), degree]``.
        relay: (M,) whether the entry is new since the last step (to be relayed).

    Entries are sorted by ``(receiver, origin)``, one per pair.
    """

    receiver: NDArray[np.int64]
    origin: NDArray[np.int64]
    epoch: NDArray[np.int64]
    values: NDArray[np.float64]
    relay: NDArray[np.bool_]

    @classmethod
    def empty(cls) -> FloodTable:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z.copy(), z.copy(), np.zeros((0, RECORD_WIDTH)), np.zeros(0, bool))

    @property
    def size(self) -> int:
        return int(self.receiver.size)

    @property
    def key(self) -> NDArray[np.int64]:
        return (self.receiver << _SHIFT) | self.origin

    def take(self, index: NDArray[np.int64] | NDArray[np.bool_]) -> FloodTable:
        return FloodTable(
            self.receiver[index],
            self.origin[index],
            self.epoch[index],
            self.values[index],
            self.relay[index],
        )

    def merge(
        self,
        receiver: NDArray[np.int64],
        origin: NDArray[np.int64],
        epoch: NDArray[np.int64],
        values: NDArray[np.float64],
    ) -> FloodTable:
        """Keep incoming records strictly newer than the entry for their origin.

        Flags exactly the entries replaced or added as ``relay``; clears the others.
        Among several incoming copies of one ``(receiver, origin)`` the newest epoch
        wins, ties going to the first in input order.
        """
        table = replace(self, relay=np.zeros(self.size, dtype=bool))
        if receiver.size == 0:
            return table
        key_in = (receiver << _SHIFT) | origin
        key_tab = table.key
        pos = np.searchsorted(key_tab, key_in)
        pos_c = np.minimum(pos, max(table.size - 1, 0))
        exists = (pos < table.size) & (key_tab[pos_c] == key_in) if table.size else pos < 0
        old_epoch = np.where(exists, table.epoch[pos_c] if table.size else 0, -1)
        newer = epoch > np.where(exists, old_epoch, np.iinfo(np.int64).min)
        if not newer.any():
            return table
        idx = np.flatnonzero(newer)
        order = np.lexsort((idx, -epoch[idx], key_in[idx]))
        idx = idx[order]
        first = np.ones(idx.size, dtype=bool)
        first[1:] = key_in[idx[1:]] != key_in[idx[:-1]]
        idx = idx[first]
        upd = exists[idx]
        # Updates of known origins overwrite in place; new origins are inserted.
        epoch_t = table.epoch.copy()
        values_t = table.values.copy()
        relay_t = table.relay
        at = pos_c[idx[upd]]
        epoch_t[at] = epoch[idx[upd]]
        values_t[at] = values[idx[upd]]
        relay_t[at] = True
        ins = idx[~upd]
        if ins.size == 0:
            return FloodTable(table.receiver, table.origin, epoch_t, values_t, relay_t)
        all_key = np.concatenate([key_tab, key_in[ins]])
        order = np.argsort(all_key, kind="stable")
        return FloodTable(
            np.concatenate([table.receiver, receiver[ins]])[order],
            np.concatenate([table.origin, origin[ins]])[order],
            np.concatenate([epoch_t, epoch[ins]])[order],
            np.concatenate([values_t, values[ins]])[order],
            np.concatenate([relay_t, np.ones(ins.size, dtype=bool)])[order],
        )


@dataclass(frozen=True)
class PowerIterationState:
    """Per-robot state of :class:`PowerIteration`; every (n,) array has one row per local robot.

    Attributes:
        robot_id: (n,) global ids.
        step: (n,) iterations done.
        x: (n,) the robot's entry of the iterated vector.
        corrections: (n,) mean corrections applied (the coordinate system ``x`` is in).
        shift, scale: (n,) the last correction's map ``x ← scale·(x − shift)``.
        snapshot_step: (n,) step of the snapshot that last set the scale (‖x‖ ≈ 1 there).
        snap_x: (n,) the robot's value at its last snapshot step.
        snap_epoch: (n,) that snapshot's epoch (−1 before the first).
        gamma: (n,) γ used in the last step.
        degree: (n,) own weighted degree at the last step.
        lambda_local: (n,) last ``(Lx)_i / x_i``.
        lambda_table: (n,) last flooded Rayleigh quotient (NaN before the first).
        fiedler: (n,) ``c·(x_i(s_e) − m)`` of the last correction: the robot's entry of
            the unit-norm, mean-free snapshot vector (NaN before the first).
        table: the flood tables.
        cursor: (n,) round-robin position of the re-sends.
        incomplete: (n,) corrections made with fewer records than origins known
            (a diagnostic of flood misses).
        snapshot_missing: (n,) neighbour snapshot values that had not arrived when the
            robot formed ``(L x(s_e))_i`` (a diagnostic; that term is left out).
        rayleigh_step: (n,) step of the last complete Rayleigh read-out (−1: none).
        origins_at_correction: (n,) origins in the table at the last two corrections
            (columns: previous, last): a rising count means the flood is still arriving.
    """

    robot_id: NDArray[np.int64]
    step: NDArray[np.int64]
    x: NDArray[np.float64]
    corrections: NDArray[np.int64]
    shift: NDArray[np.float64]
    scale: NDArray[np.float64]
    snapshot_step: NDArray[np.int64]
    snap_x: NDArray[np.float64]
    snap_epoch: NDArray[np.int64]
    gamma: NDArray[np.float64]
    degree: NDArray[np.float64]
    lambda_local: NDArray[np.float64]
    lambda_table: NDArray[np.float64]
    fiedler: NDArray[np.float64]
    table: FloodTable
    cursor: NDArray[np.int64]
    incomplete: NDArray[np.int64]
    snapshot_missing: NDArray[np.int64]
    rayleigh_step: NDArray[np.int64]
    origins_at_correction: NDArray[np.int64]
    lambda_previous: NDArray[np.float64]

    @property
    def n_local(self) -> int:
        return int(self.robot_id.size)


def _group_bounds(receiver: NDArray[np.int64], n: int) -> tuple[NDArray, NDArray]:
    start = np.searchsorted(receiver, np.arange(n))
    count = np.bincount(receiver, minlength=n)
    return start, count


class PowerIteration:
    """Decentralized power iteration with flooded mean correction (see module docs)."""

    topic = "lambda"
    record_topic = "lflood"
    message_width = MSG_WIDTH
    record_width = RECORD_WIDTH

    def __init__(self, params: PowerIterationParams | None = None) -> None:
        self.params = params or PowerIterationParams()

    # -- protocol -------------------------------------------------------------------

    def init(self, robot_ids: NDArray[np.int64], rng: np.random.Generator) -> PowerIterationState:
        """Random start ``x_i ~ U(−1, 1)`` that depends only on (rng draw, robot id)."""
        ids = np.asarray(robot_ids, dtype=np.int64).ravel()
        if np.unique(ids).size != ids.size:
            raise ValueError("robot_ids must be unique")
        n = ids.size
        zeros = np.zeros(n)
        izeros = np.zeros(n, dtype=np.int64)
        return PowerIterationState(
            robot_id=ids,
            step=izeros.copy(),
            x=per_robot_uniform(ids, rng),
            corrections=izeros.copy(),
            shift=zeros.copy(),
            scale=np.ones(n),
            snapshot_step=izeros.copy(),
            snap_x=np.full(n, np.nan),
            snap_epoch=np.full(n, -1, dtype=np.int64),
            gamma=np.full(n, np.nan),
            degree=zeros.copy(),
            lambda_local=np.full(n, np.nan),
            lambda_table=np.full(n, np.nan),
            fiedler=np.full(n, np.nan),
            table=FloodTable.empty(),
            cursor=izeros.copy(),
            incomplete=izeros.copy(),
            snapshot_missing=izeros.copy(),
            rayleigh_step=np.full(n, -1, dtype=np.int64),
            origins_at_correction=np.zeros((n, 2), dtype=np.int64),
            lambda_previous=np.full(n, np.nan),
        )

    def outgoing(self, state: PowerIterationState) -> Broadcast:
        """Per robot ``[x, k, v̂, x(s_e), e]``; records: new ones plus round-robin re-sends."""
        values = np.stack(
            [
                state.x,
                state.corrections.astype(np.float64),
                self.fiedler_entry(state),
                state.snap_x,
                state.snap_epoch.astype(np.float64),
            ],
            axis=1,
        )
        rec = state.table.take(self._sent(state))
        records = FloodRecords(rec.receiver, rec.origin, rec.epoch, rec.values)
        return Broadcast(values, self.topic, records, self.record_topic)

    def with_record_budget(self, records_per_step: int) -> PowerIteration:
        """The same estimator sending at most ``records_per_step`` records per step."""
        return PowerIteration(replace(self.params, records_per_step=int(records_per_step)))

    def _sent(self, state: PowerIterationState) -> NDArray[np.bool_]:
        """(M,) table entries sent this step: own, then relays, then re-sends (≤ K each)."""
        n = state.n_local
        table = state.table
        # As in the field `floatcounter` traffic, every robot repeats its own latest
        # record every step; others' records go out once when new, plus re-sends.
        own = table.origin == state.robot_id[table.receiver]
        resent = np.zeros(table.size, dtype=bool)
        resend = self.params.resend_per_step
        if resend and table.size:
            start, count = _group_bounds(table.receiver, n)
            for j in range(resend):
                ok = count > j
                pos = start[ok] + (state.cursor[ok] + j) % count[ok]
                resent[pos] = True
        send = own | table.relay | resent
        cap = self.params.records_per_step
        if cap is None or not send.any():
            return send
        # Priority own < relay < re-send, then table order; keep the first K per robot.
        prio = np.where(own, 0, np.where(table.relay, 1, 2))
        cand = np.flatnonzero(send)
        order = cand[np.lexsort((cand, prio[cand], table.receiver[cand]))]
        rec = table.receiver[order]
        first = np.searchsorted(rec, rec, side="left")
        rank = np.arange(order.size) - first
        out = np.zeros(table.size, dtype=bool)
        out[order[rank < cap]] = True
        return out

    def step(
        self,
        state: PowerIterationState,
        neighbors: NeighborValues,
        records: FloodRecords,
    ) -> PowerIterationState:
        """One iteration: merge records, snapshot/correct on schedule, ``x ← x − (Lx)_i/γ``.

        ``neighbors`` should hold every neighbour the robot believes in (e.g. a cache view
        with ``HOLD``): entries up to ``max_age_steps`` old define the weighted degree and
        supply snapshot values; the missing-value policy is applied here to the values
        used by the iteration and the local read-out.
        """
        p = self.params
        n = state.n_local
        if neighbors.n_receivers != n:
            raise ValueError(f"neighbors are for {neighbors.n_receivers} robots, state has {n}")
        if neighbors.values.shape[1] != MSG_WIDTH:
            raise ValueError(
                f"power iteration messages have {MSG_WIDTH} floats, got {neighbors.values.shape[1]}"
            )
        if records.n_records and records.values.shape[1] != RECORD_WIDTH:
            raise ValueError(f"flood records must have {RECORD_WIDTH} floats")
        rec = neighbors.receiver
        period, wait = p.correction_period_steps, p.flood_wait_steps
        vals = neighbors.values

        # The neighbour table (values not too old) defines the weighted degree.
        known = neighbors.age <= p.max_age_steps
        degree = segment_sum(neighbors.weight * known, rec, n)

        k_own = state.corrections[rec]
        k_nb = np.rint(vals[:, MSG_CORRECTIONS]).astype(np.int64)
        x_nb = np.where(
            k_nb == k_own, vals[:, MSG_X], state.scale[rec] * (vals[:, MSG_X] - state.shift[rec])
        )
        use = usable_edges(neighbors, p.policy, p.max_age_steps) & known
        use &= (k_nb == k_own) | (k_nb == k_own - 1)
        w = neighbors.weight * use
        lx = segment_sum(w * (state.x[rec] - x_nb), rec, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_local = np.where(state.x != 0, lx / state.x, state.lambda_local)

        # Relays the record cap held back last step stay pending.
        table = state.table
        pending = replace(table, relay=table.relay & ~self._sent(state))
        if records.n_records:
            if records.receiver.min() < 0 or records.receiver.max() >= n:
                raise ValueError(f"record receivers must lie in [0, {n})")
            keep = records.origin != state.robot_id[records.receiver]
            table = table.merge(
                records.receiver[keep],
                records.origin[keep],
                records.epoch[keep],
                records.values[keep],
            )
        else:
            table = replace(table, relay=np.zeros(table.size, dtype=bool))
        table = replace(table, relay=table.relay | _carry_flags(pending, table))

        step = state.step
        epoch_now = step // period
        snap = step % period == 0
        snap_x, snap_epoch, missing = state.snap_x, state.snap_epoch, state.snapshot_missing
        if snap.any():
            # Exact (L x(s_{e−1}))_i from the snapshot values neighbours repeat every step.
            prev = epoch_now - 1
            have = known & (np.rint(vals[:, MSG_SNAP_EPOCH]).astype(np.int64) == prev[rec])
            diff = np.where(have, state.snap_x[rec] - vals[:, MSG_SNAP_X], 0.0)
            prev_lx = segment_sum(neighbors.weight * have * diff, rec, n)
            valid_prev = state.snap_epoch == prev
            lacking = np.bincount(rec, weights=known & ~have, minlength=n).astype(np.int64)
            own = np.flatnonzero(snap)
            own_vals = np.stack(
                [
                    state.x[own],
                    np.where(valid_prev[own], state.snap_x[own], np.nan),
                    np.where(valid_prev[own], prev_lx[own], np.nan),
                    degree[own],
                ],
                axis=1,
            )
            table = _insert_own(table, own, state.robot_id[own], epoch_now[own], own_vals)
            snap_x = np.where(snap, state.x, snap_x)
            snap_epoch = np.where(snap, epoch_now, snap_epoch)
            missing = missing + np.where(snap & valid_prev, lacking, 0)

        stale = table.epoch < epoch_now[table.receiver] - p.table_keep_epochs
        if stale.any():
            table = table.take(~stale)

        if p.gamma is not None:
            gamma = np.full(n, float(p.gamma))
        else:
            table_dmax = _segment_max(table.values[:, RECORD_DEGREE], table.receiver, n)
            gamma = p.gamma_degree_factor * np.maximum(np.maximum(degree, table_dmax), 1e-12)
        x_new = state.x - lx / gamma

        corrections, shift, scale = state.corrections, state.shift, state.scale
        snapshot_step, lam_table = state.snapshot_step, state.lambda_table
        incomplete, fiedler = state.incomplete, state.fiedler
        rayleigh_step = state.rayleigh_step
        origins_at = state.origins_at_correction
        lambda_previous = state.lambda_previous
        correct = (step % period == wait) & (step >= wait)
        if correct.any():
            tr = table.receiver
            in_epoch = table.epoch == ((step - wait) // period)[tr]
            cnt = np.bincount(tr, weights=in_epoch, minlength=n)
            mean, sdev, _ = _centred_sums(table.values[:, RECORD_X], None, in_epoch, tr, n)
            ok = correct & (cnt >= 2) & (sdev > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                c = np.where(ok, 1.0 / np.sqrt(sdev), 1.0)
            x_new = np.where(ok, c * (x_new - mean), x_new)
            corrections = corrections + ok
            shift = np.where(ok, mean, shift)
            scale = np.where(ok, c, scale)
            snapshot_step = np.where(ok, step - wait, snapshot_step)
            fiedler = np.where(ok, c * (snap_x - mean), fiedler)
            incomplete = incomplete + (ok & (cnt < np.bincount(tr, minlength=n)))
            # Rayleigh quotient of the previous snapshot, from the same records.
            prev_ok = in_epoch & np.isfinite(table.values[:, RECORD_PREV_X])
            _, pdev, plx = _centred_sums(
                table.values[:, RECORD_PREV_X], table.values[:, RECORD_PREV_LX], prev_ok, tr, n
            )
            pcnt = np.bincount(tr, weights=prev_ok, minlength=n)
            # A sum that lacks some robots' terms is not a Rayleigh quotient: keep the
            # previous value when the epoch's table is incomplete.
            rq_ok = correct & (pcnt >= 2) & (pdev > 0) & (cnt >= np.bincount(tr, minlength=n))
            lambda_previous = np.where(rq_ok, lam_table, lambda_previous)
            with np.errstate(divide="ignore", invalid="ignore"):
                lam_table = np.where(rq_ok, plx / pdev, lam_table)
            rayleigh_step = np.where(rq_ok, step, rayleigh_step)
            known_now = np.bincount(tr, minlength=n).astype(np.int64)
            origins_at = np.where(
                correct[:, None], np.column_stack([origins_at[:, 1], known_now]), origins_at
            )

        return PowerIterationState(
            robot_id=state.robot_id,
            step=step + 1,
            x=x_new,
            corrections=corrections,
            shift=shift,
            scale=scale,
            snapshot_step=snapshot_step,
            snap_x=snap_x,
            snap_epoch=snap_epoch,
            gamma=gamma,
            degree=degree,
            lambda_local=lam_local,
            lambda_table=lam_table,
            fiedler=fiedler,
            table=table,
            cursor=state.cursor + p.resend_per_step,
            incomplete=incomplete,
            snapshot_missing=missing,
            rayleigh_step=rayleigh_step,
            origins_at_correction=origins_at,
            lambda_previous=lambda_previous,
        )

    def lambda2(self, state: PowerIterationState) -> NDArray[np.float64]:
        """(n,) λ̂2 per robot with the configured read-out."""
        if self.params.readout is PowerReadout.LOCAL:
            return self.lambda2_local(state)
        return self.lambda2_rayleigh(state)

    def lambda2_local(self, state: PowerIterationState) -> NDArray[np.float64]:
        """(n,) ``(Lx)_i / x_i`` of the last step."""
        return state.lambda_local.copy()

    def lambda2_rayleigh(self, state: PowerIterationState) -> NDArray[np.float64]:
        """(n,) flooded Rayleigh quotient; the local read-out until the first one exists."""
        return np.where(np.isfinite(state.lambda_table), state.lambda_table, state.lambda_local)

    def fiedler_entry(self, state: PowerIterationState) -> NDArray[np.float64]:
        """(n,) unit-norm Fiedler entry estimate (sign arbitrary, common to the swarm).

        The robot's entry ``c·(x_i(s_e) − m)`` of the last corrected snapshot: mean-free
        and normalised with the flooded ``m`` and ``c``, so it is consistent across robots
        even when loss lets the mean of the running ``x`` grow between corrections. It
        lags by up to T + W steps. Before the first correction: the raw ``x_i``.
        """
        if self.params.fiedler_readout == "snapshot":
            return np.where(np.isfinite(state.fiedler), state.fiedler, state.x)
        # Current entry: x decays by (1 − λ2/γ) per step since the corrected snapshot.
        lam = self.lambda2_rayleigh(state)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            rate = np.clip(1.0 - lam / state.gamma, 1e-3, 1.0)
            growth = rate ** -(state.step - state.snapshot_step).astype(np.float64)
        cur = state.x * growth
        ok = np.isfinite(state.fiedler) & np.isfinite(cur)
        return np.where(ok, cur, np.where(np.isfinite(state.fiedler), state.fiedler, state.x))

    def valid(self, state: PowerIterationState) -> NDArray[np.bool_]:
        """(n,) the robot's read-out is usable: a complete Rayleigh quotient > 0 from one
        of the last two corrections, with the origin count unchanged between them (a
        rising count means the flood has not reached everyone yet) and within
        ``settle_rel_tol`` of the previous read-out."""
        p = self.params
        fresh = (state.rayleigh_step >= 0) & (
            state.step - state.rayleigh_step <= 2 * p.correction_period_steps
        )
        steady = state.origins_at_correction[:, 0] == state.origins_at_correction[:, 1]
        lam = state.lambda_table
        # The read-out has settled: the iterate is near the Fiedler vector (an early,
        # unconverged iterate gives a Rayleigh quotient that still moves epoch to epoch).
        with np.errstate(invalid="ignore"):
            steady &= np.abs(lam - state.lambda_previous) <= p.settle_rel_tol * np.abs(lam)
        return (
            fresh & steady & np.isfinite(lam) & (lam > 0) & (state.origins_at_correction[:, 1] >= 2)
        )

    def neighbor_fiedler(self, neighbors: NeighborValues) -> NDArray[np.float64]:
        """(E,) each neighbour's own Fiedler entry estimate, as it broadcast it."""
        return neighbors.values[:, MSG_FIEDLER].copy()

    # -- diagnostics ------------------------------------------------------------------

    def n_robots_estimate(self, state: PowerIterationState) -> NDArray[np.int64]:
        """(n,) origins in each robot's flood table (itself included): its estimate of N."""
        return np.bincount(state.table.receiver, minlength=state.n_local).astype(np.int64)


def _centred_sums(
    x: NDArray[np.float64],
    y: NDArray[np.float64] | None,
    mask: NDArray[np.bool_],
    group: NDArray[np.int64],
    n: int,
) -> tuple[NDArray, NDArray, NDArray]:
    """Per group over ``mask``: mean of x, Σ(x − mean)², Σ(x − mean)·y (two-pass)."""
    cnt = np.bincount(group, weights=mask, minlength=n)
    xm = np.where(mask, x, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = np.where(cnt > 0, np.bincount(group, weights=xm, minlength=n) / cnt, 0.0)
    dev = np.where(mask, x - mean[group], 0.0)
    sdev = np.bincount(group, weights=dev * dev, minlength=n)
    sxy = (
        np.zeros(n)
        if y is None
        else np.bincount(group, weights=dev * np.where(mask, y, 0.0), minlength=n)
    )
    return mean, sdev, sxy


def _segment_max(values: NDArray[np.float64], receiver: NDArray[np.int64], n: int) -> NDArray:
    """Max per receiver of values sorted by receiver (0 where a receiver has none)."""
    out = np.zeros(n)
    if values.size:
        start, count = _group_bounds(receiver, n)
        has = count > 0
        out[has] = np.maximum.reduceat(values, start[has])
    return out


def _insert_own(
    table: FloodTable,
    local: NDArray[np.int64],
    robot_id: NDArray[np.int64],
    epoch: NDArray[np.int64],
    values: NDArray[np.float64],
) -> FloodTable:
    """Put each robot's own fresh snapshot in its table (flagged for sending)."""
    merged = table.merge(local, robot_id, epoch, values)
    # merge() clears the flags it did not set; keep this step's relays as well.
    return replace(merged, relay=merged.relay | _carry_flags(table, merged))


def _carry_flags(old: FloodTable, new: FloodTable) -> NDArray[np.bool_]:
    out = np.zeros(new.size, dtype=bool)
    if old.size == 0 or not old.relay.any():
        return out
    out[np.searchsorted(new.key, old.key[old.relay])] = True
    return out
