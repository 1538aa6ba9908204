"""Buzz codec: sizes vs SPEC §8, sizes vs encodings, float32 round trip, packet fuzzing."""

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.radio import codec
from swarmlink.radio.codec import CorruptPacketError, Message, PacketHeader

FLT_MAX = float(np.finfo(np.float32).max)

# --- strategies --------------------------------------------------------------------------

texts = st.text(
    alphabet=st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
    max_size=12,
)
floats32 = st.floats(min_value=-FLT_MAX, max_value=FLT_MAX, allow_nan=False, width=32)
int32s = st.integers(-(2**31), 2**31 - 1)
scalars = st.one_of(st.none(), int32s, floats32, texts, st.binary(max_size=12))
values = st.recursive(
    scalars,
    lambda inner: st.dictionaries(st.one_of(int32s, texts), inner, max_size=5),
    max_leaves=12,
)
headers = st.builds(
    PacketHeader,
    sender_id=st.integers(0, 0xFFFF),
    send_time_s=st.floats(-1e9, 1e9, allow_nan=False),
    latitude_deg=st.floats(-90, 90),
    longitude_deg=st.floats(-180, 180),
    altitude_m=st.floats(-1e4, 1e5, allow_nan=False),
    packet_number=st.integers(0, 0xFFFF),
)
messages = st.lists(st.builds(Message, topic=texts, value=values), max_size=6)


def recrc(packet: bytes) -> bytes:
    """Rewrite the CRC field so structural checks, not the CRC, must catch an error."""
    crc = zlib.crc32(packet[8:], zlib.crc32(packet[:4]))
    return packet[:4] + struct.pack(">I", crc) + packet[8:]


# --- sizes against SPEC §8 ----------------------------------------------------------------


def test_floatcounter_message_is_27_bytes():
    assert codec.message_size("24floatcounter", 1234.0) == 27
    assert len(codec.encode_message("24floatcounter", 1234.0)) == 27
    assert codec.float_message_size("24floatcounter") == 27


@pytest.mark.parametrize("k", range(0, 12))
def test_secondhop_message_is_19_plus_3k(k):
    ids = range(25, 25 + k)
    value = "," + "".join(f",{i}" for i in ids)
    assert codec.message_size("24secondhop", value) == 19 + 3 * k
    assert len(codec.encode_message("24secondhop", value)) == 19 + 3 * k
    nchars = codec.neighbor_list_nchars(k, codec.decimal_digits(np.array(list(ids))).sum())
    assert nchars == len(value)
    assert codec.string_message_size("24secondhop", nchars) == 19 + 3 * k


def test_value_sizes_match_buzz_layout():
    assert codec.value_size(None) == 1
    assert codec.value_size(7) == 5
    assert codec.value_size(0.5) == 9
    assert codec.value_size("abc") == 6
    state = {i: float(i) for i in range(5)}  # a 5-float estimator record
    assert codec.value_size(state) == 2 + 5 * (5 + 9) == 72
    assert codec.float_table_size(5) == 72
    assert codec.float_table_message_size("24lambda", 5) == codec.message_size("24lambda", state)


def test_binary_strings_cost_what_a_string_costs_and_carry_nul_bytes():
    raw = b"\x00\x01\xff\x00"  # a compact row: NUL and non-UTF-8 bytes
    assert codec.value_size(raw) == codec.value_size("abcd") == 3 + 4
    assert codec.encode_value(raw) == b"\x10\x00\x04" + raw
    assert codec.decode_value(codec.encode_value(raw)) == raw
    assert codec.decode_value(codec.encode_value(bytearray(raw))) == raw
    assert codec.string_message_size("lflood", 4) == codec.message_size("lflood", raw)
    with pytest.raises(ValueError, match="NUL"):
        codec.encode_value(raw.decode("latin-1"))  # a Buzz (C) string cannot
    with pytest.raises(ValueError, match="uint16"):
        codec.value_size(bytes(70_000))
    with pytest.raises(CorruptPacketError, match="truncated"):
        codec.decode_value(codec.encode_value(raw)[:-1])


def test_float_encoding_is_bit_compatible_with_buzz():
    # buzzmsg_serialize_float: frexpf, mant = (|f| - 0.5)·2^32 + 1 with sign, then exponent.
    assert codec.encode_value(1.0) == bytes([2]) + struct.pack(">ii", 1, 1)
    assert codec.encode_value(0.75) == bytes([2]) + struct.pack(">ii", 0x40000001, 0)
    assert codec.encode_value(-3.0) == bytes([2]) + struct.pack(">ii", -0x40000001, 2)
    assert codec.encode_value(0.0) == bytes([2]) + struct.pack(">ii", 0, 0)
    assert codec.encode_value(-1) == bytes([1]) + b"\xff\xff\xff\xff"
    assert codec.encode_value("hi") == b"\x03\x00\x02hi"


@given(st.floats(min_value=-FLT_MAX, max_value=FLT_MAX, allow_nan=False))
def test_float_round_trip_within_float32_precision(x):
    back = codec.decode_value(codec.encode_value(x))
    assert abs(back - x) <= max(abs(x) * 2.0**-24, 2.0**-150)
    assert back == float(np.float32(x))


@given(floats32)
def test_float32_values_round_trip_exactly(x):
    assert codec.decode_value(codec.encode_value(x)) == x


@given(values)
def test_value_size_agrees_with_encoding(value):
    assert codec.value_size(value) == len(codec.encode_value(value))


@given(texts, values)
def test_message_size_agrees_with_encoding_and_round_trips(topic, value):
    raw = codec.encode_message(topic, value)
    assert codec.message_size(topic, value) == len(raw)
    msg = codec.decode_message(raw)
    assert msg.topic == topic
    assert msg.value == value


@given(st.lists(st.integers(0, 10**9), max_size=50), st.sampled_from(["floatcounter", "x", ""]))
def test_vectorized_topic_sizes_agree_with_message_size(ids, suffix):
    ids_arr = np.array(ids, dtype=np.int64)
    nbytes = codec.id_topic_nbytes(ids_arr, suffix)
    assert codec.decimal_digits(ids_arr).tolist() == [len(str(i)) for i in ids]
    want_float = [codec.message_size(f"{i}{suffix}", 1.5) for i in ids]
    want_int = [codec.message_size(f"{i}{suffix}", 3) for i in ids]
    want_str = [codec.message_size(f"{i}{suffix}", "ab," * (i % 5)) for i in ids]
    assert codec.float_message_size(nbytes).tolist() == want_float
    assert codec.int_message_size(nbytes).tolist() == want_int
    assert codec.string_message_size(nbytes, 3 * (ids_arr % 5)).tolist() == want_str


def test_bad_values_raise_clear_errors():
    with pytest.raises(ValueError, match="NUL"):
        codec.encode_message("a\x00b", 1)
    with pytest.raises(ValueError, match="int32"):
        codec.value_size(2**31)
    with pytest.raises(TypeError, match="bool"):
        codec.encode_value(True)
    with pytest.raises(ValueError, match="finite"):
        codec.encode_value(math.inf)
    with pytest.raises(ValueError, match="float32"):
        codec.encode_value(1e39)
    with pytest.raises(TypeError, match="topic"):
        codec.message_size(5, 1)
    with pytest.raises(TypeError, match="keys"):
        codec.encode_value({1.5: 1})
    with pytest.raises(ValueError, match="255"):
        codec.encode_value({i: None for i in range(256)})
    with pytest.raises(TypeError, match="not a Buzz value"):
        codec.value_size([1, 2])
    deep: dict = {}
    for _ in range(20):
        deep = {0: deep}
    with pytest.raises(ValueError, match="nest"):
        codec.encode_value(deep)
    with pytest.raises(ValueError, match="sender_id"):
        codec.encode_packet(PacketHeader(70000, 0.0, 0.0, 0.0, 0.0), [])
    with pytest.raises(ValueError, match="latitude"):
        codec.encode_packet(PacketHeader(1, 0.0, 91.0, 0.0, 0.0), [])


# --- packets -----------------------------------------------------------------------------


@given(headers, messages)
def test_packet_round_trip_and_size(header, msgs):
    raw = codec.encode_packet(header, msgs)
    sizes = [codec.message_size(m.topic, m.value) for m in msgs]
    assert len(raw) == codec.frame_size(codec.buffer_size(sizes))
    pkt = codec.decode_packet(raw)
    assert pkt.header == header
    assert pkt.messages == tuple(msgs)


def test_packet_accepts_tuples_and_encoded_messages_and_wraps_number():
    header = PacketHeader(24, 1.5, 29.0675, -13.6623, 10.0, packet_number=65537)
    raw = codec.encode_packet(
        header, [("24floatcounter", 3.0), codec.encode_message("24secondhop", ",,25")]
    )
    pkt = codec.decode_packet(raw)
    assert pkt.header.packet_number == 1
    assert pkt.messages == (Message("24floatcounter", 3.0), Message("24secondhop", ",,25"))
    with pytest.raises(ValueError, match="malformed"):
        codec.encode_packet(header, [b"\x00\x03"])


@settings(max_examples=150)
@given(headers, messages, st.data())
def test_truncated_packets_raise(header, msgs, data):
    raw = codec.encode_packet(header, msgs)
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(CorruptPacketError):
        codec.decode_packet(raw[:cut])
    with pytest.raises(CorruptPacketError):
        codec.decode_packet(raw + b"\x00")


@settings(max_examples=200)
@given(headers, messages, st.data())
def test_bit_errors_raise(header, msgs, data):
    raw = bytearray(codec.encode_packet(header, msgs))
    n_flips = data.draw(st.integers(1, 8))
    for _ in range(n_flips):
        bit = data.draw(st.integers(0, 8 * len(raw) - 1))
        raw[bit // 8] ^= 1 << (bit % 8)
    if bytes(raw) == codec.encode_packet(header, msgs):
        return  # the flips cancelled out
    with pytest.raises(CorruptPacketError):
        codec.decode_packet(bytes(raw))


@given(st.binary(max_size=300))
def test_random_bytes_raise(blob):
    with pytest.raises(CorruptPacketError):
        codec.decode_packet(blob)


@settings(max_examples=300)
@given(headers, messages, st.data())
def test_structural_corruption_never_yields_wrong_output(header, msgs, data):
    """With the CRC recomputed, decoding either raises or reads the bytes faithfully."""
    raw = bytearray(codec.encode_packet(header, msgs))
    pos = data.draw(st.integers(codec.PACKET_HEADER_BYTES, len(raw) - 1))
    raw[pos] = data.draw(st.integers(0, 255))
    forged = recrc(bytes(raw))
    try:
        pkt = codec.decode_packet(forged)
    except CorruptPacketError:
        return
    assert codec.encode_packet(pkt.header, pkt.messages) == forged


def test_structural_checks_name_the_problem():
    header = PacketHeader(3, 0.0, 0.0, 0.0, 0.0)
    raw = codec.encode_packet(header, [("t", 1.0)])
    body = codec.PACKET_HEADER_BYTES
    count_plus_one = raw[: body + 2] + struct.pack(">H", 2) + raw[body + 4 :]
    with pytest.raises(CorruptPacketError, match="truncated"):
        codec.decode_packet(recrc(count_plus_one))
    bad_len = raw[:body] + struct.pack(">H", 99) + raw[body + 2 :]
    with pytest.raises(CorruptPacketError, match="buffer length"):
        codec.decode_packet(recrc(bad_len))
    # Float words no Buzz encoder emits: zero mantissa with non-zero exponent.
    msg_at = body + codec.BUFFER_HEADER_BYTES + codec.MESSAGE_LENGTH_BYTES
    float_at = msg_at + 1 + 4 + 1  # message type, topic object "t", float type byte
    noncanon = raw[:float_at] + struct.pack(">ii", 0, 7) + raw[float_at + 8 :]
    with pytest.raises(CorruptPacketError, match="non-canonical"):
        codec.decode_packet(recrc(noncanon))
    flipped = bytearray(raw)
    flipped[-1] ^= 0x01
    with pytest.raises(CorruptPacketError, match="CRC"):
        codec.decode_packet(bytes(flipped))
    bad_type = raw[:msg_at] + b"\x07" + raw[msg_at + 1 :]
    with pytest.raises(CorruptPacketError, match="message type"):
        codec.decode_packet(recrc(bad_type))


def test_decode_message_rejects_trailing_and_truncated_bytes():
    raw = codec.encode_message("abc", {1: "x", "k": -2.5})
    with pytest.raises(CorruptPacketError, match="trailing"):
        codec.decode_message(raw + b"\x00")
    for cut in range(len(raw)):
        with pytest.raises(CorruptPacketError):
            codec.decode_message(raw[:cut])
    dup = codec.encode_message("a", {1: 1, 2: 2}).replace(
        b"\x01\x00\x00\x00\x02", b"\x01\x00\x00\x00\x01", 1
    )
    with pytest.raises(CorruptPacketError, match="duplicate"):
        codec.decode_message(dup)


@pytest.mark.parametrize("topic", ["lambda", "lflood", "nbrs", "", "24floatcounter", "é"])
@pytest.mark.parametrize("size", [0, 1, 5, 255, 256, 1000, 0xFFFF])
def test_a_blob_message_round_trips_through_the_cached_topic_head(topic, size):
    # encode_message keeps each topic's encoded head: a second call, from the cache,
    # must give the same bytes, which decode back to the topic and the blob.
    blob = bytes(range(256)) * (size // 256) + bytes(range(size % 256))
    first = codec.encode_message(topic, blob)
    assert codec.encode_message(topic, blob) == first
    assert len(first) == codec.message_size(topic, blob)
    msg = codec.decode_message(first)
    assert (msg.topic, msg.value) == (topic, blob)


def test_a_refused_topic_is_refused_every_time():
    # A topic the cache could not take (an error inside it) is refused again, not cached.
    for topic, blob in (("a\x00b", b"x"), ("t", bytes(0x10000))):
        for _ in range(2):
            with pytest.raises(ValueError):
                codec.encode_message(topic, blob)
