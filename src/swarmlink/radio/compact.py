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

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink.radio.codec import CorruptPacketError, string_message_size

__all__ = ["RecordLayout", "float32_layout", "unwrap_u16"]

_KINDS = {"u2": 2, "u4": 4, "i2": 2, "f4": 4}


@dataclass(frozen=True)
class _LayoutPlan:
    f4: NDArray[np.intp]  #: float32 columns
    ints: NDArray[np.intp]  #: integer columns
    wrap: NDArray[np.intp]  #: u2 counters that wrap
    ranged: NDArray[np.intp]  #: integer columns with a range check
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    names: tuple[str, ...]
    all_f4: bool
    f4_bits: np.dtype  #: the rows' dtype with float32 columns read as raw u4 bits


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
        f4 = np.array([i for i, c in enumerate(kinds) if c == "f4"], dtype=np.intp)
        ints = [i for i, c in enumerate(kinds) if c != "f4"]
        wrap = [i for i in ints if kinds[i] == "u2" and self._wraps(i)]
        ranged = [i for i in ints if i not in wrap]
        bounds = {"u2": (0, 65535), "u4": (0, 2**32 - 1), "i2": (-32768, 32767)}
        return _LayoutPlan(
            f4=f4,
            ints=np.array(ints, dtype=np.intp),
            wrap=np.array(wrap, dtype=np.intp),
            ranged=np.array(ranged, dtype=np.intp),
            low=np.array([bounds[kinds[i]][0] for i in ranged], dtype=np.float64),
            high=np.array([bounds[kinds[i]][1] for i in ranged], dtype=np.float64),
            names=tuple(f"c{i}" for i in range(len(kinds))),
            all_f4=len(ints) == 0,
            f4_bits=np.dtype(
                [(f"c{i}", ">u4" if c == "f4" else ">" + c) for i, c in enumerate(kinds)]
            ),
        )

    def _wraps(self, col: int) -> bool:
        return bool(self.wrap[col]) if self.wrap is not None else False

    def quantize(self, values: ArrayLike) -> NDArray[np.float64]:
        """(R, width) the values a receiver decodes: float32-rounded, counters mod 2^16.

        Raises ValueError for an id outside [0, 65 535] (``u4``: [0, 2^32 − 1]), a
        non-integer in an integer column, or a non-finite value in an integer column
        (NaN/inf floats pass as such). Column by column it is :meth:`quantize_column`
        (the test binds the two).
        """
        vals = np.asarray(values, dtype=np.float64)
        if vals.ndim == 1:
            vals = vals.reshape(1, -1) if vals.size else vals.reshape(0, self.width)
        if vals.ndim != 2 or vals.shape[1] != self.width:
            raise ValueError(f"values must be (R, {self.width}), got shape {vals.shape}")
        plan = self._plan
        if plan.all_f4:
            with np.errstate(over="ignore"):
                return vals.astype(np.float32).astype(np.float64)
        out = vals.copy()
        if plan.f4.size:
            with np.errstate(over="ignore"):
                out[:, plan.f4] = vals[:, plan.f4].astype(np.float32).astype(np.float64)
        ints = vals[:, plan.ints]
        if not (np.all(np.isfinite(ints)) and np.all(ints == np.rint(ints))):
            bad = ~np.isfinite(ints) | (ints != np.rint(ints))
            col = int(plan.ints[np.flatnonzero(bad.any(axis=0))[0]])
            raise ValueError(f"column {col} ({self.columns[col]}) must hold finite integers")
        if plan.wrap.size:
            out[:, plan.wrap] = np.mod(vals[:, plan.wrap], 65536.0)
        if plan.ranged.size and vals.shape[0]:
            ranged = vals[:, plan.ranged]
            outside = (ranged.min(axis=0) < plan.low) | (ranged.max(axis=0) > plan.high)
            if outside.any():
                j = int(np.flatnonzero(outside)[0])
                col, kind = int(plan.ranged[j]), self.columns[int(plan.ranged[j])]
                raise ValueError(
                    f"column {col} ({kind}) must lie in [{int(plan.low[j])}, {int(plan.high[j])}]"
                )
        return out

    def quantize_column(self, col: int, values: ArrayLike) -> NDArray[np.float64]:
        """Column ``col`` of :meth:`quantize` for an array of that column's values (any
        shape; a contiguous array is much faster than a column of a row-major table)."""
        kind = self.columns[col]
        vals = np.asarray(values, dtype=np.float64)
        if kind == "f4":
            with np.errstate(over="ignore"):
                return vals.astype(np.float32).astype(np.float64)
        if not np.all(np.isfinite(vals)) or np.any(vals != np.rint(vals)):
            raise ValueError(f"column {col} ({kind}) must hold finite integers")
        if kind == "u2" and self._wraps(col):
            return np.mod(vals, 65536.0)
        low, high = {"u2": (0, 65535), "u4": (0, 2**32 - 1), "i2": (-32768, 32767)}[kind]
        if vals.size and (vals.min() < low or vals.max() > high):
            raise ValueError(f"column {col} ({kind}) must lie in [{low}, {high}]")
        return vals.copy()

    def encode(self, values: ArrayLike) -> bytes:
        """Rows as big-endian bytes (``rows × itemsize``)."""
        vals = self.quantize(values)
        plan = self._plan
        if plan.all_f4:
            return vals.astype(">f4").tobytes()
        rec = np.empty(vals.shape[0], dtype=self.dtype)
        for i, kind in enumerate(self.columns):
            rec[plan.names[i]] = vals[:, i] if kind == "f4" else vals[:, i].astype(np.int64)
        return rec.tobytes()

    def decode(self, data: bytes) -> NDArray[np.float64]:
        """(R, width) float64 rows; CorruptPacketError when the length is not whole rows."""
        if len(data) % self.itemsize:
            raise CorruptPacketError(
                f"compact payload of {len(data)} bytes is not a whole number of "
                f"{self.itemsize}-byte rows"
            )
        plan = self._plan
        if plan.all_f4:
            return np.frombuffer(data, dtype=">f4").astype(np.float64).reshape(-1, self.width)
        rec = np.frombuffer(data, dtype=self.dtype)
        out = np.empty((rec.shape[0], self.width))
        for i, name in enumerate(plan.names):
            out[:, i] = rec[name]
        return out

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
