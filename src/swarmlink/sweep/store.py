"""A sweep's folder: the results as a Parquet dataset, and a manifest.

Layout of ``OUT/``::

    manifest.json        the spec (its text and hash), swarmlink's version, every run's
                         key / point / seed, counts done and failed, the executors used
    results/part-*.parquet   result rows, one file per flush (a dataset: read the folder)
    report/              written by swarmlink.sweep.report

Rows are flushed every ``flush_every`` finished runs, every ``flush_after_s`` seconds and
when the sweep stops for any reason (an interrupt included); a part file is written to a
temporary name and renamed, so a part is either whole or absent. The manifest is
replaced the same way. Resuming reads every part: a run whose key has an ``ok`` row is
skipped, a failed one is run again. A run killed before its part was written (SIGKILL
of the driver) is simply run again.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from swarmlink.errors import SweepError

__all__ = ["ResultStore", "read_manifest", "read_results"]

MANIFEST = "manifest.json"
RESULTS = "results"


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def read_manifest(out_dir: Path) -> dict[str, Any]:
    """The manifest of the sweep folder ``out_dir`` (SweepError if there is none)."""
    path = Path(out_dir) / MANIFEST
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepError(f"{out_dir}: not a sweep folder (no {MANIFEST})") from None
    except (OSError, ValueError) as exc:
        raise SweepError(f"{path}: unreadable manifest ({exc})") from None


def read_results(out_dir: Path, *, current_only: bool = True, columns: list[str] | None = None):
    """All rows of the sweep folder as a pandas DataFrame, one per run (latest row wins).

    ``current_only`` keeps the runs the manifest lists (a spec edited between resumes
    may leave rows of runs it no longer has). ``columns``: read only these (``run_key``,
    ``point_index`` and ``seed_index`` are always read).
    """
    import pandas as pd

    folder = Path(out_dir) / RESULTS
    parts = sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []
    if not parts:
        return pd.DataFrame()
    try:
        # Parts written by different versions may differ in columns: read their union.
        schema = pa.unify_schemas([pq.read_schema(p) for p in parts])
        dataset = ds.dataset([str(p) for p in parts], schema=schema, format="parquet")
        if columns is not None:
            columns = list(dict.fromkeys(["run_key", "point_index", "seed_index", *columns]))
        table = dataset.to_table(columns=columns)
    except (OSError, pa.ArrowInvalid) as exc:
        raise SweepError(f"{folder}: unreadable results ({exc})") from None
    frame = table.to_pandas()
    # Parts are numbered in write order: the last row of a key is its latest attempt.
    frame = frame.drop_duplicates("run_key", keep="last")
    if current_only:
        keys = {r["run_key"] for r in read_manifest(out_dir).get("runs", [])}
        frame = frame[frame["run_key"].isin(keys)]
    return frame.sort_values(["point_index", "seed_index"]).reset_index(drop=True)


class ResultStore:
    """Appends result rows to ``OUT/results`` in flushed parts and keeps the manifest."""

    def __init__(
        self,
        out_dir: Path,
        schema: pa.Schema,
        manifest: dict[str, Any],
        *,
        flush_every: int = 20,
        flush_after_s: float = 30.0,
    ) -> None:
        self.out = Path(out_dir)
        self.schema = schema
        self.manifest = manifest
        self.flush_every = flush_every
        self.flush_after_s = flush_after_s
        self.buffer: list[dict[str, Any]] = []
        self.last_flush = time.monotonic()
        try:
            (self.out / RESULTS).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SweepError(f"{self.out}: cannot create the sweep folder ({exc})") from None
        existing = sorted((self.out / RESULTS).glob("part-*.parquet"))
        self.next_part = 1 + max((int(p.stem.split("-")[1]) for p in existing), default=-1)
        self.write_manifest()

    def finished_keys(self) -> set[str]:
        """Keys of runs that already have an ``ok`` row (what a resume skips)."""
        # Only two columns: a resume must not load every finished run's time series.
        frame = read_results(self.out, current_only=False, columns=["status"])
        if frame.empty:
            return set()
        return set(frame.loc[frame["status"] == "ok", "run_key"])

    def add(self, row: dict[str, Any]) -> None:
        self.buffer.append(row)
        if (
            len(self.buffer) >= self.flush_every
            or time.monotonic() - self.last_flush >= self.flush_after_s
        ):
            self.flush()

    def _column(self, field: pa.Field) -> list[Any]:
        values = [row.get(field.name) for row in self.buffer]
        if pa.types.is_string(field.type):
            values = [v if v is None or isinstance(v, str) else json.dumps(v) for v in values]
        elif pa.types.is_floating(field.type):
            values = [math.nan if v is None else float(v) for v in values]
        return values

    def flush(self) -> None:
        """Write the buffered rows as one new part file (atomically)."""
        self.last_flush = time.monotonic()
        if not self.buffer:
            return
        table = pa.table(
            {f.name: pa.array(self._column(f), type=f.type) for f in self.schema},
            schema=self.schema,
        )
        path = self.out / RESULTS / f"part-{self.next_part:05d}.parquet"
        tmp = path.with_name(f".{path.name}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        self.next_part += 1
        self.buffer.clear()

    def write_manifest(self) -> None:
        self.manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        data = json.dumps(self.manifest, indent=1, sort_keys=False, default=str)
        _atomic_write(self.out / MANIFEST, data.encode("utf-8"))

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.write_manifest()
