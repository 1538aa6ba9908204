"""PI-consensus λ2 estimator (Yang et al. 2010, as used by Sabattini et al. 2013; SPEC §4).

Each robot integrates, with forward Euler of step ``h``,

    ẋ_i  = −k1·y1_i − k2·s·(Lx)_i − k3·(y2_i − 1)·x_i
    ẏ_i  = γ(α_i − y_i) − K_P·s·(Ly)_i + K_I·s·(Lw)_i      (α = x for y1, x² for y2)
    ẇ_i  = −K_I·s·(Ly)_i

where ``(Lz)_i = Σ_j a_ij (z_i − z_j)`` uses only 1-hop neighbours' broadcast values.
y1, y2 are PI average-consensus estimates of mean(x) and mean(x²). At equilibrium x is
a Fiedler vector of ``s·L`` with ``‖x‖² = N·y2``, and ``k2·s·λ2 = k3·(1 − y2)``, so

    λ̂2,i = (k3 / (k2·s))·(1 − y2_i),    v̂_i = x_i / sqrt(N̂_i·y2_i).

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

**Swarm size N, learned on board (extrema propagation, Baquero et al. 2009).** The
Fiedler read-out needs N, which no robot knows. Each robot draws K = ``count_samples``
i.i.d. Exp(1) variates once (``−log(1 − U)`` of K per-id uniforms,
:func:`~swarmlink.estimation.base.per_robot_uniform`: a robot initialised alone draws
what it draws as a row of the swarm). Every robot keeps, per sample k, the minimum
``m_k`` of its own draw and every ``m_k`` it heard; once the minima have crossed the
swarm every robot holds the global minima, each ~ Exp(N), and

    N̂ = (K − 1) / Σ_k m_k        (unbiased; relative std 1/sqrt(K − 2): 27 % at K = 16).

All robots then hold bit-identical minima, hence the same N̂: its error is one common
factor, so v̂ is the true Fiedler vector scaled by ``sqrt(N/N̂)`` at every robot (the
gradient of λ2 in the control law, quadratic in v̂, by ``N/N̂``: a gain error, not a
direction error). The minima are idempotent: duplicates, held (old) values and any
loss pattern leave them exact, unlike the consensus sums.

*Traffic.* Message: ``[x, y1, y2, w1, w2, D, N̂, packed minimum × c]``
(``message_width = 7 + c``; N̂ is there for :meth:`PIConsensus.neighbor_fiedler`). A
minimum travels as one float32 whose low 8 mantissa bits carry its index k (6 bits, so
K ≤ 64) and the sender's epoch mod 4 (2 bits); draws are truncated to the other 15
mantissa bits once (relative 3e-5), so what is sent is what is stored and a float32
radio (Buzz floats, the law program's compact rows) delivers it bit-exactly. Each
message carries c = ``count_per_message`` of the K minima: a minimum that changed is
sent twice ahead of the others (the one sent longest ago first), the rest go
round-robin, staggered by robot id so neighbours do not all send the same k. K costs no
message width, only state and time (a hop takes up to ≈ K/c steps while many minima
change at once, at an epoch start); each c costs one float: 4 bytes as a compact
float32 row, 14 in a Buzz float table. The default c = 1 gives 8 floats, which is also
the most a 190-byte Buzz packet carries as a float table beside a one-entry 2-hop chunk
(9 do not fit).

*Failures and epochs.* Minima never forget a robot, so they restart every
``epoch_steps`` steps: the epoch counter advances on each robot's own timer and jumps
forward when a neighbour is one epoch ahead (tag difference 1 mod 4; 2 is ambiguous and
ignored), so robots stay within a few steps of each other without a shared clock, and a
robot merges only minima from its own epoch. A new epoch's minima need time to cross
the swarm, so a robot keeps the previous epoch's N̂ until the new epoch has run
``epoch_mature_steps`` (default half an epoch) steps, then follows the new minima. A
failed robot leaves N̂ within ``epoch_steps + epoch_mature_steps`` steps (600 by
default); a joining robot enters the current epoch's minima at once. Before the first
epoch matures N̂ is the running estimate (too small until the minima have crossed the
swarm) and :meth:`PIConsensus.valid` is False.

*Measured* (defaults K = 16, c = 1, epochs of 400 steps maturing after 200;
``tests/test_estimation_pi.py`` checks the first two lines on its graphs)::

    N̂/N, 2600 draws (N = 10, 100, 1000): mean 1.00, std 0.267 (theory 1/sqrt(14));
        |N̂/N − 1| ≤ 20 % in 58 % of swarms, ≤ 50 % in 95 %
    steps until every robot holds the global minima (N̂ within 20 % of its final
    value slightly earlier), worst robot, lossless / 30 % / 50 % Bernoulli loss, HOLD:
        50 A10s graphs (N = 10, diameter 2–6), 3 seeds:  34 / 124 / 181
        random geometric, N = 100, diameter 4:           24 /  26 /  30
        random geometric, N = 1000, diameter 23:         56 /  71 /  79
    K = 8 / 16 / 32: relative std 41 / 27 / 18 %; A10s steps 19 / 34 / 64 lossless,
        73 / 124 / 295 at 30 % loss (K = 32 at 50 % loss needs longer epochs)
    cost: +150 µs per step for 500 robots (+65 % over the λ2 dynamics alone)

**Validity** (:meth:`PIConsensus.valid`). A robot's own estimate is usable for control
when (1) N̂ comes from a matured epoch, (2) y2 > 0, (3) λ̂2 is finite and > 0, and (4)
λ̂2 has settled: every W = ``settle_window_steps`` steps of its own count the robot
compares λ̂2 with its value at the previous checkpoint; settled means that change was
at most ``settle_rel_tol`` (relative) and λ̂2 has stayed that close to the checkpoint
value since. So a robot is valid no earlier than 2W steps after start (and after any
jump of λ̂2, e.g. a topology change or a new degree bound). Settling is not
convergence: an estimate crawling past a saddle (graphs with small λ3 − λ2, see
*Speed*) may look settled. Measured on the 50 A10s graphs without loss (W = 200,
tol = 1 %): a robot is first valid at step ~1800 (median) with error 1.4 %; 6 % of
valid robot-steps have an error above 10 %, nearly all of them saddle plateaus (5.6 %
above 30 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from swarmlink._kernels import COMPILE_MIN_ITEMS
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

#: Columns of the per-step message; ``count_per_message`` packed minima follow from
#: ``MSG_COUNT`` on (see :func:`pack_minima`).
MSG_X, MSG_Y1, MSG_Y2, MSG_W1, MSG_W2, MSG_DEGREE_BOUND, MSG_N_ESTIMATE, MSG_COUNT = range(8)
#: Width of the message without the packed minima.
MSG_HEAD_WIDTH = MSG_COUNT

#: Low mantissa bits of a packed minimum: sample index (6 bits), epoch mod 4 (2 bits).
_SLOT_BITS = 6
_EPOCH_BITS = 2
_TAG_BITS = _SLOT_BITS + _EPOCH_BITS
#: Most samples K a packed minimum can index.
MAX_COUNT_SAMPLES = 1 << _SLOT_BITS
_EPOCH_MOD = 1 << _EPOCH_BITS
_TAG_MASK = np.uint32((1 << _TAG_BITS) - 1)
_EPOCH_MASK_INT = _EPOCH_MOD - 1
_SLOT_FIELD = np.uint32(MAX_COUNT_SAMPLES - 1)
_EPOCH_FIELD = np.uint32(_EPOCH_MASK_INT << _SLOT_BITS)
_ONE_EPOCH = np.uint32(1 << _SLOT_BITS)
#: Range of a stored minimum (normal float32 numbers; Exp(1) draws lie in [0, 37)).
_MIN_SAMPLE, _MAX_SAMPLE = 2.0**-100, 2.0**100
#: Bits of the smallest packed value and the width of the valid range above it: for
#: positive float32 numbers the bit pattern orders like the value, and NaN, ±inf, zero
#: and negatives all fall outside ``[_LOW_BITS, _LOW_BITS + _SPAN_BITS]``.
_LOW_BITS = np.float32(_MIN_SAMPLE).view(np.uint32)
_SPAN_BITS = np.uint32(np.float32(_MAX_SAMPLE).view(np.uint32) - _LOW_BITS + _TAG_MASK)
#: Send-key tiers (module docs): a changed minimum is sent twice ahead of the
#: round-robin; each tier spans ``_TIER`` steps of the key's time field.
_TIER = np.int64(1) << np.int64(40)


def truncate_minimum(values: NDArray[np.float64]) -> NDArray[np.float32]:
    """Values clipped to the stored range, as float32 with the 8 tag bits cleared."""
    v = np.clip(np.asarray(values, dtype=np.float64), _MIN_SAMPLE, _MAX_SAMPLE)
    return (v.astype(np.float32).view(np.uint32) & ~_TAG_MASK).view(np.float32)


def pack_minima(
    minima: NDArray[np.floating], slot: NDArray[np.int64], epoch: NDArray[np.int64]
) -> NDArray[np.float64]:
    """One float per minimum: the minimum (truncated, :func:`truncate_minimum`) with
    ``slot`` and ``epoch mod 4`` in its low mantissa bits; exactly a float32.
    ``epoch`` broadcasts against ``slot``."""
    bits = truncate_minimum(minima).view(np.uint32)
    tag = ((np.asarray(epoch, dtype=np.int64) & _EPOCH_MASK_INT) << _SLOT_BITS) | slot
    return (bits | tag.astype(np.uint32)).view(np.float32).astype(np.float64)


@numba.njit(cache=True)
def _fiedler_rows(values, cx, cy2, cn):  # pragma: no cover - compiled
    """:meth:`PIConsensus._fiedler` of columns ``cx, cy2, cn`` of ``values``, row by row.
    np.maximum's NaN rule kept (a NaN operand gives NaN); sqrt and division are IEEE
    correctly rounded on both routes."""
    out = np.empty(values.shape[0])
    for e in range(values.shape[0]):
        nr = values[e, cn]
        y2 = values[e, cy2]
        nr = nr if (nr >= 1.0 or nr != nr) else 1.0
        y2 = y2 if (y2 >= 1e-12 or y2 != y2) else 1e-12
        out[e] = values[e, cx] / np.sqrt(nr * y2)
    return out


def _decode(
    packed: NDArray[np.float64], n_samples: int
) -> tuple[NDArray[np.uint32], NDArray[np.uint32], NDArray[np.bool_]]:
    """(float32 bits, tag bits, ok) of packed floats (see :func:`unpack_minima`)."""
    with np.errstate(over="ignore", invalid="ignore"):
        bits = np.asarray(packed, dtype=np.float64).astype(np.float32).view(np.uint32)
    ok = (bits - _LOW_BITS) <= _SPAN_BITS
    tag = bits & _TAG_MASK
    if n_samples < MAX_COUNT_SAMPLES:
        ok &= (tag & _SLOT_FIELD) < n_samples
    return bits, tag, ok


def unpack_minima(
    packed: NDArray[np.float64], n_samples: int
) -> tuple[NDArray[np.float32], NDArray[np.uint32], NDArray[np.uint32], NDArray[np.bool_]]:
    """(minimum, slot, epoch mod 4, ok) of packed floats; ``ok`` is False for anything
    :func:`pack_minima` cannot have made (non-positive, non-finite, out of range)."""
    bits, tag, ok = _decode(packed, n_samples)
    slot, epoch = tag & _SLOT_FIELD, tag >> np.uint32(_SLOT_BITS)
    return (bits ^ tag).view(np.float32), slot, epoch, ok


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

    Swarm size (module docs): K = 16 gives N̂ within 27 % (one std) for 2 message
    floats (N̂ and one packed minimum, c = 1) and 3·K numbers of state per robot; epochs
    of 400 steps (40 s at 10 Hz) forget failed robots within 600 steps and leave 200
    steps for the minima to cross the swarm (measured ≤ 124 at 30 % loss, ≤ 181 at 50 %,
    A10s graphs). The settling test uses W = 200 steps and 1 %.

    Attributes:
        k1: gain of the mean-removal term.
        k2: gain of the Laplacian term.
        k3: gain of the norm term; λ̂2 = (k3/k2)·D·(1 − y2).
        gamma: rate at which y tracks the robot's own α.
        kp, ki: proportional and integral consensus gains.
        h: Euler step (per estimator iteration).
        degree_bound: fixed D (the Laplacian is used as L/D); None learns it.
        count_samples: K, Exp(1) samples per robot of the swarm-size estimate (≤ 64).
        count_per_message: c, packed minima per message (1 ≤ c ≤ K); the message has
            ``7 + c`` floats.
        epoch_steps: steps between restarts of the minima (forgets failed robots).
        epoch_mature_steps: steps into an epoch after which its N̂ is used (must exceed
            the steps the minima need to cross the swarm); None: ``epoch_steps // 2``.
        settle_window_steps: W, steps between the settling checkpoints of
            :meth:`PIConsensus.valid`.
        settle_rel_tol: largest relative change of λ̂2 over a window (and since its
            end) that counts as settled.
        n_robots: test/benchmark override: use this N instead of learning it (N̂ is then
            this value and always mature). None (the default, and what the scenario
            builder uses): learn N on board.
        policy: what to do with a neighbour whose value did not arrive this step.
            ``DROP`` biases the consensus (see the module docs) and is not recommended.
            (The minima use every value up to ``max_age_steps`` old under either policy:
            a minimum is idempotent, an old one of the same epoch is still right.)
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
    count_samples: int = 16
    count_per_message: int = 1
    epoch_steps: int = 400
    epoch_mature_steps: int | None = None
    settle_window_steps: int = 200
    settle_rel_tol: float = 0.01
    n_robots: int | None = None
    policy: MissingPolicy = MissingPolicy.HOLD
    max_age_steps: int = 20

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3", "gamma", "kp", "h", "settle_rel_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.ki < 0:
            raise ValueError(f"ki must be >= 0, got {self.ki}")
        if self.degree_bound is not None and not self.degree_bound > 0:
            raise ValueError(f"degree_bound must be > 0, got {self.degree_bound}")
        if not 3 <= self.count_samples <= MAX_COUNT_SAMPLES:
            raise ValueError(
                f"count_samples must be in 3..{MAX_COUNT_SAMPLES}, got {self.count_samples}"
            )
        if not 1 <= self.count_per_message <= self.count_samples:
            raise ValueError(
                f"count_per_message must be in 1..count_samples, got {self.count_per_message}"
            )
        if self.epoch_steps < 2:
            raise ValueError(f"epoch_steps must be >= 2, got {self.epoch_steps}")
        mature = self.epoch_mature_steps
        if mature is not None and not 1 <= mature < self.epoch_steps:
            raise ValueError(f"epoch_mature_steps must be in 1..epoch_steps − 1, got {mature}")
        if self.settle_window_steps < 1:
            raise ValueError(f"settle_window_steps must be >= 1, got {self.settle_window_steps}")
        if self.n_robots is not None and self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {self.n_robots}")
        if self.max_age_steps < 0:
            raise ValueError(f"max_age_steps must be >= 0, got {self.max_age_steps}")
        object.__setattr__(self, "policy", MissingPolicy(self.policy))

    @property
    def mature_steps(self) -> int:
        """Steps into an epoch after which its N̂ is used."""
        if self.epoch_mature_steps is None:
            return self.epoch_steps // 2
        return self.epoch_mature_steps


#: State fields owned by the swarm-size count (:meth:`PIConsensus._count_step`).
_COUNT_FIELDS = (
    "samples",
    "minima",
    "epoch",
    "phase",
    "send_key",
    "sending",
    "outbox",
    "n_running",
    "n_estimate",
    "n_mature",
)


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
        samples: (n, K) float32, the robot's own Exp(1) draws (truncated as sent).
        minima: (n, K) float32, minima of this epoch: own draws and every one heard.
        epoch: (n,) epoch number (restarts of the minima; sent mod 4).
        phase: (n,) steps since the robot entered its epoch.
        send_key: (n, K) send priority of each minimum, smallest first:
            ``(t_k + 2^40·tier_k)·K + k`` with t_k = K + the step at which it was last
            sent (a stagger by robot id in [0, K) at the start) and tier_k = 0 if it
            changed since, 1 if sent once since it changed, 2 otherwise.
        sending: (n, c) samples the next message carries (the c smallest keys).
        outbox: (n, c) those minima packed as sent (:func:`pack_minima`).
        n_running: (n,) ``max(1, (K − 1)/Σ_k m_k)`` of the current minima.
        n_estimate: (n,) N̂ in use (see :meth:`PIConsensus.n_robots_estimate`).
        n_mature: (n,) N̂ comes from a matured epoch (or the ``n_robots`` override).
        lambda_ref: (n,) λ̂2 at the robot's last settling checkpoint (every W steps;
            NaN before the first).
        lambda_held: (n,) at that checkpoint λ̂2 was within ``settle_rel_tol`` of its
            value at the checkpoint before (see :meth:`PIConsensus.valid`).
    """

    robot_id: NDArray[np.int64]
    step: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    w: NDArray[np.float64]
    degree_bound: NDArray[np.float64]
    samples: NDArray[np.float32]
    minima: NDArray[np.float32]
    epoch: NDArray[np.int64]
    phase: NDArray[np.int64]
    send_key: NDArray[np.int64]
    sending: NDArray[np.int64]
    outbox: NDArray[np.float64]
    n_running: NDArray[np.float64]
    n_estimate: NDArray[np.float64]
    n_mature: NDArray[np.bool_]
    lambda_ref: NDArray[np.float64]
    lambda_held: NDArray[np.bool_]

    @property
    def n_local(self) -> int:
        return int(self.robot_id.size)


class PIConsensus:
    """The PI-consensus estimator with an on-board swarm-size estimate (see module docs).

    Message columns: ``[x, y1, y2, w1, w2, D, N̂, packed minimum × c]``
    (``message_width = 7 + c``, 8 by default).
    """

    topic = "lambda"
    message_width = MSG_HEAD_WIDTH + 1

    def __init__(self, params: PIConsensusParams | None = None) -> None:
        self.params = params or PIConsensusParams()
        self.message_width = MSG_HEAD_WIDTH + self.params.count_per_message
        self._row_cache: dict[int, NDArray[np.int64]] = {}

    def init(self, robot_ids: NDArray[np.int64], rng: np.random.Generator) -> PIConsensusState:
        """``x_i ~ U(−1, 1)``, ``y = α``, ``w = 0``; K samples ``−log(1 − U)`` (one rng
        draw each, hashed with the id), minima = own samples, epoch 0."""
        ids = np.asarray(robot_ids, dtype=np.int64).ravel()
        if np.unique(ids).size != ids.size:
            raise ValueError("robot_ids must be unique")
        p = self.params
        n, k, c = ids.size, p.count_samples, p.count_per_message
        x = per_robot_uniform(ids, rng)
        uniform = np.stack([per_robot_uniform(ids, rng, 0.0, 1.0) for _ in range(k)], 1)
        samples = truncate_minimum(-np.log1p(-uniform.reshape(n, k)))
        bound = p.degree_bound
        # All minima are news; ties broken by a round-robin staggered by id: robot i
        # sends samples (i·c) mod K, … first.
        stagger = (np.arange(k)[None, :] - ids[:, None] * c) % k
        send_key = (stagger * k + np.arange(k)).astype(np.int64)
        sending = self._count_slots(send_key)
        epoch = np.zeros(n, dtype=np.int64)
        count = self._estimate_from(samples)
        return PIConsensusState(
            robot_id=ids,
            step=np.zeros(n, dtype=np.int64),
            x=x,
            y=np.stack([x, x * x], 1),
            w=np.zeros((n, 2)),
            degree_bound=np.full(n, 0.0 if bound is None else float(bound)),
            lambda_ref=np.full(n, np.nan),
            lambda_held=np.zeros(n, dtype=bool),
            samples=samples,
            minima=samples.copy(),
            epoch=epoch,
            phase=np.zeros(n, dtype=np.int64),
            send_key=send_key,
            sending=sending,
            outbox=self._pack(samples, sending, epoch),
            n_running=count,
            n_estimate=count if p.n_robots is None else np.full(n, float(p.n_robots)),
            n_mature=np.full(n, p.n_robots is not None),
        )

    def outgoing(self, state: PIConsensusState) -> Broadcast:
        """``[x, y1, y2, w1, w2, D, N̂, packed minima]`` per robot; no flood records."""
        values = np.column_stack(
            [state.x, state.y, state.w, state.degree_bound, state.n_estimate, state.outbox]
        )
        return Broadcast(values, self.topic, FloodRecords.empty(1))

    def step(
        self,
        state: PIConsensusState,
        neighbors: NeighborValues,
        records: FloodRecords | None = None,
    ) -> PIConsensusState:
        """One forward-Euler step and one extrema-propagation step from the neighbours'
        values (records are ignored)."""
        p = self.params
        n = state.n_local
        if neighbors.n_receivers != n:
            raise ValueError(f"neighbors are for {neighbors.n_receivers} robots, state has {n}")
        width = self.message_width
        if neighbors.values.shape[1] != width:
            raise ValueError(
                f"PI-consensus messages have {width} floats, got {neighbors.values.shape[1]}"
            )
        rec = neighbors.receiver
        n_e = rec.size
        if not (
            _is_array(rec, np.int64, (n_e,))
            and _is_array(neighbors.weight, np.float64, (n_e,))
            and _is_array(neighbors.age, np.int64, (n_e,))
            and _is_array(neighbors.values, np.float64, (n_e, width))
            and (n_e == 0 or (0 <= rec.min() and rec.max() < n))
        ):
            return self._step_reference(state, neighbors)
        x, y, w = state.x, state.y, state.w
        bound = state.degree_bound
        known = np.empty(n_e, dtype=bool)
        new_x, new_y, new_w = np.empty(n), np.empty((n, 2)), np.empty((n, 2))
        if p.degree_bound is None:
            bound = np.empty(n)
        # One compiled pass: degree bound, Laplacian sums and the Euler step, with the
        # operations of _step_reference in its order (see _pi_kernel).
        _pi_kernel(
            rec,
            neighbors.weight,
            neighbors.age,
            neighbors.values,
            int(p.max_age_steps),
            MissingPolicy(p.policy) is MissingPolicy.DROP,
            p.degree_bound is None,
            state.degree_bound,
            x,
            y,
            w,
            float(p.k1),
            float(p.k2),
            float(p.k3),
            float(p.gamma),
            float(p.kp),
            float(p.ki),
            float(p.h),
            known,
            bound,
            new_x,
            new_y,
            new_w,
        )
        return self._finish_step(state, neighbors, known, bound, new_x, new_y, new_w)

    def _step_reference(
        self, state: PIConsensusState, neighbors: NeighborValues
    ) -> PIConsensusState:
        """The numpy form of :meth:`step` after its checks: the reference of the
        compiled kernel, and the path for inputs it does not take."""
        p = self.params
        n = state.n_local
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
        new_y = y + p.h * dy
        return self._finish_step(state, neighbors, known, bound, x + p.h * dx, new_y, w + p.h * dw)

    def _finish_step(
        self,
        state: PIConsensusState,
        neighbors: NeighborValues,
        known: NDArray[np.bool_],
        bound: NDArray[np.float64],
        new_x: NDArray[np.float64],
        new_y: NDArray[np.float64],
        new_w: NDArray[np.float64],
    ) -> PIConsensusState:
        """Settling checkpoint, swarm-size step and the new state."""
        p = self.params
        # Settling checkpoint every W steps (of the robot's own count).
        ref, held = state.lambda_ref, state.lambda_held
        check = (state.step + 1) % p.settle_window_steps == 0
        if check.any():
            lam_new = (p.k3 / p.k2) * bound * (1.0 - new_y[:, 1])
            close = np.abs(lam_new - ref) <= p.settle_rel_tol * np.abs(lam_new)
            held = np.where(check, close, held)
            ref = np.where(check, lam_new, ref)

        if p.n_robots is None:
            count = self._count_step(state, neighbors, known)
        else:  # N is given: nothing to learn, the count state stays as initialised
            count = {name: getattr(state, name) for name in _COUNT_FIELDS}
        return PIConsensusState(
            robot_id=state.robot_id,
            step=state.step + 1,
            x=new_x,
            y=new_y,
            w=new_w,
            degree_bound=bound,
            lambda_ref=ref,
            lambda_held=held,
            **count,
        )

    # -- read-outs ------------------------------------------------------------------

    def lambda2(self, state: PIConsensusState) -> NDArray[np.float64]:
        """(n,) ``λ̂2 = (k3/k2)·D·(1 − y2)``."""
        p = self.params
        return (p.k3 / p.k2) * state.degree_bound * (1.0 - state.y[:, 1])

    def diverged(self, state: PIConsensusState) -> NDArray[np.bool_]:
        """(n,) whether the robot's filters have run away: a state entry is no longer
        finite, or |λ̂2| exceeds 10⁶·N̂ (no graph with weights ≤ 1 has λ2 > N). Forward
        Euler is stable for the gains the scenario allows, but not under frames that
        arrive loop periods late; such a robot's estimate is never :meth:`valid`."""
        finite = np.isfinite(state.x) & np.isfinite(state.y).all(axis=1)
        finite &= np.isfinite(state.w).all(axis=1)
        with np.errstate(invalid="ignore", over="ignore"):
            lam = self.lambda2(state)
            far = np.abs(lam) > 1e6 * np.maximum(state.n_estimate, 1.0)
        return ~finite | far | ~np.isfinite(lam)

    def n_robots_estimate(self, state: PIConsensusState) -> NDArray[np.float64]:
        """(n,) N̂ in use: the latest matured epoch's ``max(1, (K − 1)/Σ_k m_k)``;
        before the first epoch matures, that of the minima heard so far (too small
        until they have crossed the swarm; :meth:`valid` is False meanwhile)."""
        return state.n_estimate.copy()

    def valid(self, state: PIConsensusState) -> NDArray[np.bool_]:
        """(n,) whether the robot's own λ̂2 and v̂ are usable for control: N̂ from a
        matured epoch, y2 > 0, λ̂2 finite and > 0, and λ̂2 settled: it moved by at most
        ``settle_rel_tol`` (relative) over the last completed window of W steps and
        since (module docs)."""
        p = self.params
        lam = self.lambda2(state)
        with np.errstate(invalid="ignore"):
            since = np.abs(lam - state.lambda_ref) <= p.settle_rel_tol * np.abs(lam)
            ok = (state.y[:, 1] > 0) & np.isfinite(lam) & (lam > 0)
        return state.n_mature & ok & state.lambda_held & since & ~self.diverged(state)

    def fiedler_entry(self, state: PIConsensusState) -> NDArray[np.float64]:
        """(n,) ``v̂ = x / sqrt(N̂·y2)`` with the robot's own N̂."""
        return self._fiedler(state.x, state.y[:, 1], state.n_estimate)

    def neighbor_fiedler(self, neighbors: NeighborValues) -> NDArray[np.float64]:
        """(E,) ``x_j / sqrt(N̂_j·y2_j)`` from each neighbour's broadcast values."""
        v = neighbors.values
        if v.shape[0] >= COMPILE_MIN_ITEMS and v.ndim == 2 and v.dtype == np.float64:
            # One compiled pass over the rows: the numpy route reads three strided
            # columns and makes four temporaries (~1.5 ms a step at 10 000 robots).
            return _fiedler_rows(v, MSG_X, MSG_Y2, MSG_N_ESTIMATE)
        return self._fiedler(v[:, MSG_X], v[:, MSG_Y2], v[:, MSG_N_ESTIMATE])

    @staticmethod
    def _fiedler(
        x: NDArray[np.float64], y2: NDArray[np.float64], n_robots: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        return x / np.sqrt(np.maximum(n_robots, 1.0) * np.maximum(y2, 1e-12))

    # -- swarm size -----------------------------------------------------------------

    def _rows(self, n: int) -> NDArray[np.int64]:
        """(n, 1) flat offsets ``i·K`` of each robot's row in an (n, K) array."""
        rows = self._row_cache.get(n)
        if rows is None:
            rows = (np.arange(n, dtype=np.int64) * self.params.count_samples)[:, None]
            if len(self._row_cache) > 8:
                self._row_cache.clear()
            self._row_cache[n] = rows
        return rows

    @staticmethod
    def _estimate_from(minima: NDArray[np.float32]) -> NDArray[np.float64]:
        """(n,) ``max(1, (K − 1)/Σ_k m_k)``."""
        k = minima.shape[1]
        return np.maximum((k - 1) / minima.sum(axis=1, dtype=np.float64), 1.0)

    def _pack(
        self, minima: NDArray[np.float32], slots: NDArray[np.int64], epoch: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """(n, c) :func:`pack_minima` of the minima in ``slots`` (already truncated)."""
        picked = minima.reshape(-1)[self._rows(slots.shape[0]) + slots]
        tag = (((epoch & _EPOCH_MASK_INT) << _SLOT_BITS)[:, None] | slots).astype(np.uint32)
        return (picked.view(np.uint32) | tag).view(np.float32).astype(np.float64)

    def _count_slots(self, send_key: NDArray[np.int64]) -> NDArray[np.int64]:
        """(n, c) samples to send: the c smallest keys (distinct), smallest first."""
        c = self.params.count_per_message
        if c == 1:
            return np.argmin(send_key, axis=1)[:, None]
        part = np.argpartition(send_key, c - 1, axis=1)[:, :c]
        order = np.argsort(np.take_along_axis(send_key, part, axis=1), axis=1)
        return np.take_along_axis(part, order, axis=1)

    def _count_step(
        self, state: PIConsensusState, neighbors: NeighborValues, known: NDArray[np.bool_]
    ) -> dict[str, NDArray]:
        """Epoch bookkeeping, minima merge and N̂ for one step (fields of the new state)."""
        p = self.params
        n, k = state.n_local, p.count_samples
        tier = _TIER * k
        # What outgoing(state) sent is now "sent at this step", one tier further back
        # (changed → sent once → round-robin; _NEWS_SENDS = 2).
        key = state.send_key.copy()
        flat_key = key.reshape(-1)
        sent_at = self._rows(n) + state.sending
        back = np.where(flat_key[sent_at] >= tier, 2 * tier, tier)
        flat_key[sent_at] = ((state.step + k) * k)[:, None] + state.sending + back

        # Epoch: own timer, then a jump to a neighbour one epoch ahead. Tags compare
        # as (tag − own epoch << 6) & 0xC0 = ((epoch_j − epoch_i) mod 4) << 6.
        phase = state.phase + 1
        restart = phase >= p.epoch_steps
        rec = neighbors.receiver
        bits, tag, ok = _decode(neighbors.values[:, MSG_COUNT:], k)
        if not known.all():
            ok &= known[:, None]
        own_tag = (((state.epoch + restart) & _EPOCH_MASK_INT) << _SLOT_BITS).astype(np.uint32)
        lag = (tag - own_tag[rec][:, None]) & _EPOCH_FIELD
        ahead = lag == _ONE_EPOCH
        if ahead.any():
            ahead &= ok
            jumped = np.zeros(n, dtype=bool)
            jumped[rec[ahead.any(axis=1)]] = True
            restart = restart | jumped
            lag = (lag - (jumped[rec][:, None] * _ONE_EPOCH).astype(np.uint32)) & _EPOCH_FIELD
        epoch, minima, running = state.epoch, state.minima, state.n_running
        changed = bool(restart.any())
        if changed:
            epoch = epoch + restart
            phase = np.where(restart, 0, phase)
            minima = np.where(restart[:, None], state.samples, minima)
            key = np.where(restart[:, None], key % tier, key)
            flat_key = key.reshape(-1)

        # Merge the minima heard from robots in the same epoch that improve on ours.
        # A malformed slot (≥ K, only in a packet that is not ok) must not index another
        # robot's row, or past the end for the last robot: clamp it (ok slots are < K).
        flat = rec[:, None] * k + np.minimum(tag & _SLOT_FIELD, np.uint32(k - 1))
        heard = np.where(ok & (lag == 0), (bits ^ tag).view(np.float32), np.float32(np.inf))
        better = heard < minima.reshape(-1)[flat]
        if better.any():
            flat, heard = flat[better], heard[better]
            if minima is state.minima:
                minima = minima.copy()
            np.minimum.at(minima.reshape(-1), flat, heard)
            flat_key[flat] %= tier
            changed = True
        if changed:
            running = self._estimate_from(minima)

        mature = phase >= p.mature_steps
        if state.n_mature.all():
            n_estimate, n_mature = np.where(mature, running, state.n_estimate), state.n_mature
        else:
            n_estimate = np.where(mature | ~state.n_mature, running, state.n_estimate)
            n_mature = state.n_mature | mature
        sending = self._count_slots(key)
        return {
            "samples": state.samples,
            "minima": minima,
            "epoch": epoch,
            "phase": phase,
            "send_key": key,
            "sending": sending,
            "outbox": self._pack(minima, sending, epoch),
            "n_running": running,
            "n_estimate": n_estimate,
            "n_mature": n_mature,
        }


def _is_array(a: object, dtype: type, shape: tuple[int, ...]) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape


@numba.njit(cache=True, error_model="numpy")
def _pi_kernel(
    rec,
    weight,
    age,
    vals,
    max_age,
    drop,
    learn_bound,
    old_bound,
    x,
    y,
    w,
    k1,
    k2,
    k3,
    gamma,
    kp,
    ki,
    h,
    known,
    bound,
    new_x,
    new_y,
    new_w,
):  # pragma: no cover - compiled
    """The λ2 dynamics of :meth:`PIConsensus._step_reference`, bit for bit: degree
    and heard bound (``np.bincount`` / ``np.maximum.at`` in edge order), the weighted
    Laplacian sums of ``[x, y1, y2, w1, w2]`` (each column 0.0 plus its edges in edge
    order), then the Euler step robot by robot (same operations, same order). Writes
    ``known`` (E,), ``bound`` (n,) when learning it, and the new x, y, w."""
    n = x.size
    n_e = rec.size
    degree = np.zeros(n)
    heard = np.zeros(n)
    acc = np.zeros((n, 5))
    for e in range(n_e):
        r = rec[e]
        kn = age[e] <= max_age
        known[e] = kn
        use = (age[e] == 0 if drop else age[e] <= max_age) and kn
        we = weight[e] * (1.0 if use else 0.0)
        if learn_bound:
            degree[r] += weight[e] * (1.0 if kn else 0.0)
            v = vals[e, 5] if use else 0.0
            cur = heard[r]
            heard[r] = cur if (cur >= v or cur != cur) else v
        acc[r, 0] += we * (x[r] - vals[e, 0])
        acc[r, 1] += we * (y[r, 0] - vals[e, 1])
        acc[r, 2] += we * (y[r, 1] - vals[e, 2])
        acc[r, 3] += we * (w[r, 0] - vals[e, 3])
        acc[r, 4] += we * (w[r, 1] - vals[e, 4])
    for i in range(n):
        if learn_bound:
            b = old_bound[i]
            d = degree[i]
            b = b if (b >= d or b != b) else d
            hd = heard[i]
            b = b if (b >= hd or b != b) else hd
            bound[i] = b
        else:
            b = old_bound[i]
        s = 1.0 / (b if (b >= 1e-12 or b != b) else 1e-12)
        lx = acc[i, 0] * s
        ly1 = acc[i, 1] * s
        ly2 = acc[i, 2] * s
        lw1 = acc[i, 3] * s
        lw2 = acc[i, 4] * s
        xi = x[i]
        y1 = y[i, 0]
        y2 = y[i, 1]
        dx = (-k1) * y1 - k2 * lx - k3 * (y2 - 1.0) * xi
        dy1 = gamma * (xi - y1) - kp * ly1 + ki * lw1
        dy2 = gamma * (xi * xi - y2) - kp * ly2 + ki * lw2
        new_x[i] = xi + h * dx
        new_y[i, 0] = y1 + h * dy1
        new_y[i, 1] = y2 + h * dy2
        new_w[i, 0] = w[i, 0] + h * ((-ki) * ly1)
        new_w[i, 1] = w[i, 1] + h * ((-ki) * ly2)
