"""Lennard-Jones coverage term u_LJ (SPEC §6; MIST Lab Buzz/ROSBuzz form).

    u_LJ,i = Σ_{n∈N(i)} m(d_in) (p_n − p_i)/d_in,
    m(d)   = −(ι/d)·[(δ/d)^a − (δ/d)^b],   a > b > 0,

zero at the target spacing d = δ, negative (repulsive) closer, positive (attractive)
farther. It is the negative gradient of the pair potential
``U(d) = ι·[(δ/d)^a / a − (δ/d)^b / b]`` (``m = U'``), minimal at d = δ. Needs only
1-hop range and bearing, passed as per-edge offsets ``p_n − p_i`` as perceived.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.graph import _segment_sum_reference
from swarmlink.law.connectivity import (
    _check_star,
    _check_star_reference,
    _norm_and_unit_reference,
    _row_norm_unit,
)

__all__ = [
    "DEFAULT_MIN_DISTANCE_FRACTION",
    "coverage_control",
    "lennard_jones_magnitude",
    "lennard_jones_potential",
]

#: Default floor on the distance used for the force magnitude, as a fraction of δ.
DEFAULT_MIN_DISTANCE_FRACTION = 1e-3
# Largest pair-force magnitude we accept at the distance floor, so sums stay finite.
_MAX_MAGNITUDE = 1e200


def _check_lj(a: float, b: float, delta_m: float, iota: float) -> None:
    if not (np.isfinite(a) and np.isfinite(b) and a > b > 0):
        raise ValueError(f"Lennard-Jones exponents need a > b > 0 (finite), got a={a}, b={b}")
    if not (np.isfinite(delta_m) and delta_m > 0):
        raise ValueError(f"delta_m (target spacing) must be finite and > 0, got {delta_m}")
    if not (np.isfinite(iota) and iota >= 0):
        raise ValueError(f"iota (strength) must be finite and >= 0, got {iota}")


def _check_distance(distance_m: ArrayLike) -> NDArray[np.float64]:
    d = np.asarray(distance_m, dtype=np.float64)
    if np.any(np.isnan(d)) or np.any(d <= 0):
        raise ValueError("distance_m must be > 0 (and not NaN); the pair force is singular at 0")
    return d


def lennard_jones_magnitude(
    distance_m: ArrayLike,
    a: float = 4.0,
    b: float = 2.0,
    delta_m: float = 8.0,
    iota: float = 30.0,
) -> NDArray[np.float64]:
    """Signed pair-force magnitude ``m(d) = −(ι/d)·[(δ/d)^a − (δ/d)^b]`` (positive = attract).

    Args:
        distance_m: distances d > 0 in metres, any shape.
        a, b: exponents, a > b > 0 (4, 2: Buzz form; 12, 6: classic LJ).
        delta_m: target spacing δ in metres (force is exactly 0 there).
        iota: strength ι ≥ 0.

    Returns:
        Same shape as ``distance_m``. Tiny distances may give ``−inf`` (never NaN);
        :func:`coverage_control` floors the distance to stay finite.
    """
    _check_lj(a, b, delta_m, iota)
    d = _check_distance(distance_m)
    ratio = delta_m / d
    # (δ/d)^b·((δ/d)^(a−b) − 1) avoids inf − inf when both powers overflow.
    with np.errstate(over="ignore", invalid="ignore"):
        bracket = np.power(ratio, b) * (np.power(ratio, a - b) - 1.0)
        mag = -(iota / d) * bracket
    return np.where(bracket == 0.0, 0.0, mag)


def lennard_jones_potential(
    distance_m: ArrayLike,
    a: float = 4.0,
    b: float = 2.0,
    delta_m: float = 8.0,
    iota: float = 30.0,
) -> NDArray[np.float64]:
    """Pair potential ``U(d) = ι·[(δ/d)^a / a − (δ/d)^b / b]`` with ``U' = m`` (see module doc).

    ``u_LJ,i = −∇_{p_i} Σ_n U(‖p_n − p_i‖)``; minimum ``ι(1/a − 1/b)`` at d = δ.
    """
    _check_lj(a, b, delta_m, iota)
    d = _check_distance(distance_m)
    ratio = delta_m / d
    with np.errstate(over="ignore"):
        return iota * (np.power(ratio, a) / a - np.power(ratio, b) / b)


def coverage_control(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    n_receivers: int,
    a: float = 4.0,
    b: float = 2.0,
    delta_m: float = 8.0,
    iota: float = 30.0,
    *,
    min_distance_m: float | None = None,
) -> NDArray[np.float64]:
    """Coverage term ``u_LJ,i = Σ_n m(d_in)(p_n − p_i)/d_in`` per receiver.

    Args:
        receiver: (E,) local receiver index in ``[0, n_receivers)``.
        offsets_m: (E, m) ``p_n − p_i`` as the receiver perceives it (metres, m = 2, 3).
        n_receivers: number of local robots.
        a, b, delta_m, iota: see :func:`lennard_jones_magnitude` (defaults: ROSBuzz,
            δ = 8 m, ι = 30).
        min_distance_m: the magnitude is evaluated at ``max(d, min_distance_m)`` so a
            nearly coincident neighbour gives a huge but finite push (saturation then
            bounds it). Default ``1e-3·δ``.

    Returns:
        (n_receivers, m). A neighbour at exactly zero offset has no bearing and
        contributes nothing (we will not invent a direction); a receiver with no edges
        gets zeros.
    """
    rec, off = _check_star(receiver, offsets_m, n_receivers)
    floor = _checked_floor(a, b, delta_m, iota, min_distance_m)
    out = np.zeros((n_receivers, off.shape[1]))
    if rec.size == 0:
        return out
    # The two powers are numpy's (its SIMD pow need not match libm's bit for bit); the
    # rest is two compiled passes with the operations of the reference in its order.
    dist, unit, ratio = _coverage_geometry(off, float(floor), float(delta_m))
    with np.errstate(over="ignore", invalid="ignore"):
        power_b = np.power(ratio, b)
        power_ab = np.power(ratio, a - b, out=ratio)
    _coverage_sum(rec, dist, unit, power_b, power_ab, float(iota), float(floor), out)
    return out


@lru_cache(maxsize=64)
def _checked_floor(
    a: float, b: float, delta_m: float, iota: float, min_distance_m: float | None
) -> float:
    """The distance floor of :func:`coverage_control`, after checking the parameters
    (cached: the law calls it every step with the same ones)."""
    _check_lj(a, b, delta_m, iota)
    floor = DEFAULT_MIN_DISTANCE_FRACTION * delta_m if min_distance_m is None else min_distance_m
    if not (np.isfinite(floor) and floor > 0):
        raise ValueError(f"min_distance_m must be finite and > 0, got {min_distance_m}")
    if not abs(float(lennard_jones_magnitude(floor, a, b, delta_m, iota))) <= _MAX_MAGNITUDE:
        raise ValueError(
            f"min_distance_m={floor} is too small for a={a}: the force there overflows"
        )
    return floor


def _coverage_control_reference(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    n_receivers: int,
    a: float = 4.0,
    b: float = 2.0,
    delta_m: float = 8.0,
    iota: float = 30.0,
    *,
    min_distance_m: float | None = None,
) -> NDArray[np.float64]:
    """:func:`coverage_control` in plain numpy: the reference its compiled kernels are
    tested against bit for bit."""
    rec, off = _check_star_reference(receiver, offsets_m, n_receivers)
    _check_lj(a, b, delta_m, iota)
    floor = DEFAULT_MIN_DISTANCE_FRACTION * delta_m if min_distance_m is None else min_distance_m
    if not (np.isfinite(floor) and floor > 0):
        raise ValueError(f"min_distance_m must be finite and > 0, got {min_distance_m}")
    if not abs(float(lennard_jones_magnitude(floor, a, b, delta_m, iota))) <= _MAX_MAGNITUDE:
        raise ValueError(
            f"min_distance_m={floor} is too small for a={a}: the force there overflows"
        )
    # Unit vectors first: dividing the huge magnitude by a tiny distance could overflow.
    dist, unit = _norm_and_unit_reference(off)
    has_bearing = dist > 0
    mag = lennard_jones_magnitude(np.maximum(dist, floor), a, b, delta_m, iota)
    per_edge = np.where(has_bearing, mag, 0.0)[:, None] * unit
    return _segment_sum_reference(per_edge, rec, n_receivers)


@numba.njit(cache=True, error_model="numpy")
def _coverage_geometry(off, floor, delta_m):  # pragma: no cover - compiled
    """(dist, unit, δ/max(dist, floor)) per edge (see :func:`_norm_and_unit`)."""
    n_e = off.shape[0]
    dist = np.empty(n_e)
    unit = np.empty(off.shape)
    ratio = np.empty(n_e)
    for e in range(n_e):
        d = _row_norm_unit(off, e, unit)
        dist[e] = d
        ratio[e] = delta_m / (d if d >= floor else floor)
    return dist, unit, ratio


@numba.njit(cache=True, error_model="numpy")
def _coverage_sum(
    rec, dist, unit, power_b, power_ab, iota, floor, out
):  # pragma: no cover - compiled
    """``out[i] += m(d)·unit`` in edge order, m as :func:`lennard_jones_magnitude`
    evaluates it (0 where the bracket is 0 or the offset is zero)."""
    m = unit.shape[1]
    for e in range(rec.size):
        d = dist[e]
        if not d > 0:
            mag = 0.0
        else:
            bracket = power_b[e] * (power_ab[e] - 1.0)
            if bracket == 0.0:
                mag = 0.0
            else:
                mag = -(iota / (d if d >= floor else floor)) * bracket
        r = rec[e]
        for c in range(m):
            out[r, c] += mag * unit[e, c]
