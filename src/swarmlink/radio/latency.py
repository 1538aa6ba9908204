"""Message latency: queueing + serial + airtime + processing, and the receiving tick.

Model (units: bytes, bit/s, seconds, steps). A message enqueued at sender step ``k0``
leaves in the packet of step ``k1 ≥ k0`` (``k1 − k0`` = the stack's ``sent_wait_steps``,
queueing delay ``(k1 − k0) · period``). From the sender's send time ``t_send`` the packet
reaches the receiver after::

    delay = processing_delay_s
          + serial: 2 × frame_bytes × serial_bits_per_byte / serial_baud   (host→radio, radio→host)
          + airtime: frame_bytes × 8 / rf_data_rate_bps + n_frames × frame_overhead_s

and the receiver's loop handles it at its first tick *strictly after* the arrival time
(Buzz processes incoming messages at the start of a step, and a packet arriving exactly
on a tick is taken as missing that tick). Receivers may run their own loop: tick ``m`` of a
robot with phase ``φ`` and period ``T`` is at ``φ + m·T``. All functions broadcast over
numpy arrays (one entry per link or per message).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LatencyModel",
    "airtime_s",
    "delivery_step",
    "eu_duty_cycle_limit",
    "queueing_delay_s",
    "tick_time_s",
]

# A tick within this fraction of a period after the arrival still counts as "at" the
# arrival (and so does not process it): keeps exact ties robust to float rounding.
_TICK_TOLERANCE = 1e-9


def airtime_s(
    frame_bytes: ArrayLike,
    rf_data_rate_bps: float,
    n_frames: ArrayLike = 1,
    frame_overhead_s: float = 0.0,
) -> NDArray[np.float64]:
    """On-air time of packets: ``frame_bytes · 8 / rate + n_frames · overhead`` (s)."""
    if not rf_data_rate_bps > 0:
        raise ValueError(f"rf_data_rate_bps must be > 0, got {rf_data_rate_bps}")
    if frame_overhead_s < 0:
        raise ValueError("frame_overhead_s must be >= 0")
    fb = np.asarray(frame_bytes, dtype=np.float64)
    if fb.size and fb.min() < 0:
        raise ValueError("frame_bytes must be >= 0")
    return fb * 8.0 / rf_data_rate_bps + np.asarray(n_frames, dtype=np.float64) * frame_overhead_s


@dataclass(frozen=True)
class LatencyModel:
    """Per-packet delay from send to arrival.

    Attributes:
        rf_data_rate_bps: over-the-air bit rate.
        frame_overhead_s: fixed time per frame on top of the payload bits (preamble,
            sync word, MAC header, listen-before-talk).
        serial_baud: host↔radio UART rate at each end (XbeeMav: 230 400), or None.
        serial_bits_per_byte: UART bits per byte (8N1 → 10).
        processing_delay_s: software delay (ROS topics, XbeeMav threads), both ends.
    """

    rf_data_rate_bps: float
    frame_overhead_s: float = 0.0
    serial_baud: float | None = None
    serial_bits_per_byte: int = 10
    processing_delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.rf_data_rate_bps > 0:
            raise ValueError("rf_data_rate_bps must be > 0")
        if self.frame_overhead_s < 0 or self.processing_delay_s < 0:
            raise ValueError("delays must be >= 0")
        if self.serial_baud is not None and not self.serial_baud > 0:
            raise ValueError("serial_baud must be > 0 or None")
        if self.serial_bits_per_byte < 1:
            raise ValueError("serial_bits_per_byte must be >= 1")

    def airtime_s(self, frame_bytes: ArrayLike, n_frames: ArrayLike = 1) -> NDArray[np.float64]:
        """On-air time (s) of packets of ``frame_bytes`` sent as ``n_frames`` frames."""
        return airtime_s(frame_bytes, self.rf_data_rate_bps, n_frames, self.frame_overhead_s)

    def serial_time_s(self, frame_bytes: ArrayLike) -> NDArray[np.float64]:
        """UART time (s) at both ends; 0 without a serial link."""
        fb = np.asarray(frame_bytes, dtype=np.float64)
        if self.serial_baud is None:
            return np.zeros(fb.shape)
        return 2.0 * fb * self.serial_bits_per_byte / self.serial_baud

    def link_delay_s(self, frame_bytes: ArrayLike, n_frames: ArrayLike = 1) -> NDArray[np.float64]:
        """Send-to-arrival delay (s): processing + serial + airtime."""
        return (
            self.processing_delay_s
            + self.serial_time_s(frame_bytes)
            + self.airtime_s(frame_bytes, n_frames)
        )


def tick_time_s(step: ArrayLike, phase_s: ArrayLike, period_s: ArrayLike) -> NDArray[np.float64]:
    """Time (s) of loop tick ``step`` of robots with this phase and period."""
    return np.asarray(phase_s, dtype=np.float64) + np.asarray(step, dtype=np.float64) * np.asarray(
        period_s, dtype=np.float64
    )


def delivery_step(
    send_time_s: ArrayLike,
    delay_s: ArrayLike,
    receiver_phase_s: ArrayLike,
    receiver_period_s: ArrayLike,
) -> NDArray[np.int64]:
    """Receiver step index whose tick first follows the arrival ``send_time_s + delay_s``.

    ``m = floor((t_arrival − φ) / T) + 1``: the first tick strictly after arrival (a tick
    within 1e-9 periods after the arrival also counts as "not after"). All arguments
    broadcast; steps before the receiver's tick 0 come out negative.
    """
    period = np.asarray(receiver_period_s, dtype=np.float64)
    if period.size and not np.all(period > 0):
        raise ValueError("receiver_period_s must be > 0")
    delay = np.asarray(delay_s, dtype=np.float64)
    if delay.size and delay.min() < 0:
        raise ValueError("delay_s must be >= 0")
    arrival = np.asarray(send_time_s, dtype=np.float64) + delay
    if not np.all(np.isfinite(arrival)):
        raise ValueError("send_time_s and delay_s must be finite")
    phase = np.asarray(receiver_phase_s, dtype=np.float64)
    ticks = (arrival - phase) / period
    return (np.floor(ticks + _TICK_TOLERANCE) + 1).astype(np.int64)


def queueing_delay_s(wait_steps: ArrayLike, period_s: ArrayLike) -> NDArray[np.float64]:
    """Time (s) messages spent in the outbound FIFO (the stack's ``sent_wait_steps``)."""
    return np.asarray(wait_steps, dtype=np.float64) * np.asarray(period_s, dtype=np.float64)


def eu_duty_cycle_limit(n_channels: int) -> float:
    """XBee SX 868 effective duty cycle under EU rules: ``channels × 100 s / 3600 s`` (≤ 1).

    (100 s of transmission per hour per 200 kHz channel, spread by frequency agility.)
    """
    if n_channels < 1:
        raise ValueError("n_channels must be >= 1")
    return min(1.0, n_channels * 100.0 / 3600.0)
