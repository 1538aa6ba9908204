"""Coverage term u_LJ: pair-force sign structure, potential gradient, symmetry, robustness."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.law import coverage_control, lennard_jones_magnitude, lennard_jones_potential

exponents = st.sampled_from([(4, 2), (12, 6), (3, 1), (2.5, 0.5), (8, 7)])


@settings(max_examples=100, deadline=None)
@given(
    ab=exponents,
    delta=st.floats(0.1, 100.0),
    iota=st.floats(0.01, 100.0),
    factor=st.floats(0.05, 20.0),
)
def test_zero_at_delta_repulsive_below_attractive_above(ab, delta, iota, factor):
    a, b = ab
    assert lennard_jones_magnitude(delta, a, b, delta, iota) == 0.0
    assume(abs(factor - 1.0) > 1e-6)
    mag = lennard_jones_magnitude(factor * delta, a, b, delta, iota)
    assert np.isfinite(mag)
    assert (mag < 0) if factor < 1 else (mag > 0)


def test_magnitude_closed_form_buzz_defaults():
    d = np.array([2.0, 4.0, 8.0, 16.0])
    expected = -(30.0 / d) * ((8.0 / d) ** 4 - (8.0 / d) ** 2)
    np.testing.assert_allclose(lennard_jones_magnitude(d), expected, rtol=1e-14)
    np.testing.assert_allclose(lennard_jones_magnitude(16.0), 30 / 16 * (0.25 - 1 / 16))


@pytest.mark.parametrize(("a", "b"), [(4, 2), (12, 6)])
def test_magnitude_is_derivative_of_potential(a, b):
    d = np.linspace(2.0, 30.0, 57)
    h = 1e-6
    fd = (lennard_jones_potential(d + h, a, b) - lennard_jones_potential(d - h, a, b)) / (2 * h)
    np.testing.assert_allclose(lennard_jones_magnitude(d, a, b), fd, rtol=1e-6, atol=1e-8)
    assert lennard_jones_potential(8.0, a, b) == pytest.approx(30.0 * (1 / a - 1 / b))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("a", "b"), [(4, 2), (12, 6)])
def test_uLJ_is_minus_gradient_of_total_potential(dim, a, b):
    rng = np.random.default_rng(dim * 100 + a)
    pos = rng.uniform(0, 20, size=(7, dim))
    edges = graph.range_edges(pos, 1e9)  # every pair is a neighbour
    u = coverage_control(edges.receiver, graph.edge_offsets(edges, pos), 7, a, b, 6.0, 10.0)

    def energy_of(i, p):
        d = np.linalg.norm(np.delete(p, i, axis=0) - p[i], axis=1)
        return lennard_jones_potential(d, a, b, 6.0, 10.0).sum()

    h = 1e-6
    for i in range(7):
        for k in range(dim):
            plus, minus = pos.copy(), pos.copy()
            plus[i, k] += h
            minus[i, k] -= h
            fd = -(energy_of(i, plus) - energy_of(i, minus)) / (2 * h)
            assert u[i, k] == pytest.approx(fd, rel=1e-5, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    p0=st.lists(st.floats(-100, 100), min_size=3, max_size=3),
    p1=st.lists(st.floats(-100, 100), min_size=3, max_size=3),
)
def test_two_robot_forces_are_opposite(p0, p1):
    pos = np.array([p0, p1])
    assume(np.linalg.norm(pos[1] - pos[0]) > 1e-3)
    u = coverage_control([0, 1], [pos[1] - pos[0], pos[0] - pos[1]], 2)
    np.testing.assert_allclose(u[0] + u[1], 0.0, atol=1e-12 * np.abs(u).max() + 1e-300)
    d = np.linalg.norm(pos[1] - pos[0])
    np.testing.assert_allclose(
        u[0], lennard_jones_magnitude(max(d, 8e-3)) * (pos[1] - pos[0]) / d, rtol=1e-9
    )


def test_coincident_and_near_coincident_neighbours_stay_finite():
    offsets = np.array([[0.0, 0.0], [1e-300, 0.0], [0.0, 5e-324], [8.0, 0.0], [3.0, 4.0]])
    u = coverage_control([0, 1, 2, 3, 4], offsets, 5)
    assert np.all(np.isfinite(u))
    np.testing.assert_array_equal(u[0], 0.0)  # no bearing, no push
    np.testing.assert_array_equal(u[3], 0.0)  # at the target spacing
    floor_push = lennard_jones_magnitude(8e-3)  # default floor 1e-3·δ
    np.testing.assert_allclose(u[1], [floor_push, 0.0])
    np.testing.assert_allclose(u[2], [0.0, floor_push])
    np.testing.assert_allclose(u[4], lennard_jones_magnitude(5.0) * np.array([0.6, 0.8]))
    u12 = coverage_control([0], [[1e-300, 0.0]], 1, 12, 6, min_distance_m=1e-2)
    assert np.all(np.isfinite(u12)) and u12[0, 0] < 0


def test_empty_star_gives_zero():
    np.testing.assert_array_equal(
        coverage_control(np.zeros(0, np.int64), np.zeros((0, 3)), 3), np.zeros((3, 3))
    )
    u = coverage_control([2], [[20.0, 0.0]], 4)
    assert np.count_nonzero(u[[0, 1, 3]]) == 0 and u[2, 0] > 0


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="a > b > 0"):
        lennard_jones_magnitude(5.0, 2, 4)
    with pytest.raises(ValueError, match="a > b > 0"):
        coverage_control([0], [[1.0, 0.0]], 1, a=4, b=0)
    with pytest.raises(ValueError, match="a > b > 0"):
        coverage_control([0], [[1.0, 0.0]], 1, a=3, b=3)
    with pytest.raises(ValueError, match="delta_m"):
        coverage_control([0], [[1.0, 0.0]], 1, delta_m=0.0)
    with pytest.raises(ValueError, match="iota"):
        coverage_control([0], [[1.0, 0.0]], 1, iota=-1.0)
    with pytest.raises(ValueError, match="distance_m"):
        lennard_jones_magnitude([1.0, 0.0])
    with pytest.raises(ValueError, match="min_distance_m"):
        coverage_control([0], [[1.0, 0.0]], 1, 12, 6, min_distance_m=1e-30)
    with pytest.raises(ValueError, match="offsets_m"):
        coverage_control([0], [[1.0, 0.0, 0.0, 0.0]], 1)


@pytest.mark.parametrize("dim", [2, 3])
def test_batched_equals_single_robot_calls(dim):
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 40, size=(20, dim))
    edges = graph.range_edges(pos, 16.0)
    offsets = graph.edge_offsets(edges, pos)
    batched = coverage_control(edges.receiver, offsets, 20, 12, 6, 7.0, 40.0)
    for i in range(20):
        star = edges.star_slice(i)
        single = coverage_control(
            np.zeros(star.stop - star.start, np.int64), offsets[star], 1, 12, 6, 7.0, 40.0
        )
        np.testing.assert_array_equal(single[0], batched[i])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    dim=st.sampled_from([2, 3]),
    shift=st.floats(-1e3, 1e3),
)
def test_uLJ_rotation_translation_equivariant_and_order_free(seed, dim, shift):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 12))
    pos = rng.uniform(0, 25, size=(n, dim))
    edges = graph.range_edges(pos, 16.0)

    def u_lj(p, order=slice(None)):
        off = graph.edge_offsets(edges, p)
        return coverage_control(edges.receiver[order], off[order], n)

    base = u_lj(pos)
    assert np.all(np.isfinite(base))
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    rot = q * np.sign(np.diag(r))
    scale = max(np.abs(base).max(), 1.0)
    np.testing.assert_allclose(u_lj(pos @ rot.T + shift), base @ rot.T, atol=1e-8 * scale)
    perm = rng.permutation(edges.n_edges)
    np.testing.assert_allclose(u_lj(pos, perm), base, atol=1e-12 * scale)
