"""The paper's pipeline (profile "paper"), wired in the paper's order.

IMU sample -> (rest window: ``RestCalibrator``, eq 2-5) -> bias-corrected gyro/accel ->
Mahony-Kp attitude (eq 7-16) -> yaw from the tilt-compensated magnetic heading (eq 6, 17 +
declination) -> eq 18 DCM -> gravity removal -> eq 19 velocity (re-anchored to GPS
velocity: a deviation) -> eq 20-21 ``u`` -> eq 22 KF predict; GPS fix -> eq 22 update.

Pure: timestamps come with the samples, dt is computed from them; no clock, no I/O.

Phases (``NavStatus.phase``):

- ``"calibrating"``: the first ``calibration_s`` of IMU samples (vehicle at rest, level)
  feed the calibrator. If the window's std shows motion, or a bias is implausibly large
  (tilted by more than ~10 deg, or a wrong mounting rotation), the window restarts
  (``calibration_restarts``). A fix that arrives meanwhile already seeds/updates the KF
  (with zero velocity: the vehicle is at rest by assumption).
- ``"waiting_gps"``: attitude and velocity run; no position yet; ``estimate()`` is None.
- ``"navigating"``: KF initialised from the first position fix; ``estimate()`` returns.

A non-finite state (attitude, velocity or KF) is reset: attitude re-initialised from the
next accelerometer sample (biases kept), velocity 0, KF uninitialised (back to
``"waiting_gps"``), ``resets`` counted. ``estimate()`` never returns NaN/Inf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from drivers.samples import GpsFix, GpsFixType

from .attitude import MahonyKp, roll_pitch_from_accel
from .calibration import (
    CalibrationSettings,
    ImuCalibration,
    MagIronCalibration,
    RestCalibrator,
    correct_mag_iron,
)
from .estimate import NavEstimate
from .gps_input import FixMeta, dead_reckoning_fix_type, gps_velocity_ned, position_fix_ok
from .frames import euler_to_quat, quat_to_euler, rotate_yaw, wrap_pi
from .geodesy import normal_gravity_m_s2
from .heading import QuadrantCorrection, true_heading_rad
from .ins import VelocityIntegrator, linear_accel_ned_from_euler
from .kalman_paper import PaperKalman, PaperKalmanSettings

_NS = 1e-9
_PROVISIONAL_LAT_DEG = 45.0  # normal gravity used before any fix gives the latitude


def _pos_finite(v: float) -> bool:
    return math.isfinite(v) and v > 0


@dataclass(frozen=True, slots=True)
class PaperSettings:
    """Settings of ``PaperNavigator``. Units in the names; validated with ``ValueError``."""

    # --- rest calibration (eq 2-5)
    calibration_s: float = 3.0  # rest window, s
    calibration_method: str = "zero_control"  # "zero_control" (eq 3-5) or "mean"
    gyro_epsilon_rad_s: float = 1e-4  # eq 4 step, gyro
    gyro_omega_rad_s: float = 1e-4  # eq 3 tolerance, gyro
    accel_epsilon_m_s2: float = 1e-3  # eq 4 step, accelerometer
    accel_omega_m_s2: float = 1e-3  # eq 3 tolerance, accelerometer
    calibration_max_gyro_std_rad_s: float = 0.05  # above: not at rest, restart the window
    calibration_max_accel_std_m_s2: float = 0.5  # above: not at rest, restart the window
    calibration_max_gyro_bias_rad_s: float = 0.5  # above: implausible (MPU-9150 ZRO +-20 dps)
    calibration_max_accel_bias_m_s2: float = 2.0  # above: implausible (tilted/wrong mounting)
    gravity_m_s2: float | None = None  # None: WGS-84 normal gravity at the first fix
    # --- attitude (eq 7-16)
    mahony_kp: float = 0.5  # 1/s; tilt error time constant ~1/kp s
    # --- heading (eq 6, 17)
    mag_iron: MagIronCalibration = field(default_factory=MagIronCalibration)
    quadrant: QuadrantCorrection = field(default_factory=QuadrantCorrection)
    declination_deg: float = 0.0  # magnetic declination, east positive, degrees
    mag_yaw_tau_s: float = 5.0  # yaw -> mag heading time constant, s; 0: replace (paper)
    mag_timeout_s: float = 1.0  # heading_valid while the last mag heading is younger, s
    # --- INS / velocity (eq 18-19 + re-anchoring)
    vd_leak_tau_s: float = 5.0  # v_down decays to 0 with this tau when GPS gives no vd, s
    max_imu_gap_s: float = 0.5  # a larger dt re-anchors the time (no integration), s
    gps_speed_std_m_s: float = 0.3  # GPS velocity sigma when the fix gives no s_acc, m/s
    initial_vel_std_m_s: float = 1.0  # velocity sigma when set to 0 without GPS, m/s
    vel_std_growth_m_s2: float = 0.2  # velocity sigma growth since the last anchor, m/s/s
    vel_std_max_m_s: float = 20.0  # cap of the modelled velocity sigma, m/s
    # --- Kalman filter (eq 20-22)
    kalman: PaperKalmanSettings = field(default_factory=PaperKalmanSettings)
    gps_timeout_s: float = 2.0  # no position fused for longer: dead reckoning, s
    dead_reckoning_2d_s: float = 10.0  # dead reckoning up to this age reports <= 2D, then NO_FIX

    def __post_init__(self) -> None:
        # Delegates the calibration checks (raises ValueError).
        self.calibration_settings()
        for name in (
            "calibration_max_gyro_std_rad_s",
            "calibration_max_accel_std_m_s2",
            "calibration_max_gyro_bias_rad_s",
            "calibration_max_accel_bias_m_s2",
            "mag_timeout_s",
            "max_imu_gap_s",
            "gps_speed_std_m_s",
            "initial_vel_std_m_s",
            "vel_std_max_m_s",
            "gps_timeout_s",
            "dead_reckoning_2d_s",
        ):
            if not _pos_finite(getattr(self, name)):
                raise ValueError(f"{name} must be finite and > 0")
        if self.gravity_m_s2 is not None and not (9.0 < self.gravity_m_s2 < 10.5):
            raise ValueError("gravity_m_s2 must be None or within (9, 10.5) m/s^2")
        if not (math.isfinite(self.mahony_kp) and self.mahony_kp >= 0):
            raise ValueError("mahony_kp must be finite and >= 0")
        if not (math.isfinite(self.declination_deg) and abs(self.declination_deg) <= 180):
            raise ValueError("declination_deg must be within [-180, 180]")
        for name in ("mag_yaw_tau_s", "vel_std_growth_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        if not (self.vd_leak_tau_s > 0):  # math.inf allowed: no leak
            raise ValueError("vd_leak_tau_s must be > 0 (inf: no leak)")
        if self.dead_reckoning_2d_s < self.gps_timeout_s:
            raise ValueError("dead_reckoning_2d_s must be >= gps_timeout_s")

    def calibration_settings(self) -> CalibrationSettings:
        return CalibrationSettings(
            duration_s=self.calibration_s,
            method=self.calibration_method,
            gyro_epsilon_rad_s=self.gyro_epsilon_rad_s,
            gyro_omega_rad_s=self.gyro_omega_rad_s,
            accel_epsilon_m_s2=self.accel_epsilon_m_s2,
            accel_omega_m_s2=self.accel_omega_m_s2,
        )


@dataclass(frozen=True, slots=True)
class NavStatus:
    """Navigator health, as data. ``imu_samples`` counts accepted IMU samples;
    ``rejected_samples`` IMU samples dropped (non-finite, or dt <= 0)."""

    phase: str  # "calibrating" | "waiting_gps" | "navigating"
    imu_samples: int
    rejected_samples: int
    gps_fixes_used: int
    gps_rejected: int  # fixes with a position that was non-finite/out of range/out of order
    resets: int
    imu_gaps: int = 0  # dt > max_imu_gap_s: time re-anchored, that step not integrated
    calibration_restarts: int = 0  # rest window rejected (std too high)
    mag_samples: int = 0  # accepted magnetometer samples
    mag_rejected: int = 0  # non-finite or out-of-order magnetometer samples
    calibration: ImuCalibration | None = None


class NavigatorCounters:
    """What both navigators share: their counters as a ``NavStatus`` and a declination that
    can change once the position is known. Subclasses keep the ``_n_*`` counters, ``_cal``,
    ``settings`` (a frozen dataclass with ``declination_deg``) and a ``phase`` property."""

    @property
    def status(self) -> NavStatus:
        return NavStatus(
            phase=self.phase,
            imu_samples=self._n_imu,
            rejected_samples=self._n_rej,
            gps_fixes_used=self._n_fix,
            gps_rejected=self._n_fix_rej,
            resets=self._n_resets,
            imu_gaps=self._n_gaps,
            calibration_restarts=self._n_cal_restarts,
            mag_samples=self._n_mag,
            mag_rejected=self._n_mag_rej,
            calibration=self._cal,
        )

    def set_declination_deg(self, declination_deg: float) -> None:
        """Replace the magnetic declination (east positive, degrees), e.g. from the World
        Magnetic Model once the position is known; validated like the settings."""
        self.settings = replace(self.settings, declination_deg=float(declination_deg))


class PaperNavigator(NavigatorCounters):
    """The paper's GPS/INS pipeline. See the module docstring for phases and behaviour."""

    def __init__(self, settings: PaperSettings | None = None) -> None:
        self.settings = settings or PaperSettings()
        s = self.settings
        self._calibrator = RestCalibrator(s.calibration_settings())
        self._att = MahonyKp(s.mahony_kp)
        self._vel = VelocityIntegrator()
        self._kf = PaperKalman(s.kalman)
        self._cal: ImuCalibration | None = None
        self._gravity_from_fix = False  # accel z bias recomputed with the site's gravity
        self._g = s.gravity_m_s2 if s.gravity_m_s2 is not None else normal_gravity_m_s2(
            _PROVISIONAL_LAT_DEG, 0.0
        )
        # biases as floats (hot path)
        self._bg = (0.0, 0.0, 0.0)
        self._ba = (0.0, 0.0, 0.0)
        self._att_needs_init = True
        self._t_imu_ns: int | None = None
        self._t_state_ns: int | None = None
        self._rate = (0.0, 0.0, 0.0)
        self._euler = (0.0, 0.0, 0.0)
        # magnetometer
        self._t_mag_ns: int | None = None
        self._mag_pending: np.ndarray | None = None  # last iron-corrected mag in calibration
        self._mag_yaw: float | None = None
        self._t_mag_yaw_ns: int | None = None
        # GPS
        self._t_pos_fix_ns: int | None = None
        self._pos_fix_type = int(GpsFixType.NO_FIX)
        self._fix_meta = FixMeta()  # latest fix (satellites, dop) and latest timed fix
        self._vd_from_gps = False
        self._t_anchor_h_ns: int | None = None
        self._t_anchor_v_ns: int | None = None
        self._anchor_std_h = s.initial_vel_std_m_s
        self._anchor_std_v = s.initial_vel_std_m_s
        # counters
        self._n_imu = self._n_rej = self._n_fix = self._n_fix_rej = self._n_resets = 0
        self._n_gaps = self._n_cal_restarts = self._n_mag = self._n_mag_rej = 0

    # ------------------------------------------------------------ status
    @property
    def phase(self) -> str:
        if self._cal is None:
            return "calibrating"
        return "navigating" if self._kf.initialised else "waiting_gps"


    # ------------------------------------------------------------ IMU
    def perturb_yaw(self, delta_rad: float) -> None:
        """Test hook (fault injection): turn the attitude filter's quaternion about the
        vertical by ``delta_rad`` (the magnetometer heading pulls it back, eq 17)."""
        if not self._att_needs_init:
            self._att.set_quaternion(rotate_yaw(self._att.q, delta_rad))

    def on_imu(
        self, t_mono_ns: int, accel_body_m_s2: np.ndarray, gyro_body_rad_s: np.ndarray
    ) -> None:
        """One IMU sample, body FRD: specific force (m/s^2) and angular rate (rad/s)."""
        ax, ay, az = float(accel_body_m_s2[0]), float(accel_body_m_s2[1]), float(accel_body_m_s2[2])
        gx, gy, gz = float(gyro_body_rad_s[0]), float(gyro_body_rad_s[1]), float(gyro_body_rad_s[2])
        isf = math.isfinite
        if not (isf(ax) and isf(ay) and isf(az) and isf(gx) and isf(gy) and isf(gz)):
            self._n_rej += 1
            return
        t_prev = self._t_imu_ns
        if t_prev is not None and t_mono_ns <= t_prev:
            self._n_rej += 1
            return
        self._n_imu += 1
        self._t_imu_ns = t_mono_ns
        self._advance_state_time(t_mono_ns)
        s = self.settings
        dt = 0.0 if t_prev is None else (t_mono_ns - t_prev) * _NS
        gap = dt > s.max_imu_gap_s
        if gap:
            self._n_gaps += 1

        if self._cal is None:  # ---------------------------- calibrating
            self._calibrator.add(t_mono_ns, (ax, ay, az), (gx, gy, gz))
            if self._kf.initialised and dt > 0:
                self._kf.predict((0.0, 0.0, 0.0), dt)  # at rest by assumption
            if self._calibrator.done:
                self._finish_calibration()
            return

        bg, ba = self._bg, self._ba
        gx, gy, gz = gx - bg[0], gy - bg[1], gz - bg[2]
        fx, fy, fz = ax - ba[0], ay - ba[1], az - ba[2]
        self._rate = (gx, gy, gz)
        if self._att_needs_init:
            yaw = self._euler[2]
            roll, pitch = roll_pitch_from_accel((fx, fy, fz))
            if not (isf(roll) and isf(pitch)):
                roll = pitch = 0.0
            self._att.set_quaternion(euler_to_quat(roll, pitch, yaw if isf(yaw) else 0.0))
            self._att_needs_init = False
            self._euler = self._att.euler()
            return
        if dt <= 0.0 or gap:
            # Re-anchored time: attitude and velocity not integrated over an unknown
            # interval; position carried on with the held velocity.
            if gap and self._kf.initialised:
                self._kf.predict(self._vel.v_ned_m_s, dt)
                self._check_finite()
            return

        # eq 7-15: attitude.
        att = self._att
        att.update((gx, gy, gz), (fx, fy, fz), dt)
        roll, pitch, yaw = att.euler()
        # IV.2: pull the yaw towards the magnetic heading (rotation about NED z).
        if self._heading_recent(t_mono_ns) and self._mag_yaw is not None:
            err = wrap_pi(self._mag_yaw - yaw)
            alpha = 1.0 if s.mag_yaw_tau_s <= dt else dt / s.mag_yaw_tau_s
            att.rotate_yaw(alpha * err)
            yaw = wrap_pi(yaw + alpha * err)
        self._euler = (roll, pitch, yaw)
        # eq 18 + gravity removal, eq 19 velocity.
        an, ae, ad = linear_accel_ned_from_euler(roll, pitch, yaw, fx, fy, fz, self._g)
        vel = self._vel
        vel.integrate(an, ae, ad, dt)
        if not self._vd_from_gps:
            vel.leak_down(dt, s.vd_leak_tau_s)
        # eq 20-22 predict.
        if self._kf.initialised:
            self._kf.predict(vel.v_ned_m_s, dt)
        self._check_finite()

    def _finish_calibration(self) -> None:
        s = self.settings
        cal = self._calibrator.result(self._g)
        if (
            max(cal.gyro_std_rad_s) > s.calibration_max_gyro_std_rad_s
            or max(cal.accel_std_m_s2) > s.calibration_max_accel_std_m_s2
            or max(abs(b) for b in cal.gyro_bias_rad_s) > s.calibration_max_gyro_bias_rad_s
            or max(abs(b) for b in cal.accel_bias_m_s2) > s.calibration_max_accel_bias_m_s2
        ):
            self._n_cal_restarts += 1
            self._calibrator.reset()
            return
        self._apply_calibration(cal)
        if self._kf.initialised and self.settings.gravity_m_s2 is None:
            self._gravity_from_fix = True  # self._g already came from a fix
        # eq 7 initial value: level by the paper's assumption (the corrected mean is
        # (0, 0, -g)), the yaw from the magnetometer seen during the window, if any.
        mean_f = self._calibrator.mean_accel_m_s2 - np.asarray(self._ba)
        roll, pitch = roll_pitch_from_accel(mean_f)
        yaw = 0.0
        self._att.set_quaternion(euler_to_quat(roll, pitch, 0.0))
        if self._mag_pending is not None and self._t_mag_ns is not None:
            h = self._heading_from_mag(self._mag_pending, roll, pitch)
            if math.isfinite(h):
                yaw = h
                self._mag_yaw, self._t_mag_yaw_ns = h, self._t_mag_ns
        self._att.set_quaternion(euler_to_quat(roll, pitch, yaw))
        self._att_needs_init = False
        self._euler = (roll, pitch, yaw)
        self._vel.anchor(0.0, 0.0, 0.0)  # at rest
        self._t_anchor_h_ns = self._t_anchor_v_ns = self._t_imu_ns
        self._anchor_std_h = self._anchor_std_v = 0.05

    def _apply_calibration(self, cal: ImuCalibration) -> None:
        self._cal = cal
        self._bg = cal.gyro_bias_rad_s
        self._ba = cal.accel_bias_m_s2

    # ------------------------------------------------------------ magnetometer
    def on_mag(self, t_mono_ns: int, mag_body_ut: np.ndarray) -> None:
        """One magnetometer sample, body FRD, microtesla (before eq 6 iron correction)."""
        m = np.asarray(mag_body_ut, dtype=float)
        if m.shape != (3,) or not np.all(np.isfinite(m)) or (
            self._t_mag_ns is not None and t_mono_ns <= self._t_mag_ns
        ):
            self._n_mag_rej += 1
            return
        self._n_mag += 1
        self._t_mag_ns = t_mono_ns
        m = correct_mag_iron(m, self.settings.mag_iron)  # eq 6
        if self._cal is None or self._att_needs_init:
            self._mag_pending = m
            return
        roll, pitch, _ = self._euler
        h = self._heading_from_mag(m, roll, pitch)
        if not math.isfinite(h):
            return
        if not self._heading_recent(t_mono_ns):
            self._att.set_yaw(h)  # (re)acquired: snap, then track with mag_yaw_tau_s
            self._euler = (self._euler[0], self._euler[1], h)
        self._mag_yaw, self._t_mag_yaw_ns = h, t_mono_ns

    def _heading_from_mag(self, m: np.ndarray, roll: float, pitch: float) -> float:
        s = self.settings
        return true_heading_rad(m, roll, pitch, s.declination_deg, s.quadrant)

    def _heading_recent(self, t_ns: int) -> bool:
        t = self._t_mag_yaw_ns
        return t is not None and (t_ns - t) * _NS <= self.settings.mag_timeout_s

    # ------------------------------------------------------------ GPS
    def on_gps(self, fix: GpsFix) -> None:
        """One GPS solution. Fixes with a position (fix_type >= 2D) update the KF (eq 22);
        a velocity (``vel_ned_m_s`` or speed/course) re-anchors the integrated velocity."""
        s = self.settings
        if not self._fix_meta.observe(fix):
            self._n_fix_rej += 1  # stale: repeated (frozen receiver) or older than the last
            return
        if not fix.has_position:
            return
        if not position_fix_ok(fix, self._t_pos_fix_ns):
            self._n_fix_rej += 1
            return
        lat, lon, alt = fix.lat_deg, fix.lon_deg, fix.alt_msl_m
        if fix.fix_type < GpsFixType.FIX_3D:
            alt = None  # a 2D fix's altitude is not a measurement
        std = self._kf.measurement_std_m(fix.h_acc_m, fix.v_acc_m, alt is not None)
        first = not self._kf.initialised
        if first:
            self._kf.initialise(lat, lon, alt, std)
        else:
            self._kf.update(lat, lon, alt, std)
        self._n_fix += 1
        self._t_pos_fix_ns = fix.t_mono_ns
        self._pos_fix_type = int(fix.fix_type)
        self._advance_state_time(fix.t_mono_ns)
        # Gravity at the site (and the accel z bias calibrated to it, once).
        if s.gravity_m_s2 is None:
            self._g = normal_gravity_m_s2(self._kf.lat_deg, self._kf.alt_m)
            if not self._gravity_from_fix and self._cal is not None:
                self._apply_calibration(self._calibrator.result(self._g))
                self._gravity_from_fix = True
        # DEVIATION (docs/deviations.md): re-anchor the eq 19 velocity to the GPS velocity.
        if self._cal is not None:
            self._anchor_velocity(fix, first)
        self._check_finite()

    def _anchor_velocity(self, fix: GpsFix, first: bool) -> None:
        s = self.settings
        horiz, vd = gps_velocity_ned(fix)
        t = fix.t_mono_ns
        s_acc = fix.s_acc_m_s if fix.s_acc_m_s is not None and math.isfinite(fix.s_acc_m_s) else None
        std = s.gps_speed_std_m_s if s_acc is None else max(s_acc, 0.01)
        if horiz is not None:
            self._vel.anchor(horiz[0], horiz[1], None)
            self._t_anchor_h_ns, self._anchor_std_h = t, std
        elif first:
            # First fix without velocity: most likely still at rest after power-up.
            self._vel.anchor(0.0, 0.0, None)
            self._t_anchor_h_ns, self._anchor_std_h = t, s.initial_vel_std_m_s
        self._vd_from_gps = vd is not None
        if vd is not None:
            self._vel.anchor(None, None, vd)
            self._t_anchor_v_ns, self._anchor_std_v = t, std
        elif first:
            self._vel.anchor(None, None, 0.0)
            self._t_anchor_v_ns, self._anchor_std_v = t, s.initial_vel_std_m_s

    # ------------------------------------------------------------ state bookkeeping
    def _advance_state_time(self, t_ns: int) -> None:
        if self._t_state_ns is None or t_ns > self._t_state_ns:
            self._t_state_ns = t_ns

    def _check_finite(self) -> bool:
        ok = self._att.is_finite() and self._vel.is_finite()
        if ok and self._kf.initialised:
            x, P = self._kf.kf.x, self._kf.kf.P
            ok = all(math.isfinite(float(x[i, 0])) and math.isfinite(float(P[i, i])) for i in range(3))
        if not ok:
            self._reset()
        return ok

    def _reset(self) -> None:
        """Non-finite state: keep the calibration, restart attitude, velocity and the KF."""
        self._n_resets += 1
        self._att = MahonyKp(self.settings.mahony_kp)
        self._att_needs_init = True
        self._euler = (0.0, 0.0, 0.0)
        self._vel = VelocityIntegrator()
        self._kf = PaperKalman(self.settings.kalman)
        self._mag_yaw = self._t_mag_yaw_ns = None
        self._t_pos_fix_ns = None
        self._vd_from_gps = False

    # ------------------------------------------------------------ output
    def estimate(self) -> NavEstimate | None:
        """The current estimate, or None until calibrated and a first position fix is in."""
        if self._cal is None or not self._kf.initialised or self._att_needs_init:
            return None
        if not self._check_finite():
            return None
        s = self.settings
        t = self._t_state_ns if self._t_state_ns is not None else 0
        q = self._att.q
        roll, pitch, yaw = quat_to_euler(q)
        yaw = wrap_pi(yaw)
        # Dead reckoning and the fix type we can vouch for.
        age_s = math.inf if self._t_pos_fix_ns is None else (t - self._t_pos_fix_ns) * _NS
        fix_type, dead = dead_reckoning_fix_type(
            self._pos_fix_type, age_s, s.gps_timeout_s, s.dead_reckoning_2d_s
        )
        meta = self._fix_meta
        sats, hdop, vdop = meta.quality_at(t, s.gps_timeout_s)  # 0/unknown: GPS lost
        # Velocity sigma: GPS accuracy at the last anchor, growing linearly since.
        def vstd(t_anchor: int | None, std0: float) -> float:
            age = 0.0 if t_anchor is None else max(0.0, (t - t_anchor) * _NS)
            return min(s.vel_std_max_m_s, math.hypot(std0, s.vel_std_growth_m_s2 * age))

        sh = vstd(self._t_anchor_h_ns, self._anchor_std_h)
        sv = vstd(self._t_anchor_v_ns, self._anchor_std_v)
        pos_std = self._kf.pos_std_ned_m()
        vals = (self._kf.lat_deg, self._kf.lon_deg, self._kf.alt_m, *self._vel.v_ned_m_s, *q,
                roll, pitch, yaw, *self._rate, *pos_std, sh, sv)
        if not all(math.isfinite(v) for v in vals):
            return None  # a pure query: the step's _check_finite resets a non-finite state
        return NavEstimate(
            t_mono_ns=int(t),
            lat_deg=self._kf.lat_deg,
            lon_deg=self._kf.lon_deg,
            alt_msl_m=self._kf.alt_m,
            vel_ned_m_s=self._vel.v_ned_m_s,
            quat_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            rate_body_rad_s=self._rate,
            pos_std_ned_m=pos_std,
            vel_std_ned_m_s=(sh, sh, sv),
            fix_type=int(fix_type),
            satellites=sats,
            hdop=hdop,
            vdop=vdop,
            time_utc=meta.utc_at(t),
            heading_valid=self._heading_recent(t),
            attitude_valid=True,
            dead_reckoning=dead,
            profile="paper",
        )
