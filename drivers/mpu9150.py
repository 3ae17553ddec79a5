"""MPU-9150 driver: accel + gyro + temperature through the FIFO, AK8975 magnetometer in
bypass mode. Takes any smbus2-shaped bus (``smbus2.SMBus`` or ``drivers.sim``'s
``SimI2CBus``), an injected monotonic clock and an injected sleep.

Timestamps. IMU samples come from the chip FIFO (accel, temp, gyro: 14 bytes, the same
layout as the 0x3B..0x48 registers). Each sample is stamped from the chip's sample clock,
``t_k = t_k-1 + period``, not from when Python read it. At every read the newest sample in
the FIFO must have been latched in the window (t_before_count - period, t_after_count];
when the prediction leaves that window it is moved back to the nearest edge (a bounded
jitter correction) and the period estimate is nudged, within +-2 %, so a chip clock that
runs fast or slow is tracked. After a gap, an overflow or a re-initialisation the clock
is re-anchored at the upper edge of the window and the first sample carries
``ImuFlags.TIMESTAMP_RESYNC``; its ``seq`` skips by the estimated number of lost samples.

Read scheduling. With ``read_batch_samples = N > 0`` the FIFO is read once per N samples,
just after the N-th has latched: at the predicted sample-clock time of the next sample
whose ``seq % N == N - 1`` plus a margin (``READ_MARGIN_NS``, at most a quarter period).
The newest sample of every batch is therefore at most about the margin old when it is
read (latency), a consumer integrating ``seq``-aligned groups of N samples gets whole
groups, and the thread wakes ``rate / N`` times a second (CPU). Reads that always come
just after a latch can only ever show the clock estimate to be *early*, never late (the
window's upper edge is then always after the prediction), so every
``PROBE_EVERY_READS``-th read is a probe, ``PROBE_LEAD_PERIODS`` (1/2, 1/4, 1/8 of a
period in turn, then the margin) *before* the predicted latch: a sample already there moves the estimate
back to that read's time (the window's upper edge); otherwise it is read a moment later
as usual. Like a bisection, this brings the estimate to within about an eighth of a
period (or the wake-up jitter) of the chip's real sample instants whatever phase the
first read had, and keeps it there as the chip clock drifts. An ordinary read that finds the
group's last sample not yet latched (``stats.early_reads``) doubles the margin (up to its
cap) and reads again soon after; without N the FIFO is polled every
max(4 periods, 2 ms), capped at 20 ms. ``run(..., batch=True)`` hands each read's samples
over as one list. With N > 1 a read that comes short of its group's last sample (a probe,
or an early read) hands nothing over: its samples go with the read that completes the
group, so the newest sample a consumer sees is always one read just after it latched.

Magnetometer: one single measurement at a time (CNTL = 0x01), checked >= 9 ms later
(ST1.DRDY), read as HXL..ST2 in one transfer, and the next one triggered in the same poll
when due. With aligned reads at least 9 ms apart, the magnetometer is serviced at the
FIFO reads only (no wake-ups of its own). A mag sample is stamped at the trigger
time + half the typical conversion time (7.3 ms / 2), the middle of the measurement.

Errors: every transaction is retried up to ``MAX_RETRIES`` times (``stats.retries``,
``stats.i2c_errors``); a poll that still fails is tried again 2 ms later with the chip's
state and FIFO untouched (``stats.soft_failures``: a glitch loses no sample), and only
``SOFT_FAILURES_MAX`` failed polls in a row, or no sample for ``NO_DATA_TIMEOUT_MIN_S``,
re-initialise the chip, with exponential backoff (``REINIT_BACKOFF_*``). ``poll()`` and ``run()`` never raise ``OSError`` or
``DriverError`` after the first successful ``open()``; samples of a failed read are dropped,
never made up. A failed FIFO data read is not retried (a partial read can misalign the
stream): the FIFO is reset and the clock re-anchored instead.
"""

from __future__ import annotations

import errno
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable

from smbus2 import i2c_msg  # pure-Python ctypes structure: no hardware is touched

from drivers import mpu9150_regs as R
from drivers.errors import BusError, DeviceNotFound, DriverError, WrongDevice
from drivers.samples import ImuFlags, ImuSample, MagSample

STANDARD_GRAVITY_M_S2 = 9.80665
DEG_TO_RAD = math.pi / 180.0
NS_PER_S = 1_000_000_000
INT16_MIN, INT16_MAX = -32768, 32767

MAX_RETRIES = 3  # per transaction, after the first attempt
SOFT_FAILURES_MAX = 8  # failed polls in a row (~20 ms) retried as they are before a re-initialisation
SOFT_RETRY_WAIT_NS = 2_000_000  # ... each this long after the last
REINIT_BACKOFF_INITIAL_S = 0.05
REINIT_BACKOFF_MAX_S = 2.0
FIFO_SAMPLE_BYTES = R.DATA_BURST_LEN  # accel(6) temp(2) gyro(6)
FIFO_READ_CHUNK_SAMPLES = 16  # 224 bytes per I2C_RDWR read
MAX_READ_BATCH_SAMPLES = R.FIFO_SIZE_BYTES // FIFO_SAMPLE_BYTES // 2  # 36: half the 1024-byte FIFO
PERIOD_TRIM_MAX = 0.02  # the sample period estimate stays within +-2 % of nominal
PERIOD_TRIM_GAIN = 0.1
BASELINE_AFTER_S = 2.0  # aligned reads: the period is measured from a phase this long after a re-anchor
RESYNC_MIN_NS = 5_000_000  # a correction larger than this (or 3 periods) re-anchors
NO_DATA_TIMEOUT_MIN_S = 0.25  # no sample for this long (or 20 periods): re-initialise
MAG_RATE_MAX_HZ = 100.0  # an AK8975 conversion takes up to 9 ms
MAG_DRDY_TIMEOUT_FACTOR = 3  # give up on a measurement after 3 x the max conversion time
POLL_MIN_WAIT_S = 0.0005
POLL_MAX_WAIT_S = 0.02
READ_MARGIN_NS = 300_000  # an aligned FIFO read comes this long after the batch's last sample
READ_MARGIN_MAX_FRACTION = 0.25  # ... at most a quarter of a sample period
PROBE_EVERY_READS = 8  # every 8th aligned read is a probe *before* the predicted latch ...
PROBE_LEAD_PERIODS = (0.5, 0.25, 0.125)  # ... by these fractions of a period, in turn, then
# by the read margin (the finest step)
DEFAULT_STUCK_SAMPLES = 50
ABSENT_ERRNOS = (errno.ENXIO, errno.EREMOTEIO, errno.ENODEV)
AK_CONVERSION_MAX_NS = R.AK_CONVERSION_MAX_S * NS_PER_S
MAG_DRDY_TIMEOUT_NS = MAG_DRDY_TIMEOUT_FACTOR * R.AK_CONVERSION_MAX_S * NS_PER_S
MAG_STAMP_OFFSET_NS = round(R.AK_CONVERSION_TYP_S * NS_PER_S / 2)  # middle of the measurement
_INT16_LIMITS = (INT16_MIN, INT16_MAX)

ImuOrMag = ImuSample | MagSample


@dataclass(frozen=True)
class Mpu9150Config:
    """Chip settings. Units in names; validated on construction (ValueError)."""

    accel_range_g: int = 4  # 2, 4, 8, 16
    gyro_range_dps: int = 500  # 250, 500, 1000, 2000
    dlpf_cfg: int = 3  # 0..6 (3: accel 44 Hz, gyro 42 Hz)
    sample_rate_hz: float = 100.0  # must be gyro output rate / (1 + SMPLRT_DIV)
    mag_rate_hz: float = 50.0  # 0 disables the magnetometer
    address: int = R.MPU9150_ADDR
    use_fifo: bool = True  # False: data-ready polling with a 14-byte burst
    stuck_samples: int = DEFAULT_STUCK_SAMPLES  # 0 disables the stuck-axis check
    read_batch_samples: int = 0  # > 0: FIFO reads aligned to every N-th sample (module doc)

    def __post_init__(self) -> None:
        if self.accel_range_g not in R.ACCEL_LSB_PER_G:
            raise ValueError(f"accel_range_g must be one of {sorted(R.ACCEL_LSB_PER_G)}")
        if self.gyro_range_dps not in R.GYRO_LSB_PER_DPS:
            raise ValueError(f"gyro_range_dps must be one of {sorted(R.GYRO_LSB_PER_DPS)}")
        if not (isinstance(self.dlpf_cfg, int) and 0 <= self.dlpf_cfg <= 6):
            raise ValueError("dlpf_cfg must be an integer 0..6")
        if self.address not in (R.MPU9150_ADDR, R.MPU9150_ADDR_ALT):
            raise ValueError("address must be 0x68 or 0x69")
        _ = self.smplrt_div  # validates sample_rate_hz
        if not (self.mag_rate_hz == 0 or 0 < self.mag_rate_hz <= MAG_RATE_MAX_HZ):
            raise ValueError(f"mag_rate_hz must be 0 (off) or in (0, {MAG_RATE_MAX_HZ}]")
        if self.stuck_samples < 0:
            raise ValueError("stuck_samples must be >= 0")
        if not (isinstance(self.read_batch_samples, int)
                and 0 <= self.read_batch_samples <= MAX_READ_BATCH_SAMPLES):
            raise ValueError(f"read_batch_samples must be an integer 0..{MAX_READ_BATCH_SAMPLES} "
                             "(half the FIFO)")

    @property
    def gyro_output_rate_hz(self) -> float:
        if self.dlpf_cfg == 0:
            return R.GYRO_OUTPUT_RATE_DLPF_OFF_HZ
        return R.GYRO_OUTPUT_RATE_DLPF_ON_HZ

    @property
    def smplrt_div(self) -> int:
        base = self.gyro_output_rate_hz
        rate = float(self.sample_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError("sample_rate_hz must be positive")
        div_f = base / rate - 1.0
        div = round(div_f)
        if abs(div_f - div) > 1e-6 or not 0 <= div <= R.SMPLRT_DIV_MAX:
            lo = base / (1 + min(R.SMPLRT_DIV_MAX, max(0, math.ceil(div_f))))
            hi = base / (1 + min(R.SMPLRT_DIV_MAX, max(0, math.floor(div_f))))
            raise ValueError(
                f"sample_rate_hz {rate} is not {base:g} Hz / (1 + n), n in 0..255 "
                f"(DLPF_CFG {self.dlpf_cfg}); nearest: {lo:g} or {hi:g} Hz"
            )
        return int(div)

    @property
    def sample_period_ns(self) -> float:
        return NS_PER_S * (1 + self.smplrt_div) / self.gyro_output_rate_hz

    @property
    def accel_lsb_per_g(self) -> float:
        return R.ACCEL_LSB_PER_G[self.accel_range_g]

    @property
    def gyro_lsb_per_dps(self) -> float:
        return R.GYRO_LSB_PER_DPS[self.gyro_range_dps]


@dataclass
class DriverStats:
    samples: int = 0
    mag_samples: int = 0
    i2c_errors: int = 0  # failed transactions (each attempt)
    retries: int = 0
    reinits: int = 0  # successful re-initialisations after a failure
    fifo_overflows: int = 0
    resyncs: int = 0
    mag_timeouts: int = 0
    soft_failures: int = 0  # failed polls retried without re-initialising
    early_reads: int = 0  # aligned reads that came before the batch's last sample had latched


# ---------------------------------------------------------------------------------------
# Pure decoding


def si_per_lsb(accel_lsb_per_g: float, gyro_lsb_per_dps: float) -> tuple[float, float]:
    """(m/s^2 per accel LSB, rad/s per gyro LSB) for the configured full-scale ranges."""
    return STANDARD_GRAVITY_M_S2 / accel_lsb_per_g, DEG_TO_RAD / gyro_lsb_per_dps


def _words_to_si(words, accel_si_per_lsb: float, gyro_si_per_lsb: float):
    """(accel m/s^2, temperature degC, gyro rad/s) of the seven words, the one decoding
    formula (``decode_burst`` and the driver's hot path)."""
    a0, a1, a2, tw, g0, g1, g2 = words
    sa, sg = accel_si_per_lsb, gyro_si_per_lsb
    return ((a0 * sa, a1 * sa, a2 * sa), tw / R.TEMP_LSB_PER_C + R.TEMP_OFFSET_C,
            (g0 * sg, g1 * sg, g2 * sg))


def decode_burst(
    data14: bytes, accel_lsb_per_g: float, gyro_lsb_per_dps: float
) -> tuple[tuple[float, float, float], float, tuple[float, float, float]]:
    """Decode ACCEL_XOUT_H..GYRO_ZOUT_L (big-endian int16 x 7) into
    (accel m/s^2, temperature degC, gyro rad/s), sensor axes."""
    if len(data14) != R.DATA_BURST_LEN:
        raise ValueError(f"need {R.DATA_BURST_LEN} bytes, got {len(data14)}")
    return _words_to_si(struct.unpack(">7h", bytes(data14)),
                        *si_per_lsb(accel_lsb_per_g, gyro_lsb_per_dps))


def ak8975_to_accel_axes(v_mag) -> tuple[float, float, float]:
    """AK8975 axes -> accel/gyro axes: x <- mag y, y <- mag x, z <- -mag z."""
    return (float(v_mag[1]), float(v_mag[0]), -float(v_mag[2]))


def decode_ak8975(
    data: bytes, asa: tuple[int, int, int]
) -> tuple[tuple[float, float, float], ImuFlags]:
    """Decode AK8975 output into (field in accel axes uT, flags).

    ``data`` is ST1..ST2 (8 bytes) or HXL..ST2 (7 bytes). Sensitivity adjustment
    H_adj = H * (ASA + 128) / 256, then 0.3 uT/LSB, then the axis remap.
    """
    data = bytes(data)
    if len(data) == 8:
        raw, st2 = data[1:7], data[7]
    elif len(data) == 7:
        raw, st2 = data[0:6], data[6]
    else:
        raise ValueError(f"need 7 (HXL..ST2) or 8 (ST1..ST2) bytes, got {len(data)}")
    h = struct.unpack("<3h", raw)
    mag = [
        h[i] * (asa[i] + R.AK_ASA_OFFSET) / R.AK_ASA_DIVISOR * R.AK_UT_PER_LSB for i in range(3)
    ]
    flags = ImuFlags.NONE
    if st2 & R.AK_ST2_HOFL:
        flags |= ImuFlags.MAG_OVERFLOW
    if st2 & R.AK_ST2_DERR:
        flags |= ImuFlags.MAG_DATA_ERROR
    return ak8975_to_accel_axes(mag), flags


# ---------------------------------------------------------------------------------------


class Mpu9150Driver:
    """See the module docstring. ``open()`` raises; ``poll()``/``run()`` recover."""

    def __init__(
        self,
        bus,
        config: Mpu9150Config | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.bus = bus
        self.config = config if config is not None else Mpu9150Config()
        self.clock_ns = clock_ns
        self.sleep = sleep
        self.stats = DriverStats()
        self.has_magnetometer = False
        self.asa: tuple[int, int, int] | None = None
        self._addr = self.config.address
        # Derived from the (frozen) config once, not per sample.
        self._period_nom_ns = self.config.sample_period_ns
        self._accel_lsb_per_g = self.config.accel_lsb_per_g
        self._gyro_lsb_per_dps = self.config.gyro_lsb_per_dps
        self._stuck_samples = self.config.stuck_samples
        self._si_per_lsb = si_per_lsb(self._accel_lsb_per_g, self._gyro_lsb_per_dps)
        self._no_data_timeout_ns = max(NO_DATA_TIMEOUT_MIN_S * NS_PER_S, 20 * self._period_nom_ns)
        self._mag_period_ns = NS_PER_S / self.config.mag_rate_hz if self.config.mag_rate_hz else None
        self._ready = False
        self._ever_opened = False
        self._reinit_due_ns = 0
        self._backoff_s = REINIT_BACKOFF_INITIAL_S
        self._seq = -1
        self._last_t_ns: int | None = None
        self._reset_timing()
        self._msgs: dict[tuple[int, int, int], tuple] = {}  # _rdwr_once's reused messages
        self._carry: list = []  # samples of a read short of its group's last (poll)
        self._stuck_words: list[int | None] = [None] * 6
        self._stuck_counts = [0] * 6
        self._mag_trigger_ns: int | None = None
        self._mag_next_ns = 0
        self._batch_n = self.config.read_batch_samples
        self._margin_min_ns = min(READ_MARGIN_NS, READ_MARGIN_MAX_FRACTION * self._period_nom_ns)
        self._margin_ns = self._margin_min_ns
        self._margin_max_ns = READ_MARGIN_MAX_FRACTION * self._period_nom_ns
        self._fifo_due_ns = 0  # next aligned FIFO read (host ns); 0: read at once
        self._soft_failures = 0  # failed polls in a row (module doc: Errors)
        # Aligned reads at least a conversion apart carry the magnetometer with them (a
        # measurement triggered at one read is read at the next): no wake-ups of its own,
        # so nothing competes with the consumer between reads. A trigger may then come up
        # to half a read early, which keeps the configured rate.
        read_period_ns = self._batch_n * self._period_nom_ns
        self._mag_piggyback = bool(self._batch_n) and read_period_ns >= AK_CONVERSION_MAX_NS
        self._mag_slack_ns = read_period_ns / 2 if self._mag_piggyback else 0
        self._expect_seq: int | None = None  # the group's last seq the next read should see
        self._reads = 0  # aligned reads scheduled (every PROBE_EVERY_READS-th is a probe)
        self._probe_leads_ns = tuple(f * self._period_nom_ns for f in PROBE_LEAD_PERIODS) + (
            min(self._margin_min_ns, PROBE_LEAD_PERIODS[-1] * self._period_nom_ns),)
        self._probing = False

    # -- bus helpers --------------------------------------------------------------------
    def _xfer(self, fn, *args):
        last: OSError | None = None
        for attempt in range(MAX_RETRIES + 1):
            try:
                return fn(*args)
            except OSError as exc:
                self.stats.i2c_errors += 1
                last = exc
                if attempt < MAX_RETRIES:
                    self.stats.retries += 1
        raise BusError(f"I2C transaction failed {MAX_RETRIES + 1} times: {last}") from last

    def _read_byte(self, addr: int, reg: int) -> int:
        return self._xfer(self.bus.read_byte_data, addr, reg)

    def _write_byte(self, addr: int, reg: int, value: int) -> None:
        self._xfer(self.bus.write_byte_data, addr, reg, value)

    def _rdwr_once(self, addr: int, reg: int, length: int) -> bytes:
        # The (register write, read) message pair of each burst is built once and reused:
        # smbus2 builds a ctypes buffer per i2c_msg (~7 us a pair, 3-4 bursts per read); the
        # read's bytes are copied out before the pair is used again (one thread polls).
        key = (addr, reg, length)
        pair = self._msgs.get(key)
        if pair is None:
            pair = self._msgs[key] = (i2c_msg.write(addr, [reg]), i2c_msg.read(addr, length))
        wr, rd = pair
        self.bus.i2c_rdwr(wr, rd)
        return bytes(rd)

    def _read_block(self, addr: int, reg: int, length: int) -> bytes:
        """Coherent burst: one combined write-then-read transfer."""
        return self._xfer(self._rdwr_once, addr, reg, length)

    # -- life cycle ---------------------------------------------------------------------
    def open(self) -> None:
        """Probe, reset and configure the chip. Raises DeviceNotFound, WrongDevice, BusError."""
        self._init_chip()
        self._ever_opened = True

    def close(self) -> None:
        """Put the chip to sleep (best effort); the bus belongs to the caller."""
        self._ready = False
        try:
            self.bus.write_byte_data(self._addr, R.PWR_MGMT_1, R.PWR_SLEEP)
        except OSError:
            pass

    def _init_chip(self) -> None:
        self._ready = False
        cfg = self.config
        try:
            who = self._read_byte(self._addr, R.WHO_AM_I)
        except BusError as exc:
            cause = exc.__cause__
            if isinstance(cause, OSError) and cause.errno in ABSENT_ERRNOS:
                raise DeviceNotFound(
                    f"no device answers at I2C address 0x{self._addr:02X}: {cause}"
                ) from cause
            raise
        if who != R.WHO_AM_I_MPU9150:
            other = R.WHO_AM_I_OTHERS.get(who, "an unknown device")
            raise WrongDevice(
                f"WHO_AM_I at 0x{self._addr:02X} is 0x{who:02X} ({other}), "
                f"expected 0x{R.WHO_AM_I_MPU9150:02X} (MPU-9150/MPU-6050)"
            )
        self._write_byte(self._addr, R.PWR_MGMT_1, R.PWR_DEVICE_RESET)
        self.sleep(R.DEVICE_RESET_DELAY_S)
        self._write_byte(self._addr, R.PWR_MGMT_1, R.CLKSEL_PLL_XGYRO)
        self.sleep(R.WAKE_DELAY_S)
        settings = {
            R.SMPLRT_DIV: cfg.smplrt_div,
            R.CONFIG: cfg.dlpf_cfg,
            R.GYRO_CONFIG: R.GYRO_FS_SEL[cfg.gyro_range_dps] << R.FS_SEL_SHIFT,
            R.ACCEL_CONFIG: R.ACCEL_AFS_SEL[cfg.accel_range_g] << R.FS_SEL_SHIFT,
        }
        for reg, value in settings.items():
            self._write_byte(self._addr, reg, value)
        readback = self._read_block(self._addr, R.SMPLRT_DIV, 4)
        if list(readback) != [settings[r] for r in (R.SMPLRT_DIV, R.CONFIG, R.GYRO_CONFIG, R.ACCEL_CONFIG)]:
            raise BusError(f"configuration read back as {readback.hex()}")
        self._write_byte(self._addr, R.USER_CTRL, 0x00)  # I2C master off: bypass works
        self._write_byte(self._addr, R.INT_PIN_CFG, R.INT_PIN_CFG_I2C_BYPASS_EN)
        self._probe_magnetometer()
        if cfg.use_fifo:
            self._write_byte(
                self._addr,
                R.FIFO_EN,
                R.FIFO_EN_ACCEL | R.FIFO_EN_TEMP | R.FIFO_EN_XG | R.FIFO_EN_YG | R.FIFO_EN_ZG,
            )
            self._reset_fifo()
            self._write_byte(self._addr, R.INT_ENABLE, R.INT_FIFO_OFLOW | R.INT_DATA_RDY)
        else:
            self._write_byte(self._addr, R.INT_ENABLE, R.INT_DATA_RDY)
        self._read_byte(self._addr, R.INT_STATUS)  # clear stale flags
        now = self.clock_ns()
        self._reset_timing()
        self._last_data_ns = now
        self._mag_trigger_ns = None
        self._mag_next_ns = now
        self._fifo_due_ns = 0
        self._expect_seq = None
        self._soft_failures = 0
        self._ready = True
        self._backoff_s = REINIT_BACKOFF_INITIAL_S

    def _probe_magnetometer(self) -> None:
        self.has_magnetometer = False
        if self.config.mag_rate_hz == 0:
            return
        wia = None
        for _ in range(2):  # absence is normal (MPU-6050): not counted as a bus error
            try:
                wia = self.bus.read_byte_data(R.AK8975_ADDR, R.AK_WIA)
                break
            except OSError:
                continue
        if wia != R.AK_WIA_VALUE:
            return
        self._write_byte(R.AK8975_ADDR, R.AK_CNTL, R.AK_CNTL_FUSE_ROM)
        self.sleep(R.AK_MODE_CHANGE_DELAY_S)
        asa = self._read_block(R.AK8975_ADDR, R.AK_ASAX, 3)
        self._write_byte(R.AK8975_ADDR, R.AK_CNTL, R.AK_CNTL_POWER_DOWN)
        self.sleep(R.AK_MODE_CHANGE_DELAY_S)
        self.asa = (asa[0], asa[1], asa[2])
        self.has_magnetometer = True

    def _reset_fifo(self) -> None:
        self._write_byte(self._addr, R.USER_CTRL, R.USER_CTRL_FIFO_RESET)
        self.sleep(R.FIFO_RESET_DELAY_S)
        self._write_byte(self._addr, R.USER_CTRL, R.USER_CTRL_FIFO_EN)
        self._resync_pending = True

    def _fail(self, now_ns: int) -> None:
        """Mark the chip for re-initialisation after the current backoff."""
        self._ready = False
        self._reinit_due_ns = now_ns + round(self._backoff_s * NS_PER_S)
        self._backoff_s = min(2.0 * self._backoff_s, REINIT_BACKOFF_MAX_S)

    # -- timing -------------------------------------------------------------------------
    def _reset_timing(self) -> None:
        self._t_next_ns: float | None = None
        self._period_est_ns = self._period_nom_ns
        self._samples_since_fix = 0
        self._since_resync = 0
        self._baseline: tuple[float, int] | None = None  # (phase ns, seq): aligned reads
        self._baseline_after = max(100, round(BASELINE_AFTER_S * NS_PER_S / self._period_nom_ns))
        self._resync_pending = True

    def _stamp_batch(self, n: int, t1: int, t2: int) -> tuple[float, bool]:
        """Time of the first of ``n`` samples just counted between host times t1..t2."""
        p = self._period_est_ns
        resync = self._resync_pending or self._t_next_ns is None
        if not resync:
            pred_last = self._t_next_ns + (n - 1) * p
            lo, hi = t1 - p, float(t2)
            shift = 0.0
            if pred_last > hi:
                shift = hi - pred_last
            elif pred_last <= lo:
                shift = lo - pred_last + 1.0
            if abs(shift) > max(RESYNC_MIN_NS, 3 * p):
                resync = True
            elif shift and self._batch_n:
                self._t_next_ns += shift
                self._aligned_period_from_baseline(self._seq + 1)
                self._samples_since_fix = -n
            elif shift:
                k = max(1, self._samples_since_fix + n)
                trim = self._period_est_ns + PERIOD_TRIM_GAIN * shift / k
                self._period_est_ns = self._clamp_period(trim)
                self._t_next_ns += shift
                self._samples_since_fix = -n
        if resync:
            self._period_est_ns = self._period_nom_ns if self._t_next_ns is None else self._period_est_ns
            self._t_next_ns = float(t2) - (n - 1) * self._period_est_ns
            self._samples_since_fix = -n
            self._resync_pending = False
            self._baseline = None
            self._since_resync = -n
            self.stats.resyncs += 1
        self._samples_since_fix += n
        self._since_resync += n
        if self._batch_n and self._baseline is None and self._since_resync >= self._baseline_after:
            # the probes have brought the phase in by now: the period is measured from here
            self._baseline = (self._t_next_ns + n * p, self._seq + 1 + n)
        return self._t_next_ns, resync

    def _clamp_period(self, period_ns: float) -> float:
        nom = self._period_nom_ns
        return min(nom * (1 + PERIOD_TRIM_MAX), max(nom * (1 - PERIOD_TRIM_MAX), period_ns))

    def _aligned_period_from_baseline(self, next_seq: int) -> None:
        """Aligned reads: the phase is corrected often and by little (probes, early reads),
        so a correction says nothing about the period over the last few samples. The
        period is instead the slope from a baseline phase taken once the phase had
        settled (``BASELINE_AFTER_S`` after a re-anchor) to the corrected phase now."""
        if self._baseline is None:
            return
        t0, seq0 = self._baseline
        k = next_seq - seq0
        if k >= self._baseline_after:
            self._period_est_ns = self._clamp_period((self._t_next_ns - t0) / k)

    # -- polling ------------------------------------------------------------------------
    def poll(self) -> list[ImuOrMag]:
        """Read whatever is new (never blocks for long, never raises bus errors)."""
        out: list[ImuOrMag] = []
        now = self.clock_ns()
        if not self._ready:
            if now < self._reinit_due_ns:
                return out
            try:
                self._init_chip()
            except DriverError:
                self._fail(self.clock_ns())
                return out
            if self._ever_opened:
                self.stats.reinits += 1
            self._ever_opened = True
        try:
            if self.config.use_fifo:
                if not self._batch_n or now >= self._fifo_due_ns:
                    self._poll_fifo(out)
                    if self._carry:  # the previous read's partial group comes first
                        out[:0] = self._carry
                        self._carry = []
                    if (self._batch_n > 1 and self._expect_seq is not None
                            and self._seq < self._expect_seq and out):
                        # A read before its group's last sample latched (a probe, or an
                        # early read): its samples wait for the read that completes the
                        # group, so the newest sample a consumer sees is always a group's
                        # last, read just after it latched (a message sent on it would
                        # otherwise go out a sample period old).
                        self._carry = out[:]
                        out.clear()
                    if self._batch_n:
                        self._schedule_fifo_read(self.clock_ns())
            else:
                self._poll_registers(out)
            self._poll_mag(out)
        except BusError:
            # A glitch (EMI, a marginal pull-up) first: poll again soon with the chip's
            # state and FIFO kept; only SOFT_FAILURES_MAX failed polls in a row re-initialise.
            self._soft_failures += 1
            now = self.clock_ns()
            if self._soft_failures > SOFT_FAILURES_MAX:
                self._fail(now)
            else:
                self.stats.soft_failures += 1
                self._fifo_due_ns = now + SOFT_RETRY_WAIT_NS
            return out
        self._soft_failures = 0
        if self.clock_ns() - self._last_data_ns > self._no_data_timeout_ns:
            self._fail(self.clock_ns())  # no samples from the chip: it may have reset
        return out

    def _poll_fifo(self, out: list[ImuOrMag]) -> None:
        status = self._read_byte(self._addr, R.INT_STATUS)
        t1 = self.clock_ns()  # the count is latched inside (t1, t2]: keep that window tight
        count_raw = self._read_block(self._addr, R.FIFO_COUNTH, 2)
        t2 = self.clock_ns()
        count = (count_raw[0] << 8) | count_raw[1]
        if status & R.INT_FIFO_OFLOW or count > R.FIFO_SIZE_BYTES - FIFO_SAMPLE_BYTES:
            self.stats.fifo_overflows += 1
            self._reset_fifo()
            self._last_data_ns = t2
            return
        n = count // FIFO_SAMPLE_BYTES
        if n == 0:
            # The next sample had not latched by t1: a prediction before t1 is early.
            nxt = self._t_next_ns
            if nxt is not None and not self._resync_pending and nxt <= t1:
                shift = t1 - nxt + 1.0
                if shift > max(RESYNC_MIN_NS, 3 * self._period_est_ns):
                    self._resync_pending = True
                else:
                    self._t_next_ns = nxt + shift
                    if self._batch_n:
                        self._aligned_period_from_baseline(self._seq + 1)
            return
        t_first, resync = self._stamp_batch(n, t1, t2)
        self._last_data_ns = t2
        done = 0
        while done < n:
            m = min(FIFO_READ_CHUNK_SAMPLES, n - done)
            try:
                chunk = self._rdwr_once(self._addr, R.FIFO_R_W, m * FIFO_SAMPLE_BYTES)
            except OSError:
                self.stats.i2c_errors += 1
                self._reset_fifo()  # alignment unknown now; re-anchor on the next read
                return
            words = struct.unpack(f">{7 * m}h", chunk)  # the whole read at once
            p = self._period_est_ns
            for i in range(m):
                k = done + i
                self._emit_words(out, words[7 * i:7 * i + 7], t_first + k * p, resync and k == 0)
            done += m
        self._t_next_ns = t_first + n * self._period_est_ns

    def _schedule_fifo_read(self, now_ns: int) -> None:
        """Next aligned read: just after the next sample with ``seq % N == N - 1``."""
        n = self._batch_n
        if self._expect_seq is not None and not self._probing:
            if self._seq < self._expect_seq and not self._resync_pending:
                self.stats.early_reads += 1
                self._margin_ns = min(2.0 * self._margin_ns, self._margin_max_ns)
            else:  # on time: let the margin come back down slowly
                self._margin_ns = max(self._margin_min_ns, 0.95 * self._margin_ns)
        if self._t_next_ns is None or self._resync_pending:
            self._expect_seq = None
            self._fifo_due_ns = now_ns + round(n * self._period_nom_ns)
            return
        nxt = self._seq + 1
        k = (n - 1 - nxt) % n
        was_probe = self._probing
        self._reads += 1
        self._probing = not was_probe and self._reads % PROBE_EVERY_READS == 0
        self._expect_seq = nxt + k
        latch = self._t_next_ns + k * self._period_est_ns
        if self._probing:
            leads = self._probe_leads_ns
            due = latch - leads[(self._reads // PROBE_EVERY_READS) % len(leads)]
        else:
            due = latch + self._margin_ns
        self._fifo_due_ns = max(now_ns, round(due))

    def _poll_registers(self, out: list[ImuOrMag]) -> None:
        """Data-ready polling: one coherent 14-byte burst per new sample (may miss some)."""
        t1 = self.clock_ns()
        status = self._read_byte(self._addr, R.INT_STATUS)
        if not status & R.INT_DATA_RDY:
            return
        data = self._read_block(self._addr, R.ACCEL_XOUT_H, R.DATA_BURST_LEN)
        t2 = self.clock_ns()
        self._last_data_ns = t2
        resync = self._resync_pending
        self._resync_pending = False
        if resync:
            self.stats.resyncs += 1
        self._emit_imu(out, data, (t1 + t2) / 2.0, resync)

    def _emit_imu(self, out: list[ImuOrMag], data: bytes, t_ns_f: float, resync: bool) -> None:
        self._emit_words(out, struct.unpack(">7h", data), t_ns_f, resync)

    def _emit_words(self, out: list[ImuOrMag], words, t_ns_f: float, resync: bool) -> None:
        """One sample from its seven big-endian words (accel xyz, temp, gyro xyz)."""
        accel, temp_c, gyro = _words_to_si(words, *self._si_per_lsb)
        a0, a1, a2, _, g0, g1, g2 = words
        flags = ImuFlags.NONE
        lim = _INT16_LIMITS
        if a0 in lim or a1 in lim or a2 in lim:
            flags |= ImuFlags.ACCEL_SATURATED
        if g0 in lim or g1 in lim or g2 in lim:
            flags |= ImuFlags.GYRO_SATURATED
        limit = self._stuck_samples
        if limit:
            prev, counts = self._stuck_words, self._stuck_counts
            stuck = False
            for i, w in enumerate((a0, a1, a2, g0, g1, g2)):
                if w == prev[i]:
                    c = counts[i] = counts[i] + 1
                    if c >= limit:
                        stuck = True
                else:
                    prev[i] = w
                    counts[i] = 1
            if stuck:
                flags |= ImuFlags.STUCK_AXIS
        t_ns = int(round(t_ns_f))
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            t_ns = self._last_t_ns + 1  # never go back in time
        if resync:
            flags |= ImuFlags.TIMESTAMP_RESYNC
            if self._last_t_ns is not None:
                lost = round((t_ns - self._last_t_ns) / self._period_nom_ns) - 1
                self._seq += max(0, lost)
        self._seq += 1
        self._last_t_ns = t_ns
        self.stats.samples += 1
        out.append(ImuSample(t_ns, accel, gyro, temp_c, flags, self._seq))

    def _poll_mag(self, out: list[ImuOrMag]) -> None:
        if not self.has_magnetometer or self.asa is None:
            return
        now = self.clock_ns()
        trigger = self._mag_trigger_ns
        if trigger is not None:  # a measurement is under way: read it once it is done
            if now < trigger + AK_CONVERSION_MAX_NS:
                return
            st1 = self._read_byte(R.AK8975_ADDR, R.AK_ST1)
            if not st1 & R.AK_ST1_DRDY:
                if now > trigger + MAG_DRDY_TIMEOUT_NS:
                    self.stats.mag_timeouts += 1
                    self._mag_trigger_ns = None  # trigger again
                return
            data = self._read_block(R.AK8975_ADDR, R.AK_HXL, 7)  # HXL..HZH + ST2 ends the read
            mag, flags = decode_ak8975(data, self.asa)
            self._mag_trigger_ns = None
            self._mag_next_ns = max(round(trigger + self._mag_period_ns), now)
            self.stats.mag_samples += 1
            out.append(MagSample(trigger + MAG_STAMP_OFFSET_NS, mag, flags))
            now = self.clock_ns()
        if now >= self._mag_next_ns - self._mag_slack_ns:  # the next one, in the same poll
            self._write_byte(R.AK8975_ADDR, R.AK_CNTL, R.AK_CNTL_SINGLE)
            t = self.clock_ns()
            self._mag_trigger_ns = (now + t) // 2

    def next_wait_s(self) -> float:
        """How long the caller may sleep before the next poll is useful."""
        now = self.clock_ns()
        p = self._period_nom_ns
        if not self.config.use_fifo:
            due = now + p / 2
        elif self._batch_n:
            due = self._fifo_due_ns
        else:
            due = now + min(max(4 * p, 2_000_000), POLL_MAX_WAIT_S * NS_PER_S)
        if not self._ready:
            due = max(now, self._reinit_due_ns)
        elif self.has_magnetometer and not self._mag_piggyback:
            if self._mag_trigger_ns is None:
                due = min(due, self._mag_next_ns)
            else:
                due = min(due, self._mag_trigger_ns + AK_CONVERSION_MAX_NS)
        return max(POLL_MIN_WAIT_S, (due - now) / NS_PER_S)

    def run(self, stop_event: threading.Event, emit: Callable, *, batch: bool = False) -> None:
        """Poll and emit until ``stop_event`` is set; survives every bus error.

        ``emit`` gets each sample, or with ``batch=True`` each non-empty poll's list (one
        FIFO read and the magnetometer, in time order per kind). If ``open()`` was not
        called (or failed), the chip is initialised here, with the same backoff as a
        re-initialisation."""
        while not stop_event.is_set():
            got = self.poll()
            if batch:
                if got:
                    emit(got)
            else:
                for sample in got:
                    emit(sample)
            stop_event.wait(self.next_wait_s())
