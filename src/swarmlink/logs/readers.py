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
non-integer id or counter, a non-numeric value, a line for another robot), missing and
empty files, a counter that jumps or goes backwards, and robots whose counters started
at different moments (one warning per robot that started after the earliest one).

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
import re
import tomllib
import warnings
from bisect import bisect_left
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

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

_NUM = r"[-+]?\d+(?:\.\d*)?"
_FIELD_NAME = re.compile(
    rf"^(?P<lat>{_NUM})-(?P<lon>{_NUM})-(?P<kind>alg|rob|lej|tel)-(?P<id>\d+)\.csv$"
)
_LOOKS_FIELD = re.compile(r"-(alg|rob|lej|tel)-[^-]*\.csv$")
_ROSBUZZ_NAME = re.compile(r"^logger_(?P<id>\d+)_(?P<n>\d+)\.log$")
_INT = re.compile(r"^\d+$")
_SIGNED_INT = re.compile(r"^-?\d+$")
_FLOAT = re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")


class LogWarning(UserWarning):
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
    """Reports a file's bad lines: the first few one by one, then a count."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.count = 0

    def bad(self, line: int, reason: str) -> None:
        self.count += 1
        if self.count <= MAX_LINE_WARNINGS:
            _warn(reason, self.path, line)

    def close(self) -> None:
        if self.count > MAX_LINE_WARNINGS:
            _warn(f"{self.count - MAX_LINE_WARNINGS} more bad lines not shown", self.path)


def _lines(path: Path, issues: _Issues, complete_tail: re.Pattern[str] | None):
    """(line number, text) of a file's lines; a last line without newline is truncated.

    The unterminated last line is kept only when ``complete_tail`` matches its last
    field (e.g. a ``%f`` float with all six decimals): otherwise the write may have been
    cut, and a cut number still parses — it is dropped with a warning.
    """
    data = Path(path).read_bytes()
    if not data:
        return []
    raw = data.split(b"\n")
    terminated = raw[-1] == b""
    if terminated:
        raw.pop()
    out = []
    last = len(raw)
    for number, chunk in enumerate(raw, start=1):
        if chunk.endswith(b"\r"):
            chunk = chunk[:-1]
        try:
            text = chunk.decode("ascii")
        except UnicodeDecodeError:
            issues.bad(number, "non-ASCII bytes (corrupted line)")
            continue
        if "\x00" in text:
            issues.bad(number, "NUL bytes (corrupted line)")
            continue
        if number == last and not terminated:
            tail = text.rsplit(",", 1)[-1]
            if complete_tail is None or not complete_tail.match(tail):
                issues.bad(number, "last line has no newline: truncated write, ignored")
                continue
        out.append((number, text))
    return out


def _int(text: str, what: str) -> int:
    if not _INT.match(text):
        raise _BadLine(f"{what} {text!r} is not a non-negative integer")
    return int(text)


def _float(text: str, what: str) -> float:
    if not _FLOAT.match(text):
        raise _BadLine(f"{what} {text!r} is not a number")
    value = float(text)
    if not np.isfinite(value):
        raise _BadLine(f"{what} {text!r} is not finite")
    return value


def _counter(text: str) -> int:
    value = _float(text, "counter")
    if value < 0 or not value.is_integer():
        raise _BadLine(f"counter {text!r} is not a non-negative whole number")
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
    lat = _float(fields[2], "latitude")
    lon = _float(fields[3], "longitude")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise _BadLine(f"position ({lat}, {lon}) is not a latitude/longitude")
    return _own_id(fields[0], robot), _counter(fields[1]), lat, lon


def _parse_alg(fields: list[str], robot: int | None):
    if len(fields) != 3:
        raise _BadLine(f"alg line needs 3 fields (id,origin,value), has {len(fields)}")
    rid = _own_id(fields[0], robot)
    origin = _int(fields[1], "origin id")
    if origin == rid:
        raise _BadLine("origin is the receiver itself (robots do not log their own value)")
    return rid, origin, _float(fields[2], "value")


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
            raise _BadLine(f"distance {dist} is negative")
        entries.append((nid, dist, _float(rest[k + 2], "azimuth")))
    if len({e[0] for e in entries}) != len(entries):
        raise _BadLine("neighbour table lists an id twice")
    return rid, entries


_PARSERS = {"tel": _parse_tel, "alg": _parse_alg, "rob": _parse_rob, "lej": _parse_lej}


def _read_kind(kind: str, path: Path, robot: int | None):
    """Parsed rows of one field CSV file plus its issue counter (empty file: warning)."""
    path = Path(path)
    issues = _Issues(path)
    if robot is None:
        parsed = parse_field_log_name(path.name)
        robot = None if parsed is None else parsed[3]
    lines = _lines(path, issues, _TAIL_F6)
    if not lines and issues.count == 0:
        _warn("empty file (the robot never entered the experiment state?)", path)
    rows = []
    parse = _PARSERS[kind]
    for number, text in lines:
        try:
            rows.append((number, parse(text.split(","), robot)))
        except _BadLine as exc:
            issues.bad(number, str(exc))
    issues.close()
    return rows


def read_tel(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``tel`` log → columns ``robot, counter, lat, lon, line`` (counter before increment)."""
    rows = _read_kind("tel", Path(path), robot)
    return pd.DataFrame(
        {
            "robot": np.array([r[1][0] for r in rows], dtype=np.int64),
            "counter": np.array([r[1][1] for r in rows], dtype=np.int64),
            "lat": np.array([r[1][2] for r in rows], dtype=np.float64),
            "lon": np.array([r[1][3] for r in rows], dtype=np.float64),
            "line": np.array([r[0] for r in rows], dtype=np.int64),
        }
    )


def read_alg(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``alg`` log → ``robot, origin, value, line``: receiver, originator, its counter."""
    rows = _read_kind("alg", Path(path), robot)
    return pd.DataFrame(
        {
            "robot": np.array([r[1][0] for r in rows], dtype=np.int64),
            "origin": np.array([r[1][1] for r in rows], dtype=np.int64),
            "value": np.array([r[1][2] for r in rows], dtype=np.float64),
            "line": np.array([r[0] for r in rows], dtype=np.int64),
        }
    )


def read_rob(path: Path | str, robot: int | None = None) -> pd.DataFrame:
    """``rob`` log → ``robot, sender, counter, neighbors, n_listed, line``.

    ``counter`` is the receiver's own counter; ``neighbors`` the tuple of ids in the
    sender's ``secondhop`` list (its neighbour table), ``n_listed`` its length.
    """
    rows = _read_kind("rob", Path(path), robot)
    return pd.DataFrame(
        {
            "robot": np.array([r[1][0] for r in rows], dtype=np.int64),
            "sender": np.array([r[1][1] for r in rows], dtype=np.int64),
            "counter": np.array([r[1][2] for r in rows], dtype=np.int64),
            "neighbors": pd.Series([r[1][3] for r in rows], dtype=object),
            "n_listed": np.array([len(r[1][3]) for r in rows], dtype=np.int64),
            "line": np.array([r[0] for r in rows], dtype=np.int64),
        }
    )


def read_lej(path: Path | str, robot: int | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``lej`` log → (entries, lines).

    ``entries``: one row per neighbour-table entry, ``robot, line, neighbor, distance_m,
    azimuth_rad``. ``lines``: one row per valid line, ``robot, line, n_entries`` (lines
    with an empty table appear here only).
    """
    rows = _read_kind("lej", Path(path), robot)
    entries = [(r[1][0], r[0], *e) for r in rows for e in r[1][1]]
    ent = pd.DataFrame(
        {
            "robot": np.array([e[0] for e in entries], dtype=np.int64),
            "line": np.array([e[1] for e in entries], dtype=np.int64),
            "neighbor": np.array([e[2] for e in entries], dtype=np.int64),
            "distance_m": np.array([e[3] for e in entries], dtype=np.float64),
            "azimuth_rad": np.array([e[4] for e in entries], dtype=np.float64),
        }
    )
    lines = pd.DataFrame(
        {
            "robot": np.array([r[1][0] for r in rows], dtype=np.int64),
            "line": np.array([r[0] for r in rows], dtype=np.int64),
            "n_entries": np.array([len(r[1][1]) for r in rows], dtype=np.int64),
        }
    )
    return ent, lines


# -- discovery -------------------------------------------------------------------------


def parse_field_log_name(name: str) -> tuple[float, float, str, int] | None:
    """``(start_lat, start_lon, kind, robot)`` of a field log file name, or None.

    ``29.067806--13.662908-alg-24.csv`` → ``(29.067806, -13.662908, "alg", 24)``.
    """
    match = _FIELD_NAME.match(name)
    if match is None:
        return None
    return float(match["lat"]), float(match["lon"]), match["kind"], int(match["id"])


def discover_field_logs(directory: Path | str) -> pd.DataFrame:
    """Field log files of a directory: ``robot, kind, path, start_lat, start_lon, prefix``.

    A robot whose files carry several ``<lat>-<lon>`` prefixes (several starts in one
    folder) keeps the prefix with the most bytes; the others are reported and ignored. A
    missing kind is reported (one warning per robot and kind).
    """
    directory = Path(directory)
    rows = []
    for path in sorted(directory.glob("*.csv")):
        parsed = parse_field_log_name(path.name)
        if parsed is None:
            if _LOOKS_FIELD.search(path.name):
                _warn("not a <lat>-<lon>-<kind>-<id>.csv field log name; ignored", path)
            continue
        lat, lon, kind, rid = parsed
        prefix = path.name[: -len(f"-{kind}-{rid}.csv")]
        rows.append((rid, kind, path, lat, lon, prefix, path.stat().st_size))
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
    jumps = np.flatnonzero(np.diff(counter) != np.diff(line))
    for k in jumps[:MAX_LINE_WARNINGS]:
        _warn(
            f"counter jumps from {counter[k]} to {counter[k + 1]}",
            path,
            int(line[k + 1]),
        )


def _counter_base(tel: pd.DataFrame) -> int:
    """Counter of line 1 implied by the ``tel`` lines (0 for a complete log)."""
    if tel.empty:
        return 0
    return int(np.median(tel["counter"].to_numpy() - (tel["line"].to_numpy() - 1)))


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
        raise FileNotFoundError(f"{directory}: not a directory")
    files = discover_field_logs(directory)
    robots = tuple(sorted(int(r) for r in files["robot"].unique()))
    path_of = {
        (int(r), k): Path(p) for r, k, p in zip(files.robot, files.kind, files.path, strict=True)
    }
    tels, algs, robs, lejs, lej_lines, iters, place = [], [], [], [], [], [], []
    for rid in robots:
        tel = read_tel(path_of[rid, "tel"], rid) if (rid, "tel") in path_of else None
        if tel is not None:
            _check_tel(tel, path_of[rid, "tel"])
            tels.append(tel)
        base = _counter_base(tel) if tel is not None else 0
        rob = read_rob(path_of[rid, "rob"], rid) if (rid, "rob") in path_of else None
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
        alg = read_alg(path_of[rid, "alg"], rid) if (rid, "alg") in path_of else None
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
        if (rid, "lej") in path_of:
            ent, lines = read_lej(path_of[rid, "lej"], rid)
            lejs.append(ent.assign(iteration=base + ent["line"] - 1))
            lej_lines.append(lines.assign(iteration=base + lines["line"] - 1))
            if tel is not None and len(lines) and len(tel):
                n_tel = int(tel["line"].max())
                n_lej = int(lines["line"].max())
                if abs(n_tel - n_lej) > 1:
                    _warn(
                        f"lej has {n_lej} lines but tel has {n_tel}: one of them is "
                        "incomplete; lej line n is taken as tel line n",
                        path_of[rid, "lej"],
                        min(n_tel, n_lej) + 1,
                    )
        iters.append((rid, tel, rob, lej_lines[-1] if (rid, "lej") in path_of else None, base))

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
        directory=directory,
        robots=robots,
        files=files,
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
        if not _SIGNED_INT.match(head[k]):
            raise _BadLine(f"{what} {head[k]!r} is not an integer")
        ints[k] = int(head[k])
    for k, what in (
        (4, "robot count"),
        (5, "neighbour count"),
        (6, "incoming count"),
        (7, "message number"),
        (9, "outgoing size"),
    ):
        ints[k] = _int(head[k], what)
    lat, lon, alt = (_float(head[k], w) for k, w in ((1, "lat"), (2, "lon"), (3, "alt")))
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
                _float(f[1], "range"),
                _float(f[2], "bearing"),
                _float(f[3], "elevation"),
            )
        )
    pks = []
    base = _ROSBUZZ_HEAD + 4 * n_nb
    for k in range(n_in):
        f = fields[base + 5 * k : base + 5 * k + 5]
        for x, what in ((3, "sent_ns"), (4, "received_ns")):
            if not _SIGNED_INT.match(f[x]):
                raise _BadLine(f"packet {what} {f[x]!r} is not an integer")
        pks.append(
            (
                _int(f[0], "sender id"),
                _int(f[1], "message number"),
                _int(f[2], "size"),
                int(f[3]),
                int(f[4]),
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


def read_rosbuzz_log(path: Path | str, robot: int | None = None) -> RosbuzzLog:
    """One ``logger_<id>_<n>.log`` (see :class:`RosbuzzLog`; id and n from the name)."""
    path = Path(path)
    match = _ROSBUZZ_NAME.match(path.name)
    log_number = int(match["n"]) if match else 0
    if robot is None:
        if match is None:
            raise ValueError(f"{path}: not a logger_<id>_<n>.log name; pass robot=")
        robot = int(match["id"])
    issues = _Issues(path)
    lines = _lines(path, issues, _TAIL_F7)
    if not lines and issues.count == 0:
        _warn("empty file", path)
    steps, nbs, pks = [], [], []
    for number, text in lines:
        try:
            head, nb, pk = _parse_rosbuzz(text.split(","))
        except _BadLine as exc:
            issues.bad(number, str(exc))
            continue
        step = number - 1
        steps.append((step, *head, number))
        nbs.extend((step, *e) for e in nb)
        pks.extend((step, *p) for p in pk)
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
    """Every ``logger_<id>_<n>.log`` of a directory, concatenated (None if there is none)."""
    paths = sorted(
        Path(directory).glob("logger_*_*.log"),
        key=lambda p: (
            (int(m["id"]), int(m["n"])) if (m := _ROSBUZZ_NAME.match(p.name)) else (-1, -1)
        ),
    )
    logs = [read_rosbuzz_log(p) for p in paths if _ROSBUZZ_NAME.match(p.name)]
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
        if self.scenario and "loop_rate_hz" in self.scenario:
            return float(self.scenario["loop_rate_hz"])
        return 10.0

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


def is_run_dir(path: Path | str) -> bool:
    """Whether ``path`` looks like a ``swarmlink run`` directory."""
    path = Path(path)
    return any((path / name).exists() for name in ("summary.json", "truth.parquet"))


def _read_parquet(path: Path) -> pd.DataFrame | None:
    if not path.exists():
        return None
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # a run killed mid-write leaves a file without its footer
        _warn(f"unreadable Parquet file ({exc.__class__.__name__}: {exc}); ignored", path)
        return None


def align_tel_to_truth(tel: pd.DataFrame, truth: pd.DataFrame) -> pd.Series:
    """Truth step of each robot's counter 0, by matching logged and true positions.

    For every candidate start *s* (the ``tel`` counters must fit in the truth steps) the
    mean squared horizontal gap between ``tel`` (lat, lon) at counter *c* and the truth
    position at step *s + c* is computed; the minimum wins. Positions are compared in
    metres (equirectangular). Robots without ``tel`` rows or truth get NaN; a robot that
    never moves (no unique best start) gets NaN and a warning.
    """
    out = {}
    for rid, t in tel.groupby("robot"):
        tr = truth[truth["robot"] == rid].sort_values("step")
        if tr.empty:
            out[rid] = np.nan
            continue
        steps = tr["step"].to_numpy()
        lat_t = np.full(steps.max() + 1, np.nan)
        lon_t = np.full(steps.max() + 1, np.nan)
        lat_t[steps], lon_t[steps] = tr["lat"].to_numpy(), tr["lon"].to_numpy()
        counter = t["counter"].to_numpy()
        n_cand = lat_t.size - int(counter.max())
        if n_cand <= 0:
            out[rid] = np.nan
            continue
        pick = np.linspace(0, counter.size - 1, min(counter.size, 600)).astype(np.int64)
        c = counter[pick]
        lat, lon = t["lat"].to_numpy()[pick], t["lon"].to_numpy()[pick]
        cand = np.arange(n_cand)
        cos = np.cos(np.radians(np.nanmean(lat_t)))
        err = np.empty(n_cand)
        for lo in range(0, n_cand, 256):
            idx = cand[lo : lo + 256, None] + c[None, :]
            dn = (lat_t[idx] - lat) * (np.pi / 180 * 6_371_000.0)
            de = (lon_t[idx] - lon) * (np.pi / 180 * 6_371_000.0 * cos)
            err[lo : lo + 256] = np.nanmean(dn**2 + de**2, axis=1)
        best = int(np.nanargmin(err))
        if np.sum(err <= err[best] + 1e-9) > 1:
            _warn(f"robot {rid} never moves: its tel log cannot be aligned on the truth")
            out[rid] = np.nan
        else:
            out[rid] = float(best)
    series = pd.Series(out, dtype=np.float64)
    series.index.name = "robot"
    return series


def load_run(run_dir: Path | str) -> RunData:
    """Read a ``swarmlink run`` directory (missing parts are None; see :class:`RunData`)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: not a directory")
    scenario = summary = None
    if (run_dir / "scenario.toml").exists():
        try:
            scenario = tomllib.loads((run_dir / "scenario.toml").read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            _warn(f"unreadable scenario ({exc}); ignored", run_dir / "scenario.toml")
    if (run_dir / "summary.json").exists():
        try:
            summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            _warn(f"unreadable summary ({exc}); ignored", run_dir / "summary.json")
    truth = _read_parquet(run_dir / "truth.parquet")
    radio = _read_parquet(run_dir / "radio.parquet")
    links = _read_parquet(run_dir / "links.parquet")
    field_logs = None
    field_dir = run_dir / "field"
    if field_dir.is_dir():
        start = None
        if truth is not None:
            with warnings.catch_warnings():
                # The tel files are read again (and reported) by load_field_logs.
                warnings.simplefilter("ignore", LogWarning)
                files = discover_field_logs(field_dir)
                tel = _concat(
                    [
                        read_tel(p, int(r))
                        for r, k, p in zip(files.robot, files.kind, files.path, strict=True)
                        if k == "tel"
                    ],
                    "tel",
                )
            start = align_tel_to_truth(tel, truth) if len(tel) else None
        field_logs = load_field_logs(field_dir, start_steps=start, start_source="truth")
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


def load(path: Path | str) -> RunData:
    """A run directory, or a plain directory of field CSV logs (and ROSBuzz logs).

    Field logs alone (real drone logs: no truth) give ``kind = "field"``; ROSBuzz logs
    are looked for in the same folder and in a ``rosbuzz/`` subfolder.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: not a directory")
    if is_run_dir(path):
        return load_run(path)
    has_csv = any(parse_field_log_name(p.name) for p in path.glob("*.csv"))
    rosbuzz = load_rosbuzz_dir(path)
    if rosbuzz is None and (path / "rosbuzz").is_dir():
        rosbuzz = load_rosbuzz_dir(path / "rosbuzz")
    if not has_csv and rosbuzz is None:
        raise FileNotFoundError(
            f"{path}: no run directory (summary.json, truth.parquet), no "
            "<lat>-<lon>-<kind>-<id>.csv field logs and no logger_<id>_<n>.log files"
        )
    logs = load_field_logs(path) if has_csv else None
    return RunData(directory=path, kind="field", field=logs, rosbuzz=rosbuzz)
