"""Engine throughput: steps/s and peak memory vs swarm size (not a test).

Law mode with the PI-consensus estimator, robustness and coverage on (gains 2, 1, 1),
5 % Bernoulli loss, the 190-byte field stack, a neighbour table rebuilt every tick: the
``large-swarm`` preset at a constant density of ~16 neighbours per robot (the arena grows
with N). Each size runs in its own process so peak RSS is that size's alone; logging is
off (``run`` with an output directory adds the Parquet writers' cost).

    python benchmarks/sim.py            # table
    python benchmarks/sim.py --json     # one JSON object per size
    python benchmarks/sim.py --sizes 10 100
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

STEPS = {10: 400, 100: 200, 1000: 60, 10000: 12}
WARMUP = 3
DENSITY_PER_M2 = 1000 / 220.0**2


def measure(n: int, steps: int, robustness_every: int = 1) -> dict:
    from swarmlink.sim.build import build_engine
    from swarmlink.sim.scenario import load_scenario

    side = math.sqrt(n / DENSITY_PER_M2)
    sc = load_scenario(
        "large-swarm",
        [
            f"robots.count={n}",
            f"robots.arena_m=[{side:.3f}, {side:.3f}]",
            "robots.require_connected=false",
            f"law.robustness_every_steps={robustness_every}",
        ],
    )
    t0 = time.perf_counter()
    engine = build_engine(sc)
    build_s = time.perf_counter() - t0
    for _ in range(WARMUP):
        engine.step()
    t0 = time.perf_counter()
    edges = 0
    for _ in range(steps):
        edges += engine.step().table.count
    wall = time.perf_counter() - t0
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "robots": n,
        "robustness_every_steps": robustness_every,
        "steps": steps,
        "steps_per_s": steps / wall,
        "ms_per_step": 1000 * wall / steps,
        "mean_table_entries_per_robot": edges / steps / n,
        "build_s": build_s,
        "peak_rss_mb": peak_kb / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--sizes", type=int, nargs="*", default=list(STEPS))
    parser.add_argument(
        "--robustness-every",
        type=int,
        nargs="*",
        default=[1, 5],
        help="u_r evaluated every n-th step (held in between); one row per value",
    )
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--child-every", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, STEPS.get(args.child, 20), args.child_every)))
        return
    rows = []
    for n in args.sizes:
        for every in args.robustness_every:
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(n), "--child-every", str(every)],
                check=True,
                capture_output=True,
                text=True,
            )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}")
    head = f"{'robots':>7} {'u_r every':>9} {'steps/s':>9} {'ms/step':>9} {'nbrs/robot':>11}"
    print(head + f" {'peak RSS MB':>12}")
    for r in rows:
        print(
            f"{r['robots']:>7} {r['robustness_every_steps']:>9} {r['steps_per_s']:>9.1f} "
            f"{r['ms_per_step']:>9.1f} {r['mean_table_entries_per_robot']:>11.1f} "
            f"{r['peak_rss_mb']:>12.0f}"
        )


if __name__ == "__main__":
    main()
