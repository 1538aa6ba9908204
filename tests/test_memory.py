"""swarmlink._memory: large swarms keep freed memory for the next step (glibc)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from swarmlink import _memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Frees a 200 MB array and reports whether its pages left the process (RSS fell).
_PROBE = """
import sys
import numpy as np
from swarmlink._memory import keep_freed_memory
applied = keep_freed_memory()
def rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
a = np.ones(25_000_000)
held = rss_mb()
del a
print(applied, held - rss_mb())
"""


def _probe(env_extra: dict[str, str]) -> tuple[bool, float]:
    # The runner's own malloc settings must not decide the outcome.
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in (_memory.MALLOC_ENV, "GLIBC_TUNABLES", "LD_PRELOAD")
        and not k.startswith("MALLOC_")
    }
    env.update(env_extra)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    applied, freed_mb = out.stdout.split()
    return applied == "True", float(freed_mb)


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt")
def test_freed_blocks_stay_with_the_process_once_set():
    applied, freed_mb = _probe({})
    assert applied
    assert freed_mb < 20  # the 200 MB block went back to the heap, not to the kernel


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt")
def test_the_environment_can_leave_malloc_alone():
    applied, freed_mb = _probe({_memory.MALLOC_ENV: "default"})
    assert not applied
    assert freed_mb > 150  # munmap'ed at once, as glibc does by default


def test_swarmlink_run_asks_from_the_threshold_on(monkeypatch, tmp_path):
    """``swarmlink run`` keeps freed memory for a large swarm only; the library alone
    never changes malloc."""
    from typer.testing import CliRunner

    from swarmlink import cli
    from swarmlink.sim import build

    calls = []
    monkeypatch.setattr(_memory, "keep_freed_memory", lambda: calls.append(1) or True)
    args = ["run", "large-swarm", "--quiet", "--set", "robots.count=30", "--set",
            "robots.arena_m=[40, 40]", "--set", "robots.require_connected=false",
            "--set", "duration_s=0.2"]  # fmt: skip
    monkeypatch.setattr(_memory, "KEEP_FREED_MIN_ROBOTS", 31)
    assert CliRunner().invoke(cli.app, [*args, "--out", str(tmp_path / "a")]).exit_code == 0
    assert calls == []
    monkeypatch.setattr(_memory, "KEEP_FREED_MIN_ROBOTS", 30)
    assert CliRunner().invoke(cli.app, [*args, "--out", str(tmp_path / "b")]).exit_code == 0
    assert calls == [1]
    assert not hasattr(build, "keep_freed_memory")
