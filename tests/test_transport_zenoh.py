"""Zenoh transport between sessions on loopback (multicast scouting off, explicit tcp
endpoints): signed packets both ways, a three-peer mesh, the tx/rx key expressions a
simulated air uses, oversized samples dropped, option errors."""

from __future__ import annotations

import random
import select
import time
from collections.abc import Iterator

import pytest

pytest.importorskip(
    "zenoh", reason="eclipse-zenoh is not installed (pip install 'swarmlink[zenoh]')"
)

from swarmlink.radio.codec import PacketHeader, encode_packet
from swarmlink.transport import (
    PacketLink,
    SwarmKey,
    TransportClosedError,
    TransportConfigError,
    TransportError,
    make_transport,
)
from swarmlink.transport.mavlink import Framer, Verifier
from swarmlink.transport.zenoh_transport import ZenohTransport, zenoh_available

KEY = SwarmKey(bytes(range(1, 33)))
WAIT_S = 10.0  # generous: only reached if something is broken


def packet(sender: int, number: int, fill: int) -> bytes:
    header = PacketHeader(sender, 0.1 * number, 29.0, -13.6, 40.0, number)
    return encode_packet(header, [(f"{sender}tel", "x" * fill), (f"{sender}c", float(number))])


def collect(transport: ZenohTransport, n: int, timeout_s: float = WAIT_S) -> list[bytes]:
    frames: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < n and time.monotonic() < deadline:
        frames += transport.receive(max(0.0, deadline - time.monotonic()))
    return frames


def until_heard(sender: ZenohTransport, *receivers: ZenohTransport) -> None:
    """Probe until every receiver hears ``sender`` (routes are set up asynchronously)."""
    deadline = time.monotonic() + WAIT_S
    pending = list(receivers)
    while pending:
        assert time.monotonic() < deadline, "zenoh peers never connected"
        sender.send(b"probe")
        pending = [r for r in pending if not r.receive(0.05)]
    for r in receivers:  # drop the remaining probes
        while r.receive(0.05):
            pass


@pytest.fixture
def pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    a = ZenohTransport("24")
    b = ZenohTransport("25", connect=a.locators)
    try:
        assert a.wait_for_subscribers(WAIT_S) and b.wait_for_subscribers(WAIT_S)
        until_heard(a, b)
        until_heard(b, a)
        yield a, b
    finally:
        a.close()
        b.close()


def test_session_reports_its_ephemeral_port() -> None:
    assert zenoh_available()
    with ZenohTransport("solo") as t:
        assert len(t.locators) == 1 and t.locators[0].startswith("tcp/127.0.0.1:")
        assert not t.locators[0].endswith(":0")
        assert t.publish_key == "swarmlink/frames/solo" and t.subscribe_key == "swarmlink/frames/*"
        assert t.receive(0) == [] and t.peers == 0
        t.send(b"to nobody")  # no subscriber: nothing happens, nothing raises


def test_signed_packets_both_ways(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    assert a.peers == 1 and b.peers == 1
    rng = random.Random(11)
    sent = [packet(24, i, rng.randrange(150)) for i in range(40)]
    with PacketLink(a, KEY, 24) as la, PacketLink(b, KEY, 25) as lb:
        for p in sent:
            la.send_packet(p)
        got = []
        deadline = time.monotonic() + WAIT_S
        while len(got) < len(sent) and time.monotonic() < deadline:
            got += lb.receive_packets(0.5)
        assert [g.packet for g in got] == sent  # reliable and in order over TCP
        lb.send_packet(packet(25, 0, 10))
        back = []
        while not back and time.monotonic() < deadline:
            back = la.receive_packets(0.5)
        assert [g.sender_id for g in back] == [25]
        assert la.own_frames == 0 and lb.own_frames == 0  # own samples never come back
        assert lb.counters.total_rejected == 0


def test_replayed_and_forged_samples_are_rejected(
    pair: tuple[ZenohTransport, ZenohTransport],
) -> None:
    a, b = pair
    frame = Framer(KEY, 24).frame(packet(24, 1, 50))
    forged = Framer(SwarmKey(bytes(range(3, 35))), 24).frame(packet(24, 2, 50))
    for f in (frame, frame, forged):
        a.send(f)
    v = Verifier(KEY)
    results = [v.verify(f) for f in collect(b, 3)]
    assert [r.ok for r in results] == [True, False, False]
    assert v.counters.as_dict()["replay"] == 1 and v.counters.as_dict()["bad_signature"] == 1


def test_three_peers_form_a_mesh() -> None:
    a = ZenohTransport("1")
    b = ZenohTransport("2", connect=a.locators)
    c = ZenohTransport("3", connect=a.locators)  # b and c learn of each other via a
    try:
        until_heard(b, a, c)
        until_heard(c, a, b)
        until_heard(a, b, c)
        b.send(b"from b")
        assert collect(a, 1) == [b"from b"] and collect(c, 1) == [b"from b"]
        assert b.receive(0) == []
    finally:
        for t in (a, b, c):
            t.close()


def test_air_key_expressions() -> None:
    # Nodes publish on tx/<id> and hear rx/<id>; the "air" hears every tx and decides
    # who receives what — here it forwards 24's frames to 25 only.
    air = ZenohTransport("air", publish_key="swarmlink/rx/25", subscribe_key="swarmlink/tx/*")
    n24 = ZenohTransport(
        "24",
        connect=air.locators,
        publish_key="swarmlink/tx/24",
        subscribe_key="swarmlink/rx/24",
    )
    n25 = ZenohTransport(
        "25",
        connect=air.locators,
        publish_key="swarmlink/tx/25",
        subscribe_key="swarmlink/rx/25",
    )
    try:
        until_heard(n24, air)
        until_heard(air, n25)
        link24 = PacketLink(n24, KEY, 24)
        link24.send_packet(packet(24, 7, 30))
        (frame,) = collect(air, 1)
        air.send(frame)
        got = PacketLink(n25, KEY, 25).receive_packets(WAIT_S)
        assert [g.sender_id for g in got] == [24]
        assert n24.receive(0.05) == []
    finally:
        for t in (air, n24, n25):
            t.close()


def test_an_air_learns_senders_keys_and_publishes_per_receiver() -> None:
    # What a world's air needs: which key each frame came on (receive_from), and a
    # publication on one receiver's key (send_to); max_frames keeps the rest queued.
    air = ZenohTransport("air", publish_key="swarmlink/rx/none", subscribe_key="swarmlink/tx/*")
    nodes = {
        n: ZenohTransport(
            n,
            connect=air.locators,
            publish_key=f"swarmlink/tx/{n}",
            subscribe_key=f"swarmlink/rx/{n}",
        )
        for n in ("24", "25")
    }
    try:
        for node in nodes.values():
            until_heard(node, air)
        nodes["24"].send(b"one")
        nodes["25"].send(b"two")
        nodes["24"].send(b"three")
        deadline = time.monotonic() + WAIT_S
        while len(air._inbox._frames) < 3:  # all three queued
            assert time.monotonic() < deadline
            time.sleep(0.01)
        first = air.receive_from(0.0, max_frames=1)
        r, _, _ = select.select([air], [], [], 0)
        assert r == [air]  # two still queued: still readable
        got = first + air.receive_from(0.0)
        assert sorted(got) == [
            ("swarmlink/tx/24", b"one"),
            ("swarmlink/tx/24", b"three"),
            ("swarmlink/tx/25", b"two"),
        ]
        assert select.select([air], [], [], 0)[0] == []
        probe = time.monotonic() + WAIT_S
        while not nodes["25"].receive(0.05):  # the publisher's route appears asynchronously
            assert time.monotonic() < probe, "no route to swarmlink/rx/25"
            air.send_to("swarmlink/rx/25", b"probe")
        while nodes["25"].receive(0.05):
            pass
        air.send_to("swarmlink/rx/25", b"for 25")
        assert collect(nodes["25"], 1) == [b"for 25"]
        assert nodes["24"].receive(0.2) == []
        with pytest.raises(TransportConfigError, match="not a valid key expression"):
            air.send_to("a//b", b"x")
    finally:
        for t in (air, *nodes.values()):
            t.close()


def test_oversized_samples_are_dropped_and_fileno_selects() -> None:
    a = ZenohTransport("big")
    b = ZenohTransport("small", connect=a.locators, max_frame_bytes=100)
    try:
        until_heard(a, b)
        a.send(b"x" * 101)
        a.send(b"y" * 100)
        r, _, _ = select.select([b], [], [], WAIT_S)
        assert r == [b]
        assert collect(b, 1) == [b"y" * 100]
        assert b.stats.dropped["oversize"] == 1
        with pytest.raises(TransportError, match="exceeds"):
            b.send(b"z" * 101)
    finally:
        a.close()
        b.close()
    with pytest.raises(TransportClosedError):
        a.send(b"x")
    a.close()  # idempotent


def test_bad_options_are_one_line_errors() -> None:
    cases = [
        dict(node="a/b"),
        dict(node=""),
        dict(node="a", mode="router"),
        dict(node="a", listen=["localhost:7447"]),
        dict(node="a", listen=["tcp/127.0.0.1:99999"]),
        dict(node="a", connect=[7447]),
        dict(node="a", publish_key="a//b"),
        dict(node="a", subscribe_key=""),
        dict(node="a", max_frame_bytes=0),
        dict(node="a", congestion_control="never"),
        dict(node="a", config={"mode": "nonsense"}),
        dict(node="a", lisen=["tcp/127.0.0.1:0"]),
        dict(listen=["tcp/127.0.0.1:0"]),
    ]
    for options in cases:
        with pytest.raises(TransportError) as info:
            make_transport("zenoh", **options)
        text = str(info.value)
        assert "\n" not in text and ".rs:" not in text, text
        assert text.startswith("zenoh transport:"), text
    with pytest.raises(TransportConfigError, match="did you mean listen"):
        make_transport("zenoh", node="a", lisen=[])


def test_missing_eclipse_zenoh_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from swarmlink.transport import zenoh_transport

    monkeypatch.setattr(zenoh_transport, "zenoh", None)
    assert not zenoh_transport.zenoh_available()
    with pytest.raises(TransportConfigError) as info:
        make_transport("zenoh", node="a")
    assert str(info.value) == (
        "zenoh transport needs eclipse-zenoh: pip install 'swarmlink[zenoh]'"
    )
