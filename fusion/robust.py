"""The ``robust`` profile: ``RobustNavigator``, a loosely coupled 15-state error-state EKF
(``fusion.ekf``) behind the same API as ``PaperNavigator``.

Pipeline (all inside the filter's *delayed time horizon*, see below):

IMU sample -> (rest window: ``RestCalibrator``: gyro bias, leveling) -> EKF predict ->
rest detector (ZUPT + zero-rate update) -> accelerometer tilt update when unaided /
dead reckoning / at rest (rejected when ||a| - g| is large) -> due measurement events
(magnetometer heading, GPS position and velocity) -> health check (non-finite or
exploded state: reset).

Attitude without GPS (``waiting_gps``; docs/robust.md "Attitude without GPS"), after VQF
(Laidig & Seel, Information Fusion 2023): the tilt update uses the specific force
low-passed with ``accel_lp_tau_s`` (VQF tauAcc = 3 s) in an inertial frame (VQF sec. 3.2;
kept in the body frame, rotated exactly with the gyro), once the low-pass has run for its
time constant, and it does not correct the accelerometer bias (without velocity aiding
a horizontal bias and a tilt are the same observation). Rest needs the accelerometer
axes steady too (the speed test is meaningless without GPS), and a rest that begins
restarts the velocity at zero. Recovery: gravity updates gated by their NIS while the
low-passed |a| is ~g for ``gravity_recovery_s`` re-level the tilt with an inflated
covariance (``health.tilt_resets``), the analogue of the GPS reset policy below.
Navigating, the per-sample tilt update of before is kept.

Delayed fusion horizon (PX4 style, simplest form): IMU samples are buffered and the EKF
runs ``fusion_delay_s`` (default = ``gps_latency_s``) behind the newest sample. A GPS
fix arriving at ``t_mono_ns`` was measured at ``t_mono_ns - gps_latency_s`` and is fused
when the delayed filter reaches that time. ``estimate()`` forward-integrates the nominal
state through the buffered (not yet fused) IMU samples to "now" (an output predictor
without feedback: the EKF state is the truth source, the prediction is recomputed).

GPS gating and reset policy: every position (and velocity) update is gated on its NIS
against a chi-square quantile (``gps_gate_prob``). A gated fix is counted and not
followed. If position fixes are gated ``gps_reset_min_rejections`` times in a row
spanning at least ``gps_reset_after_s`` seconds, the GPS is believed: the position (and
velocity, if the fix has one) is reset to the fix with the fix's variance and its
cross-covariances cleared (``health.gps_resets``). A 100 m jump that lasts less than
that is ignored; a persistent offset is followed after ``gps_reset_after_s``. (During the
rejections the covariance keeps growing, so a small persistent offset is usually
accepted by the gate itself before the reset triggers.)

Heading: magnetometer (tilt-compensated, eq 6 iron correction + declination, as the paper)
as a scalar yaw update with its own gate, in ``fusion.mag_control`` (its own module: the
reference field, disturbance detection after VQF with a heading-innovation test and
hysteresis, updates and resets). Without a (usable) magnetometer the yaw is initialised from the
GPS course once the ground speed exceeds ``course_init_min_speed_m_s`` (assumes forward
motion, no side slip): yaw error state reset, velocity and position reset to the fix.
Until the heading is aligned, GPS updates correct only position and velocity.

Reported accuracy (``estimate()``: ``pos_std_ned_m``, ``vel_std_ned_m_s``, hence every
accuracy the daemon sends): not sqrt(diag P) alone, which falls far below the real error
because the receiver's error is correlated over tens of seconds and every fix is fused as
white noise; ``_honest_std`` floors it at the receiver's own accuracy of the last fused fix
plus the growth of P since (dead reckoning) and adds the latency uncertainty
(``gps_latency_std_s``) times |v| and |a| (docs/robust.md "Honest accuracy").

Ground vehicles (``nonholonomic_std_m_s``): the constraint is in vehicle axes with the IMU
mount pitch/yaw estimated (17 states, ``nonholonomic_mount_states``), its noise growing
with |v| (``nonholonomic_angle_std_rad``).

Phases (``NavStatus.phase``): ``"calibrating"`` (rest window), ``"waiting_gps"`` (attitude
runs, no position; a weak zero-velocity pseudo-measurement bounds the unobservable
velocity), ``"navigating"`` (origin and position from a fix; ``estimate()`` returns).

Pure: timestamps come with the samples; no clock, no I/O, no globals.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from drivers.samples import GpsFix, GpsFixType

from .attitude import roll_pitch_from_accel
from .calibration import (
    CalibrationSettings,
    ImuCalibration,
    MagIronCalibration,
    RestCalibrator,
    correct_mag_iron,
)
from .ekf import IP, ITH, IV, EkfSettings, ErrorStateEkf, chi2_ppf, rotmat_from_quat
from .estimate import NavEstimate
from .gps_input import FixMeta, dead_reckoning_fix_type, position_fix_ok
from .frames import euler_to_quat, quat_to_euler, rotate_yaw, wrap_pi
from .geodesy import ned_to_geodetic, normal_gravity_m_s2
from .heading import QuadrantCorrection, true_heading_rad
from .gps_control import GpsFusion
from .mag_control import MagDisturbance, MagDisturbanceSettings, MagFusion
from .navigator import NavigatorCounters
from .yaw_gsf import YawGsf, YawGsfSettings

_NS = 1e-9
_PROVISIONAL_LAT_DEG = 45.0


def _pos(v: float) -> bool:
    return math.isfinite(v) and v > 0


@dataclass(frozen=True, slots=True)
class RobustSettings:
    """Settings of ``RobustNavigator``. Units in the names; validated with ``ValueError``."""

    ekf: EkfSettings = field(default_factory=EkfSettings)
    # --- rest calibration (gyro bias, leveling)
    calibration_s: float = 3.0
    calibration_max_gyro_std_rad_s: float = 0.05  # above: moving, restart the window
    calibration_max_accel_std_m_s2: float = 0.5
    calibration_max_gyro_bias_rad_s: float = 0.5
    calibration_max_accel_norm_error_m_s2: float = 1.0  # ||f| - g| above: not at rest
    calibration_timeout_s: float = math.inf  # no rest window by then: start moving (bias 0)
    gravity_m_s2: float | None = None  # None: WGS-84 normal gravity at the origin
    max_imu_gap_s: float = 0.5  # a larger dt is not integrated (position coasts)
    # --- GPS
    gps_latency_s: float = 0.1  # measurement time = arrival - latency
    fusion_delay_s: float | None = None  # EKF horizon behind the newest IMU; None: latency
    lever_arm_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # IMU -> antenna, FRD
    gps_h_acc_default_m: float = 2.5  # 1-sigma horizontal (radial) if the fix gives none
    gps_v_acc_default_m: float = 5.0
    gps_s_acc_default_m_s: float = 0.3  # per-axis velocity sigma if the fix gives none
    gps_min_std_m: float = 0.05
    gps_use_velocity: bool = True
    gps_gate_prob: float = 0.9999  # chi-square gate of position / velocity updates
    gps_reset_min_rejections: int = 5
    gps_reset_after_s: float = 5.0
    gps_timeout_s: float = 2.0  # no fused fix for longer: dead reckoning
    gps_max_lag_s: float = 0.3  # a fix older than this at the filter horizon: not fused
    dead_reckoning_2d_s: float = 10.0  # <= 2D until then, NO_FIX after
    # --- honest accuracy (docs/robust.md "Honest accuracy")
    gps_accuracy_floor: float = 1.0  # reported pos std >= this x the fix's own h/v_acc (+ growth since)
    gps_accuracy_floor_default: float = 0.5  # x gps_h/v_acc_default_m when the fix reports none
    gps_latency_std_s: float = 0.05  # uncertainty of gps_latency_s: |v| and |a| times it add to the std
    # --- heading
    mag_iron: MagIronCalibration = field(default_factory=MagIronCalibration)
    quadrant: QuadrantCorrection = field(default_factory=QuadrantCorrection)
    declination_deg: float = 0.0
    use_mag: bool = True
    mag_yaw_std_rad: float = math.radians(15.0)  # per update at mag_update_interval_s
    mag_gate_prob: float = 0.999
    mag_update_interval_s: float = 0.1
    mag_field_tolerance: float = 0.2  # relative |m| deviation from the learned strength
    mag_dip_tolerance_deg: float = 10.0
    # disturbance detection (fusion.mag_control, docs/robust.md "Magnetic disturbances")
    mag_heading_tolerance_deg: float = 10.0  # heading innovation step: disturbed
    mag_current_tau_s: float = 0.05  # low-pass of norm, dip and innovation (VQF magCurrentTau)
    mag_min_undisturbed_s: float = 0.5  # undisturbed this long: trusted again (VQF)
    mag_ref_tau_s: float = 20.0  # the reference follows an undisturbed field (VQF magRefTau)
    mag_new_time_s: float = 20.0  # a new field, consistent while rotating this long: accepted
    mag_new_min_gyro_dps: float = 20.0  # ... rotating at least this fast (VQF magNewMinGyr)
    mag_drift_sigma: float = 3.0  # heading tolerance + this x yaw std gained while disturbed
    mag_learn_samples: int = 10  # samples averaged for the reference field (if none at rest)
    course_init_min_speed_m_s: float = 2.0
    course_init_yaw_std_rad: float = math.radians(10.0)
    heading_valid_max_std_rad: float = math.radians(5.0)
    # --- recovery (no state is final): persistent rejections, GPS yaw estimator
    mag_reject_reset_s: float = 5.0  # mag yaw gated continuously this long: yaw reset to it
    restart_max_gps_accel_m_s2: float = 0.5  # tilt from the accelerometer after a gap below
    yaw_gsf: bool = True  # run the EKF-GSF yaw estimator on IMU + GPS velocity
    yaw_disagree_sigma: float = 3.0  # yaw sources disagree beyond this many combined sigmas
    yaw_disagree_min_rad: float = math.radians(15.0)  # ... and beyond this
    yaw_gsf_reset_s: float = 5.0  # state yaw disagrees with the GPS estimate this long: reset
    mag_inconsistent_after_s: float = 5.0  # mag disagrees with the GPS estimate: flagged
    # a single magnetometer heading (its noise is a degree or two) against the GPS estimate
    mag_gsf_max_diff_rad: float = math.radians(10.0)
    # agrees again this long: used again (a heading-dependent hard-iron error agrees at
    # some headings: a lap of straights must not re-admit it)
    mag_consistent_after_s: float = 60.0
    # A magnetometer heading's error is correlated (an iron offset, a local field): repeated
    # updates do not average it away, so while the heading rests on a magnetometer that the
    # GPS yaw estimator has not confirmed within mag_verified_hold_s, the reported yaw
    # 1-sigma is at least this (one update's noise); it is then not heading_valid.
    mag_unverified_yaw_std_rad: float = math.radians(15.0)
    mag_verified_hold_s: float = 30.0
    # ... and never below 1/yaw_gsf_cover_sigma of the distance to a converged GPS yaw
    # estimate: when the two disagree, at least one is that wrong (a yaw still walking back
    # after a wrong magnetometer pulled it is not reported as a good heading meanwhile)
    yaw_gsf_cover_sigma: float = 2.0
    gsf_yaw_min_var_rad2: float = math.radians(3.0) ** 2  # floor of the reset yaw variance
    # --- rest detection, ZUPT, zero-rate update
    rest_window_s: float = 0.5
    rest_gyro_std_rad_s: float = 0.02
    rest_accel_std_m_s2: float = 0.15
    rest_gyro_max_rad_s: float = 0.05  # |mean bias-corrected rate| below
    rest_max_speed_m_s: float = 0.5  # and the filter's own speed below (no ZUPT at cruise)
    zupt_std_m_s: float = 0.02
    zaru_std_rad_s: float = 0.005
    zupt_interval_s: float = 0.1
    zupt_reset_s: float = 1.0  # at rest with every ZUPT gated this long: velocity reset to 0
    # --- accelerometer tilt (gravity) update
    gravity_std_m_s2: float = 0.7
    gravity_update_interval_s: float = 0.02
    accel_reject_m_s2: float = 1.0  # ||a| - g| above: accelerometer not used for tilt
    gravity_gate_prob: float = 0.9999
    gravity_when_aided: bool = False  # GPS velocity observes tilt better
    gravity_in_dead_reckoning: bool = False  # vehicles accelerate: off by default
    nonholonomic_std_m_s: float | None = None  # ground vehicle: vehicle-axis v_y = v_z = 0; None: off
    nonholonomic_interval_s: float = 0.1
    nonholonomic_mount_states: bool = True  # with the NHC: estimate the IMU mount pitch/yaw (17 states)
    nonholonomic_angle_std_rad: float = 0.01  # velocity direction vs the vehicle axes (slip, squat): NHC var + (|v| x this)^2
    unaided_vel_std_m_s: float = 1.0  # waiting_gps pseudo-measurement sigma
    unaided_vel_corrects_attitude: bool = True  # the v = 0 pseudo-measurement also levels
    # --- attitude without velocity aiding (VQF-style, see docs/robust.md)
    accel_lp_tau_s: float = 3.0  # gravity update from the rotation-compensated low-pass accel (VQF tauAcc)
    unaided_gravity_corrects_accel_bias: bool = False  # no GPS: tilt is not "explained" as ba
    rest_speed_check_unaided: bool = False  # False: no GPS, the accel axes' std replaces the speed test
    gravity_recovery_s: float = 5.0  # gravity gated this long with |a_lp| ~ g: re-level (tilt reset)
    # ... or passing the gate but this far from the state's tilt for as long (an
    # over-confident tilt whose gain is too small to bring it back)
    tilt_recovery_rad: float = math.radians(10.0)
    tilt_reset_std_rad: float = 0.1  # tilt std after such a re-level

    def mag_disturbance(self) -> MagDisturbanceSettings:
        """The magnetometer disturbance detector's settings (``fusion.mag_control``)."""
        return MagDisturbanceSettings(
            field_tolerance=self.mag_field_tolerance,
            dip_tolerance_rad=math.radians(self.mag_dip_tolerance_deg),
            heading_tolerance_rad=math.radians(self.mag_heading_tolerance_deg),
            current_tau_s=self.mag_current_tau_s,
            ref_tau_s=self.mag_ref_tau_s,
            min_undisturbed_s=self.mag_min_undisturbed_s,
            new_time_s=self.mag_new_time_s,
            new_min_gyro_rad_s=math.radians(self.mag_new_min_gyro_dps),
            drift_sigma=self.mag_drift_sigma,
        )

    def __post_init__(self) -> None:
        for name in (
            "calibration_s",
            "calibration_max_gyro_std_rad_s",
            "calibration_max_accel_std_m_s2",
            "calibration_max_gyro_bias_rad_s",
            "calibration_max_accel_norm_error_m_s2",
            "max_imu_gap_s",
            "gps_h_acc_default_m",
            "gps_v_acc_default_m",
            "gps_s_acc_default_m_s",
            "gps_min_std_m",
            "gps_reset_after_s",
            "gps_max_lag_s",
            "gps_timeout_s",
            "dead_reckoning_2d_s",
            "mag_yaw_std_rad",
            "mag_field_tolerance",
            "mag_dip_tolerance_deg",
            "mag_heading_tolerance_deg",
            "mag_current_tau_s",
            "mag_min_undisturbed_s",
            "mag_ref_tau_s",
            "mag_new_time_s",
            "mag_new_min_gyro_dps",
            "mag_drift_sigma",
            "course_init_min_speed_m_s",
            "course_init_yaw_std_rad",
            "heading_valid_max_std_rad",
            "mag_reject_reset_s",
            "restart_max_gps_accel_m_s2",
            "yaw_disagree_sigma",
            "yaw_disagree_min_rad",
            "yaw_gsf_reset_s",
            "mag_inconsistent_after_s",
            "mag_consistent_after_s",
            "mag_gsf_max_diff_rad",
            "mag_unverified_yaw_std_rad",
            "mag_verified_hold_s",
            "yaw_gsf_cover_sigma",
            "gsf_yaw_min_var_rad2",
            "rest_window_s",
            "rest_gyro_std_rad_s",
            "rest_accel_std_m_s2",
            "rest_gyro_max_rad_s",
            "rest_max_speed_m_s",
            "zupt_std_m_s",
            "zaru_std_rad_s",
            "gravity_std_m_s2",
            "accel_reject_m_s2",
            "unaided_vel_std_m_s",
            "accel_lp_tau_s",
            "gravity_recovery_s",
            "tilt_recovery_rad",
            "zupt_reset_s",
            "tilt_reset_std_rad",
        ):
            if not _pos(getattr(self, name)):
                raise ValueError(f"{name} must be finite and > 0")
        for name in ("gps_latency_s", "mag_update_interval_s", "zupt_interval_s", "gravity_update_interval_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        if self.fusion_delay_s is not None and not (math.isfinite(self.fusion_delay_s) and self.fusion_delay_s >= 0):
            raise ValueError("fusion_delay_s must be None or finite and >= 0")
        if not (self.calibration_timeout_s > 0):
            raise ValueError("calibration_timeout_s must be > 0 (inf: always wait for rest)")
        for name in ("gps_gate_prob", "mag_gate_prob", "gravity_gate_prob"):
            if not (0.5 < getattr(self, name) < 1.0):
                raise ValueError(f"{name} must be in (0.5, 1)")
        for name in ("gps_accuracy_floor", "gps_accuracy_floor_default", "gps_latency_std_s",
                     "nonholonomic_angle_std_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        if self.gps_reset_min_rejections < 1 or self.mag_learn_samples < 1:
            raise ValueError("gps_reset_min_rejections and mag_learn_samples must be >= 1")
        if len(self.lever_arm_body_m) != 3 or not all(math.isfinite(v) for v in self.lever_arm_body_m):
            raise ValueError("lever_arm_body_m must be three finite numbers")
        if self.dead_reckoning_2d_s < self.gps_timeout_s:
            raise ValueError("dead_reckoning_2d_s must be >= gps_timeout_s")
        if self.gravity_m_s2 is not None and not (9.0 < self.gravity_m_s2 < 10.5):
            raise ValueError("gravity_m_s2 must be None or within (9, 10.5) m/s^2")
        if not (math.isfinite(self.declination_deg) and abs(self.declination_deg) <= 180):
            raise ValueError("declination_deg must be within [-180, 180]")

    @property
    def delay_s(self) -> float:
        return self.gps_latency_s if self.fusion_delay_s is None else self.fusion_delay_s


@dataclass(frozen=True, slots=True)
class RobustHealth:
    """Filter health as data (flags, counters, last NIS values)."""

    at_rest: bool
    accel_rejected: bool  # ||a| - g| > accel_reject_m_s2: accelerometer not used for tilt
    mag_disturbed: bool  # last mag sample rejected by the field-strength / dip test
    gps_gated: bool  # last position fix rejected by the innovation gate
    heading_aligned: bool
    heading_source: str  # "none" | "mag" | "gps_course"
    gps_pos_gated: int
    gps_vel_gated: int
    gps_consecutive_gated: int
    gps_resets: int  # position resets to a persistently gated GPS
    gps_late: int  # fixes whose measurement time was already behind the filter horizon
    mag_gated: int
    mag_disturbed_count: int
    gravity_updates: int
    gravity_rejected: int  # accel-rejected plus gated tilt updates
    zupt_updates: int
    zupt_gated: int
    zupt_resets: int  # velocity reset to zero after zupt_reset_s of gated ZUPTs at rest
    filter_resets: int
    tilt_resets: int  # re-levelings after gravity_recovery_s of gated tilt updates
    last_reset_reason: str
    attitude_restarts: int  # attitude re-initialised (after an IMU gap)
    yaw_resets_gps: int  # yaw set again from GPS (yaw estimator or course) ending a recovery
    yaw_resets_mag: int  # ... from the magnetometer
    yaw_recovering: bool  # the yaw is not trusted until a heading source sets it
    mag_inconsistent: bool  # the magnetometer's heading disagrees with the GPS yaw estimate
    mag_inconsistent_count: int
    mag_disturbance: str  # fusion.mag_control: "" | "norm" | "dip" | "heading" (first test failed)
    mag_heading_step_deg: float  # the heading innovation minus its learned value
    mag_new_fields: int  # new reference fields accepted after rotating with them
    gps_yaw_valid: bool  # the GPS-velocity yaw estimator (EKF-GSF) has converged
    gps_yaw_rad: float  # its estimate (nan while not valid)
    gps_vel_resets: int  # velocity reset to a persistently gated GPS velocity
    last_yaw_reset: str  # "source (reason)" of the last yaw reset
    nis_gps_pos: float
    nis_gps_vel: float
    nis_mag: float
    nis_gravity: float
    nis_zupt: float


# The accelerometer-bias prior of a calibrated accelerometer (``companion calibrate imu``:
# six or more poses, accepted with a bias 1-sigma <= 0.03 m/s^2): what the fit leaves is
# mostly the temperature drift of the zero-g level, about +-35 mg for x and y over
# -40..85 degC (PS-MPU-9150A 6.2), 0.28 mg/degC: 0.055 m/s^2 over a 20 degC swing. The
# uncalibrated prior (EkfSettings.init_accel_bias_std_m_s2, 0.2 m/s^2) lets the tilt leak
# into a horizontal bias that nothing without GPS observes apart from it: on BROAD
# (calibrated IMUs) every rest moved ba_h through the ZARU/ZUPT cross-covariances (trial
# 14: 0.15 m/s^2, 0.9 deg of tilt at rest where the raw accelerometer is 0.2 deg off).
CALIBRATED_ACCEL_BIAS_STD_M_S2 = 0.05


def calibrated_accel_ekf(base: EkfSettings | None = None) -> EkfSettings:
    """``base`` (default ``EkfSettings()``) with the calibrated accelerometer's bias prior."""
    return dataclasses.replace(base or EkfSettings(), init_accel_bias_std_m_s2=CALIBRATED_ACCEL_BIAS_STD_M_S2)


class _Persistence:
    """How long a condition (an aiding rejected, two estimates disagreeing) has held
    without a break: each recovery trigger of the reset policy ("rejected for too long")
    is one of these. ``lasted`` marks the condition at ``t_ns`` and says whether it has
    held for ``hold_s`` (it then starts over); ``clear`` ends the run."""

    __slots__ = ("t0_ns",)

    def __init__(self) -> None:
        self.t0_ns: int | None = None

    def clear(self) -> None:
        self.t0_ns = None

    def lasted(self, t_ns: int, hold_s: float) -> bool:
        if self.t0_ns is None:
            self.t0_ns = t_ns
            return False
        if (t_ns - self.t0_ns) * _NS < hold_s:
            return False
        self.t0_ns = None
        return True


class _RestDetector:
    """Variances of the gyro axes, of |a| and of the accelerometer axes over a sliding time
    window (running sums). The axes matter: a horizontal translation at constant attitude
    hardly changes |a| (``|a| ~ g + a_h^2 / 2g``), but it moves the horizontal axes (VQF's
    rest detection tests the accelerometer vector, not its norm)."""

    def __init__(self, window_s: float) -> None:
        self._win_ns = int(window_s * 1e9)
        self.clear()

    def clear(self) -> None:
        self._buf: deque = deque()
        self._s = [0.0] * 7
        self._s2 = [0.0] * 7

    def add(self, t_ns: int, gx: float, gy: float, gz: float, an: float, a: tuple) -> None:
        x = (gx, gy, gz, an, a[0], a[1], a[2])
        buf = self._buf
        buf.append((t_ns, x))
        s, s2 = self._s, self._s2
        # the 7 running sums written out (a loop over range(7) cost twice as much per sample)
        ax, ay, az = x[4], x[5], x[6]
        s[0] += gx; s[1] += gy; s[2] += gz; s[3] += an; s[4] += ax; s[5] += ay; s[6] += az  # noqa: E702
        s2[0] += gx * gx; s2[1] += gy * gy; s2[2] += gz * gz; s2[3] += an * an  # noqa: E702
        s2[4] += ax * ax; s2[5] += ay * ay; s2[6] += az * az  # noqa: E702
        lim = t_ns - self._win_ns
        while buf[0][0] < lim:
            y0, y1, y2, y3, y4, y5, y6 = buf.popleft()[1]
            s[0] -= y0; s[1] -= y1; s[2] -= y2; s[3] -= y3; s[4] -= y4; s[5] -= y5; s[6] -= y6  # noqa: E702
            s2[0] -= y0 * y0; s2[1] -= y1 * y1; s2[2] -= y2 * y2; s2[3] -= y3 * y3  # noqa: E702
            s2[4] -= y4 * y4; s2[5] -= y5 * y5; s2[6] -= y6 * y6  # noqa: E702

    def stats(self) -> tuple[float, float, float, tuple[float, float, float], float, float] | None:
        """(max gyro axis std, |a| std, max accel axis std, mean gyro, mean |a|, span s) or
        None if too short."""
        buf = self._buf
        n = len(buf)
        if n < 5:
            return None
        s, s2 = self._s, self._s2
        # the seven variances written out (a list comprehension and max over slices cost
        # twice as much per sample); the same operations in the same order
        m0, m1, m2, m3, m4, m5, m6 = s[0] / n, s[1] / n, s[2] / n, s[3] / n, s[4] / n, s[5] / n, s[6] / n
        v0 = max(0.0, s2[0] / n - m0 ** 2)
        v1 = max(0.0, s2[1] / n - m1 ** 2)
        v2 = max(0.0, s2[2] / n - m2 ** 2)
        v3 = max(0.0, s2[3] / n - m3 ** 2)
        v4 = max(0.0, s2[4] / n - m4 ** 2)
        v5 = max(0.0, s2[5] / n - m5 ** 2)
        v6 = max(0.0, s2[6] / n - m6 ** 2)
        return (
            math.sqrt(max(v0, v1, v2)),
            math.sqrt(v3),
            math.sqrt(max(v4, v5, v6)),
            (m0, m1, m2),
            m3,
            (buf[-1][0] - buf[0][0]) * _NS,
        )


class RobustNavigator(MagFusion, GpsFusion, NavigatorCounters):
    """GPS/INS error-state EKF navigator (profile "robust"); API of ``PaperNavigator``."""

    def __init__(self, settings: RobustSettings | None = None, *, core: str = "auto") -> None:
        """``core``: the filters' hot kernels compiled (``"compiled"``), in the Python
        reference (``"reference"``) or compiled where built (``"auto"``): ``fusion.navcore``."""
        self.settings = settings or RobustSettings()
        s = self.settings
        ekf_settings = s.ekf
        if s.nonholonomic_std_m_s is not None and s.nonholonomic_mount_states and not ekf_settings.mount_states:
            ekf_settings = dataclasses.replace(ekf_settings, mount_states=True)
        self.ekf = ErrorStateEkf(ekf_settings, core=core)
        self.core = self.ekf.core
        self.ekf.nhc_angle_var = s.nonholonomic_angle_std_rad**2
        self._g = s.gravity_m_s2 if s.gravity_m_s2 is not None else normal_gravity_m_s2(_PROVISIONAL_LAT_DEG, 0.0)
        self.ekf.g = self._g
        self._gate_pos = {k: chi2_ppf(s.gps_gate_prob, k) for k in (2, 3)}
        self._gate_mag = chi2_ppf(s.mag_gate_prob, 1)
        self._cos_tilt_recovery = math.cos(s.tilt_recovery_rad)
        self._gate_grav = chi2_ppf(s.gravity_gate_prob, 3)
        self._delay_ns = int(round(s.delay_s * 1e9))
        self._latency_ns = int(round(s.gps_latency_s * 1e9))
        self._calibrator = RestCalibrator(CalibrationSettings(duration_s=s.calibration_s, method="mean"))
        self._cal: ImuCalibration | None = None
        self._rest = _RestDetector(s.rest_window_s)
        # delayed-horizon buffers
        self._buf: deque = deque()  # (t_ns, accel tuple, gyro tuple) not yet fused
        self._events: list = []  # heap of (t_meas_ns, seq, kind, payload)
        self._seq = 0
        self._t_in_ns: int | None = None  # newest accepted IMU sample
        self._t_first_ns: int | None = None
        self._t_filt_ns: int | None = None  # the EKF's (delayed) time
        self._last_gyro = (0.0, 0.0, 0.0)  # raw, newest sample
        self._last_accel_filt = (0.0, 0.0, -self._g)
        self._w_filt = (0.0, 0.0, 0.0)  # raw gyro at the filter horizon
        # state flags
        self._att_needs_init = False
        self._navigating = False
        self._origin: tuple[float, float, float] | None = None
        self._heading_source = "none"
        self._at_rest = False
        self._accel_rejected = False
        self._gps_gated = False
        self._t_last_zupt = self._t_last_grav = self._t_last_mag_upd = -(1 << 62)
        self._t_last_nhc = -(1 << 62)
        self._n_nhc_gated = 0
        # magnetometer reference
        self._mag_cal_sum = np.zeros(3)
        self._mag_cal_n = 0
        self._mag_ref_acc: list = []
        self.mag = MagDisturbance(s.mag_disturbance())  # reference field, disturbance state
        self._t_mag_judged_ns: int | None = None
        self._t_mag_in_ns: int | None = None
        # GPS
        self._t_pos_in_ns: int | None = None  # last accepted (ordered) fix arrival
        self._t_fused_ns: int | None = None  # arrival time of the last fused position fix
        self._pos_fix_type = int(GpsFixType.NO_FIX)
        self._fix_meta = FixMeta()
        self._pending_fix: GpsFix | None = None  # last fix seen while calibrating
        self._consec_rej = 0
        self._t_first_rej_ns: int | None = None
        # honest accuracy: the receiver's own variance at the last fused fix (per axis NED)
        # and diag P(position) right after it (``_honest_std``)
        self._floor_var = [0.0, 0.0, 0.0]
        self._p_at_fix = [0.0, 0.0, 0.0]
        # counters
        self._n_imu = self._n_rej = self._n_fix = self._n_fix_rej = self._n_resets = 0
        self._n_gaps = self._n_cal_restarts = self._n_mag = self._n_mag_rej = 0
        self._n_pos_gated = self._n_vel_gated = self._n_gps_resets = self._n_late = 0
        self._n_mag_gated = 0
        self._n_grav = self._n_grav_rej = self._n_zupt = self._n_zupt_gated = 0
        self._n_zupt_resets = 0
        self._zupt_gated = _Persistence()  # every ZUPT gated at rest
        self._n_tilt_resets = 0
        self._reset_reason = ""
        self._n_att_restarts = self._n_yaw_resets_gps = self._n_yaw_resets_mag = 0
        self._yaw_reset_reason = ""  # non-empty: the yaw is being recovered (why)
        self._last_yaw_reset = ""
        # GPS-velocity yaw estimator (EKF-GSF, ``fusion.yaw_gsf``), when enabled
        self._gsf = YawGsf(YawGsfSettings(), core=core) if s.yaw_gsf else None
        self._mag_rejected = _Persistence()  # mag yaw updates gated
        self._t_mag_disagree_ns: int | None = None  # mag vs GPS yaw estimator
        self._t_mag_agree_ns: int | None = None
        self._t_mag_verified_ns: int | None = None  # mag last agreed with a valid GPS estimate
        self._yaw_disagrees_gsf = _Persistence()  # state yaw vs GPS yaw estimator
        self._vel_rejected = _Persistence()  # GPS velocities gated
        self._mag_inconsistent = False
        self._n_mag_inconsistent = 0
        self._n_vel_resets = 0
        self._gps_vel_hist: deque = deque()  # (t_ns, vn, ve) of the newest fixes
        self._gps_acc_m_s2: float | None = None  # see _track_gps_accel
        # rotation-compensated low-pass of the bias-corrected specific force (body)
        self._f_lp: list[float] | None = None
        self._f_lp_t_s = 0.0  # time since the low-pass (re)started
        self._tilt_rejected = _Persistence()  # tilt updates gated (or far from the state's tilt)

    # ------------------------------------------------------------ status
    @property
    def phase(self) -> str:
        if self._cal is None:
            return "calibrating"
        return "navigating" if self._navigating else "waiting_gps"


    @property
    def health(self) -> RobustHealth:
        last = self.ekf.last

        def nis(k: str) -> float:
            r = last.get(k)
            return math.nan if r is None else r.nis

        return RobustHealth(
            at_rest=self._at_rest,
            accel_rejected=self._accel_rejected,
            mag_disturbed=self.mag.disturbed,
            gps_gated=self._gps_gated,
            heading_aligned=self._heading_source != "none",
            heading_source=self._heading_source,
            gps_pos_gated=self._n_pos_gated,
            gps_vel_gated=self._n_vel_gated,
            gps_consecutive_gated=self._consec_rej,
            gps_resets=self._n_gps_resets,
            gps_late=self._n_late,
            mag_gated=self._n_mag_gated,
            mag_disturbed_count=self.mag.status.disturbed_samples,
            gravity_updates=self._n_grav,
            gravity_rejected=self._n_grav_rej,
            zupt_updates=self._n_zupt,
            zupt_gated=self._n_zupt_gated,
            zupt_resets=self._n_zupt_resets,
            filter_resets=self._n_resets,
            tilt_resets=self._n_tilt_resets,
            last_reset_reason=self._reset_reason,
            attitude_restarts=self._n_att_restarts,
            yaw_resets_gps=self._n_yaw_resets_gps,
            yaw_resets_mag=self._n_yaw_resets_mag,
            yaw_recovering=bool(self._yaw_reset_reason),
            mag_inconsistent=self._mag_inconsistent,
            mag_inconsistent_count=self._n_mag_inconsistent,
            mag_disturbance=self.mag.status.reason if self.mag.status.disturbed else "",
            mag_heading_step_deg=self.mag.status.heading_step_deg,
            mag_new_fields=self.mag.status.new_fields,
            gps_yaw_valid=self._gsf_heading() is not None,
            gps_yaw_rad=self._gsf.yaw_rad if self._gsf_heading() is not None else math.nan,
            gps_vel_resets=self._n_vel_resets,
            last_yaw_reset=self._last_yaw_reset,
            nis_gps_pos=nis("gps_pos"),
            nis_gps_vel=nis("gps_vel"),
            nis_mag=nis("mag_yaw"),
            nis_gravity=nis("gravity"),
            nis_zupt=nis("zupt"),
        )

    # ------------------------------------------------------------ inputs
    def on_imu(self, t_mono_ns: int, accel_body_m_s2: np.ndarray, gyro_body_rad_s: np.ndarray) -> None:
        """One IMU sample, body FRD: specific force (m/s^2) and angular rate (rad/s)."""
        ax, ay, az = float(accel_body_m_s2[0]), float(accel_body_m_s2[1]), float(accel_body_m_s2[2])
        gx, gy, gz = float(gyro_body_rad_s[0]), float(gyro_body_rad_s[1]), float(gyro_body_rad_s[2])
        isf = math.isfinite
        if not (isf(ax) and isf(ay) and isf(az) and isf(gx) and isf(gy) and isf(gz)) or (
            self._t_in_ns is not None and t_mono_ns <= self._t_in_ns
        ):
            self._n_rej += 1
            return
        self._n_imu += 1
        self._t_in_ns = t_mono_ns
        if self._t_first_ns is None:
            self._t_first_ns = t_mono_ns
        self._last_gyro = (gx, gy, gz)
        buf = self._buf
        buf.append((t_mono_ns, (ax, ay, az), (gx, gy, gz)))
        lim = t_mono_ns - self._delay_ns
        while buf and buf[0][0] <= lim:
            self._process_imu(*buf.popleft())

    def on_mag(self, t_mono_ns: int, mag_body_ut: np.ndarray) -> None:
        """One magnetometer sample, body FRD, microtesla (before the eq 6 iron correction)."""
        m = np.asarray(mag_body_ut, dtype=float)
        if m.shape != (3,) or not np.all(np.isfinite(m)) or (
            self._t_mag_in_ns is not None and t_mono_ns <= self._t_mag_in_ns
        ):
            self._n_mag_rej += 1
            return
        self._n_mag += 1
        self._t_mag_in_ns = t_mono_ns
        if not self.settings.use_mag:
            return
        self._push(t_mono_ns, "mag", correct_mag_iron(m, self.settings.mag_iron))

    def on_gps(self, fix: GpsFix) -> None:
        """One GPS solution; fused at its measurement time (arrival - ``gps_latency_s``)."""
        if not self._fix_meta.observe(fix):
            self._n_fix_rej += 1  # stale: repeated (frozen receiver) or older than the last
            return
        if not fix.has_position:
            return
        if not position_fix_ok(fix, self._t_pos_in_ns):
            self._n_fix_rej += 1
            return
        self._track_gps_accel(fix)
        self._t_pos_in_ns = fix.t_mono_ns
        self._push(fix.t_mono_ns - self._latency_ns, "gps", fix)

    def _push(self, t_ns: int, kind: str, payload: object) -> None:
        self._seq += 1
        heapq.heappush(self._events, (t_ns, self._seq, kind, payload))
        # Already behind the filter horizon (or before any IMU): fuse now.
        if self._t_filt_ns is None or t_ns <= self._t_filt_ns:
            if kind == "gps" and self._t_filt_ns is not None and t_ns < self._t_filt_ns:
                self._n_late += 1
            self._fuse_due(self._t_filt_ns if self._t_filt_ns is not None else t_ns)

    # ------------------------------------------------------------ delayed horizon
    def _process_imu(self, t_ns: int, a: tuple, w: tuple) -> None:
        t_prev = self._t_filt_ns
        self._t_filt_ns = t_ns
        self._last_accel_filt = a
        self._w_filt = w
        s = self.settings
        if self._cal is None:
            self._calibrate(t_ns, a, w)
            self._fuse_due(t_ns)
            return
        if self._att_needs_init:
            self._init_attitude(a, w)
            self._fuse_due(t_ns)
            return
        ekf = self.ekf
        dt = 0.0 if t_prev is None else (t_ns - t_prev) * _NS
        if dt > s.max_imu_gap_s:
            # Not integrated over an unknown interval: position coasts on the velocity,
            # the covariance grows as for a 1 m/s^2 unknown acceleration.
            self._n_gaps += 1
            self._f_lp = None
            ekf.flush_covariance()
            for i in range(3):
                ekf.p[i] += ekf.v[i] * dt
            ekf.P[0:3, 3:6] += ekf.P[3:6, 3:6] * dt
            ekf.P[3:6, 0:3] = ekf.P[0:3, 3:6].T
            ekf.inflate(IP, ekf.P[3, 3] * dt * dt + (0.5 * dt * dt) ** 2)
            ekf.inflate(IV, dt * dt)
            self._restart_attitude(a, "imu gap")
            self._rest.clear()
        elif dt > 0.0:
            ekf.predict(w, a, dt)
            if self._gsf is not None:
                bg, ba = ekf.bg, ekf.ba
                self._gsf.predict(
                    dt, ((w[0] - bg[0]) * dt, (w[1] - bg[1]) * dt, (w[2] - bg[2]) * dt),
                    ((a[0] - ba[0]) * dt, (a[1] - ba[1]) * dt, (a[2] - ba[2]) * dt),
                )
            self._aiding(t_ns, a, w, dt)
        if not ekf.is_healthy():
            self._reset_filter("non-finite or exploded state")
            return
        self._fuse_due(t_ns)

    def _lowpass_accel(self, f: tuple, w: tuple, dt: float) -> list[float]:
        """First-order low-pass of the specific force with a time constant ``accel_lp_tau_s``
        in an inertial frame (VQF sec. 3.2: the accelerometer is filtered in the frame of the
        gyro-only strapdown integration, so rotation does not smear it), kept in the body
        frame: the filter state is rotated with the bias-corrected rate (``v' = -w x v``)
        before each step. Translational accelerations of a body that does not keep going
        average out; gravity stays."""
        lp = self._f_lp
        if lp is None:
            self._f_lp = lp = [f[0], f[1], f[2]]
            self._f_lp_t_s = 0.0
            return lp
        # exact rotation of the (inertially fixed) vector by -w dt (Rodrigues), so the
        # norm is kept at high rates (a first-order step grows it by (w dt)^2 / 2 per step)
        tx, ty, tz = -w[0] * dt, -w[1] * dt, -w[2] * dt
        vx, vy, vz = lp
        ang = math.sqrt(tx * tx + ty * ty + tz * tz)
        if ang > 1e-12:
            sa, ca = math.sin(ang) / ang, (1.0 - math.cos(ang)) / (ang * ang)
            cx, cy, cz = ty * vz - tz * vy, tz * vx - tx * vz, tx * vy - ty * vx  # t x v
            rx = vx + sa * cx + ca * (ty * cz - tz * cy)
            ry = vy + sa * cy + ca * (tz * cx - tx * cz)
            rz = vz + sa * cz + ca * (tx * cy - ty * cx)
        else:
            rx, ry, rz = vx, vy, vz
        # start-up as VQF's filterVec: the running mean until tau has elapsed, then the filter
        self._f_lp_t_s += dt
        k = min(1.0, dt / min(self.settings.accel_lp_tau_s, self._f_lp_t_s))
        lp[0] = rx + k * (f[0] - rx)
        lp[1] = ry + k * (f[1] - ry)
        lp[2] = rz + k * (f[2] - rz)
        return lp

    def _aiding(self, t_ns: int, a: tuple, w: tuple, dt: float) -> None:
        s = self.settings
        ekf = self.ekf
        bg = ekf.bg
        ba = ekf.ba
        fx, fy, fz = a[0] - ba[0], a[1] - ba[1], a[2] - ba[2]
        fnorm = math.sqrt(fx * fx + fy * fy + fz * fz)
        flp = self._lowpass_accel((fx, fy, fz), (w[0] - bg[0], w[1] - bg[1], w[2] - bg[2]), dt)
        flp_norm = math.sqrt(flp[0] * flp[0] + flp[1] * flp[1] + flp[2] * flp[2])
        self._rest.add(t_ns, w[0], w[1], w[2], fnorm, a)
        st = self._rest.stats()
        at_rest = False
        if st is not None and st[5] >= 0.8 * s.rest_window_s:
            gstd, astd, astd_axes, gmean, amean, _ = st
            unaided = not self._navigating
            if unaided and not s.rest_speed_check_unaided:
                # without GPS the filter's speed is unobservable: the accelerometer axes
                # stand in for the speed test (a translation at constant attitude)
                astd = max(astd, astd_axes)
            wm = math.sqrt((gmean[0] - bg[0]) ** 2 + (gmean[1] - bg[1]) ** 2 + (gmean[2] - bg[2]) ** 2)
            speed = math.sqrt(ekf.v[0] ** 2 + ekf.v[1] ** 2 + ekf.v[2] ** 2)
            at_rest = (
                gstd < s.rest_gyro_std_rad_s
                and astd < s.rest_accel_std_m_s2
                and wm < s.rest_gyro_max_rad_s
                and abs(amean - self._g) < s.accel_reject_m_s2
                and (speed < s.rest_max_speed_m_s or (unaided and not s.rest_speed_check_unaided))
            )
        if at_rest and not self._at_rest and not self._navigating:
            # A stop after unaided motion: the filter's velocity is what the weak v = 0
            # pseudo-measurement left of a real translation, not the integral of tilt and
            # accelerometer-bias errors that its covariance says. Restart it at zero
            # (decorrelated) instead of letting the first ZUPT "explain" it as tilt / ba.
            ekf.reset_velocity((0.0, 0.0, 0.0), (s.zupt_std_m_s**2,) * 3)
        self._at_rest = at_rest
        if not at_rest:
            self._zupt_gated.clear()  # a run of gated ZUPTs must be continuous
        if at_rest and (t_ns - self._t_last_zupt) * _NS >= s.zupt_interval_s:
            self._t_last_zupt = t_ns
            r = ekf.fuse_zero_velocity(s.zupt_std_m_s**2, self._gate_pos[3])
            if r.accepted:
                self._n_zupt += 1
                self._zupt_gated.clear()
            else:
                self._n_zupt_gated += 1
                if self._zupt_gated.lasted(t_ns, s.zupt_reset_s):
                    # the velocity is wrong and over-confident (a tilt error integrated
                    # while the ZUPT could not pull it back), not the rest detection:
                    # zero, decorrelated, at the ZUPT's variance (the GPS reset policy's
                    # analogue)
                    ekf.reset_velocity((0.0, 0.0, 0.0), (s.zupt_std_m_s**2,) * 3)
                    self._n_zupt_resets += 1
            ekf.fuse_zero_rate(w, s.zaru_std_rad_s**2, self._gate_grav)
        # Non-holonomic constraint (ground vehicles, optional).
        if (
            s.nonholonomic_std_m_s is not None
            and self._navigating
            and self._heading_source != "none"
            and (t_ns - self._t_last_nhc) * _NS >= s.nonholonomic_interval_s
        ):
            self._t_last_nhc = t_ns
            if not ekf.fuse_nonholonomic(s.nonholonomic_std_m_s**2, self._gate_pos[2]).accepted:
                self._n_nhc_gated += 1
        # Accelerometer tilt update. Without velocity aiding (waiting_gps) from the
        # low-passed specific force once the low-pass has settled (run for its time
        # constant; before, its output is a short mean, no better than the sample);
        # navigating, per sample (GPS velocity observes the tilt, and a low-pass would
        # lag a vehicle's manoeuvres).
        lp_tilt = not self._navigating and self._f_lp_t_s >= s.accel_lp_tau_s
        self._accel_rejected = abs((flp_norm if lp_tilt else fnorm) - self._g) > s.accel_reject_m_s2
        if (t_ns - self._t_last_grav) * _NS >= s.gravity_update_interval_s:
            aided = self._navigating and self._heading_source != "none"
            dead = self._is_dead_reckoning(t_ns)
            use = (
                not self._navigating  # attitude-only: the accelerometer is the tilt sensor
                or at_rest
                or (not aided and dead)  # GPS but no heading yet: GPS corrects p, v only
                or (s.gravity_when_aided and not dead)
                or (s.gravity_in_dead_reckoning and dead)
            )
            if not use:
                self._tilt_rejected.clear()  # a run of gated updates must be continuous
            else:
                self._t_last_grav = t_ns
                if self._accel_rejected:
                    self._n_grav_rej += 1
                    self._tilt_rejected.clear()  # accelerating: the gate is not to blame
                else:
                    z = (flp[0] + ba[0], flp[1] + ba[1], flp[2] + ba[2]) if lp_tilt else a
                    # where the accelerometer is the tilt sensor (no GPS, or at rest), an
                    # update that passes the gate can still be far from the state's tilt
                    far = (not self._navigating or at_rest) and self._tilt_far(flp if lp_tilt else (fx, fy, fz))
                    r = ekf.fuse_gravity(
                        z, s.gravity_std_m_s2**2, self._gate_grav,
                        correct_accel_bias=not lp_tilt or s.unaided_gravity_corrects_accel_bias,
                    )  # fmt: skip
                    if r.accepted:
                        self._n_grav += 1
                    else:
                        self._n_grav_rej += 1
                    if r.accepted and not far:
                        self._tilt_rejected.clear()
                    else:
                        self._gravity_recovery(t_ns, flp)
            if not self._navigating and (t_ns - self._t_last_zupt) * _NS >= max(s.zupt_interval_s, 0.05):
                self._t_last_zupt = t_ns
                ekf.fuse_pseudo_velocity(s.unaided_vel_std_m_s**2, s.unaided_vel_corrects_attitude)

    def _tilt_far(self, f: tuple[float, float, float] | list[float]) -> bool:
        """The bias-corrected specific force ``f`` points more than ``tilt_recovery_rad``
        away from the state's "up" (``-R^T (0, 0, 1)``, the model ``fuse_gravity`` uses)."""
        n = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if n <= 0.0:
            return False
        rot = rotmat_from_quat(*self.ekf.q)
        cos_up = -(f[0] * rot[6] + f[1] * rot[7] + f[2] * rot[8]) / n
        return cos_up < self._cos_tilt_recovery

    def _gravity_recovery(self, t_ns: int, flp: list[float]) -> None:
        """Gravity updates gated by their NIS, or (no GPS, or at rest) passing it but more
        than ``tilt_recovery_rad`` from the state's tilt (``_tilt_far``), while ``|a_lp| ~
        g`` (the accelerometer looks like gravity, the filter's tilt disagrees) for
        ``gravity_recovery_s``: the tilt is wrong and over-confident, not the accelerometer.
        A tilt inside the gate is corrected only as fast as its covariance lets it (10 deg
        off with a settled covariance: still 7.8 deg after 20 s). Re-align as at the start
        (``_finish_calibration``): level from the low-passed accelerometer as measured
        (``flp + ba``), restart the tilt covariance at ``tilt_reset_std_rad`` and the
        accelerometer bias along gravity only, at its initial std (what it learned beside
        the wrong tilt is suspect: at rest a tilt error and a horizontal bias are one
        unknown, 1.5 deg of a 15 deg error stayed in ``ba`` otherwise)
        (``health.tilt_resets``), the gravity analogue of the GPS reset policy."""
        f2 = flp[0] * flp[0] + flp[1] * flp[1] + flp[2] * flp[2]
        if abs(math.sqrt(f2) - self._g) > self.settings.accel_reject_m_s2:
            self._tilt_rejected.clear()  # the low-passed |a| is not gravity: no re-level
            return
        if not self._tilt_rejected.lasted(t_ns, self.settings.gravity_recovery_s):
            return
        ba = self.ekf.ba
        raw = np.array([flp[0] + ba[0], flp[1] + ba[1], flp[2] + ba[2]])
        roll, pitch = roll_pitch_from_accel(raw)
        fn = float(np.linalg.norm(raw))
        if math.isfinite(roll) and math.isfinite(pitch) and fn > 0.0:
            self.ekf.reset_tilt(roll, pitch, self.settings.tilt_reset_std_rad**2)
            ba_up = raw / fn * (fn - self._g)  # as _finish_calibration: along gravity only
            self.ekf.reset_accel_bias(tuple(float(x) for x in ba_up),
                                      self.settings.ekf.init_accel_bias_std_m_s2**2)
            self._n_tilt_resets += 1

    def _fuse_due(self, t_ns: int) -> None:
        ev = self._events
        while ev and ev[0][0] <= t_ns:
            t_meas, _, kind, payload = heapq.heappop(ev)
            if kind == "mag":
                self._fuse_mag(t_meas, payload)
            else:
                self._fuse_gps(t_meas, payload)

    # ------------------------------------------------------------ calibration
    def _calibrate(self, t_ns: int, a: tuple, w: tuple) -> None:
        s = self.settings
        c = self._calibrator
        c.add(t_ns, a, w)
        self._rest.add(t_ns, w[0], w[1], w[2], math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]), a)
        if c.done:
            cal = c.result(None)
            norm_err = abs(float(np.linalg.norm(c.mean_accel_m_s2)) - self._g)
            if (
                max(cal.gyro_std_rad_s) > s.calibration_max_gyro_std_rad_s
                or max(cal.accel_std_m_s2) > s.calibration_max_accel_std_m_s2
                or max(abs(b) for b in cal.gyro_bias_rad_s) > s.calibration_max_gyro_bias_rad_s
                or norm_err > s.calibration_max_accel_norm_error_m_s2
            ):
                self._n_cal_restarts += 1
                c.reset()
                self._mag_cal_sum[:] = 0.0
                self._mag_cal_n = 0
            else:
                self._finish_calibration(cal, c.mean_accel_m_s2, moving=False)
                return
        if self._t_first_ns is not None and (t_ns - self._t_first_ns) * _NS > s.calibration_timeout_s:
            # No rest window in time: start moving, gyro bias 0 with a wide prior.
            mean_a = c.mean_accel_m_s2 if c.sample_count >= 2 else np.asarray(a, float)
            cal = ImuCalibration(
                gyro_bias_rad_s=(0.0, 0.0, 0.0),
                accel_bias_m_s2=(0.0, 0.0, 0.0),
                sample_count=c.sample_count,
                gyro_std_rad_s=(math.nan,) * 3,
                accel_std_m_s2=(math.nan,) * 3,
                duration_s=c.elapsed_s,
                gravity_m_s2=self._g,
                method="none (moving start)",
            )
            self._finish_calibration(cal, mean_a, moving=True)

    def _finish_calibration(self, cal: ImuCalibration, mean_a: np.ndarray, moving: bool) -> None:
        s = self.settings
        self._cal = cal
        fn = float(np.linalg.norm(mean_a))
        roll, pitch = roll_pitch_from_accel(mean_a)
        yaw = 0.0
        q = euler_to_quat(roll, pitch, 0.0)
        # accel bias along gravity only (a tilt is not a bias here: we level instead):
        # at rest f = R^T (0, 0, -g) + ba, so ba = u (|f| - g) with u = f / |f| ("up", body)
        up = np.asarray(mean_a, float) / fn if fn > 0 else np.array([0.0, 0.0, -1.0])
        ba = tuple(float(x) for x in (up * (fn - self._g)))
        if moving:
            ba = (0.0, 0.0, 0.0)
        bgs = s.ekf.init_gyro_bias_std_rad_s * (10.0 if moving else 1.0)
        self.ekf.reset(q=tuple(q), bg=cal.gyro_bias_rad_s, ba=ba, gyro_bias_std_rad_s=bgs)
        self._f_lp = None  # restarts (running mean) with the first filtered sample
        self._tilt_rejected.clear()
        if self._mag_cal_n > 0:
            m = self._mag_cal_sum / self._mag_cal_n
            self._learn_mag_ref([m])
            h = true_heading_rad(m, roll, pitch, s.declination_deg, s.quadrant)
            if math.isfinite(h):
                yaw = h
                self._reset_yaw(yaw, s.mag_yaw_std_rad**2)
                self._heading_source = "mag"
        if moving:
            self._rest.clear()
        if self._pending_fix is not None and not moving:
            fix, self._pending_fix = self._pending_fix, None
            self._fuse_gps(self._t_filt_ns or fix.t_mono_ns, fix, at_rest=True)

    def _init_attitude(self, a: tuple, w: tuple) -> None:
        """After a filter reset: level from this sample, yaw re-acquired by the aiding."""
        roll, pitch = roll_pitch_from_accel(a)
        if not (math.isfinite(roll) and math.isfinite(pitch)):
            roll = pitch = 0.0
        bg = self._cal.gyro_bias_rad_s if self._cal is not None else (0.0, 0.0, 0.0)
        self.ekf.reset(q=tuple(euler_to_quat(roll, pitch, 0.0)), bg=bg)
        self._gsf_restart()
        self._f_lp = None
        self._tilt_rejected.clear()
        self._att_needs_init = False
        self._heading_source = "none"
        self._rest.clear()

    def _restart_attitude(self, a: tuple, reason: str) -> None:
        """The attitude after an IMU gap is unknown (the body kept turning while nothing was
        integrated): it is never left at its value from before the gap. Tilt from this
        accelerometer sample when ||f| - g| says it is not accelerating (else the old tilt,
        with its uncertainty reset); yaw re-acquired by the next heading source
        (magnetometer, then the GPS yaw estimator or course), counted as a yaw reset. The
        attitude block of P is decorrelated and re-initialised (PX4 EKF2 does the same on
        a yaw reset: ``resetQuatStateYaw`` clears the yaw covariance)."""
        s = self.settings
        ekf = self.ekf
        ba = ekf.ba
        f = (a[0] - ba[0], a[1] - ba[1], a[2] - ba[2])
        roll, pitch, yaw = quat_to_euler(np.array(ekf.q))
        # |f| ~ g misses a horizontal acceleration (a 4 m/s^2 corner changes |f| by 0.8):
        # the GPS velocity tells whether the vehicle accelerates; if so, keep the old tilt
        quiet = self._gps_acc_m_s2 is None or self._gps_acc_m_s2 < s.restart_max_gps_accel_m_s2
        if quiet and abs(math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) - self._g) < s.accel_reject_m_s2:
            roll, pitch = roll_pitch_from_accel(f)
        ekf.flush_covariance()
        ekf.q = [float(x) for x in euler_to_quat(roll, pitch, yaw)]
        sl = slice(ITH, ITH + 3)
        ekf.P[sl, :] = 0.0
        ekf.P[:, sl] = 0.0
        tilt_var = s.ekf.init_tilt_std_rad**2
        ekf.P[ITH, ITH] = ekf.P[ITH + 1, ITH + 1] = tilt_var
        ekf.P[ITH + 2, ITH + 2] = s.ekf.init_yaw_std_rad**2
        self._f_lp = None  # the tilt low-pass restarts too (it missed the gap)
        self._tilt_rejected.clear()
        self._n_att_restarts += 1
        self._heading_lost(reason)
        self._gsf_restart()  # its attitude bank missed the gap as well

    def _heading_lost(self, reason: str) -> None:
        """The yaw is no longer trusted: no heading is reported until a source sets it again
        (that reset is counted by source, ``_heading_set``)."""
        self._heading_source = "none"
        self._yaw_reset_reason = reason
        self.mag.forget_heading()  # the field's NED direction is relative to the lost yaw

    def _heading_set(self, source: str) -> None:
        """A heading source set the yaw (``ekf.reset_yaw`` done by the caller). A set that
        ends a recovery (after an IMU gap or persistent rejections) is a yaw reset."""
        self._heading_source = source
        if self._yaw_reset_reason:
            if source == "mag":
                self._n_yaw_resets_mag += 1
            else:
                self._n_yaw_resets_gps += 1
            self._last_yaw_reset = f"{source} ({self._yaw_reset_reason})"
            self._yaw_reset_reason = ""

    def _reported_yaw_std(self, p_std: float, t_ns: int, yaw_rad: float) -> float:
        """The yaw 1-sigma reported (``NavEstimate.yaw_std_rad``, and so ``heading_valid``):
        the filter's, combined with ``mag_unverified_yaw_std_rad`` while the heading rests
        on a magnetometer that the GPS yaw estimator has not confirmed for
        ``mag_verified_hold_s`` (never, for a vehicle that has not yet driven a curve), and
        at least the distance to a converged GPS yaw estimate over ``yaw_gsf_cover_sigma``.
        docs/robust.md "Heading"."""
        s = self.settings
        std = p_std
        if self._heading_source == "mag":
            t_ok = self._t_mag_verified_ns
            if t_ok is None or (t_ns - t_ok) * _NS > s.mag_verified_hold_s:
                std = math.sqrt(p_std * p_std + s.mag_unverified_yaw_std_rad**2)
        gsf = self._gsf_heading()
        if gsf is not None:
            std = max(std, abs(wrap_pi(yaw_rad - gsf[0])) / s.yaw_gsf_cover_sigma)
        elif s.use_mag:
            # the magnetometer's heading stepped away while its norm and dip stayed as
            # learned: a magnet, or this yaw is wrong; nothing tells which (fusion.mag_control)
            std = max(std, self.mag.ambiguous_rad() / s.yaw_gsf_cover_sigma)
        return std

    def reported_yaw_std_rad(self) -> float:
        """The yaw 1-sigma as reported (``NavEstimate.yaw_std_rad``), in any phase after
        calibration (attitude-only use, tests); inf before."""
        if self._cal is None or self._t_filt_ns is None:
            return math.inf
        return self._reported_yaw_std(self.ekf.yaw_std_rad(), self._t_filt_ns, self.ekf.yaw_rad)

    def _honest_std(self, v: list, q: list, P: np.ndarray) -> tuple[tuple, tuple]:
        """Reported position and velocity 1-sigma (NED): the filter's sqrt(diag P), but
        never below the receiver's own accuracy at the last fused fix plus what P has
        grown since (dead reckoning), plus the latency uncertainty times |v| (position)
        and |a| (velocity). docs/robust.md "Honest accuracy"."""
        s = self.settings
        sl = s.gps_latency_std_s
        a = self._accel_ned_now(q)
        pos, vel = [], []
        for i in range(3):
            pii = float(P[i, i])
            var = max(pii, self._floor_var[i] + max(0.0, pii - self._p_at_fix[i]))
            pos.append(math.sqrt(max(0.0, var) + (sl * v[i]) ** 2))
            vii = float(P[3 + i, 3 + i])
            vel.append(math.sqrt(max(0.0, vii) + (sl * a[i]) ** 2))
        return (pos[0], pos[1], pos[2]), (vel[0], vel[1], vel[2])

    def _accel_ned_now(self, q: list) -> tuple[float, float, float]:
        """Kinematic acceleration (NED) from the newest IMU sample and the bias estimate."""
        if self._buf:
            f = self._buf[-1][1]
        else:
            f = self._last_accel_filt
        ba = self.ekf.ba
        r = rotmat_from_quat(*q)
        fx, fy, fz = f[0] - ba[0], f[1] - ba[1], f[2] - ba[2]
        return (
            r[0] * fx + r[1] * fy + r[2] * fz,
            r[3] * fx + r[4] * fy + r[5] * fz,
            r[6] * fx + r[7] * fy + r[8] * fz + self.ekf.g,
        )

    # ------------------------------------------------------------ resets
    def _reset_filter(self, reason: str) -> None:
        """Keep the calibration and the NED origin; restart the EKF (attitude from the next
        accelerometer sample, position from the next fix)."""
        self._n_resets += 1
        self._reset_reason = reason
        if self._gsf is not None:
            self._gsf.reset()
        self._att_needs_init = True
        self._navigating = False
        self._heading_source = "none"
        self._consec_rej = 0
        self._t_first_rej_ns = None
        self._rest.clear()

    def _is_dead_reckoning(self, t_ns: int) -> bool:
        t = self._t_fused_ns
        return t is None or (t_ns - t) * _NS > self.settings.gps_timeout_s

    # ------------------------------------------------------------ output
    def _predict_output(self) -> tuple[list, list, list, tuple]:
        """Nominal state forward-integrated from the delayed horizon to the newest sample."""
        ekf = self.ekf
        p, v, q = list(ekf.p), list(ekf.v), list(ekf.q)
        bg, ba = ekf.bg, ekf.ba
        t = self._t_filt_ns
        step = ekf.integrate_nominal  # the filter's core: compiled where built
        for t_k, a, w in self._buf:
            if t is not None and t_k > t:
                dt = (t_k - t) * _NS
                if dt <= self.settings.max_imu_gap_s:
                    step(
                        p, v, q, w[0] - bg[0], w[1] - bg[1], w[2] - bg[2],
                        a[0] - ba[0], a[1] - ba[1], a[2] - ba[2], ekf.g, dt,
                    )  # fmt: skip
            t = t_k
        g = self._last_gyro
        rate = (g[0] - bg[0], g[1] - bg[1], g[2] - bg[2])
        return p, v, q, rate

    def attitude_wxyz(self) -> tuple[float, float, float, float] | None:
        """Output-predicted attitude (body FRD -> NED) in any phase after calibration, or
        None (for attitude-only use and benchmarks; ``estimate()`` needs a position)."""
        if self._cal is None or self._att_needs_init:
            return None
        _, _, q, _ = self._predict_output()
        if not all(math.isfinite(x) for x in q):
            return None
        return (q[0], q[1], q[2], q[3])

    def estimate(self) -> NavEstimate | None:
        """The current estimate, or None until calibrated and a first position fix is in.
        A pure query: it changes no state (resets and covariance batches happen in the
        step), so when the MAVLink schedule asks cannot change the filter's numbers."""
        if self.phase != "navigating" or self._att_needs_init or self._origin is None:
            return None
        s = self.settings
        ekf = self.ekf
        t = self._t_in_ns if self._t_in_ns is not None else 0
        p, v, q, rate = self._predict_output()
        P = ekf.covariance_now()  # a query: estimate() changes nothing (issue 12)
        o = self._origin
        lat, lon, h = ned_to_geodetic(p[0], p[1], p[2], o[0], o[1], o[2])
        roll, pitch, yaw = quat_to_euler(np.array(q))
        yaw = wrap_pi(yaw)
        pos_std, vel_std = self._honest_std(v, q, P)
        age_s = math.inf if self._t_fused_ns is None else (t - self._t_fused_ns) * _NS
        fix_type, dead = dead_reckoning_fix_type(
            self._pos_fix_type, age_s, s.gps_timeout_s, s.dead_reckoning_2d_s
        )
        meta = self._fix_meta
        sats, hdop, vdop = meta.quality_at(t, s.gps_timeout_s)  # 0/unknown: GPS lost
        yaw_std = self._reported_yaw_std(ekf.yaw_std_rad(P), t, yaw)
        tilt_std = max(ekf.std(ITH, P)[:2])
        vals = (lat, lon, h, *v, *q, roll, pitch, yaw, *rate, *pos_std, *vel_std, yaw_std)
        if not all(math.isfinite(x) for x in vals):
            # no estimate; the step resets a state that is not finite (is_healthy), so
            # when the reset happens does not depend on who asks and when
            return None
        return NavEstimate(
            t_mono_ns=int(t),
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=h,
            vel_ned_m_s=(v[0], v[1], v[2]),
            quat_wxyz=(q[0], q[1], q[2], q[3]),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            rate_body_rad_s=rate,
            pos_std_ned_m=pos_std,
            vel_std_ned_m_s=vel_std,
            fix_type=int(fix_type),
            satellites=sats,
            hdop=hdop,
            vdop=vdop,
            time_utc=meta.utc_at(t),
            heading_valid=(self._heading_source != "none" and not self._yaw_reset_reason
                           and yaw_std < s.heading_valid_max_std_rad),
            attitude_valid=tilt_std < math.radians(10.0),
            dead_reckoning=dead,
            profile="robust",
            yaw_std_rad=yaw_std,
        )

    def set_heading_max_std_deg(self, max_std_deg: float) -> None:
        """Replace the largest yaw 1-sigma at which the yaw is reported
        (``heading_valid_max_std_rad``; a ground station's FUS_HDG_MAX); validated like
        the settings. It changes what is reported, never the filter."""
        self.settings = dataclasses.replace(self.settings, heading_valid_max_std_rad=math.radians(float(max_std_deg)))

    def perturb_yaw(self, delta_rad: float) -> None:
        """Test hook (fault injection): turn the nominal attitude about the vertical by
        ``delta_rad`` without telling the covariance: a wrong state the filter must find
        and recover from by itself."""
        self.ekf.q = [float(x) for x in rotate_yaw(np.array(self.ekf.q), delta_rad)]

    # ------------------------------------------------------------ introspection
    @property
    def gyro_bias_rad_s(self) -> tuple[float, float, float]:
        b = self.ekf.bg
        return (b[0], b[1], b[2])

    @property
    def accel_bias_m_s2(self) -> tuple[float, float, float]:
        b = self.ekf.ba
        return (b[0], b[1], b[2])

    def covariance(self) -> np.ndarray:
        """A copy of the error-state covariance, 15x15 (order: p, v, theta, bg, ba), 17x17
        with the mount states (then + mount pitch, yaw)."""
        self.ekf.flush_covariance()
        return self.ekf.P.copy()


__all__ = ["RobustHealth", "RobustNavigator", "RobustSettings"]
