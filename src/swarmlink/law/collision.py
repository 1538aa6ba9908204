"""Collision-avoidance term u_ca (Ghedini et al.'s reference MATLAB, SPEC §11).

For every neighbour robot or static obstacle point ``j`` closer than the radius R
(``d_ij = ‖p_j − p_i‖``):

    u_ca,i = gain · Σ_{0 < d_ij < R} (R³/d_ij − d_ij²)(p_i − p_j)
           = gain · Σ_{0 < d_ij < R} (R³ − d_ij³) · (p_i − p_j)/d_ij,

a push straight away from ``j`` whose magnitude ``gain·(R³ − d³)`` falls from
``gain·R³`` at contact to exactly 0 at d = R (and stays 0 beyond). Source: the public
``Cinaraghedini/adaptive-topology`` code, ``matlab/general/collisionAvoidance_controller.m``
(there ``K = d² − R³/d`` and ``u_i −= K (p_i − p_j)``, R = ``param.minDistObstacle`` = 2 m,
robots and the obstacle points of ``obstacles.mat`` treated alike; the combined law
multiplies the sum by ``param.gainCollisionAvoidance``). It is the negative gradient of
the pair potential ``U(d) = gain·(3R⁴/4 − R³d + d⁴/4)`` (``U(R) = U'(R) = 0``).

Units: the sum is in m³ times ``gain``; with gain in 1/(m²·s) it is a velocity (m/s).
A neighbour or obstacle at exactly zero offset has no bearing and contributes nothing
(the MATLAB code yields NaN there); we never invent a direction, which keeps the term
rotation-equivariant. Kernels take items grouped by receiver, like the rest of
:mod:`swarmlink.law`; one robot's view is the same call on its own star.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from swarmlink.graph import segment_sum
from swarmlink.law.connectivity import _check_star, _norm_and_unit

__all__ = [
    "DEFAULT_COLLISION_RADIUS_M",
    "collision_avoidance",
    "obstacle_offsets",
]

#: Ghedini's ``param.minDistObstacle``: robots and obstacles closer than this repel (m).
DEFAULT_COLLISION_RADIUS_M = 2.0
# Largest per-item push gain·R³ we accept, so sums over many items stay finite.
_MAX_PEAK = 1e200


def _check_radius_gain(radius_m: float, gain: float) -> None:
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be finite and > 0, got {radius_m}")
    if not (np.isfinite(gain) and gain >= 0):
        raise ValueError(f"gain must be finite and >= 0, got {gain}")
    with np.errstate(over="ignore"):
        peak = np.float64(gain) * np.float64(radius_m) ** 3
    if not peak <= _MAX_PEAK:
        raise ValueError(f"gain·radius_m³ overflows (gain={gain}, radius_m={radius_m})")


def _repulsion(offsets: NDArray[np.float64], radius_m: float, gain: float) -> NDArray[np.float64]:
    """(E, m) per-item push ``gain·(R³ − d³)·(−offset/d)`` for 0 < d < R, else 0."""
    dist, unit = _norm_and_unit(offsets)
    inside = (dist > 0) & (dist < radius_m)
    r = float(radius_m)
    # R³ − d³ = (R − d)(R² + Rd + d²): no cancellation near d = R, exactly 0 there.
    mag = np.where(inside, gain * (r - dist) * (r * r + r * dist + dist * dist), 0.0)
    return -mag[:, None] * unit


def collision_avoidance(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    n_receivers: int,
    *,
    radius_m: float = DEFAULT_COLLISION_RADIUS_M,
    gain: float = 1.0,
    obstacle_receiver: ArrayLike | None = None,
    obstacle_offsets_m: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Repulsion ``u_ca,i = gain·Σ_{d<R} (R³ − d³)(p_i − p_j)/d`` per receiver (module doc).

    Args:
        receiver: (E,) local receiver index in ``[0, n_receivers)`` of each robot edge.
        offsets_m: (E, m) ``p_neighbour − p_receiver`` as the receiver perceives it
            (metres, m = 2 or 3).
        n_receivers: number of local robots.
        radius_m: R > 0 in metres; items at d ≥ R contribute exactly 0 (Ghedini: 2 m).
        gain: ≥ 0, multiplies the sum (Ghedini's ``gainCollisionAvoidance``).
        obstacle_receiver: (K,) receiver index of each static obstacle point it senses,
            in ``[0, n_receivers)``; give it together with ``obstacle_offsets_m``.
        obstacle_offsets_m: (K, m) ``p_obstacle − p_receiver`` (metres), e.g. from
            :func:`obstacle_offsets`. Obstacles repel with the same formula.

    Returns:
        (n_receivers, m) velocity contribution; at most ``gain·R³`` per item, so always
        finite. Receivers with nothing within R, and items at zero offset, give zeros.
        The robot sum is accumulated first (edge order), then the obstacle sum.
    """
    rec, off = _check_star(receiver, offsets_m, n_receivers)
    _check_radius_gain(radius_m, gain)
    out = segment_sum(_repulsion(off, radius_m, gain), rec, n_receivers)
    if (obstacle_receiver is None) != (obstacle_offsets_m is None):
        raise ValueError("give both obstacle_receiver and obstacle_offsets_m, or neither")
    if obstacle_receiver is None:
        return out
    try:
        obs_rec, obs_off = _check_star(obstacle_receiver, obstacle_offsets_m, n_receivers)
    except ValueError as err:
        raise ValueError(f"obstacles: {err}") from None
    if obs_off.shape[1] != off.shape[1]:
        raise ValueError(
            f"obstacle_offsets_m has dimension {obs_off.shape[1]} but offsets_m has {off.shape[1]}"
        )
    return out + segment_sum(_repulsion(obs_off, radius_m, gain), obs_rec, n_receivers)


def obstacle_offsets(
    positions_m: ArrayLike,
    obstacles_m: ArrayLike,
    radius_m: float = DEFAULT_COLLISION_RADIUS_M,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Obstacle points within ``radius_m`` of each robot, grouped by receiver.

    Args:
        positions_m: (n, m) robot positions (metres, m = 2 or 3).
        obstacles_m: (K, m) static obstacle points (metres), e.g.
            :func:`swarmlink.datasets.ghedini_obstacles`.
        radius_m: sensing radius R > 0 (metres); points at distance ≤ R are kept.

    Returns:
        ``(receiver, offsets)``: (E,) int64 robot index, non-decreasing, and (E, m)
        ``p_obstacle − p_robot``, sorted by (robot, obstacle index). Ready for the
        ``obstacle_receiver`` / ``obstacle_offsets_m`` arguments of
        :func:`collision_avoidance` (ground-truth offsets; add perception noise outside).
    """
    pos = np.asarray(positions_m, dtype=np.float64)
    obs = np.asarray(obstacles_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"positions_m must be (n, m) with m = 2 or 3, got shape {pos.shape}")
    if obs.ndim != 2 or obs.shape[1] != pos.shape[1]:
        raise ValueError(
            f"obstacles_m must be (K, {pos.shape[1]}) like positions_m, got shape {obs.shape}"
        )
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(obs))):
        raise ValueError("positions_m and obstacles_m must be finite")
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be finite and > 0, got {radius_m}")
    if pos.shape[0] == 0 or obs.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, pos.shape[1]))
    hits = cKDTree(obs).query_ball_point(pos, r=float(radius_m))
    counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=pos.shape[0])
    rec = np.repeat(np.arange(pos.shape[0], dtype=np.int64), counts)
    if rec.size == 0:
        return rec, np.zeros((0, pos.shape[1]))
    idx = np.concatenate([np.sort(np.asarray(h, dtype=np.int64)) for h in hits])
    return rec, obs[idx] - pos[rec]
