"""The second-core benchmark (benchmarks/threads.py): rows and their keys."""

import importlib.util
import subprocess
import sys
from pathlib import Path

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "threads.py"
_spec = importlib.util.spec_from_file_location("bench_threads", _PATH)
bench_threads = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_threads)


def test_a_row_times_every_configuration():
    row = bench_threads.measure(1000, 6, warmup=2)
    assert row["robots"] == 1000 and row["steps_each"] == 2 and row["pairs_thread"]
    for config in bench_threads.CONFIGS:
        assert row[f"ms_per_step_{config}"] > 0
    assert row["speedup_two"] == row["ms_per_step_one"] / row["ms_per_step_two"]
    assert -1 < row["pairs_thread_saves"] < 1


def test_too_few_steps_are_refused():
    out = subprocess.run(
        [sys.executable, str(_PATH), "--steps", "2"], capture_output=True, text=True
    )
    assert out.returncode == 2 and "--steps must be >= 3" in out.stderr
