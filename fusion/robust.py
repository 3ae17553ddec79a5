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
from .gravity_control import GravityFusion, _RestDetector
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


class RobustNavigator(MagFusion, GpsFusion, GravityFusion, NavigatorCounters):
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
