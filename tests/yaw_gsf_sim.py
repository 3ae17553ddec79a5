"""Synthetic IMU + GPS streams for the EKF-GSF yaw tests, from analytic kinematics.

The true attitude comes from ``scipy.spatial.transform.Rotation`` (independent of the
estimator's own rotation code); delta angles are the exact increments
``(R_k^T R_{k+1}).as_rotvec()``, delta velocities the specific force
``f = R^T (a_ned - g_ned)`` at the interval midpoint times dt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

G = 9.80665


@dataclass
class Stream:
    t: np.ndarray  # IMU interval end times (s), len n
    dt: float
    del_ang: np.ndarray  # (n, 3) body FRD, with noise and bias
    del_vel: np.ndarray  # (n, 3)
    yaw_true: np.ndarray  # (n,) ZYX yaw at interval end
    gps_idx: np.ndarray  # IMU indices after which a GPS velocity arrives
    gps_vel: np.ndarray  # (m, 2) noisy NE velocity
    gps_std: float


def car(t: np.ndarray, yaw0: float, t_straight: float = 10.0):
    """Car: constant 10 m/s straight for ``t_straight`` s, then alternating left/right turns
    (figure-eight-like, yaw rate up to 0.3 rad/s) with speed varying 7..13 m/s. Body roll
    follows the lateral acceleration (0.01 rad per m/s^2)."""
    tau = np.clip(t - t_straight, 0.0, None)
    on = (t > t_straight).astype(float)
    r_max, tp = 0.3, 24.0
    w = 2 * np.pi / tp
    yaw = yaw0 + on * r_max / w * (1 - np.cos(w * tau))
    yaw_rate = on * r_max * np.sin(w * tau)
    w2 = 2 * np.pi / 17.0
    u = 10.0 + on * 3.0 * np.sin(w2 * tau)
    du = on * 3.0 * w2 * np.cos(w2 * tau)
    c, s = np.cos(yaw), np.sin(yaw)
    vel = np.stack([u * c, u * s, 0 * u], axis=1)
    acc = np.stack([du * c - u * yaw_rate * s, du * s + u * yaw_rate * c, 0 * u], axis=1)
    lat = u * yaw_rate  # lateral acceleration (to the right)
    roll = -0.01 * lat  # the body rolls out of the turn
    pitch = 0.005 * du  # squat under acceleration
    att = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))
    return att, vel, acc


def copter(t: np.ndarray, yaw0: float, t_hover: float = 8.0):
    """Multicopter: hovers ``t_hover`` s, then flies a Lissajous pattern (up to ~6 m/s,
    ~2.5 m/s^2) while yawing slowly; the body z axis is along the thrust (-f)."""
    tau = np.clip(t - t_hover, 0.0, None)
    on = (t > t_hover).astype(float)
    ramp = on * (1 - np.exp(-tau / 2.0))  # smooth start of the motion
    dramp = on * np.exp(-tau / 2.0) / 2.0
    d2ramp = -on * np.exp(-tau / 2.0) / 4.0
    a1, w1, a2, w2 = 5.0, 0.9, 4.0, 0.6
    pn, vn, an = a1 * np.sin(w1 * tau), a1 * w1 * np.cos(w1 * tau), -a1 * w1**2 * np.sin(w1 * tau)
    pe, ve, ae = a2 * np.sin(w2 * tau), a2 * w2 * np.cos(w2 * tau), -a2 * w2**2 * np.sin(w2 * tau)
    vn_, an_ = dramp * pn + ramp * vn, d2ramp * pn + 2 * dramp * vn + ramp * an
    ve_, ae_ = dramp * pe + ramp * ve, d2ramp * pe + 2 * dramp * ve + ramp * ae
    vd = 0.5 * np.sin(0.5 * tau) * on
    ad = 0.25 * np.cos(0.5 * tau) * on
    vel = np.stack([vn_, ve_, vd], axis=1)
    acc = np.stack([an_, ae_, ad], axis=1)
    yaw = yaw0 + 0.1 * tau + 0.4 * np.sin(0.2 * tau)
    f = acc - np.array([0.0, 0.0, G])
    zb = -f / np.linalg.norm(f, axis=1)[:, None]
    xc = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], axis=1)
    yb = np.cross(zb, xc)
    yb /= np.linalg.norm(yb, axis=1)[:, None]
    xb = np.cross(yb, zb)
    att = Rotation.from_matrix(np.stack([xb, yb, zb], axis=2))  # columns: body axes in NED
    return att, vel, acc


def make_stream(kind: str, yaw0_deg: float, duration_s: float = 60.0, rate_hz: float = 100.0,
                gps_hz: float = 5.0, seed: int = 1, gyro_bias=(0.003, -0.002, 0.004),
                gyro_noise: float = 0.003, accel_noise: float = 0.05,
                gps_noise: float = 0.1, gps_std: float = 0.15, **kw) -> Stream:
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz))
    tk = np.arange(n + 1) * dt  # sample instants
    tm = tk[:-1] + dt / 2  # interval midpoints
    gen = car if kind == "car" else copter
    att_k, vel_k, _ = gen(tk, np.radians(yaw0_deg), **kw)
    att_m, _, acc_m = gen(tm, np.radians(yaw0_deg), **kw)
    del_ang = (att_k[:-1].inv() * att_k[1:]).as_rotvec()
    f_ned = acc_m - np.array([0.0, 0.0, G])
    del_vel = att_m.inv().apply(f_ned) * dt
    del_ang = del_ang + (np.asarray(gyro_bias) * dt) + rng.normal(0, gyro_noise * dt, (n, 3))
    del_vel = del_vel + rng.normal(0, accel_noise * dt, (n, 3))
    yaw_true = att_k[1:].as_euler("ZYX")[:, 0]
    step = int(round(rate_hz / gps_hz))
    gps_idx = np.arange(step - 1, n, step)
    gps_vel = vel_k[gps_idx + 1, :2] + rng.normal(0, gps_noise, (len(gps_idx), 2))
    return Stream(tk[1:], dt, del_ang, del_vel, yaw_true, gps_idx, gps_vel, gps_std)
