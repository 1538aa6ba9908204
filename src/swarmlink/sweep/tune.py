"""Multi-objective tuning of the law's gains and parameters with Optuna (``swarmlink tune``).

A tune spec is a sweep spec with a ``[tune]`` table (:class:`~swarmlink.sweep.spec.TuneSettings`):
``params`` are the search space, ``objectives`` the run metrics to maximise or minimise,
and the spec's points × seeds are the *conditions* every trial is evaluated under (e.g.
random and targeted failures × 3 seeds); a trial's objective is the mean of the metric
over those runs.

The study lives in Optuna storage — a journal file in the output folder by default, or
any Optuna URL (``sqlite:///…``) — so a tuning run is resumable: trials already complete
are kept, trials a killed session left running are marked failed and asked again. Trials
are asked in batches (``batch``, default the worker count) by this process, and their
runs go to the same executors as a sweep (process pool or Dask): workers only run pure
functions and need no access to the storage. The sampler is re-seeded from
``sampler_seed`` and the trial number at every batch, so a study resumed after an
interruption asks what an uninterrupted one would have, with any executor.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from swarmlink.errors import SwarmlinkWarning, SweepError
from swarmlink.sweep.executors import ExecutorKind, check_executor, make_executor
from swarmlink.sweep.runner import METRIC_NAMES, run_point
from swarmlink.sweep.spec import RandomRange, SweepSpec, TuneSettings, expand

__all__ = ["TuneResult", "run_tune"]

JOURNAL = "study.journal"


@dataclass
class TuneResult:
    out_dir: Path
    trials: pd.DataFrame  #: one row per trial: number, state, params, objective values
    pareto: pd.DataFrame  #: the Pareto-optimal complete trials
    ran: int  #: trials completed by this call
    wall_s: float
    paths: dict[str, Path]


def _optuna():
    try:
        import optuna
    except ImportError:
        raise SweepError("swarmlink tune needs optuna: pip install 'swarmlink[sweep]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _distribution(optuna, rng: RandomRange):
    d = optuna.distributions
    if rng.choices is not None:
        return d.CategoricalDistribution(rng.choices)
    if rng.integer:
        return d.IntDistribution(math.ceil(rng.low), math.floor(rng.high), log=rng.log)
    return d.FloatDistribution(rng.low, rng.high, log=rng.log)


def _sampler(optuna, settings: TuneSettings, seed: int):
    if settings.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if settings.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(10, settings.trials))


def _storage(optuna, settings: TuneSettings, out: Path):
    if settings.storage is not None:
        return settings.storage
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    return JournalStorage(JournalFileBackend(str(out / JOURNAL)))


def _check(spec: SweepSpec) -> TuneSettings:
    if spec.tune is None:
        raise SweepError(f"{spec.name}: not a tune spec (it has no [tune] table)")
    for obj in spec.tune.objectives:
        if obj.metric not in METRIC_NAMES:
            raise SweepError(
                f"{spec.name}: tune.objectives: unknown metric {obj.metric!r} "
                f"(known: {', '.join(METRIC_NAMES)})"
            )
    return spec.tune


def _trial_values(rows: list[dict[str, Any]], settings: TuneSettings) -> list[float] | None:
    values = []
    for obj in settings.objectives:
        data = np.array([r[obj.metric] for r in rows if r.get("status") == "ok"], dtype=float)
        data = data[np.isfinite(data)]
        if data.size == 0:
            return None
        values.append(float(data.mean()))
    return values


def run_tune(
    spec: SweepSpec,
    *,
    spec_path: Path | None = None,
    out_dir: Path | None = None,
    executor: ExecutorKind = "auto",
    workers: int | None = None,
    address: str | None = None,
    trials: int | None = None,
    progress: bool = True,
) -> TuneResult:
    """Run (or resume) the study of ``spec`` until it holds ``trials`` complete trials."""
    optuna = _optuna()
    settings = _check(spec)
    check_executor(executor, address)
    total = trials if trials is not None else settings.trials
    out = Path(out_dir) if out_dir is not None else Path("runs") / "tune" / spec.name
    out.mkdir(parents=True, exist_ok=True)
    # Validate every condition and a first trial's parameters before anything runs.
    distributions = {k: _distribution(optuna, r) for k, r in settings.params.items()}
    expand(
        spec, spec_path, {k: r.draw(np.random.default_rng(0)) for k, r in settings.params.items()}
    )
    study = optuna.create_study(
        study_name=spec.name,
        storage=_storage(optuna, settings, out),
        directions=[o.direction for o in settings.objectives],
        load_if_exists=True,
    )
    state = optuna.trial.TrialState
    for t in study.get_trials(deepcopy=False, states=(state.RUNNING, state.WAITING)):
        # Left running by a session that was killed: ask its parameters again.
        study._storage.set_trial_state_values(t._trial_id, state=state.FAIL)
        study.enqueue_trial(t.params, skip_if_exists=False)
    fn = functools.partial(
        run_point,
        metrics=tuple(dict.fromkeys(o.metric for o in settings.objectives)),
        series=False,
        sample_every_s=spec.sample_every_s,
        coverage_radius_m=spec.coverage_radius_m,
    )
    start = time.perf_counter()
    ran = 0
    bar = task = None

    def complete() -> int:
        return len(study.get_trials(deepcopy=False, states=(state.COMPLETE,)))

    with make_executor(executor, workers, address) as exec_:
        batch = settings.batch or exec_.workers
        if progress:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            bar = Progress(
                TextColumn(f"[bold]{spec.name}[/bold] trials"),
                BarColumn(),
                MofNCompleteColumn(),
                transient=True,
            )
            bar.start()
            task = bar.add_task("tune", total=total, completed=complete())
        try:
            while (done := complete()) < total:
                study.sampler = _sampler(
                    optuna, settings, settings.sampler_seed + len(study.trials)
                )
                asked = [study.ask(distributions) for _ in range(min(batch, total - done))]
                runs, owner = [], []
                for k, trial in enumerate(asked):
                    for point in expand(spec, spec_path, dict(trial.params)):
                        runs.append(point)
                        owner.append(k)
                rows: list[list[dict[str, Any]]] = [[] for _ in asked]
                for index, row in exec_.map_unordered(fn, runs):
                    if isinstance(row, BaseException):
                        row = {"status": "error"}
                    rows[owner[index]].append(row)
                for trial, trial_rows in zip(asked, rows, strict=True):  # in trial order
                    values = _trial_values(trial_rows, settings)
                    if values is None:
                        study.tell(trial, state=state.FAIL)
                        warnings.warn(
                            f"trial {trial.number}: every run failed",
                            SwarmlinkWarning,
                            stacklevel=2,
                        )
                    else:
                        study.tell(trial, values)
                        ran += 1
                if bar is not None:
                    bar.update(task, completed=complete())
        finally:
            if bar is not None:
                bar.stop()
    table, pareto = _tables(study, settings)
    paths = {"trials_csv": out / "trials.csv", "pareto_png": out / "pareto.png"}
    table.to_csv(paths["trials_csv"], index=False)
    _plot_pareto(table, pareto, settings, paths["pareto_png"])
    return TuneResult(out, table, pareto, ran, time.perf_counter() - start, paths)


def _tables(study, settings: TuneSettings) -> tuple[pd.DataFrame, pd.DataFrame]:
    names = [f"{o.metric} ({o.direction[:3]})" for o in settings.objectives]
    best = {t.number for t in study.best_trials} if study.trials else set()
    rows = []
    for t in study.trials:
        row: dict[str, Any] = {"trial": t.number, "state": t.state.name}
        row.update(t.params)
        for name, value in zip(names, t.values or [math.nan] * len(names), strict=True):
            row[name] = value
        row["pareto"] = t.number in best
        rows.append(row)
    table = pd.DataFrame(rows)
    pareto = table[table["pareto"]] if len(table) else table
    return table, pareto.reset_index(drop=True)


def _plot_pareto(table: pd.DataFrame, pareto: pd.DataFrame, settings, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"{o.metric} ({o.direction[:3]})" for o in settings.objectives]
    done = table[table["state"] == "COMPLETE"] if len(table) else table
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]] or [(names[0], names[0])]
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.5 * len(pairs), 3.8), squeeze=False)
    for ax, (a, b) in zip(axes[0], pairs, strict=True):
        if len(done):
            ax.scatter(done[a], done[b], s=14, c="#999", label="trials")
        if len(pareto):
            front = pareto.sort_values(a)
            ax.scatter(front[a], front[b], s=28, c="C3", label="Pareto front")
            for _, row in front.iterrows():
                ax.annotate(str(int(row["trial"])), (row[a], row[b]), fontsize=6)
        ax.set_xlabel(a, fontsize=8)
        ax.set_ylabel(b, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
