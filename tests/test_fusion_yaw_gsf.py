"""``fusion.yaw_gsf``: EKF-GSF yaw estimator (after PX4 ``EKFGSF_yaw``) on synthetic
IMU + GPS streams from analytic kinematics (``tests/yaw_gsf_sim.py``)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from fusion.yaw_gsf import YawGsf, YawGsfSettings
from yaw_gsf_sim import make_stream

CAR = YawGsfSettings(ground_vehicle_accel_compensation=True)
PX4 = YawGsfSettings(gps_accel_compensation=False)  # PX4's AHRS: no compensation without airspeed
# the GSF does not learn the gyro z bias (PX4 takes it from the main EKF); a small one
GYRO_BIAS = (0.003, -0.002, 0.001)


def run(stream, gsf, outlier_at=None):
    """Feed the stream; rows (t, active, valid, err_rad, std_rad) per IMU step."""
    gps = dict(zip(stream.gps_idx.tolist(), stream.gps_vel.tolist()))
    rows = []
    for k in range(len(stream.t)):
        gsf.predict(stream.dt, stream.del_ang[k], stream.del_vel[k])
        if k in gps:
            v = gps[k]
            if outlier_at is not None and abs(stream.t[k] - outlier_at) < 0.5 * stream.dt * 20:
                v = [v[0] + 25.0, v[1] - 20.0]
            gsf.fuse_velocity(v, stream.gps_std)
        if gsf.is_active:
            err = math.remainder(gsf.yaw_rad - stream.yaw_true[k], 2 * math.pi)
            rows.append((stream.t[k], 1.0, float(gsf.is_valid), err, math.sqrt(gsf.yaw_var_rad2)))
        else:
            rows.append((stream.t[k], 0.0, 0.0, math.nan, math.nan))
    return np.array(rows)


def summary(rows, t_maneuver):
    valid = rows[rows[:, 2] == 1]
    t_valid = valid[0, 0] if len(valid) else math.inf
    late = valid[valid[:, 0] >= t_valid + 5.0]
    return dict(t_conv=t_valid - t_maneuver,
                max_err_deg_late=math.degrees(np.abs(late[:, 3]).max()),
                final_err_deg=math.degrees(abs(valid[-1, 3])),
                max_nsig=float((np.abs(valid[:, 3]) / valid[:, 4]).max()),
                frac_beyond_3sig=float((np.abs(valid[:, 3]) > 3 * valid[:, 4]).mean()))


@pytest.mark.parametrize("yaw0_deg", [0.0, 90.0, 180.0, -135.0])
def test_car_converges_from_any_heading(yaw0_deg):
    st = make_stream("car", yaw0_deg, duration_s=26.0, seed=int(yaw0_deg) % 7 + 1,
                     gyro_bias=GYRO_BIAS, t_straight=10.0)
    gsf = YawGsf(CAR)
    rows = run(st, gsf)
    # straight at constant velocity (10 m/s) for 10 s: fusing, but yaw unobservable
    straight = rows[rows[:, 0] < 10.0]
    assert straight[-1, 1] == 1  # velocity fusion started (speed above the gate)
    assert not straight[:, 2].any()
    assert math.degrees(straight[-1, 4]) > 60  # the spread of the bank, honestly large
    s = summary(rows, 10.0)
    print(yaw0_deg, {k: round(v, 3) for k, v in s.items()})
    assert s["t_conv"] < 5.0  # valid within 5 s of the first turn
    assert s["max_err_deg_late"] < 5.0  # within 5 deg from 5 s after valid on
    assert s["final_err_deg"] < 5.0
    assert s["max_nsig"] < 3.0  # honest variance: the error stays within 3 sigma
    assert gsf.n_resets == 0 and gsf.n_rejected == 0


@pytest.mark.parametrize("yaw0_deg", [0.0, -135.0])
def test_copter_converges(yaw0_deg):
    st = make_stream("copter", yaw0_deg, duration_s=26.0, seed=3, gyro_bias=GYRO_BIAS,
                     t_hover=8.0)
    gsf = YawGsf(PX4)
    rows = run(st, gsf)
    assert not rows[rows[:, 0] < 8.0, 1].any()  # hovering: below the speed gate, inactive
    s = summary(rows, 8.0)
    print(yaw0_deg, {k: round(v, 3) for k, v in s.items()})
    assert s["t_conv"] < 5.0
    assert s["max_err_deg_late"] < 10.0
    assert s["final_err_deg"] < 5.0
    # PX4's composite variance is optimistic here: the AHRS tilt follows the thrust axis
    # under sustained acceleration (see docs/robust.md); it is within 3 sigma most of the
    # time (~70 %) and within 5 sigma always.
    assert s["frac_beyond_3sig"] < 0.4 and s["max_nsig"] < 5.0


def test_stationary_start_is_never_valid():
    st = make_stream("car", 45.0, duration_s=8.0, t_straight=20.0, gyro_bias=GYRO_BIAS)
    st.gps_vel[:] = np.random.default_rng(5).normal(0, 0.1, st.gps_vel.shape)  # parked
    st.del_vel[:] = np.array([0.0, 0.0, -9.80665 * st.dt]) + np.random.default_rng(6).normal(
        0, 0.05 * st.dt, st.del_vel.shape)
    gsf = YawGsf(CAR)
    rows = run(st, gsf)
    assert gsf.tilt_aligned and not gsf.is_active and not rows[:, 2].any()
    assert math.isnan(gsf.yaw_rad) and gsf.yaw_var_rad2 == pytest.approx((2 * math.pi) ** 2)
    # with the speed gate off it fuses the zero velocity, but the yaw stays unobservable
    gsf = YawGsf(YawGsfSettings(gps_vel_min_speed_m_s=0.0))
    rows = run(st, gsf)
    assert gsf.is_active and gsf.n_fused > 30 and not rows[:, 2].any()
    assert math.sqrt(gsf.yaw_var_rad2) > math.radians(60)
    assert max(gsf.weights) < 0.3  # the weights stay (nearly) uniform


def test_outlier_does_not_break_it():
    st = make_stream("car", -135.0, duration_s=22.0, seed=2, gyro_bias=GYRO_BIAS)
    gsf = YawGsf(CAR)
    rows = run(st, gsf, outlier_at=18.0)
    assert gsf.n_outliers == 1 and gsf.n_resets == 0
    after = rows[rows[:, 0] >= 18.0]
    assert after[:, 2].all()  # stays valid through the outlier
    assert math.degrees(np.abs(after[:, 3]).max()) < 5.0


def test_nonfinite_inputs_are_ignored_and_counted():
    st = make_stream("car", 90.0, duration_s=13.0, gyro_bias=GYRO_BIAS)
    gsf = YawGsf(CAR)
    run(st, gsf)
    before = (gsf.yaw_rad, gsf.yaw_var_rad2, gsf.n_fused, gsf.weights)
    gsf.predict(0.01, (math.nan, 0, 0), (0, 0, -0.098))
    gsf.predict(0.01, (0, 0, 0), (0, math.inf, -0.098))
    gsf.predict(math.nan, (0, 0, 0), (0, 0, -0.098))
    gsf.predict(0.0, (0, 0, 0), (0, 0, -0.098))
    gsf.predict(5.0, (0, 0, 0), (0, 0, -49.0))  # longer than max_dt_s
    gsf.predict_rate((0, math.nan, 0), (0, 0, -9.8), 0.01)
    gsf.fuse_velocity((math.nan, 1.0), 0.2)
    gsf.fuse_velocity((1.0, 1.0), math.nan)
    gsf.fuse_velocity((1.0, 1.0), -1.0)
    gsf.fuse_velocity((1.0,), 0.2)
    gsf.set_gyro_bias((0, math.nan, 0))
    assert gsf.n_rejected == 11
    assert (gsf.yaw_rad, gsf.yaw_var_rad2, gsf.n_fused, gsf.weights) == before


def test_reset_and_restart():
    st = make_stream("car", 180.0, duration_s=14.0, gyro_bias=GYRO_BIAS)
    gsf = YawGsf(CAR)
    run(st, gsf)
    assert gsf.is_valid
    gsf.reset()
    assert not gsf.is_active and not gsf.is_valid and not gsf.tilt_aligned
    assert gsf.n_fused == 0 and math.isnan(gsf.yaw_rad)
    rows = run(st, gsf)  # the same stream again: same result as a fresh estimator
    fresh = run(st, YawGsf(CAR))
    np.testing.assert_array_equal(rows, fresh)


def test_initialisation_follows_px4():
    gsf = YawGsf()
    assert not gsf.align_tilt((0.0, 0.0, 0.0))
    for _ in range(3):  # outside 0.9..1.1 g: no tilt alignment
        gsf.predict(0.01, (0, 0, 0), (0, 0, -0.12))
    assert not gsf.tilt_aligned
    gsf.predict(0.01, (0, 0, 0), (0, 0, -0.098))
    assert gsf.tilt_aligned
    gsf.fuse_velocity((0.3, 0.0), 0.2)  # below the 0.5 m/s start gate
    assert not gsf.is_active
    gsf.fuse_velocity((3.0, 4.0), 0.2)
    assert gsf.is_active and gsf.n_fused == 0
    yaws = np.degrees(gsf.model_yaws_rad)
    np.testing.assert_allclose(yaws, [-144, -72, 0, 72, 144], atol=1e-9)  # -pi + (i+1/2) 2pi/5
    assert gsf.weights == pytest.approx([0.2] * 5)
    assert gsf.yaw_var_rad2 > math.radians(36) ** 2
    # ahrsAlignYaw: each AHRS carries its model's yaw (after a predict, the EKF yaw = AHRS yaw)
    gsf.predict(0.01, (0, 0, 0), (0, 0, -0.098))
    np.testing.assert_allclose(np.degrees(gsf.model_yaws_rad), [-144, -72, 0, 72, 144], atol=1e-6)


def test_tilt_alignment_of_a_tilted_body():
    from scipy.spatial.transform import Rotation
    att = Rotation.from_euler("ZYX", [0.0, 0.2, -0.3])
    f_body = att.inv().apply([0.0, 0.0, -9.80665])
    gsf = YawGsf()
    assert gsf.align_tilt(f_body)
    gsf.fuse_velocity((5.0, 0.0), 0.2)
    R = gsf.ahrs_rotations()[2]  # the model with yaw 0
    np.testing.assert_allclose(Rotation.from_matrix(R).as_euler("ZYX"), [0.0, 0.2, -0.3],
                               atol=1e-9)


@pytest.mark.parametrize("bad", [dict(n_models=1), dict(tilt_gain_1_s=0.0),
                                 dict(accel_noise_m_s2=math.nan), dict(min_weight=0.5),
                                 dict(align_accel_norm_low_g=1.2), dict(gps_vel_min_speed_m_s=-1),
                                 dict(valid_min_fusions=-1), dict(max_consecutive_outliers=0)])
def test_settings_are_validated(bad):
    with pytest.raises(ValueError):
        YawGsfSettings(**bad)


def test_cost_per_step():
    gsf = YawGsf()
    gsf.predict(0.01, (0, 0, 0), (0, 0, -0.098))
    gsf.fuse_velocity((5.0, 0.0), 0.2)
    n = 500
    t0 = time.perf_counter()
    for _ in range(n):
        gsf.predict(0.01, (0.001, 0.002, 0.003), (0.01, 0.0, -0.098))
    per = (time.perf_counter() - t0) / n
    print(f"predict: {per * 1e6:.0f} us")
    assert per < 2e-3  # well under the 10 ms of a 100 Hz step, even on a loaded machine


def test_gyro_z_bias_from_the_main_filter():
    """The GSF does not learn the z bias of a level vehicle; PX4 copies the main EKF's gyro
    bias into the AHRS bank when fusion starts (``set_gyro_bias``)."""
    bias = (0.003, -0.002, 0.006)  # 0.34 deg/s about z
    st = make_stream("car", 30.0, duration_s=26.0, seed=4, gyro_bias=bias)
    plain = summary(run(st, YawGsf(CAR)), 10.0)
    gsf = YawGsf(CAR)
    gsf.set_gyro_bias(bias)
    given = summary(run(st, gsf), 10.0)
    print({k: round(v, 2) for k, v in plain.items()}, {k: round(v, 2) for k, v in given.items()})
    assert plain["max_err_deg_late"] > 5.0 and plain["frac_beyond_3sig"] > 0.2
    assert given["max_err_deg_late"] < 3.0 and given["max_nsig"] < 3.0


def test_car_without_accel_compensation_is_biased():
    """PX4's AHRS (no airspeed: no compensation) lets a car's accelerations pull the tilt;
    the leaked gravity biases the yaw: the reason for deviation 3."""
    st = make_stream("car", 30.0, duration_s=26.0, seed=4, gyro_bias=GYRO_BIAS)
    s = summary(run(st, YawGsf(PX4)), 10.0)
    print({k: round(v, 2) for k, v in s.items()})
    assert s["max_err_deg_late"] > 10.0


GPS_ACC = YawGsfSettings()  # the default: deviation 8


@pytest.mark.parametrize("kind,yaw0_deg", [("car", 0.0), ("car", 180.0), ("car", -135.0),
                                           ("copter", 0.0), ("copter", -135.0)])
def test_gps_acceleration_compensation_works_for_any_vehicle(kind, yaw0_deg):
    """Deviation 8: the GPS-measured acceleration, rotated into each model's own frame,
    removed before the AHRS tilt correction; no assumption on the vehicle (no side-slip
    model), so one setting serves the car and the copter."""
    kw = dict(t_straight=10.0) if kind == "car" else dict(t_hover=8.0)
    t_man = 10.0 if kind == "car" else 8.0
    st = make_stream(kind, yaw0_deg, duration_s=26.0, seed=int(yaw0_deg) % 5 + 2,
                     gyro_bias=GYRO_BIAS, **kw)
    gsf = YawGsf(GPS_ACC)
    s = summary(run(st, gsf), t_man)
    print(kind, yaw0_deg, {k: round(v, 3) for k, v in s.items()})
    assert s["t_conv"] < 5.0
    assert s["max_err_deg_late"] < 5.0
    assert s["final_err_deg"] < 4.0
    assert s["frac_beyond_3sig"] < 0.1 and s["max_nsig"] < 4.0
