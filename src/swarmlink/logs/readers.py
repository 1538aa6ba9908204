"""Readers for the field study's logs and for the simulator's run directories.

Three sources, one set of tidy :mod:`pandas` tables:

* **MessagePassing CSV logs** (SPEC §9): per robot ``<lat>-<lon>-{alg,rob,lej,tel}-<id>.csv``
  (start latitude/longitude with ``%f``; a negative longitude gives a double minus).
  :func:`load_field_logs` discovers every robot of a directory and returns
  :class:`FieldLogs`.
* **ROSBuzz logs** ``logger_<id>_<n>.log`` (one line per loop step):
  :func:`read_rosbuzz_log` / :func:`load_rosbuzz_dir` return :class:`RosbuzzLog`.
* **Run directories** written by ``swarmlink run`` (layout in
  :mod:`swarmlink.logs.rundir`): :func:`load_run` returns :class:`RunData` with the
  Parquet tables, ``summary.json``, the scenario and both kinds of logs. :func:`load`
  accepts either a run directory or a plain directory of field logs.

Bad input is reported, never guessed at. Every problem raises a :class:`LogWarning`
(``warnings.warn``) whose message starts with ``<file>:<line>:`` and whose ``path`` and
``line`` attributes name the place; the offending line is skipped and everything else is
still read. Problems handled: a truncated last line (a line without its newline is kept
only when its last field is a complete ``%f`` float), garbage lines (wrong field count, a
non-integer id or counter, a non-numeric, non-finite or out-of-range value, a line for
another robot, non-ASCII or NUL bytes, a line longer than :data:`MAX_LINE_BYTES`),
missing, empty, unreadable and non-regular files (a folder named like a log), a counter
that jumps, goes backwards or repeats (a duplicated line), robots whose counters started
at different moments (one warning per robot that started after the earliest one), and
ids that name no robot of the folder. A folder with nothing to analyse, an unreadable or
corrupt ``truth.parquet``: :class:`~swarmlink.errors.LogError` (one line).

Limits. Memory and time stay proportional to the size of the input, whatever the values
in it (a counter of 10¹² must not become an array of 10¹² entries):

* a line is at most :data:`MAX_LINE_BYTES` long (longer ones are skipped unread);
* ids are at most :data:`MAX_ROBOT_ID` (32-bit, as in Buzz/ROSBuzz); counters and
  ``alg`` values are whole numbers at most :data:`MAX_COUNTER` (Buzz counts in 32-bit
  floats, exact up to 2²⁴: 19 days at 10 Hz);
* a robot's counters must lie within :data:`COUNTER_SLACK` iterations of what its files
  can cover: from its ``tel`` start (the median of ``counter − line + 1``; 0 without
  ``tel``) to that plus the line count of its longest file. A robot's iteration span —
  the size of every per-iteration table of :mod:`swarmlink.analysis.metrics` — is thus
  at most its longest file's line count + 2 × ``COUNTER_SLACK``;
* ``tel`` counters must increase line by line: the longest increasing run of lines is
  kept, a repeated counter (a duplicated line) or one out of order is a bad line, and so
  is a jump ahead at the very last line (nothing after it confirms it). ``lej`` line *n*
  is mapped through the first valid ``tel`` line, so a line lost or duplicated later in
  ``tel`` does not shift it; ``lej`` and ``tel`` line counts that differ by more than
  the one line ``tel`` may be ahead are reported;
* ``rob`` counters (the receiver's own) never decrease: the longest non-decreasing run
  is kept; a counter outside the iterations its ``tel`` and ``lej`` logs cover (plus
  one) is a bad line — a corrupted late counter would otherwise stretch the robot's
  iterations and count every one in between as lacking in Table I; an exact repeat of
  a ``rob`` line (same sender, counter and neighbour list) is a duplicate and skipped
  (Table I only asks whether a message arrived; a second packet of one sender in one
  iteration with the same list cannot be told from a duplicate);
* ``alg`` values (the origin's counter) must lie in the origin's counter range;
* an id (``alg`` origin, ``rob`` sender or listed neighbour, ``lej`` neighbour) of a
  robot without log files must appear in at least :data:`MIN_UNLOGGED_REFERENCES`
  lines to count as a robot of the experiment (whose logs were lost); otherwise it is a
  corrupted id and its lines are bad lines — a stray id would add a never-heard
  neighbour to Table I;
* distances are at most :data:`MAX_DISTANCE_M`, angles at most 2π in magnitude.

Iterations. The robot's counter is its clock (SPEC §9): ``tel`` line *n* is written at
the iteration whose counter (before its increment) it logs, and ``rob`` lines carry the
same counter. ``lej`` lines carry none: the script writes exactly one per iteration, so
``lej`` line *n* belongs to the iteration of ``tel`` line *n*. ``alg`` lines carry no
counter either; they are placed by :func:`place_alg_lines` (see there): every neighbour
packet holds its sender's own ``floatcounter`` — the only message of its own origin in it,
since a robot never relays its own value — together with its ``secondhop`` message, which
``rob`` logs with the receiver's counter. So the ``alg`` stream is cut into packets: for
each ``rob`` line (counter *c*, sender *j*) the ``alg`` lines up to and including the next
line of origin *j* were written at iteration *c*, and that line is the *direct* message.
This is exact when nothing waits in the senders' FIFOs (check ``radio.parquet``
``queue_length``); after a bad line in either file the cut is re-synchronised on the
direct message's value.

Common clock. Counters are not synchronised. ``FieldLogs.start_step`` gives, per robot,
the step of a common clock at which its counter was 0, so the robot's counter *c* happened
at step ``start_step + c``. In a run directory it is the ``truth.parquet`` step (found by
aligning the ``tel`` positions on the true ones, :func:`align_tel_to_truth`); for field
logs alone it is estimated from the direct ``alg`` messages (a direct value *v* received
at counter *c* from *j* gives ``start_r − start_j = v − c`` with one step of latency;
median per pair, least squares over pairs, earliest robot at 0).
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tomllib
import warnings
from array import array
from bisect import bisect_left, bisect_right
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from swarmlink.errors import LogError, SwarmlinkWarning

__all__ = [
    "FIELD_KINDS",
    "FieldLogs",
    "LogWarning",
    "RosbuzzLog",
    "RunData",
    "align_tel_to_truth",
    "discover_field_logs",
    "estimate_start_steps",
    "is_run_dir",
    "load",
    "load_field_logs",
    "load_rosbuzz_dir",
    "load_run",
    "parse_field_log_name",
    "place_alg_lines",
    "read_alg",
    "read_lej",
    "read_rob",
    "read_rosbuzz_log",
    "read_tel",
]

FIELD_KINDS = ("alg", "rob", "lej", "tel")

#: Bad lines reported one by one per file; the rest are counted in one last warning.
MAX_LINE_WARNINGS = 10
#: Longest line read, in bytes without its line end (1 MiB: ~30 000 neighbour-table
#: entries). A longer line is a bad line, skipped without being held in memory.
MAX_LINE_BYTES = 1 << 20
#: Largest robot id: ids are 32-bit integers in Buzz and ROSBuzz.
MAX_ROBOT_ID = 2**31 - 1
#: Largest counter (and ``alg`` value): Buzz counts in 32-bit floats, exact up to 2**24.
MAX_COUNTER = 2**24
#: Iterations a robot's counters may reach beyond what its files can cover (100 s at
#: 10 Hz: lines lost at the start, files flushed at different moments).
COUNTER_SLACK = 1000
#: Lines that must name an id without log files for it to count as a robot.
MIN_UNLOGGED_REFERENCES = 10

#: RMS gap (m) between a robot's tel positions and its true ones, at the best alignment,
#: above which the two are reported as possibly from different runs (a run's own logs
#: are within GPS float precision, ~0.1 m, unless it adds large position noise).
MAX_ALIGN_GAP_M = 25.0


def max_unlogged_robots(logged: int) -> int:
    """Most robots without log files counted as robots of the experiment (lost logs)."""
    return max(logged, 8)


#: Largest distance in a neighbour table or ROSBuzz log (half the Earth's circumference).
MAX_DISTANCE_M = 2.1e7
_MAX_ANGLE = 2 * np.pi + 1e-3
_MAX_INT64 = 2**63 - 1
_MAX_NUMBER_CHARS = 64

_NUM = r"[-+]?\d+(?:\.\d*)?"
_FIELD_NAME = re.compile(
    rf"^(?P<lat>{_NUM})-(?P<lon>{_NUM})-(?P<kind>alg|rob|lej|tel)-(?P<id>\d+)\.csv$"
)
_LOOKS_FIELD = re.compile(r"-(alg|rob|lej|tel)-[^-]*\.csv$")
_ROSBUZZ_NAME = re.compile(r"^logger_(?P<id>\d+)_(?P<n>\d+)\.log$")
_INT = re.compile(r"^\d+$")
_SIGNED_INT = re.compile(r"^-?\d+$")
_FLOAT = re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")


class LogWarning(SwarmlinkWarning):
    """A problem in a log file: ``path`` and ``line`` (1-based, or None) say where."""

    def __init__(self, message: str, path: Path | str | None = None, line: int | None = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)
        self.line = line


def _warn(message: str, path: Path | str | None = None, line: int | None = None) -> None:
    where = "" if path is None else (f"{path}:{line}: " if line is not None else f"{path}: ")
    warnings.warn(LogWarning(where + message, path, line), stacklevel=3)


class _BadLine(ValueError):
    pass


class _Issues:
    """Reports a file's bad lines: the first few one by one, then a count.

    Also remembers the file's physical line count (``lines``, bad lines included) and
    whether it could be read at all (``readable``).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.count = 0
        self.lines = 0
        self.readable = True
        self.closed = False

    def bad(self, line: int, reason, *args) -> None:
        """Report a bad line; ``reason``: the text, or a function of ``args`` giving it
        (only called for the lines shown)."""
        self.count += 1
        if self.count <= MAX_LINE_WARNINGS:
            _warn(reason(*args) if callable(reason) else reason, self.path, line)

    def unreadable(self, exc: OSError | str) -> None:
        self.readable = False
        reason = exc if isinstance(exc, str) else (exc.strerror or str(exc))
        _warn(f"cannot read the file ({reason}); ignored", self.path)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.count > MAX_LINE_WARNINGS:
            _warn(f"{self.count - MAX_LINE_WARNINGS} more bad lines not shown", self.path)


def _regular_file(path: Path) -> str | None:
    """Why ``path`` cannot be read as a log (None: a regular file, symlinks followed)."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:  # missing, a dangling symlink, a symlink loop, no permission
        return exc.strerror or str(exc)
    if stat.S_ISDIR(mode):
        return "a folder, not a file"
    if not stat.S_ISREG(mode):
        return "not a regular file (a device, FIFO or socket)"
    return None


def _lines(path: Path, issues: _Issues, complete_tail: re.Pattern[str] | None):
    """(line number, text) of a file's lines; a last line without newline is truncated.

    The unterminated last line is kept only when ``complete_tail`` matches its last
    field (e.g. a ``%f`` float with all six decimals): otherwise the write may have been
    cut, and a cut number still parses — it is dropped with a warning. The file is read
    line by line and a line longer than :data:`MAX_LINE_BYTES` is skipped unread, so
    memory stays bounded by the valid lines. An unreadable or non-regular file gives
    no lines (``issues.readable`` is False, with a warning). A generator: lines are
    parsed as they are read, so a file of bad lines costs no memory; ``issues.lines``
    is the line count once it is exhausted.
    """
    path = Path(path)
    reason = _regular_file(path)
    if reason is not None:
        issues.unreadable(reason)
        return
    limit = MAX_LINE_BYTES + 2  # room for the CR LF of a line of the maximum length
    try:
        handle = open(path, "rb")
    except OSError as exc:
        issues.unreadable(exc)
        return
    with handle:
        number = 0
        while True:
            try:
                chunk = handle.readline(limit)
            except OSError as exc:
                _warn(f"read error after line {number} ({exc.strerror or exc}); rest ignored", path)
                break
            if not chunk:
                break
            number += 1
            terminated = chunk.endswith(b"\n")
            if not terminated and len(chunk) == limit:
                # Longer than the limit: skip the rest of the line without keeping it.
                while True:
                    rest = handle.readline(limit)
                    if not rest or rest.endswith(b"\n"):
                        break
                issues.bad(number, f"line longer than {MAX_LINE_BYTES} bytes; skipped")
                continue
            if terminated:
                chunk = chunk[:-1]
            if chunk.endswith(b"\r"):
                chunk = chunk[:-1]
            if len(chunk) > MAX_LINE_BYTES:
                issues.bad(number, f"line longer than {MAX_LINE_BYTES} bytes; skipped")
                continue
            try:
                text = chunk.decode("ascii")
            except UnicodeDecodeError:
                issues.bad(number, "non-ASCII bytes (corrupted line)")
                continue
            if "\x00" in text:
                issues.bad(number, "NUL bytes (corrupted line)")
                continue
            if not terminated:
                tail = text.rsplit(",", 1)[-1]
                if complete_tail is None or not complete_tail.match(tail):
                    issues.bad(number, "last line has no newline: truncated write, ignored")
                    continue
            issues.lines = number
            yield number, text
        issues.lines = number


def _int(text: str, what: str, limit: int = MAX_ROBOT_ID) -> int:
    if not _INT.match(text):
        raise _BadLine(f"{what} {_show(text)} is not a non-negative integer")
    if len(text) > 20 or int(text) > limit:
        raise _BadLine(f"{what} {_show(text)} is out of range (at most {limit})")
    return int(text)


def _signed_int64(text: str, what: str) -> int:
    if not _SIGNED_INT.match(text):
        raise _BadLine(f"{what} {_show(text)} is not an integer")
    if len(text) > 21 or abs(int(text)) > _MAX_INT64:
        raise _BadLine(f"{what} {_show(text)} is out of range (64-bit)")
    return int(text)


def _show(text: str) -> str:
    """A field for a message: quoted, long ones shortened."""
    return repr(text) if len(text) <= 40 else repr(text[:30] + "…") + f" ({len(text)} chars)"


def _float(text: str, what: str, lo: float = -np.inf, hi: float = np.inf) -> float:
    if len(text) > _MAX_NUMBER_CHARS or not _FLOAT.match(text):
        raise _BadLine(f"{what} {_show(text)} is not a number")
    value = float(text)
    if not np.isfinite(value):
        raise _BadLine(f"{what} {_show(text)} is not finite")
    if not lo <= value <= hi:
        raise _BadLine(f"{what} {_show(text)} is out of range ({lo:g} to {hi:g})")
    return value


def _counter(text: str, what: str = "counter") -> int:
    value = _float(text, what)
    if value < 0 or not value.is_integer():
        raise _BadLine(f"{what} {_show(text)} is not a non-negative whole number")
    if value > MAX_COUNTER:
        raise _BadLine(
            f"{what} {_show(text)} is out of range (Buzz counts in 32-bit floats: at most "
            f"{MAX_COUNTER})"
        )
    return int(value)


def _own_id(text: str, robot: int | None) -> int:
    rid = _int(text, "robot id")
    if robot is not None and rid != robot:
        raise _BadLine(f"line is for robot {rid}, file is robot {robot}'s")
    return rid


_TAIL_F6 = re.compile(r"^-?\d+\.\d{6}$")
_TAIL_F7 = re.compile(r"^-?\d+\.\d{7}$")


# -- the four MessagePassing CSV formats -----------------------------------------------


def _parse_tel(fields: list[str], robot: int | None):
    if len(fields) != 4:
        raise _BadLine(f"tel line needs 4 fields (id,counter,lat,lon), has {len(fields)}")
    rid = _own_id(fields[0], robot)
    counter = _counter(fields[1])
    lat = _float(fields[2], "latitude")
    lon = _float(fields[3], "longitude")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise _BadLine(f"position ({lat:g}, {lon:g}) is not a latitude/longitude")
    return rid, counter, lat, lon


def _parse_alg(fields: list[str], robot: int | None):
    if len(fields) != 3:
        raise _BadLine(f"alg line needs 3 fields (id,origin,value), has {len(fields)}")
    rid = _own_id(fields[0], robot)
    origin = _int(fields[1], "origin id")
    if origin == rid:
        raise _BadLine("origin is the receiver itself (robots do not log their own value)")
    return rid, origin, float(_counter(fields[2], "value (the origin's counter)"))


def _parse_rob(fields: list[str], robot: int | None):
    # id,k,counter, then the secondhop string ",<,rid>*": two empty fields, then ids.
    if len(fields) < 5 or fields[3] != "" or fields[4] != "":
        raise _BadLine("rob line must be id,sender,counter,,[,<neighbour id>...]")
    rid = _own_id(fields[0], robot)
    sender = _int(fields[1], "sender id")
    if sender == rid:
        raise _BadLine("sender is the receiver itself")
    counter = _counter(fields[2])
    listed = tuple(_int(f, "neighbour id in the secondhop list") for f in fields[5:])
    if len(set(listed)) != len(listed):
        raise _BadLine("secondhop list repeats an id")
    return rid, sender, counter, listed


def _parse_lej(fields: list[str], robot: int | None):
    if len(fields) < 2 or fields[0] != "neighof":
        raise _BadLine("lej line must start with neighof,<id>")
    rid = _own_id(fields[1], robot)
    rest = fields[2:]
    if len(rest) % 3:
        raise _BadLine(f"lej entries come in threes (id,distance,azimuth); {len(rest)} fields")
    entries = []
    for k in range(0, len(rest), 3):
        nid = _int(rest[k], "neighbour id")
        dist = _float(rest[k + 1], "distance")
        if dist < 0:
            raise _BadLine(f"distance {dist:g} is negative")
        if dist > MAX_DISTANCE_M:
            raise _BadLine(f"distance {dist:g} m is farther than anywhere on Earth")
        entries.append((nid, dist, _float(rest[k + 2], "azimuth", -_MAX_ANGLE, _MAX_ANGLE)))
    if len({e[0] for e in entries}) != len(entries):
        raise _BadLine("neighbour table lists an id twice")
    return rid, entries


_PARSERS = {"tel": _parse_tel, "alg": _parse_alg, "rob": _parse_rob, "lej": _parse_lej}

# Fast paths for the two most numerous kinds, as the field scripts write them; a line
# they do not accept goes through the full parser (which says what is wrong).
_ALG_FAST = re.compile(r"^(\d{1,10}),(\d{1,10}),(\d{1,8})\.0*$")
_TEL_FAST = re.compile(r"^(\d{1,10}),(\d{1,8})\.0*,(-?\d{1,2}\.\d{1,12}),(-?\d{1,3}\.\d{1,12})$")


def _fast_alg(m: re.Match, robot: int | None):
    rid, origin, value = int(m[1]), int(m[2]), int(m[3])
    if (robot is None or rid == robot) and origin != rid and origin <= MAX_ROBOT_ID:
        if rid <= MAX_ROBOT_ID and value <= MAX_COUNTER:
            return rid, origin, float(value)
    return None


def _fast_tel(m: re.Match, robot: int | None):
    rid, counter, lat, lon = int(m[1]), int(m[2]), float(m[3]), float(m[4])
    if (robot is None or rid == robot) and rid <= MAX_ROBOT_ID and counter <= MAX_COUNTER:
        if -90 <= lat <= 90 and -180 <= lon <= 180:
            return rid, counter, lat, lon
    return None


_ROB_FAST = re.compile(r"^(\d{1,10}),(\d{1,10}),(\d{1,8})\.0*,,((?:,\d{1,10})*)$")


def _fast_rob(m: re.Match, robot: int | None):
    rid, sender, counter = int(m[1]), int(m[2]), int(m[3])
    listed = tuple(int(x) for x in m[4][1:].split(",")) if m[4] else ()
    if (robot is None or rid == robot) and sender != rid and counter <= MAX_COUNTER:
        if max((rid, sender, *listed)) <= MAX_ROBOT_ID and len(set(listed)) == len(listed):
            return rid, sender, counter, listed
    return None


_FAST = {
    "alg": (_ALG_FAST, _fast_alg),
    "tel": (_TEL_FAST, _fast_tel),
    "rob": (_ROB_FAST, _fast_rob),
}


#: Columns each kind's valid lines are read into (``array`` typecodes; ``listed`` and
#: the ``lej`` entries are special). Compact: 8 bytes a number, not a Python object.
_COLUMNS = {
    "tel": {"line": "q", "robot": "q", "counter": "q", "lat": "d", "lon": "d"},
    "alg": {"line": "q", "robot": "q", "origin": "q", "value": "d"},
    "rob": {"line": "q", "robot": "q", "sender": "q", "counter": "q"},
    "lej": {"line": "q", "robot": "q", "n_entries": "q"},
}
_LEJ_ENTRY_COLUMNS = {"line": "q", "neighbor": "q", "distance_m": "d", "azimuth_rad": "d"}


class _Cols(dict):
    """One file's valid lines as numpy columns (``rob``: ``listed``, a list of tuples;
    ``lej``: ``entries``, a :class:`_Cols` of the table entries with their ``line``)."""

    def __len__(self) -> int:
        return len(self["line"])

    def take(self, keep: np.ndarray) -> _Cols:
        """The rows where the bool mask ``keep`` is True."""
        keep = np.asarray(keep, dtype=bool)
        if keep.all():
            return self
        out = _Cols()
        for name, col in self.items():
            if name == "entries":
                out[name] = col.take(np.isin(col["line"], self["line"][keep]))
            elif isinstance(col, list):
                out[name] = [x for x, k in zip(col, keep, strict=True) if k]
            else:
                out[name] = col[keep]
        return out


def _read_kind(kind: str, path: Path, robot: int | None) -> tuple[_Cols, _Issues]:
    """Valid lines of one field CSV file, as columns, and its (still open) issue reporter.

    An empty file gives a warning; the caller closes ``issues`` once every check of the
    file's lines is done (the count of unreported bad lines comes last).
    """
    path = Path(path)
    issues = _Issues(path)
    if robot is None:
        parsed = parse_field_log_name(path.name)
        robot = None if parsed is None else parsed[3]
    arrays = {name: array(code) for name, code in _COLUMNS[kind].items()}
    names = list(arrays)[1:]  # every column but the line number, in parse order
    listed: list[tuple[int, ...]] = []
    entries = {name: array(code) for name, code in _LEJ_ENTRY_COLUMNS.items()}
    parse = _PARSERS[kind]
    fast, convert = _FAST.get(kind, (None, None))
    for number, text in _lines(path, issues, _TAIL_F6):
        row = None
        if fast is not None and (m := fast.match(text)) is not None:
            row = convert(m, robot)
        if row is None:
            try:
                row = parse(text.split(","), robot)
            except _BadLine as exc:
                issues.bad(number, str(exc))
                continue
        arrays["line"].append(number)
        if kind == "rob":
            listed.append(row[3])
            row = row[:3]
        elif kind == "lej":
            for nid, dist, azi in row[1]:
                entries["line"].append(number)
                entries["neighbor"].append(nid)
                entries["distance_m"].append(dist)
                entries["azimuth_rad"].append(azi)
            row = (row[0], len(row[1]))
        for name, value in zip(names, row, strict=True):
            arrays[name].append(value)
    if issues.readable and issues.lines == 0:
        _warn("empty file (the robot never entered the experiment state?)", path)
    cols = _Cols(_numpy(arrays))
    if kind == "rob":
        cols["listed"] = listed
    if kind == "lej":
        cols["entries"] = _Cols(_numpy(entries))
    return cols, issues


def _numpy(arrays: dict[str, array]) -> dict[str, np.ndarray]:
    return {
        name: np.frombuffer(arr, dtype=np.int64 if arr.typecode == "q" else np.float64)
        for name, arr in arrays.items()
    }


def _read_closed(kind: str, path: Path | str, robot: int | None) -> _Cols:
    cols, issues = _read_kind(kind, Path(path), robot)
    issues.close()
    return cols


def _tel_frame(c: _Cols) -> pd.DataFrame:
    return pd.DataFrame({k: c[k] for k in ("robot", "counter", "lat", "lon", "line")})


def _alg_frame(c: _Cols) -> pd.DataFrame:
    return pd.DataFrame({k: c[k] for k in ("robot", "origin", "value", "line")})


def _rob_frame(c: _Cols) -> pd.DataFrame:
    neighbors = np.empty(len(c), dtype=object)
    for k, ids in enumerate(c["listed"]):
        neighbors[k] = ids
    return pd.DataFrame(
        {
            "robot": c["robot"],
            "sender": c["sender"],
            "counter": c["counter"],
            "neighbors": pd.Series(neighbors, dtype=object),
            "n_listed": np.fromiter((len(x) for x in c["listed"]), np.int64, len(c)),
            "line": c["line"],
        }
    )


def _lej_frames(c: _Cols) -> tuple[pd.DataFrame, pd.DataFrame]:
    e = c["entries"]
    robot = c["robot"][0] if len(c) else 0
    ent = pd.DataFrame(
        {
            "robot": np.full(len(e), robot, dtype=np.int64),
            "line": e["line"],
            "neighbor": e["neighbor"],
            "distance_m": e["distance_m"],
            "azimuth_rad": e["azimuth_rad"],
        }
    )
    if len(c) and np.any(c["robot"] != robot):  # a file read without its robot id
        ent["robot"] = pd.Series(c["robot"], index=c["line"]).reindex(e["line"]).to_numpy()
    lines = pd.DataFrame({k: c[k] for k in ("robot", "line", "n_entries")})
    return ent, lines


def read_tel(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``tel`` log → columns ``robot, counter, lat, lon, line`` (counter before increment).

    One file alone: the checks that need the robot's other files (counter range, order,
    duplicates) are made by :func:`load_field_logs`.
    """
    return _tel_frame(_read_closed("tel", path, robot))


def read_alg(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``alg`` log → ``robot, origin, value, line``: receiver, originator, its counter."""
    return _alg_frame(_read_closed("alg", path, robot))


def read_rob(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``rob`` log → ``robot, sender, counter, neighbors, n_listed, line``.

    ``counter`` is the receiver's own counter; ``neighbors`` the tuple of ids in the
    sender's ``secondhop`` list (its neighbour table), ``n_listed`` its length.
    """
    return _rob_frame(_read_closed("rob", path, robot))


def read_lej(path: Path | str, robot: int | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``lej`` log → (entries, lines).

    ``entries``: one row per neighbour-table entry, ``robot, line, neighbor, distance_m,
    azimuth_rad``. ``lines``: one row per valid line, ``robot, line, n_entries`` (lines
    with an empty table appear here only).
    """
    return _lej_frames(_read_closed("lej", path, robot))


# -- discovery -------------------------------------------------------------------------


def _parse_name(name: str) -> tuple[tuple[float, float, str, int] | None, str | None]:
    """(parsed name or None, why a name of the right shape is still refused)."""
    match = _FIELD_NAME.match(name)
    if match is None:
        return None, None
    if len(match["id"]) > 10 or int(match["id"]) > MAX_ROBOT_ID:
        return None, f"robot id {_show(match['id'])} is out of range (at most {MAX_ROBOT_ID})"
    lat, lon = float(match["lat"]), float(match["lon"])
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        return None, f"start position ({lat:g}, {lon:g}) is not a latitude/longitude"
    return (lat, lon, match["kind"], int(match["id"])), None


def parse_field_log_name(name: str) -> tuple[float, float, str, int] | None:
    """``(start_lat, start_lon, kind, robot)`` of a field log file name, or None.

    ``29.067806--13.662908-alg-24.csv`` → ``(29.067806, -13.662908, "alg", 24)``. None
    also for a robot id above :data:`MAX_ROBOT_ID` or a start position that is not a
    latitude/longitude.
    """
    return _parse_name(name)[0]


def _list_dir(directory: Path) -> list[str]:
    """Sorted entry names of a folder (LogError when it cannot be listed)."""
    try:
        with os.scandir(directory) as entries:
            return sorted(e.name for e in entries)
    except OSError as exc:
        raise LogError(f"{directory}: cannot list the folder ({exc.strerror or exc})") from None


def discover_field_logs(directory: Path | str) -> pd.DataFrame:
    """Field log files of a directory: ``robot, kind, path, start_lat, start_lon, prefix``.

    A robot whose files carry several ``<lat>-<lon>`` prefixes (several starts in one
    folder) keeps the prefix with the most bytes; the others are reported and ignored. A
    missing kind is reported (one warning per robot and kind). A name with an
    out-of-range id or position, and anything that is not a readable regular file (a
    folder named like a log, a dangling symlink or a symlink loop) are reported and
    ignored.
    """
    directory = Path(directory)
    rows = []
    for name in _list_dir(directory):
        if not name.endswith(".csv"):
            continue
        path = directory / name
        parsed, refused = _parse_name(name)
        if parsed is None:
            if refused is not None:
                _warn(f"{refused}; ignored", path)
            elif _LOOKS_FIELD.search(name):
                _warn("not a <lat>-<lon>-<kind>-<id>.csv field log name; ignored", path)
            continue
        problem = _regular_file(path)
        if problem is not None:
            _warn(f"{problem}; ignored", path)
            continue
        lat, lon, kind, rid = parsed
        prefix = name[: -len(f"-{kind}-{rid}.csv")]
        try:
            size = path.stat().st_size
        except OSError:
            size = 0
        rows.append((rid, kind, path, lat, lon, prefix, size))
    table = pd.DataFrame(
        rows, columns=["robot", "kind", "path", "start_lat", "start_lon", "prefix", "bytes"]
    )
    keep = []
    for rid, group in table.groupby("robot", sort=True):
        sizes = group.groupby("prefix")["bytes"].sum()
        best = sizes.index[np.argmax(sizes.to_numpy())] if sizes.size > 1 else sizes.index[0]
        for _, row in group[group["prefix"] != best].iterrows():
            _warn(f"robot {rid} also has logs named {best}-…; this start is ignored", row.path)
        chosen = group[group["prefix"] == best]
        keep.append(chosen)
        for kind in FIELD_KINDS:
            if kind not in set(chosen["kind"]):
                _warn(
                    f"missing: robot {rid} has no {kind} log ({best}-{kind}-{rid}.csv)",
                    directory / f"{best}-{kind}-{rid}.csv",
                )
    if not keep:
        return table.drop(columns="bytes").iloc[0:0]
    out = pd.concat(keep, ignore_index=True).drop(columns="bytes")
    return out.sort_values(["robot", "kind"], ignore_index=True)


# -- alg placement and the common clock ------------------------------------------------


def place_alg_lines(
    alg_origin: np.ndarray,
    alg_value: np.ndarray,
    alg_line: np.ndarray,
    rob_sender: np.ndarray,
    rob_counter: np.ndarray,
    rob_line: np.ndarray,
    window: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Iteration of each ``alg`` line of one receiver, from its ``rob`` lines.

    Walks the ``rob`` lines in order; for ``rob`` line (counter *c*, sender *j*) the
    ``alg`` lines from the current position up to and including the next line of origin
    *j* (at most ``window`` lines ahead) get iteration *c*, and that line is marked
    direct. After a bad line in either file (a gap in the line numbers) or a counter that
    goes backwards, the direct line is chosen on its value instead: the first line of
    origin *j* whose ``value − c`` equals the median of that origin's earlier direct
    messages (within one step, if none is exact). A ``rob`` line with no matching ``alg``
    line is skipped.

    Returns:
        (iteration, direct, skipped): (A,) float iteration (NaN: not placed), (A,) bool,
        and the number of ``rob`` lines without an ``alg`` counterpart.
    """
    n = alg_origin.size
    iteration = np.full(n, np.nan)
    direct = np.zeros(n, dtype=bool)
    alg_gap = np.zeros(n + 1, dtype=bool)
    if n:
        alg_gap[0] = alg_line[0] > 1
        alg_gap[1:n] = np.diff(alg_line) > 1
    gap_cum = np.concatenate([[0], np.cumsum(alg_gap)])
    positions = {int(o): np.flatnonzero(alg_origin == o) for o in np.unique(alg_origin)}
    history: dict[int, list[float]] = {}
    pointer = 0
    resync = False
    skipped = 0
    for k in range(rob_sender.size):
        c, j = int(rob_counter[k]), int(rob_sender[k])
        if k and (rob_line[k] - rob_line[k - 1] > 1 or rob_counter[k] < rob_counter[k - 1]):
            resync = True
        cand = positions.get(j)
        if cand is None:
            skipped += 1
            continue
        start = bisect_left(cand, pointer)
        stop = bisect_left(cand, pointer + window)
        near = cand[start:stop]
        if near.size == 0:
            skipped += 1
            continue
        crossed = gap_cum[near[0] + 1] - gap_cum[pointer] > 0
        choice = int(near[0])
        if resync or crossed:
            past = history.get(j)
            if past:
                expected = float(np.median(past[-50:]))
                dev = alg_value[near] - c - expected
                exact = np.flatnonzero(dev == 0)
                close = np.flatnonzero(np.abs(dev) <= 1)
                if exact.size:
                    choice = int(near[exact[0]])
                elif close.size:
                    choice = int(near[close[0]])
                else:
                    skipped += 1
                    continue
            resync = False
        iteration[pointer : choice + 1] = c
        direct[choice] = True
        history.setdefault(j, []).append(float(alg_value[choice] - c))
        pointer = choice + 1
    return iteration, direct, skipped


def estimate_start_steps(alg: pd.DataFrame, robots: Iterable[int]) -> pd.Series:
    """Common-clock start step per robot from the direct ``alg`` messages.

    A direct value *v* from *j* logged by *r* at counter *c* gives
    ``start_r − start_j = v − c`` (one step of latency). The median per (r, j) pair is
    combined by least squares over all pairs and rounded to whole steps; the earliest
    robot of each group of linked robots is set to 0. Robots linked to no other by a
    direct message get NaN.
    """
    robots = sorted(int(r) for r in robots)
    out = pd.Series(np.nan, index=pd.Index(robots, name="robot"), dtype=np.float64)
    d = alg[alg["direct"] & alg["iteration"].notna()]
    if d.empty or not robots:
        return out
    pair = (
        (d["value"] - d["iteration"])
        .groupby([d["robot"], d["origin"]])
        .median()
        .rename("offset")
        .reset_index()
    )
    pair = pair[pair["robot"].isin(robots) & pair["origin"].isin(robots)]
    if pair.empty:
        return out
    # Connected components of the pair graph: each gets its own zero.
    index = {r: k for k, r in enumerate(robots)}
    parent = list(range(len(robots)))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for r, j in zip(pair["robot"], pair["origin"], strict=True):
        parent[find(index[int(r)])] = find(index[int(j)])
    roots = np.array([find(k) for k in range(len(robots))])
    linked = np.zeros(len(robots), dtype=bool)
    for r, j in zip(pair["robot"], pair["origin"], strict=True):
        linked[index[int(r)]] = linked[index[int(j)]] = True
    rows = np.zeros((len(pair), len(robots)))
    rows[np.arange(len(pair)), [index[int(r)] for r in pair["robot"]]] = 1.0
    rows[np.arange(len(pair)), [index[int(j)] for j in pair["origin"]]] -= 1.0
    # One anchor row per component pins its gauge (removed again below).
    anchors = np.zeros((len(set(roots)), len(robots)))
    for k, root in enumerate(sorted(set(roots))):
        anchors[k, np.flatnonzero(roots == root)[0]] = 1.0
    matrix = np.vstack([rows, anchors])
    rhs = np.concatenate([pair["offset"].to_numpy(), np.zeros(len(anchors))])
    start, *_ = np.linalg.lstsq(matrix, rhs, rcond=None)
    # Counters are whole numbers, so are their offsets (a median of an even count may
    # fall half-way).
    start = np.round(start)
    for root in set(roots):
        members = roots == root
        start[members] -= start[members].min()
    start[~linked] = np.nan
    out[:] = start
    return out


# -- the field directory ---------------------------------------------------------------


@dataclass
class FieldLogs:
    """Every robot's MessagePassing logs of one directory, parsed and placed in time.

    Attributes:
        directory: where the logs were read.
        robots: robot ids (sorted), every robot with at least one log file.
        files: ``robot, kind, path, start_lat, start_lon, prefix`` (see
            :func:`discover_field_logs`).
        tel: ``robot, counter, lat, lon, line``.
        alg: ``robot, origin, value, line, iteration, direct`` — ``iteration`` is the
            receiver's counter when the line was written (float, NaN: not placed), and
            ``direct`` marks the originator's own message (see :func:`place_alg_lines`).
        rob: ``robot, sender, counter, neighbors, n_listed, line``.
        lej: ``robot, iteration, neighbor, distance_m, azimuth_rad, line`` (one row per
            neighbour-table entry).
        lej_lines: ``robot, iteration, n_entries, line`` (one row per ``lej`` line).
        iterations: ``robot, first, last, n`` — the robot's counter values over its
            flight (from ``tel``; from ``rob``/``lej`` when ``tel`` is missing).
        start_step: common-clock step of each robot's counter 0 (index robot; NaN where
            unknown); ``start_source`` says how it was found ("truth", "alg", "none").
    """

    directory: Path
    robots: tuple[int, ...]
    files: pd.DataFrame
    tel: pd.DataFrame
    alg: pd.DataFrame
    rob: pd.DataFrame
    lej: pd.DataFrame
    lej_lines: pd.DataFrame
    iterations: pd.DataFrame
    start_step: pd.Series
    start_source: str = "none"
    placement: pd.DataFrame = field(default_factory=pd.DataFrame)

    def step_of(self, robot: pd.Series | np.ndarray, counter: pd.Series | np.ndarray):
        """Common-clock step of (robot, counter) pairs (float; NaN where unknown)."""
        start = self.start_step.reindex(np.asarray(robot)).to_numpy(dtype=np.float64)
        return start + np.asarray(counter, dtype=np.float64)


def _check_tel(tel: pd.DataFrame, path: Path) -> None:
    """Counters must run 0, 1, 2, … one per line: report a late start and any jump."""
    if tel.empty:
        return
    counter, line = tel["counter"].to_numpy(), tel["line"].to_numpy()
    expected_first = line[0] - 1
    if counter[0] != expected_first:
        _warn(
            f"counter starts at {counter[0]}, not {expected_first} (log started late or "
            "lines are missing)",
            path,
            int(line[0]),
        )
    # Counters ahead of the line count: iterations without a tel line. (Behind it: the
    # lines in between were bad lines or duplicates, reported as such.)
    jumps = np.flatnonzero(np.diff(counter) > np.diff(line))
    for k in jumps[:MAX_LINE_WARNINGS]:
        _warn(
            f"counter jumps from {counter[k]} to {counter[k + 1]}",
            path,
            int(line[k + 1]),
        )
    if jumps.size > MAX_LINE_WARNINGS:
        _warn(f"{jumps.size - MAX_LINE_WARNINGS} more counter jumps not shown", path)


def _counter_base(tel: pd.DataFrame) -> int:
    """Counter of line 1 implied by the ``tel`` lines (0 for a complete log).

    Anchored on the first valid line (its counter minus the lines before it): a line
    lost or duplicated later in ``tel`` does not move the ``lej`` lines written from
    the same start.
    """
    if tel.empty:
        return 0
    return int(tel["counter"].iat[0] - (tel["line"].iat[0] - 1))


def _increasing_run(values: list[int], strict: bool = True) -> list[int]:
    """Indices of a longest increasing subsequence (earliest line on a tie).

    ``strict``: strictly increasing (``tel``: one line per counter); else non-decreasing
    (``rob``: several lines per counter).
    """
    tails: list[int] = []  # tails[k]: smallest last value of a run of length k + 1
    tail_at: list[int] = []
    previous = [-1] * len(values)
    find = bisect_left if strict else bisect_right
    for i, v in enumerate(values):
        k = find(tails, v)
        if strict and k < len(tails) and tails[k] == v:
            continue  # a repeat: the earlier line keeps the place
        previous[i] = tail_at[k - 1] if k else -1
        if k == len(tails):
            tails.append(v)
            tail_at.append(i)
        else:
            tails[k], tail_at[k] = v, i
    out = []
    i = tail_at[-1] if tail_at else -1
    while i >= 0:
        out.append(i)
        i = previous[i]
    return out[::-1]


@dataclass
class _FieldParts:
    """A field folder read and cleaned line by line, before placement and the clock."""

    directory: Path
    files: pd.DataFrame
    robots: tuple[int, ...]
    path_of: dict[tuple[int, str], Path]
    lines_of: dict[tuple[int, str], int]
    tel: dict[int, pd.DataFrame]
    alg: dict[int, pd.DataFrame]
    rob: dict[int, pd.DataFrame]
    lej: dict[int, _Cols]
    unreadable: int = 0

    def all_tel(self) -> pd.DataFrame:
        return _concat(list(self.tel.values()), "tel")

    @property
    def valid_lines(self) -> int:
        return sum(
            len(t) for part in (self.tel, self.alg, self.rob, self.lej) for t in part.values()
        )


def _window_reason(value: int, lo: int, hi: int, what: str = "counter") -> str:
    return (
        f"{what} {value} is out of range for this robot (its logs cover counters {lo}–{hi}: "
        f"its longest file's lines ± {COUNTER_SLACK}); skipped"
    )


def _report(issues: _Issues, c: _Cols, keep: np.ndarray, reason) -> np.ndarray:
    """Report the rows of ``c`` where ``keep`` is False (``reason(k)`` says why; only
    called for the lines that are shown)."""
    for k in np.flatnonzero(~keep):
        issues.bad(int(c["line"][k]), reason, int(k))
    return keep


def _clean_tel(c: _Cols, issues: _Issues, window: tuple[int, int]) -> _Cols:
    """``tel`` rows inside the counter window whose counters increase line by line.

    The longest strictly increasing run of lines is kept; the last line may not jump
    ahead (nothing after it confirms the jump: a corrupted counter).
    """
    lo, hi = window
    counter, line = c["counter"], c["line"]
    inside = (counter >= lo) & (counter <= hi)
    _report(issues, c, inside, lambda k: _window_reason(int(counter[k]), lo, hi))
    idx = np.flatnonzero(inside)
    keep_idx = idx[_increasing_run(counter[idx].tolist())]
    keep = np.zeros(len(c), dtype=bool)
    keep[keep_idx] = True
    if keep_idx.size >= 2:
        k0, k1 = keep_idx[-2], keep_idx[-1]
        if counter[k1] - counter[k0] > line[k1] - line[k0]:
            issues.bad(
                int(line[k1]),
                f"counter {counter[k1]} jumps {counter[k1] - counter[k0]} ahead of line "
                f"{line[k0]}'s at the last line (a corrupted counter?); skipped",
            )
            keep[k1] = False
            inside[k1] = False
            keep_idx = keep_idx[:-1]
    line_of = dict(zip(counter[keep_idx].tolist(), line[keep_idx].tolist(), strict=True))

    def why(k: int) -> str:
        if int(counter[k]) in line_of:
            return (
                f"counter {counter[k]} repeats line {line_of[int(counter[k])]}'s (a "
                "duplicated line); skipped"
            )
        return f"counter {counter[k]} is out of order (the lines around it count past it); skipped"

    _report(issues, c, keep | ~inside, why)
    return c.take(keep)


def _covered(tel: _Cols | None, lej: _Cols | None) -> tuple[int, int] | None:
    """Iterations the robot's ``tel`` and ``lej`` lines cover (None without either).

    ``tel`` lines carry their counter, ``lej`` line *n* is the iteration of ``tel`` line
    *n* (:func:`_counter_base`); one more is allowed at the end: ``tel`` and ``lej`` are
    written first and last in a step, ``rob`` in between.
    """
    its = []
    base = 0
    if tel is not None and len(tel):
        its += [int(tel["counter"][0]), int(tel["counter"][-1])]
        base = int(tel["counter"][0] - (tel["line"][0] - 1))
    if lej is not None and len(lej):
        its += [base + int(lej["line"][0]) - 1, base + int(lej["line"][-1]) - 1]
    return (min(its), max(its) + 1) if its else None


def _clean_rob(
    c: _Cols,
    issues: _Issues,
    window: tuple[int, int],
    covered: tuple[int, int] | None = None,
) -> _Cols:
    """``rob`` rows inside the counter window, in counter order, without exact repeats.

    The receiver's counter never decreases: the longest non-decreasing run of lines is
    kept (a corrupted counter, too large or too small, breaks it). With ``covered``
    (the iterations of the robot's ``tel`` and ``lej`` logs) a counter outside it is a
    bad line too: the robot's iterations would otherwise be stretched to a corrupted
    last counter, and every iteration in between count as lacking in Table I.
    """
    lo, hi = window
    counter = c["counter"]
    inside = (counter >= lo) & (counter <= hi)
    _report(issues, c, inside, lambda k: _window_reason(int(counter[k]), lo, hi))
    if covered is not None:
        ok = (counter >= covered[0]) & (counter <= covered[1])
        _report(
            issues,
            c,
            ok | ~inside,
            lambda k: (
                f"counter {counter[k]} is outside the iterations of the robot's tel and lej "
                f"logs ({covered[0]}–{covered[1]}); skipped"
            ),
        )
        inside &= ok
    idx = np.flatnonzero(inside)
    keep = np.zeros(len(c), dtype=bool)
    keep[idx[_increasing_run(counter[idx].tolist(), strict=False)]] = True
    _report(
        issues,
        c,
        keep | ~inside,
        lambda k: (
            f"counter {counter[k]} is out of order (the receiver's counter never goes back; "
            "the lines around it count past it); skipped"
        ),
    )
    seen: dict[tuple, int] = {}
    sender, line, listed = c["sender"], c["line"], c["listed"]
    for k in np.flatnonzero(keep):
        key = (int(sender[k]), int(counter[k]), listed[k])
        if key in seen:
            issues.bad(
                int(line[k]),
                f"repeats line {seen[key]} (same sender, counter and neighbour list: a "
                "duplicated line); skipped",
            )
            keep[k] = False
        else:
            seen[key] = int(line[k])
    return c.take(keep)


def _named_ids(kind: str, c: _Cols) -> tuple[np.ndarray, np.ndarray]:
    """(row index, id) of every robot id the rows of ``c`` name besides their own."""
    if kind == "alg":
        return np.arange(len(c)), c["origin"]
    if kind == "rob":
        n = np.fromiter((len(x) for x in c["listed"]), np.int64, len(c))
        flat = np.fromiter((i for x in c["listed"] for i in x), np.int64, int(n.sum()))
        rows = np.concatenate([np.arange(len(c)), np.repeat(np.arange(len(c)), n)])
        return rows, np.concatenate([c["sender"], flat])
    if kind == "lej":
        e = c["entries"]
        return np.searchsorted(c["line"], e["line"]), e["neighbor"]
    return np.zeros(0, np.int64), np.zeros(0, np.int64)


def _read_field_dir(directory: Path) -> _FieldParts:
    """Discover, read and clean every field log of a folder (see the module docstring)."""
    files = discover_field_logs(directory)
    robots = tuple(sorted(int(r) for r in files["robot"].unique()))
    path_of = {
        (int(r), k): Path(p) for r, k, p in zip(files.robot, files.kind, files.path, strict=True)
    }
    cols: dict[tuple[int, str], _Cols] = {}
    issues_of: dict[tuple[int, str], _Issues] = {}
    for key, path in path_of.items():
        cols[key], issues_of[key] = _read_kind(key[1], path, key[0])
    lines_of = {key: issues.lines for key, issues in issues_of.items()}
    unreadable = sum(not issues.readable for issues in issues_of.values())

    # Counter windows, tel order, rob order and repeats.
    windows: dict[int, tuple[int, int]] = {}
    for rid in robots:
        longest = max((n for (r, _), n in lines_of.items() if r == rid), default=0)
        tel = cols.get((rid, "tel"))
        ref = (
            int(np.median(tel["counter"] - (tel["line"] - 1)))
            if tel is not None and len(tel)
            else 0
        )
        windows[rid] = (max(0, ref - COUNTER_SLACK), max(0, ref) + longest + COUNTER_SLACK)
        if tel is not None:
            cols[rid, "tel"] = _clean_tel(tel, issues_of[rid, "tel"], windows[rid])
        if (rid, "rob") in cols:
            cols[rid, "rob"] = _clean_rob(
                cols[rid, "rob"],
                issues_of[rid, "rob"],
                windows[rid],
                _covered(cols.get((rid, "tel")), cols.get((rid, "lej"))),
            )

    # Ids without log files: a robot whose logs were lost, or a corrupted field.
    known = np.asarray(robots, dtype=np.int64)
    named = {key: _named_ids(key[1], c) for key, c in cols.items()}
    counts: dict[int, int] = {}
    for rows, ids in named.values():
        unknown = ~np.isin(ids, known)
        if unknown.any():
            # Lines naming the id, not entries: one count per (row, id).
            pairs = np.unique(np.stack([rows[unknown], ids[unknown]]), axis=1)
            for x, n in zip(*np.unique(pairs[1], return_counts=True), strict=True):
                counts[int(x)] = counts.get(int(x), 0) + int(n)
    # At most MAX_UNLOGGED_ROBOTS(known) lost robots, the most named first: thousands of
    # "lost" robots are a corrupted file, and each would add rows to Table I.
    lost = sorted(
        (x for x, n in counts.items() if n >= MIN_UNLOGGED_REFERENCES),
        key=lambda x: (-counts[x], x),
    )[: max_unlogged_robots(len(known))]
    stray = np.asarray(sorted(x for x in counts if x not in set(lost)), dtype=np.int64)
    if stray.size:
        for key, c in cols.items():
            rows, ids = named[key]
            hit = np.isin(ids, stray)
            if not hit.any():
                continue
            first_id = {}
            for r, x in zip(rows[hit][::-1], ids[hit][::-1], strict=True):
                first_id[int(r)] = int(x)
            keep = np.ones(len(c), dtype=bool)
            keep[list(first_id)] = False

            def why(k: int, first_id=first_id) -> str:
                x = first_id[k]
                n = counts[x]
                return (
                    f"robot id {x} has no log files here and is named in only {n} "
                    f"line{'s' if n > 1 else ''} (a corrupted id?); skipped"
                )

            _report(issues_of[key], c, keep, why)
            cols[key] = c.take(keep)

    del named
    # alg values are their origin's counter: inside the origin's window (+1: sent before
    # the increment is logged).
    for rid in robots:
        c = cols.get((rid, "alg"))
        if c is None or not len(c):
            continue
        value, origin = c["value"], c["origin"]
        uniq, inverse = np.unique(origin, return_inverse=True)
        bounds = [windows.get(int(o), (0, MAX_COUNTER - 1)) for o in uniq]
        lo = np.array([b[0] for b in bounds], dtype=np.int64)[inverse]
        hi = np.array([b[1] + 1 for b in bounds], dtype=np.int64)[inverse]
        keep = (value >= lo) & (value <= hi)
        _report(
            issues_of[rid, "alg"],
            c,
            keep,
            lambda k, value=value, origin=origin, lo=lo, hi=hi: (
                f"value {value[k]:g} is out of range for robot {origin[k]}'s counters "
                f"({lo[k]}–{hi[k]}); skipped"
            ),
        )
        cols[rid, "alg"] = c.take(keep)

    for issues in issues_of.values():
        issues.close()
    return _FieldParts(
        directory=Path(directory),
        files=files,
        robots=robots,
        path_of=path_of,
        lines_of=lines_of,
        tel={r: _tel_frame(cols[r, "tel"]) for r in robots if (r, "tel") in cols},
        alg={r: _alg_frame(cols[r, "alg"]) for r in robots if (r, "alg") in cols},
        rob={r: _rob_frame(cols[r, "rob"]) for r in robots if (r, "rob") in cols},
        lej={r: cols[r, "lej"] for r in robots if (r, "lej") in cols},
        unreadable=unreadable,
    )


def load_field_logs(
    directory: Path | str,
    start_steps: Mapping[int, float] | pd.Series | None = None,
    start_source: str = "truth",
) -> FieldLogs:
    """Read every robot's four CSV logs of ``directory`` (see the module docstring).

    Args:
        start_steps: common-clock step of each robot's counter 0 when known (a run
            directory passes the truth steps); estimated from ``alg`` otherwise.
        start_source: label stored with given ``start_steps``.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise LogError(f"{directory}: not a folder")
    return _assemble(_read_field_dir(directory), start_steps, start_source)


def _assemble(
    parts: _FieldParts,
    start_steps: Mapping[int, float] | pd.Series | None,
    start_source: str,
) -> FieldLogs:
    """Place the ``alg`` lines, map ``lej`` lines to iterations, set the common clock."""
    robots, path_of = parts.robots, parts.path_of
    tels, algs, robs, lejs, lej_lines, iters, place = [], [], [], [], [], [], []
    for rid in robots:
        tel = parts.tel.get(rid)
        if tel is not None:
            _check_tel(tel, path_of[rid, "tel"])
            tels.append(tel)
        base = _counter_base(tel) if tel is not None else 0
        rob = parts.rob.get(rid)
        if rob is not None:
            back = np.flatnonzero(np.diff(rob["counter"].to_numpy()) < 0)
            for k in back[:MAX_LINE_WARNINGS]:
                _warn(
                    f"counter goes backwards ({rob['counter'].iat[k]} → "
                    f"{rob['counter'].iat[k + 1]})",
                    path_of[rid, "rob"],
                    int(rob["line"].iat[k + 1]),
                )
            robs.append(rob)
        alg = parts.alg.get(rid)
        if alg is not None:
            if rob is not None:
                it, direct, skipped = place_alg_lines(
                    alg["origin"].to_numpy(),
                    alg["value"].to_numpy(),
                    alg["line"].to_numpy(),
                    rob["sender"].to_numpy(),
                    rob["counter"].to_numpy(),
                    rob["line"].to_numpy(),
                    window=4 * max(len(robots), 2) + 8,
                )
            else:
                it, direct, skipped = np.full(len(alg), np.nan), np.zeros(len(alg), bool), 0
            alg = alg.assign(iteration=it, direct=direct)
            unplaced = int(np.isnan(it).sum())
            if unplaced:
                first = int(alg["line"].to_numpy()[np.isnan(it)][0])
                reason = (
                    "no rob log to place them by"
                    if rob is None
                    else "after the last rob line or without a matching rob line"
                )
                _warn(
                    f"{unplaced} alg lines could not be placed in an iteration ({reason})",
                    path_of[rid, "alg"],
                    first,
                )
            place.append((rid, len(alg), len(alg) - unplaced, skipped))
            algs.append(alg)
        lines = None
        if rid in parts.lej:
            lej_path = path_of[rid, "lej"]
            lej_cols = parts.lej[rid]
            early = base + lej_cols["line"] - 1 < 0
            if early.any():
                _warn(
                    f"{int(early.sum())} lej lines come before the robot's first iteration "
                    f"(tel line 1 is counter {base}); skipped",
                    lej_path,
                    int(lej_cols["line"][early][0]),
                )
                lej_cols = lej_cols.take(~early)
            ent, lines = _lej_frames(lej_cols)
            lejs.append(ent.assign(iteration=base + ent["line"] - 1))
            lines = lines.assign(iteration=base + lines["line"] - 1)
            lej_lines.append(lines)
            n_tel = parts.lines_of.get((rid, "tel"), 0)
            n_lej = parts.lines_of[rid, "lej"]
            # tel is written first in a step, lej last: lej may lack tel's last line.
            if n_tel and n_lej and not n_tel - 1 <= n_lej <= n_tel:
                _warn(
                    f"lej has {n_lej} lines but tel has {n_tel} (one line per iteration in "
                    "both: lines were lost or duplicated); lej line n is taken as tel line n",
                    lej_path,
                    min(n_tel, n_lej) + 1,
                )
        _warn_past_tel(rid, tel, rob, lines, path_of)
        iters.append((rid, tel, rob, lines, base))

    tel_df = _concat(tels, "tel")
    alg_df = _concat(algs, "alg")
    rob_df = _concat(robs, "rob")
    lej_df = _concat(lejs, "lej")
    lej_lines_df = _concat(lej_lines, "lej_lines")
    iterations = _iterations(iters)
    placement = pd.DataFrame(
        place, columns=["robot", "alg_lines", "alg_placed", "rob_lines_unmatched"]
    )
    if start_steps is not None:
        start = pd.Series(start_steps, dtype=np.float64).reindex(list(robots))
        start.index.name = "robot"
        source = start_source
    else:
        start = estimate_start_steps(alg_df, robots)
        source = "alg" if start.notna().any() else "none"
    logs = FieldLogs(
        directory=parts.directory,
        robots=robots,
        files=parts.files,
        tel=tel_df,
        alg=alg_df,
        rob=rob_df,
        lej=lej_df[["robot", "iteration", "neighbor", "distance_m", "azimuth_rad", "line"]],
        lej_lines=lej_lines_df[["robot", "iteration", "n_entries", "line"]],
        iterations=iterations,
        start_step=start,
        start_source=source,
        placement=placement,
    )
    _warn_unsynchronised(logs, path_of)
    return logs


def _warn_past_tel(rid, tel, rob, lej_lines, path_of) -> None:
    """A rob or lej log reaching well past the tel log's last iteration is reported.

    The robot's iterations run to the last of them (Table I counts every iteration in
    between as lacking), so a corrupted late counter must not pass unnoticed.
    """
    if tel is None or tel.empty:
        return
    last = int(tel["counter"].iat[-1])
    for kind, frame, column in (("rob", rob, "counter"), ("lej", lej_lines, "iteration")):
        if frame is None or frame.empty:
            continue
        k = int(np.argmax(frame[column].to_numpy()))
        reach = int(frame[column].iat[k])
        if reach > last + 1:
            _warn(
                f"the {kind} log reaches iteration {reach}, {reach - last} after the tel "
                f"log's last ({last}): the robot's iterations are taken to run to {reach} "
                "(lines lost from tel, or a corrupted counter here)",
                path_of[rid, kind],
                int(frame["line"].iat[k]),
            )


_EMPTY_COLUMNS = {
    "tel": {"robot": "int64", "counter": "int64", "lat": "f8", "lon": "f8", "line": "int64"},
    "alg": {
        "robot": "int64",
        "origin": "int64",
        "value": "f8",
        "line": "int64",
        "iteration": "f8",
        "direct": "bool",
    },
    "rob": {
        "robot": "int64",
        "sender": "int64",
        "counter": "int64",
        "neighbors": "object",
        "n_listed": "int64",
        "line": "int64",
    },
    "lej": {
        "robot": "int64",
        "line": "int64",
        "neighbor": "int64",
        "distance_m": "f8",
        "azimuth_rad": "f8",
        "iteration": "int64",
    },
    "lej_lines": {"robot": "int64", "line": "int64", "n_entries": "int64", "iteration": "int64"},
}


def _concat(frames: list[pd.DataFrame], kind: str) -> pd.DataFrame:
    frames = [f for f in frames if len(f)]
    if frames:
        return pd.concat(frames, ignore_index=True)
    return pd.DataFrame({k: pd.Series(dtype=v) for k, v in _EMPTY_COLUMNS[kind].items()})


def _iterations(items) -> pd.DataFrame:
    rows = []
    for rid, tel, rob, lej_lines, base in items:
        if tel is not None and len(tel):
            first, last = int(tel["counter"].min()), int(tel["counter"].max())
            # A truncated tel: the other logs may reach later iterations.
            if lej_lines is not None and len(lej_lines):
                last = max(last, int(lej_lines["iteration"].max()))
            if rob is not None and len(rob):
                last = max(last, int(rob["counter"].max()))
        else:
            candidates = []
            if rob is not None and len(rob):
                candidates += [int(rob["counter"].min()), int(rob["counter"].max())]
            if lej_lines is not None and len(lej_lines):
                candidates += [int(lej_lines["iteration"].min()), int(lej_lines["iteration"].max())]
            if not candidates:
                continue
            first, last = min(min(candidates), base), max(candidates)
        rows.append((rid, first, last, last - first + 1))
    return pd.DataFrame(rows, columns=["robot", "first", "last", "n"]).astype("int64")


def _warn_unsynchronised(logs: FieldLogs, path_of: Mapping[tuple[int, str], Path]) -> None:
    start = logs.start_step.dropna()
    if start.size < 2:
        return
    earliest = start.idxmin()
    for rid, s in start.items():
        delta = s - start.min()
        if delta == 0:
            continue
        path = path_of.get((int(rid), "tel")) or path_of.get((int(rid), "alg"))
        steps = f"{delta:g} step" + ("" if delta == 1 else "s")
        _warn(
            f"robot {rid}'s counter started {steps} after robot {earliest}'s "
            f"(counters are not synchronised; aligned by {logs.start_source})",
            path,
            1,
        )


# -- ROSBuzz logs ----------------------------------------------------------------------


@dataclass
class RosbuzzLog:
    """ROSBuzz per-step logs of one or more robots.

    Attributes:
        steps: ``robot, log_number, step, time_ns, lat, lon, alt, robot_count,
            neighbor_count, incoming_count, out_msg_number, send_time_ns, out_size,
            state, line`` — one row per valid line; ``step`` = line number − 1 (the loop
            iteration, counting bad lines so that time stays aligned).
        neighbors: ``robot, log_number, step, neighbor, range_m, bearing_rad,
            elevation_rad`` per neighbour-table entry.
        packets: ``robot, log_number, step, sender, msg_number, size, sent_ns,
            received_ns`` per received packet.
    """

    steps: pd.DataFrame
    neighbors: pd.DataFrame
    packets: pd.DataFrame


_ROSBUZZ_HEAD = 11


def _parse_rosbuzz(fields: list[str]):
    if len(fields) < _ROSBUZZ_HEAD:
        raise _BadLine(f"needs at least {_ROSBUZZ_HEAD} fields, has {len(fields)}")
    head = fields[:_ROSBUZZ_HEAD]
    ints = {}
    for k, what in ((0, "time_ns"), (8, "send_time_ns")):
        ints[k] = _signed_int64(head[k], what)
    for k, what, limit in (
        (4, "robot count", MAX_ROBOT_ID),
        (5, "neighbour count", MAX_ROBOT_ID),
        (6, "incoming count", MAX_ROBOT_ID),
        (7, "message number", _MAX_INT64),
        (9, "outgoing size", _MAX_INT64),
    ):
        ints[k] = _int(head[k], what, limit)
    lat = _float(head[1], "lat", -90, 90)
    lon = _float(head[2], "lon", -180, 180)
    alt = _float(head[3], "alt", -MAX_DISTANCE_M, MAX_DISTANCE_M)
    n_nb, n_in = ints[5], ints[6]
    expected = _ROSBUZZ_HEAD + 4 * n_nb + 5 * n_in
    if len(fields) != expected:
        raise _BadLine(
            f"{n_nb} neighbours and {n_in} packets need {expected} fields, has {len(fields)}"
        )
    nbs = []
    for k in range(n_nb):
        f = fields[_ROSBUZZ_HEAD + 4 * k : _ROSBUZZ_HEAD + 4 * k + 4]
        nbs.append(
            (
                _int(f[0], "neighbour id"),
                _float(f[1], "range", 0, MAX_DISTANCE_M),
                _float(f[2], "bearing", -_MAX_ANGLE, _MAX_ANGLE),
                _float(f[3], "elevation", -_MAX_ANGLE, _MAX_ANGLE),
            )
        )
    pks = []
    base = _ROSBUZZ_HEAD + 4 * n_nb
    for k in range(n_in):
        f = fields[base + 5 * k : base + 5 * k + 5]
        pks.append(
            (
                _int(f[0], "sender id"),
                _int(f[1], "message number", _MAX_INT64),
                _int(f[2], "size", _MAX_INT64),
                _signed_int64(f[3], "packet sent_ns"),
                _signed_int64(f[4], "packet received_ns"),
            )
        )
    head_row = (ints[0], lat, lon, alt, ints[4], n_nb, n_in, ints[7], ints[8], ints[9], head[10])
    return head_row, nbs, pks


_ROSBUZZ_STEP_COLUMNS = [
    "time_ns",
    "lat",
    "lon",
    "alt",
    "robot_count",
    "neighbor_count",
    "incoming_count",
    "out_msg_number",
    "send_time_ns",
    "out_size",
    "state",
]


def _rosbuzz_name(name: str) -> tuple[int, int] | None:
    """(robot, log number) of a ``logger_<id>_<n>.log`` name with in-range numbers."""
    match = _ROSBUZZ_NAME.match(name)
    if match is None or len(match["id"]) > 10 or len(match["n"]) > 10:
        return None
    rid, n = int(match["id"]), int(match["n"])
    return (rid, n) if rid <= MAX_ROBOT_ID and n <= MAX_ROBOT_ID else None


def read_rosbuzz_log(path: Path | str, robot: int | None = None) -> RosbuzzLog:
    """One ``logger_<id>_<n>.log`` (see :class:`RosbuzzLog`; id and n from the name)."""
    path = Path(path)
    named = _rosbuzz_name(path.name)
    log_number = named[1] if named else 0
    if robot is None:
        if named is None:
            raise LogError(f"{path}: not a logger_<id>_<n>.log name; pass robot=")
        robot = named[0]
    issues = _Issues(path)
    steps, nbs, pks = [], [], []
    for number, text in _lines(path, issues, _TAIL_F7):
        try:
            head, nb, pk = _parse_rosbuzz(text.split(","))
        except _BadLine as exc:
            issues.bad(number, str(exc))
            continue
        step = number - 1
        steps.append((step, *head, number))
        nbs.extend((step, *e) for e in nb)
        pks.extend((step, *p) for p in pk)
    if issues.readable and issues.lines == 0:
        _warn("empty file", path)
    issues.close()
    step_df = pd.DataFrame(steps, columns=["step", *_ROSBUZZ_STEP_COLUMNS, "line"])
    nb_df = pd.DataFrame(
        nbs, columns=["step", "neighbor", "range_m", "bearing_rad", "elevation_rad"]
    )
    pk_df = pd.DataFrame(
        pks, columns=["step", "sender", "msg_number", "size", "sent_ns", "received_ns"]
    )
    for df in (step_df, nb_df, pk_df):
        df.insert(0, "log_number", log_number)
        df.insert(0, "robot", int(robot))
    for col in ("time_ns", "send_time_ns"):
        step_df[col] = step_df[col].astype(np.int64)
    for col in ("sent_ns", "received_ns"):
        pk_df[col] = pk_df[col].astype(np.int64)
    return RosbuzzLog(step_df, nb_df, pk_df)


def load_rosbuzz_dir(directory: Path | str) -> RosbuzzLog | None:
    """Every ``logger_<id>_<n>.log`` of a directory, concatenated (None if there is none).

    Names with out-of-range numbers and anything that is not a regular file are
    reported and skipped.
    """
    directory = Path(directory)
    found = []
    for name in _list_dir(directory):
        if not _ROSBUZZ_NAME.match(name):
            continue
        path = directory / name
        named = _rosbuzz_name(name)
        if named is None:
            _warn(f"robot id or log number out of range (at most {MAX_ROBOT_ID}); ignored", path)
            continue
        problem = _regular_file(path)
        if problem is not None:
            _warn(f"{problem}; ignored", path)
            continue
        found.append((named, path))
    logs = [read_rosbuzz_log(path) for _, path in sorted(found)]
    if not logs:
        return None
    return RosbuzzLog(
        *(
            pd.concat([getattr(log, part) for log in logs], ignore_index=True)
            for part in ("steps", "neighbors", "packets")
        )
    )


# -- run directories -------------------------------------------------------------------


@dataclass
class RunData:
    """Everything one run directory (or plain field-log folder) holds.

    Attributes:
        directory: the folder read.
        kind: ``"run"`` (simulator run directory) or ``"field"`` (logs only).
        scenario: the resolved scenario as a dict (``scenario.toml``), or None.
        summary: ``summary.json`` as a dict, or None.
        truth, radio, links: the Parquet tables (columns in :mod:`swarmlink.logs.rundir`),
            or None when absent.
        field: the MessagePassing logs, or None.
        rosbuzz: the ROSBuzz logs, or None.
    """

    directory: Path
    kind: str
    scenario: dict | None = None
    summary: dict | None = None
    truth: pd.DataFrame | None = None
    radio: pd.DataFrame | None = None
    links: pd.DataFrame | None = None
    field: FieldLogs | None = None
    rosbuzz: RosbuzzLog | None = None

    @property
    def nominal_rate_hz(self) -> float:
        """The loop rate the robots aim at (scenario ``loop_rate_hz``; 10 Hz for the field)."""
        rate = _loop_rate(self.scenario)
        return 10.0 if rate is None else rate

    @property
    def period_s(self) -> float:
        return 1.0 / self.nominal_rate_hz

    @property
    def robots(self) -> tuple[int, ...]:
        ids: set[int] = set()
        if self.truth is not None:
            ids |= {int(r) for r in self.truth["robot"].unique()}
        if self.field is not None:
            ids |= set(self.field.robots)
        if self.rosbuzz is not None:
            ids |= {int(r) for r in self.rosbuzz.steps["robot"].unique()}
        return tuple(sorted(ids))


def _loop_rate(scenario) -> float | None:
    """The scenario's ``loop_rate_hz`` when it is a usable rate (0 < rate ≤ 10 kHz)."""
    if not isinstance(scenario, dict):
        return None
    rate = scenario.get("loop_rate_hz")
    if isinstance(rate, bool) or not isinstance(rate, int | float):
        return None
    rate = float(rate)
    return rate if math.isfinite(rate) and 0 < rate <= 1e4 else None


def is_run_dir(path: Path | str) -> bool:
    """Whether ``path`` looks like a ``swarmlink run`` directory."""
    path = Path(path)
    return any(os.path.lexists(path / name) for name in ("summary.json", "truth.parquet"))


#: Columns of truth.parquet the analysis uses, by kind (see swarmlink.logs.rundir).
_TRUTH_COLUMNS = {
    "step": "int",
    "robot": "int",
    "time_s": "float",
    "x_m": "float",
    "y_m": "float",
    "z_m": "float",
    "lat": "float",
    "lon": "float",
    "alive": "bool",
    "lambda2_est": "float",
    "lambda2_true": "float",
    "components": "int",
}
_LINKS_COLUMNS = {
    "step": "int",
    "sender": "int",
    "receiver": "int",
    "distance_m": "float",
    "delivered": "bool",
}
#: A Parquet file may not declare more than this many times its size in data (corrupt
#: metadata must not become a huge allocation); compressed run tables stay far below.
_PARQUET_MAX_EXPANSION = 256


def _parquet_table(path: Path) -> pd.DataFrame:
    """A Parquet file as a DataFrame; any problem → ``ValueError`` with a one-line reason."""
    import pyarrow.parquet as pq

    problem = _regular_file(path)
    if problem is not None:
        raise ValueError(problem)
    try:
        handle = pq.ParquetFile(path)
        meta = handle.metadata
        declared = sum(meta.row_group(k).total_byte_size for k in range(meta.num_row_groups))
        size = path.stat().st_size
        if declared > _PARQUET_MAX_EXPANSION * size + (64 << 20):
            raise ValueError(f"declares {declared} bytes of data in {size} bytes (corrupt)")
        return handle.read().to_pandas()
    except ValueError:
        raise
    except Exception as exc:  # pyarrow raises many kinds: a truncated file, not Parquet …
        text = " ".join(str(exc).split())[:200]
        raise ValueError(f"{exc.__class__.__name__}: {text}") from None


def _check_columns(df: pd.DataFrame, columns: Mapping[str, str]) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"missing columns {', '.join(missing)}")
    for name, kind in columns.items():
        col = df[name]
        ok = {
            "int": pd.api.types.is_integer_dtype(col),
            "float": pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col),
            "bool": pd.api.types.is_bool_dtype(col),
        }[kind]
        if not ok:
            raise ValueError(f"column {name} has type {col.dtype}, not {kind}")


def _check_truth(df: pd.DataFrame) -> None:
    """Values a simulator run can hold (ValueError naming the first that is not)."""
    _check_columns(df, _TRUTH_COLUMNS)

    def bad(name: str, ok: np.ndarray, what: str) -> None:
        if not np.all(ok):
            k = int(np.flatnonzero(~ok)[0])
            raise ValueError(f"row {k}: {name} = {df[name].iat[k]!r} is not {what}")

    step, robot = df["step"].to_numpy(), df["robot"].to_numpy()
    bad("step", (step >= 0) & (step <= 2**31 - 1), "a step (0 to 2**31 − 1)")
    bad("robot", (robot >= 0) & (robot <= MAX_ROBOT_ID), f"a robot id (0 to {MAX_ROBOT_ID})")
    limits = {
        "time_s": (0, 1e10),
        "x_m": (-MAX_DISTANCE_M, MAX_DISTANCE_M),
        "y_m": (-MAX_DISTANCE_M, MAX_DISTANCE_M),
        "z_m": (-MAX_DISTANCE_M, MAX_DISTANCE_M),
        "lat": (-90, 90),
        "lon": (-180, 180),
    }
    for name, (lo, hi) in limits.items():
        v = df[name].to_numpy(dtype=np.float64)
        bad(name, np.isfinite(v) & (v >= lo) & (v <= hi), f"a finite value in [{lo:g}, {hi:g}]")
    lam = df["lambda2_true"].to_numpy(dtype=np.float64)
    bad("lambda2_true", ~np.isinf(lam), "finite (or NaN)")
    bad("components", df["components"].to_numpy() >= -1, "a component count (or −1)")
    if df.duplicated(["robot", "step"]).any():
        k = int(np.flatnonzero(df.duplicated(["robot", "step"]).to_numpy())[0])
        raise ValueError(
            f"row {k}: robot {df['robot'].iat[k]} has two rows for step {df['step'].iat[k]}"
        )


def _read_truth(path: Path) -> pd.DataFrame | None:
    """``truth.parquet`` checked (LogError naming the file: unreadable, not a truth table)."""
    if not os.path.lexists(path):
        return None
    try:
        df = _parquet_table(path)
        _check_truth(df)
    except ValueError as exc:
        raise LogError(
            f"{path}: not a readable swarmlink truth table ({exc}); to analyse the field logs "
            f"alone: swarmlink analyze {path.parent / 'field'}"
        ) from None
    return df


def _read_parquet(path: Path, columns: Mapping[str, str] | None = None) -> pd.DataFrame | None:
    """A secondary run table (radio, links): any problem is a warning and None."""
    if not os.path.lexists(path):
        return None
    try:
        df = _parquet_table(path)
        if columns is not None:
            _check_columns(df, columns)
    except ValueError as exc:  # a run killed mid-write leaves a file without its footer
        _warn(f"unreadable Parquet file ({exc}); ignored", path)
        return None
    return df


def _clean_links(links: pd.DataFrame | None, path: Path) -> pd.DataFrame | None:
    if links is None:
        return None
    dist = links["distance_m"].to_numpy(dtype=np.float64)
    ok = np.isfinite(dist) & (dist >= 0) & (dist <= MAX_DISTANCE_M)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        _warn(
            f"{int((~ok).sum())} rows with a distance that is not a distance (first: row {k}, "
            f"{dist[k]!r}); ignored",
            path,
        )
        links = links[ok].reset_index(drop=True)
    return links


def _read_text(path: Path) -> str | None:
    """A small text file of a run directory (None with a warning when unreadable)."""
    if not os.path.lexists(path):
        return None
    problem = _regular_file(path)
    if problem is None and path.stat().st_size > 16 << 20:
        problem = "larger than 16 MiB"
    if problem is not None:
        _warn(f"{problem}; ignored", path)
        return None
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        _warn(f"unreadable ({reason}); ignored", path)
        return None


#: Start steps tried when aligning one robot's tel log on the truth (beyond: not aligned).
MAX_ALIGN_CANDIDATES = 200_000


def _check_same_run(parts: _FieldParts, truth: pd.DataFrame, run_dir: Path) -> None:
    """LogError when the field logs' robots are not robots of ``truth.parquet``: the
    files come from different runs, and aligning them would report another run."""
    true_ids = {int(r) for r in pd.unique(truth["robot"])}
    alien = [r for r in parts.robots if r not in true_ids]
    if alien:
        shown = ", ".join(str(r) for r in alien[:5]) + (", …" if len(alien) > 5 else "")
        raise LogError(
            f"{run_dir}: the field logs name robots ({shown}) that truth.parquet does not "
            "hold: the files come from different runs (analyse the field/ folder alone)"
        )


def align_tel_to_truth(tel: pd.DataFrame, truth: pd.DataFrame) -> pd.Series:
    """Truth step of each robot's counter 0, by matching logged and true positions.

    For every candidate start *s* (the ``tel`` counters must fit in the truth steps) the
    mean squared horizontal gap between ``tel`` (lat, lon) at counter *c* and the truth
    position at step *s + c* is computed; the minimum wins. Positions are compared in
    metres (equirectangular). Robots without ``tel`` rows or truth get NaN; a robot that
    never moves (no unique best start) gets NaN and a warning. Truth steps are looked up
    among the recorded ones (memory follows the rows, not the step values); more than
    :data:`MAX_ALIGN_CANDIDATES` candidate starts: NaN and a warning.
    """
    out = {}
    metres = np.pi / 180 * 6_371_000.0
    for rid, t in tel.groupby("robot"):
        tr = truth[truth["robot"] == rid].sort_values("step")
        if tr.empty or t.empty:
            out[rid] = np.nan
            continue
        steps = tr["step"].to_numpy(dtype=np.int64)
        lat_s = tr["lat"].to_numpy(dtype=np.float64)
        lon_s = tr["lon"].to_numpy(dtype=np.float64)
        counter = t["counter"].to_numpy(dtype=np.int64)
        n_cand = int(steps[-1]) + 1 - int(counter.max())
        if n_cand <= 0:
            out[rid] = np.nan
            continue
        if n_cand > MAX_ALIGN_CANDIDATES:
            _warn(
                f"robot {rid}: {n_cand} candidate start steps to align its tel log on the "
                f"truth (more than {MAX_ALIGN_CANDIDATES}); not aligned"
            )
            out[rid] = np.nan
            continue
        pick = np.linspace(0, counter.size - 1, min(counter.size, 600)).astype(np.int64)
        c = counter[pick]
        lat, lon = t["lat"].to_numpy()[pick], t["lon"].to_numpy()[pick]
        cos = np.cos(np.radians(float(lat_s.mean())))
        err = np.full(n_cand, np.inf)
        for lo in range(0, n_cand, 256):
            idx = np.arange(lo, min(lo + 256, n_cand))[:, None] + c[None, :]
            pos = np.minimum(np.searchsorted(steps, idx), steps.size - 1)
            hit = steps[pos] == idx
            dn = (lat_s[pos] - lat) * metres
            de = (lon_s[pos] - lon) * (metres * cos)
            sq = np.where(hit, dn**2 + de**2, 0.0).sum(axis=1)
            n_hit = hit.sum(axis=1)
            err[lo : lo + 256] = np.where(n_hit > 0, sq / np.maximum(n_hit, 1), np.inf)
        best = int(np.argmin(err))
        if not np.isfinite(err[best]):
            _warn(f"robot {rid}: no truth step matches its tel log; not aligned")
            out[rid] = np.nan
        elif np.sum(err <= err[best] + 1e-9) > 1:
            _warn(f"robot {rid} never moves: its tel log cannot be aligned on the truth")
            out[rid] = np.nan
        else:
            out[rid] = float(best)
            gap = float(np.sqrt(err[best]))
            if gap > MAX_ALIGN_GAP_M:
                _warn(
                    f"robot {rid}: its tel positions are {gap:.3g} m (RMS) from its true ones "
                    f"at the best alignment (more than {MAX_ALIGN_GAP_M:g} m): its logs and "
                    "truth.parquet may come from different runs"
                )
    series = pd.Series(out, dtype=np.float64)
    series.index.name = "robot"
    return series


def load_run(run_dir: Path | str) -> RunData:
    """Read a ``swarmlink run`` directory (missing parts are None; see :class:`RunData`).

    An unreadable or corrupt ``truth.parquet`` (not Parquet, truncated, wrong columns,
    values no run can hold) raises :class:`~swarmlink.errors.LogError` naming it; an
    unreadable ``scenario.toml``, ``summary.json``, ``radio.parquet`` or
    ``links.parquet`` is a warning and left out.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise LogError(f"{run_dir}: not a folder")
    scenario = summary = None
    text = _read_text(run_dir / "scenario.toml")
    if text is not None:
        try:
            scenario = tomllib.loads(text)
        except (tomllib.TOMLDecodeError, RecursionError) as exc:
            _warn(f"unreadable scenario ({exc}); ignored", run_dir / "scenario.toml")
    if scenario is not None and "loop_rate_hz" in scenario and _loop_rate(scenario) is None:
        _warn(
            f"loop_rate_hz = {scenario['loop_rate_hz']!r} is not a loop rate; 10 Hz assumed",
            run_dir / "scenario.toml",
        )
    text = _read_text(run_dir / "summary.json")
    if text is not None:
        try:
            summary = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            reason = exc.__class__.__name__
            _warn(f"unreadable summary ({reason}); ignored", run_dir / "summary.json")
        if summary is not None and not isinstance(summary, dict):
            _warn("not a JSON object; ignored", run_dir / "summary.json")
            summary = None
    truth = _read_truth(run_dir / "truth.parquet")
    radio = _read_parquet(run_dir / "radio.parquet")
    links = _clean_links(
        _read_parquet(run_dir / "links.parquet", _LINKS_COLUMNS), run_dir / "links.parquet"
    )
    field_logs = None
    field_dir = run_dir / "field"
    if field_dir.is_dir():
        parts = _read_field_dir(field_dir)
        start = None
        if truth is not None:
            _check_same_run(parts, truth, run_dir)
            tel = parts.all_tel()
            start = align_tel_to_truth(tel, truth) if len(tel) else None
        field_logs = _assemble(parts, start, "truth")
        missing = field_logs.start_step.isna()
        if start is not None and missing.any():
            # Robots the truth could not place: the alg estimate, shifted onto the truth
            # steps through the robots both know.
            estimated = estimate_start_steps(field_logs.alg, field_logs.robots)
            shift = (field_logs.start_step - estimated).dropna()
            if len(shift):
                fill = estimated[missing] + float(np.median(shift))
                field_logs.start_step = field_logs.start_step.fillna(fill)
                field_logs.start_source = "truth+alg"
    rosbuzz = load_rosbuzz_dir(run_dir / "rosbuzz") if (run_dir / "rosbuzz").is_dir() else None
    if truth is None and links is None and field_logs is None and rosbuzz is None:
        raise LogError(
            f"{run_dir}: a run directory with nothing to analyse (no truth.parquet, "
            "links.parquet, field/ or rosbuzz/ logs)"
        )
    return RunData(
        directory=run_dir,
        kind="run",
        scenario=scenario,
        summary=summary,
        truth=truth,
        radio=radio,
        links=links,
        field=field_logs,
        rosbuzz=rosbuzz,
    )


def _check_source(path: Path) -> None:
    """LogError unless ``path`` is a folder that can be read."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    if not stat.S_ISDIR(mode):
        raise LogError(
            f"{path}: not a folder (give a run directory or a folder of field logs, "
            "<lat>-<lon>-{alg,rob,lej,tel}-<id>.csv)"
        )


def load(path: Path | str) -> RunData:
    """A run directory, or a plain directory of field CSV logs (and ROSBuzz logs).

    Field logs alone (real drone logs: no truth) give ``kind = "field"``; ROSBuzz logs
    are looked for in the same folder and in a ``rosbuzz/`` subfolder. A path that is
    not a readable folder, or a folder with nothing to analyse (no log names, or logs
    without a single valid line), raises :class:`~swarmlink.errors.LogError`.
    """
    path = Path(path)
    _check_source(path)
    if is_run_dir(path):
        return load_run(path)
    names = _list_dir(path)
    has_csv = any(_FIELD_NAME.match(n) for n in names)
    rosbuzz = load_rosbuzz_dir(path)
    if rosbuzz is None and (path / "rosbuzz").is_dir():
        rosbuzz = load_rosbuzz_dir(path / "rosbuzz")
    if not has_csv and rosbuzz is None:
        raise LogError(
            f"{path}: no field logs (<lat>-<lon>-{{alg,rob,lej,tel}}-<id>.csv), no ROSBuzz "
            "logs (logger_<id>_<n>.log) and no run directory (truth.parquet, summary.json)"
        )
    logs = None
    if has_csv:
        parts = _read_field_dir(path)
        if not parts.valid_lines and (rosbuzz is None or rosbuzz.steps.empty):
            n = len(parts.path_of)
            if n == 0:
                raise LogError(
                    f"{path}: no usable field log (every <lat>-<lon>-<kind>-<id>.csv is "
                    "refused: see the warnings)"
                )
            raise LogError(
                f"{path}: no valid line in {n} field log file{'s' if n != 1 else ''} "
                f"({parts.unreadable} unreadable; the others empty or corrupt: see the "
                "warnings)"
            )
        logs = _assemble(parts, None, "truth")
    return RunData(directory=path, kind="field", field=logs, rosbuzz=rosbuzz)
