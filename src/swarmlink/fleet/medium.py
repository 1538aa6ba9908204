"""The air between the nodes: who hears a radio frame, and when (pure).

A node's frame is opaque bytes broadcast by one vehicle at a send time. The medium asks
the scenario's own channel model (:func:`swarmlink.sim.build.build_channel`, the
simulator's) which vehicles receive it, from the vehicles' TRUE positions, and its
latency model when: ``deliver_at = send_time + latency.link_delay_s(len(frame),
n_frames)`` (processing, serial and airtime; ``n_frames`` from the scenario's stack
fragmentation rule). The receiving node's own loop then handles the frame at its next
tick after that — the simulator's "first tick strictly after arrival" happens in the
node, not here.

**Which links are tried**: as in the engine, every other vehicle within
``channel.candidate_range_m(1e-4)`` (links less likely than 1e-4 are not drawn) that is
listening (the world: has a registered node); the distance is 3-D between true
positions. No collisions or interference (nor in the simulator).

**Randomness** is the channel's own: counter-based draws keyed by (seed key, channel
step, sender id, receiver id) (:mod:`swarmlink.radio.rng`), so a delivery depends only on
the sequence of sends, never on timing of the process or order of evaluation. The seed key
is the engine's (``build_engine``'s channel seed of ``scenario.seed``), and a frame's
channel step is the loop step it was sent in, ``floor(send_time_s / loop period)``: a
node that sends once per loop, as the simulator's robots do, gets the simulator's own draw
for each link and step. A sender's second frame within one loop period is drawn at the
next step (and so on: per sender the steps strictly increase), which keeps its draws
independent; for a Gilbert–Elliott channel that advances the link's chain by a step per
extra frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmlink.radio import rng as radio_rng
from swarmlink.radio.channel import Channel, ChannelState
from swarmlink.radio.latency import LatencyModel
from swarmlink.radio.stack import StackConfig
from swarmlink.sim.build import build_channel, build_stack
from swarmlink.sim.scenario import Scenario

__all__ = [
    "CANDIDATE_MIN_PROBABILITY",
    "Delivery",
    "Medium",
    "MediumState",
    "Transmission",
    "medium_from_scenario",
    "transmit",
]

#: Links below this delivery probability are not drawn (the engine's cut-off).
CANDIDATE_MIN_PROBABILITY = 1e-4
# A send time within this fraction of a period below a step boundary counts as that step
# (k·T computed in floats may land just below it).
_STEP_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Medium:
    """The radio of one world (immutable; its state is a :class:`MediumState`).

    Attributes:
        channel: a channel model of :mod:`swarmlink.radio.channel`.
        latency: the send-to-arrival delay model.
        ids: (N,) robot ids (what the channel draws are keyed by), index = vehicle.
        seed: seed of the channel draws (``channel.init_state(seed)``).
        step_s: length of one channel step (the scenario's loop period), s.
        stack: packet stack whose ``frames_for`` fragments a frame (None: one frame).
    """

    channel: Channel
    latency: LatencyModel
    ids: NDArray[np.int64]
    seed: int
    step_s: float
    stack: StackConfig | None = None

    def __post_init__(self) -> None:
        if not (self.step_s > 0 and math.isfinite(self.step_s)):
            raise ValueError(f"step_s must be finite and > 0, got {self.step_s}")
        object.__setattr__(self, "ids", np.asarray(self.ids, dtype=np.int64))
        # What transmit asks of every frame, answered once: the (immutable) channel's
        # candidate range, and (frames, delay s) per frame length.
        object.__setattr__(
            self,
            "_candidate_range_m",
            float(self.channel.candidate_range_m(CANDIDATE_MIN_PROBABILITY)),
        )
        object.__setattr__(self, "_frame_plans", {})

    @property
    def n(self) -> int:
        return int(self.ids.size)

    @property
    def candidate_range_m(self) -> float:
        """Links longer than this (m) are not tried."""
        return self._candidate_range_m

    def frame_plan(self, frame_bytes: int) -> tuple[int, float]:
        """``(frames, send-to-arrival delay s)`` of a frame of ``frame_bytes`` bytes."""
        plan = self._frame_plans.get(frame_bytes)
        if plan is None:
            n_frames = self.frames_for(frame_bytes)
            plan = (n_frames, float(self.latency.link_delay_s(frame_bytes, n_frames)))
            self._frame_plans[frame_bytes] = plan
        return plan

    def init_state(self) -> MediumState:
        """The state before any frame was sent."""
        return MediumState(
            channel=self.channel.init_state(self.seed),
            next_step=np.zeros(self.n, dtype=np.int64),
        )

    def frames_for(self, frame_bytes: int) -> int:
        """Radio frames a frame of ``frame_bytes`` bytes takes (the stack's rule)."""
        if self.stack is None:
            return 1
        return int(self.stack.frames_for(np.array([frame_bytes]))[0])


@dataclass(frozen=True)
class MediumState:
    """What the medium remembers between frames.

    Attributes:
        channel: the channel's state (Gilbert–Elliott link chains; the seed key).
        next_step: (N,) int64, the smallest channel step each sender's next frame may use.
        frames: frames transmitted.
        attempts: links tried (frame × receiver in candidate range and listening).
        delivered: links that delivered.
    """

    channel: ChannelState
    next_step: NDArray[np.int64]
    frames: int = 0
    attempts: int = 0
    delivered: int = 0

    @property
    def lost(self) -> int:
        """Links tried that did not deliver."""
        return self.attempts - self.delivered


@dataclass(frozen=True)
class Delivery:
    """One frame arriving at one receiver (indices are vehicle indices)."""

    receiver: int
    sender: int
    data: bytes
    send_time_s: float
    deliver_at_s: float
    distance_m: float


@dataclass(frozen=True)
class Transmission:
    """What one frame did.

    Attributes:
        step: the channel step it was drawn at.
        receiver: (L,) vehicle indices of the links tried, increasing.
        distance_m: (L,) their true distances.
        delivered: (L,) whether each link delivered.
        deliveries: the delivered links as :class:`Delivery` (in receiver order).
    """

    step: int
    receiver: NDArray[np.int64]
    distance_m: NDArray[np.float64]
    delivered: NDArray[np.bool_]
    deliveries: tuple[Delivery, ...]


def medium_from_scenario(scenario: Scenario, *, seed: int | None = None) -> Medium:
    """The simulator's channel, latency and stack for ``scenario``.

    ``seed``: None = the engine's channel seed for ``scenario.seed`` (the same draws for
    the same link and step); an int = that seed instead.
    """
    channel, latency = build_channel(scenario)
    if seed is None:
        # build_engine's channel seed, word for word (a test checks they agree).
        seed = radio_rng.seed_key(np.random.SeedSequence(scenario.seed, spawn_key=(7,)))
    return Medium(
        channel=channel,
        latency=latency,
        ids=np.asarray(scenario.robot_ids, dtype=np.int64),
        seed=int(seed),
        step_s=1.0 / scenario.loop_rate_hz,
        stack=build_stack(scenario),
    )


def transmit(
    medium: Medium,
    state: MediumState,
    sender: int,
    data: bytes,
    send_time_s: float,
    positions_m: NDArray[np.float64],
    listening: NDArray[np.bool_] | None = None,
) -> tuple[MediumState, Transmission]:
    """Broadcast ``data`` from vehicle ``sender`` at ``send_time_s`` (s, ≥ 0).

    Args:
        medium: the radio.
        state: its state before this frame.
        sender: vehicle index of the sender.
        data: the frame (opaque; its length is the frame size for latency and
            fragmentation).
        send_time_s: world time of the send.
        positions_m: (N, 3) TRUE ENU positions at the send time.
        listening: (N,) which vehicles can receive (None: all).

    Returns:
        The new state, and the :class:`Transmission` with the deliveries.
    """
    n = medium.n
    sender = int(sender)
    if not 0 <= sender < n:
        raise ValueError(f"sender {sender}: not a vehicle index in [0, {n})")
    t = float(send_time_s)
    if not (t >= 0 and math.isfinite(t)):
        raise ValueError(f"send_time_s must be finite and >= 0, got {send_time_s}")
    pos = np.asarray(positions_m, dtype=np.float64)
    if pos.shape != (n, 3):
        raise ValueError(f"positions_m must be ({n}, 3), got {pos.shape}")
    payload = bytes(data)

    step = max(math.floor(t / medium.step_s + _STEP_TOLERANCE), int(state.next_step[sender]))
    next_step = state.next_step.copy()
    next_step[sender] = step + 1

    off = pos - pos[sender]
    dist = np.sqrt(off[:, 0] * off[:, 0] + off[:, 1] * off[:, 1] + off[:, 2] * off[:, 2])
    tried = dist <= medium.candidate_range_m
    tried[sender] = False
    if listening is not None:
        tried &= np.asarray(listening, dtype=bool)
    receiver = np.flatnonzero(tried).astype(np.int64)
    link_d = dist[receiver]

    channel_state = state.channel
    if receiver.size:
        n_frames, delay = medium.frame_plan(len(payload))
        channel_state, ok = medium.channel.deliver(
            channel_state,
            np.full(receiver.size, medium.ids[sender]),
            medium.ids[receiver],
            link_d,
            step,
            n_frames,
        )
        delivered = np.asarray(ok, dtype=bool)
    else:
        delivered = np.zeros(0, dtype=bool)
        delay = 0.0
    deliveries = tuple(
        Delivery(int(r), sender, payload, t, t + delay, float(d))
        for r, d in zip(receiver[delivered], link_d[delivered], strict=True)
    )
    new_state = MediumState(
        channel=channel_state,
        next_step=next_step,
        frames=state.frames + 1,
        attempts=state.attempts + int(receiver.size),
        delivered=state.delivered + len(deliveries),
    )
    return new_state, Transmission(step, receiver, link_d, delivered, deliveries)
