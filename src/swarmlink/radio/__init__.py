"""The radio layer (SPEC §8): Buzz message sizes, packet stack, channels, latency.

* :mod:`~swarmlink.radio.codec` — Buzz serialisation of ``(topic, value)`` messages and
  the packet format; vectorized message-size helpers for the engine (bytes).
* :mod:`~swarmlink.radio.stack` — per-robot outbound FIFOs and the 190-byte packet
  budget, frame-size check and frame pacing, for all robots at once (or one).
* :mod:`~swarmlink.radio.channel` — delivery per directed link: ideal disk, Bernoulli,
  log-distance + shadowing, Gilbert–Elliott; XBee presets.
* :mod:`~swarmlink.radio.latency` — airtime, serial and processing delay; receiving tick.
* :mod:`~swarmlink.radio.rng` — counter-based per-link random draws.

A swarm-engine step uses them in this order: ``enqueue`` this step's messages (sizes from
the codec helpers) → ``pack`` → candidate links of transmitting robots within
``channel.candidate_range_m()`` → ``channel.deliver`` → ``delivery_step`` of each
delivered link → ``deliver_messages`` to expand packets into received messages.
"""

from swarmlink.radio.channel import (
    BernoulliDisk,
    Channel,
    ChannelState,
    GilbertElliott,
    IdealDisk,
    LogDistance,
    RadioPreset,
    free_space_loss_db,
    link_keys,
    xbee868,
    xbeepro900hp,
)
from swarmlink.radio.codec import (
    CorruptPacketError,
    Message,
    Packet,
    PacketHeader,
    decode_message,
    decode_packet,
    encode_message,
    encode_packet,
    message_size,
    value_size,
)
from swarmlink.radio.latency import (
    LatencyModel,
    airtime_s,
    delivery_step,
    eu_duty_cycle_limit,
    queueing_delay_s,
    tick_time_s,
)
from swarmlink.radio.rng import link_hash, link_uniform, seed_key
from swarmlink.radio.stack import (
    DeliveredMessages,
    EnqueueResult,
    PackResult,
    StackConfig,
    StackCounters,
    StackState,
    deliver_messages,
    enqueue,
    init_stack,
    pack,
)

__all__ = [
    "BernoulliDisk",
    "Channel",
    "ChannelState",
    "CorruptPacketError",
    "DeliveredMessages",
    "EnqueueResult",
    "GilbertElliott",
    "IdealDisk",
    "LatencyModel",
    "LogDistance",
    "Message",
    "PackResult",
    "Packet",
    "PacketHeader",
    "RadioPreset",
    "StackConfig",
    "StackCounters",
    "StackState",
    "airtime_s",
    "decode_message",
    "decode_packet",
    "deliver_messages",
    "delivery_step",
    "encode_message",
    "encode_packet",
    "enqueue",
    "eu_duty_cycle_limit",
    "free_space_loss_db",
    "init_stack",
    "link_hash",
    "link_keys",
    "link_uniform",
    "message_size",
    "pack",
    "queueing_delay_s",
    "seed_key",
    "tick_time_s",
    "value_size",
    "xbee868",
    "xbeepro900hp",
]
