"""Decentralized λ2 / Fiedler-vector estimators (SPEC §4) and the oracle baseline.

Every estimator is a per-robot state machine implementing :class:`Estimator`:
``init(robot_ids, rng)``, ``outgoing(state) -> Broadcast``,
``step(state, neighbors, records) -> state``, ``lambda2(state)``, ``fiedler_entry(state)``
and ``neighbor_fiedler(neighbors)``.
"""

from swarmlink.estimation.base import (
    Broadcast,
    Estimator,
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    per_robot_uniform,
    usable_edges,
)
from swarmlink.estimation.flooded_state import (
    FloodedState,
    FloodedStateParams,
    FloodedStateState,
)
from swarmlink.estimation.oracle import Oracle, OracleParams, OracleState
from swarmlink.estimation.pi_consensus import PIConsensus, PIConsensusParams, PIConsensusState
from swarmlink.estimation.power_iteration import (
    MOVING_SWARM_PARAMS,
    FloodTable,
    PowerIteration,
    PowerIterationParams,
    PowerIterationState,
    PowerReadout,
)

__all__ = [
    "MOVING_SWARM_PARAMS",
    "Broadcast",
    "Estimator",
    "FloodRecords",
    "FloodTable",
    "FloodedState",
    "FloodedStateParams",
    "FloodedStateState",
    "MissingPolicy",
    "NeighborValues",
    "Oracle",
    "OracleParams",
    "OracleState",
    "PIConsensus",
    "PIConsensusParams",
    "PIConsensusState",
    "PowerIteration",
    "PowerIterationParams",
    "PowerIterationState",
    "PowerReadout",
    "per_robot_uniform",
    "usable_edges",
]
