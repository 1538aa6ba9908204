"""The Buzz neighbour table, filled from received packet headers (SPEC §8).

Each packet header carries the sender's position. On receipt the receiver stores, for
that sender, the range and azimuth computed from its own position and the header
(azimuth from north toward east, radians in (−π, π]; elevation 0 on a 2-D swarm, as in
ROSBuzz, and the true elevation angle in 3-D). The entry stays until it is purged:

* ``periodic`` (ROSBuzz): the whole table is cleared every ``purge_period_steps``, so a
  robot that fell silent stays a "neighbour" for up to that long;
* ``every_tick`` (ARGoS): the table holds only this tick's receptions.

The table is a :class:`~swarmlink.runtime.cache.NeighborCache` whose values are
``(range_m, azimuth_rad, elevation_rad, east_m, north_m, up_m)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from swarmlink._kernels import COMPILE_MIN_ITEMS
from swarmlink.runtime.cache import NeighborCache

__all__ = ["TABLE_WIDTH", "NeighborEntries", "NeighborTable", "relative_geometry"]

TABLE_WIDTH = 6


def relative_geometry(offsets_m: NDArray[np.float64], planar: bool) -> NDArray[np.float64]:
    """(D, 6) ``range, azimuth, elevation, east, north, up`` of (D, 3) ENU offsets.

    ``planar``: range from the east/north offsets only and elevation 0 (ROSBuzz).
    From :data:`~swarmlink._kernels.COMPILE_MIN_ITEMS` planar offsets on, one compiled
    pass (:func:`_planar_geometry`) fills the table; :func:`_relative_geometry_reference`
    otherwise (a test binds the two bit for bit).
    """
    off = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
    if not planar or off.shape[0] < COMPILE_MIN_ITEMS:
        return _relative_geometry_reference(off, planar)
    east = np.empty(off.shape[0])
    north = np.empty(off.shape[0])
    out = _planar_geometry(np.ascontiguousarray(off), east, north)
    # The azimuth stays numpy's arctan2 (its SIMD loop is not libm's: same bits only
    # from the same loop), on contiguous columns (3x faster than on strided views).
    np.arctan2(east, north, out=out[:, 1])
    return out


def _relative_geometry_reference(
    offsets_m: NDArray[np.float64], planar: bool
) -> NDArray[np.float64]:
    """:func:`relative_geometry` in numpy (the reference of :func:`_planar_geometry`)."""
    off = np.asarray(offsets_m, dtype=np.float64).reshape(-1, 3)
    # Filled column by column (column_stack of six arrays costs as much as the trig).
    out = np.empty((off.shape[0], TABLE_WIDTH))
    horizontal = np.hypot(off[:, 0], off[:, 1])
    out[:, 1] = np.arctan2(off[:, 0], off[:, 1])
    out[:, 3:5] = off[:, :2]
    if planar:
        out[:, 0] = horizontal
        out[:, 2] = 0.0
        out[:, 5] = 0.0
    else:
        out[:, 0] = np.linalg.norm(off, axis=1)
        out[:, 2] = np.arctan2(off[:, 2], horizontal)
        out[:, 5] = off[:, 2]
    return out


@numba.njit(cache=True)
def _planar_geometry(off, east, north):  # pragma: no cover - compiled
    """The planar table of (D, 3) C-contiguous offsets ``off`` but its azimuth column
    (left unset), in one pass; ``east``/``north`` (D,) get the offsets' first two
    columns, contiguous, for the caller's arctan2. ``math.hypot`` is libm's hypot, the
    function numpy's ``np.hypot`` calls (no SIMD loop), so the ranges are the same bits;
    the reference's hypot on strided views was half the table's cost."""
    n = off.shape[0]
    out = np.empty((n, TABLE_WIDTH))
    for i in range(n):
        e = off[i, 0]
        u = off[i, 1]
        out[i, 0] = math.hypot(e, u)
        out[i, 2] = 0.0
        out[i, 3] = e
        out[i, 4] = u
        out[i, 5] = 0.0
        east[i] = e
        north[i] = u
    return out


@dataclass(frozen=True)
class NeighborEntries:
    """The table's current entries, grouped by receiver (sorted by receiver, sender id).

    Attributes:
        receiver: (E,) local receiver index.
        sender: (E,) neighbour's global id.
        range_m, azimuth_rad, elevation_rad: (E,) as stored at the last receipt.
        offset_m: (E, 3) east/north/up offset from receiver to neighbour (m).
        age: (E,) steps since the last receipt from that neighbour.
    """

    receiver: NDArray[np.int64]
    sender: NDArray[np.int64]
    range_m: NDArray[np.float64]
    azimuth_rad: NDArray[np.float64]
    elevation_rad: NDArray[np.float64]
    offset_m: NDArray[np.float64]
    age: NDArray[np.int64]

    @property
    def count(self) -> int:
        return int(self.receiver.size)


@dataclass(frozen=True)
class NeighborTable:
    """Neighbour-table policy: purge mode, period and planar geometry."""

    purge: Literal["periodic", "every_tick"] = "periodic"
    purge_period_steps: int = 200
    planar: bool = True

    def empty(self) -> NeighborCache:
        return NeighborCache.empty(TABLE_WIDTH)

    def receive(
        self,
        table: NeighborCache,
        step: int,
        receiver: NDArray[np.int64],
        sender_id: NDArray[np.int64],
        receiver_position_m: NDArray[np.float64],
        header_position_m: NDArray[np.float64],
    ) -> NeighborCache:
        """Store this step's receptions (one per delivered packet, in arrival order).

        Args:
            receiver: (D,) local receiver index; sender_id: (D,) global sender id.
            receiver_position_m: (D, 3) the receiver's own position now (ENU, m).
            header_position_m: (D, 3) the position the sender put in the header.
        """
        if self.purge == "periodic" and step > 0 and step % self.purge_period_steps == 0:
            table = table.purge(step)
        elif self.purge == "every_tick":
            table = table.purge(step)
        geometry = relative_geometry(header_position_m - receiver_position_m, self.planar)
        return table.merge(receiver, sender_id, geometry, step)

    def entries(self, table: NeighborCache, step: int) -> NeighborEntries:
        """The entries a script sees at ``step`` (after this step's receptions)."""
        if self.purge == "every_tick":
            table = table.purge(step)
        vals = table.values
        return NeighborEntries(
            receiver=table.receiver,
            sender=table.sender,
            range_m=vals[:, 0],
            azimuth_rad=vals[:, 1],
            elevation_rad=vals[:, 2],
            offset_m=vals[:, 3:6],
            age=step - table.arrived,
        )
