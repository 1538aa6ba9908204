"""Buzz-like message serialisation and the packet format (SPEC §8).

Values (``BuzzValue``) follow Buzz's ``buzzobj_serialize`` (big-endian, as Buzz's
``htons``/``htonl``); every object starts with a 1-byte type code:

=========  ====  =====================================================  =============
Python     code  layout after the type byte                             size (bytes)
=========  ====  =====================================================  =============
``None``   0     —                                                      1
``int``    1     int32                                                  5
``float``  2     int32 mantissa, int32 exponent (Buzz ``frexpf`` form)  9
``str``    3     uint16 length ``n`` + ``n`` UTF-8 bytes (no NUL)       3 + n
``dict``   4     uint8 count + count × (key object, value object)      2 + Σ pairs
``bytes``  16    uint16 length ``n`` + ``n`` raw bytes                  3 + n
=========  ====  =====================================================  =============

Floats are 32-bit in Buzz: a Python float is first rounded to float32, then split as
``v = f·2^e`` with ``|f| ∈ [0.5, 1)`` and stored as ``mant = ±(int((|f| − 0.5)·2^32) + 1)``
(0 for zero) and ``e``, bit-compatible with ``buzzmsg_serialize_float``. Decoding is exact
for what was encoded, so a round trip has relative error ≤ 2^-24 (float32 rounding).
Table keys are ``int`` or ``str`` (serialised in ``dict`` order; at most 255 entries).

``bytes`` is not a Buzz type (Buzz has codes 0–6; 5 and 6 are closures and userdata,
never sent): Buzz strings are C strings, so they cannot hold the NUL bytes every
compact binary row (:mod:`swarmlink.radio.compact`) contains, and no NUL-free encoding
of ``n`` arbitrary bytes fits in ``n`` bytes. The binary string costs exactly what the
simulator charges a compact payload (``3 + n``, a string's cost) and is what
:mod:`swarmlink.radio.wire` puts on the wire for those payloads.

A *broadcast message* (``neighbors.broadcast(topic, value)``) is the message-type byte
(0 = broadcast) + the topic as a string object + the value object:
``size = 1 + (3 + len(topic)) + size(value)``. ``"24floatcounter"`` with a float is
1 + 17 + 9 = 27 bytes; ``"24secondhop"`` with ``",,25,26"`` is 1 + 14 + 10 = 25 bytes
(``19 + 3k`` for k two-digit ids).

A *packet* is what one robot sends in one step (one XBee frame when it fits)::

    packet header (PACKET_HEADER_BYTES = 40):
        uint16 sender id, uint16 packet number (mod 2^16), uint32 CRC-32 of all other bytes,
        float64 send time (s), float64 latitude (deg), float64 longitude (deg),
        float64 altitude (m)
    Buzz buffer (its size is what MAX_MSG_SIZE caps, default 190 bytes):
        uint16 buffer length in bytes (header included), uint16 message count,
        then per message: uint16 length + the message bytes

The 40-byte header matches the five 64-bit words ROSBuzz puts before the Buzz buffer
(type/number/time word, send time, lat, lon, alt); here the sender id and a CRC-32 take
the type/time slots. The CRC stands in for the XBee frame checksum and the radio's own
CRC: a corrupt or truncated packet raises :class:`CorruptPacketError`, never wrong data.
Unlike ROSBuzz, the buffer is not padded to 8-byte words.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.errors import SwarmlinkError

__all__ = [
    "BROADCAST_OVERHEAD",
    "BUFFER_HEADER_BYTES",
    "FLOAT_SIZE",
    "INT_SIZE",
    "MESSAGE_LENGTH_BYTES",
    "NIL_SIZE",
    "PACKET_HEADER_BYTES",
    "STRING_OVERHEAD",
    "TABLE_OVERHEAD",
    "BuzzValue",
    "CorruptPacketError",
    "Message",
    "Packet",
    "PacketHeader",
    "broadcast_size",
    "buffer_size",
    "decimal_digits",
    "decode_message",
    "decode_packet",
    "decode_value",
    "encode_message",
    "encode_packet",
    "encode_value",
    "float_message_size",
    "float_table_message_size",
    "float_table_size",
    "frame_size",
    "id_topic_nbytes",
    "int_message_size",
    "message_size",
    "neighbor_list_nchars",
    "string_message_size",
    "topic_nbytes",
    "value_size",
]

BuzzValue = Union[None, int, float, str, bytes, "dict[int | str, BuzzValue]"]

TYPE_NIL = 0
TYPE_INT = 1
TYPE_FLOAT = 2
TYPE_STRING = 3
TYPE_TABLE = 4
TYPE_BYTES = 16  # swarmlink's binary string (not a Buzz type; see the module docstring)
MSG_BROADCAST = 0

#: Serialized sizes of Buzz objects (type byte included).
NIL_SIZE = 1
INT_SIZE = 5
FLOAT_SIZE = 9
STRING_OVERHEAD = 3  # + n bytes
TABLE_OVERHEAD = 2  # + the pairs
#: A broadcast message adds its type byte to the topic and value objects.
BROADCAST_OVERHEAD = 1
#: Buzz buffer header (length + count) and per-message length prefix.
BUFFER_HEADER_BYTES = 4
MESSAGE_LENGTH_BYTES = 2
PACKET_HEADER_BYTES = 40

_MAX_TABLE_ENTRIES = 255
_MAX_STRING_BYTES = 0xFFFF
_MAX_DEPTH = 16
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
# Buzz computes `nf * 2.0f * MAX_MANTISSA` in float32, where MAX_MANTISSA = 2147483646
# rounds to 2^31; using the rounded value keeps the mantissas bit-identical to Buzz's.
_MANTISSA_SCALE = 2.0 * float(np.float32(2147483646))  # = 2^32
_BUF_HEADER = struct.Struct(">HH")
#: Packet header + Buzz buffer header, read in one call.
_PACKET_HEAD = struct.Struct(">HHIddddHH")
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
#: The packet's sender id and number; what follows the CRC up to the first message.
_IDS = struct.Struct(">HH")
_PACKET_FIELDS = struct.Struct(">ddddHH")
_I32 = struct.Struct(">i")
_F32 = struct.Struct(">f")
_FLOAT_BODY = struct.Struct(">ii")
_CRC_START = 8


class CorruptPacketError(SwarmlinkError, ValueError):
    """Raised when bytes are not a well-formed message or packet (truncated, bit errors)."""


# ---------------------------------------------------------------------------------------
# Values


def _float32(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"Buzz floats must be finite, got {value!r}")
    try:
        return _F32.unpack(_F32.pack(value))[0]
    except OverflowError:
        raise ValueError(f"{value!r} is outside the float32 range of Buzz floats") from None


def _float_words(value: float) -> tuple[int, int]:
    """Buzz's (mantissa, exponent) of a float32 value (``buzzmsg_serialize_float``)."""
    frac, exp = math.frexp(value)
    nf = abs(frac) - 0.5
    if nf < 0.0:
        return 0, exp
    mant = int(nf * _MANTISSA_SCALE) + 1
    return (-mant if value < 0 else mant), exp


def _float_from_words(mant: int, exp: int) -> float:
    """Inverse of :func:`_float_words`; raises on words no encoder produces."""
    if mant == 0:
        value = 0.0
    else:
        # float32 arithmetic, as buzzmsg_deserialize_float.
        frac = np.float32(abs(mant) - 1) / np.float32(_MANTISSA_SCALE) + np.float32(0.5)
        try:
            value = math.ldexp(float(frac), exp)
        except OverflowError:
            raise CorruptPacketError("float exponent out of range") from None
        value = -value if mant < 0 else value
    # Only canonical words decode: anything else is a transmission error.
    try:
        canonical = _float_words(_float32(value))
    except ValueError:
        raise CorruptPacketError("float out of float32 range") from None
    if canonical != (mant, exp):
        raise CorruptPacketError("non-canonical float encoding")
    return value


def _check_depth(depth: int) -> None:
    if depth > _MAX_DEPTH:
        raise ValueError(f"tables nest deeper than {_MAX_DEPTH} levels")


def _string_bytes(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\x00" in raw:
        raise ValueError("Buzz strings are C strings: NUL characters are not allowed")
    if len(raw) > _MAX_STRING_BYTES:
        raise ValueError(f"string of {len(raw)} bytes exceeds Buzz's uint16 length")
    return raw


def _blob_bytes(value: bytes | bytearray) -> bytes:
    raw = bytes(value)
    if len(raw) > _MAX_STRING_BYTES:
        raise ValueError(f"binary string of {len(raw)} bytes exceeds its uint16 length")
    return raw


def _value_size(value: object, depth: int) -> int:
    _check_depth(depth)
    if value is None:
        return NIL_SIZE
    if isinstance(value, bool):
        raise TypeError("bool is not a Buzz type; pass an int")
    if isinstance(value, (int, np.integer)):
        if not _INT32_MIN <= int(value) <= _INT32_MAX:
            raise ValueError(f"Buzz ints are int32, {value} is out of range")
        return INT_SIZE
    if isinstance(value, (float, np.floating)):
        _float32(float(value))
        return FLOAT_SIZE
    if isinstance(value, str):
        return STRING_OVERHEAD + len(_string_bytes(value))
    if isinstance(value, (bytes, bytearray)):
        return STRING_OVERHEAD + len(_blob_bytes(value))
    if isinstance(value, Mapping):
        if len(value) > _MAX_TABLE_ENTRIES:
            raise ValueError(f"Buzz tables carry at most {_MAX_TABLE_ENTRIES} entries")
        total = TABLE_OVERHEAD
        for key, item in value.items():
            if isinstance(key, bool) or not isinstance(key, (int, np.integer, str)):
                raise TypeError(f"table keys must be int or str, got {type(key).__name__}")
            total += _value_size(key, depth + 1) + _value_size(item, depth + 1)
        return total
    raise TypeError(f"{type(value).__name__} is not a Buzz value (None/int/float/str/bytes/dict)")


def value_size(value: BuzzValue) -> int:
    """Serialized size in bytes of a Buzz value (same as ``len(encode_value(value))``)."""
    return _value_size(value, 0)


def _encode_into(out: bytearray, value: object, depth: int) -> None:
    _check_depth(depth)
    if value is None:
        out.append(TYPE_NIL)
    elif isinstance(value, bool):
        raise TypeError("bool is not a Buzz type; pass an int")
    elif isinstance(value, (int, np.integer)):
        if not _INT32_MIN <= int(value) <= _INT32_MAX:
            raise ValueError(f"Buzz ints are int32, {value} is out of range")
        out.append(TYPE_INT)
        out += _I32.pack(int(value))
    elif isinstance(value, (float, np.floating)):
        out.append(TYPE_FLOAT)
        out += _FLOAT_BODY.pack(*_float_words(_float32(float(value))))
    elif isinstance(value, str):
        raw = _string_bytes(value)
        out.append(TYPE_STRING)
        out += _U16.pack(len(raw))
        out += raw
    elif isinstance(value, (bytes, bytearray)):
        raw = _blob_bytes(value)
        out.append(TYPE_BYTES)
        out += _U16.pack(len(raw))
        out += raw
    elif isinstance(value, Mapping):
        if len(value) > _MAX_TABLE_ENTRIES:
            raise ValueError(f"Buzz tables carry at most {_MAX_TABLE_ENTRIES} entries")
        out.append(TYPE_TABLE)
        out.append(len(value))
        for key, item in value.items():
            if isinstance(key, bool) or not isinstance(key, (int, np.integer, str)):
                raise TypeError(f"table keys must be int or str, got {type(key).__name__}")
            _encode_into(out, key, depth + 1)
            _encode_into(out, item, depth + 1)
    else:
        raise TypeError(
            f"{type(value).__name__} is not a Buzz value (None/int/float/str/bytes/dict)"
        )


def encode_value(value: BuzzValue) -> bytes:
    """Buzz serialisation of one value (see the module table)."""
    out = bytearray()
    _encode_into(out, value, 0)
    return bytes(out)


def _truncated(n: int, pos: int, end: int) -> CorruptPacketError:
    return CorruptPacketError(f"truncated: need {n} bytes at offset {pos}, only {end - pos} left")


def _read_value(data: bytes, pos: int, end: int, depth: int = 0) -> tuple[BuzzValue, int]:
    """The value at ``data[pos:end]`` and the offset after it; every failure is a
    CorruptPacketError. Bounds are checked on plain offsets (no reader object: a
    receiver reads every neighbour's packet every step, and per-byte method calls were
    most of the cost)."""
    if depth > _MAX_DEPTH:
        raise CorruptPacketError(f"tables nest deeper than {_MAX_DEPTH} levels")
    if pos >= end:
        raise _truncated(1, pos, end)
    kind = data[pos]
    pos += 1
    if kind == TYPE_BYTES or kind == TYPE_STRING:
        if pos + 2 > end:
            raise _truncated(2, pos, end)
        stop = pos + 2 + ((data[pos] << 8) | data[pos + 1])
        if stop > end:
            raise _truncated(stop - pos - 2, pos + 2, end)
        raw = data[pos + 2 : stop]
        if kind == TYPE_BYTES:
            return raw, stop
        if b"\x00" in raw:
            raise CorruptPacketError("NUL byte inside a string")
        try:
            return raw.decode("utf-8"), stop
        except UnicodeDecodeError:
            raise CorruptPacketError("string is not valid UTF-8") from None
    if kind == TYPE_FLOAT:
        if pos + 8 > end:
            raise _truncated(8, pos, end)
        return _float_from_words(*_FLOAT_BODY.unpack_from(data, pos)), pos + 8
    if kind == TYPE_NIL:
        return None, pos
    if kind == TYPE_INT:
        if pos + 4 > end:
            raise _truncated(4, pos, end)
        return _I32.unpack_from(data, pos)[0], pos + 4
    if kind == TYPE_TABLE:
        if pos >= end:
            raise _truncated(1, pos, end)
        count = data[pos]
        pos += 1
        table: dict[int | str, BuzzValue] = {}
        for _ in range(count):
            key, pos = _read_value(data, pos, end, depth + 1)
            if not isinstance(key, (int, str)):
                raise CorruptPacketError(f"table key of type {type(key).__name__}")
            if key in table:
                raise CorruptPacketError(f"duplicate table key {key!r}")
            table[key], pos = _read_value(data, pos, end, depth + 1)
        return table, pos
    raise CorruptPacketError(f"unknown Buzz type code {kind}")


def decode_value(data: bytes) -> BuzzValue:
    """Inverse of :func:`encode_value`; the bytes must hold exactly one value."""
    data = bytes(data)
    value, pos = _read_value(data, 0, len(data))
    if pos != len(data):
        raise CorruptPacketError(f"{len(data) - pos} trailing bytes after the value")
    return value


# ---------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True)
class Message:
    """One ``neighbors.broadcast(topic, value)`` message."""

    topic: str
    value: BuzzValue


def _check_topic(topic: object) -> str:
    if not isinstance(topic, str):
        raise TypeError(f"topic must be a str, got {type(topic).__name__}")
    return topic


def message_size(topic: str, value: BuzzValue) -> int:
    """Bytes of a broadcast message: ``1 + (3 + len(topic)) + value_size(value)``."""
    return BROADCAST_OVERHEAD + value_size(_check_topic(topic)) + value_size(value)


def encode_message(topic: str, value: BuzzValue) -> bytes:
    """Serialize a broadcast message (type byte, topic string object, value object)."""
    out = bytearray(_message_head(_check_topic(topic)))
    _encode_into(out, value, 0)
    return bytes(out)


@functools.lru_cache(maxsize=256)
def _message_head(topic: str) -> bytes:
    # The same few topics go out every step: their type byte + string object, once.
    out = bytearray([MSG_BROADCAST])
    _encode_into(out, topic, 0)
    return bytes(out)


def _read_message(data: bytes, pos: int, end: int) -> tuple[str, BuzzValue, int]:
    """``(topic, value, next offset)`` of the broadcast message at ``data[pos:end]``."""
    if pos >= end:
        raise _truncated(1, pos, end)
    if data[pos] != MSG_BROADCAST:
        raise CorruptPacketError(f"unknown message type {data[pos]} (only broadcast = 0)")
    topic, pos = _read_value(data, pos + 1, end)
    if not isinstance(topic, str):
        raise CorruptPacketError("message topic is not a string")
    value, pos = _read_value(data, pos, end)
    return topic, value, pos


def decode_message(data: bytes) -> Message:
    """Inverse of :func:`encode_message`; the bytes must hold exactly one message."""
    data = bytes(data)
    topic, value, pos = _read_message(data, 0, len(data))
    if pos != len(data):
        raise CorruptPacketError(f"{len(data) - pos} trailing bytes after the message")
    return Message(topic, value)


# ---------------------------------------------------------------------------------------
# Packets


@dataclass(frozen=True)
class PacketHeader:
    """What every packet carries besides the Buzz buffer (SPEC §8 packet framing).

    Attributes:
        sender_id: robot id, 0..65535 (Buzz robot ids are uint16).
        send_time_s: sender's clock at send time, seconds.
        latitude_deg, longitude_deg: sender's GPS position, degrees (WGS84).
        altitude_m: sender's altitude, metres.
        packet_number: sender's packet counter; stored modulo 2^16.
    """

    sender_id: int
    send_time_s: float
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    packet_number: int = 0


@dataclass(frozen=True)
class Packet:
    header: PacketHeader
    messages: tuple[Message, ...]


def buffer_size(message_sizes: ArrayLike) -> int:
    """Bytes of a Buzz buffer holding messages of these serialized sizes: ``4 + Σ(s + 2)``."""
    sizes = np.asarray(message_sizes, dtype=np.int64).ravel()
    return int(BUFFER_HEADER_BYTES + np.sum(sizes + MESSAGE_LENGTH_BYTES))


def frame_size(buffer_bytes: ArrayLike) -> NDArray[np.int64]:
    """Bytes of a packet (= the radio frame payload) whose Buzz buffer has this size."""
    return PACKET_HEADER_BYTES + np.asarray(buffer_bytes, dtype=np.int64)


def _message_bytes(item: Message | tuple[str, BuzzValue] | bytes) -> bytes:
    if isinstance(item, Message):
        return encode_message(item.topic, item.value)
    if isinstance(item, (bytes, bytearray, memoryview)):
        raw = bytes(item)
        try:
            decode_message(raw)
        except CorruptPacketError as err:
            raise ValueError(f"pre-encoded message is malformed: {err}") from None
        return raw
    if isinstance(item, tuple) and len(item) == 2:
        return encode_message(item[0], item[1])
    raise TypeError("messages must be Message, (topic, value) tuples or encoded bytes")


def _crc(ids: bytes, tail: bytes) -> int:
    """CRC-32 over the packet without its own 4-byte field (bytes [0:4] and [8:])."""
    return zlib.crc32(tail, zlib.crc32(ids))


def _check_header(header: PacketHeader) -> None:
    if not 0 <= int(header.sender_id) <= 0xFFFF:
        raise ValueError(f"sender_id must lie in [0, 65535], got {header.sender_id}")
    # Runs for every packet sent and received: the four fields are read once, and
    # which one is not finite is looked up only when one is not.
    lat, lon = header.latitude_deg, header.longitude_deg
    isfinite = math.isfinite
    if not (
        isfinite(header.send_time_s)
        and isfinite(lat)
        and isfinite(lon)
        and isfinite(header.altitude_m)
    ):
        for name in ("send_time_s", "latitude_deg", "longitude_deg", "altitude_m"):
            if not isfinite(getattr(header, name)):
                raise ValueError(f"header {name} must be finite, got {getattr(header, name)}")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"latitude_deg must lie in [-90, 90], got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"longitude_deg must lie in [-180, 180], got {lon}")


def encode_packet(
    header: PacketHeader, messages: Iterable[Message | tuple[str, BuzzValue] | bytes]
) -> bytes:
    """Serialize one packet: 40-byte header + Buzz buffer (see the module docstring).

    ``messages`` may mix :class:`Message`, ``(topic, value)`` tuples and already-encoded
    message bytes (checked). The packet is not budget-limited here: the stack decides what
    fits (:mod:`swarmlink.radio.stack`).
    """
    _check_header(header)
    return _encode_packet_of(header, [_message_bytes(m) for m in messages])


def _encode_packet_of(header: PacketHeader, encoded: list[bytes]) -> bytes:
    """:func:`encode_packet` of a checked header and messages already encoded by
    :func:`encode_message` (:mod:`.wire` encodes its rows itself: no decode check)."""
    lengths = [len(m) for m in encoded]
    if lengths and max(lengths) > 0xFFFF:
        raise ValueError("a message longer than 65535 bytes cannot be length-prefixed")
    buf_len = BUFFER_HEADER_BYTES + sum(lengths) + MESSAGE_LENGTH_BYTES * len(lengths)
    if buf_len > 0xFFFF or len(encoded) > 0xFFFF:
        raise ValueError(f"Buzz buffer of {buf_len} bytes exceeds its uint16 length field")
    parts = [
        _PACKET_FIELDS.pack(
            header.send_time_s,
            header.latitude_deg,
            header.longitude_deg,
            header.altitude_m,
            buf_len,
            len(encoded),
        )
    ]
    for m, length in zip(encoded, lengths, strict=True):
        parts.append(_U16.pack(length))
        parts.append(m)
    tail = b"".join(parts)
    ids = _IDS.pack(int(header.sender_id), int(header.packet_number) % 0x10000)
    return ids + _U32.pack(_crc(ids, tail)) + tail


def decode_packet(data: bytes) -> Packet:
    """Parse and verify a packet; raises :class:`CorruptPacketError` on any inconsistency."""
    header, messages = _decode_packet_parts(data)
    return Packet(header, tuple(Message(topic, value) for topic, value, _ in messages))


def _decode_packet_parts(data: bytes) -> tuple[PacketHeader, list[tuple[str, BuzzValue, int]]]:
    """:func:`decode_packet` as its header and ``(topic, value, size)`` per message, where
    ``size`` (bytes) is the message's length prefix — :func:`message_size` of the topic
    and value, since only what re-encodes to the same bytes decodes (a test binds the
    two): :mod:`.wire` needs the sizes and no Message objects."""
    data = bytes(data)
    total = len(data)
    if total < PACKET_HEADER_BYTES + BUFFER_HEADER_BYTES:
        raise CorruptPacketError(
            f"truncated: {total} bytes, a packet has at least "
            f"{PACKET_HEADER_BYTES + BUFFER_HEADER_BYTES}"
        )
    sender, number, crc, t_s, lat, lon, alt, buf_len, count = _PACKET_HEAD.unpack_from(data)
    if _crc(data[:4], data[_CRC_START:]) != crc:
        raise CorruptPacketError("CRC-32 mismatch (bit errors or truncation)")
    header = PacketHeader(sender, t_s, lat, lon, alt, number)
    try:
        _check_header(header)
    except ValueError as err:
        raise CorruptPacketError(f"bad header: {err}") from None
    if buf_len != total - PACKET_HEADER_BYTES:
        raise CorruptPacketError(
            f"buffer length field says {buf_len} bytes, packet holds {total - PACKET_HEADER_BYTES}"
        )
    pos = PACKET_HEADER_BYTES + BUFFER_HEADER_BYTES
    messages = []
    for _ in range(count):
        if pos + 2 > total:
            raise _truncated(2, pos, total)
        length = (data[pos] << 8) | data[pos + 1]
        pos += 2
        if length == 0:
            raise CorruptPacketError("zero-length message")
        end = pos + length
        if end > total:
            raise CorruptPacketError("truncated: message runs past the end of the packet")
        topic, value, stop = _read_message(data, pos, end)
        if stop != end:
            raise CorruptPacketError("message length prefix disagrees with its content")
        messages.append((topic, value, length))
        pos = end
    if pos != total:
        raise CorruptPacketError(f"{total - pos} trailing bytes after {count} messages")
    return header, messages


# ---------------------------------------------------------------------------------------
# Vectorized sizes for the engine (arrays of int64; scalars in → 0-d arrays out)


def decimal_digits(ids: ArrayLike) -> NDArray[np.int64]:
    """Number of decimal characters of each non-negative integer (``0`` → 1)."""
    v = np.asarray(ids, dtype=np.int64)
    if v.size and v.min() < 0:
        raise ValueError("decimal_digits expects non-negative integers")
    out = np.ones(v.shape, dtype=np.int64)
    bound = 10
    while v.size and bound <= v.max():
        out += v >= bound
        bound *= 10
    return out


def topic_nbytes(topic: str | ArrayLike) -> NDArray[np.int64]:
    """UTF-8 byte length of a topic, or the given array of topic byte lengths."""
    if isinstance(topic, str):
        return np.asarray(len(_string_bytes(topic)), dtype=np.int64)
    n = np.asarray(topic, dtype=np.int64)
    if n.size and n.min() < 0:
        raise ValueError("topic byte lengths must be >= 0")
    return n


def id_topic_nbytes(ids: ArrayLike, suffix: str) -> NDArray[np.int64]:
    """Byte lengths of topics ``f"{id}{suffix}"`` (e.g. ``"24floatcounter"`` → 14)."""
    return decimal_digits(ids) + len(_string_bytes(suffix))


def broadcast_size(topic: str | ArrayLike, value_bytes: ArrayLike) -> NDArray[np.int64]:
    """Bytes of broadcast messages: ``1 + 3 + topic bytes + value bytes`` (broadcasting)."""
    return (
        BROADCAST_OVERHEAD
        + STRING_OVERHEAD
        + topic_nbytes(topic)
        + np.asarray(value_bytes, dtype=np.int64)
    )


def float_message_size(topic: str | ArrayLike) -> NDArray[np.int64]:
    """Bytes of a broadcast of one float: ``13 + topic bytes`` (27 for ``"24floatcounter"``)."""
    return broadcast_size(topic, FLOAT_SIZE)


def int_message_size(topic: str | ArrayLike) -> NDArray[np.int64]:
    """Bytes of a broadcast of one int: ``9 + topic bytes``."""
    return broadcast_size(topic, INT_SIZE)


def string_message_size(topic: str | ArrayLike, n_chars: ArrayLike) -> NDArray[np.int64]:
    """Bytes of a broadcast of a string of ``n_chars`` bytes: ``7 + topic bytes + n``."""
    n = np.asarray(n_chars, dtype=np.int64)
    if n.size and (n.min() < 0 or n.max() > _MAX_STRING_BYTES):
        raise ValueError("string byte lengths must lie in [0, 65535]")
    return broadcast_size(topic, STRING_OVERHEAD + n)


def float_table_size(n_floats: ArrayLike) -> NDArray[np.int64]:
    """Bytes of a table ``{0: f0, 1: f1, …}`` of ``n`` floats with int keys: ``2 + 14 n``."""
    n = np.asarray(n_floats, dtype=np.int64)
    if n.size and (n.min() < 0 or n.max() > _MAX_TABLE_ENTRIES):
        raise ValueError(f"tables carry 0..{_MAX_TABLE_ENTRIES} entries")
    return TABLE_OVERHEAD + n * (INT_SIZE + FLOAT_SIZE)


def float_table_message_size(topic: str | ArrayLike, n_floats: ArrayLike) -> NDArray[np.int64]:
    """Bytes of a broadcast of a float table (e.g. a 5-float estimator state)."""
    return broadcast_size(topic, float_table_size(n_floats))


def neighbor_list_nchars(
    n_neighbors: ArrayLike, neighbor_digits_sum: ArrayLike
) -> NDArray[np.int64]:
    """Length of the field ``secondhop`` string ``"," + ",<rid>"`` per neighbour.

    Args:
        n_neighbors: number of neighbours listed.
        neighbor_digits_sum: total decimal digits of their ids (e.g. a segment sum of
            :func:`decimal_digits` over each robot's neighbour table).
    """
    return 1 + np.asarray(n_neighbors, dtype=np.int64) + np.asarray(neighbor_digits_sum, np.int64)
