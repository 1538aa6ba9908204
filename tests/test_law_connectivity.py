"""Connectivity term u_c: gain closed form, exact λ2 gradient vs finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.law import connectivity_control, energy_derivative, lambda2_gradient

RANGE_M = 16.0
WIDTH_M = graph.weight_width(RANGE_M, 0.2)


def connected_layout(seed: int, n: int, dim: int, side_m: float = 30.0) -> np.ndarray:
    """Random positions whose 16 m disk graph is connected with a simple λ2."""
    rng = np.random.default_rng(seed)
    for _ in range(200):
        pos = rng.uniform(0, side_m, size=(n, dim))
        edges = graph.range_edges(pos, RANGE_M)
        if graph.connected_components(edges)[0] == 1:
            w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M)
            eig = np.linalg.eigvalsh(graph.laplacian(edges, w).toarray())
            if eig[2] - eig[1] > 1e-3:
                return pos
    raise AssertionError("no connected layout found")


def oracle_inputs(pos: np.ndarray, comm_range_m: float | None = RANGE_M):
    edges = graph.range_edges(pos, RANGE_M)
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M, comm_range_m)
    lam2, vec = graph.fiedler(edges, w)
    return edges, graph.edge_offsets(edges, pos), lam2, vec


def random_rotation(rng: np.random.Generator, dim: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    return q * np.sign(np.diag(r))


# --- gain -------------------------------------------------------------------------


def test_energy_derivative_is_csch_squared_above_cap():
    lam = np.array([0.5, 0.8, 1.3, 3.0, 10.0])
    np.testing.assert_allclose(
        energy_derivative(lam, 0.2), 1.0 / np.sinh(lam - 0.2) ** 2, rtol=1e-12
    )
    # V = coth(λ2 − ε): −V' by central differences.
    h = 1e-6
    fd = -(1 / np.tanh(lam + h - 0.2) - 1 / np.tanh(lam - h - 0.2)) / (2 * h)
    np.testing.assert_allclose(energy_derivative(lam, 0.2), fd, rtol=1e-6, atol=1e-8)


def test_energy_derivative_at_and_below_epsilon():
    eps = 0.25
    lam = np.array([-np.inf, -3.0, 0.0, eps - 1e-12, eps, eps + 1e-300, eps + 1e-9])
    np.testing.assert_array_equal(energy_derivative(lam, eps), 100.0)
    np.testing.assert_array_equal(energy_derivative(lam, eps, below_epsilon_gain=7.5), 7.5)


def test_energy_derivative_continuous_and_monotone():
    gain = 100.0
    crossover = 0.2 + np.arcsinh(1 / np.sqrt(gain))
    left, right = energy_derivative([crossover - 1e-9, crossover + 1e-9], 0.2, gain)
    assert left == pytest.approx(gain) and right == pytest.approx(gain, rel=1e-6)
    lam = np.linspace(-1, 50, 20001)
    g = energy_derivative(lam, 0.2, gain)
    assert np.all(np.isfinite(g)) and np.all(g >= 0) and np.all(np.diff(g) <= 0)
    assert energy_derivative(np.inf, 0.2) == 0.0
    assert energy_derivative(800.0, 0.2) >= 0.0


def test_energy_derivative_rejects_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        energy_derivative([0.5, np.nan], 0.2)
    with pytest.raises(ValueError, match="below_epsilon_gain"):
        energy_derivative(0.5, 0.2, below_epsilon_gain=0.0)
    with pytest.raises(ValueError, match="epsilon"):
        energy_derivative(0.5, np.nan)


# --- gradient -----------------------------------------------------------------------


def finite_difference_gradient(pos, edges, comm_range_m, h=1e-5):
    def lam2(p):
        w = graph.gaussian_weights(graph.edge_distances(edges, p), WIDTH_M, comm_range_m)
        return graph.algebraic_connectivity(edges, w)

    grad = np.zeros_like(pos)
    for i in range(pos.shape[0]):
        for k in range(pos.shape[1]):
            plus, minus = pos.copy(), pos.copy()
            plus[i, k] += h
            minus[i, k] -= h
            grad[i, k] = (lam2(plus) - lam2(minus)) / (2 * h)
    return grad


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", range(4))
def test_gradient_matches_finite_differences(dim, seed):
    pos = connected_layout(seed, 10, dim)
    edges, offsets, _, vec = oracle_inputs(pos)
    grad = lambda2_gradient(
        edges.receiver, offsets, vec, vec[edges.sender], WIDTH_M, pos.shape[0], RANGE_M
    )
    fd = finite_difference_gradient(pos, edges, RANGE_M)
    assert np.abs(fd).max() > 1e-4  # the check is not vacuous
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)


def test_gradient_with_range_cut_on_complete_edge_list():
    # Out-of-range edges are present in the list; comm_range_m must zero them.
    pos = connected_layout(7, 9, 2, side_m=40.0)
    n = pos.shape[0]
    rec, snd = np.nonzero(~np.eye(n, dtype=bool))
    edges = graph.EdgeList.from_pairs(rec, snd, n)
    d = graph.edge_distances(edges, pos)
    assert np.any(d > RANGE_M) and not np.any(np.abs(d - RANGE_M) < 1e-3)
    w = graph.gaussian_weights(d, WIDTH_M, RANGE_M)
    _, vec = graph.fiedler(edges, w)
    offsets = graph.edge_offsets(edges, pos)
    grad = lambda2_gradient(edges.receiver, offsets, vec, vec[edges.sender], WIDTH_M, n, RANGE_M)
    np.testing.assert_allclose(
        grad, finite_difference_gradient(pos, edges, RANGE_M), rtol=1e-5, atol=1e-8
    )
    uncut = lambda2_gradient(edges.receiver, offsets, vec, vec[edges.sender], WIDTH_M, n)
    assert not np.allclose(uncut, grad)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_small_step_along_uc_increases_lambda2(dim, seed):
    pos = connected_layout(10 + seed, 12, dim)
    edges, offsets, lam2, vec = oracle_inputs(pos)
    u_c = connectivity_control(
        edges.receiver, offsets, lam2, vec, vec[edges.sender], WIDTH_M, 0.2, 12, RANGE_M
    )
    grad = lambda2_gradient(edges.receiver, offsets, vec, vec[edges.sender], WIDTH_M, 12, RANGE_M)
    step = 1e-3 / np.linalg.norm(u_c, axis=1).max()
    moved = pos + step * u_c
    w = graph.gaussian_weights(graph.edge_distances(edges, moved), WIDTH_M, RANGE_M)
    new_lam2 = graph.algebraic_connectivity(edges, w)
    predicted = step * np.sum(grad * u_c)
    assert new_lam2 > lam2
    assert new_lam2 - lam2 == pytest.approx(predicted, rel=1e-2)


def test_uc_at_or_below_epsilon_uses_constant_gain():
    pos = connected_layout(3, 8, 2)
    edges, offsets, _, vec = oracle_inputs(pos)
    args = (edges.receiver, offsets)
    grad = lambda2_gradient(*args, vec, vec[edges.sender], WIDTH_M, 8, RANGE_M)
    own = np.array([0.2, 0.0, -1.0, 0.2, 0.21, 5.0, 1.0, 0.2])
    u_c = connectivity_control(
        *args, own, vec, vec[edges.sender], WIDTH_M, 0.2, 8, RANGE_M, below_epsilon_gain=50.0
    )
    expected = energy_derivative(own, 0.2, 50.0)[:, None] * grad
    np.testing.assert_array_equal(u_c, expected)
    np.testing.assert_array_equal(u_c[[0, 1, 2, 3, 4]], 50.0 * grad[[0, 1, 2, 3, 4]])
    assert np.all(np.linalg.norm(u_c[5], axis=-1) < np.linalg.norm(grad[5]))


@pytest.mark.parametrize("dim", [2, 3])
def test_batched_equals_single_robot_calls(dim):
    pos = connected_layout(21, 15, dim)
    edges, offsets, _, vec = oracle_inputs(pos)
    rng = np.random.default_rng(0)
    own_lam = rng.uniform(0.0, 2.0, 15)  # per-robot estimates differ
    own_v = vec + rng.normal(0, 0.01, 15)
    nbr_v = own_v[edges.sender] + rng.normal(0, 0.01, edges.n_edges)
    batched = connectivity_control(
        edges.receiver, offsets, own_lam, own_v, nbr_v, WIDTH_M, 0.2, 15, RANGE_M
    )
    for i in range(15):
        star = edges.star_slice(i)
        single = connectivity_control(
            np.zeros(star.stop - star.start, dtype=np.int64),
            offsets[star],
            own_lam[i : i + 1],
            own_v[i : i + 1],
            nbr_v[star],
            WIDTH_M,
            0.2,
            1,
            RANGE_M,
        )
        np.testing.assert_array_equal(single[0], batched[i])


def test_empty_stars_and_coincident_robots_give_zero():
    out = connectivity_control(
        np.zeros(0, np.int64), np.zeros((0, 3)), 0.5, np.ones(4), np.zeros(0), WIDTH_M, 0.2, 4
    )
    np.testing.assert_array_equal(out, np.zeros((4, 3)))
    out = connectivity_control(
        [0, 1], np.zeros((2, 2)), 0.1, [0.3, -0.3], [-0.3, 0.3], WIDTH_M, 0.2, 2
    )
    np.testing.assert_array_equal(out, np.zeros((2, 2)))


def test_uc_points_toward_neighbour_for_a_pair():
    offsets = np.array([[5.0, 0.0], [-5.0, 0.0]])
    v = np.array([1.0, -1.0]) / np.sqrt(2)
    u = connectivity_control([0, 1], offsets, 0.3, v, v[::-1], WIDTH_M, 0.2, 2)
    a = np.exp(-25 / (2 * WIDTH_M**2))
    gain = 1 / np.sinh(0.1) ** 2
    np.testing.assert_allclose(u, gain * a / WIDTH_M**2 * 2.0 * offsets, rtol=1e-12)


def test_bad_input_is_rejected():
    ok = dict(
        receiver=[0, 0],
        offsets_m=np.ones((2, 2)),
        own_fiedler=[0.1],
        neighbor_fiedler=[0.2, 0.3],
        width_m=WIDTH_M,
        n_receivers=1,
    )
    lambda2_gradient(**ok)
    with pytest.raises(ValueError, match="receiver indices"):
        lambda2_gradient(**{**ok, "receiver": [0, 1]})
    with pytest.raises(ValueError, match="offsets_m"):
        lambda2_gradient(**{**ok, "offsets_m": np.ones((2, 4))})
    with pytest.raises(ValueError, match="rows"):
        lambda2_gradient(**{**ok, "offsets_m": np.ones((3, 2))})
    with pytest.raises(ValueError, match="finite"):
        lambda2_gradient(**{**ok, "offsets_m": np.array([[1.0, np.nan], [0, 1]])})
    with pytest.raises(ValueError, match="neighbor_fiedler"):
        lambda2_gradient(**{**ok, "neighbor_fiedler": [0.2]})
    with pytest.raises(ValueError, match="own_fiedler"):
        lambda2_gradient(**{**ok, "own_fiedler": [0.1, 0.2]})
    with pytest.raises(ValueError, match="width_m"):
        lambda2_gradient(**{**ok, "width_m": 0.0})
    with pytest.raises(ValueError, match="integer"):
        lambda2_gradient(**{**ok, "receiver": [0.0, 0.0]})
    with pytest.raises(ValueError, match="own_lambda2"):
        connectivity_control(
            [0, 0], np.ones((2, 2)), [0.5, 0.5], [0.1], [0.2, 0.3], WIDTH_M, 0.2, 1
        )


# --- properties ---------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    dim=st.sampled_from([2, 3]),
    shift=st.floats(-1e3, 1e3),
)
def test_uc_rotation_translation_equivariant_and_order_free(seed, dim, shift):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 12))
    pos = rng.uniform(0, 25, size=(n, dim))
    edges = graph.range_edges(pos, RANGE_M)
    own_lam = rng.uniform(-0.5, 3.0, n)
    own_v = rng.normal(size=n)
    nbr_v = own_v[edges.sender]

    def u_c(p, order=None):
        rec, off, nv = edges.receiver, graph.edge_offsets(edges, p), nbr_v
        if order is not None:
            rec, off, nv = rec[order], off[order], nv[order]
        return connectivity_control(rec, off, own_lam, own_v, nv, WIDTH_M, 0.2, n, RANGE_M)

    base = u_c(pos)
    assert np.all(np.isfinite(base))
    rot = random_rotation(rng, dim)
    moved = pos @ rot.T + shift
    scale = max(np.abs(base).max(), 1e-12)
    np.testing.assert_allclose(u_c(moved), base @ rot.T, atol=1e-9 * scale + 1e-12)
    perm = rng.permutation(edges.n_edges)
    np.testing.assert_allclose(u_c(pos, perm), base, atol=1e-12 * scale + 1e-15)
