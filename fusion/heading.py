"""Heading from the magnetometer (paper IV.2, eq 17), tilt-compensated.

Pipeline: iron-corrected body field (eq 6, ``fusion.calibration.correct_mag_iron``) ->
tilt compensation with roll/pitch -> magnetic heading in [0, 360) deg -> the paper's
quadrant correction table (eq 17) -> + declination -> true heading.

Tilt compensation (standard, ZYX): rotate the body field into the level frame,
``m_n = m_x cos(theta) + (m_y sin(phi) + m_z cos(phi)) sin(theta)``,
``m_e = m_y cos(phi) - m_z sin(phi)``, heading ``= atan2(-m_e, m_n)`` (0 = magnetic north,
positive clockwise seen from above, as yaw in NED).

The quadrant table is applied to the MAGNETIC heading (compass deviation is a function of
the vehicle's magnetic heading), before the declination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frames import wrap_pi


def tilt_compensated_heading_rad(
    mag_body: np.ndarray, roll_rad: float, pitch_rad: float
) -> float:
    """Magnetic heading (rad, (-pi, pi]) of a body with the given roll/pitch from its
    body-frame (FRD) field. Units of the field do not matter; NaN if the horizontal
    component vanishes or the input is non-finite."""
    mx, my, mz = float(mag_body[0]), float(mag_body[1]), float(mag_body[2])
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    m_n = mx * cp + (my * sr + mz * cr) * sp
    m_e = my * cr - mz * sr
    if not (math.isfinite(m_n) and math.isfinite(m_e)) or (m_n == 0.0 and m_e == 0.0):
        return math.nan
    return math.atan2(-m_e, m_n)


@dataclass(frozen=True, slots=True)
class QuadrantCorrection:
    """Eq 17: ``Yaw' = Yaw * gain_i`` for ``bounds[i] <= Yaw < bounds[i+1]`` (degrees).

    ``bounds_deg`` are the paper's a, b, c, d, e (strictly increasing); headings outside
    [a, e) pass unchanged. The default (0, 90, 180, 270, 360) with unit gains is the
    identity. The paper leaves a..e and the gains Omega_a1..a4 to experiment; fit them with
    ``fit_quadrant_gains``. Note the multiplicative form is discontinuous at the bounds
    unless neighbouring gains agree there (as printed; kept).
    """

    bounds_deg: tuple[float, float, float, float, float] = (0.0, 90.0, 180.0, 270.0, 360.0)
    gains: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.bounds_deg) != 5 or len(self.gains) != 4:
            raise ValueError("need 5 bounds (a..e) and 4 gains")
        if not all(math.isfinite(v) for v in (*self.bounds_deg, *self.gains)):
            raise ValueError("bounds and gains must be finite")
        if any(b1 <= b0 for b0, b1 in zip(self.bounds_deg, self.bounds_deg[1:])):
            raise ValueError("bounds must be strictly increasing")
        if any(g <= 0 for g in self.gains):
            raise ValueError("gains must be > 0")

    def __call__(self, yaw_deg: float) -> float:
        """Corrected heading in [0, 360) deg."""
        b = self.bounds_deg
        for i in range(4):
            if b[i] <= yaw_deg < b[i + 1]:
                return (yaw_deg * self.gains[i]) % 360.0
        return yaw_deg % 360.0


def fit_quadrant_gains(
    measured_deg: np.ndarray,
    true_deg: np.ndarray,
    bounds_deg: tuple[float, float, float, float, float] = (0.0, 90.0, 180.0, 270.0, 360.0),
) -> QuadrantCorrection:
    """Least-squares eq 17 gains from pairs of (measured, known) headings in degrees.

    Per interval i: ``gain_i = sum(m t) / sum(m^2)`` over the measured headings m in
    [b_i, b_i+1), where t is the true heading unwrapped to within 180 deg of m (so a true
    2 deg against a measured 358 deg counts as 362). Intervals without data keep gain 1.
    """
    m = np.asarray(measured_deg, dtype=float).ravel() % 360.0
    t = np.asarray(true_deg, dtype=float).ravel()
    if m.shape != t.shape:
        raise ValueError("measured and true must have the same length")
    t = m + ((t - m + 180.0) % 360.0 - 180.0)
    gains = []
    for i in range(4):
        sel = (m >= bounds_deg[i]) & (m < bounds_deg[i + 1])
        den = float(np.sum(m[sel] ** 2))
        gains.append(float(np.sum(m[sel] * t[sel]) / den) if den > 0 else 1.0)
    return QuadrantCorrection(tuple(bounds_deg), tuple(gains))  # type: ignore[arg-type]


def true_heading_rad(
    mag_body: np.ndarray,
    roll_rad: float,
    pitch_rad: float,
    declination_deg: float = 0.0,
    quadrant: QuadrantCorrection = QuadrantCorrection(),
) -> float:
    """True heading (rad, (-pi, pi]): tilt compensation, eq 17 on the magnetic heading in
    [0, 360) deg, then + declination (degrees, east positive). NaN if undefined."""
    h = tilt_compensated_heading_rad(mag_body, roll_rad, pitch_rad)
    if math.isnan(h):
        return h
    mag_deg = quadrant(math.degrees(h) % 360.0)
    return wrap_pi(math.radians(mag_deg + declination_deg))
