"""MPU-9150 driver and register-level simulator.

Decode functions against datasheet byte patterns; the register model against the register
map (literal addresses and values, not the shared constants); the full driver on the
simulated bus with a hand-advanced clock.
"""

import dataclasses
import errno
import math
import threading
import time

import numpy as np
import pytest
from smbus2 import i2c_msg

from drivers.errors import DeviceNotFound, WrongDevice
from drivers.mpu9150 import (
    POLL_MIN_WAIT_S,
    Mpu9150Config,
    Mpu9150Driver,
    decode_ak8975,
    decode_burst,
)
from drivers.samples import ImuFlags, ImuSample, MagSample
from drivers.sim.mpu9150_model import (
    DEFAULT_ASA,
    ErrorModel,
    SimI2CBus,
    build_mpu9150_bus,
)
from drivers.sim.trajectory import make_trajectory
from fusion.frames import mounting_matrix, quat_to_rotmat

G = 9.80665
DEG = math.pi / 180.0
MOUNT = mounting_matrix("chip_up_x_forward")
FIELD_NED = np.array([22.0, 0.0, 42.0])


class FakeClock:
    """Monotonic ns clock advanced by hand; ``sleep`` advances it too."""

    def __init__(self, t_ns: int = 5_000_000_000):
        self.t = t_ns

    def __call__(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += int(round(s * 1e9))

    advance = sleep


def _be(*words):
    return b"".join(int(w).to_bytes(2, "big", signed=True) for w in words)


def make(scenario="static", errors=None, clock=None, **cfg):
    clock = clock or FakeClock()
    bus = build_mpu9150_bus(make_trajectory(scenario), clock_ns=clock, t0_ns=clock.t,
                            error_model=errors or ErrorModel.ideal(), seed=3)
    drv = Mpu9150Driver(bus, Mpu9150Config(**cfg), clock_ns=clock, sleep=clock.sleep)
    return clock, bus, drv


def run_for(clock, drv, seconds, step_s=0.005):
    out = []
    for _ in range(int(round(seconds / step_s))):
        clock.advance(step_s)
        out += drv.poll()
    return out


def imu_only(samples):
    return [s for s in samples if isinstance(s, ImuSample)]


def mag_only(samples):
    return [s for s in samples if isinstance(s, MagSample)]


# ---------------------------------------------------------------------------------------
# Pure decoding: datasheet byte patterns


@pytest.mark.parametrize(
    "range_g,lsb,raw_bytes,expected_g",
    [
        (2, 16384.0, b"\x40\x00", 1.0),
        (2, 16384.0, b"\xC0\x00", -1.0),
        (4, 8192.0, b"\x20\x00", 1.0),
        (8, 4096.0, b"\x10\x00", 1.0),
        (16, 2048.0, b"\x08\x00", 1.0),
        (16, 2048.0, b"\x7F\xFF", 32767 / 2048),
        (2, 16384.0, b"\x80\x00", -2.0),
    ],
)
def test_decode_burst_accel_each_range(range_g, lsb, raw_bytes, expected_g):
    cfg = Mpu9150Config(accel_range_g=range_g)
    assert cfg.accel_lsb_per_g == lsb
    data = raw_bytes * 3 + b"\x00\x00" + b"\x00\x00" * 3
    accel, temp, gyro = decode_burst(data, cfg.accel_lsb_per_g, 131.0)
    assert accel == pytest.approx((expected_g * G,) * 3, rel=1e-12)
    assert gyro == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "range_dps,lsb,raw_bytes,expected_dps",
    [
        (250, 131.0, b"\x00\x83", 1.0),  # 131 LSB = 1 deg/s
        (250, 131.0, b"\xFF\x7D", -1.0),
        (500, 65.5, b"\x00\x83", 2.0),
        (1000, 32.8, b"\x01\x48", 10.0),  # 328
        (2000, 16.4, b"\x00\xA4", 10.0),  # 164
    ],
)
def test_decode_burst_gyro_each_range(range_dps, lsb, raw_bytes, expected_dps):
    cfg = Mpu9150Config(gyro_range_dps=range_dps)
    assert cfg.gyro_lsb_per_dps == lsb
    data = b"\x00\x00" * 3 + b"\x00\x00" + raw_bytes * 3
    _, _, gyro = decode_burst(data, 16384.0, cfg.gyro_lsb_per_dps)
    assert gyro == pytest.approx((expected_dps * DEG,) * 3, rel=1e-12)


@pytest.mark.parametrize("raw,temp_c", [(0, 35.0), (340, 36.0), (-1700, 30.0), (-32768, -32768 / 340 + 35)])
def test_decode_burst_temperature(raw, temp_c):
    _, temp, _ = decode_burst(_be(0, 0, 0, raw, 0, 0, 0), 16384.0, 131.0)
    assert temp == pytest.approx(temp_c, abs=1e-12)


def test_decode_burst_is_big_endian_in_register_order():
    data = _be(16384, -8192, 4096, 0, 131, -262, 393)
    accel, _, gyro = decode_burst(data, 16384.0, 131.0)
    assert accel == pytest.approx((G, -0.5 * G, 0.25 * G))
    assert gyro == pytest.approx((DEG, -2 * DEG, 3 * DEG))
    with pytest.raises(ValueError):
        decode_burst(data[:13], 16384.0, 131.0)


def test_decode_ak8975_sensitivity_remap_and_flags():
    # HX=100, HY=-200, HZ=300 little-endian; ASA 128 -> factor (128+128)/256 = 1.
    raw = (100).to_bytes(2, "little", signed=True) + (-200).to_bytes(2, "little", signed=True) \
        + (300).to_bytes(2, "little", signed=True)
    mag, flags = decode_ak8975(raw + b"\x00", (128, 128, 128))
    # accel x <- mag y, accel y <- mag x, accel z <- -mag z; 0.3 uT/LSB
    assert mag == pytest.approx((-60.0, 30.0, -90.0))
    assert flags == ImuFlags.NONE
    mag, _ = decode_ak8975(raw + b"\x00", (0xB0, 0xB2, 0xA8))
    fx, fy, fz = ((a + 128) / 256 for a in (0xB0, 0xB2, 0xA8))
    assert mag == pytest.approx((-200 * fy * 0.3, 100 * fx * 0.3, -300 * fz * 0.3))
    # ST1..ST2 form (8 bytes); HOFL 0x08, DERR 0x04
    mag8, flags8 = decode_ak8975(b"\x01" + raw + b"\x08", (128, 128, 128))
    assert mag8 == pytest.approx((-60.0, 30.0, -90.0))
    assert flags8 == ImuFlags.MAG_OVERFLOW
    _, flags = decode_ak8975(raw + b"\x0C", (128, 128, 128))
    assert flags == ImuFlags.MAG_OVERFLOW | ImuFlags.MAG_DATA_ERROR
    with pytest.raises(ValueError):
        decode_ak8975(raw, (128, 128, 128))


def test_config_validation_and_divider():
    assert Mpu9150Config(sample_rate_hz=100, dlpf_cfg=3).smplrt_div == 9
    assert Mpu9150Config(sample_rate_hz=1000, dlpf_cfg=1).smplrt_div == 0
    assert Mpu9150Config(sample_rate_hz=1000, dlpf_cfg=0).smplrt_div == 7  # 8 kHz / 8
    assert Mpu9150Config(sample_rate_hz=200).sample_period_ns == 5_000_000
    for bad in (
        dict(sample_rate_hz=2000, dlpf_cfg=3),  # > 1 kHz with the DLPF on
        dict(sample_rate_hz=300),  # 1000/300 - 1 is not an integer
        dict(sample_rate_hz=1),  # divider 999 > 255
        dict(sample_rate_hz=0),
        dict(accel_range_g=3),
        dict(gyro_range_dps=300),
        dict(dlpf_cfg=7),
        dict(mag_rate_hz=150),
        dict(address=0x70),
    ):
        with pytest.raises(ValueError):
            Mpu9150Config(**bad)


# ---------------------------------------------------------------------------------------
# Register model (literal register-map values)


def test_register_model_identity_and_reset_defaults():
    clock, bus, _ = make()
    assert bus.read_byte_data(0x68, 0x75) == 0x68  # WHO_AM_I
    assert bus.read_byte_data(0x68, 0x6B) == 0x40  # PWR_MGMT_1 reset value: SLEEP
    bus.write_byte_data(0x68, 0x6B, 0x01)
    bus.write_byte_data(0x68, 0x1A, 0x03)
    bus.write_byte_data(0x68, 0x19, 0x09)
    bus.write_byte_data(0x68, 0x1C, 0x10)
    assert bus.read_i2c_block_data(0x68, 0x19, 4) == [0x09, 0x03, 0x00, 0x10]
    bus.write_byte_data(0x68, 0x6B, 0x80)  # DEVICE_RESET
    assert bus.read_byte_data(0x68, 0x6B) == 0x40
    assert bus.read_i2c_block_data(0x68, 0x19, 4) == [0, 0, 0, 0]
    with pytest.raises(OSError) as exc:
        bus.read_byte_data(0x50, 0x00)  # nothing there
    assert exc.value.errno == errno.ENXIO
    with pytest.raises(ValueError):
        bus.read_i2c_block_data(0x68, 0x3B, 33)  # SMBus block limit


def test_sleep_stops_sampling_and_rate_follows_registers():
    clock, bus, _ = make()
    clock.advance(0.1)
    assert bus.read_byte_data(0x68, 0x3A) & 0x01 == 0  # asleep: no data ready
    bus.write_byte_data(0x68, 0x6B, 0x01)  # wake, PLL gyro X
    bus.write_byte_data(0x68, 0x1A, 0x03)  # DLPF 44 Hz -> 1 kHz gyro rate
    bus.write_byte_data(0x68, 0x19, 0x09)  # /10 -> 100 Hz
    bus.write_byte_data(0x68, 0x23, 0xF8)  # FIFO: temp, gyro xyz, accel
    bus.write_byte_data(0x68, 0x6A, 0x44)  # FIFO_EN | FIFO_RESET
    bus.read_byte_data(0x68, 0x3A)
    clock.advance(0.1005)
    assert bus.read_byte_data(0x68, 0x3A) & 0x01 == 0x01  # DATA_RDY
    assert bus.read_byte_data(0x68, 0x3A) & 0x01 == 0x00  # cleared on read
    count = bus.read_i2c_block_data(0x68, 0x72, 2)
    assert (count[0] << 8 | count[1]) == 10 * 14
    # 8 kHz with the DLPF off: SMPLRT_DIV 7 -> 1 kHz
    bus.write_byte_data(0x68, 0x1A, 0x00)
    bus.write_byte_data(0x68, 0x19, 0x07)
    bus.write_byte_data(0x68, 0x6A, 0x44)
    clock.advance(0.0100001)
    count = bus.read_i2c_block_data(0x68, 0x72, 2)
    assert (count[0] << 8 | count[1]) == 10 * 14
    # Overflow: 1024 bytes max, FIFO_OFLOW_INT (0x10) set
    clock.advance(1.0)
    count = bus.read_i2c_block_data(0x68, 0x72, 2)
    assert (count[0] << 8 | count[1]) == 1024
    assert bus.read_byte_data(0x68, 0x3A) & 0x10
    bus.write_byte_data(0x68, 0x6B, 0x41)  # SLEEP again
    bus.write_byte_data(0x68, 0x6A, 0x44)
    clock.advance(0.5)
    assert bus.read_i2c_block_data(0x68, 0x72, 2) == [0, 0]


def test_data_registers_and_fifo_hold_the_same_big_endian_sample():
    clock, bus, _ = make()
    bus.write_byte_data(0x68, 0x6B, 0x01)
    bus.write_byte_data(0x68, 0x1A, 0x03)
    bus.write_byte_data(0x68, 0x19, 0x09)
    bus.write_byte_data(0x68, 0x23, 0xF8)
    bus.write_byte_data(0x68, 0x6A, 0x44)
    clock.advance(0.0101)
    wr, rd = i2c_msg.write(0x68, [0x3B]), i2c_msg.read(0x68, 14)
    bus.i2c_rdwr(wr, rd)
    regs = bytes(rd)
    assert list(rd) == list(regs)
    wr, rd = i2c_msg.write(0x68, [0x74]), i2c_msg.read(0x68, 14)
    bus.i2c_rdwr(wr, rd)
    assert bytes(rd) == regs
    words = [int.from_bytes(regs[i:i + 2], "big", signed=True) for i in range(0, 14, 2)]
    assert words[:3] == [0, 0, 16384]  # at rest, level: chip z reads +1 g (+-2 g range)
    assert words[3] == round((30.0 - 35.0) * 340)
    assert words[4:] == [0, 0, 0]


def test_ak8975_hidden_until_bypass_and_fuse_rom_only_in_fuse_mode():
    clock, bus, _ = make()
    with pytest.raises(OSError) as exc:
        bus.read_byte_data(0x0C, 0x00)
    assert exc.value.errno in (errno.ENXIO, errno.EREMOTEIO)
    bus.write_byte_data(0x68, 0x37, 0x02)  # INT_PIN_CFG.I2C_BYPASS_EN
    assert bus.read_byte_data(0x0C, 0x00) == 0x48  # WIA
    assert bus.read_i2c_block_data(0x0C, 0x10, 3) == [0, 0, 0]  # ASA not readable
    bus.write_byte_data(0x0C, 0x0A, 0x0F)  # fuse ROM access
    assert tuple(bus.read_i2c_block_data(0x0C, 0x10, 3)) == DEFAULT_ASA
    bus.write_byte_data(0x0C, 0x0A, 0x00)
    assert bus.read_i2c_block_data(0x0C, 0x10, 3) == [0, 0, 0]
    bus.write_byte_data(0x68, 0x6A, 0x20)  # I2C_MST_EN: the bypass switch opens
    with pytest.raises(OSError):
        bus.read_byte_data(0x0C, 0x00)


def test_ak8975_single_measurement_timing_and_st2_clears_drdy():
    clock, bus, _ = make()
    bus.write_byte_data(0x68, 0x37, 0x02)
    bus.write_byte_data(0x0C, 0x0A, 0x01)  # single measurement
    clock.advance(0.0070)
    assert bus.read_byte_data(0x0C, 0x02) & 0x01 == 0  # not yet (7.3 ms typ)
    assert bus.read_byte_data(0x0C, 0x0A) == 0x01
    clock.advance(0.0004)
    assert bus.read_byte_data(0x0C, 0x02) & 0x01 == 1  # DRDY
    assert bus.read_byte_data(0x0C, 0x0A) == 0x00  # back to power-down
    data = bus.read_i2c_block_data(0x0C, 0x03, 7)  # HXL..ST2
    assert data[6] == 0  # ST2: no overflow, no error
    assert bus.read_byte_data(0x0C, 0x02) & 0x01 == 0  # the ST2 read cleared DRDY
    mag, _ = decode_ak8975(bytes(data), DEFAULT_ASA)
    assert np.allclose(MOUNT @ np.array(mag), FIELD_NED, atol=0.3)  # level, facing north
    clock.advance(0.05)
    assert bus.read_byte_data(0x0C, 0x02) & 0x01 == 0  # no new data without a trigger


def test_fault_hooks_on_the_bus():
    clock, bus, _ = make()
    bus.inject_errors(2, errno.EIO)
    for _ in range(2):
        with pytest.raises(OSError) as exc:
            bus.read_byte_data(0x68, 0x75)
        assert exc.value.errno == errno.EIO
    assert bus.read_byte_data(0x68, 0x75) == 0x68
    bus.set_unresponsive(True)
    with pytest.raises(OSError) as exc:
        bus.i2c_rdwr(i2c_msg.write(0x68, [0x75]), i2c_msg.read(0x68, 1))
    assert exc.value.errno == errno.EREMOTEIO
    bus.set_unresponsive(False)
    assert bus.read_byte_data(0x68, 0x75) == 0x68
    bus.write_i2c_block_data(0x68, 0x19, [0x04, 0x02])  # block writes auto-increment too
    assert bus.read_i2c_block_data(0x68, 0x19, 2) == [0x04, 0x02]
    bus.close()
    with pytest.raises(OSError):
        bus.read_byte_data(0x68, 0x75)


# ---------------------------------------------------------------------------------------
# The driver on the simulated bus


def test_open_errors_are_clear():
    clock = FakeClock()
    empty = SimI2CBus(clock)
    with pytest.raises(DeviceNotFound):
        Mpu9150Driver(empty, clock_ns=clock, sleep=clock.sleep).open()
    clock, bus, drv = make()
    bus.mpu.regs[0x75] = 0x71  # an MPU-9250 answers
    with pytest.raises(WrongDevice, match="0x71"):
        drv.open()
    assert issubclass(WrongDevice, DeviceNotFound)


def test_driver_at_rest_ideal_sensor_matches_physics():
    clock, bus, drv = make(sample_rate_hz=100, accel_range_g=2, gyro_range_dps=250)
    drv.open()
    assert drv.has_magnetometer and drv.asa == DEFAULT_ASA
    out = run_for(clock, drv, 2.0)
    imu, mag = imu_only(out), mag_only(out)
    assert len(imu) == pytest.approx(200, abs=2)
    assert len(mag) == pytest.approx(100, abs=3)  # 50 Hz
    lsb_m_s2 = G / 16384.0
    for s in imu:
        body = MOUNT @ np.array(s.accel_m_s2)
        assert np.allclose(body, (0.0, 0.0, -G), atol=lsb_m_s2)
        assert s.gyro_rad_s == (0.0, 0.0, 0.0)
        assert s.temp_c == pytest.approx(30.0, abs=1 / 340)
    for m in mag:
        assert np.allclose(MOUNT @ np.array(m.mag_ut), FIELD_NED, atol=0.3)
        assert m.flags == ImuFlags.NONE
    assert imu[0].flags & ImuFlags.TIMESTAMP_RESYNC
    dt = np.diff([s.t_mono_ns for s in imu])
    assert set(dt.tolist()) == {10_000_000}  # exactly the sample period
    assert [s.seq for s in imu] == list(range(imu[0].seq, imu[0].seq + len(imu)))
    # The stamps are the chip's latch instants to within one period.
    latched = list(bus.mpu.latch_times_ns)[-len(imu):]
    assert max(abs(a.t_mono_ns - b) for a, b in zip(imu, latched)) <= 10_000_000
    assert drv.stats.i2c_errors == 0 and drv.stats.samples == len(imu)


def test_driver_in_motion_accel_gyro_mag_match_truth():
    """On the walk, readings equal the truth of the chip's own latch instant."""
    clock, bus, drv = make("tennis_court", sample_rate_hz=100, gyro_range_dps=250)
    traj = bus.mpu.trajectory
    drv.open()
    run_for(clock, drv, 23.0, step_s=0.02)  # up to the first corner (yaw changing)
    out = run_for(clock, drv, 3.0, step_s=0.02)
    imu = imu_only(out)
    latched = list(bus.mpu.latch_times_ns)[-len(imu):]
    rates = []
    for s, t_latch in zip(imu, latched):
        st = traj.state((t_latch - bus.mpu.t0_ns) / 1e9)
        rot = quat_to_rotmat(st.quat_wxyz)
        f_body = rot.T @ (st.acc_ned_m_s2 - np.array([0, 0, G]))
        assert np.allclose(MOUNT @ np.array(s.accel_m_s2), f_body, atol=G / 8192)
        assert np.allclose(MOUNT @ np.array(s.gyro_rad_s), st.rate_body_rad_s, atol=DEG / 131)
        rates.append(st.rate_body_rad_s[2])
    assert max(rates) > 0.8  # it really was turning (peak 1.4 m/s on a 1.5 m arc)
    for m in mag_only(out):
        st = traj.state((m.t_mono_ns - bus.mag.t0_ns) / 1e9)
        expect = quat_to_rotmat(st.quat_wxyz).T @ FIELD_NED
        assert np.allclose(MOUNT @ np.array(m.mag_ut), expect, atol=0.35)


def test_1khz_gives_1000_samples_per_second_none_lost():
    clock, bus, drv = make(sample_rate_hz=1000, dlpf_cfg=1, mag_rate_hz=0)
    drv.open()
    run_for(clock, drv, 0.2, step_s=0.007)
    imu = imu_only(run_for(clock, drv, 2.0, step_s=0.007))
    assert len(imu) == pytest.approx(2000, abs=8)
    seqs = [s.seq for s in imu]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert set(np.diff([s.t_mono_ns for s in imu]).tolist()) == {1_000_000}
    assert drv.stats.fifo_overflows == 0 and drv.stats.resyncs == 1
    # one more simulated second, counted exactly from the chip's own instants
    before = bus.mpu.samples_latched
    n = len(imu_only(run_for(clock, drv, 1.0, step_s=0.005)))
    assert bus.mpu.samples_latched - before == 1000
    assert n == pytest.approx(1000, abs=1)


def test_chip_clock_error_is_tracked_within_a_period():
    errors = ErrorModel(clock_ppm=3000.0)  # a chip oscillator 0.3 % fast
    clock, bus, drv = make(errors=errors, sample_rate_hz=100)
    drv.open()
    rng = np.random.default_rng(0)
    out = []
    for _ in range(3000):  # ~60 s with irregular polling
        clock.advance(float(rng.uniform(0.005, 0.035)))
        out += drv.poll()
    imu = imu_only(out)
    latched = list(bus.mpu.latch_times_ns)[-len(imu):]
    err = np.array([s.t_mono_ns - t for s, t in zip(imu, latched)])
    assert drv.stats.resyncs == 1
    assert np.max(np.abs(err[-2000:])) < 10_000_000 * 1.05
    dt = np.diff([s.t_mono_ns for s in imu[-1000:]])
    assert np.mean(dt) == pytest.approx(10_000_000 / 1.003, rel=2e-4)


def test_io_errors_are_counted_retried_and_recovered_without_bogus_samples():
    clock, bus, drv = make(sample_rate_hz=200, mag_rate_hz=50)
    drv.open()
    good = imu_only(run_for(clock, drv, 0.5))
    out = []
    for burst in (1, 2, 3, 5, 12, 40):
        bus.inject_errors(burst, errno.EIO)
        out += run_for(clock, drv, 0.6)
    stats = drv.stats
    assert stats.i2c_errors >= 1 + 2 + 3 + 5 + 12
    assert stats.retries > 0
    # a failed poll is tried again (chip state and FIFO kept) before any re-initialisation
    assert stats.soft_failures >= 1
    out += run_for(clock, drv, 15.0)  # re-init attempts back off up to 2 s apart
    imu = imu_only(out)
    assert len(imu) > 0.6 * 200 * 4.1
    for s in imu:  # nothing made up: every sample is the resting chip
        assert np.allclose(MOUNT @ np.array(s.accel_m_s2), (0, 0, -G), atol=G / 8192)
        assert s.gyro_rad_s == (0.0, 0.0, 0.0)
    t = [s.t_mono_ns for s in good + imu]
    assert all(b > a for a, b in zip(t, t[1:]))
    seq = [s.seq for s in good + imu]
    assert all(b > a for a, b in zip(seq, seq[1:]))
    # the tail runs clean again at the full rate
    tail = imu_only(run_for(clock, drv, 1.0))
    assert len(tail) == pytest.approx(200, abs=2)


def test_an_error_glitch_loses_no_sample_and_needs_no_reinit():
    """20 failed transactions (5 polls' worth with the retries) at 1 kHz, aligned reads:
    the FIFO keeps filling meanwhile and is read whole after the glitch."""
    clock, bus, drv = make(sample_rate_hz=1000, dlpf_cfg=1, mag_rate_hz=0, read_batch_samples=10)
    drv.open()
    out = []
    for _ in range(300):
        clock.advance(drv.next_wait_s())
        out += drv.poll()
    bus.inject_errors(20, errno.EIO)
    for _ in range(300):
        clock.advance(drv.next_wait_s())
        out += drv.poll()
    seq = [s.seq for s in imu_only(out)]
    assert drv.stats.i2c_errors == 20 and drv.stats.reinits == 0 and drv.stats.soft_failures >= 1
    assert seq == list(range(seq[0], seq[0] + len(seq)))  # not one sample lost


def test_unresponsive_chip_backs_off_then_recovers_with_resync():
    clock, bus, drv = make(sample_rate_hz=100)
    drv.open()
    run_for(clock, drv, 0.5)
    bus.set_unresponsive(True)
    before = bus.transactions
    assert run_for(clock, drv, 10.0, step_s=0.01) == []
    # 8 polls retried as they are (4 attempts each), then exponential backoff: 0.05 s
    # doubling to a 2 s cap -> a handful of re-initialisation attempts in 10 s
    assert bus.transactions - before < 32 + 60
    bus.set_unresponsive(False)
    imu = imu_only(run_for(clock, drv, 3.0, step_s=0.01))
    assert len(imu) > 50
    assert imu[0].flags & ImuFlags.TIMESTAMP_RESYNC
    assert drv.stats.reinits == 1


def test_run_thread_never_dies_on_bus_errors():
    """Real clock and threads: faults poked from the test thread while run() reads."""
    bus = build_mpu9150_bus(make_trajectory("static"), error_model=ErrorModel.default(1))
    drv = Mpu9150Driver(bus, Mpu9150Config(sample_rate_hz=200))
    drv.open()
    got, stop = [], threading.Event()
    th = threading.Thread(target=drv.run, args=(stop, got.append), daemon=True)
    th.start()
    try:
        for i in range(10):
            time.sleep(0.05)
            bus.inject_errors(2 + 3 * (i % 3), errno.EIO)
        time.sleep(0.05)
        bus.set_unresponsive(True)
        time.sleep(0.2)
        bus.set_unresponsive(False)
        deadline = time.monotonic() + 10.0
        n0 = len(got)
        while len(got) < n0 + 50 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert th.is_alive()
    finally:
        stop.set()
        th.join(timeout=5)
    assert not th.is_alive()
    assert len(got) >= n0 + 50
    assert drv.stats.i2c_errors > 0
    for s in imu_only(got):
        assert abs(np.linalg.norm(s.accel_m_s2) - G) < 0.5


def test_saturation_flags():
    clock, bus, drv = make(sample_rate_hz=100)
    drv.open()
    assert all(s.flags & (ImuFlags.ACCEL_SATURATED | ImuFlags.GYRO_SATURATED) == 0
               for s in imu_only(run_for(clock, drv, 0.2)))
    bus.force_saturation(True)
    out = run_for(clock, drv, 0.3)
    imu, mag = imu_only(out), mag_only(out)
    assert imu and all(s.flags & ImuFlags.ACCEL_SATURATED and s.flags & ImuFlags.GYRO_SATURATED for s in imu)
    assert mag and all(m.flags & ImuFlags.MAG_OVERFLOW for m in mag)
    bus.force_saturation(False)
    run_for(clock, drv, 0.1)
    assert not imu_only(run_for(clock, drv, 0.2))[-1].flags & ImuFlags.ACCEL_SATURATED


def test_stuck_axis_flag_and_switch():
    # The ideal static sensor repeats identical words: exactly what the check looks for.
    clock, bus, drv = make(sample_rate_hz=100, stuck_samples=50)
    drv.open()
    imu = imu_only(run_for(clock, drv, 1.0))
    assert not any(s.flags & ImuFlags.STUCK_AXIS for s in imu[:48])
    assert all(s.flags & ImuFlags.STUCK_AXIS for s in imu[50:])
    clock, bus, drv = make(sample_rate_hz=100, stuck_samples=0)
    drv.open()
    assert not any(s.flags & ImuFlags.STUCK_AXIS for s in imu_only(run_for(clock, drv, 1.0)))
    clock, bus, drv = make(errors=ErrorModel.default(2), sample_rate_hz=100)
    drv.open()
    assert not any(s.flags & ImuFlags.STUCK_AXIS for s in imu_only(run_for(clock, drv, 1.0)))


def test_fifo_overflow_after_a_stall_resets_and_reveals_the_gap():
    clock, bus, drv = make(sample_rate_hz=1000, dlpf_cfg=1, mag_rate_hz=0)
    drv.open()
    a = imu_only(run_for(clock, drv, 0.1))
    clock.advance(0.5)  # the host stalls: 500 samples > 73 fit in the FIFO
    b = imu_only(run_for(clock, drv, 0.1))
    assert drv.stats.fifo_overflows == 1
    assert b[0].flags & ImuFlags.TIMESTAMP_RESYNC
    gap = b[0].seq - a[-1].seq
    assert gap == pytest.approx((b[0].t_mono_ns - a[-1].t_mono_ns) / 1e6, abs=1.5)
    assert gap > 400


def test_mpu6050_without_magnetometer_still_works():
    clock = FakeClock()
    bus = build_mpu9150_bus(make_trajectory("static"), clock_ns=clock, t0_ns=clock.t,
                            error_model=ErrorModel.ideal(), with_magnetometer=False)
    drv = Mpu9150Driver(bus, Mpu9150Config(), clock_ns=clock, sleep=clock.sleep)
    drv.open()
    assert not drv.has_magnetometer
    out = run_for(clock, drv, 1.0)
    assert len(imu_only(out)) == pytest.approx(100, abs=1) and not mag_only(out)
    assert drv.stats.i2c_errors == 0


def test_register_polling_mode_uses_the_14_byte_burst():
    clock, bus, drv = make(sample_rate_hz=100, use_fifo=False, mag_rate_hz=0)
    drv.open()
    imu = imu_only(run_for(clock, drv, 1.0, step_s=0.004))
    assert len(imu) == pytest.approx(100, abs=2)
    for s in imu:
        assert np.allclose(MOUNT @ np.array(s.accel_m_s2), (0, 0, -G), atol=G / 8192)


def test_noise_model_matches_the_stated_densities():
    errors = ErrorModel(accel_noise_ug_sqrt_hz=400.0, gyro_noise_dps_sqrt_hz=0.005)
    clock, bus, drv = make(errors=errors, sample_rate_hz=100, dlpf_cfg=3,
                           accel_range_g=2, gyro_range_dps=250, mag_rate_hz=0)
    drv.open()
    imu = imu_only(run_for(clock, drv, 20.0, step_s=0.02))
    acc = np.array([s.accel_m_s2 for s in imu])
    gyr = np.array([s.gyro_rad_s for s in imu])
    # sigma = density * sqrt(DLPF bandwidth): 400 ug * sqrt(44 Hz), 0.005 dps * sqrt(42 Hz)
    assert np.std(acc[:, 0]) == pytest.approx(400e-6 * G * math.sqrt(44), rel=0.1)
    assert np.std(gyr[:, 0]) == pytest.approx(0.005 * DEG * math.sqrt(42), rel=0.1)
    assert np.mean(acc[:, 2]) == pytest.approx(G, abs=0.01)


def test_simulation_is_reproducible_with_a_seed():
    def run(seed):
        clock = FakeClock()
        bus = build_mpu9150_bus(make_trajectory("tennis_court"), clock_ns=clock, t0_ns=clock.t, seed=seed)
        drv = Mpu9150Driver(bus, clock_ns=clock, sleep=clock.sleep)
        drv.open()
        return [(s.t_mono_ns, s.accel_m_s2) for s in imu_only(run_for(clock, drv, 0.5))]

    assert run(4) == run(4)
    assert run(4) != run(5)


@pytest.mark.parametrize("rate_hz,n,dlpf", [(100.0, 2, 3), (1000.0, 20, 1), (200.0, 4, 3)])
def test_a_read_short_of_its_group_hands_nothing_over_until_the_group_is_whole(rate_hz, n, dlpf):
    """Reads of several samples (the daemon's ``fifo_read_batch``): a probe (or early) read
    that comes before the group's last sample latched hands its samples over with the next
    read, so every hand-over ends on a read's last sample (seq % N == N - 1), fresh (at
    most a quarter period + the jitter old), with no sample lost or repeated."""
    clock, bus, drv = make("static", sample_rate_hz=rate_hz, dlpf_cfg=dlpf, mag_rate_hz=50.0,
                           read_batch_samples=n)
    drv.open()
    clock.advance(0.0037)
    jitter_s = 0.0002
    reads = _run_aligned(clock, drv, 8.0, jitter_s)
    latched = list(bus.mpu.latch_times_ns)
    settled = [r for r in reads if r[0] > reads[0][0] + 5e9]
    assert settled and drv.stats.early_reads <= 0.02 * len(reads)
    assert all(got[-1].seq % n == n - 1 for _, got in settled)
    seqs = [x.seq for _, got in reads for x in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost, nothing twice
    stamps = [x for _, got in reads for x in got]
    true_of = {x.seq: t for x, t in zip(stamps[-len(latched):], latched[-len(stamps):])}
    period_ns = 1e9 / rate_hz
    bound_ms = (max(0.25 * period_ns, POLL_MIN_WAIT_S * 1e9) + jitter_s * 1e9 + 0.3e6) / 1e6
    ages_ms = [(t_read - true_of[got[-1].seq]) / 1e6 for t_read, got in settled]
    assert max(ages_ms) < 1.2 * bound_ms


def _run_aligned(clock, drv, seconds, jitter_max_s, seed=7):
    """The driver's own schedule (``next_wait_s``) on the fake clock, each wake-up late by
    a random 0..jitter_max_s (a scheduler); returns (read time, IMU samples) per read."""
    rng = np.random.default_rng(seed)
    reads = []
    end = clock.t + int(seconds * 1e9)
    while clock.t < end:
        clock.advance(drv.next_wait_s() + rng.uniform(0.0, jitter_max_s))
        t_read = clock.t
        got = imu_only(drv.poll())
        if got:
            reads.append((t_read, got))
    return reads


@pytest.mark.parametrize("rate_hz,n,dlpf,ppm", [(1000.0, 10, 1, 250.0), (100.0, 1, 3, -250.0),
                                                (200.0, 2, 3, 100.0)])
def test_aligned_reads_take_whole_groups_fresh_and_keep_true_timestamps(rate_hz, n, dlpf, ppm):
    """read_batch_samples = N: after the clock estimate settles, each read ends on a group's
    last sample (seq % N == N - 1), comes less than a quarter period + the wake-up jitter
    after that sample latched, and the stamps stay within 0.3 ms of the chip's real latch
    instants (``latch_times_ns`` of the register model), whatever the first read's phase
    and with a chip clock 250 ppm off."""
    errors = dataclasses.replace(ErrorModel.ideal(), clock_ppm=ppm)
    clock, bus, drv = make("static", errors=errors, sample_rate_hz=rate_hz, dlpf_cfg=dlpf,
                           mag_rate_hz=50.0, read_batch_samples=n)
    drv.open()
    clock.advance(0.0037)  # an arbitrary phase
    jitter_s = 0.0002
    reads = _run_aligned(clock, drv, 9.0, jitter_s)
    latched = list(bus.mpu.latch_times_ns)
    # phase (probes) and period (from the 2 s baseline) learnt by 5 s
    settled = [r for r in reads if r[0] > reads[0][0] + 5e9]
    assert len(settled) > 0.9 * 4.0 * rate_hz / n
    period_ns = 1e9 / rate_hz
    # a probe read that comes before the group's last sample takes what is there; the
    # rest of the group follows in the next read: at most 1 read in 8 more than groups
    groups = sum(1 for _, got in settled for x in got if x.seq % n == n - 1)
    assert len(settled) <= groups * (1 + 1 / 8) * 1.05 + 5
    true_of = {}  # stamp -> real latch instant: samples and latches in the same order
    stamps = [s for _, got in reads for s in got]
    for s, t_true in zip(stamps[-len(latched):], latched[-len(stamps):]):
        true_of[s.seq] = t_true
    errs_ms, ages_ms = [], []
    for t_read, got in settled:
        errs_ms += [abs(x.t_mono_ns - true_of[x.seq]) / 1e6 for x in got]
        if got[-1].seq % n == n - 1:  # the group's last sample: how old when read
            ages_ms.append((t_read - true_of[got[-1].seq]) / 1e6)
    assert max(errs_ms) < 0.3
    assert len(ages_ms) >= 0.98 * groups
    # scheduled a margin (<= a quarter period) after the predicted latch, but never
    # sooner than the driver's shortest wait after the previous read, plus the jitter
    bound_ns = max(0.25 * period_ns, POLL_MIN_WAIT_S * 1e9) + jitter_s * 1e9 + 0.3e6
    assert max(ages_ms) < 1.2 * bound_ns / 1e6
    assert drv.stats.resyncs == 1 and drv.stats.fifo_overflows == 0
    assert drv.stats.early_reads <= 0.02 * len(reads)


@pytest.mark.parametrize("rate_hz,n,dlpf", [(1000.0, 10, 1), (100.0, 1, 3), (100.0, 2, 3), (1000.0, 20, 1)])
def test_aligned_reads_carry_the_magnetometer_at_its_rate(rate_hz, n, dlpf):
    """Reads 10 ms apart (>= the AK8975's 9 ms conversion): the magnetometer is triggered
    at one FIFO read and read at the next, 50 Hz as configured, and the driver wakes for
    the FIFO reads (and probes) only."""
    clock, bus, drv = make("static", sample_rate_hz=rate_hz, dlpf_cfg=dlpf, mag_rate_hz=50.0,
                           read_batch_samples=n)
    drv.open()
    polls, mags = 0, []
    end = clock.t + int(5e9)
    while clock.t < end:
        clock.advance(drv.next_wait_s())
        polls += 1
        mags += mag_only(drv.poll())
    assert len(mags) == pytest.approx(5 * 50, abs=3)
    reads_per_s = rate_hz / n
    assert polls <= 5 * reads_per_s * (1 + 1 / 8) + 10  # one wake-up per group, plus the probes
    dt = np.diff([m.t_mono_ns for m in mags]) / 1e6
    # a trigger may come up to half a read (5 ms for 10 ms reads) early; the rate is kept
    read_ms = 1000.0 * n / rate_hz
    assert np.all(dt >= 20.0 - 0.5 * read_ms - 0.01) and np.mean(dt) == pytest.approx(20.0, abs=0.2)
