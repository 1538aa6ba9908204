"""A fleet's loop timing and its host's cores (swarmlink.fleet.timing), on hand-built
ticks and /proc/stat counters with known answers."""

import numpy as np
import pytest

from swarmlink.fleet import timing

# /proc/stat: user nice system idle iowait irq softirq steal
BEFORE = [100, 0, 10, 500, 0, 0, 0, 5]


def test_steal_fraction_is_the_steal_share_of_the_elapsed_ticks():
    after = [160, 0, 20, 520, 0, 0, 0, 15]  # 100 ticks elapsed, 10 stolen
    assert timing.steal_fraction(BEFORE, after) == pytest.approx(0.10)


def test_busy_fraction_counts_everything_but_idle_and_iowait():
    # 100 ticks: 50 user, 10 system, 15 idle, 5 iowait, 10 softirq, 10 steal → 80 busy.
    after = [150, 0, 20, 515, 5, 0, 10, 15]
    assert timing.busy_fraction(BEFORE, after) == pytest.approx(0.80)


def test_host_shares_are_none_without_the_counters_or_elapsed_time():
    for share in (timing.steal_fraction, timing.busy_fraction):
        assert share(None, BEFORE) is None
        assert share(BEFORE, None) is None
        assert share(BEFORE, list(BEFORE)) is None


def test_cpu_times_reads_eight_counters_or_none():
    times = timing.cpu_times()
    assert times is None or (len(times) == 8 and all(t >= 0 for t in times))


def test_usable_cores_is_positive():
    assert 1 <= timing.usable_cores() <= (__import__("os").cpu_count() or 1)


def test_window_cpu_fraction_counts_only_loops_inside_the_window():
    ticks = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    cpu = [1.0, 1.5, 1.51, 1.52, 1.53, 2.0]  # start-up before 0.1, a burst after 0.4
    # Inside [0.1, 0.4]: 0.03 s of CPU over 0.3 s of loops.
    assert timing.window_cpu_fraction(ticks, cpu, 0.1, 0.4) == pytest.approx(0.1)
    assert timing.window_cpu_fraction(ticks, cpu, 0.0, 0.5) == pytest.approx(2.0)


def test_window_cpu_fraction_skips_a_restart_and_needs_two_loops():
    ticks = [0.0, 0.1, 0.2, 0.3]
    cpu = [5.0, 5.01, 0.5, 0.51]  # a new process from 0.2: its CPU time starts again
    assert timing.window_cpu_fraction(ticks, cpu, 0.0, 0.3) == pytest.approx(0.1)
    assert timing.window_cpu_fraction(ticks, cpu, 0.15, 0.25) is None
    assert timing.window_cpu_fraction(ticks, cpu[:2], 0.0, 0.3) is None


def test_loop_deviations_are_per_period_over_the_window_and_count_late_loops():
    ticks = {
        1: [0.0, 0.1, 0.2, 0.36, 0.46, 9.0],  # one 160 ms period (late), 9.0 outside
        2: [0.05, 0.151, 0.25],  # unsorted input is sorted: periods 101 and 99 ms
    }
    ticks[2] = ticks[2][::-1]
    dev, late = timing.loop_deviations(ticks, 0.0, 1.0, 0.1)
    np.testing.assert_allclose(np.sort(dev), [0.0, 0.0, 0.0, 0.01, 0.01, 0.6], atol=1e-9)
    assert late == 1
    dev, late = timing.loop_deviations({1: [0.5]}, 0.0, 1.0, 0.1)
    assert dev.size == 0 and late == 0


def _ticks(n_nodes, n_loops, period_s, late_every=None, lateness_s=0.0):
    """Loop starts of n_nodes nodes, each loop costing 2 ms of CPU; every
    ``late_every``-th period of each node is ``lateness_s`` longer."""
    ticks, cpu = {}, {}
    for r in range(n_nodes):
        p = np.full(n_loops - 1, period_s)
        if late_every:
            p[::late_every] += lateness_s
        t = np.concatenate([[0.0], np.cumsum(p)])
        ticks[r], cpu[r] = t.tolist(), (0.002 * np.arange(n_loops)).tolist()
    return ticks, cpu


def test_a_punctual_fleet_held_its_timing():
    ticks, cpu = _ticks(4, 101, 0.1)
    host_after = [150, 0, 20, 540, 0, 0, 0, 5]  # 100 ticks: 60 busy
    t = timing.flight_timing(
        ticks,
        cpu,
        (0.0, 10.0),
        0.1,
        host_before=BEFORE,
        host_after=host_after,
        world_cpu_fraction=0.05,
        cores=2,
    )
    assert t.loops == 400 and t.late_loops == 0 and t.held and not t.saturated
    assert t.deviation_median == pytest.approx(0.0, abs=1e-9)
    assert t.nodes_cpu_cores == pytest.approx(4 * 0.02)  # 2 ms a 100 ms loop, 4 nodes
    assert t.host_busy == pytest.approx(0.6)
    line = timing.timing_verdict(t)
    assert line.startswith("loop timing held")
    assert "0 late loops" in line and "60% busy" in line and "0.13 of 2 cores" in line


def test_late_loops_on_a_saturated_host_are_blamed_on_the_host():
    ticks, cpu = _ticks(4, 101, 0.1, late_every=2, lateness_s=0.02)  # half the loops +20 %
    host_after = [180, 0, 20, 505, 0, 0, 0, 10]  # 100 ticks: 95 busy, 5 stolen
    t = timing.flight_timing(
        ticks, cpu, (0.0, 20.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    assert not t.held and t.saturated and t.late_loops == 0  # 120 ms is not 1.5 periods
    assert t.deviation_p99 == pytest.approx(0.2)
    line = t.as_dict()["verdict"]
    assert line.startswith("loop timing did not hold")
    assert "95% busy" in line and "5.0% stolen" in line and "the host's, not the robots'" in line
    assert t.as_dict()["saturated"] is True


def test_late_loops_with_idle_cores_are_not_blamed_on_the_host():
    ticks, cpu = _ticks(2, 101, 0.1, late_every=3, lateness_s=0.1)  # 200 ms periods
    host_after = [130, 0, 20, 560, 0, 0, 0, 5]  # 100 ticks: 40 busy
    t = timing.flight_timing(
        ticks, cpu, (0.0, 20.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    assert not t.held and not t.saturated and t.late_loops == 2 * 34
    assert "cores to spare" in timing.timing_verdict(t)


def test_verdict_without_host_counters_or_loops():
    ticks, cpu = _ticks(2, 11, 0.1)
    t = timing.flight_timing(ticks, cpu, (0.0, 2.0), 0.1, cores=2)  # off Linux: no counters
    assert t.host_busy is None and t.held and "of 2 cores" in timing.timing_verdict(t)
    late, cpu = _ticks(2, 11, 0.1, late_every=2, lateness_s=0.1)
    t = timing.flight_timing(late, cpu, (0.0, 5.0), 0.1, cores=2)
    assert not t.saturated and "host load unknown" in timing.timing_verdict(t)
    t = timing.flight_timing({}, {}, (0.0, 1.0), 0.1, cores=2)
    assert t.loops == 0 and not t.held
    assert timing.timing_verdict(t) == "loop timing: no loops measured in the flight window"


def test_host_busy_is_at_least_the_fleets_own_share():
    # /proc/stat saw 10 % busy, but 4 nodes at 20 % of a core each and a world at 40 %
    # took 1.2 of 2 cores (tick-sampled counters miss short loops): 60 %.
    ticks, _ = _ticks(4, 11, 0.1)
    cpu = {r: (0.02 * np.arange(11)).tolist() for r in ticks}
    host_after = [110, 0, 10, 590, 0, 0, 0, 5]  # 100 ticks: 10 busy
    t = timing.flight_timing(
        ticks,
        cpu,
        (0.0, 2.0),
        0.1,
        host_before=BEFORE,
        host_after=host_after,
        world_cpu_fraction=0.4,
        cores=2,
    )
    assert t.nodes_cpu_cores == pytest.approx(0.8) and t.host_busy == pytest.approx(0.6)
