"""Counter-based random numbers for the radio channels.

A channel's draw for one frame is a pure function of
``(seed key, stream id, step, sender id, receiver id)``: a vectorized 64-bit hash built
from the SplitMix64 finaliser (Steele, Lea & Flood 2014; the "mix13" constants), mapped to
a float in ``[0, 1)`` with 53 random bits. Because nothing is drawn sequentially, a link's
outcome does not depend on the order robots are processed in, on which other links are
evaluated in the same step, or on how the engine batches its calls: the swarm engine and a
single-robot process get bit-identical draws for the same link and step.

The seed key is derived from an ``int`` or :class:`numpy.random.SeedSequence` through
``SeedSequence.generate_state`` (so ``SeedSequence.spawn`` gives independent radio seeds).

Hash construction, per element::

    h0 = mix(mix(key + γ) ^ (stream · c1))     # scalar, once per call
    h1 = mix(h0 ^ (step · c2))
    h  = mix(mix(h1 ^ ((sender << 32 | receiver) · c3)))

``mix`` is a bijection of uint64 with full avalanche, and the odd multipliers ``c_i``
spread consecutive counters over all bits before mixing (the SplitMix64 idea).
Ids must lie in ``[0, 2^32)``; steps in ``[0, 2^63)``.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink._kernels import COMPILE_MIN_ITEMS

__all__ = ["link_hash", "link_uniform", "mix64", "seed_key"]

_MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_MUL1 = 0xBF58476D1CE4E5B9
_MUL2 = 0x94D049BB133111EB
# Odd multipliers per counter word (arbitrary 64-bit odd constants).
_C_STREAM = 0xD6E8FEB86659FD93
_C_STEP = 0xA0761D6478BD642F
_C_LINK = 0xE7037ED1A0B428DB
_ID_LIMIT = 1 << 32
_TWO_POW_M53 = 2.0**-53


def _mix64_int(z: int) -> int:
    """SplitMix64 finaliser on a Python int (scalar path, no numpy overflow warnings)."""
    z &= _MASK64
    z = ((z ^ (z >> 30)) * _MUL1) & _MASK64
    z = ((z ^ (z >> 27)) * _MUL2) & _MASK64
    return z ^ (z >> 31)


def mix64(values: ArrayLike) -> NDArray[np.uint64]:
    """SplitMix64 finaliser applied elementwise (a bijection of uint64; wraps mod 2^64)."""
    z = np.array(values, dtype=np.uint64, copy=True)
    z ^= z >> np.uint64(30)
    z *= np.uint64(_MUL1)
    z ^= z >> np.uint64(27)
    z *= np.uint64(_MUL2)
    z ^= z >> np.uint64(31)
    return z


def seed_key(seed: int | np.random.SeedSequence) -> int:
    """64-bit key for :func:`link_hash`, drawn from a ``SeedSequence`` (int seeds allowed)."""
    if isinstance(seed, np.random.SeedSequence):
        seq = seed
    elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        seq = np.random.SeedSequence(int(seed))
    else:
        raise TypeError(f"seed must be an int or numpy.random.SeedSequence, got {type(seed)}")
    return int(seq.generate_state(1, dtype=np.uint64)[0])


def _as_ids(name: str, ids: ArrayLike) -> NDArray[np.int64]:
    arr = np.asarray(ids)
    if arr.dtype.kind not in "iu":
        raise TypeError(f"{name} must be integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if arr.size and (arr.min() < 0 or arr.max() >= _ID_LIMIT):
        raise ValueError(f"{name} must lie in [0, 2^32)")
    return arr


def link_hash(
    key: int, stream: int, step: ArrayLike, sender: ArrayLike, receiver: ArrayLike
) -> NDArray[np.uint64]:
    """uint64 hash of ``(key, stream, step, sender, receiver)``, broadcast elementwise.

    Args:
        key: seed key from :func:`seed_key`.
        stream: stream id separating independent uses (channel instance × purpose).
        step: loop step index (scalar or array), ≥ 0.
        sender, receiver: robot ids in ``[0, 2^32)`` (arrays of one shape, or broadcastable).
    """
    stream = int(stream)
    if stream < 0:
        raise ValueError(f"stream must be >= 0, got {stream}")
    steps = _as_ids("step", step) if np.ndim(step) else None
    if steps is None:
        step_int = int(step)
        if step_int < 0:
            raise ValueError(f"step must be >= 0, got {step_int}")
    snd = _as_ids("sender", sender)
    rcv = _as_ids("receiver", receiver)
    if steps is None:
        return _link_hash_checked(int(key), stream, step_int, snd, rcv)
    h0 = _stream_hash(int(key), stream)
    h1 = mix64(np.uint64(h0) ^ (steps.astype(np.uint64) * np.uint64(_C_STEP)))
    return _link_hash_reference(h1, snd, rcv)


def _stream_hash(key: int, stream: int) -> int:
    return _mix64_int(_mix64_int(key + _GOLDEN) ^ ((stream * _C_STREAM) & _MASK64))


def _link_hash_checked(
    key: int, stream: int, step: int, sender: NDArray[np.int64], receiver: NDArray[np.int64]
) -> NDArray[np.uint64]:
    """:func:`link_hash` of one step for ids its caller checked: int64 arrays in
    ``[0, 2^32)``, ``stream`` and ``step`` ≥ 0 (the channels check their links once and
    call this, not the checks again)."""
    h1 = _mix64_int(_stream_hash(int(key), int(stream)) ^ ((int(step) * _C_STEP) & _MASK64))
    if sender.shape == receiver.shape and sender.size >= COMPILE_MIN_ITEMS:
        # The engine's case (one step, one id pair per link): one compiled pass instead of
        # a dozen numpy passes over the links.
        return _link_hash_kernel(np.uint64(h1), sender.ravel(), receiver.ravel()).reshape(
            sender.shape
        )
    return _link_hash_reference(np.asarray(h1, dtype=np.uint64), sender, receiver)


def _link_hash_reference(
    h1: NDArray[np.uint64], sender: NDArray[np.int64], receiver: NDArray[np.int64]
) -> NDArray[np.uint64]:
    """``mix(mix(h1 ^ ((sender << 32 | receiver) · c3)))`` with numpy (broadcasts).

    ``h1``: the per-step hash (scalar or array); ``sender``, ``receiver``: checked ids.
    Numpy reference of :func:`_link_hash_kernel` (a test binds them bit for bit).
    """
    word = (sender.astype(np.uint64) << np.uint64(32)) | receiver.astype(np.uint64)
    word *= np.uint64(_C_LINK)
    return mix64(mix64(h1 ^ word))


@numba.njit(cache=True)
def _mix64_scalar(z):  # pragma: no cover - compiled
    # uint64 throughout: a signed operand would make numba promote to float64.
    z ^= z >> np.uint64(30)
    z *= np.uint64(_MUL1)
    z ^= z >> np.uint64(27)
    z *= np.uint64(_MUL2)
    z ^= z >> np.uint64(31)
    return z


@numba.njit(cache=True)
def _link_hash_kernel(h1, sender, receiver):  # pragma: no cover - compiled
    """:func:`_link_hash_reference` for a scalar ``h1`` and (L,) id arrays, one pass."""
    out = np.empty(sender.size, dtype=np.uint64)
    c_link = np.uint64(_C_LINK)
    shift = np.uint64(32)
    for i in range(sender.size):
        word = (np.uint64(sender[i]) << shift) | np.uint64(receiver[i])
        out[i] = _mix64_scalar(_mix64_scalar(h1 ^ (word * c_link)))
    return out


def link_uniform(
    key: int, stream: int, step: ArrayLike, sender: ArrayLike, receiver: ArrayLike
) -> NDArray[np.float64]:
    """Uniform floats in ``[0, 1)`` (53 random bits) from :func:`link_hash`."""
    return _to_unit(link_hash(key, stream, step, sender, receiver))


def _link_uniform_checked(
    key: int, stream: int, step: int, sender: NDArray[np.int64], receiver: NDArray[np.int64]
) -> NDArray[np.float64]:
    """:func:`link_uniform` for checked ids (see :func:`_link_hash_checked`)."""
    return _to_unit(_link_hash_checked(key, stream, step, sender, receiver))


def _to_unit(h: NDArray[np.uint64]) -> NDArray[np.float64]:
    return (h >> np.uint64(11)).astype(np.float64) * _TWO_POW_M53
