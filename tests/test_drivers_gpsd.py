"""gpsd JSON client: report mapping (pure), reconnection against an in-test TCP peer, and
a REAL gpsd started by gpsfake replaying captures of the shared gpsd corpus.

The gpsfake tests need Debian's ``gpsd`` and ``gpsd-clients`` (gpsfake is a Python script
run by /usr/bin/python3); they skip with the reason when those are absent.
"""

import json
import math
import os
import shutil
import socket
import subprocess
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import pytest

from drivers.gpsd_client import EP95_TO_SIGMA, GpsdSource, tpv_fix_type, tpv_to_fix
from conftest import corpus
from drivers.samples import GpsFixType



def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TPV_3D = {"class": "TPV", "device": "/dev/ttyS0", "mode": 3, "time": "2015-06-19T18:11:42.000Z",
          "lat": 52.514809333, "lon": 13.464264333, "altHAE": 104.5, "altMSL": 62.4, "alt": 62.4,
          "epx": 1.9, "epy": 4.7, "epv": 5.3, "speed": 2.0, "track": 90.0, "climb": -0.2,
          "eps": 9.4, "geoidSep": 42.1, "eph": 17.67}


# --- pure mapping ----------------------------------------------------------------------

@pytest.mark.parametrize("mode,status,expected", [
    (0, None, GpsFixType.NO_FIX), (1, None, GpsFixType.NO_FIX), (2, None, GpsFixType.FIX_2D),
    (3, None, GpsFixType.FIX_3D), (3, 1, GpsFixType.FIX_3D), (3, 2, GpsFixType.DGPS),
    (2, 2, GpsFixType.FIX_2D), (3, 3, GpsFixType.RTK_FIXED), (3, 4, GpsFixType.RTK_FLOAT),
    (3, 5, GpsFixType.NO_FIX), (3, 6, GpsFixType.FIX_3D), (3, 7, GpsFixType.STATIC),
    (1, 7, GpsFixType.NO_FIX), (3, 8, GpsFixType.NO_FIX), (3, 9, GpsFixType.FIX_3D),
    (None, None, GpsFixType.NO_FIX),
])
def test_mode_and_status_to_fix_type(mode, status, expected):
    tpv = {"class": "TPV"}
    if mode is not None:
        tpv["mode"] = mode
    if status is not None:
        tpv["status"] = status
    assert tpv_fix_type(tpv) == expected


def test_tpv_fields_and_95_percent_accuracies_without_gst():
    fix = tpv_to_fix(TPV_3D, 123, sky={"hdop": 0.93, "vdop": 1.29, "uSat": 12})
    assert fix.t_mono_ns == 123
    assert fix.time_utc == datetime(2015, 6, 19, 18, 11, 42, tzinfo=timezone.utc)
    assert fix.fix_type == GpsFixType.FIX_3D
    assert (fix.lat_deg, fix.lon_deg, fix.alt_msl_m, fix.geoid_sep_m) == (
        52.514809333, 13.464264333, 62.4, 42.1)
    vn, ve, vd = fix.vel_ned_m_s
    assert vn == pytest.approx(0.0, abs=1e-12) and ve == pytest.approx(2.0) and vd == 0.2
    assert (fix.speed_m_s, fix.course_deg) == (2.0, 90.0)
    assert (fix.satellites, fix.hdop, fix.vdop) == (12, 0.93, 1.29)
    assert fix.h_acc_m == pytest.approx(math.hypot(1.9, 4.7) / 1.96)
    assert fix.v_acc_m == pytest.approx(5.3 / 1.96)
    assert fix.s_acc_m_s == pytest.approx(9.4 / 1.96)


def test_gst_of_the_same_time_wins_and_old_gpsd_fields():
    gst = {"class": "GST", "time": TPV_3D["time"], "lat": 4.7, "lon": 1.9, "alt": 5.3}
    fix = tpv_to_fix(TPV_3D, 0, gst=gst)
    assert fix.h_acc_m == pytest.approx(math.hypot(4.7, 1.9))
    assert fix.v_acc_m == 5.3
    old = {"class": "TPV", "mode": 3, "time": "2010-01-01T00:00:00Z", "lat": 1.0, "lon": 2.0,
           "alt": 30.0, "eph": 9.8, "velN": 1.0, "velE": 2.0, "velD": 3.0}
    fix = tpv_to_fix(old, 0, sky={"satellites": [{"used": True}, {"used": False}, {"used": True}]})
    assert fix.alt_msl_m == 30.0 and fix.vel_ned_m_s == (1.0, 2.0, 3.0)
    assert fix.h_acc_m == pytest.approx(9.8 * EP95_TO_SIGMA) and fix.v_acc_m is None
    assert fix.satellites == 2 and fix.hdop is None
    nofix = tpv_to_fix({"class": "TPV", "mode": 1}, 5)
    assert nofix.fix_type == GpsFixType.NO_FIX and nofix.time_utc is None
    assert nofix.lat_deg is None and nofix.vel_ned_m_s is None and not nofix.has_position


def test_stream_state_dedupes_same_time_and_rejects_garbage():
    src = GpsdSource(clock_ns=lambda: 0)
    lines = [
        {"class": "VERSION", "release": "3.22", "proto_major": 3},
        dict(TPV_3D, mode=2),
        TPV_3D,  # same time: gpsd still learning the cycle
        {"class": "SKY", "hdop": 0.9, "vdop": 1.2, "uSat": 9},
        {"class": "GST", "time": "2015-06-19T18:11:43.000Z", "lat": 1.0, "lon": 1.0, "alt": 2.0},
        dict(TPV_3D, time="2015-06-19T18:11:43.000Z"),
        {"class": "TPV", "mode": 1}, {"class": "TPV", "mode": 1},
    ]
    data = b"".join(json.dumps(o).encode() + b"\n" for o in lines) + b"not json\n[1]\n"
    fixes = []
    for i in range(0, len(data), 7):  # split mid-line on purpose
        fixes += src.feed_bytes(data[i:i + 7], t_rx_ns=i)
    assert [f.fix_type for f in fixes] == [GpsFixType.FIX_2D, GpsFixType.FIX_3D,
                                           GpsFixType.NO_FIX, GpsFixType.NO_FIX]
    assert fixes[0].t_mono_ns < fixes[1].t_mono_ns and fixes[1].satellites == 9
    assert fixes[1].h_acc_m == pytest.approx(math.sqrt(2)) and fixes[1].v_acc_m == 2.0
    assert src.version["release"] == "3.22"
    assert (src.stats.tpv, src.stats.tpv_same_time, src.stats.rejected) == (5, 1, 2)


# --- reconnection against an in-test TCP peer -------------------------------------------

def test_run_reconnects_after_refusal_and_disconnect_and_never_raises():
    port = free_tcp_port()
    src = GpsdSource(port=port, read_timeout_s=0.02)
    got, stop = [], threading.Event()
    th = threading.Thread(target=src.run, args=(stop, got.append), daemon=True)
    th.start()
    time.sleep(0.35)  # nobody listens yet: connection refused, backoff
    assert src.stats.connect_failures >= 2 and th.is_alive()
    watches = []
    with socket.create_server(("127.0.0.1", port)) as server:
        server.settimeout(5)
        for k in range(2):
            conn, _ = server.accept()
            with conn:
                conn.sendall(b'{"class":"VERSION","release":"test","proto_major":3}\n')
                watches.append(conn.recv(200))
                tpv = dict(TPV_3D, time=f"2015-06-19T18:11:4{k}.000Z")
                conn.sendall(json.dumps(tpv).encode() + b"\n")
                time.sleep(0.1)
            # closing: the source sees EOF, counts a disconnect and reconnects
    stop.set()
    th.join(5)
    assert not th.is_alive()
    assert len(got) == 2 and src.stats.connects == 2 and src.stats.disconnects >= 1
    assert all(w == b'?WATCH={"enable":true,"json":true}\n' for w in watches)


# --- a real gpsd, fed by gpsfake ---------------------------------------------------------

def _nmea_deg(v: str, hemi: str) -> float:
    d = int(float(v) / 100)
    deg = d + (float(v) - 100 * d) / 60.0
    return -deg if hemi in "SW" else deg


def capture_positions(path: Path) -> dict[str, tuple[float, float]]:
    """Time of day (hhmmss) -> (lat, lon) from the capture's GGA sentences."""
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        f = line.split(",")
        if len(f) > 6 and f[0][3:] == "GGA" and f[2] and f[4] and f[6] != "0":
            out[f[1][:6]] = (_nmea_deg(f[2], f[3]), _nmea_deg(f[4], f[5]))
    return out


def chk_positions(path: Path) -> dict[str, tuple[float, float]]:
    """Time of day -> (lat, lon) of the gpsd regression output's TPVs (the .chk file)."""
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith('{"class":"TPV"'):
            o = json.loads(line)
            if "lat" in o and "time" in o:
                out[o["time"][11:19].replace(":", "")] = (o["lat"], o["lon"])
    return out


def need_gpsfake() -> str:
    exe = shutil.which("gpsfake")
    if exe is None or shutil.which("gpsd") is None and not Path("/usr/sbin/gpsd").exists():
        pytest.skip("gpsfake/gpsd not installed (apt-get install -y gpsd gpsd-clients)")
    if not Path("/usr/bin/python3").exists():
        pytest.skip("gpsfake needs /usr/bin/python3 (the system python with the gps module)")
    return exe


@pytest.mark.parametrize("capture", ["gr8013-w.log", "polarx2.log"])
def test_real_gpsd_via_gpsfake_matches_capture(capture):
    exe = need_gpsfake()
    log = corpus(capture)
    port = free_tcp_port()
    env = dict(os.environ, PATH="/usr/sbin:/usr/bin:/sbin:/bin:" + os.environ.get("PATH", ""))
    # -1 once, -p a watcher of its own (its stdout: gpsd's JSON), -q quiet, -P our port,
    # -c 0.01 s between sentences. gpsfake runs under /usr/bin/python3 (its shebang).
    proc = subprocess.Popen([exe, "-1", "-p", "-q", "-P", str(port), "-c", "0.01", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    src = GpsdSource(port=port, read_timeout_s=0.05)
    got, stop = [], threading.Event()
    th = threading.Thread(target=src.run, args=(stop, got.append), daemon=True)
    th.start()
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stop.set()
        th.join(5)
        Path(f"/tmp/gpsfake-{proc.pid}.sock").unlink(missing_ok=True)
    assert proc.returncode == 0, err.decode(errors="replace")[-2000:]
    assert not th.is_alive()
    truth = capture_positions(log)
    chk = chk_positions(log.with_name(log.name + ".chk"))
    with_pos = [f for f in got if f.has_position]
    assert truth, f"{capture} has no GGA fix"
    # Every position fix matches a capture epoch to 1e-6 deg (by time of day when gpsd gave
    # a time, else any epoch: gpsd reports no time before it has seen a date), every epoch
    # that gpsd timed arrived exactly once, and gpsd's regression output (.chk) agrees.
    def near(f, pos):
        return abs(f.lat_deg - pos[0]) <= 1e-6 and abs(f.lon_deg - pos[1]) <= 1e-6

    timed = [f for f in with_pos if f.time_utc is not None]
    tods = [f.time_utc.strftime("%H%M%S") for f in timed]
    assert len(tods) == len(set(tods)) and tods == sorted(tods) and len(tods) >= 2
    assert set(tods) <= set(truth)
    assert set(tods) >= set(sorted(truth)[len(truth) - len(tods):])  # the tail: no gaps
    for f in with_pos:
        if f.time_utc is not None:
            tod = f.time_utc.strftime("%H%M%S")
            assert near(f, truth[tod]), (tod, f, truth[tod])
            if tod in chk:
                assert near(f, chk[tod])
        else:
            assert any(near(f, p) for p in truth.values()), f
        assert f.source.startswith("gpsd:/dev/")
    # gpsfake's own watcher (-p) saw the same TPV positions as we did.
    pipe = [json.loads(l) for l in out.decode(errors="replace").splitlines()
            if l.startswith('{"class":"TPV"')]
    pipe_pos = {(round(o["lat"], 9), round(o["lon"], 9)) for o in pipe if "lat" in o}
    assert {(round(f.lat_deg, 9), round(f.lon_deg, 9)) for f in with_pos} <= pipe_pos
    assert src.stats.tpv >= len(got) and src.stats.rejected == 0
    # The later epochs carry the receiver's GST 1-sigma values (epoch state works live).
    assert any(f.h_acc_m is not None for f in with_pos)
    assert src.version is not None and src.version.get("proto_major") == 3
