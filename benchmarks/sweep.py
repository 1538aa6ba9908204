"""Sweep throughput: runs per second with 1 and 2 workers, and the overhead of the sweep
machinery against a bare process pool on the same runs.

The runs are a sub-sweep of the shipped failure study (20 robots, 20 s at
10 Hz, the flooded-state estimator through the 190-byte stack: ~1–2 s each), so the
figures are what a user of ``swarmlink sweep failure-study`` gets. For each worker count:

* ``bare pool``: ``ProcessPoolExecutor(spawn).map(run_point, runs)`` — pool start-up and
  the runs, nothing stored (the floor);
* ``sweep local``: :func:`swarmlink.sweep.run_sweep` with the process pool, into a fresh
  folder — expansion of the spec, the Parquet parts, the manifest, included;
* ``sweep dask``: the same with a Dask LocalCluster (its start-up included).

``overhead`` = wall / bare-pool wall − 1 at the same worker count, on the medians of
``--repeat`` interleaved repetitions. Usage::

    python benchmarks/sweep.py [--runs 24] [--workers 1 2] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

from swarmlink.sweep import load_spec, run_sweep
from swarmlink.sweep.runner import run_point
from swarmlink.sweep.spec import expand


def bare_pool(points, workers: int, spec) -> float:
    fn = partial(
        run_point,
        metrics=None,
        series=spec.series,
        sample_every_s=spec.sample_every_s,
        coverage_radius_m=spec.coverage_radius_m,
    )
    start = time.perf_counter()
    if workers == 1:
        rows = [fn(p) for p in points]
    else:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            rows = list(pool.map(fn, points))
    wall = time.perf_counter() - start
    assert all(r["status"] == "ok" for r in rows)
    return wall


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=24)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument(
        "--repeat", type=int, default=3, help="runs of each engine, interleaved; the median"
    )
    parser.add_argument("--json", action="store_true", help="print JSON rows instead")
    args = parser.parse_args(argv)

    full, path = load_spec("failure-study")
    # A sub-sweep of the study: both failure kinds, three fractions, the four gain sets,
    # as many of the study's seeds as --runs needs (24 runs: one seed).
    grid = dict(full.grid or {})
    grid["failures.fraction"] = [0.2, 0.4, 0.6]
    per_seed = 2 * 3 * 4
    seeds = full.seed_values()[: max(args.runs // per_seed, 1)]
    spec = full.model_copy(update={"grid": grid, "seeds": seeds, "name": "sweep-bench"})
    chosen = expand(spec, path)
    rows = []
    for workers in args.workers:
        walls: dict[str, list[float]] = {"bare pool": [], "sweep local": [], "sweep dask": []}
        # Interleaved repeats: this machine's speed drifts by tens of percent over minutes.
        for _ in range(args.repeat):
            walls["bare pool"].append(bare_pool(chosen, workers, spec))
            for executor in ("local", "dask"):
                with tempfile.TemporaryDirectory() as tmp:
                    start = time.perf_counter()
                    result = run_sweep(
                        spec,
                        spec_path=path,
                        out_dir=Path(tmp) / "s",
                        executor=executor,
                        workers=workers,
                        progress=False,
                    )
                    walls[f"sweep {executor}"].append(time.perf_counter() - start)
                assert result.ran == len(chosen) and result.failed == 0
        base = statistics.median(walls["bare pool"])
        for engine, values in walls.items():
            rows.append(_row(engine, workers, len(chosen), statistics.median(values), base))
            rows[-1]["wall_s_all"] = values
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"{len(chosen)} runs of the failure study, {os.cpu_count()} cores")
        print(f"{'engine':<12} {'workers':>7} {'wall s':>8} {'runs/s':>7} {'overhead':>9}")
        for r in rows:
            print(
                f"{r['engine']:<12} {r['workers']:>7} {r['wall_s']:>8.1f} "
                f"{r['runs_per_s']:>7.2f} {r['overhead']:>+8.1%}"
            )
    return 0


def _row(engine: str, workers: int, runs: int, wall: float, base: float) -> dict:
    return {
        "engine": engine,
        "workers": workers,
        "runs": runs,
        "wall_s": wall,
        "runs_per_s": runs / wall,
        "overhead": wall / base - 1.0,
    }


if __name__ == "__main__":
    sys.exit(main())
