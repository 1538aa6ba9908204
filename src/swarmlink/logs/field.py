"""Writers for the field study's log formats (SPEC §9).

Per robot, the MIST Lab ``MessagePassing`` scripts write four CSV files named
``<lat>-<lon>-{alg,rob,lej,tel}-<id>.csv`` (start latitude/longitude with ``%f``, so a
negative longitude gives a double minus), and ROSBuzz writes a per-step
``logger_<id>_<n>.log``. Buzz numbers are 32-bit floats printed with ``%f``: values are
rounded through ``float32`` before formatting, exactly as on the robots.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np

__all__ = [
    "FIELD_LOG_KINDS",
    "MAX_ROBOT_ID",
    "FieldLogWriter",
    "RosbuzzLogWriter",
    "alg_line",
    "buzz_float",
    "field_log_name",
    "lej_line",
    "rob_line",
    "secondhop_value",
    "tel_line",
]

FIELD_LOG_KINDS = ("alg", "rob", "lej", "tel")
#: Largest robot id a log name may carry (Buzz ids are 32-bit; the readers refuse more).
MAX_ROBOT_ID = 2**31 - 1


def buzz_float(value: float) -> str:
    """A Buzz float as the field scripts log it: float32, ``%f``."""
    return f"{float(np.float32(value)):f}"


def field_log_name(start_lat_deg: float, start_lon_deg: float, kind: str, robot_id: int) -> str:
    """``<lat>-<lon>-<kind>-<id>.csv`` with ``%f`` lat/lon (negative lon → ``--``)."""
    if kind not in FIELD_LOG_KINDS:
        raise ValueError(f"kind must be one of {FIELD_LOG_KINDS}, got {kind!r}")
    if not 0 <= int(robot_id) <= MAX_ROBOT_ID:
        raise ValueError(f"robot id must be 0 to {MAX_ROBOT_ID} (32-bit), got {robot_id}")
    if not (-90 <= start_lat_deg <= 90 and -180 <= start_lon_deg <= 180):
        raise ValueError(f"({start_lat_deg}, {start_lon_deg}) is not a latitude/longitude")
    return f"{start_lat_deg:f}-{start_lon_deg:f}-{kind}-{int(robot_id)}.csv"


def tel_line(robot_id: int, counter: float, lat_deg: float, lon_deg: float) -> str:
    """``id,counter,lat,lon`` (counter before its increment)."""
    return f"{robot_id},{buzz_float(counter)},{buzz_float(lat_deg)},{buzz_float(lon_deg)}"


def alg_line(robot_id: int, origin_id: int, value: float) -> str:
    """``id,k,value``: robot ``id`` received origin ``k``'s counter ``value``."""
    return f"{robot_id},{origin_id},{buzz_float(value)}"


def secondhop_value(neighbor_ids: Iterable[int]) -> str:
    """The ``secondhop`` string: ``","`` then ``",<rid>"`` per neighbour (``",,25,26"``)."""
    return "," + "".join(f",{int(n)}" for n in neighbor_ids)


def rob_line(robot_id: int, sender_id: int, own_counter: float, value: str) -> str:
    """``id,k,<own counter>,<value>``: robot ``id`` received ``k``'s neighbour list."""
    return f"{robot_id},{sender_id},{buzz_float(own_counter)},{value}"


def lej_line(
    robot_id: int,
    neighbor_ids: Sequence[int],
    distances_m: Sequence[float],
    azimuths_rad: Sequence[float],
) -> str:
    """``neighof,<id>`` then ``,<rid>,<distance>,<azimuth>`` per neighbour-table entry."""
    parts = [f"neighof,{robot_id}"]
    for rid, dist, azi in zip(neighbor_ids, distances_m, azimuths_rad, strict=True):
        parts.append(f"{int(rid)},{buzz_float(dist)},{buzz_float(azi)}")
    return ",".join(parts)


class FieldLogWriter:
    """Streams the four MessagePassing CSV files of one run, for every robot.

    The field scripts create a robot's files when it enters the experiment state, named
    after its position at that moment: call :meth:`start` then (it is idempotent), and
    :meth:`write` afterwards. :meth:`close` (or the context manager) flushes everything
    and creates empty files, named after their last known position, for robots that
    never started — nothing already written is lost if a run stops early.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._files: dict[tuple[str, int], TextIO] = {}
        self._names: dict[tuple[str, int], Path] = {}

    def start(self, robot_id: int, lat_deg: float, lon_deg: float) -> None:
        """Name (and create) robot ``robot_id``'s four files after its start position."""
        rid = int(robot_id)
        if ("alg", rid) in self._names:
            return
        lat, lon = float(np.float32(lat_deg)), float(np.float32(lon_deg))
        for kind in FIELD_LOG_KINDS:
            path = self.directory / field_log_name(lat, lon, kind, rid)
            self._names[kind, rid] = path
            self._files[kind, rid] = open(path, "w", encoding="ascii")

    def started(self, robot_id: int) -> bool:
        return ("alg", int(robot_id)) in self._names

    def path(self, kind: str, robot_id: int) -> Path:
        return self._names[kind, int(robot_id)]

    def write(self, kind: str, robot_id: int, line: str) -> None:
        handle = self._files.get((kind, int(robot_id)))
        if handle is None:
            raise KeyError(f"robot {robot_id} has not started logging (call start first)")
        handle.write(line)
        handle.write("\n")

    def close(self) -> None:
        for handle in self._files.values():
            handle.close()
        self._files.clear()

    def __enter__(self) -> FieldLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RosbuzzLogWriter:
    """ROSBuzz-style per-step log ``logger_<id>_<n>.log``, one file per robot.

    Each line: ``time_ns,lat,lon,alt,robot_count,neighbor_count,incoming_count,
    out_msg_number,send_time_ns,out_size,state`` then ``,id,range,bearing,elevation`` per
    neighbour, then ``,sender,msg_number,size,sent_ns,received_ns`` per received packet.
    """

    def __init__(self, directory: Path, robot_ids: Sequence[int], log_number: int = 0) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._files = {
            int(rid): open(
                self.directory / f"logger_{int(rid)}_{log_number}.log", "w", encoding="ascii"
            )
            for rid in robot_ids
        }

    def write(
        self,
        robot_id: int,
        head: Sequence[object],
        neighbors: Iterable[Sequence[object]] = (),
        packets: Iterable[Sequence[object]] = (),
    ) -> None:
        fields = [_fmt(v) for v in head]
        for row in neighbors:
            fields.extend(_fmt(v) for v in row)
        for row in packets:
            fields.extend(_fmt(v) for v in row)
        self._files[int(robot_id)].write(",".join(fields) + "\n")

    def close(self) -> None:
        for handle in self._files.values():
            handle.close()

    def __enter__(self) -> RosbuzzLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt(value: object) -> str:
    if isinstance(value, (int, np.integer, str)):
        return str(value)
    return f"{float(value):.7f}"
