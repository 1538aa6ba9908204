"""Combined law: saturation invariants, gain linearity, presets, the oracle swarm helper."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmlink import graph
from swarmlink.datasets import ghedini_layout
from swarmlink.law import (
    GHEDINI_PRESETS,
    LawGains,
    combined_control,
    connectivity_control,
    coverage_control,
    oracle_two_hop_reports,
    robustness_control,
    saturate,
    swarm_control,
)

RANGE_M = 16.0
WIDTH_M = graph.weight_width(RANGE_M, 0.2)

velocities = arrays(
    np.float64,
    st.tuples(st.integers(0, 8), st.sampled_from([2, 3])),
    elements=st.floats(-1e6, 1e6),
)


@settings(max_examples=100, deadline=None)
@given(u=velocities, v_max=st.one_of(st.just(0.0), st.floats(1e-6, 1e3)))
def test_saturate_invariants(u, v_max):
    out = saturate(u, v_max)
    # hypot does not underflow: ‖(3e-282, 3e-282)‖ is not 0 (saturate does not round it so)
    norms, out_norms = np.hypot.reduce(u, axis=1), np.hypot.reduce(out, axis=1)
    assert out.shape == u.shape and np.all(np.isfinite(out))
    assert np.all(out_norms <= v_max * (1 + 1e-12))
    within = norms <= v_max
    np.testing.assert_array_equal(out[within], u[within])
    clipped = ~within
    np.testing.assert_allclose(out_norms[clipped], v_max, rtol=1e-12)
    if v_max > 0:  # direction kept: same unit vector
        np.testing.assert_allclose(
            out[clipped] / out_norms[clipped, None],
            u[clipped] / norms[clipped, None],
            atol=1e-12,
        )
    np.testing.assert_allclose(saturate(out, v_max), out, rtol=1e-12)  # idempotent
    assert out is not u


def test_saturate_special_limits():
    u = np.array([[3.0, 4.0], [0.0, 0.0], [1e9, 0.0]])
    np.testing.assert_array_equal(saturate(u, None), u)
    np.testing.assert_array_equal(saturate(u, np.inf), u)
    np.testing.assert_array_equal(saturate(u, 0.0), 0.0)
    np.testing.assert_allclose(saturate(u, 2.5), [[1.5, 2.0], [0, 0], [2.5, 0]])
    for bad in (-1.0, np.nan):
        with pytest.raises(ValueError, match="v_max_mps"):
            saturate(u, bad)
    with pytest.raises(ValueError, match="finite"):
        saturate([[np.nan, 0.0]], 1.0)
    with pytest.raises(ValueError, match=r"\(n, m\)"):
        saturate([1.0, 2.0], 1.0)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    g1=st.tuples(*[st.floats(0, 10)] * 3),
    g2=st.tuples(*[st.floats(0, 10)] * 3),
    scale=st.floats(0, 10),
)
def test_combined_is_linear_in_gains_without_saturation(seed, g1, g2, scale):
    rng = np.random.default_rng(seed)
    terms = [rng.normal(size=(5, 3)) for _ in range(3)]
    f1, f2 = combined_control(*terms, *g1), combined_control(*terms, *g2)
    summed = combined_control(*terms, *np.add(g1, g2))
    np.testing.assert_allclose(summed, f1 + f2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        combined_control(*terms, *np.multiply(scale, g1)), scale * f1, rtol=1e-12, atol=1e-12
    )
    parts = sum(
        combined_control(*[t if k == j else 0 * t for k, t in enumerate(terms)], *g1)
        for j in range(3)
    )
    np.testing.assert_allclose(parts, f1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        combined_control(*terms, *g1, v_max_mps=0.5), saturate(f1, 0.5), rtol=1e-15
    )


def test_gains_presets_and_validation():
    assert LawGains() == LawGains(2.0, 1.0, 1.0)
    assert {k: (g.sigma, g.psi, g.zeta) for k, g in GHEDINI_PRESETS.items()} == {
        "none": (0, 0, 0),
        "connectivity_coverage": (2, 0, 1),
        "connectivity_robustness": (2, 1, 0),
        "full": (2, 1, 1),
    }
    assert LawGains.full() == GHEDINI_PRESETS["full"]
    with pytest.raises(TypeError):
        GHEDINI_PRESETS["mine"] = LawGains()  # read-only
    with pytest.raises(ValueError, match="psi"):
        LawGains(psi=-1.0)
    with pytest.raises(ValueError, match="zeta"):
        combined_control(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), zeta=np.nan)
    with pytest.raises(ValueError, match="same shape"):
        combined_control(np.zeros((1, 2)), np.zeros((1, 3)), np.zeros((1, 2)))


def test_swarm_control_matches_direct_kernel_calls():
    pos = ghedini_layout(1)
    n = pos.shape[0]
    edges = graph.range_edges(pos, RANGE_M)
    w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M)
    lam2, vec = graph.fiedler(edges, w)
    out = swarm_control(pos, edges, lam2, vec, width_m=WIDTH_M, comm_range_m=RANGE_M, v_max_mps=1.0)
    off = graph.edge_offsets(edges, pos)
    u_c = connectivity_control(
        edges.receiver, off, lam2, vec, vec[edges.sender], WIDTH_M, 0.2, n, RANGE_M
    )
    u_lj = coverage_control(edges.receiver, off, n)
    rep = oracle_two_hop_reports(edges, pos)
    rob = robustness_control(
        edges.receiver, edges.sender, off, np.arange(n), rep.receiver, rep.relay_id,
        rep.reported_id, rep.reported_offset_m, n, threshold=0.5,
    )  # fmt: skip
    np.testing.assert_array_equal(out.u_c, u_c)
    np.testing.assert_array_equal(out.u_lj, u_lj)
    np.testing.assert_array_equal(out.u_r, rob.u_r)
    np.testing.assert_array_equal(out.u, combined_control(u_c, rob.u_r, u_lj, 2, 1, 1, 1.0))
    assert np.linalg.norm(out.u, axis=1).max() <= 1.0 + 1e-12
    assert np.abs(out.u_c).max() > 0 and np.abs(out.u_lj).max() > 0
    still = swarm_control(pos, edges, lam2, vec, width_m=WIDTH_M, gains=LawGains.none())
    np.testing.assert_array_equal(still.u, 0.0)


def test_oracle_connectivity_law_keeps_a_stretched_chain_connected():
    # A chain at 15 m spacing (R = 16 m) is nearly disconnected; pure u_c should
    # raise λ2 step after step (it mostly pulls the middle together) and keep every link.
    pos = np.column_stack([np.arange(6) * 15.0, np.zeros(6)])
    lam_history = []
    for _ in range(30):
        edges = graph.range_edges(pos, RANGE_M)
        w = graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M, RANGE_M)
        lam2, vec = graph.fiedler(edges, w)
        lam_history.append(lam2)
        out = swarm_control(
            pos, edges, lam2, vec, width_m=WIDTH_M, epsilon=0.01, comm_range_m=RANGE_M,
            gains=LawGains(1.0, 0.0, 0.0), v_max_mps=0.5,
        )  # fmt: skip
        pos = pos + 0.1 * out.u  # 10 Hz
    assert graph.connected_components(graph.range_edges(pos, RANGE_M))[0] == 1
    assert np.all(np.diff(lam_history) > 0)
    assert lam_history[-1] > lam_history[0] + 3e-3


def test_swarm_control_field_like_two_hop_ids_only():
    pos = ghedini_layout(2)
    edges = graph.range_edges(pos, RANGE_M)
    _, vec = graph.fiedler(edges, graph.gaussian_weights(graph.edge_distances(edges, pos), WIDTH_M))
    out = swarm_control(
        pos, edges, 0.1, vec, width_m=WIDTH_M, known_two_hop_positions=False,
        robustness_threshold=np.random.default_rng(0), single_neighbor_vulnerable=True,
    )  # fmt: skip
    assert np.all(np.isfinite(out.u))
    norms = np.linalg.norm(out.u_r, axis=1)
    assert np.all((np.abs(norms - 1) < 1e-12) | (norms == 0))
    with pytest.raises(ValueError, match="positions"):
        swarm_control(pos[:-1], edges, 0.1, vec, width_m=WIDTH_M)
