"""Ghedini's published-law options reach the law program (collision avoidance with the
layout's obstacles, dead zone) and the frame-pacing warning."""

import numpy as np
import pytest

from swarmlink.datasets import ghedini_obstacles
from swarmlink.sim.build import build_engine, scenario_warnings
from swarmlink.sim.scenario import ScenarioError, load_scenario


def _min_pair_distance(positions: np.ndarray) -> float:
    d = np.linalg.norm(positions[:, None, :2] - positions[None, :, :2], axis=2)
    return float(d[np.triu_indices(len(positions), 1)].min())


def test_collision_avoidance_keeps_robots_apart():
    """Coverage with a 1 m spacing packs robots; collision avoidance (radius 2 m) keeps the
    closest pair farther apart than without it."""
    base = ["duration_s=15", "law.delta_m=1.0", "law.psi=0", "law.sigma=0"]
    runs = {}
    for gain in (0.0, 1.0):
        engine = build_engine(load_scenario("ghedini-2017", [*base, f"law.collision_gain={gain}"]))
        closest = np.inf
        for _ in range(150):
            engine.step()
            closest = min(closest, _min_pair_distance(engine.positions))
        runs[gain] = closest
    assert runs[1.0] > 1.3 * runs[0.0]


def test_obstacles_repel_robots_driven_into_them():
    """Every robot's goal is an obstacle point: with the layout's obstacles and collision
    avoidance on, no robot gets within 0.5 m of any obstacle; without, they reach it."""
    obstacles = ghedini_obstacles(1)
    target = obstacles[np.argmin(obstacles[:, 0])]
    goals = [[float(target[0]), float(target[1])]] * 20
    closest = {}
    for gain in (0, 1):
        sc = load_scenario(
            "ghedini-2017",
            [
                "duration_s=60",
                "law.sigma=0",
                "law.psi=0",
                "law.zeta=0",
                f"law.collision_gain={gain}",
                "law.obstacles=ghedini",
                "goals.kind=explicit",
                f"goals.positions={goals}",
                "goals.speed_mps=2.0",
            ],
        )
        engine = build_engine(sc)
        best = np.inf
        for _ in range(sc.n_steps):
            engine.step()
            d = np.linalg.norm(engine.positions[:, None, :2] - obstacles[None], axis=2)
            best = min(best, float(d.min()))
        closest[gain] = best
    assert closest[0] < 0.5 < closest[1]


def test_obstacles_need_a_planar_swarm():
    with pytest.raises(ScenarioError, match="2-D"):
        load_scenario(
            "ghedini-2017",
            [
                "law.obstacles=ghedini",
                "robots.dimension=3",
                "robots.init=uniform",
                "robots.count=5",
                "robots.arena_m=[50.0, 50.0, 10.0]",
            ],
        )


def test_oracle_graph_accepts_booleans_and_strings():
    sc = load_scenario("ghedini-2017", ["estimator.oracle.graph=true"])
    assert sc.estimator.oracle.graph == "true"
    sc = load_scenario("ghedini-2017", ["estimator.oracle.graph=believed"])
    assert sc.estimator.oracle.graph == "believed"


def test_pacing_warning():
    assert scenario_warnings(load_scenario("ghedini-2017")) == []
    (line,) = scenario_warnings(load_scenario("ghedini-2017", ["loop_rate_hz=20"]))
    assert "pacing" in line and "every 2 loops" in line


def test_dead_zone_switches_u_c_off():
    """With a dead zone wider than any reachable |λ2 − ε|, u_c never acts: the swarm moves
    exactly as with σ = 0."""
    common = ["duration_s=5", "law.psi=0", "law.zeta=0"]
    engines = [
        build_engine(load_scenario("ghedini-2017", [*common, extra]))
        for extra in ("law.dead_zone=100", "law.sigma=0")
    ]
    for _ in range(50):
        for engine in engines:
            engine.step()
    np.testing.assert_array_equal(engines[0].positions, engines[1].positions)
