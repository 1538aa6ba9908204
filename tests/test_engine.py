"""The swarm engine end to end: determinism, law-mode connectivity, failures, radio effects."""

from __future__ import annotations

import hashlib
from pathlib import Path

import networkx as nx
import numpy as np
import pyarrow.parquet as pq
import pytest

from swarmlink import graph
from swarmlink.runtime.messages import MessageKind
from swarmlink.sim.build import build_engine
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import load_scenario


def _digest(directory: Path) -> dict[str, str]:
    """SHA-256 of every output file except the timing-dependent summary."""
    out = {}
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.name != "summary.json":
            out[str(path.relative_to(directory))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def test_same_seed_gives_byte_identical_outputs(tmp_path):
    sc = load_scenario("field-study", ["duration_s=20"])
    run_scenario(sc, tmp_path / "a", progress=False)
    run_scenario(sc, tmp_path / "b", progress=False)
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert a == b
    assert any(name.startswith("field/") for name in a)
    assert "truth.parquet" in a and "links.parquet" in a


def test_different_seed_gives_different_loss_draws(tmp_path):
    base = ["duration_s=20", "radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.3"]
    sc = load_scenario("khepera-lab", base)
    run_scenario(sc, tmp_path / "a", progress=False)
    run_scenario(load_scenario("khepera-lab", [*base, "seed=99"]), tmp_path / "b", progress=False)
    la = pq.read_table(tmp_path / "a" / "links.parquet").column("delivered").to_numpy()
    lb = pq.read_table(tmp_path / "b" / "links.parquet").column("delivered").to_numpy()
    n = min(la.size, lb.size)
    assert n > 1000
    assert not np.array_equal(la[:n], lb[:n])
    # Both hit the configured loss rate.
    for draws in (la, lb):
        assert abs((1 - draws.mean()) - 0.3) < 4 * np.sqrt(0.3 * 0.7 / draws.size)


def test_loss_draws_do_not_depend_on_robot_order():
    """Reversing the robot ids changes processing order, not any link's fate."""
    over = ["duration_s=3", "radio.channel.kind=bernoulli", "radio.channel.loss_prob=0.4"]
    sc = load_scenario("khepera-lab", over)
    engine = build_engine(sc)
    rec = engine.step()
    n = engine.n
    # Same links evaluated by the channel directly, in reverse order.
    tx, rx, dist = rec.attempts_sender, rec.attempts_receiver, rec.attempts_distance_m
    rev = np.arange(tx.size)[::-1]
    state = engine.channel.init_state(0)
    engine2 = build_engine(sc)
    state = engine2.channel_state
    _, delivered_rev = engine2.channel.deliver(
        state, engine.ids[tx[rev]], engine.ids[rx[rev]], dist[rev], 0
    )
    assert np.array_equal(delivered_rev[::-1], rec.attempts_delivered)
    assert n == 8


def test_ghedini_law_keeps_swarm_connected_with_pi_consensus(tmp_path):
    sc = load_scenario("ghedini-2017", ["duration_s=30"])
    result = run_scenario(sc, tmp_path, progress=False)
    truth = pq.read_table(tmp_path / "truth.parquet", columns=["components", "lambda2_true"])
    assert result.summary["connected_fraction"] == 1.0
    assert np.all(truth.column("components").to_numpy() == 1)
    assert np.all(truth.column("lambda2_true").to_numpy() > sc.law.epsilon)


def test_failed_robots_stop_sending_receiving_and_moving():
    sc = load_scenario(
        "khepera-lab",
        ["failures.kind=scheduled", "failures.schedule=[[2, 1.0]]", "duration_s=4"],
    )
    engine = build_engine(sc)
    records = [engine.step() for _ in range(sc.n_steps)]
    after = [r for r in records if r.time_s >= 1.0]
    dead = 2
    for r in after:
        assert not r.alive[dead]
        assert not r.pack.transmitted[dead]
        assert not np.any(r.attempts_sender == dead)
        assert not np.any(r.attempts_receiver == dead)
        assert not np.any(r.packets_receiver == dead)
        assert not np.any(r.table.receiver == dead)
    positions = np.array([r.positions_m[dead] for r in after])
    assert np.allclose(positions, positions[0])


def test_exponential_failures_hit_target_fraction():
    fractions = []
    for seed in range(6):
        sc = load_scenario(
            "large-swarm",
            [
                "robots.count=300",
                "robots.arena_m=[120.0, 120.0]",
                "duration_s=2",
                "failures.kind=exponential",
                "failures.target_fraction=0.4",
                f"seed={seed}",
            ],
        )
        engine = build_engine(sc)
        fractions.append(np.mean(engine.failure_time_s <= sc.duration_s))
    mean = float(np.mean(fractions))
    assert abs(mean - 0.4) < 4 * np.sqrt(0.4 * 0.6 / (300 * 6))


def test_backlog_grows_when_offered_load_exceeds_budget():
    """Eight drones' field traffic (a relay per other drone per step) does not fit the
    190-byte packet: the FIFO grows. Three drones' traffic fits: no backlog."""
    eight = load_scenario(
        "field-study",
        [
            "duration_s=8",
            "robots.count=8",
            "robots.ids=[21, 22, 23, 24, 25, 26, 27, 28]",
            "logging.field_logs=false",
        ],
    )
    engine = build_engine(eight)
    queues = [engine.step().pack.queue_length.max() for _ in range(eight.n_steps)]
    assert queues[-1] > queues[len(queues) // 2] > 0

    three = load_scenario("field-study", ["duration_s=8", "logging.field_logs=false"])
    engine = build_engine(three)
    queues = [engine.step().pack.queue_length.max() for _ in range(three.n_steps)]
    assert max(queues) == 0


@pytest.mark.parametrize("estimator", ["flooded_state", "power_iteration", "pi_consensus"])
@pytest.mark.parametrize("budget", [110, 190])
def test_law_traffic_always_fits_the_budget(estimator, budget):
    """The law program plans its packet (estimate, records, 2-hop chunk) within the
    budget: the FIFO never holds a message, whatever the estimator."""
    sc = load_scenario(
        "ghedini-2017",
        [
            "duration_s=3",
            f"radio.stack.payload_budget_bytes={budget}",
            "law.psi=1",
            f"estimator.kind={estimator}",
            "radio.channel.kind=bernoulli",
            "radio.channel.loss_prob=0.1",
        ],
    )
    engine = build_engine(sc)
    assert engine.law.plan.total_bytes <= budget
    for _ in range(sc.n_steps):
        rec = engine.step()
        assert rec.pack.queue_length.max() == 0
        assert rec.pack.payload_bytes.max() <= budget


def test_law_budget_too_small_is_a_clear_error():
    sc = load_scenario(
        "ghedini-2017",
        ["radio.stack.payload_budget_bytes=30", "estimator.kind=flooded_state", "law.psi=1"],
    )
    with pytest.raises(ValueError, match="payload budget 30 B"):
        build_engine(sc)


def test_packets_never_exceed_budget_and_every_message_kind_flows():
    """At 100 bytes the plan shrinks records and chunk; flood records and chunks both flow;
    nothing is rejected (oversize rejection itself: tests/test_radio_stack.py)."""
    sc = load_scenario("ghedini-2017", ["duration_s=1", "radio.stack.payload_budget_bytes=100"])
    engine = build_engine(sc)
    sent_kinds = set()
    for _ in range(sc.n_steps):
        rec = engine.step()
        assert rec.pack.payload_bytes.max() <= 100
        sent_kinds |= set(rec.inbox.kind.tolist())
    assert engine.stack_state.counters.rejected_oversize.sum() == 0
    assert {int(MessageKind.NEIGHBORS), int(MessageKind.FLOOD)} <= sent_kinds


def test_buzz_encoding_that_cannot_fit_is_refused():
    """PI consensus as a Buzz float table (96 B) cannot fit 100 − 4 B: a clear error."""
    sc = load_scenario(
        "ghedini-2017",
        [
            "radio.stack.payload_budget_bytes=100",
            "estimator.encoding=buzz",
            "estimator.kind=pi_consensus",
        ],
    )
    with pytest.raises(ValueError, match="cannot carry PIConsensus"):
        build_engine(sc)


@pytest.mark.parametrize("purge", ["periodic", "every_tick"])
def test_neighbour_table_purge_policies(purge):
    """A robot that fails stays in ROSBuzz tables until the 20 s purge, not in ARGoS's."""
    sc = load_scenario(
        "khepera-lab",
        [
            "failures.kind=scheduled",
            "failures.schedule=[[0, 0.5]]",
            "duration_s=3",
            f"neighbors.purge={purge}",
            "neighbors.purge_period_s=2.0",
            "radio.channel.kind=ideal",
        ],
    )
    engine = build_engine(sc)
    dead_id = int(engine.ids[0])
    seen = []
    for _ in range(sc.n_steps):
        rec = engine.step()
        seen.append((rec.time_s, bool(np.any(rec.table.sender == dead_id))))
    after_fail = [s for t, s in seen if 0.7 <= t < 2.0]
    after_purge = [s for t, s in seen if t >= 2.1]
    if purge == "periodic":
        assert all(after_fail)
    else:
        assert not any(after_fail)
    assert not any(after_purge)


def test_targeted_failure_hits_the_most_central_robot_at_its_time():
    line = "[" + ", ".join(f"[{x:.1f}, 1.5]" for x in np.arange(8) * 0.4 + 0.1) + "]"
    sc = load_scenario(
        "khepera-lab",
        [
            "robots.init=explicit",
            f"robots.positions={line}",
            "failures.kind=targeted",
            "failures.targeted_count=1",
            "failures.targeted_time_s=1.0",
            "law.comm_range_m=0.5",
            "duration_s=2",
        ],
    )
    engine = build_engine(sc)
    records = [engine.step() for _ in range(sc.n_steps)]
    before = [r for r in records if r.time_s < 1.0]
    after = [r for r in records if r.time_s >= 1.0]
    assert all(r.alive.all() for r in before)
    # Oracle: networkx betweenness of the true graph at that moment (robots have moved).
    edges = graph.range_edges(after[0].positions_m[:, :2], 0.5)
    central = nx.betweenness_centrality(edges.to_networkx())
    victim = max(sorted(central), key=lambda i: central[i])
    assert central[victim] > 0
    expected = [i != victim for i in range(8)]
    assert all(r.alive.tolist() == expected for r in after)


def _large_swarm(n: int, *extra: str):
    import math

    from swarmlink.sim.scenario import load_scenario

    side = math.sqrt(n / (1000 / 220.0**2))
    return load_scenario(
        "large-swarm",
        [f"robots.count={n}", f"robots.arena_m=[{side:.3f}, {side:.3f}]",
         "robots.require_connected=false", *extra],
    )  # fmt: skip


def test_pairs_found_ahead_on_a_second_thread_give_the_same_run(monkeypatch):
    """Neighbour pairs found on a thread while the programs run (``threads >= 2``):
    the same links, draws and deliveries, step by step, with loss and failures."""
    import threading

    import swarmlink.sim.engine as engine_module
    from swarmlink.sim.build import build_engine

    scenario = _large_swarm(
        300, "radio.channel.loss_prob=0.1", "failures.kind=\"exponential\"",
        "failures.target_fraction=0.3", "duration_s=3.0",
    )  # fmt: skip
    plain, ahead = build_engine(scenario), build_engine(scenario)
    ahead.pairs_ahead = True
    where = []
    pairs = engine_module._pairs

    def recorded(*args):
        where.append(threading.current_thread().name)
        return pairs(*args)

    monkeypatch.setattr(engine_module, "_pairs", recorded)
    used = 0
    for _ in range(25):
        a, b = plain.step(), ahead.step()
        used += ahead._pairs_job is None  # taken by the channel, not left over
        np.testing.assert_array_equal(a.positions_m, b.positions_m)
        np.testing.assert_array_equal(a.alive, b.alive)
        np.testing.assert_array_equal(a.attempts_sender, b.attempts_sender)
        np.testing.assert_array_equal(a.attempts_receiver, b.attempts_receiver)
        np.testing.assert_array_equal(a.attempts_delivered, b.attempts_delivered)
        np.testing.assert_array_equal(a.packets_receiver, b.packets_receiver)
    assert used == 25
    # The plain engine's 25 on the main thread, the other's 25 on the pairs thread.
    assert sorted(set(where)) == ["MainThread", where[-1]] and where[-1] != "MainThread"
    assert where.count("MainThread") == 25 and len(where) == 50
    assert 0 < np.count_nonzero(~b.alive) < b.alive.size  # some robots failed
    np.testing.assert_array_equal(plain.positions, ahead.positions)


def test_pairs_of_other_positions_are_not_used():
    """A pairs job started on positions that were replaced since is recomputed."""
    from concurrent.futures import Future

    from swarmlink.sim.build import build_engine

    engine = build_engine(_large_swarm(100))
    stale = Future()
    stale.set_result(np.zeros((0, 2), dtype=np.int64))  # no pairs at all
    engine._pairs_job = (engine.positions.copy(), stale)  # another array
    pairs = engine._pairs()
    assert pairs.shape[0] > 0 and engine._pairs_job is None
    engine._pairs_job = (engine.positions, stale)  # these very positions: used as is
    assert engine._pairs().shape[0] == 0


def test_threads_start_the_pairs_thread_only_for_large_swarms():
    from swarmlink.fleet.node import NodeEngine
    from swarmlink.sim.build import build_engine
    from swarmlink.sim.engine import PAIRS_AHEAD_MIN_ROBOTS

    small = _large_swarm(PAIRS_AHEAD_MIN_ROBOTS - 1)
    large = _large_swarm(PAIRS_AHEAD_MIN_ROBOTS)
    assert not build_engine(large).pairs_ahead
    assert not build_engine(small, threads=2).pairs_ahead
    assert build_engine(large, threads=2).pairs_ahead
    # A robot process's engine sends over a network: it never draws the channel.
    assert not build_engine(large, threads=2, engine_cls=NodeEngine).pairs_ahead


def test_a_step_without_senders_leaves_no_pairs_job():
    from swarmlink.sim.build import build_engine

    engine = build_engine(_large_swarm(100))
    engine.pairs_ahead = True
    engine.failure_time_s[:] = 0.0  # every robot down: nobody transmits
    engine.step()
    assert engine._pairs_job is None


def test_a_forked_child_runs_the_threaded_step_with_threads_of_its_own():
    """The thread pools (pairs, 2-hop pass, 2-hop kernel halves) are process state: a
    child forked after they ran gets fresh ones instead of waiting on its parent's."""
    import os
    import signal
    import time

    from swarmlink.sim.build import build_engine

    if not hasattr(os, "fork"):
        pytest.skip("no fork here")
    scenario = _large_swarm(300)
    engine = build_engine(scenario, threads=2)
    engine.pairs_ahead = True
    for _ in range(3):
        engine.step()  # the pools now exist, with threads, in this process
    pid = os.fork()
    if pid == 0:  # the child: same steps on its own threads, or killed by the alarm
        signal.alarm(60)
        try:
            for _ in range(3):
                engine.step()
            code = 0
        except BaseException:
            code = 1
        os._exit(code)
    deadline = time.monotonic() + 90
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("the forked child hung on its thread pools")
        time.sleep(0.05)
    assert os.waitstatus_to_exitcode(status) == 0
