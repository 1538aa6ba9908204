"""The field study's communication metrics (paper §V, SPEC §10), for any number of robots.

Every function takes loaded data (:class:`~swarmlink.logs.readers.RunData` or
:class:`~swarmlink.logs.readers.FieldLogs`, or one of their tables) and returns a
:class:`pandas.DataFrame` whose columns its docstring lists.

Vocabulary:

* **iteration** of robot *r*: one value of *r*'s counter (its Buzz loop count, before
  the increment — what ``tel`` and ``rob`` log). A robot's iterations are all counter
  values from its first to its last logged one (``FieldLogs.iterations``), including
  iterations in which nothing was received.
* **step**: the common clock. Robot *r*'s counter *c* happened at step
  ``start_step[r] + c`` (truth steps in a run directory; estimated from the logs for
  field logs alone, see :mod:`swarmlink.logs.readers`).
* **neighbours** of *r* (for ``rob``/Table I): every other robot of the experiment — a
  robot that is never heard shows up as lacking in every iteration, not as absent.

Size. The per-iteration tables (Table I's arrival matrix, :func:`alg_iterations`,
:func:`neighbor_counts`, :func:`rob_arrivals`) have a row per iteration of each robot,
from its first to its last counter. The readers bound that span by the robot's longest
log file plus 2 × :data:`~swarmlink.logs.readers.COUNTER_SLACK` lines (a counter beyond
is a bad line), so these tables follow the size of the input, never a counter's value;
everything else is indexed by the observed rows (merges and groupbys, no array sized by
a step or an id). Empty selections give NaN (shown as "—"), never a numpy warning.
"""

from __future__ import annotations

import warnings
from itertools import combinations

import numpy as np
import pandas as pd

from swarmlink import geo
from swarmlink.logs.readers import FieldLogs, LogWarning, RunData

__all__ = [
    "TABLE1_COLUMNS",
    "active_window",
    "alg_iterations",
    "alg_recentness",
    "alg_summary",
    "comm_range_m",
    "connectivity_summary",
    "delivery_vs_distance",
    "lambda2_series",
    "lej_distances",
    "lej_error_summary",
    "loop_timing",
    "neighbor_counts",
    "pair_distances",
    "position_gap",
    "position_gap_summary",
    "rob_arrivals",
    "rob_summary",
    "sender_active",
    "table1",
    "table_coverage",
    "table_entries",
]

TABLE1_COLUMNS = [
    "robot",
    "neighbor_a",
    "neighbor_b",
    "lacking_a",
    "lacking_b",
    "corr_ab",
    "lacking_all",
]


def _iteration_grid(logs: FieldLogs) -> pd.DataFrame:
    """``robot, iteration, step`` for every iteration of every robot."""
    parts = []
    for rid, first, last in zip(
        logs.iterations["robot"], logs.iterations["first"], logs.iterations["last"], strict=True
    ):
        it = np.arange(int(first), int(last) + 1, dtype=np.int64)
        parts.append(pd.DataFrame({"robot": np.int64(rid), "iteration": it}))
    if not parts:
        return pd.DataFrame(
            {"robot": pd.Series(dtype="int64"), "iteration": pd.Series(dtype="int64")}
        ).assign(step=pd.Series(dtype="f8"))
    grid = pd.concat(parts, ignore_index=True)
    grid["step"] = logs.step_of(grid["robot"], grid["iteration"])
    return grid


# -- timing -----------------------------------------------------------------------------

_TIMING_COLUMNS = [
    "robot",
    "source",
    "n_periods",
    "mean_period_s",
    "std_period_s",
    "min_period_s",
    "max_period_s",
    "rate_hz",
    "rate_deviation_pct",
    "max_period_deviation_pct",
]


def _timing_row(robot: int, source: str, periods: np.ndarray, rate_hz: float, nominal: float):
    t_nom = 1.0 / nominal
    return (
        int(robot),
        source,
        int(periods.size),
        float(periods.mean()),
        float(periods.std(ddof=1)) if periods.size > 1 else 0.0,
        float(periods.min()),
        float(periods.max()),
        float(rate_hz),
        float((rate_hz / nominal - 1.0) * 100.0),
        float(np.max(np.abs(periods - t_nom)) / t_nom * 100.0),
    )


def loop_timing(data: RunData) -> pd.DataFrame:
    """Loop period statistics and deviation from the nominal rate, per robot and source.

    Sources: ``"rosbuzz"`` — the per-step ``time_ns`` of the ROSBuzz logs (periods between
    consecutive lines); ``"tel-truth"`` — the ``tel`` counters against the truth time of
    the steps they were aligned to (run directories only). ``rate_hz`` is the counter
    rate over the whole log (iterations / elapsed time), ``rate_deviation_pct`` its
    deviation from ``data.nominal_rate_hz`` (the paper: ≤ 1 %), and
    ``max_period_deviation_pct`` the worst single period's deviation from the nominal
    period ``1 / nominal_rate_hz``.

    Columns: ``robot, source, n_periods, mean_period_s, std_period_s, min_period_s,
    max_period_s, rate_hz, rate_deviation_pct, max_period_deviation_pct``.
    """
    nominal = data.nominal_rate_hz
    rows = []
    if data.rosbuzz is not None and len(data.rosbuzz.steps):
        steps = data.rosbuzz.steps
        for (rid, _), g in steps.groupby(["robot", "log_number"], sort=True):
            step = g["step"].to_numpy()
            t = g["time_ns"].to_numpy(dtype=np.float64) * 1e-9
            consecutive = np.diff(step) == 1
            periods = np.diff(t)[consecutive]
            if periods.size == 0:
                continue
            rate = (step[-1] - step[0]) / (t[-1] - t[0]) if t[-1] > t[0] else np.nan
            rows.append(_timing_row(rid, "rosbuzz", periods, rate, nominal))
    logs = data.field
    if logs is not None and data.truth is not None and logs.start_source == "truth":
        time_of = data.truth.groupby("step")["time_s"].first()
        for rid, g in logs.tel.groupby("robot", sort=True):
            step = logs.step_of(g["robot"], g["counter"])
            t = time_of.reindex(step).to_numpy()
            ok = np.isfinite(t)
            counter = g["counter"].to_numpy()[ok]
            t = t[ok]
            if t.size < 2:
                continue
            steps_between = np.diff(counter)
            if np.any(steps_between <= 0) or not t[-1] > t[0]:
                continue  # not a log of increasing counters over increasing time
            periods = np.diff(t) / steps_between
            rate = (counter[-1] - counter[0]) / (t[-1] - t[0])
            rows.append(_timing_row(rid, "tel-truth", periods, rate, nominal))
    return pd.DataFrame(rows, columns=_TIMING_COLUMNS)


def position_gap(data: RunData) -> pd.DataFrame:
    """Gap (m) between each logged ``tel`` position and the truth position at its step.

    The paper's Δp (Buzz log vs rosbag). Only where ground truth exists (run
    directories); horizontal great-circle distance.

    Columns: ``robot, counter, step, time_s, gap_m``.
    """
    cols = ["robot", "counter", "step", "time_s", "gap_m"]
    logs = data.field
    if logs is None or data.truth is None or logs.tel.empty:
        return pd.DataFrame(columns=cols)
    tel = logs.tel
    step = logs.step_of(tel["robot"], tel["counter"])
    truth = data.truth.set_index(["robot", "step"])[["lat", "lon", "time_s"]]
    ok = np.isfinite(step)
    key = pd.MultiIndex.from_arrays(
        [tel["robot"].to_numpy()[ok], step[ok].astype(np.int64)], names=["robot", "step"]
    )
    true = truth.reindex(key)
    gap = geo.haversine_m(
        tel["lat"].to_numpy()[ok], tel["lon"].to_numpy()[ok], true["lat"], true["lon"]
    )
    return pd.DataFrame(
        {
            "robot": tel["robot"].to_numpy()[ok],
            "counter": tel["counter"].to_numpy()[ok],
            "step": step[ok].astype(np.int64),
            "time_s": true["time_s"].to_numpy(),
            "gap_m": np.asarray(gap, dtype=np.float64),
        }
    )


def position_gap_summary(gaps: pd.DataFrame) -> pd.DataFrame:
    """Per robot: ``robot, n, mean_gap_m, median_gap_m, p95_gap_m, max_gap_m``."""
    if gaps.empty:
        return pd.DataFrame(
            columns=["robot", "n", "mean_gap_m", "median_gap_m", "p95_gap_m", "max_gap_m"]
        )
    g = gaps.groupby("robot")["gap_m"]
    return pd.DataFrame(
        {
            "n": g.size(),
            "mean_gap_m": g.mean(),
            "median_gap_m": g.median(),
            "p95_gap_m": g.quantile(0.95),
            "max_gap_m": g.max(),
        }
    ).reset_index()


# -- alg: the connectivity (mean-correction flood) traffic -----------------------------


def alg_iterations(logs: FieldLogs) -> pd.DataFrame:
    """Per receiver iteration: how many ``alg`` lines and distinct originators it logged.

    An iteration's lines are the ``alg`` lines placed at that counter
    (:func:`~swarmlink.logs.readers.place_alg_lines`); lines that could not be placed
    count nowhere. The ideal is ``n_origins = expected_origins = N − 1`` every iteration
    (the paper's field result: between 1 and 2 of 2, never 0).

    ``active_neighbors``: other robots running at that iteration (:func:`sender_active`);
    ``in_window``: the iteration lies in :func:`active_window` (all others running).

    Columns: ``robot, iteration, step, n_lines, n_origins, n_direct, expected_origins,
    active_neighbors, in_window, no_message``.
    """
    grid = _iteration_grid(logs)
    alg = logs.alg[logs.alg["iteration"].notna()]
    per = (
        alg.assign(iteration=alg["iteration"].astype(np.int64))
        .groupby(["robot", "iteration"])
        .agg(
            n_lines=("origin", "size"), n_origins=("origin", "nunique"), n_direct=("direct", "sum")
        )
        .reset_index()
    )
    out = grid.merge(per, on=["robot", "iteration"], how="left")
    for col in ("n_lines", "n_origins", "n_direct"):
        out[col] = out[col].fillna(0).astype(np.int64)
    out["expected_origins"] = np.int64(max(len(_experiment_robots(logs)) - 1, 0))
    out["active_neighbors"] = np.int64(0)
    out["in_window"] = False
    for rid in logs.robots:
        sel = (out["robot"] == rid).to_numpy()
        its = out.loc[sel, "iteration"].to_numpy()
        active = np.zeros(its.size, dtype=np.int64)
        for other in _experiment_robots(logs):
            if other != rid:
                active += sender_active(logs, rid, other, its)
        out.loc[sel, "active_neighbors"] = active
        window = active_window(logs, rid)
        if window is not None:
            out.loc[sel, "in_window"] = (its >= window[0]) & (its <= window[1])
    out["no_message"] = out["n_lines"] == 0
    return out


def alg_recentness(logs: FieldLogs) -> pd.DataFrame:
    """Recentness of every received ``alg`` value.

    ``value`` is the originator's counter when it sent (or first sent) the value;
    ``origin_counter`` the originator's counter at the step the receiver logged it
    (``iteration + start_step[robot] − start_step[origin]``), and ``age_steps =
    origin_counter − value``: 0 for a direct message with one step of latency, more for
    relayed or delayed ones. ``out_of_order`` marks a value older than one the receiver
    already logged from that origin (relayed information bouncing in late).

    Columns: ``robot, iteration, step, origin, value, direct, origin_counter, age_steps,
    out_of_order, line``.
    """
    alg = logs.alg
    start = logs.start_step
    r_start = start.reindex(alg["robot"]).to_numpy(dtype=np.float64)
    o_start = start.reindex(alg["origin"]).to_numpy(dtype=np.float64)
    origin_counter = alg["iteration"].to_numpy() + r_start - o_start
    running = alg.groupby(["robot", "origin"])["value"].cummax()
    previous = running.groupby([alg["robot"], alg["origin"]]).shift(1)
    return pd.DataFrame(
        {
            "robot": alg["robot"].to_numpy(),
            "iteration": alg["iteration"].to_numpy(),
            "step": alg["iteration"].to_numpy() + r_start,
            "origin": alg["origin"].to_numpy(),
            "value": alg["value"].to_numpy(),
            "direct": alg["direct"].to_numpy(),
            "origin_counter": origin_counter,
            "age_steps": origin_counter - alg["value"].to_numpy(),
            "out_of_order": (alg["value"] < previous).to_numpy(),
            "line": alg["line"].to_numpy(),
        }
    )


def alg_summary(logs: FieldLogs) -> pd.DataFrame:
    """Per receiver: the ``alg`` traffic in a few numbers.

    Per-iteration statistics (``iterations``, ``mean_origins``, ``frac_no_message``,
    ``frac_all_origins``) are over the iterations in :func:`active_window` (all other
    robots running), as for Table I; line statistics over all lines.

    Columns: ``robot, iterations, alg_lines, lines_placed, mean_origins,
    frac_no_message, frac_all_origins, median_age_steps, mean_age_steps,
    p95_age_steps, max_age_steps, frac_stale, frac_out_of_order`` — ``frac_stale``: share
    of lines with age > 0; ages only where both robots' start steps are known.
    """
    it = alg_iterations(logs)
    it = it[it["in_window"]]
    per_it = it.groupby("robot")
    n_it = per_it.size()
    full = (it["n_origins"] >= it["expected_origins"]).groupby(it["robot"]).mean()
    rec = alg_recentness(logs)[["robot", "iteration", "age_steps", "out_of_order"]]
    per_line = rec.groupby("robot")
    n_lines, placed = per_line.size(), per_line["iteration"].count()
    ooo = per_line["out_of_order"].mean()
    aged = rec.dropna(subset=["age_steps"])
    age = aged.groupby("robot")["age_steps"]
    stale = (aged["age_steps"] > 0).groupby(aged["robot"]).mean()
    del rec, aged

    def get(series: pd.Series, rid: int, default=np.nan):
        return series.get(rid, default) if len(series) else default

    age_stats = {
        "median": age.median(),
        "mean": age.mean(),
        "p95": age.quantile(0.95),
        "max": age.max(),
    }
    rows = []
    for rid in logs.robots:
        rows.append(
            (
                int(rid),
                int(get(n_it, rid, 0)),
                int(get(n_lines, rid, 0)),
                int(get(placed, rid, 0)),
                float(get(per_it["n_origins"].mean(), rid)),
                float(get(per_it["no_message"].mean(), rid)),
                float(get(full, rid)),
                *(float(get(age_stats[k], rid)) for k in ("median", "mean", "p95", "max")),
                float(get(stale, rid)),
                float(get(ooo, rid)),
            )
        )
    return pd.DataFrame(
        rows,
        columns=[
            "robot",
            "iterations",
            "alg_lines",
            "lines_placed",
            "mean_origins",
            "frac_no_message",
            "frac_all_origins",
            "median_age_steps",
            "mean_age_steps",
            "p95_age_steps",
            "max_age_steps",
            "frac_stale",
            "frac_out_of_order",
        ],
    )


# -- rob: the robustness (2-hop) traffic -----------------------------------------------


def _experiment_robots(logs: FieldLogs) -> list[int]:
    ids = set(logs.robots)
    if len(logs.rob):
        ids |= {int(s) for s in logs.rob["sender"].unique()}
    return sorted(ids)


def _bounds(logs: FieldLogs) -> pd.DataFrame:
    """Per robot: ``first, last`` counters and their common-clock steps."""
    it = logs.iterations.set_index("robot")
    start = logs.start_step.reindex(it.index)
    return it.assign(first_step=start + it["first"], last_step=start + it["last"])


def sender_active(logs: FieldLogs, robot: int, sender: int, iterations: np.ndarray):
    """Whether ``sender``'s messages could reach ``robot`` at these of its iterations.

    A robot broadcasts from the step its counter starts to its last logged step, and a
    packet arrives at the earliest one step later: the sender is *active* for the
    receiver at steps ``[first_step + 1, last_step + 1]`` of the sender. All True when
    the start steps are unknown (counters cannot be related).
    """
    b = _bounds(logs)
    iterations = np.asarray(iterations, dtype=np.float64)
    if robot not in b.index or sender not in b.index:
        return np.ones(iterations.size, dtype=bool)
    step = b.at[robot, "first_step"] - b.at[robot, "first"] + iterations
    lo, hi = b.at[sender, "first_step"] + 1, b.at[sender, "last_step"] + 1
    if not (np.isfinite(lo) and np.all(np.isfinite(step))):
        return np.ones(iterations.size, dtype=bool)
    return (step >= lo) & (step <= hi)


def active_window(logs: FieldLogs, robot: int) -> tuple[int, int] | None:
    """``(first, last)`` iterations of ``robot`` in which every other robot was active.

    See :func:`sender_active`. None when that window is empty; the robot's whole
    iteration range when start steps are unknown.
    """
    b = _bounds(logs)
    if robot not in b.index:
        return None
    first, last = int(b.at[robot, "first"]), int(b.at[robot, "last"])
    iterations = np.arange(first, last + 1)
    ok = np.ones(iterations.size, dtype=bool)
    for other in _experiment_robots(logs):
        if other != robot:
            ok &= sender_active(logs, robot, other, iterations)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    return int(iterations[idx[0]]), int(iterations[idx[-1]])


def _arrival_matrix(
    logs: FieldLogs, rid: int, max_iteration: int | None = None, common: bool = False
):
    """(iterations, neighbour ids, (I, K) bool arrived) of one receiver."""
    row = logs.iterations[logs.iterations["robot"] == rid]
    neighbors = [r for r in _experiment_robots(logs) if r != rid]
    empty = np.zeros(0, np.int64), neighbors, np.zeros((0, len(neighbors)), bool)
    if row.empty:
        return empty
    first, last = int(row["first"].iat[0]), int(row["last"].iat[0])
    if common:
        window = active_window(logs, rid)
        if window is None:
            return empty
        first, last = window
    if max_iteration is not None:
        last = min(last, int(max_iteration))
    if last < first:
        return empty
    iterations = np.arange(first, last + 1, dtype=np.int64)
    arrived = np.zeros((iterations.size, len(neighbors)), dtype=bool)
    rob = logs.rob[logs.rob["robot"] == rid]
    col = {n: k for k, n in enumerate(neighbors)}
    c = rob["counter"].to_numpy() - first
    k = np.array([col.get(int(s), -1) for s in rob["sender"]], dtype=np.int64)
    ok = (c >= 0) & (c < iterations.size) & (k >= 0)
    arrived[c[ok], k[ok]] = True
    return iterations, neighbors, arrived


def rob_arrivals(logs: FieldLogs) -> pd.DataFrame:
    """Per receiver iteration and neighbour: did its ``secondhop`` message arrive?

    Columns: ``robot, iteration, step, neighbor, arrived, active`` (one row per
    iteration of the receiver and other robot of the experiment; ``active``: the
    neighbour was running then, see :func:`sender_active`).
    """
    parts = []
    for rid in logs.robots:
        iterations, neighbors, arrived = _arrival_matrix(logs, rid)
        if not neighbors or iterations.size == 0:
            continue
        parts.append(
            pd.DataFrame(
                {
                    "robot": np.int64(rid),
                    "iteration": np.repeat(iterations, len(neighbors)),
                    "neighbor": np.tile(np.asarray(neighbors, dtype=np.int64), iterations.size),
                    "arrived": arrived.ravel(),
                    "active": np.column_stack(
                        [sender_active(logs, rid, nb, iterations) for nb in neighbors]
                    ).ravel(),
                }
            )
        )
    if not parts:
        return pd.DataFrame(columns=["robot", "iteration", "step", "neighbor", "arrived", "active"])
    out = pd.concat(parts, ignore_index=True)
    out.insert(2, "step", logs.step_of(out["robot"], out["iteration"]))
    return out


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 2 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def table1(
    logs: FieldLogs, max_iteration: int | None = None, window: str = "common"
) -> pd.DataFrame:
    """The paper's Table I for every receiver and pair of its neighbours.

    Definition. The iterations of receiver *r* are its counter values (its Buzz
    iterations) over the part of its flight in which every other robot of the experiment
    was running — from one step after the last of them entered the experiment state to
    one step after the first of them stopped logging (:func:`active_window`): before a
    robot starts it sends no ``secondhop`` at all, which says nothing about the radio.
    ``window="all"`` takes all of *r*'s iterations instead (also the fallback when the
    robots' counters cannot be related); ``max_iteration`` cuts the window at that
    counter (the paper stopped at iteration 3000). In iteration *c*, *r* *lacks*
    neighbour *j*'s message when its ``rob`` log has no line (r, j, c). Then, for each
    pair (a, b) of the other robots (ids ascending):

    * ``lacking_a``, ``lacking_b``: fraction of those iterations lacking a's (b's)
      message;
    * ``corr_ab``: Pearson correlation of the two lack indicators (NaN when one is
      constant);
    * ``lacking_all``: fraction of those iterations without any ``rob`` message at all —
      the same on each of *r*'s rows.

    Ratios are in [0, 1]. For 3 robots this is the paper's table: one row per robot.

    Columns: exactly :data:`TABLE1_COLUMNS`.
    """
    if window not in ("common", "all"):
        raise ValueError(f"window must be 'common' or 'all', got {window!r}")
    rows = []
    for rid in logs.robots:
        iterations, neighbors, arrived = _arrival_matrix(
            logs, rid, max_iteration, common=window == "common"
        )
        if iterations.size == 0:
            continue
        lack = ~arrived
        lacking_all = float(lack.all(axis=1).mean()) if neighbors else 1.0
        for ia, ib in combinations(range(len(neighbors)), 2):
            rows.append(
                (
                    int(rid),
                    int(neighbors[ia]),
                    int(neighbors[ib]),
                    float(lack[:, ia].mean()),
                    float(lack[:, ib].mean()),
                    _pearson(lack[:, ia].astype(float), lack[:, ib].astype(float)),
                    lacking_all,
                )
            )
    return pd.DataFrame(rows, columns=TABLE1_COLUMNS)


def rob_summary(logs: FieldLogs) -> pd.DataFrame:
    """Per receiver and neighbour, over the iterations in which the neighbour was active.

    Columns: ``robot, neighbor, iterations, received, lacking_fraction,
    longest_gap_iterations`` (longest run of active iterations lacking its message).
    """
    rows = []
    for rid in logs.robots:
        iterations, neighbors, arrived = _arrival_matrix(logs, rid)
        for k, nb in enumerate(neighbors):
            active = sender_active(logs, rid, nb, iterations)
            got = arrived[active, k]
            lack = ~got
            longest = 0
            if lack.any():
                edges = np.diff(np.concatenate([[0], lack.astype(np.int8), [0]]))
                longest = int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())
            rows.append(
                (
                    int(rid),
                    int(nb),
                    int(got.size),
                    int(got.sum()),
                    float(lack.mean()) if got.size else np.nan,
                    longest,
                )
            )
    return pd.DataFrame(
        rows,
        columns=[
            "robot",
            "neighbor",
            "iterations",
            "received",
            "lacking_fraction",
            "longest_gap_iterations",
        ],
    )


def neighbor_counts(logs: FieldLogs) -> pd.DataFrame:
    """1-hop and 2-hop neighbours known to each receiver, per iteration.

    From the ``rob`` messages of that iteration only: ``one_hop`` = distinct senders;
    ``two_hop`` = size of {self} ∪ senders ∪ ids in their neighbour lists (every robot
    known within two hops, self included as in the paper); ``two_hop_entries`` = total
    ids in the received lists, repeats included (for three robots this is what ranges
    over the paper's "2 to 4").

    Columns: ``robot, iteration, step, one_hop, two_hop, two_hop_entries``.
    """
    grid = _iteration_grid(logs)
    rob = logs.rob
    if rob.empty:
        out = grid.assign(one_hop=0, two_hop=1, two_hop_entries=0)
        return out[["robot", "iteration", "step", "one_hop", "two_hop", "two_hop_entries"]]
    # Every id a receiver knows at an iteration, one row each: itself, each sender and
    # each listed id; distinct rows counted per (robot, iteration). (A Python loop over
    # the groups took ~5 s of the demo's analysis.)
    keys = ["robot", "counter"]
    listed = rob[[*keys, "neighbors"]].explode("neighbors").dropna(subset=["neighbors"])
    known_ids = pd.concat(
        [
            pd.DataFrame({"robot": rob["robot"], "counter": rob["counter"], "id": rob["robot"]}),
            pd.DataFrame({"robot": rob["robot"], "counter": rob["counter"], "id": rob["sender"]}),
            pd.DataFrame(
                {
                    "robot": listed["robot"],
                    "counter": listed["counter"],
                    "id": listed["neighbors"].astype("int64"),
                }
            ),
        ],
        ignore_index=True,
    ).drop_duplicates()
    by = rob.groupby(keys, sort=False)
    known = pd.DataFrame(
        {
            "one_hop": by["sender"].nunique(),
            "two_hop": known_ids.groupby(keys, sort=False).size(),
            "two_hop_entries": by["n_listed"].sum(),
        }
    )
    known = known.reset_index().rename(columns={"counter": "iteration"}).astype("int64")
    out = grid.merge(known, on=["robot", "iteration"], how="left")
    out = out.fillna({"one_hop": 0, "two_hop": 1, "two_hop_entries": 0})
    for col in ("one_hop", "two_hop", "two_hop_entries"):
        out[col] = out[col].astype(np.int64)
    return out[["robot", "iteration", "step", "one_hop", "two_hop", "two_hop_entries"]]


# -- lej: the coverage information (neighbour table) ----------------------------------


def _truth_positions(truth: pd.DataFrame) -> pd.DataFrame:
    return truth.set_index(["robot", "step"])[["x_m", "y_m", "z_m", "alive"]]


def _tel_positions(logs: FieldLogs) -> pd.DataFrame:
    tel = logs.tel
    step = logs.step_of(tel["robot"], tel["counter"])
    ok = np.isfinite(step)
    return pd.DataFrame(
        {"lat": tel["lat"].to_numpy()[ok], "lon": tel["lon"].to_numpy()[ok]},
        index=pd.MultiIndex.from_arrays(
            [tel["robot"].to_numpy()[ok], step[ok].astype(np.int64)], names=["robot", "step"]
        ),
    )


def _pair_true_distance(data: RunData, robot, other, step):
    """(horizontal m, 3-D m, source) of robot pairs at common-clock steps (NaN: unknown)."""
    robot = np.asarray(robot, dtype=np.int64)
    other = np.asarray(other, dtype=np.int64)
    step = np.asarray(step, dtype=np.float64)
    ok = np.isfinite(step)
    horiz = np.full(robot.size, np.nan)
    d3 = np.full(robot.size, np.nan)
    s = np.where(ok, step, -1).astype(np.int64)
    if data.truth is not None:
        pos = _truth_positions(data.truth)
        a = pos.reindex(pd.MultiIndex.from_arrays([robot, s]))
        b = pos.reindex(pd.MultiIndex.from_arrays([other, s]))
        dx = a["x_m"].to_numpy() - b["x_m"].to_numpy()
        dy = a["y_m"].to_numpy() - b["y_m"].to_numpy()
        dz = a["z_m"].to_numpy() - b["z_m"].to_numpy()
        horiz, d3 = np.hypot(dx, dy), np.sqrt(dx**2 + dy**2 + dz**2)
        horiz[~ok], d3[~ok] = np.nan, np.nan
        return horiz, d3, "truth"
    if data.field is not None and len(data.field.tel):
        pos = _tel_positions(data.field)
        a = pos.reindex(pd.MultiIndex.from_arrays([robot, s]))
        b = pos.reindex(pd.MultiIndex.from_arrays([other, s]))
        horiz, _ = geo.range_azimuth(
            a["lat"].to_numpy(), a["lon"].to_numpy(), b["lat"].to_numpy(), b["lon"].to_numpy()
        )
        horiz = np.asarray(horiz, dtype=np.float64)
        horiz[~ok] = np.nan
        return horiz, d3, "tel"
    return horiz, d3, "none"


def lej_distances(data: RunData) -> pd.DataFrame:
    """On-board (neighbour-table) distances against the true ones, per table entry.

    ``true_m`` is the horizontal distance between the two robots at the step the entry
    was logged: from ``truth.parquet`` in a run directory, else from the other robot's
    ``tel`` GPS at the same common-clock step (the ROSBuzz range formula). The table's
    range is horizontal too (ROSBuzz: elevation 0), so ``error_m = distance_m − true_m``
    compares like with like; ``true_3d_m`` (truth only) shows what altitude adds.

    Columns: ``robot, iteration, step, neighbor, distance_m, true_m, true_3d_m, error_m,
    truth_source``.
    """
    logs = data.field
    cols = [
        "robot",
        "iteration",
        "step",
        "neighbor",
        "distance_m",
        "true_m",
        "true_3d_m",
        "error_m",
        "truth_source",
    ]
    if logs is None or logs.lej.empty:
        return pd.DataFrame(columns=cols)
    lej = logs.lej
    step = logs.step_of(lej["robot"], lej["iteration"])
    horiz, d3, source = _pair_true_distance(data, lej["robot"], lej["neighbor"], step)
    return pd.DataFrame(
        {
            "robot": lej["robot"].to_numpy(),
            "iteration": lej["iteration"].to_numpy(),
            "step": step,
            "neighbor": lej["neighbor"].to_numpy(),
            "distance_m": lej["distance_m"].to_numpy(),
            "true_m": horiz,
            "true_3d_m": d3,
            "error_m": lej["distance_m"].to_numpy() - horiz,
            "truth_source": source,
        }
    )


def lej_error_summary(distances: pd.DataFrame) -> pd.DataFrame:
    """Per (robot, neighbour): on-board distance error statistics (entries with a truth).

    Columns: ``robot, neighbor, n, mean_error_m, mae_m, rmse_m, median_abs_m, p95_abs_m,
    max_abs_m``.
    """
    cols = [
        "robot",
        "neighbor",
        "n",
        "mean_error_m",
        "mae_m",
        "rmse_m",
        "median_abs_m",
        "p95_abs_m",
        "max_abs_m",
    ]
    d = distances.dropna(subset=["error_m"])
    if d.empty:
        return pd.DataFrame(columns=cols)
    err = d["error_m"]
    g = err.groupby([d["robot"], d["neighbor"]])
    absg = err.abs().groupby([d["robot"], d["neighbor"]])
    out = pd.DataFrame(
        {
            "n": g.size(),
            "mean_error_m": g.mean(),
            "mae_m": absg.mean(),
            "rmse_m": np.sqrt((err**2).groupby([d["robot"], d["neighbor"]]).mean()),
            "median_abs_m": absg.median(),
            "p95_abs_m": absg.quantile(0.95),
            "max_abs_m": absg.max(),
        }
    )
    out.index.names = ["robot", "neighbor"]
    return out.reset_index()[cols]


def comm_range_m(data: RunData) -> float | None:
    """Range (m) of the ground-truth graph of a run (None for field logs).

    The simulator's own definition (:func:`swarmlink.sim.build.true_graph_range_m`: the
    law's range in law mode, else where a log-distance link delivers half its packets);
    if the stored scenario no longer loads, the law range in law mode, else None.
    """
    if not data.scenario:
        return None
    try:
        from swarmlink.sim.build import true_graph_range_m
        from swarmlink.sim.scenario import scenario_from_dict

        value = float(true_graph_range_m(scenario_from_dict(data.scenario)))
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"range {value!r} m")
        return value
    except Exception as exc:
        law = data.scenario.get("law")
        if data.scenario.get("mode") == "law" and isinstance(law, dict):
            value = law.get("comm_range_m")
            if isinstance(value, int | float) and not isinstance(value, bool):
                if np.isfinite(value) and value > 0:
                    return float(value)
        warnings.warn(
            LogWarning(
                f"{data.directory / 'scenario.toml'}: cannot derive the true graph's range "
                f"({exc}); every alive robot counts as a true neighbour",
                data.directory / "scenario.toml",
            ),
            stacklevel=2,
        )
        return None


def _true_neighbors(data: RunData, grid: pd.DataFrame, range_m: float | None) -> pd.DataFrame:
    """(robot, iteration, neighbor) rows where the neighbour truly is in range."""
    logs = data.field
    others = _experiment_robots(logs)
    rows = grid.loc[grid.index.repeat(len(others))].reset_index(drop=True)
    rows["neighbor"] = np.tile(np.asarray(others, dtype=np.int64), len(grid))
    rows = rows[rows["neighbor"] != rows["robot"]].reset_index(drop=True)
    step = rows["step"].to_numpy()
    ok = np.isfinite(step)
    s = np.where(ok, step, -1).astype(np.int64)
    if data.truth is not None:
        alive = data.truth.set_index(["robot", "step"])["alive"]
        nb_alive = alive.reindex(pd.MultiIndex.from_arrays([rows["neighbor"], s])).to_numpy()
        present = ok & (nb_alive == True)  # noqa: E712 (object array with NaN)
        horiz, d3, _ = _pair_true_distance(data, rows["robot"], rows["neighbor"], step)
        dist = d3 if np.isfinite(d3).any() else horiz
    else:
        tel = _tel_positions(logs)
        key = pd.MultiIndex.from_arrays([rows["neighbor"].to_numpy(), s])
        present = ok & np.asarray(key.isin(tel.index), dtype=bool)
        dist, _, _ = _pair_true_distance(data, rows["robot"], rows["neighbor"], step)
    if range_m is not None:
        present &= dist <= range_m
    return rows[present][["robot", "iteration", "neighbor"]]


def _table_vs_truth(data: RunData, logs, range_m: float | None):
    """(grid, both): the lej iterations with their steps, and per (robot, iteration,
    neighbour) whether it is a true neighbour (``true``) and a table entry (``entry``)."""
    grid = logs.lej_lines[["robot", "iteration"]].copy()
    grid["step"] = logs.step_of(grid["robot"], grid["iteration"])
    true = _true_neighbors(data, grid, range_m).assign(true=True)
    entries = logs.lej[["robot", "iteration", "neighbor"]].assign(entry=True)
    both = true.merge(entries, on=["robot", "iteration", "neighbor"], how="outer")
    both["true"] = both["true"].astype("boolean").fillna(False).astype(bool)
    both["entry"] = both["entry"].astype("boolean").fillna(False).astype(bool)
    return grid, both


def table_entries(data: RunData, range_m: float | None = None) -> pd.DataFrame:
    """Neighbour-table size per iteration against the true neighbourhood.

    A *true neighbour* of *r* at a step: another robot that is alive (truth) — or, for
    field logs, logging ``tel`` at that step — and, when ``range_m`` is given, within it
    (3-D truth distance, else the ``tel`` distance). Pass
    :func:`comm_range_m` for a run.

    Columns: ``robot, iteration, step, n_entries, n_true_neighbors, n_missing,
    n_stale`` — ``n_missing``: true neighbours absent from the table; ``n_stale``:
    entries that are not true neighbours (e.g. kept until the 20 s purge).
    """
    logs = data.field
    cols = ["robot", "iteration", "step", "n_entries", "n_true_neighbors", "n_missing", "n_stale"]
    if logs is None or logs.lej_lines.empty:
        return pd.DataFrame(columns=cols)
    grid, both = _table_vs_truth(data, logs, range_m)
    agg = (
        both.assign(missing=both["true"] & ~both["entry"], stale=~both["true"] & both["entry"])
        .groupby(["robot", "iteration"])
        .agg(
            n_true_neighbors=("true", "sum"),
            n_missing=("missing", "sum"),
            n_stale=("stale", "sum"),
        )
        .reset_index()
    )
    out = grid.merge(
        logs.lej_lines[["robot", "iteration", "n_entries"]], on=["robot", "iteration"]
    ).merge(agg, on=["robot", "iteration"], how="left")
    for col in ("n_true_neighbors", "n_missing", "n_stale"):
        out[col] = out[col].fillna(0).astype(np.int64)
    return out[cols]


def table_coverage(data: RunData, range_m: float | None = None) -> pd.DataFrame:
    """Per (robot, neighbour): how often a true neighbour is missing from the table.

    True neighbours as in :func:`table_entries`. ``missing_fraction`` = iterations in
    which *j* is a true neighbour of *r* but absent from *r*'s table, over the iterations
    in which it is a true neighbour; ``stale_fraction`` = iterations with *j* in the
    table although not a true neighbour, over the iterations with *j* in the table.

    Columns: ``robot, neighbor, true_iterations, table_iterations, missing_fraction,
    stale_fraction``.
    """
    logs = data.field
    cols = [
        "robot",
        "neighbor",
        "true_iterations",
        "table_iterations",
        "missing_fraction",
        "stale_fraction",
    ]
    if logs is None or logs.lej_lines.empty:
        return pd.DataFrame(columns=cols)
    _, both = _table_vs_truth(data, logs, range_m)
    rows = []
    for (rid, nb), g in both.groupby(["robot", "neighbor"], sort=True):
        t, e = g["true"].to_numpy(), g["entry"].to_numpy()
        rows.append(
            (
                int(rid),
                int(nb),
                int(t.sum()),
                int(e.sum()),
                float((t & ~e).sum() / t.sum()) if t.any() else np.nan,
                float((e & ~t).sum() / e.sum()) if e.any() else np.nan,
            )
        )
    return pd.DataFrame(rows, columns=cols)


def pair_distances(data: RunData, max_robots: int = 12) -> pd.DataFrame:
    """Inter-robot distances over time, for every pair (from truth, else from ``tel``).

    Only the first ``max_robots`` robots (by id) are paired: the table grows with the
    square of the swarm.

    Columns: ``step, time_s, robot_a, robot_b, distance_m, distance_3d_m, source`` —
    horizontal distance; ``time_s`` from the truth, else ``step / nominal rate``.
    """
    cols = ["step", "time_s", "robot_a", "robot_b", "distance_m", "distance_3d_m", "source"]
    if data.truth is not None:
        keep = sorted(data.truth["robot"].unique())[:max_robots]
        t = data.truth[data.truth["robot"].isin(keep)]
        wide = {c: t.pivot(index="step", columns="robot", values=c) for c in ("x_m", "y_m", "z_m")}
        steps = wide["x_m"].index.to_numpy()
        time_s = t.groupby("step")["time_s"].first().reindex(steps).to_numpy()
        ids = list(wide["x_m"].columns)
        parts = []
        for a, b in combinations(ids, 2):
            dx = wide["x_m"][a] - wide["x_m"][b]
            dy = wide["y_m"][a] - wide["y_m"][b]
            dz = wide["z_m"][a] - wide["z_m"][b]
            parts.append(
                pd.DataFrame(
                    {
                        "step": steps,
                        "time_s": time_s,
                        "robot_a": np.int64(a),
                        "robot_b": np.int64(b),
                        "distance_m": np.hypot(dx, dy).to_numpy(),
                        "distance_3d_m": np.sqrt(dx**2 + dy**2 + dz**2).to_numpy(),
                        "source": "truth",
                    }
                )
            )
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
    logs = data.field
    if logs is None or logs.tel.empty:
        return pd.DataFrame(columns=cols)
    pos = _tel_positions(logs).reset_index()
    parts = []
    for a, b in combinations(logs.robots[:max_robots], 2):
        pa = pos[pos["robot"] == a].set_index("step")
        pb = pos[pos["robot"] == b].set_index("step")
        common = pa.index.intersection(pb.index)
        if common.empty:
            continue
        dist, _ = geo.range_azimuth(
            pa.loc[common, "lat"],
            pa.loc[common, "lon"],
            pb.loc[common, "lat"],
            pb.loc[common, "lon"],
        )
        parts.append(
            pd.DataFrame(
                {
                    "step": common.to_numpy(),
                    "time_s": common.to_numpy() * data.period_s,
                    "robot_a": np.int64(a),
                    "robot_b": np.int64(b),
                    "distance_m": np.asarray(dist, dtype=np.float64),
                    "distance_3d_m": np.nan,
                    "source": "tel",
                }
            )
        )
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)


# -- radio --------------------------------------------------------------------------------


def _nice_bin(max_distance: float) -> float:
    raw = max(max_distance, 1e-9) / 20.0
    exp = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * exp:
            return float(m * exp)
    return float(10 * exp)


def _wilson(k: np.ndarray, n: np.ndarray, z: float = 1.96):
    n = n.astype(np.float64)
    p = np.divide(k, n, out=np.full(n.shape, np.nan), where=n > 0)
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return centre - half, centre + half


def delivery_vs_distance(
    links: pd.DataFrame, bin_m: float | None = None, per_link: bool = False
) -> pd.DataFrame:
    """Packet delivery ratio against sender–receiver distance (from ``links.parquet``).

    Attempts are binned by ``distance_m`` into bins of ``bin_m`` metres (default: a
    round width giving about 20 bins). ``ratio_lo``/``ratio_hi``: Wilson 95 % interval.
    ``per_link=True`` adds ``sender, receiver`` (one row per directed link and bin).

    Columns: ``[sender, receiver,] distance_lo_m, distance_hi_m, distance_mid_m,
    attempts, delivered, ratio, ratio_lo, ratio_hi``.
    """
    keys = ["sender", "receiver"] if per_link else []
    cols = [
        *keys,
        "distance_lo_m",
        "distance_hi_m",
        "distance_mid_m",
        "attempts",
        "delivered",
        "ratio",
        "ratio_lo",
        "ratio_hi",
    ]
    if links is None or links.empty:
        return pd.DataFrame(columns=cols)
    dist = links["distance_m"].to_numpy(dtype=np.float64)
    width = float(bin_m) if bin_m else _nice_bin(float(dist.max()))
    if not width > 0:
        raise ValueError(f"bin_m must be positive, got {bin_m}")
    b = np.floor(dist / width).astype(np.int64)
    frame = links[keys].copy() if keys else pd.DataFrame(index=links.index)
    frame["bin"] = b
    frame["delivered"] = links["delivered"].to_numpy(dtype=bool)
    g = frame.groupby([*keys, "bin"], sort=True)["delivered"]
    out = pd.DataFrame({"attempts": g.size(), "delivered": g.sum()}).reset_index()
    out["distance_lo_m"] = out["bin"] * width
    out["distance_hi_m"] = (out["bin"] + 1) * width
    out["distance_mid_m"] = (out["bin"] + 0.5) * width
    out["ratio"] = out["delivered"] / out["attempts"]
    lo, hi = _wilson(out["delivered"].to_numpy(), out["attempts"].to_numpy())
    out["ratio_lo"], out["ratio_hi"] = lo, hi
    return out[cols]


# -- law runs ---------------------------------------------------------------------------


def lambda2_series(truth: pd.DataFrame) -> pd.DataFrame:
    """True λ2 against the robots' estimates, per recorded step.

    Estimates are over alive robots with a finite ``lambda2_est``. Steps where the true
    λ2 was not computed (large swarms: ``components`` = −1) have NaN truth.

    Columns: ``step, time_s, lambda2_true, components, connected, est_median, est_min,
    est_max, est_robots, rel_error_median``.
    """
    t = truth.copy()
    t.loc[t["components"] < 0, "lambda2_true"] = np.nan
    per = t.groupby("step", sort=True)
    out = pd.DataFrame(
        {
            "time_s": per["time_s"].first(),
            "lambda2_true": per["lambda2_true"].first(),
            "components": per["components"].first(),
        }
    )
    est = t[t["alive"] & np.isfinite(t["lambda2_est"])]
    g = est.groupby("step")["lambda2_est"]
    out["est_median"] = g.median()
    out["est_min"] = g.min()
    out["est_max"] = g.max()
    out["est_robots"] = g.size().reindex(out.index).fillna(0).astype(np.int64)
    lam = est["step"].map(out["lambda2_true"])
    rel = (est["lambda2_est"] - lam).abs() / lam.where(lam > 0)
    out["rel_error_median"] = rel.groupby(est["step"]).median()
    out["connected"] = np.where(out["components"] < 0, np.nan, out["components"] == 1)
    out = out.reset_index()
    return out[
        [
            "step",
            "time_s",
            "lambda2_true",
            "components",
            "connected",
            "est_median",
            "est_min",
            "est_max",
            "est_robots",
            "rel_error_median",
        ]
    ]


def connectivity_summary(truth: pd.DataFrame) -> pd.DataFrame:
    """One row: how connected a run stayed and how good the λ2 estimates were.

    Columns: ``steps, connected_fraction, first_disconnection_s (NaN: never),
    final_lambda2_true, min_lambda2_true, median_rel_error, has_estimates``.
    """
    s = lambda2_series(truth)
    known = s[s["components"] >= 0]
    disconnected = known[known["components"] > 1]
    return pd.DataFrame(
        [
            {
                "steps": len(s),
                "connected_fraction": float((known["components"] == 1).mean())
                if len(known)
                else np.nan,
                "first_disconnection_s": float(disconnected["time_s"].iloc[0])
                if len(disconnected)
                else np.nan,
                "final_lambda2_true": float(known["lambda2_true"].iloc[-1])
                if len(known)
                else np.nan,
                "min_lambda2_true": float(known["lambda2_true"].min()) if len(known) else np.nan,
                "median_rel_error": float(s["rel_error_median"].median())
                if s["rel_error_median"].notna().any()
                else np.nan,
                "has_estimates": bool(s["est_robots"].sum() > 0),
            }
        ]
    )
