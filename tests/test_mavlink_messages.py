"""GPS_INPUT / ATTITUDE / HEARTBEAT field building against hand-computed references."""

import dataclasses
import math
from datetime import datetime, timedelta, timezone

import pytest

from fusion.estimate import NavEstimate
from mavlink_bridge.messages import (
    COMPANION_COMPONENT_ID,
    DOP_UNKNOWN,
    GpsInputIgnoreFlags as F,
    attitude_fields,
    gps_input_fields,
    heartbeat_fields,
    statustext_chunks,
    statustext_fields,
)

T_UTC = datetime(2026, 12, 14, 0, 0, 0, tzinfo=timezone.utc)


def make_est(**kw) -> NavEstimate:
    base = dict(
        t_mono_ns=123_000_000_000,
        lat_deg=37.1234567,
        lon_deg=-122.7654321,
        alt_msl_m=42.5,
        vel_ned_m_s=(1.5, -0.25, 0.125),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        roll_rad=0.05,
        pitch_rad=-0.1,
        yaw_rad=math.radians(90.0),
        rate_body_rad_s=(0.01, -0.02, 0.03),
        pos_std_ned_m=(0.6, 0.8, 1.5),
        vel_std_ned_m_s=(0.1, 0.2, 0.2),
        fix_type=3,
        satellites=11,
        hdop=0.8,
        vdop=1.3,
        time_utc=T_UTC,
        heading_valid=True,
        attitude_valid=True,
        dead_reckoning=False,
        profile="robust",
    )
    base.update(kw)
    return NavEstimate(**base)


def test_gps_input_every_field():
    f = gps_input_fields(make_est(), gps_id=1)
    # GPS week by hand: days since 1980-01-06, plus 18 leap seconds.
    gps_s = (T_UTC - datetime(1980, 1, 6, tzinfo=timezone.utc)).total_seconds() + 18
    assert int(gps_s // 604800) == 2449
    assert f == {
        "time_usec": 1_797_206_400_000_000,  # 2026-12-14T00:00:00Z in Unix us
        "gps_id": 1,
        "ignore_flags": 0,
        "time_week_ms": int(gps_s % 604800) * 1000,
        "time_week": 2449,
        "fix_type": 3,
        "lat": 371234567,
        "lon": -1227654321,
        "alt": 42.5,
        "hdop": 0.8,
        "vdop": 1.3,
        "vn": 1.5,
        "ve": -0.25,
        "vd": 0.125,
        # the 3-D norm of the velocity 1-sigma (the per-axis one under-covers: messages.py)
        "speed_accuracy": pytest.approx(math.sqrt(0.01 + 0.04 + 0.04)),
        # per axis, as EKF3 reads it (R_OBS[3] = R_OBS[4] = sq(horiz_accuracy)): the larger
        # of the north and east 1-sigma
        "horiz_accuracy": pytest.approx(0.8),
        "vert_accuracy": 1.5,
        "satellites_visible": 11,
        "yaw": 9000,
    }
    assert f["time_week_ms"] == 86_418_000  # Monday 00:00:18 GPS time
    assert all(math.isfinite(v) for v in f.values())


def test_time_usec_and_week_with_subseconds():
    t = datetime(2024, 2, 29, 12, 34, 56, 789_123, tzinfo=timezone.utc)
    f = gps_input_fields(make_est(time_utc=t))
    assert f["time_usec"] == int(t.timestamp()) * 1_000_000 + 789_123
    gps = t + timedelta(seconds=18) - datetime(1980, 1, 6, tzinfo=timezone.utc)
    ms = gps.days * 86_400_000 + gps.seconds * 1000 + round(gps.microseconds / 1000)
    assert (f["time_week"], f["time_week_ms"]) == divmod(ms, 604_800_000)


def test_time_unknown_gives_zeros():
    f = gps_input_fields(make_est(time_utc=None))
    assert (f["time_usec"], f["time_week"], f["time_week_ms"]) == (0, 0, 0)


@pytest.mark.parametrize(
    "deg, e7",
    [
        (37.1234567, 371234567),
        (-37.1234567, -371234567),
        (37.12345675, 371234568),  # x1e7 is exactly ...7.5 in binary: away from zero
        (-37.12345675, -371234568),
        (45.00000005, 450000001),  # ties-to-even would give 450000000
        (-2.5e-7, -3),
        (2.5e-7, 3),
        (1.23456784e-5, 123),
        (1.23456789e-5, 123),
        (1.2345e-5 + 0.6e-7, 124),
        (12.34567899, 123456790),  # truncation would give 123456789
        (-12.34567899, -123456790),
        (90.0, 900000000),
        (-90.0, -900000000),
    ],
)
def test_lat_rounding(deg, e7):
    assert gps_input_fields(make_est(lat_deg=deg))["lat"] == e7


@pytest.mark.parametrize(
    "deg, e7",
    [(-122.76543215, -1227654322), (179.99999996, 1800000000), (180.0, -1800000000),
     (-180.0, -1800000000), (190.0, -1700000000)],
)
def test_lon_rounding_and_wrap(deg, e7):
    assert gps_input_fields(make_est(lon_deg=deg))["lon"] == e7


def test_latitude_out_of_range_raises():
    with pytest.raises(ValueError):
        gps_input_fields(make_est(lat_deg=90.5))


@pytest.mark.parametrize(
    "yaw_deg, cdeg",
    [(0.0, 36000), (90.0, 9000), (-90.0, 27000), (180.0, 18000), (-180.0, 18000),
     (359.999, 36000), (0.004, 36000), (0.006, 1), (45.125, 4513), (720.0 + 10.0, 1000)],
)
def test_yaw_cdeg(yaw_deg, cdeg):
    assert gps_input_fields(make_est(yaw_rad=math.radians(yaw_deg)))["yaw"] == cdeg


def test_yaw_unknown_when_heading_invalid():
    f = gps_input_fields(make_est(heading_valid=False, yaw_rad=float("nan")))
    assert f["yaw"] == 0


def test_satellites_unknown_is_255():
    assert gps_input_fields(make_est(satellites=None))["satellites_visible"] == 255


def test_ignore_flags_2d_fix():
    f = gps_input_fields(make_est(fix_type=2))
    assert f["ignore_flags"] == F.ALT | F.VEL_VERT | F.VERTICAL_ACCURACY
    assert f["fix_type"] == 2


def test_no_fix_is_sent_honestly():
    f = gps_input_fields(make_est(fix_type=1))
    assert f["fix_type"] == 1
    assert f["ignore_flags"] & (F.ALT | F.VEL_HORIZ | F.VEL_VERT) == (F.ALT | F.VEL_HORIZ | F.VEL_VERT)


def test_vdop_unknown_flagged_never_65535():
    f = gps_input_fields(make_est(vdop=None))
    assert f["ignore_flags"] == F.VDOP
    assert f["vdop"] == DOP_UNKNOWN and f["vdop"] * 100 < 65535


def test_hdop_unknown_derived_from_h_acc():
    # pos std (0.6, 0.8) -> h_acc 1.0 m -> HDOP 1.0 with the 1 m UERE; flag stays clear.
    f = gps_input_fields(make_est(hdop=None))
    assert f["hdop"] == pytest.approx(1.0)
    assert not f["ignore_flags"] & F.HDOP
    # dead reckoning: uncertainty grows, so does the derived HDOP (and EKF3 rejects > 2.5)
    f = gps_input_fields(make_est(hdop=None, pos_std_ned_m=(3.0, 4.0, 6.0)))
    assert f["hdop"] == pytest.approx(5.0)


def test_hdop_and_accuracies_unknown_flagged():
    f = gps_input_fields(make_est(hdop=None, vdop=None, pos_std_ned_m=(0.0, 0.0, 0.0),
                                  vel_std_ned_m_s=(0.0, 0.0, 0.0)))
    assert f["ignore_flags"] == (F.HDOP | F.VDOP | F.SPEED_ACCURACY | F.HORIZONTAL_ACCURACY
                                 | F.VERTICAL_ACCURACY)
    assert f["hdop"] == DOP_UNKNOWN and f["hdop"] * 100 <= 65535
    assert f["hdop"] != 65535


def test_huge_hdop_clamped_to_uint16_safe():
    f = gps_input_fields(make_est(hdop=700.0))
    assert f["hdop"] * 100 <= 65535


@pytest.mark.parametrize(
    "field, value",
    [("lat_deg", float("nan")), ("lon_deg", float("inf")), ("alt_msl_m", float("nan")),
     ("vel_ned_m_s", (0.0, float("nan"), 0.0)), ("pos_std_ned_m", (float("inf"), 0.0, 0.0)),
     ("vel_std_ned_m_s", (0.0, 0.0, float("nan"))), ("hdop", float("nan")),
     ("vdop", float("inf")), ("yaw_rad", float("nan"))],
)
def test_non_finite_raises(field, value):
    with pytest.raises(ValueError):
        gps_input_fields(make_est(**{field: value}))


def test_naive_time_raises():
    with pytest.raises(ValueError):
        gps_input_fields(make_est(time_utc=datetime(2026, 1, 1)))


def test_attitude_fields():
    est = make_est(roll_rad=0.1, pitch_rad=-0.2, yaw_rad=math.radians(270.0))
    f = attitude_fields(est, time_boot_ms=12345)
    assert f["time_boot_ms"] == 12345
    assert f["roll"] == 0.1 and f["pitch"] == -0.2
    assert f["yaw"] == pytest.approx(-math.pi / 2)
    assert (f["rollspeed"], f["pitchspeed"], f["yawspeed"]) == (0.01, -0.02, 0.03)
    assert attitude_fields(make_est(yaw_rad=-math.pi), 0)["yaw"] == pytest.approx(math.pi)
    assert attitude_fields(make_est(yaw_rad=math.pi), 0)["yaw"] == pytest.approx(math.pi)
    assert attitude_fields(est, 2**32 + 5)["time_boot_ms"] == 5
    with pytest.raises(ValueError):
        attitude_fields(make_est(rate_body_rad_s=(0.0, float("nan"), 0.0)), 0)


def test_heartbeat_fields():
    assert COMPANION_COMPONENT_ID == 191
    assert heartbeat_fields() == {
        "type": 18, "autopilot": 8, "base_mode": 0, "custom_mode": 0,
        "system_status": 4, "mavlink_version": 3,
    }
    assert heartbeat_fields(system_status=5)["system_status"] == 5


def test_statustext_fields():
    f = statustext_fields("recorder failed: disk full " * 5, severity=3)
    assert f["severity"] == 3 and len(f["text"]) == 50


def test_long_statustext_in_chunks():
    """common.xml STATUSTEXT: id 0 = the only chunk; else chunks 0.. of one id, the last
    marked by a text shorter than the field (an empty chunk after an exactly full one)."""
    short = statustext_chunks("GPS lost", 4, 7)
    assert short == [{"severity": 4, "text": "GPS lost", "id": 0, "chunk_seq": 0}]
    text = "IMU_RATE_HZ not set: 300.0 is not 1000 Hz / (1 + n), n in 0..255 (DLPF_CFG 3)"
    chunks = statustext_chunks(text, 4, 7)
    assert [c["chunk_seq"] for c in chunks] == [0, 1] and {c["id"] for c in chunks} == {7}
    assert "".join(c["text"] for c in chunks) == text and len(chunks[0]["text"]) == 50
    full = statustext_chunks("x" * 100, 4, 9)
    assert [len(c["text"]) for c in full] == [50, 50, 0]  # the end is marked
    capped = statustext_chunks("y" * 1000, 4, 9)
    assert len(capped) == 5 and capped[-1]["text"] == ""  # 4 x 50 characters, then the end
    with pytest.raises(ValueError):
        statustext_chunks(text, 4, 0)


def test_builder_is_pure():
    est = make_est()
    before = dataclasses.asdict(est)
    assert gps_input_fields(est) == gps_input_fields(est)
    assert dataclasses.asdict(est) == before
