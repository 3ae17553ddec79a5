"""Rest calibration (paper eq 1-5) and magnetometer iron correction (eq 6).

Sensor model (eq 1): ``S = A M u + b``. At rest and level the paper estimates the offset
of every axis with its "zero control" loop (eq 2-5) and subtracts it for the rest of the
run. Here:

- ``zero_control`` is eq 2-5 as the authors meant them (the printed loop condition and the
  second branch are misprints, see docs/deviations.md): step each axis average by epsilon
  towards its target while ``|ave - target| > Omega`` and count the steps; the correction
  is ``eps * C_a - eps * C_b``.
- ``mean_offset`` is the direct estimate the loop approximates (target - mean).
- The accelerometer's target is NOT zero on every axis: in body FRD, at rest and level, the
  specific force is (0, 0, -g), so the z axis converges to -g and gravity is not
  "calibrated away" (the paper's Fig. 4 shows all axes at 0, which would remove gravity).

Sign convention of the results: a *bias* is what the sensor adds (``bias = mean - target``);
corrected samples are ``raw - bias``. The paper's correction (eq 5) is ``-bias``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class ZeroControlResult:
    """Outcome of the eq 3-5 loop, per axis."""

    correction: tuple[float, ...]  # eq 5: eps*C_a - eps*C_b, to ADD to later samples
    count_a: tuple[int, ...]  # C_a: steps where ave was below target (added eps)
    count_b: tuple[int, ...]  # C_b: steps where ave was above target (subtracted eps)
    residual: tuple[float, ...]  # ave + correction - target at the end, |.| <= Omega


def zero_control(
    average: np.ndarray | tuple[float, ...],
    epsilon: float | np.ndarray,
    omega: float | np.ndarray,
    target: np.ndarray | tuple[float, ...] | None = None,
    *,
    max_steps: int = 10_000_000,
) -> ZeroControlResult:
    """The paper's zero-control loop (eq 3-5), run on the window averages of eq 2.

    For each axis: ``while |ave - target| > Omega``: if ``ave < target`` add ``eps`` to the
    samples (so to the average) and ``C_a += 1``; if ``ave > target`` subtract ``eps`` and
    ``C_b += 1``. The correction applied to every later sample is ``eps*C_a - eps*C_b``
    (eq 5). ``target`` defaults to zero (gyro); pass (0, 0, -g) for the accelerometer.

    ``epsilon`` must be in (0, 2*Omega]: a larger step can jump over the tolerance band
    and oscillate for ever (the printed paper has no such bound). ``max_steps`` guards the
    loop anyway (``ValueError`` if exceeded; steps needed ~ |offset| / epsilon).
    """
    ave = np.asarray(average, dtype=float).ravel()
    n = ave.size
    eps = np.broadcast_to(np.asarray(epsilon, dtype=float), (n,))
    om = np.broadcast_to(np.asarray(omega, dtype=float), (n,))
    tgt = np.zeros(n) if target is None else np.asarray(target, dtype=float).ravel()
    if tgt.size != n:
        raise ValueError("target must have one value per axis")
    if not np.all(np.isfinite(ave)):
        raise ValueError("averages must be finite")
    if np.any(om <= 0) or np.any(eps <= 0) or np.any(eps > 2.0 * om):
        raise ValueError("need Omega > 0 and 0 < epsilon <= 2 * Omega on every axis")
    corr, ca, cb, res = [], [], [], []
    for i in range(n):
        a, e, o, t = float(ave[i]), float(eps[i]), float(om[i]), float(tgt[i])
        c_a = c_b = 0
        # eq 3 (as meant): while the average is outside the tolerance band around target.
        while abs(a - t) > o:
            if c_a + c_b >= max_steps:
                raise ValueError(f"zero control did not converge in {max_steps} steps (axis {i})")
            if a < t:  # eq 4, first branch: S + eps, C_a += 1
                c_a += 1
            else:  # eq 4, second branch (printed "ave < 0" again; meant "ave > 0")
                c_b += 1
            # Recompute from the counts rather than accumulating eps: no round-off drift.
            a = float(ave[i]) + e * c_a - e * c_b
        corr.append(e * c_a - e * c_b)  # eq 5
        ca.append(c_a)
        cb.append(c_b)
        res.append(a - t)
    return ZeroControlResult(tuple(corr), tuple(ca), tuple(cb), tuple(res))


def mean_offset(
    samples: np.ndarray, target: np.ndarray | tuple[float, ...] | None = None
) -> np.ndarray:
    """Direct estimate the zero-control loop approximates: ``target - mean`` per axis (eq 2),
    i.e. the correction to ADD to later samples. ``samples`` is (w, axes)."""
    s = np.asarray(samples, dtype=float)
    ave = s.mean(axis=0)
    tgt = np.zeros_like(ave) if target is None else np.asarray(target, dtype=float)
    return tgt - ave


# ---------------------------------------------------------------- rest calibrator
@dataclass(frozen=True, slots=True)
class CalibrationSettings:
    """How ``RestCalibrator`` turns a rest window into biases.

    Units: seconds, rad/s (gyro), m/s^2 (accelerometer).
    """

    duration_s: float = 3.0  # rest window length, from the first sample's timestamp
    method: str = "zero_control"  # "zero_control" (paper eq 2-5) or "mean" (direct)
    gyro_epsilon_rad_s: float = 1e-4  # eq 4 step for the gyro
    gyro_omega_rad_s: float = 1e-4  # eq 3 tolerance for the gyro
    accel_epsilon_m_s2: float = 1e-3  # eq 4 step for the accelerometer
    accel_omega_m_s2: float = 1e-3  # eq 3 tolerance for the accelerometer

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError("duration_s must be > 0")
        if self.method not in ("zero_control", "mean"):
            raise ValueError("method must be 'zero_control' or 'mean'")
        for eps, om, name in (
            (self.gyro_epsilon_rad_s, self.gyro_omega_rad_s, "gyro"),
            (self.accel_epsilon_m_s2, self.accel_omega_m_s2, "accel"),
        ):
            if not (om > 0 and 0 < eps <= 2 * om):
                raise ValueError(f"{name}: need omega > 0 and 0 < epsilon <= 2 * omega")


@dataclass(frozen=True, slots=True)
class ImuCalibration:
    """Biases from a rest window; corrected = raw - bias. The std of every axis over the
    window tells whether the vehicle really was at rest (noise only) or moved."""

    gyro_bias_rad_s: tuple[float, float, float]
    accel_bias_m_s2: tuple[float, float, float]  # z: mean_z - (-g), gravity kept on z
    sample_count: int
    gyro_std_rad_s: tuple[float, float, float]
    accel_std_m_s2: tuple[float, float, float]
    duration_s: float
    gravity_m_s2: float  # the |g| the accelerometer z axis was calibrated to
    method: str


class RestCalibrator:
    """Accumulates body-frame IMU samples at rest, level, for ``duration_s``.

    Running sums (Welford) only: no sample is stored. The paper's assumption is a level
    vehicle: a tilt at rest is indistinguishable from an x/y accelerometer bias and is
    calibrated away (attitude then starts level).
    """

    def __init__(self, settings: CalibrationSettings | None = None) -> None:
        self.settings = settings or CalibrationSettings()
        self.reset()

    def reset(self) -> None:
        self._n = 0
        self._t0_ns: int | None = None
        self._t_last_ns: int | None = None
        self._mean = np.zeros(6)
        self._m2 = np.zeros(6)

    @property
    def sample_count(self) -> int:
        return self._n

    @property
    def elapsed_s(self) -> float:
        if self._t0_ns is None or self._t_last_ns is None:
            return 0.0
        return (self._t_last_ns - self._t0_ns) * 1e-9

    @property
    def done(self) -> bool:
        return self.elapsed_s >= self.settings.duration_s

    @property
    def mean_accel_m_s2(self) -> np.ndarray:
        return self._mean[:3].copy()

    def add(self, t_mono_ns: int, accel_body_m_s2: np.ndarray, gyro_body_rad_s: np.ndarray) -> bool:
        """Add one sample; returns False (and ignores it) if non-finite or out of order."""
        x = np.concatenate((np.asarray(accel_body_m_s2, float), np.asarray(gyro_body_rad_s, float)))
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            return False
        if self._t_last_ns is not None and t_mono_ns <= self._t_last_ns:
            return False
        if self._t0_ns is None:
            self._t0_ns = t_mono_ns
        self._t_last_ns = t_mono_ns
        self._n += 1
        d = x - self._mean
        self._mean += d / self._n
        self._m2 += d * (x - self._mean)
        return True

    def result(self, gravity_m_s2: float | None = None) -> ImuCalibration:
        """Biases from the samples so far. ``gravity_m_s2``: the magnitude the z axis should
        read at rest (e.g. ``normal_gravity_m_s2`` at the site); ``None`` keeps the
        measured magnitude of the mean specific force (then only x/y offsets and the part
        of z that is not gravity are removed)."""
        if self._n < 2:
            raise ValueError("need at least two samples")
        mean_a, mean_g = self._mean[:3], self._mean[3:]
        g = float(np.linalg.norm(mean_a)) if gravity_m_s2 is None else float(gravity_m_s2)
        if not (math.isfinite(g) and g > 0):
            raise ValueError("gravity_m_s2 must be positive")
        target_a = np.array([0.0, 0.0, -g])  # FRD at rest, level: specific force is "up"
        s = self.settings
        if s.method == "zero_control":
            ga = zero_control(mean_g, s.gyro_epsilon_rad_s, s.gyro_omega_rad_s)
            aa = zero_control(mean_a, s.accel_epsilon_m_s2, s.accel_omega_m_s2, target_a)
            gyro_bias = -np.asarray(ga.correction)
            accel_bias = -np.asarray(aa.correction)
        else:
            gyro_bias = mean_g.copy()
            accel_bias = mean_a - target_a
        std = np.sqrt(self._m2 / (self._n - 1))
        return ImuCalibration(
            gyro_bias_rad_s=tuple(float(v) for v in gyro_bias),
            accel_bias_m_s2=tuple(float(v) for v in accel_bias),
            sample_count=self._n,
            gyro_std_rad_s=tuple(float(v) for v in std[3:]),
            accel_std_m_s2=tuple(float(v) for v in std[:3]),
            duration_s=self.elapsed_s,
            gravity_m_s2=g,
            method=s.method,
        )


# ---------------------------------------------------------------- eq 6: magnetometer
@dataclass(frozen=True, slots=True)
class MagIronCalibration:
    """Eq 6 per-axis soft-iron scales (dimensionless) and hard-iron offsets (uT), x/y only
    as in the paper; z passes through unchanged."""

    soft_iron_x: float = 1.0
    soft_iron_y: float = 1.0
    hard_iron_x_ut: float = 0.0
    hard_iron_y_ut: float = 0.0

    def __post_init__(self) -> None:
        vals = (self.soft_iron_x, self.soft_iron_y, self.hard_iron_x_ut, self.hard_iron_y_ut)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("iron calibration values must be finite")
        if self.soft_iron_x <= 0 or self.soft_iron_y <= 0:
            raise ValueError("soft-iron scales must be > 0")


def correct_mag_iron(
    mag_body_ut: np.ndarray, cal: MagIronCalibration = MagIronCalibration()
) -> np.ndarray:
    """Eq 6: ``Xh = Xsi * Xmag + XHI``, ``Yh = Ysi * Ymag + YHI`` (z unchanged). Note the
    printed order: the hard-iron term is added AFTER the soft-iron scale."""
    m = np.asarray(mag_body_ut, dtype=float)
    return np.array(
        [
            cal.soft_iron_x * m[0] + cal.hard_iron_x_ut,
            cal.soft_iron_y * m[1] + cal.hard_iron_y_ut,
            m[2],
        ]
    )
