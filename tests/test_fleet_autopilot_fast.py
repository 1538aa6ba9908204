"""Autopilot.poll's struct path for streamed telemetry against the general path
(fc.decode_datagram + Autopilot._apply, kept as the oracle)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from swarmlink.fleet import flight_controller as fc
from swarmlink.fleet.node import Autopilot

_I32 = st.integers(-(2**31), 2**31 - 1)


def _frames():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = st.builds(
        lambda b, s: mavlink.MAVLink_heartbeat_message(2, 3, b, 0, s, 3).pack(enc),
        st.integers(0, 255),
        st.integers(0, 255),
    )
    ext = st.builds(
        lambda v, ls: mavlink.MAVLink_extended_sys_state_message(v, ls).pack(enc),
        st.integers(0, 255),
        st.integers(0, 255),
    )
    gpi = st.builds(
        lambda t, la, lo, a, r: mavlink.MAVLink_global_position_int_message(
            t, la, lo, a, r, 0, 0, 0, 0
        ).pack(enc),
        st.integers(0, 2**32 - 1),
        _I32,
        _I32,
        _I32,
        _I32,
    )
    ack = st.builds(
        lambda c, r: mavlink.MAVLink_command_ack_message(c, r).pack(enc),
        st.integers(0, 65535),
        st.integers(0, 255),
    )
    return st.one_of(heartbeat, ext, gpi, ack)


def _mutated(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for pos, val in edits:
        if b:
            b[pos % len(b)] = val
    return bytes(b)


_DATAGRAMS = st.one_of(
    _frames(),
    st.builds(
        _mutated,
        _frames(),
        st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), max_size=3),
    ),
    st.builds(lambda d, k: d[:k], _frames(), st.integers(0, 40)),
    st.builds(lambda a, b: a + b, _frames(), _frames()),
    st.binary(max_size=40),
)


def _state(ap: Autopilot):
    lla = ap.lat_lon_alt
    return (
        None if lla is None else tuple(math.copysign(1.0, v) * abs(v) for v in lla),
        ap.armed,
        ap.in_air,
        ap.last_heard_s,
        list(ap.acks),
    )


@settings(max_examples=600, deadline=None)
@given(st.lists(_DATAGRAMS, max_size=6))
def test_fast_telemetry_matches_pymavlink(datagrams):
    fast = Autopilot(("127.0.0.1", 9), 1)
    slow = Autopilot(("127.0.0.1", 9), 1)
    try:
        for k, data in enumerate(datagrams):
            if not fast._apply_telemetry(data, float(k)):
                fast._apply(fc.decode_datagram(data)[0], float(k))
            slow._apply(fc.decode_datagram(data)[0], float(k))
            assert repr(_state(fast)) == repr(_state(slow))
    finally:
        fast.close()
        slow.close()


def test_fast_path_takes_the_streamed_telemetry():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ap = Autopilot(("127.0.0.1", 9), 1)
    try:
        for msg in (
            mavlink.MAVLink_heartbeat_message(2, 3, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3),
            mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR),
            mavlink.MAVLink_global_position_int_message(
                5, 473977000, 85000000, 9, 10000, 0, 0, 0, 0
            ),
        ):
            assert ap._apply_telemetry(msg.pack(enc), 1.0)
        assert ap.armed and ap.in_air
        assert ap.lat_lon_alt == (473977000 * 1e-7, 85000000 * 1e-7, 10000 * 1e-3)
        # A signed frame or an ack goes the general way.
        ack = mavlink.MAVLink_command_ack_message(400, 0).pack(enc)
        assert not ap._apply_telemetry(ack, 1.0)
    finally:
        ap.close()


@settings(max_examples=400, deadline=None)
@given(
    st.tuples(*[st.floats(width=32) | st.floats(-1e3, 1e3)] * 3),
    st.integers(1, 255),
    st.integers(0, 255),
)
def test_velocity_frame_matches_pymavlink(v, sysid, seq):
    ap = Autopilot(("127.0.0.1", 9), sysid)
    try:
        ap.mav.seq = seq
        assert ap._velocity_frame(*v) == ap._velocity_message(*v).pack(ap.mav)
    finally:
        ap.close()
