"""The command line as a user meets it."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from swarmlink.cli import app

runner = CliRunner()


def test_scenarios_lists_every_preset():
    result = runner.invoke(app, ["scenarios"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for name in ("field-study", "ghedini-2017", "khepera-lab", "large-swarm"):
        assert name in result.output


def test_bad_override_is_one_line_and_exit_code_2():
    result = runner.invoke(app, ["run", "ghedini-2017", "--set", "robots.count=-3"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines == ["error: robots.count = -3: must be ≥ 1"]


def test_run_writes_a_run_directory(tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(
        app, ["run", "khepera-lab", "--set", "duration_s=2", "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["out"] == str(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robots"] == 8 and summary["steps"] == 20
    for name in ("scenario.toml", "truth.parquet", "radio.parquet", "links.parquet"):
        assert (out / name).is_file()


def test_analyze_missing_directory(tmp_path):
    result = runner.invoke(app, ["analyze", str(tmp_path / "nope")])
    assert result.exit_code == 2
    assert "No such file or directory" in result.output
