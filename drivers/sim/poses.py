"""A commandable attitude for the simulated vehicle, for guided calibration on any machine.

``PoseTrajectory`` is a ``Trajectory`` (``duration_s``, ``state(t)``) standing still at
the origin whose attitude the caller changes while the simulation runs, the way a person
turns the unit on a table:

- ``hold(t_s, quat)`` / ``hold_up(t_s, up_sensor)``: static at an orientation from
  ``t_s`` on (``hold_up``: the orientation in which the chip's ``up_sensor`` direction,
  in sensor axes, points up; yaw is free and chosen by the caller);
- ``shake(t_s, ...)``: the current orientation plus a rocking motion (someone still
  holding the unit), for testing a stillness check;
- ``tumble(t_s)``: a slow rotation about three axes at incommensurate rates, which takes
  the body through all orientations in about a minute (a magnetometer calibration).

Changes are segments ``(t_start, mode)``: ``state(t)`` uses the segment in force at ``t``,
so samples latched lazily just before a change still see the old pose. Position,
velocity and acceleration are zero throughout (rotation about the sensor's own centre).

``calibration_demo_error_model(seed)`` is an ``ErrorModel`` with the raw errors of an
uncalibrated installation (accelerometer scale +-2 %, misalignment ~1 %, bias +-0.3
m/s^2; hard iron +-15 uT, soft iron ~5 %), for demonstrating a calibration.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from typing import Sequence

import numpy as np

from drivers.frames_vocab import DEFAULT_MOUNTING
from drivers.sim.mpu9150_model import ErrorModel, resolve_mounting
from drivers.sim.rotations import elementary_rotmat, quat_compose, quat_from_axis_angle, rotmat_to_quat
from drivers.sim.trajectory import TruthState

# Tumble rates (rad/s): a person turning the unit slowly; incommensurate periods of
# 19 s, 29 s and 13 s, so the body passes through every orientation within ~40 s.
TUMBLE_RATES_RAD_S = (2 * math.pi / 19.0, 2 * math.pi / 29.0, 2 * math.pi / 13.0)
SHAKE_AMPLITUDE_RAD = math.radians(6.0)
SHAKE_FREQ_HZ = 1.5


def quat_for_sensor_up(
    up_sensor: Sequence[float], mounting: str | np.ndarray = DEFAULT_MOUNTING, yaw_rad: float = 0.0
) -> np.ndarray:
    """Body -> NED attitude in which the sensor-axes direction ``up_sensor`` points up
    (NED -z), then turned by ``yaw_rad`` about the vertical."""
    u = np.asarray(up_sensor, float)
    u = u / np.linalg.norm(u)
    v = resolve_mounting(mounting) @ u  # in body axes
    w = np.array([0.0, 0.0, -1.0])
    axis = np.cross(v, w)
    s, c = float(np.linalg.norm(axis)), float(v @ w)
    if s < 1e-12:
        if c > 0:
            R = np.eye(3)
        else:  # upside down: half a turn about any horizontal body axis
            perp = np.cross(v, [1.0, 0.0, 0.0])
            if np.linalg.norm(perp) < 1e-6:
                perp = np.cross(v, [0.0, 1.0, 0.0])
            perp /= np.linalg.norm(perp)
            R = 2.0 * np.outer(perp, perp) - np.eye(3)
    else:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * (K @ K)
    return rotmat_to_quat(elementary_rotmat(2, yaw_rad) @ R)


class PoseTrajectory:
    """See the module docstring. Starts held level (``quat`` default: identity)."""

    def __init__(self, quat_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
                 mounting: str | np.ndarray = DEFAULT_MOUNTING, duration_s: float = 3600.0):
        self.mounting = mounting
        self._duration_s = float(duration_s)
        self._starts: list[float] = [0.0]
        self._modes: list[tuple] = [("hold", np.asarray(quat_wxyz, float))]

    @property
    def duration_s(self) -> float:
        return self._duration_s

    # -- commands -----------------------------------------------------------------------
    def _push(self, t_s: float, mode: tuple) -> None:
        t = max(float(t_s), self._starts[-1])
        if t == self._starts[-1] and len(self._starts) > 1:
            self._modes[-1] = mode
            return
        self._starts.append(t)
        self._modes.append(mode)

    def attitude_at(self, t_s: float) -> np.ndarray:
        return self.state(t_s).quat_wxyz

    def hold(self, t_s: float, quat_wxyz: Sequence[float]) -> None:
        q = np.asarray(quat_wxyz, float)
        self._push(t_s, ("hold", q / np.linalg.norm(q)))

    def hold_up(self, t_s: float, up_sensor: Sequence[float], yaw_rad: float = 0.0) -> None:
        self.hold(t_s, quat_for_sensor_up(up_sensor, self.mounting, yaw_rad))

    def shake(self, t_s: float, amplitude_rad: float = SHAKE_AMPLITUDE_RAD, freq_hz: float = SHAKE_FREQ_HZ) -> None:
        """Rock about a horizontal-ish body axis around the attitude held at ``t_s``."""
        q0 = self.attitude_at(t_s)
        self._push(t_s, ("shake", q0, float(t_s), float(amplitude_rad), 2 * math.pi * float(freq_hz)))

    def tumble(self, t_s: float, rates_rad_s: Sequence[float] = TUMBLE_RATES_RAD_S) -> None:
        q0 = self.attitude_at(t_s)
        self._push(t_s, ("tumble", q0, float(t_s), tuple(float(r) for r in rates_rad_s)))

    # -- Trajectory ---------------------------------------------------------------------
    def state(self, t_s: float) -> TruthState:
        t = max(0.0, float(t_s))
        mode = self._modes[bisect.bisect_right(self._starts, t) - 1]
        kind = mode[0]
        if kind == "hold":
            q, rate = mode[1], np.zeros(3)
        elif kind == "shake":
            _, q0, t0, amp, w = mode
            tau = t - t0
            axis = np.array([1.0, 1.0, 0.3]) / math.sqrt(2.09)
            q = quat_compose(q0, quat_from_axis_angle(axis, amp * math.sin(w * tau)))
            rate = axis * amp * w * math.cos(w * tau)
        else:  # tumble: q = q0 (x) qz(a tau) (x) qy(b tau) (x) qx(c tau)
            _, q0, t0, (a, b, c) = mode
            tau = t - t0
            al, be, ga = a * tau, b * tau, c * tau
            q = q0
            for axis, angle in (((0, 0, 1), al), ((0, 1, 0), be), ((1, 0, 0), ga)):
                q = quat_compose(q, quat_from_axis_angle(axis, angle))
            rx, ry = elementary_rotmat(0, ga), elementary_rotmat(1, be)
            rate = rx.T @ ry.T @ np.array([0.0, 0.0, a]) + rx.T @ np.array([0.0, b, 0.0]) + np.array([c, 0.0, 0.0])
        z = np.zeros(3)
        return TruthState(t_s=t, pos_ned_m=z, vel_ned_m_s=z.copy(), acc_ned_m_s2=z.copy(),
                          quat_wxyz=np.asarray(q, float), rate_body_rad_s=np.asarray(rate, float))


def calibration_demo_error_model(seed: int = 0) -> ErrorModel:
    """``ErrorModel.default(seed)`` (noise, gyro errors, bias random walk, clock) with the
    raw installation errors a calibration removes: accelerometer scale 1 +- 2 %,
    misalignment entries N(0, 1 %), bias +-0.3 m/s^2; magnetometer hard iron +-15 uT and a
    symmetric soft iron with diagonal 1 +- 5 % and off-diagonal +-3 % (AK8975 axes)."""
    base = ErrorModel.default(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2718]))
    mis = np.eye(3) + rng.normal(0.0, 0.01, (3, 3)) * (1 - np.eye(3))
    soft = np.diag(1.0 + rng.uniform(-0.05, 0.05, 3))
    off = rng.uniform(-0.03, 0.03, 3)
    soft[0, 1] = soft[1, 0] = off[0]
    soft[0, 2] = soft[2, 0] = off[1]
    soft[1, 2] = soft[2, 1] = off[2]
    t3 = lambda v: tuple(float(x) for x in v)  # noqa: E731
    return dataclasses.replace(
        base,
        accel_scale=t3(1.0 + rng.uniform(-0.02, 0.02, 3)),
        accel_misalign=tuple(t3(r) for r in mis),
        accel_bias_m_s2=t3(rng.uniform(-0.3, 0.3, 3)),
        mag_hard_iron_ut=t3(rng.uniform(-15.0, 15.0, 3)),
        mag_soft_iron=tuple(t3(r) for r in soft),
    )


# AK8975 axes <-> accel/gyro sensor axes (the driver's remap; a symmetric permutation).
AK_TO_SENSOR = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def expected_calibration(errors: ErrorModel) -> dict[str, np.ndarray]:
    """What a perfect calibration recovers from ``errors``, in sensor axes: ``accel_T``
    (lower-triangular representative of A M), ``accel_bias_m_s2``, ``gyro_bias_rad_s``
    (the constant part), ``mag_hard_iron_ut`` and ``mag_soft_iron_inv`` (the raw
    ellipsoid's soft iron in sensor axes, inverted: the fit's W up to a scale)."""
    T_true = np.diag(errors.accel_scale) @ np.asarray(errors.accel_misalign, float)
    P = AK_TO_SENSOR
    S = P @ np.asarray(errors.mag_soft_iron, float) @ P
    return {
        "accel_T": np.linalg.cholesky(T_true @ T_true.T),
        "accel_T_true": T_true,
        "accel_bias_m_s2": np.asarray(errors.accel_bias_m_s2, float),
        "gyro_bias_rad_s": np.asarray(errors.gyro_bias_rad_s, float),
        "mag_hard_iron_ut": P @ np.asarray(errors.mag_hard_iron_ut, float),
        "mag_soft_iron_inv": np.linalg.inv(S),
    }


__all__ = [
    "AK_TO_SENSOR",
    "PoseTrajectory",
    "calibration_demo_error_model",
    "expected_calibration",
    "quat_for_sensor_up",
    "rotmat_to_quat",
]
