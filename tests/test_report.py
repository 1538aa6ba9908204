"""analyze(): outputs, Table I CSV, metrics.json, and a report whose figures all load.

The figures are checked twice: always by decoding every ``data:`` URI of report.html
with Pillow, and — when Chromium is installed — by opening the file in headless
Chromium and asking the browser whether every image loaded (skipped otherwise).
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
import re
import shutil
import subprocess
import warnings
from html.parser import HTMLParser
from pathlib import Path

import pytest
from PIL import Image

from swarmlink.analysis import analyze, print_summary
from swarmlink.analysis import figures as F
from swarmlink.errors import LogError, SwarmlinkError
from swarmlink.logs.readers import LogWarning, load

DATA = Path(__file__).parent / "data" / "fieldlogs"
CHROMIUM = next(
    (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)),
    None,
)


def _analyze(src, out, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = analyze(src, out, **kw)
    return result, caught


@pytest.fixture(scope="module")
def field_result(tmp_path_factory):
    # Tables only (figures are the slow part; the simulator run below draws them all).
    return _analyze(DATA / "tri", tmp_path_factory.mktemp("tri_report"), make_figures=False)


@pytest.fixture(scope="module")
def sim_result(tmp_path_factory):
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    run = tmp_path_factory.mktemp("fs30r")
    run_scenario(load_scenario("field-study", ["duration_s=30"]), run, progress=False)
    result, _ = _analyze(run, None)
    return result


class _Images(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.srcs: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.srcs.append(dict(attrs).get("src", ""))


def _decoded_images(html_path: Path) -> list[Image.Image]:
    parser = _Images()
    parser.feed(html_path.read_text(encoding="utf-8"))
    images = []
    for src in parser.srcs:
        match = re.fullmatch(r"data:image/png;base64,([A-Za-z0-9+/=]+)", src)
        assert match, f"image not embedded as a PNG data URI: {src[:60]}"
        img = Image.open(io.BytesIO(base64.b64decode(match[1], validate=True)))
        img.load()
        images.append(img)
    return images


# -- field logs (no truth) ---------------------------------------------------------------


def test_field_outputs_and_table1_csv(field_result):
    result, caught = field_result
    out = result.out_dir
    assert result.kind == "field" and result.robots == (1, 2, 3)
    for name in ("report.md", "report.html", "table1.csv", "metrics.json"):
        assert (out / name).is_file()
    with open(out / "table1.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == [
        "robot",
        "neighbor_a",
        "neighbor_b",
        "lacking_a",
        "lacking_b",
        "corr_ab",
        "lacking_all",
    ]
    assert [r[:3] for r in rows[1:]] == [["1", "2", "3"], ["2", "1", "3"], ["3", "1", "2"]]
    values = [[float(x) for x in r[3:]] for r in rows[1:]]
    assert values[0] == pytest.approx([2 / 6, 2 / 6, 0.25, 1 / 6])
    assert values[2][2] == pytest.approx(-2 / math.sqrt(40))
    assert all(0 <= v <= 1 for r in values for k, v in enumerate(r) if k != 2)
    # The late start is a warning: kept in the result and passed on to the caller.
    assert len(result.warnings) == 1 and "robot 2's counter started" in result.warnings[0]
    assert any(issubclass(w.category, LogWarning) for w in caught)


def test_field_metrics_json_and_markdown(field_result):
    result, _ = field_result
    doc = json.loads((result.out_dir / "metrics.json").read_text())
    assert doc["kind"] == "field" and doc["robots"] == [1, 2, 3]
    assert doc["start_source"] == "alg"
    assert [r["robot"] for r in doc["table1"]] == [1, 2, 3]
    assert doc["tables"]["alg_summary"][0]["mean_origins"] == pytest.approx(10 / 6)
    assert doc["tables"]["table_coverage"][3]["stale_fraction"] is None  # NaN → null
    assert doc["figures"] == {}
    md = (result.out_dir / "report.md").read_text()
    assert "| 1 | 2 | 3 | 0.333 | 0.333 | +0.250 | 0.167 |" in md
    assert "| 3 | 1 | 2 | 0.167 | 0.333 | -0.316 | 0.000 |" in md


def test_field_only_figures(tmp_path):
    """Without truth the figures take positions and distances from the tel logs."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        data = load(DATA / "tri")
    for fn, arg in ((F.plot_trajectories, data), (F.plot_lej, data), (F.plot_timing, data)):
        png, pdf = fn(arg, tmp_path / fn.__name__)
        assert Image.open(png).width > 500 and pdf.read_bytes().startswith(b"%PDF")
    assert F.plot_delivery(data.links, tmp_path / "d") == []  # no links.parquet


def test_bad_logs_still_give_a_report(tmp_path):
    result, _ = _analyze(DATA / "bad", tmp_path, make_figures=False)
    assert len(result.table1) == 3
    html = (tmp_path / "report.html").read_text()
    assert "x2" in html and "truncated" in html  # the warnings are listed
    assert len(result.warnings) == 7


# -- simulator run ----------------------------------------------------------------------------


def test_sim_report_has_every_figure_and_they_decode(sim_result):
    assert sim_result.kind == "run"
    assert set(sim_result.figures) == {
        "trajectories",
        "timing",
        "alg",
        "neighbors",
        "lej",
        "delivery",
    }
    images = _decoded_images(sim_result.paths["report_html"])
    assert len(images) == len(sim_result.figures)
    for img in images:
        assert img.format == "PNG" and img.width >= 600 and img.height >= 300
        # ~3.5 in at 200 dpi: a paper column.
        assert img.width <= 800
    html = sim_result.paths["report_html"].read_text()
    assert 'src="data:image/png;base64,' in html and '<img src="http' not in html
    assert sim_result.summary["true_graph_range_m"] > 0
    assert len(sim_result.table1) == 3


def test_print_summary(sim_result):
    from rich.console import Console

    console = Console(record=True, width=120)
    print_summary(sim_result, console)
    text = console.export_text()
    assert "Table I" in text and "iters with no msg" in text
    for rid in ("24", "25", "26"):
        assert f"│    {rid} │" in text
    assert "report.html" in text and "delivery ratio" in text


def test_law_run_lambda2_figure(tmp_path):
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    run_scenario(load_scenario("ghedini-2017", ["duration_s=2"]), tmp_path / "run", progress=False)
    data = load(tmp_path / "run")
    paths = F.plot_lambda2(data.truth, tmp_path / "lambda2")
    assert [p.name for p in paths] == ["lambda2.png", "lambda2.pdf"]
    assert Image.open(paths[0]).width > 500
    # No estimates (scripted field run): no λ2 figure, no crash.
    assert F.plot_lambda2(data.truth.assign(lambda2_est=float("nan")), tmp_path / "x") == []
    assert F.plot_alg(None, tmp_path / "y") == []


# -- the browser's view ----------------------------------------------------------------------

_PROBE = (
    "<script>window.addEventListener('load',()=>{const imgs=[...document.images];"
    "const ok=imgs.filter(i=>i.complete&&i.naturalWidth>0).length;"
    "const p=document.createElement('pre');p.id='probe';"
    "p.textContent='IMAGES '+imgs.length+' LOADED '+ok;document.body.appendChild(p);});"
    "</script>"
)


def _chromium_counts(html_file: Path) -> tuple[int, int]:
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=10000",
            "--dump-dom",
            html_file.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    match = re.search(r"IMAGES (\d+) LOADED (\d+)", proc.stdout)
    assert match, f"no probe output from chromium (rc={proc.returncode}): {proc.stderr[-500:]}"
    return int(match[1]), int(match[2])


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")
def test_report_opens_in_headless_chromium(sim_result, tmp_path):
    html = sim_result.paths["report_html"].read_text(encoding="utf-8")
    # One corrupt image added on purpose: the probe must see it fail and all others load.
    broken = '<img src="data:image/png;base64,AAAA">'
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("</body>", broken + _PROBE + "</body>"), encoding="utf-8")
    total, loaded = _chromium_counts(probe)
    n = len(sim_result.figures)
    assert (total, loaded) == (n + 1, n)


# -- bad sources (issue 8): a one-line LogError, nothing written --------------------------------


def test_analyze_bad_sources_raise_one_line_log_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    afile = tmp_path / "afile"
    afile.write_text("x")
    for source, reason in (
        (empty, "no field logs"),
        (afile, "not a folder"),
        (Path("/dev/null"), "not a folder"),
        (tmp_path / "missing", "No such file or directory"),
    ):
        with pytest.raises(LogError, match=reason) as err:
            analyze(source, make_figures=False)
        assert isinstance(err.value, SwarmlinkError) and "\n" not in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "empty"]
    assert list(empty.iterdir()) == []  # no analysis/ folder left behind


def test_analyze_reissues_the_warnings_before_a_log_error(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "0.000000-0.000000-tel-1.csv").write_bytes(b"\xff\xfe\n")
    (logs / "0.000000-0.000000-alg-1.csv").mkdir()
    with pytest.warns(LogWarning) as rec, pytest.raises(LogError, match="no valid line"):
        analyze(logs, tmp_path / "out", make_figures=False)
    where = {(w.message.path.name, w.message.line) for w in rec}
    assert ("0.000000-0.000000-tel-1.csv", 1) in where
    assert ("0.000000-0.000000-alg-1.csv", None) in where
    assert not (tmp_path / "out").exists()


def test_analyze_out_that_cannot_be_created(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where the report folder should go")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with pytest.raises(LogError, match="cannot create the report folder"):
            analyze(DATA / "tri", blocker, make_figures=False)


def test_duplicated_tel_line_analyses_like_the_clean_logs(tmp_path):
    logs = tmp_path / "tri"
    shutil.copytree(DATA / "tri", logs, ignore=shutil.ignore_patterns("analysis"))
    tel = next(logs.glob("*-tel-2.csv"))
    lines = tel.read_text().splitlines(keepends=True)
    tel.write_text("".join([*lines[:4], lines[3], *lines[4:]]))
    result, caught = _analyze(logs, tmp_path / "out", make_figures=False)
    clean, _ = _analyze(DATA / "tri", tmp_path / "clean", make_figures=False)
    assert any("repeats line 4's (a duplicated line)" in str(w.message) for w in caught)
    assert result.table1.equals(clean.table1)
    for name in ("alg_summary", "rob_summary", "lej_error", "table_coverage"):
        assert result.metrics[name].equals(clean.metrics[name]), name
    doc = json.loads(result.paths["metrics_json"].read_text())
    assert any("duplicated line" in w for w in doc["warnings"])


def test_a_new_analysis_never_mixes_with_an_earlier_report(tmp_path):
    from swarmlink.analysis.report import FIGURE_NAMES
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    run = tmp_path / "run"
    run_scenario(load_scenario("field-study", ["duration_s=10"]), run, progress=False)
    _analyze(run, tmp_path / "rep")
    assert (tmp_path / "rep" / "trajectories.png").is_file()
    (tmp_path / "rep" / "notes.txt").write_text("mine")
    _analyze(run, tmp_path / "rep", make_figures=False)
    left = sorted(p.name for p in (tmp_path / "rep").iterdir())
    assert not [name for name in left if name.split(".")[0] in FIGURE_NAMES]
    assert "notes.txt" in left and "report.html" in left
