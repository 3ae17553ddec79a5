"""Eq 20-22 linear KF: prediction integrates the velocity, update gain by hand."""

import math

import numpy as np
import pymap3d as pm
import pytest

from fusion.kalman_paper import PaperKalman, PaperKalmanSettings


def test_constant_velocity_input_integrates():
    kf = PaperKalman(PaperKalmanSettings(q_horiz_m2_s=0.0, q_vert_m2_s=0.0))
    lat0, lon0, alt0 = 37.5, 127.0, 50.0
    kf.initialise(lat0, lon0, alt0, (1.0, 1.0, 2.0))
    v = (1.0, 2.0, -0.5)  # north 1 m/s, east 2 m/s, climbing 0.5 m/s
    for _ in range(1000):  # 10 s at 100 Hz
        kf.predict(v, 0.01)
    n, e, d = pm.geodetic2ned(kf.lat_deg, kf.lon_deg, kf.alt_m, lat0, lon0, alt0)
    assert n == pytest.approx(10.0, abs=0.01)
    assert e == pytest.approx(20.0, abs=0.01)
    assert kf.alt_m == pytest.approx(alt0 + 5.0, abs=1e-9)  # altitude up = -v_down * t
    # no Q: P unchanged
    assert kf.pos_std_ned_m() == pytest.approx((1.0, 1.0, 2.0), rel=1e-3)


def test_q_grows_the_variance_by_density_times_time():
    kf = PaperKalman(PaperKalmanSettings(q_horiz_m2_s=0.5, q_vert_m2_s=0.2))
    kf.initialise(10.0, 20.0, 0.0, (1.0, 1.0, 1.0))
    for _ in range(200):  # 2 s
        kf.predict((0.0, 0.0, 0.0), 0.01)
    sn, se, sd = kf.pos_std_ned_m()
    assert sn**2 == pytest.approx(1.0 + 0.5 * 2.0, rel=1e-6)
    assert se**2 == pytest.approx(1.0 + 0.5 * 2.0, rel=1e-6)
    assert sd**2 == pytest.approx(1.0 + 0.2 * 2.0, rel=1e-9)


def test_update_gain_by_hand_scalar_case():
    kf = PaperKalman(PaperKalmanSettings(q_horiz_m2_s=0.0, q_vert_m2_s=0.0))
    kf.initialise(0.0, 0.0, 100.0, (1.0, 1.0, 3.0))  # P_alt = 9 m^2
    # altitude channel is in metres: scalar K = P / (P + R) = 9 / (9 + 16) = 0.36
    kf.update(0.0, 0.0, 110.0, (1.0, 1.0, 4.0))
    assert kf.kf.K[2, 2] == pytest.approx(9.0 / 25.0, abs=1e-12)
    assert kf.alt_m == pytest.approx(100.0 + 0.36 * 10.0, abs=1e-12)
    assert kf.pos_std_ned_m()[2] ** 2 == pytest.approx((1 - 0.36) * 9.0, abs=1e-12)
    # horizontal: equal sigma in metres -> K = 1/2 on lat
    assert kf.kf.K[0, 0] == pytest.approx(0.5, abs=1e-9)


def test_update_across_the_antimeridian():
    kf = PaperKalman()
    kf.initialise(-16.0, 179.99999, 0.0, (2.0, 2.0, 5.0))
    kf.update(-16.0, -179.99999, 0.0, (2.0, 2.0, 5.0))  # 2.1 m east, across 180
    assert abs(abs(kf.lon_deg) - 180.0) < 1e-5  # half way, not at 0 deg
    assert -180.0 <= kf.lon_deg < 180.0


def test_measurement_std_from_fix_accuracies():
    kf = PaperKalman(PaperKalmanSettings(gps_h_std_m=3.0, gps_v_std_m=6.0))
    sh = 2.0 / math.sqrt(2.0)
    assert kf.measurement_std_m(2.0, 4.0, True) == pytest.approx((sh, sh, 4.0))
    assert kf.measurement_std_m(None, None, True) == (3.0, 3.0, 6.0)
    assert kf.measurement_std_m(None, None, False)[2] > 1e3
    with pytest.raises(ValueError):
        PaperKalmanSettings(q_horiz_m2_s=-1.0)


def test_update_without_altitude_leaves_altitude():
    kf = PaperKalman()
    kf.initialise(45.0, 7.0, 300.0, (2.0, 2.0, 5.0))
    kf.update(45.00001, 7.0, None, kf.measurement_std_m(2.0, None, False))
    assert kf.alt_m == pytest.approx(300.0, abs=1e-9)
    assert np.isfinite(kf.kf.P).all()
