"""A Buzz-like per-robot API for user scripts: ``neighbors.broadcast/listen`` and friends.

A script is a class (or any object) with ``init(robot)`` and ``step(robot)`` methods; the
runtime creates one instance per robot. Inside, a script uses what a Buzz script uses::

    class MaxFlood:
        def init(self, robot):
            self.best = robot.id
            robot.neighbors.listen("best", self.heard)

        def heard(self, topic, value, rid):      # rid: the *immediate* sender
            self.best = max(self.best, value)

        def step(self, robot):
            robot.neighbors.broadcast("best", self.best)
            robot.set_velocity(0.0, 0.0)

Per loop, as in Buzz (SPEC §8): listeners fire for the messages delivered this step,
then the neighbour table is the one built from this step's packet headers, then
``step`` runs, then what it broadcast is queued for the robot's next packet. Values are
Buzz values (numbers, strings, tables as dicts); their byte size is what the Buzz
serialisation costs (:func:`swarmlink.radio.codec.message_size`).

:class:`ScriptProgram` runs such scripts inside the swarm engine (a Python loop over
robots: meant for small swarms and prototyping; the built-in programs are batched). A
robot process (``swarmlink node``) runs the same :class:`ScriptProgram`, its messages
as bytes on the wire (:meth:`ScriptProgram.receive`).
"""

from __future__ import annotations

import copy
import importlib
import importlib.util
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmlink.errors import ScriptError, SwarmlinkError, describe_exception
from swarmlink.radio import codec
from swarmlink.runtime.messages import MessageBatch, MessageKind
from swarmlink.runtime.neighbors import NeighborEntries

__all__ = ["RECEIVED_EPOCH", "Neighbor", "Neighbors", "Robot", "ScriptProgram", "load_script"]

Listener = Callable[[str, Any, int], None]

#: ``epoch`` of a USER row whose payload came off the wire (what
#: :func:`swarmlink.radio.wire.decode_packet_bytes` gives them): see
#: :meth:`ScriptProgram.receive`. Send steps, the simulator's epochs, are ≥ 0.
RECEIVED_EPOCH = -1


@dataclass(frozen=True)
class Neighbor:
    """One neighbour-table entry, as Buzz's ``neighbors`` structure holds it."""

    id: int
    distance: float  # m
    azimuth: float  # rad, from north toward east
    elevation: float  # rad


@dataclass
class Neighbors:
    """The ``neighbors`` structure of one robot."""

    _table: dict[int, Neighbor] = field(default_factory=dict)
    _listeners: dict[str, Listener] = field(default_factory=dict)
    _outbox: list[tuple[str, Any, int]] = field(default_factory=list)  # topic, value, bytes

    def broadcast(self, topic: str, value: Any) -> None:
        """Send ``(topic, value)`` to every robot in range (queued for the next packet)."""
        # Buzz serializes at the call: validate and size the value now, and keep a copy
        # (a script may change its table after broadcasting it).
        size = codec.message_size(topic, value)
        self._outbox.append((topic, copy.deepcopy(value), size))

    def listen(self, topic: str, fn: Listener) -> None:
        """Call ``fn(topic, value, rid)`` for every message on ``topic`` (one per topic)."""
        self._listeners[topic] = fn

    def ignore(self, topic: str) -> None:
        self._listeners.pop(topic, None)

    def get(self, rid: int) -> Neighbor | None:
        return self._table.get(int(rid))

    def count(self) -> int:
        return len(self._table)

    def foreach(self, fn: Callable[[int, Neighbor], None]) -> None:
        for rid in sorted(self._table):
            fn(rid, self._table[rid])

    def map(self, fn: Callable[[int, Neighbor], Any]) -> dict[int, Any]:
        return {rid: fn(rid, self._table[rid]) for rid in sorted(self._table)}

    def filter(self, fn: Callable[[int, Neighbor], bool]) -> dict[int, Neighbor]:
        return {rid: n for rid, n in sorted(self._table.items()) if fn(rid, n)}

    def reduce(self, fn: Callable[[int, Neighbor, Any], Any], initial: Any) -> Any:
        acc = initial
        for rid in sorted(self._table):
            acc = fn(rid, self._table[rid], acc)
        return acc


@dataclass
class Robot:
    """What a user script sees of its robot."""

    id: int
    neighbors: Neighbors = field(default_factory=Neighbors)
    step_index: int = 0
    time_s: float = 0.0
    velocity_mps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    vars: dict[str, Any] = field(default_factory=dict)

    def set_velocity(self, *components: float) -> None:
        """Command a velocity (m/s), east/north[/up]; the engine saturates it to v_max."""
        v = np.zeros(3)
        v[: len(components)] = components
        self.velocity_mps = v


def load_script(spec: str) -> Callable[[], Any]:
    """``"path/to/file.py:ClassName"`` or ``"package.module:ClassName"`` → the factory."""
    target, _, attr = spec.rpartition(":")
    if not target or not attr:
        raise ValueError(f"script = {spec!r}: expected 'file.py:ClassName' or 'module:ClassName'")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise ValueError(f"script = {spec!r}: no such file {path}")
        module_spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"script = {spec!r}: {target} has no {attr!r}") from None


def _checked_message(message: Any) -> tuple[str, Any, int]:
    """An outbox entry as broadcast() makes it; anything else is the script's error."""
    if not (isinstance(message, tuple) and len(message) == 3):
        raise TypeError(f"outbox entry {message!r:.60}: messages are sent with broadcast()")
    topic, value, size = message
    if not isinstance(topic, str) or not isinstance(size, int) or size < 1:
        raise TypeError(f"outbox entry {message!r:.60}: messages are sent with broadcast()")
    return topic, value, size


class ScriptProgram:
    """Runs one user-script instance per robot inside the engine.

    Messages travel as :data:`MessageKind.USER` rows whose payload is kept here (the
    packet stack moves only their byte sizes and refs): ``epoch`` = send step and
    ``values[:, 0]`` = index into that step's list of ``(topic, value)``.

    A robot process (:mod:`swarmlink.fleet.node`) receives its neighbours' payloads as
    bytes instead, their senders' side tables being in other processes: it hands this
    step's decoded ``(topic, value)`` list to :meth:`receive`, and its USER rows carry
    ``epoch`` = :data:`RECEIVED_EPOCH` and ``values[:, 0]`` = index into that list.
    The step itself is the same code.
    """

    def __init__(
        self, factory: Callable[[], Any], history_steps: int = 1000, name: str = "script"
    ) -> None:
        self.factory = factory
        self.history_steps = history_steps
        #: How errors name the script (its ``script =`` spec).
        self.name = name
        self._sent: dict[int, list[tuple[str, Any]]] = {}
        self._received: list[tuple[str, Any]] = []

    def receive(self, payloads: Sequence[tuple[str, Any]]) -> None:
        """``(topic, value)`` of the USER rows delivered this step off a wire (rows with
        ``epoch`` = :data:`RECEIVED_EPOCH`, ``values[0]`` = index here); replaces the
        previous step's. The simulator, whose payloads are in :meth:`sent_message`,
        never calls it."""
        self._received = list(payloads)

    def _payload(self, epoch: int, index: int) -> tuple[str, Any]:
        if epoch == RECEIVED_EPOCH:
            return self._received[index]
        return self._sent[epoch][index]

    def sent_message(self, step: int, index: int) -> tuple[str, Any]:
        """``(topic, value)`` of the USER row with ``epoch = step`` and ``values[0] = index``
        (what :mod:`swarmlink.radio.wire` puts on the wire); KeyError once it is more than
        ``history_steps`` old."""
        return self._sent[int(step)][int(index)]

    def _fail(self, rid: int, time_s: float, what: str, exc: BaseException) -> ScriptError:
        return ScriptError(
            f"script {self.name}: robot {rid} at t = {time_s:.6g} s: {what} raised "
            f"{describe_exception(exc)}"
        )

    def init(self, ids: NDArray[np.int64]) -> list[tuple[Robot, Any]]:
        """One script instance per robot, its ``init`` called. Whatever the user's code
        raises (SystemExit included) is a one-line :class:`ScriptError`."""
        pairs = []
        self._ids = np.asarray(ids, dtype=np.int64)  # what packets carry, whatever scripts do
        for rid in ids:
            robot = Robot(int(rid))
            what = "creating an instance"
            try:
                script = self.factory()
                what = "looking up step"
                if not callable(getattr(script, "step", None)):
                    raise ScriptError(
                        f"script {self.name}: its instances have no step(robot) method"
                    )
                what = "init"
                if hasattr(script, "init"):
                    script.init(robot)
            except (KeyboardInterrupt, SwarmlinkError):
                raise
            except BaseException as exc:  # the user's code: SystemExit included
                raise self._fail(int(rid), 0.0, what, exc) from exc
            pairs.append((robot, script))
        return pairs

    def step(
        self,
        state: list[tuple[Robot, Any]],
        step_index: int,
        time_s: float,
        inbox_receiver: NDArray[np.int64],
        inbox: MessageBatch,
        inbox_sender_id: NDArray[np.int64],
        table: NeighborEntries,
        alive: NDArray[np.bool_],
    ) -> tuple[list[tuple[Robot, Any]], MessageBatch, NDArray[np.float64]]:
        """Every live robot: its listeners on this step's messages, then its ``step``.

        Whatever the user's code raises, a malformed outbox and a velocity that is not ≤ 3
        finite numbers are a one-line :class:`ScriptError` naming robot and time.
        """
        user = np.flatnonzero(inbox.kind == MessageKind.USER)
        outgoing: list[tuple[int, str, Any]] = []
        velocity = np.zeros((len(state), 3))
        bounds = np.searchsorted(table.receiver, np.arange(len(state) + 1))
        for local, (robot, script) in enumerate(state):
            if not alive[local]:
                continue
            robot.step_index, robot.time_s = step_index, time_s
            lo, hi = bounds[local], bounds[local + 1]
            robot.neighbors._table = {
                int(table.sender[e]): Neighbor(
                    int(table.sender[e]),
                    float(table.range_m[e]),
                    float(table.azimuth_rad[e]),
                    float(table.elevation_rad[e]),
                )
                for e in range(lo, hi)
            }
            rid = int(self._ids[local])
            what = "step"
            try:
                for m in user[inbox_receiver[user] == local]:
                    topic, value = self._payload(int(inbox.epoch[m]), int(inbox.values[m, 0]))
                    fn = robot.neighbors._listeners.get(topic)
                    if fn is not None:
                        what = f"the listener of {topic!r}"
                        fn(topic, value, int(inbox_sender_id[m]))
                what = "step"
                robot.neighbors._outbox = []
                script.step(robot)
                what = "step (robot.velocity_mps)"
                v = np.asarray(robot.velocity_mps, dtype=np.float64).reshape(-1)
                what = "step (its outbox)"
                sent = [_checked_message(m) for m in robot.neighbors._outbox]
            except (KeyboardInterrupt, SwarmlinkError):
                raise
            except BaseException as exc:  # the user's code: SystemExit included
                raise self._fail(rid, time_s, what, exc) from exc
            if v.size > 3 or not np.all(np.isfinite(v)):
                raise ScriptError(
                    f"script {self.name}: robot {rid} at t = {time_s:.6g} s: the velocity "
                    f"must be ≤ 3 finite numbers (m/s), got {v.tolist()}"
                )
            velocity[local, : v.size] = v
            outgoing.extend((local, *message) for message in sent)
        self._sent[step_index] = [(t, v) for _, t, v, _ in outgoing]
        self._sent.pop(step_index - self.history_steps, None)
        n = len(outgoing)
        batch = MessageBatch.build(
            sender=np.array([o[0] for o in outgoing], dtype=np.int64),
            kind=MessageKind.USER,
            origin=self._ids[np.array([o[0] for o in outgoing], dtype=np.int64)],
            values=np.arange(n, dtype=np.float64)[:, None],
            size=np.array([size for *_, size in outgoing], dtype=np.int64),
            epoch=np.full(n, step_index, dtype=np.int64),
        )
        return state, batch, velocity
