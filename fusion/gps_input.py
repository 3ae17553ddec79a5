"""What both navigators take from a GPS fix, written once: validation, velocity, fix
bookkeeping and the fix type an estimate can vouch for in dead reckoning. Pure code."""

from __future__ import annotations

import math
from datetime import datetime, timedelta

from drivers.samples import GpsFix, GpsFixType


def position_fix_ok(fix: GpsFix, t_last_pos_ns: int | None) -> bool:
    """A fix with a usable position: finite lat/lon in range, finite or absent altitude,
    and newer than the last position fix taken (``t_last_pos_ns``)."""
    lat, lon, alt = fix.lat_deg, fix.lon_deg, fix.alt_msl_m
    return (
        lat is not None
        and lon is not None
        and math.isfinite(lat)
        and math.isfinite(lon)
        and abs(lat) <= 90.0
        and abs(lon) <= 360.0
        and (alt is None or math.isfinite(alt))
        and (t_last_pos_ns is None or fix.t_mono_ns > t_last_pos_ns)
    )


def gps_velocity_ned(fix: GpsFix) -> tuple[tuple[float, float] | None, float | None]:
    """((vn, ve) or None, vd or None) in m/s from ``vel_ned_m_s``, else from RMC/VTG
    speed and course; non-finite parts are reported as unknown."""
    vn = ve = vd = None
    if fix.vel_ned_m_s is not None:
        vn, ve, vd = fix.vel_ned_m_s
    elif fix.speed_m_s is not None and fix.course_deg is not None:
        c = math.radians(fix.course_deg)
        vn, ve = fix.speed_m_s * math.cos(c), fix.speed_m_s * math.sin(c)
    horiz = None
    if vn is not None and ve is not None and math.isfinite(vn) and math.isfinite(ve):
        horiz = (float(vn), float(ve))
    if vd is not None and not math.isfinite(vd):
        vd = None
    return horiz, None if vd is None else float(vd)


def dead_reckoning_fix_type(
    fix_type: int, age_s: float, gps_timeout_s: float, dead_reckoning_2d_s: float
) -> tuple[int, bool]:
    """(fix type to report, dead reckoning?) ``age_s`` after the last fused position:
    the fix's own type while fresh, at most 2D up to ``dead_reckoning_2d_s``, then NO_FIX."""
    if age_s <= gps_timeout_s:
        return int(fix_type), False
    if age_s <= dead_reckoning_2d_s:
        return min(int(fix_type), int(GpsFixType.FIX_2D)), True
    return int(GpsFixType.NO_FIX), True


class FixMeta:
    """The latest fix (satellites, DOPs) and the latest fix that carried a UTC time."""

    __slots__ = ("latest", "timed")

    def __init__(self) -> None:
        self.latest: GpsFix | None = None
        self.timed: GpsFix | None = None

    def observe(self, fix: GpsFix) -> bool:
        """Take a fix; False for a stale one: a receiver repeating a fix (frozen output)
        or going back in time, whose measurement time is not after the last one's."""
        if (fix.time_utc is not None and self.timed is not None
                and self.timed.time_utc is not None and fix.time_utc <= self.timed.time_utc):
            return False
        self.latest = fix
        if fix.time_utc is not None:
            self.timed = fix
        return True

    def utc_at(self, t_mono_ns: int) -> datetime | None:
        """UTC at ``t_mono_ns``, carried from the latest timed fix."""
        f = self.timed
        if f is None or f.time_utc is None:
            return None
        return f.time_utc + timedelta(microseconds=(t_mono_ns - f.t_mono_ns) / 1000.0)

    def quality_at(self, t_mono_ns: int, stale_s: float) -> tuple[int | None, float | None,
                                                                    float | None]:
        """(satellites, hdop, vdop) to report at ``t_mono_ns``: the latest fix's, or
        (0, None, None) once no fix has come for longer than ``stale_s`` (receiver lost:
        no satellites, DOPs unknown; never the last values carried past the loss)."""
        f = self.latest
        if f is None:
            return None, None, None
        if (t_mono_ns - f.t_mono_ns) > stale_s * 1e9:
            return 0, None, None
        return f.satellites, f.hdop, f.vdop

    @property
    def satellites(self) -> int | None:
        return None if self.latest is None else self.latest.satellites

    @property
    def hdop(self) -> float | None:
        return None if self.latest is None else self.latest.hdop

    @property
    def vdop(self) -> float | None:
        return None if self.latest is None else self.latest.vdop


def estimate_from_fix(fix: GpsFix, t_mono_ns: int, meta: FixMeta, default_h_std_m: float = 5.0,
                      default_v_std_m: float = 10.0, default_s_std_m_s: float = 1.0,
                      stale_s: float | None = None):
    """GPS-only ``NavEstimate`` (the degraded mode while the IMU is lost): the fix's own
    position, velocity and accuracies, no attitude. None if the fix has no position.
    ``stale_s``: once no fix has come for longer, satellites 0, DOPs unknown and NO_FIX
    (the position is the last fix's, held)."""
    from .estimate import NavEstimate

    if not fix.has_position or not position_fix_ok(fix, None):
        return None
    horiz, vd = gps_velocity_ned(fix)
    vn, ve = horiz if horiz is not None else (0.0, 0.0)
    h = fix.h_acc_m if fix.h_acc_m is not None and fix.h_acc_m > 0 else default_h_std_m
    v = fix.v_acc_m if fix.v_acc_m is not None and fix.v_acc_m > 0 else default_v_std_m
    sp = fix.s_acc_m_s if fix.s_acc_m_s is not None and fix.s_acc_m_s > 0 else default_s_std_m_s
    sats, hdop, vdop = fix.satellites, fix.hdop, fix.vdop
    stale = stale_s is not None and (t_mono_ns - fix.t_mono_ns) > stale_s * 1e9
    fix_type = int(fix.fix_type) if fix.alt_msl_m is not None else min(int(fix.fix_type), int(GpsFixType.FIX_2D))
    if stale:  # the GPS lost too: the last position is held, vouched for by nothing
        sats, hdop, vdop = 0, None, None
        fix_type = min(fix_type, int(GpsFixType.NO_FIX))
    return NavEstimate(
        t_mono_ns=int(t_mono_ns),
        lat_deg=float(fix.lat_deg),
        lon_deg=float(fix.lon_deg),
        alt_msl_m=float(fix.alt_msl_m) if fix.alt_msl_m is not None else 0.0,
        vel_ned_m_s=(vn, ve, vd if vd is not None else 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        roll_rad=0.0,
        pitch_rad=0.0,
        yaw_rad=0.0,
        rate_body_rad_s=(0.0, 0.0, 0.0),
        pos_std_ned_m=(h / math.sqrt(2.0), h / math.sqrt(2.0), v),
        vel_std_ned_m_s=(sp, sp, sp if vd is not None else 10.0 * sp),
        fix_type=fix_type,
        satellites=sats,
        hdop=hdop,
        vdop=vdop,
        time_utc=meta.utc_at(t_mono_ns),
        heading_valid=False,
        attitude_valid=False,
        dead_reckoning=stale,
        profile="gps-only",
    )
