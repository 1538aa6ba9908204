"""Control-law kernels: u_c, u_r, u_LJ, collision avoidance, goal term, link guard, combined law.

Every kernel is a pure function over edges grouped by receiver (``receiver`` (E,) local
index, per-edge payloads as the receiver perceives/received them). The swarm engine calls
it on all edges at once; one robot calls it on its own star with ``n_receivers=1``.
"""

from swarmlink.law.collision import (
    DEFAULT_COLLISION_RADIUS_M,
    collision_avoidance,
    obstacle_offsets,
)
from swarmlink.law.combined import (
    GHEDINI_PRESETS,
    LawGains,
    SwarmControl,
    combined_control,
    saturate,
    swarm_control,
)
from swarmlink.law.connectivity import (
    DEFAULT_BELOW_EPSILON_GAIN,
    connectivity_control,
    energy_derivative,
    lambda2_gradient,
)
from swarmlink.law.coverage import (
    coverage_control,
    lennard_jones_magnitude,
    lennard_jones_potential,
)
from swarmlink.law.goal import goal_control
from swarmlink.law.guard import link_guard
from swarmlink.law.robustness import (
    RobustnessTerms,
    TwoHopReports,
    oracle_two_hop_reports,
    robustness_control,
)

__all__ = [
    "DEFAULT_BELOW_EPSILON_GAIN",
    "DEFAULT_COLLISION_RADIUS_M",
    "GHEDINI_PRESETS",
    "LawGains",
    "RobustnessTerms",
    "SwarmControl",
    "TwoHopReports",
    "collision_avoidance",
    "combined_control",
    "connectivity_control",
    "coverage_control",
    "energy_derivative",
    "goal_control",
    "lambda2_gradient",
    "lennard_jones_magnitude",
    "lennard_jones_potential",
    "link_guard",
    "obstacle_offsets",
    "oracle_two_hop_reports",
    "robustness_control",
    "saturate",
    "swarm_control",
]
