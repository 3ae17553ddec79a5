"""CPU load, drops and memory of the whole daemon (``companion demo``) in real time.

    python -m benchmarks.daemon_load [--duration S] [--imu-rate HZ ...] [--profile paper|robust]

Each run starts ``companion demo`` as a subprocess on the simulated vehicle, through a
thin wrapper (``python -m benchmarks.daemon_load --child demo ...``: it only calls
``companion.cli.main`` with the demo arguments, after hooking thread exit and two
simulator entry points to read per-thread CPU time). The MAVLink endpoint is a local UDP
port that this process drains. Measured:

* ``cpu_pct_total``: (utime + stime) / wall of the whole child life, from ``os.wait4``
  (its own rusage), start-up and imports included;
* ``cpu_pct_steady``: /proc/PID/stat utime + stime delta between the status line at
  t >= ``--settle`` s (default 5: after the 3 s rest calibration and the first fix) and
  the last status line, over the wall time between them: the steady-state load;
* per thread (``threads``, CPU seconds from ``time.thread_time()`` at each thread's end):
  ``MainThread`` (fusion loop: navigator, MAVLink bridge, MCAP recorder, plus the demo's
  truth scoring), ``imu`` (the MPU-9150 driver *and* the simulated chip's register
  model, which runs inside the driver's I2C calls), ``gps`` (NMEA serial driver),
  ``sim-gps`` (the simulated receiver writing NMEA into the pty). ``sim_i2c_s`` is the
  CPU time spent inside ``SimI2CBus`` calls and ``sim_truth_s`` inside
  ``SimVehicle.truth_at`` and the demo's truth record and score
  (``companion.session.truth_record``, ``TruthScore.add``); ``daemon_only_cpu_pct`` = total CPU minus ``sim-gps``,
  ``sim_i2c_s`` and ``sim_truth_s`` (an estimate of what the daemon would use on the
  vehicle, where the chip and receiver are hardware; the kernel's I2C ioctl cost is then
  not counted);
* ``dropped`` (queue-full drops, the demo summary's ``dropped N``; must be 0),
  ``imu_received`` vs ``imu_expected`` (= rate x the run time the summary prints);
* ``steady_threads_cpu_pct``: the same steady window per thread (/proc/PID/task/TID/stat;
  the wrapper prints each thread's native id when it starts), and
  ``steady_daemon_only_cpu_pct``: steady total minus ``sim-gps`` minus each thread's
  share times the fraction of its whole-run CPU spent in simulator code (``sim_i2c_s``,
  ``sim_truth_s``, per thread);
* ``peak_rss_mib``: the child's own peak resident set, ``VmHWM`` of /proc/self/status
  read by the wrapper at the end (the whole process: the daemon *and* the simulated
  vehicle, its modules, the register model and the receiver thread, and the wrapper's
  hooks). Not ``ru_maxrss``: Linux carries the parent's peak RSS over ``exec`` into the
  child's ``ru_maxrss`` (``wait4`` and ``RUSAGE_SELF`` alike), so a child started by a
  large parent (``benchmarks.run_all`` after the other benchmarks) reported the parent's
  peak, 126.8 MiB at both rates; ``ru_maxrss_mib`` is kept beside it for comparison.

Targets (issue 7): at 1 kHz IMU + 10 Hz GPS, daemon <= 10 % of one core, zero drops;
(issue 16) peak RSS <= 50 MiB.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

CHILD_TAG = "BENCH_CHILD "
THREAD_TAG = "BENCH_THREAD "
TARGET_CPU_PCT_1KHZ = 10.0
TARGET_PEAK_RSS_MIB = 50.0  # issue 16 item 6
_STATUS_RE = re.compile(r"^t=\s*([0-9.]+)s ")
_SAMPLES_RE = re.compile(r"^samples: imu (\d+)")  # the rest of the line by field (format may grow)
_FIELD_RE = {k: re.compile(rf"\b{k} (\d+)") for k in ("mag", "gps fixes", "dropped")}
_RAN_RE = re.compile(r"^ran ([0-9.]+) s; navigator phase at end: (\S+)")
_SENT_RE = re.compile(r"(\w+) (\d+) \(([0-9.]+) Hz\)")
_CLK_TCK = os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------------------- child side
def _child(argv: list[str]) -> int:
    """Run ``companion.cli.main(argv)`` with per-thread CPU accounting; print one JSON
    line tagged ``BENCH_CHILD`` at the end."""
    import resource

    lock = threading.Lock()
    thread_cpu: dict[str, float] = {}
    acc: dict[str, float] = {"sim_i2c_s": 0.0, "sim_truth_s": 0.0}
    orig_run = threading.Thread.run

    def run(self):  # noqa: ANN001
        sys.stdout.write(f"{THREAD_TAG}{self.native_id} {self.name}\n")  # one write: no interleaving
        sys.stdout.flush()
        try:
            orig_run(self)
        finally:
            with lock:
                thread_cpu[self.name] = thread_cpu.get(self.name, 0.0) + time.thread_time()

    threading.Thread.run = run  # type: ignore[method-assign]

    local = threading.local()
    by_thread: dict[str, dict[str, float]] = {}  # key -> thread name -> CPU s

    def timed(fn, key):  # noqa: ANN001
        def wrapper(*a, **k):
            depth = getattr(local, "depth", 0)
            if depth:
                return fn(*a, **k)
            local.depth = 1
            t0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                dt = time.thread_time() - t0
                acc[key] += dt  # GIL: += of a float is not torn
                by = by_thread.setdefault(key, {})
                name = threading.current_thread().name
                by[name] = by.get(name, 0.0) + dt
                local.depth = 0

        return wrapper

    from drivers.sim import mpu9150_model, vehicle

    for name in ("read_byte_data", "write_byte_data", "read_i2c_block_data",
                 "write_i2c_block_data", "i2c_rdwr"):
        setattr(mpu9150_model.SimI2CBus, name, timed(getattr(mpu9150_model.SimI2CBus, name), "sim_i2c_s"))
    vehicle.SimVehicle.truth_at = timed(vehicle.SimVehicle.truth_at, "sim_truth_s")
    # the demo's truth record and score (geodetic truth by pymap3d): simulator work too
    from companion import session
    session.truth_record = timed(session.truth_record, "sim_truth_s")
    session.TruthScore.add = timed(session.TruthScore.add, "sim_truth_s")

    from companion.cli import main

    rc = main(argv)
    sys.stdout.flush()
    with lock:
        thread_cpu["MainThread"] = time.thread_time()
        for t in threading.enumerate():  # threads still alive (daemon threads)
            if t is threading.main_thread() or t.name in thread_cpu or t.native_id is None:
                continue
            try:
                fields = Path(f"/proc/self/task/{t.native_id}/stat").read_text().rsplit(")", 1)[1].split()
                thread_cpu[t.name + " (alive)"] = (int(fields[11]) + int(fields[12])) / _CLK_TCK
            except (OSError, IndexError, ValueError):
                pass
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(CHILD_TAG + json.dumps({
        "rc": rc, "threads": thread_cpu, **acc, "sim_by_thread": by_thread,
        "ru_utime_s": ru.ru_utime, "ru_stime_s": ru.ru_stime, "ru_maxrss_kib": ru.ru_maxrss,
        "vm_hwm_kib": _vm_hwm_kib(),
    }), flush=True)
    return rc


def _vm_hwm_kib() -> int | None:
    """This process's peak resident set since its ``exec`` (``VmHWM``), KiB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


# ----------------------------------------------------------------------------- parent side
def _proc_cpu_s(pid: int, tid: int | None = None) -> float | None:
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    try:
        fields = Path(path).read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


class _UdpSink:
    """A local UDP port the daemon sends to; drained so nothing backs up."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.packets = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recv(65536)
                self.packets += 1
            except socket.timeout:
                pass
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        self._t.join(1.0)
        self.sock.close()


def demo_command(duration_s: float, imu_rate_hz: float, gps_rate_hz: float, profile: str,
                 log_dir: str, endpoint: str, no_log: bool = False) -> list[str]:
    """The ``companion demo`` arguments (without the interpreter / wrapper)."""
    argv = ["demo", "--duration", f"{duration_s:g}", "--imu-rate", f"{imu_rate_hz:g}",
            "--gps-rate", f"{gps_rate_hz:g}", "--profile", profile, "--endpoint", endpoint,
            "--log-dir", log_dir]
    if no_log:
        argv.append("--no-log")
    return argv


def run_one(duration_s: float = 30.0, imu_rate_hz: float = 1000.0, gps_rate_hz: float = 10.0,
            profile: str = "robust", settle_s: float = 5.0, log_dir: str | None = None,
            no_log: bool = False) -> dict:
    """One daemon run; returns a JSON-able dict (see the module docstring)."""
    sink = _UdpSink()
    tmp = None
    if log_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-load-")
        log_dir = tmp.name
    argv = demo_command(duration_s, imu_rate_hz, gps_rate_hz, profile, log_dir,
                        f"udpout:127.0.0.1:{sink.port}", no_log)
    cmd = [sys.executable, "-m", "benchmarks.daemon_load", "--child", *argv]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t_start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=str(Path(__file__).resolve().parents[1]))
    marks: list[tuple[float, float, float, dict]] = []  # (status t, wall, cpu s, {thread: cpu s})
    tids: dict[str, int] = {"MainThread": proc.pid}
    lines: list[str] = []
    err_lines: list[str] = []

    def read_err() -> None:
        assert proc.stderr is not None
        for ln in proc.stderr:
            err_lines.append(ln.rstrip("\n"))

    te = threading.Thread(target=read_err, daemon=True)
    te.start()
    assert proc.stdout is not None
    for ln in proc.stdout:
        ln = ln.rstrip("\n")
        lines.append(ln)
        if ln.startswith(THREAD_TAG):
            tid, _, name = ln[len(THREAD_TAG):].partition(" ")
            if tid.isdigit():
                tids[name] = int(tid)
            continue
        m = _STATUS_RE.match(ln)
        if m:
            cpu = _proc_cpu_s(proc.pid)
            per = {n: _proc_cpu_s(proc.pid, t) for n, t in tids.items()}
            if cpu is not None:
                marks.append((float(m.group(1)), time.monotonic(), cpu, per))
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t_start
    te.join(2.0)
    sink.close()

    child = {}
    summary: dict = {}
    for ln in lines:
        if ln.startswith(CHILD_TAG):
            child = json.loads(ln[len(CHILD_TAG):])
        elif (m := _SAMPLES_RE.search(ln)):
            summary["imu"] = int(m.group(1))
            for key, rx in _FIELD_RE.items():
                if (f := rx.search(ln)):
                    summary[{"gps fixes": "gps"}.get(key, key)] = int(f.group(1))
        elif (m := _RAN_RE.match(ln)):
            summary.update(ran_s=float(m.group(1)), phase=m.group(2))
        elif ln.startswith("MAVLink sent:"):
            summary["sent_hz"] = {k: float(hz) for k, _, hz in _SENT_RE.findall(ln)}
    cpu_total = ru.ru_utime + ru.ru_stime
    steady = None
    steady_threads: dict[str, float] = {}
    window = None
    if len(marks) >= 2:
        first = next((mk for mk in marks if mk[0] >= settle_s), marks[0])
        if first is marks[-1]:
            first = marks[0]
        # the latest snapshot that still saw every thread of the first one (at the very
        # end the driver threads may already be gone, which would drop them from the rows)
        alive = [mk for mk in marks if mk is not first and mk[1] > first[1]
                 and all(mk[3].get(n) is not None for n, c in first[3].items() if c is not None)]
        last = alive[-1] if alive else marks[-1]
        window = last[1] - first[1]
        if window > 0:
            steady = 100.0 * (last[2] - first[2]) / window
            for n, c1 in last[3].items():
                c0 = first[3].get(n)
                if c1 is not None and c0 is not None:
                    steady_threads[n] = 100.0 * (c1 - c0) / window
    threads = child.get("threads", {})
    sim_s = float(threads.get("sim-gps", 0.0)) + child.get("sim_i2c_s", 0.0) + child.get("sim_truth_s", 0.0)
    ran_s = summary.get("ran_s")
    expected = None if ran_s is None else int(round(imu_rate_hz * ran_s))
    res = {
        "benchmark": "daemon_load",
        "profile": profile,
        "imu_rate_hz": imu_rate_hz,
        "gps_rate_hz": gps_rate_hz,
        "duration_s": duration_s,
        "rc": proc.returncode,
        "wall_s": wall,
        "ran_s": ran_s,
        "phase": summary.get("phase"),
        "cpu_s": cpu_total,
        "cpu_pct_total": 100.0 * cpu_total / wall if wall > 0 else None,
        "cpu_pct_steady": steady,
        "steady_window_s": window,
        "steady_threads_cpu_pct": steady_threads,
        "steady_daemon_only_cpu_pct": _daemon_only_steady(steady, steady_threads, threads, child),
        "threads_cpu_s": threads,
        "sim_i2c_s": child.get("sim_i2c_s"),
        "sim_truth_s": child.get("sim_truth_s"),
        "sim_cpu_s": sim_s,
        "daemon_only_cpu_pct": 100.0 * (cpu_total - sim_s) / wall if wall > 0 else None,
        "dropped": summary.get("dropped"),
        "imu_received": summary.get("imu"),
        "imu_expected": expected,
        "imu_ratio": (summary["imu"] / expected) if expected and "imu" in summary else None,
        "gps_fixes": summary.get("gps"),
        "sent_hz": summary.get("sent_hz", {}),
        "udp_packets_received": sink.packets,
        "peak_rss_mib": (child["vm_hwm_kib"] / 1024.0 if child.get("vm_hwm_kib") is not None
                         else None),
        "ru_maxrss_mib": ru.ru_maxrss / 1024.0,  # includes the parent's peak (module doc)
        "command": " ".join(["companion", *argv]),
    }
    if proc.returncode != 0 or not child:
        res["stderr_tail"] = err_lines[-20:]
    if tmp is not None:
        tmp.cleanup()
    return res


def _daemon_only_steady(steady, steady_threads: dict, threads: dict, child: dict) -> float | None:
    """Steady CPU % minus the simulator: the sim-gps thread's steady share, and each other
    thread's steady share times the fraction of its whole-run CPU spent in simulator code
    (``SimI2CBus``, the register model, in the imu thread; the vehicle truth, its record
    and score, mostly in the main thread)."""
    if steady is None:
        return None
    sim = steady_threads.get("sim-gps", 0.0)
    by = child.get("sim_by_thread") or {}
    for name, share in steady_threads.items():
        total = float(threads.get(name, 0.0))
        if name == "sim-gps" or total <= 0:
            continue
        in_sim = sum(float(per.get(name, 0.0)) for per in by.values())
        sim += share * min(1.0, in_sim / total)
    return steady - sim


def run(duration_s: float = 30.0, rates: tuple[float, ...] = (100.0, 1000.0), gps_rate_hz: float = 10.0,
        profile: str = "robust", settle_s: float = 5.0) -> dict:
    runs = [run_one(duration_s, r, gps_rate_hz, profile, settle_s) for r in rates]
    return {"benchmark": "daemon_load", "runs": runs,
            "targets": {"cpu_pct_1khz_max": TARGET_CPU_PCT_1KHZ, "dropped": 0,
                        "peak_rss_mib_max": TARGET_PEAK_RSS_MIB}}


def print_table(res: dict, out=sys.stdout) -> None:
    print(f"{'profile':<7} {'imu Hz':>7} {'cpu% tot':>8} {'cpu% std':>8} {'dmn%std':>8} {'drop':>5} "
          f"{'imu rx/exp':>13} {'rss MiB':>8}  steady % per thread; whole-run sim CPU s", file=out)
    for r in res["runs"]:
        th = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["steady_threads_cpu_pct"].items()))
        print(f"{r['profile']:<7} {r['imu_rate_hz']:>7g} {_f(r['cpu_pct_total'])} {_f(r['cpu_pct_steady'])} "
              f"{_f(r['steady_daemon_only_cpu_pct'])} {r['dropped']!s:>5} "
              f"{str(r['imu_received']) + '/' + str(r['imu_expected']):>13} {_f(r['peak_rss_mib'])}  "
              f"{th}; sim_i2c {r['sim_i2c_s'] or 0:.2f}, sim_truth {r['sim_truth_s'] or 0:.2f}", file=out)


def _f(v) -> str:
    return f"{v:>8.2f}" if isinstance(v, (int, float)) else f"{'-':>8}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        return _child(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    ap.add_argument("--imu-rate", type=float, action="append", help="Hz, repeatable (default 100 and 1000)")
    ap.add_argument("--gps-rate", type=float, default=10.0)
    ap.add_argument("--profile", choices=("paper", "robust"), default="robust",
                    help="fusion profile (default robust, the daemon's)")
    ap.add_argument("--settle", type=float, default=5.0, help="steady-state window starts at this status time")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = run(args.duration, tuple(args.imu_rate or (100.0, 1000.0)), args.gps_rate, args.profile, args.settle)
    print_table(res)
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
