"""Simulation inputs: scenarios (validated TOML), presets, scripted trajectories, failures."""

from swarmlink.sim.failures import (
    alive_at,
    failure_times,
    failure_times_from_scenario,
    most_central_robots,
)
from swarmlink.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    initial_positions,
    list_presets,
    load_scenario,
    scenario_reference_markdown,
    scenario_to_toml,
    stream_rng,
)
from swarmlink.sim.trajectories import (
    KeyframeTrajectory,
    field_study_trajectory,
    trajectory_from_scenario,
)

__all__ = [
    "KeyframeTrajectory",
    "Scenario",
    "ScenarioError",
    "alive_at",
    "apply_overrides",
    "failure_times",
    "failure_times_from_scenario",
    "field_study_trajectory",
    "initial_positions",
    "list_presets",
    "load_scenario",
    "most_central_robots",
    "scenario_reference_markdown",
    "scenario_to_toml",
    "stream_rng",
    "trajectory_from_scenario",
]
