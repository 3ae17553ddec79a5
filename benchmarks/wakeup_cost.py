"""CPU time one blocking wait costs a thread on this machine (issue 16: wake-ups).

    python -m benchmarks.wakeup_cost [--n 500] [--wait-ms 4]

Each kind of timed wait the daemon's threads make (``time.sleep``, ``select``, a lock
acquire with a timeout, ``threading.Event.wait``) is called ``--n`` times in a loop that
does nothing else, and the thread's CPU time (``time.thread_time``) per call is printed
beside its wall time, with a plain system call (``os.getppid``) for scale. On a VM whose
guest halt-polls (this project's CI machine) a woken thread pays tens of microseconds of
its own CPU per wait; on bare metal a few. docs/benchmarks.md "Wake-ups".
"""

from __future__ import annotations

import argparse
import json
import os
import select
import threading
import time


def measure(fn, n: int) -> tuple[float, float]:
    """(CPU us per call, wall ms per call)."""
    t0, w0 = time.thread_time(), time.monotonic()
    for _ in range(n):
        fn()
    return (time.thread_time() - t0) / n * 1e6, (time.monotonic() - w0) / n * 1e3


def run(n: int = 500, wait_s: float = 0.004) -> dict:
    ev = threading.Event()
    lock = threading.Lock()
    lock.acquire()
    r, w = os.pipe()
    try:
        cases = {
            f"time.sleep({wait_s:g})": (lambda: time.sleep(wait_s), n),
            f"select.select([pipe], [], [], {wait_s:g})": (lambda: select.select([r], [], [], wait_s), n),
            f"Lock.acquire(timeout={wait_s:g})": (lambda: lock.acquire(timeout=wait_s), n),
            f"Event.wait({wait_s:g})": (lambda: ev.wait(wait_s), n),
            "time.sleep(0)": (lambda: time.sleep(0), 10 * n),
            "os.getppid() (a system call)": (os.getppid, 100 * n),
        }
        out = {}
        for name, (fn, k) in cases.items():
            cpu_us, wall_ms = measure(fn, k)
            out[name] = {"cpu_us_per_call": round(cpu_us, 2), "wall_ms_per_call": round(wall_ms, 3), "calls": k}
        return out
    finally:
        os.close(r)
        os.close(w)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--wait-ms", type=float, default=4.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = run(args.n, args.wait_ms / 1000.0)
    for name, r in res.items():
        print(f"{name:<40} CPU {r['cpu_us_per_call']:8.2f} us/call   wall {r['wall_ms_per_call']:7.3f} ms/call")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
