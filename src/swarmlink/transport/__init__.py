"""Transports for robot processes: signed MAVLink 2 frames over UDP, Zenoh or XBee.

Each robot runs as its own process and sends, every step, the simulator's packet
(:func:`swarmlink.radio.codec.encode_packet`: 40-byte field header + Buzz buffer) to
its neighbours. This package frames that packet as MAVLink 2, signs it with the
swarm's key, and moves the frames over a medium::

    from swarmlink.transport import PacketLink, load_swarm_key, make_transport

    key = load_swarm_key()                     # $SWARMLINK_SWARM_KEY or a key file
    with PacketLink(make_transport("udp", port=0, peers=["127.0.0.1:14601"]), key, 24) as link:
        link.send_packet(packet)               # bytes from encode_packet
        for got in link.receive_packets(timeout_s=0.1):
            got.sender_id, got.packet          # verified: signature, freshness, sender

Layers: :mod:`~swarmlink.transport.mavlink` (:class:`Framer`, :class:`Verifier`,
:class:`SwarmKey`), the media (:class:`UdpTransport`, :class:`ZenohTransport`,
:class:`XBeeTransport`, all :class:`Transport`), and :class:`PacketLink` joining them.
:mod:`~swarmlink.transport.xbee_emulator` emulates XBee modules on pseudo-terminals.

Wire format
-----------
One packet of ``n`` bytes → ``k = ⌈n / 249⌉`` (≤ 8) signed MAVLink 2 V2_EXTENSION
frames, concatenated into one transport frame (one UDP datagram, one Zenoh sample,
one XBee frame that is cut into fragments). Each MAVLink frame:

============  =====  ======================================================================
field         bytes  content
============  =====  ======================================================================
magic         1      0xFD
len           1      payload bytes after MAVLink 2's zero truncation (≤ 254)
incompat      1      0x01 (signed)
compat        1      0
seq           1      per-sender frame counter
sysid         1      robot id & 0xFF
compid        1      sender's component (191 = onboard computer)
msgid         3      248 (V2_EXTENSION)
payload       ≤ 254  message_type u16 (bits 0–7: packet bytes in this part, 8–11: part
                     index, 12–14: part count − 1, 15: set — MAVLink's local range),
                     target network/system/component
                     (0, 0, 0 = broadcast), then the packet bytes (≤ 249)
checksum      2      CRC-16/MCRF4XX with CRC_EXTRA 8
link_id       1      robot id >> 8
timestamp     6      10 µs units since 2015-01-01 (strictly increasing per sender)
signature     6      SHA-256(key ‖ every byte from magic through timestamp)[:6]
============  =====  ======================================================================

Overhead: :data:`FRAME_OVERHEAD_BYTES` = **30 bytes per MAVLink frame** (a 230-byte
field packet becomes a ≤ 260-byte frame), fewer when MAVLink truncates zero bytes at
the end of a part; :func:`framed_size_max` gives the bound for any packet size. The
simulator charges the packet (its Buzz buffer) only: framing is transport overhead.
XBee adds :data:`~swarmlink.transport.xbee.FRAGMENT_HEADER_BYTES` = 4 bytes per RF
fragment (≤ NP bytes each); UDP and Zenoh add their own headers below that.

Security
--------
Protected, against anyone without the swarm key: authenticity and integrity (a forged,
tampered — any changed byte —, unsigned or malformed frame is rejected), and replay
(per stream ``(sysid, compid, link_id)``, i.e. per robot process, a frame is accepted
only if its timestamp is newer than the last accepted one; late or duplicated frames
are rejected as replays). The signature is checked before any state changes, so a
forged frame with a future timestamp cannot lock a sender out (pymavlink's own check
can be, see ``tests/test_transport_mavlink.py``). Clock bounds: a timestamp more than
``max_future_s`` (60 s) ahead of the receiver's clock is rejected, and a stream the
receiver has not seen must start within ``max_past_s`` (60 s) of it — so robots need
wall clocks within a minute (GPS or NTP); a restarted sender is accepted again at once
(its clock moved on), a restarted receiver may accept frames up to ``max_past_s`` old.

Not protected: confidentiality (packets travel in clear; anyone can read positions
and messages), and insiders — every key holder can sign as any robot, since the key is
shared. A 48-bit signature is MAVLink's: fine against online forgery, not a long-term
MAC. Rejections are counted per reason (:class:`VerifierCounters`); none raises.

Provisioning the key
--------------------
Make one key per swarm and give it to every robot and ground station::

    python -c "from swarmlink.transport import SwarmKey; SwarmKey.generate().save('swarm.key')"

:func:`load_swarm_key` reads, in order: a key file passed to it, ``$SWARMLINK_SWARM_KEY``
(64 hex digits), the file named by ``$SWARMLINK_SWARM_KEY_FILE``. A key file holds 64
hex digits (what :meth:`SwarmKey.save` writes, mode 0600) or 32 raw bytes; a file that
group or others can read draws a warning. Log :attr:`SwarmKey.key_id` (first 8 bytes
of SHA-256 of the key) to check that robots share a key; the key itself is never shown
(``repr`` and every error message are redacted).
"""

from __future__ import annotations

import difflib
import importlib
import inspect
from typing import Any

from swarmlink.transport.base import (
    FrameInbox,
    Transport,
    TransportClosedError,
    TransportConfigError,
    TransportError,
    TransportStats,
)
from swarmlink.transport.link import PacketLink
from swarmlink.transport.mavlink import (
    DEFAULT_COMPONENT_ID,
    FRAME_OVERHEAD_BYTES,
    KEY_ENV,
    KEY_FILE_ENV,
    MAX_FRAME_BYTES,
    MAX_PACKET_BYTES,
    PART_PAYLOAD_BYTES,
    Accepted,
    Framer,
    FramingError,
    Reject,
    Rejected,
    SwarmKey,
    SwarmKeyError,
    Verifier,
    VerifierCounters,
    framed_size_max,
    load_swarm_key,
    peek_sender,
)
from swarmlink.transport.udp import UdpTransport

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "FRAME_OVERHEAD_BYTES",
    "KEY_ENV",
    "KEY_FILE_ENV",
    "MAX_FRAME_BYTES",
    "MAX_PACKET_BYTES",
    "PART_PAYLOAD_BYTES",
    "TRANSPORT_KINDS",
    "Accepted",
    "FrameInbox",
    "Framer",
    "FramingError",
    "PacketLink",
    "Reject",
    "Rejected",
    "SwarmKey",
    "SwarmKeyError",
    "Transport",
    "TransportClosedError",
    "TransportConfigError",
    "TransportError",
    "TransportStats",
    "UdpTransport",
    "Verifier",
    "VerifierCounters",
    "XBeeTransport",
    "ZenohTransport",
    "framed_size_max",
    "load_swarm_key",
    "make_transport",
    "peek_sender",
]

#: ``kind`` → (module, class) of :func:`make_transport`.
TRANSPORT_KINDS: dict[str, tuple[str, str]] = {
    "udp": ("swarmlink.transport.udp", "UdpTransport"),
    "zenoh": ("swarmlink.transport.zenoh_transport", "ZenohTransport"),
    "xbee": ("swarmlink.transport.xbee", "XBeeTransport"),
}
_LAZY = {"ZenohTransport": "zenoh", "XBeeTransport": "xbee"}


def _transport_class(kind: str) -> type[Transport]:
    module, name = TRANSPORT_KINDS[kind]
    return getattr(importlib.import_module(module), name)


def __getattr__(name: str) -> Any:
    # Zenoh and XBee load on first use (digi-xbee takes a tenth of a second to import).
    if name in _LAZY:
        return _transport_class(_LAZY[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_transport(kind: str = "udp", **options: Any) -> Transport:
    """A transport of ``kind`` (``"udp"``, ``"zenoh"`` or ``"xbee"``) built from its
    keyword options (those of :class:`UdpTransport`, :class:`ZenohTransport`,
    :class:`XBeeTransport`); a bad kind, an unknown or missing option, or a missing
    optional dependency is a one-line :class:`TransportConfigError`."""
    if kind not in TRANSPORT_KINDS:
        raise TransportConfigError(
            f"unknown transport kind {kind!r} (choose from {', '.join(TRANSPORT_KINDS)})"
        )
    cls = _transport_class(kind)
    params = {
        n: p
        for n, p in inspect.signature(cls.__init__).parameters.items()
        if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }
    for name in options:
        if name not in params:
            close = difflib.get_close_matches(name, params, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise TransportConfigError(
                f"{kind} transport: unknown option {name!r}{hint}; options: {', '.join(params)}"
            )
    for name, p in params.items():
        if p.default is p.empty and name not in options:
            raise TransportConfigError(f"{kind} transport: option {name!r} is required")
    return cls(**options)
