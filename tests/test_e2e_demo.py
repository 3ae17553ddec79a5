"""End to end: the daemon on the simulated vehicle, heard by an independent MAVLink peer.

The daemon runs as a subprocess (`companion demo`), the test listens on its own pymavlink
UDP socket, then stops the daemon with SIGTERM and reads the MCAP log back with mcap's
reader. Position and attitude are compared with the simulator's truth, which the demo
records on `/sim/truth` keyed by GPS time and boot time.
"""

import json
import math
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import REPO, assert_steady_cadence, companion_cmd, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from fusion.geodesy import geodetic_to_ned  # noqa: E402

pytestmark = pytest.mark.slow

RUN_S = 32.0  # the scenario rests 8 s, then walks; calibration takes 3 s
SETTLE_S = 12.0  # compare with truth once the navigator has had GPS for a while


def _wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("logs")
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                      "--log-dir", str(logdir), "--seed", "3"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    msgs = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < RUN_S:
            m = listener.recv_match(blocking=True, timeout=0.5)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            msgs.append((time.monotonic() - t0, m))
            assert proc.poll() is None, proc.stderr.read()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        listener.close()
    return {"msgs": msgs, "rc": proc.returncode, "out": out, "err": err, "logdir": logdir}


def _by_type(run, name):
    return [(t, m) for t, m in run["msgs"] if m.get_type() == name]


def test_daemon_exits_cleanly_on_sigterm(demo_run):
    assert demo_run["rc"] == 0, demo_run["err"]
    assert "summary" in demo_run["out"]
    status_lines = [l for l in demo_run["out"].splitlines() if l.startswith("t=")]
    assert len(status_lines) >= RUN_S - 5  # a status line each second


def test_heartbeat_from_companion_component(demo_run):
    hbs = _by_type(demo_run, "HEARTBEAT")
    assert len(hbs) >= RUN_S - 4
    for _, m in hbs:
        assert m.get_srcComponent() == 191
        assert m.type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        assert m.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID


def test_frames_are_mavlink2(demo_run):
    _, m = _by_type(demo_run, "GPS_INPUT")[-1]
    assert m.get_msgbuf()[0] == 0xFD


def test_gps_input_rate_at_least_5hz(demo_run):
    times = np.array([t for t, _ in _by_type(demo_run, "GPS_INPUT")])
    assert len(times) > 0
    steady = times[times > times[0] + 2.0]
    rate = (len(steady) - 1) / (steady[-1] - steady[0])
    assert rate >= 5.0 * 0.97, rate
    assert_steady_cadence(steady, 0.215)  # ArduPilot calls a GPS unhealthy beyond ~215 ms


def _truth(run):
    from mcap.reader import make_reader

    (path,) = list(run["logdir"].glob("*.mcap"))
    rows = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/sim/truth"]):
            rows.append(json.loads(message.data))
    assert rows
    return rows


def test_gps_input_position_within_5m_of_truth(demo_run):
    truth = _truth(demo_run)
    wk_ms = np.array([r["gps_week_ms"] for r in truth], float)
    lat = np.array([r["lat_deg"] for r in truth])
    lon = np.array([r["lon_deg"] for r in truth])
    checked = 0
    for t, m in _by_type(demo_run, "GPS_INPUT"):
        if t < SETTLE_S:
            continue
        assert m.fix_type >= 3
        assert m.time_week > 2000
        tl = np.interp(m.time_week_ms, wk_ms, lat)
        tn = np.interp(m.time_week_ms, wk_ms, lon)
        n, e, _ = geodetic_to_ned(m.lat / 1e7, m.lon / 1e7, 0.0, tl, tn, 0.0)
        assert math.hypot(n, e) < 5.0, (t, n, e)
        checked += 1
    assert checked >= 5 * (RUN_S - SETTLE_S - 3)


def test_attitude_within_5deg_of_truth(demo_run):
    truth = _truth(demo_run)
    tb = np.array([r["time_boot_ms"] for r in truth], float)
    ref = {k: np.unwrap([r[k + "_rad"] for r in truth]) for k in ("roll", "pitch", "yaw")}
    checked = 0
    for t, m in _by_type(demo_run, "ATTITUDE"):
        if t < SETTLE_S or not tb[0] <= m.time_boot_ms <= tb[-1]:
            continue
        for k in ("roll", "pitch", "yaw"):
            err = _wrap_deg(math.degrees(getattr(m, k) - np.interp(m.time_boot_ms, tb, ref[k])))
            assert abs(err) < 5.0, (t, k, err)
        checked += 1
    assert checked >= 10 * (RUN_S - SETTLE_S - 3) * 0.9


def test_mcap_has_every_channel(demo_run):
    from mcap.reader import make_reader

    (path,) = list(demo_run["logdir"].glob("*.mcap"))
    assert not list(demo_run["logdir"].glob("*.tmp"))
    counts = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # indexed, closed file
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert schema is not None and schema.encoding == "jsonschema"
    assert counts["/imu/raw"] >= 100 * (RUN_S - 2) * 0.95
    assert counts["/mag/raw"] >= 40 * (RUN_S - 2)
    assert counts["/gps/fix"] >= 5 * (RUN_S - 3)
    assert counts["/nav/state"] >= 5 * (RUN_S - 15)
    assert counts["/mavlink/out"] >= counts["/nav/state"]
    assert counts["/sim/truth"] > 0
    sent = len(demo_run["msgs"])
    assert counts["/mavlink/out"] >= sent * 0.95
