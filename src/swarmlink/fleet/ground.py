"""The ground station: commands to every node or one, their status, a live view (rich).

It talks to the nodes' control sockets (:mod:`swarmlink.fleet.control`) with signed
frames; each node answers with its status twice a second: flight mode, neighbours, its
λ̂2 and whether it is valid, its packet queue, its loop rate and link quality (the
fraction of the packets its table's neighbours should have sent it in the last 20
steps that arrived).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmlink.fleet import control

__all__ = ["GroundStation", "status_table"]


class GroundStation:
    """Sends commands, collects statuses. Build with :meth:`for_fleet` or directly."""

    def __init__(self, link, port: int) -> None:
        self.link = link
        self.port = port
        self.status: dict[int, dict[str, Any]] = {}
        self.sent: list[dict[str, Any]] = []

    @classmethod
    def for_fleet(cls, key_file: str | Path | None = None, port: int = 0) -> GroundStation:
        from swarmlink.transport import PacketLink, load_swarm_key
        from swarmlink.transport.udp import UdpTransport

        transport = UdpTransport(port=port)
        return cls(
            PacketLink(transport, load_swarm_key(key_file), control.GROUND_ID, check_sender=False),
            transport.port,
        )

    def set_nodes(self, control_ports: dict[int, int], host: str = "127.0.0.1") -> None:
        for port in control_ports.values():
            self.link.transport.add_peer((host, port))

    def send(self, cmd: str, target: int | str = "all", **fields: Any) -> None:
        """Send a command (:data:`swarmlink.fleet.control.COMMANDS`) to all or one robot."""
        doc = control.command(cmd, target, **fields)
        self.sent.append(doc)
        self.link.send_packet(control.encode(doc))

    def poll(self, timeout_s: float = 0.0) -> None:
        for got in self.link.receive_packets(timeout_s):
            doc = control.decode(got.packet)
            if doc is not None and doc.get("id") == got.sender_id:
                doc["received_s"] = time.monotonic()
                self.status[int(got.sender_id)] = doc

    def wait_until(
        self,
        predicate: Callable[[dict], bool],
        timeout_s: float,
        abort: Callable[[], None] | None = None,
    ) -> float | None:
        """Poll until ``predicate(status)`` holds; the time it took, or None on timeout.

        ``abort()`` runs between polls (it raises to give up early)."""
        start = time.monotonic()
        while time.monotonic() - start < timeout_s:
            if abort is not None:
                abort()
            self.poll(0.1)
            if self.status and predicate(self.status):
                return time.monotonic() - start
        return None

    def watch(self, duration_s: float, *, live: bool = False) -> None:
        """Collect statuses for ``duration_s``; with ``live``, show them as a table."""
        end = time.monotonic() + duration_s
        if not live:
            while time.monotonic() < end:
                self.poll(0.1)
            return
        from rich.live import Live

        with Live(status_table(self.status), refresh_per_second=4, transient=False) as view:
            while time.monotonic() < end:
                self.poll(0.1)
                view.update(status_table(self.status))

    def summary(self) -> dict[str, Any]:
        return {
            "commands_sent": len(self.sent),
            "statuses": {
                str(k): {f: v.get(f) for f in control.STATUS_FIELDS}
                for k, v in sorted(self.status.items())
            },
            "rejected": self.link.counters.as_dict(),
        }

    def close(self) -> None:
        self.link.close()


def status_table(status: dict[int, dict[str, Any]]):
    """A rich table of the nodes' last statuses."""
    from rich.table import Table

    table = Table(title="swarmlink ground station", title_justify="left")
    for col in (
        "robot",
        "mode",
        "air",
        "nbrs",
        "λ̂2",
        "valid",
        "queue",
        "loop Hz",
        "link",
        "rej.",
        "age s",
    ):
        table.add_column(col, justify="right")
    now = time.monotonic()

    def num(v: Any, spec: str) -> str:
        return "—" if v is None else format(v, spec)

    for robot, s in sorted(status.items()):
        table.add_row(
            str(robot),
            str(s.get("mode")),
            "yes" if s.get("in_air") else "no",
            str(s.get("neighbors")),
            num(s.get("lambda2"), ".3f"),
            "—" if s.get("valid") is None else ("yes" if s["valid"] else "no"),
            str(s.get("queue")),
            num(s.get("loop_hz"), ".2f"),
            num(s.get("link_quality"), ".0%"),
            str(s.get("rejected")),
            f"{now - s.get('received_s', now):.1f}",
        )
    return table
