"""The wire codec (swarmlink.radio.wire): real programs' packets at the bytes the stack
charged, round trips per kind, and corrupt input that is only ever CorruptPacketError."""

from __future__ import annotations

import struct
import zlib
from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmlink.errors import SwarmlinkError
from swarmlink.radio import codec, wire
from swarmlink.radio.codec import CorruptPacketError, PacketHeader
from swarmlink.radio.compact import RecordLayout, float32_layout
from swarmlink.radio.wire import WireError, WireSchema
from swarmlink.runtime.field_traffic import floatcounter_sizes, secondhop_sizes
from swarmlink.runtime.law_program import CHUNK_LAYOUT, WIDE_CHUNK_LAYOUT
from swarmlink.runtime.messages import SUFFIX, VALUE_WIDTH, MessageBatch, MessageKind
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario

SETTINGS = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
K = MessageKind
SCRIPT = "examples/max_flood.py:MaxFlood"

# --- packets the real programs send -----------------------------------------------------


class Capture:
    """A short engine run, every step's packets as the stack packed them."""

    def __init__(self, preset: str, overrides: list[str], steps: int) -> None:
        self.engine = build_engine(load_scenario(preset, overrides))
        self.schema = WireSchema.for_engine(self.engine)
        self.index = {int(rid): i for i, rid in enumerate(self.engine.ids)}
        self.user = self.engine.script.sent_message if self.engine.script else None
        self.steps = []  # (step, PackResult, payload aligned with sent_*, tick times)
        self.inboxes = []
        transmit = self.engine._transmit

        def spy(k, packed, payload, tick, alive):
            self.steps.append((k, packed, payload, tick.copy()))
            return transmit(k, packed, payload, tick, alive)

        self.engine._transmit = spy
        for _ in range(steps):
            self.inboxes.append(self.engine.step().inbox)

    def packets(self):
        """(header, rows, PackResult, robot) of every packet sent."""
        ids = self.engine.ids
        for k, packed, payload, tick in self.steps:
            for r in np.flatnonzero(packed.transmitted):
                lo, hi = packed.message_offsets[r], packed.message_offsets[r + 1]
                header = PacketHeader(
                    int(ids[r]), float(tick[r]), 29.0679, -13.6622, 10.0, k % 65536
                )
                yield header, payload.take(np.arange(lo, hi)), packed, r


@cache
def capture(name: str) -> Capture:
    runs = {
        "ghedini": ("ghedini-2017", [], 6),  # flooded state: compact FLOOD + NEIGHBORS
        "power": ("ghedini-2017", ["estimator.kind=power_iteration"], 6),  # + ESTIMATE
        "buzz": ("ghedini-2017", ["estimator.encoding=buzz"], 6),  # Buzz float tables
        "field": ("field-study", [], 80),  # traffic: relays, secondhop, vstig, swarm
        "large": ("large-swarm", ["robots.count=60", "robots.arena_m=[60.0, 60.0]"], 4),
        "script": ("ghedini-2017", ["mode=script", f"script={SCRIPT}"], 4),
    }
    preset, overrides, steps = runs[name]
    return Capture(preset, [*overrides, "duration_s=10"], steps)


def _assert_rows_equal(got: MessageBatch, sent: MessageBatch, got_user=(), user=None, rnd=None):
    """Decoded rows are the sent rows (values through ``rnd`` where the wire rounds)."""
    assert got.count == sent.count
    for f in ("kind", "origin", "n_values", "size"):
        assert np.array_equal(getattr(got, f), getattr(sent, f)), f
    for j in range(sent.count):
        nv = int(sent.n_values[j])
        if sent.kind[j] == K.USER:
            assert got_user[int(got.values[j, 0])] == user(
                int(sent.epoch[j]), int(sent.values[j, 0])
            )
            continue
        assert got.epoch[j] == sent.epoch[j]
        want = sent.values[j, :nv] if rnd is None else rnd(sent.values[j, :nv])
        assert np.array_equal(got.values[j, :nv], want, equal_nan=True)
        assert np.all(np.isnan(got.values[j, nv:]))


@pytest.mark.parametrize("name", ["ghedini", "power", "field", "large", "script"])
def test_real_packets_are_the_charged_bytes_and_decode_to_the_sent_rows(name):
    cap = capture(name)
    seen = set()
    for header, rows, packed, r in cap.packets():
        raw = wire.encode_packet_bytes(header, rows, cap.schema, user=cap.user, budget_bytes=190)
        assert len(raw) - codec.PACKET_HEADER_BYTES == packed.payload_bytes[r]
        assert len(raw) == packed.frame_bytes[r]
        sizes = [
            len(m) for m in wire.encode_messages(rows, header.sender_id, cap.schema, user=cap.user)
        ]
        assert sizes == rows.size.tolist()
        got = wire.decode_packet_bytes(raw, cap.index, cap.schema)
        assert got.header == header
        assert np.all(got.messages.sender == r)
        _assert_rows_equal(got.messages, rows, got.user, cap.user)
        seen.update(rows.kind.tolist())
    expected = {
        "ghedini": {K.FLOOD, K.NEIGHBORS},
        "power": {K.ESTIMATE, K.FLOOD, K.NEIGHBORS},
        "field": {K.FLOATCOUNTER, K.SECONDHOP, K.STIGMERGY, K.MEMBERSHIP},
        "large": {K.ESTIMATE, K.NEIGHBORS},
        "script": {K.USER},
    }[name]
    assert seen == expected


@pytest.mark.parametrize("name", ["ghedini", "power", "field"])
def test_decoded_values_are_what_the_simulators_receivers_got(name):
    """Every inbox row of the next steps equals the decoded row of the packet it came in."""
    cap = capture(name)
    by_ref = {}
    for header, rows, _, _ in cap.packets():
        got = wire.decode_packet_bytes(
            wire.encode_packet_bytes(header, rows, cap.schema), cap.index, cap.schema
        ).messages
        for j, ref in enumerate(rows.ref):
            by_ref[int(ref)] = (got, j)
    checked = 0
    for inbox in cap.inboxes:
        for m in range(inbox.count):
            got, j = by_ref[int(inbox.ref[m])]
            nv = int(inbox.n_values[m])
            fields = ("sender", "kind", "origin", "epoch", "n_values", "size")
            assert [getattr(got, f)[j] for f in fields] == [getattr(inbox, f)[m] for f in fields]
            assert np.array_equal(got.values[j, :nv], inbox.values[m, :nv], equal_nan=True)
            checked += 1
    assert checked > 100
    if name == "field":  # relayed counters keep their originator
        relayed = [
            (inbox.origin != cap.engine.ids[inbox.sender]) & (inbox.kind == K.FLOATCOUNTER)
            for inbox in cap.inboxes
        ]
        assert sum(int(r.sum()) for r in relayed) > 0


def test_neighbor_chunks_decode_padded_as_the_simulator_sends_them():
    cap = capture("ghedini")
    width = 3 * cap.engine.law.plan.chunk_size
    assert cap.schema.chunk_size == cap.engine.law.plan.chunk_size > 0
    checked = 0
    for header, rows, _, _ in cap.packets():
        got = wire.decode_packet_bytes(
            wire.encode_packet_bytes(header, rows, cap.schema), cap.index, cap.schema
        ).messages
        chunks = np.flatnonzero(got.kind == K.NEIGHBORS)
        if chunks.size:
            assert got.value_columns(chunks, width).shape == (chunks.size, width)
        checked += chunks.size
    assert checked > 50


def test_buzz_tables_deliver_float32_where_the_simulator_passes_float64():
    """estimator.encoding = "buzz": the documented difference, and only that."""
    cap = capture("buzz")
    to32 = lambda v: v.astype(np.float32).astype(np.float64)  # noqa: E731
    rounded = 0
    for header, rows, packed, r in cap.packets():
        raw = wire.encode_packet_bytes(header, rows, cap.schema)
        assert len(raw) == packed.frame_bytes[r]
        got = wire.decode_packet_bytes(raw, cap.index, cap.schema)
        _assert_rows_equal(got.messages, rows, rnd=to32)
        for j in range(rows.count):
            nv = rows.n_values[j]
            rounded += not np.array_equal(rows.values[j, :nv], got.messages.values[j, :nv])
    # 2-hop ranges/azimuths are float64 in the simulator; flooded positions are not
    # (the law rounds them to float32 when it makes them).
    assert rounded > 0


# --- round trips per kind ---------------------------------------------------------------

IDS = [*range(40), 42, 99, 100, 101, 999, 1000, 4242, 65535]
INDEX = {rid: i for i, rid in enumerate(IDS)}
FLOOD_LAYOUT = RecordLayout(("u2", "u2", "f4", "f4"), wrap=(False, True, False, False))
FLT_MAX = float(np.finfo(np.float32).max)
ids_st = st.sampled_from(IDS)
f32 = st.floats(-FLT_MAX, FLT_MAX, width=32, allow_nan=False)
f32_any = st.floats(width=32)  # compact rows carry NaN and ±inf too


def _schema(**kw) -> WireSchema:
    base = dict(
        traffic=True,
        law=True,
        compact=True,
        record_layout=FLOOD_LAYOUT,
        chunk_layout=CHUNK_LAYOUT,
        chunk_size=12,
        user=False,
    )
    return WireSchema(**{**base, **kw})


def _row(kind, origin, values, size, epoch=0, n_values=None) -> MessageBatch:
    vals = np.asarray(values, dtype=np.float64).reshape(1, -1)
    return MessageBatch.build(
        sender=np.zeros(1, np.int64),
        kind=kind,
        origin=np.array([origin]),
        values=vals,
        size=np.array([int(size)]),
        epoch=np.array([epoch]),
        n_values=n_values,
    )


def _roundtrip(rows: MessageBatch, sender: int, schema: WireSchema, user=None):
    header = PacketHeader(sender, 12.5, 45.0, 7.0, 3.0, 9)
    raw = wire.encode_packet_bytes(header, rows, schema, user=user)
    assert len(raw) == codec.PACKET_HEADER_BYTES + codec.buffer_size(rows.size)
    got = wire.decode_packet_bytes(raw, INDEX, schema)
    _assert_rows_equal(got.messages, rows, got.user, user)
    # What decodes re-encodes to the same bytes.
    again = wire.encode_packet_bytes(
        got.header, got.messages, schema, user=lambda e, i: got.user[i]
    )
    assert again == raw
    return got


@st.composite
def traffic_row(draw, sender: int):
    """A field-traffic row robot ``sender`` may send (counters are relayed)."""
    kind = draw(st.sampled_from([K.FLOATCOUNTER, K.SECONDHOP, K.STIGMERGY, K.MEMBERSHIP]))
    if kind == K.FLOATCOUNTER:
        origin = draw(ids_st)
        value = draw(st.one_of(st.integers(0, 2**24).map(float), f32))
        return _row(kind, origin, [value], floatcounter_sizes(np.array([origin]))[0])
    if kind == K.SECONDHOP:
        most = draw(st.sampled_from([VALUE_WIDTH, 8]))  # the widest message, or a few
        ids = draw(st.lists(ids_st, max_size=most, unique=True))
        nchars = codec.neighbor_list_nchars(len(ids), int(codec.decimal_digits(ids).sum()))
        size = secondhop_sizes(np.array([sender]), nchars)[0]
        return _row(kind, sender, np.array(ids, float).reshape(1, -1), size, n_values=len(ids))
    return _row(kind, sender, np.zeros((1, 0)), draw(st.integers(6, 300)))


@settings(SETTINGS, max_examples=60)
@given(st.data(), ids_st)
def test_traffic_kinds_round_trip(data, sender):
    rows = data.draw(st.lists(traffic_row(sender), min_size=1, max_size=6))
    _roundtrip(MessageBatch.concat(rows), sender, _schema(law=False))


@st.composite
def law_rows(draw, compact: bool, wide: bool):
    sender = draw(ids_st)
    kind = draw(st.sampled_from([K.ESTIMATE, K.FLOOD, K.NEIGHBORS]))
    if kind == K.ESTIMATE:
        k = draw(st.integers(1, 24))
        if compact:
            layout = float32_layout(k)
            vals = layout.quantize(np.array(draw(st.lists(f32_any, min_size=k, max_size=k))))
            return _row(kind, sender, vals, layout.message_size(6, 1)), sender
        vals = draw(st.lists(f32, min_size=k, max_size=k))
        return _row(kind, sender, vals, codec.float_table_message_size(6, k)), sender
    if kind == K.FLOOD:
        if compact:
            n = draw(st.integers(1, VALUE_WIDTH // FLOOD_LAYOUT.width))
            recs = np.column_stack(
                [
                    draw(st.lists(ids_st, min_size=n, max_size=n)),
                    draw(st.lists(st.integers(0, 2**20), min_size=n, max_size=n)),
                    np.array(draw(st.lists(f32_any, min_size=2 * n, max_size=2 * n))).reshape(n, 2),
                ]
            )
            rows = FLOOD_LAYOUT.quantize(recs)
            size = FLOOD_LAYOUT.message_size(6, n)
            return _row(kind, sender, rows.reshape(1, -1), size), sender
        origin = draw(ids_st)
        w = draw(st.integers(1, 8))
        vals = draw(st.lists(f32, min_size=w, max_size=w))
        epoch = draw(st.integers(-(2**24) + 1, 2**24 - 1))
        size = codec.float_table_message_size(codec.id_topic_nbytes(origin, "lflood"), w + 1)
        return _row(kind, origin, vals, size, epoch=epoch), sender
    layout = WIDE_CHUNK_LAYOUT if wide else CHUNK_LAYOUT
    take = draw(st.integers(1, 12))
    triples = np.column_stack(
        [
            draw(st.lists(ids_st, min_size=take, max_size=take)),
            np.array(
                draw(
                    st.lists(f32 if not compact else f32_any, min_size=2 * take, max_size=2 * take)
                )
            ).reshape(take, 2),
        ]
    )
    if compact:
        triples = layout.quantize(triples)
        size = layout.message_size(4, take)
    else:
        size = codec.float_table_message_size(4, 3 * take)
    values = np.full((1, 36), np.nan)
    values[0, : 3 * take] = triples.ravel()
    return _row(kind, sender, values, size, n_values=3 * take), sender


@SETTINGS
@given(st.data(), st.booleans(), st.booleans())
def test_law_kinds_round_trip(data, compact, wide):
    row, sender = data.draw(law_rows(compact, wide))
    schema = _schema(compact=compact, chunk_layout=WIDE_CHUNK_LAYOUT if wide else CHUNK_LAYOUT)
    if not compact:
        schema = _schema(compact=False, record_layout=None, chunk_layout=None)
    got = _roundtrip(row, sender, schema)
    if row.kind[0] == K.NEIGHBORS:
        assert got.messages.width == 36  # padded to 3 · chunk_size, as the simulator's


texts = st.text(
    st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=8
)
user_values = st.recursive(
    st.one_of(st.none(), st.integers(-(2**31), 2**31 - 1), f32, texts, st.binary(max_size=8)),
    lambda inner: st.dictionaries(st.one_of(st.integers(0, 99), texts), inner, max_size=4),
    max_leaves=8,
)


@settings(SETTINGS, max_examples=60)
@given(st.lists(st.tuples(texts, user_values), min_size=1, max_size=5))
def test_user_messages_round_trip_as_their_buzz_values(messages):
    sent = {3: messages}
    rows = MessageBatch.build(
        sender=np.zeros(len(messages), np.int64),
        kind=K.USER,
        origin=np.full(len(messages), 42),
        values=np.arange(len(messages), dtype=float)[:, None],
        size=np.array([codec.message_size(t, v) for t, v in messages]),
        epoch=np.full(len(messages), 3),
    )
    schema = WireSchema(user=True)
    got = _roundtrip(rows, 42, schema, user=lambda e, i: sent[e][i])
    assert list(got.user) == messages
    assert np.all(got.messages.epoch == -1)


# --- rows that cannot go on the wire ------------------------------------------------------


def test_rows_that_cannot_be_sent_at_their_size_raise_wire_errors():
    schema = _schema()
    hdr = PacketHeader(7, 0.0, 0.0, 0.0, 0.0)

    def enc(row, header=hdr, **kw):
        return wire.encode_packet_bytes(header, row, kw.pop("schema", schema), **kw)

    good = _row(K.FLOATCOUNTER, 7, [3.0], 26)  # 1 + (3 + 13) + 9
    assert len(enc(good)) == 40 + 4 + 2 + 26
    with pytest.raises(WireError, match="charged 27"):
        enc(_row(K.FLOATCOUNTER, 7, [3.0], 27))
    with pytest.raises(WireError, match="sender's"):
        enc(_row(K.ESTIMATE, 8, [1.0], float32_layout(1).message_size(6, 1)))
    with pytest.raises(WireError, match="smaller than any broadcast"):
        enc(_row(K.MEMBERSHIP, 7, np.zeros((1, 0)), 5))
    with pytest.raises(WireError, match="finite"):
        buzz = _schema(compact=False)
        enc(_row(K.ESTIMATE, 7, [np.nan], codec.float_table_message_size(6, 1)), schema=buzz)
    with pytest.raises(WireError, match="epoch"):
        size = codec.float_table_message_size(codec.id_topic_nbytes(7, "lflood"), 2)
        enc(_row(K.FLOOD, 7, [1.0], size, epoch=2**24), schema=_schema(compact=False))
    with pytest.raises(WireError, match="ids"):
        enc(_row(K.SECONDHOP, 7, [2.5], 100, n_values=1))
    with pytest.raises(WireError, match="no field traffic"):
        enc(good, schema=_schema(traffic=False))
    with pytest.raises(WireError, match="several senders"):
        two = MessageBatch.concat([good, _row(K.FLOATCOUNTER, 7, [4.0], 26)])
        enc(MessageBatch.build(np.array([0, 1]), K.FLOATCOUNTER, two.origin, two.values, two.size))
    with pytest.raises(WireError, match="budget"):
        enc(good, budget_bytes=31)
    with pytest.raises(WireError, match="sender_id"):
        enc(good, header=PacketHeader(70_000, 0.0, 0.0, 0.0, 0.0))
    user = _row(K.USER, 7, [0.0], codec.message_size("lambda", 1))
    with pytest.raises(WireError, match="would be read as ESTIMATE"):
        enc(user, schema=_schema(user=True), user=lambda e, i: ("lambda", 1))
    with pytest.raises(WireError, match="no user lookup"):
        enc(user, schema=_schema(user=True))
    assert issubclass(WireError, SwarmlinkError)


def test_shipped_field_sizes_fit_one_letter_topics():
    """The field defaults (8-byte membership, 20-byte stigmergy) are broadcasts."""
    schema = _schema(law=False)
    for kind, size, value in (
        (K.MEMBERSHIP, 8, b""),  # 1 + (3 + 1) + 3
        (K.STIGMERGY, 20, bytes(12)),
        (K.MEMBERSHIP, 7, {}),
        (K.MEMBERSHIP, 6, None),
    ):
        (msg,) = wire.encode_messages(_row(kind, 5, np.zeros((1, 0)), size), 5, schema)
        assert codec.decode_message(msg) == codec.Message(wire.OPAQUE_TOPICS[kind], value)


# --- corrupt input ---------------------------------------------------------------------


def _recrc(raw: bytes) -> bytes:
    crc = zlib.crc32(raw[8:], zlib.crc32(raw[:4]))
    return raw[:4] + struct.pack(">I", crc) + raw[8:]


@cache
def corpus() -> tuple[tuple[bytes, WireSchema, dict], ...]:
    """A few real packets of every program, with what decodes them."""
    out = []
    for name in ("ghedini", "power", "field", "large", "script", "buzz"):
        cap = capture(name)
        packets = list(cap.packets())
        for header, rows, _, _ in packets[-6:] + packets[:2]:
            raw = wire.encode_packet_bytes(header, rows, cap.schema, user=cap.user)
            out.append((raw, cap.schema, cap.index))
    return tuple(out)


def _decodes_faithfully_or_raises(raw: bytes, schema: WireSchema, index) -> None:
    """Only CorruptPacketError; whatever decodes re-encodes to the same bytes."""
    try:
        got = wire.decode_packet_bytes(raw, index, schema)
    except CorruptPacketError:
        return
    again = wire.encode_packet_bytes(
        got.header, got.messages, schema, user=lambda e, i: got.user[i]
    )
    assert again == raw


@SETTINGS
@given(st.binary(max_size=260), st.sampled_from(range(6)))
def test_random_bytes_raise_corrupt_packet_error(blob, which):
    _, schema, index = corpus()[which * 8]
    for data in (blob, _recrc(blob) if len(blob) >= 8 else blob):
        _decodes_faithfully_or_raises(data, schema, index)


@SETTINGS
@given(st.data())
def test_truncations_and_extensions_raise(data):
    raw, schema, index = data.draw(st.sampled_from(corpus()))
    cut = data.draw(st.integers(0, len(raw) - 1))
    for bad in (raw[:cut], raw + b"\x00", _recrc(raw[:cut]) if cut >= 8 else raw[:cut]):
        with pytest.raises(CorruptPacketError):
            wire.decode_packet_bytes(bad, index, schema)


@SETTINGS
@given(st.data())
def test_byte_flips_raise_or_decode_faithfully(data):
    raw, schema, index = data.draw(st.sampled_from(corpus()))
    pos = data.draw(st.integers(0, len(raw) - 1))
    flipped = bytearray(raw)
    flipped[pos] = data.draw(st.integers(0, 255).filter(lambda b: b != raw[pos]))
    with pytest.raises(CorruptPacketError):  # the CRC
        wire.decode_packet_bytes(bytes(flipped), index, schema)
    _decodes_faithfully_or_raises(_recrc(bytes(flipped)), schema, index)


def test_every_byte_of_real_packets_mutated_with_the_crc_fixed():
    """Seeded, exhaustive over positions: the structural checks, not the CRC, must hold."""
    rng = np.random.default_rng(10)
    outcomes = {"raised": 0, "decoded": 0}
    for raw, schema, index in corpus()[::6]:
        for pos in range(8, len(raw)):
            flipped = bytearray(raw)
            flipped[pos] ^= int(rng.integers(1, 256))
            forged = _recrc(bytes(flipped))
            try:
                got = wire.decode_packet_bytes(forged, index, schema)
            except CorruptPacketError:
                outcomes["raised"] += 1
                continue
            outcomes["decoded"] += 1
            again = wire.encode_packet_bytes(
                got.header, got.messages, schema, user=lambda e, i, g=got: g.user[i]
            )
            assert again == forged
    # Mutated float bytes of compact rows are other valid floats: those decode (and
    # re-encode to the same bytes); everything else raises.
    assert outcomes["raised"] > 0 and outcomes["decoded"] > 0


def test_structural_errors_name_the_problem():
    schema = _schema(law=False)
    hdr = PacketHeader(7, 0.0, 0.0, 0.0, 0.0)
    forge = lambda msgs: codec.encode_packet(hdr, msgs)  # noqa: E731
    cases = {
        "no message of this swarm": [("7lambda", 1.0)],
        "not a float": [("7floatcounter", 1)],
        "not a robot of this swarm": [("12345floatcounter", 1.0)],
        "neighbour list": [("7secondhop", ",,01")],
        "filler": [("v", "x")],
    }
    for why, msgs in cases.items():
        with pytest.raises(CorruptPacketError, match=why):
            wire.decode_packet_bytes(forge(msgs), INDEX, schema)
    with pytest.raises(wire.UnknownRobotError):
        wire.decode_packet_bytes(
            codec.encode_packet(PacketHeader(77, 0, 0, 0, 0), []), INDEX, schema
        )
    law = _schema()
    for why, msgs in {
        "non-canonical": [("lambda", b"\x7f\x80\x00\x01")],  # a signalling NaN
        "whole float32": [("lambda", b"\x00\x00\x00")],
        "entries, chunks carry": [("nbrs", CHUNK_LAYOUT.encode(np.tile([1, 2.0, 0.5], (13, 1))))],
        "not a robot": [("lflood", FLOOD_LAYOUT.encode([[77, 1, 0.0, 0.0]]))],
    }.items():
        with pytest.raises(CorruptPacketError, match=why):
            wire.decode_packet_bytes(forge(msgs), INDEX, law)
    buzz = _schema(compact=False, record_layout=None, chunk_layout=None)
    for why, msgs in {
        "keys are not 0, 1": [("lambda", {1: 1.0})],
        "not all floats": [("lambda", {0: 1})],
        "epoch": [("7lflood", {0: 0.5, 1: 1.0})],
    }.items():
        with pytest.raises(CorruptPacketError, match=why):
            wire.decode_packet_bytes(forge(msgs), INDEX, buzz)


def test_schema_of_the_engine_matches_its_programs():
    ghedini, field, script = capture("ghedini"), capture("field"), capture("script")
    assert ghedini.schema.law and ghedini.schema.compact and not ghedini.schema.traffic
    assert ghedini.schema.record_layout == ghedini.engine.law.record_layout()
    assert field.schema.traffic and not field.schema.law and not field.schema.user
    assert script.schema == WireSchema(user=True)
    assert SUFFIX[K.ESTIMATE] == "lambda"  # the topics the sizes count


_ENCODE_LAYOUTS = [
    CHUNK_LAYOUT,
    WIDE_CHUNK_LAYOUT,
    RecordLayout(("u2", "u2", "f4", "f4"), wrap=(False, True, False, False)),
    RecordLayout(("u4", "u2", "f4")),
    RecordLayout(("i2", "f4")),
    float32_layout(3),
]


def _encode_outcome(fn, *args):
    try:
        return fn(*args)
    except (ValueError, TypeError) as err:
        return type(err), str(err)


@pytest.mark.parametrize("layout", _ENCODE_LAYOUTS, ids=lambda lay: "-".join(lay.columns))
def test_layout_encode_writes_quantize(layout):
    # RecordLayout.encode writes the rows without quantize's rounded copy: its bytes must
    # decode to quantize's values, and it must refuse what quantize refuses, alike.
    rng = np.random.default_rng(7)
    ints = {"u2": (0, 65536), "u4": (0, 2**32), "i2": (-32768, 32768)}
    for trial in range(60):
        r = int(rng.integers(0, 5))
        rows = np.empty((r, layout.width))
        for c, kind in enumerate(layout.columns):
            if kind == "f4":
                rows[:, c] = rng.normal(scale=10.0 ** rng.integers(-40, 40), size=r)
            else:
                lo, hi = ints[kind]
                rows[:, c] = rng.integers(lo, hi, size=r)
        if r and trial % 3 == 0:
            # One odd cell: NaN, inf, a fraction, out of range, a wrap, float32 overflow.
            odd = [np.nan, np.inf, -np.inf, 0.5, -1.0, 70000.0, 2.0**33, 1e300]
            rows[int(rng.integers(r)), int(rng.integers(layout.width))] = odd[trial % len(odd)]
        encoded = _encode_outcome(layout.encode, rows)
        quantized = _encode_outcome(layout.quantize, rows)
        if isinstance(encoded, bytes):
            np.testing.assert_array_equal(layout.decode(encoded), quantized)
        else:
            assert encoded == quantized


# --- the decoder against its previous definition -------------------------------------------
#
# decode_packet_bytes and codec.decode_packet were rewritten for speed (offsets instead of a
# reader object, sizes from the length prefixes, cached topic classes, the canonical check
# only for rows that hold a NaN). What follows is the previous implementation, verbatim
# but for names: the tests below require the same output, bit for bit, or the same
# exception and message, on real packets, their mutations and random bytes.

import re  # noqa: E402


class _RefReader:
    """Bounds-checked cursor over bytes; every failure is a CorruptPacketError."""

    def __init__(self, data: bytes, pos: int = 0, end: int | None = None) -> None:
        self.data = data
        self.pos = pos
        self.end = len(data) if end is None else end

    def take(self, n: int) -> bytes:
        if self.pos + n > self.end:
            raise CorruptPacketError(
                f"truncated: need {n} bytes at offset {self.pos}, only {self.end - self.pos} left"
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def u8(self) -> int:
        return self.take(1)[0]

    def u16(self) -> int:
        return codec._U16.unpack(self.take(2))[0]

    def value(self, depth: int = 0) -> codec.BuzzValue:
        if depth > codec._MAX_DEPTH:
            raise CorruptPacketError(f"tables nest deeper than {codec._MAX_DEPTH} levels")
        kind = self.u8()
        if kind == codec.TYPE_NIL:
            return None
        if kind == codec.TYPE_INT:
            return codec._I32.unpack(self.take(4))[0]
        if kind == codec.TYPE_FLOAT:
            return codec._float_from_words(*codec._FLOAT_BODY.unpack(self.take(8)))
        if kind == codec.TYPE_STRING:
            raw = self.take(self.u16())
            if b"\x00" in raw:
                raise CorruptPacketError("NUL byte inside a string")
            try:
                return raw.decode("utf-8")
            except UnicodeDecodeError:
                raise CorruptPacketError("string is not valid UTF-8") from None
        if kind == codec.TYPE_BYTES:
            return self.take(self.u16())
        if kind == codec.TYPE_TABLE:
            count = self.u8()
            table: dict[int | str, codec.BuzzValue] = {}
            for _ in range(count):
                key = self.value(depth + 1)
                if not isinstance(key, (int, str)):
                    raise CorruptPacketError(f"table key of type {type(key).__name__}")
                if key in table:
                    raise CorruptPacketError(f"duplicate table key {key!r}")
                table[key] = self.value(depth + 1)
            return table
        raise CorruptPacketError(f"unknown Buzz type code {kind}")


def _ref_read_message(reader: _RefReader) -> codec.Message:
    kind = reader.u8()
    if kind != codec.MSG_BROADCAST:
        raise CorruptPacketError(f"unknown message type {kind} (only broadcast = 0)")
    topic = reader.value()
    if not isinstance(topic, str):
        raise CorruptPacketError("message topic is not a string")
    return codec.Message(topic, reader.value())


def _ref_codec_decode_packet(data: bytes) -> codec.Packet:
    """Parse and verify a packet; raises :class:`CorruptPacketError` on any inconsistency."""
    data = bytes(data)
    if len(data) < codec.PACKET_HEADER_BYTES + codec.BUFFER_HEADER_BYTES:
        raise CorruptPacketError(
            f"truncated: {len(data)} bytes, a packet has at least "
            f"{codec.PACKET_HEADER_BYTES + codec.BUFFER_HEADER_BYTES}"
        )
    sender, number, crc, t_s, lat, lon, alt = struct.Struct(">HHIdddd").unpack_from(data)
    if codec._crc(data[:4], data[codec._CRC_START :]) != crc:
        raise CorruptPacketError("CRC-32 mismatch (bit errors or truncation)")
    header = codec.PacketHeader(sender, t_s, lat, lon, alt, number)
    try:
        codec._check_header(header)
    except ValueError as err:
        raise CorruptPacketError(f"bad header: {err}") from None
    buf_len, count = codec._BUF_HEADER.unpack_from(data, codec.PACKET_HEADER_BYTES)
    if buf_len != len(data) - codec.PACKET_HEADER_BYTES:
        raise CorruptPacketError(
            f"buffer length field says {buf_len} bytes, packet holds "
            f"{len(data) - codec.PACKET_HEADER_BYTES}"
        )
    reader = _RefReader(data, codec.PACKET_HEADER_BYTES + codec.BUFFER_HEADER_BYTES)
    messages = []
    for _ in range(count):
        length = reader.u16()
        if length == 0:
            raise CorruptPacketError("zero-length message")
        end = reader.pos + length
        if end > reader.end:
            raise CorruptPacketError("truncated: message runs past the end of the packet")
        sub = _RefReader(data, reader.pos, end)
        messages.append(_ref_read_message(sub))
        if sub.pos != end:
            raise CorruptPacketError("message length prefix disagrees with its content")
        reader.pos = end
    if reader.pos != reader.end:
        raise CorruptPacketError(f"{reader.end - reader.pos} trailing bytes after {count} messages")
    return codec.Packet(header, tuple(messages))


def _ref_known(ids, id_to_index, what: str) -> None:
    for rid in ids:
        if rid not in id_to_index:
            raise wire.UnknownRobotError(f"{what} names robot {rid}, not a robot of this swarm")


def _ref_as_integer_ids(vals, id_to_index, what: str) -> None:
    if not (np.all(np.isfinite(vals)) and np.all(vals == np.rint(vals))):
        raise CorruptPacketError(f"{what}: robot ids that are not integers")
    _ref_known([int(v) for v in vals], id_to_index, what)


def _ref_table_floats(value: codec.BuzzValue, what: str):
    """A Buzz table ``{0: f0, 1: f1, …}`` of floats (keys in order) as an array."""
    if not isinstance(value, dict) or not value:
        raise CorruptPacketError(f"{what}: expected a non-empty table of floats")
    if list(value) != list(range(len(value))):
        raise CorruptPacketError(f"{what}: table keys are not 0, 1, … in order")
    if not all(type(v) is float for v in value.values()):
        raise CorruptPacketError(f"{what}: table values are not all floats")
    return np.array(list(value.values()), dtype=np.float64)


def _ref_layout_decode(layout, data: bytes):
    """RecordLayout.decode as it was before it read rows with struct (numpy columns)."""
    if len(data) % layout.itemsize:
        raise CorruptPacketError(
            f"compact payload of {len(data)} bytes is not a whole number of "
            f"{layout.itemsize}-byte rows"
        )
    if all(c == "f4" for c in layout.columns):
        return np.frombuffer(data, dtype=">f4").astype(np.float64).reshape(-1, layout.width)
    rec = np.frombuffer(data, dtype=layout.dtype)
    out = np.empty((rec.shape[0], layout.width))
    for i in range(layout.width):
        out[:, i] = rec[f"c{i}"]
    return out


def _ref_compact_rows(layout, value: codec.BuzzValue, what: str):
    """(R ≥ 1, width) rows of a binary string; only bytes an encoder emits decode."""
    if not isinstance(value, bytes) or not value:
        raise CorruptPacketError(f"{what}: expected non-empty binary rows")
    with np.errstate(invalid="ignore"):  # signalling NaNs (rejected just below)
        rows = _ref_layout_decode(layout, value)
    if not layout.canonical(value):
        raise CorruptPacketError(f"{what}: rows no encoder emits (non-canonical)")
    return rows


def _ref_check_width(n: int, what: str) -> None:
    if n > VALUE_WIDTH:
        raise CorruptPacketError(f"{what}: {n} values, a message carries at most {VALUE_WIDTH}")


def _ref_secondhop_ids(value: codec.BuzzValue, id_to_index) -> list[int]:
    if not isinstance(value, str) or not value.startswith(","):
        raise CorruptPacketError("SECONDHOP: expected a string ',' + ',<id>' per neighbour")
    if value == ",":
        return []
    parts = value[1:].split(",")
    if parts[0] != "" or not all(re.fullmatch(r"0|[1-9][0-9]{0,9}", p) for p in parts[1:]):
        raise CorruptPacketError("SECONDHOP: the neighbour list is not ',' + ',<id>'…")
    ids = [int(p) for p in parts[1:]]
    _ref_check_width(len(ids), "SECONDHOP")
    _ref_known(ids, id_to_index, "SECONDHOP")
    return ids


def _ref_decode_row(schema: WireSchema, kind, value, id_to_index):
    """``(epoch, values)`` of one message of ``kind`` (USER handled by the caller)."""
    name = kind.name
    if kind == MessageKind.FLOATCOUNTER:
        if type(value) is not float:
            raise CorruptPacketError("FLOATCOUNTER: the value is not a float")
        return 0, [value]
    if kind == MessageKind.SECONDHOP:
        return 0, [float(i) for i in _ref_secondhop_ids(value, id_to_index)]
    if kind in wire.OPAQUE_TOPICS:
        if not (value is None or value == {} or (isinstance(value, bytes) and not any(value))):
            raise CorruptPacketError(f"{name}: not the filler this traffic sends")
        return 0, []
    if kind == MessageKind.ESTIMATE:
        if schema.compact:
            if not isinstance(value, bytes) or not value or len(value) % 4:
                raise CorruptPacketError("ESTIMATE: expected whole float32 values")
            _ref_check_width(len(value) // 4, name)
            return 0, _ref_compact_rows(float32_layout(len(value) // 4), value, name).ravel()
        vals = _ref_table_floats(value, name)
        _ref_check_width(vals.size, name)
        return 0, vals
    if kind == MessageKind.FLOOD:
        if schema.compact:
            if schema.record_layout is None:
                raise CorruptPacketError("FLOOD: this swarm's estimator floods no records")
            rows = _ref_compact_rows(schema.record_layout, value, name)
            _ref_check_width(rows.size, name)
            _ref_known([int(v) for v in rows[:, 0]], id_to_index, name)
            return 0, rows.ravel()
        vals = _ref_table_floats(value, name)
        if vals.size < 2:
            raise CorruptPacketError("FLOOD: a record table holds an epoch and ≥ 1 value")
        _ref_check_width(vals.size - 1, name)
        stamp = vals[0]
        if stamp != np.rint(stamp) or abs(stamp) >= wire._FLOAT32_EXACT:
            raise CorruptPacketError(f"FLOOD: epoch {stamp!r} is not an integer within ±2^24")
        return int(stamp), vals[1:]
    if kind == MessageKind.NEIGHBORS:
        if schema.compact:
            if schema.chunk_layout is None:
                raise CorruptPacketError("NEIGHBORS: the schema has no chunk layout")
            triples = _ref_compact_rows(schema.chunk_layout, value, name)
        else:
            vals = _ref_table_floats(value, name)
            if vals.size % 3:
                raise CorruptPacketError("NEIGHBORS: not (id, range, azimuth) triples")
            triples = vals.reshape(-1, 3)
            if np.any(np.abs(triples[:, 0]) >= wire._FLOAT32_EXACT):
                raise CorruptPacketError("NEIGHBORS: ids beyond 2^24")
        if schema.chunk_size and triples.shape[0] > schema.chunk_size:
            raise CorruptPacketError(
                f"NEIGHBORS: {triples.shape[0]} entries, chunks carry {schema.chunk_size}"
            )
        _ref_check_width(triples.size, name)
        _ref_as_integer_ids(triples[:, 0], id_to_index, name)
        return 0, triples.ravel()
    raise CorruptPacketError(f"unknown message kind {kind}")  # pragma: no cover


def _ref_decode_packet_bytes(data: bytes, id_to_index, schema: WireSchema) -> wire.DecodedPacket:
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
    packet = _ref_codec_decode_packet(data)
    header = packet.header
    _ref_known([header.sender_id], id_to_index, "the header")
    sender = int(id_to_index[header.sender_id])
    kinds, origins, epochs, rows, sizes = [], [], [], [], []
    user: list[tuple[str, codec.BuzzValue]] = []
    for msg in packet.messages:
        kind, origin = schema.classify(msg.topic)
        if origin is None:
            origin = header.sender_id
        else:
            _ref_known([origin], id_to_index, f"topic {msg.topic!r}")
        if kind == MessageKind.USER:
            epoch, vals = -1, [float(len(user))]
            user.append((msg.topic, msg.value))
        else:
            epoch, vals = _ref_decode_row(schema, kind, msg.value, id_to_index)
        kinds.append(int(kind))
        origins.append(origin)
        epochs.append(epoch)
        rows.append(np.asarray(vals, dtype=np.float64))
        sizes.append(codec.message_size(msg.topic, msg.value))
    n = len(rows)
    pad = [
        3 * schema.chunk_size if k == MessageKind.NEIGHBORS and schema.chunk_size else 0
        for k in kinds
    ]
    width = max([r.size for r in rows] + pad, default=1)
    values = np.full((n, width), np.nan)
    for i, r in enumerate(rows):
        values[i, : r.size] = r
    batch = MessageBatch(
        sender=np.full(n, sender, dtype=np.int64),
        kind=np.array(kinds, dtype=np.int64),
        origin=np.array(origins, dtype=np.int64),
        epoch=np.array(epochs, dtype=np.int64),
        values=values,
        n_values=np.array([r.size for r in rows], dtype=np.int64),
        size=np.array(sizes, dtype=np.int64),
        ref=np.full(n, -1, dtype=np.int64),
    )
    return wire.DecodedPacket(header, batch, tuple(user))


def _outcome(fn, *args):
    """What a decoder makes of the bytes: its output as comparable bytes, or the error."""
    try:
        got = fn(*args)
    except CorruptPacketError as err:
        return type(err), str(err)
    m = got.messages
    arrays = [
        (f, a.dtype.str, a.shape, a.tobytes())
        for f in ("sender", "kind", "origin", "epoch", "values", "n_values", "size", "ref")
        for a in [getattr(m, f)]
    ]
    return got.header, arrays, repr(got.user)


def _same_as_reference(raw: bytes, schema: WireSchema, index) -> None:
    want = _outcome(_ref_decode_packet_bytes, raw, index, schema)
    assert _outcome(wire.decode_packet_bytes, raw, index, schema) == want
    try:
        packet = _ref_codec_decode_packet(raw)
    except CorruptPacketError as err:
        with pytest.raises(type(err)) as info:
            codec.decode_packet(raw)
        assert str(info.value) == str(err)
        return
    assert codec.decode_packet(raw) == packet
    # A message's length prefix is its message_size (what the rows' size column says).
    _, parts = codec._decode_packet_parts(raw)
    assert [s for _, _, s in parts] == [
        codec.message_size(m.topic, m.value) for m in packet.messages
    ]


def test_decoding_real_packets_and_every_mutation_is_the_reference():
    rng = np.random.default_rng(7)
    for raw, schema, index in corpus():
        _same_as_reference(raw, schema, index)
        for pos in range(int(rng.integers(3)), len(raw), 3):
            flipped = bytearray(raw)
            flipped[pos] ^= int(rng.integers(1, 256))
            _same_as_reference(bytes(flipped), schema, index)
            _same_as_reference(_recrc(bytes(flipped)), schema, index)
            _same_as_reference(_recrc(raw[:pos]) if pos >= 8 else raw[:pos], schema, index)


@SETTINGS
@given(st.data())
def test_decoding_random_edits_is_the_reference(data):
    raw, schema, index = data.draw(st.sampled_from(corpus()))
    edited = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(40, len(edited)))
        cut = data.draw(st.integers(0, 6))
        edited[at : at + cut] = data.draw(st.binary(max_size=6))
    _same_as_reference(_recrc(bytes(edited)), schema, index)
    # Another swarm (ids missing) and another schema read the same bytes the same way.
    _same_as_reference(raw, schema, {k: v for k, v in list(index.items())[::2]})
    _same_as_reference(raw, data.draw(st.sampled_from(corpus()))[1], index)


_VALUES = st.recursive(
    st.none()
    | st.integers(-(2**31), 2**31 - 1)
    | st.floats(-(2.0**100), 2.0**100, width=32)
    | st.text(max_size=6).filter(lambda t: "\x00" not in t)
    | st.binary(max_size=24),
    lambda inner: st.dictionaries(st.integers(0, 5) | st.text(max_size=2), inner, max_size=4),
    max_leaves=8,
)
_TOPICS = st.sampled_from(
    [
        "lambda",
        "lflood",
        "nbrs",
        "7lflood",
        "v",
        "s",
        "7floatcounter",
        "12secondhop",
        "99floatcounter",
        "user",
        "",
        "7",
    ]
) | st.text(max_size=4)


@SETTINGS
@given(
    st.lists(st.tuples(_TOPICS, _VALUES), max_size=4),
    st.sampled_from(range(6)),
    st.integers(0, 3),
)
def test_decoding_any_messages_is_the_reference(messages, which, sender):
    """Random (topic, value) messages, valid or not for the schema, decode or raise alike."""
    _, schema, index = corpus()[which * 8]
    sender_id = sorted(index)[sender] if sender < 3 else 65000
    raw = codec.encode_packet(PacketHeader(sender_id, 1.5, 29.0, -13.0, 10.0, 3), messages)
    _same_as_reference(raw, schema, index)
    for s in (WireSchema(traffic=True, user=True), _schema(compact=False, record_layout=None)):
        _same_as_reference(raw, s, index)


@SETTINGS
@given(
    st.sampled_from(_ENCODE_LAYOUTS),
    st.lists(
        st.binary(min_size=4, max_size=4)
        | st.sampled_from(
            [b"\x7f\x80\x00\x01", b"\xff\xc0\x00\x00", b"\x7f\x80\x00\x00", b"\xff\x80\x00\x00"]
        ),
        max_size=12,
    ),
)
def test_compact_rows_checks_canonical_exactly_when_the_reference_does(layout, words):
    """The NaN-sum shortcut before canonical rejects exactly what decode + canonical do."""
    blob = b"".join(words)
    assert _outcome_rows(wire._compact_rows, layout, blob) == _outcome_rows(
        _ref_compact_rows, layout, blob
    )


@SETTINGS
@given(
    st.sampled_from([*_ENCODE_LAYOUTS, float32_layout(1), RecordLayout(("i2", "u2"))]),
    st.lists(
        st.binary(min_size=4, max_size=4)
        | st.sampled_from([b"\x7f\xc0\x12\x34", b"\xff\xff\xff\xff", b"\x7f\x80\x00\x01"]),
        max_size=12,
    ),
    st.integers(0, 3),
)
def test_layout_decode_is_the_numpy_decoder_bit_for_bit(layout, words, cut):
    """RecordLayout.decode (struct) gives the array the numpy column copies gave: same
    dtype, shape and bits (NaN payloads included), or the same error."""
    blob = b"".join(words)
    blob = blob[: len(blob) - cut] if cut <= len(blob) else blob

    def outcome(fn):
        try:
            with np.errstate(invalid="ignore"):
                rows = fn(layout, blob)
        except CorruptPacketError as err:
            return str(err)
        return rows.dtype.str, rows.shape, rows.tobytes()

    assert outcome(RecordLayout.decode) == outcome(_ref_layout_decode)


def _outcome_rows(fn, layout, blob):
    try:
        rows = fn(layout, blob, "X")
    except CorruptPacketError as err:
        return str(err)
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, layout.width)
    return rows.dtype.str, rows.shape, rows.tobytes()


def test_classification_cache_is_classify_and_bounded():
    schema = WireSchema(traffic=True, law=True, compact=False, user=True)
    topics = ["lambda", "7lflood", "v", "3floatcounter", "x", "01floatcounter"]
    for topic in topics * 2:
        assert schema._classify_cached(topic) == schema.classify(topic)
    for i in range(wire._CLASSIFIED_MAX + 10):
        schema._classify_cached(f"u{i}")
    assert len(schema._classified) <= wire._CLASSIFIED_MAX
    with pytest.raises(CorruptPacketError, match="no message"):
        WireSchema(law=True)._classify_cached("x")
    assert "x" not in WireSchema(law=True)._classified
