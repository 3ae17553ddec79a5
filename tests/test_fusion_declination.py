"""fusion.declination against NOAA's published WMM2025 test values.

Reference numbers: NOAA NCEI, "WMM2025 test values" (the 12-point table of the WMM2025
Technical Report, also distributed as ``WMM2025_TEST_VALUES.txt`` in WMM2025COF.zip):
decimal year, height above the WGS-84 ellipsoid (km), geodetic latitude, longitude
(240 E written here as -120), declination (deg, 2 decimals). A second group is from the
100-vector file NOAA ships with the WMM2025 software. Neither file is in the pygeomag
wheel; the rows are copied here. The published values are rounded to 0.01 deg, so the
tolerance is 0.01 deg (pygeomag reproduces every row within 0.005 deg).
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import pytest

from fusion.declination import (
    WMM_MODEL,
    decimal_year,
    declination_deg,
    magnetic_field,
    model_life_span,
    model_name,
)

# (year, height km, lat, lon, declination deg): WMM2025 report test-value table
REPORT_TABLE = [
    (2025.0, 0, 80, 0, 1.28), (2025.0, 0, 0, 120, -0.16), (2025.0, 0, -80, -120, 68.78),
    (2025.0, 100, 80, 0, 0.85), (2025.0, 100, 0, 120, -0.15), (2025.0, 100, -80, -120, 68.21),
    (2027.5, 0, 80, 0, 2.59), (2027.5, 0, 0, 120, -0.24), (2027.5, 0, -80, -120, 68.49),
    (2027.5, 100, 80, 0, 2.16), (2027.5, 100, 0, 120, -0.23), (2027.5, 100, -80, -120, 67.93),
]
# rows of the 100-vector WMM2025_TEST_VALUES.txt
VECTOR_FILE_ROWS = [
    (2025.0, 28, 89, -121, -99.77), (2025.0, 65, 43, 93, 0.50), (2025.0, 51, -33, 109, -5.49),
    (2025.0, 18, 0, 21, 1.29), (2025.5, 50, -70, -133, 57.21), (2027.0, 67, -47, -32, -13.52),
]


def _when(year: float) -> datetime:
    y = int(math.floor(year))
    y0 = datetime(y, 1, 1, tzinfo=timezone.utc)
    y1 = datetime(y + 1, 1, 1, tzinfo=timezone.utc)
    return y0 + (y1 - y0) * (year - y)


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("year,h_km,lat,lon,dec", REPORT_TABLE + VECTOR_FILE_ROWS)
def test_noaa_wmm2025_test_values(year, h_km, lat, lon, dec):
    got = declination_deg(lat, lon, h_km * 1000.0, _when(year))
    assert _angle_diff(got, dec) <= 0.01


def test_longitude_240_equals_minus_120():
    w = _when(2025.0)
    assert declination_deg(-80, 240, 0, w) == pytest.approx(declination_deg(-80, -120, 0, w), abs=1e-9)


def test_model_and_field():
    assert model_name() == WMM_MODEL == "WMM-2025"
    assert model_life_span() == (2025.0, 2030.0)
    f = magnetic_field(37.5665, 126.978, 30.0, datetime(2026, 6, 1, tzinfo=timezone.utc))
    assert f.model == "WMM-2025"
    assert math.hypot(f.north_ut, f.east_ut) == pytest.approx(f.horizontal_intensity_ut, rel=1e-9)
    assert math.hypot(f.horizontal_intensity_ut, f.down_ut) == pytest.approx(f.total_intensity_ut, rel=1e-9)
    assert math.degrees(math.atan2(f.east_ut, f.north_ut)) == pytest.approx(f.declination_deg, abs=1e-9)
    assert 40.0 < f.total_intensity_ut < 60.0 and f.declination_deg < 0  # Seoul: west, ~ -9 deg


def test_decimal_year_is_utc_and_naive_is_utc():
    assert decimal_year(datetime(2025, 7, 2, 12, tzinfo=timezone.utc)) == pytest.approx(2025.5)
    assert decimal_year(datetime(2025, 7, 2, 12)) == pytest.approx(2025.5)
    kst = timezone(timedelta(hours=9))
    assert decimal_year(datetime(2025, 7, 2, 21, tzinfo=kst)) == pytest.approx(2025.5)


def test_outside_lifespan_and_bad_input():
    with pytest.raises(ValueError, match="life span"):
        declination_deg(0, 0, 0, datetime(2031, 1, 1, tzinfo=timezone.utc))
    assert math.isfinite(declination_deg(0, 0, 0, datetime(2031, 1, 1), allow_outside_lifespan=True))
    with pytest.raises(ValueError):
        declination_deg(91, 0, 0, datetime(2026, 1, 1))
    with pytest.raises(ValueError):
        declination_deg(float("nan"), 0, 0, datetime(2026, 1, 1))
