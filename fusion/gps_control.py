"""GPS as an aiding source: position and velocity updates, the reset policy, the
honest-accuracy marks of each fused fix, and the GPS-velocity yaw estimator's arbitration
of the heading (issue 17 item 4: one aiding source, one module, as PX4 EKF2's
``gps_control.cpp``). A mixin of ``RobustNavigator`` (its EKF, GPS yaw estimator and
heading bookkeeping); docs/robust.md "Gating and reset policy (GPS)" and "EKF-GSF yaw
estimator"."""

from __future__ import annotations

import math

import numpy as np

from drivers.samples import GpsFix, GpsFixType

from .ekf import rotmat_from_quat
from .frames import wrap_pi
from .geodesy import geodetic_to_ned, normal_gravity_m_s2
from .gps_input import gps_velocity_ned

_NS = 1e-9
GPS_ACCEL_BASELINE_S = 0.8  # the GPS acceleration of _track_gps_accel spans at least this


class GpsFusion:
    """The ``RobustNavigator`` methods of the GPS and the GPS yaw estimator."""

    def _track_gps_accel(self, fix: GpsFix) -> None:
        """|horizontal acceleration| between the two newest fixes with a velocity (at their
        arrival: it stays current while the IMU is silent), for ``_restart_attitude``."""
        horiz, _ = gps_velocity_ned(fix)
        if horiz is None:
            return
        hist = self._gps_vel_hist
        hist.append((fix.t_mono_ns, horiz[0], horiz[1]))
        # a baseline of >= GPS_ACCEL_BASELINE_S: velocity noise / baseline stays small
        while len(hist) > 2 and (fix.t_mono_ns - hist[1][0]) * _NS >= GPS_ACCEL_BASELINE_S:
            hist.popleft()
        t0, vn0, ve0 = hist[0]
        dt = (fix.t_mono_ns - t0) * _NS
        if dt > 3.0:  # a gap in the fixes: start again
            hist.clear()
            hist.append((fix.t_mono_ns, horiz[0], horiz[1]))
            self._gps_acc_m_s2 = None
        elif dt >= GPS_ACCEL_BASELINE_S:
            self._gps_acc_m_s2 = math.hypot(horiz[0] - vn0, horiz[1] - ve0) / dt


    def _gsf_restart(self) -> None:
        """Restart the GPS yaw estimator with this filter's tilt: its own alignment takes
        the first accelerometer sample within 0.9-1.1 g as gravity, which in a 4 m/s^2
        corner is a 22 deg roll error its AHRS then takes many seconds to lose."""
        if self._gsf is None:
            return
        self._gsf.reset()
        r = rotmat_from_quat(*self.ekf.q)
        g = self._g
        self._gsf.align_tilt((-g * r[6], -g * r[7], -g * r[8]))  # R^T (0, 0, -g)


    def _gsf_heading(self) -> tuple[float, float] | None:
        """(yaw, variance) of the GPS-velocity yaw estimator when it has converged."""
        g = self._gsf
        if g is None or not g.is_valid:
            return None
        return g.yaw_rad, g.yaw_var_rad2

    def _yaw_disagrees(self, yaw_rad: float, other: tuple[float, float], extra_var: float) -> bool:
        """|yaw - other| beyond ``yaw_disagree_sigma`` combined sigmas and at least
        ``yaw_disagree_min_rad``."""
        s = self.settings
        d = abs(wrap_pi(yaw_rad - other[0]))
        return d > max(s.yaw_disagree_min_rad, s.yaw_disagree_sigma * math.sqrt(other[1] + extra_var))

    def _yaw_from_gsf(self, reason: str) -> bool:
        """Reset the yaw to the GPS yaw estimator (PX4 EKF2's ``resetYawToEKFGSF``): the
        state's yaw error restarts with the estimator's variance."""
        gsf = self._gsf_heading()
        if gsf is None:
            return False
        if self._heading_source != "none":
            self._heading_lost(reason)  # (a first alignment, from "none", is no reset)
        self._reset_yaw(gsf[0], max(gsf[1], self.settings.gsf_yaw_min_var_rad2))
        self._yaw_disagrees_gsf.clear()
        self._heading_set("gps_yaw")
        return True


    def _gps_vel(self, fix: GpsFix) -> tuple[float, float, float | None] | None:
        horiz, vd = gps_velocity_ned(fix)
        return None if horiz is None else (horiz[0], horiz[1], vd)

    def _fuse_gps(self, t_meas_ns: int, fix: GpsFix, at_rest: bool = False) -> None:
        s = self.settings
        if self._cal is None:
            self._pending_fix = fix
            return
        if self._att_needs_init:
            return
        ekf = self.ekf
        lat, lon = float(fix.lat_deg), float(fix.lon_deg)  # type: ignore[arg-type]
        alt = fix.alt_msl_m if fix.fix_type >= GpsFixType.FIX_3D else None
        if self._origin is None:
            self._origin = (lat, lon, 0.0 if alt is None else float(alt))
            if s.gravity_m_s2 is None:
                g_new = normal_gravity_m_s2(lat, self._origin[2])
                dg = g_new - self._g
                # keep |f| at rest consistent: shift the accel bias along "up" (body)
                rot = rotmat_from_quat(*ekf.q)
                for i, k in enumerate((6, 7, 8)):
                    ekf.ba[i] += dg * rot[k]
                self._g = ekf.g = g_new
        o = self._origin
        z = list(geodetic_to_ned(lat, lon, o[2] if alt is None else float(alt), o[0], o[1], o[2]))
        h_acc = fix.h_acc_m if fix.h_acc_m is not None and math.isfinite(fix.h_acc_m) else s.gps_h_acc_default_m
        v_acc = fix.v_acc_m if fix.v_acc_m is not None and math.isfinite(fix.v_acc_m) else s.gps_v_acc_default_m
        sh = max(h_acc / math.sqrt(2.0), s.gps_min_std_m)
        sv = max(v_acc, s.gps_min_std_m)
        var_p = (sh * sh, sh * sh, sv * sv)
        s_acc = fix.s_acc_m_s if fix.s_acc_m_s is not None and math.isfinite(fix.s_acc_m_s) else s.gps_s_acc_default_m_s
        ss = max(s_acc, 0.01)
        var_v = (ss * ss, ss * ss, ss * ss)
        vel = self._gps_vel(fix) if s.gps_use_velocity else None
        lever = s.lever_arm_body_m
        rot = np.array(rotmat_from_quat(*ekf.q)).reshape(3, 3)
        rl = rot @ np.asarray(lever, float)
        # the fix was measured at t_meas, the filter is at t_filt (<= one IMU period later)
        lag = 0.0 if self._t_filt_ns is None else max(0.0, (self._t_filt_ns - t_meas_ns) * _NS)
        if lag > s.gps_max_lag_s and self._navigating:
            # measured while the IMU was silent (a gap): fused at the first sample after it
            # its position, velocity and course describe a vehicle that has moved and
            # turned since; the fixes that follow are current
            self._n_late += 1
            return
        z = [z[i] + ekf.v[i] * lag for i in range(3)]
        use_down = alt is not None

        def reset_to_fix() -> None:
            pz = tuple(z[i] - rl[i] for i in range(3))
            if not use_down:
                pz = (pz[0], pz[1], ekf.p[2])
            ekf.reset_position(pz, (var_p[0], var_p[1], var_p[2] if use_down else ekf.P[2, 2] + 100.0))
            if vel is not None:
                vv = (vel[0], vel[1], ekf.v[2] if vel[2] is None else vel[2])
                ekf.reset_velocity(vv, var_v)

        if not self._navigating:
            reset_to_fix()
            if vel is None and at_rest:
                ekf.reset_velocity((0.0, 0.0, 0.0), (0.05**2,) * 3)
            self._navigating = True
            self._accept_fix(fix)
            return
        if vel is not None and self._gsf is not None:
            self._gsf.fuse_velocity((vel[0], vel[1]), ss)
        self._check_yaw_against_gsf(fix.t_mono_ns)
        # GPS course heading initialisation (no usable magnetometer heading).
        if self._heading_source == "none":
            if vel is not None and math.hypot(vel[0], vel[1]) >= s.course_init_min_speed_m_s:
                self._reset_yaw(math.atan2(vel[1], vel[0]), s.course_init_yaw_std_rad**2)
                reset_to_fix()
                self._heading_set("gps_course")
                self._accept_fix(fix)
                return
        rows = None if self._heading_source != "none" else slice(0, 6)
        gate = self._gate_pos[3 if use_down else 2]
        r = ekf.fuse_position(tuple(z), var_p, gate, lever, use_down=use_down, correct_rows=rows)
        self._gps_gated = not r.accepted
        if r.accepted:
            self._consec_rej = 0
            self._t_first_rej_ns = None
            self._accept_fix(fix)
        else:
            self._n_pos_gated += 1
            self._consec_rej += 1
            if self._t_first_rej_ns is None:
                self._t_first_rej_ns = fix.t_mono_ns
            if (
                self._consec_rej >= s.gps_reset_min_rejections
                and (fix.t_mono_ns - self._t_first_rej_ns) * _NS >= s.gps_reset_after_s
            ):
                reset_to_fix()
                self._n_gps_resets += 1
                self._consec_rej = 0
                self._t_first_rej_ns = None
                self._gps_gated = False
                self._accept_fix(fix)
            return  # a gated position: its velocity is not trusted either
        if vel is not None:
            wb = tuple(self._last_gyro_filt()[i] - ekf.bg[i] for i in range(3))
            rv = ekf.fuse_velocity(vel, var_v, self._gate_pos[3 if vel[2] is not None else 2], lever, wb, correct_rows=rows)
            if rv.accepted:
                self._vel_rejected.clear()
            else:
                self._n_vel_gated += 1
                if self._vel_rejected.lasted(fix.t_mono_ns, s.gps_reset_after_s):
                    # GPS velocity rejected this long: the state's velocity (and often
                    # its yaw: the accelerations went the wrong way) is wrong
                    self._n_vel_resets += 1
                    vv = (vel[0], vel[1], ekf.v[2] if vel[2] is None else vel[2])
                    ekf.reset_velocity(vv, var_v)
                    gsf = self._gsf_heading()
                    if gsf is not None and self._yaw_disagrees(ekf.yaw_rad, gsf, ekf.yaw_std_rad() ** 2):
                        self._yaw_from_gsf("GPS velocity rejected")
        if not ekf.is_healthy():
            self._reset_filter("non-finite or exploded state after a GPS update")

    def _check_yaw_against_gsf(self, t_ns: int) -> None:
        """With the GPS yaw estimator converged: take its yaw when there is no heading,
        and reset to it when the state's yaw disagrees with it for ``yaw_gsf_reset_s``
        (PX4 EKF2 resets to EKF-GSF on persistent innovation failure)."""
        s = self.settings
        gsf = self._gsf_heading()
        if gsf is None or not self._navigating:
            self._yaw_disagrees_gsf.clear()
            return
        if self._heading_source == "none":
            if s.use_mag and not self._mag_inconsistent and self.mag.learned and not self.mag.disturbed:
                return  # the magnetometer sets it at its next sample
            self._yaw_from_gsf("no heading")
            return
        if not self._yaw_disagrees(self.ekf.yaw_rad, gsf, self.ekf.yaw_std_rad() ** 2):
            self._yaw_disagrees_gsf.clear()
            return
        if self._yaw_disagrees_gsf.lasted(t_ns, s.yaw_gsf_reset_s):
            self._yaw_from_gsf(f"yaw disagreed with GPS for {s.yaw_gsf_reset_s:g} s")

    def _last_gyro_filt(self) -> tuple[float, float, float]:
        return self._w_filt

    def _accept_fix(self, fix: GpsFix) -> None:
        self._n_fix += 1
        self._t_fused_ns = fix.t_mono_ns
        self._pos_fix_type = int(fix.fix_type)
        self._mark_floor(fix)

    def _mark_floor(self, fix: GpsFix) -> None:
        """Remember the fix's own accuracy (the floor) and diag P(position) after it."""
        s = self.settings
        c, c0 = s.gps_accuracy_floor, s.gps_accuracy_floor_default
        h = fix.h_acc_m
        fh = (c * h) ** 2 if h is not None and math.isfinite(h) and h > 0 else (c0 * s.gps_h_acc_default_m) ** 2
        self._floor_var[0] = self._floor_var[1] = fh / 2.0  # radial -> per axis
        if fix.fix_type >= GpsFixType.FIX_3D and fix.alt_msl_m is not None:
            va = fix.v_acc_m
            self._floor_var[2] = (
                (c * va) ** 2 if va is not None and math.isfinite(va) and va > 0 else (c0 * s.gps_v_acc_default_m) ** 2
            )
        self.ekf.flush_covariance()
        P = self.ekf.P
        self._p_at_fix = [float(P[0, 0]), float(P[1, 1]), float(P[2, 2])]

