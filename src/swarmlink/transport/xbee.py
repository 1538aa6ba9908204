"""XBee transport: frames as XBee API broadcast transmissions through ``digi-xbee``.

An :class:`XBeeTransport` opens an ``XBeeDevice`` (API mode 1 or 2) on a serial port,
broadcasts every frame as one or more 0x10 Transmit Requests and reassembles what the
module reports as 0x90 Receive Packets (digi-xbee's data callback, into a queue; the
callback drains digi-xbee's data queue, which keeps arrival order, because digi-xbee
runs callbacks on a thread pool where two of them can overtake each other; that queue
is enlarged from digi-xbee's 40 packets so that a burst of fragments is not lost).

A MAVLink transport frame (260 bytes for a full 190-byte Buzz buffer) is usually longer
than one RF payload (the module's NP: 256 bytes or less on 868 MHz modules), so frames
are cut into *fragments* of at most NP bytes, each::

    uint16 frame number (per sender, mod 2^16), uint8 index, uint8 count   (4 bytes)
    then up to NP − 4 bytes of the frame

The receiver keeps a partial frame per (source 64-bit address, frame number) for
``reassembly_timeout_s``; a frame with a lost fragment is dropped when that expires
(``stats.dropped["reassembly_timeout"]``) — it is never delivered in part. Overhead on
the air: :data:`FRAGMENT_HEADER_BYTES` per fragment. Broadcasts are sent without waiting
for their Transmit Status (the robot loop must not block); a status other than success
counts in ``stats.send_errors``. Rate (XbeeMav sleeps 100 ms after each frame) and duty
cycle are the caller's business.

Test without hardware through :mod:`swarmlink.transport.xbee_emulator`.
"""

from __future__ import annotations

import secrets
import struct
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

from swarmlink.transport.base import (
    FrameInbox,
    Transport,
    TransportConfigError,
    TransportError,
    TransportStats,
)
from swarmlink.transport.mavlink import MAX_FRAME_BYTES

try:
    from digi.xbee.devices import RemoteXBeeDevice, XBeeDevice
    from digi.xbee.exception import TimeoutException
    from digi.xbee.models.address import XBee64BitAddress
    from digi.xbee.models.status import TransmitStatus
    from digi.xbee.packets.aft import ApiFrameType
    from digi.xbee.sender import SyncRequestSender
except ImportError:  # pragma: no cover - exercised only without the extra
    XBeeDevice = None

__all__ = [
    "DEFAULT_BAUD_RATE",
    "FRAGMENT_HEADER_BYTES",
    "Reassembler",
    "XBeeTransport",
    "fragment",
    "xbee_available",
]

#: The field stack's serial rate (XbeeMav), bits per second.
DEFAULT_BAUD_RATE = 230_400
#: Bytes each fragment adds (frame number, index, count).
FRAGMENT_HEADER_BYTES = 4
_FRAGMENT = struct.Struct(">HBB")
_MAX_FRAGMENTS = 255
_MISSING = "xbee transport needs digi-xbee: pip install 'swarmlink[xbee]'"


def xbee_available() -> bool:
    """True if digi-xbee can be imported."""
    return XBeeDevice is not None


def fragment(frame: bytes, frame_number: int, max_payload_bytes: int) -> list[bytes]:
    """Cut ``frame`` into fragments of at most ``max_payload_bytes`` bytes (header
    included); raises :class:`TransportError` if it would take more than 255."""
    piece = max_payload_bytes - FRAGMENT_HEADER_BYTES
    if piece < 1:
        raise TransportConfigError(
            f"xbee transport: max payload {max_payload_bytes} bytes leaves no room after "
            f"the {FRAGMENT_HEADER_BYTES}-byte fragment header"
        )
    count = max(1, -(-len(frame) // piece))
    if count > _MAX_FRAGMENTS:
        raise TransportError(
            f"frame of {len(frame)} bytes needs {count} fragments of {piece} bytes "
            f"(at most {_MAX_FRAGMENTS})"
        )
    number = frame_number & 0xFFFF
    return [
        _FRAGMENT.pack(number, i, count) + frame[i * piece : (i + 1) * piece] for i in range(count)
    ]


@dataclass
class _Partial:
    count: int
    started: float
    pieces: dict[int, bytes] = field(default_factory=dict)


class Reassembler:
    """Puts fragments back together, per (source, frame number); thread-safe.

    Args:
        stats: counters it updates (``dropped``: ``"bad_fragment"``,
            ``"duplicate_fragment"``, ``"reassembly_timeout"``, ``"oversize"``).
        timeout_s: how long a partial frame waits for its missing fragments, seconds.
        max_pending: most partial frames held; the oldest is dropped beyond that
            (counted as ``"reassembly_timeout"``).
        max_frame_bytes: largest frame delivered.
    """

    def __init__(
        self,
        stats: TransportStats,
        timeout_s: float = 1.0,
        max_pending: int = 64,
        max_frame_bytes: int = MAX_FRAME_BYTES,
    ) -> None:
        self._stats = stats
        self.timeout_s = timeout_s
        self._max_pending = max_pending
        self._max_frame = max_frame_bytes
        self._pending: dict[tuple[Hashable, int], _Partial] = {}
        self._lock = threading.Lock()

    @property
    def pending(self) -> int:
        """Partial frames waiting for fragments."""
        return len(self._pending)

    def add(self, source: Hashable, data: bytes, now: float) -> bytes | None:
        """Take one fragment from ``source`` at time ``now`` (s); the frame it completes,
        or None."""
        dropped = self._stats.dropped
        if len(data) <= FRAGMENT_HEADER_BYTES:
            dropped["bad_fragment"] += 1
            return None
        number, index, count = _FRAGMENT.unpack_from(data)
        if count == 0 or index >= count:
            dropped["bad_fragment"] += 1
            return None
        piece = bytes(data[FRAGMENT_HEADER_BYTES:])
        with self._lock:
            self._expire(now)
            if count == 1:
                frame: bytes | None = piece
            else:
                key = (source, number)
                partial = self._pending.get(key)
                if partial is None:
                    if len(self._pending) >= self._max_pending:
                        oldest = min(self._pending, key=lambda k: self._pending[k].started)
                        del self._pending[oldest]
                        dropped["reassembly_timeout"] += 1
                    partial = self._pending[key] = _Partial(count, now)
                if partial.count != count:
                    dropped["bad_fragment"] += 1
                    return None
                if index in partial.pieces:
                    dropped["duplicate_fragment"] += 1
                    return None
                partial.pieces[index] = piece
                if len(partial.pieces) < count:
                    return None
                del self._pending[key]
                frame = b"".join(partial.pieces[i] for i in range(count))
        if len(frame) > self._max_frame:
            dropped["oversize"] += 1
            return None
        return frame

    def expire(self, now: float) -> int:
        """Drop partial frames older than the timeout at time ``now``; how many."""
        with self._lock:
            return self._expire(now)

    def _expire(self, now: float) -> int:
        old = [k for k, p in self._pending.items() if now - p.started > self.timeout_s]
        for k in old:
            del self._pending[k]
        if old:
            self._stats.dropped["reassembly_timeout"] += len(old)
        return len(old)


if XBeeDevice is not None:

    class _SyncSender(SyncRequestSender):  # type: ignore[misc]
        """digi-xbee 1.5's SyncRequestSender without its lost wake-up: it sends, *then*
        waits on its condition, so an answer that arrives in between (a module that
        answers within microseconds, as the emulator or a fast USB link) is noticed
        only when the whole timeout has passed. Here the lock is held across the send
        and the wait checks for an answer first."""

        def send(self) -> Any:
            if not self._packet.needs_id():
                return super().send()
            self._xbee.add_packet_received_callback(self._packet_received_cb)
            try:
                with self._lock:
                    self._xbee.send_packet(self._packet, sync=False)
                    timeout = None if self._timeout == -1 else self._timeout
                    self._lock.wait_for(lambda: self._response_list, timeout)
                if not self._response_list:
                    raise TimeoutException(
                        message="Response not received in the configured timeout."
                    )
                return self._response_list[0]
            finally:
                self._xbee.del_packet_received_callback(self._packet_received_cb)

    class _XBeeDevice(XBeeDevice):  # type: ignore[misc]
        """XBeeDevice whose synchronous requests use :class:`_SyncSender`."""

        def _send_packet_sync_and_get_response(
            self, packet_to_send: Any, timeout: Any = None
        ) -> Any:
            listener = getattr(self, "_packet_listener", None)
            if listener is None or not listener.is_running():
                return super()._send_packet_sync_and_get_response(packet_to_send, timeout)
            wait = self._timeout if timeout is None else timeout
            return _SyncSender(self, packet_to_send, wait).send()


def _positive(name: str, value: object, *, integer: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        kind = "an int" if integer else "a number"
        raise TransportConfigError(f"xbee transport: {name} must be {kind} > 0, got {value!r}")
    if not value > 0:
        raise TransportConfigError(f"xbee transport: {name} must be > 0, got {value!r}")


class XBeeTransport(Transport):
    """Frames over a local XBee module in API mode (broadcast, single hop as configured).

    Args:
        port: serial port of the module (``/dev/ttyUSB0``, or an emulator's pty).
        baud_rate: serial rate, bits per second (the field stack: 230 400).
        max_payload_bytes: largest RF payload per transmission, bytes; None = the
            module's NP.
        reassembly_timeout_s: how long a partial frame waits for a lost fragment, s.
        max_pending: most partial frames held at once.
        max_queue_frames: received frames held until :meth:`receive`.
        transmit_options: XBee transmit options bit field (0 = the module's defaults).
        sync_timeout_s: how long digi-xbee waits for the module's answers (open,
            AT commands), seconds.
        clock: monotonic seconds, for the reassembly timeout.
    """

    def __init__(
        self,
        port: str,
        baud_rate: int = DEFAULT_BAUD_RATE,
        *,
        max_payload_bytes: int | None = None,
        reassembly_timeout_s: float = 1.0,
        max_pending: int = 64,
        max_queue_frames: int = 1024,
        transmit_options: int = 0,
        sync_timeout_s: float = 4.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        if XBeeDevice is None:
            raise TransportConfigError(_MISSING)
        if not isinstance(port, str) or not port:
            raise TransportConfigError(
                f"xbee transport: port must be a serial port path, got {port!r}"
            )
        _positive("baud_rate", baud_rate, integer=True)
        _positive("reassembly_timeout_s", reassembly_timeout_s)
        _positive("max_pending", max_pending, integer=True)
        _positive("sync_timeout_s", sync_timeout_s)
        if max_payload_bytes is not None:
            _positive("max_payload_bytes", max_payload_bytes, integer=True)
            if max_payload_bytes <= FRAGMENT_HEADER_BYTES:
                raise TransportConfigError(
                    f"xbee transport: max_payload_bytes must exceed {FRAGMENT_HEADER_BYTES}, "
                    f"got {max_payload_bytes}"
                )
        if isinstance(transmit_options, bool) or not isinstance(transmit_options, int):
            raise TransportConfigError(
                "xbee transport: transmit_options must be an int bit field, "
                f"got {transmit_options!r}"
            )
        self.port = port
        self._clock = clock
        self._transmit_options = transmit_options
        self._frame_number = secrets.randbelow(1 << 16)  # fresh after a restart
        self._inbox = FrameInbox(self.stats, max_queue_frames)
        self._device = _XBeeDevice(port, baud_rate, _sync_ops_timeout=sync_timeout_s)
        self._rx_lock = threading.Lock()
        try:
            self._device.open()
        except Exception as err:
            self._inbox.close()
            try:
                self._device.close()
            except Exception:
                pass
            raise TransportError(f"xbee transport: cannot open the XBee on {port}: {err}") from None
        try:
            if max_payload_bytes is None:
                max_payload_bytes = int.from_bytes(self._device.get_parameter("NP"), "big")
            if max_payload_bytes <= FRAGMENT_HEADER_BYTES:
                raise TransportError(f"the module reports NP = {max_payload_bytes} bytes")
        except Exception as err:
            self._device.close()
            self._inbox.close()
            raise TransportError(
                f"xbee transport: cannot read the module's max payload (NP) on {port}: {err}; "
                "pass max_payload_bytes"
            ) from None
        self.max_payload_bytes = max_payload_bytes
        self.max_frame_bytes = min(
            MAX_FRAME_BYTES, _MAX_FRAGMENTS * (max_payload_bytes - FRAGMENT_HEADER_BYTES)
        )
        self.address64: str = str(self._device.get_64bit_addr())
        self._reassembler = Reassembler(
            self.stats, reassembly_timeout_s, max_pending, self.max_frame_bytes
        )
        self._broadcast = RemoteXBeeDevice(self._device, XBee64BitAddress.BROADCAST_ADDRESS)
        # digi-xbee's data queue holds 40 RF packets and silently drops the oldest when
        # full (a burst of fragments while callbacks wait for a busy CPU): make it hold
        # as many fragments as our own queue holds frames, times the fragments per frame.
        try:
            data_queue = self._device._packet_listener.get_data_queue()
            data_queue.maxsize = max(data_queue.maxsize, 4 * max_queue_frames)
        except AttributeError:  # pragma: no cover - another digi-xbee version
            pass
        self._device.add_data_received_callback(self._on_data)
        self._device.add_packet_received_callback(self._on_packet)

    def _on_data(self, _message: Any) -> None:
        # digi-xbee runs callbacks on a thread pool, so two of them may run out of order;
        # its data queue is in arrival order, so each callback drains it under a lock.
        with self._rx_lock:
            while True:
                try:
                    message = self._device.read_data()
                except Exception:
                    return  # closed
                if message is None:
                    return
                remote = message.remote_device
                source = str(remote.get_64bit_addr()) if remote is not None else "?"
                frame = self._reassembler.add(source, bytes(message.data), self._clock())
                if frame is not None:
                    self._inbox.put(frame)

    def _on_packet(self, packet: Any) -> None:
        if packet.get_frame_type() == ApiFrameType.TRANSMIT_STATUS:
            if packet.transmit_status != TransmitStatus.SUCCESS:
                self.stats.send_errors += 1

    def send(self, frame: bytes) -> None:
        """Broadcast one frame (its fragments, in order, without waiting)."""
        data = self._check_send(frame)
        pieces = fragment(data, self._frame_number, self.max_payload_bytes)
        self._frame_number = (self._frame_number + 1) & 0xFFFF
        try:
            for piece in pieces:
                self._device.send_data_async(self._broadcast, piece, self._transmit_options)
        except Exception:
            self.stats.send_errors += 1  # the port went away: this frame is lost
            return
        self.stats.frames_sent += 1
        self.stats.bytes_sent += sum(len(p) for p in pieces)

    def receive(self, timeout_s: float = 0.0) -> list[bytes]:
        """Reassembled frames, oldest first (also drops partial frames that timed out)."""
        timeout = self._check_receive(timeout_s)
        self._reassembler.expire(self._clock())
        return self._inbox.take(timeout)

    @property
    def pending_fragments(self) -> int:
        """Partial frames waiting for fragments."""
        return self._reassembler.pending

    def fileno(self) -> int:
        """Readable while reassembled frames are queued."""
        return self._inbox.fileno()

    def _close(self) -> None:
        try:
            self._device.close()
        finally:
            self._inbox.close()

    def __repr__(self) -> str:
        return f"XBeeTransport(port={self.port!r}, max_payload_bytes={self.max_payload_bytes})"
