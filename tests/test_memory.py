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
    env = {**os.environ, **env_extra}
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


def test_build_engine_asks_from_the_threshold_on(monkeypatch):
    from swarmlink.sim import build
    from swarmlink.sim.scenario import load_scenario

    calls = []
    monkeypatch.setattr(build, "keep_freed_memory", lambda: calls.append(1) or True)
    sc = load_scenario("large-swarm", ["robots.count=30", "robots.arena_m=[40, 40]",
                                       "robots.require_connected=false"])  # fmt: skip
    monkeypatch.setattr(build, "KEEP_FREED_MIN_ROBOTS", 31)
    build.build_engine(sc)
    assert calls == []
    monkeypatch.setattr(build, "KEEP_FREED_MIN_ROBOTS", 30)
    build.build_engine(sc)
    assert calls == [1]
