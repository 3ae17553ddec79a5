"""``companion calibrate imu|mag --sim``: the guided procedure end to end on the simulator
(subprocesses), checked against the errors the simulator injected."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion import calibrate as cal
from drivers.sim.poses import PoseTrajectory, calibration_demo_error_model, expected_calibration
from fusion.calibration_fit import CalibrationSet

REPO = Path(__file__).resolve().parents[1]


def _cmd(*args: str) -> list[str]:
    """Through ``companion.cli`` once it registers the sub-command, else the module."""
    cli_src = (REPO / "companion" / "cli.py").read_text(encoding="utf-8")
    mod = "companion.cli" if "calibrate" in cli_src else "companion.calibrate"
    return [sys.executable, "-m", mod, "calibrate", *args]


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(*args), cwd=cwd, capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO)})


def _load(path: Path) -> CalibrationSet:
    return CalibrationSet.from_dict(json.loads(path.read_text()))


@pytest.fixture(scope="module")
def imu_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    out = d / "calibration.json"
    p = _run("imu", "--sim", "--sim-raw", "--yes", "--out", str(out), cwd=d)
    return p, out


def test_imu_sim_recovers_injected_errors(imu_run):
    p, out = imu_run
    assert p.returncode == 0, p.stdout + p.stderr
    assert "verdict: good:" in p.stdout
    assert p.stdout.count("pose 12/12") == 1 and "NOT STILL" not in p.stdout
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    cs = _load(out)
    exp = expected_calibration(calibration_demo_error_model(0))
    # 200 samples/pose of 0.026 m/s^2 noise: ~2e-4 relative per T entry, ~2e-3 m/s^2 per bias
    np.testing.assert_allclose(np.array(cs.accel_T), exp["accel_T"], atol=2e-3)
    np.testing.assert_allclose(np.array(cs.accel_bias_m_s2), exp["accel_bias_m_s2"], atol=0.01)
    # the injected errors are large compared with the tolerances: the fit really did something
    assert np.max(np.abs(exp["accel_bias_m_s2"])) > 0.1
    assert np.max(np.abs(exp["accel_T"] - np.eye(3))) > 0.01
    # gyro: constant bias + a 2e-5 rad/s/sqrt(s) random walk, 300 samples of 6e-4 noise
    np.testing.assert_allclose(np.array(cs.gyro_bias_rad_s), exp["gyro_bias_rad_s"], atol=3e-4)
    assert cs.accel_poses == 12 and cs.accel_rms_residual_m_s2 < 0.01
    assert cs.mag_rms_residual_ut is None and np.allclose(cs.mag_soft_iron, np.eye(3))


def test_mag_sim_recovers_iron_and_keeps_imu_half(imu_run, tmp_path):
    _, imu_out = imu_run
    out = tmp_path / "calibration.json"
    out.write_bytes(imu_out.read_bytes())
    before = _load(out)
    p = _run("mag", "--sim", "--sim-raw", "--yes", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "verdict: good:" in p.stdout and "merged with the existing file" in p.stdout
    cs = _load(out)
    exp = expected_calibration(calibration_demo_error_model(0))
    np.testing.assert_allclose(np.array(cs.mag_hard_iron_ut), exp["mag_hard_iron_ut"], atol=0.3)
    W = np.array(cs.mag_soft_iron)
    S = exp["mag_soft_iron_inv"]
    np.testing.assert_allclose(W / np.cbrt(np.linalg.det(W)), S / np.cbrt(np.linalg.det(S)), atol=0.01)
    assert np.max(np.abs(exp["mag_hard_iron_ut"])) > 5.0
    assert cs.mag_octants_covered == 8 and cs.mag_sphere_coverage >= cal.MAG_GOOD["coverage"]
    # the accelerometer/gyro half of the existing file is kept
    assert cs.accel_T == before.accel_T and cs.gyro_bias_rad_s == before.gyro_bias_rad_s
    assert cs.accel_poses == 12


def test_non_still_pose_is_detected_and_redone(tmp_path):
    out = tmp_path / "c.json"
    p = _run("imu", "--sim", "--sim-raw", "--yes", "--out", str(out), "--sim-shake", "3", cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    lines = p.stdout.splitlines()
    bad = [ln for ln in lines if ln.strip().startswith("pose 3:") and "NOT STILL" in ln]
    good = [ln for ln in lines if ln.strip().startswith("pose 3:") and ln.endswith(": still")]
    assert len(bad) == 1 and "redo (attempt 1/3)" in bad[0] and len(good) == 1
    assert "12 poses (12 distinct, 1 redone)" in p.stdout
    assert "verdict: good:" in p.stdout
    exp = expected_calibration(calibration_demo_error_model(0))
    np.testing.assert_allclose(np.array(_load(out).accel_T), exp["accel_T"], atol=2e-3)


def test_shaken_rest_step_is_redone(tmp_path):
    p = _run("imu", "--sim", "--yes", "--out", str(tmp_path / "c.json"), "--sim-shake", "0", cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "not still (" in p.stdout and "gyro std" in p.stdout


def test_without_yes_and_no_input_aborts(tmp_path):
    out = tmp_path / "c.json"
    p = _run("imu", "--sim", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 1 and "--yes" in p.stderr and not out.exists()


def test_sim_default_output_is_not_the_daemon_file(tmp_path):
    args = SimpleNamespace(out=None, sim=True)
    assert cal._out_path(args, None) == Path(cal.SIM_DEFAULT_OUT)
    cfg = SimpleNamespace(fusion=SimpleNamespace())
    assert cal._out_path(SimpleNamespace(out=None, sim=False), cfg) == Path(cal.DEFAULT_CALIBRATION_FILE)
    cfg = SimpleNamespace(fusion=SimpleNamespace(calibration_file=str(tmp_path / "x.json")))
    assert cal._out_path(SimpleNamespace(out=None, sim=False), cfg) == tmp_path / "x.json"


def test_verdicts_thresholds():
    def afit(rms, t, b):
        return SimpleNamespace(model="full", rms_residual_m_s2=rms, param_std=np.array([t] * 6 + [b] * 3))

    assert cal.accel_verdict(afit(0.01, 0.001, 0.005))[0] == "good"
    assert cal.accel_verdict(afit(0.03, 0.001, 0.005))[0] == "acceptable"
    assert cal.accel_verdict(afit(0.01, 0.004, 0.005))[0] == "acceptable"
    assert cal.accel_verdict(afit(0.01, 0.001, 0.05))[0] == "poor"

    def mfit(rms, cov, octs):
        return SimpleNamespace(rms_residual_ut=rms, sphere_coverage=cov, octants_covered=octs)

    assert cal.mag_verdict(mfit(0.6, 0.6, 8))[0] == "good"
    assert cal.mag_verdict(mfit(0.6, 0.4, 8))[0] == "acceptable"
    assert cal.mag_verdict(mfit(2.0, 0.6, 7))[0] == "acceptable"
    assert cal.mag_verdict(mfit(0.6, 0.2, 8))[0] == "poor"


def test_write_atomic_and_unusable_existing_file(tmp_path):
    out = tmp_path / "sub" / "c.json"
    new = CalibrationSet(created_utc="2026-01-01T00:00:00+00:00", gyro_bias_rad_s=(0.1, 0.2, 0.3))
    cal.write_atomic(out, new.to_dict())
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    assert [p.name for p in out.parent.iterdir()] == ["c.json"]  # no temporary left
    existing, note = cal.load_existing(out)
    assert existing == new and "merged" in note
    out.write_text("{not json")
    existing, note = cal.load_existing(out)
    assert existing is None and "not usable" in note
    # merge keeps the other half
    mag = CalibrationSet(created_utc="2026-01-01T00:00:00+00:00", mag_hard_iron_ut=(1.0, 2.0, 3.0),
                         mag_rms_residual_ut=0.5)
    m = cal.merge(new, mag, "imu")
    assert m.mag_hard_iron_ut == (1.0, 2.0, 3.0) and m.gyro_bias_rad_s == (0.1, 0.2, 0.3)
    m = cal.merge(mag, new, "mag")
    assert m.mag_hard_iron_ut == (1.0, 2.0, 3.0) and m.gyro_bias_rad_s == (0.1, 0.2, 0.3)


def test_pose_trajectory_segments_and_poses_are_distinct():
    tr = PoseTrajectory()
    tr.hold_up(2.0, (0.0, 0.0, -1.0))
    assert np.allclose(tr.state(1.9).quat_wxyz, [1, 0, 0, 0])  # the old pose before the change
    assert not np.allclose(tr.state(2.1).quat_wxyz, [1, 0, 0, 0])
    ups = np.array([u for _, u in cal.POSES])
    ups /= np.linalg.norm(ups, axis=1)[:, None]
    cos = ups @ ups.T - 2 * np.eye(len(ups))
    assert np.degrees(np.arccos(cos.max())) >= 45.0
    assert np.linalg.eigvalsh(ups.T @ ups / len(ups))[0] > 0.2  # spans 3-D (1/3: uniform)
