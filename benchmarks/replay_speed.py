"""Replay throughput: ``companion replay`` over a 10-minute 100 Hz log, in x real time.

    python -m benchmarks.replay_speed [--minutes 10] [--imu-rate 100] [--gps-rate 10]
                                      [--profile robust|paper] [--reps 2] [--no-paper]
                                      [--no-truth] [--keep DIR] [--json FILE]

1. **The log** is produced at accelerated time by ``benchmarks.soak.run_soak`` (fake
   clock, nothing sleeps): the simulated vehicle, the real MPU-9150 driver and NMEA line
   reader, ``feed_sample`` into ``make_navigator``, the MAVLink bridge, and the daemon's
   ``RotatingRecorder`` with its rotation period (``LogConfig.max_duration_s``, 3600 s:
   one file). The configuration is the one ``companion demo --imu-rate 100 --gps-rate 10
   --profile robust --scenario car_drive`` records, written as the daemon writes it
   (``companion.config`` and ``companion.calibration`` metadata), so the replay runs with
   the recorded config. Channels: ``/imu/raw``, ``/mag/raw`` (50 Hz), ``/gps/fix``,
   ``/nav/state`` / ``/nav/none`` at the bridge's rate, ``/mavlink/out``, the Foxglove
   channels the recorder derives and, as in the demo, ``/sim/truth`` at 20 Hz
   (``--no-truth``: none, like a vehicle log). Not written: ``/health`` and ``/log``
   (the soak has no health monitor; replay skips both anyway).
2. **The replay** is the command a user runs, as a subprocess:
   ``companion replay LOG.mcap -o OUT.mcap --check`` (recorded profile and config;
   ``--check`` exits 2 unless every replayed state equals the recorded one byte for
   byte, so a wrong replay cannot pass). Timed: the wall time of the whole command
   (interpreter start-up and imports included) and its CPU time (``os.wait4``), median
   of ``--reps`` runs. ``x real time`` = log duration (MCAP statistics, first to last
   message) / replay wall time. The replay's own processing time is reported if its
   output prints one (today it does not: ``printed_processing_s`` is null).
   **Start-up** is measured separately as the same command on a 2 s log; ``x real time
   excluding start-up`` = (duration - 2 s) / (wall - start-up wall).
3. Informational: the same log replayed with ``--profile paper`` (config changed, so no
   ``--check``).

Target (issue 7): >= 300x real time. Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_X = 300.0
STARTUP_LOG_S = 2.0
SCENARIO = "car_drive"
TRUTH_RATE_HZ = 20.0  # the demo's /sim/truth rate (companion.daemon.TRUTH_PERIOD_NS)
ROOT = Path(__file__).resolve().parents[1]
# a line of replay output that states its own processing time, if it ever prints one
_PRINTED_TIME_RE = re.compile(
    r"\b(?:in|took|time|elapsed|processing|processed)\b[^0-9\n]{0,24}([0-9]+(?:\.[0-9]+)?)\s*(ms|s)\b")


def companion_exe() -> str:
    """The ``companion`` entry point of this interpreter's environment."""
    own = Path(sys.executable).with_name("companion")
    if own.is_file():
        return str(own)
    return shutil.which("companion") or str(own)


def demo_config(imu_rate_hz: float, gps_rate_hz: float, profile: str, log_dir: str):
    """The configuration ``companion demo`` would record for these options."""
    from companion import cli

    args = cli._build_parser().parse_args([
        "demo", "--imu-rate", f"{imu_rate_hz:g}", "--gps-rate", f"{gps_rate_hz:g}",
        "--profile", profile, "--scenario", SCENARIO, "--log-dir", log_dir])
    return cli._demo_config(args)


def log_duration_s(path: Path) -> float | None:
    """First to last message log time, from the MCAP summary statistics."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            st = make_reader(f).get_summary().statistics
        return (st.message_end_time - st.message_start_time) / 1e9
    except Exception:  # noqa: BLE001 - fall back to the simulated duration
        return None


def make_log(log_dir: Path, duration_s: float, imu_rate_hz: float = 100.0,
             gps_rate_hz: float = 10.0, profile: str = "robust", truth: bool = True,
             seed: int = 1, prefix: str = "replay-bench") -> dict:
    """Record ``duration_s`` of the simulated vehicle at accelerated time into ``log_dir``."""
    from benchmarks import soak

    cfg = demo_config(imu_rate_hz, gps_rate_hz, profile, str(log_dir))
    t0 = time.perf_counter()
    verdict = soak.run_soak(
        hours=duration_s / 3600.0, imu_rate_hz=imu_rate_hz, profile=profile, scenario=SCENARIO,
        seed=seed, report_s=duration_s, warmup_s=duration_s, gps_rate_hz=gps_rate_hz,
        out=io.StringIO(), log_dir=str(log_dir), cfg=cfg, keep_logs=True,
        rec_max_duration_s=cfg.log.max_duration_s, rec_prefix=prefix,
        truth_rate_hz=TRUTH_RATE_HZ if truth else 0.0)
    wall = time.perf_counter() - t0
    files = [Path(p) for p in verdict["log_files"]]
    dur = log_duration_s(files[0]) if len(files) == 1 else None
    dur = dur if dur else verdict["sim_hours"] * 3600.0
    return {"paths": [str(p) for p in files], "duration_s": round(dur, 3),
            "imu_rate_hz": imu_rate_hz, "gps_rate_hz": gps_rate_hz, "profile": profile,
            "scenario": SCENARIO, "truth": truth, "records": verdict["log_counts"],
            "bytes": sum(p.stat().st_size for p in files),
            "complete": verdict["checks"]["recorder_complete"]["ok"],
            "gen_wall_s": round(wall, 2), "gen_x_real_time": round(dur / wall, 1) if wall else None}


def _printed_processing_s(text: str) -> float | None:
    for ln in text.splitlines():
        if ln.startswith("replayed "):  # "replayed IN -> OUT": paths, not a time
            continue
        m = _PRINTED_TIME_RE.search(ln)
        if m:
            v = float(m.group(1))
            return v / 1000.0 if m.group(2) == "ms" else v
    return None


def time_replay(logs: list[str], out: Path, profile: str | None = None, check: bool = True) -> dict:
    """One ``companion replay`` subprocess: wall, CPU, peak RSS, its verdict line."""
    cmd = [companion_exe(), "replay", *logs, "-o", str(out)]
    if profile:
        cmd += ["--profile", profile]
    if check:
        cmd.append("--check")
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=so, stderr=se, cwd=ROOT)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        so.seek(0)
        se.seek(0)
        stdout = so.read().decode(errors="replace")
        stderr = se.read().decode(errors="replace")
    verdict = next((ln for ln in stdout.splitlines() if ln.startswith("vs recorded")), "")
    shown = ["companion", "replay", *(Path(p).name for p in logs), "-o", out.name, *cmd[len(logs) + 4:]]
    return {"command": " ".join(shown), "profile": profile or "recorded", "rc": proc.returncode,
            "wall_s": round(wall, 3), "cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
            "max_rss_mib": round(ru.ru_maxrss / 1024.0, 1),
            "identical": "IDENTICAL" in verdict, "verdict": verdict,
            "printed_processing_s": _printed_processing_s(stdout),
            "stdout_tail": stdout.strip().splitlines()[-5:],
            "stderr_tail": stderr.strip()[-500:] if proc.returncode else ""}


def run(minutes: float = 10.0, imu_rate_hz: float = 100.0, gps_rate_hz: float = 10.0,
        profile: str = "robust", reps: int = 2, paper: bool = True, truth: bool = True,
        keep_dir: str | None = None) -> dict:
    """Generate the log, time the replays; the result dict (JSON-able)."""
    work = Path(keep_dir) if keep_dir else Path(tempfile.mkdtemp(prefix="replay-speed-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        log = make_log(work / "log", minutes * 60.0, imu_rate_hz, gps_rate_hz, profile, truth)
        small = make_log(work / "startup", STARTUP_LOG_S, imu_rate_hz, gps_rate_hz, profile,
                         truth, prefix="replay-startup")
        startup = time_replay(small["paths"], work / "startup-replayed.mcap")
        runs = [time_replay(log["paths"], work / "replayed.mcap") for _ in range(max(1, reps))]
        wall = statistics.median(r["wall_s"] for r in runs)
        dur = log["duration_s"]
        ok = all(r["rc"] == 0 and r["identical"] for r in runs)
        net = wall - startup["wall_s"]
        res = {
            "benchmark": "replay_speed", "target_x_real_time": TARGET_X,
            "log": log, "startup_log": small, "startup": startup, "runs": runs,
            "replay_wall_s": round(wall, 3),
            "replay_cpu_s": round(statistics.median(r["cpu_s"] for r in runs), 3),
            "x_real_time": round(dur / wall, 1) if ok and wall > 0 else None,
            "x_real_time_excl_startup": (round((dur - small["duration_s"]) / net, 1)
                                         if ok and net > 0 else None),
            "identical": ok,
            "printed_processing_s": runs[0]["printed_processing_s"],
        }
        if paper and profile != "paper":
            p = time_replay(log["paths"], work / "replayed-paper.mcap", profile="paper", check=False)
            res["paper"] = p
            res["paper_x_real_time"] = round(dur / p["wall_s"], 1) if p["rc"] == 0 else None
        return res
    finally:
        if not keep_dir:
            shutil.rmtree(work, ignore_errors=True)


def print_table(res: dict, out=sys.stdout) -> None:
    lg = res["log"]
    print(f"log: {lg['duration_s']:g} s at {lg['imu_rate_hz']:g} Hz IMU / {lg['gps_rate_hz']:g} Hz GPS, "
          f"{lg['profile']}, {sum(lg['records'].values())} records, {lg['bytes'] / 2**20:.1f} MiB; "
          f"generated in {lg['gen_wall_s']:g} s ({lg['gen_x_real_time']}x real time)", file=out)
    print(f"{'command':<58} {'rc':>3} {'wall s':>8} {'cpu s':>8} {'x real':>8}  verdict", file=out)
    st = res["startup"]
    rows = [(st, res["startup_log"]["duration_s"])] + [(r, lg["duration_s"]) for r in res["runs"]]
    if "paper" in res:
        rows.append((res["paper"], lg["duration_s"]))
    for r, dur in rows:
        x = dur / r["wall_s"] if r["wall_s"] else float("nan")
        print(f"{r['command'][:58]:<58} {r['rc']:>3} {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f} {x:>8.1f}  "
              f"{r['verdict']}", file=out)
    pp = res["printed_processing_s"]
    print(f"x real time: {res['x_real_time']} (target >= {res['target_x_real_time']:g}); excluding start-up "
          f"({st['wall_s']:.2f} s): {res['x_real_time_excl_startup']}; processing time printed by replay: "
          f"{'none' if pp is None else f'{pp:g} s'}", file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.replay_speed",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="log duration (default 10)")
    ap.add_argument("--imu-rate", type=float, default=100.0)
    ap.add_argument("--gps-rate", type=float, default=10.0)
    ap.add_argument("--profile", choices=("paper", "robust"), default="robust",
                    help="fusion profile recorded in the log (default robust, the daemon's)")
    ap.add_argument("--reps", type=int, default=2, help="timed replays, median (default 2)")
    ap.add_argument("--no-paper", action="store_true", help="skip the --profile paper replay")
    ap.add_argument("--no-truth", action="store_true", help="no /sim/truth channel (a vehicle log)")
    ap.add_argument("--keep", metavar="DIR", default=None, help="keep the logs here (for profiling)")
    ap.add_argument("--json", default=None, help="also write the result here")
    a = ap.parse_args(argv)
    res = run(a.minutes, a.imu_rate, a.gps_rate, a.profile, a.reps, not a.no_paper, not a.no_truth,
              a.keep)
    print_table(res)
    print(json.dumps(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0 if res["identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
