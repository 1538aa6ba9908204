"""An emulated XBee radio in API mode behind a pseudo-terminal, and an emulated air.

:class:`XBeeEmulator` opens a pty pair (``os.openpty``) and plays the module on the
master side; :attr:`XBeeEmulator.port` is the slave's path, which ``digi-xbee``'s
``XBeeDevice`` (and so :class:`~swarmlink.transport.xbee.XBeeTransport`) opens like a
USB serial adapter. The emulator speaks the API frames the transport needs:

=================  =====  ===============================================================
frame              type   emulator behaviour
=================  =====  ===============================================================
AT Command         0x08   answered by 0x88 AT Command Response from its parameter table
(and Queue)        0x09
                          (what ``XBeeDevice.open()`` queries: AP, HV, VR, BR, SH, SL, NI,
                          CE, SS, and NP); a value sets a parameter; unknown → status 2
Transmit Request   0x10   answered by 0x8B Transmit Status (0 = success, 0x74 = payload
                          larger than NP); the RF data goes to the air, or is recorded
Receive Packet     0x90   what :meth:`XBeeEmulator.inject` writes (source 64-bit address,
                          16-bit 0xFFFE, options 0x02 = broadcast, RF data)
=================  =====  ===============================================================

It identifies as an XBee SX 868 with DigiMesh firmware (HV 0x3E, VR 0xA003, BR 1), in
API mode 1 (``escaped=True``: API mode 2). :class:`EmulatedAir` connects emulators:
what one transmits reaches every other radio (broadcast) or the addressed one, unless
its ``drop`` hook says the frame is lost — how tests lose an XBee fragment.
"""

from __future__ import annotations

import os
import select
import threading
import tty
from collections.abc import Callable, Mapping
from types import TracebackType

__all__ = [
    "BROADCAST_ADDRESS",
    "DEFAULT_PARAMETERS",
    "EmulatedAir",
    "XBeeEmulator",
    "api_frame",
]

#: 64-bit broadcast address of DigiMesh.
BROADCAST_ADDRESS = 0x000000000000FFFF
_START, _ESCAPE = 0x7E, 0x7D
_NEEDS_ESCAPE = frozenset((0x7E, 0x7D, 0x11, 0x13))
_AT_COMMAND, _AT_QUEUE, _AT_RESPONSE = 0x08, 0x09, 0x88
_TX_REQUEST, _TX_STATUS, _RX_PACKET = 0x10, 0x8B, 0x90
_STATUS_OK, _STATUS_INVALID_COMMAND = 0, 2
_TX_PAYLOAD_TOO_LARGE = 0x74

#: AT parameters of an XBee SX 868 (DigiMesh) as the emulator reports them.
DEFAULT_PARAMETERS: Mapping[str, bytes] = {
    "HV": b"\x3e\x00",  # hardware: XBee SX
    "VR": b"\xa0\x03",  # DigiMesh firmware
    "BR": b"\x01",  # RF data rate (0 would be DigiPoint)
    "CE": b"\x00",  # standard router
    "MT": b"\x00",  # no broadcast retransmissions (the field setting)
    "BH": b"\x01",  # single-hop broadcasts
    "TO": b"\xc0",
    "ID": b"\x7f\xff",
}


def _escape(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        if b in _NEEDS_ESCAPE:
            out += bytes((_ESCAPE, b ^ 0x20))
        else:
            out.append(b)
    return bytes(out)


def api_frame(frame_data: bytes, *, escaped: bool = False) -> bytes:
    """An API frame: 0x7E, uint16 length (big-endian), frame data, checksum."""
    body = len(frame_data).to_bytes(2, "big") + frame_data
    body += bytes((0xFF - (sum(frame_data) & 0xFF),))
    return bytes((_START,)) + (_escape(body) if escaped else body)


class XBeeEmulator:
    """One emulated XBee module on a pty (see the module docstring).

    Args:
        address64: its 64-bit address (SH:SL).
        node_id: its NI string.
        max_payload_bytes: its NP (largest RF payload of one transmit request).
        escaped: API mode 2 (escaped) instead of 1.
        parameters: AT parameters overriding :data:`DEFAULT_PARAMETERS`.
        air: the :class:`EmulatedAir` it transmits into (None: transmissions are only
            recorded in :attr:`transmitted`).
        tx_status: delivery status its Transmit Status frames report (0 = success).
    """

    def __init__(
        self,
        address64: int = 0x0013A20041000001,
        *,
        node_id: str = "SWARMLINK-EMU",
        max_payload_bytes: int = 256,
        escaped: bool = False,
        parameters: Mapping[str, bytes] | None = None,
        air: EmulatedAir | None = None,
        tx_status: int = 0,
    ) -> None:
        if not 0 <= address64 < 1 << 64:
            raise ValueError(f"address64 must fit 64 bits, got {address64}")
        if not 1 <= max_payload_bytes <= 0xFFFF:
            raise ValueError(f"max_payload_bytes must lie in [1, 65535], got {max_payload_bytes}")
        self.address64 = address64
        self.escaped = escaped
        self.tx_status = tx_status
        self.parameters: dict[str, bytes] = dict(DEFAULT_PARAMETERS)
        self.parameters.update(
            {
                "AP": b"\x02" if escaped else b"\x01",
                "SH": (address64 >> 32).to_bytes(4, "big"),
                "SL": (address64 & 0xFFFFFFFF).to_bytes(4, "big"),
                "NI": node_id.encode("ascii"),
                "NP": max_payload_bytes.to_bytes(2, "big"),
            }
        )
        self.parameters.update(parameters or {})
        #: RF data of every transmit request, in order.
        self.transmitted: list[bytes] = []
        #: AT commands received, in order (e.g. ``"HV"``).
        self.at_commands: list[str] = []
        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no newline translation: bytes as they are
        self.port: str = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._air = air
        if air is not None:
            air._attach(self)
        self._thread = threading.Thread(
            target=self._run, name=f"xbee-emu-{address64:x}", daemon=True
        )
        self._thread.start()

    @property
    def max_payload_bytes(self) -> int:
        """Its NP value."""
        return int.from_bytes(self.parameters["NP"], "big")

    # --- host side: writing frames to the XBeeDevice ---------------------------------

    def _write(self, frame_data: bytes) -> None:
        frame = api_frame(frame_data, escaped=self.escaped)
        with self._write_lock:
            view = memoryview(frame)
            while view and not self._stop.is_set():
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:  # pragma: no cover - the pty buffer is full
                    select.select([], [self._master], [], 0.05)
                    continue
                except OSError:
                    return  # closed
                view = view[n:]

    def inject(self, data: bytes, source64: int, *, broadcast: bool = True) -> None:
        """Deliver RF ``data`` from ``source64`` to the host (a 0x90 Receive Packet)."""
        options = 0x02 if broadcast else 0x01
        self._write(
            bytes((_RX_PACKET,))
            + source64.to_bytes(8, "big")
            + b"\xff\xfe"
            + bytes((options,))
            + data
        )

    def wait_transmitted(self, count: int, timeout_s: float) -> bool:
        """Wait until at least ``count`` transmit requests arrived; True if they did."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self.transmitted) >= count, timeout_s)

    # --- module side: reading the host's frames ---------------------------------------

    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                chunk = os.read(self._master, 4096)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            for frame_data in self._frames(buf):
                self._handle(frame_data)

    def _frames(self, buf: bytearray) -> list[bytes]:
        """Complete frames at the front of ``buf`` (consumed); bad ones are skipped."""
        frames = []
        while True:
            start = buf.find(_START)
            if start < 0:
                buf.clear()
                return frames
            del buf[:start]
            raw, consumed = self._unescape(buf)
            if consumed < 0:  # a start delimiter inside the frame: it was cut short
                del buf[:1]
                continue
            if raw is None:
                return frames  # wait for more bytes
            data, checksum = bytes(raw[2:-1]), raw[-1]
            if data and (sum(data) + checksum) & 0xFF == 0xFF:
                frames.append(data)
                del buf[:consumed]
            else:
                del buf[:1]  # not a frame: resync on the next delimiter

    def _unescape(self, buf: bytearray) -> tuple[bytes | None, int]:
        """(length field + frame data + checksum, bytes consumed) of the frame that
        starts ``buf``; (None, 0) if incomplete, (None, -1) if cut by a new delimiter."""
        if not self.escaped:
            if len(buf) < 3:
                return None, 0
            total = 4 + int.from_bytes(buf[1:3], "big")
            return (bytes(buf[1:total]), total) if len(buf) >= total else (None, 0)
        raw = bytearray()
        i = 1
        while i < len(buf):
            b = buf[i]
            if b == _START:
                return None, -1
            if b == _ESCAPE:
                if i + 1 >= len(buf):
                    return None, 0
                raw.append(buf[i + 1] ^ 0x20)
                i += 2
            else:
                raw.append(b)
                i += 1
            if len(raw) >= 3 and len(raw) == 3 + int.from_bytes(raw[:2], "big"):
                return bytes(raw), i
        return None, 0

    def _handle(self, data: bytes) -> None:
        kind = data[0]
        if kind in (_AT_COMMAND, _AT_QUEUE) and len(data) >= 4:
            frame_id, command, value = data[1], data[2:4].decode("ascii", "replace"), data[4:]
            with self._cond:
                self.at_commands.append(command)
            if value:
                self.parameters[command] = bytes(value)
                status, answer = _STATUS_OK, b""
            elif command in ("WR", "AC", "FR"):
                status, answer = _STATUS_OK, b""
            elif command in self.parameters:
                status, answer = _STATUS_OK, self.parameters[command]
            else:
                status, answer = _STATUS_INVALID_COMMAND, b""
            if frame_id:
                self._write(bytes((_AT_RESPONSE, frame_id)) + data[2:4] + bytes((status,)) + answer)
        elif kind == _TX_REQUEST and len(data) >= 14:
            frame_id = data[1]
            dest64 = int.from_bytes(data[2:10], "big")
            rf_data = bytes(data[14:])
            if len(rf_data) > self.max_payload_bytes:
                status = _TX_PAYLOAD_TOO_LARGE
            else:
                status = self.tx_status
                with self._cond:
                    self.transmitted.append(rf_data)
                    self._cond.notify_all()
                if status == 0 and self._air is not None:
                    self._air._transmit(self, dest64, rf_data)
            if frame_id:
                self._write(bytes((_TX_STATUS, frame_id, 0xFF, 0xFE, 0, status, 0)))

    # --- lifetime ---------------------------------------------------------------------

    def close(self) -> None:
        """Stop the module and close the pty (close the XBeeDevice first)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._air is not None:
            self._air._detach(self)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> XBeeEmulator:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"XBeeEmulator(address64=0x{self.address64:016x}, port={self.port!r})"


class EmulatedAir:
    """Connects :class:`XBeeEmulator` radios: a transmission reaches every other radio
    (to the broadcast address) or the addressed one.

    Args:
        drop: ``drop(source64, dest64, rf_data) -> bool``, True to lose that copy.
    """

    def __init__(self, drop: Callable[[int, int, bytes], bool] | None = None) -> None:
        self.drop = drop
        self._radios: list[XBeeEmulator] = []
        self._lock = threading.Lock()
        self._next_address = 0x0013A20041000001

    @property
    def radios(self) -> list[XBeeEmulator]:
        """The radios on this air, in the order they were made."""
        with self._lock:
            return list(self._radios)

    def radio(self, address64: int | None = None, **options: object) -> XBeeEmulator:
        """A new emulator on this air (addresses 0x0013A20041000001, …002, … by default)."""
        if address64 is None:
            with self._lock:
                address64 = self._next_address
                self._next_address += 1
        return XBeeEmulator(address64, air=self, **options)  # type: ignore[arg-type]

    def _attach(self, radio: XBeeEmulator) -> None:
        with self._lock:
            self._radios.append(radio)

    def _detach(self, radio: XBeeEmulator) -> None:
        with self._lock:
            if radio in self._radios:
                self._radios.remove(radio)

    def _transmit(self, source: XBeeEmulator, dest64: int, rf_data: bytes) -> None:
        with self._lock:
            radios = [r for r in self._radios if r is not source]
        for radio in radios:
            if dest64 != BROADCAST_ADDRESS and dest64 != radio.address64:
                continue
            if self.drop is not None and self.drop(source.address64, radio.address64, rf_data):
                continue
            radio.inject(rf_data, source.address64, broadcast=dest64 == BROADCAST_ADDRESS)

    def close(self) -> None:
        """Close every radio still on this air."""
        with self._lock:
            radios = list(self._radios)
        for radio in radios:
            radio.close()
