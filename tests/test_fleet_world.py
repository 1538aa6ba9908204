"""The world behind real UDP sockets on loopback, stepped by hand (no sleeps)."""

from __future__ import annotations

import socket

import numpy as np
import pyarrow as pa
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmlink.fleet import flight_controller as fc
from swarmlink.fleet import world as fw
from swarmlink.fleet.vehicle import FlightState
from swarmlink.logs.rundir import LINKS_SCHEMA, TRUTH_SCHEMA
from swarmlink.sim.scenario import load_scenario

TIMEOUT_S = 5.0  # a bound for a loaded machine, never a synchronisation


def scenario(*overrides: str):
    return load_scenario(
        "ghedini-2017",
        [
            "robots.count=3",
            'robots.init="explicit"',
            "robots.positions=[[0.0, 0.0], [5.0, 0.0], [30.0, 0.0]]",
            "robots.ids=[7, 24, 300]",
            'radio.channel.kind="ideal"',
            *overrides,
        ],
    )


@pytest.fixture
def world():
    with fw.World(scenario(), physics_hz=50.0, position_rate_hz=10.0) as w:
        yield w


def udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(TIMEOUT_S)
    return sock


class Companion:
    """A companion computer on vehicle ``index``'s MAVLink port (raw UDP + pymavlink)."""

    def __init__(self, world: fw.World, index: int) -> None:
        self.world = world
        self.sock = udp_socket()
        self.address = world.mavlink_addresses[index]
        self.sysid = fc.sysid_for_index(index)
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=191)
        self.seen: list = []

    def send(self, msg) -> None:
        """Send and let the world handle it: wait until it is readable, then one step."""
        self.sock.sendto(msg.pack(self.mav), self.address)
        assert self.world.wait_for_input(TIMEOUT_S)
        self.world.step_once()

    def heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
            )
        )

    def command(self, cmd: int, *params: float) -> int:
        values = [*params, *[0.0] * (7 - len(params))]
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *values))
        return self.receive("COMMAND_ACK").result

    def receive(self, kind: str):
        """The next message of this type (blocking, bounded by the socket timeout)."""
        while True:
            data, sender = self.sock.recvfrom(65535)
            assert sender == self.address
            messages, malformed = fc.decode_datagram(data)
            assert not malformed
            self.seen += messages
            for msg in messages:
                if msg.get_type() == kind:
                    return msg

    def drain(self) -> None:
        """Everything already sent to us (telemetry), without waiting for more."""
        self.sock.setblocking(False)
        try:
            while True:
                data, _ = self.sock.recvfrom(65535)
                self.seen += fc.decode_datagram(data)[0]
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(TIMEOUT_S)

    def last(self, kind: str):
        return [m for m in self.seen if m.get_type() == kind][-1]


def fly(world: fw.World, companion: Companion, seconds: float) -> None:
    """Step ``seconds`` of world time, the companion's heartbeat once a second."""
    ticks = round(seconds / world.dt_s)
    per_second = round(1.0 / world.dt_s)
    for k in range(ticks):
        if k % per_second == 0:
            companion.heartbeat()
        else:
            world.step_once()


def test_arm_take_off_velocity_land_over_udp(world):
    c = Companion(world, 1)
    c.heartbeat()
    assert world.outcomes["heartbeat"] == 1
    ack = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    # Take-off before arming is denied.
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == (
        mavlink.MAV_RESULT_DENIED
    )
    assert c.command(ack, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(10):  # armed on the ground for 0.2 s (seen by the 10 Hz truth)
        world.step_once()
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == (
        mavlink.MAV_RESULT_ACCEPTED
    )
    fly(world, c, 2.5)  # 3 m at 1.5 m/s
    assert world.vehicles.flight_state(1) == FlightState.FLYING
    c.drain()
    assert c.last("GLOBAL_POSITION_INT").relative_alt == 3000
    assert c.last("HEARTBEAT").base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.last("HEARTBEAT").get_srcSystem() == 2
    # Velocity: north 1 m/s, east 0.5 m/s for 1 s.
    start = world.vehicles.position_m[1].copy()
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, fc.VELOCITY_ONLY_TYPE_MASK, 0, 0, 0,
        1.0, 0.5, 0.0, 0, 0, 0, 0, 0,
    )  # fmt: skip
    c.send(setpoint)
    for _ in range(round(1.0 / world.dt_s) - 1):
        world.step_once()
    moved = world.vehicles.position_m[1] - start
    assert moved == pytest.approx([0.5, 1.0, 0.0])
    c.drain()
    gpi = c.last("GLOBAL_POSITION_INT")
    assert (gpi.vx, gpi.vy, gpi.vz) == (100, 50, 0)
    # Status is 1 Hz: the one at 3 s saw the take-off done.
    assert c.last("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    # Land.
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    fly(world, c, 3.5)
    assert world.vehicles.flight_state(1) == FlightState.LANDED
    c.drain()
    assert not c.last("HEARTBEAT").base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.last("GLOBAL_POSITION_INT").relative_alt == 0
    # The others never moved, and nothing was malformed.
    assert np.all(world.vehicles.flight[[0, 2]] == FlightState.DISARMED)
    assert world.counters["mavlink_malformed"] == 0
    assert world.counters["send_errors"] == 0

    # The truth: one record per loop period (10 Hz), in the simulator's schema + extras.
    table = world.truth_table()
    assert table.schema.names[: len(TRUTH_SCHEMA)] == TRUTH_SCHEMA.names
    assert table.schema.field("step").type == pa.int32()
    rows = table.to_pydict()
    records = len(set(rows["step"]))
    assert records == round(world.time_s * 10) and table.num_rows == 3 * records
    robot = np.array(rows["robot"])
    assert set(robot) == {7, 24, 300}
    flight = np.array(rows["flight_state"])[robot == 24]
    z = np.array(rows["z_m"])[robot == 24]
    seen = list(dict.fromkeys(flight.tolist()))
    assert seen == [
        FlightState.DISARMED,
        FlightState.ARMED,
        FlightState.TAKING_OFF,
        FlightState.FLYING,
        FlightState.LANDING,
        FlightState.LANDED,
    ]
    assert z.max() == 3.0 and z[-1] == 0.0
    alive = np.array(rows["alive"])[robot == 24]
    assert np.array_equal(alive, np.isin(flight, [2, 3, 4]))
    assert np.all(np.isnan(rows["lambda2_est"]))
    assert world.truth_table(extra_columns=False).schema == TRUTH_SCHEMA
    assert world.links_table().num_rows == 0  # no node sent a frame


def test_failsafe_lands_when_the_companion_falls_silent():
    with fw.World(scenario(), airborne=True) as world:
        c = Companion(world, 0)
        for _ in range(round(4.0 / world.dt_s)):
            world.step_once()
        c.heartbeat()  # vehicle 0 heard at 4 s; 1 and 2 were heard only at t = 0
        for _ in range(round(2.0 / world.dt_s)):
            world.step_once()
        flight = world.vehicles.flight
        assert flight[0] == FlightState.FLYING
        assert np.all(flight[1:] == FlightState.LANDING)
        assert np.all(world.vehicles.failsafe[1:])
        c.drain()
        assert c.last("HEARTBEAT").system_status == mavlink.MAV_STATE_ACTIVE


def test_nodes_register_and_frames_cross_the_air(world):
    a, b, far, stranger = udp_socket(), udp_socket(), udp_socket(), udp_socket()

    def handled(sock, data):
        sock.sendto(data, world.air_address)
        assert world.wait_for_input(TIMEOUT_S)
        world.step_once()

    for index, (sock, robot_id) in enumerate(((a, 7), (b, 24), (far, 300))):
        handled(sock, fw.encode_hello(robot_id))
        welcome = fw.decode_welcome(sock.recv(100))
        assert welcome == fw.Welcome(robot_id, index, index + 1, world.mavlink_addresses[index][1])
    assert world.node_address[1] == b.getsockname()
    handled(stranger, fw.encode_hello(12345))  # no such robot: no welcome
    assert world.counters["hello_unknown_id"] == 1
    handled(stranger, b"a frame from nobody")
    assert world.counters["air_unregistered"] == 1

    # a (x = 0) → b (x = 5): delivered; far (x = 30) is out of the 16 m range.
    handled(a, b"frame one")
    assert world.medium_state.attempts == 1 and world.medium_state.delivered == 1
    world.step_once()  # its deliver time (≈ 0.3 ms later) has passed by the next step
    assert b.recv(100) == b"frame one"
    assert world.counters["deliveries_sent"] == 1
    # b's frame reaches a only.
    handled(b, b"frame two")
    world.step_once()
    assert a.recv(100) == b"frame two"
    for sock in (a, far):
        sock.setblocking(False)
        with pytest.raises(BlockingIOError):
            sock.recv(100)
    # Re-registering from a new socket moves the node.
    b2 = udp_socket()
    handled(b2, fw.encode_hello(24))
    assert fw.decode_welcome(b2.recv(100)).index == 1
    handled(a, b"frame three")
    world.step_once()
    assert b2.recv(100) == b"frame three"
    handled(b, b"old socket")  # no longer registered
    assert world.counters["air_unregistered"] == 2
    # Every link tried, in the simulator's links.parquet schema.
    links = world.links_table()
    assert links.schema == LINKS_SCHEMA
    rows = links.to_pydict()
    steps = rows.pop("step")  # each frame's channel step: the loop step it was sent in
    assert steps == sorted(steps)
    assert rows == {
        "sender": [7, 24, 7],
        "receiver": [24, 7, 24],
        "distance_m": [5.0, 5.0, 5.0],
        "delivered": [True, True, True],
    }


def test_malformed_datagrams_are_counted_not_fatal(world):
    junk = udp_socket()
    for data in (b"", b"\xfd\x09", b"garbage", bytes(range(256)), fw.encode_hello(7)[:-1]):
        for address in (world.mavlink_addresses[0], world.air_address):
            junk.sendto(data, address)
            assert world.wait_for_input(TIMEOUT_S)  # one datagram at a time: never racy
            world.step_once()
    assert world.counters["mavlink_malformed"] == 5
    assert world.counters["air_unregistered"] == 5
    # Still alive: a proper companion is answered.
    c = Companion(world, 0)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED


def test_run_paces_the_physics_on_the_clock():
    ticks = []

    class Clock:
        """A clock that moves only when read, 5 ms a read (run never sleeps long)."""

        now = 100.0

        def __call__(self) -> float:
            self.now += 0.005
            ticks.append(self.now)
            return self.now

    with fw.World(scenario(), physics_hz=50.0, clock=Clock()) as world:
        world.run(0.5)
        assert world.ticks == 25 and world.time_s == pytest.approx(0.5)
        world.run(0.6)  # resumes where it stopped
        assert world.ticks == 30
    with pytest.raises(RuntimeError, match="closed"):
        world.step_once()


def test_run_on_the_real_clock_and_stop():
    with fw.World(scenario(), physics_hz=100.0) as world:
        world.run(0.05)
        assert world.ticks == 5
        world.stop()  # asked before a run: that run returns at once
        world.run(0.1)
        assert world.ticks == 5
        world.run(0.1)
        assert world.ticks == 10


def test_limits_and_ports():
    with pytest.raises(ValueError, match="at most 254 vehicles"):
        fw.World(load_scenario("ghedini-2017", ["robots.count=255", 'robots.init="uniform"']))
    with pytest.raises(ValueError, match="physics_hz"):
        fw.World(scenario(), physics_hz=0.0)
    with fw.World(scenario()) as w:
        ports = [p for _, p in w.mavlink_addresses]
        assert len(set(ports)) == 3 and w.air_address[1] not in ports
        taken = w.air_address[1]
        with pytest.raises(OSError):
            fw.World(scenario(), air_port=taken)


def test_hello_and_welcome_encoding():
    assert fw.decode_hello(fw.encode_hello(2**32 - 1)) == 2**32 - 1
    assert fw.decode_hello(fw.encode_hello(5) + b"x") is None
    assert fw.decode_hello(b"\xfd" + fw.encode_hello(5)[1:]) is None
    welcome = fw.Welcome(300, 2, 3, 14552)
    assert fw.decode_welcome(fw.encode_welcome(welcome)) == welcome
    assert fw.decode_welcome(fw.encode_hello(5)) is None


def test_the_air_over_zenoh():
    # The same registration and channel models with the air on Zenoh key expressions:
    # the world listens on tcp loopback, each node publishes on tx/<id>, hears rx/<id>.
    pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
    from swarmlink.fleet.air import node_air_transport, tx_key

    with fw.World(scenario(), transport="zenoh") as world:
        assert world.air_address[0] == "127.0.0.1" and world.air_address[1] > 0
        nodes = {rid: node_air_transport("zenoh", rid, world.air_address) for rid in (7, 24, 300)}
        try:
            for index, (robot_id, node) in enumerate(nodes.items()):
                welcome = None
                for _ in range(round(TIMEOUT_S / 0.05)):  # routes appear asynchronously
                    node.send(fw.encode_hello(robot_id))
                    world.wait_for_input(0.05)
                    world.step_once()
                    got = node.receive(0.05)
                    if got:
                        welcome = fw.decode_welcome(got[0])
                        break
                port = world.mavlink_addresses[index][1]
                assert welcome == fw.Welcome(robot_id, index, index + 1, port)
                while node.receive(0.05):  # welcomes answering the later hellos
                    world.step_once()
            assert world.node_address[1] == (tx_key(24),)

            # 7 (x = 0) → 24 (x = 5): delivered; 300 (x = 30) is out of range.
            nodes[7].send(b"frame one")
            assert world.wait_for_input(TIMEOUT_S)
            world.step_once()
            world.step_once()
            assert nodes[24].receive(TIMEOUT_S) == [b"frame one"]
            assert nodes[300].receive(0.2) == [] and nodes[7].receive(0) == []
            assert world.medium_state.attempts == 1 and world.medium_state.delivered == 1
            assert world.counters["deliveries_sent"] == 1
            assert world.counters["air_unregistered"] == 0
        finally:
            for node in nodes.values():
                node.close()
