"""Oracle estimator: exact λ2 / Fiedler vector of the true or believed graph."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from swarmlink.datasets import load_a10s
from swarmlink.estimation import NeighborValues, Oracle, OracleParams
from swarmlink.graph import EdgeList, edge_distances, gaussian_weights, range_edges


def test_true_graph_matches_networkx() -> None:
    adj = load_a10s()[3]
    edges = EdgeList.from_adjacency(adj)
    est = Oracle(OracleParams(edges=edges))
    state = est.init(np.arange(10), np.random.default_rng(0))
    expected = nx.algebraic_connectivity(nx.from_numpy_array(adj), method="tracemin_lu", tol=1e-12)
    np.testing.assert_allclose(est.lambda2(state), expected, rtol=1e-8)
    v = est.fiedler_entry(state)
    lap = np.diag(adj.sum(1)) - adj
    np.testing.assert_allclose(lap @ v, expected * v, atol=1e-8)
    assert np.linalg.norm(v) == pytest.approx(1.0)
    # Unchanged by steps; neighbours' entries come from their one-float messages.
    sent = est.outgoing(state)
    nb = NeighborValues.from_edges(edges, sent.values[edges.sender])
    assert est.step(state, nb, None) is state
    np.testing.assert_array_equal(est.neighbor_fiedler(nb), v[edges.sender])


def test_a_subset_of_local_robots_reads_its_own_entries() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[0])
    est = Oracle(OracleParams(edges=edges))
    full = est.fiedler_entry(est.init(np.arange(10), np.random.default_rng(0)))
    part = est.init(np.array([7, 2]), np.random.default_rng(0))
    np.testing.assert_array_equal(est.fiedler_entry(part), full[[7, 2]])


def test_believed_graph_is_rebuilt_from_neighbour_links() -> None:
    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 30, size=(15, 2))
    edges = range_edges(pos, 14.0)
    weights = gaussian_weights(edge_distances(edges, pos), 7.0)
    truth = Oracle(OracleParams(edges=edges, weights=weights))
    believed = Oracle()
    state = believed.init(np.arange(15), rng)
    assert np.isnan(believed.lambda2(state)).all()
    nb = NeighborValues.from_edges(edges, np.zeros((edges.n_edges, 1)), weights)
    state = believed.step(state, nb, None)
    expect = truth.init(np.arange(15), rng)
    np.testing.assert_allclose(believed.lambda2(state), truth.lambda2(expect), rtol=1e-9)
    # One robot hears its neighbour at a different weight: the belief is averaged.
    w2 = weights.copy()
    w2[0] *= 0.5
    state2 = believed.step(state, NeighborValues.from_edges(edges, nb.values, w2), None)
    sym = weights.copy()
    rev = edges.reverse_index()
    sym[0] = sym[rev[0]] = 0.75 * weights[0]
    np.testing.assert_allclose(
        believed.lambda2(state2), truth.set_graph(expect, edges, sym).lambda2, rtol=1e-9
    )


def test_set_graph_and_errors() -> None:
    edges = EdgeList.from_adjacency(load_a10s()[0])
    est = Oracle(OracleParams(edges=edges))
    state = est.init(np.arange(10), np.random.default_rng(0))
    path = EdgeList.from_pairs(np.r_[0:9, 1:10], np.r_[1:10, 0:9], 10)
    moved = est.set_graph(state, path)
    assert moved.lambda2 == pytest.approx(2 - 2 * np.cos(np.pi / 10))
    with pytest.raises(ValueError, match="outside the graph"):
        est.set_graph(est.init(np.array([12]), np.random.default_rng(0)), path)
    with pytest.raises(ValueError, match="weights"):
        OracleParams(edges=edges, weights=np.ones(3))
    with pytest.raises(ValueError, match="without edges"):
        OracleParams(weights=np.ones(3))
    believed = Oracle()
    part = believed.init(np.array([0, 1]), np.random.default_rng(0))
    nb = NeighborValues.from_edges(EdgeList.from_pairs([0, 1], [1, 0], 2), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="whole swarm"):
        believed.step(replace_ids(part), nb, None)


def replace_ids(state):
    from dataclasses import replace

    return replace(state, robot_id=np.array([3, 4]))
