"""PaperNavigator end to end on synthetic samples generated here (truth by scipy/pymap3d)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np
import pymap3d as pm
import pytest
from scipy.spatial.transform import Rotation

from drivers.samples import GpsFix, GpsFixType
from fusion.calibration import MagIronCalibration
from fusion.navigator import NavStatus, PaperNavigator, PaperSettings
from fusion.robust import RobustNavigator

LAT0, LON0, ALT0 = 37.5, 127.0, 50.0
G_TRUE = 9.7997  # any constant: the calibration makes the z axis read the site's gravity
T0_NS = 5_000_000_000
UTC0 = datetime(2024, 5, 1, 3, 0, 0, tzinfo=timezone.utc)
DECL_DEG = 8.0
FIELD_H_UT, FIELD_Z_UT = 30.0, 40.0
SI = (1.05, 0.95)  # eq 6 soft-iron scales the navigator is configured with
HI = (-4.0, 6.0)  # eq 6 hard-iron offsets (uT)


@dataclass
class Scenario:
    imu: list  # (t_ns, accel, gyro)
    mag: list  # (t_ns, mag)
    gps: list  # GpsFix
    truth: dict  # t_ns -> (n, e, d, vn, ve, vd, roll, pitch, yaw)


def make_scenario(
    *,
    seed: int = 7,
    imu_hz: float = 100.0,
    gps_hz: float = 5.0,
    mag_hz: float = 20.0,
    rest_s: float = 5.0,
    accel_s: float = 5.6,
    cruise_s: float = 20.0,
    yaw_deg: float = 30.0,
    accel_m_s2: float = 0.25,
    gps_h_sigma_m: float = 1.5,
    gps_v_sigma_m: float = 2.0,
    with_mag: bool = True,
) -> Scenario:
    rng = np.random.default_rng(seed)
    yaw = math.radians(yaw_deg)
    r = Rotation.from_euler("ZYX", [yaw, 0.0, 0.0])  # level vehicle
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # along-track unit vector, NED
    gyro_bias = np.array([0.01, -0.008, 0.005])
    accel_bias = np.array([0.08, -0.05, 0.12])
    total_s = rest_s + accel_s + cruise_s

    def kin(t):  # along-track distance, speed, acceleration at time t (s)
        if t < rest_s:
            return 0.0, 0.0, 0.0
        if t < rest_s + accel_s:
            tt = t - rest_s
            return 0.5 * accel_m_s2 * tt * tt, accel_m_s2 * tt, accel_m_s2
        s1 = 0.5 * accel_m_s2 * accel_s**2
        v1 = accel_m_s2 * accel_s
        return s1 + v1 * (t - rest_s - accel_s), v1, 0.0

    imu, mag, gps, truth = [], [], [], {}
    n_imu = int(total_s * imu_hz)
    d = math.radians(DECL_DEG)
    field_ned = np.array([FIELD_H_UT * math.cos(d), FIELD_H_UT * math.sin(d), FIELD_Z_UT])
    for k in range(n_imu):
        t = k / imu_hz
        t_ns = T0_NS + round(t * 1e9)
        s, v, a = kin(t)
        f_body = r.inv().apply(a * u - np.array([0.0, 0.0, G_TRUE]))
        accel = f_body + accel_bias + rng.normal(0, 0.03, 3)
        gyro = gyro_bias + rng.normal(0, 0.003, 3)
        imu.append((t_ns, accel, gyro))
        truth[t_ns] = (*(s * u), *(v * u), 0.0, 0.0, yaw)
    if with_mag:
        for k in range(int(total_s * mag_hz)):
            t = k / mag_hz
            m_true = r.inv().apply(field_ned) + rng.normal(0, 0.3, 3)
            # the sensor's x/y are distorted so that eq 6 with (SI, HI) undoes it
            m_meas = m_true.copy()
            m_meas[0] = (m_true[0] - HI[0]) / SI[0]
            m_meas[1] = (m_true[1] - HI[1]) / SI[1]
            mag.append((T0_NS + round(t * 1e9) + 3_000_000, m_meas))
    for k in range(int(total_s * gps_hz)):
        t = k / gps_hz
        s, v, _ = kin(t)
        n, e = s * u[0] + rng.normal(0, gps_h_sigma_m), s * u[1] + rng.normal(0, gps_h_sigma_m)
        lat, lon, alt = pm.ned2geodetic(n, e, rng.normal(0, gps_v_sigma_m), LAT0, LON0, ALT0)
        vn, ve = v * u[0] + rng.normal(0, 0.1), v * u[1] + rng.normal(0, 0.1)
        gps.append(
            GpsFix(
                t_mono_ns=T0_NS + round(t * 1e9) + 1_000_000,
                time_utc=UTC0 + timedelta(seconds=t),
                fix_type=GpsFixType.FIX_3D,
                lat_deg=float(lat),
                lon_deg=float(lon),
                alt_msl_m=float(alt),
                vel_ned_m_s=(float(vn), float(ve), float(rng.normal(0, 0.15))),
                satellites=11,
                hdop=0.9,
                vdop=1.4,
                h_acc_m=gps_h_sigma_m * math.sqrt(2.0),
                v_acc_m=gps_v_sigma_m,
                s_acc_m_s=0.15,
                source="sim",
            )
        )
    return Scenario(imu, mag, gps, truth)


def settings(**kw) -> PaperSettings:
    return PaperSettings(
        declination_deg=DECL_DEG,
        mag_iron=MagIronCalibration(SI[0], SI[1], HI[0], HI[1]),
        **kw,
    )


def run(nav: PaperNavigator, sc: Scenario, on_estimate=None, gps_until_ns: int | None = None):
    """Feed all streams in time order; call on_estimate(t_ns, est) after each IMU sample."""
    events = [(t, 0, (a, w)) for t, a, w in sc.imu]
    events += [(t, 1, m) for t, m in sc.mag]
    events += [(f.t_mono_ns, 2, f) for f in sc.gps if gps_until_ns is None or f.t_mono_ns < gps_until_ns]
    events.sort(key=lambda ev: (ev[0], ev[1]))
    for t, kind, payload in events:
        if kind == 0:
            nav.on_imu(t, payload[0], payload[1])
            if on_estimate is not None:
                on_estimate(t, nav.estimate())
        elif kind == 1:
            nav.on_mag(t, payload)
        else:
            nav.on_gps(payload)


def errors(est, truth_row):
    n, e, d = pm.geodetic2ned(est.lat_deg, est.lon_deg, est.alt_msl_m, LAT0, LON0, ALT0)
    pos_err = math.dist((n, e, d), truth_row[:3])
    r_est = Rotation.from_quat([*est.quat_wxyz[1:], est.quat_wxyz[0]])
    r_true = Rotation.from_euler("ZYX", [truth_row[8], truth_row[7], truth_row[6]])
    att_err = math.degrees((r_true.inv() * r_est).magnitude())
    yaw_err = math.degrees(abs(math.remainder(est.yaw_rad - truth_row[8], 2 * math.pi)))
    vel_err = math.dist(est.vel_ned_m_s, truth_row[3:6])
    return pos_err, att_err, yaw_err, vel_err


def test_end_to_end_static_then_constant_velocity():
    sc = make_scenario()
    nav = PaperNavigator(settings())
    worst = {"pos": 0.0, "att": 0.0, "yaw": 0.0, "vel": 0.0}
    seen = {"none_before": 0, "n": 0}

    def check(t, est):
        if t < T0_NS + 3_000_000_000:
            assert est is None  # still calibrating
            seen["none_before"] += 1
            return
        if t < T0_NS + 4_000_000_000:
            return  # settling: first fixes in
        assert est is not None
        for v in (est.lat_deg, est.lon_deg, est.alt_msl_m, *est.vel_ned_m_s, *est.quat_wxyz,
                  *est.pos_std_ned_m, *est.vel_std_ned_m_s):
            assert math.isfinite(v)
        p, a, y, v = errors(est, sc.truth[t])
        worst["pos"] = max(worst["pos"], p)
        worst["att"] = max(worst["att"], a)
        worst["yaw"] = max(worst["yaw"], y)
        worst["vel"] = max(worst["vel"], v)
        seen["n"] += 1

    run(nav, sc, check)
    assert seen["none_before"] > 250 and seen["n"] > 2000
    assert worst["pos"] < 3.0, worst
    assert worst["att"] < 2.0, worst
    assert worst["yaw"] < 2.0, worst
    st = nav.status
    assert isinstance(st, NavStatus)
    assert st.phase == "navigating"
    assert st.rejected_samples == 0 and st.resets == 0 and st.gps_rejected == 0
    assert st.gps_fixes_used == len(sc.gps)
    assert st.imu_samples == len(sc.imu)
    cal = st.calibration
    assert cal is not None and cal.sample_count >= 300
    # Omega (1e-4) plus 4 sigma of a 300-sample mean of 0.003 rad/s noise
    assert np.allclose(cal.gyro_bias_rad_s, (0.01, -0.008, 0.005), atol=1e-4 + 4 * 0.003 / 17)
    assert np.allclose(cal.accel_bias_m_s2[:2], (0.08, -0.05), atol=0.01)
    est = nav.estimate()
    assert est.profile == "paper" and est.attitude_valid and est.heading_valid
    assert not est.dead_reckoning and est.fix_type == GpsFixType.FIX_3D
    assert est.satellites == 11 and est.hdop == 0.9 and est.vdop == 1.4
    last = sc.gps[-1]
    assert est.time_utc == last.time_utc + timedelta(microseconds=(est.t_mono_ns - last.t_mono_ns) / 1000)
    assert 0.1 < est.h_acc_m < 3.0
    # rate is bias-corrected
    assert np.allclose(est.rate_body_rad_s, 0.0, atol=0.015)


def test_estimate_none_until_gps_and_phases():
    sc = make_scenario(cruise_s=1.0, accel_s=0.0)
    nav = PaperNavigator(settings())
    assert nav.status.phase == "calibrating" and nav.estimate() is None
    for t, a, w in sc.imu:
        nav.on_imu(t, a, w)
    assert nav.status.phase == "waiting_gps" and nav.estimate() is None
    nav.on_gps(GpsFix(t_mono_ns=sc.imu[-1][0], time_utc=None, fix_type=GpsFixType.NO_FIX))
    assert nav.estimate() is None
    nav.on_gps(sc.gps[-1])
    assert nav.status.phase == "navigating"
    est = nav.estimate()
    assert est is not None and not est.heading_valid  # no magnetometer fed
    assert est.time_utc is not None


def test_nan_inputs_are_counted_and_not_propagated():
    sc = make_scenario(cruise_s=5.0)
    nav = PaperNavigator(settings())
    bad = 0
    out = []
    imu = []
    for i, (t, a, w) in enumerate(sc.imu):
        imu.append((t, a, w))
        if i % 97 == 50:
            a2 = a.copy()
            a2[i % 3] = np.nan
            imu.append((t + 1, a2, w))  # NaN accel
            imu.append((t + 2, a, np.array([np.inf, 0.0, 0.0])))  # Inf gyro
            imu.append((t, a, w))  # same timestamp again: dt = 0
            bad += 3
    mags = [(t, m) for t, m in sc.mag] + [(sc.mag[100][0] + 1, np.array([np.nan, 1.0, 2.0]))]
    gps = list(sc.gps)
    g = sc.gps[40]
    gps.append(
        GpsFix(t_mono_ns=g.t_mono_ns + 2, time_utc=g.time_utc, fix_type=GpsFixType.FIX_3D,
               lat_deg=math.nan, lon_deg=LON0, alt_msl_m=ALT0)
    )
    sc2 = Scenario(imu, mags, gps, sc.truth)

    def keep(t, est):
        if est is not None:
            out.append(est)

    run(nav, sc2, keep)
    st = nav.status
    assert st.rejected_samples == bad
    assert st.mag_rejected == 1
    assert st.gps_rejected == 1
    assert st.resets == 0
    assert len(out) > 500
    for est in out:
        vals = (est.lat_deg, est.lon_deg, est.alt_msl_m, *est.vel_ned_m_s, *est.quat_wxyz,
                est.roll_rad, est.pitch_rad, est.yaw_rad, *est.pos_std_ned_m, *est.vel_std_ned_m_s)
        assert all(math.isfinite(v) for v in vals)


def test_non_finite_state_resets():
    sc = make_scenario(cruise_s=1.0, accel_s=0.0)
    nav = PaperNavigator(settings())
    run(nav, sc)
    assert nav.estimate() is not None
    t = sc.imu[-1][0]
    # finite but absurd input overflows the quaternion to inf
    nav.on_imu(t + 10_000_000, sc.imu[0][1], np.full(3, 1e308))
    nav.on_imu(t + 20_000_000, sc.imu[0][1], np.full(3, 1e308))
    assert nav.status.resets >= 1
    assert nav.estimate() is None  # back to waiting for GPS
    nav.on_imu(t + 30_000_000, sc.imu[0][1], sc.imu[0][2])
    nav.on_imu(t + 40_000_000, sc.imu[1][1], sc.imu[1][2])
    f = sc.gps[-1]
    nav.on_gps(GpsFix(**{**{s: getattr(f, s) for s in f.__slots__}, "t_mono_ns": t + 45_000_000,
                         "time_utc": f.time_utc + timedelta(seconds=1)}))  # a new epoch
    est = nav.estimate()
    assert est is not None and all(math.isfinite(v) for v in (est.lat_deg, *est.quat_wxyz))


def test_dead_reckoning_lowers_fix_type():
    sc = make_scenario(cruise_s=14.0)
    nav = PaperNavigator(settings())
    seen = []
    cut = T0_NS + 8_000_000_000

    def check(t, est):
        if est is not None and t > cut:
            seen.append((t, est))

    run(nav, sc, check, gps_until_ns=cut)
    last_fix = max(f.t_mono_ns for f in sc.gps if f.t_mono_ns < cut)
    for t, est in seen:
        age = (t - last_fix) * 1e-9
        if age <= 2.0:
            assert not est.dead_reckoning and est.fix_type == GpsFixType.FIX_3D
        elif age <= 10.0:
            assert est.dead_reckoning and est.fix_type == GpsFixType.FIX_2D
        else:
            assert est.dead_reckoning and est.fix_type == GpsFixType.NO_FIX
    ages = [(t - last_fix) * 1e-9 for t, _ in seen]
    assert max(ages) > 10.0
    # the position std grows while dead reckoning
    assert seen[-1][1].h_acc_m > seen[0][1].h_acc_m


def test_imu_gap_is_counted_and_skipped():
    sc = make_scenario(cruise_s=2.0, accel_s=0.0)
    nav = PaperNavigator(settings())
    imu = [(t + (2_000_000_000 if i > 450 else 0), a, w) for i, (t, a, w) in enumerate(sc.imu)]
    run(nav, Scenario(imu, [], sc.gps, sc.truth))
    assert nav.status.imu_gaps == 1
    assert nav.status.rejected_samples == 0


def test_settings_validation():
    with pytest.raises(ValueError):
        PaperSettings(calibration_s=0.0)
    with pytest.raises(ValueError):
        PaperSettings(mahony_kp=-1.0)
    with pytest.raises(ValueError):
        PaperSettings(gps_timeout_s=5.0, dead_reckoning_2d_s=2.0)
    with pytest.raises(ValueError):
        PaperSettings(gravity_m_s2=0.0)
    with pytest.raises(ValueError):
        PaperSettings(calibration_method="guess")


def test_on_imu_cost():
    """Loose guard on the hot path (the daemon calls on_imu at up to 1 kHz)."""
    import time

    sc = make_scenario(cruise_s=4.0, accel_s=0.0, with_mag=True)
    nav = PaperNavigator(settings())
    run(nav, sc)
    t = sc.imu[-1][0]
    a, w = sc.imu[-1][1], sc.imu[-1][2]
    n = 2000
    t0 = time.perf_counter()
    for k in range(n):
        nav.on_imu(t + (k + 1) * 1_000_000, a, w)
    per_call_us = (time.perf_counter() - t0) / n * 1e6
    assert per_call_us < 500.0, per_call_us


def test_calibration_restarts_when_moving_or_upside_down():
    rng = np.random.default_rng(5)
    nav = PaperNavigator(settings(calibration_s=1.0))
    t = T0_NS
    for k in range(150):  # shaking: accel std ~1 m/s^2
        nav.on_imu(t, np.array([0.0, 0.0, -G_TRUE]) + rng.normal(0, 1.0, 3), np.zeros(3))
        t += 10_000_000
    assert nav.status.calibration_restarts >= 1 and nav.status.phase == "calibrating"
    nav2 = PaperNavigator(settings(calibration_s=1.0))
    for k in range(150):  # chip mounted upside down: +g on z
        nav2.on_imu(t + k * 10_000_000, np.array([0.0, 0.0, G_TRUE]), np.zeros(3))
    assert nav2.status.calibration_restarts >= 1 and nav2.status.phase == "calibrating"


def test_rmc_speed_course_reanchors_velocity_and_2d_fix_keeps_altitude():
    sc = make_scenario(cruise_s=1.0, accel_s=0.0)
    nav = PaperNavigator(settings())
    run(nav, sc)
    alt = nav.estimate().alt_msl_m
    t = sc.imu[-1][0]
    f = GpsFix(t_mono_ns=t + 1, time_utc=sc.gps[-1].time_utc + timedelta(seconds=1),
               fix_type=GpsFixType.FIX_2D, lat_deg=LAT0,
               lon_deg=LON0, alt_msl_m=ALT0 + 30.0, speed_m_s=2.0, course_deg=90.0)
    nav.on_gps(f)
    est = nav.estimate()
    assert est.vel_ned_m_s[0] == pytest.approx(0.0, abs=1e-9)
    assert est.vel_ned_m_s[1] == pytest.approx(2.0, abs=1e-9)
    assert est.alt_msl_m == pytest.approx(alt, abs=1e-3)  # a 2D fix's altitude is ignored
    assert est.fix_type == GpsFixType.FIX_2D


def test_frozen_receiver_repeating_a_fix_is_rejected():
    """A receiver that repeats its last epoch (same measurement time) is stale: counted, not fused."""
    sc = make_scenario(cruise_s=1.0, accel_s=0.0)
    for nav in (PaperNavigator(settings()), RobustNavigator()):
        run(nav, sc)
        used, rejected = nav.status.gps_fixes_used, nav.status.gps_rejected
        f = sc.gps[-1]
        t = sc.imu[-1][0]
        for k in range(1, 4):  # the same epoch again, arriving later
            nav.on_gps(GpsFix(**{**{s: getattr(f, s) for s in f.__slots__}, "t_mono_ns": t + k}))
        assert nav.status.gps_fixes_used == used
        assert nav.status.gps_rejected == rejected + 3


def test_gps_only_estimate_carries_the_fix_and_no_attitude():
    from fusion.gps_input import FixMeta, estimate_from_fix

    f = GpsFix(t_mono_ns=10, time_utc=UTC0, fix_type=GpsFixType.FIX_3D, lat_deg=LAT0, lon_deg=LON0,
               alt_msl_m=ALT0, vel_ned_m_s=(1.0, -2.0, 0.5), satellites=9, hdop=0.9, h_acc_m=2.0,
               v_acc_m=3.0, s_acc_m_s=0.2)
    meta = FixMeta()
    meta.observe(f)
    est = estimate_from_fix(f, 1_000_000_010, meta)
    assert (est.lat_deg, est.lon_deg, est.alt_msl_m) == (LAT0, LON0, ALT0)
    assert est.vel_ned_m_s == (1.0, -2.0, 0.5) and est.fix_type == GpsFixType.FIX_3D
    assert est.h_acc_m == pytest.approx(2.0) and est.v_acc_m == 3.0
    assert not est.attitude_valid and not est.heading_valid
    assert est.time_utc == UTC0 + timedelta(seconds=1)  # carried to the estimate's time
    assert estimate_from_fix(GpsFix(t_mono_ns=1, time_utc=None, fix_type=GpsFixType.NO_FIX), 2, meta) is None


def test_declination_can_be_set_once_the_position_is_known():
    for nav in (PaperNavigator(settings()), RobustNavigator()):
        nav.set_declination_deg(-9.03)
        assert nav.settings.declination_deg == -9.03
        with pytest.raises(ValueError):
            nav.set_declination_deg(200.0)  # validated like the settings
