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
    big = load_scenario("large-swarm", ["robots.count=10000"])
    assert big.robots.count == 10000


# ------------------------------------------------------------------------ overrides


def test_overrides_parse_toml_literals_else_strings():
    s = load_scenario(
        None,
        [
            "robots.count=10",
            "radio.channel.kind=ideal",
            "law.threshold=0.3",
            "robots.arena_m=[100, 80]",
            'name="quoted name"',
            "description=plain words here",
            "traffic.alg=true",
            "robots.count=12",  # later wins
        ],
    )
    assert s.robots.count == 12
    assert s.radio.channel.kind == "ideal"
    assert s.law.threshold == 0.3
    assert s.robots.arena_m == (100.0, 80.0)
    assert s.name == "quoted name" and s.description == "plain words here"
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
            "estimator.power_iteration.flood_wait_steps = 80: must be ≤ mean_correction_period",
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
    alphabet=st.characters(blacklist_categories=("Cs",)),
    max_size=30,
)


@settings(max_examples=100, deadline=None)
@given(
    name=text_st,
    description=text_st,
    seed=st.integers(0, 2**63),
    duration=st.floats(0.1, 1e9, allow_nan=False),
    threshold=st.one_of(st.just("stochastic"), st.floats(0.0, 1.0)),
    sigma=st.floats(0.0, 1e300),
    origin=st.tuples(st.floats(-89, 89), st.floats(-180, 180)),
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
        ["robots.count=3", "robots.require_connected=true", "robots.arena_m=[1e6, 1e6]"],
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
