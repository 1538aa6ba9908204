"""Scenario schema, presets, overrides, errors, TOML round trip, generated reference."""

from __future__ import annotations

import re
import tomllib
from importlib import resources
from pathlib import Path
from typing import get_args, get_origin

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from swarmlink.datasets import ghedini_layout
from swarmlink.graph import connected_components, range_edges
from swarmlink.radio import channel as radio_channel
from swarmlink.sim import scenario as sc
from swarmlink.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    initial_positions,
    list_presets,
    load_scenario,
    scenario_from_dict,
    scenario_to_toml,
    stream_rng,
)

PRESETS = ["dispersal", "field-study", "ghedini-2017", "khepera-lab", "large-swarm"]
ROOT = Path(__file__).resolve().parents[1]


def _leaf_fields():
    return list(sc._model_fields_flat(Scenario))


# ------------------------------------------------------------------ defaults, presets


def test_defaults_are_valid_and_frozen():
    s = Scenario()
    assert s.loop_rate_hz == 10.0 and s.dt_s == pytest.approx(0.1)
    assert s.n_steps == 600
    assert s.radio_range_m == s.law.comm_range_m == 16.0
    np.testing.assert_array_equal(s.robot_ids, np.arange(20))
    with pytest.raises(ValidationError):
        s.seed = 3  # frozen
    with pytest.raises(ValidationError):
        s.robots.count = 3
    assert load_scenario() == s


def test_presets_are_listed_and_shipped_as_package_data():
    names = [name for name, _ in list_presets()]
    assert names == PRESETS
    base = resources.files("swarmlink.sim") / "presets"
    for name in names:
        assert (base / f"{name}.toml").is_file()
        assert sc.preset_path(name).is_file()
    assert all(desc for _, desc in list_presets())


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_loads_and_names_itself(name):
    s = load_scenario(name)
    assert s.name == name
    assert s.description == dict(list_presets())[name]


def test_field_study_preset():
    s = load_scenario("field-study")
    assert s.mode == "scripted" and s.trajectory.kind == "field-study"
    assert s.robots.count == 3 and s.robots.dimension == 3
    assert s.robots.ids == (24, 25, 26)
    assert 300 <= s.duration_s <= 400 and s.loop_rate_hz == 10.0
    assert s.robots.loop_phase == "random"
    assert s.estimator.kind == "none"
    assert (s.traffic.alg, s.traffic.rob, s.traffic.lej, s.traffic.tel) == (True,) * 4
    stack = s.radio.stack
    assert (stack.payload_budget_bytes, stack.buffer_header_bytes) == (190, 4)
    assert (stack.per_message_overhead_bytes, stack.max_frame_bytes) == (2, 250)
    assert stack.queue_limit == 0 and stack.min_frame_interval_s == 0.1
    assert s.neighbors.purge == "periodic" and s.neighbors.purge_period_s == 20.0
    ch = s.radio.channel
    assert ch.kind == "gilbert_elliott" and ch.preset == "xbee868"
    assert ch.gilbert_elliott_base == "log_distance"
    preset = radio_channel.xbee868()
    # The preset's numbers come from swarmlink.radio (one source of truth); the field
    # calibration adds lumped loss on top and bursty per-link fading.
    assert ch.tx_power_dbm == preset.channel.tx_power_dbm
    assert ch.sensitivity_dbm == preset.channel.sensitivity_dbm
    assert ch.path_loss_exponent == preset.channel.path_loss_exponent
    assert ch.extra_loss_db == preset.channel.extra_loss_db + 10.0
    assert ch.bit_rate_bps == preset.latency.rf_data_rate_bps
    assert 0 < ch.p_good_to_bad < ch.p_bad_to_good
    assert s.logging.field_logs and s.logging.rosbuzz_log


def test_channel_preset_fills_only_what_is_not_given():
    s = load_scenario("field-study", ["radio.channel.shadowing_sigma_db=8"])
    assert s.radio.channel.shadowing_sigma_db == 8.0
    assert s.radio.channel.tx_power_dbm == radio_channel.xbee868().channel.tx_power_dbm
    plain = load_scenario(None, ["radio.channel.kind=log_distance"])
    assert plain.radio.channel.tx_power_dbm == 0.0  # no preset, generic defaults
    with pytest.raises(ValueError, match="unknown radio preset"):
        sc.channel_preset_fields("nope")


def test_ghedini_preset():
    s = load_scenario("ghedini-2017")
    assert s.mode == "law" and s.robots.count == 20
    assert (s.law.sigma, s.law.psi, s.law.zeta) == (2.0, 1.0, 1.0)
    assert (s.law.comm_range_m, s.law.edge_weight, s.law.epsilon) == (16.0, 0.2, 0.2)
    assert s.robots.arena_m == (50.0, 50.0)
    assert s.radio.channel.kind == "ideal" and s.estimator.kind == "flooded_state"
    assert 30 <= s.duration_s <= 120
    np.testing.assert_array_equal(initial_positions(s), ghedini_layout(1))
    s3 = load_scenario("ghedini-2017", ["robots.ghedini_network=3"])
    np.testing.assert_array_equal(initial_positions(s3), ghedini_layout(3))


def test_khepera_preset_starts_connected():
    s = load_scenario("khepera-lab")
    assert s.robots.count == 8
    assert s.failures.kind == "exponential" and s.failures.target_fraction is not None
    assert s.radio.channel.kind == "bernoulli" and s.radio.channel.loss_prob == 0.1
    pos = initial_positions(s)
    assert pos.shape == (8, 2)
    assert np.all((pos >= 0) & (pos <= np.array(s.robots.arena_m)))
    assert connected_components(range_edges(pos, s.law.comm_range_m))[0] == 1


def test_large_swarm_preset_connected_and_10000_variant_validates():
    s = load_scenario("large-swarm")
    assert s.robots.count == 1000 and s.estimator.kind == "pi_consensus"
    assert s.radio.channel.kind in ("bernoulli", "log_distance")
    assert s.radio.channel.kind != "bernoulli" or s.radio.channel.loss_prob > 0
    pos = initial_positions(s)
    assert connected_components(range_edges(pos, s.law.comm_range_m))[0] == 1
    # 10 000 robots in the same arena have ≈ 166 neighbours each: the law's 2-hop tables
    # (N·d² entries) need ~40 GB, more than the default memory guard allows.
    with pytest.raises(ScenarioError, match=re.escape("mostly 2-hop tables of u_r")):
        load_scenario("large-swarm", ["robots.count=10000"])
    big = load_scenario("large-swarm", ["robots.count=10000", "law.psi=0"])
    assert big.robots.count == 10000
    assert load_scenario("large-swarm", ["robots.count=10000", "limits.max_memory_gib=64"])


# ------------------------------------------------------------------------ overrides


def test_overrides_parse_toml_literals_else_strings():
    s = load_scenario(
        None,
        [
            "robots.count=10",
            "radio.channel.kind=ideal",
            "law.threshold=0.3",
            "robots.arena_m=[100, 80]",
            'name="quoted.name"',
            "description=plain words here",
            "traffic.alg=true",
            "robots.count=12",  # later wins
        ],
    )
    assert s.robots.count == 12
    assert s.radio.channel.kind == "ideal"
    assert s.law.threshold == 0.3
    assert s.robots.arena_m == (100.0, 80.0)
    assert s.name == "quoted.name" and s.description == "plain words here"
    assert s.traffic.alg is True


def test_apply_overrides_to_a_scenario():
    s = load_scenario("ghedini-2017")
    t = apply_overrides(s, ["law.sigma=0.5", "seed=7"])
    assert (t.law.sigma, t.seed) == (0.5, 7)
    assert t.robots == s.robots


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["robots.count=-3"], "robots.count = -3: must be ≥ 1"),
        (
            ["radio.channel.kind=foo"],
            "radio.channel.kind = 'foo': must be one of ideal, bernoulli, log_distance, "
            "gilbert_elliott",
        ),
        (["law.sigmaa=1"], "law.sigmaa: unknown field (did you mean sigma?)"),
        (["lw.sigma=1"], "lw: unknown field (did you mean law?)"),
        (["law.threshold=1.5"], "law.threshold = 1.5: must be 'stochastic' or a number in [0, 1]"),
        (["law.threshold=maybe"], "law.threshold = 'maybe': must be 'stochastic' or a number"),
        (["law.a=1"], "law.a = 1.0: must be > b = 2.0"),
        (["robots.count=2.5"], "robots.count = 2.5: must be an integer"),
        (["robots.dimension=4"], "robots.dimension = 4: must be one of 2, 3"),
        (["robots.arena_m=[1]"], "robots.arena_m = [1]: must have at least 2 entries"),
        (["robots.arena_m=[1, -2]"], "robots.arena_m = [1, -2]: every arena side"),
        (["traffic.alg=maybe"], "traffic.alg = 'maybe': must be true or false"),
        (["robots=3"], "robots = 3: must be a table"),
        (["robots.ids=[3, 3, 4]"], "robots.ids = [3, 3, 4]: must be unique (repeated: 3)"),
        (["robots.count=3", "robots.ids=[1, 2]"], "robots.ids: has 2 entries but count = 3"),
        (["robots.count=3", "robots.ids=[3, 2, 1]"], "robots.ids = [3, 2, 1]: must be listed"),
        (["robots.positions=[[0, 0]]"], "robots.positions: given but init = 'uniform'"),
        (
            ["robots.count=2", "robots.init=explicit", "robots.positions=[[0, 0]]"],
            "robots.positions: has 1 entries but count = 2",
        ),
        (
            ["robots.count=1", "robots.init=explicit", "robots.positions=[[0, 0, 0]]"],
            "robots.positions[0] = [0.0, 0.0, 0.0]: must have 2 coordinates",
        ),
        (["robots.init=explicit"], "robots.positions: required when init = 'explicit'"),
        (["robots.count=8", "robots.init=ghedini"], "robots.count = 8: init = 'ghedini'"),
        (
            ["robots.init=grid", "robots.spacing_m=20"],
            "robots.spacing_m = 20.0: a 5 × 4 grid spans 80 × 60 m",
        ),
        (["robots.arena_m=[1, 2, 3]"], "robots.arena_m = [1.0, 2.0, 3.0]: has a depth"),
        (["robots.geo_origin=[95, 0]"], "robots.geo_origin = [95, 0]: must be [latitude"),
        (["failures.kind=exponential"], "failures.mean_time_s: kind = 'exponential' needs"),
        (["failures.kind=scheduled"], "failures.schedule: kind = 'scheduled' needs"),
        (["failures.schedule=[[1, 2, 3]]"], "failures.schedule[0] = [1, 2, 3]: must have at most"),
        (["failures.schedule=[[25, 1.0]]"], "failures.schedule[0]: robot index 25 out of range"),
        (
            ["failures.schedule=[[1, 1.0], [1, 2.0]]"],
            "failures.schedule = [[1, 1.0], [1, 2.0]]: entry 1: robot 1 is scheduled twice",
        ),
        (
            ["failures.kind=targeted", "failures.targeted_count=21"],
            "failures.targeted_count = 21: more than robots.count = 20",
        ),
        (["estimator.kind=none"], "estimator.kind = 'none': only valid with mode = 'scripted'"),
        (
            ["estimator.power_iteration.gamma=-1"],
            "estimator.power_iteration.gamma = -1: must be 'auto' or a number > 0",
        ),
        (
            ["estimator.power_iteration.flood_wait_steps=80"],
            "estimator.power_iteration.flood_wait_steps = 80: must be < mean_correction_period",
        ),
        (["radio.stack.payload_budget_bytes=6"], "radio.stack.payload_budget_bytes = 6: must"),
        (["radio.channel.loss_prob=1.5"], "radio.channel.loss_prob = 1.5: must be ≤ 1"),
        (["duration_s=0.01"], "duration_s = 0.01: shorter than one loop period"),
        (["law.edge_weight=1"], "law.edge_weight = 1: must be < 1"),
        (["trajectory.keyframe_times_s=[0, 0]"], "trajectory.keyframe_times_s = [0.0, 0.0]"),
        (
            ["trajectory.kind=waypoints", "trajectory.keyframe_times_s=[0]"],
            "trajectory.keyframes_m: has 0 keyframes but keyframe_times_s has 1 times",
        ),
        (
            [
                "robots.count=2",
                "trajectory.kind=waypoints",
                "trajectory.keyframe_times_s=[0]",
                "trajectory.keyframes_m=[[[0, 0]]]",
            ],
            "trajectory.keyframes_m[0]: has 1 positions but robots.count = 2",
        ),
        (
            ["mode=scripted", "trajectory.kind=field-study", "robots.count=9"],
            "robots.count = 9: the field-study trajectory choreographs at most 8 robots",
        ),
        (["seed=-1"], "seed = -1: must be ≥ 0"),
        (["foo=1"], "foo: unknown field (allowed: name, description, seed"),
    ],
)
def test_errors_name_path_value_and_what_is_allowed(overrides, message):
    with pytest.raises(ScenarioError) as info:
        load_scenario(None, overrides)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(message), text


def test_several_errors_share_one_line():
    with pytest.raises(ScenarioError) as info:
        load_scenario(None, ["robots.count=-3", "law.sigma=-1"])
    assert "\n" not in str(info.value)
    assert info.value.problems == (
        "robots.count = -3: must be ≥ 1",
        "law.sigma = -1: must be ≥ 0",
    )
    assert str(info.value) == "; ".join(info.value.problems)


def test_override_syntax_errors():
    with pytest.raises(ScenarioError, match="expected key=value"):
        load_scenario(None, ["robots.count"])
    with pytest.raises(ScenarioError, match="expected key=value"):
        load_scenario(None, ["robots..count=3"])
    with pytest.raises(ScenarioError, match=re.escape("robots.count is a value, not a table")):
        load_scenario("ghedini-2017", ["robots.count.x=1"])
    with pytest.raises(
        ScenarioError, match=re.escape("robots.count = {'x': 1}: must be an integer")
    ):
        load_scenario(None, ["robots.count.x=1"])


def test_source_errors(tmp_path: Path):
    with pytest.raises(ScenarioError, match="no such file and no preset") as info:
        load_scenario("field-studdy")
    assert "field-study" in str(info.value)  # lists the presets
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError, match=re.escape("bad.toml: invalid TOML")) as info:
        load_scenario(bad)
    assert "\n" not in str(info.value)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[robots]\ncount = 0\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(wrong)
    assert str(info.value) == "robots.count = 0: must be ≥ 1"
    assert info.value.source == str(wrong)
    with pytest.raises(ScenarioError, match="unknown preset"):
        sc.preset_path("../etc")


# ------------------------------------------------------------------ TOML round trip


@pytest.mark.parametrize("name", PRESETS)
def test_presets_round_trip_through_toml(name, tmp_path: Path):
    s = load_scenario(name)
    text = scenario_to_toml(s)
    assert scenario_from_dict(tomllib.loads(text)) == s
    path = tmp_path / "resolved.toml"
    path.write_text(text, encoding="utf-8")
    assert load_scenario(path) == s


def test_round_trip_of_nested_arrays_and_optionals():
    s = load_scenario(
        None,
        [
            "mode=scripted",
            "robots.count=2",
            "robots.init=explicit",
            "robots.positions=[[0, 1.5], [2, 3]]",
            "robots.init_seed=5",
            "trajectory.kind=waypoints",
            "trajectory.keyframe_times_s=[0, 10]",
            "trajectory.keyframes_m=[[[0, 0], [1, 1]], [[5, 5], [6, 6]]]",
            "failures.kind=scheduled",
            "failures.schedule=[[1, 12.5]]",
            "radio.channel.comm_range_m=20",
        ],
    )
    assert scenario_from_dict(tomllib.loads(scenario_to_toml(s))) == s


text_st = st.text(
    alphabet=st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp")),
    max_size=30,
)
name_st = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", fullmatch=True)


@settings(max_examples=100, deadline=None)
@given(
    name=name_st,
    description=text_st,
    seed=st.integers(0, 2**63 - 1),
    duration=st.floats(0.1, 1e5, allow_nan=False),
    threshold=st.one_of(st.just("stochastic"), st.floats(0.0, 1.0)),
    sigma=st.floats(0.0, 1e6),
    origin=st.tuples(st.floats(-80, 80), st.floats(-180, 180)),
)
def test_round_trip_is_exact_for_any_strings_and_floats(
    name, description, seed, duration, threshold, sigma, origin
):
    s = scenario_from_dict(
        {
            "name": name,
            "description": description,
            "seed": seed,
            "duration_s": duration,
            "law": {"threshold": threshold, "sigma": sigma},
            "robots": {"geo_origin": list(origin)},
        }
    )
    text = scenario_to_toml(s)
    assert scenario_from_dict(tomllib.loads(text)) == s


def test_toml_writer_rejects_unknown_types():
    with pytest.raises(TypeError):
        sc._toml_value(object())
    assert sc._toml_value(float("inf")) == "inf"
    assert sc._toml_value('a"b\\c\n\x01\x7f') == '"a\\"b\\\\c\\n\\u0001\\u007f"'


# ---------------------------------------------------------------- initial layouts


def test_uniform_layout_is_seeded_and_inside_the_arena():
    a = initial_positions(load_scenario(None, ["seed=3", "robots.arena_m=[30, 20]"]))
    b = initial_positions(load_scenario(None, ["seed=3", "robots.arena_m=[30, 20]"]))
    c = initial_positions(load_scenario(None, ["seed=4", "robots.arena_m=[30, 20]"]))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (20, 2)
    assert np.all((a >= 0) & (a <= [30.0, 20.0]))
    # init_seed decouples the layout from the master seed.
    d = initial_positions(load_scenario(None, ["seed=9", "robots.init_seed=3"]))
    e = initial_positions(load_scenario(None, ["seed=3"]))
    np.testing.assert_array_equal(d, e)


def test_uniform_3d_and_altitude():
    flat = initial_positions(load_scenario(None, ["robots.dimension=3", "robots.altitude_m=7"]))
    assert flat.shape == (20, 3) and np.all(flat[:, 2] == 7.0)
    deep = initial_positions(
        load_scenario(None, ["robots.dimension=3", "robots.arena_m=[10, 10, 4]"])
    )
    assert np.all((deep[:, 2] >= 0) & (deep[:, 2] <= 4))


def test_grid_layout_is_centred_row_major():
    s = load_scenario(None, ["robots.count=5", "robots.init=grid", "robots.spacing_m=2"])
    pos = initial_positions(s)
    assert sc.grid_shape(5) == (3, 2)
    expected = np.array([[23, 24], [25, 24], [27, 24], [23, 26], [25, 26]], dtype=float)
    np.testing.assert_allclose(pos, expected)


def test_explicit_layout():
    s = load_scenario(
        None, ["robots.count=2", "robots.init=explicit", "robots.positions=[[1, 2], [3, 4]]"]
    )
    np.testing.assert_array_equal(initial_positions(s), [[1.0, 2.0], [3.0, 4.0]])


def test_require_connected_redraws_and_fails_clearly():
    s = load_scenario(
        None,
        ["robots.count=12", "robots.require_connected=true", "law.comm_range_m=20", "seed=1"],
    )
    pos = initial_positions(s)
    assert connected_components(range_edges(pos, 20.0))[0] == 1
    hopeless = load_scenario(
        None,
        ["robots.count=3", "robots.require_connected=true", "robots.arena_m=[1e5, 1e5]"],
    )
    with pytest.raises(ScenarioError, match="no connected uniform layout"):
        initial_positions(hopeless)


def test_stream_rng_is_reproducible_and_independent():
    a = stream_rng(5, "init").random(4)
    np.testing.assert_array_equal(a, stream_rng(5, "init").random(4))
    assert not np.array_equal(a, stream_rng(5, "failures").random(4))
    assert not np.array_equal(a, stream_rng(6, "init").random(4))


# -------------------------------------------------------------- reference document


def test_committed_reference_is_up_to_date():
    committed = sc.reference_path().read_text(encoding="utf-8")
    assert committed == sc.scenario_reference_markdown(), (
        "SCENARIOS.md is stale: run python -c 'from swarmlink.sim.scenario import *; "
        "write_scenario_reference()'"
    )


def test_reference_lists_every_field_and_preset():
    text = sc.scenario_reference_markdown()
    for prefix, name, _ in _leaf_fields():
        path = f"{prefix}.{name}" if prefix else name
        assert f"| `{path}` |" in text
    for name in PRESETS:
        assert f"| `{name}` |" in text


def _is_numeric(annotation) -> bool:
    if annotation is bool:
        return False
    if annotation in (int, float):
        return True
    if get_origin(annotation) is not None and str(get_origin(annotation)) == "typing.Literal":
        return any(
            isinstance(v, int | float) and not isinstance(v, bool) for v in get_args(annotation)
        )
    return any(_is_numeric(arg) for arg in get_args(annotation))


def test_every_field_has_a_description_and_numeric_fields_a_unit():
    undocumented, unitless = [], []
    for prefix, name, info in _leaf_fields():
        path = f"{prefix}.{name}" if prefix else name
        unit, meaning = sc._unit_and_meaning(info.description)
        if len(meaning) < 8:
            undocumented.append(path)
        if _is_numeric(info.annotation) and not unit:
            unitless.append(path)
    assert not undocumented, f"fields without a description: {undocumented}"
    assert not unitless, f"numeric fields without a [unit]: {unitless}"


def test_every_section_is_strict_and_frozen():
    def sections(model: type[BaseModel]):
        yield model
        for info in model.model_fields.values():
            sub = sc._unwrap_model(info.annotation)
            if sub is not None:
                yield from sections(sub)

    for model in sections(Scenario):
        assert model.model_config.get("extra") == "forbid", model.__name__
        assert model.model_config.get("frozen") is True, model.__name__
        assert model.__doc__, model.__name__


# ------------------------------------------------------- bad input (issue 8)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["robots.count=true"], "robots.count = true: must be a number, not true/false"),
        (["robots.arena_m=[true, 5]"], "robots.arena_m = [true, 5]: must be a number"),
        (["duration_s=inf"], "duration_s = inf: must be finite"),
        (["loop_rate_hz=inf"], "loop_rate_hz = inf: must be finite"),
        (["neighbors.purge_period_s=inf"], "neighbors.purge_period_s = inf: must be finite"),
        (["law.comm_range_m=inf"], "law.comm_range_m = inf: must be finite"),
        (["law.sigma=inf"], "law.sigma = inf: must be finite"),
        (["radio.channel.tx_power_dbm=nan"], "radio.channel.tx_power_dbm = nan: must be finite"),
        (["estimator.pi_consensus.kp=inf"], "estimator.pi_consensus.kp = inf: must be finite"),
        (["neighbors.position_noise_m=inf"], "neighbors.position_noise_m = inf: must be finite"),
        (["robots.arena_m=[inf, 5]"], "robots.arena_m[0] = inf: must be finite"),
        (["failures.schedule=[[1, nan]]"], "failures.schedule[0][1] = nan: must be finite"),
        (
            ["robots.count=1000000000"],
            "robots.count = 1000000000: must be ≤ 1e6 (a million robots",
        ),
        (
            ["loop_rate_hz=1e9"],
            "loop_rate_hz = 1000000000.0: must be ≤ 1000 (a control loop faster",
        ),
        (["duration_s=1e7"], "duration_s = 10000000.0: must be ≤ 1e6 (10⁶ s ≈ 11.6 days"),
        (["law.comm_range_m=1e6"], "law.comm_range_m = 1000000.0: must be ≤ 1e5 (100 km"),
        (["law.sigma=1e7"], "law.sigma = 10000000.0: must be ≤ 1e6 (a gain above 10⁶"),
        (["radio.stack.payload_budget_bytes=70000"], "radio.stack.payload_budget_bytes = 70000"),
        (["radio.channel.tx_power_dbm=61"], "radio.channel.tx_power_dbm = 61: must be ≤ 60"),
        (["radio.channel.tx_power_dbm=-51"], "radio.channel.tx_power_dbm = -51: must be ≥ -50"),
        (["seed=9223372036854775808"], "seed = 9223372036854775808: must be ≤ 9223372036854775807"),
        (["estimator.pi_consensus.kp=1e6"], "estimator.pi_consensus.step_h = 0.01: h·(γ + 2·K_P)"),
        (["estimator.pi_consensus.ki=1e3"], "estimator.pi_consensus.ki = 1000.0: 4·h·K_I²"),
        (["traffic.stigmergy_bytes=0"], "traffic.stigmergy_bytes = 0: must be ≥ 1"),
        (["law.below_epsilon_gain=0"], "law.below_epsilon_gain = 0: must be > 0"),
        (
            ["radio.stack.frame_header_bytes=245"],
            "radio.stack.max_frame_bytes = 250: leaves 4 bytes after the 1-byte margin and "
            "frame_header_bytes = 245",
        ),
        (["name=../../x"], "name = '../../x': must be 1–64 letters, digits"),
        (["name=/abs/path"], "name = '/abs/path': must be 1–64"),
        (["name=.."], "name = '..': must be 1–64"),
        (['name=""'], "name = '': must be 1–64"),
        (['description="two\\nlines"'], 'description = "two\\nlines": must be one line'),
        ([f'description="{"x" * 301}"'], "description = 'xxxx"),
        (["mode=script", "script=foo"], "script = 'foo': must be 'path/to/file.py:ClassName'"),
        (["mode=script", "script=a/b:C"], "script = 'a/b:C': 'a/b' is neither a .py file"),
        (["mode=script", "script=x.py:1C"], "script = 'x.py:1C': must be 'path/to/file.py"),
        (
            ["robots.count=2", "robots.ids=[1, 2000000]"],
            "robots.ids = [1, 2000000]: the law program keys 2-hop reports",
        ),
        (
            ["robots.v_max_mps=1000", "duration_s=1e6"],
            "robots.geo_origin = [29.067899, -13.662235]: the robots can get 1e6 km",
        ),
    ],
)
def test_bad_values_are_refused_with_the_reason(overrides, message):
    with pytest.raises(ScenarioError) as info:
        load_scenario(None, overrides)
    text = str(info.value)
    assert "\n" not in text and text.isprintable(), text
    assert text.startswith(message), text


def test_booleans_only_where_a_field_is_boolean():
    s = load_scenario(None, ["estimator.oracle.graph=true", "traffic.alg=true"])
    assert s.estimator.oracle.graph == "true" and s.traffic.alg is True
    assert load_scenario(None, ["estimator.oracle.graph=false"]).estimator.oracle.graph == (
        "believed"
    )
    with pytest.raises(ScenarioError, match="must be a number, not true/false"):
        load_scenario(None, ["robots.ids=[true]", "robots.count=1"])
    with pytest.raises(
        ScenarioError, match=re.escape("law.threshold = true: must be 'stochastic'")
    ):
        load_scenario(None, ["law.threshold=true"])


def test_every_bound_names_its_reason_in_the_reference():
    text = sc.scenario_reference_markdown()
    assert "| `loop_rate_hz` | `10.0` | Hz | number ≥ 1e-3, ≤ 1000 (a control loop" in text
    assert "| `limits.max_robot_steps` |" in text and "| `limits.max_memory_gib` |" in text


def test_unreadable_sources_give_one_line(tmp_path: Path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ScenarioError, match=re.escape("binary.toml: not a UTF-8 text file")):
        load_scenario(binary)
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('description = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(ScenarioError, match="not a UTF-8 text file"):
        load_scenario(latin1)
    with pytest.raises(ScenarioError, match="is a directory, not a scenario file"):
        load_scenario(tmp_path)
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(str(tmp_path))
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ScenarioError, match=re.escape("deep.toml: invalid TOML")):
        load_scenario(deep)
    with pytest.raises(ScenarioError, match="the value must be on one line"):
        load_scenario(None, ["seed=1\n[robots]\ncount = 3"])
    with pytest.raises(ScenarioError, match="nested too deeply"):
        load_scenario(None, ["robots.arena_m=" + "[" * 5000 + "]" * 5000])
    with pytest.raises(ScenarioError, match=re.escape("bad\\x00name.toml: no such scenario file")):
        load_scenario("bad\x00name.toml")


# ------------------------------------------------------------------ limits


def test_work_limit_refuses_long_runs_and_can_be_raised_or_switched_off():
    over = ["robots.count=1000", "duration_s=1e6", "loop_rate_hz=10", "law.psi=0"]
    over += ["robots.arena_m=[1000, 1000]"]
    with pytest.raises(ScenarioError) as info:
        load_scenario(None, over)
    text = str(info.value)
    assert text.startswith(
        "robots.count × steps = 1000 × 10000000 = 1e10 robot-steps: more than "
        "limits.max_robot_steps = 1e9"
    ), text
    assert "--set limits.max_robot_steps=10000000000" in text
    assert load_scenario(None, [*over, "limits.max_robot_steps=10000000000"]).n_steps == 10**7
    assert load_scenario(None, [*over, "limits.max_robot_steps=0"]).limits.max_robot_steps == 0
    # The default allows 1000 robots for 10⁶ steps (a 1000-robot 60 s run is 6·10⁵).
    assert load_scenario(None, [*over, "duration_s=1e5"]).n_steps == 10**6


def test_memory_limit_names_the_estimate_and_the_override():
    with pytest.raises(ScenarioError) as info:
        load_scenario("ghedini-2017", ["robots.count=1000", "robots.init=uniform"])
    text = str(info.value)
    assert "the run needs an estimated" in text and "flooded_state" in text, text
    assert "limits.max_memory_gib = 8" in text and "--set limits.max_memory_gib=" in text
    need = int(text.split("--set limits.max_memory_gib=")[1].split(" ")[0])
    ok = load_scenario(
        "ghedini-2017",
        ["robots.count=1000", "robots.init=uniform", f"limits.max_memory_gib={need}"],
    )
    assert sum(sc.estimate_memory(ok).values()) / 2**30 <= need
    # Every preset fits the default comfortably.
    for name in PRESETS:
        assert sum(sc.estimate_memory(load_scenario(name)).values()) < 2**30


def test_memory_estimate_grows_with_the_estimators_tables():
    def gib(*overrides):
        s = load_scenario(
            None, ["robots.count=400", "law.psi=0", "limits.max_memory_gib=0", *overrides]
        )
        return sum(sc.estimate_memory(s).values()) / 2**30

    pi = gib("estimator.kind=pi_consensus")
    power = gib("estimator.kind=power_iteration")
    flooded = gib("estimator.kind=flooded_state")
    assert pi < power < flooded
    assert flooded > 3  # 400³ × 56 B: one believed 400-node graph decomposed per robot


# ------------------------------------------------------------- stack wiring


def _frames(overrides, steps=3):
    from swarmlink.sim.build import build_engine

    engine = build_engine(load_scenario("ghedini-2017", ["duration_s=1", *overrides]))
    records = [engine.step() for _ in range(steps)]
    return engine, records


def test_stack_header_fields_reach_the_stack():
    base, base_recs = _frames([])
    assert base.stack_config.packet_header_bytes == 40  # the codec's PACKET_HEADER_BYTES
    assert (base.stack_config.buffer_header_bytes, base.stack_config.message_overhead_bytes) == (
        4,
        2,
    )
    big, big_recs = _frames(
        [
            "radio.stack.frame_header_bytes=56",
            "radio.stack.buffer_header_bytes=10",
            "radio.stack.per_message_overhead_bytes=4",
        ]
    )
    cfg = big.stack_config
    assert (cfg.packet_header_bytes, cfg.buffer_header_bytes, cfg.message_overhead_bytes) == (
        56,
        10,
        4,
    )
    for rb, rg in zip(base_recs, big_recs, strict=True):
        sent = rb.pack.transmitted
        # frame = header + payload; payload = buffer header + Σ(size + overhead).
        assert np.array_equal(rb.pack.frame_bytes[sent], 40 + rb.pack.payload_bytes[sent])
        assert np.array_equal(rg.pack.frame_bytes[sent], 56 + rg.pack.payload_bytes[sent])
        want = 10 + np.bincount(
            rg.pack.sent_owner, weights=rg.pack.sent_size_bytes + 4, minlength=big.n
        )
        assert np.array_equal(rg.pack.payload_bytes[sent], want[sent].astype(np.int64))
    # The law plans for the bigger overheads: its packets still fit and nothing piles up.
    assert all(np.all(r.pack.payload_bytes <= cfg.effective_budget_bytes) for r in big_recs)
    assert all(r.pack.queue_length.max() == 0 for r in big_recs)
    assert int(big_recs[-1].pack.frame_bytes.max()) <= 249


# ----------------------------------------------------------------- scripts


def test_script_loading_errors_are_scenario_errors(tmp_path: Path):
    from swarmlink.sim.build import build_engine

    (tmp_path / "syntax.py").write_text("class A:\n    def step(self, robot)\n        pass\n")
    (tmp_path / "nostep.py").write_text("class A:\n    def init(self, robot):\n        pass\n")
    (tmp_path / "imports.py").write_text("import no_such_module_xyz\n")
    cases = {
        "nonexistent.py:X": "no such file",
        str(ROOT / "examples/max_flood.py") + ":NoSuchClass": "has no 'NoSuchClass'",
        f"{tmp_path / 'syntax.py'}:A": "not valid Python, line 2",
        f"{tmp_path / 'nostep.py'}:A": "the class has no step(robot) method",
        f"{tmp_path / 'imports.py'}:A": "cannot import: No module named 'no_such_module_xyz'",
        "no_such_package_xyz:A": "cannot import",
    }
    for spec, reason in cases.items():
        s = load_scenario("ghedini-2017", ["mode=script", f"script={spec!r}".replace("'", '"')])
        with pytest.raises(ScenarioError, match=re.escape(reason)) as info:
            build_engine(s)
        assert "\n" not in str(info.value)


def test_a_script_that_fails_while_running_is_a_script_error(tmp_path: Path):
    from swarmlink.errors import SwarmlinkError
    from swarmlink.sim.run import run_scenario

    (tmp_path / "bad.py").write_text(
        "class Late:\n"
        "    def step(self, robot):\n"
        "        if robot.step_index == 2:\n"
        "            raise KeyError('oops')\n"
        "class Listen:\n"
        "    def init(self, robot):\n"
        "        robot.neighbors.listen('x', self.on)\n"
        "    def on(self, topic, value, rid):\n"
        "        raise RuntimeError('two\\nlines')\n"
        "    def step(self, robot):\n"
        "        robot.neighbors.broadcast('x', 1.0)\n"
        "class Fast:\n"
        "    def step(self, robot):\n"
        "        robot.set_velocity(float('inf'), 0.0)\n"
    )
    expected = {
        "Late": "robot 0 at t = 0.2 s: step raised KeyError: 'oops'",
        "Listen": "the listener of 'x' raised RuntimeError: two lines",
        "Fast": "the velocity must be ≤ 3 finite numbers",
    }
    for name, reason in expected.items():
        spec = f"{tmp_path / 'bad.py'}:{name}"
        s = load_scenario("ghedini-2017", ["mode=script", f'script="{spec}"', "duration_s=1"])
        with pytest.raises(sc.ScriptError) as info:
            run_scenario(s, tmp_path / name, progress=False)
        assert isinstance(info.value, SwarmlinkError)
        text = str(info.value)
        assert text.startswith(f"script {spec}: ") and reason in text, text
        assert "\n" not in text


def test_impossible_require_connected_is_a_scenario_error_from_build():
    from swarmlink.sim.build import build_engine

    s = load_scenario(
        None, ["robots.count=3", "robots.require_connected=true", "robots.arena_m=[1e5, 1e5]"]
    )
    with pytest.raises(ScenarioError, match="no connected uniform layout of 3 robots"):
        build_engine(s)
    assert sc._connected_draws(20) == 1000 and sc._connected_draws(10**6) == 20


def test_component_errors_at_build_are_scenario_errors():
    from swarmlink.sim.build import build_engine

    tiny = load_scenario("ghedini-2017", ["radio.stack.payload_budget_bytes=20"])
    with pytest.raises(ScenarioError, match=r"radio.stack.payload_budget_bytes = 20 .*payload"):
        build_engine(tiny)
    fence = load_scenario("field-study", ["trajectory.geofence_margin_m=1e5"])
    with pytest.raises(
        ScenarioError, match=re.escape("trajectory (kind = 'field-study'): a margin")
    ):
        build_engine(fence)


def test_a_diverging_estimator_is_reported_and_never_logged_as_inf(tmp_path: Path):
    import json
    import warnings

    import pyarrow.parquet as pq

    from swarmlink.errors import SwarmlinkWarning
    from swarmlink.sim.run import run_scenario

    # PI consensus does not tolerate frames that arrive ~3 loop periods late (found by
    # tests/test_fuzz_scenario.py: it used to log λ̂2 = inf and say nothing).
    base = ["robots.count=5", "robots.dimension=3", "robots.arena_m=[50, 50, 10]"]
    base.append("estimator.kind=pi_consensus")
    slow = load_scenario(None, [*base, "duration_s=8", "radio.channel.frame_overhead_s=0.28"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = run_scenario(slow, tmp_path / "slow", progress=False)
    (warning,) = [w.message for w in caught if isinstance(w.message, SwarmlinkWarning)]
    text = str(warning)
    assert text.startswith("estimator.kind = 'pi_consensus' diverged at t = ")
    assert "loop periods" in text and "\n" not in text
    summary = json.loads((tmp_path / "slow" / "summary.json").read_text())
    assert summary["estimator_diverged_robots"] == result.summary["estimator_diverged_robots"]
    assert summary["estimator_diverged_robots"] > 0 and summary["estimator_diverged_at_s"] > 0
    truth = pq.read_table(tmp_path / "slow" / "truth.parquet").to_pandas()
    assert not np.isinf(truth["lambda2_est"]).any()
    late = truth["time_s"] >= summary["estimator_diverged_at_s"]
    assert not truth.loc[late & truth["lambda2_est"].isna(), "estimate_valid"].any()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ok = run_scenario(
            load_scenario(None, [*base, "duration_s=8"]), tmp_path / "ok", progress=False
        )
    assert ok.summary["steps"] == 80 and ok.summary["estimator_diverged_robots"] == 0
    assert not [w for w in caught if isinstance(w.message, SwarmlinkWarning)]
