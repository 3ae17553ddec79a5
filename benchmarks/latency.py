"""Latency from the estimate's sample instant to the MAVLink message leaving the socket.

    python -m benchmarks.latency [--duration S] [--imu-rate HZ ...] [--profile paper|robust]
                                 [--fault KIND@T+D ...]

Runs ``companion demo`` as a subprocess (simulated vehicle, real time) sending to a
pymavlink ``udpin`` listener in this process, with the MCAP recorder on. The listener
thread timestamps every datagram with ``time.monotonic_ns()`` right after ``recv`` (the
bytes are parsed by pymavlink afterwards); CLOCK_MONOTONIC is shared by all processes
on Linux, so this is directly comparable with the daemon's stamps.

Matching (from the recorded MCAP, see ``companion.daemon`` / ``companion.recorder``):

* a received ATTITUDE is matched to the ``/mavlink/out`` record with the same
  ``time_boot_ms``, a GPS_INPUT to the one with the same ``(time_week, time_week_ms)``;
  that record's ``log_time`` is the bridge tick time ``now`` (taken just before the tick);
* the estimate sent in that tick is the ``/nav/state`` record written inside the tick:
  the first one with ``log_time >= `` the tick time. Its ``publish_time`` is the
  estimate's ``t_mono_ns`` (paper profile: the newest IMU sample or GPS fix fused; robust:
  the newest IMU sample, the output predictor's time) and its ``log_time`` when
  ``estimate()`` was computed. (ATTITUDE roll is checked against the record's
  ``roll_rad``; mismatches are counted and dropped.)

Reported per message, p50 / p99 / max in ms:

* ``e2e``: receipt - estimate ``t_mono_ns``. The sample instant is the IMU sample's
  chip-clock time (the driver's stamp, checked against the chip's real latch instants in
  ``tests/test_drivers_mpu9150.py``), so this INCLUDES the FIFO read schedule (aligned: a
  margin of <= 0.3 ms after each integration group's last sample), the I2C transactions
  (simulated: no bus time is modelled), the hand-over to the fusion loop, the navigator
  step and the message build and send. Estimate messages due between reads wait for the
  next read (``companion.daemon.HOLD_FOR_IMU_MAX_NS``);
* ``sample_to_tick``: tick time - ``t_mono_ns`` (the part before the bridge runs);
* ``compute_to_wire``: receipt - the time the estimate was computed (building, packing,
  ``sendto`` and the listener's wake-up: the daemon's own output path).

* ``arrival_gap``: the interval between consecutive receipts of the message (its rate
  and jitter as the autopilot sees it; ``late`` counts the gaps over ``LATE_GAP_MS``,
  ArduPilot's GPS health limit, FIELD-NOTES). The real-process tests only check that the
  cadence never stalls (``tests/conftest.assert_steady_cadence``); the jitter is this row.

Targets (issue 7): p99 e2e <= 2 ms ATTITUDE, <= 5 ms GPS_INPUT.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TARGET_P99_MS = {"ATTITUDE": 2.0, "GPS_INPUT": 5.0}
LATE_GAP_MS = 215.0  # ArduPilot calls the GPS unhealthy when updates average more apart
PARTS = ("e2e", "sample_to_tick", "compute_to_wire", "arrival_gap")


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Listener:
    """pymavlink udpin listener; a thread stamps each datagram at receipt."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.sock = self.conn.port
        self.sock.setblocking(True)
        self.sock.settimeout(0.2)
        self.datagrams: list[tuple[int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="listener", daemon=True)
        self._t.start()

    def _run(self) -> None:
        recv, mono, out = self.sock.recv, time.monotonic_ns, self.datagrams
        while not self._stop.is_set():
            try:
                data = recv(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            out.append((mono(), data))

    def close(self) -> list[tuple[int, object]]:
        """Stop; returns (receipt ns, pymavlink message) for every parsed message."""
        self._stop.set()
        self._t.join(1.0)
        msgs = []
        mav = self.conn.mav
        for t, data in self.datagrams:
            try:
                parsed = mav.parse_buffer(data) or []
            except Exception:  # a bad frame is not a latency sample
                continue
            msgs.extend((t, m) for m in parsed)
        self.conn.close()
        return msgs


def read_log(path: Path) -> tuple[dict, dict, list, list]:
    """(ATTITUDE by time_boot_ms, GPS_INPUT by (week, week_ms)) -> tick ns, and the
    /nav/state records as sorted (log_time, publish_time, roll_rad)."""
    from companion.logtools import clock_offset_ns, iter_messages_robust

    off = clock_offset_ns(path)  # log times are UTC: back to the monotonic clock
    att: dict[int, int] = {}
    gin: dict[tuple[int, int], int] = {}
    nav: list[tuple[int, int, float]] = []
    for ch, msg in iter_messages_robust(path):
        if ch.topic == "/mavlink/out":
            d = json.loads(msg.data)
            f = d.get("fields", {})
            if d.get("name") == "ATTITUDE":
                att.setdefault(int(f["time_boot_ms"]), msg.log_time - off)
            elif d.get("name") == "GPS_INPUT":
                gin.setdefault((int(f["time_week"]), int(f["time_week_ms"])), msg.log_time - off)
        elif ch.topic == "/nav/state":
            d = json.loads(msg.data)
            roll = d.get("roll_rad")
            nav.append((msg.log_time - off, msg.publish_time - off,
                        float(roll) if roll is not None else math.nan))
    nav.sort()
    return att, gin, nav, [n[0] for n in nav]


def pct(values: list[float], p: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    k = (len(v) - 1) * p / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return v[lo] + (v[hi] - v[lo]) * (k - lo)


def _stats(values_ns: list[int]) -> dict:
    ms = [v / 1e6 for v in values_ns]
    return {"n": len(ms), "p50_ms": pct(ms, 50), "p99_ms": pct(ms, 99), "max_ms": max(ms) if ms else None,
            "min_ms": min(ms) if ms else None}


def run_one(duration_s: float = 20.0, imu_rate_hz: float = 1000.0, gps_rate_hz: float = 10.0,
            profile: str = "robust", skip_s: float = 5.0, faults: tuple[str, ...] = ()) -> dict:
    """One demo run; latencies of messages received after ``skip_s`` s of the run.
    ``faults``: ``companion demo --fault`` specs (``disk_stall@8+3``: the cadence while the
    log's writes block)."""
    port = _free_udp_port()
    lst = Listener(port)
    tmp = tempfile.TemporaryDirectory(prefix="bench-lat-")
    argv = ["demo", "--duration", f"{duration_s:g}", "--imu-rate", f"{imu_rate_hz:g}",
            "--gps-rate", f"{gps_rate_hz:g}", "--profile", profile,
            "--endpoint", f"udpout:127.0.0.1:{port}", "--log-dir", tmp.name]
    for f in faults:
        argv += ["--fault", f]
    t0 = time.monotonic_ns()
    proc = subprocess.run([sys.executable, "-m", "companion.cli", *argv], capture_output=True, text=True,
                          cwd=str(Path(__file__).resolve().parents[1]))
    msgs = lst.close()
    logs = sorted(Path(tmp.name).glob("*.mcap"))
    res: dict = {"benchmark": "latency", "profile": profile, "imu_rate_hz": imu_rate_hz,
                 "gps_rate_hz": gps_rate_hz, "duration_s": duration_s, "rc": proc.returncode,
                 "faults": list(faults),
                 "command": " ".join("DIR" if a == tmp.name else a for a in ["companion", *argv]),
                 "received": {}, "messages": {}}
    if proc.returncode != 0 or not logs:
        res["stderr_tail"] = proc.stderr.splitlines()[-20:]
        tmp.cleanup()
        return res
    att, gin, nav, nav_t = read_log(logs[-1])
    t_skip = t0 + int(skip_s * 1e9)
    per: dict[str, dict[str, list[int]]] = {n: {k: [] for k in PARTS} for n in ("ATTITUDE", "GPS_INPUT")}
    unmatched = {"ATTITUDE": 0, "GPS_INPUT": 0}
    mismatched = 0
    last_rx: dict[str, int] = {}
    for t_rx, m in msgs:
        name = m.get_type()
        res["received"][name] = res["received"].get(name, 0) + 1
        if name not in per or t_rx < t_skip:
            continue
        if name in last_rx:
            per[name]["arrival_gap"].append(t_rx - last_rx[name])
        last_rx[name] = t_rx
        tick = att.get(m.time_boot_ms) if name == "ATTITUDE" else gin.get((m.time_week, m.time_week_ms))
        if tick is None:
            unmatched[name] += 1
            continue
        i = bisect.bisect_left(nav_t, tick)
        if i >= len(nav) or nav[i][0] - tick > 50_000_000:
            unmatched[name] += 1
            continue
        log_t, est_t, roll = nav[i]
        if name == "ATTITUDE" and math.isfinite(roll) and abs(math.remainder(m.roll - roll, 2 * math.pi)) > 1e-4:
            mismatched += 1
            continue
        per[name]["e2e"].append(t_rx - est_t)
        per[name]["sample_to_tick"].append(tick - est_t)
        per[name]["compute_to_wire"].append(t_rx - log_t)
    for name, parts in per.items():
        res["messages"][name] = {k: _stats(v) for k, v in parts.items()}
        res["messages"][name]["unmatched"] = unmatched[name]
        res["messages"][name]["target_p99_ms"] = TARGET_P99_MS[name]
        res["messages"][name]["arrival_gap"]["late"] = sum(g > LATE_GAP_MS * 1e6 for g in parts["arrival_gap"])
    res["attitude_roll_mismatches"] = mismatched
    tmp.cleanup()
    return res


def run(duration_s: float = 20.0, rates: tuple[float, ...] = (100.0, 1000.0), gps_rate_hz: float = 10.0,
        profile: str = "robust", skip_s: float = 5.0, faults: tuple[str, ...] = ()) -> dict:
    return {"benchmark": "latency", "targets_p99_ms": TARGET_P99_MS,
            "runs": [run_one(duration_s, r, gps_rate_hz, profile, skip_s, faults) for r in rates]}


def _fmt(v) -> str:
    return f"{v:8.3f}" if isinstance(v, (int, float)) else f"{'-':>8}"


def print_table(res: dict, out=sys.stdout) -> None:
    print(f"{'profile':<7} {'imu Hz':>6} {'message':<10} {'part':<16} {'n':>5} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}",
          file=out)
    for r in res["runs"]:
        for name, parts in r["messages"].items():
            for part in PARTS:
                s = parts[part]
                late = f"  late (> {LATE_GAP_MS:g} ms): {s['late']}" if "late" in s else ""
                print(f"{r['profile']:<7} {r['imu_rate_hz']:>6g} {name:<10} {part:<16} {s['n']:>5} "
                      f"{_fmt(s['p50_ms'])} {_fmt(s['p99_ms'])} {_fmt(s['max_ms'])}{late}", file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--imu-rate", type=float, action="append", help="Hz, repeatable (default 100 and 1000)")
    ap.add_argument("--gps-rate", type=float, default=10.0)
    ap.add_argument("--profile", choices=("paper", "robust"), default="robust",
                    help="fusion profile (default robust, the daemon's)")
    ap.add_argument("--skip", type=float, default=5.0, help="ignore messages of the first S s (calibration)")
    ap.add_argument("--fault", action="append", default=[], metavar="KIND@T+D",
                    help="a companion demo fault, repeatable (e.g. disk_stall@8+3)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = run(args.duration, tuple(args.imu_rate or (100.0, 1000.0)), args.gps_rate, args.profile, args.skip,
              tuple(args.fault))
    print_table(res)
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
