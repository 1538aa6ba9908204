"""The world process's socket layer: vehicles, air and truth behind sockets.

A :class:`World` owns the vehicles (:mod:`swarmlink.fleet.vehicle`), their flight
controllers (:mod:`swarmlink.fleet.flight_controller`) and the air
(:mod:`swarmlink.fleet.medium`), and steps them at a fixed physics rate.

**Sockets** (on ``host``, 127.0.0.1 by default; UDP but for a Zenoh air):

* one MAVLink socket per vehicle, port ``mavlink_base_port + index`` (0 = any free port;
  :attr:`World.mavlink_addresses` lists them): the companion link. Every datagram is
  parsed on its own (MAVLink 2, or 1); replies (COMMAND_ACK) go to the datagram's
  sender; telemetry (HEARTBEAT + EXTENDED_SYS_STATE at ``status_rate_hz``,
  GLOBAL_POSITION_INT at ``position_rate_hz``) goes to every address that sent a valid
  MAVLink message to that socket in the last ``peer_timeout_s`` (companion and ground
  stations alike): the companion must speak first, as with ArduPilot SITL's UDP ports.
* one air socket, port ``air_port`` (:attr:`World.air_address`), shared by all nodes.
  A node registers by sending a **hello** datagram (:func:`encode_hello` with its robot
  id) from the socket it will use for radio frames; the world answers with a
  **welcome** (:func:`decode_welcome`: robot id, vehicle index, MAVLink system id and
  MAVLink port), to each hello (a node repeats its hello until welcomed). After that,
  every other datagram from that address is one radio frame of that vehicle (opaque
  bytes, stamped with the world time it arrived), passed to the medium with the true
  positions; each delivery is sent to the receiving node's registered address, as the
  same bytes, at its deliver time. A hello from a new address moves the registration;
  datagrams from unregistered addresses are counted and dropped. Only registered nodes
  listen (an unregistered vehicle's radio is off). With ``transport="zenoh"`` the air
  "socket" is a Zenoh session listening on ``tcp/host:air_port`` and a node's address
  is the key expression it publishes on (:class:`~swarmlink.fleet.air.ZenohAirSocket`);
  everything else is the same.

**Time**: world time starts at 0. :meth:`World.step_once` advances it by one physics
step without waiting (tests), :meth:`World.run` paces the steps on a monotonic clock and
forwards deliveries at their deliver times between steps. A step at time ``t``: read
every pending datagram (MAVLink handled at ``t``; air frames stamped at their arrival),
forward deliveries due by ``t``, send due telemetry, record truth, then move the vehicles
to ``t + dt``.

**Truth**: at every loop period of the scenario (``truth_rate_hz``, default the
scenario's ``loop_rate_hz``) the world records each vehicle's time, position, velocity,
flight state and failsafe; :meth:`World.truth_table` gives them in the simulator's
``truth.parquet`` schema (:data:`swarmlink.logs.rundir.TRUTH_SCHEMA`) plus the columns
the simulator has not (``vx_mps``, ``vy_mps``, ``vz_mps``, ``flight_state``,
``failsafe``). ``alive`` is "airborne"; ``lambda2_true`` and ``components`` are the
simulator's (:func:`swarmlink.sim.engine.true_lambda2` over the airborne vehicles);
``lambda2_est`` is NaN and ``estimate_valid`` False: estimates live in the nodes' logs.
:meth:`World.links_table` gives every link the medium tried in the simulator's
``links.parquet`` schema (``step`` is the frame's channel step).

Nothing a datagram holds can stop the world: malformed or unexpected datagrams are
counted in :attr:`World.counters`.
"""

from __future__ import annotations

import heapq
import math
import selectors
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from swarmlink import geo, graph
from swarmlink.fleet import flight_controller as fc
from swarmlink.fleet import medium as fleet_medium
from swarmlink.fleet import vehicle as fleet_vehicle
from swarmlink.fleet.air import ZenohAirSocket, check_air_kind
from swarmlink.fleet.medium import Medium
from swarmlink.fleet.vehicle import VehicleParams
from swarmlink.logs.rundir import LINKS_SCHEMA, TRUTH_SCHEMA
from swarmlink.sim.build import true_graph_range_m
from swarmlink.sim.engine import true_lambda2
from swarmlink.sim.scenario import Scenario

__all__ = [
    "HELLO_MAGIC",
    "TRUTH_EXTRA_FIELDS",
    "WELCOME_MAGIC",
    "Welcome",
    "World",
    "decode_hello",
    "decode_welcome",
    "encode_hello",
    "encode_welcome",
]

#: A hello is these 16 bytes then the robot id (uint32, big-endian): 20 bytes in all.
HELLO_MAGIC = b"swarmlink/hello\x01"
#: A welcome is these 16 bytes then id (u32), index (u16), sysid (u8), port (u16).
WELCOME_MAGIC = b"swarmlink/welcom"
_HELLO = struct.Struct("!I")
_WELCOME = struct.Struct("!IHBH")
#: Datagrams read per socket per pass (a flood cannot starve the physics).
_MAX_READS = 256
_MAX_DATAGRAM = 65535
#: A run that falls this far behind the clock stops catching up and re-bases its time.
_MAX_LAG_S = 1.0
#: What the world reads and sends datagrams on: UDP sockets, or the Zenoh air.
_Socket = socket.socket | ZenohAirSocket

TRUTH_EXTRA_FIELDS = [
    ("vx_mps", pa.float64()),
    ("vy_mps", pa.float64()),
    ("vz_mps", pa.float64()),
    ("flight_state", pa.int8()),
    ("failsafe", pa.bool_()),
]


def encode_hello(robot_id: int) -> bytes:
    """The air-socket hello of the node of robot ``robot_id`` (0 ≤ id < 2³²)."""
    return HELLO_MAGIC + _HELLO.pack(int(robot_id))


def decode_hello(data: bytes) -> int | None:
    """The robot id of a hello datagram, or None if ``data`` is not exactly a hello."""
    if len(data) != len(HELLO_MAGIC) + _HELLO.size or not data.startswith(HELLO_MAGIC):
        return None
    return _HELLO.unpack_from(data, len(HELLO_MAGIC))[0]


@dataclass(frozen=True)
class Welcome:
    """The world's answer to a hello: who the node flies and where its autopilot is."""

    robot_id: int
    index: int
    sysid: int
    mavlink_port: int


def encode_welcome(welcome: Welcome) -> bytes:
    return WELCOME_MAGIC + _WELCOME.pack(
        welcome.robot_id, welcome.index, welcome.sysid, welcome.mavlink_port
    )


def decode_welcome(data: bytes) -> Welcome | None:
    """A :class:`Welcome`, or None if ``data`` is not exactly a welcome."""
    if len(data) != len(WELCOME_MAGIC) + _WELCOME.size or not data.startswith(WELCOME_MAGIC):
        return None
    return Welcome(*_WELCOME.unpack_from(data, len(WELCOME_MAGIC)))


@dataclass
class _Truth:
    """Truth records (one entry per record: arrays of all vehicles)."""

    step: list[int] = field(default_factory=list)
    time_s: list[float] = field(default_factory=list)
    position_m: list[NDArray[np.float64]] = field(default_factory=list)
    velocity_mps: list[NDArray[np.float64]] = field(default_factory=list)
    flight: list[NDArray[np.int8]] = field(default_factory=list)
    failsafe: list[NDArray[np.bool_]] = field(default_factory=list)


class World:
    """N simulated vehicles, their autopilots' MAVLink ports and the air between them.

    Args:
        scenario: the scenario (robots, layout, channel, latency, stack, seed).
        host: address every socket binds to.
        mavlink_base_port: vehicle ``i`` listens on ``base + i`` (0: any free ports).
        air_port: the air socket's port (0: any free port).
        physics_hz: physics steps per second.
        status_rate_hz: HEARTBEAT (+ EXTENDED_SYS_STATE) rate per vehicle.
        position_rate_hz: GLOBAL_POSITION_INT rate per vehicle.
        truth_rate_hz: truth records per second (None: the scenario's loop rate).
        airborne: start every vehicle flying at its simulator start position (else on
            the ground, disarmed).
        params: vehicle parameters (None: :func:`~swarmlink.fleet.vehicle.params_from_scenario`).
        medium: the air (None: :func:`~swarmlink.fleet.medium.medium_from_scenario`).
        peer_timeout_s: a MAVLink peer silent this long gets no more telemetry.
        clock: monotonic clock in seconds (for :meth:`run`).
        transport: the air's transport, ``"udp"`` or ``"zenoh"``
            (:data:`~swarmlink.fleet.air.AIR_KINDS`).

    Raises:
        ValueError: more than :data:`~swarmlink.fleet.flight_controller.MAX_VEHICLES`
            vehicles, or a bad rate.
        OSError: a port cannot be bound (nothing stays open).
        swarmlink.transport.TransportError: an unknown air transport, or a Zenoh
            session that cannot listen (nothing stays open).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        host: str = "127.0.0.1",
        mavlink_base_port: int = 0,
        air_port: int = 0,
        physics_hz: float = 50.0,
        status_rate_hz: float = 1.0,
        position_rate_hz: float = 10.0,
        truth_rate_hz: float | None = None,
        airborne: bool = False,
        params: VehicleParams | None = None,
        medium: Medium | None = None,
        peer_timeout_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        transport: str = "udp",
    ) -> None:
        check_air_kind(transport)
        n = scenario.robots.count
        fc.check_vehicle_count(n)
        truth_hz = scenario.loop_rate_hz if truth_rate_hz is None else truth_rate_hz
        for name, rate in (
            ("physics_hz", physics_hz),
            ("status_rate_hz", status_rate_hz),
            ("position_rate_hz", position_rate_hz),
            ("truth_rate_hz", truth_hz),
        ):
            if not (rate > 0 and math.isfinite(rate)):
                raise ValueError(f"{name} must be finite and > 0, got {rate}")
        self.scenario = scenario
        self.n = n
        self.dt_s = 1.0 / float(physics_hz)
        self.params = params or fleet_vehicle.params_from_scenario(scenario)
        self.medium = medium or fleet_medium.medium_from_scenario(scenario)
        if self.medium.n != n:
            raise ValueError(f"medium has {self.medium.n} vehicles, the scenario {n}")
        self.vehicles = fleet_vehicle.initial_state(scenario, airborne=airborne)
        self.medium_state = self.medium.init_state()
        self.ids = self.vehicles.ids
        self._index_of_id = {int(robot_id): i for i, robot_id in enumerate(self.ids)}
        self.ticks = 0
        self._status_period = 1.0 / status_rate_hz
        self._position_period = 1.0 / position_rate_hz
        self._truth_period = 1.0 / truth_hz
        self._next_status_s = 0.0
        self._next_position_s = 0.0
        self._next_truth_step = 0
        self._peer_timeout_s = float(peer_timeout_s)
        self._clock = clock
        self._stop = False
        self._closed = False
        self.counters: dict[str, int] = {
            "mavlink_datagrams": 0,
            "mavlink_malformed": 0,
            "mavlink_messages": 0,
            "air_datagrams": 0,
            "air_frames": 0,
            "air_unregistered": 0,
            "hellos": 0,
            "hello_unknown_id": 0,
            "deliveries_sent": 0,
            "send_errors": 0,
            "receive_errors": 0,
            "late_resets": 0,
        }
        self.outcomes: dict[str, int] = {}
        self._truth = _Truth()
        # Per frame: (channel step, sender index, receivers, distances, delivered).
        self._links: list[tuple[int, int, NDArray, NDArray, NDArray]] = []
        self._pending: list[tuple[float, int, int, bytes]] = []  # (at, seq, receiver, data)
        self._pending_seq = 0
        self._peers: list[dict[tuple, float]] = [{} for _ in range(n)]
        self._encoders = [
            mavlink.MAVLink(
                None, srcSystem=fc.sysid_for_index(i), srcComponent=fc.AUTOPILOT_COMPONENT
            )
            for i in range(n)
        ]
        self.transport = transport
        self.node_address: list[tuple | None] = [None] * n
        self._listening = np.zeros(n, dtype=bool)  # node_address[i] is not None
        self._node_of_address: dict[tuple, int] = {}

        self._sockets: list[_Socket] = []
        self._selector = selectors.DefaultSelector()
        try:
            self._mav_sockets = [
                self._bind(host, mavlink_base_port + i if mavlink_base_port else 0)
                for i in range(n)
            ]
            if transport == "udp":
                self._air = self._bind(host, air_port)
            else:
                self._air = ZenohAirSocket(host, air_port)
                self._sockets.append(self._air)
        except BaseException:
            self.close()
            raise
        for i, sock in enumerate(self._mav_sockets):
            self._selector.register(sock, selectors.EVENT_READ, i)
        self._selector.register(self._air, selectors.EVENT_READ, -1)

    # -- sockets -------------------------------------------------------------------------

    def _bind(self, host: str, port: int) -> socket.socket:  # UDP
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sockets.append(sock)
        sock.setblocking(False)
        sock.bind((host, port))
        return sock

    @property
    def mavlink_addresses(self) -> list[tuple[str, int]]:
        """(host, port) of each vehicle's MAVLink socket, by vehicle index."""
        return [s.getsockname()[:2] for s in self._mav_sockets]

    @property
    def air_address(self) -> tuple[str, int]:
        """(host, port) of the air socket (of the Zenoh session's tcp endpoint)."""
        return self._air.getsockname()[:2]

    @property
    def time_s(self) -> float:
        """World time of the current vehicle state (s)."""
        return self.ticks * self.dt_s

    def close(self) -> None:
        """Close every socket (idempotent). Undelivered frames are dropped."""
        if self._closed:
            return
        self._closed = True
        self._stop = True
        self._selector.close()
        for sock in self._sockets:
            sock.close()
        self._pending.clear()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stop(self) -> None:
        """Make :meth:`run` return after its current step, or at once if called before
        it (safe from a signal handler or another thread)."""
        self._stop = True

    def wait_for_input(self, timeout_s: float) -> bool:
        """Block until a datagram is waiting on any socket (True) or ``timeout_s`` passes."""
        return bool(self._selector.select(max(float(timeout_s), 0.0)))

    def _send(self, sock: _Socket, data: bytes, address) -> None:
        try:
            sock.sendto(data, address)
        except OSError:  # a peer gone (ICMP unreachable), a full buffer
            self.counters["send_errors"] += 1

    def _read(self, sock: _Socket):
        """Pending datagrams of one socket, up to _MAX_READS."""
        for _ in range(_MAX_READS):
            try:
                data, address = sock.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError:  # Linux reports an earlier send's ICMP error on a later recv
                self.counters["receive_errors"] += 1
                continue
            yield data, address[:2]

    # -- input ---------------------------------------------------------------------------

    def _drain(self, air_time_s: float) -> None:
        """Handle every pending datagram; air frames are stamped ``air_time_s``."""
        # Only the sockets with something to read (one poll, not N reads), in a fixed
        # order: vehicles by index, then the air.
        ready = sorted(key.data for key, _ in self._selector.select(0))
        for index in ready:
            if index < 0:
                continue
            for data, address in self._read(self._mav_sockets[index]):
                self._on_mavlink(index, data, address)
        if ready and ready[0] < 0:
            for data, address in self._read(self._air):
                self._on_air(data, address, air_time_s)

    def _on_mavlink(self, index: int, data: bytes, address) -> None:
        now = self.time_s
        self.counters["mavlink_datagrams"] += 1
        messages, malformed = fc.decode_datagram(data)
        if malformed:
            self.counters["mavlink_malformed"] += 1
        if messages:  # a peer is whoever sends MAVLink (junk earns no telemetry)
            self._peers[index][address] = now
        sock = self._mav_sockets[index]
        for msg in messages:
            self.counters["mavlink_messages"] += 1
            try:
                handled = fc.handle(self.vehicles, index, msg, now, params=self.params)
            except (ArithmeticError, TypeError, ValueError):  # a value pymavlink let through
                self._count("invalid")
                continue
            self.vehicles = handled.state
            self._count(handled.outcome)
            for reply in handled.replies:
                self._send(sock, reply.pack(self._encoders[index]), address)

    def _count(self, outcome: str) -> None:
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1

    def _on_air(self, data: bytes, address, stamp_s: float) -> None:
        self.counters["air_datagrams"] += 1
        robot_id = decode_hello(data)
        if robot_id is not None:
            self._on_hello(robot_id, address)
            return
        sender = self._node_of_address.get(address)
        if sender is None:
            self.counters["air_unregistered"] += 1
            return
        self.counters["air_frames"] += 1
        self.medium_state, tx = fleet_medium.transmit(
            self.medium,
            self.medium_state,
            sender,
            data,
            stamp_s,
            self.vehicles.position_m,
            listening=self._listening,
        )
        for d in tx.deliveries:
            heapq.heappush(self._pending, (d.deliver_at_s, self._pending_seq, d.receiver, d.data))
            self._pending_seq += 1
        if tx.receiver.size:
            self._links.append((tx.step, sender, tx.receiver, tx.distance_m, tx.delivered))

    def _on_hello(self, robot_id: int, address) -> None:
        self.counters["hellos"] += 1
        index = self._index_of_id.get(robot_id)
        if index is None:
            self.counters["hello_unknown_id"] += 1
            return
        old = self.node_address[index]
        if old is not None and old != address:
            self._node_of_address.pop(old, None)
        previous = self._node_of_address.get(address)
        if previous is not None and previous != index:
            self.node_address[previous] = None  # one address speaks for one vehicle
            self._listening[previous] = False
        self.node_address[index] = address
        self._listening[index] = True
        self._node_of_address[address] = index
        welcome = Welcome(
            robot_id, index, fc.sysid_for_index(index), self._mav_sockets[index].getsockname()[1]
        )
        self._send(self._air, encode_welcome(welcome), address)

    # -- output --------------------------------------------------------------------------

    def _forward_due(self, now_s: float) -> None:
        """Send the deliveries due by ``now_s`` to their receivers' nodes."""
        while self._pending and self._pending[0][0] <= now_s:
            _, _, receiver, data = heapq.heappop(self._pending)
            address = self.node_address[receiver]
            if address is not None:
                self._send(self._air, data, address)
                self.counters["deliveries_sent"] += 1

    def _telemetry(self, now_s: float) -> None:
        status = now_s >= self._next_status_s - 1e-9
        position = now_s >= self._next_position_s - 1e-9
        if status:
            self._next_status_s = _next_time(self._next_status_s, self._status_period, now_s)
        if position:
            self._next_position_s = _next_time(self._next_position_s, self._position_period, now_s)
        if not (status or position):
            return
        heard = []
        for index in range(self.n):
            peers = self._peers[index]
            for address, seen in list(peers.items()):
                if now_s - seen > self._peer_timeout_s:
                    del peers[address]
            if peers:
                heard.append(index)
        if not heard:
            return
        frames = fc.telemetry_frames(
            self.vehicles,
            heard,
            now_s,
            [self._encoders[i] for i in heard],
            params=self.params,
            status=status,
            position=position,
        )
        for index, vehicle_frames in zip(heard, frames, strict=True):
            sock = self._mav_sockets[index]
            for data in vehicle_frames:
                for address in self._peers[index]:
                    self._send(sock, data, address)

    def _record_truth(self, now_s: float) -> None:
        if now_s < self._next_truth_step * self._truth_period - 1e-9:
            return
        v = self.vehicles
        t = self._truth
        t.step.append(self._next_truth_step)
        t.time_s.append(now_s)
        t.position_m.append(v.position_m)
        t.velocity_mps.append(v.velocity_mps)
        t.flight.append(v.flight)
        t.failsafe.append(v.failsafe)
        self._next_truth_step = math.floor(now_s / self._truth_period + 1e-9) + 1

    # -- stepping ------------------------------------------------------------------------

    def _tick(self, air_time_s: float | None = None) -> None:
        now = self.time_s
        self._drain(now if air_time_s is None else air_time_s)
        self._forward_due(now)
        self._telemetry(now)
        self._record_truth(now)
        state = fleet_vehicle.step(self.vehicles, self.dt_s, self.params)
        self.ticks += 1
        # Keep the state's clock on the tick grid (no drift from summing dt).
        self.vehicles = replace(state, time_s=self.time_s)

    def step_once(self) -> None:
        """One physics step without waiting: read what is pending, forward, send, move."""
        if self._closed:
            raise RuntimeError("the world is closed")
        self._tick()

    def run(self, until_s: float) -> None:
        """Step in real time (monotonic clock) until world time ``until_s`` or :meth:`stop`.

        Between steps it sleeps in ``select``: air frames are read (and stamped) as they
        arrive and deliveries forwarded at their deliver times. A run that falls more than
        1 s behind the clock re-bases its time (``counters["late_resets"]``) instead of
        racing to catch up.
        """
        if self._closed:
            raise RuntimeError("the world is closed")
        try:
            self._run(until_s)
        finally:
            self._stop = False  # a stop ends one run (also one asked for before it began)

    def _run(self, until_s: float) -> None:
        origin = self._clock() - self.time_s  # wall time of world time 0
        while not self._stop and self.time_s < until_s - 1e-9:
            due = origin + self.time_s
            while True:
                now = self._clock()
                if now >= due:
                    break
                wake = due
                if self._pending:
                    wake = min(wake, origin + self._pending[0][0])
                if wake > now:
                    self._selector.select(wake - now)
                world_now = self._clock() - origin
                # Frames sent between steps keep their arrival time (never a future one);
                # MAVLink is handled at once, at the state's time.
                self._drain(min(max(world_now, 0.0), self.time_s))
                self._forward_due(world_now)
            if self._clock() - due > _MAX_LAG_S:
                origin = self._clock() - self.time_s
                self.counters["late_resets"] += 1
            self._tick()

    # -- truth ---------------------------------------------------------------------------

    def truth_arrays(self) -> dict[str, NDArray]:
        """The truth records as arrays: ``step`` (R,), ``time_s`` (R,), ``position_m``
        (R, N, 3), ``velocity_mps`` (R, N, 3), ``flight`` (R, N), ``failsafe`` (R, N)."""
        t = self._truth
        n = self.n
        return {
            "step": np.asarray(t.step, dtype=np.int64),
            "time_s": np.asarray(t.time_s, dtype=np.float64),
            "position_m": np.asarray(t.position_m, dtype=np.float64).reshape(-1, n, 3),
            "velocity_mps": np.asarray(t.velocity_mps, dtype=np.float64).reshape(-1, n, 3),
            "flight": np.asarray(t.flight, dtype=np.int8).reshape(-1, n),
            "failsafe": np.asarray(t.failsafe, dtype=bool).reshape(-1, n),
        }

    def truth_table(self, *, extra_columns: bool = True) -> pa.Table:
        """The truth as rows of the simulator's ``truth.parquet`` (one per record and robot).

        Columns: :data:`~swarmlink.logs.rundir.TRUTH_SCHEMA`, then (``extra_columns``)
        :data:`TRUTH_EXTRA_FIELDS`. ``alive`` = airborne; λ2 over the airborne vehicles.
        """
        arrays = self.truth_arrays()
        records, n = arrays["step"].size, self.n
        pos = arrays["position_m"]
        airborne = np.isin(arrays["flight"], fleet_vehicle.AIRBORNE_STATES)
        latlon = geo.enu_to_geodetic(pos, *self.params.geo_origin)
        comm_range = true_graph_range_m(self.scenario)
        width = graph.weight_width(comm_range, self.scenario.law.edge_weight)
        dim = self.params.dimension
        lam = np.zeros(records)
        comps = np.zeros(records, dtype=np.int64)
        for r in range(records):
            lam[r], comps[r] = true_lambda2(pos[r, :, :dim], airborne[r], comm_range, width)
        columns = {
            "step": np.repeat(arrays["step"], n),
            "time_s": np.repeat(arrays["time_s"], n),
            "robot": np.tile(self.ids, records),
            "x_m": pos[..., 0].ravel(),
            "y_m": pos[..., 1].ravel(),
            "z_m": pos[..., 2].ravel(),
            "lat": latlon[..., 0].ravel(),
            "lon": latlon[..., 1].ravel(),
            "alive": airborne.ravel(),
            "lambda2_est": np.full(records * n, np.nan),
            "estimate_valid": np.zeros(records * n, dtype=bool),
            "lambda2_true": np.repeat(lam, n),
            "components": np.repeat(comps, n),
        }
        fields = list(TRUTH_SCHEMA)
        if extra_columns:
            vel = arrays["velocity_mps"]
            columns |= {
                "vx_mps": vel[..., 0].ravel(),
                "vy_mps": vel[..., 1].ravel(),
                "vz_mps": vel[..., 2].ravel(),
                "flight_state": arrays["flight"].ravel(),
                "failsafe": arrays["failsafe"].ravel(),
            }
            fields += [pa.field(name, kind) for name, kind in TRUTH_EXTRA_FIELDS]
        schema = pa.schema(fields)
        return pa.table(
            {f.name: pa.array(columns[f.name], type=f.type) for f in schema}, schema=schema
        )

    def links_table(self) -> pa.Table:
        """Every link the medium tried, as rows of the simulator's ``links.parquet``
        (:data:`~swarmlink.logs.rundir.LINKS_SCHEMA`: channel step, sender and receiver
        robot ids, true distance, delivered), in send order."""
        steps, senders, receivers, distances, delivered = (
            zip(*self._links, strict=True) if self._links else ((),) * 5
        )
        count = np.array([len(rx) for rx in receivers], dtype=np.int64)

        def joined(parts, dtype) -> NDArray:
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        columns = {
            "step": np.repeat(np.asarray(steps, dtype=np.int64), count),
            "sender": self.ids[np.repeat(np.asarray(senders, dtype=np.int64), count)],
            "receiver": self.ids[joined(receivers, np.int64)],
            "distance_m": joined(distances, np.float64),
            "delivered": joined(delivered, bool),
        }
        return pa.table(
            {f.name: pa.array(columns[f.name], type=f.type) for f in LINKS_SCHEMA},
            schema=LINKS_SCHEMA,
        )


def _next_time(scheduled_s: float, period_s: float, now_s: float) -> float:
    """The next send time after ``now_s`` on the period grid (skipping missed slots)."""
    nxt = scheduled_s + period_s
    if nxt <= now_s:
        nxt = now_s + period_s
    return nxt
