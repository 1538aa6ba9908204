"""A corpus of bad inputs, by category, run through the real ``swarmlink`` command.

Not a test: a measurement for issue 8. Every case runs ``python -m swarmlink.cli …`` in
its own process (a timeout catches hangs, ``wait4`` gives its peak memory) and is
classified:

* ``ok``            exit 0 and the outputs pass the checks below;
* ``error``         exit 2 with exactly one ``error:`` line (the expected answer to bad input);
* ``TRACEBACK``     a Python traceback on the terminal;
* ``INTERNAL``      exit 1: an unexpected exception (reported with a traceback file);
* ``HANG``          still running after the timeout;
* ``WRONG``         exit 0 but an output holds inf/NaN where a number must be finite
                    (positions, lat/lon, field-log numbers, summary values), or a
                    ``error:`` line with exit 0, or more than one line on exit 2.

    python benchmarks/bad_inputs.py               # table by category
    python benchmarks/bad_inputs.py --json        # one JSON object per case
    python benchmarks/bad_inputs.py --generated   # also every numeric field × bad values
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

TIMEOUT_S = 120
#: The child: the swarmlink command, reporting its own peak RSS on exit.
_CHILD = (
    "import atexit, resource, sys\n"
    "atexit.register(lambda: print('__maxrss_kb__', "
    "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr))\n"
    "sys.argv[0] = 'swarmlink'\n"
    "from swarmlink.cli import app\n"
    "app()\n"
)
SHORT = ["--set", "duration_s=0.5", "--quiet"]
BAD_NUMBERS = ["inf", "-inf", "nan", "1e308", "-1", "100000000000000000000", "true"]


def run_case(args: list[str], cwd: Path, timeout_s: float = TIMEOUT_S) -> dict:
    """Run ``swarmlink ARGS`` in ``cwd``: exit code, output, wall time, peak RSS."""
    env = dict(os.environ, SWARMLINK_CRASH_DIR=str(cwd.parent / "crash"), COLUMNS="200")
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
        code = proc.returncode
        hung = False
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        code, hung = None, True
    wall = time.perf_counter() - start
    text = err.decode("utf-8", "replace")
    found = re.search(r"^__maxrss_kb__ (\d+)$", text, re.MULTILINE)
    text = re.sub(r"^__maxrss_kb__ \d+\n?", "", text, flags=re.MULTILINE)
    return {
        "args": args,
        "code": code,
        "hung": hung,
        "stdout": out.decode("utf-8", "replace"),
        "stderr": text,
        "wall_s": round(wall, 2),
        "peak_rss_mb": None if found is None else round(int(found.group(1)) / 1024, 1),
    }


_NONFINITE = re.compile(r"(?<![A-Za-z])(-?inf|nan|Infinity|NaN)(?![A-Za-z])", re.IGNORECASE)


def _refuse_constant(name: str) -> float:
    raise ValueError(f"holds {name}")


def _finite_outputs(folder: Path) -> str | None:
    """Why a run/report folder holds a silently wrong number, or None if it does not."""
    import numpy as np
    import pyarrow.parquet as pq

    truth = folder / "truth.parquet"
    if truth.is_file():
        table = pq.read_table(truth)
        for name in ("x_m", "y_m", "z_m", "lat", "lon", "time_s", "lambda2_true"):
            col = table.column(name).to_numpy()
            if name == "lambda2_true":
                col = col[~np.isnan(col)]
            if not np.all(np.isfinite(col)):
                return f"truth.parquet {name} not finite"
        est = table.column("lambda2_est").to_numpy()
        if np.any(np.isinf(est)):
            return "truth.parquet lambda2_est infinite"
    for csv in sorted(folder.glob("field/*.csv")):
        text = csv.read_text(encoding="utf-8", errors="replace")
        if _NONFINITE.search(text):
            return f"{csv.name} holds a non-finite number"
    for name in ("summary.json", "analysis/metrics.json", "report/metrics.json"):
        path = folder / name
        if not path.is_file():
            continue
        try:  # strict JSON: NaN/Infinity are not numbers a report may hold
            json.loads(path.read_text(), parse_constant=_refuse_constant)
        except ValueError as exc:
            return f"{name}: {exc}"
    return None


def classify(result: dict, outputs: Path | None) -> tuple[str, str]:
    text = result["stdout"] + result["stderr"]
    lines = [line for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    if result["hung"]:
        return "HANG", f"> {TIMEOUT_S} s"
    if "Traceback (most recent call last)" in text:
        return "TRACEBACK", lines[-1] if lines else ""
    if result["code"] == 1:
        return "INTERNAL", errors[0] if errors else lines[-1:]
    if "RuntimeWarning" in text:
        return "WRONG", "raw numpy warning on the terminal"
    if result["code"] == 2:
        others = [ln for ln in lines if not ln.startswith(("error:", "warning:"))]
        if len(errors) != 1 or others:
            return "WRONG", f"exit 2 with {len(errors)} error lines and {len(others)} others"
        return "error", errors[0][:160]
    if result["code"] == 0:
        if errors:
            return "WRONG", "an error line with exit 0"
        if outputs is not None and outputs.is_dir():
            why = _finite_outputs(outputs)
            if why:
                return "WRONG", why
        return "ok", ""
    return "INTERNAL", f"exit {result['code']}"


# ------------------------------------------------------------------------- the corpus


def field_logs(base: Path) -> Path:
    """A 30 s field-study run (with its field CSV logs), made once."""
    run = base / "fs30"
    if not (run / "summary.json").is_file():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "swarmlink.cli",
                "run",
                "field-study",
                "--set",
                "duration_s=30",
                "--out",
                str(run),
                "--quiet",
            ],
            check=True,
            capture_output=True,
        )
    return run


def _copy_logs(base: Path, name: str) -> Path:
    target = base / name
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(field_logs(base) / "field", target)
    return target


def _first(folder: Path, kind: str) -> Path:
    return sorted(folder.glob(f"*-{kind}-*.csv"))[0]


def _edit_line(path: Path, k: int, edit) -> None:
    lines = path.read_bytes().split(b"\n")
    lines[k] = edit(lines[k])
    path.write_bytes(b"\n".join(lines))


def _log_cases(base: Path):
    """(category, name, setup → folder to analyze)."""

    def dir_named_csv(folder):
        (folder / "29.0-13.0-tel-99.csv").mkdir()

    def dup_tel(folder):
        path = _first(folder, "tel")
        lines = path.read_bytes().split(b"\n")
        path.write_bytes(b"\n".join([*lines[:5], lines[4], *lines[5:]]))

    def digits20_field(folder):
        _edit_line(_first(folder, "tel"), 3, lambda s: b"12345678901234567890" + s[s.find(b",") :])

    def digits20_name(folder):
        src = _first(folder, "alg")
        src.rename(src.with_name(re.sub(r"-(\d+)\.csv$", "-12345678901234567890.csv", src.name)))

    def jump(amount):
        def edit(folder):
            path = _first(folder, "tel")
            lines = path.read_text().split("\n")
            cells = lines[10].split(",")
            cells[1] = f"{float(cells[1]) + amount:.6f}"  # tel: id,counter,lat,lon
            lines[10] = ",".join(cells)
            path.write_text("\n".join(lines))

        return edit

    def non_utf8(folder):
        _edit_line(_first(folder, "rob"), 2, lambda s: s + b"\xff\xfe\x80")

    def nul_bytes(folder):
        _edit_line(_first(folder, "lej"), 2, lambda s: s[:3] + b"\x00" * 5 + s[3:])

    def long_line(folder):
        path = _first(folder, "alg")
        with path.open("ab") as fh:
            fh.write(b"1," + b"9" * 100_000_000 + b"\n")

    def inf_value(folder):
        _edit_line(_first(folder, "tel"), 4, lambda s: re.sub(rb"[-\d.]+$", b"inf", s))

    def empty_file(folder):
        _first(folder, "tel").write_bytes(b"")

    def truncated(folder):
        path = _first(folder, "rob")
        path.write_bytes(path.read_bytes()[:-7])

    def binary(folder):
        path = _first(folder, "alg")
        path.write_bytes(os.urandom(4096))

    yield from [
        ("analyze: field logs", "directory named like a CSV", dir_named_csv),
        ("analyze: field logs", "duplicated tel line", dup_tel),
        ("analyze: field logs", "20-digit number in a field", digits20_field),
        ("analyze: field logs", "20-digit robot id in a file name", digits20_name),
        ("analyze: field logs", "tel counter jumps by 1e12", jump(10**12)),
        ("analyze: field logs", "tel counter jumps by 3e8", jump(3 * 10**8)),
        ("analyze: field logs", "tel counter jumps back", jump(-(10**6))),
        ("analyze: field logs", "non-UTF-8 bytes", non_utf8),
        ("analyze: field logs", "NUL bytes", nul_bytes),
        ("analyze: field logs", "a 100 MB line", long_line),
        ("analyze: field logs", "inf in a float field", inf_value),
        ("analyze: field logs", "an empty CSV", empty_file),
        ("analyze: field logs", "a truncated CSV", truncated),
        ("analyze: field logs", "random bytes as a CSV", binary),
    ]


def corpus(base: Path, generated: bool):
    """Yield (category, name, args, outputs folder or None, setup or None)."""
    bad = base / "inputs"
    bad.mkdir(exist_ok=True)
    (bad / "binary.toml").write_bytes(os.urandom(512))
    (bad / "latin1.toml").write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    (bad / "bool_count.toml").write_text("[robots]\ncount = true\n")
    (bad / "empty.toml").write_text("")
    (bad / "dupkey.toml").write_text("seed = 1\nseed = 2\n")
    (bad / "deep.toml").write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    (bad / "unknown.toml").write_text("[robotz]\ncount = 3\n")
    (bad / "scenario_dir.toml").mkdir(exist_ok=True)
    (bad / "syntax_error.py").write_text("class X(:\n")
    (bad / "no_step.py").write_text("class X:\n    def init(self, robot):\n        pass\n")
    (bad / "raises.py").write_text(
        "class X:\n    def init(self, robot):\n        pass\n"
        "    def step(self, robot):\n        raise RuntimeError('user bug')\n"
    )
    n = 0

    def out():
        nonlocal n
        n += 1
        return base / "out" / f"case{n}"

    for path in (
        "binary.toml",
        "latin1.toml",
        "bool_count.toml",
        "dupkey.toml",
        "deep.toml",
        "unknown.toml",
        "scenario_dir.toml",
        "empty.toml",
    ):
        o = out()
        yield "scenario file", path, ["run", str(bad / path), *SHORT, "--out", str(o)], o, None
    sets = [
        "duration_s=inf",
        "loop_rate_hz=inf",
        "neighbors.purge_period_s=inf",
        "law.comm_range_m=inf",
        "law.sigma=inf",
        "radio.channel.tx_power_dbm=nan",
        "robots.count=1000000000",
        "estimator.pi_consensus.kp=inf",
        "neighbors.position_noise_m=inf",
        "robots.count=true",
        "seed=-1",
        "seed=100000000000000000000",
        "law.epsilon=nan",
        "robots.arena_m=[inf, 1]",
        "robots.positions=[[0, 0]]",
        "radio.stack.payload_budget_bytes=1",
        "radio.stack.payload_budget_bytes=100000",
        "radio.channel.loss_prob=1.5",
        "failures.kind=exponential",
        "law.threshold=2",
        "robots.ids=[1, 1]",
        "robots.v_max_mps=1e308",
        "law.delta_m=1e-308",
    ]
    for item in sets:
        o = out()
        yield (
            "--set value",
            item,
            ["run", "khepera-lab", "--set", item, *SHORT, "--out", str(o)],
            o,
            None,
        )
    o = out()
    yield (
        "work limit",
        "loop_rate_hz=1e9",
        [
            "run",
            "khepera-lab",
            "--set",
            "duration_s=1",
            "--set",
            "loop_rate_hz=1e9",
            "--quiet",
            "--out",
            str(o),
        ],
        o,
        None,
    )
    o = out()
    yield (
        "work limit",
        "duration_s=1e9",
        ["run", "large-swarm", "--set", "duration_s=1e9", "--quiet", "--out", str(o)],
        o,
        None,
    )
    o = out()
    yield (
        "work limit",
        "flooded state, 100 000 robots",
        [
            "run",
            "ghedini-2017",
            "--set",
            "robots.init=uniform",
            "--set",
            "robots.count=100000",
            "--set",
            "robots.arena_m=[7000.0, 7000.0]",
            "--quiet",
            "--out",
            str(o),
        ],
        o,
        None,
    )
    o = out()
    yield (
        "work limit",
        "impossible require_connected",
        [
            "run",
            "khepera-lab",
            "--set",
            "robots.require_connected=true",
            "--set",
            "robots.arena_m=[1000.0, 1000.0]",
            *SHORT,
            "--out",
            str(o),
        ],
        o,
        None,
    )
    for script in (
        "foo",
        "nonexistent.py:X",
        "examples/max_flood.py:NoSuchClass",
        f"{bad / 'syntax_error.py'}:X",
        f"{bad / 'no_step.py'}:X",
        f"{bad / 'raises.py'}:X",
        ":",
        "os:system",
    ):
        o = out()
        yield (
            "script=",
            script,
            [
                "run",
                "khepera-lab",
                "--set",
                "mode=script",
                "--set",
                f"script={json.dumps(script)}",
                *SHORT,
                "--out",
                str(o),
            ],
            o,
            None,
        )
    for name in ("../../x", "/tmp/x", "..", "a/b", ""):
        yield (
            "output",
            f"name = {name!r}",
            ["run", "khepera-lab", "--set", f"name={json.dumps(name)}", *SHORT],
            None,
            None,
        )
    first = out()
    yield "output", "first run", ["run", "khepera-lab", *SHORT, "--out", str(first)], first, None
    yield (
        "output",
        "second run into the same folder",
        ["run", "ghedini-2017", *SHORT, "--out", str(first)],
        None,
        None,
    )
    (bad / "afile").write_text("x")
    yield (
        "output",
        "--out is a file",
        ["run", "khepera-lab", *SHORT, "--out", str(bad / "afile")],
        None,
        None,
    )
    yield (
        "output",
        "--out under a file",
        ["run", "khepera-lab", *SHORT, "--out", str(bad / "afile" / "x")],
        None,
        None,
    )
    (base / "emptydir").mkdir(exist_ok=True)
    for name, target in (
        ("empty folder", base / "emptydir"),
        ("a file", bad / "afile"),
        ("/dev/null", Path("/dev/null")),
        ("missing", base / "missing"),
    ):
        yield "analyze: paths", name, ["analyze", str(target), "--no-figures"], None, None
    yield (
        "analyze: paths",
        "--out is a file",
        ["analyze", str(first), "--out", str(bad / "afile"), "--no-figures"],
        None,
        None,
    )
    (base / "notparquet").mkdir(exist_ok=True)
    (base / "notparquet" / "truth.parquet").write_text("not parquet")
    (base / "notparquet" / "summary.json").write_text("{")
    yield (
        "analyze: paths",
        "corrupt truth.parquet",
        ["analyze", str(base / "notparquet"), "--no-figures"],
        None,
        None,
    )
    for category, name, setup in _log_cases(base):
        folder = base / "logs" / re.sub(r"\W+", "_", name)
        yield category, name, ["analyze", str(folder), "--no-figures"], folder, (setup, folder)
    for args in (
        ["run"],
        ["run", "khepera-lab", "--seed", "x"],
        ["run", "khepera-lab", "--bogus"],
        ["nosuch"],
        ["run", ""],
        ["analyze"],
        ["demo", "--out", str(bad / "afile")],
    ):
        yield "arguments", " ".join(args), args, None, None
    if generated:
        from swarmlink.sim.scenario import Scenario, _model_fields_flat

        for prefix, fname, info in _model_fields_flat(Scenario):
            if "float" not in str(info.annotation) and "int" not in str(info.annotation):
                continue
            path = f"{prefix}.{fname}" if prefix else fname
            for value in BAD_NUMBERS:
                o = out()
                yield (
                    "generated --set",
                    f"{path}={value}",
                    ["run", "khepera-lab", "--set", f"{path}={value}", *SHORT, "--out", str(o)],
                    o,
                    None,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="one JSON object per case")
    parser.add_argument("--generated", action="store_true", help="also field × bad values")
    parser.add_argument("--keep", type=Path, help="work folder to keep (default: temporary)")
    args = parser.parse_args()
    base = args.keep or Path(tempfile.mkdtemp(prefix="swarmlink-bad-"))
    base.mkdir(parents=True, exist_ok=True)
    repo = Path(__file__).resolve().parents[1]
    cwd = base / "cwd"  # relative outputs (runs/…) land here, never in the repository
    shutil.rmtree(cwd, ignore_errors=True)
    shutil.copytree(repo / "examples", cwd / "examples")
    results = []
    for category, name, argv, outputs, setup in corpus(base, args.generated):
        if setup is not None:
            edit, folder = setup
            folder.parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(folder, ignore_errors=True)
            shutil.copytree(field_logs(base) / "field", folder)
            edit(folder)
        result = run_case(argv, cwd)
        verdict, detail = classify(result, outputs)
        results.append(
            {
                "category": category,
                "case": name,
                "verdict": verdict,
                "detail": detail,
                "wall_s": result["wall_s"],
                "code": result["code"],
                "peak_rss_mb": result["peak_rss_mb"],
            }
        )
        if args.json:
            print(json.dumps(results[-1]), flush=True)
        elif verdict not in ("ok", "error"):
            print(f"  {verdict}: [{category}] {name}: {detail}", flush=True)
    if args.json:
        return
    by = Counter((r["category"], r["verdict"]) for r in results)
    cats = list(dict.fromkeys(r["category"] for r in results))
    verdicts = ["ok", "error", "TRACEBACK", "INTERNAL", "HANG", "WRONG"]
    print(f"\n{'category':34s} {'cases':>5s} " + " ".join(f"{v:>9s}" for v in verdicts))
    for c in cats:
        total = sum(by[(c, v)] for v in verdicts)
        print(f"{c:34s} {total:5d} " + " ".join(f"{by[(c, v)]:9d}" for v in verdicts))
    total = Counter(r["verdict"] for r in results)
    print(f"{'all':34s} {len(results):5d} " + " ".join(f"{total[v]:9d}" for v in verdicts))
    slowest = max(results, key=lambda r: r["wall_s"])
    print(f"slowest case: {slowest['case']} ({slowest['wall_s']} s); work folder {base}")
    mem = [r for r in results if r["category"].startswith("analyze") and r["peak_rss_mb"]]
    if mem:
        top = max(mem, key=lambda r: r["peak_rss_mb"])
        print(f"peak memory of analyze: {top['peak_rss_mb']} MB ({top['case']})")
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
