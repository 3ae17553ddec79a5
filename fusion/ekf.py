"""Loosely coupled error-state EKF, 15 states (17 with the IMU mount states; profile "robust").

Nominal state (propagated with the IMU, full non-linear):
  ``p`` position NED (m) about a local origin, ``v`` velocity NED (m/s), ``q`` attitude
  (Hamilton, scalar first, body FRD -> NED), ``bg`` gyro bias (rad/s), ``ba`` accelerometer
  bias (m/s^2).

Error state (the Kalman filter's, 15): ``dx = [dp(3), dv(3), dtheta(3), dbg(3), dba(3)]``
with the attitude error a small rotation vector *in NED* (a "global" error):
``q_true = Exp(dtheta) (x) q``, i.e. ``R_true = (I + [dtheta]x) R``.

References: J. Sola, "Quaternion kinematics for the error-state Kalman filter" (2017),
sec. 5.3 (nominal and error-state kinematics), 7.2 (global angular error: the F blocks
below are his eq. 7.22-7.25 form), 6.2-6.3 (injection and reset); P. D. Groves,
"Principles of GNSS, Inertial, and Multisensor Integrated Navigation Systems", 2nd ed.,
ch. 14.2 (local-navigation-frame INS error model; Earth rate and transport rate are
neglected here: < 1e-4 rad/s, far below the MEMS gyro noise this filter is built for).

Continuous error dynamics (neglecting Earth rotation):

    dp'  = dv
    dv'  = -[R (a_m - ba)]x dtheta - R dba - R n_a
    dth' = -R dbg - R n_g
    dbg' = n_wg,   dba' = n_wa

Discretised to first order, ``F = I + A dt`` (plus the ``dt^2/2`` terms of the position
step, which matches the nominal trapezoid integration); the process noise is
``Qd = diag(0, sa^2 dt, sg^2 dt, swg^2 dt, swa^2 dt)`` with the noise densities of
``EkfSettings`` (``R sigma^2 I R^T = sigma^2 I``: isotropic noise needs no rotation).
The covariance may be propagated every N IMU samples (``cov_predict_every_n``): the
specific force is averaged over the batch and ``F`` built for the summed dt.

Optional mount states (``EkfSettings.mount_states``, for the ground-vehicle non-holonomic
constraint): the IMU -> vehicle misalignment, pitch and yaw (rad), nominal ``mount``, error
states 15-16, random constants with a slow random walk. Only ``fuse_nonholonomic`` sees
them: it constrains the velocity in *vehicle* axes ``C v_b`` with
``C = Rz(yaw_m)^T Ry(pitch_m)^T`` (mount pitch +a: the IMU is pitched a nose-down against
the vehicle). Its noise is ``var + |v|^2 nhc_angle_var`` (the velocity direction wanders
from the vehicle axes by side slip and suspension pitch, an angle, so the velocity error
scales with the speed).

Updates: Joseph form ``P = (I-KH) P (I-KH)^T + K R K^T``, then symmetrised. Every update
computes the normalised innovation squared ``NIS = y^T S^-1 y`` and refuses the update
when NIS exceeds the gate (a chi-square quantile). After an accepted update the error is
injected into the nominal state and reset to zero; the attitude reset Jacobian
``G = I - [dtheta/2]x`` (Sola eq. 6.20) is taken as identity (its effect is second order
in the small injected angle).

Pure: no clocks, no I/O; dt is given by the caller. Hot path on Python floats; numpy only
for the 15x15 covariance.

Compiled core (``core`` at construction, ``fusion.navcore``): the nominal step, the
covariance propagation and the update's algebra run in ``fusion._navcore`` (C) where it
was built; the Python code here is the reference that tests/test_navcore.py holds it to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion import navcore

N_STATES = 15  # 17 with EkfSettings.mount_states (ErrorStateEkf.n)
IP, IV, ITH, IBG, IBA = 0, 3, 6, 9, 12  # first index of each error-state block
IMOUNT = 15  # mount pitch, yaw (only with mount_states)
_NOT_YAW = np.array([0, 1, 2, 3, 4, 5, ITH, ITH + 1])  # p, v, tilt (no yaw, no biases)


# ---------------------------------------------------------------- chi-square quantiles
def _chi2_cdf(x: float, dof: int) -> float:
    """Chi-square CDF for 1..3 degrees of freedom (closed forms)."""
    if x <= 0.0:
        return 0.0
    if dof == 1:
        return math.erf(math.sqrt(x / 2.0))
    if dof == 2:
        return 1.0 - math.exp(-x / 2.0)
    if dof == 3:
        return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)
    raise ValueError("dof must be 1, 2 or 3")


def chi2_ppf(prob: float, dof: int) -> float:
    """Chi-square quantile (inverse CDF) for 1..3 degrees of freedom, by bisection.

    The filter's gates use this instead of scipy (a dev-only dependency)."""
    if not (0.0 < prob < 1.0):
        raise ValueError("prob must be in (0, 1)")
    lo, hi = 0.0, 1.0
    while _chi2_cdf(hi, dof) < prob:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_cdf(mid, dof) < prob:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def _pos(v: float) -> bool:
    return math.isfinite(v) and v > 0


# ---------------------------------------------------------------- settings
@dataclass(frozen=True, slots=True)
class EkfSettings:
    """Noise model and initial uncertainty of ``ErrorStateEkf``. Units in the names.

    Noise densities are continuous-time (per square-root hertz): a white-noise sample
    std at rate f is ``density * sqrt(f)``. Defaults fit an MPU-9150-class MEMS IMU with
    margin for vibration and unmodelled scale/misalignment errors.
    """

    gyro_noise_rad_s_rthz: float = 1.0e-3  # angle random walk, rad/s/sqrt(Hz)
    # Attitude noise that grows with how fast the angular rate changes between samples
    # (taps, impacts, vibration): the gyro's samples are band-limited and sampled, so the
    # integrated attitude errs most where the rate moves fastest. Q_theta += (this *
    # |w_k - w_k-1|)^2 * dt on each axis. 0.014 /sqrt(Hz): on BROAD's 11 trials every value
    # from 0.005 to 0.04 lowers the inclination mean (0.593 -> 0.583..0.563 deg) and 0.005
    # to 0.02 the total too; 0.014 is the middle of that range (docs/robust.md, "Tilt").
    # 0 turns it off.
    gyro_rate_change_noise_rthz: float = 0.014
    accel_noise_m_s2_rthz: float = 2.0e-2  # velocity random walk, m/s^2/sqrt(Hz)
    gyro_bias_rw_rad_s2_rthz: float = 1.0e-4  # gyro bias random walk, rad/s^2/sqrt(Hz)
    accel_bias_rw_m_s3_rthz: float = 1.0e-3  # accel bias random walk, m/s^3/sqrt(Hz)
    init_pos_std_m: float = 10.0  # before the first fix replaces it
    init_vel_std_m_s: float = 0.5
    init_tilt_std_rad: float = 0.05  # roll/pitch after leveling
    init_yaw_std_rad: float = 0.5  # yaw without a heading source (reset when aligned)
    init_gyro_bias_std_rad_s: float = 0.005  # after the rest calibration
    init_accel_bias_std_m_s2: float = 0.2
    max_gyro_bias_rad_s: float = 0.3  # bias clamp (MPU-9150 ZRO is +-20 dps = 0.35 rad/s)
    max_accel_bias_m_s2: float = 2.0
    cov_predict_every_n: int = 1  # propagate P every N IMU samples (1 kHz IMU: ~5-10)
    # IMU -> vehicle mounting misalignment (pitch, yaw) as two more error states (17), used
    # only by the non-holonomic constraint: a phone or box on a windshield mount is pitched
    # by a few degrees, and "body v_y = v_z = 0" is then wrong by |v| * angle.
    mount_states: bool = False
    init_mount_std_rad: float = 0.1
    mount_rw_rad_rthz: float = 1.0e-5  # slow random walk (a mount may settle)
    max_mount_rad: float = 0.35
    max_pos_m: float = 1.0e7  # larger |p|: the state "exploded", reset
    max_vel_m_s: float = 500.0
    max_variance: float = 1.0e12  # larger diag(P): reset

    def __post_init__(self) -> None:
        for name in (
            "gyro_noise_rad_s_rthz",
            "accel_noise_m_s2_rthz",
            "gyro_bias_rw_rad_s2_rthz",
            "accel_bias_rw_m_s3_rthz",
            "init_pos_std_m",
            "init_vel_std_m_s",
            "init_tilt_std_rad",
            "init_yaw_std_rad",
            "init_gyro_bias_std_rad_s",
            "init_accel_bias_std_m_s2",
            "max_gyro_bias_rad_s",
            "max_accel_bias_m_s2",
            "max_pos_m",
            "max_vel_m_s",
            "max_variance",
            "init_mount_std_rad",
            "mount_rw_rad_rthz",
            "max_mount_rad",
        ):
            if not _pos(getattr(self, name)):
                raise ValueError(f"{name} must be finite and > 0")
        if not (isinstance(self.cov_predict_every_n, int) and self.cov_predict_every_n >= 1):
            raise ValueError("cov_predict_every_n must be an int >= 1")
        if not (math.isfinite(self.gyro_rate_change_noise_rthz) and self.gyro_rate_change_noise_rthz >= 0):
            raise ValueError("gyro_rate_change_noise_rthz must be finite and >= 0")


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """Diagnostics of one measurement update (filterpy habit: keep y, S and NIS)."""

    accepted: bool
    nis: float
    innovation: tuple[float, ...]
    gate: float


def _diag(values, m: int) -> list:
    """The m x m diagonal matrix of ``values[:m]`` as a row-major list of floats."""
    out = [0.0] * (m * m)
    for i in range(m):
        out[i * m + i] = float(values[i])
    return out


def _m3m(a: tuple, b: tuple) -> tuple:
    """3x3 product of row-major 9-tuples."""
    return tuple(a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j]
                 for i in range(3) for j in range(3))


def _m3v(a: tuple, x) -> tuple:
    """3x3 (row-major 9-tuple) times a 3-vector."""
    return tuple(a[3 * i] * x[0] + a[3 * i + 1] * x[1] + a[3 * i + 2] * x[2] for i in range(3))


def rotmat_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    """Row-major R(q) (body -> NED) as 9 floats (hot path; same as frames.quat_to_rotmat)."""
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    return (
        ww + xx - yy - zz, 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), ww - xx + yy - zz, 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), ww - xx - yy + zz,
    )  # fmt: skip


def integrate_nominal(
    p: list[float],
    v: list[float],
    q: list[float],
    wx: float,
    wy: float,
    wz: float,
    fx: float,
    fy: float,
    fz: float,
    g: float,
    dt: float,
) -> tuple[float, float, float]:
    """One nominal-state step in place (Sola sec. 5.3.1): bias-corrected rate ``w`` and
    specific force ``f`` (body), gravity ``g`` (NED down, m/s^2). Position with the
    trapezoid of the acceleration, velocity with the acceleration at the start attitude,
    quaternion with the exact exponential of the body rotation increment
    (``q <- q (x) Exp(w dt)``). Returns the NED specific force used."""
    qw, qx, qy, qz = q
    r = rotmat_from_quat(qw, qx, qy, qz)
    fn = r[0] * fx + r[1] * fy + r[2] * fz
    fe = r[3] * fx + r[4] * fy + r[5] * fz
    fd = r[6] * fx + r[7] * fy + r[8] * fz
    an, ae, ad = fn, fe, fd + g
    hdt2 = 0.5 * dt * dt
    p[0] += v[0] * dt + an * hdt2
    p[1] += v[1] * dt + ae * hdt2
    p[2] += v[2] * dt + ad * hdt2
    v[0] += an * dt
    v[1] += ae * dt
    v[2] += ad * dt
    ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
    if ang > 1e-12:
        s = math.sin(0.5 * ang) / ang * dt
        c = math.cos(0.5 * ang)
    else:
        s = 0.5 * dt
        c = 1.0
    dx, dy, dz = wx * s, wy * s, wz * s
    nw = qw * c - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * c + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * c + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * c
    n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    q[0], q[1], q[2], q[3] = nw * n, nx * n, ny * n, nz * n
    return fn, fe, fd


def quat_yaw_sensitivity(q: list[float]) -> tuple[float, float, float]:
    """d(yaw)/d(dtheta) of the ZYX yaw ``atan2(R10, R00)`` for a global (NED) attitude
    error: ``[-R00 R20, -R10 R20, R00^2 + R10^2] / (R00^2 + R10^2)``."""
    r = rotmat_from_quat(*q)
    r00, r10, r20 = r[0], r[3], r[6]
    den = r00 * r00 + r10 * r10
    if den < 1e-9:
        return 0.0, 0.0, 1.0  # pitch +-90 deg: yaw undefined, use the vertical component
    return -r00 * r20 / den, -r10 * r20 / den, 1.0


def quat_yaw(q: list[float]) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap_pi(a: float) -> float:
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


class ErrorStateEkf:
    """The 15-state error-state EKF. Public textbook names: nominal ``p, v, q, bg, ba``
    (lists of floats), error covariance ``P`` (15x15), last update diagnostics in
    ``last``. See the module docstring for the models."""

    def __init__(self, settings: EkfSettings | None = None, *, core: str = "auto") -> None:
        self.settings = settings or EkfSettings()
        s = self.settings
        # the compiled kernels (built-in functions: a filter stays copyable and picklable),
        # or None for the Python reference
        mod = navcore.resolve(core)
        self.core = "reference" if mod is None else "compiled"
        # the nominal step of this core (``integrate_nominal``'s signature; the output
        # predictor of ``fusion.robust`` uses it too)
        self.integrate_nominal = integrate_nominal if mod is None else mod.integrate_nominal
        self._k_cov = None if mod is None else mod.cov_propagate
        self._k_update = None if mod is None else mod.joseph_update
        self._k_inject = None if mod is None else mod.inject
        self._k_healthy = None if mod is None else mod.healthy
        self._keep_cache: dict = {}
        self._sg2 = s.gyro_noise_rad_s_rthz**2
        self._sdw2 = s.gyro_rate_change_noise_rthz**2
        self._w_prev: tuple[float, float, float] | None = None  # the last bias-corrected rate
        self._sa2 = s.accel_noise_m_s2_rthz**2
        self._swg2 = s.gyro_bias_rw_rad_s2_rthz**2
        self._swa2 = s.accel_bias_rw_m_s3_rthz**2
        self.n = N_STATES + (2 if s.mount_states else 0)
        self._F = np.eye(self.n)
        self._I = np.eye(self.n)
        self._swm2 = s.mount_rw_rad_rthz**2
        self.mount = [0.0, 0.0]  # IMU -> vehicle pitch, yaw (rad); kept over resets
        self.nhc_angle_var = 0.0  # rad^2: velocity direction vs vehicle axes (NHC noise * |v|^2)
        self.g = 9.80665
        self.reset(q=(1.0, 0.0, 0.0, 0.0))

    # ------------------------------------------------------------ state
    def reset(
        self,
        p: tuple[float, float, float] = (0.0, 0.0, 0.0),
        v: tuple[float, float, float] = (0.0, 0.0, 0.0),
        q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
        bg: tuple[float, float, float] = (0.0, 0.0, 0.0),
        ba: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        yaw_std_rad: float | None = None,
        gyro_bias_std_rad_s: float | None = None,
    ) -> None:
        s = self.settings
        self.p = [float(x) for x in p]
        self.v = [float(x) for x in v]
        n = math.sqrt(sum(float(x) * float(x) for x in q))
        self.q = [float(x) / n for x in q]
        self.bg = [float(x) for x in bg]
        self.ba = [float(x) for x in ba]
        ys = s.init_yaw_std_rad if yaw_std_rad is None else yaw_std_rad
        bgs = s.init_gyro_bias_std_rad_s if gyro_bias_std_rad_s is None else gyro_bias_std_rad_s
        d = [s.init_pos_std_m] * 3 + [s.init_vel_std_m_s] * 3
        d += [s.init_tilt_std_rad, s.init_tilt_std_rad, ys]
        d += [bgs] * 3 + [s.init_accel_bias_std_m_s2] * 3
        if self.n > N_STATES:
            d += [s.init_mount_std_rad] * 2
        self.P = np.diag(np.square(d))
        self._acc_n = 0
        self._acc_dt = 0.0
        self._acc_f = [0.0, 0.0, 0.0]
        self._acc_qdw = 0.0  # pending rate-change attitude variance (gyro_rate_change_noise)
        self.last: dict[str, UpdateResult] = {}
        self._H_last: tuple[int, object] | None = None  # (rows, H) of the last update

    @property
    def H_last(self) -> np.ndarray | None:
        """The last update's Jacobian (m x n), for tests and diagnostics."""
        if self._H_last is None:
            return None
        m, H = self._H_last
        return np.asarray(H, dtype=float).reshape(m, self.n)

    @property
    def yaw_rad(self) -> float:
        return quat_yaw(self.q)

    def std(self, i0: int, P: np.ndarray | None = None) -> tuple[float, float, float]:
        P = self.P if P is None else P
        return tuple(math.sqrt(max(0.0, float(P[i, i]))) for i in range(i0, i0 + 3))  # type: ignore[return-value]

    def yaw_std_rad(self, P: np.ndarray | None = None) -> float:
        h = np.array(quat_yaw_sensitivity(self.q))
        P = (self.P if P is None else P)[ITH : ITH + 3, ITH : ITH + 3]
        return math.sqrt(max(0.0, float(h @ P @ h)))

    def covariance_now(self) -> np.ndarray:
        """P with the pending (batched) propagation applied, without applying it: a pure
        query, so that reading the covariance (``estimate()``) never changes where the
        batches end, and with them the filter's numbers. ``self.P`` itself when nothing is
        pending (``cov_predict_every_n = 1``, the default)."""
        if self._acc_n == 0 or self._acc_dt <= 0.0:
            return self.P
        saved = (self.P, self._acc_n, self._acc_dt, list(self._acc_f))
        self.flush_covariance()
        now = self.P
        self.P, self._acc_n, self._acc_dt = saved[0], saved[1], saved[2]
        self._acc_f[:] = saved[3]
        return now

    def is_healthy(self) -> bool:
        """False when the state is non-finite or exploded (the caller resets)."""
        s = self.settings
        p, v = self.p, self.v
        if self._k_healthy is not None:
            return self._k_healthy(p, v, self.q, self.bg, self.ba, self.P, self.n,
                                   s.max_pos_m, s.max_vel_m_s, s.max_variance)
        tot = sum(p) + sum(v) + sum(self.q) + sum(self.bg) + sum(self.ba)
        if tot - tot != 0.0:  # a NaN or an infinity anywhere makes the sum non-finite
            return False
        if (max(abs(p[0]), abs(p[1]), abs(p[2])) > s.max_pos_m
                or max(abs(v[0]), abs(v[1]), abs(v[2])) > s.max_vel_m_s):
            return False
        tr = float(self.P.trace())
        if not math.isfinite(tr) or tr > s.max_variance:
            return False
        return True

    # ------------------------------------------------------------ prediction
    def predict(
        self,
        gyro_body_rad_s: tuple[float, float, float],
        accel_body_m_s2: tuple[float, float, float],
        dt_s: float,
    ) -> None:
        """Propagate the nominal state (every call) and the covariance (every
        ``cov_predict_every_n`` calls) with raw IMU rates/specific force."""
        bg, ba = self.bg, self.ba
        wx = gyro_body_rad_s[0] - bg[0]
        wy = gyro_body_rad_s[1] - bg[1]
        wz = gyro_body_rad_s[2] - bg[2]
        fx = accel_body_m_s2[0] - ba[0]
        fy = accel_body_m_s2[1] - ba[1]
        fz = accel_body_m_s2[2] - ba[2]
        fn, fe, fd = self.integrate_nominal(self.p, self.v, self.q, wx, wy, wz, fx, fy, fz, self.g, dt_s)
        if self._sdw2 > 0.0:
            wp = self._w_prev
            if wp is not None:  # bias-corrected rates: a bias update between steps is tiny
                dx, dy, dz = wx - wp[0], wy - wp[1], wz - wp[2]
                self._acc_qdw += self._sdw2 * (dx * dx + dy * dy + dz * dz) * dt_s
            self._w_prev = (wx, wy, wz)
        acc = self._acc_f
        acc[0] += fn * dt_s
        acc[1] += fe * dt_s
        acc[2] += fd * dt_s
        self._acc_dt += dt_s
        self._acc_n += 1
        if self._acc_n >= self.settings.cov_predict_every_n:
            self.flush_covariance()

    def flush_covariance(self) -> None:
        """Apply the pending (batched) covariance propagation. Called before every update."""
        dt = self._acc_dt
        if self._acc_n == 0 or dt <= 0.0:
            self._acc_n = 0
            return
        acc = self._acc_f
        fn, fe, fd = acc[0] / dt, acc[1] / dt, acc[2] / dt
        # the attitude noise density of this step: the angle random walk plus the pending
        # rate-change variance (gyro_rate_change_noise_rthz) spread over the step
        sg2 = self._sg2
        if self._acc_qdw > 0.0:
            sg2 += self._acc_qdw / dt
            self._acc_qdw = 0.0
        if self._k_cov is not None:
            P = np.empty_like(self.P)
            self._k_cov(self.P, P, self.n, self.q, fn, fe, fd, dt,
                        self._sa2, sg2, self._swg2, self._swa2, self._swm2)
            self.P = P
            self._acc_n = 0
            self._acc_dt = 0.0
            acc[0] = acc[1] = acc[2] = 0.0
            return
        r = rotmat_from_quat(*self.q)
        F = self._F
        # dp' = dv
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        # dv' = -[f_n]x dtheta - R dba
        F[3, 6], F[3, 7], F[3, 8] = 0.0, fd * dt, -fe * dt
        F[4, 6], F[4, 7], F[4, 8] = -fd * dt, 0.0, fn * dt
        F[5, 6], F[5, 7], F[5, 8] = fe * dt, -fn * dt, 0.0
        mr = np.array(r).reshape(3, 3) * (-dt)
        F[3:6, 12:15] = mr
        # dtheta' = -R dbg
        F[6:9, 9:12] = mr
        # second-order position terms of the trapezoid step (dp = dv dt + 1/2 dv' dt^2)
        F[0:3, 6:9] = F[3:6, 6:9] * (0.5 * dt)
        F[0:3, 12:15] = mr * (0.5 * dt)
        P = F @ self.P @ F.T
        qd = P.flat  # add the diagonal process noise in place
        n = self.n
        for i in range(N_STATES, n):
            qd[i * n + i] += self._swm2 * dt
        for i in range(3, 6):
            qd[i * n + i] += self._sa2 * dt
        for i in range(6, 9):
            qd[i * n + i] += sg2 * dt
        for i in range(9, 12):
            qd[i * n + i] += self._swg2 * dt
        for i in range(12, 15):
            qd[i * n + i] += self._swa2 * dt
        self.P = P
        self._acc_n = 0
        self._acc_dt = 0.0
        acc[0] = acc[1] = acc[2] = 0.0

    def inflate(self, i0: int, variance: float) -> None:
        """Add ``variance`` to the three diagonal entries of block ``i0`` (e.g. an IMU gap)."""
        for i in range(i0, i0 + 3):
            self.P[i, i] += variance

    # ------------------------------------------------------------ generic update
    def update(
        self,
        kind: str,
        y: np.ndarray,
        H: np.ndarray,
        R: np.ndarray,
        gate: float,
        *,
        correct_rows: slice | np.ndarray | None = None,
        force: bool = False,
    ) -> UpdateResult:
        """Gated Kalman update with innovation ``y = z - h(x)``. ``correct_rows`` limits the
        correction to those error states (the gain of the others is zeroed: a consistent,
        sub-optimal update thanks to the Joseph form). ``force`` skips the gate."""
        if self._k_update is not None:
            return self._update_compiled(kind, len(y), np.ascontiguousarray(y, dtype=float),
                                         np.ascontiguousarray(H, dtype=float),
                                         np.ascontiguousarray(R, dtype=float), gate, correct_rows, force)
        self.flush_covariance()
        self._H_last = (len(H), H)
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + R
        try:
            Sinv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            res = UpdateResult(False, math.inf, tuple(float(x) for x in y), gate)
            self.last[kind] = res
            return res
        nis = float(y @ Sinv @ y)
        if not math.isfinite(nis) or (not force and nis > gate):
            res = UpdateResult(False, nis if math.isfinite(nis) else math.inf, tuple(float(x) for x in y), gate)
            self.last[kind] = res
            return res
        K = PHt @ Sinv
        if correct_rows is not None:
            keep = np.zeros(self.n, dtype=bool)
            keep[correct_rows] = True
            K[~keep, :] = 0.0
        IKH = self._I - K @ H
        P = IKH @ P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        self._inject(K @ y)
        res = UpdateResult(True, nis, tuple(float(x) for x in y), gate)
        self.last[kind] = res
        return res

    def _keep_flags(self, correct_rows: slice | np.ndarray) -> bytes:
        """``update``'s ``correct_rows`` as n flag bytes (cached: the callers pass a few
        fixed slices and index arrays)."""
        key = ((correct_rows.start, correct_rows.stop, correct_rows.step)
               if isinstance(correct_rows, slice) else tuple(np.asarray(correct_rows).tolist()))
        flags = self._keep_cache.get(key)
        if flags is None:
            keep = np.zeros(self.n, dtype=np.uint8)
            keep[correct_rows] = 1
            flags = self._keep_cache[key] = keep.tobytes()
        return flags

    def _update_compiled(self, kind: str, m: int, y, H, R, gate: float,
                         correct_rows: slice | np.ndarray | None, force: bool) -> UpdateResult:
        """``update`` through ``fusion._navcore.joseph_update`` (the same gate, the same
        Joseph form and symmetrisation; the reference is the code of ``update``). ``y``,
        ``H`` (m x n), ``R`` (m x m): flat float lists or contiguous float64 arrays."""
        self.flush_covariance()
        self._H_last = (m, H)
        keep = None if correct_rows is None else self._keep_flags(correct_rows)
        P_new = np.empty_like(self.P)
        code, nis, dx = self._k_update(self.P, P_new, self.n, H, R, y, m, float(gate), force, keep)
        innovation = tuple(y) if isinstance(y, list) else tuple(y.tolist())
        if code <= 0:
            res = UpdateResult(False, nis if math.isfinite(nis) else math.inf, innovation, gate)
            self.last[kind] = res
            return res
        self.P = P_new
        s = self.settings
        self.q, mount = self._k_inject(self.p, self.v, self.bg, self.ba, self.q, self.mount, dx,
                                       s.max_gyro_bias_rad_s, s.max_accel_bias_m_s2, s.max_mount_rad)
        if mount is not None:
            self.mount = mount
        res = UpdateResult(True, nis, innovation, gate)
        self.last[kind] = res
        return res

    def _inject(self, dx: np.ndarray | list) -> None:
        s = self.settings
        d = dx if isinstance(dx, list) else dx.tolist()
        for i in range(3):
            self.p[i] += d[i]
            self.v[i] += d[3 + i]
            self.bg[i] = max(-s.max_gyro_bias_rad_s, min(s.max_gyro_bias_rad_s, self.bg[i] + d[9 + i]))
            self.ba[i] = max(-s.max_accel_bias_m_s2, min(s.max_accel_bias_m_s2, self.ba[i] + d[12 + i]))
        if self.n > N_STATES:
            mm = s.max_mount_rad
            self.mount = [max(-mm, min(mm, self.mount[k] + d[N_STATES + k])) for k in range(2)]
        tx, ty, tz = d[6], d[7], d[8]
        ang = math.sqrt(tx * tx + ty * ty + tz * tz)
        if ang > 1e-15:
            sh = math.sin(0.5 * ang) / ang
            dw, dxq, dyq, dzq = math.cos(0.5 * ang), tx * sh, ty * sh, tz * sh
            qw, qx, qy, qz = self.q
            # q <- Exp(dtheta) (x) q  (global error: left multiplication)
            nw = dw * qw - dxq * qx - dyq * qy - dzq * qz
            nx = dw * qx + dxq * qw + dyq * qz - dzq * qy
            ny = dw * qy - dxq * qz + dyq * qw + dzq * qx
            nz = dw * qz + dxq * qy - dyq * qx + dzq * qw
            n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
            self.q = [nw * n, nx * n, ny * n, nz * n]

    # ------------------------------------------------------------ observation models
    # Each model builds its Jacobian H (m x n, row-major), innovation y and noise R as
    # flat lists of Python floats (a few us; numpy's small-array calls cost tens of us
    # per update) and hands them to ``_fuse``: the compiled update takes them as they are,
    # the reference makes numpy arrays of them for ``update``.
    def _fuse(self, kind: str, m: int, H: list, y: list, R: list, gate: float, *,
              correct_rows: slice | np.ndarray | None = None, force: bool = False) -> UpdateResult:
        if self._k_update is not None:
            return self._update_compiled(kind, m, y, H, R, gate, correct_rows, force)
        return self.update(kind, np.array(y), np.array(H).reshape(m, self.n), np.array(R).reshape(m, m),
                           gate, correct_rows=correct_rows, force=force)

    def fuse_position(
        self,
        z_ned_m: tuple[float, float, float],
        var_ned_m2: tuple[float, float, float],
        gate: float,
        lever_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        use_down: bool = True,
        force: bool = False,
        correct_rows: slice | None = None,
    ) -> UpdateResult:
        """GPS antenna position: ``h = p + R l`` (``H_p = I``, ``H_theta = -[R l]x``)."""
        r = rotmat_from_quat(*self.q)
        l0, l1, l2 = (float(x) for x in lever_body_m)
        a0 = r[0] * l0 + r[1] * l1 + r[2] * l2
        a1 = r[3] * l0 + r[4] * l1 + r[5] * l2
        a2 = r[6] * l0 + r[7] * l1 + r[8] * l2
        p, n = self.p, self.n
        m = 3 if use_down else 2
        H = [0.0] * (m * n)
        #   H_theta = -[R l]x, rows of  [[0, a2, -a1], [-a2, 0, a0], [a1, -a0, 0]]
        H[0], H[6], H[7], H[8] = 1.0, 0.0, a2, -a1
        H[n + 1], H[n + 6], H[n + 7], H[n + 8] = 1.0, -a2, 0.0, a0
        y = [float(z_ned_m[0]) - (p[0] + a0), float(z_ned_m[1]) - (p[1] + a1)]
        if use_down:
            H[2 * n + 2], H[2 * n + 6], H[2 * n + 7], H[2 * n + 8] = 1.0, a1, -a0, 0.0
            y.append(float(z_ned_m[2]) - (p[2] + a2))
        return self._fuse("gps_pos", m, H, y, _diag(var_ned_m2, m), gate, force=force, correct_rows=correct_rows)

    def fuse_velocity(
        self,
        z_ned_m_s: tuple[float, float, float | None],
        var_ned_m2_s2: tuple[float, float, float],
        gate: float,
        lever_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rate_body_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        force: bool = False,
        correct_rows: slice | None = None,
    ) -> UpdateResult:
        """GPS antenna velocity: ``h = v + R (w x l)``; ``H_v = I``,
        ``H_theta = -[R (w x l)]x``, ``H_bg = R [l]x`` (w = w_m - bg). ``vd`` None: 2-D."""
        r = rotmat_from_quat(*self.q)
        w0, w1, w2 = (float(x) for x in rate_body_rad_s)
        l0, l1, l2 = (float(x) for x in lever_body_m)
        c0, c1, c2 = w1 * l2 - w2 * l1, w2 * l0 - w0 * l2, w0 * l1 - w1 * l0  # w x l
        a0 = r[0] * c0 + r[1] * c1 + r[2] * c2  # R (w x l)
        a1 = r[3] * c0 + r[4] * c1 + r[5] * c2
        a2 = r[6] * c0 + r[7] * c1 + r[8] * c2
        v, n = self.v, self.n
        m = 2 if z_ned_m_s[2] is None else 3
        H = [0.0] * (m * n)
        neg_skew = ((0.0, a2, -a1), (-a2, 0.0, a0), (a1, -a0, 0.0))
        for i in range(m):
            o = i * n
            ri0, ri1, ri2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
            H[o + 3 + i] = 1.0
            H[o + 6], H[o + 7], H[o + 8] = neg_skew[i]
            # R [l]x, [l]x = [[0, -l2, l1], [l2, 0, -l0], [-l1, l0, 0]]
            H[o + 9] = ri1 * l2 - ri2 * l1
            H[o + 10] = ri2 * l0 - ri0 * l2
            H[o + 11] = ri0 * l1 - ri1 * l0
        y = [float(z_ned_m_s[0]) - (v[0] + a0), float(z_ned_m_s[1]) - (v[1] + a1)]
        if m == 3:
            y.append(float(z_ned_m_s[2]) - (v[2] + a2))
        return self._fuse("gps_vel", m, H, y, _diag(var_ned_m2_s2, m), gate, force=force,
                          correct_rows=correct_rows)

    def fuse_nonholonomic(self, var_m2_s2: float, gate: float) -> UpdateResult:
        """Ground vehicle constraint: zero lateral and vertical *vehicle* velocity,
        ``v_veh = C v_b``, ``v_b = R^T v``, rows y, z; ``H_v = C R^T``,
        ``H_theta = C R^T [v]x``. Without mount states ``C = I`` (vehicle = body);
        with them ``C = Rz(yaw_m)^T Ry(pitch_m)^T`` and ``H_mount = dC/dm v_b``."""
        r = rotmat_from_quat(*self.q)
        rt = (r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8])
        v = self.v
        n = self.n
        H = [0.0] * (2 * n)
        if n > N_STATES:
            cp, sp = math.cos(self.mount[0]), math.sin(self.mount[0])
            cy, sy = math.cos(self.mount[1]), math.sin(self.mount[1])
            ryt = (cp, 0.0, -sp, 0.0, 1.0, 0.0, sp, 0.0, cp)
            rzt = (cy, sy, 0.0, -sy, cy, 0.0, 0.0, 0.0, 1.0)
            dryt = (-sp, 0.0, -cp, 0.0, 0.0, 0.0, cp, 0.0, -sp)
            drzt = (-sy, cy, 0.0, -cy, -sy, 0.0, 0.0, 0.0, 0.0)
            vb = _m3v(rt, v)
            hp = _m3v(_m3m(rzt, dryt), vb)
            hy = _m3v(_m3m(drzt, ryt), vb)
            H[N_STATES], H[n + N_STATES] = hp[1], hp[2]
            H[N_STATES + 1], H[n + N_STATES + 1] = hy[1], hy[2]
            rt = _m3m(_m3m(rzt, ryt), rt)
        v0, v1, v2 = v
        y = []
        for k, i in enumerate((1, 2)):
            o = k * n
            b0, b1, b2 = rt[3 * i], rt[3 * i + 1], rt[3 * i + 2]
            H[o + 3], H[o + 4], H[o + 5] = b0, b1, b2
            # row i of C R^T [v]x, [v]x = [[0, -v2, v1], [v2, 0, -v0], [-v1, v0, 0]]
            H[o + 6] = b1 * v2 - b2 * v1
            H[o + 7] = b2 * v0 - b0 * v2
            H[o + 8] = b0 * v1 - b1 * v0
            y.append(-(b0 * v0 + b1 * v1 + b2 * v2))
        var = var_m2_s2 + (v0 * v0 + v1 * v1 + v2 * v2) * self.nhc_angle_var
        return self._fuse("nhc", 2, H, y, [var, 0.0, 0.0, var], gate)

    def _block_identity(self, i0: int) -> list:
        """H of a direct measurement of the three states from ``i0``."""
        n = self.n
        H = [0.0] * (3 * n)
        H[i0] = H[n + i0 + 1] = H[2 * n + i0 + 2] = 1.0
        return H

    def fuse_zero_velocity(self, var_m2_s2: float, gate: float) -> UpdateResult:
        """ZUPT: ``v = 0``."""
        v = self.v
        return self._fuse("zupt", 3, self._block_identity(IV), [-v[0], -v[1], -v[2]],
                          _diag((var_m2_s2,) * 3, 3), gate)

    def fuse_zero_rate(
        self, gyro_body_rad_s: tuple[float, float, float], var_rad2_s2: float, gate: float
    ) -> UpdateResult:
        """Zero angular rate at rest (ZARU): the raw gyro measures the bias, ``h = bg``."""
        bg = self.bg
        y = [float(gyro_body_rad_s[i]) - bg[i] for i in range(3)]
        return self._fuse("zaru", 3, self._block_identity(IBG), y, _diag((var_rad2_s2,) * 3, 3), gate)

    def fuse_pseudo_velocity(self, var_m2_s2: float, all_states: bool = False) -> UpdateResult:
        """Unaided (no GPS yet): ``v = 0`` with a large variance. By default it corrects
        only p and v (keeps the unobservable velocity bounded without touching attitude or
        biases); ``all_states`` lets it observe the tilt as well (a body that stays in
        place: handheld, or a vehicle waiting for GPS)."""
        # all_states: everything but the yaw error (NED z), which linear accelerations
        # would otherwise "observe" through a zero velocity that is not true
        rows = _NOT_YAW if all_states else slice(0, 6)
        v = self.v
        return self._fuse("pseudo_vel", 3, self._block_identity(IV), [-v[0], -v[1], -v[2]],
                          _diag((var_m2_s2,) * 3, 3), math.inf, correct_rows=rows)

    def fuse_gravity(
        self,
        accel_body_m_s2: tuple[float, float, float],
        var_m2_s4: float,
        gate: float,
        *,
        correct_accel_bias: bool = True,
    ) -> UpdateResult:
        """Accelerometer as a gravity (tilt) sensor, for an unaccelerated body:
        ``h = R^T (0, 0, -g) + ba``; ``H_theta = R^T [u]x`` with ``u = (0, 0, -g)``,
        ``H_ba = I``. ``correct_accel_bias`` False: the update corrects everything but
        ``ba`` (without velocity aiding a tilt error and a horizontal accelerometer bias
        are indistinguishable; the accelerometer must not "explain" a tilt as a bias)."""
        r = rotmat_from_quat(*self.q)
        g, ba, n = self.g, self.ba, self.n
        H = [0.0] * (3 * n)
        y = []
        for i in range(3):
            o = i * n
            # row i of R^T: (r[i], r[3 + i], r[6 + i]); [u]x = [[0, g, 0], [-g, 0, 0], [0, 0, 0]]
            H[o + 6] = -(r[3 + i] * g)
            H[o + 7] = r[i] * g
            H[o + 12 + i] = 1.0
            y.append(float(accel_body_m_s2[i]) - (r[6 + i] * -g + ba[i]))
        rows = None if correct_accel_bias else slice(0, IBA)
        return self._fuse("gravity", 3, H, y, _diag((var_m2_s4,) * 3, 3), gate, correct_rows=rows)

    def fuse_yaw(self, yaw_meas_rad: float, var_rad2: float, gate: float, kind: str = "mag_yaw") -> UpdateResult:
        """Scalar heading (ZYX yaw) measurement; innovation wrapped to (-pi, pi]."""
        H = [0.0] * self.n
        H[6], H[7], H[8] = quat_yaw_sensitivity(self.q)
        y = [_wrap_pi(yaw_meas_rad - self.yaw_rad)]
        return self._fuse(kind, 1, H, y, [float(var_rad2)], gate)

    # ------------------------------------------------------------ resets (state + covariance)
    def reset_yaw(self, yaw_rad: float, var_rad2: float) -> None:
        """Set the yaw (roll, pitch kept) and restart its error state: the yaw (NED z)
        row/column of P is decorrelated and set to ``var_rad2``."""
        self.flush_covariance()
        dpsi = _wrap_pi(yaw_rad - self.yaw_rad)
        c, s = math.cos(0.5 * dpsi), math.sin(0.5 * dpsi)
        qw, qx, qy, qz = self.q
        # q <- Rz(dpsi) (x) q: a rotation about NED down keeps roll and pitch
        self.q = [c * qw - s * qz, c * qx - s * qy, c * qy + s * qx, c * qz + s * qw]
        i = ITH + 2
        self.P[i, :] = 0.0
        self.P[:, i] = 0.0
        self.P[i, i] = var_rad2

    def reset_tilt(self, roll_rad: float, pitch_rad: float, var_rad2: float) -> None:
        """Re-level: set roll and pitch (ZYX, yaw kept) and restart the tilt error states
        (NED x, y): their rows/columns of P are decorrelated and set to ``var_rad2``. The
        recovery of a tilt that the gravity gate keeps rejecting (``RobustNavigator``)."""
        self.flush_covariance()
        yaw = self.yaw_rad
        cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
        cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
        cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        self.q = [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
        for i in (ITH, ITH + 1):
            self.P[i, :] = 0.0
            self.P[:, i] = 0.0
            self.P[i, i] = var_rad2

    def reset_accel_bias(self, ba_m_s2: tuple[float, float, float], var_m2_s4: float) -> None:
        """Set the accelerometer bias and restart its error states decorrelated at
        ``var_m2_s4`` (with ``reset_tilt``: the re-alignment after a wrong tilt)."""
        self._reset_block(IBA, ba_m_s2, (var_m2_s4,) * 3)

    def _reset_block(self, i0: int, values: tuple[float, float, float], var: tuple[float, float, float]) -> None:
        self.flush_covariance()
        sl = slice(i0, i0 + 3)
        self.P[sl, :] = 0.0
        self.P[:, sl] = 0.0
        for k in range(3):
            self.P[i0 + k, i0 + k] = var[k]
        tgt = {IP: self.p, IV: self.v, IBA: self.ba}[i0]
        for k in range(3):
            tgt[k] = float(values[k])

    def reset_position(self, p_ned_m: tuple[float, float, float], var_m2: tuple[float, float, float]) -> None:
        self._reset_block(IP, p_ned_m, var_m2)

    def reset_velocity(self, v_ned_m_s: tuple[float, float, float], var_m2_s2: tuple[float, float, float]) -> None:
        self._reset_block(IV, v_ned_m_s, var_m2_s2)
