"""``analyze``: a run directory or a folder of field logs → metrics, Table I, figures, report.

Writes into ``out_dir``:

* ``report.md`` — the report, figures linked as files next to it;
* ``report.html`` — the same report as one self-contained file (figures embedded as
  base64 PNG data URIs);
* ``table1.csv`` — exactly ``robot,neighbor_a,neighbor_b,lacking_a,lacking_b,corr_ab,
  lacking_all`` (ratios in 0–1, one row per receiver and pair of its neighbours);
* ``metrics.json`` — every summary table (records) plus the run's metadata and the
  warnings raised while reading;
* ``<figure>.png`` / ``<figure>.pdf`` — see :mod:`swarmlink.analysis.figures`.

The CLI (``swarmlink analyze DIR [--out OUT]``, ``swarmlink demo``) calls :func:`analyze`
and :func:`print_summary`.
"""

from __future__ import annotations

import base64
import html
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from swarmlink.analysis import figures, metrics
from swarmlink.errors import LogError, SwarmlinkError
from swarmlink.logs.readers import RunData, _check_source, load

if TYPE_CHECKING:
    from rich.console import Console

__all__ = ["AnalysisResult", "analyze", "print_summary"]


@dataclass
class AnalysisResult:
    """What :func:`analyze` computed and wrote.

    Attributes:
        source: the directory analysed; ``kind``: ``"run"`` or ``"field"``.
        out_dir: where the outputs went; ``paths``: name → file written
            (``report_md``, ``report_html``, ``table1_csv``, ``metrics_json``).
        robots: robot ids.
        table1: the paper's Table I (:func:`~swarmlink.analysis.metrics.table1`).
        metrics: name → summary DataFrame (the tables of the report).
        summary: headline numbers (floats, NaN as None) for quick display.
        figures: figure name → [png, pdf] paths (only figures with data).
        warnings: every warning raised while reading and computing, as text.
        data: the loaded :class:`~swarmlink.logs.readers.RunData`.
    """

    source: Path
    kind: str
    out_dir: Path
    robots: tuple[int, ...]
    table1: pd.DataFrame
    metrics: dict[str, pd.DataFrame]
    summary: dict[str, Any]
    figures: dict[str, list[Path]]
    warnings: list[str]
    paths: dict[str, Path] = field(default_factory=dict)
    data: RunData | None = None


# -- computing ---------------------------------------------------------------------------


def _compute(data: RunData) -> tuple[dict[str, pd.DataFrame], pd.DataFrame, dict[str, Any]]:
    tables: dict[str, pd.DataFrame] = {}
    summary: dict[str, Any] = {"kind": data.kind, "robots": list(data.robots)}
    tables["loop_timing"] = metrics.loop_timing(data)
    gaps = metrics.position_gap(data)
    tables["position_gap"] = metrics.position_gap_summary(gaps)
    logs = data.field
    t1 = pd.DataFrame(columns=metrics.TABLE1_COLUMNS)
    if logs is not None:
        t1 = metrics.table1(logs)
        tables["alg_summary"] = metrics.alg_summary(logs)
        tables["rob_summary"] = metrics.rob_summary(logs)
        counts = metrics.neighbor_counts(logs)
        tables["neighbor_counts"] = (
            counts.groupby("robot")
            .agg(
                one_hop_mean=("one_hop", "mean"),
                one_hop_min=("one_hop", "min"),
                one_hop_max=("one_hop", "max"),
                two_hop_mean=("two_hop", "mean"),
                two_hop_min=("two_hop", "min"),
                two_hop_max=("two_hop", "max"),
                two_hop_entries_max=("two_hop_entries", "max"),
            )
            .reset_index()
        )
        dist = metrics.lej_distances(data)
        tables["lej_error"] = metrics.lej_error_summary(dist)
        range_m = metrics.comm_range_m(data)
        summary["true_graph_range_m"] = range_m
        tables["table_coverage"] = metrics.table_coverage(data, range_m)
        entries = metrics.table_entries(data, range_m)
        if len(entries):
            tables["table_entries"] = (
                entries.groupby("robot")
                .agg(
                    entries_mean=("n_entries", "mean"),
                    entries_min=("n_entries", "min"),
                    entries_max=("n_entries", "max"),
                    true_neighbors_mean=("n_true_neighbors", "mean"),
                    iterations_missing_one=("n_missing", lambda s: int((s > 0).sum())),
                )
                .reset_index()
            )
        tables["alg_placement"] = logs.placement
        tables["start_steps"] = (
            logs.start_step.rename("start_step").reset_index().assign(source=logs.start_source)
        )
    if data.links is not None:
        tables["delivery_vs_distance"] = metrics.delivery_vs_distance(data.links)
        if data.links.groupby(["sender", "receiver"]).ngroups <= 12:
            per_link = data.links.groupby(["sender", "receiver"])["delivered"]
            tables["delivery_per_link"] = pd.DataFrame(
                {"attempts": per_link.size(), "delivered": per_link.sum()}
            ).reset_index()
            tables["delivery_per_link"]["ratio"] = (
                tables["delivery_per_link"]["delivered"] / tables["delivery_per_link"]["attempts"]
            )
        summary["delivery_ratio"] = float(data.links["delivered"].mean())
    if data.truth is not None:
        conn = metrics.connectivity_summary(data.truth)
        tables["connectivity"] = conn
        summary.update({k: _plain(v) for k, v in conn.iloc[0].items() if k not in ("steps",)})
    timing = tables["loop_timing"]
    if len(timing):
        summary["max_rate_deviation_pct"] = float(timing["rate_deviation_pct"].abs().max())
    if "alg_summary" in tables and len(tables["alg_summary"]):
        summary["alg_mean_origins"] = float(tables["alg_summary"]["mean_origins"].mean())
        summary["alg_frac_no_message"] = float(tables["alg_summary"]["frac_no_message"].mean())
    if "lej_error" in tables and len(tables["lej_error"]):
        summary["lej_mae_m"] = float(tables["lej_error"]["mae_m"].mean())
    if len(gaps):
        summary["position_gap_median_m"] = float(gaps["gap_m"].median())
    return tables, t1, summary


#: Every file a report folder may hold: the tables and each figure as PNG and PDF.
#: An analysis removes the ones an earlier analysis left there before it writes, so a
#: report never mixes with an older one (e.g. figures kept after ``--no-figures``).
REPORT_FILES = ("table1.csv", "metrics.json", "report.md", "report.html")
FIGURE_NAMES = ("trajectories", "timing", "alg", "neighbors", "lej", "delivery", "lambda2")


def _clear_earlier_report(out: Path) -> None:
    names = [*REPORT_FILES, *(f"{f}{ext}" for f in FIGURE_NAMES for ext in (".png", ".pdf"))]
    for name in names:
        (out / name).unlink(missing_ok=True)


def _plot_all(data: RunData, out_dir: Path) -> dict[str, list[Path]]:
    jobs = {
        "trajectories": lambda stem: figures.plot_trajectories(data, stem),
        "timing": lambda stem: figures.plot_timing(data, stem),
        "alg": lambda stem: figures.plot_alg(data.field, stem),
        "neighbors": lambda stem: figures.plot_neighbors(data, stem),
        "lej": lambda stem: figures.plot_lej(data, stem),
        "delivery": lambda stem: figures.plot_delivery(data.links, stem),
        "lambda2": lambda stem: figures.plot_lambda2(data.truth, stem),
    }
    out = {}
    for name, job in jobs.items():
        paths = job(out_dir / name)
        if paths:
            out[name] = paths
    return out


def analyze(
    run_dir: Path | str, out_dir: Path | str | None = None, *, make_figures: bool = True
) -> AnalysisResult:
    """Analyse a run directory or a plain folder of field CSV logs; write the report.

    Args:
        run_dir: a ``swarmlink run`` directory, or a folder of MessagePassing CSV logs
            (``<lat>-<lon>-{alg,rob,lej,tel}-<id>.csv``, real drone logs: no truth),
            optionally with ROSBuzz ``logger_<id>_<n>.log`` files.
        out_dir: where to write (created; default ``<run_dir>/analysis``).
        make_figures: draw the figures (the slow part); False writes the tables only.

    Warnings raised while reading (bad log lines, missing files, …) are collected into
    the report and re-issued to the caller once the report is written (or, when the
    logs cannot be analysed, before the error).

    Raises:
        LogError: ``run_dir`` is not a readable folder, holds nothing to analyse, its
            ``truth.parquet`` is corrupt, or the report cannot be written (one line).
    """
    run_dir = Path(run_dir)
    _check_source(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / "analysis"
    failure: SwarmlinkError | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            data = load(run_dir)
            try:  # only once there is something to report
                out.mkdir(parents=True, exist_ok=True)
                _clear_earlier_report(out)
            except OSError as exc:
                raise LogError(
                    f"{out}: cannot create the report folder ({exc.strerror or exc}); choose "
                    "another --out"
                ) from None
            tables, t1, summary = _compute(data)
            figs = _plot_all(data, out) if make_figures else {}
        except SwarmlinkError as exc:
            failure = exc
    if failure is not None:
        for w in caught:
            warnings.warn(w.message, stacklevel=2)
        raise failure
    texts = [str(w.message) for w in caught]
    result = AnalysisResult(
        source=run_dir,
        kind=data.kind,
        out_dir=out,
        robots=data.robots,
        table1=t1,
        metrics=tables,
        summary=summary,
        figures=figs,
        warnings=texts,
        data=data,
    )
    try:
        result.paths = _write_outputs(result)
    except OSError as exc:
        raise LogError(
            f"{exc.filename or out}: cannot write the report ({exc.strerror or exc})"
        ) from None
    for w in caught:
        warnings.warn(w.message, stacklevel=2)
    return result


# -- writing -----------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """JSON-safe scalar (NaN/inf → None, numpy → Python)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is pd.NA or value is pd.NaT:
        return None
    return value


def _records(df: pd.DataFrame) -> list[dict[str, Any]]:
    return [{k: _plain(v) for k, v in row.items()} for row in df.to_dict(orient="records")]


def _fmt(value: Any, column: str) -> str:
    value = _plain(value)
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if column.startswith("corr"):
            return f"{value:+.3f}"
        if column.startswith(("lacking", "frac", "ratio", "missing", "stale")):
            return f"{value:.3f}"
        if value.is_integer() and abs(value) < 1e9:
            return str(int(value))
        return f"{value:.4g}"
    return str(value)


_TABLE_TITLES = {
    "loop_timing": "Loop timing (period statistics; deviation from the nominal rate)",
    "position_gap": "Logged position vs ground truth (Δp)",
    "alg_summary": "Connectivity traffic (alg): originators heard and recentness",
    "alg_placement": "alg lines placed in iterations (by the rob log)",
    "start_steps": "Common clock: step of each robot's counter 0",
    "rob_summary": "Robustness traffic (rob): messages received per neighbour",
    "neighbor_counts": "1-hop and 2-hop neighbours known per iteration",
    "lej_error": "Coverage (lej): on-board vs true distances",
    "table_coverage": "Neighbour table vs true neighbours",
    "table_entries": "Neighbour-table entries per iteration",
    "delivery_vs_distance": "Radio: delivery ratio vs distance",
    "delivery_per_link": "Radio: delivery ratio per link",
    "connectivity": "Connectivity and λ2 estimates",
}

_FIGURE_CAPTIONS = {
    "trajectories": "Trajectories, latitude, longitude, inter-robot distances and Δp.",
    "timing": "Loop period per iteration and its distribution (ROSBuzz timestamps).",
    "alg": "Originators heard per iteration (left) and recentness of received values "
    "(right; inset: magnified detail).",
    "neighbors": "1- and 2-hop neighbours known (self included in 2-hop) vs inter-robot distances.",
    "lej": "On-board distances per neighbour and neighbour-table entries (brown) vs the "
    "true distances (bottom).",
    "delivery": "Packet delivery ratio vs distance (grey: Wilson 95 % band).",
    "lambda2": "True λ2 vs the robots' estimates (median, min–max band).",
}

_TABLE1_HEADER = [
    "robot",
    "A",
    "B",
    "iters lacking A",
    "iters lacking B",
    "A–B corr.",
    "iters with no msg",
]


def _md_table(df: pd.DataFrame, header: list[str] | None = None) -> str:
    cols = list(df.columns)
    head = header or cols
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(row[c], c) for c in cols) + " |")
    return "\n".join(lines)


def _html_table(df: pd.DataFrame, header: list[str] | None = None) -> str:
    cols = list(df.columns)
    head = header or cols
    out = ["<table>", "<thead><tr>"]
    out += [f"<th>{html.escape(str(h))}</th>" for h in head]
    out.append("</tr></thead><tbody>")
    for _, row in df.iterrows():
        out.append(
            "<tr>" + "".join(f"<td>{html.escape(_fmt(row[c], c))}</td>" for c in cols) + "</tr>"
        )
    out.append("</tbody></table>")
    return "".join(out)


def _intro(result: AnalysisResult) -> list[str]:
    s = result.summary
    ids = ", ".join(str(r) for r in result.robots[:12]) or "none"
    if len(result.robots) > 12:
        ids += f", … ({len(result.robots)} robots)"
    kind = "simulator run" if result.kind == "run" else "field logs"
    lines = [f"Source: `{result.source}` ({kind}), robots: {ids}."]
    logs = result.data.field if result.data is not None else None
    if logs is not None:
        lines.append(
            f"Counters aligned on a common clock by **{logs.start_source}**; Table I uses "
            "each receiver's iterations while every other robot was running."
        )
    facts = []
    if s.get("max_rate_deviation_pct") is not None:
        facts.append(f"loop rate within {s['max_rate_deviation_pct']:.3f} % of nominal")
    if s.get("alg_mean_origins") is not None:
        facts.append(f"{s['alg_mean_origins']:.3f} originators heard per iteration on average")
    if s.get("lej_mae_m") is not None:
        facts.append(f"on-board distance MAE {s['lej_mae_m']:.3f} m")
    if s.get("delivery_ratio") is not None:
        facts.append(f"delivery ratio {s['delivery_ratio']:.4f}")
    if s.get("connected_fraction") is not None:
        facts.append(f"connected {100 * s['connected_fraction']:.1f} % of the time")
    if facts:
        lines.append("In short: " + "; ".join(facts) + ".")
    return lines


def _sections(result: AnalysisResult):
    """(title, table or None, header) in report order."""
    yield "Table I — Buzz iterations missing robustness messages", result.table1, _TABLE1_HEADER
    for name, title in _TABLE_TITLES.items():
        df = result.metrics.get(name)
        if df is not None and len(df):
            yield title, df, None


def _render_md(result: AnalysisResult) -> str:
    parts = ["# swarmlink analysis", "", *_intro(result), ""]
    for title, df, header in _sections(result):
        parts += [f"## {title}", ""]
        parts.append(_md_table(df, header) if len(df) else "_no data_")
        parts.append("")
    if result.figures:
        parts += ["## Figures", ""]
        for name, paths in result.figures.items():
            parts += [
                f"![{name}]({paths[0].name})",
                "",
                f"*{_FIGURE_CAPTIONS.get(name, name)}* ([PDF]({paths[1].name}))",
                "",
            ]
    parts += ["## Warnings", ""]
    parts += [f"- {w}" for w in result.warnings] or ["none"]
    return "\n".join(parts) + "\n"


_CSS = """
body{font-family:system-ui,sans-serif;max-width:60em;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:.85em;display:block;overflow-x:auto}
th,td{border:1px solid #ccc;padding:.2em .6em;text-align:right}
th{background:#f2f2f2}
figure{margin:1em 0 2em}
img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-style:italic;font-size:.9em}
code{background:#f6f6f6;padding:0 .2em}
li{font-size:.85em;font-family:monospace}
"""


def _render_html(result: AnalysisResult) -> str:
    def para(text: str) -> str:
        escaped = html.escape(text)
        # the intro uses `code` and **bold**: keep them readable
        for mark, tag in (("**", "b"), ("`", "code")):
            pieces = escaped.split(mark)
            escaped = "".join(
                p if k % 2 == 0 else f"<{tag}>{p}</{tag}>" for k, p in enumerate(pieces)
            )
        return f"<p>{escaped}</p>"

    body = ["<h1>swarmlink analysis</h1>", *(para(t) for t in _intro(result))]
    for title, df, header in _sections(result):
        body.append(f"<h2>{html.escape(title)}</h2>")
        body.append(_html_table(df, header) if len(df) else "<p><i>no data</i></p>")
    if result.figures:
        body.append("<h2>Figures</h2>")
        for name, paths in result.figures.items():
            data = base64.b64encode(paths[0].read_bytes()).decode("ascii")
            body.append(
                f'<figure id="fig-{name}"><img alt="{name}" src="data:image/png;base64,{data}">'
                f"<figcaption>{html.escape(_FIGURE_CAPTIONS.get(name, name))}</figcaption>"
                "</figure>"
            )
    body.append("<h2>Warnings</h2>")
    if result.warnings:
        body.append("<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in result.warnings))
        body.append("</ul>")
    else:
        body.append("<p>none</p>")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        "<title>swarmlink analysis</title>"
        f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )


def _write_outputs(result: AnalysisResult) -> dict[str, Path]:
    out = result.out_dir
    paths = {
        "table1_csv": out / "table1.csv",
        "metrics_json": out / "metrics.json",
        "report_md": out / "report.md",
        "report_html": out / "report.html",
    }
    result.table1[metrics.TABLE1_COLUMNS].to_csv(paths["table1_csv"], index=False)
    logs = result.data.field if result.data is not None else None
    doc = {
        "source": str(result.source),
        "kind": result.kind,
        "robots": list(result.robots),
        "summary": {k: _plain(v) for k, v in result.summary.items()},
        "table1": _records(result.table1),
        "tables": {name: _records(df) for name, df in result.metrics.items()},
        "start_source": None if logs is None else logs.start_source,
        "figures": {name: [p.name for p in ps] for name, ps in result.figures.items()},
        "warnings": result.warnings,
    }
    paths["metrics_json"].write_text(
        json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    paths["report_md"].write_text(_render_md(result), encoding="utf-8")
    paths["report_html"].write_text(_render_html(result), encoding="utf-8")
    return paths


# -- console -----------------------------------------------------------------------------


def print_summary(
    result: AnalysisResult, console: Console | None = None, max_rows: int = 30
) -> None:
    """Print Table I as a rich table (first ``max_rows`` rows), the headline numbers,
    the number of warnings and where the outputs are."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    table = Table(
        title="Table I — Buzz iterations (ratios) missing robustness (rob) messages",
        title_justify="left",
    )
    for name in _TABLE1_HEADER:
        table.add_column(name, justify="right")
    t1 = result.table1
    for _, row in t1.head(max_rows).iterrows():
        table.add_row(*(_fmt(row[c], c) for c in metrics.TABLE1_COLUMNS))
    if len(t1) > max_rows:
        table.caption = f"{len(t1) - max_rows} more rows in {result.paths.get('table1_csv')}"
    if len(t1):
        console.print(table)
    else:
        console.print("[yellow]Table I: no rob logs to compute it from[/yellow]")
    for line in _intro(result):
        console.print(line.replace("**", "").replace("`", ""), highlight=False, soft_wrap=True)
    if result.warnings:
        console.print(
            f"[yellow]{len(result.warnings)} warnings[/yellow] (listed in the report), first: "
            f"{result.warnings[0]}",
            highlight=False,
            soft_wrap=True,
        )
    for key in ("report_html", "report_md", "table1_csv", "metrics_json"):
        if key in result.paths:
            console.print(f"{key.replace('_', '.', 1)}: {result.paths[key]}", highlight=False)
