"""Profiles (ardupilot / px4 / standalone), STATUSTEXT, incoming traffic, GPS time order.

Every message is decoded by an independent pymavlink connection on a real socket and each
field compared with the estimate that produced it.
"""

import math
import time
from collections import Counter
from datetime import timedelta

import pytest

from conftest import NAV_T0_UTC as T0
from conftest import assert_fields_equal, drain, free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.link import HEALTH_TEXTS, MavlinkBridge, MavlinkEndpoint
from mavlink_bridge.messages import (
    GpsInputIgnoreFlags as F,
    global_position_int_fields,
    global_position_sensor_fields,
    gps_input_fields,
    gps_raw_int_fields,
    hil_gps_fields,
    sys_status_fields,
)
from pymavlink import mavutil

MS = 1_000_000


# --- builders: every field by hand ---------------------------------------------------------
def test_hil_gps_every_field():
    f = hil_gps_fields(make_est(), gps_id=1)
    assert f == {
        "time_usec": int(T0.timestamp()) * 1_000_000 + 250_000,
        "fix_type": 3, "lat": -338567844, "lon": 1512152967, "alt": 12250,
        "eph": 120,  # per axis: max(0.9, 1.2) m -> cm (PX4: eph * 1e-2 = m, each axis's sigma)
        "epv": 200, "vel": 500, "vn": 300, "ve": 400, "vd": -50,
        "cog": 5313,  # atan2(4, 3) = 53.13 deg
        "satellites_visible": 12, "id": 1, "yaw": 13500,
    }


def test_hil_gps_unknowns_and_dead_reckoning():
    f = hil_gps_fields(make_est(fix_type=1, dead_reckoning=True, vel_ned_m_s=(0.1, 0.0, 0.0),
                                pos_std_ned_m=(0.0, 0.0, 0.0), satellites=None,
                                heading_valid=False, time_utc=None))
    assert f["fix_type"] == 1  # the estimate's degraded fix, not raised
    assert (f["eph"], f["epv"], f["vel"], f["cog"]) == (65535, 65535, 65535, 65535)
    assert (f["satellites_visible"], f["yaw"], f["time_usec"]) == (255, 0, 0)
    f = hil_gps_fields(make_est(vel_ned_m_s=(0.2, 0.1, 0.0), pos_std_ned_m=(1e4, 1e4, 1e4)))
    assert f["cog"] == 65535  # too slow for a course
    assert f["eph"] == f["epv"] == 65534  # huge, but not "unknown"
    f = hil_gps_fields(make_est(vel_ned_m_s=(-1.0, -1e-9, 400.0)))
    assert f["cog"] == 18000 and f["vd"] == 32767
    assert hil_gps_fields(make_est(vel_ned_m_s=(1.0, -1e-7, 0)))["cog"] == 0  # never 36000


def test_global_position_sensor_fields():
    f = global_position_sensor_fields(make_est(), sensor_id=2, processing_time_us=1500)
    assert f["id"] == 2 and f["source"] == 6 and f["flags"] == 0
    assert (f["lat"], f["lon"], f["alt"]) == (-338567844, 1512152967, 12.25)
    assert math.isnan(f["alt_ellipsoid"])
    assert f["eph"] == pytest.approx(1.2) and f["epv"] == 2.0  # per-axis sigma, as EKF2 reads it
    assert f["processing_time"] == 1500
    assert f["time_usec"] == int(T0.timestamp()) * 1_000_000 + 250_000 + 1500
    f = global_position_sensor_fields(make_est(fix_type=1, dead_reckoning=True))
    assert f["flags"] == 1 and f["lat"] == 2**31 - 1 and math.isnan(f["alt"])


def test_global_position_int_fields():
    f = global_position_int_fields(make_est(alt_msl_m=15.5), 4321, home_alt_msl_m=12.25)
    assert f == {"time_boot_ms": 4321, "lat": -338567844, "lon": 1512152967, "alt": 15500,
                 "relative_alt": 3250, "vx": 300, "vy": 400, "vz": -50, "hdg": 13500}
    assert global_position_int_fields(make_est(), 0, None)["relative_alt"] == 0
    assert global_position_int_fields(make_est(heading_valid=False), 0, 0.0)["hdg"] == 65535
    assert global_position_int_fields(make_est(yaw_rad=0.0), 0, 0.0)["hdg"] == 0
    assert global_position_int_fields(make_est(yaw_rad=-1e-6), 0, 0.0)["hdg"] == 0


def test_gps_raw_int_fields_follow_common_xml():
    f = gps_raw_int_fields(make_est())
    assert f == {
        "time_usec": int(T0.timestamp()) * 1_000_000 + 250_000, "fix_type": 3,
        "lat": -338567844, "lon": 1512152967, "alt": 12250,
        "eph": 70, "epv": 110,  # HDOP/VDOP * 100 (common.xml), not cm
        "vel": 500, "cog": 5313, "satellites_visible": 12, "alt_ellipsoid": 0,
        "h_acc": 1500, "v_acc": 2000, "vel_acc": 300, "hdg_acc": 0, "yaw": 13500,
    }
    f = gps_raw_int_fields(make_est(hdop=None, vdop=None, heading_valid=False, fix_type=1))
    assert (f["eph"], f["epv"], f["yaw"], f["fix_type"], f["vel"]) == (65535,) * 3 + (1, 65535)


def test_sys_status_bits():
    f = sys_status_fields(make_est(), load_permille=250, errors_comm=3)
    assert f["onboard_control_sensors_present"] == f["onboard_control_sensors_enabled"] == 0x27
    assert f["onboard_control_sensors_health"] == 0x27
    assert (f["voltage_battery"], f["current_battery"], f["battery_remaining"]) == (65535, -1, -1)
    assert (f["load"], f["errors_comm"]) == (250, 3)
    f = sys_status_fields(make_est(fix_type=2, dead_reckoning=True, heading_valid=False))
    assert f["onboard_control_sensors_health"] == 0x03  # gyro + accel only
    assert sys_status_fields(None)["onboard_control_sensors_health"] == 0


def test_dead_reckoning_fix_type_passed_through_everywhere():
    est = make_est(fix_type=2, dead_reckoning=True)
    assert gps_input_fields(est)["fix_type"] == 2
    assert gps_input_fields(est)["ignore_flags"] & F.VEL_VERT
    assert hil_gps_fields(est)["fix_type"] == 2
    assert gps_raw_int_fields(est)["fix_type"] == 2


# --- on the wire ---------------------------------------------------------------------------
def test_px4_profile_hil_gps_and_global_position_sensor_on_the_wire(peer):
    rx, bridge = peer(profile="px4")  # GLOBAL_POSITION_SENSOR on by default, id 1
    est = make_est(t_mono_ns=4_990 * MS)
    sent = dict(bridge.tick(5_000 * MS, est, 100))
    assert set(sent) == {"HEARTBEAT", "HIL_GPS", "GLOBAL_POSITION_SENSOR"}
    msgs = {m.get_type(): m for m in drain(rx, want=3)}
    assert set(msgs) == set(sent)
    assert_fields_equal(msgs["HIL_GPS"].to_dict(), hil_gps_fields(est))
    gps = global_position_sensor_fields(est, 1, 10_000)
    assert sent["GLOBAL_POSITION_SENSOR"] == pytest.approx(gps, nan_ok=True)
    assert_fields_equal(msgs["GLOBAL_POSITION_SENSOR"].to_dict(), gps)
    assert msgs["GLOBAL_POSITION_SENSOR"].id == 1  # PX4: EKF2_AGP0_ID = 1 (0 = slot disabled)
    assert (msgs["HEARTBEAT"].get_srcComponent(), msgs["HEARTBEAT"].autopilot) == (191, 8)
    assert bridge.position_message == "HIL_GPS"


def test_px4_aux_global_position_id_configurable_and_zero_means_off(peer):
    rx, bridge = peer(profile="px4", aux_global_position_id=3, gps_id=0)
    est = make_est(t_mono_ns=4_990 * MS)
    sent = dict(bridge.tick(5_000 * MS, est, 100))
    assert sent["GLOBAL_POSITION_SENSOR"]["id"] == 3 and sent["HIL_GPS"]["id"] == 0
    rx2, off = peer(profile="px4", aux_global_position_id=0)
    assert set(dict(off.tick(5_000 * MS, est, 100))) == {"HEARTBEAT", "HIL_GPS"}
    with pytest.raises(ValueError):
        MavlinkBridge([], profile="px4", aux_global_position_id=256)


def test_standalone_profile_is_a_vehicle(peer):
    rx, bridge = peer(profile="standalone", system_id=42)
    bridge.tick(1_000 * MS, make_est(alt_msl_m=100.0), 10)  # first 3D fix: home altitude
    drain(rx, timeout_s=0.2)
    est = make_est(alt_msl_m=101.5)
    sent = dict(bridge.tick(3_000 * MS, est, 2010))
    assert set(sent) == {"HEARTBEAT", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ATTITUDE",
                         "SYS_STATUS"}
    msgs = {m.get_type(): m for m in drain(rx, want=5)}
    for m in msgs.values():
        assert (m.get_srcSystem(), m.get_srcComponent()) == (42, 1)
    hb = msgs["HEARTBEAT"]
    assert (hb.type, hb.autopilot) == (10, 0)  # MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_GENERIC
    gpi = msgs["GLOBAL_POSITION_INT"].to_dict()
    assert gpi["relative_alt"] == 1500 and gpi["alt"] == 101_500
    assert_fields_equal(gpi, global_position_int_fields(est, 2010, 100.0))
    assert_fields_equal(msgs["GPS_RAW_INT"].to_dict(), gps_raw_int_fields(est))
    assert_fields_equal(msgs["SYS_STATUS"].to_dict(), sys_status_fields(est))


def test_vehicle_type_configurable(peer):
    rx, bridge = peer(profile="standalone", vehicle_type=2)
    bridge.tick(0, None, 0)
    hb = [m for m in drain(rx, want=2) if m.get_type() == "HEARTBEAT"][0]
    assert hb.type == 2


def test_rates_measured_by_receivers_in_real_time():
    """3 s of real time, bridge ticked at 100 Hz: 5 and 10 Hz within 10 % at the receivers."""
    setups = []
    for profile in ("ardupilot", "px4", "standalone"):
        port = free_udp_port()
        rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")], profile=profile)
        setups.append((profile, rx, bridge))
    arrivals = {p: {} for p, _, _ in setups}
    est = make_est()
    t_start = time.monotonic()
    duration = 3.0
    k = 0
    while (now := time.monotonic()) - t_start < duration:
        for profile, rx, bridge in setups:
            bridge.tick(time.monotonic_ns(), est, int((now - t_start) * 1000))
            while (m := rx.recv_match(blocking=False)) is not None:
                arrivals[profile].setdefault(m.get_type(), []).append(time.monotonic())
        k += 1
        time.sleep(max(0.0, t_start + k * 0.01 - time.monotonic()))
    elapsed = time.monotonic() - t_start
    for profile, rx, bridge in setups:
        for m in drain(rx, timeout_s=0.1):
            arrivals[profile].setdefault(m.get_type(), []).append(time.monotonic())
        bridge.close()
        rx.close()
    expect = {"ardupilot": {"GPS_INPUT": 5, "ATTITUDE": 10},
              "px4": {"HIL_GPS": 5},
              "standalone": {"GLOBAL_POSITION_INT": 5, "GPS_RAW_INT": 5, "ATTITUDE": 10}}
    for profile, rates in expect.items():
        for name, hz in rates.items():
            n = len(arrivals[profile][name])
            # evenly spaced from t=0: floor(elapsed*hz)+1 sends in the run
            assert abs(n - (elapsed * hz + 1)) <= 0.1 * elapsed * hz, (profile, name, n, elapsed)
            times = arrivals[profile][name]
            measured = (len(times) - 1) / (times[-1] - times[0])
            assert measured == pytest.approx(hz, rel=0.10), (profile, name, measured)
        assert 3 <= len(arrivals[profile]["HEARTBEAT"]) <= 5


# --- GPS time monotonic ----------------------------------------------------------------------
def test_gps_input_time_never_goes_backwards(peer):
    rx, bridge = peer()
    times = [T0, T0 + timedelta(seconds=0.2), T0 + timedelta(seconds=0.1),  # back: skipped
             T0 + timedelta(seconds=0.2),  # equal to last sent: passes
             None,  # unknown after known: would be 0/0, i.e. back: skipped
             T0 + timedelta(seconds=0.6)]
    out = []
    for i, t in enumerate(times):
        sent = dict(bridge.tick(i * 200 * MS, make_est(time_utc=t), i * 200))
        if "GPS_INPUT" in sent:
            out.append((sent["GPS_INPUT"]["time_week"], sent["GPS_INPUT"]["time_week_ms"]))
    assert len(out) == 4 and out == sorted(out)
    assert bridge.gps_time_skipped == 2 and bridge.stats["gps_time_skipped"]["GPS_INPUT"] == 2
    got = [(m.time_week, m.time_week_ms) for m in drain(rx) if m.get_type() == "GPS_INPUT"]
    assert got == out


def test_hil_gps_time_guard_and_optional_resync(peer):
    rx, bridge = peer(profile="px4", gps_time_resync_s=1.0)
    sent = [dict(bridge.tick(i * 200 * MS, make_est(time_utc=T0 - timedelta(seconds=i if i else 0)
                                                    if i else T0 + timedelta(hours=1)), 0))
            for i in range(10)]
    hil = [s["HIL_GPS"]["time_usec"] for s in sent if "HIL_GPS" in s]
    # first at T0+1h, then 5 skipped (1 s behind), then resynced once, then strictly by guard
    assert bridge.stats["gps_time_resyncs"]["HIL_GPS"] == 1
    assert bridge.stats["gps_time_skipped"]["HIL_GPS"] >= 5
    assert hil[0] > hil[1]  # the one documented exception: the resync


# --- STATUSTEXT ------------------------------------------------------------------------------
def test_long_statustexts_go_out_whole_in_chunks_each_with_its_id(peer):
    rx, bridge = peer(heartbeat_rate_hz=0.001)
    bridge.tick(0, None, 0)
    drain(rx, timeout_s=0.1)
    head = "FUS_UPD_HZ not set: fusion.update_rate_hz makes groups of "  # > 50 characters
    a, b = head + "20 IMU samples at 1000 Hz", head + "40 IMU samples at 1000 Hz"
    assert bridge.statustext(a, 4) and bridge.statustext(b, 4)  # same first chunk: both kept
    for i in range(1, 60):
        bridge.tick(i * 10 * MS, None, i * 10)
    got = [m for m in drain(rx) if m.get_type() == "STATUSTEXT"]
    by_id: dict[int, list] = {}
    for m in got:
        by_id.setdefault(m.id, []).append(m)
    assert len(by_id) == 2 and 0 not in by_id
    texts = sorted("".join(m.text for m in sorted(ms, key=lambda m: m.chunk_seq))
                   for ms in by_id.values())
    assert texts == sorted([a, b])


def test_statustext_queue_dedup_and_rate_limit(peer):
    rx, bridge = peer(heartbeat_rate_hz=0.001)
    bridge.tick(0, None, 0)
    drain(rx, timeout_s=0.1)
    assert bridge.health_event("gps_lost")
    assert not bridge.health_event("gps_lost")  # same text already queued
    assert bridge.health_event("magnetic_disturbance")
    assert bridge.statustext("logging stopped", 3)
    sent = []
    for i in range(1, 101):  # 1 s at 100 Hz
        sent += [f for n, f in bridge.tick(i * 10 * MS, None, i * 10) if n == "STATUSTEXT"]
        if i == 50:
            assert not bridge.health_event("gps_lost")  # within 5 s of its send: dropped
    assert [f["text"] for f in sent] == ["GPS lost", "magnetic disturbance", "logging stopped"]
    got = [m for m in drain(rx) if m.get_type() == "STATUSTEXT"]
    assert [(m.text, m.severity) for m in got] == [
        ("GPS lost", 4), ("magnetic disturbance", 4), ("logging stopped", 3)]
    assert bridge.statustext_stats["deduplicated"] == 2
    # after the dedup window the same text goes out again
    assert bridge.health_event("gps_lost", t_mono_ns=7_000 * MS)
    assert any(n == "STATUSTEXT" for n, _ in bridge.tick(7_000 * MS, None, 7000))
    assert set(HEALTH_TEXTS) >= {"gps_lost", "gps_regained", "magnetic_disturbance",
                                 "calibration_missing", "logging_stopped"}


def test_lost_regained_lost_within_the_dedup_window_are_all_sent(peer):
    """De-duplication drops a repeat, not a new event: 'GPS lost' after 'GPS regained'
    goes out even 1 s after the first 'GPS lost'."""
    rx, bridge = peer(heartbeat_rate_hz=0.001)
    sent = []
    for i, event in enumerate(("gps_lost", "gps_regained", "gps_lost", "gps_lost")):
        bridge.health_event(event, t_mono_ns=i * 500 * MS)
        sent += [f["text"] for n, f in bridge.tick(i * 500 * MS, None, i * 500) if n == "STATUSTEXT"]
    assert sent == ["GPS lost", "GPS regained", "GPS lost"]  # the last one is a repeat
    assert bridge.statustext_stats["deduplicated"] == 1


def test_statustext_respects_endpoint_allow_list():
    p1, p2 = free_udp_port(), free_udp_port()
    rx1 = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p1}")
    rx2 = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p2}")
    bridge = MavlinkBridge([
        MavlinkEndpoint(f"udpout:127.0.0.1:{p1}", messages=["GPS_INPUT", "HEARTBEAT"]),
        MavlinkEndpoint(f"udpout:127.0.0.1:{p2}", rates={"ATTITUDE": 20, "GPS_INPUT": 0}),
    ])
    try:
        bridge.statustext("calibration missing", 3)
        for i in range(100):  # 1 s
            bridge.tick(i * 10 * MS, make_est(), i * 10)
        c1 = Counter(m.get_type() for m in drain(rx1, timeout_s=0.2))
        c2 = Counter(m.get_type() for m in drain(rx2, timeout_s=0.2))
        assert c1 == {"HEARTBEAT": 1, "GPS_INPUT": 5}
        assert c2 == {"HEARTBEAT": 1, "ATTITUDE": 20, "STATUSTEXT": 1}
    finally:
        bridge.close()
        rx1.close()
        rx2.close()


# --- incoming --------------------------------------------------------------------------------
def test_system_id_auto_learned_and_incoming_parsed():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    bridge = MavlinkBridge([ep], profile="px4", system_id="auto")
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7,
                                    source_component=1)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                     source_component=190)
    try:
        gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
        gcs.mav.system_time_send(1_600_000_000_000_000, 5)  # not the autopilot: ignored
        time.sleep(0.05)
        bridge.tick(1_000 * MS, None, 0)
        assert bridge.autopilot_system_id is None and bridge.autopilot_time_offset_ns is None
        ap.mav.heartbeat_send(2, 12, 0, 0, 4)  # quadrotor, PX4
        ap.mav.system_time_send(1_700_000_000_000_000, 123_456)
        ap.mav.attitude_send(1000, 0.1, 0.2, 0.3, 0, 0, 0)
        ap.mav.gps_raw_int_send(1, 3, 1, 2, 3, 100, 100, 0, 0, 10)
        ap.mav.global_position_int_send(1000, 1, 2, 3, 4, 5, 6, 7, 8)
        time.sleep(0.05)
        t = 2_000 * MS
        bridge.tick(t, None, 1000)
        assert (bridge.autopilot_system_id, bridge.autopilot_component_id) == (7, 1)
        assert ep.source_system == 7  # outgoing now from the autopilot's sysid
        assert bridge.autopilot_time_offset_ns == 1_700_000_000_000_000_000 - t
        assert bridge.autopilot_unix_time_ns(t + 5 * MS) == 1_700_000_000_005_000_000
        assert bridge.autopilot_boot_offset_ns == 123_456 * MS - t
        names = [m.name for m in bridge.incoming]
        assert names == ["HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "GPS_RAW_INT",
                         "GLOBAL_POSITION_INT"]
        assert bridge.incoming[2].fields["roll"] == pytest.approx(0.1)
        assert bridge.incoming[2].src_system == 7
        sent = dict(bridge.tick(3_000 * MS, make_est(), 2000))
        assert "HIL_GPS" in sent
        hb = [m for m in drain(ap, timeout_s=0.3) if m.get_type() == "HIL_GPS"]
        assert hb and hb[0].get_srcSystem() == 7 and hb[0].get_srcComponent() == 191
    finally:
        bridge.close()
        ap.close()
        gcs.close()


def test_unknown_message_ids_and_malformed_frames_counted():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    bridge = MavlinkBridge([ep])
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9,
                                    source_component=1)
    try:
        hb = tx.mav.heartbeat_encode(2, 3, 0, 0, 4).pack(tx.mav)
        unknown = bytearray(hb)
        unknown[7:10] = (16_000_000).to_bytes(3, "little")  # an id no dialect knows
        bad_crc = bytearray(hb)
        bad_crc[-1] ^= 0xFF
        for frame in (b"\x01\x02garbage", bytes(unknown), bytes(bad_crc), hb):
            tx.port.sendto(frame, ("127.0.0.1", port))
        time.sleep(0.05)
        bridge.tick(0, None, 0)
        assert ep.stats.unknown_messages == 1
        assert ep.stats.bad_frames >= 1
        assert [m.get_type() for m in bridge.received] == ["HEARTBEAT"]
    finally:
        bridge.close()
        tx.close()


def test_bad_profile_and_system_id_rejected():
    with pytest.raises(ValueError):
        MavlinkBridge([], profile="inav")
    with pytest.raises(ValueError):
        MavlinkBridge([], system_id=0)


def test_px4_statustext_says_it_comes_from_the_companion(peer):
    """px4 profile: STATUSTEXT goes out with the autopilot's system id (HIL_GPS needs it),
    so its text names the companion; the ardupilot profile is unchanged. Lost/regained
    re-arming works with the prefix too; the listener receives the prefixed text."""
    from mavlink_bridge.link import PX4_TEXT_PREFIX

    sent, got = {}, {}
    for name in ("px4", "ardupilot"):
        rx, bridge = peer(profile=name, system_id=1, heartbeat_rate_hz=0.001)
        texts = []
        for i, event in enumerate(("gps_lost", "gps_regained", "gps_lost")):
            assert bridge.health_event(event, t_mono_ns=i * 500 * MS)
            texts += [f["text"] for n, f in bridge.tick(i * 500 * MS, None, i * 500) if n == "STATUSTEXT"]
        sent[name] = texts
        got[name] = [m.text for m in drain(rx, timeout_s=0.3) if m.get_type() == "STATUSTEXT"]
    assert sent["ardupilot"] == got["ardupilot"] == ["GPS lost", "GPS regained", "GPS lost"]
    assert sent["px4"] == got["px4"] == [PX4_TEXT_PREFIX + t for t in sent["ardupilot"]]
