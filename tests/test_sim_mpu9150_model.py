"""The simulated MPU-9150's batched (vectorised) latching.

All samples due at one bus transaction are computed in one pass. These tests pin what
that must not change: the words equal a per-sample scalar computation of the error model
from ``Trajectory.state`` at the chip's latch instants, whatever the batch size; the FIFO
layout follows FIFO_EN; overflow keeps the newest bytes and flags INT_FIFO_OFLOW; the bias
random walk has the per-step variance of sequential steps; saturation, DLPF-dependent
noise and temperature are as documented; and the vectorised trajectories equal their
scalar ``state``.
"""

import dataclasses
import math

import numpy as np
import pytest
from smbus2 import i2c_msg

from drivers import mpu9150_regs as R
from drivers.sim.mpu9150_model import (
    VECTORISED_STATES_MIN,
    ErrorModel,
    build_mpu9150_bus,
)
from drivers.sim.poses import PoseTrajectory
from drivers.sim.trajectory import SCENARIOS, TruthStates, make_trajectory
from fusion.frames import DEFAULT_MOUNTING, mounting_matrix, quat_to_rotmat

G = 9.80665
DEG = math.pi / 180.0
ADDR = R.MPU9150_ADDR
ALL_WORDS = R.FIFO_EN_ACCEL | R.FIFO_EN_TEMP | R.FIFO_EN_XG | R.FIFO_EN_YG | R.FIFO_EN_ZG

# Deterministic errors only (no noise, no walk): the words are a pure function of the truth.
STATIC_ERRORS = ErrorModel(
    accel_scale=(1.01, 0.995, 1.003),
    accel_misalign=((1.0, 0.002, -0.001), (0.0015, 1.0, 0.003), (-0.002, 0.001, 1.0)),
    accel_bias_m_s2=(0.12, -0.07, 0.2),
    gyro_scale=(0.998, 1.004, 1.01),
    gyro_misalign=((1.0, -0.001, 0.002), (0.003, 1.0, -0.002), (0.001, 0.002, 1.0)),
    gyro_bias_rad_s=(0.004, -0.002, 0.006),
    temp_c=31.7,
    clock_ppm=137.0,
)


class FakeClock:
    def __init__(self, t_ns: int = 5_000_000_000):
        self.t = t_ns

    def __call__(self) -> int:
        return self.t

    def advance(self, s: float) -> None:
        self.t += int(round(s * 1e9))


def make_bus(scenario="tennis_court", errors=STATIC_ERRORS, trajectory=None, truth_start_s=9.0,
             dlpf=1, smplrt_div=0, fifo_en=ALL_WORDS, fifo=True, seed=0, accel_fs=0, gyro_fs=0):
    """A bus whose chip samples at 1 kHz / (1 + div) from truth time ``truth_start_s``."""
    clock = FakeClock()
    traj = trajectory if trajectory is not None else make_trajectory(scenario)
    bus = build_mpu9150_bus(traj, clock_ns=clock, t0_ns=clock.t - int(truth_start_s * 1e9),
                            error_model=errors, seed=seed, with_magnetometer=False)
    for reg, value in ((R.PWR_MGMT_1, 0x01), (R.CONFIG, dlpf), (R.SMPLRT_DIV, smplrt_div),
                       (R.ACCEL_CONFIG, accel_fs << R.FS_SEL_SHIFT),
                       (R.GYRO_CONFIG, gyro_fs << R.FS_SEL_SHIFT), (R.FIFO_EN, fifo_en),
                       (R.USER_CTRL, (R.USER_CTRL_FIFO_EN if fifo else 0) | R.USER_CTRL_FIFO_RESET)):
        bus.write_byte_data(ADDR, reg, value)
    return clock, bus


def fifo_count(bus) -> int:
    hi, lo = bus.read_i2c_block_data(ADDR, R.FIFO_COUNTH, 2)
    return hi << 8 | lo


def drain(bus) -> bytes:
    out = b""
    n = fifo_count(bus)
    while n > 0:
        m = min(n, 224)
        rd = i2c_msg.read(ADDR, m)
        bus.i2c_rdwr(i2c_msg.write(ADDR, [R.FIFO_R_W]), rd)
        out += bytes(rd)
        n -= m
    return out


def words_of(data: bytes, per_sample: int = 7) -> np.ndarray:
    return np.frombuffer(data, dtype=">i2").astype(int).reshape(-1, per_sample)


def reference_words(model, t_ns: int, afs: int = 0, gfs: int = 0) -> list[int]:
    """The error model of one sample, computed the plain scalar way (noise-free errors)."""
    e = model.errors
    st = model.trajectory.state((t_ns - model.t0_ns) / 1e9)
    f_body = quat_to_rotmat(st.quat_wxyz).T @ (st.acc_ned_m_s2 - np.array([0.0, 0.0, G]))
    b2s = mounting_matrix(DEFAULT_MOUNTING).T
    acc = np.diag(e.accel_scale) @ np.array(e.accel_misalign) @ b2s @ f_body + e.accel_bias_m_s2
    gyr = np.diag(e.gyro_scale) @ np.array(e.gyro_misalign) @ b2s @ st.rate_body_rad_s + e.gyro_bias_rad_s
    raw = [*(acc / G * R.ACCEL_LSB_PER_G_BY_SEL[afs]), (e.temp_c - 35.0) * 340.0,
           *(gyr / DEG * R.GYRO_LSB_PER_DPS_BY_SEL[gfs])]
    return [int(min(32767, max(-32768, round(float(x))))) for x in raw]


def assert_words_match(got: np.ndarray, want: np.ndarray) -> None:
    """Equal, up to a 1-LSB flip where a value sits within rounding of a half-LSB tie."""
    diff = np.abs(np.asarray(got) - np.asarray(want))
    assert diff.max() <= 1
    assert np.count_nonzero(diff) <= max(1, diff.size // 10_000)


# ---------------------------------------------------------------------------------------
# Vectorised trajectories


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_vectorised_states_equal_the_scalar_state(name):
    traj = make_trajectory(name)
    ts = np.concatenate([[-1.0, 0.0, 7.999, 8.0, 8.0005, 9.0],
                         np.linspace(0.0, 2.5 * traj.duration_s, 4001)])
    got = traj.states(ts)
    want = TruthStates.stack([traj.state(float(t)) for t in ts])
    for field in ("t_s", "vel_ned_m_s", "acc_ned_m_s2", "quat_wxyz", "rate_body_rad_s"):
        assert np.allclose(getattr(got, field), getattr(want, field), rtol=0, atol=1e-12), field
    assert np.allclose(got.pos_ned_m, want.pos_ned_m, rtol=0, atol=1e-9)  # laps of 100s of m
    assert got.quat_wxyz.shape == (len(ts), 4) and got.acc_ned_m_s2.shape == (len(ts), 3)


# ---------------------------------------------------------------------------------------
# Batched latching = per-sample semantics


@pytest.mark.parametrize("scenario", ["tennis_court", "tennis_court_bob", "car_drive", "static"])
def test_fifo_words_equal_the_per_sample_model_whatever_the_batch_size(scenario):
    clock, bus = make_bus(scenario)
    mpu = bus.mpu
    got = b""
    # reads 0.3 ms .. 60 ms apart: batches of 0, 1, a few, ~10 and ~60 samples
    for step_s in [0.0003, 0.001, 0.0037, 0.010, 0.0017, 0.060, 0.002, 0.0101] * 6:
        clock.advance(step_s)
        got += drain(bus)
        if got:
            newest = bytes(bus.read_i2c_block_data(ADDR, R.ACCEL_XOUT_H, 14))
            assert newest == got[-14:]  # the data registers hold the newest sample
    times = list(mpu.latch_times_ns)
    assert mpu.samples_latched == len(times) == len(got) // 14 > 500
    assert np.all(np.diff(times) > 0)
    want = np.array([reference_words(mpu, t) for t in times])
    assert_words_match(words_of(got), want)


@pytest.mark.parametrize("errors", [STATIC_ERRORS, ErrorModel.default(5)], ids=["static", "noisy"])
def test_batch_size_does_not_change_the_stream_or_the_latch_instants(errors):
    """Reading every sample, every 20 ms or irregularly gives the same latch instants and
    the same words: noise and bias-walk draws are taken in sample order (one row per
    sample), so batching changes nothing short of a FIFO overflow."""
    def run(steps_s):
        clock, bus = make_bus("car_drive", errors=errors, seed=5)
        data = b""
        for step_s in steps_s:
            clock.advance(step_s)
            data += drain(bus)
        return words_of(data), list(bus.mpu.latch_times_ns)

    one, t_one = run([0.001] * 300)
    many, t_many = run([0.020] * 15)
    mixed, t_mixed = run([0.0037, 0.02, 0.001, 0.05] * 5)
    k = min(len(t_one), len(t_many), len(t_mixed))
    assert k > 250 and t_one[:k] == t_many[:k] == t_mixed[:k]
    assert_words_match(many[:k], one[:k])
    assert_words_match(mixed[:k], one[:k])


def test_states_fallback_without_a_vectorised_trajectory():
    class ScalarOnly:  # a trajectory with state() only (as PoseTrajectory)
        def __init__(self, traj):
            self.traj = traj
            self.duration_s = traj.duration_s

        def state(self, t_s):
            return self.traj.state(t_s)

    clock_a, vec = make_bus("tennis_court")
    clock_b, loop = make_bus(trajectory=ScalarOnly(make_trajectory("tennis_court")))
    clock_a.advance(0.05)
    clock_b.advance(0.05)  # 50 samples >= VECTORISED_STATES_MIN in one batch
    assert VECTORISED_STATES_MIN < 50
    a, b = drain(vec), drain(loop)
    assert len(a) == len(b) == 50 * 14
    assert_words_match(words_of(a), words_of(b))
    pose = PoseTrajectory()
    pose.tumble(9.0)
    clock, bus = make_bus(trajectory=pose)
    clock.advance(0.03)
    data = drain(bus)
    want = np.array([reference_words(bus.mpu, t) for t in bus.mpu.latch_times_ns])
    assert_words_match(words_of(data), want)


@pytest.mark.parametrize("fifo_en,cols", [
    (R.FIFO_EN_ACCEL, [0, 1, 2]),
    (R.FIFO_EN_TEMP, [3]),
    (R.FIFO_EN_TEMP | R.FIFO_EN_XG | R.FIFO_EN_ZG, [3, 4, 6]),
    (R.FIFO_EN_ACCEL | R.FIFO_EN_YG, [0, 1, 2, 5]),
    (ALL_WORDS, [0, 1, 2, 3, 4, 5, 6]),
])
def test_fifo_layout_follows_fifo_en(fifo_en, cols):
    clock, bus = make_bus("tennis_court", fifo_en=fifo_en)
    clock.advance(0.0125)
    data = drain(bus)
    mpu = bus.mpu
    times = list(mpu.latch_times_ns)
    assert len(data) == 2 * len(cols) * len(times) and len(times) == 12
    want = np.array([reference_words(mpu, t) for t in times])[:, cols]
    assert_words_match(words_of(data, len(cols)), want)


def test_overflow_keeps_the_newest_bytes_and_flags_it():
    clock, bus = make_bus("tennis_court")
    mpu = bus.mpu
    clock.advance(0.050)
    assert fifo_count(bus) == 50 * 14
    assert not bus.read_byte_data(ADDR, R.INT_STATUS) & R.INT_FIFO_OFLOW
    latched = mpu.samples_latched
    clock.advance(0.030)  # 80 samples queued: 1120 bytes > 1024
    assert fifo_count(bus) == 1024
    assert bus.read_byte_data(ADDR, R.INT_STATUS) & R.INT_FIFO_OFLOW
    assert mpu.samples_latched == latched + 30
    stream = bytes(mpu.fifo)
    times = list(mpu.latch_times_ns)
    want = np.array([reference_words(mpu, t) for t in times[-73:]])
    # 1024 = 73 samples + 2 bytes: the stream now starts inside an older sample
    assert_words_match(words_of(stream[2:]), want)
    # A long stall: only the newest FIFO-full (+1) samples are computed, still overflowing.
    drain(bus)
    bus.read_byte_data(ADDR, R.INT_STATUS)
    latched = mpu.samples_latched
    clock.advance(2.0)
    assert fifo_count(bus) == 1024
    assert bus.read_byte_data(ADDR, R.INT_STATUS) & R.INT_FIFO_OFLOW
    assert mpu.samples_latched - latched == 1024 // 14 + 1
    times = list(mpu.latch_times_ns)
    period_ns = 1e9 / (1 + STATIC_ERRORS.clock_ppm * 1e-6) / 1000.0
    assert abs(times[-1] - clock.t) < period_ns
    want = np.array([reference_words(mpu, t) for t in times[-73:]])
    assert_words_match(words_of(bytes(mpu.fifo)[2:]), want)


def test_register_mode_without_fifo_latches_the_newest_only():
    clock, bus = make_bus("tennis_court", fifo=False)
    mpu = bus.mpu
    clock.advance(0.0204)
    data = bus.read_i2c_block_data(ADDR, R.ACCEL_XOUT_H, 14)
    assert fifo_count(bus) == 0 and len(mpu.fifo) == 0
    assert mpu.samples_latched == 1  # 20 due, only the newest is computed
    assert bus.read_byte_data(ADDR, R.INT_STATUS) & R.INT_DATA_RDY
    assert words_of(bytes(data))[0].tolist() == reference_words(mpu, mpu.latch_times_ns[-1])


def test_saturation_pins_motion_words_not_temperature():
    clock, bus = make_bus("tennis_court")
    bus.force_saturation(True)
    clock.advance(0.012)
    w = words_of(drain(bus))
    assert len(w) == 12
    assert np.all(w[:, [0, 1, 2, 4, 5, 6]] == 32767)
    assert np.all(w[:, 3] == round((31.7 - 35.0) * 340))
    bus.force_saturation(False)
    clock.advance(0.005)
    assert not np.any(words_of(drain(bus))[:, [0, 1, 2, 4, 5, 6]] == 32767)


def test_full_scale_selection_and_int16_clipping():
    clock, bus = make_bus("car_drive", accel_fs=3, gyro_fs=3)
    clock.advance(0.02)
    data = drain(bus)
    want = np.array([reference_words(bus.mpu, t, 3, 3) for t in bus.mpu.latch_times_ns])
    assert len(want) == 20
    assert_words_match(words_of(data), want)
    # a 40 m/s^2 bias on +-2 g: clipped at the int16 limit, never wrapped
    errors = dataclasses.replace(STATIC_ERRORS, accel_bias_m_s2=(40.0, -40.0, 0.0))
    clock, bus = make_bus("static", errors=errors)
    clock.advance(0.01)
    w = words_of(drain(bus))
    assert np.all(w[:, 0] == 32767) and np.all(w[:, 1] == -32768)


def test_scalar_measure_still_works_and_leaves_the_bias_alone():
    clock, bus = make_bus("tennis_court")
    mpu = bus.mpu
    t = clock.t + 3_000_000
    acc, temp, gyr = mpu.measure(t)
    assert all(isinstance(v, int) for v in (*acc, temp, *gyr))
    assert [*acc, temp, *gyr] == reference_words(mpu, t)
    errors = dataclasses.replace(STATIC_ERRORS, accel_bias_rw_m_s2_sqrt_s=0.01)
    clock, bus = make_bus("static", errors=errors)
    before = bus.mpu.accel_bias_m_s2
    for _ in range(5):
        bus.mpu.measure(clock.t)
    assert np.array_equal(bus.mpu.accel_bias_m_s2, before)


# ---------------------------------------------------------------------------------------
# Random parts: statistics, not a particular stream


def test_bias_random_walk_has_the_variance_of_sequential_steps():
    """RW^2 * dt per sample period, whether a read latches 1, 10 or (on a stall, with the
    skipped samples folded into one step) hundreds of samples."""
    rw_a, rw_g = 2e-3, 3e-4
    errors = ErrorModel(accel_bias_rw_m_s2_sqrt_s=rw_a, gyro_bias_rw_rad_s_sqrt_s=rw_g)
    for step_s, fifo in ((0.001, True), (0.010, True), (0.5, True), (0.5, False)):
        clock, bus = make_bus("static", errors=errors, fifo=fifo, seed=7)
        mpu = bus.mpu
        biases = []
        for _ in range(1000):
            clock.advance(step_s)
            fifo_count(bus)  # a transaction: latches what is due
            mpu.fifo.clear()
            biases.append(np.concatenate([mpu.accel_bias_m_s2, mpu.gyro_bias_rad_s]))
        b = np.array(biases)
        period_s = 1e-3  # ideal clock
        var = np.var(np.diff(b, axis=0), axis=0) / (step_s / period_s)  # per sample period
        assert var[:3] == pytest.approx(np.full(3, rw_a**2 * period_s), rel=0.3), (step_s, fifo)
        assert var[3:] == pytest.approx(np.full(3, rw_g**2 * period_s), rel=0.3), (step_s, fifo)


@pytest.mark.parametrize("dlpf", [1, 3, 6])
def test_noise_follows_the_dlpf_bandwidth_and_temperature_noise(dlpf):
    errors = ErrorModel(accel_noise_ug_sqrt_hz=400.0, gyro_noise_dps_sqrt_hz=0.005, temp_noise_c=0.5)
    clock, bus = make_bus("static", errors=errors, dlpf=dlpf, seed=dlpf)
    data = b""
    for step_s in (0.001, 0.01, 0.06) * 60:  # 4260 samples in batches of 1, 10 and 60
        clock.advance(step_s)
        data += drain(bus)
    w = words_of(data)
    bw_acc, bw_gyr = R.DLPF_BANDWIDTH_HZ[dlpf]
    sa = 400e-6 * math.sqrt(bw_acc) * 16384  # LSB at +-2 g
    sg = 0.005 * math.sqrt(bw_gyr) * 131.0  # LSB at +-250 dps
    assert np.std(w[:, 0:3], axis=0) == pytest.approx(np.full(3, sa), rel=0.06)
    assert np.std(w[:, 4:7], axis=0) == pytest.approx(np.full(3, sg), rel=0.06)
    assert np.std(w[:, 3]) == pytest.approx(0.5 * 340, rel=0.06)
    assert np.mean(w[:, 3]) == pytest.approx((30.0 - 35.0) * 340, abs=10)
    # noise is independent between samples and axes
    assert abs(np.corrcoef(w[:-1, 0], w[1:, 0])[0, 1]) < 0.06
    assert abs(np.corrcoef(w[:, 0], w[:, 1])[0, 1]) < 0.06


def test_seeded_streams_are_reproducible():
    def run(seed):
        clock, bus = make_bus("tennis_court", errors=ErrorModel.default(seed), seed=seed)
        data = b""
        for step in (0.001, 0.004, 0.01, 0.03) * 5:
            clock.advance(step)
            data += drain(bus)
        return data

    assert run(3) == run(3)
    assert run(3) != run(4)
