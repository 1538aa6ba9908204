"""Ghedini options of the connectivity gain: dead zone around ε and uncapped csch²."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.law import connectivity_control, energy_derivative, lambda2_gradient

RANGE_M = 16.0
WIDTH_M = graph.weight_width(RANGE_M, 0.2)
EPS = 0.2
WIDE = np.concatenate(
    [
        [-np.inf, -5.0, 0.0, EPS, np.nextafter(EPS, 1.0), EPS + 1e-300, EPS + 1e-12],
        np.linspace(-1.0, 60.0, 4001),
        [EPS + 0.0998, EPS + 0.0999, 800.0, np.inf],
    ]
)


def legacy_gain(lam, eps, g=100.0):
    """The gain before the options existed: min(csch²(λ − ε), G) above ε, G otherwise."""
    lam = np.asarray(lam, dtype=np.float64)
    x = lam - eps
    out = np.full(lam.shape, g)
    above = x > 0
    with np.errstate(divide="ignore", over="ignore"):
        c = 4.0 * np.exp(-2.0 * x[above]) / np.square(np.expm1(-2.0 * x[above]))
    out[above] = np.minimum(c, g)
    return out


def star_inputs(seed=3, n=10):
    rng = np.random.default_rng(seed)
    for _ in range(200):
        pos = rng.uniform(0, 30, size=(n, 2))
        edges = graph.range_edges(pos, RANGE_M)
        if graph.connected_components(edges)[0] == 1:
            break
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M, RANGE_M)
    _, vec = graph.fiedler(edges, w)
    return edges, graph.edge_offsets(edges, pos), vec


# --- defaults are today's behaviour ------------------------------------------------


@pytest.mark.parametrize("g", [100.0, 7.5, 1e6])
def test_defaults_are_bit_for_bit_unchanged(g):
    expected = legacy_gain(WIDE, EPS, g)
    np.testing.assert_array_equal(energy_derivative(WIDE, EPS, g), expected)
    np.testing.assert_array_equal(
        energy_derivative(WIDE, EPS, g, dead_zone=0.0, cap_above_epsilon=True), expected
    )
    assert energy_derivative(0.7, EPS).shape == ()


def test_connectivity_control_defaults_unchanged_and_options_threaded():
    edges, off, vec = star_inputs()
    n = vec.size
    own = np.linspace(0.15, 0.4, n)
    own[:3] = [EPS, EPS + 0.005, EPS - 0.004]  # inside a 0.01 dead zone
    args = (edges.receiver, off, own, vec, vec[edges.sender], WIDTH_M, EPS, n, RANGE_M)
    grad = lambda2_gradient(edges.receiver, off, vec, vec[edges.sender], WIDTH_M, n, RANGE_M)
    base = connectivity_control(*args)
    np.testing.assert_array_equal(base, legacy_gain(own, EPS)[:, None] * grad)
    np.testing.assert_array_equal(
        connectivity_control(*args, dead_zone=0.0, cap_above_epsilon=True), base
    )
    for dz, cap in [(0.01, True), (0.0, False), (0.01, False), (0.3, True)]:
        got = connectivity_control(*args, dead_zone=dz, cap_above_epsilon=cap)
        gain = energy_derivative(own, EPS, dead_zone=dz, cap_above_epsilon=cap)
        np.testing.assert_array_equal(got, gain[:, None] * grad)
    dead = connectivity_control(*args, dead_zone=0.01)
    np.testing.assert_array_equal(dead[:3], 0.0)
    np.testing.assert_array_equal(dead[3:], base[3:])
    assert np.abs(base[:3]).max() > 0


# --- dead zone ------------------------------------------------------------------------


def test_dead_zone_switches_gain_off_near_epsilon():
    eps, dz = 0.25, 0.01
    lam = eps + np.array([-0.02, -0.0099, -1e-9, 0.0, 1e-9, 0.005, 0.0099, 0.02, 0.3])
    inside = np.abs(lam - eps) < dz
    assert inside.tolist() == [False, True, True, True, True, True, True, False, False]
    got = energy_derivative(lam, eps, dead_zone=dz)
    np.testing.assert_array_equal(got[inside], 0.0)
    np.testing.assert_array_equal(got[~inside], energy_derivative(lam[~inside], eps))
    assert got[0] == 100.0 and got[-1] == pytest.approx(1 / np.sinh(0.3) ** 2, rel=1e-12)


def test_dead_zone_edge_is_strict():
    # Exactly representable: λ − ε = ±2⁻⁶ = dead_zone is *not* inside (Ghedini: abs(·) < tol).
    eps, dz = 0.5, 2.0**-6
    lam = np.array([eps - dz, eps + dz, np.nextafter(eps + dz, 0.0)])
    got = energy_derivative(lam, eps, dead_zone=dz)
    assert got[0] == 100.0
    assert got[1] == energy_derivative(eps + dz, eps) > 0
    assert got[2] == 0.0


def test_dead_zone_leaves_infinities_alone():
    got = energy_derivative([-np.inf, np.inf], EPS, dead_zone=1e300)
    np.testing.assert_array_equal(got, [100.0, 0.0])


# --- uncapped csch² ---------------------------------------------------------------


def test_uncapped_is_csch_squared_above_epsilon_constant_below():
    x = np.geomspace(1e-6, 20.0, 400)
    got = energy_derivative(EPS + x, EPS, cap_above_epsilon=False)
    np.testing.assert_allclose(got, 1.0 / np.sinh(x) ** 2, rtol=1e-9)
    assert got[0] == pytest.approx(1e12, rel=1e-6)  # way above the cap of 100
    below = np.array([-np.inf, -1.0, 0.0, EPS])
    np.testing.assert_array_equal(energy_derivative(below, EPS, cap_above_epsilon=False), 100.0)
    np.testing.assert_array_equal(energy_derivative(below, EPS, 3.0, cap_above_epsilon=False), 3.0)
    assert energy_derivative(np.inf, EPS, cap_above_epsilon=False) == 0.0


def test_uncapped_tiny_excess_is_huge_but_finite():
    tiny = np.array([1e-12, 1e-90, 1e-101, 1e-160, 1e-300, 5e-324])
    got = energy_derivative(tiny, 0.0, cap_above_epsilon=False)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[:2], 1.0 / tiny[:2] ** 2, rtol=1e-9)
    np.testing.assert_array_equal(got[2:], 1e200)  # documented overflow guard
    lam = np.nextafter(EPS, 1.0)
    assert np.isfinite(energy_derivative(lam, EPS, cap_above_epsilon=False))
    assert energy_derivative(lam, EPS, cap_above_epsilon=False) > 1e30
    # … and the control stays finite at the clip (gain 1e200).
    u = connectivity_control(
        [0, 1],
        [[5.0, 0.0], [-5.0, 0.0]],
        1e-300,
        [0.7, -0.7],
        [-0.7, 0.7],
        WIDTH_M,
        0.0,
        2,
        cap_above_epsilon=False,
    )
    assert np.all(np.isfinite(u)) and np.abs(u).max() > 1e190


def test_uncapped_is_continuous_derivative_of_coth_above_epsilon():
    lam = np.array([0.25, 0.3, 0.35, 0.5, 1.0])
    h = 1e-7
    fd = -(1 / np.tanh(lam + h - EPS) - 1 / np.tanh(lam - h - EPS)) / (2 * h)
    got = energy_derivative(lam, EPS, cap_above_epsilon=False)
    np.testing.assert_allclose(got, fd, rtol=1e-5)
    assert got[0] > 100.0  # capped version would be 100 here
    assert energy_derivative(lam[0], EPS) == 100.0


@settings(max_examples=200, deadline=None)
@given(
    lam=st.floats(allow_nan=False, allow_infinity=True, width=64),
    eps=st.floats(-10.0, 10.0),
    g=st.floats(1e-3, 1e6),
    dz=st.one_of(st.just(0.0), st.floats(0.0, 1.0)),
    cap=st.booleans(),
)
def test_options_finite_nonnegative_and_ordered(lam, eps, g, dz, cap):
    got = float(energy_derivative(lam, eps, g, dead_zone=dz, cap_above_epsilon=cap))
    assert np.isfinite(got) and got >= 0
    capped = float(energy_derivative(lam, eps, g))
    uncapped = float(energy_derivative(lam, eps, g, cap_above_epsilon=False))
    assert uncapped >= capped
    if abs(lam - eps) < dz:
        assert got == 0.0
    else:
        assert got == (capped if cap else uncapped)


def test_options_validated():
    for bad in (-0.01, np.nan, np.inf):
        with pytest.raises(ValueError, match="dead_zone"):
            energy_derivative(0.5, EPS, dead_zone=bad)
    with pytest.raises(ValueError, match="dead_zone"):
        connectivity_control([0], [[1.0, 0.0]], 0.5, [0.1], [0.2], WIDTH_M, EPS, 1, dead_zone=-1.0)
    with pytest.raises(TypeError):
        energy_derivative(0.5, EPS, 100.0, 0.01)  # the options are keyword-only
