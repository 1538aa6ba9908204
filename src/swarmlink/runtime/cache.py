"""The latest value each robot received from each neighbour, with its arrival step.

:class:`NeighborCache` is the one implementation of "what do I currently hold from
neighbour j" used by the swarm engine and the estimator benchmark. It is an immutable
table keyed by ``(receiver, sender)``: receivers are *local* robot indices, senders
*global* robot ids (what a packet header says). Deliveries are merged in vectorized
batches; a view for one step turns the table into the :class:`NeighborValues` an
estimator reads, with each value's age and the missing-value policy applied.

Edges may appear and disappear over time (mobile robots): the cache stores whatever was
delivered, the view selects the edges the caller currently believes in (its neighbour
table), and :meth:`NeighborCache.purge` forgets values nobody will use again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmlink._kernels import COMPILE_MIN_ITEMS, ix, prefetch
from swarmlink.estimation.base import MissingPolicy, NeighborValues, any_outside
from swarmlink.graph import EdgeList

__all__ = ["MAX_ROBOT_ID", "NeighborCache"]

#: Receivers and senders must lie in ``[0, MAX_ROBOT_ID]`` (they share one int64 key).
MAX_ROBOT_ID = 2**31 - 1

_SHIFT = np.int64(32)
#: How many deliveries ahead the compiled merge prefetches the rows it will read.
_AHEAD = 32


def _encode(receiver: NDArray[np.int64], sender: NDArray[np.int64]) -> NDArray[np.int64]:
    return (receiver << _SHIFT) | sender


def _check_ids(name: str, ids: NDArray[np.int64]) -> None:
    # (int64 ids; read as unsigned a negative id is above the limit: one pass, no min/max)
    if np.count_nonzero(ids.view(np.uint64) > MAX_ROBOT_ID):
        raise ValueError(f"{name} ids must lie in [0, {MAX_ROBOT_ID}]")


def _sorted_deliveries(
    new_key: NDArray[np.int64], new_vals: NDArray[np.float64], order: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """(U,) sorted unique delivery keys and their (U, k) values: of equal keys the last
    in the stable ``order`` (D,) wins."""
    new_key = new_key.take(order)
    last = np.ones(new_key.size, dtype=bool)
    last[:-1] = new_key[1:] != new_key[:-1]
    return new_key[last], new_vals.take(order[last], axis=0)


def _merge_sorted_reference(
    key: NDArray[np.int64],
    values: NDArray[np.float64],
    arrived: NDArray[np.int64],
    new_key: NDArray[np.int64],
    new_vals: NDArray[np.float64],
    order: NDArray[np.int64],
    step: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
    """Merge deliveries ``new_key`` (D,) with ``new_vals`` (D, k) into the sorted table.

    ``order`` (D,) sorts ``new_key`` stably; of equal new keys the last in that order
    wins. A new key replaces the value of an equal stored key, else it is inserted; both
    get ``step``. Numpy reference of :func:`_merge_sorted` (tests bind them bit for bit).
    """
    new_key, new_vals = _sorted_deliveries(new_key, new_vals, order)
    pos = np.searchsorted(key, new_key)
    hit = np.zeros(new_key.size, dtype=bool)
    inside = pos < key.size
    hit[inside] = key[pos[inside]] == new_key[inside]
    miss = ~hit
    # Slots of the merged table: inserted keys land at pos + (how many inserted
    # before them); old entries fill the rest in order.
    n_new = int(miss.sum())
    size = key.size + n_new
    dest_new = pos[miss] + np.arange(n_new)
    old_slot = np.ones(size, dtype=bool)
    old_slot[dest_new] = False
    out_key = np.empty(size, dtype=np.int64)
    out_vals = np.empty((size, values.shape[1]))
    out_arr = np.empty(size, dtype=np.int64)
    out_key[old_slot], out_key[dest_new] = key, new_key[miss]
    out_vals[old_slot], out_vals[dest_new] = values, new_vals[miss]
    out_arr[old_slot], out_arr[dest_new] = arrived, step
    # Replaced entries: old index pos[hit] moved by the insertions before it.
    moved = pos[hit] + np.searchsorted(pos[miss], pos[hit], side="right")
    out_vals[moved] = new_vals[hit]
    out_arr[moved] = step
    return out_key, out_vals, out_arr


@numba.njit(cache=True)
def _merge_sorted(key, values, arrived, new_key, new_vals, order, step):  # pragma: no cover
    """:func:`_merge_sorted_reference` as one two-pointer pass (compiled).

    The numpy version spends most of its time in boolean-mask scatters of the whole
    table (30-40 ms for the 280 000 two-hop reports of a 1 000-robot swarm); the
    deliveries are read through ``order`` (no sorted, de-duplicated copy of them).
    """
    m, d, w = key.size, order.size, values.shape[1]
    n_new = 0
    i = 0
    # The deliveries are read through ``order``: scattered over tables that outgrow the
    # caches from ~10 000 robots, so the rows _AHEAD reads on are prefetched.
    # (reads through ix(): every index here is >= 0, so no wraparound per read)
    for j in range(d):
        if j + _AHEAD < d:
            prefetch(new_key, ix(order[j + _AHEAD]))
        kj = new_key[ix(order[j])]
        if j + 1 < d and new_key[ix(order[j + 1])] == kj:
            continue  # a later delivery on this link wins
        while i < m and key[ix(i)] < kj:
            i += 1
        if i >= m or key[ix(i)] != kj:
            n_new += 1
    size = m + n_new
    out_key = np.empty(size, dtype=np.int64)
    out_vals = np.empty((size, w), dtype=np.float64)
    out_arr = np.empty(size, dtype=np.int64)
    i = 0
    j = 0
    for o in range(size):
        # j: the last delivery of its key (the one that wins).
        while j + 1 < d and new_key[ix(order[j + 1])] == new_key[ix(order[j])]:
            j += 1
        if j >= d or (i < m and key[ix(i)] < new_key[ix(order[j])]):
            ui = ix(i)
            out_key[o] = key[ui]
            for c in range(w):
                out_vals[o, c] = values[ui, c]
            out_arr[o] = arrived[ui]
            i += 1
        else:
            if j + _AHEAD < d:
                # (once per delivery taken, not per output row)
                ahead = ix(order[j + _AHEAD])
                prefetch(new_key, ahead)
                if w > 0:
                    row = new_vals[ahead]  # a view: any layout
                    prefetch(row, 0)
                    prefetch(row, w - 1)
            src = ix(order[j])
            if i < m and key[ix(i)] == new_key[src]:
                i += 1  # replaced by the delivery
            out_key[o] = new_key[src]
            for c in range(w):
                out_vals[o, c] = new_vals[src, c]
            out_arr[o] = step
            j += 1
    return out_key, out_vals, out_arr


def _view_rows_reference(
    key: NDArray[np.int64],
    arrived: NDArray[np.int64],
    want: NDArray[np.int64],
    step: int,
    max_age: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], bool]:
    """The believed links a view keeps, for sorted ``want`` (W,) and the table (M,).

    A link is kept when its key is stored, its age ``step − arrived`` is at most
    ``max_age`` and it is the first of equal ``want`` keys (a duplicated believed link
    would double-count a neighbour). Returns ``(link, row, age, early)``: the kept
    positions in ``want``, their table rows and ages (int64, each (K,)), and whether
    any stored key asked for arrived after ``step``. Numpy reference of
    :func:`_view_rows` (a test binds them bit for bit).
    """
    size = key.size
    pos = np.searchsorted(key, want).astype(np.int64)
    pos_c = np.minimum(pos, max(size - 1, 0))
    found = (pos < size) & (key[pos_c] == want) if size else pos < 0
    age = step - arrived[pos_c] if size else np.zeros(want.size, np.int64)
    early = bool(np.any(found & (age < 0)))
    keep = found & (age <= max_age)
    keep[1:] &= want[1:] != want[:-1]
    link = np.flatnonzero(keep)
    return link, pos_c[link], age[link].astype(np.int64), early


@numba.njit(cache=True)
def _view_rows(key, arrived, want, step, max_age):  # pragma: no cover - compiled
    """:func:`_view_rows_reference` as one walk of both sorted arrays (compiled).

    Binary searches of 150 000 sorted keys into a table as large cost ~5 ms (cache
    misses), and the numpy masks after them another dozen passes over the links.
    """
    m, n = key.size, want.size
    link = np.empty(n, dtype=np.int64)
    row = np.empty(n, dtype=np.int64)
    age = np.empty(n, dtype=np.int64)
    early = False
    i = 0
    c = 0
    for j in range(n):
        wj = want[j]
        while i < m and key[i] < wj:
            i += 1
        if i < m and key[i] == wj:
            a = step - arrived[i]
            if a < 0:
                early = True
            if a <= max_age and not (j > 0 and want[j - 1] == wj):
                link[c] = j
                row[c] = i
                age[c] = a
                c += 1
    return link[:c].copy(), row[:c].copy(), age[:c].copy(), early


def _stable_order(
    receiver: NDArray[np.int64], sender: NDArray[np.int64], key: NDArray[np.int64]
) -> NDArray[np.int64]:
    """(D,) ``argsort(key, kind="stable")`` of ``key = _encode(receiver, sender)``.

    From :data:`COMPILE_MIN_ITEMS` deliveries on, when the bits of the largest receiver,
    the largest sender and the input position fit one int64 (the engine's tables and
    2-hop reports), the permutation comes from sorting the packed
    ``receiver | sender | position`` words: they are unique, so an unstable sort of them
    (numpy's SIMD sort, half the time of the stable argsort on the 15 000 receptions of
    a 1 000-robot step) orders by (key, input position), which is exactly the stable
    order. Otherwise the stable argsort runs. Ids are >= 0 (checked).
    """
    n = key.size
    if n < COMPILE_MIN_ITEMS:
        # A handful of deliveries: one argsort costs less than the packing.
        return np.argsort(key, kind="stable")
    pos_bits = (n - 1).bit_length()
    snd_bits = int(sender.max()).bit_length()
    rec_bits = int(receiver.max()).bit_length()
    if rec_bits + snd_bits + pos_bits > 63:
        return np.argsort(key, kind="stable")
    word = (receiver << np.int64(snd_bits + pos_bits)) | (sender << np.int64(pos_bits))
    word |= np.arange(n, dtype=np.int64)
    word.sort()
    return word & np.int64((1 << pos_bits) - 1)


@dataclass(frozen=True)
class NeighborCache:
    """Latest delivered value per ``(receiver, sender)``.

    Attributes:
        key: (M,) int64, ``receiver << 32 | sender``, strictly increasing.
        values: (M, k) float64, the last value delivered on that link.
        arrived: (M,) int64, the step at which it was delivered.
    """

    key: NDArray[np.int64]
    values: NDArray[np.float64]
    arrived: NDArray[np.int64]

    def __post_init__(self) -> None:
        if self.key.ndim != 1 or self.arrived.shape != self.key.shape:
            raise ValueError("key and arrived must be 1-D arrays of the same length")
        if self.values.ndim != 2 or self.values.shape[0] != self.key.size:
            raise ValueError(f"values must be (M, k) with M = {self.key.size}")
        if self.key.size > 1 and np.any(np.diff(self.key) <= 0):
            raise ValueError("keys must be strictly increasing (build caches with merge)")

    @classmethod
    def _sorted(cls, key, values, arrived) -> NeighborCache:
        """A cache from arrays merge/purge built sorted (skips the O(M) order check)."""
        cache = object.__new__(cls)
        object.__setattr__(cache, "key", key)
        object.__setattr__(cache, "values", values)
        object.__setattr__(cache, "arrived", arrived)
        return cache

    @classmethod
    def empty(cls, width: int) -> NeighborCache:
        """A cache holding nothing, for values of ``width`` floats."""
        if width < 0:
            raise ValueError(f"width must be >= 0, got {width}")
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros((0, width)), z.copy())

    @property
    def width(self) -> int:
        return int(self.values.shape[1])

    @property
    def size(self) -> int:
        return int(self.key.size)

    @property
    def receiver(self) -> NDArray[np.int64]:
        """(M,) local receiver index of each entry."""
        return self.key >> _SHIFT

    @property
    def sender(self) -> NDArray[np.int64]:
        """(M,) global sender id of each entry."""
        return self.key & np.int64(0xFFFFFFFF)

    def merge(
        self,
        receiver: ArrayLike,
        sender: ArrayLike,
        values: ArrayLike,
        step: int,
    ) -> NeighborCache:
        """Store deliveries made at ``step``; returns the new cache.

        Args:
            receiver: (D,) local receiver index of each delivery.
            sender: (D,) global sender id.
            values: (D, k) delivered values (k = :attr:`width`).
            step: the step of delivery; it must not precede a stored arrival it replaces.

        Several deliveries on one link in the same call: the last one (in input order)
        wins. A delivery replaces the stored value of its link.
        """
        rec = np.asarray(receiver, dtype=np.int64).ravel()
        snd = np.asarray(sender, dtype=np.int64).ravel()
        vals = np.asarray(values, dtype=np.float64)
        if rec.shape != snd.shape:
            raise ValueError(f"receiver {rec.shape} and sender {snd.shape} differ in length")
        if rec.size == 0:
            return self
        vals = vals.reshape(rec.size, -1)
        if vals.shape != (rec.size, self.width):
            raise ValueError(f"values must be ({rec.size}, {self.width}), got {vals.shape}")
        _check_ids("receiver", rec)
        _check_ids("sender", snd)
        if rec.size == 0:
            return self
        if np.count_nonzero(self.arrived > step):
            raise ValueError(f"step {step} precedes stored arrivals (latest {self.arrived.max()})")
        new_key = _encode(rec, snd)
        # Sort only the deliveries (stable: the last of each key in input order wins),
        # then merge them into the sorted table: O(M + D log D), not O((M + D) log(M + D)).
        order = _stable_order(rec, snd, new_key)
        small = self.size + new_key.size < COMPILE_MIN_ITEMS
        if small and self.size == 0:
            # A small purged table (e.g. a node's every-tick neighbour table): nothing to
            # merge into. A large one goes through the compiled merge, which reads the
            # deliveries through ``order`` without making their sorted copy.
            key, values = _sorted_deliveries(new_key, vals, order)
            arrived = np.full(key.size, step, dtype=np.int64)
            return NeighborCache._sorted(key, values, arrived)
        merge = _merge_sorted_reference if small else _merge_sorted
        key, values, arrived = merge(
            self.key,
            np.ascontiguousarray(self.values, dtype=np.float64),
            self.arrived,
            new_key,
            vals,
            order,
            int(step),
        )
        return NeighborCache._sorted(key, values, arrived)

    def view(
        self,
        step: int,
        receiver: ArrayLike,
        sender: ArrayLike,
        weight: ArrayLike | None = None,
        *,
        n_receivers: int,
        policy: MissingPolicy = MissingPolicy.HOLD,
        max_age_steps: int | None = None,
    ) -> NeighborValues:
        """What each receiver holds at ``step`` from the neighbours it believes it has.

        Args:
            step: current step (ages are ``step − arrival``).
            receiver, sender: (E,) the believed neighbour links (local receiver, global
                sender), e.g. from the neighbour table.
            weight: (E,) believed link weights (1 if None).
            n_receivers: number of local robots.
            policy: ``HOLD`` keeps values up to ``max_age_steps`` old (None: any age);
                ``DROP`` keeps only values that arrived this step.
            max_age_steps: age limit for ``HOLD``.

        Returns:
            The believed links that have a value passing the policy, sorted by
            ``(receiver, sender)``. Links never heard from are left out.
        """
        rec = np.asarray(receiver, dtype=np.int64).ravel()
        snd = np.asarray(sender, dtype=np.int64).ravel()
        if rec.shape != snd.shape:
            raise ValueError(f"receiver {rec.shape} and sender {snd.shape} differ in length")
        w = np.ones(rec.size) if weight is None else np.asarray(weight, np.float64).ravel()
        if w.shape != rec.shape:
            raise ValueError(f"weight must have shape {rec.shape}, got {w.shape}")
        if any_outside(rec, n_receivers):
            raise ValueError(f"receiver indices must lie in [0, {n_receivers})")
        _check_ids("sender", snd)
        if max_age_steps is not None and max_age_steps < 0:
            raise ValueError(f"max_age_steps must be >= 0, got {max_age_steps}")
        policy = MissingPolicy(policy)
        want = _encode(rec, snd)
        order = None
        if want.size > 1 and np.count_nonzero(want[1:] < want[:-1]):
            # Neighbour-table links come sorted already; a stable sort of sorted keys is
            # the identity, so only unsorted input pays for it.
            order = np.argsort(want, kind="stable")
            want, w = want[order], w[order]
        # ``want`` is sorted now: a linear walk finds the same slots as searchsorted.
        if policy is MissingPolicy.DROP:
            max_age = 0  # ages are >= 0 (checked), so age <= 0 is age == 0
        else:
            max_age = np.iinfo(np.int64).max if max_age_steps is None else int(max_age_steps)
        rows = _view_rows if self.size + want.size >= COMPILE_MIN_ITEMS else _view_rows_reference
        link, idx, age, early = rows(self.key, self.arrived, want, int(step), int(max_age))
        if early:
            raise ValueError(f"view at step {step} precedes stored arrivals")
        key = want.take(link)
        return NeighborValues(
            link=link if order is None else order[link],
            receiver=key >> _SHIFT,
            sender=key & np.int64(0xFFFFFFFF),
            weight=w.take(link),
            values=self.values.take(idx, axis=0) if self.size else np.zeros((0, self.width)),
            age=age,
            n_receivers=int(n_receivers),
        )

    def view_edges(
        self,
        step: int,
        edges: EdgeList,
        weights: ArrayLike | None = None,
        *,
        policy: MissingPolicy = MissingPolicy.HOLD,
        max_age_steps: int | None = None,
    ) -> NeighborValues:
        """:meth:`view` over an :class:`EdgeList` (local index = global id, swarm engine)."""
        return self.view(
            step,
            edges.receiver,
            edges.sender,
            weights,
            n_receivers=edges.n_nodes,
            policy=policy,
            max_age_steps=max_age_steps,
        )

    def purge(self, older_than_step: int) -> NeighborCache:
        """Forget values that arrived before ``older_than_step``."""
        keep = self.arrived >= older_than_step
        if np.count_nonzero(keep) == keep.size:
            return self
        return NeighborCache._sorted(self.key[keep], self.values[keep], self.arrived[keep])
