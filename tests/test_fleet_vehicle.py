"""Simulated vehicles: the simulator's kinematics, take-off/land, command timeout, failsafe."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from swarmlink.fleet import vehicle as fv
from swarmlink.fleet.vehicle import FlightState, VehicleParams
from swarmlink.law import saturate
from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario

LAYOUT = ["robots.count=3", 'robots.init="explicit"', 'radio.channel.kind="ideal"']


def scenario(dimension: int = 2):
    if dimension == 2:
        positions = "robots.positions=[[0.0, 0.0], [5.0, 1.0], [30.0, -2.0]]"
    else:
        positions = "robots.positions=[[0.0, 0.0, 4.0], [5.0, 1.0, 6.0], [30.0, -2.0, 8.0]]"
    return load_scenario(
        "ghedini-2017", [*LAYOUT, f"robots.dimension={dimension}", positions, "robots.v_max_mps=2"]
    )


def flying_state(sc, params):
    """Every vehicle flying at the simulator's start, its companion heard forever after."""
    state = fv.initial_state(sc, airborne=True)
    return replace(state, heartbeat_time_s=np.full(state.n, np.inf))


def command_all(state, velocities, now_s):
    for i, v in enumerate(velocities):
        state, ok = fv.set_velocity(state, i, v, now_s)
        assert ok
    return state


@pytest.mark.parametrize("dimension", [2, 3])
def test_airborne_start_is_the_simulators_start(dimension):
    sc = scenario(dimension)
    state = fv.initial_state(sc, airborne=True)
    engine = build_engine(sc)
    assert np.array_equal(state.position_m, engine.positions)
    assert np.all(state.flight == FlightState.FLYING)
    ground = fv.initial_state(sc)
    assert np.array_equal(ground.position_m[:, :2], engine.positions[:, :2])
    assert np.all(ground.position_m[:, 2] == 0.0)
    assert np.all(ground.flight == FlightState.DISARMED)
    assert np.array_equal(state.ids, sc.robot_ids)


@pytest.mark.parametrize("dimension", [2, 3])
def test_kinematics_are_the_engines_bit_for_bit(dimension):
    """Same commands, same dt: the vehicles land on the engine's positions exactly."""
    sc = scenario(dimension)
    params = fv.params_from_scenario(sc)
    engine = build_engine(sc)
    state = flying_state(sc, params)
    rng = np.random.default_rng(5)
    alive = np.ones(sc.robots.count, dtype=bool)
    for k in range(40):
        # ENU commands, some beyond v_max (2 m/s) so the saturation is exercised too.
        command = rng.normal(0.0, 1.6, (sc.robots.count, 3))
        state = command_all(state, command, state.time_s)
        state = fv.step(state, sc.dt_s, params)
        # The engine in script mode: saturate to v_max, then move (Engine._move).
        engine._move(k, saturate(command[:, :dimension], sc.robots.v_max_mps), alive)
        assert np.array_equal(state.position_m, engine.positions), k
    # 2-D vehicles held their altitude whatever the vertical command said.
    if dimension == 2:
        assert np.all(state.position_m[:, 2] == sc.robots.altitude_m)
    speed = np.linalg.norm(state.velocity_mps[:, :dimension], axis=1)
    assert np.all(speed <= sc.robots.v_max_mps * (1 + 1e-12))


def test_step_is_pure():
    sc = scenario()
    params = fv.params_from_scenario(sc)
    state = command_all(flying_state(sc, params), np.ones((3, 3)), 0.0)
    before = {name: np.copy(getattr(state, name)) for name in ("position_m", "flight")}
    fv.step(state, 0.1, params)
    for name, value in before.items():
        assert np.array_equal(getattr(state, name), value)
    with pytest.raises(ValueError, match="dt_s"):
        fv.step(state, 0.0, params)


def run(state, params, seconds, dt=0.02):
    for _ in range(round(seconds / dt)):
        state = fv.step(state, dt, params)
    return state


def test_arm_take_off_fly_land():
    sc = scenario()
    params = fv.params_from_scenario(sc, climb_rate_mps=2.0, descent_rate_mps=1.0)
    state = fv.initial_state(sc)
    # Take-off needs arming first.
    assert fv.take_off(state, 0, 5.0, params)[1] is False
    state, ok = fv.arm(state, 0, 0.0)
    assert ok and state.flight_state(0) == FlightState.ARMED and state.armed[0]
    assert fv.take_off(state, 0, 0.0, params)[1] is False  # altitude must be > 0
    assert fv.take_off(state, 0, np.nan, params)[1] is False
    assert fv.take_off(state, 0, 2e3, params)[1] is False  # above max_altitude_m
    state, ok = fv.take_off(state, 0, 5.0, params)
    assert ok and state.flight_state(0) == FlightState.TAKING_OFF
    # Climbing: velocity commands are ignored, the climb rate holds.
    assert fv.set_velocity(state, 0, [1.0, 0.0, 0.0], 0.0)[1] is False
    state = run(state, params, 1.0)
    assert state.position_m[0, 2] == pytest.approx(2.0)
    assert state.velocity_mps[0, 2] == pytest.approx(2.0)
    assert state.flight_state(0) == FlightState.TAKING_OFF
    state = run(state, params, 2.0)
    assert state.position_m[0, 2] == 5.0 and state.flight_state(0) == FlightState.FLYING
    # The others never left the ground.
    assert np.all(state.position_m[1:, 2] == 0.0)
    assert np.all(state.flight[1:] == FlightState.DISARMED)
    # Guided flight.
    x0 = state.position_m[0].copy()
    state, ok = fv.set_velocity(state, 0, [1.0, 0.5, 0.0], state.time_s)
    assert ok
    state = run(state, params, 1.0)
    assert state.position_m[0] == pytest.approx(x0 + np.array([1.0, 0.5, 0.0]))
    # Land: straight down at the descent rate, then disarmed.
    assert fv.disarm(state, 0)[1] is False  # not in the air
    state, ok = fv.land(state, 0)
    assert ok and state.flight_state(0) == FlightState.LANDING
    xy = state.position_m[0, :2].copy()
    state = run(state, params, 2.0)
    assert state.position_m[0, 2] == pytest.approx(3.0)
    assert state.velocity_mps[0, 2] == pytest.approx(-1.0)
    state = run(state, params, 3.5)
    assert state.flight_state(0) == FlightState.LANDED and not state.armed[0]
    assert state.position_m[0, 2] == 0.0
    assert np.array_equal(state.position_m[0, :2], xy)
    assert fv.land(state, 0)[1] is False
    # Re-arm and disarm on the ground.
    state, ok = fv.arm(state, 0, state.time_s)
    assert ok and state.flight_state(0) == FlightState.ARMED
    state, ok = fv.disarm(state, 0)
    assert ok and state.flight_state(0) == FlightState.DISARMED


def test_armed_on_the_ground_disarms_after_the_delay():
    sc = scenario()
    params = fv.params_from_scenario(sc, disarm_delay_s=2.0)
    state, _ = fv.arm(fv.initial_state(sc), 1, 0.0)
    state = run(state, params, 1.9)
    assert state.flight_state(1) == FlightState.ARMED
    state = run(state, params, 0.2)
    assert state.flight_state(1) == FlightState.DISARMED


def test_command_timeout_then_hover():
    sc = scenario()
    params = fv.params_from_scenario(sc, command_timeout_s=0.5)
    state = flying_state(sc, params)
    state, _ = fv.set_velocity(state, 0, [1.0, 0.0, 0.0], 0.0)
    x0 = state.position_m[0, 0]
    state = run(state, params, 2.0, dt=0.1)
    # Moved during the steps starting at 0.0 … 0.4 (t0 − tc < 0.5), then hovered.
    assert state.position_m[0, 0] == pytest.approx(x0 + 0.5)
    assert np.all(state.velocity_mps == 0.0)
    assert state.flight_state(0) == FlightState.FLYING
    # A fresh command moves it again.
    state, _ = fv.set_velocity(state, 0, [0.0, -1.0, 0.0], state.time_s)
    state = fv.step(state, 0.1, params)
    assert state.velocity_mps[0] == pytest.approx([0.0, -1.0, 0.0])


def test_failsafe_lands_a_vehicle_whose_companion_falls_silent():
    sc = scenario()
    params = fv.params_from_scenario(sc, failsafe_timeout_s=1.0, descent_rate_mps=2.0)
    state = fv.initial_state(sc, airborne=True)  # companions counted as heard at t = 0
    # Vehicle 0 keeps hearing its companion; 1 and 2 do not.
    for _ in range(10):
        state = fv.touch_heartbeat(state, 0, state.time_s)
        state = run(state, params, 0.2, dt=0.1)
    assert state.flight_state(0) == FlightState.FLYING and not state.failsafe[0]
    assert np.all(state.flight[1:] == FlightState.LANDING)
    assert np.all(state.failsafe[1:]) and np.all(state.failsafe_count == [0, 1, 1])
    # Setpoints are ignored in a failsafe landing; a returning companion does not stop it.
    assert fv.set_velocity(state, 1, [1.0, 0.0, 0.0], state.time_s)[1] is False
    state = fv.touch_heartbeat(state, 1, state.time_s)
    state = run(state, params, 6.0, dt=0.1)
    assert np.all(state.flight[1:] == FlightState.LANDED)
    assert np.all(state.position_m[1:, 2] == 0.0)
    # Vehicle 0's companion fell silent at 1.8 s: it landed too; each acted once.
    assert state.flight_state(0) == FlightState.LANDED
    assert np.all(state.failsafe_count == [1, 1, 1])
    # Re-arming clears the latch.
    state, _ = fv.arm(state, 1, state.time_s)
    assert not state.failsafe[1]


def test_failsafe_timer_runs_only_once_a_companion_was_heard():
    sc = scenario()
    params = fv.params_from_scenario(sc, failsafe_timeout_s=0.5)
    state, _ = fv.arm(fv.initial_state(sc), 0, 0.0)
    state, _ = fv.take_off(state, 0, 3.0, params)
    state = run(state, params, 3.0, dt=0.1)
    assert state.flight_state(0) == FlightState.FLYING  # never heard: no failsafe
    state = fv.touch_heartbeat(state, 0, state.time_s)
    state = run(state, params, 0.5, dt=0.1)
    assert state.flight_state(0) == FlightState.FLYING  # exactly the timeout: not yet
    state = run(state, params, 0.2, dt=0.1)
    assert state.flight_state(0) == FlightState.LANDING and state.failsafe[0]


def test_failsafe_on_the_ground_disarms():
    sc = scenario()
    params = fv.params_from_scenario(sc, failsafe_timeout_s=0.5)
    state = fv.touch_heartbeat(fv.initial_state(sc), 2, 0.0)
    state, _ = fv.arm(state, 2, 0.0)
    state = run(state, params, 1.0, dt=0.1)
    assert state.flight_state(2) == FlightState.DISARMED
    assert state.failsafe_count[2] == 1


def test_3d_vertical_commands_and_the_ground():
    sc = scenario(3)
    params = fv.params_from_scenario(sc, command_timeout_s=10.0)
    state = flying_state(sc, params)
    z0 = state.position_m[:, 2].copy()
    state = command_all(state, [[0, 0, 1.0], [0, 0, -1.0], [0, 0, -2.0]], 0.0)
    state = run(state, params, 1.0, dt=0.1)
    assert state.position_m[0, 2] == pytest.approx(z0[0] + 1.0)
    assert state.position_m[1, 2] == pytest.approx(z0[1] - 1.0)
    state = command_all(state, [[0, 0, 0.0], [0, 0, 0.0], [0, 0, -2.0]], state.time_s)
    state = run(state, params, 3.5, dt=0.1)
    # Vehicle 2 (z0 = 8 m) descends at 2 m/s for 4.5 s in all: stopped by the ground.
    assert state.position_m[2, 2] == 0.0
    assert state.velocity_mps[2, 2] == 0.0
    assert state.flight_state(2) == FlightState.FLYING


def test_geodetic_uses_the_scenario_origin():
    sc = scenario()
    params = fv.params_from_scenario(sc, origin_alt_m=100.0)
    state = fv.initial_state(sc, airborne=True)
    lla = fv.geodetic(state, params)
    assert lla[0, :2] == pytest.approx(sc.robots.geo_origin)
    assert lla[:, 2] == pytest.approx(100.0 + sc.robots.altitude_m)
    assert lla[1, 0] > lla[0, 0] and lla[1, 1] > lla[0, 1]  # north-east of the origin


def test_params_are_checked():
    with pytest.raises(ValueError, match="dimension"):
        VehicleParams(dimension=4)
    with pytest.raises(ValueError, match="climb_rate_mps"):
        VehicleParams(climb_rate_mps=0.0)
    with pytest.raises(ValueError, match="geo_origin"):
        VehicleParams(geo_origin=(90.0, 0.0))
    assert VehicleParams(disarm_delay_s=np.inf).disarm_delay_s == np.inf
