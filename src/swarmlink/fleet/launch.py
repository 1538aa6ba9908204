"""Processes of a fleet: ``world``, ``node`` and the ``fleet`` that starts them all.

* :func:`world_main` — the world process (vehicles, autopilots, the air) until SIGTERM
  or its duration; it writes ``truth.parquet`` and ``links.parquet`` on the way out.
* :func:`node_main` — one robot process (:func:`build_node`): registers with the
  world's air endpoint, opens its autopilot and control links, runs
  :class:`~swarmlink.fleet.node.Node`; or, with a real radio (``radio=``), broadcasts
  through it to its neighbours and flies the flight controller at ``autopilot=``.
* :func:`run_fleet` — world + one node process per robot + the ground station (in this
  process), for the scenario's duration once every vehicle is airborne (on Linux the
  nodes fork from one process that loaded the robot program once,
  :mod:`swarmlink.fleet.zygote`; ``node_start="spawn"``: a fresh interpreter each); then it lands
  them, stops the processes and assembles a run directory in the simulator's format
  (truth from the world, field logs and radio rows from the nodes), so
  ``swarmlink analyze`` reads it unchanged.

The air between nodes and world is UDP or Zenoh (``transport=``, see
:mod:`swarmlink.fleet.air`); the autopilot links are UDP.

The swarm key: a fleet makes a fresh one per run, hands it to its processes through a
private file named in ``$SWARMLINK_SWARM_KEY_FILE`` (mode 0600, outside the run
directory, deleted at the end) — it never appears on a command line, in a log or in the
run directory. ``swarmlink node``/``world`` run alone read the key the same way
(:func:`swarmlink.transport.load_swarm_key`).
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.compute
import pyarrow.parquet as pq

from swarmlink.errors import SwarmlinkError
from swarmlink.fleet import timing
from swarmlink.fleet.air import (
    AIR_KINDS,
    RadioSpec,
    check_air_kind,
    node_air_transport,
    radio_transport,
)
from swarmlink.fleet.zygote import ForkedProcess, NodeZygote
from swarmlink.fleet.zygote import available as zygote_available
from swarmlink.sim.scenario import Scenario, load_scenario, scenario_to_toml

if TYPE_CHECKING:
    from swarmlink.fleet.node import Node

__all__ = ["FleetResult", "build_node", "node_main", "run_fleet", "world_main"]


def _address(text: str, what: str = "") -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SwarmlinkError(f"{what + ' ' if what else ''}{text!r}: expected host:port")
    return host, int(port)


# ------------------------------------------------------------------------------ world


def world_main(
    scenario: Scenario,
    *,
    air_port: int,
    mavlink_base_port: int,
    out: Path | None,
    duration_s: float | None = None,
    physics_hz: float = 50.0,
    transport: str = "udp",
) -> dict[str, Any]:
    """Run the world until SIGTERM (or ``duration_s``); write its tables to ``out``.

    ``transport``: the air's, ``"udp"`` (``air_port`` is a UDP port) or ``"zenoh"`` (a
    tcp port its Zenoh session listens on)."""
    from swarmlink.fleet.world import World

    world = World(
        scenario,
        air_port=air_port,
        mavlink_base_port=mavlink_base_port,
        physics_hz=physics_hz,
        transport=transport,
    )
    stop = {"now": False}

    def on_term(*_: Any) -> None:
        stop["now"] = True
        world.stop()

    old = signal.signal(signal.SIGTERM, on_term)
    from swarmlink.fleet.node import freeze_heap

    freeze_heap()  # no collector pauses in the 50 Hz physics and air loop
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        world.run(duration_s if duration_s is not None else 1e9)
    finally:
        signal.signal(signal.SIGTERM, old)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            pq.write_table(world.truth_table(), out / "truth.parquet")
            pq.write_table(world.links_table(), out / "links.parquet")
            (out / "world.json").write_text(
                json.dumps(
                    {
                        "transport": world.transport,
                        "counters": dict(world.counters),
                        "time_s": world.time_s,
                        # The world process's CPU time over its run (s): what it takes
                        # of the host beside the nodes.
                        "cpu_s": time.process_time() - cpu0,
                        "wall_s": time.monotonic() - wall0,
                    },
                    indent=1,
                    default=str,
                ),
                encoding="utf-8",
            )
        world.close()
    return {"time_s": world.time_s}


# ------------------------------------------------------------------------------- node


def build_node(
    scenario: Scenario,
    *,
    robot_id: int,
    air: tuple[str, int] | None = None,
    transport: str | None = None,
    radio: RadioSpec | None = None,
    autopilot: tuple[str, int] | None = None,
    sysid: int | None = None,
    out: Path | None = None,
    control_port: int = 0,
    ground: tuple[str, int] | None = None,
    autostart: bool = True,
    key_file: Path | None = None,
    register_timeout_s: float = 30.0,
) -> Node:
    """One robot's :class:`~swarmlink.fleet.node.Node`, wired to its medium.

    * A world's air (default): ``air`` is the world's air endpoint (default
      127.0.0.1:14550), ``transport`` ``"udp"`` (default) or ``"zenoh"``; the node
      registers there and the welcome names its autopilot.
    * A real radio: ``radio`` (:func:`~swarmlink.fleet.air.parse_radio`) carries its
      frames to its neighbours, ``autopilot`` is the flight controller's MAVLink UDP
      endpoint (host, port) and ``sysid`` its system id (default: what a world would
      give this robot, its index + 1). ``air`` and ``transport`` do not apply.

    Bad combinations and values are one-line :class:`~swarmlink.errors.SwarmlinkError`.
    """
    from swarmlink.fleet import flight_controller as fc
    from swarmlink.fleet.node import AirFilter, Autopilot, Node, register
    from swarmlink.transport import PacketLink, load_swarm_key
    from swarmlink.transport.udp import UdpTransport

    ids = [int(r) for r in scenario.robot_ids]
    if robot_id not in ids:
        raise SwarmlinkError(f"robot id {robot_id} is not in the scenario (ids {ids[:8]}…)")
    if radio is not None:
        if air is not None or transport is not None:
            raise SwarmlinkError(
                "--radio flies without a world: --air and --transport do not apply"
            )
        if autopilot is None:
            raise SwarmlinkError(
                "--radio needs --autopilot HOST:PORT (the flight controller's MAVLink UDP endpoint)"
            )
        if sysid is not None and not 1 <= sysid <= 255:
            raise SwarmlinkError(f"--sysid {sysid}: a MAVLink system id lies in [1, 255]")
    elif autopilot is not None or sysid is not None:
        raise SwarmlinkError(
            "--autopilot and --sysid are for --radio nodes (a world's welcome names the autopilot)"
        )
    else:
        transport = check_air_kind(transport or "udp")
        air = air or ("127.0.0.1", 14550)
    key = load_swarm_key(key_file)
    opened: list[Any] = []
    try:
        if radio is None:
            air_transport = node_air_transport(transport, robot_id, air)
            opened.append(air_transport)
            try:
                welcome = register(air_transport, robot_id, timeout_s=register_timeout_s)
            except TimeoutError as exc:
                raise SwarmlinkError(
                    f"{exc} (is 'swarmlink world --transport {transport}' running with its "
                    f"air at {air[0]}:{air[1]}?)"
                ) from None
            ap = Autopilot((air[0], welcome.mavlink_port), welcome.sysid)
            opened.append(ap)
            link = PacketLink(AirFilter(air_transport), key, robot_id)
        else:
            air_transport = None
            if sysid is None:
                sysid = fc.sysid_for_index(ids.index(robot_id))
            ap = Autopilot(autopilot, sysid, bind_host=_bind_host_for(autopilot[0]))
            opened.append(ap)
            radio_link = radio_transport(radio)
            opened.append(radio_link)
            link = PacketLink(radio_link, key, robot_id)
        control = None
        if ground is not None or control_port:
            control = PacketLink(
                UdpTransport(port=control_port, peers=[ground] if ground else []),
                key,
                robot_id,
                check_sender=False,
            )
            opened.append(control)
        return Node(
            scenario,
            robot_id,
            link,
            ap,
            out_dir=out,
            autostart=autostart,
            control_link=control,
            air_transport=air_transport,
        )
    except BaseException:
        for thing in reversed(opened):
            thing.close()
        raise


def _bind_host_for(host: str) -> str:
    """Where a socket talking to ``host`` binds: loopback for a local host, else any."""
    try:
        address = socket.gethostbyname(host)
    except OSError as exc:
        raise SwarmlinkError(f"--autopilot host {host!r}: cannot resolve it ({exc})") from None
    return "127.0.0.1" if ipaddress.ip_address(address).is_loopback else "0.0.0.0"


def node_main(
    scenario: Scenario, *, duration_s: float, loop_phase_s: float | None = None, **options: Any
) -> dict[str, Any]:
    """One robot process: :func:`build_node` with ``options``, run for ``duration_s``
    (or until SIGTERM) at ``loop_phase_s`` (:meth:`Node.run`); its summary (``node.json``)."""
    return build_node(scenario, **options).run(duration_s, loop_phase_s=loop_phase_s)


def loop_phase_for(index: int, count: int, period_s: float) -> float:
    """Node ``index`` of ``count`` on one host: loop phases evenly spread over the
    period (s), so the nodes' wake-ups interleave instead of queueing for the cores."""
    return period_s * index / count if count > 1 else 0.0


# ------------------------------------------------------------------------------ fleet


@dataclass
class FleetResult:
    out_dir: Path
    summary: dict[str, Any]
    nodes: dict[int, dict[str, Any]] = field(default_factory=dict)
    #: Each node's loop start times (system monotonic clock, s).
    ticks_s: dict[int, list[float]] = field(default_factory=dict)
    #: Each node's ``[monotonic receipt time, latency]`` per received packet (s).
    latency_samples: dict[int, list[list[float]]] = field(default_factory=dict)
    #: Each node's process CPU time (s) at each of ``ticks_s`` (a restarted node's
    #: second process starts again from ~0).
    tick_cpu_s: dict[int, list[float]] = field(default_factory=dict)


#: How a fleet starts its node processes: ``"fork"`` from one zygote that loaded the
#: robot program once (:mod:`swarmlink.fleet.zygote`, Linux), ``"spawn"`` a fresh
#: interpreter each, ``"auto"`` fork where it is available.
NODE_STARTS = ("auto", "fork", "spawn")


def check_node_start(node_start: str) -> str:
    """``"fork"`` or ``"spawn"`` for a ``node_start`` of :data:`NODE_STARTS`."""
    if node_start not in NODE_STARTS:
        raise SwarmlinkError(f"node start {node_start!r}: one of {', '.join(NODE_STARTS)}")
    if node_start == "auto":
        return "fork" if zygote_available() else "spawn"
    if node_start == "fork" and not zygote_available():
        raise SwarmlinkError("node start 'fork' needs Linux (os.fork); use 'spawn'")
    return node_start


#: Node processes run this much nicer than the world: the world stands in for physics
#: and the air, which no robot's load slows down on a real field.
NODE_NICENESS = 10


def _spawn(args: list[str], env: dict[str, str], log: Path, niceness: int = 0) -> subprocess.Popen:
    """Start ``python -m swarmlink.fleet.launch ARGS`` with its output in ``log``.

    Each process gets its own process group (signals to the terminal's foreground group,
    e.g. Ctrl-C, do not reach it; the fleet stops it) but stays in the launcher's
    session. A session of its own would put it in its own scheduler autogroup on Linux
    (``/proc/sys/kernel/sched_autogroup_enabled``), which shares the CPU between
    autogroups before nice values count: 50 "nice" nodes then took 50/51 of the cores
    from the world (its physics and air loop fell seconds behind in a 50-node flight).
    ``niceness``: the child lowers its own priority that much as it starts (``--nice``).
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as handle:  # the child keeps its own copy of the descriptor
        profile = []
        if env.get("SWARMLINK_PROFILE_DIR"):
            # A developers' hook (SWARMLINK_PROFILE_DIR=DIR, e.g. around benchmarks/fleet.py):
            # every process runs under cProfile.
            out = Path(env["SWARMLINK_PROFILE_DIR"]) / f"{log.stem}.prof"
            profile = ["-m", "cProfile", "-o", str(out)]
        nice = ["--nice", str(niceness)] if niceness else []
        # The child ends with this process (SIGTERM when it dies, even by SIGKILL; in
        # fact when the thread that spawned it ends: a fleet spawns from its main thread).
        parent = ["--with-parent", str(os.getpid())]
        return subprocess.Popen(
            [sys.executable, *profile, "-m", "swarmlink.fleet.launch", *args, *nice, *parent],
            env=env,
            stdout=handle,
            stderr=subprocess.STDOUT,
            process_group=0,
        )


class FleetProcesses:
    """The world and node processes of a fleet, which tests may kill and restart."""

    def __init__(
        self,
        scenario_path: Path,
        scenario: Scenario,
        out: Path,
        env: dict[str, str],
        ground_port: int,
        autostart: bool = True,
        transport: str = "udp",
        node_start: str = "auto",
    ) -> None:
        self.scenario_path = scenario_path
        self.node_start = check_node_start(node_start)
        self.scenario = scenario
        self.out = out
        self.env = env
        self.transport = check_air_kind(transport)
        self.ids = [int(r) for r in scenario.robot_ids]
        # Every port a process is told to bind comes from one block outside the OS's
        # ephemeral range, so no socket bound to port 0 (the nodes' own, the ground's)
        # can take one of them between now and the bind. The air port is also free for
        # TCP (the world's Zenoh session listens on it).
        n = len(self.ids)
        base = reserve_port_block(2 * n + 1, tcp_first=transport == "zenoh")
        self.air_port = base
        control = list(range(base + 1, base + 1 + n))
        self.mav_base = base + 1 + n
        self.control_ports = dict(zip(self.ids, control, strict=True))
        self.ground_port = ground_port
        self.autostart = autostart
        self.world: subprocess.Popen | None = None
        self.nodes: dict[int, subprocess.Popen | ForkedProcess] = {}
        self.restarts: dict[int, int] = {}
        self.zygote: NodeZygote | None = None

    def start_world(self) -> None:
        self.world = _spawn(
            [
                "world",
                str(self.scenario_path),
                "--air-port",
                str(self.air_port),
                "--mavlink-base-port",
                str(self.mav_base),
                "--out",
                str(self.out / "world"),
                "--transport",
                self.transport,
            ],
            self.env,
            self.out / "logs" / "world.log",
        )

    def start_node(self, robot_id: int) -> None:
        n = self.restarts.get(robot_id, 0)
        suffix = "" if n == 0 else f"-{n}"
        args = [
            "node",
            str(self.scenario_path),
            "--id",
            str(robot_id),
            "--air",
            f"127.0.0.1:{self.air_port}",
            "--out",
            str(self.out / "nodes" / f"{robot_id}{suffix}"),
            "--control-port",
            str(self.control_ports[robot_id]),
            "--ground",
            f"127.0.0.1:{self.ground_port}",
            "--duration",
            "1e6",
            "--transport",
            self.transport,
            "--loop-phase",
            repr(
                loop_phase_for(
                    self.ids.index(robot_id), len(self.ids), 1.0 / self.scenario.loop_rate_hz
                )
            ),
        ]
        if not self.autostart:
            args.append("--no-autostart")
        log = self.out / "logs" / f"node-{robot_id}{suffix}.log"
        if self.node_start == "spawn" or self.env.get("SWARMLINK_PROFILE_DIR"):
            self.nodes[robot_id] = _spawn(args, self.env, log, NODE_NICENESS)
            return
        try:
            if self.zygote is None:
                self.zygote = NodeZygote(
                    self.scenario_path, self.env, self.out / "logs" / "zygote.log"
                )
            self.nodes[robot_id] = self.zygote.fork([*args, "--nice", str(NODE_NICENESS)], log)
        except (OSError, RuntimeError) as exc:  # TimeoutError is an OSError
            raise SwarmlinkError(f"fleet: node {robot_id}: {exc}") from None

    def kill_node(self, robot_id: int) -> None:
        """SIGKILL: the process dies without writing anything more."""
        self.nodes[robot_id].kill()
        self.nodes[robot_id].wait()
        self.restarts[robot_id] = self.restarts.get(robot_id, 0) + 1

    def kill_world(self) -> None:
        if self.world is not None:
            self.world.kill()
            self.world.wait()

    def check_alive(self) -> None:
        """SwarmlinkError naming a process that exited on its own, with its last line."""
        named = {f"node {rid}": p for rid, p in self.nodes.items()}
        if self.world is not None:
            named["world"] = self.world
        if self.zygote is not None and not self.zygote.alive():
            raise SwarmlinkError(f"fleet: the node zygote exited; see {self.zygote.log}")
        for name, proc in named.items():
            code = proc.poll()
            if code is not None and code != 0:
                log = (
                    self.out
                    / "logs"
                    / ("world.log" if name == "world" else f"{name.replace(' ', '-')}.log")
                )
                lines = (
                    log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
                )
                last = lines[-1] if lines else "(no output)"
                raise SwarmlinkError(f"fleet: {name} exited with status {code}: {last}")

    def stop(self, grace_s: float = 15.0) -> None:
        procs = [p for p in self.nodes.values() if p.poll() is None]
        for p in procs:
            p.send_signal(signal.SIGTERM)
        _wait_all(procs, grace_s)
        if self.world is not None and self.world.poll() is None:
            self.world.send_signal(signal.SIGTERM)
            _wait_all([self.world], grace_s)
        if self.zygote is not None:
            self.zygote.close(grace_s)


def ephemeral_port_range() -> tuple[int, int]:
    """The ports the OS hands to sockets bound to port 0 (Linux: its sysctl; else IANA's)."""
    try:
        low, high = (
            int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        )
    except (OSError, ValueError):
        low, high = 49152, 65535
    return low, high


def reserve_port_block(count: int, *, tcp_first: bool = False, host: str = "127.0.0.1") -> int:
    """First port of ``count`` consecutive UDP ports free now and outside the ephemeral
    range (``tcp_first``: the first one also free for TCP).

    A port found by binding port 0 is ephemeral: released, it can be handed to another
    socket bound to port 0 before its process binds it (seen at 20 nodes: a node's
    control port taken). The block is drawn at random outside the ephemeral range.
    """
    import random

    low, high = ephemeral_port_range()
    spans = [(10_000, low - count), (high + 1, 65_535 - count)]
    spans = [(a, b) for a, b in spans if b > a]
    if not spans:
        raise SwarmlinkError(f"no room for {count} ports outside the ephemeral range {low}-{high}")
    pick = random.SystemRandom()
    for _ in range(100):
        a, b = pick.choice(spans)
        base = pick.randrange(a, b)
        socks = []
        try:
            if tcp_first:
                t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(t)
                t.bind((host, base))
            for k in range(count):
                u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(u)
                u.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise SwarmlinkError(f"no block of {count} free UDP ports on {host}")


def _wait_all(procs: list[subprocess.Popen | ForkedProcess], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


#: Thread-pool sizes of the BLAS/OpenMP runtimes numpy and scipy may load.
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def fleet_key_env(tmp: Path) -> dict[str, str]:
    """Environment with a fresh swarm key in a private file under ``tmp``."""
    from swarmlink.transport import SwarmKey

    key_path = tmp / "swarm.key"
    SwarmKey.generate().save(key_path)
    env = dict(os.environ)
    env.pop("SWARMLINK_SWARM_KEY", None)
    env["SWARMLINK_SWARM_KEY_FILE"] = str(key_path)
    for var in BLAS_THREAD_VARS:
        # One BLAS thread per process unless the user says otherwise: a robot program is
        # single-threaded, and N processes each waking a BLAS thread pool for a small
        # eigendecomposition oversubscribe the cores (measured: a 48-node eigh took
        # 5 ms instead of 0.6 ms on 2 loaded cores).
        env.setdefault(var, "1")
    return env


def node_json_paths(nodes_dir: Path, robot_id: int) -> list[Path]:
    """``node.json`` of each run of robot ``robot_id``: ``<id>/`` then its restarts
    ``<id>-1/``, ``<id>-2/``, … (not robot 1's neighbours 10…19)."""
    found = []
    for path in nodes_dir.glob(f"{robot_id}*/node.json"):
        name = path.parent.name
        restart = name[len(str(robot_id)) + 1 :]
        if name == str(robot_id):
            found.append((0, path))
        elif name.startswith(f"{robot_id}-") and restart.isdigit():
            found.append((int(restart), path))
    return [path for _, path in sorted(found)]


def assemble_run_directory(out: Path, scenario: Scenario, summary: dict[str, Any]) -> None:
    """Truth and links from the world, field logs and radio rows from the nodes."""
    from swarmlink.logs.rundir import RADIO_SCHEMA, write_summary

    world = out / "world"
    for name in ("truth.parquet", "links.parquet"):
        if (world / name).is_file():
            shutil.copyfile(world / name, out / name)
    field_dir = out / "field"
    radio_parts = []
    for node_dir in sorted((out / "nodes").glob("*")):
        robot = int(node_dir.name.split("-")[0])
        for log in sorted((node_dir / "field").glob("*")):
            field_dir.mkdir(exist_ok=True)
            target = field_dir / log.name
            if target.exists():  # a restarted node continues the same robot's log
                with open(target, "ab") as dst:
                    dst.write(log.read_bytes())
            else:
                shutil.copyfile(log, target)
        radio = node_dir / "radio.parquet"
        if radio.is_file():
            try:
                table = pq.read_table(radio)
            except (OSError, pa.ArrowInvalid):
                # A node killed with SIGKILL leaves its last Parquet file unfinished.
                summary.setdefault("unreadable_node_logs", []).append(str(radio.relative_to(out)))
                continue
            mask = pa.compute.equal(table["robot"], robot)
            radio_parts.append(table.filter(mask))
    if radio_parts:
        pq.write_table(pa.concat_tables(radio_parts).cast(RADIO_SCHEMA), out / "radio.parquet")
    write_summary(out / "summary.json", summary)


def _world_cpu_cores(
    out: Path, before_s: float | None, after_s: float | None, flight_s: float
) -> float | None:
    """The world process's CPU over the flight, in cores (sampled at its ends); else
    over its whole run from its ``world.json``; None if neither is known (a world
    killed while it wrote the file leaves it unreadable: no reason to lose the run)."""
    if before_s is not None and after_s is not None and after_s >= before_s and flight_s > 0:
        return (after_s - before_s) / flight_s
    try:
        world = json.loads((out / "world" / "world.json").read_text())
        return float(world["cpu_s"]) / float(world["wall_s"]) if world["wall_s"] > 0 else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_fleet(
    scenario: Scenario,
    out_dir: Path,
    *,
    duration_s: float | None = None,
    takeoff_timeout_s: float = 60.0,
    progress: bool = True,
    live: bool = False,
    on_airborne=None,
    transport: str = "udp",
    node_start: str = "auto",
) -> FleetResult:
    """World + nodes + ground for ``duration_s`` (default the scenario's) of flight;
    ``transport``: the air between nodes and world, ``"udp"`` or ``"zenoh"``;
    ``node_start``: how node processes start (:data:`NODE_STARTS`; on Linux they fork
    from one zygote by default, :mod:`swarmlink.fleet.zygote`)."""
    from swarmlink.fleet.ground import GroundStation

    check_air_kind(transport)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = out / "scenario.toml"
    scenario_path.write_text(scenario_to_toml(scenario), encoding="utf-8")
    flight_s = scenario.duration_s if duration_s is None else duration_s
    start = time.monotonic()
    flight_start = flight_end = None
    host_before = host_after = world_cpu_before = world_cpu_after = None
    with tempfile.TemporaryDirectory(prefix="swarmlink-key-") as tmp:
        env = fleet_key_env(Path(tmp))
        ground = GroundStation.for_fleet(env["SWARMLINK_SWARM_KEY_FILE"])
        procs = FleetProcesses(
            scenario_path,
            scenario,
            out,
            env,
            ground.port,
            transport=transport,
            node_start=node_start,
        )
        ground.set_nodes(procs.control_ports)
        try:
            procs.start_world()
            for robot_id in procs.ids:
                procs.start_node(robot_id)
            airborne_at = ground.wait_until(
                lambda s: all(v.get("in_air") for v in s.values()) and len(s) == len(procs.ids),
                takeoff_timeout_s,
                abort=procs.check_alive,
            )
            if airborne_at is None:
                silent = [r for r in procs.ids if r not in ground.status]
                grounded = [r for r, v in ground.status.items() if not v.get("in_air")]
                raise SwarmlinkError(
                    f"fleet: not every vehicle was airborne after {takeoff_timeout_s:g} s: "
                    f"{len(silent)} never reported ({silent[:8]}), {len(grounded)} on the "
                    f"ground ({grounded[:8]}); logs in {out / 'logs'}"
                )
            if on_airborne is not None:
                on_airborne(procs, ground)
            world_pid = procs.world.pid if procs.world is not None else None
            world_cpu_before = timing.process_cpu_s(world_pid) if world_pid else None
            host_before = timing.cpu_times()
            flight_start = time.monotonic()
            ground.watch(flight_s, live=live)
            flight_end = time.monotonic()
            host_after = timing.cpu_times()
            # The same world process at both ends (a restarted one has another pid).
            if procs.world is not None and procs.world.pid == world_pid:
                world_cpu_after = timing.process_cpu_s(world_pid)
            ground.send("land")
            ground.wait_until(lambda s: not any(v.get("in_air") for v in s.values()), 30.0)
        finally:
            procs.stop()
            ground.close()
    nodes, ticks, latency, tick_cpu = {}, {}, {}, {}
    for robot_id in procs.ids:
        for path in node_json_paths(out / "nodes", robot_id):
            doc = json.loads(path.read_text())
            ticks.setdefault(robot_id, []).extend(doc.pop("ticks_monotonic_s", []))
            tick_cpu.setdefault(robot_id, []).extend(doc.pop("ticks_cpu_s", []))
            latency.setdefault(robot_id, []).extend(doc.pop("latency_samples", []))
            nodes.setdefault(robot_id, doc)
    flight_timing = timing.flight_timing(
        ticks,
        tick_cpu,
        (flight_start, flight_end),
        1.0 / scenario.loop_rate_hz,
        host_before=host_before,
        host_after=host_after,
        world_cpu_cores=_world_cpu_cores(
            out, world_cpu_before, world_cpu_after, flight_end - flight_start
        ),
    )
    summary = {
        "scenario": scenario.name,
        "kind": "fleet",
        "robots": len(procs.ids),
        "transport": transport,
        "flight_s": flight_s,
        "wall_s": time.monotonic() - start,
        "robot_ids": procs.ids,
        "flight_window_monotonic_s": [flight_start, flight_end],
        "nodes": nodes,
        "ground": ground.summary(),
        # Loop timing over the flight and the host's cores meanwhile (fleet.timing).
        "timing": flight_timing.as_dict(),
    }
    assemble_run_directory(out, scenario, summary)
    return FleetResult(out, summary, nodes, ticks, latency, tick_cpu)


# ------------------------------------------------------------------------- entry point


def main(argv: list[str] | None = None) -> int:
    """``python -m swarmlink.fleet.launch world|node …`` (what a fleet spawns)."""
    import argparse

    parser = argparse.ArgumentParser(prog="swarmlink.fleet.launch")
    sub = parser.add_subparsers(dest="what", required=True)
    w = sub.add_parser("world")
    w.add_argument("scenario")
    w.add_argument("--air-port", type=int, default=14550)
    w.add_argument("--mavlink-base-port", type=int, default=14600)
    w.add_argument("--out", type=Path)
    w.add_argument("--duration", type=float)
    w.add_argument("--transport", choices=AIR_KINDS, default="udp")
    n = sub.add_parser("node")
    n.add_argument("scenario")
    n.add_argument("--id", type=int, required=True)
    n.add_argument("--air", default="127.0.0.1:14550")
    n.add_argument("--out", type=Path)
    n.add_argument("--duration", type=float, default=1e6)
    n.add_argument("--control-port", type=int, default=0)
    n.add_argument("--ground")
    n.add_argument("--no-autostart", action="store_true")
    n.add_argument("--transport", choices=AIR_KINDS, default="udp")
    n.add_argument("--loop-phase", type=float, help="loop phase on the host's clock (s)")
    for sub_parser in (w, n):
        sub_parser.add_argument("--nice", type=int, default=0, help="lower the priority this much")
        sub_parser.add_argument(
            "--with-parent", type=int, help="SIGTERM this process when that pid (its parent) dies"
        )
    z = sub.add_parser("zygote")  # forks the nodes of a fleet (swarmlink.fleet.zygote)
    z.add_argument("scenario")
    args = parser.parse_args(argv)
    if args.what == "zygote":
        from swarmlink.fleet.zygote import zygote_main

        return zygote_main(args.scenario)
    if args.with_parent:
        from swarmlink.fleet.zygote import term_with_parent

        term_with_parent(args.with_parent)
    if args.nice:
        os.nice(args.nice)
    sc = load_scenario(args.scenario)
    if args.what == "world":
        world_main(
            sc,
            air_port=args.air_port,
            mavlink_base_port=args.mavlink_base_port,
            out=args.out,
            duration_s=args.duration,
            transport=args.transport,
        )
    else:
        node_main(
            sc,
            robot_id=args.id,
            air=_address(args.air),
            out=args.out,
            duration_s=args.duration,
            control_port=args.control_port,
            ground=_address(args.ground) if args.ground else None,
            autostart=not args.no_autostart,
            transport=args.transport,
            loop_phase_s=args.loop_phase,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
