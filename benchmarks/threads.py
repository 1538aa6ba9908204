"""The second core (``--threads 2``): one thread against two, step by step (not a test).

The ``large-swarm`` preset as ``benchmarks/sim.py`` runs it (law mode, u_r every step,
the arena grown with N). One engine per size is built with two threads; after the
warm-up its steps rotate between three configurations, so slow and fast minutes of a
shared host fall on all three alike (between processes the host's speed drifts more
than the effect):

* ``one``: the 2-hop kernels on one thread, no pairs thread (what ``--threads 1`` runs);
* ``two``: what ``--threads 2`` runs (the 2-hop pass beside the estimator, its kernels
  split over two threads, each step's neighbour pairs found on a thread);
* ``two_no_pairs``: ``two`` without the pairs thread (what it alone saves).

The results are the same in all three (tests bind them), so rotating changes nothing the
engine computes. Rows report the median ms per step of each configuration.

    python benchmarks/threads.py                 # table
    python benchmarks/threads.py --json          # one JSON object per size
    python benchmarks/threads.py --sizes 1000 10000
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

# benchmarks/sim.py: the same swarm, warm-up and memory setting.
_spec = importlib.util.spec_from_file_location("bench_sim", Path(__file__).with_name("sim.py"))
bench_sim = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_sim)

#: Measured steps per size (a multiple of the three configurations).
STEPS = {1000: 300, 10000: 90, 100000: 36}
CONFIGS = ("one", "two", "two_no_pairs")


def measure(n: int, steps: int, warmup: int = bench_sim.WARMUP) -> dict:
    from swarmlink.sim.build import build_engine
    from swarmlink.sim.engine import PAIRS_AHEAD_MIN_ROBOTS

    bench_sim.keep_memory_as_run_does(n)
    engine = build_engine(bench_sim.large_swarm(n), threads=2)
    pairs_thread = n >= PAIRS_AHEAD_MIN_ROBOTS
    for _ in range(warmup):
        engine.step()
    times: dict[str, list[float]] = {c: [] for c in CONFIGS}
    for k in range(steps):
        config = CONFIGS[k % len(CONFIGS)]
        # The law program's thread count is read at each step (an execution setting).
        object.__setattr__(engine.law, "threads", 1 if config == "one" else 2)
        engine.pairs_ahead = pairs_thread and config == "two"
        t0 = time.perf_counter()
        engine.step()
        times[config].append(time.perf_counter() - t0)
    ms = {c: 1000 * statistics.median(v) for c, v in times.items()}
    return {
        "robots": n,
        "steps_each": steps // len(CONFIGS),
        "warmup_steps": warmup,
        "pairs_thread": pairs_thread,
        **{f"ms_per_step_{c}": ms[c] for c in CONFIGS},
        "steps_per_s_one": 1000 / ms["one"],
        "steps_per_s_two": 1000 / ms["two"],
        "speedup_two": ms["one"] / ms["two"],
        "pairs_thread_saves": 1 - ms["two"] / ms["two_no_pairs"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--sizes", type=int, nargs="*", default=list(STEPS))
    parser.add_argument("--steps", type=int, default=None, help="measured steps per size")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.steps is not None and args.steps < len(CONFIGS):
        parser.error(f"--steps must be >= {len(CONFIGS)}")
    if args.child is not None:
        steps = args.steps or STEPS.get(args.child, 60)
        print(json.dumps(measure(args.child, steps)))
        return
    rows = []
    for n in args.sizes:
        cmd = [sys.executable, __file__, "--child", str(n)]
        if args.steps is not None:
            cmd += ["--steps", str(args.steps)]
        # One process per size: each size's memory and thread pools are its own.
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return
    print(f"{'robots':>7} {'1 thread':>10} {'2 threads':>10} {'×':>6} {'pairs thread saves':>19}")
    for r in rows:
        print(
            f"{r['robots']:>7} {r['steps_per_s_one']:>10.2f} {r['steps_per_s_two']:>10.2f} "
            f"{r['speedup_two']:>6.2f} {100 * r['pairs_thread_saves']:>18.1f}%"
        )
    print("steps/s: medians of steps rotated between the configurations in one process")


if __name__ == "__main__":
    main()
