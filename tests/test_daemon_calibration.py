"""The daemon folds the installation calibration and the mounting into one affine map per
sensor; it must equal applying CalibrationSet's corrections, then the mounting rotation."""

import json
import math
import os
import re
import subprocess

import numpy as np
import pytest

from conftest import REPO, companion_cmd, demo_cmd

from companion.daemon import load_calibration, sensor_to_body_maps
from fusion.calibration_fit import CalibrationSet
from fusion.frames import mounting_matrix


def _cal():
    T = ((1.01, 0.0, 0.0), (0.004, 0.99, 0.0), (-0.003, 0.002, 1.02))
    soft = ((1.05, 0.02, 0.0), (0.02, 0.97, 0.01), (0.0, 0.01, 1.0))
    return CalibrationSet(created_utc="2026-12-14T20:00:00Z", accel_T=T, accel_bias_m_s2=(0.05, -0.1, 0.2),
                          gyro_bias_rad_s=(0.01, 0.0, 0.0), mag_hard_iron_ut=(12.0, -7.0, 3.0),
                          mag_soft_iron=soft)


def test_maps_equal_correct_then_mount():
    cal, mount = _cal(), mounting_matrix("chip_up_x_forward")
    (aA, ac), (gA, gc), (mA, mc) = sensor_to_body_maps(mount, cal)
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, w, m = rng.normal(0, 10, 3), rng.normal(0, 1, 3), rng.normal(0, 40, 3)
        np.testing.assert_allclose(aA @ a - ac, mount @ cal.correct_accel(a), atol=1e-12)
        np.testing.assert_allclose(mA @ m - mc, mount @ cal.correct_mag(m), atol=1e-12)
        np.testing.assert_allclose(gA @ w - gc, mount @ w, atol=1e-15)  # gyro bias: at-rest calibration
    (aA, ac), _, _ = sensor_to_body_maps(mount, None)
    assert np.array_equal(aA, mount) and not ac.any()


def test_load_calibration_never_raises(tmp_path):
    assert load_calibration("")[0] is None
    cal, why = load_calibration(str(tmp_path / "none.json"))
    assert cal is None and "does not exist" in why
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 99}')
    assert load_calibration(str(bad))[0] is None
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_cal().to_dict()))
    assert load_calibration(str(good))[0] == _cal()


# --- calibrate --sim measures the demo's own unit: applying it never makes things worse --------
_ERR = re.compile(r"attitude max (\d+\.\d+) deg, RMS (\d+\.\d+) deg")


def _demo_attitude_error(tmp_path, *extra: str) -> tuple[float, float]:
    r = subprocess.run(demo_cmd(tmp_path, 14) + ["--no-log", *extra], cwd=REPO,
                       capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr[-2000:]
    m = _ERR.search(r.stdout)
    assert m, r.stdout[-2000:]
    return float(m.group(1)), float(m.group(2))


@pytest.mark.slow
def test_sim_calibration_applied_to_the_demo_does_not_grow_the_error(tmp_path):
    cal = tmp_path / "cal.json"
    for what in ("imu", "mag"):
        r = subprocess.run(companion_cmd("calibrate", what, "--sim", "--yes", "--out", str(cal)),
                           cwd=tmp_path, capture_output=True, text=True, timeout=120,
                           stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert r.returncode == 0, r.stdout + r.stderr
        assert "the unit of `companion demo --seed 0`" in r.stdout
    cs = CalibrationSet.from_dict(json.loads(cal.read_text()))
    assert cs.accel_poses == 12 and cs.mag_rms_residual_ut is not None
    max_without, rms_without = _demo_attitude_error(tmp_path)
    max_with, rms_with = _demo_attitude_error(tmp_path, "--calibration", str(cal))
    # the same unit: the fit removes its (small) residual errors; it must not add any
    assert rms_with <= rms_without * 1.1 + 0.1, (rms_with, rms_without)
    assert max_with <= max_without * 1.1 + 0.3, (max_with, max_without)
    assert max_with < 5.0


def test_demo_calibration_file_must_exist(tmp_path):
    r = subprocess.run(demo_cmd(tmp_path, 1) + ["--calibration", str(tmp_path / "none.json")],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--calibration" in r.stderr


def test_a_fitted_accelerometer_gives_the_filter_the_calibrated_bias_prior():
    """fusion.robust.CALIBRATED_ACCEL_BIAS_STD_M_S2 (docs/robust.md "Tilt"): with an
    accelerometer fit in the applied calibration the prior is what the fit leaves (the
    zero-g temperature drift), without one the uncalibrated prior."""
    from companion.config import Config
    from companion.daemon import make_navigator
    from fusion.calibration_fit import CalibrationSet
    from fusion.ekf import EkfSettings
    from fusion.robust import CALIBRATED_ACCEL_BIAS_STD_M_S2

    cfg = Config()
    uncal = EkfSettings().init_accel_bias_std_m_s2
    assert make_navigator(cfg).settings.ekf.init_accel_bias_std_m_s2 == uncal
    gyro_only = CalibrationSet(created_utc="2026-12-20T00:00:00Z", gyro_bias_rad_s=(0.01, 0.0, 0.0))
    assert make_navigator(cfg, gyro_only).settings.ekf.init_accel_bias_std_m_s2 == uncal
    fitted = CalibrationSet(created_utc="2026-12-20T00:00:00Z", accel_bias_m_s2=(0.1, -0.2, 0.05),
                            accel_rms_residual_m_s2=0.01, accel_poses=6)
    nav = make_navigator(cfg, fitted)
    assert nav.settings.ekf.init_accel_bias_std_m_s2 == CALIBRATED_ACCEL_BIAS_STD_M_S2 < uncal
    assert math.sqrt(nav.covariance()[12, 12]) == pytest.approx(CALIBRATED_ACCEL_BIAS_STD_M_S2)
