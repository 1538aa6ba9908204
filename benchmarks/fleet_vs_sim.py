"""The same scenario simulated and flown as a fleet: Table I and λ2(t).

Scenario: three robots in a 12 m triangle flying the law (flooded-state λ2, gains
(2, 1, 1)) with the field study's traffic (alg, rob, lej, tel) over the field's bursty
XBee channel (Gilbert–Elliott, 1 packet in 6 lost in bursts) and the 190-byte stack,
``--duration`` seconds, with the fleet's loops: robot i's phase at i/3 of the period
(a fleet spreads its nodes' phases) and a 1 ms period jitter (real processes on an
OS's clock), which the simulator models. The simulator runs it
at ``--seeds`` seeds (its run-to-run spread); the fleet flies it at ``--fleet-seeds``
seeds (world + 3 node processes + ground, UDP on loopback, signed frames). Both kinds of
run directory are analysed by ``swarmlink analyze``'s code. Per Table I cell:

* ``within``: each fleet run's value lies within the simulator's min–max over seeds.
  If fleet and simulator draw from one distribution, a single fleet run falls outside
  the min–max of S simulator runs with probability 2 / (S + 1), so that many misses
  are expected by chance (reported as ``expected_outside``);
* ``p``: Welch's t-test of the fleet runs' mean against the simulator runs' mean
  (needs ≥ 2 fleet seeds). With 12 cells, about 0.6 cells below p = 0.05 are expected
  by chance.

Usage: ``python benchmarks/fleet_vs_sim.py [--seeds 10] [--fleet-seeds 1] [--duration 60]
[--json]``.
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
from scipy import stats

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
            # A fleet spreads its nodes' loop phases over the period and they run on the
            # OS's clock: the simulator models that (spread phases, 1 ms period jitter)
            # rather than the preset's aligned, jitter-free loops.
            "robots.loop_phase='spread'",
            "robots.period_jitter_s=0.001",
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
    parser.add_argument("--fleet-seeds", type=int, default=1)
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
        flights, lam_fleet, fleet_nodes = [], [], {}
        for seed in range(args.fleet_seeds):
            fleet_dir = Path(tmp) / f"fleet-{seed}"
            fleet = run_fleet(
                scenario(args.duration, seed),
                fleet_dir,
                duration_s=args.duration,
                takeoff_timeout_s=120.0,
                progress=False,
            )
            flights.append(table1_of(fleet_dir))
            lam_fleet.append(lambda2_of(fleet_dir))
            fleet_nodes[seed] = {
                str(k): {f: v[f] for f in ("steps", "packets_received", "loop_deviation_median")}
                for k, v in fleet.nodes.items()
            }
    stack = pd.concat(sims, keys=range(len(sims)))
    flown = pd.concat(flights, keys=range(len(flights)))
    lo, hi = stack.groupby(level=1).min(), stack.groupby(level=1).max()
    mean = stack.groupby(level=1).mean()
    rows = []
    for robot in flights[0].index:
        for col in COLUMNS:
            sim_values = stack.xs(robot, level=1)[col].to_numpy(dtype=float)
            values = flown.xs(robot, level=1)[col].to_numpy(dtype=float)
            inside = (lo.loc[robot, col] - 1e-12 <= values) & (values <= hi.loc[robot, col] + 1e-12)
            p = None
            if values.size >= 2:
                p = float(stats.ttest_ind(values, sim_values, equal_var=False).pvalue)
            rows.append(
                {
                    "robot": int(robot),
                    "column": col,
                    "fleet": float(values.mean()),
                    "fleet_runs": [float(v) for v in values],
                    "sim_mean": float(mean.loc[robot, col]),
                    "sim_min": float(lo.loc[robot, col]),
                    "sim_max": float(hi.loc[robot, col]),
                    "within": bool(inside.all()),
                    "runs_outside": int((~inside).sum()),
                    "p": p,
                }
            )
    sim_l2 = np.array([s.iloc[len(s) // 2 :].median() for s in lam_sim])
    fleet_l2 = np.array([s.iloc[len(s) // 2 :].median() for s in lam_fleet])
    outside = sum(r["runs_outside"] for r in rows)
    out = {
        "table1": rows,
        "fleet_runs_outside": outside,
        "cell_runs": len(rows) * len(flights),
        "expected_outside": len(rows) * len(flights) * 2 / (args.seeds + 1),
        "lambda2_second_half_median": {
            "fleet": float(fleet_l2.mean()),
            "fleet_runs": [float(v) for v in fleet_l2],
            "sim_min": float(sim_l2.min()),
            "sim_max": float(sim_l2.max()),
            "sim_mean": float(sim_l2.mean()),
        },
        "fleet_nodes": fleet_nodes,
    }
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(
        f"Table I: fleet ({len(flights)} seeds, mean) vs simulator over {args.seeds} seeds "
        "(min–max)"
    )
    print(
        f"{'robot':>5} {'column':<12} {'fleet':>6} {'sim mean':>8} {'sim range':>13} "
        f"{'outside':>7} {'Welch p':>7}"
    )
    for r in rows:
        p = f"{r['p']:.2f}" if r["p"] is not None else "-"
        print(
            f"{r['robot']:>5} {r['column']:<12} {r['fleet']:>6.3f} {r['sim_mean']:>8.3f} "
            f"{r['sim_min']:>6.3f}–{r['sim_max']:<6.3f} {r['runs_outside']:>7} {p:>7}"
        )
    print(
        f"fleet runs outside the simulator's range: {outside} of {out['cell_runs']} "
        f"(expected by chance if they agree: {out['expected_outside']:.1f})"
    )
    l2 = out["lambda2_second_half_median"]
    print(
        f"λ2 (median, 2nd half): fleet {l2['fleet']:.3f}, simulator {l2['sim_mean']:.3f} "
        f"({l2['sim_min']:.3f}–{l2['sim_max']:.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
