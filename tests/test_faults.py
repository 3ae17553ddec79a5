"""Fault injection on the real daemon process with the simulated vehicle (marker ``faults``).

One daemon run meets a schedule of faults through its real drivers (``companion demo
--fault KIND@START[+DUR]``): GPS garbage and unplug/replug, I2C error bursts, an IMU that
stops answering, a 100 m GPS jump, a frozen receiver, accelerometer saturation, a receiver
that switches its baud rate and back (the daemon runs with ``gps.baudrate = 0``, auto
detection, as ``--gps-baud 0``). An independent pymavlink listener records what goes on
the wire. Each case asserts that the daemon keeps running, no NaN/Inf is ever sent, the
health messages say what happened, and the log recorded before and through the faults is
readable. Separate runs cover a full disk (a file-size limit), SIGKILL followed by a
restart, MAVLink peers that go away or stop reading, and the system clock stepped forward
and back under the daemon (libfaketime on the daemon process only).
"""

import importlib.util
import inspect
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, STALL_S, assert_steady_cadence, companion_cmd, free_udp_port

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
    "gps_baud@40+8",  # 9600 -> 38400 -> 9600; 8 s: the two recoveries' texts are > 5 s apart (dedup)
]
RUN_S = 54.0


def _listen(port):
    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)


def _collect(listener, proc, seconds, t0=None):
    """(seconds since ``t0`` (default: now), message) for ``seconds``."""
    start = time.monotonic()
    msgs, t0 = [], start if t0 is None else t0
    while time.monotonic() - start < seconds:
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
                        "--gps-baud", "0", "--endpoint", f"udpout:127.0.0.1:{port}",
                        "--log-dir", str(logdir))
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


def _first(run, text, after=0.0, before=math.inf):
    return next(t for t, s in _texts(run) if s.startswith(text) and after < t < before)


def _fault_window(kind):
    """(start, duration) in seconds of the scheduled fault ``kind``."""
    (spec,) = [f for f in FAULTS if f.startswith(kind + "@")]
    start, _, dur = spec.split("@")[1].partition("+")
    return float(start), float(dur or 0)


STARTUP_SLACK_S = 3.0  # the listener's clock starts before the daemon's fault schedule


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
    # the burst itself (i2c_eio@16) is a glitch: polls retried, the FIFO read whole
    # afterwards, so no sample is lost and the IMU is never reported lost for it
    around = [d for lt, d in imu if t0 + 14.5e9 < lt < t0 + 18.5e9]
    seq = [d["seq"] for d in around]
    assert seq == list(range(seq[0], seq[0] + len(seq)))
    lost = [lt for lt, d in fault_run["log"]["/log"]
            if d["text"].startswith("IMU lost") and t0 + 15e9 < lt < t0 + 18.5e9]
    assert not lost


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
    """gps_freeze@30+3: the receiver repeats its last epoch for 3 s; the daemon drops the
    repeats as stale and says "GPS lost" after health.gps_stale_s (2 s), while the freeze
    lasts: not later (the gps_baud fault at 40 s raises its own "GPS lost")."""
    start, dur = _fault_window("gps_freeze")
    baud_start, _ = _fault_window("gps_baud")
    assert _first(fault_run, "GPS lost", after=start, before=start + dur + STARTUP_SLACK_S)
    assert start + dur + STARTUP_SLACK_S < baud_start  # the window excludes the next fault


def test_saturation_is_flagged_in_the_samples(fault_run):
    flags = [d["flags"] for _, d in fault_run["log"]["/imu/raw"]]
    assert sum(1 for f in flags if f & ImuFlags.ACCEL_SATURATED) >= 50


def _log_to_listener(run):
    """daemon log time (ns, UTC on the monotonic clock) -> listener time (s), from the GPS_INPUT
    messages both on the wire and in ``/mavlink/out`` (matched by ``time_usec``)."""
    wire = {m.time_usec: t for t, m in run["msgs"] if m.get_type() == "GPS_INPUT"}
    offsets = [wire[d["fields"]["time_usec"]] - lt / 1e9 for lt, d in run["log"]["/mavlink/out"]
               if d["name"] == "GPS_INPUT" and d["fields"]["time_usec"] in wire]
    assert len(offsets) > 100
    offset = float(np.median(offsets))
    return lambda log_ns: log_ns / 1e9 + offset


def test_gps_baud_switch_is_detected_again_and_gps_input_resumes(fault_run):
    """gps_baud@40+8: the receiver goes 9600 -> 38400 and back 8 s later; the daemon runs
    with auto baud. Its driver reads garbage, re-detects after REDETECT_AFTER_S without a
    valid sentence, trying DEFAULT_CANDIDATES in order for detect_per_baud_s each. Bound on
    the gap in fixes: REDETECT_AFTER_S + (index of the new rate) * detect_per_baud_s + 3
    epochs (the two valid sentences detection needs come within one epoch at the right
    rate; the first whole epoch after the reopen within two more) + 1 s of scheduling
    slack (CI's loaded cores; less than the 1.5 s one more candidate would take): 6.1 s to
    38400, 4.6 s back to 9600 (measured 4.8 s and 3.4 s)."""
    from drivers.baud import DEFAULT_CANDIDATES
    from drivers.gps_serial import REDETECT_AFTER_S, GpsSerialSource
    from drivers.sim.faults import GPS_BAUD_FAULT_TO
    from drivers.sim.gps_receiver import DEFAULT_BAUD

    per_baud_s = inspect.signature(GpsSerialSource).parameters["detect_per_baud_s"].default
    assert 1.0 < per_baud_s  # the 1 s slack below cannot hide a detection one candidate late
    epoch_s = 1.0 / 5.0  # the demo's receiver rate (--gps-rate default)
    log = fault_run["log"]
    fixes = [lt for lt, _ in log["/gps/fix"]]
    t0 = fixes[0]
    gaps = [(a, b) for a, b in zip(fixes, fixes[1:]) if b - a > 1e9 and a > t0 + 36e9]
    assert len(gaps) == 2, [((a - t0) / 1e9, (b - a) / 1e9) for a, b in gaps]  # away, and back
    gps_input = [(lt, d["fields"]) for lt, d in log["/mavlink/out"] if d["name"] == "GPS_INPUT"]
    texts = [(lt, d["text"]) for lt, d in log["/log"]]
    to_listener = _log_to_listener(fault_run)
    wire = _texts(fault_run)
    for (a, b), rate in zip(gaps, (GPS_BAUD_FAULT_TO, DEFAULT_BAUD)):
        gap_s = (b - a) / 1e9
        bound_s = REDETECT_AFTER_S + DEFAULT_CANDIDATES.index(rate) * per_baud_s + 3 * epoch_s + 1.0
        assert REDETECT_AFTER_S <= gap_s <= bound_s, (rate, gap_s, bound_s)
        # GPS_INPUT went on at its rate, honestly lowered once no fix was fused for 2 s ...
        during = [f["fix_type"] for lt, f in gps_input if a < lt < b]
        assert len(during) >= 0.9 * 10 * gap_s
        assert max(f["fix_type"] for lt, f in gps_input if a + 2.5e9 < lt < b) < 3
        # ... and is 3D again from the first fresh fix after the re-detection
        back = next(lt for lt, f in gps_input if lt > b and f["fix_type"] >= 3)
        assert back - b < STALL_S * 1e9  # the next GPS_INPUT (10 Hz) after the fix, unless stalled
        assert any(a < lt < b and t == "GPS lost" for lt, t in texts)
        assert any(b <= lt < b + 1e9 and t == "GPS regained" for lt, t in texts)
        la, lb = to_listener(a), to_listener(b)
        assert any(la < t < lb and s == "GPS lost" for t, s in wire), (la, lb, wire)
        assert any(lb - 0.2 < t < lb + 1.5 and s == "GPS regained" for t, s in wire), (la, lb, wire)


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
        # heartbeats go out at 1 Hz: the next one within ~1 s (3 s: CI's loaded cores)
        assert waited is not None and waited < 3.0, waited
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
    assert len(att) >= 10 * 8.0 * 0.9  # full rate
    assert_steady_cadence(att, 0.35)  # no stall


# libfaketime on the daemon process only: the wall clock moves, monotonic time, sleeps and
# condition waits stay real.
LIBFAKETIME_ENV = {
    "FAKETIME_DONT_FAKE_MONOTONIC": "1",
    # else condition waits on CLOCK_MONOTONIC (the GIL's) get deadlines in the past: a busy loop
    "FAKETIME_FORCE_MONOTONIC_FIX": "0",
    "FAKETIME_NO_CACHE": "1",  # the offset file is read at every wall-clock read: a step shows at once
}


def _libfaketime(tmp_path) -> str:
    """The preload library of PyPI's libfaketime (``.ci/run`` installs it), checked on this
    machine; skips with the reason otherwise. Debian's faketime 0.9.10 will not do: with
    monotonic time left alone it makes Python 3.11's time.sleep (clock_nanosleep on
    CLOCK_MONOTONIC with TIMER_ABSTIME) fail with EINVAL (wolfcw/libfaketime#426), and the
    MPU-9150 driver sleeps at open; the PyPI build leaves sleeps alone (FAKE_SLEEP off)."""
    spec = importlib.util.find_spec("libfaketime")  # finds, does not import
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("libfaketime (PyPI) not installed, needed to step the daemon's wall clock: "
                    "pip install --no-deps libfaketime==3.0.1 (.ci/run does)")
    lib = Path(spec.submodule_search_locations[0], "vendor", "libfaketime", "src", "libfaketime.so.1")
    if not lib.is_file():
        pytest.skip(f"libfaketime is installed without its preload library {lib}")
    offset_file = tmp_path / "probe-offset"
    offset_file.write_text("+3600s\n")
    probe = subprocess.run(
        [sys.executable, "-c", "import time; time.sleep(0.01); print(time.time() - time.monotonic())"],
        env=_faketime_env(lib, offset_file), capture_output=True, text=True, timeout=60)
    try:
        step = float(probe.stdout) - (time.time() - time.monotonic())
    except ValueError:
        step = math.nan
    if probe.returncode != 0 or not abs(step - 3600.0) < 5.0:
        pytest.skip(f"libfaketime {lib} does not step the wall clock here "
                    f"(rc {probe.returncode}, step {step:.1f} s): {probe.stderr.strip()[-300:]}")
    return str(lib)


def _faketime_env(lib, offset_file) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "FAKETIME"}  # the file decides
    preload = env.get("LD_PRELOAD")
    env.update(LIBFAKETIME_ENV, FAKETIME_TIMESTAMP_FILE=str(offset_file),
               LD_PRELOAD=f"{lib}:{preload}" if preload else str(lib))
    return env


def _set_wall_offset(offset_file: Path, spec: str) -> None:
    tmp = offset_file.with_name(offset_file.name + ".new")
    tmp.write_text(spec + "\n")
    os.replace(tmp, offset_file)  # atomic: libfaketime never reads a half-written file


def test_wall_clock_stepped_forward_and_back_changes_nothing_but_is_reported(tmp_path):
    """The system clock jumps +1 h under the running daemon, then back. Everything is timed
    on the monotonic clock, so GPS_INPUT keeps its 10 Hz (every gap as sent < 215 ms,
    ArduPilot's limit; < 300 ms as received here, with this process's own jitter), its GPS
    time does not jump, the filter does not reset, the log stays one whole,
    indexed file on one time base; and each step is said (STATUSTEXT and /log)."""
    from mavlink_bridge.link import HEALTH_TEXTS

    lib = _libfaketime(tmp_path)
    offset_file = tmp_path / "wall-offset"
    offset_file.write_text("+0\n")
    logdir = tmp_path / "log"
    port = free_udp_port()
    listener = _listen(port)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                      "--log-dir", str(logdir)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=_faketime_env(lib, offset_file),
    )
    t0 = time.monotonic()
    try:
        msgs = []
        while not any(m.get_type() == "GPS_INPUT" and m.fix_type >= 3 for _, m in msgs):
            assert time.monotonic() - t0 < 30.0, "no 3D GPS_INPUT within 30 s"
            msgs += _collect(listener, proc, 1.0, t0)
        msgs += _collect(listener, proc, 2.0, t0)
        t_fwd = time.monotonic() - t0
        _set_wall_offset(offset_file, "+3600s")
        msgs += _collect(listener, proc, 6.0, t0)  # > STATUSTEXT_DEDUP_S: both steps are sent
        t_back = time.monotonic() - t0
        _set_wall_offset(offset_file, "+0")
        msgs += _collect(listener, proc, 4.0, t0)
    finally:
        rc, out, err = _stop(proc)
        listener.close()
    assert rc == 0, err
    assert "Traceback" not in err
    for _, m in msgs:
        for k, v in m.to_dict().items():
            if isinstance(v, float):
                assert math.isfinite(v), (m.get_type(), k, v)

    gps_input = [(t, m) for t, m in msgs if m.get_type() == "GPS_INPUT" and t > t_fwd - 1.0]
    t_gi = np.array([t for t, _ in gps_input])
    span = t_gi[-1] - t_gi[0]
    assert span > t_back - t_fwd + 3.0 and len(t_gi) >= 0.9 * 10 * span
    assert_steady_cadence(t_gi, 0.3)  # as received here (our own jitter too)
    assert all(m.fix_type >= 3 for _, m in gps_input)
    gps_us = np.diff([m.time_usec for _, m in gps_input])  # GPS time, not the wall clock
    assert gps_us.min() > 0 and gps_us.max() < STALL_S * 1e6, (gps_us.min(), gps_us.max())

    text = HEALTH_TEXTS["clock_stepped"][0]
    texts = [(t, m.text) for t, m in msgs if m.get_type() == "STATUSTEXT"]
    assert any(t_fwd < t < t_fwd + 1.5 and s == text for t, s in texts), (t_fwd, texts)
    assert any(t_back < t < t_back + 1.5 and s == text for t, s in texts), (t_back, texts)
    assert not [s for _, s in texts if "lost" in s or "reset" in s], texts

    (path,) = logdir.glob("*.mcap")  # closed cleanly: renamed from .mcap.tmp
    assert not list(logdir.glob("*.tmp"))
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None  # indexed, with statistics
    log = _read(path)
    assert sum(len(v) for v in log.values()) == summary.statistics.message_count
    # as sent (the daemon's monotonic send times of the same messages, by time_usec)
    us = (gps_input[0][1].time_usec, gps_input[-1][1].time_usec)
    sent = np.array([lt for lt, d in log["/mavlink/out"]
                     if d["name"] == "GPS_INPUT" and us[0] <= d["fields"]["time_usec"] <= us[1]]) / 1e9
    assert len(sent) >= len(t_gi)
    assert_steady_cadence(sent, 0.215)
    imu = np.array([lt for lt, _ in log["/imu/raw"]])
    assert np.max(np.diff(imu)) < 0.5e9  # one time base: no 3600 s hole or overlap
    assert len(imu) >= 0.9 * 100 * (imu[-1] - imu[0]) / 1e9
    assert len([1 for _, d in log["/log"] if d["text"] == text]) == 2
    health = log["/nav/health"][-1][1]
    assert health["status"]["resets"] == 0 and health["flags"]["filter_resets"] == 0
