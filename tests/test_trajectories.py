"""Scripted trajectories: keyframe interpolation and the field-study flight."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.geo import points_in_polygon
from swarmlink.sim.scenario import load_scenario
from swarmlink.sim.trajectories import (
    LANZAROTE_GEOFENCE_LATLON,
    KeyframeTrajectory,
    field_study_trajectory,
    inset_convex_polygon,
    lanzarote_geofence_enu,
    min_jerk,
    static_trajectory,
    trajectory_from_scenario,
)

DT = 0.05
TIMES = np.arange(0.0, 360.0, DT)


def _pair_distances(pos: np.ndarray) -> np.ndarray:
    """(P, T) distances of every robot pair over time from (T, N, m) positions."""
    pairs = itertools.combinations(range(pos.shape[1]), 2)
    return np.array([np.linalg.norm(pos[:, i] - pos[:, j], axis=1) for i, j in pairs])


# ------------------------------------------------------------------ building blocks


def test_min_jerk_closed_form():
    s, ds = min_jerk([0.0, 0.5, 1.0, -1.0, 2.0])
    np.testing.assert_allclose(s, [0.0, 0.5, 1.0, 0.0, 1.0])
    np.testing.assert_allclose(ds, [0.0, 1.875, 0.0, 0.0, 0.0])
    tau = np.linspace(0.01, 0.99, 99)
    h = 1e-6
    fd = (min_jerk(tau + h)[0] - min_jerk(tau - h)[0]) / (2 * h)
    np.testing.assert_allclose(min_jerk(tau)[1], fd, atol=1e-6)
    assert np.all(np.diff(min_jerk(tau)[0]) > 0)


def test_linear_keyframes_exact_values_and_hold():
    frames = np.array([[[0.0, 0.0]], [[10.0, 0.0]], [[10.0, 20.0]]])
    traj = KeyframeTrajectory(np.array([0.0, 10.0, 20.0]), frames, "linear")
    pos = traj.positions_at([-5.0, 0.0, 5.0, 10.0, 15.0, 20.0, 99.0])
    expected = [[0, 0], [0, 0], [5, 0], [10, 0], [10, 10], [10, 20], [10, 20]]
    np.testing.assert_allclose(pos[:, 0], expected)
    vel = traj.velocities_at([-1.0, 5.0, 15.0, 25.0])
    np.testing.assert_allclose(vel[:, 0], [[0, 0], [1, 0], [0, 2], [0, 0]])
    assert (traj.n_robots, traj.dimension, traj.end_s) == (1, 2, 20.0)


def test_min_jerk_keyframes_stop_at_each_keyframe_and_peak_at_midpoint():
    frames = np.array([[[0.0, 0.0, 5.0]], [[30.0, 40.0, 5.0]]])
    traj = KeyframeTrajectory(np.array([0.0, 10.0]), frames, "min_jerk")
    np.testing.assert_allclose(traj.velocities_at([0.0, 10.0])[:, 0], 0.0, atol=1e-12)
    mid = traj.velocities_at([5.0])[0, 0]
    assert np.linalg.norm(mid) == pytest.approx(1.875 * 50.0 / 10.0)
    np.testing.assert_allclose(traj.positions_at([5.0])[0, 0], [15.0, 20.0, 5.0])


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    kind=st.sampled_from(["linear", "min_jerk", "pchip"]),
)
def test_velocities_match_finite_differences_and_keyframes_are_hit(seed, kind):
    rng = np.random.default_rng(seed)
    k, n, m = int(rng.integers(2, 6)), int(rng.integers(1, 4)), int(rng.integers(2, 4))
    times = np.cumsum(rng.uniform(1.0, 5.0, size=k))
    frames = rng.uniform(-20, 20, size=(k, n, m))
    traj = KeyframeTrajectory(times, frames, kind)
    np.testing.assert_allclose(traj.positions_at(times), frames, atol=1e-9)
    # Probe strictly inside segments (linear velocity jumps at keyframes).
    probes = (times[:-1, None] + np.diff(times)[:, None] * np.array([0.2, 0.5, 0.8])).ravel()
    h = 1e-6
    fd = (traj.positions_at(probes + h) - traj.positions_at(probes - h)) / (2 * h)
    np.testing.assert_allclose(traj.velocities_at(probes), fd, atol=1e-4)


def test_static_trajectory_holds():
    pos = np.array([[1.0, 2.0], [3.0, 4.0]])
    traj = static_trajectory(pos)
    out = traj.positions_at(np.array([0.0, 5.0, 1e6]))
    assert out.shape == (3, 2, 2)
    np.testing.assert_array_equal(out, np.broadcast_to(pos, (3, 2, 2)))
    np.testing.assert_array_equal(traj.velocities_at([1.0]), 0.0)


def test_keyframe_validation():
    with pytest.raises(ValueError, match="strictly increase"):
        KeyframeTrajectory(np.array([0.0, 0.0]), np.zeros((2, 1, 2)))
    with pytest.raises(ValueError, match="keyframes_m must be"):
        KeyframeTrajectory(np.array([0.0, 1.0]), np.zeros((3, 1, 2)))
    with pytest.raises(ValueError, match="at least one keyframe"):
        KeyframeTrajectory(np.zeros(0), np.zeros((0, 1, 2)))
    with pytest.raises(ValueError, match="interpolation"):
        KeyframeTrajectory(np.zeros(1), np.zeros((1, 1, 2)), "cubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="wobble"):
        KeyframeTrajectory(np.zeros(1), np.zeros((1, 2, 2)), wobble_amplitude_m=np.zeros((1, 2, 1)))


def test_inset_square_closed_form_and_errors():
    square = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])  # clockwise
    inner = inset_convex_polygon(square, 2.0)
    assert sorted(map(tuple, inner.round(12))) == [(2, 2), (2, 8), (8, 2), (8, 8)]
    with pytest.raises(ValueError, match="leaves nothing"):
        inset_convex_polygon(square, 6.0)
    with pytest.raises(ValueError, match="convex"):
        inset_convex_polygon(np.array([[0, 0], [4, 0], [1, 1], [0, 4]], float), 0.1)


# ------------------------------------------------------------------ field study


@pytest.fixture(scope="module")
def flights():
    return {seed: field_study_trajectory(3, 350.0, rng=seed) for seed in range(6)}


def test_field_study_stays_inside_the_geofence(flights):
    for flight in flights.values():
        pos = flight.positions_at(TIMES)
        fence = lanzarote_geofence_enu(flight.origin_lat_deg, flight.origin_lon_deg)
        assert np.all(points_in_polygon(pos[..., :2], fence))
        # Independently, in latitude/longitude (the field code's own test).
        lla = flight.geodetic_at(TIMES)
        assert np.all(points_in_polygon(lla[..., [1, 0]], LANZAROTE_GEOFENCE_LATLON[:, [1, 0]]))


def test_field_study_respects_the_speed_bound(flights):
    for flight in flights.values():
        pos = flight.positions_at(TIMES)
        fd_speed = np.linalg.norm(np.diff(pos, axis=0), axis=2) / DT
        speed = np.linalg.norm(flight.velocities_at(TIMES), axis=2)
        assert fd_speed.max() <= 3.0
        assert speed.max() <= 3.0 + 1e-9
        assert speed.max() >= 2.0  # it does fly, not crawl
        # Smooth: velocity changes little between samples (no jumps at keyframes).
        accel = np.linalg.norm(np.diff(flight.velocities_at(TIMES), axis=0), axis=2) / DT
        assert accel.max() < 2.0


def test_field_study_covers_small_and_large_distances(flights):
    for flight in flights.values():
        dist = _pair_distances(flight.positions_at(TIMES))
        assert dist.min() <= 15.0  # regrouped ~10 m apart
        assert dist.min() >= 3.0  # but never on top of each other
        assert dist.max() >= 150.0  # spread over the field
        # Every pair sees both regimes.
        assert np.all(dist.min(axis=1) <= 20.0) and np.all(dist.max(axis=1) >= 60.0)


def test_field_study_is_deterministic_per_seed(flights):
    again = field_study_trajectory(3, 350.0, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again.positions_at(TIMES), flights[0].positions_at(TIMES))
    assert not np.allclose(flights[0].positions_at(TIMES), flights[1].positions_at(TIMES))


def test_field_study_shape_duration_and_altitudes(flights):
    flight = flights[0]
    assert flight.positions_at(TIMES).shape == (TIMES.size, 3, 3)
    assert flight.end_s >= 350.0
    z = flight.positions_at(TIMES)[..., 2]
    np.testing.assert_allclose(z, np.broadcast_to([10.0, 13.0, 16.0], z.shape))
    lla = flight.geodetic_at([0.0])
    assert np.all(np.abs(lla[0, :, 0] - 29.0679) < 0.002)
    assert np.all(np.abs(lla[0, :, 1] + 13.6622) < 0.002)


def test_field_study_other_sizes_and_bad_parameters():
    for n in (1, 2, 5, 8):
        flight = field_study_trajectory(n, 120.0, rng=1)
        pos = flight.positions_at(np.arange(0, 130, 0.1))
        fence = lanzarote_geofence_enu(flight.origin_lat_deg, flight.origin_lon_deg)
        assert pos.shape[1] == n and np.all(points_in_polygon(pos[..., :2], fence))
    with pytest.raises(ValueError, match="n_robots"):
        field_study_trajectory(9)
    with pytest.raises(ValueError, match="too small for wobble_m"):
        field_study_trajectory(3, geofence_margin_m=1.0, wobble_m=2.0)
    with pytest.raises(ValueError, match="no room"):
        field_study_trajectory(8, min_distance_m=60.0)


# ------------------------------------------------------------------ from a scenario


def test_trajectory_from_field_study_preset():
    s = load_scenario("field-study")
    traj = trajectory_from_scenario(s)
    assert traj.positions_at(TIMES[:10]).shape == (10, 3, 3)
    assert (traj.origin_lat_deg, traj.origin_lon_deg) == s.robots.geo_origin
    # Same scenario seed → same flight; another seed → another one.
    np.testing.assert_array_equal(
        trajectory_from_scenario(s).positions_at(TIMES), traj.positions_at(TIMES)
    )
    other = trajectory_from_scenario(load_scenario("field-study", ["seed=1"]))
    assert not np.allclose(other.positions_at(TIMES), traj.positions_at(TIMES))
    flat = trajectory_from_scenario(load_scenario("field-study", ["robots.dimension=2"]))
    np.testing.assert_allclose(flat.positions_at(TIMES), traj.positions_at(TIMES)[..., :2])
    assert np.all(flat.geodetic_at([0.0])[..., 2] == s.robots.altitude_m)


def test_trajectory_from_waypoints_and_static_scenarios():
    s = load_scenario(
        None,
        [
            "mode=scripted",
            "robots.count=2",
            "trajectory.kind=waypoints",
            "trajectory.interpolation=linear",
            "trajectory.keyframe_times_s=[0, 10]",
            "trajectory.keyframes_m=[[[0, 0], [5, 5]], [[10, 0], [5, 15]]]",
        ],
    )
    traj = trajectory_from_scenario(s)
    np.testing.assert_allclose(traj.positions_at([5.0])[0], [[5.0, 0.0], [5.0, 10.0]])
    still = trajectory_from_scenario(load_scenario("ghedini-2017", ["mode=scripted"]))
    from swarmlink.datasets import ghedini_layout

    np.testing.assert_array_equal(still.positions_at([0.0, 30.0])[1], ghedini_layout(1))
