"""Run directories: what ``swarmlink run`` writes, streamed to disk as the run goes.

Layout of a run directory::

    scenario.toml        the resolved scenario (every field, overrides applied)
    truth.parquet        per step and robot: step, time_s, robot, x_m, y_m, z_m, lat, lon,
                         alive, lambda2_est; per step (repeated on its rows):
                         lambda2_true, components
    radio.parquet        per step and robot: transmitted, n_messages, payload_bytes,
                         frame_bytes, queue_length, queue_bytes, rejected_oversize,
                         dropped_queue_full, packets_received, messages_received,
                         links_attempted, links_delivered (this robot's packet, per
                         receiver in range: the channel's loss is the difference)
    links.parquet        per channel attempt: step, sender, receiver, distance_m, delivered
    field/               the four MessagePassing CSV logs per robot (SPEC §9)
    rosbuzz/             logger_<id>_0.log per robot
    summary.json         robots, steps, wall_s, steps_per_s, connected_fraction,
                         final_lambda2, lambda2_median_rel_error, delivery_ratio, …

Tables are written in row groups of ``chunk_steps`` steps, so memory stays bounded on
long runs, and everything already written stays readable if a run stops early
(``summary.json`` is written last: a run directory without it is an unfinished run).

Run directories never mix two runs (:func:`run_directory`): a run goes into a new or
empty folder; a folder that holds an earlier run is refused unless ``force``, and then
the new run is written beside it and swapped in only once it is complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from swarmlink.errors import RunDirError

__all__ = [
    "RUN_MARKERS",
    "ParquetStream",
    "check_run_directory",
    "is_run_directory",
    "run_directory",
    "write_summary",
]

#: Files whose presence makes a folder a run directory (scenario.toml comes first).
RUN_MARKERS = ("scenario.toml", "summary.json", "truth.parquet", "radio.parquet")


def is_run_directory(path: Path | str) -> bool:
    """Whether ``path`` is a folder holding (part of) a swarmlink run."""
    folder = Path(path)
    return folder.is_dir() and any((folder / name).is_file() for name in RUN_MARKERS)


def check_run_directory(out_dir: Path | str, *, force: bool = False) -> bool:
    """Raise :class:`RunDirError` if a run may not be written to ``out_dir``.

    Returns whether the run goes straight into ``out_dir`` (missing or empty) rather
    than replacing an earlier run (``force``). See :func:`run_directory`.
    """
    out = Path(out_dir)
    try:
        return _check(out, force)
    except OSError as exc:  # a name too long, a loop of links, …
        raise RunDirError(f"{out}: cannot use this path ({exc.strerror or exc})") from None


def _check(out: Path, force: bool) -> bool:
    if out.exists() and not out.is_dir():
        raise RunDirError(f"{out}: exists and is not a folder (choose another --out)")
    try:
        entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    except OSError as exc:
        raise RunDirError(f"{out}: cannot list the folder ({exc.strerror})") from None
    if not entries:
        for parent in out.absolute().parents:
            if parent.exists():
                if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
                    raise RunDirError(f"{out}: cannot create the folder in {parent}")
                break
        return True
    if not is_run_directory(out):
        shown = ", ".join(entries[:3]) + (", …" if len(entries) > 3 else "")
        raise RunDirError(
            f"{out}: the folder is not empty ({shown}) and holds no swarmlink run; "
            "choose another --out"
        )
    if not force:
        state = "a finished" if (out / "summary.json").is_file() else "an unfinished"
        raise RunDirError(
            f"{out}: holds {state} earlier run; pass --force to replace it, or choose another --out"
        )
    return False


@contextlib.contextmanager
def run_directory(out_dir: Path | str, *, force: bool = False) -> Iterator[Path]:
    """The folder a run writes into; the run directory ``out_dir`` never mixes two runs.

    * ``out_dir`` missing or empty: the run streams straight into it (what was written
      stays if the run stops early; ``summary.json`` comes last).
    * ``out_dir`` holds an earlier run: :class:`RunDirError` naming ``--force``; with
      ``force`` the run is written to a hidden sibling folder and swapped in by two
      renames once it is complete. If the run fails, the earlier run is left as it was.
    * ``out_dir`` is a file, or a non-empty folder that holds no run: RunDirError
      (swarmlink deletes only what it wrote).
    """
    out = Path(out_dir)
    if check_run_directory(out, force=force):
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunDirError(f"{out}: cannot create the folder ({exc.strerror})") from None
        yield out
        return
    stage = out.with_name(f".{out.name}.new-{os.getpid()}")
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    for leftover in (stage, old):
        if leftover.exists():
            shutil.rmtree(leftover)
    try:
        stage.mkdir()
    except OSError as exc:
        raise RunDirError(f"{stage}: cannot create the folder ({exc.strerror})") from None
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    os.rename(out, old)
    os.rename(stage, out)
    shutil.rmtree(old, ignore_errors=True)


class ParquetStream:
    """Appends column batches to one Parquet file, flushing every ``chunk_rows`` rows."""

    def __init__(self, path: Path, schema: pa.Schema, chunk_rows: int = 200_000) -> None:
        self.path = Path(path)
        self.schema = schema
        self.chunk_rows = int(chunk_rows)
        self._writer: pq.ParquetWriter | None = pq.ParquetWriter(self.path, schema)
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_rows = 0
        self.rows = 0

    def append(self, columns: dict[str, np.ndarray]) -> None:
        n = len(next(iter(columns.values())))
        if n == 0:
            return
        self._pending.append(columns)
        self._pending_rows += n
        if self._pending_rows >= self.chunk_rows:
            self.flush()

    def flush(self) -> None:
        if not self._pending or self._writer is None:
            return
        merged = {
            name: np.concatenate([part[name] for part in self._pending])
            for name in self.schema.names
        }
        table = pa.table(
            {name: pa.array(merged[name], type=self.schema.field(name).type) for name in merged},
            schema=self.schema,
        )
        self._writer.write_table(table)
        self.rows += table.num_rows
        self._pending.clear()
        self._pending_rows = 0

    def close(self) -> None:
        self.flush()
        if self._writer is not None:
            self._writer.close()
            self._writer = None


TRUTH_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("time_s", pa.float64()),
        ("robot", pa.int32()),
        ("x_m", pa.float64()),
        ("y_m", pa.float64()),
        ("z_m", pa.float64()),
        ("lat", pa.float64()),
        ("lon", pa.float64()),
        ("alive", pa.bool_()),
        ("lambda2_est", pa.float64()),
        ("estimate_valid", pa.bool_()),
        ("lambda2_true", pa.float64()),
        ("components", pa.int32()),
    ]
)

RADIO_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("robot", pa.int32()),
        ("transmitted", pa.bool_()),
        ("n_messages", pa.int32()),
        ("payload_bytes", pa.int32()),
        ("frame_bytes", pa.int32()),
        ("queue_length", pa.int32()),
        ("queue_bytes", pa.int32()),
        ("rejected_oversize", pa.int32()),
        ("dropped_queue_full", pa.int32()),
        ("packets_received", pa.int32()),
        ("messages_received", pa.int32()),
        ("links_attempted", pa.int32()),
        ("links_delivered", pa.int32()),
    ]
)

LINKS_SCHEMA = pa.schema(
    [
        ("step", pa.int32()),
        ("sender", pa.int32()),
        ("receiver", pa.int32()),
        ("distance_m", pa.float32()),
        ("delivered", pa.bool_()),
    ]
)


def write_summary(path: Path, summary: dict) -> None:
    """``summary.json`` with floats rounded for readability (NaN written as null)."""

    def clean(value):
        if isinstance(value, float | np.floating):
            return None if not np.isfinite(value) else round(float(value), 6)
        if isinstance(value, np.integer):
            return int(value)
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    Path(path).write_text(json.dumps(clean(summary), indent=2) + "\n", encoding="utf-8")
