"""Peak memory of ``analyze`` on mutated copies of a 30 s field-study log set (issue 8).

Requirement: at most 1.5 GB on any mutated copy. The log set is simulated once
(``field-study``, ``duration_s=30``: 3 drones, ~5 400 lines); every case copies it (the
``field/`` folder alone, or the whole run directory), applies its mutation and runs
``analyze`` in a fresh ``python`` process, whose peak RSS ``os.wait4`` reports. The
worst cases named in the issue come first (counter jumps of 10¹² and 3·10⁸, 20-digit
ids in fields and file names, a 100 MB line), then ``--random N`` cases drawn with the
mutations of ``tests/test_fuzz_logs.py``. The peak is the child's ``VmHWM`` (its own
high-water mark; ``ru_maxrss`` from ``wait4`` is also reported, but on Linux it includes
the parent's resident pages at the fork).

    python benchmarks/fuzz_logs_memory.py                 # the named worst cases
    python benchmarks/fuzz_logs_memory.py --random 40     # and 40 random mutations
    python benchmarks/fuzz_logs_memory.py --figures       # analyse with the figures too
    python benchmarks/fuzz_logs_memory.py --json out.json # the table as JSON too

Outcome per case: ``ok`` (exit 0), ``error`` (a one-line SwarmlinkError: exit 2),
``CRASH`` (any other exception), ``TIMEOUT``. The script exits 1 if a case crashed, timed
out or went over the limit.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

LIMIT_MB = 1500.0
TIMEOUT_S = 300.0
ROOT = Path(__file__).resolve().parents[1]

#: The child: analyze, then its own peak RSS. VmHWM is the high-water mark of the
#: child's own address space; getrusage's ru_maxrss would also count the parent's pages
#: at the fork (Linux keeps maxrss across exec), i.e. this script's ~230 MB.
_CHILD = """
import atexit, sys, warnings

def _hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            print("__vmhwm_kb__", line.split()[1], file=sys.stderr)

atexit.register(_hwm)
warnings.simplefilter("ignore")
from swarmlink.analysis import analyze
from swarmlink.errors import SwarmlinkError
try:
    analyze(sys.argv[1], sys.argv[2], make_figures=sys.argv[3] == "1")
except SwarmlinkError as exc:
    print("error:", exc, file=sys.stderr)
    sys.exit(2)
"""


def build_base(folder: Path) -> Path:
    """The 30 s field study's run directory (simulated once, ~3 s)."""
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    run = folder / "base"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_scenario(load_scenario("field-study", ["duration_s=30"]), run, progress=False)
    return run


# -- the named worst cases -----------------------------------------------------------------


def _file(folder: Path, kind: str, k: int = 0) -> Path:
    return sorted(folder.glob(f"*-{kind}-*.csv"))[k]


def _edit(path: Path, line: int, edit: Callable[[list[str]], list[str]]) -> None:
    lines = path.read_text().splitlines(keepends=True)
    fields = lines[line].rstrip("\n").split(",")
    lines[line] = ",".join(edit(fields)) + "\n"
    path.write_text("".join(lines))


def _set(kind: str, slot: int, value: str, line: int = 50):
    def mutate(folder: Path) -> None:
        def edit(f):
            f[slot] = value
            return f

        _edit(_file(folder, kind), line, edit)

    return mutate


def _jump(kind: str, amount: int, line: int = 50, last: bool = False):
    slot = 1 if kind == "tel" else 2

    def mutate(folder: Path) -> None:
        path = _file(folder, kind)
        n = len(path.read_text().splitlines())

        def edit(f):
            f[slot] = f"{float(f[slot]) + amount:f}"
            return f

        _edit(path, n - 1 if last else line, edit)

    return mutate


def _every_line(kind: str, slot: int, value: str):
    def mutate(folder: Path) -> None:
        for path in folder.glob(f"*-{kind}-*.csv"):
            lines = path.read_text().splitlines()
            out = []
            for text in lines:
                f = text.split(",")
                if len(f) > slot:
                    f[slot] = value
                out.append(",".join(f))
            path.write_text("\n".join(out) + "\n")

    return mutate


def _rename_id(new_id: str):
    def mutate(folder: Path) -> None:
        for path in folder.glob("*-24.csv"):
            path.rename(path.with_name(path.name[: -len("24.csv")] + f"{new_id}.csv"))

    return mutate


def _long_line(size: int, newline: bool = True, pattern: bytes = b"24,25,1.000000,"):
    def mutate(folder: Path) -> None:
        path = _file(folder, "alg")
        data = path.read_bytes()
        with open(path, "wb") as handle:
            handle.write(data[: len(data) // 2].rsplit(b"\n", 1)[0] + b"\n")
            chunk = (pattern * ((1 << 20) // len(pattern) + 1))[: 1 << 20]
            for _ in range(size // len(chunk)):
                handle.write(chunk)
            if newline:
                handle.write(b"\n" + data[len(data) // 2 :].split(b"\n", 1)[-1])

    return mutate


def _many_short_lines(size: int):
    def mutate(folder: Path) -> None:
        with open(_file(folder, "rob"), "ab") as handle:
            line = b"24,12345678901234567890,1.000000,,,1\n"
            block = line * ((1 << 20) // len(line))
            for _ in range(size // len(block)):
                handle.write(block)

    return mutate


def _repeated_lines(kind: str, size: int):
    """The file's own (valid) lines repeated until it is ``size`` bytes long."""

    def mutate(folder: Path) -> None:
        path = _file(folder, kind)
        data = path.read_bytes()
        with open(path, "ab") as handle:
            for _ in range(size // len(data)):
                handle.write(data)

    return mutate


def _dup_tel(folder: Path) -> None:
    path = _file(folder, "tel")
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(50, lines[49])
    path.write_text("".join(lines))


def _dir_csv(folder: Path) -> None:
    path = _file(folder, "lej")
    path.unlink()
    path.mkdir()
    (folder / "1.000000-2.000000-alg-7.csv").mkdir()


def _bytes_into(data: bytes):
    def mutate(folder: Path) -> None:
        path = _file(folder, "rob")
        lines = path.read_bytes().splitlines(keepends=True)
        for k in range(10, len(lines), 37):
            lines[k] = lines[k][:5] + data + lines[k][5:]
        path.write_bytes(b"".join(lines))

    return mutate


def _truth_step(run: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(run / "truth.parquet")
    step = table.column("step").to_numpy().copy()
    step[-1] = 2**31 - 1
    table = table.set_column(table.schema.get_field_index("step"), "step", pa.array(step))
    pq.write_table(table, run / "truth.parquet")


def _truth_flip(run: Path) -> None:
    path = run / "truth.parquet"
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    for k in rng.integers(0, len(data), 40):
        data[int(k)] ^= 0xFF
    path.write_bytes(bytes(data))


def _all_at_once(folder: Path) -> None:
    for mutate in (
        _jump("tel", 10**12),
        _jump("rob", 3 * 10**8, line=80),
        _set("alg", 1, "12345678901234567890"),
        _set("lej", 2, "12345678901234567890", line=60),
        _dup_tel,
        _bytes_into(b"\x00\xff"),
        _long_line(100 * 10**6),
    ):
        mutate(folder)


#: (name, target "field" or "run", mutation of the field folder or of the run directory)
NAMED: list[tuple[str, str, Callable | None]] = [
    ("clean logs", "field", None),
    ("clean run directory", "run", None),
    ("tel counter +10^12", "field", _jump("tel", 10**12)),
    ("tel counter +3*10^8", "field", _jump("tel", 3 * 10**8)),
    ("tel counter +10^6", "field", _jump("tel", 10**6)),
    ("tel counter +10^12 (run dir)", "run", _jump("tel", 10**12)),
    ("tel counter +1000, last line", "field", _jump("tel", 1000, last=True)),
    ("rob counter +10^12", "field", _jump("rob", 10**12)),
    ("rob counter +3*10^8", "field", _jump("rob", 3 * 10**8)),
    ("rob counter +1000, last line", "field", _jump("rob", 1000, last=True)),
    ("every tel counter 2^24", "field", _every_line("tel", 1, f"{2**24:f}")),
    ("20 digits: tel counter", "field", _set("tel", 1, "12345678901234567890.000000")),
    ("20 digits: tel latitude", "field", _set("tel", 2, "12345678901234567890")),
    ("20 digits: alg origin", "field", _set("alg", 1, "12345678901234567890")),
    ("20 digits: alg value", "field", _set("alg", 2, "12345678901234567890.000000")),
    ("20 digits: rob sender", "field", _set("rob", 1, "12345678901234567890")),
    ("20 digits: rob listed id", "field", _set("rob", 5, "12345678901234567890")),
    ("20 digits: lej neighbour", "field", _set("lej", 2, "12345678901234567890")),
    ("20 digits: lej distance", "field", _set("lej", 3, "12345678901234567890")),
    ("20 digits: every alg origin", "field", _every_line("alg", 1, "12345678901234567890")),
    ("id 2^31-1: every alg origin", "field", _every_line("alg", 1, str(2**31 - 1))),
    ("20-digit robot id in file names", "field", _rename_id("12345678901234567890")),
    ("robot id 2^31-1 in file names", "field", _rename_id(str(2**31 - 1))),
    ("100 MB line", "field", _long_line(100 * 10**6)),
    ("100 MB line of digits", "field", _long_line(100 * 10**6, pattern=b"9")),
    ("100 MB line, no newline (file end)", "field", _long_line(100 * 10**6, newline=False)),
    ("100 MB of short bad lines", "field", _many_short_lines(100 * 10**6)),
    ("alg repeated to 100 MB (valid lines)", "field", _repeated_lines("alg", 100 * 10**6)),
    ("tel repeated to 100 MB", "field", _repeated_lines("tel", 100 * 10**6)),
    ("rob repeated to 100 MB", "field", _repeated_lines("rob", 100 * 10**6)),
    ("duplicated tel line", "field", _dup_tel),
    ("directories named like CSVs", "field", _dir_csv),
    ("NUL bytes", "field", _bytes_into(b"\x00")),
    ("non-UTF-8 bytes", "field", _bytes_into(b"\xff\xfe")),
    ("nan in tel latitudes", "field", _every_line("tel", 2, "nan")),
    ("truth step 2^31-1 (run dir)", "run-only", _truth_step),
    ("truth.parquet bytes flipped", "run-only", _truth_flip),
    ("everything at once", "field", _all_at_once),
]


# -- running -------------------------------------------------------------------------------


def analyse(target: Path, out: Path, figures: bool) -> dict:
    """Run analyze in a child process: exit code, wall time, peak RSS (MB)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(target), str(out), "1" if figures else "0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
    )
    timed_out = False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() - start > TIMEOUT_S:
            proc.send_signal(signal.SIGKILL)
            timed_out = True
        time.sleep(0.02)
    wall = time.perf_counter() - start
    stderr = proc.stderr.read().decode("utf-8", "replace") if proc.stderr else ""
    hwm_kb = None
    kept = []
    for line in stderr.splitlines():
        if line.startswith("__vmhwm_kb__"):
            hwm_kb = int(line.split()[1])
        else:
            kept.append(line)
    stderr = "".join(f"{line}\n" for line in kept)
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code  # reaped by wait4 above
    outcome = (
        "TIMEOUT"
        if timed_out
        else "ok"
        if code == 0
        else "error"
        if code == 2 and stderr.count("\n") == 1
        else "CRASH"
    )
    detail = stderr.strip().splitlines()[-1] if stderr.strip() else ""
    return {
        "outcome": outcome,
        "exit": code,
        "wall_s": round(wall, 2),
        # VmHWM of the child; ru_maxrss (an upper bound) if it died before reporting.
        "peak_rss_mb": round((hwm_kb if hwm_kb is not None else usage.ru_maxrss) / 1024, 1),
        "ru_maxrss_mb": round(usage.ru_maxrss / 1024, 1),
        "detail": detail[:160],
    }


def _random_cases(n: int, seed0: int = 100):
    spec = importlib.util.spec_from_file_location(
        "fuzz_mutations", ROOT / "tests" / "test_fuzz_logs.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for seed in range(seed0, seed0 + n):
        rng = np.random.default_rng(seed)
        target = "run" if rng.random() < 0.3 else "field"
        chosen = [
            module.MUTATIONS[int(k)]
            for k in rng.integers(len(module.MUTATIONS), size=int(rng.integers(1, 4)))
        ]

        def mutate(folder, rng=rng, chosen=chosen, target=target):
            run = folder.parent if target == "run" else None
            for m in chosen:
                m(rng, folder, run)

        name = f"random {seed}: " + "+".join(m.__name__ for m in chosen)
        yield name, target, mutate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--random", type=int, default=0, help="random fuzz cases to add")
    parser.add_argument("--figures", action="store_true", help="analyse with the figures")
    parser.add_argument("--json", type=Path, help="write the results as JSON here")
    parser.add_argument("--only", help="run only the named cases containing this text")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fuzzmem-"))
    try:
        base = build_base(work)
        cases = list(NAMED) + list(_random_cases(args.random))
        if args.only:
            cases = [c for c in cases if args.only in c[0]]
        results = []
        print(f"{'case':44s} {'target':6s} {'outcome':8s} {'peak MB':>8s} {'wall s':>7s}  detail")
        for k, (name, target, mutate) in enumerate(cases):
            case = work / f"case{k}"
            shutil.copytree(base, case / "run")
            folder = case / "run" / "field"
            if target == "run-only":
                mutate(case / "run")
                analysed = case / "run"
            else:
                if mutate is not None:
                    mutate(folder)
                analysed = case / "run" if target == "run" else folder
            row = {"case": name, "target": target.replace("-only", "")}
            row.update(analyse(analysed, case / "out", args.figures))
            results.append(row)
            print(
                f"{name[:44]:44s} {row['target']:6s} {row['outcome']:8s} "
                f"{row['peak_rss_mb']:8.1f} {row['wall_s']:7.2f}  {row['detail'][:70]}",
                flush=True,
            )
            shutil.rmtree(case, ignore_errors=True)
        peak = max(results, key=lambda r: r["peak_rss_mb"])
        print(f"\nhighest peak: {peak['peak_rss_mb']} MB ({peak['case']}); limit {LIMIT_MB} MB")
        if args.json:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
        bad = [
            r
            for r in results
            if r["outcome"] in ("CRASH", "TIMEOUT") or r["peak_rss_mb"] > LIMIT_MB
        ]
        for r in bad:
            print(f"FAILED: {r['case']}: {r['outcome']}, {r['peak_rss_mb']} MB: {r['detail']}")
        return 1 if bad else 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
