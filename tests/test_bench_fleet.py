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
