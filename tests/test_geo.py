"""swarmlink.geo: local tangent conversions, ROSBuzz range/azimuth, point in polygon."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, Delaunay

from swarmlink import geo

R = geo.EARTH_RADIUS_M
lat_st = st.floats(-60.0, 60.0)
lon_st = st.floats(-179.0, 179.0)
offset_st = st.floats(-500.0, 500.0)


def test_earth_radius_is_rosbuzz_sphere():
    assert geo.EARTH_RADIUS_M == 6_371_000.0


@pytest.mark.parametrize(
    ("dlat", "dlon", "azimuth"),
    [
        (1e-3, 0.0, 0.0),  # due north
        (0.0, 1e-3, math.pi / 2),  # due east
        (0.0, -1e-3, -math.pi / 2),  # due west (the SPEC's example "-1.570796")
        (-1e-3, 0.0, math.pi),  # due south
    ],
)
def test_range_azimuth_cardinal_directions(dlat, dlon, azimuth):
    lat0, lon0 = 29.0677, -13.6624
    rng_m, az = geo.range_azimuth(lat0, lon0, lat0 + dlat, lon0 + dlon)
    expected = R * math.radians(abs(dlat)) + R * math.radians(abs(dlon)) * math.cos(
        math.radians(lat0 + dlat)
    )
    # (lat0 + dlat) − lat0 is dlat only to rounding: ~1e-12 relative at 1e-3°.
    assert rng_m == pytest.approx(expected, rel=1e-9)
    assert abs(math.remainder(float(az) - azimuth, 2 * math.pi)) < 1e-12


def test_range_azimuth_uses_target_latitude_like_rosbuzz():
    # gps_convert_ned: east = R·Δlon·cos(target latitude).
    lat1, lon1, lat2, lon2 = 10.0, 20.0, 10.01, 20.01
    rng_m, az = geo.range_azimuth(lat1, lon1, lat2, lon2)
    north = R * math.radians(0.01)
    east = R * math.radians(0.01) * math.cos(math.radians(lat2))
    assert rng_m == pytest.approx(math.hypot(north, east), rel=1e-12)
    assert az == pytest.approx(math.atan2(east, north), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(lat_st, lon_st, offset_st, offset_st)
def test_range_matches_haversine_for_short_distances(lat, lon, north, east):
    lat2, lon2 = geo.local_to_geodetic(north, east, lat, lon)
    flat, _ = geo.range_azimuth(lat, lon, lat2, lon2)
    great_circle = geo.haversine_m(lat, lon, lat2, lon2)
    # Equirectangular error over ≤ 710 m at |lat| ≤ 60°: relative O(Δlat·tan(lat)) < 1e-3.
    assert flat == pytest.approx(great_circle, rel=1e-3, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(lat_st, lon_st, offset_st, offset_st)
def test_local_geodetic_round_trip(lat0, lon0, north, east):
    lat, lon = geo.local_to_geodetic(north, east, lat0, lon0)
    n2, e2 = geo.north_east_m(lat, lon, lat0, lon0)
    assert n2 == pytest.approx(north, abs=1e-6)
    assert e2 == pytest.approx(east, abs=1e-6)


def test_north_east_closed_form():
    north, east = geo.north_east_m(1.0, 2.0, 0.0, 0.0)
    assert north == pytest.approx(R * math.radians(1.0))
    assert east == pytest.approx(R * math.radians(2.0))  # cos(0) = 1 at the equator origin


def test_antimeridian_is_a_short_hop():
    d, az = geo.range_azimuth(0.0, 179.9999, 0.0, -179.9999)
    assert d == pytest.approx(R * math.radians(2e-4), rel=1e-6)
    assert az == pytest.approx(math.pi / 2)
    assert geo.haversine_m(0.0, 179.9999, 0.0, -179.9999) == pytest.approx(d, rel=1e-6)


def test_vectorized_broadcasting():
    lat = np.full((4, 3), 29.0)
    lon = np.linspace(-13.0, -12.99, 12).reshape(4, 3)
    d, az = geo.range_azimuth(29.0, -13.0, lat, lon)
    assert d.shape == az.shape == (4, 3)
    assert d[0, 0] == 0.0
    assert np.all(np.diff(d.ravel()) > 0)


def test_enu_geodetic_round_trip_with_altitude():
    enu = np.array([[[10.0, -20.0, 5.0], [-150.0, 80.0, 12.0]]])
    lla = geo.enu_to_geodetic(enu, 29.0679, -13.6622, origin_alt_m=2.0)
    assert lla.shape == (1, 2, 3)
    assert lla[0, 0, 2] == pytest.approx(7.0)
    back = geo.geodetic_to_enu(lla, 29.0679, -13.6622, origin_alt_m=2.0)
    np.testing.assert_allclose(back, enu, atol=1e-6)
    flat = geo.enu_to_geodetic(enu[..., :2], 29.0679, -13.6622, origin_alt_m=3.0)
    assert np.all(flat[..., 2] == 3.0)


def test_bad_shapes_and_pole_are_rejected():
    with pytest.raises(ValueError, match="2 \\(lat, lon\\)"):
        geo.geodetic_to_enu(np.zeros((3, 4)), 0.0, 0.0)
    with pytest.raises(ValueError, match="pole"):
        geo.local_to_geodetic(1.0, 1.0, 90.0, 0.0)
    with pytest.raises(ValueError, match="polygon"):
        geo.points_in_polygon([[0.0, 0.0]], [[0.0, 0.0], [1.0, 1.0]])


def test_points_in_polygon_square_and_concave():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    pts = np.array([[1.0, 1.0], [3.0, 1.0], [-0.1, 1.0], [1.0, 2.5], [1.9, 0.1]])
    np.testing.assert_array_equal(geo.points_in_polygon(pts, square), [1, 0, 0, 0, 1])
    # A "U" (concave): the notch is outside.
    u_shape = np.array([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]], float)
    inside = geo.points_in_polygon([[0.5, 2.0], [1.5, 2.0], [2.5, 2.0], [1.5, 0.5]], u_shape)
    np.testing.assert_array_equal(inside, [True, False, True, True])


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10_000))
def test_points_in_polygon_matches_delaunay_for_convex_hulls(seed):
    rng = np.random.default_rng(seed)
    cloud = rng.normal(size=(12, 2))
    hull = cloud[ConvexHull(cloud).vertices]
    probes = rng.uniform(-3, 3, size=(200, 2))
    oracle = Delaunay(hull).find_simplex(probes) >= 0
    np.testing.assert_array_equal(geo.points_in_polygon(probes, hull), oracle)
    # Orientation does not matter.
    np.testing.assert_array_equal(geo.points_in_polygon(probes, hull[::-1]), oracle)


# --- the conversions against their previous definitions ------------------------------
#
# north_east_m / local_to_geodetic keep float origins as Python floats and remember
# cos(origin latitude); geodetic_to_enu / enu_to_geodetic fill their output without
# np.stack. The previous code, verbatim but for names, is the oracle: same bits.


def _ref_north_east_m(lat_deg, lon_deg, origin_lat_deg, origin_lon_deg):
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    lat0 = np.asarray(origin_lat_deg, dtype=np.float64)
    lon0 = np.asarray(origin_lon_deg, dtype=np.float64)
    north = geo.EARTH_RADIUS_M * np.radians(lat - lat0)
    east = geo.EARTH_RADIUS_M * np.radians(geo._wrap_degrees(lon - lon0)) * np.cos(np.radians(lat0))
    return north, east


def _ref_local_to_geodetic(north_m, east_m, origin_lat_deg, origin_lon_deg):
    lat0 = np.asarray(origin_lat_deg, dtype=np.float64)
    lon0 = np.asarray(origin_lon_deg, dtype=np.float64)
    cos0 = np.cos(np.radians(lat0))
    if np.any(np.abs(cos0) < 1e-12):
        raise ValueError("origin latitude must not be a pole (±90°)")
    lat = lat0 + np.degrees(np.asarray(north_m, dtype=np.float64) / geo.EARTH_RADIUS_M)
    lon = lon0 + np.degrees(np.asarray(east_m, dtype=np.float64) / (geo.EARTH_RADIUS_M * cos0))
    return lat, geo._wrap_degrees(lon)


def _ref_geodetic_to_enu(geodetic, origin_lat_deg, origin_lon_deg, origin_alt_m=0.0):
    arr = np.asarray(geodetic, dtype=np.float64)
    if arr.shape[-1] not in (2, 3):
        raise ValueError(f"geodetic must end in 2 (lat, lon) or 3 (+alt) columns, got {arr.shape}")
    north, east = _ref_north_east_m(arr[..., 0], arr[..., 1], origin_lat_deg, origin_lon_deg)
    cols = [east, north]
    if arr.shape[-1] == 3:
        cols.append(arr[..., 2] - origin_alt_m)
    return np.stack(cols, axis=-1)


def _ref_enu_to_geodetic(enu_m, origin_lat_deg, origin_lon_deg, origin_alt_m=0.0):
    arr = np.asarray(enu_m, dtype=np.float64)
    if arr.shape[-1] not in (2, 3):
        raise ValueError(f"enu_m must end in 2 (east, north) or 3 (+up) columns, got {arr.shape}")
    lat, lon = _ref_local_to_geodetic(arr[..., 1], arr[..., 0], origin_lat_deg, origin_lon_deg)
    up = arr[..., 2] if arr.shape[-1] == 3 else np.zeros_like(lat)
    return np.stack([lat, lon, up + origin_alt_m], axis=-1)


def _geo_outcome(fn, *args):
    try:
        out = fn(*args)
    except ValueError as err:
        return str(err)
    outs = out if isinstance(out, tuple) else (out,)
    return [(np.asarray(o).dtype.str, np.shape(o), np.asarray(o).tobytes()) for o in outs]


_LATS = st.floats(-90, 90) | st.sampled_from([90.0, -90.0, 0.0, -0.0])
_LONS = st.floats(-180, 180) | st.sampled_from([180.0, -180.0, 179.999999])
_ANY = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 4),
    st.integers(2, 4),
    st.data(),
    _LATS,
    _LONS | _ANY,
    st.floats(-100, 100),
    st.booleans(),
)
def test_conversions_are_the_previous_ones_bit_for_bit(n, cols, data, lat0, lon0, alt0, arr0):
    pts = np.array(
        [
            [data.draw(_LATS | _ANY), data.draw(_LONS | _ANY), data.draw(_ANY)][:cols]
            + [0.0] * max(cols - 3, 0)
            for _ in range(n)
        ],
        dtype=np.float64,
    ).reshape(n, cols)
    one = pts[0] if n else np.array([29.0, -13.0, 5.0][:cols] + [0.0] * max(cols - 3, 0))
    origins = (np.float64(lat0), lon0) if arr0 else (lat0, lon0)
    for arr in (pts, one):
        for new, ref in (
            (geo.geodetic_to_enu, _ref_geodetic_to_enu),
            (geo.enu_to_geodetic, _ref_enu_to_geodetic),
        ):
            assert _geo_outcome(new, arr, *origins, alt0) == _geo_outcome(ref, arr, *origins, alt0)
        if cols >= 2:
            a, b = arr[..., 0], arr[..., 1]
            assert _geo_outcome(geo.north_east_m, a, b, *origins) == _geo_outcome(
                _ref_north_east_m, a, b, *origins
            )
            assert _geo_outcome(geo.local_to_geodetic, a, b, *origins) == _geo_outcome(
                _ref_local_to_geodetic, a, b, *origins
            )
    # Origins as arrays (broadcasting) go through the same arithmetic.
    if n:
        lat_arr, lon_arr = pts[:, 0], np.full(n, lon0)
        assert _geo_outcome(geo.north_east_m, pts[:, 0], pts[:, 1], lat_arr, lon_arr) == (
            _geo_outcome(_ref_north_east_m, pts[:, 0], pts[:, 1], lat_arr, lon_arr)
        )
        assert _geo_outcome(geo.local_to_geodetic, pts[:, 0], pts[:, 1], lat_arr, lon_arr) == (
            _geo_outcome(_ref_local_to_geodetic, pts[:, 0], pts[:, 1], lat_arr, lon_arr)
        )
