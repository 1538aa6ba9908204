"""Digests of short engine runs, to check that an optimisation changes no result (not a test).

Hashes, step by step, what seven short runs produce — positions, neighbour tables,
packets, inboxes, channel outcomes, λ̂2, velocities and ν — for large-swarm (failures;
20 % loss with u_r every 3 steps; power iteration), ghedini-2017 (also with targeted
failures), field-study and dispersal. The digests depend on the platform's floating
point (numpy's SIMD paths), so compare runs on one machine:

    python benchmarks/golden.py > before.txt
    (change the code)
    python benchmarks/golden.py | diff before.txt -      # prints nothing if unchanged
    python benchmarks/golden.py ghedini field             # only these cases
"""

import hashlib
import math
import sys

import numpy as np

from swarmlink.sim.build import build_engine
from swarmlink.sim.scenario import load_scenario


def digest(arrays) -> str:
    """First 16 hex digits of a SHA-256 over the arrays' dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


#: name: (preset, robots at large-swarm's density or None for the preset's, overrides, steps)
CASES = {
    "large300-fail": (
        "large-swarm",
        300,
        ["failures.kind=exponential", "failures.target_fraction=0.3"],
        40,
    ),
    "large300-every3": (
        "large-swarm",
        300,
        ["law.robustness_every_steps=3", "radio.channel.loss_prob=0.2"],
        30,
    ),
    "large300-power": ("large-swarm", 200, ["estimator.kind=power_iteration"], 30),
    "ghedini": ("ghedini-2017", None, [], 60),
    "ghedini-fail": (
        "ghedini-2017",
        None,
        ["failures.kind=targeted", "failures.targeted_count=3", "failures.targeted_time_s=2"],
        60,
    ),
    "field": ("field-study", None, [], 400),
    "dispersal": ("dispersal", None, [], 60),
}


def run_case(preset: str, n: int | None, extra: list[str], steps: int) -> str:
    """The digest of one case."""
    over = list(extra)
    if n is not None:
        side = math.sqrt(n / (1000 / 220.0**2))
        over += [
            f"robots.count={n}",
            f"robots.arena_m=[{side:.3f}, {side:.3f}]",
            "robots.require_connected=false",
        ]
    sc = load_scenario(preset, over)
    e = build_engine(sc)
    parts = []
    for _ in range(steps):
        r = e.step()
        parts += [
            r.positions_m,
            r.alive,
            r.table.sender,
            r.table.range_m,
            r.packets_receiver,
            r.packets_sender,
            r.packets_arrival_s,
            r.inbox.values,
            r.inbox.kind,
            r.attempts_delivered,
            r.pack.frame_bytes,
        ]
        if r.lambda2_estimate is not None:
            parts.append(r.lambda2_estimate)
        if e.last_law_output is not None:
            parts += [e.last_law_output.velocity_mps, e.last_law_output.vulnerability]
        if r.traffic_lines is not None:
            parts.append(np.asarray(repr(r.traffic_lines).encode()))
    return digest(parts)


def main() -> None:
    for name, case in CASES.items():
        if len(sys.argv) > 1 and name not in sys.argv[1:]:
            continue
        print(name, run_case(*case))


if __name__ == "__main__":
    main()
