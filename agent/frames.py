"""Geodetic positions into the shared world frame: WGS-84 -> ECEF -> a local tangent plane (ENU).

For outdoor GPS flight the fleet shares one geodetic origin (scenario `[frames] geodetic_origin = [lat, lon,
alt]`, degrees and metres above mean sea level as MAVLink GLOBAL_POSITION_INT carries them): the world
frame is the East-North-Up tangent plane at that point, so every vehicle's GLOBAL_POSITION_INT lands in the
same frame whatever its EKF's local origin is. Exact (no flat-earth approximation): geodetic -> Earth-
centred Earth-fixed -> rotation into the origin's ENU axes. Pure functions, no I/O.

MAVLink's altitude is AMSL and the ellipsoid height differs from it by the geoid undulation N (tens of
metres); at the scale of a formation N is a constant, so using AMSL for both the origin and the vehicles
leaves the result unchanged to well below a millimetre. Velocities of GLOBAL_POSITION_INT are NED axes
(vx north, vy east, vz down); at the scale of a formation the local NED axes are parallel to the origin's.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]

WGS84_A = 6_378_137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> Vec3:
    """WGS-84 latitude, longitude (degrees) and height (m) -> ECEF (m)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)  # prime vertical radius of curvature
    return ((n + h_m) * cl * math.cos(lon), (n + h_m) * cl * math.sin(lon), (n * (1.0 - WGS84_E2) + h_m) * sl)


def ecef_to_enu(p_ecef: Vec3, origin_lat_deg: float, origin_lon_deg: float, origin_h_m: float) -> Vec3:
    """ECEF point -> East, North, Up (m) of the tangent plane at the geodetic origin."""
    ox, oy, oz = geodetic_to_ecef(origin_lat_deg, origin_lon_deg, origin_h_m)
    dx, dy, dz = p_ecef[0] - ox, p_ecef[1] - oy, p_ecef[2] - oz
    lat, lon = math.radians(origin_lat_deg), math.radians(origin_lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    e = -so * dx + co * dy
    n = -sl * co * dx - sl * so * dy + cl * dz
    u = cl * co * dx + cl * so * dy + sl * dz
    return (e, n, u)


def geodetic_to_enu(lat_deg: float, lon_deg: float, h_m: float, origin: Vec3) -> Vec3:
    """(lat, lon, alt) -> world ENU (m) about origin = (lat0, lon0, alt0)."""
    return ecef_to_enu(geodetic_to_ecef(lat_deg, lon_deg, h_m), *origin)


class TangentPlane:
    """geodetic_to_enu with the origin's ECEF point and rotation computed once (the link calls it at 50 Hz)."""

    def __init__(self, origin: Vec3):
        self.origin = tuple(float(x) for x in origin)
        self._o = geodetic_to_ecef(*self.origin)
        lat, lon = math.radians(self.origin[0]), math.radians(self.origin[1])
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        self._r = ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))

    def enu(self, lat_deg: float, lon_deg: float, h_m: float) -> Vec3:
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, h_m)
        d = (x - self._o[0], y - self._o[1], z - self._o[2])
        r = self._r
        return tuple(r[i][0] * d[0] + r[i][1] * d[1] + r[i][2] * d[2] for i in range(3))  # type: ignore[return-value]


def global_position_int_to_world(plane: TangentPlane, lat_e7: int, lon_e7: int, alt_mm: int,
                                 vx_cms: int, vy_cms: int, vz_cms: int) -> tuple[Vec3, Vec3]:
    """GLOBAL_POSITION_INT fields (degE7, mm AMSL, cm/s NED) -> (p world ENU m, v world ENU m/s)."""
    p = plane.enu(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
    v = (vy_cms * 0.01, vx_cms * 0.01, -vz_cms * 0.01)
    return p, v
