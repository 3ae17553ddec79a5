"""Installation calibration fits (pure, no I/O): accelerometer from static poses, 3-D
magnetometer ellipsoid, and a versioned, JSON-serialisable ``CalibrationSet``.

Accelerometer (paper eq 1, ``S = A M u + b``): from the mean readings ``s_i`` of several
static poses (any orientations, not necessarily aligned with the axes) solve for
``T = A M`` and ``b`` minimising ``sum_i (|T^-1 (s_i - b)| - g)^2`` by Gauss-Newton
(Levenberg damped). The magnitude of gravity is the only reference, so ``T`` is
determined only up to a rotation (``T R`` fits as well as ``T``): the fit returns the
*lower-triangular* representative, i.e. the corrected frame has its x axis along the
sensor x axis and its y axis in the sensor x-y plane (the usual "orthogonalised sensor
frame" convention). ``A = diag(T)`` (scale), ``M = A^-1 T`` (unit-diagonal
misalignment). The remaining small rotation between that frame and the body is the
mounting, levelled at rest by the navigators. Corrected specific force:
``u = T^-1 (s - b)``.

Unknowns and poses: the full model has 9 unknowns (6 of T, 3 of b) and needs at least 9
distinct poses (12 or more recommended); the ``"diagonal"`` model (scale and bias only,
M = I) has 6 and needs 6 (the classic six-position test).

Magnetometer: the raw field ``m`` lies on the ellipsoid ``(m - c)^T Q (m - c) = 1``
(hard iron ``c``, soft iron and scale in ``Q``). The fit is the ellipsoid-specific
algebraic least squares of Li & Griffiths (2004) (constraint ``4J - I^2 = 1`` on the
general quadric), then ``W = B sqrtm(Q)`` (symmetric) so that the corrected field
``W (m - c)`` has the local strength ``B`` (given, or the ellipsoid's mean radius).
The paper's eq 6 (``Xh = Xsi Xmag + XHI``, ``Yh = Ysi Ymag + YHI``) is its 2-D,
axis-aligned special case: ``W`` diagonal, ``Xsi = W_xx``, ``XHI = -W_xx c_x``
(``MagEllipsoidFit.eq6()``).

References: D. Tedaldi, A. Pretto, E. Menegatti, "A robust and easy to implement method
for IMU calibration without external equipments", ICRA 2014 (accelerometer cost);
Q. Li, J. G. Griffiths, "Least squares ellipsoid specific fitting", GMAP 2004.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .calibration import MagIronCalibration

CALIBRATION_SET_VERSION = 1
_SPHERE_BINS_Z = 6  # equal-area sphere bins: 6 bands uniform in z x 12 longitude sectors
_SPHERE_BINS_LON = 12


def _as_points(x: Any, name: str, min_rows: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array")
    if a.shape[0] < min_rows:
        raise ValueError(f"{name}: need at least {min_rows} rows, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def distinct_directions(points: np.ndarray, center: np.ndarray, min_separation_deg: float) -> int:
    """Number of directions of ``points - center`` at least ``min_separation_deg`` apart
    (greedy clustering): how many genuinely different poses a set contains."""
    d = np.asarray(points, float) - np.asarray(center, float)
    n = np.linalg.norm(d, axis=1)
    d = d[n > 0] / n[n > 0, None]
    cos_min = math.cos(math.radians(min_separation_deg))
    reps: list[np.ndarray] = []
    for v in d:
        if all(float(v @ r) < cos_min for r in reps):
            reps.append(v)
    return len(reps)


def sphere_coverage(directions: np.ndarray) -> tuple[int, float]:
    """(octants hit of 8, fraction of 72 equal-area bins hit) by the unit ``directions``
    (6 bands uniform in z times 12 longitude sectors: equal areas on the sphere)."""
    d = np.asarray(directions, float)
    n = np.linalg.norm(d, axis=1)
    d = d[n > 0] / n[n > 0, None]
    if d.shape[0] == 0:
        return 0, 0.0
    octs = {(bool(x >= 0), bool(y >= 0), bool(z >= 0)) for x, y, z in d}
    zb = np.clip(((d[:, 2] + 1.0) * 0.5 * _SPHERE_BINS_Z).astype(int), 0, _SPHERE_BINS_Z - 1)
    lon = np.arctan2(d[:, 1], d[:, 0]) % (2 * math.pi)
    lb = np.clip((lon / (2 * math.pi) * _SPHERE_BINS_LON).astype(int), 0, _SPHERE_BINS_LON - 1)
    bins = set(zip(zb.tolist(), lb.tolist()))
    return len(octs), len(bins) / (_SPHERE_BINS_Z * _SPHERE_BINS_LON)


# ---------------------------------------------------------------- accelerometer
@dataclass(frozen=True, slots=True)
class AccelCalibrationFit:
    """Result of ``fit_accel_poses``. ``S = T u + b``; corrected ``u = T^-1 (S - b)``."""

    T: np.ndarray  # (3, 3) lower triangular, = A M
    bias_m_s2: np.ndarray  # (3,)
    scale: np.ndarray  # (3,) diag of A
    misalignment: np.ndarray  # (3, 3) M = A^-1 T, unit diagonal, lower triangular
    rms_residual_m_s2: float  # RMS of |T^-1 (s_i - b)| - g over the poses
    max_residual_m_s2: float
    n_poses: int
    distinct_poses: int
    model: str  # "full" | "diagonal"
    param_std: np.ndarray  # 1-sigma of (T lower entries row-major, b) from the residual
    gravity_m_s2: float

    def correct(self, s: np.ndarray) -> np.ndarray:
        """Corrected specific force ``T^-1 (s - b)`` for one (3,) or many (N, 3) readings."""
        s = np.asarray(s, float)
        return np.linalg.solve(self.T, (s - self.bias_m_s2).T).T


_TRIL = [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)]
_DIAG = [(0, 0), (1, 1), (2, 2)]


def _accel_residual(K: np.ndarray, b: np.ndarray, s: np.ndarray, g: float, idx) -> tuple[np.ndarray, np.ndarray]:
    """Residuals r_i = |K (s_i - b)| - g and the Jacobian wrt (K entries idx, b)."""
    d = s - b  # (N, 3)
    y = d @ K.T  # (N, 3)
    ny = np.linalg.norm(y, axis=1)
    r = ny - g
    u = y / ny[:, None]  # dr/dy
    J = np.empty((s.shape[0], len(idx) + 3))
    for c, (j, k) in enumerate(idx):
        J[:, c] = u[:, j] * d[:, k]  # dy_j / dK_jk = d_k
    J[:, len(idx):] = -(u @ K)  # dy/db = -K
    return r, J


def fit_accel_poses(
    pose_means_m_s2: np.ndarray,
    gravity_m_s2: float,
    *,
    model: str = "auto",
    min_pose_separation_deg: float = 10.0,
    min_direction_spread: float = 0.05,
    max_iterations: int = 100,
) -> AccelCalibrationFit:
    """Least-squares ``S = A M u + b`` from the mean readings of static poses (m/s^2,
    sensor axes, one row per pose). ``gravity_m_s2``: local |g| (e.g.
    ``fusion.geodesy.normal_gravity_m_s2``). ``model``: ``"full"`` (T lower triangular,
    >= 9 distinct poses), ``"diagonal"`` (scale + bias, >= 6) or ``"auto"`` (full when
    there are >= 9 distinct poses). Poses closer than ``min_pose_separation_deg`` count
    as one; the smallest eigenvalue of the pose directions' scatter matrix must reach
    ``min_direction_spread`` (1/3 for uniform directions, 1/3 also for the six +-axis
    poses; 0 for poses in one plane). ``ValueError`` for too few distinct poses or a
    degenerate geometry."""
    s = _as_points(pose_means_m_s2, "pose_means_m_s2", 6)
    g = float(gravity_m_s2)
    if not (math.isfinite(g) and g > 0):
        raise ValueError("gravity_m_s2 must be finite and > 0")
    if model not in ("auto", "full", "diagonal"):
        raise ValueError("model must be 'auto', 'full' or 'diagonal'")
    # Distinct poses, seen from the (bias-free) origin: biases are a few % of g at most.
    nd = distinct_directions(s, np.zeros(3), min_pose_separation_deg)
    if model == "auto":
        model = "full" if nd >= 9 else "diagonal"
    need = 9 if model == "full" else 6
    if nd < need:
        raise ValueError(
            f"pose_means_m_s2: {nd} distinct poses (>= {min_pose_separation_deg} deg apart); "
            f"the {model} model needs at least {need}"
        )
    # Directions must span 3-D (not all in one plane or around one axis).
    dirs = s / np.linalg.norm(s, axis=1)[:, None]
    spread = float(np.linalg.eigvalsh(dirs.T @ dirs / dirs.shape[0])[0])
    if spread < min_direction_spread:
        raise ValueError(
            f"pose_means_m_s2: degenerate pose geometry (poses do not span 3-D: smallest "
            f"direction-scatter eigenvalue {spread:.3f} < {min_direction_spread}; 1/3 is uniform)"
        )
    idx = _TRIL if model == "full" else _DIAG
    norms = np.linalg.norm(s, axis=1)
    K = np.eye(3) * (g / float(np.median(norms)))
    b = np.zeros(3)
    lam = 1e-3
    r, J = _accel_residual(K, b, s, g, idx)
    cost = float(r @ r)
    for _ in range(max_iterations):
        A = J.T @ J
        gvec = J.T @ r
        improved = False
        for _try in range(20):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -gvec)
            K2 = K.copy()
            for c, (j, k) in enumerate(idx):
                K2[j, k] += step[c]
            b2 = b + step[len(idx):]
            r2, J2 = _accel_residual(K2, b2, s, g, idx)
            c2 = float(r2 @ r2)
            if math.isfinite(c2) and c2 <= cost:
                K, b, r, J, lam = K2, b2, r2, J2, max(lam * 0.3, 1e-12)
                improved = cost - c2 > 1e-15 * max(cost, 1e-30) or c2 == 0.0
                cost = c2
                break
            lam *= 10.0
        if not improved or float(np.max(np.abs(step))) < 1e-13:
            break
    # Geometry check: the Jacobian must have full column rank (scaled columns).
    Js = J / np.maximum(np.linalg.norm(J, axis=0), 1e-300)
    sv = np.linalg.svd(Js, compute_uv=False)
    if sv[-1] < 1e-6 * sv[0]:
        raise ValueError("pose_means_m_s2: degenerate pose geometry (parameters not observable)")
    T = np.linalg.inv(K)
    if model == "full":
        T = np.tril(T)
    else:
        T = np.diag(np.diag(T))
    scale = np.diag(T).copy()
    if np.any(scale <= 0):
        raise ValueError("pose_means_m_s2: fit converged to a reflected solution")
    mis = T / scale[:, None]
    n, p = s.shape[0], J.shape[1]
    dof = n - p
    sigma2 = cost / dof if dof > 0 else math.nan
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((p, p), math.nan)
    # covariance of the T entries from that of K = T^-1: dT = -T dK T (first order)
    nk = len(idx)
    G = np.eye(p)
    for c, (j, k) in enumerate(idx):
        E = np.zeros((3, 3))
        E[j, k] = 1.0
        dT = -T @ E @ T
        G[:nk, c] = [dT[jj, kk] for jj, kk in idx]
    pstd = np.sqrt(np.maximum(np.diag(G @ cov @ G.T), 0.0))
    return AccelCalibrationFit(
        T=T,
        bias_m_s2=b,
        scale=scale,
        misalignment=mis,
        rms_residual_m_s2=math.sqrt(cost / n),
        max_residual_m_s2=float(np.max(np.abs(r))),
        n_poses=n,
        distinct_poses=nd,
        model=model,
        param_std=pstd,
        gravity_m_s2=g,
    )


# ---------------------------------------------------------------- magnetometer
@dataclass(frozen=True, slots=True)
class MagEllipsoidFit:
    """Result of ``fit_mag_ellipsoid``; corrected field ``W (m - c)``, |.| = field_ut."""

    hard_iron_ut: np.ndarray  # (3,) c
    soft_iron: np.ndarray  # (3, 3) W, symmetric positive definite
    field_ut: float  # B: the strength the corrected field is normalised to
    rms_residual_ut: float  # RMS of |W (m - c)| - B
    max_residual_ut: float
    octants_covered: int  # of 8, by the corrected directions
    sphere_coverage: float  # fraction of 72 equal-area bins hit
    n_samples: int
    radii_ut: np.ndarray  # (3,) semi-axes of the raw ellipsoid, ascending

    def correct(self, m: np.ndarray) -> np.ndarray:
        """Corrected field ``W (m - c)`` for one (3,) or many (N, 3) raw samples."""
        m = np.asarray(m, float)
        return (m - self.hard_iron_ut) @ self.soft_iron.T

    def eq6(self) -> MagIronCalibration:
        """The paper's eq 6 (x/y, axis-aligned) approximation of this fit: the diagonal of
        W and ``XHI = -W_xx c_x`` (off-diagonal soft iron and the z axis dropped)."""
        w, c = self.soft_iron, self.hard_iron_ut
        return MagIronCalibration(
            soft_iron_x=float(w[0, 0]),
            soft_iron_y=float(w[1, 1]),
            hard_iron_x_ut=float(-w[0, 0] * c[0]),
            hard_iron_y_ut=float(-w[1, 1] * c[1]),
        )


def _sqrtm_spd(A: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(w)) @ V.T


def fit_mag_ellipsoid(
    mag_ut: np.ndarray,
    field_ut: float | None = None,
    *,
    min_sphere_coverage: float = 0.0,
) -> MagEllipsoidFit:
    """3-D hard/soft-iron fit (Li & Griffiths 2004) of raw samples (uT, (N, 3), N >= 10),
    normalised to the local field strength ``field_ut`` (None: the ellipsoid's
    geometric-mean radius, i.e. W with unit determinant). ``ValueError`` when the samples
    do not determine an ellipsoid (too few, coplanar, or all in one place) or cover less
    than ``min_sphere_coverage`` of the sphere."""
    m = _as_points(mag_ut, "mag_ut", 10)
    if field_ut is not None and not (math.isfinite(field_ut) and field_ut > 0):
        raise ValueError("field_ut must be None or finite and > 0")
    # Centre and scale for conditioning; the fit is undone afterwards.
    mu = m.mean(axis=0)
    sc = float(np.sqrt(np.mean(np.sum((m - mu) ** 2, axis=1))))
    if not sc > 0:
        raise ValueError("mag_ut: all samples are the same")
    x, y, z = ((m - mu) / sc).T
    D = np.array([x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    S = D @ D.T
    S11, S12, S22 = S[:6, :6], S[:6, 6:], S[6:, 6:]
    C1 = np.zeros((6, 6))
    k = 4.0  # Li & Griffiths: 4 J - I^2 = 1 (ellipsoid-specific for k = 4)
    C1[:3, :3] = (k / 2.0 - 1.0)
    np.fill_diagonal(C1[:3, :3], -1.0)
    C1[3:, 3:] = -k * np.eye(3)
    try:
        cond = np.linalg.cond(S22)
        if not math.isfinite(cond) or cond > 1e12:
            raise np.linalg.LinAlgError
        S22i = np.linalg.inv(S22)
        Mred = np.linalg.solve(C1, S11 - S12 @ S22i @ S12.T)
    except np.linalg.LinAlgError:
        raise ValueError("mag_ut: samples do not determine an ellipsoid (degenerate geometry)") from None
    w, V = np.linalg.eig(Mred)
    w, V = np.real(w), np.real(V)
    pos = np.where(w > 0)[0]
    if pos.size == 0:
        raise ValueError("mag_ut: no ellipsoid solution (degenerate geometry)")
    v1 = V[:, pos[np.argmax(w[pos])]]
    v2 = -S22i @ S12.T @ v1
    a, b, c, f, g_, h = v1
    p, q, r, d = v2
    A = np.array([[a, h, g_], [h, b, f], [g_, f, c]])
    lin = np.array([p, q, r])
    evA = np.linalg.eigvalsh(A)
    if evA[0] * evA[-1] <= 0:
        raise ValueError("mag_ut: samples do not determine an ellipsoid (degenerate geometry)")
    if evA[0] < 0:
        A, lin, d = -A, -lin, -d
    try:
        cen = -np.linalg.solve(A, lin)
    except np.linalg.LinAlgError:
        raise ValueError("mag_ut: samples do not determine an ellipsoid (degenerate geometry)") from None
    kk = float(cen @ A @ cen - d)
    if not (math.isfinite(kk) and kk > 0):
        raise ValueError("mag_ut: samples do not determine an ellipsoid (degenerate geometry)")
    Q = A / kk / (sc * sc)  # in the raw units: (m - c)^T Q (m - c) = 1
    hard = mu + sc * cen
    ev = np.linalg.eigvalsh(Q)
    if ev[0] <= 0:
        raise ValueError("mag_ut: samples do not determine an ellipsoid (degenerate geometry)")
    radii = np.sort(1.0 / np.sqrt(ev))
    if radii[-1] / radii[0] > 100.0:
        raise ValueError("mag_ut: samples do not determine an ellipsoid (nearly planar)")
    B = float(np.prod(radii) ** (1.0 / 3.0)) if field_ut is None else float(field_ut)
    W = B * _sqrtm_spd(Q)
    corr = (m - hard) @ W.T
    res = np.linalg.norm(corr, axis=1) - B
    octs, cov = sphere_coverage(corr)
    if cov < min_sphere_coverage:
        raise ValueError(f"mag_ut: sphere coverage {cov:.2f} below min_sphere_coverage {min_sphere_coverage:.2f}")
    return MagEllipsoidFit(
        hard_iron_ut=hard,
        soft_iron=0.5 * (W + W.T),
        field_ut=B,
        rms_residual_ut=float(np.sqrt(np.mean(res * res))),
        max_residual_ut=float(np.max(np.abs(res))),
        octants_covered=octs,
        sphere_coverage=cov,
        n_samples=m.shape[0],
        radii_ut=radii,
    )


# ---------------------------------------------------------------- calibration set
def _vec(d: Mapping[str, Any], key: str, shape: tuple[int, ...], *, optional: bool = False):
    if key not in d:
        raise ValueError(f"{key}: missing")
    v = d[key]
    if v is None and optional:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: not numeric") from None
    if a.shape != shape:
        raise ValueError(f"{key}: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{key}: must be finite")
    return a


def _tup(a: np.ndarray) -> tuple:
    a = np.asarray(a, float)
    if a.ndim == 1:
        return tuple(float(x) for x in a)
    return tuple(tuple(float(x) for x in row) for row in a)


def _opt_float(d: Mapping[str, Any], key: str) -> float | None:
    if key not in d:
        raise ValueError(f"{key}: missing")
    v = d[key]
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{key}: must be a finite number or null")
    return float(v)


@dataclass(frozen=True, slots=True)
class CalibrationSet:
    """One installation calibration, versioned and JSON-serialisable (``to_dict`` /
    ``from_dict``; the daemon owns the file). Corrections:
    accel ``u = T^-1 (s - b)``, gyro ``w - bias``, mag ``W (m - c)``, all in sensor axes.
    Quality figures are None when that part was not fitted."""

    created_utc: str  # ISO 8601, supplied by the caller (fusion has no clock)
    accel_T: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    accel_bias_m_s2: tuple = (0.0, 0.0, 0.0)
    gyro_bias_rad_s: tuple = (0.0, 0.0, 0.0)
    mag_hard_iron_ut: tuple = (0.0, 0.0, 0.0)
    mag_soft_iron: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    mag_field_ut: float | None = None
    accel_rms_residual_m_s2: float | None = None
    accel_poses: int | None = None
    mag_rms_residual_ut: float | None = None
    mag_sphere_coverage: float | None = None
    mag_octants_covered: int | None = None
    version: int = CALIBRATION_SET_VERSION

    def __post_init__(self) -> None:
        # normalise (arrays -> tuples) and validate through the dict path
        d = self._raw_dict()
        _validate(d)
        for key in ("accel_T", "accel_bias_m_s2", "gyro_bias_rad_s", "mag_hard_iron_ut", "mag_soft_iron"):
            object.__setattr__(self, key, _tup(np.asarray(d[key], float)))

    def _raw_dict(self) -> dict:
        return {
            "version": self.version,
            "created_utc": self.created_utc,
            "accel_T": self.accel_T,
            "accel_bias_m_s2": self.accel_bias_m_s2,
            "gyro_bias_rad_s": self.gyro_bias_rad_s,
            "mag_hard_iron_ut": self.mag_hard_iron_ut,
            "mag_soft_iron": self.mag_soft_iron,
            "mag_field_ut": self.mag_field_ut,
            "quality": {
                "accel_rms_residual_m_s2": self.accel_rms_residual_m_s2,
                "accel_poses": self.accel_poses,
                "mag_rms_residual_ut": self.mag_rms_residual_ut,
                "mag_sphere_coverage": self.mag_sphere_coverage,
                "mag_octants_covered": self.mag_octants_covered,
            },
        }

    def to_dict(self) -> dict:
        """Plain JSON types only (lists, floats, ints, str, None)."""
        d = self._raw_dict()
        for key in ("accel_T", "accel_bias_m_s2", "gyro_bias_rad_s", "mag_hard_iron_ut", "mag_soft_iron"):
            d[key] = np.asarray(d[key], float).tolist()
        d["quality"] = dict(d["quality"])
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CalibrationSet":
        """Validate and build; ``ValueError`` naming the offending key."""
        if not isinstance(d, Mapping):
            raise ValueError("calibration set must be a mapping")
        _validate(d)
        q = d["quality"]
        return cls(
            version=int(d["version"]),
            created_utc=d["created_utc"],
            accel_T=_tup(np.asarray(d["accel_T"], float)),
            accel_bias_m_s2=_tup(np.asarray(d["accel_bias_m_s2"], float)),
            gyro_bias_rad_s=_tup(np.asarray(d["gyro_bias_rad_s"], float)),
            mag_hard_iron_ut=_tup(np.asarray(d["mag_hard_iron_ut"], float)),
            mag_soft_iron=_tup(np.asarray(d["mag_soft_iron"], float)),
            mag_field_ut=_opt_float(d, "mag_field_ut"),
            accel_rms_residual_m_s2=_opt_float(q, "accel_rms_residual_m_s2"),
            accel_poses=None if q.get("accel_poses") is None else int(q["accel_poses"]),
            mag_rms_residual_ut=_opt_float(q, "mag_rms_residual_ut"),
            mag_sphere_coverage=_opt_float(q, "mag_sphere_coverage"),
            mag_octants_covered=None if q.get("mag_octants_covered") is None else int(q["mag_octants_covered"]),
        )

    # -------------------------------------------------------- corrections (sensor axes)
    def correct_accel(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, float)
        return np.linalg.solve(np.asarray(self.accel_T), (s - np.asarray(self.accel_bias_m_s2)).T).T

    def correct_gyro(self, w: np.ndarray) -> np.ndarray:
        return np.asarray(w, float) - np.asarray(self.gyro_bias_rad_s)

    def correct_mag(self, m: np.ndarray) -> np.ndarray:
        m = np.asarray(m, float)
        return (m - np.asarray(self.mag_hard_iron_ut)) @ np.asarray(self.mag_soft_iron).T

    @classmethod
    def from_fits(
        cls,
        created_utc: str,
        accel: AccelCalibrationFit | None = None,
        mag: MagEllipsoidFit | None = None,
        gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> "CalibrationSet":
        """Assemble a set from the fits (identity / zero for the parts not fitted)."""
        kw: dict[str, Any] = {"created_utc": created_utc, "gyro_bias_rad_s": _tup(np.asarray(gyro_bias_rad_s))}
        if accel is not None:
            kw.update(
                accel_T=_tup(accel.T),
                accel_bias_m_s2=_tup(accel.bias_m_s2),
                accel_rms_residual_m_s2=float(accel.rms_residual_m_s2),
                accel_poses=int(accel.n_poses),
            )
        if mag is not None:
            kw.update(
                mag_hard_iron_ut=_tup(mag.hard_iron_ut),
                mag_soft_iron=_tup(mag.soft_iron),
                mag_field_ut=float(mag.field_ut),
                mag_rms_residual_ut=float(mag.rms_residual_ut),
                mag_sphere_coverage=float(mag.sphere_coverage),
                mag_octants_covered=int(mag.octants_covered),
            )
        return cls(**kw)


def _validate(d: Mapping[str, Any]) -> None:
    if "version" not in d:
        raise ValueError("version: missing")
    v = d["version"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError("version: must be an integer")
    if v != CALIBRATION_SET_VERSION:
        raise ValueError(f"version: {v} not supported (this build reads {CALIBRATION_SET_VERSION})")
    if "created_utc" not in d or not isinstance(d["created_utc"], str) or not d["created_utc"]:
        raise ValueError("created_utc: must be a non-empty string")
    from datetime import datetime

    try:
        datetime.fromisoformat(d["created_utc"].replace("Z", "+00:00"))
    except ValueError:
        raise ValueError("created_utc: not an ISO 8601 time") from None
    T = _vec(d, "accel_T", (3, 3))
    if abs(float(np.linalg.det(T))) < 1e-6:
        raise ValueError("accel_T: singular")
    _vec(d, "accel_bias_m_s2", (3,))
    _vec(d, "gyro_bias_rad_s", (3,))
    _vec(d, "mag_hard_iron_ut", (3,))
    W = _vec(d, "mag_soft_iron", (3, 3))
    if not np.allclose(W, W.T, atol=1e-9):
        raise ValueError("mag_soft_iron: must be symmetric")
    if np.linalg.eigvalsh(W)[0] <= 0:
        raise ValueError("mag_soft_iron: must be positive definite")
    _opt_float(d, "mag_field_ut")
    if "quality" not in d or not isinstance(d["quality"], Mapping):
        raise ValueError("quality: missing or not a mapping")
    q = d["quality"]
    for key in ("accel_rms_residual_m_s2", "mag_rms_residual_ut", "mag_sphere_coverage"):
        _opt_float(q, key)
    for key in ("accel_poses", "mag_octants_covered"):
        if key not in q:
            raise ValueError(f"{key}: missing")
        val = q[key]
        if val is not None and (isinstance(val, bool) or not isinstance(val, int) or val < 0):
            raise ValueError(f"{key}: must be a non-negative integer or null")


__all__ = [
    "CALIBRATION_SET_VERSION",
    "AccelCalibrationFit",
    "CalibrationSet",
    "MagEllipsoidFit",
    "distinct_directions",
    "fit_accel_poses",
    "fit_mag_ellipsoid",
    "sphere_coverage",
]
