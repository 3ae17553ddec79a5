"""Geodesy as pure functions (paper eq 20, 23, 24), the ellipsoid a parameter.

Units for the whole module: angles in degrees (``*_deg``), lengths in metres (``*_m``),
heights ellipsoidal unless a name says otherwise. As in pymap3d, every function takes an
``ellipsoid`` keyword with WGS-84 as the default. Scalars in, floats out (the navigator's
hot path calls these with Python floats; ``math`` is several times faster than numpy there).

- ``meridian_radius_m`` / ``prime_vertical_radius_m``: eq 24 (with the power 3/2 the
  printed meridian radius lacks).
- ``geodetic_to_ecef`` / ``ecef_to_geodetic``: exact (iterative, converges to machine
  precision at any latitude, the poles included).
- ``geodetic_to_ned`` / ``ned_to_geodetic``: exact, through ECEF (same as pymap3d's
  ``geodetic2ned`` / ``ned2geodetic``).
- ``geodetic_to_tm``: the paper's eq 23 small-offset tangent-plane form.
- ``m2d_matrix``: eq 20, metres (per second) to degrees (per second), printed crude form or
  the exact one from the radii of eq 24 (the default).
- ``normal_gravity_m_s2``: WGS-84 normal gravity, Somigliana + free-air (NIMA TR8350.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

D2R = math.pi / 180.0  # the paper's "D2R"
R2D = 180.0 / math.pi


@dataclass(frozen=True, slots=True)
class Ellipsoid:
    """A reference ellipsoid: semi-major axis (m) and flattening (dimensionless)."""

    semimajor_axis_m: float
    flattening: float
    name: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.semimajor_axis_m) and self.semimajor_axis_m > 0):
            raise ValueError("semimajor_axis_m must be a positive finite length")
        if not (0.0 <= self.flattening < 1.0):
            raise ValueError("flattening must be in [0, 1)")

    @property
    def semiminor_axis_m(self) -> float:
        return self.semimajor_axis_m * (1.0 - self.flattening)

    @property
    def eccentricity_sq(self) -> float:
        """First eccentricity squared e^2 = f (2 - f)."""
        f = self.flattening
        return f * (2.0 - f)


WGS84 = Ellipsoid(6378137.0, 1.0 / 298.257223563, "WGS-84")


# ---------------------------------------------------------------- eq 24: radii of curvature
def meridian_radius_m(lat_deg: float, *, ellipsoid: Ellipsoid = WGS84) -> float:
    """Meridian (north-south) radius of curvature R_N, eq 24 with the corrected power:
    ``R_N = a (1 - e^2) / (1 - e^2 sin^2 lat)^(3/2)`` (printed: power 1/2)."""
    e2 = ellipsoid.eccentricity_sq
    s = math.sin(lat_deg * D2R)
    w2 = 1.0 - e2 * s * s
    return ellipsoid.semimajor_axis_m * (1.0 - e2) / (w2 * math.sqrt(w2))


def prime_vertical_radius_m(lat_deg: float, *, ellipsoid: Ellipsoid = WGS84) -> float:
    """Prime-vertical (east-west) radius of curvature R_E, eq 24:
    ``R_E = a / sqrt(1 - e^2 sin^2 lat)``."""
    s = math.sin(lat_deg * D2R)
    return ellipsoid.semimajor_axis_m / math.sqrt(1.0 - ellipsoid.eccentricity_sq * s * s)


# ---------------------------------------------------------------- exact ECEF / NED
def geodetic_to_ecef(
    lat_deg: float, lon_deg: float, h_m: float, *, ellipsoid: Ellipsoid = WGS84
) -> tuple[float, float, float]:
    """Geodetic (lat, lon, ellipsoidal height) to Earth-centred Earth-fixed x, y, z (m)."""
    lat, lon = lat_deg * D2R, lon_deg * D2R
    n = prime_vertical_radius_m(lat_deg, ellipsoid=ellipsoid)
    cl, sl = math.cos(lat), math.sin(lat)
    return (
        (n + h_m) * cl * math.cos(lon),
        (n + h_m) * cl * math.sin(lon),
        (n * (1.0 - ellipsoid.eccentricity_sq) + h_m) * sl,
    )


def ecef_to_geodetic(
    x_m: float, y_m: float, z_m: float, *, ellipsoid: Ellipsoid = WGS84
) -> tuple[float, float, float]:
    """ECEF to geodetic (lat deg, lon deg, h m), exact to machine precision.

    Fixed-point iteration ``lat = atan2(z + e^2 N sin(lat), p)`` (contracts by ~e^2 per
    step, so a handful of iterations), and the pole-safe height
    ``h = p cos(lat) + z sin(lat) - a sqrt(1 - e^2 sin^2 lat)``.
    """
    a = ellipsoid.semimajor_axis_m
    e2 = ellipsoid.eccentricity_sq
    p = math.hypot(x_m, y_m)
    lat = math.atan2(z_m, p * (1.0 - e2))
    for _ in range(20):
        s = math.sin(lat)
        n = a / math.sqrt(1.0 - e2 * s * s)
        new = math.atan2(z_m + e2 * n * s, p)
        if abs(new - lat) < 1e-15:
            lat = new
            break
        lat = new
    s, c = math.sin(lat), math.cos(lat)
    h = p * c + z_m * s - a * math.sqrt(1.0 - e2 * s * s)
    lon = math.atan2(y_m, x_m) if p > 0.0 else 0.0
    return lat * R2D, lon * R2D, h


def _ecef_to_ned_matrix(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """Rows: the north, east and down unit vectors at (lat0, lon0) in ECEF."""
    la, lo = lat0_deg * D2R, lon0_deg * D2R
    sla, cla, slo, clo = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    return np.array(
        [
            [-sla * clo, -sla * slo, cla],
            [-slo, clo, 0.0],
            [-cla * clo, -cla * slo, -sla],
        ]
    )


def geodetic_to_ned(
    lat_deg: float,
    lon_deg: float,
    h_m: float,
    lat0_deg: float,
    lon0_deg: float,
    h0_m: float,
    *,
    ellipsoid: Ellipsoid = WGS84,
) -> tuple[float, float, float]:
    """Exact local NED (north, east, down, m) of a point about the origin (lat0, lon0, h0)."""
    p = geodetic_to_ecef(lat_deg, lon_deg, h_m, ellipsoid=ellipsoid)
    o = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m, ellipsoid=ellipsoid)
    d = np.array([p[0] - o[0], p[1] - o[1], p[2] - o[2]])
    n, e, dn = _ecef_to_ned_matrix(lat0_deg, lon0_deg) @ d
    return float(n), float(e), float(dn)


def ned_to_geodetic(
    n_m: float,
    e_m: float,
    d_m: float,
    lat0_deg: float,
    lon0_deg: float,
    h0_m: float,
    *,
    ellipsoid: Ellipsoid = WGS84,
) -> tuple[float, float, float]:
    """Exact inverse of ``geodetic_to_ned``: (lat deg, lon deg in [-180, 180), h m)."""
    o = geodetic_to_ecef(lat0_deg, lon0_deg, h0_m, ellipsoid=ellipsoid)
    dx, dy, dz = _ecef_to_ned_matrix(lat0_deg, lon0_deg).T @ np.array([n_m, e_m, d_m])
    lat, lon, h = ecef_to_geodetic(
        o[0] + float(dx), o[1] + float(dy), o[2] + float(dz), ellipsoid=ellipsoid
    )
    return lat, wrap_lon_deg(lon), h


def wrap_lon_deg(lon_deg: float) -> float:
    """Wrap a longitude (or a longitude difference) to [-180, 180)."""
    return (lon_deg + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------- eq 23: paper's TM form
def geodetic_to_tm(
    lat_deg: float,
    lon_deg: float,
    h_m: float,
    lat0_deg: float,
    lon0_deg: float,
    h0_m: float = 0.0,
    *,
    ellipsoid: Ellipsoid = WGS84,
) -> tuple[float, float, float]:
    """The paper's eq 23 small-offset local ("TM") frame, NED-like (x north, y east, z down):

    ``x = (R_N + h)(lat - lat0)``, ``y = (R_E + h) cos(lat) (lon - lon0)``, ``z = -h``,
    angles in radians inside, radii from eq 24 at ``lat`` as printed. Two additions, both
    neutral for the paper's use: ``z = -(h - h0)`` (``h0 = 0`` gives the printed ``-h``),
    and the longitude difference wrapped to [-180, 180) so it works across the
    antimeridian. Good to centimetres within a few km of the origin; use
    ``geodetic_to_ned`` for exact work.
    """
    rn = meridian_radius_m(lat_deg, ellipsoid=ellipsoid)
    re = prime_vertical_radius_m(lat_deg, ellipsoid=ellipsoid)
    x = (rn + h_m) * (lat_deg - lat0_deg) * D2R
    y = (re + h_m) * math.cos(lat_deg * D2R) * wrap_lon_deg(lon_deg - lon0_deg) * D2R
    return x, y, -(h_m - h0_m)


# ---------------------------------------------------------------- eq 20: metres -> degrees
_MIN_COS_LAT = 1e-9  # below this the longitude rate is undefined (at a pole); clamp


def m2d_factors(
    lat_deg: float,
    *,
    exact: bool = True,
    alt_m: float = 0.0,
    alt_up: bool = True,
    ellipsoid: Ellipsoid = WGS84,
) -> tuple[float, float, float]:
    """The diagonal of ``m2d_matrix`` as three floats (for the hot path)."""
    c = max(math.cos(lat_deg * D2R), _MIN_COS_LAT)
    if exact:
        rn = meridian_radius_m(lat_deg, ellipsoid=ellipsoid) + alt_m
        re = (prime_vertical_radius_m(lat_deg, ellipsoid=ellipsoid) + alt_m) * c
    else:
        a = ellipsoid.semimajor_axis_m
        b = ellipsoid.semiminor_axis_m
        rn = (a - b) * math.sin(lat_deg * D2R) + b
        re = a * c
    return 1.0 / (rn * D2R), 1.0 / (re * D2R), (-1.0 if alt_up else 1.0)


def m2d_matrix(
    lat_deg: float,
    *,
    exact: bool = True,
    alt_m: float = 0.0,
    alt_up: bool = True,
    ellipsoid: Ellipsoid = WGS84,
) -> np.ndarray:
    """Eq 20: the diagonal matrix taking an NED velocity (m/s) to (lat deg/s, lon deg/s,
    altitude m/s).

    ``exact=False`` is eq 20 as printed:
    ``diag(1/(((Re - Rp) sin(lat) + Rp) D2R), 1/(Re cos(lat) D2R), 1)`` with Re, Rp the
    equatorial and polar radii (a crude radius that is off by up to ~1 % in latitude; it
    also drops below Rp in the southern hemisphere, as printed).
    ``exact=True`` (default) uses the radii of curvature of eq 24 at height ``alt_m``:
    ``diag(1/((R_N + h) D2R), 1/((R_E + h) cos(lat) D2R), +-1)``.

    Third entry: the paper's ``1`` maps v_down to a "down" rate. Our altitude is positive
    up, so by default (``alt_up=True``) it is ``-1``: altitude rate = -v_down. Pass
    ``alt_up=False`` for the printed sign. At the poles cos(lat) is clamped to 1e-9.
    """
    return np.diag(
        m2d_factors(lat_deg, exact=exact, alt_m=alt_m, alt_up=alt_up, ellipsoid=ellipsoid)
    )


# ---------------------------------------------------------------- WGS-84 normal gravity
# NIMA TR8350.2 (3rd ed., 2000), tables 3.1-3.4 and eq 4-1, 4-3.
WGS84_GAMMA_EQUATOR_M_S2 = 9.7803253359  # normal gravity at the equator
WGS84_GAMMA_POLE_M_S2 = 9.8321849378  # normal gravity at the poles
WGS84_SOMIGLIANA_K = 0.00193185265241  # k = (b gamma_p) / (a gamma_e) - 1
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared
WGS84_M = 0.00344978650684  # m = omega^2 a^2 b / GM


def normal_gravity_m_s2(lat_deg: float, h_m: float = 0.0) -> float:
    """WGS-84 normal gravity (m/s^2) at geodetic latitude ``lat_deg`` and ellipsoidal height
    ``h_m``: Somigliana's closed formula (TR8350.2 eq 4-1)
    ``gamma = gamma_e (1 + k sin^2 lat) / sqrt(1 - e^2 sin^2 lat)`` and the free-air
    correction by the Taylor series (eq 4-3)
    ``gamma_h = gamma [1 - 2/a (1 + f + m - 2 f sin^2 lat) h + 3 h^2 / a^2]``.
    Constants are WGS-84's (no ellipsoid parameter: they belong together). Heights from
    an MSL altitude are fine: the geoid separation (< 110 m) changes gravity by < 35 um/s^2.
    """
    s2 = math.sin(lat_deg * D2R) ** 2
    g0 = WGS84_GAMMA_EQUATOR_M_S2 * (1.0 + WGS84_SOMIGLIANA_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    a = WGS84.semimajor_axis_m
    f = WGS84.flattening
    return g0 * (1.0 - 2.0 / a * (1.0 + f + WGS84_M - 2.0 * f * s2) * h_m + 3.0 * h_m * h_m / (a * a))
