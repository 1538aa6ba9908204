"""XBee transport through digi-xbee against emulated modules on pseudo-terminals:
open() answered, signed packets between two radios (API mode 1 and 2), fragmentation
to the module's NP, a lost fragment, transmit failures, the reassembler on its own."""

from __future__ import annotations

import os
import random
import select
import time
from collections.abc import Iterator

import pytest

pytest.importorskip(
    "digi.xbee", reason="digi-xbee is not installed (pip install 'swarmlink[xbee]')"
)

from swarmlink.radio.codec import PacketHeader, encode_packet
from swarmlink.transport import (
    PacketLink,
    SwarmKey,
    TransportClosedError,
    TransportConfigError,
    TransportError,
    TransportStats,
    make_transport,
)
from swarmlink.transport.mavlink import MAX_FRAME_BYTES, Framer
from swarmlink.transport.xbee import (
    FRAGMENT_HEADER_BYTES,
    Reassembler,
    XBeeTransport,
    fragment,
    xbee_available,
)
from swarmlink.transport.xbee_emulator import EmulatedAir, XBeeEmulator, api_frame

KEY = SwarmKey(bytes(range(1, 33)))
WAIT_S = 10.0  # generous: only reached if something is broken


def packet(sender: int, number: int, fill: int) -> bytes:
    header = PacketHeader(sender, 0.1 * number, 29.0 + number, -13.6, 40.0, number)
    return encode_packet(header, [(f"{sender}tel", "~}" * (fill // 2)), ("c", float(number))])


def collect(transport: XBeeTransport, n: int, timeout_s: float = WAIT_S) -> list[bytes]:
    frames: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < n and time.monotonic() < deadline:
        frames += transport.receive(max(0.0, deadline - time.monotonic()))
    return frames


def wait_for(condition, timeout_s: float = WAIT_S, poll: XBeeTransport | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition never became true"
        if poll is not None:
            poll.receive(0.02)
        else:
            time.sleep(0.005)


class ManualClock:
    """The reassembly clock, moved by the test only (a busy CPU cannot expire a frame)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def radios() -> Iterator[tuple[EmulatedAir, XBeeTransport, XBeeTransport, ManualClock]]:
    air = EmulatedAir()
    clock = ManualClock()
    ea = air.radio(max_payload_bytes=100)
    eb = air.radio(max_payload_bytes=100, escaped=True)  # API mode 2
    a = b = None
    try:
        a = XBeeTransport(ea.port, reassembly_timeout_s=1.0, clock=clock)
        b = XBeeTransport(eb.port, reassembly_timeout_s=1.0, clock=clock)
        yield air, a, b, clock
    finally:
        for t in (a, b):
            if t is not None:
                t.close()
        air.close()


def test_open_is_answered_by_the_emulator(radios) -> None:
    air, a, b, _clock = radios
    assert xbee_available()
    ea = air.radios[0]
    for command in ("AP", "HV", "VR", "SH", "SL", "NI", "NP"):
        assert command in ea.at_commands
    assert a.address64 == "0013A20041000001" and b.address64 == "0013A20041000002"
    assert a.max_payload_bytes == 100 and a.max_frame_bytes == MAX_FRAME_BYTES
    assert a._device.get_protocol().name == "DIGI_MESH"


def test_signed_packets_between_two_radios(radios) -> None:
    _, a, b, _ = radios
    rng = random.Random(5)
    sent = [packet(24, i, rng.randrange(190)) for i in range(20)]
    with PacketLink(a, KEY, 24) as la, PacketLink(b, KEY, 25) as lb:
        got = []
        deadline = time.monotonic() + WAIT_S
        for p in sent:
            la.send_packet(p)
        while len(got) < len(sent) and time.monotonic() < deadline:
            got += lb.receive_packets(0.5)
        assert [g.packet for g in got] == sent
        assert lb.counters.total_rejected == 0
        lb.send_packet(packet(25, 0, 100))  # the other way, from the escaped-mode radio
        back = []
        while not back and time.monotonic() < deadline:
            back = la.receive_packets(0.5)
        assert [g.sender_id for g in back] == [25]
    assert a.stats.frames_sent == 20 and b.stats.frames_received == 20


def test_frames_are_fragmented_to_the_module_payload(radios) -> None:
    air, a, b, _clock = radios
    ea = air.radios[0]
    frame = Framer(KEY, 24).frame(packet(24, 1, 180))  # > 2 × 96 bytes
    assert len(frame) > 2 * (100 - FRAGMENT_HEADER_BYTES)
    a.send(frame)
    assert collect(b, 1) == [frame]
    pieces = ea.transmitted
    assert len(pieces) == -(-len(frame) // 96) and all(len(p) <= 100 for p in pieces)
    assert b"".join(p[FRAGMENT_HEADER_BYTES:] for p in pieces) == frame
    assert a.stats.bytes_sent == len(frame) + FRAGMENT_HEADER_BYTES * len(pieces)


def test_a_lost_fragment_loses_only_its_frame(radios) -> None:
    air, a, b, clock = radios
    lost = []

    def drop_second_fragment_of_first_frame(src: int, dst: int, rf: bytes) -> bool:
        if not lost and rf[2] == 1:  # index byte of the fragment header
            lost.append(rf)
            return True
        return False

    air.drop = drop_second_fragment_of_first_frame
    framer = Framer(KEY, 24)
    first = framer.frame(packet(24, 1, 150))
    second = framer.frame(packet(24, 2, 150))
    a.send(first)
    a.send(second)
    assert collect(b, 1) == [second]
    assert len(lost) == 1 and b.pending_fragments == 1
    b.receive(0)
    assert b.stats.dropped["reassembly_timeout"] == 0  # still waiting for its fragment
    clock.t += 1.01  # the reassembly timeout passes
    assert b.receive(0) == [] and b.pending_fragments == 0
    assert b.stats.dropped["reassembly_timeout"] == 1
    air.drop = None
    a.send(first)  # sent again it arrives (and a verifier would call it a replay)
    assert collect(b, 1) == [first]


def test_default_payload_is_the_modules_np_and_injected_garbage_is_counted() -> None:
    with XBeeEmulator(0x0013A200410000AA) as emu:  # NP = 256, no air: we play the peer
        with XBeeTransport(emu.port) as t:
            assert t.max_payload_bytes == 256
            header = PacketHeader(24, 1.0, 29.0, -13.6, 40.0, 1)
            field_packet = encode_packet(header, [("24tel", "~}" * 86)])
            assert len(field_packet) == 230  # a full 190-byte Buzz buffer
            frame = Framer(KEY, 24).frame(field_packet)
            assert len(frame) == 260  # 2 fragments at NP = 256
            t.send(frame)
            assert emu.wait_transmitted(2, WAIT_S)
            assert [len(p) for p in emu.transmitted] == [256, 12]
            # What another radio would send: the same fragments, from its address.
            for piece in emu.transmitted:
                emu.inject(piece, 0x0013A200410000BB)
            emu.inject(b"\x00\x01", 0x0013A200410000BB)  # too short
            emu.inject(b"\x00\x01\x05\x02xx", 0x0013A200410000BB)  # index ≥ count
            emu.inject(b"\x00\x07\x00\x01one", 0x0013A200410000BB)  # a 1-fragment frame
            assert collect(t, 2) == [frame, b"one"]
            wait_for(lambda: t.stats.dropped["bad_fragment"] == 2, poll=t)
            r, _, _ = select.select([t], [], [], 0)
            assert r == []


def test_transmit_failures_are_counted() -> None:
    with XBeeEmulator(tx_status=0x21) as emu, XBeeTransport(emu.port) as t:
        t.send(b"x" * 10)
        wait_for(lambda: t.stats.send_errors == 1)
    with XBeeEmulator(max_payload_bytes=50) as emu:
        # A payload size over the module's NP: the module refuses it (status 0x74).
        with XBeeTransport(emu.port, max_payload_bytes=80) as t:
            t.send(b"y" * 70)
            wait_for(lambda: t.stats.send_errors == 1)
            assert emu.transmitted == []
    with pytest.raises(TransportClosedError):
        t.send(b"z")


def test_emulator_speaks_api_frames_without_digi_xbee() -> None:
    # The AT NI example of Digi's API frame documentation.
    assert api_frame(b"\x08\x01NI") == bytes.fromhex("7e000408014e495f")
    with XBeeEmulator(max_payload_bytes=0x49) as emu:
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        try:
            bad_checksum = api_frame(b"\x08\x03VR")[:-1] + b"\x00"
            os.write(
                fd,
                b"junk" + bad_checksum + api_frame(b"\x08\x01NP") + api_frame(b"\x08\x02ZZ"),
            )
            want = api_frame(b"\x88\x01NP\x00\x00\x49") + api_frame(b"\x88\x02ZZ\x02")
            got = b""
            deadline = time.monotonic() + WAIT_S
            while len(got) < len(want) and time.monotonic() < deadline:
                if select.select([fd], [], [], 0.5)[0]:
                    got += os.read(fd, 256)
            assert got == want
            assert emu.at_commands == ["NP", "ZZ"]
        finally:
            os.close(fd)


def test_bad_options_are_one_line_errors(tmp_path) -> None:
    missing = os.path.join(tmp_path, "ttyUSB9")
    with pytest.raises(TransportError, match="cannot open the XBee") as info:
        XBeeTransport(missing)
    assert "\n" not in str(info.value)
    for options in (
        dict(),
        dict(port=""),
        dict(port=missing, baud_rate=0),
        dict(port=missing, max_payload_bytes=4),
        dict(port=missing, reassembly_timeout_s=-1.0),
        dict(port=missing, transmit_options="x"),
        dict(port=missing, baudrate=9600),
    ):
        with pytest.raises(TransportConfigError) as info:
            make_transport("xbee", **options)
        assert "\n" not in str(info.value)
    with pytest.raises(TransportConfigError, match="did you mean baud_rate"):
        make_transport("xbee", port=missing, baudrate=9600)


def test_missing_digi_xbee_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from swarmlink.transport import xbee

    monkeypatch.setattr(xbee, "XBeeDevice", None)
    assert not xbee.xbee_available()
    with pytest.raises(TransportConfigError) as info:
        make_transport("xbee", port="/dev/ttyUSB0")
    assert str(info.value) == "xbee transport needs digi-xbee: pip install 'swarmlink[xbee]'"


# --- fragments and reassembly on their own --------------------------------------------------


def test_fragment_layout() -> None:
    frame = bytes(range(200))
    pieces = fragment(frame, 0x1_0005, 100)  # frame number mod 2^16
    assert [p[:4] for p in pieces] == [
        b"\x00\x05\x00\x03",
        b"\x00\x05\x01\x03",
        b"\x00\x05\x02\x03",
    ]
    assert b"".join(p[4:] for p in pieces) == frame
    assert fragment(b"x", 1, 5) == [b"\x00\x01\x00\x01x"]
    with pytest.raises(TransportConfigError):
        fragment(frame, 0, 4)
    with pytest.raises(TransportError, match="fragments"):
        fragment(bytes(256), 0, 5)


def test_reassembler_out_of_order_duplicates_timeouts() -> None:
    stats = TransportStats()
    r = Reassembler(stats, timeout_s=1.0, max_pending=2, max_frame_bytes=250)
    frame = bytes(range(200))
    p = fragment(frame, 9, 68)  # 4 pieces
    assert r.add("A", p[3], 0.0) is None and r.add("A", p[0], 0.1) is None
    assert r.add("A", p[0], 0.2) is None and stats.dropped["duplicate_fragment"] == 1
    assert r.add("B", p[1], 0.2) is None  # another source: another frame
    assert r.add("A", p[2], 0.3) is None and r.add("A", p[1], 0.4) == frame
    assert r.pending == 1
    assert r.expire(1.1) == 0 and r.expire(1.3) == 1 and r.pending == 0
    assert stats.dropped["reassembly_timeout"] == 1
    # A fragment that disagrees about the count, a bad header, an oversized frame.
    r.add("A", fragment(frame, 1, 68)[0], 2.0)
    assert r.add("A", fragment(frame[:100], 1, 68)[1], 2.0) is None
    assert r.add("A", b"\x00\x01\x00\x00x", 2.0) is None
    assert stats.dropped["bad_fragment"] == 2
    big = fragment(bytes(300), 2, 200)
    assert r.add("C", big[0], 2.0) is None and r.add("C", big[1], 2.0) is None
    assert stats.dropped["oversize"] == 1
    # More partial frames than max_pending: the oldest goes.
    for number in (10, 11, 12):
        r.add("D", fragment(frame, number, 68)[0], 3.0)
    assert r.pending == 2 and stats.dropped["reassembly_timeout"] == 3
