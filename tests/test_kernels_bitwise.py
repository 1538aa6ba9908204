"""Compiled law/estimator kernels against their numpy references, bit for bit.

Each numba kernel keeps a plain-numpy reference (the code it replaced); these tests bind
them on seeded random inputs and the edge cases: no edges, one neighbour, coincident
robots (zero offsets), huge/tiny offsets, non-finite velocities.
"""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink import graph
from swarmlink.estimation.base import MissingPolicy, NeighborValues
from swarmlink.estimation.pi_consensus import PIConsensus, PIConsensusParams, pack_minima
from swarmlink.law.connectivity import (
    _check_star,
    _check_star_reference,
    _lambda2_gradient_reference,
    _norm_and_unit,
    _norm_and_unit_reference,
    lambda2_gradient,
)
from swarmlink.law.coverage import _coverage_control_reference, coverage_control
from swarmlink.law.guard import _link_guard_reference, link_guard


def same_bits(a, b) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def star(rng, n, per, dim=2, spread=20.0, sort=True):
    """Random receiver-grouped edges with offsets, some coincident, some repeated."""
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, dim))
    rec = rng.integers(0, n, size=n * per)
    if sort:
        rec = np.sort(rec)
    off = rng.normal(0.0, spread, size=(rec.size, dim))
    if rec.size:
        off[rng.random(rec.size) < 0.05] = 0.0  # coincident robots
        off[rng.random(rec.size) < 0.02, 0] = 0.0
        off[rng.random(rec.size) < 0.02, 1] = -0.0
    return rec.astype(np.int64), off


CASES = [(0, 3), (1, 1), (1, 5), (7, 1), (50, 8), (300, 16)]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("n", "per"), CASES)
def test_segment_sum_and_norm(n, per, dim):
    rng = np.random.default_rng(n * 10 + per + dim)
    rec, off = star(rng, n, per, dim, sort=False)
    same_bits(graph.segment_sum(off, rec, n), graph._segment_sum_reference(off, rec, n))
    extreme = off * np.where(rng.random((off.shape[0], 1)) < 0.5, 1e-300, 1e300)
    for v in (off, extreme):
        for got, want in zip(_norm_and_unit(v), _norm_and_unit_reference(v), strict=True):
            same_bits(got, want)


def test_norm_and_unit_non_finite_rows():
    v = np.array([[np.nan, 1.0], [np.inf, 2.0], [-np.inf, np.inf], [0.0, -0.0], [3.0, 4.0]])
    with np.errstate(invalid="ignore"):
        want = _norm_and_unit_reference(v)
    for got, ref in zip(_norm_and_unit(v), want, strict=True):
        same_bits(got, ref)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("n", "per"), CASES)
@pytest.mark.parametrize("comm_range_m", [None, 16.0])
def test_lambda2_gradient(n, per, dim, comm_range_m):
    rng = np.random.default_rng(n + per * 100 + dim)
    rec, off = star(rng, n, per, dim)
    own = rng.normal(size=n)
    nbr = rng.normal(size=rec.size)
    if rec.size:
        nbr[::3] = own[rec[::3]]  # equal entries: zero (v_i − v_j)²
    args = (rec, off, own, nbr, 8.918, n, comm_range_m)
    same_bits(lambda2_gradient(*args), _lambda2_gradient_reference(*args))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("n", "per"), CASES)
def test_coverage_control(n, per, dim):
    rng = np.random.default_rng(n * 7 + per + dim)
    rec, off = star(rng, n, per, dim, spread=6.0)
    for kw in ({}, {"a": 12.0, "b": 6.0, "delta_m": 5.0, "iota": 2.0, "min_distance_m": 0.5}):
        same_bits(
            coverage_control(rec, off, n, **kw), _coverage_control_reference(rec, off, n, **kw)
        )


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(("n", "per"), CASES)
@pytest.mark.parametrize("passes", [1, 2, 4])
def test_link_guard(n, per, dim, passes):
    rng = np.random.default_rng(n * 3 + per + dim + passes)
    rec, off = star(rng, n, per, dim, sort=passes != 2)
    vel = rng.normal(0.0, 2.0, size=(n, dim))
    for active in (None, rng.random(n) < 0.5):
        for radius in (0.0, 12.8, 1e9):
            args = (rec, off, vel, n, radius)
            same_bits(
                link_guard(*args, active=active, passes=passes),
                _link_guard_reference(*args, active=active, passes=passes),
            )


def test_link_guard_non_finite_velocity():
    # A robot with a NaN dot product is never projected; it is stopped only when some
    # other robot still violates after every pass (the batched loop's final test).
    off = np.array([[14.0, 0.0], [0.0, 14.0], [14.0, 0.0], [0.0, 14.0], [-14.0, 0.0]])
    rec = np.array([0, 0, 1, 1, 2])
    for vel in (
        [[np.nan, -1.0], [-1.0, -1.0], [1.0, 0.0]],
        [[np.nan, -1.0], [-1.0, -1.0], [np.inf, 0.0]],
        [[np.inf, -np.inf], [0.0, 0.0], [1.0, 0.0]],
    ):
        v = np.array(vel)
        for passes in (1, 4):
            with np.errstate(invalid="ignore"):
                want = _link_guard_reference(rec, off, v, 3, 12.8, passes=passes)
                got = link_guard(rec, off, v, 3, 12.8, passes=passes)
            same_bits(got, want)


@pytest.mark.parametrize(
    ("receiver", "offsets", "n"),
    [
        (np.array([0, 3]), np.zeros((2, 2)), 3),
        (np.array([-1, 0]), np.zeros((2, 2)), 3),
        (np.array([0, 1]), np.array([[0.0, np.nan], [1.0, 1.0]]), 3),
        (np.array([0, 1]), np.array([[0.0, 1.0], [np.inf, 1.0]]), 3),
        (np.array([0, 1]), np.zeros((3, 2)), 3),
        (np.array([0, 1]), np.zeros((2, 4)), 3),
        (np.array([0.0, 1.0]), np.zeros((2, 2)), 3),
        (np.array([0, 1]), np.zeros((2, 2)), True),
    ],
)
def test_check_star_fast_path_reports_like_the_reference(receiver, offsets, n):
    with pytest.raises(ValueError) as want:
        _check_star_reference(receiver, offsets, n)
    with pytest.raises(ValueError) as got:
        _check_star(receiver, offsets, n)
    assert str(got.value) == str(want.value)


def pi_inputs(rng, n, per, width, bound_known):
    rec = np.sort(rng.integers(0, max(n, 1), size=n * per)).astype(np.int64)
    e = rec.size
    values = rng.normal(size=(e, width))
    values[:, 5] = rng.uniform(0.0, 20.0, size=e)  # neighbours' degree bounds
    # Well-formed packed minima (slot < K, epoch 0 or 1 ahead).
    slot = rng.integers(0, 16, size=(e, width - 7))
    values[:, 7:] = pack_minima(
        rng.exponential(size=slot.shape), slot, rng.integers(0, 2, size=(e, 1))
    )
    age = rng.integers(0, 14, size=e).astype(np.int64)
    weight = rng.uniform(0.0, 1.0, size=e)
    if e:
        weight[0] = 0.0
    nb = NeighborValues(rec, rec + 1000, weight, values, age, n)
    return nb


@pytest.mark.parametrize(("n", "per"), [(1, 0), (1, 1), (5, 1), (60, 8), (200, 16)])
@pytest.mark.parametrize("policy", [MissingPolicy.HOLD, MissingPolicy.DROP])
@pytest.mark.parametrize("degree_bound", [None, 3.0])
def test_pi_consensus_step(n, per, policy, degree_bound):
    rng = np.random.default_rng(n + per + int(degree_bound or 0))
    est = PIConsensus(PIConsensusParams(policy=policy, degree_bound=degree_bound))
    state = est.init(np.arange(n) * 3 + 1, np.random.default_rng(1))
    for _ in range(5):
        nb = pi_inputs(rng, n, per, est.message_width, degree_bound)
        got = est.step(state, nb)
        want = est._step_reference(state, nb)
        for name in got.__dataclass_fields__:
            same_bits(getattr(got, name), getattr(want, name))
        state = got
