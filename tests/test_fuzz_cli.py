"""Fuzzed command lines: every one ends in success or one ``error:`` line, never a bug.

Seeded; the default run tries ``N_DEFAULT`` command lines, ``pytest -m fuzz`` many more.
Each case is a random command line built from the real commands, options and scenario
fields, mixed with hostile tokens (bad numbers, paths that are files or devices, unicode,
empty strings). What must hold:

* the exit status is 0 (it worked) or 2 (bad input) — 1 would be an internal error;
* status 2 prints exactly one ``error:`` line, and every other line is a ``warning:``;
* no Python traceback, no raw numpy warning.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from swarmlink.cli import app
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import Scenario, _model_fields_flat, load_scenario

runner = CliRunner()
N_DEFAULT = 60
N_LONG = 1500

FIELDS = [
    f"{prefix}.{name}" if prefix else name for prefix, name, _ in _model_fields_flat(Scenario)
]
VALUES = [
    "0",
    "-1",
    "1",
    "2",
    "0.5",
    "1e308",
    "-1e308",
    "1e-308",
    "inf",
    "-inf",
    "nan",
    "true",
    "false",
    "100000000000000000000",
    "'x'",
    '"../../x"',
    "[]",
    "[1, 2]",
    "[[1, 2], [3]]",
    "{a = 1}",
    "",
    "é",
    "\x00",
    "ideal",
    "stochastic",
    "1 2",
    "=",
    '"/abs/path"',
    "[inf, 1]",
    "[nan, nan]",
    "9" * 40,
]
TOKENS = [
    "",
    "-",
    "--",
    "--set",
    "=",
    "é",
    "\x7f",
    "-x",
    "--out",
    "--seed",
    "--help",
    "1e9",
    "../../..",
    "/dev/null",
    "run",
    "analyze",
    "*",
    "'",
    '"',
]


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    """Paths a user might point a command at: a run, a file, an empty and a full folder."""
    base = tmp_path_factory.mktemp("fuzzcli")
    run_dir = base / "run"
    run_scenario(load_scenario("khepera-lab", ["duration_s=0.5"]), run_dir, progress=False)
    (base / "file.txt").write_text("not a folder\n")
    (base / "empty").mkdir()
    (base / "full").mkdir()
    (base / "full" / "notes.csv").write_text("a,b\n1,2\n")
    return {
        "run": str(run_dir),
        "file": str(base / "file.txt"),
        "empty": str(base / "empty"),
        "full": str(base / "full"),
        "missing": str(base / "missing"),
        "under_file": str(base / "file.txt" / "x"),
        "devnull": "/dev/null",
        "new": str(base / "new"),
    }


def _command_line(rng: np.random.Generator, places: dict[str, str], case: int) -> list[str]:
    def pick(seq):
        return seq[int(rng.integers(len(seq)))]

    def place():
        key = pick(sorted(places))
        path = places[key]
        return f"{places['new']}-{case}" if key == "new" else path

    kind = pick(["run", "run", "run", "analyze", "analyze", "demo", "scenarios", "version", "junk"])
    if kind == "junk":
        return [pick(TOKENS) for _ in range(int(rng.integers(0, 4)))]
    if kind == "run":
        args = [
            "run",
            pick(
                [
                    "khepera-lab",
                    "ghedini-2017",
                    "field-study",
                    "dispersal",
                    "nope",
                    places["file"],
                    places["devnull"],
                    places["empty"],
                    "",
                ]
            ),
        ]
        for _ in range(int(rng.integers(0, 4))):
            args += ["--set", f"{pick(FIELDS)}={pick(VALUES)}"]
        if rng.random() < 0.3:
            args += ["--seed", pick(["0", "-1", "1e3", "x", "99999999999999999999999", ""])]
        if rng.random() < 0.5:
            args += ["--out", place()]
        if rng.random() < 0.3:
            args += ["--force"]
        if rng.random() < 0.2:
            args.insert(int(rng.integers(1, len(args) + 1)), pick(TOKENS))
        # Keep every run short and small; what was fuzzed above still counts for
        # validation (a bad value fails before these win), later ones override.
        return [
            *args,
            "--set",
            "duration_s=0.3",
            "--set",
            "robots.count=8",
            "--set",
            "robots.init=uniform",
            "--set",
            "mode=law",
            "--quiet",
        ]
    if kind == "analyze":
        args = ["analyze", place()]
        if rng.random() < 0.5:
            args += ["--out", place()]
        return [*args, "--no-figures"]
    if kind == "demo":
        # Only outputs that must fail before the 350 s simulation starts.
        return [
            "demo",
            "--out",
            pick([places["file"], places["full"], places["under_file"], places["devnull"]]),
        ]
    return [kind, *([pick(TOKENS)] if rng.random() < 0.3 else [])]


def _check(args: list[str]) -> None:
    result = runner.invoke(app, args)
    text = result.output
    shown = f"args={args!r}\n{text}"
    assert result.exit_code in (0, 2), shown
    assert "Traceback" not in text and "RuntimeWarning" not in text, shown
    assert result.exception is None or isinstance(result.exception, SystemExit), shown
    if result.exit_code == 2:
        body = [line for line in text.splitlines() if line.strip()]
        errors = [line for line in body if line.startswith("error:")]
        assert len(errors) == 1, shown
        assert all(line.startswith(("error:", "warning:")) for line in body), shown


def _cases(seed: int, n: int, places) -> list[list[str]]:
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    return [_command_line(rng, places, k) for k in range(n)]


def _check_all(cases: list[list[str]]) -> None:
    failures = []
    for args in cases:
        try:
            _check(args)
        except AssertionError as exc:
            failures.append(str(exc).split("\nassert")[0])
    assert not failures, f"{len(failures)} of {len(cases)} failed:\n" + "\n".join(failures[:10])


def test_fuzzed_command_lines(places):
    _check_all(_cases(2026, N_DEFAULT, places))


@pytest.mark.fuzz
def test_fuzzed_command_lines_long(places):
    _check_all(_cases(7, N_LONG, places))
