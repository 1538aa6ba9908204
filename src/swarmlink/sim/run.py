"""Run a scenario to the end, streaming its run directory (see :mod:`swarmlink.logs.rundir`)."""

from __future__ import annotations

import time
import tracemalloc
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmlink import geo, graph
from swarmlink.errors import SwarmlinkWarning
from swarmlink.logs import field as field_logs
from swarmlink.logs.rundir import (
    LINKS_SCHEMA,
    RADIO_SCHEMA,
    TRUTH_SCHEMA,
    ParquetStream,
    run_directory,
    write_summary,
)
from swarmlink.sim.build import build_engine, n_steps, true_graph_range_m
from swarmlink.sim.engine import Engine, StepRecord, true_lambda2
from swarmlink.sim.scenario import Scenario, max_frame_delay_s, scenario_to_toml

__all__ = ["RunResult", "run_scenario"]

#: Above this many robots the exact λ2 (sparse eigensolver) is computed only every
#: ``_LARGE_LAMBDA2_EVERY`` recorded steps: it would otherwise dominate the run time.
_LARGE_SWARM = 1000
_LARGE_LAMBDA2_EVERY = 50
#: Channel attempts are logged per link only for swarms up to this size.
_LINK_LOG_MAX_ROBOTS = 200


@dataclass(frozen=True)
class RunResult:
    summary: dict
    out_dir: Path | None


class _Recorder:
    """Turns step records into the run directory's files and the summary's tallies."""

    def __init__(
        self,
        scenario: Scenario,
        engine: Engine,
        out_dir: Path | None,
        *,
        swarm_streams: bool = True,
    ) -> None:
        """``swarm_streams=False``: no radio.parquet / links.parquet rows (a robot process
        keeps its own radio row: the streams would cover every robot of the swarm)."""
        self.sc = scenario
        self.engine = engine
        self.out = out_dir
        self.every = scenario.logging.every_n_steps
        self.comm_range = true_graph_range_m(scenario)
        self.width = graph.weight_width(self.comm_range, scenario.law.edge_weight)
        self.origin = scenario.robots.geo_origin
        self.dim = scenario.robots.dimension
        self.connected: list[bool] = []
        self.lambda2_true: list[float] = []
        self.rel_errors: list[float] = []
        self.messages_sent = 0
        self.rejected = 0
        self.dropped = 0
        self.queue_peak = 0
        self.last_lambda2 = float("nan")
        self.valid_steps = 0
        self.valid_robot_steps = 0
        self.alive_robot_steps = 0
        self.start_m = engine.positions.copy()
        self.diverged = np.zeros(engine.n, dtype=bool)
        self.diverged_at_s: float | None = None
        chunk = scenario.logging.stream_chunk_steps * max(engine.n, 1)
        self.truth = self.radio = self.links = None
        self.field = self.rosbuzz = None
        if out_dir is None:
            return
        (out_dir / "scenario.toml").write_text(scenario_to_toml(scenario), encoding="utf-8")
        if scenario.logging.truth:
            self.truth = ParquetStream(out_dir / "truth.parquet", TRUTH_SCHEMA, chunk)
        if swarm_streams:
            self.radio = ParquetStream(out_dir / "radio.parquet", RADIO_SCHEMA, chunk)
        if swarm_streams and engine.n <= _LINK_LOG_MAX_ROBOTS:
            self.links = ParquetStream(out_dir / "links.parquet", LINKS_SCHEMA, chunk)
        if scenario.logging.field_logs and engine.traffic is not None:
            self.field = field_logs.FieldLogWriter(out_dir / "field")
        if scenario.logging.rosbuzz_log:
            self.rosbuzz = field_logs.RosbuzzLogWriter(out_dir / "rosbuzz", engine.ids)

    def record(self, rec: StepRecord) -> None:
        law_out = self.engine.last_law_output
        if law_out is not None and law_out.estimate_valid is not None:
            self.valid_robot_steps += int((law_out.estimate_valid & rec.alive).sum())
            self.alive_robot_steps += int(rec.alive.sum())
        self._check_divergence(rec)
        n = self.engine.n
        ids = self.engine.ids
        pack = rec.pack
        self.messages_sent += int(pack.n_messages.sum())
        self.rejected += int(rec.enqueue_rejected.sum())
        self.dropped += int(rec.enqueue_dropped.sum())
        self.queue_peak = max(self.queue_peak, int(pack.queue_length.max(initial=0)))
        latlon = None
        if self.field is not None or self.rosbuzz is not None or self.truth is not None:
            latlon = geo.enu_to_geodetic(rec.positions_m, *self.origin)
        if self.field is not None and rec.traffic_lines is not None:
            self._field_lines(rec, latlon)
        if self.rosbuzz is not None:
            self._rosbuzz_lines(rec, latlon)
        if self.radio is not None:
            pk_count = np.bincount(rec.packets_receiver, minlength=n)
            msg_count = np.bincount(rec.inbox_receiver, minlength=n)
            self.radio.append(
                {
                    "step": np.full(n, rec.step),
                    "robot": ids,
                    "transmitted": pack.transmitted,
                    "n_messages": pack.n_messages,
                    "payload_bytes": pack.payload_bytes,
                    "frame_bytes": pack.frame_bytes,
                    "queue_length": pack.queue_length,
                    "queue_bytes": pack.queue_bytes,
                    "rejected_oversize": rec.enqueue_rejected,
                    "dropped_queue_full": rec.enqueue_dropped,
                    "packets_received": pk_count,
                    "messages_received": msg_count,
                    "links_attempted": np.bincount(rec.attempts_sender, minlength=n),
                    "links_delivered": np.bincount(
                        rec.attempts_sender[rec.attempts_delivered], minlength=n
                    ),
                }
            )
        if self.links is not None and rec.attempts_sender.size:
            self.links.append(
                {
                    "step": np.full(rec.attempts_sender.size, rec.step),
                    "sender": ids[rec.attempts_sender],
                    "receiver": ids[rec.attempts_receiver],
                    "distance_m": rec.attempts_distance_m,
                    "delivered": rec.attempts_delivered,
                }
            )
        if rec.step % self.every:
            return
        big = n > _LARGE_SWARM
        if not big or (rec.step // self.every) % _LARGE_LAMBDA2_EVERY == 0:
            lam, comps = true_lambda2(
                rec.positions_m[:, : self.dim], rec.alive, self.comm_range, self.width
            )
            self.connected.append(comps == 1)
            self.lambda2_true.append(lam)
            self.last_lambda2 = lam
            if rec.lambda2_estimate is not None and lam > 0:
                est = rec.lambda2_estimate[rec.alive]
                est = est[np.isfinite(est)]
                if est.size:
                    self.rel_errors.append(float(np.median(np.abs(est - lam) / lam)))
        else:
            lam, comps = float("nan"), -1
        if self.truth is not None:
            est = rec.lambda2_estimate if rec.lambda2_estimate is not None else np.full(n, np.nan)
            # A run-away estimate is not a number to analyse (it is never valid; the
            # divergence is reported, see _check_divergence).
            est = np.where(np.isinf(est), np.nan, est)
            law_out = self.engine.last_law_output
            valid = (
                law_out.estimate_valid
                if law_out is not None and law_out.estimate_valid is not None
                else np.zeros(n, dtype=bool)
            )
            self.truth.append(
                {
                    "step": np.full(n, rec.step),
                    "time_s": np.full(n, rec.time_s),
                    "robot": ids,
                    "x_m": rec.positions_m[:, 0],
                    "y_m": rec.positions_m[:, 1],
                    "z_m": rec.positions_m[:, 2],
                    "lat": latlon[:, 0],
                    "lon": latlon[:, 1],
                    "alive": rec.alive,
                    "lambda2_est": est,
                    "estimate_valid": valid,
                    "lambda2_true": np.full(n, lam),
                    "components": np.full(n, comps),
                }
            )

    def _field_lines(self, rec: StepRecord, latlon) -> None:
        ids = self.engine.ids
        lines = rec.traffic_lines
        for robot in np.flatnonzero(self.engine.traffic_state.started):
            self.field.start(ids[robot], latlon[robot, 0], latlon[robot, 1])
        w = self.field.write
        for rx, origin, value in zip(
            lines.alg_receiver, lines.alg_origin, lines.alg_value, strict=True
        ):
            w("alg", ids[rx], field_logs.alg_line(ids[rx], int(origin), value))
        for rx, tx, counter, nbrs in zip(
            lines.rob_receiver, lines.rob_sender, lines.rob_counter, lines.rob_ids, strict=True
        ):
            value = field_logs.secondhop_value(nbrs)
            w("rob", ids[rx], field_logs.rob_line(ids[rx], ids[tx], counter, value))
        for robot, counter in zip(lines.tel_robot, lines.tel_counter, strict=True):
            lat, lon = latlon[robot, 0], latlon[robot, 1]
            w("tel", ids[robot], field_logs.tel_line(ids[robot], counter, lat, lon))
        table = rec.table
        for robot in lines.lej_robot:
            sel = table.receiver == robot
            w(
                "lej",
                ids[robot],
                field_logs.lej_line(
                    ids[robot], table.sender[sel], table.range_m[sel], table.azimuth_rad[sel]
                ),
            )

    def _rosbuzz_lines(self, rec: StepRecord, latlon) -> None:
        ids = self.engine.ids
        table = rec.table
        pack = rec.pack
        sent_packets = self.engine.stack_state.counters.packets_sent
        for robot in range(self.engine.n):
            sel = table.receiver == robot
            pk = rec.packets_receiver == robot
            time_ns = round(rec.tick_time_s[robot] * 1e9)
            head = [
                time_ns,
                latlon[robot, 0],
                latlon[robot, 1],
                latlon[robot, 2],
                int(sel.sum()) + 1,
                int(sel.sum()),
                int(pk.sum()),
                int(sent_packets[robot]),
                time_ns if pack.transmitted[robot] else 0,
                int(pack.frame_bytes[robot]),
                "alive" if rec.alive[robot] else "failed",
            ]
            neighbors = zip(
                table.sender[sel],
                table.range_m[sel],
                table.azimuth_rad[sel],
                table.elevation_rad[sel],
                strict=True,
            )
            packets = [
                (
                    int(ids[s]),
                    int(num),
                    int(size),
                    round(sent * 1e9),
                    round(arr * 1e9),
                )
                for s, num, size, sent, arr in zip(
                    rec.packets_sender[pk],
                    rec.packets_number[pk],
                    rec.packets_bytes[pk],
                    rec.packets_send_time_s[pk],
                    rec.packets_arrival_s[pk],
                    strict=True,
                )
            ]
            self.rosbuzz.write(int(ids[robot]), head, neighbors, packets)

    def close(self) -> None:
        for stream in (self.truth, self.radio, self.links):
            if stream is not None:
                stream.close()
        if self.field is not None:
            # Robots that never entered the experiment state still get (empty) logs.
            latlon = geo.enu_to_geodetic(self.engine.positions, *self.origin)
            for robot, rid in enumerate(self.engine.ids):
                self.field.start(rid, latlon[robot, 0], latlon[robot, 1])
        for writer in (self.field, self.rosbuzz):
            if writer is not None:
                writer.close()

    def _check_divergence(self, rec: StepRecord) -> None:
        """Warn once, and count, when robots' estimators run away (PI consensus)."""
        law = self.engine.law
        check = getattr(law.estimator, "diverged", None) if law is not None else None
        if check is None:
            return
        now = np.asarray(check(self.engine.law_state.estimator), dtype=bool) & rec.alive
        if not now.any() or (now <= self.diverged).all():
            return
        first = self.diverged_at_s is None
        self.diverged |= now
        if not first:
            return
        self.diverged_at_s = rec.time_s
        robot = int(self.engine.ids[np.flatnonzero(now)[0]])
        delay = max_frame_delay_s(self.sc)
        periods = delay * self.sc.loop_rate_hz
        lag = (
            f"; frames take up to {delay:.3g} s = {periods:.3g} loop periods, which "
            "delayed consensus does not tolerate"
            if periods > 0.5
            else ""
        )
        warnings.warn(
            SwarmlinkWarning(
                f"estimator.kind = {self.sc.estimator.kind!r} diverged at t = "
                f"{rec.time_s:.3g} s (robot {robot} first, {int(now.sum())} robots): its "
                f"state grows without bound{lag}; those estimates are invalid from then on "
                "(summary.json: estimator_diverged_robots). Lower the gains or step_h, or "
                "use another estimator"
            ),
            stacklevel=2,
        )

    def summary(self, steps: int, wall_s: float, peak_bytes: int | None) -> dict:
        counters = self.engine.counters
        attempts = counters["channel_attempts"]
        return {
            "scenario": self.sc.name,
            "robots": self.engine.n,
            "steps": steps,
            "wall_s": wall_s,
            "steps_per_s": steps / wall_s if wall_s > 0 else float("nan"),
            "connected_fraction": float(np.mean(self.connected)) if self.connected else None,
            "final_lambda2": self.last_lambda2,
            "lambda2_median_rel_error": (
                float(np.median(self.rel_errors)) if self.rel_errors else None
            ),
            "delivery_ratio": counters["channel_delivered"] / attempts if attempts else None,
            "channel_attempts": attempts,
            "channel_delivered": counters["channel_delivered"],
            "messages_sent": self.messages_sent,
            "rejected_oversize": self.rejected,
            "dropped_queue_full": self.dropped,
            "queue_peak": self.queue_peak,
            "failed_robots": int((~self.engine.alive).sum()),
            "robot_ids": [int(i) for i in self.engine.ids],
            "traffic_start_step": [int(k) for k in self.engine.traffic_start_step],
            "peak_traced_memory_mb": None if peak_bytes is None else peak_bytes / 2**20,
            "estimate_valid_fraction": (
                self.valid_robot_steps / self.alive_robot_steps if self.alive_robot_steps else None
            ),
            "goal_progress": self.goal_progress(),
            "estimator_diverged_robots": int(self.diverged.sum()),
            "estimator_diverged_at_s": self.diverged_at_s,
        }

    def goal_progress(self) -> float | None:
        """Mean over robots of the fraction of their start-to-goal distance covered."""
        law = self.engine.law
        goals = None if law is None else law.goals_m
        if goals is None:
            return None
        dim = goals.shape[1]
        start = np.linalg.norm(goals - self.start_m[:, :dim], axis=1)
        end = np.linalg.norm(goals - self.engine.positions[:, :dim], axis=1)
        ok = start > 0
        return float(np.mean(1.0 - end[ok] / start[ok])) if ok.any() else None


def run_scenario(
    scenario: Scenario,
    out_dir: Path | str | None = None,
    *,
    progress: bool = True,
    trace_memory: bool = False,
    force: bool = False,
    threads: int = 1,
    observer: Callable[[StepRecord, Engine], None] | None = None,
) -> RunResult:
    """Build and run ``scenario``; write its run directory to ``out_dir`` (if given).

    ``out_dir`` must be new or empty; one that holds an earlier run raises
    :class:`swarmlink.errors.RunDirError` unless ``force``, which replaces it once the new
    run is complete (:func:`swarmlink.logs.rundir.run_directory`). The engine is built
    before anything is written, so a scenario that cannot run leaves no folder behind.
    A rich progress bar appears once a run has taken more than a second. ``threads``:
    see :func:`swarmlink.sim.build.build_engine` (same results for any count).
    ``observer(record, engine)`` is called after every step (metrics beyond the summary,
    e.g. :mod:`swarmlink.sweep.metrics`); it must not change the engine.
    """
    engine = build_engine(scenario, threads=threads)
    if out_dir is None:
        return _run(scenario, engine, None, progress, trace_memory, observer)
    with run_directory(out_dir, force=force) as stage:
        result = _run(scenario, engine, stage, progress, trace_memory, observer)
    return RunResult(result.summary, Path(out_dir))


def _run(
    scenario: Scenario,
    engine: Engine,
    out: Path | None,
    progress: bool,
    trace_memory: bool,
    observer: Callable[[StepRecord, Engine], None] | None = None,
) -> RunResult:
    if trace_memory:
        tracemalloc.start()
    total = n_steps(scenario)
    recorder = _Recorder(scenario, engine, out)
    bar = None
    task = None
    start = time.perf_counter()
    try:
        for k in range(total):
            rec = engine.step()
            recorder.record(rec)
            if observer is not None:
                observer(rec, engine)
            if progress and bar is None and time.perf_counter() - start > 1.0:
                from rich.progress import Progress

                bar = Progress(transient=True)
                bar.start()
                task = bar.add_task(f"{scenario.name}: {engine.n} robots", total=total)
            if bar is not None:
                bar.update(task, completed=k + 1)
    finally:
        if bar is not None:
            bar.stop()
        recorder.close()
    wall = time.perf_counter() - start
    peak = None
    if trace_memory:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    summary = recorder.summary(total, wall, peak)
    if out is not None:
        write_summary(out / "summary.json", summary)
    return RunResult(summary, out)
