"""GPS-only vs paper vs robust horizontal position on the comma2k19 example segment.

    python -m benchmarks.comma2k19 [DIR]   (default: shared/datasets/comma2k19_example1 beside the repository)

Data (README.txt of the dataset): the phone IMU (~104 Hz, axes forward/right/down = our
body FRD, accelerometer specific force, gyro Android bias-corrected) and the u-blox fixes
(10 Hz: lat, lon, speed, utc ms, alt, bearing), thinned to 1 Hz (the first fix of every
UTC second). Scenarios: no outage, and the fixes dropped for 10 s and 30 s starting
``--outage-start`` s after the first fix. Reference: ``global_pose`` frame positions (ECEF,
20 Hz; the camera pose, so a lever arm of ~1 m to the antenna and IMU is in the error)
converted to NED about the first fix with ``fusion.geodesy``.

Metrics (JSON lines, one per scenario and estimator): horizontal RMS and max error (m) at
the reference frame times after ``--settle`` s, and the max error inside the outage
window. "gps_only" holds the last (thinned) fix; it is also scored at the fix times alone
(``rms_at_fix_m``).

Settings (one set for every scenario): the car is moving from the first sample, so the
robust profile starts without a rest window (``calibration_timeout_s = 0.5``, gyro bias
from the EKF alone), takes its heading from the GPS course (``use_mag = False``: the
in-car magnetometer is not trusted), ``gps_latency_s = --latency`` (0.1 s), the
ground-vehicle non-holonomic constraint ``nonholonomic_std_m_s = --nhc-std`` (0.2 m/s);
the rest are defaults.
The paper profile runs with its defaults (its rest calibration may never finish on a
moving car: then it reports no estimate, printed as null).
"""

from __future__ import annotations

import argparse
import json
import os
from datetime import datetime, timezone

import numpy as np

from benchmarks.shared_data import datasets_dir

from drivers.samples import GpsFix, GpsFixType
from fusion.geodesy import ecef_to_geodetic, geodetic_to_ned
from fusion.navigator import PaperNavigator
from fusion.robust import RobustNavigator, RobustSettings

DEFAULT_DIR = str(datasets_dir() / "comma2k19_example1")


def _load(d: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    b = os.path.join(d, key)
    return np.load(os.path.join(b, "t.npy")), np.load(os.path.join(b, "value.npy"))


def thinned_fixes(t: np.ndarray, v: np.ndarray) -> list[GpsFix]:
    fixes, last_sec = [], None
    for ti, row in zip(t, v):
        lat, lon, speed, utc_ms, alt, bearing = (float(x) for x in row)
        sec = int(utc_ms // 1000)
        if sec == last_sec:
            continue
        last_sec = sec
        fixes.append(
            GpsFix(
                t_mono_ns=int(round(ti * 1e9)),
                time_utc=datetime.fromtimestamp(utc_ms / 1000.0, tz=timezone.utc),
                fix_type=GpsFixType.FIX_3D,
                lat_deg=lat,
                lon_deg=lon,
                alt_msl_m=alt,
                speed_m_s=speed,
                course_deg=bearing % 360.0,
                source="comma2k19:ublox",
            )
        )
    return fixes


def estimates_at(nav, imu_t, acc, gyr, fixes, ref_t):
    """Feed the IMU samples and fixes in time order; yield (reference index, estimate or
    None) at each reference time (the one replay loop of this benchmark and
    ``benchmarks.consistency``)."""
    fi, ri = 0, 0
    ref_ns = np.round(ref_t * 1e9).astype(np.int64)
    for k in range(len(imu_t)):
        t = int(round(imu_t[k] * 1e9))
        while fi < len(fixes) and fixes[fi].t_mono_ns <= t:
            nav.on_gps(fixes[fi])
            fi += 1
        nav.on_imu(t, acc[k], gyr[k])
        while ri < len(ref_ns) and ref_ns[ri] <= t:
            yield ri, nav.estimate()
            ri += 1


def run(nav, imu_t, acc, gyr, fixes, ref_t, origin) -> np.ndarray:
    """(N, 2) NE estimates at the reference times (NaN where the navigator has none)."""
    out = np.full((len(ref_t), 2), np.nan)
    for ri, e in estimates_at(nav, imu_t, acc, gyr, fixes, ref_t):
        if e is not None:
            n, ea, _ = geodetic_to_ned(e.lat_deg, e.lon_deg, e.alt_msl_m, *origin)
            out[ri] = (n, ea)
    return out


def stats(err: np.ndarray, mask: np.ndarray, window: np.ndarray | None) -> dict:
    ok = mask & np.isfinite(err)
    if not ok.any():
        return {"rms_m": None, "max_m": None, "max_in_outage_m": None, "coverage": 0.0}
    r = {
        "rms_m": round(float(np.sqrt(np.mean(err[ok] ** 2))), 3),
        "max_m": round(float(np.max(err[ok])), 3),
        "coverage": round(float(ok.sum() / mask.sum()), 3),
    }
    w = ok & window if window is not None else None
    r["max_in_outage_m"] = round(float(np.max(err[w])), 3) if w is not None and w.any() else None
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", nargs="?", default=DEFAULT_DIR)
    ap.add_argument("--latency", type=float, default=0.1, help="robust gps_latency_s")
    ap.add_argument("--outage-start", type=float, default=20.0, help="s after the first fix")
    ap.add_argument("--nhc-std", type=float, default=0.2, help="robust nonholonomic_std_m_s (car)")
    ap.add_argument("--settle", type=float, default=5.0, help="s after the first fix before scoring")
    args = ap.parse_args(argv)
    d = args.dir
    imu_t, acc = _load(d, "processed_log/IMU/accelerometer")
    gyr_t, gyr = _load(d, "processed_log/IMU/gyro")
    if not np.allclose(imu_t, gyr_t):
        raise SystemExit("accelerometer and gyro timestamps differ")
    gt, gv = _load(d, "processed_log/GNSS/live_gnss_ublox")
    fixes_all = thinned_fixes(gt, gv)
    ref_t = np.load(os.path.join(d, "global_pose/frame_times.npy"))
    ref_ecef = np.load(os.path.join(d, "global_pose/frame_positions.npy"))
    f0 = fixes_all[0]
    origin = (f0.lat_deg, f0.lon_deg, f0.alt_msl_m)
    ref_ne = np.array(
        [geodetic_to_ned(*ecef_to_geodetic(*map(float, p)), *origin)[:2] for p in ref_ecef]
    )  # the MSL/ellipsoid height difference only moves "down"
    t_first = f0.t_mono_ns * 1e-9
    score = ref_t >= t_first + args.settle
    robust_settings = RobustSettings(
        calibration_timeout_s=0.5, use_mag=False, gps_latency_s=args.latency, nonholonomic_std_m_s=args.nhc_std
    )

    for outage in (0.0, 10.0, 30.0):
        o0 = t_first + args.outage_start
        fixes = [f for f in fixes_all if not (outage > 0 and o0 <= f.t_mono_ns * 1e-9 < o0 + outage)]
        window = (ref_t >= o0) & (ref_t < o0 + outage) if outage > 0 else None
        # GPS only: hold the last fix
        fix_t = np.array([f.t_mono_ns * 1e-9 for f in fixes])
        fix_ne = np.array([geodetic_to_ned(f.lat_deg, f.lon_deg, f.alt_msl_m, *origin)[:2] for f in fixes])
        idx = np.searchsorted(fix_t, ref_t, side="right") - 1
        held = np.where(idx[:, None] >= 0, fix_ne[np.maximum(idx, 0)], np.nan)
        res = {"gps_only": stats(np.linalg.norm(held - ref_ne, axis=1), score, window)}
        at_fix = np.array([np.interp(t, ref_t, ref_ne[:, 0]) for t in fix_t]), np.array(
            [np.interp(t, ref_t, ref_ne[:, 1]) for t in fix_t]
        )
        e_fix = np.hypot(fix_ne[:, 0] - at_fix[0], fix_ne[:, 1] - at_fix[1])
        res["gps_only"]["rms_at_fix_m"] = round(float(np.sqrt(np.mean(e_fix[fix_t >= t_first + args.settle] ** 2))), 3)
        for name, nav in (("paper", PaperNavigator()), ("robust", RobustNavigator(robust_settings))):
            est = run(nav, imu_t, acc, gyr, fixes, ref_t, origin)
            res[name] = stats(np.linalg.norm(est - ref_ne, axis=1), score, window)
            if name == "robust":
                h = nav.health
                res[name].update(gps_pos_gated=h.gps_pos_gated, gps_resets=h.gps_resets, heading=h.heading_source, resets=h.filter_resets)
            res[name]["phase"] = nav.status.phase
        for name, r in res.items():
            print(json.dumps({"scenario": f"outage_{int(outage)}s", "estimator": name, "fixes": len(fixes), **r}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
