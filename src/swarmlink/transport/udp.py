"""UDP transport: one datagram per frame, on loopback by default.

A :class:`UdpTransport` binds one socket (``port=0`` picks a free port: read
:attr:`UdpTransport.port`) and sends every frame to each of its peers. Datagrams over
``max_frame_bytes`` are dropped on receive (counted as ``"oversize"``), never
truncated into something that looks like a frame; a peer that is not listening is
a ``send_errors`` count, not an exception.
"""

from __future__ import annotations

import select
import socket
from collections.abc import Iterable

from swarmlink.transport.base import Transport, TransportConfigError, TransportError
from swarmlink.transport.mavlink import MAX_FRAME_BYTES

__all__ = ["DEFAULT_HOST", "Address", "UdpTransport", "parse_address"]

#: Loopback: robot processes on one machine.
DEFAULT_HOST = "127.0.0.1"

Address = tuple[str, int]


def _check_port(port: object, what: str) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 0xFFFF:
        raise TransportConfigError(
            f"udp transport: {what} must be an int in [0, 65535], got {port!r}"
        )
    return port


def parse_address(address: str | tuple[str, int]) -> Address:
    """``("host", port)`` from a tuple or a ``"host:port"`` string (IPv4 or a name)."""
    if isinstance(address, str):
        host, sep, port_text = address.rpartition(":")
        if not sep or not host or not port_text.isdigit():
            raise TransportConfigError(
                f"udp transport: peer {address!r} is not 'host:port' (e.g. '127.0.0.1:14550')"
            )
        port = int(port_text)
    elif isinstance(address, (tuple, list)) and len(address) == 2:
        host, port = address
    else:
        raise TransportConfigError(
            f"udp transport: peer {address!r} is neither 'host:port' nor (host, port)"
        )
    if not isinstance(host, str) or not host:
        raise TransportConfigError(
            f"udp transport: peer host must be a non-empty str, got {host!r}"
        )
    port = _check_port(port, "peer port")
    if port == 0:
        raise TransportConfigError(f"udp transport: peer {host}:0 has no port")
    return host, port


class UdpTransport(Transport):
    """Frames as UDP datagrams between robot processes.

    Args:
        host: address to bind (default loopback).
        port: port to bind; 0 = an ephemeral port (see :attr:`port`).
        peers: where :meth:`send` sends, ``(host, port)`` or ``"host:port"``.
        max_frame_bytes: largest datagram sent or accepted, bytes (default: the largest
            MAVLink transport frame, 2232).
        receive_buffer_bytes: the socket's receive buffer (SO_RCVBUF), bytes; ``None``
            keeps the system default.
        max_frames_per_receive: most frames one :meth:`receive` returns (the rest wait
            in the socket), so a flood cannot stall the robot loop.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        peers: Iterable[str | tuple[str, int]] = (),
        *,
        max_frame_bytes: int = MAX_FRAME_BYTES,
        receive_buffer_bytes: int | None = None,
        max_frames_per_receive: int = 1024,
    ) -> None:
        super().__init__()
        if not isinstance(host, str) or not host:
            raise TransportConfigError(f"udp transport: host must be a non-empty str, got {host!r}")
        port = _check_port(port, "port")
        if isinstance(peers, (str, bytes)):
            peers = [peers]  # one "host:port" string
        self.peers: list[Address] = [parse_address(p) for p in peers]
        for name, value, low, high in (
            ("max_frame_bytes", max_frame_bytes, 1, 65507),
            ("max_frames_per_receive", max_frames_per_receive, 1, 1 << 20),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise TransportConfigError(
                    f"udp transport: {name} must be an int in [{low}, {high}], got {value!r}"
                )
        self.max_frame_bytes = max_frame_bytes
        self._max_per_receive = max_frames_per_receive
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if receive_buffer_bytes is not None:
                self._sock.setsockopt(
                    socket.SOL_SOCKET, socket.SO_RCVBUF, int(receive_buffer_bytes)
                )
            self._sock.bind((host, port))
        except OSError as err:
            self._sock.close()
            raise TransportError(
                f"udp transport: cannot bind {host}:{port}: {err.strerror or err}"
            ) from None
        except (TypeError, ValueError, OverflowError) as err:
            self._sock.close()
            raise TransportConfigError(f"udp transport: {err}") from None
        self._sock.setblocking(False)
        self.address: Address = self._sock.getsockname()[:2]

    @property
    def port(self) -> int:
        """The bound port."""
        return self.address[1]

    def add_peer(self, address: str | tuple[str, int]) -> None:
        """Also send to ``address`` from now on."""
        peer = parse_address(address)
        if peer not in self.peers:
            self.peers.append(peer)

    def send(self, frame: bytes) -> None:
        """Send ``frame`` to every peer (one datagram each)."""
        data = self._check_send(frame)
        for peer in self.peers:
            try:
                self._sock.sendto(data, peer)
            except OSError:
                # Unreachable peer, full buffer, refused (ICMP): the frame to it is lost.
                self.stats.send_errors += 1
            else:
                self.stats.frames_sent += 1
                self.stats.bytes_sent += len(data)

    def receive(self, timeout_s: float = 0.0) -> list[bytes]:
        """Datagrams that arrived (up to ``max_frames_per_receive``), oldest first."""
        timeout = self._check_receive(timeout_s)
        if timeout > 0.0:
            select.select([self._sock], [], [], timeout)
        frames: list[bytes] = []
        cap = self.max_frame_bytes
        errors = 0
        while len(frames) < self._max_per_receive:
            try:
                data = self._sock.recv(cap + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # e.g. ECONNREFUSED reported for an earlier send: not a frame, go on.
                errors += 1
                if errors > 16:
                    break
                continue
            if len(data) > cap or not data:
                self.stats.dropped["oversize" if data else "empty"] += 1
                continue
            frames.append(data)
            self.stats.frames_received += 1
            self.stats.bytes_received += len(data)
        return frames

    def fileno(self) -> int:
        """The socket's descriptor."""
        return self._sock.fileno()

    def _close(self) -> None:
        self._sock.close()

    def __repr__(self) -> str:
        return f"UdpTransport({self.address[0]}:{self.address[1]}, peers={len(self.peers)})"
