"""The law program is one batched step: a robot stepped alone equals its row of the swarm."""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink.runtime.messages import MessageBatch
from swarmlink.runtime.neighbors import NeighborEntries
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario, stream_rng


def _star_inbox(rec, robot):
    sel = np.flatnonzero(rec.inbox_receiver == robot)
    return np.zeros(sel.size, dtype=np.int64), rec.inbox.take(sel)


def _star_table(table: NeighborEntries, robot: int) -> NeighborEntries:
    sel = table.receiver == robot
    return NeighborEntries(
        np.zeros(int(sel.sum()), dtype=np.int64),
        table.sender[sel],
        table.range_m[sel],
        table.azimuth_rad[sel],
        table.elevation_rad[sel],
        table.offset_m[sel],
        table.age[sel],
    )


@pytest.mark.parametrize("estimator", ["pi_consensus", "power_iteration"])
def test_single_robot_steps_equal_swarm_rows(estimator):
    sc = load_scenario(
        "khepera-lab",
        [
            f"estimator.kind={estimator}",
            "law.threshold=0.4",
            "failures.kind=none",
            "duration_s=6",
            "radio.channel.loss_prob=0.2",
        ],
    )
    engine = build_engine(sc)
    law = engine.law
    id_span = int(engine.ids.max()) + 1
    # The engine initialised its law program from a fresh "engine" stream: so do we.
    singles = [
        law.init(engine.ids[i : i + 1], id_span, stream_rng(sc.seed, "engine"))
        for i in range(engine.n)
    ]
    for _ in range(sc.n_steps):
        k = engine.step_index
        rec = engine.step()  # the engine stepped the whole swarm's law program
        swarm_out = engine.last_law_output
        for i in range(engine.n):
            rx, inbox = _star_inbox(rec, i)
            singles[i], out = law.step(
                singles[i],
                k,
                rx,
                inbox,
                engine.ids[inbox.sender],
                _star_table(rec.table, i),
                np.random.default_rng(0),
                rec.alive[i : i + 1],
            )
            np.testing.assert_array_equal(out.velocity_mps[0], swarm_out.velocity_mps[i])
            np.testing.assert_array_equal(out.lambda2_estimate[0], swarm_out.lambda2_estimate[i])
            mine = swarm_out.messages.sender == i
            assert out.messages.count == int(mine.sum())
            np.testing.assert_array_equal(out.messages.size, swarm_out.messages.size[mine])
            np.testing.assert_array_equal(out.messages.kind, swarm_out.messages.kind[mine])
    assert isinstance(swarm_out.messages, MessageBatch)
