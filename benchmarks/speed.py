"""Per-sample CPU cost of the attitude/navigation updates, beside imufusion and ahrs.

    python -m benchmarks.speed [--csv PATH] [--samples N] [--reps R] [--json OUT]

All estimators run in this one process, one after the other, on THE SAME samples: the
x-io Fusion example recording (``shared/datasets/xio_fusion/sensor_data.csv`` beside the repository,
~100 Hz, gyro deg/s, accelerometer g, magnetometer uT, sensor frame z up). Units and
frames per library:

* ours (``fusion``): body FRD, rad/s and m/s^2: ``v_frd = diag(1, -1, -1) v_sensor``.
* ``imufusion`` (x-io Fusion, C): sensor frame, deg/s and g, ``update_no_magnetometer``
  (1.3: ``set_sample_period(median dt)`` once, then ``(gyro, accel)``; 1.2: ``(gyro, accel, dt)``).
* ``ahrs`` Madgwick (numpy): sensor frame, rad/s and m/s^2, ``updateIMU(q, gyr, acc, dt)``.

Every input is converted before timing (a list of per-sample numpy arrays, or of float
tuples where our code is called with tuples by its own caller), so only the update call
and the Python ``for`` loop around it are timed. Each case is repeated ``--reps`` times
on a fresh filter; the median of the per-sample means is reported (us/sample) with the
min and max of the repetitions.

Cases:

* ``mahony_update``: ``MahonyKp.update`` (the paper profile's attitude step, eq 8-15),
  given float tuples as ``PaperNavigator.on_imu`` does.
* ``paper_on_imu``: the whole ``PaperNavigator.on_imu`` (bias correction, attitude,
  magnetic-yaw pull, gravity removal, velocity, eq 22 KF predict) while navigating:
  a warm-up (rest calibration, first fix; untimed) then blocks of 10 samples timed,
  between blocks (untimed) 5 magnetometer samples and one static GPS fix (10 Hz GPS).
* ``robust_on_imu``: the same for ``RobustNavigator.on_imu`` with the compiled core
  (``fusion.navcore``; ``robust_on_imu_reference``: the Python reference, in the same run,
  on the same samples; likewise ``ekf_predict`` and ``ekf_gps_update``). Its EKF runs behind a
  delayed horizon, so the magnetometer and GPS *updates* execute inside ``on_imu`` and
  are included, amortised over the samples.
* ``imufusion``, ``ahrs_madgwick``: the reference libraries (attitude only, no mag).
* ``ekf_predict``: ``ErrorStateEkf.predict`` (nominal + 15x15 covariance every sample,
  the default ``cov_predict_every_n = 1``); ``ekf_predict_nominal`` with
  ``cov_predict_every_n`` = 10 (covariance amortised); ``ekf_gps_update``:
  ``fuse_position`` + ``fuse_velocity`` (one GPS fix); ``paper_kf_predict`` and
  ``paper_kf_update``: ``PaperKalman`` (filterpy) predict / update.
* daemon per-sample overheads outside the navigator: ``daemon_mount_matmul`` (the
  mounting rotation as the fusion loop does it) and ``recorder_write_imu`` (the MCAP
  ``/imu/raw`` record).

The test data are a hand-held rotation recording, so the static GPS fixes disagree with
the motion now and then (gating, resets): this measures cost, not accuracy.

Ratios: ``mahony_update / imufusion`` (target <= 5) and ``ahrs_madgwick / mahony_update``
(target >= 5), same for ``paper_on_imu``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timedelta, timezone
from typing import Callable

import numpy as np

from benchmarks.shared_data import datasets_dir

DEFAULT_CSV = str(datasets_dir() / "xio_fusion" / "sensor_data.csv")
S2B = np.diag([1.0, -1.0, -1.0])  # x-io sensor (z up) -> body FRD
G = 9.80665
DEG = math.pi / 180.0
ORIGIN = (37.5665, 126.9780, 30.0)
TARGET_VS_IMUFUSION = 5.0  # our attitude update costs at most 5x imufusion's
TARGET_VS_AHRS = 5.0  # and is at least 5x faster than ahrs' Madgwick
# issue 16: the compiled robust step and GPS fix, and their speed-up over the reference
TARGET_ROBUST_STEP_US = 20.0
TARGET_GPS_FIX_US = 30.0
TARGET_COMPILED_SPEEDUP = 8.0


# ----------------------------------------------------------------------------- data
class Samples:
    """The recording, converted once for every library."""

    def __init__(self, path: str = DEFAULT_CSV, n: int | None = None) -> None:
        raw = np.loadtxt(path, delimiter=",", skiprows=1)
        if n is not None:
            if n > len(raw):  # tile a short file (not used with the default data)
                raw = np.concatenate([raw] * (n // len(raw) + 1))
                raw[:, 0] = np.arange(len(raw)) * float(np.median(np.diff(raw[: n, 0])))
            raw = raw[:n]
        self.n = len(raw)
        t = raw[:, 0]
        dts = np.diff(t)
        self.dt = float(np.median(dts))
        # strictly increasing ns timestamps (the file has a few repeated/irregular stamps)
        self.t_ns = (1_000_000_000 + np.round(t * 1e9)).astype(np.int64)
        for k in range(1, self.n):
            if self.t_ns[k] <= self.t_ns[k - 1]:
                self.t_ns[k] = self.t_ns[k - 1] + 1
        self.dt_s = np.concatenate([[self.dt], np.maximum(dts, 1e-6)])
        gyr_dps, acc_g, mag_ut = raw[:, 1:4], raw[:, 4:7], raw[:, 7:10]
        # sensor frame, library units
        self.gyr_dps = [np.ascontiguousarray(r) for r in gyr_dps]
        self.acc_g = [np.ascontiguousarray(r) for r in acc_g]
        self.gyr_rad_sensor = [np.ascontiguousarray(r) for r in gyr_dps * DEG]
        self.acc_ms2_sensor = [np.ascontiguousarray(r) for r in acc_g * G]
        # ours: body FRD, SI
        gyr_b = (gyr_dps * DEG) @ S2B.T
        acc_b = (acc_g * G) @ S2B.T
        mag_b = mag_ut @ S2B.T
        self.gyr_b = [np.ascontiguousarray(r) for r in gyr_b]
        self.acc_b = [np.ascontiguousarray(r) for r in acc_b]
        self.mag_b = [np.ascontiguousarray(r) for r in mag_b]
        self.gyr_b_t = [tuple(map(float, r)) for r in gyr_b]
        self.acc_b_t = [tuple(map(float, r)) for r in acc_b]
        self.dt_list = [float(x) for x in self.dt_s]


def static_fix(t_ns: int, k: int):
    from drivers.samples import GpsFix, GpsFixType

    return GpsFix(
        t_mono_ns=int(t_ns),
        time_utc=datetime(2024, 1, 1, tzinfo=timezone.utc) + timedelta(milliseconds=100 * k),
        fix_type=GpsFixType.FIX_3D,
        lat_deg=ORIGIN[0], lon_deg=ORIGIN[1], alt_msl_m=ORIGIN[2],
        vel_ned_m_s=(0.0, 0.0, 0.0), speed_m_s=0.0, course_deg=0.0,
        satellites=12, hdop=0.8, vdop=1.2, h_acc_m=1.5, v_acc_m=3.0, s_acc_m_s=0.2,
        source="bench",
    )


# ----------------------------------------------------------------------------- cases
# Each case function returns (seconds spent in the timed part, samples timed).
def case_mahony(d: Samples) -> tuple[float, int]:
    from fusion.attitude import MahonyKp

    f = MahonyKp(kp=0.5)
    upd = f.update
    g, a, dt = d.gyr_b_t, d.acc_b_t, d.dt_list
    t0 = time.perf_counter()
    for k in range(d.n):
        upd(g[k], a[k], dt[k])
    return time.perf_counter() - t0, d.n


def case_imufusion(d: Samples) -> tuple[float, int]:
    import imufusion

    f = imufusion.Ahrs()
    upd = f.update_no_magnetometer
    g, a, dt = d.gyr_dps, d.acc_g, d.dt_list
    if hasattr(f, "set_sample_period"):
        # imufusion >= 1.3: fixed sample period, update_no_magnetometer(gyro, accel)
        f.set_sample_period(d.dt)
        t0 = time.perf_counter()
        for k in range(d.n):
            upd(g[k], a[k])
        return time.perf_counter() - t0, d.n
    # imufusion 1.2: update_no_magnetometer(gyro_deg_s, accel_g, dt)
    t0 = time.perf_counter()
    for k in range(d.n):
        upd(g[k], a[k], dt[k])
    return time.perf_counter() - t0, d.n


def case_ahrs(d: Samples) -> tuple[float, int]:
    from ahrs.filters import Madgwick

    f = Madgwick(Dt=d.dt)
    upd = f.updateIMU
    g, a, dt = d.gyr_rad_sensor, d.acc_ms2_sensor, d.dt_list
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t0 = time.perf_counter()
    for k in range(d.n):
        q = upd(q, g[k], a[k], dt[k])
    return time.perf_counter() - t0, d.n


def _navigator_case(nav, d: Samples, block: int = 10, warmup_s: float = 3.5) -> tuple[float, int]:
    """Warm-up (calibration + first fix) untimed, then ``block`` on_imu calls timed,
    then (untimed) the block's magnetometer samples at half rate and one GPS fix."""
    t_ns, acc, gyr, mag = d.t_ns, d.acc_b, d.gyr_b, d.mag_b
    n = d.n
    on_imu, on_mag, on_gps = nav.on_imu, nav.on_mag, nav.on_gps
    n_warm = min(n // 2, int(round(warmup_s / d.dt)))
    fix_k = 0
    for k in range(n_warm):
        on_imu(int(t_ns[k]), acc[k], gyr[k])
        if k % 2 == 0:
            on_mag(int(t_ns[k]), mag[k])
        if k % block == block - 1:
            on_gps(static_fix(int(t_ns[k]), fix_k))
            fix_k += 1
    fixes = [static_fix(int(t_ns[min(k + block - 1, n - 1)]), fix_k + i)
             for i, k in enumerate(range(n_warm, n, block))]
    ti = [int(x) for x in t_ns]
    pc = time.perf_counter
    spent = 0.0
    timed = 0
    for i, k0 in enumerate(range(n_warm, n, block)):
        k1 = min(k0 + block, n)
        t0 = pc()
        for k in range(k0, k1):
            on_imu(ti[k], acc[k], gyr[k])
        spent += pc() - t0
        timed += k1 - k0
        for k in range(k0, k1, 2):
            on_mag(ti[k], mag[k])
        on_gps(fixes[i])
    return spent, timed


def case_paper_on_imu(d: Samples) -> tuple[float, int]:
    from fusion.navigator import PaperNavigator

    return _navigator_case(PaperNavigator(), d)


def case_robust_on_imu(d: Samples, core: str = "compiled") -> tuple[float, int]:
    from fusion.robust import RobustNavigator

    return _navigator_case(RobustNavigator(core=core), d)


def case_robust_on_imu_reference(d: Samples) -> tuple[float, int]:
    return case_robust_on_imu(d, "reference")


def _ekf(every_n: int = 1, core: str = "compiled"):
    from fusion.ekf import EkfSettings, ErrorStateEkf

    return ErrorStateEkf(EkfSettings(cov_predict_every_n=every_n), core=core)


def _ekf_predict(d: Samples, every_n: int, core: str = "compiled") -> tuple[float, int]:
    e = _ekf(every_n, core)
    pred = e.predict
    g, a, dt = d.gyr_b_t, d.acc_b_t, d.dt_list
    t0 = time.perf_counter()
    for k in range(d.n):
        pred(g[k], a[k], dt[k])
    return time.perf_counter() - t0, d.n


def case_ekf_predict(d: Samples) -> tuple[float, int]:
    return _ekf_predict(d, 1)


def case_ekf_predict_cov10(d: Samples) -> tuple[float, int]:
    return _ekf_predict(d, 10)


def case_ekf_predict_reference(d: Samples) -> tuple[float, int]:
    return _ekf_predict(d, 1, "reference")


def case_ekf_gps_update(d: Samples, core: str = "compiled") -> tuple[float, int]:
    """One GPS fix = fuse_position + fuse_velocity (force: no gating), after a predict
    step so the pending covariance flush is not part of the measured update."""
    e = _ekf(1, core)
    n = max(50, d.n // 10)
    pc = time.perf_counter
    spent = 0.0
    g, a, dt = d.gyr_b_t, d.acc_b_t, d.dt_list
    for k in range(n):
        j = k % d.n
        e.predict(g[j], a[j], dt[j])  # flushes P (every_n = 1): untimed
        t0 = pc()
        e.fuse_position((0.1, -0.1, 0.05), (2.25, 2.25, 9.0), 1e9, force=True)
        e.fuse_velocity((0.01, 0.0, 0.0), (0.04, 0.04, 0.04), 1e9, force=True)
        spent += pc() - t0
    return spent, n


def case_ekf_gps_update_reference(d: Samples) -> tuple[float, int]:
    return case_ekf_gps_update(d, "reference")


def _paper_kf():
    from fusion.kalman_paper import PaperKalman

    kf = PaperKalman()
    std = kf.measurement_std_m(1.5, 3.0, True)
    kf.initialise(*ORIGIN, std)
    return kf, std


def case_paper_kf_predict(d: Samples) -> tuple[float, int]:
    kf, _ = _paper_kf()
    pred = kf.predict
    dt = d.dt_list
    v = (0.5, -0.2, 0.0)
    t0 = time.perf_counter()
    for k in range(d.n):
        pred(v, dt[k])
    return time.perf_counter() - t0, d.n


def case_paper_kf_update(d: Samples) -> tuple[float, int]:
    kf, std = _paper_kf()
    n = max(50, d.n // 10)
    pc = time.perf_counter
    spent = 0.0
    for k in range(n):
        kf.predict((0.0, 0.0, 0.0), 0.1)
        t0 = pc()
        kf.update(ORIGIN[0], ORIGIN[1], ORIGIN[2], std)
        spent += pc() - t0
    return spent, n


def case_mount_matmul(d: Samples) -> tuple[float, int]:
    """What the daemon's fusion loop does per IMU sample before on_imu:
    ``mount @ np.asarray(accel)``, ``mount @ np.asarray(gyro)`` (tuples in, arrays out)."""
    from fusion.frames import mounting_matrix

    from companion.config import ImuConfig

    mount = mounting_matrix(ImuConfig().mounting)
    g, a = d.gyr_b_t, d.acc_b_t
    asarray = np.asarray
    t0 = time.perf_counter()
    for k in range(d.n):
        mount @ asarray(a[k])
        mount @ asarray(g[k])
    return time.perf_counter() - t0, d.n


def case_recorder_write_imu(d: Samples) -> tuple[float, int]:
    """``McapRecorder.write_imu`` (JSON encode + MCAP chunk, zstd), per IMU sample."""
    import tempfile
    from pathlib import Path

    from companion.recorder import McapRecorder
    from drivers.samples import ImuSample

    samples = [ImuSample(int(d.t_ns[k]), d.acc_b_t[k], d.gyr_b_t[k], 25.0, seq=k) for k in range(d.n)]
    with tempfile.TemporaryDirectory(prefix="bench-rec-") as tmp:
        rec = McapRecorder(Path(tmp) / "bench.mcap")
        w = rec.write_imu
        t0 = time.perf_counter()
        for smp in samples:
            w(smp, smp.t_mono_ns)
        spent = time.perf_counter() - t0
        rec.close()
    return spent, d.n


CASES: dict[str, tuple[Callable[[Samples], tuple[float, int]], str]] = {
    "mahony_update": (case_mahony, "MahonyKp.update (paper attitude step)"),
    "imufusion": (case_imufusion, "imufusion.Ahrs.update_no_magnetometer (C)"),
    "ahrs_madgwick": (case_ahrs, "ahrs.filters.Madgwick.updateIMU (numpy)"),
    "paper_on_imu": (case_paper_on_imu, "PaperNavigator.on_imu, navigating"),
    "robust_on_imu": (case_robust_on_imu, "RobustNavigator.on_imu, navigating (incl. delayed mag/GPS updates), compiled core"),
    "robust_on_imu_reference": (case_robust_on_imu_reference, "the same, Python reference core"),
    "ekf_predict": (case_ekf_predict, "ErrorStateEkf.predict, P every sample, compiled core"),
    "ekf_predict_reference": (case_ekf_predict_reference, "the same, Python reference core"),
    "ekf_predict_cov10": (case_ekf_predict_cov10, "ErrorStateEkf.predict, P every 10 samples"),
    "ekf_gps_update": (case_ekf_gps_update, "ErrorStateEkf fuse_position + fuse_velocity (per fix), compiled core"),
    "ekf_gps_update_reference": (case_ekf_gps_update_reference, "the same, Python reference core"),
    "paper_kf_predict": (case_paper_kf_predict, "PaperKalman.predict (filterpy, eq 22)"),
    "paper_kf_update": (case_paper_kf_update, "PaperKalman.update (filterpy, per fix)"),
    "daemon_mount_matmul": (case_mount_matmul, "daemon loop: 2x mount @ np.asarray(v) per IMU sample"),
    "recorder_write_imu": (case_recorder_write_imu, "McapRecorder.write_imu per IMU sample"),
}


def blas_info() -> list[dict]:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [{k: i.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
            for i in threadpool_info()]


def run(csv: str = DEFAULT_CSV, samples: int | None = None, reps: int = 5,
        cases: list[str] | None = None) -> dict:
    """Run the cases; returns a JSON-able dict (``results[name]`` with ``us_per_sample``
    = median over repetitions, ``min_us``, ``max_us``, ``samples``) and ``ratios``."""
    d = Samples(csv, samples)
    names = cases or list(CASES)
    results: dict[str, dict] = {}
    for name in names:
        fn, desc = CASES[name]
        per = []
        timed = 0
        for _ in range(max(1, reps)):
            spent, timed = fn(d)
            per.append(spent / max(1, timed) * 1e6)
        results[name] = {
            "us_per_sample": statistics.median(per),
            "min_us": min(per),
            "max_us": max(per),
            "samples": timed,
            "reps": len(per),
            "what": desc,
        }
    ratios: dict[str, float] = {}

    def us(n: str) -> float | None:
        return results[n]["us_per_sample"] if n in results else None

    if us("mahony_update") and us("imufusion"):
        ratios["mahony_vs_imufusion"] = us("mahony_update") / us("imufusion")
    if us("mahony_update") and us("ahrs_madgwick"):
        ratios["ahrs_vs_mahony"] = us("ahrs_madgwick") / us("mahony_update")
    if us("paper_on_imu") and us("imufusion"):
        ratios["paper_on_imu_vs_imufusion"] = us("paper_on_imu") / us("imufusion")
    if us("paper_on_imu") and us("ahrs_madgwick"):
        ratios["ahrs_vs_paper_on_imu"] = us("ahrs_madgwick") / us("paper_on_imu")
    if us("robust_on_imu") and us("imufusion"):
        ratios["robust_on_imu_vs_imufusion"] = us("robust_on_imu") / us("imufusion")
    for name in ("robust_on_imu", "ekf_predict", "ekf_gps_update"):  # issue 16: >= 8x
        if us(name) and us(name + "_reference"):
            ratios[name + "_reference_vs_compiled"] = us(name + "_reference") / us(name)
    return {
        "benchmark": "speed",
        "data": os.path.abspath(csv),
        "samples_in_file": d.n,
        "dt_s": d.dt,
        "reps": reps,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
        "blas": blas_info(),
        "results": results,
        "ratios": ratios,
        "targets": {"mahony_vs_imufusion_max": TARGET_VS_IMUFUSION, "ahrs_vs_mahony_min": TARGET_VS_AHRS},
    }


def print_table(res: dict, out=sys.stdout) -> None:
    print(f"{'case':<20} {'us/sample':>10} {'min':>8} {'max':>8} {'n':>7}  what", file=out)
    for name, r in res["results"].items():
        print(f"{name:<20} {r['us_per_sample']:>10.2f} {r['min_us']:>8.2f} {r['max_us']:>8.2f} "
              f"{r['samples']:>7}  {r['what']}", file=out)
    for k, v in res["ratios"].items():
        print(f"ratio {k} = {v:.2f}", file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default=DEFAULT_CSV)
    ap.add_argument("--samples", type=int, default=None, help="use the first N samples (default all)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="repeatable; default all")
    ap.add_argument("--json", default=None, help="also write the result as JSON here")
    args = ap.parse_args(argv)
    res = run(args.csv, args.samples, args.reps, args.case)
    print_table(res)
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
