"""Scripted trajectories: keyframes interpolated in time, and the field-study flight.

A :class:`KeyframeTrajectory` holds K keyframes of N robot positions (local ENU metres:
x east, y north, z up) and interpolates between them linearly, with a minimum-jerk
profile, or along a shape-preserving cubic (PCHIP); the field-study trajectory adds a
smooth, bounded "manual flight" drift. Positions hold before the first and after the
last keyframe. Everything is vectorized over times and robots.

:func:`field_study_trajectory` synthesises the paper's flight: N (3) quadcopters inside
the Lanzarote geofence (SPEC §10) alternately regrouping into a tight formation
(~``min_distance_m`` apart) and spreading out to far-apart corners of the field (up to
~190 m apart), at ground speeds ≤ ``max_speed_mps``. The choice of corners, formation
sites, rotations, hover times and drift is drawn from a seeded generator, so the same
seed gives the same flight. Robot-to-goal assignment minimises the summed squared
travel (CAPT, Turpin et al. 2014), so straight synchronous moves do not cross closely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from scipy.interpolate import PchipInterpolator

from swarmlink.geo import enu_to_geodetic, geodetic_to_enu
from swarmlink.sim.scenario import FIELD_STUDY_MAX_ROBOTS, Scenario, initial_positions, stream_rng

__all__ = [
    "LANZAROTE_GEOFENCE_LATLON",
    "MIN_JERK_PEAK_SPEED_FACTOR",
    "KeyframeTrajectory",
    "field_study_trajectory",
    "inset_convex_polygon",
    "lanzarote_geofence_enu",
    "min_jerk",
    "static_trajectory",
    "trajectory_from_scenario",
]

#: The flight-area geofence of the field code, (latitude, longitude) in degrees.
LANZAROTE_GEOFENCE_LATLON = np.array(
    [
        (29.067746, -13.663315),
        (29.068724, -13.662634),
        (29.068113, -13.661427),
        (29.067014, -13.661564),
    ]
)

#: Peak speed of a minimum-jerk move of length L in time T is this × L/T.
MIN_JERK_PEAK_SPEED_FACTOR = 1.875

Interpolation = Literal["linear", "min_jerk", "pchip"]


def min_jerk(tau: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Minimum-jerk profile ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` and ``ds/dτ`` on τ ∈ [0, 1].

    Zero velocity and acceleration at both ends; peak ``ds/dτ`` = 1.875 at τ = ½.
    """
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    t2 = t * t
    s = t2 * t * (10.0 - 15.0 * t + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * t + t2)
    return s, ds


@dataclass(frozen=True)
class KeyframeTrajectory:
    """N robots' positions at K keyframe times, interpolated in between.

    Attributes:
        times_s: (K,) strictly increasing keyframe times (s).
        keyframes_m: (K, N, m) positions (m), m = 2 or 3, x east, y north, z up.
        interpolation: ``linear``, ``min_jerk`` (stops at every keyframe) or ``pchip``.
        wobble_amplitude_m, wobble_omega_rad_s, wobble_phase_rad: (N, m, J) optional
            smooth drift ``Σ_j A sin(ω t + φ)`` added to every position (m, rad/s, rad).
        origin_lat_deg, origin_lon_deg: geo origin of the local frame (deg).
        altitude_m: altitude reported by :meth:`geodetic_at` for 2-D trajectories (m).
    """

    times_s: NDArray[np.float64]
    keyframes_m: NDArray[np.float64]
    interpolation: Interpolation = "min_jerk"
    wobble_amplitude_m: NDArray[np.float64] | None = None
    wobble_omega_rad_s: NDArray[np.float64] | None = None
    wobble_phase_rad: NDArray[np.float64] | None = None
    origin_lat_deg: float = 29.067899
    origin_lon_deg: float = -13.662235
    altitude_m: float = 0.0
    _pchip: PchipInterpolator | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64).ravel()
        frames = np.asarray(self.keyframes_m, dtype=np.float64)
        if times.size < 1:
            raise ValueError("a trajectory needs at least one keyframe")
        if frames.ndim != 3 or frames.shape[0] != times.size or frames.shape[2] not in (2, 3):
            raise ValueError(
                f"keyframes_m must be (K={times.size}, N, 2|3), got shape {frames.shape}"
            )
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(frames))):
            raise ValueError("keyframe times and positions must be finite")
        if np.any(np.diff(times) <= 0):
            raise ValueError("keyframe times must strictly increase")
        if self.interpolation not in ("linear", "min_jerk", "pchip"):
            raise ValueError(
                f"interpolation must be linear, min_jerk or pchip, got {self.interpolation!r}"
            )
        wobble = (self.wobble_amplitude_m, self.wobble_omega_rad_s, self.wobble_phase_rad)
        if any(w is not None for w in wobble):
            arrays = [np.asarray(w, dtype=np.float64) for w in wobble]
            if (
                any(a.ndim != 3 or a.shape[:2] != frames.shape[1:] for a in arrays)
                or len({a.shape for a in arrays}) != 1
            ):
                raise ValueError("wobble arrays must all be (N, m, J) matching the keyframes")
            for name, arr in zip(
                ("wobble_amplitude_m", "wobble_omega_rad_s", "wobble_phase_rad"),
                arrays,
                strict=True,
            ):
                object.__setattr__(self, name, arr)
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "keyframes_m", frames)
        if self.interpolation == "pchip" and times.size >= 2:
            from scipy.interpolate import PchipInterpolator  # scripted runs only

            object.__setattr__(self, "_pchip", PchipInterpolator(times, frames, axis=0))

    @property
    def n_robots(self) -> int:
        return int(self.keyframes_m.shape[1])

    @property
    def dimension(self) -> int:
        return int(self.keyframes_m.shape[2])

    @property
    def end_s(self) -> float:
        """Time of the last keyframe (s); positions hold after it."""
        return float(self.times_s[-1])

    def _segments(self, times: NDArray[np.float64]):
        t = np.clip(times, self.times_s[0], self.times_s[-1])
        seg = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, self.times_s.size - 2)
        dur = self.times_s[seg + 1] - self.times_s[seg]
        return seg, (t - self.times_s[seg]) / dur, dur

    def _wobble(self, times: NDArray[np.float64], derivative: bool) -> NDArray[np.float64] | None:
        if self.wobble_amplitude_m is None:
            return None
        arg = (
            self.wobble_omega_rad_s[None] * times[:, None, None, None] + self.wobble_phase_rad[None]
        )
        if derivative:
            terms = self.wobble_amplitude_m * self.wobble_omega_rad_s * np.cos(arg)
        else:
            terms = self.wobble_amplitude_m * np.sin(arg)
        return terms.sum(axis=-1)

    def positions_at(self, times_s: ArrayLike) -> NDArray[np.float64]:
        """(T, N, m) positions (m) at ``times_s`` (T,) seconds."""
        times = np.atleast_1d(np.asarray(times_s, dtype=np.float64)).ravel()
        frames = self.keyframes_m
        if frames.shape[0] == 1:
            pos = np.broadcast_to(frames[0], (times.size, *frames.shape[1:])).copy()
        elif self._pchip is not None:
            pos = self._pchip(np.clip(times, self.times_s[0], self.times_s[-1]))
        else:
            seg, tau, _ = self._segments(times)
            s = tau if self.interpolation == "linear" else min_jerk(tau)[0]
            pos = frames[seg] + s[:, None, None] * (frames[seg + 1] - frames[seg])
        wobble = self._wobble(times, derivative=False)
        return pos if wobble is None else pos + wobble

    def velocities_at(self, times_s: ArrayLike) -> NDArray[np.float64]:
        """(T, N, m) velocities (m/s) at ``times_s``; zero while holding outside the keyframes.

        For ``linear`` interpolation the velocity at a keyframe is that of the segment
        starting there.
        """
        times = np.atleast_1d(np.asarray(times_s, dtype=np.float64)).ravel()
        frames = self.keyframes_m
        inside = (times >= self.times_s[0]) & (times <= self.times_s[-1])
        if frames.shape[0] == 1:
            vel = np.zeros((times.size, *frames.shape[1:]))
        elif self._pchip is not None:
            vel = self._pchip.derivative()(np.clip(times, self.times_s[0], self.times_s[-1]))
            vel = np.where(inside[:, None, None], vel, 0.0)
        else:
            seg, tau, dur = self._segments(times)
            ds = np.ones_like(tau) if self.interpolation == "linear" else min_jerk(tau)[1]
            rate = np.where(inside, ds / dur, 0.0)
            vel = rate[:, None, None] * (frames[seg + 1] - frames[seg])
        wobble = self._wobble(times, derivative=True)
        return vel if wobble is None else vel + wobble

    def geodetic_at(self, times_s: ArrayLike) -> NDArray[np.float64]:
        """(T, N, 3) latitude (deg), longitude (deg), altitude (m) at ``times_s``.

        Altitude is z for 3-D trajectories and :attr:`altitude_m` for 2-D ones.
        """
        pos = self.positions_at(times_s)
        return enu_to_geodetic(
            pos,
            self.origin_lat_deg,
            self.origin_lon_deg,
            self.altitude_m if self.dimension == 2 else 0.0,
        )


def static_trajectory(positions_m: ArrayLike, **kwargs) -> KeyframeTrajectory:
    """Robots that stay at ``positions_m`` (N, m) forever."""
    pos = np.asarray(positions_m, dtype=np.float64)
    return KeyframeTrajectory(np.zeros(1), pos[None], "linear", **kwargs)


# -------------------------------------------------------------------- geometry


def _signed_area(poly: NDArray[np.float64]) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _is_convex_ccw(poly: NDArray[np.float64]) -> bool:
    edges = np.roll(poly, -1, axis=0) - poly
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    return bool(np.all(cross > 0))


def _inward_normals(poly: NDArray[np.float64]) -> NDArray[np.float64]:
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)  # left normals of a CCW polygon
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _depth_inside(points: NDArray[np.float64], poly: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P,) distance from each point to the nearest edge line of a convex CCW polygon (<0 out)."""
    normals = _inward_normals(poly)
    return np.min(np.einsum("pkd,kd->pk", points[:, None, :] - poly[None], normals), axis=1)


def inset_convex_polygon(polygon: ArrayLike, margin_m: float) -> NDArray[np.float64]:
    """The convex polygon shrunk by ``margin_m`` (every edge moved inward), CCW.

    Raises ``ValueError`` if the polygon is not convex or the margin swallows it.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    if _signed_area(poly) < 0:
        poly = poly[::-1]
    if not _is_convex_ccw(poly):
        raise ValueError("polygon must be convex")
    if margin_m == 0:
        return poly.copy()
    normals = _inward_normals(poly)
    offsets = np.einsum("kd,kd->k", normals, poly) + margin_m
    prev = np.roll(np.arange(poly.shape[0]), 1)
    out = np.empty_like(poly)
    for k in range(poly.shape[0]):  # K ≈ 4 vertices: tiny 2×2 solves
        mat = np.stack([normals[prev[k]], normals[k]])
        out[k] = np.linalg.solve(mat, [offsets[prev[k]], offsets[k]])
    # Too large a margin makes the offset lines cross: the "inset" pokes out again.
    too_shallow = np.any(_depth_inside(out, poly) < margin_m - 1e-9 * max(1.0, margin_m))
    if too_shallow or not _is_convex_ccw(out) or _signed_area(out) <= 0:
        raise ValueError(f"a margin of {margin_m:g} m leaves nothing of the polygon")
    return out


def lanzarote_geofence_enu(origin_lat_deg: float, origin_lon_deg: float) -> NDArray[np.float64]:
    """(4, 2) the field geofence in local (east, north) metres about an origin, CCW."""
    poly = geodetic_to_enu(LANZAROTE_GEOFENCE_LATLON, origin_lat_deg, origin_lon_deg)
    return poly if _signed_area(poly) > 0 else poly[::-1]


# ----------------------------------------------------------------- field study


def _formation(n: int, side_m: float, angle_rad: float) -> NDArray[np.float64]:
    """(n, 2) offsets of a regular n-gon with the given side, rotated by ``angle_rad``."""
    if n == 1:
        return np.zeros((1, 2))
    radius = side_m / (2.0 * math.sin(math.pi / n)) if n > 2 else side_m / 2.0
    ang = angle_rad + 2.0 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _farthest_points(candidates: NDArray[np.float64], count: int, first: int) -> NDArray[np.int64]:
    chosen = [first]
    dist = np.linalg.norm(candidates - candidates[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(candidates - candidates[nxt], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def field_study_trajectory(
    n_robots: int = 3,
    duration_s: float = 350.0,
    *,
    rng: np.random.Generator | int = 0,
    origin_lat_deg: float = 29.067899,
    origin_lon_deg: float = -13.662235,
    altitude_m: float = 10.0,
    max_speed_mps: float = 3.0,
    min_distance_m: float = 10.0,
    geofence_margin_m: float = 10.0,
    altitude_step_m: float = 3.0,
    hover_s: float = 15.0,
    wobble_m: float = 1.0,
    waypoints_latlon: ArrayLike | None = None,
) -> KeyframeTrajectory:
    """A synthetic, seeded re-creation of the paper's ~350 s manual flight (3-D).

    The flight alternates *regroup* (a regular polygon of side ``min_distance_m`` at a
    formation site) and *spread* (robots at far-apart corners of the geofence inset by
    ``geofence_margin_m``: the first spread takes the farthest-apart corners, later
    ones far or random sites), with a hover of ~``hover_s`` after each move. Moves are
    straight minimum-jerk segments timed so that the peak ground speed, drift included,
    stays ≤ ``max_speed_mps``. Robot k flies at ``altitude_m + k·altitude_step_m``.
    Drift: per robot and horizontal axis two sinusoids (periods 20–40 s) of total
    amplitude ``wobble_m``. Keyframes continue until ``duration_s`` is covered.

    Args:
        waypoints_latlon: optional (P, 2) extra formation/spread sites (lat, lon);
            default: the ten field targets of ``swarmlink.datasets.lanzarote_waypoints``.

    Raises:
        ValueError: when the parameters cannot fit the geofence or the speed bound.
    """
    from swarmlink.datasets import lanzarote_waypoints

    if not 1 <= n_robots <= FIELD_STUDY_MAX_ROBOTS:
        raise ValueError(f"n_robots must be in 1..{FIELD_STUDY_MAX_ROBOTS}, got {n_robots}")
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    jitter_m = 0.25 * geofence_margin_m
    drift_reach_m = math.sqrt(2.0) * wobble_m
    if jitter_m + drift_reach_m > geofence_margin_m + 1e-12:
        raise ValueError(
            f"geofence_margin_m = {geofence_margin_m:g} is too small for wobble_m = "
            f"{wobble_m:g}: need margin ≥ {drift_reach_m / 0.75:.3g} m"
        )
    n_waves = 2
    periods = gen.uniform(20.0, 40.0, size=(n_robots, 2, n_waves))
    omega = 2.0 * math.pi / periods
    amplitude = np.full((n_robots, 2, n_waves), wobble_m / n_waves)
    wave_phase = gen.uniform(0.0, 2.0 * math.pi, size=(n_robots, 2, n_waves))
    # ‖drift velocity‖ ≤ √(Σ_axes (Σ_j A ω)²): subtract it from the move speed budget.
    drift_speed = float(np.max(np.sqrt(np.sum(np.sum(amplitude * omega, axis=2) ** 2, axis=1))))
    move_speed = max_speed_mps - drift_speed
    if move_speed < 0.2 * max_speed_mps:
        raise ValueError(
            f"wobble_m = {wobble_m:g} leaves too little of max_speed_mps = {max_speed_mps:g}"
        )

    fence = lanzarote_geofence_enu(origin_lat_deg, origin_lon_deg)
    inner = inset_convex_polygon(fence, geofence_margin_m)
    centre = inner.mean(axis=0)
    mids = 0.5 * (inner + np.roll(inner, -1, axis=0))
    wp = lanzarote_waypoints()[:, [2, 1]] if waypoints_latlon is None else waypoints_latlon
    wp_enu = geodetic_to_enu(np.asarray(wp, dtype=np.float64), origin_lat_deg, origin_lon_deg)
    wp_enu = wp_enu[_depth_inside(wp_enu, inner) >= 0]
    spread_sites = np.vstack([inner, mids, centre[None], wp_enu])

    form_radius = _formation(n_robots, min_distance_m, 0.0)
    form_radius_m = float(np.max(np.linalg.norm(form_radius, axis=1)))
    # Formation sites: the field targets, the centre, and vertices pulled inward enough.
    pulled = inner + (centre - inner) * 0.35
    site_pool = np.vstack([centre[None], pulled, wp_enu])
    form_sites = site_pool[_depth_inside(site_pool, inner) >= form_radius_m]
    if form_sites.shape[0] == 0:
        raise ValueError(
            f"no room for a {n_robots}-robot formation of side {min_distance_m:g} m inside "
            "the geofence"
        )

    def regroup_targets(previous_site: int | None) -> tuple[NDArray[np.float64], int]:
        choices = [k for k in range(form_sites.shape[0]) if k != previous_site]
        site = int(gen.choice(choices)) if choices else 0
        offsets = _formation(n_robots, min_distance_m, gen.uniform(0.0, 2.0 * math.pi))
        return form_sites[site] + offsets, site

    def spread_targets(far: bool) -> NDArray[np.float64]:
        if far or spread_sites.shape[0] < n_robots:
            idx = _farthest_points(spread_sites, n_robots, int(gen.integers(inner.shape[0])))
        else:
            for _ in range(100):
                idx = gen.choice(spread_sites.shape[0], size=n_robots, replace=False)
                pts = spread_sites[idx]
                gaps = np.linalg.norm(pts[:, None] - pts[None], axis=2)
                if n_robots == 1 or gaps[np.triu_indices(n_robots, 1)].min() >= 3 * min_distance_m:
                    break
            else:
                idx = _farthest_points(spread_sites, n_robots, 0)
        radius = jitter_m * np.sqrt(gen.uniform(size=n_robots))
        angle = gen.uniform(0.0, 2.0 * math.pi, size=n_robots)
        return spread_sites[idx] + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)

    start, site = regroup_targets(None)
    times = [0.0]
    frames = [start]
    t = 0.0

    def hover(current: NDArray[np.float64]) -> None:
        nonlocal t
        if hover_s > 0:
            t = round(t + max(round(hover_s * gen.uniform(0.6, 1.4), 1), 0.1), 1)
            times.append(t)
            frames.append(current)

    def move(current: NDArray[np.float64], goals: NDArray[np.float64]) -> NDArray[np.float64]:
        nonlocal t
        from scipy.optimize import linear_sum_assignment  # the field flight's generator only

        cost = np.sum((current[:, None, :] - goals[None, :, :]) ** 2, axis=2)
        rows, cols = linear_sum_assignment(cost)
        assigned = np.empty_like(goals)
        assigned[rows] = goals[cols]
        longest = float(np.max(np.linalg.norm(assigned - current, axis=1)))
        step = max(MIN_JERK_PEAK_SPEED_FACTOR * longest / move_speed, 4.0)
        t = round(t + math.ceil(step * 10.0) / 10.0, 1)
        times.append(t)
        frames.append(assigned)
        return assigned

    current = start
    hover(current)
    phase = 0
    while t < duration_s:
        if phase % 2 == 0:
            current = move(current, spread_targets(far=phase == 0 or gen.uniform() < 0.5))
        else:
            goals, site = regroup_targets(site)
            current = move(current, goals)
        hover(current)
        phase += 1
    keyframes_xy = np.asarray(frames)
    z = altitude_m + altitude_step_m * np.arange(n_robots, dtype=np.float64)
    keyframes = np.concatenate(
        [keyframes_xy, np.broadcast_to(z[None, :, None], (*keyframes_xy.shape[:2], 1))], axis=2
    )
    zeros = np.zeros((n_robots, 1, n_waves))
    return KeyframeTrajectory(
        np.asarray(times),
        keyframes,
        "min_jerk",
        wobble_amplitude_m=np.concatenate([amplitude, zeros], axis=1),
        wobble_omega_rad_s=np.concatenate([omega, zeros + 1.0], axis=1),
        wobble_phase_rad=np.concatenate([wave_phase, zeros], axis=1),
        origin_lat_deg=origin_lat_deg,
        origin_lon_deg=origin_lon_deg,
    )


def trajectory_from_scenario(
    scenario: Scenario, initial_m: ArrayLike | None = None
) -> KeyframeTrajectory:
    """The scenario's scripted trajectory, in its dimension (``positions_at`` → (T, N, m)).

    ``static`` uses ``initial_m`` (default :func:`~swarmlink.sim.scenario.initial_positions`);
    ``field-study`` draws from stream ``"trajectory"`` of ``trajectory.seed`` (else the
    scenario seed) and, in 2-D, drops z.
    """
    traj, robots = scenario.trajectory, scenario.robots
    geo = {
        "origin_lat_deg": robots.geo_origin[0],
        "origin_lon_deg": robots.geo_origin[1],
    }
    if traj.kind == "static":
        pos = initial_positions(scenario) if initial_m is None else np.asarray(initial_m, float)
        return static_trajectory(pos, altitude_m=robots.altitude_m, **geo)
    if traj.kind == "waypoints":
        return KeyframeTrajectory(
            np.asarray(traj.keyframe_times_s, dtype=np.float64),
            np.asarray(traj.keyframes_m, dtype=np.float64),
            traj.interpolation,
            altitude_m=robots.altitude_m,
            **geo,
        )
    seed = scenario.seed if traj.seed is None else traj.seed
    flight = field_study_trajectory(
        robots.count,
        scenario.duration_s,
        rng=stream_rng(seed, "trajectory"),
        altitude_m=robots.altitude_m,
        max_speed_mps=traj.max_speed_mps,
        min_distance_m=traj.min_distance_m,
        geofence_margin_m=traj.geofence_margin_m,
        altitude_step_m=traj.altitude_step_m,
        hover_s=traj.hover_s,
        wobble_m=traj.wobble_m,
        **geo,
    )
    if robots.dimension == 3:
        return flight
    return KeyframeTrajectory(
        flight.times_s,
        flight.keyframes_m[:, :, :2],
        flight.interpolation,
        flight.wobble_amplitude_m[:, :2],
        flight.wobble_omega_rad_s[:, :2],
        flight.wobble_phase_rad[:, :2],
        altitude_m=robots.altitude_m,
        **geo,
    )
