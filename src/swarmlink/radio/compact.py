"""Compact binary payloads for estimator traffic, carried inside one Buzz string.

A Buzz float costs 9 bytes and a float table 2 + 14 per entry (:mod:`.codec`), so a
flood record of an id, an epoch and four floats costs 64 bytes as a table: three of them
fill a 190-byte packet. Estimators therefore send their per-step values, flood records
and 2-hop chunks as fixed-width binary rows (big-endian, like Buzz) packed into the value
of one broadcast string message. The Buzz charge of such a message is exact:
``1 + (3 + len(topic)) + (3 + rows × itemsize)`` (:func:`codec.string_message_size`)
plus the stack's 2-byte length prefix.
On the wire the rows travel as the codec's binary string (``bytes``: the cost of a
string, but NUL bytes allowed, which a Buzz C string cannot hold); see
:mod:`swarmlink.radio.wire`.

Why this layout: ids and epochs fit 16 bits (robot ids < 65 536; epochs and stamps are
sent modulo 2^16 and unwrapped by the receiver against its own counter, exact while they
are less than 32 768 steps old — 55 min at 10 Hz); values are float32, the precision Buzz
floats have anyway (a Buzz float is float32 too). A swarm with larger ids (beyond Buzz's
16-bit robot ids, e.g. 100 000 robots) sends them as ``u4`` columns, 2 bytes more each.
A 2-D position record is 12 bytes instead of 2 × 9 + topic; a power-iteration record 20
instead of ~64.

What the simulator does with it: a message's values are passed through
:meth:`RecordLayout.quantize` — exactly what :meth:`RecordLayout.decode` of
:meth:`RecordLayout.encode` returns — so receivers compute with the bits a real radio
would deliver, and the stack charges :meth:`RecordLayout.message_size` bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.radio.codec import CorruptPacketError, string_message_size

__all__ = ["RecordLayout", "float32_layout", "unwrap_u16"]

_KINDS = {"u2": 2, "u4": 4, "i2": 2, "f4": 4}
#: The struct codes of the column kinds (big-endian, as the numpy codes).
_STRUCT_CODES = {"u2": "H", "u4": "I", "i2": "h", "f4": "f"}


@lru_cache(maxsize=512)
def _rows_struct(row_format: str, rows: int) -> struct.Struct:
    """The compiled struct of ``rows`` rows of ``row_format`` (struct codes of one row).

    A process sends and receives the same few layouts and row counts every step. Kept
    here, not on the layout: a Struct cannot be pickled, and layouts travel with
    engines and schemas to other processes.
    """
    return struct.Struct(">" + row_format * rows)


@dataclass(frozen=True)
class _LayoutPlan:
    f4: NDArray[np.intp]  #: float32 columns
    ints: NDArray[np.intp]  #: integer columns
    wrap: NDArray[np.intp]  #: u2 counters that wrap
    low: NDArray[np.float64]  #: per integer column: its range (±inf for counters)
    high: NDArray[np.float64]
    #: ``low``/``high`` with ±DBL_MAX for counters: x is a finite integer in range iff
    #: ``rint(fmin(fmax(x, fast_low), fast_high))`` is x (NaN and ±inf never are).
    fast_low: NDArray[np.float64]
    fast_high: NDArray[np.float64]
    #: The column groups as indices of a row (a slice where they are contiguous: a view
    #: instead of a fancy-indexed copy).
    f4_cols: slice | NDArray[np.intp]
    int_cols: slice | NDArray[np.intp]
    wrap_cols: slice | NDArray[np.intp]
    #: Integer columns that do not wrap, and counters (Python ints: encode's loops).
    plain_list: tuple[int, ...]
    wrap_list: tuple[int, ...]
    f4_list: tuple[int, ...]
    names: tuple[str, ...]
    all_f4: bool
    f4_bits: np.dtype  #: the rows' dtype with float32 columns read as raw u4 bits


def _columns(cols: list[int]) -> slice | NDArray[np.intp]:
    """``cols`` as a slice when they are consecutive, else as an index array."""
    if cols and cols == list(range(cols[0], cols[-1] + 1)):
        return slice(cols[0], cols[-1] + 1)
    return np.array(cols, dtype=np.intp)


#: Largest float64 (the fast range test's bound for counters, which take any integer).
_DBL_MAX = float(np.finfo(np.float64).max)
#: float64 magnitudes from which the cast to float32 gives ±inf (FLT_MAX + half an ulp,
#: a tie that rounds to even, up): ``struct`` refuses to pack them, numpy casts.
_F32_ROUNDS_TO_INF = 2.0**128 - 2.0**103


#: Ranges of the id columns; ``u2`` counters that wrap take any integer.
_BOUNDS = {"u2": (0, 65535), "u4": (0, 2**32 - 1), "i2": (-32768, 32767)}


@dataclass(frozen=True)
class RecordLayout:
    """Fixed-width binary rows: one numpy type code per column (``u2``, ``u4``, ``i2``, ``f4``).

    ``u2`` columns carry non-negative integers modulo 2^16 (ids must be < 2^16; counters
    wrap and are unwrapped by the receiver with :func:`unwrap_u16`), ``u4`` ids of swarms
    beyond Buzz's 16-bit robot ids (< 2^32), ``i2`` signed 16-bit integers (must fit),
    ``f4`` float32.
    """

    columns: tuple[str, ...]
    wrap: tuple[bool, ...] | None = None  # per u2 column: counter that wraps (else: id)

    def __post_init__(self) -> None:
        bad = [c for c in self.columns if c not in _KINDS]
        if bad or not self.columns:
            raise ValueError(f"columns must be a non-empty tuple of {sorted(_KINDS)}, got {bad}")
        if self.wrap is not None and len(self.wrap) != len(self.columns):
            raise ValueError("wrap must have one flag per column")

    @cached_property
    def width(self) -> int:
        """Columns per row."""
        return len(self.columns)

    @cached_property
    def itemsize(self) -> int:
        """Bytes per row."""
        return sum(_KINDS[c] for c in self.columns)

    @cached_property
    def dtype(self) -> np.dtype:
        """The rows' structured big-endian dtype (fields ``c0``, ``c1``, …)."""
        return np.dtype([(f"c{i}", ">" + c) for i, c in enumerate(self.columns)])

    @cached_property
    def _plan(self) -> _LayoutPlan:
        # Column groups, computed once per layout: quantize/encode/decode run per message
        # (hundreds of times a step), and per-column Python loops dominated their cost.
        kinds = self.columns
        ints = [i for i, c in enumerate(kinds) if c != "f4"]
        # Wrapping counters take any integer (mod 2^16); the other integers their range.
        bounds = [
            (-np.inf, np.inf) if kinds[i] == "u2" and self._wraps(i) else _BOUNDS[kinds[i]]
            for i in ints
        ]
        f4 = [i for i, c in enumerate(kinds) if c == "f4"]
        wrap = [i for i in ints if kinds[i] == "u2" and self._wraps(i)]
        return _LayoutPlan(
            f4=np.array(f4, dtype=np.intp),
            ints=np.array(ints, dtype=np.intp),
            wrap=np.array(wrap, np.intp),
            low=np.array([b[0] for b in bounds], dtype=np.float64),
            high=np.array([b[1] for b in bounds], dtype=np.float64),
            fast_low=np.array([max(b[0], -_DBL_MAX) for b in bounds], dtype=np.float64),
            fast_high=np.array([min(b[1], _DBL_MAX) for b in bounds], dtype=np.float64),
            f4_cols=_columns(f4),
            int_cols=_columns(ints),
            wrap_cols=_columns(wrap),
            plain_list=tuple(i for i in ints if i not in wrap),
            wrap_list=tuple(wrap),
            f4_list=tuple(f4),
            names=tuple(f"c{i}" for i in range(len(kinds))),
            all_f4=len(ints) == 0,
            f4_bits=np.dtype(
                [(f"c{i}", ">u4" if c == "f4" else ">" + c) for i, c in enumerate(kinds)]
            ),
        )

    def _wraps(self, col: int) -> bool:
        return bool(self.wrap[col]) if self.wrap is not None else False

    def _rows(self, values: ArrayLike) -> NDArray[np.float64]:
        """(R, width) float64 view or copy of ``values``; ValueError for another shape."""
        vals = np.asarray(values, dtype=np.float64)
        if vals.ndim == 1:
            vals = vals.reshape(1, -1) if vals.size else vals.reshape(0, self.width)
        if vals.ndim != 2 or vals.shape[1] != self.width:
            raise ValueError(f"values must be (R, {self.width}), got shape {vals.shape}")
        return vals

    def _check_integers(self, vals: NDArray[np.float64], names: tuple[int, ...] | None) -> None:
        """ValueError naming the first integer column of ``vals`` (R, width) that holds a
        non-integer or a non-finite value, else the first (not a wrapping counter) with
        a value outside its range. ``names``: the column numbers errors give (default:
        this layout's)."""
        plan = self._plan
        if plan.all_f4:
            return
        ints = vals[:, plan.int_cols]
        # Every value a finite integer in its range: three ufuncs over the rows (runs for
        # every message sent and every record quantized). fmax/fmin turn a NaN into a
        # bound, so its bits differ; what fails here (or -0.0, which can come back as
        # 0.0) is looked at below, column by column.
        fast = np.fmax(ints, plan.fast_low)
        np.fmin(fast, plan.fast_high, out=fast)
        np.rint(fast, out=fast)
        if fast.tobytes() == ints.tobytes():
            return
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
        raise ValueError(f"column {name} ({self.columns[col]}) {what}")

    def _quantize(self, vals: NDArray[np.float64], names: tuple[int, ...] | None = None):
        self._check_integers(vals, names)
        plan = self._plan
        with np.errstate(over="ignore"):
            if plan.all_f4:
                return vals.astype(np.float32).astype(np.float64)
            out = vals.copy()
            if plan.f4.size:
                cols = plan.f4_cols
                out[:, cols] = vals[:, cols].astype(np.float32).astype(np.float64)
        if plan.wrap.size:
            cols = plan.wrap_cols
            out[:, cols] = np.mod(vals[:, cols], 65536.0)
        return out

    def quantize(self, values: ArrayLike) -> NDArray[np.float64]:
        """(R, width) the values a receiver decodes: float32-rounded, counters mod 2^16.

        Raises ValueError for an id outside [0, 65 535] (``u4``: [0, 2^32 − 1]), a
        non-integer in an integer column, or a non-finite value in an integer column
        (NaN/inf floats pass as such).
        """
        return self._quantize(self._rows(values))

    @cached_property
    def _column_layouts(self) -> tuple[RecordLayout, ...]:
        return tuple(RecordLayout((c,), wrap=(self._wraps(i),)) for i, c in enumerate(self.columns))

    def quantize_column(self, col: int, values: ArrayLike) -> NDArray[np.float64]:
        """Column ``col`` of :meth:`quantize` for an array of that column's values (any
        shape; a contiguous array is much faster than a column of a row-major table)."""
        vals = np.asarray(values, dtype=np.float64)
        one = self._column_layouts[col]
        return one._quantize(vals.reshape(-1, 1), names=(col,)).reshape(vals.shape)

    def encode(self, values: ArrayLike) -> bytes:
        """Rows as big-endian bytes (``rows × itemsize``): :meth:`quantize`'s values (its
        errors), written without its rounded copy — float64 packed as float32 rounds as
        quantize's cast does (a C ``double`` → ``float`` conversion either way)."""
        vals = self._rows(values)
        self._check_integers(vals, None)
        plan = self._plan
        # A message holds a few dozen values: as Python numbers and one struct call,
        # not a structured array filled column by column.
        flat = vals.ravel().tolist()
        w = self.width
        for c in plan.plain_list:
            flat[c::w] = map(int, flat[c::w])
        for c in plan.wrap_list:
            flat[c::w] = [int(x % 65536.0) for x in flat[c::w]]  # as np.mod: floored
        packer = self._struct(vals.shape[0])
        try:
            return packer.pack(*flat)
        except OverflowError:
            # A float beyond float32's range, which the cast makes ±inf and struct
            # refuses: give it the infinity.
            for c in plan.f4_list:
                flat[c::w] = [
                    math.copysign(math.inf, x) if abs(x) >= _F32_ROUNDS_TO_INF else x
                    for x in flat[c::w]
                ]
            return packer.pack(*flat)

    def _struct(self, rows: int) -> struct.Struct:
        """The big-endian struct of ``rows`` rows of this layout."""
        return _rows_struct(self._struct_row, rows)

    @cached_property
    def _struct_row(self) -> str:
        return "".join(_STRUCT_CODES[c] for c in self.columns)

    def unpack(self, data: bytes) -> tuple[float, ...]:
        """The rows' values, row after row, as Python numbers (ints for the integer
        columns, floats for ``f4``); CorruptPacketError when the length is not whole rows.

        What :meth:`decode` holds, without an array: one ``struct`` call reads a
        packet's few rows, where numpy's per-column copies cost several µs per message.
        A float32 widens to the same float64 as numpy's cast (a C ``float`` →
        ``double`` conversion either way: NaN payloads kept, signalling NaNs quieted).
        """
        rows, extra = divmod(len(data), self.itemsize)
        if extra:
            raise CorruptPacketError(
                f"compact payload of {len(data)} bytes is not a whole number of "
                f"{self.itemsize}-byte rows"
            )
        return self._struct(rows).unpack(data)

    def decode(self, data: bytes) -> NDArray[np.float64]:
        """(R, width) float64 rows; CorruptPacketError when the length is not whole rows."""
        return np.array(self.unpack(data), dtype=np.float64).reshape(-1, self.width)

    def canonical(self, data: bytes) -> bool:
        """Whether ``encode(decode(data)) == data``: whole rows and no signalling NaN.

        Every integer pattern and every float32 other than a signalling NaN (which the
        float32 → float64 → float32 round trip quiets) re-encodes to its own bytes, so
        this is the re-encoding check without re-encoding (a test binds the two).
        """
        if len(data) % self.itemsize:
            return False
        plan = self._plan
        if not plan.f4.size or (b"\x7f" not in data and b"\xff" not in data):
            return True  # a float32 NaN starts with byte 0x7f or 0xff (big-endian)
        if plan.all_f4:
            bits = np.frombuffer(data, dtype=">u4")
        else:
            rec = np.frombuffer(data, dtype=plan.f4_bits)
            bits = np.concatenate([rec[plan.names[i]] for i in plan.f4])
        # Exponent all ones, mantissa non-zero, quiet bit clear: a signalling NaN.
        snan = ((bits & 0x7F800000) == 0x7F800000) & ((bits & 0x003FFFFF) != 0)
        return not bool(np.any(snan & ((bits & 0x00400000) == 0)))

    def message_size(self, topic: str | ArrayLike, n_rows: ArrayLike) -> NDArray[np.int64]:
        """Buzz bytes of a broadcast whose value is a string of ``n_rows`` rows."""
        rows = np.asarray(n_rows, dtype=np.int64)
        return string_message_size(topic, rows * self.itemsize)

    def rows_that_fit(self, topic_nbytes: int, free_bytes: int) -> int:
        """Most rows one message can carry in ``free_bytes`` (its 2-byte prefix included)."""
        fixed = int(self.message_size(topic_nbytes, 0)) + 2
        return max(0, (int(free_bytes) - fixed) // self.itemsize)


@lru_cache(maxsize=64)
def float32_layout(width: int) -> RecordLayout:
    """``width`` float32 columns (an estimator's per-step values); one shared instance
    per width (its dtype and plan are computed once)."""
    return RecordLayout(("f4",) * int(width))


def unwrap_u16(received: ArrayLike, reference: ArrayLike) -> NDArray[np.int64]:
    """Full counters from their values mod 2^16, assuming each is ≤ ``reference`` and
    less than 32 768 behind it (a receiver's own step counter is the reference)."""
    rec = np.asarray(received, dtype=np.int64)
    ref = np.asarray(reference, dtype=np.int64)
    behind = np.mod(ref - rec, 65536)
    behind = np.where(behind >= 32768, behind - 65536, behind)
    return ref - behind
