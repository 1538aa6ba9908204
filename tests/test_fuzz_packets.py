"""Fuzzed packets: every corrupt packet is a CorruptPacketError, never wrong output.

Seeded mutations of realistic packets (the field traffic's messages, a compact binary
flood record, nested tables): bit flips, byte overwrites with the CRC recomputed (so the
structural checks, not the CRC, must catch them), truncation, extension, splices of two
packets and random bytes. ``N_DEFAULT`` cases in the default run, ``N_LONG`` under
``pytest -m fuzz``. The hypothesis tests in test_radio_codec.py cover the same ground
with shrinking; this file is the high-volume, seeded run.

Found while writing it: the compact rows of :mod:`swarmlink.radio.compact` contain NUL
bytes, and Buzz strings are C strings, so ``encode_packet`` refuses a raw compact row
("NUL characters are not allowed"). The codec has since gained a binary string value
(``bytes``, type code 16, the same ``3 + n`` bytes a string costs), which is how
:mod:`swarmlink.radio.wire` carries them (issue 10); the hex-coded row below still
exercises long strings.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from swarmlink.radio import codec
from swarmlink.radio.codec import CorruptPacketError, Message, PacketHeader
from swarmlink.radio.compact import RecordLayout

N_DEFAULT = 20_000
N_LONG = 1_000_000
POSITION_RECORD = RecordLayout(("u2", "u2", "f4", "f4"))


def _recrc(raw: bytes) -> bytes:
    crc = zlib.crc32(raw[8:], zlib.crc32(raw[:4]))
    return raw[:4] + struct.pack(">I", crc) + raw[8:]


def _packet(rng: np.random.Generator) -> bytes:
    sender = int(rng.integers(0, 0x10000))
    records = np.column_stack(
        [rng.integers(0, 100, 3), rng.integers(0, 65536, 3), rng.normal(0, 50, (3, 2))]
    )
    messages = [
        Message(f"{sender}floatcounter", float(rng.normal())),
        Message(f"{sender}secondhop", ",".join(str(i) for i in rng.integers(0, 999, 4))),
        # Compact rows travel hex-coded here: raw rows hold NUL bytes, which a Buzz
        # (C) string cannot carry — the codec refuses them (see the module docstring).
        Message("fs", POSITION_RECORD.encode(records).hex()),
        Message("t", {1: 2.5, "k": {"n": None, 3: "x"}}),
        Message("n", int(rng.integers(-(2**31), 2**31))),
    ]
    keep = rng.random(len(messages)) < 0.7
    header = PacketHeader(
        sender_id=sender,
        send_time_s=float(rng.uniform(0, 1e5)),
        latitude_deg=float(rng.uniform(-90, 90)),
        longitude_deg=float(rng.uniform(-180, 180)),
        altitude_m=float(rng.uniform(-100, 1e4)),
        packet_number=int(rng.integers(0, 0x10000)),
    )
    return codec.encode_packet(header, [m for m, k in zip(messages, keep, strict=True) if k])


def _mutate(rng: np.random.Generator, raw: bytes, other: bytes) -> tuple[bytes, bool]:
    """A mutated packet and whether its CRC was recomputed (a forged packet)."""
    data = bytearray(raw)
    kind = int(rng.integers(6))
    if kind == 0:  # bit flips
        for bit in rng.integers(0, 8 * len(data), int(rng.integers(1, 9))):
            data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data), False
    if kind == 1:  # overwrite bytes past the header, CRC recomputed
        for pos in rng.integers(codec.PACKET_HEADER_BYTES, len(data), int(rng.integers(1, 4))):
            data[pos] = int(rng.integers(256))
        return _recrc(bytes(data)), True
    if kind == 2:  # truncate
        return bytes(data[: int(rng.integers(0, len(data)))]), bool(rng.random() < 0.5)
    if kind == 3:  # extend with junk
        return bytes(data) + rng.bytes(int(rng.integers(1, 64))), bool(rng.random() < 0.5)
    if kind == 4:  # splice two packets
        cut = int(rng.integers(1, min(len(data), len(other))))
        return _recrc(bytes(data[:cut]) + other[cut:]), True
    return rng.bytes(int(rng.integers(0, 300))), False


def _fuzz(seed: int, n: int) -> dict[str, int]:
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    outcome = {"rejected": 0, "faithful": 0}
    base = [_packet(rng) for _ in range(64)]
    for k in range(n):
        raw = base[k % len(base)]
        mutated, forged = _mutate(rng, raw, base[(k * 7 + 3) % len(base)])
        if forged:
            mutated = _recrc(mutated) if len(mutated) >= 8 else mutated
        try:
            packet = codec.decode_packet(mutated)
        except CorruptPacketError:
            outcome["rejected"] += 1
            continue
        # Accepted: it must be exactly what its bytes say (no silently wrong output).
        assert codec.encode_packet(packet.header, packet.messages) == mutated
        if not forged:
            assert mutated == raw  # only a no-op mutation passes the CRC
        outcome["faithful"] += 1
    return outcome


def test_fuzzed_packets_are_rejected_or_read_faithfully():
    outcome = _fuzz(2026, N_DEFAULT)
    assert outcome["rejected"] > 0.9 * N_DEFAULT


def test_compact_payloads_of_any_length_decode_or_raise():
    rng = np.random.default_rng(3)
    for _ in range(500):
        blob = rng.bytes(int(rng.integers(0, 200)))
        try:
            rows = POSITION_RECORD.decode(blob)
        except CorruptPacketError:
            assert len(blob) % POSITION_RECORD.itemsize
            continue
        assert rows.shape == (len(blob) // POSITION_RECORD.itemsize, 4)


@pytest.mark.fuzz
def test_fuzzed_packets_long():
    outcome = _fuzz(7, N_LONG)
    assert outcome["rejected"] > 0.9 * N_LONG
