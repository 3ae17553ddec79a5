"""Strapdown navigation part of the paper: eq 18 DCM, gravity removal, eq 19 velocity.

- eq 18: ``C_b^n`` from roll phi, pitch theta, yaw psi, the standard aerospace ZYX DCM
  ``C = Rz(psi) Ry(theta) Rx(phi)`` (the printed prose swaps the roll/pitch symbols and
  C22 has a ``cos`` where ``sin(phi)`` belongs; see docs/deviations.md).
- gravity removal: ``linacc_ned = C_b^n f_body + g_ned`` with ``g_ned = (0, 0, +g)``; at
  rest ``f_body = C^T (0, 0, -g)`` so the result is exactly 0.
- eq 19: ``linvel_ned = integral(linacc_ned) dt``, rectangle rule per IMU step.
"""

from __future__ import annotations

import math

import numpy as np


def dcm_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Eq 18 (corrected): body FRD -> NED direction cosine matrix, ZYX."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cp * cy, -cr * sy + sr * sp * cy, sr * sy + cr * sp * cy],
            [cp * sy, cr * cy + sr * sp * sy, -sr * cy + cr * sp * sy],  # C22 corrected
            [-sp, sr * cp, cr * cp],
        ]
    )


def linear_accel_ned(
    dcm_b2n: np.ndarray, specific_force_body_m_s2: np.ndarray, gravity_m_s2: float
) -> np.ndarray:
    """``C_b^n f + (0, 0, g)``: kinematic acceleration in NED (m/s^2)."""
    a = dcm_b2n @ np.asarray(specific_force_body_m_s2, dtype=float)
    a[2] += gravity_m_s2
    return a


class VelocityIntegrator:
    """Eq 19 on floats: ``v += a dt`` per step. The paper integrates open loop (which
    diverges in seconds with MEMS sensors); the navigator re-anchors it to GPS velocity
    (``anchor``) and optionally leaks the down component towards 0 (``leak_down``)."""

    __slots__ = ("vn", "ve", "vd")

    def __init__(self, v0_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.vn, self.ve, self.vd = (float(v) for v in v0_ned_m_s)

    def integrate(self, an: float, ae: float, ad: float, dt_s: float) -> None:
        self.vn += an * dt_s
        self.ve += ae * dt_s
        self.vd += ad * dt_s

    def anchor(self, vn: float | None, ve: float | None, vd: float | None) -> None:
        """Replace the components that are given (None keeps the integrated one)."""
        if vn is not None:
            self.vn = float(vn)
        if ve is not None:
            self.ve = float(ve)
        if vd is not None:
            self.vd = float(vd)

    def leak_down(self, dt_s: float, tau_s: float) -> None:
        """First-order decay of v_down towards 0 with time constant ``tau_s`` (inf: none)."""
        if tau_s > 0 and math.isfinite(tau_s):
            self.vd *= math.exp(-dt_s / tau_s)

    @property
    def v_ned_m_s(self) -> tuple[float, float, float]:
        return (self.vn, self.ve, self.vd)

    def is_finite(self) -> bool:
        return math.isfinite(self.vn) and math.isfinite(self.ve) and math.isfinite(self.vd)


def linear_accel_ned_from_euler(
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    fx: float,
    fy: float,
    fz: float,
    gravity_m_s2: float,
) -> tuple[float, float, float]:
    """Same as ``linear_accel_ned(dcm_from_euler(roll, pitch, yaw), f, g)`` on floats (the
    navigator's hot path: no 3x3 array per IMU sample)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    an = cp * cy * fx + (-cr * sy + sr * sp * cy) * fy + (sr * sy + cr * sp * cy) * fz
    ae = cp * sy * fx + (cr * cy + sr * sp * sy) * fy + (-sr * cy + cr * sp * sy) * fz
    ad = -sp * fx + sr * cp * fy + cr * cp * fz + gravity_m_s2
    return an, ae, ad
