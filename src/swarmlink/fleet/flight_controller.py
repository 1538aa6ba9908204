"""The MAVLink side of a simulated vehicle: commands in, acks and telemetry out (pure).

It speaks the subset of the MAVLink 2 ``common`` dialect a companion computer needs to
fly a multicopter in guided mode, answering as ArduPilot Copter does:

**System ids.** Vehicle ``index`` (0-based, the scenario's robot order) is MAVLink system
``index + 1`` (:func:`sysid_for_index`), its autopilot component 1
(``MAV_COMP_ID_AUTOPILOT1``). The robot *id* (which may exceed 255) is not used: system
ids are 8 bits, 0 addresses everyone and 255 is the ground station by convention, so one
world flies at most :data:`MAX_VEHICLES` = 254 vehicles (more is a ``ValueError``).
The companion computer of vehicle ``i`` speaks as system ``i + 1`` with any component
other than 1 (``MAV_COMP_ID_ONBOARD_COMPUTER`` = 191 is the usual one).

**In** (:func:`handle`; a message addressed to another system or component is ignored
without a reply, target 0 means everyone):

* ``HEARTBEAT`` from the companion (source system = the vehicle's, component ≠ 1) resets
  the failsafe timer; heartbeats from anyone else (a ground station) do not.
* ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_LOCAL_NED`` or
  ``MAV_FRAME_LOCAL_OFFSET_NED`` (the same axes for a velocity) with a *velocity-only*
  ``type_mask`` — position and acceleration ignored (bits 0–2 and 6–8 set), velocity used
  (bits 3–5 clear), not ``FORCE_SET``; the yaw bits may be anything (yaw is not
  simulated) — sets the velocity command (NED converted to ENU). Anything else (body
  frames, positions, accelerations, non-finite values), or a setpoint while the vehicle
  is not in guided flight, is ignored — MAVLink has no ack for setpoints.
* ``COMMAND_LONG``, answered with ``COMMAND_ACK`` (result: when):

  - ``COMPONENT_ARM_DISARM`` param1 = 1: ACCEPTED on the ground (already armed: accepted
    too). param1 = 0: ACCEPTED on the ground, DENIED in the air — forced (param2 =
    21196) or not: no falling vehicle is simulated. Other param1: UNSUPPORTED.
  - ``NAV_TAKEOFF`` (param7 = altitude above the ground, m): ACCEPTED when armed on the
    ground with 0 < altitude ≤ ``max_altitude_m``; TEMPORARILY_REJECTED while landing;
    DENIED otherwise (disarmed, already in the air, a bad altitude).
  - ``NAV_LAND``: ACCEPTED when taking off, flying or landing; DENIED on the ground.
  - ``DO_SET_MODE`` (param1 with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, param2 = Copter
    custom mode): GUIDED (4) is ACCEPTED as a no-op (the vehicle only flies guided), but
    TEMPORARILY_REJECTED while landing (a landing is not aborted); LAND (9) is NAV_LAND;
    other modes, or no custom-mode flag: DENIED.
  - any other command: UNSUPPORTED.

**Out** (:func:`telemetry`): ``HEARTBEAT`` (quadrotor, ArduPilot, ``base_mode`` with
``MAV_MODE_FLAG_SAFETY_ARMED`` when armed, ``custom_mode`` GUIDED or LAND,
``system_status`` STANDBY disarmed / ACTIVE armed / CRITICAL in failsafe),
``EXTENDED_SYS_STATE`` (landed state: the way a companion sees a take-off finish) and
``GLOBAL_POSITION_INT`` (lat/lon in 1e-7 degrees through :mod:`swarmlink.geo`, alt mm
above mean sea level, relative_alt mm above the ground, velocity cm/s north/east/down,
heading unknown). The caller decides the rates (the world: heartbeat 1 Hz, position a
configurable rate).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmlink import geo
from swarmlink.fleet import vehicle as fleet_vehicle
from swarmlink.fleet.vehicle import FlightState, VehicleParams, VehicleState
from swarmlink.transport import mavlink as transport_mavlink

__all__ = [
    "AUTOPILOT_COMPONENT",
    "COMPANION_COMPONENT",
    "COPTER_MODE_GUIDED",
    "COPTER_MODE_LAND",
    "GROUND_STATION_SYSID",
    "MAX_VEHICLES",
    "VELOCITY_ONLY_TYPE_MASK",
    "Handled",
    "check_vehicle_count",
    "decode_datagram",
    "extended_sys_state",
    "global_position_int",
    "handle",
    "heartbeat",
    "index_for_sysid",
    "sysid_for_index",
    "telemetry",
]

MAX_VEHICLES = 254
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
GROUND_STATION_SYSID = 255
#: ArduPilot Copter's custom_mode numbers of the two modes the world flies.
COPTER_MODE_GUIDED = 4
COPTER_MODE_LAND = 9
#: ArduPilot's magic param2 of a forced (in-flight) disarm.
_FORCE_DISARM = 21196.0

_POSITION_BITS = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_VELOCITY_BITS = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_ACCEL_BITS = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
#: The type_mask of a velocity-only setpoint (yaw and yaw rate ignored too): 0x0DC7.
VELOCITY_ONLY_TYPE_MASK = (
    _POSITION_BITS
    | _ACCEL_BITS
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_VELOCITY_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
_UINT32 = 1 << 32
_INT16_MAX = 32767


def check_vehicle_count(n: int) -> None:
    """Raise ``ValueError`` unless ``1 ≤ n ≤ MAX_VEHICLES`` (8-bit system ids)."""
    if not 1 <= int(n) <= MAX_VEHICLES:
        raise ValueError(
            f"{n} vehicles: MAVLink system ids are 1..{MAX_VEHICLES} (8 bits; 0 addresses "
            f"everyone, {GROUND_STATION_SYSID} is the ground station), so one world flies "
            f"at most {MAX_VEHICLES} vehicles"
        )


def sysid_for_index(index: int) -> int:
    """MAVLink system id of vehicle ``index`` (0-based): ``index + 1``."""
    if not 0 <= int(index) < MAX_VEHICLES:
        raise ValueError(f"vehicle index {index}: must lie in [0, {MAX_VEHICLES})")
    return int(index) + 1


def index_for_sysid(sysid: int) -> int:
    """Vehicle index of MAVLink system ``sysid`` (inverse of :func:`sysid_for_index`)."""
    if not 1 <= int(sysid) <= MAX_VEHICLES:
        raise ValueError(f"system id {sysid}: vehicles are systems 1..{MAX_VEHICLES}")
    return int(sysid) - 1


def decode_datagram(data: bytes) -> tuple[list[mavlink.MAVLink_message], bool]:
    """The MAVLink messages in one UDP datagram, and whether it was malformed.

    Each datagram is parsed on its own (a fresh parser: a truncated datagram cannot
    corrupt the next). Malformed: bad prefix, CRC or flags, or trailing bytes that are no
    complete message; the messages before the fault are still returned. Signatures are
    not checked (the companion link is a local wire).
    """
    parser = mavlink.MAVLink(None)
    messages: list[mavlink.MAVLink_message] = []
    try:
        msg = parser.parse_char(bytes(data))
        while msg is not None:
            messages.append(msg)
            msg = parser.parse_char(b"")
    except Exception:  # pymavlink raises MAVError, and struct/index errors on odd bytes
        return messages, True
    return messages, parser.buf_len() > 0 or not messages


class Handled(NamedTuple):
    """What :func:`handle` did: the new state, the replies, and a one-word outcome.

    ``outcome``: ``"heartbeat"`` (companion), ``"heartbeat_other"``, ``"setpoint"``
    (stored), ``"setpoint_ignored"``, ``"command"`` (acked; see the ack's result),
    ``"not_for_us"`` (addressed elsewhere), ``"unhandled"`` (a message type the world
    does not act on).
    """

    state: VehicleState
    replies: list[mavlink.MAVLink_message]
    outcome: str


def _addressed_to(sysid: int, target_system: int, target_component: int | None = None) -> bool:
    if target_system not in (0, sysid):
        return False
    return target_component is None or target_component in (0, AUTOPILOT_COMPONENT)


def handle(
    state: VehicleState,
    index: int,
    msg: mavlink.MAVLink_message,
    now_s: float,
    *,
    params: VehicleParams,
) -> Handled:
    """Act on one message received by vehicle ``index`` at world time ``now_s``.

    Pure: returns the new state (``state`` itself when nothing changed) and the replies
    to send back to the message's sender (a COMMAND_ACK for a COMMAND_LONG, else none).
    """
    sysid = sysid_for_index(index)
    kind = msg.get_type()
    if kind == "HEARTBEAT":
        if msg.get_srcSystem() == sysid and msg.get_srcComponent() != AUTOPILOT_COMPONENT:
            return Handled(fleet_vehicle.touch_heartbeat(state, index, now_s), [], "heartbeat")
        return Handled(state, [], "heartbeat_other")
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        if not _addressed_to(sysid, msg.target_system, msg.target_component):
            return Handled(state, [], "not_for_us")
        velocity = _velocity_setpoint(msg)
        if velocity is None:
            return Handled(state, [], "setpoint_ignored")
        new, ok = fleet_vehicle.set_velocity(state, index, velocity, now_s)
        return Handled(new, [], "setpoint" if ok else "setpoint_ignored")
    if kind == "COMMAND_LONG":
        if not _addressed_to(sysid, msg.target_system, msg.target_component):
            return Handled(state, [], "not_for_us")
        new, result = _command(state, index, msg, now_s, params)
        ack = mavlink.MAVLink_command_ack_message(
            command=msg.command,
            result=result,
            target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(),
        )
        return Handled(new, [ack], "command")
    return Handled(state, [], "unhandled")


def _velocity_setpoint(msg) -> np.ndarray | None:
    """ENU velocity (m/s) of a velocity-only LOCAL_NED setpoint, else None."""
    if msg.coordinate_frame not in _VELOCITY_FRAMES:
        return None
    mask = int(msg.type_mask)
    if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
        return None
    if (mask & _POSITION_BITS) != _POSITION_BITS or (mask & _ACCEL_BITS) != _ACCEL_BITS:
        return None
    if mask & _VELOCITY_BITS:
        return None
    north, east, down = float(msg.vx), float(msg.vy), float(msg.vz)
    if not all(math.isfinite(v) for v in (north, east, down)):
        return None
    return np.array([east, north, -down])


def _command(state, index, msg, now_s, params) -> tuple[VehicleState, int]:
    """(new state, MAV_RESULT) of one COMMAND_LONG."""
    cmd = int(msg.command)
    flight = state.flight_state(index)
    if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        if msg.param1 == 1.0:
            new, ok = fleet_vehicle.arm(state, index, now_s)
        elif msg.param1 == 0.0:
            # Forced or not, a disarm in the air is refused (see the module docstring).
            new, ok = fleet_vehicle.disarm(state, index)
        else:
            return state, mavlink.MAV_RESULT_UNSUPPORTED
        return new, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
    if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
        if flight == FlightState.LANDING:
            return state, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        new, ok = fleet_vehicle.take_off(state, index, msg.param7, params)
        return new, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
    if cmd == mavlink.MAV_CMD_NAV_LAND:
        return _land(state, index)
    if cmd == mavlink.MAV_CMD_DO_SET_MODE:
        base_mode = msg.param1
        if not (
            math.isfinite(base_mode)
            and 0 <= base_mode <= 255
            and int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        ):
            return state, mavlink.MAV_RESULT_DENIED
        mode = msg.param2
        if mode == COPTER_MODE_GUIDED:
            if flight == FlightState.LANDING:
                return state, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            return state, mavlink.MAV_RESULT_ACCEPTED
        if mode == COPTER_MODE_LAND:
            return _land(state, index)
        return state, mavlink.MAV_RESULT_DENIED
    return state, mavlink.MAV_RESULT_UNSUPPORTED


def _land(state: VehicleState, index: int) -> tuple[VehicleState, int]:
    new, ok = fleet_vehicle.land(state, index)
    return new, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED


# -- telemetry -------------------------------------------------------------------------


def heartbeat(state: VehicleState, index: int) -> mavlink.MAVLink_heartbeat_message:
    """HEARTBEAT of vehicle ``index``: armed flag, GUIDED/LAND custom mode, status."""
    return mavlink.MAVLink_heartbeat_message(*_heartbeat_fields(state, index))


def _heartbeat_fields(state: VehicleState, index: int) -> tuple[int, ...]:
    flight = state.flight_state(index)
    armed = bool(state.armed[index])
    base_mode = (
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    )
    if armed:
        base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if state.failsafe[index] and flight == FlightState.LANDING:
        status = mavlink.MAV_STATE_CRITICAL
    elif armed:
        status = mavlink.MAV_STATE_ACTIVE
    else:
        status = mavlink.MAV_STATE_STANDBY
    mode = COPTER_MODE_LAND if flight == FlightState.LANDING else COPTER_MODE_GUIDED
    # type, autopilot, base_mode, custom_mode, system_status, mavlink_version
    return (
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        mode,
        status,
        3,
    )


_LANDED_STATE = {
    FlightState.DISARMED: mavlink.MAV_LANDED_STATE_ON_GROUND,
    FlightState.ARMED: mavlink.MAV_LANDED_STATE_ON_GROUND,
    FlightState.TAKING_OFF: mavlink.MAV_LANDED_STATE_TAKEOFF,
    FlightState.FLYING: mavlink.MAV_LANDED_STATE_IN_AIR,
    FlightState.LANDING: mavlink.MAV_LANDED_STATE_LANDING,
    FlightState.LANDED: mavlink.MAV_LANDED_STATE_ON_GROUND,
}


def extended_sys_state(
    state: VehicleState, index: int
) -> mavlink.MAVLink_extended_sys_state_message:
    """EXTENDED_SYS_STATE: on ground / taking off / in air / landing."""
    return mavlink.MAVLink_extended_sys_state_message(*_extended_sys_state_fields(state, index))


def _extended_sys_state_fields(state: VehicleState, index: int) -> tuple[int, int]:
    # vtol_state, landed_state
    return mavlink.MAV_VTOL_STATE_UNDEFINED, _LANDED_STATE[state.flight_state(index)]


def _cm_s(value_mps: float) -> int:
    # Plain Python: np.clip on a scalar cost ~10 µs, three times per vehicle and message.
    return max(-_INT16_MAX, min(_INT16_MAX, round(value_mps * 100.0)))


def global_position_int(
    state: VehicleState, index: int, now_s: float, *, params: VehicleParams
) -> mavlink.MAVLink_global_position_int_message:
    """GLOBAL_POSITION_INT of vehicle ``index`` at world time ``now_s``.

    lat/lon: degrees × 1e7 (rounded; ≤ 0.5e-7° ≈ 6 mm of error), alt: mm above mean sea
    level (``origin_alt_m`` + z), relative_alt: mm above the ground, vx/vy/vz: cm/s
    north/east/down, hdg: 65535 (unknown), time_boot_ms: world time (wraps at 2³²).
    """
    return mavlink.MAVLink_global_position_int_message(
        *_global_position_int_fields(state, index, now_s, params)
    )


def _global_position_int_fields(
    state: VehicleState, index: int, now_s: float, params: VehicleParams
) -> tuple[int, ...]:
    return _global_position_int_rows(state, [index], now_s, params)[0]


def _global_position_int_rows(
    state: VehicleState, indices: Sequence[int], now_s: float, params: VehicleParams
) -> list[tuple[int, ...]]:
    """GLOBAL_POSITION_INT fields (constructor order) of each vehicle in ``indices``,
    their geodetic fixes in one conversion (element-wise: the same bits as one by one)."""
    index = np.asarray(indices, dtype=np.int64)
    position = state.position_m[index]
    east, north = position[:, 0], position[:, 1]
    lat, lon = geo.local_to_geodetic(north, east, *params.geo_origin)
    time_boot_ms = int(max(now_s, 0.0) * 1000.0) % _UINT32
    alt0 = params.origin_alt_m
    rows = []
    for (_, _, z), (v_east, v_north, v_up), la, lo in zip(
        position.tolist(),
        state.velocity_mps[index].tolist(),
        lat.tolist(),
        lon.tolist(),
        strict=True,
    ):
        # time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg
        rows.append(
            (
                time_boot_ms,
                round(la * 1e7),
                round(lo * 1e7),
                round((alt0 + z) * 1000.0),
                round(z * 1000.0),
                _cm_s(v_north),
                _cm_s(v_east),
                _cm_s(-v_up),
                65535,
            )
        )
    return rows


def telemetry(
    state: VehicleState,
    index: int,
    now_s: float,
    *,
    params: VehicleParams,
    status: bool = True,
    position: bool = True,
) -> list[mavlink.MAVLink_message]:
    """Telemetry of vehicle ``index`` at ``now_s``: HEARTBEAT and EXTENDED_SYS_STATE
    (``status``), GLOBAL_POSITION_INT (``position``), in that order."""
    out: list[mavlink.MAVLink_message] = []
    if status:
        out += [heartbeat(state, index), extended_sys_state(state, index)]
    if position:
        out.append(global_position_int(state, index, now_s, params=params))
    return out


def telemetry_frames(
    state: VehicleState,
    indices: Sequence[int],
    now_s: float,
    mavs: Sequence[mavlink.MAVLink],
    *,
    params: VehicleParams,
    status: bool = True,
    position: bool = True,
) -> list[list[bytes]]:
    """For each vehicle ``indices[k]``: ``[m.pack(mavs[k]) for m in telemetry(...)]``.

    On unsigned links with fastcrc's C checksum the frames are packed with struct and
    the fixes converted in one call (the same bytes: a test binds them), ~4× less CPU
    than pymavlink's messages one by one: the world sends them for every vehicle at once.
    """
    if not transport_mavlink.FAST_CRC or any(mav.signing.sign_outgoing for mav in mavs):
        return [
            [
                m.pack(mav)
                for m in telemetry(state, i, now_s, params=params, status=status, position=position)
            ]
            for i, mav in zip(indices, mavs, strict=True)
        ]
    frame = transport_mavlink.message_frame
    fixes = _global_position_int_rows(state, indices, now_s, params) if position else None
    out = []
    for k, (i, mav) in enumerate(zip(indices, mavs, strict=True)):
        frames = []
        if status:
            frames.append(
                frame(mavlink.MAVLink_heartbeat_message, mav, *_heartbeat_fields(state, i))
            )
            frames.append(
                frame(
                    mavlink.MAVLink_extended_sys_state_message,
                    mav,
                    *_extended_sys_state_fields(state, i),
                )
            )
        if fixes is not None:
            frames.append(frame(mavlink.MAVLink_global_position_int_message, mav, *fixes[k]))
        out.append(frames)
    return out
