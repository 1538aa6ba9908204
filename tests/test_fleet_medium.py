"""The air: the simulator's channel and latency models on the vehicles' true positions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmlink.fleet import medium as fm
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario

# Receivers on the x axis at these distances from vehicle 0 (the default range is 16 m).
DISTANCES = [0.0, 5.0, 15.999, 16.0, 16.001, 40.0]


def line_scenario(*overrides: str):
    positions = ", ".join(f"[{d}, 0.0]" for d in DISTANCES)
    return load_scenario(
        "ghedini-2017",
        [
            f"robots.count={len(DISTANCES)}",
            'robots.init="explicit"',
            f"robots.positions=[{positions}]",
            *overrides,
        ],
    )


def positions_of(scenario):
    from swarmlink.fleet.vehicle import start_positions

    return start_positions(scenario)


def within_binomial(k: int, n: int, p: float, z: float = 4.5) -> bool:
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p)) + 1


def test_the_seed_is_the_engines():
    sc = line_scenario("seed=11")
    medium = fm.medium_from_scenario(sc)
    assert medium.init_state().channel.key == build_engine(sc).channel_state.key
    other = fm.medium_from_scenario(sc, seed=12)
    assert other.init_state().channel.key != medium.init_state().channel.key


def test_ideal_disk_delivers_in_range_only():
    sc = line_scenario('radio.channel.kind="ideal"')
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = positions_of(sc)
    for k in range(50):
        state, tx = fm.transmit(medium, state, 0, b"frame %d" % k, k * sc.dt_s, pos)
        # Tried: everyone within the candidate range (the disk), not the sender.
        assert tx.receiver.tolist() == [1, 2, 3]
        assert tx.delivered.all()
        assert [d.receiver for d in tx.deliveries] == [1, 2, 3]
        assert all(d.data == b"frame %d" % k and d.sender == 0 for d in tx.deliveries)
    assert (state.frames, state.attempts, state.delivered, state.lost) == (50, 150, 150, 0)
    # Nobody is within 16 m of the far end.
    state, tx = fm.transmit(medium, state, 5, b"x", 10.0, pos)
    assert tx.receiver.size == 0 and tx.deliveries == ()


def test_bernoulli_loss_matches_the_channel():
    p_loss = 0.3
    sc = line_scenario('radio.channel.kind="bernoulli"', f"radio.channel.loss_prob={p_loss}")
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = positions_of(sc)
    frames = 3000
    per_receiver = np.zeros(len(DISTANCES), dtype=np.int64)
    for k in range(frames):
        state, tx = fm.transmit(medium, state, 0, bytes(40), k * sc.dt_s, pos)
        per_receiver[tx.receiver[tx.delivered]] += 1
    assert state.attempts == 3 * frames
    assert state.delivered + state.lost == state.attempts
    assert within_binomial(state.lost, state.attempts, p_loss)
    for r in (1, 2, 3):
        assert within_binomial(frames - per_receiver[r], frames, p_loss)
    assert per_receiver[4] == per_receiver[5] == 0


def test_draws_are_the_simulators_for_the_same_link_and_step():
    """One frame per robot per loop, at its tick: the engine's own outcomes and arrivals."""
    sc = load_scenario("khepera-lab", ["radio.channel.loss_prob=0.4"])
    engine = build_engine(sc)
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    compared = 0
    pending = {}
    for _ in range(4):
        rec = engine.step()
        # Deliveries of the previous step's frames arrive in this record.
        for rx, tx, arrival in zip(
            rec.packets_receiver, rec.packets_sender, rec.packets_arrival_s, strict=True
        ):
            assert pending.pop((int(tx), int(rx))) == pytest.approx(arrival, abs=1e-12)
        assert not pending
        engine_links = {
            (int(t), int(r)): bool(d)
            for t, r, d in zip(
                rec.attempts_sender, rec.attempts_receiver, rec.attempts_delivered, strict=True
            )
        }
        medium_links = {}
        for s in np.flatnonzero(rec.pack.transmitted & rec.alive):
            frame = bytes(int(rec.pack.frame_bytes[s]))
            state, out = fm.transmit(
                medium, state, int(s), frame, rec.tick_time_s[s], rec.positions_m, rec.alive
            )
            assert out.step == rec.step
            for r, d in zip(out.receiver, out.delivered, strict=True):
                medium_links[(int(s), int(r))] = bool(d)
            for d in out.deliveries:
                pending[(d.sender, d.receiver)] = d.deliver_at_s
        assert medium_links == engine_links
        compared += len(engine_links)
    assert compared > 100


def test_latency_is_the_models():
    # The field radio's latency (80 kb/s, 6 ms per frame, 230 400 baud) on a sure disk.
    sc = load_scenario(
        "field-study", ['radio.channel.kind="ideal"', "radio.channel.comm_range_m=200"]
    )
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = np.array([[0.0, 0.0, 10.0], [50.0, 0.0, 12.0], [0.0, 80.0, 14.0]])
    short, long = bytes(120), bytes(400)  # one frame, and two (max_frame_bytes = 250)
    assert medium.frames_for(len(short)) == 1 and medium.frames_for(len(long)) == 2
    state, tx1 = fm.transmit(medium, state, 0, short, 3.05, pos)
    state, tx2 = fm.transmit(medium, state, 0, long, 3.15, pos)
    for tx, data in ((tx1, short), (tx2, long)):
        delay = float(medium.latency.link_delay_s(len(data), medium.frames_for(len(data))))
        assert delay > 0
        assert medium.frame_plan(len(data)) == (medium.frames_for(len(data)), delay)
        assert len(tx.deliveries) == 2
        for d in tx.deliveries:
            assert d.deliver_at_s == d.send_time_s + delay
            assert d.distance_m == pytest.approx(np.linalg.norm(pos[d.receiver] - pos[0]))
    assert tx2.deliveries[0].deliver_at_s - 3.15 > tx1.deliveries[0].deliver_at_s - 3.05


def test_same_sends_same_deliveries_and_seeds_differ():
    sc = line_scenario('radio.channel.kind="bernoulli"', "radio.channel.loss_prob=0.5")
    pos = positions_of(sc)
    rng = np.random.default_rng(0)
    sends = [(int(rng.integers(0, 4)), float(t)) for t in np.sort(rng.uniform(0, 30, 400))]

    def outcomes(medium):
        state = medium.init_state()
        out = []
        for sender, t in sends:
            state, tx = fm.transmit(medium, state, sender, b"abc", t, pos)
            out.append((tx.step, tx.receiver.tolist(), tx.delivered.tolist()))
        return out

    a = outcomes(fm.medium_from_scenario(sc))
    assert a == outcomes(fm.medium_from_scenario(sc))
    assert a != outcomes(fm.medium_from_scenario(sc, seed=99))


def test_a_senders_frames_get_increasing_steps():
    sc = line_scenario('radio.channel.kind="ideal"')
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = positions_of(sc)
    steps = []
    for t in (0.01, 0.02, 0.15, 0.3, 0.30000000000000004, 2.0):
        state, tx = fm.transmit(medium, state, 0, b"a", t, pos)
        steps.append(tx.step)
    assert steps == [0, 1, 2, 3, 4, 20]
    # Another sender keeps its own count; k·T computed in floats is step k.
    state, tx = fm.transmit(medium, state, 1, b"b", 3 * 0.1, pos)
    assert tx.step == 3


def test_only_listening_vehicles_receive():
    sc = line_scenario('radio.channel.kind="ideal"')
    medium = fm.medium_from_scenario(sc)
    listening = np.array([True, False, True, True, True, True])
    state, tx = fm.transmit(medium, medium.init_state(), 0, b"a", 0.0, positions_of(sc), listening)
    assert tx.receiver.tolist() == [2, 3]
    assert state.attempts == 2


def test_gilbert_elliott_links_keep_their_chain():
    sc = line_scenario(
        'radio.channel.kind="gilbert_elliott"',
        "radio.channel.p_good_to_bad=0.05",
        "radio.channel.p_bad_to_good=0.2",
    )
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = positions_of(sc)
    lost_runs = []
    run = 0
    for k in range(1200):
        # Two frames in some loop periods: the second is drawn at the next step.
        state, tx = fm.transmit(medium, state, 0, b"a", k * 0.05, pos)
        ok = bool(tx.delivered[tx.receiver == 1][0])
        if not ok:
            run += 1
        elif run:
            lost_runs.append(run)
            run = 0
    assert state.channel.n_links == 3
    # Bursts: losses come in runs longer than independent losses would give.
    assert np.mean(lost_runs) > 1.5
    assert within_binomial(state.lost, state.attempts, 0.2, z=15)


def test_transmit_checks_its_input():
    sc = line_scenario()
    medium = fm.medium_from_scenario(sc)
    state = medium.init_state()
    pos = positions_of(sc)
    with pytest.raises(ValueError, match="sender"):
        fm.transmit(medium, state, 6, b"a", 0.0, pos)
    with pytest.raises(ValueError, match="send_time_s"):
        fm.transmit(medium, state, 0, b"a", -1.0, pos)
    with pytest.raises(ValueError, match="send_time_s"):
        fm.transmit(medium, state, 0, b"a", math.nan, pos)
    with pytest.raises(ValueError, match="positions_m"):
        fm.transmit(medium, state, 0, b"a", 0.0, pos[:, :2])
