"""protocol.geodesy: WGS-84 <-> ECEF <-> local ENU, checked against independent math.

The reference is Vincenty's inverse formula (T. Vincenty, Survey Review 23(176),
1975), written out here from the paper's equations, independent of the code
under test: it gives the geodesic length s and forward azimuth alpha1 on the
ellipsoid. For a point on the ellipsoid s metres away, its ENU position about
the origin is (s sin alpha1, s cos alpha1) to within s^3/(6 R^2) (33 µm at
2 km) and its ENU norm (the chord) is s - s^3/(24 R^2) (8 µm at 2 km).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.geodesy import (
    WGS84_A_M,
    WGS84_B_M,
    WGS84_F,
    LocalFrame,
    ecef_to_geodetic,
    geodetic_to_ecef,
    wrap_lon_deg,
)

MEAN_EARTH_RADIUS_M = 6371008.8  # IUGG mean radius, what a flat-earth shortcut uses


def vincenty_inverse(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> tuple[float, float]:
    """Geodesic distance (m) and forward azimuth (deg) on WGS-84 (Vincenty 1975)."""
    a, f = WGS84_A_M, WGS84_F
    b = a * (1.0 - f)
    big_l = math.radians(lon2_deg - lon1_deg)
    u1 = math.atan((1.0 - f) * math.tan(math.radians(lat1_deg)))
    u2 = math.atan((1.0 - f) * math.tan(math.radians(lat2_deg)))
    su1, cu1, su2, cu2 = math.sin(u1), math.cos(u1), math.sin(u2), math.cos(u2)
    lam = big_l
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        sin_sigma = math.hypot(cu2 * sl, cu1 * su2 - su1 * cu2 * cl)
        if sin_sigma == 0.0:
            return 0.0, 0.0
        cos_sigma = su1 * su2 + cu1 * cu2 * cl
        sigma = math.atan2(sin_sigma, cos_sigma)
        sin_alpha = cu1 * cu2 * sl / sin_sigma
        cos2_alpha = 1.0 - sin_alpha * sin_alpha
        cos_2sm = cos_sigma - 2.0 * su1 * su2 / cos2_alpha if cos2_alpha else 0.0
        c = f / 16.0 * cos2_alpha * (4.0 + f * (4.0 - 3.0 * cos2_alpha))
        lam_prev = lam
        lam = big_l + (1.0 - c) * f * sin_alpha * (
            sigma + c * sin_sigma * (cos_2sm + c * cos_sigma * (-1.0 + 2.0 * cos_2sm * cos_2sm))
        )
        if abs(lam - lam_prev) < 1e-14:
            break
    usq = cos2_alpha * (a * a - b * b) / (b * b)
    big_a = 1.0 + usq / 16384.0 * (4096.0 + usq * (-768.0 + usq * (320.0 - 175.0 * usq)))
    big_b = usq / 1024.0 * (256.0 + usq * (-128.0 + usq * (74.0 - 47.0 * usq)))
    d_sigma = big_b * sin_sigma * (
        cos_2sm
        + big_b
        / 4.0
        * (
            cos_sigma * (-1.0 + 2.0 * cos_2sm * cos_2sm)
            - big_b / 6.0 * cos_2sm * (-3.0 + 4.0 * sin_sigma**2) * (-3.0 + 4.0 * cos_2sm * cos_2sm)
        )
    )
    s = b * big_a * (sigma - d_sigma)
    sl, cl = math.sin(lam), math.cos(lam)
    alpha1 = math.atan2(cu2 * sl, cu1 * su2 - su1 * cu2 * cl)
    return s, math.degrees(alpha1)


def flat_earth_en(origin_lat: float, origin_lon: float, lat: float, lon: float) -> tuple[float, float]:
    """The equirectangular shortcut many hobby autosteers use (sphere, cos(lat0))."""
    east = math.radians(lon - origin_lon) * MEAN_EARTH_RADIUS_M * math.cos(math.radians(origin_lat))
    north = math.radians(lat - origin_lat) * MEAN_EARTH_RADIUS_M
    return east, north


# --------------------------------------------------------------------------- #
# ECEF
# --------------------------------------------------------------------------- #


def test_ecef_of_reference_points() -> None:
    assert geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx((WGS84_A_M, 0.0, 0.0), abs=1e-9)
    assert geodetic_to_ecef(0.0, 90.0, 0.0) == pytest.approx((0.0, WGS84_A_M, 0.0), abs=1e-6)
    assert geodetic_to_ecef(90.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, WGS84_B_M), abs=1e-6)
    assert geodetic_to_ecef(-90.0, 0.0, 100.0) == pytest.approx((0.0, 0.0, -WGS84_B_M - 100.0), abs=1e-6)


def test_ecef_to_geodetic_on_the_polar_axis_and_equator() -> None:
    lat, _, h = ecef_to_geodetic(0.0, 0.0, WGS84_B_M + 10.0)
    assert lat == 90.0 and h == pytest.approx(10.0, abs=1e-9)
    lat, lon, h = ecef_to_geodetic(-WGS84_A_M - 5.0, 0.0, 0.0)
    assert (lat, lon, h) == pytest.approx((0.0, 180.0, 5.0), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(
    lat=st.floats(-90.0, 90.0),
    lon=st.floats(-180.0, 180.0),
    h=st.floats(-500.0, 10_000.0),
)
def test_geodetic_ecef_round_trip(lat: float, lon: float, h: float) -> None:
    lat2, lon2, h2 = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, h))
    assert abs(lat2 - lat) < 1e-9
    assert abs(h2 - h) < 1e-6
    if abs(lat) < 89.9999:  # longitude is undefined at the pole
        assert abs(wrap_lon_deg(lon2 - lon)) < 1e-9


def test_invalid_coordinates_are_refused() -> None:
    with pytest.raises(ValueError):
        geodetic_to_ecef(90.5, 0.0, 0.0)
    with pytest.raises(ValueError):
        LocalFrame(0.0, 181.0, 0.0)
    with pytest.raises(ValueError):
        LocalFrame(float("nan"), 0.0, 0.0)


# --------------------------------------------------------------------------- #
# Local frame
# --------------------------------------------------------------------------- #


def test_origin_maps_to_zero_and_axes_point_the_right_way() -> None:
    frame = LocalFrame(40.0, 116.0, 50.0)
    assert frame.to_enu(40.0, 116.0, 50.0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    e, n, u = frame.to_enu(40.0, 116.001, 50.0)
    assert e > 80.0 and abs(n) < 0.01 and u < 0.0  # east, and below the tangent plane
    e, n, u = frame.to_enu(40.001, 116.0, 50.0)
    assert n > 100.0 and abs(e) < 1e-9
    _, _, u = frame.to_enu(40.0, 116.0, 60.0)
    assert u == pytest.approx(10.0, abs=1e-9)


origins = st.tuples(st.floats(-85.0, 85.0), st.floats(-180.0, 180.0), st.floats(-100.0, 3000.0))
offsets = st.tuples(st.floats(-2000.0, 2000.0), st.floats(-2000.0, 2000.0), st.floats(-50.0, 50.0))


@settings(max_examples=300, deadline=None)
@given(origin=origins, offset=offsets)
def test_enu_round_trip_within_2_km(origin: tuple[float, float, float], offset: tuple[float, float, float]) -> None:
    frame = LocalFrame(*origin)
    lat, lon, alt = frame.to_geodetic(*offset)
    assert -180.0 <= lon <= 180.0
    assert frame.to_enu(lat, lon, alt) == pytest.approx(offset, abs=1e-6)  # µm
    # ...and geodetic -> ENU -> geodetic, in degrees as the brief asks.
    lat2, lon2, alt2 = frame.to_geodetic(*frame.to_enu(lat, lon, alt))
    assert abs(lat2 - lat) < 1e-9
    assert abs(wrap_lon_deg(lon2 - lon)) < 1e-9
    assert abs(alt2 - alt) < 1e-6


def test_frame_across_the_antimeridian() -> None:
    frame = LocalFrame(-41.0, 179.999, 0.0)
    e, n, _ = frame.to_enu(-41.0, -179.999, 0.0)
    assert e == pytest.approx(2.0 * 0.001 * math.pi / 180.0 * 6378137.0 * math.cos(math.radians(41.0)), rel=2e-3)
    assert abs(n) < 0.01
    lat, lon, _ = frame.to_geodetic(e, n, 0.0)
    assert lat == pytest.approx(-41.0, abs=1e-9) and lon == pytest.approx(-179.999, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    origin_lat=st.floats(-80.0, 80.0),
    origin_lon=st.floats(-179.0, 179.0),
    distance_m=st.floats(10.0, 2000.0),
    azimuth_deg=st.floats(0.0, 360.0),
)
def test_enu_agrees_with_vincenty_to_well_under_a_millimetre(
    origin_lat: float, origin_lon: float, distance_m: float, azimuth_deg: float
) -> None:
    frame = LocalFrame(origin_lat, origin_lon, 0.0)
    # A point on the ellipsoid (h = 0) about distance_m away along azimuth_deg.
    a = math.radians(azimuth_deg)
    lat, lon, _ = frame.to_geodetic(distance_m * math.sin(a), distance_m * math.cos(a), 0.0)
    lat, lon, _ = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, 0.0))  # drop onto h = 0
    s, alpha1 = vincenty_inverse(origin_lat, origin_lon, lat, lon)
    e, n, u = frame.to_enu(lat, lon, 0.0)
    chord = math.sqrt(e * e + n * n + u * u)
    # Chord vs geodesic: s - chord = s^3 / (24 R^2) <= 8.2 µm at 2 km.
    assert -1e-6 <= s - chord < 2e-5  # (Vincenty itself is good to ~0.1 µm)
    expected_e = s * math.sin(math.radians(alpha1))
    expected_n = s * math.cos(math.radians(alpha1))
    assert math.hypot(e - expected_e, n - expected_n) < 1e-4  # 0.1 mm
    # The point sits below the tangent plane by about s^2 / (2R).
    assert u == pytest.approx(-s * s / (2.0 * 6371000.0), rel=0.01)


@pytest.mark.parametrize(
    "origin_lat, origin_lon",
    [(40.08, 116.24), (53.45, -2.24), (-33.9, 18.4), (60.0, 25.0)],  # Beijing, Manchester, Cape Town, Finland
)
def test_flat_earth_shortcut_is_metres_off_where_enu_is_sub_millimetre(origin_lat: float, origin_lon: float) -> None:
    frame = LocalFrame(origin_lat, origin_lon, 0.0)
    worst_enu = worst_flat = 0.0
    for azimuth_deg in range(0, 360, 15):
        a = math.radians(azimuth_deg)
        lat, lon, _ = frame.to_geodetic(2000.0 * math.sin(a), 2000.0 * math.cos(a), 0.0)
        lat, lon, _ = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, 0.0))
        s, alpha1 = vincenty_inverse(origin_lat, origin_lon, lat, lon)
        ref = (s * math.sin(math.radians(alpha1)), s * math.cos(math.radians(alpha1)))
        e, n, _ = frame.to_enu(lat, lon, 0.0)
        fe, fn = flat_earth_en(origin_lat, origin_lon, lat, lon)
        worst_enu = max(worst_enu, math.hypot(e - ref[0], n - ref[1]))
        worst_flat = max(worst_flat, math.hypot(fe - ref[0], fn - ref[1]))
    assert worst_enu < 1e-4  # < 0.1 mm over 2 km
    assert worst_flat > 1.0  # metres: more than three orchard lane half-widths (D0 = 0.3 m)
    assert worst_flat > 1e4 * worst_enu
