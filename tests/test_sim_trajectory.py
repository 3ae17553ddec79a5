"""Truth trajectories: geometry, timing, and self-consistency of the derivatives."""

import math

import numpy as np
import pytest

from drivers.sim.trajectory import (
    REST_S,
    SCENARIOS,
    TENNIS_COURT_LENGTH_M,
    TENNIS_COURT_WIDTH_M,
    WALK_SPEED_M_S,
    make_trajectory,
)
from fusion.frames import quat_conj, quat_multiply, quat_to_euler

PERIMETER_M = 2 * (TENNIS_COURT_LENGTH_M + TENNIS_COURT_WIDTH_M)  # 69.48 m


def _times(traj, t_end, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    return np.sort(rng.uniform(0.0, t_end, n))


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_rests_level_first(name):
    traj = make_trajectory(name)
    for t in np.linspace(0.0, REST_S, 33):
        st = traj.state(float(t))
        assert np.allclose(st.vel_ned_m_s, 0.0, atol=1e-12)
        assert np.allclose(st.acc_ned_m_s2, 0.0, atol=1e-12)
        assert np.allclose(st.rate_body_rad_s, 0.0, atol=1e-12)
        roll, pitch, _ = quat_to_euler(st.quat_wxyz)
        assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
        assert np.allclose(st.pos_ned_m, 0.0, atol=1e-12)
    assert REST_S >= 8.0


def test_unknown_scenario_names_the_known_ones():
    with pytest.raises(ValueError) as exc:
        make_trajectory("moon_landing")
    for name in ("tennis_court", "car_drive", "static"):
        assert name in str(exc.value)


def test_tennis_court_lap_is_the_court_perimeter_at_walking_speed():
    traj = make_trajectory("tennis_court")
    # Rounded corners (1.5 m radius + clothoids, a ~2.4 s turn) cut ~0.7 m per corner.
    assert traj.lap_length_m == pytest.approx(PERIMETER_M, rel=0.05)
    assert traj.lap_length_m < PERIMETER_M
    assert traj.lap_period_s == pytest.approx(traj.lap_length_m / WALK_SPEED_M_S, rel=1e-9)
    assert traj.path.closure_error_m < 1e-9
    # Walking speed once moving, every lap.
    t_walk = REST_S + 3.0
    for t in np.linspace(t_walk, t_walk + 5 * traj.lap_period_s, 500):
        assert np.linalg.norm(traj.state(float(t)).vel_ned_m_s) == pytest.approx(WALK_SPEED_M_S, abs=1e-9)
    # Path hugs the court edge: every point is within 0.9 m of the rectangle outline, and
    # the walker passes within 0.9 m of each corner (the court's SW corner is at (-c, 0)).
    c = traj.path.setback_m
    n_lo, n_hi, e_lo, e_hi = -c, TENNIS_COURT_LENGTH_M - c, 0.0, TENNIS_COURT_WIDTH_M
    corners = [(n_lo, e_lo), (n_hi, e_lo), (n_hi, e_hi), (n_lo, e_hi)]
    closest = [np.inf] * 4
    t0 = REST_S + 3.0
    for t in np.linspace(t0, t0 + traj.lap_period_s, 6000):
        n, e, d = traj.state(float(t)).pos_ned_m
        assert d == 0.0
        dist_edge = min(abs(n - n_lo), abs(n - n_hi), abs(e - e_lo), abs(e - e_hi))
        assert dist_edge < 0.9
        assert n_lo - 1e-9 <= n <= n_hi + 1e-9 and e_lo - 1e-9 <= e <= e_hi + 1e-9
        for i, (cn, ce) in enumerate(corners):
            closest[i] = min(closest[i], math.hypot(n - cn, e - ce))
    assert max(closest) < 0.9


def test_tennis_court_heading_follows_travel_and_laps_repeat():
    traj = make_trajectory("tennis_court")
    t = REST_S + 30.0
    a, b = traj.state(t), traj.state(t + traj.lap_period_s)
    assert np.allclose(a.pos_ned_m, b.pos_ned_m, atol=1e-9)
    assert np.allclose(a.vel_ned_m_s, b.vel_ned_m_s, atol=1e-9)
    for t in _times(traj, 600.0, 500):
        st = traj.state(float(t))
        v = st.vel_ned_m_s
        if np.linalg.norm(v[:2]) > 0.1:
            yaw = quat_to_euler(st.quat_wxyz)[2]
            assert math.atan2(v[1], v[0]) == pytest.approx(yaw, abs=1e-9)
    # Clockwise from above: the first turn is from north to east (yaw increasing).
    turn_start = REST_S + (traj.path.straight_lengths_m[0] + 0.7) / WALK_SPEED_M_S  # ~ramp distance
    yaws = [quat_to_euler(traj.state(turn_start + dt).quat_wxyz)[2] for dt in (0.0, 1.0, 2.0, 3.0)]
    assert yaws[-1] == pytest.approx(math.pi / 2, abs=1e-6)
    assert all(np.diff(yaws) >= -1e-12)


@pytest.mark.parametrize("name", ["tennis_court", "tennis_court_bob", "car_drive"])
def test_velocity_and_acceleration_match_finite_differences(name):
    traj = make_trajectory(name)
    h = 1e-4
    for t in _times(traj, 3 * traj.duration_s, 1500, seed=1):
        t = float(max(t, h))
        lo, mid, hi = traj.state(t - h), traj.state(t), traj.state(t + h)
        v_fd = (hi.pos_ned_m - lo.pos_ned_m) / (2 * h)
        a_fd = (hi.vel_ned_m_s - lo.vel_ned_m_s) / (2 * h)
        assert np.allclose(v_fd, mid.vel_ned_m_s, atol=1e-5), t
        assert np.allclose(a_fd, mid.acc_ned_m_s2, atol=2e-4), t


@pytest.mark.parametrize("name", ["tennis_court", "car_drive"])
def test_angular_rate_matches_quaternion_derivative(name):
    traj = make_trajectory(name)
    h = 1e-4
    for t in _times(traj, 3 * traj.duration_s, 1500, seed=2):
        t = float(max(t, h))
        q = traj.state(t).quat_wxyz
        q_dot = (traj.state(t + h).quat_wxyz - traj.state(t - h).quat_wxyz) / (2 * h)
        omega = 2.0 * quat_multiply(quat_conj(q), q_dot)[1:]  # body rate from q_dot = q (x) w / 2
        assert np.allclose(omega, traj.state(t).rate_body_rad_s, atol=1e-6), t


@pytest.mark.parametrize("name", ["tennis_court", "car_drive"])
def test_acceleration_and_rate_are_continuous(name):
    traj = make_trajectory(name)
    eps = 1e-7
    ts = np.linspace(0.0, 2 * traj.duration_s, 20001)
    acc = np.array([traj.state(float(t)).acc_ned_m_s2 for t in ts])
    rate = np.array([traj.state(float(t)).rate_body_rad_s for t in ts])
    # Sample-to-sample changes are bounded by (jerk or angular accel) x step: no jumps.
    step = ts[1] - ts[0]
    assert np.max(np.abs(np.diff(acc, axis=0))) < 20.0 * step
    assert np.max(np.abs(np.diff(rate, axis=0))) < 5.0 * step
    for t in ts[::500]:
        a, b = traj.state(float(t)), traj.state(float(t) + eps)
        assert np.allclose(a.acc_ned_m_s2, b.acc_ned_m_s2, atol=1e-4)


def test_car_drive_turns_and_speeds():
    traj = make_trajectory("car_drive")
    ts = np.linspace(REST_S, REST_S + 3 * traj.lap_period_s, 30000)
    states = [traj.state(float(t)) for t in ts]
    speed = np.array([np.linalg.norm(s.vel_ned_m_s) for s in states])
    yaw_rate = np.array([s.rate_body_rad_s[2] for s in states])
    acc = np.array([np.linalg.norm(s.acc_ned_m_s2) for s in states])
    assert speed.max() == pytest.approx(15.0, abs=1e-6)
    assert yaw_rate.max() == pytest.approx(10.0 / 25.0, rel=1e-6)  # 10 m/s on a 25 m arc
    assert yaw_rate.min() >= -1e-12  # right turns only
    assert acc.max() < 5.0  # a comfortable drive
    # Four 90 degree turns per lap: the heading advances 2 pi per lap.
    t1 = REST_S + 20.0
    yaw_unwrapped = np.unwrap([quat_to_euler(traj.state(float(t)).quat_wxyz)[2]
                               for t in np.linspace(t1, t1 + traj.lap_period_s, 4000)])
    assert yaw_unwrapped[-1] - yaw_unwrapped[0] == pytest.approx(2 * math.pi, abs=1e-6)
    assert 500.0 < traj.lap_length_m < 1200.0


def test_static_stays_put_and_long_times_are_valid():
    static = make_trajectory("static")
    for t in (0.0, 10.0, 600.0, 1e5):
        st = static.state(t)
        assert np.allclose(st.pos_ned_m, 0.0) and np.allclose(st.vel_ned_m_s, 0.0)
    for name in SCENARIOS:
        traj = make_trajectory(name)
        for t in (-1.0, 0.0, 599.9, 600.0, 3600.0):
            st = traj.state(t)
            assert all(np.all(np.isfinite(x)) for x in (st.pos_ned_m, st.vel_ned_m_s, st.acc_ned_m_s2))
            assert abs(np.linalg.norm(st.quat_wxyz) - 1.0) < 1e-12
            assert np.linalg.norm(st.pos_ned_m) < 1000.0
