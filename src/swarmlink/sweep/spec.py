"""Sweep specs: which scenarios to run, over which fields and seeds (TOML, validated).

A spec names a base scenario (a preset or a TOML file, plus ``set`` overrides in the
``--set`` syntax) and the points to run it at — one of:

* ``[grid]``: the Cartesian product of its axes. An axis key is a dotted scenario field
  (``"failures.fraction" = [0.0, 0.1]``) or several joined by commas whose values are
  zipped (``"law.sigma,law.psi,law.zeta" = [[2, 0, 0], [2, 1, 1]]``: gain sets);
* ``[[points]]``: an explicit list of tables ``{field = value, …}``;
* ``[random]``: ``samples`` points drawn from ``[random.fields]`` ranges
  (``{low, high, log?, integer?}`` or ``{choices = […]}``) with its own ``seed``;

none of them runs the base scenario alone. Every point runs once per seed: ``seeds = K``
derives K seeds from ``master_seed`` through :class:`numpy.random.SeedSequence`
(``spawn``), or ``seeds = [s0, s1, …]`` lists them. All points share the same seeds
(common random numbers: differences between points are not seed noise).

Each run is a pure function of its fully resolved scenario, whose canonical TOML
(:func:`swarmlink.sim.scenario.scenario_to_toml`) hashes to the run's ``run_key``: a
finished run is recognised by it when a sweep is resumed, whatever the spec's order.
Every point is validated when the spec loads, so a bad value stops the sweep before the
first run, with one line naming the point and the field.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from swarmlink.errors import SweepError
from swarmlink.sim.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    override_string,
    scenario_to_toml,
)

__all__ = [
    "Objective",
    "RandomRange",
    "RunPoint",
    "SweepSpec",
    "TuneSettings",
    "expand",
    "list_shipped_specs",
    "load_spec",
    "run_key",
]

_SPEC_DIR = "specs"
#: More runs than this in one spec is almost surely a typo (10⁶ runs of 1 s = 12 days).
MAX_RUNS = 1_000_000
_MAX_SEEDS = 100_000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RandomRange(_Strict):
    """One field of a ``[random]`` sweep: a range, or a list of choices."""

    low: float | None = Field(None, description="Smallest value (inclusive)")
    high: float | None = Field(None, description="Largest value (exclusive for floats)")
    log: bool = Field(False, description="Draw uniformly in log space (low > 0)")
    integer: bool = Field(False, description="Draw integers in [low, high]")
    choices: list[Any] | None = Field(None, description="Draw one of these uniformly")

    def model_post_init(self, _context: Any) -> None:
        if self.choices is not None:
            if self.low is not None or self.high is not None:
                raise ValueError("give choices or low/high, not both")
            if not self.choices:
                raise ValueError("choices is empty")
            return
        if self.low is None or self.high is None:
            raise ValueError("needs low and high (or choices)")
        if not (math.isfinite(self.low) and math.isfinite(self.high)) or self.low > self.high:
            raise ValueError(f"needs finite low ≤ high, got [{self.low}, {self.high}]")
        if self.log and self.low <= 0:
            raise ValueError(f"log = true needs low > 0, got {self.low}")

    def draw(self, rng: np.random.Generator) -> Any:
        """One value (the choices' own type, an int, or a float)."""
        if self.choices is not None:
            return self.choices[int(rng.integers(len(self.choices)))]
        assert self.low is not None and self.high is not None
        if self.integer:
            return int(rng.integers(math.ceil(self.low), math.floor(self.high) + 1))
        if self.log:
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        return float(rng.uniform(self.low, self.high))


class RandomSpec(_Strict):
    samples: int = Field(..., ge=1, le=MAX_RUNS, description="How many points to draw")
    seed: int = Field(0, ge=0, description="Seed of the draws (not of the runs)")
    fields: dict[str, RandomRange] = Field(..., description="Field → range or choices")


class Objective(_Strict):
    """One objective of ``swarmlink tune``: a run metric, averaged over the trial's runs."""

    metric: str = Field(..., description="A metric column (swarmlink.sweep.runner.METRIC_NAMES)")
    direction: Literal["maximize", "minimize"] = Field(..., description="Which way is better")


class TuneSettings(_Strict):
    """The ``[tune]`` table: what ``swarmlink tune`` searches and optimises."""

    trials: int = Field(40, ge=1, le=100_000, description="Trials in the study (in total)")
    batch: int | None = Field(
        None, ge=1, le=4096, description="Trials asked at once (default: the workers)"
    )
    sampler: Literal["tpe", "nsga2", "random"] = Field("tpe", description="Optuna sampler")
    sampler_seed: int = Field(0, ge=0, le=2**32 - 1, description="Seed of the sampler")
    storage: str | None = Field(
        None,
        description="Optuna storage URL (e.g. sqlite:///study.db); default: a journal file "
        "in the output folder",
    )
    params: dict[str, RandomRange] = Field(..., description="Field → range or choices")
    objectives: list[Objective] = Field(..., min_length=1, max_length=4)


class SweepSpec(_Strict):
    """A validated sweep spec (see the module docstring for the TOML layout)."""

    name: str = Field(
        ..., pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$", description="Names the output folder"
    )
    description: str = Field("", description="One line")
    scenario: str = Field(..., description="Preset name or scenario file (relative to the spec)")
    set: list[str] = Field(default_factory=list, description="Base overrides, --set syntax")
    seeds: int | list[int] = Field(1, description="How many seeds, or the seeds themselves")
    master_seed: int = Field(0, ge=0, le=2**63 - 1, description="Root of the derived seeds")
    metrics: list[str] | None = Field(
        None, description="Metric columns to keep (default: all, see swarmlink.sweep.metrics)"
    )
    series: bool = Field(True, description="Keep the time series (λ2, articulation points, …)")
    sample_every_s: float = Field(1.0, gt=0, le=1e6, description="Time-series sample period, s")
    coverage_radius_m: float | None = Field(
        None, gt=0, le=1e5, description="Coverage disk radius, m (default law.comm_range_m / 2)"
    )
    grid: dict[str, list[Any]] | None = Field(None, description="Axes of a grid")
    points: list[dict[str, Any]] | None = Field(None, description="An explicit list of points")
    random: RandomSpec | None = Field(None, description="Random points")
    tune: TuneSettings | None = Field(
        None, description="Tuning (swarmlink tune): the points are each trial's conditions"
    )
    report: dict[str, Any] | None = Field(
        None,
        description="Report hints: x (the axis on x), panel, survival_threshold (default 0.9)",
    )

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: int | list[int]) -> int | list[int]:
        if isinstance(value, int):
            if not 1 <= value <= _MAX_SEEDS:
                raise ValueError(f"must be a count in [1, {_MAX_SEEDS}] or a list of seeds")
        else:
            if not value:
                raise ValueError("the list of seeds is empty")
            if any(not 0 <= s <= 2**63 - 1 for s in value):
                raise ValueError("seeds must lie in [0, 2⁶³ − 1]")
            if len(set(value)) != len(value):
                raise ValueError("a seed is listed twice")
        return value

    def model_post_init(self, _context: Any) -> None:
        given = [k for k in ("grid", "points", "random") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of grid, points and random, not {' and '.join(given)}")
        if self.grid is not None:
            for axis, values in self.grid.items():
                if not values:
                    raise ValueError(f"grid.{axis}: no values")
                width = len(axis.split(","))
                if width > 1 and any(not isinstance(v, list) or len(v) != width for v in values):
                    raise ValueError(
                        f"grid.{axis!r}: {width} zipped fields need {width}-element lists"
                    )

    def seed_values(self) -> list[int]:
        """The run seeds: the list, or ``seeds`` children of ``SeedSequence(master_seed)``."""
        if isinstance(self.seeds, list):
            return list(self.seeds)
        children = np.random.SeedSequence(self.master_seed).spawn(self.seeds)
        # 63 bits: a scenario seed is a TOML integer.
        return [int(c.generate_state(1, np.uint64)[0] >> np.uint64(1)) for c in children]

    def parameter_sets(self) -> list[dict[str, Any]]:
        """Each point's ``{dotted field: value}`` (empty for the base scenario alone)."""
        if self.grid is not None:
            axes = list(self.grid.items())
            out = []
            for combo in itertools.product(*(values for _, values in axes)):
                point: dict[str, Any] = {}
                for (axis, _), value in zip(axes, combo, strict=True):
                    keys = [k.strip() for k in axis.split(",")]
                    vals = value if len(keys) > 1 else [value]
                    point.update(zip(keys, vals, strict=True))
                out.append(point)
            return out
        if self.points is not None:
            return [dict(p) for p in self.points]
        if self.random is not None:
            rng = np.random.default_rng(self.random.seed)
            fields = sorted(self.random.fields.items())  # draw order never depends on TOML order
            return [
                {key: rng_range.draw(rng) for key, rng_range in fields}
                for _ in range(self.random.samples)
            ]
        return [{}]


@dataclass(frozen=True)
class RunPoint:
    """One run of a sweep: a point at a seed, with its resolved scenario."""

    run_key: str  #: sha-256 (16 hex digits) of the canonical scenario TOML
    point_index: int
    seed_index: int
    seed: int
    params: dict[str, Any]
    label: str  #: the point's parameters, one line (for tables and figures)
    scenario_toml: str  #: the fully resolved scenario (workers need no files)


def run_key(scenario: Scenario) -> str:
    """16 hex digits of the sha-256 of ``scenario``'s canonical TOML (seed included)."""
    return hashlib.sha256(scenario_to_toml(scenario).encode("utf-8")).hexdigest()[:16]


def point_label(params: dict[str, Any]) -> str:
    """``field=value, …`` of a point (``base`` for none)."""
    if not params:
        return "base"
    return ", ".join(f"{k}={_short(v)}" for k, v in params.items())


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _spec_error(exc: ValidationError, label: str) -> SweepError:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "spec"
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown field"
    return SweepError(f"{label}: {where}: {msg}")


def list_shipped_specs() -> list[tuple[str, str]]:
    """``(name, description)`` of the specs shipped with swarmlink."""
    base = resources.files("swarmlink.sweep") / _SPEC_DIR
    out = []
    for entry in sorted(base.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            out.append((entry.name.removesuffix(".toml"), str(data.get("description", ""))))
    return out


def _spec_path(source: str | Path) -> Path:
    path = Path(source)
    if path.is_file():
        return path
    if isinstance(source, str) and "/" not in source and not source.endswith(".toml"):
        candidate = resources.files("swarmlink.sweep") / _SPEC_DIR / f"{source}.toml"
        if candidate.is_file():
            return Path(str(candidate))
        names = ", ".join(n for n, _ in list_shipped_specs())
        raise SweepError(f"unknown spec {source!r}: no such file and no shipped spec ({names})")
    if path.exists():
        raise SweepError(f"{source}: not a regular file (a spec is a TOML file)")
    raise SweepError(f"{source}: no such file")


def load_spec(source: str | Path, overrides: list[str] | None = None) -> tuple[SweepSpec, Path]:
    """Read and validate a spec file or shipped spec name; also returns its path.

    ``overrides`` are extra base overrides (``--set``) appended to the spec's ``set``.
    """
    path = _spec_path(source)
    label = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise SweepError(f"{label}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{label}: invalid TOML: {exc}") from None
    if overrides:
        data["set"] = [*data.get("set", []), *overrides]
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise _spec_error(exc, label) from None
    return spec, path


def _scenario_source(spec: SweepSpec, spec_path: Path | None) -> str | Path:
    candidate = Path(spec.scenario)
    if spec_path is not None and not candidate.is_absolute() and spec.scenario.endswith(".toml"):
        relative = spec_path.parent / candidate
        if relative.is_file():
            return relative
    return spec.scenario


def resolve(
    spec: SweepSpec, params: dict[str, Any], seed: int, spec_path: Path | None = None
) -> Scenario:
    """The scenario of one point at one seed (base + ``set`` + the point + ``seed``)."""
    overrides = [*spec.set, *(override_string(k, v) for k, v in params.items())]
    overrides.append(f"seed={seed}")
    return load_scenario(_scenario_source(spec, spec_path), overrides)


def _point_error(
    spec: SweepSpec, spec_path: Path | None, p: int, label: str, seed: int, exc: ScenarioError
) -> SweepError:
    try:
        resolve(spec, {}, seed, spec_path)
    except ScenarioError as base_exc:
        if str(base_exc) == str(exc):  # the base scenario itself, not this point
            return SweepError(f"{spec.name}: scenario {spec.scenario!r} with set: {exc}")
    return SweepError(f"{spec.name}: point {p} ({label}): {exc}")


def expand(
    spec: SweepSpec, spec_path: Path | None = None, extra_params: dict[str, Any] | None = None
) -> list[RunPoint]:
    """Every run of ``spec``: points × seeds, point-major; each scenario validated.

    ``extra_params`` are set on every point (a tuning trial's parameters).
    """
    param_sets = [{**p, **(extra_params or {})} for p in spec.parameter_sets()]
    seeds = spec.seed_values()
    if len(param_sets) * len(seeds) > MAX_RUNS:
        raise SweepError(
            f"{spec.name}: {len(param_sets)} points × {len(seeds)} seeds = "
            f"{len(param_sets) * len(seeds)} runs (more than {MAX_RUNS})"
        )
    runs: list[RunPoint] = []
    seen: dict[str, int] = {}
    for p, params in enumerate(param_sets):
        label = point_label(params)
        for s, seed in enumerate(seeds):
            try:
                scenario = resolve(spec, params, seed, spec_path)
            except ScenarioError as exc:
                raise _point_error(spec, spec_path, p, label, seed, exc) from None
            key = run_key(scenario)
            if key in seen:
                # Two points that resolve to the same scenario would be one run twice.
                raise SweepError(
                    f"{spec.name}: point {p} ({label}) at seed {seed} is the same scenario "
                    f"as run {seen[key]}; remove the duplicate point"
                )
            seen[key] = len(runs)
            runs.append(
                RunPoint(
                    run_key=key,
                    point_index=p,
                    seed_index=s,
                    seed=seed,
                    params=params,
                    label=label,
                    scenario_toml=scenario_to_toml(scenario),
                )
            )
    return runs
