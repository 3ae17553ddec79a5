"""The compiled navigation core (fusion._navcore) against the Python reference it replaces.

Two levels:

* kernel by kernel on seeded random inputs: the scalar kernels (``integrate_nominal``,
  the GPS yaw estimator's bank prediction) must give the same bits as the reference (the
  same operation order, no fused multiply-add: setup.py's ``-ffp-contract=off``); the
  matrix kernels (covariance propagation, Joseph update) differ from numpy's BLAS only in
  summation order: relative 1e-12 on P (a 17x17 product's rounding is ~1e-15);
* whole runs of ``RobustNavigator(core="reference")`` and ``core="compiled"`` side by side
  on the same inputs: BROAD trials (real IMU + magnetometer, no GPS), the comma2k19 drive
  (real IMU + GNSS, non-holonomic constraint) and a simulated tennis-court run (the
  simulated MPU-9150 and receiver, GPS yaw estimator, every aiding source). Every
  estimate must agree within ``RUN_TOL``: attitude 1e-9 rad, position 1e-9 m (relative to
  the 1e3..1e4 m scales, far below any accuracy the filter reports), the same gating
  decisions (every health counter equal).

The data sets are read from ``../shared`` (not shipped); each run is skipped, saying why,
where its files are absent.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from fusion import navcore
from fusion.ekf import EkfSettings, ErrorStateEkf, integrate_nominal
from fusion.robust import RobustNavigator, RobustSettings
from fusion.yaw_gsf import YawGsf, YawGsfSettings

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
RUN_TOL = 1e-9  # rad for the attitude, m for position, m/s for velocity
P_REL_TOL = 1e-12  # one kernel call, relative to max |P|



def _c_compiler() -> str | None:
    """The C compiler setuptools would use (sysconfig's CC), if it is on this machine."""
    import shlex
    import shutil
    import sysconfig

    cc = (sysconfig.get_config_var("CC") or "cc").strip()
    return shutil.which(shlex.split(cc)[0] if cc else "cc")


def test_compiled_core_is_built():
    """The install builds fusion._navcore where a C compiler is present (as here and in
    CI); a silent fallback would make every other test here compare the reference with
    itself. On a machine without a compiler the install goes on without it, by design
    (setup.py's optional extension): then this says so and skips."""
    if not navcore.available() and _c_compiler() is None:
        pytest.skip(f"no C compiler on this machine: the Python reference runs ({navcore.UNAVAILABLE_REASON})")
    assert navcore.available(), navcore.UNAVAILABLE_REASON
    assert "compiled" in navcore.describe("auto")
    assert ErrorStateEkf(core="compiled").core == "compiled"
    assert ErrorStateEkf(core="reference").core == "reference"


def test_resolve_rejects_unknown_core():
    with pytest.raises(ValueError):
        navcore.resolve("fast")
    assert navcore.resolve("reference") is None
    assert "reference" in navcore.describe("reference")


core = navcore.resolve("auto")
needs_core = pytest.mark.skipif(core is None, reason="compiled core not built (see test_compiled_core_is_built)")


# ----------------------------------------------------------------- kernels
@needs_core
def test_integrate_nominal_bit_identical():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        q0 = rng.normal(size=4)
        q0 /= np.linalg.norm(q0)
        args = [float(x) for x in rng.normal(scale=[3, 3, 3, 20, 20, 20], size=6)]
        dt = float(rng.choice([1e-3, 0.01, 0.0035, 0.2]))
        if rng.random() < 0.1:
            args[0:3] = [0.0, 0.0, 0.0]  # the small-angle branch
        p1 = [float(x) for x in rng.normal(size=3) * 100]
        v1 = [float(x) for x in rng.normal(size=3)]
        q1 = [float(x) for x in q0]
        p2, v2, q2 = list(p1), list(v1), list(q1)
        r1 = integrate_nominal(p1, v1, q1, *args, 9.80665, dt)
        r2 = core.integrate_nominal(p2, v2, q2, *args, 9.80665, dt)
        assert r1 == r2 and p1 == p2 and v1 == v2 and q1 == q2


def _random_cov(rng, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T * 0.01 + np.eye(n) * 1e-4


@needs_core
@pytest.mark.parametrize("mount", [False, True])
def test_covariance_propagation_matches(mount):
    rng = np.random.default_rng(2)
    ref = ErrorStateEkf(EkfSettings(mount_states=mount), core="reference")
    cmp_ = ErrorStateEkf(EkfSettings(mount_states=mount), core="compiled")
    for _ in range(200):
        q = rng.normal(size=4)
        q = (q / np.linalg.norm(q)).tolist()
        P = _random_cov(rng, ref.n)
        acc_f = [float(x) for x in rng.normal(size=3)]
        for e in (ref, cmp_):
            e.q = list(q)
            e.P = P.copy()
            e._acc_f = list(acc_f)
            e._acc_n, e._acc_dt = 3, 0.03
            e.flush_covariance()
        scale = np.max(np.abs(ref.P))
        assert np.max(np.abs(ref.P - cmp_.P)) <= P_REL_TOL * scale
        assert cmp_._acc_n == 0 and cmp_._acc_dt == 0.0 and cmp_._acc_f == [0.0, 0.0, 0.0]


@needs_core
def test_update_matches_gate_keep_and_singular():
    rng = np.random.default_rng(3)
    for trial in range(400):
        ref = ErrorStateEkf(core="reference")
        cmp_ = ErrorStateEkf(core="compiled")
        m = int(rng.integers(1, 4))
        P = _random_cov(rng, ref.n)
        H = rng.normal(size=(m, ref.n))
        R = np.diag(rng.uniform(0.01, 1.0, size=m))
        y = rng.normal(size=m) * rng.choice([0.1, 1.0, 10.0])
        gate = float(rng.choice([3.0, 11.3, math.inf]))
        rows = [None, slice(0, 6), slice(0, 12), np.array([0, 1, 2, 3, 4, 5, 6, 7])][trial % 4]
        force = trial % 7 == 0
        for e in (ref, cmp_):
            e.P = P.copy()
            e.q = [1.0, 0.0, 0.0, 0.0]
        r1 = ref.update("k", y, H, R, gate, correct_rows=rows, force=force)
        r2 = cmp_.update("k", y, H, R, gate, correct_rows=rows, force=force)
        assert r1.accepted == r2.accepted
        assert r1.innovation == r2.innovation and r1.gate == r2.gate
        assert r2.nis == pytest.approx(r1.nis, rel=1e-12, abs=1e-300)
        scale = np.max(np.abs(ref.P))
        assert np.max(np.abs(ref.P - cmp_.P)) <= P_REL_TOL * scale
        for a, b in ((ref.p, cmp_.p), (ref.v, cmp_.v), (ref.q, cmp_.q), (ref.bg, cmp_.bg), (ref.ba, cmp_.ba)):
            assert np.allclose(a, b, rtol=1e-12, atol=1e-15)
    # S singular: H = 0 and R = 0 (numpy.linalg.inv raises; both refuse the update)
    for c in ("reference", "compiled"):
        e = ErrorStateEkf(core=c)
        r = e.update("k", np.array([1.0]), np.zeros((1, e.n)), np.zeros((1, 1)), 10.0)
        assert not r.accepted and r.nis == math.inf


@needs_core
def test_inject_bit_identical_with_mount_and_clamps():
    """``_inject``: every block, the bias and mount clamps, the zero-angle branch."""
    rng = np.random.default_rng(5)
    for k in range(500):
        ref = ErrorStateEkf(EkfSettings(mount_states=True), core="reference")
        cmp_ = ErrorStateEkf(EkfSettings(mount_states=True), core="compiled")
        q = rng.normal(size=4)
        state = dict(p=rng.normal(size=3) * 10, v=rng.normal(size=3), q=q / np.linalg.norm(q),
                     bg=rng.normal(size=3) * 0.2, ba=rng.normal(size=3) * 1.5)
        mount = rng.normal(size=2) * 0.3
        dx = rng.normal(size=17) * rng.choice([1e-3, 0.1, 1.0])
        if k % 10 == 0:
            dx[6:9] = 0.0
        for e in (ref, cmp_):
            for name, val in state.items():
                setattr(e, name, [float(x) for x in val])
            e.mount = [float(x) for x in mount]
        ref._inject(dx.tolist())
        cmp_q, cmp_mount = cmp_._k_inject(cmp_.p, cmp_.v, cmp_.bg, cmp_.ba, cmp_.q, cmp_.mount, dx.tolist(),
                                          0.3, 2.0, 0.35)
        assert (ref.p, ref.v, ref.bg, ref.ba) == (cmp_.p, cmp_.v, cmp_.bg, cmp_.ba)
        assert ref.q == cmp_q and ref.mount == cmp_mount


@needs_core
def test_health_check_matches():
    rng = np.random.default_rng(6)
    for k in range(300):
        ref, cmp_ = ErrorStateEkf(core="reference"), ErrorStateEkf(core="compiled")
        P = _random_cov(rng, ref.n) * rng.choice([1.0, 1e11, 1e13])
        p = (rng.normal(size=3) * rng.choice([1.0, 2e7])).tolist()
        v = (rng.normal(size=3) * rng.choice([1.0, 1e3])).tolist()
        if k % 7 == 0:
            p[k % 3] = float(rng.choice([math.nan, math.inf, -math.inf]))
        if k % 11 == 0:
            P[2, 2] = math.nan
        for e in (ref, cmp_):
            e.p, e.v, e.P = list(p), list(v), P.copy()
        assert ref.is_healthy() == cmp_.is_healthy()


def _gsf_state(g) -> dict:
    return {"R": g._R, "bias": g._gyro_bias, "X": g._X, "P": g._P, "w": g._w.tolist(),
            "innov": g._innov.tolist(), "n_fused": g.n_fused, "n_outliers": g.n_outliers,
            "n_resets": g.n_resets, "started": g.is_active}


def _gsf_copy(dst, src) -> None:
    import copy

    for name in ("_R", "_gyro_bias", "_X", "_P", "_w", "_innov", "_n_fused", "_outlier_run",
                 "n_outliers", "n_resets", "_fuse_started", "_cache", "_ahrs_accel",
                 "_gps_speed", "_gps_speed_dot", "_gps_dt", "_gps_v_ne", "_gps_dt_v", "_acc_ne"):
        setattr(dst, name, copy.deepcopy(getattr(src, name)))


@needs_core
def test_gsf_bank_prediction_and_fusion_match():
    """Every branch of ``_predict_models`` (bit-identical): before/after fusion start,
    GPS-acceleration compensation (deviation 8), the airspeed centripetal term, bias
    learning on/off. The velocity fusion (``_update_ekf``: a numpy reference, summation
    order differs) within 1e-12, with the same branches taken (outliers, resets); after
    each fusion the compiled bank is given the reference's state, so that every
    prediction is compared from the same inputs."""
    rng = np.random.default_rng(4)
    fused = outliers = 0
    for variant in range(7):
        settings = YawGsfSettings(ground_vehicle_accel_compensation=variant in (2, 3))
        a, b = YawGsf(settings, core="reference"), YawGsf(settings, core="compiled")
        tas = 15.0 if variant == 4 else None
        for k in range(600):
            dt = 0.01
            w = rng.normal(scale=0.3 if variant != 5 else 3.0, size=3)
            f = np.array([0.0, 0.0, -9.80665]) + rng.normal(scale=2.0, size=3)
            for g in (a, b):
                g.predict(dt, tuple(w * dt), tuple(f * dt), tas)
            assert a._R == b._R and a._gyro_bias == b._gyro_bias
            assert a._X == b._X and a._P == b._P
            if k % 10 == 9:
                v = (5.0 + 0.01 * k, 1.0 + 0.3 * math.sin(k / 50))
                if variant == 6 and k % 30 == 29:
                    v = (60.0, -40.0)  # an outlier for every model
                for g in (a, b):
                    g.fuse_velocity(v, 0.3)
                sa, sb = _gsf_state(a), _gsf_state(b)
                for key in sa:
                    assert np.allclose(sa[key], sb[key], rtol=1e-12, atol=1e-12), (variant, k, key)
                fused += a.is_active
                outliers = max(outliers, a.n_outliers)
                _gsf_copy(b, a)
        assert a.is_active
        assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=1e-12)
    assert fused > 100 and outliers > 0


# ----------------------------------------------------------------- whole runs
def _agree(e1, e2, where: str) -> None:
    assert (e1 is None) == (e2 is None), where
    if e1 is None:
        return
    q1, q2 = np.array(e1.quat_wxyz), np.array(e2.quat_wxyz)
    assert np.max(np.abs(q1 - q2)) <= RUN_TOL, f"{where}: attitude {q1} vs {q2}"
    for name in ("lat_deg", "lon_deg"):
        d = abs(getattr(e1, name) - getattr(e2, name)) * 111_000.0
        assert d <= RUN_TOL, f"{where}: {name} differs by {d} m"
    assert abs(e1.alt_msl_m - e2.alt_msl_m) <= RUN_TOL, where
    assert np.max(np.abs(np.subtract(e1.vel_ned_m_s, e2.vel_ned_m_s))) <= RUN_TOL, where
    for name in ("h_acc_m", "v_acc_m", "s_acc_m_s", "yaw_std_rad"):
        x1, x2 = getattr(e1, name, None), getattr(e2, name, None)
        if x1 is not None and math.isfinite(x1):
            assert x2 == pytest.approx(x1, rel=1e-9, abs=RUN_TOL), f"{where}: {name}"
    assert e1.heading_valid == e2.heading_valid, where


def _counters(nav) -> dict:
    h = dataclasses.asdict(nav.health)
    return {k: v for k, v in h.items() if not isinstance(v, float)}


def _broad_trials() -> list[str]:
    return ["10_undisturbed_slow_translation_A", "32_disturbed_attached_magnet_1cm"]


def _broad_reason() -> str | None:
    d = SHARED / "broad"
    if not d.is_dir():
        return f"BROAD data not present ({d})"
    if importlib.util.find_spec("h5py") is None:
        return "h5py not installed (dev extra)"
    return None


@needs_core
@pytest.mark.skipif(_broad_reason() is not None, reason=_broad_reason() or "")
@pytest.mark.parametrize("trial", _broad_trials())
def test_broad_runs_agree(trial):
    import h5py

    from benchmarks.attitude_broad import S2B

    with h5py.File(SHARED / "broad" / f"{trial}.hdf5", "r") as f:
        fs = float(f.attrs["sampling_rate"])
        acc, gyr, mag = f["imu_acc"][:] @ S2B.T, f["imu_gyr"][:] @ S2B.T, f["imu_mag"][:] @ S2B.T
    t_ns = np.round(np.arange(len(acc)) / fs * 1e9).astype(np.int64) + 1_000_000_000
    settings = RobustSettings(gps_latency_s=0.0)
    a, b = RobustNavigator(settings, core="reference"), RobustNavigator(settings, core="compiled")
    for k in range(len(t_ns)):
        t = int(t_ns[k])
        for nav in (a, b):
            nav.on_imu(t, acc[k], gyr[k])
            nav.on_mag(t, mag[k])
        if k % 50 == 0:
            q1, q2 = a.attitude_wxyz(), b.attitude_wxyz()
            assert (q1 is None) == (q2 is None)
            if q1 is not None:
                assert np.max(np.abs(np.subtract(q1, q2))) <= RUN_TOL, f"{trial} sample {k}"
    assert _counters(a) == _counters(b)


@needs_core
@pytest.mark.skipif(not (SHARED / "comma2k19_example1").is_dir(), reason="comma2k19 data not present")
def test_comma2k19_run_agrees():
    from benchmarks.comma2k19 import _load, thinned_fixes
    from benchmarks.consistency import comma_settings

    d = str(SHARED / "comma2k19_example1")
    imu_t, acc = _load(d, "processed_log/IMU/accelerometer")
    _, gyr = _load(d, "processed_log/IMU/gyro")
    gt, gv = _load(d, "processed_log/GNSS/live_gnss_ublox")
    fixes = thinned_fixes(gt, gv)
    a, b = RobustNavigator(comma_settings(), core="reference"), RobustNavigator(comma_settings(), core="compiled")
    fi = 0
    for k in range(len(imu_t)):
        t = int(round(imu_t[k] * 1e9))
        while fi < len(fixes) and fixes[fi].t_mono_ns <= t:
            a.on_gps(fixes[fi])
            b.on_gps(fixes[fi])
            fi += 1
        a.on_imu(t, acc[k], gyr[k])
        b.on_imu(t, acc[k], gyr[k])
        if k % 20 == 0:
            _agree(a.estimate(), b.estimate(), f"comma2k19 sample {k}")
    assert a.status.phase == "navigating"
    assert _counters(a) == _counters(b)


@needs_core
def test_simulated_run_agrees():
    """The simulated vehicle (tennis court: GPS, magnetometer, GPS yaw estimator) through
    the real driver; the two navigators see the very same samples (one run, two
    navigators behind a fan-out)."""
    from benchmarks.tennis_court import run_sim

    a, b = RobustNavigator(core="reference"), RobustNavigator(core="compiled")
    checked = [0]

    class Both:
        status = property(lambda self: a.status)

        def on_imu(self, t, acc, gyr):
            a.on_imu(t, acc, gyr)
            b.on_imu(t, acc, gyr)

        def on_mag(self, t, m):
            a.on_mag(t, m)
            b.on_mag(t, m)

        def on_gps(self, fix):
            a.on_gps(fix)
            b.on_gps(fix)

        def estimate(self):
            e1, e2 = a.estimate(), b.estimate()
            _agree(e1, e2, f"simulated, estimate {checked[0]}")
            checked[0] += 1
            return e1

    run_sim(Both(), duration_s=60.0, seed=3)
    assert checked[0] > 100 and a.status.phase == "navigating"
    assert a._gsf is not None and a._gsf.is_active
    assert _counters(a) == _counters(b)


# ----------------------------------------------------------------- the daemon's choice
def test_daemon_falls_back_and_says_so_once(monkeypatch, caplog):
    """Where the compiled core could not be built, ``fusion.core = "auto"`` runs the
    reference and the log says so once (a warning); ``"compiled"`` refuses to start with
    a ConfigError naming the key."""
    import logging

    from companion.config import Config, ConfigError, FusionConfig, check_navigation_core
    from companion.daemon import make_navigator

    monkeypatch.setattr(navcore, "_compiled", None)
    monkeypatch.setattr(navcore, "UNAVAILABLE_REASON", "fusion._navcore could not be imported (test)")
    with caplog.at_level(logging.INFO, logger="companion"):
        nav = make_navigator(Config())
    assert nav.core == "reference"
    lines = [r for r in caplog.records if "navigation core" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert "Python reference" in lines[0].getMessage() and "(test)" in lines[0].getMessage()
    with pytest.raises(ConfigError) as exc:
        check_navigation_core(Config(fusion=FusionConfig(core="compiled")))
    assert exc.value.key == "fusion.core"
    with pytest.raises(ConfigError):
        make_navigator(Config(fusion=FusionConfig(core="compiled")))


@needs_core
def test_daemon_uses_the_configured_core(caplog):
    import logging

    from companion.config import Config, FusionConfig
    from companion.daemon import make_navigator

    with caplog.at_level(logging.INFO, logger="companion"):
        assert make_navigator(Config()).core == "compiled"
        assert make_navigator(Config(fusion=FusionConfig(core="reference"))).core == "reference"
    msgs = [r.getMessage() for r in caplog.records if "navigation core" in r.getMessage()]
    assert msgs == ["navigation core: compiled (fusion._navcore)",
                    'navigation core: Python reference (fusion.core = "reference")']


def test_bad_core_in_config_is_a_config_error():
    from companion.config import CONFIG_VERSION, ConfigError, config_from_dict

    with pytest.raises(ConfigError) as exc:
        config_from_dict({"version": CONFIG_VERSION, "fusion": {"core": "fast"}})
    assert exc.value.key == "fusion.core"
    cfg = config_from_dict({"version": CONFIG_VERSION, "fusion": {"core": "reference"}})
    assert cfg.fusion.core == "reference"
