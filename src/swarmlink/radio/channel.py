"""Packet-delivery channels: who hears a broadcast frame (units: m, dB, dBm, steps).

Every channel maps one step's candidate directed links — ``sender`` and ``receiver`` ids,
distance in metres — to a delivered/lost flag per link:

* :class:`IdealDisk`: delivered iff ``d ≤ range_m`` (the SPEC §2 disk graph).
* :class:`BernoulliDisk`: on the disk, each frame is lost i.i.d. with ``loss_probability``
  (the Khepera lab's injected drops; the Octave study's per-link loss).
* :class:`LogDistance`: log-distance path loss with log-normal shadowing. Received power
  ``P_rx = P_tx + G_tx + G_rx − L_extra − PL(d)``, ``PL(d) = PL(d0) + 10 n log10(d/d0) + X``,
  ``X ~ N(0, σ²)`` drawn per frame; a frame is received iff ``P_rx ≥ sensitivity``, so
  ``P(delivery | d) = Φ((mean P_rx(d) − sensitivity) / σ)`` (:meth:`delivery_probability`).
  Distances below ``d0`` use ``PL(d0)``.
* :class:`GilbertElliott`: bursty loss — per directed link a two-state (good/bad) Markov
  chain stepping once per loop step, with loss probability ``loss_good``/``loss_bad`` in
  each state, on top of an optional memoryless ``base`` channel for the distance
  dependence.

Randomness is counter-based (:mod:`swarmlink.radio.rng`): each draw is a hash of
(seed key, stream, step, sender, receiver), so outcomes are reproducible from the seed and
do not depend on link order or on which other links are evaluated. A packet of ``k``
frames (XbeeMav fragmentation) is delivered iff all frames are, with per-frame success
``p``: one uniform ``u`` per packet, delivered iff ``u < p^k``.

**Gilbert–Elliott state** is kept per directed link in :class:`ChannelState`, sorted by
the link key ``receiver << 32 | sender`` (the receiver-grouped order of
:class:`swarmlink.graph.EdgeList`: links passed in that order are looked up fastest). A link
that is not evaluated for a while is not stepped; when it is evaluated again after ``k``
steps its state is drawn from the exact ``k``-step transition
``P(bad) = π_B + (s − π_B)·(1 − p_gb − p_bg)^k`` (``s`` = 1 if it was bad), so the chain
behaves as if it had run every step no matter how often the link is used. Links unused for
more than ``forget_after_steps`` (by default when the chain's memory
``|1 − p_gb − p_bg|^k`` drops below 1e-12) are evicted and restart from the stationary
distribution — the same law to within that tolerance — which keeps the state bounded.

Presets: :func:`xbee868` (the field radio) and :func:`xbeepro900hp` return a
:class:`RadioPreset` (a :class:`LogDistance` channel plus its RF data rate and latency).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr, ndtri

from swarmlink.radio.latency import LatencyModel
from swarmlink.radio.rng import _link_uniform_checked, seed_key

__all__ = [
    "BernoulliDisk",
    "Channel",
    "ChannelState",
    "GilbertElliott",
    "IdealDisk",
    "LogDistance",
    "RadioPreset",
    "free_space_loss_db",
    "link_keys",
    "xbee868",
    "xbeepro900hp",
]

SPEED_OF_LIGHT_M_S = 299_792_458.0
# Sub-streams of one channel instance: the stream passed to the hash is stream·8 + purpose.
_PURPOSE_DELIVERY = 0
_PURPOSE_TRANSITION = 1
_STREAMS_PER_CHANNEL = 8
_ID_LIMIT = 1 << 32
_FORGET_TOLERANCE = 1e-12


@dataclass(frozen=True)
class ChannelState:
    """Seed key and (Gilbert–Elliott only) per-link chain state.

    Attributes:
        key: 64-bit seed key (:func:`swarmlink.radio.rng.seed_key`).
        link_key: (K,) uint64 ``receiver << 32 | sender``, strictly increasing.
        bad: (K,) bool, the link's chain is in the bad state.
        last_step: (K,) int64, step at which that state was drawn.
    """

    key: int
    link_key: NDArray[np.uint64] = field(default_factory=lambda: np.zeros(0, dtype=np.uint64))
    bad: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    last_step: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def n_links(self) -> int:
        return int(self.link_key.size)


class Channel(Protocol):
    """What the engine calls; every channel in this module implements it."""

    def init_state(self, seed: int | np.random.SeedSequence) -> ChannelState: ...

    def deliver(
        self,
        state: ChannelState,
        sender: ArrayLike,
        receiver: ArrayLike,
        distance_m: ArrayLike,
        step: int,
        n_frames: ArrayLike | None = None,
    ) -> tuple[ChannelState, NDArray[np.bool_]]: ...

    def delivery_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]: ...

    def candidate_range_m(self, min_probability: float = 1e-6) -> float: ...


def link_keys(sender: ArrayLike, receiver: ArrayLike) -> NDArray[np.uint64]:
    """uint64 keys ``receiver << 32 | sender`` of directed links (ids in [0, 2^32)).

    Sorting by key sorts links by (receiver, sender), the order of
    :class:`swarmlink.graph.EdgeList`.
    """
    snd = np.asarray(sender, dtype=np.int64)
    rcv = np.asarray(receiver, dtype=np.int64)
    return (rcv.astype(np.uint64) << np.uint64(32)) | snd.astype(np.uint64)


def _check_links(
    sender: ArrayLike,
    receiver: ArrayLike,
    distance_m: ArrayLike,
    step: int,
    n_frames: ArrayLike | None,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], int, NDArray[np.int64]]:
    snd = np.asarray(sender)
    rcv = np.asarray(receiver)
    for name, arr in (("sender", snd), ("receiver", rcv)):
        if arr.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
        if arr.size and arr.dtype.kind not in "iu":
            raise TypeError(f"{name} must be integer ids, got dtype {arr.dtype}")
        if arr.size and (arr.min() < 0 or arr.max() >= _ID_LIMIT):
            raise ValueError(f"{name} ids must lie in [0, 2^32)")
    dist = np.asarray(distance_m, dtype=np.float64)
    if not (snd.shape == rcv.shape == dist.shape):
        raise ValueError(
            f"sender, receiver and distance_m must have one shape, got "
            f"{snd.shape}, {rcv.shape}, {dist.shape}"
        )
    # min() is NaN if any is: both comparisons fail (two reductions, no isfinite pass).
    if dist.size and not (dist.min() >= 0.0 and dist.max() < math.inf):
        raise ValueError("distance_m must be finite and >= 0")
    step = int(step)
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if n_frames is None:
        frames = np.ones(snd.shape, dtype=np.int64)
    elif isinstance(n_frames, (int, np.integer)):  # one count for every link
        if snd.size and n_frames < 1:
            raise ValueError("n_frames must be >= 1")
        frames = np.empty(snd.shape, dtype=np.int64)
        frames.fill(n_frames)
    else:
        frames = np.broadcast_to(np.asarray(n_frames, dtype=np.int64), snd.shape)
        if frames.size and frames.min() < 1:
            raise ValueError("n_frames must be >= 1")
    return snd.astype(np.int64), rcv.astype(np.int64), dist, step, frames


def _probability(name: str, value: float) -> float:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value}")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class _Memoryless:
    """Shared delivery step of the channels whose frames are independent given distance."""

    stream: int = 0

    def __post_init__(self) -> None:
        if int(self.stream) < 0:
            raise ValueError("stream must be >= 0")

    def init_state(self, seed: int | np.random.SeedSequence) -> ChannelState:
        return ChannelState(key=seed_key(seed))

    def frame_success_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        raise NotImplementedError

    def delivery_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """Probability (per one-frame packet) of delivery at ``distance_m``."""
        return self.frame_success_probability(distance_m)

    def deliver(
        self,
        state: ChannelState,
        sender: ArrayLike,
        receiver: ArrayLike,
        distance_m: ArrayLike,
        step: int,
        n_frames: ArrayLike | None = None,
    ) -> tuple[ChannelState, NDArray[np.bool_]]:
        """Delivered flag per link; the state is returned unchanged (no memory)."""
        snd, rcv, dist, step, frames = _check_links(sender, receiver, distance_m, step, n_frames)
        p = self.frame_success_probability(dist) ** frames
        # The ids were checked above: the draws skip link_uniform's own checks.
        u = _link_uniform_checked(
            state.key, self.stream * _STREAMS_PER_CHANNEL + _PURPOSE_DELIVERY, step, snd, rcv
        )
        return state, u < p


@dataclass(frozen=True, kw_only=True)
class IdealDisk(_Memoryless):
    """Every frame within ``range_m`` metres arrives; none beyond."""

    range_m: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.range_m > 0:
            raise ValueError(f"range_m must be > 0, got {self.range_m}")

    def frame_success_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        return (np.asarray(distance_m, dtype=np.float64) <= self.range_m).astype(np.float64)

    def candidate_range_m(self, min_probability: float = 1e-6) -> float:
        return float(self.range_m)


@dataclass(frozen=True, kw_only=True)
class BernoulliDisk(_Memoryless):
    """On the disk of ``range_m`` each frame is lost independently with ``loss_probability``."""

    range_m: float
    loss_probability: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.range_m > 0:
            raise ValueError(f"range_m must be > 0, got {self.range_m}")
        _probability("loss_probability", self.loss_probability)

    def frame_success_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        inside = np.asarray(distance_m, dtype=np.float64) <= self.range_m
        return np.where(inside, 1.0 - self.loss_probability, 0.0)

    def candidate_range_m(self, min_probability: float = 1e-6) -> float:
        return float(self.range_m)


def free_space_loss_db(distance_m: ArrayLike, frequency_hz: float) -> NDArray[np.float64]:
    """Friis free-space path loss ``20 log10(4π d f / c)`` in dB."""
    d = np.asarray(distance_m, dtype=np.float64)
    return 20.0 * np.log10(4.0 * np.pi * d * frequency_hz / SPEED_OF_LIGHT_M_S)


@dataclass(frozen=True, kw_only=True)
class LogDistance(_Memoryless):
    """Log-distance path loss with log-normal shadowing (see the module docstring).

    Attributes:
        tx_power_dbm: transmit power at the antenna port, dBm.
        tx_antenna_gain_dbi, rx_antenna_gain_dbi: antenna gains, dBi.
        reference_distance_m: d0, m.
        reference_loss_db: mean path loss at d0, dB (free space: :func:`free_space_loss_db`).
        path_loss_exponent: n (2 in free space).
        shadowing_sigma_db: σ of the per-frame log-normal shadowing, dB (0 → hard range).
        sensitivity_dbm: receiver sensitivity at the chosen RF data rate, dBm.
        extra_loss_db: lumped system losses (cables, antenna pattern/orientation, body
            shadowing, interference margin), dB.
        max_range_m: hard cutoff beyond which nothing is delivered (default none).
    """

    tx_power_dbm: float
    sensitivity_dbm: float
    reference_loss_db: float
    path_loss_exponent: float
    shadowing_sigma_db: float
    tx_antenna_gain_dbi: float = 0.0
    rx_antenna_gain_dbi: float = 0.0
    reference_distance_m: float = 1.0
    extra_loss_db: float = 0.0
    max_range_m: float = math.inf

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in (
            "tx_power_dbm",
            "sensitivity_dbm",
            "reference_loss_db",
            "tx_antenna_gain_dbi",
            "rx_antenna_gain_dbi",
            "extra_loss_db",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if not self.path_loss_exponent > 0:
            raise ValueError("path_loss_exponent must be > 0")
        if not self.shadowing_sigma_db >= 0 or not math.isfinite(self.shadowing_sigma_db):
            raise ValueError("shadowing_sigma_db must be finite and >= 0")
        if not self.reference_distance_m > 0:
            raise ValueError("reference_distance_m must be > 0")
        if not self.max_range_m > 0:
            raise ValueError("max_range_m must be > 0")

    @property
    def link_budget_db(self) -> float:
        """Loss the link tolerates: ``P_tx + G_tx + G_rx − L_extra − sensitivity`` (dB)."""
        return (
            self.tx_power_dbm
            + self.tx_antenna_gain_dbi
            + self.rx_antenna_gain_dbi
            - self.extra_loss_db
            - self.sensitivity_dbm
        )

    def mean_path_loss_db(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """``PL(d0) + 10 n log10(max(d, d0)/d0)`` in dB."""
        d = np.maximum(np.asarray(distance_m, dtype=np.float64), self.reference_distance_m)
        return self.reference_loss_db + 10.0 * self.path_loss_exponent * np.log10(
            d / self.reference_distance_m
        )

    def mean_received_power_dbm(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        return self.link_budget_db + self.sensitivity_dbm - self.mean_path_loss_db(distance_m)

    def link_margin_db(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """Mean received power above sensitivity (dB)."""
        return self.link_budget_db - self.mean_path_loss_db(distance_m)

    def frame_success_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        d = np.asarray(distance_m, dtype=np.float64)
        margin = self.link_margin_db(d)
        if self.shadowing_sigma_db == 0:
            p = (margin >= 0).astype(np.float64)
        else:
            p = ndtr(margin / self.shadowing_sigma_db)
        return np.where(d <= self.max_range_m, p, 0.0)

    def range_for_probability(self, probability: float) -> float:
        """Distance (m, ≥ d0) at which the delivery probability falls to ``probability``."""
        if not 0.0 < probability < 1.0:
            raise ValueError("probability must lie in (0, 1)")
        needed = (
            0.0 if self.shadowing_sigma_db == 0 else self.shadowing_sigma_db * ndtri(probability)
        )
        excess = (self.link_budget_db - needed - self.reference_loss_db) / (
            10.0 * self.path_loss_exponent
        )
        return float(min(self.reference_distance_m * 10.0**excess, self.max_range_m))

    def candidate_range_m(self, min_probability: float = 1e-6) -> float:
        """Radius outside which delivery probability is below ``min_probability``."""
        return max(self.range_for_probability(min_probability), self.reference_distance_m)


@dataclass(frozen=True, kw_only=True)
class GilbertElliott:
    """Bursty loss: a good/bad Markov chain per directed link (see the module docstring).

    Attributes:
        p_good_to_bad, p_bad_to_good: per-step transition probabilities.
        loss_good, loss_bad: frame loss probability in each state.
        base: memoryless channel for the distance dependence (its own stream is unused;
            its per-frame success multiplies the chain's); None = no distance limit.
        forget_after_steps: evict a link's state after this many unused steps (None =
            automatic from the chain's mixing; a negative value = never).
        stream: stream id of this channel's draws.
    """

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    base: IdealDisk | BernoulliDisk | LogDistance | None = None
    forget_after_steps: int | None = None
    stream: int = 0

    def __post_init__(self) -> None:
        _probability("p_good_to_bad", self.p_good_to_bad)
        _probability("p_bad_to_good", self.p_bad_to_good)
        _probability("loss_good", self.loss_good)
        _probability("loss_bad", self.loss_bad)
        if self.p_good_to_bad + self.p_bad_to_good == 0:
            raise ValueError("the chain must be able to move: p_good_to_bad + p_bad_to_good > 0")
        if int(self.stream) < 0:
            raise ValueError("stream must be >= 0")

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of steps in the bad state ``π_B = p_gb / (p_gb + p_bg)``."""
        return self.p_good_to_bad / (self.p_good_to_bad + self.p_bad_to_good)

    @property
    def memory(self) -> float:
        """Second eigenvalue ``1 − p_gb − p_bg`` of the chain (its step-to-step memory)."""
        return 1.0 - self.p_good_to_bad - self.p_bad_to_good

    @property
    def stationary_loss(self) -> float:
        """Long-run frame loss probability with a lossless base: ``π_G e_G + π_B e_B``."""
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    def mean_loss_burst(self) -> float:
        """Mean length (steps) of a run of consecutive losses, link used every step.

        ``P(loss) / P(loss at t, delivery at t+1)`` for the hidden-Markov loss process
        (equals ``1 / p_bg`` for the classic Gilbert case ``e_G = 0, e_B = 1``).
        """
        pi = np.array([1.0 - self.stationary_bad, self.stationary_bad])
        e = np.array([self.loss_good, self.loss_bad])
        trans = np.array(
            [
                [1.0 - self.p_good_to_bad, self.p_good_to_bad],
                [self.p_bad_to_good, 1.0 - self.p_bad_to_good],
            ]
        )
        p_loss = float(pi @ e)
        p_loss_then_ok = float((pi * e) @ trans @ (1.0 - e))
        if p_loss_then_ok == 0:
            return math.inf
        return p_loss / p_loss_then_ok

    @property
    def forget_steps(self) -> int | None:
        """Eviction horizon in steps (None = never evict)."""
        if self.forget_after_steps is not None:
            return None if self.forget_after_steps < 0 else int(self.forget_after_steps)
        lam = abs(self.memory)
        if lam == 0:
            return 1
        if lam >= 1:
            return None
        return math.ceil(math.log(_FORGET_TOLERANCE) / math.log(lam))

    def init_state(self, seed: int | np.random.SeedSequence) -> ChannelState:
        return ChannelState(key=seed_key(seed))

    def frame_success_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """Per-frame success of the base channel alone (1 without a base)."""
        d = np.asarray(distance_m, dtype=np.float64)
        if self.base is None:
            return np.ones(d.shape)
        return self.base.frame_success_probability(d)

    def delivery_probability(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """Long-run per-frame delivery probability at ``distance_m``."""
        return self.frame_success_probability(distance_m) * (1.0 - self.stationary_loss)

    def candidate_range_m(self, min_probability: float = 1e-6) -> float:
        return math.inf if self.base is None else self.base.candidate_range_m(min_probability)

    def deliver(
        self,
        state: ChannelState,
        sender: ArrayLike,
        receiver: ArrayLike,
        distance_m: ArrayLike,
        step: int,
        n_frames: ArrayLike | None = None,
    ) -> tuple[ChannelState, NDArray[np.bool_]]:
        """Step the evaluated links' chains to ``step`` and decide delivery.

        Links with zero base success probability (out of range) are lost and their chain
        is left untouched. Each directed link may appear at most once per call; ``step``
        must not precede a link's last evaluated step (the same step again reuses its state).
        """
        snd, rcv, dist, step, frames = _check_links(sender, receiver, distance_m, step, n_frames)
        base_p = self.frame_success_probability(dist)
        in_range = base_p > 0
        all_live = bool(in_range.all())
        if not all_live:
            live = np.flatnonzero(in_range)
            snd, rcv, base_p, frames = snd[live], rcv[live], base_p[live], frames[live]
        keys = link_keys(snd, rcv)
        n_keys = keys.size
        # Links in EdgeList order come sorted; sorted needles make the lookup cache-friendly.
        in_order = n_keys < 2 or bool(np.all(keys[1:] > keys[:-1]))
        order = None if in_order else np.argsort(keys, kind="stable")
        if order is not None:
            sorted_keys = keys[order]
            if np.any(sorted_keys[1:] == sorted_keys[:-1]):
                raise ValueError("a directed link appears more than once in one deliver() call")

        if in_order and n_keys == state.n_links and np.array_equal(keys, state.link_key):
            # Same links as last call (the common case while robots move slowly).
            pos = np.arange(n_keys)
            found = np.ones(n_keys, dtype=bool)
        elif state.n_links == 0:
            pos = np.zeros(n_keys, dtype=np.int64)
            found = np.zeros(n_keys, dtype=bool)
        else:
            if order is None:
                pos = np.searchsorted(state.link_key, keys)
            else:
                pos = np.empty(n_keys, dtype=np.int64)
                pos[order] = np.searchsorted(state.link_key, sorted_keys)
            found = state.link_key[np.minimum(pos, state.n_links - 1)] == keys
            found &= pos < state.n_links
        hit = pos[found]  # state rows of the links seen before

        pi_b = self.stationary_bad
        p_bad = np.full(n_keys, pi_b)
        if hit.size:
            elapsed = step - state.last_step[hit]
            if elapsed.min() < 0:
                raise ValueError(f"step {step} precedes a link's last evaluated step")
            p_bad[found] = pi_b + (state.bad[hit] - pi_b) * np.power(self.memory, elapsed)
        base_stream = self.stream * _STREAMS_PER_CHANNEL
        bad = (
            _link_uniform_checked(state.key, base_stream + _PURPOSE_TRANSITION, step, snd, rcv)
            < p_bad
        )
        p = base_p * np.where(bad, 1.0 - self.loss_bad, 1.0 - self.loss_good)
        if frames.max(initial=1) > 1:
            p = p**frames
        ok = _link_uniform_checked(state.key, base_stream + _PURPOSE_DELIVERY, step, snd, rcv) < p
        if all_live:
            delivered = ok
        else:
            delivered = np.zeros(in_range.shape, dtype=bool)
            delivered[live] = ok

        new_bad = state.bad.copy()
        new_last = state.last_step.copy()
        new_bad[hit] = bad[found]
        new_last[hit] = step
        link_key, bad_all, last_all = state.link_key, new_bad, new_last
        if hit.size < n_keys:
            fresh = np.flatnonzero(~found) if order is None else order[~found[order]]
            at = pos[fresh]  # fresh is in key order, as np.insert needs for equal positions
            link_key = np.insert(link_key, at, keys[fresh])
            bad_all = np.insert(bad_all, at, bad[fresh])
            last_all = np.insert(last_all, at, np.full(fresh.size, step, dtype=np.int64))
        horizon = self.forget_steps
        if horizon is not None and last_all.size and step - last_all.min() > horizon:
            keep = step - last_all <= horizon
            link_key, bad_all, last_all = link_key[keep], bad_all[keep], last_all[keep]
        return replace(state, link_key=link_key, bad=bad_all, last_step=last_all), delivered


@dataclass(frozen=True)
class RadioPreset:
    """A radio's channel model plus what latency needs (see :func:`xbee868`).

    Attributes:
        name: preset name.
        channel: the :class:`LogDistance` channel.
        latency: :class:`LatencyModel` with the RF data rate (airtime) and serial link.
        frequency_hz: carrier frequency used for the free-space reference loss.
        notes: where each number comes from.
    """

    name: str
    channel: LogDistance
    latency: LatencyModel
    frequency_hz: float
    notes: str

    @property
    def rf_data_rate_bps(self) -> float:
        return self.latency.rf_data_rate_bps


# Open flat field, drones at ~10 m: shared environment terms of both presets.
_FIELD_EXPONENT = 2.8
_FIELD_SIGMA_DB = 6.0
_FIELD_EXTRA_LOSS_DB = 20.0
_DIPOLE_GAIN_DBI = 2.1
_XBEEMAV_BAUD = 230_400.0

_XBEE868_NOTES = """\
XBee SX 868 (field radio, SPEC §8). Chosen, not measured (SPEC: "not confirmed here"):
* tx_power_dbm = +14 (the EU 868 MHz band limit the SPEC expects; 25 mW).
* RF data rate 80 kb/s with sensitivity -106 dBm. The XBee-PRO SX data-rate table lists
  -113 dBm at 10 kb/s and -106 dBm at 110 kb/s, so -106 dBm at 80 kb/s is conservative.
* 2.1 dBi dipoles at both ends; reference loss = free space at 1 m, 868 MHz (31.2 dB).
* Environment (flat open field, drones ~10 m up): path-loss exponent 2.8, shadowing
  sigma 6 dB, 20 dB lumped extra loss. Free space with this 124 dB budget would reach
  tens of km, which the field logs contradict (missing messages inside a 300 m field). At
  10 m altitude the first Fresnel zone (~5 m radius at 300 m) touches the ground, which
  steepens the decay beyond n = 2; the 20 dB lumps dipole-pattern nulls under drone tilt,
  airframe/battery shadowing, polarisation mismatch, cable losses and interference/LBT
  retries; sigma 6 dB is a typical outdoor shadowing spread. Result: delivery ~1 up to
  100 m, ~0.92 at 200 m, 0.5 at ~405 m, ~0.08 at 800 m. Recalibrate against field logs.
* frame_overhead_s = 6 ms (listen-before-talk >= 5 ms + preamble/sync/MAC header),
  serial 230400 baud 8N1 (XbeeMav), EU duty cycle (channels x 100)/3600 (latency module).
"""

_XBEEPRO900HP_NOTES = """\
XBee-PRO 900HP (also supported by XbeeMav). Chosen, not measured:
* tx_power_dbm = +24 (its maximum, 250 mW); RF data rate 200 kb/s with sensitivity
  -101 dBm (its 10 kb/s mode reaches about -110 dBm); 915 MHz; 2.1 dBi dipoles.
* Same field environment terms as xbee868 (n = 2.8, sigma 6 dB, 20 dB extra loss):
  delivery 0.5 at ~590 m. frame_overhead_s = 1 ms (frequency hopping, no LBT).
"""


def _field_xbee(
    name: str,
    frequency_hz: float,
    tx_power_dbm: float,
    sensitivity_dbm: float,
    rf_data_rate_bps: float,
    frame_overhead_s: float,
    notes: str,
    overrides: dict[str, float],
) -> RadioPreset:
    """An XBee over the open-field environment terms shared by both presets."""
    channel = LogDistance(
        tx_power_dbm=tx_power_dbm,
        tx_antenna_gain_dbi=_DIPOLE_GAIN_DBI,
        rx_antenna_gain_dbi=_DIPOLE_GAIN_DBI,
        sensitivity_dbm=sensitivity_dbm,
        reference_distance_m=1.0,
        reference_loss_db=float(free_space_loss_db(1.0, frequency_hz)),
        path_loss_exponent=_FIELD_EXPONENT,
        shadowing_sigma_db=_FIELD_SIGMA_DB,
        extra_loss_db=_FIELD_EXTRA_LOSS_DB,
    )
    latency = LatencyModel(
        rf_data_rate_bps=rf_data_rate_bps,
        frame_overhead_s=frame_overhead_s,
        serial_baud=_XBEEMAV_BAUD,
    )
    return RadioPreset(name, replace(channel, **overrides), latency, frequency_hz, notes)


def xbee868(**overrides: float) -> RadioPreset:
    """XBee SX 868 preset (parameters and their justification in ``preset.notes``).

    Keyword overrides replace :class:`LogDistance` fields (e.g. ``shadowing_sigma_db=8``).
    """
    return _field_xbee("xbee868", 868e6, 14.0, -106.0, 80_000.0, 0.006, _XBEE868_NOTES, overrides)


def xbeepro900hp(**overrides: float) -> RadioPreset:
    """XBee-PRO 900HP preset (see ``preset.notes``); overrides as in :func:`xbee868`."""
    return _field_xbee(
        "xbeepro900hp", 915e6, 24.0, -101.0, 200_000.0, 0.001, _XBEEPRO900HP_NOTES, overrides
    )
