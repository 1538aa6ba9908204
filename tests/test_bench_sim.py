"""The engine benchmark's rows (benchmarks/sim.py): keys kept, warm-up reported."""

import importlib.util
import subprocess
import sys
from pathlib import Path

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "sim.py"
_spec = importlib.util.spec_from_file_location("bench_sim", _PATH)
bench_sim = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_sim)


def test_a_row_keeps_its_keys_and_reports_the_warm_up():
    row = bench_sim.measure(10, 4, warmup=2)
    for key in ("robots", "steps_per_s", "ms_per_step", "peak_rss_mb", "ratio_to_floor",
                "floor_ms_per_step", "build_s"):  # fmt: skip
        assert key in row
    assert row["robots"] == 10 and row["steps"] == 4
    assert row["warmup_steps"] == 2 and row["warmup_s"] > 0
    # Below 20 000 robots the allocator is left alone.
    assert row["malloc_keeps_freed"] is False
    assert row["ratio_to_floor"] > 0


def test_a_negative_warm_up_is_refused():
    out = subprocess.run(
        [sys.executable, str(_PATH), "--warmup", "-1"], capture_output=True, text=True
    )
    assert out.returncode == 2
    assert "--warmup must be >= 0" in out.stderr
