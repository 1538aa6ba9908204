"""The field study's log formats (SPEC §9), line for line."""

from __future__ import annotations

import re

import numpy as np
import pytest

from swarmlink.logs import field
from swarmlink.sim.run import run_scenario
from swarmlink.sim.scenario import load_scenario

FLOAT = r"-?\d+\.\d{6}"
PATTERNS = {
    "alg": re.compile(rf"^(\d+),(\d+),({FLOAT})$"),
    "rob": re.compile(rf"^(\d+),(\d+),({FLOAT}),(,(?:,\d+)*)$"),
    "lej": re.compile(rf"^neighof,(\d+)((?:,\d+,{FLOAT},{FLOAT})*)$"),
    "tel": re.compile(rf"^(\d+),({FLOAT}),({FLOAT}),({FLOAT})$"),
}


def test_spec_example_lines():
    assert field.alg_line(25, 24, 1234) == "25,24,1234.000000"
    assert field.rob_line(25, 24, 1240, ",,26,27") == "25,24,1240.000000,,,26,27"
    assert (
        field.lej_line(25, [24, 26], [35.211, 50.0], [-np.pi / 2, np.pi / 4])
        == "neighof,25,24,35.210999,-1.570796,26,50.000000,0.785398"
    )
    assert field.tel_line(25, 1240, 29.0678, -13.6623) == "25,1240.000000,29.067801,-13.662300"
    assert field.secondhop_value([25, 26]) == ",,25,26"
    assert field.secondhop_value([]) == ","
    assert field.lej_line(7, [], [], []) == "neighof,7"


def test_float32_rounding_like_buzz():
    # 29.0678 is not a float32: Buzz logs the float32 nearest to it.
    assert field.buzz_float(29.0678) == "29.067801"
    assert field.buzz_float(0.1) == "0.100000"
    assert field.buzz_float(16777217.0) == "16777216.000000"


def test_file_names_have_double_minus_for_negative_longitude():
    assert field.field_log_name(29.0678, -13.6623, "alg", 24) == "29.067800--13.662300-alg-24.csv"
    assert field.field_log_name(45.5, 73.6, "tel", 3) == "45.500000-73.600000-tel-3.csv"
    with pytest.raises(ValueError, match="kind"):
        field.field_log_name(0, 0, "xyz", 1)
    # What the readers refuse (an id above 32 bits, no latitude) is not written either.
    with pytest.raises(ValueError, match="32-bit"):
        field.field_log_name(0, 0, "tel", 2**31)
    with pytest.raises(ValueError, match="latitude"):
        field.field_log_name(91, 0, "tel", 1)


def test_extreme_valid_values_read_back_without_a_warning(tmp_path):
    """Ids up to 2**31 − 1, counters up to 2**24, poles and the date line round-trip."""
    import warnings

    from swarmlink.logs.readers import MAX_COUNTER, MAX_ROBOT_ID, load_field_logs

    big, small = MAX_ROBOT_ID, 0
    counters = [MAX_COUNTER - 2, MAX_COUNTER - 1, MAX_COUNTER]
    with field.FieldLogWriter(tmp_path) as writer:
        writer.start(big, 90.0, -180.0)
        writer.start(small, -90.0, 180.0)
        for c in counters:
            writer.write("tel", big, field.tel_line(big, c, 90.0, -180.0))
            writer.write("tel", small, field.tel_line(small, c, -90.0, 180.0))
            writer.write("alg", big, field.alg_line(big, small, c))
            writer.write("rob", big, field.rob_line(big, small, c, field.secondhop_value([big])))
            writer.write("lej", big, field.lej_line(big, [small], [2.0e7], [-np.pi]))
            writer.write("lej", small, field.lej_line(small, [], [], []))
            writer.write("alg", small, field.alg_line(small, big, c))
            writer.write("rob", small, field.rob_line(small, big, c, field.secondhop_value([])))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        logs = load_field_logs(tmp_path)
    # The only remark: counters this high mean the logs started late.
    assert {str(w.message).split(": ", 1)[1] for w in caught} == {
        f"counter starts at {MAX_COUNTER - 2}, not 0 (log started late or lines are missing)"
    }
    assert logs.robots == (small, big)
    assert logs.tel[logs.tel["robot"] == big]["counter"].tolist() == counters
    assert logs.rob["neighbors"].tolist() == [()] * 3 + [(big,)] * 3
    assert logs.lej["distance_m"].tolist() == pytest.approx([2.0e7] * 3)
    assert logs.alg["value"].tolist() == [float(c) for c in counters] * 2


@pytest.fixture(scope="module")
def field_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fs")
    sc = load_scenario("field-study", ["duration_s=40"])
    run_scenario(sc, out, progress=False)
    return sc, out


def test_field_study_writes_four_files_per_robot(field_run):
    sc, out = field_run
    names = sorted(p.name for p in (out / "field").iterdir())
    assert len(names) == 4 * sc.robots.count
    pattern = re.compile(rf"^{FLOAT}--{FLOAT[1:]}-(alg|rob|lej|tel)-(\d+)\.csv$")
    for name in names:
        m = pattern.match(name)
        assert m, name
        assert int(m.group(2)) in sc.robots.ids


def test_every_line_matches_its_format(field_run):
    _sc, out = field_run
    for path in (out / "field").iterdir():
        kind, rid = path.stem.split("-")[-2], int(path.stem.split("-")[-1])
        lines = path.read_text().splitlines()
        assert lines, path.name
        for line in lines:
            m = PATTERNS[kind].match(line)
            assert m, f"{path.name}: {line!r}"
            assert int(m.group(1)) == rid


def test_tel_counter_counts_up_and_alg_rob_reference_other_robots(field_run):
    sc, out = field_run
    ids = set(sc.robots.ids)
    for path in (out / "field").glob("*-tel-*.csv"):
        counters = [float(line.split(",")[1]) for line in path.read_text().splitlines()]
        assert counters == list(np.arange(len(counters), dtype=float))
    for path in (out / "field").glob("*-alg-*.csv"):
        rid = int(path.stem.split("-")[-1])
        for line in path.read_text().splitlines():
            origin = int(line.split(",")[1])
            assert origin in ids and origin != rid
    for path in (out / "field").glob("*-rob-*.csv"):
        rid = int(path.stem.split("-")[-1])
        for line in path.read_text().splitlines():
            sender = int(line.split(",")[1])
            listed = [int(x) for x in line.split(",", 3)[3].split(",") if x]
            assert sender in ids and sender != rid
            # The sender heard the receiver (it logged this line from it), so it lists it
            # unless the sender's table was just purged.
            assert set(listed) <= ids


def test_tel_position_is_float32_of_ground_truth(field_run):
    import pyarrow.parquet as pq

    _sc, out = field_run
    truth = pq.read_table(out / "truth.parquet", columns=["robot", "lat", "lon"])
    robot = truth.column("robot").to_numpy()
    lat = truth.column("lat").to_numpy()
    for path in (out / "field").glob("*-tel-*.csv"):
        rid = int(path.stem.split("-")[-1])
        logged = {float(line.split(",")[2]) for line in path.read_text().splitlines()}
        expected = {float(np.float32(v)) for v in lat[robot == rid]}
        assert {round(v, 6) for v in logged} <= {round(v, 6) for v in expected}
