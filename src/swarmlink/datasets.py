"""Reference data shipped with swarmlink (see ``swarmlink/data/NOTICE.md`` for sources)."""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ghedini_layout",
    "ghedini_obstacles",
    "lanzarote_waypoints",
    "load_a10s",
    "load_a100s",
    "parse_octave_cell",
]

_HEADER = re.compile(r"#\s*(name|type|rows|columns):\s*(.*)")


def _data_file(name: str) -> Path:
    return Path(str(resources.files("swarmlink") / "data" / name))


def parse_octave_cell(text: str, source: str = "<text>") -> list[NDArray[np.float64]]:
    """Parse an Octave *text*-format 1×K cell array of matrices into a list of arrays.

    Each element is announced by ``# name: <cell-element>``, ``# type: matrix``,
    ``# rows: N``, ``# columns: M`` and then N rows of M numbers. Raises ``ValueError``
    naming the source and line on malformed input.
    """
    lines = text.splitlines()
    matrices: list[NDArray[np.float64]] = []
    i = 0
    while i < len(lines):
        m = _HEADER.match(lines[i].strip())
        if m and m.group(1) == "name" and m.group(2).strip() == "<cell-element>":
            meta: dict[str, str] = {}
            j = i + 1
            while j < len(lines) and (hm := _HEADER.match(lines[j].strip())):
                meta[hm.group(1)] = hm.group(2).strip()
                j += 1
            if meta.get("type") != "matrix":
                raise ValueError(f"{source}:{i + 1}: cell element of type {meta.get('type')!r}")
            rows, cols = int(meta["rows"]), int(meta["columns"])
            block = []
            for k in range(rows):
                if j + k >= len(lines):
                    raise ValueError(f"{source}:{j + k + 1}: matrix truncated")
                row = lines[j + k].split()
                if len(row) != cols:
                    raise ValueError(
                        f"{source}:{j + k + 1}: expected {cols} numbers, got {len(row)}"
                    )
                block.append([float(x) for x in row])
            matrices.append(np.array(block, dtype=np.float64).reshape(rows, cols))
            i = j + rows
        else:
            i += 1
    return matrices


def load_a10s() -> list[NDArray[np.float64]]:
    """The 50 binary, symmetric, connected 10-node adjacency matrices of ``A10s.mat``."""
    path = _data_file("A10s.mat")
    return parse_octave_cell(path.read_text(), str(path))


def load_a100s() -> list[NDArray[np.float64]]:
    """The 50 binary, symmetric, connected 100-node adjacency matrices of ``A100s.mat``."""
    path = _data_file("A100s.mat")
    return parse_octave_cell(path.read_text(), str(path))


def ghedini_layout(network: int = 1) -> NDArray[np.float64]:
    """(20, 2) initial positions (m) of Ghedini's network ``1..4`` (50 × 50 m, R = 16 m)."""
    if network not in (1, 2, 3, 4):
        raise ValueError(f"network must be 1, 2, 3 or 4, got {network}")
    path = _data_file(f"ghedini-networks/init-{network}.csv")
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    return table[np.argsort(table[:, 0]), 1:3]


def ghedini_obstacles(network: int = 1) -> NDArray[np.float64]:
    """(100, 2) static obstacle points (m) stored with Ghedini's network ``1..4``.

    Drawn uniformly in x ∈ [55, 500], y ∈ [1, 50] m — a corridor ahead of the 50 × 50 m
    start area along +x, not inside it. Used only by collision avoidance (radius 2 m),
    see :func:`swarmlink.law.collision_avoidance`. Rows sorted by obstacle id 0–99.
    """
    if network not in (1, 2, 3, 4):
        raise ValueError(f"network must be 1, 2, 3 or 4, got {network}")
    path = _data_file(f"ghedini-networks/obstacles-{network}.csv")
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    return table[np.argsort(table[:, 0]), 1:3]


def lanzarote_waypoints() -> NDArray[np.float64]:
    """(10, 5) field-site targets: id, longitude (deg), latitude (deg), altitude (m), flag."""
    return np.loadtxt(_data_file("lanzarote-waypoints.csv"), delimiter=",")
