"""ErrorStateEkf unit tests: chi-square gates against scipy, the F and H Jacobians against
finite differences of the nominal models, Joseph-form covariance properties."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fusion.ekf import EkfSettings, ErrorStateEkf, chi2_ppf, quat_yaw
from fusion.frames import euler_to_quat


@pytest.mark.parametrize("dof", [1, 2, 3])
@pytest.mark.parametrize("prob", [0.9, 0.99, 0.999, 0.9999])
def test_chi2_ppf_matches_scipy(dof, prob):
    assert chi2_ppf(prob, dof) == pytest.approx(chi2.ppf(prob, dof), rel=1e-9)


def _ekf(seed=0, core="auto") -> ErrorStateEkf:
    rng = np.random.default_rng(seed)
    e = ErrorStateEkf(core=core)
    q = euler_to_quat(0.3, -0.2, 1.1)
    e.reset(
        p=tuple(rng.normal(0, 5, 3)),
        v=tuple(rng.normal(0, 2, 3)),
        q=tuple(q),
        bg=tuple(rng.normal(0, 0.01, 3)),
        ba=tuple(rng.normal(0, 0.1, 3)),
    )
    A = rng.normal(0, 0.1, (15, 15))
    e.P = e.P + A @ A.T
    return e


def _error_between(a: ErrorStateEkf, b: ErrorStateEkf) -> np.ndarray:
    """Error state taking nominal a to nominal b (global attitude error)."""
    ra = Rotation.from_quat([a.q[1], a.q[2], a.q[3], a.q[0]])
    rb = Rotation.from_quat([b.q[1], b.q[2], b.q[3], b.q[0]])
    dth = (rb * ra.inv()).as_rotvec()
    return np.concatenate(
        [np.subtract(b.p, a.p), np.subtract(b.v, a.v), dth, np.subtract(b.bg, a.bg), np.subtract(b.ba, a.ba)]
    )


def _perturbed(e: ErrorStateEkf, i: int, eps: float) -> ErrorStateEkf:
    c = copy.deepcopy(e)
    dx = np.zeros(15)
    dx[i] = eps
    c._inject(dx)
    return c


def test_F_matches_finite_differences():
    # the reference's F (``_F``); the compiled propagation is held to it in test_navcore
    e = _ekf(1, core="reference")
    gyro, accel, dt = (0.3, -0.2, 0.5), (1.0, 0.5, -9.0), 0.01
    base = copy.deepcopy(e)
    base.predict(gyro, accel, dt)
    F = base._F.copy()
    eps = 1e-6
    for i in range(15):
        c = _perturbed(e, i, eps)
        c.predict(gyro, accel, dt)
        col = _error_between(base, c) / eps
        np.testing.assert_allclose(col, F[:, i], atol=2e-4 * max(1.0, dt * 10), err_msg=f"column {i}")


def _check_H(e: ErrorStateEkf, call) -> None:
    call(e)  # gate -1: always rejected, state untouched, H and y recorded
    H = e.H_last.copy()
    y0 = np.array(e._last_y)
    eps = 1e-6
    for i in range(15):
        c = _perturbed(e, i, eps)
        call(c)
        dy = (np.array(c._last_y) - y0) / eps
        np.testing.assert_allclose(-dy, H[:, i], atol=1e-4, err_msg=f"column {i}")


@pytest.mark.parametrize("model", ["pos", "vel", "gravity", "yaw", "zupt", "zaru"])
def test_H_matches_finite_differences(model):
    e = _ekf(2)
    lever = (0.4, -0.2, -0.3)
    rate = (0.2, -0.5, 0.8)

    def call(x: ErrorStateEkf):
        if model == "pos":
            r = x.fuse_position((1.0, 2.0, 3.0), (1.0, 1.0, 1.0), -1.0, lever)
        elif model == "vel":
            w = tuple(rate[k] - x.bg[k] for k in range(3))
            # the model's rate is the bias-corrected one: feed the raw rate minus this bg
            r = x.fuse_velocity((1.0, 0.5, 0.1), (0.1, 0.1, 0.1), -1.0, lever, w)
        elif model == "gravity":
            r = x.fuse_gravity((0.5, -0.2, -9.7), 0.25, -1.0)
        elif model == "yaw":
            r = x.fuse_yaw(1.0, 0.01, -1.0)
        elif model == "zupt":
            r = x.fuse_zero_velocity(0.01, -1.0)
        else:
            r = x.fuse_zero_rate((0.01, 0.02, -0.01), 1e-4, -1.0)
        assert not r.accepted
        x._last_y = r.innovation

    _check_H(e, call)


def test_update_is_symmetric_pd_and_reduces_uncertainty():
    e = _ekf(3)
    tr0 = np.trace(e.P[0:3, 0:3])
    r = e.fuse_position(tuple(np.array(e.p) + 0.5), (1.0, 1.0, 4.0), math.inf)
    assert r.accepted and r.nis > 0
    assert np.allclose(e.P, e.P.T)
    assert np.min(np.linalg.eigvalsh(e.P)) > 0
    assert np.trace(e.P[0:3, 0:3]) < tr0


def test_gate_rejects_outlier_and_leaves_state():
    e = _ekf(4)
    p0, P0 = list(e.p), e.P.copy()
    r = e.fuse_position((e.p[0] + 100.0, e.p[1], e.p[2]), (1.0, 1.0, 1.0), chi2_ppf(0.9999, 3))
    assert not r.accepted and r.nis > r.gate
    assert e.p == p0 and np.array_equal(e.P, P0)


def test_batched_covariance_close_to_per_sample():
    a, b = ErrorStateEkf(), ErrorStateEkf(EkfSettings(cov_predict_every_n=5))
    for e in (a, b):
        e.reset(q=tuple(euler_to_quat(0.05, -0.03, 0.7)))
    rng = np.random.default_rng(5)
    for _ in range(500):
        g = tuple(rng.normal(0, 0.05, 3))
        f = tuple(np.array([0.2, 0.1, -9.8]) + rng.normal(0, 0.05, 3))
        a.predict(g, f, 0.01)
        b.predict(g, f, 0.01)
    b.flush_covariance()
    np.testing.assert_allclose(np.sqrt(np.diag(b.P)), np.sqrt(np.diag(a.P)), rtol=0.02)


def test_reset_yaw_keeps_tilt_and_decorrelates():
    e = _ekf(6)
    r0 = Rotation.from_quat([e.q[1], e.q[2], e.q[3], e.q[0]]).as_euler("ZYX")
    e.reset_yaw(-2.0, 0.01)
    r1 = Rotation.from_quat([e.q[1], e.q[2], e.q[3], e.q[0]]).as_euler("ZYX")
    assert quat_yaw(e.q) == pytest.approx(-2.0)
    np.testing.assert_allclose(r1[1:], r0[1:], atol=1e-12)
    row = e.P[8].copy()
    assert row[8] == 0.01 and np.all(np.delete(row, 8) == 0.0)


def test_rest_propagation_is_stationary():
    e = ErrorStateEkf()
    g = e.g
    e.reset(q=(1.0, 0.0, 0.0, 0.0))
    for _ in range(1000):
        e.predict((0.0, 0.0, 0.0), (0.0, 0.0, -g), 0.01)
    assert max(abs(x) for x in e.p + e.v) < 1e-9
    assert e.is_healthy()
    e.v[1] = math.inf
    assert not e.is_healthy()


@pytest.mark.parametrize("mount", [False, True])
def test_nonholonomic_H_matches_finite_differences(mount):
    """Body (15 states) or vehicle frame with the IMU mount pitch/yaw states (17)."""
    rng = np.random.default_rng(7)
    e = ErrorStateEkf(EkfSettings(mount_states=mount))
    e.reset(p=(1.0, 2.0, 3.0), v=(12.0, -3.0, 0.8), q=tuple(euler_to_quat(0.05, -0.07, 0.9)),
            bg=(0.01, -0.02, 0.005), ba=(0.1, 0.0, -0.1))
    e.mount = [0.06, -0.03] if mount else e.mount
    A = rng.normal(0, 0.1, (e.n, e.n))
    e.P = e.P + A @ A.T
    e.nhc_angle_var = 1e-4
    r = e.fuse_nonholonomic(0.04, -1.0)
    assert not r.accepted
    H, y0 = e.H_last.copy(), np.array(r.innovation)
    assert H.shape == (2, e.n)
    eps = 1e-6
    for i in range(e.n):
        c = copy.deepcopy(e)
        dx = np.zeros(e.n)
        dx[i] = eps
        c._inject(dx)
        dy = (np.array(c.fuse_nonholonomic(0.04, -1.0).innovation) - y0) / eps
        np.testing.assert_allclose(-dy, H[:, i], atol=1e-4, err_msg=f"column {i}")


def test_mount_states_learn_a_pitched_imu():
    """A car driving straight at 15 m/s with the IMU pitched 4 deg nose-down against the
    vehicle: the velocity in body axes has v_z = +|v| sin 4 deg. The NHC with the mount
    states learns that angle (convention: mount pitch +a = IMU pitched a nose-down against
    the vehicle) from GPS velocity and keeps the vertical velocity right."""
    a = math.radians(4.0)
    e = ErrorStateEkf(EkfSettings(mount_states=True))
    q = euler_to_quat(0.0, -a, 0.0)  # body pitched -4 deg, the vehicle (velocity) level
    e.reset(q=tuple(q), v=(15.0, 0.0, 0.0))
    g = 9.80665
    f_body = np.array(Rotation.from_quat([q[1], q[2], q[3], q[0]]).inv().apply([0.0, 0.0, -g]))
    for k in range(3000):  # 30 s at 100 Hz
        e.predict((0.0, 0.0, 0.0), tuple(f_body), 0.01)
        if k % 10 == 0:
            e.fuse_nonholonomic(0.04, math.inf)
        if k % 20 == 0:
            e.fuse_velocity((15.0, 0.0, 0.0), (0.01, 0.01, 0.01), math.inf)
    assert e.mount[0] == pytest.approx(a, abs=math.radians(0.5)), math.degrees(e.mount[0])
    assert abs(e.v[2]) < 0.05
