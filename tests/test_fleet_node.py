"""A node runs the simulator's programs: nodes wired in memory fly the simulator's swarm.

Every robot gets its own :class:`NodeEngine` (only its row alive), its packets go
through the real wire codec (bytes) to the robots within range one step later, in the
simulator's arrival order, and each node integrates its own velocity — no shared
state. The positions, λ̂2 estimates and neighbour tables must match the simulator's
engine on the same scenario, and so must a user script's state (what its listeners
heard). The only difference on the way is the GPS header (ENU → lat/lon → ENU, ~1e-9 m),
so positions agree to 1e-6 m, not bit for bit.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmlink import geo
from swarmlink.errors import ScriptError
from swarmlink.fleet.node import NodeEngine, ReceivedPacket
from swarmlink.radio import latency as radio_latency
from swarmlink.radio import wire
from swarmlink.sim.build import build_engine, true_graph_range_m
from swarmlink.sim.engine import integrate_positions
from swarmlink.sim.scenario import load_scenario

MAX_FLOOD = Path(__file__).resolve().parents[1] / "examples" / "max_flood.py"
HERE = Path(__file__).resolve()


class Rally:
    """A user script that steers by what it hears (messages, not only the headers).

    Broadcasts a table and a string; heads for the neighbour that reports the fewest
    neighbours, faster the more ids it has heard of. ``log`` keeps every message.
    """

    def init(self, robot):
        self.log = []
        self.known = {robot.id}
        self.loneliest = None
        robot.neighbors.listen("hi", self.on_hi)
        robot.neighbors.listen("ids", self.on_ids)

    def on_hi(self, topic, value, rid):
        self.log.append((topic, value, rid))
        if self.loneliest is None or value["n"] < self.loneliest[1]:
            self.loneliest = (rid, value["n"])

    def on_ids(self, topic, value, rid):
        self.log.append((topic, value, rid))
        self.known.update(int(i) for i in value.split(",") if i)

    def step(self, robot):
        n = robot.neighbors.count()
        robot.neighbors.broadcast("hi", {"id": robot.id, "n": n, "k": robot.step_index})
        robot.neighbors.broadcast("ids", ",".join(str(i) for i in sorted(self.known)[:6]))
        target = self.loneliest and robot.neighbors.get(self.loneliest[0])
        self.loneliest = None
        if target is not None:
            speed = 0.02 * len(self.known)
            robot.set_velocity(speed * math.sin(target.azimuth), speed * math.cos(target.azimuth))


class Stigmergy:
    """A script whose topic the field traffic's STIGMERGY claims on the wire."""

    def step(self, robot):
        robot.neighbors.broadcast("v", robot.id)


class NotANumber:
    """A script that broadcasts a value no Buzz message carries."""

    def step(self, robot):
        robot.neighbors.broadcast("x", float("nan"))


SCENARIO = [
    "duration_s=4",
    "robots.loop_phase='random'",  # distinct arrival times: the order is the air's, not a tie
    "robots.period_jitter_s=0.0",
    "radio.channel.kind='ideal'",
]


@pytest.mark.parametrize(
    "extra",
    [
        [],  # ghedini-2017: flooded-state λ2, u_c + u_r + u_LJ
        ["estimator.kind='power_iteration'", "law.psi=0.0"],
        ["traffic.alg=true", "traffic.rob=true", "traffic.lej=true", "traffic.tel=true"],
        ["mode=script", f"script={MAX_FLOOD}:MaxFlood"],  # the shipped example
        ["mode=script", f"script={HERE}:Rally", "traffic.alg=true"],  # moves on messages
    ],
)
def test_nodes_wired_in_memory_match_the_simulator(extra):
    sc = load_scenario("ghedini-2017", SCENARIO + extra)
    sim = build_engine(sc)
    n = sim.n
    ids = [int(i) for i in sim.ids]
    index_of = {r: i for i, r in enumerate(ids)}
    outbox: list[tuple[int, bytes]] = []
    nodes = []
    for i in range(n):
        engine = build_engine(sc, engine_cls=NodeEngine)
        engine.attach(i, lambda data, i=i: outbox.append((i, data)), sc.robots.geo_origin)
        nodes.append(engine)
    positions = sim.positions.copy()
    sent_from = positions.copy()  # positions when last step's packets went out
    range_m = true_graph_range_m(sc)
    steps = round(sc.duration_s * sc.loop_rate_hz)
    waiting: list[tuple[int, int, ReceivedPacket]] = []  # (deliver step, receiver, packet)
    for k in range(steps):
        # The air: last step's packets to every robot in range, delivered at the step the
        # simulator's latency model gives (each robot ticks at its own phase).
        sent, outbox[:] = list(outbox), []
        for sender, data in sent:
            decoded = wire.decode_packet_bytes(data, index_of, nodes[0].wire_schema)
            h = decoded.header
            delay = float(sim.latency.link_delay_s(np.array([len(data)]))[0])
            pos = geo.geodetic_to_enu(
                np.array([h.latitude_deg, h.longitude_deg, h.altitude_m]), *sc.robots.geo_origin
            )
            for rx in range(n):
                d = np.linalg.norm(sent_from[rx, :2] - sent_from[sender, :2])
                if rx != sender and d <= range_m:
                    step = radio_latency.delivery_step(
                        h.send_time_s, delay, sim.phase_s[rx], sim.period_s
                    )
                    packet = ReceivedPacket(
                        sender,
                        h.send_time_s + delay,
                        h.send_time_s,
                        len(data),
                        h.packet_number,
                        pos,
                        decoded.messages,
                        decoded.user,
                    )
                    waiting.append((max(int(step), k), rx, packet))
        for item in [w for w in waiting if w[0] == k]:
            nodes[item[1]].pending.append(item[2])
        waiting = [w for w in waiting if w[0] > k]
        rec = sim.step()
        for i, node in enumerate(nodes):
            node.positions = np.where(np.arange(n)[:, None] == i, positions, node.positions)
            node.clock_s = float(sim.phase_s[i]) + k * node.period_s
            node_rec = node.step()
            mine = node_rec.table.receiver == i
            theirs = rec.table.receiver == i
            np.testing.assert_array_equal(node_rec.table.sender[mine], rec.table.sender[theirs])
            np.testing.assert_allclose(
                node_rec.table.range_m[mine], rec.table.range_m[theirs], rtol=0, atol=1e-6
            )
            if node.last_law_output is not None:
                a = node.last_law_output.lambda2_estimate[i]
                b = sim.last_law_output.lambda2_estimate[i]
                assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-6, abs=1e-9)
            if node.script is not None:
                # What the script heard and made of it: its whole state, and robot.vars.
                (node_robot, node_script), (robot, script) = (
                    node.script_state[i],
                    sim.script_state[i],
                )
                assert vars(node_script) == vars(script), f"robot {ids[i]} at step {k}"
                assert node_robot.vars == robot.vars
        sent_from = positions.copy()
        # Each node moves its own body with the velocity its law commanded.
        for i, node in enumerate(nodes):
            if node.last_velocity is not None:
                v = np.zeros((n, len(node.last_velocity)))
                v[i] = node.last_velocity
                moving = np.arange(n) == i
                positions = integrate_positions(positions, v, sim.period_s, moving)
        np.testing.assert_allclose(positions, sim.positions, rtol=0, atol=1e-6)
    assert sum(node.packets_sent for node in nodes) > 0
    assert not any(node.wire_errors for node in nodes)
    if sim.script is not None:
        # The scripts did talk, and moved: the comparison above is not of idle robots.
        heard = [vars(script) for _, script in sim.script_state]
        assert sum(len(h.get("heard_from", h.get("log", ()))) for h in heard) > n
        assert np.abs(sim.positions - build_engine(sc).positions).max() > 0.05


def _node(sc, index=0):
    sent: list[bytes] = []
    engine = build_engine(sc, engine_cls=NodeEngine)
    engine.attach(index, sent.append, sc.robots.geo_origin)
    return engine, sent


def test_a_script_message_the_wire_cannot_carry_is_a_counted_loss():
    # A script topic that the field traffic's STIGMERGY claims on the wire ("v"): the
    # simulator moves it (it never serialises), the node cannot send it as a USER
    # message. Its packet is lost, counted with the reason, and the node runs on.
    sc = load_scenario(
        "ghedini-2017", [*SCENARIO, "mode=script", f"script={HERE}:Stigmergy", "traffic.alg=true"]
    )
    sim = build_engine(sc)
    for _ in range(5):
        sim.step()
    node, sent = _node(sc)
    for _ in range(5):
        node.step()
    assert node.wire_errors == node.stack_state.counters.packets_sent[0] > 0
    assert node.packets_sent == 0 and not sent
    assert "its topic 'v' would be read as STIGMERGY" in node.last_wire_error


def test_a_script_value_no_buzz_message_carries_is_the_simulators_script_error():
    # broadcast() sizes and checks a value with the wire's own codec, so a value the
    # wire could not carry never reaches it: node and simulator raise the same error.
    sc = load_scenario("ghedini-2017", [*SCENARIO, "mode=script", f"script={HERE}:NotANumber"])
    with pytest.raises(ScriptError) as in_sim:
        build_engine(sc).step()
    node, sent = _node(sc)
    with pytest.raises(ScriptError) as in_node:
        node.step()
    assert str(in_node.value) == str(in_sim.value)
    assert f"robot {sc.robot_ids[0]} at t = 0 s" in str(in_node.value)
    assert "Buzz floats must be finite, got nan" in str(in_node.value)
    assert not sent


# -- loop scheduling ----------------------------------------------------------------


def test_a_loop_on_time_starts_one_period_later_on_its_phase():
    from swarmlink.fleet.node import next_loop_start

    start, late = next_loop_start(10.03, 10.05, 0.1, phase_s=0.03)
    assert (start, late) == (pytest.approx(10.13, abs=1e-12), False)
    # Without a phase: one period after the scheduled start, wherever that lies.
    assert next_loop_start(10.017, 10.05, 0.1) == (pytest.approx(10.117, abs=1e-12), False)


def test_a_late_loop_starts_at_once_then_slews_back_to_its_phase():
    from swarmlink.fleet.node import PHASE_SLEW, next_loop_start

    period, phase = 0.1, 0.03
    # The loop scheduled at 10.03 ran until 10.171: the slot at 10.13 passed.
    start, late = next_loop_start(10.03, 10.171, period, phase)
    assert late and start == 10.171  # at once (never earlier: that would be the past)
    periods = []
    for _ in range(200):
        # Each loop really starts at its start (a loop never starts before it is asked
        # to) and takes 5 ms: the periods are what a node's ticks would show.
        nxt, late = next_loop_start(start, start + 0.005, period, phase)
        assert not late
        periods.append(nxt - start)
        start = nxt
    # No period deviates more than the slew, and the loop is back on its slots.
    assert max(abs(p - period) for p in periods) <= PHASE_SLEW * period + 1e-12
    assert (start - phase) / period == pytest.approx(round((start - phase) / period), abs=1e-9)
    # Without a phase a late loop moves the phase for good.
    start, _ = next_loop_start(10.03, 10.171, period)
    assert next_loop_start(start, start, period)[0] == pytest.approx(10.271)


def test_a_fleet_spreads_its_nodes_loop_phases_over_the_period():
    from swarmlink.fleet.launch import loop_phase_for

    phases = sorted(loop_phase_for(i, 20, 0.1) for i in range(20))
    assert phases == pytest.approx([0.005 * i for i in range(20)])
    assert loop_phase_for(0, 1, 0.1) == 0.0
    # The simulator's "spread" phases are the same layout (to model a fleet).
    sc = load_scenario("ghedini-2017", ["robots.count=20", "robots.loop_phase='spread'"])
    engine = build_engine(sc)
    assert engine.phase_s == pytest.approx([loop_phase_for(i, 20, 0.1) for i in range(20)])
