"""PI-consensus λ2 estimator (Yang et al. 2010, as used by Sabattini et al. 2013; SPEC §4).

Each robot integrates, with forward Euler of step ``h``,

    ẋ_i  = −k1·y1_i − k2·s·(Lx)_i − k3·(y2_i − 1)·x_i
    ẏ_i  = γ(α_i − y_i) − K_P·s·(Ly)_i + K_I·s·(Lw)_i      (α = x for y1, x² for y2)
    ẇ_i  = −K_I·s·(Ly)_i

where ``(Lz)_i = Σ_j a_ij (z_i − z_j)`` uses only 1-hop neighbours' broadcast values.
y1, y2 are PI average-consensus estimates of mean(x) and mean(x²). At equilibrium x is
a Fiedler vector of ``s·L`` with ``‖x‖² = N·y2``, and ``k2·s·λ2 = k3·(1 − y2)``, so

    λ̂2,i = (k3 / (k2·s))·(1 − y2_i),    v̂_i = x_i / sqrt(N·y2_i).

**Gain normalisation.** ``s = 1/D`` with D a bound on the maximum weighted degree, so
``s·L`` has its spectrum in ``[0, 2]`` whatever the graph. The Euler step of each PI
consensus filter is stable only while ``(h·K_I·μ)² < h·γ + h·K_P·μ`` for every eigenvalue
μ of the Laplacian it uses (the complex-root case); for the raw SPEC gains
(k1=6, k2=1, k3=3, γ=25, K_P=K_I=50, h=0.01) that means ``λN < 2.41`` — light Gaussian
weights only; binary A10s graphs reach λN = 9.4 and diverge. With ``s = 1/D``, μ ≤ 2 and
one set of gains serves sparse and dense graphs alike. By default D is learned
decentrally: each robot broadcasts ``D_i = max(own weighted degree, D_j heard)``
(max-consensus; it never decreases). ``degree_bound`` fixes D instead
(``degree_bound=1`` gives the raw SPEC dynamics).

**Speed.** The estimate converges at the rate of its slowest linearised mode, which on
graphs with a small gap λ3 − λ2 mixes the Fiedler competition with the integral state
of the x² filter; the defaults maximise that rate over the A10s graphs under the
stability bounds listed in :class:`PIConsensusParams` (per step ≈ 0.0016 on the median
A10s graph, 3e-5 on the worst). The power iteration converges at ≈ (λ3 − λ2)/γ per step
(0.09 median, 0.009 worst): 60 and 300 times faster, in exchange for its flood.

**Loss.** At the equilibrium every broadcast value is constant, so a held value equals
the fresh one: ``HOLD`` only slows the transient and the estimate stays unbiased. With
``DROP`` the consensus sums ``Σ_i Σ_j a_ij (y_i − y_j)`` stop cancelling (robot i omits
j while j keeps i), the integral states no longer conserve their sum, and y drifts
from the true means: a persistent bias that grows with the loss rate.

N is needed only for the Fiedler-entry read-out: pass ``n_robots``; robots cannot learn
it from this estimator's 1-hop traffic (the power iteration's flood table can).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmlink.estimation.base import (
    Broadcast,
    FloodRecords,
    MissingPolicy,
    NeighborValues,
    per_robot_uniform,
    usable_edges,
)
from swarmlink.graph import segment_sum

__all__ = ["PIConsensus", "PIConsensusParams", "PIConsensusState"]

#: Columns of the per-step message.
MSG_X, MSG_Y1, MSG_Y2, MSG_W1, MSG_W2, MSG_DEGREE_BOUND = range(6)
MSG_WIDTH = 6


@dataclass(frozen=True)
class PIConsensusParams:
    """Gains of :class:`PIConsensus` (time in units of ``h`` per estimator step).

    The defaults (used with the normalised Laplacian ``L/D``) maximise the slowest
    linearised convergence rate over the 50 A10s graphs subject to constraints that make
    them safe on *any* graph, each checked by a test:

    * ``k3/k2 = 2.2 > s·λ2`` (s·λ2 ≤ N/(N−1) ≤ 2, equality for two robots), else y2 < 0;
    * ``k1 > k3`` and ``γ ≥ 1.5·k3``: the mean of x and y1 form a loop
      ``ẋ̄ = k3(1 − y2)x̄ − k1·ȳ1``, ``ẏ1 = γ(x̄ − ȳ1)`` that oscillates unless
      γ, k1 > k3(1 − y2) (faster A10s-tuned gains with γ = 1.5 failed on K10, K5,5, K3);
    * ``(h·K_I·μ)² < h·γ + h·K_P·μ`` for μ ≤ 2 (Euler stability of the PI filter),
      with 20 % margin on K_I.

    Measured (``benchmarks/ESTIMATORS.md``): slow — mean error 41 % at iteration 2000
    and 9 % at 20 000 without loss on A10s (graphs with small λ3 − λ2 sit near the λ3
    saddle for 10⁴–10⁵ steps) — but unbiased under loss with ``HOLD``.

    Attributes:
        k1: gain of the mean-removal term.
        k2: gain of the Laplacian term.
        k3: gain of the norm term; λ̂2 = (k3/k2)·D·(1 − y2).
        gamma: rate at which y tracks the robot's own α.
        kp, ki: proportional and integral consensus gains.
        h: Euler step (per estimator iteration).
        degree_bound: fixed D (the Laplacian is used as L/D); None learns it.
        n_robots: N for :meth:`PIConsensus.fiedler_entry` (None: that read-out errors).
        policy: what to do with a neighbour whose value did not arrive this step.
            ``DROP`` biases the consensus (see the module docs) and is not recommended.
        max_age_steps: oldest held value used under ``HOLD``.
    """

    k1: float = 3.0
    k2: float = 1.2
    k3: float = 2.64
    gamma: float = 4.0
    kp: float = 50.0
    ki: float = 45.0
    h: float = 0.01
    degree_bound: float | None = None
    n_robots: int | None = None
    policy: MissingPolicy = MissingPolicy.HOLD
    max_age_steps: int = 20

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3", "gamma", "kp", "h"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.ki < 0:
            raise ValueError(f"ki must be >= 0, got {self.ki}")
        if self.degree_bound is not None and not self.degree_bound > 0:
            raise ValueError(f"degree_bound must be > 0, got {self.degree_bound}")
        if self.n_robots is not None and self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {self.n_robots}")
        if self.max_age_steps < 0:
            raise ValueError(f"max_age_steps must be >= 0, got {self.max_age_steps}")
        object.__setattr__(self, "policy", MissingPolicy(self.policy))


@dataclass(frozen=True)
class PIConsensusState:
    """Per-robot state; every array has one row per local robot.

    Attributes:
        robot_id: (n,) global ids.
        step: (n,) iterations done.
        x: (n,) the robot's Fiedler-vector entry (scaled so ‖x‖² = N·y2).
        y: (n, 2) consensus estimates of mean(x), mean(x²).
        w: (n, 2) integral states of the two PI consensus filters.
        degree_bound: (n,) D in use (learned or fixed).
    """

    robot_id: NDArray[np.int64]
    step: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    w: NDArray[np.float64]
    degree_bound: NDArray[np.float64]

    @property
    def n_local(self) -> int:
        return int(self.robot_id.size)


class PIConsensus:
    """The PI-consensus estimator (see module docs)."""

    topic = "lambda"
    message_width = MSG_WIDTH

    def __init__(self, params: PIConsensusParams | None = None) -> None:
        self.params = params or PIConsensusParams()

    def init(self, robot_ids: NDArray[np.int64], rng: np.random.Generator) -> PIConsensusState:
        """``x_i ~ U(−1, 1)`` (depends only on the rng draw and the id), ``y = α``, ``w = 0``."""
        ids = np.asarray(robot_ids, dtype=np.int64).ravel()
        if np.unique(ids).size != ids.size:
            raise ValueError("robot_ids must be unique")
        n = ids.size
        x = per_robot_uniform(ids, rng)
        bound = self.params.degree_bound
        return PIConsensusState(
            robot_id=ids,
            step=np.zeros(n, dtype=np.int64),
            x=x,
            y=np.stack([x, x * x], 1),
            w=np.zeros((n, 2)),
            degree_bound=np.full(n, 0.0 if bound is None else float(bound)),
        )

    def outgoing(self, state: PIConsensusState) -> Broadcast:
        """``[x, y1, y2, w1, w2, D]`` per robot; no flood records."""
        values = np.column_stack([state.x, state.y, state.w, state.degree_bound])
        return Broadcast(values, self.topic, FloodRecords.empty(1))

    def step(
        self,
        state: PIConsensusState,
        neighbors: NeighborValues,
        records: FloodRecords | None = None,
    ) -> PIConsensusState:
        """One forward-Euler step from the neighbours' values (records are ignored)."""
        p = self.params
        n = state.n_local
        if neighbors.n_receivers != n:
            raise ValueError(f"neighbors are for {neighbors.n_receivers} robots, state has {n}")
        if neighbors.values.shape[1] != MSG_WIDTH:
            raise ValueError(
                f"PI-consensus messages have {MSG_WIDTH} floats, got {neighbors.values.shape[1]}"
            )
        rec = neighbors.receiver
        known = neighbors.age <= p.max_age_steps
        use = usable_edges(neighbors, p.policy, p.max_age_steps) & known
        w_e = neighbors.weight * use
        vals = neighbors.values

        if p.degree_bound is None:
            degree = segment_sum(neighbors.weight * known, rec, n)
            heard = np.zeros(n)
            if rec.size:
                np.maximum.at(heard, rec, np.where(use, vals[:, MSG_DEGREE_BOUND], 0.0))
            bound = np.maximum(np.maximum(state.degree_bound, degree), heard)
        else:
            bound = state.degree_bound
        s = 1.0 / np.maximum(bound, 1e-12)

        own = np.column_stack([state.x, state.y, state.w])
        diff = own[rec] - vals[:, :5]
        lap = segment_sum(w_e[:, None] * diff, rec, n) * s[:, None]
        lx, ly, lw = lap[:, 0], lap[:, 1:3], lap[:, 3:5]

        x, y, w = state.x, state.y, state.w
        alpha = np.stack([x, x * x], 1)
        dx = -p.k1 * y[:, 0] - p.k2 * lx - p.k3 * (y[:, 1] - 1.0) * x
        dy = p.gamma * (alpha - y) - p.kp * ly + p.ki * lw
        dw = -p.ki * ly
        return PIConsensusState(
            robot_id=state.robot_id,
            step=state.step + 1,
            x=x + p.h * dx,
            y=y + p.h * dy,
            w=w + p.h * dw,
            degree_bound=bound,
        )

    def lambda2(self, state: PIConsensusState) -> NDArray[np.float64]:
        """(n,) ``λ̂2 = (k3/k2)·D·(1 − y2)``."""
        p = self.params
        return (p.k3 / p.k2) * state.degree_bound * (1.0 - state.y[:, 1])

    def fiedler_entry(self, state: PIConsensusState) -> NDArray[np.float64]:
        """(n,) ``v̂ = x / sqrt(N·y2)`` (needs ``params.n_robots``)."""
        return self._fiedler(state.x, state.y[:, 1])

    def neighbor_fiedler(self, neighbors: NeighborValues) -> NDArray[np.float64]:
        """(E,) ``x_j / sqrt(N·y2_j)`` from each neighbour's broadcast values."""
        return self._fiedler(neighbors.values[:, MSG_X], neighbors.values[:, MSG_Y2])

    def _fiedler(self, x: NDArray[np.float64], y2: NDArray[np.float64]) -> NDArray[np.float64]:
        n_robots = self.params.n_robots
        if n_robots is None:
            raise ValueError("PIConsensus.fiedler_entry needs PIConsensusParams.n_robots")
        return x / np.sqrt(n_robots * np.maximum(y2, 1e-12))
