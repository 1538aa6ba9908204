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


def test_flooded_law_link_index_matches_the_key_search(monkeypatch):
    """Without estimator values (flooded state), the program says which in-range entry
    each neighbour is; the key search it replaces gives the same steps, bit for bit."""
    from swarmlink.runtime import law_program

    sc = load_scenario(
        "khepera-lab",
        ["estimator.kind=flooded_state", "duration_s=4", "radio.channel.loss_prob=0.3"],
    )

    def run():
        engine = build_engine(sc)
        out = []
        for _ in range(sc.n_steps):
            engine.step()
            o = engine.last_law_output
            out.append((o.velocity_mps.copy(), o.lambda2_estimate.copy()))
        return out

    fast = run()
    plain = law_program.NeighborValues

    def without_link(*args, **kwargs):
        return plain(*args[:6], **{k: v for k, v in kwargs.items() if k != "link"})

    monkeypatch.setattr(law_program, "NeighborValues", without_link)
    slow = run()
    for (u, lam), (u_ref, lam_ref) in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(u, u_ref)
        np.testing.assert_array_equal(lam, lam_ref)


def test_neighbor_chunks_reject_ids_the_wire_cannot_carry():
    """Chunk ids are range-checked (not re-quantized) with quantize_column's error."""
    from swarmlink.estimation.flooded_state import FloodedState
    from swarmlink.runtime.law_program import CHUNK_LAYOUT, LawParams, LawProgram

    law = LawProgram(FloodedState(), LawParams(psi=1.0))
    state = law.init(np.arange(2), 2, np.random.default_rng(0))
    one = np.ones(1)
    for bad in (70_000, -1):
        table = NeighborEntries(
            np.zeros(1, np.int64),
            np.array([bad]),
            one,
            one,
            one,
            np.ones((1, 3)),
            np.zeros(1, np.int64),
        )
        with pytest.raises(ValueError) as got:
            law._neighbor_chunks(state, table, np.array([0]))
        with pytest.raises(ValueError) as want:
            CHUNK_LAYOUT.quantize_column(0, np.array([float(bad)]))
        assert str(got.value) == str(want.value)
