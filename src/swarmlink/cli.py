"""The ``swarmlink`` command line (typer + rich)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    help="Decentralized connectivity control of robot swarms over lossy radios.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
err_console = Console(stderr=True)
err = Console(stderr=True)


def _load(scenario: str, overrides: list[str] | None, seed: int | None):
    from swarmlink.sim.scenario import ScenarioError, load_scenario

    sets = list(overrides or [])
    if seed is not None:
        sets.append(f"seed={seed}")
    try:
        return load_scenario(scenario, sets)
    except ScenarioError as exc:
        err.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None


def _summary_table(summary: dict, title: str) -> Table:
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column("metric", style="cyan")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if isinstance(value, float):
            text = f"{value:.4g}"
        else:
            text = "—" if value is None else str(value)
        table.add_row(key, text)
    return table


@app.command()
def version() -> None:
    """Print the swarmlink version."""
    from swarmlink import __version__

    typer.echo(__version__)


@app.command()
def scenarios() -> None:
    """List the scenario presets shipped with swarmlink."""
    from swarmlink.sim.scenario import list_presets

    table = Table(title="Scenario presets (swarmlink run NAME)", title_justify="left")
    table.add_column("name", style="cyan", no_wrap=True)
    table.add_column("description")
    for name, description in list_presets():
        table.add_row(name, description)
    console.print(table)


@app.command()
def run(
    scenario: Annotated[str, typer.Argument(help="Preset name or path to a scenario TOML file")],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a field: --set robots.count=100 (repeatable)"),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default runs/<scenario name>)")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Override the scenario seed")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar or table")] = False,
) -> None:
    """Simulate a scenario and write its run directory (truth, radio, field logs, summary)."""
    from swarmlink.sim.build import scenario_warnings
    from swarmlink.sim.run import run_scenario

    sc = _load(scenario, set_, seed)
    for line in scenario_warnings(sc):
        err_console.print(f"warning: {line}")
    out_dir = out if out is not None else Path("runs") / sc.name
    result = run_scenario(sc, out_dir, progress=not quiet)
    if quiet:
        typer.echo(json.dumps({"out": str(out_dir), "steps_per_s": result.summary["steps_per_s"]}))
        return
    console.print(_summary_table(result.summary, f"{sc.name}: summary"))
    console.print(f"run directory: [bold]{out_dir}[/bold]")


@app.command()
def analyze(
    directory: Annotated[
        Path, typer.Argument(help="A run directory, or a folder of field CSV logs")
    ],
    out: Annotated[
        Path | None, typer.Option("--out", help="Report directory (default DIR/analysis)")
    ] = None,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Tables only (faster)")] = False,
) -> None:
    """Analyse logs: Table I, message counts and recentness, distances, report files."""
    import warnings

    from swarmlink.analysis import analyze as run_analysis
    from swarmlink.analysis import print_summary

    if not directory.exists():
        err.print(f"[red]error:[/red] {directory}: no such directory", soft_wrap=True)
        raise typer.Exit(2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = run_analysis(directory, out, make_figures=not no_figures)
    for w in caught:
        err.print(f"[yellow]warning:[/yellow] {w.message}", highlight=False, soft_wrap=True)
    print_summary(result, console)
    console.print(f"report: [bold]{result.paths.get('report_html', result.out_dir)}[/bold]")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Where to write the run and report")] = Path(
        "runs/demo"
    ),
    law: Annotated[
        bool,
        typer.Option("--law", help="Instead: the control law on Ghedini's layout, λ2 over time"),
    ] = False,
) -> None:
    """Simulate the field study (3 drones, 350 s, XBee stack) and analyse it like the paper.

    Writes the run directory and a report (Table I, figures) and prints Table I next to
    the paper's. ``--law`` runs the control law on Ghedini's 20-robot layout instead and
    prints the robots' λ2 estimates against the true λ2.
    """
    if law:
        _demo_law(out)
        return
    import warnings

    from swarmlink.analysis import analyze as run_analysis
    from swarmlink.analysis import print_summary
    from swarmlink.sim.run import run_scenario

    sc = _load("field-study", [], None)
    console.print(f"simulating [bold]{sc.name}[/bold]: {sc.description}")
    result = run_scenario(sc, out)
    with warnings.catch_warnings():
        # The report lists them (print_summary shows the count and the first).
        warnings.simplefilter("ignore")
        report = run_analysis(out, out / "report")
    print_summary(report, console)
    paper = Table(title="The paper's Table I (field, 3 drones)", title_justify="left")
    for name in ("robot", "lacking A", "lacking B", "A–B corr.", "no message"):
        paper.add_column(name, justify="right")
    for row in PAPER_TABLE1:
        paper.add_row(*row)
    console.print(paper)
    s = result.summary
    console.print(
        f"{s['steps']} steps in {s['wall_s']:.1f} s · delivery ratio {s['delivery_ratio']:.3f}"
    )
    console.print(f"run directory: [bold]{out}[/bold]")
    console.print(f"report: [bold]{report.paths.get('report_html', report.out_dir)}[/bold]")


PAPER_TABLE1 = (
    ("mars", "0.240", "0.266", "−0.115", "0.088"),
    ("pluto", "0.265", "0.255", "+0.129", "0.051"),
    ("valmiki", "0.236", "0.308", "+0.131", "0.052"),
)


def _demo_law(out: Path) -> None:
    import numpy as np
    import pyarrow.parquet as pq

    from swarmlink.sim.run import run_scenario

    sc = _load("ghedini-2017", [], None)
    result = run_scenario(sc, out)
    table = pq.read_table(
        out / "truth.parquet",
        columns=["step", "time_s", "lambda2_est", "estimate_valid", "lambda2_true"],
    )
    step = table.column("step").to_numpy()
    time_s = table.column("time_s").to_numpy()
    est = table.column("lambda2_est").to_numpy()
    valid = table.column("estimate_valid").to_numpy()
    true = table.column("lambda2_true").to_numpy()
    view = Table(
        title=(
            f"ghedini-2017: λ2 over time (20 robots, R = 16 m, gains σ=2 ψ=1 ζ=1, "
            f"{sc.estimator.kind} over the {sc.radio.stack.payload_budget_bytes}-byte stack)"
        ),
        title_justify="left",
    )
    columns = ("t [s]", "true λ2", "median est.", "min est.", "max est.", "median rel. err")
    for name in (*columns, "valid"):
        view.add_column(name, justify="right")
    every = round(5.0 * sc.loop_rate_hz)
    for k in np.unique(step)[::every]:
        sel = step == k
        lam = float(true[sel][0])
        e = est[sel][np.isfinite(est[sel])]
        if e.size == 0:
            view.add_row(f"{time_s[sel][0]:.1f}", f"{lam:.4f}", "—", "—", "—", "—", "0 %")
            continue
        rel = float(np.median(np.abs(e - lam) / lam)) if lam > 0 else float("nan")
        view.add_row(
            f"{time_s[sel][0]:.1f}",
            f"{lam:.4f}",
            f"{np.median(e):.4f}",
            f"{e.min():.4f}",
            f"{e.max():.4f}",
            f"{rel:.1%}",
            f"{np.mean(valid[sel]):.0%}",
        )
    console.print(view)
    s = result.summary
    console.print(
        f"connected {s['connected_fraction']:.0%} of the time · final λ2 = "
        f"{s['final_lambda2']:.4f} · delivery ratio {s['delivery_ratio']:.3f} · "
        f"{s['steps_per_s']:.0f} steps/s"
    )
    console.print(f"run directory: [bold]{out}[/bold]")


if __name__ == "__main__":  # pragma: no cover
    app()
