"""MAVLink 2 framing and signing of the packets robots exchange (issue 10).

A robot's packet (:func:`swarmlink.radio.codec.encode_packet`: 40-byte field header +
Buzz buffer) travels as one *transport frame*: one signed MAVLink 2 ``V2_EXTENSION``
message (id 248) per 249 bytes of packet — one for the field stack's 190-byte budget
(a 230-byte packet), ``⌈n / 249⌉`` (at most :data:`MAX_PARTS` = 8, so packets up to
1992 bytes) for bigger budgets.

Each MAVLink frame (little-endian, as MAVLink)::

    header (10 B)   0xFD, payload length, incompat flags (0x01 = signed), compat flags,
                    seq, sysid, compid, msgid (3 B) = 248
    payload (≤ 254 B, trailing zero bytes truncated as MAVLink 2 does)
                    message_type u16, target_network u8, target_system u8,
                    target_component u8 (targets 0 = broadcast), payload uint8[249]
    checksum (2 B)  CRC-16/MCRF4XX of header[1:] + payload + CRC_EXTRA (8)
    signature (13 B) link_id u8, timestamp u48, signature 6 B =
                    SHA-256(key ‖ header ‖ payload ‖ checksum ‖ link_id ‖ timestamp)[:6]

``message_type`` carries the part layout, so no byte of the packet is trusted to be
padding (``decode_packet`` rejects trailing zeros): bits 0–7 the number of packet bytes
in this part (1–249), bits 8–11 the part index, bits 12–14 the part count − 1 (1–8
parts), bit 15 set — the range MAVLink leaves to local experiments (< 32768 is for
registered extensions), so ``message_type = 0x8000 | bytes`` for a one-part packet.
Parts other than the last hold 249 bytes; the parts of one packet are consecutive frames of
one transport frame with consecutive signing timestamps (which binds them together).

Robot ids are the field header's uint16 sender id: ``sysid = id & 0xFF`` and
``link_id = id >> 8`` (so ids 1–255 are their own MAVLink system id, as in ROSBuzz,
and every id up to 65535 has its own signing stream); ``compid`` is the sending
process's component (default :data:`DEFAULT_COMPONENT_ID`, the onboard computer).
Ids that are multiples of 256 (0 included) give ``sysid = 0``, which generic MAVLink
tools treat as a broadcast address; swarmlink does not care.

Overhead: :data:`FRAME_OVERHEAD_BYTES` = 30 bytes per MAVLink frame (10 header + 5
V2_EXTENSION fields + 2 checksum + 13 signature), so at most 30 bytes on a ≤ 249-byte
packet (fewer when the packet ends in zero bytes, which MAVLink truncates). The
simulator's budget charges the packet only; this is transport overhead on top.

Security (the :class:`Verifier`): authenticity and integrity against anyone without
the 32-byte swarm key — unsigned, forged, tampered (any changed byte), malformed and
replayed frames are rejected and counted by reason. The signature is checked *before*
any replay state changes (pymavlink 2.4.50 records a stream's timestamp first, so one
forged frame with a future timestamp locks the genuine sender out; not here). There is
no confidentiality (packets travel in clear), and every key holder can speak as any
robot: the key is shared by the swarm. Replay protection is per stream
``(sysid, compid, link_id)``: a frame is accepted only if its timestamp is newer than
the last accepted one of its stream, so late (reordered) frames are dropped as replays.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import math
import os
import secrets
import stat
import struct
import time
import warnings
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

from pymavlink.dialects.v20 import common as _mavlink

from swarmlink.errors import SwarmlinkWarning
from swarmlink.transport.base import TransportError

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_MAX_FUTURE_S",
    "DEFAULT_MAX_PAST_S",
    "FRAME_OVERHEAD_BYTES",
    "KEY_BYTES",
    "KEY_ENV",
    "KEY_FILE_ENV",
    "MAVLINK_EPOCH_UNIX_S",
    "MAX_FRAME_BYTES",
    "MAX_PACKET_BYTES",
    "MAX_PARTS",
    "PART_PAYLOAD_BYTES",
    "Accepted",
    "Framer",
    "FramingError",
    "Reject",
    "Rejected",
    "SwarmKey",
    "SwarmKeyError",
    "Verifier",
    "VerifierCounters",
    "frame_parts",
    "framed_size_max",
    "load_swarm_key",
    "mavlink_timestamp",
    "message_frame",
    "peek_sender",
    "robot_stream",
]

# --- constants ---------------------------------------------------------------------------

#: MAVLink message id of V2_EXTENSION.
MSG_ID = _mavlink.MAVLINK_MSG_ID_V2_EXTENSION
_CRC_EXTRA = _mavlink.MAVLink_v2_extension_message.crc_extra
_MAGIC = 0xFD
_IFLAG_SIGNED = 0x01
_HEADER_BYTES = 10
_CRC_BYTES = 2
_SIGNATURE_BLOCK_BYTES = 13
_EXT_FIELD_BYTES = 5  # message_type u16 + three u8 targets
_FULL_PAYLOAD_BYTES = 254
_LOCAL_TYPE = 0x8000  # message_type bit 15: MAVLink's range for local experiments
#: The frame header (magic, length, incompat and compat flags, seq, sysid, compid, the
#: 24-bit message id as 16 + 8 bits), the V2_EXTENSION fields before its payload, the
#: checksum, and link id + 48-bit timestamp (the first 7 bytes of "<BQ").
_FRAME_HEAD = struct.Struct("<BBBBBBBHB")
_EXT_FIELDS = struct.Struct("<HBBB")
_CRC16 = struct.Struct("<H")
_SIGN_HEAD = struct.Struct("<BQ")
#: sysid, compid and the 24-bit message id (header bytes 5–9); the checksum, link id
#: and 48-bit timestamp (as 32 + 16 bits) that follow the payload.
_FRAME_IDS = struct.Struct("<BBHB")
_FRAME_TRAILER = struct.Struct("<HBIH")

#: Packet bytes one V2_EXTENSION frame carries.
PART_PAYLOAD_BYTES = 249
#: Most V2_EXTENSION frames one packet may take.
MAX_PARTS = 8
#: Largest packet a transport frame carries, bytes (8 × 249).
MAX_PACKET_BYTES = MAX_PARTS * PART_PAYLOAD_BYTES
#: Bytes each MAVLink frame adds to the packet bytes it carries (at most).
FRAME_OVERHEAD_BYTES = _HEADER_BYTES + _EXT_FIELD_BYTES + _CRC_BYTES + _SIGNATURE_BLOCK_BYTES
#: Largest transport frame, bytes (8 × 279).
MAX_FRAME_BYTES = MAX_PARTS * (PART_PAYLOAD_BYTES + FRAME_OVERHEAD_BYTES)
#: MAV_COMP_ID_ONBOARD_COMPUTER: the robot process that runs Buzz.
DEFAULT_COMPONENT_ID = 191
#: The MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix seconds.
MAVLINK_EPOCH_UNIX_S = 1_420_070_400
_UNITS_PER_S = 100_000  # signing timestamps count 10 µs
_MAX_TIMESTAMP = (1 << 48) - 1
#: Default bound on how far ahead of the receiver's clock a timestamp may be, seconds.
DEFAULT_MAX_FUTURE_S = 60.0
#: Default bound on how far behind the receiver's clock a *new* stream may start, seconds.
DEFAULT_MAX_PAST_S = 60.0

#: Bytes in a swarm key.
KEY_BYTES = 32
#: Environment variable holding the swarm key as 64 hex digits.
KEY_ENV = "SWARMLINK_SWARM_KEY"
#: Environment variable holding the path of a swarm key file.
KEY_FILE_ENV = "SWARMLINK_SWARM_KEY_FILE"


class FramingError(TransportError, ValueError):
    """A packet that cannot be framed (empty, too large, another robot's header)."""


class SwarmKeyError(TransportError, ValueError):
    """A swarm key that cannot be loaded; the message never contains key material."""


# --- the swarm key -----------------------------------------------------------------------


class SwarmKey:
    """The 32-byte secret shared by a swarm to sign and verify its frames.

    ``repr``/``str`` show only :attr:`key_id`; the secret is never part of any text
    swarmlink produces. Load it with :func:`load_swarm_key` (file or environment) and
    make one with :meth:`generate` + :meth:`save`.
    """

    __slots__ = ("_key_id", "_secret")

    def __init__(self, secret: bytes) -> None:
        if not isinstance(secret, (bytes, bytearray, memoryview)):
            raise SwarmKeyError(f"a swarm key is {KEY_BYTES} bytes, got {type(secret).__name__}")
        raw = bytes(secret)
        if len(raw) != KEY_BYTES:
            raise SwarmKeyError(f"a swarm key is {KEY_BYTES} bytes, got {len(raw)}")
        if raw == bytes(KEY_BYTES):
            raise SwarmKeyError("the swarm key must not be all zero bytes")
        self._secret = raw
        self._key_id = hashlib.sha256(raw).hexdigest()[:16]

    @property
    def key_id(self) -> str:
        """Fingerprint safe to log: the first 8 bytes of SHA-256(key), 16 hex digits."""
        return self._key_id

    def secret_bytes(self) -> bytes:
        """The raw key (only for signing code; never log it)."""
        return self._secret

    @classmethod
    def generate(cls) -> SwarmKey:
        """A fresh random key (``secrets.token_bytes``)."""
        return cls(secrets.token_bytes(KEY_BYTES))

    @classmethod
    def from_hex(cls, text: str, *, source: str = "hex text") -> SwarmKey:
        """A key written as 64 hex digits (whitespace around it ignored)."""
        digits = "".join(str(text).split())
        if len(digits) != 2 * KEY_BYTES:
            raise SwarmKeyError(
                f"swarm key from {source}: expected {2 * KEY_BYTES} hex digits, "
                f"got {len(digits)} characters"
            )
        try:
            raw = bytes.fromhex(digits)
        except ValueError:
            raise SwarmKeyError(
                f"swarm key from {source}: expected {2 * KEY_BYTES} hex digits, "
                "found a character that is not a hex digit"
            ) from None
        try:
            return cls(raw)
        except SwarmKeyError as err:
            raise SwarmKeyError(f"swarm key from {source}: {err}") from None

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> SwarmKey:
        """A key file: exactly 32 raw bytes, or 64 hex digits (a trailing newline is
        fine). Warns (:class:`~swarmlink.errors.SwarmlinkWarning`) if the file is
        readable by group or others."""
        p = Path(path)
        try:
            raw = p.read_bytes()
            mode = p.stat().st_mode
        except OSError as err:
            raise SwarmKeyError(
                f"swarm key file {p}: cannot read it ({err.strerror or type(err).__name__})"
            ) from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            warnings.warn(
                f"swarm key file {p} is accessible by group or others (chmod 600 it)",
                SwarmlinkWarning,
                stacklevel=2,
            )
        if len(raw) == KEY_BYTES:
            try:
                return cls(raw)
            except SwarmKeyError as err:
                raise SwarmKeyError(f"swarm key file {p}: {err}") from None
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise SwarmKeyError(
                f"swarm key file {p}: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} "
                f"hex digits, got {len(raw)} bytes that are not hex text"
            ) from None
        return cls.from_hex(text, source=f"file {p}")

    @classmethod
    def from_env(cls, var: str = KEY_ENV, environ: Mapping[str, str] | None = None) -> SwarmKey:
        """The key in environment variable ``var`` (64 hex digits)."""
        env = os.environ if environ is None else environ
        if var not in env:
            raise SwarmKeyError(f"environment variable {var} is not set")
        return cls.from_hex(env[var], source=f"${var}")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the key as hex to a new file only its owner can read (mode 0600)."""
        p = Path(path)
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as err:
            raise SwarmKeyError(
                f"swarm key file {p}: cannot create it ({err.strerror or type(err).__name__})"
            ) from None
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(self._secret.hex() + "\n")

    def __repr__(self) -> str:
        return f"SwarmKey(key_id={self._key_id!r})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SwarmKey):
            return NotImplemented
        return hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self._key_id)


def load_swarm_key(
    key_file: str | os.PathLike[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
) -> SwarmKey:
    """The swarm key: ``key_file`` if given, else ``$SWARMLINK_SWARM_KEY`` (hex), else
    the file named by ``$SWARMLINK_SWARM_KEY_FILE``; :class:`SwarmKeyError` if none."""
    env = os.environ if environ is None else environ
    if key_file is not None:
        return SwarmKey.from_file(key_file)
    if env.get(KEY_ENV):
        return SwarmKey.from_env(KEY_ENV, env)
    if env.get(KEY_FILE_ENV):
        return SwarmKey.from_file(env[KEY_FILE_ENV])
    raise SwarmKeyError(
        f"no swarm key: set {KEY_ENV} (64 hex digits) or {KEY_FILE_ENV} (a key file), "
        "or pass a key file"
    )


# --- ids, timestamps, sizes --------------------------------------------------------------


def robot_stream(robot_id: int) -> tuple[int, int]:
    """``(sysid, link_id)`` of a robot id in 0..65535 (see the module docstring)."""
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) or not 0 <= robot_id <= 0xFFFF:
        raise FramingError(f"robot_id must be an int in [0, 65535], got {robot_id!r}")
    return robot_id & 0xFF, robot_id >> 8


def mavlink_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 µs units since 2015-01-01) of a Unix time in seconds,
    clamped to [0, 2^48 − 1]."""
    if not math.isfinite(unix_s):
        return 0
    units = math.floor((unix_s - MAVLINK_EPOCH_UNIX_S) * _UNITS_PER_S)
    return min(max(units, 0), _MAX_TIMESTAMP)


def frame_parts(packet_bytes: int) -> int:
    """Number of V2_EXTENSION frames a packet of ``packet_bytes`` bytes takes."""
    return max(1, -(-int(packet_bytes) // PART_PAYLOAD_BYTES))


def framed_size_max(packet_bytes: int) -> int:
    """Upper bound of the transport frame size of a packet, bytes (exact unless a part
    ends in zero bytes): ``packet_bytes + 30 × parts``."""
    return int(packet_bytes) + FRAME_OVERHEAD_BYTES * frame_parts(packet_bytes)


# --- sending -----------------------------------------------------------------------------


class Framer:
    """Frames one robot's packets into signed transport frames.

    Args:
        key: the swarm key.
        robot_id: this robot's id, 0..65535 (its packets' header sender id).
        component_id: MAVLink component id of this process, 0..255.
        clock: Unix time in seconds (``time.time``); signing timestamps are
            ``max(previous + 1, clock())``, so they keep growing after a restart as
            long as the wall clock does.
        check_sender: refuse packets whose field header names another sender.
    """

    def __init__(
        self,
        key: SwarmKey,
        robot_id: int,
        *,
        component_id: int = DEFAULT_COMPONENT_ID,
        clock: Callable[[], float] = time.time,
        check_sender: bool = True,
    ) -> None:
        if not isinstance(key, SwarmKey):
            raise FramingError(f"key must be a SwarmKey, got {type(key).__name__}")
        sysid, link_id = robot_stream(robot_id)
        if (
            isinstance(component_id, bool)
            or not isinstance(component_id, int)
            or not 0 <= component_id <= 0xFF
        ):
            raise FramingError(f"component_id must be an int in [0, 255], got {component_id!r}")
        self.robot_id = robot_id
        self.component_id = component_id
        self.key_id = key.key_id
        self._clock = clock
        self._check_sender = check_sender
        self._secret = key.secret_bytes()
        self._sysid = sysid
        self._link_id = link_id
        # MAVLink's per-sender state: the sequence number and the signing timestamp.
        self._seq = 0
        self._timestamp = 0

    @property
    def next_timestamp(self) -> int:
        """Lowest signing timestamp the next frame may use (10 µs units)."""
        return self._timestamp

    def frame(self, packet: bytes) -> bytes:
        """The signed transport frame of one packet (1..:data:`MAX_PACKET_BYTES` bytes)."""
        if not isinstance(packet, (bytes, bytearray, memoryview)):
            raise TypeError(f"packet must be bytes, got {type(packet).__name__}")
        data = bytes(packet)
        if not data:
            raise FramingError("cannot frame an empty packet")
        if len(data) > MAX_PACKET_BYTES:
            raise FramingError(
                f"packet of {len(data)} bytes exceeds the {MAX_PACKET_BYTES}-byte maximum "
                f"({MAX_PARTS} MAVLink frames of {PART_PAYLOAD_BYTES} bytes)"
            )
        if self._check_sender:
            sender = int.from_bytes(data[:2], "big") if len(data) >= 2 else None
            if sender != self.robot_id:
                raise FramingError(
                    f"packet header says sender {sender}, this framer sends as robot "
                    f"{self.robot_id}"
                )
        count = frame_parts(len(data))
        timestamp = max(self._timestamp, mavlink_timestamp(self._clock()), 1)
        if timestamp + count > _MAX_TIMESTAMP:
            self._timestamp = timestamp
            raise FramingError("the signing timestamp would overflow its 48 bits")
        # What pymavlink's MAVLink_v2_extension_message(...).pack(mav) writes with signing
        # on (a test compares the two byte for byte), without building a message object
        # per frame: header, payload less its trailing zeros, CRC, link id + timestamp,
        # and the first 6 bytes of SHA-256(key ‖ all of that).
        seq, sysid, compid, link_id = self._seq, self._sysid, self.component_id, self._link_id
        out = bytearray()
        for index in range(count):
            part = data[index * PART_PAYLOAD_BYTES : (index + 1) * PART_PAYLOAD_BYTES]
            message_type = _LOCAL_TYPE | ((count - 1) << 12) | (index << 8) | len(part)
            # message_type's high byte is ≥ 0x80, so the stripped payload keeps ≥ 2 bytes
            # (MAVLink 2 strips trailing zeros down to one byte at most).
            payload = _EXT_FIELDS.pack(message_type, 0, 0, 0) + part
            signed = v2_frame(payload, seq, sysid, compid, MSG_ID, _CRC_EXTRA_BYTE, _IFLAG_SIGNED)
            signed += _SIGN_HEAD.pack(link_id, timestamp)[:7]
            out += signed
            out += hashlib.sha256(self._secret + signed).digest()[:6]
            timestamp += 1
            seq = (seq + 1) % 256
        self._seq, self._timestamp = seq, timestamp
        return bytes(out)

    def __repr__(self) -> str:
        return (
            f"Framer(robot_id={self.robot_id}, component_id={self.component_id}, "
            f"key_id={self.key_id!r})"
        )


# --- receiving ---------------------------------------------------------------------------


class Reject(StrEnum):
    """Why the :class:`Verifier` rejected a frame (checked in this order)."""

    MALFORMED = "malformed"  #: not MAVLink 2 frames: bad magic/flags/length, trailing bytes
    UNSIGNED = "unsigned"  #: a MAVLink 2 frame without signature
    WRONG_MESSAGE = "wrong_message"  #: another message id than V2_EXTENSION (248)
    BAD_CRC = "bad_crc"  #: checksum mismatch (bit errors or tampering)
    BAD_SIGNATURE = "bad_signature"  #: forged, tampered, or signed with another key
    BAD_PAYLOAD = "bad_payload"  #: signed, but not a part layout swarmlink produces
    SENDER_MISMATCH = "sender_mismatch"  #: packet header sender ≠ the frame's robot id
    FUTURE = "future"  #: timestamp beyond the receiver's clock + max_future_s
    STALE = "stale"  #: a new stream starting before the receiver's clock − max_past_s
    REPLAY = "replay"  #: timestamp not newer than the stream's last accepted one


@dataclass(frozen=True)
class Accepted:
    """A verified packet.

    Attributes:
        packet: the packet bytes (as given to :meth:`Framer.frame`).
        sender_id: the sending robot's id (``link_id << 8 | sysid``).
        component_id: the sender's MAVLink component id.
        timestamp: signing timestamp of its last part, 10 µs units since 2015-01-01.
        parts: number of MAVLink frames it took.
    """

    packet: bytes
    sender_id: int
    component_id: int
    timestamp: int
    parts: int

    ok = True

    @property
    def timestamp_unix_s(self) -> float:
        """The signing timestamp as Unix seconds."""
        return MAVLINK_EPOCH_UNIX_S + self.timestamp / _UNITS_PER_S


@dataclass(frozen=True)
class Rejected:
    """A frame the verifier refused: the reason and a one-line detail."""

    reason: Reject
    detail: str

    ok = False


@dataclass
class VerifierCounters:
    """Frames a :class:`Verifier` saw: ``accepted`` and ``rejected[reason]``."""

    accepted: int = 0
    rejected: Counter[Reject] = field(default_factory=Counter)

    def __getitem__(self, reason: Reject | str) -> int:
        return self.rejected[Reject(reason)]

    @property
    def total_rejected(self) -> int:
        """Frames rejected for any reason."""
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, int]:
        """``{"accepted": n, "<reason>": n, …}`` with every reason (zeros included)."""
        out = {"accepted": self.accepted}
        out.update({r.value: self.rejected[r] for r in Reject})
        return out


class _Part(NamedTuple):
    """One parsed MAVLink frame of a transport frame (a tuple: built per frame, and a
    frozen dataclass's ``__init__`` cost ~2 µs of the ~11 µs a frame takes)."""

    sysid: int
    compid: int
    link_id: int
    timestamp: int
    length: int
    index: int
    count: int
    data: bytes


class _Refused(Exception):
    def __init__(self, reason: Reject, detail: str) -> None:
        self.reason = reason
        self.detail = detail


#: The CRC-16/MCRF4XX function pymavlink's x25crc runs when fastcrc is installed (None
#: otherwise): called directly, without x25crc's object and type checks (~1.5 µs).
_MCRF4XX = getattr(_mavlink, "mcrf4xx", None)
#: Whether :func:`frame_crc` runs fastcrc's C checksum (else pymavlink's Python one).
FAST_CRC = _MCRF4XX is not None
_CRC_EXTRA_BYTE = bytes((_CRC_EXTRA,))


def frame_crc(data: bytes, crc_extra: bytes) -> int:
    """MAVLink's checksum of ``data`` (header[1:] + payload) with the message's
    CRC_EXTRA byte."""
    if _MCRF4XX is not None:
        return _MCRF4XX(data + crc_extra, 0xFFFF)
    return _mavlink.x25crc(data + crc_extra).crc


def _crc(data: bytes) -> int:
    """MAVLink's checksum of ``data`` (header[1:] + payload) with V2_EXTENSION's CRC_EXTRA."""
    return frame_crc(data, _CRC_EXTRA_BYTE)


def v2_frame(
    payload: bytes,
    seq: int,
    sysid: int,
    compid: int,
    msgid: int,
    crc_extra: bytes,
    incompat_flags: int = 0,
) -> bytes:
    """One MAVLink 2 frame up to its checksum, as pymavlink's ``pack`` writes it: header,
    the payload less its trailing zeros (one byte kept at least), and the checksum. A
    signed frame (``incompat_flags`` 1) still needs its signature block appended."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    frame = (
        _FRAME_HEAD.pack(
            _MAGIC, plen, incompat_flags, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16
        )
        + payload[:plen]
    )
    return frame + _CRC16.pack(frame_crc(frame[1:], crc_extra))


@functools.cache
def _message_layout(msg_cls: type) -> tuple[struct.Struct, tuple[int, ...], int, bytes]:
    """(payload struct, constructor index per wire field, msgid, CRC_EXTRA byte)."""
    if any(msg_cls.array_lengths):
        raise TypeError(f"{msg_cls.__name__} has array fields: pack it with pymavlink")
    order = tuple(msg_cls.fieldnames.index(name) for name in msg_cls.ordered_fieldnames)
    return msg_cls.unpacker, order, msg_cls.id, bytes((msg_cls.crc_extra,))


def message_frame(msg_cls: type, mav: _mavlink.MAVLink, *fields: float) -> bytes:
    """``msg_cls(*fields).pack(mav)`` for an unsigned link and a message of scalar
    fields (in the constructor's order), packed with struct: the same bytes (tests bind
    the two) without pymavlink's message object (~5× less CPU with fastcrc). Like
    ``pack``, it leaves ``mav.seq`` as it is."""
    if mav.signing.sign_outgoing:
        raise ValueError("message_frame writes unsigned frames: pack with pymavlink to sign")
    unpacker, order, msgid, crc_extra = _message_layout(msg_cls)
    payload = unpacker.pack(*[fields[i] for i in order])
    return v2_frame(payload, mav.seq, mav.srcSystem, mav.srcComponent, msgid, crc_extra)


class Verifier:
    """Accepts genuine, fresh transport frames and counts the rest by :class:`Reject`.

    The order of checks: structure → signature (constant-time compare) → part layout →
    sender → clock bounds → replay; the per-stream replay state changes only for a frame
    that passed everything, so nothing a key-less sender does (a forged frame with a
    future timestamp included) affects what a genuine sender gets accepted.

    Args:
        key: the swarm key.
        max_future_s: reject timestamps more than this many seconds ahead of ``clock``
            (so a sender whose clock jumped ahead cannot lock its own stream for that
            long); ``None`` = no bound (simulated clocks).
        max_past_s: reject a *new* stream whose first timestamp is more than this many
            seconds behind ``clock`` (bounds what can be replayed to a receiver that
            restarted and lost its state; MAVLink's rule of one minute); ``None`` = no
            bound. A sender that restarts keeps its stream: its wall-clock timestamps
            stay newer than what was accepted before.
        clock: Unix time in seconds.
        check_sender: require the packet's header sender id (first two bytes, big-endian)
            to equal the frame's robot id.
    """

    def __init__(
        self,
        key: SwarmKey,
        *,
        max_future_s: float | None = DEFAULT_MAX_FUTURE_S,
        max_past_s: float | None = DEFAULT_MAX_PAST_S,
        clock: Callable[[], float] = time.time,
        check_sender: bool = True,
    ) -> None:
        if not isinstance(key, SwarmKey):
            raise SwarmKeyError(f"key must be a SwarmKey, got {type(key).__name__}")
        for name, value in (("max_future_s", max_future_s), ("max_past_s", max_past_s)):
            if value is not None and not (
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0
            ):
                raise TransportError(f"{name} must be None or a number ≥ 0, got {value!r}")
        self.key_id = key.key_id
        self._secret = key.secret_bytes()
        self._max_future = None if max_future_s is None else round(max_future_s * _UNITS_PER_S)
        self._max_past = None if max_past_s is None else round(max_past_s * _UNITS_PER_S)
        self._clock = clock
        self._check_sender = check_sender
        self._streams: dict[tuple[int, int, int], int] = {}
        self.counters = VerifierCounters()

    def last_timestamp(
        self, sender_id: int, component_id: int = DEFAULT_COMPONENT_ID
    ) -> int | None:
        """Last accepted timestamp of a sender's stream, or None if none was accepted."""
        sysid, link_id = robot_stream(sender_id)
        return self._streams.get((sysid, component_id, link_id))

    def verify(self, frame: bytes) -> Accepted | Rejected:
        """Check one transport frame; never raises on its content."""
        if not isinstance(frame, (bytes, bytearray, memoryview)):
            raise TypeError(f"frame must be bytes, got {type(frame).__name__}")
        data = bytes(frame)
        try:
            result = self._verify(data)
        except _Refused as refused:
            self.counters.rejected[refused.reason] += 1
            return Rejected(refused.reason, refused.detail)
        self.counters.accepted += 1
        return result

    def _verify(self, data: bytes) -> Accepted:
        if len(data) > MAX_FRAME_BYTES:
            raise _Refused(
                Reject.MALFORMED, f"{len(data)} bytes exceed the {MAX_FRAME_BYTES}-byte maximum"
            )
        parts: list[_Part] = []
        pos = 0
        while pos < len(data) or not parts:
            if len(parts) == MAX_PARTS:
                raise _Refused(Reject.MALFORMED, f"more than {MAX_PARTS} MAVLink frames")
            part, pos = self._parse(data, pos)
            parts.append(part)
        first, last = parts[0], parts[-1]
        count = first.count
        for i, part in enumerate(parts):
            if part.index != i or part.count != count:
                raise _Refused(Reject.BAD_PAYLOAD, f"frame {i} is part {part.index}/{part.count}")
            if (part.sysid, part.compid, part.link_id) != (
                first.sysid,
                first.compid,
                first.link_id,
            ):
                raise _Refused(Reject.BAD_PAYLOAD, "parts from different streams")
            if part.timestamp != first.timestamp + i:
                raise _Refused(Reject.BAD_PAYLOAD, "parts with non-consecutive timestamps")
            if i < count - 1 and part.length != PART_PAYLOAD_BYTES:
                raise _Refused(Reject.BAD_PAYLOAD, f"part {i} of {count} is not full")
        if len(parts) != count:
            raise _Refused(Reject.BAD_PAYLOAD, f"{len(parts)} of {count} parts")
        packet = first.data if count == 1 else b"".join(p.data for p in parts)
        sender = (first.link_id << 8) | first.sysid
        if self._check_sender:
            claimed = int.from_bytes(packet[:2], "big") if len(packet) >= 2 else None
            if claimed != sender:
                raise _Refused(
                    Reject.SENDER_MISMATCH, f"frame from robot {sender} carries {claimed}'s packet"
                )
        stream = (first.sysid, first.compid, first.link_id)
        now = mavlink_timestamp(self._clock())
        if self._max_future is not None and last.timestamp > now + self._max_future:
            ahead = (last.timestamp - now) / _UNITS_PER_S
            raise _Refused(Reject.FUTURE, f"timestamp {ahead:.3f} s ahead of this clock")
        previous = self._streams.get(stream)
        if previous is None:
            if self._max_past is not None and first.timestamp < now - self._max_past:
                behind = (now - first.timestamp) / _UNITS_PER_S
                raise _Refused(
                    Reject.STALE, f"new stream of robot {sender} starts {behind:.3f} s ago"
                )
        elif first.timestamp <= previous:
            raise _Refused(
                Reject.REPLAY,
                f"timestamp {first.timestamp} ≤ last accepted {previous} of robot {sender}",
            )
        self._streams[stream] = last.timestamp
        return Accepted(packet, sender, first.compid, last.timestamp, count)

    def _parse(self, data: bytes, pos: int) -> tuple[_Part, int]:
        """One signed V2_EXTENSION frame at ``data[pos:]``; its part and the next offset."""
        left = len(data) - pos
        if left < 3:
            raise _Refused(Reject.MALFORMED, f"truncated: {left} bytes at offset {pos}")
        if data[pos] != _MAGIC:
            raise _Refused(
                Reject.MALFORMED, f"byte 0x{data[pos]:02x} at offset {pos} is not MAVLink 2's 0xfd"
            )
        plen, incompat = data[pos + 1], data[pos + 2]
        if incompat & ~_IFLAG_SIGNED:
            raise _Refused(Reject.MALFORMED, f"unknown incompat flags 0x{incompat:02x}")
        if not incompat & _IFLAG_SIGNED:
            raise _Refused(Reject.UNSIGNED, "MAVLink frame without signature")
        crc_at = pos + _HEADER_BYTES + plen
        sig_at = crc_at + _CRC_BYTES
        end = sig_at + _SIGNATURE_BLOCK_BYTES
        if end > len(data):
            raise _Refused(
                Reject.MALFORMED, f"truncated: frame at offset {pos} needs {end - pos} bytes"
            )
        # The whole frame is there: its fields in two struct calls, not byte by byte.
        sysid, compid, msg_low, msg_high = _FRAME_IDS.unpack_from(data, pos + 5)
        msgid = msg_low | (msg_high << 16)
        if msgid != MSG_ID:
            raise _Refused(Reject.WRONG_MESSAGE, f"message id {msgid}, expected {MSG_ID}")
        crc, link_id, stamp_low, stamp_high = _FRAME_TRAILER.unpack_from(data, crc_at)
        if _crc(data[pos + 1 : crc_at]) != crc:
            raise _Refused(Reject.BAD_CRC, f"checksum mismatch in frame at offset {pos}")
        expected = hashlib.sha256(self._secret + data[pos : sig_at + 7]).digest()[:6]
        if not hmac.compare_digest(expected, data[sig_at + 7 : end]):
            raise _Refused(Reject.BAD_SIGNATURE, f"signature mismatch in frame at offset {pos}")
        # Authentic from here on: decode the V2_EXTENSION fields (zero-padded, as MAVLink).
        if plen > _FULL_PAYLOAD_BYTES or plen < 1:
            raise _Refused(Reject.BAD_PAYLOAD, f"payload of {plen} bytes")
        body = data[pos + _HEADER_BYTES : crc_at].ljust(_FULL_PAYLOAD_BYTES, b"\x00")
        message_type = body[0] | (body[1] << 8)
        length, index = message_type & 0xFF, (message_type >> 8) & 0xF
        count = ((message_type >> 12) & 0x7) + 1
        if body[2:5] != b"\x00\x00\x00":
            raise _Refused(Reject.BAD_PAYLOAD, "frame addressed to a target (swarmlink broadcasts)")
        if (
            not message_type & _LOCAL_TYPE
            or not 1 <= length <= PART_PAYLOAD_BYTES
            or index >= count
        ):
            raise _Refused(Reject.BAD_PAYLOAD, f"message_type 0x{message_type:04x}")
        after = _EXT_FIELD_BYTES + length
        padding = body[after:]
        if padding.count(0) != len(padding):  # (bytes.count is C; any() iterates)
            raise _Refused(Reject.BAD_PAYLOAD, "non-zero bytes after the part")
        timestamp = stamp_low | (stamp_high << 32)
        part = _Part(sysid, compid, link_id, timestamp, length, index, count, body[5:after])
        return part, end

    def __repr__(self) -> str:
        return f"Verifier(key_id={self.key_id!r}, streams={len(self._streams)})"


def peek_sender(frame: bytes) -> int | None:
    """The robot id a frame *claims* (``link_id << 8 | sysid`` of its first MAVLink frame),
    without verifying anything — for routing (e.g. a simulated air); None if the bytes
    are not a signed MAVLink 2 frame."""
    data = bytes(frame)
    if len(data) < 3 or data[0] != _MAGIC or not data[2] & _IFLAG_SIGNED:
        return None
    sig_at = _HEADER_BYTES + data[1] + _CRC_BYTES
    if len(data) < sig_at + _SIGNATURE_BLOCK_BYTES:
        return None
    return (data[sig_at] << 8) | data[5]
