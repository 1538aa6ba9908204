"""UDP transport on loopback: round trips of signed packets between sockets, oversized
and empty datagrams dropped and counted, the factory's option errors."""

from __future__ import annotations

import random
import select
import socket
import time

import pytest

from swarmlink.errors import SwarmlinkError
from swarmlink.radio.codec import PacketHeader, decode_packet, encode_packet
from swarmlink.transport import (
    PacketLink,
    Reject,
    SwarmKey,
    Transport,
    TransportClosedError,
    TransportConfigError,
    TransportError,
    UdpTransport,
    make_transport,
)
from swarmlink.transport.mavlink import Framer

KEY = SwarmKey(bytes(range(1, 33)))
WAIT_S = 10.0  # generous: only reached if something is broken


def collect(transport: Transport, n: int, timeout_s: float = WAIT_S) -> list[bytes]:
    """Receive until ``n`` frames arrived or ``timeout_s`` passed."""
    frames: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        frames += transport.receive(left)
    return frames


def random_packet(rng: random.Random, sender: int, budget: int = 190) -> bytes:
    """A real packet whose Buzz buffer is at most ``budget`` bytes."""
    header = PacketHeader(sender, rng.uniform(0, 350), 29.0, -13.6, 40.0, rng.randrange(65536))
    messages = []
    size = 4
    while True:
        topic = f"{sender}{rng.choice(['floatcounter', 'secondhop', 'lej', 'tel'])}"
        value = rng.choice([rng.uniform(-1e3, 1e3), rng.randrange(-9, 9), "x" * rng.randrange(40)])
        cost = 2 + len(encode_packet(header, [(topic, value)])) - 44 - 2
        if size + cost > budget or rng.random() < 0.1:
            break
        messages.append((topic, value))
        size += cost
    packet = encode_packet(header, messages)
    assert len(packet) - 40 <= budget
    return packet


@pytest.fixture
def pair():
    a = UdpTransport(port=0)
    b = UdpTransport(port=0, peers=[f"127.0.0.1:{a.port}"])
    a.add_peer(("127.0.0.1", b.port))
    yield a, b
    a.close()
    b.close()


def test_frames_between_two_sockets(pair: tuple[UdpTransport, UdpTransport]) -> None:
    a, b = pair
    assert a.port != 0 and a.address == ("127.0.0.1", a.port)
    assert a.receive(0) == [] and b.receive() == []  # non-blocking
    rng = random.Random(7)
    frames = [rng.randbytes(rng.randrange(1, a.max_frame_bytes + 1)) for _ in range(50)]
    got = []
    for i in range(0, len(frames), 5):  # a few at a time: the socket buffer is finite
        for f in frames[i : i + 5]:
            a.send(f)
        got += collect(b, 5)
    assert got == frames
    b.send(b"back")
    assert collect(a, 1) == [b"back"]
    assert a.stats.frames_sent == 50 and b.stats.frames_received == 50
    assert b.stats.bytes_received == sum(map(len, frames))


def test_signed_packets_round_trip(pair: tuple[UdpTransport, UdpTransport]) -> None:
    a, b = pair
    rng = random.Random(3)
    sent = [random_packet(rng, 24, budget=rng.choice([190, 250, 1000])) for _ in range(60)]
    with PacketLink(a, KEY, 24) as la, PacketLink(b, KEY, 25) as lb:
        got = []
        deadline = time.monotonic() + WAIT_S
        for i in range(0, len(sent), 10):  # a few at a time: the socket buffer is finite
            for p in sent[i : i + 10]:
                la.send_packet(p)
            while len(got) < i + 10 and time.monotonic() < deadline:
                got += lb.receive_packets(0.5)
        assert [g.packet for g in got] == sent
        assert {g.sender_id for g in got} == {24}
        assert all(decode_packet(g.packet).header.sender_id == 24 for g in got)
        assert lb.counters.accepted == 60 and lb.counters.total_rejected == 0
    assert a.closed and b.closed


def test_forged_replayed_and_garbage_datagrams_are_counted() -> None:
    with UdpTransport() as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        link = PacketLink(rx, KEY, 25)
        genuine = Framer(KEY, 24).frame(random_packet(random.Random(1), 24))
        forged = Framer(SwarmKey(bytes(range(2, 34))), 24).frame(
            random_packet(random.Random(1), 24)
        )
        for datagram in (genuine, genuine, forged, b"\xfd\x01", b"hello"):
            raw.sendto(datagram, rx.address)
        got: list = []
        deadline = time.monotonic() + WAIT_S
        while link.counters.accepted + link.counters.total_rejected < 5:
            assert time.monotonic() < deadline
            got += link.receive_packets(0.5)
        assert [g.sender_id for g in got] == [24]
        c = link.counters
        assert c[Reject.REPLAY] == 1 and c[Reject.BAD_SIGNATURE] == 1 and c[Reject.MALFORMED] == 2


def test_oversized_and_empty_datagrams_are_dropped() -> None:
    with (
        UdpTransport(max_frame_bytes=100) as rx,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw,
    ):
        for datagram in (b"x" * 101, b"y" * 60000, b"", b"z" * 100):
            raw.sendto(datagram, rx.address)
        assert collect(rx, 1) == [b"z" * 100]
        deadline = time.monotonic() + WAIT_S
        while sum(rx.stats.dropped.values()) < 3 and time.monotonic() < deadline:
            rx.receive(0.1)
        assert rx.stats.dropped == {"oversize": 2, "empty": 1}
        with pytest.raises(TransportError, match="exceeds"):
            rx.send(b"x" * 101)
        with pytest.raises(TransportError, match="empty"):
            rx.send(b"")


def test_fileno_select_and_close() -> None:
    a = UdpTransport()
    b = UdpTransport(peers=[a.address])
    r, _, _ = select.select([a], [], [], 0)
    assert r == []
    b.send(b"ping")
    r, _, _ = select.select([a], [], [], WAIT_S)
    assert r == [a] and a.receive() == [b"ping"]
    b.close()
    b.close()  # idempotent
    with pytest.raises(TransportClosedError):
        b.send(b"x")
    with pytest.raises(TransportClosedError):
        b.receive()
    a.add_peer(f"127.0.0.1:{b.port}")  # nobody listens there any more
    a.send(b"lost")  # no exception: at most a send error
    a.receive(0)
    a.close()


def test_receive_waits_only_as_asked(pair: tuple[UdpTransport, UdpTransport]) -> None:
    a, _ = pair
    t = time.monotonic()
    assert a.receive(0.05) == []
    assert 0.04 <= time.monotonic() - t < WAIT_S
    for bad in (-1, float("nan"), float("inf"), "1", None):
        with pytest.raises(TransportConfigError):
            a.receive(bad)  # type: ignore[arg-type]


def test_bad_options_are_one_line_errors() -> None:
    with UdpTransport() as taken:
        with pytest.raises(TransportError, match="cannot bind") as info:
            UdpTransport(port=taken.port)
        assert "\n" not in str(info.value)
    cases = [
        dict(port=-1),
        dict(port=70000),
        dict(port="14550"),
        dict(host=""),
        dict(peers=["localhost"]),
        dict(peers=["127.0.0.1:0"]),
        dict(peers=[("127.0.0.1", "x")]),
        dict(max_frame_bytes=0),
        dict(max_frame_bytes=70000),
        dict(prot=1),
    ]
    for options in cases:
        with pytest.raises(TransportConfigError) as info:
            make_transport("udp", **options)
        assert "\n" not in str(info.value) and isinstance(info.value, SwarmlinkError)
    with pytest.raises(TransportConfigError, match="did you mean port"):
        make_transport("udp", prot=1)
    with pytest.raises(TransportConfigError) as info:
        make_transport("tcp")
    assert str(info.value).startswith("unknown transport kind 'tcp' (choose from udp")
    with make_transport() as t:
        assert isinstance(t, UdpTransport) and t.address[0] == "127.0.0.1"
    with make_transport("udp", peers="127.0.0.1:9") as t:
        assert t.peers == [("127.0.0.1", 9)]


def test_link_over_udp_ignores_its_own_echo() -> None:
    with UdpTransport() as t:
        t.add_peer(t.address)  # hears itself, as a shared medium might
        link = PacketLink(t, KEY, 24)
        link.send_packet(random_packet(random.Random(5), 24))
        deadline = time.monotonic() + WAIT_S
        while link.own_frames == 0 and time.monotonic() < deadline:
            assert link.receive_packets(0.2) == []
        assert link.own_frames == 1 and link.fileno() == t.fileno()
        assert link.counters.accepted == 1 and link.counters.total_rejected == 0
