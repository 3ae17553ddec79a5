"""EKF-GSF yaw estimator: yaw from IMU + GPS horizontal velocity, no magnetometer.

After PX4 EKF2's ``EKFGSF_yaw`` (``src/modules/ekf2/EKF/yaw_estimator/EKFGSF_yaw.cpp``,
also ``EKFGSF_yaw`` in ArduPilot EKF3), described by P. Riseborough ("EKF-GSF yaw
estimator", PX4 docs / ekf2 "yaw emergency estimator"):

- A bank of ``n_models`` (PX4: ``N_MODELS_EKFGSF = 5``) models. Each model is a small AHRS
  (``ahrsPredict``: a complementary filter, the tilt corrected towards the low-passed
  accelerometer with a gain that falls to zero as ``|accel|`` leaves 1 g,
  ``ahrsCalcAccelGain``, and an integral gyro bias) plus a 3-state EKF
  ``[vel_N, vel_E, yaw]`` (``predictEKF``) driven by the body delta velocity rotated into
  NED by that model's AHRS, and fused with the GPS horizontal velocity (``updateEKF``).
- The AHRS tilt is aligned once from the accelerometer (``ahrsAlignTilt``), with yaw 0;
  when velocity fusion starts the EKFs are initialised (``initialiseEKFGSF``) with the
  yaws spread uniformly over 360 deg, ``-pi + (i + 1/2) 2 pi / N``, yaw variance
  ``(pi / N)^2``, and each AHRS gets its model's yaw (``ahrsAlignYaw``).
- Gaussian sum: after each velocity fusion ``w_i <- w_i * N(innov_i; 0, S_i)``
  (``gaussianDensity``, PX4: ``1/(2 pi) sqrt(det S^-1) exp(-innov' S^-1 innov / 2)``),
  floored at ``min_weight`` (1e-5), normalised; if every weight hit the floor the bank
  is re-initialised.
- Output (``getYawData``, ``_gsf_yaw``, ``_gsf_yaw_variance``): the weighted circular mean
  ``atan2(sum w sin psi_i, sum w cos psi_i)`` and the variance
  ``sum w_i (P_i[2,2] + wrap(psi_i - psi)^2)``.

Frames: body FRD, earth NED, yaw = ZYX heading (0 north, positive clockwise seen from
above), wrapped to (-pi, pi]. The AHRS attitude of each model is a body -> NED rotation
matrix ``R`` (PX4 ``_ahrs_ekf_gsf[i].R``).

The code is pure: no clock, no I/O, no globals; the caller gives the IMU increments and
their dt. Floats are float64 (PX4: float32). The 100 Hz path (``predict``) loops over the
models in plain Python floats (about 20 us a step for 5 models); the 5..10 Hz velocity
fusion uses numpy over the bank. Both are the reference of the compiled core
(``core``, ``fusion.navcore``: ``gsf_predict_models``, ``gsf_update``), which runs them
on the same per-model float lists. The covariance prediction is the closed form of
``F P F' + Q`` for PX4's model (what ``YawEstPredictCovariance`` generates), not a copy
of the generated code.

Deviations from PX4 (also listed in docs/robust.md, "EKF-GSF yaw estimator"):

1. **Start of velocity fusion.** PX4 runs the EKF part only while ``in_air`` (land
   detector) and stops/resets it on the ground. There is no land detector here: velocity
   fusion starts with the first GPS velocity whose horizontal speed is at least
   ``gps_vel_min_speed_m_s`` (0.5 m/s; PX4 has no speed gate in EKFGSF_yaw). Once started it
   keeps fusing at any speed (a car stopping at a junction does not reset it); ``reset()``
   is the caller's "landed".
2. **Validity.** PX4's ``getYawData`` returns true once fusion has started; the main EKF
   only uses the estimate when the composite 1-sigma is below ``EKFGSF_yaw_err_max``
   (0.262 rad = 15 deg) (``isYawEmergencyEstimateAvailable``). ``is_valid`` combines both
   and also asks for ``valid_min_fusions`` velocity fusions (not in PX4).
3. **Acceleration compensation.** PX4 removes the centripetal acceleration
   ``omega x (TAS, 0, 0)`` from the accel before the tilt correction only when a true
   airspeed is available (fixed wing; ``EKFGSF_TAS_DEFAULT`` 15 m/s when there is no
   airspeed sensor). Here ``predict`` takes the same optional airspeed. In addition, with
   ``ground_vehicle_accel_compensation=True`` (a non-holonomic vehicle: the velocity is
   along body x) the whole kinematic acceleration ``(du/dt, u r, -u q)`` is removed, ``u``
   the GPS ground speed and ``du/dt`` its low-passed derivative: without it a car's
   along-track and lateral accelerations pull the AHRS tilt (time constant 5 s) by
   several degrees, which leaks gravity into the horizontal delta velocity and biases
   the yaw (up to ~45 deg in the simulated drive of the tests; off by default, PX4).
4. **Velocity outliers.** PX4 clips each innovation at 5 sigma for the state update (kept)
   but a single large outlier collapses every weight and re-initialises the bank. Here a
   velocity sample whose test ratio exceeds ``outlier_test_ratio`` for EVERY model is
   skipped (counted in ``n_outliers``); only ``max_consecutive_outliers`` such samples in a
   row re-initialise the bank from the latest sample (PX4's collapse reset).
5. **AHRS rotation update.** PX4 ``ahrsPredictRotMat`` uses the first-order
   ``R (I + [dtheta x])`` with a row renormalisation; here the exact exponential
   (Rodrigues) is used, which stays orthonormal. The yaw is always ZYX (PX4 switches to a
   312 sequence near +-90 deg pitch; not needed for cars and multicopters).
6. **Accel low-pass.** PX4 starts the accel low-pass (time constant 1/10 of the tilt
   correction's) from zero; here it is seeded with the sample used for the tilt alignment.
7. **Input checks.** Non-finite increments, ``dt <= 0`` or ``dt > max_dt_s``, and
   non-finite velocities or accuracies are ignored and counted in ``n_rejected``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fusion import navcore

from .frames import wrap_pi

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class YawGsfSettings:
    """Tuning of ``YawGsf``; defaults are PX4's (``EKFGSF_yaw.h``) unless noted."""

    n_models: int = 5  # N_MODELS_EKFGSF
    gravity_m_s2: float = 9.80665  # CONSTANTS_ONE_G
    gyro_noise_rad_s: float = 1.0e-1  # _gyro_noise: yaw-rate noise of the covariance prediction
    accel_noise_m_s2: float = 2.0  # _accel_noise: horizontal accel noise of the prediction
    tilt_gain_1_s: float = 0.2  # _tilt_gain: tilt error -> gyro correction
    gyro_bias_gain_1_s: float = 0.04  # _gyro_bias_gain: integral of the gyro correction
    gyro_bias_limit_rad_s: float = 0.05  # gyro_bias_limit in ahrsPredict
    gyro_bias_learn_max_rate_rad_s: float = math.radians(10.0)  # bias learnt below this spin
    # ahrsCalcAccelGain: gain = tilt_gain (1 - min(|dg| / accel_gain_zero_g, 1))^2, |dg| the
    # accel norm's departure from 1 g in g; PX4 "attenuation 2" = zero at 0.5 g (1 g above
    # 1 g with centripetal compensation: accel_gain_zero_g_compensated).
    accel_gain_zero_g: float = 0.5
    accel_gain_zero_g_compensated: float = 1.0
    # ahrsAlignTilt is attempted only with |accel| in [low, high] g (PX4: 0.9 .. 1.1 g).
    align_accel_norm_low_g: float = 0.9
    align_accel_norm_high_g: float = 1.1
    vel_std_min_m_s: float = 0.01  # updateEKF / initialiseEKFGSF: fmaxf(vel_accuracy, 0.01)
    innov_clip_test_ratio: float = 25.0  # updateEKF: innovations clipped at 5 sigma
    min_weight: float = 1e-5  # weight floor in the GSF weighting
    # Deviation 1 (PX4: the in_air flag): velocity fusion starts at this GPS ground speed.
    gps_vel_min_speed_m_s: float = 0.5
    # Deviation 3: remove (du/dt, u r, -u q), u = GPS ground speed along body x (cars).
    ground_vehicle_accel_compensation: bool = False
    gps_accel_lpf_tau_s: float = 1.0  # low-pass of du/dt from successive GPS speeds
    # Deviation 8 (any vehicle): remove the horizontal NED acceleration measured by
    # successive GPS velocities (low-passed, gps_accel_lpf_tau_s), rotated into each
    # model's own body frame, from the AHRS accelerometer before its tilt correction.
    gps_accel_compensation: bool = True
    # Deviation 2: PX4 EKFGSF_yaw_err_max = 0.262 rad (15 deg) 1-sigma, plus a fusion count.
    valid_yaw_std_max_rad: float = 0.262
    valid_min_fusions: int = 10
    # Deviation 4: a sample failing this test ratio for every model is an outlier.
    outlier_test_ratio: float = 100.0
    max_consecutive_outliers: int = 5
    max_dt_s: float = 0.5  # deviation 7: longer IMU gaps are rejected

    def __post_init__(self) -> None:
        if not isinstance(self.n_models, int) or self.n_models < 2:
            raise ValueError("n_models must be an int >= 2")
        for name in ("gravity_m_s2", "gyro_noise_rad_s", "accel_noise_m_s2", "tilt_gain_1_s",
                     "accel_gain_zero_g", "accel_gain_zero_g_compensated", "vel_std_min_m_s",
                     "innov_clip_test_ratio", "min_weight", "valid_yaw_std_max_rad",
                     "outlier_test_ratio", "max_dt_s", "gps_accel_lpf_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("gyro_bias_gain_1_s", "gyro_bias_limit_rad_s",
                     "gyro_bias_learn_max_rate_rad_s", "gps_vel_min_speed_m_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not 0 < self.align_accel_norm_low_g < 1.0 < self.align_accel_norm_high_g:
            raise ValueError("need 0 < align_accel_norm_low_g < 1 < align_accel_norm_high_g")
        if self.min_weight >= 1.0 / self.n_models:
            raise ValueError("min_weight must be < 1 / n_models")
        if not isinstance(self.valid_min_fusions, int) or self.valid_min_fusions < 0:
            raise ValueError("valid_min_fusions must be an int >= 0")
        if not isinstance(self.max_consecutive_outliers, int) or self.max_consecutive_outliers < 1:
            raise ValueError("max_consecutive_outliers must be an int >= 1")


def _finite(values: Sequence[float], n: int) -> np.ndarray | None:
    try:
        a = np.asarray(values, dtype=float).reshape(n)
    except (TypeError, ValueError):
        return None
    return a if bool(np.all(np.isfinite(a))) else None


def _finite3(values: Sequence[float]) -> tuple[float, float, float] | None:
    """Three finite floats, or None (the cheap check of the 100 Hz path)."""
    try:
        x, y, z = values
        x, y, z = float(x), float(y), float(z)
    except (TypeError, ValueError):
        return None
    return (x, y, z) if math.isfinite(x + y + z) else None


class YawGsf:
    """Bank of AHRS + 3-state EKF models combined by a Gaussian sum (PX4 ``EKFGSF_yaw``).

    Feed ``predict`` (or ``predict_rate``) at the IMU / navigator rate and
    ``fuse_velocity`` at the GPS rate; read ``yaw_rad``, ``yaw_var_rad2``, ``is_valid``.
    """

    def __init__(self, settings: YawGsfSettings | None = None, *, core: str = "auto") -> None:
        self.settings = settings if settings is not None else YawGsfSettings()
        # the bank's prediction and velocity fusion in fusion._navcore where built
        # (fusion.navcore); None: this module's Python and numpy code, the reference
        mod = navcore.resolve(core)
        self._k_predict = None if mod is None else mod.gsf_predict_models
        self._k_update = None if mod is None else mod.gsf_update
        self._init_bias = np.zeros(3)
        self.n_rejected = 0  # non-finite / implausible inputs ignored (kept across reset)
        self.reset()

    # ----------------------------------------------------------------- state handling
    def reset(self) -> None:
        """Back to the state before tilt alignment (PX4: a new ``EKFGSF_yaw``). The
        ``n_rejected`` count and the gyro bias given by ``set_gyro_bias`` are kept."""
        n = self.settings.n_models
        # Per-model state as plain float lists (the 100 Hz path is pure Python; the
        # 5..10 Hz fusion converts to numpy): R body -> NED row-major (9), gyro bias (3),
        # X = [vel_N, vel_E, yaw], P upper triangle [p00, p01, p02, p11, p12, p22].
        self._R = [[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] for _ in range(n)]
        self._gyro_bias = [[0.0, 0.0, 0.0] for _ in range(n)]
        self._X = [[0.0, 0.0, 0.0] for _ in range(n)]
        self._P = [[0.0] * 6 for _ in range(n)]
        self._cache: tuple[float, float] | None = None
        self._innov = np.zeros((n, 2))
        self._w = np.full(n, 1.0 / n)
        self._ahrs_accel = [0.0, 0.0, 0.0]
        self._tilt_aligned = False
        self._fuse_started = False
        self._n_fused = 0
        self.n_outliers = 0
        self._outlier_run = 0
        self.n_resets = 0  # bank re-initialisations after the start (weight collapse / outliers)
        self._gps_speed = math.nan  # last GPS ground speed (m/s)
        self._gps_speed_dot = 0.0  # its low-passed derivative (m/s^2)
        self._gps_dt = 0.0  # IMU time since the last GPS velocity (s)
        self._gps_v_ne: tuple[float, float] | None = None  # last GPS velocity (deviation 8)
        self._gps_dt_v = 0.0  # IMU time since it
        self._acc_ne = (0.0, 0.0)  # low-passed NED acceleration from GPS velocity, m/s^2

    def set_gyro_bias(self, gyro_bias_rad_s: Sequence[float]) -> None:
        """Gyro bias from the main filter, copied into every AHRS when velocity fusion
        starts (PX4 ``update(..., imu_gyro_bias)`` / ``_gyro_bias``)."""
        b = _finite(gyro_bias_rad_s, 3)
        if b is None:
            self.n_rejected += 1
            return
        lim = self.settings.gyro_bias_limit_rad_s
        self._init_bias = np.clip(b, -lim, lim)

    def align_tilt(self, accel_m_s2: Sequence[float]) -> bool:
        """PX4 ``ahrsAlignTilt``: every AHRS levelled from one accelerometer sample
        (assumed to be gravity only), yaw 0. Unconditional (no 1 g window); False if the
        sample is non-finite or zero. ``predict`` calls it itself on the first sample
        within [``align_accel_norm_low_g``, ``align_accel_norm_high_g``]."""
        a = _finite(accel_m_s2, 3)
        norm = float(np.linalg.norm(a)) if a is not None else 0.0
        if a is None or norm <= 0.0:
            self.n_rejected += 1
            return False
        down_bf = -a / norm
        north_bf = np.array([1.0, 0.0, 0.0]) - down_bf * down_bf[0]
        nn = float(np.linalg.norm(north_bf))
        if nn < 1e-6:  # body x along gravity: use body y (not in PX4, which would fail here)
            north_bf = np.array([0.0, 1.0, 0.0]) - down_bf * down_bf[1]
            nn = float(np.linalg.norm(north_bf))
        north_bf /= nn
        east_bf = np.cross(down_bf, north_bf)
        R = np.vstack((north_bf, east_bf, down_bf))  # rows: earth axes in body
        self._R = [R.reshape(9).tolist() for _ in range(self.settings.n_models)]
        self._ahrs_accel = a.tolist()
        self._tilt_aligned = True
        return True

    # ----------------------------------------------------------------- prediction
    def predict_rate(self, gyro_rad_s: Sequence[float], accel_m_s2: Sequence[float],
                     dt_s: float, true_airspeed_m_s: float | None = None) -> None:
        """``predict`` from rates: the increments are ``gyro dt`` and ``accel dt``."""
        g = _finite(gyro_rad_s, 3)
        a = _finite(accel_m_s2, 3)
        if g is None or a is None or not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s)):
            self.n_rejected += 1
            return
        self.predict(dt_s, tuple(g * dt_s), tuple(a * dt_s), true_airspeed_m_s)

    def predict(self, dt_s: float, del_ang_body_rad: Sequence[float],
                del_vel_body_m_s: Sequence[float],
                true_airspeed_m_s: float | None = None) -> None:
        """One IMU step (PX4 ``EKFGSF_yaw::update`` without the velocity part):
        accel low-pass, tilt alignment until done, then ``ahrsPredict`` and, once velocity
        fusion has started, ``predictEKF`` for every model. Increments are body FRD over
        ``dt_s``; ``true_airspeed_m_s`` enables the centripetal correction (PX4)."""
        s = self.settings
        dang = _finite3(del_ang_body_rad)
        dvel = _finite3(del_vel_body_m_s)
        if (dang is None or dvel is None or not isinstance(dt_s, (int, float))
                or not math.isfinite(dt_s) or not 0.0 < dt_s <= s.max_dt_s):
            self.n_rejected += 1
            return
        dvx, dvy, dvz = dvel
        g0 = s.gravity_m_s2
        if not self._tilt_aligned:
            norm = math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz) / dt_s
            if s.align_accel_norm_low_g * g0 < norm < s.align_accel_norm_high_g * g0:
                self.align_tilt((dvx / dt_s, dvy / dt_s, dvz / dt_s))
            return
        # PX4: LPF with a time constant 1/10 of the AHRS tilt correction's, against vibration.
        k = min(10.0 * dt_s * s.tilt_gain_1_s, 1.0)
        kd = k / dt_s
        a0, a1, a2 = self._ahrs_accel
        a0, a1, a2 = a0 + (dvx * kd - a0 * k), a1 + (dvy * kd - a1 * k), a2 + (dvz * kd - a2 * k)
        self._ahrs_accel = [a0, a1, a2]
        accel_norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)

        self._gps_dt += dt_s
        self._gps_dt_v += dt_s
        tas = math.nan
        along = 0.0
        if true_airspeed_m_s is not None and math.isfinite(true_airspeed_m_s):
            tas = float(true_airspeed_m_s)
        elif s.ground_vehicle_accel_compensation and math.isfinite(self._gps_speed):
            tas = self._gps_speed
            along = self._gps_speed_dot
        compensate = math.isfinite(tas) and tas > 0.0

        # ahrsCalcAccelGain
        zero_g = (s.accel_gain_zero_g_compensated if compensate and accel_norm > g0
                  else s.accel_gain_zero_g)
        dg = abs(accel_norm - g0) / g0
        gain = s.tilt_gain_1_s * (1.0 - min(dg / zero_g, 1.0)) ** 2
        self._predict_models(dt_s, dang, dvel, gain, accel_norm,
                             tas if compensate else 0.0, along if compensate else 0.0)

    def _predict_models(self, dt: float, dang: tuple[float, float, float],
                        dvel: tuple[float, float, float], gain: float, accel_norm: float,
                        tas: float, along: float) -> None:
        """PX4 ``ahrsPredict`` and, once velocity fusion runs, ``predictEKF`` (covariance:
        ``YawEstPredictCovariance``) for every model, in plain floats."""
        s = self.settings
        dax, day, daz = dang
        dvx, dvy, dvz = dvel
        inv_dt = 1.0 / max(dt, 1e-3)
        ax0, ay0, az0 = self._ahrs_accel
        kg = gain / accel_norm if gain > 0.0 and accel_norm > 0.0 else 0.0
        lim = s.gyro_bias_limit_rad_s
        bias_k = s.gyro_bias_gain_1_s * dt
        spin_max2 = s.gyro_bias_learn_max_rate_rad_s ** 2
        run_ekf = self._fuse_started
        dvel_var = (s.accel_noise_m_s2 * dt) ** 2  # dvxVar = dvyVar: rotation-invariant
        daz_var = (s.gyro_noise_rad_s * dt) ** 2
        sin, cos, sqrt = math.sin, math.cos, math.sqrt
        gps_acc = s.gps_accel_compensation and self._gps_v_ne is not None and tas <= 0.0
        an, ae = self._acc_ne
        g0 = s.gravity_m_s2
        kg0 = kg
        if self._k_predict is not None:
            self._k_predict(
                self._R, self._gyro_bias, self._X, self._P, run_ekf, gps_acc,
                (dt, dax, day, daz, dvx, dvy, dvz, inv_dt, ax0, ay0, az0, kg0, lim, bias_k,
                 spin_max2, dvel_var, daz_var, an, ae, tas, g0, s.tilt_gain_1_s,
                 s.accel_gain_zero_g_compensated, along))
            if run_ekf:
                self._cache = None
            return
        for i in range(len(self._R)):
            kg = kg0
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._R[i]
            b0, b1, b2 = self._gyro_bias[i]
            wx, wy, wz = dax * inv_dt - b0, day * inv_dt - b1, daz * inv_dt - b2
            if gps_acc:
                # deviation 8: the GPS-measured acceleration in this model's body frame
                ax = ax0 - (r00 * an + r10 * ae)
                ay = ay0 - (r01 * an + r11 * ae)
                az = az0 - (r02 * an + r12 * ae)
                nc = sqrt(ax * ax + ay * ay + az * az)
                dgc = abs(nc - g0) / g0
                gc = s.tilt_gain_1_s * (1.0 - min(dgc / s.accel_gain_zero_g_compensated, 1.0)) ** 2
                kg = gc / nc if nc > 0.0 else 0.0
            if kg > 0.0:
                if not gps_acc:
                    ax, ay, az = ax0, ay0, az0
                if tas > 0.0:  # centripetal accel, velocity along body x: omega x (tas, 0, 0)
                    ax -= along  # deviation 3: along-track acceleration (0 with PX4's TAS)
                    ay -= tas * wz
                    az += tas * wy
                # tilt correction = (NED down in body, row 2 of R) x accel * gain / |accel|
                cx = (r21 * az - r22 * ay) * kg
                cy = (r22 * ax - r20 * az) * kg
                cz = (r20 * ay - r21 * ax) * kg
                if wx * wx + wy * wy + wz * wz < spin_max2:
                    b0 = min(max(b0 - cx * bias_k, -lim), lim)
                    b1 = min(max(b1 - cy * bias_k, -lim), lim)
                    b2 = min(max(b2 - cz * bias_k, -lim), lim)
                    self._gyro_bias[i] = [b0, b1, b2]
            else:
                cx = cy = cz = 0.0
            x, y, z = dax + (cx - b0) * dt, day + (cy - b1) * dt, daz + (cz - b2) * dt
            th2 = x * x + y * y + z * z  # R <- R exp([phi x]) (Rodrigues; deviation 5)
            if th2 < 1e-6:
                ka, kb = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
            else:
                th = sqrt(th2)
                ka, kb = sin(th) / th, (1.0 - cos(th)) / th2
            bxy, bxz, byz = kb * x * y, kb * x * z, kb * y * z
            xx, yy, zz = x * x, y * y, z * z
            e00, e11, e22 = 1.0 - kb * (yy + zz), 1.0 - kb * (xx + zz), 1.0 - kb * (xx + yy)
            e01, e10 = bxy - ka * z, bxy + ka * z
            e02, e20 = bxz + ka * y, bxz - ka * y
            e12, e21 = byz - ka * x, byz + ka * x
            n00 = r00 * e00 + r01 * e10 + r02 * e20
            n01 = r00 * e01 + r01 * e11 + r02 * e21
            n02 = r00 * e02 + r01 * e12 + r02 * e22
            n10 = r10 * e00 + r11 * e10 + r12 * e20
            n11 = r10 * e01 + r11 * e11 + r12 * e21
            n12 = r10 * e02 + r11 * e12 + r12 * e22
            n20 = r20 * e00 + r21 * e10 + r22 * e20
            n21 = r20 * e01 + r21 * e11 + r22 * e21
            n22 = r20 * e02 + r21 * e12 + r22 * e22
            self._R[i] = [n00, n01, n02, n10, n11, n12, n20, n21, n22]
            if not run_ekf:
                continue
            # predictEKF: yaw state from the AHRS (ZYX), delta velocity rotated to NED
            X = self._X[i]
            dvn = n00 * dvx + n01 * dvy + n02 * dvz
            dve = n10 * dvx + n11 * dvy + n12 * dvz
            X[0] += dvn
            X[1] += dve
            X[2] = math.atan2(n10, n00)
            # P <- F P F' + Q, F = I with F[0,2] = d vN/d psi = -dv_E, F[1,2] = d vE/d psi = dv_N
            p00, p01, p02, p11, p12, p22 = self._P[i]
            fa, fc = -dve, dvn
            self._P[i] = [
                max(p00 + 2.0 * fa * p02 + fa * fa * p22 + dvel_var, 1e-6),
                p01 + fa * p12 + fc * p02 + fa * fc * p22,
                p02 + fa * p22,
                max(p11 + 2.0 * fc * p12 + fc * fc * p22 + dvel_var, 1e-6),
                p12 + fc * p22,
                max(p22 + daz_var, 1e-6),
            ]
        if run_ekf:
            self._cache = None

    def _np_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R (n,3,3), X (n,3), P (n,3,3)) as numpy arrays for the fusion step."""
        n = len(self._R)
        p = np.array(self._P)
        return (np.array(self._R).reshape(n, 3, 3), np.array(self._X),
                p[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(n, 3, 3))

    def _set_np_state(self, R: np.ndarray, X: np.ndarray, P: np.ndarray) -> None:
        n = len(R)
        self._R = R.reshape(n, 9).tolist()
        self._X = X.tolist()
        self._P = P[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].tolist()
        self._cache = None

    # ----------------------------------------------------------------- velocity fusion
    def fuse_velocity(self, vel_ne_m_s: Sequence[float], vel_std_m_s: float) -> None:
        """One GPS horizontal velocity (NED north, east) with its 1-sigma accuracy (PX4
        ``fuseVelocity``): the first sample (at >= ``gps_vel_min_speed_m_s``, after tilt
        alignment) initialises the bank (``initialiseEKFGSF`` + ``ahrsAlignYaw``); later
        ones run ``updateEKF`` for every model and the Gaussian-sum weighting."""
        s = self.settings
        v = _finite(vel_ne_m_s, 2)
        if v is None or not isinstance(vel_std_m_s, (int, float)) or not (
                math.isfinite(vel_std_m_s) and vel_std_m_s >= 0.0):
            self.n_rejected += 1
            return
        if not self._tilt_aligned:
            return
        std = max(float(vel_std_m_s), s.vel_std_min_m_s)
        speed = math.hypot(v[0], v[1])
        self._track_gps_accel(float(v[0]), float(v[1]))
        if not self._fuse_started:
            self._track_gps_speed(speed)
            if speed >= s.gps_vel_min_speed_m_s:
                self._initialise(v, std)
            return
        self._update_ekf(v, std, speed)

    def _track_gps_accel(self, vn: float, ve: float) -> None:
        """Horizontal NED acceleration from successive GPS velocities (deviation 8)."""
        prev, dt = self._gps_v_ne, self._gps_dt_v
        if prev is not None and 0.0 < dt <= 2.0:
            k = min(dt / self.settings.gps_accel_lpf_tau_s, 1.0)
            an, ae = self._acc_ne
            self._acc_ne = (an + k * ((vn - prev[0]) / dt - an), ae + k * ((ve - prev[1]) / dt - ae))
        else:
            self._acc_ne = (0.0, 0.0)
        self._gps_v_ne = (vn, ve)
        self._gps_dt_v = 0.0

    def _track_gps_speed(self, speed: float) -> None:
        """Ground speed and its low-passed derivative for deviation 3."""
        if math.isfinite(self._gps_speed) and 0.0 < self._gps_dt <= 2.0:
            k = min(self._gps_dt / self.settings.gps_accel_lpf_tau_s, 1.0)
            rate = (speed - self._gps_speed) / self._gps_dt
            self._gps_speed_dot += k * (rate - self._gps_speed_dot)
        else:
            self._gps_speed_dot = 0.0
        self._gps_speed = speed
        self._gps_dt = 0.0

    def _initialise(self, v: np.ndarray, std: float) -> None:
        """PX4 ``initialiseEKFGSF`` then ``ahrsAlignYaw`` and the gyro bias copy."""
        n = self.settings.n_models
        inc = _TWO_PI / n
        R = self._np_state()[0]
        X = np.zeros((n, 3))
        X[:, 0] = v[0]
        X[:, 1] = v[1]
        X[:, 2] = -math.pi + 0.5 * inc + inc * np.arange(n)
        P = np.zeros((n, 3, 3))
        P[:, 0, 0] = P[:, 1, 1] = std * std
        P[:, 2, 2] = (0.5 * inc) ** 2
        self._innov = np.zeros((n, 2))
        self._w = np.full(n, 1.0 / n)
        # ahrsAlignYaw: replace each AHRS's ZYX yaw by its model's, keeping the tilt.
        cur = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        self._set_np_state(_rot_z(X[:, 2] - cur) @ R, X, P)
        self._gyro_bias = [self._init_bias.tolist() for _ in range(n)]
        self._fuse_started = True
        self._n_fused = 0
        self._outlier_run = 0

    def _update_ekf(self, v: np.ndarray, std: float, speed: float) -> None:
        """PX4 ``updateEKF`` (``YawEstComputeMeasurementUpdate``) for every model, then the
        GSF weighting of ``EKFGSF_yaw::update`` / ``fuseVelocity``."""
        s = self.settings
        obs_var = std * std
        if self._k_update is not None:
            self._update_ekf_compiled(v, std, speed, obs_var)
            return
        R, X, P = self._np_state()
        innov = X[:, :2] - v  # (n, 2), PX4 sign: state - measurement
        S00 = P[:, 0, 0] + obs_var
        S11 = P[:, 1, 1] + obs_var
        S01 = P[:, 0, 1]
        det = S00 * S11 - S01 * S01
        if not bool(np.all(det > 1e-12)) or not bool(np.all(np.isfinite(det))):
            self._track_gps_speed(speed)
            return  # PX4 "bad_update": no state or weight change
        S_inv = np.empty((len(det), 2, 2))
        S_inv[:, 0, 0] = S11 / det
        S_inv[:, 1, 1] = S00 / det
        S_inv[:, 0, 1] = S_inv[:, 1, 0] = -S01 / det
        test_ratio = np.einsum("ni,nij,nj->n", innov, S_inv, innov)
        if bool(np.all(test_ratio > s.outlier_test_ratio)):  # deviation 4
            self._outlier(v, std, speed)
            return
        self._outlier_run = 0
        self._cache = None
        self._track_gps_speed(speed)
        K = P[:, :, :2] @ S_inv  # (n, 3, 2)
        P = _sym_floor(P - K @ P[:, :2, :])
        scale = np.where(test_ratio > s.innov_clip_test_ratio,
                         np.sqrt(s.innov_clip_test_ratio / np.maximum(test_ratio, 1e-300)), 1.0)
        old_yaw = X[:, 2].copy()
        X = X - (K @ innov[:, :, None])[:, :, 0] * scale[:, None]
        yaw_delta = X[:, 2] - old_yaw
        X[:, 2] = np.remainder(X[:, 2] + math.pi, _TWO_PI) - math.pi
        self._set_np_state(_rot_z(yaw_delta) @ R, X, P)  # the yaw change goes to the AHRS
        self._innov = innov
        self._weigh(test_ratio, det, v, std)

    def _update_ekf_compiled(self, v: np.ndarray, std: float, speed: float, obs_var: float) -> None:
        """``_update_ekf`` with the per-model algebra in ``fusion._navcore.gsf_update`` (the
        reference is the numpy code of ``_update_ekf``); the same branches, the same
        Gaussian-sum weighting (``_weigh``)."""
        s = self.settings
        code, test_ratio, det, innov = self._k_update(
            self._R, self._X, self._P, float(v[0]), float(v[1]), obs_var,
            s.outlier_test_ratio, s.innov_clip_test_ratio)
        if code < 0:
            self._track_gps_speed(speed)
            return  # PX4 "bad_update": no state or weight change
        if code == 0:  # deviation 4
            self._outlier(v, std, speed)
            return
        self._outlier_run = 0
        self._cache = None
        self._track_gps_speed(speed)
        self._innov = np.array(innov)
        self._weigh(np.array(test_ratio), np.array(det), v, std)

    def _outlier(self, v: np.ndarray, std: float, speed: float) -> None:
        """A velocity every model rejects (deviation 4): counted; ``max_consecutive_outliers``
        in a row re-initialise the bank from this sample (PX4's collapse reset)."""
        self.n_outliers += 1
        self._outlier_run += 1
        if self._outlier_run >= self.settings.max_consecutive_outliers:
            self.n_resets += 1
            self._track_gps_speed(speed)
            self._initialise(v, std)

    def _weigh(self, test_ratio: np.ndarray, det: np.ndarray, v: np.ndarray, std: float) -> None:
        """The Gaussian-sum weights after a velocity fusion (``EKFGSF_yaw::update``)."""
        s = self.settings
        # gaussianDensity (with the pre-update innovation and S) x previous weight.
        dens = (1.0 / _TWO_PI) * np.sqrt(1.0 / det) * np.exp(-0.5 * test_ratio)
        w = dens * self._w
        clipped = w < s.min_weight
        w = np.where(clipped, s.min_weight, w)
        self._n_fused += 1
        if bool(np.all(clipped)):
            # every weight collapsed (excessive innovations): PX4 re-initialises
            self.n_resets += 1
            self._initialise(v, std)
            return
        self._w = w / float(np.sum(w))

    # ----------------------------------------------------------------- outputs
    def _composite(self) -> tuple[float, float]:
        """Weighted circular mean and spread (PX4 ``update``: ``_gsf_yaw``,
        ``_gsf_yaw_variance``), cached until the next predict / fusion."""
        if self._cache is None:
            w = self._w.tolist()
            yaw_i = [x[2] for x in self._X]
            yaw = math.atan2(sum(wi * math.sin(y) for wi, y in zip(w, yaw_i)),
                             sum(wi * math.cos(y) for wi, y in zip(w, yaw_i)))
            var = sum(wi * (p[5] + math.remainder(y - yaw, _TWO_PI) ** 2)
                      for wi, y, p in zip(w, yaw_i, self._P))
            self._cache = (wrap_pi(yaw), var)
        return self._cache

    @property
    def is_active(self) -> bool:
        """Velocity fusion has started (PX4 ``isActive`` / ``_ekf_gsf_vel_fuse_started``)."""
        return self._fuse_started

    @property
    def tilt_aligned(self) -> bool:
        return self._tilt_aligned

    @property
    def yaw_rad(self) -> float:
        """Composite yaw (PX4 ``_gsf_yaw``), (-pi, pi]; NaN before velocity fusion starts."""
        return self._composite()[0] if self._fuse_started else math.nan

    @property
    def yaw_var_rad2(self) -> float:
        """Composite yaw variance (PX4 ``_gsf_yaw_variance``); (2 pi)^2 before the start,
        as PX4's ``initialiseEKFGSF`` sets it."""
        return self._composite()[1] if self._fuse_started else _TWO_PI ** 2

    @property
    def is_valid(self) -> bool:
        """Converged: fusion started, >= ``valid_min_fusions`` fusions, and the composite
        1-sigma below ``valid_yaw_std_max_rad`` (PX4 ``isYawEmergencyEstimateAvailable``)."""
        if not self._fuse_started or self._n_fused < self.settings.valid_min_fusions:
            return False
        return self._composite()[1] < self.settings.valid_yaw_std_max_rad ** 2

    @property
    def n_fused(self) -> int:
        """Velocity fusions since the bank was (re-)initialised."""
        return self._n_fused

    @property
    def model_yaws_rad(self) -> tuple[float, ...]:
        return tuple(float(x[2]) for x in self._X)

    @property
    def weights(self) -> tuple[float, ...]:
        return tuple(float(w) for w in self._w)

    @property
    def innovations_ne_m_s(self) -> tuple[tuple[float, float], ...]:
        """Each model's last velocity innovation (state - measurement), PX4 ``innov_VN/VE``."""
        return tuple((float(a), float(b)) for a, b in self._innov)

    @property
    def gyro_bias_rad_s(self) -> tuple[tuple[float, float, float], ...]:
        """Each AHRS's gyro bias estimate (body FRD, rad/s)."""
        return tuple((b[0], b[1], b[2]) for b in self._gyro_bias)

    def ahrs_rotations(self) -> np.ndarray:
        """Each model's AHRS attitude, body -> NED rotation matrices (n, 3, 3)."""
        return self._np_state()[0]


def _rot_z(angle: np.ndarray) -> np.ndarray:
    """Earth-frame rotations about NED down by ``angle`` (n,): a ZYX yaw change."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((len(angle), 3, 3))
    R[:, 0, 0], R[:, 0, 1] = c, -s
    R[:, 1, 0], R[:, 1, 1] = s, c
    R[:, 2, 2] = 1.0
    return R


def _sym_floor(P: np.ndarray, min_var: float = 1e-6) -> np.ndarray:
    """Symmetrise and floor the variances at 1e-6 (PX4 "constrain variances")."""
    P = 0.5 * (P + P.transpose(0, 2, 1))
    for i in range(3):
        P[:, i, i] = np.maximum(P[:, i, i], min_var)
    return P
