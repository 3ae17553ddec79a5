"""The simulator's own attitude maths, independent of the estimator's ``fusion.frames``.

The simulator is the truth the end-to-end tests check the estimator against, so it must
not share the estimator's rotation code: a bug in both would cancel out. This module is
written from a different formulation and is tested against
``scipy.spatial.transform.Rotation`` (tests/test_sim_truth_independent.py); scipy itself
is not a runtime dependency (tens of MB for a few formulas; docs/architecture.md).

Conventions are the project's (``drivers.frames_vocab``): Hamilton quaternions, scalar
first ``[w, x, y, z]``, body -> NED; Euler angles aerospace ZYX (yaw, pitch, roll).

Formulation (``fusion.frames`` expands everything into components instead):

- a quaternion is built from an axis and an angle, ``[cos(a/2), sin(a/2) k]``;
- composition is the vector form of the product,
  ``(p0 q0 - p.q, p0 q + q0 p + p x q)``;
- vectors are rotated with the Euler-Rodrigues vector formula
  ``v' = (w^2 - u.u) v + 2 (u.v) u + 2 w (u x v)`` (quadratic in q);
- the rotation matrix is Rodrigues' formula ``I + sin(t) K + (1 - cos(t)) K^2`` on the
  quaternion's axis and angle;
- Euler angles come from the rotation matrix entries, and go to a quaternion as the
  composition of three axis-angle quaternions ``qz(yaw) qy(pitch) qx(roll)``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

AXIS_X = (1.0, 0.0, 0.0)
AXIS_Y = (0.0, 1.0, 0.0)
AXIS_Z = (0.0, 0.0, 1.0)  # NED down / body down: yaw turns about it


def quat_from_axis_angle(axis: Sequence[float], angle_rad: float) -> np.ndarray:
    """Unit quaternion of a rotation by ``angle_rad`` (right hand) about ``axis``."""
    k = np.asarray(axis, dtype=float).reshape(3)
    n = float(np.linalg.norm(k))
    if not n > 0.0:
        raise ValueError("rotation axis must be non-zero")
    half = 0.5 * angle_rad
    return np.concatenate(([math.cos(half)], (math.sin(half) / n) * k))


def quat_compose(p: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """``p (x) q`` (apply q, then p), in the scalar-vector form."""
    p0, pv = float(p[0]), np.asarray(p[1:4], dtype=float)
    q0, qv = float(q[0]), np.asarray(q[1:4], dtype=float)
    return np.concatenate(([p0 * q0 - float(pv @ qv)], p0 * qv + q0 * pv + np.cross(pv, qv)))


def quat_rotate(q: np.ndarray, v: np.ndarray, *, inverse: bool = False) -> np.ndarray:
    """``R(q) v`` (``inverse``: ``R(q)^T v``) by the Euler-Rodrigues vector formula, for one
    quaternion (4,) or rows (n, 4) and vectors (3,) or (n, 3) (broadcast). Homogeneous
    quadratic in q: for a unit q it is the rotation, for any q it is |q|^2 times it."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., 0:1]
    u = q[..., 1:4]
    if inverse:
        u = -u
    uv = np.sum(u * v, axis=-1, keepdims=True)
    uu = np.sum(u * u, axis=-1, keepdims=True)
    return (w * w - uu) * v + 2.0 * uv * u + 2.0 * w * np.cross(u, v)


def quat_axis_angle(q: Sequence[float]) -> tuple[np.ndarray, float]:
    """(unit axis, angle in [0, 2 pi]) of a unit quaternion; axis x for no rotation."""
    w = float(q[0])
    u = np.asarray(q[1:4], dtype=float)
    s = float(np.linalg.norm(u))
    angle = 2.0 * math.atan2(s, w)
    if s == 0.0:
        return np.array(AXIS_X), 0.0
    return u / s, angle


def rotmat_from_quat(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix (body -> NED) of a unit quaternion, by Rodrigues' formula."""
    k, t = quat_axis_angle(q)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(t) * K + (1.0 - math.cos(t)) * (K @ K)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (scalar first, w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = float(np.trace(R))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def elementary_rotmat(axis: int, angle_rad: float) -> np.ndarray:
    """Rotation matrix about body/NED axis 0 (x), 1 (y) or 2 (z) by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    if axis == 0:
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == 1:
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    if axis == 2:
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    raise ValueError("axis must be 0, 1 or 2")


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX Euler angles -> body -> NED quaternion: ``qz(yaw) (x) qy(pitch) (x) qx(roll)``."""
    q = quat_compose(quat_from_axis_angle(AXIS_Z, yaw_rad), quat_from_axis_angle(AXIS_Y, pitch_rad))
    return quat_compose(q, quat_from_axis_angle(AXIS_X, roll_rad))


def euler_from_rotmat(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, ZYX, of a body -> NED rotation matrix
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``: R31 = -sin(pitch), R32 / R33 = tan(roll),
    R21 / R11 = tan(yaw)."""
    R = np.asarray(R, dtype=float)
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def euler_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, ZYX, of a body -> NED unit quaternion."""
    return euler_from_rotmat(rotmat_from_quat(q))


def inverse_rotation_table() -> np.ndarray:
    """(48, 3) D such that ``R(q)^T d = p @ D`` with p the 48 products ``q_a q_b d_i``
    flattened in (a, b, i) order: the inverse rotation as one matrix product, for the IMU
    model's vectorised batches. Derived by polarisation of the quadratic form
    ``quat_rotate(q, d, inverse=True)`` at the basis quaternions (each cross term
    ``q_a q_b``, a < b, carries its full coefficient; the (b, a) rows are zero)."""
    eye4, eye3 = np.eye(4), np.eye(3)
    c = np.zeros((4, 4, 3, 3))
    for i in range(3):
        f = lambda q: quat_rotate(q, eye3[i], inverse=True)  # noqa: E731
        for a in range(4):
            c[a, a, i] = f(eye4[a])
            for b in range(a + 1, 4):
                c[a, b, i] = f(eye4[a] + eye4[b]) - f(eye4[a]) - f(eye4[b])
    return np.rint(c).reshape(48, 3)  # the coefficients are small integers


__all__ = [
    "AXIS_X",
    "AXIS_Y",
    "AXIS_Z",
    "elementary_rotmat",
    "euler_from_quat",
    "euler_from_rotmat",
    "inverse_rotation_table",
    "quat_axis_angle",
    "quat_compose",
    "quat_from_axis_angle",
    "quat_from_euler",
    "quat_rotate",
    "rotmat_from_quat",
    "rotmat_to_quat",
]
