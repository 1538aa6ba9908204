"""The fleet benchmark's memory accounting (benchmarks/fleet.py; its CPU accounting is
swarmlink.fleet.timing's, tested in test_fleet_timing.py)."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "fleet.py"
_spec = importlib.util.spec_from_file_location("bench_fleet", _PATH)
bench_fleet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_fleet)


@pytest.mark.skipif(not Path("/proc/self/smaps_rollup").exists(), reason="Linux /proc only")
def test_pss_counts_a_shared_buffer_half_to_each_of_two_processes():
    import mmap
    import os

    size = 64 * 2**20
    shared = mmap.mmap(-1, size)  # anonymous, shared with the child after fork
    shared.write(b"\1" * size)  # touched: resident
    to_parent, from_child = os.pipe()
    to_child, from_parent = os.pipe()
    before = bench_fleet.pss_mb(os.getpid())
    pid = os.fork()
    if pid == 0:
        shared.read()  # touch every page in the child too
        os.write(from_child, b"x")
        os.read(to_child, 1)
        os._exit(0)
    try:
        assert os.read(to_parent, 1) == b"x"
        after = bench_fleet.pss_mb(os.getpid())
        # Two sharers: at least 32 MB of the 64 MB leave this process's share (RSS would
        # not move), and at most half of everything it held (pages shared since the fork).
        assert 28.0 <= before - after <= before / 2 + 4.0
    finally:
        os.write(from_parent, b"y")
        os.waitpid(pid, 0)
    assert bench_fleet.pss_mb(2**22 + 12345) is None  # no such process
