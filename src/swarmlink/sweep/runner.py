"""One sweep run as a pure function, and the result rows' schema.

:func:`run_point` maps a :class:`~swarmlink.sweep.spec.RunPoint` (which carries its fully
resolved scenario) to one result row. It runs anywhere swarmlink is installed — a local
process, a Dask worker on another machine — and never raises: a run that fails is a row
with ``status = "error"`` and the error's one-line description.
"""

from __future__ import annotations

import math
import os
import socket
import time
import tomllib
import warnings
from typing import Any

import pyarrow as pa

from swarmlink.errors import describe_exception
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import scenario_from_dict
from swarmlink.sweep.metrics import SCALAR_METRICS, SERIES_METRICS, RunMetrics
from swarmlink.sweep.spec import RunPoint, SweepSpec

__all__ = [
    "METRIC_NAMES",
    "SUMMARY_METRICS",
    "TIMING_COLUMNS",
    "result_schema",
    "run_point",
]

#: Numbers of ``summary.json`` a row keeps (see :func:`swarmlink.sim.run.run_scenario`).
SUMMARY_METRICS = (
    "connected_fraction",
    "final_lambda2",
    "lambda2_median_rel_error",
    "estimate_valid_fraction",
    "delivery_ratio",
    "messages_sent",
    "rejected_oversize",
    "dropped_queue_full",
    "queue_peak",
    "failed_robots",
    "estimator_diverged_robots",
    "goal_progress",
)
METRIC_NAMES = (*SUMMARY_METRICS, *SCALAR_METRICS)
#: Columns that depend on the machine, not on the run: excluded when comparing results.
TIMING_COLUMNS = ("wall_s", "worker")


def _number(value: Any) -> float:
    if value is None:
        return math.nan
    return float(value)


def base_row(point: RunPoint, status: str = "ok", error: str | None = None) -> dict[str, Any]:
    """The columns of a row that name the run (its key, point, seed, parameters, status)."""
    return {
        "run_key": point.run_key,
        "point_index": point.point_index,
        "seed_index": point.seed_index,
        "seed": point.seed,
        "label": point.label,
        **point.params,
        "status": status,
        "error": error,
    }


def run_point(
    point: RunPoint,
    *,
    metrics: tuple[str, ...] | None = None,
    series: bool = True,
    sample_every_s: float = 1.0,
    coverage_radius_m: float | None = None,
) -> dict[str, Any]:
    """Run one point and return its row (never raises for a failed run)."""
    start = time.perf_counter()
    row = base_row(point)
    keep = metrics if metrics is not None else METRIC_NAMES
    try:
        scenario = scenario_from_dict(tomllib.loads(point.scenario_toml))
        observer = RunMetrics(
            scenario, sample_every_s=sample_every_s, coverage_radius_m=coverage_radius_m
        )
        with warnings.catch_warnings():
            # A sweep's runs report through their rows (estimator_diverged_robots …).
            warnings.simplefilter("ignore")
            result = run_scenario(scenario, progress=False, observer=observer)
        values = {**result.summary, **observer.result()}
        row.update({name: _number(values.get(name)) for name in keep})
        if series:
            row.update({name: values[name] for name in SERIES_METRICS})
    except Exception as exc:  # a failed run is a row, not the end of the sweep
        row["status"] = "error"
        row["error"] = describe_exception(exc)
        row.update({name: math.nan for name in keep})
        if series:
            row.update({name: [] for name in SERIES_METRICS})
    row["wall_s"] = time.perf_counter() - start
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def _param_type(values: list[Any]) -> pa.DataType:
    if all(isinstance(v, bool) for v in values):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return pa.float64()
    if all(isinstance(v, str) for v in values):
        return pa.string()
    raise TypeError("mixed types")


def result_schema(spec: SweepSpec, points: list[RunPoint]) -> pa.Schema:
    """The Parquet schema of the sweep's rows (parameter columns typed from their values)."""
    fields = [
        pa.field("run_key", pa.string()),
        pa.field("point_index", pa.int64()),
        pa.field("seed_index", pa.int64()),
        pa.field("seed", pa.int64()),
        pa.field("label", pa.string()),
    ]
    names: dict[str, list[Any]] = {}
    for p in points:
        for key, value in p.params.items():
            names.setdefault(key, []).append(value)
    for key, values in names.items():
        try:
            kind = _param_type(values)
        except TypeError:
            kind = pa.string()  # lists or mixed values: kept as their text
        fields.append(pa.field(key, kind))
    fields += [pa.field("status", pa.string()), pa.field("error", pa.string())]
    keep = spec.metrics if spec.metrics is not None else METRIC_NAMES
    fields += [pa.field(name, pa.float64()) for name in keep]
    if spec.series:
        fields += [pa.field(name, pa.list_(pa.float64())) for name in SERIES_METRICS]
    fields += [pa.field("wall_s", pa.float64()), pa.field("worker", pa.string())]
    return pa.schema(fields)
