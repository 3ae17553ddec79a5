"""MCAP log of everything that goes in and out: raw samples, the estimate, MAVLink sent.

Channels use JSON messages described by JSON Schemas (units in the descriptions), so the
file opens in Foxglove and in any MCAP reader without custom decoders.

* Times: callers give monotonic instants (``t_mono_ns`` of the sample, the host receive
  time); the file's log_time and publish_time are UTC nanoseconds since the Unix epoch (the
  Foxglove and ROS convention), made as ``mono + clock_offset_ns``. The offset is fixed
  when a file is opened (``clock_anchor=(wall_ns, mono_ns)``, recorded as metadata
  ``companion.clock`` with ``event = "anchor"``) and stays fixed for the whole file, so log
  time is as monotonic as the monotonic clock even if the wall clock steps; a step seen
  meanwhile is recorded as a ``companion.clock`` entry with ``event = "step"`` and is
  applied from the next file on (rotation, SIGHUP). Every payload keeps its monotonic
  ``t_mono_ns``; ``t_mono = log_time - offset_ns`` of the file's anchor. Without an anchor
  the offset is 0 (log time = monotonic, as logs before this change).
* JSON is deterministic (fields in declaration order, compact separators); non-finite
  floats are written as ``null`` (NaN is not JSON), datetimes as ISO 8601 strings.
* The file is written as ``NAME.mcap.tmp`` and renamed to ``NAME.mcap`` by ``close()``.
* A write error (disk full, EFBIG, EIO, unwritable dir) never raises out of ``write_*``
  nor the constructor: the recorder is marked ``failed`` with ``failure_reason``, stops
  writing, closes the file (keeping the whole chunks already on disk, readable with
  ``mcap.stream_reader.StreamReader``) and ``close()`` still renames it to ``NAME.mcap``
  and reports ``complete: False``. The message whose write failed may still be in the
  file (its chunk was written, the index after it was not).
* Crash loss: a chunk is ended (and flushed to the OS) as soon as it spans
  ``flush_interval_s`` (default 1 s) of log time, or reaches ``chunk_size`` uncompressed
  bytes, so a SIGKILL or power cut loses at most the last ~1 s (plus what the OS had not
  written back: no fsync). A demo run at 100 Hz IMU records ~55 kB/s of uncompressed JSON
  (~16 kB/s zstd): a 256 KiB chunk alone would hold ~5 s, hence the time bound.
* Foxglove: ``write_gps`` also writes ``/gps/location`` and ``write_state`` writes
  ``/nav/location`` (``foxglove.LocationFix``: the Map panel draws both tracks) and
  ``/nav/pose`` (``foxglove.PoseInFrame`` in frame ``local_enu``: x east, y north, z up,
  metres about the first state's position, recorded as metadata ``companion.pose_origin``;
  orientation body FLU -> ENU, converted from the estimate's FRD -> NED quaternion).
  ``foxglove=False`` leaves them out.
* Rotation: :class:`RotatingRecorder` starts ``PREFIX-0001.mcap``, ``PREFIX-0002.mcap``...
  when a file reaches ``max_bytes`` on disk or spans ``max_duration_s`` of log time, or on
  ``reopen()`` (SIGHUP); the metadata is written again at the start of every file, and
  each file gets its own clock anchor (``RotatingRecorder(clock=)``).
* Nothing in the file depends on the wall clock except through the anchor the caller
  gives: the same calls with the same anchor give the same bytes.
* ``io_hook``: called (no arguments) before every write to the file, from the writing
  thread: the ``disk_stall`` fault makes it block (``companion.sink``).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import threading
from collections import Counter
from datetime import datetime
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from companion.logtools import iter_messages_robust

TOPIC_IMU = "/imu/raw"
TOPIC_MAG = "/mag/raw"
TOPIC_GPS = "/gps/fix"
TOPIC_NAV = "/nav/state"
TOPIC_MAVLINK = "/mavlink/out"
TOPIC_TRUTH = "/sim/truth"
TOPIC_LOG = "/log"
TOPIC_PARAMS = "/params"  # a live parameter the navigator runs with from here (replay applies it)
TOPIC_NAV_HEALTH = "/nav/health"
TOPIC_NAV_NONE = "/nav/none"  # estimate() computed and None (so replay calls it too)
TOPIC_GPS_LOCATION = "/gps/location"  # foxglove.LocationFix of each fix with a position
TOPIC_NAV_LOCATION = "/nav/location"  # foxglove.LocationFix of each estimate
TOPIC_NAV_POSE = "/nav/pose"  # foxglove.PoseInFrame of each estimate
POSE_FRAME_ID = "local_enu"
POSE_ORIGIN_METADATA = "companion.pose_origin"
CLOCK_METADATA = "companion.clock"  # the UTC <-> monotonic mapping (anchor, steps)

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
MCAP_PROFILE = ""  # no ROS profile: plain JSON channels
MCAP_LIBRARY = "gps-ins-companion"  # the header's library field: no version, no time
TMP_SUFFIX = ".tmp"
DEFAULT_CHUNK_SIZE = 256 * 1024  # uncompressed bytes: an upper bound (~4.8 s of a demo)
ROTATION_CHECK_WRITES = 32  # RotatingRecorder checks its limits every this many writes
DEFAULT_FLUSH_INTERVAL_S = 1.0  # the chunk is ended after this much log time: crash loss
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
    None: CompressionType.NONE,
}


# --- JSON Schemas --------------------------------------------------------------------------
def _num(desc: str) -> dict:
    return {"type": ["number", "null"], "description": desc + " (null if not finite)"}


def _int(desc: str) -> dict:
    return {"type": "integer", "description": desc}


def _nint(desc: str) -> dict:
    return {"type": ["integer", "null"], "description": desc + " (null if unknown)"}


def _vec(n: int, desc: str, nullable: bool = False) -> dict:
    return {
        "type": ["array", "null"] if nullable else "array",
        "items": {"type": ["number", "null"]},
        "minItems": n,
        "maxItems": n,
        "description": desc,
    }


def _object(title: str, desc: str, props: dict, required: list[str] | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": desc,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else required,
    }


_T_MONO = _int("sample instant, host monotonic clock [ns]")

SCHEMAS: dict[str, tuple[str, dict]] = {
    TOPIC_IMU: (
        "companion.ImuSample",
        _object(
            "ImuSample",
            "MPU-9150 accelerometer + gyro + temperature, sensor (chip) axes",
            {
                "t_mono_ns": _T_MONO,
                "accel_m_s2": _vec(3, "specific force x, y, z [m/s^2]"),
                "gyro_rad_s": _vec(3, "angular rate x, y, z [rad/s]"),
                "temp_c": _num("die temperature [degC]"),
                "flags": _int("ImuFlags bits: 1 accel sat, 2 gyro sat, 4 stuck axis, "
                              "8 timestamp resync, 16 mag overflow, 32 mag data error"),
                "seq": _int("driver sample counter (gaps reveal drops)"),
            },
        ),
    ),
    TOPIC_MAG: (
        "companion.MagSample",
        _object(
            "MagSample",
            "AK8975 field, ASA-adjusted, remapped onto the accel/gyro axes",
            {
                "t_mono_ns": _T_MONO,
                "mag_ut": _vec(3, "magnetic field x, y, z [uT]"),
                "flags": _int("ImuFlags bits (16 overflow, 32 data error)"),
            },
        ),
    ),
    TOPIC_GPS: (
        "companion.GpsFix",
        _object(
            "GpsFix",
            "one GNSS navigation solution; null = the receiver did not say",
            {
                "t_mono_ns": _int("arrival of the epoch's data, host monotonic clock [ns]"),
                "time_utc": {"type": ["string", "null"], "format": "date-time",
                             "description": "receiver measurement time, ISO 8601 UTC"},
                "fix_type": _int("MAVLink GPS_FIX_TYPE (0 no GPS, 1 no fix, 2 2D, 3 3D, "
                                 "4 DGPS, 5 RTK float, 6 RTK fixed, 7 static, 8 PPP)"),
                "lat_deg": _num("WGS-84 latitude [deg]"),
                "lon_deg": _num("WGS-84 longitude [deg]"),
                "alt_msl_m": _num("altitude above mean sea level [m]"),
                "geoid_sep_m": _num("geoid height above the WGS-84 ellipsoid [m]"),
                "vel_ned_m_s": _vec(3, "velocity north, east, down [m/s]; down null if "
                                    "unknown", nullable=True),
                "speed_m_s": _num("ground speed [m/s]"),
                "course_deg": _num("course over ground, true, [0, 360) [deg]"),
                "satellites": _nint("satellites used"),
                "hdop": _num("horizontal dilution of precision [unitless]"),
                "vdop": _num("vertical dilution of precision [unitless]"),
                "h_acc_m": _num("1-sigma horizontal accuracy [m]"),
                "v_acc_m": _num("1-sigma vertical accuracy [m]"),
                "s_acc_m_s": _num("1-sigma speed accuracy [m/s]"),
                "source": {"type": "string", "description": "e.g. nmea:GN, ubx:NAV-PVT"},
            },
        ),
    ),
    TOPIC_NAV: (
        "companion.NavEstimate",
        _object(
            "NavEstimate",
            "fused navigation state; attitude body FRD -> NED; accuracies 1-sigma",
            {
                "t_mono_ns": _T_MONO,
                "lat_deg": _num("WGS-84 latitude [deg]"),
                "lon_deg": _num("WGS-84 longitude [deg]"),
                "alt_msl_m": _num("altitude above mean sea level [m]"),
                "vel_ned_m_s": _vec(3, "velocity north, east, down [m/s]"),
                "quat_wxyz": _vec(4, "attitude quaternion body FRD -> NED, Hamilton, w first"),
                "roll_rad": _num("roll [rad]"),
                "pitch_rad": _num("pitch [rad]"),
                "yaw_rad": _num("true heading (-pi, pi], 0 north, clockwise [rad]"),
                "rate_body_rad_s": _vec(3, "bias-corrected angular rate, body FRD [rad/s]"),
                "pos_std_ned_m": _vec(3, "position 1-sigma north, east, down [m]"),
                "vel_std_ned_m_s": _vec(3, "velocity 1-sigma north, east, down [m/s]"),
                "fix_type": _int("MAVLink GPS_FIX_TYPE the estimate vouches for"),
                "satellites": _nint("satellites of the last fix"),
                "hdop": _num("HDOP of the last fix [unitless]"),
                "vdop": _num("VDOP of the last fix [unitless]"),
                "time_utc": {"type": ["string", "null"], "format": "date-time",
                             "description": "UTC of this estimate, ISO 8601"},
                "heading_valid": {"type": "boolean", "description": "yaw is usable"},
                "attitude_valid": {"type": "boolean", "description": "roll/pitch usable"},
                "dead_reckoning": {"type": "boolean",
                                   "description": "no GPS fix fused recently"},
                "profile": {"type": "string", "description": "fusion profile"},
                "yaw_std_rad": _num("yaw 1-sigma [rad] (null: not estimated)"),
                "h_acc_m": _num("derived horizontal 1-sigma [m]"),
                "v_acc_m": _num("derived vertical 1-sigma [m]"),
                "s_acc_m_s": _num("derived 3-D speed 1-sigma [m/s]"),
            },
        ),
    ),
    TOPIC_NAV_NONE: (
        "companion.NavNone",
        _object(
            "NavNone",
            "the navigator's estimate() was computed and gave no estimate (calibrating, "
            "no position yet, or a filter reset); recorded so that a replay calls "
            "estimate() at the same points",
            {
                "phase": {"type": "string", "description": "navigator phase after the call"},
            },
        ),
    ),
    TOPIC_MAVLINK: (
        "companion.MavlinkOut",
        _object(
            "MavlinkOut",
            "a MAVLink message as sent, with field values in MAVLink units",
            {
                "name": {"type": "string", "description": "message name, e.g. GPS_INPUT"},
                "fields": {"type": "object", "description": "field values keyed by the "
                           "MAVLink field names (GPS_INPUT lat/lon degE7, alt m, yaw cdeg; "
                           "ATTITUDE rad, rad/s)"},
                "endpoints": _nint("endpoints the message reached"),
            },
            required=["name", "fields"],
        ),
    ),
    TOPIC_TRUTH: (
        "companion.SimTruth",
        _object(
            "SimTruth",
            "ground truth of the simulated vehicle (demo only)",
            {
                "t_mono_ns": _T_MONO,
                "time_boot_ms": _int("time since daemon start [ms]"),
                "gps_week": _int("GPS week"),
                "gps_week_ms": _int("GPS time of week [ms]"),
                "lat_deg": _num("WGS-84 latitude [deg]"),
                "lon_deg": _num("WGS-84 longitude [deg]"),
                "alt_msl_m": _num("altitude MSL [m]"),
                "roll_rad": _num("roll [rad]"),
                "pitch_rad": _num("pitch [rad]"),
                "yaw_rad": _num("true heading [rad]"),
                "vel_ned_m_s": _vec(3, "velocity north, east, down [m/s]"),
            },
        ),
    ),
    TOPIC_LOG: (
        "companion.Log",
        _object(
            "Log",
            "a daemon log line",
            {
                "level": {"type": "string", "description": "e.g. INFO, WARNING, ERROR"},
                "text": {"type": "string", "description": "message"},
            },
        ),
    ),
    TOPIC_PARAMS: (
        "companion.ParamSet",
        _object(
            "ParamSet",
            "a parameter set from a ground station that changes the navigator from this "
            "point of the log on (companion replay applies it here)",
            {
                "key": {"type": "string", "description": "configuration key, e.g. fusion.declination_deg"},
                "value": {"description": "the value, in the configuration's units"},
            },
            ["key", "value"],
        ),
    ),
    TOPIC_NAV_HEALTH: (
        "companion.NavHealth",
        _object(
            "NavHealth",
            "filter health as data, once a second: the navigator's status counters "
            "(phase, samples, rejections, resets), its flags (robust: at_rest, "
            "accel_rejected, mag_disturbed, gps_gated, NIS values) and the daemon's "
            "per-source health",
            {
                "status": {"type": "object", "description": "fusion.navigator.NavStatus fields"},
                "flags": {"type": ["object", "null"], "description": "RobustHealth fields, null for paper"},
                "sources": {"type": "object", "description": "imu_ok, gps_ok, mag_disturbed, logging_ok, "
                            "log_dropped (records the log's queue dropped: disk too slow), "
                            "live_dropped (the live view's, with it on), "
                            "mavlink_ok, mavlink_down (endpoint name -> why it is down)"},
            },
        ),
    ),
}


# Foxglove well-known schemas (field names and meaning as in the official JSON Schemas of
# github.com/foxglove/foxglove-sdk, schemas/jsonschema/LocationFix.json and
# PoseInFrame.json; only the required fields are written).
_FOX_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "description": "Timestamp of the message: UTC of the sample (its host monotonic "
                   "t_mono_ns + the file's clock offset, metadata companion.clock)",
}
_FOX_VEC3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {k: {"type": "number", "description": f"{k} coordinate length"}
                   for k in ("x", "y", "z")},
    "required": ["x", "y", "z"],
}
_FOX_QUAT = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {k: {"type": "number", "description": f"{k} value"}
                   for k in ("x", "y", "z", "w")},
    "required": ["x", "y", "z", "w"],
}
LOCATION_FIX_SCHEMA = {
    "title": "foxglove.LocationFix",
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": _FOX_TIME,
        "frame_id": {"type": "string", "description": "Frame for the sensor. Latitude and "
                     "longitude readings are at the origin of the frame."},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters (MSL here; 0 "
                     "when the fix gave none)"},
        "position_covariance": {
            "type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9,
            "description": "Position covariance (m^2) defined relative to a tangential "
                           "plane through the reported position. The components are East, "
                           "North, and Up (ENU), in row-major order.",
        },
        "position_covariance_type": {
            "title": "foxglove.PositionCovarianceType",
            "description": "0 UNKNOWN, 1 APPROXIMATED, 2 DIAGONAL_KNOWN, 3 KNOWN",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "APPROXIMATED", "const": 1},
                {"title": "DIAGONAL_KNOWN", "const": 2},
                {"title": "KNOWN", "const": 3},
            ],
        },
    },
    "required": ["timestamp", "frame_id", "latitude", "longitude", "altitude",
                 "position_covariance", "position_covariance_type"],
}
POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _FOX_TIME,
        "frame_id": {"type": "string", "description": "Frame of reference for pose position "
                     "and orientation (local_enu: x east, y north, z up, metres about the "
                     "first estimate, see metadata companion.pose_origin)"},
        "pose": {
            "title": "foxglove.Pose",
            "description": "Pose in 3D space (orientation: body FLU -> ENU)",
            "type": "object",
            "properties": {"position": _FOX_VEC3, "orientation": _FOX_QUAT},
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}
SCHEMAS[TOPIC_GPS_LOCATION] = ("foxglove.LocationFix", LOCATION_FIX_SCHEMA)
SCHEMAS[TOPIC_NAV_LOCATION] = ("foxglove.LocationFix", LOCATION_FIX_SCHEMA)
SCHEMAS[TOPIC_NAV_POSE] = ("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA)

COV_UNKNOWN, COV_APPROXIMATED, COV_DIAGONAL_KNOWN, COV_KNOWN = 0, 1, 2, 3

# q(body FLU -> ENU) = Q_NED_TO_ENU (x) q(body FRD -> NED) (x) Q_FLU_TO_FRD
_R2 = math.sqrt(0.5)
Q_NED_TO_ENU = (0.0, _R2, _R2, 0.0)  # 180 deg about (1, 1, 0)/sqrt2: x<->y, z -> -z
Q_FLU_TO_FRD = (0.0, 1.0, 0.0, 0.0)  # 180 deg about x: y -> -y, z -> -z


def _qmul(p, q) -> tuple[float, float, float, float]:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)


def quat_frd_ned_to_flu_enu(q_wxyz) -> tuple[float, float, float, float]:
    """Attitude quaternion body FRD -> NED (w first) as body FLU -> ENU (w first)."""
    w, x, y, z = _qmul(_qmul(Q_NED_TO_ENU, tuple(float(v) for v in q_wxyz)), Q_FLU_TO_FRD)
    if w < 0:  # one of the two signs, deterministically
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


def _fox_time(t_ns: int) -> dict:
    t = max(0, int(t_ns))
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def gps_location_fix(fix, clock_offset_ns: int = 0) -> dict | None:
    """``foxglove.LocationFix`` of a fix with a finite position, else None. Covariance:
    diag(h^2, h^2, v^2) from ``h_acc_m``/``v_acc_m`` (DIAGONAL_KNOWN; vertical (2 h)^2 and
    APPROXIMATED when only ``h_acc_m`` is known), all zero and UNKNOWN without ``h_acc_m``."""
    if not getattr(fix, "has_position", False):
        return None
    lat, lon, alt = fix.lat_deg, fix.lon_deg, fix.alt_msl_m
    if not (_finite(lat) and _finite(lon)):
        return None
    h, v = fix.h_acc_m, fix.v_acc_m
    if _finite(h):
        kind = COV_DIAGONAL_KNOWN if _finite(v) else COV_APPROXIMATED
        vv = v * v if _finite(v) else 4.0 * h * h
        cov = [h * h, 0.0, 0.0, 0.0, h * h, 0.0, 0.0, 0.0, vv]
    else:
        kind, cov = COV_UNKNOWN, [0.0] * 9
    return {"timestamp": _fox_time(fix.t_mono_ns + clock_offset_ns), "frame_id": "gps",
            "latitude": lat,
            "longitude": lon, "altitude": alt if _finite(alt) else 0.0,
            "position_covariance": cov, "position_covariance_type": kind}


def nav_location_fix(est, clock_offset_ns: int = 0) -> dict | None:
    """``foxglove.LocationFix`` of an estimate: covariance diag(e^2, n^2, d^2) of
    ``pos_std_ned_m`` (DIAGONAL_KNOWN)."""
    if not (_finite(est.lat_deg) and _finite(est.lon_deg)):
        return None
    n, e, d = (float(x) for x in est.pos_std_ned_m)
    if all(math.isfinite(x) for x in (n, e, d)):
        kind, cov = COV_DIAGONAL_KNOWN, [e * e, 0.0, 0.0, 0.0, n * n, 0.0, 0.0, 0.0, d * d]
    else:
        kind, cov = COV_UNKNOWN, [0.0] * 9
    alt = est.alt_msl_m
    return {"timestamp": _fox_time(est.t_mono_ns + clock_offset_ns), "frame_id": "nav",
            "latitude": est.lat_deg,
            "longitude": est.lon_deg, "altitude": alt if _finite(alt) else 0.0,
            "position_covariance": cov, "position_covariance_type": kind}


def nav_pose(est, origin: tuple[float, float, float], clock_offset_ns: int = 0) -> dict | None:
    """``foxglove.PoseInFrame`` in ``local_enu`` about ``origin`` (lat, lon, alt MSL)."""
    from fusion.geodesy import geodetic_to_ned

    vals = (est.lat_deg, est.lon_deg, est.alt_msl_m, *est.quat_wxyz)
    if not all(_finite(float(v)) for v in vals):
        return None
    n, e, d = geodetic_to_ned(est.lat_deg, est.lon_deg, est.alt_msl_m, *origin)
    w, x, y, z = quat_frd_ned_to_flu_enu(est.quat_wxyz)
    return {"timestamp": _fox_time(est.t_mono_ns + clock_offset_ns), "frame_id": POSE_FRAME_ID,
            "pose": {"position": {"x": e, "y": n, "z": -d},
                     "orientation": {"x": x, "y": y, "z": z, "w": w}}}


# --- JSON encoding --------------------------------------------------------------------------
def to_jsonable(value: Any) -> Any:
    """Plain JSON types only; non-finite floats -> None. Never raises."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return value.decode("utf-8", "replace")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return to_jsonable(value.tolist())
    try:
        f = float(value)
    except (TypeError, ValueError):
        return str(value)
    return f if math.isfinite(f) else None


def encode_json(obj: Any) -> bytes:
    return json.dumps(
        to_jsonable(obj), separators=(",", ":"), allow_nan=False, ensure_ascii=False
    ).encode("utf-8")


def _fields_of(sample: Any) -> dict:
    return {f.name: getattr(sample, f.name) for f in dataclasses.fields(sample)}


# Dedicated encoders for the per-sample hot path (``write_imu`` / ``write_mag``: 1 kHz).
# They produce exactly the bytes of ``encode_json(_fields_of(sample))`` (the generic path,
# which the replay's re-encode check still uses): ``json`` writes a float as
# ``float.__repr__`` (which ``!r`` is for an exact ``float``), an int as ``int.__repr__``
# and an ``IntFlag`` as its ``.value`` (== ``int(flag)``), with compact separators and the
# fields in declaration order. Anything not of the exact expected types (numpy scalars,
# lists, ints for floats, a subclass...) goes through the generic path instead.
_float = float
_int_t = int


def _jf(v: float) -> str:
    """One exact-``float`` value as JSON (non-finite -> ``null``)."""
    return repr(v) if v - v == 0.0 else "null"


def _flags_int(fl) -> int | None:
    """``flags`` as the int the generic path writes, or None when it would differ."""
    t = type(fl)
    if t is _int_t:
        return fl
    if isinstance(fl, enum.IntFlag) and type(fl.value) is _int_t:
        return fl.value
    return None


def _as_is(data: bytes) -> bytes:
    return data


def encode_imu(sample) -> bytes:
    """``/imu/raw`` payload of an ``ImuSample``: the same bytes as the generic encoder."""
    try:
        t = sample.t_mono_ns
        ax, ay, az = a = sample.accel_m_s2
        gx, gy, gz = g = sample.gyro_rad_s
        tc = sample.temp_c
        seq = sample.seq
        fl = _flags_int(sample.flags)
    except (AttributeError, TypeError, ValueError):
        return encode_json(_fields_of(sample))
    if (fl is None or type(t) is not _int_t or type(seq) is not _int_t
            or type(a) is not tuple or type(g) is not tuple
            or type(ax) is not _float or type(ay) is not _float or type(az) is not _float
            or type(gx) is not _float or type(gy) is not _float or type(gz) is not _float
            or type(tc) is not _float):
        return encode_json(_fields_of(sample))
    tot = ax + ay + az + gx + gy + gz + tc
    if tot - tot == 0.0:  # all finite (a NaN or inf anywhere makes the sum non-finite)
        return (f'{{"t_mono_ns":{t},"accel_m_s2":[{ax!r},{ay!r},{az!r}],'
                f'"gyro_rad_s":[{gx!r},{gy!r},{gz!r}],"temp_c":{tc!r},'
                f'"flags":{fl},"seq":{seq}}}').encode()
    return (f'{{"t_mono_ns":{t},"accel_m_s2":[{_jf(ax)},{_jf(ay)},{_jf(az)}],'
            f'"gyro_rad_s":[{_jf(gx)},{_jf(gy)},{_jf(gz)}],"temp_c":{_jf(tc)},'
            f'"flags":{fl},"seq":{seq}}}').encode()


def encode_mag(sample) -> bytes:
    """``/mag/raw`` payload of a ``MagSample``: the same bytes as the generic encoder."""
    try:
        t = sample.t_mono_ns
        mx, my, mz = m = sample.mag_ut
        fl = _flags_int(sample.flags)
    except (AttributeError, TypeError, ValueError):
        return encode_json(_fields_of(sample))
    if (fl is None or type(t) is not _int_t or type(m) is not tuple
            or type(mx) is not _float or type(my) is not _float or type(mz) is not _float):
        return encode_json(_fields_of(sample))
    return (f'{{"t_mono_ns":{t},"mag_ut":[{_jf(mx)},{_jf(my)},{_jf(mz)}],'
            f'"flags":{fl}}}').encode()


class _HookedFile:
    """A binary file whose ``write`` calls ``hook()`` first (``McapRecorder(io_hook=)``)."""

    def __init__(self, f, hook) -> None:
        self._f = f
        self._hook = hook

    def write(self, data) -> int:
        self._hook()
        return self._f.write(data)

    def flush(self) -> None:
        self._hook()
        self._f.flush()

    def __getattr__(self, name):
        return getattr(self._f, name)


# --- the channels, whatever carries them -------------------------------------------------
class ChannelEncoder:
    """The channels' ``write_*`` methods, on top of ``_write(topic, payload, log_time_ns,
    publish_time_ns, encoder)`` and ``write_metadata``: :class:`McapRecorder` (the file)
    and ``companion.live.LiveChannels`` (the Foxglove WebSocket view) share them, so both
    carry the same channels, payloads and derived Foxglove messages. Times given are
    monotonic ns; the subclass maps them with ``clock_offset_ns``."""

    foxglove: bool = True
    pose_origin: tuple[float, float, float] | None = None
    clock_offset_ns: int = 0

    def _write(self, topic: str, payload, log_time_ns: int, publish_time_ns: int,
               encoder=None) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def write_metadata(self, name: str, data: dict[str, str]) -> bool:  # pragma: no cover
        raise NotImplementedError

    def write_imu(self, sample, log_time_ns: int) -> bool:
        return self._write(TOPIC_IMU, sample, log_time_ns, sample.t_mono_ns, encode_imu)

    def write_mag(self, sample, log_time_ns: int) -> bool:
        return self._write(TOPIC_MAG, sample, log_time_ns, sample.t_mono_ns, encode_mag)

    def write_gps(self, fix, log_time_ns: int) -> bool:
        """``/gps/fix``, and ``/gps/location`` when the fix has a finite position."""
        ok = self._write(TOPIC_GPS, _fields_of(fix), log_time_ns, fix.t_mono_ns)
        if ok and self.foxglove:
            loc = gps_location_fix(fix, self.clock_offset_ns)
            if loc is not None:
                self._write(TOPIC_GPS_LOCATION, loc, log_time_ns, fix.t_mono_ns)
        return ok

    @staticmethod
    def state_payload(est) -> dict:
        """The ``/nav/state`` message of an estimate (its fields + derived accuracies)."""
        payload = _fields_of(est)
        payload.update(h_acc_m=est.h_acc_m, v_acc_m=est.v_acc_m, s_acc_m_s=est.s_acc_m_s)
        return payload

    def write_encoded(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> bool:
        """A payload already encoded (``companion replay`` copies or re-uses the bytes)."""
        return self._write(topic, data, log_time_ns, publish_time_ns, _as_is)

    def write_state(self, est, log_time_ns: int, encoded: bytes | None = None) -> bool:
        """``/nav/state``, then ``/nav/location`` and ``/nav/pose`` (Foxglove).
        ``encoded``: ``encode_json(state_payload(est))``, when the caller has it already."""
        if encoded is None:
            ok = self._write(TOPIC_NAV, self.state_payload(est), log_time_ns, est.t_mono_ns)
        else:
            ok = self._write(TOPIC_NAV, encoded, log_time_ns, est.t_mono_ns, _as_is)
        if ok and self.foxglove:
            loc = nav_location_fix(est, self.clock_offset_ns)
            if loc is not None:
                self._write(TOPIC_NAV_LOCATION, loc, log_time_ns, est.t_mono_ns)
                if self.pose_origin is None:
                    alt = est.alt_msl_m if _finite(est.alt_msl_m) else 0.0
                    self.pose_origin = (float(est.lat_deg), float(est.lon_deg), float(alt))
                    self.write_pose_origin()
                pose = nav_pose(est, self.pose_origin, self.clock_offset_ns)
                if pose is not None:
                    self._write(TOPIC_NAV_POSE, pose, log_time_ns, est.t_mono_ns)
        return ok

    def write_no_state(self, log_time_ns: int, phase: str = "") -> bool:
        """``/nav/none``: ``estimate()`` was computed and returned None."""
        return self._write(TOPIC_NAV_NONE, {"phase": str(phase)}, log_time_ns, log_time_ns)

    def write_pose_origin(self) -> bool:
        """Metadata ``companion.pose_origin``: the geodetic origin of ``local_enu``."""
        if self.pose_origin is None:
            return False
        lat, lon, alt = self.pose_origin
        return self.write_metadata(POSE_ORIGIN_METADATA, {
            "frame_id": POSE_FRAME_ID, "lat_deg": repr(float(lat)),
            "lon_deg": repr(float(lon)), "alt_msl_m": repr(float(alt)),
            "axes": "x east, y north, z up [m]; orientation body FLU -> ENU"})

    def write_mavlink(
        self, name: str, fields: dict, log_time_ns: int, endpoints: int | None = None
    ) -> bool:
        payload = {"name": name, "fields": fields, "endpoints": endpoints}
        return self._write(TOPIC_MAVLINK, payload, log_time_ns, log_time_ns)

    def write_truth(self, truth: dict, log_time_ns: int) -> bool:
        publish = truth.get("t_mono_ns", log_time_ns)
        return self._write(TOPIC_TRUTH, dict(truth), log_time_ns, publish)

    def write_health(self, health: dict, log_time_ns: int) -> bool:
        """``/nav/health``: {"status": ..., "flags": ..., "sources": ...}."""
        return self._write(TOPIC_NAV_HEALTH, health, log_time_ns, log_time_ns)

    def write_log(self, level: str, text: str, log_time_ns: int) -> bool:
        return self._write(TOPIC_LOG, {"level": str(level), "text": str(text)}, log_time_ns,
                           log_time_ns)

    def write_param(self, change: dict, log_time_ns: int) -> bool:
        """``/params``: {"key", "value"} of a live parameter set (``companion.params``)."""
        return self._write(TOPIC_PARAMS, change, log_time_ns, log_time_ns)



# --- recorder ------------------------------------------------------------------------------
class McapRecorder(ChannelEncoder):
    """Writes the channels above to ``NAME.mcap.tmp``; ``close()`` renames to ``NAME.mcap``."""

    def __init__(
        self,
        path: Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str | None = "zstd",
        flush_interval_s: float | None = DEFAULT_FLUSH_INTERVAL_S,
        max_bytes: int | None = None,
        max_duration_s: float | None = None,
        foxglove: bool = True,
        pose_origin: tuple[float, float, float] | None = None,
        clock_anchor: tuple[int, int] | None = None,
        io_hook=None,
    ) -> None:
        """``clock_anchor``: (wall_ns, mono_ns) read together; log and publish times are
        ``mono + wall_ns - mono_ns`` (module doc; None: offset 0). ``io_hook``: called
        before every file write. ``flush_interval_s``: end the chunk once it spans this much log time (None: only
        by ``chunk_size``). ``max_bytes`` / ``max_duration_s``: limits after which
        ``rotation_due`` turns true (this class only reports it; :class:`RotatingRecorder`
        acts on it). ``pose_origin``: (lat, lon, alt MSL) of ``/nav/pose``'s frame, default
        the first state written."""
        path = Path(path)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of zstd, lz4, none; got {compression!r}")
        for name, v in (("flush_interval_s", flush_interval_s), ("max_bytes", max_bytes),
                        ("max_duration_s", max_duration_s)):
            if v is not None and not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"{name} must be None or > 0; got {v!r}")
        self.flush_interval_ns = None if flush_interval_s is None else int(flush_interval_s * 1e9)
        self.max_bytes = max_bytes
        self.max_duration_ns = None if max_duration_s is None else int(max_duration_s * 1e9)
        self.foxglove = foxglove
        self.pose_origin = pose_origin
        self.metadata: list[tuple[str, dict[str, str]]] = []  # as written, in order
        self.first_log_time_ns: int | None = None
        self.last_log_time_ns: int | None = None
        self._chunk_start_ns: int | None = None  # log time of the open chunk's first message
        self.final_path = path if path.suffix == ".mcap" else path.with_name(path.name + ".mcap")
        self.tmp_path = self.final_path.with_name(self.final_path.name + TMP_SUFFIX)
        self.failed = False
        self.failure_reason: str | None = None
        self.counts: Counter[str] = Counter()
        self.dropped = 0  # writes refused after a failure or after close
        self.bad_records = 0  # records the writer refused (caller bug), file still fine
        self.last_bad_record: str | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self.io_hook = io_hook
        try:
            self._file = open(self.tmp_path, "wb")
            if io_hook is not None:
                self._file = _HookedFile(self._file, io_hook)
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression]
            )
            self._writer.start(profile=MCAP_PROFILE, library=MCAP_LIBRARY)
            schema_ids: dict[str, int] = {}
            for topic, (name, schema) in SCHEMAS.items():
                schema_id = schema_ids.get(name)
                if schema_id is None:
                    schema_id = schema_ids[name] = self._writer.register_schema(
                        name=name, encoding=SCHEMA_ENCODING, data=encode_json(schema)
                    )
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
                )
        except OSError as e:
            self._fail(e)
        if clock_anchor is not None:
            self.set_clock_anchor(*clock_anchor)

    # -- the clock ----------------------------------------------------------------------
    def set_clock_anchor(self, wall_ns: int, mono_ns: int, reason: str = "file opened") -> bool:
        """Log time from now on = monotonic + ``wall_ns - mono_ns``; recorded as metadata
        ``companion.clock`` (event "anchor"). Called once per file (``companion replay``
        again at each segment's anchor)."""
        self.clock_offset_ns = int(wall_ns) - int(mono_ns)
        return self.write_metadata(CLOCK_METADATA, {
            "event": "anchor", "wall_ns": str(int(wall_ns)), "mono_ns": str(int(mono_ns)),
            "offset_ns": str(self.clock_offset_ns), "reason": reason,
            "meaning": "log_time = publish_time clock = t_mono_ns + offset_ns (UTC ns)"})

    def note_clock_step(self, wall_ns: int, mono_ns: int, step_ns: int) -> bool:
        """A wall-clock step seen while this file is open: recorded (event "step"), not
        applied (log time stays monotonic; the next file is anchored on the new clock)."""
        return self.write_metadata(CLOCK_METADATA, {
            "event": "step", "wall_ns": str(int(wall_ns)), "mono_ns": str(int(mono_ns)),
            "step_ns": str(int(step_ns)), "offset_ns": str(self.clock_offset_ns),
            "applied": "from the next file"})

    # -- failure ------------------------------------------------------------------------
    def _fail(self, exc: BaseException) -> None:
        self.failed = True
        self.failure_reason = f"{type(exc).__name__}: {exc}"
        self._writer = None
        f, self._file = self._file, None
        if f is not None:
            try:
                f.close()  # flush may fail again; the raw file is closed regardless
            except Exception:  # noqa: BLE001
                pass

    # -- writing ------------------------------------------------------------------------
    def write_metadata(self, name: str, data: dict[str, str]) -> bool:
        """An MCAP Metadata record (string map), e.g. the configuration the run used."""
        with self._lock:
            if self._writer is None:
                self.dropped += 1
                return False
            try:
                md = {str(k): str(v) for k, v in data.items()}
                self._writer.add_metadata(name, md)
                self.metadata.append((name, md))
                return True
            except OSError as e:
                self._fail(e)
                return False

    def _write(self, topic: str, payload, log_time_ns: int, publish_time_ns: int,
               encoder=None) -> bool:
        """Write ``payload``, encoded by ``encode_json`` or, when given, by ``encoder``
        (``encode_imu`` / ``encode_mag`` take the sample itself)."""
        with self._lock:
            if self._writer is None:
                self.dropped += 1
                return False
            try:
                data = encode_json(payload) if encoder is None else encoder(payload)
                off = self.clock_offset_ns
                self._writer.add_message(
                    channel_id=self._channels[topic],
                    log_time=int(log_time_ns) + off,
                    publish_time=int(publish_time_ns) + off,
                    data=data,
                    sequence=self.counts[topic] & 0xFFFFFFFF,
                )
            except OSError as e:
                self._fail(e)
                self.dropped += 1
                return False
            except Exception as e:  # noqa: BLE001 - a bad record (e.g. negative time)
                self.bad_records += 1
                self.last_bad_record = f"{topic}: {type(e).__name__}: {e}"
                return False
            self.counts[topic] += 1
            t = int(log_time_ns)
            if self.first_log_time_ns is None:
                self.first_log_time_ns = t
            if self.last_log_time_ns is None or t > self.last_log_time_ns:
                self.last_log_time_ns = t
            if self._chunk_start_ns is None:
                self._chunk_start_ns = t
            elif self.flush_interval_ns is not None and \
                    t - self._chunk_start_ns >= self.flush_interval_ns:
                try:  # end the chunk: at most ~flush_interval_s is lost on a crash
                    self._writer.flush()
                    self._file.flush()
                except OSError as e:
                    self._fail(e)
                self._chunk_start_ns = None
            return True

    # -- rotation -----------------------------------------------------------------------
    @property
    def bytes_on_disk(self) -> int:
        """Bytes handed to the file so far (whole chunks; the open chunk is not counted)."""
        f = self._file
        if f is None:
            return self.final_path.stat().st_size if self.final_path.exists() else 0
        try:
            return f.tell()
        except (OSError, ValueError):
            return 0

    @property
    def duration_ns(self) -> int:
        """Log time spanned by the messages written so far."""
        if self.first_log_time_ns is None or self.last_log_time_ns is None:
            return 0
        return self.last_log_time_ns - self.first_log_time_ns

    @property
    def duration_due(self) -> bool:
        """``max_duration_s`` of log time reached (cheap: no I/O)."""
        return self.max_duration_ns is not None and self.duration_ns >= self.max_duration_ns

    @property
    def size_due(self) -> bool:
        """``max_bytes`` on disk reached (a ``tell()``)."""
        return self.max_bytes is not None and self.bytes_on_disk >= self.max_bytes

    @property
    def rotation_due(self) -> bool:
        """``max_bytes`` on disk or ``max_duration_s`` of log time reached."""
        return self.size_due or self.duration_due

    def flush(self) -> bool:
        """End the current chunk and flush it to the OS (bounds the loss on power cut)."""
        with self._lock:
            if self._writer is None:
                return False
            try:
                self._writer.flush()
                self._file.flush()
            except OSError as e:
                self._fail(e)
                return False
            self._chunk_start_ns = None
            return True

    # -- closing ------------------------------------------------------------------------
    def close(self) -> dict:
        """Finish the file, rename it to ``NAME.mcap``; returns a summary. Never raises."""
        with self._lock:
            if not self._closed:
                self._closed = True
                if self._writer is not None:
                    try:
                        self._writer.finish()
                        f, self._file = self._file, None
                        f.close()
                    except OSError as e:
                        self._fail(e)
                    self._writer = None
                if self.tmp_path.exists():
                    try:
                        os.replace(self.tmp_path, self.final_path)
                    except OSError as e:
                        if not self.failed:
                            self.failed = True
                            self.failure_reason = f"rename: {e}"
            return self.summary()

    def summary(self) -> dict:
        path = self.final_path if self.final_path.exists() or not self.tmp_path.exists() \
            else self.tmp_path
        return {
            "path": str(path),
            "counts": dict(self.counts),
            "complete": self._closed and not self.failed,
            "failed": self.failed,
            "failure_reason": self.failure_reason,
            "dropped": self.dropped,
            "bad_records": self.bad_records,
        }

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RotatingRecorder:
    """``McapRecorder`` API over a sequence of files ``DIR/PREFIX-0001.mcap``, ``-0002``...

    After each write, if the current file spans ``max_duration_s`` of log time, or (checked
    every ``ROTATION_CHECK_WRITES`` writes) reached ``max_bytes`` (bytes on disk, so a file
    may exceed it by one chunk plus its summary and those few records),
    it is closed (``.tmp`` renamed to ``.mcap``) and the next one is started; the metadata
    written so far (the run's config, the pose origin) is written again at the start of
    every new file, and ``/nav/pose`` keeps the first file's origin. ``reopen()`` (for
    SIGHUP) does the same at once. A failed file (disk full...) is not rotated away from:
    writes are dropped as in ``McapRecorder`` until ``reopen()``. Other keyword arguments
    go to every ``McapRecorder``."""

    def __init__(
        self,
        directory: Path,
        prefix: str,
        *,
        max_bytes: int | None = None,
        max_duration_s: float | None = None,
        clock=None,
        **recorder_kwargs: Any,
    ) -> None:
        """``clock``: a function giving (wall_ns, mono_ns) read together: each file is
        anchored on it when opened (None: offset 0)."""
        self.clock = clock
        self.directory = Path(directory)
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self._kwargs = dict(recorder_kwargs)
        self._lock = threading.RLock()
        self._writes = 0  # since the limits were last checked
        self.seq = 0
        self.finished: list[dict] = []  # close() summaries of the files already rotated
        self._closed = False
        self.current = self._open(metadata=[], pose_origin=self._kwargs.pop("pose_origin",
                                                                              None))

    def path_for(self, seq: int) -> Path:
        return self.directory / f"{self.prefix}-{seq:04d}.mcap"

    def _open(self, metadata: list, pose_origin) -> McapRecorder:
        self.seq += 1
        rec = McapRecorder(self.path_for(self.seq), max_bytes=self.max_bytes,
                           max_duration_s=self.max_duration_s, pose_origin=pose_origin,
                           clock_anchor=None if self.clock is None else self.clock(),
                           **self._kwargs)
        for name, data in metadata:
            if name != CLOCK_METADATA:  # each file has its own anchor
                rec.write_metadata(name, data)
        return rec

    def note_clock_step(self, wall_ns: int, mono_ns: int, step_ns: int) -> bool:
        with self._lock:
            return self.current.note_clock_step(wall_ns, mono_ns, step_ns)

    def _rotate(self) -> None:
        old = self.current
        self.finished.append(old.close())
        self.current = self._open(list(old.metadata), old.pose_origin)

    def reopen(self) -> Path:
        """Close the current file and start the next one (SIGHUP); returns its path."""
        with self._lock:
            if not self._closed:
                self._rotate()
            return self.current.final_path

    def _after(self, ok: bool) -> bool:
        # The duration after every write; the size (a tell() each time) every
        # ROTATION_CHECK_WRITES writes: a file may pass max_bytes by that many records.
        cur = self.current
        if cur.failed:
            return ok
        self._writes += 1
        size_check = self._writes >= ROTATION_CHECK_WRITES
        if size_check:
            self._writes = 0
        if cur.duration_due or (size_check and cur.size_due):
            self._rotate()
        return ok

    # -- the McapRecorder API -------------------------------------------------------------
    @property
    def final_path(self) -> Path:
        return self.current.final_path

    @property
    def tmp_path(self) -> Path:
        return self.current.tmp_path

    @property
    def paths(self) -> list[Path]:
        """Every file of the run so far, in order (the last one may still be open)."""
        return [self.path_for(i) for i in range(1, self.seq + 1)]

    @property
    def failed(self) -> bool:
        return self.current.failed

    @property
    def failure_reason(self) -> str | None:
        return self.current.failure_reason

    @property
    def counts(self) -> Counter[str]:
        total: Counter[str] = Counter()
        for s in self.finished:
            total.update(s["counts"])
        total.update(self.current.counts)
        return total

    def write_metadata(self, name: str, data: dict[str, str]) -> bool:
        with self._lock:
            return self.current.write_metadata(name, data)

    def _call(self, method: str, *args, **kwargs) -> bool:
        with self._lock:
            return self._after(getattr(self.current, method)(*args, **kwargs))

    def write_imu(self, sample, log_time_ns: int) -> bool:  # the hot one: no dispatch
        with self._lock:
            return self._after(self.current.write_imu(sample, log_time_ns))

    def write_mag(self, sample, log_time_ns: int) -> bool:
        return self._call("write_mag", sample, log_time_ns)

    def write_gps(self, fix, log_time_ns: int) -> bool:
        return self._call("write_gps", fix, log_time_ns)

    def write_state(self, est, log_time_ns: int) -> bool:
        return self._call("write_state", est, log_time_ns)

    def write_no_state(self, log_time_ns: int, phase: str = "") -> bool:
        return self._call("write_no_state", log_time_ns, phase)

    def write_mavlink(self, name: str, fields: dict, log_time_ns: int,
                      endpoints: int | None = None) -> bool:
        return self._call("write_mavlink", name, fields, log_time_ns, endpoints)

    def write_truth(self, truth: dict, log_time_ns: int) -> bool:
        return self._call("write_truth", truth, log_time_ns)

    def write_health(self, health: dict, log_time_ns: int) -> bool:
        return self._call("write_health", health, log_time_ns)

    def write_log(self, level: str, text: str, log_time_ns: int) -> bool:
        return self._call("write_log", level, text, log_time_ns)

    def write_param(self, change: dict, log_time_ns: int) -> bool:
        return self._call("write_param", change, log_time_ns)

    def flush(self) -> bool:
        with self._lock:
            return self.current.flush()

    def close(self) -> dict:
        """Close the current file; the summary of the whole run: ``path`` the last file,
        ``paths`` all of them, ``counts`` summed, ``complete`` only if every file is."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self.finished.append(self.current.close())
            return self.summary()

    def summary(self) -> dict:
        parts = self.finished if self._closed else [*self.finished, self.current.summary()]
        counts: Counter[str] = Counter()
        for s in parts:
            counts.update(s["counts"])
        failed = [s for s in parts if s["failed"]]
        return {
            "path": parts[-1]["path"],
            "paths": [s["path"] for s in parts],
            "counts": dict(counts),
            "complete": self._closed and not failed,
            "failed": bool(failed),
            "failure_reason": failed[-1]["failure_reason"] if failed else None,
            "dropped": sum(s["dropped"] for s in parts),
            "bad_records": sum(s["bad_records"] for s in parts),
        }

    def __enter__(self) -> RotatingRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic of a complete, truncated or still-open log, read sequentially by
    :func:`companion.logtools.iter_messages_robust` (every whole chunk counts; a damaged
    chunk is skipped). A missing file gives ``{}``."""
    path = Path(path)
    if not path.exists():
        return {}
    return dict(Counter(channel.topic for channel, _message in iter_messages_robust(path)))
