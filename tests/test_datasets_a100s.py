"""The A100s graphs shipped in ``swarmlink/data`` (SPEC §12)."""

import networkx as nx
import numpy as np
import pytest

from swarmlink import graph
from swarmlink.datasets import load_a100s

A100S = load_a100s()


def test_a100s_parsed():
    assert len(A100S) == 50
    for a in A100S:
        assert a.shape == (100, 100)
        assert np.array_equal(a, a.T)
        assert set(np.unique(a)) <= {0.0, 1.0}
        assert not np.any(np.diag(a))


def test_a100s_connected():
    for a in A100S:
        assert nx.is_connected(nx.from_numpy_array(a))


def test_a100s_lambda2_summary_matches_spec():
    lams = [graph.algebraic_connectivity(graph.EdgeList.from_adjacency(a)) for a in A100S]
    assert np.round([min(lams), np.median(lams), max(lams)], 3).tolist() == [0.089, 1.004, 2.905]


@pytest.mark.parametrize("index", [0, 17, 49])
def test_a100s_lambda2_matches_networkx(index):
    adj = A100S[index]
    expected = nx.algebraic_connectivity(
        nx.from_numpy_array(adj), weight=None, normalized=False, tol=1e-12, method="lanczos"
    )
    assert graph.algebraic_connectivity(graph.EdgeList.from_adjacency(adj)) == pytest.approx(
        expected, rel=1e-9
    )
