"""The magnetometer as one aiding source: its reference field, disturbance detection,
heading updates and the resets it may cause (issue 17; PX4 EKF2 keeps one file per aiding
source, ``mag_control.cpp``, ``gps_control.cpp``, ...; this is ours for the magnetometer).

Two parts:

* ``MagDisturbance``: pure judgment of one field sample against a learned reference,
  after VQF's magnetic disturbance rejection (Laidig & Seel 2023, "VQF: Highly accurate
  IMU orientation estimation with bias estimation and magnetic disturbance rejection",
  Information Fusion 91, sec. 3.4; the parameter names in brackets are VQF's), with one
  addition, the heading test. No I/O, no clock: the time step comes with the sample.
* ``MagFusion``: the navigator's magnetometer methods (a mixin of ``RobustNavigator``,
  the way EKF2's ``Ekf`` class is split over files): reference learning, the yaw update,
  the GPS yaw estimator's arbitration, and the reset rule.

The disturbance model (docs/robust.md "Magnetic disturbances"). A disturbance adds a field
``d`` to the earth's ``B`` (47 uT in the simulator, 22 uT of it horizontal). What the
magnetometer can see of ``d``:

* **norm**: ``|B + d| - |B|``, up to ``|d|`` when ``d`` is along ``B``, almost nothing
  (``|d|^2 / 2|B|``) when it is perpendicular;
* **dip**: the angle of ``B + d`` to the horizontal;
* **heading**: a horizontal ``d`` perpendicular to magnetic north turns the tilt-
  compensated heading by ``atan(|d| / |B_h|)`` while changing the norm by 0.5 % and the
  dip by 0.6 deg for a 5 uT magnet: 12.8 deg of heading that no norm or dip test sees.
  The heading test catches it: the magnetometer's heading minus the state's yaw (the
  heading innovation) is compared with its own slowly learned value. An earth-fixed
  field keeps that difference while the body turns (the gyro turns the state's yaw by
  what the field turns in the body frame); a new field, or a body-fixed magnet, steps it.

A field is *disturbed* at once when the (low-passed, ``magCurrentTau``) norm, dip,
heading innovation or field vector in NED (``|R m - B_ref|``) leaves its tolerance, and
undisturbed again only after all of them have stayed inside for ``mag_min_undisturbed_s``
(``magMinUndisturbedTime``), with the field vector back near the reference frozen at the
onset: a magnet that swings the field through 20-64 uT has samples that pass, but never
for that long, and a body-fixed magnet keeps its departure at every attitude. While the
yaw is unknown (after an IMU gap) the vector is compared by its yaw-free parts and a
disturbance is not cleared. While
disturbed, the reference is frozen, the heading runs on the gyro alone (its variance
grows with the filter's gyro noise and bias uncertainty), and no rule may reset the yaw
to the magnetometer. The heading tolerance grows by ``mag_drift_sigma`` times the yaw
standard deviation gained since the disturbance began, so that a yaw that drifted on the
gyro meets the returning field inside it.

A *new* field (the sensor was moved next to steel for good) is accepted only after it has
stayed consistent, norm, dip and heading innovation, for ``mag_new_time_s``
(``magNewTime``) of rotation faster than ``mag_new_min_gyro_rad_s`` (``magNewMinGyr``): an
earth-fixed field keeps all three while the sensor turns; a magnet fixed to the body does
not (``B + R^T d`` changes with the attitude ``R``), so it never passes.

Ambiguity, handled honestly: a heading innovation that steps while the norm and dip stay
as learned is either a field change (a magnet) or a wrong yaw state (a corrupted
estimate). Nothing at rest tells them apart, so the reported yaw 1-sigma is at least the
step over ``yaw_gsf_cover_sigma`` meanwhile (``MagDisturbance.ambiguous_rad``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .ekf import rotmat_from_quat
from .frames import quat_to_euler, wrap_pi

_TAU = 2.0 * math.pi


def _wrap(a: float) -> float:
    """``wrap_pi`` for the per-sample hot path (C ``remainder``: [-pi, pi])."""
    return math.remainder(a, _TAU)
from .heading import true_heading_rad

_NS = 1e-9


@dataclass(frozen=True)
class MagDisturbanceSettings:
    """Thresholds of ``MagDisturbance`` (docs/robust.md "Magnetic disturbances" says where
    each value comes from)."""

    field_tolerance: float = 0.2  # relative |m| deviation from the reference (VQF magNormTh 0.1)
    dip_tolerance_rad: float = math.radians(10.0)  # VQF magDipTh
    heading_tolerance_rad: float = math.radians(10.0)  # heading innovation step (no VQF analogue)
    current_tau_s: float = 0.05  # low-pass of the current norm, dip, innovation (magCurrentTau)
    ref_tau_s: float = 20.0  # the reference follows an undisturbed field this slowly (magRefTau)
    # The heading innovation's and the field vector's references also forget with rotation:
    # a magnetometer's own heading error changes with the orientation (up to 17 deg on
    # BROAD's undisturbed slow rotations against a reference that forgets by time only).
    heading_ref_tau_s: float = 20.0
    heading_ref_angle_rad: float = math.radians(45.0)  # ... and by this much rotation
    heading_learn_s: float = 1.0  # a new innovation reference follows the current one this long
    # The field vector (NED, |R m - B_ref|, low-passed): disturbed beyond this fraction of
    # |B| whatever the attitude (BROAD's undisturbed trials: up to 5.5 uT of 44, p99 2.2-4.4)
    vector_tolerance: float = 0.14
    # Undisturbed again also needs the field vector back near the reference frozen at the
    # onset: within this fraction of the largest departure seen during the disturbance (or
    # readmit_min_ut). A magnet fixed to the body keeps its departure |d| at every attitude,
    # though its heading effect comes and goes as the body turns (10 uT: 24 deg across
    # north, 0 along it): it is not let in at a heading where it happens to be small.
    readmit_fraction: float = 0.5
    readmit_min_ut: float = 1.5
    min_undisturbed_s: float = 0.5  # undisturbed this long before trusted again (magMinUndisturbedTime)
    new_time_s: float = 20.0  # a new consistent field, rotating, accepted after (magNewTime)
    new_min_gyro_rad_s: float = math.radians(20.0)  # ... rotating at least this fast (magNewMinGyr)
    drift_sigma: float = 3.0  # heading tolerance + this x the yaw std gained while disturbed


@dataclass
class MagStatus:
    """The magnetometer's status record (PX4 EKF2's per-aid-source ``estimator_aid_source``)."""

    disturbed: bool = False
    reason: str = ""  # "norm" | "dip" | "heading" | "vector" | "" (the first test that failed)
    ref_norm_ut: float = math.nan
    ref_dip_deg: float = math.nan
    heading_step_deg: float = 0.0  # the heading innovation minus its learned value
    undisturbed_s: float = 0.0
    candidate_s: float = 0.0  # rotation time a new field has stayed consistent
    field_departure_ut: float = 0.0  # |R m - reference|, NED, low-passed
    disturbed_samples: int = 0
    new_fields: int = 0  # new reference fields accepted (magNewTime)


MAX_SAMPLE_GAP_FRACTION = 0.2  # one sample adds at most this x min_undisturbed_s


def _lp(x: float, y: float, k: float) -> float:
    return x + k * (y - x)


def _follow(v: list[float], cur: list[float], dt_s: float, gyro_norm_rad_s: float,
            s: "MagDisturbanceSettings", adopt_heading: bool) -> float:
    """Move a [norm, dip, innovation] reference ``v`` toward ``cur``: norm and dip at
    ``ref_tau_s``, the innovation also by rotation (``heading_ref_angle_rad``); an unknown
    innovation takes ``cur``'s when ``adopt_heading``. Returns that heading rate (the
    field vector's reference follows at it too)."""
    kr = min(1.0, dt_s / s.ref_tau_s)
    v[0] = _lp(v[0], cur[0], kr)
    v[1] = _lp(v[1], cur[1], kr)
    kh = min(1.0, dt_s / s.heading_ref_tau_s + gyro_norm_rad_s * dt_s / s.heading_ref_angle_rad)
    if math.isfinite(cur[2]):
        if math.isfinite(v[2]):
            v[2] = _wrap(v[2] + kh * _wrap(cur[2] - v[2]))
        elif adopt_heading:
            v[2] = cur[2]
    return kh


class MagDisturbance:
    """Reference field and disturbance state (module doc). Pure: feed ``judge`` the
    sample's norm, dip and heading innovation with its time step."""

    def __init__(self, settings: MagDisturbanceSettings | None = None) -> None:
        self.settings = settings or MagDisturbanceSettings()
        self.status = MagStatus()
        self.clear()

    def clear(self) -> None:
        """Forget the reference (a new start)."""
        self.ref: list[float] | None = None  # [norm uT, dip rad, innovation rad]
        self._cur: list[float] | None = None
        self._cand: list[float] | None = None
        self._cand_s = 0.0
        self._undisturbed_s = 0.0
        self.disturbed = False
        self._yaw_var_at_onset = 0.0
        self._step = 0.0
        self._norm_dip_ok = True
        self._h_learn_s = math.inf
        self._vn: list[float] | None = None  # low-passed field, NED (R m)
        self._vn_ref: list[float] | None = None  # ... its reference (follows while undisturbed)
        self._excess_ut = 0.0  # largest |vn - vn_ref| during this disturbance
        self._yaw_free = False  # the yaw is unknown: compare the vector's yaw-free parts
        st = self.status
        st.disturbed, st.reason, st.undisturbed_s, st.candidate_s = False, "", 0.0, 0.0

    @property
    def learned(self) -> bool:
        return self.ref is not None

    def learn(self, norm_ut: float, dip_rad: float) -> None:
        """Set the reference norm and dip (the innovation's reference is learned at the
        next sample judged with a known heading)."""
        self.ref = [float(norm_ut), float(dip_rad), math.nan]
        self._cur = None
        self._cand = None
        self._cand_s = 0.0
        self.disturbed = False
        self._undisturbed_s = self.settings.min_undisturbed_s
        self.status.ref_norm_ut = float(norm_ut)
        self.status.ref_dip_deg = math.degrees(dip_rad)

    def shift_heading(self, delta_rad: float) -> None:
        """The state's yaw was reset by ``delta_rad``: every heading innovation (state yaw
        subtracted) moves by ``-delta_rad``, and the field seen in NED (``R m``) turns by
        ``delta_rad`` about the vertical; the field did not change."""
        for v in (self.ref, self._cur, self._cand):
            if v is not None and math.isfinite(v[2]):
                v[2] = wrap_pi(v[2] - delta_rad)
        c, sn = math.cos(delta_rad), math.sin(delta_rad)
        for v in (self._vn, self._vn_ref):
            if v is not None:
                v[0], v[1] = c * v[0] - sn * v[1], sn * v[0] + c * v[1]

    def shift_declination(self, delta_rad: float) -> None:
        """The declination changed by ``delta_rad``: every magnetometer true heading, and
        so every heading innovation, moves by ``+delta_rad``; the field (``R m``) did not."""
        for v in (self.ref, self._cur, self._cand):
            if v is not None and math.isfinite(v[2]):
                v[2] = wrap_pi(v[2] + delta_rad)

    def forget_heading(self) -> None:
        """The state's yaw is unknown (``heading_source = "none"``): the innovation's
        reference is learned again after the next yaw set."""
        for v in (self.ref, self._cur, self._cand):
            if v is not None:
                v[2] = math.nan
        # the NED field's horizontal direction is relative to the yaw: until the heading is
        # known again, the field vector is compared by its yaw-free parts (horizontal
        # magnitude, vertical) against the reference kept; a disturbance stays one
        self._vn = None
        self._yaw_free = True

    def accept_heading(self) -> None:
        """An outside heading reference (the converged GPS yaw estimator) agrees with the
        magnetometer: its heading innovation now is the reference (the GPS yaw estimator
        arbitrates a heading-only disturbance)."""
        if self.ref is not None and self._cur is not None and self._norm_dip_ok:
            self.ref[2] = self._cur[2]
            self._step = 0.0
            if self._vn is not None:
                self._vn_ref = list(self._vn)

    def heading_set(self) -> None:
        """A yaw was set while none was known (from the magnetometer, the GPS yaw estimator
        or the course): the NED field is compared whole again against the reference kept
        (the earth's field in NED did not change while the yaw was unknown)."""
        self._yaw_free = False
        self._vn = None

    def ambiguous_rad(self) -> float:
        """The heading step while norm and dip pass (0 otherwise): a magnet or a wrong yaw."""
        return abs(self._step) if self.disturbed and self._norm_dip_ok else 0.0

    def judge(self, dt_s: float, norm_ut: float, dip_rad: float, innov_rad: float,
              yaw_var_rad2, gyro_norm_rad_s: float,
              field_ned_ut: tuple[float, float, float] | None = None) -> bool:
        """Judge one sample; returns ``disturbed``. ``innov_rad``: magnetometer heading minus
        the state's yaw (NaN without a known heading: the heading test is skipped).
        ``yaw_var_rad2``: the state's yaw variance, or a function returning it (asked only
        while disturbed: its cost is the covariance's). ``field_ned_ut``: the sample in NED
        (``R m``), for the field-vector tests (None: not applied)."""
        s = self.settings
        st = self.status
        ref = self.ref
        if ref is None:
            return False
        cur = self._cur
        k = min(1.0, dt_s / s.current_tau_s) if dt_s > 0.0 else 1.0
        if cur is None or not math.isfinite(cur[2]) or not math.isfinite(innov_rad):
            cur = self._cur = [norm_ut, dip_rad, innov_rad]
        else:
            cur[0] = _lp(cur[0], norm_ut, k)
            cur[1] = _lp(cur[1], dip_rad, k)
            cur[2] = _wrap(cur[2] + k * _wrap(innov_rad - cur[2]))
        if math.isfinite(cur[2]) and not math.isfinite(ref[2]) and not self.disturbed:
            ref[2] = cur[2]  # first sample with a known heading: the innovation's reference,
            self._h_learn_s = 0.0  # which follows the low-passed innovation for a while
        if self._h_learn_s < s.heading_learn_s and math.isfinite(cur[2]) and not self.disturbed:
            self._h_learn_s += dt_s
            ref[2] = cur[2]
        norm_ok = abs(cur[0] - ref[0]) <= s.field_tolerance * ref[0]
        dip_ok = abs(cur[1] - ref[1]) <= s.dip_tolerance_rad
        self._norm_dip_ok = norm_ok and dip_ok
        step = _wrap(cur[2] - ref[2]) if math.isfinite(cur[2]) and math.isfinite(ref[2]) else 0.0
        self._step = step
        tol_h = s.heading_tolerance_rad
        drift = 0.0
        if self.disturbed:
            if callable(yaw_var_rad2):
                yaw_var_rad2 = yaw_var_rad2()
            drift = s.drift_sigma * math.sqrt(max(0.0, yaw_var_rad2 - self._yaw_var_at_onset))
            tol_h += drift
        head_ok = abs(step) <= tol_h
        vec_ok = self._field_vector(k, field_ned_ut, drift)
        # a disturbance is not cleared while the yaw is unknown: the yaw-free parts of a
        # field (horizontal magnitude, vertical) can match at some attitudes with a magnet
        # still there, and its heading would then set the yaw
        clearable = not (self.disturbed and self._yaw_free)
        if norm_ok and dip_ok and head_ok and vec_ok and clearable:
            # time with samples: a silent magnetometer (an IMU gap) is no evidence
            self._undisturbed_s += min(dt_s, s.min_undisturbed_s * MAX_SAMPLE_GAP_FRACTION)
            if self._undisturbed_s >= s.min_undisturbed_s:
                self.disturbed = False
                kh = _follow(ref, cur, dt_s, gyro_norm_rad_s, s, adopt_heading=False)
                vn, vr = self._vn, self._vn_ref
                if vn is not None and vr is not None and not self._yaw_free:
                    for i in range(3):
                        vr[i] += kh * (vn[i] - vr[i])
        else:
            if not self.disturbed:
                self._yaw_var_at_onset = yaw_var_rad2() if callable(yaw_var_rad2) else yaw_var_rad2
                self._excess_ut = 0.0
                st.reason = ("norm" if not norm_ok else "dip" if not dip_ok
                             else "heading" if not head_ok else "vector")
            self._undisturbed_s = 0.0
            self.disturbed = True
        self._candidate(dt_s, cur, gyro_norm_rad_s)
        if self.disturbed:
            st.disturbed_samples += 1
        st.disturbed = self.disturbed
        st.heading_step_deg = math.degrees(step)
        st.undisturbed_s = self._undisturbed_s
        st.candidate_s = self._cand_s
        st.ref_norm_ut, st.ref_dip_deg = ref[0], math.degrees(ref[1])
        return self.disturbed

    def _field_vector(self, k: float, f, drift_rad: float) -> bool:
        """Low-pass the NED field; while disturbed, whether it is back near the reference
        frozen at the onset (``readmit_fraction``; the yaw's drift turns the reference's
        horizontal part by up to ``drift_rad``)."""
        if f is None:
            return True
        vn = self._vn
        if vn is None:
            self._vn = [float(f[0]), float(f[1]), float(f[2])]
            if self._vn_ref is None:
                self._vn_ref = list(self._vn)
            return True
        for i in range(3):
            vn[i] += k * (f[i] - vn[i])
        vr = self._vn_ref
        if vr is None:
            self._vn_ref = list(vn)
            return True
        if self._yaw_free:
            resid = math.hypot(math.hypot(vn[0], vn[1]) - math.hypot(vr[0], vr[1]), vn[2] - vr[2])
        else:
            resid = math.sqrt((vn[0] - vr[0]) ** 2 + (vn[1] - vr[1]) ** 2 + (vn[2] - vr[2]) ** 2)
        self.status.field_departure_ut = resid
        s = self.settings
        if not self.disturbed:
            return resid <= s.vector_tolerance * self.ref[0]
        self._excess_ut = max(self._excess_ut, resid)
        allow = max(s.readmit_min_ut, s.readmit_fraction * self._excess_ut)
        return resid <= allow + math.hypot(vr[0], vr[1]) * drift_rad

    def _candidate(self, dt_s: float, cur: list[float], gyro_norm_rad_s: float) -> None:
        """VQF's new magnetic field acceptance (module doc)."""
        s = self.settings
        c = self._cand
        consistent = (
            c is not None
            and abs(cur[0] - c[0]) <= s.field_tolerance * c[0]
            and abs(cur[1] - c[1]) <= s.dip_tolerance_rad
            and (not (math.isfinite(cur[2]) and math.isfinite(c[2]))
                 or abs(_wrap(cur[2] - c[2])) <= s.heading_tolerance_rad)
        )
        if not consistent:
            self._cand = list(cur)
            self._cand_s = 0.0
            return
        if gyro_norm_rad_s >= s.new_min_gyro_rad_s:
            self._cand_s += dt_s
        _follow(c, cur, dt_s, gyro_norm_rad_s, s, adopt_heading=True)
        if self.disturbed and self._cand_s >= s.new_time_s:
            self.ref = list(c)
            self._vn_ref = None if self._vn is None else list(self._vn)
            self.disturbed = False
            self._undisturbed_s = s.min_undisturbed_s
            self._cand_s = 0.0
            self.status.new_fields += 1


def field_norm_dip(m, rot) -> tuple[float, float]:
    """(|m|, dip) of body-frame field ``m`` with the body-to-NED rotation ``rot`` (row-major
    9-tuple): the dip is the angle below the horizontal, ``asin(m . down_body / |m|)``."""
    m0, m1, m2 = float(m[0]), float(m[1]), float(m[2])
    n = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    if n <= 0.0:
        return 0.0, 0.0
    return n, math.asin(max(-1.0, min(1.0, (m0 * rot[6] + m1 * rot[7] + m2 * rot[8]) / n)))


class MagFusion:
    """The ``RobustNavigator`` methods of the magnetometer (a mixin: they use the
    navigator's EKF, GPS yaw estimator and heading bookkeeping)."""

    def _learn_mag_ref(self, samples: list) -> None:
        rot = rotmat_from_quat(*self.ekf.q)
        norms, dips = [], []
        for m in samples:
            n, dip = field_norm_dip(m, rot)
            if n > 0:
                norms.append(n)
                dips.append(dip)
        if norms:
            self.mag.learn(float(np.mean(norms)), float(np.mean(dips)))

    def _fuse_mag(self, t_ns: int, m: np.ndarray) -> None:
        s = self.settings
        if self._cal is None:
            self._mag_cal_sum += m
            self._mag_cal_n += 1
            return
        if self._att_needs_init:
            return
        ekf = self.ekf
        if not self.mag.learned:
            self._mag_ref_acc.append(m)
            if len(self._mag_ref_acc) >= s.mag_learn_samples:
                self._learn_mag_ref(self._mag_ref_acc)
                self._mag_ref_acc = []
            return
        rot = rotmat_from_quat(*ekf.q)
        mx, my, mz = m.tolist() if isinstance(m, np.ndarray) else (float(m[0]), float(m[1]), float(m[2]))
        n, dip = field_norm_dip((mx, my, mz), rot)
        if n <= 0:
            return
        roll, pitch, yaw = quat_to_euler(ekf.q)
        h = true_heading_rad(m, roll, pitch, s.declination_deg, s.quadrant)
        known = self._heading_source != "none" and math.isfinite(h)
        innov = _wrap(h - yaw) if known else math.nan
        dt = 0.0 if self._t_mag_judged_ns is None else max(0.0, (t_ns - self._t_mag_judged_ns) * _NS)
        self._t_mag_judged_ns = t_ns
        bg, w = ekf.bg, self._w_filt
        gyro_norm = math.sqrt((w[0] - bg[0]) ** 2 + (w[1] - bg[1]) ** 2 + (w[2] - bg[2]) ** 2)
        f_ned = (rot[0] * mx + rot[1] * my + rot[2] * mz,
                 rot[3] * mx + rot[4] * my + rot[5] * mz,
                 rot[6] * mx + rot[7] * my + rot[8] * mz)
        disturbed = self.mag.judge(dt, n, dip, innov, lambda: ekf.yaw_std_rad() ** 2, gyro_norm, f_ned)
        if disturbed:
            self._mag_rejected.clear()  # a run of gated updates must be undisturbed throughout
            if self.mag.ambiguous_rad() > 0.0 and math.isfinite(h) and \
                    (t_ns - self._t_last_mag_upd) * _NS >= s.mag_update_interval_s:
                # only the heading stepped: with GPS, the GPS yaw estimator arbitrates
                # (a magnet, or a wrong yaw; never fused meanwhile)
                self._t_last_mag_upd = t_ns
                self._check_mag_against_gsf(t_ns, h)
                gsf = self._gsf_heading()
                if (gsf is not None and self._t_mag_disagree_ns is None
                        and abs(wrap_pi(self.ekf.yaw_rad - gsf[0])) <= s.mag_gsf_max_diff_rad):
                    # GPS says the magnetometer is right, and the state's yaw agrees with both
                    self.mag.accept_heading()
            return
        if (t_ns - self._t_last_mag_upd) * _NS < s.mag_update_interval_s:
            return
        self._t_last_mag_upd = t_ns
        if not math.isfinite(h):
            return
        self._check_mag_against_gsf(t_ns, h)
        if self._mag_inconsistent or self._t_mag_disagree_ns is not None:
            # disagrees with the GPS yaw estimator: not fused until it agrees again (nor
            # while the disagreement is young: a new iron offset would pull the yaw away
            # from the GPS estimate for the mag_inconsistent_after_s it takes to flag it)
            return
        if self._heading_source == "none":
            self._reset_yaw(h, s.mag_yaw_std_rad**2)
            self._heading_set("mag")
            return
        r = ekf.fuse_yaw(h, s.mag_yaw_std_rad**2, self._gate_mag)
        if r.accepted:
            self._mag_rejected.clear()
            if self._heading_source != "mag":
                self._heading_source = "mag"
            return
        self._n_mag_gated += 1
        if self._mag_rejected.lasted(t_ns, s.mag_reject_reset_s):
            # A field judged undisturbed (norm, dip and heading innovation as learned, for
            # at least mag_min_undisturbed_s, or a new field accepted after rotating with
            # it) that the state's yaw contradicts for this long, with no GPS yaw estimate
            # against it: the state is wrong, not the magnetometer (a magnetometer the GPS
            # yaw estimator contradicts is flagged above instead).
            self._heading_lost(f"magnetometer rejected for {s.mag_reject_reset_s:g} s")
            self._reset_yaw(h, s.mag_yaw_std_rad**2)
            self._heading_set("mag")

    def _check_mag_against_gsf(self, t_ns: int, h_mag: float) -> None:
        """Flag the magnetometer when its heading disagrees with the GPS yaw estimator for
        ``mag_inconsistent_after_s`` (a hard-iron offset no calibration removed, a field
        that has the learned norm and dip but points elsewhere); clear the flag after it
        agrees for ``mag_consistent_after_s``. When it is flagged while the state's yaw
        follows it, the yaw is reset to the GPS estimate (``yaw reset from GPS``)."""
        s = self.settings
        gsf = self._gsf_heading()
        if gsf is None:
            self._t_mag_disagree_ns = self._t_mag_agree_ns = None
            return
        d = abs(wrap_pi(h_mag - gsf[0]))
        if d > max(s.mag_gsf_max_diff_rad, s.yaw_disagree_sigma * math.sqrt(gsf[1])):
            self._t_mag_agree_ns = None
            if self._t_mag_disagree_ns is None:
                self._t_mag_disagree_ns = t_ns
            if not self._mag_inconsistent and (t_ns - self._t_mag_disagree_ns) * _NS >= s.mag_inconsistent_after_s:
                self._mag_inconsistent = True
                self._n_mag_inconsistent += 1
                self._mag_rejected.clear()
                yaw_var = self.ekf.yaw_std_rad() ** 2
                if self._heading_source == "none" or self._yaw_disagrees(self.ekf.yaw_rad, gsf, yaw_var):
                    self._yaw_from_gsf("magnetometer disagrees with GPS")
                else:  # the yaw is right (GPS velocity kept it): held by GPS from now on
                    self._heading_source = "gps_yaw"
        else:
            self._t_mag_disagree_ns = None
            self._t_mag_verified_ns = t_ns
            if self._t_mag_agree_ns is None:
                self._t_mag_agree_ns = t_ns
            if self._mag_inconsistent and (t_ns - self._t_mag_agree_ns) * _NS >= s.mag_consistent_after_s:
                self._mag_inconsistent = False

    def set_declination_deg(self, declination_deg: float) -> None:
        """Replace the magnetic declination (east positive, degrees; eq 6's true heading =
        magnetic heading + declination), e.g. from the World Magnetic Model at the first
        fix or a ground station's FUS_DECL_DEG. A change moves every magnetometer heading
        by the same amount: the learned heading innovation moves with it (not a heading
        step, so not a disturbance), and a yaw that came from the magnetometer moves too
        (it was the magnetic heading plus the old declination)."""
        new = float(declination_deg)
        delta = math.radians(new - self.settings.declination_deg)
        self.settings = replace(self.settings, declination_deg=new)  # validated
        if delta == 0.0:
            return
        self.mag.shift_declination(delta)
        if self._heading_source == "mag" and not self._att_needs_init:
            self._reset_yaw(wrap_pi(self.ekf.yaw_rad + delta), self.ekf.yaw_std_rad() ** 2)

    def _reset_yaw(self, yaw_rad: float, var_rad2: float) -> None:
        """Every yaw reset goes through here: the magnetometer's heading innovations move
        with it (``MagDisturbance.shift_heading``)."""
        ekf = self.ekf
        if self._heading_source == "none":
            self.mag.forget_heading()
            self.mag.heading_set()
        else:
            self.mag.shift_heading(wrap_pi(yaw_rad - ekf.yaw_rad))
        ekf.reset_yaw(yaw_rad, var_rad2)
