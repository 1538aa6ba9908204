"""Build a ready-to-step :class:`~swarmlink.sim.engine.Engine` from a validated scenario."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from swarmlink import graph
from swarmlink.datasets import ghedini_obstacles
from swarmlink.errors import describe_exception
from swarmlink.estimation import (
    FloodedState,
    FloodedStateParams,
    MissingPolicy,
    Oracle,
    OracleParams,
    PIConsensus,
    PIConsensusParams,
    PowerIteration,
    PowerIterationParams,
    PowerReadout,
)
from swarmlink.radio import channel as radio_channel
from swarmlink.radio import codec
from swarmlink.radio import latency as radio_latency
from swarmlink.radio import rng as radio_rng
from swarmlink.radio import stack as radio_stack
from swarmlink.runtime.buzz import ScriptProgram, load_script
from swarmlink.runtime.field_traffic import FieldTraffic, FieldTrafficParams
from swarmlink.runtime.law_program import LawParams, LawProgram
from swarmlink.runtime.neighbors import NeighborTable
from swarmlink.sim.engine import PAIRS_AHEAD_MIN_ROBOTS, Engine
from swarmlink.sim.failures import failure_times_from_scenario
from swarmlink.sim.scenario import (
    Scenario,
    ScenarioError,
    ScriptError,
    initial_positions,
    stream_rng,
)
from swarmlink.sim.trajectories import trajectory_from_scenario

__all__ = [
    "ScriptError",
    "build_channel",
    "build_engine",
    "build_estimator",
    "build_stack",
    "goal_positions",
    "load_user_script",
    "n_steps",
    "scenario_warnings",
    "true_graph_range_m",
]


@contextlib.contextmanager
def _scenario_error(what: str) -> Iterator[None]:
    """Turn a component's ValueError (its own parameter check) into a ScenarioError.

    The scenario was validated at load time; what still fails here are combinations
    only a component can judge (e.g. a packet budget too small for an estimator).
    """
    try:
        yield
    except ScenarioError:
        raise
    except ValueError as exc:
        raise ScenarioError(f"{what}: {exc}") from exc


def n_steps(scenario: Scenario) -> int:
    """Loop steps in the scenario's duration."""
    return scenario.n_steps


def true_graph_range_m(scenario: Scenario) -> float:
    """Range (m) of the ground-truth graph behind the metrics (λ2, connectivity).

    Law mode: the controller's ``law.comm_range_m``. Scripted mode: the radio's range —
    the disk radius of disk channels, or where a log-distance link delivers half its
    packets.
    """
    if scenario.mode == "law":
        return float(scenario.law.comm_range_m)
    model, _ = build_channel(scenario)
    model = getattr(model, "base", None) or model
    if isinstance(model, radio_channel.LogDistance):
        return float(model.range_for_probability(0.5))
    return scenario.radio_range_m


def build_channel(scenario: Scenario):
    """(channel model, latency model) of ``scenario.radio``.

    A channel ``preset`` (e.g. ``xbee868``) has already filled the scenario's channel
    fields at load time, so ``--set radio.channel.shadowing_sigma_db=8`` still applies.
    """
    with _scenario_error("radio.channel"):
        return _build_channel(scenario)


def _build_channel(scenario: Scenario):
    cfg = scenario.radio.channel
    latency = radio_latency.LatencyModel(
        rf_data_rate_bps=cfg.bit_rate_bps,
        frame_overhead_s=cfg.frame_overhead_s,
        serial_baud=cfg.serial_baud,
        processing_delay_s=scenario.radio.stack.processing_delay_s,
    )
    comm_range = scenario.radio_range_m
    log_distance = radio_channel.LogDistance(
        tx_power_dbm=cfg.tx_power_dbm,
        tx_antenna_gain_dbi=cfg.tx_antenna_gain_dbi,
        rx_antenna_gain_dbi=cfg.rx_antenna_gain_dbi,
        sensitivity_dbm=cfg.sensitivity_dbm,
        path_loss_exponent=cfg.path_loss_exponent,
        reference_loss_db=cfg.reference_loss_db,
        reference_distance_m=cfg.reference_distance_m,
        shadowing_sigma_db=cfg.shadowing_sigma_db,
        extra_loss_db=cfg.extra_loss_db,
        max_range_m=math.inf if cfg.max_range_m is None else cfg.max_range_m,
    )
    if cfg.kind == "ideal":
        model = radio_channel.IdealDisk(range_m=comm_range)
    elif cfg.kind == "bernoulli":
        model = radio_channel.BernoulliDisk(range_m=comm_range, loss_probability=cfg.loss_prob)
    elif cfg.kind == "gilbert_elliott":
        disk = radio_channel.IdealDisk(range_m=comm_range)
        model = radio_channel.GilbertElliott(
            base=log_distance if cfg.gilbert_elliott_base == "log_distance" else disk,
            p_good_to_bad=cfg.p_good_to_bad,
            p_bad_to_good=cfg.p_bad_to_good,
            loss_good=cfg.loss_good,
            loss_bad=cfg.loss_bad,
        )
    else:
        model = log_distance
    return model, latency


def build_estimator(scenario: Scenario):
    """The scenario's λ2 estimator, or None (``kind = "none"``)."""
    with _scenario_error(f"estimator.{scenario.estimator.kind}"):
        return _build_estimator(scenario)


def build_stack(scenario: Scenario) -> radio_stack.StackConfig:
    """The packet stack of ``scenario.radio.stack``: every byte count is the scenario's."""
    st = scenario.radio.stack
    with _scenario_error("radio.stack"):
        return radio_stack.StackConfig(
            payload_budget_bytes=st.payload_budget_bytes,
            max_queue_messages=st.queue_limit or None,
            packet_header_bytes=st.frame_header_bytes,
            max_frame_bytes=st.max_frame_bytes,
            min_frame_interval_s=st.min_frame_interval_s,
            buffer_header_bytes=st.buffer_header_bytes,
            message_overhead_bytes=st.per_message_overhead_bytes,
        )


def _law_budget_bytes(stack: radio_stack.StackConfig) -> int:
    """The payload budget the law plans its packet with.

    The law program counts the codec's 4-byte buffer header; a stack with another
    header leaves the difference (more or less) to the law.
    """
    return stack.effective_budget_bytes - (stack.buffer_header_bytes - codec.BUFFER_HEADER_BYTES)


def _build_estimator(scenario: Scenario):
    est = scenario.estimator
    policy = MissingPolicy(est.missing_policy)
    if est.kind == "none":
        return None
    if est.kind == "pi_consensus":
        c = est.pi_consensus
        return PIConsensus(
            PIConsensusParams(
                k1=c.k1,
                k2=c.k2,
                k3=c.k3,
                gamma=c.gamma,
                kp=c.kp,
                ki=c.ki,
                h=c.step_h,
                # No n_robots: the robots learn the swarm size on board.
                policy=policy,
                max_age_steps=est.max_age_steps,
            )
        )
    if est.kind == "flooded_state":
        c = est.flooded_state
        lw = scenario.law
        return FloodedState(
            FloodedStateParams(
                comm_range_m=lw.comm_range_m,
                width_m=graph.weight_width(lw.comm_range_m, lw.edge_weight),
                dimension=scenario.robots.dimension,
                record_max_age_steps=c.record_max_age_steps,
                settle_steps=c.settle_steps,
                cluster_rel_tol=c.cluster_rel_tol,
            )
        )
    if est.kind == "power_iteration":
        c = est.power_iteration
        return PowerIteration(
            PowerIterationParams(
                correction_period_steps=c.mean_correction_period,
                flood_wait_steps=c.flood_wait_steps,
                # Re-sending more records than a table holds re-marks the same ones.
                resend_per_step=min(c.resend_per_step, scenario.robots.count),
                gamma=None if c.gamma == "auto" else float(c.gamma),
                readout=PowerReadout(c.readout),
                policy=policy,
                max_age_steps=est.max_age_steps,
            )
        )
    return Oracle(OracleParams(true_graph=est.oracle.graph == "true"))


def scenario_warnings(scenario: Scenario) -> list[str]:
    """Things that are valid but probably not what the user wants (one line each)."""
    out = []
    period = 1.0 / scenario.loop_rate_hz
    pacing = scenario.radio.stack.min_frame_interval_s
    if pacing > period:
        out.append(
            f"loop_rate_hz = {scenario.loop_rate_hz:g}: the loop ({period * 1e3:.0f} ms) is "
            f"faster than the frame pacing (radio.stack.min_frame_interval_s = "
            f"{pacing * 1e3:.0f} ms): robots send a packet only every "
            f"{math.ceil(pacing / period - 1e-9)} loops and the pacing is the bottleneck"
        )
    return out


def goal_positions(scenario: Scenario, start_m: np.ndarray) -> np.ndarray | None:
    """(N, dimension) each robot's goal, or None (``goals.kind = "none"``).

    Dispersal: ``spread_m`` from the initial centroid along the direction of the robot's
    start position (robots at the centroid get evenly spread directions).
    """
    goals = scenario.goals
    if goals.kind == "none":
        return None
    if goals.kind == "explicit":
        return np.asarray(goals.positions, dtype=np.float64)
    start = np.asarray(start_m, dtype=np.float64)
    centre = start.mean(axis=0)
    away = start - centre
    norm = np.linalg.norm(away, axis=1)
    n = start.shape[0]
    angle = 2.0 * np.pi * np.arange(n) / max(n, 1)
    fallback = np.zeros_like(away)
    fallback[:, 0], fallback[:, 1] = np.cos(angle), np.sin(angle)
    unit = np.where(norm[:, None] > 1e-9, away / np.maximum(norm, 1e-300)[:, None], fallback)
    return centre + goals.spread_m * unit


def build_engine(
    scenario: Scenario, *, threads: int = 1, engine_cls: type[Engine] = Engine
) -> Engine:
    """Everything the scenario describes, wired into an engine at step 0.

    ``threads``: threads for the law program's compiled 2-hop kernels; from 2 the
    step's 2-hop pass also runs beside the estimator, and (from
    :data:`~swarmlink.sim.engine.PAIRS_AHEAD_MIN_ROBOTS` robots) a thread finds the
    channel's neighbour pairs while the programs run (an execution setting, not part of
    the scenario: results are the same for any count).
    ``engine_cls``: an :class:`Engine` subclass to build (a robot process's
    :class:`swarmlink.fleet.node.NodeEngine`, which swaps the simulated air for a
    network transport).

    Large swarms run faster in a process that keeps freed memory for the next step
    (:func:`swarmlink._memory.keep_freed_memory`; ``swarmlink run`` does it from 20 000
    robots): a process-wide malloc setting, so it is the caller's to make.
    """
    robots = scenario.robots
    n = robots.count
    dim = robots.dimension
    period = 1.0 / scenario.loop_rate_hz
    ids = scenario.robot_ids

    engine_rng = stream_rng(scenario.seed, "engine")
    phase_rng = stream_rng(scenario.seed, "phase")
    if robots.loop_phase == "random":
        phase = phase_rng.uniform(0.0, period, n)
    elif robots.loop_phase == "spread":
        phase = period * np.arange(n) / n  # as a fleet on one host runs its nodes
    else:
        phase = np.zeros(n)

    trajectory = None
    if scenario.mode == "scripted":
        with _scenario_error(f"trajectory (kind = {scenario.trajectory.kind!r})"):
            traj = trajectory_from_scenario(scenario)
        start = np.asarray(traj.positions_at(np.array([0.0])))[0]
        trajectory = _as_enu3(traj.positions_at, robots.altitude_m)
    else:
        start = initial_positions(scenario)
    positions = np.zeros((n, 3))
    positions[:, : start.shape[1]] = start
    if start.shape[1] == 2:
        positions[:, 2] = robots.altitude_m

    targeted = None
    if scenario.failures.kind == "targeted":
        # Who is most central is known only when the run gets there: the engine picks
        # them on the true graph of that moment.
        failures = np.full(n, np.inf)
        targeted = (
            scenario.failures.failed_count(n),
            scenario.failures.targeted_time_s,
            true_graph_range_m(scenario),
        )
    else:
        with _scenario_error(f"failures (kind = {scenario.failures.kind!r})"):
            failures = failure_times_from_scenario(scenario)

    channel, latency = build_channel(scenario)
    stack = build_stack(scenario)
    with _scenario_error("neighbors"):
        table = NeighborTable(
            purge=scenario.neighbors.purge,
            purge_period_steps=max(round(scenario.neighbors.purge_period_s / period), 1),
            planar=dim == 2 or scenario.mode == "scripted",
        )

    traffic = None
    t = scenario.traffic
    if t.alg or t.rob or t.lej or t.tel:
        with _scenario_error("traffic"):
            traffic = _field_traffic(t)
    start_skew = t.start_skew_s
    traffic_start = np.floor(
        stream_rng(scenario.seed, "traffic-start").uniform(0.0, start_skew, n) / period
    ).astype(np.int64)

    script = None
    if scenario.mode == "script":
        script = ScriptProgram(load_user_script(scenario.script), name=scenario.script)

    law = None
    estimator = build_estimator(scenario)
    if scenario.mode == "law":
        if estimator is None:
            raise ScenarioError("estimator.kind = 'none' needs mode = 'scripted'")
        law = _build_law(scenario, estimator, stack, start, threads=threads)

    # The engine initialises every program (script init included: its errors are
    # ScriptErrors); what it still rejects is a combination of the scenario's values.
    with _scenario_error("scenario"):
        engine = engine_cls(
            ids=ids,
            positions_m=positions,
            period_s=period,
            phase_s=phase,
            jitter_s=robots.period_jitter_s,
            stack=stack,
            channel=channel,
            channel_seed=radio_rng.seed_key(np.random.SeedSequence(scenario.seed, spawn_key=(7,))),
            latency_model=latency,
            table=table,
            position_noise_m=scenario.neighbors.position_noise_m,
            failure_time_s=failures,
            targeted_failures=targeted,
            law=law,
            traffic=traffic,
            traffic_start_step=traffic_start,
            trajectory=trajectory,
            script=script,
            v_max_mps=robots.v_max_mps,
            dimension=dim,
            rng=engine_rng,
        )
    # (Not for an engine whose air is elsewhere: a robot process's never draws the channel.)
    engine.pairs_ahead = (
        threads >= 2 and n >= PAIRS_AHEAD_MIN_ROBOTS and engine_cls._transmit is Engine._transmit
    )
    return engine


def _field_traffic(t) -> FieldTraffic:
    return FieldTraffic(
        FieldTrafficParams(
            alg=t.alg,
            rob=t.rob,
            lej=t.lej,
            tel=t.tel,
            stigmergy_every_steps=t.stigmergy_every_steps,
            stigmergy_bytes=t.stigmergy_bytes,
            membership_every_steps=t.membership_every_steps,
            membership_bytes=t.membership_bytes,
        )
    )


def _law_params(scenario: Scenario, budget_bytes: int) -> LawParams:
    lw, robots = scenario.law, scenario.robots
    return LawParams(
        sigma=lw.sigma,
        psi=lw.psi,
        zeta=lw.zeta,
        comm_range_m=lw.comm_range_m,
        width_m=graph.weight_width(lw.comm_range_m, lw.edge_weight),
        epsilon=lw.epsilon,
        below_epsilon_gain=lw.below_epsilon_gain,
        lj_a=lw.a,
        lj_b=lw.b,
        lj_delta_m=lw.delta_m,
        lj_iota=lw.iota,
        beta=lw.beta,
        threshold=None if lw.threshold == "stochastic" else float(lw.threshold),
        robustness_gain=lw.robustness_gain,
        single_neighbor_vulnerable=lw.single_neighbor_vulnerable,
        robustness_every_steps=lw.robustness_every_steps,
        v_max_mps=robots.v_max_mps,
        dimension=robots.dimension,
        missing_policy=MissingPolicy(scenario.estimator.missing_policy),
        max_age_steps=scenario.estimator.max_age_steps,
        payload_budget_bytes=budget_bytes,
        compact_payloads=scenario.estimator.encoding == "compact",
        wide_ids=int(scenario.robot_ids[-1]) >= 65536,
        flood_budget_fraction=lw.flood_budget_fraction,
        link_guard=lw.link_guard,
        guard_fraction=lw.guard_fraction,
        dead_zone=lw.dead_zone,
        cap_above_epsilon=lw.cap_above_epsilon,
        goal_speed_mps=scenario.goals.speed_mps,
        goal_slowdown_m=scenario.goals.slowdown_m,
        collision_gain=lw.collision_gain,
        collision_radius_m=lw.collision_radius_m,
    )


def _plan_messages(plan, compact: bool) -> int:
    """Messages in the law's largest packet (estimate, flood records, 2-hop chunk)."""
    records = plan.records_per_step > 0 if compact else plan.records_per_step
    return int(plan.estimate_bytes > 0) + int(records) + int(plan.chunk_size > 0)


def _build_law(
    scenario: Scenario,
    estimator,
    stack: radio_stack.StackConfig,
    start: np.ndarray,
    threads: int = 1,
) -> LawProgram:
    """The control-law program, its packet planned for the scenario's stack.

    The law counts the codec's overheads (4-byte buffer header, 2-byte length prefix per
    message); when the stack charges more, the budget handed to the law shrinks until
    its largest packet fits what the stack really packs.
    """
    robots = scenario.robots
    budget = _law_budget_bytes(stack)
    extra = stack.message_overhead_bytes - codec.MESSAGE_LENGTH_BYTES
    compact = scenario.estimator.encoding == "compact"
    goals = goal_positions(scenario, start)
    obstacles = (
        ghedini_obstacles(robots.ghedini_network)[:, : robots.dimension]
        if scenario.law.obstacles == "ghedini"
        else None
    )
    st = scenario.radio.stack
    where = (
        f"radio.stack.payload_budget_bytes = {st.payload_budget_bytes} (usable "
        f"{stack.effective_budget_bytes} B after the frame clamp)"
    )
    for _ in range(3):
        try:
            law = LawProgram(
                estimator,
                _law_params(scenario, budget),
                goals_m=goals,
                obstacles_m=obstacles,
                threads=threads,
            )
        except ValueError as exc:
            text = str(exc)
            raise ScenarioError(
                f"{where}: {text}" if text.startswith("payload budget") else f"law: {text}"
            ) from exc
        over = law.plan.total_bytes + extra * _plan_messages(law.plan, compact) - budget
        if extra <= 0 or over <= 0:
            return law
        budget -= over
    return law


def load_user_script(spec: str) -> Callable[[], Any]:
    """The factory of ``script = spec``, checked (at run time :class:`ScriptProgram`
    turns whatever the script raises into a one-line :class:`ScriptError`).

    Raises:
        ScenarioError: the script cannot be loaded (no such file or module, a syntax
            error, an exception at import, no such name, no ``step`` method).
    """
    where = f"script = {spec!r}"
    try:
        factory = load_script(spec)
    except SyntaxError as exc:
        at = f", line {exc.lineno}" if exc.lineno else ""
        raise ScenarioError(f"{where}: not valid Python{at}: {exc.msg}") from exc
    except ImportError as exc:
        raise ScenarioError(f"{where}: cannot import: {exc}") from exc
    except ValueError as exc:  # load_script's own checks, or a file that is not Python
        text = str(exc)
        raise ScenarioError(text if text.startswith("script = ") else f"{where}: {text}") from exc
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # the script's own module code failed (SystemExit too)
        raise ScenarioError(f"{where}: loading it raised {describe_exception(exc)}") from exc
    if not callable(factory):
        raise ScenarioError(f"{where}: {type(factory).__name__} is not a class or factory")
    if isinstance(factory, type):
        step = getattr(factory, "step", None)
        if not callable(step):
            raise ScenarioError(f"{where}: the class has no step(robot) method")
        if hasattr(factory, "init") and not callable(factory.init):
            raise ScenarioError(f"{where}: init is not a method")
    return factory


def _as_enu3(positions_at, altitude_m: float):
    """Wrap a trajectory's ``positions_at`` so it always returns (T, N, 3) ENU metres."""

    def at(times_s):
        pos = np.asarray(positions_at(times_s), dtype=np.float64)
        if pos.shape[-1] == 3:
            return pos
        out = np.full((*pos.shape[:-1], 3), float(altitude_m))
        out[..., :2] = pos
        return out

    return at
