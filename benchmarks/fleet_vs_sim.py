"""The same scenario simulated and flown as a fleet: Table I and λ2(t).

Scenario: three robots in a 12 m triangle flying the law (flooded-state λ2, gains
(2, 1, 1)) with the field study's traffic (alg, rob, lej, tel) over the field's bursty
XBee channel (Gilbert–Elliott, 1 packet in 6 lost in bursts) and the 190-byte stack,
``--duration`` seconds. The simulator runs it at ``--seeds`` seeds (its run-to-run
spread); the fleet flies it once (world + 3 node processes + ground, UDP on loopback,
signed frames). Both run directories are analysed by ``swarmlink analyze``'s code.
The fleet agrees with the simulator when each of its Table I cells lies within the
simulator's range over seeds (min–max), widened by nothing.

Usage: ``python benchmarks/fleet_vs_sim.py [--seeds 10] [--duration 60] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from swarmlink.analysis import analyze
from swarmlink.fleet.launch import run_fleet
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import load_scenario

COLUMNS = ("lacking_a", "lacking_b", "corr_ab", "lacking_all")


def scenario(duration_s: float, seed: int):
    return load_scenario(
        "ghedini-2017",
        [
            "robots.count=3",
            "robots.init='explicit'",
            "robots.positions=[[0.0, 0.0], [12.0, 0.0], [6.0, 10.0]]",
            "robots.altitude_m=3.0",
            f"duration_s={duration_s}",
            f"seed={seed}",
            "traffic.alg=true",
            "traffic.rob=true",
            "traffic.lej=true",
            "traffic.tel=true",
            "logging.field_logs=true",
            "radio.channel.kind='gilbert_elliott'",
            "radio.channel.preset='xbee868'",
            "radio.channel.p_good_to_bad=0.05",
            "radio.channel.p_bad_to_good=0.25",
            "radio.channel.loss_good=0.0",
            "radio.channel.loss_bad=1.0",
        ],
    )


def table1_of(run_dir: Path) -> pd.DataFrame:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = analyze(run_dir, run_dir / "report", make_figures=False)
    return result.table1.set_index("robot")[list(COLUMNS)]


def lambda2_of(run_dir: Path) -> pd.Series:
    truth = pd.read_parquet(run_dir / "truth.parquet")
    return truth.groupby("time_s")["lambda2_true"].first()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        sims, lam_sim = [], []
        for seed in range(args.seeds):
            out = Path(tmp) / f"sim-{seed}"
            run_scenario(scenario(args.duration, seed), out, progress=False)
            sims.append(table1_of(out))
            lam_sim.append(lambda2_of(out))
        fleet_dir = Path(tmp) / "fleet"
        fleet = run_fleet(
            scenario(args.duration, 0), fleet_dir, duration_s=args.duration, takeoff_timeout_s=120.0
        )
        flown = table1_of(fleet_dir)
        lam_fleet = lambda2_of(fleet_dir)
    stack = pd.concat(sims, keys=range(len(sims)))
    lo, hi = stack.groupby(level=1).min(), stack.groupby(level=1).max()
    mean = stack.groupby(level=1).mean()
    rows = []
    for robot in flown.index:
        for col in COLUMNS:
            value = float(flown.loc[robot, col])
            rows.append(
                {
                    "robot": int(robot),
                    "column": col,
                    "fleet": value,
                    "sim_mean": float(mean.loc[robot, col]),
                    "sim_min": float(lo.loc[robot, col]),
                    "sim_max": float(hi.loc[robot, col]),
                    "within": bool(
                        lo.loc[robot, col] - 1e-12 <= value <= hi.loc[robot, col] + 1e-12
                    ),
                }
            )
    sim_l2 = np.array([s.iloc[len(s) // 2 :].median() for s in lam_sim])
    out = {
        "table1": rows,
        "lambda2_second_half_median": {
            "fleet": float(lam_fleet.iloc[len(lam_fleet) // 2 :].median()),
            "sim_min": float(sim_l2.min()),
            "sim_max": float(sim_l2.max()),
            "sim_mean": float(sim_l2.mean()),
        },
        "fleet_nodes": {
            str(k): {f: v[f] for f in ("steps", "packets_received", "loop_deviation_median")}
            for k, v in fleet.nodes.items()
        },
    }
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"Table I: fleet vs simulator over {args.seeds} seeds (min–max)")
    print(f"{'robot':>5} {'column':<12} {'fleet':>6} {'sim mean':>8} {'sim range':>13} within")
    for r in rows:
        print(
            f"{r['robot']:>5} {r['column']:<12} {r['fleet']:>6.3f} {r['sim_mean']:>8.3f} "
            f"{r['sim_min']:>6.3f}–{r['sim_max']:<6.3f} {'yes' if r['within'] else 'NO'}"
        )
    l2 = out["lambda2_second_half_median"]
    print(
        f"λ2 (median, 2nd half): fleet {l2['fleet']:.3f}, simulator {l2['sim_mean']:.3f} "
        f"({l2['sim_min']:.3f}–{l2['sim_max']:.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
