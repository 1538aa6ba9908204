"""Seeded fuzzing of ``analyze`` on mutated field logs (issue 8).

A small simulated field study (10 s, 3 drones) is written once per session; every case
copies it (the field folder alone, or the whole run directory), applies one to three
mutations drawn by ``numpy.random.default_rng(seed)`` and analyses the copy. Whatever
the mutation, ``analyze`` must

* return, or raise a :class:`~swarmlink.errors.SwarmlinkError` — no other exception;
* finish in :data:`CASE_TIME_LIMIT_S` (a hang shows up as a failed case, not a stuck run:
  each case is timed, and the inputs are kilobytes, so seconds are already suspicious);
* give results without a single inf (tables, Table I, summary), and a metrics.json that
  is strict JSON;
* raise no warning but :class:`~swarmlink.logs.readers.LogWarning` (a numpy
  RuntimeWarning such as "Mean of empty slice" is a bug), each naming its file;
* for a mutation that surely breaks one known line, name that file and line.

The default run has :data:`DEFAULT_CASES` cases; ``python -m pytest -m fuzz
tests/test_fuzz_logs.py`` runs :data:`LONG_CASES` more, with figures for some of them
and a 100 MB line.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from swarmlink.analysis import analyze
from swarmlink.analysis.metrics import TABLE1_COLUMNS
from swarmlink.errors import SwarmlinkError
from swarmlink.logs.readers import LogWarning

DEFAULT_CASES = 40
LONG_CASES = 600
CASE_TIME_LIMIT_S = 30.0
KINDS = ("alg", "rob", "lej", "tel")


#: Address space the analysis may add while this module runs: a runaway allocation (an
#: array sized by a corrupted counter) fails with MemoryError — a failed case — instead of
#: swapping the machine. (The peak-memory requirement itself is measured by
#: benchmarks/fuzz_logs_memory.py.)
ADDRESS_SPACE_HEADROOM = 4 << 30


@pytest.fixture(scope="module", autouse=True)
def _bounded_memory():
    try:
        import resource

        vm_kb = next(
            int(line.split()[1])
            for line in Path("/proc/self/status").read_text().splitlines()
            if line.startswith("VmSize:")
        )
        old = resource.getrlimit(resource.RLIMIT_AS)
        limit = vm_kb * 1024 + ADDRESS_SPACE_HEADROOM
        if old[0] != resource.RLIM_INFINITY and old[0] < limit:
            yield
            return
        resource.setrlimit(resource.RLIMIT_AS, (limit, old[1]))
    except (ImportError, OSError, StopIteration, ValueError):
        yield
        return
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    out = tmp_path_factory.mktemp("fuzzbase") / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_scenario(load_scenario("field-study", ["duration_s=10"]), out, progress=False)
    for target in ("run", "field"):
        src = out if target == "run" else out / "field"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = analyze(src, out.parent / f"base-{target}", make_figures=False)
        _BASE_TABLE1[target] = result.table1.set_index(["robot", "neighbor_a", "neighbor_b"])
    return out


_BASE_TABLE1: dict[str, pd.DataFrame] = {}
#: Mutations that damage a line or two: Table I must stay within this of the clean logs'
#: (a 10 s log has ~100 iterations per robot; a lost line moves a ratio by ~0.01).
LOCAL_MUTATION_TOLERANCE = 0.1


# -- mutations ----------------------------------------------------------------------------
#
# Each takes (rng, folder with the field logs, run directory or None) and returns the
# (file, line) it surely made invalid (line None: the file itself), or None when the
# mutation may leave every line valid (a swap, a duplicate, a byte flip in a digit …).


def _csvs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix == ".csv" and p.is_file())


def _pick(rng, items):
    return items[int(rng.integers(len(items)))]


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines(keepends=True)


def _nonempty(rng, folder: Path, kinds=KINDS) -> Path | None:
    files = [p for p in _csvs(folder) if f"-{p.name.split('-')[-2]}-" in {f"-{k}-" for k in kinds}]
    files = [p for p in files if p.stat().st_size > 0]
    return _pick(rng, files) if files else None


def _random_line(rng, folder: Path, kinds=KINDS) -> tuple[Path, list[bytes], int] | None:
    """A non-empty log file of one of ``kinds``, its lines and a random line index."""
    path = _nonempty(rng, folder, kinds)
    if path is None:
        return None
    lines = _lines(path)
    return path, lines, int(rng.integers(len(lines)))


def byte_flip(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    data = bytearray(path.read_bytes())
    for _ in range(int(rng.integers(1, 6))):
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
    path.write_bytes(bytes(data))
    return None


def delete_lines(rng, folder, run):
    picked = _random_line(rng, folder)
    if picked is None:
        return None
    path, lines, k = picked
    del lines[k : k + int(rng.integers(1, 4))]
    path.write_bytes(b"".join(lines))
    return None


def duplicate_line(rng, folder, run):
    picked = _random_line(rng, folder)
    if picked is None:
        return None
    path, lines, k = picked
    lines.insert(k, lines[k] if lines[k].endswith(b"\n") else lines[k] + b"\n")
    path.write_bytes(b"".join(lines))
    return None


def swap_lines(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    lines = _lines(path)
    if len(lines) < 3:
        return None
    a, b = (int(x) for x in rng.choice(len(lines) - 1, 2, replace=False))
    lines[a], lines[b] = lines[b], lines[a]
    path.write_bytes(b"".join(lines))
    return None


def truncate(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(len(data) + 1))])
    return None


_HUGE = [
    "12345678901234567890",
    "12345678901234567890.000000",
    "1e308",
    "1.7976931348623157e308",
    "99999999999999999999999999999999999999.000000",
]


def _edit_field(rng, folder, values, kinds=KINDS, numeric_only=True):
    """Replace one field of one line; (path, line number) of the edit."""
    picked = _random_line(rng, folder, kinds)
    if picked is None:
        return None
    path, lines, k = picked
    end = b"\n" if lines[k].endswith(b"\n") else b""
    fields = lines[k].rstrip(b"\r\n").split(b",")
    slots = [i for i, f in enumerate(fields) if f and (f[:1].isdigit() or f[:1] == b"-")]
    if not slots or not numeric_only:
        slots = list(range(len(fields)))
    i = _pick(rng, slots)
    fields[i] = _pick(rng, values).encode()
    lines[k] = b",".join(fields) + end
    path.write_bytes(b"".join(lines))
    return path, k + 1


def huge_number(rng, folder, run):
    return _edit_field(rng, folder, _HUGE)


def negative_one(rng, folder, run):
    _edit_field(rng, folder, ["-1", "-1.000000"])
    return None  # -1 is a valid latitude or azimuth


def nan_inf(rng, folder, run):
    return _edit_field(rng, folder, ["nan", "inf", "-inf", "NaN", "1e309", "-1e999"])


def counter_jump(rng, folder, run):
    """tel or rob: one counter jumps by a large amount (the line is surely rejected)."""
    picked = _random_line(rng, folder, ("tel", "rob"))
    if picked is None:
        return None
    path, lines, k = picked
    fields = lines[k].rstrip(b"\r\n").split(b",")
    slot = 1 if "-tel-" in path.name else 2
    if len(fields) <= slot:
        return None
    try:
        value = float(fields[slot])
    except ValueError:
        return None
    jump = _pick(rng, [10**12, 3 * 10**8, 10**7, 10**6, 10**5, 1000, 300])
    fields[slot] = f"{value + jump:f}".encode()
    end = b"\n" if lines[k].endswith(b"\n") else b""
    lines[k] = b",".join(fields) + end
    path.write_bytes(b"".join(lines))
    return path, k + 1


def non_utf8(rng, folder, run):
    picked = _random_line(rng, folder)
    if picked is None:
        return None
    path, lines, k = picked
    junk = bytes(int(x) for x in rng.integers(0x80, 0x100, int(rng.integers(1, 5))))
    pos = int(rng.integers(len(lines[k].rstrip(b"\r\n")) + 1))
    lines[k] = lines[k][:pos] + junk + lines[k][pos:]
    path.write_bytes(b"".join(lines))
    return path, k + 1


def nul_bytes(rng, folder, run):
    picked = _random_line(rng, folder)
    if picked is None:
        return None
    path, lines, k = picked
    pos = int(rng.integers(len(lines[k].rstrip(b"\r\n")) + 1))
    lines[k] = lines[k][:pos] + b"\x00" * int(rng.integers(1, 4)) + lines[k][pos:]
    path.write_bytes(b"".join(lines))
    return path, k + 1


def long_line(rng, folder, run, size: int = (1 << 20) + 4096):
    """A line just over the 1 MiB limit (the long run also writes 100 MB)."""
    path = _nonempty(rng, folder)
    if path is None:
        return None
    lines = _lines(path)
    k = int(rng.integers(len(lines) + 1))
    if k and not lines[k - 1].endswith(b"\n"):
        lines[k - 1] += b"\n"
    pattern = b"24,25,1.000000," if rng.random() < 0.5 else b"9"
    lines.insert(k, (pattern * (size // len(pattern) + 1))[:size] + b"\n")
    path.write_bytes(b"".join(lines))
    return path, k + 1


def crlf(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    return None


def header_line(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    path.write_bytes(b"id,counter,lat,lon\n" + path.read_bytes())
    return path, 1


def empty_file(rng, folder, run):
    files = _csvs(folder)
    if not files:
        return None
    for path in files if rng.random() < 0.15 else [_pick(rng, files)]:
        path.write_bytes(b"")
    return None


def random_bytes(rng, folder, run):
    path = _nonempty(rng, folder)
    if path is None:
        return None
    path.write_bytes(bytes(int(x) for x in rng.integers(0, 256, int(rng.integers(1, 4000)))))
    return None


def rename_huge_id(rng, folder, run):
    files = _csvs(folder)
    if not files:
        return None
    path = _pick(rng, files)
    head, kind, _ = path.name.rsplit("-", 2)
    new_id = _pick(rng, ["12345678901234567890", str(2**31), str(2**31 - 1), "0", "7"])
    path.rename(path.with_name(f"{head}-{kind}-{new_id}.csv"))
    return None


def dir_named_csv(rng, folder, run):
    files = _csvs(folder)
    if files and rng.random() < 0.5:
        path = _pick(rng, files)
        path.unlink()
        path.mkdir()
        return None
    (folder / "29.067806--13.662908-alg-99.csv").mkdir()
    return None


def symlink_loop(rng, folder, run):
    loop = folder / "29.067806--13.662908-rob-98.csv"
    try:
        os.symlink(loop.name, loop)
    except OSError:  # no symlinks here
        return None
    return None


def run_files(rng, folder, run):
    """The run directory's own files: truth.parquet, summary.json, scenario.toml."""
    if run is None:
        return byte_flip(rng, folder, run)
    name = _pick(rng, ["truth.parquet", "truth.parquet", "summary.json", "scenario.toml"])
    path = run / name
    data = bytearray(path.read_bytes())
    how = int(rng.integers(4))
    if how == 0:
        data = data[: int(rng.integers(len(data)))]
    elif how == 1:
        for _ in range(int(rng.integers(1, 20))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
    elif how == 2:
        data = bytearray(b"not a " + name.encode())
    else:
        path.unlink()
        path.mkdir()
        return None
    path.write_bytes(bytes(data))
    return None


MUTATIONS = [
    byte_flip,
    delete_lines,
    duplicate_line,
    swap_lines,
    truncate,
    huge_number,
    negative_one,
    nan_inf,
    counter_jump,
    non_utf8,
    nul_bytes,
    long_line,
    crlf,
    header_line,
    empty_file,
    random_bytes,
    rename_huge_id,
    dir_named_csv,
    symlink_loop,
    run_files,
]


#: Mutations that damage at most a few lines of one file (and leave its name alone).
LOCAL_MUTATIONS = {
    delete_lines,
    duplicate_line,
    swap_lines,
    huge_number,
    negative_one,
    nan_inf,
    counter_jump,
    non_utf8,
    nul_bytes,
    long_line,
    crlf,
    header_line,
}


# -- one case -----------------------------------------------------------------------------


def _no_inf(result) -> list[str]:
    bad = []
    frames = {"table1": result.table1, **result.metrics}
    for name, df in frames.items():
        num = df.select_dtypes(include=[np.number])
        if len(num) and np.isinf(num.to_numpy(dtype=np.float64)).any():
            cols = [c for c in num.columns if np.isinf(num[c].to_numpy(np.float64)).any()]
            bad.append(f"{name}: inf in {cols}")
    for key, value in result.summary.items():
        if isinstance(value, float) and math.isinf(value):
            bad.append(f"summary {key} = {value}")
    return bad


def run_case(seed: int, base: Path, workdir: Path, figures: bool = False, mutations=None):
    """Mutate a copy of the base run with ``seed``; analyse it; return a description."""
    rng = np.random.default_rng(seed)
    case = workdir / f"case{seed}"
    use_run = rng.random() < 0.25
    if use_run:
        shutil.copytree(base, case / "run", ignore=shutil.ignore_patterns("analysis"))
        run, folder, target = case / "run", case / "run" / "field", case / "run"
    else:
        shutil.copytree(base / "field", case / "field")
        run, folder, target = None, case / "field", case / "field"
    chosen = mutations or [
        MUTATIONS[int(k)] for k in rng.integers(len(MUTATIONS), size=int(rng.integers(1, 4)))
    ]
    expected = [m(rng, folder, run) for m in chosen]
    names = [m.__name__ for m in chosen]
    outcome = "ok"
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = analyze(target, case / "out", make_figures=figures)
        except SwarmlinkError as exc:
            outcome = f"error: {exc}"
            result = None
    elapsed = time.perf_counter() - start
    where = f"seed {seed} ({', '.join(names)}; {'run' if use_run else 'field'})"
    assert elapsed < CASE_TIME_LIMIT_S, f"{where}: {elapsed:.1f} s"
    others = [w for w in caught if not issubclass(w.category, LogWarning)]
    assert not others, f"{where}: {[f'{w.category.__name__}: {w.message}' for w in others]}"
    for w in caught:
        msg = w.message
        if msg.path is not None:
            assert str(msg).startswith(str(msg.path)), f"{where}: {msg}"
    if outcome.startswith("error"):
        assert "\n" not in outcome, f"{where}: {outcome!r}"
        return outcome, names
    assert not _no_inf(result), f"{where}: {_no_inf(result)}"
    json.loads(result.paths["metrics_json"].read_text(), parse_constant=lambda c: pytest.fail(c))
    table1 = pd.read_csv(result.paths["table1_csv"])
    assert list(table1.columns) == TABLE1_COLUMNS
    ratios = table1[["lacking_a", "lacking_b", "lacking_all"]].to_numpy(dtype=float)
    assert np.all((ratios >= 0) & (ratios <= 1)), where
    if len(chosen) == 1 and chosen[0] in LOCAL_MUTATIONS:
        _assert_close_to_base(result.table1, "run" if use_run else "field", where)
    if len(chosen) == 1 and expected[0] is not None:
        path, line = expected[0]
        named = {(w.message.path, w.message.line) for w in caught}
        assert (path, line) in named, (
            f"{where}: no warning names {path.name}:{line}; got {sorted(map(str, named))[:6]}"
        )
    return outcome, names


def _assert_close_to_base(table1: pd.DataFrame, target: str, where: str) -> None:
    """A line or two damaged: same Table I rows, ratios within the tolerance."""
    base = _BASE_TABLE1[target]
    got = table1.set_index(["robot", "neighbor_a", "neighbor_b"])
    assert set(got.index) == set(base.index), f"{where}: Table I rows {sorted(got.index)}"
    for col in ("lacking_a", "lacking_b", "lacking_all"):
        diff = (got[col] - base.loc[got.index, col]).abs().max()
        assert diff <= LOCAL_MUTATION_TOLERANCE, f"{where}: {col} moved by {diff:.3f}"


@pytest.mark.parametrize("seed", range(DEFAULT_CASES))
def test_fuzzed_logs(seed, base_run, tmp_path):
    run_case(seed, base_run, tmp_path)


@pytest.mark.parametrize(
    "mutation",
    [
        huge_number,
        nan_inf,
        counter_jump,
        non_utf8,
        nul_bytes,
        long_line,
        header_line,
    ],
    ids=lambda m: m.__name__,
)
def test_every_line_breaking_mutation_is_named(mutation, base_run, tmp_path):
    # One of each kind of surely-bad line, alone: the warning names file and line.
    run_case(10_000 + MUTATIONS.index(mutation), base_run, tmp_path, mutations=[mutation])


@pytest.mark.fuzz
@pytest.mark.parametrize("block", range(LONG_CASES // 50))
def test_fuzzed_logs_long(block, base_run, tmp_path):
    outcomes = []
    for seed in range(1000 + 50 * block, 1000 + 50 * (block + 1)):
        outcomes.append(run_case(seed, base_run, tmp_path, figures=seed % 10 == 0)[0])
        shutil.rmtree(tmp_path / f"case{seed}", ignore_errors=True)
    assert len(outcomes) == 50


@pytest.mark.fuzz
def test_hundred_megabyte_line(base_run, tmp_path):
    def huge(rng, folder, run):
        return long_line(rng, folder, run, size=100 * 10**6)

    huge.__name__ = "long_line_100MB"
    run_case(20_000, base_run, tmp_path, mutations=[huge])
