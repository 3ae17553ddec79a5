"""Per-stage CPU of the daemon (100 Hz and 1 kHz IMU) and of ``companion replay`` (issue 16).

    python -m benchmarks.profile [--duration 15] [--rates 100,1000] [--settle 5]
                                 [--gps-rate 10] [--replay-seconds 60] [--no-replay]
                                 [--no-baseline] [--core auto|compiled|reference]
                                 [--top 15] [--markdown] [--json OUT]

**What runs.** Each daemon run is ``companion demo --profile robust --imu-rate R
--gps-rate 10`` in this process: the demo's own wiring (``companion.cli._demo_config``,
``_make_sim``, ``companion.daemon.Daemon.run`` on the main thread; no fault script, no
signal handlers), the MAVLink endpoint a local UDP port this process drains, the MCAP log
in a temporary directory. The replay run makes a short log first (``--replay-seconds``,
``benchmarks.replay_speed.make_log``: the soak's wiring at accelerated time, the config
``companion demo --imu-rate 100 --gps-rate 10 --profile robust --scenario car_drive``
records, ``/sim/truth`` at 20 Hz), then profiles ``companion.replay.replay(LOG, OUT)``
(what ``companion replay LOG -o OUT`` runs) in this process.

**How it is profiled: one cProfile per thread, thread CPU time.** ``cProfile`` only sees
the thread that enabled it, so ``threading.Thread.run`` is wrapped (before the simulator
and the daemon start their threads) to enable a ``cProfile.Profile`` inside each thread,
and the main thread enables its own around ``Daemon.run``. The profilers'
timer is ``time.thread_time`` (CPU time of the calling thread), not the wall clock: with a
wall timer a thread's functions would be charged the time other threads held the GIL, and
(``builtins=False``) every blocking wait; CPU time charges only what the thread itself
ran. (A sampler inside the process cannot stand in: it runs only when it holds the GIL,
so it finds the other threads at their waits, not where they spent their CPU.)
``builtins=False``: C functions (numpy kernels, ``math``, ``json``, ``struct``, socket
sends, file writes) are charged to the Python function that called them, so every second
lands in a function of ours or of a library's Python code. The window is the steady
state: at ``--settle`` s (after the 3 s rest calibration and the first fixes) a
controller thread clears every profiler and reads each thread's CPU clock
(``time.pthread_getcpuclockid``), at ``duration - 0.5`` s it takes each profiler's stats
and the clocks again (a thread that ends inside the window hands its stats over as it
ends). A thread's CPU in the window that no profiled function accounts for (the self
time of loops that were already running when the window opened: ``Daemon.run``, the
drivers' and the writer's loops) is charged to the thread's own stage (below).

**Overhead, and the numbers in the table.** The profiler costs about 1.2 us per Python
call on this machine (two reads of the thread CPU clock, a system call each; ``calibrate``
measures it: an empty function called 100 000 times, about 0.6 us charged to the callee
and 0.65 us to the caller), more inside a large program, so raw cProfile numbers are
inflated 2-5x, most where code makes many small calls. Each run is therefore repeated
without profilers (``--no-baseline`` skips it) over the same window, measuring each
thread's CPU (same clocks) and the process's (``resource.getrusage``). The stage table
takes the profiler's cost out per call: each function's self time minus its calls times
the callee share minus the calls it made times the caller share, with the per-call cost
fitted, thread by thread, so that the thread's corrected total equals its CPU in the
unprofiled run (per IMU sample, scaled to the profiled window's samples; the calibrated
split between callee and caller kept). Without a baseline the calibrated cost is used.
The table's totals are then the real CPU; the split between stages is still cProfile's,
with a per-call model of its cost: a stage of many cheap calls is the least certain. Also
printed: the raw profiled total, the total with only the calibrated cost taken out, the
unprofiled total, and ``inflation`` = profiled / unprofiled CPU per IMU sample. For the
replay, % of one core is over the unprofiled replay's wall time.

**Compiled navigation core.** ``--core reference|compiled|auto`` sets ``fusion.core`` for
every run (the daemon's config; for replay the log's recorded config with that key, so
the replay is not checked for identity). ``reference`` is the Python navigator, the
"before" of issue 16's compiled core.

**Stages.** Each profiled function is mapped to a stage by ``RULES`` (``module:qualname``
patterns, first match wins); a function no rule names (numpy's Python code, ``threading``,
``mcap``, generated dataclass ``__init__``...) is charged to the stage of its callers, in
proportion to its self time under each caller (cProfile records it per caller edge), and
through unmapped callers by their callers' share of total time. A function without a
recorded caller, and a thread's unaccounted CPU, go to the thread's stage
(``THREAD_STAGES``: ``MainThread`` -> main-loop wake-ups, ``imu``/``gps`` -> driver,
``log-writer``/``live-view`` -> writer, ``sim-*`` -> simulator; replay: other). The rules:

* **driver read and decode**: ``drivers.mpu9150`` (``Mpu9150Driver.run``, ``poll``,
  ``_poll_fifo``, ``_emit_words``, ``decode_burst``, the AK8975 read), the GPS serial source
  and its decoders (``drivers.gps_serial``, ``gps_nmea``, ``gps_stream``, ``gps_ubx``,
  ``framing``), ``drivers.source`` (``run_source``), ``drivers.plausible``,
  ``companion.supervisor``; in replay: reading and decoding the log
  (``companion.replay.replay`` itself: its loop and ``json.loads``, ``_records``,
  ``imu_from_json``, ``gps_from_json``, ``mag_from_json``, ``companion.logtools``, the
  ``mcap`` reader through them);
* **queue**: ``companion.daemon.Daemon._emit`` (the drivers' hand-over; the loop's
  ``popleft`` is in its wake-up);
* **feed and integration**: ``NavSession.on_sample``, ``NavigatorFeed.feed``,
  ``feed_sample``, ``untrusted``, ``fusion.imu_integrator``, ``RobustNavigator.on_imu``,
  ``on_mag``, ``on_gps``, ``_push``, ``_track_gps_accel`` (the delayed-horizon buffers);
* **navigator predict**: ``RobustNavigator._process_imu``, ``ErrorStateEkf.predict``,
  ``flush_covariance``, ``integrate_nominal``, ``is_healthy``;
* **GPS, magnetometer and gravity updates**: ``fusion.gravity_control`` (``_aiding``: rest
  detection, ZUPT, gravity, NHC; ``_lowpass_accel``, ``_RestDetector``, ``_gravity_recovery``),
  ``_fuse_due``, ``_fuse_mag``, ``_fuse_gps``, ``ErrorStateEkf.update``, ``_inject``,
  ``fuse_*``, ``reset_*``;
* **the GPS yaw estimator**: ``fusion.yaw_gsf`` (``YawGsf.predict``, ``_predict_models``,
  ``fuse_velocity``, ...), ``RobustNavigator._gsf_heading``, ``_check_mag_against_gsf``,
  ``_check_yaw_against_gsf``, ``_yaw_from_gsf``, ``_gsf_restart``;
* **estimate**: ``RobustNavigator.estimate`` (``_predict_output``, ``_honest_std``...),
  ``NavSession.estimate``, ``pass_through``;
* **MAVLink encode and send**: ``mavlink_bridge`` (``MavlinkBridge.tick``, ``_build``, the
  field builders, ``MavlinkEndpoint.send`` / ``poll``), ``pymavlink``;
* **record encode**: the loop's hand-over to the writer (``NavSession.write_fed``,
  ``_record_computed``, ``SinkThread.write_*``, ``_put``) and the encoding, in whichever
  thread (``companion.recorder.encode_imu``, ``encode_mag``, ``encode_json``,
  ``to_jsonable``, ``_fields_of``, ``ChannelEncoder.write_*``, the Foxglove payloads;
  replay's ``_CheckedRecorder``, ``_reencode``);
* **the writer thread**: ``SinkThread._run``, ``McapRecorder._write`` (then ``mcap``'s
  ``add_message``, chunk compression, the file writes), ``RotatingRecorder``,
  ``McapRecorder.flush``/``close``; in replay the same MCAP writing, inline;
* **health and status**: ``companion.health``, ``NavSession._check_health``,
  ``_health_to_mavlink``, ``_status``, ``status_line``, ``health_record``,
  ``_drain_events``, ``report_event``, ``_watchdog``, ``companion.sdnotify``;
* **wake-ups of the main loop**: ``Daemon.run`` (its wait on the arrival event, the drain),
  ``NavSession.tick``, ``Scheduler.run_due``;
* **simulator**: ``drivers.sim`` (the MPU-9150/AK8975 register model inside the IMU
  thread's I2C calls, the NMEA receiver's thread, ``SimVehicle.truth_at``),
  ``companion.session.truth_record``, ``TruthScore.add``, ``NavSession._record_truth``:
  excluded from "daemon without simulator";
* **other**: anything else (start-up work inside the window, logging, the benchmark's own
  status callback).

Output: per run, stage -> CPU seconds in the window, % of one core (CPU / window wall),
us per IMU sample (CPU / IMU samples received in the window), share of the run's profiled
CPU; the total and the total without the simulator; the threads; the unprofiled
baseline; the top ``--top`` functions by self time. ``--markdown``: the stage table as
markdown (columns per run), ``--json OUT``: everything.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import resource
import shutil
import sys
import sysconfig
import tempfile
import threading
import time
from datetime import datetime, timezone
from fnmatch import fnmatchcase
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STAGES: list[tuple[str, str]] = [
    ("driver", "driver read and decode"),
    ("queue", "queue"),
    ("feed", "feed and integration"),
    ("predict", "navigator predict"),
    ("updates", "GPS, magnetometer and gravity updates"),
    ("gsf", "GPS yaw estimator"),
    ("estimate", "estimate"),
    ("mavlink", "MAVLink encode and send"),
    ("record", "record encode"),
    ("writer", "writer thread"),
    ("health", "health and status"),
    ("loop", "wake-ups of the main loop"),
    ("sim", "simulator"),
    ("other", "other"),
]
STAGE_LABELS = dict(STAGES)

# (pattern on "module:qualname", stage); the first match wins, so specific rules first.
RULES: list[tuple[str, str]] = [
    # simulator (before drivers.*)
    ("drivers.sim.*:*", "sim"),
    ("companion.session:truth_record", "sim"),
    ("companion.session:TruthScore.add", "sim"),
    ("companion.session:NavSession._record_truth", "sim"),
    # driver read and decode
    ("drivers.mpu9150:*", "driver"),
    ("drivers.gps_serial:*", "driver"),
    ("drivers.gps_nmea:*", "driver"),
    ("drivers.gps_stream:*", "driver"),
    ("drivers.gps_ubx:*", "driver"),
    ("drivers.framing:*", "driver"),
    ("drivers.plausible:*", "driver"),
    ("drivers.source:*", "driver"),
    ("drivers.baud:*", "driver"),
    ("drivers.backoff:*", "driver"),
    ("companion.supervisor:*", "driver"),
    ("companion.replay:replay", "driver"),
    ("companion.replay:_records", "driver"),
    ("companion.replay:imu_from_json", "driver"),
    ("companion.replay:mag_from_json", "driver"),
    ("companion.replay:gps_from_json", "driver"),
    ("companion.replay:parse_time_utc", "driver"),
    ("companion.logtools:*", "driver"),
    # queue
    ("companion.daemon:Daemon._emit", "queue"),
    # feed and integration
    ("companion.session:NavSession.on_sample", "feed"),
    ("companion.daemon:NavigatorFeed.feed", "feed"),
    ("companion.daemon:feed_sample", "feed"),
    ("companion.daemon:untrusted", "feed"),
    ("fusion.imu_integrator:*", "feed"),
    ("fusion.robust:RobustNavigator.on_imu", "feed"),
    ("fusion.robust:RobustNavigator.on_mag", "feed"),
    ("fusion.robust:RobustNavigator.on_gps", "feed"),
    ("fusion.robust:RobustNavigator._push", "feed"),
    ("fusion.gps_control:GpsFusion._track_gps_accel", "feed"),
    # navigator predict
    ("fusion.robust:RobustNavigator._process_imu", "predict"),
    ("fusion.ekf:ErrorStateEkf.predict", "predict"),
    ("fusion.ekf:ErrorStateEkf.flush_covariance", "predict"),
    ("fusion.ekf:ErrorStateEkf.is_healthy", "predict"),
    ("fusion.ekf:integrate_nominal", "predict"),
    # the GPS yaw estimator
    ("fusion.yaw_gsf:*", "gsf"),
    ("fusion.gps_control:GpsFusion._gsf_heading", "gsf"),
    ("fusion.mag_control:MagFusion._check_mag_against_gsf", "gsf"),
    ("fusion.gps_control:GpsFusion._check_yaw_against_gsf", "gsf"),
    ("fusion.gps_control:GpsFusion._yaw_from_gsf", "gsf"),
    ("fusion.gps_control:GpsFusion._gsf_restart", "gsf"),
    # GPS, magnetometer and gravity updates
    ("fusion.gravity_control:*", "updates"),
    ("fusion.robust:RobustNavigator._fuse_due", "updates"),
    ("fusion.mag_control:MagFusion._fuse_mag", "updates"),
    ("fusion.mag_control:MagFusion._learn_mag_ref", "updates"),
    ("fusion.mag_control:MagFusion._reset_yaw", "updates"),
    ("fusion.mag_control:MagDisturbance.*", "updates"),
    ("fusion.gps_control:GpsFusion._fuse_gps", "updates"),
    ("fusion.ekf:ErrorStateEkf.update", "updates"),
    ("fusion.ekf:ErrorStateEkf._inject", "updates"),
    ("fusion.ekf:ErrorStateEkf.fuse_*", "updates"),
    ("fusion.ekf:ErrorStateEkf.reset_*", "updates"),
    # estimate
    ("fusion.robust:RobustNavigator.estimate", "estimate"),
    ("companion.session:NavSession.estimate", "estimate"),
    ("companion.session:NavSession.pass_through", "estimate"),
    # MAVLink encode and send
    ("mavlink_bridge.*:*", "mavlink"),
    ("pymavlink*:*", "mavlink"),
    # record encode (the hand-over, and the encoding in whichever thread)
    ("companion.session:NavSession.write_fed", "record"),
    ("companion.session:NavSession._record_computed", "record"),
    ("companion.sink:SinkThread.write_*", "record"),
    ("companion.sink:SinkThread._put", "record"),
    ("companion.sink:Sinks._fan.<locals>.write", "record"),
    ("companion.recorder:encode_*", "record"),
    ("companion.recorder:to_jsonable", "record"),
    ("companion.recorder:_fields_of", "record"),
    ("companion.recorder:_jf", "record"),
    ("companion.recorder:_flags_int", "record"),
    ("companion.recorder:ChannelEncoder.*", "record"),
    ("companion.recorder:gps_location_fix", "record"),
    ("companion.recorder:nav_location_fix", "record"),
    ("companion.recorder:nav_pose", "record"),
    ("companion.replay:_CheckedRecorder.*", "record"),
    ("companion.replay:_reencode", "record"),
    # the writer thread
    ("companion.sink:SinkThread._run", "writer"),
    ("companion.sink:SinkThread._finish", "writer"),
    ("companion.recorder:McapRecorder._write", "writer"),
    ("companion.recorder:McapRecorder.flush", "writer"),
    ("companion.recorder:McapRecorder.close", "writer"),
    ("companion.recorder:RotatingRecorder.*", "writer"),
    ("companion.recorder:_HookedFile.*", "writer"),
    ("companion.daemon:Daemon._log_io_hook", "writer"),
    # health and status
    ("companion.health:*", "health"),
    ("companion.sdnotify:*", "health"),
    ("companion.session:NavSession._check_health", "health"),
    ("companion.session:NavSession._health_to_mavlink", "health"),
    ("companion.session:NavSession._status", "health"),
    ("companion.session:NavSession.status_line", "health"),
    ("companion.session:NavSession.health_record", "health"),
    ("companion.session:NavSession._drain_events", "health"),
    ("companion.session:NavSession.report_event", "health"),
    ("companion.session:NavSession._watchdog", "health"),
    # wake-ups of the main loop
    ("companion.daemon:Daemon.run", "loop"),
    ("companion.session:NavSession.tick", "loop"),
    ("companion.session:Scheduler.run_due", "loop"),
]

# a thread's stage for what no rule and no caller places (by thread name, fnmatch)
THREAD_STAGES: list[tuple[str, str]] = [
    ("MainThread", "loop"),
    ("imu", "driver"),
    ("gps", "driver"),
    ("log-writer", "writer"),
    ("live-view", "writer"),
    ("sim*", "sim"),
]
WINDOW_END_MARGIN_S = 0.5


def stage_of(module: str, qualname: str, rules=RULES) -> str | None:
    """The stage a rule gives ``module:qualname``, or None (charged to its callers)."""
    key = f"{module}:{qualname}"
    for pat, stage in rules:
        if fnmatchcase(key, pat):
            return stage
    return None


def thread_stage(name: str, default: str = "other") -> str:
    for pat, stage in THREAD_STAGES:
        if fnmatchcase(name, pat):
            return stage
    return default


# ----------------------------------------------------------------------------- names
_PREFIXES: list[tuple[str, str]] = []


def _prefixes() -> list[tuple[str, str]]:
    if not _PREFIXES:
        paths = {str(ROOT)}
        for key in ("purelib", "platlib", "stdlib", "platstdlib"):
            p = sysconfig.get_paths().get(key)
            if p:
                paths.add(p)
        paths.update(p for p in sys.path if p and os.path.isdir(p))
        _PREFIXES.extend(sorted(((os.path.realpath(p).rstrip("/") + "/", p) for p in paths),
                                key=lambda x: -len(x[0])))
    return _PREFIXES


def module_of(filename: str) -> str:
    """Dotted module name of a source file (``fusion/robust.py`` -> ``fusion.robust``);
    the file name as given when it is not under the project, site-packages or stdlib."""
    if not filename or filename.startswith("<"):
        return filename or "?"
    real = os.path.realpath(filename)
    root = os.path.realpath(ROOT) + "/"
    if real.startswith(root) and "/site-packages/" not in real[len(root):]:
        prefixes = [(root, str(ROOT))]  # the project's own files: named from its root
    else:
        prefixes = _prefixes()
    for prefix, _ in prefixes:
        if real.startswith(prefix):
            rel = real[len(prefix):]
            if rel.endswith(".py"):
                rel = rel[:-3]
            parts = [p for p in rel.split("/") if p]
            if parts and parts[-1] == "__init__":
                parts.pop()
            if parts and not any("-" in p or p == "site-packages" for p in parts):
                return ".".join(parts)
    return filename


def _func_key(code) -> tuple[str, str, str, int]:
    """(module, qualname, file, first line) of a profiler entry's code (a code object, or
    a string for a builtin)."""
    if isinstance(code, str):
        return ("builtins", code, "~", 0)
    qual = getattr(code, "co_qualname", code.co_name)
    return (module_of(code.co_filename), qual, code.co_filename, code.co_firstlineno)


# ----------------------------------------------------------------------------- stats
def stats_table(entries) -> dict:
    """cProfile ``getstats()`` -> {key: {"inline", "total", "calls", "out_calls", "callers":
    {key: (inline under that caller, total under it, calls from it)}}}, key = ``_func_key``."""
    out: dict = {}

    def node(k):
        n = out.get(k)
        if n is None:
            n = out[k] = {"inline": 0.0, "total": 0.0, "calls": 0, "out_calls": 0, "callers": {}}
        return n

    for e in entries:
        k = _func_key(e.code)
        n = node(k)
        n["inline"] += e.inlinetime
        n["total"] += e.totaltime
        n["calls"] += e.callcount
        for sub in e.calls or ():
            callee = node(_func_key(sub.code))
            it, tt, nc = callee["callers"].get(k, (0.0, 0.0, 0))
            callee["callers"][k] = (it + sub.inlinetime, tt + sub.totaltime, nc + sub.callcount)
            n["out_calls"] += sub.callcount
    return out


def calibrate(n: int = 100_000, reps: int = 3) -> tuple[float, float]:
    """The profiler's own cost per Python call, (charged to the callee, charged to the
    caller), seconds: an empty function called ``n`` times, profiled, against the same loop
    unprofiled (median of ``reps``). About (0.6, 0.7) us here: two thread-clock reads."""
    def f():
        pass

    def loop(k):
        for _ in range(k):
            f()

    callee, caller = [], []
    for _ in range(reps):
        t = time.thread_time()
        loop(n)
        base = time.thread_time() - t
        p = cProfile.Profile(time.thread_time, builtins=False)
        p.enable()
        loop(n)
        p.disable()
        st = {e.code.co_name: e for e in p.getstats() if not isinstance(e.code, str)}
        callee.append(max(0.0, st["f"].inlinetime / n))
        caller.append(max(0.0, (st["loop"].inlinetime - base) / n))
    callee.sort()
    caller.sort()
    return callee[reps // 2], caller[reps // 2]


def corrected(table: dict, per_call: tuple[float, float]) -> dict:
    """``table`` with the profiler's cost taken out of each function's self time:
    ``calls x`` the callee share and ``calls made x`` the caller share (``calibrate``),
    floored at 0; per caller edge in proportion to its calls."""
    c_in, c_out = per_call
    out = {}
    for k, n in table.items():
        calls = n["calls"] or 1
        own = n["out_calls"] * c_out
        inline = max(0.0, n["inline"] - n["calls"] * c_in - own)
        callers = {}
        for ck, (it, tt, nc) in n["callers"].items():
            callers[ck] = (max(0.0, it - nc * c_in - own * nc / calls), tt, nc)
        under = sum(c[0] for c in callers.values())
        if under > inline:  # floored edge by edge: keep their sum within the function's
            f = inline / under
            callers = {ck: (it * f, tt, nc) for ck, (it, tt, nc) in callers.items()}
        out[k] = dict(n, inline=inline, callers=callers)
    return out


def attribute(table: dict, fallback: str, rules=RULES) -> tuple[dict[str, float], dict]:
    """Self time of every function of one thread's ``table`` into stages (module doc):
    ({stage: seconds}, {key: {stage: share}}: each function's stage distribution)."""
    dist_memo: dict = {}

    def dist(k, seen=()) -> dict[str, float]:
        if k in dist_memo:
            return dist_memo[k]
        own = stage_of(k[0], k[1], rules)
        if own is not None:
            d = {own: 1.0}
        else:
            n = table.get(k)
            callers = n["callers"] if n else {}
            wsum = sum(c[1] for c in callers.values())
            if k in seen or not callers or wsum <= 0.0:
                d = {fallback: 1.0}
            else:
                d = {}
                for ck, (_, tt, _nc) in callers.items():
                    if ck in seen or ck == k:
                        cd = {fallback: 1.0}
                    else:
                        cd = dist(ck, seen + (k,))
                    for s, share in cd.items():
                        d[s] = d.get(s, 0.0) + share * tt / wsum
        if not seen:  # memoise only results computed without a cycle cut
            dist_memo[k] = d
        return d

    stages: dict[str, float] = {}
    dists: dict = {}
    for k, n in table.items():
        own = stage_of(k[0], k[1], rules)
        if own is not None:
            stages[own] = stages.get(own, 0.0) + n["inline"]
            dists[k] = {own: 1.0}
            continue
        rest = n["inline"]
        fd: dict[str, float] = {}
        for ck, (it, _, _nc) in n["callers"].items():
            cd = {fallback: 1.0} if ck == k else dist(ck, (k,))
            for s, share in cd.items():
                stages[s] = stages.get(s, 0.0) + it * share
                fd[s] = fd.get(s, 0.0) + it * share
            rest -= it
        if rest > 1e-12:
            stages[fallback] = stages.get(fallback, 0.0) + rest
            fd[fallback] = fd.get(fallback, 0.0) + rest
        tot = sum(fd.values())
        dists[k] = {s: v / tot for s, v in fd.items()} if tot > 0 else {fallback: 1.0}
    return stages, dists


# ----------------------------------------------------------------------------- threads
def _thread_cpu(ident: int | None) -> float | None:
    if ident is None:
        return None
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(ident))
    except (OSError, AttributeError, ValueError, OverflowError):
        return None


class _ThreadRec:
    __slots__ = ("name", "ident", "prof", "cpu_open", "cpu_close", "stats", "ended",
                 "in_window", "stage")

    def __init__(self, name: str, ident: int, prof) -> None:
        self.name, self.ident, self.prof = name, ident, prof
        self.cpu_open = None  # thread CPU when the window opened (or 0: started in it)
        self.cpu_close = None
        self.stats = None  # getstats() at the window's end (or at the thread's end)
        self.ended = False
        self.in_window = False
        self.stage = thread_stage(name)


class ThreadProfiler:
    """One cProfile per thread (``threading.Thread.run`` wrapped while installed), or,
    with ``profile=False``, only the threads' CPU clocks (the unprofiled baseline).
    ``open_window()`` / ``close_window()`` are called from a thread of their own."""

    def __init__(self, profile: bool = True) -> None:
        self.profile = profile
        self.recs: list[_ThreadRec] = []
        self._lock = threading.Lock()
        self._orig_run = None
        self.window_open = False
        self.window_closed = False

    def _new_prof(self):
        return cProfile.Profile(time.thread_time, builtins=False) if self.profile else None

    def install(self) -> None:
        orig = self._orig_run = threading.Thread.run
        tp = self

        def run(thread):  # noqa: ANN001
            if getattr(thread, "_bench_skip", False):
                return orig(thread)
            rec = _ThreadRec(thread.name, threading.get_ident(), tp._new_prof())
            with tp._lock:
                tp.recs.append(rec)
                if tp.window_open and not tp.window_closed:
                    rec.cpu_open, rec.in_window = time.thread_time(), True
            if rec.prof is not None:
                rec.prof.enable()
            try:
                return orig(thread)
            finally:
                if rec.prof is not None:
                    rec.prof.disable()
                with tp._lock:
                    if rec.in_window and not tp.window_closed:
                        rec.cpu_close = time.thread_time()
                        rec.stats = rec.prof.getstats() if rec.prof is not None else None
                    rec.ended = True

        threading.Thread.run = run  # type: ignore[method-assign]

    def uninstall(self) -> None:
        if self._orig_run is not None:
            threading.Thread.run = self._orig_run  # type: ignore[method-assign]
            self._orig_run = None

    def main_thread(self):
        """The main thread's record (its profiler is enabled by the caller)."""
        rec = _ThreadRec("MainThread", threading.get_ident(), self._new_prof())
        with self._lock:
            self.recs.append(rec)
        return rec

    def open_window(self) -> None:
        with self._lock:
            self.window_open = True
            for rec in self.recs:
                if rec.ended:
                    continue
                if rec.prof is not None:
                    rec.prof.clear()  # safe under the GIL: the thread is not in its hook
                rec.cpu_open = _thread_cpu(rec.ident)
                rec.in_window = rec.cpu_open is not None

    def close_window(self) -> None:
        with self._lock:
            for rec in self.recs:
                if not rec.in_window or rec.ended:
                    continue
                rec.cpu_close = _thread_cpu(rec.ident)
                rec.stats = rec.prof.getstats() if rec.prof is not None else None
            self.window_closed = True

    def threads(self) -> list[_ThreadRec]:
        return [r for r in self.recs if r.in_window and r.cpu_close is not None]


def _stage_rows(stages: dict, window_s: float, imu_samples: int) -> dict:
    total = sum(stages.values())
    rows = {}
    for k, label in STAGES:
        v = stages.get(k, 0.0)
        rows[k] = {"label": label, "cpu_s": round(v, 4),
                   "pct_core": round(100.0 * v / window_s, 2) if window_s > 0 else None,
                   "us_per_imu": round(1e6 * v / imu_samples, 2) if imu_samples else None,
                   "share_pct": round(100.0 * v / total, 1) if total > 0 else None}
    sim = stages.get("sim", 0.0)
    for key, v in (("total", total), ("no_sim", total - sim)):
        rows[key] = {"label": key, "cpu_s": round(v, 4),
                     "pct_core": round(100.0 * v / window_s, 2) if window_s > 0 else None,
                     "us_per_imu": round(1e6 * v / imu_samples, 2) if imu_samples else None,
                     "share_pct": 100.0 if key == "total" else
                     (round(100.0 * v / total, 1) if total > 0 else None)}
    return rows


def _fit_per_call(table: dict, per_call: tuple[float, float], target_s: float,
                  unaccounted_s: float) -> tuple[float, float]:
    """The per-call cost (split as ``per_call``) that makes the corrected self times plus
    ``unaccounted_s`` equal ``target_s`` (the thread's CPU measured without the profiler):
    bisection, in [0, 50 us]."""
    c_in, c_out = per_call
    frac = c_in / (c_in + c_out) if c_in + c_out > 0 else 0.5

    def total(c: float) -> float:
        return sum(n["inline"] for n in corrected(table, (c * frac, c * (1 - frac))).values()) \
            + unaccounted_s

    lo, hi = 0.0, 50e-6
    if total(lo) <= target_s:
        return (0.0, 0.0)
    if total(hi) >= target_s:
        return (hi * frac, hi * (1 - frac))
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if total(mid) > target_s:
            lo = mid
        else:
            hi = mid
    c = 0.5 * (lo + hi)
    return (c * frac, c * (1 - frac))


def summarise(tp: ThreadProfiler, window_s: float, imu_samples: int, fallback_main: str,
              top: int = 15, per_call: tuple[float, float] = (0.0, 0.0),
              targets: dict[str, float] | None = None) -> dict:
    """Stages (``stages``: the profiler's per-call cost taken out, ``calibrate``d, or, for a
    thread in ``targets`` (its CPU without the profiler, s), fitted so that the thread's
    total matches it; ``stages_raw``: as profiled), threads and the top functions of one
    profiled window."""
    raw: dict[str, float] = {}
    cor: dict[str, float] = {}
    threads: dict[str, dict] = {}
    funcs: dict = {}  # key -> {"inline", "raw", "calls", "dist": {stage: s}}
    for rec in tp.threads():
        name = rec.name
        while name in threads:
            name += "'"
        fallback = fallback_main if rec.name == "MainThread" else rec.stage
        cpu = max(0.0, (rec.cpu_close or 0.0) - (rec.cpu_open or 0.0))
        table = stats_table(rec.stats or [])
        st_raw, _ = attribute(table, fallback)
        profiled = sum(st_raw.values())
        unaccounted = max(0.0, cpu - profiled)
        cost = per_call
        if targets and rec.name in targets:
            cost = _fit_per_call(table, per_call, targets[rec.name], unaccounted)
        ctable = corrected(table, cost)
        st_cor, dists = attribute(ctable, fallback)
        for acc, st in ((raw, st_raw), (cor, st_cor)):
            st[fallback] = st.get(fallback, 0.0) + unaccounted
            for s_, v in st.items():
                acc[s_] = acc.get(s_, 0.0) + v
        threads[name] = {"cpu_s": cpu, "profiled_s": profiled, "unaccounted_s": unaccounted,
                         "stage_of_unaccounted": fallback,
                         "corrected_s": sum(st_cor.values()),
                         "per_call_us": round(1e6 * (cost[0] + cost[1]), 3),
                         "fitted": bool(targets and rec.name in targets)}
        for k, n in ctable.items():
            f = funcs.setdefault(k, {"inline": 0.0, "raw": 0.0, "calls": 0, "dist": {}})
            f["inline"] += n["inline"]
            f["raw"] += table[k]["inline"]
            f["calls"] += n["calls"]
            for s_, share in dists.get(k, {}).items():
                f["dist"][s_] = f["dist"].get(s_, 0.0) + share * n["inline"]
    rows = _stage_rows(cor, window_s, imu_samples)
    total = sum(cor.values())
    tops = sorted(funcs.items(), key=lambda kv: -kv[1]["inline"])[:top]
    top_rows = []
    for (mod, qual, fname, line), f in tops:
        d = f["dist"]
        main = max(d, key=d.get) if d else "other"
        own = stage_of(mod, qual)
        top_rows.append({
            "function": f"{mod}:{qual}", "file": f"{_short(fname)}:{line}",
            "self_s": round(f["inline"], 4), "self_s_raw": round(f["raw"], 4),
            "share_pct": round(100.0 * f["inline"] / total, 1) if total > 0 else None,
            "calls": f["calls"],
            "us_per_call": round(1e6 * f["inline"] / f["calls"], 2) if f["calls"] else None,
            "stage": own or main, "stage_by": "rule" if own else "callers"})
    return {"window_s": round(window_s, 3), "imu_samples": imu_samples,
            "profiler_cost_us_per_call": [round(1e6 * per_call[0], 3), round(1e6 * per_call[1], 3)],
            "stages": rows, "stages_raw": _stage_rows(raw, window_s, imu_samples),
            "threads": {n: {k: round(v, 4) if isinstance(v, float) else v for k, v in t.items()}
                        for n, t in threads.items()},
            "top": top_rows}


def _short(path: str) -> str:
    for prefix, _ in _prefixes():
        if os.path.realpath(path).startswith(prefix):
            return os.path.realpath(path)[len(prefix):]
    return path


# ----------------------------------------------------------------------------- daemon run
def _demo_args(duration_s: float, imu_rate_hz: float, gps_rate_hz: float, endpoint: str,
               log_dir: str) -> list[str]:
    return ["demo", "--duration", f"{duration_s:g}", "--imu-rate", f"{imu_rate_hz:g}",
            "--gps-rate", f"{gps_rate_hz:g}", "--profile", "robust", "--endpoint", endpoint,
            "--log-dir", log_dir]


def _with_core(cfg, core: str | None):
    """``cfg`` with ``fusion.core`` = ``core`` (None: as it is)."""
    if core is None:
        return cfg
    import dataclasses

    if not hasattr(cfg.fusion, "core"):
        raise ValueError("this tree's config has no fusion.core (no compiled navigation core)")
    return dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, core=core))


def _core_label(core: str | None) -> str:
    """Which navigation core ``fusion.core = core`` runs here (before ``fusion.navcore``
    existed: the Python navigator)."""
    import fusion

    here = os.path.dirname(os.path.realpath(fusion.__file__))
    try:
        from fusion import navcore
    except ImportError:
        navcore = None
    if navcore is None or os.path.dirname(os.path.realpath(navcore.__file__)) != here:
        return "python (no compiled core in this tree)"  # (an editable install's finder)
    if core == "reference":
        return "reference"
    return "compiled" if navcore.available() else "reference"


def run_daemon(imu_rate_hz: float, duration_s: float = 15.0, settle_s: float = 5.0,
               gps_rate_hz: float = 10.0, profile: bool = True, top: int = 15,
               core: str | None = None) -> dict:
    """One in-process ``companion demo`` run (module doc); profiled, or with
    ``profile=False`` only timed (thread clocks and rusage over the same window)."""
    from benchmarks.daemon_load import _UdpSink
    from companion import cli
    from companion.daemon import Daemon

    if duration_s - WINDOW_END_MARGIN_S <= settle_s:
        raise ValueError(f"--duration {duration_s:g} leaves no window after --settle {settle_s:g}")
    sink = _UdpSink()  # its thread is started before the wrapper: not profiled
    tmp = tempfile.mkdtemp(prefix="bench-profile-")
    argv = _demo_args(duration_s, imu_rate_hz, gps_rate_hz, f"udpout:127.0.0.1:{sink.port}",
                      os.path.join(tmp, "logs"))
    cfg = _with_core(cli._demo_config(cli._build_parser().parse_args(argv)), core)
    per_call = calibrate() if profile else (0.0, 0.0)
    tp = ThreadProfiler(profile)
    tp.install()
    status: list[str] = []
    marks: dict = {}
    daemon = sim = None
    try:
        sim = cli._make_sim(cfg, gps_link_path=os.path.join(tmp, "gps0"))
        sim.start()
        daemon = Daemon(cfg, sim_vehicle=sim, status_out=status.append)
        main_rec = tp.main_thread()
        t0 = time.monotonic()

        def imu_count() -> int:
            return daemon.summary.imu_samples

        def controller() -> None:
            time.sleep(max(0.0, t0 + settle_s - time.monotonic()))
            marks["open"] = (time.monotonic(), resource.getrusage(resource.RUSAGE_SELF), imu_count(),
                             _thread_cpu(sink._t.ident))
            tp.open_window()
            time.sleep(max(0.0, t0 + duration_s - WINDOW_END_MARGIN_S - time.monotonic()))
            tp.close_window()
            marks["close"] = (time.monotonic(), resource.getrusage(resource.RUSAGE_SELF), imu_count(),
                              _thread_cpu(sink._t.ident))

        ctl = threading.Thread(target=controller, name="bench-controller", daemon=True)
        ctl._bench_skip = True  # type: ignore[attr-defined]
        ctl.start()
        if main_rec.prof is not None:
            main_rec.prof.enable()
        try:
            summary = daemon.run(duration_s=duration_s)
        finally:
            if main_rec.prof is not None:
                main_rec.prof.disable()
        ctl.join(5.0)
    finally:
        tp.uninstall()
        if sim is not None:
            sim.stop()
        sink.close()
        shutil.rmtree(tmp, ignore_errors=True)
    if "open" not in marks or "close" not in marks:
        raise RuntimeError("the profiling window did not open and close (run too short?)")
    (w0, ru0, n0, s0), (w1, ru1, n1, s1) = marks["open"], marks["close"]
    window = w1 - w0
    proc_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    bench_cpu = (s1 - s0) if s0 is not None and s1 is not None else 0.0
    threads_cpu = sum(max(0.0, (r.cpu_close or 0) - (r.cpu_open or 0)) for r in tp.threads())
    res = {"name": f"daemon {imu_rate_hz:g} Hz", "kind": "daemon", "imu_rate_hz": imu_rate_hz,
           "gps_rate_hz": gps_rate_hz, "duration_s": duration_s, "settle_s": settle_s,
           "profiled": profile, "core": getattr(cfg.fusion, "core", None),
           "navigator_core": getattr(getattr(getattr(daemon.session, "nav", None), "ekf", None), "core",
                                     None) or _core_label(core),
           "command": " ".join(["companion", *argv[:-4], "--endpoint", "udpout:127.0.0.1:PORT",
                                "--log-dir", "TMP"]),
           "window_s": round(window, 3), "imu_samples": n1 - n0,
           "process_cpu_s": round(proc_cpu, 4),
           "process_pct_core": round(100.0 * proc_cpu / window, 2) if window > 0 else None,
           "bench_sink_cpu_s": round(bench_cpu, 4),
           "daemon_threads_cpu_s": round(threads_cpu, 4),
           "daemon_threads_pct_core": round(100.0 * threads_cpu / window, 2) if window > 0 else None,
           "dropped": summary.dropped_samples, "phase": summary.nav_phase,
           "log_dropped": summary.log_dropped,
           "last_status": status[-1] if status else None}
    if profile:
        res.update(summarise(tp, window, n1 - n0, "loop", top, per_call))
        res["_refit"] = lambda targets: summarise(tp, window, n1 - n0, "loop", top, per_call, targets)
    else:
        res["threads_cpu_s"] = {r.name: round(max(0.0, (r.cpu_close or 0) - (r.cpu_open or 0)), 4)
                                for r in tp.threads()}
    return res


# ----------------------------------------------------------------------------- replay run
def make_replay_log(work: Path, seconds: float) -> dict:
    from benchmarks import replay_speed

    return replay_speed.make_log(work / "log", seconds, 100.0, 10.0, "robust", truth=True,
                                 prefix="profile-replay")


def run_replay(log_paths: list[str], out: Path, profile: bool = True, top: int = 15,
               core: str | None = None) -> dict:
    """``companion.replay.replay(LOG, OUT)`` in this thread, profiled or only timed; with
    ``core``, the log's config (``benchmarks.replay_speed.demo_config``) with that
    ``fusion.core`` is passed as the configuration (then the report says "config changed"
    and ``identical`` is not checked)."""
    from companion.recorder import TOPIC_IMU
    from companion.replay import replay

    cfg = None
    if core is not None:
        from benchmarks import replay_speed

        cfg = _with_core(replay_speed.demo_config(100.0, 10.0, "robust", str(out.parent)), core)
    per_call = calibrate() if profile else (0.0, 0.0)
    tp = ThreadProfiler(profile)
    rec = tp.main_thread()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.perf_counter()
    with tp._lock:
        tp.window_open = True
        rec.cpu_open, rec.in_window = time.thread_time(), True
    if rec.prof is not None:
        rec.prof.enable()
    try:
        report = replay([Path(p) for p in log_paths], out, config=cfg,
                        config_source=None if cfg is None else f"recorded, fusion.core = {core}")
    finally:
        if rec.prof is not None:
            rec.prof.disable()
        rec.cpu_close = time.thread_time()
        rec.stats = rec.prof.getstats() if rec.prof is not None else None
        tp.window_closed = True
    wall = time.perf_counter() - w0
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    proc_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    imu = report.fed.get(TOPIC_IMU, 0) + report.not_fused
    res = {"name": "replay", "kind": "replay", "imu_rate_hz": 100.0, "profiled": profile,
           "command": f"companion replay {' '.join(Path(p).name for p in log_paths)} -o {out.name}",
           "window_s": round(wall, 3), "imu_samples": imu,
           "process_cpu_s": round(proc_cpu, 4),
           "process_pct_core": round(100.0 * proc_cpu / wall, 2) if wall > 0 else None,
           "daemon_threads_cpu_s": round(rec.cpu_close - rec.cpu_open, 4),
           "daemon_threads_pct_core": round(100.0 * (rec.cpu_close - rec.cpu_open) / wall, 2)
           if wall > 0 else None,
           "identical": (report.comparable and report.identical) if core is None else None,
           "core": core, "navigator_core": _core_label(core),
           "states": report.states_recorded}
    if profile:
        res.update(summarise(tp, wall, imu, "other", top, per_call))
        res["_refit"] = lambda targets, window=wall: summarise(tp, window, imu, "other", top, per_call,
                                                               targets)
    else:
        res["threads_cpu_s"] = {"MainThread": res["daemon_threads_cpu_s"]}
    return res


# ----------------------------------------------------------------------------- driver
def run(rates=(100.0, 1000.0), duration_s: float = 15.0, settle_s: float = 5.0,
        gps_rate_hz: float = 10.0, replay_s: float | None = 60.0, baseline: bool = True,
        top: int = 15, progress=sys.stderr, core: str | None = None) -> dict:
    runs = []

    def note(text: str) -> None:
        if progress is not None:
            print(text, file=progress, flush=True)

    for rate in rates:
        note(f"profile: daemon {rate:g} Hz, {duration_s:g} s (profiled)")
        r = run_daemon(rate, duration_s, settle_s, gps_rate_hz, True, top, core)
        if baseline:
            note(f"profile: daemon {rate:g} Hz, {duration_s:g} s (unprofiled baseline)")
            b = run_daemon(rate, duration_s, settle_s, gps_rate_hz, False, top, core)
            r["unprofiled"] = _baseline_fields(b)
            r["inflation"] = _inflation(r, b)
            _refit(r, b)
        r.pop("_refit", None)
        runs.append(r)
    if replay_s:
        work = Path(tempfile.mkdtemp(prefix="bench-profile-replay-"))
        try:
            note(f"profile: making a {replay_s:g} s replay log")
            log = make_replay_log(work, replay_s)
            note("profile: replay (profiled)")
            r = run_replay(log["paths"], work / "replayed.mcap", True, top, core)
            r["log"] = {k: log[k] for k in ("duration_s", "bytes", "records")}
            r["x_real_time"] = round(log["duration_s"] / r["window_s"], 1) if r["window_s"] else None
            if baseline:
                note("profile: replay (unprofiled baseline)")
                b = run_replay(log["paths"], work / "replayed-2.mcap", False, top, core)
                r["unprofiled"] = _baseline_fields(b)
                r["unprofiled"]["x_real_time"] = (round(log["duration_s"] / b["window_s"], 1)
                                                  if b["window_s"] else None)
                r["inflation"] = _inflation(r, b)
                _refit(r, b, window=b["window_s"])  # % of a core of the real (unprofiled) run
            r.pop("_refit", None)
            runs.append(r)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return {"benchmark": "profile", "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
            "python": sys.version.split()[0], "nproc": os.cpu_count(),
            "core": core, "stages": [{"key": k, "label": v} for k, v in STAGES], "runs": runs}


def _refit(r: dict, b: dict, **kw) -> None:
    """Re-attribute ``r`` with the profiler's per-call cost fitted, per thread, to the
    unprofiled run ``b`` (its thread CPU per IMU sample times ``r``'s samples)."""
    if not (b.get("imu_samples") and r.get("imu_samples") and b.get("threads_cpu_s")):
        return
    k = r["imu_samples"] / b["imu_samples"]
    targets = {n: v * k for n, v in b["threads_cpu_s"].items()}
    r["stages_calibrated"] = {key: r["stages"][key] for key in ("total", "no_sim")}
    raw = r["stages_raw"]  # as profiled, over the profiled window
    r.update(r.pop("_refit")(targets, **kw))
    r["stages_raw"] = raw
    r["correction"] = "per-call cost fitted per thread to the unprofiled run"


def _baseline_fields(b: dict) -> dict:
    keys = ("window_s", "imu_samples", "process_cpu_s", "process_pct_core", "daemon_threads_cpu_s",
            "daemon_threads_pct_core", "threads_cpu_s", "dropped", "bench_sink_cpu_s")
    out = {k: b[k] for k in keys if k in b}
    if b.get("imu_samples"):
        out["us_per_imu"] = round(1e6 * b["daemon_threads_cpu_s"] / b["imu_samples"], 2)
    return out


def _inflation(r: dict, b: dict) -> float | None:
    """Profiled / unprofiled CPU of the daemon's threads, per IMU sample (the two windows
    differ by a few samples)."""
    if not (r.get("imu_samples") and b.get("imu_samples") and b.get("daemon_threads_cpu_s")):
        return None
    return round((r["daemon_threads_cpu_s"] / r["imu_samples"])
                 / (b["daemon_threads_cpu_s"] / b["imu_samples"]), 2)


# ----------------------------------------------------------------------------- output
def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


_SUMMARY_ROWS = (("total", "total (profiler cost out)"),
                 ("no_sim", "total without simulator"))


def _cells(row: dict | None) -> tuple[str, str, str]:
    if not row:
        return "-", "-", "-"
    return (_fmt(row.get("cpu_s"), ".3f"), _fmt(row.get("pct_core"), ".2f"),
            _fmt(row.get("us_per_imu"), ".1f"))


def _extra_rows(r: dict) -> list[tuple[str, dict | None]]:
    u = r.get("unprofiled")
    cal = r.get("stages_calibrated")
    return [("as profiled (raw cProfile)", r["stages_raw"]["total"]),
            ("calibrated per-call cost only", cal["total"] if cal else None),
            ("unprofiled, same window", None if not u else {
                "cpu_s": u.get("daemon_threads_cpu_s"), "pct_core": u.get("daemon_threads_pct_core"),
                "us_per_imu": u.get("us_per_imu")})]


def print_table(res: dict, out=sys.stdout, top: bool = True) -> None:
    """Stages x runs (CPU s, % of one core, us per IMU sample), the totals, the run notes
    and the top functions by self time."""
    runs = res["runs"]
    w = 40
    head = f"{'stage':<{w}}" + "".join(f" | {r['name']:^25}" for r in runs)
    sub = f"{'':<{w}}" + "".join(f" | {'CPU s':>7} {'%core':>7} {'us/IMU':>9}" for _ in runs)
    print(head, file=out)
    print(sub, file=out)
    print("-" * len(sub), file=out)

    def line(label: str, rows: list) -> None:
        print(f"{label:<{w}}" + "".join(" | {:>7} {:>7} {:>9}".format(*_cells(x)) for x in rows),
              file=out)

    for k, label in STAGES:
        line(label, [r["stages"][k] for r in runs])
    print("-" * len(sub), file=out)
    for k, label in _SUMMARY_ROWS:
        line(label, [r["stages"][k] for r in runs])
    for i, (label, _) in enumerate(_extra_rows(runs[0])):
        line(label, [_extra_rows(r)[i][1] for r in runs])
    print(file=out)
    for r in runs:
        u = r.get("unprofiled") or {}
        extra = (f"; x real time {r.get('x_real_time')} profiled, {u.get('x_real_time')} unprofiled; "
                 f"states identical: {r.get('identical')}" if r["kind"] == "replay" else
                 f"; dropped {r.get('dropped')}, phase {r.get('phase')}")
        print(f"{r['name']} (navigation core: {r.get('navigator_core')}): "
              f"window {r['window_s']:.2f} s, {r['imu_samples']} IMU samples; process CPU "
              f"{r['process_cpu_s']:.3f} s profiled, {_fmt(u.get('process_cpu_s'), '.3f')} s unprofiled "
              f"(inflation x{r.get('inflation')}; profiler cost per call "
              f"{r['profiler_cost_us_per_call'][0]:.2f} + {r['profiler_cost_us_per_call'][1]:.2f} us "
              f"taken out){extra}", file=out)
        if r["kind"] == "daemon":
            th = ", ".join(f"{n} {t['cpu_s']:.2f} (unaccounted {t['unaccounted_s']:.2f} -> "
                           f"{t['stage_of_unaccounted']})" for n, t in r["threads"].items())
            print(f"  threads, CPU s profiled: {th}", file=out)
            if u.get("threads_cpu_s"):
                print("  threads, CPU s unprofiled: "
                      + ", ".join(f"{n} {v:.2f}" for n, v in u["threads_cpu_s"].items()), file=out)
    if not top:
        return
    for r in runs:
        print(f"\ntop {len(r['top'])} functions by self time, {r['name']} (profiler cost taken out; "
              "raw in brackets):", file=out)
        print(f"  {'self s':>7} {'(raw)':>7} {'share':>6} {'calls':>8} {'us/call':>8}  {'stage':<9} function",
              file=out)
        for t in r["top"]:
            by = "" if t["stage_by"] == "rule" else "*"
            print(f"  {t['self_s']:>7.3f} {t['self_s_raw']:>7.3f} {_fmt(t['share_pct'], '>5.1f')}% "
                  f"{t['calls']:>8} {_fmt(t['us_per_call'], '>8.2f')}  {t['stage'] + by:<9} "
                  f"{t['function']} ({t['file']})", file=out)
    print("\n(* stage from the callers)", file=out)


def markdown(res: dict) -> str:
    """The stage table as markdown: one row per stage, (CPU s, % core, us/IMU) per run."""
    runs = res["runs"]
    lines = ["| stage | " + " | ".join(f"{r['name']}: CPU s | % core | us/IMU" for r in runs) + " |",
             "|---|" + "---:|---:|---:|" * len(runs)]
    for k, label in STAGES:
        lines.append(f"| {label} | " + " | ".join(" | ".join(_cells(r["stages"][k])) for r in runs) + " |")
    for k, label in _SUMMARY_ROWS:
        lines.append(f"| **{label}** | "
                     + " | ".join(" | ".join(_cells(r["stages"][k])) for r in runs) + " |")
    for i, (label, _) in enumerate(_extra_rows(runs[0])):
        lines.append(f"| {label} | "
                     + " | ".join(" | ".join(_cells(_extra_rows(r)[i][1])) for r in runs) + " |")
    return "\n".join(lines)


def _rates(text: str) -> tuple[float, ...]:
    try:
        rates = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected Hz values like 100,1000: {exc}") from exc
    if any(not 4 <= r <= 1000 for r in rates):
        raise argparse.ArgumentTypeError("IMU rates must be in [4, 1000] Hz")
    return rates


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0, help="seconds per daemon run (default 15)")
    ap.add_argument("--rates", type=_rates, default=(100.0, 1000.0),
                    help="IMU rates, comma-separated (default 100,1000; empty: none)")
    ap.add_argument("--settle", type=float, default=5.0,
                    help="the window opens at this run time (default 5: after calibration)")
    ap.add_argument("--gps-rate", type=float, default=10.0, help="simulated GPS rate (default 10)")
    ap.add_argument("--replay-seconds", type=float, default=60.0,
                    help="length of the replayed log (default 60)")
    ap.add_argument("--no-replay", action="store_true", help="skip the replay run")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unprofiled repeat of each run")
    ap.add_argument("--core", choices=("auto", "compiled", "reference"), default=None,
                    help="fusion.core for every run (default: the config's, auto)")
    ap.add_argument("--top", type=int, default=15, help="functions listed per run (default 15)")
    ap.add_argument("--markdown", action="store_true", help="also print the stage table as markdown")
    ap.add_argument("--json", metavar="OUT", default=None, help="write the numbers here")
    a = ap.parse_args(argv)
    res = run(a.rates, a.duration, a.settle, a.gps_rate, None if a.no_replay else a.replay_seconds,
              not a.no_baseline, a.top, core=a.core)
    res["command"] = "python -m benchmarks.profile " + " ".join(sys.argv[1:] if argv is None else argv)
    if not res["runs"]:
        print("nothing to run", file=sys.stderr)
        return 2
    print_table(res)
    if a.markdown:
        print()
        print(markdown(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
