"""The field study's traffic emulation (MIST Lab ``MessagePassing``/``discomp.bzz``, SPEC §9).

Written once as a batched step over per-receiver inbox arrays: the same code steps one
robot (``n_local = 1``) or a whole swarm. Per step and robot, in the script's order:

1. listeners fire on this step's deliveries: every ``<k>floatcounter`` message is logged
   (``alg``) and relayed when it is newer than the last counter known from ``k``
   (max-flood); every ``<k>secondhop`` message is logged (``rob``) and never relayed;
2. ``tel``: ``id,counter,lat,lon`` with the counter *before* its increment;
3. ``alg``: ``counter += 1`` and broadcast ``<id>floatcounter`` with it;
4. ``rob``: broadcast ``<id>secondhop`` with ``",,<rid>,…"`` of the neighbour table;
5. ``lej``: log the neighbour table (ids, distances, azimuths);

plus the background traffic that competes for the same packet: a virtual-stigmergy write
every ``stigmergy_every_steps`` and a swarm-membership message every
``membership_every_steps``. Relays are queued before the step's own broadcasts, as in Buzz
(listeners run while incoming messages are processed).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from swarmlink.radio import codec
from swarmlink.runtime.messages import SUFFIX, MessageBatch, MessageKind

__all__ = ["FieldTraffic", "FieldTrafficParams", "FieldTrafficState", "LogLines"]


@dataclass(frozen=True)
class FieldTrafficParams:
    """Which parts of the emulation run, and the background traffic (sizes in bytes)."""

    alg: bool = True
    rob: bool = True
    lej: bool = True
    tel: bool = True
    stigmergy_every_steps: int = 5
    stigmergy_bytes: int = 24
    membership_every_steps: int = 10
    membership_bytes: int = 12


@dataclass(frozen=True)
class FieldTrafficState:
    """Per local robot: its counter and the last counter known from every origin.

    Attributes:
        ids: (n,) global ids of the local robots.
        counter: (n,) float counter (the robot's clock; starts at 0 when it enters the
            experiment state).
        known: (n, n_ids) last counter known per origin (column = index in ``all_ids``),
            −1 where nothing was heard.
        all_ids: (n_ids,) every robot id of the experiment, sorted.
        started: (n,) whether the robot is in the experiment state.
    """

    ids: NDArray[np.int64]
    counter: NDArray[np.float64]
    known: NDArray[np.float64]
    all_ids: NDArray[np.int64]
    started: NDArray[np.bool_]


@dataclass(frozen=True)
class LogLines:
    """This step's log records, columnar (the writer formats them).

    ``alg``: (receiver, origin, value); ``rob``: (receiver, sender, own counter, message
    index into ``rob_values``); ``tel``: (robot, counter); ``lej``: robots that logged.
    """

    alg_receiver: NDArray[np.int64]
    alg_origin: NDArray[np.int64]
    alg_value: NDArray[np.float64]
    rob_receiver: NDArray[np.int64]
    rob_sender: NDArray[np.int64]
    rob_counter: NDArray[np.float64]
    rob_ids: list[NDArray[np.int64]]
    tel_robot: NDArray[np.int64]
    tel_counter: NDArray[np.float64]
    lej_robot: NDArray[np.int64]


def floatcounter_sizes(origin: NDArray[np.int64]) -> NDArray[np.int64]:
    """Bytes of ``<origin>floatcounter`` broadcasts (27 for two-digit ids)."""
    suffix = SUFFIX[MessageKind.FLOATCOUNTER]
    return codec.float_message_size(codec.id_topic_nbytes(origin, suffix))


def secondhop_sizes(origin: NDArray[np.int64], n_chars: NDArray[np.int64]) -> NDArray[np.int64]:
    """Bytes of ``<origin>secondhop`` broadcasts whose string value has ``n_chars``."""
    topic = codec.id_topic_nbytes(origin, SUFFIX[MessageKind.SECONDHOP])
    return codec.string_message_size(topic, n_chars)


class FieldTraffic:
    """Batched step of the field traffic emulation (see the module docstring)."""

    def __init__(self, params: FieldTrafficParams | None = None) -> None:
        self.params = params or FieldTrafficParams()

    def init(self, ids: NDArray[np.int64], all_ids: NDArray[np.int64]) -> FieldTrafficState:
        ids = np.asarray(ids, dtype=np.int64)
        all_sorted = np.sort(np.asarray(all_ids, dtype=np.int64))
        return FieldTrafficState(
            ids=ids,
            counter=np.zeros(ids.size),
            known=np.full((ids.size, all_sorted.size), -1.0),
            all_ids=all_sorted,
            started=np.zeros(ids.size, dtype=bool),
        )

    def step(
        self,
        state: FieldTrafficState,
        inbox_receiver: NDArray[np.int64],
        inbox: MessageBatch,
        table_receiver: NDArray[np.int64],
        table_ids: NDArray[np.int64],
        started: NDArray[np.bool_],
        step_index: int,
    ) -> tuple[FieldTrafficState, MessageBatch, LogLines]:
        """One loop of every local robot.

        Args:
            inbox_receiver: (M,) local receiver of each delivered message, in arrival order.
            inbox: the delivered messages (``sender`` = immediate sender's local index).
            table_receiver, table_ids: the neighbour table as (receiver, neighbour id)
                rows grouped by receiver.
            started: (n,) robots in the experiment state this step (others do nothing).
            step_index: global step (for the background-traffic schedule).
        Returns:
            New state, the messages to enqueue (relays first), and this step's log records.
        """
        p = self.params
        n = state.ids.size
        active_rx = started[inbox_receiver] if inbox.count else np.zeros(0, bool)

        # 1. listeners. alg: log everything, relay strictly newer counters (running max).
        is_fc = (inbox.kind == MessageKind.FLOATCOUNTER) & active_rx
        is_own = inbox.origin == state.ids[inbox_receiver] if inbox.count else is_fc
        fc = np.flatnonzero(is_fc & ~is_own)
        fc_rx, fc_origin, fc_val = inbox_receiver[fc], inbox.origin[fc], inbox.values[fc, 0]
        col = np.searchsorted(state.all_ids, fc_origin)
        known = state.known.copy()
        relay_mask = np.zeros(fc.size, dtype=bool)
        if fc.size:
            group = fc_rx * state.all_ids.size + col
            order = np.lexsort((np.arange(fc.size), group))  # stable by arrival within group
            g, v = group[order], fc_val[order]
            base = known[fc_rx[order], col[order]]
            starts = np.r_[True, g[1:] != g[:-1]]
            group_rank = np.cumsum(starts) - 1
            # Running max within each group: offset groups so one accumulate suffices.
            span = float(max(v.max(), base.max()) + 2.0)
            shifted = np.maximum(v, base) + group_rank * span
            running = np.maximum.accumulate(shifted) - group_rank * span
            prev = np.where(starts, base, np.r_[base[:1], running[:-1]])
            relay_sorted = v > prev
            relay_mask[order] = relay_sorted
            last = np.r_[g[1:] != g[:-1], True]
            known[fc_rx[order][last], col[order][last]] = running[last]
        relays = np.flatnonzero(relay_mask) if p.alg else np.zeros(0, np.int64)
        relay_batch = MessageBatch.build(
            sender=fc_rx[relays],
            kind=MessageKind.FLOATCOUNTER,
            origin=fc_origin[relays],
            values=fc_val[relays, None],
            size=floatcounter_sizes(fc_origin[relays]),
        )

        is_sh = np.flatnonzero((inbox.kind == MessageKind.SECONDHOP) & active_rx)
        rob_ids = [
            inbox.values[m, : inbox.n_values[m]].astype(np.int64) for m in is_sh
        ]  # small swarms only: the field traffic is a 3-robot experiment

        # 2. tel, before the increment.
        counter = state.counter.copy()
        tel_robot = np.flatnonzero(started) if p.tel else np.zeros(0, np.int64)
        tel_counter = counter[tel_robot]

        # 3. alg: increment and broadcast own counter.
        counter[started] += 1.0
        out = [relay_batch]
        me = np.flatnonzero(started)
        if p.alg:
            out.append(
                MessageBatch.build(
                    sender=me,
                    kind=MessageKind.FLOATCOUNTER,
                    origin=state.ids[me],
                    values=counter[me, None],
                    size=floatcounter_sizes(state.ids[me]),
                )
            )
        # 4. rob: own neighbour list.
        if p.rob and me.size:
            counts = np.bincount(table_receiver, minlength=n)
            digit_sum = np.bincount(
                table_receiver, weights=codec.decimal_digits(table_ids), minlength=n
            ).astype(np.int64)
            values = np.full((me.size, counts[me].max(initial=0)), np.nan)
            for row, robot in enumerate(me):
                ids_here = table_ids[table_receiver == robot]
                values[row, : ids_here.size] = ids_here
            out.append(
                MessageBatch.build(
                    sender=me,
                    kind=MessageKind.SECONDHOP,
                    origin=state.ids[me],
                    values=values if values.shape[1] else np.zeros((me.size, 0)),
                    size=secondhop_sizes(
                        state.ids[me], codec.neighbor_list_nchars(counts[me], digit_sum[me])
                    ),
                    n_values=counts[me],
                )
            )
        # Background traffic competing for the same packet.
        for every, nbytes, kind in (
            (p.stigmergy_every_steps, p.stigmergy_bytes, MessageKind.STIGMERGY),
            (p.membership_every_steps, p.membership_bytes, MessageKind.MEMBERSHIP),
        ):
            if every > 0 and step_index % every == 0 and me.size:
                out.append(
                    MessageBatch.build(
                        sender=me,
                        kind=kind,
                        origin=state.ids[me],
                        values=np.zeros((me.size, 0)),
                        size=np.full(me.size, nbytes),
                    )
                )
        lines = LogLines(
            alg_receiver=fc_rx if p.alg else fc_rx[:0],
            alg_origin=fc_origin if p.alg else fc_origin[:0],
            alg_value=fc_val if p.alg else fc_val[:0],
            rob_receiver=inbox_receiver[is_sh] if p.rob else is_sh[:0],
            rob_sender=inbox.sender[is_sh] if p.rob else is_sh[:0],
            rob_counter=state.counter[inbox_receiver[is_sh]] if p.rob else np.zeros(0),
            rob_ids=rob_ids if p.rob else [],
            tel_robot=tel_robot,
            tel_counter=tel_counter,
            lej_robot=me if p.lej else me[:0],
        )
        new_state = replace(state, counter=counter, known=known, started=started.copy())
        return new_state, MessageBatch.concat(out), lines
