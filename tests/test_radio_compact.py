"""Compact binary payloads: round trips, exact byte counts, wrapping counters, rejects."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.radio import codec
from swarmlink.radio.codec import CorruptPacketError
from swarmlink.radio.compact import RecordLayout, float32_layout, unwrap_u16

#: A 2-D position flood record: origin id, stamp (wraps), east, north.
POSITION = RecordLayout(("u2", "u2", "f4", "f4"), wrap=(False, True, False, False))
MIXED = RecordLayout(("u2", "i2", "f4", "u2", "f4"), wrap=(False, False, False, True, False))

ids = st.integers(0, 65535)
counters = st.integers(-(10**9), 10**9)
shorts = st.integers(-32768, 32767)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


def _rows(draw_row, max_rows=12):
    return st.lists(draw_row, min_size=0, max_size=max_rows)


mixed_rows = _rows(st.tuples(ids, shorts, floats, counters, floats))


# --- round trip -------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(mixed_rows)
def test_decode_of_encode_is_quantize(rows):
    vals = np.array(rows, dtype=np.float64).reshape(len(rows), MIXED.width)
    q = MIXED.quantize(vals)
    data = MIXED.encode(vals)
    assert len(data) == len(rows) * MIXED.itemsize
    back = MIXED.decode(data)
    assert back.shape == (len(rows), MIXED.width)
    np.testing.assert_array_equal(back, q)  # NaN == NaN here, bit-level float32 values
    # What quantize does, column by column.
    if rows:
        np.testing.assert_array_equal(q[:, 0], vals[:, 0])
        np.testing.assert_array_equal(q[:, 1], vals[:, 1])
        with np.errstate(over="ignore"):
            for col in (2, 4):
                np.testing.assert_array_equal(
                    q[:, col], vals[:, col].astype(np.float32).astype(np.float64)
                )
        np.testing.assert_array_equal(q[:, 3], np.mod(vals[:, 3], 65536))
        # Quantizing twice changes nothing (what a relay re-sends is what it received).
        np.testing.assert_array_equal(MIXED.quantize(q), q)


def test_hand_computed_bytes():
    row = [258, 65537, 1.0, -2.5]  # stamp 65537 wraps to 1
    data = POSITION.encode(row)
    assert data == b"\x01\x02\x00\x01" + struct.pack(">ff", 1.0, -2.5)
    assert data.hex() == "010200013f800000c0200000"
    signed = RecordLayout(("i2", "f4")).encode([[-2, 0.1]])
    assert signed == b"\xff\xfe" + struct.pack(">f", 0.1)
    np.testing.assert_array_equal(
        RecordLayout(("i2", "f4")).decode(signed), [[-2.0, float(np.float32(0.1))]]
    )
    # Big-endian float32, with the float32 rounding of 0.1.
    assert float32_layout(1).decode(struct.pack(">f", 0.1))[0, 0] == float(np.float32(0.1))


def test_itemsize_and_width():
    assert POSITION.itemsize == 12 and POSITION.width == 4
    assert RecordLayout(("u2", "u2", "f4", "f4", "f4")).itemsize == 16
    assert MIXED.itemsize == 2 + 2 + 4 + 2 + 4
    assert float32_layout(5).itemsize == 20 and float32_layout(5).width == 5
    assert POSITION.dtype.itemsize == POSITION.itemsize


def test_empty_payload_decodes_to_no_rows():
    assert POSITION.encode(np.zeros((0, 4))) == b""
    assert POSITION.decode(b"").shape == (0, 4)


# --- sizes ------------------------------------------------------------------------


def test_message_size_of_fourteen_position_records_by_hand():
    # 1 (broadcast type) + (3 + len("lflood")) + (3 + 14 × 12)
    expected = 1 + (3 + 6) + (3 + 14 * 12)
    assert expected == 181
    assert int(POSITION.message_size("lflood", 14)) == expected
    assert int(POSITION.message_size(6, 14)) == expected  # topic given by its byte length
    assert int(codec.string_message_size("lflood", 14 * 12)) == expected
    # With the stack's 2-byte length prefix and the 4-byte buffer header: 187 ≤ 190.
    assert expected + codec.MESSAGE_LENGTH_BYTES + codec.BUFFER_HEADER_BYTES == 187
    np.testing.assert_array_equal(
        POSITION.message_size("lflood", np.arange(4)), 1 + 9 + 3 + 12 * np.arange(4)
    )


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.sampled_from(["u2", "i2", "f4"]), min_size=1, max_size=8),
    st.integers(0, 40),
    st.integers(0, 300),
)
def test_message_size_matches_codec_string_size(cols, topic_len, n_rows):
    layout = RecordLayout(tuple(cols))
    topic = "t" * topic_len
    expect = 1 + (3 + topic_len) + (3 + n_rows * layout.itemsize)
    assert int(layout.message_size(topic, n_rows)) == expect
    assert int(codec.string_message_size(topic, n_rows * layout.itemsize)) == expect


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.sampled_from(["u2", "i2", "f4"]), min_size=1, max_size=8),
    st.integers(0, 20),
    st.integers(-5, 400),
)
def test_rows_that_fit_is_the_largest_count(cols, topic_len, free):
    layout = RecordLayout(tuple(cols))
    k = layout.rows_that_fit(topic_len, free)
    assert k >= 0

    def cost(r):
        return int(layout.message_size(topic_len, r)) + 2

    if k > 0:
        assert cost(k) <= free
    else:
        assert cost(1) > free
    assert cost(k + 1) > free


def test_rows_that_fit_by_hand():
    # 190 − 4 (buffer header) = 186 free: 2 + 13 + 12 k ≤ 186 → k = 14.
    assert POSITION.rows_that_fit(6, 186) == 14
    assert POSITION.rows_that_fit(6, 2 + 13 + 12 * 14) == 14
    assert POSITION.rows_that_fit(6, 2 + 13 + 12 * 14 - 1) == 13
    assert POSITION.rows_that_fit(6, 0) == 0


# --- rejects ----------------------------------------------------------------------


def test_truncated_payload_is_corrupt():
    data = POSITION.encode([[1, 2, 3.0, 4.0], [5, 6, 7.0, 8.0], [9, 10, 11.0, 12.0]])
    for cut in range(1, len(data)):
        if cut % POSITION.itemsize:
            with pytest.raises(CorruptPacketError):
                POSITION.decode(data[:cut])
        else:
            assert POSITION.decode(data[:cut]).shape == (cut // POSITION.itemsize, 4)
    with pytest.raises(CorruptPacketError):
        POSITION.decode(data + b"\x00")
    assert issubclass(CorruptPacketError, ValueError)


def test_bad_ids_raise_value_error():
    with pytest.raises(ValueError, match=r"\[0, 65535\]"):
        POSITION.quantize([[65536, 0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"\[0, 65535\]"):
        POSITION.encode([[-1, 0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="integers"):
        POSITION.quantize([[1.5, 0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="integers"):
        POSITION.quantize([[3, 0.25, 0.0, 0.0]])  # counters must be integers too
    with pytest.raises(ValueError, match="integers"):
        POSITION.quantize([[np.nan, 0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="integers"):
        POSITION.quantize([[0, np.inf, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"\[-32768, 32767\]"):
        RecordLayout(("i2",)).quantize([[32768]])
    with pytest.raises(ValueError):
        POSITION.quantize(np.zeros((2, 3)))  # wrong width
    # The largest id passes.
    assert POSITION.quantize([[65535, 0, 0.0, 0.0]])[0, 0] == 65535


def test_bad_layouts():
    with pytest.raises(ValueError):
        RecordLayout(())
    with pytest.raises(ValueError):
        RecordLayout(("u8",))
    with pytest.raises(ValueError):
        RecordLayout(("u2", "f4"), wrap=(True,))


def test_u4_ids_for_swarms_beyond_16_bit_ids():
    layout = RecordLayout(("u4", "f4"))
    assert layout.itemsize == 8
    rows = np.array([[70_000.0, 1.5], [2.0**32 - 1, -2.0]])
    np.testing.assert_array_equal(layout.decode(layout.encode(rows)), layout.quantize(rows))
    np.testing.assert_array_equal(layout.quantize(rows), rows)
    with pytest.raises(ValueError, match="must lie in"):
        layout.quantize([[2.0**32, 0.0]])
    with pytest.raises(ValueError, match="must lie in"):
        RecordLayout(("u2", "f4")).quantize([[70_000.0, 0.0]])


# --- wrapping counters ------------------------------------------------------------


def test_counters_wrap_modulo_2_16():
    vals = [[0, 65535, 0.0, 0.0], [0, 65536, 0.0, 0.0], [0, 70000, 0.0, 0.0], [0, -1, 0.0, 0.0]]
    q = POSITION.quantize(vals)
    np.testing.assert_array_equal(q[:, 1], [65535, 0, 70000 - 65536, 65535])
    np.testing.assert_array_equal(POSITION.decode(POSITION.encode(vals))[:, 1], q[:, 1])


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**40), st.integers(0, 32767))
def test_unwrap_round_trip_up_to_32767_behind(reference, behind):
    full = reference - behind
    wire = POSITION.quantize([[0, full, 0.0, 0.0]])[0, 1]
    assert 0 <= wire < 65536
    assert int(unwrap_u16(int(wire), reference)) == full


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**40), st.lists(st.integers(0, 32767), min_size=1, max_size=30))
def test_unwrap_is_vectorised(reference, behinds):
    full = reference - np.array(behinds, dtype=np.int64)
    wire = np.mod(full, 65536)
    np.testing.assert_array_equal(unwrap_u16(wire, reference), full)
    # A per-record reference (each receiver's own counter).
    refs = full + np.array(behinds[::-1], dtype=np.int64) % 32768
    np.testing.assert_array_equal(unwrap_u16(wire, refs), full)


def test_unwrap_limit_is_32768_steps():
    # 32 768 behind is ambiguous and read as 32 768 ahead: the documented limit.
    ref = 100_000
    assert int(unwrap_u16((ref - 32768) % 65536, ref)) == ref + 32768
    assert int(unwrap_u16((ref - 32767) % 65536, ref)) == ref - 32767
    assert int(unwrap_u16(ref % 65536, ref)) == ref


# --- the vectorized paths are the column-wise definitions -------------------------

LAYOUTS = [POSITION, MIXED, float32_layout(3), RecordLayout(("u4", "f4", "i2"))]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(LAYOUTS), st.binary(max_size=60), st.data())
def test_canonical_is_the_reencoding_check(layout, data, draw):
    # Splice signalling and quiet NaN bit patterns into the float columns: random bytes
    # rarely hit them, and they are what the check is about.
    raw = bytearray(data[: len(data) - len(data) % layout.itemsize])
    offsets = np.cumsum([0] + [{"u2": 2, "i2": 2, "u4": 4, "f4": 4}[c] for c in layout.columns])
    for row in range(len(raw) // layout.itemsize):
        for col, kind in enumerate(layout.columns):
            if kind == "f4" and draw.draw(st.booleans()):
                pattern = draw.draw(
                    st.sampled_from([b"\x7f\x80\x00\x01", b"\xff\xa0\x00\x00", b"\x7f\xc0\x00\x00"])
                )
                at = row * layout.itemsize + int(offsets[col])
                raw[at : at + 4] = pattern
    raw = bytes(raw)
    with np.errstate(invalid="ignore"):
        rows = layout.decode(raw)
        assert layout.canonical(raw) == (layout.encode(rows) == raw)
    assert not layout.canonical(raw + b"\x00")  # not whole rows


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(LAYOUTS), st.data())
def test_quantize_is_quantize_column_by_column(layout, draw):
    n_rows = draw.draw(st.integers(0, 6))
    column = {
        "u2": st.integers(-5, 70_000).map(float) | st.floats(allow_nan=True),
        "i2": st.integers(-40_000, 40_000).map(float),
        "u4": st.integers(-1, 2**32).map(float),
        "f4": floats,
    }
    vals = np.array(
        [[draw.draw(column[c]) for c in layout.columns] for _ in range(n_rows)], dtype=np.float64
    ).reshape(n_rows, layout.width)
    try:
        expected = np.column_stack(
            [layout.quantize_column(i, vals[:, i]) for i in range(layout.width)]
        ).reshape(n_rows, layout.width)
    except ValueError:
        with pytest.raises(ValueError, match="column"):
            layout.quantize(vals)
        return
    np.testing.assert_array_equal(layout.quantize(vals), expected)


# --- quantize, encode and the integer check against their previous definitions -------
#
# RecordLayout._check_integers gained a fast acceptance test, quantize slices its column
# groups, and encode packs with struct instead of filling a structured array. What
# follows is the previous implementation, verbatim but for names: the test below
# requires the same bytes, the same arrays bit for bit, or the same error message.


def _ref_check_integers(layout: RecordLayout, vals, names) -> None:
    plan = layout._plan
    if plan.all_f4:
        return
    ints = vals[:, plan.ints]
    if not (np.isfinite(ints).all() and (ints == np.rint(ints)).all()):
        bad = (~np.isfinite(ints) | (ints != np.rint(ints))).any(axis=0)
        what = "must hold finite integers"
    elif ints.shape[0]:
        bad = (ints.min(axis=0) < plan.low) | (ints.max(axis=0) > plan.high)
        what = None
    else:
        return
    if not bad.any():
        return
    j = int(np.flatnonzero(bad)[0])
    col = int(plan.ints[j])
    if what is None:
        what = f"must lie in [{int(plan.low[j])}, {int(plan.high[j])}]"
    name = col if names is None else names[col]
    raise ValueError(f"column {name} ({layout.columns[col]}) {what}")


def _ref_quantize(layout: RecordLayout, values):
    vals = layout._rows(values)
    _ref_check_integers(layout, vals, None)
    plan = layout._plan
    with np.errstate(over="ignore"):
        if plan.all_f4:
            return vals.astype(np.float32).astype(np.float64)
        out = vals.copy()
        if plan.f4.size:
            out[:, plan.f4] = vals[:, plan.f4].astype(np.float32).astype(np.float64)
    if plan.wrap.size:
        out[:, plan.wrap] = np.mod(vals[:, plan.wrap], 65536.0)
    return out


def _ref_encode(layout: RecordLayout, values) -> bytes:
    vals = layout._rows(values)
    _ref_check_integers(layout, vals, None)
    plan = layout._plan
    with np.errstate(over="ignore"):
        if plan.all_f4:
            return vals.astype(">f4").tobytes()
        rec = np.empty(vals.shape[0], dtype=layout.dtype)
        for i, kind in enumerate(layout.columns):
            col = vals[:, i]
            if kind != "f4":
                col = (np.mod(col, 65536.0) if layout._wraps(i) else col).astype(np.int64)
            rec[plan.names[i]] = col
    return rec.tobytes()


def _layout_outcome(fn, *args):
    try:
        out = fn(*args)
    except ValueError as err:
        return type(err), str(err)
    if isinstance(out, bytes):
        return out
    return out.dtype.str, out.shape, out.tobytes()


_F32_EDGE = 2.0**128 - 2.0**103  # from here on a float64 casts to float32 ±inf
_ODD = st.sampled_from(
    [
        np.nan,
        -np.nan,
        np.inf,
        -np.inf,
        -0.0,
        0.5,
        -1.0,
        65535.0,
        65536.0,
        -32769.0,
        2.0**32,
        2.0**53 + 2,
        1e300,
        _F32_EDGE,
        -_F32_EDGE,
        np.nextafter(_F32_EDGE, 0.0),
        -np.nextafter(_F32_EDGE, 0.0),
        float(np.finfo(np.float32).max),
        1e-45,
        float(np.frombuffer(b"\x7f\xf4\x00\x00\x00\x00\x12\x34", ">f8")[0]),  # sNaN
        float(np.frombuffer(b"\xff\xf8\x00\x00\xde\xad\xbe\xef", ">f8")[0]),  # qNaN payload
    ]
)
ORACLE_LAYOUTS = [
    *LAYOUTS,
    RecordLayout(("u2", "f4", "f4")),
    RecordLayout(("u4", "f4", "f4")),
    RecordLayout(("f4", "u2"), wrap=(False, True)),
    RecordLayout(
        ("u2", "u2", "f4", "f4", "f4", "f4"), wrap=(False, True, False, False, False, False)
    ),
]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(ORACLE_LAYOUTS), st.data())
def test_quantize_encode_and_checks_are_the_previous_ones(layout, draw):
    n_rows = draw.draw(st.integers(0, 8))
    column = {
        "u2": st.integers(0, 65535).map(float) | st.integers(-(2**40), 2**40).map(float),
        "i2": st.integers(-32768, 32767).map(float),
        "u4": st.integers(0, 2**32 - 1).map(float),
        "f4": st.floats(width=32).map(float) | st.floats(),
    }
    vals = np.array(
        [
            [
                draw.draw(_ODD if draw.draw(st.integers(0, 9)) == 0 else column[c])
                for c in layout.columns
            ]
            for _ in range(n_rows)
        ],
        dtype=np.float64,
    ).reshape(n_rows, layout.width)
    assert _layout_outcome(layout.quantize, vals) == _layout_outcome(_ref_quantize, layout, vals)
    assert _layout_outcome(layout.encode, vals) == _layout_outcome(_ref_encode, layout, vals)
    for col in range(layout.width):
        got = _layout_outcome(layout.quantize_column, col, vals[:, col])
        one = layout._column_layouts[col]
        want = _layout_outcome(
            lambda v, one=one, col=col: (
                _ref_check_integers(one, v.reshape(-1, 1), (col,)),
                _ref_quantize(one, v.reshape(-1, 1)).reshape(v.shape),
            )[1],
            vals[:, col],
        )
        assert got == want


def test_a_used_layout_still_pickles_and_copies():
    # Layouts travel with engines and schemas to other processes: what encode/decode
    # compile for themselves (structs) must not become part of the layout's state.
    import copy
    import pickle

    data = POSITION.encode([[3, 70000, 1.5, -2.0]])
    POSITION.decode(data)
    POSITION.quantize([[3, 1, 0.1, 0.2]])
    for other in (pickle.loads(pickle.dumps(POSITION)), copy.deepcopy(POSITION)):
        assert other == POSITION
        np.testing.assert_array_equal(other.decode(data), POSITION.decode(data))
