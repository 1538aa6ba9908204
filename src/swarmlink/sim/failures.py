"""Robot failures: one failure time per robot (s; ``inf`` = never fails).

A robot with failure time ``t_f`` is alive at times ``t < t_f`` (:func:`alive_at`):
from ``t_f`` on it neither moves nor sends. Three generators (SPEC §11 and the
robustness term's motivation):

* exponential: i.i.d. ``Exp(mean)``; a target fraction ``f`` failed by the horizon
  ``T`` gives ``mean = −T / ln(1 − f)`` (since ``P(t_f ≤ T) = 1 − e^{−T/mean}``);
* scheduled: explicit ``(robot_index, time_s)`` pairs;
* random: ``count`` robots drawn uniformly without replacement fail at one time (the
  baseline the targeted failures are compared with);
* targeted: the ``count`` robots of highest betweenness centrality in the graph at the
  given time (the relays whose loss hurts connectivity most) fail at that time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.graph import EdgeList
from swarmlink.sim.scenario import FailuresConfig, Scenario, stream_rng

__all__ = [
    "EXACT_BETWEENNESS_MAX_NODES",
    "alive_at",
    "exponential_failure_times",
    "failure_times",
    "failure_times_from_scenario",
    "mean_time_for_fraction",
    "most_central_robots",
    "random_failure_times",
    "scheduled_failure_times",
    "targeted_failure_times",
]

#: Above this many robots betweenness is estimated from a sample of source robots.
EXACT_BETWEENNESS_MAX_NODES = 2000
_BETWEENNESS_SAMPLES = 500

GraphSource = EdgeList | Callable[[NDArray[np.float64]], EdgeList]


def mean_time_for_fraction(target_fraction: float, horizon_s: float) -> float:
    """Mean of the exponential law under which ``target_fraction`` fail by ``horizon_s`` (s)."""
    if not 0.0 < target_fraction < 1.0:
        raise ValueError(f"target_fraction must lie in (0, 1), got {target_fraction}")
    if not horizon_s > 0:
        raise ValueError(f"horizon_s must be > 0, got {horizon_s}")
    return -horizon_s / math.log1p(-target_fraction)


def exponential_failure_times(
    n_robots: int,
    rng: np.random.Generator,
    *,
    mean_time_s: float | None = None,
    target_fraction: float | None = None,
    horizon_s: float | None = None,
) -> NDArray[np.float64]:
    """(N,) i.i.d. exponential failure times (s), from ``mean_time_s`` or a target fraction.

    Give exactly one of ``mean_time_s`` and ``target_fraction`` (the latter with
    ``horizon_s``).
    """
    if (mean_time_s is None) == (target_fraction is None):
        raise ValueError("give exactly one of mean_time_s and target_fraction")
    if target_fraction is not None:
        if horizon_s is None:
            raise ValueError("target_fraction needs horizon_s")
        mean_time_s = mean_time_for_fraction(target_fraction, horizon_s)
    if not mean_time_s > 0:
        raise ValueError(f"mean_time_s must be > 0, got {mean_time_s}")
    return rng.exponential(mean_time_s, size=int(n_robots))


def scheduled_failure_times(
    n_robots: int, schedule: Iterable[tuple[int, float]]
) -> NDArray[np.float64]:
    """(N,) failure times: ``time_s`` for each scheduled ``(robot_index, time_s)``, else inf."""
    times = np.full(int(n_robots), np.inf)
    seen: set[int] = set()
    for index, time_s in schedule:
        idx = int(index)
        if not 0 <= idx < n_robots:
            raise ValueError(f"robot index {idx} out of range for {n_robots} robots")
        if idx in seen:
            raise ValueError(f"robot {idx} is scheduled twice")
        if not (time_s >= 0 and math.isfinite(time_s)):
            raise ValueError(f"failure time of robot {idx} must be finite and ≥ 0, got {time_s}")
        seen.add(idx)
        times[idx] = float(time_s)
    return times


def random_failure_times(
    n_robots: int, count: int, time_s: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    """(N,) ``time_s`` for ``count`` robots drawn uniformly without replacement, inf else."""
    if not 0 <= count <= n_robots:
        raise ValueError(f"count must lie in [0, {n_robots}], got {count}")
    if not (time_s >= 0 and math.isfinite(time_s)):
        raise ValueError(f"time_s must be finite and ≥ 0, got {time_s}")
    times = np.full(int(n_robots), np.inf)
    times[rng.choice(int(n_robots), size=int(count), replace=False)] = float(time_s)
    return times


def most_central_robots(
    edges: EdgeList,
    count: int,
    *,
    rng: np.random.Generator | None = None,
    sample_size: int | None = None,
) -> NDArray[np.int64]:
    """The ``count`` robots of highest betweenness centrality, most central first.

    Betweenness of the undirected graph of ``edges`` (its symmetric part), computed by
    networkx; ties go to the lower index. With ``sample_size`` the centrality is
    estimated from that many source robots drawn with ``rng``.
    """
    n = edges.n_nodes
    if not 0 <= count <= n:
        raise ValueError(f"count must lie in [0, {n}], got {count}")
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    import networkx as nx  # targeted failures only (a robot process never imports it)

    graph = edges.to_networkx()
    if sample_size is not None and sample_size < n:
        if rng is None:
            raise ValueError("sampled betweenness needs rng")
        seed = int(rng.integers(2**31 - 1))
        central = nx.betweenness_centrality(graph, k=int(sample_size), seed=seed)
    else:
        central = nx.betweenness_centrality(graph)
    score = np.array([central[k] for k in range(n)])
    # Round so that equal centralities computed in different orders tie exactly.
    order = np.lexsort((np.arange(n), -np.round(score, 12)))
    return order[:count].astype(np.int64)


def targeted_failure_times(
    n_robots: int,
    count: int,
    time_s: float,
    graph: GraphSource,
    positions_m: ArrayLike | None = None,
    *,
    rng: np.random.Generator | None = None,
    sample_size: int | None = None,
) -> NDArray[np.float64]:
    """(N,) ``time_s`` for the ``count`` most between-central robots, inf for the rest.

    Args:
        graph: the communication graph at ``time_s`` as an :class:`EdgeList`, or a
            callable mapping (N, m) positions to it (e.g. ``lambda p: range_edges(p, R)``),
            then evaluated at ``positions_m`` (the positions at ``time_s``).
    """
    if not (time_s >= 0 and math.isfinite(time_s)):
        raise ValueError(f"time_s must be finite and ≥ 0, got {time_s}")
    if isinstance(graph, EdgeList):
        edges = graph
    else:
        if positions_m is None:
            raise ValueError("a positions → EdgeList callable needs positions_m")
        edges = graph(np.asarray(positions_m, dtype=np.float64))
    if edges.n_nodes != n_robots:
        raise ValueError(f"graph has {edges.n_nodes} robots, expected {n_robots}")
    times = np.full(int(n_robots), np.inf)
    times[most_central_robots(edges, count, rng=rng, sample_size=sample_size)] = float(time_s)
    return times


def failure_times(
    config: FailuresConfig,
    n_robots: int,
    horizon_s: float,
    rng: np.random.Generator,
    *,
    graph: GraphSource | None = None,
    positions_m: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """(N,) failure times (s, inf = never) for a ``[failures]`` section.

    ``targeted`` needs ``graph`` (and ``positions_m`` at ``targeted_time_s`` when it is
    a callable). Above :data:`EXACT_BETWEENNESS_MAX_NODES` robots betweenness is
    sampled from 500 sources drawn with ``rng``.
    """
    if config.kind == "none":
        return np.full(int(n_robots), np.inf)
    if config.kind == "exponential":
        return exponential_failure_times(
            n_robots,
            rng,
            mean_time_s=config.mean_time_s,
            target_fraction=config.target_fraction,
            horizon_s=horizon_s if config.target_fraction is not None else None,
        )
    if config.kind == "scheduled":
        return scheduled_failure_times(n_robots, config.schedule)
    if config.kind == "random":
        return random_failure_times(
            n_robots, config.failed_count(n_robots), config.targeted_time_s, rng
        )
    if graph is None:
        raise ValueError("targeted failures need the graph at targeted_time_s")
    sample = _BETWEENNESS_SAMPLES if n_robots > EXACT_BETWEENNESS_MAX_NODES else None
    return targeted_failure_times(
        n_robots,
        config.failed_count(n_robots),
        config.targeted_time_s,
        graph,
        positions_m,
        rng=rng,
        sample_size=sample,
    )


def failure_times_from_scenario(
    scenario: Scenario,
    *,
    graph: GraphSource | None = None,
    positions_m: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """(N,) failure times of a scenario, drawn from its stream ``"failures"``.

    Horizon = ``duration_s``. In law mode the graph at ``targeted_time_s`` is known only
    when the run gets there: call this (with that graph) at that time.
    """
    return failure_times(
        scenario.failures,
        scenario.robots.count,
        scenario.duration_s,
        stream_rng(scenario.seed, "failures"),
        graph=graph,
        positions_m=positions_m,
    )


def alive_at(failure_times_s: ArrayLike, time_s: float) -> NDArray[np.bool_]:
    """(N,) whether each robot is still working at ``time_s`` (``time_s < t_f``)."""
    return np.asarray(failure_times_s, dtype=np.float64) > time_s
