"""User scripts on the Buzz-like API run in the engine unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmlink import graph
from swarmlink.runtime.buzz import Neighbor, Neighbors, load_script
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import ScenarioError, load_scenario

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "max_flood.py"


def _scenario(extra=()):
    return load_scenario(
        "ghedini-2017",
        ["mode=script", f"script={EXAMPLE}:MaxFlood", "duration_s=4", *extra],
    )


def test_max_flood_script_converges_within_diameter():
    sc = _scenario(["law.sigma=0"])
    engine = build_engine(sc)
    edges = graph.range_edges(engine.positions[:, :2], sc.radio_range_m)
    diameter = int(graph.hop_distances(edges).max())
    best = []
    for _ in range(sc.n_steps):
        engine.step()
        best.append([robot.vars["best"] for robot, _ in engine.script_state])
    best = np.array(best)
    top = int(engine.ids.max())
    # Each hop costs one loop (deliver at the receiver's next tick) plus one packet.
    first = int(np.argmax(np.all(best == top, axis=1)))
    assert np.all(best[-1] == top)
    assert first <= 2 * diameter + 2
    assert np.all(np.diff(best, axis=0) >= 0)


def test_listener_sees_immediate_sender_only():
    sc = _scenario()
    engine = build_engine(sc)
    for _ in range(sc.n_steps):
        rec = engine.step()
    for local, (robot, script) in enumerate(engine.script_state):
        heard = script.heard_from
        ever_in_range = set(rec.table.sender[rec.table.receiver == local].tolist())
        assert heard, robot.id
        assert heard <= set(engine.ids.tolist()) - {robot.id}
        assert ever_in_range <= heard


def test_neighbors_structure_helpers():
    nb = Neighbors()
    nb._table = {5: Neighbor(5, 3.0, 0.0, 0.0), 2: Neighbor(2, 4.0, 1.0, 0.0)}
    assert nb.count() == 2
    assert nb.map(lambda rid, n: n.distance) == {2: 4.0, 5: 3.0}
    assert list(nb.filter(lambda rid, n: n.distance < 3.5)) == [5]
    assert nb.reduce(lambda rid, n, acc: acc + rid, 0) == 7
    order = []
    nb.foreach(lambda rid, n: order.append(rid))
    assert order == [2, 5]
    assert nb.get(9) is None
    with pytest.raises((TypeError, ValueError)):
        nb.broadcast("x", object())


def test_bad_script_spec_is_one_clear_error():
    with pytest.raises(ValueError, match="no such file"):
        load_script("nowhere.py:Thing")
    with pytest.raises(ValueError, match="has no 'Nope'"):
        load_script(f"{EXAMPLE}:Nope")
    with pytest.raises(ScenarioError, match="mode = 'script'"):
        load_scenario("ghedini-2017", ["mode=script"])
