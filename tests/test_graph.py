"""Graph oracle tests: λ2 against networkx, Laplacian structure, hop metrics."""

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.datasets import load_a10s

A10S = load_a10s()


def nx_lambda2(g: nx.Graph, weight: str | None = "weight") -> float:
    # A fixed seed: networkx starts Lanczos from a random vector, and an unlucky start
    # once missed rel=1e-8 (a flaky test, seen in a full-suite run).
    return nx.algebraic_connectivity(
        g, weight=weight, normalized=False, tol=1e-12, method="lanczos", seed=0
    )


def test_a10s_parsed():
    assert len(A10S) == 50
    for a in A10S:
        assert a.shape == (10, 10)
        assert np.array_equal(a, a.T)
        assert set(np.unique(a)) <= {0.0, 1.0}


@pytest.mark.parametrize("index", range(50))
def test_lambda2_matches_networkx_on_a10s(index):
    adj = A10S[index]
    edges = graph.EdgeList.from_adjacency(adj)
    expected = nx_lambda2(nx.from_numpy_array(adj), weight=None)
    assert graph.algebraic_connectivity(edges) == pytest.approx(expected, rel=1e-9)
    assert graph.algebraic_connectivity(edges, method="sparse") == pytest.approx(expected, rel=1e-7)


def test_a10s_lambda2_summary_matches_spec():
    lams = [graph.algebraic_connectivity(graph.EdgeList.from_adjacency(a)) for a in A10S]
    assert np.round([min(lams), np.median(lams), max(lams)], 3).tolist() == [0.160, 0.886, 3.218]


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("weighted", [False, True])
def test_lambda2_matches_networkx_on_random_geometric(seed, weighted):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 50, size=(40, 2))
    edges = graph.range_edges(pos, 16.0)
    width = graph.weight_width(16.0, 0.2)
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), width) if weighted else None
    g = edges.to_networkx(w)
    expected = nx_lambda2(g, weight="weight" if weighted else None) if nx.is_connected(g) else 0.0
    lam2, vec = graph.fiedler(edges, w)
    assert lam2 == pytest.approx(expected, rel=1e-8, abs=1e-10)
    assert np.linalg.norm(vec) == pytest.approx(1.0)
    lap = graph.laplacian(edges, w)
    if expected > 0:
        np.testing.assert_allclose(lap @ vec, lam2 * vec, atol=1e-9)


def test_sparse_solver_on_large_graph():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 100, size=(1500, 2))
    edges = graph.range_edges(pos, 8.0)
    count, _ = graph.connected_components(edges)
    lam_sparse = graph.algebraic_connectivity(edges, method="sparse")
    lam_dense = graph.algebraic_connectivity(edges, method="dense")
    assert lam_sparse == pytest.approx(lam_dense, rel=1e-6, abs=1e-9)
    assert (count > 1) == (lam_dense < 1e-9)


def test_messagepassing_argos_layout():
    pos = np.array([(6, 3), (6, 5), (6.5, 7), (4, 3)], dtype=float)
    edges = graph.range_edges(pos, 3.0)
    eig = np.linalg.eigvalsh(graph.laplacian(edges).toarray())
    np.testing.assert_allclose(eig, [0, 1, 3, 4], atol=1e-12)
    assert graph.algebraic_connectivity(edges) == pytest.approx(1.0)


def test_range_edges_matches_brute_force_3d():
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 10, size=(60, 3))
    edges = graph.range_edges(pos, 3.0)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    rec, snd = np.nonzero((d <= 3.0) & ~np.eye(60, dtype=bool))
    assert np.array_equal(edges.receiver, rec) and np.array_equal(edges.sender, snd)
    assert np.all(edges.reverse_index() >= 0)
    rev = edges.reverse_index()
    assert np.array_equal(edges.sender[rev], edges.receiver)


def test_weight_width_and_weights():
    s = graph.weight_width(16.0, 0.2)
    assert s == pytest.approx(8.918, abs=1e-3)
    assert graph.gaussian_weights(16.0, s) == pytest.approx(0.2)
    assert graph.gaussian_weights(16.01, s, 16.0) == 0.0
    with pytest.raises(ValueError, match="edge_weight"):
        graph.weight_width(16.0, 1.5)


def test_weight_gradient_matches_finite_differences():
    s = 5.0
    off = np.array([[3.0, -1.0, 0.5]])
    grad = graph.gaussian_weights_gradient(off, s)
    h = 1e-6
    for k in range(3):
        # Moving the receiver by +h along k changes the offset by −h.
        dp = np.zeros(3)
        dp[k] = h
        f = lambda o: graph.gaussian_weights(np.linalg.norm(o), s)  # noqa: E731
        fd = (f(off[0] - dp) - f(off[0] + dp)) / (2 * h)
        assert grad[0, k] == pytest.approx(fd, rel=1e-6)


def test_hops_components_articulation_against_networkx():
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 40, size=(30, 2))
    edges = graph.range_edges(pos, 9.0)
    g = edges.to_networkx()
    hops = graph.hop_distances(edges)
    lengths = dict(nx.all_pairs_shortest_path_length(g))
    for i in range(30):
        for j in range(30):
            assert hops[i, j] == lengths[i].get(j, np.inf)
    count, labels = graph.connected_components(edges)
    assert count == nx.number_connected_components(g)
    for comp in nx.connected_components(g):
        assert len({labels[c] for c in comp}) == 1
    assert graph.articulation_points(edges).tolist() == sorted(nx.articulation_points(g))


def test_edge_list_validation():
    with pytest.raises(ValueError, match="sorted"):
        graph.EdgeList(np.array([1, 0]), np.array([0, 1]), 2)
    with pytest.raises(ValueError, match="self-loops"):
        graph.EdgeList.from_pairs([0], [0], 2)
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        graph.EdgeList.from_pairs([0], [5], 2)
    e = graph.EdgeList.from_pairs([2, 0, 2], [0, 1, 1], 3)
    assert e.receiver.tolist() == [0, 2, 2] and e.star_slice(2) == slice(1, 3)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(2, 25),
    seed=st.integers(0, 2**32 - 1),
    comm_range=st.floats(1.0, 30.0),
)
def test_laplacian_invariants(n, seed, comm_range):
    pos = np.random.default_rng(seed).uniform(0, 30, size=(n, 2))
    edges = graph.range_edges(pos, comm_range)
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), 4.0)
    lap = graph.laplacian(edges, w).toarray()
    np.testing.assert_allclose(lap, lap.T, atol=1e-15)
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)
    lam2 = graph.algebraic_connectivity(edges, w)
    count, _ = graph.connected_components(edges)
    assert (lam2 > 1e-10) == (count == 1)


def test_segment_sum_matches_loop():
    rec = np.array([0, 0, 2, 2, 2])
    vals = np.arange(10.0).reshape(5, 2)
    out = graph.segment_sum(vals, rec, 4)
    np.testing.assert_array_equal(out, [[2, 4], [0, 0], [18, 21], [0, 0]])


def test_segment_sum_empty():
    out = graph.segment_sum(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), 2)
    np.testing.assert_array_equal(out, np.zeros((2, 3)))
