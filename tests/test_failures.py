"""Robot failure times: exponential, scheduled, targeted (betweenness)."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from swarmlink.graph import EdgeList, range_edges
from swarmlink.sim.failures import (
    alive_at,
    exponential_failure_times,
    failure_times,
    failure_times_from_scenario,
    mean_time_for_fraction,
    most_central_robots,
    scheduled_failure_times,
    targeted_failure_times,
)
from swarmlink.sim.scenario import load_scenario


def _edges(graph: nx.Graph) -> EdgeList:
    pairs = np.array(list(graph.edges()), dtype=np.int64).reshape(-1, 2)
    rec = np.concatenate([pairs[:, 0], pairs[:, 1]])
    snd = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return EdgeList.from_pairs(rec, snd, graph.number_of_nodes())


def test_mean_for_fraction_closed_form():
    mean = mean_time_for_fraction(0.25, 300.0)
    assert mean == pytest.approx(-300.0 / math.log(0.75))
    assert 1.0 - math.exp(-300.0 / mean) == pytest.approx(0.25)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="target_fraction"):
            mean_time_for_fraction(bad, 10.0)


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.8])
def test_target_fraction_is_hit_within_a_binomial_interval(fraction):
    n, horizon = 20_000, 100.0
    times = exponential_failure_times(
        n, np.random.default_rng(11), target_fraction=fraction, horizon_s=horizon
    )
    failed = int(np.count_nonzero(times <= horizon))
    low, high = stats.binom.interval(0.9999, n, fraction)
    assert low <= failed <= high


def test_exponential_mean_within_a_confidence_interval():
    n, mean = 20_000, 42.0
    times = exponential_failure_times(n, np.random.default_rng(3), mean_time_s=mean)
    # Sum of n Exp(mean) is Gamma(n, mean): an exact interval for the sample mean.
    low, high = stats.gamma.interval(0.9999, n, scale=mean / n)
    assert low <= times.mean() <= high
    assert np.all(times > 0)


def test_exponential_argument_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="exactly one"):
        exponential_failure_times(3, rng)
    with pytest.raises(ValueError, match="exactly one"):
        exponential_failure_times(3, rng, mean_time_s=1.0, target_fraction=0.5)
    with pytest.raises(ValueError, match="horizon_s"):
        exponential_failure_times(3, rng, target_fraction=0.5)


def test_schedule_is_exact():
    times = scheduled_failure_times(5, [(3, 12.5), (0, 0.0)])
    np.testing.assert_array_equal(times, [0.0, np.inf, np.inf, 12.5, np.inf])
    with pytest.raises(ValueError, match="out of range"):
        scheduled_failure_times(3, [(3, 1.0)])
    with pytest.raises(ValueError, match="twice"):
        scheduled_failure_times(3, [(1, 1.0), (1, 2.0)])
    with pytest.raises(ValueError, match="finite"):
        scheduled_failure_times(3, [(1, -1.0)])


def test_alive_at_semantics():
    times = np.array([0.0, 5.0, np.inf])
    np.testing.assert_array_equal(alive_at(times, 0.0), [False, True, True])
    np.testing.assert_array_equal(alive_at(times, 5.0), [False, False, True])
    np.testing.assert_array_equal(alive_at(times, 1e12), [False, False, True])


def test_targeted_picks_the_bridge_of_a_barbell():
    # Two 5-cliques joined through robot 5: it is the only path between them.
    edges = _edges(nx.barbell_graph(5, 1))
    assert list(most_central_robots(edges, 1)) == [5]
    # Next come the two clique robots attached to the bridge (tie → lower index first).
    assert list(most_central_robots(edges, 3)) == [5, 4, 6]
    times = targeted_failure_times(11, 1, 30.0, edges)
    assert times[5] == 30.0 and np.isinf(np.delete(times, 5)).all()


def test_targeted_from_positions_callable_picks_the_relay():
    # Two clusters 20 m apart with one relay robot halfway: R = 12 m.
    left = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])
    right = left + np.array([20.0, 0.0])
    relay = np.array([[11.0, 1.0]])
    positions = np.vstack([left, relay, right])
    times = targeted_failure_times(9, 1, 5.0, lambda p: range_edges(p, 12.0), positions)
    assert np.flatnonzero(np.isfinite(times)).tolist() == [4]
    with pytest.raises(ValueError, match="positions_m"):
        targeted_failure_times(9, 1, 5.0, lambda p: range_edges(p, 12.0))
    with pytest.raises(ValueError, match="expected 10"):
        targeted_failure_times(10, 1, 5.0, range_edges(positions, 12.0))


def _hub_of_cliques(n_cliques: int = 5, size: int = 10) -> nx.Graph:
    """Robot 0 joined by one edge to one robot of each of ``n_cliques`` cliques."""
    graph = nx.Graph()
    graph.add_node(0)
    for c in range(n_cliques):
        members = range(1 + c * size, 1 + (c + 1) * size)
        graph.add_edges_from((a, b) for a in members for b in members if a < b)
        graph.add_edge(0, members[0])
    return graph


def test_sampled_betweenness_still_finds_the_hub():
    edges = _edges(_hub_of_cliques())
    assert list(most_central_robots(edges, 1)) == [0]
    for seed in range(5):
        rng = np.random.default_rng(seed)
        assert list(most_central_robots(edges, 1, rng=rng, sample_size=20)) == [0]
    with pytest.raises(ValueError, match="rng"):
        most_central_robots(edges, 1, sample_size=20)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), count=st.integers(0, 6))
def test_most_central_matches_networkx_ranking(seed, count):
    graph = nx.gnp_random_graph(12, 0.3, seed=seed)
    central = nx.betweenness_centrality(graph)
    expected = sorted(range(12), key=lambda k: (-round(central[k], 12), k))[:count]
    assert list(most_central_robots(_edges(graph), count)) == expected


def test_failure_times_dispatch_and_scenario_streams():
    s = load_scenario("khepera-lab")
    a = failure_times_from_scenario(s)
    np.testing.assert_array_equal(a, failure_times_from_scenario(s))
    assert a.shape == (8,) and np.all(np.isfinite(a))
    b = failure_times_from_scenario(load_scenario("khepera-lab", ["seed=1"]))
    assert not np.array_equal(a, b)
    none = failure_times_from_scenario(load_scenario("ghedini-2017"))
    assert np.isinf(none).all() and none.shape == (20,)
    sched = load_scenario(None, ["failures.kind=scheduled", "failures.schedule=[[2, 7.5]]"])
    assert failure_times_from_scenario(sched)[2] == 7.5
    targeted = load_scenario(
        None,
        ["robots.count=11", "failures.kind=targeted", "failures.targeted_time_s=4"],
    )
    with pytest.raises(ValueError, match="graph"):
        failure_times_from_scenario(targeted)
    times = failure_times_from_scenario(targeted, graph=_edges(nx.barbell_graph(5, 1)))
    assert np.flatnonzero(np.isfinite(times)).tolist() == [5] and times[5] == 4.0
    mean_cfg = load_scenario(None, ["failures.kind=exponential", "failures.mean_time_s=5"])
    direct = failure_times(mean_cfg.failures, 20, 60.0, np.random.default_rng(0))
    np.testing.assert_array_equal(direct, np.random.default_rng(0).exponential(5.0, size=20))
