"""A node runs the simulator's programs: nodes wired in memory fly the simulator's swarm.

Every robot gets its own :class:`NodeEngine` (only its row alive), its packets go
through the real wire codec (bytes) to the robots within range one step later, in the
simulator's arrival order, and each node integrates its own velocity — no shared
state. The positions, λ̂2 estimates and neighbour tables must match the simulator's
engine on the same scenario. The only difference on the way is the GPS header (ENU →
lat/lon → ENU, ~1e-9 m), so positions agree to 1e-6 m, not bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink import geo
from swarmlink.fleet.node import NodeEngine, ReceivedPacket
from swarmlink.radio import latency as radio_latency
from swarmlink.radio import wire
from swarmlink.sim.build import build_engine, true_graph_range_m
from swarmlink.sim.engine import integrate_positions
from swarmlink.sim.scenario import load_scenario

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
