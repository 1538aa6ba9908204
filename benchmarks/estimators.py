"""Decentralized λ2 estimators under per-link packet loss, on the 50 A10s graphs.

Protocol (the Octave study's, SPEC §4 / ``octave-curves/``): at every iteration each
directed link ``i ← j`` is dropped independently with probability ``p``. A dropped link
loses everything robot j sent to robot i that step: its per-step values *and* the flood
records it (re)broadcast, so the mean-correction flood runs over the same lossy links.
The error of robot i is ``|λ̂2,i − λ2| / λ2``; per graph we take the median over robots,
then the mean over graphs.

All graphs and all loss levels run as one block-diagonal swarm (robots of different
blocks never hear each other), so one vectorized run per estimator × policy covers the
whole table. Run ``python benchmarks/estimators.py --help``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from swarmlink.datasets import load_a10s
from swarmlink.estimation import (
    MissingPolicy,
    PIConsensus,
    PIConsensusParams,
    PowerIteration,
    PowerIterationParams,
)
from swarmlink.graph import EdgeList, fiedler
from swarmlink.runtime.cache import NeighborCache

LOSS_LEVELS = (0.0, 0.005, 0.01, 0.05, 0.1, 0.2)
ITERATIONS = (500, 1000, 2000)
OCTAVE_DIR = Path(__file__).resolve().parent / "octave-curves"
OCTAVE_GRAPHS = 10


@dataclass(frozen=True)
class Swarm:
    """Block-diagonal union of graphs (one block per graph × loss level).

    Attributes:
        edges: all directed links, global ids.
        weights: (E,) link weights.
        drop_prob: (E,) per-link drop probability.
        block: (N,) block index of each robot.
        lambda2: (B,) exact λ2 of each block.
        vectors: (N,) exact unit-norm Fiedler vector entries of each block.
        block_p: (B,) loss level of each block.
        block_graph: (B,) which input graph each block is.
        gap: (B,) λ3 − λ2 of each block.
    """

    edges: EdgeList
    weights: NDArray[np.float64]
    drop_prob: NDArray[np.float64]
    block: NDArray[np.int64]
    lambda2: NDArray[np.float64]
    vectors: NDArray[np.float64]
    block_p: NDArray[np.float64]
    block_graph: NDArray[np.int64]
    gap: NDArray[np.float64]


def build_swarm(adjacencies: Sequence[NDArray], loss_levels: Sequence[float]) -> Swarm:
    """Replicate every graph once per loss level into one block-diagonal swarm."""
    rec, snd, prob, block, lam, vec, bp, bg, gap = [], [], [], [], [], [], [], [], []
    offset = 0
    for p in loss_levels:
        for g, adj in enumerate(adjacencies):
            edges = EdgeList.from_adjacency(adj)
            lam2, v = fiedler(edges)
            rec.append(edges.receiver + offset)
            snd.append(edges.sender + offset)
            prob.append(np.full(edges.n_edges, p))
            block.append(np.full(edges.n_nodes, len(lam)))
            lam.append(lam2)
            vec.append(v)
            bp.append(p)
            bg.append(g)
            evals = np.linalg.eigvalsh(np.diag(adj.sum(1)) - adj)
            gap.append(evals[2] - evals[1])
            offset += edges.n_nodes
    edges = EdgeList(np.concatenate(rec), np.concatenate(snd), offset)
    return Swarm(
        edges=edges,
        weights=np.ones(edges.n_edges),
        drop_prob=np.concatenate(prob),
        block=np.concatenate(block),
        lambda2=np.array(lam),
        vectors=np.concatenate(vec),
        block_p=np.array(bp),
        block_graph=np.array(bg),
        gap=np.array(gap),
    )


def simulate(
    estimator,
    swarm: Swarm,
    iterations: Sequence[int],
    seed: int,
    readouts: dict[str, Callable] | None = None,
    view_max_age_steps: int | None = None,
) -> dict[str, dict[int, NDArray[np.float64]]]:
    """Run ``estimator`` on ``swarm`` under its per-link loss; λ̂2 per robot at ``iterations``.

    The neighbour values come from a :class:`NeighborCache` viewed with ``HOLD`` up to
    ``view_max_age_steps`` (the robot's neighbour table); the estimator applies its own
    missing-value policy. ``readouts`` maps names to ``f(state) -> (N,)`` (default:
    ``estimator.lambda2``). Same seed → same losses for every estimator.
    """
    readouts = readouts or {"lambda2": estimator.lambda2}
    init_seq, loss_seq = np.random.SeedSequence(seed).spawn(2)
    loss_rng = np.random.default_rng(loss_seq)
    edges = swarm.edges
    ids = np.arange(edges.n_nodes, dtype=np.int64)
    state = estimator.init(ids, np.random.default_rng(init_seq))
    max_age = view_max_age_steps
    if max_age is None:
        max_age = getattr(estimator.params, "max_age_steps", None)
    cache = NeighborCache.empty(estimator.message_width)
    out: dict[str, dict[int, NDArray]] = {name: {} for name in readouts}
    want = set(iterations)
    last = max(iterations)
    for t in range(last):
        sent = estimator.outgoing(state)
        delivered = loss_rng.random(edges.n_edges) >= swarm.drop_prob
        r, s = edges.receiver[delivered], edges.sender[delivered]
        cache = cache.merge(r, s, sent.values[s], t)
        if max_age is not None and t % 16 == 0:
            cache = cache.purge(t - max_age)
        neighbors = cache.view_edges(t, edges, swarm.weights, max_age_steps=max_age)
        state = estimator.step(state, neighbors, sent.records.deliver(r, s))
        if t + 1 in want:
            for name, fn in readouts.items():
                out[name][t + 1] = np.asarray(fn(state), dtype=np.float64)
    return out


def median_errors(swarm: Swarm, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B,) median over each block's robots of ``|λ̂2,i − λ2| / λ2`` (NaN counts as inf)."""
    rel = np.abs(estimate - swarm.lambda2[swarm.block]) / swarm.lambda2[swarm.block]
    rel = np.where(np.isfinite(rel), rel, np.inf)
    order = np.lexsort((rel, swarm.block))
    counts = np.bincount(swarm.block)
    starts = np.cumsum(counts) - counts
    rel_sorted = rel[order]
    lo = rel_sorted[starts + (counts - 1) // 2]
    hi = rel_sorted[starts + counts // 2]
    return 0.5 * (lo + hi)


def fiedler_errors(swarm: Swarm, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B,) max over each block's robots of ``|±v̂_i − v_i|`` (sign fitted per block).

    NaN for blocks whose λ3 − λ2 < 0.05 (no unique Fiedler vector to compare with).
    """
    dot = np.bincount(swarm.block, weights=np.nan_to_num(estimate) * swarm.vectors)
    sign = np.where(dot < 0, -1.0, 1.0)
    dev = np.abs(sign[swarm.block] * estimate - swarm.vectors)
    dev = np.where(np.isfinite(dev), dev, np.inf)
    out = np.full(swarm.lambda2.size, -np.inf)
    np.maximum.at(out, swarm.block, dev)
    return np.where(swarm.gap >= 0.05, out, np.nan)


def octave_value(alg: str, p: float, iteration: int) -> tuple[float, int] | None:
    """The Octave curve's y at the nearest available x (None if no such file)."""
    name = f"errorvssteps-{alg}-1-{p:g}.dat"
    path = OCTAVE_DIR / name
    if not path.exists():
        return None
    data = np.loadtxt(path, skiprows=1)
    k = int(np.argmin(np.abs(data[:, 0] - iteration)))
    return float(data[k, 1]), int(data[k, 0])


#: Suffix of the read-outs that are Fiedler entries (scored by :func:`fiedler_errors`).
FIEDLER = "-fiedler"

#: Power-iteration variants of ``--variants`` (HOLD, Rayleigh read-out): label → overrides.
POWER_VARIANTS: dict[str, dict] = {
    "resend=0": {"resend_per_step": 0},
    "resend=1": {"resend_per_step": 1},
    "gamma=3K": {"gamma": 30.0},
    "gamma=1.5dmax": {"gamma_degree_factor": 1.5},
    "T=20,W=10": {"correction_period_steps": 20, "flood_wait_steps": 10},
    "max_age=2": {"max_age_steps": 2},
}


def configurations(args: argparse.Namespace) -> list[tuple[str, MissingPolicy, object, dict]]:
    """(family, policy, estimator, {row name: read-out}) for every row family of the table."""
    out = []
    for policy in (MissingPolicy.HOLD, MissingPolicy.DROP):
        overrides = {} if args.resend is None else {"resend_per_step": args.resend}
        power = PowerIteration(replace(PowerIterationParams(policy=policy), **overrides))
        readouts = {
            "power-rayleigh": power.lambda2_rayleigh,
            "power-local": power.lambda2_local,
            "power" + FIEDLER: power.fiedler_entry,
        }
        out.append(("power", policy, power, readouts))
        pi = PIConsensus(PIConsensusParams(policy=policy, n_robots=10))
        out.append(
            ("pi", policy, pi, {"pi-consensus": pi.lambda2, "pi" + FIEDLER: pi.fiedler_entry})
        )
    if args.variants:
        for label, overrides in POWER_VARIANTS.items():
            power = PowerIteration(replace(PowerIterationParams(), **overrides))
            out.append(
                ("power", MissingPolicy.HOLD, power, {f"power-rayleigh[{label}]": power.lambda2})
            )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=2024, help="master seed (default 2024)")
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    parser.add_argument("--octave", action="store_true", help="print the Octave curves beside ours")
    parser.add_argument(
        "--graphs", type=int, default=50, help="use the first GRAPHS A10s graphs (default 50)"
    )
    parser.add_argument("--p", type=float, nargs="+", default=list(LOSS_LEVELS), help="loss levels")
    parser.add_argument(
        "--iterations", type=int, nargs="+", default=list(ITERATIONS), help="checkpoints"
    )
    parser.add_argument("--resend", type=int, default=None, help="override resend_per_step")
    parser.add_argument(
        "--variants", action="store_true", help="add power-iteration parameter variants"
    )
    parser.add_argument(
        "--only", choices=["power", "pi"], default=None, help="run one estimator family"
    )
    args = parser.parse_args(argv)

    graphs = load_a10s()[: args.graphs]
    swarm = build_swarm(graphs, args.p)
    first10 = swarm.block_graph < OCTAVE_GRAPHS
    rows: list[dict] = []
    fiedler_rows: list[dict] = []
    t0 = time.perf_counter()
    for family, policy, estimator, readouts in configurations(args):
        if args.only is not None and family != args.only:
            continue
        result = simulate(estimator, swarm, args.iterations, args.seed, readouts)
        for name, by_iter in result.items():
            for p in args.p:
                in_p = swarm.block_p == p
                for it in args.iterations:
                    row = {"estimator": name, "policy": str(policy), "p": p, "iteration": it}
                    if name.endswith(FIEDLER):
                        err = fiedler_errors(swarm, by_iter[it])
                        row["fiedler_max_abs_error"] = float(np.nanmean(err[in_p]))
                        row["fiedler_max_abs_error_first10"] = float(
                            np.nanmean(err[in_p & first10])
                        )
                        fiedler_rows.append(row)
                        continue
                    err = median_errors(swarm, by_iter[it])
                    row["median_rel_error"] = float(np.mean(err[in_p]))
                    row["median_rel_error_first10"] = float(np.mean(err[in_p & first10]))
                    if args.octave:
                        for alg in ("bertrand", "dilorenzo", "sahai"):
                            hit = octave_value(alg, p, it)
                            row[f"octave_{alg}"] = None if hit is None else hit[0]
                            row[f"octave_{alg}_x"] = None if hit is None else hit[1]
                    rows.append(row)
    elapsed = time.perf_counter() - t0
    if args.json:
        for row in rows + fiedler_rows:
            print(json.dumps(row))
    else:
        _print_table(rows, args, elapsed)
        if fiedler_rows:
            _print_table(fiedler_rows, args, elapsed, metric="fiedler_max_abs_error")
    return 0


def _fmt(value: float | None) -> str:
    if value is None:
        return "—"
    if value < 1e-6:
        return "<0.0001%"
    return f"{100 * value:.3g}%"


def _print_table(
    rows: list[dict],
    args: argparse.Namespace,
    elapsed: float,
    metric: str = "median_rel_error",
) -> None:
    """One line per estimator × policy × iteration, one column per loss level p.

    Cells: mean over all graphs, then (in brackets) mean over the first 10 graphs — the
    Octave study's graphs. With ``--octave`` the Octave curves follow (10 graphs, at the
    nearest iteration available in each file, marked ``@x`` when it differs).
    """
    ps = list(dict.fromkeys(r["p"] for r in rows))
    keys = list(dict.fromkeys((r["estimator"], r["policy"], r["iteration"]) for r in rows))
    cell = {(r["estimator"], r["policy"], r["iteration"], r["p"]): r for r in rows}
    headers = ["estimator", "policy", "iter", *[f"p={p:g}" for p in ps]]
    lines = []
    for est, pol, it in keys:
        values = []
        for p in ps:
            r = cell.get((est, pol, it, p))
            values.append(
                "—" if r is None else f"{_fmt(r[metric])} ({_fmt(r[metric + '_first10'])})"
            )
        lines.append([est, pol, str(it), *values])
    if args.octave and metric == "median_rel_error":
        for alg in ("bertrand", "dilorenzo", "sahai"):
            for it in args.iterations:
                values = []
                for p in ps:
                    hit = octave_value(alg, p, it)
                    if hit is None:
                        values.append("—")
                    else:
                        at = "" if abs(hit[1] - it) <= 1 else f" @{hit[1]}"
                        values.append(f"({_fmt(hit[0])}){at}")
                lines.append([f"octave-{alg}", "—", str(it), *values])
    what = (
        "the median-over-robots |λ̂2 − λ2|/λ2"
        if metric == "median_rel_error"
        else "the max-over-robots |±v̂_i − v_i| (unit-norm v; graphs with λ3 − λ2 ≥ 0.05)"
    )
    title = (
        f"mean over graphs of {what}: all {args.graphs} graphs (first 10) — "
        f"seed {args.seed}, {elapsed:.0f} s"
    )
    try:
        from rich.console import Console
        from rich.markup import escape
        from rich.table import Table
    except ImportError:  # pragma: no cover - rich is a dependency
        print(title)
        print(" | ".join(headers))
        for cells in lines:
            print(" | ".join(cells))
        return
    table = Table(title=title)
    for h in headers:
        table.add_column(h, justify="right")
    for cells in lines:
        table.add_row(*(escape(c) for c in cells))
    Console(width=200).print(table)


if __name__ == "__main__":
    sys.exit(main())
