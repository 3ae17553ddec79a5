"""Attitude of both profiles against BROAD optical ground truth, beside VQF.

    python -m benchmarks.attitude_broad ../shared/datasets/broad/*.hdf5   (from the repository)

For each trial prints one JSON line per estimator ("paper", "robust", "vqf") with the
total / heading / inclination RMSE in degrees (BROAD metric, README.txt of the dataset):
``e = q_est (x) conj(q_ref)`` (scalar first, both sensor -> ENU),
``total = 2 acos(|e_w|)``, ``heading = 2 atan(|e_z / e_w|)``,
``inclination = 2 acos(sqrt(e_w^2 + e_z^2))``, over samples with ``movement`` true and a
finite reference. No heading offset is removed.

Frames: the BROAD sensor frame reads +g on z at rest, flat (z up; x forward, y left). Our
body frame is FRD, so ``v_frd = diag(1, -1, -1) v_sensor`` (180 deg about x), for gyro,
accelerometer and magnetometer alike. Our quaternions are FRD -> NED; they are turned into
sensor -> ENU by ``q_enu<-ned (x) q (x) q_frd<-sensor`` with ``q_enu<-ned`` the 180 deg
rotation about (1, 1, 0)/sqrt 2. VQF runs on the raw sensor-frame data (its earth frame
is ENU).

Profiles: "paper" is ``PaperNavigator`` (Mahony-Kp + tilt-compensated magnetic heading)
without GPS (its attitude filter, read from the navigator); "robust" is
``RobustNavigator`` without GPS (the EKF's attitude: accelerometer tilt updates,
magnetometer heading updates with disturbance rejection, ZUPT/zero-rate at rest), via
``RobustNavigator.attitude_wxyz()``. Both use their default settings except where
``--robust-*`` options say otherwise; ``gps_latency_s = 0`` (no GPS: no delayed horizon).

Options: ``--only robust,vqf`` runs a subset of the estimators; ``--jobs 2`` runs trials in
parallel processes; ``--markdown`` prints, after the JSON lines, a per-trial table
(total / heading / inclination of every estimator, robust beside VQF), the means, and
whether robust holds the acceptance bound of docs/robust.md on each trial: total RMSE
<= ``max(1.5 x VQF, VQF + 1 deg)``, and mean over the trials <= VQF's mean.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

from fusion.navigator import PaperNavigator, PaperSettings
from fusion.robust import RobustNavigator, RobustSettings, calibrated_accel_ekf

S2B = np.diag([1.0, -1.0, -1.0])  # BROAD sensor (x fwd, y left, z up) -> body FRD
_Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
_Q_FRD_SENSOR = np.array([0.0, 1.0, 0.0, 0.0])


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) or (4,) arrays, scalar first."""
    pw, px, py, pz = np.moveaxis(np.asarray(p, float), -1, 0)
    qw, qx, qy, qz = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def frd_ned_to_sensor_enu(q_frd_ned: np.ndarray) -> np.ndarray:
    return qmul(qmul(_Q_ENU_NED, q_frd_ned), _Q_FRD_SENSOR)


def broad_errors(q_est: np.ndarray, q_ref: np.ndarray, movement: np.ndarray) -> dict[str, float]:
    conj = q_ref * np.array([1.0, -1.0, -1.0, -1.0])
    e = qmul(q_est, conj)
    ok = movement & np.all(np.isfinite(q_ref), axis=1) & np.all(np.isfinite(q_est), axis=1)
    e = e[ok]
    ew, ez = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(ew, 0, 1))
    heading = 2 * np.arctan(np.abs(ez / np.maximum(ew, 1e-12)))
    incl = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + ez**2), 0, 1))

    def rmse(x: np.ndarray) -> float:
        return float(np.degrees(np.sqrt(np.mean(x * x))))

    return {"total_deg": rmse(total), "heading_deg": rmse(heading), "inclination_deg": rmse(incl), "samples": int(ok.sum())}


def run_paper(t_ns: np.ndarray, acc: np.ndarray, gyr: np.ndarray, mag: np.ndarray, settings: PaperSettings) -> np.ndarray:
    nav = PaperNavigator(settings)
    out = np.full((len(t_ns), 4), np.nan)
    for k in range(len(t_ns)):
        t = int(t_ns[k])
        nav.on_imu(t, acc[k], gyr[k])
        nav.on_mag(t, mag[k])
        if nav.phase != "calibrating" and not nav._att_needs_init:  # noqa: SLF001 (benchmark)
            out[k] = nav._att.q  # noqa: SLF001
    return out


def run_robust(t_ns: np.ndarray, acc: np.ndarray, gyr: np.ndarray, mag: np.ndarray, settings: RobustSettings) -> tuple[np.ndarray, object]:
    nav = RobustNavigator(settings)
    out = np.full((len(t_ns), 4), np.nan)
    for k in range(len(t_ns)):
        t = int(t_ns[k])
        nav.on_imu(t, acc[k], gyr[k])
        nav.on_mag(t, mag[k])
        q = nav.attitude_wxyz()
        if q is not None:
            out[k] = q
    return out, nav


def robust_settings_broad(args: argparse.Namespace) -> RobustSettings:
    """The one settings set used for every BROAD trial."""
    return dataclasses.replace(
        broad_default_settings(),
        mag_yaw_std_rad=math.radians(args.robust_mag_std_deg),
        gravity_std_m_s2=args.robust_gravity_std,
        mag_update_interval_s=args.robust_mag_interval,
    )


def broad_default_settings() -> RobustSettings:
    """The daemon's settings as for a calibrated installation: BROAD's accelerometers are
    calibrated (measured: at rest, trial 14 at 166-168 s, the raw accelerometer's tilt is
    0.2 deg from the optical truth, a horizontal bias of about 0.03 m/s^2), so the filter
    gets the calibrated accelerometer's bias prior, as the daemon does when an installation
    calibration with an accelerometer fit is applied (``companion.daemon.make_navigator``).
    No GPS: no latency."""
    return RobustSettings(gps_latency_s=0.0, ekf=calibrated_accel_ekf())


PROFILES = ("paper", "robust", "vqf")


def vqf_bound_deg(vqf_total_deg: float) -> float:
    """Per-trial acceptance bound of the robust profile (docs/robust.md):
    ``max(1.5 x VQF, VQF + 1 deg)`` on the total RMSE."""
    return max(1.5 * vqf_total_deg, vqf_total_deg + 1.0)


def evaluate_trial(path: str, profiles: tuple[str, ...] = PROFILES, robust_settings: RobustSettings | None = None) -> dict[str, dict]:
    """BROAD errors of the requested estimators on one trial file: {profile: result}."""
    import h5py  # benchmark-only dependency

    with h5py.File(path, "r") as f:
        fs = float(f.attrs["sampling_rate"])
        acc_s, gyr_s, mag_s = f["imu_acc"][:], f["imu_gyr"][:], f["imu_mag"][:]
        q_ref, movement = f["opt_quat"][:], f["movement"][:].astype(bool)
    t_ns = np.round(np.arange(len(acc_s)) / fs * 1e9).astype(np.int64) + 1_000_000_000
    acc, gyr, mag = acc_s @ S2B.T, gyr_s @ S2B.T, mag_s @ S2B.T
    results: dict[str, dict] = {}
    if "paper" in profiles:
        t0 = time.perf_counter()
        results["paper"] = broad_errors(frd_ned_to_sensor_enu(run_paper(t_ns, acc, gyr, mag, PaperSettings())), q_ref, movement)
        results["paper"]["us_per_sample"] = round((time.perf_counter() - t0) / len(t_ns) * 1e6, 1)
    if "robust" in profiles:
        t1 = time.perf_counter()
        q_rob, nav = run_robust(t_ns, acc, gyr, mag, robust_settings or broad_default_settings())
        results["robust"] = broad_errors(frd_ned_to_sensor_enu(q_rob), q_ref, movement)
        h = nav.health
        results["robust"].update(
            mag_disturbed_count=h.mag_disturbed_count, mag_gated=h.mag_gated,
            gravity_rejected=h.gravity_rejected, zupt_updates=h.zupt_updates, resets=h.filter_resets,
            tilt_resets=h.tilt_resets, us_per_sample=round((time.perf_counter() - t1) / len(t_ns) * 1e6, 1),
        )  # fmt: skip
    if "vqf" in profiles:
        from vqf import VQF  # benchmark-only dependency

        v = VQF(1.0 / fs)
        o = v.updateBatch(np.ascontiguousarray(gyr_s), np.ascontiguousarray(acc_s), np.ascontiguousarray(mag_s))
        results["vqf"] = broad_errors(o["quat9D"], q_ref, movement)
    return results


def _trial_job(job: tuple) -> tuple[str, dict]:
    path, profiles, settings = job
    return os.path.splitext(os.path.basename(path))[0], evaluate_trial(path, profiles, settings)


def markdown_table(per_trial: list[tuple[str, dict]]) -> str:
    """Per-trial table (total / heading / inclination RMSE in deg per estimator), the means,
    and the robust-vs-VQF acceptance check where both are present."""
    profs = [p for p in PROFILES if any(p in r for _, r in per_trial)]
    check = "robust" in profs and "vqf" in profs
    head = ["trial"] + [f"{p} tot / head / incl" for p in profs] + (["bound", "ok"] if check else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fails = []
    for trial, r in per_trial:
        row = [trial]
        for p in profs:
            x = r.get(p)
            row.append("-" if x is None else f"{x['total_deg']:.2f} / {x['heading_deg']:.2f} / {x['inclination_deg']:.2f}")
        if check:
            b = vqf_bound_deg(r["vqf"]["total_deg"])
            ok = r["robust"]["total_deg"] <= b
            fails += [] if ok else [trial]
            row += [f"{b:.2f}", "yes" if ok else "**no**"]
        lines.append("| " + " | ".join(row) + " |")
    means = {p: float(np.mean([r[p]["total_deg"] for _, r in per_trial if p in r])) for p in profs}

    def _mean(p, k):
        return float(np.mean([r[p][k] for _, r in per_trial if p in r]))

    row = [f"**mean of {len(per_trial)}**"] + [
        f"{means[p]:.2f} / {_mean(p, 'heading_deg'):.2f} / {_mean(p, 'inclination_deg'):.2f}" for p in profs]
    if check:
        row += [f"{means['vqf']:.2f}", "yes" if means["robust"] <= means["vqf"] else "**no**"]
    lines.append("| " + " | ".join(row) + " |")
    if check:
        verdict = "PASS" if not fails and means["robust"] <= means["vqf"] else "FAIL"
        lines.append("")
        lines.append(f"robust vs VQF: {verdict} (mean {means['robust']:.3f} vs {means['vqf']:.3f} deg; "
                     f"trials over the bound: {', '.join(fails) if fails else 'none'})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--robust-mag-std-deg", type=float, default=RobustSettings().mag_yaw_std_rad * 180 / math.pi)
    ap.add_argument("--robust-gravity-std", type=float, default=RobustSettings().gravity_std_m_s2)
    ap.add_argument("--robust-mag-interval", type=float, default=RobustSettings().mag_update_interval_s)
    ap.add_argument("--no-vqf", action="store_true")
    ap.add_argument("--only", default=None, help="comma-separated subset of paper,robust,vqf")
    ap.add_argument("--jobs", type=int, default=1, help="trials in parallel processes (<= 2 on a shared machine)")
    ap.add_argument("--markdown", action="store_true", help="per-trial table, means and the VQF bound check")
    args = ap.parse_args(argv)
    profiles = tuple(PROFILES if args.only is None else [p.strip() for p in args.only.split(",") if p.strip()])
    bad = [p for p in profiles if p not in PROFILES]
    if bad:
        ap.error(f"--only: unknown estimator(s) {bad}; choose from {PROFILES}")
    if args.no_vqf:
        profiles = tuple(p for p in profiles if p != "vqf")
    jobs = [(path, profiles, robust_settings_broad(args)) for path in args.files]
    per_trial: list[tuple[str, dict]] = []
    if args.jobs > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(args.jobs, len(jobs))) as ex:
            it = ex.map(_trial_job, jobs)
            for trial, results in it:
                per_trial.append((trial, results))
                _print_json(trial, results)
    else:
        for job in jobs:
            trial, results = _trial_job(job)
            per_trial.append((trial, results))
            _print_json(trial, results)
    if args.markdown:
        print()
        print(markdown_table(per_trial))
    return 0


def _print_json(trial: str, results: dict) -> None:
    for name, r in results.items():
        print(json.dumps({"trial": trial, "profile": name, **{k: (round(x, 3) if isinstance(x, float) else x) for k, x in r.items()}}))
    sys.stdout.flush()


if __name__ == "__main__":
    raise SystemExit(main())
