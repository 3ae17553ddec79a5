"""RobustNavigator end to end on synthetic IMU/GPS/mag generated here from an analytic
trajectory (rest, then a walk or drive with turns; seeded noise and biases)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone

import numpy as np
import pymap3d as pm
import pytest

from drivers.samples import GpsFix, GpsFixType
from fusion.estimate import NavEstimate
from fusion.frames import euler_to_quat, quat_to_euler
from fusion.navigator import NavStatus
from fusion.robust import RobustHealth, RobustNavigator, RobustSettings

LAT0, LON0, ALT0 = 48.1, 11.6, 520.0
G_TRUE = 9.8073  # close to normal gravity at LAT0/ALT0; the z bias absorbs the rest
T0_NS = 3_000_000_000
UTC0 = datetime(2024, 6, 1, 12, 0, 0, tzinfo=timezone.utc)
DECL_DEG = 3.0
FIELD_H_UT, FIELD_Z_UT = 21.0, 44.0
GYRO_BIAS = np.array([0.012, -0.009, 0.006])  # rad/s (0.7, -0.5, 0.3 dps)
ACCEL_BIAS = np.array([0.06, -0.04, 0.10])  # m/s^2
GYRO_NOISE = 0.003  # rad/s per sample at 100 Hz (3e-4 rad/s/rtHz)
ACCEL_NOISE = 0.03  # m/s^2 per sample at 100 Hz
LATENCY_S = 0.1


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _dsmoothstep(x):
    inside = (x > 0) & (x < 1)
    return np.where(inside, 6 * x * (1 - x), 0.0)


@dataclass
class Truth:
    t: np.ndarray  # s, 1 kHz
    p: np.ndarray  # NED m
    v: np.ndarray
    a: np.ndarray
    euler: np.ndarray  # roll, pitch, yaw
    deuler: np.ndarray

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = int(round(t_s * 1000.0))
        i = min(max(i, 0), len(self.t) - 1)
        return self.p[i], self.v[i], self.euler[i]


def make_truth(kind: str, total_s: float, rest_s: float = 5.0) -> Truth:
    """``walk``: a 1.4 m/s loop around a tennis court (23.8 x 11 m, rounded corners);
    ``drive``: 15 m/s straight road with two gentle S-curves, then a long straight."""
    dt = 1e-3
    t = np.arange(0.0, total_s + 1.0, dt)
    tm = t - rest_s
    if kind == "walk":
        v0, ramp = 1.4, 2.0
        speed = v0 * _smoothstep(tm / ramp)
        dspeed = v0 * _dsmoothstep(tm / ramp) / ramp
        legs = [23.8, 11.0, 23.8, 11.0]
        turn_s = 3.0  # 90 deg turn over 3 s
        yaw = np.zeros_like(t)
        dyaw = np.zeros_like(t)
        # turn times: leg lengths at cruise speed (approximately; the loop need not close)
        tt, k = ramp / 2, 0
        starts = []
        while tt < total_s:
            tt += legs[k % 4] / v0
            starts.append(tt)
            tt += turn_s
            k += 1
        for ts in starts:
            yaw += (math.pi / 2) * _smoothstep((tm - ts) / turn_s)
            dyaw += (math.pi / 2) * _dsmoothstep((tm - ts) / turn_s) / turn_s
        roll_amp, pitch_amp, f_sway = math.radians(2.0), math.radians(1.5), 0.9
    elif kind == "drive":
        v0, ramp = 15.0, 8.0
        speed = v0 * _smoothstep(tm / ramp)
        dspeed = v0 * _dsmoothstep(tm / ramp) / ramp
        yaw = np.zeros_like(t)
        dyaw = np.zeros_like(t)
        for ts, amp in ((12.0, 0.5), (20.0, -0.5), (30.0, 0.4), (36.0, -0.4)):
            yaw += amp * _smoothstep((tm - ts) / 5.0)
            dyaw += amp * _dsmoothstep((tm - ts) / 5.0) / 5.0
        roll_amp, pitch_amp, f_sway = math.radians(1.0), math.radians(0.8), 0.4
    else:
        raise ValueError(kind)
    yaw = yaw + math.radians(20.0)
    moving = _smoothstep(tm / ramp)
    w = 2 * math.pi * f_sway
    roll = roll_amp * moving * np.sin(w * t)
    pitch = pitch_amp * moving * np.sin(0.7 * w * t + 0.5)
    droll = roll_amp * (moving * w * np.cos(w * t) + _dsmoothstep(tm / ramp) / ramp * np.sin(w * t))
    dpitch = pitch_amp * (
        moving * 0.7 * w * np.cos(0.7 * w * t + 0.5) + _dsmoothstep(tm / ramp) / ramp * np.sin(0.7 * w * t + 0.5)
    )
    c, s_ = np.cos(yaw), np.sin(yaw)
    v = np.stack([speed * c, speed * s_, np.zeros_like(t)], axis=1)
    a = np.stack([dspeed * c - speed * dyaw * s_, dspeed * s_ + speed * dyaw * c, np.zeros_like(t)], axis=1)
    p = np.zeros_like(v)
    p[1:] = np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)
    euler = np.stack([roll, pitch, yaw], axis=1)
    deuler = np.stack([droll, dpitch, dyaw], axis=1)
    return Truth(t, p, v, a, euler, deuler)


def _rotmat(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass
class Scenario:
    truth: Truth
    imu: list  # (t_ns, accel, gyro)
    mag: list  # (t_ns, mag)
    gps: list  # GpsFix (t_mono_ns = arrival)
    gps_truth: list  # true NED antenna position at each fix's measurement time


def make_scenario(
    kind: str = "walk",
    *,
    total_s: float = 90.0,
    seed: int = 1,
    imu_hz: float = 100.0,
    gps_hz: float = 5.0,
    mag_hz: float = 20.0,
    with_mag: bool = True,
    gps_sigma_m: float = 1.5,  # per horizontal axis, white
    gps_vel_sigma_m_s: float = 0.1,
    outage: tuple[float, float] | None = None,  # (start s, end s) no fixes
    jump: tuple[float, float, float] | None = None,  # (start s, end s, north offset m)
    nan_imu_at_s: tuple[float, ...] = (),
) -> Scenario:
    rng = np.random.default_rng(seed)
    tr = make_truth(kind, total_s)
    imu, mag, gps, gps_truth = [], [], [], []
    d = math.radians(DECL_DEG)
    field_ned = np.array([FIELD_H_UT * math.cos(d), FIELD_H_UT * math.sin(d), FIELD_Z_UT])
    gvec = np.array([0.0, 0.0, G_TRUE])
    nan_idx = {int(round(x * imu_hz)) for x in nan_imu_at_s}
    for k in range(int(total_s * imu_hz)):
        ts = k / imu_hz
        i = int(round(ts * 1000))
        r, pch, y = tr.euler[i]
        dr, dp, dy = tr.deuler[i]
        R = _rotmat(r, pch, y)
        # ZYX Euler rates -> body rates
        om = np.array(
            [
                dr - dy * math.sin(pch),
                dp * math.cos(r) + dy * math.sin(r) * math.cos(pch),
                -dp * math.sin(r) + dy * math.cos(r) * math.cos(pch),
            ]
        )
        f = R.T @ (tr.a[i] - gvec)
        accel = f + ACCEL_BIAS + rng.normal(0, ACCEL_NOISE, 3)
        gyro = om + GYRO_BIAS + rng.normal(0, GYRO_NOISE, 3)
        if k in nan_idx:
            accel = np.array([math.nan, 0.0, 0.0])
        t_ns = T0_NS + round(ts * 1e9)
        imu.append((t_ns, accel, gyro))
        if with_mag and k % int(imu_hz / mag_hz) == 0:
            mag.append((t_ns, R.T @ field_ned + rng.normal(0, 0.3, 3)))
    n_gps = int(total_s * gps_hz)
    for j in range(1, n_gps):
        t_meas = j / gps_hz
        t_arr = t_meas + LATENCY_S
        if t_arr >= total_s:
            break
        if outage is not None and outage[0] <= t_meas < outage[1]:
            continue
        p, v, _ = tr.at(t_meas)
        pe = p + np.array([rng.normal(0, gps_sigma_m), rng.normal(0, gps_sigma_m), rng.normal(0, 2.0)])
        if jump is not None and jump[0] <= t_meas < jump[1]:
            pe = pe + np.array([jump[2], 0.0, 0.0])
        lat, lon, alt = pm.ned2geodetic(pe[0], pe[1], pe[2], LAT0, LON0, ALT0)
        vel = v + rng.normal(0, gps_vel_sigma_m_s, 3)
        gps.append(
            GpsFix(
                t_mono_ns=T0_NS + round(t_arr * 1e9),
                time_utc=UTC0 + timedelta(seconds=t_meas),
                fix_type=GpsFixType.FIX_3D,
                lat_deg=float(lat),
                lon_deg=float(lon),
                alt_msl_m=float(alt),
                vel_ned_m_s=(float(vel[0]), float(vel[1]), float(vel[2])),
                satellites=12,
                hdop=0.9,
                h_acc_m=gps_sigma_m * math.sqrt(2.0),
                v_acc_m=2.0,
                s_acc_m_s=gps_vel_sigma_m_s,
                source="test",
            )
        )
        gps_truth.append(p)
    return Scenario(tr, imu, mag, gps, gps_truth)


@dataclass
class Run:
    t_s: list
    est: list  # NavEstimate
    err_h: np.ndarray  # horizontal position error, m
    std_h: np.ndarray  # horizontal 1-sigma (per axis max), m
    att_err_deg: np.ndarray  # total attitude error (rotation angle)
    yaw_err_deg: np.ndarray
    vel_err: np.ndarray
    nav: RobustNavigator
    min_eig: float
    max_asym: float


def run(sc: Scenario, settings: RobustSettings | None = None, every_s: float = 0.2) -> Run:
    nav = RobustNavigator(settings or RobustSettings(gps_latency_s=LATENCY_S, declination_deg=DECL_DEG))
    events = [(t, 0, ("imu", a, g)) for t, a, g in sc.imu]
    events += [(t, 1, ("mag", m)) for t, m in sc.mag]
    events += [(f.t_mono_ns, 2, ("gps", f)) for f in sc.gps]
    events.sort(key=lambda e: (e[0], e[1]))
    step_ns = int(every_s * 1e9)
    next_ns = T0_NS
    out_t, out_e, eh, sh, ae, ye, ve = [], [], [], [], [], [], []
    min_eig, max_asym = math.inf, 0.0
    for t, _, ev in events:
        if ev[0] == "imu":
            nav.on_imu(t, ev[1], ev[2])
        elif ev[0] == "mag":
            nav.on_mag(t, ev[1])
        else:
            nav.on_gps(ev[1])
        if ev[0] == "imu" and t >= next_ns:
            next_ns += step_ns
            e = nav.estimate()
            if e is None:
                continue
            check_finite(e)
            ts = (t - T0_NS) * 1e-9
            p, v, eul = sc.truth.at(ts)
            n, ea, dd = pm.geodetic2ned(e.lat_deg, e.lon_deg, e.alt_msl_m, LAT0, LON0, ALT0)
            out_t.append(ts)
            out_e.append(e)
            eh.append(math.hypot(n - p[0], ea - p[1]))
            sh.append(max(e.pos_std_ned_m[0], e.pos_std_ned_m[1]))
            Rt = _rotmat(*eul)
            Re = _rotmat(e.roll_rad, e.pitch_rad, e.yaw_rad)
            c = (np.trace(Rt.T @ Re) - 1) / 2
            ae.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
            ye.append(math.degrees(abs(math.remainder(e.yaw_rad - eul[2], 2 * math.pi))))
            ve.append(float(np.linalg.norm(np.array(e.vel_ned_m_s) - v)))
            P = nav.covariance()
            max_asym = max(max_asym, float(np.max(np.abs(P - P.T))))
            min_eig = min(min_eig, float(np.min(np.linalg.eigvalsh(0.5 * (P + P.T)))))
    return Run(out_t, out_e, np.array(eh), np.array(sh), np.array(ae), np.array(ye), np.array(ve), nav, min_eig, max_asym)


def check_finite(e: NavEstimate) -> None:
    vals = [e.lat_deg, e.lon_deg, e.alt_msl_m, *e.vel_ned_m_s, *e.quat_wxyz, e.roll_rad, e.pitch_rad, e.yaw_rad]
    vals += [*e.rate_body_rad_s, *e.pos_std_ned_m, *e.vel_std_ned_m_s]
    assert all(math.isfinite(v) for v in vals), e


def gps_only_rms(sc: Scenario, t_from_s: float) -> float:
    errs = []
    for f, p in zip(sc.gps, sc.gps_truth):
        if (f.t_mono_ns - T0_NS) * 1e-9 < t_from_s:
            continue
        n, e, _ = pm.geodetic2ned(f.lat_deg, f.lon_deg, f.alt_msl_m, LAT0, LON0, ALT0)
        errs.append(math.hypot(n - p[0], e - p[1]))
    return float(np.sqrt(np.mean(np.square(errs))))


def _sel(r: Run, t0: float, t1: float = math.inf) -> np.ndarray:
    t = np.array(r.t_s)
    return (t >= t0) & (t < t1)


# ---------------------------------------------------------------- cached runs
@pytest.fixture(scope="module")
def walk():
    sc = make_scenario("walk", total_s=90.0, seed=11)
    return sc, run(sc)


@pytest.fixture(scope="module")
def walk_no_mag():
    # a drive: the course heading needs >= course_init_min_speed_m_s (2 m/s)
    sc = make_scenario("drive", total_s=60.0, seed=12, with_mag=False)
    return sc, run(sc, every_s=0.5)


@pytest.fixture(scope="module")
def drive_outage():
    sc = make_scenario("drive", total_s=95.0, seed=13, gps_hz=5.0, outage=(55.0, 85.0))
    return sc, run(sc, every_s=0.5)


# ---------------------------------------------------------------- tests
def test_api_matches_paper_navigator(walk):
    sc, r = walk
    nav = r.nav
    assert isinstance(nav.status, NavStatus)
    assert nav.status.phase == "navigating"
    assert isinstance(nav.health, RobustHealth)
    e = nav.estimate()
    assert isinstance(e, NavEstimate) and e.profile == "robust"
    assert e.fix_type == int(GpsFixType.FIX_3D) and not e.dead_reckoning
    assert e.time_utc is not None and e.satellites == 12
    assert nav.status.rejected_samples == 0 and nav.status.resets == 0


def test_phases_and_no_estimate_before_fix():
    sc = make_scenario("walk", total_s=12.0, seed=3)
    nav = RobustNavigator(RobustSettings(gps_latency_s=LATENCY_S))
    assert nav.phase == "calibrating" and nav.estimate() is None
    for t, a, g in sc.imu[:450]:  # 4.5 s, no GPS given
        nav.on_imu(t, a, g)
    assert nav.phase == "waiting_gps" and nav.estimate() is None
    assert nav.attitude_wxyz() is not None
    nav.on_gps(replace(sc.gps[20], t_mono_ns=sc.imu[449][0] + 1))
    for t, a, g in sc.imu[450:470]:
        nav.on_imu(t, a, g)
    assert nav.phase == "navigating" and nav.estimate() is not None


def test_walk_position_beats_gps(walk):
    sc, r = walk
    sel = _sel(r, 15.0)
    rms = float(np.sqrt(np.mean(r.err_h[sel] ** 2)))
    gps = gps_only_rms(sc, 15.0)
    assert rms <= 0.6 * gps, (rms, gps)


def test_walk_attitude_and_bias(walk):
    sc, r = walk
    sel = _sel(r, 10.0)
    assert float(np.max(r.att_err_deg[sel])) < 2.0
    bg = np.array(r.nav.gyro_bias_rad_s)
    assert np.max(np.abs(bg - GYRO_BIAS)) < 0.002  # 0.1 dps (of 0.7 dps)
    e = r.est[-1]
    assert e.heading_valid


def test_covariance_symmetric_positive_definite(walk, drive_outage):
    for _, r in (walk, drive_outage):
        assert r.max_asym < 1e-9
        assert r.min_eig > 0.0


def test_zupt_holds_velocity_at_rest(walk):
    sc, r = walk
    sel = _sel(r, 0.0, 4.5)  # at rest after the 3 s calibration
    assert sel.sum() > 3
    speeds = [math.hypot(*r.est[i].vel_ned_m_s[:2]) for i in np.nonzero(sel)[0]]
    assert max(speeds) < 0.05
    assert r.nav.health.zupt_updates > 5


def test_gps_course_heading_without_mag(walk_no_mag):
    sc, r = walk_no_mag
    h = r.nav.health
    assert h.heading_source == "gps_course"
    sel = _sel(r, 25.0)
    assert float(np.max(r.yaw_err_deg[sel])) < 3.0
    assert float(np.sqrt(np.mean(r.err_h[sel] ** 2))) < 0.6 * gps_only_rms(sc, 25.0)
    assert r.est[-1].heading_valid


def test_outage_bounded_and_covariance_grows(drive_outage):
    sc, r = drive_outage
    sel = _sel(r, 55.5, 85.0)
    err, std = r.err_h[sel], r.std_h[sel]
    assert float(np.max(err)) < 25.0, float(np.max(err))
    assert np.all(np.diff(std) > -1e-6)  # grows through the outage
    assert std[-1] > 3.0 * std[0]
    # 1-sigma per axis against the horizontal error: 2 x sigma_axis bounds |e_h| ~86 %
    assert np.mean(err <= 2.0 * std) > 0.8
    flags = [r.est[i].dead_reckoning for i in np.nonzero(sel)[0]]
    assert flags[-1] and not flags[0]
    # recovers after the outage
    after = _sel(r, 90.0)
    assert float(np.max(r.err_h[after])) < 3.0


def test_gps_jump_is_gated_not_followed():
    sc = make_scenario("walk", total_s=45.0, seed=14, jump=(30.0, 33.0, 100.0))
    r = run(sc)
    h = r.nav.health
    assert h.gps_pos_gated >= 14  # 3 s x 5 Hz
    assert h.gps_resets == 0
    assert float(np.max(r.err_h[_sel(r, 30.0)])) < 2.5


def test_persistent_offset_is_eventually_followed():
    sc = make_scenario("walk", total_s=50.0, seed=15, jump=(25.0, 60.0, 100.0))
    r = run(sc)
    h = r.nav.health
    assert h.gps_resets >= 1
    # after the reset the estimate follows the (offset) GPS: error ~100 m against truth
    t = np.array(r.t_s)
    late = t > 40.0
    assert abs(float(np.median(r.err_h[late])) - 100.0) < 5.0


def test_nan_imu_rejected_and_counted():
    sc = make_scenario("walk", total_s=30.0, seed=16, nan_imu_at_s=(12.0, 20.5))
    r = run(sc)
    assert r.nav.status.rejected_samples == 2
    assert r.nav.status.resets == 0
    assert len(r.est) > 50


def test_nonfinite_state_resets_and_recovers(walk):
    sc = make_scenario("walk", total_s=40.0, seed=17)
    nav = RobustNavigator(RobustSettings(gps_latency_s=LATENCY_S, declination_deg=DECL_DEG))
    gi = 0
    for k, (t, a, g) in enumerate(sc.imu):
        while gi < len(sc.gps) and sc.gps[gi].t_mono_ns <= t:
            nav.on_gps(sc.gps[gi])
            gi += 1
        if k == 2000:
            nav.ekf.v[0] = math.nan  # simulate a numerical blow-up
        nav.on_imu(t, a, g)
        e = nav.estimate()
        if e is not None:
            check_finite(e)
    assert nav.status.resets == 1
    assert nav.health.last_reset_reason
    assert nav.status.phase == "navigating"


def test_settings_validation():
    with pytest.raises(ValueError):
        RobustSettings(gps_gate_prob=1.5)
    with pytest.raises(ValueError):
        RobustSettings(zupt_std_m_s=0.0)
    with pytest.raises(ValueError):
        RobustSettings(lever_arm_body_m=(0.0, math.nan, 0.0))
    for name in ("accel_lp_tau_s", "gravity_recovery_s", "tilt_reset_std_rad"):
        with pytest.raises(ValueError):
            RobustSettings(**{name: 0.0})


def _static_imu(nav: RobustNavigator, t0_s: float, t1_s: float, fs: float = 100.0) -> None:
    g = nav.ekf.g
    for k in range(int(round(t0_s * fs)), int(round(t1_s * fs))):
        nav.on_imu(int(1e9 + k * 1e9 / fs), np.array([0.0, 0.0, -g]), np.zeros(3))


@pytest.mark.parametrize("roll_deg, gated", [(60.0, True), (15.0, False)])
def test_tilt_recovery_after_persistent_gravity_rejection(roll_deg, gated):
    """A wrong, over-confident tilt is re-levelled after gravity_recovery_s and counted in
    health.tilt_resets: 60 deg off, the gravity updates are gated by their NIS; 15 deg off
    they pass the gate (gravity_std_m_s2 covers a translation's residual acceleration)
    but with a gain too small to bring the tilt back in any useful time (at 0.7 m/s^2 a
    10 deg error was still 7.8 deg after 20 s), so the distance itself (more than
    tilt_recovery_rad for as long) is the trigger."""
    s = RobustSettings(gps_latency_s=0.0, use_mag=False)
    nav = RobustNavigator(s)
    _static_imu(nav, 0.0, 6.0)  # rest calibration, then level at rest (low-pass settled)
    assert nav.phase == "waiting_gps" and nav.health.tilt_resets == 0
    ekf = nav.ekf
    ekf.q = [float(x) for x in euler_to_quat(math.radians(roll_deg), 0.0, 0.0)]
    ekf.P[6:8, :] = 0.0
    ekf.P[:, 6:8] = 0.0
    ekf.P[6, 6] = ekf.P[7, 7] = 1e-10  # "certain" of the wrong tilt
    _static_imu(nav, 6.0, 6.0 + s.gravity_recovery_s - 0.5)
    assert nav.health.tilt_resets == 0  # not before gravity_recovery_s
    roll, _, _ = quat_to_euler(np.array(nav.attitude_wxyz()))
    assert abs(math.degrees(roll)) > roll_deg - 3.0  # still wrong: no quick way back
    assert (nav.health.gravity_rejected > 0) == gated
    _static_imu(nav, 6.0 + s.gravity_recovery_s - 0.5, 20.0)
    h = nav.health
    assert h.tilt_resets == 1
    roll, pitch, _ = quat_to_euler(np.array(nav.attitude_wxyz()))
    # re-aligned: the accelerometer bias learned beside the wrong tilt went with it
    assert abs(math.degrees(roll)) < 0.2 and abs(math.degrees(pitch)) < 0.2
    assert max(abs(x) for x in nav.ekf.ba) < 0.05
    assert math.hypot(*nav.ekf.v) < 0.05  # the velocity it integrated meanwhile, reset too


def test_zupt_recovery_resets_an_over_confident_velocity_at_rest():
    """At rest with a velocity the filter is "certain" of, every ZUPT is gated by its NIS:
    after zupt_reset_s the velocity is reset to zero (health.zupt_resets), not left to
    integrate (the velocity analogue of the tilt re-level)."""
    s = RobustSettings(gps_latency_s=0.0, use_mag=False)
    nav = RobustNavigator(s)
    _static_imu(nav, 0.0, 6.0)
    ekf = nav.ekf
    ekf.v = [0.0, 0.8, -1.5]
    ekf.P[3:6, :] = 0.0
    ekf.P[:, 3:6] = 0.0
    ekf.P[3, 3] = ekf.P[4, 4] = ekf.P[5, 5] = 1e-10
    _static_imu(nav, 6.0, 6.0 + s.zupt_reset_s - 0.3)
    assert nav.health.zupt_resets == 0 and nav.health.zupt_gated > 0
    assert math.hypot(*ekf.v) > 1.0  # the gated ZUPTs did not bring it back
    _static_imu(nav, 6.0 + s.zupt_reset_s - 0.3, 10.0)
    assert nav.health.zupt_resets == 1
    assert math.hypot(*ekf.v) < 0.01


def test_unaided_translation_does_not_tilt():
    """Without GPS a back-and-forth translation (no rotation) must not leave a tilt:
    the accelerometer is low-passed and does not feed the accelerometer bias (the
    BROAD slow-translation failure: ba absorbed the translation, the tilt followed)."""
    s = RobustSettings(gps_latency_s=0.0, use_mag=False)
    nav = RobustNavigator(s)
    fs = 100.0
    _static_imu(nav, 0.0, 6.0, fs)
    g = nav.ekf.g
    for k in range(int(6.0 * fs), int(60.0 * fs)):
        t = k / fs - 6.0
        ax = 1.5 * math.sin(2 * math.pi * 0.4 * t)  # +-1.5 m/s^2 along x, 0.4 Hz
        ay = 1.0 * math.sin(2 * math.pi * 0.25 * t + 1.0)
        nav.on_imu(int(1e9 + k * 1e9 / fs), np.array([ax, ay, -g]), np.zeros(3))
    _static_imu(nav, 60.0, 70.0, fs)
    roll, pitch, _ = quat_to_euler(np.array(nav.attitude_wxyz()))
    assert abs(math.degrees(roll)) < 1.0 and abs(math.degrees(pitch)) < 1.0
    assert max(abs(b) for b in nav.accel_bias_m_s2[:2]) < 0.05


def test_estimate_is_a_pure_query():
    """issue 12: estimate() changes no state, so how often the MAVLink schedule asks for it
    cannot change the filter's numbers (batched covariance included)."""
    from fusion.ekf import EkfSettings

    def drive(ask_every):
        nav = RobustNavigator(RobustSettings(ekf=EkfSettings(cov_predict_every_n=5), calibration_s=1.0,
                                             gps_latency_s=0.0))
        t = 1_000_000_000
        for k in range(600):
            nav.on_imu(t, np.array([0.0, 0.0, -9.80665]), np.array([0.001, -0.002, 0.0005]))
            if k % 10 == 0:
                nav.on_gps(GpsFix(t_mono_ns=t, fix_type=GpsFixType.FIX_3D, lat_deg=37.5, lon_deg=127.0,
                                  alt_msl_m=30.0, h_acc_m=1.0, v_acc_m=2.0, speed_m_s=0.0, course_deg=0.0,
                                  satellites=10, time_utc=None))
            if ask_every and k % ask_every == 0:
                nav.estimate()
            t += 10_000_000
        return nav.ekf.P.copy(), list(nav.ekf.q), list(nav.ekf.p), nav.estimate()

    quiet, busy = drive(0), drive(3)
    assert np.array_equal(quiet[0], busy[0]) and quiet[1] == busy[1] and quiet[2] == busy[2]
    assert quiet[3] == busy[3]
