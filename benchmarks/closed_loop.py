"""The control law in the closed loop, on the robots' own λ2 estimates, over the radio.

Ghedini's four 20-robot layouts (``ghedini-2017``) and the ``dispersal`` task × estimators
(the oracle on the true graph and every decentralized one) × channels × gains, through
the 190-byte stack, plus the σ = 0 control of each (scenario, channel, gains). Each run
is 80 s at 10 Hz on one seed.

Usage::

    python benchmarks/closed_loop.py [--json] [--jobs 2] [--duration 80] [--quick]
        [--figure benchmarks/closed_loop.png]

Columns: connected = fraction of steps the true graph is connected; λ2 final / min of
the true weighted graph; est. err = median over steps t ≥ 20 s of the median over robots
of |λ̂2,i − λ2|/λ2; valid = fraction of robot-steps whose estimate was valid (u_c acts);
queue = peak FIFO length; bytes = mean packet payload; goal = mean fraction of the
start-to-goal distance covered (dispersal).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from multiprocessing import Pool

import numpy as np

from swarmlink import graph
from swarmlink.sim.build import build_channel, build_engine
from swarmlink.sim.engine import true_lambda2
from swarmlink.sim.scenario import load_scenario

ESTIMATORS = ["oracle", "flooded_state", "power_iteration", "pi_consensus"]
GAINS = {"(2,0,0)": (2.0, 0.0, 0.0), "(2,1,1)": (2.0, 1.0, 1.0)}
CONTROL = {"(2,0,0)": (0.0, 0.0, 0.0), "(2,1,1)": (0.0, 1.0, 1.0)}
#: Distance (m) at which the arena-scaled log-distance link delivers half its packets.
LOG_DISTANCE_HALF_M = 18.0


def _log_distance_overrides() -> list[str]:
    """A log-distance + 4 dB shadowing link whose 50 % range is LOG_DISTANCE_HALF_M."""
    base = [
        "radio.channel.kind=log_distance",
        "radio.channel.path_loss_exponent=3.0",
        "radio.channel.shadowing_sigma_db=4.0",
    ]
    model, _ = build_channel(load_scenario("ghedini-2017", base))
    half = model.range_for_probability(0.5)
    extra = 10.0 * 3.0 * math.log10(half / LOG_DISTANCE_HALF_M)
    return [*base, f"radio.channel.extra_loss_db={extra:.4f}"]


def channels() -> dict[str, list[str]]:
    return {
        "ideal": ["radio.channel.kind=ideal"],
        "bernoulli-10%": ["radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.1"],
        "bernoulli-30%": ["radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.3"],
        "bernoulli-50%": ["radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.5"],
        "log-distance": _log_distance_overrides(),
    }


def scenarios() -> dict[str, tuple[str, list[str]]]:
    out = {f"ghedini-{k}": ("ghedini-2017", [f"robots.ghedini_network={k}"]) for k in range(1, 5)}
    out["dispersal"] = ("dispersal", [])
    return out


def run_one(job: dict) -> dict:
    """One closed-loop run; a run that raises becomes a row with its ``error``."""
    try:
        return _run_one(job)
    except Exception as exc:  # recorded, not fatal: one bad run must not lose the rest
        return {k: job[k] for k in ("scenario", "network", "estimator", "channel", "gains")} | {
            "error": f"{type(exc).__name__}: {exc}"
        }


def _run_one(job: dict) -> dict:
    """One closed-loop run; returns its row (and the λ2 traces when asked)."""
    preset, overrides = job["preset"], job["overrides"]
    sc = load_scenario(preset, [*overrides, f"duration_s={job['duration_s']}"])
    engine = build_engine(sc)
    width = graph.weight_width(sc.law.comm_range_m, sc.law.edge_weight)
    start = engine.positions.copy()
    connected, lam_true, lam_est, errors, valid, packet = [], [], [], [], [], []
    queue_peak = 0
    t0 = time.perf_counter()
    for k in range(sc.n_steps):
        rec = engine.step()
        lam, comps = true_lambda2(engine.positions[:, :2], engine.alive, sc.law.comm_range_m, width)
        connected.append(comps == 1)
        lam_true.append(lam)
        out = engine.last_law_output
        est = out.lambda2_estimate
        finite = est[np.isfinite(est)]
        lam_est.append(float(np.median(finite)) if finite.size else float("nan"))
        if k * sc.dt_s >= 20.0 and lam > 0 and finite.size:
            errors.append(float(np.median(np.abs(finite - lam) / lam)))
        valid.append(float(np.mean(out.estimate_valid)))
        queue_peak = max(queue_peak, int(rec.pack.queue_length.max()))
        sent = rec.pack.transmitted
        if sent.any():
            packet.append(float(rec.pack.payload_bytes[sent].mean()))
    goals = engine.law.goals_m
    progress = None
    if goals is not None:
        d0 = np.linalg.norm(goals - start[:, :2], axis=1)
        d1 = np.linalg.norm(goals - engine.positions[:, :2], axis=1)
        progress = float(np.mean(1.0 - d1 / d0))
    row = {
        "scenario": job["scenario"],
        "network": job["network"],
        "estimator": job["estimator"],
        "channel": job["channel"],
        "gains": job["gains"],
        "connected_fraction": float(np.mean(connected)),
        "lambda2_final": float(lam_true[-1]),
        "lambda2_min": float(np.min(lam_true)),
        "est_median_rel_error": float(np.median(errors)) if errors else None,
        "valid_fraction": float(np.mean(valid)),
        "queue_peak": queue_peak,
        "mean_packet_bytes": float(np.mean(packet)) if packet else 0.0,
        "goal_progress": progress,
        "wall_s": time.perf_counter() - t0,
    }
    if job.get("trace"):
        row["trace"] = {"lambda2_true": lam_true, "lambda2_estimate": lam_est, "dt_s": sc.dt_s}
    return row


def jobs(duration_s: float, quick: bool) -> list[dict]:
    out = []
    chans = channels()
    scen = scenarios()
    # The headline channel first, so its rows exist early in a long run.
    chans = {
        k: chans[k]
        for k in ("bernoulli-10%", "bernoulli-50%", "ideal", "bernoulli-30%", "log-distance")
    }
    if quick:
        chans = {k: chans[k] for k in ("bernoulli-10%",)}
        scen = {k: scen[k] for k in ("ghedini-3", "dispersal")}
    for name, (preset, base) in scen.items():
        network = int(name.split("-")[1]) if name.startswith("ghedini") else 1
        for chan, chan_set in chans.items():
            for gname, (sig, psi, zeta) in GAINS.items():
                gain_set = [f"law.sigma={sig}", f"law.psi={psi}", f"law.zeta={zeta}"]
                for est in ESTIMATORS:
                    out.append(
                        {
                            "scenario": name,
                            "network": network,
                            "preset": preset,
                            "estimator": est,
                            "channel": chan,
                            "gains": gname,
                            "overrides": [*base, *chan_set, *gain_set, f"estimator.kind={est}"],
                            "duration_s": duration_s,
                            "trace": chan == "bernoulli-10%" and gname == "(2,0,0)",
                        }
                    )
                csig, cpsi, czeta = CONTROL[gname]
                out.append(
                    {
                        "scenario": name,
                        "network": network,
                        "preset": preset,
                        "estimator": "none (σ = 0)",
                        "channel": chan,
                        "gains": f"({csig:g},{cpsi:g},{czeta:g})",
                        "overrides": [
                            *base,
                            *chan_set,
                            f"law.sigma={csig}",
                            f"law.psi={cpsi}",
                            f"law.zeta={czeta}",
                        ],
                        "duration_s": duration_s,
                        "trace": False,
                    }
                )
    return out


def _fmt(value, spec: str) -> str:
    return "—" if value is None else format(value, spec)


def table(rows: list[dict]) -> str:
    head = (
        "| scenario | channel | gains | estimator | connected | λ2 final | λ2 min | est. err "
        "| valid | queue | bytes | goal |\n"
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        err = r["est_median_rel_error"]
        lines.append(
            f"| {r['scenario']} | {r['channel']} | {r['gains']} | {r['estimator']} "
            f"| {r['connected_fraction']:.3f} | {r['lambda2_final']:.3f} "
            f"| {r['lambda2_min']:.3f} | {_fmt(None if err is None else 100 * err, '.1f')}"
            f"{'' if err is None else ' %'} | {r['valid_fraction']:.2f} | {r['queue_peak']} "
            f"| {r['mean_packet_bytes']:.0f} | {_fmt(r['goal_progress'], '.2f')} |"
        )
    return "\n".join(lines)


def figure(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traced = [r for r in rows if "trace" in r and r["scenario"] in ("ghedini-3", "dispersal")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=False)
    for ax, scen in zip(axes, ("ghedini-3", "dispersal"), strict=True):
        for r in traced:
            if r["scenario"] != scen:
                continue
            tr = r["trace"]
            t = np.arange(len(tr["lambda2_true"])) * tr["dt_s"]
            (line,) = ax.plot(t, tr["lambda2_true"], lw=1.6, label=f"{r['estimator']}: true")
            if r["estimator"] != "oracle":
                ax.plot(
                    t,
                    tr["lambda2_estimate"],
                    lw=0.9,
                    ls="--",
                    color=line.get_color(),
                    label=f"{r['estimator']}: estimate (median robot)",
                )
        ax.axhline(0.2, color="k", lw=0.8, ls=":", label="ε")
        ax.set_title(f"{scen}, gains (2,0,0), Bernoulli 10 %, 190-byte stack")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("λ2")
        ax.set_ylim(0, 2.5)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--duration", type=float, default=80.0, help="simulated seconds per run")
    ap.add_argument("--quick", action="store_true", help="layout 3 + dispersal, 10 %% loss")
    ap.add_argument("--figure", default=None, help="write the λ2(t) figure (PNG) here")
    ap.add_argument(
        "--estimators", default=None, help="comma-separated subset (e.g. power_iteration)"
    )
    args = ap.parse_args(argv)
    todo = jobs(args.duration, args.quick)
    if args.estimators:
        keep = set(args.estimators.split(","))
        todo = [j for j in todo if j["estimator"] in keep]
    rows = []
    with Pool(max(args.jobs, 1)) as pool:
        for row in pool.imap(run_one, todo, chunksize=1):
            rows.append(row)
            brief = {k: v for k, v in row.items() if k != "trace"}
            print(json.dumps(brief), file=sys.stderr, flush=True)
    failed = [r for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    if args.figure:
        figure(rows, args.figure)
    for r in rows:
        r.pop("trace", None)
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
    else:
        print(table(rows))
    for r in failed:
        print(
            f"failed: {r['scenario']} {r['channel']} {r['gains']} {r['estimator']}: {r['error']}",
            file=sys.stderr,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
