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

``--budget BYTES`` runs the same protocol *through the packet budget* of the control-law
program (:class:`~swarmlink.runtime.law_program.LawProgram`, ψ = 0, compact payloads):
each estimator is the program's budget-specialised one (flood capped at the plan's K
records per step), per-step values and records reach the receivers quantized as on the
wire (float32 values; records as ``(origin, epoch, floats)`` rows of the program's record
layout), and every robot's per-step packet is counted: the 4-byte buffer header, the
estimate message and the records message for the records it actually sends. Rows gain
``mean_packet_bytes`` / ``peak_packet_bytes`` (over robots and steps up to the row's
iteration). ``--graph-set A100s`` uses the 50 100-node graphs instead of A10s.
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

from swarmlink.datasets import load_a10s, load_a100s
from swarmlink.estimation import (
    FloodedState,
    FloodRecords,
    MissingPolicy,
    PIConsensus,
    PIConsensusParams,
    PowerIteration,
    PowerIterationParams,
)
from swarmlink.graph import EdgeList, fiedler
from swarmlink.radio.codec import BUFFER_HEADER_BYTES
from swarmlink.radio.compact import RecordLayout, float32_layout
from swarmlink.runtime.cache import NeighborCache
from swarmlink.runtime.law_program import BudgetPlan, LawParams, LawProgram

LOSS_LEVELS = (0.0, 0.005, 0.01, 0.05, 0.1, 0.2)
ITERATIONS = (500, 1000, 2000)
OCTAVE_DIR = Path(__file__).resolve().parent / "octave-curves"
OCTAVE_GRAPHS = 10
GRAPH_SETS: dict[str, Callable[[], list[NDArray[np.float64]]]] = {
    "A10s": load_a10s,
    "A100s": load_a100s,
}
#: Why the flooded-state estimator has no rows on the adjacency-matrix graph sets.
FLOODED_STATE_NOTE = (
    "flooded-state skipped: FloodedState floods robot positions and rebuilds the disk "
    "graph from them; the A10s/A100s graphs are adjacency matrices without positions"
)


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


@dataclass(frozen=True)
class Wire:
    """Per-step traffic through a packet budget, as :class:`LawProgram` sends it.

    Attributes:
        program: the control-law program whose plan and specialised estimator are used.
        estimate_layout: compact layout of the per-step values (None: the estimator
            sends none).
        record_layout: compact rows ``(origin, epoch, floats…)`` of flood records.
        records_per_step: K, the most records a robot sends per step (0: no flood).
        records_bytes: (K + 1,) bytes of the records message for 0..K records.
    """

    program: LawProgram
    estimate_layout: RecordLayout | None
    record_layout: RecordLayout
    records_per_step: int
    records_bytes: NDArray[np.int64]

    @classmethod
    def through(cls, estimator, budget_bytes: int) -> Wire:
        """The program of ``estimator`` at ``budget_bytes`` (ψ = 0, compact payloads)."""
        params = LawParams(psi=0.0, payload_budget_bytes=int(budget_bytes), compact_payloads=True)
        program = LawProgram(estimator, params)
        est = program.estimator
        width = int(getattr(est, "message_width", 0))
        k = program.plan.records_per_step
        return cls(
            program=program,
            estimate_layout=float32_layout(width) if width else None,
            record_layout=program.record_layout(est),
            records_per_step=k,
            records_bytes=np.array([program._records_bytes(est, c) for c in range(k + 1)]),
        )

    @property
    def estimator(self):
        return self.program.estimator

    @property
    def plan(self) -> BudgetPlan:
        return self.program.plan

    @property
    def estimate_bytes(self) -> int:
        """Bytes of the estimate message, length prefix included (0: none)."""
        width = 0 if self.estimate_layout is None else self.estimate_layout.width
        return self.program._estimate_size(width)

    def send(
        self, values: NDArray[np.float64], records: FloodRecords, block_start: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], FloodRecords, NDArray[np.int64]]:
        """What goes on the wire this step: quantized values, the records each robot
        sends (own first, at most K, quantized) and each robot's packet bytes.

        As :meth:`LawProgram._outgoing` / ``_record_messages``: values through
        ``float32_layout(k).quantize``; records cut to K per sender (own first, then in
        the estimator's order) and their ``(origin, epoch, floats)`` rows through the
        record layout's ``quantize``. Origins are quantized as ids *within their graph*
        (``block_start`` = each robot's block offset): every graph is its own swarm.
        """
        n = values.shape[0]
        if self.estimate_layout is not None:
            values = self.estimate_layout.quantize(values)
        count = np.zeros(n, dtype=np.int64)
        if records.n_records and self.records_per_step:
            own = records.origin == records.receiver
            order = np.lexsort((~own, records.receiver))
            counts = np.bincount(records.receiver, minlength=n)
            first = np.cumsum(counts) - counts
            rank = np.empty(records.n_records, dtype=np.int64)
            rank[order] = np.arange(records.n_records) - first[records.receiver[order]]
            keep = order[rank[order] < self.records_per_step]
            sender, origin = records.receiver[keep], records.origin[keep]
            offset = block_start[origin]
            rows = self.record_layout.quantize(
                np.column_stack([origin - offset, records.epoch[keep], records.values[keep]])
            )
            records = FloodRecords(
                sender,
                rows[:, 0].astype(np.int64) + offset,
                rows[:, 1].astype(np.int64),
                rows[:, 2:],
            )
            count = np.bincount(sender, minlength=n)
        else:
            records = FloodRecords.empty(max(records.values.shape[1], 1))
        size = BUFFER_HEADER_BYTES + self.estimate_bytes + self.records_bytes[count]
        return values, records, size


@dataclass
class Traffic:
    """Per-block packet bytes, accumulated over steps, snapshotted at checkpoints."""

    total: dict[int, NDArray[np.float64]]  # iteration → (B,) sum over robots and steps
    peak: dict[int, NDArray[np.float64]]  # iteration → (B,) largest packet

    @classmethod
    def empty(cls) -> Traffic:
        return cls({}, {})

    def stats(self, swarm: Swarm, in_blocks: NDArray[np.bool_], iteration: int):
        """(mean, peak) packet bytes over the robots of ``in_blocks`` and ``iteration``
        steps."""
        robots = np.bincount(swarm.block)[in_blocks].sum()
        mean = self.total[iteration][in_blocks].sum() / (robots * iteration)
        return float(mean), float(self.peak[iteration][in_blocks].max())


def simulate(
    estimator,
    swarm: Swarm,
    iterations: Sequence[int],
    seed: int,
    readouts: dict[str, Callable] | None = None,
    view_max_age_steps: int | None = None,
    wire: Wire | None = None,
    traffic: Traffic | None = None,
) -> dict[str, dict[int, NDArray[np.float64]]]:
    """Run ``estimator`` on ``swarm`` under its per-link loss; λ̂2 per robot at ``iterations``.

    The neighbour values come from a :class:`NeighborCache` viewed with ``HOLD`` up to
    ``view_max_age_steps`` (the robot's neighbour table); the estimator applies its own
    missing-value policy. ``readouts`` maps names to ``f(state) -> (N,)`` (default:
    ``estimator.lambda2``). Same seed → same losses for every estimator.

    With ``wire`` (:meth:`Wire.through`; ``estimator`` should be ``wire.estimator``) the
    per-step values and records go through the packet budget (:meth:`Wire.send`) and,
    if ``traffic`` is given, each robot's packet bytes are accumulated into it.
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
    if wire is not None:
        counts = np.bincount(swarm.block)
        starts = np.cumsum(counts) - counts
        block_start = starts[swarm.block]
        n_blocks = swarm.lambda2.size
        total, peak = np.zeros(n_blocks), np.zeros(n_blocks)
    for t in range(last):
        sent = estimator.outgoing(state)
        values, records = sent.values, sent.records
        if wire is not None:
            values, records, size = wire.send(values, records, block_start)
            total += np.bincount(swarm.block, weights=size, minlength=n_blocks)
            peak = np.maximum(peak, np.maximum.reduceat(size, starts))
        delivered = loss_rng.random(edges.n_edges) >= swarm.drop_prob
        r, s = edges.receiver[delivered], edges.sender[delivered]
        cache = cache.merge(r, s, values[s], t)
        if max_age is not None and t % 16 == 0:
            cache = cache.purge(t - max_age)
        neighbors = cache.view_edges(t, edges, swarm.weights, max_age_steps=max_age)
        state = estimator.step(state, neighbors, records.deliver(r, s))
        if t + 1 in want:
            for name, fn in readouts.items():
                out[name][t + 1] = np.asarray(fn(state), dtype=np.float64)
            if wire is not None and traffic is not None:
                traffic.total[t + 1] = total.copy()
                traffic.peak[t + 1] = peak.copy()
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


def configurations(
    args: argparse.Namespace, n_robots: int = 10
) -> list[tuple[str, MissingPolicy, object, dict, Wire | None]]:
    """(family, policy, estimator, {row name: read-out}, wire) for every row family.

    With ``args.budget`` each estimator is replaced by its packet-budget program's
    (``wire.estimator``) and the read-outs are that estimator's; otherwise ``wire`` is
    None. ``n_robots``: the graph size PI-consensus is told (its Fiedler read-out)."""
    budget = getattr(args, "budget", None)

    def through(est):
        wire = None if budget is None else Wire.through(est, budget)
        return (est if wire is None else wire.estimator), wire

    out = []
    for policy in (MissingPolicy.HOLD, MissingPolicy.DROP):
        overrides = {} if args.resend is None else {"resend_per_step": args.resend}
        power, wire = through(
            PowerIteration(replace(PowerIterationParams(policy=policy), **overrides))
        )
        readouts = {
            "power-rayleigh": power.lambda2_rayleigh,
            "power-local": power.lambda2_local,
            "power" + FIEDLER: power.fiedler_entry,
        }
        out.append(("power", policy, power, readouts, wire))
        pi, wire = through(PIConsensus(PIConsensusParams(policy=policy, n_robots=n_robots)))
        out.append(
            (
                "pi",
                policy,
                pi,
                {"pi-consensus": pi.lambda2, "pi" + FIEDLER: pi.fiedler_entry},
                wire,
            )
        )
    if args.variants:
        for label, overrides in POWER_VARIANTS.items():
            power, wire = through(PowerIteration(replace(PowerIterationParams(), **overrides)))
            out.append(
                (
                    "power",
                    MissingPolicy.HOLD,
                    power,
                    {f"power-rayleigh[{label}]": power.lambda2},
                    wire,
                )
            )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=2024, help="master seed (default 2024)")
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    parser.add_argument("--octave", action="store_true", help="print the Octave curves beside ours")
    parser.add_argument(
        "--graphs", type=int, default=50, help="use the first GRAPHS graphs of the set (default 50)"
    )
    parser.add_argument(
        "--graph-set",
        choices=sorted(GRAPH_SETS),
        default=None,
        help="graph set: A10s (default) or A100s (50 graphs of 100 robots)",
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        metavar="BYTES",
        help="run through the control-law program's packet budget of BYTES bytes",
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
    parser.add_argument(
        "--policy",
        choices=[str(m) for m in MissingPolicy],
        default=None,
        help="run one missing-value policy (default: both)",
    )
    args = parser.parse_args(argv)
    graph_set = args.graph_set or "A10s"
    if args.octave and graph_set != "A10s":
        parser.error("--octave: the Octave curves are for the A10s graphs")
    # Rows name the graph set and the budget when either option is given (without them
    # the output is exactly the plain A10s benchmark's).
    extended = args.budget is not None or args.graph_set is not None

    graphs = GRAPH_SETS[graph_set]()[: args.graphs]
    n_robots = int(graphs[0].shape[0])
    swarm = build_swarm(graphs, args.p)
    first10 = swarm.block_graph < OCTAVE_GRAPHS
    rows: list[dict] = []
    fiedler_rows: list[dict] = []
    byte_rows: list[dict] = []
    plans: dict[str, BudgetPlan] = {}
    notes: list[str] = []
    if args.budget is not None and args.only is None and FloodedState.wants_positions:
        # The graph sets carry no positions for it to flood (see FLOODED_STATE_NOTE).
        notes.append(FLOODED_STATE_NOTE)
    try:
        configs = configurations(args, n_robots)
    except ValueError as exc:  # the budget cannot carry an estimator's traffic
        parser.error(f"--budget {args.budget}: {exc}")
    t0 = time.perf_counter()
    for family, policy, estimator, readouts, wire in configs:
        if args.only is not None and family != args.only:
            continue
        if args.policy is not None and str(policy) != args.policy:
            continue
        first = next(iter(readouts))
        run = family + (first[first.index("[") :] if "[" in first else "")
        traffic = Traffic.empty() if wire is not None else None
        if wire is not None:
            plans[run] = wire.plan
        result = simulate(
            estimator, swarm, args.iterations, args.seed, readouts, wire=wire, traffic=traffic
        )
        packet: dict[tuple[float, int], tuple[float, float]] = {}
        for p in args.p:
            for it in args.iterations:
                in_p = swarm.block_p == p
                packet[p, it] = (
                    traffic.stats(swarm, in_p, it) if traffic is not None else (None, None)
                )
                if traffic is not None:
                    byte_rows.append(
                        {
                            "estimator": run,
                            "policy": str(policy),
                            "p": p,
                            "iteration": it,
                            "mean_packet_bytes": packet[p, it][0],
                            "peak_packet_bytes": packet[p, it][1],
                        }
                    )
        for name, by_iter in result.items():
            for p in args.p:
                in_p = swarm.block_p == p
                for it in args.iterations:
                    row = {"estimator": name, "policy": str(policy), "p": p, "iteration": it}
                    if extended:
                        row["graph_set"] = graph_set
                        row["budget_bytes"] = args.budget
                        row["mean_packet_bytes"], row["peak_packet_bytes"] = packet[p, it]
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
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
    else:
        _print_table(rows, args, elapsed)
        if fiedler_rows:
            _print_table(fiedler_rows, args, elapsed, metric="fiedler_max_abs_error")
        if byte_rows:
            _print_table(byte_rows, args, elapsed, metric="packet_bytes")
        for run, plan in plans.items():
            print(
                f"plan {run}: estimate {plan.estimate_bytes} B, {plan.records_per_step} "
                f"records/step ({plan.record_bytes} B), largest packet {plan.total_bytes} B"
            )
        for note in notes:
            print(f"note: {note}")
    return 0


def _fmt_bytes(row: dict) -> str:
    return f"{row['mean_packet_bytes']:.1f} / {row['peak_packet_bytes']:.0f} B"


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
            if r is None:
                values.append("—")
            elif metric == "packet_bytes":
                values.append(_fmt_bytes(r))
            else:
                values.append(f"{_fmt(r[metric])} ({_fmt(r[metric + '_first10'])})")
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
    if args.budget is not None or args.graph_set is not None:
        graph_set = args.graph_set or "A10s"
        budget = "no packet budget" if args.budget is None else f"{args.budget}-byte budget"
        title = (
            f"mean over graphs of {what}: {args.graphs} {graph_set} graphs (first 10), "
            f"{budget} — seed {args.seed}, {elapsed:.0f} s"
        )
        if metric == "packet_bytes":
            title = (
                f"packet bytes per robot and step, mean / peak over robots and steps 1..iter: "
                f"{args.graphs} {graph_set} graphs, {budget} — seed {args.seed}"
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
