"""Run a sweep: expand the spec, skip finished runs, execute the rest, store the rows."""

from __future__ import annotations

import functools
import hashlib
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmlink import __version__
from swarmlink.errors import SwarmlinkWarning, SweepError, describe_exception
from swarmlink.sweep.executors import ExecutorKind, check_executor, make_executor
from swarmlink.sweep.runner import (
    METRIC_NAMES,
    SERIES_METRICS,
    base_row,
    result_schema,
    run_point,
)
from swarmlink.sweep.spec import RunPoint, SweepSpec, expand
from swarmlink.sweep.store import MANIFEST, ResultStore, read_manifest

__all__ = ["SweepInterrupted", "SweepResult", "default_out_dir", "plan", "run_sweep"]


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep: every finished run is stored; run again to resume."""

    def __init__(self, result: SweepResult) -> None:
        super().__init__(
            f"interrupted: {result.done} of {result.total} runs are stored in {result.out_dir}; "
            "run the same command again to resume"
        )
        self.result = result


@dataclass
class SweepResult:
    out_dir: Path
    total: int  #: runs in the spec
    skipped: int  #: already finished before this call
    ran: int  #: run by this call
    failed: int  #: of those, how many failed
    wall_s: float
    executor: str
    workers: int

    @property
    def done(self) -> int:
        return self.skipped + self.ran - self.failed


def default_out_dir(spec: SweepSpec) -> Path:
    return Path("runs") / "sweeps" / spec.name


def plan(spec: SweepSpec, spec_path: Path | None = None) -> list[RunPoint]:
    """Every run of the spec, validated (metric names included)."""
    if spec.metrics is not None:
        unknown = [m for m in spec.metrics if m not in METRIC_NAMES]
        if unknown:
            raise SweepError(
                f"{spec.name}: metrics: unknown {unknown[0]!r} (known: {', '.join(METRIC_NAMES)})"
            )
    return expand(spec, spec_path)


def _check_folder(out_dir: Path, spec: SweepSpec) -> dict[str, Any] | None:
    if out_dir.exists() and not out_dir.is_dir():
        raise SweepError(f"--out {out_dir}: is a file, not a folder")
    if not out_dir.is_dir() or not any(out_dir.iterdir()):
        return None
    if not (out_dir / MANIFEST).is_file():
        raise SweepError(f"--out {out_dir}: holds files but no sweep; choose an empty folder")
    manifest = read_manifest(out_dir)
    if manifest.get("name") != spec.name:
        raise SweepError(
            f"--out {out_dir}: holds sweep {manifest.get('name')!r}, not {spec.name!r}; "
            "choose another folder"
        )
    return manifest


def _manifest(
    spec: SweepSpec, spec_text: str, points: list[RunPoint], earlier: dict[str, Any] | None
) -> dict[str, Any]:
    if earlier is not None and earlier.get("swarmlink_version") != __version__:
        warnings.warn(
            f"the sweep folder was started with swarmlink {earlier.get('swarmlink_version')}, "
            f"this is {__version__}: finished runs are kept, their results may differ",
            SwarmlinkWarning,
            stacklevel=3,
        )
    labels: dict[int, dict[str, Any]] = {}
    for p in points:
        labels.setdefault(
            p.point_index, {"index": p.point_index, "label": p.label, "params": p.params}
        )
    return {
        "name": spec.name,
        "description": spec.description,
        "kind": "sweep",
        "swarmlink_version": __version__,
        "spec_sha256": hashlib.sha256(spec_text.encode("utf-8")).hexdigest(),
        "spec": spec_text,
        "created": (earlier or {}).get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
        "sessions": list((earlier or {}).get("sessions", [])),
        "seeds": spec.seed_values(),
        "metrics": list(spec.metrics or METRIC_NAMES),
        "series": list(SERIES_METRICS) if spec.series else [],
        "points": [labels[k] for k in sorted(labels)],
        "runs": [
            {
                "run_key": p.run_key,
                "point_index": p.point_index,
                "seed_index": p.seed_index,
                "seed": p.seed,
            }
            for p in points
        ],
        "total": len(points),
    }


def _error_row(point: RunPoint, exc: BaseException, spec: SweepSpec) -> dict[str, Any]:
    row = base_row(point, "error", f"the run did not execute: {describe_exception(exc)}")
    row["wall_s"] = math.nan
    row.update({m: math.nan for m in spec.metrics or METRIC_NAMES})
    return row


def run_sweep(
    spec: SweepSpec,
    *,
    spec_path: Path | None = None,
    spec_text: str | None = None,
    out_dir: Path | None = None,
    executor: ExecutorKind = "auto",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    limit: int | None = None,
    flush_every: int = 20,
) -> SweepResult:
    """Run every unfinished run of ``spec`` and store the rows in ``out_dir``.

    ``limit`` stops after that many runs (a partial sweep, resumable like an
    interrupted one). Ctrl-C raises :class:`SweepInterrupted` after storing every
    finished row.
    """
    check_executor(executor, address)
    out = Path(out_dir) if out_dir is not None else default_out_dir(spec)
    points = plan(spec, spec_path)
    earlier = _check_folder(out, spec)
    if spec_text is None:
        spec_text = (
            spec_path.read_text(encoding="utf-8")
            if spec_path is not None
            else spec.model_dump_json()
        )
    manifest = _manifest(spec, spec_text, points, earlier)
    store = ResultStore(out, result_schema(spec, points), manifest, flush_every=flush_every)
    finished = store.finished_keys()
    todo = [p for p in points if p.run_key not in finished]
    if limit is not None:
        todo = todo[: max(limit, 0)]
    fn = functools.partial(
        run_point,
        metrics=tuple(spec.metrics) if spec.metrics is not None else None,
        series=spec.series,
        sample_every_s=spec.sample_every_s,
        coverage_radius_m=spec.coverage_radius_m,
    )
    start = time.perf_counter()
    ran = failed = 0
    bar = task = None
    exec_ = None
    skipped = sum(1 for p in points if p.run_key in finished)
    result = SweepResult(out, len(points), skipped, 0, 0, 0.0, executor, 0)
    try:
        if todo:
            exec_ = make_executor(executor, workers, address)
            result.executor, result.workers = exec_.name, exec_.workers
            manifest["sessions"].append(
                {
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "executor": exec_.name,
                    "workers": exec_.workers,
                    "runs": len(todo),
                }
            )
            store.write_manifest()
            if progress:
                from rich.progress import (
                    BarColumn,
                    MofNCompleteColumn,
                    Progress,
                    TextColumn,
                    TimeElapsedColumn,
                    TimeRemainingColumn,
                )

                bar = Progress(
                    TextColumn("[bold]{task.description}"),
                    BarColumn(),
                    MofNCompleteColumn(),
                    TextColumn("{task.fields[failed]} failed"),
                    TimeElapsedColumn(),
                    TimeRemainingColumn(),
                    transient=True,
                )
                bar.start()
                task = bar.add_task(
                    f"{spec.name} ({exec_.name}, {exec_.workers} workers)",
                    total=len(todo),
                    failed=0,
                )
            for index, row in exec_.map_unordered(fn, todo):
                if isinstance(row, BaseException):
                    row = _error_row(todo[index], row, spec)
                ran += 1
                failed += row["status"] != "ok"
                store.add(row)
                if bar is not None:
                    bar.update(task, advance=1, failed=failed)
    except KeyboardInterrupt:
        result.ran, result.failed = ran, failed
        result.wall_s = time.perf_counter() - start
        _finish(store, manifest, bar, exec_, result)
        raise SweepInterrupted(result) from None
    except BaseException:
        result.ran, result.failed = ran, failed
        _finish(store, manifest, bar, exec_, result)
        raise
    result.ran, result.failed = ran, failed
    result.wall_s = time.perf_counter() - start
    _finish(store, manifest, bar, exec_, result)
    return result


def _finish(store, manifest, bar, exec_, result: SweepResult) -> None:
    if bar is not None:
        bar.stop()
    try:
        manifest["done"] = result.done
        manifest["failed_last_session"] = result.failed
        store.close()
    finally:
        if exec_ is not None:
            exec_.close()
