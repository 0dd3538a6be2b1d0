"""WGS-84 geodetic, ECEF and local East-North-Up coordinates (pure math).

The navigator works in metres on a local tangent plane: gnss/fix carries
``east_m``/``north_m`` about the configured origin (docs/nmea.md, docs/design.md key
table). A flat-earth shortcut (scaling degrees by a sphere radius) is metres off
over a 2 km field because it ignores the ellipsoid's two radii of curvature and
the meridians' convergence; the rigorous route below (geodetic -> ECEF ->
rotation into ENU at the origin) is exact up to floating point, far under a
millimetre at field scale (tests/test_geodesy.py shows both).

Heights are **ellipsoidal** (WGS-84), not the MSL altitude of GGA: add the
GGA geoid separation first (``GgaMessage.ellipsoid_height_m``). Using MSL
shifts "up" by the (nearly constant) separation and leaves east/north within
micrometres.

Formulas: NIMA TR8350.2 (WGS-84 constants, geodetic -> ECEF); the standard ENU
rotation (e.g. Hofmann-Wellenhof et al., GNSS, §10.2.3); ECEF -> geodetic by
Bowring's fixed-point iteration on latitude with the height form
h = p cos(phi) + z sin(phi) - a sqrt(1 - e^2 sin^2 phi), which stays
well-conditioned at the poles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

WGS84_A_M = 6378137.0
"""Semi-major axis (NIMA TR8350.2)."""

WGS84_F = 1.0 / 298.257223563
"""Flattening (NIMA TR8350.2)."""

WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared

_MAX_ITERATIONS = 10
_LAT_TOLERANCE_RAD = 1e-14  # ~0.06 µm on the ground


def _prime_vertical_radius_m(sin_lat: float) -> float:
    """N(phi): radius of curvature in the prime vertical."""
    return WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)


def _check_lat_lon(lat_deg: float, lon_deg: float) -> None:
    if not (math.isfinite(lat_deg) and -90.0 <= lat_deg <= 90.0):
        raise ValueError(f"latitude {lat_deg} outside [-90, 90]")
    if not (math.isfinite(lon_deg) and -180.0 <= lon_deg <= 180.0):
        raise ValueError(f"longitude {lon_deg} outside [-180, 180]")


def wrap_lon_deg(lon_deg: float) -> float:
    """Longitude folded into [-180, 180)."""
    return (lon_deg + 180.0) % 360.0 - 180.0


def geodetic_to_ecef(lat_deg: float, lon_deg: float, height_m: float) -> tuple[float, float, float]:
    """WGS-84 latitude, longitude, ellipsoidal height -> ECEF x, y, z in metres."""
    _check_lat_lon(lat_deg, lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    n = _prime_vertical_radius_m(sin_lat)
    x = (n + height_m) * cos_lat * math.cos(lon)
    y = (n + height_m) * cos_lat * math.sin(lon)
    z = (n * (1.0 - WGS84_E2) + height_m) * sin_lat
    return x, y, z


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """ECEF -> WGS-84 latitude_deg, longitude_deg, ellipsoidal height_m.

    Converges to machine precision in 2-4 iterations anywhere near the Earth's
    surface (each iteration gains a factor ~e^2 = 0.0067).
    """
    p = math.hypot(x_m, y_m)
    lon = math.atan2(y_m, x_m)
    if p == 0.0:  # on the polar axis: latitude is +-90, longitude is arbitrary
        lat = math.copysign(math.pi / 2.0, z_m) if z_m != 0.0 else 0.0
        return math.degrees(lat), 0.0, abs(z_m) - WGS84_B_M
    lat = math.atan2(z_m, p * (1.0 - WGS84_E2))
    for _ in range(_MAX_ITERATIONS):
        sin_lat = math.sin(lat)
        n = _prime_vertical_radius_m(sin_lat)
        # z = (N(1-e2) + h) sin(lat) and p = (N + h) cos(lat) give
        # tan(lat) = (z + e2 N sin(lat)) / p; iterate it as a fixed point.
        new_lat = math.atan2(z_m + WGS84_E2 * n * sin_lat, p)
        done = abs(new_lat - lat) < _LAT_TOLERANCE_RAD
        lat = new_lat
        if done:
            break
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    height = p * cos_lat + z_m * sin_lat - WGS84_A_M * math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    return math.degrees(lat), math.degrees(lon), height


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """A local East-North-Up tangent plane about a WGS-84 origin.

    ``to_enu`` and ``to_geodetic`` are exact inverses (rotation + translation
    of ECEF), so a round trip loses only floating point: < 1e-9 deg.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float = 0.0  # ellipsoidal height of the origin
    _origin_ecef: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    _rot: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_lat_lon(self.origin_lat_deg, self.origin_lon_deg)
        if not math.isfinite(self.origin_alt_m):
            raise ValueError(f"origin altitude {self.origin_alt_m} not finite")
        lat, lon = math.radians(self.origin_lat_deg), math.radians(self.origin_lon_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # Rows are the east, north and up unit vectors expressed in ECEF.
        rot = ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))
        origin = geodetic_to_ecef(self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)
        object.__setattr__(self, "_origin_ecef", origin)
        object.__setattr__(self, "_rot", rot)

    def ecef_to_enu(self, x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
        ox, oy, oz = self._origin_ecef
        dx, dy, dz = x_m - ox, y_m - oy, z_m - oz
        e, n, u = (r[0] * dx + r[1] * dy + r[2] * dz for r in self._rot)
        return e, n, u

    def enu_to_ecef(self, east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
        ox, oy, oz = self._origin_ecef
        re, rn, ru = self._rot
        # The rotation is orthonormal: its inverse is its transpose.
        x = ox + re[0] * east_m + rn[0] * north_m + ru[0] * up_m
        y = oy + re[1] * east_m + rn[1] * north_m + ru[1] * up_m
        z = oz + re[2] * east_m + rn[2] * north_m + ru[2] * up_m
        return x, y, z

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """Geodetic (ellipsoidal height) -> (east_m, north_m, up_m) about the origin."""
        return self.ecef_to_enu(*geodetic_to_ecef(lat_deg, lon_deg, alt_m))

    def to_geodetic(self, east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
        """(east_m, north_m, up_m) -> (lat_deg, lon_deg in [-180, 180], alt_m ellipsoidal)."""
        return ecef_to_geodetic(*self.enu_to_ecef(east_m, north_m, up_m))
