"""One robot as its own process: the simulator's programs over a real transport.

A node runs **the simulator's engine** (:class:`NodeEngine`, built by
:func:`swarmlink.sim.build.build_engine` from the same scenario) with two changes, and
nothing else: its air is a network transport, and its body is a flight controller.

* The engine holds every robot of the scenario, so ids, indices and array shapes are
  the simulator's, but only this node's robot is alive in it: the others' rows send
  nothing, receive nothing and never move. The law program, the field traffic and user
  scripts therefore run exactly the code of the simulator — on this robot's own state
  and what it received, which is what decentralized means.
* :meth:`NodeEngine._transmit` encodes the robot's packet of the step to bytes
  (:mod:`swarmlink.radio.wire`: 40-byte field header + Buzz buffer, the bytes the
  stack charged) and sends it through a :class:`~swarmlink.transport.PacketLink`
  (signed MAVLink 2); :meth:`NodeEngine._collect_deliveries` decodes the packets that
  arrived since the last step, in arrival order, into the step's deliveries. A user
  script's messages go out as their Buzz values and come back as the wire decodes them;
  the script program resolves them from this step's received list
  (:meth:`~swarmlink.runtime.buzz.ScriptProgram.receive`) instead of the sender's side
  table, which is in another process.
* Its position is the autopilot's GLOBAL_POSITION_INT (:class:`Autopilot`, MAVLink over
  UDP); the velocity the law commands goes back as SET_POSITION_TARGET_LOCAL_NED.

The loop runs at the scenario's rate on a monotonic clock (:class:`Node`). It writes
the simulator's logs for its robot (field CSV logs, ``radio.parquet``) and a
``node.json`` with its loop timing, transport counters and rejections by reason.
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from swarmlink import geo
from swarmlink.fleet import flight_controller as fc
from swarmlink.fleet.world import decode_welcome, encode_hello
from swarmlink.radio import codec, wire
from swarmlink.radio import stack as radio_stack
from swarmlink.radio.codec import CorruptPacketError
from swarmlink.runtime.messages import MessageBatch, MessageKind
from swarmlink.sim.build import build_engine
from swarmlink.sim.engine import Engine
from swarmlink.sim.scenario import Scenario
from swarmlink.transport import mavlink as transport_mavlink

__all__ = ["Autopilot", "Node", "NodeEngine", "NodeStats", "ReceivedPacket"]

#: MAVLink component id of the companion computer (MAV_COMP_ID_ONBOARD_COMPUTER).
COMPANION_COMPONENT = 191

#: The telemetry a flight controller streams every loop, which :meth:`Autopilot.poll`
#: reads without pymavlink's parser: msgid → (full payload bytes, CRC_EXTRA byte, the
#: fields poll reads as one struct). In a 10 Hz node whose caches the engine evicts,
#: a fresh parser and message object cost ~45 µs a datagram; this is ~3 µs.
_FAST_TELEMETRY = {
    msgid: (
        mavlink.mavlink_map[msgid].unpacker.size,
        bytes((mavlink.mavlink_map[msgid].crc_extra,)),
        fmt,
    )
    for msgid, fmt in (
        (mavlink.MAVLINK_MSG_ID_HEARTBEAT, struct.Struct("<6xB")),  # base_mode
        (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, struct.Struct("<xB")),  # landed_state
        # lat, lon, relative_alt
        (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, struct.Struct("<4xii4xi")),
    )
}


def _airborne(landed_state: int) -> bool:
    """Whether EXTENDED_SYS_STATE's ``landed_state`` means airborne. A vehicle
    descending to land still is: the fleet waits for touchdown, not for the start of
    the descent."""
    return landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING)


@dataclass(frozen=True)
class ReceivedPacket:
    """A verified, decoded packet waiting for the next step."""

    sender_index: int
    arrival_s: float  #: node time it arrived
    send_time_s: float  #: sender's send time (its header)
    frame_bytes: int
    number: int
    header_position_m: NDArray[np.float64]  #: (3,) sender's position, ENU
    messages: MessageBatch  #: sender = sender_index
    #: ``(topic, value)`` of its USER rows (``values[0]`` = index here): ``DecodedPacket.user``
    user: tuple[tuple[str, Any], ...] = ()


class NodeEngine(Engine):
    """The simulator's engine for one robot of the swarm (see the module docstring).

    Call :meth:`attach` once after :func:`build_engine` (``engine_cls=NodeEngine``).
    """

    def attach(self, index: int, send: Callable[[bytes], Any], origin: tuple[float, float]) -> None:
        """Make robot ``index`` the only live one; ``send(packet_bytes)`` transmits."""
        self.me = int(index)
        self.send_packet = send
        self.geo_origin = origin
        self.pending: list[ReceivedPacket] = []
        self.clock_s = 0.0
        self.failure_time_s = np.zeros(self.n)
        self.failure_time_s[self.me] = np.inf
        self.alive = self.failure_time_s > 0.0
        self.targeted_failures = None  # failures happen to processes, not in the program
        self.jitter_s = 0.0
        self.phase_s = np.zeros(self.n)
        self.last_velocity: NDArray[np.float64] | None = None
        self.packets_sent = 0
        self.bytes_sent = 0
        self.wire_errors = 0
        self.last_wire_error: str | None = None
        self.wire_schema = wire.WireSchema.for_engine(self)
        # USER rows go out as the payloads the script's side table holds for them.
        self.user_lookup = self.script.sent_message if self.script is not None else None

    def _tick_times(self, step: int) -> NDArray[np.float64]:
        tick = np.empty(self.n)
        tick.fill(self.clock_s)  # np.full without its wrapper
        return tick

    def _collect_deliveries(self, k: int, alive: NDArray[np.bool_]):
        got = sorted(self.pending, key=lambda p: p.arrival_s)
        self.pending = []
        if self.script is not None:
            got = self._index_user_payloads(got)
        if not got:
            z = np.zeros(0, dtype=np.int64)
            return z, z, np.zeros(0), np.zeros(0), z, z, np.zeros((0, 3)), z, MessageBatch.empty()
        batches = [p.messages for p in got]
        inbox = MessageBatch.concat(batches)
        rx = np.empty(len(got), dtype=np.int64)
        rx.fill(self.me)
        msg_rx = np.empty(inbox.count, dtype=np.int64)
        msg_rx.fill(self.me)  # every message is this robot's
        return (
            rx,
            np.array([p.sender_index for p in got], dtype=np.int64),
            np.array([p.send_time_s for p in got]),
            np.array([p.arrival_s for p in got]),
            np.array([p.frame_bytes for p in got], dtype=np.int64),
            np.array([p.number for p in got], dtype=np.int64),
            # (3,) float rows: np.array stacks them as np.stack does, without its wrapper.
            np.array([p.header_position_m for p in got], dtype=np.float64),
            msg_rx,
            inbox,
        )

    def _index_user_payloads(self, got: list[ReceivedPacket]) -> list[ReceivedPacket]:
        """The step's received script payloads, in delivery order, to the script program
        (:meth:`ScriptProgram.receive`); each packet's USER rows then index that list."""
        payloads: list[tuple[str, Any]] = []
        out = []
        for p in got:
            if p.user:
                user = p.messages.kind == MessageKind.USER
                values = p.messages.values.copy()
                values[user, 0] += len(payloads)
                b = p.messages
                messages = MessageBatch(
                    b.sender, b.kind, b.origin, b.epoch, values, b.n_values, b.size, b.ref
                )
                p = replace(p, messages=messages)
                payloads.extend(p.user)
            out.append(p)
        self.script.receive(payloads)
        return out

    def _transmit(self, k, packed: radio_stack.PackResult, sent_payload, tick, alive):
        me = self.me
        if packed.transmitted[me]:
            lo, hi = packed.message_offsets[me], packed.message_offsets[me + 1]
            if lo == 0 and hi == sent_payload.count:
                rows = sent_payload  # this node's packet is all that was sent
            else:
                rows = sent_payload.take(np.arange(lo, hi))
            lat, lon, alt = geo.enu_to_geodetic(self.positions[me], *self.geo_origin)
            header = codec.PacketHeader(
                sender_id=int(self.ids[me]),
                send_time_s=float(self.clock_s),
                latitude_deg=float(lat),
                longitude_deg=float(lon),
                altitude_m=float(alt),
                packet_number=int(self.stack_state.counters.packets_sent[me]) % 65536,
            )
            try:
                data = wire.encode_packet_bytes(
                    header, rows, self.wire_schema, user=self.user_lookup
                )
            except wire.WireError as exc:
                # A row the wire cannot carry at its charged size (e.g. NaN in a Buzz
                # float table): the packet is lost, counted, and its reason kept.
                self.wire_errors += 1
                self.last_wire_error = str(exc)
            else:
                self.send_packet(data)
                self.packets_sent += 1
                self.bytes_sent += len(data)
        z = np.zeros(0, dtype=np.int64)
        return z, z, np.zeros(0), np.zeros(0, dtype=bool)

    def _move(self, k: int, velocity, alive) -> None:
        # The body moves in the world; the node only commands it.
        self.last_velocity = None if velocity is None else np.asarray(velocity)[self.me]


class Autopilot:
    """The companion's MAVLink link to its flight controller (UDP; ``bind_host``:
    where its socket binds, ``"0.0.0.0"`` for a flight controller on another host)."""

    def __init__(
        self, address: tuple[str, int], sysid: int, *, bind_host: str = "127.0.0.1"
    ) -> None:
        self.address = address
        self.sysid = int(sysid)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_host, 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPANION_COMPONENT)
        self.lat_lon_alt: tuple[float, float, float] | None = None
        self.armed = False
        self.in_air = False
        self.last_heard_s = -math.inf
        self.acks: list[tuple[int, int]] = []

    def send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.address)
        except OSError:
            pass  # the world is down: the next heartbeat tries again

    def heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
                3,
            )
        )

    def command(self, command: int, *params: float) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, command, 0, *p))

    def arm(self) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def take_off(self, altitude_m: float) -> None:
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, altitude_m)

    def land(self) -> None:
        self.command(mavlink.MAV_CMD_NAV_LAND)

    def velocity(self, enu_mps: NDArray[np.float64]) -> None:
        v = np.zeros(3)
        v[: len(enu_mps)] = enu_mps
        vx, vy, vz = float(v[1]), float(v[0]), float(-v[2])
        # Without fastcrc's C checksum the struct path would not pay: pymavlink's own.
        if not transport_mavlink.FAST_CRC or self.mav.signing.sign_outgoing:
            self.send(self._velocity_message(vx, vy, vz))
            return
        try:
            self.sock.sendto(self._velocity_frame(vx, vy, vz), self.address)
        except OSError:
            pass  # the world is down: the next heartbeat tries again

    def _velocity_fields(self, vx: float, vy: float, vz: float) -> tuple:
        """SET_POSITION_TARGET_LOCAL_NED's fields (constructor order): a velocity
        setpoint, NED, m/s."""
        return (
            0,
            self.sysid,
            1,
            mavlink.MAV_FRAME_LOCAL_NED,
            fc.VELOCITY_ONLY_TYPE_MASK,
            0,
            0,
            0,
            vx,
            vy,
            vz,
            0,
            0,
            0,
            0,
            0,
        )

    def _velocity_message(self, vx: float, vy: float, vz: float):
        """The SET_POSITION_TARGET_LOCAL_NED velocity setpoint (NED, m/s)."""
        return mavlink.MAVLink_set_position_target_local_ned_message(
            *self._velocity_fields(vx, vy, vz)
        )

    def _velocity_frame(self, vx: float, vy: float, vz: float) -> bytes:
        """``self._velocity_message(...).pack(self.mav)`` (unsigned), packed with struct:
        the same bytes (a test binds the two) without pymavlink's message object, ~60 µs
        a loop in a node whose caches the engine evicts."""
        return transport_mavlink.message_frame(
            mavlink.MAVLink_set_position_target_local_ned_message,
            self.mav,
            *self._velocity_fields(vx, vy, vz),
        )

    def poll(self, now_s: float) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if not self._apply_telemetry(data, now_s):
                self._apply(fc.decode_datagram(data)[0], now_s)

    def _apply_telemetry(self, data: bytes, now_s: float) -> bool:
        """:meth:`_apply` of a datagram that is one unsigned MAVLink 2 frame of
        HEARTBEAT, EXTENDED_SYS_STATE or GLOBAL_POSITION_INT with a valid CRC, read
        with struct (the same fields :func:`fc.decode_datagram` gives: a test binds
        the two); False, having changed nothing, for any other datagram."""
        n = len(data)
        if not transport_mavlink.FAST_CRC or n < 13 or data[0] != 0xFD or data[2] or data[3]:
            return False  # not MAVLink 2, or flags (signed): the general path
        plen = data[1]
        msgid = data[7] | (data[8] << 8) | (data[9] << 16)
        spec = _FAST_TELEMETRY.get(msgid)
        if spec is None or n != 12 + plen or not 1 <= plen <= spec[0]:
            return False
        full, crc_extra, fields = spec
        crc = transport_mavlink.frame_crc(data[1 : 10 + plen], crc_extra)
        if crc != data[-2] | (data[-1] << 8):
            return False  # the general path counts it as malformed and skips it
        # MAVLink 2 drops a payload's trailing zeros: pad back, as pymavlink does.
        got = fields.unpack_from(data[10 : 10 + plen].ljust(full, b"\x00"))
        self.last_heard_s = now_s
        if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self.lat_lon_alt = (got[0] * 1e-7, got[1] * 1e-7, got[2] * 1e-3)
        elif msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self.armed = bool(got[0] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        else:
            self.in_air = _airborne(got[0])
        return True

    def _apply(self, msgs: list, now_s: float) -> None:
        """Update the link's view of the vehicle from decoded messages."""
        for m in msgs:
            self.last_heard_s = now_s
            kind = m.get_type()
            if kind == "GLOBAL_POSITION_INT":
                self.lat_lon_alt = (m.lat * 1e-7, m.lon * 1e-7, m.relative_alt * 1e-3)
            elif kind == "HEARTBEAT":
                self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "EXTENDED_SYS_STATE":
                self.in_air = _airborne(m.landed_state)
            elif kind == "COMMAND_ACK":
                self.acks.append((m.command, m.result))

    def close(self) -> None:
        self.sock.close()


@dataclass
class NodeStats:
    """What a node measured about itself (``node.json``)."""

    robot_id: int
    steps: int = 0
    loop_periods_s: list[float] = field(default_factory=list)
    #: Monotonic clock (system-wide) at every loop start: lets a benchmark keep a window.
    ticks_s: list[float] = field(default_factory=list)
    #: The process's CPU time (s) at every loop start, paired with ``ticks_s``: CPU
    #: over a window of loops, without the start-up in it.
    tick_cpu_s: list[float] = field(default_factory=list)
    late_steps: int = 0
    packets_sent: int = 0
    bytes_sent: int = 0
    packets_received: int = 0
    latency_s: list[float] = field(default_factory=list)
    #: Monotonic clock (system-wide) at each latency sample: lets a benchmark keep a window.
    latency_at_s: list[float] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    #: Why the last packet the wire could not carry was lost (None: none was).
    last_unsendable: str | None = None
    cpu_s: float = 0.0
    wall_s: float = 0.0
    #: Per loop, seconds of wall time in: receiving (verify + decode), the engine step,
    #: and the rest of the loop (autopilot, ground link, logs).
    phase_s: dict[str, list[float]] = field(
        default_factory=lambda: {"receive": [], "engine": [], "other": []}
    )

    def summary(self, period_s: float) -> dict[str, Any]:
        p = np.asarray(self.loop_periods_s)
        dev = np.abs(p - period_s) / period_s if p.size else np.zeros(0)
        lat = np.asarray(self.latency_s)
        return {
            "robot_id": self.robot_id,
            "steps": self.steps,
            "late_steps": self.late_steps,
            "loop_period_median_s": float(np.median(p)) if p.size else None,
            "loop_deviation_median": float(np.median(dev)) if dev.size else None,
            "loop_deviation_p99": float(np.quantile(dev, 0.99)) if dev.size else None,
            "packets_sent": self.packets_sent,
            "bytes_sent": self.bytes_sent,
            "packets_received": self.packets_received,
            "latency_median_s": float(np.median(lat)) if lat.size else None,
            "latency_p99_s": float(np.quantile(lat, 0.99)) if lat.size else None,
            "rejected": self.rejected,
            "last_unsendable": self.last_unsendable,
            "cpu_s": self.cpu_s,
            "wall_s": self.wall_s,
            "cpu_fraction": self.cpu_s / self.wall_s if self.wall_s > 0 else None,
            "loop_phase_median_ms": {
                k: round(1e3 * float(np.median(v)), 4) if v else None
                for k, v in self.phase_s.items()
            },
            "ticks_monotonic_s": [round(t, 6) for t in self.ticks_s],
            "ticks_cpu_s": [round(t, 6) for t in self.tick_cpu_s],
            "latency_samples": [
                [round(t, 4), round(v, 6)]
                for t, v in zip(self.latency_at_s, self.latency_s, strict=True)
            ],
        }


class Node:
    """A robot process: registers with the air, flies its vehicle, runs the programs.

    Args:
        scenario: the swarm's scenario (every node loads the same one).
        robot_id: which robot this process is.
        link: a :class:`~swarmlink.transport.PacketLink` (signed frames) on the air.
        autopilot: the flight controller link.
        out_dir: where this node writes its logs (None: nothing written).
        autostart: arm, take off and run the law without waiting for a ground station.
    """

    def __init__(
        self,
        scenario: Scenario,
        robot_id: int,
        link,
        autopilot: Autopilot,
        *,
        out_dir: Path | None = None,
        autostart: bool = True,
        control_link=None,
        air_transport=None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        from swarmlink.sim.run import _Recorder

        self.scenario = scenario
        ids = list(scenario.robot_ids)
        if robot_id not in ids:
            raise ValueError(f"robot id {robot_id} is not in the scenario (ids {ids[:8]}…)")
        self.index = ids.index(robot_id)
        self.index_of_id = {int(r): i for i, r in enumerate(ids)}
        self.link = link
        self.autopilot = autopilot
        self.clock = clock
        self.period_s = 1.0 / scenario.loop_rate_hz
        self.origin = scenario.robots.geo_origin
        self.engine: NodeEngine = build_engine(scenario, engine_cls=NodeEngine)  # type: ignore[assignment]
        self.engine.attach(self.index, link.send_packet, self.origin)
        self.dim = scenario.robots.dimension
        self.altitude_m = float(scenario.robots.altitude_m)
        self.stats = NodeStats(robot_id)
        self.out_dir = out_dir
        self.recorder = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            from swarmlink.sim.scenario import apply_overrides

            # The world records the truth; a node computes no oracle λ2.
            quiet = apply_overrides(
                scenario, ["logging.truth=false", "logging.every_n_steps=1000000000"]
            )
            # Its radio rows are its own (_radio_row), not the whole swarm's placeholders.
            self.recorder = _Recorder(quiet, self.engine, out_dir, swarm_streams=False)
        self.radio_rows: list[dict[str, int]] = []
        self.control = "running" if autostart else "idle"
        self.control_link = control_link
        self.air_transport = air_transport  # re-registers with a restarted world
        self.override: NDArray[np.float64] | None = None
        self.next_command_s = 0.0
        self.next_status_s = 0.0
        self.next_hello_s = 0.0
        self.last_rec = None
        self._rx_window: list[int] = []
        self.stop_requested = False
        self.t0 = clock()

    def now_s(self) -> float:
        return self.clock() - self.t0

    def _receive(self, now_s: float) -> None:
        got = []
        received = self.link.receive_packets(0.0)
        # Receipt: when the node read them (its decoding comes after).
        unix_now, mono_now = time.time(), time.monotonic()
        for packet in received:
            index = self.index_of_id.get(int(packet.sender_id))
            if index is None or index == self.index:
                continue
            try:
                decoded = wire.decode_packet_bytes(
                    packet.packet, self.index_of_id, self.engine.wire_schema
                )
            except CorruptPacketError:  # signed by a key holder, yet unreadable: skip it
                self.stats.rejected["undecodable"] = self.stats.rejected.get("undecodable", 0) + 1
                continue
            got.append((index, packet, decoded))
        if not got:
            return
        # Every header's GPS fix in one conversion (element-wise: the same bits as one
        # packet at a time).
        fixes = np.array(
            [
                [d.header.latitude_deg, d.header.longitude_deg, d.header.altitude_m]
                for _, _, d in got
            ]
        )
        positions = geo.geodetic_to_enu(fixes, *self.origin)
        for (index, packet, decoded), pos in zip(got, positions, strict=True):
            header = decoded.header
            self.engine.pending.append(
                ReceivedPacket(
                    index,
                    now_s,
                    header.send_time_s,
                    len(packet.packet),
                    header.packet_number,
                    pos,
                    decoded.messages,
                    decoded.user,
                )
            )
            self.stats.latency_s.append(unix_now - packet.timestamp_unix_s)
            self.stats.latency_at_s.append(mono_now)
        self.stats.packets_received += len(got)

    def _reregister(self, now_s: float) -> None:
        # A world that restarted forgot this node: while the autopilot is silent, say
        # hello again (the welcome that answers is dropped by the air filter).
        if self.air_transport is None or now_s - self.autopilot.last_heard_s < 2.0:
            return
        if now_s >= self.next_hello_s:
            self.air_transport.send(encode_hello(int(self.scenario.robot_ids[self.index])))
            self.next_hello_s = now_s + 1.0

    def _update_position(self) -> None:
        fix = self.autopilot.lat_lon_alt
        if fix is None:
            return
        enu = geo.geodetic_to_enu(np.array(fix), *self.origin)
        pos = self.engine.positions.copy()
        pos[self.index, :3] = enu[:3]
        self.engine.positions = pos

    def _fly(self, now_s: float) -> None:
        ap = self.autopilot
        # "stopped" holds a flying vehicle where it is and leaves a landed one landed.
        wants_air = self.control in ("running", "takeoff")
        if self.control == "landing":
            if ap.in_air and now_s >= self.next_command_s:
                ap.land()
                self.next_command_s = now_s + 1.0
            return
        if wants_air and not ap.in_air:
            if now_s >= self.next_command_s:
                # Arm, then take off: repeated (acks may be lost) at most twice a second.
                ap.arm() if not ap.armed else ap.take_off(self.altitude_m)
                self.next_command_s = now_s + 0.5
            return
        if not ap.in_air:
            return
        if self.override is not None:
            ap.velocity(self.override)
        elif self.control == "running" and self.engine.last_velocity is not None:
            ap.velocity(np.asarray(self.engine.last_velocity)[: self.dim])
        else:
            ap.velocity(np.zeros(self.dim))

    def _commands(self) -> None:
        from swarmlink.fleet import control

        if self.control_link is None:
            return
        robot_id = int(self.scenario.robot_ids[self.index])
        for got in self.control_link.receive_packets(0.0):
            if got.sender_id != control.GROUND_ID:
                continue
            doc = control.decode(got.packet)
            if doc is None or doc.get("target") not in ("all", robot_id):
                continue
            cmd = doc.get("cmd")
            if cmd == "takeoff":
                self.control = "takeoff"
            elif cmd == "start":
                self.control = "running"
            elif cmd == "stop":
                self.control = "stopped"
            elif cmd == "land":
                self.control, self.override = "landing", None
            elif cmd == "override":
                v = doc.get("v")
                if (
                    isinstance(v, list)
                    and 1 <= len(v) <= 3
                    and all(isinstance(c, int | float) and math.isfinite(c) for c in v)
                ):
                    vel = np.zeros(self.dim)
                    vel[: min(len(v), self.dim)] = v[: self.dim]
                    self.override = vel
            elif cmd == "release":
                self.override = None
            elif cmd == "status":
                self.next_status_s = 0.0

    def _radio_row(self, rec) -> None:
        me, pack = self.index, rec.pack
        self.radio_rows.append(
            {
                "step": int(rec.step),
                "robot": int(self.scenario.robot_ids[me]),
                "transmitted": bool(pack.transmitted[me]),
                "n_messages": int(pack.n_messages[me]),
                "payload_bytes": int(pack.payload_bytes[me]),
                "frame_bytes": int(pack.frame_bytes[me]),
                "queue_length": int(pack.queue_length[me]),
                "queue_bytes": int(pack.queue_bytes[me]),
                "rejected_oversize": int(rec.enqueue_rejected[me]),
                "dropped_queue_full": int(rec.enqueue_dropped[me]),
                "packets_received": int(np.count_nonzero(rec.packets_receiver == me)),
                "messages_received": int(np.count_nonzero(rec.inbox_receiver == me)),
                # The air is the world's: a node knows what it sent, not who heard it.
                "links_attempted": 0,
                "links_delivered": 0,
            }
        )

    def status(self, now_s: float) -> dict[str, Any]:
        """What the ground station shows for this robot."""
        me = self.index
        out = self.engine.last_law_output
        lam = valid = None
        if out is not None and out.lambda2_estimate is not None:
            value = float(out.lambda2_estimate[me])
            lam = value if math.isfinite(value) else None
            valid = bool(out.estimate_valid[me]) if out.estimate_valid is not None else None
        rec = self.last_rec
        neighbors = int(np.count_nonzero(rec.table.receiver == me)) if rec is not None else 0
        periods = self.stats.loop_periods_s[-20:]
        loop_hz = 1.0 / float(np.mean(periods)) if periods else None
        recent = self._rx_window
        expected = max(neighbors, 1) * len(recent) if recent else 0
        return {
            "id": int(self.scenario.robot_ids[me]),
            "t_s": round(now_s, 2),
            "mode": self.control if self.override is None else "override",
            "armed": self.autopilot.armed,
            "in_air": self.autopilot.in_air,
            "neighbors": neighbors,
            "lambda2": lam,
            "valid": valid,
            "queue": int(self.engine.stack_state.queue_length()[me]),
            "loop_hz": loop_hz,
            "link_quality": (sum(recent) / expected) if expected else None,
            "rejected": int(self.link.counters.total_rejected),
        }

    def step(self) -> None:
        t0 = time.perf_counter()
        now = self.now_s()
        self.autopilot.poll(now)
        self._reregister(now)
        self._commands()
        before = self.stats.packets_received
        t1 = time.perf_counter()
        self._receive(now)
        self._rx_window = [*self._rx_window[-19:], self.stats.packets_received - before]
        self._update_position()
        self.engine.clock_s = now
        t2 = time.perf_counter()
        rec = self.engine.step()
        t3 = time.perf_counter()
        self.last_rec = rec
        if self.recorder is not None:
            self.recorder.record(rec)
            self._radio_row(rec)
        self._fly(now)
        if self.control_link is not None and now >= self.next_status_s:
            from swarmlink.fleet import control

            self.control_link.send_packet(control.encode(self.status(now)))
            self.next_status_s = now + 0.5
        if self.stats.steps % max(round(1.0 / self.period_s), 1) == 0:
            self.autopilot.heartbeat()
        self.stats.steps += 1
        phase = self.stats.phase_s
        phase["receive"].append(t2 - t1)
        phase["engine"].append(t3 - t2)
        phase["other"].append(time.perf_counter() - t3 + (t1 - t0))

    def run(self, duration_s: float, *, loop_phase_s: float | None = None) -> dict[str, Any]:
        """Loop at the scenario's rate for ``duration_s`` (or until SIGTERM/stop).

        A late loop (its slot passed while the previous one ran) starts at once, as
        Buzz does: it does not catch up lost ticks. ``loop_phase_s``: loops start at
        ``phase + k·period`` of the clock (the host's monotonic clock, which its
        processes share); after a late loop the node slews back to that phase by at most
        ``PHASE_SLEW`` of a period per loop, so no period deviates more than that for it.
        A fleet on one host spreads its nodes' phases over the period, so they do not
        all wake at once and queue for its cores (robots in the field run
        unsynchronised loops: any phase is theirs). None: the phase is when the loop
        starts, and a late loop moves it.
        """
        freeze_heap()
        cpu0, wall0 = time.process_time(), self.clock()
        period = self.period_s
        next_tick = self.clock()
        if loop_phase_s is not None:
            next_tick = _next_slot(next_tick, float(loop_phase_s), period)
        last = None
        old = signal.signal(signal.SIGTERM, self._on_term) if _main_thread() else None
        try:
            while not self.stop_requested and self.now_s() < duration_s:
                delay = next_tick - self.clock()
                if delay > 0:
                    time.sleep(delay)
                tick = self.clock()
                if last is not None:
                    self.stats.loop_periods_s.append(tick - last)
                self.stats.ticks_s.append(tick)
                self.stats.tick_cpu_s.append(time.process_time())
                last = tick
                self.step()
                next_tick, late = next_loop_start(next_tick, self.clock(), period, loop_phase_s)
                self.stats.late_steps += late
        finally:
            if old is not None:
                signal.signal(signal.SIGTERM, old)
            self.stats.cpu_s = time.process_time() - cpu0
            self.stats.wall_s = self.clock() - wall0
            self.close()
        return self.stats.summary(self.period_s)

    def _on_term(self, *_: Any) -> None:
        self.stop_requested = True

    def close(self) -> None:
        self.stats.packets_sent = self.engine.packets_sent
        if self.engine.wire_errors:
            self.stats.rejected["unsendable"] = self.engine.wire_errors
            self.stats.last_unsendable = self.engine.last_wire_error
        self.stats.bytes_sent = self.engine.bytes_sent
        self.stats.rejected.update(
            {k: v for k, v in self.link.counters.as_dict().items() if v and k != "accepted"}
        )
        if self.recorder is not None:
            self.recorder.close()
            if self.radio_rows:
                import pyarrow as pa
                import pyarrow.parquet as pq

                from swarmlink.logs.rundir import RADIO_SCHEMA

                table = pa.Table.from_pylist(self.radio_rows).cast(RADIO_SCHEMA)
                pq.write_table(table, self.out_dir / "radio.parquet")
        if self.control_link is not None:
            self.control_link.close()
        self.link.close()
        self.autopilot.close()
        if self.out_dir is not None:
            summary = self.stats.summary(self.period_s)
            (self.out_dir / "node.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")


#: After a late loop, a node with a loop phase returns to it by at most this fraction
#: of a period per loop (the field's Buzz loop deviated ≤ 1 %).
PHASE_SLEW = 0.005


def next_loop_start(
    scheduled_s: float, now_s: float, period_s: float, phase_s: float | None = None
) -> tuple[float, bool]:
    """When the next loop starts, after the one scheduled at ``scheduled_s`` ended at
    ``now_s``: ``(start s, late)``. One period later; a late loop (that time already
    passed) starts at once. With ``phase_s`` an on-time start also moves toward the
    nearest ``phase_s + k·period_s``, by at most ``PHASE_SLEW · period_s``."""
    start = scheduled_s + period_s
    late = now_s > start
    if late:
        return now_s, True  # slewing it earlier would only put it in the past
    if phase_s is not None:
        # How far the start is from its slot, in [−period/2, period/2).
        off = (start - phase_s + period_s / 2) % period_s - period_s / 2
        slew = PHASE_SLEW * period_s
        start -= min(max(off, -slew), slew)
    return start, late


def _next_slot(now_s: float, phase_s: float, period_s: float) -> float:
    """The first time ``≥ now_s`` of the form ``phase_s + k·period_s`` (k integer)."""
    return phase_s + math.ceil((now_s - phase_s) / period_s) * period_s


def freeze_heap() -> None:
    """Collect once, then leave everything alive out of the garbage collector's scans.

    A process that imported numpy, scipy, pandas and pyarrow holds ~120 000 tracked
    objects; a full collection of them took 66 ms here — a 10 Hz loop that the
    collector pauses at random misses its tick. What the loop allocates later is still
    collected.
    """
    gc.collect()
    gc.freeze()


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread() and os.name == "posix"


def register(transport, robot_id: int, *, timeout_s: float = 30.0, retry_s: float = 0.2):
    """Send hellos on ``transport`` until the world's welcome arrives; returns it."""
    deadline = time.monotonic() + timeout_s
    hello = encode_hello(robot_id)
    while time.monotonic() < deadline:
        transport.send(hello)
        for data in transport.receive(retry_s):
            welcome = decode_welcome(data)
            if welcome is not None and welcome.robot_id == robot_id:
                return welcome
    raise TimeoutError(f"robot {robot_id}: no welcome from the world in {timeout_s:g} s")


class AirFilter:
    """The air transport without the world's welcomes (re-registration answers)."""

    def __init__(self, transport) -> None:
        self.transport = transport

    def send(self, frame: bytes) -> None:
        self.transport.send(frame)

    def receive(self, timeout_s: float = 0.0) -> list[bytes]:
        return [d for d in self.transport.receive(timeout_s) if decode_welcome(d) is None]

    def fileno(self) -> int:
        return self.transport.fileno()

    def close(self) -> None:
        self.transport.close()
