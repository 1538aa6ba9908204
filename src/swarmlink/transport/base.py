"""The transport interface every medium implements, its counters and its errors.

A :class:`Transport` moves opaque *frames* (bytes; here always the signed MAVLink frames
of :mod:`swarmlink.transport.mavlink`) between a robot and its medium: peers over UDP,
a Zenoh network, an XBee radio — or a simulated "air" that forwards frames through the
simulator's channel models. A transport neither signs nor verifies: it may deliver
forged, replayed or corrupted frames, and the :class:`~swarmlink.transport.mavlink.Verifier`
decides what is accepted. It never raises on what arrives; a frame it cannot deliver
(oversized, queue full, a lost fragment) is dropped and counted in :attr:`Transport.stats`.
"""

from __future__ import annotations

import math
import os
import threading
from abc import ABC, abstractmethod
from collections import Counter, deque
from dataclasses import dataclass, field
from types import TracebackType

from swarmlink.errors import SwarmlinkError

__all__ = [
    "FrameInbox",
    "Transport",
    "TransportClosedError",
    "TransportConfigError",
    "TransportError",
    "TransportStats",
    "check_timeout",
]


class TransportError(SwarmlinkError, RuntimeError):
    """A transport that cannot do what was asked (cannot bind, port missing, …); one line."""


class TransportConfigError(TransportError, ValueError):
    """A bad transport option or a missing optional dependency; the message is one line."""


class TransportClosedError(TransportError):
    """``send``/``receive`` on a transport that was closed."""


@dataclass
class TransportStats:
    """What a transport did, in frames and bytes (frames are whole MAVLink frames).

    Attributes:
        frames_sent: frames handed to the medium (a UDP frame sent to 3 peers counts 3).
        bytes_sent: their bytes (medium overhead such as XBee fragment headers included).
        frames_received: frames delivered by :meth:`Transport.receive`.
        bytes_received: their bytes.
        send_errors: sends the medium refused (a peer unreachable, the serial port gone,
            an XBee transmit status other than success); the frame is lost, the
            transport keeps going.
        dropped: received frames (or fragments) that were dropped, by reason:
            ``"oversize"``, ``"empty"``, ``"queue_full"``, ``"bad_fragment"``,
            ``"duplicate_fragment"``, ``"reassembly_timeout"``.
    """

    frames_sent: int = 0
    bytes_sent: int = 0
    frames_received: int = 0
    bytes_received: int = 0
    send_errors: int = 0
    dropped: Counter[str] = field(default_factory=Counter)


def check_timeout(timeout_s: float) -> float:
    """``timeout_s`` as a float ≥ 0 (seconds); raises :class:`TransportConfigError`."""
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)):
        raise TransportConfigError(f"timeout_s must be a number of seconds, got {timeout_s!r}")
    value = float(timeout_s)
    if not (math.isfinite(value) and value >= 0.0):
        raise TransportConfigError(f"timeout_s must be finite and ≥ 0, got {timeout_s!r}")
    return value


class Transport(ABC):
    """A robot's link to its medium: send frames, receive the frames that arrived.

    Implementations: :class:`~swarmlink.transport.udp.UdpTransport`,
    :class:`~swarmlink.transport.zenoh_transport.ZenohTransport`,
    :class:`~swarmlink.transport.xbee.XBeeTransport`. Use as a context manager or call
    :meth:`close`. Not for concurrent use from several threads (one robot loop).
    """

    #: Largest frame :meth:`send` accepts and :meth:`receive` delivers, bytes.
    max_frame_bytes: int

    def __init__(self) -> None:
        self.stats = TransportStats()
        self._closed = False

    @abstractmethod
    def send(self, frame: bytes) -> None:
        """Hand one frame to the medium (fire and forget: delivery is not guaranteed).

        Raises :class:`TransportError` for a frame over :attr:`max_frame_bytes` and
        :class:`TransportClosedError` after :meth:`close`; a medium that refuses the
        frame is counted in ``stats.send_errors``, not raised.
        """

    @abstractmethod
    def receive(self, timeout_s: float = 0.0) -> list[bytes]:
        """The frames that arrived, oldest first; waits up to ``timeout_s`` seconds for
        the first one (0 = do not wait). May return ``[]``."""

    @abstractmethod
    def fileno(self) -> int:
        """A file descriptor that is readable when :meth:`receive` has frames (for
        ``select``/``selectors``); it may also wake up spuriously."""

    @abstractmethod
    def _close(self) -> None:
        """Release the medium (called once by :meth:`close`)."""

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Release the medium; idempotent."""
        if not self._closed:
            self._closed = True
            self._close()

    def _check_send(self, frame: bytes) -> bytes:
        if self._closed:
            raise TransportClosedError(f"{type(self).__name__} is closed")
        if not isinstance(frame, (bytes, bytearray, memoryview)):
            raise TypeError(f"frame must be bytes, got {type(frame).__name__}")
        data = bytes(frame)
        if not data:
            raise TransportError("cannot send an empty frame")
        if len(data) > self.max_frame_bytes:
            raise TransportError(
                f"frame of {len(data)} bytes exceeds this transport's "
                f"max_frame_bytes = {self.max_frame_bytes}"
            )
        return data

    def _check_receive(self, timeout_s: float) -> float:
        if self._closed:
            raise TransportClosedError(f"{type(self).__name__} is closed")
        return check_timeout(timeout_s)

    def __enter__(self) -> Transport:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        # Best effort for transports that were never closed (sockets, threads).
        try:
            self.close()
        except Exception:
            pass


class FrameInbox:
    """Thread-safe queue of received frames with a wake-up file descriptor.

    Media that deliver on their own threads (Zenoh callbacks, the XBee reader) ``put``
    frames here; the robot loop drains them with :meth:`take`. At most ``max_frames``
    are held: a frame that arrives when it is full is dropped and counted as
    ``"queue_full"`` (the newest is dropped, as a full radio buffer would).
    """

    def __init__(self, stats: TransportStats, max_frames: int = 1024) -> None:
        if max_frames < 1:
            raise TransportConfigError(f"max_queue_frames must be ≥ 1, got {max_frames}")
        self._stats = stats
        self._max = max_frames
        self._frames: deque[tuple[str | None, bytes]] = deque()
        self._cond = threading.Condition()
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._signalled = False
        self._closed = False

    def put(self, frame: bytes, source: str | None = None) -> None:
        """Queue one frame (any thread); ``source`` names where it came from (e.g. the
        Zenoh key expression it was published on), for :meth:`take_from`."""
        with self._cond:
            if self._closed:
                return
            if len(self._frames) >= self._max:
                self._stats.dropped["queue_full"] += 1
                return
            self._frames.append((source, frame))
            if not self._signalled:
                self._signalled = True
                try:
                    os.write(self._wfd, b"\x01")
                except OSError:  # pragma: no cover - the pipe holds 64 KiB; one byte
                    pass
            self._cond.notify_all()

    def take(self, timeout_s: float) -> list[bytes]:
        """All queued frames, waiting up to ``timeout_s`` seconds for the first."""
        return [frame for _, frame in self.take_from(timeout_s)]

    def take_from(
        self, timeout_s: float, max_frames: int | None = None
    ) -> list[tuple[str | None, bytes]]:
        """Queued ``(source, frame)`` pairs (all, or the oldest ``max_frames``: the
        descriptor stays readable while some remain), waiting up to ``timeout_s`` s."""
        with self._cond:
            if not self._frames and timeout_s > 0.0:
                self._cond.wait_for(lambda: self._frames or self._closed, timeout_s)
            if max_frames is None or max_frames >= len(self._frames):
                frames = list(self._frames)
                self._frames.clear()
            else:
                frames = [self._frames.popleft() for _ in range(max(max_frames, 0))]
            if self._signalled and not self._frames:
                self._signalled = False
                try:
                    os.read(self._rfd, 64)
                except OSError:  # pragma: no cover - nothing to read
                    pass
        for _, frame in frames:
            self._stats.frames_received += 1
            self._stats.bytes_received += len(frame)
        return frames

    def fileno(self) -> int:
        """Readable while frames are queued."""
        return self._rfd

    def close(self) -> None:
        """Wake any waiter and release the pipe."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._frames.clear()
            self._cond.notify_all()
            os.close(self._rfd)
            os.close(self._wfd)
