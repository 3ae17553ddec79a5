"""The aiding that needs no outside sensor: rest (ZUPT and ZARU), the accelerometer's tilt
(gravity) update with its low-pass and its recovery (re-levelling), the unaided
pseudo-velocity, and the non-holonomic constraint (issue 17 item 4: one aiding source,
one module, as PX4 EKF2's ``gravity_fusion.cpp`` and ``zero_velocity_update.cpp``). A
mixin of ``RobustNavigator`` (its EKF, settings and phase bookkeeping); docs/robust.md
"Rest, ZUPT, tilt", "Attitude without GPS" and "Tilt"."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .attitude import roll_pitch_from_accel
from .ekf import rotmat_from_quat

_NS = 1e-9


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


class GravityFusion:
    """The ``RobustNavigator`` methods of rest, gravity and the non-holonomic constraint."""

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
