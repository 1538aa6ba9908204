"""Connectivity-maintenance term u_c (SPEC §3; Sabattini et al. 2013, Ghedini et al. 2017).

``V(λ2) = coth(λ2 − ε)``; each robot descends it with its *own* estimates of λ2 and of
the Fiedler vector v:

    u_c,i = −V'(λ̂2,i) · ∂λ2/∂p_i,   ∂λ2/∂p_i = Σ_{j∈N(i)} (∂a_ij/∂p_i) (v̂_i − v̂_j)²,

with ``∂a_ij/∂p_i = a_ij (p_j − p_i)/s²`` for the Gaussian weights of SPEC §2. The
gradient needs only what robot ``i`` perceives of its neighbours (offsets from range and
bearing) and the Fiedler entries they broadcast.

Kernels take edges grouped by receiver: ``receiver`` (E,) local index in
``[0, n_receivers)`` and per-edge payloads aligned with it. One robot's controller is the
same call on its own star with ``n_receivers=1``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.graph import gaussian_weights_gradient, segment_sum

__all__ = [
    "DEFAULT_BELOW_EPSILON_GAIN",
    "connectivity_control",
    "energy_derivative",
    "lambda2_gradient",
]

#: Gain used in place of ``csch²(λ2 − ε)`` when the estimate is at or below ε (and the
#: cap on csch² just above ε). The value 100 is the constant of Ghedini's reference MATLAB.
DEFAULT_BELOW_EPSILON_GAIN = 100.0


def _check_star(
    receiver: ArrayLike, offsets_m: ArrayLike, n_receivers: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Validate a receiver-grouped edge star; returns ``(receiver, offsets)`` as arrays.

    Shared by every kernel in :mod:`swarmlink.law`: ``receiver`` (E,) ints in
    ``[0, n_receivers)``, ``offsets_m`` (E, m) finite with m = 2 or 3.
    """
    if (
        type(n_receivers) is int
        and isinstance(receiver, np.ndarray)
        and isinstance(offsets_m, np.ndarray)
        and receiver.dtype == np.int64
        and offsets_m.dtype == np.float64
        and receiver.ndim == 1
        and offsets_m.ndim == 2
        and offsets_m.shape[1] in (2, 3)
        and offsets_m.shape[0] == receiver.size
        and n_receivers >= 0
        and _star_ok(receiver, offsets_m, n_receivers)
    ):
        # Arrays of the right types: one compiled pass checks indices and finiteness
        # (the hot path of every kernel); anything else gets the checks below, which
        # also name what is wrong.
        return receiver, offsets_m
    return _check_star_reference(receiver, offsets_m, n_receivers)


@numba.njit(cache=True)
def _star_ok(receiver, offsets, n_receivers):  # pragma: no cover - compiled
    """All receivers in ``[0, n_receivers)`` and all offsets finite."""
    m = offsets.shape[1]
    for e in range(receiver.size):
        r = receiver[e]
        if r < 0 or r >= n_receivers:
            return False
        for c in range(m):
            if not np.isfinite(offsets[e, c]):
                return False
    return True


def _check_star_reference(
    receiver: ArrayLike, offsets_m: ArrayLike, n_receivers: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The checks of :func:`_check_star` in numpy, with the error messages."""
    if isinstance(n_receivers, bool) or int(n_receivers) != n_receivers or n_receivers < 0:
        raise ValueError(f"n_receivers must be a non-negative integer, got {n_receivers!r}")
    rec = np.asarray(receiver)
    if rec.ndim != 1:
        raise ValueError(f"receiver must be 1-D (E,), got shape {rec.shape}")
    if rec.size == 0:
        rec = rec.astype(np.int64)
    if not np.issubdtype(rec.dtype, np.integer):
        raise ValueError(f"receiver must hold integer indices, got dtype {rec.dtype}")
    rec = rec.astype(np.int64, copy=False)
    if rec.size and (rec.min() < 0 or rec.max() >= n_receivers):
        raise ValueError(
            f"receiver indices must lie in [0, n_receivers={n_receivers}), "
            f"got range [{rec.min()}, {rec.max()}]"
        )
    off = np.asarray(offsets_m, dtype=np.float64)
    if off.ndim != 2 or off.shape[1] not in (2, 3):
        raise ValueError(f"offsets_m must be (E, m) with m = 2 or 3, got shape {off.shape}")
    if off.shape[0] != rec.size:
        raise ValueError(f"offsets_m has {off.shape[0]} rows but receiver has {rec.size} edges")
    if not np.all(np.isfinite(off)):
        bad = np.flatnonzero(~np.all(np.isfinite(off), axis=1))
        raise ValueError(f"offsets_m must be finite; non-finite rows (edges) {bad[:10].tolist()}")
    return rec, off


def _norm_and_unit(
    vectors: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Row norms and unit rows without under/overflow; zero rows get norm 0, unit 0."""
    if vectors.shape[0] == 0:
        return np.zeros(0), np.zeros_like(vectors)
    if vectors.dtype == np.float64 and vectors.ndim == 2:
        dist = np.empty(vectors.shape[0])
        unit = np.empty(vectors.shape)
        _norm_and_unit_kernel(vectors, dist, unit)
        return dist, unit
    return _norm_and_unit_reference(vectors)


def _norm_and_unit_reference(
    vectors: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The numpy form of :func:`_norm_and_unit` (the compiled kernel's reference)."""
    if vectors.shape[0] == 0:
        return np.zeros(0), np.zeros_like(vectors)
    biggest = np.abs(vectors).max(axis=1)
    nonzero = biggest > 0
    scaled = vectors / np.where(nonzero, biggest, 1.0)[:, None]
    scaled_norm = np.linalg.norm(scaled, axis=1)
    unit = scaled / np.where(nonzero, scaled_norm, 1.0)[:, None]
    return biggest * scaled_norm, unit


@numba.njit(cache=True, error_model="numpy")
def _row_norm_unit(vectors, e, unit):  # pragma: no cover - compiled
    """Row ``e``'s norm, its unit row written to ``unit[e]``: the operations of
    :func:`_norm_and_unit_reference` in its order (largest |entry| with NaN winning as
    in ``np.max``, squares summed left to right as ``np.linalg.norm``)."""
    m = vectors.shape[1]
    big = abs(vectors[e, 0])
    for c in range(1, m):
        a = abs(vectors[e, c])
        if a > big or a != a:
            big = a
    div = big if big > 0 else 1.0
    sq = 0.0
    for c in range(m):
        scaled = vectors[e, c] / div
        unit[e, c] = scaled
        if c == 0:
            sq = scaled * scaled
        else:
            sq += scaled * scaled
    norm = np.sqrt(sq)
    udiv = norm if big > 0 else 1.0
    for c in range(m):
        unit[e, c] = unit[e, c] / udiv
    return big * norm


@numba.njit(cache=True, error_model="numpy")
def _norm_and_unit_kernel(vectors, dist, unit):  # pragma: no cover - compiled
    for e in range(vectors.shape[0]):
        dist[e] = _row_norm_unit(vectors, e, unit)


def _check_per_receiver(name: str, values: ArrayLike, n_receivers: int) -> NDArray[np.float64]:
    """(n_receivers,) finite floats; a scalar is broadcast."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n_receivers, float(arr))
    if arr.shape != (n_receivers,):
        raise ValueError(f"{name} must be a scalar or ({n_receivers},), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr))
        raise ValueError(f"{name} must be finite; non-finite at receivers {bad[:10].tolist()}")
    return arr


def _check_width(width_m: float, comm_range_m: float | None) -> None:
    if not (math.isfinite(width_m) and width_m > 0):
        raise ValueError(f"width_m must be finite and > 0, got {width_m}")
    if comm_range_m is not None and not comm_range_m > 0:
        raise ValueError(f"comm_range_m must be > 0 (or None), got {comm_range_m}")


def energy_derivative(
    lambda2_est: ArrayLike,
    epsilon: float,
    below_epsilon_gain: float = DEFAULT_BELOW_EPSILON_GAIN,
    *,
    dead_zone: float = 0.0,
    cap_above_epsilon: bool = True,
) -> NDArray[np.float64]:
    """Connectivity gain ``−V'(λ2) = csch²(λ2 − ε)``, capped at ``below_epsilon_gain``.

    ``V(λ2) = coth(λ2 − ε)`` is only defined above ε. Like Ghedini's reference code we
    use the constant ``below_epsilon_gain`` (default 100) whenever the estimate is at or
    below ε. We also cap csch² at that same constant just above ε, i.e. the gain is
    ``min(csch²(λ2 − ε), G)`` for λ2 > ε and ``G`` otherwise. Because csch² → ∞ as
    λ2 → ε⁺ the result is continuous in λ2 (it equals G on ``λ2 ≤ ε + asinh(1/√G)``,
    ≈ ε + 0.0998 for G = 100), always finite and positive, and decreasing toward 0 as
    λ2 grows. ``λ2 = +inf`` gives 0.

    Two options reproduce Ghedini's reference code more literally (defaults keep the
    behaviour above bit for bit):

    * ``dead_zone`` δ: the gain is 0 wherever ``|λ2 − ε| < δ`` (strict), overriding both
      branches. Ghedini's ``combinedControlLaw.m`` switches u_c off when
      ``|λ2 − ε| < 10E-3``, i.e. δ = 0.01.
    * ``cap_above_epsilon=False``: the uncapped ``csch²(λ2 − ε)`` for λ2 > ε (as in
      ``connectivity_controller.m``); still the constant G at/below ε, so the gain jumps
      from G to ≈ 1/(λ2 − ε)² just above ε. It is clipped at 1e200 (reached for
      λ2 − ε ≲ 1e-100) so it stays finite, and so does its product with any gradient
      below 1e108 in norm (real λ2 gradients are O(1) per metre).

    Args:
        lambda2_est: λ2 estimate(s), any shape; NaN is rejected.
        epsilon: the threshold ε (SPEC default 0.2).
        below_epsilon_gain: G > 0, the gain at/below ε and the cap above it.
        dead_zone: δ ≥ 0 (finite); 0 disables it.
        cap_above_epsilon: cap csch² at G above ε (True) or not (False).

    Returns:
        Array of the same shape as ``lambda2_est`` (0-d for a scalar).
    """
    lam = np.asarray(lambda2_est, dtype=np.float64)
    if np.isnan(lam).any():
        raise ValueError("lambda2_est contains NaN (an estimator produced no value)")
    # math.isfinite on the scalar parameters: checked every step, 4× cheaper than numpy's.
    if not math.isfinite(epsilon):
        raise ValueError(f"epsilon must be finite, got {epsilon}")
    if not (math.isfinite(below_epsilon_gain) and below_epsilon_gain > 0):
        raise ValueError(f"below_epsilon_gain must be finite and > 0, got {below_epsilon_gain}")
    if not (math.isfinite(dead_zone) and dead_zone >= 0):
        raise ValueError(f"dead_zone must be finite and >= 0, got {dead_zone}")
    excess = lam - float(epsilon)
    gain = np.empty(lam.shape)
    gain.fill(float(below_epsilon_gain))
    above = excess > 0
    x = excess[above]
    # csch²(x) = 4 e^{-2x} / (1 − e^{-2x})²: no overflow for large x, accurate for small x.
    with np.errstate(divide="ignore", over="ignore"):
        csch2 = 4.0 * np.exp(-2.0 * x) / np.square(np.expm1(-2.0 * x))
    # Uncapped: clip the huge values (→ inf as x → 0⁺) so gain · gradient stays finite.
    cap = float(below_epsilon_gain) if cap_above_epsilon else 1e200
    gain[above] = np.minimum(csch2, cap)
    if dead_zone > 0:
        gain[np.abs(excess) < float(dead_zone)] = 0.0
    return gain


def lambda2_gradient(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    own_fiedler: ArrayLike,
    neighbor_fiedler: ArrayLike,
    width_m: float,
    n_receivers: int,
    comm_range_m: float | None = None,
) -> NDArray[np.float64]:
    """``∂λ2/∂p_i = Σ_j (∂a_ij/∂p_i)(v_i − v_j)²`` per receiver, in 1/m.

    Exact for a simple λ2 when ``v`` is the unit-norm Fiedler vector of the Gaussian
    weighted Laplacian (SPEC §2); with estimates it is the robot's belief of it.

    Args:
        receiver: (E,) local receiver index in ``[0, n_receivers)``.
        offsets_m: (E, m) ``p_neighbour − p_receiver`` as the receiver perceives it (m).
        own_fiedler: (n_receivers,) each receiver's own Fiedler entry ``v_i``.
        neighbor_fiedler: (E,) the receiver's view of the neighbour's entry ``v_j``.
        width_m: Gaussian width s (m), see :func:`swarmlink.graph.weight_width`.
        n_receivers: number of local robots.
        comm_range_m: if given, edges perceived beyond it carry weight 0.

    Returns:
        (n_receivers, m); a receiver without edges gets zeros. Coincident robots
        (zero offset) contribute zero.
    """
    rec, off = _check_star(receiver, offsets_m, n_receivers)
    _check_width(width_m, comm_range_m)
    own = _check_per_receiver("own_fiedler", own_fiedler, n_receivers)
    nbr = np.asarray(neighbor_fiedler, dtype=np.float64)
    if nbr.shape != (rec.size,):
        raise ValueError(f"neighbor_fiedler must be ({rec.size},), got shape {nbr.shape}")
    out = np.zeros((n_receivers, off.shape[1]))
    # exp is numpy's (its SIMD exp need not match libm's bit for bit); the rest is one
    # compiled pass with the operations of lambda2_gradient_reference in its order.
    weight = np.exp(_gaussian_exponent(off, 2.0 * width_m * width_m))
    in_range = comm_range_m is not None
    if not _lambda2_gradient_kernel(
        rec,
        off,
        weight,
        in_range,
        float(comm_range_m) if in_range else 0.0,
        width_m * width_m,
        own,
        nbr,
        out,
    ):
        raise ValueError("neighbor_fiedler must be finite")
    return out


def _lambda2_gradient_reference(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    own_fiedler: ArrayLike,
    neighbor_fiedler: ArrayLike,
    width_m: float,
    n_receivers: int,
    comm_range_m: float | None = None,
) -> NDArray[np.float64]:
    """:func:`lambda2_gradient` in plain numpy: the reference its compiled kernel is
    tested against bit for bit (same arguments, same result)."""
    rec, off = _check_star_reference(receiver, offsets_m, n_receivers)
    _check_width(width_m, comm_range_m)
    own = _check_per_receiver("own_fiedler", own_fiedler, n_receivers)
    nbr = np.asarray(neighbor_fiedler, dtype=np.float64)
    if nbr.shape != (rec.size,):
        raise ValueError(f"neighbor_fiedler must be ({rec.size},), got shape {nbr.shape}")
    if not np.all(np.isfinite(nbr)):
        raise ValueError("neighbor_fiedler must be finite")
    diff2 = np.square(own[rec] - nbr)
    per_edge = gaussian_weights_gradient(off, width_m, comm_range_m) * diff2[:, None]
    return segment_sum(per_edge, rec, n_receivers)


@numba.njit(cache=True, error_model="numpy")
def _gaussian_exponent(offsets, denominator):  # pragma: no cover - compiled
    """(E,) ``−d²/denominator`` with ``d = ‖offset‖`` as ``np.linalg.norm`` rounds it
    (then squared: d·d, not the sum of squares)."""
    m = offsets.shape[1]
    out = np.empty(offsets.shape[0])
    for e in range(offsets.shape[0]):
        sq = offsets[e, 0] * offsets[e, 0]
        for c in range(1, m):
            sq += offsets[e, c] * offsets[e, c]
        d = np.sqrt(sq)
        out[e] = -(d * d) / denominator
    return out


@numba.njit(cache=True, error_model="numpy")
def _lambda2_gradient_kernel(
    rec, off, weight, in_range, comm_range_m, width_sq, own, nbr, out
):  # pragma: no cover - compiled
    """``out[i] += (a_ij/s² · offset)·(v_i − v_j)²`` in edge order (False: a non-finite
    neighbour entry). ``weight`` is exp of :func:`_gaussian_exponent`."""
    m = off.shape[1]
    for e in range(rec.size):
        if not np.isfinite(nbr[e]):
            return False
    for e in range(rec.size):
        r = rec[e]
        w = weight[e]
        if in_range:
            sq = off[e, 0] * off[e, 0]
            for c in range(1, m):
                sq += off[e, c] * off[e, c]
            if not np.sqrt(sq) <= comm_range_m:
                w = 0.0
        coef = w / width_sq
        diff = own[r] - nbr[e]
        diff2 = diff * diff
        for c in range(m):
            out[r, c] += (coef * off[e, c]) * diff2
    return True


def connectivity_control(
    receiver: ArrayLike,
    offsets_m: ArrayLike,
    own_lambda2: ArrayLike,
    own_fiedler: ArrayLike,
    neighbor_fiedler: ArrayLike,
    width_m: float,
    epsilon: float,
    n_receivers: int,
    comm_range_m: float | None = None,
    below_epsilon_gain: float = DEFAULT_BELOW_EPSILON_GAIN,
    *,
    dead_zone: float = 0.0,
    cap_above_epsilon: bool = True,
) -> NDArray[np.float64]:
    """Connectivity term ``u_c,i = csch²(λ̂2,i − ε) · ∂λ2/∂p_i`` (SPEC §3).

    Args:
        receiver, offsets_m, own_fiedler, neighbor_fiedler, width_m, n_receivers,
            comm_range_m: as in :func:`lambda2_gradient`.
        own_lambda2: (n_receivers,) or scalar, each receiver's own λ2 estimate.
        epsilon: ε of ``V = coth(λ2 − ε)``.
        below_epsilon_gain: gain at/below ε and cap just above it
            (see :func:`energy_derivative`).
        dead_zone, cap_above_epsilon: Ghedini's gain switch-off band around ε and the
            uncapped csch² option, passed to :func:`energy_derivative` (defaults: off,
            capped).

    Returns:
        (n_receivers, m) velocity contribution (gradient units 1/m times the
        dimensionless gain; the combined law's gain σ scales it).
    """
    grad = lambda2_gradient(
        receiver, offsets_m, own_fiedler, neighbor_fiedler, width_m, n_receivers, comm_range_m
    )
    lam = np.asarray(own_lambda2, dtype=np.float64)
    if lam.ndim == 0:
        lam = np.full(grad.shape[0], float(lam))
    if lam.shape != (grad.shape[0],):
        raise ValueError(f"own_lambda2 must be a scalar or ({grad.shape[0]},), got {lam.shape}")
    gain = energy_derivative(
        lam,
        epsilon,
        below_epsilon_gain,
        dead_zone=dead_zone,
        cap_above_epsilon=cap_above_epsilon,
    )
    return gain[:, None] * grad
