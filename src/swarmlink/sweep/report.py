"""Tables, figures and a report of a sweep folder (``swarmlink analyze SWEEP_DIR``).

Every point's metrics are aggregated over its seeds: rates (``survived``,
``final_connected``) with Wilson 95 % intervals, other metrics as mean ± a Student-t
95 % half-width; ``time_to_first_split_s`` is averaged over the runs that split. The
figures put one numeric axis of the sweep (``report.x`` in the spec, else the first
numeric axis with ≥ 3 values) on x, one panel per value of another (``report.panel``,
else the first other axis with ≤ 4 values) and one line per combination of the rest.
Time-series figures (λ2 and articulation points over time) show the mean over seeds at
a few values of x.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from swarmlink.analysis.report import _CSS
from swarmlink.errors import SweepError
from swarmlink.sweep.store import read_manifest, read_results

__all__ = ["SweepReport", "aggregate", "tolerated_fraction", "write_sweep_report"]

RATE_METRICS = ("survived", "final_connected")
_PLOTTED = (
    ("survived", "connectivity survival (fraction of runs connected throughout)"),
    ("time_to_first_split_s", "time to first split, s (runs that split)"),
    ("lambda2_final", "λ2 at the end"),
    ("articulation_points_mean", "articulation points (mean over time)"),
    ("coverage_m2_mean", "covered area, m² (mean over time)"),
)


def wilson(k: float, n: float, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k/n (NaNs for n = 0)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _mean_ci(values: np.ndarray) -> tuple[float, float, float]:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(values.mean())
    if values.size < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size))
    return mean, mean - half, mean + half


def _param_columns(manifest: dict[str, Any]) -> list[str]:
    names: list[str] = []
    for point in manifest.get("points", []):
        for key in point.get("params", {}):
            if key not in names:
                names.append(key)
    return names


def aggregate(frame: pd.DataFrame, params: list[str], metrics: list[str]) -> pd.DataFrame:
    """One row per point: runs, failed runs, and per metric ``mean``, ``lo``, ``hi``."""
    rows = []
    for index, group in frame.groupby("point_index", sort=True):
        ok = group[group["status"] == "ok"]
        row: dict[str, Any] = {"point_index": index, "label": group["label"].iloc[0]}
        row.update({p: group[p].iloc[0] for p in params if p in group})
        row["runs"] = len(ok)
        row["failed_runs"] = int((group["status"] != "ok").sum())
        for m in metrics:
            if m not in ok:
                continue
            values = ok[m].to_numpy(dtype=float)
            if m in RATE_METRICS:
                finite = values[np.isfinite(values)]
                k, n = float(finite.sum()), float(finite.size)
                mean = k / n if n else math.nan
                lo, hi = wilson(k, n)
            else:
                mean, lo, hi = _mean_ci(values)
            row[m], row[f"{m}_lo"], row[f"{m}_hi"] = mean, lo, hi
        rows.append(row)
    return pd.DataFrame(rows)


def _axes(spec_report: dict[str, Any], params: list[str], table: pd.DataFrame):
    def numeric(p: str) -> bool:
        return pd.api.types.is_numeric_dtype(table[p]) and table[p].nunique() >= 3

    x = spec_report.get("x") or next((p for p in params if numeric(p)), None)
    rest = [p for p in params if p != x]
    panel = spec_report.get("panel")
    if panel == "none":  # the spec asks for one panel: every other axis is a line
        panel = None
    elif panel is None:
        panel = next((p for p in rest if table[p].nunique() <= 4 and not numeric(p)), None)
    lines = [p for p in rest if p != panel]
    return x, panel, lines


def _short_name(param: str) -> str:
    return param.rsplit(".", 1)[-1]


def _line_label(row: pd.Series, lines: list[str]) -> str:
    if not lines:
        return "all"
    if all(p.startswith("law.") for p in lines) and len(lines) > 1:
        names = ",".join(_GREEK.get(_short_name(p), _short_name(p)) for p in lines)
        values = ",".join(
            f"{row[p]:g}" if isinstance(row[p], float) else str(row[p]) for p in lines
        )
        return f"({names}) = ({values})"
    return ", ".join(f"{_short_name(p)}={row[p]}" for p in lines)


_GREEK = {"sigma": "σ", "psi": "ψ", "zeta": "ζ"}


def tolerated_fraction(
    table: pd.DataFrame, x: str, threshold: float = 0.9, metric: str = "survived"
) -> tuple[float, float]:
    """Largest x up to which ``metric`` stays ≥ threshold at every x (point estimate),
    and the same with the Wilson lower bound (the conservative reading)."""
    ordered = table.sort_values(x)
    best = best_lo = math.nan
    ok = ok_lo = True
    for _, row in ordered.iterrows():
        ok = ok and row[metric] >= threshold
        ok_lo = ok_lo and row[f"{metric}_lo"] >= threshold
        if ok:
            best = float(row[x])
        if ok_lo:
            best_lo = float(row[x])
    return best, best_lo


@dataclass
class SweepReport:
    out_dir: Path
    table: pd.DataFrame
    tolerance: pd.DataFrame | None
    survival: pd.DataFrame | None
    figures: dict[str, Path] = field(default_factory=dict)
    paths: dict[str, Path] = field(default_factory=dict)
    runs: int = 0
    failed: int = 0
    total: int = 0
    name: str = ""
    extra_metrics: tuple[str, ...] = ()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_metrics(table, x, panel, lines, out: Path, plotted=_PLOTTED) -> dict[str, Path]:
    plt = _pyplot()
    figures: dict[str, Path] = {}
    panels = sorted(table[panel].unique()) if panel else [None]
    metrics = [(m, t) for m, t in plotted if m in table]
    if not metrics or x is None:
        return figures
    fig, axes = plt.subplots(
        len(metrics),
        len(panels),
        figsize=(4.2 * len(panels), 2.8 * len(metrics)),
        squeeze=False,
        sharex=True,
    )
    for c, pv in enumerate(panels):
        sub = table if panel is None else table[table[panel] == pv]
        groups = sub.groupby(lines, sort=True) if lines else [((), sub)]
        for _, g in groups:
            g = g.sort_values(x)
            label = _line_label(g.iloc[0], lines)
            for r, (m, title) in enumerate(metrics):
                ax = axes[r][c]
                ax.plot(g[x], g[m], marker="o", ms=3, label=label)
                ax.fill_between(g[x], g[f"{m}_lo"], g[f"{m}_hi"], alpha=0.15)
                if c == 0:
                    ax.set_ylabel(title, fontsize=8)
                if r == 0 and panel is not None:
                    ax.set_title(f"{_short_name(panel)} = {pv}", fontsize=9)
                ax.grid(alpha=0.3)
        axes[-1][c].set_xlabel(x)
    axes[0][0].legend(fontsize=7)
    figures["metrics_vs_x"] = _save(fig, out / "metrics_vs_x.png")
    return figures


def _plot_series(frame, x, panel, lines, out: Path) -> dict[str, Path]:
    plt = _pyplot()
    figures: dict[str, Path] = {}
    if "series_time_s" not in frame or x is None:
        return figures
    ok = frame[frame["status"] == "ok"]
    xs = sorted(ok[x].unique())
    picks = sorted({xs[0], xs[len(xs) // 2], xs[-1]}) if xs else []
    panels = sorted(ok[panel].unique()) if panel else [None]
    for series, title in (
        ("series_lambda2", "λ2 (mean over seeds)"),
        ("series_articulation_points", "articulation points (mean over seeds)"),
    ):
        fig, axes = plt.subplots(
            len(panels),
            len(picks),
            figsize=(4.2 * len(picks), 2.8 * len(panels)),
            squeeze=False,
            sharey=True,
        )
        for r, pv in enumerate(panels):
            for c, xv in enumerate(picks):
                ax = axes[r][c]
                sub = ok[ok[x] == xv] if panel is None else ok[(ok[x] == xv) & (ok[panel] == pv)]
                groups = sub.groupby(lines, sort=True) if lines else [((), sub)]
                for _, g in groups:
                    t = np.asarray(g["series_time_s"].iloc[0], dtype=float)
                    values = np.array(
                        [np.asarray(v, dtype=float) for v in g[series] if len(v) == t.size]
                    )
                    if values.size == 0:
                        continue
                    ax.plot(t, values.mean(axis=0), label=_line_label(g.iloc[0], lines))
                where = f"{_short_name(x)} = {xv:g}" if isinstance(xv, float) else f"{x} = {xv}"
                ax.set_title(
                    where + ("" if panel is None else f", {_short_name(panel)} = {pv}"), fontsize=9
                )
                ax.set_xlabel("time, s")
                ax.grid(alpha=0.3)
            axes[r][0].set_ylabel(title, fontsize=8)
        axes[0][0].legend(fontsize=7)
        name = series.removeprefix("series_") + "_over_time"
        figures[name] = _save(fig, out / f"{name}.png")
    return figures


def _fmt(value: Any) -> str:
    if isinstance(value, float | np.floating):
        if math.isnan(value):
            return "—"
        return f"{value:.3g}"
    return str(value)


def _md(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(str(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(row[c]) for c in cols) + " |")
    return "\n".join(lines)


def _html(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(row[c]))}</td>" for c in df.columns) + "</tr>"
        for _, row in df.iterrows()
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def write_sweep_report(
    sweep_dir: Path | str, out_dir: Path | str | None = None, *, figures: bool = True
) -> SweepReport:
    """Aggregate the sweep folder and write ``summary.csv``, ``report.md``/``.html``, figures."""
    sweep_dir = Path(sweep_dir)
    manifest = read_manifest(sweep_dir)
    frame = read_results(sweep_dir)
    if frame.empty:
        raise SweepError(f"{sweep_dir}: the sweep has no finished runs yet")
    out = Path(out_dir) if out_dir is not None else sweep_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    params = _param_columns(manifest)
    metrics = [m for m in manifest.get("metrics", []) if m in frame]
    table = aggregate(frame, params, metrics)
    spec_report = _spec_report(manifest)
    x, panel, lines = _axes(spec_report, params, table) if params else (None, None, [])
    threshold = float(spec_report.get("survival_threshold", 0.9))
    tolerance = survival = None
    if x is not None and "survived" in table:
        rows, surv_rows = [], []
        keys = [k for k in (panel, *lines) if k]
        for _, g in table.groupby(keys, sort=True) if keys else [((), table)]:
            head = g.iloc[0]
            best, best_lo = tolerated_fraction(g, x, threshold)
            base = {
                **({panel: head[panel]} if panel else {}),
                "gains/point": _line_label(head, lines),
            }
            rows.append(
                {
                    **base,
                    f"largest {x} with survival ≥ {threshold:g}": best,
                    "(by the 95 % lower bound)": best_lo,
                }
            )
            srow = dict(base)
            for _, r in g.sort_values(x).iterrows():
                srow[f"{r[x]:g}"] = (
                    f"{r['survived']:.2f} [{r['survived_lo']:.2f}, {r['survived_hi']:.2f}]"
                )
            surv_rows.append(srow)
        tolerance, survival = pd.DataFrame(rows), pd.DataFrame(surv_rows)
    report = SweepReport(
        out,
        table,
        tolerance,
        survival,
        runs=int((frame["status"] == "ok").sum()),
        failed=int((frame["status"] != "ok").sum()),
        total=int(manifest.get("total", len(frame))),
        name=str(manifest.get("name", "")),
    )
    plotted = _PLOTTED
    if spec_report.get("metrics"):
        plotted = tuple((m, m) for m in spec_report["metrics"])
        report.extra_metrics = tuple(m for m in spec_report["metrics"] if m in table)
    if figures:
        report.figures.update(_plot_metrics(table, x, panel, lines, out, plotted))
        report.figures.update(_plot_series(frame, x, panel, lines, out))
    report.paths["summary_csv"] = out / "summary.csv"
    table.to_csv(report.paths["summary_csv"], index=False)
    _write_documents(report, manifest, x)
    return report


def _spec_report(manifest: dict[str, Any]) -> dict[str, Any]:
    import tomllib

    try:
        return dict(tomllib.loads(manifest.get("spec", "")).get("report", {}))
    except tomllib.TOMLDecodeError:
        return {}


def _compact_table(report: SweepReport) -> pd.DataFrame:
    keep = ["label", "runs", "failed_runs"]
    for m in (
        *report.extra_metrics,
        "survived",
        "time_to_first_split_s",
        "lambda2_final",
        "articulation_points_mean",
        "coverage_m2_mean",
        "energy_m2_per_s",
    ):
        if m in report.table:
            keep.append(m)
    return report.table[list(dict.fromkeys(keep))]


def _write_documents(report: SweepReport, manifest: dict[str, Any], x: str | None) -> None:
    intro = (
        f"Sweep **{report.name}**: {manifest.get('description', '')}. "
        f"{report.runs} of {report.total} runs finished ok, {report.failed} failed; "
        f"{len(manifest.get('seeds', []))} seeds per point; swarmlink "
        f"{manifest.get('swarmlink_version')}. Rates with Wilson 95 % intervals, other "
        "metrics mean over seeds (95 % t-intervals in summary.csv)."
    )
    sections: list[tuple[str, pd.DataFrame]] = []
    if report.tolerance is not None:
        sections.append(("Tolerated failed fraction", report.tolerance))
        sections.append((f"Connectivity survival by {x} (95 % Wilson interval)", report.survival))
    sections.append(("Every point (means over seeds)", _compact_table(report)))
    md = [f"# swarmlink sweep: {report.name}", "", intro, ""]
    for title, df in sections:
        md += [f"## {title}", "", _md(df), ""]
    for name, path in report.figures.items():
        md += [f"![{name}]({path.name})", ""]
    report.paths["report_md"] = report.out_dir / "report.md"
    report.paths["report_md"].write_text("\n".join(md), encoding="utf-8")
    body = [f"<h1>swarmlink sweep: {html.escape(report.name)}</h1>", f"<p>{html.escape(intro)}</p>"]
    for title, df in sections:
        body += [f"<h2>{html.escape(title)}</h2>", _html(df)]
    for name, path in report.figures.items():
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        body.append(
            f'<figure><img alt="{name}" src="data:image/png;base64,{data}">'
            f"<figcaption>{name}</figcaption></figure>"
        )
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>swarmlink sweep {html.escape(report.name)}</title>"
        f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )
    report.paths["report_html"] = report.out_dir / "report.html"
    report.paths["report_html"].write_text(page, encoding="utf-8")
