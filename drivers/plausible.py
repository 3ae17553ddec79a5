"""The one plausibility gate every GPS fix passes before it leaves the driver layer.

A verified checksum is not a correct sentence: NMEA's 8-bit XOR lets about 1 in 256
corrupted sentences through (line noise on a UART, a USB-serial adapter dropping bytes),
and a fuzz of the gpsd corpus through ``companion gps-decode`` produced fixes at latitude
3.6e11 or 5.6e10 m/s. A driver therefore never hands on a value no receiver can output and
no vehicle can reach. ``FixGate`` is applied in ONE place: the common source loop
(``drivers.source.run_source``) that every GPS source of the daemon runs in (serial NMEA/
UBX, gpsd, DroneCAN), and ``companion gps-decode``, which feeds the same gate.

A fix with any implausible value is rejected whole (counted by reason in
``FixGate.rejected``): one corrupted field means the epoch's data cannot be trusted. The
gate also makes one normalisation: a fix without an altitude is never 3D (``fix_type``
3D/DGPS/RTK/PPP without ``alt_msl_m`` is lowered to 2D, counted in ``lowered_to_2d``), as
gpsd reports a GGA of quality 2 without altitude (mode 2), and as MAVLink's DGPS/RTK types
are 3D fixes.

Limits (each with its unit):

- ``|lat| <= 90 deg``, ``|lon| <= 180 deg`` (WGS-84 ranges).
- ground speed and each velocity component ``<= SPEED_MAX_M_S = 515 m/s``: the COCOM
  export limit (1000 knots = 514.4 m/s) at which GNSS receivers stop reporting; nothing
  this daemon navigates goes faster.
- altitude MSL in ``[ALT_MIN_M, ALT_MAX_M] = [-1000 m, 18000 m]``: 18 km is the COCOM
  altitude limit (60,000 ft) of civil receivers; -1000 m is below the lowest dry land
  (Dead Sea shore, about -430 m) with margin for geoid and receiver error.
- geoid separation ``|N| <= GEOID_SEP_MAX_M = 200 m`` (the geoid stays within about
  -107 .. +86 m of the WGS-84 ellipsoid, EGM96/EGM2008).
- DOPs in ``[0, DOP_MAX = 655.35]`` (the largest a u-blox NAV-DOP/NAV-PVT reports: uint16 x
  0.01; NMEA receivers say 99.99 for "no fix"); accuracies ``>= 0`` and at most
  ``ACC_MAX_M = 4.3e6 m`` (u-blox hAcc/vAcc: uint32 mm); speed accuracy at most
  ``SPEED_ACC_MAX_M_S = 4.3e6 m/s`` (uint32 mm/s).
- satellites in ``[0, SATELLITES_MAX = 255]`` (uint8 in UBX numSV and MAVLink).
- course in ``[0, 360)`` deg; every float finite.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

from drivers.samples import GpsFix, GpsFixType

LAT_MAX_DEG = 90.0
LON_MAX_DEG = 180.0
SPEED_MAX_M_S = 515.0  # COCOM: 1000 knots (514.4 m/s)
ALT_MAX_M = 18_000.0  # COCOM: 18 km (60,000 ft)
ALT_MIN_M = -1_000.0  # below the lowest dry land (about -430 m) with margin
GEOID_SEP_MAX_M = 200.0  # |geoid - ellipsoid| < ~107 m everywhere
DOP_MAX = 655.35  # u-blox uint16 x 0.01
ACC_MAX_M = 4.3e6  # u-blox uint32 mm
SPEED_ACC_MAX_M_S = 4.3e6  # u-blox uint32 mm/s
SATELLITES_MAX = 255  # uint8


def _bad_float(v, lo: float, hi: float) -> bool:
    """True when ``v`` is given and not a finite number in [lo, hi]."""
    if v is None:
        return False
    try:
        x = float(v)
    except (TypeError, ValueError):
        return True
    return not (math.isfinite(x) and lo <= x <= hi)


def implausible(fix: GpsFix) -> str | None:
    """The first implausible field of ``fix`` (its name), or None when every value is one
    a receiver can output and a vehicle reach (module doc for the limits)."""
    checks = (
        ("lat_deg", fix.lat_deg, -LAT_MAX_DEG, LAT_MAX_DEG),
        ("lon_deg", fix.lon_deg, -LON_MAX_DEG, LON_MAX_DEG),
        ("alt_msl_m", fix.alt_msl_m, ALT_MIN_M, ALT_MAX_M),
        ("geoid_sep_m", fix.geoid_sep_m, -GEOID_SEP_MAX_M, GEOID_SEP_MAX_M),
        ("speed_m_s", fix.speed_m_s, 0.0, SPEED_MAX_M_S),
        ("course_deg", fix.course_deg, 0.0, 360.0),
        ("hdop", fix.hdop, 0.0, DOP_MAX),
        ("vdop", fix.vdop, 0.0, DOP_MAX),
        ("h_acc_m", fix.h_acc_m, 0.0, ACC_MAX_M),
        ("v_acc_m", fix.v_acc_m, 0.0, ACC_MAX_M),
        ("s_acc_m_s", fix.s_acc_m_s, 0.0, SPEED_ACC_MAX_M_S),
    )
    for name, v, lo, hi in checks:
        if _bad_float(v, lo, hi):
            return name
    if fix.course_deg is not None and float(fix.course_deg) >= 360.0:
        return "course_deg"
    if fix.vel_ned_m_s is not None:
        try:
            comps = list(fix.vel_ned_m_s)
        except TypeError:
            return "vel_ned_m_s"
        if len(comps) != 3 or any(_bad_float(c, -SPEED_MAX_M_S, SPEED_MAX_M_S) for c in comps):
            return "vel_ned_m_s"
        vn, ve = comps[0], comps[1]
        if vn is None or ve is None or math.hypot(vn, ve) > SPEED_MAX_M_S:
            return "vel_ned_m_s"
    sats = fix.satellites
    if sats is not None and (isinstance(sats, bool) or not isinstance(sats, int)
                             or not 0 <= sats <= SATELLITES_MAX):
        return "satellites"
    return None


class FixGate:
    """Counts and drops implausible fixes; lowers an altitude-less 3D fix to 2D."""

    def __init__(self) -> None:
        self.rejected: Counter = Counter()  # field name -> fixes rejected for it
        self.lowered_to_2d = 0
        self.passed = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def check(self, fix: GpsFix) -> GpsFix | None:
        """``fix`` (possibly with its fix type lowered), or None when rejected."""
        why = implausible(fix)
        if why is not None:
            self.rejected[why] += 1
            return None
        if fix.alt_msl_m is None and fix.fix_type >= GpsFixType.FIX_3D:
            fix = dataclasses.replace(fix, fix_type=GpsFixType.FIX_2D)
            self.lowered_to_2d += 1
        self.passed += 1
        return fix

    def filter(self, fixes) -> list[GpsFix]:
        out = []
        for f in fixes:
            g = self.check(f)
            if g is not None:
                out.append(g)
        return out
