"""Exact WGS-84 conversions the simulator needs (NED offset <-> geodetic), no dependencies.

Heights here are ellipsoidal; the receiver model converts to MSL with its geoid
separation. Angles in degrees at the boundary, radians inside.
"""

from __future__ import annotations

import math

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    return ((n + h_m) * cl * math.cos(lon), (n + h_m) * cl * math.sin(lon), (n * (1.0 - WGS84_E2) + h_m) * sl)


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Iterative inverse (converges to < 1e-9 m within a few iterations near the surface)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    h = 0.0
    for _ in range(8):
        sl = math.sin(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
        h = p / math.cos(lat) - n
        new_lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
        if abs(new_lat - lat) < 1e-15:
            lat = new_lat
            break
        lat = new_lat
    sl = math.sin(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    h = p / math.cos(lat) - n
    return math.degrees(lat), math.degrees(lon), h


def ned_to_geodetic(
    n_m: float, e_m: float, d_m: float, lat0_deg: float, lon0_deg: float, h0_m: float
) -> tuple[float, float, float]:
    """Geodetic (lat deg, lon deg, ellipsoidal height m) of a NED offset from an origin."""
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl = math.sin(lat0), math.cos(lat0)
    so, co = math.sin(lon0), math.cos(lon0)
    # NED -> ECEF rotation applied to (n, e, d)
    dx = -sl * co * n_m - so * e_m - cl * co * d_m
    dy = -sl * so * n_m + co * e_m - cl * so * d_m
    dz = cl * n_m - sl * d_m
    x0, y0, z0 = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
    return ecef_to_geodetic(x0 + dx, y0 + dy, z0 + dz)
