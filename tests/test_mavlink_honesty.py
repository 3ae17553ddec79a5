"""What the companion tells the autopilot and the ground station follows its real health:
HEARTBEAT system_status, SYS_STATUS sensor health, no satellites nor DOP carried past a
lost GPS, persistent conditions re-announced, PX4's aux global position id.

Unit tests of ``companion.health`` and the builders, then a real pymavlink peer on UDP
(the bridge ticked with synthetic time), then the daemon process on the simulated vehicle.
"""

import dataclasses
import json
import os
import subprocess
import sys
import time
from collections import Counter

import pytest

from conftest import REPO, companion_cmd, drain, free_udp_port
from conftest import make_nav_estimate as make_est
from companion.health import REANNOUNCE_S, RESET_CRITICAL_S, HealthMonitor
from drivers.samples import GpsFix, GpsFixType
from fusion.gps_input import FixMeta, estimate_from_fix
from mavlink_bridge.link import HEALTH_TEXTS
from mavlink_bridge.messages import (
    DOP_UNKNOWN,
    GpsInputIgnoreFlags as F,
    MavState,
    gps_input_fields,
    gps_raw_int_fields,
    hil_gps_fields,
    sensor_health_bits,
    sys_status_fields,
)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

S = 1_000_000_000
MS = 1_000_000


def _fed(h: HealthMonitor, t: int, imu=True, gps=True, **check_kw) -> list[str]:
    if imu:
        h.on_imu(t)
    if gps:
        h.on_position_fix(t)
    return h.check(t, **check_kw)


# --- HEARTBEAT system_status -----------------------------------------------------------------
def test_mav_state_standby_active_critical():
    h = HealthMonitor(0.5, 2.0, 0)
    assert h.mav_state(0, "calibrating", False) == MavState.STANDBY  # booting
    _fed(h, 1 * S)
    assert h.mav_state(1 * S, "calibrating", False) == MavState.STANDBY
    assert h.mav_state(1 * S, "waiting_gps", False) == MavState.STANDBY
    assert h.mav_state(1 * S, "navigating", True) == MavState.ACTIVE
    # IMU lost: CRITICAL until it is back
    h.on_position_fix(2 * S)
    assert "imu_lost" in h.check(2 * S)
    assert h.mav_state(2 * S, "navigating", True) == MavState.CRITICAL
    assert "imu_regained" in _fed(h, 3 * S)
    assert h.mav_state(3 * S, "navigating", True) == MavState.ACTIVE
    # a filter reset: CRITICAL for RESET_CRITICAL_S at least, then until a good estimate
    t = 4 * S
    assert "filter_reset" in _fed(h, t, filter_resets=1)
    h.on_estimate(make_est(attitude_valid=True))  # recovered at once: still CRITICAL a while
    assert h.mav_state(t + 1 * S, "navigating", True) == MavState.CRITICAL
    assert h.mav_state(t + int(RESET_CRITICAL_S * S), "navigating", True) == MavState.ACTIVE
    t = 10 * S
    assert "filter_reset" in _fed(h, t, filter_resets=2)
    late = t + int((RESET_CRITICAL_S + 2) * S)
    h.on_estimate(None)
    h.on_estimate(make_est(attitude_valid=False))
    assert h.mav_state(late, "navigating", True) == MavState.CRITICAL  # no good estimate yet
    h.on_estimate(make_est())
    assert h.mav_state(late, "navigating", True) == MavState.ACTIVE


def test_heartbeat_system_status_on_the_wire(peer):
    rx, bridge = peer()
    got = []
    for i, state in enumerate((MavState.STANDBY, MavState.ACTIVE, MavState.CRITICAL)):
        bridge.system_status = state
        bridge.tick(i * S, None, i * 1000)
        got += [m.system_status for m in drain(rx, timeout_s=0.3, want=1)
                if m.get_type() == "HEARTBEAT"]
    assert got == [3, 4, 5]


# --- SYS_STATUS sensor health -----------------------------------------------------------------
def test_sensor_health_bits_from_the_monitor():
    assert sensor_health_bits(imu_ok=True, gps_ok=True, mag_ok=True) == 0x27
    assert sensor_health_bits(imu_ok=True, gps_ok=False, mag_ok=True) == 0x07
    assert sensor_health_bits(imu_ok=True, gps_ok=True, mag_ok=False) == 0x23
    assert sensor_health_bits(imu_ok=False, gps_ok=True, mag_ok=True) == 0x20  # mag on the IMU
    h = HealthMonitor(0.5, 2.0, 0)
    _fed(h, 1 * S)
    assert h.sensor_health() == 0x27
    _fed(h, 2 * S, mag_inconsistent=True)
    assert h.sensor_health() == 0x23
    _fed(h, 3 * S, mag_disturbed=True)
    assert h.sensor_health() == 0x23
    _fed(h, 4 * S)
    assert h.sensor_health() == 0x27
    # given health wins over the estimate's flags; present and enabled stay all four
    f = sys_status_fields(make_est(), sensors_health=0x23)
    assert f["onboard_control_sensors_health"] == 0x23
    assert f["onboard_control_sensors_present"] == f["onboard_control_sensors_enabled"] == 0x27


def test_sys_status_health_on_the_wire(peer):
    rx, bridge = peer(profile="standalone")
    bridge.sensors_health = sensor_health_bits(imu_ok=True, gps_ok=False, mag_ok=False)
    bridge.tick(1 * S, make_est(), 1000)
    st = [m for m in drain(rx, want=5) if m.get_type() == "SYS_STATUS"]
    assert st and st[0].onboard_control_sensors_health == 0x03
    assert st[0].onboard_control_sensors_present == 0x27


# --- satellites and DOP once the GPS is lost ----------------------------------------------------
def _fix(t_ns, sats=11, hdop=0.8, vdop=1.2):
    return GpsFix(t_mono_ns=t_ns, time_utc=None, fix_type=GpsFixType.FIX_3D, lat_deg=37.0, lon_deg=127.0,
                  alt_msl_m=30.0, satellites=sats, hdop=hdop, vdop=vdop)


def test_fix_meta_quality_is_zero_and_unknown_once_stale():
    m = FixMeta()
    assert m.quality_at(0, 2.0) == (None, None, None)  # no fix yet: unknown
    m.observe(_fix(1 * S))
    assert m.quality_at(2 * S, 2.0) == (11, 0.8, 1.2)
    assert m.quality_at(3 * S, 2.0) == (11, 0.8, 1.2)
    assert m.quality_at(3 * S + 1, 2.0) == (0, None, None)
    # the GPS-only estimate (IMU lost) too
    assert estimate_from_fix(_fix(1 * S), 2 * S, m, stale_s=2.0).satellites == 11
    e = estimate_from_fix(_fix(1 * S), 4 * S, m, stale_s=2.0)
    assert (e.satellites, e.hdop, e.vdop) == (0, None, None)
    assert e.fix_type == GpsFixType.NO_FIX and e.dead_reckoning  # a held position, no fix


def test_gps_lost_messages_say_no_satellites_and_unknown_dop():
    lost = make_est(satellites=0, hdop=None, vdop=None, fix_type=2, dead_reckoning=True)
    f = gps_input_fields(lost)
    assert f["satellites_visible"] == 0
    assert f["hdop"] == f["vdop"] == pytest.approx(DOP_UNKNOWN)
    # bits clear: AP_GPS_MAV.cpp writes hdop/vdop only then (a set bit keeps the last one)
    assert not f["ignore_flags"] & (F.HDOP | F.VDOP)
    g = gps_raw_int_fields(lost)
    assert (g["satellites_visible"], g["eph"], g["epv"]) == (0, 65535, 65535)
    assert hil_gps_fields(lost)["satellites_visible"] == 0
    # a receiver that is there: unchanged policy (known DOP sent)
    assert gps_input_fields(make_est())["hdop"] == pytest.approx(0.7)


# --- re-announced persistent conditions ------------------------------------------------------------
def test_persistent_conditions_reannounced_past_the_dedup_window(peer):
    """calibration missing and GPS lost, over 70 s of synthetic time, with a de-duplication
    window longer than the re-announcement period: each is sent at t=0/30/60 s."""
    rx, bridge = peer(statustext_dedup_s=REANNOUNCE_S * 2)
    h = HealthMonitor(0.5, 2.0, 0)
    h.calibration_missing = True
    bridge.health_event("calibration_missing", 0)
    h.announced("calibration_missing", 0)
    texts = []
    t = 0
    while t <= 70 * S:
        h.on_imu(t)
        for e in h.check(t):
            bridge.health_event(e, t)
        for e in h.reannounce(t):
            assert bridge.health_event(e, t, repeat=True)
        sent = bridge.tick(t, None, t // MS)
        texts += [(t / S, f["text"]) for n, f in sent if n == "STATUSTEXT"]
        t += 100 * MS
    drain(rx, timeout_s=0.2)
    cal = [round(t) for t, x in texts if x == HEALTH_TEXTS["calibration_missing"][0]]
    lost = [round(t) for t, x in texts if x == HEALTH_TEXTS["gps_lost"][0]]
    assert cal == [0, 30, 60]
    assert lost == [2, 32, 62]  # raised after the 2 s staleness limit, then every 30 s
    assert bridge.statustext_stats["deduplicated"] == 0


def test_reannouncement_stops_when_the_condition_ends():
    h = HealthMonitor(0.5, 2.0, 0)
    _fed(h, 1 * S)
    h.on_imu(5 * S)
    assert h.check(5 * S) == ["gps_lost"]
    assert h.reannounce(6 * S) == []
    assert h.reannounce(35 * S) == ["gps_lost"]
    assert h.reannounce(40 * S) == []
    assert "gps_regained" in _fed(h, 41 * S)
    assert h.reannounce(100 * S) == []
    _fed(h, 101 * S, logging_ok=False, mag_inconsistent=True, mag_disturbed=True)
    assert set(h.active_conditions()) == {"logging_stopped", "mag_inconsistent",
                                          "magnetic_disturbance"}
    assert set(h.reannounce(131 * S)) == {"logging_stopped", "mag_inconsistent",
                                          "magnetic_disturbance"}


# --- the daemon process ------------------------------------------------------------------------
def _listen(cmd, run_s: float, port: int, cwd=REPO):
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    msgs = []
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < run_s + 20:
            m = rx.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() != "BAD_DATA":
                msgs.append((time.monotonic() - t0, m))
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
    assert proc.returncode == 0, err[-3000:]
    return msgs, out


@pytest.mark.slow
def test_daemon_heartbeat_follows_health_and_gps_unplug_zeroes_satellites(tmp_path):
    port = free_udp_port()
    # back at 13 s; "GPS regained" waits for the reopen backoff (up to 2 s after a 5 s
    # unplug), a fix and the health check: 20 s leaves room on a loaded machine (16 s left 3)
    msgs, out = _listen(companion_cmd("demo", "--duration", "20", "--endpoint",
                                      f"udpout:127.0.0.1:{port}", "--no-log",
                                      "--fault", "gps_unplug@8+5"), 20, port)
    hb = [m.system_status for _, m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb[0] == MavState.STANDBY  # calibrating at start
    assert MavState.ACTIVE in hb
    first_active = hb.index(MavState.ACTIVE)
    assert all(s == MavState.STANDBY for s in hb[:first_active])
    gi = [m for _, m in msgs if m.get_type() == "GPS_INPUT"]
    sats = Counter(m.satellites_visible for m in gi)
    assert sats[0] > 10, sats  # during the unplug
    assert any(m.satellites_visible >= 6 for m in gi)
    for m in gi:
        if m.satellites_visible == 0:
            assert m.hdop == pytest.approx(DOP_UNKNOWN) and m.fix_type <= 2
            assert not m.ignore_flags & F.HDOP
    texts = [m.text for _, m in msgs if m.get_type() == "STATUSTEXT"]
    assert "calibration missing" in texts and "GPS lost" in texts and "GPS regained" in texts
    assert "GPS_INPUT=" in out


@pytest.mark.slow
def test_daemon_px4_profile_aux_global_position_and_status_line(tmp_path):
    port = free_udp_port()
    cfg = tmp_path / "px4.toml"
    cfg.write_text(f"""version = 1
[imu]
backend = "sim"
[gps]
backend = "sim"
[fusion]
calibration_file = ""
[mavlink]
profile = "px4"
endpoints = ["udpout:127.0.0.1:{port}"]
[log]
enabled = false
""")
    msgs, out = _listen(companion_cmd("run", "--config", str(cfg), "--duration", "9"), 9, port)
    names = Counter(m.get_type() for _, m in msgs)
    assert names["HIL_GPS"] > 20 and names["GLOBAL_POSITION_SENSOR"] > 20, names
    assert {m.id for _, m in msgs if m.get_type() == "GLOBAL_POSITION_SENSOR"} == {1}
    lines = [ln for ln in out.splitlines() if ln.startswith("t=")]
    assert lines and all("GPS_INPUT=" not in ln for ln in lines)
    rates = [int(ln.split("HIL_GPS=")[1].split("Hz")[0]) for ln in lines[3:]]
    assert rates and max(rates) >= 8, lines[-3:]


@pytest.mark.slow
def test_daemon_standalone_sys_status_and_heartbeat_from_the_health_monitor(tmp_path):
    port = free_udp_port()
    cfg = tmp_path / "standalone.toml"
    cfg.write_text(f"""version = 1
[imu]
backend = "sim"
[gps]
backend = "sim"
[fusion]
calibration_file = ""
[mavlink]
profile = "standalone"
endpoints = ["udpout:127.0.0.1:{port}"]
[log]
enabled = false
""")
    msgs, out = _listen(companion_cmd("run", "--config", str(cfg), "--duration", "8"), 8, port)
    hb = [m.system_status for _, m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb[0] == MavState.STANDBY and hb[-1] == MavState.ACTIVE, hb
    health = [m.onboard_control_sensors_health for _, m in msgs if m.get_type() == "SYS_STATUS"]
    assert health[-1] == 0x27, health  # gyro, accel, mag, GPS all delivering
    texts = [m.text for _, m in msgs if m.get_type() == "STATUSTEXT"]
    assert "calibration missing" in texts
    assert "GLOBAL_POSITION_INT=" in out


def test_daemon_reannounces_calibration_missing(tmp_path, monkeypatch):
    """The daemon in this process on the simulated vehicle, the period shortened to 2 s:
    "calibration missing" goes out at start and again every period, each one recorded."""
    from companion import cli, health
    from companion.config import Config
    from companion.daemon import Daemon
    from companion.logtools import iter_messages_robust

    monkeypatch.setattr(health, "REANNOUNCE_S", 2.0)
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    base = Config()
    cfg = dataclasses.replace(
        base,
        imu=dataclasses.replace(base.imu, backend="sim"),
        gps=dataclasses.replace(base.gps, backend="sim", baudrate=115200),
        fusion=dataclasses.replace(base.fusion, calibration_file="", gps_latency_s=0.0),
        mavlink=dataclasses.replace(base.mavlink, endpoints=[f"udpout:127.0.0.1:{port}"]),
        log=dataclasses.replace(base.log, dir=str(tmp_path)))
    sim = cli._make_sim(cfg, gps_link_path=str(tmp_path / "gps0"))
    sim.start()
    try:
        switch_interval = sys.getswitchinterval()
        summary = Daemon(cfg, sim_vehicle=sim).run(duration_s=7.0)
        assert sys.getswitchinterval() == switch_interval  # the run's 1 ms, restored
    finally:
        sim.stop()
    texts = [m.text for m in drain(rx, timeout_s=0.5) if m.get_type() == "STATUSTEXT"]
    rx.close()
    assert texts.count("calibration missing") >= 3, texts  # 0, 2, 4, 6 s
    assert summary.sent["STATUSTEXT"] == len(texts)
    logs = [json.loads(m.data)["text"] for ch, m in iter_messages_robust(summary.log_path)
            if ch.topic == "/log"]
    assert logs.count("calibration missing (still)") == texts.count("calibration missing") - 1
