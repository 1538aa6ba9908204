"""Zenoh transport (eclipse-zenoh ≥ 1.0): frames as publications on key expressions.

Key expressions (defaults; both can be set):

* every node publishes its frames on ``{prefix}/{node}`` (``prefix`` defaults to
  ``swarmlink/frames``, ``node`` is the robot id or another name without ``/``), and
* subscribes to ``{prefix}/*`` — everyone's frames but its own (the subscriber takes
  only remote samples), a direct mesh.

A simulated air that forwards frames through channel models uses two prefixes instead:
nodes publish on ``swarmlink/tx/{node}`` and subscribe to ``swarmlink/rx/{node}``; the
air subscribes to ``swarmlink/tx/*`` and publishes what each receiver hears on its
``swarmlink/rx/{node}`` (``publish_key=`` / ``subscribe_key=``), using
:meth:`ZenohTransport.receive_from` to learn which key each frame was published on and
:meth:`ZenohTransport.send_to` to publish on a receiver's key.

Discovery is explicit: multicast scouting is off, and the session listens on and
connects to the given ``tcp/…`` endpoints (default: listen on ``tcp/127.0.0.1:0``, an
ephemeral port reported by :attr:`ZenohTransport.locators`). Peers that listen learn
of each other through the peers they connect to (Zenoh's gossip over those links), so
robots that all connect to one of them end up fully connected; a peer that does not
listen (``listen=[]``) is reached only through the peers it connects to, which do not
forward between peers. Publications are
``express`` (not batched) and reliable over TCP. By default a publication waits for
room in Zenoh's transmit queue (``congestion_control="block"``), so a busy machine
slows robots down instead of losing frames (loss is the simulated air's business);
``"drop"`` is Zenoh's default, a frame that finds the queue full for a millisecond is
lost without a trace. Samples over ``max_frame_bytes`` are dropped and counted.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Iterable, Mapping
from typing import Any

from swarmlink.errors import one_line
from swarmlink.transport.base import (
    FrameInbox,
    Transport,
    TransportConfigError,
    TransportError,
)
from swarmlink.transport.mavlink import MAX_FRAME_BYTES

try:
    import zenoh
except ImportError:  # pragma: no cover - exercised only without the extra
    zenoh = None

__all__ = ["DEFAULT_PREFIX", "ZenohTransport", "zenoh_available"]

#: Key expression prefix of the direct mesh.
DEFAULT_PREFIX = "swarmlink/frames"
_MISSING = "zenoh transport needs eclipse-zenoh: pip install 'swarmlink[zenoh]'"


def zenoh_available() -> bool:
    """True if eclipse-zenoh can be imported."""
    return zenoh is not None


def _why(err: BaseException) -> str:
    """Zenoh's error text on one line, without the Rust source location it appends."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", one_line(str(err)).strip())


def _endpoints(value: Iterable[str] | str, what: str) -> list[str]:
    items = [value] if isinstance(value, str) else list(value)
    for item in items:
        if not isinstance(item, str) or "/" not in item:
            raise TransportConfigError(
                f"zenoh transport: {what} endpoint {item!r} is not like 'tcp/127.0.0.1:7447'"
            )
    return items


def _key_expr(text: str, what: str) -> Any:
    try:
        return zenoh.KeyExpr(text)
    except Exception:
        raise TransportConfigError(
            f"zenoh transport: {what} {text!r} is not a valid key expression"
        ) from None


class ZenohTransport(Transport):
    """Frames over a Zenoh session (peer mode by default).

    Args:
        node: this node's name in the default key expressions (e.g. its robot id).
        listen: endpoints to listen on (``"tcp/127.0.0.1:7447"``; port 0 = ephemeral).
            Default: ``["tcp/127.0.0.1:0"]``.
        connect: endpoints of peers (or a router) to connect to.
        prefix: prefix of the default key expressions.
        publish_key: key expression to publish on (default ``{prefix}/{node}``).
        subscribe_key: key expression to subscribe to (default ``{prefix}/*``).
        mode: Zenoh mode, ``"peer"`` or ``"client"``.
        congestion_control: ``"block"`` (wait for queue room) or ``"drop"``.
        max_frame_bytes: largest frame sent or delivered, bytes.
        max_queue_frames: received frames held until :meth:`receive`; more are dropped.
        config: extra Zenoh configuration, ``{"path/in/config": value}`` (JSON values).
    """

    def __init__(
        self,
        node: str | int,
        *,
        listen: Iterable[str] | str = ("tcp/127.0.0.1:0",),
        connect: Iterable[str] | str = (),
        prefix: str = DEFAULT_PREFIX,
        publish_key: str | None = None,
        subscribe_key: str | None = None,
        mode: str = "peer",
        congestion_control: str = "block",
        max_frame_bytes: int = MAX_FRAME_BYTES,
        max_queue_frames: int = 1024,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if zenoh is None:
            raise TransportConfigError(_MISSING)
        node_name = str(node)
        if not node_name or any(c in node_name for c in "/*$?#"):
            raise TransportConfigError(
                f"zenoh transport: node {node!r} must be a non-empty name without / * $ ? #"
            )
        if mode not in ("peer", "client"):
            raise TransportConfigError(
                f"zenoh transport: mode must be 'peer' or 'client', got {mode!r}"
            )
        if (
            isinstance(max_frame_bytes, bool)
            or not isinstance(max_frame_bytes, int)
            or max_frame_bytes < 1
        ):
            raise TransportConfigError(
                f"zenoh transport: max_frame_bytes must be an int ≥ 1, got {max_frame_bytes!r}"
            )
        if congestion_control not in ("block", "drop"):
            raise TransportConfigError(
                "zenoh transport: congestion_control must be 'block' or 'drop', "
                f"got {congestion_control!r}"
            )
        connect_eps = _endpoints(connect, "connect")
        listen_eps = _endpoints(listen, "listen")
        self.node = node_name
        self.mode = mode
        self.publish_key = publish_key if publish_key is not None else f"{prefix}/{node_name}"
        self.subscribe_key = subscribe_key if subscribe_key is not None else f"{prefix}/*"
        pub_ke = _key_expr(self.publish_key, "publish_key")
        sub_ke = _key_expr(self.subscribe_key, "subscribe_key")
        self.max_frame_bytes = max_frame_bytes
        ephemeral = any(ep.endswith(":0") for ep in listen_eps)

        cfg = zenoh.Config()
        settings: dict[str, Any] = {
            "mode": mode,
            "scouting/multicast/enabled": False,
            "listen/endpoints": listen_eps,
            "connect/endpoints": connect_eps,
        }
        if ephemeral:
            # The only way to learn the port the OS picked: the session's admin space.
            settings["adminspace/enabled"] = True
        settings.update(config or {})
        try:
            for path, value in settings.items():
                cfg.insert_json5(path, json.dumps(value))
        except Exception as err:
            raise TransportConfigError(f"zenoh transport: bad config: {_why(err)}") from None

        self._inbox = FrameInbox(self.stats, max_queue_frames)
        self._matched = threading.Event()
        try:
            self._session = zenoh.open(cfg)
        except Exception as err:
            self._inbox.close()
            raise TransportError(
                f"zenoh transport: cannot open a session (listen {listen_eps}, "
                f"connect {connect_eps}): {_why(err)}"
            ) from None
        try:
            congestion = {
                "block": zenoh.CongestionControl.BLOCK,
                "drop": zenoh.CongestionControl.DROP,
            }[congestion_control]
            self._congestion = congestion
            self._publisher = self._session.declare_publisher(
                pub_ke, express=True, congestion_control=congestion
            )
            self._publishers: dict[str, Any] = {self.publish_key: self._publisher}
            self._matching = self._publisher.declare_matching_listener(self._on_matching)
            if self._publisher.matching_status.matching:
                self._matched.set()
            self._subscriber = self._session.declare_subscriber(
                sub_ke, self._on_sample, allowed_origin=zenoh.Locality.REMOTE
            )
            self.locators: list[str] = self._bound_locators(listen_eps, ephemeral)
        except Exception as err:
            self._session.close()
            self._inbox.close()
            raise TransportError(
                f"zenoh transport: cannot declare its key expressions: {_why(err)}"
            ) from None

    def _bound_locators(self, listen_eps: list[str], ephemeral: bool) -> list[str]:
        if not ephemeral:
            return list(listen_eps)
        for reply in self._session.get(f"@/{self._session.zid()}/{self.mode}"):
            if reply.ok is not None:
                info = json.loads(reply.ok.payload.to_bytes())
                return [str(loc) for loc in info.get("locators", [])]
        return []  # pragma: no cover - the admin space always answers

    def _on_matching(self, status: Any) -> None:
        if status.matching:
            self._matched.set()
        else:
            self._matched.clear()

    def _on_sample(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        if len(data) > self.max_frame_bytes:
            self.stats.dropped["oversize"] += 1
            return
        if not data:
            self.stats.dropped["empty"] += 1
            return
        self._inbox.put(data, str(sample.key_expr))

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` seconds until some remote subscriber matches
        :attr:`publish_key` (frames sent before that reach nobody); True if one does."""
        return self._matched.wait(self._check_receive(timeout_s))

    @property
    def peers(self) -> int:
        """Number of Zenoh peers and routers this session is connected to."""
        info = self._session.info
        return len(info.peers_zid()) + len(info.routers_zid())

    def send(self, frame: bytes) -> None:
        """Publish one frame on :attr:`publish_key`."""
        self.send_to(self.publish_key, frame)

    def send_to(self, key: str, frame: bytes) -> None:
        """Publish one frame on the key expression ``key`` instead of :attr:`publish_key`
        (an air forwarding to one receiver); its publisher is declared on first use."""
        data = self._check_send(frame)
        publisher = self._publishers.get(key)
        if publisher is None:
            key_expr = _key_expr(key, "key")
            try:
                publisher = self._session.declare_publisher(
                    key_expr, express=True, congestion_control=self._congestion
                )
            except Exception as err:  # pragma: no cover - a closed session
                raise TransportError(
                    f"zenoh transport: cannot declare a publisher on {key!r}: {_why(err)}"
                ) from None
            self._publishers[key] = publisher
        try:
            publisher.put(data)
        except Exception:
            self.stats.send_errors += 1
        else:
            self.stats.frames_sent += 1
            self.stats.bytes_sent += len(data)

    def receive(self, timeout_s: float = 0.0) -> list[bytes]:
        """Frames received on :attr:`subscribe_key`, oldest first."""
        return self._inbox.take(self._check_receive(timeout_s))

    def receive_from(
        self, timeout_s: float = 0.0, max_frames: int | None = None
    ) -> list[tuple[str, bytes]]:
        """Like :meth:`receive`, as ``(key expression it was published on, frame)``
        pairs; at most ``max_frames`` (the rest stay queued, :meth:`fileno` readable)."""
        taken = self._inbox.take_from(self._check_receive(timeout_s), max_frames)
        return taken  # type: ignore[return-value]  # every sample has its key

    def fileno(self) -> int:
        """Readable while received frames are queued."""
        return self._inbox.fileno()

    def _close(self) -> None:
        try:
            self._session.close()
        finally:
            self._inbox.close()

    def __repr__(self) -> str:
        return (
            f"ZenohTransport(node={self.node!r}, publish={self.publish_key!r}, "
            f"subscribe={self.subscribe_key!r})"
        )
