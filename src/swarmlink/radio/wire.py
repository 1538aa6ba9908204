"""The packet on the wire: one robot's :class:`MessageBatch` rows ↔ packet bytes (issue 10).

The simulator never serialises messages: it moves :class:`MessageBatch` rows whose
``size`` is what their Buzz serialisation would cost, and the packet stack
(:mod:`swarmlink.radio.stack`) charges those sizes. A robot process sends real bytes,
so this module turns the rows one robot packed in one step into a packet —
:func:`swarmlink.radio.codec.encode_packet`'s 40-byte field header + Buzz buffer — and
back. The invariant: **every row becomes a broadcast message of exactly ``size``
bytes** (:func:`~swarmlink.radio.codec.encode_message`), so the Buzz buffer is the
stack's ``payload_bytes`` and the packet its ``frame_bytes`` (with the stack's default
4-byte buffer header and 2-byte length prefixes, the codec's); a row that cannot be
sent at its size raises :class:`WireError` instead of going out at another size.

Per kind, the message is laid out as the simulator sized it (where the rows are built:
:mod:`~swarmlink.runtime.field_traffic`, :mod:`~swarmlink.runtime.law_program`,
:mod:`~swarmlink.runtime.buzz`). "sender" = the robot whose packet it is (the header's
``sender_id``); those kinds' size counts no origin digits, so the topic names none.

``FLOATCOUNTER``
    topic ``"<origin>floatcounter"``; a Buzz float, the counter
    (``float_message_size``). Relays keep the originator's id in the topic.
``SECONDHOP``
    topic ``"<origin>secondhop"``; the string ``","`` + ``",<id>"`` per neighbour id
    (``string_message_size`` of ``neighbor_list_nchars``).
``STIGMERGY``, ``MEMBERSHIP``
    topics ``"v"``, ``"s"`` (sender); an opaque filler of ``size − 5`` bytes: nil (1),
    ``{}`` (2) or ``bytes`` of zeros (3 + n). No values: the size is the scenario's
    estimate (``traffic.stigmergy_bytes``, ``traffic.membership_bytes``).
``ESTIMATE``
    topic ``"lambda"`` (sender). Compact: ``bytes`` of the k float32 values
    (``float32_layout(k).message_size``); buzz: the table ``{0: v0, …, k−1: v_{k−1}}`` of
    floats (``float_table_message_size``).
``FLOOD``
    compact: topic ``"lflood"`` (sender), ``bytes`` of the ``n_values / width`` records as
    :meth:`LawProgram.record_layout` rows (origin id, epoch mod 2^16, floats;
    ``RecordLayout.message_size``); buzz: topic ``"<origin>lflood"``, the table
    ``{0: epoch, 1: v0, …}`` of floats (``float_table_message_size(…, w + 1)``).
``NEIGHBORS``
    topic ``"nbrs"`` (sender). Compact: ``bytes`` of the ``n_values / 3``
    ``(id, range, azimuth)`` rows of the law's chunk layout; buzz: the table of the
    ``3·take`` floats id, range, azimuth, id, … .
``USER``
    the script's own topic (sender) and Buzz value (``message_size``); the simulator's
    rows only point into the script's side table (:meth:`ScriptProgram.sent_message`).

``bytes`` is the codec's binary string (type code 16, ``3 + n`` bytes like a string):
compact rows hold NUL bytes, which a Buzz (C) string cannot carry. The opaque kinds use
one-letter topics because the field defaults (8-byte membership, 20-byte stigmergy)
leave no room for ``"<id>swarm"``; a size below 6 bytes (a non-broadcast Buzz message)
cannot be sent as a broadcast and raises :class:`WireError`.

What the receivers see. Decoding gives the rows the simulator delivers, bit for bit,
wherever the simulator rounds as the wire does: the field traffic (counters and ids are
integers; exact while counters stay below 2^24 — 19 days at 10 Hz), and every compact
law payload (the law passes them through :meth:`RecordLayout.quantize`, the same
float32 rounding and 16-bit epochs the bytes carry). Two places do not round:

* ``estimator.encoding = "buzz"`` (``compact_payloads=False``): ESTIMATE values, FLOOD
  record values and NEIGHBORS ranges/azimuths reach the simulator's receivers as
  float64, the wire delivers Buzz floats (float32, round to nearest even, relative error
  ≤ 2^-24). Flooded-state position records are already float32 (the law rounds them
  when it makes them), so only 2-hop ranges/azimuths and other estimators' values
  differ. NaN and ±inf, which the simulator passes and charges 9 bytes, are no Buzz
  float: such a row raises WireError (power iteration's records carry NaN until a
  robot has a previous snapshot, so ``power_iteration`` + ``"buzz"`` cannot go on the
  wire as is). Integers in those tables (epochs, ids) must lie within ±2^24.
* USER values: the simulator hands receivers the sender's (deep-copied) Python objects,
  the wire their Buzz values — floats rounded to float32, numpy scalars as Python
  numbers, a fresh object per receiving process (in the simulator every receiver's
  listener gets the same object, so one that mutates it changes what the others see).

Making the simulator match (not done here: it changes results): round the three
non-compact branches of :mod:`swarmlink.runtime.law_program` (``_outgoing``'s
``float_table_message_size`` branch, ``_record_messages``' non-compact branch and
``_neighbor_chunks``' non-compact branch) with ``values.astype(np.float32)`` back to
float64, and in :meth:`swarmlink.runtime.buzz.Neighbors.broadcast` keep
``codec.decode_value(codec.encode_value(value))`` instead of ``copy.deepcopy(value)``.

Decoding needs to know what the programs send (:class:`WireSchema`: which kinds run,
compact or Buzz tables, the flood-record and chunk layouts) and the swarm's ids
(``id_to_index``). Anything that is not a packet those programs could have sent —
truncated, bit errors (the CRC), unknown topics, non-canonical values, ids outside the
swarm — raises :class:`~swarmlink.radio.codec.CorruptPacketError`; what decodes
re-encodes to the same bytes.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from swarmlink.errors import SwarmlinkError
from swarmlink.radio import codec
from swarmlink.radio.codec import BuzzValue, CorruptPacketError, PacketHeader
from swarmlink.radio.compact import RecordLayout, float32_layout
from swarmlink.runtime.messages import SUFFIX, VALUE_WIDTH, MessageBatch, MessageKind

__all__ = [
    "OPAQUE_TOPICS",
    "DecodedPacket",
    "UnknownRobotError",
    "UserLookup",
    "WireError",
    "WireSchema",
    "decode_packet_bytes",
    "encode_messages",
    "encode_packet_bytes",
]

#: One-letter topics of the field's background traffic (sizes as small as 6 bytes fit).
OPAQUE_TOPICS = {MessageKind.STIGMERGY: "v", MessageKind.MEMBERSHIP: "s"}
_OPAQUE_BY_TOPIC = {topic: kind for kind, topic in OPAQUE_TOPICS.items()}
#: Bytes of a broadcast on a one-letter topic before its value: type byte + "x" object.
_OPAQUE_HEAD = codec.BROADCAST_OVERHEAD + codec.STRING_OVERHEAD + 1
#: Integers carried as Buzz floats (epochs, ids in Buzz tables) must be exact in float32.
_FLOAT32_EXACT = 2**24
_ORIGIN_TOPIC = re.compile(r"(0|[1-9][0-9]{0,9})(.*)", re.DOTALL)
_PREFIXED = {
    SUFFIX[MessageKind.FLOATCOUNTER]: MessageKind.FLOATCOUNTER,
    SUFFIX[MessageKind.SECONDHOP]: MessageKind.SECONDHOP,
}
_TRAFFIC_KINDS = (
    MessageKind.FLOATCOUNTER,
    MessageKind.SECONDHOP,
    MessageKind.STIGMERGY,
    MessageKind.MEMBERSHIP,
)
_LAW_KINDS = (MessageKind.ESTIMATE, MessageKind.FLOOD, MessageKind.NEIGHBORS)
#: Most topics a schema remembers the classification of (a swarm's built-in kinds need
#: ~2 per robot; beyond that the cache starts over).
_CLASSIFIED_MAX = 4096

#: ``(epoch, index) -> (topic, value)`` of a USER row (e.g. ``ScriptProgram.sent_message``).
UserLookup = Callable[[int, int], tuple[str, BuzzValue]]


class WireError(SwarmlinkError, ValueError):
    """A row that cannot go on the wire at the size the simulator charged for it."""


class UnknownRobotError(CorruptPacketError):
    """A well-formed packet that names a robot id outside the swarm (``id_to_index``)."""


@dataclass(frozen=True)
class WireSchema:
    """What both ends must agree on to read a packet's messages (fixed for a run).

    Attributes:
        traffic: the field traffic runs (FLOATCOUNTER, SECONDHOP, STIGMERGY, MEMBERSHIP).
        law: the control law runs (ESTIMATE, FLOOD, NEIGHBORS).
        compact: law payloads as compact binary rows (``estimator.encoding =
            "compact"``), else Buzz float tables (``"buzz"``).
        record_layout: compact FLOOD rows (:meth:`LawProgram.record_layout`); None when
            the estimator floods no records.
        chunk_layout: compact NEIGHBORS rows (``LawProgram.chunk_layout``).
        chunk_size: 2-hop entries per NEIGHBORS chunk (``LawProgram.plan.chunk_size``);
            decoded chunks are NaN-padded to ``3 · chunk_size`` values, as the
            simulator's rows are (0: no padding).
        user: user scripts run (USER): every topic no built-in kind claims is theirs.
    """

    traffic: bool = False
    law: bool = False
    compact: bool = True
    record_layout: RecordLayout | None = None
    chunk_layout: RecordLayout | None = None
    chunk_size: int = 0
    user: bool = False

    @classmethod
    def for_programs(cls, *, law=None, traffic=None, script=None) -> WireSchema:
        """The schema of a :class:`LawProgram`, :class:`FieldTraffic` and
        :class:`ScriptProgram` (each None when it does not run)."""
        if law is None:
            return cls(traffic=traffic is not None, user=script is not None)
        compact = bool(law.params.compact_payloads)
        floods = int(getattr(law.estimator, "record_width", 0)) > 0
        return cls(
            traffic=traffic is not None,
            law=True,
            compact=compact,
            record_layout=law.record_layout() if compact and floods else None,
            chunk_layout=law.chunk_layout if compact else None,
            chunk_size=int(law.plan.chunk_size),
            user=script is not None,
        )

    @classmethod
    def for_engine(cls, engine) -> WireSchema:
        """The schema of an :class:`~swarmlink.sim.engine.Engine`'s programs."""
        return cls.for_programs(law=engine.law, traffic=engine.traffic, script=engine.script)

    def classify(self, topic: str) -> tuple[MessageKind, int | None]:
        """``(kind, origin)`` of a topic (origin None: the packet's sender).

        Raises CorruptPacketError for a topic none of the schema's programs sends.
        """
        match = _ORIGIN_TOPIC.fullmatch(topic)
        rest = match[2] if match else None
        if self.traffic:
            if topic in _OPAQUE_BY_TOPIC:
                return _OPAQUE_BY_TOPIC[topic], None
            if rest in _PREFIXED:
                return _PREFIXED[rest], int(match[1])
        if self.law:
            if topic == SUFFIX[MessageKind.ESTIMATE]:
                return MessageKind.ESTIMATE, None
            if topic == SUFFIX[MessageKind.NEIGHBORS]:
                return MessageKind.NEIGHBORS, None
            if self.compact and topic == SUFFIX[MessageKind.FLOOD]:
                return MessageKind.FLOOD, None
            if not self.compact and rest == SUFFIX[MessageKind.FLOOD]:
                return MessageKind.FLOOD, int(match[1])
        if self.user:
            return MessageKind.USER, None
        raise CorruptPacketError(f"topic {topic[:40]!r} is no message of this swarm's programs")

    @cached_property
    def _classified(self) -> dict[str, tuple[MessageKind, int | None]]:
        # topic -> classify(topic): a receiver sees the same few topics every step. The
        # schema is immutable, so the topic is the whole key; what classify rejects is
        # not stored, and _classify_cached bounds the size (user topics are arbitrary).
        return {}

    def _classify_cached(self, topic: str) -> tuple[MessageKind, int | None]:
        """:meth:`classify`, remembered for up to :data:`_CLASSIFIED_MAX` topics."""
        cache = self._classified
        hit = cache.get(topic)
        if hit is None:
            hit = self.classify(topic)
            if len(cache) >= _CLASSIFIED_MAX:
                cache.clear()
            cache[topic] = hit
        return hit


@dataclass(frozen=True)
class DecodedPacket:
    """A received packet.

    Attributes:
        header: the field header (sender id, packet number, send time, position).
        messages: the packet's messages in FIFO order as :class:`MessageBatch` rows, as
            the simulator delivers them: ``sender`` = ``id_to_index[header.sender_id]``,
            kind, origin, epoch, NaN-padded float ``values``, ``n_values``, ``size``
            (the message's bytes); ``ref`` = −1 (no payload store).
        user: ``(topic, value)`` of each USER row, which carries ``values[0]`` = its
            index here and ``epoch`` = −1 (the sender's step is not on the wire).
    """

    header: PacketHeader
    messages: MessageBatch
    user: tuple[tuple[str, BuzzValue], ...] = ()


# ---------------------------------------------------------------------------------------
# Encoding


def _fail(kind: MessageKind, origin: int, why: str) -> WireError:
    return WireError(f"{kind.name} message of origin {origin} cannot go on the wire: {why}")


def _integers(kind, origin, vals, what: str, bound: float) -> list[int]:
    """``vals`` as ints, each an integer in [0, bound) (ids) or (−bound, bound)."""
    low = 0 if what == "ids" else -bound
    if not (np.all(np.isfinite(vals)) and np.all(vals == np.rint(vals))):
        raise _fail(kind, origin, f"its {what} are not all integers: {vals.tolist()[:8]}")
    if vals.size and (vals.min() < low or vals.max() >= bound):
        raise _fail(kind, origin, f"its {what} must lie in [{low:g}, {bound:g})")
    return [int(v) for v in vals]


def _float_table(values) -> dict[int, float]:
    return {i: float(v) for i, v in enumerate(values)}


def _opaque_value(kind: MessageKind, origin: int, size: int) -> BuzzValue:
    room = size - _OPAQUE_HEAD
    if room < 1:
        raise _fail(
            kind,
            origin,
            f"{size} bytes is smaller than any broadcast ({_OPAQUE_HEAD + 1} bytes on a "
            "one-letter topic); raise the scenario's traffic message size",
        )
    if room == 1:
        return None
    if room == 2:
        return {}
    return bytes(room - codec.STRING_OVERHEAD)


#: MessageKind by code (a dict lookup per row instead of the enum's call).
_KIND_OF = {int(k): k for k in MessageKind}


def _row_message(
    schema: WireSchema,
    kind: MessageKind,
    origin: int,
    epoch: int,
    vals: NDArray[np.float64],
    size: int,
    sender_id: int,
    user: UserLookup | None,
) -> tuple[str, BuzzValue]:
    """``(topic, value)`` of one row (``vals``: its ``n_values`` meaningful values)."""
    by_sender = kind not in (MessageKind.FLOATCOUNTER, MessageKind.SECONDHOP) and not (
        kind == MessageKind.FLOOD and not schema.compact
    )
    if by_sender and origin != sender_id:
        raise _fail(
            kind, origin, f"its topic names no origin, so it must be the sender's ({sender_id})"
        )
    if kind in _TRAFFIC_KINDS and not schema.traffic:
        raise _fail(kind, origin, "the schema has no field traffic")
    if kind in _LAW_KINDS and not schema.law:
        raise _fail(kind, origin, "the schema has no control law")
    if kind in _LAW_KINDS and vals.size == 0:
        raise _fail(kind, origin, "the law sends no empty messages")
    carries_epoch = kind == MessageKind.USER or (kind == MessageKind.FLOOD and not schema.compact)
    if epoch != 0 and not carries_epoch:
        raise _fail(kind, origin, f"its epoch ({epoch}) has no place on the wire")
    if kind == MessageKind.FLOATCOUNTER:
        if vals.size != 1:
            raise _fail(kind, origin, f"it carries {vals.size} values, not 1")
        return f"{origin}{SUFFIX[kind]}", float(vals[0])
    if kind == MessageKind.SECONDHOP:
        ids = _integers(kind, origin, vals, "ids", 2**31)
        return f"{origin}{SUFFIX[kind]}", "," + "".join(f",{i}" for i in ids)
    if kind in OPAQUE_TOPICS:
        if vals.size:
            raise _fail(kind, origin, "background traffic carries no values on the wire")
        return OPAQUE_TOPICS[kind], _opaque_value(kind, origin, size)
    if kind == MessageKind.ESTIMATE:
        if schema.compact:
            return SUFFIX[kind], float32_layout(vals.size).encode(vals)
        return SUFFIX[kind], _float_table(vals)
    if kind == MessageKind.FLOOD:
        if schema.compact:
            layout = schema.record_layout
            if layout is None:
                raise _fail(kind, origin, "the schema has no flood-record layout")
            if vals.size % layout.width:
                raise _fail(kind, origin, f"{vals.size} values are not whole {layout.width}-rows")
            return SUFFIX[kind], layout.encode(vals.reshape(-1, layout.width))
        stamp = _integers(kind, origin, np.array([float(epoch)]), "epoch", _FLOAT32_EXACT)[0]
        return f"{origin}{SUFFIX[kind]}", _float_table(np.r_[float(stamp), vals])
    if kind == MessageKind.NEIGHBORS:
        if vals.size % 3:
            raise _fail(kind, origin, f"{vals.size} values are not (id, range, azimuth) triples")
        triples = vals.reshape(-1, 3)
        if schema.compact:
            if schema.chunk_layout is None:
                raise _fail(kind, origin, "the schema has no chunk layout")
            return SUFFIX[kind], schema.chunk_layout.encode(triples)
        _integers(kind, origin, triples[:, 0], "ids", _FLOAT32_EXACT)
        return SUFFIX[kind], _float_table(vals)
    if kind == MessageKind.USER:
        if not schema.user:
            raise _fail(kind, origin, "the schema has no user script")
        if user is None:
            raise _fail(kind, origin, "no user lookup given (ScriptProgram.sent_message)")
        if vals.size != 1:
            raise _fail(kind, origin, "a USER row carries one value, its side-table index")
        try:
            topic, value = user(int(epoch), int(vals[0]))
        except (KeyError, IndexError) as err:
            raise _fail(kind, origin, f"no payload at step {epoch}, index {vals[0]}") from err
        claimed, _ = schema.classify(topic)
        if claimed != MessageKind.USER:
            raise _fail(kind, origin, f"its topic {topic!r} would be read as {claimed.name}")
        return topic, value
    raise _fail(kind, origin, "unknown message kind")  # pragma: no cover


def encode_messages(
    batch: MessageBatch,
    sender_id: int,
    schema: WireSchema,
    *,
    user: UserLookup | None = None,
) -> list[bytes]:
    """Each row of ``batch`` (one robot's messages) as broadcast-message bytes.

    Args:
        batch: rows the robot ``sender_id`` sends (e.g. its share of a step's
            ``PackResult.sent_ref`` payloads), in FIFO order.
        sender_id: the robot's global id (the packet header's ``sender_id``).
        schema: what the programs send.
        user: where USER rows' ``(topic, value)`` live (``ScriptProgram.sent_message``).

    Returns:
        One ``bytes`` per row, ``len`` = the row's ``size`` exactly.

    Raises:
        WireError: a row that cannot be encoded at its size (or at all).
    """
    out = []
    kinds, origins, epochs = batch.kind, batch.origin, batch.epoch
    n_values, sizes = batch.n_values, batch.size
    values = batch.values if batch.count else np.zeros((0, 0))
    for row in range(batch.count):
        origin, size = int(origins[row]), int(sizes[row])
        kind = _KIND_OF.get(int(kinds[row]))
        if kind is None:
            raise WireError(f"row {row}: {int(kinds[row])} is no MessageKind")
        nv = int(n_values[row])
        if not 0 <= nv <= values.shape[1]:
            raise _fail(kind, origin, f"n_values = {nv} but the row has {values.shape[1]}")
        vals = values[row, :nv]
        try:
            topic, value = _row_message(
                schema, kind, origin, int(epochs[row]), vals, size, int(sender_id), user
            )
            msg = codec.encode_message(topic, value)
        except WireError:
            raise
        except (TypeError, ValueError, OverflowError) as err:
            raise _fail(kind, origin, str(err)) from err
        if len(msg) != size:
            raise _fail(
                kind, origin, f"it is {len(msg)} bytes on the wire, the simulator charged {size}"
            )
        out.append(msg)
    return out


def encode_packet_bytes(
    header: PacketHeader,
    batch: MessageBatch,
    schema: WireSchema,
    *,
    user: UserLookup | None = None,
    budget_bytes: int | None = None,
) -> bytes:
    """One robot's packet for one step: the codec's 40-byte header + the Buzz buffer.

    Args:
        header: sender id, send time (s), latitude/longitude (deg), altitude (m), packet
            number (:class:`~swarmlink.radio.codec.PacketHeader`).
        batch: the rows the stack packed for this robot, FIFO order.
        schema, user: as :func:`encode_messages`.
        budget_bytes: if given, the largest Buzz buffer allowed (the stack's
            ``effective_budget_bytes``, 190 in the field).

    Returns:
        ``40 + 4 + Σ(size + 2)`` bytes: the stack's ``frame_bytes`` for this robot.

    Raises:
        WireError: a row that cannot be encoded at its size, rows of several robots, a
            header the codec refuses, or a buffer over ``budget_bytes``.
    """
    senders = batch.sender.tolist()  # a few rows: cheaper than an array comparison
    if senders and senders.count(senders[0]) != len(senders):
        raise WireError("a packet carries one robot's messages; the batch has several senders")
    messages = encode_messages(batch, header.sender_id, schema, user=user)
    try:
        # The rows are codec.encode_message's bytes: no need to decode them again.
        codec._check_header(header)
        packet = codec._encode_packet_of(header, messages)
    except (TypeError, ValueError) as err:
        raise WireError(f"packet of robot {header.sender_id}: {err}") from err
    buffer = len(packet) - codec.PACKET_HEADER_BYTES
    if budget_bytes is not None and buffer > budget_bytes:
        raise WireError(
            f"packet of robot {header.sender_id}: a {buffer}-byte Buzz buffer is over the "
            f"{budget_bytes}-byte budget"
        )
    return packet


# ---------------------------------------------------------------------------------------
# Decoding


def _known(ids, id_to_index: Mapping[int, int], what: str) -> None:
    for rid in ids:
        if rid not in id_to_index:
            raise UnknownRobotError(f"{what} names robot {rid}, not a robot of this swarm")


def _as_integer_ids(vals: list[float], id_to_index, what: str) -> None:
    """``vals`` (floats) must be whole numbers (finite) naming robots of the swarm."""
    if not all(v.is_integer() for v in vals):
        raise CorruptPacketError(f"{what}: robot ids that are not integers")
    _known(map(int, vals), id_to_index, what)


def _table_floats(value: BuzzValue, what: str) -> list[float]:
    """A Buzz table ``{0: f0, 1: f1, …}`` of floats (keys in order) as a list."""
    if not isinstance(value, dict) or not value:
        raise CorruptPacketError(f"{what}: expected a non-empty table of floats")
    if list(value) != list(range(len(value))):
        raise CorruptPacketError(f"{what}: table keys are not 0, 1, … in order")
    floats = list(value.values())
    if not all(type(v) is float for v in floats):
        raise CorruptPacketError(f"{what}: table values are not all floats")
    return floats


def _compact_rows(layout: RecordLayout, value: BuzzValue, what: str) -> tuple[float, ...]:
    """The values of R ≥ 1 rows of a binary string, row after row
    (:meth:`RecordLayout.unpack`); only bytes an encoder emits decode."""
    if not isinstance(value, bytes) or not value:
        raise CorruptPacketError(f"{what}: expected non-empty binary rows")
    flat = layout.unpack(value)
    # A signalling NaN unpacks to a NaN, so rows whose sum is a number (no NaN) are
    # canonical: the bit test (~10 µs when the bytes hold 0x7f/0xff, as most float
    # rows do) runs only for rows that hold a NaN (or both infinities). Integer columns
    # are finite and float32 values cannot overflow a float64 sum.
    if math.isnan(sum(flat)) and not layout.canonical(value):
        raise CorruptPacketError(f"{what}: rows no encoder emits (non-canonical)")
    return flat


def _check_width(n: int, what: str) -> None:
    if n > VALUE_WIDTH:
        raise CorruptPacketError(f"{what}: {n} values, a message carries at most {VALUE_WIDTH}")


_DECIMAL_ID = re.compile(r"0|[1-9][0-9]{0,9}")


def _secondhop_ids(value: BuzzValue, id_to_index) -> list[int]:
    if not isinstance(value, str) or not value.startswith(","):
        raise CorruptPacketError("SECONDHOP: expected a string ',' + ',<id>' per neighbour")
    if value == ",":
        return []
    parts = value[1:].split(",")
    if parts[0] != "" or not all(_DECIMAL_ID.fullmatch(p) for p in parts[1:]):
        raise CorruptPacketError("SECONDHOP: the neighbour list is not ',' + ',<id>'…")
    ids = [int(p) for p in parts[1:]]
    _check_width(len(ids), "SECONDHOP")
    _known(ids, id_to_index, "SECONDHOP")
    return ids


#: MessageKind → its name (errors and width checks name the kind; an enum's ``name``
#: is a property, ~0.5 µs a call).
_NAME_OF = {k: k.name for k in MessageKind}


def _decode_row(schema: WireSchema, kind, value, id_to_index) -> tuple[int, Sequence[float]]:
    """``(epoch, values)`` of one message of ``kind`` (USER handled by the caller):
    ``values`` a tuple or list of Python numbers (one array is built per packet)."""
    name = _NAME_OF[kind]
    if kind == MessageKind.FLOOD:
        if schema.compact:
            layout = schema.record_layout
            if layout is None:
                raise CorruptPacketError("FLOOD: this swarm's estimator floods no records")
            rows = _compact_rows(layout, value, name)
            _check_width(len(rows), name)
            ids = rows[:: layout.width]
            # (Integer id columns unpack to ints; an f4 one goes through int() as before.)
            _known(ids if layout.columns[0] != "f4" else map(int, ids), id_to_index, name)
            return 0, rows
        vals = _table_floats(value, name)
        if len(vals) < 2:
            raise CorruptPacketError("FLOOD: a record table holds an epoch and ≥ 1 value")
        _check_width(len(vals) - 1, name)
        stamp = vals[0]
        if not (abs(stamp) < _FLOAT32_EXACT and stamp.is_integer()):
            # (np.float64: the message the array-based decoder gave, word for word.)
            raise CorruptPacketError(
                f"FLOOD: epoch {np.float64(stamp)!r} is not an integer within ±2^24"
            )
        return int(stamp), vals[1:]
    if kind == MessageKind.NEIGHBORS:
        if schema.compact:
            layout = schema.chunk_layout
            if layout is None:
                raise CorruptPacketError("NEIGHBORS: the schema has no chunk layout")
            triples = _compact_rows(layout, value, name)
            width = layout.width
            ids = triples[::width]
        else:
            triples = _table_floats(value, name)
            if len(triples) % 3:
                raise CorruptPacketError("NEIGHBORS: not (id, range, azimuth) triples")
            width = 3
            ids = triples[::3]
            if any(abs(i) >= _FLOAT32_EXACT for i in ids):
                raise CorruptPacketError("NEIGHBORS: ids beyond 2^24")
        entries = len(triples) // width
        if schema.chunk_size and entries > schema.chunk_size:
            raise CorruptPacketError(
                f"NEIGHBORS: {entries} entries, chunks carry {schema.chunk_size}"
            )
        _check_width(len(triples), name)
        if schema.compact and layout.columns[0] != "f4":
            # An integer column decodes to finite integers: only membership to check.
            _known(ids, id_to_index, name)
        else:
            _as_integer_ids(ids, id_to_index, name)
        return 0, triples
    if kind == MessageKind.ESTIMATE:
        if schema.compact:
            if not isinstance(value, bytes) or not value or len(value) % 4:
                raise CorruptPacketError("ESTIMATE: expected whole float32 values")
            _check_width(len(value) // 4, name)
            return 0, _compact_rows(float32_layout(len(value) // 4), value, name)
        vals = _table_floats(value, name)
        _check_width(len(vals), name)
        return 0, vals
    if kind == MessageKind.FLOATCOUNTER:
        if type(value) is not float:
            raise CorruptPacketError("FLOATCOUNTER: the value is not a float")
        return 0, [value]
    if kind == MessageKind.SECONDHOP:
        return 0, [float(i) for i in _secondhop_ids(value, id_to_index)]
    if kind in OPAQUE_TOPICS:
        if not (value is None or value == {} or (isinstance(value, bytes) and not any(value))):
            raise CorruptPacketError(f"{name}: not the filler this traffic sends")
        return 0, []
    raise CorruptPacketError(f"unknown message kind {kind}")  # pragma: no cover


def decode_packet_bytes(
    data: bytes, id_to_index: Mapping[int, int], schema: WireSchema
) -> DecodedPacket:
    """Parse one packet back into the rows the simulator's receivers see.

    Args:
        data: the packet bytes (:func:`encode_packet_bytes`).
        id_to_index: every robot id of the swarm → its index (the rows' ``sender``).
        schema: what the programs send (the sender's).

    Raises:
        CorruptPacketError: anything that is not such a packet (truncated, bit errors,
            unknown topics, malformed or non-canonical values);
            :class:`UnknownRobotError` (a subclass) for an id outside ``id_to_index``.
    """
    header, messages = codec._decode_packet_parts(data)
    sender_id = header.sender_id
    if sender_id not in id_to_index:
        _known((sender_id,), id_to_index, "the header")  # raises UnknownRobotError
    sender = int(id_to_index[sender_id])
    n = len(messages)
    # The integer columns, one list each (one array call for all of them at the end).
    kinds, origins, epochs, counts, sizes = [], [], [], [], []
    rows = []
    user: list[tuple[str, BuzzValue]] = []
    width = 0
    pad = 3 * schema.chunk_size
    classified = schema._classified
    for topic, value, size in messages:
        # (The cache's dict first: a receiver sees the same few topics every step.)
        kind, origin = classified.get(topic) or schema._classify_cached(topic)
        if origin is None:
            origin = sender_id
        else:
            _known((origin,), id_to_index, f"topic {topic!r}")
        if kind == MessageKind.USER:
            epoch, vals = -1, [float(len(user))]
            user.append((topic, value))
        else:
            epoch, vals = _decode_row(schema, kind, value, id_to_index)
        nv = len(vals)
        # NEIGHBORS rows are NaN-padded to whole chunks, as the simulator sends them.
        width = max(width, nv, pad if kind == MessageKind.NEIGHBORS else 0)
        kinds.append(int(kind))
        origins.append(origin)
        epochs.append(epoch)
        counts.append(nv)
        sizes.append(size)
        rows.append(vals)
    # Every row's values NaN-padded to the width, in one list: one array call per packet.
    nan = math.nan
    flat: list[float] = []
    for vals in rows:
        flat += vals
        if len(vals) < width:
            flat += [nan] * (width - len(vals))
    values = np.array(flat, dtype=np.float64).reshape(n, width if n else 1)
    # Rows sender, kind, origin, epoch, n_values, size, ref (a flat list converts
    # faster than nested ones).
    cols = np.array(
        [sender] * n + kinds + origins + epochs + counts + sizes + [-1] * n, dtype=np.int64
    ).reshape(7, n)
    # (_gathered: MessageBatch's own positional constructor, ~0.7 µs less than keywords.)
    batch = MessageBatch._gathered(
        values, None, cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6]
    )
    return DecodedPacket(header, batch, tuple(user))
