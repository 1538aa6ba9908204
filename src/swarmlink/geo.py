"""GPS-style positions: latitude/longitude ↔ local north/east metres, range and azimuth.

The field stack (ROSBuzz) turns the sender's GPS fix carried in every packet into a
neighbour entry with a local *equirectangular* approximation on a sphere of radius
6 371 000 m: ``north = R·Δlat``, ``east = R·Δlon·cos(lat)`` (angles in radians), range
``√(north² + east²)``, azimuth ``atan2(east, north)`` (from north toward east, in
``(−π, π]``), elevation always 0. This module reproduces that, vectorized.

Conventions: angles in degrees at the API (latitude, longitude) and radians for
azimuths; local frames are ENU — ``x`` east, ``y`` north, ``z`` up, in metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "EARTH_RADIUS_M",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "haversine_m",
    "local_to_geodetic",
    "north_east_m",
    "points_in_polygon",
    "range_azimuth",
]

#: Sphere radius used by ROSBuzz for its GPS → range/bearing conversion.
EARTH_RADIUS_M = 6_371_000.0


def _wrap_degrees(delta_deg: NDArray[np.float64]) -> NDArray[np.float64]:
    """Longitude differences wrapped into [−180, 180) so the antimeridian is harmless."""
    return (delta_deg + 180.0) % 360.0 - 180.0


def north_east_m(
    lat_deg: ArrayLike,
    lon_deg: ArrayLike,
    origin_lat_deg: ArrayLike,
    origin_lon_deg: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local (north, east) offsets in metres of points from an origin (broadcasting).

    Uses the cosine of the *origin* latitude, so :func:`local_to_geodetic` is its exact
    inverse. (ROSBuzz uses the target's latitude; see :func:`range_azimuth`. The two
    differ by millimetres over the few hundred metres of a field.)
    """
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    # A float origin stays a Python float: the same float64 subtraction, without a 0-d
    # array operand (which costs numpy ~0.4 µs more per operation).
    lat0 = origin_lat_deg if type(origin_lat_deg) is float else np.asarray(origin_lat_deg, float)
    lon0 = origin_lon_deg if type(origin_lon_deg) is float else np.asarray(origin_lon_deg, float)
    north = EARTH_RADIUS_M * np.radians(lat - lat0)
    east = EARTH_RADIUS_M * np.radians(_wrap_degrees(lon - lon0)) * _cos_deg(origin_lat_deg)
    return north, east


#: cos(origin latitude) of the last few scalar origins: a robot process converts every
#: received GPS fix against one origin, and np.radians + np.cos on a scalar cost ~1.5 µs.
_COS_OF_ORIGIN: dict[float, np.float64] = {}


def _cos_deg(lat_deg: ArrayLike) -> NDArray[np.float64] | np.float64:
    """``np.cos(np.radians(lat_deg))`` (remembered for float latitudes)."""
    if type(lat_deg) is not float:
        return np.cos(np.radians(np.asarray(lat_deg, dtype=np.float64)))
    cos0 = _COS_OF_ORIGIN.get(lat_deg)
    if cos0 is None:
        if len(_COS_OF_ORIGIN) >= 64:
            _COS_OF_ORIGIN.clear()
        cos0 = _COS_OF_ORIGIN[lat_deg] = np.cos(np.radians(np.asarray(lat_deg)))
    return cos0


def _stack_last(cols: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """``np.stack(cols, axis=-1)``, written into one array (np.stack's Python-level
    checks cost more than the conversion of a few points)."""
    shape = np.shape(cols[0])
    if any(np.shape(c) != shape for c in cols):
        return np.stack(cols, axis=-1)  # its error for arrays of different shapes
    out = np.empty((*shape, len(cols)))
    for i, c in enumerate(cols):
        out[..., i] = c
    return out


def local_to_geodetic(
    north_m: ArrayLike,
    east_m: ArrayLike,
    origin_lat_deg: ArrayLike,
    origin_lon_deg: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(latitude, longitude) in degrees of local (north, east) offsets from an origin.

    Exact inverse of :func:`north_east_m`. Raises ``ValueError`` at a pole origin, where
    east offsets have no longitude.
    """
    lat0 = origin_lat_deg if type(origin_lat_deg) is float else np.asarray(origin_lat_deg, float)
    lon0 = origin_lon_deg if type(origin_lon_deg) is float else np.asarray(origin_lon_deg, float)
    cos0 = _cos_deg(origin_lat_deg)
    if (abs(cos0) < 1e-12) if np.ndim(cos0) == 0 else np.any(np.abs(cos0) < 1e-12):
        raise ValueError("origin latitude must not be a pole (±90°)")
    lat = lat0 + np.degrees(np.asarray(north_m, dtype=np.float64) / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(np.asarray(east_m, dtype=np.float64) / (EARTH_RADIUS_M * cos0))
    return lat, _wrap_degrees(lon)


def geodetic_to_enu(
    geodetic: ArrayLike, origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float = 0.0
) -> NDArray[np.float64]:
    """(..., 2|3) ``lat, lon[, alt]`` (deg, deg, m) → (..., 2|3) ``east, north[, up]`` (m)."""
    arr = np.asarray(geodetic, dtype=np.float64)
    if arr.shape[-1] not in (2, 3):
        raise ValueError(f"geodetic must end in 2 (lat, lon) or 3 (+alt) columns, got {arr.shape}")
    north, east = north_east_m(arr[..., 0], arr[..., 1], origin_lat_deg, origin_lon_deg)
    cols = [east, north]
    if arr.shape[-1] == 3:
        cols.append(arr[..., 2] - origin_alt_m)
    return _stack_last(cols)


def enu_to_geodetic(
    enu_m: ArrayLike, origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float = 0.0
) -> NDArray[np.float64]:
    """(..., 2|3) ``east, north[, up]`` (m) → (..., 3) ``lat, lon, alt`` (deg, deg, m).

    With only two columns the altitude is ``origin_alt_m``.
    """
    arr = np.asarray(enu_m, dtype=np.float64)
    if arr.shape[-1] not in (2, 3):
        raise ValueError(f"enu_m must end in 2 (east, north) or 3 (+up) columns, got {arr.shape}")
    lat, lon = local_to_geodetic(arr[..., 1], arr[..., 0], origin_lat_deg, origin_lon_deg)
    up = arr[..., 2] if arr.shape[-1] == 3 else np.zeros_like(lat)
    return _stack_last([lat, lon, up + origin_alt_m])


def range_azimuth(
    lat1_deg: ArrayLike, lon1_deg: ArrayLike, lat2_deg: ArrayLike, lon2_deg: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Range (m) and azimuth (rad) of point 2 as seen from point 1, the ROSBuzz way.

    ``north = R·(lat2 − lat1)``, ``east = R·(lon2 − lon1)·cos(lat2)`` (ROSBuzz's
    ``gps_convert_ned`` takes the cosine of the *target's* latitude), range
    ``√(north² + east²)``, azimuth ``atan2(east, north)`` in ``(−π, π]``: 0 = north,
    +π/2 = east, −π/2 = west. Elevation is 0 by construction and not returned.
    Broadcasts over its inputs.
    """
    lat1 = np.asarray(lat1_deg, dtype=np.float64)
    lat2 = np.asarray(lat2_deg, dtype=np.float64)
    dlon = _wrap_degrees(np.asarray(lon2_deg, dtype=np.float64) - np.asarray(lon1_deg, np.float64))
    north = EARTH_RADIUS_M * np.radians(lat2 - lat1)
    east = EARTH_RADIUS_M * np.radians(dlon) * np.cos(np.radians(lat2))
    return np.hypot(north, east), np.arctan2(east, north)


def haversine_m(
    lat1_deg: ArrayLike, lon1_deg: ArrayLike, lat2_deg: ArrayLike, lon2_deg: ArrayLike
) -> NDArray[np.float64]:
    """Great-circle distance (m) on the same sphere; the reference for short ranges."""
    phi1 = np.radians(np.asarray(lat1_deg, dtype=np.float64))
    phi2 = np.radians(np.asarray(lat2_deg, dtype=np.float64))
    dphi = phi2 - phi1
    dlam = np.radians(
        _wrap_degrees(np.asarray(lon2_deg, dtype=np.float64) - np.asarray(lon1_deg, np.float64))
    )
    h = np.sin(dphi / 2) ** 2 + np.cos(phi1) * np.cos(phi2) * np.sin(dlam / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def points_in_polygon(points: ArrayLike, polygon: ArrayLike) -> NDArray[np.bool_]:
    """Whether each point lies inside a simple polygon (even-odd rule).

    Args:
        points: (..., 2) planar points (any consistent units, e.g. east/north metres).
        polygon: (K, 2) vertices in order (closing edge implied), K ≥ 3.

    Returns:
        (...,) booleans. Points exactly on an edge may go either way.
    """
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise ValueError(f"polygon must be (K ≥ 3, 2), got shape {poly.shape}")
    if pts.shape[-1] != 2:
        raise ValueError(f"points must end in 2 columns, got shape {pts.shape}")
    x = pts[..., 0, None]
    y = pts[..., 1, None]
    x1, y1 = poly[:, 0], poly[:, 1]
    x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
    straddles = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    crossings = straddles & (x < x_cross)
    return (np.count_nonzero(crossings, axis=-1) % 2) == 1
