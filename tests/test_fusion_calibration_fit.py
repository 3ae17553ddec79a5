"""Installation calibration fits (fusion.calibration_fit) against synthetic references.

Readings are synthesised from known T, b and ellipsoids with seeded noise; tolerances
come from that noise (stated at each assertion)."""

import json
import math

import numpy as np
import pytest

from fusion.calibration import correct_mag_iron
from fusion.calibration_fit import (
    CALIBRATION_SET_VERSION,
    CalibrationSet,
    fit_accel_poses,
    fit_mag_ellipsoid,
    sphere_coverage,
)

G = 9.80665
# Per-sample accel noise of the MPU-9150 (400 ug/sqrt(Hz) over ~44 Hz) is ~0.026 m/s^2;
# a pose is the mean of 200 samples: sigma_pose ~ 0.03 / sqrt(200).
SIGMA_POSE = 0.03 / math.sqrt(200)


def _unit_vectors(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1)[:, None]


def _accel_truth(lower=False):
    A = np.diag([1.010, 0.995, 1.004])
    M = np.array([[1.0, 0.0, 0.0], [2.0e-3, 1.0, 0.0], [-1.5e-3, 3.0e-3, 1.0]])
    if not lower:
        M = M + np.array([[0.0, -2.5e-3, 1.0e-3], [0.0, 0.0, 2.0e-3], [0.0, 0.0, 0.0]])
    b = np.array([0.05, -0.03, 0.08])
    return A, M, A @ M, b


def _poses(T, b, dirs, rng, sigma=SIGMA_POSE):
    u = G * dirs
    return u @ T.T + b + rng.normal(0.0, sigma, u.shape)


def test_accel_full_fit_recovers_T_up_to_rotation_and_bias():
    rng = np.random.default_rng(11)
    _, _, T_true, b_true = _accel_truth(lower=False)
    dirs = _unit_vectors(rng, 24)
    fit = fit_accel_poses(_poses(T_true, b_true, dirs, rng), G)
    assert fit.model == "full" and fit.n_poses == 24 and fit.distinct_poses >= 20
    # Independent reference: the lower-triangular T with T T^T = T_true T_true^T (gravity
    # magnitude cannot see a rotation of the corrected frame).
    T_ref = np.linalg.cholesky(T_true @ T_true.T)
    # Residual RMS ~ the pose noise (radial part, n - 9 dof): within a factor 2.
    assert 0.4 * SIGMA_POSE < fit.rms_residual_m_s2 < 2.0 * SIGMA_POSE
    # Parameter errors within 5 sigma of the Gauss-Newton covariance; that sigma itself is
    # of the order SIGMA_POSE / g (T) and SIGMA_POSE (b).
    tril = [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)]
    est = np.array([fit.T[j, k] for j, k in tril] + list(fit.bias_m_s2))
    ref = np.array([T_ref[j, k] for j, k in tril] + list(b_true))
    assert np.all(fit.param_std[:6] < 5 * SIGMA_POSE / G) and np.all(fit.param_std[6:] < 5 * SIGMA_POSE)
    assert np.all(np.abs(est - ref) < 5 * fit.param_std), (est - ref) / fit.param_std
    # The corrected frame differs from the truth's by one rotation (T_fit^-1 T_true orthogonal).
    R = np.linalg.solve(fit.T, T_true)
    assert np.allclose(R @ R.T, np.eye(3), atol=5e-4)
    # Corrected readings have |g|.
    assert np.allclose(np.linalg.norm(fit.correct(_poses(T_true, b_true, dirs, rng, 0.0)), axis=1), G, atol=5e-3)


def test_accel_lower_triangular_truth_gives_scale_and_misalignment():
    rng = np.random.default_rng(12)
    A, M, T_true, b_true = _accel_truth(lower=True)
    fit = fit_accel_poses(_poses(T_true, b_true, _unit_vectors(rng, 30), rng), G)
    # 5 sigma of ~SIGMA_POSE/g * sqrt(9/30) per entry, rounded up: 5e-4 (scale) and the
    # same on misalignment; bias 5 sigma ~ 5 * SIGMA_POSE.
    assert np.allclose(fit.scale, np.diag(A), atol=5e-4)
    assert np.allclose(fit.misalignment, M, atol=5e-4)
    assert np.allclose(np.diag(fit.misalignment), 1.0)
    assert np.allclose(fit.bias_m_s2, b_true, atol=5 * SIGMA_POSE)


def test_accel_six_position_diagonal_model():
    rng = np.random.default_rng(13)
    A = np.diag([1.006, 0.996, 1.002])
    b = np.array([-0.04, 0.06, 0.02])
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    fit = fit_accel_poses(_poses(A, b, dirs, rng), G)
    assert fit.model == "diagonal"
    # Six poses, six unknowns: each axis from its +-g pair: bias error ~ SIGMA_POSE/sqrt(2),
    # scale error ~ SIGMA_POSE / (g sqrt(2)); 5 sigma.
    assert np.allclose(fit.bias_m_s2, b, atol=5 * SIGMA_POSE / math.sqrt(2))
    assert np.allclose(fit.scale, np.diag(A), atol=5 * SIGMA_POSE / G)
    assert np.allclose(fit.misalignment, np.eye(3))
    with pytest.raises(ValueError, match="needs at least 9"):
        fit_accel_poses(_poses(A, b, dirs, rng), G, model="full")


def test_accel_degenerate_poses_raise():
    rng = np.random.default_rng(14)
    _, _, T, b = _accel_truth()
    same = _poses(T, b, np.tile([[0.0, 0.0, -1.0]], (12, 1)), rng)
    with pytest.raises(ValueError, match="distinct poses"):
        fit_accel_poses(same, G)
    with pytest.raises(ValueError):
        fit_accel_poses(same[:5], G)  # fewer than 6 rows
    # Twelve poses all in the x-y plane: z scale/bias unobservable.
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.c_[np.cos(ang), np.sin(ang), np.zeros(12)]
    with pytest.raises(ValueError, match="degenerate"):
        fit_accel_poses(_poses(T, b, ring, rng), G)
    with pytest.raises(ValueError):
        fit_accel_poses(np.full((8, 3), np.nan), G)


# ---------------------------------------------------------------- magnetometer
MAG_B = 50.0
MAG_SIGMA = 0.5  # uT per axis, the simulator's AK8975 noise


def _mag_truth():
    S = np.array([[1.08, 0.03, -0.02], [0.03, 0.93, 0.04], [-0.02, 0.04, 1.01]])  # SPD
    c = np.array([12.0, -7.5, 20.0])
    return S, c


def _mag(S, c, dirs, rng, sigma=MAG_SIGMA):
    return (MAG_B * dirs) @ S.T + c + rng.normal(0.0, sigma, dirs.shape)


def test_mag_ellipsoid_fit_recovers_hard_and_soft_iron():
    rng = np.random.default_rng(21)
    S, c = _mag_truth()
    n = 600
    fit = fit_mag_ellipsoid(_mag(S, c, _unit_vectors(rng, n), rng), field_ut=MAG_B)
    # S symmetric PD: the symmetric W with W S orthogonal is exactly S^-1.
    W_ref = np.linalg.inv(S)
    # Centre: 5 sigma of ~MAG_SIGMA * sqrt(3 / n) per axis.
    assert np.allclose(fit.hard_iron_ut, c, atol=5 * MAG_SIGMA * math.sqrt(3 / n))
    # W entries: relative 5 sigma of ~(MAG_SIGMA / B) * sqrt(5 / n), times |W| ~ 1.
    assert np.allclose(fit.soft_iron, W_ref, atol=5 * (MAG_SIGMA / MAG_B) * math.sqrt(5 / n))
    # Radial residual ~ the noise (one dimension of it): within 20 %.
    assert 0.8 * MAG_SIGMA < fit.rms_residual_ut < 1.2 * MAG_SIGMA
    assert fit.octants_covered == 8 and fit.sphere_coverage > 0.95
    assert fit.field_ut == MAG_B
    # Without a field strength: normalised to the mean radius (det W = 1).
    fit0 = fit_mag_ellipsoid(_mag(S, c, _unit_vectors(rng, n), rng))
    assert abs(np.linalg.det(fit0.soft_iron) - 1.0) < 1e-9
    assert fit0.field_ut == pytest.approx(MAG_B * np.linalg.det(S) ** (1 / 3), rel=5e-3)


def test_mag_eq6_is_the_axis_aligned_2d_special_case():
    rng = np.random.default_rng(22)
    S = np.diag([1.1, 0.9, 1.0])
    c = np.array([8.0, -5.0, 0.0])
    dirs = _unit_vectors(rng, 400)
    raw = _mag(S, c, dirs, rng, sigma=0.05)
    fit = fit_mag_ellipsoid(raw, field_ut=MAG_B)
    eq6 = fit.eq6()
    # correct_mag_iron (eq 6) gives the ellipsoid correction's x and y.
    for m in raw[:20]:
        assert np.allclose(correct_mag_iron(m, eq6)[:2], fit.correct(m)[:2], atol=0.05)
    assert eq6.soft_iron_x == pytest.approx(1 / 1.1, abs=2e-3)
    assert eq6.hard_iron_x_ut == pytest.approx(-8.0 / 1.1, abs=0.05)


def test_mag_coverage_and_degenerate_inputs():
    rng = np.random.default_rng(23)
    S, c = _mag_truth()
    d = _unit_vectors(rng, 2000)
    cap = d[d[:, 2] > 0.3][:300]  # one cap: poor coverage
    fit = fit_mag_ellipsoid(_mag(S, c, cap, rng))
    assert fit.octants_covered <= 4 and fit.sphere_coverage < 0.55
    with pytest.raises(ValueError, match="coverage"):
        fit_mag_ellipsoid(_mag(S, c, cap, rng), min_sphere_coverage=0.6)
    with pytest.raises(ValueError):
        fit_mag_ellipsoid(np.tile([10.0, 20.0, 30.0], (50, 1)))  # all the same
    ang = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    ring = np.c_[np.cos(ang), np.sin(ang), np.zeros(100)]  # one rotation axis only: a circle
    with pytest.raises(ValueError, match="ellipsoid"):
        fit_mag_ellipsoid(_mag(S, c, ring, rng, sigma=0.0))
    with pytest.raises(ValueError):
        fit_mag_ellipsoid(np.zeros((5, 3)))
    assert sphere_coverage(np.eye(3)) == (1, pytest.approx(3 / 72))


# ---------------------------------------------------------------- calibration set
def _cal_set():
    rng = np.random.default_rng(31)
    _, _, T, b = _accel_truth()
    acc = fit_accel_poses(_poses(T, b, _unit_vectors(rng, 20), rng), G)
    S, c = _mag_truth()
    mag = fit_mag_ellipsoid(_mag(S, c, _unit_vectors(rng, 300), rng), field_ut=MAG_B)
    return CalibrationSet.from_fits("2026-12-14T20:00:00Z", acc, mag, (1e-3, -2e-3, 5e-4)), acc, mag


def test_calibration_set_json_round_trip_and_corrections():
    cs, acc, mag = _cal_set()
    d = cs.to_dict()
    assert d["version"] == CALIBRATION_SET_VERSION
    back = CalibrationSet.from_dict(json.loads(json.dumps(d)))
    assert back == cs
    s = np.array([0.1, -0.2, -9.7])
    assert np.allclose(back.correct_accel(s), acc.correct(s))
    m = np.array([30.0, -10.0, 40.0])
    assert np.allclose(back.correct_mag(m), mag.correct(m))
    assert np.allclose(back.correct_gyro([1e-3, -2e-3, 5e-4]), 0.0)
    assert back.mag_octants_covered == 8 and back.accel_poses == 20
    # defaults: identity, no quality figures
    ident = CalibrationSet(created_utc="2026-12-14T20:00:00+00:00")
    assert np.allclose(ident.correct_accel(s), s)
    assert CalibrationSet.from_dict(ident.to_dict()) == ident


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda d: d.update(version=2), "version"),
        (lambda d: d.pop("version"), "version"),
        (lambda d: d.update(version="1"), "version"),
        (lambda d: d.update(created_utc="yesterday"), "created_utc"),
        (lambda d: d.update(accel_T=[[1.0, 0.0], [0.0, 1.0]]), "accel_T"),
        (lambda d: d.update(accel_T=[[0.0] * 3] * 3), "accel_T"),
        (lambda d: d.update(accel_bias_m_s2=[0.0, 0.0]), "accel_bias_m_s2"),
        (lambda d: d.pop("gyro_bias_rad_s"), "gyro_bias_rad_s"),
        (lambda d: d.update(mag_hard_iron_ut=[0.0, float("nan"), 0.0]), "mag_hard_iron_ut"),
        (lambda d: d.update(mag_soft_iron=[[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "mag_soft_iron"),
        (lambda d: d["quality"].update(mag_sphere_coverage="high"), "mag_sphere_coverage"),
        (lambda d: d["quality"].update(accel_poses=-1), "accel_poses"),
        (lambda d: d.pop("quality"), "quality"),
    ],
)
def test_calibration_set_validation_names_the_key(mutate, key):
    cs, _, _ = _cal_set()
    d = cs.to_dict()
    mutate(d)
    with pytest.raises(ValueError, match=key):
        CalibrationSet.from_dict(d)
