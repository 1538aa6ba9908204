"""A fleet's node processes forked from one process that loaded the robot program once.

``swarmlink fleet`` on one host starts N node processes. Each started as a fresh
interpreter imports numpy, scipy, pyarrow, pymavlink and swarmlink and loads its numba
kernels from the on-disk cache: ~1 s of CPU a node, all of it on the cores the running
nodes need. The *zygote* does that once: it imports the node's modules, runs a few
steps of the scenario's robot program (so lazy imports and compiled kernels are loaded)
and then forks one child per node on request. A child is an ordinary OS process of its
own — one robot per process, as before: its own process group in the launcher's
session, its own niceness, log file and run directory, killed and restarted one by one
— that runs exactly what ``python -m swarmlink.fleet.launch node …`` runs.

The children also share the pages the zygote loaded (until one of them writes to a
page): the interpreter's and the libraries' data that every node reads in its loop.

Protocol, one JSON object per line: the zygote says ``{"ready": pid}`` once loaded; the
launcher writes ``{"seq": k, "argv": [...], "log": path}`` to the zygote's stdin; the
zygote answers ``{"seq": k, "pid": n}`` on its stdout (``"pid": -1`` and an ``"error"``
when the fork failed), and ``{"exit": pid, "code": c}`` when a child ends (``c`` as
:attr:`subprocess.Popen.returncode`: negative for a signal). End of stdin (the fleet is
done, or its launcher died): the zygote sends SIGTERM to the children still running,
reaps them and exits.

Linux (and POSIX with ``os.fork``) only; :func:`available` says whether it applies.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import IO, Any

from swarmlink.fleet.timing import proc_stat_fields

#: How often (s) the zygote looks for children that ended while no request came in.
REAP_EVERY_S = 0.1
#: After its input ends, the zygote SIGKILLs children still running this long (s) after
#: their SIGTERM.
KILL_AFTER_S = 20.0


def available() -> bool:
    """Whether node processes can be forked from a zygote on this system."""
    return hasattr(os, "fork") and sys.platform.startswith("linux")


# ------------------------------------------------------------------- in the zygote


def _preload(scenario_path: str) -> None:
    """Import what a node imports and run a few steps of its program, then freeze."""
    from swarmlink.fleet import flight_controller, launch  # noqa: F401
    from swarmlink.fleet.node import NodeEngine, freeze_heap
    from swarmlink.logs import rundir  # noqa: F401  (its writers, at the node's close)
    from swarmlink.sim.build import build_engine
    from swarmlink.sim.scenario import load_scenario
    from swarmlink.transport import udp  # noqa: F401

    scenario = load_scenario(scenario_path)
    if scenario.mode != "script":  # a user's script runs on robots only, not here
        try:
            engine = build_engine(scenario, engine_cls=NodeEngine)
            engine.attach(0, lambda data: None, scenario.robots.geo_origin)
            for k in range(3):
                engine.clock_s = k * engine.period_s
                engine.step()
            del engine
        except Exception:  # the nodes report their own errors; this was only a warm-up
            traceback.print_exc()
    freeze_heap()  # what the children share is out of their collectors' scans


def _child(request: dict[str, Any], protocol_fd: int) -> int:
    """In the forked child: become the node process ``request`` describes; its exit code."""
    from swarmlink.fleet import launch

    os.close(protocol_fd)
    zygote = os.getppid()
    os.setpgid(0, 0)  # a process group of its own, in the launcher's session (as spawned)
    # As a fresh interpreter: Ctrl-C's KeyboardInterrupt (the node closes its logs).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGCHLD):
        signal.signal(sig, signal.SIG_DFL)
    term_with_parent(zygote)
    log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    # Over the zygote's pipes: the launcher must see the zygote's stdout end when it does.
    os.dup2(null, 0)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(log)
    os.close(null)
    try:
        return int(launch.main(list(request["argv"])) or 0)
    except KeyboardInterrupt:
        traceback.print_exc()  # as the interpreter reports an uncaught one
        sys.stderr.flush()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)  # exit as a spawned node would: by SIGINT
        return 1
    except SystemExit as exc:  # argparse's errors, sys.exit(): the code a process exits with
        return 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        traceback.print_exc()
        return 1


def term_with_parent(parent: int) -> None:
    """SIGTERM this process when its parent ``parent`` (pid) dies (Linux
    ``PR_SET_PDEATHSIG``; nothing elsewhere): a zygote or launcher killed outright
    (OOM, SIGKILL) leaves no node or world running on. A SIGTERMed node or world
    writes what it holds and exits."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the call
        os.kill(os.getpid(), signal.SIGTERM)


def _reap(out: IO[str], children: set[int]) -> bool:
    """Report every child that ended; False once none is left."""
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return False
        if pid == 0:
            return True
        children.discard(pid)
        _send(out, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def _send(out: IO[str], message: dict[str, Any]) -> None:
    """One protocol line; a launcher that died (its pipe closed) is seen at stdin's end."""
    try:
        out.write(json.dumps(message) + "\n")
        out.flush()
    except OSError:
        pass


def zygote_main(scenario_path: str) -> int:
    """The zygote process: preload, then fork a node per request line on stdin."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the fleet stops it, not Ctrl-C
    # The protocol gets stdout's pipe to itself; anything printed goes to the log.
    out = os.fdopen(os.dup(1), "w")
    sys.stdout.flush()
    os.dup2(2, 1)
    _preload(scenario_path)
    _send(out, {"ready": os.getpid()})
    stdin = sys.stdin.buffer
    pending = b""
    open_input = True
    children: set[int] = set()
    kill_at: float | None = None
    while True:
        if open_input:
            ready, _, _ = select.select([stdin.fileno()], [], [], REAP_EVERY_S)
            if ready:
                chunk = os.read(stdin.fileno(), 65536)
                if not chunk:
                    # The launcher closed it, or died: no node outlives its fleet.
                    open_input = False
                    kill_at = time.monotonic() + KILL_AFTER_S
                    for child in children:
                        try:
                            os.kill(child, signal.SIGTERM)
                        except ProcessLookupError:
                            pass
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    if not line.strip():
                        continue
                    request = json.loads(line)
                    sys.stdout.flush()
                    sys.stderr.flush()
                    try:
                        pid = os.fork()
                    except OSError as exc:  # e.g. out of memory or processes
                        _send(out, {"seq": request["seq"], "pid": -1, "error": str(exc)})
                        continue
                    if pid == 0:
                        code = 1
                        try:
                            code = _child(request, out.fileno())
                        finally:
                            try:
                                sys.stdout.flush()
                                sys.stderr.flush()
                            finally:
                                os._exit(code & 0xFF if code >= 0 else 1)
                    children.add(pid)
                    _send(out, {"seq": request["seq"], "pid": pid})
        else:
            time.sleep(REAP_EVERY_S)
            if kill_at is not None and time.monotonic() > kill_at:
                kill_at = None  # a node stuck past its grace period
                for child in children:
                    try:
                        os.kill(child, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
        if not _reap(out, children) and not open_input:
            return 0


# ----------------------------------------------------------------- in the launcher


class NodeZygote:
    """The launcher's side: start the zygote, fork nodes from it, track their exits."""

    def __init__(
        self, scenario_path: Path, env: dict[str, str], log: Path, timeout_s: float = 120.0
    ):
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as handle:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "swarmlink.fleet.launch", "zygote", str(scenario_path)],
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=handle,
                process_group=0,  # see launch._spawn: the launcher's session, not Ctrl-C
            )
        self.log = log
        self.exits: dict[int, int] = {}
        #: Request number → (pid, why a fork failed): answers matched to their requests,
        #: so a late answer is never taken for the next one's.
        self._answers: dict[int, tuple[int, str | None]] = {}
        self._requests = 0
        self._cond = threading.Condition()
        self._ready = False
        self._ended = False
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()
        with self._cond:
            if not self._cond.wait_for(lambda: self._ready or self._ended, timeout_s):
                self.close()
                raise TimeoutError(f"the node zygote did not start in {timeout_s:g} s")
        if not self._ready:
            self.close()
            raise RuntimeError(f"the node zygote exited at start-up; see {log}")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue  # not the protocol's: the zygote writes only JSON lines
                with self._cond:
                    if "ready" in msg:
                        self._ready = True
                    elif "pid" in msg:
                        pid = int(msg["pid"])
                        # A new child may have a pid an earlier one had: not its exit.
                        self.exits.pop(pid, None)
                        self._answers[int(msg["seq"])] = (pid, msg.get("error"))
                    elif "exit" in msg:
                        self.exits[int(msg["exit"])] = int(msg["code"])
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def alive(self) -> bool:
        return self.proc.poll() is None and not self._ended

    def fork(self, argv: list[str], log: Path, timeout_s: float = 30.0) -> ForkedProcess:
        """A new node process running ``launch.main(argv)``, its output in ``log``."""
        log.parent.mkdir(parents=True, exist_ok=True)
        assert self.proc.stdin is not None
        with self._cond:
            seq = self._requests
            self._requests += 1
            request = {"seq": seq, "argv": argv, "log": str(log)}
            try:
                self.proc.stdin.write((json.dumps(request) + "\n").encode())
                self.proc.stdin.flush()
            except OSError:
                raise RuntimeError(f"the node zygote exited; see {self.log}") from None
            if not self._cond.wait_for(lambda: seq in self._answers or self._ended, timeout_s):
                raise TimeoutError(f"the node zygote did not fork in {timeout_s:g} s")
            if seq not in self._answers:
                raise RuntimeError(f"the node zygote exited; see {self.log}")
            pid, error = self._answers.pop(seq)
            if pid < 0:
                raise OSError(f"the node zygote could not fork: {error}")
            return ForkedProcess(self, pid, argv)

    def close(self, timeout_s: float = 15.0) -> None:
        """End of input: the zygote exits once its children have (killed after ``timeout_s``)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout_s)
        if not self._reader.is_alive() and self.proc.stdout is not None:
            # The reader has seen its end: close the pipe (else a ResourceWarning, which
            # `swarmlink fleet` reports as a numerical warning that may affect results).
            self.proc.stdout.close()


class ForkedProcess:
    """A node forked by a :class:`NodeZygote`, with the part of :class:`subprocess.Popen`'s
    interface a fleet uses (``pid``, ``poll``, ``wait``, ``kill``, ``send_signal``)."""

    def __init__(self, zygote: NodeZygote, pid: int, args: list[str]):
        self.zygote = zygote
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            with self.zygote._cond:
                code = self.zygote.exits.get(self.pid)
                if code is None and self.zygote._ended and not _exists(self.pid):
                    code = -signal.SIGKILL  # the zygote died: its exit went unreported
            self.returncode = code
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self.zygote._cond:
            while self.poll() is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                self.zygote._cond.wait(min(left, 0.2) if left is not None else 0.2)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # not a pid the system may since have given to another
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)


def _exists(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie nobody reaps has ended: it counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    fields = proc_stat_fields(pid)
    if not fields:
        return True
    return fields[0] not in (b"Z", b"X")
