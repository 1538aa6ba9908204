"""A fleet's loop timing and its host's cores (swarmlink.fleet.timing), on hand-built
ticks and /proc/stat counters with known answers."""

import json
import os
import time

import numpy as np
import pytest

from swarmlink.fleet import timing

# /proc/stat: user nice system idle iowait irq softirq steal
BEFORE = [100, 0, 10, 500, 0, 0, 0, 5]

STAT = """cpu  30 2 10 100 1 0 1 0 0 0
cpu0 10 1 5 60 1 0 1 0 0 0
cpu1 20 1 5 40 0 0 0 0 0 0
cpu12 1 1 1 1 1 1 1 1 0 0
intr 586258 0 0
ctxt 123
"""


def test_parse_cpu_times_reads_the_cpus_asked_for():
    assert timing.parse_cpu_times(STAT) == [30, 2, 10, 100, 1, 0, 1, 0]  # every CPU
    assert timing.parse_cpu_times(STAT, {1}) == [20, 1, 5, 40, 0, 0, 0, 0]
    # cpu1 and cpu12 are different CPUs; the sum is over the ones asked for.
    assert timing.parse_cpu_times(STAT, [1, 12]) == [21, 2, 6, 41, 1, 1, 1, 1]
    assert timing.parse_cpu_times(STAT, {7}) is None
    assert timing.parse_cpu_times("cpu 1 2 3\n") is None  # too few counters
    assert timing.parse_cpu_times("cpu 1 2 x 4 5 6 7 8\n") is None
    assert timing.parse_cpu_times("") is None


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


def test_cpu_times_of_this_process_cpus_and_their_count():
    times = timing.cpu_times()
    assert times is None or (len(times) == 8 and all(t >= 0 for t in times))
    cores = timing.usable_cores()
    assert 1 <= cores <= (os.cpu_count() or 1)
    if hasattr(os, "sched_getaffinity") and times is not None:
        mine = timing.cpu_times(os.sched_getaffinity(0))
        every = timing.cpu_times(range(4096))  # read later: counters only grow
        assert mine is not None and sum(mine) <= sum(every)
        one = timing.cpu_times({min(os.sched_getaffinity(0))})
        assert one is not None and sum(one) <= sum(every)


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="Linux /proc only")
def test_process_cpu_s_follows_this_process_cpu_time():
    before = timing.process_cpu_s(os.getpid())
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass
    after = timing.process_cpu_s(os.getpid())
    assert 0.15 <= after - before <= 1.0  # ticks of 10 ms
    assert timing.process_cpu_s(2**22 + 12345) is None  # no such process
    assert timing.proc_stat_fields(os.getpid())[0] == b"R"  # the state field first
    assert timing.proc_stat_fields(2**22 + 12345) is None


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
        2: [0.25, 0.151, 0.05],  # unsorted input is sorted: periods 101 and 99 ms
    }
    dev, late = timing.loop_deviations(ticks, 0.0, 1.0, 0.1)
    np.testing.assert_allclose(np.sort(dev), [0.0, 0.0, 0.0, 0.01, 0.01, 0.6], atol=1e-9)
    assert late == 1
    dev, late = timing.loop_deviations({1: [0.5]}, 0.0, 1.0, 0.1)
    assert dev.size == 0 and late == 0


def test_a_restarted_nodes_gap_is_not_a_loop_period():
    # Two processes of one node: 3 s apart, CPU time starting again in the second.
    ticks = {1: [1.0, 1.1, 1.2, 4.2, 4.3, 4.4]}
    cpu = {1: [5.0, 5.002, 5.004, 0.5, 0.502, 0.504]}
    dev, late = timing.loop_deviations(ticks, 0.0, 10.0, 0.1, cpu)
    assert dev.size == 4 and late == 0 and dev.max() < 1e-9
    dev, late = timing.loop_deviations(ticks, 0.0, 10.0, 0.1)  # without CPU times: one gap
    assert dev.size == 5 and late == 1


def _ticks(n_nodes, n_loops, period_s, late_every=None, lateness_s=0.0, cpu_per_loop_s=0.002):
    """Loop starts of n_nodes nodes, each loop costing ``cpu_per_loop_s`` of CPU; every
    ``late_every``-th period of each node is ``lateness_s`` longer."""
    ticks, cpu = {}, {}
    for r in range(n_nodes):
        p = np.full(n_loops - 1, period_s)
        if late_every:
            p[::late_every] += lateness_s
        t = np.concatenate([[0.0], np.cumsum(p)])
        ticks[r], cpu[r] = t.tolist(), (cpu_per_loop_s * np.arange(n_loops)).tolist()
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
        world_cpu_cores=0.05,
        cores=2,
    )
    assert t.loops == 400 and t.late_loops == 0 and t.held and not t.saturated
    assert t.deviation_median == pytest.approx(0.0, abs=1e-9)
    assert t.nodes_cpu_cores == pytest.approx(4 * 0.02)  # 2 ms a 100 ms loop, 4 nodes
    assert t.fleet_cpu_cores == pytest.approx(0.13)
    assert t.host_busy == pytest.approx(0.6)
    line = timing.timing_verdict(t)
    assert line.startswith("loop timing held")
    assert "0 late loops" in line and "2 cores were 60% busy" in line
    assert "the fleet used 0.13 cores" in line and "stolen" not in line
    assert json.loads(json.dumps(t.as_dict())) == t.as_dict()  # JSON-ready


def test_held_timing_on_a_saturated_host_is_still_held():
    ticks, cpu = _ticks(4, 101, 0.1)
    host_after = [190, 0, 20, 505, 0, 0, 0, 5]  # 100 ticks: 95 busy
    t = timing.flight_timing(
        ticks, cpu, (0.0, 10.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    assert t.held and t.saturated and timing.timing_verdict(t).startswith("loop timing held")


def test_late_loops_when_the_fleet_filled_the_cores():
    # Half the loops +20 %, nodes at 45 % of a core each: 1.8 of 2 cores, 95 % busy.
    ticks, cpu = _ticks(4, 101, 0.1, late_every=2, lateness_s=0.02, cpu_per_loop_s=0.0495)
    host_after = [180, 0, 20, 505, 0, 0, 0, 10]  # 100 ticks: 95 busy, 5 stolen
    t = timing.flight_timing(
        ticks, cpu, (0.0, 20.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    assert not t.held and t.saturated and t.late_loops == 0  # 120 ms is not 1.5 periods
    assert t.deviation_p99 == pytest.approx(0.2)
    line = t.as_dict()["verdict"]
    assert line.startswith("loop timing did not hold")
    assert "were 95% busy (5.0% stolen by the hypervisor)" in line
    assert "the fleet needs more CPU than the 2 cores give" in line
    assert t.as_dict()["saturated"] is True


def test_late_loops_when_other_work_filled_the_cores():
    ticks, cpu = _ticks(4, 101, 0.1, late_every=2, lateness_s=0.02)  # 0.07 cores
    host_after = [180, 0, 20, 505, 0, 0, 0, 10]  # 95 % of 2 cores busy
    t = timing.flight_timing(
        ticks, cpu, (0.0, 20.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    line = timing.timing_verdict(t)
    assert t.saturated and "other work on the host took 1.83 of the 2 cores" in line


def test_late_loops_on_cores_not_saturated_on_average():
    ticks, cpu = _ticks(2, 101, 0.1, late_every=3, lateness_s=0.1)  # 200 ms periods
    host_after = [130, 0, 20, 560, 0, 0, 0, 5]  # 100 ticks: 40 busy
    t = timing.flight_timing(
        ticks, cpu, (0.0, 20.0), 0.1, host_before=BEFORE, host_after=host_after, cores=2
    )
    assert not t.held and not t.saturated and t.late_loops == 2 * 34
    assert "not saturated on average" in timing.timing_verdict(t)


def test_host_busy_is_at_least_the_fleets_own_share_and_at_most_all():
    # /proc/stat saw 10 % busy, but 4 nodes at 20 % of a core each and a world at 40 %
    # took 1.2 of 2 cores (tick-sampled counters miss short loops): 60 %.
    ticks, cpu = _ticks(4, 11, 0.1, cpu_per_loop_s=0.02)
    host_after = [110, 0, 10, 590, 0, 0, 0, 5]  # 100 ticks: 10 busy
    kw = dict(host_before=BEFORE, host_after=host_after, cores=2)
    t = timing.flight_timing(ticks, cpu, (0.0, 2.0), 0.1, world_cpu_cores=0.4, **kw)
    assert t.nodes_cpu_cores == pytest.approx(0.8) and t.host_busy == pytest.approx(0.6)
    t = timing.flight_timing(ticks, cpu, (0.0, 2.0), 0.1, world_cpu_cores=3.0, **kw)
    assert t.host_busy == 1.0


def test_without_host_counters_the_fleets_own_share_decides():
    ticks, cpu = _ticks(2, 11, 0.1)
    t = timing.flight_timing(ticks, cpu, (0.0, 2.0), 0.1, cores=1)  # off Linux
    line = timing.timing_verdict(t)
    assert t.host_busy is None and t.held and "0.04 cores of 1 core (host load unknown)" in line
    late, busy_cpu = _ticks(2, 11, 0.1, late_every=2, lateness_s=0.1, cpu_per_loop_s=0.14)
    t = timing.flight_timing(late, busy_cpu, (0.0, 5.0), 0.1, cores=2)  # 1.87 of 2 cores
    assert t.host_busy is None and t.saturated
    assert "the fleet needs more CPU" in timing.timing_verdict(t)
    t = timing.flight_timing(late, {}, (0.0, 5.0), 0.1, cores=2)  # nothing known at all
    assert not t.saturated and "2 cores, host load unknown" in timing.timing_verdict(t)


def test_no_loops_and_bad_core_counts():
    t = timing.flight_timing({}, {}, (0.0, 1.0), 0.1, cores=2)
    assert t.loops == 0 and not t.held
    assert timing.timing_verdict(t) == "loop timing: no loops measured in the flight window"
    with pytest.raises(ValueError, match="cores"):
        timing.flight_timing({}, {}, (0.0, 1.0), 0.1, cores=0)
