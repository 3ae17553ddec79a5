"""Frames and rotation conventions, in one place.

- Body frame: FRD (x forward, y right, z down).
- Navigation frame: local NED (x north, y east, z down).
- Sensor frame: the MPU-9150 chip axes. A chip mounted flat, component side up, with its
  x axis pointing forward has y pointing left and z up, so the default mounting rotation
  (sensor -> body) is diag(1, -1, -1). The mountings are defined in
  ``drivers.frames_vocab`` (shared with the drivers) and re-exported here.
- Quaternions: Hamilton, scalar first [w, x, y, z]; ``q`` rotates body vectors into NED
  (``v_ned = R(q) @ v_body``). Euler angles: aerospace ZYX (yaw psi, pitch theta, roll phi).
"""

from __future__ import annotations

import math

import numpy as np

# The mountings (sensor axes -> body FRD) are shared vocabulary, defined in drivers (which
# must not import fusion) and re-exported here.
from drivers.frames_vocab import DEFAULT_MOUNTING, MOUNTINGS, mounting_matrix  # noqa: F401


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q, scalar first."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n == 0.0:
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return np.asarray(q, dtype=float) / n


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix R(q) (body -> NED) of a unit quaternion (paper eq 16, quatern2rotmat)."""
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion of the ZYX (yaw, then pitch, then roll) rotation, body -> NED."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, ZYX, of a body -> NED quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def rotate_yaw(q: np.ndarray, delta_rad: float) -> np.ndarray:
    """``Rz(delta) (x) q``: the attitude ``q`` (body -> NED, scalar first) turned about
    NED down by ``delta_rad`` (heading + delta, roll and pitch kept)."""
    c, s = math.cos(0.5 * delta_rad), math.sin(0.5 * delta_rad)
    return quat_multiply(np.array([c, 0.0, 0.0, s]), np.asarray(q, dtype=float))


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi
