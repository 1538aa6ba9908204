"""The ground link: commands to nodes and their status back, signed like radio packets.

The field study kept a ground station and a manual backup beside the swarm's radio; so
does a fleet. Each node listens on a control UDP socket; the ground station sends it
commands and the node answers with its status, both as small JSON documents carried in
signed MAVLink 2 frames (:class:`swarmlink.transport.PacketLink`, the swarm key): the
ground is "robot" :data:`GROUND_ID`. A forged, tampered or replayed command is
rejected by the same verifier as a radio packet.

Commands (``{"cmd": …, "target": id | "all"}``):

=============  ==============================================================
``takeoff``    arm and take off to ``robots.altitude_m`` (no law yet)
``start``      run the control law (take off first if needed)
``stop``       stop the law: the vehicle holds its position
``land``       land
``override``   manual velocity ``"v": [east, north(, up)]`` m/s, replaces the law
``release``    end the override: back to the law (or hold when stopped)
``status``     answer with a status now (nodes also send one every 0.5 s)
=============  ==============================================================
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["COMMANDS", "GROUND_ID", "decode", "encode"]

#: The ground station's id on the control link (the transport's largest robot id).
GROUND_ID = 65535
COMMANDS = ("takeoff", "start", "stop", "land", "override", "release", "status")
#: Status fields a node reports.
STATUS_FIELDS = (
    "id",
    "t_s",
    "mode",
    "armed",
    "in_air",
    "neighbors",
    "lambda2",
    "valid",
    "queue",
    "loop_hz",
    "link_quality",
    "rejected",
)


def encode(doc: dict[str, Any]) -> bytes:
    """A control document as bytes (compact JSON, ≤ the transport's packet size)."""
    data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(data) > 1000:
        raise ValueError(f"control document of {len(data)} bytes is too long")
    return data


def decode(data: bytes) -> dict[str, Any] | None:
    """The document, or None if ``data`` is not a JSON object (never raises)."""
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return doc if isinstance(doc, dict) else None


def command(cmd: str, target: int | str = "all", **fields: Any) -> dict[str, Any]:
    """A command document; ValueError for an unknown command."""
    if cmd not in COMMANDS:
        raise ValueError(f"unknown command {cmd!r} (choose from {', '.join(COMMANDS)})")
    return {"cmd": cmd, "target": target, **fields}
