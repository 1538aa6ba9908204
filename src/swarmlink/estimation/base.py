"""What every λ2 estimator reads and writes.

An estimator is a per-robot state machine. Its state holds one row per *local* robot
(all robots in the swarm engine, a single robot in its own process). A step reads only:

* the robot's own state row, and
* what the robot received from its 1-hop neighbours: the latest value each neighbour
  broadcast (:class:`NeighborValues`, one row per directed edge *receiver ← sender*,
  with the value's age in steps) and, for flooding estimators, the multi-hop records
  delivered this step (:class:`FloodRecords`).

Receivers are *local* indices ``0..n_local-1``; senders and flood origins are *global*
robot ids (what a robot would read in a packet header). In the swarm engine local index
and global id coincide. One robot's view is the same arrays restricted to its own star.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from swarmlink.graph import EdgeList
from swarmlink.radio.rng import mix64

__all__ = [
    "Broadcast",
    "Estimator",
    "FloodRecords",
    "MissingPolicy",
    "NeighborValues",
    "any_outside",
    "per_robot_uniform",
    "usable_edges",
]


class MissingPolicy(StrEnum):
    """What a robot uses for a neighbour whose value did not arrive this step.

    ``hold``: the last value received from it (its age grows) until ``max_age_steps``;
    ``drop``: leave that neighbour's term out of this step's update.
    """

    HOLD = "hold"
    DROP = "drop"


@dataclass(frozen=True)
class NeighborValues:
    """Latest value each receiver holds from each 1-hop neighbour.

    Attributes:
        receiver: (E,) local receiver index, non-decreasing.
        sender: (E,) global id of the neighbour.
        weight: (E,) link weight ``a_ij`` as the receiver believes it (from its own
            range measurement), 0..1 for Gaussian weights, 1 for binary graphs.
        values: (E, k) the neighbour's last broadcast estimator values (k per estimator).
        age: (E,) int, steps since that value arrived (0 = this step).
        n_receivers: number of local robots.
        link: (E,) where each entry sits among the links the view was asked for (so a
            caller can line up its own per-link data without a search), or None.
    """

    receiver: NDArray[np.int64]
    sender: NDArray[np.int64]
    weight: NDArray[np.float64]
    values: NDArray[np.float64]
    age: NDArray[np.int64]
    n_receivers: int
    link: NDArray[np.int64] | None = None

    @classmethod
    def from_edges(
        cls,
        edges: EdgeList,
        values: NDArray[np.float64],
        weight: NDArray[np.float64] | None = None,
        age: NDArray[np.int64] | None = None,
    ) -> NeighborValues:
        """Per-edge view built from an edge list (values already gathered per edge)."""
        n_e = edges.n_edges
        vals = np.asarray(values, dtype=np.float64).reshape(n_e, -1)
        return cls(
            receiver=edges.receiver,
            sender=edges.sender,
            weight=np.ones(n_e) if weight is None else np.asarray(weight, dtype=np.float64),
            values=vals,
            age=np.zeros(n_e, dtype=np.int64) if age is None else np.asarray(age, np.int64),
            n_receivers=edges.n_nodes,
        )

    def select(self, mask: NDArray[np.bool_]) -> NeighborValues:
        """The edges where ``mask`` holds (order kept)."""
        return NeighborValues(
            self.receiver[mask],
            self.sender[mask],
            self.weight[mask],
            self.values[mask],
            self.age[mask],
            self.n_receivers,
        )

    def star(self, robot: int) -> NeighborValues:
        """Robot ``robot``'s own star, re-indexed as a single local robot (receiver 0)."""
        mask = self.receiver == robot
        sub = self.select(mask)
        return NeighborValues(
            np.zeros(int(mask.sum()), dtype=np.int64),
            sub.sender,
            sub.weight,
            sub.values,
            sub.age,
            1,
        )


@dataclass(frozen=True)
class FloodRecords:
    """Multi-hop ``(origin, epoch, values)`` records delivered to local receivers.

    Attributes:
        receiver: (R,) local receiver index.
        origin: (R,) global id of the robot whose value this is.
        epoch: (R,) int, the originator's iteration/epoch counter when it was made.
        values: (R, k) the record's payload.
    """

    receiver: NDArray[np.int64]
    origin: NDArray[np.int64]
    epoch: NDArray[np.int64]
    values: NDArray[np.float64]

    @classmethod
    def empty(cls, width: int) -> FloodRecords:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z.copy(), z.copy(), np.zeros((0, width)))

    @property
    def n_records(self) -> int:
        return int(self.receiver.size)

    def deliver(
        self, link_receiver: NDArray[np.int64], link_sender: NDArray[np.int64]
    ) -> FloodRecords:
        """Records as received over links, for records held in a :class:`Broadcast`.

        ``self.receiver`` is read as the *sending* robot's index (as in
        :attr:`Broadcast.records`). Each delivered link ``link_receiver ← link_sender``
        (same index space) carries all records of its sender; the result's ``receiver``
        is the link's receiver. Order: by link, then by record order.
        """
        rec = np.asarray(link_receiver, dtype=np.int64).ravel()
        snd = np.asarray(link_sender, dtype=np.int64).ravel()
        if rec.shape != snd.shape:
            raise ValueError("link_receiver and link_sender must have the same length")
        if self.n_records == 0 or rec.size == 0:
            return FloodRecords.empty(self.values.shape[1])
        if np.any(np.diff(self.receiver) < 0):
            raise ValueError("broadcast records must be grouped by sender (non-decreasing)")
        start = np.searchsorted(self.receiver, snd, side="left")
        count = np.searchsorted(self.receiver, snd, side="right") - start
        total = int(count.sum())
        link = np.repeat(np.arange(rec.size), count)
        offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        idx = start[link] + offset
        return FloodRecords(rec[link], self.origin[idx], self.epoch[idx], self.values[idx])


@dataclass(frozen=True)
class Broadcast:
    """What the local robots send this step.

    Attributes:
        values: (n_local, k) each robot's own per-step values (one message per robot,
            ``topic``), received by neighbours into :class:`NeighborValues`.
        topic: Buzz topic of that message.
        records: flood records to (re)broadcast this step; ``records.receiver`` holds the
            *local sender* index here.
        record_topic: Buzz topic of the flood records.
    """

    values: NDArray[np.float64]
    topic: str
    records: FloodRecords = field(default_factory=lambda: FloodRecords.empty(1))
    record_topic: str = "floatcounter"


class Estimator(Protocol):
    """The protocol every λ2 estimator implements (state is a frozen dataclass)."""

    def init(self, robot_ids: NDArray[np.int64], rng: np.random.Generator): ...

    def outgoing(self, state) -> Broadcast: ...

    def step(self, state, neighbors: NeighborValues, records: FloodRecords): ...

    def lambda2(self, state) -> NDArray[np.float64]: ...

    def fiedler_entry(self, state) -> NDArray[np.float64]: ...

    def neighbor_fiedler(self, neighbors: NeighborValues) -> NDArray[np.float64]:
        """(E,) each receiver's view of each neighbour's Fiedler entry, from its values."""
        ...


def usable_edges(
    neighbors: NeighborValues, policy: MissingPolicy, max_age_steps: int | None
) -> NDArray[np.bool_]:
    """(E,) which neighbour values a robot may use this step under ``policy``.

    ``DROP``: only values that arrived this step (age 0). ``HOLD``: values up to
    ``max_age_steps`` old (any age when None).
    """
    if MissingPolicy(policy) is MissingPolicy.DROP:
        return neighbors.age == 0
    if max_age_steps is None:
        return np.ones(neighbors.age.shape, dtype=bool)
    return neighbors.age <= max_age_steps


def per_robot_uniform(
    robot_ids: NDArray[np.int64], rng: np.random.Generator, low: float = -1.0, high: float = 1.0
) -> NDArray[np.float64]:
    """(n,) one uniform draw in ``[low, high)`` per robot that depends only on its id.

    Draws a single 64-bit base seed from ``rng`` and hashes ``(base, id)`` with
    splitmix64, so a robot initialised alone (its own process, same seeded ``rng``)
    gets exactly the value it gets as one row of the whole swarm.
    """
    ids = np.asarray(robot_ids, dtype=np.int64).ravel()
    if ids.size and ids.min() < 0:
        raise ValueError("robot ids must be >= 0")
    base = np.uint64(int(rng.integers(0, 2**63, dtype=np.int64)))
    golden = np.uint64(0x9E3779B97F4A7C15)
    z = mix64(ids.astype(np.uint64) * golden + base + golden)
    unit = (z >> np.uint64(11)).astype(np.float64) * 2.0**-53
    return low + (high - low) * unit


def any_outside(values: NDArray[np.int64], stop: int) -> bool:
    """Whether any of the int64 ``values`` lies outside ``[0, stop)``. Read as unsigned,
    a negative value is above every stop: one pass where a min and a max take two (range
    checks of received ids run every step)."""
    return bool(np.count_nonzero(values.view(np.uint64) >= stop))
