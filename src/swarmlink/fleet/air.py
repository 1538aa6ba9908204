"""The medium between a node and its neighbours: a world's simulated air, or a radio.

**A world's air** (``swarmlink world|node|fleet --transport``, :data:`AIR_KINDS`). The
world listens on one air endpoint, ``host:port``; every node talks to it, and the
world's channel models decide who hears what (:mod:`swarmlink.fleet.world`). The
hello/welcome registration and the frames' bytes are the same over both transports:

* ``udp`` (default): the world's air socket is UDP ``host:port``; a node sends its
  hellos and frames from its own UDP socket, and the world answers and delivers to
  that socket's address.
* ``zenoh``: the world's Zenoh session listens on ``tcp/host:port`` (multicast
  scouting off); each node's session (peer mode, listening nowhere) connects to it,
  publishes its hellos and frames on ``swarmlink/air/tx/{robot id}`` and subscribes to
  ``swarmlink/air/rx/{robot id}``. The world subscribes to ``swarmlink/air/tx/*`` — the
  key names the sender, as a UDP source address does — and publishes each node's
  welcome and deliveries on its ``rx`` key (:class:`ZenohAirSocket`).

The MAVLink link to each simulated flight controller stays UDP either way (it stands
for the autopilot's serial link, not for the radio).

**A real radio** (``swarmlink node --radio``, :func:`parse_radio`): no world; the node's
signed frames are broadcast to its neighbours through the radio and arrive from them.
``xbee:PORT[@BAUD]`` is an XBee module in API mode on a serial port
(:class:`~swarmlink.transport.xbee.XBeeTransport`; default 230 400 baud).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from swarmlink.transport.base import Transport, TransportConfigError

__all__ = [
    "AIR_KINDS",
    "AIR_PREFIX",
    "RADIO_KINDS",
    "RadioSpec",
    "ZenohAirSocket",
    "check_air_kind",
    "node_air_transport",
    "parse_radio",
    "radio_transport",
    "rx_key",
    "tx_key",
]

#: Transports of a world's air, the first the default.
AIR_KINDS = ("udp", "zenoh")
#: Prefix of the Zenoh air's key expressions.
AIR_PREFIX = "swarmlink/air"
#: Real radios a node can fly with instead of a world's air.
RADIO_KINDS = ("xbee",)
_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
_RADIO_FORMAT = "expected xbee:PORT[@BAUD] (e.g. xbee:/dev/ttyUSB0@230400)"


def check_air_kind(kind: str) -> str:
    """``kind`` if it names a world's air transport (and its library is installed);
    else a one-line :class:`~swarmlink.transport.TransportConfigError`."""
    if kind not in AIR_KINDS:
        hint = "; a real radio is 'swarmlink node --radio xbee:PORT'" if kind == "xbee" else ""
        raise TransportConfigError(
            f"unknown air transport {kind!r} (choose from {', '.join(AIR_KINDS)}){hint}"
        )
    if kind == "zenoh":
        from swarmlink.transport.zenoh_transport import _MISSING, zenoh_available

        if not zenoh_available():
            raise TransportConfigError(_MISSING)
    return kind


def tx_key(robot_id: int | str) -> str:
    """The key a node publishes its hellos and frames on (Zenoh air)."""
    return f"{AIR_PREFIX}/tx/{robot_id}"


def rx_key(robot_id: int | str) -> str:
    """The key a node hears its welcome and deliveries on (Zenoh air)."""
    return f"{AIR_PREFIX}/rx/{robot_id}"


def _endpoint(host: str, port: int) -> str:
    return f"tcp/{host}:{port}"


def node_air_transport(kind: str, robot_id: int, air: tuple[str, int]) -> Transport:
    """A node's transport to the world's air endpoint ``air`` (host, port) over ``kind``."""
    check_air_kind(kind)
    if kind == "udp":
        from swarmlink.transport.udp import UdpTransport

        return UdpTransport(port=0, peers=[air])
    from swarmlink.transport.zenoh_transport import ZenohTransport

    return ZenohTransport(
        str(robot_id),
        listen=[],
        connect=[_endpoint(*air)],
        publish_key=tx_key(robot_id),
        subscribe_key=rx_key(robot_id),
        # Retry a world that is not listening (yet, or again) every 0.1 s to 1 s, not
        # Zenoh's 1 s to 4 s: a node registers soon after its world starts.
        config={"connect/retry": _RETRY},
    )


class ZenohAirSocket:
    """The world's air socket over Zenoh: the few datagram-socket calls the world makes
    (``recvfrom``, ``sendto``, ``fileno``, ``getsockname``, ``close``), on key expressions.

    ``recvfrom`` returns a frame published on some ``swarmlink/air/tx/{name}`` with the
    address ``(that key,)``; ``sendto(data, (key,))`` publishes on the matching
    ``swarmlink/air/rx/{name}``. Nothing waiting raises :class:`BlockingIOError`, and a
    publication Zenoh refuses raises :class:`OSError`, as a non-blocking socket would.

    Args:
        host, port: the tcp endpoint the world's session listens on (port 0: any).
        max_queue_frames: frames held until the world reads them.
    """

    def __init__(self, host: str, port: int, *, max_queue_frames: int = 1 << 16) -> None:
        from swarmlink.transport.zenoh_transport import ZenohTransport

        self.transport = ZenohTransport(
            "world",
            listen=[_endpoint(host, port)],
            publish_key=f"{AIR_PREFIX}/world",
            subscribe_key=tx_key("*"),
            max_queue_frames=max_queue_frames,
        )
        self._host = host
        bound = [loc for loc in self.transport.locators if loc.startswith("tcp/")]
        self._port = int(bound[0].rpartition(":")[2]) if bound else port

    def fileno(self) -> int:
        """Readable while frames wait."""
        return self.transport.fileno()

    def getsockname(self) -> tuple[str, int]:
        """(host, port) of the tcp endpoint the session listens on."""
        return self._host, self._port

    def recvfrom(self, _bufsize: int = 0) -> tuple[bytes, tuple[str]]:
        """The oldest frame and ``(the key it was published on,)``."""
        got = self.transport.receive_from(0.0, max_frames=1)
        if not got:
            raise BlockingIOError("no frame waiting")
        key, data = got[0]
        return data, (key,)

    def sendto(self, data: bytes, address: tuple[str, ...]) -> int:
        """Publish ``data`` on the rx key of the node that publishes on ``address[0]``."""
        name = address[0].rpartition("/")[2]
        errors = self.transport.stats.send_errors
        try:
            self.transport.send_to(rx_key(name), data)
        except Exception as err:  # closed, oversized: as a socket's error
            raise OSError(str(err)) from None
        if self.transport.stats.send_errors != errors:
            raise OSError(f"zenoh refused a publication on {rx_key(name)}")
        return len(data)

    def close(self) -> None:
        """Close the session."""
        self.transport.close()


@dataclass(frozen=True)
class RadioSpec:
    """A real radio named on the command line (:func:`parse_radio`)."""

    kind: str
    port: str
    baud_rate: int | None = None  #: None: the transport's default

    def __str__(self) -> str:
        baud = "" if self.baud_rate is None else f"@{self.baud_rate}"
        return f"{self.kind}:{self.port}{baud}"


def parse_radio(spec: str) -> RadioSpec:
    """``xbee:PORT[@BAUD]`` as a :class:`RadioSpec`; a malformed spec is a one-line
    :class:`~swarmlink.transport.TransportConfigError`."""
    kind, sep, rest = spec.partition(":")
    if not sep or not kind:
        raise TransportConfigError(f"--radio {spec!r}: {_RADIO_FORMAT}")
    if kind not in RADIO_KINDS:
        raise TransportConfigError(
            f"--radio {spec!r}: unknown radio {kind!r} (choose from {', '.join(RADIO_KINDS)})"
        )
    port, at, baud_text = rest.rpartition("@") if "@" in rest else (rest, "", "")
    if not port:
        raise TransportConfigError(f"--radio {spec!r}: no serial port; {_RADIO_FORMAT}")
    baud = None
    if at:
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise TransportConfigError(
                f"--radio {spec!r}: baud rate {baud_text!r} is not a positive integer"
            )
        baud = int(baud_text)
    return RadioSpec(kind, port, baud)


def radio_transport(radio: RadioSpec, **options: Any) -> Transport:
    """The transport of a real radio (extra ``options`` go to its transport class)."""
    from swarmlink.transport import make_transport

    if radio.baud_rate is not None:
        options["baud_rate"] = radio.baud_rate
    return make_transport(radio.kind, port=radio.port, **options)
