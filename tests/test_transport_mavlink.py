"""MAVLink 2 framing and signing (transport/mavlink.py): round trips of real packets,
every kind of bad frame rejected and counted, the pymavlink lockout and our immunity,
clock bounds, restarts, and a swarm key that never shows."""

from __future__ import annotations

import os
import pickle
import stat
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from swarmlink.errors import SwarmlinkError, SwarmlinkWarning
from swarmlink.radio.codec import PACKET_HEADER_BYTES, PacketHeader, decode_packet, encode_packet
from swarmlink.transport import mavlink as ml
from swarmlink.transport.mavlink import (
    FRAME_OVERHEAD_BYTES,
    MAX_PACKET_BYTES,
    PART_PAYLOAD_BYTES,
    Accepted,
    Framer,
    FramingError,
    Reject,
    Rejected,
    SwarmKey,
    SwarmKeyError,
    Verifier,
    framed_size_max,
    load_swarm_key,
    mavlink_timestamp,
    peek_sender,
)

SETTINGS = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEY = SwarmKey(bytes(range(1, 33)))
OTHER_KEY = SwarmKey(bytes(range(101, 133)))
T0 = 1_750_000_000.0  # a Unix time in 2025


class Clock:
    """A settable Unix clock, seconds."""

    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def packet_of_size(size: int, sender: int = 24, number: int = 0, zero_tail: bool = False) -> bytes:
    """A real packet (encode_packet) of exactly ``size`` bytes (44 or ≥ 54; ≥ 66 with
    ``zero_tail``)."""
    header = PacketHeader(sender, 12.5, 29.03, -13.72, 41.0, number)
    if size == PACKET_HEADER_BYTES + 4:
        return encode_packet(header, [])
    if zero_tail:
        # ... + ("z", 0): the packet ends in four zero bytes that MAVLink truncates.
        fill = size - PACKET_HEADER_BYTES - 4 - 2 - (1 + 4 + 5) - 2 - (1 + 4 + 3)
        assert fill >= 0
        msgs = [("t", "x" * fill), ("z", 0)]
    else:
        fill = size - PACKET_HEADER_BYTES - 4 - 2 - (1 + 4 + 3)
        assert fill >= 0
        msgs = [("t", "y" * fill)]
    packet = encode_packet(header, msgs)
    assert len(packet) == size
    return packet


def genuine(size: int = 230, sender: int = 24, clock: Clock | None = None) -> bytes:
    return Framer(KEY, sender, clock=clock or Clock()).frame(packet_of_size(size, sender))


def reason(result: Accepted | Rejected) -> Reject | None:
    return result.reason if isinstance(result, Rejected) else None


def verifier(clock: Clock | None = None, **kw: object) -> Verifier:
    return Verifier(KEY, clock=clock or Clock(), **kw)  # type: ignore[arg-type]


sizes = st.one_of(st.just(44), st.integers(54, 230))
robot_ids = st.integers(0, 0xFFFF)


# --- round trips ---------------------------------------------------------------------------


@SETTINGS
@given(size=sizes, sender=robot_ids, number=st.integers(0, 0xFFFF))
def test_round_trip_single_frame(size: int, sender: int, number: int) -> None:
    clock = Clock()
    packet = packet_of_size(size, sender, number)
    frame = Framer(KEY, sender, clock=clock).frame(packet)
    assert len(frame) <= size + FRAME_OVERHEAD_BYTES == framed_size_max(size)
    if packet[-1] != 0:  # exact unless MAVLink truncates trailing zero bytes
        assert len(frame) == size + FRAME_OVERHEAD_BYTES
    got = verifier(clock).verify(frame)
    assert isinstance(got, Accepted)
    assert got.packet == packet and got.sender_id == sender and got.parts == 1
    assert got.component_id == ml.DEFAULT_COMPONENT_ID
    assert abs(got.timestamp_unix_s - T0) < 1e-3
    assert decode_packet(got.packet).header.sender_id == sender


@SETTINGS
@given(size=st.integers(66, 230))
def test_trailing_zero_bytes_survive_truncation(size: int) -> None:
    packet = packet_of_size(size, zero_tail=True)
    assert packet.endswith(b"\x00\x00\x00\x00")
    frame = Framer(KEY, 24, clock=Clock()).frame(packet)
    assert len(frame) < len(packet) + FRAME_OVERHEAD_BYTES  # MAVLink dropped the zeros
    got = verifier().verify(frame)
    assert isinstance(got, Accepted) and got.packet == packet
    decode_packet(got.packet)


@SETTINGS
@given(size=st.integers(231, MAX_PACKET_BYTES), zero_tail=st.booleans())
def test_round_trip_multi_part(size: int, zero_tail: bool) -> None:
    packet = packet_of_size(size, 300, zero_tail=zero_tail)
    frame = Framer(KEY, 300, clock=Clock()).frame(packet)
    parts = -(-size // PART_PAYLOAD_BYTES)
    assert len(frame) <= framed_size_max(size) == size + parts * FRAME_OVERHEAD_BYTES
    got = verifier().verify(frame)
    assert isinstance(got, Accepted) and got.packet == packet and got.parts == parts


def test_field_packet_is_one_frame_of_260_bytes() -> None:
    # 190-byte Buzz buffer + 40-byte header = 230 bytes → 260 bytes on the wire.
    packet = packet_of_size(230)
    frame = Framer(KEY, 24, clock=Clock()).frame(packet)
    assert len(frame) == 260 and ml.frame_parts(230) == 1
    assert framed_size_max(249) == 279 and ml.frame_parts(250) == 2


def test_pymavlink_decodes_our_frames() -> None:
    packet = packet_of_size(230, 24)
    frame = Framer(KEY, 24, clock=Clock()).frame(packet)
    mav = mavlink.MAVLink(None)
    mav.signing.secret_key = KEY.secret_bytes()
    msg = mav.decode(bytearray(frame))
    assert msg.get_type() == "V2_EXTENSION"
    assert msg.message_type == 0x8000 | len(packet)  # MAVLink's local-experiment range
    assert bytes(msg.payload[: len(packet)]) == packet
    assert msg.get_srcSystem() == 24 and msg.get_srcComponent() == ml.DEFAULT_COMPONENT_ID
    assert mav.signing.goodsig_count == 1


def test_robot_id_mapping() -> None:
    assert ml.robot_stream(24) == (24, 0)
    assert ml.robot_stream(300) == (44, 1)
    assert ml.robot_stream(0xFFFF) == (255, 255)
    for bad in (-1, 0x10000, 2.0, True, "24"):
        with pytest.raises(FramingError):
            ml.robot_stream(bad)  # type: ignore[arg-type]
    assert peek_sender(genuine(sender=300)) == 300
    assert peek_sender(b"garbage") is None and peek_sender(b"") is None


def test_framing_refuses_bad_packets() -> None:
    framer = Framer(KEY, 24, clock=Clock())
    with pytest.raises(FramingError, match="empty"):
        framer.frame(b"")
    with pytest.raises(FramingError, match="exceeds"):
        framer.frame(b"\x00\x18" + bytes(MAX_PACKET_BYTES))
    with pytest.raises(FramingError, match="sender 25"):
        framer.frame(packet_of_size(100, 25))
    with pytest.raises(TypeError):
        framer.frame("text")  # type: ignore[arg-type]
    with pytest.raises(FramingError):
        Framer(KEY, 24, component_id=256)
    with pytest.raises(FramingError):
        Framer(b"k" * 32, 24)  # type: ignore[arg-type]
    assert isinstance(FramingError("x"), SwarmlinkError)


def test_timestamps_strictly_increase_even_with_a_stuck_clock() -> None:
    clock = Clock()
    framer = Framer(KEY, 24, clock=clock)
    v = verifier(clock)
    stamps = []
    for i in range(5):
        got = v.verify(framer.frame(packet_of_size(600, number=i)))  # 3 parts each
        assert isinstance(got, Accepted)
        stamps.append(got.timestamp)
    assert stamps == [stamps[0] + 3 * i for i in range(5)]


# --- rejections --------------------------------------------------------------------------


def test_every_single_byte_change_is_rejected_and_counted() -> None:
    for size in (44, 230, 600):  # one frame, and a 3-part frame
        clock = Clock()
        frame = genuine(size, clock=clock)
        v = verifier(clock)
        n = 0
        for pos in range(len(frame)):
            for bit in range(8):
                bad = bytearray(frame)
                bad[pos] ^= 1 << bit
                got = v.verify(bytes(bad))
                assert isinstance(got, Rejected), (size, pos, bit)
                assert KEY.secret_bytes().hex() not in got.detail
                n += 1
        assert v.counters.total_rejected == n and v.counters.accepted == 0
        assert v.counters[Reject.BAD_SIGNATURE] > 0 and v.counters[Reject.BAD_CRC] > 0
        assert isinstance(v.verify(frame), Accepted)  # tampering left no state behind


@SETTINGS
@given(
    size=sizes,
    data=st.data(),
)
def test_random_tampering_is_rejected(size: int, data: st.DataObject) -> None:
    clock = Clock()
    frame = bytearray(genuine(size, clock=clock))
    positions = data.draw(
        st.lists(st.integers(0, len(frame) - 1), min_size=1, max_size=4, unique=True)
    )
    for pos in positions:
        frame[pos] ^= data.draw(st.integers(1, 255))
    v = verifier(clock)
    assert isinstance(v.verify(bytes(frame)), Rejected)
    assert v.counters.total_rejected == 1


def test_truncated_and_extended_frames_are_malformed() -> None:
    clock = Clock()
    frame = genuine(600, clock=clock)
    v = verifier(clock)
    for cut in range(len(frame)):
        got = v.verify(frame[:cut])
        assert isinstance(got, Rejected)
    for extra in (b"\x00", b"\xfd", frame[:20]):
        got = v.verify(frame + extra)
        assert isinstance(got, Rejected) and got.reason is Reject.MALFORMED
    assert reason(v.verify(b"")) is Reject.MALFORMED
    assert reason(v.verify(bytes(ml.MAX_FRAME_BYTES + 1))) is Reject.MALFORMED
    assert isinstance(v.verify(frame), Accepted)


@SETTINGS
@given(junk=st.binary(max_size=600))
def test_garbage_never_raises(junk: bytes) -> None:
    v = verifier()
    got = v.verify(junk)
    assert isinstance(got, Rejected) and v.counters.total_rejected == 1
    # Garbage that looks like a signed MAVLink 2 frame gets further, but no further.
    got = v.verify(b"\xfd" + bytes([len(junk) % 256, 1]) + junk)
    assert isinstance(got, Rejected)


def test_unsigned_frames_are_rejected() -> None:
    mav = mavlink.MAVLink(None, srcSystem=24, srcComponent=191)
    packet = packet_of_size(100)
    msg = mavlink.MAVLink_v2_extension_message(0, 0, 0, len(packet), packet.ljust(249, b"\0"))
    unsigned = msg.pack(mav)
    v = verifier()
    assert reason(v.verify(unsigned)) is Reject.UNSIGNED
    heartbeat_v1 = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(
        mav, force_mavlink1=True
    )
    assert reason(v.verify(heartbeat_v1)) is Reject.MALFORMED
    assert v.counters.as_dict()["unsigned"] == 1 and v.counters.as_dict()["malformed"] == 1


def test_forged_frames_are_rejected() -> None:
    clock = Clock()
    v = verifier(clock)
    # Signed with another key.
    other = Framer(OTHER_KEY, 24, clock=clock).frame(packet_of_size(230))
    assert reason(v.verify(other)) is Reject.BAD_SIGNATURE
    # Payload changed and the CRC recomputed (what an attacker without the key can do).
    frame = bytearray(genuine(230, clock=clock))
    plen = frame[1]
    frame[20] ^= 0xFF
    crc = mavlink.x25crc(bytes(frame[1 : 10 + plen]) + bytes([8])).crc
    frame[10 + plen : 12 + plen] = struct.pack("<H", crc)
    assert reason(v.verify(bytes(frame))) is Reject.BAD_SIGNATURE
    # Another message, signed with the right key: not ours to accept.
    mav = mavlink.MAVLink(None, srcSystem=24, srcComponent=191)
    mav.signing.secret_key = KEY.secret_bytes()
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = mavlink_timestamp(T0)
    heartbeat = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)
    assert reason(v.verify(heartbeat)) is Reject.WRONG_MESSAGE
    # A V2_EXTENSION signed with the right key but not in swarmlink's layout (message_type
    # in the registered range, or addressed to a target).
    p = packet_of_size(100)
    for fields in ((0, 0, 0, len(p)), (0, 7, 0, 0x8000 | len(p))):
        msg = mavlink.MAVLink_v2_extension_message(*fields, p.ljust(249, b"\0"))
        assert reason(v.verify(msg.pack(mav))) is Reject.BAD_PAYLOAD
    # Signed by a genuine key holder, but claiming another robot's packet.
    liar = Framer(KEY, 24, clock=clock, check_sender=False).frame(packet_of_size(230, 25))
    assert reason(v.verify(liar)) is Reject.SENDER_MISMATCH
    assert v.counters.total_rejected == 6 and v.counters.accepted == 0


def test_replays_are_rejected_per_stream() -> None:
    clock = Clock()
    v = verifier(clock)
    a, b, c = (Framer(KEY, rid, clock=clock) for rid in (24, 300, 44))  # 300 and 44: sysid 44
    a1, b1, c1 = (
        a.frame(packet_of_size(100, 24)),
        b.frame(packet_of_size(100, 300)),
        c.frame(packet_of_size(100, 44)),
    )
    a2 = a.frame(packet_of_size(100, 24, number=1))
    assert all(isinstance(v.verify(f), Accepted) for f in (a1, b1, c1))
    assert reason(v.verify(a1)) is Reject.REPLAY
    assert isinstance(v.verify(a2), Accepted)
    assert v.verify(a1).reason is Reject.REPLAY  # an older one
    assert reason(v.verify(b1)) is Reject.REPLAY
    # Another component of robot 24 has its own stream.
    gs = Framer(KEY, 24, component_id=190, clock=clock).frame(packet_of_size(100, 24))
    assert isinstance(v.verify(gs), Accepted)
    assert v.counters.accepted == 5 and v.counters[Reject.REPLAY] == 3
    assert v.last_timestamp(24) is not None and v.last_timestamp(25) is None


def test_multi_part_frames_cannot_be_spliced_reordered_or_cut() -> None:
    clock = Clock()
    framer = Framer(KEY, 24, clock=clock)
    one = framer.frame(packet_of_size(600, number=1))
    two = framer.frame(packet_of_size(600, number=2))

    def split(frame: bytes) -> list[bytes]:
        out, pos = [], 0
        while pos < len(frame):
            end = pos + 10 + frame[pos + 1] + 2 + 13
            out.append(frame[pos:end])
            pos = end
        return out

    p1, p2 = split(one), split(two)
    assert len(p1) == len(p2) == 3
    v = verifier(clock)
    for bad in (
        p1[0] + p1[1],  # a part missing
        p1[0] + p1[2] + p1[1],  # reordered
        p1[0] + p2[1] + p1[2],  # spliced from two packets
        p1[0] + p1[1] + p1[1],  # duplicated
        p1[1] + p1[2],  # no first part
    ):
        got = v.verify(bad)
        assert isinstance(got, Rejected) and got.reason is Reject.BAD_PAYLOAD
    assert isinstance(v.verify(one), Accepted) and isinstance(v.verify(two), Accepted)


# --- clocks, restarts and the lockout ---------------------------------------------------------


def test_pymavlink_is_locked_out_by_one_forged_frame_but_we_are_not() -> None:
    clock = Clock()
    framer = Framer(KEY, 24, clock=clock)
    first = framer.frame(packet_of_size(230, number=1))
    clock.advance(1.0)
    second = framer.frame(packet_of_size(230, number=2))
    # An attacker without the key: a copy of `first` with a timestamp ~115 days ahead
    # and a made-up signature (CRC untouched: it does not cover the signature block).
    forged = bytearray(first)
    ts = int.from_bytes(forged[-12:-6], "little")
    forged[-12:-6] = (ts + 10**12).to_bytes(6, "little")
    forged[-6:] = b"\xde\xad\xbe\xef\x00\x01"

    mav = mavlink.MAVLink(None)
    mav.signing.secret_key = KEY.secret_bytes()

    def pymavlink_accepts(frame: bytes) -> bool:
        try:
            mav.decode(bytearray(frame))
        except mavlink.MAVError:
            return False
        return True

    assert pymavlink_accepts(first)
    assert not pymavlink_accepts(bytes(forged))
    assert not pymavlink_accepts(second)  # the genuine sender is locked out …
    clock.advance(3600.0)
    assert not pymavlink_accepts(framer.frame(packet_of_size(230, number=3)))  # … for good

    for max_future_s in (60.0, None):  # immunity does not come from the future bound
        c = Clock()
        f = Framer(KEY, 24, clock=c)
        v = verifier(c, max_future_s=max_future_s)
        g1 = f.frame(packet_of_size(230, number=1))
        c.advance(1.0)
        g2 = f.frame(packet_of_size(230, number=2))
        bad = bytearray(g1)
        bad[-12:-6] = (int.from_bytes(bad[-12:-6], "little") + 10**12).to_bytes(6, "little")
        bad[-6:] = b"\xde\xad\xbe\xef\x00\x01"
        assert isinstance(v.verify(g1), Accepted)
        assert reason(v.verify(bytes(bad))) is Reject.BAD_SIGNATURE
        assert isinstance(v.verify(g2), Accepted)


def test_future_timestamps_are_bounded() -> None:
    receiver = Clock()
    sender = Clock(T0 + 61.0)  # a sender clock a minute ahead
    v = verifier(receiver)
    ahead = Framer(KEY, 24, clock=sender).frame(packet_of_size(100))
    got = v.verify(ahead)
    assert isinstance(got, Rejected) and got.reason is Reject.FUTURE
    assert v.last_timestamp(24) is None  # rejected: it reserved nothing
    # The same sender, once its clock is fixed, is accepted at once.
    assert isinstance(
        v.verify(Framer(KEY, 24, clock=receiver).frame(packet_of_size(100))), Accepted
    )
    # Within the bound, or with no bound, a clock ahead is fine.
    assert isinstance(verifier(receiver, max_future_s=None).verify(ahead), Accepted)
    near = Framer(KEY, 25, clock=Clock(T0 + 59.0)).frame(packet_of_size(100, 25))
    assert isinstance(v.verify(near), Accepted)


def test_stale_new_streams_are_rejected() -> None:
    receiver = Clock()
    old = Framer(KEY, 24, clock=Clock(T0 - 61.0)).frame(packet_of_size(100))
    v = verifier(receiver)
    assert reason(v.verify(old)) is Reject.STALE
    assert isinstance(verifier(receiver, max_past_s=None).verify(old), Accepted)
    recent = Framer(KEY, 24, clock=Clock(T0 - 59.0)).frame(packet_of_size(100))
    assert isinstance(v.verify(recent), Accepted)


def test_a_restarted_sender_is_accepted_again() -> None:
    clock = Clock()
    v = verifier(clock)
    before = Framer(KEY, 24, clock=clock)
    for i in range(3):
        assert isinstance(v.verify(before.frame(packet_of_size(230, number=i))), Accepted)
    # The process restarts: a new Framer, no memory of its timestamps. Its wall clock
    # has moved on (any restart takes more than 10 µs), so it is newer than before.
    clock.advance(0.5)
    after = Framer(KEY, 24, clock=clock)
    assert isinstance(v.verify(after.frame(packet_of_size(230, number=0))), Accepted)
    # A clock that did not move (or went back) waits until it passes the last timestamp.
    stuck = Framer(KEY, 24, clock=clock)
    assert reason(v.verify(stuck.frame(packet_of_size(230)))) is Reject.REPLAY
    clock.advance(1e-3)
    assert isinstance(v.verify(stuck.frame(packet_of_size(230))), Accepted)


def test_verifier_options_are_checked() -> None:
    for bad in (-1.0, float("nan"), "60"):
        with pytest.raises(SwarmlinkError):
            Verifier(KEY, max_future_s=bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        Verifier(KEY).verify("frame")  # type: ignore[arg-type]
    assert mavlink_timestamp(ml.MAVLINK_EPOCH_UNIX_S + 1.0) == 100_000
    assert mavlink_timestamp(0.0) == 0 and mavlink_timestamp(float("inf")) == 0


# --- the swarm key ---------------------------------------------------------------------------


def _no_key_in(text: str, key: SwarmKey = KEY) -> None:
    secret = key.secret_bytes()
    assert secret.hex() not in text.lower()
    assert secret.hex().upper() not in text
    assert repr(secret) not in text


def test_key_never_shows() -> None:
    for text in (repr(KEY), str(KEY), f"{KEY}", f"{KEY!r}", repr([KEY]), repr({"k": KEY})):
        _no_key_in(text)
        if text.startswith("SwarmKey"):
            assert KEY.key_id in text
    framer, v = Framer(KEY, 24), Verifier(KEY)
    _no_key_in(repr(framer) + repr(v) + str(framer.__dict__.get("key_id")))
    assert not hasattr(KEY, "__dict__")
    assert len(KEY.key_id) == 16 and KEY.key_id == SwarmKey(bytes(range(1, 33))).key_id
    assert KEY.key_id != OTHER_KEY.key_id
    assert KEY == SwarmKey(bytes(range(1, 33))) and KEY != OTHER_KEY
    assert pickle.loads(pickle.dumps(KEY)) == KEY


def test_key_loading_errors_never_show_key_material(tmp_path: os.PathLike[str]) -> None:
    digits = KEY.secret_bytes().hex()
    cases = [
        lambda: SwarmKey.from_hex(digits[:-1]),  # 63 digits
        lambda: SwarmKey.from_hex(digits[:-1] + "g"),  # not hex
        lambda: SwarmKey.from_hex(digits + "00"),
        lambda: SwarmKey.from_env("K", {"K": digits[:-2]}),
        lambda: SwarmKey(KEY.secret_bytes()[:31]),
        lambda: SwarmKey(bytes(32)),
    ]
    bad_file = os.path.join(tmp_path, "bad.key")
    with open(bad_file, "w") as f:
        f.write(digits[:40] + "\n")
    os.chmod(bad_file, 0o600)
    cases.append(lambda: SwarmKey.from_file(bad_file))
    binary = os.path.join(tmp_path, "binary.key")
    with open(binary, "wb") as f:
        f.write(KEY.secret_bytes() + b"\xff")
    os.chmod(binary, 0o600)
    cases.append(lambda: SwarmKey.from_file(binary))
    for case in cases:
        with pytest.raises(SwarmKeyError) as info:
            case()
        text = str(info.value)
        _no_key_in(text)
        assert digits[:40] not in text and "\n" not in text
        # No chained exception carries the text either (a traceback would show it).
        err: BaseException | None = info.value
        while err is not None:
            _no_key_in(str(err))
            assert err.__cause__ is None
            err = None if err.__suppress_context__ else err.__context__


def test_key_files_and_environment(tmp_path: os.PathLike[str]) -> None:
    path = os.path.join(tmp_path, "swarm.key")
    KEY.save(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert SwarmKey.from_file(path) == KEY
    with pytest.raises(SwarmKeyError, match="cannot create"):
        KEY.save(path)  # never overwrites
    raw = os.path.join(tmp_path, "raw.key")
    with open(raw, "wb") as f:
        f.write(KEY.secret_bytes())
    os.chmod(raw, 0o600)
    assert SwarmKey.from_file(raw) == KEY
    os.chmod(raw, 0o644)
    with pytest.warns(SwarmlinkWarning, match="chmod 600"):
        SwarmKey.from_file(raw)
    with pytest.raises(SwarmKeyError, match="cannot read"):
        SwarmKey.from_file(os.path.join(tmp_path, "missing.key"))

    hex_key = f"  {OTHER_KEY.secret_bytes().hex()}\n"
    assert load_swarm_key(environ={ml.KEY_ENV: hex_key}) == OTHER_KEY
    assert load_swarm_key(path, environ={ml.KEY_ENV: hex_key}) == KEY  # a file wins
    assert load_swarm_key(environ={ml.KEY_FILE_ENV: path}) == KEY
    with pytest.raises(SwarmKeyError, match="no swarm key") as info:
        load_swarm_key(environ={})
    assert ml.KEY_ENV in str(info.value)
    with pytest.raises(SwarmKeyError, match="not set"):
        SwarmKey.from_env("SWARMLINK_TEST_UNSET_VARIABLE", {})
    assert SwarmKey.generate() != SwarmKey.generate()


# --- the framer against pymavlink ----------------------------------------------------------
#
# Framer.frame writes MAVLink 2 frames itself. What follows is its previous definition,
# which had pymavlink build and sign a V2_EXTENSION message per part (verbatim but for
# names): the same packets, clocks and ids must give the same bytes, frame after frame.


class _RefFramer:
    def __init__(self, key: SwarmKey, robot_id: int, *, component_id: int, clock) -> None:
        sysid, link_id = ml.robot_stream(robot_id)
        self.robot_id = robot_id
        self._clock = clock
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=component_id)
        self._mav.signing.secret_key = key.secret_bytes()
        self._mav.signing.link_id = link_id
        self._mav.signing.sign_outgoing = True
        self._mav.signing.timestamp = 0

    def frame(self, packet: bytes) -> bytes:
        data = bytes(packet)
        count = ml.frame_parts(len(data))
        signing = self._mav.signing
        signing.timestamp = max(signing.timestamp, mavlink_timestamp(self._clock()), 1)
        if signing.timestamp + count > (1 << 48) - 1:
            raise FramingError("the signing timestamp would overflow its 48 bits")
        out = bytearray()
        for index in range(count):
            part = data[index * PART_PAYLOAD_BYTES : (index + 1) * PART_PAYLOAD_BYTES]
            message_type = 0x8000 | ((count - 1) << 12) | (index << 8) | len(part)
            msg = mavlink.MAVLink_v2_extension_message(
                0, 0, 0, message_type, part.ljust(PART_PAYLOAD_BYTES, b"\x00")
            )
            out += msg.pack(self._mav)  # signs and advances signing.timestamp by 1
            self._mav.seq = (self._mav.seq + 1) % 256
        return bytes(out)


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.integers(1, MAX_PACKET_BYTES),
            st.sampled_from([0, 1, 2, 7, 0xFF, 0x100]),
            st.floats(-1.0, 2.0),
        ),
        min_size=1,
        max_size=12,
    ),
    robot_ids,
    st.integers(0, 255),
    st.sampled_from([T0, ml.MAVLINK_EPOCH_UNIX_S - 5.0, float("nan"), 1e13]),
)
def test_frames_are_what_pymavlink_writes(packets, robot_id, component_id, start) -> None:
    clock, ref_clock = Clock(start), Clock(start)
    framer = Framer(KEY, robot_id, component_id=component_id, clock=clock, check_sender=False)
    ref = _RefFramer(KEY, robot_id, component_id=component_id, clock=ref_clock)
    for size, fill, dt in packets:
        # Packets ending in zero bytes (which MAVLink drops), ones, and random-ish bytes.
        packet = bytes((fill * (i + 1) + size) & 0xFF for i in range(size))
        if fill == 0:
            packet = b"\x01" + bytes(size - 1)
        try:
            want = ref.frame(packet)
        except FramingError as err:
            with pytest.raises(FramingError, match=str(err)):
                framer.frame(packet)
        else:
            assert framer.frame(packet) == want
        assert framer.next_timestamp == ref._mav.signing.timestamp
        clock.advance(dt)
        ref_clock.advance(dt)


def test_three_hundred_frames_wrap_the_sequence_number_as_pymavlink() -> None:
    clock = Clock()
    framer = Framer(KEY, 300, clock=clock)
    ref = _RefFramer(KEY, 300, component_id=ml.DEFAULT_COMPONENT_ID, clock=clock)
    for i in range(300):
        packet = packet_of_size(230 if i % 3 else 600, 300, number=i)
        assert framer.frame(packet) == ref.frame(packet)


@SETTINGS
@given(st.binary(max_size=300))
def test_checksum_is_pymavlinks_x25crc(data: bytes) -> None:
    extra = bytes((mavlink.MAVLink_v2_extension_message.crc_extra,))
    assert ml._crc(data) == mavlink.x25crc(data + extra).crc
