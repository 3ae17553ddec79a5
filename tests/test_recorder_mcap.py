"""MCAP recorder: channels, schemas, JSON, temp-file rename, truncation, write failures."""

import builtins
import errno
import json
import math
import subprocess
import sys
import textwrap
from datetime import datetime, timezone
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message

from companion import recorder as recorder_mod
from companion.recorder import SCHEMAS, McapRecorder, encode_json, read_mcap_counts
from conftest import REPO
from drivers.samples import GpsFix, GpsFixType, ImuFlags, ImuSample, MagSample
from fusion.estimate import NavEstimate

T_UTC = datetime(2026, 12, 14, 1, 2, 3, 456_000, tzinfo=timezone.utc)


def imu(i: int) -> ImuSample:
    return ImuSample(
        t_mono_ns=1_000_000_000 + i * 5_000_000,
        accel_m_s2=(0.01 * i, -0.02, 9.80665),
        gyro_rad_s=(0.001, 0.002 * i, -0.003),
        temp_c=31.5,
        flags=ImuFlags.GYRO_SATURATED if i == 1 else ImuFlags.NONE,
        seq=i,
    )


def mag(i: int) -> MagSample:
    return MagSample(t_mono_ns=2_000_000_000 + i, mag_ut=(20.0, -5.0, 40.0 + i))


def gps(i: int) -> GpsFix:
    return GpsFix(
        t_mono_ns=3_000_000_000 + i, time_utc=T_UTC, fix_type=GpsFixType.FIX_3D,
        lat_deg=37.1234567, lon_deg=-122.1, alt_msl_m=10.0, vel_ned_m_s=(0.5, 0.1, None),
        satellites=9, hdop=0.9, h_acc_m=None, source="nmea:GN",
    )


def est(i: int, **kw) -> NavEstimate:
    base = dict(
        t_mono_ns=4_000_000_000 + i, lat_deg=37.0, lon_deg=-122.0, alt_msl_m=5.0,
        vel_ned_m_s=(1.0, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), roll_rad=0.0,
        pitch_rad=0.0, yaw_rad=0.5, rate_body_rad_s=(0.0, 0.0, 0.0),
        pos_std_ned_m=(1.0, 1.0, 2.0), vel_std_ned_m_s=(0.1, 0.1, 0.1), fix_type=3,
        satellites=10, hdop=None, vdop=None, time_utc=T_UTC, heading_valid=True,
        attitude_valid=True, dead_reckoning=False, profile="paper",
    )
    base.update(kw)
    return NavEstimate(**base)


def write_some(rec: McapRecorder) -> None:
    for i in range(5):
        rec.write_imu(imu(i), 10_000 + i)
    for i in range(3):
        rec.write_mag(mag(i), 20_000 + i)
    for i in range(2):
        rec.write_gps(gps(i), 30_000 + i)
    rec.write_state(est(0), 40_000)
    rec.write_state(est(1, roll_rad=float("nan")), 40_001)
    rec.write_mavlink("GPS_INPUT", {"lat": 371234567, "hdop": 0.9}, 50_000, endpoints=2)
    rec.write_truth({"t_mono_ns": 60, "time_boot_ms": 1, "gps_week": 2449, "gps_week_ms": 5,
                     "lat_deg": 37.0, "lon_deg": -122.0, "alt_msl_m": 5.0, "roll_rad": 0.0,
                     "pitch_rad": 0.0, "yaw_rad": 0.0, "vel_ned_m_s": [0.0, 0.0, 0.0]}, 60_000)
    rec.write_log("WARNING", "hello", 70_000)


EXPECTED = {"/imu/raw": 5, "/mag/raw": 3, "/gps/fix": 2, "/nav/state": 2,
            "/mavlink/out": 1, "/sim/truth": 1, "/log": 1,
            # Foxglove channels derived by write_gps / write_state
            "/gps/location": 2, "/nav/location": 2, "/nav/pose": 2}


def test_round_trip_counts_schemas_json(tmp_path):
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path)
    write_some(rec)
    assert rec.tmp_path == tmp_path / "run.mcap.tmp"
    assert rec.tmp_path.exists() and not path.exists()
    summary = rec.close()
    assert summary["path"] == str(path) and summary["complete"] and not summary["failed"]
    assert summary["counts"] == EXPECTED
    assert path.exists() and not rec.tmp_path.exists()
    assert rec.close() == summary  # idempotent

    assert read_mcap_counts(path) == EXPECTED
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        topics = {c.topic for c in s.channels.values()}
        assert topics == set(SCHEMAS)
        for ch in s.channels.values():
            assert ch.message_encoding == "json"
            schema = s.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            js = json.loads(schema.data)
            assert js["type"] == "object" and js["properties"]
        by_topic: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message, json.loads(message.data)))
    m, d = by_topic["/imu/raw"][1]
    assert (m.publish_time, m.log_time) == (imu(1).t_mono_ns, 10_001)
    assert d == {"t_mono_ns": imu(1).t_mono_ns, "accel_m_s2": [0.01, -0.02, 9.80665],
                 "gyro_rad_s": [0.001, 0.002, -0.003], "temp_c": 31.5, "flags": 2, "seq": 1}
    assert "[m/s^2]" in SCHEMAS["/imu/raw"][1]["properties"]["accel_m_s2"]["description"]
    _, g = by_topic["/gps/fix"][0]
    assert g["time_utc"] == "2026-12-14T01:02:03.456000+00:00"
    assert g["fix_type"] == 3 and g["vel_ned_m_s"] == [0.5, 0.1, None] and g["h_acc_m"] is None
    assert set(g) == set(SCHEMAS["/gps/fix"][1]["properties"])
    _, n0 = by_topic["/nav/state"][0]
    _, n1 = by_topic["/nav/state"][1]
    assert n1["roll_rad"] is None  # NaN -> null, still valid JSON
    assert n0["pos_std_ned_m"] == [1.0, 1.0, 2.0] and n0["h_acc_m"] == pytest.approx(math.sqrt(2))
    assert set(n0) == set(SCHEMAS["/nav/state"][1]["properties"])
    _, mv = by_topic["/mavlink/out"][0]
    assert mv == {"name": "GPS_INPUT", "fields": {"lat": 371234567, "hdop": 0.9}, "endpoints": 2}
    _, lg = by_topic["/log"][0]
    assert lg == {"level": "WARNING", "text": "hello"}


def test_json_is_deterministic_and_strict():
    a, b = encode_json(est(3, yaw_rad=float("inf"))), encode_json(est(3, yaw_rad=float("inf")))
    assert a == b
    assert b"NaN" not in a and b"Infinity" not in a
    json.loads(a)


def make_big(path: Path, n: int = 3000) -> int:
    rec = McapRecorder(path, chunk_size=8 * 1024)
    for i in range(n):
        rec.write_imu(imu(i), i)
    rec.close()
    return n


def test_truncated_file_partially_readable(tmp_path):
    path = tmp_path / "big.mcap"
    n = make_big(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with open(cut, "rb") as f:
        with pytest.raises(Exception):
            list(make_reader(f).iter_messages())
    got = 0
    with open(cut, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    json.loads(record.data)
                    got += 1
        except Exception:
            pass
    assert 0 < got < n
    assert read_mcap_counts(cut) == {"/imu/raw": got}


def test_unwritable_path_marks_failed_without_raising(tmp_path):
    rec = McapRecorder(tmp_path / "no" / "such" / "dir" / "x.mcap")
    assert rec.failed and "FileNotFoundError" in rec.failure_reason
    assert rec.write_imu(imu(0), 0) is False
    write_some(rec)
    s = rec.close()
    assert s["failed"] and not s["complete"] and s["dropped"] == 16
    assert read_mcap_counts(tmp_path / "no" / "such" / "dir" / "x.mcap") == {}


class DiskFullFile:
    """A file that accepts ``limit`` bytes, then fails like a full disk."""

    def __init__(self, path, mode, limit):
        self._f = open(path, mode, buffering=0)
        self.limit = limit
        self.written = 0

    def write(self, b):
        if self.written + len(b) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written += len(b)
        return self._f.write(b)

    def tell(self):
        return self._f.tell()

    def flush(self):
        pass

    def close(self):
        self._f.close()


def test_disk_full_mid_write_marks_failed_keeps_data(tmp_path, monkeypatch):
    def fake_open(p, mode="r", *args, **kwargs):
        if "w" in mode:
            return DiskFullFile(p, mode, limit=40_000)
        return builtins.open(p, mode, *args, **kwargs)

    monkeypatch.setattr(recorder_mod, "open", fake_open, raising=False)
    path = tmp_path / "full.mcap"
    rec = McapRecorder(path, chunk_size=4096)
    results = [rec.write_imu(imu(i), i) for i in range(5000)]
    assert rec.failed and "No space left" in rec.failure_reason
    assert results[0] and not results[-1]
    n_ok = sum(results)
    s = rec.close()
    assert s["failed"] and not s["complete"] and s["path"] == str(path)
    assert s["counts"]["/imu/raw"] == n_ok
    counts = read_mcap_counts(path)
    # whole chunks survive; the message whose write failed may be in the last one
    assert n_ok - 200 < counts["/imu/raw"] <= n_ok + 1


def test_rlimit_fsize_in_subprocess(tmp_path):
    script = textwrap.dedent(
        f"""
        import json, resource, sys
        sys.path.insert(0, {str(REPO)!r})
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))
        from pathlib import Path
        from companion.recorder import McapRecorder, read_mcap_counts
        from drivers.samples import ImuSample
        rec = McapRecorder(Path({str(tmp_path / "lim.mcap")!r}), chunk_size=8192)
        ok = 0
        for i in range(20000):
            s = ImuSample(i * 5_000_000, (i * 1e-3, 2.0, 9.8), (0.1, i * 1e-4, 0.3), 30.0, seq=i)
            ok += rec.write_imu(s, i)
        summary = rec.close()
        summary["ok"] = ok
        summary["read"] = read_mcap_counts(Path(summary["path"]))
        print(json.dumps(summary))
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["failed"] and "File too large" in s["failure_reason"]
    assert 0 < s["read"]["/imu/raw"] <= s["ok"] + 1 < 20000
    assert Path(s["path"]).stat().st_size <= 64 * 1024


def test_flush_makes_messages_readable_before_close(tmp_path):
    rec = McapRecorder(tmp_path / "live.mcap")
    for i in range(10):
        rec.write_imu(imu(i), i)
    assert rec.flush()
    assert read_mcap_counts(rec.tmp_path) == {"/imu/raw": 10}  # open, no footer yet
    rec.write_log("INFO", "after flush", 11)
    assert rec.close()["counts"] == {"/imu/raw": 10, "/log": 1}
    assert read_mcap_counts(tmp_path / "live.mcap") == {"/imu/raw": 10, "/log": 1}
