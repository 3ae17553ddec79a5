"""Typed samples that drivers yield. Units are in the field names; frames are stated.

Sensor frame ("chip axes"): the MPU-9150 accelerometer/gyro axes as printed on the
package. Magnetometer samples are already remapped onto those axes (AK8975 x<-y, y<-x,
z<- -z), so all three sensors share one frame. The mounting rotation into the vehicle
body frame (FRD) is applied by the daemon, not by the drivers (see ``drivers.frames_vocab``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from datetime import datetime


class ImuFlags(enum.IntFlag):
    """Per-sample quality flags (data, never silently dropped)."""

    NONE = 0
    ACCEL_SATURATED = 1 << 0  # an accelerometer axis at +-full scale
    GYRO_SATURATED = 1 << 1  # a gyro axis at +-full scale
    STUCK_AXIS = 1 << 2  # an axis repeated the identical raw word for too long
    TIMESTAMP_RESYNC = 1 << 3  # sample clock re-anchored to the host clock (gap/jitter)
    MAG_OVERFLOW = 1 << 4  # AK8975 ST2 HOFL: |x|+|y|+|z| > 4912 uT
    MAG_DATA_ERROR = 1 << 5  # AK8975 ST2 DERR


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One accelerometer + gyro + temperature sample, sensor frame."""

    t_mono_ns: int  # sample instant on the host monotonic clock (from the sample clock)
    accel_m_s2: tuple[float, float, float]  # specific force
    gyro_rad_s: tuple[float, float, float]
    temp_c: float
    flags: ImuFlags = ImuFlags.NONE
    seq: int = 0  # sample counter from the driver (gaps reveal drops)


@dataclass(frozen=True, slots=True)
class MagSample:
    """One magnetometer sample, remapped onto the accel/gyro sensor axes."""

    t_mono_ns: int
    mag_ut: tuple[float, float, float]  # sensitivity-adjusted (ASA) field, microtesla
    flags: ImuFlags = ImuFlags.NONE


class GpsFixType(enum.IntEnum):
    """MAVLink GPS_FIX_TYPE values (common.xml)."""

    NO_GPS = 0
    NO_FIX = 1
    FIX_2D = 2
    FIX_3D = 3
    DGPS = 4
    RTK_FLOAT = 5
    RTK_FIXED = 6
    STATIC = 7
    PPP = 8


@dataclass(frozen=True, slots=True)
class GpsFix:
    """One navigation solution from a GNSS receiver.

    ``None`` means the receiver did not say (never a made-up zero). ``t_mono_ns`` is the
    host monotonic time at which the epoch's data arrived; ``time_utc`` is the
    receiver's own measurement time.
    """

    t_mono_ns: int
    time_utc: datetime | None  # timezone-aware UTC measurement time of the fix
    fix_type: GpsFixType
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_msl_m: float | None = None
    geoid_sep_m: float | None = None  # height of the geoid above the WGS-84 ellipsoid
    vel_ned_m_s: tuple[float, float, float | None] | None = None  # vd None if unknown
    speed_m_s: float | None = None  # ground speed
    course_deg: float | None = None  # course over ground, true, [0, 360)
    satellites: int | None = None
    hdop: float | None = None
    vdop: float | None = None
    h_acc_m: float | None = None  # 1-sigma horizontal position accuracy
    v_acc_m: float | None = None  # 1-sigma vertical position accuracy
    s_acc_m_s: float | None = None  # 1-sigma speed accuracy
    source: str = ""  # e.g. "nmea:GN", "ubx:NAV-PVT"

    @property
    def has_position(self) -> bool:
        return (
            self.fix_type >= GpsFixType.FIX_2D
            and self.lat_deg is not None
            and self.lon_deg is not None
        )
