"""The simulator's truth against independent references (scipy for attitude, pymap3d for
geodesy), not against fusion's own code: a bug shared by the simulator and the estimator
would cancel out in the end-to-end tests (docs/architecture.md, issue 12 item 6).

- ``drivers.sim.rotations`` (the simulator's attitude maths) against
  ``scipy.spatial.transform.Rotation``;
- the IMU model's specific force and rate, and the magnetometer's field, against
  scipy-rotated gravity / field from the trajectory's truth;
- the trajectories' attitude against their own kinematics (heading = course; the tumble's
  rate = scipy's finite difference of the attitude);
- the vehicle's truth position and the receiver's fixes against pymap3d from the
  trajectory's NED, with the receiver's height convention (MSL + geoid separation).
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pymap3d
import pytest
from pynmeagps import NMEAReader
from scipy.spatial.transform import Rotation
from smbus2 import i2c_msg

from drivers import mpu9150_regs as R
from drivers.sim import rotations as rot
from drivers.sim.gps_receiver import DEFAULT_GEOID_SEP_M, SimGpsReceiver
from drivers.sim.mpu9150_model import ErrorModel, build_mpu9150_bus
from drivers.sim.poses import PoseTrajectory, quat_for_sensor_up
from drivers.sim.trajectory import make_trajectory
from drivers.sim.vehicle import DEFAULT_ORIGIN, SimVehicle

G = 9.80665
ADDR = R.MPU9150_ADDR
# Default mounting, written out from its definition rather than imported: a chip
# component side up, x forward, has y left and z up, so sensor -> body FRD is diag(1,-1,-1).
SENSOR_TO_BODY = np.diag([1.0, -1.0, -1.0])


def scipy_rot(q_wxyz) -> Rotation:
    """A scalar-first quaternion as a scipy Rotation (scipy takes scalar last)."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1))


def scipy_wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def same_rotation(q1, q2, atol=1e-12) -> bool:
    """Equal as rotations (q and -q are the same one)."""
    q1, q2 = np.asarray(q1, float), np.asarray(q2, float)
    return bool(np.allclose(q1, q2, atol=atol) or np.allclose(q1, -q2, atol=atol))


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    return scipy_wxyz(Rotation.random(n, random_state=seed))


# ---------------------------------------------------------------------------------------
# drivers.sim.rotations against scipy


def test_axis_angle_quaternion_matches_scipy_rotvec():
    rng = np.random.default_rng(1)
    for _ in range(200):
        axis = rng.normal(size=3) * rng.uniform(0.1, 5.0)  # not unit: normalised inside
        angle = rng.uniform(-2 * math.pi, 2 * math.pi)
        q = rot.quat_from_axis_angle(axis, angle)
        ref = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
        assert same_rotation(q, scipy_wxyz(ref))
    with pytest.raises(ValueError):
        rot.quat_from_axis_angle((0.0, 0.0, 0.0), 1.0)


def test_composition_matches_scipy():
    p, q = random_quats(100, 2), random_quats(100, 3)
    for a, b in zip(p, q):
        assert same_rotation(rot.quat_compose(a, b), scipy_wxyz(scipy_rot(a) * scipy_rot(b)))


def test_vector_rotation_matches_scipy_one_and_batched():
    qs = random_quats(300, 4)
    vs = np.random.default_rng(5).normal(size=(300, 3)) * 10.0
    r = scipy_rot(qs)
    np.testing.assert_allclose(rot.quat_rotate(qs, vs), r.apply(vs), atol=1e-12)
    np.testing.assert_allclose(rot.quat_rotate(qs, vs, inverse=True), r.inv().apply(vs), atol=1e-12)
    np.testing.assert_allclose(rot.quat_rotate(qs[7], vs[7]), r[7].apply(vs[7]), atol=1e-12)
    # one vector, many quaternions (the magnetometer's field)
    np.testing.assert_allclose(rot.quat_rotate(qs, vs[0], inverse=True), r.inv().apply(vs[0]), atol=1e-12)
    # homogeneous quadratic: a scaled quaternion scales the result by its squared norm
    np.testing.assert_allclose(rot.quat_rotate(2.0 * qs[0], vs[0]), 4.0 * r[0].apply(vs[0]), atol=1e-11)


@pytest.mark.parametrize("special", ["random", "identity", "half_turns", "tiny"])
def test_rotation_matrix_matches_scipy(special):
    if special == "random":
        qs = random_quats(200, 6)
    elif special == "identity":
        qs = np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0]])
    elif special == "half_turns":  # angle pi: w = 0
        qs = np.array([[0.0, 1, 0, 0], [0.0, 0, 1, 0], [0.0, 0, 0, 1], [0.0, *(np.ones(3) / math.sqrt(3))]])
    else:
        qs = scipy_wxyz(Rotation.from_rotvec([[1e-9, -2e-9, 3e-10], [0, 0, 1e-14]]))
    for q in qs:
        np.testing.assert_allclose(rot.rotmat_from_quat(q), scipy_rot(q).as_matrix(), atol=1e-12)


def test_rotmat_to_quat_matches_scipy_on_every_branch():
    mats = list(Rotation.random(100, random_state=7).as_matrix())
    # Shepperd's four branches: trace > 0, then the largest diagonal entry x, y or z
    mats += [Rotation.from_rotvec(math.pi * 0.99 * np.eye(3)[i]).as_matrix() for i in range(3)]
    mats += [Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()]
    for m in mats:
        q = rot.rotmat_to_quat(m)
        assert q[0] >= 0.0
        assert same_rotation(q, scipy_wxyz(Rotation.from_matrix(m)))


def test_euler_angles_match_scipy_zyx_both_ways():
    rng = np.random.default_rng(8)
    for _ in range(300):
        roll, yaw = rng.uniform(-math.pi, math.pi, 2)
        pitch = rng.uniform(-1.5, 1.5)  # away from gimbal lock
        ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])  # intrinsic yaw, pitch, roll
        q = rot.quat_from_euler(roll, pitch, yaw)
        assert same_rotation(q, scipy_wxyz(ref))
        y, p, r = ref.as_euler("ZYX")
        np.testing.assert_allclose(rot.euler_from_quat(q), (r, p, y), atol=1e-9)
        np.testing.assert_allclose(rot.euler_from_rotmat(ref.as_matrix()), (r, p, y), atol=1e-9)


@pytest.mark.parametrize("axis,name", [(0, "x"), (1, "y"), (2, "z")])
def test_elementary_rotations_match_scipy(axis, name):
    for a in np.linspace(-3.0, 3.0, 13):
        np.testing.assert_allclose(rot.elementary_rotmat(axis, a), Rotation.from_euler(name, a).as_matrix(),
                                   atol=1e-15)


def test_the_imu_models_inverse_rotation_table_matches_scipy():
    D = rot.inverse_rotation_table()
    qs = random_quats(500, 9)
    d = np.random.default_rng(10).normal(size=(500, 3)) * 12.0
    p = (qs[:, :, None] * qs[:, None, :]).reshape(500, 16, 1) * d[:, None, :]
    np.testing.assert_allclose(p.reshape(500, 48) @ D, scipy_rot(qs).inv().apply(d), atol=1e-12)


# ---------------------------------------------------------------------------------------
# IMU model: the specific force and rate it reports vs scipy-rotated truth


class FakeClock:
    def __init__(self, t_ns: int = 5_000_000_000):
        self.t = t_ns

    def __call__(self) -> int:
        return self.t


def _ideal_imu_words(trajectory, start_s: float, duration_s: float):
    """Raw FIFO words (n, 7) of an error-free MPU-9150 at 1 kHz, +-2 g / +-250 deg/s,
    sampling ``trajectory`` from ``start_s`` for ``duration_s``, and their latch instants
    (truth seconds)."""
    clock = FakeClock()
    t0 = clock.t - int(start_s * 1e9)
    bus = build_mpu9150_bus(trajectory, clock_ns=clock, t0_ns=t0, error_model=ErrorModel.ideal(),
                            with_magnetometer=True)
    all_words = R.FIFO_EN_ACCEL | R.FIFO_EN_TEMP | R.FIFO_EN_XG | R.FIFO_EN_YG | R.FIFO_EN_ZG
    for reg, value in ((R.PWR_MGMT_1, 0x01), (R.CONFIG, 1), (R.SMPLRT_DIV, 0), (R.ACCEL_CONFIG, 0),
                       (R.GYRO_CONFIG, 0), (R.FIFO_EN, all_words),
                       (R.USER_CTRL, R.USER_CTRL_FIFO_EN | R.USER_CTRL_FIFO_RESET)):
        bus.write_byte_data(ADDR, reg, value)
    data = b""
    for _ in range(int(duration_s / 0.007)):
        clock.t += 7_000_000  # batches of ~7 samples: the vectorised path
        hi, lo = bus.read_i2c_block_data(ADDR, R.FIFO_COUNTH, 2)
        n = hi << 8 | lo
        while n > 0:
            m = min(n, 224)
            rd = i2c_msg.read(ADDR, m)
            bus.i2c_rdwr(i2c_msg.write(ADDR, [R.FIFO_R_W]), rd)
            data += bytes(rd)
            n -= m
    words = np.frombuffer(data, dtype=">i2").astype(float).reshape(-1, 7)
    t_s = (np.array(bus.mpu.latch_times_ns, dtype=float) - t0) / 1e9
    assert len(t_s) == len(words) > 100
    return words, t_s, bus


def _pose_tumble() -> PoseTrajectory:
    pose = PoseTrajectory(quat_wxyz=scipy_wxyz(Rotation.from_euler("ZYX", [0.4, -0.3, 0.2])))
    pose.tumble(1.0)
    return pose


# start times: in a turn (yaw rate and lateral acceleration, heading off north), or tumbling
@pytest.mark.parametrize("scenario,start_s", [("car_drive", 31.0), ("car_drive", 43.0), ("car_drive", 64.0),
                                              ("tennis_court_bob", 25.0), ("static", 10.0), ("tumble", 3.0)])
def test_imu_specific_force_and_rate_match_scipy_rotated_truth(scenario, start_s):
    traj = _pose_tumble() if scenario == "tumble" else make_trajectory(scenario)
    words, t_s, _ = _ideal_imu_words(traj, start_s, 0.6)
    acc_lsb = 16384.0 / G  # LSB per m/s^2 at +-2 g
    gyr_lsb = 131.0 * 180.0 / math.pi  # LSB per rad/s at +-250 deg/s
    states = [traj.state(t) for t in t_s]
    q = np.array([s.quat_wxyz for s in states])
    a_ned = np.array([s.acc_ned_m_s2 for s in states])
    rate = np.array([s.rate_body_rad_s for s in states])
    f_body = scipy_rot(q).inv().apply(a_ned - np.array([0.0, 0.0, G]))  # specific force
    want_acc = (SENSOR_TO_BODY.T @ f_body.T).T * acc_lsb
    want_gyr = (SENSOR_TO_BODY.T @ rate.T).T * gyr_lsb
    assert np.abs(words[:, 0:3] - want_acc).max() <= 0.5 + 1e-6  # quantisation only
    assert np.abs(words[:, 4:7] - want_gyr).max() <= 0.5 + 1e-6
    if scenario == "static":  # level, at rest: the chip's z (up) reads +1 g
        assert np.all(words[:, 0:3] == [0.0, 0.0, 16384.0])
    if scenario == "tumble":
        assert np.ptp(f_body, axis=0).min() > 0.5  # the attitude really does change


def test_magnetometer_field_matches_scipy_rotated_earth_field():
    traj = _pose_tumble()
    _, _, bus = _ideal_imu_words(traj, 3.0, 0.2)
    mag = bus.mag
    for t in np.linspace(1.0, 60.0, 40):
        t_ns = mag.t0_ns + int(t * 1e9)
        q = traj.state((t_ns - mag.t0_ns) / 1e9).quat_wxyz
        want = SENSOR_TO_BODY.T @ scipy_rot(q).inv().apply(mag.field_ned_ut)
        np.testing.assert_allclose(mag.field_sensor_ut(t_ns), want, atol=1e-12)


# ---------------------------------------------------------------------------------------
# Trajectory attitude vs its own kinematics


@pytest.mark.parametrize("scenario", ["car_drive", "tennis_court", "tennis_court_bob"])
def test_level_trajectories_point_along_their_course(scenario):
    traj = make_trajectory(scenario)
    for t in np.linspace(15.0, 120.0, 200):
        st = traj.state(t)
        yaw, pitch, roll = scipy_rot(st.quat_wxyz).as_euler("ZYX")
        course = math.atan2(st.vel_ned_m_s[1], st.vel_ned_m_s[0])
        assert roll == pytest.approx(0.0, abs=1e-12) and pitch == pytest.approx(0.0, abs=1e-12)
        assert math.remainder(yaw - course, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_tumble_attitude_and_rate_match_scipy():
    q0 = Rotation.from_euler("ZYX", [0.4, -0.3, 0.2])
    pose = _pose_tumble()
    a, b, c = (2 * math.pi / 19.0, 2 * math.pi / 29.0, 2 * math.pi / 13.0)
    for t in np.linspace(1.5, 50.0, 60):
        tau = t - 1.0
        want = q0 * Rotation.from_euler("ZYX", [a * tau, b * tau, c * tau])
        st = pose.state(t)
        assert same_rotation(st.quat_wxyz, scipy_wxyz(want), atol=1e-12)
        # body rate = the attitude's derivative: R(t)^-1 R(t + h) ~ exp(omega h)
        h = 1e-6
        omega = (scipy_rot(pose.state(t - h).quat_wxyz).inv() * scipy_rot(pose.state(t + h).quat_wxyz)).as_rotvec()
        np.testing.assert_allclose(st.rate_body_rad_s, omega / (2 * h), atol=1e-6)


@pytest.mark.parametrize("up", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (1, 1, 1)])
def test_quat_for_sensor_up_points_that_axis_up(up):
    q = quat_for_sensor_up(up, yaw_rad=0.7)
    u = np.asarray(up, float) / np.linalg.norm(up)
    np.testing.assert_allclose(scipy_rot(q).apply(SENSOR_TO_BODY @ u), [0.0, 0.0, -1.0], atol=1e-12)


# ---------------------------------------------------------------------------------------
# Geodesy: truth and fixes vs pymap3d


def test_vehicle_truth_position_and_attitude_match_pymap3d_and_scipy():
    v = SimVehicle("car_drive", clock_ns=lambda: 1_000)
    lat0, lon0, alt0 = DEFAULT_ORIGIN
    sep = v.gps.geoid_sep_m
    assert sep == DEFAULT_GEOID_SEP_M
    for t in np.linspace(0.0, 150.0, 61):
        truth = v.truth_at(1_000 + int(t * 1e9))
        st = v.trajectory.state(truth.t_s)
        n, e, d = st.pos_ned_m
        lat, lon, h = pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0 + sep)  # ellipsoidal origin
        assert truth.lat_deg == pytest.approx(lat, abs=1e-11)
        assert truth.lon_deg == pytest.approx(lon, abs=1e-11)
        assert truth.alt_msl_m == pytest.approx(h - sep, abs=1e-6)  # MSL = h - separation
        # and back: the truth position is the trajectory's NED (1 mm)
        back = pymap3d.geodetic2ned(truth.lat_deg, truth.lon_deg, truth.alt_msl_m + sep, lat0, lon0, alt0 + sep)
        np.testing.assert_allclose(back, st.pos_ned_m, atol=1e-3)
        yaw, pitch, roll = scipy_rot(truth.quat_wxyz).as_euler("ZYX")
        np.testing.assert_allclose((truth.roll_rad, truth.pitch_rad, truth.yaw_rad), (roll, pitch, yaw), atol=1e-12)


def test_receiver_fixes_without_errors_are_pymap3d_of_the_truth():
    origin = (-33.8568, 151.2153, 12.0)  # southern and eastern hemispheres
    traj = make_trajectory("car_drive")
    clock = FakeClock(0)
    sim = SimGpsReceiver(traj, *origin, clock_ns=clock, t0_ns=0, rate_hz=5.0, geoid_sep_m=22.5, errors=False)
    k = 0
    for t in np.linspace(10.0, 100.0, 25):
        t_ns = int(t * 1e9)
        utc = datetime(2026, 1, 1, tzinfo=timezone.utc) + timedelta(seconds=float(t))
        msgs = [NMEAReader.parse(s) for s in sim.epoch_sentences(t_ns, utc)]
        gga = next(m for m in msgs if m.msgID == "GGA")
        n, e, d = traj.state(t).pos_ned_m
        lat, lon, h = pymap3d.ned2geodetic(n, e, d, origin[0], origin[1], origin[2] + 22.5)
        assert gga.lat == pytest.approx(lat, abs=2e-9)  # 7 decimals of minutes
        assert gga.lon == pytest.approx(lon, abs=2e-9)
        assert float(gga.alt) == pytest.approx(h - 22.5, abs=1e-3)  # GGA altitude is MSL
        assert float(gga.sep) == 22.5
        truth = sim.last_fix
        assert (truth.lat_deg, truth.lon_deg) == pytest.approx((lat, lon), abs=1e-11)
        k += 1
    assert k == 25
