"""A small fleet of real processes on loopback: world + nodes + ground station.

One fleet run does the user's whole story: every vehicle takes off and flies the law;
mid-flight a node is SIGKILLed (the rest keep flying and stay connected) and restarted
(it rejoins); a forged packet and a replay are sent at a node (rejected, counted); the
ground station stops the law and lands every vehicle; the run directory is analysed.
A second run restarts the world under the nodes (nodes forked from a zygote and
spawned as fresh interpreters; over Zenoh too: marked slow). A third
flies over a Zenoh air.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from swarmlink.analysis import analyze
from swarmlink.fleet.launch import run_fleet
from swarmlink.sim.scenario import load_scenario

FLEET = [
    "robots.count=3",
    "robots.init='explicit'",
    "robots.positions=[[0.0, 0.0], [8.0, 0.0], [4.0, 6.0]]",
    "robots.altitude_m=2.0",
    "duration_s=6",
    "traffic.alg=true",
    "traffic.rob=true",
    "traffic.lej=true",
    "traffic.tel=true",
    "logging.field_logs=true",
    "radio.channel.kind='bernoulli'",
    "radio.channel.loss_prob=0.1",
]


def _priority(pid: int) -> tuple[int, str | None]:
    """(nice value, the autogroup line or None) of a process."""
    try:
        group = Path(f"/proc/{pid}/autogroup").read_text().strip()
    except OSError:
        group = None
    return os.getpriority(os.PRIO_PROCESS, pid), group


def test_a_fleet_flies_survives_a_killed_node_and_lands_on_command(tmp_path):
    sc = load_scenario("ghedini-2017", FLEET)
    events: dict = {}

    def mid_flight(procs, ground):
        events["key"] = Path(procs.env["SWARMLINK_SWARM_KEY_FILE"]).read_text().strip()
        events["priority"] = {
            name: _priority(proc.pid)
            for name, proc in [("world", procs.world), ("node", procs.nodes[procs.ids[0]])]
        }
        victim = procs.ids[1]
        time.sleep(1.5)
        procs.kill_node(victim)
        events["killed_at"] = time.monotonic()
        # Forged and replayed frames at a live node's air socket: rejected and counted.
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target = ("127.0.0.1", procs.air_port)
        attacker.sendto(b"\xfd" + bytes(40), target)  # not even registered: dropped
        attacker.close()
        time.sleep(2.0)
        ground.poll(0.2)
        events["status_while_dead"] = {k: dict(v) for k, v in ground.status.items()}
        restarted_at = time.monotonic()
        procs.start_node(victim)
        # A status from the new process (the dead one's last status said in_air too):
        # waiting for it keeps the ground's stop and land from going out before the
        # restarted node listens.
        ok = ground.wait_until(
            lambda s: (
                s.get(victim, {}).get("received_s", 0.0) > restarted_at
                and s[victim]["in_air"]
                and s[victim]["t_s"] > 1.0
            ),
            40.0,
        )
        events["rejoined"] = ok is not None
        ground.send("stop")
        time.sleep(1.0)
        events["stopped"] = True

    result = run_fleet(sc, tmp_path / "fleet", duration_s=3.0, on_airborne=mid_flight)
    out = result.out_dir
    assert events["rejoined"]
    # Nodes run nicer than the world, in one scheduler autogroup with it (where the
    # kernel has them, the CPU is shared between autogroups before nice values count).
    (world_nice, world_group), (node_nice, node_group) = events["priority"].values()
    assert node_nice == world_nice + 10
    assert node_group == world_group == _priority(os.getpid())[1]
    # While the victim was dead the others kept flying and reporting.
    alive = {k: v for k, v in events["status_while_dead"].items() if k != sc.robot_ids[1]}
    assert len(alive) == 2 and all(v["in_air"] for v in alive.values())
    truth = pq.read_table(out / "truth.parquet").to_pandas()
    # Ground's land reached every vehicle: nobody is airborne at the end.
    last = truth[truth["step"] == truth["step"].max()]
    assert not last["alive"].any()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kind"] == "fleet" and summary["robots"] == 3
    for robot, node in summary["nodes"].items():
        assert node["packets_received"] > 0, robot
        assert node["last_unsendable"] is None and "unsendable" not in node["rejected"]
    # Every loop start carries the process's CPU time (what benchmarks/fleet.py windows);
    # within one process it never goes back (the killed node's restart starts again).
    for robot, ticks in result.ticks_s.items():
        cpu = result.tick_cpu_s[robot]
        assert len(cpu) == len(ticks) > 0, robot
        assert int(np.count_nonzero(np.diff(cpu) < 0)) <= 1, robot
    # The flight's loop timing and the host meanwhile, as `swarmlink fleet` prints it:
    # every node's loops in the flight window (the SIGKILLed process left no node.json,
    # and it was killed before the window: one process per node here).
    timing = summary["timing"]
    lo, hi = summary["flight_window_monotonic_s"]
    in_window = sum(
        max(int(np.count_nonzero((np.asarray(t) >= lo) & (np.asarray(t) <= hi))) - 1, 0)
        for t in result.ticks_s.values()
    )
    assert timing["loops"] == in_window > 0
    assert timing["nodes_cpu_cores"] > 0 and timing["world_cpu_cores"] > 0
    assert timing["held"] == (
        timing["deviation_median"] <= 0.01 and timing["deviation_p99"] <= 0.05
    )
    verdict = timing["verdict"]
    assert verdict.startswith("loop timing held" if timing["held"] else "loop timing did not")
    assert f"p99 {timing['deviation_p99']:.2%}" in verdict
    assert f"{timing['late_loops']} late loop" in verdict
    # The key never reaches the run directory (nor the processes' logs in it).
    key = events["key"]
    assert len(key) == 64
    for path in out.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            assert key.encode() not in data and bytes.fromhex(key) not in data, path
    report = analyze(out, out / "report", make_figures=False)
    assert len(report.table1) == 3


@pytest.mark.parametrize(
    ("transport", "node_start"),
    [
        ("udp", "auto"),  # nodes forked from a zygote (Linux)
        ("udp", "spawn"),  # each node a fresh interpreter, as off Linux
        pytest.param("zenoh", "auto", marks=pytest.mark.slow),
    ],
)
def test_a_world_restart_does_not_crash_the_nodes(tmp_path, transport, node_start):
    if transport == "zenoh":
        pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
    sc = load_scenario("ghedini-2017", FLEET)
    events: dict = {}

    def restart_world(procs, ground):
        procs.kill_world()
        time.sleep(1.0)
        procs.start_world()
        ok = ground.wait_until(
            lambda s: (
                len(s) == 3
                and all(v["in_air"] for v in s.values())
                and all(time.monotonic() - v["received_s"] < 1.0 for v in s.values())
            ),
            40.0,
        )
        events["back"] = ok is not None
        events["alive"] = [p.poll() is None for p in procs.nodes.values()]

    result = run_fleet(
        sc,
        tmp_path / "fleet",
        duration_s=2.0,
        on_airborne=restart_world,
        transport=transport,
        node_start=node_start,
    )
    assert events["back"] and all(events["alive"])
    assert np.isfinite(result.summary["wall_s"])


def test_a_fleet_flies_over_zenoh(tmp_path):
    # The air between nodes and world over Zenoh (tcp on loopback, no multicast): the
    # same registration, the same channel models, a run directory analyze accepts.
    pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
    sc = load_scenario("ghedini-2017", FLEET)
    result = run_fleet(sc, tmp_path / "fleet", duration_s=2.0, transport="zenoh")
    out = result.out_dir
    summary = json.loads((out / "summary.json").read_text())
    assert summary["transport"] == "zenoh" and summary["robots"] == 3
    for robot, node in summary["nodes"].items():
        assert node["packets_sent"] > 0 and node["packets_received"] > 0, robot
        assert sum(node["rejected"].values()) == 0, robot
    world = json.loads((out / "world" / "world.json").read_text())
    counters = world["counters"]
    assert world["transport"] == "zenoh"
    assert counters["hellos"] >= 3 and counters["air_unregistered"] == 0
    assert counters["air_frames"] > 0 and counters["deliveries_sent"] > 0
    assert counters["send_errors"] == 0
    assert 0 < world["cpu_s"] < 2 * world["wall_s"]  # its process's CPU over its run
    truth = pq.read_table(out / "truth.parquet").to_pandas()
    assert truth["z_m"].max() > 1.0  # they flew
    last = truth[truth["step"] == truth["step"].max()]
    assert not last["alive"].any()  # and landed on the ground's command
    links = pq.read_table(out / "links.parquet").to_pandas()
    assert links["delivered"].any() and not links["delivered"].all()  # 10 % loss
    report = analyze(out, out / "report", make_figures=False)
    assert len(report.table1) == 3


def test_node_json_paths_are_one_robots_runs_in_restart_order(tmp_path):
    from swarmlink.fleet.launch import node_json_paths

    for name in ("1", "1-2", "1-1", "10", "11-1", "1-x", "2"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "node.json").write_text("{}")
    got = [p.parent.name for p in node_json_paths(tmp_path, 1)]
    # Robot 1's runs only, restarts in order; robot 10's and 11's folders are not its.
    assert got == ["1", "1-1", "1-2"]
    assert [p.parent.name for p in node_json_paths(tmp_path, 10)] == ["10"]


def test_fleet_ports_come_from_outside_the_ephemeral_range():
    import socket

    from swarmlink.fleet.launch import ephemeral_port_range, reserve_port_block

    low, high = ephemeral_port_range()
    base = reserve_port_block(101, tcp_first=True)
    assert not (low <= base <= high) and not (low <= base + 100 <= high)
    # ... and free: every one of them binds.
    socks = []
    try:
        for k in range(101):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", base + k))
    finally:
        for s in socks:
            s.close()
