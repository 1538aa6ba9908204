"""Robot processes at 10 Hz: loop timing, node → node latency and CPU per node.

For each fleet size N: ``swarmlink fleet`` of ``ghedini-2017`` with N robots (a fresh
connected uniform layout, the arena scaled to keep Ghedini's density), its flooded-state
λ2 estimator and the law, over UDP on loopback with signed MAVLink 2 frames — a world
process, N node processes and the ground station, all on this machine. Measured over
the flight window only (every vehicle airborne, ``--flight`` seconds):

* loop period deviation |T − 100 ms| / 100 ms: median and p99 over every node's loops
  (the field's Buzz loop deviated ≤ 1 %);
* late loops: loop periods longer than 1.5 nominal periods (a late loop starts at once and
  skips the ticks it missed, as Buzz does);
* packet latency node → node: receipt time − signing time (wall clock), median and p99
  over every packet received in the flight window.
  It includes the radio model's own delay (the world forwards a frame at its modelled
  delivery time: airtime of the frame, ~20–60 ms here) and the world's 50 Hz physics
  step, so it is an upper bound on the transport's share;
* CPU per node: process CPU time / wall time over the flight window, mean over nodes
  (from the CPU time each node samples at every loop start; ``cpu_per_node_run`` is
  over each node's whole run, its first steps included); CPU of the world process
  (physics and air for every vehicle) over the flight window (sampled from
  ``/proc/PID/stat`` at its ends; before 2026-12-24's last round: over its whole run);
* start-up: from launch until every vehicle was airborne;
* loop phases: wall ms per loop receiving (verify + decode), in the engine step, and
  in the rest (autopilot, ground link, logs): the median over nodes of each node's median;
* node memory: the proportional set size of all node processes together (and of the
  zygote they forked from) once every vehicle is airborne (a page shared by k processes
  counts 1/k to each);
* host steal: the share of this VM's CPU time that the hypervisor gave to others over
  the run (``steal`` in ``/proc/stat``; None off Linux). On a shared host it swings
  from ~0 to 30 % between hours, and loop timings mean nothing without it;
* host busy: the share of the fleet's cores (its affinity mask, also ``cores``) that was
  busy over the flight window (stolen time included; at least the fleet's own exact
  share, since ``/proc/stat`` is tick-sampled), and the fleet's one-line timing verdict
  — the same :mod:`swarmlink.fleet.timing` numbers ``swarmlink fleet`` prints and
  writes to ``summary.json`` (``timing``).

``SWARMLINK_PROFILE_DIR=DIR`` runs every process under cProfile (``DIR/node-<id>.prof``,
``DIR/world.prof``).

Usage: ``python benchmarks/fleet.py [--sizes 10 20 50] [--flight 20] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from swarmlink.fleet.launch import NODE_STARTS, run_fleet
from swarmlink.fleet.timing import cpu_times, node_cpu_fractions, steal_fraction
from swarmlink.sim.scenario import load_scenario

GHEDINI_AREA_PER_ROBOT_M2 = 50.0 * 50.0 / 20


def scenario_for(n: int, flight_s: float):
    side = math.sqrt(GHEDINI_AREA_PER_ROBOT_M2 * n)
    return load_scenario(
        "ghedini-2017",
        [
            f"robots.count={n}",
            "robots.init='uniform'",
            "robots.require_connected=true",
            f"robots.arena_m=[{side:.1f}, {side:.1f}]",
            "robots.altitude_m=3.0",
            f"duration_s={flight_s}",
        ],
    )


def pss_mb(pid: int) -> float | None:
    """Proportional set size of a process (MB: pages it shares count 1/sharers each),
    from ``/proc/PID/smaps_rollup``; None where unavailable."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def measure(n: int, flight_s: float, node_start: str = "auto") -> dict:
    sc = scenario_for(n, flight_s)
    memory: dict[str, float | None] = {}

    def at_take_off(procs, ground) -> None:
        pids = [p.pid for p in procs.nodes.values()]
        if procs.zygote is not None:  # forked nodes: the zygote's share is theirs too
            pids.append(procs.zygote.proc.pid)
        pss = [pss_mb(pid) for pid in pids]
        memory["nodes_pss_mb"] = sum(pss) if None not in pss else None

    with tempfile.TemporaryDirectory() as tmp:
        cpu_before = cpu_times()
        start = time.monotonic()
        result = run_fleet(
            sc,
            Path(tmp) / "fleet",
            duration_s=flight_s,
            takeoff_timeout_s=300.0,
            node_start=node_start,
            on_airborne=at_take_off,
        )
        wall = time.monotonic() - start
        steal = steal_fraction(cpu_before, cpu_times())
        lo, hi = result.summary["flight_window_monotonic_s"]
        t = result.summary["timing"]  # fleet.timing: the same numbers the CLI reports
        nodes = result.nodes.values()
        samples = [
            np.asarray(v, dtype=float).reshape(-1, 2) for v in result.latency_samples.values()
        ]
        lat = np.concatenate(samples) if samples else np.zeros((0, 2))
        lat = lat[(lat[:, 0] >= lo) & (lat[:, 0] <= hi), 1]
        cpu_run = [v["cpu_fraction"] for v in nodes if v["cpu_fraction"] is not None]
        cpu = node_cpu_fractions(result.ticks_s, result.tick_cpu_s, lo, hi)
        phases = {
            k: [v["loop_phase_median_ms"][k] for v in nodes if v["loop_phase_median_ms"][k]]
            for k in ("receive", "engine", "other")
        }
        received = sum(v["packets_received"] for v in nodes)
        return {
            "nodes": n,
            "node_start": node_start,
            "flight_s": flight_s,
            "loops_measured": t["loops"],
            "loop_deviation_median": t["deviation_median"],
            "loop_deviation_p99": t["deviation_p99"],
            "late_loops": t["late_loops"],
            "latency_median_ms": 1e3 * float(np.median(lat)) if lat.size else None,
            "latency_p99_ms": 1e3 * float(np.quantile(lat, 0.99)) if lat.size else None,
            # Over the flight window; cpu_per_node_run over each node's whole run.
            "cpu_per_node": float(np.mean(cpu)) if cpu else None,
            "cpu_per_node_run": float(np.mean(cpu_run)) if cpu_run else None,
            # The world process (physics + air for every vehicle), over the flight.
            "cpu_world": t["world_cpu_cores"],
            # Median over nodes of each node's median loop phase (wall ms).
            "loop_phase_ms": {k: float(np.median(v)) if v else None for k, v in phases.items()},
            "packets_received": received,
            "startup_s": wall - flight_s,
            # All node processes together once airborne (shared pages split between them).
            "nodes_memory_mb": memory.get("nodes_pss_mb"),
            "wall_s": wall,
            "cores": t["cores"],
            "host_steal": steal,
            # The host's cores over the flight window (stolen time counts as busy).
            "host_busy_flight": t["host_busy"],
            "timing_verdict": t["verdict"],
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 50])
    parser.add_argument("--flight", type=float, default=20.0, help="flight window, s")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--node-start",
        nargs="+",
        choices=NODE_STARTS,
        default=["auto"],
        help="how the fleet starts its nodes; several: each size with each, in turn",
    )
    args = parser.parse_args(argv)
    rows = []
    for n in args.sizes:
        for start in args.node_start:
            try:
                rows.append(measure(n, args.flight, start))
            except Exception as exc:  # e.g. the vehicles never all airborne: report it
                rows.append(
                    {"nodes": n, "node_start": start, "flight_s": args.flight, "error": str(exc)}
                )
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(
        f"{'nodes':>5} {'start':>5} {'dev med':>8} {'dev p99':>8} {'late':>5} {'lat med':>8} "
        f"{'lat p99':>8} {'CPU/node':>8} {'CPU wld':>7} {'steal':>6} {'busy':>5} {'start s':>7} "
        f"{'mem MB':>6}  "
        "loop ms: receive/engine/other"
    )
    for r in rows:
        if "error" in r:
            print(f"{r['nodes']:>5} {r['node_start']:>5} failed: {r['error']}")
            continue
        print(
            f"{r['nodes']:>5} {r['node_start']:>5} "
            f"{r['loop_deviation_median']:>8.2%} {r['loop_deviation_p99']:>8.2%} "
            f"{r['late_loops']:>5} {r['latency_median_ms']:>6.1f}ms {r['latency_p99_ms']:>6.1f}ms "
            f"{r['cpu_per_node']:>8.1%} "
            + (f"{r['cpu_world']:>7.1%}" if r["cpu_world"] is not None else f"{'-':>7}")
            + (f" {r['host_steal']:>6.1%}" if r["host_steal"] is not None else f" {'-':>6}")
            + (
                f" {r['host_busy_flight']:>5.0%}"
                if r["host_busy_flight"] is not None
                else f" {'-':>5}"
            )
            + f" {r['startup_s']:>7.1f} "
            + (f"{r['nodes_memory_mb']:>6.0f}  " if r["nodes_memory_mb"] else f"{'-':>6}  ")
            + "/".join(f"{v:.2f}" if v else "-" for v in r["loop_phase_ms"].values())
        )
    for r in rows:
        if "timing_verdict" in r:
            print(f"{r['nodes']} nodes: {r['timing_verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
