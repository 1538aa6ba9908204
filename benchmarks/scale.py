"""Where each λ2 estimator stops being usable: static swarms of growing size.

Random geometric graphs at the ``large-swarm`` density (1 000 robots per 220 × 220 m,
R = 16 m, ~15 neighbours; connected layouts), N = 10 … 1 000, robots static (σ = ψ = ζ =
0), each estimator through the 190-byte stack with 10 % Bernoulli loss, in the swarm
engine. Per (estimator, N): bytes per robot per step (mean packet payload) and the number
of steps until the median over robots of |λ̂2,i − λ2|/λ2 *stays* ≤ 10 % (to the end of
the run, which stops ``--settle`` steps after it first got there), or "not within S"
with S the step cap.

Usage::

    python benchmarks/scale.py [--json] [--sizes 10,20,50,100,200,500,1000]
        [--max-steps 20000] [--plot benchmarks/scale.png]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from swarmlink import graph
from swarmlink.sim.build import build_engine
from swarmlink.sim.engine import true_lambda2
from swarmlink.sim.scenario import load_scenario

ESTIMATORS = ["flooded_state", "power_iteration", "pi_consensus"]
SIZES = [10, 20, 50, 100, 200, 500, 1000]
TOLERANCE = 0.10
#: Per-step cost caps (steps) where a run would take hours on one core: the flooded
#: state decomposes an N × N graph per robot per step until the swarm agrees on one.
STEP_CAP = {
    ("power_iteration", 500): 1500,
    ("power_iteration", 1000): 800,
    ("pi_consensus", 500): 1500,
    ("pi_consensus", 1000): 800,
}
#: Above this the flooded state is not run: one N × N decomposition per robot per step
#: (~10 s per step at N = 500 on one core) until the swarm agrees on one graph.
FLOODED_MAX_ROBOTS = 200


def arena_side_m(n: int) -> float:
    """Side keeping the large-swarm density (1 000 robots per 220 × 220 m)."""
    return 220.0 * math.sqrt(n / 1000.0)


def run_one(estimator: str, n: int, max_steps: int, settle: int, seed: int) -> dict:
    side = arena_side_m(n)
    sc = load_scenario(
        "large-swarm",
        [
            f"robots.count={n}",
            f"robots.arena_m=[{side}, {side}]",
            "law.sigma=0",
            "law.psi=0",
            "law.zeta=0",
            f"estimator.kind={estimator}",
            "radio.channel.loss_prob=0.1",
            f"duration_s={max_steps / 10.0}",
            f"seed={seed}",
        ],
    )
    engine = build_engine(sc)
    width = graph.weight_width(sc.law.comm_range_m, sc.law.edge_weight)
    lam, comps = true_lambda2(engine.positions[:, :2], engine.alive, sc.law.comm_range_m, width)
    cap = min(max_steps, STEP_CAP.get((estimator, n), max_steps))
    first_ok = None
    packet_bytes, errors = [], []
    t0 = time.perf_counter()
    steps = 0
    for k in range(cap):
        rec = engine.step()
        steps = k + 1
        sent = rec.pack.transmitted
        if sent.any():
            packet_bytes.append(float(rec.pack.payload_bytes[sent].mean()))
        est = engine.last_law_output.lambda2_estimate
        err = float(np.median(np.abs(est - lam) / lam)) if np.all(np.isfinite(est)) else np.inf
        errors.append(err)
        if err <= TOLERANCE:
            if first_ok is None:
                first_ok = k
        else:
            first_ok = None
        if first_ok is not None and k - first_ok >= max(settle, first_ok):
            break
    wall = time.perf_counter() - t0
    if first_ok is not None and steps - first_ok < min(settle, steps):
        first_ok = None  # got there in the last steps of the cap: not shown to stay
    return {
        "estimator": estimator,
        "robots": n,
        "lambda2": lam,
        "components": comps,
        "bytes_per_robot_step": float(np.mean(packet_bytes)) if packet_bytes else 0.0,
        "steps_to_10pct": first_ok,
        "step_cap": cap,
        "steps_run": steps,
        "final_median_rel_error": errors[-1] if errors else None,
        "wall_s": wall,
        "ms_per_step": 1000.0 * wall / max(steps, 1),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| estimator | N | λ2 | bytes/robot/step | steps to ≤ 10 % (stays) | final error "
        "| ms/step |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        reach = (
            f"{r['steps_to_10pct']}"
            if r["steps_to_10pct"] is not None
            else f"not within {r['step_cap']}"
        )
        err = r["final_median_rel_error"]
        err_s = "—" if err is None or not np.isfinite(err) else f"{100 * err:.1f} %"
        lines.append(
            f"| {r['estimator']} | {r['robots']} | {r['lambda2']:.3f} "
            f"| {r['bytes_per_robot_step']:.0f} | {reach} | {err_s} | {r['ms_per_step']:.1f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: str, max_steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for est in ESTIMATORS:
        sub = [r for r in rows if r["estimator"] == est]
        if not sub:
            continue
        n = [r["robots"] for r in sub]
        ax1.loglog(n, [r["bytes_per_robot_step"] for r in sub], "o-", label=est)
        reach = [r["steps_to_10pct"] for r in sub]
        ok = [i for i, s in enumerate(reach) if s is not None]
        bad = [i for i, s in enumerate(reach) if s is None]
        (line,) = ax2.loglog([n[i] for i in ok], [max(reach[i], 1) for i in ok], "o-", label=est)
        if bad:
            ax2.loglog(
                [n[i] for i in bad],
                [sub[i]["step_cap"] for i in bad],
                "x",
                ms=10,
                color=line.get_color(),
                label=f"{est}: not within cap",
            )
    ax1.axhline(190, color="k", ls=":", lw=0.8, label="190-byte budget")
    ax1.set_xlabel("robots N")
    ax1.set_ylabel("bytes per robot per step")
    ax1.legend(fontsize=8)
    ax2.set_xlabel("robots N")
    ax2.set_ylabel("steps until median error stays ≤ 10 %")
    ax2.legend(fontsize=8)
    fig.suptitle("Static RGGs at the large-swarm density, 190-byte stack, 10 % loss")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)))
    ap.add_argument("--estimators", default=",".join(ESTIMATORS))
    ap.add_argument("--max-steps", type=int, default=20000)
    ap.add_argument("--settle", type=int, default=200, help="steps the error must stay ≤ 10 %%")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plot", default=None, help="write the log-log plot (PNG) here")
    args = ap.parse_args(argv)
    rows = []
    for est in args.estimators.split(","):
        for n in map(int, args.sizes.split(",")):
            if est == "flooded_state" and n > FLOODED_MAX_ROBOTS:
                continue
            row = run_one(est, n, args.max_steps, args.settle, args.seed)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    if args.plot:
        plot(rows, args.plot, args.max_steps)
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
    else:
        print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
