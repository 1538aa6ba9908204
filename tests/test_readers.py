"""Readers of field logs, ROSBuzz logs and run directories (hand-written logs, sim round trip).

The fixtures and every expected number are described in tests/data/fieldlogs/README.md.
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from swarmlink.errors import LogError
from swarmlink.logs.readers import (
    COUNTER_SLACK,
    MAX_LINE_BYTES,
    LogWarning,
    discover_field_logs,
    load,
    load_field_logs,
    parse_field_log_name,
    read_alg,
    read_lej,
    read_rob,
    read_rosbuzz_log,
    read_tel,
)

DATA = Path(__file__).parent / "data" / "fieldlogs"
TRI = DATA / "tri"
BAD = DATA / "bad"
P1, P2, P3 = "0.000000--10.000000", "0.000000--9.999900", "0.000100--10.000000"


def _load(path, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = load_field_logs(path, **kw) if "start_steps" in kw else load(path)
    return out, [w.message for w in caught if issubclass(w.category, LogWarning)]


def _where(messages) -> set[tuple[str, int | None]]:
    return {(m.path.name if m.path else None, m.line) for m in messages}


# -- names and discovery ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("29.067806--13.662908-alg-24.csv", (29.067806, -13.662908, "alg", 24)),
        ("-33.500000--70.250000-tel-3.csv", (-33.5, -70.25, "tel", 3)),
        ("45.000000-7.500000-rob-12.csv", (45.0, 7.5, "rob", 12)),
        ("0.0-0.0-lej-1.csv", (0.0, 0.0, "lej", 1)),
        ("29.06---13.66-alg-24.csv", None),
        ("29.067806--13.662908-foo-24.csv", None),
        ("29.067806--13.662908-alg-x.csv", None),
    ],
)
def test_parse_field_log_name(name, expected):
    assert parse_field_log_name(name) == expected


def test_discover_finds_every_robot_and_kind():
    files = discover_field_logs(TRI)
    assert sorted(files["robot"].unique()) == [1, 2, 3]
    assert (
        files.groupby("robot")["kind"].apply(sorted).tolist() == [["alg", "lej", "rob", "tel"]] * 3
    )
    starts = files.drop_duplicates("robot").set_index("robot")
    assert starts.at[2, "start_lon"] == pytest.approx(-9.9999)
    assert starts.at[3, "start_lat"] == pytest.approx(0.0001)


def test_second_start_in_one_folder_is_reported(tmp_path):
    for p in TRI.glob("*.csv"):
        shutil.copy(p, tmp_path / p.name)
    (tmp_path / "1.000000-1.000000-alg-1.csv").write_text("1,3,1.000000\n")
    with pytest.warns(LogWarning, match="this start is ignored") as rec:
        files = discover_field_logs(tmp_path)
    assert any(w.message.path.name == "1.000000-1.000000-alg-1.csv" for w in rec)
    assert (files[files["robot"] == 1]["prefix"] == P1).all()


# -- the four formats ---------------------------------------------------------------------


def test_read_tel():
    tel = read_tel(TRI / f"{P2}-tel-2.csv")
    assert list(tel.columns) == ["robot", "counter", "lat", "lon", "line"]
    assert tel["counter"].tolist() == list(range(7))
    assert tel["lon"].iloc[-1] == pytest.approx(-9.9993)
    assert tel["line"].tolist() == list(range(1, 8))
    assert tel["counter"].dtype == np.int64


def test_read_alg_and_rob():
    alg = read_alg(TRI / f"{P1}-alg-1.csv")
    assert len(alg) == 16
    assert alg[["origin", "value"]].iloc[10].tolist() == [2, 4.0]
    rob = read_rob(TRI / f"{P3}-rob-3.csv")
    assert rob["neighbors"].tolist()[:2] == [(3,), (2, 3)]
    assert rob["neighbors"].iat[6] == ()  # "3,2,5.000000,," : an empty neighbour table
    assert rob["n_listed"].tolist() == [1, 2, 2, 2, 2, 2, 0, 2, 2, 2]
    assert rob["counter"].tolist() == [1, 2, 3, 3, 4, 4, 5, 6, 7, 7]


def test_read_lej():
    entries, lines = read_lej(TRI / f"{P1}-lej-1.csv")
    assert lines["n_entries"].tolist() == [0, 1, 2, 2, 2, 2, 1, 2]
    first = entries.iloc[0]
    assert (first["neighbor"], first["distance_m"], first["line"]) == (3, 11.0, 2)
    assert entries[entries["line"] == 3]["azimuth_rad"].tolist() == pytest.approx([1.570796, 0.0])


@pytest.mark.parametrize(
    ("kind", "line", "reason"),
    [
        ("rob", "1,2,3.000000,,,1,x2", "not a non-negative integer"),
        ("rob", "1,2,3.000000,,,1,2.5", "not a non-negative integer"),
        ("rob", "1,2,3.000000,,,1,-2", "not a non-negative integer"),
        ("rob", "1,2,3.000000,1,2", "rob line must be"),
        ("rob", "1,2,3.500000,,,1", "whole number"),
        ("alg", "1,3", "needs 3 fields"),
        ("alg", "1,1,4.000000", "receiver itself"),
        ("alg", "1,3,nan", "not a number"),
        ("alg", "1,3,1e999", "not finite"),
        ("tel", "2,0.000000,0.000000,-10.000000", "for robot 2"),
        ("tel", "1,0.000000,91.000000,-10.000000", "not a latitude"),
        ("lej", "neighof,1,2,11.0", "threes"),
        ("lej", "neighbour,1", "neighof"),
        ("lej", "neighof,1,2,-1.000000,0.000000", "negative"),
    ],
)
def test_bad_line_is_reported_not_misparsed(tmp_path, kind, line, reason):
    good = {
        "rob": "1,2,2.000000,,,1,3",
        "alg": "1,3,2.000000",
        "tel": "1,1.000000,0.000000,-10.000000",
        "lej": "neighof,1,2,11.000000,0.000000",
    }[kind]
    path = tmp_path / f"0.000000--10.000000-{kind}-1.csv"
    path.write_text(f"{good}\n{line}\n{good}\n")
    reader = {"rob": read_rob, "alg": read_alg, "tel": read_tel}.get(kind)
    with pytest.warns(LogWarning, match=reason) as rec:
        out = reader(path) if reader else read_lej(path)[1]
    assert [(w.message.path, w.message.line) for w in rec] == [(path, 2)]
    assert f"{path}:2:" in str(rec[0].message)
    assert out["line"].tolist() == [1, 3]


def test_truncated_last_line(tmp_path):
    path = tmp_path / "0.000000--10.000000-tel-1.csv"
    path.write_bytes(b"1,0.000000,0.000000,-10.000000\n1,1.000000,0.000000,-10.00")
    with pytest.warns(LogWarning, match="truncated") as rec:
        tel = read_tel(path)
    assert rec[0].message.line == 2
    assert len(tel) == 1
    # Without its newline but with every decimal of %f, the last line is complete.
    path.write_bytes(b"1,0.000000,0.000000,-10.000000\n1,1.000000,0.000000,-10.000000")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_tel(path)) == 2
    # A rob line ends in an id: "…,2" may be a cut "…,25", so it is always dropped.
    rob = tmp_path / "0.000000--10.000000-rob-1.csv"
    rob.write_bytes(b"1,2,0.000000,,,1\n1,2,1.000000,,,1,2")
    with pytest.warns(LogWarning, match="truncated"):
        assert len(read_rob(rob)) == 1


def test_corrupted_bytes_and_warning_limit(tmp_path):
    path = tmp_path / "0.000000--10.000000-alg-1.csv"
    body = b"1,3,1.000000\n" + b"\x00\x00\x00\n" + b"1,3,\xff\n" + b"junk\n" * 12 + b"1,3,2.0\n"
    path.write_bytes(body)
    with pytest.warns(LogWarning) as rec:
        alg = read_alg(path)
    assert alg["value"].tolist() == [1.0, 2.0]
    lines = [w.message.line for w in rec]
    assert lines[:10] == list(range(2, 12))
    assert lines[10] is None and "4 more bad lines" in str(rec[10].message)
    assert "NUL" in str(rec[0].message) and "non-ASCII" in str(rec[1].message)


def test_tel_counter_start_and_jumps(tmp_path):
    path = tmp_path / "0.000000--10.000000-tel-1.csv"
    path.write_text(
        "1,2.000000,0.000000,-10.000000\n1,3.000000,0.000000,-10.000000\n"
        "1,7.000000,0.000000,-10.000000\n1,8.000000,0.000000,-10.000000\n"
        "1,40.000000,0.000000,-10.000000\n"
    )
    for kind in ("alg", "rob", "lej"):
        (tmp_path / f"0.000000--10.000000-{kind}-1.csv").write_text("")
    logs, msgs = _load(tmp_path)
    where = {(m.line, str(m).split(": ", 1)[1].split(" (")[0]) for m in msgs if m.line}
    assert (1, "counter starts at 2, not 0") in where
    assert (3, "counter jumps from 3 to 7") in where
    # A jump at the last line has nothing after it to confirm it: a corrupted counter.
    assert (5, "counter 40 jumps 32 ahead of line 4's at the last line") in where
    assert logs.field.tel["counter"].tolist() == [2, 3, 7, 8]
    assert logs.field.iterations.iloc[0][["first", "last"]].tolist() == [2, 8]


# -- the whole directory ------------------------------------------------------------------

# Iteration of each alg line, per robot (README: receiver tables).
ALG_ITERATIONS = {
    1: [1, 2, 2, 2, 3, 3, 4, 4, 6, 6, 6, 6, 7, 7, 7, 7],
    2: [0, 0, 1, 1, 2, 2, 2, 2, 4, 4, 5, 5, 5, 5, 6, 6],
    3: [1, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 6, 6, 7, 7, 7, 7],
}
ALG_DIRECT_LINES = {
    1: [1, 3, 4, 6, 8, 10, 12, 14, 16],
    2: [1, 2, 4, 6, 8, 10, 12, 14, 16],
    3: [1, 2, 4, 6, 8, 10, 12, 14, 16, 18],
}


def test_field_dir_alg_placement_and_clock():
    data, msgs = _load(TRI)
    logs = data.field
    assert data.kind == "field" and logs.robots == (1, 2, 3)
    for rid in (1, 2, 3):
        alg = logs.alg[logs.alg["robot"] == rid]
        assert alg["iteration"].tolist() == ALG_ITERATIONS[rid]
        assert alg[alg["direct"]]["line"].tolist() == ALG_DIRECT_LINES[rid]
    assert logs.start_step.to_dict() == {1: 0.0, 2: 1.0, 3: 0.0}
    assert logs.start_source == "alg"
    assert logs.iterations[["first", "last"]].values.tolist() == [[0, 7], [0, 6], [0, 7]]
    assert logs.lej_lines[logs.lej_lines["robot"] == 2]["iteration"].tolist() == list(range(7))
    # The only warning on a clean directory: robot 2 entered the experiment 1 step late.
    assert len(msgs) == 1 and _where(msgs) == {(f"{P2}-tel-2.csv", 1)}
    assert "started 1 step after robot 1" in str(msgs[0])
    assert data.rosbuzz is not None and len(data.rosbuzz.steps) == 5


def test_given_start_steps_are_used():
    logs, msgs = _load(TRI, start_steps={1: 10, 2: 11, 3: 10}, start_source="truth")
    assert logs.start_source == "truth"
    assert logs.step_of(np.array([2]), np.array([3])).tolist() == [14.0]
    assert "aligned by truth" in str(msgs[0])


def test_bad_directory_every_defect_named_and_rest_analysed():
    data, msgs = _load(BAD)
    where = _where(msgs)
    expected = {
        (f"{P1}-alg-1.csv", 6),  # garbage line
        (f"{P1}-rob-1.csv", 4),  # non-integer neighbour id
        (f"{P2}-tel-2.csv", 7),  # truncated last line
        (f"{P3}-lej-3.csv", None),  # missing file
        (f"{P3}-alg-3.csv", None),  # empty file
        ("logger_1_0.log", 4),  # ROSBuzz line with missing fields
        (f"{P2}-tel-2.csv", 1),  # robot 2's counter started late
    }
    assert where == expected
    text = {(m.path.name, m.line): str(m) for m in msgs}
    assert "missing" in text[f"{P3}-lej-3.csv", None]
    assert "empty file" in text[f"{P3}-alg-3.csv", None]
    logs = data.field
    assert len(logs.alg[logs.alg["robot"] == 1]) == 16
    assert len(logs.tel[logs.tel["robot"] == 2]) == 6
    assert logs.lej[logs.lej["robot"] == 3].empty
    # Robot 2's iterations still reach counter 6 (its rob log goes on).
    assert logs.iterations.set_index("robot").at[2, "last"] == 6
    # The lost rob line of t3: alg re-synchronised on the next direct value.
    alg1 = logs.alg[logs.alg["robot"] == 1].set_index("line")["iteration"]
    assert alg1.loc[[5, 7, 8, 9]].tolist() == [4, 4, 4, 4]
    assert alg1.loc[10:].tolist() == [6, 6, 6, 6, 7, 7, 7, 7]
    assert logs.start_step.to_dict() == {1: 0.0, 2: 1.0, 3: 0.0}
    assert data.rosbuzz.steps["step"].tolist() == [0, 1, 2, 4]


def test_rosbuzz_reader():
    log = read_rosbuzz_log(TRI / "rosbuzz" / "logger_1_0.log")
    s = log.steps
    assert s["time_ns"].tolist() == [0, 100000000, 202000000, 303000000, 404000000]
    assert s["neighbor_count"].tolist() == [0, 1, 2, 2, 2]
    assert s["state"].tolist() == ["alive"] * 5
    assert len(log.neighbors) == 7 and len(log.packets) == 4
    pk = log.packets.iloc[1]
    assert (pk["step"], pk["sender"], pk["size"], pk["sent_ns"]) == (2, 2, 158, 101000000)
    nb = log.neighbors[log.neighbors["step"] == 4]
    assert nb["range_m"].tolist() == pytest.approx([44.4779707, 11.1194927])


def test_missing_and_unrecognised_directories(tmp_path):
    (tmp_path / "afile.csv").write_text("1,2,3.000000\n")
    cases = {
        tmp_path / "nope": "No such file or directory",
        tmp_path / "afile.csv": "not a folder",
        Path("/dev/null"): "not a folder",
        tmp_path: "no field logs",
    }
    for path, reason in cases.items():
        with pytest.raises(LogError, match=reason) as err:
            load(path)
        text = str(err.value)
        assert text.startswith(f"{path}: ") and "\n" not in text
        assert isinstance(err.value, ValueError)
    # Log names, but no log: every file empty, a folder or unreadable.
    (tmp_path / f"{P1}-tel-1.csv").write_text("")
    (tmp_path / f"{P1}-alg-1.csv").mkdir()
    (tmp_path / f"{P1}-rob-1.csv").write_bytes(b"\x00\xff\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(LogError, match="no valid line in 2 field log files"):
            load(tmp_path)
    assert (f"{P1}-alg-1.csv", None) in _where(w.message for w in caught)


# -- round trip through the simulator -------------------------------------------------------


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    out = tmp_path_factory.mktemp("fs30")
    run_scenario(load_scenario("field-study", ["duration_s=30"]), out, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        return load(out)


def test_sim_start_steps_truth_radio_and_logs_agree(sim_run):
    logs = sim_run.field
    assert logs.start_source == "truth"
    # A robot sends its first message at the step it starts: radio.parquet says when.
    radio = sim_run.radio
    first_send = radio[radio["n_messages"] > 0].groupby("robot")["step"].min()
    assert logs.start_step.astype(int).to_dict() == first_send.to_dict()
    # The logs alone (no truth) give the same start differences.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        alone = load_field_logs(sim_run.directory / "field")
    assert (alone.start_step - alone.start_step.min()).to_dict() == (
        logs.start_step - logs.start_step.min()
    ).to_dict()
    assert logs.placement["alg_placed"].tolist() == logs.placement["alg_lines"].tolist()


def test_sim_rob_lines_are_the_received_nonempty_packets(sim_run):
    """Exact: each rob line (r, j, c) is a packet from a started j at r's step start+c."""
    logs, rb = sim_run.field, sim_run.rosbuzz
    start = logs.start_step.astype(int).to_dict()
    step_of_send = rb.steps.set_index(["robot", "time_ns"])["step"]
    pk = rb.packets
    send_step = step_of_send.reindex(pd.MultiIndex.from_arrays([pk["sender"], pk["sent_ns"]]))
    assert send_step.notna().all()
    nonempty = send_step.to_numpy() >= pk["sender"].map(start).to_numpy()
    for rid in logs.robots:
        sel = (pk["robot"] == rid).to_numpy() & nonempty & (pk["step"] >= start[rid]).to_numpy()
        expected = sorted(zip(pk["step"][sel] - start[rid], pk["sender"][sel], strict=True))
        rob = logs.rob[logs.rob["robot"] == rid]
        assert sorted(zip(rob["counter"], rob["sender"], strict=True)) == expected
        assert len(expected) > 100


def test_sim_lej_is_the_rosbuzz_neighbour_table(sim_run):
    logs, rb = sim_run.field, sim_run.rosbuzz
    for rid in logs.robots:
        start = int(logs.start_step[rid])
        lej = logs.lej[logs.lej["robot"] == rid]
        nb = rb.neighbors[(rb.neighbors["robot"] == rid) & (rb.neighbors["step"] >= start)]
        a = lej.assign(step=lej["iteration"] + start).sort_values(["step", "neighbor"])
        b = nb.sort_values(["step", "neighbor"])
        assert a[["step", "neighbor"]].values.tolist() == b[["step", "neighbor"]].values.tolist()
        # %f of a float32 vs %.7f of the float64: a few 1e-6 m apart.
        np.testing.assert_allclose(a["distance_m"], b["range_m"], atol=2e-5, rtol=1e-6)


# -- bad input, by category (issue 8): each problem a warning at its file and line, -------
# -- the rest read exactly as in the clean logs -------------------------------------------


def _tri_copy(tmp_path: Path) -> Path:
    folder = tmp_path / "tri"
    shutil.copytree(TRI, folder)
    return folder


def _set_line(path: Path, number: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


_KEYS = {
    "tel": ("tel", ["robot", "counter", "lat", "lon", "line"]),
    "alg": ("alg", ["robot", "origin", "value", "line"]),
    "rob": ("rob", ["robot", "sender", "counter", "n_listed", "line"]),
    "lej": ("lej_lines", ["robot", "n_entries", "line"]),
}


@pytest.mark.parametrize(
    ("kind", "number", "text", "reason"),
    [
        ("tel", 4, "1,12345678901234567890.000000,0.000000,-10.000000", "Buzz counts in 32-bit"),
        ("tel", 4, "1,1000000000000.000000,0.000000,-10.000000", "at most 16777216"),
        ("tel", 4, "1,300000000.000000,0.000000,-10.000000", "at most 16777216"),
        ("tel", 4, f"1,{COUNTER_SLACK + 100:f},0.000000,-10.000000", "out of range for this robot"),
        ("tel", 4, "1,3.000000,12345678901234567890,-10.000000", "not a latitude/longitude"),
        ("tel", 4, "1,3.000000,nan,-10.000000", "'nan' is not a number"),
        ("tel", 4, "1,3.000000,0.000000,1e309", "'1e309' is not finite"),
        ("tel", 4, "1,3.000000,0.000000,-inf", "is not a number"),
        ("tel", 4, "12345678901234567890,3.000000,0.000000,-10.000000", "robot id"),
        ("tel", 4, "1,-3.000000,0.000000,-10.000000", "not a non-negative whole number"),
        ("alg", 4, "1,12345678901234567890,2.000000", "origin id '12345678901234567890' is out"),
        ("alg", 4, "1,3,1e308", "'1e308' is out of range"),
        ("alg", 4, "1,3,-1.000000", "not a non-negative whole number"),
        ("alg", 4, "1,3,5000.000000", "out of range for robot 3's counters"),
        ("alg", 4, "1,-1,2.000000", "not a non-negative integer"),
        ("rob", 4, "1,3,3.000000,,,1,12345678901234567890", "neighbour id in the secondhop"),
        ("rob", 4, "1,12345678901234567890,3.000000,,,1,2", "sender id"),
        ("rob", 4, "1,3,1000000000000.000000,,,1,2", "at most 16777216"),
        ("rob", 4, "1,3,9.000000,,,1,2", "outside the iterations of the robot's tel and lej"),
        ("rob", 2, "1,2,6.000000,,,1,3", "out of order"),
        ("rob", 4, "1,3,2.000000,,,1,2", "repeats line 3"),
        ("lej", 3, "neighof,1,12345678901234567890,22.000000,1.570796", "neighbour id"),
        ("lej", 3, "neighof,1,2,1e308,1.570796,3,11.200000,0.000000", "farther than anywhere"),
        ("lej", 3, "neighof,1,2,nan,1.570796,3,11.200000,0.000000", "not a number"),
        ("lej", 3, "neighof,1,2,1e309,1.570796,3,11.200000,0.000000", "not finite"),
        ("lej", 3, "neighof,1,2,22.000000,10.000000,3,11.200000,0.000000", "azimuth"),
    ],
)
def test_out_of_range_value_is_a_bad_line(tmp_path, kind, number, text, reason):
    folder = _tri_copy(tmp_path)
    path = folder / f"{P1}-{kind}-1.csv"
    _set_line(path, number, text)
    data, msgs = _load(folder)
    text_of = {(m.path.name, m.line): str(m) for m in msgs if m.path is not None}
    assert reason in text_of.get((path.name, number), ""), sorted(text_of.items())
    assert text_of[path.name, number].startswith(f"{path}:{number}: ")
    # Everything else is read exactly as in the clean logs.
    clean, _ = _load(TRI)
    table, cols = _KEYS[kind]
    got = getattr(data.field, table)
    want = getattr(clean.field, table)
    got = got[got["robot"] == 1][cols].reset_index(drop=True)
    want = want[(want["robot"] == 1) & (want["line"] != number)][cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(got, want)


def test_duplicated_tel_line_is_skipped_and_lej_stays_aligned(tmp_path):
    folder = _tri_copy(tmp_path)
    tel = folder / f"{P1}-tel-1.csv"
    lines = tel.read_text().splitlines(keepends=True)
    tel.write_text("".join([*lines[:3], lines[2], *lines[3:]]))  # line 3 twice
    data, msgs = _load(folder)
    assert (tel.name, 4) in _where(msgs)
    assert "counter 2 repeats line 3's (a duplicated line)" in next(
        str(m) for m in msgs if m.path == tel and m.line == 4
    )
    clean, _ = _load(TRI)
    for table in ("tel", "lej", "lej_lines"):
        got = getattr(data.field, table)
        want = getattr(clean.field, table)
        cols = [c for c in want.columns if c != "line"]
        pd.testing.assert_frame_equal(
            got[got["robot"] == 1][cols].reset_index(drop=True),
            want[want["robot"] == 1][cols].reset_index(drop=True),
        )
    # tel has one line more than lej (the duplicate): not reported as a misalignment.
    assert not any("lej has" in str(m) for m in msgs)


def test_duplicated_lej_line_is_reported(tmp_path):
    folder = _tri_copy(tmp_path)
    lej = folder / f"{P1}-lej-1.csv"
    lines = lej.read_text().splitlines(keepends=True)
    lej.write_text("".join([*lines[:4], lines[3], *lines[4:]]))
    _, msgs = _load(folder)
    text = {(m.path.name, m.line): str(m) for m in msgs if m.path}
    assert "lej has 9 lines but tel has 8" in text[lej.name, 9]


def test_rob_counter_spike_at_the_end_does_not_stretch_the_iterations(tmp_path):
    folder = _tri_copy(tmp_path)
    rob = folder / f"{P1}-rob-1.csv"
    _set_line(rob, 9, "1,3,500.000000,,,1,2")  # t7 from 3, corrupted late counter
    data, msgs = _load(folder)
    assert "outside the iterations" in next(str(m) for m in msgs if m.path == rob)
    assert data.field.iterations.set_index("robot").at[1, "last"] == 7
    assert data.field.rob[data.field.rob["robot"] == 1]["line"].tolist() == list(range(1, 9))


def test_ids_without_log_files(tmp_path):
    folder = _tri_copy(tmp_path)
    # A stray id named once: a corrupted field; its line is skipped.
    rob = folder / f"{P1}-rob-1.csv"
    _set_line(rob, 4, "1,9,3.000000,,,1,2")
    data, msgs = _load(folder)
    text = next(str(m) for m in msgs if m.path == rob and m.line == 4)
    assert "robot id 9 has no log files here and is named in only 1 line" in text
    assert 9 not in set(data.field.rob["sender"])
    # A robot whose logs were lost is named in many lines: it stays a robot.
    for path in folder.glob("*-3.csv"):
        path.unlink()
    data, msgs = _load(folder)
    assert data.field.robots == (1, 2)
    assert 3 in set(data.field.rob["sender"]) and 3 in set(data.field.alg["origin"])
    assert not any("robot id 3" in str(m) for m in msgs)


def test_folders_symlinks_and_odd_names(tmp_path):
    folder = _tri_copy(tmp_path)
    (folder / "29.067806--13.662908-alg-24.csv").mkdir()  # a folder named like a log
    os.symlink("loop.csv", folder / "loop.csv")
    os.symlink(folder / "0.0-0.0-rob-5.csv", folder / "0.0-0.0-rob-5.csv")  # a symlink loop
    os.symlink(folder / "gone", folder / "0.0-0.0-tel-6.csv")  # dangling
    (folder / "0.0-0.0-tel-12345678901234567890.csv").write_text("x\n")
    (folder / "95.0-0.0-tel-7.csv").write_text("7,0.000000,95.000000,0.000000\n")
    data, msgs = _load(folder)
    text = {m.path.name: str(m) for m in msgs if m.path is not None and m.line is None}
    assert "a folder, not a file" in text["29.067806--13.662908-alg-24.csv"]
    assert "Too many levels of symbolic links" in text["0.0-0.0-rob-5.csv"]
    assert "No such file" in text["0.0-0.0-tel-6.csv"]
    assert (
        "robot id '12345678901234567890' is out of range"
        in text["0.0-0.0-tel-12345678901234567890.csv"]
    )
    assert "not a latitude/longitude" in text["95.0-0.0-tel-7.csv"]
    assert data.field.robots == (1, 2, 3)
    clean, _ = _load(TRI)
    pd.testing.assert_frame_equal(data.field.rob, clean.field.rob)


def test_long_lines_crlf_headers_nul_and_non_ascii(tmp_path):
    folder = _tri_copy(tmp_path)
    alg = folder / f"{P1}-alg-1.csv"
    lines = alg.read_bytes().splitlines(keepends=True)
    long = b"1,3," + b"9" * (MAX_LINE_BYTES + 10) + b"\n"
    body = [b"id,origin,value\n", *lines[:3], long, b"1,3,\x001.0\n", b"1,\xe9,2.0\n", *lines[3:]]
    alg.write_bytes(b"".join(body).replace(b"\n", b"\r\n"))
    data, msgs = _load(folder)
    text = {m.line: str(m) for m in msgs if m.path == alg}
    assert "'id' is not a non-negative integer" in text[1]
    assert f"longer than {MAX_LINE_BYTES} bytes" in text[5]
    assert "NUL" in text[6] and "non-ASCII" in text[7]
    clean, _ = _load(TRI)
    cols = ["robot", "origin", "value", "iteration", "direct"]
    got = data.field.alg[data.field.alg["robot"] == 1]
    want = clean.field.alg[clean.field.alg["robot"] == 1]
    pd.testing.assert_frame_equal(
        got[cols].reset_index(drop=True), want[cols].reset_index(drop=True)
    )


def test_a_long_last_line_without_newline_is_skipped_unread(tmp_path):
    path = tmp_path / f"{P1}-alg-1.csv"
    path.write_bytes(b"1,3,1.000000\n" + b"1,3,1.000000," * (3 * MAX_LINE_BYTES // 13))
    with pytest.warns(LogWarning, match="longer than") as rec:
        alg = read_alg(path)
    assert rec[0].message.line == 2 and alg["line"].tolist() == [1]


def test_unreadable_file_is_a_warning(tmp_path, monkeypatch):
    from swarmlink.logs import readers

    folder = _tri_copy(tmp_path)
    locked = folder / f"{P2}-rob-2.csv"
    real_open = open

    def fake_open(path, *args, **kw):
        if Path(path) == locked:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kw)

    monkeypatch.setattr(readers, "open", fake_open, raising=False)
    data, msgs = _load(folder)
    assert "cannot read the file (Permission denied); ignored" in next(
        str(m) for m in msgs if m.path == locked
    )
    assert data.field.rob[data.field.rob["robot"] == 2].empty
    assert len(data.field.rob[data.field.rob["robot"] == 1]) == 9
    # Nothing readable at all: LogError.
    monkeypatch.setattr(
        readers, "open", lambda p, *a, **k: (_ for _ in ()).throw(PermissionError(13, "no")), False
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with pytest.raises(LogError, match="no valid line in 12 field log files \\(12 unreadable"):
            load(folder)


def test_rosbuzz_out_of_range_numbers(tmp_path):
    folder = tmp_path / "rb"
    folder.mkdir()
    good = (TRI / "rosbuzz" / "logger_1_0.log").read_text().splitlines()
    fields = good[1].split(",")
    huge = ",".join(["99999999999999999999999", *fields[1:]])
    (folder / "logger_1_0.log").write_text("\n".join([good[0], huge, *good[2:]]) + "\n")
    (folder / "logger_12345678901234567890_0.log").write_text(good[0] + "\n")
    (folder / "logger_2_0.log").mkdir()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from swarmlink.logs.readers import load_rosbuzz_dir

        log = load_rosbuzz_dir(folder)
    where = {(w.message.path.name, w.message.line): str(w.message) for w in caught}
    assert "time_ns" in where["logger_1_0.log", 2] and "64-bit" in where["logger_1_0.log", 2]
    assert "out of range" in where["logger_12345678901234567890_0.log", None]
    assert "a folder" in where["logger_2_0.log", None]
    assert log.steps["step"].tolist() == [0, 2, 3, 4]


# -- run directories with corrupt tables ------------------------------------------------------


def _run_copy(sim_run, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(sim_run.directory, out, ignore=shutil.ignore_patterns("analysis"))
    return out


def test_corrupt_truth_parquet_is_a_log_error(sim_run, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    run = _run_copy(sim_run, tmp_path)
    truth = run / "truth.parquet"
    table = pq.read_table(truth)
    data = truth.read_bytes()
    cases = {
        "not parquet": lambda: truth.write_text("not a parquet file"),
        "truncated": lambda: truth.write_bytes(data[: len(data) // 2]),
        "a folder": lambda: (truth.unlink(), truth.mkdir()),
        "wrong columns": lambda: pq.write_table(table.drop(["lat"]), truth),
        "duplicated rows": lambda: pq.write_table(
            pa.concat_tables([table, table.slice(0, 1)]), truth
        ),
        "inf position": lambda: pq.write_table(
            table.set_column(
                table.schema.get_field_index("x_m"),
                "x_m",
                pa.array(np.r_[np.inf, table["x_m"].to_numpy()[1:]]),
            ),
            truth,
        ),
    }
    for name, corrupt in cases.items():
        if truth.is_dir():
            truth.rmdir()
        corrupt()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)
            with pytest.raises(LogError) as err:
                load(run)
        text = str(err.value)
        assert text.startswith(f"{truth}: not a readable swarmlink truth table"), name
        assert "\n" not in text and f"swarmlink analyze {run / 'field'}" in text, name


def test_unreadable_run_side_files_are_warnings(sim_run, tmp_path):
    run = _run_copy(sim_run, tmp_path)
    (run / "summary.json").write_text("{broken")
    (run / "links.parquet").write_bytes(b"PAR1 nope")
    scenario = (run / "scenario.toml").read_text()
    assert "loop_rate_hz = 10.0\n" in scenario
    (run / "scenario.toml").write_text(
        scenario.replace("loop_rate_hz = 10.0\n", 'loop_rate_hz = "fast"\n')
    )
    data, msgs = _load(run)
    where = {m.path.name: str(m) for m in msgs if m.path is not None and m.line is None}
    assert "unreadable summary" in where["summary.json"]
    assert "unreadable Parquet file" in where["links.parquet"]
    assert "not a loop rate; 10 Hz assumed" in where["scenario.toml"]
    assert data.summary is None and data.links is None and data.nominal_rate_hz == 10.0
    assert data.truth is not None and data.field.start_source == "truth"


def test_truth_step_far_away_does_not_allocate(sim_run, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    run = _run_copy(sim_run, tmp_path)
    table = pq.read_table(run / "truth.parquet")
    step = table["step"].to_numpy().copy()
    robot = table["robot"].to_numpy()
    last = np.flatnonzero(robot == robot[0])[-1]
    step[last] = 2**31 - 1  # one row of the first robot, far away
    pq.write_table(
        table.set_column(table.schema.get_field_index("step"), "step", pa.array(step)),
        run / "truth.parquet",
    )
    data, msgs = _load(run)
    assert any("candidate start steps" in str(m) for m in msgs)
    # That robot's start comes from the alg estimate, the others from the truth.
    assert data.field.start_source == "truth+alg"
    assert data.field.start_step.to_dict() == sim_run.field.start_step.to_dict()


# ----------------------------------------------------------- found by adversarial testing


@pytest.fixture(scope="module")
def field_run(tmp_path_factory):
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    out = tmp_path_factory.mktemp("adv") / "fs"
    run_scenario(load_scenario("field-study", ["duration_s=10"]), out, progress=False)
    return out


def test_thousands_of_phantom_senders_are_bad_lines_not_robots(field_run, tmp_path):
    import shutil

    from swarmlink.logs.readers import max_unlogged_robots

    folder = tmp_path / "field"
    shutil.copytree(field_run / "field", folder)
    rob = sorted(folder.glob("*-rob-24.csv"))[0]
    out = []
    for k, line in enumerate(rob.read_text().splitlines()):
        out.append(line)
        if 5 <= k < 25:  # 20 lines name each of 1000 made-up senders
            counter = line.split(",")[2]
            out += [f"24,{1000 + j},{counter},,,24" for j in range(1000)]
    rob.write_text("\n".join(out) + "\n")
    with warnings.catch_warnings(record=True) as caught:  # was: no end (quadratic)
        warnings.simplefilter("always")
        data = load(folder)
    assert len(data.robots) <= 3 + max_unlogged_robots(3)
    assert any("rob-24.csv" in str(w.message) for w in caught)


def test_a_truth_parquet_of_another_run_is_refused(field_run, tmp_path):
    import shutil

    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    mixed = tmp_path / "mixed"
    shutil.copytree(field_run, mixed)
    other = tmp_path / "other"
    run_scenario(load_scenario("ghedini-2017", ["duration_s=1"]), other, progress=False)
    shutil.copy(other / "truth.parquet", mixed / "truth.parquet")
    with pytest.raises(LogError, match="different runs"):
        load(mixed)


def test_field_logs_of_another_run_with_the_same_robots_are_reported(field_run, tmp_path):
    import shutil

    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    other = tmp_path / "other"
    run_scenario(load_scenario("field-study", ["duration_s=10", "seed=7"]), other, progress=False)
    mixed = tmp_path / "mixed"
    shutil.copytree(field_run, mixed)
    for csv in (mixed / "field").glob("*-24.csv"):
        csv.unlink()
    for csv in (other / "field").glob("*-24.csv"):
        shutil.copy(csv, mixed / "field" / csv.name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load(mixed)
    assert any("robot 24" in str(w.message) and "different runs" in str(w.message) for w in caught)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load(field_run)
    assert not [w for w in caught if "different runs" in str(w.message)]
