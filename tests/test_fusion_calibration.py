"""Zero control (eq 2-5), rest calibrator, magnetometer eq 6."""

import numpy as np
import pytest

from fusion.calibration import (
    CalibrationSettings,
    MagIronCalibration,
    RestCalibrator,
    correct_mag_iron,
    mean_offset,
    zero_control,
)

G = 9.80665


def test_zero_control_hand_example():
    # ave = 0.0123, eps = 0.001, Omega = 0.0005: subtract eps 12 times -> 0.0003, inside.
    r = zero_control([0.0123], 0.001, 0.0005)
    assert r.count_a == (0,) and r.count_b == (12,)
    assert r.correction[0] == pytest.approx(-0.012)
    assert abs(r.residual[0]) <= 0.0005
    # negative average: C_a counts
    r = zero_control([-0.0047], 0.001, 0.0005)
    assert r.count_a == (5,) and r.count_b == (0,) and r.correction[0] == pytest.approx(0.005)
    # already inside: no step
    assert zero_control([0.0002], 0.001, 0.0005).correction == (0.0,)


def test_zero_control_converges_to_the_mean_within_omega_gravity_on_z():
    rng = np.random.default_rng(1)
    bias = np.array([0.12, -0.07, 0.2])
    samples = np.array([0.0, 0.0, -G]) + bias + rng.normal(0, 0.03, (300, 3))
    target = (0.0, 0.0, -G)
    omega, eps = 1e-3, 1e-3
    r = zero_control(samples.mean(axis=0), eps, omega, target)
    direct = mean_offset(samples, target)
    assert np.all(np.abs(np.array(r.correction) - direct) <= omega + 1e-12)
    corrected_mean = samples.mean(axis=0) + np.array(r.correction)
    # gravity stays on z: x, y go to 0, z to -g (not to 0)
    assert np.allclose(corrected_mean, target, atol=omega)
    assert corrected_mean[2] == pytest.approx(-G, abs=omega)


def test_zero_control_rejects_steps_that_can_oscillate():
    with pytest.raises(ValueError):
        zero_control([1.0], epsilon=0.3, omega=0.1)
    with pytest.raises(ValueError):
        zero_control([1.0], epsilon=0.001, omega=0.001, max_steps=10)


@pytest.mark.parametrize("method", ["zero_control", "mean"])
def test_rest_calibrator(method):
    rng = np.random.default_rng(2)
    gb = np.array([0.01, -0.02, 0.005])
    ab = np.array([0.05, -0.08, 0.15])
    cal = RestCalibrator(CalibrationSettings(duration_s=2.0, method=method))
    t = 0
    while not cal.done:
        a = np.array([0.0, 0.0, -G]) + ab + rng.normal(0, 0.02, 3)
        w = gb + rng.normal(0, 0.002, 3)
        assert cal.add(t, a, w)
        t += 10_000_000
    assert not cal.add(t - 10_000_000, a, w)  # same time as the last: out of order
    assert not cal.add(t + 1, [np.nan, 0, 0], w)  # non-finite
    res = cal.result(gravity_m_s2=G)
    assert res.sample_count == 201
    tol = 1e-3 + 4 * 0.02 / np.sqrt(201)
    assert np.allclose(res.gyro_bias_rad_s, gb, atol=1e-4 + 4 * 0.002 / np.sqrt(201))
    assert np.allclose(res.accel_bias_m_s2, ab, atol=tol)
    assert np.allclose(res.accel_std_m_s2, 0.02, rtol=0.2)
    assert np.allclose(res.gyro_std_rad_s, 0.002, rtol=0.2)
    assert res.gravity_m_s2 == G and res.method == method


def test_calibration_settings_validation():
    with pytest.raises(ValueError):
        CalibrationSettings(duration_s=0)
    with pytest.raises(ValueError):
        CalibrationSettings(method="magic")
    with pytest.raises(ValueError):
        CalibrationSettings(accel_epsilon_m_s2=1.0, accel_omega_m_s2=0.1)


def test_mag_eq6_hand_numbers():
    cal = MagIronCalibration(soft_iron_x=1.1, soft_iron_y=0.9, hard_iron_x_ut=-3.0, hard_iron_y_ut=2.0)
    out = correct_mag_iron(np.array([10.0, 20.0, -40.0]), cal)
    assert np.allclose(out, [1.1 * 10 - 3.0, 0.9 * 20 + 2.0, -40.0])
    with pytest.raises(ValueError):
        MagIronCalibration(soft_iron_x=0.0)
