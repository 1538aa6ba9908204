"""Per-run metrics of a sweep, from the true state of the swarm (the oracle's view).

:class:`RunMetrics` observes a run step by step (``run_scenario(observer=…)``) and keeps
what the failure study and gain tuning compare. "The swarm" is always the robots still
alive; its graph is the disk graph at the law's true range
(:func:`swarmlink.sim.build.true_graph_range_m`).

Scalars (one value per run):

=============================  =========================================================
``survived``                   1.0 if the alive robots were connected at every step, else 0.0
``time_to_first_split_s``      time of the first step with the alive robots split (NaN: never)
``final_connected``            1.0 if connected at the last step
``connected_step_fraction``    fraction of steps with the alive robots connected
``lambda2_final``              exact weighted λ2 at the last sample (0 when split)
``lambda2_min``                smallest sampled λ2
``articulation_points_mean``   mean over samples of the number of articulation points
``articulation_points_final``  articulation points at the last sample
``coverage_m2_mean``           mean over samples of the area covered (see below), m²
``coverage_m2_final``          covered area at the last sample, m²
``estimate_final_rel_error``   median over alive robots of |λ̂2 − λ2| / λ2 at the last step
                               (robots' own estimates; NaN without estimates or when λ2 = 0)
``energy_m2_per_s``            mean over robots of ∫|v|² dt, m²/s (control effort)
``path_length_m``              mean over robots of the distance flown, m
=============================  =========================================================

Coverage is the area of the union of disks of radius ``coverage_radius_m`` (default
half the communication range) around the alive robots, in the horizontal plane,
counted on a raster of cells ``radius / 10`` wide (relative error ≲ 1 % for the
radii swarms use). Time series (``series_*``, sampled every ``sample_every_s``): time,
λ2, connected, articulation points, coverage.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from swarmlink import graph
from swarmlink.sim.build import true_graph_range_m
from swarmlink.sim.engine import Engine, StepRecord, true_lambda2
from swarmlink.sim.scenario import Scenario

__all__ = ["SCALAR_METRICS", "SERIES_METRICS", "RunMetrics", "covered_area_m2"]

SCALAR_METRICS = (
    "survived",
    "time_to_first_split_s",
    "final_connected",
    "connected_step_fraction",
    "lambda2_final",
    "lambda2_min",
    "articulation_points_mean",
    "articulation_points_final",
    "coverage_m2_mean",
    "coverage_m2_final",
    "estimate_final_rel_error",
    "energy_m2_per_s",
    "path_length_m",
)
SERIES_METRICS = (
    "series_time_s",
    "series_lambda2",
    "series_connected",
    "series_articulation_points",
    "series_coverage_m2",
)
#: The coverage raster never has more cells than this (it coarsens instead).
_MAX_CELLS = 1_000_000


def covered_area_m2(positions_m: NDArray[np.float64], radius_m: float) -> float:
    """Area (m²) of the union of disks of ``radius_m`` around (N, ≥2) positions (x, y)."""
    pos = np.asarray(positions_m, dtype=np.float64)[:, :2]
    pos = pos[np.isfinite(pos).all(axis=1)]
    if pos.shape[0] == 0:
        return 0.0
    lo = pos.min(axis=0) - radius_m
    hi = pos.max(axis=0) + radius_m
    cell = radius_m / 10.0
    extent = hi - lo
    cells = float(np.prod(np.ceil(extent / cell)))
    if cells > _MAX_CELLS:
        cell *= math.sqrt(cells / _MAX_CELLS)
    nx_, ny_ = np.ceil(extent / cell).astype(np.int64)
    xs = lo[0] + (np.arange(nx_) + 0.5) * cell
    ys = lo[1] + (np.arange(ny_) + 0.5) * cell
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    dist, _ = cKDTree(pos).query(grid, distance_upper_bound=radius_m)
    return float(np.count_nonzero(np.isfinite(dist)) * cell * cell)


class RunMetrics:
    """Observer of one run (``observer(record, engine)``); :meth:`result` gives the row."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        sample_every_s: float = 1.0,
        coverage_radius_m: float | None = None,
    ) -> None:
        self.range_m = true_graph_range_m(scenario)
        self.width_m = graph.weight_width(self.range_m, scenario.law.edge_weight)
        self.radius_m = coverage_radius_m if coverage_radius_m is not None else self.range_m / 2
        self.dt_s = 1.0 / scenario.loop_rate_hz
        self.sample_every = max(round(sample_every_s * scenario.loop_rate_hz), 1)
        self.steps = 0
        self.connected_steps = 0
        self.first_split_s = math.nan
        self.last_connected = True
        self.energy = None
        self.path = None
        self.prev = None
        self.series: dict[str, list[float]] = {name: [] for name in SERIES_METRICS}
        self.last_alive: NDArray[np.bool_] | None = None
        self.last_estimate: NDArray[np.float64] | None = None

    def _connected(self, pos: NDArray[np.float64]) -> tuple[bool, graph.EdgeList]:
        edges = graph.range_edges(pos, self.range_m)
        count, _ = graph.connected_components(edges)
        return count <= 1, edges

    def __call__(self, rec: StepRecord, engine: Engine) -> None:
        pos = rec.positions_m
        alive = rec.alive
        if self.prev is None:
            self.energy = np.zeros(pos.shape[0])
            self.path = np.zeros(pos.shape[0])
        else:
            step = np.linalg.norm(pos - self.prev, axis=1)
            step[~np.isfinite(step)] = 0.0
            self.path += step
            self.energy += step**2 / self.dt_s  # |v|² dt with v = Δp / dt
        self.prev = pos.copy()
        self.last_alive = alive.copy()
        self.last_estimate = rec.lambda2_estimate
        alive_pos = pos[alive]
        connected, edges = self._connected(alive_pos)
        self.steps += 1
        self.connected_steps += connected
        self.last_connected = connected
        if not connected and math.isnan(self.first_split_s):
            self.first_split_s = float(rec.time_s)
        if rec.step % self.sample_every == 0:
            lam, _ = true_lambda2(pos, alive, self.range_m, self.width_m)
            s = self.series
            s["series_time_s"].append(float(rec.time_s))
            s["series_lambda2"].append(float(lam))
            s["series_connected"].append(float(connected))
            s["series_articulation_points"].append(float(graph.articulation_points(edges).size))
            s["series_coverage_m2"].append(covered_area_m2(alive_pos, self.radius_m))

    def _final_estimate_error(self) -> float:
        if self.last_estimate is None or self.prev is None or self.last_alive is None:
            return math.nan
        lam, _ = true_lambda2(self.prev, self.last_alive, self.range_m, self.width_m)
        est = np.asarray(self.last_estimate, dtype=np.float64)[self.last_alive]
        est = est[np.isfinite(est)]
        if lam <= 0 or est.size == 0:
            return math.nan
        return float(np.median(np.abs(est - lam) / lam))

    def result(self) -> dict[str, float | list[float]]:
        """The run's scalars and series (see the module docstring)."""
        s = self.series
        lam = np.asarray(s["series_lambda2"])
        arts = np.asarray(s["series_articulation_points"])
        cover = np.asarray(s["series_coverage_m2"])

        def last(values: NDArray[np.float64]) -> float:
            return float(values[-1]) if values.size else math.nan

        def mean(values: NDArray[np.float64]) -> float:
            return float(values.mean()) if values.size else math.nan

        out: dict[str, float | list[float]] = {
            "survived": float(self.steps > 0 and self.connected_steps == self.steps),
            "time_to_first_split_s": self.first_split_s,
            "final_connected": float(self.last_connected),
            "connected_step_fraction": self.connected_steps / self.steps
            if self.steps
            else math.nan,
            "lambda2_final": last(lam),
            "lambda2_min": float(lam.min()) if lam.size else math.nan,
            "articulation_points_mean": mean(arts),
            "articulation_points_final": last(arts),
            "coverage_m2_mean": mean(cover),
            "coverage_m2_final": last(cover),
            "estimate_final_rel_error": self._final_estimate_error(),
            "energy_m2_per_s": float(self.energy.mean()) if self.energy is not None else math.nan,
            "path_length_m": float(self.path.mean()) if self.path is not None else math.nan,
        }
        out.update({name: list(values) for name, values in s.items()})
        return out
