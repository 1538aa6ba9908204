"""Closed loop through the engine and the 190-byte stack: the flooded-state law keeps the
swarm connected, stays within its packet, and never acts on an invalid estimate."""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink import graph
from swarmlink.sim.build import build_engine
from swarmlink.sim.engine import true_lambda2
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import load_scenario

RANGE_M = 16.0
WIDTH_M = graph.weight_width(RANGE_M, 0.2)
GUARD_M = 0.8 * RANGE_M

GAINS_2_0_0 = ["law.psi=0", "law.zeta=0"]
LOSSY = ["radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.1"]


def run_steps(engine, steps: int, each=None):
    """Step the engine; per step: (true λ2, components, estimates, max queue, max bytes)."""
    out = []
    for _ in range(steps):
        rec = engine.step()
        lam, comps = true_lambda2(rec.positions_m[:, :2], rec.alive, RANGE_M, WIDTH_M)
        out.append(
            (
                lam,
                comps,
                None if rec.lambda2_estimate is None else rec.lambda2_estimate.copy(),
                int(rec.pack.queue_length.max(initial=0)),
                int(rec.pack.payload_bytes.max(initial=0)),
            )
        )
        if each is not None:
            each(engine, rec)
    return out


@pytest.fixture(scope="module")
def ghedini_runs():
    base = ["duration_s=30", "robots.ghedini_network=3", *GAINS_2_0_0, *LOSSY]
    runs = {}
    for kind in ("flooded_state", "oracle"):
        sc = load_scenario("ghedini-2017", [*base, f"estimator.kind={kind}"])
        engine = build_engine(sc)
        steps = round(sc.duration_s * sc.loop_rate_hz)
        assert steps == 300
        runs[kind] = (engine, run_steps(engine, steps))
    return runs


def test_flooded_state_run_stays_connected_within_the_packet(ghedini_runs):
    engine, hist = ghedini_runs["flooded_state"]
    assert engine.law.plan.total_bytes <= 190
    assert engine.law.plan.records_per_step >= 10  # compact records: most of the swarm
    comps = np.array([h[1] for h in hist])
    assert np.all(comps == 1)
    assert max(h[3] for h in hist) == 0  # nothing ever waits in the FIFO
    payload = max(h[4] for h in hist)
    assert 0 < payload <= 190
    assert payload <= engine.law.plan.total_bytes


def test_flooded_state_estimate_tracks_the_truth(ghedini_runs):
    _, hist = ghedini_runs["flooded_state"]
    errors = []
    for lam, _, est, _, _ in hist[100:]:  # after 10 s
        assert lam > 0
        est = est[np.isfinite(est)]
        assert est.size == 20
        errors.append(np.median(np.abs(est - lam) / lam))
    assert np.median(errors) <= 0.05
    assert np.max(errors) <= 0.15


def test_flooded_state_law_is_close_to_the_oracle_law(ghedini_runs):
    final_flooded = ghedini_runs["flooded_state"][1][-1][0]
    final_oracle = ghedini_runs["oracle"][1][-1][0]
    _, hist_oracle = ghedini_runs["oracle"]
    assert all(h[1] == 1 for h in hist_oracle)
    assert final_oracle > 0.2
    assert final_flooded >= 0.8 * final_oracle


def test_flooded_state_estimates_become_valid(ghedini_runs):
    engine, _ = ghedini_runs["flooded_state"]
    assert engine.last_law_output.estimate_valid.all()
    np.testing.assert_array_equal(
        engine.law.estimator.n_robots_estimate(engine.law_state.estimator), 20
    )


# --- dispersal: u_c must hold the swarm --------------------------------------------


def test_dispersal_splits_without_u_c():
    sc = load_scenario("dispersal", ["duration_s=40", "law.sigma=0"])
    engine = build_engine(sc)
    split_at = None
    for k in range(400):
        rec = engine.step()
        if true_lambda2(rec.positions_m[:, :2], rec.alive, RANGE_M, WIDTH_M)[1] > 1:
            split_at = k
            break
    assert split_at is not None, "the goals pull the swarm apart without u_c"
    assert split_at > 10  # it starts connected


def test_dispersal_holds_with_the_decentralized_law():
    sc = load_scenario("dispersal", ["duration_s=40", "logging.every_n_steps=1"])
    assert sc.law.sigma > 0 and sc.estimator.kind == "flooded_state"
    s = run_scenario(sc, None, progress=False).summary
    assert s["steps"] == 400
    assert s["connected_fraction"] == 1.0
    assert s["final_lambda2"] > 0.0
    assert s["estimate_valid_fraction"] > 0.8
    assert s["goal_progress"] > 0.05  # it does stretch toward the goals
    assert s["queue_peak"] == 0 and s["rejected_oversize"] == 0


# --- a capped flood: invalid early, never acted on ---------------------------------


def test_capped_flood_invalid_estimates_do_not_drive_u_c():
    """60-byte packets carry 3 records: the flood needs time to cover the swarm. With only
    u_c (gains (2, 0, 0), no goal) a robot without a valid estimate must not move."""
    sc = load_scenario(
        "ghedini-2017", ["radio.stack.payload_budget_bytes=60", *GAINS_2_0_0, "duration_s=6"]
    )
    engine = build_engine(sc)
    assert 1 <= engine.law.plan.records_per_step <= 4
    assert engine.law.plan.total_bytes <= 60
    invalid_counts, moving_valid = [], 0

    def check(eng, rec):
        nonlocal moving_valid
        out = eng.last_law_output
        valid = out.estimate_valid
        invalid_counts.append(int((~valid).sum()))
        np.testing.assert_array_equal(out.velocity_mps[~valid], 0.0)
        moving_valid += int((np.linalg.norm(out.velocity_mps[valid], axis=1) > 0).sum())

    hist = run_steps(engine, 60, check)
    assert all(h[1] == 1 for h in hist)
    assert max(h[4] for h in hist) <= 60
    assert invalid_counts[0] == 20  # nobody is valid at the start
    assert min(invalid_counts[:5]) > 0
    assert invalid_counts[-1] == 0  # the flood got there
    assert moving_valid > 0  # valid robots do act


def test_capped_flood_with_coverage_guards_invalid_robots():
    """Same cap with u_LJ on (gains (2, 0, 1)): invalid robots still move, but never away
    from a neighbour beyond the guard radius, and the swarm stays connected."""
    sc = load_scenario(
        "ghedini-2017", ["radio.stack.payload_budget_bytes=60", "law.psi=0", "duration_s=10"]
    )
    engine = build_engine(sc)
    guarded = 0
    first_invalid = []

    def check(eng, rec):
        nonlocal guarded
        out = eng.last_law_output
        invalid = ~out.estimate_valid
        first_invalid.append(int(invalid.sum()))
        t = rec.table
        dist = np.linalg.norm(t.offset_m[:, :2], axis=1)  # what the guard measures
        sel = invalid[t.receiver] & (t.range_m <= RANGE_M) & (dist > GUARD_M)
        unit = t.offset_m[sel][:, :2] / dist[sel, None]
        dots = np.einsum("em,em->e", out.velocity_mps[t.receiver[sel]], unit)
        assert np.all(dots >= -1e-9)
        guarded += int(sel.sum())

    hist = run_steps(engine, 100, check)
    assert all(h[1] == 1 for h in hist)
    assert first_invalid[0] == 20 and first_invalid[-1] == 0
    assert guarded > 0  # the guard had links to watch


# --- nothing reads the scenario's robot count --------------------------------------


def test_pi_consensus_is_not_told_the_robot_count():
    sc = load_scenario("ghedini-2017", ["estimator.kind=pi_consensus"])
    assert sc.robots.count == 20
    engine = build_engine(sc)
    params = engine.law.estimator.params
    assert getattr(params, "n_robots", None) is None


def test_flooded_state_starts_knowing_only_itself():
    sc = load_scenario("ghedini-2017", [*LOSSY])
    engine = build_engine(sc)
    est = engine.law.estimator
    assert not hasattr(est.params, "n_robots")
    np.testing.assert_array_equal(est.n_robots_estimate(engine.law_state.estimator), 0)
    engine.step()  # step 0: nothing received yet, only its own GPS fix
    np.testing.assert_array_equal(est.n_robots_estimate(engine.law_state.estimator), 1)
    assert not engine.last_law_output.estimate_valid.any()
    engine.step()
    count = est.n_robots_estimate(engine.law_state.estimator)
    assert np.all(count > 1) and np.all(count <= 20)
