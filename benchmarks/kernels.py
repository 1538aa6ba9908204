"""Micro-benchmark of the per-step control-law kernels on one core.

A uniform random 2-D swarm of N robots with comm range R = 16 m, on a square sized for
~15 neighbours per robot (density 15 / (π R²)). Inputs are built once with
:func:`swarmlink.graph.range_edges` and :func:`swarmlink.law.oracle_two_hop_reports`
(ids = indices, 2-hop offsets known); each kernel is then timed on all robots at once,
as the swarm engine calls it every step. Reported: the median and the best of several
calls, in milliseconds. Pin numpy to one thread for one-core numbers, e.g.
``OMP_NUM_THREADS=1 python benchmarks/kernels.py``. Run ``--help`` for options.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from swarmlink import graph
from swarmlink.law import (
    TwoHopReports,
    connectivity_control,
    coverage_control,
    oracle_two_hop_reports,
    robustness_control,
)

COMM_RANGE_M = 16.0
MEAN_NEIGHBORS = 15.0
SIZES = (1_000, 10_000)


@dataclass(frozen=True)
class Swarm:
    """Kernel inputs for one random swarm (robot index = global id)."""

    n: int
    edges: graph.EdgeList
    offsets_m: np.ndarray
    reports: TwoHopReports
    fiedler: np.ndarray
    lambda2: np.ndarray


def build_swarm(n: int, seed: int) -> Swarm:
    """Uniform positions on a square with ~``MEAN_NEIGHBORS`` robots within R of each."""
    rng = np.random.default_rng(seed)
    side_m = np.sqrt(n * np.pi * COMM_RANGE_M**2 / MEAN_NEIGHBORS)
    pos = rng.uniform(0.0, side_m, size=(n, 2))
    edges = graph.range_edges(pos, COMM_RANGE_M)
    return Swarm(
        n=n,
        edges=edges,
        offsets_m=graph.edge_offsets(edges, pos),
        reports=oracle_two_hop_reports(edges, pos),
        fiedler=rng.standard_normal(n) / np.sqrt(n),
        lambda2=rng.uniform(0.1, 1.0, n),
    )


def kernels(swarm: Swarm) -> dict[str, Callable[[], object]]:
    """The timed calls, by name, each a zero-argument closure over ``swarm``."""
    e, rep, n = swarm.edges, swarm.reports, swarm.n
    ids = np.arange(n)
    width_m = graph.weight_width(COMM_RANGE_M)

    def robustness(**extra: object) -> Callable[[], object]:
        return lambda: robustness_control(
            e.receiver, e.sender, swarm.offsets_m, ids, rep.receiver, rep.relay_id,
            rep.reported_id, rep.reported_offset_m, n, threshold=0.5, **extra,
        )  # fmt: skip

    out: dict[str, Callable[[], object]] = {"robustness_control": robustness()}
    try:  # id_span is newer than the kernel; keep the script usable on older trees.
        robustness(id_span=n)()
        out["robustness_control(id_span)"] = robustness(id_span=n)
    except TypeError:
        pass
    out["connectivity_control"] = lambda: connectivity_control(
        e.receiver, swarm.offsets_m, swarm.lambda2, swarm.fiedler, swarm.fiedler[e.sender],
        width_m, 0.2, n, comm_range_m=COMM_RANGE_M,
    )  # fmt: skip
    out["coverage_control"] = lambda: coverage_control(e.receiver, swarm.offsets_m, n)
    return out


def time_call(fn: Callable[[], object], repeat: int, budget_s: float) -> tuple[float, float]:
    """(median, best) wall time of ``fn`` in ms over up to ``repeat`` calls in ``budget_s``."""
    fn()  # warm-up (allocations, lazy imports)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeat and (not times or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="robot counts")
    parser.add_argument("--repeat", type=int, default=20, help="calls per kernel (at most)")
    parser.add_argument("--budget", type=float, default=5.0, help="seconds per kernel (at most)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    args = parser.parse_args(argv)

    rows = []
    for n in args.sizes:
        swarm = build_swarm(n, args.seed)
        for name, fn in kernels(swarm).items():
            median_ms, best_ms = time_call(fn, args.repeat, args.budget)
            rows.append(
                {
                    "kernel": name,
                    "n_robots": n,
                    "n_edges": swarm.edges.n_edges,
                    "n_reports": int(swarm.reports.receiver.size),
                    "median_ms": round(median_ms, 3),
                    "best_ms": round(best_ms, 3),
                }
            )
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
        return 0
    header = f"{'kernel':<30} {'N':>7} {'edges':>8} {'reports':>9} {'median ms':>10} {'best ms':>9}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['kernel']:<30} {r['n_robots']:>7} {r['n_edges']:>8} {r['n_reports']:>9} "
            f"{r['median_ms']:>10.3f} {r['best_ms']:>9.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
