"""Start-up: from starting ``companion demo`` to its first HEARTBEAT and first 3D GPS_INPUT.

    python -m benchmarks.startup [--reps 3] [--imu-rate 100] [--repo DIR]

Each run starts ``python -m companion.cli demo`` (simulated vehicle, real time, log on,
MAVLink to a pymavlink ``udpin`` listener in this process, ``benchmarks.latency.Listener``)
and measures, on CLOCK_MONOTONIC from just before the process is spawned:

* ``heartbeat_s``: the first HEARTBEAT received (the process imported, built its wiring
  and opened its endpoint);
* ``first_fix_s``: the first GPS_INPUT with ``fix_type >= 3`` (after the 3 s rest
  calibration and the first fixes: what an autopilot waits for).

Bytecode caches: the first run uses an empty ``PYTHONPYCACHEPREFIX`` (every module
compiled from source, as on the first start after an install), the others the cache it
filled ("later starts"). The compiled navigation core needs nothing at start-up (no
JIT: it imports in under a millisecond, docs/compiled-core-choice.md). ``--repo`` runs
another checkout's code with this interpreter (e.g. a ``git worktree`` of an older
commit, to compare start-up with it in the same session).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.latency import Listener, _free_udp_port

REPO = Path(__file__).resolve().parents[1]
GPS_FIX_TYPE_3D = 3  # MAVLink GPS_FIX_TYPE_3D_FIX


def run_one(pycache: str, imu_rate_hz: float = 100.0, duration_s: float = 9.0,
            repo: Path = REPO) -> dict:
    port = _free_udp_port()
    lst = Listener(port)
    with tempfile.TemporaryDirectory(prefix="bench-start-") as logs:
        argv = [sys.executable, "-m", "companion.cli", "demo", "--duration", f"{duration_s:g}",
                "--imu-rate", f"{imu_rate_hz:g}", "--endpoint", f"udpout:127.0.0.1:{port}",
                "--log-dir", logs]
        env = dict(os.environ, PYTHONPYCACHEPREFIX=pycache)
        env.pop("PYTHONDONTWRITEBYTECODE", None)  # let the "later starts" use the cache
        t0 = time.monotonic_ns()
        proc = subprocess.run(argv, cwd=str(repo), env=env, capture_output=True, text=True)
    msgs = lst.close()
    hb = next((t for t, m in msgs if m.get_type() == "HEARTBEAT"), None)
    fix = next((t for t, m in msgs if m.get_type() == "GPS_INPUT" and m.fix_type >= GPS_FIX_TYPE_3D),
               None)
    return {"rc": proc.returncode,
            "heartbeat_s": None if hb is None else round((hb - t0) / 1e9, 3),
            "first_fix_s": None if fix is None else round((fix - t0) / 1e9, 3),
            "stderr_tail": proc.stderr.splitlines()[-5:] if proc.returncode else []}


def run(reps: int = 3, imu_rate_hz: float = 100.0, repo: Path = REPO) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-pycache-") as cache:
        runs = [run_one(cache, imu_rate_hz, repo=repo) for _ in range(max(2, reps))]
    later = [r for r in runs[1:] if r["first_fix_s"] is not None]

    def med(key: str, rs: list) -> float | None:
        vals = [r[key] for r in rs if r[key] is not None]
        return round(statistics.median(vals), 3) if vals else None

    return {"benchmark": "startup", "repo": str(repo), "imu_rate_hz": imu_rate_hz,
            "first_start": runs[0], "later_starts": runs[1:],
            "later_heartbeat_s": med("heartbeat_s", later), "later_first_fix_s": med("first_fix_s", later)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="runs (the first with an empty bytecode cache)")
    ap.add_argument("--imu-rate", type=float, default=100.0)
    ap.add_argument("--repo", type=Path, default=REPO, help="the checkout whose code runs")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = run(args.reps, args.imu_rate, args.repo)
    f = res["first_start"]
    print(f"first start (empty bytecode cache): heartbeat {f['heartbeat_s']} s, first 3D GPS_INPUT "
          f"{f['first_fix_s']} s")
    print(f"later starts (median of {len(res['later_starts'])}): heartbeat {res['later_heartbeat_s']} s, "
          f"first 3D GPS_INPUT {res['later_first_fix_s']} s")
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
