"""Geodesy (eq 20, 23, 24, normal gravity) against pymap3d and published values."""

import math

import numpy as np
import pymap3d as pm
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.geodesy import (
    WGS84,
    Ellipsoid,
    ecef_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_ned,
    geodetic_to_tm,
    m2d_matrix,
    meridian_radius_m,
    ned_to_geodetic,
    normal_gravity_m_s2,
    prime_vertical_radius_m,
)

A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)
B = A * (1 - F)

# (lat, lon, h, lat0, lon0, h0): equator, mid-latitudes both hemispheres, near the poles,
# across the antimeridian, large offsets.
POINTS = [
    (0.0, 0.0, 0.0, 0.001, -0.002, 5.0),
    (0.0, 90.0, 100.0, 0.0, 89.99, 0.0),
    (45.0, 7.0, 300.0, 45.01, 7.02, 250.0),
    (-33.85, 151.21, 20.0, -33.86, 151.2, 0.0),
    (37.5665, 126.978, 38.0, 37.56, 126.97, 30.0),
    (89.9995, 10.0, 0.0, 89.999, -170.0, 5.0),  # over the north pole
    (-89.999, 45.0, 2800.0, -89.998, 44.0, 2790.0),
    (51.0, 179.9999, 10.0, 51.0, -179.9999, 0.0),  # across the antimeridian
    (-16.0, -179.999, 0.0, -16.001, 179.999, 3.0),
    (10.0, 20.0, 10000.0, 9.0, 21.0, 0.0),  # ~150 km away, 10 km up
]


@pytest.mark.parametrize("lat,lon,h,lat0,lon0,h0", POINTS)
def test_geodetic_to_ned_matches_pymap3d(lat, lon, h, lat0, lon0, h0):
    ours = geodetic_to_ned(lat, lon, h, lat0, lon0, h0)
    ref = pm.geodetic2ned(lat, lon, h, lat0, lon0, h0)
    assert np.allclose(ours, ref, atol=1e-3, rtol=0)


@pytest.mark.parametrize("lat,lon,h,lat0,lon0,h0", POINTS)
def test_ned_to_geodetic_matches_pymap3d_and_round_trips(lat, lon, h, lat0, lon0, h0):
    n, e, d = pm.geodetic2ned(lat, lon, h, lat0, lon0, h0)
    la, lo, hh = ned_to_geodetic(n, e, d, lat0, lon0, h0)
    rla, rlo, rh = pm.ned2geodetic(n, e, d, lat0, lon0, h0)
    # 1 mm on the ground: 1e-8 deg of latitude is 1.1 mm
    assert abs(la - rla) < 1e-8 and abs(hh - rh) < 1e-3
    dlon = (lo - rlo + 180) % 360 - 180
    assert abs(dlon) * math.cos(math.radians(lat)) < 1e-8
    assert abs(la - lat) < 1e-8 and abs(hh - h) < 1e-3
    assert abs((lo - lon + 180) % 360 - 180) * math.cos(math.radians(lat)) < 1e-8
    assert -180.0 <= lo < 180.0


@settings(max_examples=200, deadline=None)
@given(
    lat=st.floats(-90, 90),
    lon=st.floats(-180, 180),
    h=st.floats(-500, 20000),
)
def test_ecef_round_trip_everywhere(lat, lon, h):
    x, y, z = geodetic_to_ecef(lat, lon, h)
    rx, ry, rz = pm.geodetic2ecef(lat, lon, h)
    assert np.allclose((x, y, z), (rx, ry, rz), atol=1e-6)
    la, lo, hh = ecef_to_geodetic(x, y, z)
    assert abs(la - lat) < 1e-9 and abs(hh - h) < 1e-4
    if abs(lat) < 89.9999:
        assert abs((lo - lon + 180) % 360 - 180) < 1e-9


def test_radii_textbook_values():
    # Equator: M = a (1 - e^2) = 6 335 439.327 m, N = a; poles: M = N = a^2 / b = 6 399 593.626 m.
    assert meridian_radius_m(0.0) == pytest.approx(6335439.327, abs=1e-3)
    assert prime_vertical_radius_m(0.0) == pytest.approx(6378137.0, abs=1e-6)
    assert meridian_radius_m(90.0) == pytest.approx(6399593.626, abs=1e-3)
    assert prime_vertical_radius_m(90.0) == pytest.approx(6399593.626, abs=1e-3)
    assert meridian_radius_m(-90.0) == pytest.approx(A * A / B, abs=1e-6)
    # mid-latitude, hand formula with the 3/2 power
    s2 = math.sin(math.radians(45.0)) ** 2
    assert meridian_radius_m(45.0) == pytest.approx(A * (1 - E2) / (1 - E2 * s2) ** 1.5, rel=1e-14)


def test_ellipsoid_parameter_sphere():
    sphere = Ellipsoid(6371000.0, 0.0)
    assert meridian_radius_m(33.0, ellipsoid=sphere) == pytest.approx(6371000.0)
    assert prime_vertical_radius_m(71.0, ellipsoid=sphere) == pytest.approx(6371000.0)
    with pytest.raises(ValueError):
        Ellipsoid(-1.0, 0.0)
    assert WGS84.semiminor_axis_m == pytest.approx(6356752.314245, abs=1e-6)


@pytest.mark.parametrize("lat0,lon0", [(0.0, 0.0), (37.5, 127.0), (-60.0, 179.995), (70.0, -20.0)])
def test_tm_eq23_close_to_exact_ned_for_small_offsets(lat0, lon0):
    # a point ~100 m NE of the origin, same height
    lat, lon = lat0 + 0.0009, lon0 + 0.0012
    x, y, z = geodetic_to_tm(lat, lon, 50.0, lat0, lon0, 50.0)
    n, e, d = pm.geodetic2ned(lat, lon, 50.0, lat0, lon0, 50.0)
    assert abs(x - n) < 0.02 and abs(y - e) < 0.02 and abs(z - 0.0) < 1e-12
    # as printed: z = -h when h0 = 0
    assert geodetic_to_tm(lat0, lon0, 12.0, lat0, lon0)[2] == -12.0


def test_m2d_exact_and_printed():
    lat = 37.5
    M = m2d_matrix(lat)
    rn = meridian_radius_m(lat)
    re = prime_vertical_radius_m(lat)
    d2r = math.pi / 180
    assert M[0, 0] == pytest.approx(1 / (rn * d2r), rel=1e-14)
    assert M[1, 1] == pytest.approx(1 / (re * math.cos(lat * d2r) * d2r), rel=1e-14)
    assert M[2, 2] == -1.0  # altitude up: rate = -v_down
    # printed eq 20 with hand numbers
    P = m2d_matrix(lat, exact=False, alt_up=False)
    crude = (A - B) * math.sin(lat * d2r) + B
    assert P[0, 0] == pytest.approx(1 / (crude * d2r), rel=1e-14)
    assert P[1, 1] == pytest.approx(1 / (A * math.cos(lat * d2r) * d2r), rel=1e-14)
    assert P[2, 2] == 1.0
    # 1 m/s north for 1 s moves 1 m on the ground (pymap3d, 1 mm)
    dlat = M[0, 0] * 1.0
    n, _, _ = pm.geodetic2ned(lat + dlat, 127.0, 0.0, lat, 127.0, 0.0)
    assert n == pytest.approx(1.0, abs=1e-3)
    # The crude radius differs from the exact one by ~0.6 % here.
    assert abs(P[0, 0] / M[0, 0] - 1) > 1e-3


def test_normal_gravity_published_values():
    # NIMA TR8350.2 table 3.4: gamma_e, gamma_p
    assert normal_gravity_m_s2(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert normal_gravity_m_s2(90.0, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    assert normal_gravity_m_s2(-90.0, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    # Somigliana in its original form from a, b, gamma_e, gamma_p only (independent of
    # the k and e^2 constants the implementation uses), at a few latitudes
    ge, gp = 9.7803253359, 9.8321849378
    for lat in (10.0, 30.0, 45.0, 60.0, -75.0):
        c2, s2 = math.cos(math.radians(lat)) ** 2, math.sin(math.radians(lat)) ** 2
        ref = (A * ge * c2 + B * gp * s2) / math.sqrt(A * A * c2 + B * B * s2)
        assert normal_gravity_m_s2(lat, 0.0) == pytest.approx(ref, abs=1e-9)
    # free-air gradient ~ -3.086e-6 s^-2: 1000 m up loses ~3.09 mm/s^2
    dg = normal_gravity_m_s2(45.0, 1000.0) - normal_gravity_m_s2(45.0, 0.0)
    assert dg == pytest.approx(-3.086e-3, abs=2e-5)
