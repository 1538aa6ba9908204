"""Columnar batches of Buzz-like ``(topic, value)`` messages.

The engine never builds Python objects per message: a :class:`MessageBatch` holds many
messages as parallel arrays. Every message has a *kind* (which fixes its Buzz topic
suffix and value layout), an *origin* (the robot id the topic names, e.g. ``24`` in
``"24floatcounter"``), an integer *epoch* and up to ``VALUE_WIDTH`` float values. Its
byte size is what the Buzz serialisation of that topic and value costs
(:mod:`swarmlink.radio.codec`), so the packet stack charges real bytes.
"""

from __future__ import annotations

from dataclasses import FrozenInstanceError
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

__all__ = ["SUFFIX", "VALUE_WIDTH", "MessageBatch", "MessageKind", "PayloadStore"]

#: Float values a message can carry (the widest kind: packed flood records, e.g. up to
#: 24 position records of 4 values, or 12 compact 2-hop entries of 3).
VALUE_WIDTH = 96


class MessageKind(IntEnum):
    """What a message is. The Buzz topic is ``f"{origin}{suffix}"`` (see :data:`SUFFIX`)."""

    FLOATCOUNTER = 0  # field alg traffic: one float (the originator's counter), relayed
    SECONDHOP = 1  # field rob traffic: string ",<id>,<id>…" of the sender's neighbours
    STIGMERGY = 2  # virtual-stigmergy write (field background traffic)
    MEMBERSHIP = 3  # swarm-membership message (field background traffic)
    ESTIMATE = 4  # λ2 estimator per-step values (a table of floats)
    FLOOD = 5  # λ2 estimator flood record (origin, epoch, floats), relayed
    NEIGHBORS = 6  # law 2-hop chunk: table of (id, range, azimuth) triples
    USER = 7  # user-script message (Python value, small swarms only)


SUFFIX = {
    MessageKind.FLOATCOUNTER: "floatcounter",
    MessageKind.SECONDHOP: "secondhop",
    MessageKind.STIGMERGY: "vstig",
    MessageKind.MEMBERSHIP: "swarm",
    MessageKind.ESTIMATE: "lambda",
    MessageKind.FLOOD: "lflood",
    MessageKind.NEIGHBORS: "nbrs",
    MessageKind.USER: "",
}


class MessageBatch:
    """Messages as parallel arrays (immutable).

    Attributes:
        sender: (n,) local index of the robot that enqueued (or will send) the message.
        kind: (n,) :class:`MessageKind` codes.
        origin: (n,) global robot id named by the topic (the originator for relays).
        epoch: (n,) originator's counter/epoch the values belong to.
        values: (n, w) float payload, NaN-padded, w ≤ VALUE_WIDTH (the batch's widest
            message; batches of different widths are padded when concatenated).
        n_values: (n,) how many of ``values`` are meaningful.
        size: (n,) serialized Buzz size in bytes (topic + value + 1).
        ref: (n,) global message id, unique over a run (assigned by :class:`PayloadStore`).

    :meth:`take` does not copy ``values``: the result keeps the source rows and their
    index, and ``values`` gathers them on first read (once). Deliveries repeat each sent
    message once per receiver, up to 36 floats each, and the law program reads only a
    few columns of some of them: :meth:`value_columns` gathers just those.
    """

    __slots__ = ("_rows", "_src", "epoch", "kind", "n_values", "origin", "ref", "sender", "size")

    sender: NDArray[np.int64]
    kind: NDArray[np.int64]
    origin: NDArray[np.int64]
    epoch: NDArray[np.int64]
    n_values: NDArray[np.int64]
    size: NDArray[np.int64]
    ref: NDArray[np.int64]

    def __init__(
        self,
        sender: NDArray[np.int64],
        kind: NDArray[np.int64],
        origin: NDArray[np.int64],
        epoch: NDArray[np.int64],
        values: NDArray[np.float64],
        n_values: NDArray[np.int64],
        size: NDArray[np.int64],
        ref: NDArray[np.int64],
    ) -> None:
        self._init(sender, kind, origin, epoch, values, None, n_values, size, ref)

    def _init(self, sender, kind, origin, epoch, src, rows, n_values, size, ref) -> None:
        # ``values`` is ``src`` when ``rows`` is None, else ``src.take(rows, axis=0)``.
        for name, value in (
            ("sender", sender),
            ("kind", kind),
            ("origin", origin),
            ("epoch", epoch),
            ("n_values", n_values),
            ("size", size),
            ("ref", ref),
            ("_src", src),
            ("_rows", rows),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def _gathered(cls, src, rows, sender, kind, origin, epoch, n_values, size, ref):
        batch = cls.__new__(cls)
        batch._init(sender, kind, origin, epoch, src, rows, n_values, size, ref)
        return batch

    def __setattr__(self, name: str, value) -> None:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}")

    def __repr__(self) -> str:
        return f"MessageBatch(count={self.count}, width={self.width})"

    @property
    def values(self) -> NDArray[np.float64]:
        """(n, w) float payload, NaN-padded (gathered from the source on first read)."""
        if self._rows is not None:
            # Cache the gathered rows: same contents every read, the batch stays immutable.
            object.__setattr__(self, "_src", self._src.take(self._rows, axis=0))
            object.__setattr__(self, "_rows", None)
        return self._src

    @property
    def width(self) -> int:
        """w: the number of value columns (the batch's widest message)."""
        return int(self._src.shape[1])

    def value_columns(self, rows: NDArray[np.int64], width: int) -> NDArray[np.float64]:
        """``values[rows, :width]`` ((len(rows), min(width, w)) floats), copying only those.

        Args:
            rows: (r,) message indices into this batch (or an (n,) mask).
            width: how many leading value columns to read.
        """
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        src_rows = rows if self._rows is None else self._rows.take(rows)
        # take() on the column-sliced view is ~3x faster than ``src[rows, :width]``
        # (mixed fancy/slice indexing), with the same values.
        return self._src[:, :width].take(src_rows, axis=0)

    @classmethod
    def empty(cls) -> MessageBatch:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z, z, z, np.zeros((0, 1)), z, z, z)

    @classmethod
    def build(
        cls,
        sender: NDArray[np.int64],
        kind: MessageKind | NDArray[np.int64],
        origin: NDArray[np.int64],
        values: NDArray[np.float64],
        size: NDArray[np.int64],
        epoch: NDArray[np.int64] | None = None,
        n_values: NDArray[np.int64] | int | None = None,
    ) -> MessageBatch:
        """Messages with ``values`` (n, k ≤ VALUE_WIDTH); refs are assigned on enqueue."""
        n = int(np.asarray(sender).size)
        vals = np.asarray(values, dtype=np.float64)
        vals = vals.reshape(n, -1) if n else vals.reshape(0, vals.shape[-1] if vals.ndim else 0)
        if vals.shape[1] > VALUE_WIDTH:
            raise ValueError(f"a message carries at most {VALUE_WIDTH} floats")
        nv = vals.shape[1] if n_values is None else n_values
        return cls._gathered(
            vals.copy(),
            None,
            np.asarray(sender, dtype=np.int64),
            _column(kind, n),
            np.asarray(origin, dtype=np.int64).reshape(n),
            np.zeros(n, np.int64) if epoch is None else np.asarray(epoch, np.int64),
            _column(nv, n),
            _column(size, n),
            np.full(n, -1, dtype=np.int64),
        )

    @classmethod
    def _owned(cls, sender, kind: int, origin, values, n_values, size) -> MessageBatch:
        """:meth:`build` for arrays the caller made for this batch and hands over: no
        copies, no checks. ``sender``, ``origin``: (n,) int64; ``values``: (n, w)
        float64, w ≤ VALUE_WIDTH; ``kind`` an int; ``n_values``, ``size``: ints or (n,)
        int64 arrays. Epochs are 0 and refs −1, as :meth:`build` makes them (a test
        binds the two)."""
        n = sender.size
        if values.shape[1] > VALUE_WIDTH:
            raise ValueError(f"a message carries at most {VALUE_WIDTH} floats")
        return cls._gathered(
            values,
            None,
            sender,
            _filled(n, kind),
            origin,
            np.zeros(n, dtype=np.int64),
            n_values if _is_column(n_values) else _filled(n, n_values),
            size if _is_column(size) else _filled(n, size),
            _filled(n, -1),
        )

    @property
    def count(self) -> int:
        return int(self.sender.size)

    def take(self, index: NDArray[np.int64] | NDArray[np.bool_]) -> MessageBatch:
        """The messages at ``index`` (integer or boolean); values are gathered lazily."""
        index = np.asarray(index)
        if index.dtype == bool or index.ndim != 1:
            # Masks and odd shapes (rare): gather everything now.
            return MessageBatch(*(getattr(self, f)[index] for f in _FIELDS))
        # ndarray.take gathers rows faster than fancy indexing (same values, same errors).
        cols = [getattr(self, f).take(index, axis=0) for f in _INT_FIELDS]
        # A copy of the index: the caller may reuse its array.
        rows = np.array(index, dtype=np.int64) if self._rows is None else self._rows.take(index)
        sender, kind, origin, epoch, n_values, size, ref = cols
        return MessageBatch._gathered(
            self._src, rows, sender, kind, origin, epoch, n_values, size, ref
        )

    @staticmethod
    def concat(batches: list[MessageBatch]) -> MessageBatch:
        """One batch of all messages, in the given order."""
        batches = [b for b in batches if b.sender.size]
        if not batches:
            return MessageBatch.empty()
        if len(batches) == 1:
            return batches[0]
        widths = [b._src.shape[1] for b in batches]
        width = max(widths)
        counts = [b.sender.size for b in batches]
        values = np.empty((sum(counts), width))
        row = 0
        for b, count, w in zip(batches, counts, widths, strict=True):
            rows = values[row : row + count]
            if w < width:
                # NaN padding beyond a narrower batch's columns only (filling all rows
                # first wrote the whole table twice: ~95 ms a step at 100 000 robots).
                rows[:, w:] = np.nan
            if b._rows is None:
                rows[:, :w] = b._src
            elif w == width and b._src.dtype == np.float64:
                # Gather the lazy rows straight into place (no gathered copy to concatenate);
                # ``wrap`` is ``raise`` without out's buffering: take() checked the rows.
                b._src.take(b._rows, axis=0, out=rows, mode="wrap")
            else:
                rows[:, :w] = b._src.take(b._rows, axis=0)
            row += count
        cat = np.concatenate
        return MessageBatch._gathered(
            values,
            None,
            cat([b.sender for b in batches]),
            cat([b.kind for b in batches]),
            cat([b.origin for b in batches]),
            cat([b.epoch for b in batches]),
            cat([b.n_values for b in batches]),
            cat([b.size for b in batches]),
            cat([b.ref for b in batches]),
        )

    def with_refs(self, first_ref: int) -> MessageBatch:
        """This batch with refs ``first_ref, first_ref + 1, …`` (values shared)."""
        ref = np.arange(first_ref, first_ref + self.count, dtype=np.int64)
        return MessageBatch._gathered(
            self._src,
            self._rows,
            self.sender,
            self.kind,
            self.origin,
            self.epoch,
            self.n_values,
            self.size,
            ref,
        )


def _filled(n: int, value) -> NDArray[np.int64]:
    """``np.full(n, value, dtype=np.int64)`` (a third of its cost: no Python wrapper)."""
    out = np.empty(n, dtype=np.int64)
    out.fill(value)
    return out


def _is_column(value) -> bool:
    """``np.ndim(value) == 1`` for what :meth:`MessageBatch._owned` is given."""
    return isinstance(value, np.ndarray) and value.ndim == 1


def _column(value, n: int) -> NDArray[np.int64]:
    """(n,) int64 copy of a scalar or (n,) value (``np.broadcast_to(...).copy()``)."""
    if isinstance(value, (int, np.integer)) or (isinstance(value, np.ndarray) and value.ndim == 0):
        return np.full(n, value, dtype=np.int64)
    if isinstance(value, np.ndarray) and value.shape == (n,):
        return value.astype(np.int64)  # a copy
    return np.broadcast_to(np.asarray(value, dtype=np.int64), (n,)).copy()


_FIELDS = ("sender", "kind", "origin", "epoch", "values", "n_values", "size", "ref")
_INT_FIELDS = ("sender", "kind", "origin", "epoch", "n_values", "size", "ref")


class PayloadStore:
    """Keeps enqueued messages' payloads until they leave every queue.

    The packet stack only moves ``ref`` integers; the payloads stay here, in the batches
    they were enqueued with (refs are consecutive per batch), and batches are released
    once no queued ref points into them.
    """

    def __init__(self) -> None:
        self._next_ref = 0
        self._first: list[int] = []
        self._batches: list[MessageBatch] = []

    def add(self, batch: MessageBatch) -> MessageBatch:
        """Assign refs to ``batch``, store it, and return it with its refs."""
        batch = batch.with_refs(self._next_ref)
        self._next_ref += batch.count
        if batch.count:
            self._first.append(int(batch.ref[0]))
            self._batches.append(batch)
        return batch

    def get(self, refs: NDArray[np.int64]) -> MessageBatch:
        """The stored messages with these refs, in the order given."""
        refs = np.asarray(refs, dtype=np.int64)
        if refs.size == 0:
            return MessageBatch.empty()
        if not self._batches:
            raise KeyError("no stored messages")
        last = self._batches[-1]
        same = refs.size == last.count and refs[0] == self._first[-1]
        if same and np.array_equal(refs, last.ref):
            # Exactly the last batch stored, in its order (a robot process whose queue
            # drains every step): that batch itself.
            return last
        which = np.searchsorted(np.asarray(self._first), refs, side="right") - 1
        if np.any(which < 0):
            raise KeyError("message ref was released")
        if which[0] == which[-1] and np.all(which == which[0]):
            # All from one batch (the usual case: the queues drain every step).
            batch = self._batches[int(which[0])]
            local = refs - self._first[int(which[0])]
            if np.any(local >= batch.count):
                raise KeyError("unknown message ref")
            return batch.take(local)
        parts, order = [], []
        for b in np.unique(which):
            sel = np.flatnonzero(which == b)
            batch = self._batches[b]
            local = refs[sel] - self._first[b]
            if np.any(local >= batch.count):
                raise KeyError("unknown message ref")
            parts.append(batch.take(local))
            order.append(sel)
        merged = MessageBatch.concat(parts)
        inverse = np.empty(refs.size, dtype=np.int64)
        inverse[np.concatenate(order)] = np.arange(refs.size)
        return merged.take(inverse)

    def release_below(self, oldest_live_ref: int) -> None:
        """Forget batches whose refs are all below ``oldest_live_ref``."""
        keep = 0
        while keep < len(self._batches) and (
            self._first[keep] + self._batches[keep].count <= oldest_live_ref
        ):
            keep += 1
        if keep:
            del self._first[:keep], self._batches[:keep]

    @property
    def next_ref(self) -> int:
        """The ref the next stored message will get (every ref below it is assigned)."""
        return self._next_ref

    @property
    def stored(self) -> int:
        return sum(b.count for b in self._batches)
