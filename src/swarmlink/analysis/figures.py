"""The field study's figures (paper Figs. 3–7, plus radio and λ2), sized for a paper column.

Every function takes loaded data and an output path *stem* (``out/alg`` writes
``out/alg.png`` and ``out/alg.pdf``) and returns the paths it wrote — an empty list when
the data it needs is absent. Figures are 3.5 in wide (one column) with 7 pt text; dense
point clouds are rasterised inside the PDF so files stay small. The x axis is the common
clock in steps (see :mod:`swarmlink.analysis.metrics`), or a robot's own iteration when
the robots' counters cannot be related. At most :data:`MAX_PANEL_ROBOTS` robots get
their own panels, :data:`MAX_TRAJECTORY_ROBOTS` a trajectory, and the distance panels
pair the first 12 robots.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from swarmlink import geo
from swarmlink.analysis import metrics
from swarmlink.logs.readers import FieldLogs, RunData

__all__ = [
    "COLUMN_WIDTH_IN",
    "MAX_PANEL_ROBOTS",
    "MAX_TRAJECTORY_ROBOTS",
    "plot_alg",
    "plot_delivery",
    "plot_lambda2",
    "plot_lej",
    "plot_neighbors",
    "plot_timing",
    "plot_trajectories",
    "save_figure",
]

COLUMN_WIDTH_IN = 3.5
MAX_PANEL_ROBOTS = 6
#: Trajectories drawn at most (large swarms: the first ones by id).
MAX_TRAJECTORY_ROBOTS = 50

_STYLE = {
    "font.size": 7,
    "axes.titlesize": 7,
    "axes.labelsize": 7,
    "xtick.labelsize": 6,
    "ytick.labelsize": 6,
    "legend.fontsize": 6,
    "lines.linewidth": 0.8,
    "axes.linewidth": 0.5,
    "grid.linewidth": 0.3,
    "xtick.major.width": 0.5,
    "ytick.major.width": 0.5,
    "savefig.dpi": 200,
    "pdf.fonttype": 42,
    "figure.constrained_layout.h_pad": 0.02,
    "figure.constrained_layout.w_pad": 0.02,
}
_ENTRIES_COLOR = "#8c564b"  # the paper's brown for neighbour-table entries


def _color(robot: int, robots: tuple[int, ...] | list[int]) -> str:
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return cycle[list(robots).index(robot) % len(cycle)] if robot in robots else "k"


def save_figure(fig: plt.Figure, stem: Path | str) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf`` and close the figure."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    fig.savefig(paths[0])
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def _x(logs: FieldLogs, robot, iteration) -> tuple[np.ndarray, str]:
    step = logs.step_of(robot, iteration)
    if np.all(np.isfinite(step)):
        return step, "step (common clock)"
    return np.asarray(iteration, dtype=np.float64), "Buzz iteration (own counter)"


def _panel_robots(robots) -> list[int]:
    return list(robots)[:MAX_PANEL_ROBOTS]


def _distance_panel(ax, data: RunData) -> bool:
    pairs = metrics.pair_distances(data)
    if pairs.empty:
        return False
    for (a, b), g in pairs.groupby(["robot_a", "robot_b"], sort=True):
        ax.plot(g["step"], g["distance_m"], label=f"{a}–{b}", rasterized=True)
    ax.set_ylabel("distance (m)")
    if pairs.groupby(["robot_a", "robot_b"]).ngroups <= 10:
        ax.legend(ncol=3, frameon=False, loc="upper left")
    ax.grid(True)
    return True


def plot_trajectories(data: RunData, stem: Path | str) -> list[Path]:
    """Trajectories, latitude, longitude, inter-robot distances and Δp (paper Fig. 3).

    From the ``tel`` logs (robots' own GPS log); a run without field logs uses the
    truth. Δp (logged vs true position) is drawn on the distance panel's right axis when
    ground truth exists.
    """
    with plt.rc_context(_STYLE):
        logs = data.field
        if logs is not None and len(logs.tel):
            tel = logs.tel
            robots = tuple(sorted(tel["robot"].unique()))
            x, xlabel = _x(logs, tel["robot"], tel["counter"])
            frame = tel.assign(x=x)
        elif data.truth is not None:
            frame = data.truth.assign(x=data.truth["step"])
            robots = tuple(sorted(frame["robot"].unique()))
            xlabel = "step"
        else:
            return []
        if len(robots) > MAX_TRAJECTORY_ROBOTS:
            robots = robots[:MAX_TRAJECTORY_ROBOTS]
            frame = frame[frame["robot"].isin(robots)]
        lat0, lon0 = float(frame["lat"].iloc[0]), float(frame["lon"].iloc[0])
        north, east = geo.north_east_m(frame["lat"], frame["lon"], lat0, lon0)
        frame = frame.assign(north=np.asarray(north), east=np.asarray(east))
        gaps = metrics.position_gap(data)
        n_rows = 5 if len(gaps) else 4
        fig, axes = plt.subplots(
            n_rows,
            1,
            layout="constrained",
            figsize=(COLUMN_WIDTH_IN, 6.2 + 0.9 * (n_rows - 4)),
            gridspec_kw={"height_ratios": [2.2, 1, 1, 1.2, 0.9][:n_rows]},
        )
        for rid, g in frame.groupby("robot", sort=True):
            c = _color(rid, robots)
            axes[0].plot(g["east"], g["north"], color=c, label=str(rid), rasterized=True)
            axes[0].plot(g["east"].iloc[0], g["north"].iloc[0], "o", color=c, ms=2.5)
            axes[1].plot(g["x"], g["lat"], color=c, rasterized=True)
            axes[2].plot(g["x"], g["lon"], color=c, rasterized=True)
        axes[0].set_xlabel(f"east of ({lat0:.5f}, {lon0:.5f}) (m)")
        axes[0].set_ylabel("north (m)")
        axes[0].set_aspect("equal", adjustable="datalim")
        if len(robots) <= 10:
            axes[0].legend(title="robot", frameon=False, ncol=min(len(robots), 5))
        axes[1].set_ylabel("latitude (°)")
        axes[2].set_ylabel("longitude (°)")
        for ax in axes[1:3]:
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
            ax.set_xlabel(xlabel)
        for ax in axes:
            ax.grid(True)
        if not _distance_panel(axes[3], data):
            axes[3].set_visible(False)
        axes[3].set_xlabel("step (common clock)")
        if len(gaps):
            for rid, g in gaps.groupby("robot", sort=True):
                axes[4].plot(
                    g["step"], g["gap_m"], lw=0.3, color=_color(rid, robots), rasterized=True
                )
            axes[4].set_ylabel("Δp log–truth (m)")
            axes[4].set_xlabel("step (common clock)")
        return save_figure(fig, stem)


def plot_timing(data: RunData, stem: Path | str) -> list[Path]:
    """Loop timing: period per step and its distribution, vs the nominal 1/rate.

    From the ROSBuzz ``time_ns`` stamps; without ROSBuzz logs, nothing is drawn.
    """
    if data.rosbuzz is None or data.rosbuzz.steps.empty:
        return []
    with plt.rc_context(_STYLE):
        steps = data.rosbuzz.steps
        robots = tuple(sorted(steps["robot"].unique()))
        nominal_ms = 1000.0 / data.nominal_rate_hz
        fig, axes = plt.subplots(2, 1, layout="constrained", figsize=(COLUMN_WIDTH_IN, 3.4))
        timing = metrics.loop_timing(data)
        for (rid, _), g in steps.groupby(["robot", "log_number"], sort=True):
            ok = np.diff(g["step"].to_numpy()) == 1
            period_ms = np.diff(g["time_ns"].to_numpy(dtype=np.float64))[ok] * 1e-6
            x = g["step"].to_numpy()[1:][ok]
            c = _color(rid, robots)
            row = timing[(timing["robot"] == rid) & (timing["source"] == "rosbuzz")]
            dev = row["rate_deviation_pct"].iat[0] if len(row) else np.nan
            axes[0].plot(x, period_ms, color=c, lw=0.4, alpha=0.8, rasterized=True)
            axes[1].hist(
                period_ms,
                bins=60,
                histtype="step",
                color=c,
                label=f"{rid}: rate {dev:+.3f} %",
            )
        for ax in axes:
            ax.grid(True)
        axes[0].axhline(nominal_ms, color="k", lw=0.5, ls="--")
        axes[0].set_xlabel("loop iteration (ROSBuzz log line)")
        axes[0].set_ylabel("period (ms)")
        axes[1].axvline(nominal_ms, color="k", lw=0.5, ls="--")
        axes[1].set_xlabel(f"period (ms); nominal {nominal_ms:g} ms")
        axes[1].set_ylabel("iterations")
        if len(robots) <= 10:
            axes[1].legend(frameon=False, title="mean rate vs nominal", loc="upper right")
        return save_figure(fig, stem)


def plot_alg(logs: FieldLogs | None, stem: Path | str) -> list[Path]:
    """Connectivity traffic (paper Fig. 5): originators heard and recentness per robot.

    Left: distinct originators heard per iteration (thin) and their 50-iteration mean;
    right: the originator counter of every received value against the receiver's step,
    one colour per originator (relayed values bounce in below the direct ones).
    """
    if logs is None or logs.alg.empty:
        return []
    with plt.rc_context(_STYLE):
        robots = _panel_robots(logs.robots)
        every = tuple(metrics._experiment_robots(logs))
        per_it = metrics.alg_iterations(logs)
        rec = metrics.alg_recentness(logs)
        fig, axes = plt.subplots(
            len(robots),
            2,
            layout="constrained",
            figsize=(COLUMN_WIDTH_IN, 1.25 * len(robots) + 0.4),
            squeeze=False,
            sharex="col",
        )
        for row, rid in enumerate(robots):
            a = per_it[per_it["robot"] == rid]
            x, xlabel = _x(logs, a["robot"], a["iteration"])
            ax = axes[row, 0]
            ax.plot(x, a["n_origins"], color="0.6", lw=0.3, rasterized=True)
            ax.plot(x, a["n_origins"].rolling(50, min_periods=1).mean(), color="k", lw=0.8)
            ax.set_ylim(-0.2, max(int(a["expected_origins"].max()) if len(a) else 1, 1) + 0.3)
            ax.set_ylabel(f"robot {rid}\norigins heard")
            ax.grid(True)
            r = rec[(rec["robot"] == rid) & rec["iteration"].notna()]
            ax = axes[row, 1]
            rx, _ = _x(logs, r["robot"], r["iteration"])
            for origin in sorted(r["origin"].unique()):
                sel = (r["origin"] == origin).to_numpy()
                ax.scatter(
                    rx[sel],
                    r["value"].to_numpy()[sel],
                    s=0.3,
                    color=_color(origin, every),
                    label=str(origin),
                    rasterized=True,
                    linewidths=0,
                )
            ax.set_ylabel("origin iteration")
            ax.grid(True)
            if 0 < r["origin"].nunique() <= 8:
                ax.legend(markerscale=8, frameon=False, loc="upper left", title="from")
            _recentness_inset(ax, rx, r, lambda o: _color(o, every))
        axes[-1, 0].set_xlabel(xlabel)
        axes[-1, 1].set_xlabel(xlabel)
        return save_figure(fig, stem)


def _recentness_inset(ax, x: np.ndarray, rec: pd.DataFrame, colors, span: int = 24) -> None:
    """Magnify ``span`` steps in the middle: relayed values arrive after newer ones."""
    ok = np.isfinite(x)
    if ok.sum() < 4:
        return
    mid = float(np.median(x[ok]))
    sel = ok & (x >= mid) & (x < mid + span)
    if not sel.any():
        return
    inset = ax.inset_axes([0.58, 0.06, 0.4, 0.4])
    origins = rec["origin"].to_numpy()
    values = rec["value"].to_numpy()
    for origin in np.unique(origins[sel]):
        pick = sel & (origins == origin)
        inset.plot(x[pick], values[pick], ".", ms=1.5, color=colors(int(origin)))
    inset.tick_params(labelsize=4, length=1.5, pad=1)
    inset.grid(True)
    ax.indicate_inset_zoom(inset, edgecolor="0.4", lw=0.4)


def plot_neighbors(data: RunData, stem: Path | str) -> list[Path]:
    """Robustness traffic (paper Fig. 6): 1- and 2-hop neighbours known vs distances.

    One panel per robot (1-hop: distinct ``secondhop`` senders this iteration; 2-hop:
    robots known within two hops, self included), then the inter-robot distances.
    """
    logs = data.field
    if logs is None or logs.rob.empty:
        return []
    with plt.rc_context(_STYLE):
        robots = _panel_robots(logs.robots)
        counts = metrics.neighbor_counts(logs)
        fig, axes = plt.subplots(
            len(robots) + 1,
            1,
            layout="constrained",
            figsize=(COLUMN_WIDTH_IN, 0.95 * len(robots) + 1.6),
            sharex=True,
        )
        xlabel = "step (common clock)"
        for ax, rid in zip(axes, robots, strict=False):
            g = counts[counts["robot"] == rid]
            x, xlabel = _x(logs, g["robot"], g["iteration"])
            ax.step(x, g["two_hop"], where="post", color="tab:purple", label="2-hop", lw=0.5)
            ax.step(x, g["one_hop"], where="post", color="tab:green", label="1-hop", lw=0.5)
            ax.set_ylabel(f"robot {rid}")
            ax.set_ylim(-0.3, len(metrics._experiment_robots(logs)) + 0.3)
            ax.grid(True)
        axes[0].legend(ncol=2, frameon=False, loc="lower left")
        if not _distance_panel(axes[-1], data):
            axes[-1].set_visible(False)
        axes[-1].set_xlabel(xlabel)
        return save_figure(fig, stem)


def plot_lej(data: RunData, stem: Path | str) -> list[Path]:
    """Coverage information (paper Fig. 7): on-board distances and table entries.

    One panel per robot: the neighbour-table distance to each neighbour (colour of the
    neighbour) and the number of table entries (brown, right axis); the last panel
    shows the true distances.
    """
    logs = data.field
    if logs is None or logs.lej_lines.empty:
        return []
    with plt.rc_context(_STYLE):
        robots = _panel_robots(logs.robots)
        every = tuple(metrics._experiment_robots(logs))
        dist = metrics.lej_distances(data)
        fig, axes = plt.subplots(
            len(robots) + 1,
            1,
            layout="constrained",
            figsize=(COLUMN_WIDTH_IN, 0.95 * len(robots) + 1.6),
            sharex=True,
        )
        xlabel = "step (common clock)"
        for ax, rid in zip(axes, robots, strict=False):
            d = dist[dist["robot"] == rid]
            for nb in sorted(d["neighbor"].unique()):
                g = d[d["neighbor"] == nb]
                x, xlabel = _x(logs, g["robot"], g["iteration"])
                ax.plot(x, g["distance_m"], color=_color(nb, every), label=f"to {nb}")
            lines = logs.lej_lines[logs.lej_lines["robot"] == rid]
            lx, _ = _x(logs, lines["robot"], lines["iteration"])
            twin = ax.twinx()
            twin.step(lx, lines["n_entries"], where="post", color=_ENTRIES_COLOR, lw=0.5)
            twin.set_ylim(-0.3, 2.2 * max(len(every) - 1, 1))
            twin.tick_params(axis="y", colors=_ENTRIES_COLOR)
            twin.set_ylabel("entries", color=_ENTRIES_COLOR)
            ax.set_ylabel(f"robot {rid}\non-board (m)")
            ax.grid(True)
            if 0 < d["neighbor"].nunique() <= 8:
                ax.legend(frameon=False, loc="upper left", ncol=3)
        if not _distance_panel(axes[-1], data):
            axes[-1].set_visible(False)
        else:
            axes[-1].set_ylabel("true (m)")
        axes[-1].set_xlabel(xlabel)
        return save_figure(fig, stem)


def plot_delivery(links: pd.DataFrame | None, stem: Path | str) -> list[Path]:
    """Packet delivery ratio against distance, overall (Wilson 95 % band) and per link."""
    if links is None or links.empty:
        return []
    with plt.rc_context(_STYLE):
        overall = metrics.delivery_vs_distance(links)
        fig, ax = plt.subplots(layout="constrained", figsize=(COLUMN_WIDTH_IN, 2.2))
        n_links = links.groupby(["sender", "receiver"]).ngroups
        if n_links <= 12:
            width = float(overall["distance_hi_m"].iat[0] - overall["distance_lo_m"].iat[0])
            per = metrics.delivery_vs_distance(links, bin_m=width, per_link=True)
            for (s, r), g in per.groupby(["sender", "receiver"], sort=True):
                ax.plot(g["distance_mid_m"], g["ratio"], lw=0.5, alpha=0.6, label=f"{s}→{r}")
        ax.fill_between(
            overall["distance_mid_m"], overall["ratio_lo"], overall["ratio_hi"], color="0.8"
        )
        ax.plot(overall["distance_mid_m"], overall["ratio"], "k.-", ms=3, label="all links")
        ax.set_xlabel("sender–receiver distance (m)")
        ax.set_ylabel("delivery ratio")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True)
        ax.legend(frameon=False, ncol=3, loc="lower left")
        return save_figure(fig, stem)


def plot_lambda2(truth: pd.DataFrame | None, stem: Path | str) -> list[Path]:
    """λ2 true vs estimated over time (law runs: robots with an estimator), with the
    min–max band of the robots' estimates; disconnected periods shaded."""
    if truth is None or truth.empty or not np.isfinite(truth["lambda2_est"]).any():
        return []
    with plt.rc_context(_STYLE):
        s = metrics.lambda2_series(truth)
        fig, ax = plt.subplots(layout="constrained", figsize=(COLUMN_WIDTH_IN, 2.2))
        ax.fill_between(s["time_s"], s["est_min"], s["est_max"], color="tab:blue", alpha=0.2)
        ax.plot(s["time_s"], s["est_median"], color="tab:blue", label="estimate (median)")
        ax.plot(s["time_s"], s["lambda2_true"], color="k", label="true λ2")
        off = (s["components"] > 1).to_numpy()
        if off.any():
            ax.fill_between(
                s["time_s"],
                0,
                1,
                where=off,
                transform=ax.get_xaxis_transform(),
                color="tab:red",
                alpha=0.15,
                label="disconnected",
            )
        ax.set_xlabel("time (s)")
        ax.set_ylabel("λ2")
        ax.grid(True)
        ax.legend(frameon=False)
        return save_figure(fig, stem)
