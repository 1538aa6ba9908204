"""Fuzzing the scenario path: ``--set`` values, TOML files and script specs.

Every case must end in one of two ways: a one-line :class:`~swarmlink.errors.SwarmlinkError`
(refused at load, at build or while running), or a scenario that loads and — when it is
small enough to run here — runs a few steps to outputs whose positions, lat/lon and
summary numbers are finite (``lambda2_est`` may be NaN while an estimate is invalid,
never ±inf). Any other exception, a hang or a non-finite output is a bug.

Seeded (numpy ``default_rng``): the default run is a few hundred cases (~20 s);
``python -m pytest -m fuzz tests/test_fuzz_scenario.py`` runs the long fuzz.
"""

from __future__ import annotations

import math
import signal
import tempfile
import tomllib
from collections import Counter
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import annotated_types
import numpy as np
import pyarrow.parquet as pq
import pytest

from swarmlink.errors import SwarmlinkError
from swarmlink.sim import scenario as sc
from swarmlink.sim.run import run_scenario

ROOT = Path(__file__).resolve().parents[1]
MAX_FLOOD = ROOT / "examples" / "max_flood.py"

#: (source, overrides) the fuzzed overrides are applied on top of; all tiny and short.
BASES: dict[str, tuple[str | None, list[str]]] = {
    "ghedini": ("ghedini-2017", []),
    "default": (None, ["robots.count=6"]),
    "khepera": ("khepera-lab", []),
    "field-study": ("field-study", []),
    "dispersal": ("dispersal", []),
    "large-swarm": ("large-swarm", ["robots.count=12", "robots.arena_m=[40, 40]"]),
    "script": ("ghedini-2017", ["mode=script", f'script="{MAX_FLOOD.as_posix()}:MaxFlood"']),
    "power": (None, ["robots.count=6", "estimator.kind=power_iteration"]),
    "oracle": (None, ["robots.count=6", "estimator.kind=oracle", "estimator.oracle.graph=false"]),
    "log-distance": (None, ["robots.count=6", "radio.channel.kind=log_distance"]),
}
SHORT = ["duration_s=0.3"]

#: Values that break naive validation: non-finite, extreme, wrong type, odd structure.
GENERIC = [
    "inf", "-inf", "nan", "+nan", "0", "-0.0", "-1", "1", "2", "3", "0.5", "1.5",
    "1e308", "-1e308", "1e-308", "5e-324", "1e-12", str(10**20), str(-(10**20)),
    "9223372036854775807", "9223372036854775808", "2147483648", "65535", "65536",
    "1e6", "1e9", "1000001", "true", "false", '"x"', '""', '"inf"', "[]", "[[]]",
    "[[1, 2], [3]]", "[1e308, 1e308]", "[inf, 1]", "[true, false]", "[0, 0]", "[-1, 5]",
    "[1, 2, 3]", "[[0, 0], [0, 0]]", "[[[0, 0]]]", '"ünïcødé 🚀"', "{}", "{a = 1}",
    '"../../etc"', '"/abs/path"', '"a\\nb"', '"\\u0000"', '"\\u2028"', '"' + "x" * 400 + '"',
    "foo", "1979-05-27", "0x10", "1_000",
]  # fmt: skip
FIELDS = list(sc._model_fields_flat(sc.Scenario))
PATHS = [f"{prefix}.{name}" if prefix else name for prefix, name, _ in FIELDS]
INFO = dict(zip(PATHS, (info for _, _, info in FIELDS), strict=True))


def _literal_choices(annotation: Any) -> list[Any]:
    if get_origin(annotation) is Literal:
        return list(get_args(annotation))
    return [v for arg in get_args(annotation) for v in _literal_choices(arg)]


def _toml(value: Any) -> str:
    return sc._toml_value(value)


def _edge_values(info: Any, rng: np.random.Generator) -> list[str]:
    """Values at and just beyond a field's bounds, its literal choices, array shapes."""
    out: list[str] = []
    for meta in info.metadata:
        for attr in ("ge", "gt", "le", "lt"):
            bound = getattr(meta, attr, None)
            if isinstance(meta, annotated_types.BaseMetadata) and bound is not None:
                b = float(bound)
                out += [_toml(b), _toml(b * (1 + 1e-9) + 1e-12), _toml(b * (1 - 1e-9) - 1e-12)]
                if float(b).is_integer() and abs(b) < 2**62:
                    out += [str(int(b)), str(int(b) + 1), str(int(b) - 1)]
    out += [_toml(v) for v in _literal_choices(info.annotation)]
    if get_origin(info.annotation) is tuple or "tuple" in str(info.annotation):
        n = int(rng.integers(0, 5))
        width = int(rng.integers(1, 4))
        rows = rng.choice([-1e3, 0.0, 1.0, 7.5, 49.0, 1e5, 1e7], size=(n, width)).tolist()
        out += [_toml(rows), _toml([r[0] for r in rows]), _toml([rows])]
    return out


def _in_range(info: Any, rng: np.random.Generator) -> list[str]:
    """A few values inside the field's bounds (log-uniform when the range is wide)."""
    lo = hi = None
    integer = info.annotation is int or "int" in str(info.annotation)
    for meta in info.metadata:
        if isinstance(meta, annotated_types.Ge | annotated_types.Gt):
            lo = float(getattr(meta, "ge", None) or getattr(meta, "gt", None) or 0.0)
        if isinstance(meta, annotated_types.Le | annotated_types.Lt):
            hi = float(getattr(meta, "le", None) or getattr(meta, "lt", None) or 0.0)
    if lo is None or hi is None or not sc._is_number_type(info.annotation):
        return []
    out = []
    for _ in range(3):
        if lo > 0 and hi / lo > 100:
            v = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        else:
            v = rng.uniform(lo, hi)
        out.append(str(int(v)) if integer else _toml(float(v)))
    return out


def _random_value(path: str, rng: np.random.Generator) -> str:
    info = INFO[path]
    pools = [GENERIC, _edge_values(info, rng), _in_range(info, rng)]
    pool = [p for p in pools if p][int(rng.integers(len([p for p in pools if p])))]
    return str(pool[int(rng.integers(len(pool)))])


def _random_text(rng: np.random.Generator, size: int) -> str:
    alphabet = [*"abcxyz019 .=_-[]{}\"'\\,#\n\t", "é", "🚀", "\u2028", "\x00", "∞"]
    return "".join(alphabet[int(i)] for i in rng.integers(len(alphabet), size=size))


class _Timeout(Exception):
    pass


@contextmanager
def _deadline(seconds: float):
    """Fail a case that hangs (SIGALRM: the main thread on Unix; a no-op elsewhere)."""
    if not hasattr(signal, "setitimer"):
        yield
        return

    def fire(signum, frame):
        raise _Timeout(f"no result within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


_NAN_OK = {"final_lambda2", "lambda2_median_rel_error", "steps_per_s"}


def _check_numbers(value: Any, where: str, problems: list[str], nan_ok: bool = False) -> None:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return
    if isinstance(value, int | float | np.integer | np.floating):
        v = float(value)
        if math.isinf(v) or (math.isnan(v) and not nan_ok):
            problems.append(f"{where} = {v}")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            _check_numbers(v, f"{where}.{k}", problems, nan_ok or k in _NAN_OK)
    elif isinstance(value, list | tuple):
        for k, v in enumerate(value):
            _check_numbers(v, f"{where}[{k}]", problems, nan_ok)


def _check_outputs(out: Path, summary: dict) -> list[str]:
    """Non-finite numbers where the outputs must be finite."""
    problems: list[str] = []
    _check_numbers(summary, "summary", problems)
    truth = out / "truth.parquet"
    if truth.is_file():
        table = pq.read_table(truth).to_pandas()
        for col in ("x_m", "y_m", "z_m", "lat", "lon", "time_s"):
            if not np.all(np.isfinite(table[col].to_numpy())):
                problems.append(f"truth.parquet {col} not finite")
        if np.any(np.isinf(table["lambda2_est"].to_numpy())):
            problems.append("truth.parquet lambda2_est is ±inf")
        if np.any(np.isinf(table["lambda2_true"].to_numpy())):
            problems.append("truth.parquet lambda2_true is ±inf")
    for csv in (out / "field").glob("*.csv") if (out / "field").is_dir() else ():
        text = csv.read_text(encoding="utf-8", errors="replace").lower()
        if any(tok in text for tok in ("inf", "nan")):
            problems.append(f"field log {csv.name} holds inf/nan")
    return problems


def run_case(
    source: str | Path | None, overrides: list[str], budget: int, tmp: Path
) -> tuple[str, str | None]:
    """(outcome, problem): outcome in refused / ran / run-refused / loaded."""
    try:
        with _deadline(30):
            scenario = sc.load_scenario(source, overrides)
    except SwarmlinkError as exc:
        text = str(exc)
        return "refused", (f"multi-line error: {text!r}" if "\n" in text or not text else None)
    except _Timeout as exc:
        return "bug", f"load hung: {exc}"
    except Exception as exc:  # any other exception is a bug
        return "bug", f"load raised {type(exc).__name__}: {exc}"
    # A loaded scenario writes and reads back as itself.
    try:
        again = sc.scenario_from_dict(tomllib.loads(sc.scenario_to_toml(scenario)))
    except Exception as exc:
        return "bug", f"round trip raised {type(exc).__name__}: {exc}"
    if again != scenario:
        return "bug", "TOML round trip changed the scenario"
    if scenario.robots.count * scenario.n_steps > budget:
        return "loaded", None
    out = Path(tempfile.mkdtemp(dir=tmp))
    try:
        with _deadline(120):
            result = run_scenario(scenario, out, progress=False)
    except SwarmlinkError as exc:
        text = str(exc)
        return "run-refused", (f"multi-line error: {text!r}" if "\n" in text else None)
    except _Timeout as exc:
        return "bug", f"run hung: {exc}"
    except Exception as exc:
        return "bug", f"run raised {type(exc).__name__}: {exc}"
    problems = _check_outputs(out, result.summary)
    return "ran", ("; ".join(problems[:5]) if problems else None)


def _override_cases(rng: np.random.Generator, count: int):
    names = list(BASES)
    for _ in range(count):
        base = names[int(rng.integers(len(names)))]
        source, fixed = BASES[base]
        k = int(rng.choice([1, 1, 1, 2, 3]))
        picks = [PATHS[int(i)] for i in rng.integers(len(PATHS), size=k)]
        fuzz = [f"{p}={_random_value(p, rng)}" for p in picks]
        yield base, source, [*fixed, *SHORT, *fuzz]


def _coords(rng: np.random.Generator, rows: int, dim: int) -> list[list[float]]:
    pool = [0.0, 0.0, 1e-9, 0.5, 3.0, 8.0, 16.0, 40.0, -25.0, 1e3, 1e5, -1e6]
    return [[float(pool[int(i)]) for i in rng.integers(len(pool), size=dim)] for _ in range(rows)]


def _structured_cases(rng: np.random.Generator, count: int):
    """Consistent multi-field scenarios: explicit layouts (coincident robots, far ones),
    waypoint flights, schedules, goals — what single random overrides rarely build."""
    for _ in range(count):
        n = int(rng.integers(1, 7))
        dim = int(rng.choice([2, 3]))
        common = [f"robots.count={n}", f"robots.dimension={dim}", *SHORT]
        if dim == 3:
            common.append("robots.arena_m=[50, 50, 10]")
        kind = int(rng.integers(6))
        if kind == 5:  # longer runs, in-range values: divergence builds up over steps
            numeric = [p for p in PATHS if _in_range(INFO[p], rng)]
            picks = [numeric[int(i)] for i in rng.integers(len(numeric), size=3)]
            picked = [f"{p}={_in_range(INFO[p], rng)[0]}" for p in picks]
            base = str(rng.choice(["pi_consensus", "power_iteration", "flooded_state", "oracle"]))
            yield (
                "structured/5",
                None,
                [
                    *common,
                    f"estimator.kind={base}",
                    "duration_s=8",
                    *picked,
                    "duration_s=8",
                ],
            )
            continue
        if kind == 0:
            extra = ["robots.init=explicit", f"robots.positions={_toml(_coords(rng, n, dim))}"]
            kinds = ["pi_consensus", "flooded_state", "oracle", "power_iteration"]
            extra.append(f"estimator.kind={rng.choice(kinds)}")
        elif kind == 1:
            frames = [_coords(rng, n, dim) for _ in range(int(rng.integers(1, 4)))]
            times = sorted({float(t) for t in rng.uniform(-1.0, 2.0, size=len(frames))})
            frames = frames[: len(times)]
            extra = [
                "mode=scripted",
                "estimator.kind=none",
                "trajectory.kind=waypoints",
                f"trajectory.keyframe_times_s={_toml(times)}",
                f"trajectory.keyframes_m={_toml(frames)}",
                f"trajectory.interpolation={rng.choice(['linear', 'min_jerk', 'pchip'])}",
                f"traffic.alg={rng.choice(['true', 'false'])}",
                "logging.field_logs=true",
            ]
        elif kind == 2:
            times = rng.choice([0.0, 0.05, 0.1, 0.2, 1e3], size=n).tolist()
            extra = [
                "failures.kind=scheduled",
                f"failures.schedule={_toml([[i, t] for i, t in enumerate(times)])}",
            ]
        elif kind == 3:
            extra = ["goals.kind=explicit", f"goals.positions={_toml(_coords(rng, n, dim))}"]
            extra.append(f"goals.speed_mps={rng.choice([0, 0.5, 100, 1000])}")
        else:
            extra = [
                "failures.kind=targeted",
                f"failures.targeted_count={int(rng.integers(0, n + 1))}",
                f"failures.targeted_time_s={rng.choice([0, 0.1, 5])}",
                f"law.collision_gain={rng.choice([0, 1, 1e6])}",
                f"neighbors.position_noise_m={rng.choice([0, 1, 1000])}",
            ]
        fuzz = [f"{p}={_random_value(p, rng)}" for p in (PATHS[int(rng.integers(len(PATHS)))],)]
        yield f"structured/{kind}", None, [*common, *extra, *(fuzz if rng.uniform() < 0.3 else [])]


def _file_cases(rng: np.random.Generator, count: int, tmp: Path):
    presets = [sc.preset_path(name).read_bytes() for name, _ in sc.list_presets()]
    for i in range(count):
        data = bytearray(presets[int(rng.integers(len(presets)))])
        how = int(rng.integers(5))
        if how == 0:  # flip bytes
            for pos in rng.integers(len(data), size=int(rng.integers(1, 8))):
                data[int(pos)] = int(rng.integers(256))
        elif how == 1:  # truncate
            data = data[: int(rng.integers(len(data)))]
        elif how == 2:  # garbage
            data = bytearray(rng.integers(0, 256, size=int(rng.integers(1, 400))).tolist())
        elif how == 3:  # splice a random line in
            lines = data.split(b"\n")
            lines.insert(int(rng.integers(len(lines))), _random_text(rng, 20).encode())
            data = bytearray(b"\n".join(lines))
        else:  # a fuzzed value written into the file
            path = PATHS[int(rng.integers(len(PATHS)))]
            *tables, key = path.split(".")
            head = f"[{'.'.join(tables)}]\n" if tables else ""
            data = bytearray(f"{head}{key} = {_random_value(path, rng)}\n".encode())
        target = tmp / f"case{i}.toml"
        target.write_bytes(bytes(data))
        yield f"file/{how}", target, SHORT


def _raw_cases(rng: np.random.Generator, count: int):
    for _ in range(count):
        if rng.uniform() < 0.5:
            item = _random_text(rng, int(rng.integers(1, 30)))
        else:
            item = f"{PATHS[int(rng.integers(len(PATHS)))]}={_random_text(rng, 12)}"
        yield "raw", None, ["robots.count=6", *SHORT, item]


def fuzz(seed: int, n_override: int, n_file: int, n_raw: int, budget: int, tmp: Path):
    rng = np.random.default_rng(seed)
    outcomes: Counter[str] = Counter()
    bugs: list[str] = []
    cases = [
        *_override_cases(rng, n_override),
        *_structured_cases(rng, n_override // 4),
        *_file_cases(rng, n_file, tmp),
        *_raw_cases(rng, n_raw),
    ]
    for base, source, overrides in cases:
        outcome, problem = run_case(source, overrides, budget, tmp)
        outcomes[outcome] += 1
        if problem is not None:
            bugs.append(f"[{base}] {source} {overrides}: {problem}")
    return outcomes, bugs


def _report(outcomes: Counter[str], bugs: list[str]) -> str:
    return f"{dict(outcomes)}; {len(bugs)} bugs:\n" + "\n".join(bugs[:25])


def test_fuzz_scenarios_quick(tmp_path: Path):
    outcomes, bugs = fuzz(seed=8, n_override=900, n_file=120, n_raw=120, budget=200, tmp=tmp_path)
    assert not bugs, _report(outcomes, bugs)
    # The generator reaches every outcome: refusals, loads and real runs.
    assert outcomes["refused"] > 50 and outcomes["ran"] > 20, dict(outcomes)


@pytest.mark.fuzz
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_fuzz_scenarios_long(seed: int, tmp_path: Path):
    outcomes, bugs = fuzz(
        seed=1000 + seed, n_override=1500, n_file=200, n_raw=200, budget=1000, tmp=tmp_path
    )
    assert not bugs, _report(outcomes, bugs)


def test_every_numeric_field_has_an_upper_bound():
    """Finite is not enough: each number has a range a physical swarm stays in."""
    unbounded = []
    for path, info in INFO.items():
        ann = info.annotation
        numeric = sc._is_number_type(ann) and not _literal_choices(ann)
        if not numeric or "tuple" in str(ann):
            continue
        extra = info.json_schema_extra or {}
        has_upper = (
            any(isinstance(m, annotated_types.Le | annotated_types.Lt) for m in info.metadata)
            or "allowed" in extra
        )
        if not has_upper:
            unbounded.append(path)
    assert not unbounded, f"numeric fields without an upper bound: {unbounded}"
