"""Sweeps over scenario fields × seeds on a process pool or Dask, and gain tuning.

* :mod:`~swarmlink.sweep.spec` — the TOML spec (grid / points / random × seeds);
* :mod:`~swarmlink.sweep.runner` — one run as a pure function → one result row;
* :mod:`~swarmlink.sweep.metrics` — survival, time to first split, λ2 and articulation
  points over time, coverage, energy;
* :mod:`~swarmlink.sweep.executors` — local process pool, Dask (LocalCluster or address);
* :mod:`~swarmlink.sweep.store` — Parquet dataset + manifest, resumable;
* :mod:`~swarmlink.sweep.driver` — :func:`run_sweep`;
* :mod:`~swarmlink.sweep.report` — tables, figures and a report of a sweep folder;
* :mod:`~swarmlink.sweep.tune` — Optuna multi-objective tuning (``swarmlink tune``).
"""

from swarmlink.sweep.driver import SweepInterrupted, SweepResult, run_sweep
from swarmlink.sweep.spec import RunPoint, SweepSpec, expand, list_shipped_specs, load_spec
from swarmlink.sweep.store import read_manifest, read_results

__all__ = [
    "RunPoint",
    "SweepInterrupted",
    "SweepResult",
    "SweepSpec",
    "expand",
    "list_shipped_specs",
    "load_spec",
    "read_manifest",
    "read_results",
    "run_sweep",
]
