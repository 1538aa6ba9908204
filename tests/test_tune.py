"""swarmlink tune: Optuna studies over the law's gains, resumable and executor-independent."""

from __future__ import annotations

import textwrap

import optuna
import pandas as pd
import pytest
from typer.testing import CliRunner

from swarmlink.cli import app
from swarmlink.errors import SweepError
from swarmlink.sweep import load_spec
from swarmlink.sweep.tune import JOURNAL, run_tune

TINY = """
name = "tiny-tune"
scenario = "ghedini-2017"
set = ["duration_s=1", "failures.fraction=0.3", "failures.targeted_time_s=0.5",
       "logging.every_n_steps=5"]
seeds = 1
series = false
[grid]
"failures.kind" = ["random", "targeted"]
[tune]
trials = 4
batch = 2
sampler_seed = 3
[tune.params]
"law.sigma" = {low = 0.5, high = 4.0}
"law.psi" = {low = 0.0, high = 2.0}
[[tune.objectives]]
metric = "coverage_m2_mean"
direction = "maximize"
[[tune.objectives]]
metric = "energy_m2_per_s"
direction = "minimize"
"""


def spec_file(tmp_path, text=TINY):
    path = tmp_path / "tune.toml"
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return load_spec(path)


def params_and_values(result) -> pd.DataFrame:
    cols = [c for c in result.trials.columns if c != "pareto"]
    return result.trials[cols].reset_index(drop=True)


def test_a_resumed_study_equals_an_uninterrupted_one_on_any_pool(tmp_path):
    spec, path = spec_file(tmp_path)
    straight = run_tune(
        spec, spec_path=path, out_dir=tmp_path / "a", executor="local", workers=1, progress=False
    )
    assert straight.ran == 4 and (straight.trials["state"] == "COMPLETE").all()
    assert straight.paths["pareto_png"].is_file() and (tmp_path / "a" / JOURNAL).is_file()
    assert len(straight.pareto) >= 1

    first = run_tune(
        spec,
        spec_path=path,
        out_dir=tmp_path / "b",
        executor="local",
        workers=2,
        trials=2,
        progress=False,
    )
    assert first.ran == 2
    resumed = run_tune(
        spec, spec_path=path, out_dir=tmp_path / "b", executor="local", workers=2, progress=False
    )
    assert resumed.ran == 2
    pd.testing.assert_frame_equal(params_and_values(resumed), params_and_values(straight))


def test_trials_a_killed_session_left_running_are_asked_again(tmp_path):
    spec, path = spec_file(tmp_path)
    out = tmp_path / "c"
    run_tune(
        spec, spec_path=path, out_dir=out, executor="local", workers=1, trials=2, progress=False
    )
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    storage = JournalStorage(JournalFileBackend(str(out / JOURNAL)))
    study = optuna.load_study(study_name="tiny-tune", storage=storage)
    orphan = study.ask(
        {
            "law.sigma": optuna.distributions.FloatDistribution(0.5, 4.0),
            "law.psi": optuna.distributions.FloatDistribution(0.0, 2.0),
        }
    )
    sigma = orphan.params["law.sigma"]
    result = run_tune(
        spec, spec_path=path, out_dir=out, executor="local", workers=1, trials=3, progress=False
    )
    states = result.trials.set_index("trial")["state"]
    assert states[orphan.number] == "FAIL"
    rerun = result.trials[
        (result.trials["law.sigma"] == sigma) & (result.trials["state"] == "COMPLETE")
    ]
    assert len(rerun) == 1


def test_bad_tune_specs(tmp_path):
    spec, path = spec_file(tmp_path, TINY.replace('metric = "energy_m2_per_s"', 'metric = "speed"'))
    with pytest.raises(SweepError, match="unknown metric 'speed'"):
        run_tune(spec, spec_path=path, out_dir=tmp_path / "x", progress=False)
    spec, path = load_spec("failure-study")
    with pytest.raises(SweepError, match="not a tune spec"):
        run_tune(spec, spec_path=path, out_dir=tmp_path / "y", progress=False)


def test_cli_tune(tmp_path):
    _spec, path = spec_file(tmp_path)
    result = CliRunner().invoke(
        app,
        [
            "tune",
            str(path),
            "--executor",
            "local",
            "--workers",
            "1",
            "--trials",
            "2",
            "--out",
            str(tmp_path / "cli"),
            "--quiet",
        ],
        env={"COLUMNS": "200"},
    )
    assert result.exit_code == 0, result.output
    assert "Pareto-optimal trials" in result.output and "2 complete" in result.output
    assert (tmp_path / "cli" / "trials.csv").is_file()


def test_shipped_tune_spec_is_valid():
    spec, _path = load_spec("tune-gains")
    assert spec.tune is not None and spec.tune.trials >= 20
    assert [o.metric for o in spec.tune.objectives] == [
        "survived",
        "coverage_m2_mean",
        "energy_m2_per_s",
    ]
