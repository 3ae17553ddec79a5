"""All benchmarks, one table, JSON in ``benchmarks/results/latest.json``.

    python -m benchmarks.run_all [--quick] [--out PATH]

Runs ``benchmarks.speed``, ``benchmarks.daemon_load`` (100 Hz and 1 kHz IMU, 10 Hz GPS),
``benchmarks.latency`` (same rates; and GPS_INPUT's arrival gaps at 100 Hz while a
``disk_stall`` fault blocks the log's writes for 3 s), ``benchmarks.replay_speed`` (``companion replay``
throughput over a 10-minute 100 Hz log made at accelerated time; marked "not available"
if ``companion replay --help`` does not exit 0), ``benchmarks.consistency`` (reported
accuracy against the real error: simulated scenarios x seeds, and comma2k19 when present)
and, when their data are present under shared/datasets beside the repository (``benchmarks.shared_data``), the accuracy benchmarks
``benchmarks.attitude_broad`` and ``benchmarks.comma2k19``.

Each row: name, value, unit, target, pass/fail ("-" when the issue sets no target), and
the command that reproduces it. Full (default): daemon runs of 30 s, latency runs of
20 s, 5 speed repetitions, a 10-minute replay log timed twice, consistency over 5 seeds x
180 s; ``--quick``: 10 s, 10 s, 3 repetitions, a 2-minute replay log timed once, one BROAD
trial, consistency over 2 seeds x 90 s. On a 2-core machine the full run took 608 s on
2026-12-17 (before the disk-stall run, ~20 s more was added).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.shared_data import datasets_dir
from benchmarks.shared_data import shown as shown_path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DATA = datasets_dir()  # BENCH_DATA_DIR overrides
PY = "python"


def _row(name, value, unit, target="-", ok=None, cmd="", note="") -> dict:
    return {"name": name, "value": value, "unit": unit, "target": target,
            "pass": "-" if ok is None else ("PASS" if ok else "FAIL"), "command": cmd, "note": note}


def machine() -> dict:
    model = ""
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                model = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": model, "python": platform.python_version(),
            "platform": platform.platform(), "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE")}


def speed_rows(reps: int) -> tuple[list[dict], dict]:
    from benchmarks import speed

    res = speed.run(reps=reps)
    r, q = res["results"], res["ratios"]
    cmd = f"{PY} -m benchmarks.speed --reps {reps}"
    rows = []
    for name, unit_note in (("mahony_update", ""), ("paper_on_imu", ""), ("robust_on_imu", ""),
                            ("robust_on_imu_reference", ""),
                            ("imufusion", "reference (C)"), ("ahrs_madgwick", "reference (numpy)"),
                            ("ekf_predict", ""), ("ekf_predict_reference", ""), ("ekf_predict_cov10", ""),
                            ("ekf_gps_update", "per fix"), ("ekf_gps_update_reference", "per fix"),
                            ("paper_kf_predict", ""), ("paper_kf_update", "per fix"),
                            ("daemon_mount_matmul", ""), ("recorder_write_imu", "")):
        if name in r:
            unit = "us/fix" if unit_note == "per fix" else "us/sample"
            rows.append(_row(f"speed {name}", round(r[name]["us_per_sample"], 2), unit,
                             cmd=cmd + f" --case {name}", note=unit_note or r[name]["what"]))
    if "mahony_vs_imufusion" in q:
        v = q["mahony_vs_imufusion"]
        rows.append(_row("attitude update cost / imufusion", round(v, 2), "x", "<= 5", v <= 5.0, cmd))
    if "ahrs_vs_mahony" in q:
        v = q["ahrs_vs_mahony"]
        rows.append(_row("ahrs Madgwick cost / attitude update", round(v, 2), "x", ">= 5", v >= 5.0, cmd))
    # issue 16: the compiled core's targets, each beside the reference in the same run
    if "robust_on_imu" in r:
        v = r["robust_on_imu"]["us_per_sample"]
        rows.append(_row("robust step, compiled core", round(v, 2), "us/sample",
                         f"<= {speed.TARGET_ROBUST_STEP_US:g}", v <= speed.TARGET_ROBUST_STEP_US,
                         cmd + " --case robust_on_imu"))
    if "ekf_gps_update" in r:
        v = r["ekf_gps_update"]["us_per_sample"]
        rows.append(_row("GPS fix update, compiled core", round(v, 2), "us/fix",
                         f"<= {speed.TARGET_GPS_FIX_US:g}", v <= speed.TARGET_GPS_FIX_US,
                         cmd + " --case ekf_gps_update"))
    for name, what in (("robust_on_imu", "robust step"), ("ekf_gps_update", "GPS fix update"),
                       ("ekf_predict", "EKF predict")):
        k = name + "_reference_vs_compiled"
        if k in q:
            v = q[k]
            rows.append(_row(f"{what}: reference / compiled", round(v, 2), "x",
                             f">= {speed.TARGET_COMPILED_SPEEDUP:g}", v >= speed.TARGET_COMPILED_SPEEDUP,
                             cmd + f" --case {name} --case {name}_reference"))
    if "paper_on_imu_vs_imufusion" in q:
        rows.append(_row("paper on_imu (whole) / imufusion", round(q["paper_on_imu_vs_imufusion"], 2), "x",
                         cmd=cmd, note="whole navigator step, not only attitude: informational"))
    if "ahrs_vs_paper_on_imu" in q:
        rows.append(_row("ahrs Madgwick / paper on_imu (whole)", round(q["ahrs_vs_paper_on_imu"], 2), "x",
                         cmd=cmd, note="informational"))
    return rows, res


def load_rows(duration: float) -> tuple[list[dict], dict]:
    from benchmarks import daemon_load

    res = daemon_load.run(duration_s=duration, rates=(100.0, 1000.0), gps_rate_hz=10.0)
    rows = []
    for r in res["runs"]:
        hz = int(r["imu_rate_hz"])
        cmd = f"{PY} -m benchmarks.daemon_load --duration {duration:g} --imu-rate {hz}"
        tgt = hz >= 1000
        rows.append(_row(f"daemon CPU steady @{hz} Hz (whole process, incl. sim; robust)", _r(r["cpu_pct_steady"]),
                         "% of 1 core", "<= 10" if tgt else "-",
                         (r["cpu_pct_steady"] or 1e9) <= 10.0 if tgt else None, cmd,
                         "threads: " + ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["steady_threads_cpu_pct"].items()))))
        rows.append(_row(f"daemon CPU steady @{hz} Hz (daemon only, sim removed)",
                         _r(r["steady_daemon_only_cpu_pct"]), "% of 1 core", "<= 10" if tgt else "-",
                         (r["steady_daemon_only_cpu_pct"] or 1e9) <= 10.0 if tgt else None, cmd,
                         "sim-gps thread, and each thread's share in simulator code (SimI2CBus, vehicle truth, its record and score) subtracted"))
        rows.append(_row(f"daemon CPU whole run @{hz} Hz (incl. start-up)", _r(r["cpu_pct_total"]),
                         "% of 1 core", cmd=cmd, note=f"wait4 rusage over {r['wall_s']:.1f} s wall"))
        rows.append(_row(f"daemon dropped samples @{hz} Hz", r["dropped"], "samples", "0",
                         r["dropped"] == 0, cmd))
        rows.append(_row(f"daemon IMU received/expected @{hz} Hz", _r(r["imu_ratio"], 4), "ratio", "-", None, cmd,
                         f"{r['imu_received']}/{r['imu_expected']}"))
        rss = r["peak_rss_mib"]
        rows.append(_row(f"daemon peak RSS @{hz} Hz (whole process, incl. sim)", _r(rss, 1), "MiB",
                         f"<= {daemon_load.TARGET_PEAK_RSS_MIB:g}",
                         rss is not None and rss <= daemon_load.TARGET_PEAK_RSS_MIB, cmd,
                         "VmHWM of the child (its ru_maxrss includes this process's peak)"))
    return rows, res


def latency_rows(duration: float) -> tuple[list[dict], dict]:
    from benchmarks import latency

    res = latency.run(duration_s=duration, rates=(100.0, 1000.0))
    rows = []
    for r in res["runs"]:
        hz = int(r["imu_rate_hz"])
        cmd = f"{PY} -m benchmarks.latency --duration {duration:g} --imu-rate {hz}"
        for name, parts in r["messages"].items():
            tgt = latency.TARGET_P99_MS[name]
            e = parts["e2e"]
            if e["n"] == 0:
                rows.append(_row(f"latency {name} e2e p99 @{hz} Hz", None, "ms", f"<= {tgt:g}", False, cmd,
                                 "no matched message"))
                continue
            rows.append(_row(f"latency {name} e2e p50 @{hz} Hz", _r(e["p50_ms"], 3), "ms", cmd=cmd,
                             note=f"n={e['n']}"))
            rows.append(_row(f"latency {name} e2e p99 @{hz} Hz", _r(e["p99_ms"], 3), "ms", f"<= {tgt:g}",
                             e["p99_ms"] <= tgt, cmd, "IMU sample instant -> receipt, robust profile: "
                             "includes the read margin, the (simulated) I2C, fusion and send"))
            rows.append(_row(f"latency {name} e2e max @{hz} Hz", _r(e["max_ms"], 3), "ms", cmd=cmd))
            c = parts["compute_to_wire"]
            rows.append(_row(f"latency {name} compute->wire p99 @{hz} Hz", _r(c["p99_ms"], 3), "ms", cmd=cmd,
                             note="estimate computed -> receipt (daemon output path only)"))
            g = parts["arrival_gap"]
            if g["n"]:
                rows.append(_row(f"latency {name} arrival gap max @{hz} Hz", _r(g["max_ms"], 3), "ms", cmd=cmd,
                                 note=f"p99 {g['p99_ms']:.1f} ms; {g['late']} of {g['n']} gaps over "
                                      f"{latency.LATE_GAP_MS:g} ms (ArduPilot's GPS limit, on the average)"))
    return rows, res


DISK_STALL_FAULT = "disk_stall@8+3"  # issue 12: the log's writes block for 3 s
DISK_STALL_GAP_MAX_MS = 150.0  # issue 12: GPS_INPUT gaps stay under this meanwhile


def disk_stall_rows(duration: float) -> tuple[list[dict], dict]:
    """GPS_INPUT's arrival cadence while the log's writes block (the default log queue)."""
    from benchmarks import latency

    r = latency.run_one(duration_s=max(duration, 16.0), imu_rate_hz=100.0, faults=(DISK_STALL_FAULT,))
    cmd = f"{PY} -m benchmarks.latency --duration {max(duration, 16.0):g} --imu-rate 100 --fault {DISK_STALL_FAULT}"
    g = r.get("messages", {}).get("GPS_INPUT", {}).get("arrival_gap", {"n": 0})
    name = f"GPS_INPUT arrival gap max, {DISK_STALL_FAULT} @100 Hz"
    if not g["n"]:
        return [_row(name, None, "ms", f"< {DISK_STALL_GAP_MAX_MS:g}", False, cmd, f"no GPS_INPUT (rc {r['rc']})")], r
    return [_row(name, _r(g["max_ms"], 3), "ms", f"< {DISK_STALL_GAP_MAX_MS:g}", g["max_ms"] < DISK_STALL_GAP_MAX_MS,
                 cmd, f"p99 {g['p99_ms']:.1f} ms over {g['n']} gaps, the default log queue")], r


def accuracy_rows(quick: bool) -> tuple[list[dict], dict]:
    rows: list[dict] = []
    out: dict = {}
    broad = sorted(glob.glob(str(DATA / "broad" / "*.hdf5")))
    if broad:
        files = broad[:1] if quick else broad
        cmd = [sys.executable, "-m", "benchmarks.attitude_broad", *files]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        recs = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
        out["attitude_broad"] = recs
        shown = f"{PY} -m benchmarks.attitude_broad " + " ".join(map(shown_path, files))
        for prof in ("paper", "robust", "vqf"):
            v = [x["total_deg"] for x in recs if x.get("profile") == prof]
            if v:
                rows.append(_row(f"BROAD attitude total RMSE {prof} (mean of {len(v)} trials)",
                                 round(statistics.fmean(v), 3), "deg", cmd=shown))
        # acceptance of the robust profile without GPS (docs/robust.md): per trial
        # total <= max(1.5 x VQF, VQF + 1 deg), and the mean <= VQF's mean
        from benchmarks.attitude_broad import vqf_bound_deg

        by = {(x["trial"], x["profile"]): x for x in recs}
        pairs = [(t, by[(t, "robust")]["total_deg"], by[(t, "vqf")]["total_deg"])
                 for (t, prof) in by if prof == "robust" and (t, "vqf") in by]
        for t, rob, vq in pairs:
            rows.append(_row(f"BROAD {t} total RMSE robust (VQF {vq:.2f})", rob, "deg",
                             f"<= {vqf_bound_deg(vq):.2f}", rob <= vqf_bound_deg(vq), cmd=shown))
        if pairs and not quick:  # the mean criterion is over every trial
            mr, mv = statistics.fmean(p[1] for p in pairs), statistics.fmean(p[2] for p in pairs)
            rows.append(_row(f"BROAD robust mean total RMSE vs VQF ({len(pairs)} trials)", round(mr, 3), "deg",
                             f"<= VQF mean {mv:.3f}", mr <= mv, cmd=shown))
        if p.returncode != 0:
            rows.append(_row("BROAD attitude", None, "", cmd=shown, note="failed: " + p.stderr.strip()[-200:]))
    else:
        rows.append(_row("BROAD attitude", None, "", note="data not present: skipped"))
    c2k = DATA / "comma2k19_example1"
    if c2k.is_dir():
        cmd = [sys.executable, "-m", "benchmarks.comma2k19", str(c2k)]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        recs = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
        out["comma2k19"] = recs
        shown = f"{PY} -m benchmarks.comma2k19 {shown_path(c2k)}"
        for x in recs:
            if x.get("estimator") in ("paper", "robust", "gps_only"):
                rms_tgt = x["estimator"] == "robust" and x["scenario"] == "outage_0s"
                rows.append(_row(f"comma2k19 {x['scenario']} {x['estimator']} horizontal RMS", x.get("rms_m"), "m",
                                 f"<= {COMMA_RMS_TARGET_M:g}" if rms_tgt else "-",
                                 (x.get("rms_m") or 1e9) <= COMMA_RMS_TARGET_M if rms_tgt else None,
                                 cmd=shown, note=f"max {x.get('max_m')} m"))
            tgt = COMMA_MAX_TARGETS_M.get(x.get("scenario"))
            if x.get("estimator") == "robust" and tgt is not None:
                m = x.get("max_m")
                rows.append(_row(f"comma2k19 {x['scenario']} robust horizontal max", m, "m", f"<= {tgt:g}",
                                 m is not None and m <= tgt, shown,
                                 f"max inside the outage {x.get('max_in_outage_m')} m"))
        if p.returncode != 0:
            rows.append(_row("comma2k19", None, "", cmd=shown, note="failed: " + p.stderr.strip()[-200:]))
    else:
        rows.append(_row("comma2k19", None, "", note="data not present: skipped"))
    return rows, out


COMMA_MAX_TARGETS_M = {"outage_10s": 5.0, "outage_30s": 25.0}  # comma2k19 robust max error
COMMA_RMS_TARGET_M = 1.48  # no outage: GPS-only RMS at the fixes


def consistency_rows(quick: bool) -> tuple[list[dict], list[dict]]:
    """``benchmarks.consistency``: per scenario (seeds pooled) the fraction of epochs with
    horizontal error <= 2x the reported accuracy (>= 95 %) and the median reported over
    the RMS error (<= 3); speed and vertical as notes."""
    from benchmarks import consistency

    seeds, dur = ((0, 1), 90.0) if quick else ((0, 1, 2, 3, 4), 180.0)
    c2k = DATA / "comma2k19_example1"
    res = consistency.run(seeds=seeds, duration_s=dur, comma_dir=str(c2k) if c2k.is_dir() else None)
    cmd = f"{PY} -m benchmarks.consistency --seeds {','.join(map(str, seeds))} --duration {dur:g}"
    rows = []
    for r in res:
        if r["seed"] not in ("all", "-"):
            continue
        h, v, sp = r["horizontal"], r["vertical"], r["speed"]
        sc = r["scenario"]
        if h is None:
            rows.append(_row(f"consistency {sc}", None, "", cmd=cmd, note="no epochs"))
            continue
        gated = "outage" not in sc  # the outage runs are shown, the targets are on the others
        note = (f"<=1x {h['within_1x']}; vertical <=2x {v['within_2x'] if v else '-'}, "
                f"speed <=2x {sp['within_2x'] if sp else '-'} (median/RMS {sp['median_over_rms'] if sp else '-'})")
        rows.append(_row(f"consistency {sc}: horizontal error <= 2x reported", h["within_2x"], "fraction",
                         ">= 0.95" if gated else "-", h["within_2x"] >= consistency.H_2X_TARGET if gated else None,
                         cmd, note))
        mr = h["median_over_rms"]
        rows.append(_row(f"consistency {sc}: median reported h_acc / RMS error", mr, "x",
                         "<= 3" if gated else "-", (mr is not None and mr <= 3.0) if gated else None, cmd,
                         f"median {h['median_reported']} m, RMS {h['rms_error']} m"))
    return rows, res


def replay_rows(quick: bool, res: dict | None = None) -> tuple[list[dict], dict]:
    """Replay throughput (``benchmarks.replay_speed``): ``companion replay`` over a 10-minute
    100 Hz log (``--quick``: 2 minutes, said in the row name). ``res``: format a result
    already computed instead of running the benchmark."""
    minutes, reps = (2.0, 1) if quick else (10.0, 2)
    cmd = f"{PY} -m benchmarks.replay_speed --minutes {minutes:g} --reps {reps}"
    if res is None:
        from benchmarks import replay_speed

        exe = replay_speed.companion_exe()
        try:
            rc = subprocess.run([exe, "replay", "--help"], capture_output=True, timeout=60,
                                cwd=ROOT).returncode
        except (OSError, subprocess.TimeoutExpired):
            rc = -1
        if rc != 0:
            return [_row("replay throughput", None, "x real time", f">= {replay_speed.TARGET_X:g}",
                         cmd="companion replay --help",
                         note=f"not available (companion replay --help exit {rc})")], {}
        res = replay_speed.run(minutes=minutes, reps=reps)
    lg, st, tgt, runs = res["log"], res["startup"], res["target_x_real_time"], res["runs"]
    dur_min = round(lg["duration_s"] / 60.0, 2)
    cmd = (f"{PY} -m benchmarks.replay_speed --minutes {dur_min:g} --reps {len(runs)}"
           + ("" if "paper" in res else " --no-paper"))
    what = f"{dur_min:g}-min {lg['imu_rate_hz']:g} Hz log" + (" (--quick: shorter log)" if quick else "")
    x = res["x_real_time"]
    if res["identical"]:
        pp = res.get("printed_processing_s")
        note = (f"`{runs[0]['command']}` wall {res['replay_wall_s']:g} s (median of {len(runs)}), "
                f"CPU {res['replay_cpu_s']:g} s, for {lg['duration_s']:g} s of {lg['profile']} log "
                f"({lg['gps_rate_hz']:g} Hz GPS); IDENTICAL; processing time printed by replay: "
                + ("none" if pp is None else f"{pp:g} s"))
    else:
        bad = next(r for r in runs if r["rc"] != 0 or not r["identical"])
        note = f"replay failed or differed: rc {bad['rc']}, {bad['verdict'] or bad['stderr_tail'][-150:]}"
    rows = [_row(f"replay throughput, {what}", x, "x real time", f">= {tgt:g}",
                 x is not None and x >= tgt, cmd, note)]
    rows.append(_row(f"replay throughput excl. start-up, {what}", res["x_real_time_excl_startup"],
                     "x real time", cmd=cmd,
                     note=f"start-up = the same command on a {res['startup_log']['duration_s']:g} s log: "
                          f"{st['wall_s']:g} s wall"))
    if "paper" in res:
        p = res["paper"]
        rows.append(_row(f"replay throughput --profile paper, {what}", res["paper_x_real_time"],
                         "x real time", cmd=cmd, note=f"same log, `--profile paper`: wall {p['wall_s']:g} s; "
                                                      "informational"))
    rows.append(_row(f"replay log generation, {what}", lg["gen_wall_s"], "s", cmd=cmd,
                     note=f"accelerated time (soak wiring, fake clock): {lg['gen_x_real_time']}x real time, "
                          f"{sum(lg['records'].values())} records, {lg['bytes'] / 2**20:.1f} MiB"))
    return rows, res


def _r(v, nd: int = 2):
    return round(v, nd) if isinstance(v, (int, float)) else v


def print_table(rows: list[dict], out=sys.stdout) -> None:
    w = max(len(r["name"]) for r in rows)
    print(f"{'name':<{w}}  {'value':>10} {'unit':<12} {'target':<7} {'pass':<5} command", file=out)
    for r in rows:
        v = "-" if r["value"] is None else str(r["value"])
        note = f"  # {r['note']}" if r["note"] else ""
        print(f"{r['name']:<{w}}  {v:>10} {r['unit']:<12} {r['target']:<7} {r['pass']:<5} {r['command']}{note}",
              file=out)


def markdown_table(rows: list[dict]) -> str:
    lines = ["| name | value | unit | target | pass | command | note |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        v = "-" if r["value"] is None else str(r["value"])
        lines.append(f"| {r['name']} | {v} | {r['unit']} | {r['target']} | {r['pass']} | `{r['command']}` | {r['note']} |")
    return "\n".join(lines)


def startup_rows(reps: int) -> tuple[list[dict], dict]:
    """Start to first HEARTBEAT / first 3D GPS_INPUT (``benchmarks.startup``): the first
    start with an empty bytecode cache, then the median of the later ones (issue 16)."""
    from benchmarks import startup

    res = startup.run(reps=reps)
    cmd = f"{PY} -m benchmarks.startup --reps {reps}"
    f = res["first_start"]
    return [
        _row("start-up, first start (empty bytecode cache): first 3D GPS_INPUT", f["first_fix_s"], "s",
             cmd=cmd, note=f"first HEARTBEAT {f['heartbeat_s']} s; the 3 s rest calibration included"),
        _row("start-up, later starts: first 3D GPS_INPUT", res["later_first_fix_s"], "s", cmd=cmd,
             note=f"median of {len(res['later_starts'])}; first HEARTBEAT {res['later_heartbeat_s']} s"),
    ], res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (~2 min)")
    ap.add_argument("--out", default=str(RESULTS / "latest.json"))
    ap.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    reps, load_s, lat_s = (3, 10.0, 10.0) if args.quick else (5, 30.0, 20.0)
    rows: list[dict] = []
    raw: dict = {}
    for key, fn in (("speed", lambda: speed_rows(reps)), ("daemon_load", lambda: load_rows(load_s)),
                    ("latency", lambda: latency_rows(lat_s)),
                    ("disk stall", lambda: disk_stall_rows(lat_s)), ("replay", lambda: replay_rows(args.quick)),
                    ("startup", lambda: startup_rows(2 if args.quick else 4)),
                    ("accuracy", lambda: accuracy_rows(args.quick)),
                    ("consistency", lambda: consistency_rows(args.quick))):
        print(f"[run_all] {key} ...", file=sys.stderr, flush=True)
        try:
            rr, raw[key] = fn()
        except Exception as exc:  # one broken benchmark must not hide the others
            rr = [_row(key, None, "", note=f"failed: {type(exc).__name__}: {exc}")]
        rows.extend(rr)
    elapsed = time.monotonic() - t0
    doc = {"created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "quick": args.quick,
           "elapsed_s": round(elapsed, 1), "machine": machine(), "rows": rows, "raw": raw}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=str))
    print_table(rows)
    if args.markdown:
        print()
        print(markdown_table(rows))
    print(f"\n{len(rows)} rows in {elapsed:.0f} s; JSON: {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
