"""Nodes for real radios (``swarmlink node --radio xbee:PORT --autopilot HOST:PORT``):
no world's air; signed packets go out through the XBee transport and arrive from the
neighbours. Here two nodes, built by the launcher's own code path (``build_node``),
fly on emulated XBee modules (pseudo-terminals) and talk to simulated flight
controllers (a world used for its MAVLink ports only); each one's neighbour table
shows the other, and a frame forged on the radio is rejected. Also: the ``--radio``
spec parser."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

pytest.importorskip("digi.xbee", reason="digi-xbee is not installed")

from swarmlink.fleet.air import RadioSpec, parse_radio
from swarmlink.fleet.launch import build_node
from swarmlink.fleet.world import World
from swarmlink.radio.codec import PacketHeader, encode_packet
from swarmlink.sim.scenario import load_scenario
from swarmlink.transport import SwarmKey, TransportConfigError
from swarmlink.transport.mavlink import Framer
from swarmlink.transport.xbee import fragment
from swarmlink.transport.xbee_emulator import EmulatedAir

PAIR = [
    "robots.count=2",
    "robots.init='explicit'",
    "robots.positions=[[0.0, 0.0], [6.0, 0.0]]",
    "robots.altitude_m=2.0",
]


def test_two_xbee_nodes_hear_each_other(tmp_path):
    sc = load_scenario("ghedini-2017", PAIR)
    key_file = tmp_path / "swarm.key"
    SwarmKey.generate().save(key_file)
    ids = [int(r) for r in sc.robot_ids]
    air = EmulatedAir()
    world = World(sc, airborne=True)  # the flight controllers; its air stays unused
    nodes = []
    try:
        radios = [air.radio(max_payload_bytes=100) for _ in ids]  # frames > NP: fragments
        for i, robot_id in enumerate(ids):
            nodes.append(
                build_node(
                    sc,
                    robot_id=robot_id,
                    radio=parse_radio(f"xbee:{radios[i].port}@115200"),
                    autopilot=world.mavlink_addresses[i],
                    key_file=key_file,
                )
            )
        deadline = time.monotonic() + 20.0
        heard = [False, False]
        fixed = [False, False]
        while not (all(heard) and all(fixed)) and time.monotonic() < deadline:
            world.step_once()
            for i, node in enumerate(nodes):
                node.step()
                table = node.last_rec.table
                heard[i] = bool(np.isin(1 - i, table.sender[table.receiver == i]))
                fixed[i] = node.autopilot.lat_lon_alt is not None
            time.sleep(node.period_s / 2)
        assert all(heard) and all(fixed), (heard, fixed)
        for i, node in enumerate(nodes):
            assert node.status(node.now_s())["neighbors"] == 1
            assert node.link.counters.total_rejected == 0
            assert node.stats.packets_received > 0
            assert node.autopilot.sysid == i + 1  # the world's numbering by default
            # The autopilot link works: the fix is the simulated vehicle's position.
            np.testing.assert_allclose(
                node.engine.positions[i, :2], world.vehicles.position_m[i, :2], atol=0.5
            )
            stats = node.link.transport.stats
            assert stats.frames_sent > 0 and stats.send_errors == 0
        # A frame signed with another key, from robot 1's radio: rejected and counted.
        forged = Framer(SwarmKey.generate(), ids[1]).frame(
            encode_packet(PacketHeader(ids[1], 0.0, 29.0, -13.6, 2.0, 1), [])
        )
        for piece in fragment(forged, 7, 100):
            radios[0].inject(piece, radios[1].address64)
        deadline = time.monotonic() + 10.0
        while nodes[0].link.counters["bad_signature"] == 0 and time.monotonic() < deadline:
            nodes[0].step()
            time.sleep(0.02)
        assert nodes[0].link.counters["bad_signature"] == 1
        # Every node frame went out as XBee fragments of at most NP bytes.
        assert all(r.transmitted and max(map(len, r.transmitted)) <= 100 for r in radios)
        assert world.counters["air_datagrams"] == 0  # no world's air on the way
    finally:
        for node in nodes:
            node.close()
        world.close()
        air.close()


def test_radio_specs():
    assert parse_radio("xbee:/dev/ttyUSB0") == RadioSpec("xbee", "/dev/ttyUSB0", None)
    assert parse_radio("xbee:COM3@9600") == RadioSpec("xbee", "COM3", 9600)
    assert str(parse_radio("xbee:/dev/ttyUSB0@230400")) == "xbee:/dev/ttyUSB0@230400"
    for bad, message in [
        ("xbee", "expected xbee:PORT[@BAUD]"),
        (":/dev/ttyUSB0", "expected xbee:PORT[@BAUD]"),
        ("xbee:", "no serial port"),
        ("xbee:@9600", "no serial port"),
        ("xbee:/dev/ttyUSB0@", "baud rate '' is not a positive integer"),
        ("xbee:/dev/ttyUSB0@0", "baud rate '0' is not a positive integer"),
        ("xbee:/dev/ttyUSB0@fast", "baud rate 'fast'"),
        ("lora:/dev/ttyUSB0", "unknown radio 'lora' (choose from xbee)"),
    ]:
        with pytest.raises(TransportConfigError, match=re.escape(message)) as info:
            parse_radio(bad)
        assert "\n" not in str(info.value)
