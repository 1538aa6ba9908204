"""Sweeps: specs, failures by fraction, run metrics, executors, resume, the command line."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from swarmlink.cli import app
from swarmlink.errors import SweepError
from swarmlink.sim.failures import failure_times_from_scenario
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import ScenarioError, load_scenario
from swarmlink.sweep import SweepInterrupted, load_spec, read_manifest, read_results, run_sweep
from swarmlink.sweep import runner as sweep_runner
from swarmlink.sweep.metrics import RunMetrics, covered_area_m2
from swarmlink.sweep.report import tolerated_fraction, wilson, write_sweep_report
from swarmlink.sweep.runner import TIMING_COLUMNS
from swarmlink.sweep.spec import expand

cli = CliRunner()

SMALL = """
name = "small"
scenario = "ghedini-2017"
set = ["duration_s=1.5", "failures.targeted_time_s=0.5", "logging.every_n_steps=5"]
seeds = 2
master_seed = 7
sample_every_s = 0.5

[grid]
"failures.kind" = ["random", "targeted"]
"failures.fraction" = [0.0, 0.2, 0.4]
"law.sigma,law.psi,law.zeta" = [[2.0, 0.0, 0.0], [2.0, 1.0, 1.0]]
"""


def write_spec(tmp_path, text: str, name: str = "spec.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=list(TIMING_COLUMNS)).sort_values("run_key").reset_index(drop=True)


# ------------------------------------------------------------------------------ spec


def test_grid_expands_points_times_seeds_with_zipped_gains(tmp_path):
    spec, path = load_spec(write_spec(tmp_path, SMALL))
    runs = expand(spec, path)
    assert len(runs) == 2 * 3 * 2 * 2
    gains = {(r.params["law.sigma"], r.params["law.psi"], r.params["law.zeta"]) for r in runs}
    assert gains == {(2.0, 0.0, 0.0), (2.0, 1.0, 1.0)}
    assert len({r.run_key for r in runs}) == len(runs)
    # Common random numbers: every point runs at the same seeds.
    seeds_by_point = {}
    for r in runs:
        seeds_by_point.setdefault(r.point_index, []).append(r.seed)
    assert len({tuple(v) for v in seeds_by_point.values()}) == 1
    # The scenario a run carries is the base + set + point + seed.
    sc = load_scenario("ghedini-2017", ["duration_s=1.5"])
    first = runs[0]
    assert f"seed = {first.seed}" in first.scenario_toml
    assert sc.duration_s == 1.5


def test_seeds_come_from_seedsequence_and_are_stable(tmp_path):
    spec, _ = load_spec(write_spec(tmp_path, SMALL))
    seeds = spec.seed_values()
    children = np.random.SeedSequence(7).spawn(2)
    assert seeds == [int(c.generate_state(1, np.uint64)[0] >> np.uint64(1)) for c in children]
    assert len(set(seeds)) == 2


def test_points_and_random_specs(tmp_path):
    spec, path = load_spec(
        write_spec(
            tmp_path,
            """
            name = "p"
            scenario = "ghedini-2017"
            seeds = [3, 4]
            [[points]]
            "law.sigma" = 1.0
            [[points]]
            "law.sigma" = 2.0
            "law.psi" = 0.5
            """,
        )
    )
    runs = expand(spec, path)
    assert [r.seed for r in runs] == [3, 4, 3, 4]
    assert runs[2].params == {"law.sigma": 2.0, "law.psi": 0.5}
    text = """
        name = "r"
        scenario = "ghedini-2017"
        [random]
        samples = 5
        seed = 11
        [random.fields]
        "law.sigma" = {low = 0.5, high = 4.0, log = true}
        "law.threshold" = {choices = [0.1, 0.2]}
        "robots.count" = {low = 10, high = 12, integer = true}
        """
    a = load_spec(write_spec(tmp_path, text, "r.toml"))[0].parameter_sets()
    b = load_spec(write_spec(tmp_path, text, "r2.toml"))[0].parameter_sets()
    assert a == b and len(a) == 5
    for p in a:
        assert 0.5 <= p["law.sigma"] < 4.0
        assert p["law.threshold"] in (0.1, 0.2)
        assert p["robots.count"] in (10, 11, 12)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('name = "x"\nscenario = "ghedini-2017"\nbogus = 1', "bogus: unknown field"),
        ('name = "x"\nscenario = "ghedini-2017"\nseeds = 0', "seeds"),
        (
            'name = "x"\nscenario = "ghedini-2017"\n[grid]\n"law.sigma,law.psi" = [[1.0]]',
            "2 zipped fields need 2-element lists",
        ),
        (
            'name = "x"\nscenario = "ghedini-2017"\n[grid]\n"law.sigma" = [1.0]\n'
            '[[points]]\n"law.psi" = 1.0',
            "give one of grid, points and random",
        ),
        ('name = "x"\nscenario = "ghedini-2017"\n[grid]\n"law.sigma" = []', "no values"),
    ],
)
def test_bad_specs_are_one_line_errors(tmp_path, body, message):
    with pytest.raises(SweepError, match=message) as info:
        load_spec(write_spec(tmp_path, body))
    assert "\n" not in str(info.value)


def test_bad_point_value_names_the_point_and_field(tmp_path):
    spec, path = load_spec(
        write_spec(
            tmp_path,
            'name = "x"\nscenario = "ghedini-2017"\n[grid]\n"robots.count" = [20, -3]\n',
        )
    )
    with pytest.raises(SweepError, match=r"point 1 \(robots.count=-3\): robots.count = -3"):
        expand(spec, path)
    spec, path = load_spec(write_spec(tmp_path, SMALL), ["law.sigmaa=1"])
    with pytest.raises(SweepError, match=r"with set: law\.sigmaa: unknown field"):
        expand(spec, path)


def test_duplicate_points_are_refused(tmp_path):
    spec, path = load_spec(
        write_spec(
            tmp_path,
            'name = "x"\nscenario = "ghedini-2017"\n[[points]]\n"law.sigma" = 2.0\n'
            '[[points]]\n"law.sigma" = 2.0\n',
        )
    )
    with pytest.raises(SweepError, match="same scenario"):
        expand(spec, path)


def test_unknown_spec_name_lists_the_shipped_ones():
    with pytest.raises(SweepError, match="failure-study"):
        load_spec("no-such-spec")


def test_shipped_failure_study_expands_to_the_issue_grid():
    spec, _ = load_spec("failure-study")
    sets = spec.parameter_sets()
    assert len(sets) == 2 * 8 * 4 and len(spec.seed_values()) >= 30
    fractions = sorted({p["failures.fraction"] for p in sets})
    assert fractions[0] == 0.0 and fractions[-1] == 0.7
    gains = {(p["law.sigma"], p["law.psi"], p["law.zeta"]) for p in sets}
    assert gains == {(2.0, 0.0, 0.0), (2.0, 0.0, 1.0), (2.0, 1.0, 0.0), (2.0, 1.0, 1.0)}
    # Its base is valid and uses the decentralized estimator through the 190-byte stack.
    sc = load_scenario("ghedini-2017", spec.set)
    assert sc.estimator.kind == "flooded_state"
    assert sc.radio.stack.payload_budget_bytes == 190


# -------------------------------------------------------------------------- failures


@pytest.mark.parametrize(("fraction", "count"), [(0.0, 0), (0.1, 2), (0.25, 5), (0.7, 14)])
def test_random_failures_take_down_the_fraction(fraction, count):
    sc = load_scenario(
        "ghedini-2017",
        ["failures.kind='random'", f"failures.fraction={fraction}", "failures.targeted_time_s=3"],
    )
    times = failure_times_from_scenario(sc)
    assert np.count_nonzero(np.isfinite(times)) == count
    assert np.all(times[np.isfinite(times)] == 3.0)
    again = failure_times_from_scenario(sc)
    np.testing.assert_array_equal(times, again)


def test_fraction_rounds_half_up_and_replaces_targeted_count():
    sc = load_scenario(
        "ghedini-2017",
        [
            "robots.count=10",
            "robots.init='uniform'",
            "failures.kind='targeted'",
            "failures.fraction=0.25",
            "failures.targeted_count=1",
        ],
    )
    assert sc.failures.failed_count(10) == 3
    with pytest.raises(ScenarioError, match=r"failures\.fraction"):
        load_scenario("ghedini-2017", ["failures.fraction=1.5"])


def test_targeted_fraction_fails_the_most_central_robots_in_the_run():
    # A line of 5 robots: the centre (index 2) is the most between-central.
    base = [
        "robots.count=5",
        "robots.init='explicit'",
        "robots.positions=[[0.0,0.0],[10.0,0.0],[20.0,0.0],[30.0,0.0],[40.0,0.0]]",
        "law.sigma=0.0",
        "law.psi=0.0",
        "law.zeta=0.0",
        "estimator.kind='oracle'",
        "duration_s=1",
        "failures.kind='targeted'",
        "failures.fraction=0.2",
        "failures.targeted_time_s=0.5",
    ]
    sc = load_scenario("ghedini-2017", base)
    metrics = RunMetrics(sc, sample_every_s=0.1)
    result = run_scenario(sc, progress=False, observer=metrics)
    assert result.summary["failed_robots"] == 1
    out = metrics.result()
    # Losing the centre splits the line at the first step at or after 0.5 s.
    assert out["survived"] == 0.0 and out["final_connected"] == 0.0
    assert out["time_to_first_split_s"] == pytest.approx(0.5)
    assert out["series_articulation_points"][0] == 3.0  # robots 1, 2, 3 before the failure
    assert out["energy_m2_per_s"] == 0.0 and out["path_length_m"] == 0.0


# --------------------------------------------------------------------------- metrics


def test_covered_area_matches_closed_forms():
    r = 4.0
    one = covered_area_m2(np.array([[0.0, 0.0]]), r)
    assert one == pytest.approx(math.pi * r * r, rel=0.01)
    apart = covered_area_m2(np.array([[0.0, 0.0], [100.0, 0.0]]), r)
    assert apart == pytest.approx(2 * math.pi * r * r, rel=0.01)
    d = 4.0  # two disks at distance d: union = 2πr² − lens
    lens = 2 * r * r * math.acos(d / (2 * r)) - d / 2 * math.sqrt(4 * r * r - d * d)
    two = covered_area_m2(np.array([[0.0, 0.0], [d, 0.0]]), r)
    assert two == pytest.approx(2 * math.pi * r * r - lens, rel=0.01)
    assert covered_area_m2(np.zeros((0, 2)), r) == 0.0


def test_wilson_and_tolerated_fraction():
    lo, hi = wilson(30, 30)
    assert hi == 1.0 and lo == pytest.approx(0.8865, abs=1e-3)
    table = pd.DataFrame(
        {
            "f": [0.0, 0.1, 0.2, 0.3],
            "survived": [1.0, 0.95, 0.8, 0.95],
            "survived_lo": [0.9, 0.85, 0.6, 0.8],
        }
    )
    # 0.3 is back above the threshold, but 0.2 was not: the swarm tolerates 0.1.
    assert tolerated_fraction(table, "f", 0.9) == (0.1, 0.0)


# ------------------------------------------------------------------ driver, executors


def test_local_pool_and_dask_give_identical_results_and_resume(tmp_path):
    spec, path = load_spec(write_spec(tmp_path, SMALL))
    serial = run_sweep(
        spec,
        spec_path=path,
        out_dir=tmp_path / "serial",
        executor="local",
        workers=1,
        progress=False,
    )
    assert serial.ran == 24 and serial.failed == 0
    reference = comparable(read_results(tmp_path / "serial"))
    assert (reference["status"] == "ok").all()

    pooled = run_sweep(
        spec,
        spec_path=path,
        out_dir=tmp_path / "pool",
        executor="local",
        workers=2,
        progress=False,
        flush_every=5,
    )
    pd.testing.assert_frame_equal(comparable(read_results(tmp_path / "pool")), reference)

    # Dask: a partial sweep (--limit), then resumed — the stored rows equal the others.
    first = run_sweep(
        spec,
        spec_path=path,
        out_dir=tmp_path / "dask",
        executor="dask",
        workers=2,
        progress=False,
        limit=10,
        flush_every=4,
    )
    assert first.ran == 10 and first.done == 10
    second = run_sweep(
        spec, spec_path=path, out_dir=tmp_path / "dask", executor="dask", workers=2, progress=False
    )
    assert second.skipped == 10 and second.ran == 14
    pd.testing.assert_frame_equal(comparable(read_results(tmp_path / "dask")), reference)
    manifest = read_manifest(tmp_path / "dask")
    assert [s["executor"] for s in manifest["sessions"]] == ["dask", "dask"]
    assert manifest["total"] == 24 and len(manifest["runs"]) == 24
    assert pooled.executor == "local"


def test_interrupted_sweep_keeps_finished_rows_and_resumes(tmp_path, monkeypatch):
    spec, path = load_spec(write_spec(tmp_path, SMALL))
    full = run_sweep(
        spec, spec_path=path, out_dir=tmp_path / "full", executor="local", workers=1, progress=False
    )
    real = sweep_runner.run_scenario
    calls = {"n": 0}

    def interrupt_on_fifth(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(sweep_runner, "run_scenario", interrupt_on_fifth)
    with pytest.raises(SweepInterrupted, match="4 of 24 runs are stored"):
        run_sweep(
            spec,
            spec_path=path,
            out_dir=tmp_path / "cut",
            executor="local",
            workers=1,
            progress=False,
        )
    assert len(read_results(tmp_path / "cut")) == 4
    monkeypatch.setattr(sweep_runner, "run_scenario", real)
    resumed = run_sweep(
        spec, spec_path=path, out_dir=tmp_path / "cut", executor="local", workers=1, progress=False
    )
    assert resumed.skipped == 4 and resumed.ran == 20 and full.ran == 24
    pd.testing.assert_frame_equal(
        comparable(read_results(tmp_path / "cut")), comparable(read_results(tmp_path / "full"))
    )


def test_a_failing_run_is_recorded_and_retried_on_resume(tmp_path, monkeypatch):
    spec, path = load_spec(write_spec(tmp_path, SMALL))
    runs = expand(spec, path)
    bad_key = runs[3].run_key
    real = sweep_runner.run_scenario

    def fail_one(scenario, *args, **kwargs):
        from swarmlink.sweep.spec import run_key

        if run_key(scenario) == bad_key:
            raise RuntimeError("boom")
        return real(scenario, *args, **kwargs)

    monkeypatch.setattr(sweep_runner, "run_scenario", fail_one)
    result = run_sweep(
        spec, spec_path=path, out_dir=tmp_path / "s", executor="local", workers=1, progress=False
    )
    assert result.failed == 1 and result.done == 23
    frame = read_results(tmp_path / "s")
    row = frame[frame["run_key"] == bad_key].iloc[0]
    assert row["status"] == "error" and row["error"] == "RuntimeError: boom"
    assert math.isnan(row["survived"])
    monkeypatch.setattr(sweep_runner, "run_scenario", real)
    again = run_sweep(
        spec, spec_path=path, out_dir=tmp_path / "s", executor="local", workers=1, progress=False
    )
    assert again.ran == 1 and again.failed == 0
    assert (read_results(tmp_path / "s")["status"] == "ok").all()


def test_a_folder_of_another_sweep_is_refused(tmp_path):
    spec, path = load_spec(write_spec(tmp_path, SMALL))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(SweepError, match="holds files but no sweep"):
        run_sweep(
            spec,
            spec_path=path,
            out_dir=tmp_path / "other",
            executor="local",
            workers=1,
            progress=False,
        )


# ---------------------------------------------------------------- command line, report


def test_cli_sweep_then_analyze_writes_the_report(tmp_path):
    spec = write_spec(tmp_path, SMALL)
    out = tmp_path / "sweep"
    result = cli.invoke(
        app,
        ["sweep", str(spec), "--executor", "local", "--workers", "1", "--out", str(out), "--quiet"],
    )
    assert result.exit_code == 0, result.output
    assert '"done": 24' in result.output
    result = cli.invoke(
        app, ["analyze", str(out), "--out", str(tmp_path / "rep")], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    assert "Tolerated failed fraction" in result.output
    for name in (
        "report.md",
        "report.html",
        "summary.csv",
        "metrics_vs_x.png",
        "lambda2_over_time.png",
        "articulation_points_over_time.png",
    ):
        assert (tmp_path / "rep" / name).is_file(), name
    summary = pd.read_csv(tmp_path / "rep" / "summary.csv")
    assert len(summary) == 12 and (summary["runs"] == 2).all()
    report = write_sweep_report(out, tmp_path / "rep2", figures=False)
    assert set(report.tolerance["failures.kind"]) == {"random", "targeted"}


def test_cli_sweep_errors_are_one_line(tmp_path):
    result = cli.invoke(app, ["sweep", "no-such-spec"])
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: unknown spec 'no-such-spec'")
    result = cli.invoke(app, ["sweep", "failure-study", "--executor", "spark"])
    assert result.exit_code == 2 and "must be local, dask or auto" in result.output


def test_final_estimate_error_is_zero_for_the_oracle_and_the_estimator_spec_expands():
    sc = load_scenario(
        "ghedini-2017",
        [
            "estimator.kind='oracle'",
            "duration_s=0.5",
            "law.sigma=0.0",
            "law.psi=0.0",
            "law.zeta=0.0",
        ],
    )
    metrics = RunMetrics(sc)
    run_scenario(sc, progress=False, observer=metrics)
    assert metrics.result()["estimate_final_rel_error"] == pytest.approx(0.0, abs=1e-9)
    spec, path = load_spec("estimator-study")
    runs = expand(spec, path)
    assert len(runs) == 3 * 6 * 10
    assert {r.params["estimator.kind"] for r in runs} == {
        "flooded_state",
        "power_iteration",
        "pi_consensus",
    }


def test_a_dask_scheduler_address_runs_the_sweep_on_that_cluster(tmp_path):
    from distributed import LocalCluster

    spec, path = load_spec(write_spec(tmp_path, SMALL))
    serial = run_sweep(
        spec,
        spec_path=path,
        out_dir=tmp_path / "serial",
        executor="local",
        workers=1,
        progress=False,
        limit=3,
    )
    assert serial.ran == 3
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0"
    ) as cluster:
        remote = run_sweep(
            spec,
            spec_path=path,
            out_dir=tmp_path / "remote",
            address=cluster.scheduler_address,
            progress=False,
            limit=3,
        )
    assert remote.executor == "dask" and remote.workers == 1 and remote.ran == 3
    pd.testing.assert_frame_equal(
        comparable(read_results(tmp_path / "remote")),
        comparable(read_results(tmp_path / "serial")),
    )
    with pytest.raises(SweepError, match="--address names a Dask scheduler"):
        run_sweep(
            spec,
            spec_path=path,
            out_dir=tmp_path / "x",
            executor="local",
            address="tcp://127.0.0.1:1",
            progress=False,
        )
    assert not (tmp_path / "x").exists()
