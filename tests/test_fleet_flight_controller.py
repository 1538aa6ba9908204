"""The simulated autopilot's MAVLink: commands and acks, setpoints, telemetry, decoding."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from swarmlink import geo
from swarmlink.fleet import flight_controller as fc
from swarmlink.fleet import vehicle as fv
from swarmlink.fleet.vehicle import FlightState
from swarmlink.sim.scenario import load_scenario
from swarmlink.transport import mavlink as transport_mavlink

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
BUSY = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(
        "ghedini-2017",
        [
            "robots.count=2",
            'robots.init="explicit"',
            "robots.positions=[[10.0, 20.0], [-30.0, 5.0]]",
            "robots.ids=[24, 300]",  # ids beyond 255: the system id is index + 1
        ],
    )


@pytest.fixture
def params(scenario):
    return fv.params_from_scenario(scenario, origin_alt_m=50.0)


def companion(index: int) -> mavlink.MAVLink:
    """The encoder of vehicle ``index``'s companion (messages carry its source ids)."""
    return mavlink.MAVLink(
        None, srcSystem=fc.sysid_for_index(index), srcComponent=fc.COMPANION_COMPONENT
    )


def wire(msg, sender: mavlink.MAVLink):
    """``msg`` as received: packed by ``sender`` and decoded again."""
    decoded, malformed = fc.decode_datagram(msg.pack(sender))
    assert not malformed and len(decoded) == 1
    return decoded[0]


def command(index, cmd, *params, target=None, component=1):
    values = [*params, *[0.0] * (7 - len(params))]
    msg = mavlink.MAVLink_command_long_message(
        fc.sysid_for_index(index) if target is None else target, component, cmd, 0, *values
    )
    return wire(msg, companion(index))


def setpoint(index, vx, vy, vz, mask=fc.VELOCITY_ONLY_TYPE_MASK, frame=None, target=None):
    frame = mavlink.MAV_FRAME_LOCAL_NED if frame is None else frame
    target = fc.sysid_for_index(index) if target is None else target
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0
    )
    return wire(msg, companion(index))


def send(state, index, msg, params, now_s=0.0):
    return fc.handle(state, index, msg, now_s, params=params)


def ack_of(handled):
    assert handled.outcome == "command"
    (ack,) = handled.replies
    assert ack.get_type() == "COMMAND_ACK"
    return ack.result


def test_system_ids_and_their_limit():
    assert [fc.sysid_for_index(i) for i in (0, 1, 253)] == [1, 2, 254]
    assert fc.index_for_sysid(254) == 253
    fc.check_vehicle_count(254)
    with pytest.raises(ValueError, match=r"at most 254 vehicles"):
        fc.check_vehicle_count(255)
    with pytest.raises(ValueError):
        fc.sysid_for_index(254)
    with pytest.raises(ValueError):
        fc.index_for_sysid(0)
    with pytest.raises(ValueError):
        fc.index_for_sysid(255)


def test_arm_take_off_land_acks_like_an_autopilot(scenario, params):
    state = fv.initial_state(scenario)
    arm_disarm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    takeoff, land = mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND
    # Take-off when disarmed is denied, so is landing on the ground.
    h = send(state, 0, command(0, takeoff, *[0] * 6, 10.0), params)
    assert ack_of(h) == DENIED and h.state is state
    assert ack_of(send(state, 0, command(0, land), params)) == DENIED
    # Arm; the ack answers the sender's ids and command.
    h = send(state, 0, command(0, arm_disarm, 1.0), params)
    assert ack_of(h) == ACCEPTED
    ack = h.replies[0]
    assert (ack.command, ack.target_system, ack.target_component) == (
        arm_disarm,
        1,
        fc.COMPANION_COMPONENT,
    )
    state = h.state
    assert state.flight_state(0) == FlightState.ARMED
    assert state.flight_state(1) == FlightState.DISARMED
    assert ack_of(send(state, 0, command(0, arm_disarm, 1.0), params)) == ACCEPTED  # again
    assert ack_of(send(state, 0, command(0, arm_disarm, 0.5), params)) == UNSUPPORTED
    # Bad altitudes are denied; a good one is accepted.
    for alt in (0.0, -5.0, math.nan, math.inf, 1e6):
        assert ack_of(send(state, 0, command(0, takeoff, *[0] * 6, alt), params)) == DENIED
    h = send(state, 0, command(0, takeoff, *[0] * 6, 10.0), params)
    assert ack_of(h) == ACCEPTED
    state = h.state
    assert state.flight_state(0) == FlightState.TAKING_OFF
    assert state.target_altitude_m[0] == 10.0
    # In the air: no second take-off, no disarm (forced or not).
    assert ack_of(send(state, 0, command(0, takeoff, *[0] * 6, 5.0), params)) == DENIED
    assert ack_of(send(state, 0, command(0, arm_disarm, 0.0), params)) == DENIED
    assert ack_of(send(state, 0, command(0, arm_disarm, 0.0, 21196.0), params)) == DENIED
    # Land; while landing a take-off is "try again later", a second land is fine.
    h = send(state, 0, command(0, land), params)
    assert ack_of(h) == ACCEPTED
    state = h.state
    assert state.flight_state(0) == FlightState.LANDING
    assert ack_of(send(state, 0, command(0, takeoff, *[0] * 6, 5.0), params)) == BUSY
    assert ack_of(send(state, 0, command(0, land), params)) == ACCEPTED
    # Unknown commands.
    h = send(state, 0, command(0, mavlink.MAV_CMD_DO_SET_SERVO, 1.0), params)
    assert ack_of(h) == UNSUPPORTED and h.state is state


def test_set_mode_guided_and_land(scenario, params):
    state = fv.initial_state(scenario, airborne=True)
    custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    h = send(state, 1, command(1, set_mode, custom, fc.COPTER_MODE_GUIDED), params)
    assert ack_of(h) == ACCEPTED and h.state.flight_state(1) == FlightState.FLYING
    assert ack_of(send(state, 1, command(1, set_mode, custom, 0.0), params)) == DENIED  # STABILIZE
    assert ack_of(send(state, 1, command(1, set_mode, 0.0, 4.0), params)) == DENIED  # no flag
    assert ack_of(send(state, 1, command(1, set_mode, math.nan, 4.0), params)) == DENIED
    h = send(state, 1, command(1, set_mode, custom, fc.COPTER_MODE_LAND), params)
    assert ack_of(h) == ACCEPTED and h.state.flight_state(1) == FlightState.LANDING
    again = send(h.state, 1, command(1, set_mode, custom, fc.COPTER_MODE_GUIDED), params)
    assert ack_of(again) == BUSY


def test_messages_for_someone_else_get_no_reply(scenario, params):
    state = fv.initial_state(scenario)
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    h = send(state, 0, command(0, arm, 1.0, target=2), params)
    assert h.outcome == "not_for_us" and h.replies == [] and h.state is state
    h = send(state, 0, command(0, arm, 1.0, component=fc.COMPANION_COMPONENT), params)
    assert h.outcome == "not_for_us"
    # Target 0 (everyone) and component 0 are for us.
    assert ack_of(send(state, 0, command(0, arm, 1.0, target=0, component=0), params)) == ACCEPTED
    assert send(state, 0, setpoint(0, 1, 0, 0, target=7), params).outcome == "not_for_us"


def test_velocity_setpoints_ned_to_enu(scenario, params):
    state = fv.initial_state(scenario, airborne=True)
    h = send(state, 0, setpoint(0, 1.5, -0.5, -0.25), params, now_s=3.0)
    assert h.outcome == "setpoint" and h.replies == []
    # NED (north 1.5, east -0.5, down -0.25) → ENU (east -0.5, north 1.5, up 0.25).
    assert h.state.command_mps[0] == pytest.approx([-0.5, 1.5, 0.25])
    assert h.state.command_time_s[0] == 3.0
    h = send(state, 0, setpoint(0, 1, 0, 0, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED), params)
    assert h.outcome == "setpoint"
    # Yaw bits are free (yaw is not simulated).
    yaw_used = fc.VELOCITY_ONLY_TYPE_MASK & ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    assert send(state, 0, setpoint(0, 1, 0, 0, mask=yaw_used), params).outcome == "setpoint"


@pytest.mark.parametrize(
    "mask, frame, values",
    [
        (0b0000_1111_1000, None, (1, 0, 0)),  # a position setpoint
        (0, None, (1, 0, 0)),  # position + velocity + acceleration
        (fc.VELOCITY_ONLY_TYPE_MASK & ~mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, None, (1, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK | mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE, None, (1, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK | mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET, None, (1, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK, mavlink.MAV_FRAME_BODY_NED, (1, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (1, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK, None, (math.nan, 0, 0)),
        (fc.VELOCITY_ONLY_TYPE_MASK, None, (0, math.inf, 0)),
    ],
)
def test_other_setpoints_are_ignored(scenario, params, mask, frame, values):
    state = fv.initial_state(scenario, airborne=True)
    h = send(state, 0, setpoint(0, *values, mask=mask, frame=frame), params)
    assert h.outcome == "setpoint_ignored" and h.replies == [] and h.state is state


def test_setpoints_outside_guided_flight_are_ignored(scenario, params):
    state = fv.initial_state(scenario)  # on the ground
    assert send(state, 0, setpoint(0, 1, 0, 0), params).outcome == "setpoint_ignored"


def test_only_the_companions_heartbeat_feeds_the_failsafe(scenario, params):
    state = fv.initial_state(scenario)
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
    )
    h = send(state, 1, wire(hb, companion(1)), params, now_s=2.5)
    assert h.outcome == "heartbeat" and h.state.heartbeat_time_s[1] == 2.5
    assert np.isnan(h.state.heartbeat_time_s[0])
    gcs = mavlink.MAVLink(None, srcSystem=fc.GROUND_STATION_SYSID, srcComponent=190)
    assert send(state, 1, wire(hb, gcs), params).outcome == "heartbeat_other"
    other_vehicle = companion(0)  # system 1 is not vehicle 1's
    assert send(state, 1, wire(hb, other_vehicle), params).outcome == "heartbeat_other"
    autopilot = mavlink.MAVLink(None, srcSystem=2, srcComponent=fc.AUTOPILOT_COMPONENT)
    assert send(state, 1, wire(hb, autopilot), params).outcome == "heartbeat_other"
    status = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert send(state, 1, wire(status, companion(1)), params).outcome == "unhandled"


def test_heartbeat_telemetry(scenario, params):
    state = fv.initial_state(scenario)
    hb = fc.heartbeat(state, 0)
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert hb.custom_mode == fc.COPTER_MODE_GUIDED
    state, _ = fv.arm(state, 0, 0.0)
    hb = fc.heartbeat(state, 0)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    ext = fc.extended_sys_state(state, 0)
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    # A failsafe landing: LAND mode, critical.
    flying = fv.initial_state(scenario, airborne=True)
    landing = fv.step(flying, 6.0, params)  # heard at 0, then silent
    landing = fv.step(landing, 0.1, params)
    assert landing.failsafe[0] and landing.flight_state(0) == FlightState.LANDING
    hb = fc.heartbeat(landing, 0)
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL
    assert hb.custom_mode == fc.COPTER_MODE_LAND
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert fc.extended_sys_state(landing, 0).landed_state == mavlink.MAV_LANDED_STATE_LANDING
    assert fc.extended_sys_state(flying, 0).landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def test_global_position_int_round_trips_through_geo(scenario, params):
    state = fv.initial_state(scenario, airborne=True)
    state, _ = fv.set_velocity(state, 1, [1.25, -0.5, 0.0], 0.0)
    state = fv.step(state, 0.1, params)
    for index in range(state.n):
        msg = wire(fc.global_position_int(state, index, 12.3456, params=params), companion(index))
        assert msg.time_boot_ms == 12345
        east_north_up = geo.geodetic_to_enu(
            [msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3], *params.geo_origin, 50.0
        )
        # 1e-7 degrees is about 1.1 cm of latitude; alt is in mm.
        assert east_north_up[:2] == pytest.approx(state.position_m[index, :2], abs=0.012)
        assert msg.alt == round((50.0 + state.position_m[index, 2]) * 1000)
        assert msg.relative_alt == round(state.position_m[index, 2] * 1000)
        v_east, v_north, v_up = state.velocity_mps[index]
        assert (msg.vx, msg.vy, msg.vz) == (
            round(v_north * 100),
            round(v_east * 100),
            round(-v_up * 100),
        )
        assert msg.hdg == 65535
    assert (msg.vx, msg.vy) == (-50, 125)
    # The clock wraps as a uint32 would.
    later = fc.global_position_int(state, 0, 2.0**32 / 1000 + 1.0, params=params)
    assert later.time_boot_ms == 1000


def test_telemetry_bundle_packs(scenario, params):
    state = fv.initial_state(scenario)
    msgs = fc.telemetry(state, 1, 1.0, params=params)
    assert [m.get_type() for m in msgs] == [
        "HEARTBEAT",
        "EXTENDED_SYS_STATE",
        "GLOBAL_POSITION_INT",
    ]
    assert [m.get_type() for m in fc.telemetry(state, 1, 1.0, params=params, status=False)] == [
        "GLOBAL_POSITION_INT"
    ]
    autopilot = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    data = b"".join(m.pack(autopilot) for m in msgs)
    decoded, malformed = fc.decode_datagram(data)
    assert not malformed
    assert [m.get_type() for m in decoded] == [m.get_type() for m in msgs]
    assert all(m.get_srcSystem() == 2 for m in decoded)


def test_decode_datagram_flags_malformed_input():
    good = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(companion(0))
    assert fc.decode_datagram(good + good)[1] is False
    assert len(fc.decode_datagram(good + good)[0]) == 2
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for data in (b"", b"garbage", good[:7], bytes(bad_crc), b"\xfd" * 300, bytes(range(256))):
        messages, malformed = fc.decode_datagram(data)
        assert malformed and messages == []
    # What came before the fault is kept.
    messages, malformed = fc.decode_datagram(good + b"junk")
    assert malformed and len(messages) == 1


def test_handle_never_raises_on_odd_values(scenario, params):
    """Every float a COMMAND_LONG can carry, on every state: an ack, never an exception."""
    rng = np.random.default_rng(3)
    odd = [math.nan, math.inf, -math.inf, 0.0, 1.0, -1.0, 21196.0, 1e38, 4.0, 9.0, 255.0]
    states = [fv.initial_state(scenario), fv.initial_state(scenario, airborne=True)]
    commands = [
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink.MAV_CMD_NAV_TAKEOFF,
        mavlink.MAV_CMD_NAV_LAND,
        mavlink.MAV_CMD_DO_SET_MODE,
        0,
        65535,
    ]
    for _ in range(300):
        values = rng.choice(odd, 7)
        cmd = int(rng.choice(commands))
        for state in states:
            result = ack_of(send(state, 0, command(0, cmd, *values), params))
            assert result in (ACCEPTED, DENIED, BUSY, UNSUPPORTED)


_COORD = st.floats(-5e3, 5e3) | st.sampled_from([0.0, -0.0, 1e-9, 2.5e-5])
_SPEED = st.floats(-400.0, 400.0) | st.sampled_from([0.0, 327.67, -327.675, 1e6])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(*[_COORD] * 3, *[_SPEED] * 3), min_size=1, max_size=6),
    st.floats(-5.0, 5e6),
    st.booleans(),
    st.booleans(),
    st.lists(st.sampled_from(list(FlightState)), min_size=6, max_size=6),
    st.integers(0, 255),
)
def test_telemetry_frames_are_pymavlinks_bytes(rows, now_s, status, position, flights, seq):
    """The world's struct-packed telemetry (fixes converted in one call) against
    pymavlink packing each vehicle's messages: the same bytes, vehicle by vehicle."""
    n = len(rows)
    sc = load_scenario("ghedini-2017", [f"robots.count={n}", "robots.init='uniform'"])
    params = fv.params_from_scenario(sc, origin_alt_m=50.0)
    arr = np.array(rows, dtype=np.float64)
    state = fv.initial_state(sc)
    state = dataclasses.replace(
        state,
        position_m=arr[:, :3],
        velocity_mps=arr[:, 3:],
        flight=np.array([int(f) for f in flights[:n]], dtype=state.flight.dtype),
        failsafe=np.array([k % 2 == 1 for k in range(n)]),  # CRITICAL when landing
    )
    indices = list(range(n))[::-1]  # any order, any subset
    mavs = [mavlink.MAVLink(None, srcSystem=fc.sysid_for_index(i), srcComponent=1) for i in indices]
    for mav in mavs:
        mav.seq = seq
    kwargs = {"params": params, "status": status, "position": position}
    frames = fc.telemetry_frames(state, indices, now_s, mavs, **kwargs)
    expected = [
        [m.pack(mav) for m in fc.telemetry(state, i, now_s, **kwargs)]
        for i, mav in zip(indices, mavs, strict=True)
    ]
    assert frames == expected


def test_telemetry_frames_on_a_signed_link_are_pymavlinks(scenario, params):
    state = fv.initial_state(scenario)
    mav = companion(0)
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = 1
    (frames,) = fc.telemetry_frames(state, [0], 1.0, [mav], params=params)
    assert len(frames) == 3
    assert all(f[2] == mavlink.MAVLINK_IFLAG_SIGNED for f in frames)  # signed: pymavlink's


def test_message_frame_refuses_array_fields_and_signed_links():
    with pytest.raises(TypeError, match="array fields"):
        transport_mavlink.message_frame(mavlink.MAVLink_statustext_message, companion(0), 0, b"x")
    mav = companion(0)
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    with pytest.raises(ValueError, match="unsigned"):
        transport_mavlink.message_frame(mavlink.MAVLink_heartbeat_message, mav, 2, 3, 0, 0, 4, 3)
