"""Engine throughput: steps/s and peak memory vs swarm size (not a test).

Law mode with the PI-consensus estimator, robustness and coverage on (gains 2, 1, 1),
5 % Bernoulli loss, the 190-byte field stack, a neighbour table rebuilt every tick: the
``large-swarm`` preset at a constant density of ~16 neighbours per robot (the arena grows
with N). Each size runs in its own process so peak RSS is that size's alone; logging is
off (``run`` with an output directory adds the Parquet writers' cost).

    python benchmarks/sim.py            # table
    python benchmarks/sim.py --json     # one JSON object per size
    python benchmarks/sim.py --sizes 10 100
    python benchmarks/sim.py --profile  # also: share of a step per phase (main thread's)
    python benchmarks/sim.py --threads 2  # 2-hop kernels on 2 threads, pairs ahead (off by default)
    python benchmarks/sim.py --warmup 3   # measure from step 4 (stores still filling)

Steps are measured after a warm-up of ``WARMUP`` steps (the 2-hop stores fill); the
warm-up's own time is in the row (``warmup_s``, build excluded). From 20 000 robots the
process keeps freed memory as ``swarmlink run`` does (``malloc_keeps_freed``; see
``swarmlink._memory``; ``SWARMLINK_MALLOC=default`` for the allocator's defaults).

The floor (issue 9): on the same positions as the measured steps, the least any engine
must do per step — cKDTree neighbour pairs within the radio range, one channel draw per
directed pair, one pass over the bytes received (every delivered pair carries a full
``payload_budget_bytes`` packet). ``ratio_to_floor`` = engine ms/step ÷ floor ms/step.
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

import numpy as np

STEPS = {10: 400, 100: 200, 1000: 60, 10000: 15, 100000: 10}
#: Steps run before the measured ones: the law's ``report_max_age_steps`` (30), so the
#: robots' 2-hop stores have filled (they grow until their first reports expire; at
#: 100 000 robots the first steps cost 2-4x a later one in fresh memory). What those
#: steps cost is reported apart, as ``warmup_s``.
WARMUP = 30
DENSITY_PER_M2 = 1000 / 220.0**2


def measure(
    n: int,
    steps: int,
    robustness_every: int = 1,
    profile: bool = False,
    threads: int = 1,
    warmup: int = WARMUP,
) -> dict:
    from swarmlink.sim.build import build_engine

    keep_freed = keep_memory_as_run_does(n)
    sc = large_swarm(n, robustness_every)
    t0 = time.perf_counter()
    engine = build_engine(sc, threads=threads)
    build_s = time.perf_counter() - t0
    for _ in range(warmup):
        engine.step()
    warmup_s = time.perf_counter() - t0 - build_s
    t0 = time.perf_counter()
    edges = 0
    positions = []
    for _ in range(steps):
        positions.append(engine.positions.copy())
        edges += engine.step().table.count
    wall = time.perf_counter() - t0
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    floor_s = floor_seconds(
        positions,
        sc.radio_range_m,
        sc.radio.channel.loss_prob,
        sc.radio.stack.payload_budget_bytes,
    )
    row_profile = phase_shares(engine, max(3, steps // 4)) if profile else None
    return {
        "robots": n,
        "robustness_every_steps": robustness_every,
        "threads": threads,
        "steps": steps,
        "steps_per_s": steps / wall,
        "ms_per_step": 1000 * wall / steps,
        "mean_table_entries_per_robot": edges / steps / n,
        "build_s": build_s,
        "warmup_steps": warmup,
        "warmup_s": warmup_s,
        "malloc_keeps_freed": keep_freed,
        "peak_rss_mb": peak_kb / 1024,
        "floor_ms_per_step": 1000 * floor_s / steps,
        "ratio_to_floor": wall / floor_s,
        **({"phases": row_profile} if row_profile is not None else {}),
    }


def large_swarm(n: int, robustness_every: int = 1):
    """The ``large-swarm`` preset with ``n`` robots at its density (the arena grown)."""
    from swarmlink.sim.scenario import load_scenario

    side = math.sqrt(n / DENSITY_PER_M2)
    return load_scenario(
        "large-swarm",
        [
            f"robots.count={n}",
            f"robots.arena_m=[{side:.3f}, {side:.3f}]",
            "robots.require_connected=false",
            f"law.robustness_every_steps={robustness_every}",
        ],
    )


def keep_memory_as_run_does(n: int) -> bool:
    """As `swarmlink run` does: a large swarm's process keeps freed memory (glibc)."""
    from swarmlink._memory import KEEP_FREED_MIN_ROBOTS, keep_freed_memory

    return keep_freed_memory() if n >= KEEP_FREED_MIN_ROBOTS else False


def floor_seconds(positions, range_m: float, loss_prob: float, packet_bytes: int) -> float:
    """Seconds for the floor's work over these per-step positions (see the docstring)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for pos in positions:
        pairs = cKDTree(pos).query_pairs(range_m, output_type="ndarray")
        receiver = np.concatenate([pairs[:, 0], pairs[:, 1]])
        delivered = rng.random(receiver.size) >= loss_prob
        received = np.zeros(int(delivered.sum()) * packet_bytes, dtype=np.uint8)
        int(received.sum())
    return time.perf_counter() - t0


#: Phases of a step, by the functions whose cumulative time they are (cProfile).
PHASES = {
    "deliveries (stack, latency)": ("_collect_deliveries",),
    "channel draws": ("_channel",),
    "neighbour table": ("receive", "entries"),
    "estimate cache": ("merge<step",),
    # decode, store and (on the steps that compute it) u_r: one kernel pass since issue 9
    "2-hop reports + u_r": ("_store_reports@law_program",),
    "estimator": ("step@estimation",),
    "u_r alone": ("_robustness@law_program",),  # only a step without 2-hop chunks
    "u_LJ": ("coverage_control",),
    "u_c": ("connectivity_control",),
    "outgoing + pack": ("_outgoing", "pack", "enqueue"),
}


def phase_shares(engine, steps: int) -> dict[str, float]:
    """Share of a step's time per phase (cProfile cumulative times; overlaps avoided).
    cProfile sees the main thread only: with ``--threads`` ≥ 2 the 2-hop pass and the
    neighbour pairs run on other threads and their phases show the main thread's wait."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        engine.step()
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(
        ct
        for (f, _, name), (_, _, _, ct, _) in stats.items()
        if name == "step" and f.endswith("sim/engine.py")
    )
    shares: dict[str, float] = {}
    for label, names in PHASES.items():
        spent = 0.0
        for (path, _, name), (_, _, _, cum, callers) in stats.items():
            for want in names:
                if "<" in want:  # time of `fn` spent when called from `caller`
                    fn, _, caller = want.partition("<")
                    if name == fn and "swarmlink" in path:
                        spent += sum(
                            c[3]
                            for (cp, _, cn), c in callers.items()
                            if cn == caller and cp.endswith("law_program.py")
                        )
                    continue
                fn, _, where = want.partition("@")
                if name != fn:
                    continue
                if where and f"/{where}" not in path:  # "step@estimation": that folder/file
                    continue
                if not where and "swarmlink" not in path:
                    continue
                spent += cum
        shares[label] = spent / total if total else float("nan")
    return shares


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
    parser.add_argument("--profile", action="store_true", help="share of a step per phase")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="threads for the law's 2-hop kernels; from 2 also a pairs thread (default 1)",
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=WARMUP,
        help=f"steps run before the measured ones (default {WARMUP}: the 2-hop stores fill)",
    )
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--child-every", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.warmup < 0:
        parser.error(f"--warmup must be >= 0, got {args.warmup}")
    if args.child:
        steps = STEPS.get(args.child, 20)
        row = measure(args.child, steps, args.child_every, args.profile, args.threads, args.warmup)
        print(json.dumps(row))
        return
    rows = []
    for n in args.sizes:
        for every in args.robustness_every:
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--child",
                    str(n),
                    "--child-every",
                    str(every),
                    *(["--profile"] if args.profile else []),
                    "--threads",
                    str(args.threads),
                    "--warmup",
                    str(args.warmup),
                ],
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
    print(
        f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"2-hop kernels on {args.threads} thread(s)"
        + (", neighbour pairs on a thread" if args.threads >= 2 else "")
    )
    head = f"{'robots':>7} {'u_r every':>9} {'steps/s':>9} {'ms/step':>9} {'nbrs/robot':>11}"
    print(head + f" {'peak RSS MB':>12} {'floor ms':>9} {'× floor':>8} {'warm-up s':>10}")
    for r in rows:
        print(
            f"{r['robots']:>7} {r['robustness_every_steps']:>9} {r['steps_per_s']:>9.1f} "
            f"{r['ms_per_step']:>9.1f} {r['mean_table_entries_per_robot']:>11.1f} "
            f"{r['peak_rss_mb']:>12.0f} {r['floor_ms_per_step']:>9.2f} "
            f"{r['ratio_to_floor']:>8.1f} {r['warmup_s']:>10.1f}"
        )
    if args.profile:
        print("\nshare of a step per phase (cProfile, cumulative):")
        labels = list(PHASES)
        print(f"{'robots':>7} {'u_r every':>9} " + " ".join(f"{lb[:12]:>12}" for lb in labels))
        for r in rows:
            shares = r["phases"]
            cells = " ".join(f"{shares[lb]:>12.0%}" for lb in labels)
            print(f"{r['robots']:>7} {r['robustness_every_steps']:>9} {cells}")


if __name__ == "__main__":
    main()
