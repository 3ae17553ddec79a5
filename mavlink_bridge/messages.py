"""Pure MAVLink message building: a ``NavEstimate`` in, plain field dicts out.

Every unit conversion between the navigator and the wire happens here, once. The dicts
are keyed by the MAVLink field names of ``common.xml`` so that ``link`` can encode them
with ``conn.mav.<name>_encode(**fields)`` and the recorder can log exactly what went out.
No pymavlink import: this module is testable without any link.

Units on the wire (GPS_INPUT): lat/lon degE7 (int32), alt m MSL, hdop/vdop unitless,
vn/ve/vd m/s NED, accuracies m and m/s (1-sigma; ``horiz_accuracy`` per axis, the larger
of north and east, as EKF3 reads it; ``speed_accuracy`` the 3-D norm, see
``gps_input_fields``), yaw cdeg (0 = unknown, 36000 = north).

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

GPS lost (the estimate's ``satellites`` is 0: the navigators zero it once no fix has come
for their GPS timeout, ``fusion.gps_input.FixMeta.quality_at``): ``satellites_visible`` 0
and HDOP/VDOP ``DOP_UNKNOWN`` with their ignore bits *clear*. AP_GPS_MAV.cpp writes
``state.hdop``/``vdop`` only when the bit is clear, so a set bit would leave the last good
HDOP of the unplugged receiver in force; the explicit 99.99 becomes its own 9999 "unknown".
GPS_RAW_INT sends UINT16_MAX (common.xml's unknown) for its DOPs.

Where a field choice follows an autopilot's reading of it, the comment cites the source:
ArduPilot ``libraries/AP_GPS/AP_GPS_MAV.cpp`` (GPS_INPUT) and PX4
``src/modules/mavlink/mavlink_receiver.cpp`` (``handle_message_hil_gps``); the facts are
summarised in docs/mavlink.md.

fix_type is always the estimate's own ``fix_type``: the navigator lowers it in dead
reckoning (<= 2D, then NO_FIX), and every builder here passes it through unchanged (clamped
to the GPS_FIX_TYPE range), so an autopilot never sees a 3D fix the filter cannot vouch for.
"""

from __future__ import annotations

import enum
import math
from datetime import datetime, timezone

from drivers.gps_time import utc_to_gps_week_ms
from fusion.estimate import NavEstimate
from fusion.geodesy import wrap_lon_deg  # [-180, 180), re-exported for callers of this module

# --- identities -----------------------------------------------------------------------
COMPANION_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
DEFAULT_SOURCE_SYSTEM_ID = 1  # same system as the autopilot it serves
MAVLINK_VERSION_FIELD = 3  # HEARTBEAT.mavlink_version (always 3 for MAVLink 1 and 2)

# --- enums (common.xml values) ---------------------------------------------------------
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_COMP_ID_AUTOPILOT1 = 1

# MAV_SYS_STATUS_SENSOR bits (SYS_STATUS)
SENSOR_3D_GYRO = 1
SENSOR_3D_ACCEL = 2
SENSOR_3D_MAG = 4
SENSOR_GPS = 32
SENSORS_GPS_INS = SENSOR_3D_GYRO | SENSOR_3D_ACCEL | SENSOR_3D_MAG | SENSOR_GPS

# GLOBAL_POSITION_SENSOR enums
GLOBAL_POSITION_SRC_ESTIMATOR = 6
GLOBAL_POSITION_UNHEALTHY = 1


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
UINT16_MAX_VALID = 65_534  # largest value that does not mean "unknown"
INT16_MAX = 32_767
INT32_MAX = 2_147_483_647
UINT32_MAX = (1 << 32) - 1
UINT32_MOD = 1 << 32
CDEG_FULL = 36_000
COG_MIN_SPEED_M_S = 0.5  # below this ground speed the course is noise: sent as unknown
MM_PER_M = 1000
CM_PER_M = 100
STATUSTEXT_MAX_CHARS = 50
STATUSTEXT_MAX_CHUNKS = 4  # a long text: at most 200 characters, in chunks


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
    """Wrap an angle into (-pi, pi]; an angle already in range is returned unchanged.

    Not ``fusion.frames.wrap_pi``: that one shifts by pi and back, which moves in-range
    angles by an ulp (0.1 -> 0.10000000000000009); ATTITUDE passes them through exactly.
    """
    a = math.fmod(angle_rad, 2.0 * math.pi)  # (-2pi, 2pi)
    if a > math.pi:
        a -= 2.0 * math.pi
    elif a <= -math.pi:
        a += 2.0 * math.pi
    return a


def _deg_to_cdeg_0_35999(angle_deg: float) -> int:
    """An angle in deg -> cdeg in 0..35999 (359.999 rounds to 0, never to 36000)."""
    return round_half_away(angle_deg % 360.0 * CDEG_PER_DEG) % CDEG_FULL


def heading_rad_to_cdeg(yaw_rad: float) -> int:
    """True heading in rad -> GPS_INPUT.yaw cdeg in 1..36000 (north is 36000, never 0)."""
    return _deg_to_cdeg_0_35999(math.degrees(yaw_rad)) or CDEG_NORTH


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
    lat_deg, lon_deg, alt_msl_m, (vn, ve, vd) = _checked_position(est)
    # EKF3 takes horiz_accuracy as each of north and east's 1-sigma (R_OBS[3] = R_OBS[4] =
    # sq(gpsPosAccuracy), AP_NavEKF3_PosVelFusion.cpp): the per-axis figure is sent (the
    # radial one was sqrt 2 x cautious). speed_accuracy is also per axis there, but the
    # per-axis velocity 1-sigma covers only 93-95 % of the errors at 2x in
    # benchmarks.consistency (honest: 95.4 %), so the 3-D norm, which covers them, stays
    h_acc_m = est.h_acc_axis_m
    v_acc_m = est.v_acc_m
    s_acc_m_s = est.s_acc_m_s

    fix_type = _fix_type(est)
    flags = GpsInputIgnoreFlags.NONE
    if fix_type < GPS_FIX_TYPE_3D:
        flags |= GpsInputIgnoreFlags.ALT | GpsInputIgnoreFlags.VEL_VERT
    # a GPS pass-through estimate (companion.daemon.PassThroughEstimate) from a receiver
    # that gave no vertical velocity: vd is a placeholder, not a measurement
    if not getattr(est, "vd_known", True):
        flags |= GpsInputIgnoreFlags.VEL_VERT
    if fix_type < GPS_FIX_TYPE_2D:
        flags |= GpsInputIgnoreFlags.VEL_HORIZ

    # HDOP: see the module docstring for the policy.
    if est.satellites == 0 and est.hdop is None:  # GPS lost: tell ArduPilot it is unknown
        hdop = DOP_UNKNOWN
    elif est.hdop is not None:
        hdop = _clamp_dop(_finite("hdop", est.hdop))
    elif est.h_acc_m > 0.0:  # the radial 1-sigma: the derivation's unchanged basis
        hdop = _clamp_dop(est.h_acc_m / HDOP_DERIVATION_UERE_M)
    else:
        hdop = DOP_UNKNOWN
        flags |= GpsInputIgnoreFlags.HDOP
    if est.satellites == 0 and est.vdop is None:
        vdop = DOP_UNKNOWN
    elif est.vdop is not None:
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

    # AP_GPS_MAV.cpp uses time_week/time_week_ms (jitter-corrected sample time) only when
    # fix_type >= 3 and time_week > 0, else the arrival time: unknown time is sent as 0/0.
    # Monotonicity between consecutive sends is enforced by the bridge (it holds state).
    time_usec = _time_usec(est)  # first: its error names the field (time_utc)
    if est.time_utc is not None:
        time_week, time_week_ms = utc_to_gps_week_ms(est.time_utc)
        if not 0 <= time_week <= UINT16_MAX:
            raise ValueError(f"GPS week out of range: {time_week}")
    else:
        time_week, time_week_ms = 0, 0

    return {
        "time_usec": time_usec,
        # AP_GPS_MAV.cpp drops, silently, a GPS_INPUT whose gps_id is not its zero-based slot.
        "gps_id": int(gps_id),
        "ignore_flags": int(flags),
        "time_week_ms": time_week_ms,
        "time_week": time_week,
        "fix_type": fix_type,
        "lat": deg_to_deg_e7(lat_deg),
        "lon": deg_to_deg_e7(lon_deg),
        "alt": alt_msl_m,
        # AP_GPS_MAV.cpp multiplies hdop/vdop by 100 into a uint16 (hence DOP_MAX).
        "hdop": float(hdop),
        "vdop": float(vdop),
        "vn": vn,
        "ve": ve,
        "vd": vd,
        "speed_accuracy": float(s_acc_m_s),
        "horiz_accuracy": float(h_acc_m),
        "vert_accuracy": float(v_acc_m),
        "satellites_visible": _satellites(est),
        # AP_GPS_MAV.cpp: yaw != 0 is a heading (used with EK3_SRC1_YAW = 2 or 3); 0 = none.
        "yaw": heading_rad_to_cdeg(est.yaw_rad) if est.heading_valid else CDEG_UNKNOWN,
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


def heartbeat_fields(
    system_status: int = MavState.ACTIVE,
    *,
    mav_type: int = MAV_TYPE_ONBOARD_CONTROLLER,
    autopilot: int = MAV_AUTOPILOT_INVALID,
) -> dict:
    """HEARTBEAT; by default that of an onboard controller that is not an autopilot.

    The standalone profile passes a vehicle ``mav_type`` and ``MAV_AUTOPILOT_GENERIC`` (and
    sends it from component 1) so that QGroundControl makes a vehicle of it.
    """
    return {
        "type": int(mav_type),
        "autopilot": int(autopilot),
        "base_mode": 0,
        "custom_mode": 0,
        "system_status": int(system_status),
        "mavlink_version": MAVLINK_VERSION_FIELD,
    }


# AUTOPILOT_VERSION.capabilities (MAV_PROTOCOL_CAPABILITY): what component 191 does
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 8
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST = 131072  # integer params as their float value
COMPANION_CAPABILITIES = (MAV_PROTOCOL_CAPABILITY_COMMAND_INT | MAV_PROTOCOL_CAPABILITY_MAVLINK2
                          | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
FIRMWARE_VERSION_TYPE_DEV = 0


def software_version_int(version: str) -> int:
    """"MAJOR.MINOR.PATCH" as AUTOPILOT_VERSION packs it: major << 24 | minor << 16 |
    patch << 8 | FIRMWARE_VERSION_TYPE (0 when the string is not of that form)."""
    parts = version.split("+")[0].split(".")[:3]
    try:
        nums = [int(p) for p in parts] + [0] * (3 - len(parts))
    except ValueError:
        return 0
    if any(not 0 <= n <= 255 for n in nums):
        return 0
    return nums[0] << 24 | nums[1] << 16 | nums[2] << 8 | FIRMWARE_VERSION_TYPE_DEV


def autopilot_version_fields(version: str = "") -> dict:
    """AUTOPILOT_VERSION of component 191 (on MAV_CMD_REQUEST_MESSAGE): its capabilities,
    above all C-cast parameter encoding (``mavlink_bridge.params``), and its version."""
    return {"capabilities": COMPANION_CAPABILITIES, "flight_sw_version": software_version_int(version),
            "middleware_sw_version": 0, "os_sw_version": 0, "board_version": 0,
            "flight_custom_version": [0] * 8, "middleware_custom_version": [0] * 8,
            "os_custom_version": [0] * 8, "vendor_id": 0, "product_id": 0, "uid": 0,
            "uid2": [0] * 18}


def statustext_fields(text: str, severity: int = MavSeverity.WARNING) -> dict:
    """STATUSTEXT fields; ``text`` is made ASCII and cut to the 50-character field.

    ``text`` stays a ``str`` here (JSON-recordable); the link encodes it to bytes.
    """
    ascii_text = text.encode("ascii", "replace").decode("ascii")[:STATUSTEXT_MAX_CHARS]
    return {"severity": int(severity), "text": ascii_text, "id": 0, "chunk_seq": 0}


def statustext_chunks(text: str, severity: int, text_id: int) -> list[dict]:
    """A text longer than one STATUSTEXT as MAVLink 2's chunks (common.xml STATUSTEXT
    ``id``: "may be used to reassemble a logical long-statustext message from a sequence
    of chunks. A value of zero indicates this is the only chunk"; ``chunk_seq`` from 0; "any
    null character in the text field is taken to mean this was the last chunk"): a text
    that fits is one chunk with id 0; a longer one is cut in 50-character chunks with
    ``text_id`` (1..65535), at most ``STATUSTEXT_MAX_CHUNKS`` (what is beyond is dropped),
    and when the last chunk is exactly full an empty one follows, so the end is always
    marked (MAVProxy's reassembly waits for a chunk shorter than 50). Ground stations that
    do not reassemble show the chunks as lines."""
    ascii_text = text.encode("ascii", "replace").decode("ascii")
    if len(ascii_text) <= STATUSTEXT_MAX_CHARS:
        return [statustext_fields(ascii_text, severity)]
    if not 1 <= text_id <= 65535:
        raise ValueError(f"text_id must be 1..65535, got {text_id}")
    ascii_text = ascii_text[:STATUSTEXT_MAX_CHARS * STATUSTEXT_MAX_CHUNKS]
    parts = [ascii_text[i:i + STATUSTEXT_MAX_CHARS]
             for i in range(0, len(ascii_text), STATUSTEXT_MAX_CHARS)]
    if len(parts[-1]) == STATUSTEXT_MAX_CHARS:
        parts.append("")
    return [{"severity": int(severity), "text": part, "id": int(text_id), "chunk_seq": k}
            for k, part in enumerate(parts)]


# --- shared helpers of the integer-unit messages ----------------------------------------
def _clamp_int(x: float, lo: int, hi: int) -> int:
    return min(max(round_half_away(x), lo), hi)


def _u16_or_unknown(value: float | None, scale: float) -> int:
    """``value * scale`` as a uint16 that is never the UINT16_MAX "unknown" by accident."""
    if value is None or not value > 0.0:
        return UINT16_MAX
    return _clamp_int(value * scale, 0, UINT16_MAX_VALID)


def _cm_s_int16(v_m_s: float) -> int:
    """A velocity component in m/s -> int16 cm/s (clamped symmetric)."""
    return _clamp_int(v_m_s * CM_PER_M, -INT16_MAX, INT16_MAX)


def _ground_speed_cm_s(vn: float, ve: float, fix_type: int) -> int:
    """Ground speed as uint16 cm/s, UINT16_MAX (unknown) without a 2D fix."""
    if fix_type < GPS_FIX_TYPE_2D:
        return UINT16_MAX
    return _clamp_int(ground_speed_m_s(vn, ve) * CM_PER_M, 0, UINT16_MAX_VALID)


def _checked_position(est: NavEstimate) -> tuple[float, float, float, tuple[float, float, float]]:
    """Validate what every position message reads; -> (lat, lon wrapped, alt, vel NED)."""
    lat = _finite("lat_deg", est.lat_deg)
    lon = _finite("lon_deg", est.lon_deg)
    alt = _finite("alt_msl_m", est.alt_msl_m)
    vel = _finite_seq("vel_ned_m_s", est.vel_ned_m_s)
    _finite_seq("pos_std_ned_m", est.pos_std_ned_m)
    _finite_seq("vel_std_ned_m_s", est.vel_std_ned_m_s)
    if est.heading_valid:
        _finite("yaw_rad", est.yaw_rad)
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"latitude out of range: {lat}")
    return lat, wrap_lon_deg(lon), alt, vel


def _fix_type(est: NavEstimate) -> int:
    # The estimate's own fix_type, lowered by the navigator in dead reckoning: never raised.
    return min(max(int(est.fix_type), 0), GPS_FIX_TYPE_MAX)


def _satellites(est: NavEstimate) -> int:
    if est.satellites is None:
        return SATELLITES_UNKNOWN
    return min(max(int(est.satellites), 0), SATELLITES_MAX_KNOWN)


def ground_speed_m_s(vn: float, ve: float) -> float:
    return math.hypot(vn, ve)


def course_cdeg(vn: float, ve: float, fix_type: int) -> int:
    """Course over ground in cdeg 0..35999, UINT16_MAX when unknown (slow or no 2D fix)."""
    if fix_type < GPS_FIX_TYPE_2D or ground_speed_m_s(vn, ve) < COG_MIN_SPEED_M_S:
        return UINT16_MAX
    return _deg_to_cdeg_0_35999(math.degrees(math.atan2(ve, vn)))


def heading_cdeg_0_35999(est: NavEstimate) -> int:
    """GLOBAL_POSITION_INT.hdg: 0..35999 cdeg, UINT16_MAX when the heading is not valid."""
    if not est.heading_valid:
        return UINT16_MAX
    return _deg_to_cdeg_0_35999(math.degrees(est.yaw_rad))


def _time_usec(est: NavEstimate) -> int:
    return utc_to_unix_us(est.time_utc) if est.time_utc is not None else 0


# --- PX4 ----------------------------------------------------------------------------------
def hil_gps_fields(est: NavEstimate, gps_id: int = 0) -> dict:
    """HIL_GPS fields for PX4 (MAV_USEHILGPS=1); raises ``ValueError`` on NaN/Inf.

    Follows PX4 ``src/modules/mavlink/mavlink_receiver.cpp`` ``handle_message_hil_gps``:
    it reads ``eph``/``epv`` as centimetres of accuracy (``gps.eph = hil_gps.eph * 1e-2f;
    // cm -> m``), *not* as the HDOP*100 that common.xml documents, so they carry the
    filter's 1-sigma in cm (UINT16_MAX when unknown): ``eph`` the per-axis horizontal one
    (``NavEstimate.h_acc_axis_m``: EKF2 uses eph as the variance of each of north and
    east), ``epv`` the vertical; ``vel`` cm/s ground
    speed, ``vn/ve/vd`` cm/s, ``cog`` cdeg 0..35999 (UINT16_MAX unknown, which PX4 maps to
    NaN), ``alt`` mm MSL, ``satellites_visible`` (PX4: ``satellites_used``). PX4 takes the
    message only from the autopilot's own system id: the endpoint's source_system must be
    the autopilot's (``MavlinkBridge(system_id="auto")`` learns it).
    """
    if not 0 <= gps_id <= 255:
        raise ValueError(f"gps_id must be 0..255, got {gps_id}")
    lat, lon, alt, (vn, ve, vd) = _checked_position(est)
    fix_type = _fix_type(est)
    v_acc = est.v_acc_m if fix_type >= GPS_FIX_TYPE_3D else None
    return {
        "time_usec": _time_usec(est),
        "fix_type": fix_type,
        "lat": deg_to_deg_e7(lat),
        "lon": deg_to_deg_e7(lon),
        "alt": round_half_away(alt * MM_PER_M),
        "eph": _u16_or_unknown(est.h_acc_axis_m, CM_PER_M),
        "epv": _u16_or_unknown(v_acc, CM_PER_M),
        "vel": _ground_speed_cm_s(vn, ve, fix_type),
        "vn": _cm_s_int16(vn),
        "ve": _cm_s_int16(ve),
        "vd": _cm_s_int16(vd),
        "cog": course_cdeg(vn, ve, fix_type),
        "satellites_visible": _satellites(est),
        "id": int(gps_id),
        "yaw": heading_rad_to_cdeg(est.yaw_rad) if est.heading_valid else CDEG_UNKNOWN,
    }


def global_position_sensor_fields(
    est: NavEstimate, sensor_id: int = 0, processing_time_us: int = 0
) -> dict:
    """GLOBAL_POSITION_SENSOR (id 296, in pymavlink's common.xml; newer PX4 fuses it).

    ``source`` ESTIMATOR (a fused GPS/INS solution), ``flags`` UNHEALTHY when the estimate
    cannot vouch for a 3D fix (dead reckoning). ``alt_ellipsoid`` NaN (the estimate carries
    MSL only; PX4's aux global position source does not use altitude at all,
    aux_global_position.cpp), ``eph`` the per-axis horizontal 1-sigma m
    (``h_acc_axis_m``: EKF2's ``pos_var = sq(max(eph, EKF2_AGP_NOISE))`` on each axis),
    ``epv`` vertical 1-sigma m (NaN unknown). ``processing_time`` is the age of the
    estimate at transmission (the bridge passes it); ``time_usec`` the estimate's UTC plus it.
    """
    if not 0 <= sensor_id <= 255:
        raise ValueError(f"sensor_id must be 0..255, got {sensor_id}")
    lat, lon, alt, _ = _checked_position(est)
    fix_type = _fix_type(est)
    processing_time_us = min(max(int(processing_time_us), 0), UINT32_MAX)
    t_us = _time_usec(est)
    h_acc = est.h_acc_axis_m
    v_acc = est.v_acc_m
    return {
        "target_system": 0,
        "target_component": 0,
        "id": int(sensor_id),
        "time_usec": t_us + processing_time_us if t_us else 0,
        "processing_time": processing_time_us,
        "source": GLOBAL_POSITION_SRC_ESTIMATOR,
        "flags": GLOBAL_POSITION_UNHEALTHY if fix_type < GPS_FIX_TYPE_3D else 0,
        "lat": deg_to_deg_e7(lat) if fix_type >= GPS_FIX_TYPE_2D else INT32_MAX,
        "lon": deg_to_deg_e7(lon) if fix_type >= GPS_FIX_TYPE_2D else INT32_MAX,
        "alt_ellipsoid": math.nan,
        "alt": alt if fix_type >= GPS_FIX_TYPE_3D else math.nan,
        "eph": h_acc if h_acc > 0.0 else math.nan,
        "epv": v_acc if v_acc > 0.0 and fix_type >= GPS_FIX_TYPE_3D else math.nan,
    }


# --- standalone (no autopilot: the unit itself is the vehicle) ----------------------------
def global_position_int_fields(
    est: NavEstimate, time_boot_ms: int, home_alt_msl_m: float | None
) -> dict:
    """GLOBAL_POSITION_INT: degE7, alt mm MSL, relative_alt mm above ``home_alt_msl_m``
    (the first 3D fix; 0 before it), vx/vy/vz cm/s NED, hdg cdeg 0..35999 or UINT16_MAX."""
    lat, lon, alt, (vn, ve, vd) = _checked_position(est)
    rel = 0 if home_alt_msl_m is None else round_half_away((alt - home_alt_msl_m) * MM_PER_M)
    return {
        "time_boot_ms": int(time_boot_ms) % UINT32_MOD,
        "lat": deg_to_deg_e7(lat),
        "lon": deg_to_deg_e7(lon),
        "alt": round_half_away(alt * MM_PER_M),
        "relative_alt": rel,
        "vx": _cm_s_int16(vn),
        "vy": _cm_s_int16(ve),
        "vz": _cm_s_int16(vd),
        "hdg": heading_cdeg_0_35999(est),
    }


def gps_raw_int_fields(est: NavEstimate) -> dict:
    """GPS_RAW_INT, following common.xml's field documentation:

    ``eph``/``epv`` are HDOP/VDOP * 100 (UINT16_MAX unknown: the receiver's DOP, never
    derived), ``vel`` cm/s ground speed, ``cog`` cdeg 0..35999 (UINT16_MAX unknown),
    ``satellites_visible`` (255 unknown); MAVLink 2 extensions ``h_acc``/``v_acc`` mm,
    ``vel_acc`` mm/s (0 when unknown), ``hdg_acc`` 0 (not estimated), ``yaw`` cdeg 1..36000
    (UINT16_MAX: "configured to provide yaw and currently unable"), ``alt_ellipsoid`` 0 (the
    estimate carries MSL only; the field has no "unknown" value).
    """
    lat, lon, alt, (vn, ve, _vd) = _checked_position(est)
    fix_type = _fix_type(est)
    hdop = _finite("hdop", est.hdop) if est.hdop is not None else None
    vdop = _finite("vdop", est.vdop) if est.vdop is not None else None
    return {
        "time_usec": _time_usec(est),
        "fix_type": fix_type,
        "lat": deg_to_deg_e7(lat),
        "lon": deg_to_deg_e7(lon),
        "alt": round_half_away(alt * MM_PER_M),
        "eph": _u16_or_unknown(hdop, 100),
        "epv": _u16_or_unknown(vdop, 100),
        "vel": _ground_speed_cm_s(vn, ve, fix_type),
        "cog": course_cdeg(vn, ve, fix_type),
        "satellites_visible": _satellites(est),
        "alt_ellipsoid": 0,
        "h_acc": _clamp_int(max(est.h_acc_m, 0.0) * MM_PER_M, 0, UINT32_MAX),
        "v_acc": _clamp_int(max(est.v_acc_m, 0.0) * MM_PER_M, 0, UINT32_MAX),
        "vel_acc": _clamp_int(max(est.s_acc_m_s, 0.0) * MM_PER_M, 0, UINT32_MAX),
        "hdg_acc": 0,
        "yaw": heading_rad_to_cdeg(est.yaw_rad) if est.heading_valid else UINT16_MAX,
    }


def sensor_health_bits(*, imu_ok: bool, gps_ok: bool, mag_ok: bool) -> int:
    """MAV_SYS_STATUS_SENSOR health bits of the health monitor's view: gyro and accel
    while the IMU delivers, mag while it delivers and the navigator trusts it (not
    disturbed, not disagreeing with the GPS heading), GPS while position fixes arrive."""
    bits = 0
    if imu_ok:
        bits |= SENSOR_3D_GYRO | SENSOR_3D_ACCEL
        if mag_ok:
            bits |= SENSOR_3D_MAG
    if gps_ok:
        bits |= SENSOR_GPS
    return bits


def sys_status_fields(
    est: NavEstimate | None,
    *,
    sensors_present: int = SENSORS_GPS_INS,
    load_permille: int = 0,
    errors_comm: int = 0,
    sensors_health: int | None = None,
) -> dict:
    """SYS_STATUS: sensor bits, battery unknown per common.xml.

    ``sensors_health`` (``sensor_health_bits``: the daemon's health monitor and the
    navigator's magnetometer flags) is sent as the health bits when given. Without it they
    come from the estimate's flags: gyro and accel healthy when the attitude is valid, mag
    when the heading is, GPS when the estimate has a 3D fix and is not dead reckoning; no
    estimate: none healthy. Present and enabled are ``sensors_present``.
    ``voltage_battery`` UINT16_MAX, ``current_battery`` -1, ``battery_remaining`` -1.
    """
    health = 0
    if sensors_health is not None:
        health = int(sensors_health)
    elif est is not None:
        if est.attitude_valid:
            health |= SENSOR_3D_GYRO | SENSOR_3D_ACCEL
        if est.heading_valid:
            health |= SENSOR_3D_MAG
        if int(est.fix_type) >= GPS_FIX_TYPE_3D and not est.dead_reckoning:
            health |= SENSOR_GPS
    present = int(sensors_present) & UINT32_MAX
    return {
        "onboard_control_sensors_present": present,
        "onboard_control_sensors_enabled": present,
        "onboard_control_sensors_health": health & present,
        "load": min(max(int(load_permille), 0), 1000),
        "voltage_battery": UINT16_MAX,
        "current_battery": -1,
        "battery_remaining": -1,
        "drop_rate_comm": 0,
        "errors_comm": min(max(int(errors_comm), 0), UINT16_MAX),
        "errors_count1": 0,
        "errors_count2": 0,
        "errors_count3": 0,
        "errors_count4": 0,
    }
