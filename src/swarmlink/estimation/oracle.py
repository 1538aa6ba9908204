"""The oracle "estimator": central eigendecomposition, for baselines and tests only.

It implements the same protocol as the decentralized estimators so that a controller
can be run with perfect λ2 / Fiedler information, but it is *not* decentralized: its
state is the eigendecomposition (:func:`swarmlink.graph.fiedler`) of a whole graph,
either

* the true graph, given once (``OracleParams.edges``/``weights``) or replaced over time
  with :meth:`Oracle.set_graph` (mobile robots), or
* the *believed* graph: with no graph given, each :meth:`Oracle.step` rebuilds it from
  the neighbour links the local robots currently hold (``NeighborValues`` over the whole
  swarm, local index = global id), symmetrised by averaging ``a_ij`` and ``a_ji``.

Each robot broadcasts its oracle Fiedler entry (one float), so
:meth:`Oracle.neighbor_fiedler` reads neighbours' entries from their messages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from swarmlink.estimation.base import Broadcast, FloodRecords, NeighborValues
from swarmlink.graph import EdgeList, fiedler

__all__ = ["Oracle", "OracleParams", "OracleState"]


@dataclass(frozen=True)
class OracleParams:
    """Attributes:
    edges: the true graph over all robots (global ids), or None for the believed graph.
    weights: (E,) weights of ``edges`` (binary if None).
    true_graph: the caller (the swarm engine) sets the true graph every step.
    """

    edges: EdgeList | None = None
    weights: NDArray[np.float64] | None = None
    #: The swarm engine replaces the graph with the true one every step
    #: (:meth:`Oracle.set_graph`); ``step`` then leaves it alone.
    true_graph: bool = False

    def __post_init__(self) -> None:
        if self.weights is not None:
            if self.edges is None:
                raise ValueError("OracleParams.weights given without edges")
            w = np.asarray(self.weights, dtype=np.float64)
            if w.shape != (self.edges.n_edges,):
                raise ValueError(f"weights must be ({self.edges.n_edges},), got {w.shape}")


@dataclass(frozen=True)
class OracleState:
    """Attributes:
    robot_id: (n,) global ids of the local robots.
    lambda2: exact λ2 of the graph last decomposed.
    vector: (N_graph,) its unit-norm Fiedler vector over all robots (global ids).
    """

    robot_id: NDArray[np.int64]
    lambda2: float
    vector: NDArray[np.float64]

    @property
    def n_local(self) -> int:
        return int(self.robot_id.size)


class Oracle:
    """Exact λ2 and Fiedler vector of the true or believed graph (baselines only)."""

    topic = "lambda"
    message_width = 1

    def __init__(self, params: OracleParams | None = None) -> None:
        self.params = params or OracleParams()

    def init(self, robot_ids: NDArray[np.int64], rng: np.random.Generator) -> OracleState:
        """Decompose the given graph (λ2 = NaN until a graph is known). ``rng`` is unused."""
        ids = np.asarray(robot_ids, dtype=np.int64).ravel()
        if np.unique(ids).size != ids.size:
            raise ValueError("robot_ids must be unique")
        if self.params.edges is None:
            return OracleState(ids, float("nan"), np.full(int(ids.max(initial=-1)) + 1, np.nan))
        return self.set_graph(
            OracleState(ids, 0.0, np.zeros(0)), self.params.edges, self.params.weights
        )

    def set_graph(
        self, state: OracleState, edges: EdgeList, weights: ArrayLike | None = None
    ) -> OracleState:
        """Replace the graph (e.g. the true graph after the robots moved)."""
        if state.robot_id.size and state.robot_id.max() >= edges.n_nodes:
            raise ValueError(
                f"robot id {state.robot_id.max()} is outside the graph of {edges.n_nodes} nodes"
            )
        lam, vec = fiedler(edges, weights)
        return OracleState(state.robot_id, lam, vec)

    def outgoing(self, state: OracleState) -> Broadcast:
        """Each robot's oracle Fiedler entry (one float)."""
        return Broadcast(self.fiedler_entry(state)[:, None], self.topic, FloodRecords.empty(1))

    def step(
        self,
        state: OracleState,
        neighbors: NeighborValues,
        records: FloodRecords | None = None,
    ) -> OracleState:
        """With a fixed true graph: unchanged. Otherwise decompose the believed graph."""
        if self.params.edges is not None or self.params.true_graph:
            return state
        if neighbors.n_receivers != state.n_local or not np.array_equal(
            state.robot_id, np.arange(state.n_local)
        ):
            raise ValueError(
                "the believed-graph oracle needs the whole swarm as local robots "
                "(robot_ids = 0..N-1); pass OracleParams.edges otherwise"
            )
        n = state.n_local
        adj = sp.coo_matrix(
            (neighbors.weight, (neighbors.receiver, neighbors.sender)), shape=(n, n)
        ).tocsr()
        sym = ((adj + adj.T) * 0.5).tocoo()
        keep = sym.row != sym.col
        edges = EdgeList.from_pairs(sym.row[keep], sym.col[keep], n)
        key = sym.row[keep].astype(np.int64) * n + sym.col[keep]
        order = np.argsort(key)
        return self.set_graph(state, edges, sym.data[keep][order])

    def lambda2(self, state: OracleState) -> NDArray[np.float64]:
        """(n,) the exact λ2, the same for every robot."""
        return np.full(state.n_local, state.lambda2)

    def fiedler_entry(self, state: OracleState) -> NDArray[np.float64]:
        """(n,) the exact unit-norm Fiedler entries of the local robots."""
        if state.vector.size == 0 or np.all(np.isnan(state.vector)):
            return np.full(state.n_local, np.nan)
        return state.vector[state.robot_id]

    def edge_fiedler_diff(self, state: OracleState, neighbors: NeighborValues) -> NDArray:
        """(E,) ``v_i − v_j`` of the one decomposed vector, both entries current.

        (Reading ``v_j`` from the neighbour's one-step-old message instead mixes two
        decompositions: when the sign convention flips between steps, ``(v_i − v_j)²``
        becomes ``(v_i + v_j)²``, a spurious pull.)
        """
        vec = state.vector
        if vec.size == 0 or np.all(np.isnan(vec)):
            return np.zeros(neighbors.receiver.size)
        return vec[state.robot_id[neighbors.receiver]] - vec[neighbors.sender]

    def neighbor_fiedler(self, neighbors: NeighborValues) -> NDArray[np.float64]:
        """(E,) neighbours' oracle entries, from their messages."""
        return neighbors.values[:, 0].copy()
