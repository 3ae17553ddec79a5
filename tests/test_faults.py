"""Fault injection on the real daemon process with the simulated vehicle (marker ``faults``).

One daemon run meets a schedule of faults through its real drivers (``companion demo
--fault KIND@START[+DUR]``): GPS garbage and unplug/replug, I2C error bursts, an IMU that
stops answering, a 100 m GPS jump, a frozen receiver, accelerometer saturation. An
independent pymavlink listener records what goes on the wire. Each case asserts that the
daemon keeps running, no NaN/Inf is ever sent, the health messages say what happened, and
the log recorded before and through the faults is readable. Separate runs cover a full
disk (a file-size limit) and SIGKILL followed by a restart.
"""

import json
import math
import os
import resource
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import REPO, companion_cmd, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from drivers.samples import ImuFlags  # noqa: E402
from fusion.geodesy import geodetic_to_ned  # noqa: E402

pytestmark = pytest.mark.faults

FAULTS = [
    "gps_garbage@9",
    "gps_unplug@11+3",
    "i2c_eio@16",
    "imu_unresponsive@19+2.5",
    "gps_jump@24+4",
    "gps_freeze@30+3",
    "imu_saturate@35+1",
]
RUN_S = 40.0


def _listen(port):
    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)


def _collect(listener, proc, seconds):
    msgs, t0 = [], time.monotonic()
    while time.monotonic() - t0 < seconds:
        m = listener.recv_match(blocking=True, timeout=0.5)
        if m is not None and m.get_type() != "BAD_DATA":
            msgs.append((time.monotonic() - t0, m))
        assert proc.poll() is None, "the daemon died: " + proc.stderr.read()
    return msgs


def _stop(proc):
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    return proc.returncode, out, err


def _read(path, topics=None):
    out = {}
    for topic, log_time, data in _messages(path, topics):
        out.setdefault(topic, []).append((log_time, json.loads(data)))
    return out


def _messages(path, topics):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=topics):
            yield channel.topic, message.log_time, message.data


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("faults")
    port = free_udp_port()
    listener = _listen(port)
    cmd = companion_cmd("demo", "--duration", "600", "--profile", "robust", "--seed", "5",
                        "--endpoint", f"udpout:127.0.0.1:{port}", "--log-dir", str(logdir))
    for f in FAULTS:
        cmd += ["--fault", f]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        msgs = _collect(listener, proc, RUN_S)
    finally:
        rc, out, err = _stop(proc)
        listener.close()
    (path,) = logdir.glob("*.mcap")
    return {"msgs": msgs, "rc": rc, "out": out, "err": err, "log": _read(path)}


def _texts(run):
    return [(t, m.text) for t, m in run["msgs"] if m.get_type() == "STATUSTEXT"]


def _first(run, text, after=0.0):
    return next(t for t, s in _texts(run) if s.startswith(text) and t > after)


def test_daemon_survives_every_fault_and_exits_cleanly(fault_run):
    assert fault_run["rc"] == 0, fault_run["err"]
    assert "Traceback" not in fault_run["err"]
    hb = [t for t, m in fault_run["msgs"] if m.get_type() == "HEARTBEAT"]
    assert len(hb) >= RUN_S - 4 and np.max(np.diff(hb)) < 2.5  # never stalled


def test_nothing_non_finite_ever_on_the_wire(fault_run):
    for _, m in fault_run["msgs"]:
        for k, v in m.to_dict().items():
            if isinstance(v, float):
                assert math.isfinite(v), (m.get_type(), k, v)


def test_gps_unplug_reported_and_recovered_without_restart(fault_run):
    lost = _first(fault_run, "GPS lost")
    back = _first(fault_run, "GPS regained", after=lost)
    assert back - lost < 10.0
    fixes = fault_run["log"]["/gps/fix"]
    t_back = max(lt for lt, _ in fixes)  # fixes keep arriving to the end
    assert len([1 for lt, _ in fixes if lt > fixes[0][0] + 30e9]) > 10 and t_back > fixes[0][0] + 35e9


def test_imu_stopped_answering_stops_attitude_then_resumes(fault_run):
    lost = _first(fault_run, "IMU lost")
    back = _first(fault_run, "IMU regained", after=lost)
    att = [t for t, m in fault_run["msgs"] if m.get_type() == "ATTITUDE"]
    inside = [t for t in att if lost + 0.3 < t < back - 0.3]
    assert not inside, "ATTITUDE published while the IMU was lost"
    assert len([t for t in att if back < t < back + 3.0]) >= 15  # resumed at ~10 Hz
    gps_input = [t for t, m in fault_run["msgs"] if m.get_type() == "GPS_INPUT"]
    assert any(lost < t < back for t in gps_input)  # position kept going


def test_i2c_error_burst_does_not_stop_the_imu_stream(fault_run):
    imu = fault_run["log"]["/imu/raw"]
    t0 = imu[0][0]
    after = [lt for lt, _ in imu if t0 + 22e9 < lt < t0 + 34e9]  # after both IMU faults
    assert len(after) >= 0.9 * 100 * 12


def test_gps_jump_of_100m_is_gated_not_followed(fault_run):
    truth = fault_run["log"]["/sim/truth"]
    wk = np.array([d["gps_week_ms"] for _, d in truth], float)
    lat = np.array([d["lat_deg"] for _, d in truth])
    lon = np.array([d["lon_deg"] for _, d in truth])
    fixes = fault_run["log"]["/gps/fix"]
    jumped = 0
    for t, m in fault_run["msgs"]:
        if m.get_type() != "GPS_INPUT" or m.time_week_ms < wk[0] or m.time_week_ms > wk[-1]:
            continue
        n, e, _ = geodetic_to_ned(m.lat / 1e7, m.lon / 1e7, 0.0,
                                  np.interp(m.time_week_ms, wk, lat), np.interp(m.time_week_ms, wk, lon), 0.0)
        assert math.hypot(n, e) < 25.0, (t, n, e)
    # and the receiver really was 100 m off for a while
    for _, f in fixes:
        if f["lat_deg"] is None:
            continue
        n, _, _ = geodetic_to_ned(f["lat_deg"], f["lon_deg"], 0.0, lat[0], lon[0], 0.0)
        jumped += n > 80.0
    assert jumped >= 10


def test_frozen_receiver_is_reported_lost(fault_run):
    unplug_back = _first(fault_run, "GPS regained")
    assert _first(fault_run, "GPS lost", after=unplug_back + 5.0)


def test_saturation_is_flagged_in_the_samples(fault_run):
    flags = [d["flags"] for _, d in fault_run["log"]["/imu/raw"]]
    assert sum(1 for f in flags if f & ImuFlags.ACCEL_SATURATED) >= 50


def test_log_through_the_faults_is_whole(fault_run):
    log = fault_run["log"]
    for topic in ("/imu/raw", "/mag/raw", "/gps/fix", "/nav/state", "/mavlink/out", "/log"):
        assert log.get(topic), topic
    texts = [d["text"] for _, d in log["/log"]]
    assert any("GPS lost" in t for t in texts) and any("IMU lost" in t for t in texts)


def _limit_file_size(limit_bytes):
    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return preexec


def test_disk_full_stops_logging_not_navigation(tmp_path):
    port = free_udp_port()
    listener = _listen(port)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                      "--log-dir", str(tmp_path)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_limit_file_size(300_000),
    )
    try:
        msgs = _collect(listener, proc, 22.0)
    finally:
        rc, out, err = _stop(proc)
        listener.close()
    assert rc == 0, err
    stopped = [t for t, m in msgs if m.get_type() == "STATUSTEXT" and m.text.startswith("logging stopped")]
    assert stopped, "no STATUSTEXT about logging"
    gps_input = [t for t, m in msgs if m.get_type() == "GPS_INPUT"]
    assert len([t for t in gps_input if t > stopped[0] + 1.0]) >= 5 * (msgs[-1][0] - stopped[0] - 2.0)
    assert "logging stopped" in err
    # what was recorded before the disk filled is still readable
    from companion.logtools import salvage

    (path,) = list(tmp_path.glob("*.mcap*"))
    rep = salvage(path, tmp_path / "rescued.mcap")
    assert rep.total_messages > 1000


def test_sigkill_then_restart_keeps_the_old_log_and_navigates_again(tmp_path):
    port = free_udp_port()
    listener = _listen(port)
    cmd = companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                        "--log-dir", str(tmp_path))
    first = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _collect(listener, first, 8.0)
    finally:
        first.kill()  # what a supervisor sees after a crash
        first.communicate(timeout=30)
    (killed,) = list(tmp_path.glob("*.mcap.tmp"))
    time.sleep(1.1)  # a new log name (second resolution)
    second = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        msgs = _collect(listener, second, 14.0)
    finally:
        rc, _, err = _stop(second)
        listener.close()
    assert rc == 0, err
    assert any(m.get_type() == "GPS_INPUT" and m.fix_type >= 3 for _, m in msgs)
    from companion.logtools import salvage

    assert salvage(killed, tmp_path / "rescued.mcap").total_messages > 100
    assert len(list(tmp_path.glob("companion-*.mcap"))) == 1  # the second, closed cleanly


def test_mavlink_peer_gone_and_back_and_a_slow_peer_on_the_daemon(tmp_path):
    """A TCP GCS that disconnects and comes back is served again within 2 s; a TCP peer
    that stops reading (its socket buffer full) never slows the UDP endpoint."""
    import socket as so

    from conftest import free_tcp_port

    udp, tcp = free_udp_port(), free_tcp_port()
    listener = _listen(udp)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{udp}",
                      "--endpoint", f"tcpin:127.0.0.1:{tcp}", "--log-dir", str(tmp_path)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )

    def tcp_peer():
        for _ in range(50):
            try:
                return mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=251)
            except OSError:
                time.sleep(0.2)
        raise AssertionError("daemon's TCP server never accepted")

    def first_heartbeat(conn, timeout_s):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None:
                return time.monotonic() - t0
        return None

    try:
        _collect(listener, proc, 6.0)
        gcs = tcp_peer()
        assert first_heartbeat(gcs, 3.0) is not None
        gcs.close()  # the GCS goes away...
        _collect(listener, proc, 3.0)
        gcs = tcp_peer()  # ...and comes back
        waited = first_heartbeat(gcs, 5.0)
        assert waited is not None and waited < 2.0, waited
        gcs.close()
        slow = so.create_connection(("127.0.0.1", tcp))  # connects, never reads
        slow.setsockopt(so.SOL_SOCKET, so.SO_RCVBUF, 4096)
        msgs = _collect(listener, proc, 8.0)
        slow.close()
    finally:
        rc, out, err = _stop(proc)
        listener.close()
    assert rc == 0, err
    att = [t for t, m in msgs if m.get_type() == "ATTITUDE"]
    assert len(att) >= 10 * 8.0 * 0.9 and np.max(np.diff(att)) < 0.35  # full rate, no stall
