"""One error path for the command line, and run directories that never mix two runs."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from swarmlink import cli
from swarmlink.cli import app
from swarmlink.errors import RunDirError, SwarmlinkError
from swarmlink.logs.rundir import run_directory
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import load_scenario

runner = CliRunner()
SHORT = ["--set", "duration_s=0.5", "--quiet"]


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


@pytest.mark.parametrize(
    "args, expected",
    [
        (["run"], "error: Missing argument 'scenario'."),
        (["run", "khepera-lab", "--bogus"], "error: No such option: --bogus"),
        (["run", "khepera-lab", "--seed", "abc"], "error: Invalid value for '--seed'"),
        (["nosuchcommand"], "error: No such command 'nosuchcommand'"),
        (["run", "no-such-preset"], "error: unknown scenario 'no-such-preset'"),
        (["run", "khepera-lab", "--set", "robots.count=-3"], "error: robots.count = -3"),
    ],
)
def test_usage_and_input_errors_are_one_line_exit_2(args, expected):
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert len(lines(result.output)) == 1, result.output
    assert lines(result.output)[0].startswith(expected)


def test_a_swarmlink_error_from_deep_inside_is_one_line(monkeypatch):
    def fail(*args, **kwargs):
        raise SwarmlinkError("deep: something the user did")

    monkeypatch.setattr("swarmlink.sim.run.run_scenario", fail)
    result = runner.invoke(app, ["run", "khepera-lab", *SHORT])
    assert result.exit_code == 2
    assert lines(result.output) == ["error: deep: something the user did"]


def test_an_unexpected_error_is_one_line_and_a_traceback_file(monkeypatch, tmp_path):
    def boom(*args, **kwargs):
        raise ZeroDivisionError("a bug\nwith two lines")

    monkeypatch.setattr("swarmlink.sim.run.run_scenario", boom)
    monkeypatch.setenv(cli.CRASH_DIR_ENV, str(tmp_path / "crash"))
    result = runner.invoke(app, ["run", "khepera-lab", *SHORT])
    assert result.exit_code == 1
    (line,) = lines(result.output)
    assert line.startswith("error: internal error ZeroDivisionError: a bug with two lines")
    (written,) = (tmp_path / "crash").glob("swarmlink-traceback-*.txt")
    assert str(written) in line
    text = written.read_text()
    assert "Traceback" in text and "ZeroDivisionError" in text and "boom" in text


def test_ctrl_c_is_one_line_exit_130(monkeypatch):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("swarmlink.sim.run.run_scenario", interrupt)
    result = runner.invoke(app, ["run", "khepera-lab", *SHORT])
    assert result.exit_code == 130
    assert lines(result.output) == ["error: interrupted"]


def test_numpy_warnings_are_not_shown_raw(monkeypatch, tmp_path):
    def noisy():
        np.mean(np.array([]))  # RuntimeWarning: Mean of empty slice
        warnings.warn("logs: 3 bad lines", cli.SwarmlinkWarning, stacklevel=1)
        return [("p", "d")]

    monkeypatch.setattr("swarmlink.sim.scenario.list_presets", noisy)
    monkeypatch.setenv(cli.CRASH_DIR_ENV, str(tmp_path))
    result = runner.invoke(app, ["scenarios"])
    assert result.exit_code == 0
    assert "Mean of empty slice" not in result.output
    assert "RuntimeWarning" not in result.output
    assert "warning: logs: 3 bad lines" in result.output
    (note,) = [line for line in lines(result.output) if "internal numerical" in line]
    assert "2 internal numerical warning(s)" in note  # mean of empty slice, 0/0
    (details,) = tmp_path.glob("swarmlink-warnings-*.txt")
    assert "Mean of empty slice" in details.read_text()


# --------------------------------------------------------------------- run directories


def _run(tmp_path, *extra):
    return runner.invoke(app, ["run", "khepera-lab", *SHORT, "--out", str(tmp_path), *extra])


def test_run_refuses_a_folder_holding_an_earlier_run(tmp_path):
    out = tmp_path / "run"
    assert _run(out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    result = _run(out, "--set", "seed=5")
    assert result.exit_code == 2
    (line,) = lines(result.output)
    assert "holds a finished earlier run" in line and "--force" in line
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_force_replaces_the_whole_run_and_leaves_nothing_of_the_old_one(tmp_path):
    out = tmp_path / "run"
    first = ["--set", "logging.rosbuzz_log=true"]
    assert _run(out, *first).exit_code == 0
    assert (out / "rosbuzz").is_dir()
    (out / "analysis").mkdir()  # an old report would mix with the new run too
    result = _run(out, "--force", "--set", "seed=7")
    assert result.exit_code == 0, result.output
    assert not (out / "rosbuzz").exists() and not (out / "analysis").exists()
    assert "seed = 7" in (out / "scenario.toml").read_text()
    assert json.loads((out / "summary.json").read_text())["steps"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging folders left


def test_a_failed_forced_run_leaves_the_earlier_run_as_it_was(tmp_path, monkeypatch):
    out = tmp_path / "run"
    assert _run(out).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def broken_step(self):
        raise SwarmlinkError("robot script failed")

    monkeypatch.setattr("swarmlink.sim.engine.Engine.step", broken_step)
    result = _run(out, "--force")
    assert result.exit_code == 2
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_run_refuses_a_non_empty_folder_that_is_not_a_run_even_with_force(tmp_path):
    (tmp_path / "thesis.tex").write_text("precious")
    for extra in ((), ("--force",)):
        result = _run(tmp_path, *extra)
        assert result.exit_code == 2
        assert "holds no swarmlink run" in lines(result.output)[0]
    assert (tmp_path / "thesis.tex").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis.tex"]


def test_run_into_a_file_is_an_error(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    result = _run(target)
    assert result.exit_code == 2 and "is not a folder" in result.output


def test_run_into_an_empty_folder_writes_there(tmp_path):
    assert _run(tmp_path).exit_code == 0
    assert (tmp_path / "summary.json").is_file()


def test_a_bad_scenario_writes_no_folder(tmp_path):
    out = tmp_path / "never"
    result = runner.invoke(
        app, ["run", "khepera-lab", "--set", "robots.count=0", "--out", str(out)]
    )
    assert result.exit_code == 2 and not out.exists()


@pytest.mark.parametrize("name", ["../../x", "/tmp/x", "..", "a/../../b"])
def test_a_scenario_name_never_leaves_runs(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["run", "khepera-lab", "--set", f'name="{name}"', *SHORT])
    assert result.exit_code == 2, result.output
    assert lines(result.output)[0].startswith("error:")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_unfinished_runs_are_named_as_such(tmp_path):
    (tmp_path / "scenario.toml").write_text("")
    with pytest.raises(RunDirError, match="unfinished"):
        with run_directory(tmp_path):
            pass


def test_demo_replaces_its_own_earlier_run(tmp_path, monkeypatch):
    sc = load_scenario("khepera-lab", ["duration_s=0.5"])
    run_scenario(sc, tmp_path / "d", progress=False)
    run_scenario(sc, tmp_path / "d", progress=False, force=True)
    assert (tmp_path / "d" / "summary.json").is_file()


# ----------------------------------------------------------- found by adversarial testing

SCRIPTS = {
    "mutates_after_broadcast": (
        "class S:\n    def step(self, robot):\n        d = {'a': 1}\n"
        "        robot.neighbors.broadcast('t', d)\n        d['b'] = True\n"
    ),
    "sys_exit": "import sys\nclass S:\n    def step(self, robot):\n        sys.exit(0)\n",
    "exit_at_import": "raise SystemExit(0)\nclass S:\n    def step(self, robot):\n        pass\n",
    "base_exception": (
        "class E(BaseException):\n    pass\nclass S:\n    def step(self, robot):\n"
        "        raise E('custom base')\n"
    ),
    "unprintable": (
        "class X(Exception):\n    def __str__(self):\n        raise RuntimeError('no')\n"
        "class S:\n    def step(self, robot):\n        raise X()\n"
    ),
    "getattr_raises": (
        "class S:\n    def __getattr__(self, n):\n        raise RuntimeError('x')\n"
        "    def step(self, robot):\n        pass\n"
    ),
    "setattr_raises": (  # the runtime never sets attributes on the user's instance
        "class S:\n    def __setattr__(self, n, v):\n        raise RuntimeError('x')\n"
        "    def step(self, robot):\n        self.seen = 1\n"
    ),
    "private_outbox": (
        "class S:\n    def step(self, robot):\n"
        "        robot.neighbors._outbox.append((5, object()))\n"
    ),
    "string_id": (
        "class S:\n    def step(self, robot):\n        robot.id = 'evil'\n"
        "        robot.neighbors.broadcast('t', 1)\n"
    ),
}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_a_misbehaving_script_is_one_error_line(tmp_path, name):
    script = tmp_path / f"{name}.py"
    script.write_text(SCRIPTS[name])
    args = ["run", "khepera-lab", "--set", "mode=script", "--set", f'script="{script}:S"']
    result = runner.invoke(app, [*args, *SHORT, "--out", str(tmp_path / "out")])
    # Buzz serializes at broadcast (a later change is not sent); packets carry the
    # robot's real id whatever the script writes into robot.id: both simply run.
    if name in ("mutates_after_broadcast", "string_id"):
        assert result.exit_code == 0, result.output
        return
    assert result.exit_code == 2, result.output
    (line,) = lines(result.output)
    assert line.startswith("error: script") and "Traceback" not in result.output


def test_a_huge_finite_velocity_saturates_to_v_max():
    from swarmlink.law.combined import saturate

    v = saturate(np.array([[1e200, -1e200, 1e200], [1e308, 1e308, 0.0], [0.1, 0, 0]]), 2.0)
    assert np.allclose(np.linalg.norm(v[:2], axis=1), 2.0)
    assert np.allclose(v[0], 2.0 / np.sqrt(3) * np.array([1, -1, 1]))
    assert np.array_equal(v[2], [0.1, 0, 0])


def test_a_path_too_long_is_one_error_line(tmp_path):
    long = str(tmp_path / ("a" * 300))
    for args in (["run", "khepera-lab", *SHORT, "--out", long], ["analyze", long]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert len(lines(result.output)) == 1 and lines(result.output)[0].startswith("error:")


def test_a_scenario_file_with_a_utf8_bom_loads(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbfseed = 3\n")
    assert load_scenario(path).seed == 3


NODE = ["node", "khepera-lab", "--id", "1"]
RADIO = [*NODE, "--radio", "xbee:/dev/ttyUSB0"]


@pytest.mark.parametrize(
    "args, expected",
    [
        ([*NODE, "--transport", "pigeon"], "error: unknown air transport 'pigeon' (choose from"),
        (["world", "khepera-lab", "--transport", "xbee"], "error: unknown air transport 'xbee'"),
        (["fleet", "khepera-lab", "--transport", "tcp"], "error: unknown air transport 'tcp'"),
        ([*NODE, "--radio", "xbee"], "error: --radio 'xbee': expected xbee:PORT[@BAUD]"),
        ([*NODE, "--radio", "xbee:"], "error: --radio 'xbee:': no serial port"),
        ([*NODE, "--radio", "xbee:/dev/ttyUSB0@fast"], "error: --radio 'xbee:/dev/ttyUSB0@fast'"),
        ([*NODE, "--radio", "lora:/dev/ttyUSB0"], "error: --radio 'lora:/dev/ttyUSB0': unknown"),
        (RADIO, "error: --radio needs --autopilot HOST:PORT"),
        ([*RADIO, "--autopilot", "fc"], "error: --autopilot 'fc': expected host:port"),
        ([*RADIO, "--autopilot", "127.0.0.1:5760", "--transport", "zenoh"], "error: --radio"),
        ([*RADIO, "--autopilot", "127.0.0.1:5760", "--sysid", "0"], "error: --sysid 0"),
        ([*NODE, "--autopilot", "127.0.0.1:5760"], "error: --autopilot and --sysid are for"),
        ([*NODE, "--air", "127.0.0.1"], "error: --air '127.0.0.1': expected host:port"),
        ([*NODE, "--loop-phase-ms", "100"], "error: --loop-phase-ms 100: must lie in [0, 100)"),
        ([*NODE, "--loop-phase-ms", "-1"], "error: --loop-phase-ms -1: must lie in [0, 100)"),
    ],
)
def test_bad_transports_and_radios_are_one_line_exit_2(args, expected):
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert len(lines(result.output)) == 1, result.output
    assert lines(result.output)[0].startswith(expected), result.output


def test_a_radio_port_that_is_not_there_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("digi.xbee", reason="digi-xbee is not installed")
    monkeypatch.setenv("SWARMLINK_SWARM_KEY", "ab" * 32)
    port = tmp_path / "no-such-tty"
    args = [*NODE, "--radio", f"xbee:{port}@9600", "--autopilot", "127.0.0.1:5760"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    (line,) = lines(result.output)
    assert line.startswith(f"error: xbee transport: cannot open the XBee on {port}")
