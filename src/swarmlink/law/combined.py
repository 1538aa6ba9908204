"""Combined law ``u_i = σ·u_c + ψ·u_r + ζ·u_LJ``, saturated to ``‖u_i‖ ≤ v_max`` (SPEC §7).

Also :func:`swarm_control`, an *oracle / ideal-comms* helper that builds every robot's
inputs from the true positions and graph and calls the kernels: for tests and
baselines only, never a robot's controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.graph import EdgeList, edge_offsets
from swarmlink.law.connectivity import DEFAULT_BELOW_EPSILON_GAIN, connectivity_control
from swarmlink.law.coverage import coverage_control
from swarmlink.law.robustness import (
    RobustnessTerms,
    oracle_two_hop_reports,
    robustness_control,
)

__all__ = [
    "GHEDINI_PRESETS",
    "LawGains",
    "SwarmControl",
    "combined_control",
    "saturate",
    "swarm_control",
]


def _check_gain(name: str, value: float) -> None:
    # math.isfinite: the law checks its gains every step, np.isfinite costs 4× more.
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"gain {name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class LawGains:
    """Gains (σ, ψ, ζ) of the connectivity, robustness and coverage terms (finite, ≥ 0)."""

    sigma: float = 2.0
    psi: float = 1.0
    zeta: float = 1.0

    def __post_init__(self) -> None:
        _check_gain("sigma", self.sigma)
        _check_gain("psi", self.psi)
        _check_gain("zeta", self.zeta)

    @classmethod
    def none(cls) -> LawGains:
        """Ghedini's (0, 0, 0): robots do not move."""
        return cls(0.0, 0.0, 0.0)

    @classmethod
    def connectivity_coverage(cls) -> LawGains:
        """Ghedini's (2, 0, 1)."""
        return cls(2.0, 0.0, 1.0)

    @classmethod
    def connectivity_robustness(cls) -> LawGains:
        """Ghedini's (2, 1, 0)."""
        return cls(2.0, 1.0, 0.0)

    @classmethod
    def full(cls) -> LawGains:
        """Ghedini's (2, 1, 1)."""
        return cls(2.0, 1.0, 1.0)


#: Ghedini et al.'s four scenarios by name (read-only).
GHEDINI_PRESETS = MappingProxyType(
    {
        "none": LawGains.none(),
        "connectivity_coverage": LawGains.connectivity_coverage(),
        "connectivity_robustness": LawGains.connectivity_robustness(),
        "full": LawGains.full(),
    }
)


def saturate(u: ArrayLike, v_max_mps: float | None) -> NDArray[np.float64]:
    """Clip each row's norm to ``v_max_mps``, keeping its direction.

    Args:
        u: (n, m) velocities (m/s), finite.
        v_max_mps: speed limit. ``None`` or ``inf`` means no clip; ``0`` gives all zeros
            (robots held still); negative or NaN is an error.

    Returns:
        (n, m) new array with ``‖row‖ ≤ v_max_mps``; rows already within are unchanged.
    """
    vel = np.array(u, dtype=np.float64)
    if vel.ndim != 2:
        raise ValueError(f"u must be (n, m), got shape {vel.shape}")
    if not np.isfinite(vel).all():
        raise ValueError("u must be finite (a control term produced inf/NaN)")
    if v_max_mps is None or v_max_mps == np.inf:
        return vel
    if not (v_max_mps >= 0):
        raise ValueError(f"v_max_mps must be >= 0, inf or None, got {v_max_mps}")
    with np.errstate(over="ignore", under="ignore"):
        # np.linalg.norm(vel, axis=1) for real rows, without its wrapper: the same sum.
        norm = np.sqrt(np.add.reduce(vel * vel, axis=1))
    # A huge finite command (1e200) overflows ‖row‖ to inf and a tiny one underflows it
    # to 0: those rows are measured scaled by their largest entry instead. (The squares
    # of finite rows are never NaN, so "not finite" is inf.)
    zero = norm == 0
    if np.count_nonzero(norm == np.inf) or np.count_nonzero(vel[zero]):
        odd = ~np.isfinite(norm) | (zero & np.any(vel != 0, axis=1))
    else:
        odd = None  # no odd row (the usual case)
    over = norm > v_max_mps
    if odd is not None:
        over &= ~odd
    vel[over] *= (v_max_mps / norm[over])[:, None]
    if odd is not None and odd.any():
        scale = np.max(np.abs(vel[odd]), axis=1)
        unit = vel[odd] / scale[:, None]
        unit_norm = np.linalg.norm(unit, axis=1)
        clip = scale > v_max_mps / unit_norm
        rows = np.flatnonzero(odd)[clip]
        vel[rows] = unit[clip] * (v_max_mps / unit_norm[clip])[:, None]
    return vel


def _weighted_terms(u_c, u_r, u_lj, sigma: float, psi: float, zeta: float):
    """``σ·u_c + ψ·u_r + ζ·u_LJ`` after :func:`combined_control`'s checks of the gains
    and shapes, unsaturated (the law program adds its goal and collision terms before
    it saturates once); finiteness is left to :func:`saturate`."""
    for name, gain in (("sigma", sigma), ("psi", psi), ("zeta", zeta)):
        _check_gain(name, gain)
    terms = [np.asarray(t, dtype=np.float64) for t in (u_c, u_r, u_lj)]
    if not terms[0].shape == terms[1].shape == terms[2].shape:
        raise ValueError(f"u_c, u_r, u_lj must have the same shape, got {[t.shape for t in terms]}")
    return sigma * terms[0] + psi * terms[1] + zeta * terms[2]


def combined_control(
    u_c: ArrayLike,
    u_r: ArrayLike,
    u_lj: ArrayLike,
    sigma: float = 2.0,
    psi: float = 1.0,
    zeta: float = 1.0,
    v_max_mps: float | None = None,
) -> NDArray[np.float64]:
    """``saturate(σ·u_c + ψ·u_r + ζ·u_LJ, v_max_mps)``; all terms (n, m).

    Gains must be finite and ≥ 0; see :func:`saturate` for ``v_max_mps``.
    """
    return saturate(_weighted_terms(u_c, u_r, u_lj, sigma, psi, zeta), v_max_mps)


@dataclass(frozen=True)
class SwarmControl:
    """Output of :func:`swarm_control`: the saturated command and the raw terms (N, m)."""

    u: NDArray[np.float64]
    u_c: NDArray[np.float64]
    u_r: NDArray[np.float64]
    u_lj: NDArray[np.float64]
    robustness: RobustnessTerms


def swarm_control(
    positions: ArrayLike,
    edges: EdgeList,
    lambda2_est: ArrayLike,
    fiedler_est: ArrayLike,
    *,
    width_m: float,
    epsilon: float = 0.2,
    comm_range_m: float | None = None,
    gains: LawGains | None = None,
    v_max_mps: float | None = None,
    below_epsilon_gain: float = DEFAULT_BELOW_EPSILON_GAIN,
    lj_a: float = 4.0,
    lj_b: float = 2.0,
    lj_delta_m: float = 8.0,
    lj_iota: float = 30.0,
    beta: int = 1,
    robustness_threshold: float | ArrayLike | np.random.Generator = 0.5,
    single_neighbor_vulnerable: bool = False,
    known_two_hop_positions: bool = True,
) -> SwarmControl:
    """Whole-swarm law with *ideal comms* (oracle helper for tests and baselines).

    Each robot's inputs are built from the true positions and ``edges`` (i hears j):
    exact offsets ``p_j − p_i``, neighbours' Fiedler entries ``fiedler_est[j]`` delivered
    without loss, and each neighbour's full neighbour list as 2-hop reports. The λ2 /
    Fiedler estimates are whatever the caller passes (e.g. ``graph.fiedler`` for the
    oracle baseline). Robot index = global id.

    Args:
        positions: (N, m) metres.
        edges: the communication graph.
        lambda2_est: (N,) or scalar λ2 estimates; fiedler_est: (N,) Fiedler entries.
        width_m, epsilon, comm_range_m, below_epsilon_gain: see
            :func:`~swarmlink.law.connectivity.connectivity_control`.
        gains: (σ, ψ, ζ); default :class:`LawGains` ``()`` = (2, 1, 1).
        v_max_mps: see :func:`saturate`.
        lj_a, lj_b, lj_delta_m, lj_iota: coverage parameters.
        beta, robustness_threshold, single_neighbor_vulnerable: see
            :func:`~swarmlink.law.robustness.robustness_control`.
        known_two_hop_positions: reports carry the true 2-hop offsets; if False they are
            unknown (ids only, as in the field messages) and u_r uses the relay fallback.
    """
    pos = np.asarray(positions, dtype=np.float64)
    n = edges.n_nodes
    if pos.ndim != 2 or pos.shape[0] != n:
        raise ValueError(f"positions must be ({n}, m), got shape {pos.shape}")
    fied = np.asarray(fiedler_est, dtype=np.float64)
    if fied.shape != (n,):
        raise ValueError(f"fiedler_est must be ({n},), got shape {fied.shape}")
    gains = LawGains() if gains is None else gains
    offsets = edge_offsets(edges, pos)
    u_c = connectivity_control(
        edges.receiver,
        offsets,
        lambda2_est,
        fied,
        fied[edges.sender],
        width_m,
        epsilon,
        n,
        comm_range_m=comm_range_m,
        below_epsilon_gain=below_epsilon_gain,
    )
    u_lj = coverage_control(edges.receiver, offsets, n, lj_a, lj_b, lj_delta_m, lj_iota)
    reports = oracle_two_hop_reports(
        edges, pos if known_two_hop_positions else None, dim=pos.shape[1]
    )
    rob = robustness_control(
        edges.receiver,
        edges.sender,
        offsets,
        np.arange(n),
        reports.receiver,
        reports.relay_id,
        reports.reported_id,
        reports.reported_offset_m,
        n,
        beta=beta,
        threshold=robustness_threshold,
        single_neighbor_vulnerable=single_neighbor_vulnerable,
    )
    u = combined_control(u_c, rob.u_r, u_lj, gains.sigma, gains.psi, gains.zeta, v_max_mps)
    return SwarmControl(u=u, u_c=u_c, u_r=rob.u_r, u_lj=u_lj, robustness=rob)
