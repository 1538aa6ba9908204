"""Per-robot outbound message queues and packet building (SPEC §8 packet budget/framing).

Model (units: bytes, steps, seconds):

* Each robot has an outbound FIFO of serialized messages (Buzz's out-message queue).
  Messages may carry a *priority class* (0 = first; Buzz orders broadcast < swarm list <
  vstig put < vstig query < join < leave); within a class the order is strict FIFO. With
  the default priority 0 for everything the queue is one strict FIFO.
* Each step a robot sends at most one packet. Its Buzz buffer is capped at
  ``payload_budget_bytes`` (Buzz/ROSBuzz ``MAX_MSG_SIZE``, 190 in the field), which
  *includes* the 4-byte buffer header (``buffer_header_bytes``); each message costs its
  serialized size + 2 (``message_overhead_bytes``, its length prefix). Both default to the
  codec's ``BUFFER_HEADER_BYTES`` and ``MESSAGE_LENGTH_BYTES``. The packet takes the
  **longest prefix** of the queue that fits and stops at the first message that does not
  (as Buzz does; it never skips past it to a smaller one). The rest waits for later
  steps, so backlog and queueing delay grow when the offered load exceeds the budget.
* A message that could never fit (size + 2 + 4 > budget) is **rejected at enqueue** and
  counted (``rejected_oversize``); it never blocks the queue (ROSBuzz's oversized message
  blocks the FIFO forever — a bug this model does not copy).
* Optional queue bound ``max_queue_messages``: drop-tail (new arrivals beyond the bound
  are dropped and counted in ``dropped_queue_full``).
* Framing (XbeeMav): frame = packet header (send time, lat/lon/alt doubles, sender id;
  ``packet_header_bytes``, default ``codec.PACKET_HEADER_BYTES`` = 40) + Buzz buffer.
  XbeeMav sends it as one XBee frame only when ``frame_bytes < max_frame_bytes`` (250).
  ``frame_policy="clamp"`` (default) shrinks the usable budget so every packet is one
  frame (a no-op at 190: 230 < 250);
  ``"fragment"`` keeps the budget and splits larger packets into
  ``ceil(frame_bytes / (max_frame_bytes − 1))`` frames.
* Pacing: XbeeMav sleeps 100 ms after each frame. A robot may send only when
  ``now_s ≥ next_send_time_s``; after sending ``k`` frames ``next_send_time_s = now_s +
  k · min_frame_interval_s``. A step that is too soon sends nothing (the queue waits) and
  is counted in ``sends_skipped_pacing``. With a 10 Hz loop that is one frame per step.
* Buzz sends a packet every step even with an empty queue (its header carries the
  position the neighbour table is built from): ``send_empty_packets=True``.

All robots' queues live in flat arrays sorted by (owner, priority, enqueue sequence), so
``enqueue`` and ``pack`` are O(queued + new) numpy work with no per-robot Python loop; a
single-robot process uses the same code with ``n_robots=1``. ``ref`` is an opaque int64
the caller uses to find each message's payload.

Counters (per robot, cumulative) satisfy
``enqueued = sent + rejected_oversize + dropped_queue_full + queued``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.radio import codec

__all__ = [
    "DeliveredMessages",
    "EnqueueResult",
    "PackResult",
    "StackConfig",
    "StackCounters",
    "StackState",
    "deliver_messages",
    "enqueue",
    "init_stack",
    "message_rows",
    "pack",
]

_OWNER_BITS = 20
_PRIORITY_BITS = 4
_SEQ_BITS = 39
_MAX_ROBOTS = 1 << _OWNER_BITS
_MAX_PRIORITY = (1 << _PRIORITY_BITS) - 1
_MAX_SEQ = 1 << _SEQ_BITS
_PACING_TOLERANCE_S = 1e-9
_FRAME_POLICIES = ("clamp", "fragment")


@dataclass(frozen=True)
class StackConfig:
    """Static parameters of the packet stack (bytes and seconds).

    Attributes:
        payload_budget_bytes: Buzz buffer cap per packet, 4-byte header included
            (``MAX_MSG_SIZE``; 190 at the field campaign, 250 elsewhere).
        max_queue_messages: per-robot queue bound (drop-tail), or None for unbounded
            (Buzz: unbounded).
        packet_header_bytes: bytes before the Buzz buffer in each packet (the frame
            header: sender, number, CRC, time, position).
        max_frame_bytes: XbeeMav sends a packet as one frame only when it is shorter than
            this; None disables the frame check.
        frame_policy: ``"clamp"`` (budget reduced so each packet is one frame) or
            ``"fragment"`` (larger packets become several frames).
        min_frame_interval_s: minimum time between frames (XbeeMav: 0.1 s); 0 disables
            pacing.
        send_empty_packets: send a header-only packet when the queue is empty (Buzz does).
        buffer_header_bytes: header inside the Buzz buffer (length + count), charged once
            per packet and counted in ``payload_budget_bytes``.
        message_overhead_bytes: bytes each message costs on top of its serialized size
            (its length prefix).
    """

    payload_budget_bytes: int = 190
    max_queue_messages: int | None = None
    packet_header_bytes: int = codec.PACKET_HEADER_BYTES
    max_frame_bytes: int | None = 250
    frame_policy: str = "clamp"
    min_frame_interval_s: float = 0.1
    send_empty_packets: bool = True
    buffer_header_bytes: int = codec.BUFFER_HEADER_BYTES
    message_overhead_bytes: int = codec.MESSAGE_LENGTH_BYTES

    def __post_init__(self) -> None:
        if self.buffer_header_bytes < 0 or self.message_overhead_bytes < 0:
            raise ValueError("buffer_header_bytes and message_overhead_bytes must be >= 0")
        smallest = self.smallest_packet_bytes
        if self.payload_budget_bytes < smallest:
            raise ValueError(
                f"payload_budget_bytes must be >= {smallest} (buffer header + one message), "
                f"got {self.payload_budget_bytes}"
            )
        if self.max_queue_messages is not None and self.max_queue_messages < 1:
            raise ValueError(f"max_queue_messages must be >= 1, got {self.max_queue_messages}")
        if self.packet_header_bytes < 0:
            raise ValueError("packet_header_bytes must be >= 0")
        if self.frame_policy not in _FRAME_POLICIES:
            raise ValueError(f"frame_policy must be one of {_FRAME_POLICIES}")
        if self.max_frame_bytes is not None:
            if self.max_frame_bytes < 2:
                raise ValueError("max_frame_bytes must be >= 2")
            if self.frame_policy == "clamp" and self.effective_budget_bytes < smallest:
                raise ValueError(
                    f"max_frame_bytes={self.max_frame_bytes} leaves no room for a message "
                    f"after the {self.packet_header_bytes}-byte packet header"
                )
        if not np.isfinite(self.min_frame_interval_s) or self.min_frame_interval_s < 0:
            raise ValueError("min_frame_interval_s must be finite and >= 0")

    @property
    def smallest_packet_bytes(self) -> int:
        """Buffer bytes of a packet carrying one 1-byte message (the least a budget needs)."""
        return self.buffer_header_bytes + self.message_overhead_bytes + 1

    @property
    def effective_budget_bytes(self) -> int:
        """Usable Buzz buffer bytes per packet (the frame clamp applied)."""
        if self.max_frame_bytes is None or self.frame_policy == "fragment":
            return self.payload_budget_bytes
        one_frame = self.max_frame_bytes - 1 - self.packet_header_bytes
        return min(self.payload_budget_bytes, one_frame)

    @property
    def max_message_bytes(self) -> int:
        """Largest serialized message that can ever be sent (bigger ones are rejected)."""
        return self.effective_budget_bytes - self.buffer_header_bytes - self.message_overhead_bytes

    def frames_for(self, frame_bytes: ArrayLike) -> NDArray[np.int64]:
        """Frames needed to send packets of ``frame_bytes`` (1 unless fragmenting)."""
        fb = np.asarray(frame_bytes, dtype=np.int64)
        if self.max_frame_bytes is None:
            return np.ones(fb.shape, dtype=np.int64)
        per_frame = self.max_frame_bytes - 1
        return np.where(fb < self.max_frame_bytes, 1, -(-fb // per_frame)).astype(np.int64)


@dataclass(frozen=True)
class StackCounters:
    """Cumulative per-robot counts, each (N,) int64."""

    enqueued: NDArray[np.int64]
    sent: NDArray[np.int64]
    rejected_oversize: NDArray[np.int64]
    dropped_queue_full: NDArray[np.int64]
    packets_sent: NDArray[np.int64]
    frames_sent: NDArray[np.int64]
    frame_bytes_sent: NDArray[np.int64]
    message_bytes_sent: NDArray[np.int64]
    sends_skipped_pacing: NDArray[np.int64]

    @classmethod
    def zeros(cls, n_robots: int) -> StackCounters:
        return cls(*(np.zeros(n_robots, dtype=np.int64) for _ in range(9)))


@dataclass(frozen=True)
class StackState:
    """All robots' outbound queues (flat arrays sorted by owner, priority, sequence).

    Attributes:
        config: the :class:`StackConfig`.
        n_robots: number of local robots N (owners are local indices ``0..N-1``).
        sort_key: (M,) int64 packed (owner, priority, seq), strictly increasing.
        owner, priority, seq, size_bytes, ref, enqueue_step: (M,) int64 per queued
            message; ``size_bytes`` is the serialized message size (without the 2-byte
            length prefix).
        next_seq: sequence number the next accepted message gets.
        next_send_time_s: (N,) earliest time each robot may send its next frame.
        counters: cumulative :class:`StackCounters`.
    """

    config: StackConfig
    n_robots: int
    sort_key: NDArray[np.int64]
    owner: NDArray[np.int64]
    priority: NDArray[np.int64]
    seq: NDArray[np.int64]
    size_bytes: NDArray[np.int64]
    ref: NDArray[np.int64]
    enqueue_step: NDArray[np.int64]
    next_seq: int
    next_send_time_s: NDArray[np.float64]
    counters: StackCounters

    @property
    def n_queued(self) -> int:
        return int(self.owner.size)

    def queue_length(self) -> NDArray[np.int64]:
        """(N,) messages waiting per robot."""
        return np.bincount(self.owner, minlength=self.n_robots).astype(np.int64)

    def queue_bytes(self) -> NDArray[np.int64]:
        """(N,) serialized bytes waiting per robot (length prefixes excluded)."""
        return np.bincount(self.owner, weights=self.size_bytes, minlength=self.n_robots).astype(
            np.int64
        )


_QUEUE_FIELDS = ("sort_key", "owner", "priority", "seq", "size_bytes", "ref", "enqueue_step")


def init_stack(n_robots: int, config: StackConfig | None = None) -> StackState:
    """Empty queues for ``n_robots`` robots."""
    n_robots = int(n_robots)
    if not 1 <= n_robots <= _MAX_ROBOTS:
        raise ValueError(f"n_robots must lie in [1, {_MAX_ROBOTS}], got {n_robots}")
    z = np.zeros(0, dtype=np.int64)
    return StackState(
        config=config or StackConfig(),
        n_robots=n_robots,
        sort_key=z,
        owner=z,
        priority=z,
        seq=z,
        size_bytes=z,
        ref=z,
        enqueue_step=z,
        next_seq=0,
        next_send_time_s=np.full(n_robots, -np.inf),
        counters=StackCounters.zeros(n_robots),
    )


@dataclass(frozen=True)
class EnqueueResult:
    """Fate of each offered message, (n,) bool arrays aligned with the input."""

    accepted: NDArray[np.bool_]
    rejected_oversize: NDArray[np.bool_]
    dropped_queue_full: NDArray[np.bool_]


def _int_array(name: str, values: ArrayLike, n: int | None = None) -> NDArray[np.int64]:
    arr = np.asarray(values)
    if arr.size and arr.dtype.kind not in "iu":
        raise TypeError(f"{name} must be integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if n is not None:
        arr = np.broadcast_to(arr, (n,))
    elif arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    return arr


def _rank_within_owner(owner: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Stable order by owner and each element's rank among its owner's (input order)."""
    order = np.argsort(owner, kind="stable")
    srt = owner[order]
    is_start = np.ones(srt.size, dtype=bool)
    is_start[1:] = srt[1:] != srt[:-1]
    start_idx = np.maximum.accumulate(np.where(is_start, np.arange(srt.size), 0))
    rank = np.empty(srt.size, dtype=np.int64)
    rank[order] = np.arange(srt.size) - start_idx
    return order, rank


def enqueue(
    state: StackState,
    owner: ArrayLike,
    size_bytes: ArrayLike,
    ref: ArrayLike,
    *,
    step: int = 0,
    priority: ArrayLike = 0,
) -> tuple[StackState, EnqueueResult]:
    """Append messages to their owners' queues (input order = FIFO order per owner).

    Args:
        owner: (n,) local robot index that will send each message.
        size_bytes: (n,) serialized message size in bytes (≥ 1), e.g. from
            :func:`swarmlink.radio.codec.message_size` or the vectorized size helpers.
        ref: (n,) opaque int64 handle returned by :func:`pack` when the message is sent.
        step: the current loop step (queueing delay is measured from it).
        priority: scalar or (n,) priority class 0..15 (0 is sent first).

    Returns:
        The new state and which messages were accepted, rejected as oversized (they can
        never fit a packet) or dropped because the owner's queue was full.
    """
    own = _int_array("owner", owner)
    n = own.size
    size = _int_array("size_bytes", size_bytes)
    refs = _int_array("ref", ref)
    if size.shape != (n,) or refs.shape != (n,):
        raise ValueError("owner, size_bytes and ref must have the same length")
    prio = _int_array("priority", priority, n)
    if np.ndim(priority) == 0:
        prio_arg = int(prio[0]) if n else 0
    else:
        prio_arg = prio
    step = int(step)
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    big_n = state.n_robots
    if n and (own.min() < 0 or own.max() >= big_n):
        raise ValueError(f"owner must lie in [0, {big_n})")
    if n and size.min() < 1:
        raise ValueError("size_bytes must be >= 1")
    if n and (prio.min() < 0 or prio.max() > _MAX_PRIORITY):
        raise ValueError(f"priority must lie in [0, {_MAX_PRIORITY}]")

    return _enqueue_checked(state, own, size, refs, prio_arg, step)


def _enqueue_checked(
    state: StackState,
    own: NDArray[np.int64],
    size: NDArray[np.int64],
    refs: NDArray[np.int64],
    prio: NDArray[np.int64] | int,
    step: int,
    *,
    fast: bool = True,
) -> tuple[StackState, EnqueueResult]:
    """:func:`enqueue` on validated (n,) int64 arrays (``prio``: an array or an int).

    ``fast=False`` always sorts, selects and inserts (tests bind the shortcuts to it).
    """
    n = own.size
    big_n = state.n_robots
    cfg = state.config
    oversize = size > cfg.max_message_bytes
    any_oversize = bool(np.count_nonzero(oversize))
    dropped = np.zeros(n, dtype=bool)
    if cfg.max_queue_messages is not None and n and not oversize.all():
        candidate = ~oversize
        cand_idx = np.flatnonzero(candidate)
        _, rank = _rank_within_owner(own[cand_idx])
        position = state.queue_length()[own[cand_idx]] + rank
        dropped[cand_idx[position >= cfg.max_queue_messages]] = True
        any_dropped = bool(np.count_nonzero(dropped))
    else:
        any_dropped = False
    if any_oversize or any_dropped or not fast:
        accepted = ~oversize & ~dropped
        acc_idx = np.flatnonzero(accepted)
        a_own, a_size, a_ref = own[acc_idx], size[acc_idx], refs[acc_idx]
        a_prio = prio[acc_idx] if isinstance(prio, np.ndarray) else prio
    else:
        # Copies: the queue must not share the caller's arrays.
        accepted = ~oversize
        a_own, a_size, a_ref = own.copy(), size.copy(), refs.copy()
        a_prio = prio.copy() if isinstance(prio, np.ndarray) else prio
    n_acc = a_own.size
    if state.next_seq + n_acc > _MAX_SEQ:
        raise OverflowError("message sequence counter exhausted (2^39 messages)")
    if not isinstance(a_prio, np.ndarray):
        fill, a_prio = int(a_prio), np.empty(n_acc, dtype=np.int64)
        a_prio.fill(fill)
    seq = np.arange(state.next_seq, state.next_seq + n_acc, dtype=np.int64)
    key = (a_own << (_PRIORITY_BITS + _SEQ_BITS)) | (a_prio << _SEQ_BITS) | seq
    enqueue_step = np.empty(n_acc, dtype=np.int64)
    enqueue_step.fill(step)
    new = (key, a_own, a_prio, seq, a_size, a_ref, enqueue_step)
    if n_acc > 1 and (not fast or np.count_nonzero(key[1:] < key[:-1])):
        order = np.argsort(key, kind="stable")
        new = tuple(a[order] for a in new)
    if n_acc == 0 and fast:
        merged = tuple(getattr(state, f) for f in _QUEUE_FIELDS)
    elif state.sort_key.size == 0 and fast:
        merged = new
    else:
        # New keys are unique and larger than any old key of the same (owner, priority),
        # so a searchsorted merge keeps the arrays sorted without re-sorting the backlog.
        at = np.searchsorted(state.sort_key, new[0])
        merged = tuple(
            np.insert(getattr(state, f), at, a) for f, a in zip(_QUEUE_FIELDS, new, strict=True)
        )

    c = state.counters
    enqueued = c.enqueued + np.bincount(own, minlength=big_n)
    rejected = c.rejected_oversize
    if any_oversize:
        rejected = rejected + np.bincount(own[oversize], minlength=big_n)
    else:
        rejected = rejected.copy()
    dropped_full = c.dropped_queue_full
    if any_dropped:
        dropped_full = dropped_full + np.bincount(own[dropped], minlength=big_n)
    else:
        dropped_full = dropped_full.copy()
    counters = StackCounters(
        enqueued,
        c.sent,
        rejected,
        dropped_full,
        c.packets_sent,
        c.frames_sent,
        c.frame_bytes_sent,
        c.message_bytes_sent,
        c.sends_skipped_pacing,
    )
    new_state = StackState(
        state.config,
        big_n,
        *merged,
        state.next_seq + n_acc,
        state.next_send_time_s,
        counters,
    )
    return new_state, EnqueueResult(accepted, oversize, dropped)


@dataclass(frozen=True)
class PackResult:
    """What one step's packets carry.

    Per robot, (N,):
        transmitted: bool, the robot sent a packet this step.
        skipped_pacing: bool, it was allowed to send but the frame pacing said too soon.
        n_messages: messages in its packet.
        payload_bytes: Buzz buffer bytes (buffer header + Σ(size + message overhead), by
            default 4 + Σ(size + 2); 0 when not transmitted).
        frame_bytes: packet header + payload (0 when not transmitted).
        n_frames: radio frames used (0 when not transmitted).
        queue_length, queue_bytes: what is still waiting after this step.
    Per sent message, (S,), grouped by owner in FIFO order:
        sent_owner, sent_ref, sent_size_bytes, sent_priority.
        sent_wait_steps: steps spent queued (pack step − enqueue step).
    message_offsets: (N+1,) robot r's messages are ``sent_*[offsets[r]:offsets[r+1]]``.
    """

    transmitted: NDArray[np.bool_]
    skipped_pacing: NDArray[np.bool_]
    n_messages: NDArray[np.int64]
    payload_bytes: NDArray[np.int64]
    frame_bytes: NDArray[np.int64]
    n_frames: NDArray[np.int64]
    queue_length: NDArray[np.int64]
    queue_bytes: NDArray[np.int64]
    sent_owner: NDArray[np.int64]
    sent_ref: NDArray[np.int64]
    sent_size_bytes: NDArray[np.int64]
    sent_priority: NDArray[np.int64]
    sent_wait_steps: NDArray[np.int64]
    message_offsets: NDArray[np.int64]

    @property
    def n_sent(self) -> int:
        return int(self.sent_owner.size)


def pack(
    state: StackState,
    *,
    step: int,
    now_s: ArrayLike | None = None,
    can_send: ArrayLike | None = None,
) -> tuple[StackState, PackResult]:
    """Build this step's packet for every robot and remove what it carries from the queues.

    Args:
        step: current loop step (≥ every queued message's enqueue step).
        now_s: scalar or (N,) send time of each robot this step, seconds, for frame
            pacing; None skips the pacing check (and does not update it).
        can_send: (N,) bool, robots that send this step (default all; e.g. False for a
            failed robot). Robots that do not send keep their queues intact.
    """
    return _pack(state, step, now_s, can_send, fast=True)


def _pack(state, step, now_s, can_send, *, fast: bool) -> tuple[StackState, PackResult]:
    """:func:`pack`; ``fast=False`` always takes the general selection (tests bind the
    all-fit shortcut to it)."""
    big_n = state.n_robots
    cfg = state.config
    step = int(step)
    if can_send is None:
        allowed = np.ones(big_n, dtype=bool)
    elif isinstance(can_send, np.ndarray) and can_send.shape == (big_n,):
        allowed = can_send.astype(bool)  # a copy
    else:
        allowed = np.broadcast_to(np.asarray(can_send, dtype=bool), (big_n,)).copy()
    now = None
    if now_s is not None:
        now = np.asarray(now_s, dtype=np.float64)
        if now.shape != (big_n,):
            now = np.broadcast_to(now, (big_n,))
        # (count_nonzero: the cheap reduction; this runs every step)
        if np.count_nonzero(np.isfinite(now)) != big_n:
            raise ValueError("now_s must be finite")
        too_soon = now < state.next_send_time_s - _PACING_TOLERANCE_S
        skipped = allowed & too_soon
        allowed &= ~too_soon
    else:
        skipped = np.zeros(big_n, dtype=bool)
    if np.count_nonzero(state.enqueue_step > step):
        raise ValueError(f"step {step} precedes a queued message's enqueue step")

    owner = state.owner
    size_bytes = state.size_bytes
    counts = np.bincount(owner, minlength=big_n)
    cost = size_bytes + cfg.message_overhead_bytes
    room = cfg.effective_budget_bytes - cfg.buffer_header_bytes
    owner_cost = np.bincount(owner, weights=cost, minlength=big_n)
    # Every owner's whole queue fits and may go: the usual case (the queues drain every
    # step), with nothing to select or keep.
    all_fit = (
        fast
        and not np.count_nonzero(owner_cost > room)
        and np.count_nonzero(allowed[owner]) == owner.size
    )
    if all_fit:
        fits = None
        sent_owner, sent_size = owner, size_bytes
        sent_ref, sent_priority, sent_enqueue = state.ref, state.priority, state.enqueue_step
        z = np.zeros(0, dtype=np.int64)
        remaining = (z,) * len(_QUEUE_FIELDS)
        q_len = np.zeros(big_n, dtype=np.int64)
        q_bytes = np.zeros(big_n, dtype=np.int64)
        n_messages = counts  # bincount's own int64 array, shared with nothing
        msg_bytes = owner_cost.astype(np.int64)
    else:
        cum = np.cumsum(cost)
        before_group = np.concatenate(([0], cum))[np.cumsum(counts) - counts]
        within = cum - np.repeat(before_group, counts)
        # Costs are positive, so `within` increases along each owner's FIFO and the
        # messages that fit form a prefix: the packet stops at the first that does not.
        fits = (within <= room) & allowed[owner]
        sent_owner, sent_cost, sent_size = owner[fits], cost[fits], size_bytes[fits]
        sent_ref, sent_priority = state.ref[fits], state.priority[fits]
        sent_enqueue = state.enqueue_step[fits]
        keep = ~fits
        remaining = tuple(getattr(state, f)[keep] for f in _QUEUE_FIELDS)
        rest_owner, rest_size = remaining[1], remaining[4]
        q_len = np.bincount(rest_owner, minlength=big_n).astype(np.int64)
        q_bytes = np.bincount(rest_owner, weights=rest_size, minlength=big_n).astype(np.int64)
        n_messages = np.bincount(sent_owner, minlength=big_n).astype(np.int64)
        msg_bytes = np.bincount(sent_owner, weights=sent_cost, minlength=big_n).astype(np.int64)
    # Buzz sends empty packets (the default): every allowed robot transmits.
    transmitted = allowed if cfg.send_empty_packets else allowed & (n_messages > 0)
    payload = np.where(transmitted, cfg.buffer_header_bytes + msg_bytes, 0)
    frame_bytes = np.where(transmitted, cfg.packet_header_bytes + payload, 0)
    n_frames = np.where(transmitted, cfg.frames_for(frame_bytes), 0)
    next_send = state.next_send_time_s
    if now is not None:
        next_send = np.where(transmitted, now + n_frames * cfg.min_frame_interval_s, next_send)

    c = state.counters
    counters = StackCounters(
        c.enqueued,
        c.sent + n_messages,
        c.rejected_oversize,
        c.dropped_queue_full,
        c.packets_sent + transmitted,
        c.frames_sent + n_frames,
        c.frame_bytes_sent + frame_bytes,
        c.message_bytes_sent
        + np.bincount(sent_owner, weights=sent_size, minlength=big_n).astype(np.int64),
        c.sends_skipped_pacing + skipped,
    )
    offsets = np.zeros(big_n + 1, dtype=np.int64)
    np.cumsum(n_messages, out=offsets[1:])
    result = PackResult(
        transmitted,
        skipped,
        n_messages,
        payload.astype(np.int64, copy=False),
        frame_bytes.astype(np.int64, copy=False),
        n_frames.astype(np.int64, copy=False),
        q_len,
        q_bytes,
        sent_owner,
        sent_ref,
        sent_size,
        sent_priority,
        step - sent_enqueue,
        offsets,
    )
    new_state = StackState(cfg, big_n, *remaining, state.next_seq, next_send, counters)
    return new_state, result


@dataclass(frozen=True)
class DeliveredMessages:
    """Messages of delivered packets, one row per (link, message), (D,) arrays.

    Attributes:
        link: index into the link arrays passed to :func:`deliver_messages`.
        receiver, sender: the link's endpoints (sender = the message's owner).
        ref: the message handle given to :func:`enqueue`.
        message: index into the :class:`PackResult` ``sent_*`` arrays.
    """

    link: NDArray[np.int64]
    receiver: NDArray[np.int64]
    sender: NDArray[np.int64]
    ref: NDArray[np.int64]
    message: NDArray[np.int64]


def message_rows(counts: NDArray[np.int64], first_message: NDArray[np.int64]) -> NDArray[np.int64]:
    """(Σ counts,) message rows of delivered packets, packet by packet, FIFO order:
    packet j carries ``counts[j]`` messages from row ``first_message[j]`` on."""
    total = int(counts.sum())
    start = first_message - (np.cumsum(counts) - counts)
    return np.arange(total, dtype=np.int64) + np.repeat(start, counts)


def deliver_messages(
    result: PackResult, link_sender: ArrayLike, link_receiver: ArrayLike
) -> DeliveredMessages:
    """Expand delivered links into the messages their packets carried (vectorized).

    Args:
        result: this step's :class:`PackResult`.
        link_sender, link_receiver: (L,) endpoints of the links whose packet arrived
            (sender = local stack index). Rows come out link by link, each packet's
            messages in FIFO order.
    """
    snd = _int_array("link_sender", link_sender)
    rcv = _int_array("link_receiver", link_receiver)
    if snd.shape != rcv.shape:
        raise ValueError("link_sender and link_receiver must have the same length")
    n_robots = result.n_messages.size
    if snd.size and (snd.min() < 0 or snd.max() >= n_robots):
        raise ValueError(f"link_sender must lie in [0, {n_robots})")
    counts = result.n_messages[snd]
    link = np.repeat(np.arange(snd.size, dtype=np.int64), counts)
    message = message_rows(counts, result.message_offsets[snd])
    return DeliveredMessages(
        link=link,
        receiver=rcv[link],
        sender=snd[link],
        ref=result.sent_ref[message],
        message=message,
    )
