"""N simulated multicopters as explicit array state, stepped by a pure function.

Frames and units: positions and velocities are local **ENU** metres and m/s (x east,
y north, z up), the simulator's frame (:mod:`swarmlink.sim.engine`); the ground is the
plane ``z = 0`` under the scenario's geo origin (``robots.geo_origin``); times are
seconds of world time.

Flight states (:class:`FlightState`) and what moves a vehicle from one to the next::

    DISARMED --arm--> ARMED --take-off--> TAKING_OFF --altitude reached--> FLYING
       ^                |                    |                               |
       |   disarm, or disarm_delay_s          |  land / failsafe              | land / failsafe
       +----------------+                    v                               v
    LANDED <------------ touchdown (auto-disarm) ------------------------ LANDING

* ``ARMED``: on the ground, motors armed; an autopilot disarms it again after
  ``disarm_delay_s`` without a take-off (ArduPilot's ``DISARM_DELAY``).
* ``TAKING_OFF``: climbs straight up at ``climb_rate_mps`` to its target altitude,
  velocity commands are ignored (they would abort ArduPilot's guided take-off).
* ``FLYING``: guided velocity control with the simulator's kinematic rule — the last
  velocity command, saturated to ``v_max_mps`` by :func:`swarmlink.law.saturate`, moved
  by :func:`swarmlink.sim.engine.integrate_positions` (the same function the engine
  calls), in the scenario's dimension: 2-D vehicles hold their altitude, 3-D ones follow
  the vertical command too (never below the ground). A command older than
  ``command_timeout_s`` is dropped and the vehicle hovers (ArduPilot's ``GUID_TIMEOUT``).
* ``LANDING``: descends straight down at ``descent_rate_mps``; at the ground it becomes
  ``LANDED`` and disarms itself (as ArduPilot's LAND mode does on touchdown).
* **Failsafe**: a vehicle whose companion's last HEARTBEAT is older than
  ``failsafe_timeout_s`` lands if airborne (``failsafe`` stays set until it is armed
  again) and disarms if armed on the ground. Like ArduPilot's GCS failsafe, the timer
  only runs once a companion has been heard (a vehicle created airborne counts as heard
  at t = 0).

Everything here is pure: :func:`step` and the command helpers return a new
:class:`VehicleState` and never change their input.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from swarmlink import geo
from swarmlink.law import saturate
from swarmlink.sim.engine import integrate_positions
from swarmlink.sim.scenario import Scenario, initial_positions

__all__ = [
    "AIRBORNE_STATES",
    "FlightState",
    "VehicleParams",
    "VehicleState",
    "arm",
    "disarm",
    "geodetic",
    "initial_state",
    "land",
    "params_from_scenario",
    "set_velocity",
    "start_positions",
    "step",
    "take_off",
    "touch_heartbeat",
]


class FlightState(enum.IntEnum):
    """Per-vehicle flight state (stored as int8 in :attr:`VehicleState.flight`)."""

    DISARMED = 0
    ARMED = 1  # armed on the ground
    TAKING_OFF = 2
    FLYING = 3  # guided, velocity control
    LANDING = 4
    LANDED = 5  # touched down after a landing (disarmed)


#: States in which a vehicle is in the air (or leaving / reaching the ground).
AIRBORNE_STATES = (FlightState.TAKING_OFF, FlightState.FLYING, FlightState.LANDING)
_ARMED_STATES = (FlightState.ARMED, *AIRBORNE_STATES)


@dataclass(frozen=True)
class VehicleParams:
    """How the vehicles fly (one set for all of them).

    Attributes:
        dimension: 2 (planar: vertical commands ignored, altitude held) or 3.
        v_max_mps: speed saturation of velocity commands (the scenario's robots.v_max_mps).
        climb_rate_mps: take-off climb rate (> 0).
        descent_rate_mps: landing descent rate (> 0).
        command_timeout_s: how long a velocity command is kept (> 0); then it hovers.
        failsafe_timeout_s: companion silence after which the failsafe acts (> 0).
        disarm_delay_s: armed on the ground this long without taking off → disarmed
            (inf = never).
        max_altitude_m: highest take-off target accepted (m above the ground).
        geo_origin: (latitude, longitude) in degrees of the local ENU origin.
        origin_alt_m: altitude above mean sea level of the ground (z = 0), m.
    """

    dimension: int = 2
    v_max_mps: float = 2.0
    climb_rate_mps: float = 1.5
    descent_rate_mps: float = 1.0
    command_timeout_s: float = 3.0
    failsafe_timeout_s: float = 5.0
    disarm_delay_s: float = 10.0
    max_altitude_m: float = 1000.0
    geo_origin: tuple[float, float] = (29.067899, -13.662235)
    origin_alt_m: float = 0.0

    def __post_init__(self) -> None:
        if self.dimension not in (2, 3):
            raise ValueError(f"dimension must be 2 or 3, got {self.dimension}")
        for name in (
            "v_max_mps",
            "climb_rate_mps",
            "descent_rate_mps",
            "command_timeout_s",
            "failsafe_timeout_s",
            "max_altitude_m",
        ):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not self.disarm_delay_s > 0:
            raise ValueError(f"disarm_delay_s must be > 0 (inf = never), got {self.disarm_delay_s}")
        if len(self.geo_origin) != 2 or not -89.0 <= self.geo_origin[0] <= 89.0:
            raise ValueError(
                f"geo_origin must be (latitude in [−89, 89], longitude), got {self.geo_origin}"
            )
        if not math.isfinite(self.origin_alt_m):
            raise ValueError("origin_alt_m must be finite")


@dataclass(frozen=True)
class VehicleState:
    """Every vehicle's state at ``time_s`` (arrays are per vehicle, index = robot index).

    Attributes:
        time_s: world time of this state (s).
        ids: (N,) int64 robot ids (the scenario's).
        flight: (N,) int8 :class:`FlightState` codes.
        position_m: (N, 3) true ENU positions (m).
        velocity_mps: (N, 3) ENU velocity flown during the last step (m/s).
        command_mps: (N, 3) last velocity command, ENU (m/s), as received (unsaturated).
        command_time_s: (N,) when it was received (−inf: never).
        heartbeat_time_s: (N,) last companion HEARTBEAT (NaN: never heard).
        target_altitude_m: (N,) take-off target above the ground (m).
        armed_time_s: (N,) when the vehicle was last armed (NaN: not armed).
        failsafe: (N,) the failsafe is landing (or has landed) this vehicle; cleared on
            re-arming.
        failsafe_count: (N,) int64 times the failsafe acted.
    """

    time_s: float
    ids: NDArray[np.int64]
    flight: NDArray[np.int8]
    position_m: NDArray[np.float64]
    velocity_mps: NDArray[np.float64]
    command_mps: NDArray[np.float64]
    command_time_s: NDArray[np.float64]
    heartbeat_time_s: NDArray[np.float64]
    target_altitude_m: NDArray[np.float64]
    armed_time_s: NDArray[np.float64]
    failsafe: NDArray[np.bool_]
    failsafe_count: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.ids.size)

    def flight_state(self, index: int) -> FlightState:
        """The :class:`FlightState` of vehicle ``index``."""
        return FlightState(int(self.flight[index]))

    @property
    def airborne(self) -> NDArray[np.bool_]:
        """(N,) vehicles taking off, flying or landing."""
        return np.isin(self.flight, AIRBORNE_STATES)

    @property
    def armed(self) -> NDArray[np.bool_]:
        """(N,) vehicles whose motors are armed."""
        return np.isin(self.flight, _ARMED_STATES)


def params_from_scenario(scenario: Scenario, **overrides) -> VehicleParams:
    """:class:`VehicleParams` with the scenario's dimension, v_max and geo origin.

    ``overrides`` replace any other field (e.g. ``failsafe_timeout_s=2``).
    """
    robots = scenario.robots
    base = VehicleParams(
        dimension=int(robots.dimension),
        v_max_mps=float(robots.v_max_mps),
        geo_origin=(float(robots.geo_origin[0]), float(robots.geo_origin[1])),
    )
    return replace(base, **overrides)


def start_positions(scenario: Scenario) -> NDArray[np.float64]:
    """(N, 3) ENU positions the simulator starts the robots at (``build_engine``'s rule).

    ``initial_positions`` padded to 3 columns, 2-D robots at ``robots.altitude_m``.
    Scripted-mode trajectories are not followed here (the nodes fly what they command).
    """
    start = initial_positions(scenario)
    n = start.shape[0]
    positions = np.zeros((n, 3))
    positions[:, : start.shape[1]] = start
    if start.shape[1] == 2:
        positions[:, 2] = scenario.robots.altitude_m
    return positions


def initial_state(scenario: Scenario, *, airborne: bool = False) -> VehicleState:
    """The scenario's vehicles at t = 0.

    Args:
        scenario: a loaded scenario (ids, layout, altitude).
        airborne: False: every vehicle on the ground (z = 0) under its start position,
            disarmed. True: every vehicle already FLYING at its simulator start position
            (the simulator's t = 0), its companion counted as heard at t = 0 (so the
            failsafe lands it if no node speaks within ``failsafe_timeout_s``).
    """
    start = start_positions(scenario)
    ids = np.asarray(scenario.robot_ids, dtype=np.int64)
    return _initial(ids, start, airborne)


def _initial(ids: NDArray[np.int64], start_m: NDArray[np.float64], airborne: bool) -> VehicleState:
    n = ids.size
    position = np.array(start_m, dtype=np.float64).reshape(n, 3)
    # Airborne vehicles "took off" to their start altitude; grounded ones sit below it.
    target_altitude = position[:, 2].copy() if airborne else np.zeros(n)
    if not airborne:
        position[:, 2] = 0.0
    flight = np.full(n, FlightState.FLYING if airborne else FlightState.DISARMED, dtype=np.int8)
    return VehicleState(
        time_s=0.0,
        ids=np.array(ids, dtype=np.int64),
        flight=flight,
        position_m=position,
        velocity_mps=np.zeros((n, 3)),
        command_mps=np.zeros((n, 3)),
        command_time_s=np.full(n, -np.inf),
        heartbeat_time_s=np.full(n, 0.0 if airborne else np.nan),
        target_altitude_m=target_altitude,
        armed_time_s=np.full(n, 0.0 if airborne else np.nan),
        failsafe=np.zeros(n, dtype=bool),
        failsafe_count=np.zeros(n, dtype=np.int64),
    )


# -- commands (pure: one vehicle, a new state) ----------------------------------------


def _set(state: VehicleState, index: int, **columns) -> VehicleState:
    """``state`` with ``column[index] = value`` for each keyword (copies those arrays)."""
    changes = {}
    for name, value in columns.items():
        arr = getattr(state, name).copy()
        arr[index] = value
        changes[name] = arr
    return replace(state, **changes)


def touch_heartbeat(state: VehicleState, index: int, now_s: float) -> VehicleState:
    """Vehicle ``index`` heard its companion's HEARTBEAT at ``now_s``."""
    return _set(state, index, heartbeat_time_s=float(now_s))


def arm(state: VehicleState, index: int, now_s: float) -> tuple[VehicleState, bool]:
    """Arm vehicle ``index``; (new state, accepted).

    Accepted on the ground (DISARMED or LANDED → ARMED; clears the failsafe latch) and,
    as a no-op, when already armed.
    """
    flight = state.flight_state(index)
    if flight in _ARMED_STATES:
        return state, True
    return (
        _set(
            state,
            index,
            flight=FlightState.ARMED,
            armed_time_s=float(now_s),
            failsafe=False,
            command_time_s=-np.inf,
        ),
        True,
    )


def disarm(state: VehicleState, index: int) -> tuple[VehicleState, bool]:
    """Disarm vehicle ``index``; (new state, accepted). Refused in the air."""
    flight = state.flight_state(index)
    if flight in AIRBORNE_STATES:
        return state, False
    if flight == FlightState.ARMED:
        return _set(state, index, flight=FlightState.DISARMED, armed_time_s=np.nan), True
    return state, True  # already disarmed


def take_off(
    state: VehicleState, index: int, altitude_m: float, params: VehicleParams
) -> tuple[VehicleState, bool]:
    """Start the climb of vehicle ``index`` to ``altitude_m`` above the ground.

    Accepted only when ARMED on the ground with ``0 < altitude_m ≤ max_altitude_m``.
    """
    alt = float(altitude_m)
    if state.flight_state(index) != FlightState.ARMED:
        return state, False
    if not (math.isfinite(alt) and 0.0 < alt <= params.max_altitude_m):
        return state, False
    return _set(state, index, flight=FlightState.TAKING_OFF, target_altitude_m=alt), True


def land(state: VehicleState, index: int) -> tuple[VehicleState, bool]:
    """Start the descent of vehicle ``index`` (accepted when taking off or flying;
    a no-op when already landing)."""
    flight = state.flight_state(index)
    if flight == FlightState.LANDING:
        return state, True
    if flight not in (FlightState.TAKING_OFF, FlightState.FLYING):
        return state, False
    return _set(state, index, flight=FlightState.LANDING), True


def set_velocity(
    state: VehicleState, index: int, velocity_enu_mps, now_s: float
) -> tuple[VehicleState, bool]:
    """Store a velocity command (ENU, m/s, 3 finite values) for vehicle ``index``.

    Accepted (stored, timed by ``command_timeout_s``) only while FLYING and not in
    failsafe; otherwise ignored, as an autopilot outside guided flight ignores setpoints.
    """
    v = np.asarray(velocity_enu_mps, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(v)):
        return state, False
    if state.flight_state(index) != FlightState.FLYING or state.failsafe[index]:
        return state, False
    return _set(state, index, command_mps=v, command_time_s=float(now_s)), True


# -- physics ---------------------------------------------------------------------------


def step(state: VehicleState, dt_s: float, params: VehicleParams) -> VehicleState:
    """Advance every vehicle from ``state.time_s`` by ``dt_s`` seconds.

    Timeouts are judged at the start of the step (``t0 = state.time_s``): a command
    received at ``tc`` moves the vehicle while ``t0 − tc < command_timeout_s``; the
    failsafe acts when ``t0 − heartbeat > failsafe_timeout_s``.
    """
    dt = float(dt_s)
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
    t0 = state.time_s
    flight = state.flight.copy()
    failsafe = state.failsafe.copy()
    failsafe_count = state.failsafe_count.copy()
    armed_time = state.armed_time_s.copy()

    # Failsafe on companion silence (NaN = never heard: the timer is not running).
    with np.errstate(invalid="ignore"):
        silent = (t0 - state.heartbeat_time_s) > params.failsafe_timeout_s
    trip = silent & np.isin(flight, (FlightState.TAKING_OFF, FlightState.FLYING)) & ~failsafe
    flight[trip] = FlightState.LANDING
    failsafe[trip] = True
    failsafe_count[trip] += 1
    ground_trip = silent & (flight == FlightState.ARMED)
    failsafe_count[ground_trip] += 1
    # Armed on the ground too long, or by failsafe: disarm.
    with np.errstate(invalid="ignore"):
        idle = (flight == FlightState.ARMED) & ((t0 - armed_time) >= params.disarm_delay_s)
    disarm_now = idle | ground_trip
    flight[disarm_now] = FlightState.DISARMED
    armed_time[disarm_now] = np.nan

    position = state.position_m
    velocity = np.zeros_like(position)
    dim = params.dimension

    # Guided flight: the simulator's rule on the fresh, saturated commands.
    flying = flight == FlightState.FLYING
    if flying.any():
        fresh = flying & ((t0 - state.command_time_s) < params.command_timeout_s)
        command = np.where(fresh[:, None], state.command_mps, 0.0)[:, :dim]
        command = saturate(command, params.v_max_mps)
        position = integrate_positions(position, command, dt, flying)
        velocity[:, :dim] = np.where(flying[:, None], command, 0.0)
        if dim == 3:
            below = flying & (position[:, 2] < 0.0)
            if below.any():
                position = position.copy()
                position[below, 2] = 0.0
                velocity[below, 2] = np.maximum(velocity[below, 2], 0.0)

    # Take-off climb and landing descent: straight up / down.
    climbing = flight == FlightState.TAKING_OFF
    descending = flight == FlightState.LANDING
    if climbing.any() or descending.any():
        z = position[:, 2].copy()
        z_new = z.copy()
        z_new[climbing] = np.minimum(
            z[climbing] + params.climb_rate_mps * dt, state.target_altitude_m[climbing]
        )
        z_new[descending] = np.maximum(z[descending] - params.descent_rate_mps * dt, 0.0)
        velocity[climbing | descending, 2] = (z_new - z)[climbing | descending] / dt
        position = position.copy()
        position[:, 2] = z_new
        reached = climbing & (z_new >= state.target_altitude_m)
        flight[reached] = FlightState.FLYING
        touched = descending & (z_new <= 0.0)
        flight[touched] = FlightState.LANDED
        armed_time[touched] = np.nan

    return replace(
        state,
        time_s=t0 + dt,
        flight=flight,
        position_m=position,
        velocity_mps=velocity,
        failsafe=failsafe,
        failsafe_count=failsafe_count,
        armed_time_s=armed_time,
    )


def geodetic(state: VehicleState, params: VehicleParams) -> NDArray[np.float64]:
    """(N, 3) latitude, longitude (deg) and altitude above mean sea level (m)."""
    return geo.enu_to_geodetic(state.position_m, *params.geo_origin, params.origin_alt_m)
