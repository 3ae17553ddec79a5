"""Mahony-Kp (eq 7-16), heading (eq 17 + tilt compensation), eq 18 DCM, gravity removal,
checked against scipy's Rotation and hand numbers."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.attitude import MahonyKp, predicted_down_body, roll_pitch_from_accel
from fusion.frames import quat_to_rotmat
from fusion.heading import (
    QuadrantCorrection,
    fit_quadrant_gains,
    tilt_compensated_heading_rad,
    true_heading_rad,
)
from fusion.ins import (
    VelocityIntegrator,
    dcm_from_euler,
    linear_accel_ned,
    linear_accel_ned_from_euler,
)

G = 9.80665


def rot(roll, pitch, yaw) -> Rotation:
    """Body -> NED, aerospace ZYX, by scipy (the independent reference)."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll])


def scipy_quat_wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def specific_force_at_rest(r: Rotation) -> np.ndarray:
    return r.inv().apply([0.0, 0.0, -G])


# ---------------------------------------------------------------- eq 9
@pytest.mark.parametrize("seed", range(5))
def test_eq9_is_the_third_row_of_the_rotation_matrix(seed):
    r = Rotation.random(random_state=seed)
    q = scipy_quat_wxyz(r)
    v = predicted_down_body(q)
    assert np.allclose(v, r.as_matrix()[2, :], atol=1e-12)
    # = NED down expressed in body axes
    assert np.allclose(v, r.inv().apply([0, 0, 1]), atol=1e-12)


def test_eq16_rotation_matrix_matches_scipy():
    r = rot(0.3, -0.2, 2.0)
    m = MahonyKp(1.0, scipy_quat_wxyz(r))
    assert np.allclose(m.rotation_matrix(), r.as_matrix(), atol=1e-12)


# ---------------------------------------------------------------- Mahony behaviour
@pytest.mark.parametrize("roll_deg,pitch_deg", [(20, 0), (0, 20), (-20, 0), (14, -14)])
def test_converges_to_level_from_a_20_degree_tilt(roll_deg, pitch_deg):
    # Truth: level, yaw 0.7 rad, at rest; the filter starts tilted, zero gyro.
    truth = rot(0.0, 0.0, 0.7)
    f = specific_force_at_rest(truth)
    m = MahonyKp(kp=1.0, q0=scipy_quat_wxyz(rot(math.radians(roll_deg), math.radians(pitch_deg), 0.7)))
    for _ in range(1000):  # 10 s at 100 Hz = 10 time constants
        m.update(np.zeros(3), f, 0.01)
    roll, pitch, yaw = m.euler()
    assert abs(roll) < math.radians(0.05) and abs(pitch) < math.radians(0.05)
    if roll_deg == 0 or pitch_deg == 0:
        # single-axis tilt: the correction axis is horizontal, the Euler yaw is untouched
        assert yaw == pytest.approx(0.7, abs=1e-9)


def test_sign_wrong_way_would_diverge():
    # The error must shrink monotonically: a sign error would grow it.
    f = specific_force_at_rest(rot(0, 0, 0))
    m = MahonyKp(kp=2.0, q0=scipy_quat_wxyz(rot(math.radians(20), 0, 0)))
    prev = 20.0
    for _ in range(50):
        m.update(np.zeros(3), f, 0.01)
        now = abs(math.degrees(m.euler()[0]))
        assert now < prev
        prev = now


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_pure_rotation_at_constant_rate_matches_scipy(axis):
    w = np.zeros(3)
    w[axis] = math.radians(30.0)  # 30 deg/s for 2 s
    q0 = rot(0.1, -0.05, 0.4)
    m = MahonyKp(kp=0.0, q0=scipy_quat_wxyz(q0))
    dt, n = 0.001, 2000
    for _ in range(n):
        m.update(w, np.array([np.nan, 0, 0]), dt)  # accel unusable: gyro only
    expected = q0 * Rotation.from_rotvec(w * dt * n)  # body rate: right-multiply
    got = Rotation.from_quat(np.roll(m.q, -1))
    assert (got.inv() * expected).magnitude() < math.radians(0.01)
    assert m.accel_corrections_skipped == n


def test_zero_accel_skips_the_correction():
    m = MahonyKp(kp=5.0, q0=scipy_quat_wxyz(rot(0.2, 0, 0)))
    m.update(np.zeros(3), np.zeros(3), 0.01)
    assert m.euler()[0] == pytest.approx(0.2, abs=1e-12)
    assert m.accel_corrections_skipped == 1


def test_initialise_from_accel_and_yaw_ops():
    r = rot(0.25, -0.4, 0.0)
    roll, pitch = roll_pitch_from_accel(specific_force_at_rest(r))
    assert roll == pytest.approx(0.25, abs=1e-12) and pitch == pytest.approx(-0.4, abs=1e-12)
    m = MahonyKp()
    m.initialise_from_accel(specific_force_at_rest(r), yaw_rad=1.0)
    assert Rotation.from_quat(np.roll(m.q, -1)).approx_equal(rot(0.25, -0.4, 1.0), atol=1e-9)
    m.rotate_yaw(0.5)
    assert Rotation.from_quat(np.roll(m.q, -1)).approx_equal(rot(0.25, -0.4, 1.5), atol=1e-9)
    m.set_yaw(-2.0)
    assert Rotation.from_quat(np.roll(m.q, -1)).approx_equal(rot(0.25, -0.4, -2.0), atol=1e-9)
    with pytest.raises(ValueError):
        MahonyKp(kp=-1.0)


# ---------------------------------------------------------------- eq 18, gravity removal
@pytest.mark.parametrize(
    "roll,pitch,yaw", [(0, 0, 0), (0.3, 0.2, 1.1), (-1.2, 0.7, -2.9), (2.5, -1.4, 3.1), (0.01, 1.5, 0.5)]
)
def test_eq18_dcm_matches_scipy(roll, pitch, yaw):
    ref = rot(roll, pitch, yaw).as_matrix()
    assert np.allclose(dcm_from_euler(roll, pitch, yaw), ref, atol=1e-12)
    # and the quaternion path (eq 16) agrees
    assert np.allclose(quat_to_rotmat(scipy_quat_wxyz(rot(roll, pitch, yaw))), ref, atol=1e-12)


@pytest.mark.parametrize("roll,pitch,yaw", [(0, 0, 0), (0.3, 0.2, 1.1), (-0.8, 0.4, -2.0)])
def test_gravity_removal_gives_zero_at_rest_and_true_accel_moving(roll, pitch, yaw):
    r = rot(roll, pitch, yaw)
    f = specific_force_at_rest(r)
    assert np.allclose(linear_accel_ned(dcm_from_euler(roll, pitch, yaw), f, G), 0, atol=1e-12)
    a_true = np.array([0.5, -1.0, 0.2])
    f_moving = r.inv().apply(a_true - np.array([0, 0, G]))
    got = linear_accel_ned_from_euler(roll, pitch, yaw, *f_moving, G)
    assert np.allclose(got, a_true, atol=1e-12)


def test_eq19_velocity_integration_and_leak():
    v = VelocityIntegrator()
    for _ in range(100):
        v.integrate(0.5, -0.2, 0.1, 0.01)
    assert np.allclose(v.v_ned_m_s, (0.5, -0.2, 0.1))
    v.anchor(1.0, None, None)
    assert v.v_ned_m_s == pytest.approx((1.0, -0.2, 0.1))
    v.leak_down(5.0, 5.0)
    assert v.vd == pytest.approx(0.1 / math.e)


# ---------------------------------------------------------------- heading
FIELD_NED_UT = np.array([27.0, 0.0, 40.0])  # magnetic north frame: horizontal 27 uT, dip down


@pytest.mark.parametrize(
    "roll,pitch,yaw",
    [(0, 0, 0.0), (0, 0, 1.0), (0.3, -0.2, 2.5), (-0.5, 0.4, -1.7), (0.1, 0.6, -3.0), (0.7, 0.1, 0.2)],
)
def test_tilt_compensated_heading_recovers_yaw(roll, pitch, yaw):
    mag_body = rot(roll, pitch, yaw).inv().apply(FIELD_NED_UT)
    h = tilt_compensated_heading_rad(mag_body, roll, pitch)
    assert math.remainder(h - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_declination_gives_true_heading():
    decl = 8.5  # east
    # Field points to magnetic north, which is 8.5 deg east of true north.
    d = math.radians(decl)
    field_true_ned = np.array([27.0 * math.cos(d), 27.0 * math.sin(d), 40.0])
    yaw_true = math.radians(100.0)
    mag_body = rot(0.2, 0.1, yaw_true).inv().apply(field_true_ned)
    h = true_heading_rad(mag_body, 0.2, 0.1, declination_deg=decl)
    assert h == pytest.approx(yaw_true, abs=1e-9)


def test_quadrant_correction_identity_and_gains():
    assert QuadrantCorrection()(123.4) == pytest.approx(123.4)
    qc = QuadrantCorrection(gains=(1.1, 1.0, 0.95, 1.02))
    assert qc(45.0) == pytest.approx(49.5)
    assert qc(200.0) == pytest.approx(190.0)
    assert qc(300.0) == pytest.approx(306.0)
    with pytest.raises(ValueError):
        QuadrantCorrection(bounds_deg=(0, 90, 80, 270, 360))


def test_fit_quadrant_gains_recovers_known_gains():
    rng = np.random.default_rng(3)
    gains = (1.04, 0.98, 1.01, 0.995)
    true = rng.uniform(0, 360, 400)
    # measured = true / gain of the measured heading's interval (so gain * measured = true)
    measured = np.empty_like(true)
    for i, t in enumerate(true):
        for g in gains:
            m = t / g
            k = min(int(m // 90), 3)
            if gains[k] == g and 0 <= m < 360:
                measured[i] = m
                break
        else:
            measured[i] = np.nan
    ok = np.isfinite(measured)
    measured = measured[ok] + rng.normal(0, 0.05, ok.sum())
    fit = fit_quadrant_gains(measured, true[ok])
    assert np.allclose(fit.gains, gains, atol=2e-3)
    # Interval without data keeps gain 1
    fit = fit_quadrant_gains([10.0, 20.0], [11.0, 22.0])
    assert fit.gains[0] == pytest.approx(1.1, abs=1e-3) and fit.gains[1:] == (1.0, 1.0, 1.0)
