"""The fleet benchmark's host-steal accounting (benchmarks/fleet.py)."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "fleet.py"
_spec = importlib.util.spec_from_file_location("bench_fleet", _PATH)
bench_fleet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_fleet)


def test_steal_fraction_is_the_steal_share_of_the_elapsed_ticks():
    # user nice system idle iowait irq softirq steal
    before = [100, 0, 10, 500, 0, 0, 0, 5]
    after = [160, 0, 20, 520, 0, 0, 0, 15]  # 100 ticks elapsed, 10 stolen
    assert bench_fleet.steal_fraction(before, after) == pytest.approx(0.10)


def test_steal_fraction_is_none_without_the_counters_or_elapsed_time():
    ticks = [1, 2, 3, 4, 5, 6, 7, 8]
    assert bench_fleet.steal_fraction(None, ticks) is None
    assert bench_fleet.steal_fraction(ticks, None) is None
    assert bench_fleet.steal_fraction(ticks, list(ticks)) is None


def test_cpu_times_reads_eight_counters_or_none():
    times = bench_fleet.cpu_times()
    assert times is None or (len(times) == 8 and all(t >= 0 for t in times))


def test_window_cpu_fraction_counts_only_loops_inside_the_window():
    ticks = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    cpu = [1.0, 1.5, 1.51, 1.52, 1.53, 2.0]  # start-up before 0.1, a burst after 0.4
    # Inside [0.1, 0.4]: 0.03 s of CPU over 0.3 s of loops.
    assert bench_fleet.window_cpu_fraction(ticks, cpu, 0.1, 0.4) == pytest.approx(0.1)
    assert bench_fleet.window_cpu_fraction(ticks, cpu, 0.0, 0.5) == pytest.approx(2.0)


def test_window_cpu_fraction_skips_a_restart_and_needs_two_loops():
    ticks = [0.0, 0.1, 0.2, 0.3]
    cpu = [5.0, 5.01, 0.5, 0.51]  # a new process from 0.2: its CPU time starts again
    assert bench_fleet.window_cpu_fraction(ticks, cpu, 0.0, 0.3) == pytest.approx(0.1)
    assert bench_fleet.window_cpu_fraction(ticks, cpu, 0.15, 0.25) is None
    assert bench_fleet.window_cpu_fraction(ticks, cpu[:2], 0.0, 0.3) is None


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
