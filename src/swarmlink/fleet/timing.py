"""How well a fleet's loops kept time, and whether its host let them.

A fleet's nodes, world and ground station share the host's cores. When they need more
CPU than the cores give, loops start late however good the robot code is: on this
project's 2-core VM, 50 nodes keep the field's Buzz timing (median deviation ≤ 1 %, p99
≤ 5 %) in the host's fast minutes and miss it by far in its slow ones, when a loop costs
~1.7× the CPU. A user reading a fleet's loop timing needs to know which of the two they
are looking at, so :func:`flight_timing` puts the timing over the flight window beside
what the host's cores did meanwhile (``/proc/stat``: busy and stolen shares) and what
the fleet's own processes took of them, and :func:`timing_verdict` says it in one line.

Everything here is pure but :func:`cpu_times` (which reads ``/proc/stat``; None off
Linux) and :func:`usable_cores`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BUZZ_MEDIAN_DEVIATION",
    "BUZZ_P99_DEVIATION",
    "LATE_PERIODS",
    "SATURATED_BUSY",
    "FlightTiming",
    "busy_fraction",
    "cpu_times",
    "flight_timing",
    "loop_deviations",
    "steal_fraction",
    "timing_verdict",
    "usable_cores",
    "window_cpu_fraction",
]

#: The field's Buzz loop: median |T − T₀| / T₀ at most this (1 %)…
BUZZ_MEDIAN_DEVIATION = 0.01
#: …and its 99th percentile at most this (5 %).
BUZZ_P99_DEVIATION = 0.05
#: A loop period longer than this many nominal periods counts as a late loop.
LATE_PERIODS = 1.5
#: Host cores busier than this share (stolen time included) over the flight: saturated.
SATURATED_BUSY = 0.85

# /proc/stat's first eight counters: user nice system idle iowait irq softirq steal.
_IDLE, _IOWAIT, _STEAL = 3, 4, 7


def cpu_times() -> list[int] | None:
    """The host's CPU time split (``/proc/stat``'s first eight counters, in ticks), or
    None where it cannot be read."""
    try:
        with open("/proc/stat") as f:
            values = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return values if len(values) == 8 else None


def _elapsed(before: Sequence[int] | None, after: Sequence[int] | None) -> list[int] | None:
    if before is None or after is None:
        return None
    delta = [b - a for a, b in zip(before, after, strict=True)]
    return delta if sum(delta) > 0 else None


def steal_fraction(before: Sequence[int] | None, after: Sequence[int] | None) -> float | None:
    """Share (0..1) of the CPU time between two :func:`cpu_times` that the hypervisor
    gave to other machines (``steal``); None without both or without elapsed time."""
    delta = _elapsed(before, after)
    return None if delta is None else delta[_STEAL] / sum(delta)


def busy_fraction(before: Sequence[int] | None, after: Sequence[int] | None) -> float | None:
    """Share (0..1) of the host's CPU time between two :func:`cpu_times` that was not
    idle (neither ``idle`` nor ``iowait``): every process's work, and stolen time,
    which was not this host's to use either."""
    delta = _elapsed(before, after)
    if delta is None:
        return None
    return 1.0 - (delta[_IDLE] + delta[_IOWAIT]) / sum(delta)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def window_cpu_fraction(
    ticks_s: Sequence[float], cpu_s: Sequence[float], lo: float, hi: float
) -> float | None:
    """A node's CPU time / wall time between its loop starts in ``[lo, hi]`` (s of the
    monotonic clock), from the CPU time it sampled at each (``ticks_cpu_s``). Pairs of
    loop starts that straddle a restart (CPU time going back) are left out; None
    without two loop starts in the window."""
    if len(ticks_s) != len(cpu_s):
        return None
    t = np.asarray(ticks_s, dtype=float)
    c = np.asarray(cpu_s, dtype=float)
    order = np.argsort(t, kind="stable")
    t, c = t[order], c[order]
    inside = (t >= lo) & (t <= hi)
    pair = inside[1:] & inside[:-1]
    dt, dc = np.diff(t)[pair], np.diff(c)[pair]
    keep = dc >= 0
    wall = float(dt[keep].sum())
    return float(dc[keep].sum()) / wall if wall > 0 else None


def loop_deviations(
    ticks_by_robot: Mapping[int, Sequence[float]], lo: float, hi: float, period_s: float
) -> tuple[np.ndarray, int]:
    """Every node's loop periods between its loop starts in ``[lo, hi]``, as
    ``|T − period| / period`` (one array over all nodes), and how many periods were
    longer than :data:`LATE_PERIODS` periods (late loops)."""
    periods = []
    for ticks in ticks_by_robot.values():
        t = np.sort(np.asarray(ticks, dtype=float))
        t = t[(t >= lo) & (t <= hi)]
        if t.size > 1:
            periods.append(np.diff(t))
    p = np.concatenate(periods) if periods else np.zeros(0)
    late = int(np.count_nonzero(p > LATE_PERIODS * period_s))
    return np.abs(p - period_s) / period_s, late


@dataclass(frozen=True)
class FlightTiming:
    """A fleet's loop timing over its flight window, and its host meanwhile.

    Attributes:
        loops: loop periods measured (all nodes).
        deviation_median: median |T − T₀| / T₀ (None without loops).
        deviation_p99: its 99th percentile (None without loops).
        late_loops: periods longer than :data:`LATE_PERIODS` · T₀.
        held: the Buzz loop's timing held (median ≤ 1 %, p99 ≤ 5 %).
        cores: cores the fleet could run on.
        host_busy: share of those cores' time that was busy (stolen time included),
            0..1; None off Linux. At least the fleet's own share: ``/proc/stat`` is
            sampled at the kernel's tick, and loops of a few ms that run between ticks
            go partly uncounted there, while the processes' CPU times are exact.
        host_steal: share stolen by the hypervisor, 0..1; None off Linux.
        nodes_cpu_cores: the node processes' CPU over the window, in cores (None
            without node CPU samples).
        world_cpu_cores: the world process's CPU over its run, in cores (None if it
            left no record).
    """

    loops: int
    deviation_median: float | None
    deviation_p99: float | None
    late_loops: int
    held: bool
    cores: int
    host_busy: float | None
    host_steal: float | None
    nodes_cpu_cores: float | None
    world_cpu_cores: float | None

    @property
    def saturated(self) -> bool:
        """The host's cores were busier than :data:`SATURATED_BUSY` over the flight."""
        return self.host_busy is not None and self.host_busy > SATURATED_BUSY

    def as_dict(self) -> dict:
        """JSON-ready fields, ``saturated`` and the one-line ``verdict`` included."""
        out = {name: getattr(self, name) for name in self.__dataclass_fields__}
        out["saturated"] = self.saturated
        out["verdict"] = timing_verdict(self)
        return out


def flight_timing(
    ticks_by_robot: Mapping[int, Sequence[float]],
    tick_cpu_by_robot: Mapping[int, Sequence[float]],
    window_s: tuple[float, float],
    period_s: float,
    *,
    host_before: Sequence[int] | None = None,
    host_after: Sequence[int] | None = None,
    world_cpu_fraction: float | None = None,
    cores: int | None = None,
) -> FlightTiming:
    """The loop timing of a fleet's nodes over ``window_s`` (monotonic s) and what the
    host did meanwhile.

    Args:
        ticks_by_robot: each node's loop start times (monotonic clock, s).
        tick_cpu_by_robot: each node's process CPU time at those starts (s).
        window_s: the flight window ``(lo, hi)``.
        period_s: the nominal loop period T₀ (s).
        host_before, host_after: :func:`cpu_times` at the window's ends (None: unknown).
        world_cpu_fraction: the world process's CPU time / wall time.
        cores: the cores the fleet ran on (None: :func:`usable_cores`).
    """
    lo, hi = window_s
    dev, late = loop_deviations(ticks_by_robot, lo, hi, period_s)
    median = float(np.median(dev)) if dev.size else None
    p99 = float(np.quantile(dev, 0.99)) if dev.size else None
    held = (
        median is not None
        and p99 is not None
        and median <= BUZZ_MEDIAN_DEVIATION
        and p99 <= BUZZ_P99_DEVIATION
    )
    node_cpu = [
        f
        for robot, ticks in ticks_by_robot.items()
        if (f := window_cpu_fraction(ticks, tick_cpu_by_robot.get(robot, ()), lo, hi)) is not None
    ]
    nodes_cores = float(sum(node_cpu)) if node_cpu else None
    busy = busy_fraction(host_before, host_after)
    n_cores = int(cores) if cores is not None else usable_cores()
    fleet_cores = sum(c for c in (nodes_cores, world_cpu_fraction) if c is not None)
    if busy is not None:
        busy = min(max(busy, fleet_cores / n_cores), 1.0)
    return FlightTiming(
        loops=int(dev.size),
        deviation_median=median,
        deviation_p99=p99,
        late_loops=late,
        held=held,
        cores=n_cores,
        host_busy=busy,
        host_steal=steal_fraction(host_before, host_after),
        nodes_cpu_cores=nodes_cores,
        world_cpu_cores=world_cpu_fraction,
    )


def timing_verdict(timing: FlightTiming) -> str:
    """One line for the user: did the loops keep the Buzz loop's timing, and if not,
    was the host's CPU the reason."""
    if timing.deviation_median is None or timing.deviation_p99 is None:
        return "loop timing: no loops measured in the flight window"
    numbers = (
        f"median deviation {timing.deviation_median:.2%}, p99 {timing.deviation_p99:.2%} "
        f"(the field's Buzz loop: ≤ {BUZZ_MEDIAN_DEVIATION:.0%}, ≤ {BUZZ_P99_DEVIATION:.0%}), "
        f"{timing.late_loops} late loop{'s' if timing.late_loops != 1 else ''}"
    )
    fleet_cores = [c for c in (timing.nodes_cpu_cores, timing.world_cpu_cores) if c is not None]
    use = f"the fleet used {sum(fleet_cores):.2f} of {timing.cores} cores" if fleet_cores else ""
    if timing.host_busy is None:
        host = use or f"{timing.cores} cores"
    else:
        host = f"the host's {timing.cores} cores were {timing.host_busy:.0%} busy"
        if timing.host_steal:
            host += f" ({timing.host_steal:.1%} stolen by the hypervisor)"
        if use:
            host += f", {use}"
    if timing.held:
        return f"loop timing held: {numbers}; {host}"
    if timing.saturated:
        return (
            f"loop timing did not hold: {numbers}; {host}: the lateness is the host's, "
            "not the robots' (fly fewer nodes, or on more cores)"
        )
    if timing.host_busy is None:
        return f"loop timing did not hold: {numbers}; {host} (host load unknown)"
    return (
        f"loop timing did not hold: {numbers}; {host}: the loops woke late with cores to "
        "spare (bursts of other work, or the scheduler)"
    )
