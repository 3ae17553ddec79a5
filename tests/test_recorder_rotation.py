"""Recorder crash loss (time-bounded chunks) and file rotation by size, time and SIGHUP."""

import json
import shutil

from mcap.reader import make_reader

from companion.logtools import iter_messages_robust
from companion.recorder import McapRecorder, RotatingRecorder, read_mcap_counts
from drivers.samples import GpsFix, GpsFixType, ImuSample, MagSample
from test_recorder_mcap import T_UTC, est

NS = 1_000_000_000


def synthetic(rec, seconds: float, t0: int = NS):
    """100 Hz IMU, 50 Hz mag, 5 Hz GPS, 10 Hz state; log_time = sample time."""
    n = int(seconds * 100)
    for i in range(n):
        t = t0 + i * 10_000_000
        rec.write_imu(ImuSample(t, (0.01 * i, -0.02, 9.80665), (0.001, 0.002, -0.003 * i),
                                31.5, seq=i), t)
        if i % 2 == 0:
            rec.write_mag(MagSample(t, (20.0, -5.0, 40.0 + i)), t)
        if i % 20 == 0:
            rec.write_gps(GpsFix(t, T_UTC, GpsFixType.FIX_3D, lat_deg=37.0 + i * 1e-7,
                                 lon_deg=-122.0, alt_msl_m=5.0, h_acc_m=1.5, v_acc_m=3.0,
                                 satellites=9, source="sim"), t)
        if i % 10 == 0:
            rec.write_state(est(i, t_mono_ns=t, lat_deg=37.0 + i * 1e-7), t)
    return t0 + (n - 1) * 10_000_000


def test_sigkill_loses_at_most_about_one_second(tmp_path):
    rec = McapRecorder(tmp_path / "live.mcap")
    t_last = synthetic(rec, 5.0)
    # SIGKILL: the file as it is on disk now, never closed
    cut = tmp_path / "killed.mcap.tmp"
    shutil.copyfile(rec.tmp_path, cut)
    got = [m.log_time for _, m in iter_messages_robust(cut)]
    counts = read_mcap_counts(cut)
    assert counts["/imu/raw"] >= 500 - 100 - 1  # all but the last ~1 s
    assert max(got) >= t_last - int(1.05 * NS)
    assert {"/mag/raw", "/gps/fix", "/nav/state", "/nav/pose"} <= set(counts)
    rec.close()
    assert read_mcap_counts(tmp_path / "live.mcap")["/imu/raw"] == 500


def test_without_time_flush_a_chunk_holds_seconds(tmp_path):
    rec = McapRecorder(tmp_path / "big.mcap", flush_interval_s=None)
    synthetic(rec, 5.0)
    assert read_mcap_counts(rec.tmp_path).get("/imu/raw", 0) < 400  # > 1 s would be lost
    rec.close()


def test_rotation_by_duration_rewrites_metadata(tmp_path):
    rot = RotatingRecorder(tmp_path, "run", max_duration_s=2.0)
    rot.write_metadata("companion.config", {"config_json": "{}"})
    synthetic(rot, 5.0)
    assert rot.counts["/imu/raw"] == 500
    s = rot.close()
    assert s["complete"] and not s["failed"]
    paths = [tmp_path / f"run-{i:04d}.mcap" for i in (1, 2, 3)]
    assert s["paths"] == [str(p) for p in paths] and s["path"] == str(paths[-1])
    assert sorted(tmp_path.iterdir()) == paths  # every .tmp renamed
    assert s["counts"]["/imu/raw"] == 500 and s["counts"]["/nav/state"] == 50
    total = 0
    origins = set()
    for p in paths:
        with open(p, "rb") as f:
            r = make_reader(f)
            md = {m.name: m.metadata for m in r.iter_metadata()}
            assert md["companion.config"] == {"config_json": "{}"}
            origins.add(md["companion.pose_origin"]["lat_deg"])
            times = [m.log_time for _, _, m in r.iter_messages(topics=["/imu/raw"])]
        assert times[-1] - times[0] < 2 * NS + 20_000_000
        total += len(times)
    assert total == 500 and origins == {"37.0"}  # one local_enu frame for the whole run


def test_rotation_by_size_and_reopen(tmp_path):
    rot = RotatingRecorder(tmp_path, "sz", max_bytes=20_000)
    synthetic(rot, 5.0)
    n_files = rot.seq
    assert n_files >= 2
    p = rot.reopen()  # SIGHUP
    assert p == tmp_path / f"sz-{n_files + 1:04d}.mcap" and rot.final_path == p
    rot.write_log("INFO", "after SIGHUP", 10 * NS)
    s = rot.close()
    assert len(s["paths"]) == n_files + 1 and s["complete"]
    for path in s["paths"][:-2]:
        # at most one chunk (<= ~1 s of data) + the summary past the limit
        assert (tmp_path / path).stat().st_size < 20_000 + 40_000
    assert read_mcap_counts(p) == {"/log": 1}
    assert sum(read_mcap_counts(x).get("/imu/raw", 0) for x in s["paths"]) == 500
    assert json.loads(json.dumps(s))  # the summary is plain data
