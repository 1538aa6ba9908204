"""Communication metrics against hand-computed answers and the simulator's own counters.

Hand values: tests/data/fieldlogs/README.md.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.analysis import metrics as m
from swarmlink.logs.readers import LogWarning, RunData, load, load_field_logs

DATA = Path(__file__).parent / "data" / "fieldlogs"
R = 6_371_000.0 * math.radians(0.0001)  # 11.119493 m: 0.0001° at the equator


def _quiet(fn, *args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        return fn(*args, **kw)


@pytest.fixture(scope="module")
def tri():
    return _quiet(load, DATA / "tri")


@pytest.fixture(scope="module")
def bad():
    return _quiet(load, DATA / "bad")


# -- Table I ----------------------------------------------------------------------------------


def test_table1_hand_values(tri):
    t = m.table1(tri.field)
    assert list(t.columns) == m.TABLE1_COLUMNS
    assert t[["robot", "neighbor_a", "neighbor_b"]].values.tolist() == [
        [1, 2, 3],
        [2, 1, 3],
        [3, 1, 2],
    ]
    expected = [
        [2 / 6, 2 / 6, 0.25, 1 / 6],
        [3 / 7, 2 / 7, 1 / math.sqrt(120), 1 / 7],
        [1 / 6, 2 / 6, -2 / math.sqrt(40), 0.0],
    ]
    got = t[["lacking_a", "lacking_b", "corr_ab", "lacking_all"]].to_numpy()
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_table1_all_iterations_and_cut(tri):
    t = m.table1(tri.field, window="all").set_index("robot")
    np.testing.assert_allclose(
        t.loc[1, ["lacking_a", "lacking_b", "corr_ab", "lacking_all"]].to_numpy(dtype=float),
        [4 / 8, 3 / 8, 4 / math.sqrt(240), 2 / 8],
    )
    np.testing.assert_allclose(
        t.loc[3, ["lacking_a", "lacking_b", "corr_ab", "lacking_all"]].to_numpy(dtype=float),
        [2 / 8, 4 / 8, 0.0, 1 / 8],
        atol=1e-12,
    )
    # Robot 1 up to iteration 4 (window t2..4): lacks 2 at t3, 3 at t4, never both.
    cut = m.table1(tri.field, max_iteration=4).set_index("robot").loc[1]
    assert cut["lacking_a"] == pytest.approx(1 / 3) and cut["lacking_b"] == pytest.approx(1 / 3)
    assert cut["corr_ab"] == pytest.approx(-0.5) and cut["lacking_all"] == 0.0
    with pytest.raises(ValueError, match="window"):
        m.table1(tri.field, window="some")


def test_table1_with_a_corrupted_rob_line(bad):
    row = m.table1(bad.field).set_index("robot").loc[1]
    np.testing.assert_allclose(
        row[["lacking_a", "lacking_b", "corr_ab", "lacking_all"]].to_numpy(dtype=float),
        [2 / 6, 3 / 6, 6 / math.sqrt(72), 2 / 6],
    )


def _phi(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation of two 0/1 vectors from their 2×2 table."""
    n11 = np.sum(x & y)
    n10 = np.sum(x & ~y)
    n01 = np.sum(~x & y)
    n00 = np.sum(~x & ~y)
    den = math.sqrt((n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00))
    return (n11 * n00 - n10 * n01) / den if den else float("nan")


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=2, max_size=40))
def test_table1_matches_the_contingency_table(tmp_path_factory, arrivals):
    """Random arrivals written as rob lines, read back: Table I = counts and φ."""
    folder = tmp_path_factory.mktemp("rand")
    rob, tel = [], []
    for c, (from2, from3) in enumerate(arrivals):
        tel.append(f"1,{c:.6f},0.000000,-10.000000")
        rob += [f"1,2,{c:.6f},,,1"] * from2 + [f"1,3,{c:.6f},,,1"] * from3
    (folder / "0.000000--10.000000-tel-1.csv").write_text("\n".join(tel) + "\n")
    (folder / "0.000000--10.000000-rob-1.csv").write_text("".join(f"{r}\n" for r in rob))
    for kind in ("alg", "lej"):
        (folder / f"0.000000--10.000000-{kind}-1.csv").write_text("")
    for rid in (2, 3):  # the neighbours exist (empty logs) even if never heard
        (folder / f"0.000000--10.000000-tel-{rid}.csv").write_text("")
    logs = _quiet(load_field_logs, folder)
    row = m.table1(logs).iloc[0]
    got2 = np.array([a for a, _ in arrivals])
    got3 = np.array([b for _, b in arrivals])
    assert row["lacking_a"] == pytest.approx(np.mean(~got2))
    assert row["lacking_b"] == pytest.approx(np.mean(~got3))
    assert row["lacking_all"] == pytest.approx(np.mean(~got2 & ~got3))
    phi = _phi(~got2, ~got3)
    if math.isnan(phi):
        assert math.isnan(row["corr_ab"])
    else:
        assert row["corr_ab"] == pytest.approx(phi)


# -- Table I after bad lines (issue 8): the skipped line, and only it, is missing ---------------


def _tri_edited(tmp_path: Path, kind: str, edit) -> Path:
    import shutil

    folder = tmp_path / "tri"
    shutil.copytree(DATA / "tri", folder)
    path = next(folder.glob(f"*-{kind}-1.csv"))
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    return folder


CLEAN_ROBOT1 = [2 / 6, 2 / 6, 0.25, 1 / 6]


@pytest.mark.parametrize(
    ("kind", "edit", "expected"),
    [
        # An exact repeat of a rob line: a duplicate, skipped; nothing changes.
        ("rob", lambda ls: [*ls[:3], ls[2], *ls[3:]], CLEAN_ROBOT1),
        # t2's message from 2 with a counter out of order: lost, so t2 lacks 2.
        ("rob", lambda ls: [ls[0], "1,2,6.000000,,,1,3", *ls[2:]], [3 / 6, 2 / 6, 0.0, 1 / 6]),
        # t7's message from 3 with a corrupted late counter: lost, the window stays t2..7.
        ("rob", lambda ls: [*ls[:8], "1,3,500.000000,,,1,2"], [2 / 6, 3 / 6, 0.0, 1 / 6]),
        # t3's message from 3 names a stray sender: lost (as in bad/).
        ("rob", lambda ls: [*ls[:3], "1,9,3.000000,,,1,2", *ls[4:]], [2 / 6, 3 / 6, 0.7071, 2 / 6]),
        # A tel counter jumping at the last line: skipped, the iterations still end at 7.
        ("tel", lambda ls: [*ls[:7], "1,900.000000,0.000000,-10.000000"], CLEAN_ROBOT1),
        # 20 digits, 1e308 and nan: bad lines, nothing else changes.
        ("tel", lambda ls: [*ls[:3], "1,12345678901234567890.0,0.0,-10.0", *ls[4:]], CLEAN_ROBOT1),
        ("alg", lambda ls: [*ls[:3], "1,3,1e308", *ls[4:]], CLEAN_ROBOT1),
        ("lej", lambda ls: [*ls[:3], "neighof,1,2,nan,1.570796", *ls[4:]], CLEAN_ROBOT1),
    ],
)
def test_table1_after_skipping_a_bad_line(tmp_path, kind, edit, expected):
    folder = _tri_edited(tmp_path, kind, edit)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        logs = load(folder).field
    assert any(issubclass(w.category, LogWarning) for w in caught)
    t = m.table1(logs)
    assert t[["robot", "neighbor_a", "neighbor_b"]].values.tolist() == [
        [1, 2, 3],
        [2, 1, 3],
        [3, 1, 2],
    ]
    got = t.set_index("robot").loc[1, ["lacking_a", "lacking_b", "corr_ab", "lacking_all"]]
    np.testing.assert_allclose(got.to_numpy(dtype=float), expected, atol=1e-4)
    # The other receivers are untouched.
    clean = m.table1(_quiet(load, DATA / "tri").field).set_index("robot").loc[[2, 3]]
    pd.testing.assert_frame_equal(t.set_index("robot").loc[[2, 3]], clean)
    assert logs.iterations.set_index("robot").at[1, "last"] == 7


def test_duplicated_rob_line_keeps_the_alg_placement(tmp_path):
    folder = _tri_edited(tmp_path, "rob", lambda ls: [*ls[:3], ls[2], *ls[3:]])
    logs = _quiet(load, folder).field
    clean = _quiet(load, DATA / "tri").field
    pd.testing.assert_series_equal(logs.alg["iteration"], clean.alg["iteration"])
    pd.testing.assert_series_equal(logs.start_step, clean.start_step)
    counts = m.neighbor_counts(logs)
    pd.testing.assert_frame_equal(counts, m.neighbor_counts(clean))


def test_metrics_of_degenerate_logs_raise_no_runtime_warning(tmp_path):
    """One robot with one tel line; robots never heard; no rob: no numpy RuntimeWarning."""
    folder = tmp_path / "one"
    folder.mkdir()
    (folder / "0.000000-0.000000-tel-1.csv").write_text("1,0.000000,0.000000,0.000000\n")
    (folder / "0.000000-0.000000-lej-1.csv").write_text("neighof,1\n")
    (folder / "0.000000-0.000000-alg-1.csv").write_text("1,2,0.000000\n")
    (folder / "0.000000-0.000000-tel-2.csv").write_text("")
    logs = _quiet(load, folder).field
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        warnings.simplefilter("error", RuntimeWarning)
        data = RunData(directory=folder, kind="field", field=logs)
        for fn in (m.table1, m.rob_summary, m.alg_summary, m.neighbor_counts, m.rob_arrivals):
            fn(logs)
        m.lej_error_summary(m.lej_distances(data))
        m.table_coverage(data)
        m.table_entries(data)
        m.loop_timing(data)
        m.pair_distances(data)
        summary = m.alg_summary(logs)
    assert summary["robot"].tolist() == [1, 2] and summary["alg_lines"].tolist() == [1, 0]


def test_loop_timing_skips_a_truth_clock_that_stands_still(tri):
    data = _tri_with_truth(tri, period=0.0)  # every step at t = 0: no rate to give
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        timing = m.loop_timing(data)
    assert timing[timing["source"] == "tel-truth"].empty


# -- alg --------------------------------------------------------------------------------------


def test_alg_iterations_and_summary(tri):
    it = m.alg_iterations(tri.field)
    origins = it.groupby("robot")["n_origins"].apply(list).to_dict()
    assert origins == {
        1: [0, 1, 2, 2, 2, 0, 2, 2],
        2: [2, 2, 2, 0, 2, 2, 2],
        3: [0, 1, 1, 2, 2, 2, 2, 2],
    }
    assert (it["expected_origins"] == 2).all()
    s = m.alg_summary(tri.field).set_index("robot")
    assert s["iterations"].tolist() == [6, 7, 6]
    np.testing.assert_allclose(s["mean_origins"], [10 / 6, 12 / 7, 11 / 6])
    np.testing.assert_allclose(s["frac_no_message"], [1 / 6, 1 / 7, 0.0])
    np.testing.assert_allclose(s["frac_all_origins"], [5 / 6, 6 / 7, 5 / 6])
    np.testing.assert_allclose(s["frac_stale"], [7 / 16, 7 / 16, 8 / 18])
    np.testing.assert_allclose(s["frac_out_of_order"], [2 / 16, 2 / 16, 3 / 18])
    assert s["max_age_steps"].tolist() == [1.0, 1.0, 1.0]


def test_alg_recentness_ages(tri):
    rec = m.alg_recentness(tri.field)
    r1 = rec[rec["robot"] == 1]
    # Relays are one step old, direct messages fresh (one step of latency).
    assert (r1["age_steps"] == np.where(r1["direct"], 0.0, 1.0)).all()
    assert r1[r1["out_of_order"]]["line"].tolist() == [11, 15]
    r2 = rec[rec["robot"] == 2]
    # Robot 2 started one step late: origin 1's counter is its own + 1.
    assert (r2["origin_counter"] - r2["iteration"]).tolist() == [1.0] * 16


# -- rob: neighbours known -----------------------------------------------------------------------


def test_neighbor_counts(tri):
    c = m.neighbor_counts(tri.field)
    r1 = c[c["robot"] == 1]
    assert r1["one_hop"].tolist() == [0, 1, 2, 1, 1, 0, 2, 2]
    assert r1["two_hop"].tolist() == [1, 2, 3, 3, 3, 1, 3, 3]
    assert r1["two_hop_entries"].tolist() == [0, 1, 4, 2, 2, 0, 4, 4]
    r3 = c[c["robot"] == 3]
    assert r3["two_hop"].tolist() == [1, 2, 3, 3, 3, 2, 3, 3]  # t5: 2's list is empty


def test_rob_summary_and_arrivals(tri):
    s = m.rob_summary(tri.field).set_index(["robot", "neighbor"])
    assert s.loc[(1, 3), ["iterations", "received", "longest_gap_iterations"]].tolist() == [
        7,
        5,
        2,
    ]
    assert s.loc[(1, 3), "lacking_fraction"] == pytest.approx(2 / 7)
    a = m.rob_arrivals(tri.field)
    r1 = a[(a["robot"] == 1) & (a["neighbor"] == 2)]
    assert r1["arrived"].tolist() == [False, False, True, False, True, False, True, True]
    assert r1["active"].tolist() == [False, False, True, True, True, True, True, True]


# -- lej --------------------------------------------------------------------------------------


def test_lej_distances_against_tel(tri):
    d = m.lej_distances(tri)
    assert (d["truth_source"] == "tel").all()
    r1 = d[d["robot"] == 1].set_index(["iteration", "neighbor"])
    assert r1.loc[(1, 3), "true_m"] == pytest.approx(R, abs=1e-9)
    assert r1.loc[(2, 2), "true_m"] == pytest.approx(2 * R, abs=1e-6)
    assert r1.loc[(1, 3), "error_m"] == pytest.approx(11.0 - R, abs=1e-9)
    assert r1.loc[(4, 2), "error_m"] == pytest.approx(3 * R - 4 * R, abs=1e-5)
    s = m.lej_error_summary(d).set_index(["robot", "neighbor"])
    e12 = np.array([22.0 - 2 * R, 0.0, -R, 0.0, 0.0])
    e13 = np.array([11.0 - R, 11.2 - R, 0, 0, 0, 0, 0])
    assert s.loc[(1, 2), "n"] == 5 and s.loc[(1, 3), "n"] == 7
    assert s.loc[(1, 2), "mean_error_m"] == pytest.approx(e12.mean(), abs=1e-5)
    assert s.loc[(1, 2), "rmse_m"] == pytest.approx(np.sqrt(np.mean(e12**2)), abs=1e-5)
    assert s.loc[(1, 2), "max_abs_m"] == pytest.approx(R, abs=1e-5)
    assert s.loc[(1, 3), "mae_m"] == pytest.approx(np.abs(e13).mean(), abs=1e-5)


def test_table_entries_and_missing_neighbours(tri):
    e = m.table_entries(tri)
    r1 = e[e["robot"] == 1]
    assert r1["n_entries"].tolist() == [0, 1, 2, 2, 2, 2, 1, 2]
    assert r1["n_true_neighbors"].tolist() == [1, 2, 2, 2, 2, 2, 2, 2]
    assert r1["n_missing"].tolist() == [1, 1, 0, 0, 0, 0, 1, 0]
    cov = m.table_coverage(tri).set_index(["robot", "neighbor"])
    assert cov.loc[(1, 3), "missing_fraction"] == pytest.approx(1 / 8)
    assert cov.loc[(1, 2), "missing_fraction"] == pytest.approx(2 / 7)
    assert cov.loc[(2, 3), "missing_fraction"] == 1.0
    assert cov.loc[(3, 2), "missing_fraction"] == 1.0
    assert cov.loc[(1, 2), "stale_fraction"] == 0.0
    # With a 20 m range, robot 2 is a true neighbour of 1 only at t1 (11.1 m).
    near = m.table_coverage(tri, range_m=20.0).set_index(["robot", "neighbor"])
    assert near.loc[(1, 2), ["true_iterations", "table_iterations"]].tolist() == [1, 5]
    assert near.loc[(1, 2), "missing_fraction"] == 1.0
    assert near.loc[(1, 2), "stale_fraction"] == 1.0


def _tri_with_truth(tri, offset_deg: float = 0.00001, period: float = 0.1) -> RunData:
    """tri's logs plus a hand-made truth: every robot 0.00001° north of its tel fix."""
    rows = []
    for step in range(8):
        for rid, lat, lon, z in ((1, 0.0, -10.0, 10.0), (2, 0.0, -10 + 1e-4 * step, 10.0)):
            rows.append((step, rid, lat + offset_deg, lon, z))
        rows.append((step, 3, 1e-4 + offset_deg, -10.0, 13.0))
    truth = pd.DataFrame(rows, columns=["step", "robot", "lat", "lon", "z_m"])
    north = 6_371_000.0 * np.radians(truth["lat"])
    east = 6_371_000.0 * np.radians(truth["lon"] + 10.0)
    truth = truth.assign(
        x_m=east, y_m=north, time_s=truth["step"] * period, alive=truth["step"] >= 0
    )
    logs = _quiet(load_field_logs, DATA / "tri", start_steps={1: 0, 2: 1, 3: 0})
    return RunData(directory=DATA / "tri", kind="run", truth=truth, field=logs)


def test_position_gap_and_tel_timing(tri):
    data = _tri_with_truth(tri, period=0.101)
    gaps = m.position_gap(data)
    assert len(gaps) == 8 + 7 + 8
    np.testing.assert_allclose(gaps["gap_m"], R / 10, rtol=1e-9)
    assert gaps[gaps["robot"] == 2]["step"].tolist() == list(range(1, 8))
    summary = m.position_gap_summary(gaps)
    assert summary["max_gap_m"].tolist() == pytest.approx([R / 10] * 3)
    timing = m.loop_timing(data)
    assert set(timing["source"]) == {"tel-truth"}
    np.testing.assert_allclose(timing["rate_hz"], 1 / 0.101)
    np.testing.assert_allclose(timing["rate_deviation_pct"], (1 / 1.01 - 1) * 100)


def test_lej_against_truth_is_horizontal(tri):
    d = m.lej_distances(_tri_with_truth(tri)).set_index(["robot", "iteration", "neighbor"])
    assert (d["truth_source"] == "truth").all()
    # Robot 3 flies 3 m higher: the table (ROSBuzz) range is horizontal, as is true_m.
    assert d.loc[(1, 1, 3), "true_m"] == pytest.approx(R, rel=1e-9)
    assert d.loc[(1, 1, 3), "true_3d_m"] == pytest.approx(math.hypot(R, 3.0), rel=1e-9)


def test_rosbuzz_loop_timing(tri):
    t = m.loop_timing(tri)
    row = t[t["source"] == "rosbuzz"].iloc[0]
    assert row["n_periods"] == 4
    assert row["mean_period_s"] == pytest.approx(0.101)
    assert row["std_period_s"] == pytest.approx(math.sqrt(2e-6 / 3))
    assert row["rate_hz"] == pytest.approx(4 / 0.404)
    assert row["rate_deviation_pct"] == pytest.approx((4 / 0.404 / 10 - 1) * 100)
    assert row["max_period_deviation_pct"] == pytest.approx(2.0)


# -- radio and law runs ---------------------------------------------------------------------------


def test_delivery_vs_distance():
    links = pd.DataFrame(
        {
            "step": [0, 0, 1, 1, 2],
            "sender": [1, 2, 1, 2, 1],
            "receiver": [2, 1, 2, 1, 2],
            "distance_m": [1.0, 4.0, 6.0, 11.0, 12.0],
            "delivered": [True, False, True, True, False],
        }
    )
    d = m.delivery_vs_distance(links, bin_m=5.0)
    assert d["distance_lo_m"].tolist() == [0.0, 5.0, 10.0]
    assert d["attempts"].tolist() == [2, 1, 2]
    assert d["ratio"].tolist() == [0.5, 1.0, 0.5]
    assert (d["ratio_lo"] <= d["ratio"]).all() and (d["ratio"] <= d["ratio_hi"]).all()
    per = m.delivery_vs_distance(links, bin_m=5.0, per_link=True)
    assert per[["sender", "receiver", "attempts", "delivered"]].values.tolist() == [
        [1, 2, 1, 1],
        [1, 2, 1, 1],
        [1, 2, 1, 0],
        [2, 1, 1, 0],
        [2, 1, 1, 1],
    ]
    with pytest.raises(ValueError, match="bin_m"):
        m.delivery_vs_distance(links, bin_m=-1.0)


def test_lambda2_series_and_connectivity():
    steps = []
    for step, lam, comps, ests in (
        (0, 1.0, 1, (0.8, 1.2)),
        (1, 0.5, 1, (0.5, 1.0)),
        (2, 0.0, 2, (0.4, 0.1)),
        (3, 0.8, 1, (0.8, np.nan)),
    ):
        for rid, est in enumerate(ests):
            steps.append((step, step * 0.1, rid, True, est, lam, comps))
    truth = pd.DataFrame(
        steps,
        columns=["step", "time_s", "robot", "alive", "lambda2_est", "lambda2_true", "components"],
    )
    s = m.lambda2_series(truth)
    assert s["est_median"].tolist() == pytest.approx([1.0, 0.75, 0.25, 0.8])
    assert s["est_robots"].tolist() == [2, 2, 2, 1]
    assert s["rel_error_median"].tolist()[:2] == pytest.approx([0.2, 0.5])
    assert math.isnan(s["rel_error_median"].iloc[2]) and s["rel_error_median"].iloc[3] == 0.0
    c = m.connectivity_summary(truth).iloc[0]
    assert c["connected_fraction"] == 0.75
    assert c["first_disconnection_s"] == pytest.approx(0.2)
    assert c["final_lambda2_true"] == 0.8 and bool(c["has_estimates"])


# -- round trip: the simulator's own counters --------------------------------------------------


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    from swarmlink.sim.run import run_scenario
    from swarmlink.sim.scenario import load_scenario

    out = tmp_path_factory.mktemp("fs30m")
    run_scenario(load_scenario("field-study", ["duration_s=30"]), out, progress=False)
    return _quiet(load, out)


def test_sim_alg_relays_match_the_messages_sent(sim_run):
    """Exact: radio.parquet's messages per packet = the robot's relays + its own traffic.

    In step k a started robot sends the values it relays (an alg line whose value is
    newer than any it had from that origin, logged at the same iteration), its own
    floatcounter and secondhop, a stigmergy write when k % 5 == 0 and a membership
    message when k % 10 == 0 — all in one packet while nothing waits in the FIFO.
    """
    logs, radio = sim_run.field, sim_run.radio
    assert radio["queue_length"].max() == 0
    alg = logs.alg
    rec = m.alg_recentness(logs)
    assert rec["iteration"].notna().all()
    for rid in logs.robots:
        a = alg[alg["robot"] == rid]
        best = a.groupby("origin")["value"].cummax()
        before = best.groupby(a["origin"]).shift(1).fillna(-1.0)
        relays = a[a["value"] > before].groupby("iteration").size()
        start = int(logs.start_step[rid])
        r = radio[(radio["robot"] == rid) & (radio["step"] >= start)]
        expected = (
            (r["step"] - start).map(relays).fillna(0).astype(int)
            + 2
            + (r["step"] % 5 == 0)
            + (r["step"] % 10 == 0)
        )
        assert expected.tolist() == r["n_messages"].tolist()


def test_sim_metrics_are_consistent(sim_run):
    logs = sim_run.field
    t1 = m.table1(logs)
    assert t1.shape == (3, 7) and t1["robot"].tolist() == [24, 25, 26]
    assert t1[["lacking_a", "lacking_b", "lacking_all"]].stack().between(0, 1).all()
    # Each rob message comes with its sender's direct floatcounter (same packet).
    assert logs.alg["direct"].sum() == len(logs.rob)
    it = m.alg_iterations(logs)
    rob_per_it = logs.rob.groupby(["robot", "counter"]).size()
    direct_per_it = logs.alg[logs.alg["direct"]].groupby(["robot", "iteration"]).size()
    assert rob_per_it.to_numpy().tolist() == direct_per_it.to_numpy().tolist()
    assert (it["n_origins"] <= it["expected_origins"]).all()
    # Ages never negative: nothing arrives before it is sent.
    assert (m.alg_recentness(logs)["age_steps"] >= 0).all()
    gaps = m.position_gap(sim_run)
    assert gaps["gap_m"].max() < 0.25  # float32 lat/lon in the tel log
    timing = m.loop_timing(sim_run)
    assert (timing[timing["source"] == "rosbuzz"]["rate_deviation_pct"].abs() < 1.0).all()
    dist = m.lej_distances(sim_run)
    assert dist["error_m"].notna().all()
