"""Register-level MPU-9150 (accel + gyro + temperature) and AK8975 (magnetometer) models
on an smbus2-shaped bus, for driving the real driver without hardware.

Sampling follows the injected monotonic clock: on every bus transaction the MPU model
latches one sample per elapsed sample period (computed from the truth trajectory at that
exact instant) into its data registers and, when enabled, its FIFO. Truth time is
``t = (t_ns - t0_ns) / 1e9``. The samples due at one transaction are computed together in
one vectorised pass (the trajectory's ``states`` where it has one); the data registers
hold the newest. When more are due than the FIFO can hold (a stalled host), only the
newest FIFO-full plus one are computed (FIFO off: the newest one), the FIFO overflowing
(INT_FIFO_OFLOW). The random draws (seeded) are one row per computed sample in sample
order, so how the reads split the samples into batches does not change the output.

Sensor physics (chip frame): specific force f_body = R(q)^T (a_ned - g_ned), g_ned =
(0, 0, +g); gyro = body rate; both taken body -> sensor with the mounting matrix transpose.
Error model (paper eq. 1): S = A M u + b + noise, with per-axis scale A, misalignment M,
bias b (constant plus a slow random walk: independent Gaussian steps of variance
RW^2 * dt, one per sample period, skipped samples included) and white noise.

Noise assumption: white noise of spectral density ND (datasheet: accel 400 ug/sqrt(Hz),
gyro 0.005 deg/s/sqrt(Hz)) over the DLPF bandwidth, i.e. per-sample sigma = ND *
sqrt(BW_dlpf), drawn independently per sample. The DLPF's own smoothing and group delay
of the signal are not modelled (the samples carry the truth of their latch instant).

The AK8975 reads the earth field (NED, optionally rotated by a declination) in body axes,
then accel sensor axes, then its own axes (mag x = accel y, mag y = accel x, mag z =
-accel z: the exact inverse of the driver's remap), plus hard- and soft-iron errors and
noise, divided by its fuse-ROM sensitivity so that the driver's ``H*(ASA+128)/256`` gives
the field back.
"""

from __future__ import annotations

import collections
import ctypes
import errno
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from drivers import mpu9150_regs as R
from drivers.frames_vocab import DEFAULT_MOUNTING, mounting_matrix
from drivers.sim.rotations import inverse_rotation_table, quat_rotate
from drivers.sim.trajectory import Trajectory

STANDARD_GRAVITY_M_S2 = 9.80665
DEG_TO_RAD = math.pi / 180.0
UG_TO_M_S2 = 1e-6 * STANDARD_GRAVITY_M_S2
NS_PER_S = 1_000_000_000
I2C_BLOCK_MAX_BYTES = 32  # SMBus block transfers stop at 32 bytes (smbus2 raises ValueError)
INT16_MIN, INT16_MAX = -32768, 32767

ACCEL_NOISE_UG_SQRT_HZ = 400.0  # PS-MPU-9150A 6.2, total RMS noise density
GYRO_NOISE_DPS_SQRT_HZ = 0.005  # PS-MPU-9150A 6.1, rate noise spectral density
MAG_NOISE_UT = 0.5  # AK8975: not specified; ~1-2 LSB rms reported in practice
TEMP_NOISE_C = 0.05
MAG_HARD_IRON_RESIDUAL_UT = 0.5  # per axis, residual after a 3-D ellipsoid installation calibration
MAG_SOFT_IRON_RESIDUAL = 0.005  # matrix entries, ditto
LATCH_LOG_LEN = 8192  # recent sample instants, for tests
VECTORISED_STATES_MIN = 6  # samples per latch from which Trajectory.states (if any) is used

DEFAULT_MAG_FIELD_NED_UT = (22.0, 0.0, 42.0)  # ~Seoul inclination, declination removed
DEFAULT_ASA = (0xB0, 0xB2, 0xA8)  # plausible AK8975 fuse-ROM sensitivity values
AK_INFO_VALUE = 0x00  # "device information for AKM", content unspecified


def _tuple3(v) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def _tuple33(m) -> tuple[tuple[float, ...], ...]:
    a = np.asarray(m, dtype=float).reshape(3, 3)
    return tuple(tuple(float(x) for x in row) for row in a)


_I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class ErrorModel:
    """Sensor errors, ``S = A M u + b + noise`` per sensor (paper eq. 1), in sensor axes."""

    accel_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # diag of A
    accel_misalign: tuple[tuple[float, ...], ...] = _I3  # M
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_noise_ug_sqrt_hz: float = 0.0
    accel_bias_rw_m_s2_sqrt_s: float = 0.0  # bias random walk
    gyro_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gyro_misalign: tuple[tuple[float, ...], ...] = _I3
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_noise_dps_sqrt_hz: float = 0.0
    gyro_bias_rw_rad_s_sqrt_s: float = 0.0
    temp_c: float = 30.0
    temp_noise_c: float = 0.0
    mag_hard_iron_ut: tuple[float, float, float] = (0.0, 0.0, 0.0)  # in AK8975 axes
    mag_soft_iron: tuple[tuple[float, ...], ...] = _I3
    mag_noise_ut: float = 0.0
    clock_ppm: float = 0.0  # chip sample clock error (+ = runs fast)

    @classmethod
    def ideal(cls) -> "ErrorModel":
        """No errors at all: outputs are the truth, quantised."""
        return cls()

    @classmethod
    def default(cls, seed: int = 0) -> "ErrorModel":
        """Plausible MPU-9150 errors drawn from a seeded generator.

        Magnetometer errors are the residuals after an installation hard/soft-iron
        calibration (about 0.5 uT, 0.5 %): a raw install has tens of uT, which no
        at-rest calibration can remove. Set them explicitly to exercise a mag calibration.
        """
        rng = np.random.default_rng(np.random.SeedSequence([seed, 9150]))

        def misalign():
            m = np.eye(3) + rng.normal(0.0, 1e-3, (3, 3)) * (1 - np.eye(3))
            return _tuple33(m)

        soft = np.eye(3) + rng.normal(0.0, MAG_SOFT_IRON_RESIDUAL, (3, 3))
        soft = 0.5 * (soft + soft.T)
        return cls(
            accel_scale=_tuple3(1.0 + rng.uniform(-0.005, 0.005, 3)),
            accel_misalign=misalign(),
            accel_bias_m_s2=_tuple3(rng.uniform(-0.05, 0.05, 3)),
            accel_noise_ug_sqrt_hz=ACCEL_NOISE_UG_SQRT_HZ,
            accel_bias_rw_m_s2_sqrt_s=1e-4,
            gyro_scale=_tuple3(1.0 + rng.uniform(-0.005, 0.005, 3)),
            gyro_misalign=misalign(),
            gyro_bias_rad_s=_tuple3(rng.uniform(-0.5, 0.5, 3) * DEG_TO_RAD),
            gyro_noise_dps_sqrt_hz=GYRO_NOISE_DPS_SQRT_HZ,
            gyro_bias_rw_rad_s_sqrt_s=2e-5,
            temp_c=30.0 + float(rng.uniform(-2.0, 2.0)),
            temp_noise_c=TEMP_NOISE_C,
            mag_hard_iron_ut=_tuple3(rng.uniform(-MAG_HARD_IRON_RESIDUAL_UT, MAG_HARD_IRON_RESIDUAL_UT, 3)),
            mag_soft_iron=_tuple33(soft),
            mag_noise_ut=MAG_NOISE_UT,
            clock_ppm=float(rng.uniform(-300.0, 300.0)),
        )


def resolve_mounting(mounting: str | np.ndarray | Sequence) -> np.ndarray:
    """Sensor -> body rotation matrix from a named mounting or a 3x3 matrix."""
    if isinstance(mounting, str):
        return mounting_matrix(mounting)
    m = np.asarray(mounting, dtype=float)
    if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-9):
        raise ValueError("mounting must be a mounting name or a 3x3 rotation matrix")
    return m


def earth_field_ned_ut(field_ned_ut: Sequence[float], declination_deg: float) -> np.ndarray:
    """Rotate the horizontal part of a (true-north) field by the declination (east +)."""
    f = np.asarray(field_ned_ut, dtype=float).reshape(3)
    d = declination_deg * DEG_TO_RAD
    c, s = math.cos(d), math.sin(d)
    return np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], f[2]])


def _round_clip16(v: np.ndarray) -> np.ndarray:
    """Round half to even (as ``round``; ``v`` in place) and clip to int16, as big-endian
    int16 ('>i2')."""
    r = np.rint(v, out=v)
    np.minimum(r, INT16_MAX, out=r)
    np.maximum(r, INT16_MIN, out=r)
    return r.astype(">i2")


_MOTION_WORDS = [0, 1, 2, 4, 5, 6]  # accel xyz, gyro xyz among the 7 data words


def _fifo_words(fifo_en: int) -> list[int]:
    """Which of the 7 data words a FIFO_EN value puts in the FIFO, in FIFO order (accel,
    temp, gyro x, y, z: the data registers' order)."""
    cols = [0, 1, 2] if fifo_en & R.FIFO_EN_ACCEL else []
    if fifo_en & R.FIFO_EN_TEMP:
        cols.append(3)
    cols += [4 + i for i, bit in enumerate((R.FIFO_EN_XG, R.FIFO_EN_YG, R.FIFO_EN_ZG)) if fifo_en & bit]
    return cols


_FIFO_WORDS = [_fifo_words(en) for en in range(256)]  # per FIFO_EN value


# (48, 3) D with R(q)^T d = p @ D, p = the 48 products q_a q_b d_i flattened in (a, b, i)
# order: the specific force in body axes from d = a_ned - g_ned with one matrix product
# (derived from the simulator's own rotation formula, drivers.sim.rotations).
_QUAT_D_TO_F_BODY = inverse_rotation_table()


class I2cDevice(Protocol):
    def write(self, now_ns: int, data: bytes) -> None: ...
    def read(self, now_ns: int, length: int) -> bytes: ...


# ---------------------------------------------------------------------------------------


class Mpu9150Model:
    """MPU-9150 accel/gyro/temperature die: register file, sample clock, FIFO."""

    def __init__(
        self,
        trajectory: Trajectory,
        t0_ns: int,
        error_model: ErrorModel | None = None,
        mounting: str | np.ndarray = DEFAULT_MOUNTING,
        seed: int = 0,
        gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
    ):
        self.trajectory = trajectory
        self.t0_ns = int(t0_ns)
        self.errors = error_model if error_model is not None else ErrorModel.default(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 6050]))
        m = resolve_mounting(mounting)
        self._body_to_sensor = m.T
        self._g_ned = np.array([0.0, 0.0, gravity_m_s2])
        e = self.errors
        # The 7 data words (register order: accel xyz, temp, gyro xyz) of n samples are
        # rows of one (n, 7) array: lsb_scale * ((q q d) @ W_acc + rate_body @ W_gyr +
        # level + noise). W_acc = D (A M B)^T: R(q)^T d is linear in the products q_a q_b
        # d_j, d = a_ned - g_ned (B: body -> sensor). level = (accel bias b, temp -
        # TEMP_OFFSET_C, gyro bias b), the biases random-walking.
        acc_mat = np.diag(e.accel_scale) @ np.array(e.accel_misalign) @ self._body_to_sensor
        gyr_mat = np.diag(e.gyro_scale) @ np.array(e.gyro_misalign) @ self._body_to_sensor
        self._w_acc = np.zeros((48, 7))
        self._w_acc[:, 0:3] = _QUAT_D_TO_F_BODY @ acc_mat.T
        self._w_gyr = np.zeros((3, 7))
        self._w_gyr[:, 4:7] = gyr_mat.T
        self._level = np.array([*e.accel_bias_m_s2, e.temp_c - R.TEMP_OFFSET_C, *e.gyro_bias_rad_s])
        ra, rg = e.accel_bias_rw_m_s2_sqrt_s, e.gyro_bias_rw_rad_s_sqrt_s
        self._walk_sigma = np.array([ra, ra, ra, 0.0, rg, rg, rg])  # per sqrt(s)
        self._walks = bool(ra or rg)
        self._noise_by_dlpf: dict[int, np.ndarray | None] = {}  # per-word sigma per DLPF_CFG
        self._scale_by_fs: dict[tuple[int, int], np.ndarray] = {}  # per-word LSB per (AFS, FS)
        self.saturate = False
        self.samples_latched = 0
        self.latch_times_ns: collections.deque[int] = collections.deque(maxlen=LATCH_LOG_LEN)
        self._reset_registers()

    # -- register file -----------------------------------------------------------------
    def _reset_registers(self) -> None:
        self.regs = bytearray(128)
        self.regs[R.PWR_MGMT_1] = R.PWR_MGMT_1_RESET_VALUE
        self.regs[R.WHO_AM_I] = R.WHO_AM_I_MPU9150
        self.fifo = bytearray()
        self._pointer = 0
        self._anchor_ns: int | None = None  # time of sample index 0 of the current run
        self._k = 0  # samples latched since the anchor

    @property
    def sleeping(self) -> bool:
        return bool(self.regs[R.PWR_MGMT_1] & (R.PWR_SLEEP | R.PWR_DEVICE_RESET))

    @property
    def bypass_enabled(self) -> bool:
        return bool(self.regs[R.INT_PIN_CFG] & R.INT_PIN_CFG_I2C_BYPASS_EN) and not (
            self.regs[R.USER_CTRL] & R.USER_CTRL_I2C_MST_EN
        )

    @property
    def sample_rate_hz(self) -> float:
        dlpf = self.regs[R.CONFIG] & R.DLPF_CFG_MASK
        base = R.GYRO_OUTPUT_RATE_DLPF_OFF_HZ if dlpf in (0, 7) else R.GYRO_OUTPUT_RATE_DLPF_ON_HZ
        return base / (1 + self.regs[R.SMPLRT_DIV])

    @property
    def sample_period_ns(self) -> float:
        """Chip sample period on the host clock (includes the clock error)."""
        return NS_PER_S / self.sample_rate_hz / (1.0 + self.errors.clock_ppm * 1e-6)

    def _fifo_sample_bytes(self) -> int:
        return 2 * len(_FIFO_WORDS[self.regs[R.FIFO_EN]])

    def _fifo_on(self) -> bool:
        return bool(self.regs[R.USER_CTRL] & R.USER_CTRL_FIFO_EN) and self._fifo_sample_bytes() > 0

    # -- sampling ---------------------------------------------------------------------
    def advance(self, now_ns: int) -> None:
        """Latch every sample whose instant has passed (all of them in one vectorised pass)."""
        if self.sleeping:
            self._anchor_ns = None
            return
        if self._anchor_ns is None:
            self._anchor_ns, self._k = now_ns, 0
            return
        period = self.sample_period_ns
        due = int((now_ns - self._anchor_ns) // period)
        n = due - self._k
        if n <= 0:
            return
        per = self._fifo_sample_bytes() if self._fifo_on() else 0
        keep = min(n, R.FIFO_SIZE_BYTES // per + 1) if per else 1
        skipped = n - keep
        if skipped and per:  # the skipped samples would have overflowed the FIFO
            self.fifo.clear()
            self.regs[R.INT_STATUS] |= R.INT_FIFO_OFLOW
        j = np.arange(self._k + skipped + 1, due + 1, dtype=np.int64)
        t_ns = self._anchor_ns + np.rint(j * period).astype(np.int64)
        # The bias walks one period before each latched sample; the skipped samples'
        # walk is folded into the first step (same variance as that many steps).
        self._latch(t_ns, period / NS_PER_S, (skipped + 1) * period / NS_PER_S, per)
        self._k = due
        self.regs[R.INT_STATUS] |= R.INT_DATA_RDY
        # Keep the anchor recent so float error never grows.
        if self._k > 1_000_000:
            self._anchor_ns += round(self._k * period)
            self._k = 0

    def _reanchor(self, now_ns: int) -> None:
        """A rate change starts a new sample sequence at the last latched sample."""
        self.advance(now_ns)
        if self._anchor_ns is not None:
            self._anchor_ns += round(self._k * self.sample_period_ns)
            self._k = 0

    def _kinematics(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Truth (acc_ned (n,3), quat_wxyz (n,4), rate_body (n,3)) at the instants ``t_ns``:
        the trajectory's vectorised ``states`` for a batch of at least
        ``VECTORISED_STATES_MIN`` instants, else ``state`` per instant (the two agree to
        rounding; below that size the vectorised pass's fixed cost is the larger)."""
        t_s = (t_ns - self.t0_ns) / NS_PER_S
        states = getattr(self.trajectory, "states", None)
        if states is not None and len(t_s) >= VECTORISED_STATES_MIN:
            st = states(t_s)
            return st.acc_ned_m_s2, st.quat_wxyz, st.rate_body_rad_s
        sts = [self.trajectory.state(t) for t in t_s.tolist()]
        if len(sts) == 1:  # (cheaper than stacking)
            s = sts[0]
            return (
                np.asarray(s.acc_ned_m_s2, dtype=float).reshape(1, 3),
                np.asarray(s.quat_wxyz, dtype=float).reshape(1, 4),
                np.asarray(s.rate_body_rad_s, dtype=float).reshape(1, 3),
            )
        return (
            np.array([s.acc_ned_m_s2 for s in sts], dtype=float),
            np.array([s.quat_wxyz for s in sts], dtype=float),
            np.array([s.rate_body_rad_s for s in sts], dtype=float),
        )

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        """Current accelerometer bias b (sensor axes), random walk included."""
        return self._level[0:3].copy()

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """Current gyro bias b (sensor axes), random walk included."""
        return self._level[4:7].copy()

    def _noise_sigma(self) -> np.ndarray | None:
        """Per-word white-noise sigma for the current DLPF setting (None: no noise)."""
        dlpf = self.regs[R.CONFIG] & R.DLPF_CFG_MASK
        sigma = self._noise_by_dlpf.get(dlpf, False)
        if sigma is False:
            e = self.errors
            bw_acc, bw_gyr = R.DLPF_BANDWIDTH_HZ[dlpf]
            sa = e.accel_noise_ug_sqrt_hz * UG_TO_M_S2 * math.sqrt(bw_acc)
            sg = e.gyro_noise_dps_sqrt_hz * DEG_TO_RAD * math.sqrt(bw_gyr)
            st = e.temp_noise_c
            sigma = np.array([sa, sa, sa, st, sg, sg, sg]) if (sa or sg or st) else None
            self._noise_by_dlpf[dlpf] = sigma
        return sigma

    def _lsb_scale(self) -> np.ndarray:
        """Per-word LSB per unit (m/s^2, deg C, rad/s) for the current full-scale ranges."""
        afs = (self.regs[R.ACCEL_CONFIG] & R.FS_SEL_MASK) >> R.FS_SEL_SHIFT
        gfs = (self.regs[R.GYRO_CONFIG] & R.FS_SEL_MASK) >> R.FS_SEL_SHIFT
        scale = self._scale_by_fs.get((afs, gfs))
        if scale is None:
            a = R.ACCEL_LSB_PER_G_BY_SEL[afs] / STANDARD_GRAVITY_M_S2
            g = R.GYRO_LSB_PER_DPS_BY_SEL[gfs] / DEG_TO_RAD
            scale = self._scale_by_fs[(afs, gfs)] = np.array([a, a, a, R.TEMP_LSB_PER_C, g, g, g])
        return scale

    def _sample_words(
        self, t_ns: np.ndarray, walk_dt_s: float = 0.0, first_walk_dt_s: float | None = None
    ) -> np.ndarray:
        """Raw words (n, 7), big-endian int16, register order (accel xyz, temp, gyro xyz),
        for the sample instants ``t_ns`` (n,), in one vectorised pass. Before each sample
        the biases random-walk for ``walk_dt_s`` (``first_walk_dt_s`` before the first;
        default the same): n independent steps summed cumulatively, exactly n sequential
        steps; the last value is kept. ``walk_dt_s = 0``: they stand still.
        Random draws: one (n, 14) standard-normal array per call (walk steps, noise)."""
        n = len(t_ns)
        z = self._rng.standard_normal((n, 14))  # per word: bias-walk step, white noise
        level = self._level
        if walk_dt_s and self._walks:
            steps = z[:, 0:7] * (self._walk_sigma * math.sqrt(walk_dt_s))
            if first_walk_dt_s is not None and first_walk_dt_s != walk_dt_s:
                steps[0] = z[0, 0:7] * (self._walk_sigma * math.sqrt(first_walk_dt_s))
            steps[0] += level
            level = np.add.accumulate(steps, axis=0)
            self._level = level[-1]
        acc_ned, quat, rate = self._kinematics(t_ns)
        qq = quat[:, :, None] * quat[:, None, :]
        qqd = (qq.reshape(n, 16, 1) * (acc_ned - self._g_ned)[:, None, :]).reshape(n, 48)
        words = qqd @ self._w_acc
        words += rate @ self._w_gyr
        words += level
        sigma = self._noise_sigma()
        if sigma is not None:
            words += z[:, 7:14] * sigma
        words *= self._lsb_scale()
        if self.saturate:
            words[:, _MOTION_WORDS] = INT16_MAX
        return _round_clip16(words)

    def measure(self, t_ns: int) -> tuple[list[int], int, list[int]]:
        """Raw (accel xyz, temp, gyro xyz) for the sample instant ``t_ns`` (fresh noise,
        the current bias; the bias does not walk)."""
        w = self._sample_words(np.array([t_ns], dtype=np.int64))[0].tolist()
        return w[0:3], w[3], w[4:7]

    def _latch(
        self, t_ns: np.ndarray, walk_dt_s: float, first_walk_dt_s: float, fifo_bytes_per_sample: int
    ) -> None:
        """Latch the samples of the instants ``t_ns`` (ascending; bias walk as in
        ``_sample_words``): the data registers get the newest, the FIFO (if on) all of
        them, oldest bytes lost on overflow."""
        words = self._sample_words(t_ns, walk_dt_s, first_walk_dt_s)
        self.regs[R.ACCEL_XOUT_H : R.ACCEL_XOUT_H + R.DATA_BURST_LEN] = words[-1].tobytes()
        self.samples_latched += len(t_ns)
        self.latch_times_ns.extend(t_ns.tolist())
        if fifo_bytes_per_sample:
            cols = _FIFO_WORDS[self.regs[R.FIFO_EN]]
            self.fifo += (words if len(cols) == 7 else words[:, cols]).tobytes()
            overflow = len(self.fifo) - R.FIFO_SIZE_BYTES
            if overflow > 0:  # oldest bytes are lost; the stream may be misaligned now
                del self.fifo[:overflow]
                self.regs[R.INT_STATUS] |= R.INT_FIFO_OFLOW

    # -- bus side ---------------------------------------------------------------------
    def write(self, now_ns: int, data: bytes) -> None:
        self.advance(now_ns)
        if not data:
            return
        self._pointer = data[0] & 0x7F
        for value in data[1:]:
            self._write_reg(now_ns, self._pointer, value)
            if self._pointer != R.FIFO_R_W:
                self._pointer = (self._pointer + 1) & 0x7F

    def _write_reg(self, now_ns: int, reg: int, value: int) -> None:
        value &= 0xFF
        if reg == R.PWR_MGMT_1:
            if value & R.PWR_DEVICE_RESET:
                self._reset_registers()
                return
            was_sleeping = self.sleeping
            self.regs[reg] = value
            if was_sleeping and not self.sleeping:
                self._anchor_ns, self._k = now_ns, 0
            return
        if reg == R.USER_CTRL:
            if value & R.USER_CTRL_FIFO_RESET:
                self.fifo.clear()
            self.regs[reg] = value & ~(
                R.USER_CTRL_FIFO_RESET | R.USER_CTRL_I2C_MST_RESET | R.USER_CTRL_SIG_COND_RESET
            )
            return
        if reg in (R.SMPLRT_DIV, R.CONFIG):
            self._reanchor(now_ns)
            self.regs[reg] = value
            return
        if reg == R.FIFO_EN:
            self.regs[reg] = value
            self.fifo.clear()  # keep the stream aligned on a layout change
            return
        if reg in (R.WHO_AM_I, R.INT_STATUS, R.FIFO_COUNTH, R.FIFO_COUNTL) or (
            R.ACCEL_XOUT_H <= reg < R.ACCEL_XOUT_H + R.DATA_BURST_LEN
        ):
            return  # read-only
        if reg == R.FIFO_R_W:
            return  # writing the FIFO from the host is not modelled
        self.regs[reg] = value

    def read(self, now_ns: int, length: int) -> bytes:
        self.advance(now_ns)
        if self._pointer == R.FIFO_R_W:  # the address does not advance: pop the FIFO
            data = bytes(self.fifo[:length])
            del self.fifo[:length]
            return data + b"\xff" * (length - len(data))  # an empty FIFO reads as garbage
        out = bytearray()
        for _ in range(length):
            reg = self._pointer
            if reg == R.FIFO_COUNTH:
                out.append((len(self.fifo) >> 8) & 0xFF)
            elif reg == R.FIFO_COUNTL:
                out.append(len(self.fifo) & 0xFF)
            elif reg == R.INT_STATUS:
                out.append(self.regs[reg])
                self.regs[reg] = 0  # cleared on read
            else:
                out.append(self.regs[reg])
            self._pointer = (self._pointer + 1) & 0x7F
        return bytes(out)


class SimulatedDriverBug(RuntimeError):
    """What the imu_crash fault raises from the simulated bus: no driver catches it."""


class Ak8975Model:
    """AK8975 magnetometer: single-measurement mode, fuse ROM, status registers."""

    def __init__(
        self,
        trajectory: Trajectory,
        t0_ns: int,
        error_model: ErrorModel | None = None,
        mounting: str | np.ndarray = DEFAULT_MOUNTING,
        seed: int = 0,
        field_ned_ut: Sequence[float] = DEFAULT_MAG_FIELD_NED_UT,
        declination_deg: float = 0.0,
        asa: tuple[int, int, int] = DEFAULT_ASA,
        conversion_s: float = R.AK_CONVERSION_TYP_S,
    ):
        self.trajectory = trajectory
        self.t0_ns = int(t0_ns)
        self.errors = error_model if error_model is not None else ErrorModel.default(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 8975]))
        self._body_to_sensor = resolve_mounting(mounting).T
        self.field_ned_ut = earth_field_ned_ut(field_ned_ut, declination_deg)
        self.asa = tuple(int(a) for a in asa)
        self._sens = np.array([(a + R.AK_ASA_OFFSET) / R.AK_ASA_DIVISOR for a in self.asa])
        self._soft_iron = np.array(self.errors.mag_soft_iron)
        self._hard_iron_ut = np.array(self.errors.mag_hard_iron_ut)
        # the mag_hard_iron fault: an offset the installation calibration does not know of
        # (a steel bracket fitted after calibrating), AK8975 axes
        self.fault_hard_iron_ut = np.zeros(3)
        # the mag_structure fault: an earth-fixed disturbance the vehicle passes (steel),
        # a function of the time since the start (s) -> extra field, NED uT (None: none)
        self.fault_earth_field_ned_ut = None
        self.conversion_ns = round(conversion_s * NS_PER_S)
        self.saturate = False
        self.measurements = 0
        self.regs = bytearray(0x13)
        self.regs[R.AK_WIA] = R.AK_WIA_VALUE
        self.regs[R.AK_INFO] = AK_INFO_VALUE
        self._pointer = 0
        self._measure_started_ns: int | None = None

    @staticmethod
    def accel_to_ak_axes(v_accel: np.ndarray) -> np.ndarray:
        """Inverse of the driver's remap (accel x <- mag y, y <- mag x, z <- -mag z)."""
        return np.array([v_accel[1], v_accel[0], -v_accel[2]])

    def field_sensor_ut(self, t_ns: int) -> np.ndarray:
        """True field in accel/gyro sensor axes at ``t_ns`` (no errors)."""
        t_s = (t_ns - self.t0_ns) / NS_PER_S
        st = self.trajectory.state(t_s)
        field = self.field_ned_ut
        if self.fault_earth_field_ned_ut is not None:
            field = field + np.asarray(self.fault_earth_field_ned_ut(t_s), dtype=float)
        m_body = quat_rotate(st.quat_wxyz, field, inverse=True)
        return self._body_to_sensor @ m_body

    def advance(self, now_ns: int) -> None:
        start = self._measure_started_ns
        if start is None or now_ns < start + self.conversion_ns:
            return
        self._measure_started_ns = None
        self.measurements += 1
        e = self.errors
        m = self.accel_to_ak_axes(self.field_sensor_ut(start + self.conversion_ns // 2))
        m = self._soft_iron @ m + self._hard_iron_ut + self.fault_hard_iron_ut
        if e.mag_noise_ut:
            m = m + self._rng.normal(0.0, e.mag_noise_ut, 3)
        st2 = 0
        if self.saturate or float(np.sum(np.abs(m))) > R.AK_HOFL_SUM_UT:
            st2 |= R.AK_ST2_HOFL
        raw = np.clip(np.round(m / (R.AK_UT_PER_LSB * self._sens)), -R.AK_RAW_MAX, R.AK_RAW_MAX)
        if self.saturate:
            raw = np.full(3, float(R.AK_RAW_MAX))
        data = b"".join(int(v).to_bytes(2, "little", signed=True) for v in raw)
        self.regs[R.AK_HXL : R.AK_HXL + 6] = data
        self.regs[R.AK_ST2] = st2
        st1 = R.AK_ST1_DRDY
        if self.regs[R.AK_ST1] & R.AK_ST1_DRDY:
            st1 |= R.AK_ST1_DOR
        self.regs[R.AK_ST1] = st1
        self.regs[R.AK_CNTL] = R.AK_CNTL_POWER_DOWN  # single mode returns to power-down

    def write(self, now_ns: int, data: bytes) -> None:
        self.advance(now_ns)
        if not data:
            return
        self._pointer = data[0]
        for value in data[1:]:
            if self._pointer == R.AK_CNTL:
                self.regs[R.AK_CNTL] = value & 0x0F
                if value & 0x0F == R.AK_CNTL_SINGLE:
                    self._measure_started_ns = now_ns
                elif value & 0x0F == R.AK_CNTL_POWER_DOWN:
                    self._measure_started_ns = None
            elif self._pointer in (R.AK_ASTC, R.AK_I2CDIS):
                self.regs[self._pointer] = value
            self._pointer = (self._pointer + 1) % len(self.regs)

    def read(self, now_ns: int, length: int) -> bytes:
        self.advance(now_ns)
        out = bytearray()
        for _ in range(length):
            reg = self._pointer
            if R.AK_ASAX <= reg <= R.AK_ASAX + 2:
                fuse = self.regs[R.AK_CNTL] == R.AK_CNTL_FUSE_ROM
                out.append(self.asa[reg - R.AK_ASAX] if fuse else 0x00)
            else:
                out.append(self.regs[reg])
                if reg == R.AK_ST2:  # end of a data read
                    self.regs[R.AK_ST1] &= ~(R.AK_ST1_DRDY | R.AK_ST1_DOR) & 0xFF
            self._pointer = (self._pointer + 1) % len(self.regs)
        return bytes(out)


# ---------------------------------------------------------------------------------------


@dataclass
class _Route:
    device: I2cDevice
    gate: Callable[[], bool] | None = None


class SimI2CBus:
    """An smbus2.SMBus stand-in: the methods the real driver calls, on simulated devices.

    Each method call is one bus transaction (``i2c_rdwr`` with several messages too).
    Faults: ``inject_errors`` fails the next transactions, ``set_unresponsive`` fails all
    (EREMOTEIO, as a device that stopped acking), ``force_saturation`` pins the sensors at
    full scale. All methods are thread-safe.
    """

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns):
        self.clock_ns = clock_ns
        self._routes: dict[int, _Route] = {}
        self._lock = threading.RLock()
        self._inject_count = 0
        self._inject_errno = errno.EIO
        self._unresponsive = False
        self._crashing = False
        self._closed = False
        self.transactions = 0
        self.failed_transactions = 0
        self.mpu: Mpu9150Model | None = None
        self.mag: Ak8975Model | None = None

    def attach(self, address: int, device: I2cDevice, gate: Callable[[], bool] | None = None) -> None:
        """Put ``device`` at ``address``; it answers only while ``gate()`` is true."""
        with self._lock:
            self._routes[address] = _Route(device, gate)
            if isinstance(device, Mpu9150Model) and self.mpu is None:
                self.mpu = device
            if isinstance(device, Ak8975Model) and self.mag is None:
                self.mag = device

    # -- faults -------------------------------------------------------------------------
    def inject_errors(self, count: int, err: int = errno.EIO) -> None:
        with self._lock:
            self._inject_count = int(count)
            self._inject_errno = err

    def set_crashing(self, flag: bool) -> None:
        """The imu_crash fault: every transaction raises an exception no driver expects
        (``SimulatedDriverBug``), as a bug would: the daemon's source supervisor is tested."""
        with self._lock:
            self._crashing = bool(flag)

    def set_unresponsive(self, flag: bool) -> None:
        with self._lock:
            self._unresponsive = bool(flag)

    def force_saturation(self, flag: bool) -> None:
        with self._lock:
            for route in self._routes.values():
                if hasattr(route.device, "saturate"):
                    route.device.saturate = bool(flag)

    # -- transactions -------------------------------------------------------------------
    def _begin(self) -> int:
        if self._closed:
            raise OSError(errno.EBADF, os.strerror(errno.EBADF))
        self.transactions += 1
        if self._crashing:
            raise SimulatedDriverBug("simulated driver bug (imu_crash fault)")
        if self._unresponsive:
            self.failed_transactions += 1
            raise OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))
        if self._inject_count > 0:
            self._inject_count -= 1
            self.failed_transactions += 1
            raise OSError(self._inject_errno, os.strerror(self._inject_errno))
        return self.clock_ns()

    def _device(self, address: int) -> I2cDevice:
        route = self._routes.get(address)
        if route is None or (route.gate is not None and not route.gate()):
            self.failed_transactions += 1
            raise OSError(errno.ENXIO, os.strerror(errno.ENXIO))
        return route.device

    def read_byte_data(self, i2c_addr: int, register: int, force=None) -> int:
        with self._lock:
            now = self._begin()
            dev = self._device(i2c_addr)
            dev.write(now, bytes([register]))
            return dev.read(now, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        with self._lock:
            now = self._begin()
            self._device(i2c_addr).write(now, bytes([register, value & 0xFF]))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force=None) -> list[int]:
        if length > I2C_BLOCK_MAX_BYTES:
            raise ValueError(f"Desired block length over {I2C_BLOCK_MAX_BYTES} bytes")
        with self._lock:
            now = self._begin()
            dev = self._device(i2c_addr)
            dev.write(now, bytes([register]))
            return list(dev.read(now, length))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int], force=None) -> None:
        if len(data) > I2C_BLOCK_MAX_BYTES:
            raise ValueError(f"Data length cannot exceed {I2C_BLOCK_MAX_BYTES} bytes")
        with self._lock:
            now = self._begin()
            self._device(i2c_addr).write(now, bytes([register, *[d & 0xFF for d in data]]))

    def i2c_rdwr(self, *i2c_msgs) -> None:
        """Combined transfer of smbus2 ``i2c_msg`` objects; read buffers are filled in place."""
        with self._lock:
            now = self._begin()
            for msg in i2c_msgs:
                dev = self._device(msg.addr)
                if msg.flags & 0x0001:  # I2C_M_RD
                    data = dev.read(now, msg.len)
                    ctypes.memmove(msg.buf, data, msg.len)
                else:
                    dev.write(now, bytes(msg))

    def close(self) -> None:
        with self._lock:
            self._closed = True

    def __enter__(self) -> "SimI2CBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def build_mpu9150_bus(
    trajectory: Trajectory,
    clock_ns: Callable[[], int] = time.monotonic_ns,
    t0_ns: int | None = None,
    error_model: ErrorModel | None = None,
    mounting: str | np.ndarray = DEFAULT_MOUNTING,
    seed: int = 0,
    mag_field_ned_ut: Sequence[float] = DEFAULT_MAG_FIELD_NED_UT,
    declination_deg: float = 0.0,
    asa: tuple[int, int, int] = DEFAULT_ASA,
    address: int = R.MPU9150_ADDR,
    with_magnetometer: bool = True,
) -> SimI2CBus:
    """A bus with an MPU-9150 at ``address`` and (unless disabled, like an MPU-6050) its
    AK8975 at 0x0C behind the bypass switch. ``bus.mpu`` / ``bus.mag`` are the models."""
    t0 = clock_ns() if t0_ns is None else int(t0_ns)
    errors = error_model if error_model is not None else ErrorModel.default(seed)
    bus = SimI2CBus(clock_ns)
    mpu = Mpu9150Model(trajectory, t0, errors, mounting, seed)
    bus.attach(address, mpu)
    if with_magnetometer:
        mag = Ak8975Model(trajectory, t0, errors, mounting, seed, mag_field_ned_ut, declination_deg, asa)
        bus.attach(R.AK8975_ADDR, mag, gate=lambda: mpu.bypass_enabled)
    return bus
