"""Communication graphs: range neighbours, directed edge lists, weights, Laplacians, λ2.

Everything in swarmlink that touches the graph speaks in *directed edge lists grouped by
receiver*: edge ``e`` means "robot ``receiver[e]`` hears robot ``sender[e]``". Edges are
sorted by ``(receiver, sender)`` so that a receiver's star is one contiguous slice and
per-receiver reductions are deterministic. Kernels in :mod:`swarmlink.law` and
:mod:`swarmlink.estimation` take per-edge payload arrays aligned with such a list.

The exact λ2 / Fiedler vector here is the *oracle*: used for baselines, tests and
metrics, never by a robot's controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

if TYPE_CHECKING:
    import networkx as nx

__all__ = [
    "DENSE_EIG_MAX_NODES",
    "EdgeList",
    "algebraic_connectivity",
    "articulation_points",
    "connected_components",
    "edge_distances",
    "edge_offsets",
    "fiedler",
    "gaussian_weights",
    "gaussian_weights_gradient",
    "hop_distances",
    "laplacian",
    "range_edges",
    "segment_sum",
    "weight_width",
]

#: Graphs with at most this many nodes use a dense symmetric eigensolver.
DENSE_EIG_MAX_NODES = 600


@dataclass(frozen=True)
class EdgeList:
    """Directed edges grouped by receiver.

    Attributes:
        receiver: (E,) int64, index of the robot that hears the edge, non-decreasing.
        sender: (E,) int64, index of the robot that is heard.
        n_nodes: number of robots (receivers and senders index ``0..n_nodes-1``).
    """

    receiver: NDArray[np.int64]
    sender: NDArray[np.int64]
    n_nodes: int

    def __post_init__(self) -> None:
        if self.receiver.shape != self.sender.shape or self.receiver.ndim != 1:
            raise ValueError("receiver and sender must be 1-D arrays of the same length")
        if self.receiver.size and np.any(np.diff(self.receiver) < 0):
            raise ValueError("edges must be sorted by receiver (use EdgeList.from_pairs)")

    @classmethod
    def from_pairs(cls, receiver: ArrayLike, sender: ArrayLike, n_nodes: int) -> EdgeList:
        """Build an edge list from arbitrary (receiver, sender) pairs; sorts and dedups."""
        rec = np.asarray(receiver, dtype=np.int64).ravel()
        snd = np.asarray(sender, dtype=np.int64).ravel()
        if rec.shape != snd.shape:
            raise ValueError("receiver and sender must have the same length")
        if rec.size and (rec.min() < 0 or snd.min() < 0 or max(rec.max(), snd.max()) >= n_nodes):
            raise ValueError(f"edge endpoints must lie in [0, {n_nodes})")
        if np.any(rec == snd):
            raise ValueError("self-loops are not edges")
        key = np.unique(rec * n_nodes + snd)
        return cls(key // n_nodes, key % n_nodes, int(n_nodes))

    @classmethod
    def from_adjacency(cls, adjacency: ArrayLike | sp.spmatrix) -> EdgeList:
        """Edges of the non-zero off-diagonal entries ``A[i, j]`` (i hears j)."""
        mat = sp.coo_matrix(adjacency)
        keep = (mat.row != mat.col) & (mat.data != 0)
        return cls.from_pairs(mat.row[keep], mat.col[keep], mat.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.receiver.size)

    def in_degree(self) -> NDArray[np.int64]:
        """(n_nodes,) number of senders each robot hears."""
        return np.bincount(self.receiver, minlength=self.n_nodes)

    def star_slice(self, robot: int) -> slice:
        """The contiguous slice of edges whose receiver is ``robot``."""
        lo, hi = np.searchsorted(self.receiver, [robot, robot + 1])
        return slice(int(lo), int(hi))

    def reverse_index(self) -> NDArray[np.int64]:
        """For each edge (i←j), the index of the edge (j←i); -1 where it does not exist."""
        key = self.receiver * self.n_nodes + self.sender
        rkey = self.sender * self.n_nodes + self.receiver
        pos = np.searchsorted(key, rkey)
        pos_c = np.minimum(pos, max(self.n_edges - 1, 0))
        found = (pos < self.n_edges) & (key[pos_c] == rkey) if self.n_edges else pos.astype(bool)
        return np.where(found, pos_c, -1)

    def subset(self, mask: NDArray[np.bool_]) -> EdgeList:
        """The edges where ``mask`` is true (order kept)."""
        return EdgeList(self.receiver[mask], self.sender[mask], self.n_nodes)

    def to_networkx(self, weights: NDArray[np.float64] | None = None) -> nx.Graph:
        """Undirected networkx graph of the symmetric part (both directions present)."""
        import networkx as nx  # the oracle's (robot processes never import it)

        graph = nx.Graph()
        graph.add_nodes_from(range(self.n_nodes))
        for e in np.flatnonzero(self.receiver < self.sender):
            attrs = {} if weights is None else {"weight": float(weights[e])}
            graph.add_edge(int(self.receiver[e]), int(self.sender[e]), **attrs)
        return graph


def segment_sum(values: ArrayLike, receiver: NDArray[np.int64], n_receivers: int) -> NDArray:
    """Sum per-edge ``values`` (E,) or (E, k) into (n_receivers,) or (n_receivers, k)."""
    vals = np.asarray(values, dtype=np.float64)
    if vals.ndim == 1:
        return np.bincount(receiver, weights=vals, minlength=n_receivers)
    if (
        vals.ndim == 2
        and isinstance(receiver, np.ndarray)
        and receiver.dtype == np.int64
        and receiver.shape == (vals.shape[0],)
    ):
        # One compiled pass over the edges instead of a bincount per column; the same
        # sums (0.0 plus the edges in input order), bit for bit.
        out = _segment_sum_rows(vals, receiver, int(n_receivers))
        if out is not None:
            return out
    return _segment_sum_reference(vals, receiver, n_receivers)


def _segment_sum_reference(
    vals: NDArray[np.float64], receiver: NDArray[np.int64], n_receivers: int
) -> NDArray[np.float64]:
    """The numpy form of :func:`segment_sum` for (E, ...) values (a bincount per column);
    the reference of the compiled kernel, and the path that reports bad indices."""
    out = np.zeros((n_receivers, *vals.shape[1:]), dtype=np.float64)
    if vals.shape[0] == 0:
        return out
    flat = vals.reshape(vals.shape[0], -1)
    out_flat = out.reshape(n_receivers, -1)
    for col in range(flat.shape[1]):
        out_flat[:, col] = np.bincount(receiver, weights=flat[:, col], minlength=n_receivers)
    return out


def _segment_sum_rows(
    vals: NDArray[np.float64], receiver: NDArray[np.int64], n_receivers: int
) -> NDArray[np.float64] | None:
    """(n, k) row sums by receiver, or None when an index is outside ``[0, n)``."""
    out = np.zeros((n_receivers, vals.shape[1]), dtype=np.float64)
    if not _segment_sum_kernel(vals, receiver, out):
        return None
    return out


@numba.njit(cache=True, error_model="numpy")
def _segment_sum_kernel(vals, receiver, out):  # pragma: no cover - compiled
    """``out[receiver[e]] += vals[e]`` in edge order (as ``np.bincount``); False on a
    receiver outside ``[0, len(out))`` (nothing is guaranteed about ``out`` then)."""
    n = out.shape[0]
    k = vals.shape[1]
    for e in range(receiver.size):
        r = receiver[e]
        if r < 0 or r >= n:
            return False
        for c in range(k):
            out[r, c] += vals[e, c]
    return True


def range_edges(positions: ArrayLike, comm_range_m: float) -> EdgeList:
    """Disk-graph edges: every ordered pair with ``‖p_i − p_j‖ ≤ comm_range_m``.

    Args:
        positions: (N, m) positions in metres, m = 2 or 3.
        comm_range_m: communication range R in metres.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2:
        raise ValueError(f"positions must be (N, m), got shape {pos.shape}")
    n = pos.shape[0]
    if n < 2:
        empty = np.zeros(0, dtype=np.int64)
        return EdgeList(empty, empty.copy(), n)
    pairs = cKDTree(pos).query_pairs(float(comm_range_m), output_type="ndarray")
    rec = np.concatenate([pairs[:, 0], pairs[:, 1]])
    snd = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.lexsort((snd, rec))
    return EdgeList(rec[order].astype(np.int64), snd[order].astype(np.int64), n)


def edge_offsets(edges: EdgeList, positions: ArrayLike) -> NDArray[np.float64]:
    """(E, m) vectors ``p_sender − p_receiver`` in metres."""
    pos = np.asarray(positions, dtype=np.float64)
    return pos[edges.sender] - pos[edges.receiver]


def edge_distances(edges: EdgeList, positions: ArrayLike) -> NDArray[np.float64]:
    """(E,) distances ``‖p_sender − p_receiver‖`` in metres."""
    return np.linalg.norm(edge_offsets(edges, positions), axis=1)


def weight_width(comm_range_m: float, edge_weight: float = 0.2) -> float:
    """Gaussian width ``s`` (m) such that the weight at the range edge equals Δ.

    ``s² = R² / (2 ln(1/Δ))`` (SPEC §2). R = 16 m, Δ = 0.2 gives s ≈ 8.918 m.
    """
    if not 0.0 < edge_weight < 1.0:
        raise ValueError(f"edge_weight Δ must lie in (0, 1), got {edge_weight}")
    if comm_range_m <= 0:
        raise ValueError(f"comm_range_m must be > 0, got {comm_range_m}")
    return float(comm_range_m / np.sqrt(2.0 * np.log(1.0 / edge_weight)))


def gaussian_weights(
    distances_m: ArrayLike, width_m: float, comm_range_m: float | None = None
) -> NDArray[np.float64]:
    """``a = exp(−d² / (2 s²))`` for ``d ≤ R`` (else 0); same shape as ``distances_m``."""
    d = np.asarray(distances_m, dtype=np.float64)
    w = np.exp(-(d * d) / (2.0 * width_m * width_m))
    if comm_range_m is not None:
        w = np.where(d <= comm_range_m, w, 0.0)
    return w


def gaussian_weights_gradient(
    offsets_m: ArrayLike, width_m: float, comm_range_m: float | None = None
) -> NDArray[np.float64]:
    """``∂a_ij/∂p_i = −a_ij (p_i − p_j)/s² = a_ij·offset/s²`` for ``offset = p_j − p_i``.

    Args:
        offsets_m: (E, m) vectors from receiver i to sender j.
    Returns:
        (E, m) gradient of each edge weight with respect to the receiver's position.
    """
    off = np.asarray(offsets_m, dtype=np.float64)
    w = gaussian_weights(np.linalg.norm(off, axis=1), width_m, comm_range_m)
    return (w / (width_m * width_m))[:, None] * off


def laplacian(edges: EdgeList, weights: ArrayLike | None = None) -> sp.csr_matrix:
    """Sparse Laplacian ``L = D − A`` with ``A[i, j] = weight of edge (i←j)`` (binary if None).

    For a symmetric edge list with symmetric weights L is symmetric positive semidefinite.
    """
    n = edges.n_nodes
    w = np.ones(edges.n_edges) if weights is None else np.asarray(weights, dtype=np.float64)
    adj = sp.csr_matrix((w, (edges.receiver, edges.sender)), shape=(n, n))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (sp.diags(deg) - adj).tocsr()


def _as_laplacian(graph: EdgeList | sp.spmatrix | ArrayLike, weights: ArrayLike | None):
    if isinstance(graph, EdgeList):
        return laplacian(graph, weights)
    if weights is not None:
        raise ValueError("weights apply only when graph is an EdgeList")
    return graph if sp.issparse(graph) else np.asarray(graph, dtype=np.float64)


def fiedler(
    graph: EdgeList | sp.spmatrix | ArrayLike,
    weights: ArrayLike | None = None,
    *,
    method: str = "auto",
) -> tuple[float, NDArray[np.float64]]:
    """Exact algebraic connectivity λ2 and a unit-norm Fiedler vector (the oracle).

    Args:
        graph: an :class:`EdgeList` (with optional per-edge ``weights``) or a symmetric
            Laplacian (dense or sparse).
        method: ``"dense"`` (LAPACK eigh), ``"sparse"`` (shift-invert ARPACK), or
            ``"auto"`` (dense up to :data:`DENSE_EIG_MAX_NODES` nodes).

    Returns:
        ``(λ2, v)`` with ``v`` of shape (N,), ``‖v‖ = 1``, sign fixed so that its first
        non-negligible entry is positive. A disconnected graph gives λ2 = 0 (up to
        rounding); a single node gives ``(0.0, [1.0])``.
    """
    lap = _as_laplacian(graph, weights)
    n = lap.shape[0]
    if n == 0:
        raise ValueError("graph has no nodes")
    if n == 1:
        return 0.0, np.ones(1)
    if method == "auto":
        method = "dense" if n <= DENSE_EIG_MAX_NODES else "sparse"
    if method == "dense":
        dense = lap.toarray() if sp.issparse(lap) else lap
        vals, vecs = np.linalg.eigh(dense)
        lam2, vec = float(vals[1]), vecs[:, 1]
    elif method == "sparse":
        lap_csc = sp.csc_matrix(lap)
        # Shift below zero so L − σI is positive definite and factorises.
        scale = max(float(abs(lap_csc.diagonal()).max()), 1.0)
        vals, vecs = spla.eigsh(lap_csc, k=2, sigma=-1e-3 * scale, which="LM", tol=1e-12)
        order = np.argsort(vals)
        lam2, vec = float(vals[order[1]]), vecs[:, order[1]]
    else:
        raise ValueError(f"method must be 'auto', 'dense' or 'sparse', got {method!r}")
    vec = vec / np.linalg.norm(vec)
    lead = np.flatnonzero(np.abs(vec) > 1e-9)
    if lead.size and vec[lead[0]] < 0:
        vec = -vec
    return max(lam2, 0.0), vec


def algebraic_connectivity(
    graph: EdgeList | sp.spmatrix | ArrayLike,
    weights: ArrayLike | None = None,
    *,
    method: str = "auto",
) -> float:
    """Exact λ2 of ``L = D − A`` (see :func:`fiedler`)."""
    return fiedler(graph, weights, method=method)[0]


def _csr_adjacency(edges: EdgeList) -> sp.csr_matrix:
    n = edges.n_nodes
    return sp.csr_matrix((np.ones(edges.n_edges), (edges.receiver, edges.sender)), shape=(n, n))


def hop_distances(edges: EdgeList, sources: ArrayLike | None = None) -> NDArray[np.float64]:
    """Hop counts along edges (i←j means j can reach i in one hop; treated undirected).

    Returns (len(sources), N) — or (N, N) when ``sources`` is None — with ``inf`` where
    unreachable and 0 on the diagonal.
    """
    idx = None if sources is None else np.asarray(sources, dtype=np.int64)
    adjacency = _csr_adjacency(edges)
    return csgraph.shortest_path(adjacency, directed=False, unweighted=True, indices=idx)


def connected_components(edges: EdgeList) -> tuple[int, NDArray[np.int64]]:
    """Number of (weakly) connected components and a (N,) label per robot."""
    count, labels = csgraph.connected_components(_csr_adjacency(edges), directed=False)
    return int(count), labels.astype(np.int64)


def articulation_points(edges: EdgeList) -> NDArray[np.int64]:
    """Sorted ids of robots whose removal disconnects their component (cut vertices)."""
    import networkx as nx

    return np.array(sorted(nx.articulation_points(edges.to_networkx())), dtype=np.int64)
