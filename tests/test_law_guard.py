"""Link guard: closed-form projections, no outward motion on long links, batch = per robot."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.law.guard import link_guard

RADIUS_M = 12.8  # 0.8 × 16 m, the law program's default


def guard_one(offsets, velocity, radius=RADIUS_M, active=None, passes=4):
    """Guard of a single robot's star."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, len(velocity))
    rec = np.zeros(off.shape[0], dtype=np.int64)
    act = None if active is None else np.array([active])
    vel = np.asarray(velocity, dtype=np.float64)[None, :]
    return link_guard(rec, off, vel, 1, radius, active=act, passes=passes)[0]


# --- closed forms -----------------------------------------------------------------


def test_straight_away_from_a_far_neighbour_stops():
    out = guard_one([[14.0, 0.0]], [-1.5, 0.0])
    np.testing.assert_array_equal(out, [0.0, 0.0])


def test_outward_component_is_removed():
    e = np.array([3.0, 4.0]) / 5.0
    off = 14.0 * e
    u = np.array([-1.0, 0.25])
    out = guard_one([off], u)
    expect = u - (u @ e) * e  # projection onto the plane u·e = 0
    np.testing.assert_allclose(out, expect, rtol=0, atol=1e-15)
    assert out @ e == pytest.approx(0.0, abs=1e-15)
    # Perpendicular velocity and motion toward the neighbour are left alone.
    for ok in ([4.0, -3.0], [0.3, 0.4], [2.0, 0.0]):
        np.testing.assert_array_equal(guard_one([off], ok), ok)


def test_3d_projection():
    off = np.array([[0.0, 0.0, 13.5], [1.0, 1.0, 1.0]])
    u = np.array([0.5, -0.2, -2.0])
    out = guard_one(off, u)
    np.testing.assert_allclose(out, [0.5, -0.2, 0.0], atol=1e-15)


def test_inside_the_radius_is_unchanged():
    offs = [[12.0, 0.0], [0.0, -5.0], [RADIUS_M, 0.0]]  # at the radius: not beyond it
    u = np.array([-1.0, 1.0])
    np.testing.assert_array_equal(guard_one(offs, u), u)
    # A zero offset (co-located) never constrains.
    np.testing.assert_array_equal(guard_one([[0.0, 0.0]], u), u)
    # Just beyond: constrained.
    out = guard_one([[RADIUS_M + 1e-6, 0.0]], u)
    np.testing.assert_allclose(out, [0.0, 1.0])


def test_inactive_robots_are_unchanged():
    rec = np.array([0, 1, 2])
    off = np.array([[14.0, 0.0], [14.0, 0.0], [0.0, 15.0]])
    vel = np.array([[-1.0, 0.0], [-1.0, 0.0], [0.3, -2.0]])
    out = link_guard(rec, off, vel, 3, RADIUS_M, active=np.array([True, False, False]))
    np.testing.assert_array_equal(out[0], [0.0, 0.0])
    np.testing.assert_array_equal(out[1:], vel[1:])
    # The input is not modified in place.
    np.testing.assert_array_equal(vel[0], [-1.0, 0.0])


def test_opposite_constraints():
    # Neighbours east and west: moving north is fine, any east/west component goes.
    offs = [[14.0, 0.0], [-14.0, 0.0]]
    np.testing.assert_allclose(guard_one(offs, [1.0, 1.0]), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(guard_one(offs, [-0.5, -2.0]), [0.0, -2.0], atol=1e-15)
    # Three far neighbours 120° apart: only standing still keeps all links.
    ang = np.deg2rad([90.0, 210.0, 330.0])
    tri = 14.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    for u in ([1.0, 0.0], [0.3, -1.7], [-2.0, 0.5]):
        out = guard_one(tri, u)
        dots = tri @ out / 14.0
        assert np.all(dots >= -1e-9)
        assert np.linalg.norm(out) < 1e-9
    # Two at 90°: the feasible cone is the quadrant between them.
    quad = [[14.0, 0.0], [0.0, 14.0]]
    np.testing.assert_allclose(guard_one(quad, [-1.0, -2.0]), [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(guard_one(quad, [-1.0, 2.0]), [0.0, 2.0], atol=1e-15)


def test_too_few_passes_stop_the_robot():
    # Obtuse cone: alternating projections need many passes; with one it must stop
    # rather than leave a violation.
    ang = np.deg2rad([0.0, 100.0])
    offs = 14.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    u = np.array([-1.0, -0.1])
    # One pass removes the east violation, (0, −0.1), which breaks the 100° link.
    assert (offs[1] / 14.0) @ np.array([0.0, -0.1]) < 0
    np.testing.assert_array_equal(guard_one(offs, u, passes=1), [0.0, 0.0])
    out_many = guard_one(offs, u, passes=50)
    assert np.all(offs @ out_many / 14.0 >= -1e-9)


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        link_guard(np.array([0]), np.array([[1.0, 0.0]]), np.zeros((2, 2)), 1, RADIUS_M)
    with pytest.raises(ValueError):
        link_guard(np.array([0]), np.array([[1.0, 0.0]]), np.zeros((1, 2)), 1, -1.0)
    with pytest.raises(ValueError):
        link_guard(np.array([0]), np.array([[1.0, 0.0]]), np.zeros((1, 2)), 1, np.nan)


# --- properties -------------------------------------------------------------------


@st.composite
def stars(draw):
    n = draw(st.integers(1, 6))
    dim = draw(st.sampled_from([2, 3]))
    e = draw(st.integers(0, 14))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    rec = rng.integers(0, n, size=e)
    if draw(st.booleans()):
        rec = np.sort(rec)
    # Distances both sides of the radius, some exactly at it.
    dist = rng.choice([5.0, RADIUS_M, 13.0, 15.9, 20.0], size=e) * rng.uniform(0.9, 1.1, e)
    direction = rng.normal(size=(e, dim))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    off = dist[:, None] * direction
    vel = rng.uniform(-3.0, 3.0, size=(n, dim))
    active = rng.random(n) < 0.7
    passes = draw(st.integers(1, 6))
    return rec.astype(np.int64), off, vel, n, active, passes


@settings(max_examples=200, deadline=None)
@given(stars())
def test_no_active_robot_moves_away_from_a_far_neighbour(star):
    rec, off, vel, n, active, passes = star
    out = link_guard(rec, off, vel, n, RADIUS_M, active=active, passes=passes)
    assert out.shape == vel.shape and np.all(np.isfinite(out))
    dist = np.linalg.norm(off, axis=1)
    far = dist > RADIUS_M
    for e in np.flatnonzero(far & active[rec]):
        assert out[rec[e]] @ (off[e] / dist[e]) >= -1e-9
    np.testing.assert_array_equal(out[~active], vel[~active])
    # Robots with no far neighbour, or already compliant, are untouched.
    untouched = np.ones(n, dtype=bool)
    for e in np.flatnonzero(far):
        if vel[rec[e]] @ off[e] < 0:
            untouched[rec[e]] = False
    np.testing.assert_array_equal(out[untouched], vel[untouched])
    # Projections never speed a robot up.
    assert np.all(np.linalg.norm(out, axis=1) <= np.linalg.norm(vel, axis=1) + 1e-12)


@settings(max_examples=150, deadline=None)
@given(stars())
def test_batched_call_equals_per_robot_star_calls(star):
    rec, off, vel, n, active, passes = star
    out = link_guard(rec, off, vel, n, RADIUS_M, active=active, passes=passes)
    for i in range(n):
        sel = rec == i
        one = link_guard(
            np.zeros(int(sel.sum()), dtype=np.int64),
            off[sel],
            vel[i : i + 1],
            1,
            RADIUS_M,
            active=active[i : i + 1],
            passes=passes,
        )
        np.testing.assert_array_equal(out[i], one[0])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(4, 20))
def test_guarded_swarm_does_not_stretch_long_links(seed, n):
    """Both ends guard: every link longer than the radius shortens (to first order)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 40.0, size=(n, 2))
    edges = graph.range_edges(pos, 16.0)
    off = graph.edge_offsets(edges, pos)
    vel = rng.uniform(-2.0, 2.0, size=(n, 2))
    out = link_guard(edges.receiver, off, vel, n, RADIUS_M, passes=8)
    dist = np.linalg.norm(off, axis=1)
    unit = off / np.maximum(dist, 1e-300)[:, None]
    rate = np.einsum("em,em->e", out[edges.sender] - out[edges.receiver], unit)
    assert np.all(rate[dist > RADIUS_M] <= 2e-9)
