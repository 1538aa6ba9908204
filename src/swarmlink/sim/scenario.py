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
import unicodedata
import zlib
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from swarmlink.errors import ScriptError, SwarmlinkError
from swarmlink.errors import one_line as _one_line
from swarmlink.estimation import MOVING_SWARM_PARAMS, FloodedStateParams, PIConsensusParams
from swarmlink.radio.codec import BUFFER_HEADER_BYTES, MESSAGE_LENGTH_BYTES, PACKET_HEADER_BYTES

__all__ = [
    "CHANNEL_PRESET_NAMES",
    "FIELD_STUDY_MAX_ROBOTS",
    "ChannelConfig",
    "EstimatorConfig",
    "FailuresConfig",
    "LawConfig",
    "LimitsConfig",
    "LoggingConfig",
    "NeighborsConfig",
    "OracleConfig",
    "PIConsensusConfig",
    "PowerIterationConfig",
    "RadioConfig",
    "RobotsConfig",
    "Scenario",
    "ScenarioError",
    "ScriptError",
    "StackConfig",
    "TrafficConfig",
    "TrajectoryConfig",
    "apply_overrides",
    "channel_preset_fields",
    "estimate_memory",
    "grid_shape",
    "initial_positions",
    "list_presets",
    "load_scenario",
    "max_frame_delay_s",
    "override_string",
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
        message = _one_line(message)
        super().__init__(message)
        #: Each problem found, one line each (the message joins them with "; ").
        self.problems: tuple[str, ...] = tuple(_one_line(p) for p in problems) or (message,)
        #: Where the scenario came from (a file path, "preset <name>"), if known.
        self.source = source


# Upper bounds shared by many fields, each with the reason an error message gives.
_MAX_ROBOTS = 1_000_000
_WHY_ROBOTS = "a million robots is beyond any swarm this simulator can hold"
_MAX_LENGTH_M = 1e5
_WHY_LENGTH = "100 km: farther than any swarm radio reaches"
_MAX_POSITION_M = 1e6
_WHY_POSITION = "positions are local metres around the geo origin, ±1000 km at most"
_MAX_GAIN = 1e6
_WHY_GAIN = "a gain above 10⁶ only saturates or destabilises the law"
_MAX_SPEED_MPS = 1e3
_WHY_SPEED = "1 km/s: faster than any robot flies"
_MAX_TIME_S = 1e6
_WHY_TIME = "10⁶ s ≈ 11.6 days: longer than any swarm mission"
_MAX_STEPS = 1_000_000_000
_WHY_STEPS = "10⁹ steps: duration_s ≤ 10⁶ s at loop_rate_hz ≤ 1000"
_MAX_SEED = 2**63 - 1
_WHY_SEED = "TOML integers are 64-bit"
_MAX_BYTES = 65_535
_WHY_BYTES = "lengths on the wire are 16-bit"
_MAX_HEADER_BYTES = 1024
_WHY_HEADER = "a header of more than 1 KiB is not a packet header"
_MAX_DELAY_S = 10.0
_WHY_DELAY = "a per-frame delay above 10 s is not a radio link"
_WHY_PROBABILITY = "a probability"
_MAX_ID = 2**31 - 1
_M_PER_DEG_LAT = 111_320.0
#: The law program keys 2-hop reports by (receiver, reported id, relay id) in 63 bits:
#: robots · id_span² < 2⁶³ holds for every swarm with ids below 2²⁰ (ids ≥ 65 536 go
#: on the wire as 32-bit ids, see LawParams.wide_ids).
_LAW_MAX_ID = 2**20 - 1


def _field(
    default: Any,
    meaning: str,
    unit: str | None = None,
    *,
    allowed: str | None = None,
    why: str | None = None,
    **constraints: Any,
) -> Any:
    """A pydantic Field whose description is ``meaning [unit]``.

    ``why``: the reason for the upper bound, appended to its error message and shown
    in SCENARIOS.md (``must be ≤ 1000 (a control loop faster than 1 kHz …)``).
    """
    extra = {}
    if allowed is not None:
        extra["allowed"] = allowed
    if why is not None:
        extra["why"] = why
    description = meaning if unit is None else f"{meaning} [{unit}]"
    return Field(default, description=description, json_schema_extra=extra or None, **constraints)


def _accepts_bool(annotation: Any) -> bool:
    if annotation is bool:
        return True
    return any(_accepts_bool(arg) for arg in get_args(annotation))


def _is_number_type(annotation: Any) -> bool:
    if annotation in (int, float):
        return True
    if get_origin(annotation) is Literal:
        return any(
            isinstance(v, int | float) and not isinstance(v, bool) for v in get_args(annotation)
        )
    return any(_is_number_type(arg) for arg in get_args(annotation))


def _no_negative_zero(value: Any) -> Any:
    """-0.0 → 0.0 (``ge=0`` lets −0.0 through, and numpy treats it as negative)."""
    if isinstance(value, float) and value == 0.0:
        return 0.0
    if isinstance(value, list | tuple):
        return type(value)(_no_negative_zero(v) for v in value)
    return value


def _holds_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, list | tuple):
        return any(_holds_bool(v) for v in value)
    return False


class _Section(BaseModel):
    # allow_inf_nan=False: every float, inside arrays too, must be finite.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: Any) -> Any:
        # pydantic's lax mode reads true as 1: `robots.count = true` would run 1 robot.
        field = cls.model_fields.get(info.field_name)
        if (
            field is not None
            and not _accepts_bool(field.annotation)
            and _is_number_type(field.annotation)
            and _holds_bool(value)
        ):
            raise ValueError("must be a number, not true/false")
        return _no_negative_zero(value)


# --------------------------------------------------------------------------- robots


class RobotsConfig(_Section):
    """The robots: how many, where they start, how fast, how their loops tick."""

    count: int = _field(20, "Number of robots N", "robots", ge=1, le=_MAX_ROBOTS, why=_WHY_ROBOTS)
    dimension: Literal[2, 3] = _field(2, "Space the robots move in: 2 (planar) or 3", "-")
    init: Literal["uniform", "grid", "ghedini", "explicit"] = _field(
        "uniform",
        "Initial layout: uniform random in the arena, a centred square grid, one of "
        "Ghedini's 20-robot layouts, or the explicit positions list",
    )
    init_seed: int | None = _field(
        None,
        "Seed of the uniform layout; unset = derived from the scenario seed",
        "-",
        ge=0,
        le=_MAX_SEED,
        why=_WHY_SEED,
    )
    require_connected: bool = _field(
        False,
        "Uniform init only: redraw (up to 1000 times) until the disk graph at "
        "law.comm_range_m is connected",
    )
    spacing_m: float = _field(
        5.0,
        "Grid init: distance between grid neighbours",
        "m",
        gt=0,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    ghedini_network: int = _field(
        1, "Ghedini init: which reference layout (1–4, 50 × 50 m, R = 16 m)", "-", ge=1, le=4
    )
    positions: tuple[tuple[float, ...], ...] | None = _field(
        None,
        "Explicit init: one [x, y(, z)] per robot (east, north, up)",
        "m",
        allowed="array of [x, y(, z)], each coordinate in [−1e6, 1e6] m",
    )
    arena_m: tuple[float, ...] = _field(
        (50.0, 50.0),
        "Arena extent [width (east), height (north)(, depth (up))]; uniform and grid "
        "layouts fill [0, width] × [0, height]",
        "m",
        allowed=f"array, 2–3 entries, each in (0, 1e5] ({_WHY_LENGTH})",
        min_length=2,
        max_length=3,
    )
    altitude_m: float = _field(
        10.0,
        "Flight altitude above the geo origin: the altitude in GPS-style positions in 2-D, "
        "the initial height in 3-D when arena_m has no depth",
        "m",
        ge=0,
        le=_MAX_LENGTH_M,
        why="100 km: the edge of space",
    )
    v_max_mps: float = _field(
        2.0,
        "Saturation of each robot's speed command ‖u_i‖",
        "m/s",
        gt=0,
        le=_MAX_SPEED_MPS,
        why=_WHY_SPEED,
    )
    geo_origin: tuple[float, ...] = _field(
        (29.067899, -13.662235),
        "[latitude, longitude] of the local origin (x east, y north) for GPS-style "
        "positions; default: centre of the Lanzarote field-study geofence",
        "deg",
        allowed="[latitude in [−89, 89], longitude in [−180, 180]]",
        min_length=2,
        max_length=2,
    )
    loop_phase: Literal["random", "aligned", "spread"] = _field(
        "aligned",
        "Control-loop phases: all robots tick together, each starts at a random offset "
        "within one period (the field robots were not synchronised), or robot i at i/N "
        "of the period (how `swarmlink fleet` runs its nodes on one host)",
    )
    period_jitter_s: float = _field(
        0.0,
        "Standard deviation of each loop period around 1/loop_rate_hz (best-effort OS "
        "scheduling; the engine clips each tick's offset to ±period/4)",
        "s",
        ge=0,
        le=1.0,
        why="a scheduler a second late is not a control loop",
    )
    ids: tuple[int, ...] | None = _field(
        None,
        "Explicit robot ids (what packets and logs carry), e.g. [24, 25, 26]; unset = 0..N−1",
        "-",
        allowed="array of increasing, unique integers in [0, 2³¹ − 1] (logs store int32)",
    )

    @field_validator("arena_m")
    @classmethod
    def _positive_arena(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if any(not (side > 0 and math.isfinite(side)) for side in value):
            raise ValueError("every arena side must be a finite number > 0")
        if any(side > _MAX_LENGTH_M for side in value):
            raise ValueError(f"every arena side must be ≤ 1e5 ({_WHY_LENGTH})")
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
        if any(i > _MAX_ID for i in value):
            raise ValueError(f"must all be ≤ {_MAX_ID} (logs store robot ids as int32)")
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
                if not all(abs(c) <= _MAX_POSITION_M for c in row):
                    raise ValueError(
                        f"positions[{k}] = {_show(list(row))}: every coordinate must lie in "
                        f"[−1e6, 1e6] ({_WHY_POSITION})"
                    )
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

    sigma: float = _field(
        2.0, "Connectivity gain σ (weight of u_c)", "-", ge=0, le=_MAX_GAIN, why=_WHY_GAIN
    )
    psi: float = _field(
        1.0, "Robustness gain ψ (weight of u_r)", "-", ge=0, le=_MAX_GAIN, why=_WHY_GAIN
    )
    zeta: float = _field(
        1.0, "Coverage gain ζ (weight of u_LJ)", "-", ge=0, le=_MAX_GAIN, why=_WHY_GAIN
    )
    comm_range_m: float = _field(
        16.0,
        "Range R of the weight model a_ij (a_ij = 0 beyond R)",
        "m",
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    edge_weight: float = _field(
        0.2,
        "Weight Δ at the range edge; sets the Gaussian width s² = R²/(2 ln(1/Δ))",
        "-",
        ge=1e-9,
        lt=1,
    )
    epsilon: float = _field(
        0.2,
        "Connectivity floor ε of V(λ2) = coth(λ2 − ε)",
        "-",
        ge=0,
        le=_MAX_ROBOTS,
        why="λ2 ≤ N ≤ 10⁶ for weights ≤ 1",
    )
    below_epsilon_gain: float = _field(
        100.0,
        "Used in place of csch²(λ̂2 − ε) when the estimate λ̂2 ≤ ε",
        "-",
        gt=0,
        le=_MAX_GAIN,
        why=_WHY_GAIN,
    )
    a: float = _field(
        4.0,
        "Lennard-Jones repulsive exponent a (a > b)",
        "-",
        gt=0,
        le=32,
        why="a steeper wall overflows the close-range force; classic LJ is 12",
    )
    b: float = _field(
        2.0,
        "Lennard-Jones attractive exponent b",
        "-",
        gt=0,
        le=32,
        why="b < a ≤ 32",
    )
    delta_m: float = _field(
        8.0,
        "Lennard-Jones target spacing δ (zero force at d = δ)",
        "m",
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    iota: float = _field(
        30.0, "Lennard-Jones magnitude ι", "m²/s", ge=0, le=_MAX_GAIN, why=_WHY_GAIN
    )
    beta: int = _field(
        1,
        "Robustness β: a 2-hop robot reached by ≤ β relays is vulnerable",
        "relays",
        ge=1,
        le=_MAX_ROBOTS,
        why="no robot has more relays than robots.count ≤ 10⁶",
    )
    threshold: float | Literal["stochastic"] = _field(
        "stochastic",
        "Robustness threshold r of ξ_r(ν) = [ν ≥ r]: a fixed value, or 'stochastic' = drawn "
        "from U(0, 1) at every step (Ghedini's reference code)",
        "-",
        allowed="'stochastic' or a number in [0, 1]",
    )
    robustness_gain: float = _field(
        1.0,
        "Scale of the unit vector toward q_i inside u_r (Ghedini's code: 0.1)",
        "-",
        ge=0,
        le=_MAX_GAIN,
        why=_WHY_GAIN,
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
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )
    dead_zone: float = _field(
        0.0,
        "u_c is off while |λ̂2 − ε| is below this (Ghedini's published law: 0.01)",
        "-",
        ge=0,
        le=_MAX_ROBOTS,
        why="λ2 ≤ N ≤ 10⁶ for weights ≤ 1",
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
        le=_MAX_GAIN,
        why=_WHY_GAIN,
    )
    collision_radius_m: float = _field(
        2.0,
        "Collision-avoidance radius R (Ghedini: 2 m)",
        "m",
        gt=0,
        le=1e3,
        why="a collision radius of kilometres is no collision avoidance",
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
        _PI_DEFAULTS.correction_period_steps,
        "Steps between mean corrections T_mc",
        "steps",
        ge=2,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )
    flood_wait_steps: int = _field(
        _PI_DEFAULTS.flood_wait_steps,
        "Steps a robot collects flooded values after an epoch starts before it subtracts "
        "the mean (≥ the graph diameter in hops, a few times it under loss; < "
        "mean_correction_period)",
        "steps",
        ge=1,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )
    resend_per_step: int = _field(
        _PI_DEFAULTS.resend_per_step,
        "Flood-table records each robot re-sends per step, round-robin, on top of its own "
        "record and one relay of each new one (0 = the pure field flood)",
        "records",
        ge=0,
        le=4096,
        why="a packet of ≤ 65535 bytes carries fewer records",
    )
    gamma: float | Literal["auto"] = _field(
        "auto",
        "Step scale γ ≥ λN of x ← (I − L/γ)x; 'auto' = 2 × the largest weighted degree "
        "learned through the flood (a fixed γ below λN diverges)",
        "-",
        allowed="'auto' or a number in (0, 1e7] (λN ≤ 2 × the largest degree ≤ 2·10⁶)",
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
        if not value <= 1e7:
            raise ValueError("must be 'auto' or a number ≤ 1e7 (λN ≤ 2 × the largest degree)")
        return float(value)

    @model_validator(mode="after")
    def _wait_fits(self) -> PowerIterationConfig:
        if self.flood_wait_steps >= self.mean_correction_period:
            raise ValueError(
                f"flood_wait_steps = {self.flood_wait_steps}: must be < "
                f"mean_correction_period = {self.mean_correction_period} (the mean is "
                "subtracted within the epoch)"
            )
        return self


def _pi_gain(default: float, meaning: str) -> Any:
    return _field(
        default,
        meaning,
        "1/s",
        ge=1e-6,
        le=_MAX_GAIN,
        why="a gain above 10⁶ /s needs Euler steps of microseconds",
    )


class PIConsensusConfig(_Section):
    """PI-consensus estimator of Yang et al. 2010 (SPEC §4.2), on the Laplacian divided by
    a learned degree bound. Defaults are :class:`swarmlink.estimation.PIConsensusParams`'
    (stable on any graph; slow: see ``benchmarks/ESTIMATORS.md``). The swarm size N of
    the Fiedler read-out is learned on board (extrema propagation), never taken from
    ``robots.count``."""

    k1: float = _pi_gain(_PC_DEFAULTS.k1, "Gain k1 on the mean estimate y1 (k1 > k3)")
    k2: float = _pi_gain(_PC_DEFAULTS.k2, "Gain k2 on the Laplacian term")
    k3: float = _pi_gain(_PC_DEFAULTS.k3, "Gain k3 on the norm estimate y2 (k3 > k2·λ2 of L/D)")
    gamma: float = _pi_gain(_PC_DEFAULTS.gamma, "Consensus input gain γ")
    kp: float = _pi_gain(_PC_DEFAULTS.kp, "Proportional consensus gain K_P")
    ki: float = _pi_gain(_PC_DEFAULTS.ki, "Integral consensus gain K_I")
    step_h: float = _field(
        _PC_DEFAULTS.h,
        "Euler integration step h (per loop step; the gains times h must keep the Euler "
        "steps stable, checked at load)",
        "s",
        ge=1e-9,
        le=1.0,
        why="the Euler step of a 1/s-scale filter",
    )

    @model_validator(mode="after")
    def _euler_stable(self) -> PIConsensusConfig:
        # The estimator integrates with forward Euler on s·L, spectrum μ ∈ [0, 2] (L/D).
        # A step that is not stable makes the estimates grow without bound to inf/NaN.
        h, g, kp, ki = self.step_h, self.gamma, self.kp, self.ki
        if h * (g + 2.0 * kp) >= 2.0:
            raise ValueError(
                f"step_h = {_show(h)}: h·(γ + 2·K_P) = {h * (g + 2.0 * kp):.4g} must be < 2 "
                "(else the forward-Euler PI filter diverges)"
            )
        if 4.0 * h * ki * ki >= g + 2.0 * kp:
            raise ValueError(
                f"ki = {_show(ki)}: 4·h·K_I² = {4.0 * h * ki * ki:.4g} must be < γ + 2·K_P = "
                f"{g + 2.0 * kp:.4g} (Euler stability of the PI filter at μ = 2)"
            )
        fastest = max(self.k1 + self.k3, 2.0 * self.k2 + self.k3)
        if h * fastest >= 2.0:
            raise ValueError(
                f"step_h = {_show(h)}: h·max(k1 + k3, 2·k2 + k3) = {h * fastest:.4g} must be "
                "< 2 (else the forward-Euler x update diverges)"
            )
        return self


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
        why="record stamps travel mod 2¹⁶ and must stay < 32768 steps behind",
    )
    settle_steps: int = _field(
        _FS_DEFAULTS.settle_steps,
        "Steps the set of robots a robot holds must stay unchanged before its estimate is valid",
        "steps",
        ge=0,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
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
        10,
        "Hold policy: a held value older than this is dropped",
        "steps",
        ge=0,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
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
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    loss_prob: float = _field(
        0.0,
        "Bernoulli: loss probability per link and packet",
        "-",
        ge=0,
        le=1,
        why=_WHY_PROBABILITY,
    )
    tx_power_dbm: float = _field(
        0.0,
        "Log-distance: transmit power at the antenna port",
        "dBm",
        ge=-50,
        le=60,
        why="1 kW; swarm radios transmit ≤ 1 W (30 dBm)",
    )
    tx_antenna_gain_dbi: float = _field(
        0.0,
        "Log-distance: transmit antenna gain",
        "dBi",
        ge=-50,
        le=60,
        why="a 60 dBi antenna is a radio-telescope dish",
    )
    rx_antenna_gain_dbi: float = _field(
        0.0,
        "Log-distance: receive antenna gain",
        "dBi",
        ge=-50,
        le=60,
        why="a 60 dBi antenna is a radio-telescope dish",
    )
    sensitivity_dbm: float = _field(
        -95.0,
        "Log-distance: receiver sensitivity",
        "dBm",
        ge=-174,
        le=30,
        why="−174 dBm/Hz is the thermal noise floor; above 30 dBm nothing is received",
    )
    path_loss_exponent: float = _field(
        3.0,
        "Log-distance: path-loss exponent n",
        "-",
        ge=1,
        le=10,
        why="free space is 2, cluttered indoor links ≈ 6",
    )
    reference_loss_db: float = _field(
        40.05,
        "Log-distance: mean path loss at the reference distance",
        "dB",
        ge=0,
        le=200,
        why="200 dB is beyond any link budget",
    )
    reference_distance_m: float = _field(
        1.0,
        "Log-distance: reference distance d0",
        "m",
        ge=1e-3,
        le=1e3,
        why="d0 is a near-field reference distance, ≤ 1 km",
    )
    shadowing_sigma_db: float = _field(
        0.0,
        "Log-distance: std of log-normal shadowing per frame",
        "dB",
        ge=0,
        le=30,
        why="measured shadowing is 2–12 dB",
    )
    extra_loss_db: float = _field(
        0.0,
        "Log-distance: lumped system losses (cables, antenna pattern, body shadowing, "
        "interference margin)",
        "dB",
        ge=0,
        le=200,
        why="200 dB is beyond any link budget",
    )
    max_range_m: float | None = _field(
        None,
        "Log-distance: hard cutoff beyond which nothing arrives; unset = none",
        "m",
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    bit_rate_bps: float = _field(
        250_000.0,
        "RF data rate (airtime = bits / rate)",
        "bit/s",
        ge=1e3,
        le=1e10,
        why="10 Gbit/s; slower than 1 kbit/s a frame is in the air for seconds",
    )
    frame_overhead_s: float = _field(
        0.0,
        "Fixed airtime per frame besides the payload bits (preamble, MAC header, LBT)",
        "s",
        ge=0,
        le=1.0,
        why="a second of preamble is not a radio frame",
    )
    serial_baud: float | None = _field(
        None,
        "Host↔radio UART rate at each end (XbeeMav: 230400); unset = no serial delay",
        "bit/s",
        ge=1200,
        le=1e8,
        why="UARTs run at 1200 baud to 100 Mbaud",
    )
    p_good_to_bad: float = _field(
        0.01,
        "Gilbert–Elliott: P(good → bad) per link and packet slot",
        "-",
        ge=0,
        le=1,
        why=_WHY_PROBABILITY,
    )
    p_bad_to_good: float = _field(
        0.1,
        "Gilbert–Elliott: P(bad → good) per link and packet slot",
        "-",
        ge=0,
        le=1,
        why=_WHY_PROBABILITY,
    )
    loss_good: float = _field(
        0.0,
        "Gilbert–Elliott: loss probability in the good state",
        "-",
        ge=0,
        le=1,
        why=_WHY_PROBABILITY,
    )
    loss_bad: float = _field(
        1.0,
        "Gilbert–Elliott: loss probability in the bad state",
        "-",
        ge=0,
        le=1,
        why=_WHY_PROBABILITY,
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
    """The Buzz/ROSBuzz/XbeeMav packet stack (SPEC §8).

    The byte counts below are what the simulated stack charges (queue, packing, frame
    size, airtime); the defaults are the codec's (:mod:`swarmlink.radio.codec`).
    """

    payload_budget_bytes: int = _field(
        190,
        "Buzz payload cap MAX_MSG_SIZE per packet, header included",
        "bytes",
        ge=1,
        le=_MAX_BYTES,
        why="the Buzz buffer length is a 16-bit field",
    )
    buffer_header_bytes: int = _field(
        BUFFER_HEADER_BYTES,
        "Header inside the Buzz payload (buffer length + message count)",
        "bytes",
        ge=0,
        le=_MAX_HEADER_BYTES,
        why=_WHY_HEADER,
    )
    per_message_overhead_bytes: int = _field(
        MESSAGE_LENGTH_BYTES,
        "Added to each message's serialized size (its length prefix)",
        "bytes",
        ge=0,
        le=_MAX_HEADER_BYTES,
        why=_WHY_HEADER,
    )
    frame_header_bytes: int = _field(
        PACKET_HEADER_BYTES,
        "Frame fields besides the Buzz payload: sender id, packet number, CRC-32, send "
        "time, sender lat/lon/alt (the codec's packet header)",
        "bytes",
        ge=0,
        le=_MAX_HEADER_BYTES,
        why=_WHY_HEADER,
    )
    max_frame_bytes: int = _field(
        250,
        "Largest frame XbeeMav sends (larger ones are not sent: the usable payload is "
        "clamped to max_frame_bytes − 1 − frame_header_bytes)",
        "bytes",
        ge=2,
        le=_MAX_BYTES,
        why=_WHY_BYTES,
    )
    min_frame_interval_s: float = _field(
        0.1,
        "XbeeMav sleep after every frame (≤ 1/interval frames per second)",
        "s",
        ge=0,
        le=_MAX_DELAY_S,
        why="a radio idle 10 s after each frame is not a swarm link",
    )
    queue_limit: int = _field(
        0,
        "Messages the outgoing FIFO holds; 0 = unbounded (Buzz never drops)",
        "messages",
        ge=0,
        le=_MAX_ROBOTS,
        why="10⁶ queued messages per robot is a memory leak, not a queue",
    )
    processing_delay_s: float = _field(
        0.0,
        "Delay between a frame's reception and its delivery to the script",
        "s",
        ge=0,
        le=_MAX_DELAY_S,
        why=_WHY_DELAY,
    )

    @model_validator(mode="after")
    def _budget_fits(self) -> StackConfig:
        least = self.buffer_header_bytes + self.per_message_overhead_bytes
        if least >= self.payload_budget_bytes:
            raise ValueError(
                f"payload_budget_bytes = {self.payload_budget_bytes}: must exceed "
                f"buffer_header_bytes + per_message_overhead_bytes = {least}"
            )
        room = self.max_frame_bytes - 1 - self.frame_header_bytes
        if room <= least:
            raise ValueError(
                f"max_frame_bytes = {self.max_frame_bytes}: leaves {max(room, 0)} bytes after "
                f"the 1-byte margin and frame_header_bytes = {self.frame_header_bytes}, not "
                f"enough for buffer_header_bytes + per_message_overhead_bytes + 1 = {least + 1}"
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
    purge_period_s: float = _field(
        20.0, "Periodic purge: period", "s", gt=0, le=_MAX_TIME_S, why=_WHY_TIME
    )
    position_noise_m: float = _field(
        0.0,
        "Std of the GPS error in each sender's header position, per axis",
        "m",
        ge=0,
        le=1e3,
        why="a GPS error of kilometres is no position",
    )


class TrafficConfig(_Section):
    """Field-study MessagePassing traffic emulation (SPEC §9), sent besides the estimator's."""

    alg: bool = _field(False, "Max-flood of '<id>floatcounter' (stands in for the mean correction)")
    rob: bool = _field(False, "Broadcast of '<id>secondhop' neighbour lists (2-hop info for u_r)")
    lej: bool = _field(False, "Log the neighbour table each step (u_LJ needs no messages)")
    tel: bool = _field(False, "Log id, counter and position each step")
    stigmergy_every_steps: int = _field(
        5,
        "A virtual-stigmergy write every this many steps; 0 = none",
        "steps",
        ge=0,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )
    stigmergy_bytes: int = _field(
        20,
        "Size of one stigmergy message (estimate; a Buzz message has at least its type byte)",
        "bytes",
        ge=1,
        le=_MAX_BYTES,
        why=_WHY_BYTES,
    )
    membership_every_steps: int = _field(
        10,
        "A swarm-membership message every this many steps; 0 = none",
        "steps",
        ge=0,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )
    membership_bytes: int = _field(
        8,
        "Size of one membership message (estimate; a Buzz message has at least its type byte)",
        "bytes",
        ge=1,
        le=_MAX_BYTES,
        why=_WHY_BYTES,
    )
    start_skew_s: float = _field(
        0.0,
        "Each robot's counters start when it enters the experiment state, at a uniform "
        "random time in [0, start_skew_s] (not synchronised, SPEC §9)",
        "s",
        ge=0,
        le=_MAX_TIME_S,
        why=_WHY_TIME,
    )


# ------------------------------------------------------------------------- failures


class FailuresConfig(_Section):
    """Robot failures: a failed robot stops moving and sending for good (SPEC §11)."""

    kind: Literal["none", "exponential", "scheduled", "random", "targeted"] = _field(
        "none",
        "none; exponential (i.i.d. times); scheduled (the schedule list); random "
        "(targeted_count robots drawn uniformly fail at targeted_time_s); targeted (the "
        "targeted_count most between-central robots fail at targeted_time_s)",
    )
    mean_time_s: float | None = _field(
        None,
        "Exponential: mean time to failure (give this or target_fraction)",
        "s",
        gt=0,
        le=1e9,
        why="a mean time to failure of 30 years never fails in a run",
    )
    target_fraction: float | None = _field(
        None,
        "Exponential: expected fraction failed by the end of the run; mean = −T/ln(1 − f)",
        "-",
        ge=1e-9,
        lt=1,
    )
    schedule: tuple[tuple[int, float], ...] = _field(
        (),
        "Scheduled: [robot_index, time_s] pairs",
        "-, s",
        allowed="array of [index < robots.count, time_s in [0, 1e6]], each index once",
    )
    targeted_count: int = _field(
        1,
        "Random/targeted: how many robots fail (unless fraction is given)",
        "robots",
        ge=0,
        le=_MAX_ROBOTS,
        why="≤ robots.count",
    )
    fraction: float | None = _field(
        None,
        "Random/targeted: the fraction of robots that fail, rounded to the nearest count "
        "(replaces targeted_count; what a sweep over failed fractions sets)",
        "-",
        ge=0,
        le=1,
    )
    targeted_time_s: float = _field(
        0.0, "Random/targeted: when they fail", "s", ge=0, le=_MAX_TIME_S, why=_WHY_TIME
    )

    def failed_count(self, n_robots: int) -> int:
        """How many robots a random/targeted failure takes down among ``n_robots``."""
        if self.fraction is None:
            return self.targeted_count
        # Round half up: 0.25 of 10 robots is 3 (Python's round() would give 2).
        return min(math.floor(self.fraction * n_robots + 0.5), n_robots)

    @field_validator("schedule")
    @classmethod
    def _valid_schedule(cls, value: tuple[tuple[int, float], ...]) -> tuple[tuple[int, float], ...]:
        seen: set[int] = set()
        for k, (index, time_s) in enumerate(value):
            if index < 0 or not (0 <= time_s <= _MAX_TIME_S):
                raise ValueError(
                    f"entry {k} = [{index}, {time_s:g}]: needs robot_index ≥ 0 and a finite "
                    f"time_s in [0, 1e6] ({_WHY_TIME})"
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
        0.5,
        "Speed of the goal term far from the goal (added before saturation)",
        "m/s",
        ge=0,
        le=_MAX_SPEED_MPS,
        why=_WHY_SPEED,
    )
    spread_m: float = _field(
        60.0,
        "Dispersal: distance of every goal from the initial centroid",
        "m",
        gt=0,
        le=_MAX_POSITION_M,
        why=_WHY_POSITION,
    )
    slowdown_m: float = _field(
        2.0,
        "The goal term shrinks linearly to 0 inside this distance of the goal",
        "m",
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    positions: tuple[tuple[float, ...], ...] | None = _field(
        None,
        "Explicit goals: one [x, y(, z)] per robot",
        "m",
        allowed="array of [x, y(, z)], each coordinate in [−1e6, 1e6] m",
    )

    @model_validator(mode="after")
    def _explicit(self) -> GoalsConfig:
        if (self.kind == "explicit") != (self.positions is not None):
            raise ValueError("positions: given exactly when kind = 'explicit'")
        if self.positions is not None:
            for k, row in enumerate(self.positions):
                if not all(abs(c) <= _MAX_POSITION_M for c in row):
                    raise ValueError(
                        f"positions[{k}] = {_show(list(row))}: every coordinate must lie in "
                        f"[−1e6, 1e6] ({_WHY_POSITION})"
                    )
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
        le=_MAX_SEED,
        why=_WHY_SEED,
    )
    max_speed_mps: float = _field(
        3.0, "Field-study: peak ground speed", "m/s", ge=1e-3, le=_MAX_SPEED_MPS, why=_WHY_SPEED
    )
    min_distance_m: float = _field(
        10.0,
        "Field-study: horizontal spacing of regrouped robots",
        "m",
        ge=1e-3,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    geofence_margin_m: float = _field(
        10.0,
        "Field-study: how far inside the geofence every robot stays",
        "m",
        ge=0,
        le=_MAX_LENGTH_M,
        why=_WHY_LENGTH,
    )
    altitude_step_m: float = _field(
        3.0,
        "Field-study: robot k flies at robots.altitude_m + k × this",
        "m",
        ge=0,
        le=1e4,
        why="eight robots stacked 10 km apart leave the atmosphere",
    )
    hover_s: float = _field(
        15.0,
        "Field-study: mean hover time at each formation",
        "s",
        ge=0,
        le=_MAX_TIME_S,
        why=_WHY_TIME,
    )
    wobble_m: float = _field(
        1.0,
        "Field-study: amplitude of the smooth manual-flight drift per axis",
        "m",
        ge=0,
        le=1e3,
        why="a hand-flown drift of kilometres is not a formation",
    )
    keyframe_times_s: tuple[float, ...] = _field(
        (),
        "Waypoints: strictly increasing keyframe times (positions hold outside)",
        "s",
        allowed="array of strictly increasing times in [−1e6, 1e6] s",
    )
    keyframes_m: tuple[tuple[tuple[float, ...], ...], ...] = _field(
        (),
        "Waypoints: per keyframe, one [x, y(, z)] per robot (east, north, up)",
        "m",
        allowed="array of keyframes, each robots.count × [x, y(, z)] in [−1e6, 1e6] m",
    )
    interpolation: Literal["linear", "min_jerk", "pchip"] = _field(
        "min_jerk",
        "Waypoints: between keyframes move linearly, with a minimum-jerk profile (stops at "
        "each keyframe), or along a shape-preserving cubic (PCHIP) through them",
    )

    @model_validator(mode="after")
    def _keyframes(self) -> TrajectoryConfig:
        times = self.keyframe_times_s
        if any(not abs(t) <= _MAX_TIME_S for t in times):
            raise ValueError(f"keyframe_times_s: must lie in [−1e6, 1e6] ({_WHY_TIME})")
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
    every_n_steps: int = _field(
        1, "Record every n-th step", "steps", ge=1, le=_MAX_STEPS, why=_WHY_STEPS
    )
    stream_chunk_steps: int = _field(
        100,
        "Recorded steps buffered in memory before a chunk is flushed to disk (memory: "
        "about robots.count × this × 0.5 KB, see limits.max_memory_gib)",
        "steps",
        ge=1,
        le=_MAX_STEPS,
        why=_WHY_STEPS,
    )


# ------------------------------------------------------------------------- scenario


class LimitsConfig(_Section):
    """Guards, checked when the scenario loads, against runs that would not finish or not
    fit in memory; 0 switches a guard off. A run over a limit is refused with the number
    that would let it through (``--set limits.max_robot_steps=…``)."""

    max_robot_steps: int = _field(
        1_000_000_000,
        "Largest robots.count × steps, the work of the loop (10⁹ ≈ a day at the ~10⁴ "
        "robot-steps/s of a large PI-consensus swarm; a 1000-robot 60 s run is 6·10⁵); "
        "0 = no limit",
        "robot-steps",
        ge=0,
        le=_MAX_SEED,
        why=_WHY_SEED,
    )
    max_memory_gib: float = _field(
        8.0,
        "Largest estimated memory of the run (estimate_memory: robots, radio links, 2-hop "
        "tables, the estimator's N² or N³ tables, in-flight packets, log buffers); 0 = no "
        "limit",
        "GiB",
        ge=0,
        le=1e6,
        why="a petabyte of memory",
    )


_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_MODULE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
_MAX_DESCRIPTION = 300
_MAX_SCRIPT = 4096


def _bad_text_char(text: str) -> str | None:
    """The first character that does not belong in one line of text, if any."""
    for ch in text:
        if unicodedata.category(ch) in ("Cc", "Cs", "Zl", "Zp"):
            return ch
    return None


class Scenario(_Section):
    """A complete, validated scenario; every field has a default."""

    name: str = _field(
        "custom",
        "Short name of the scenario (it names the run directory)",
        allowed="1–64 letters, digits, '.', '_', '-'; starts with a letter or digit",
    )
    description: str = _field(
        "",
        "One-line description",
        allowed=f"one line of at most {_MAX_DESCRIPTION} characters",
    )
    seed: int = _field(
        0,
        "Master seed; every random stream derives from it (see stream_rng)",
        "-",
        ge=0,
        le=_MAX_SEED,
        why=_WHY_SEED,
    )
    duration_s: float = _field(60.0, "Simulated time", "s", gt=0, le=_MAX_TIME_S, why=_WHY_TIME)
    loop_rate_hz: float = _field(
        10.0,
        "Control-loop rate of every robot",
        "Hz",
        ge=1e-3,
        le=1000,
        why="a control loop faster than 1 kHz is below the radio's timescale",
    )
    mode: Literal["law", "scripted", "script"] = _field(
        "law",
        "law: robots move under the control law; scripted: along the trajectory; script: "
        "every robot runs the user script `script` (Buzz-like broadcast/listen API)",
    )
    script: str | None = _field(
        None,
        "User script for mode = 'script': 'path/to/file.py:ClassName' or 'module:ClassName' "
        "(a class, or factory, whose instances have step(robot) and optionally init(robot))",
        allowed="'file.py:Name' or 'package.module:Name'",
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
    limits: LimitsConfig = Field(default_factory=LimitsConfig, description="Run limits")

    @field_validator("name")
    @classmethod
    def _safe_name(cls, value: str) -> str:
        if not _NAME.fullmatch(value):
            raise ValueError(
                "must be 1–64 letters, digits, '.', '_' or '-', starting with a letter or "
                "digit (it names the run directory)"
            )
        return value

    @field_validator("description")
    @classmethod
    def _one_line_description(cls, value: str) -> str:
        bad = _bad_text_char(value)
        if bad is not None:
            raise ValueError(f"must be one line of text (it holds the character U+{ord(bad):04X})")
        if len(value) > _MAX_DESCRIPTION:
            raise ValueError(f"must be at most {_MAX_DESCRIPTION} characters (it has {len(value)})")
        return value

    @field_validator("script")
    @classmethod
    def _script_spec(cls, value: str | None) -> str | None:
        if value is None:
            return value
        bad = _bad_text_char(value)
        if bad is not None:
            raise ValueError(f"must be one line of text (it holds the character U+{ord(bad):04X})")
        if len(value) > _MAX_SCRIPT:
            raise ValueError(f"must be at most {_MAX_SCRIPT} characters")
        target, _, attr = value.rpartition(":")
        if not target or not attr.isidentifier():
            raise ValueError("must be 'path/to/file.py:ClassName' or 'package.module:ClassName'")
        if not target.endswith(".py") and not _MODULE.fullmatch(target):
            raise ValueError(
                f"{target!r} is neither a .py file nor a module name (expected "
                "'path/to/file.py:ClassName' or 'package.module:ClassName')"
            )
        return value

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
        if fail.kind in ("random", "targeted") and fail.failed_count(n) > n:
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
                    if len(row) != dim or not all(abs(c) <= _MAX_POSITION_M for c in row):
                        raise ValueError(
                            f"trajectory.keyframes_m[{k}][{j}] = {_show(list(row))}: must be "
                            f"{dim} coordinates in [−1e6, 1e6] (robots.dimension = {dim}; "
                            f"{_WHY_POSITION})"
                        )
        if self.mode == "scripted" and traj.kind == "field-study" and n > FIELD_STUDY_MAX_ROBOTS:
            raise ValueError(
                f"robots.count = {n}: the field-study trajectory choreographs at most "
                f"{FIELD_STUDY_MAX_ROBOTS} robots"
            )
        max_id = self.robots.ids[-1] if self.robots.ids else n - 1
        what = "robots.ids" if self.robots.ids else "robots.count"
        shown = _show(list(self.robots.ids)) if self.robots.ids else str(n)
        if self.mode == "law" and max_id > _LAW_MAX_ID:
            raise ValueError(
                f"{what} = {shown}: the law program keys 2-hop reports by (robot, id, id) in "
                f"63 bits (robot ids ≤ {_LAW_MAX_ID}); law mode runs at most "
                f"{_LAW_MAX_ID + 1} robots"
            )
        self._check_reach()
        self._check_limits()
        return self

    def _reach_m(self) -> float:
        """How far from the geo origin a robot can get (m): the start layout (or the
        keyframes) plus, when robots move on their own, v_max_mps × duration_s."""
        robots, traj = self.robots, self.trajectory
        if self.mode == "scripted" and traj.kind == "field-study":
            return 0.0  # flown inside the geofence, whatever the origin
        if self.mode == "scripted" and traj.kind == "waypoints":
            return max((abs(c) for f in traj.keyframes_m for row in f for c in row), default=0.0)
        if robots.init == "explicit":
            start = max((abs(c) for row in robots.positions or () for c in row), default=0.0)
        elif robots.init == "ghedini":
            start = 50.0 * math.sqrt(2.0)
        else:
            start = math.hypot(*robots.arena_m)
        if self.mode == "scripted":
            return start
        return start + robots.v_max_mps * self.duration_s

    def _check_reach(self) -> None:
        # Positions become GPS-style lat/lon in a local tangent plane (swarmlink.geo): a
        # swarm that can travel past a pole gets latitudes beyond ±90° in its logs.
        lat = self.robots.geo_origin[0]
        reach = self._reach_m()
        if abs(lat) + reach / _M_PER_DEG_LAT >= 90.0:
            room_km = (90.0 - abs(lat)) * _M_PER_DEG_LAT / 1e3
            reach_km = _num(float(f"{reach / 1e3:.4g}"))
            raise ValueError(
                f"robots.geo_origin = {_show(list(self.robots.geo_origin))}: the robots can get "
                f"{reach_km} km from the origin (start layout + v_max_mps × duration_s), "
                f"past the pole {room_km:.4g} km away (latitude beyond ±90°); move the origin, "
                "lower robots.v_max_mps or shorten duration_s"
            )

    def _check_limits(self) -> None:
        lim = self.limits
        n, steps = self.robots.count, self.n_steps
        work = n * steps
        if lim.max_robot_steps and work > lim.max_robot_steps:
            raise ValueError(
                f"robots.count × steps = {n} × {steps} = {_num(float(work))} robot-steps: more "
                f"than limits.max_robot_steps = {_num(float(lim.max_robot_steps))} (a day of "
                "computing at ~10⁴ robot-steps/s); shorten duration_s, lower loop_rate_hz or "
                f"robots.count, or --set limits.max_robot_steps={work} (0 = no limit)"
            )
        if lim.max_memory_gib:
            parts = estimate_memory(self)
            total = sum(parts.values()) / 2**30
            if total > lim.max_memory_gib:
                main, size = max(parts.items(), key=lambda kv: kv[1])
                need = math.ceil(total)
                raise ValueError(
                    f"robots.count = {n}: the run needs an estimated {total:.3g} GiB of memory "
                    f"(mostly {main}: {size / 2**30:.3g} GiB), more than limits.max_memory_gib "
                    f"= {_num(lim.max_memory_gib)}; use fewer robots, a sparser swarm or a "
                    f"lighter estimator, or --set limits.max_memory_gib={need} (0 = no limit)"
                )


# ---------------------------------------------------------------- memory estimate

#: Bytes per item, measured with tracemalloc (peak) on the presets scaled up (issue 8):
#: a robot's own state; a directed radio link (neighbour table, channel attempt,
#: delivered messages); the law's 2-hop tables when ψ > 0 (per link and per 2-hop
#: entry); a buffered log row (truth + radio Parquet rows, numpy int64/float64).
#: The 2-hop figures are those of law.two_hop's store (issue 9): 32-byte rows held
#: (≈ 1.1·d² per robot) plus the copy a compaction makes, and per link this step's
#: arrivals and chunk messages; peak RSS measured 0.82 GB at 10 000 robots and 4.8 GB
#: at 100 000 (large-swarm, density kept) against estimates of 1.1 and 5.5 GB without
#: the log buffers.
_BYTES_PER_ROBOT = 4096
_BYTES_PER_LINK = 768
_BYTES_PER_LINK_2HOP = 600
_BYTES_PER_2HOP_ENTRY = 80
_BYTES_PER_LOG_ROW = 224
_BYTES_INTERPRETER = 256 * 2**20
#: Above this many robots the exact eigensolvers (truth λ2, the oracle) go sparse.
_DENSE_EIG_MAX_NODES = 600


def _radio_reach_m(scenario: Scenario) -> float:
    """Distance out to which packets may arrive (m): the disk range, or for a
    log-distance link the distance where the mean budget is 3 σ of shadowing short."""
    ch = scenario.radio.channel
    log_distance = ch.kind == "log_distance" or (
        ch.kind == "gilbert_elliott" and ch.gilbert_elliott_base == "log_distance"
    )
    if not log_distance:
        return scenario.radio_range_m
    budget = (
        ch.tx_power_dbm
        + ch.tx_antenna_gain_dbi
        + ch.rx_antenna_gain_dbi
        - ch.sensitivity_dbm
        - ch.reference_loss_db
        - ch.extra_loss_db
        + 3.0 * ch.shadowing_sigma_db
    )
    reach = ch.reference_distance_m * 10.0 ** (budget / (10.0 * ch.path_loss_exponent))
    return reach if ch.max_range_m is None else min(reach, ch.max_range_m)


def _extent_m(scenario: Scenario) -> list[float]:
    """Sides of the box the robots start in (m), one per dimension that matters."""
    robots = scenario.robots
    n = robots.count
    if scenario.mode == "scripted" and scenario.trajectory.kind == "waypoints":
        points = [row for frame in scenario.trajectory.keyframes_m for row in frame]
    elif scenario.mode == "scripted" and scenario.trajectory.kind == "field-study":
        return [0.0]  # at most 8 robots: count them all as neighbours
    elif robots.init == "uniform":
        return list(robots.arena_m[: robots.dimension])
    elif robots.init == "grid":
        cols, rows = grid_shape(n)
        return [(cols - 1) * robots.spacing_m, (rows - 1) * robots.spacing_m]
    elif robots.init == "ghedini":
        return [50.0, 50.0]
    else:
        points = list(robots.positions or ())
    if not points:
        return [0.0]
    return [max(p[d] for p in points) - min(p[d] for p in points) for d in range(len(points[0]))]


def _expected_degree(scenario: Scenario) -> float:
    """Robots within radio reach of a robot, estimated from the density of the start
    layout (and, under u_LJ, of a swarm spaced δ apart, which it may contract to)."""
    n = scenario.robots.count
    if n < 2:
        return 0.0
    reach = _radio_reach_m(scenario)
    sides = _extent_m(scenario)
    if all(side >= 2.0 * reach for side in sides):
        ball = math.pi * reach**2 if len(sides) == 2 else 4.0 / 3.0 * math.pi * reach**3
        fraction = ball / math.prod(sides) if len(sides) in (2, 3) else 1.0
    else:
        fraction = math.prod(min(1.0, 2.0 * reach / side) if side > 0 else 1.0 for side in sides)
    degree = (n - 1) * min(fraction, 1.0)
    law = scenario.law
    if scenario.mode == "law" and law.zeta > 0 and law.iota > 0:
        dim = scenario.robots.dimension
        packed = (reach / law.delta_m) ** dim * (math.pi if dim == 2 else 4.0 / 3.0 * math.pi)
        degree = max(degree, min(float(n - 1), packed))
    return degree


def max_frame_delay_s(scenario: Scenario) -> float:
    """Longest delay of one frame from send to delivery (airtime, overhead, serial), s."""
    ch, st = scenario.radio.channel, scenario.radio.stack
    frame = min(st.max_frame_bytes - 1, st.frame_header_bytes + st.payload_budget_bytes)
    delay = 8.0 * frame / ch.bit_rate_bps + ch.frame_overhead_s + st.processing_delay_s
    if ch.serial_baud is not None:
        delay += 2.0 * 10.0 * frame / ch.serial_baud
    return delay


def estimate_memory(scenario: Scenario) -> dict[str, float]:
    """Estimated peak memory of running ``scenario``, in bytes, by what needs it.

    An estimate for ``limits.max_memory_gib``, not a measurement: per robot, per
    directed radio link (robots × the expected degree of the start layout), the law's
    2-hop tables (ψ > 0: per link and per 2-hop entry, N·d²), the estimator's tables
    (flooded_state: N records and an N × N believed graph decomposed per robot, N² + N³;
    power_iteration: N flood records per robot, N²), dense eigensolvers (N ≤ 600),
    packets in flight (the frame delay in loop steps) and the Parquet log buffers
    (logging.stream_chunk_steps recorded steps of every robot).
    """
    n = scenario.robots.count
    dim = scenario.robots.dimension
    degree = _expected_degree(scenario)
    links = n * degree
    shown = _num(float(f"{degree:.3g}"))
    parts: dict[str, float] = {
        "the interpreter": float(_BYTES_INTERPRETER),
        "robot state": float(n * _BYTES_PER_ROBOT),
        f"radio links (≈ {shown} neighbours per robot)": links * _BYTES_PER_LINK,
    }
    law_mode = scenario.mode == "law"
    if law_mode and scenario.law.psi > 0:
        parts["2-hop tables of u_r (law.psi > 0)"] = (
            links * _BYTES_PER_LINK_2HOP + n * degree * degree * _BYTES_PER_2HOP_ENTRY
        )
    kind = scenario.estimator.kind
    if law_mode and kind == "flooded_state":
        per_robot = n * (24 + 8 * dim + 24)  # stamps, positions, eigenvectors per origin
        believed = float(n) ** 2 * (8 * dim + 40)  # one N × N graph decomposed per robot
        parts["flooded_state (N records and an N × N graph per robot)"] = n * (per_robot + believed)
    elif law_mode and kind == "power_iteration":
        parts["power_iteration flood tables (N records per robot)"] = float(n) ** 2 * 256
    dense = 1 + int(law_mode and kind == "oracle")
    if n <= _DENSE_EIG_MAX_NODES:
        parts["dense eigensolvers"] = dense * float(n) ** 2 * 32
    in_flight = math.ceil(max_frame_delay_s(scenario) * scenario.loop_rate_hz) + 2
    parts["packets in flight"] = in_flight * (n * 256 + links * 48)
    recorded = scenario.n_steps // scenario.logging.every_n_steps + 1
    buffered = min(scenario.logging.stream_chunk_steps, recorded)
    logs = 2.0 * buffered * n * _BYTES_PER_LOG_ROW
    if n <= 200:  # links.parquet
        logs += 2.0 * buffered * links * 40
    parts["log buffers (logging.stream_chunk_steps)"] = logs
    return parts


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


def _connected_draws(n: int) -> int:
    """Layouts require_connected tries: 1000, fewer for huge swarms (≤ ~2·10⁷ robots
    drawn in all, so a hopeless layout fails in seconds rather than hours)."""
    return max(10, min(1000, 20_000_000 // max(n, 1)))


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
            draws = _connected_draws(n)
            for _ in range(draws):
                edges = range_edges(pos, scenario.law.comm_range_m)
                if n == 1 or connected_components(edges)[0] == 1:
                    break
                pos = _uniform_layout(robots, rng)
            else:
                raise ScenarioError(
                    f"robots.require_connected = true: no connected uniform layout of {n} "
                    f"robots in arena_m = {_show(list(robots.arena_m))} at law.comm_range_m = "
                    f"{scenario.law.comm_range_m:g} in {draws} draws (shrink the arena or "
                    "raise R)"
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
    except (TypeError, RecursionError):
        text = repr(value)[:60]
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
            msg = msg.format(**{k: _num(v) for k, v in ctx.items()})
        why = _why(info)
        if why and kind in ("less_than_equal", "less_than"):
            msg = f"{msg} ({why})"
    return f"{path} = {_show(err.get('input'))}: {msg}"


def _why(info: Any) -> str | None:
    extra = getattr(info, "json_schema_extra", None)
    return extra.get("why") if isinstance(extra, dict) else None


def _num(value: Any) -> Any:
    """A bound as a person writes it: ``0`` (not ``0.0``), ``1000``, ``1e6``, ``1e-3``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return value
    if isinstance(value, int) and abs(value) < 10**6:
        return str(value)
    v = float(value)
    if v.is_integer() and abs(v) < 1e5:
        return str(int(v))
    if isinstance(value, int) and abs(value) >= 2**53:
        return str(value)
    short = f"{v:.0e}"
    text = short if float(short) == v and not 1e-3 < abs(v) < 1e5 else f"{v:.6g}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return text


_MESSAGES = {
    "greater_than_equal": "must be ≥ {ge}",
    "greater_than": "must be > {gt}",
    "less_than_equal": "must be ≤ {le}",
    "less_than": "must be < {lt}",
    "int_type": "must be an integer",
    "int_parsing": "must be an integer",
    "int_from_float": "must be an integer",
    "int_parsing_size": "must be an integer of at most 19 digits",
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
    errors = exc.errors()
    inner = {tuple(e["loc"][:-1]) for e in errors if e["loc"] and isinstance(e["loc"][-1], int)}
    # pydantic adds "too short" to an array whose entry failed (it counts valid entries).
    errors = [
        err for err in errors if not (err["type"] == "too_short" and tuple(err["loc"]) in inner)
    ]
    problems = list(dict.fromkeys(_problem(err) for err in errors))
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
    except RecursionError:
        raise ScenarioError("arrays nested too deeply", source=source) from None


_KEY = re.compile(r"^[A-Za-z_][\w-]*(\.[A-Za-z_][\w-]*)*$")


def _parse_override(item: str) -> tuple[list[str], Any]:
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not _KEY.match(key):
        raise ScenarioError(
            f"--set {item!r}: expected key=value with a dotted key, e.g. robots.count=10"
        )
    raw = raw.strip()
    if any(ch in raw for ch in "\n\r"):
        raise ScenarioError(f"--set {key}=…: the value must be on one line")
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except tomllib.TOMLDecodeError:
        value: Any = raw
    except RecursionError:
        raise ScenarioError(f"--set {key}=…: the value is nested too deeply") from None
    else:
        value = parsed["v"] if list(parsed) == ["v"] else raw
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


#: Scenario files are small; a larger file is not a scenario (and would be read whole).
_MAX_TOML_BYTES = 16 * 2**20


def _read_toml(path: Path, label: str) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            raw = fh.read(_MAX_TOML_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{label}: cannot read ({exc.strerror or exc})") from None
    if len(raw) > _MAX_TOML_BYTES:
        raise ScenarioError(f"{label}: larger than 16 MiB, not a scenario file")
    try:
        text = raw.decode("utf-8-sig")  # a BOM (Windows editors) is not content
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            f"{label}: not a UTF-8 text file (byte {exc.start}: {raw[exc.start]:#04x}); "
            "a scenario is a TOML file"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{label}: invalid TOML: arrays or tables nested too deeply") from None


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
        try:
            path = Path(source)
            is_file, is_dir, exists = path.is_file(), path.is_dir(), path.exists()
        except (OSError, ValueError) as exc:  # e.g. a NUL byte, a name too long
            raise ScenarioError(f"{_show(str(source))}: not a usable path ({exc})") from None
        if is_dir:
            raise ScenarioError(f"{source}: is a directory, not a scenario file")
        if exists and not is_file:
            raise ScenarioError(f"{source}: not a regular file (a scenario is a TOML file)")
        if is_file:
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


def override_string(key: str, value: Any) -> str:
    """The ``--set`` string that sets the dotted ``key`` to ``value`` (a TOML literal)."""
    return f"{key}={_toml_value(value)}"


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
            bounds.append(f"≥ {_num(meta.ge)}")
        elif isinstance(meta, annotated_types.Gt):
            bounds.append(f"> {_num(meta.gt)}")
        elif isinstance(meta, annotated_types.Le):
            bounds.append(f"≤ {_num(meta.le)}")
        elif isinstance(meta, annotated_types.Lt):
            bounds.append(f"< {_num(meta.lt)}")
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
    text = " ".join([kind, ", ".join(bounds)]).strip()
    why = _why(info)
    return f"{text} ({why})" if why else text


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
