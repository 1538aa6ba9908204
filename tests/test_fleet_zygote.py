"""Node processes forked from a zygote: what a fleet relies on of a process handle."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from swarmlink.errors import SwarmlinkError
from swarmlink.fleet import zygote
from swarmlink.fleet.launch import check_node_start, fleet_key_env
from swarmlink.sim.scenario import load_scenario, scenario_to_toml

SMALL = ["robots.count=3", "robots.init='uniform'", "robots.arena_m=[10.0, 10.0]"]

pytestmark = pytest.mark.skipif(not zygote.available(), reason="needs os.fork on Linux")


@pytest.fixture(scope="module")
def forks(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("zygote")
    path = tmp / "scenario.toml"
    path.write_text(scenario_to_toml(load_scenario("ghedini-2017", SMALL)))
    z = zygote.NodeZygote(path, fleet_key_env(tmp), tmp / "zygote.log")
    yield z, path, tmp
    z.close()


def _node_argv(path, robot_id: int, *extra: str) -> list[str]:
    # An air endpoint nobody serves: the node waits to register (30 s) until signalled.
    return ["node", str(path), "--id", str(robot_id), "--air", "127.0.0.1:9", *extra]


def _wait_for(predicate, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_a_failing_node_reports_its_exit_code_and_its_error_in_its_log(forks):
    z, path, tmp = forks
    log = tmp / "bad.log"
    proc = z.fork(_node_argv(path, 9999), log)
    assert proc.wait(20.0) == 1
    assert proc.poll() == 1 and proc.returncode == 1
    assert "robot id 9999 is not in the scenario" in log.read_text()


def test_a_forked_node_is_its_own_process_group_in_the_launchers_session(forks):
    z, path, tmp = forks
    proc = z.fork(_node_argv(path, 0, "--nice", "7"), tmp / "n0.log")
    base = os.getpriority(os.PRIO_PROCESS, 0)  # os.nice is relative (pytest may run nice)
    try:
        assert proc.pid not in (os.getpid(), z.proc.pid)
        assert _wait_for(lambda: os.getpriority(os.PRIO_PROCESS, proc.pid) == min(base + 7, 19))
        assert os.getpgid(proc.pid) == proc.pid
        assert os.getsid(proc.pid) == os.getsid(0)  # one scheduler autogroup with the world
        assert proc.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(0.3)
    finally:
        proc.kill()
    assert proc.wait(10.0) == -signal.SIGKILL


def test_sigint_ends_a_forked_node_as_it_ends_a_spawned_one(forks):
    z, path, tmp = forks
    proc = z.fork(_node_argv(path, 1), tmp / "int.log")
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)  # KeyboardInterrupt in the node, then death by SIGINT
    assert proc.wait(10.0) == -signal.SIGINT
    assert "KeyboardInterrupt" in (tmp / "int.log").read_text()


def test_a_reused_pid_does_not_inherit_an_earlier_childs_exit():
    # The launcher's reader on a scripted protocol stream: child 123 exits, a new child
    # gets pid 123 again; a stray non-JSON line is skipped; the end of the stream ends it.
    import io
    import threading
    from types import SimpleNamespace

    z = object.__new__(zygote.NodeZygote)
    z.exits, z._answers, z._ended = {}, {}, False
    z._cond = threading.Condition()
    lines = [b'{"seq": 0, "pid": 123}\n', b'{"exit": 123, "code": 3}\n', b"noise\n"]
    lines.append(b'{"seq": 1, "pid": 123}\n')
    z.proc = SimpleNamespace(stdout=io.BytesIO(b"".join(lines)))
    z._read()
    assert z._answers == {0: (123, None), 1: (123, None)}
    assert 123 not in z.exits and z._ended
    assert zygote.ForkedProcess(z, 123, []).poll() != 3  # not the earlier child's code


def test_sigterm_reaches_a_forked_node(forks):
    z, path, tmp = forks
    proc = z.fork(_node_argv(path, 1), tmp / "n1.log")
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10.0) == -signal.SIGTERM


def test_closing_the_zygote_stops_the_nodes_it_forked_and_the_zygote(tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(scenario_to_toml(load_scenario("ghedini-2017", SMALL)))
    z = zygote.NodeZygote(path, fleet_key_env(tmp_path), tmp_path / "zygote.log")
    done = z.fork(_node_argv(path, 2), tmp_path / "n2.log")
    done.terminate()
    assert done.wait(10.0) == -signal.SIGTERM
    running = z.fork(_node_argv(path, 1), tmp_path / "n1.log")
    time.sleep(0.3)
    z.close(10.0)  # as when the launcher dies: its end of the pipe closes
    assert z.proc.returncode == 0 and not z.alive()
    assert running.poll() == -signal.SIGTERM and not _exists(running.pid)
    # Both pipes closed: no ResourceWarning (`swarmlink fleet` reported one as a
    # numerical warning that "may affect" its results).
    assert z.proc.stdin.closed and z.proc.stdout.closed


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_node_start_names_are_checked():
    assert check_node_start("spawn") == "spawn"
    assert check_node_start("auto") in ("fork", "spawn")
    with pytest.raises(SwarmlinkError, match="one of auto, fork, spawn"):
        check_node_start("thread")


_LAUNCHER = """
import sys, time
from pathlib import Path
from swarmlink.fleet.launch import _spawn, fleet_key_env, reserve_port_block
from swarmlink.fleet.zygote import NodeZygote
tmp, scenario = Path(sys.argv[1]), sys.argv[2]
env = fleet_key_env(tmp)
base = reserve_port_block(8)
world = _spawn(["world", scenario, "--air-port", str(base), "--mavlink-base-port",
                str(base + 1)], env, tmp / "world.log")
z = NodeZygote(Path(scenario), env, tmp / "zygote.log")
node = z.fork(["node", scenario, "--id", "0", "--air", "127.0.0.1:9"], tmp / "node.log")
print(world.pid, z.proc.pid, node.pid, flush=True)
time.sleep(120)
"""


def test_no_fleet_process_outlives_a_launcher_killed_outright(tmp_path):
    import sys

    path = tmp_path / "scenario.toml"
    path.write_text(scenario_to_toml(load_scenario("ghedini-2017", SMALL)))
    launcher = subprocess.Popen(
        [sys.executable, "-c", _LAUNCHER, str(tmp_path), str(path)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        pids = [int(p) for p in launcher.stdout.readline().split()]
        assert len(pids) == 3 and all(_exists(p) for p in pids)
        time.sleep(0.5)
        launcher.kill()  # no cleanup runs: SIGKILL
        launcher.wait()
        # The world by PR_SET_PDEATHSIG; the zygote at its stdin's end, and its node with it.
        assert _wait_for(lambda: not any(_exists(p) for p in pids), 20.0), [
            p for p in pids if _exists(p)
        ]
    finally:
        launcher.kill()
