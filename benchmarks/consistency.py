"""Are the reported accuracies honest? Reported 1-sigma against the real error, robust profile.

    python -m benchmarks.consistency [--seeds 0,1,2,3,4] [--duration 180] [--settle 30]
                                     [--scenarios tennis_court,car_drive,static]
                                     [--comma DIR | --no-comma] [--json]

What the daemon reports all derives from ``NavEstimate.pos_std_ned_m`` /
``vel_std_ned_m_s`` (``h_acc_m``, ``v_acc_m``, ``s_acc_m_s``): GPS_INPUT
horiz/vert/speed_accuracy, HIL_GPS eph/epv, the /nav/state std and the LocationFix
covariance. So scoring ``estimate()`` scores all of them.

Per epoch (every ``estimate()`` the run scores, 20 Hz), after ``--settle`` s of navigation:
- horizontal: ``|error NE|`` against ``h_acc_m`` (radial 1-sigma: GPS_RAW_INT.h_acc);
- vertical: ``|error D|`` against ``v_acc_m``;
- speed: ``|error v NED|`` against ``s_acc_m_s`` (the 3-D norm of the velocity std);
- hx (per axis): ``|error N|`` and ``|error E|`` against ``h_acc_axis_m``, the larger of
  the two 1-sigma, which GPS_INPUT.horiz_accuracy and HIL_GPS.eph carry (EKF3 and EKF2
  take it as each axis's 1-sigma); honest: 68 % (1x), 95 % (2x) for a Gaussian;
- vx (per axis): each velocity axis's error against ``s_acc_axis_m_s``, the per-axis
  speed accuracy EKF3 takes GPS_INPUT.speed_accuracy for (sent as the 3-D norm while
  this column is short of 95 %: mavlink_bridge.messages.gps_input_fields).

Printed per scenario: the fraction of epochs with error <= 1x and <= 2x the reported
accuracy, the median reported accuracy, the RMS error and their ratio. For a Gaussian
horizontal error the honest values are 63 % (1x) and 98 % (2x); targets: 2x >= 95 %
(horizontal) and median reported <= 3x the RMS error (not uselessly pessimistic).

Simulated scenarios (``drivers.sim.trajectory``: tennis_court, car_drive, static) run
through ``benchmarks.tennis_court.run_sim`` (the real driver on the simulated vehicle at
accelerated time, NMEA through ``drivers.gps_nmea``, robust defaults as ``companion demo
--profile robust`` builds them), for each seed; the ``all`` row pools the seeds. A row is
reproducible to the bit for its seed (docs/benchmarks.md, "Determinism").

comma2k19 (``benchmarks.comma2k19`` data and settings): the no-outage run scored after
``--settle`` s, and the 10 s / 30 s outages (starting 20 s after the first fix, as there)
scored from 15 s so that the epochs before, inside and after the outage count. Truth:
``global_pose`` (camera pose: ~1 m lever arm to the antenna is in the error); vertical
after removing the median fix-altitude minus reference-height offset (MSL vs ellipsoid).
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

from benchmarks.shared_data import datasets_dir
from fusion.geodesy import ecef_to_geodetic, geodetic_to_ned
from fusion.robust import RobustNavigator, RobustSettings

SCENARIOS = ("tennis_court", "car_drive", "static")
COMMA_DIR = str(datasets_dir() / "comma2k19_example1")
H_2X_TARGET = 0.95
MEDIAN_OVER_RMS_MAX = 3.0


class Epochs:
    """Errors and reported accuracies, one row per scored estimate."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.err_h: list[float] = []
        self.acc_h: list[float] = []
        self.err_v: list[float] = []
        self.acc_v: list[float] = []
        self.err_s: list[float] = []
        self.acc_s: list[float] = []
        # per axis, as EKF3 and EKF2 read GPS_INPUT / HIL_GPS (NavEstimate.h_acc_axis_m,
        # s_acc_axis_m_s): |error N|, |error E| against the horizontal per-axis 1-sigma,
        # each velocity axis against the per-axis speed accuracy
        self.err_n: list[float] = []
        self.err_e: list[float] = []
        self.acc_hax: list[float] = []
        self.err_vel_axes: list[tuple] = []
        self.acc_sax: list[float] = []

    def add(self, t, e_ned, acc_h, acc_v, e_vel=None, acc_s=None, est=None) -> None:
        self.t.append(float(t))
        self.err_h.append(math.hypot(e_ned[0], e_ned[1]))
        self.acc_h.append(float(acc_h))
        self.err_v.append(abs(e_ned[2]) if e_ned[2] is not None else math.nan)
        self.acc_v.append(float(acc_v))
        self.err_s.append(float(np.linalg.norm(e_vel)) if e_vel is not None else math.nan)
        self.acc_s.append(float(acc_s) if acc_s is not None else math.nan)
        self.err_n.append(abs(float(e_ned[0])))
        self.err_e.append(abs(float(e_ned[1])))
        self.acc_hax.append(float(est.h_acc_axis_m) if est is not None else math.nan)
        self.err_vel_axes.append(tuple(abs(float(x)) for x in e_vel) if e_vel is not None
                                 else (math.nan,) * 3)
        self.acc_sax.append(float(est.s_acc_axis_m_s) if est is not None else math.nan)

    def extend(self, other: "Epochs") -> None:
        for k in vars(self):
            getattr(self, k).extend(getattr(other, k))

    def since(self, t0: float) -> "Epochs":
        out = Epochs()
        keep = [i for i, t in enumerate(self.t) if t >= t0]
        for k in vars(self):
            v = getattr(self, k)
            setattr(out, k, [v[i] for i in keep])
        return out


def axis_stats(err, acc) -> dict | None:
    e, a = np.asarray(err, float), np.asarray(acc, float)
    ok = np.isfinite(e) & np.isfinite(a)
    if not ok.any():
        return None
    e, a = e[ok], a[ok]
    rms = float(np.sqrt(np.mean(e * e)))
    med = float(np.median(a))
    return {
        "n": int(e.size),
        "within_1x": round(float(np.mean(e <= a)), 3),
        "within_2x": round(float(np.mean(e <= 2.0 * a)), 3),
        "median_reported": round(med, 3),
        "rms_error": round(rms, 3),
        "median_over_rms": round(med / rms, 2) if rms > 0 else None,
    }


def summarize(ep: Epochs) -> dict:
    vel_axes = [e for row in ep.err_vel_axes for e in row]
    return {
        "horizontal": axis_stats(ep.err_h, ep.acc_h),
        "vertical": axis_stats(ep.err_v, ep.acc_v),
        "speed": axis_stats(ep.err_s, ep.acc_s),
        # what GPS_INPUT.horiz_accuracy, HIL_GPS.eph and GPS_INPUT.speed_accuracy carry
        "horizontal_axis": axis_stats(ep.err_n + ep.err_e, ep.acc_hax + ep.acc_hax),
        "velocity_axis": axis_stats(vel_axes, [a for a in ep.acc_sax for _ in range(3)]),
    }


def passes(summary: dict) -> bool:
    """Horizontal, radial and per axis (what the autopilots get): within 2x >= 95 % and
    not uselessly pessimistic."""
    for key in ("horizontal", "horizontal_axis"):
        h = summary.get(key)
        if key == "horizontal_axis" and h is None:
            continue  # epochs without the per-axis figures
        if not (h and h["within_2x"] >= H_2X_TARGET and (h["median_over_rms"] or 0) <= MEDIAN_OVER_RMS_MAX):
            return False
    return True


# ---------------------------------------------------------------- simulator
def sim_epochs(scenario: str, seed: int, duration_s: float, settings: RobustSettings | None = None) -> Epochs:
    """One simulated run (``run_sim``), every scored estimate against the truth. ``t`` is
    seconds since navigation started (the first scored estimate)."""
    from benchmarks.tennis_court import run_sim

    ep = Epochs()
    t_nav: list[float] = []

    def on_estimate(est, tr) -> None:
        if not t_nav:
            t_nav.append(tr.t_s)
        e = geodetic_to_ned(est.lat_deg, est.lon_deg, est.alt_msl_m, tr.lat_deg, tr.lon_deg, tr.alt_msl_m)
        ev = np.subtract(est.vel_ned_m_s, tr.vel_ned_m_s)
        ep.add(tr.t_s - t_nav[0], e, est.h_acc_m, est.v_acc_m, ev, est.s_acc_m_s, est=est)

    run_sim(RobustNavigator(settings or RobustSettings()), duration_s, seed, on_estimate=on_estimate,
            scenario=scenario)
    return ep


# ---------------------------------------------------------------- comma2k19
def _ecef_to_ned_rot(lat_deg: float, lon_deg: float) -> np.ndarray:
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    return np.array([[-sl * co, -sl * so, cl], [-so, co, 0.0], [-cl * co, -cl * so, -sl]])


def comma_epochs(d: str, outage_s: float = 0.0, outage_start_s: float = 20.0,
                 settings: RobustSettings | None = None) -> Epochs:
    """The comma2k19 segment with the ``benchmarks.comma2k19`` robust settings; ``t`` is
    seconds since the first fix; every reference frame (20 Hz) is an epoch."""
    from benchmarks.comma2k19 import _load, estimates_at, thinned_fixes

    imu_t, acc = _load(d, "processed_log/IMU/accelerometer")
    _, gyr = _load(d, "processed_log/IMU/gyro")
    gt, gv = _load(d, "processed_log/GNSS/live_gnss_ublox")
    fixes_all = thinned_fixes(gt, gv)
    ref_t = np.load(os.path.join(d, "global_pose/frame_times.npy"))
    ref_ecef = np.load(os.path.join(d, "global_pose/frame_positions.npy"))
    ref_vecef = np.load(os.path.join(d, "global_pose/frame_velocities.npy"))
    f0 = fixes_all[0]
    origin = (f0.lat_deg, f0.lon_deg, f0.alt_msl_m)
    ref_ned = np.array([geodetic_to_ned(*ecef_to_geodetic(*map(float, p)), *origin) for p in ref_ecef])
    ref_vned = ref_vecef @ _ecef_to_ned_rot(origin[0], origin[1]).T
    # MSL fix altitudes vs the reference's ellipsoidal heights: remove the median offset
    fix_t = np.array([f.t_mono_ns * 1e-9 for f in fixes_all])
    fix_d = np.array([geodetic_to_ned(f.lat_deg, f.lon_deg, f.alt_msl_m, *origin)[2] for f in fixes_all])
    d_off = float(np.median(fix_d - np.interp(fix_t, ref_t, ref_ned[:, 2])))
    t_first = fix_t[0]
    o0 = t_first + outage_start_s
    fixes = [f for f in fixes_all if not (outage_s > 0 and o0 <= f.t_mono_ns * 1e-9 < o0 + outage_s)]
    nav = RobustNavigator(settings or comma_settings())
    ep = Epochs()
    for ri, est in estimates_at(nav, imu_t, acc, gyr, fixes, ref_t):
        if est is not None:
            n, e, dd = geodetic_to_ned(est.lat_deg, est.lon_deg, est.alt_msl_m, *origin)
            err = (n - ref_ned[ri, 0], e - ref_ned[ri, 1], dd - ref_ned[ri, 2] - d_off)
            ev = np.subtract(est.vel_ned_m_s, ref_vned[ri])
            ep.add(ref_t[ri] - t_first, err, est.h_acc_m, est.v_acc_m, ev, est.s_acc_m_s, est=est)
    return ep


def comma_settings() -> RobustSettings:
    """The settings of ``benchmarks.comma2k19`` (its defaults)."""
    return RobustSettings(calibration_timeout_s=0.5, use_mag=False, gps_latency_s=0.1, nonholonomic_std_m_s=0.2)


# ---------------------------------------------------------------- report
def _line(name: str, s: dict) -> str:
    parts = [f"{name:<26}"]
    for ax in ("horizontal", "vertical", "speed", "horizontal_axis", "velocity_axis"):
        a = s.get(ax)
        label = {"horizontal_axis": "hx", "velocity_axis": "vx"}.get(ax, ax[0])
        if a is None:
            parts.append(f"{label}: -")
        else:
            parts.append(
                f"{label}: <=1x {a['within_1x']:5.3f} <=2x {a['within_2x']:5.3f} "
                f"med {a['median_reported']:6.3f} rms {a['rms_error']:6.3f} ({a['median_over_rms']}x)"
            )
    return " | ".join(parts) + ("" if passes(s) else "  <- FAIL")


def run(seeds=(0, 1, 2, 3, 4), duration_s=180.0, settle_s=30.0, scenarios=SCENARIOS,
        comma_dir: str | None = COMMA_DIR) -> list[dict]:
    rows = []
    for sc in scenarios:
        pooled = Epochs()
        for seed in seeds:
            ep = sim_epochs(sc, seed, duration_s).since(settle_s)
            pooled.extend(ep)
            rows.append({"scenario": sc, "seed": seed, **summarize(ep)})
        rows.append({"scenario": sc, "seed": "all", **summarize(pooled)})
    if comma_dir and os.path.isdir(comma_dir):
        rows.append({"scenario": "comma2k19", "seed": "-", **summarize(comma_epochs(comma_dir).since(settle_s))})
        for out in (10.0, 30.0):
            ep = comma_epochs(comma_dir, outage_s=out).since(15.0)
            rows.append({"scenario": f"comma2k19_outage_{int(out)}s", "seed": "-", **summarize(ep)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--duration", type=float, default=180.0, help="simulated seconds per run")
    ap.add_argument("--settle", type=float, default=30.0, help="s of navigation before scoring")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--comma", default=COMMA_DIR)
    ap.add_argument("--no-comma", action="store_true")
    ap.add_argument("--json", action="store_true", help="JSON lines instead of the table")
    a = ap.parse_args(argv)
    rows = run(tuple(int(s) for s in a.seeds.split(",") if s), a.duration, a.settle,
               tuple(s for s in a.scenarios.split(",") if s), None if a.no_comma else a.comma)
    for r in rows:
        print(json.dumps(r) if a.json else _line(f"{r['scenario']} seed {r['seed']}", r))
    pooled = [r for r in rows if r["seed"] in ("all", "-") and "outage" not in r["scenario"]]
    ok = all(passes(r) for r in pooled)
    print(json.dumps({"verdict": "PASS" if ok else "FAIL",
                      "target": f"horizontal (radial and per axis) <=2x in >= {H_2X_TARGET:.0%} and median <= {MEDIAN_OVER_RMS_MAX}x RMS"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
