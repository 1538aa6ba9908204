"""Scenarios as validated data: one frozen pydantic model per TOML section.

A scenario is a TOML file (or a shipped preset) plus ``--set key=value`` overrides.
:func:`load_scenario` reads, overrides, validates, and raises :class:`ScenarioError`
with a *one-line* message naming the field path, the bad value and what is allowed::

    robots.count = -3: must be ≥ 1
    radio.channel.kind = 'foo': must be one of ideal, bernoulli, log_distance, gilbert_elliott
    law.sigmaa: unknown field (did you mean sigma?)

Every field has a default, a description ending in its unit in brackets (``[m]``,
``[s]``, ``[Hz]``, ``[-]`` for dimensionless) and constraints. ``SCENARIOS.md`` next to
this file is generated from the models by :func:`scenario_reference_markdown`.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
import tomllib
import zlib
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from swarmlink.errors import SwarmlinkError
from swarmlink.estimation import MOVING_SWARM_PARAMS, FloodedStateParams, PIConsensusParams

__all__ = [
    "CHANNEL_PRESET_NAMES",
    "FIELD_STUDY_MAX_ROBOTS",
    "ChannelConfig",
    "EstimatorConfig",
    "FailuresConfig",
    "LawConfig",
    "LoggingConfig",
    "NeighborsConfig",
    "OracleConfig",
    "PIConsensusConfig",
    "PowerIterationConfig",
    "RadioConfig",
    "RobotsConfig",
    "Scenario",
    "ScenarioError",
    "StackConfig",
    "TrafficConfig",
    "TrajectoryConfig",
    "apply_overrides",
    "channel_preset_fields",
    "grid_shape",
    "initial_positions",
    "list_presets",
    "load_scenario",
    "preset_path",
    "reference_path",
    "scenario_from_dict",
    "scenario_reference_markdown",
    "scenario_to_toml",
    "stream_rng",
    "write_scenario_reference",
]

#: Most robots the scripted ``field-study`` trajectory can choreograph.
FIELD_STUDY_MAX_ROBOTS = 8

#: Radio presets a channel ``preset`` names; their numbers live in
#: :mod:`swarmlink.radio.channel` (one source of truth, see :func:`channel_preset_fields`).
CHANNEL_PRESET_NAMES = ("xbee868", "xbeepro900hp")

_PRESET_DIR = "presets"


_PI_DEFAULTS = MOVING_SWARM_PARAMS
_FS_DEFAULTS = FloodedStateParams()
_PC_DEFAULTS = PIConsensusParams()


class ScenarioError(SwarmlinkError, ValueError):
    """A scenario that cannot be loaded or is invalid; the message is one line."""

    def __init__(
        self, message: str, problems: Sequence[str] = (), source: str | None = None
    ) -> None:
        super().__init__(message)
        #: Each problem found, one line each (the message joins them with "; ").
        self.problems: tuple[str, ...] = tuple(problems) or (message,)
        #: Where the scenario came from (a file path, "preset <name>"), if known.
        self.source = source


def _field(
    default: Any,
    meaning: str,
    unit: str | None = None,
    *,
    allowed: str | None = None,
    **constraints: Any,
) -> Any:
    """A pydantic Field whose description is ``meaning [unit]``."""
    extra = {"allowed": allowed} if allowed is not None else None
    description = meaning if unit is None else f"{meaning} [{unit}]"
    return Field(default, description=description, json_schema_extra=extra, **constraints)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- robots


class RobotsConfig(_Section):
    """The robots: how many, where they start, how fast, how their loops tick."""

    count: int = _field(20, "Number of robots N", "robots", ge=1)
    dimension: Literal[2, 3] = _field(2, "Space the robots move in: 2 (planar) or 3", "-")
    init: Literal["uniform", "grid", "ghedini", "explicit"] = _field(
        "uniform",
        "Initial layout: uniform random in the arena, a centred square grid, one of "
        "Ghedini's 20-robot layouts, or the explicit positions list",
    )
    init_seed: int | None = _field(
        None, "Seed of the uniform layout; unset = derived from the scenario seed", "-", ge=0
    )
    require_connected: bool = _field(
        False,
        "Uniform init only: redraw (up to 1000 times) until the disk graph at "
        "law.comm_range_m is connected",
    )
    spacing_m: float = _field(5.0, "Grid init: distance between grid neighbours", "m", gt=0)
    ghedini_network: int = _field(
        1, "Ghedini init: which reference layout (1–4, 50 × 50 m, R = 16 m)", "-", ge=1, le=4
    )
    positions: tuple[tuple[float, ...], ...] | None = _field(
        None, "Explicit init: one [x, y(, z)] per robot (east, north, up)", "m"
    )
    arena_m: tuple[float, ...] = _field(
        (50.0, 50.0),
        "Arena extent [width (east), height (north)(, depth (up))]; uniform and grid "
        "layouts fill [0, width] × [0, height]",
        "m",
        min_length=2,
        max_length=3,
    )
    altitude_m: float = _field(
        10.0,
        "Flight altitude above the geo origin: the altitude in GPS-style positions in 2-D, "
        "the initial height in 3-D when arena_m has no depth",
        "m",
        ge=0,
    )
    v_max_mps: float = _field(2.0, "Saturation of each robot's speed command ‖u_i‖", "m/s", gt=0)
    geo_origin: tuple[float, ...] = _field(
        (29.067899, -13.662235),
        "[latitude, longitude] of the local origin (x east, y north) for GPS-style "
        "positions; default: centre of the Lanzarote field-study geofence",
        "deg",
        min_length=2,
        max_length=2,
    )
    loop_phase: Literal["random", "aligned"] = _field(
        "aligned",
        "Control-loop phases: all robots tick together, or each starts at a random offset "
        "within one period (the field robots were not synchronised)",
    )
    period_jitter_s: float = _field(
        0.0,
        "Standard deviation of each loop period around 1/loop_rate_hz (best-effort OS scheduling)",
        "s",
        ge=0,
    )
    ids: tuple[int, ...] | None = _field(
        None,
        "Explicit robot ids (what packets and logs carry), e.g. [24, 25, 26]; unset = 0..N−1",
        "-",
    )

    @field_validator("arena_m")
    @classmethod
    def _positive_arena(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if any(not (side > 0 and math.isfinite(side)) for side in value):
            raise ValueError("every arena side must be a finite number > 0")
        return value

    @field_validator("geo_origin")
    @classmethod
    def _valid_origin(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        lat, lon = value
        if not -89.0 <= lat <= 89.0 or not -180.0 <= lon <= 180.0:
            raise ValueError("must be [latitude in [−89, 89], longitude in [−180, 180]]")
        return value

    @field_validator("ids")
    @classmethod
    def _valid_ids(cls, value: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if value is None:
            return value
        if any(i < 0 for i in value):
            raise ValueError("must all be ≥ 0")
        if len(set(value)) != len(value):
            dup = sorted({i for i in value if value.count(i) > 1})
            raise ValueError(f"must be unique (repeated: {', '.join(map(str, dup))})")
        if list(value) != sorted(value):
            raise ValueError("must be listed in increasing order (robots are kept sorted by id)")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> RobotsConfig:
        n, dim = self.count, self.dimension
        if dim == 2 and len(self.arena_m) == 3:
            raise ValueError(
                f"arena_m = {_show(list(self.arena_m))}: has a depth but dimension = 2"
            )
        if self.ids is not None and len(self.ids) != n:
            raise ValueError(f"ids: has {len(self.ids)} entries but count = {n}")
        if self.init == "explicit":
            if self.positions is None:
                raise ValueError("positions: required when init = 'explicit'")
            if len(self.positions) != n:
                raise ValueError(f"positions: has {len(self.positions)} entries but count = {n}")
            for k, row in enumerate(self.positions):
                if len(row) != dim:
                    raise ValueError(
                        f"positions[{k}] = {_show(list(row))}: must have {dim} coordinates "
                        f"(dimension = {dim})"
                    )
                if not all(math.isfinite(c) for c in row):
                    raise ValueError(f"positions[{k}] = {_show(list(row))}: must be finite")
        elif self.positions is not None:
            raise ValueError(
                f"positions: given but init = {self.init!r} (set init = 'explicit' to use them)"
            )
        if self.init == "ghedini":
            if n != 20:
                raise ValueError(f"count = {n}: init = 'ghedini' layouts have 20 robots")
        if self.init == "grid":
            cols, rows = grid_shape(n)
            span_x, span_y = (cols - 1) * self.spacing_m, (rows - 1) * self.spacing_m
            width, height = self.arena_m[0], self.arena_m[1]
            if span_x > width or span_y > height:
                raise ValueError(
                    f"spacing_m = {_show(self.spacing_m)}: a {cols} × {rows} grid spans "
                    f"{span_x:g} × {span_y:g} m, more than arena_m = {_show(list(self.arena_m))}"
                )
        return self


# ------------------------------------------------------------------------------ law


class LawConfig(_Section):
    """The control law u = σ·u_c + ψ·u_r + ζ·u_LJ (SPEC §2–§7)."""

    sigma: float = _field(2.0, "Connectivity gain σ (weight of u_c)", "-", ge=0)
    psi: float = _field(1.0, "Robustness gain ψ (weight of u_r)", "-", ge=0)
    zeta: float = _field(1.0, "Coverage gain ζ (weight of u_LJ)", "-", ge=0)
    comm_range_m: float = _field(
        16.0, "Range R of the weight model a_ij (a_ij = 0 beyond R)", "m", gt=0
    )
    edge_weight: float = _field(
        0.2,
        "Weight Δ at the range edge; sets the Gaussian width s² = R²/(2 ln(1/Δ))",
        "-",
        gt=0,
        lt=1,
    )
    epsilon: float = _field(0.2, "Connectivity floor ε of V(λ2) = coth(λ2 − ε)", "-", ge=0)
    below_epsilon_gain: float = _field(
        100.0, "Used in place of csch²(λ̂2 − ε) when the estimate λ̂2 ≤ ε", "-", ge=0
    )
    a: float = _field(4.0, "Lennard-Jones repulsive exponent a (a > b)", "-", gt=0)
    b: float = _field(2.0, "Lennard-Jones attractive exponent b", "-", gt=0)
    delta_m: float = _field(8.0, "Lennard-Jones target spacing δ (zero force at d = δ)", "m", gt=0)
    iota: float = _field(30.0, "Lennard-Jones magnitude ι", "m²/s", ge=0)
    beta: int = _field(
        1, "Robustness β: a 2-hop robot reached by ≤ β relays is vulnerable", "relays", ge=1
    )
    threshold: float | Literal["stochastic"] = _field(
        "stochastic",
        "Robustness threshold r of ξ_r(ν) = [ν ≥ r]: a fixed value, or 'stochastic' = drawn "
        "from U(0, 1) at every step (Ghedini's reference code)",
        "-",
        allowed="'stochastic' or a number in [0, 1]",
    )
    robustness_gain: float = _field(
        1.0, "Scale of the unit vector toward q_i inside u_r (Ghedini's code: 0.1)", "-", ge=0
    )
    single_neighbor_vulnerable: bool = _field(
        True, "Treat a robot with exactly one neighbour as vulnerable (Ghedini's code)"
    )
    robustness_every_steps: int = _field(
        1,
        "Evaluate u_r every n-th step and hold it in between (its 2-hop inputs arrive a "
        "neighbour-list chunk per step, so they change slowly)",
        "steps",
        ge=1,
    )
    dead_zone: float = _field(
        0.0,
        "u_c is off while |λ̂2 − ε| is below this (Ghedini's published law: 0.01)",
        "-",
        ge=0,
    )
    cap_above_epsilon: bool = _field(
        True,
        "Cap csch²(λ̂2 − ε) at below_epsilon_gain just above ε (false: Ghedini's uncapped "
        "csch² above ε)",
    )
    link_guard: Literal["invalid", "always", "off"] = _field(
        "invalid",
        "Robots whose λ2 estimate is not valid may not move away from a neighbour farther "
        "than guard_fraction·comm_range_m ('always': every robot; 'off': never)",
    )
    guard_fraction: float = _field(
        0.8, "Link-guard radius as a fraction of comm_range_m", "-", gt=0, le=1
    )
    collision_gain: float = _field(
        0.0,
        "Ghedini's collision avoidance gain (their value: 1): repulsion "
        "(R³ − d³)(p_i − p_j)/d from neighbours and obstacles closer than collision_radius_m; "
        "0 = off",
        "1/(m²·s)",
        ge=0,
        le=1e6,
    )
    collision_radius_m: float = _field(
        2.0, "Collision-avoidance radius R (Ghedini: 2 m)", "m", gt=0, le=1e3
    )
    obstacles: Literal["none", "ghedini"] = _field(
        "none",
        "Static obstacle points for collision avoidance: none, or the obstacles stored with "
        "robots.ghedini_network (100 points in x ∈ [55, 500], y ∈ [1, 50] m)",
    )
    flood_budget_fraction: float = _field(
        0.6,
        "With ψ > 0: share of a packet's free bytes (after the estimate) given to flood "
        "records; the 2-hop chunk gets the rest",
        "-",
        gt=0,
        lt=1,
    )

    @field_validator("threshold", mode="before")
    @classmethod
    def _valid_threshold(cls, value: Any) -> Any:
        if value == "stochastic":
            return value
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
            raise ValueError("must be 'stochastic' or a number in [0, 1]")
        return float(value)

    @model_validator(mode="after")
    def _lj_exponents(self) -> LawConfig:
        if self.a <= self.b:
            raise ValueError(f"a = {_show(self.a)}: must be > b = {_show(self.b)}")
        return self


# ------------------------------------------------------------------------ estimator


class PowerIterationConfig(_Section):
    """Power iteration with periodic, flooded mean correction (SPEC §4.1).

    Defaults are :data:`swarmlink.estimation.MOVING_SWARM_PARAMS` (one source of truth:
    short periods for moving robots, measured in ``benchmarks/closed_loop.py``; the
    static-graph defaults of ``benchmarks/ESTIMATORS.md`` are T = 50, W = 25).
    """

    mean_correction_period: int = _field(
        _PI_DEFAULTS.correction_period_steps, "Steps between mean corrections T_mc", "steps", ge=1
    )
    flood_wait_steps: int = _field(
        _PI_DEFAULTS.flood_wait_steps,
        "Steps a robot collects flooded values after an epoch starts before it subtracts "
        "the mean (≥ the graph diameter in hops, a few times it under loss; ≤ "
        "mean_correction_period)",
        "steps",
        ge=0,
    )
    resend_per_step: int = _field(
        _PI_DEFAULTS.resend_per_step,
        "Flood-table records each robot re-sends per step, round-robin, on top of its own "
        "record and one relay of each new one (0 = the pure field flood)",
        "records",
        ge=0,
    )
    gamma: float | Literal["auto"] = _field(
        "auto",
        "Step scale γ ≥ λN of x ← (I − L/γ)x; 'auto' = 2 × the largest weighted degree "
        "learned through the flood",
        "-",
        allowed="'auto' or a number > 0",
    )
    readout: Literal["local", "rayleigh"] = _field(
        str(_PI_DEFAULTS.readout.value),
        "λ̂2 read-out: (Lx)_i/x_i from 1-hop values, or the Rayleigh quotient over the "
        "flooded table",
    )

    @field_validator("gamma", mode="before")
    @classmethod
    def _valid_gamma(cls, value: Any) -> Any:
        if value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise ValueError("must be 'auto' or a number > 0")
        return float(value)

    @model_validator(mode="after")
    def _wait_fits(self) -> PowerIterationConfig:
        if self.flood_wait_steps > self.mean_correction_period:
            raise ValueError(
                f"flood_wait_steps = {self.flood_wait_steps}: must be ≤ "
                f"mean_correction_period = {self.mean_correction_period}"
            )
        return self


class PIConsensusConfig(_Section):
    """PI-consensus estimator of Yang et al. 2010 (SPEC §4.2), on the Laplacian divided by
    a learned degree bound. Defaults are :class:`swarmlink.estimation.PIConsensusParams`'
    (stable on any graph; slow: see ``benchmarks/ESTIMATORS.md``). The swarm size N of
    the Fiedler read-out is learned on board (extrema propagation), never taken from
    ``robots.count``."""

    k1: float = _field(_PC_DEFAULTS.k1, "Gain k1 on the mean estimate y1 (k1 > k3)", "1/s", gt=0)
    k2: float = _field(_PC_DEFAULTS.k2, "Gain k2 on the Laplacian term", "1/s", gt=0)
    k3: float = _field(
        _PC_DEFAULTS.k3, "Gain k3 on the norm estimate y2 (k3 > k2·λ2 of L/D)", "1/s", gt=0
    )
    gamma: float = _field(_PC_DEFAULTS.gamma, "Consensus input gain γ", "1/s", gt=0)
    kp: float = _field(_PC_DEFAULTS.kp, "Proportional consensus gain K_P", "1/s", gt=0)
    ki: float = _field(_PC_DEFAULTS.ki, "Integral consensus gain K_I", "1/s", gt=0)
    step_h: float = _field(_PC_DEFAULTS.h, "Euler integration step h", "s", gt=0)


class OracleConfig(_Section):
    """Central eigendecomposition, for baselines and tests (SPEC §4.3)."""

    graph: Literal["true", "believed"] = _field(
        "true",
        "Graph the oracle decomposes: ground truth (the disk graph of the true positions at "
        "law.comm_range_m), or what the robots believe (their neighbour tables)",
    )

    @field_validator("graph", mode="before")
    @classmethod
    def _graph_from_bool(cls, value: Any) -> Any:
        # `--set estimator.oracle.graph=true` parses as a TOML boolean.
        if value is True:
            return "true"
        if value is False:
            return "believed"
        return value


class FloodedStateConfig(_Section):
    """Flooded positions decomposed on board (SPEC §4.3). Defaults are
    :class:`swarmlink.estimation.FloodedStateParams`'."""

    record_max_age_steps: int = _field(
        _FS_DEFAULTS.record_max_age_steps,
        "A position record older than this is forgotten (its robot leaves the believed graph)",
        "steps",
        ge=1,
        le=30000,
    )
    settle_steps: int = _field(
        _FS_DEFAULTS.settle_steps,
        "Steps the set of robots a robot holds must stay unchanged before its estimate is valid",
        "steps",
        ge=0,
    )
    cluster_rel_tol: float = _field(
        _FS_DEFAULTS.cluster_rel_tol,
        "Eigenvalues within this fraction of λ2 are one cluster (u_c follows their mean)",
        "-",
        ge=0,
        lt=1,
    )


class EstimatorConfig(_Section):
    """Which λ2 estimator runs on the robots and how it treats missing values."""

    kind: Literal["flooded_state", "power_iteration", "pi_consensus", "oracle", "none"] = _field(
        "pi_consensus",
        "λ2 estimator; 'none' = no estimator (scripted mode only: traffic emulation)",
    )
    encoding: Literal["compact", "buzz"] = _field(
        "compact",
        "Wire format of estimator values, flood records and 2-hop chunks: binary rows in "
        "one Buzz string (float32, 16-bit ids), or Buzz float tables (9 bytes a float)",
    )
    missing_policy: Literal["hold", "drop"] = _field(
        "hold",
        "Neighbour value that did not arrive this step: hold the last one (until "
        "max_age_steps), or drop that neighbour's term",
    )
    max_age_steps: int = _field(
        10, "Hold policy: a held value older than this is dropped", "steps", ge=0
    )
    power_iteration: PowerIterationConfig = Field(
        default_factory=PowerIterationConfig, description="Power-iteration parameters"
    )
    pi_consensus: PIConsensusConfig = Field(
        default_factory=PIConsensusConfig, description="PI-consensus parameters"
    )
    oracle: OracleConfig = Field(default_factory=OracleConfig, description="Oracle parameters")
    flooded_state: FloodedStateConfig = Field(
        default_factory=FloodedStateConfig, description="Flooded-state parameters"
    )


# ---------------------------------------------------------------------------- radio


class ChannelConfig(_Section):
    """Which packets arrive (per directed link, per packet)."""

    kind: Literal["ideal", "bernoulli", "log_distance", "gilbert_elliott"] = _field(
        "ideal",
        "Channel: ideal (all packets within range arrive), bernoulli (i.i.d. loss per link "
        "and packet), log_distance (link budget with shadowing), gilbert_elliott (bursty "
        "two-state loss)",
    )
    preset: Literal["xbee868", "xbeepro900hp"] | None = _field(
        None,
        "Radio preset: fills every log-distance and latency field not given explicitly "
        "from swarmlink.radio.channel (xbee868: the field's XBee SX 868)",
    )
    comm_range_m: float | None = _field(
        None,
        "Disk range of ideal, bernoulli and gilbert_elliott channels; unset = "
        "law.comm_range_m (log_distance ignores it: its range follows from the link budget)",
        "m",
        gt=0,
    )
    loss_prob: float = _field(
        0.0, "Bernoulli: loss probability per link and packet", "-", ge=0, le=1
    )
    tx_power_dbm: float = _field(0.0, "Log-distance: transmit power at the antenna port", "dBm")
    tx_antenna_gain_dbi: float = _field(0.0, "Log-distance: transmit antenna gain", "dBi")
    rx_antenna_gain_dbi: float = _field(0.0, "Log-distance: receive antenna gain", "dBi")
    sensitivity_dbm: float = _field(-95.0, "Log-distance: receiver sensitivity", "dBm")
    path_loss_exponent: float = _field(3.0, "Log-distance: path-loss exponent n", "-", gt=0)
    reference_loss_db: float = _field(
        40.05, "Log-distance: mean path loss at the reference distance", "dB", ge=0
    )
    reference_distance_m: float = _field(1.0, "Log-distance: reference distance d0", "m", gt=0)
    shadowing_sigma_db: float = _field(
        0.0, "Log-distance: std of log-normal shadowing per frame", "dB", ge=0
    )
    extra_loss_db: float = _field(
        0.0,
        "Log-distance: lumped system losses (cables, antenna pattern, body shadowing, "
        "interference margin)",
        "dB",
        ge=0,
    )
    max_range_m: float | None = _field(
        None, "Log-distance: hard cutoff beyond which nothing arrives; unset = none", "m", gt=0
    )
    bit_rate_bps: float = _field(250_000.0, "RF data rate (airtime = bits / rate)", "bit/s", gt=0)
    frame_overhead_s: float = _field(
        0.0,
        "Fixed airtime per frame besides the payload bits (preamble, MAC header, LBT)",
        "s",
        ge=0,
    )
    serial_baud: float | None = _field(
        None,
        "Host↔radio UART rate at each end (XbeeMav: 230400); unset = no serial delay",
        "bit/s",
        gt=0,
    )
    p_good_to_bad: float = _field(
        0.01, "Gilbert–Elliott: P(good → bad) per link and packet slot", "-", ge=0, le=1
    )
    p_bad_to_good: float = _field(
        0.1, "Gilbert–Elliott: P(bad → good) per link and packet slot", "-", ge=0, le=1
    )
    loss_good: float = _field(
        0.0, "Gilbert–Elliott: loss probability in the good state", "-", ge=0, le=1
    )
    loss_bad: float = _field(
        1.0, "Gilbert–Elliott: loss probability in the bad state", "-", ge=0, le=1
    )
    gilbert_elliott_base: Literal["disk", "log_distance"] = _field(
        "disk",
        "Gilbert–Elliott: the channel its burst losses act on — the ideal disk of "
        "comm_range_m, or the log-distance link of the fields above (distance loss and "
        "bursty per-link fading combined)",
    )

    @model_validator(mode="before")
    @classmethod
    def _fill_preset(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and data.get("preset") in CHANNEL_PRESET_NAMES:
            filled = channel_preset_fields(data["preset"])
            filled.update(data)
            return filled
        return data


def channel_preset_fields(name: str) -> dict[str, Any]:
    """The ``[radio.channel]`` fields a radio preset fills, read from swarmlink.radio.

    Raises ``ValueError`` for an unknown preset name.
    """
    from swarmlink.radio import channel as radio_channel

    if name not in CHANNEL_PRESET_NAMES:
        raise ValueError(
            f"unknown radio preset {name!r} (known: {', '.join(CHANNEL_PRESET_NAMES)})"
        )
    preset = getattr(radio_channel, name)()
    link, latency = preset.channel, preset.latency
    fields: dict[str, Any] = {
        "tx_power_dbm": link.tx_power_dbm,
        "tx_antenna_gain_dbi": link.tx_antenna_gain_dbi,
        "rx_antenna_gain_dbi": link.rx_antenna_gain_dbi,
        "sensitivity_dbm": link.sensitivity_dbm,
        "path_loss_exponent": link.path_loss_exponent,
        "reference_loss_db": link.reference_loss_db,
        "reference_distance_m": link.reference_distance_m,
        "shadowing_sigma_db": link.shadowing_sigma_db,
        "extra_loss_db": link.extra_loss_db,
        "bit_rate_bps": latency.rf_data_rate_bps,
        "frame_overhead_s": latency.frame_overhead_s,
    }
    if math.isfinite(link.max_range_m):
        fields["max_range_m"] = link.max_range_m
    if latency.serial_baud is not None:
        fields["serial_baud"] = latency.serial_baud
    return {k: float(v) for k, v in fields.items()}


class StackConfig(_Section):
    """The Buzz/ROSBuzz/XbeeMav packet stack (SPEC §8)."""

    payload_budget_bytes: int = _field(
        190, "Buzz payload cap MAX_MSG_SIZE per packet, header included", "bytes", ge=1
    )
    buffer_header_bytes: int = _field(4, "Header inside the Buzz payload", "bytes", ge=0)
    per_message_overhead_bytes: int = _field(
        2, "Added to each message's serialized size", "bytes", ge=0
    )
    frame_header_bytes: int = _field(
        32,
        "Frame fields besides the Buzz payload: send time, sender lat/lon/alt (4 doubles)",
        "bytes",
        ge=0,
    )
    max_frame_bytes: int = _field(
        250, "Largest frame XbeeMav sends (larger ones are not sent)", "bytes", ge=1
    )
    min_frame_interval_s: float = _field(
        0.1, "XbeeMav sleep after every frame (≤ 1/interval frames per second)", "s", ge=0
    )
    queue_limit: int = _field(
        0, "Messages the outgoing FIFO holds; 0 = unbounded (Buzz never drops)", "messages", ge=0
    )
    processing_delay_s: float = _field(
        0.0, "Delay between a frame's reception and its delivery to the script", "s", ge=0
    )

    @model_validator(mode="after")
    def _budget_fits(self) -> StackConfig:
        least = self.buffer_header_bytes + self.per_message_overhead_bytes
        if least >= self.payload_budget_bytes:
            raise ValueError(
                f"payload_budget_bytes = {self.payload_budget_bytes}: must exceed "
                f"buffer_header_bytes + per_message_overhead_bytes = {least}"
            )
        return self


class RadioConfig(_Section):
    """Channel (what arrives) and stack (what is sent, when)."""

    channel: ChannelConfig = Field(default_factory=ChannelConfig, description="Radio channel")
    stack: StackConfig = Field(default_factory=StackConfig, description="Packet stack")


# ------------------------------------------------------------------ neighbours, traffic


class NeighborsConfig(_Section):
    """The neighbour table built from received packet headers (SPEC §8)."""

    purge: Literal["periodic", "every_tick"] = _field(
        "periodic",
        "When entries are cleared: every purge_period_s (ROSBuzz; a silent robot stays a "
        "neighbour until then), or every tick from that tick's receptions (ARGoS)",
    )
    purge_period_s: float = _field(20.0, "Periodic purge: period", "s", gt=0)
    position_noise_m: float = _field(
        0.0, "Std of the GPS error in each sender's header position, per axis", "m", ge=0
    )


class TrafficConfig(_Section):
    """Field-study MessagePassing traffic emulation (SPEC §9), sent besides the estimator's."""

    alg: bool = _field(False, "Max-flood of '<id>floatcounter' (stands in for the mean correction)")
    rob: bool = _field(False, "Broadcast of '<id>secondhop' neighbour lists (2-hop info for u_r)")
    lej: bool = _field(False, "Log the neighbour table each step (u_LJ needs no messages)")
    tel: bool = _field(False, "Log id, counter and position each step")
    stigmergy_every_steps: int = _field(
        5, "A virtual-stigmergy write every this many steps; 0 = none", "steps", ge=0
    )
    stigmergy_bytes: int = _field(20, "Size of one stigmergy message (estimate)", "bytes", ge=0)
    membership_every_steps: int = _field(
        10, "A swarm-membership message every this many steps; 0 = none", "steps", ge=0
    )
    membership_bytes: int = _field(8, "Size of one membership message (estimate)", "bytes", ge=0)
    start_skew_s: float = _field(
        0.0,
        "Each robot's counters start when it enters the experiment state, at a uniform "
        "random time in [0, start_skew_s] (not synchronised, SPEC §9)",
        "s",
        ge=0,
    )


# ------------------------------------------------------------------------- failures


class FailuresConfig(_Section):
    """Robot failures: a failed robot stops moving and sending for good (SPEC §11)."""

    kind: Literal["none", "exponential", "scheduled", "targeted"] = _field(
        "none",
        "none; exponential (i.i.d. times); scheduled (the schedule list); targeted (the "
        "targeted_count most between-central robots fail at targeted_time_s)",
    )
    mean_time_s: float | None = _field(
        None, "Exponential: mean time to failure (give this or target_fraction)", "s", gt=0
    )
    target_fraction: float | None = _field(
        None,
        "Exponential: expected fraction failed by the end of the run; mean = −T/ln(1 − f)",
        "-",
        gt=0,
        lt=1,
    )
    schedule: tuple[tuple[int, float], ...] = _field(
        (), "Scheduled: [robot_index, time_s] pairs", "-, s"
    )
    targeted_count: int = _field(1, "Targeted: how many robots fail", "robots", ge=0)
    targeted_time_s: float = _field(0.0, "Targeted: when they fail", "s", ge=0)

    @field_validator("schedule")
    @classmethod
    def _valid_schedule(cls, value: tuple[tuple[int, float], ...]) -> tuple[tuple[int, float], ...]:
        seen: set[int] = set()
        for k, (index, time_s) in enumerate(value):
            if index < 0 or not (time_s >= 0 and math.isfinite(time_s)):
                raise ValueError(
                    f"entry {k} = [{index}, {time_s:g}]: needs robot_index ≥ 0 and a finite "
                    "time_s ≥ 0"
                )
            if index in seen:
                raise ValueError(f"entry {k}: robot {index} is scheduled twice")
            seen.add(index)
        return value

    @model_validator(mode="after")
    def _exponential_rate(self) -> FailuresConfig:
        if self.kind == "exponential":
            if (self.mean_time_s is None) == (self.target_fraction is None):
                raise ValueError(
                    "mean_time_s: kind = 'exponential' needs exactly one of mean_time_s "
                    "and target_fraction"
                )
        if self.kind == "scheduled" and not self.schedule:
            raise ValueError("schedule: kind = 'scheduled' needs at least one [index, time_s]")
        return self


# ----------------------------------------------------------------------- trajectory


class GoalsConfig(_Section):
    """Per-robot goals, a task that pulls the swarm apart (issue 7: the law must hold it).

    ``dispersal``: robot i's goal lies ``spread_m`` from the initial centroid, in the
    direction of its initial position (a ring when robots start around the centre):
    goals spread beyond the communication range, so without u_c the swarm splits.
    """

    kind: Literal["none", "dispersal", "explicit"] = _field(
        "none", "Goals: none, radial dispersal from the start centroid, or the explicit list"
    )
    speed_mps: float = _field(
        0.5, "Speed of the goal term far from the goal (added before saturation)", "m/s", ge=0
    )
    spread_m: float = _field(
        60.0, "Dispersal: distance of every goal from the initial centroid", "m", gt=0, le=1e6
    )
    slowdown_m: float = _field(
        2.0, "The goal term shrinks linearly to 0 inside this distance of the goal", "m", gt=0
    )
    positions: tuple[tuple[float, ...], ...] | None = _field(
        None, "Explicit goals: one [x, y(, z)] per robot", "m"
    )

    @model_validator(mode="after")
    def _explicit(self) -> GoalsConfig:
        if (self.kind == "explicit") != (self.positions is not None):
            raise ValueError("positions: given exactly when kind = 'explicit'")
        if self.positions is not None:
            for k, row in enumerate(self.positions):
                if not all(math.isfinite(c) for c in row):
                    raise ValueError(f"positions[{k}] = {_show(list(row))}: must be finite")
        return self


class TrajectoryConfig(_Section):
    """Scripted motion (mode = 'scripted'); ignored in law mode."""

    kind: Literal["field-study", "waypoints", "static"] = _field(
        "static",
        "field-study (synthetic manual flight in the Lanzarote geofence, swarmlink.sim."
        "trajectories), waypoints (the keyframes below), static (robots stay at their "
        "initial positions)",
    )
    seed: int | None = _field(
        None,
        "Seed of the field-study choreography; unset = derived from the scenario seed",
        "-",
        ge=0,
    )
    max_speed_mps: float = _field(3.0, "Field-study: peak ground speed", "m/s", gt=0)
    min_distance_m: float = _field(
        10.0, "Field-study: horizontal spacing of regrouped robots", "m", gt=0
    )
    geofence_margin_m: float = _field(
        10.0, "Field-study: how far inside the geofence every robot stays", "m", ge=0
    )
    altitude_step_m: float = _field(
        3.0, "Field-study: robot k flies at robots.altitude_m + k × this", "m", ge=0
    )
    hover_s: float = _field(15.0, "Field-study: mean hover time at each formation", "s", ge=0)
    wobble_m: float = _field(
        1.0, "Field-study: amplitude of the smooth manual-flight drift per axis", "m", ge=0
    )
    keyframe_times_s: tuple[float, ...] = _field(
        (), "Waypoints: strictly increasing keyframe times (positions hold outside)", "s"
    )
    keyframes_m: tuple[tuple[tuple[float, ...], ...], ...] = _field(
        (),
        "Waypoints: per keyframe, one [x, y(, z)] per robot (east, north, up)",
        "m",
    )
    interpolation: Literal["linear", "min_jerk", "pchip"] = _field(
        "min_jerk",
        "Waypoints: between keyframes move linearly, with a minimum-jerk profile (stops at "
        "each keyframe), or along a shape-preserving cubic (PCHIP) through them",
    )

    @model_validator(mode="after")
    def _keyframes(self) -> TrajectoryConfig:
        times = self.keyframe_times_s
        if any(not math.isfinite(t) for t in times):
            raise ValueError("keyframe_times_s: must be finite")
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"keyframe_times_s = {_show(list(times))}: must strictly increase")
        if len(self.keyframes_m) != len(times):
            raise ValueError(
                f"keyframes_m: has {len(self.keyframes_m)} keyframes but keyframe_times_s "
                f"has {len(times)} times"
            )
        if self.kind == "waypoints" and not times:
            raise ValueError("keyframe_times_s: kind = 'waypoints' needs at least one keyframe")
        return self


# -------------------------------------------------------------------------- logging


class LoggingConfig(_Section):
    """What a run writes."""

    field_logs: bool = _field(
        False, "Write the field-study CSVs <lat>-<lon>-{alg,rob,lej,tel}-<id>.csv (SPEC §9)"
    )
    rosbuzz_log: bool = _field(False, "Write ROSBuzz-style logger_<id>_<n>.log per robot")
    truth: bool = _field(True, "Record ground truth: positions, true graph, oracle λ2")
    every_n_steps: int = _field(1, "Record every n-th step", "steps", ge=1)
    stream_chunk_steps: int = _field(
        100, "Steps buffered in memory before a chunk is flushed to disk", "steps", ge=1
    )


# ------------------------------------------------------------------------- scenario


class Scenario(_Section):
    """A complete, validated scenario; every field has a default."""

    name: str = _field("custom", "Short name of the scenario")
    description: str = _field("", "One-line description")
    seed: int = _field(
        0, "Master seed; every random stream derives from it (see stream_rng)", "-", ge=0
    )
    duration_s: float = _field(60.0, "Simulated time", "s", gt=0)
    loop_rate_hz: float = _field(10.0, "Control-loop rate of every robot", "Hz", gt=0)
    mode: Literal["law", "scripted", "script"] = _field(
        "law",
        "law: robots move under the control law; scripted: along the trajectory; script: "
        "every robot runs the user script `script` (Buzz-like broadcast/listen API)",
    )
    script: str | None = _field(
        None,
        "User script for mode = 'script': 'path/to/file.py:ClassName' or 'module:ClassName'",
    )
    robots: RobotsConfig = Field(default_factory=RobotsConfig, description="Robots")
    law: LawConfig = Field(default_factory=LawConfig, description="Control law")
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig, description="λ2 estimator")
    radio: RadioConfig = Field(default_factory=RadioConfig, description="Radio")
    neighbors: NeighborsConfig = Field(default_factory=NeighborsConfig, description="Neighbours")
    traffic: TrafficConfig = Field(default_factory=TrafficConfig, description="Traffic emulation")
    failures: FailuresConfig = Field(default_factory=FailuresConfig, description="Failures")
    goals: GoalsConfig = Field(default_factory=GoalsConfig, description="Per-robot goals")
    trajectory: TrajectoryConfig = Field(
        default_factory=TrajectoryConfig, description="Scripted trajectory"
    )
    logging: LoggingConfig = Field(default_factory=LoggingConfig, description="Logging")

    @property
    def dt_s(self) -> float:
        """Nominal loop period 1/loop_rate_hz (s)."""
        return 1.0 / self.loop_rate_hz

    @property
    def n_steps(self) -> int:
        """Number of control steps, round(duration_s · loop_rate_hz)."""
        return round(self.duration_s * self.loop_rate_hz)

    @property
    def radio_range_m(self) -> float:
        """Disk range of the channel: radio.channel.comm_range_m, else law.comm_range_m (m)."""
        rng_m = self.radio.channel.comm_range_m
        return self.law.comm_range_m if rng_m is None else rng_m

    @property
    def robot_ids(self) -> NDArray[np.int64]:
        """(N,) the robots' ids (robots.ids, else 0..N−1)."""
        ids = self.robots.ids if self.robots.ids is not None else range(self.robots.count)
        return np.asarray(tuple(ids), dtype=np.int64)

    @model_validator(mode="after")
    def _cross_sections(self) -> Scenario:
        n = self.robots.count
        if self.n_steps < 1:
            raise ValueError(
                f"duration_s = {_show(self.duration_s)}: shorter than one loop period "
                f"(1/loop_rate_hz = {self.dt_s:g} s)"
            )
        fail = self.failures
        for k, (index, _) in enumerate(fail.schedule):
            if index >= n:
                raise ValueError(
                    f"failures.schedule[{k}]: robot index {index} out of range for "
                    f"robots.count = {n}"
                )
        if fail.kind == "targeted" and fail.targeted_count > n:
            raise ValueError(
                f"failures.targeted_count = {fail.targeted_count}: more than robots.count = {n}"
            )
        if self.mode == "law" and self.estimator.kind == "none":
            raise ValueError(
                "estimator.kind = 'none': only valid with mode = 'scripted' (law mode needs "
                "a λ2 estimator; 'oracle' for baselines)"
            )
        if (self.mode == "script") != (self.script is not None):
            raise ValueError(
                f"script = {_show(self.script)}: a script is given exactly when mode = 'script'"
            )
        if self.law.obstacles != "none" and self.robots.dimension != 2:
            raise ValueError("law.obstacles = 'ghedini': obstacle points are 2-D (dimension = 2)")
        goals = self.goals
        if goals.positions is not None:
            if len(goals.positions) != n:
                raise ValueError(
                    f"goals.positions: has {len(goals.positions)} entries but robots.count = {n}"
                )
            for k, row in enumerate(goals.positions):
                if len(row) != self.robots.dimension:
                    raise ValueError(
                        f"goals.positions[{k}]: must have {self.robots.dimension} coordinates"
                    )
        if goals.kind != "none" and self.mode != "law":
            raise ValueError(f"goals.kind = {goals.kind!r}: goals need mode = 'law'")
        traj = self.trajectory
        if traj.kind == "waypoints":
            dim = self.robots.dimension
            for k, frame in enumerate(traj.keyframes_m):
                if len(frame) != n:
                    raise ValueError(
                        f"trajectory.keyframes_m[{k}]: has {len(frame)} positions but "
                        f"robots.count = {n}"
                    )
                for j, row in enumerate(frame):
                    if len(row) != dim or not all(math.isfinite(c) for c in row):
                        raise ValueError(
                            f"trajectory.keyframes_m[{k}][{j}] = {_show(list(row))}: must be "
                            f"{dim} finite coordinates (robots.dimension = {dim})"
                        )
        if self.mode == "scripted" and traj.kind == "field-study" and n > FIELD_STUDY_MAX_ROBOTS:
            raise ValueError(
                f"robots.count = {n}: the field-study trajectory choreographs at most "
                f"{FIELD_STUDY_MAX_ROBOTS} robots"
            )
        return self


# ------------------------------------------------------------------- random streams


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """An independent, reproducible generator for one named purpose of one seed.

    ``SeedSequence(seed, spawn_key=(crc32(stream),))``: streams do not overlap, and
    adding a stream never shifts another. Names used here: ``"init"``,
    ``"trajectory"``, ``"failures"``; the engine may add its own (``"radio"``, …).
    """
    key = zlib.crc32(stream.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(key,)))


# ---------------------------------------------------------------- initial positions


def grid_shape(count: int) -> tuple[int, int]:
    """(columns, rows) of the near-square grid holding ``count`` robots, row by row."""
    cols = math.ceil(math.sqrt(count))
    return cols, math.ceil(count / cols)


def _uniform_layout(robots: RobotsConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    n = robots.count
    cols = [rng.uniform(0.0, side, size=n) for side in robots.arena_m]
    return np.stack(cols, axis=1)


def initial_positions(scenario: Scenario) -> NDArray[np.float64]:
    """(N, dimension) initial positions in local metres (x east, y north, z up).

    * ``uniform``: i.i.d. uniform in the arena (stream ``"init"`` of ``init_seed`` or
      the scenario seed); with ``require_connected``, redrawn until the disk graph at
      ``law.comm_range_m`` is connected.
    * ``grid``: row-major near-square grid (:func:`grid_shape`), centred in the arena.
    * ``ghedini``: ``swarmlink.datasets.ghedini_layout(ghedini_network)``.
    * ``explicit``: ``robots.positions``.

    In 3-D without an arena depth, z = ``robots.altitude_m``.
    """
    from swarmlink.datasets import ghedini_layout
    from swarmlink.graph import connected_components, range_edges

    robots = scenario.robots
    n, dim = robots.count, robots.dimension
    if robots.init == "uniform":
        seed = scenario.seed if robots.init_seed is None else robots.init_seed
        rng = stream_rng(seed, "init")
        pos = _uniform_layout(robots, rng)
        if robots.require_connected:
            for _ in range(1000):
                edges = range_edges(pos, scenario.law.comm_range_m)
                if n == 1 or connected_components(edges)[0] == 1:
                    break
                pos = _uniform_layout(robots, rng)
            else:
                raise ScenarioError(
                    f"robots.require_connected = true: no connected uniform layout of {n} "
                    f"robots in arena_m = {_show(list(robots.arena_m))} at law.comm_range_m = "
                    f"{scenario.law.comm_range_m:g} in 1000 draws (shrink the arena or raise R)"
                )
    elif robots.init == "grid":
        cols, rows = grid_shape(n)
        k = np.arange(n)
        x = (k % cols) * robots.spacing_m
        y = (k // cols) * robots.spacing_m
        x = x + (robots.arena_m[0] - (cols - 1) * robots.spacing_m) / 2.0
        y = y + (robots.arena_m[1] - (rows - 1) * robots.spacing_m) / 2.0
        pos = np.stack([x, y], axis=1)
        if len(robots.arena_m) == 3:
            pos = np.column_stack([pos, np.full(n, robots.arena_m[2] / 2.0)])
    elif robots.init == "ghedini":
        pos = ghedini_layout(robots.ghedini_network)
    else:
        pos = np.asarray(robots.positions, dtype=np.float64)
    if dim == 3 and pos.shape[1] == 2:
        pos = np.column_stack([pos, np.full(n, robots.altitude_m)])
    return np.ascontiguousarray(pos, dtype=np.float64)


# --------------------------------------------------------------- error formatting


def _show(value: Any) -> str:
    """A value as the user would write it in TOML, shortened to one line."""
    if isinstance(value, str) and re.fullmatch(r"[^'\x00-\x1f\x7f]*", value):
        return f"'{value}'"  # a TOML literal string, and how Python users read strings
    try:
        text = _toml_value(value)
    except TypeError:
        text = repr(value)
    text = text.replace("\n", " ")
    return text if len(text) <= 60 else text[:57] + "..."


def _unwrap_model(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        found = _unwrap_model(arg)
        if found is not None:
            return found
    return None


def _literal_values(annotation: Any) -> list[Any]:
    if get_origin(annotation) is Literal:
        return list(get_args(annotation))
    values: list[Any] = []
    for arg in get_args(annotation):
        values.extend(_literal_values(arg))
    return values


def _resolve_loc(loc: Sequence[Any]) -> tuple[str, Any, type[BaseModel] | None, bool]:
    """(dotted path, last FieldInfo, model owning the last component, ends at a section)."""
    path = ""
    model: type[BaseModel] | None = Scenario
    owner: type[BaseModel] | None = Scenario
    info = None
    at_section = True
    for comp in loc:
        if isinstance(comp, int):
            path += f"[{comp}]"
            continue
        if model is not None and comp in model.model_fields:
            info = model.model_fields[comp]
            path = f"{path}.{comp}" if path else comp
            owner = model
            model = _unwrap_model(info.annotation)
            at_section = model is not None
        elif model is not None:
            # An unknown key (extra_forbidden) names a field that does not exist.
            path = f"{path}.{comp}" if path else str(comp)
            owner, model, info, at_section = model, None, None, False
        # else: a union-member tag pydantic inserts in loc; not part of the user's path
    return path, info, owner, at_section


_RELATIVE = re.compile(r"^[A-Za-z_]\w*(\[\d+\])*(\.[A-Za-z_]\w*(\[\d+\])*)*( = |: )")


def _problem(err: Mapping[str, Any]) -> str:
    """One error of a pydantic ValidationError as ``path = value: what is allowed``."""
    kind = err["type"]
    ctx = err.get("ctx") or {}
    path, info, owner, at_section = _resolve_loc(err["loc"])
    if kind == "extra_forbidden":
        name = path.rsplit(".", 1)[-1]
        choices = list(owner.model_fields) if owner is not None else []
        close = difflib.get_close_matches(name, choices, n=1, cutoff=0.6)
        hint = f"did you mean {close[0]}?" if close else f"allowed: {', '.join(choices)}"
        return f"{path}: unknown field ({hint})"
    if kind in ("value_error", "assertion_error"):
        msg = str(ctx.get("error", err["msg"]))
        if at_section or not path:
            if not path:
                return msg
            return f"{path}.{msg}" if _RELATIVE.match(msg) else f"{path}: {msg}"
    elif kind == "literal_error":
        allowed = _literal_values(info.annotation) if info is not None else []
        msg = (
            "must be one of " + ", ".join(str(v) for v in allowed)
            if allowed
            else f"must be {ctx.get('expected', 'one of the allowed values')}"
        )
    else:
        msg = _MESSAGES.get(kind)
        if msg is None:
            msg = err["msg"][0].lower() + err["msg"][1:]
        else:
            msg = msg.format(**{k: _bound(v) for k, v in ctx.items()})
    return f"{path} = {_show(err.get('input'))}: {msg}"


def _bound(value: Any) -> Any:
    """Constraint values as written in the schema: ``0`` rather than pydantic's ``0.0``."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return int(value)
    return value


_MESSAGES = {
    "greater_than_equal": "must be ≥ {ge}",
    "greater_than": "must be > {gt}",
    "less_than_equal": "must be ≤ {le}",
    "less_than": "must be < {lt}",
    "int_type": "must be an integer",
    "int_parsing": "must be an integer",
    "int_from_float": "must be an integer",
    "float_type": "must be a number",
    "float_parsing": "must be a number",
    "finite_number": "must be finite",
    "bool_type": "must be true or false",
    "bool_parsing": "must be true or false",
    "string_type": "must be a string",
    "model_type": "must be a table",
    "model_attributes_type": "must be a table",
    "dict_type": "must be a table",
    "list_type": "must be an array",
    "tuple_type": "must be an array",
    "too_short": "must have at least {min_length} entries",
    "too_long": "must have at most {max_length} entries",
    "missing": "missing entry (array too short)",
}


def _errors_to_scenario_error(exc: ValidationError, source: str | None) -> ScenarioError:
    problems = [_problem(err) for err in exc.errors()]
    return ScenarioError("; ".join(problems), problems, source)


# --------------------------------------------------------------------- loading


def scenario_from_dict(data: Mapping[str, Any], source: str | None = None) -> Scenario:
    """Validate a nested mapping (parsed TOML) into a :class:`Scenario`.

    Raises:
        ScenarioError: one line, ``path = value: what is allowed`` (its ``source``
            attribute says where the data came from).
    """
    try:
        return Scenario.model_validate(dict(data))
    except ValidationError as exc:
        raise _errors_to_scenario_error(exc, source) from None


_KEY = re.compile(r"^[A-Za-z_][\w-]*(\.[A-Za-z_][\w-]*)*$")


def _parse_override(item: str) -> tuple[list[str], Any]:
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not _KEY.match(key):
        raise ScenarioError(
            f"--set {item!r}: expected key=value with a dotted key, e.g. robots.count=10"
        )
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.split("."), value


def _apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    for item in overrides:
        parts, value = _parse_override(item)
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                where = ".".join(parts[: depth + 1])
                raise ScenarioError(f"--set {item}: {where} is a value, not a table")
            node = child
        node[parts[-1]] = value
    return data


def preset_path(name: str) -> Path:
    """Path of a shipped preset's TOML file; ``ScenarioError`` if there is none."""
    base = resources.files("swarmlink.sim") / _PRESET_DIR
    candidate = base / f"{name}.toml"
    if not re.fullmatch(r"[A-Za-z0-9_-]+", name) or not candidate.is_file():
        names = ", ".join(n for n, _ in list_presets())
        raise ScenarioError(f"unknown preset {name!r} (presets: {names})")
    return Path(str(candidate))


def list_presets() -> list[tuple[str, str]]:
    """``(name, description)`` of every shipped preset, sorted by name."""
    base = resources.files("swarmlink.sim") / _PRESET_DIR
    found = []
    for entry in base.iterdir():
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            found.append((entry.name[: -len(".toml")], str(data.get("description", ""))))
    return sorted(found)


def _read_toml(path: Path, label: str) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{label}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: invalid TOML: {exc}") from None


def load_scenario(source: str | Path | None = None, overrides: Iterable[str] = ()) -> Scenario:
    """Read a scenario TOML file or preset, apply ``--set`` overrides, validate.

    Args:
        source: a path to a ``.toml`` file, a preset name (:func:`list_presets`), or
            None for the all-defaults scenario.
        overrides: ``"dotted.key=value"`` strings; the value is parsed as a TOML literal
            (``10000``, ``0.3``, ``true``, ``[1, 2]``, ``"x"``) and otherwise taken as a
            plain string (``radio.channel.kind=ideal``). Later ones win.

    Raises:
        ScenarioError: one line naming the field path, the bad value and what is allowed.
    """
    label = None
    data: dict[str, Any] = {}
    if source is not None:
        path = Path(source)
        if path.is_file():
            label = str(path)
            data = _read_toml(path, label)
        elif isinstance(source, str) and re.fullmatch(r"[A-Za-z0-9_-]+", source):
            try:
                preset = preset_path(source)
            except ScenarioError:
                names = ", ".join(n for n, _ in list_presets())
                raise ScenarioError(
                    f"unknown scenario {source!r}: no such file and no preset of that name "
                    f"(presets: {names})"
                ) from None
            label = f"preset {source}"
            data = _read_toml(preset, label)
        else:
            raise ScenarioError(f"{source}: no such scenario file")
    data = _apply_overrides(data, overrides)
    return scenario_from_dict(data, label)


def apply_overrides(scenario: Scenario, overrides: Iterable[str]) -> Scenario:
    """A new scenario: ``scenario`` with ``--set`` overrides applied, revalidated."""
    data = scenario.model_dump(exclude_none=True)
    return scenario_from_dict(_apply_overrides(data, overrides))


# ------------------------------------------------------------------- TOML writing


def _toml_string(text: str) -> str:
    out = ['"']
    for ch in text:
        code = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\r":
            out.append("\\r")
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as a TOML value")


def _emit_table(model: BaseModel, prefix: str, lines: list[str]) -> None:
    scalars: list[str] = []
    subtables: list[tuple[str, BaseModel]] = []
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            subtables.append((name, value))
        elif value is not None:  # TOML has no null: an unset optional is left out
            scalars.append(f"{name} = {_toml_value(value)}")
    if scalars:
        if prefix:
            lines.extend(["", f"[{prefix}]"])
        lines.extend(scalars)
    for name, sub in subtables:
        _emit_table(sub, f"{prefix}.{name}" if prefix else name, lines)


def scenario_to_toml(scenario: Scenario) -> str:
    """The fully resolved scenario as TOML; :func:`load_scenario` reads it back equal."""
    lines = ["# swarmlink scenario (resolved: every field written out)"]
    _emit_table(scenario, "", lines)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------- reference table


def _unit_and_meaning(description: str | None) -> tuple[str, str]:
    text = (description or "").strip()
    match = re.search(r"\s*\[([^\[\]]+)\]$", text)
    if match:
        return match.group(1), text[: match.start()]
    return "", text


def _allowed(info: Any) -> str:
    extra = info.json_schema_extra or {}
    if isinstance(extra, dict) and "allowed" in extra:
        return str(extra["allowed"])
    values = _literal_values(info.annotation)
    if values:
        return ", ".join(str(v) for v in values)
    bounds = []
    for meta in info.metadata:
        if isinstance(meta, annotated_types.Ge):
            bounds.append(f"≥ {meta.ge}")
        elif isinstance(meta, annotated_types.Gt):
            bounds.append(f"> {meta.gt}")
        elif isinstance(meta, annotated_types.Le):
            bounds.append(f"≤ {meta.le}")
        elif isinstance(meta, annotated_types.Lt):
            bounds.append(f"< {meta.lt}")
        elif isinstance(meta, annotated_types.MinLen | annotated_types.MaxLen):
            lo = next(
                (m.min_length for m in info.metadata if isinstance(m, annotated_types.MinLen)), None
            )
            hi = next(
                (m.max_length for m in info.metadata if isinstance(m, annotated_types.MaxLen)), None
            )
            text = (
                f"{lo} entries"
                if lo == hi
                else f"{lo or 0}–{hi if hi is not None else '∞'} entries"
            )
            if text not in bounds:
                bounds.append(text)
    kind = _type_name(info.annotation)
    return " ".join([kind, ", ".join(bounds)]).strip()


def _type_name(annotation: Any) -> str:
    origin = get_origin(annotation)
    if annotation is bool:
        return "bool"
    if annotation is int:
        return "int"
    if annotation is float:
        return "number"
    if annotation is str:
        return "string"
    if origin is tuple:
        return "array"
    if origin is Union or type(annotation).__name__ == "UnionType":
        names = [_type_name(a) for a in get_args(annotation) if a is not type(None)]
        return " or ".join(names)
    if origin is Annotated:
        return _type_name(get_args(annotation)[0])
    return ""


def _model_fields_flat(model: type[BaseModel], prefix: str = ""):
    """Yield (section path, field name, FieldInfo) for every leaf field, in order."""
    leaves = []
    subs = []
    for name, info in model.model_fields.items():
        sub = _unwrap_model(info.annotation)
        if sub is not None:
            subs.append((name, sub))
        else:
            leaves.append((prefix, name, info))
    yield from leaves
    for name, sub in subs:
        yield from _model_fields_flat(sub, f"{prefix}.{name}" if prefix else name)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def scenario_reference_markdown() -> str:
    """SCENARIOS.md: every field (path, default, unit, allowed values, meaning) + presets."""
    lines = [
        "# Scenario reference",
        "",
        "<!-- Generated by swarmlink.sim.scenario.scenario_reference_markdown(); do not edit.",
        "     Regenerate: python -c 'from swarmlink.sim.scenario import *; "
        "write_scenario_reference()' -->",
        "",
        "A scenario is a TOML file with the sections below (every field has a default).",
        "Load one with `load_scenario(path_or_preset, overrides)`; override any field with",
        "`--set section.field=value` (the value is read as a TOML literal, else a string).",
        "Units: `-` = dimensionless.",
        "",
        "## Presets",
        "",
        "| Preset | Description |",
        "|---|---|",
    ]
    lines += [f"| `{name}` | {_cell(desc)} |" for name, desc in list_presets()]
    section = None
    for prefix, name, info in _model_fields_flat(Scenario):
        if prefix != section:
            section = prefix
            title = prefix or "top level"
            lines += [
                "",
                f"## {title}",
                "",
                "| Field | Default | Unit | Allowed | Meaning |",
                "|---|---|---|---|---|",
            ]
        path = f"{prefix}.{name}" if prefix else name
        default = info.get_default(call_default_factory=True)
        shown = "unset" if default is None else _toml_value(default)
        unit, meaning = _unit_and_meaning(info.description)
        lines.append(
            f"| `{path}` | `{_cell(shown)}` | {_cell(unit)} | {_cell(_allowed(info))} "
            f"| {_cell(meaning)} |"
        )
    return "\n".join(lines) + "\n"


def reference_path() -> Path:
    """Where the committed ``SCENARIOS.md`` lives (next to this module)."""
    return Path(__file__).with_name("SCENARIOS.md")


def write_scenario_reference(path: str | Path | None = None) -> Path:
    """(Re)write ``SCENARIOS.md`` from the models; returns the path written."""
    target = reference_path() if path is None else Path(path)
    target.write_text(scenario_reference_markdown(), encoding="utf-8")
    return target
