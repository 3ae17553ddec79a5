"""Pure MAVLink message building: a ``NavEstimate`` in, plain field dicts out.

Every unit conversion between the navigator and the wire happens here, once. The dicts
are keyed by the MAVLink field names of ``common.xml`` so that ``link`` can encode them
with ``conn.mav.<name>_encode(**fields)`` and the recorder can log exactly what went out.
No pymavlink import: this module is testable without any link.

Units on the wire (GPS_INPUT): lat/lon degE7 (int32), alt m MSL, hdop/vdop unitless,
vn/ve/vd m/s NED, accuracies m and m/s (1-sigma), yaw cdeg (0 = unknown, 36000 = north).

HDOP policy (ArduPilot multiplies ``hdop`` by 100 into a uint16, and EKF3 needs a known
HDOP <= 2.5 to align; with the HDOP ignore bit set it never aligns):

* receiver HDOP known -> sent as is (clamped to ``DOP_MAX``);
* unknown, but the filter has a positive horizontal 1-sigma ``h_acc`` -> HDOP is derived
  as ``h_acc_m / HDOP_DERIVATION_UERE_M`` with a deliberately small 1 m user-equivalent
  range error, so the derived value is pessimistic (real UERE is 1-5 m, so the true HDOP
  is at most this) and grows honestly with the filter's uncertainty in dead reckoning;
  the HDOP ignore bit stays clear because the value is vouched for by the covariance;
* neither -> HDOP ignore bit set and ``DOP_UNKNOWN`` (99.99, i.e. ArduPilot's own
  9999 "unknown DOP") sent, never 65535.

VDOP is only passed through (ignore bit when unknown): no autopilot gate depends on it.
"""

from __future__ import annotations

import enum
import math
from datetime import datetime, timezone

from drivers.gps_time import utc_to_gps_week_ms
from fusion.estimate import NavEstimate

# --- identities -----------------------------------------------------------------------
COMPANION_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
DEFAULT_SOURCE_SYSTEM_ID = 1  # same system as the autopilot it serves
MAVLINK_VERSION_FIELD = 3  # HEARTBEAT.mavlink_version (always 3 for MAVLink 1 and 2)

# --- enums (common.xml values) ---------------------------------------------------------
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8


class MavState(enum.IntEnum):
    """MAV_STATE (HEARTBEAT.system_status)."""

    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7
    FLIGHT_TERMINATION = 8


class MavSeverity(enum.IntEnum):
    """MAV_SEVERITY (STATUSTEXT.severity)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class GpsInputIgnoreFlags(enum.IntFlag):
    """GPS_INPUT_IGNORE_FLAGS: a set bit means "do not use this field"."""

    NONE = 0
    ALT = 1
    HDOP = 2
    VDOP = 4
    VEL_HORIZ = 8
    VEL_VERT = 16
    SPEED_ACCURACY = 32
    HORIZONTAL_ACCURACY = 64
    VERTICAL_ACCURACY = 128


GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_2D = 2
GPS_FIX_TYPE_3D = 3
GPS_FIX_TYPE_MAX = 8  # GPS_FIX_TYPE_PPP

# --- conversions and limits -------------------------------------------------------------
DEG_E7_PER_DEG = 10_000_000
CDEG_PER_DEG = 100
CDEG_NORTH = 36_000  # GPS_INPUT.yaw for true north (0 means "no yaw")
CDEG_UNKNOWN = 0
US_PER_S = 1_000_000
UNIX_EPOCH_UTC = datetime(1970, 1, 1, tzinfo=timezone.utc)
SATELLITES_UNKNOWN = 255
SATELLITES_MAX_KNOWN = 254
DOP_UNKNOWN = 99.99  # x100 = 9999, ArduPilot's GPS_UNKNOWN_DOP; fits the uint16 it uses
DOP_MAX = 99.99
HDOP_DERIVATION_UERE_M = 1.0  # see module docstring
UINT16_MAX = 65_535
UINT32_MOD = 1 << 32
STATUSTEXT_MAX_CHARS = 50


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"NavEstimate.{name} is not finite: {value!r}")
    return v


def _finite_seq(name: str, values) -> tuple[float, ...]:
    return tuple(_finite(f"{name}[{i}]", v) for i, v in enumerate(values))


def round_half_away(x: float) -> int:
    """Round to the nearest integer, ties away from zero (not Python's ties-to-even)."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def deg_to_deg_e7(angle_deg: float) -> int:
    return round_half_away(angle_deg * DEG_E7_PER_DEG)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle into (-pi, pi]."""
    a = math.fmod(angle_rad, 2.0 * math.pi)  # (-2pi, 2pi)
    if a > math.pi:
        a -= 2.0 * math.pi
    elif a <= -math.pi:
        a += 2.0 * math.pi
    return a


def wrap_lon_deg(lon_deg: float) -> float:
    """Wrap a longitude into [-180, 180)."""
    return (lon_deg + 180.0) % 360.0 - 180.0


def heading_rad_to_cdeg(yaw_rad: float) -> int:
    """True heading in rad -> GPS_INPUT.yaw cdeg in 1..36000 (north is 36000, never 0)."""
    cdeg = round_half_away(math.degrees(yaw_rad) % 360.0 * CDEG_PER_DEG) % CDEG_NORTH
    return CDEG_NORTH if cdeg == 0 else cdeg


def utc_to_unix_us(t_utc: datetime) -> int:
    """Microseconds since the Unix epoch, exact integer arithmetic."""
    if t_utc.tzinfo is None:
        raise ValueError("time_utc must be timezone-aware (UTC)")
    d = t_utc - UNIX_EPOCH_UTC
    return (d.days * 86_400 + d.seconds) * US_PER_S + d.microseconds


def _clamp_dop(dop: float) -> float:
    return min(max(dop, 0.0), DOP_MAX)


def gps_input_fields(est: NavEstimate, gps_id: int = 0) -> dict:
    """GPS_INPUT fields for ``est``; raises ``ValueError`` on NaN/Inf or bad ranges.

    ``gps_id`` is the autopilot's zero-based GPS slot (ArduPilot drops a mismatch
    silently). Ignore bits are set exactly for the fields this estimate cannot vouch for.
    """
    if not 0 <= gps_id <= 255:
        raise ValueError(f"gps_id must be 0..255, got {gps_id}")
    lat_deg = _finite("lat_deg", est.lat_deg)
    lon_deg = _finite("lon_deg", est.lon_deg)
    alt_msl_m = _finite("alt_msl_m", est.alt_msl_m)
    vn, ve, vd = _finite_seq("vel_ned_m_s", est.vel_ned_m_s)
    _finite_seq("pos_std_ned_m", est.pos_std_ned_m)
    _finite_seq("vel_std_ned_m_s", est.vel_std_ned_m_s)
    if est.heading_valid:
        _finite("yaw_rad", est.yaw_rad)
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError(f"latitude out of range: {lat_deg}")
    h_acc_m = est.h_acc_m
    v_acc_m = est.v_acc_m
    s_acc_m_s = est.s_acc_m_s

    fix_type = min(max(int(est.fix_type), 0), GPS_FIX_TYPE_MAX)
    flags = GpsInputIgnoreFlags.NONE
    if fix_type < GPS_FIX_TYPE_3D:
        flags |= GpsInputIgnoreFlags.ALT | GpsInputIgnoreFlags.VEL_VERT
    if fix_type < GPS_FIX_TYPE_2D:
        flags |= GpsInputIgnoreFlags.VEL_HORIZ

    # HDOP: see the module docstring for the policy.
    if est.hdop is not None:
        hdop = _clamp_dop(_finite("hdop", est.hdop))
    elif h_acc_m > 0.0:
        hdop = _clamp_dop(h_acc_m / HDOP_DERIVATION_UERE_M)
    else:
        hdop = DOP_UNKNOWN
        flags |= GpsInputIgnoreFlags.HDOP
    if est.vdop is not None:
        vdop = _clamp_dop(_finite("vdop", est.vdop))
    else:
        vdop = DOP_UNKNOWN
        flags |= GpsInputIgnoreFlags.VDOP

    # A zero sigma is not an accuracy: it is a missing one.
    if not s_acc_m_s > 0.0:
        flags |= GpsInputIgnoreFlags.SPEED_ACCURACY
        s_acc_m_s = 0.0
    if not h_acc_m > 0.0:
        flags |= GpsInputIgnoreFlags.HORIZONTAL_ACCURACY
        h_acc_m = 0.0
    if not v_acc_m > 0.0 or fix_type < GPS_FIX_TYPE_3D:
        flags |= GpsInputIgnoreFlags.VERTICAL_ACCURACY
        v_acc_m = max(v_acc_m, 0.0)

    if est.time_utc is not None:
        time_usec = utc_to_unix_us(est.time_utc)
        time_week, time_week_ms = utc_to_gps_week_ms(est.time_utc)
        if not 0 <= time_week <= UINT16_MAX:
            raise ValueError(f"GPS week out of range: {time_week}")
    else:
        time_usec, time_week, time_week_ms = 0, 0, 0

    if est.satellites is None:
        satellites_visible = SATELLITES_UNKNOWN
    else:
        satellites_visible = min(max(int(est.satellites), 0), SATELLITES_MAX_KNOWN)

    yaw_cdeg = heading_rad_to_cdeg(est.yaw_rad) if est.heading_valid else CDEG_UNKNOWN

    return {
        "time_usec": time_usec,
        "gps_id": int(gps_id),
        "ignore_flags": int(flags),
        "time_week_ms": time_week_ms,
        "time_week": time_week,
        "fix_type": fix_type,
        "lat": deg_to_deg_e7(lat_deg),
        "lon": deg_to_deg_e7(wrap_lon_deg(lon_deg)),
        "alt": alt_msl_m,
        "hdop": float(hdop),
        "vdop": float(vdop),
        "vn": vn,
        "ve": ve,
        "vd": vd,
        "speed_accuracy": float(s_acc_m_s),
        "horiz_accuracy": float(h_acc_m),
        "vert_accuracy": float(v_acc_m),
        "satellites_visible": satellites_visible,
        "yaw": yaw_cdeg,
    }


def attitude_fields(est: NavEstimate, time_boot_ms: int) -> dict:
    """ATTITUDE fields: roll/pitch/yaw rad (yaw in (-pi, pi]), body rates rad/s."""
    roll = _finite("roll_rad", est.roll_rad)
    pitch = _finite("pitch_rad", est.pitch_rad)
    yaw = _finite("yaw_rad", est.yaw_rad)
    p, q, r = _finite_seq("rate_body_rad_s", est.rate_body_rad_s)
    return {
        "time_boot_ms": int(time_boot_ms) % UINT32_MOD,
        "roll": wrap_pi(roll),
        "pitch": wrap_pi(pitch),
        "yaw": wrap_pi(yaw),
        "rollspeed": p,
        "pitchspeed": q,
        "yawspeed": r,
    }


def heartbeat_fields(system_status: int = MavState.ACTIVE) -> dict:
    """HEARTBEAT of an onboard controller that is not an autopilot."""
    return {
        "type": MAV_TYPE_ONBOARD_CONTROLLER,
        "autopilot": MAV_AUTOPILOT_INVALID,
        "base_mode": 0,
        "custom_mode": 0,
        "system_status": int(system_status),
        "mavlink_version": MAVLINK_VERSION_FIELD,
    }


def statustext_fields(text: str, severity: int = MavSeverity.WARNING) -> dict:
    """STATUSTEXT fields; ``text`` is made ASCII and cut to the 50-character field.

    ``text`` stays a ``str`` here (JSON-recordable); the link encodes it to bytes.
    """
    ascii_text = text.encode("ascii", "replace").decode("ascii")[:STATUSTEXT_MAX_CHARS]
    return {"severity": int(severity), "text": ascii_text, "id": 0, "chunk_seq": 0}
