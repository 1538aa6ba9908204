"""The ``swarmlink`` command line (typer + rich).

One error path for every command (:class:`_OneErrorPath`):

* an expected failure — a :class:`swarmlink.errors.SwarmlinkError` (bad scenario value,
  logs that cannot be analysed, a run directory that would be overwritten) or a bad
  command-line argument — prints one line ``error: …`` and exits with status 2;
* anything else is a bug: one line naming the exception and the file the full
  traceback was written to, exit status 1;
* Ctrl-C: ``error: interrupted``, exit status 130.

Warnings raised while a command runs are collected: swarmlink's own (log problems,
:class:`swarmlink.errors.SwarmlinkWarning`) print as ``warning: …`` lines, and any other
(numpy's RuntimeWarnings) is not shown raw but counted in one line and written to a
diagnostics file.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import tempfile
import traceback
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from typer.core import TyperGroup

from swarmlink.errors import SwarmlinkError, SwarmlinkWarning, one_line

console = Console()
err = Console(stderr=True)

#: Environment variable naming the folder for traceback and diagnostics files
#: (default: the system temporary folder).
CRASH_DIR_ENV = "SWARMLINK_CRASH_DIR"
#: At most this many ``warning:`` lines per command; the rest are counted.
MAX_WARNING_LINES = 20


def _one_line(text: str) -> str:
    return " ".join(one_line(text).split()) or "(no message)"


def _error(message: str) -> None:
    err.print(f"[red]error:[/red] {escape(_one_line(message))}", highlight=False, soft_wrap=True)


def _report_file(kind: str, body: str) -> Path | None:
    """Write ``body`` to a new ``swarmlink-<kind>-<time>-<pid>.txt``; None if impossible."""
    folder = Path(os.environ.get(CRASH_DIR_ENV) or tempfile.gettempdir())
    stamp = datetime.datetime.now().strftime("%Y%m%dT%H%M%S")
    path = folder / f"swarmlink-{kind}-{stamp}-{os.getpid()}.txt"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text(body, encoding="utf-8")
    except OSError:
        return None
    return path


def _show_warnings(caught: list[warnings.WarningMessage]) -> None:
    from swarmlink.logs.readers import LogWarning

    own: list[str] = []
    other: list[warnings.WarningMessage] = []
    for w in caught:
        if isinstance(w.message, LogWarning | SwarmlinkWarning):
            text = _one_line(str(w.message))
            if text not in own:
                own.append(text)
        else:
            other.append(w)
    for text in own[:MAX_WARNING_LINES]:
        err.print(f"[yellow]warning:[/yellow] {escape(text)}", highlight=False, soft_wrap=True)
    if len(own) > MAX_WARNING_LINES:
        err.print(f"[yellow]warning:[/yellow] {len(own) - MAX_WARNING_LINES} more warnings")
    if other:
        body = "\n".join(
            f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}" for w in other
        )
        path = _report_file("warnings", body + "\n")
        where = f" (details: {path})" if path is not None else ""
        err.print(
            f"[yellow]warning:[/yellow] {len(other)} internal numerical warning(s) while "
            f"computing; the results above may be affected{escape(where)}",
            highlight=False,
            soft_wrap=True,
        )


class _OneErrorPath(TyperGroup):
    """Runs a command with the error handling the module docstring describes."""

    def main(self, args: Any = None, prog_name: Any = None, *a: Any, **kw: Any) -> Any:
        from typer import _click

        kw["standalone_mode"] = False
        code = 0
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                rv = super().main(args, prog_name, *a, **kw)
                code = rv if isinstance(rv, int) else 0
                if code == 130:  # typer turns Ctrl-C into Exit(130)
                    _error("interrupted")
            except SwarmlinkError as exc:
                _error(str(exc))
                code = 2
            except _click.exceptions.NoArgsIsHelpError as exc:
                typer.echo(exc.format_message())
                code = 0
            except _click.exceptions.ClickException as exc:
                hint = ""
                ctx = getattr(exc, "ctx", None)
                if ctx is not None:
                    hint = f" (see '{ctx.command_path} --help')"
                _error(exc.format_message() + hint)
                code = 2
            except (KeyboardInterrupt, typer.Abort):
                _error("interrupted")
                code = 130
            except BrokenPipeError:
                # `swarmlink … | head`: the reader left; nothing more to say.
                sys.stderr = open(os.devnull, "w")
                code = 1
            except Exception as exc:
                path = _report_file("traceback", traceback.format_exc())
                where = (
                    f"full traceback in {path}"
                    if path is not None
                    else "the traceback could not be written"
                )
                _error(
                    f"internal error {type(exc).__name__}: {_one_line(str(exc))[:200]} "
                    f"(a bug in swarmlink; {where})"
                )
                code = 1
            _show_warnings(caught)
        sys.exit(code)


app = typer.Typer(
    cls=_OneErrorPath,
    help="Decentralized connectivity control of robot swarms over lossy radios.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _load(scenario: str, overrides: list[str] | None, seed: int | None):
    from swarmlink.sim.scenario import load_scenario

    sets = list(overrides or [])
    if seed is not None:
        sets.append(f"seed={seed}")
    return load_scenario(scenario, sets)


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
    """List the scenario presets and the sweep specs shipped with swarmlink."""
    from swarmlink.sim.scenario import list_presets

    table = Table(title="Scenario presets (swarmlink run NAME)", title_justify="left")
    table.add_column("name", style="cyan", no_wrap=True)
    table.add_column("description")
    for name, description in list_presets():
        table.add_row(name, description)
    console.print(table)
    from swarmlink.sweep.spec import list_shipped_specs

    specs = Table(title="Sweep and tune specs (swarmlink sweep / tune NAME)", title_justify="left")
    specs.add_column("name", style="cyan", no_wrap=True)
    specs.add_column("description")
    for name, description in list_shipped_specs():
        specs.add_row(name, description)
    console.print(specs)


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
    force: Annotated[
        bool, typer.Option("--force", help="Replace a run already in the run directory")
    ] = False,
    threads: Annotated[
        int,
        typer.Option(
            "--threads",
            min=1,
            max=256,
            help=(
                "Threads for the law's 2-hop pass (beside the estimator from 2) and the "
                "channel's neighbour pairs (same results; pays from ~10 000 robots)"
            ),
        ),
    ] = 1,
) -> None:
    """Simulate a scenario and write its run directory (truth, radio, field logs, summary)."""
    from swarmlink._memory import KEEP_FREED_MIN_ROBOTS, keep_freed_memory
    from swarmlink.sim.build import scenario_warnings
    from swarmlink.sim.run import run_scenario

    sc = _load(scenario, set_, seed)
    if sc.robots.count >= KEEP_FREED_MIN_ROBOTS:
        # This process runs one simulation: keeping freed memory for the next step
        # (glibc) makes a large swarm's steps faster (swarmlink._memory).
        keep_freed_memory()
    for line in scenario_warnings(sc):
        err.print(f"[yellow]warning:[/yellow] {escape(line)}", highlight=False, soft_wrap=True)
    out_dir = out if out is not None else _default_run_dir(sc.name)
    result = run_scenario(sc, out_dir, progress=not quiet, force=force, threads=threads)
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
    """Analyse logs: Table I, message counts and recentness, distances, report files.

    A sweep folder (``swarmlink sweep``) gets the sweep's report instead.
    """
    from swarmlink.analysis import analyze as run_analysis
    from swarmlink.analysis import print_summary
    from swarmlink.sweep.store import MANIFEST

    try:
        is_sweep = (directory / MANIFEST).is_file()
    except OSError:  # a path the OS refuses: the log reader's error says so
        is_sweep = False
    if is_sweep:
        from swarmlink.sweep.report import write_sweep_report

        _print_sweep_report(write_sweep_report(directory, out, figures=not no_figures))
        return

    result = run_analysis(directory, out, make_figures=not no_figures)
    print_summary(result, console)
    console.print(f"report: [bold]{result.paths.get('report_html', result.out_dir)}[/bold]")


def _print_sweep_report(report) -> None:
    if report.tolerance is not None:
        table = Table(title="Tolerated failed fraction", title_justify="left")
        for col in report.tolerance.columns:
            table.add_column(str(col), justify="right")
        for _, row in report.tolerance.iterrows():
            table.add_row(*(f"{v:.2g}" if isinstance(v, float) else str(v) for v in row))
        console.print(table)
    console.print(
        f"{report.runs} of {report.total} runs ok, {report.failed} failed · report: "
        f"[bold]{report.paths['report_html']}[/bold]"
    )


@app.command()
def sweep(
    spec: Annotated[
        str, typer.Argument(help="Sweep spec: a TOML file or a shipped spec (failure-study)")
    ],
    executor: Annotated[
        str,
        typer.Option(
            "--executor", help="local (process pool), dask, or auto (dask when installed)"
        ),
    ] = "auto",
    address: Annotated[
        str | None,
        typer.Option("--address", help="Dask scheduler address (default: a local cluster)"),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, max=4096, help="Worker processes (default: cores)"),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Sweep folder (default runs/sweeps/<name>)")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Extra base override for every run (repeatable)"),
    ] = None,
    limit: Annotated[
        int | None,
        typer.Option("--limit", min=0, help="Run at most this many (resume to continue)"),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar or tables")] = False,
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Do not write the report at the end")
    ] = False,
) -> None:
    """Run a sweep: scenario fields × seeds, resumable, on a process pool or Dask."""
    from swarmlink.sweep import SweepInterrupted, load_spec, run_sweep
    from swarmlink.sweep.report import write_sweep_report

    spec_obj, path = load_spec(spec, set_)
    text = path.read_text(encoding="utf-8")
    if set_:
        text += "\n# --set " + " --set ".join(set_) + "\n"
    try:
        result = run_sweep(
            spec_obj,
            spec_path=path,
            spec_text=text,
            out_dir=out,
            executor=executor,  # type: ignore[arg-type]
            workers=workers,
            address=address,
            progress=not quiet,
            limit=limit,
        )
    except SweepInterrupted as exc:
        err.print(escape(str(exc)), highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    if result.ran:
        line = (
            f"{spec_obj.name}: {result.ran} runs in {result.wall_s:.1f} s "
            f"({result.executor}, {result.workers} workers), {result.skipped} already done, "
            f"{result.failed} failed · {result.done} of {result.total} stored in "
            f"{result.out_dir}"
        )
    else:
        line = (
            f"{spec_obj.name}: nothing to run · {result.done} of {result.total} stored in "
            f"{result.out_dir}"
        )
    if quiet:
        typer.echo(
            json.dumps(
                {
                    "out": str(result.out_dir),
                    "done": result.done,
                    "total": result.total,
                    "failed": result.failed,
                }
            )
        )
        return
    console.print(line)
    if not no_report and result.done:
        _print_sweep_report(write_sweep_report(result.out_dir))


@app.command()
def tune(
    spec: Annotated[
        str,
        typer.Argument(help="Tune spec: a TOML file with [tune], or a shipped one (tune-gains)"),
    ],
    executor: Annotated[
        str, typer.Option("--executor", help="local (process pool), dask, or auto")
    ] = "auto",
    address: Annotated[str | None, typer.Option("--address", help="Dask scheduler address")] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, max=4096, help="Worker processes (default: cores)"),
    ] = None,
    trials: Annotated[
        int | None,
        typer.Option(
            "--trials", min=1, max=100_000, help="Complete trials wanted (default: the spec's)"
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Study folder (default runs/tune/<name>)")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Extra base override for every run (repeatable)"),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar")] = False,
) -> None:
    """Tune gains with Optuna (multi-objective), resumable; writes trials and a Pareto plot."""
    from swarmlink.sweep import load_spec
    from swarmlink.sweep.tune import run_tune

    spec_obj, path = load_spec(spec, set_)
    result = run_tune(
        spec_obj,
        spec_path=path,
        out_dir=out,
        executor=executor,  # type: ignore[arg-type]
        workers=workers,
        address=address,
        trials=trials,
        progress=not quiet,
    )
    if len(result.pareto):
        table = Table(title=f"{spec_obj.name}: Pareto-optimal trials", title_justify="left")
        cols = [c for c in result.pareto.columns if c not in ("state", "pareto")]
        for col in cols:
            table.add_column(str(col), justify="right")
        for _, row in result.pareto.iterrows():
            table.add_row(
                *(f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c]) for c in cols)
            )
        console.print(table)
    complete = int((result.trials["state"] == "COMPLETE").sum()) if len(result.trials) else 0
    console.print(
        f"{result.ran} trials run in {result.wall_s:.1f} s, {complete} complete · "
        f"[bold]{result.paths['pareto_png']}[/bold], {result.paths['trials_csv']}"
    )


_TRANSPORT_HELP = "The air between nodes and world: udp or zenoh"


@app.command()
def fleet(
    scenario: Annotated[str, typer.Argument(help="Preset name or scenario TOML file")],
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a field (repeatable)")
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default runs/<name>-fleet)")
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", min=0.1, help="Flight time, s (default: duration_s)"),
    ] = None,
    live: Annotated[bool, typer.Option("--live", help="Show the ground station's view")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an earlier run there")] = False,
    transport: Annotated[str, typer.Option("--transport", help=_TRANSPORT_HELP)] = "udp",
    node_start: Annotated[
        str,
        typer.Option(
            "--node-start",
            help="fork: nodes forked from one process that loaded the robot program once "
            "(Linux); spawn: a fresh interpreter each; auto: fork where available",
        ),
    ] = "auto",
) -> None:
    """Fly a scenario as a fleet: a world process, one node process per robot, a ground station.

    Writes a run directory in the simulator's format (truth from the world, field logs
    from the nodes): ``swarmlink analyze`` reads it unchanged.
    """
    from swarmlink.fleet.air import check_air_kind
    from swarmlink.fleet.launch import check_node_start, run_fleet
    from swarmlink.logs.rundir import run_directory

    check_air_kind(transport)
    check_node_start(node_start)
    sc = _load(scenario, set_, None)
    out_dir = out if out is not None else _default_run_dir(f"{sc.name}-fleet")
    console.print(
        f"flying [bold]{sc.name}[/bold] as a fleet: {sc.robots.count} node processes "
        f"over {transport}"
    )
    with run_directory(out_dir, force=force) as stage:
        result = run_fleet(
            sc, stage, duration_s=duration, live=live, transport=transport, node_start=node_start
        )
    nodes = result.summary["nodes"]
    table = Table(title=f"{sc.name}: nodes", title_justify="left")
    for col in ("robot", "steps", "loop dev. median", "p99", "sent", "received", "rejected", "CPU"):
        table.add_column(col, justify="right")
    for robot, n in sorted(nodes.items()):
        table.add_row(
            str(robot),
            str(n["steps"]),
            f"{(n['loop_deviation_median'] or 0):.2%}",
            f"{(n['loop_deviation_p99'] or 0):.2%}",
            str(n["packets_sent"]),
            str(n["packets_received"]),
            str(sum(n["rejected"].values())),
            f"{(n['cpu_fraction'] or 0):.0%}",
        )
    console.print(table)
    verdict = result.summary["timing"]["verdict"]
    style = "green" if result.summary["timing"]["held"] else "yellow"
    console.print(f"[{style}]{escape(verdict)}[/{style}]", highlight=False, soft_wrap=True)
    console.print(f"run directory: [bold]{out_dir}[/bold] (swarmlink analyze {out_dir})")


@app.command()
def node(
    scenario: Annotated[str, typer.Argument(help="Preset name or scenario TOML file")],
    robot_id: Annotated[int, typer.Option("--id", help="Which robot this process is")],
    air: Annotated[
        str | None,
        typer.Option("--air", help="The world's air endpoint host:port (default 127.0.0.1:14550)"),
    ] = None,
    transport: Annotated[
        str | None, typer.Option("--transport", help=f"{_TRANSPORT_HELP} (default udp)")
    ] = None,
    radio: Annotated[
        str | None,
        typer.Option(
            "--radio",
            help="No world: a real radio, xbee:PORT or xbee:PORT@BAUD (needs --autopilot)",
        ),
    ] = None,
    autopilot: Annotated[
        str | None,
        typer.Option(
            "--autopilot", help="With --radio: the flight controller's MAVLink UDP host:port"
        ),
    ] = None,
    sysid: Annotated[
        int | None,
        typer.Option("--sysid", help="With --radio: its MAVLink system id (default: index + 1)"),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Where to write its logs")] = None,
    duration: Annotated[float, typer.Option("--duration", help="Seconds to run")] = 1e6,
    control_port: Annotated[int, typer.Option("--control-port", help="Ground link port")] = 0,
    ground: Annotated[
        str | None, typer.Option("--ground", help="Ground station host:port for status")
    ] = None,
    no_autostart: Annotated[
        bool, typer.Option("--no-autostart", help="Wait for the ground station's commands")
    ] = False,
    loop_phase_ms: Annotated[
        float | None,
        typer.Option(
            "--loop-phase-ms",
            help="Start loops at this offset (ms) within the period on the host's clock: "
            "nodes sharing a host spread theirs (swarmlink fleet gives robot i i/N of it)",
        ),
    ] = None,
) -> None:
    """Run one robot as its own process (key: $SWARMLINK_SWARM_KEY or _FILE).

    It flies in a world's air (--air, --transport), or with --radio and --autopilot
    through a real radio to its neighbours and a real flight controller, without a world.
    """
    from swarmlink.fleet.air import check_air_kind, parse_radio
    from swarmlink.fleet.launch import _address, node_main

    radio_spec = parse_radio(radio) if radio is not None else None
    if transport is not None:
        check_air_kind(transport)
    sc = _load(scenario, None, None)
    period_ms = 1e3 / sc.loop_rate_hz
    if loop_phase_ms is not None and not 0 <= loop_phase_ms < period_ms:
        raise SwarmlinkError(
            f"--loop-phase-ms {loop_phase_ms:g}: must lie in [0, {period_ms:g}) (the loop period)"
        )
    summary = node_main(
        sc,
        robot_id=robot_id,
        air=_address(air, "--air") if air is not None else None,
        transport=transport,
        radio=radio_spec,
        autopilot=_address(autopilot, "--autopilot") if autopilot is not None else None,
        sysid=sysid,
        out=out,
        duration_s=duration,
        control_port=control_port,
        ground=_address(ground, "--ground") if ground else None,
        autostart=not no_autostart,
        loop_phase_s=None if loop_phase_ms is None else loop_phase_ms / 1e3,
    )
    typer.echo(json.dumps(summary))


@app.command()
def world(
    scenario: Annotated[str, typer.Argument(help="Preset name or scenario TOML file")],
    air_port: Annotated[
        int, typer.Option("--air-port", help="The air's port (UDP, or tcp for zenoh)")
    ] = 14550,
    mavlink_base_port: Annotated[
        int, typer.Option("--mavlink-base-port", help="Autopilot of robot k: this + k")
    ] = 14600,
    out: Annotated[
        Path | None, typer.Option("--out", help="Where to write truth.parquet, links.parquet")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Seconds (default: until Ctrl-C)")
    ] = None,
    transport: Annotated[str, typer.Option("--transport", help=_TRANSPORT_HELP)] = "udp",
) -> None:
    """Simulate the vehicles' flight controllers (MAVLink over UDP) and the air between nodes.

    The air is a UDP socket on --air-port, or (--transport zenoh) a Zenoh session
    listening on tcp/127.0.0.1:PORT that the nodes connect to.
    """
    from swarmlink.fleet.air import check_air_kind
    from swarmlink.fleet.launch import world_main

    check_air_kind(transport)
    sc = _load(scenario, None, None)
    world_main(
        sc,
        air_port=air_port,
        mavlink_base_port=mavlink_base_port,
        out=out,
        duration_s=duration,
        transport=transport,
    )


@app.command()
def ground(
    nodes: Annotated[list[str], typer.Argument(help="The nodes' control sockets, host:port each")],
    command: Annotated[
        str | None,
        typer.Option("--command", help="takeoff, start, stop, land, override, release"),
    ] = None,
    target: Annotated[
        int | None, typer.Option("--target", help="One robot id (default: all)")
    ] = None,
    velocity: Annotated[
        str | None, typer.Option("--velocity", help="override: east,north[,up] m/s")
    ] = None,
    port: Annotated[
        int, typer.Option("--port", help="This station's port (the nodes' --ground)")
    ] = 0,
    watch: Annotated[float, typer.Option("--watch", help="Show the live view for s seconds")] = 0.0,
) -> None:
    """Ground station: send a command to all robots or one, and/or watch their status."""
    from swarmlink.fleet.ground import GroundStation, status_table
    from swarmlink.fleet.launch import _address

    station = GroundStation.for_fleet(port=port)
    try:
        for node_addr in nodes:
            station.link.transport.add_peer(_address(node_addr))
        if command is not None:
            fields = {}
            if command == "override":
                if velocity is None:
                    raise SwarmlinkError("--command override needs --velocity east,north[,up]")
                try:
                    fields["v"] = [float(x) for x in velocity.split(",")]
                except ValueError:
                    raise SwarmlinkError(f"--velocity {velocity!r}: expected numbers") from None
            try:
                station.send(command, "all" if target is None else target, **fields)
            except ValueError as exc:
                raise SwarmlinkError(f"--command: {exc}") from None
        if watch > 0:
            station.watch(watch, live=True)
        else:
            station.poll(0.6)
            console.print(status_table(station.status))
    finally:
        station.close()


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
    from swarmlink.analysis import analyze as run_analysis
    from swarmlink.analysis import print_summary
    from swarmlink.logs.rundir import check_run_directory
    from swarmlink.sim.run import run_scenario

    sc = _load("field-study", [], None)
    check_run_directory(out, force=True)  # before the first line is printed
    console.print(f"simulating [bold]{sc.name}[/bold]: {sc.description}")
    # The demo's folder is its own: a demo run there before is replaced (atomically).
    result = run_scenario(sc, out, force=True)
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


def _default_run_dir(name: str) -> Path:
    """``runs/<name>``; a name that would leave ``runs/`` is an error, never a path."""
    base = Path("runs")
    target = base / name
    if not name or Path(name).is_absolute() or target.resolve().parent != base.resolve():
        raise SwarmlinkError(
            f"scenario name {name!r}: cannot be a folder name under runs/ (use --out)"
        )
    return target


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
    result = run_scenario(sc, out, force=True)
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
