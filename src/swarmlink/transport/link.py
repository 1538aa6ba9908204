"""A robot's secured radio link: packets in, verified packets out, over any transport."""

from __future__ import annotations

import time
from collections.abc import Callable
from types import TracebackType

from swarmlink.transport.base import Transport
from swarmlink.transport.mavlink import (
    DEFAULT_COMPONENT_ID,
    DEFAULT_MAX_FUTURE_S,
    DEFAULT_MAX_PAST_S,
    Accepted,
    Framer,
    SwarmKey,
    Verifier,
    VerifierCounters,
)

__all__ = ["PacketLink"]


class PacketLink:
    """Signs a robot's packets onto a :class:`Transport` and verifies what it receives.

    ``send_packet`` frames one packet (:class:`Framer`) and sends the frame;
    ``receive_packets`` verifies every frame that arrived (:class:`Verifier`) and returns
    the accepted ones; rejections are counted in :attr:`counters`. Closing the link
    closes its transport.

    Args:
        transport: the medium.
        key: the swarm key.
        robot_id: this robot's id (0..65535).
        component_id: MAVLink component id of this process.
        max_future_s, max_past_s: the verifier's clock bounds (see :class:`Verifier`).
        clock: Unix time in seconds, for signing and verifying.
        check_sender: packets are field packets whose header names the robot (the
            framer and verifier check it); False for other payloads (the ground link's
            JSON).
    """

    def __init__(
        self,
        transport: Transport,
        key: SwarmKey,
        robot_id: int,
        *,
        component_id: int = DEFAULT_COMPONENT_ID,
        max_future_s: float | None = DEFAULT_MAX_FUTURE_S,
        max_past_s: float | None = DEFAULT_MAX_PAST_S,
        clock: Callable[[], float] = time.time,
        check_sender: bool = True,
    ) -> None:
        self.transport = transport
        self.framer = Framer(
            key, robot_id, component_id=component_id, clock=clock, check_sender=check_sender
        )
        self.verifier = Verifier(
            key,
            max_future_s=max_future_s,
            max_past_s=max_past_s,
            clock=clock,
            check_sender=check_sender,
        )
        #: Genuine frames of this very robot and component that came back (an echo of
        #: the medium); not returned by :meth:`receive_packets`.
        self.own_frames = 0

    @property
    def robot_id(self) -> int:
        """This robot's id."""
        return self.framer.robot_id

    @property
    def counters(self) -> VerifierCounters:
        """Accepted and rejected frames, by reason."""
        return self.verifier.counters

    def send_packet(self, packet: bytes) -> int:
        """Frame and send one packet; the frame's size in bytes (packet + overhead)."""
        frame = self.framer.frame(packet)
        self.transport.send(frame)
        return len(frame)

    def receive_packets(self, timeout_s: float = 0.0) -> list[Accepted]:
        """Verified packets among the frames that arrived within ``timeout_s`` seconds
        (this robot's own frames echoed by the medium are left out: :attr:`own_frames`)."""
        accepted = []
        own = (self.framer.robot_id, self.framer.component_id)
        for frame in self.transport.receive(timeout_s):
            result = self.verifier.verify(frame)
            if isinstance(result, Accepted):
                if (result.sender_id, result.component_id) == own:
                    self.own_frames += 1
                else:
                    accepted.append(result)
        return accepted

    def fileno(self) -> int:
        """The transport's file descriptor (readable when frames arrived)."""
        return self.transport.fileno()

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()

    def __enter__(self) -> PacketLink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PacketLink(robot_id={self.robot_id}, transport={self.transport!r})"
