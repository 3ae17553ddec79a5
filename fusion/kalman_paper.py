"""The paper's linear position Kalman filter, eq 20-22, on ``filterpy.kalman.KalmanFilter``.

State ``x = [lat deg, lon deg, alt m]`` (altitude MSL like the fix, positive up),
``F = A = I``, ``H = I``, control ``u = M_m2d v_ned`` (eq 21: deg/s, deg/s, m/s) with
``B = dt I`` per step (eq 22's "B is the integration factor"). The third entry of ``u`` is
``-v_down`` because the altitude is positive up (eq 20's printed ``1`` would integrate
altitude downwards). z is the GPS fix.

Noise design (the paper leaves Q, R as design parameters):

- Q: random-walk densities, ``Q = diag(q_h dt, q_h dt, q_v dt)`` in m^2 converted to
  deg^2, so tuning does not depend on the IMU rate (a constant per-step Q, as printed,
  would make the filter trust GPS ten times more at 1 kHz than at 100 Hz).
- R: from the fix's 1-sigma accuracies when present (``h_acc_m`` is the horizontal
  radius, so sigma_n = sigma_e = h_acc / sqrt(2), matching ``NavEstimate.h_acc_m``;
  ``v_acc_m`` for altitude), else the settings defaults; metres converted to degrees with
  the exact radii at the current latitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geodesy import D2R, m2d_factors, meridian_radius_m, prime_vertical_radius_m, wrap_lon_deg

_NO_ALT_STD_M = 1.0e4  # sigma used to make an altitude-less (2D) fix leave altitude alone


@dataclass(frozen=True, slots=True)
class PaperKalmanSettings:
    """Q and R design values (units in the names). ``exact_m2d`` selects eq 20's exact
    radii (default) or the printed crude radius model."""

    q_horiz_m2_s: float = 0.05  # horizontal position random-walk density, m^2/s per axis
    q_vert_m2_s: float = 0.1  # vertical position random-walk density, m^2/s
    gps_h_std_m: float = 2.5  # per-axis N/E sigma when the fix gives no h_acc
    gps_v_std_m: float = 5.0  # altitude sigma when the fix gives no v_acc
    min_gps_std_m: float = 0.05  # floor on any reported accuracy (guards a claimed 0)
    initial_alt_std_m: float = 100.0  # altitude sigma when the first fix has no altitude
    exact_m2d: bool = True

    def __post_init__(self) -> None:
        for name in ("q_horiz_m2_s", "q_vert_m2_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        for name in ("gps_h_std_m", "gps_v_std_m", "min_gps_std_m", "initial_alt_std_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0")


def _m_per_deg(lat_deg: float, alt_m: float) -> tuple[float, float]:
    """Metres per degree of latitude and of longitude (exact radii)."""
    rn = (meridian_radius_m(lat_deg) + alt_m) * D2R
    re = (prime_vertical_radius_m(lat_deg) + alt_m) * max(math.cos(lat_deg * D2R), 1e-9) * D2R
    return rn, re


class PaperKalman:
    """Eq 22 with A = H = I, B = dt I. Uninitialised until ``initialise`` (the first fix)."""

    def __init__(self, settings: PaperKalmanSettings | None = None) -> None:
        # imported here: filterpy pulls in scipy.stats (~0.6 s), which the robust profile
        # (it imports this module for the shared counters) never needs
        from filterpy.kalman import KalmanFilter

        self.settings = settings or PaperKalmanSettings()
        self.kf = KalmanFilter(dim_x=3, dim_z=3, dim_u=3)
        self.kf.F = np.eye(3)  # A
        self.kf.H = np.eye(3)
        self.initialised = False
        # Preallocated per-step matrices (filled in place in the hot path).
        self._B = np.zeros((3, 3))
        self._Q = np.zeros((3, 3))
        self._u = np.zeros((3, 1))
        self._R = np.zeros((3, 3))
        self._z = np.zeros((3, 1))

    # ------------------------------------------------------------ helpers
    @property
    def lat_deg(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def lon_deg(self) -> float:
        return float(self.kf.x[1, 0])

    @property
    def alt_m(self) -> float:
        return float(self.kf.x[2, 0])

    def measurement_std_m(
        self, h_acc_m: float | None, v_acc_m: float | None, has_alt: bool
    ) -> tuple[float, float, float]:
        """Per-axis (N, E, up) 1-sigma of a fix in metres."""
        s = self.settings
        if h_acc_m is not None and math.isfinite(h_acc_m):
            sh = max(float(h_acc_m) / math.sqrt(2.0), s.min_gps_std_m)
        else:
            sh = s.gps_h_std_m
        if not has_alt:
            sv = _NO_ALT_STD_M
        elif v_acc_m is not None and math.isfinite(v_acc_m):
            sv = max(float(v_acc_m), s.min_gps_std_m)
        else:
            sv = s.gps_v_std_m
        return sh, sh, sv

    def _fill_R(self, lat_deg: float, alt_m: float, std_m: tuple[float, float, float]) -> None:
        mn, me = _m_per_deg(lat_deg, alt_m)
        self._R[0, 0] = (std_m[0] / mn) ** 2
        self._R[1, 1] = (std_m[1] / me) ** 2
        self._R[2, 2] = std_m[2] ** 2

    # ------------------------------------------------------------ eq 22
    def initialise(
        self, lat_deg: float, lon_deg: float, alt_m: float | None, std_m: tuple[float, float, float]
    ) -> None:
        """First fix sets x; P = R of that fix (altitude: ``initial_alt_std_m`` if None)."""
        a = 0.0 if alt_m is None else float(alt_m)
        sv = self.settings.initial_alt_std_m if alt_m is None else std_m[2]
        self.kf.x = np.array([[float(lat_deg)], [wrap_lon_deg(float(lon_deg))], [a]])
        self._fill_R(lat_deg, a, (std_m[0], std_m[1], sv))
        self.kf.P = self._R.copy()
        self.initialised = True

    def predict(self, v_ned_m_s: tuple[float, float, float], dt_s: float) -> None:
        """``x- = x + B u``, ``P- = P + Q`` with ``u = M_m2d v`` (eq 21) and ``B = dt I``.

        Specialised (the hot path: once per IMU sample, up to 1 kHz): with ``F = I``,
        ``B = dt I`` and a diagonal ``Q``, filterpy's general ``predict`` (``F x + B u``,
        ``F P F^T + Q``: four 3x3 products, four new arrays, plus the ``x_prior`` /
        ``P_prior`` copies) reduces to three scalar adds on x and three on the diagonal
        of P. It is done in place on ``self.kf.x`` / ``self.kf.P``, in the same operation
        order as the general products (``u = f v``, then ``dt u``, then ``x + dt u``;
        ``P_ii + Q_ii``), so the result is bit-identical to
        ``kf.predict(u=u, B=dt I, Q=Q)`` for finite values (the products only add exact
        zeros; a NaN in one state entry is not smeared into the others, which
        ``is_finite`` reports either way). ``kf`` stays the state container and
        ``update`` still uses filterpy's ``update``. ``kf.x_prior`` / ``kf.P_prior`` are
        not refreshed by this path (nothing reads them). ``self._u``, ``self._B`` and
        ``self._Q`` are still filled, so they hold the last step's values as before."""
        x = self.kf.x
        lat, alt = x[0, 0], x[2, 0]
        lat = float(lat)
        alt = float(alt)
        f_lat, f_lon, f_alt = m2d_factors(lat, exact=self.settings.exact_m2d, alt_m=alt)
        u0 = f_lat * v_ned_m_s[0]
        u1 = f_lon * v_ned_m_s[1]
        u2 = f_alt * v_ned_m_s[2]  # f_alt = -1: altitude rate = -v_down
        s = self.settings
        mn, me = _m_per_deg(lat, alt)
        q0 = s.q_horiz_m2_s * dt_s / (mn * mn)
        q1 = s.q_horiz_m2_s * dt_s / (me * me)
        q2 = s.q_vert_m2_s * dt_s
        u = self._u
        u[0, 0] = u0
        u[1, 0] = u1
        u[2, 0] = u2
        B = self._B
        B[0, 0] = B[1, 1] = B[2, 2] = dt_s
        Q = self._Q
        Q[0, 0] = q0
        Q[1, 1] = q1
        Q[2, 2] = q2
        x[0, 0] = lat + dt_s * u0
        lon = float(x[1, 0]) + dt_s * u1
        x[2, 0] = alt + dt_s * u2
        P = self.kf.P
        P[0, 0] += q0
        P[1, 1] += q1
        P[2, 2] += q2
        x[1, 0] = lon if -180.0 <= lon < 180.0 else wrap_lon_deg(lon)

    def update(
        self, lat_deg: float, lon_deg: float, alt_m: float | None, std_m: tuple[float, float, float]
    ) -> None:
        """Eq 22 measurement update with z = the fix. The longitude is unwrapped next to the
        state before the innovation (antimeridian), and the state wrapped back after.
        Without altitude, z_alt = x_alt with a huge sigma (no altitude information)."""
        x = self.kf.x
        z = self._z
        z[0, 0] = float(lat_deg)
        z[1, 0] = float(x[1, 0]) + wrap_lon_deg(float(lon_deg) - float(x[1, 0]))
        z[2, 0] = float(x[2, 0]) if alt_m is None else float(alt_m)
        self._fill_R(float(x[0, 0]), float(x[2, 0]), std_m)
        self.kf.update(z, R=self._R)
        self.kf.x[1, 0] = wrap_lon_deg(float(self.kf.x[1, 0]))

    def pos_std_ned_m(self) -> tuple[float, float, float]:
        """sqrt of diag(P) converted back to metres (N, E, D)."""
        P = self.kf.P
        mn, me = _m_per_deg(self.lat_deg, self.alt_m)
        return (
            math.sqrt(max(P[0, 0], 0.0)) * mn,
            math.sqrt(max(P[1, 1], 0.0)) * me,
            math.sqrt(max(P[2, 2], 0.0)),
        )

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.kf.x)) and np.all(np.isfinite(self.kf.P)))
