"""Accelerometer-corrected quaternion attitude filter, paper eq 7-16 (Mahony, proportional).

State (eq 7): ``q = [q1 q2 q3 q4]`` scalar first, rotating body FRD vectors into NED
(``fusion.frames`` convention). One step, given the bias-corrected gyro W (rad/s), the
bias-corrected accelerometer S (m/s^2) and dt (s):

- eq 8:  ``g = -S / |S|``. The paper normalises S itself; in FRD/NED the accelerometer at
  rest reads the *upward* specific force (0, 0, -|g|), while eq 9 predicts the NED *down*
  axis, so we negate S to make both vectors point down. (Two "up" vectors, as in Mahony's
  NWU code, give the same cross product: (-a) x (-b) = a x b.)
- eq 9:  ``v = [2(q2 q4 - q1 q3), 2(q1 q2 + q3 q4), q1^2 - q2^2 - q3^2 + q4^2]``: the third
  row of R(q), i.e. NED down in body axes (printed with ``- q4^2``, a misprint).
- eq 10: ``e = g x v``.
- eq 11: ``Wc = W + Kp e``.
- eq 12-14: ``qdot = 0.5 q (x) [0, Wc]``, ``q = q + qdot dt``.
- eq 15: normalise q.  eq 16: ``R = quatern2rotmat(q)`` (``fusion.frames.quat_to_rotmat``).

The accelerometer correction is skipped when |S| is zero or non-finite (gyro only). The
error e is perpendicular to v, so the correction never rotates about the vertical: the
heading comes from the gyro alone unless ``rotate_yaw`` / ``set_yaw`` feed it (the magnetic
heading, IV.2). (The Euler yaw of a body tilted in roll AND pitch can still shift while the
tilt is corrected: that is the ZYX parametrisation, not a heading change.)

The step runs on Python floats (no numpy temporaries): it is called at the IMU rate.
"""

from __future__ import annotations

import math

import numpy as np

from .frames import euler_to_quat, quat_to_euler, quat_to_rotmat


def predicted_down_body(q: np.ndarray) -> np.ndarray:
    """Eq 9 (corrected +q4^2): NED down axis in body coordinates, = third row of R(q)."""
    q1, q2, q3, q4 = (float(v) for v in q)
    return np.array(
        [
            2.0 * (q2 * q4 - q1 * q3),
            2.0 * (q1 * q2 + q3 * q4),
            q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4,
        ]
    )


def roll_pitch_from_accel(accel_body_m_s2: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of a body at rest from its specific force (FRD; level reads
    (0, 0, -g)): ``roll = atan2(-f_y, -f_z)``, ``pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))``."""
    fx, fy, fz = (float(v) for v in accel_body_m_s2)
    return math.atan2(-fy, -fz), math.atan2(fx, math.hypot(fy, fz))


class MahonyKp:
    """Paper eq 7-16: proportional-only complementary quaternion filter.

    ``kp`` (1/s): the accelerometer correction gain; the tilt error decays with a time
    constant of about 1/kp seconds.
    """

    def __init__(self, kp: float = 1.0, q0: np.ndarray | None = None) -> None:
        if not (math.isfinite(kp) and kp >= 0):
            raise ValueError("kp must be finite and >= 0 (1/s)")
        self.kp = float(kp)
        self.accel_corrections_skipped = 0
        if q0 is None:
            self._q = [1.0, 0.0, 0.0, 0.0]
        else:
            self.set_quaternion(q0)

    # ------------------------------------------------------------ state access
    @property
    def q(self) -> np.ndarray:
        """Eq 7 state, scalar first, body -> NED (a copy)."""
        return np.array(self._q)

    def set_quaternion(self, q: np.ndarray) -> None:
        w, x, y, z = (float(v) for v in q)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(n) and n > 0):
            raise ValueError("quaternion must be finite and non-zero")
        self._q = [w / n, x / n, y / n, z / n]

    def initialise_from_accel(self, accel_body_m_s2: np.ndarray, yaw_rad: float = 0.0) -> None:
        """Eq 7 initial value: roll/pitch from a specific-force sample at rest, the given yaw."""
        roll, pitch = roll_pitch_from_accel(accel_body_m_s2)
        self.set_quaternion(euler_to_quat(roll, pitch, yaw_rad))

    def rotation_matrix(self) -> np.ndarray:
        """Eq 16: R = quatern2rotmat(q), body -> NED."""
        return quat_to_rotmat(self._q)

    def euler(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in rad, aerospace ZYX."""
        return quat_to_euler(self._q)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self._q)

    # ------------------------------------------------------------ yaw feed (IV.2)
    def rotate_yaw(self, delta_rad: float) -> None:
        """Rotate the attitude about NED z by ``delta_rad`` (q <- q_z (x) q): yaw changes
        by exactly delta, roll and pitch are unchanged (R = Rz(psi) Ry Rx)."""
        h = 0.5 * delta_rad
        c, s = math.cos(h), math.sin(h)
        w, x, y, z = self._q
        self._q = [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]

    def set_yaw(self, yaw_rad: float) -> None:
        """Replace the yaw, keeping roll and pitch."""
        w, x, y, z = self._q
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        self.rotate_yaw(yaw_rad - yaw)

    # ------------------------------------------------------------ eq 8-15
    def update(self, gyro_body_rad_s: np.ndarray, accel_body_m_s2: np.ndarray, dt_s: float) -> None:
        """One filter step (eq 8-15). ``dt_s`` > 0 is the caller's responsibility."""
        wx, wy, wz = float(gyro_body_rad_s[0]), float(gyro_body_rad_s[1]), float(gyro_body_rad_s[2])
        q1, q2, q3, q4 = self._q
        ax, ay, az = float(accel_body_m_s2[0]), float(accel_body_m_s2[1]), float(accel_body_m_s2[2])
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > 0.0 and math.isfinite(norm) and self.kp > 0.0:
            # eq 8, with the sign flip: gravity direction (down) in body axes.
            gx, gy, gz = -ax / norm, -ay / norm, -az / norm
            # eq 9 (corrected): predicted down direction.
            vx = 2.0 * (q2 * q4 - q1 * q3)
            vy = 2.0 * (q1 * q2 + q3 * q4)
            vz = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
            # eq 10: e = g x v; eq 11: Wc = W + Kp e.
            kp = self.kp
            wx += kp * (gy * vz - gz * vy)
            wy += kp * (gz * vx - gx * vz)
            wz += kp * (gx * vy - gy * vx)
        else:
            self.accel_corrections_skipped += 1
        # eq 12-13: qdot = 0.5 q (x) [0, Wc].
        hd = 0.5 * dt_s
        d1 = -q2 * wx - q3 * wy - q4 * wz
        d2 = q1 * wx + q3 * wz - q4 * wy
        d3 = q1 * wy - q2 * wz + q4 * wx
        d4 = q1 * wz + q2 * wy - q3 * wx
        # eq 14: q = q + qdot dt.
        q1 += hd * d1
        q2 += hd * d2
        q3 += hd * d3
        q4 += hd * d4
        # eq 15: normalise (a non-finite result is left for the caller to detect).
        n = math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4)
        if n > 0.0 and math.isfinite(n):
            self._q = [q1 / n, q2 / n, q3 / n, q4 / n]
        else:
            self._q = [math.nan] * 4
