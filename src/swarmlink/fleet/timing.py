"""How well a fleet's loops kept time, and whether its host let them.

A fleet's nodes, world and ground station share the host's cores. When they need more
CPU than the cores give, loops start late however good the robot code is: on this
project's 2-core VM, 50 nodes keep the field's Buzz timing (median deviation ≤ 1 %, p99
≤ 5 %) in the host's fast minutes and miss it by far in its slow ones, when a loop costs
~1.7× the CPU. A user reading a fleet's loop timing needs to know which of the two they
are looking at, so :func:`flight_timing` puts the timing over the flight window beside
what the host's cores did meanwhile (``/proc/stat``: busy and stolen shares) and what
the fleet's own processes took of them, and :func:`timing_verdict` says it in one line.

Everything here is pure but :func:`cpu_times` and :func:`process_cpu_s` (which read
``/proc``; None off Linux), :func:`usable_cores`, and :func:`flight_timing` when it is
not told the cores. A cgroup CPU quota (``cpu.max``) is seen by none of them.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "BUZZ_MEDIAN_DEVIATION",
    "GOAL_P99_DEVIATION",
    "LATE_PERIODS",
    "SATURATED_BUSY",
    "FlightTiming",
    "busy_fraction",
    "cpu_times",
    "flight_timing",
    "loop_deviations",
    "node_cpu_fractions",
    "parse_cpu_times",
    "proc_stat_fields",
    "process_cpu_s",
    "steal_fraction",
    "timing_verdict",
    "usable_cores",
    "window_cpu_fraction",
]

#: The field's Buzz loop: median |T − T₀| / T₀ at most this (1 %).
BUZZ_MEDIAN_DEVIATION = 0.01
#: The fleet's goal for the 99th percentile of |T − T₀| / T₀ (5 %; not a field figure).
GOAL_P99_DEVIATION = 0.05
#: A loop period longer than this many nominal periods counts as a late loop.
LATE_PERIODS = 1.5
#: Host cores busier than this share (stolen time included) over the flight: saturated.
SATURATED_BUSY = 0.85

# /proc/stat's first eight counters: user nice system idle iowait irq softirq steal.
_IDLE, _IOWAIT, _STEAL = 3, 4, 7


def parse_cpu_times(stat_text: str, cpus: Iterable[int] | None = None) -> list[int] | None:
    """The first eight CPU time counters (ticks) of a ``/proc/stat`` text: of the
    ``cpu`` line (every online CPU) where ``cpus`` is None, else the sum of the
    ``cpuN`` lines of those CPUs; None if the text has none of them."""
    want = None if cpus is None else set(cpus)
    total: list[int] | None = None
    for line in stat_text.splitlines():
        name, _, rest = line.partition(" ")
        if not name.startswith("cpu"):
            continue
        if want is None:
            if name != "cpu":
                continue
        elif not (name[3:].isdigit() and int(name[3:]) in want):
            continue
        try:
            values = [int(x) for x in rest.split()[:8]]
        except ValueError:
            return None
        if len(values) != 8:
            return None
        total = values if total is None else [a + b for a, b in zip(total, values, strict=True)]
    return total


def cpu_times(cpus: Iterable[int] | None = None) -> list[int] | None:
    """The CPU time split (eight ``/proc/stat`` counters: user nice system idle iowait irq
    softirq steal, in ticks) of the CPUs this process may run on (``cpus``: those CPUs
    instead), or None where it cannot be read."""
    if cpus is None:
        cpus = _affinity()
    try:
        with open("/proc/stat") as f:
            return parse_cpu_times(f.read(), cpus)
    except OSError:
        return None


def proc_stat_fields(pid: int) -> list[bytes] | None:
    """The fields of ``/proc/PID/stat`` after the command name (state first), or None
    where it cannot be read (no such process, not Linux)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    # The command name may hold spaces and parentheses: the fields follow the last ")".
    _, paren, rest = stat.rpartition(b")")
    return rest.split() if paren else None


def process_cpu_s(pid: int) -> float | None:
    """CPU time (user + system, s) a process has used so far, from
    ``/proc/PID/stat``; None where unavailable (no such process, not Linux)."""
    fields = proc_stat_fields(pid)
    try:
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (TypeError, ValueError, IndexError, AttributeError, OSError):
        return None


def _affinity() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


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
    """Cores this process may run on (its affinity mask where the OS has one): the
    CPUs whose counters :func:`cpu_times` sums by default."""
    mask = _affinity()
    return len(mask) if mask else os.cpu_count() or 1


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


def node_cpu_fractions(
    ticks_by_robot: Mapping[int, Sequence[float]],
    tick_cpu_by_robot: Mapping[int, Sequence[float]],
    lo: float,
    hi: float,
) -> list[float]:
    """:func:`window_cpu_fraction` of every node that has one in ``[lo, hi]``."""
    return [
        f
        for robot, ticks in ticks_by_robot.items()
        if (f := window_cpu_fraction(ticks, tick_cpu_by_robot.get(robot, ()), lo, hi)) is not None
    ]


def loop_deviations(
    ticks_by_robot: Mapping[int, Sequence[float]],
    lo: float,
    hi: float,
    period_s: float,
    tick_cpu_by_robot: Mapping[int, Sequence[float]] | None = None,
) -> tuple[np.ndarray, int]:
    """Every node's loop periods between its loop starts in ``[lo, hi]``, as
    ``|T − period| / period`` (one array over all nodes), and how many periods were
    longer than :data:`LATE_PERIODS` periods (late loops).

    A node's ticks may come from several processes (a restarted node): with its CPU
    times at those ticks (``tick_cpu_by_robot``), the gap between two processes (CPU
    time going back) is not a loop period."""
    periods = []
    for robot, ticks in ticks_by_robot.items():
        t = np.asarray(ticks, dtype=float)
        order = np.argsort(t, kind="stable")
        t = t[order]
        cpu = None if tick_cpu_by_robot is None else tick_cpu_by_robot.get(robot)
        same_process = np.ones(max(t.size - 1, 0), dtype=bool)
        if cpu is not None and len(cpu) == t.size:
            same_process = np.diff(np.asarray(cpu, dtype=float)[order]) >= 0
        inside = (t >= lo) & (t <= hi)
        pair = inside[1:] & inside[:-1] & same_process
        periods.append(np.diff(t)[pair])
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
        held: the goal held: median ≤ 1 % (the field's Buzz loop) and p99 ≤ 5 %.
        cores: cores the fleet could run on (its affinity mask).
        host_busy: share of those cores' time that was busy (stolen time included),
            0..1; None off Linux. At least the fleet's own share: ``/proc/stat`` is
            sampled at the kernel's tick, and loops of a few ms that run between ticks
            go partly uncounted there, while the processes' CPU times are exact.
        host_steal: share of it stolen by the hypervisor, 0..1; None off Linux.
        nodes_cpu_cores: the node processes' CPU over the window, in cores (None
            without node CPU samples).
        world_cpu_cores: the world process's CPU, in cores: over the window where it
            was sampled at both ends, else over its whole run (None: no record).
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
    def fleet_cpu_cores(self) -> float | None:
        """Nodes and world together, in cores (None if neither is known)."""
        known = [c for c in (self.nodes_cpu_cores, self.world_cpu_cores) if c is not None]
        return float(sum(known)) if known else None

    @property
    def saturated(self) -> bool:
        """The cores were busier than :data:`SATURATED_BUSY` over the flight (off Linux:
        the fleet's own share was)."""
        busy = self.host_busy
        if busy is None and self.fleet_cpu_cores is not None:
            busy = self.fleet_cpu_cores / self.cores
        return busy is not None and busy > SATURATED_BUSY

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields, with ``saturated`` and the one-line ``verdict``."""
        out: dict[str, Any] = {name: getattr(self, name) for name in self.__dataclass_fields__}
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
    world_cpu_cores: float | None = None,
    cores: int | None = None,
) -> FlightTiming:
    """The loop timing of a fleet's nodes over ``window_s`` and what the host did
    meanwhile.

    Args:
        ticks_by_robot: each node's loop start times (monotonic clock, s; a restarted
            node's processes one after the other).
        tick_cpu_by_robot: each node's process CPU time at those starts (s).
        window_s: the flight window ``(lo, hi)``, monotonic s.
        period_s: the nominal loop period T₀ (s).
        host_before, host_after: :func:`cpu_times` at the window's ends (None: unknown).
        world_cpu_cores: the world process's CPU time / wall time (None: unknown).
        cores: the cores the fleet ran on, ≥ 1 (None: :func:`usable_cores`).

    Returns:
        The :class:`FlightTiming`.
    """
    n_cores = usable_cores() if cores is None else int(cores)
    if n_cores < 1:
        raise ValueError(f"cores must be >= 1, got {cores}")
    lo, hi = window_s
    dev, late = loop_deviations(ticks_by_robot, lo, hi, period_s, tick_cpu_by_robot)
    median = float(np.median(dev)) if dev.size else None
    p99 = float(np.quantile(dev, 0.99)) if dev.size else None
    held = (
        median is not None
        and p99 is not None
        and median <= BUZZ_MEDIAN_DEVIATION
        and p99 <= GOAL_P99_DEVIATION
    )
    node_cpu = node_cpu_fractions(ticks_by_robot, tick_cpu_by_robot, lo, hi)
    nodes_cores = float(sum(node_cpu)) if node_cpu else None
    busy = busy_fraction(host_before, host_after)
    fleet_cores = sum(c for c in (nodes_cores, world_cpu_cores) if c is not None)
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
        world_cpu_cores=None if world_cpu_cores is None else float(world_cpu_cores),
    )


# What the fleet's own share of the busy time must reach for the verdict to say the
# fleet itself, rather than other work on the host, filled the cores.
_FLEET_OWN_SHARE = 0.75


def timing_verdict(timing: FlightTiming) -> str:
    """One line for the user: did the loops keep the goal's timing, and if not, how
    busy the cores were and whose work filled them."""
    if timing.deviation_median is None or timing.deviation_p99 is None:
        return "loop timing: no loops measured in the flight window"
    late = timing.late_loops
    numbers = (
        f"median deviation {timing.deviation_median:.2%}, p99 {timing.deviation_p99:.2%} "
        f"(goal: median ≤ {BUZZ_MEDIAN_DEVIATION:.0%} as the field's Buzz loop, p99 ≤ "
        f"{GOAL_P99_DEVIATION:.0%}), {late} late loop{'' if late == 1 else 's'}"
    )
    cores = f"{timing.cores} core{'' if timing.cores == 1 else 's'}"
    fleet = timing.fleet_cpu_cores
    use = f"the fleet used {fleet:.2f} cores" if fleet is not None else ""
    if timing.host_busy is None:
        host = f"{use} of {cores} (host load unknown)" if use else f"{cores}, host load unknown"
    else:
        host = f"the {cores} were {timing.host_busy:.0%} busy"
        if timing.host_steal is not None and timing.host_steal >= 0.0005:
            host += f" ({timing.host_steal:.1%} stolen by the hypervisor)"
        if use:
            host += f", {use}"
    if timing.held:
        return f"loop timing held: {numbers}; {host}"
    head = f"loop timing did not hold: {numbers}; {host}"
    if not timing.saturated:
        return (
            f"{head}: not saturated on average, but a loop that wakes while every core "
            "is briefly busy waits (the fleet's own bursts, or other work)"
        )
    busy_cores = timing.host_busy * timing.cores if timing.host_busy is not None else (fleet or 0.0)
    if fleet is not None and fleet >= _FLEET_OWN_SHARE * busy_cores:
        return (
            f"{head}: the fleet needs more CPU than the {cores} give (fly fewer nodes, or "
            "on more cores)"
        )
    other = busy_cores - (fleet or 0.0)
    return (
        f"{head}: other work on the host took {other:.2f} of the {cores} (fly when it is "
        "quieter, or on more cores)"
    )
