"""MCAP log of everything that goes in and out: raw samples, the estimate, MAVLink sent.

Channels use JSON messages described by JSON Schemas (units in the descriptions), so the
file opens in Foxglove and in any MCAP reader without custom decoders.

* publish_time = the sample's own ``t_mono_ns`` (host monotonic clock at the source);
  log_time = the host receive time given by the caller. Both ns on the monotonic clock.
* JSON is deterministic (fields in declaration order, compact separators); non-finite
  floats are written as ``null`` (NaN is not JSON), datetimes as ISO 8601 strings.
* The file is written as ``NAME.mcap.tmp`` and renamed to ``NAME.mcap`` by ``close()``.
* A write error (disk full, EFBIG, EIO, unwritable dir) never raises out of ``write_*``
  nor the constructor: the recorder is marked ``failed`` with ``failure_reason``, stops
  writing, closes the file (keeping the whole chunks already on disk, readable with
  ``mcap.stream_reader.StreamReader``) and ``close()`` still renames it to ``NAME.mcap``
  and reports ``complete: False``. The message whose write failed may still be in the
  file (its chunk was written, the index after it was not).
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

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
MCAP_PROFILE = ""  # no ROS profile: plain JSON channels
TMP_SUFFIX = ".tmp"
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
                "h_acc_m": _num("derived horizontal 1-sigma [m]"),
                "v_acc_m": _num("derived vertical 1-sigma [m]"),
                "s_acc_m_s": _num("derived 3-D speed 1-sigma [m/s]"),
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
}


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


# --- recorder ------------------------------------------------------------------------------
class McapRecorder:
    """Writes the channels above to ``NAME.mcap.tmp``; ``close()`` renames to ``NAME.mcap``."""

    def __init__(
        self,
        path: Path,
        *,
        chunk_size: int = 256 * 1024,
        compression: str | None = "zstd",
    ) -> None:
        path = Path(path)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of zstd, lz4, none; got {compression!r}")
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
        try:
            self._file = open(self.tmp_path, "wb")
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression]
            )
            self._writer.start(profile=MCAP_PROFILE, library="gps-ins-companion")
            for topic, (name, schema) in SCHEMAS.items():
                schema_id = self._writer.register_schema(
                    name=name, encoding=SCHEMA_ENCODING, data=encode_json(schema)
                )
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
                )
        except OSError as e:
            self._fail(e)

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
                self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
                return True
            except OSError as e:
                self._fail(e)
                return False

    def _write(self, topic: str, payload: dict, log_time_ns: int, publish_time_ns: int) -> bool:
        with self._lock:
            if self._writer is None:
                self.dropped += 1
                return False
            try:
                data = encode_json(payload)
                self._writer.add_message(
                    channel_id=self._channels[topic],
                    log_time=int(log_time_ns),
                    publish_time=int(publish_time_ns),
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
            return True

    def write_imu(self, sample, log_time_ns: int) -> bool:
        return self._write(TOPIC_IMU, _fields_of(sample), log_time_ns, sample.t_mono_ns)

    def write_mag(self, sample, log_time_ns: int) -> bool:
        return self._write(TOPIC_MAG, _fields_of(sample), log_time_ns, sample.t_mono_ns)

    def write_gps(self, fix, log_time_ns: int) -> bool:
        return self._write(TOPIC_GPS, _fields_of(fix), log_time_ns, fix.t_mono_ns)

    def write_state(self, est, log_time_ns: int) -> bool:
        payload = _fields_of(est)
        payload.update(h_acc_m=est.h_acc_m, v_acc_m=est.v_acc_m, s_acc_m_s=est.s_acc_m_s)
        return self._write(TOPIC_NAV, payload, log_time_ns, est.t_mono_ns)

    def write_mavlink(
        self, name: str, fields: dict, log_time_ns: int, endpoints: int | None = None
    ) -> bool:
        payload = {"name": name, "fields": fields, "endpoints": endpoints}
        return self._write(TOPIC_MAVLINK, payload, log_time_ns, log_time_ns)

    def write_truth(self, truth: dict, log_time_ns: int) -> bool:
        publish = truth.get("t_mono_ns", log_time_ns)
        return self._write(TOPIC_TRUTH, dict(truth), log_time_ns, publish)

    def write_log(self, level: str, text: str, log_time_ns: int) -> bool:
        return self._write(TOPIC_LOG, {"level": str(level), "text": str(text)}, log_time_ns,
                           log_time_ns)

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


def read_mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic of a complete, truncated or still-open log, read sequentially by
    :func:`companion.logtools.iter_messages_robust` (every whole chunk counts; a damaged
    chunk is skipped). A missing file gives ``{}``."""
    path = Path(path)
    if not path.exists():
        return {}
    return dict(Counter(channel.topic for channel, _message in iter_messages_robust(path)))
