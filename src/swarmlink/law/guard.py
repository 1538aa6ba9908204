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

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.law.connectivity import _check_star, _check_star_reference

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
    vel, act = _check_guard_inputs(off, velocity_mps, n_receivers, guard_radius_m, active)
    if off.shape[1] != 2 or vel.shape[0] == 0 or act.shape != (n_receivers,):
        # 3-D stays in numpy: einsum's 3-term dot is not summed left to right, so a
        # compiled copy would not round the same.
        return _guard_numpy(rec, off, vel, n_receivers, guard_radius_m, act, passes)
    _guard_kernel_2d(rec, off, vel, act, float(guard_radius_m), int(passes))
    return vel


def _check_guard_inputs(off, velocity_mps, n_receivers, guard_radius_m, active):
    """(velocity copy, active mask) after the checks of :func:`link_guard`."""
    vel = np.array(velocity_mps, dtype=np.float64)
    if vel.shape != (n_receivers, off.shape[1]):
        raise ValueError(f"velocity_mps must be ({n_receivers}, {off.shape[1]}), got {vel.shape}")
    if not guard_radius_m >= 0:
        raise ValueError(f"guard_radius_m must be ≥ 0, got {guard_radius_m}")
    act = np.ones(n_receivers, dtype=bool) if active is None else np.asarray(active, bool)
    return vel, act


def _link_guard_reference(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    velocity_mps: ArrayLike,
    n_receivers: int,
    guard_radius_m: float,
    active: ArrayLike | None = None,
    passes: int = 4,
) -> NDArray[np.float64]:
    """:func:`link_guard` in plain numpy: the reference its compiled kernel is tested
    against bit for bit."""
    rec, off = _check_star_reference(receiver, offsets_m, n_receivers)
    vel, act = _check_guard_inputs(off, velocity_mps, n_receivers, guard_radius_m, active)
    return _guard_numpy(rec, off, vel, n_receivers, guard_radius_m, act, passes)


def _guard_numpy(rec, off, vel, n_receivers, guard_radius_m, act, passes):
    """All robots at once: ``passes`` projections on each robot's most violated
    constraint, then robots still violating one stop (``vel`` is changed in place)."""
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


@numba.njit(cache=True, error_model="numpy")
def _guard_kernel_2d(rec, off, vel, act, radius, passes):  # pragma: no cover - compiled
    """:func:`_guard_numpy` for m = 2, robot by robot (``vel`` changed in place).

    Robots are independent except in one corner: the final stop test runs for every
    robot only when some robot was still violating at every pass, and a robot whose
    dot products include NaN (never projected: ``np.minimum`` gives NaN) can then be
    stopped. ``n_bad[i]`` counts the passes robot i was projected in, so that corner
    is reproduced exactly.
    """
    n = vel.shape[0]
    n_e = rec.size
    tol = 1e-12
    # Guarded edges by robot, in edge order (a stable counting sort).
    count = np.zeros(n + 1, dtype=np.int64)
    ux = np.empty(n_e)
    uy = np.empty(n_e)
    guarded = np.zeros(n_e, dtype=np.bool_)
    any_edge = False
    for e in range(n_e):
        r = rec[e]
        if not act[r]:
            continue
        x = off[e, 0]
        y = off[e, 1]
        d = np.sqrt(x * x + y * y)
        if d > radius and d > 0:
            guarded[e] = True
            ux[e] = x / d
            uy[e] = y / d
            count[r + 1] += 1
            any_edge = True
    if not any_edge:
        return
    for i in range(n):
        count[i + 1] += count[i]
    start = count[:n].copy()
    order = np.empty(count[n], dtype=np.int64)
    for e in range(n_e):
        if guarded[e]:
            r = rec[e]
            order[start[r]] = e
            start[r] += 1
    n_bad = np.zeros(n, dtype=np.int64)
    nan_seen = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        lo = count[i]
        hi = count[i + 1]
        if lo == hi:
            continue
        for _ in range(passes):
            worst = np.inf
            first = -1
            has_nan = False
            vx = vel[i, 0]
            vy = vel[i, 1]
            for k in range(lo, hi):
                e = order[k]
                dot = vx * ux[e] + vy * uy[e]
                if dot != dot:
                    has_nan = True
                elif dot < worst:
                    worst = dot
                    first = e
            if has_nan:
                nan_seen[i] = True
                break
            if not worst < -tol:
                break
            dot = vx * ux[first] + vy * uy[first]
            vel[i, 0] = vx - dot * ux[first]
            vel[i, 1] = vy - dot * uy[first]
            n_bad[i] += 1
    most = 0
    for i in range(n):
        if n_bad[i] > most:
            most = n_bad[i]
    if most < passes:
        return  # the batched loop returned early: nobody is stopped
    for i in range(n):
        if n_bad[i] < passes and not nan_seen[i]:
            continue  # satisfied every constraint (to 1e-12) at some pass
        vx = vel[i, 0]
        vy = vel[i, 1]
        for k in range(count[i], count[i + 1]):
            e = order[k]
            if vx * ux[e] + vy * uy[e] < -1e-9:
                vel[i, 0] = 0.0
                vel[i, 1] = 0.0
                break
