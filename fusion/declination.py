"""Magnetic declination (and the rest of the main field) from the World Magnetic Model.

A thin wrapper over ``pygeomag`` (pure Python port of NOAA's legacy WMM C code, MIT
licence), using its **WMM-2025** coefficients (epoch 2025.0, valid 2025.0-2030.0, released
2024-11-13). The coefficients are taken from the package's Python module
``pygeomag.wmm.wmm_2025`` (``coefficients_data``), not from its ``.COF`` file, so nothing
is read from disk at run time: the only I/O is the ordinary import of that module.

Conventions: declination east positive (degrees), inclination down positive; geodetic
latitude/longitude on WGS-84, height above the ellipsoid in metres (an MSL altitude is
fine: the geoid separation, < 110 m, moves the declination by far less than the model's
own 0.3-0.5 deg uncertainty). ``when`` is converted to a decimal year in UTC (a naive
datetime is taken as UTC). Outside 2025.0-2030.0 ``ValueError`` is raised unless
``allow_outside_lifespan=True`` (the secular variation is then extrapolated, as NOAA
warns against).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache

WMM_MODEL = "WMM-2025"


@dataclass(frozen=True, slots=True)
class MagneticField:
    """WMM main field at one place and time."""

    declination_deg: float  # east positive
    inclination_deg: float  # down positive
    total_intensity_ut: float
    horizontal_intensity_ut: float
    north_ut: float
    east_ut: float
    down_ut: float
    model: str  # e.g. "WMM-2025"
    decimal_year: float


@lru_cache(maxsize=1)
def _geomag():
    from pygeomag import GeoMag
    from pygeomag.wmm.wmm_2025 import WMM_2025

    g = GeoMag(coefficients_data=WMM_2025)
    if g.model != WMM_MODEL:  # pragma: no cover - a packaging change
        raise RuntimeError(f"pygeomag's wmm_2025 module holds {g.model!r}, expected {WMM_MODEL}")
    return g


def model_name() -> str:
    """Name of the model in use (``"WMM-2025"``)."""
    return _geomag().model


def model_life_span() -> tuple[float, float]:
    """(start, end) decimal years of the model's validity."""
    return tuple(float(x) for x in _geomag().life_span)  # type: ignore[return-value]


def decimal_year(when: datetime) -> float:
    """``when`` as a decimal year in UTC (naive = UTC), e.g. 2025-07-02T12:00Z -> 2025.50."""
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    when = when.astimezone(timezone.utc)
    y0 = datetime(when.year, 1, 1, tzinfo=timezone.utc)
    y1 = datetime(when.year + 1, 1, 1, tzinfo=timezone.utc)
    return when.year + (when - y0).total_seconds() / (y1 - y0).total_seconds()


def _check(lat_deg: float, lon_deg: float, alt_m: float) -> None:
    for name, v in (("lat_deg", lat_deg), ("lon_deg", lon_deg), ("alt_m", alt_m)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite")
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError("lat_deg must be in [-90, 90]")
    if not -1000.0 <= alt_m <= 850_000.0:
        raise ValueError("alt_m must be in [-1 km, 850 km] (the WMM's domain)")


def magnetic_field(
    lat_deg: float, lon_deg: float, alt_m: float, when: datetime, *, allow_outside_lifespan: bool = False
) -> MagneticField:
    """WMM-2025 main field at (lat, lon, height above the ellipsoid) and ``when``."""
    _check(lat_deg, lon_deg, alt_m)
    lon = (float(lon_deg) + 180.0) % 360.0 - 180.0
    t = decimal_year(when)
    g = _geomag()
    lo, hi = g.life_span
    if not (lo <= t <= hi) and not allow_outside_lifespan:
        raise ValueError(f"{when.isoformat()} (year {t:.3f}) is outside {g.model}'s life span {lo:g}-{hi:g}")
    r = g.calculate(glat=float(lat_deg), glon=lon, alt=float(alt_m) / 1000.0, time=t,
                    allow_date_outside_lifespan=True)
    return MagneticField(
        declination_deg=float(r.d),
        inclination_deg=float(r.i),
        total_intensity_ut=float(r.f) / 1000.0,
        horizontal_intensity_ut=float(r.h) / 1000.0,
        north_ut=float(r.x) / 1000.0,
        east_ut=float(r.y) / 1000.0,
        down_ut=float(r.z) / 1000.0,
        model=g.model,
        decimal_year=t,
    )


def declination_deg(
    lat_deg: float, lon_deg: float, alt_m: float, when: datetime, *, allow_outside_lifespan: bool = False
) -> float:
    """Magnetic declination in degrees, east positive (true heading = magnetic + this)."""
    return magnetic_field(lat_deg, lon_deg, alt_m, when, allow_outside_lifespan=allow_outside_lifespan).declination_deg


__all__ = [
    "WMM_MODEL",
    "MagneticField",
    "decimal_year",
    "declination_deg",
    "magnetic_field",
    "model_life_span",
    "model_name",
]
