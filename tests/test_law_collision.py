"""Collision avoidance u_ca: Ghedini's closed form, radius cut, symmetry, star = swarm,
rotation equivariance, obstacle look-up, and the shipped obstacle data."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink import graph
from swarmlink.datasets import _data_file, ghedini_layout, ghedini_obstacles
from swarmlink.law import DEFAULT_COLLISION_RADIUS_M, collision_avoidance, obstacle_offsets


def random_rotation(rng: np.random.Generator, dim: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    return q * np.sign(np.diag(r))


def potential(d: np.ndarray, radius_m: float, gain: float) -> np.ndarray:
    """``U(d) = gain·(3R⁴/4 − R³d + d⁴/4)`` for d < R, else 0 (``−U' = gain·(R³ − d³)``)."""
    r = radius_m
    return np.where(d < r, gain * (0.75 * r**4 - r**3 * d + 0.25 * d**4), 0.0)


def matlab_reference(positions, obstacles, radius_m):
    """Literal port of Ghedini's ``collisionAvoidance_controller.m`` (no zero distances)."""
    pts = np.vstack([positions, obstacles]) if len(obstacles) else positions
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    out = np.zeros_like(positions)
    for i in range(positions.shape[0]):
        for j in np.flatnonzero(dist[i] <= radius_m):
            k = 0.0 if j == i else dist[i, j] ** 2 - radius_m**3 / dist[i, j]
            out[i] -= k * (pts[i] - pts[j])
    return out


def swarm_inputs(pos, obstacles, radius_m, comm_range_m=16.0):
    edges = graph.range_edges(pos, comm_range_m)
    o_rec, o_off = obstacle_offsets(pos, obstacles, radius_m)
    return edges, graph.edge_offsets(edges, pos), o_rec, o_off


# --- closed form ------------------------------------------------------------------


def test_pair_force_magnitude_direction_and_opposite():
    d, r, gain = 1.5, 2.0, 0.7
    offsets = np.array([[d, 0.0], [-d, 0.0]])  # robot 0 at x = 0, robot 1 at x = 1.5
    u = collision_avoidance([0, 1], offsets, 2, radius_m=r, gain=gain)
    expected = gain * (r**3 - d**3)  # = 0.7 · (8 − 3.375)
    np.testing.assert_allclose(u, [[-expected, 0.0], [expected, 0.0]], rtol=1e-15)
    np.testing.assert_array_equal(u[0], -u[1])


@pytest.mark.parametrize("dim", [2, 3])
def test_symmetric_pairs_give_exactly_opposite_forces(dim):
    rng = np.random.default_rng(dim)
    off = rng.uniform(-1.5, 1.5, size=(20, dim))
    both = np.empty((40, dim))
    both[0::2], both[1::2] = off, -off  # receiver 2k sees +off, receiver 2k+1 sees −off
    u = collision_avoidance(np.arange(40), both, 40)
    np.testing.assert_array_equal(u[0::2], -u[1::2])
    assert np.sum(np.linalg.norm(u, axis=1) > 0) > 10


def test_zero_at_and_beyond_radius_continuous_inside():
    d = np.array([2.0, 2.0 + 1e-12, 2.5, 10.0, 1e6])
    off = np.stack([d, np.zeros_like(d)], axis=1)
    u = collision_avoidance(np.arange(5), off, 5, radius_m=2.0, gain=3.0)
    np.testing.assert_array_equal(u, np.zeros((5, 2)))
    # Just inside R the push is tiny and tends continuously to 0 (R³ − d³ ≈ 3R²(R − d)).
    inside = collision_avoidance([0], [[0.0, 2.0 - 1e-9]], 1, radius_m=2.0, gain=3.0)
    np.testing.assert_allclose(inside, [[0.0, -3.0 * 12.0 * 1e-9]], rtol=1e-6)
    assert inside[0, 1] < 0


def test_default_radius_is_ghedinis():
    assert DEFAULT_COLLISION_RADIUS_M == 2.0
    u = collision_avoidance([0, 0], [[1.0, 0.0], [0.0, 3.0]], 1)
    np.testing.assert_allclose(u, [[-(8.0 - 1.0), 0.0]], rtol=1e-15)


def test_coincident_and_near_coincident_are_finite():
    u = collision_avoidance([0, 1], np.zeros((2, 3)), 2)
    np.testing.assert_array_equal(u, np.zeros((2, 3)))  # no bearing: no term
    tiny = np.array([[1e-300, 0.0], [5e-324, 5e-324], [0.0, -1e-160]])
    u = collision_avoidance([0, 1, 2], tiny, 3, radius_m=2.0, gain=2.0)
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 2.0 * 8.0, rtol=1e-12)
    np.testing.assert_allclose(u[1], -16.0 * np.array([1, 1]) / np.sqrt(2), rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_is_minus_gradient_of_total_potential(dim):
    rng = np.random.default_rng(10 + dim)
    pos = rng.uniform(0, 3.0, size=(8, dim))
    obs = rng.uniform(0, 3.0, size=(5, dim))
    r, gain = 1.7, 0.4
    edges, off, o_rec, o_off = swarm_inputs(pos, obs, r)
    u = collision_avoidance(
        edges.receiver,
        off,
        8,
        radius_m=r,
        gain=gain,
        obstacle_receiver=o_rec,
        obstacle_offsets_m=o_off,
    )
    assert np.abs(u).max() > 0.1

    def energy_of(i, p):
        d_rob = np.linalg.norm(np.delete(p, i, axis=0) - p[i], axis=1)
        d_obs = np.linalg.norm(obs - p[i], axis=1)
        return potential(d_rob, r, gain).sum() + potential(d_obs, r, gain).sum()

    h = 1e-6
    for i in range(8):
        for k in range(dim):
            plus, minus = pos.copy(), pos.copy()
            plus[i, k] += h
            minus[i, k] -= h
            fd = -(energy_of(i, plus) - energy_of(i, minus)) / (2 * h)
            assert u[i, k] == pytest.approx(fd, rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_matches_literal_matlab_port(seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 6.0, size=(15, 2))
    obs = rng.uniform(0, 6.0, size=(30, 2))
    edges, off, o_rec, o_off = swarm_inputs(pos, obs, 2.0)
    u = collision_avoidance(
        edges.receiver, off, 15, obstacle_receiver=o_rec, obstacle_offsets_m=o_off
    )
    ref = matlab_reference(pos, obs, 2.0)
    assert np.abs(ref).max() > 1.0
    np.testing.assert_allclose(u, ref, rtol=1e-10, atol=1e-10)


# --- swarm = per-robot stars, equivariance ------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_swarm_call_equals_single_robot_star_calls(dim):
    rng = np.random.default_rng(100 + dim)
    n = 25
    pos = rng.uniform(0, 8.0, size=(n, dim))
    obs = rng.uniform(0, 8.0, size=(40, dim))
    edges, off, o_rec, o_off = swarm_inputs(pos, obs, 2.0)
    batched = collision_avoidance(
        edges.receiver, off, n, gain=1.3, obstacle_receiver=o_rec, obstacle_offsets_m=o_off
    )
    hits = 0
    for i in range(n):
        star = edges.star_slice(i)
        mine = o_rec == i
        single = collision_avoidance(
            np.zeros(star.stop - star.start, dtype=np.int64),
            off[star],
            1,
            gain=1.3,
            obstacle_receiver=np.zeros(int(mine.sum()), dtype=np.int64),
            obstacle_offsets_m=o_off[mine],
        )
        np.testing.assert_array_equal(single[0], batched[i])
        hits += bool(mine.any())
    assert hits > 3 and np.abs(batched).max() > 0


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    dim=st.sampled_from([2, 3]),
    shift=st.floats(-1e3, 1e3),
    radius=st.floats(0.5, 4.0),
)
def test_rotation_translation_equivariant_and_order_free(seed, dim, shift, radius):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 14))
    pos = rng.uniform(0, 6.0, size=(n, dim))
    obs = rng.uniform(0, 6.0, size=(int(rng.integers(0, 10)), dim))
    edges = graph.range_edges(pos, 16.0)
    # Every robot is given every obstacle; the kernel applies the radius cut.
    o_rec = np.repeat(np.arange(n), obs.shape[0])
    o_idx = np.tile(np.arange(obs.shape[0]), n)

    def u_ca(p, q, order=None):
        rec, off = edges.receiver, graph.edge_offsets(edges, p)
        if order is not None:
            rec, off = rec[order], off[order]
        return collision_avoidance(
            rec,
            off,
            n,
            radius_m=radius,
            obstacle_receiver=o_rec,
            obstacle_offsets_m=q[o_idx] - p[o_rec],
        )

    base = u_ca(pos, obs)
    assert np.all(np.isfinite(base))
    rot = random_rotation(rng, dim)
    scale = max(np.abs(base).max(), 1.0)
    # Items within ~1e-10 m of the radius may flip in/out under rounding; they carry
    # a push of only ~3R²·1e-10, well inside the tolerance.
    got = u_ca(pos @ rot.T + shift, obs @ rot.T + shift)
    np.testing.assert_allclose(got, base @ rot.T, atol=1e-9 * scale)
    perm = rng.permutation(edges.n_edges)
    np.testing.assert_allclose(u_ca(pos, obs, perm), base, atol=1e-12 * scale)


# --- obstacle look-up -----------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_obstacle_offsets_matches_brute_force(dim):
    rng = np.random.default_rng(7 + dim)
    pos = rng.uniform(0, 10, size=(12, dim))
    obs = rng.uniform(0, 10, size=(60, dim))
    rec, off = obstacle_offsets(pos, obs, 2.5)
    assert rec.dtype == np.int64 and off.shape == (rec.size, dim)
    assert np.all(np.diff(rec) >= 0)
    expected_rec, expected_off = [], []
    for i in range(12):
        for k in range(60):
            if np.linalg.norm(obs[k] - pos[i]) <= 2.5:
                expected_rec.append(i)
                expected_off.append(obs[k] - pos[i])
    assert len(expected_rec) > 5
    np.testing.assert_array_equal(rec, expected_rec)
    np.testing.assert_array_equal(off, np.array(expected_off).reshape(-1, dim))


def test_obstacle_offsets_empty_cases():
    for pos, obs in [
        (np.zeros((3, 2)), np.zeros((0, 2))),
        (np.zeros((0, 2)), np.ones((4, 2))),
        (np.zeros((3, 2)), np.full((4, 2), 100.0)),
    ]:
        rec, off = obstacle_offsets(pos, obs, 2.0)
        assert rec.shape == (0,) and rec.dtype == np.int64 and off.shape == (0, 2)
        u = collision_avoidance(
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            3,
            obstacle_receiver=rec,
            obstacle_offsets_m=off,
        )
        np.testing.assert_array_equal(u, np.zeros((3, 2)))


def test_obstacle_offsets_rejects_bad_input():
    with pytest.raises(ValueError, match="positions_m"):
        obstacle_offsets(np.zeros((3, 4)), np.zeros((2, 4)), 2.0)
    with pytest.raises(ValueError, match="obstacles_m"):
        obstacle_offsets(np.zeros((3, 2)), np.zeros((2, 3)), 2.0)
    with pytest.raises(ValueError, match="finite"):
        obstacle_offsets(np.zeros((3, 2)), np.array([[np.nan, 0.0]]), 2.0)
    with pytest.raises(ValueError, match="radius_m"):
        obstacle_offsets(np.zeros((3, 2)), np.zeros((2, 2)), 0.0)


def test_collision_avoidance_rejects_bad_input():
    ok = dict(receiver=[0], offsets_m=[[1.0, 0.0]], n_receivers=1)
    collision_avoidance(**ok)
    with pytest.raises(ValueError, match="radius_m"):
        collision_avoidance(**ok, radius_m=-1.0)
    with pytest.raises(ValueError, match="radius_m"):
        collision_avoidance(**ok, radius_m=np.inf)
    with pytest.raises(ValueError, match="gain"):
        collision_avoidance(**ok, gain=-0.5)
    with pytest.raises(ValueError, match="overflows"):
        collision_avoidance(**ok, radius_m=1e120)
    with pytest.raises(ValueError, match="both"):
        collision_avoidance(**ok, obstacle_receiver=[0])
    with pytest.raises(ValueError, match="obstacles: receiver indices"):
        collision_avoidance(**ok, obstacle_receiver=[1], obstacle_offsets_m=[[1.0, 0.0]])
    with pytest.raises(ValueError, match="obstacles: offsets_m must be finite"):
        collision_avoidance(**ok, obstacle_receiver=[0], obstacle_offsets_m=[[np.inf, 0.0]])
    with pytest.raises(ValueError, match="dimension"):
        collision_avoidance(**ok, obstacle_receiver=[0], obstacle_offsets_m=[[1.0, 0, 0]])
    with pytest.raises(ValueError, match="receiver indices"):
        collision_avoidance([1], [[1.0, 0.0]], 1)


def test_zero_gain_gives_zeros():
    u = collision_avoidance([0, 0], [[0.5, 0.0], [0.0, -1.0]], 1, gain=0.0)
    np.testing.assert_array_equal(u, np.zeros((1, 2)))


# --- shipped obstacle data ------------------------------------------------------------


@pytest.mark.parametrize("network", [1, 2, 3, 4])
def test_ghedini_obstacles_shape_range_and_file(network):
    obs = ghedini_obstacles(network)
    assert obs.shape == (100, 2) and obs.dtype == np.float64
    assert np.all(np.isfinite(obs))
    assert np.unique(obs, axis=0).shape[0] == 100
    # Ghedini's setModelObstacles.m: x ∈ [area + 5, 10·area], y ∈ [1, area], area = 50 m.
    assert np.all((obs[:, 0] >= 55.0) & (obs[:, 0] <= 500.0))
    assert np.all((obs[:, 1] >= 1.0) & (obs[:, 1] <= 50.0))
    table = np.loadtxt(
        _data_file(f"ghedini-networks/obstacles-{network}.csv"), delimiter=",", skiprows=1
    )
    np.testing.assert_array_equal(table[:, 0], np.arange(100))
    np.testing.assert_array_equal(obs, table[:, 1:3])
    # The start layout (inside 50 × 50 m) is clear of every obstacle's 2 m radius.
    rec, _ = obstacle_offsets(ghedini_layout(network), obs, DEFAULT_COLLISION_RADIUS_M)
    assert rec.size == 0


def test_ghedini_obstacles_differ_per_network_and_validate():
    sets = [ghedini_obstacles(n) for n in (1, 2, 3, 4)]
    assert not any(np.array_equal(sets[a], sets[b]) for a in range(4) for b in range(a))
    np.testing.assert_array_equal(ghedini_obstacles(), sets[0])
    for bad in (0, 5, -1):
        with pytest.raises(ValueError, match="network"):
            ghedini_obstacles(bad)


def test_ghedini_obstacles_repel_a_swarm_shifted_into_the_field():
    obs = ghedini_obstacles(1)
    pos = ghedini_layout(1) + np.array([100.0, 0.0])  # the swarm marched +100 m along x
    pos = np.vstack([pos, obs[:3] + np.array([[0.5, 0.0], [0.0, -1.0], [1.2, 1.2]])])
    edges, off, o_rec, o_off = swarm_inputs(pos, obs, 2.0)
    assert o_rec.size >= 3
    u = collision_avoidance(
        edges.receiver, off, pos.shape[0], obstacle_receiver=o_rec, obstacle_offsets_m=o_off
    )
    np.testing.assert_allclose(u, matlab_reference(pos, obs, 2.0), rtol=1e-10, atol=1e-10)
    assert u[20, 0] > 0 and u[21, 1] < 0  # pushed away from the obstacle it stands next to
