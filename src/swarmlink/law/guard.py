"""Link guard: what a robot does when its λ2 estimate is not valid (issue 7, item 5).

A robot whose estimator reports its view incomplete or unsettled (start-up, a flood still
arriving, robots failing or joining, heavy loss, a Fiedler sign flip) must not act on it.
Instead it keeps moving under its other terms, but never in a way that stretches a link it
currently has beyond a safe radius: for every neighbour ``j`` farther than
``guard_radius_m`` its velocity must satisfy ``u_i · e_ij ≥ 0`` (``e_ij`` the unit vector
from i to j), i.e. it may not move away from j. If both ends of a link guard it, the
link's length cannot grow (to first order) once it exceeds the guard radius, so a
connected swarm of guarding robots stays connected; a link shorter than the guard radius
may grow up to it.

The velocity is projected onto the intersection of those half-spaces by repeated
projection on the most violated constraint; if a violation remains after ``passes``
projections (constraints pointing in opposite directions), the robot stops.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.law.connectivity import _check_star

__all__ = ["link_guard"]


def link_guard(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    velocity_mps: ArrayLike,
    n_receivers: int,
    guard_radius_m: float,
    active: ArrayLike | None = None,
    passes: int = 4,
) -> NDArray[np.float64]:
    """(n, m) velocities with no component away from any neighbour beyond the radius.

    Args:
        receiver: (E,) local receiver index of each believed link.
        offsets_m: (E, m) ``p_j − p_i`` as robot i perceives it.
        velocity_mps: (n, m) the robots' commands.
        n_receivers: n.
        guard_radius_m: links longer than this may not be stretched.
        active: (n,) robots the guard applies to (default all); others are unchanged.
        passes: projections per robot before it stops instead.
    """
    rec, off = _check_star(receiver, offsets_m, n_receivers)
    vel = np.array(velocity_mps, dtype=np.float64)
    if vel.shape != (n_receivers, off.shape[1]):
        raise ValueError(f"velocity_mps must be ({n_receivers}, {off.shape[1]}), got {vel.shape}")
    if not guard_radius_m >= 0:
        raise ValueError(f"guard_radius_m must be ≥ 0, got {guard_radius_m}")
    act = np.ones(n_receivers, dtype=bool) if active is None else np.asarray(active, bool)
    dist = np.linalg.norm(off, axis=1)
    edge = act[rec] & (dist > guard_radius_m) & (dist > 0)
    if not edge.any():
        return vel
    rec, unit = rec[edge], off[edge] / dist[edge, None]
    tol = 1e-12
    for _ in range(passes):
        dot = np.einsum("em,em->e", vel[rec], unit)
        worst = np.full(n_receivers, np.inf)
        np.minimum.at(worst, rec, dot)
        bad = worst < -tol
        if not bad.any():
            return vel
        # The most violated constraint of each robot (first edge attaining the minimum).
        hit = bad[rec] & (dot == worst[rec])
        first = np.flatnonzero(hit)
        first = first[np.unique(rec[first], return_index=True)[1]]
        r = rec[first]
        vel[r] -= (dot[first])[:, None] * unit[first]
    dot = np.einsum("em,em->e", vel[rec], unit)
    still = np.zeros(n_receivers, dtype=bool)
    np.logical_or.at(still, rec, dot < -1e-9)
    vel[still] = 0.0
    return vel
