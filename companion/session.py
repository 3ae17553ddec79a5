"""One navigation session: feed -> estimate -> publish -> record, on an injected clock.

``NavSession`` owns the pipeline's order and timing, once, for everything that runs it:
the daemon (``companion.daemon.Daemon.run``: real sources on threads, a queue drained
into ``on_sample``), the soak (``benchmarks.soak``: a fake clock, the driver polled in the
same thread) and the in-process tests (``tests/test_session.py``). Everything it talks to
is injected: the navigator and its ``NavigatorFeed``, the MAVLink bridge (or a stand-in
with the same ``tick`` / ``health_event`` / ``endpoints`` interface), the recorder or log
sinks (None: no log), the health monitor, the clock, the notifier (systemd), the
simulator's truth (demo only).

Per sample (``on_sample``): counted, fed to the navigator, health told; the raw record is
queued, not written. Per tick (``tick(now)``): READY once sensors deliver; the bridge
ticks (estimate messages held for a fresh IMU step at most ``HOLD_FOR_IMU_MAX_NS``; the
estimate is computed only when a message carrying it is due: from the navigator, or the
GPS passed through while the IMU is lost or absent); then the records in the order fed
(raw samples, the estimate computed from them, the MAVLink sent: ``companion replay``
follows this order); then the timers of one :class:`Scheduler` (watchdog, truth 20 Hz,
health 10 Hz, test hooks and source events, log reopen, status 1 Hz).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from companion.health import EndpointHealth
from drivers.gps_time import utc_to_gps_week_ms
from drivers.samples import GpsFix, GpsFixType, ImuSample, MagSample
from fusion.estimate import NavEstimate
from fusion.gps_input import FixMeta, estimate_from_fix, gps_velocity_ned

log = logging.getLogger("companion")

HOLD_FOR_IMU_MAX_NS = 25_000_000  # estimate messages wait at most this for a fresh IMU step
STATUS_PERIOD_NS = 1_000_000_000
TRUTH_PERIOD_NS = 50_000_000  # simulator truth recorded at 20 Hz (demo only)
HEALTH_PERIOD_NS = 100_000_000  # staleness checked at 10 Hz
# estimate_from_fix's defaults for accuracies the fix lacks: zero = unknown (ignore bits)
GPS_ONLY_UNKNOWN_ACCURACY = {"default_h_std_m": 0.0, "default_v_std_m": 0.0, "default_s_std_m_s": 0.0}


@dataclass(frozen=True, slots=True)
class PassThroughEstimate(NavEstimate):
    """The GPS-only estimate (IMU lost or ``imu.backend = "none"``) when the receiver gave
    no vertical velocity (NMEA never does): ``vd_known`` False makes the bridge set
    GPS_INPUT's VEL_VERT ignore bit instead of sending the placeholder 0 m/s as measured."""

    vd_known: bool = True


def gps_only_estimate(fix: GpsFix, t_mono_ns: int, meta: FixMeta, stale_s: float | None = None):
    """``fusion.gps_input.estimate_from_fix`` with unknown accuracies left unknown and an
    unknown vertical velocity marked so (``PassThroughEstimate``); None without a position.
    ``stale_s``: a fix older than this is held with NO_FIX, 0 satellites, unknown DOPs."""
    est = estimate_from_fix(fix, t_mono_ns, meta, **GPS_ONLY_UNKNOWN_ACCURACY, stale_s=stale_s)
    if est is None or gps_velocity_ned(fix)[1] is not None:
        return est
    return PassThroughEstimate(**{f.name: getattr(est, f.name) for f in dataclasses.fields(est)},
                               vd_known=False)


@dataclass
class RunSummary:
    duration_s: float = 0.0
    imu_samples: int = 0
    imu_rejected: int = 0  # flagged saturated or stuck: recorded, not fused
    mag_samples: int = 0
    gps_fixes: int = 0
    dropped_samples: int = 0
    log_dropped: int = 0  # records the log's queue dropped (disk too slow)
    sent: dict[str, int] = field(default_factory=dict)
    log_path: Path | None = None
    log_counts: dict[str, int] = field(default_factory=dict)
    max_pos_err_m: float | None = None
    rms_pos_err_m: float | None = None
    max_att_err_deg: float | None = None
    rms_att_err_deg: float | None = None
    nav_phase: str = ""
    endpoints: list[str] = field(default_factory=list)  # MAVLink endpoint names
    # endpoint name -> (why it was down at the end, failed open attempts)
    endpoint_problems: dict[str, tuple[str, int]] = field(default_factory=dict)
    restart_requested: bool = False  # a MAVLink restart command ended the run


def quat_angle_deg(q1, q2) -> float:
    """Angle of the rotation between two unit quaternions, degrees."""
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def nav_event_counters(nav_health) -> dict[str, int]:
    """The navigator counters that are health events (``HealthMonitor.check``): yaw resets
    by source and tilt re-levels (the robust profile's; the paper profile has none)."""
    if nav_health is None:
        return {}
    return {"yaw_reset_gps": int(getattr(nav_health, "yaw_resets_gps", 0)),
            "yaw_reset_mag": int(getattr(nav_health, "yaw_resets_mag", 0)),
            "tilt_reset": int(getattr(nav_health, "tilt_resets", 0))}


def horizontal_error_m(lat_deg, lon_deg, lat_ref_deg, lon_ref_deg) -> float:
    from fusion.geodesy import geodetic_to_ned

    n, e, _ = geodetic_to_ned(lat_deg, lon_deg, 0.0, lat_ref_deg, lon_ref_deg, 0.0)
    return math.hypot(n, e)


class TruthScore:
    """Estimate errors against the simulator's truth at the estimate's own time (demo)."""

    def __init__(self) -> None:
        self.last: tuple[float, float] | None = None  # (horizontal m, attitude deg)
        self.pos_err_sq = 0.0
        self.att_err_sq = 0.0
        self.n = 0
        self.n_att = 0
        self.max_pos_m = 0.0
        self.max_att_deg = 0.0

    def add(self, est, truth, navigating: bool) -> None:
        """Attitude scored only while the estimate says it is valid (the GPS-only estimate
        of an IMU outage carries a placeholder attitude)."""
        perr = horizontal_error_m(est.lat_deg, est.lon_deg, truth.lat_deg, truth.lon_deg)
        aerr = quat_angle_deg(est.quat_wxyz, truth.quat_wxyz) if est.attitude_valid else None
        self.last = (perr, math.nan if aerr is None else aerr)
        if navigating:
            self.pos_err_sq += perr * perr
            self.n += 1
            self.max_pos_m = max(self.max_pos_m, perr)
            if aerr is not None:
                self.att_err_sq += aerr * aerr
                self.n_att += 1
                self.max_att_deg = max(self.max_att_deg, aerr)


def truth_record(sim, truth, now_ns: int, time_boot_ms: int) -> dict:
    """The ``/sim/truth`` record of the simulator's ``truth`` at ``now_ns``."""
    week, week_ms = utc_to_gps_week_ms(sim.utc_at(now_ns))
    return {
        "t_mono_ns": now_ns,
        "time_boot_ms": time_boot_ms,
        "gps_week": week,
        "gps_week_ms": week_ms,
        "lat_deg": truth.lat_deg,
        "lon_deg": truth.lon_deg,
        "alt_msl_m": truth.alt_msl_m,
        "roll_rad": truth.roll_rad,
        "pitch_rad": truth.pitch_rad,
        "yaw_rad": truth.yaw_rad,
        "quat_wxyz": [float(v) for v in truth.quat_wxyz],
        "vel_ned_m_s": [float(v) for v in truth.vel_ned_m_s],
    }


class Scheduler:
    """Named periodic tasks on an injected clock: ``run_due(now)`` calls, in the order
    they were added, every task whose next-due time has come.

    ``catch_up``: the next due time advances by whole periods from the previous one (a
    fixed cadence: status, truth); otherwise it is ``now + period`` (health, watchdog).
    Period 0: every ``run_due``. A task returning False is not rescheduled (it is due
    again at the next ``run_due``)."""

    @dataclass
    class Task:
        name: str
        period_ns: int
        next_ns: int
        fn: Callable[[int], object]
        catch_up: bool
        runs: int = 0

    def __init__(self) -> None:
        self.tasks: dict[str, Scheduler.Task] = {}

    def every(self, name: str, period_ns: int, fn: Callable[[int], object], *, first_ns: int,
              catch_up: bool = False) -> "Scheduler.Task":
        if name in self.tasks:
            raise ValueError(f"task {name!r} already scheduled")
        task = self.tasks[name] = Scheduler.Task(name, int(period_ns), int(first_ns), fn, catch_up)
        return task

    def next_due(self, name: str) -> int:
        return self.tasks[name].next_ns

    def run_due(self, now_ns: int) -> list[str]:
        """Run what is due; the names run, in order."""
        ran = []
        for task in list(self.tasks.values()):
            if now_ns < task.next_ns:
                continue
            if task.fn(now_ns) is False:
                continue
            task.runs += 1
            ran.append(task.name)
            if task.catch_up:
                task.next_ns += task.period_ns
            else:
                task.next_ns = now_ns + task.period_ns
        return ran


class NullNotifier:
    """The systemd notifier's interface, doing nothing (soak, tests)."""

    watchdog_usec = 0

    def ready(self, text: str = "") -> None:
        pass

    def watchdog(self) -> None:
        pass

    def status(self, text: str) -> None:
        pass

    def stopping(self) -> None:
        pass


class NoBridge:
    """The bridge's interface, publishing nothing (``companion replay``: no MAVLink)."""

    endpoints: tuple = ()
    endpoint_problems: dict = {}
    position_message = "GPS_INPUT"

    def __init__(self) -> None:
        self.system_status = None
        self.sensors_health = None

    def health_event(self, event: str, t_mono_ns: int | None = None, *, repeat: bool = False) -> None:
        pass

    def tick(self, t_mono_ns: int, est, time_boot_ms: int, hold_estimate: bool = False) -> list:
        return []


class NavSession:
    """Feed -> estimate -> publish -> record for one run (see the module docstring).

    Injected: ``nav`` and its ``feed`` (``NavigatorFeed``), ``bridge``, ``rec`` (None: no
    log), ``health`` (``HealthMonitor``), ``clock_ns``, ``t_start_ns``. Optional:
    ``summary`` (counts go there), ``notifier`` (READY/WATCHDOG/STATUS), ``truth`` (the
    simulated vehicle: ``truth_at``, ``utc_at``; records ``/sim/truth`` and scores the
    estimate), ``status_out`` (the status line), ``supervisors`` (name ->
    ``SourceSupervisor``, filled by whoever starts the sources), ``dropped`` (the queue's
    drop count), ``gps_gate`` (the GPS source's plausibility gate), ``nav_faults`` and
    ``source_events`` (deques other threads append to), ``gps_stale_s``, ``first_fix``
    (called with (fix, recv_ns) at the first fix with a position), ``calibration_missing``
    (the reason, announced at start), ``imu_expected`` (False: GPS pass-through only),
    ``wall_ns`` (the wall clock, only to notice a step: a fake one with a fake clock),
    ``truth_period_ns`` (``/sim/truth`` cadence; 0 with ``truth``: score only)."""

    def __init__(self, *, nav, feed, bridge, rec, health, clock_ns: Callable[[], int],
                 t_start_ns: int, summary: RunSummary | None = None, notifier=None,
                 truth=None, status_out=None, supervisors: dict | None = None,
                 dropped: Callable[[], int] = lambda: 0, gps_gate: Callable[[], object] = lambda: None,
                 nav_faults: collections.deque | None = None,
                 source_events: collections.deque | None = None,
                 gps_stale_s: float | None = None, first_fix=None,
                 calibration_missing: str | None = None, imu_expected: bool = True,
                 wall_ns: Callable[[], int] = time.time_ns,
                 truth_period_ns: int = TRUTH_PERIOD_NS) -> None:
        self.nav, self.feed, self.bridge, self.rec, self.health = nav, feed, bridge, rec, health
        self.clock_ns = clock_ns
        self.t_start = t_start_ns
        self.summary = summary if summary is not None else RunSummary()
        self.notifier = notifier if notifier is not None else NullNotifier()
        self.truth = truth
        self.status_out = status_out
        self.supervisors = supervisors if supervisors is not None else {}
        self.dropped = dropped
        self.gps_gate = gps_gate
        self.nav_faults = nav_faults if nav_faults is not None else collections.deque()
        self.source_events = source_events if source_events is not None else collections.deque()
        self.gps_stale_s = gps_stale_s
        self.first_fix = first_fix
        self.imu_expected = imu_expected
        self.wall_ns = wall_ns
        self.reopen_requested = False
        self.links = EndpointHealth()
        self.score = TruthScore() if truth is not None else None
        self.position_message = getattr(bridge, "position_message", "GPS_INPUT")
        self.fix_meta = FixMeta()
        self.last_est = None  # the latest estimate computed (for the status line)
        self.last_fix = None  # the latest fix with a position (GPS-only degraded mode)
        self.estimate_listeners: list[Callable] = []  # called with each estimate computed
        self._ready_sent = False
        self._steps_at_tick = 0  # feed.imu_steps at the last bridge tick
        self._last_step_ns: int | None = None  # when the navigator last took an IMU step
        self._held = False  # the last tick held the estimate messages for a fresher step
        self._to_record: list = []  # raw samples fed since the last tick: (write, sample, recv_ns)
        self._computed: list = []  # (estimate or None, when, from the navigator?)
        self._last_sent: dict[str, int] = {}
        self._log_dropped_seen = 0  # the log queue's drop count at the last health check
        self.summary.endpoints = [ep.name for ep in bridge.endpoints]

        s = self.scheduler = Scheduler()
        wd_usec = self.notifier.watchdog_usec
        if wd_usec:  # WATCHDOG=1 from this loop (not a side thread), at half the interval
            s.every("watchdog", wd_usec * 500, self._watchdog, first_ns=t_start_ns)
        if truth is not None and truth_period_ns:
            s.every("truth", truth_period_ns, self._record_truth, first_ns=t_start_ns,
                    catch_up=True)
        s.every("health", HEALTH_PERIOD_NS, self._check_health, first_ns=t_start_ns)
        s.every("events", 0, self._drain_events, first_ns=t_start_ns)
        s.every("status", STATUS_PERIOD_NS, self._status, first_ns=t_start_ns + STATUS_PERIOD_NS,
                catch_up=True)

        health.calibration_missing = calibration_missing is not None
        bridge.system_status = health.mav_state(t_start_ns, nav.status.phase, False)
        if calibration_missing is not None:
            log.warning("calibration missing: %s", calibration_missing)
            bridge.health_event("calibration_missing", t_start_ns)
            health.announced("calibration_missing", t_start_ns)
            if rec is not None:
                rec.write_log("warning", f"calibration missing: {calibration_missing}",
                              t_start_ns)

    # -- per sample ----------------------------------------------------------------------
    def on_sample(self, item, recv_ns: int) -> None:
        """One queue item (a sample, or a list of them: one IMU FIFO read) received at
        ``recv_ns``: counted, fed, health told; its records wait for the next tick."""
        s, feed, rec, health = self.summary, self.feed, self.rec, self.health
        n_imu = s.imu_samples
        to_record = self._to_record
        for x in item if type(item) is list else (item,):
            # Each raw sample is recorded in the order it was fed, before the estimate
            # computed from it (the file order is the call order, which replay follows);
            # the writes themselves wait until after the send.
            if type(x) is ImuSample:
                s.imu_samples += 1
                if not feed.feed(x):
                    s.imu_rejected += 1  # recorded, not fused: a clipped or stuck axis lies
                if rec:
                    to_record.append((rec.write_imu, x, recv_ns))
            elif type(x) is MagSample:
                s.mag_samples += 1
                feed.feed(x)
                if rec:
                    to_record.append((rec.write_mag, x, recv_ns))
            elif type(x) is GpsFix:
                s.gps_fixes += 1
                feed.feed(x)
                if rec:
                    to_record.append((rec.write_gps, x, recv_ns))
                if x.has_position and self.fix_meta.observe(x):
                    if self.last_fix is None and self.first_fix is not None:
                        self.first_fix(x, recv_ns)
                    self.last_fix = x
                    health.on_position_fix(recv_ns)
        if s.imu_samples != n_imu:
            health.on_imu(recv_ns)

    def record_param(self, key: str, value) -> None:
        """A live parameter the navigator now runs with: recorded in the order of the
        calls (after the samples fed before it, before the estimate computed after it),
        so ``companion replay`` applies it at the same point (``/params``)."""
        if self.rec:
            self._to_record.append((self.rec.write_param, {"key": key, "value": value},
                                    self.clock_ns()))

    def write_fed(self) -> None:
        """The raw samples fed since the last tick, into the log in the order fed."""
        for write, x, t_ns in self._to_record:
            write(x, t_ns)
        self._to_record.clear()

    # -- estimate --------------------------------------------------------------------------
    def estimate(self):
        """Called by the bridge only when a message carrying the estimate is due: the
        navigator's output is computed (and recorded, after the tick) at the rate it is
        sent; while the IMU is lost (or absent) the GPS is passed through."""
        health = self.health
        from_nav = health.imu_ok or self.last_fix is None
        if from_nav:
            est = self.nav.estimate()
            health.on_estimate(est)
        else:  # IMU lost or none: pass the GPS through, no attitude, no yaw; an accuracy
            # the receiver did not give is sent as unknown (a zero sigma: the bridge sets
            # its ignore bit), never a made-up one
            est = self.pass_through(self.clock_ns())
        self.last_est = est
        self._computed.append((est, self.clock_ns(), from_nav))
        for listener in self.estimate_listeners:
            listener(est)
        return est

    def pass_through(self, t_mono_ns: int):
        """The GPS-only estimate at ``t_mono_ns`` from the fixes fed so far (the degraded
        mode while the IMU is lost or absent). The choice of it is recorded with each state
        (``profile = "gps-only"``), and ``companion replay`` makes the same call there, so
        the pass-through is reproduced from the raw fixes, not copied."""
        if self.last_fix is None:
            return None
        return gps_only_estimate(self.last_fix, t_mono_ns, self.fix_meta, stale_s=self.gps_stale_s)

    def _record_computed(self) -> None:
        """The estimate of the tick just sent, in the log (before /mavlink/out, after the
        raw samples it came from: a replay makes the same call at this place)."""
        rec = self.rec
        est, t_ns, from_nav = self._computed.pop()
        if est is None:
            if rec and from_nav:
                rec.write_no_state(t_ns, self.nav.status.phase)
            return
        if rec:
            rec.write_state(est, t_ns)
        if self.score is not None:
            self.score.add(est, self.truth.truth_at(est.t_mono_ns),
                           self.nav.status.phase == "navigating")

    # -- per tick --------------------------------------------------------------------------
    def time_boot_ms(self, now_ns: int) -> int:
        return (now_ns - self.t_start) // 1_000_000

    def tick(self, now: int) -> list[tuple[str, dict]]:
        """Publish what is due at ``now``, record, run the timers; the messages sent."""
        s, feed = self.summary, self.feed
        fresh = feed.imu_steps != self._steps_at_tick
        self._steps_at_tick = feed.imu_steps
        if fresh:
            self._last_step_ns = now
        # between IMU reads, estimate messages wait for the next (fresher) step
        hold = (not fresh and self._last_step_ns is not None
                and now - self._last_step_ns < HOLD_FOR_IMU_MAX_NS)
        self._held = hold
        if (not self._ready_sent and (not self.imu_expected or s.imu_samples > 0)
                and s.gps_fixes > 0):
            self._ready_sent = True
            self.notifier.ready("sensors delivering; calibrating")
        sent = self.bridge.tick(now, self.estimate, self.time_boot_ms(now), hold_estimate=hold)
        self.write_fed()
        if self._computed:
            self._record_computed()
        rec = self.rec
        for name, fields in sent:
            s.sent[name] = s.sent.get(name, 0) + 1
            if rec:
                rec.write_mavlink(name, fields, now)
        self.scheduler.run_due(now)
        return sent

    def next_wake_ns(self, now: int) -> int | None:
        """When the next tick has something to do, without a new sample: the earliest of
        the timers (health, status, watchdog, truth) and the bridge's due time. Estimate
        messages held for a fresher IMU step stay due: for them the wake is the hold's end
        (``HOLD_FOR_IMU_MAX_NS``), not now (a sample wakes the loop before that)."""
        due = [t.next_ns for t in self.scheduler.tasks.values() if t.period_ns > 0]
        next_due = getattr(self.bridge, "next_due_ns", None)
        b = next_due() if next_due is not None else None
        if b is not None:
            if b <= now and self._held and self._last_step_ns is not None:
                b = max(b, self._last_step_ns + HOLD_FOR_IMU_MAX_NS)
            due.append(b)
        return min(due) if due else None

    def failed_sources(self) -> list[str]:
        """Sources whose supervisor gave up (the service needs a restart)."""
        return [n for n, sup in self.supervisors.items() if sup.state.failed]

    def _watchdog(self, now: int):
        # a source that gave up: no more WATCHDOG=1, so that systemd restarts us
        if self.failed_sources():
            return False
        self.notifier.watchdog()
        return True

    def _record_truth(self, now: int) -> None:
        truth = self.truth.truth_at(now)
        if self.rec:
            self.rec.write_truth(truth_record(self.truth, truth, now, self.time_boot_ms(now)), now)

    def _check_health(self, now: int) -> None:
        nav, health, bridge, rec = self.nav, self.health, self.bridge, self.rec
        nav_health = getattr(nav, "health", None)
        wall_ns = self.wall_ns()  # (only to notice a wall-clock step)
        dropped_total = 0 if rec is None else getattr(rec, "dropped_total", 0)
        for event in health.check(
            now,
            mag_disturbed=bool(getattr(nav_health, "mag_disturbed", False)),
            logging_ok=rec is None or not rec.failed,
            filter_resets=nav.status.resets,
            wall_ns=wall_ns,
            mag_inconsistent=bool(getattr(nav_health, "mag_inconsistent", False)),
            counters=nav_event_counters(nav_health),
            # dropping now, or dropped since the last check (a short stall)
            log_dropping=rec is not None and (
                getattr(rec, "dropping", False) or dropped_total != self._log_dropped_seen),
        ):
            self.report_event(event, now)
            if event == "clock_stepped" and rec is not None:  # noted, not applied
                rec.note_clock_step(wall_ns, now, round(health.last_clock_step_s * 1e9))
        self._log_dropped_seen = dropped_total
        for name, reason in self.links.update(bridge.endpoint_problems):
            self._report_endpoint(name, reason, now)
        self._health_to_mavlink(now)

    def _drain_events(self, now: int) -> None:
        """Every tick: the test hooks' navigator faults, the supervisors' source events,
        a requested log reopen (SIGHUP)."""
        while self.nav_faults:
            self._apply_nav_fault(self.nav_faults.popleft(), now)
        while self.source_events:
            kind, name = self.source_events.popleft()
            self.report_event(f"{name}_source_{kind}", now)
        if self.reopen_requested and self.rec is not None:
            self.reopen_requested = False
            self.rec.reopen()  # the writer thread closes this file, opens the next

    def _status(self, now: int) -> None:
        rec = self.rec
        if rec is not None:
            hrec = self.health_record()
            live = getattr(rec, "live", None)
            if live is not None:
                hrec["sources"]["live_dropped"] = live.dropped_total
            rec.write_health(hrec, now)
            rec.flush()  # a quiet second still reaches the disk
        line = self.status_line(now)
        self._last_sent = dict(self.summary.sent)
        if self.status_out is not None:
            self.status_out(line)
        self.notifier.status(line)

    # -- reports ---------------------------------------------------------------------------
    def report_event(self, event: str, now_ns: int) -> None:
        from mavlink_bridge.link import HEALTH_TEXTS

        rec = self.rec
        text = HEALTH_TEXTS[event][0]
        log.warning("health: %s", text)
        self.bridge.health_event(event, now_ns)
        if rec is not None:
            rec.write_log("warning", text, now_ns)
        if event == "logging_stopped" and rec is not None:
            log.error("logging stopped: %s; navigation and MAVLink go on", rec.failure_reason)

    def _report_endpoint(self, name: str, reason: str | None, now_ns: int) -> None:
        """An endpoint went down (or down for another reason), or works again: a warning
        on stderr and in /log; it is retried with backoff meanwhile."""
        if reason is None:
            level, text = "info", f"MAVLink endpoint {name}: up"
            log.info(text)
        else:
            level, text = "warning", f"MAVLink endpoint {name}: {reason} (retrying)"
            log.warning(text)
        if self.rec is not None:
            self.rec.write_log(level, text, now_ns)

    def _health_to_mavlink(self, now_ns: int) -> None:
        """After each health check: HEARTBEAT system_status and SYS_STATUS health from the
        monitor, and the conditions that last announced again every REANNOUNCE_S
        (``companion.health``), past the STATUSTEXT de-duplication."""
        from mavlink_bridge.link import HEALTH_TEXTS

        nav, health, bridge, rec = self.nav, self.health, self.bridge, self.rec
        phase = nav.status.phase
        bridge.system_status = health.mav_state(now_ns, phase, phase == "navigating")
        bridge.sensors_health = health.sensor_health()
        for event in health.reannounce(now_ns):
            bridge.health_event(event, now_ns, repeat=True)
            if rec is not None:
                rec.write_log("warning", f"{HEALTH_TEXTS[event][0]} (still)", now_ns)

    def _apply_nav_fault(self, kind: str, now_ns: int) -> None:
        from drivers.sim.faults import NAV_FAULTS

        deg = NAV_FAULTS[kind]
        self.nav.perturb_yaw(math.radians(deg))
        text = f"fault injected (test hook): navigator yaw rotated by {deg:+.0f} deg"
        log.warning(text)
        if self.rec is not None:
            self.rec.write_log("warning", text, now_ns)

    def health_record(self) -> dict:
        nav, health, s = self.nav, self.health, self.summary
        rec = self.rec
        flags = getattr(nav, "health", None)
        gate = self.gps_gate()  # the drivers' plausibility gate
        log_dropped = 0 if rec is None else getattr(rec, "dropped_total", 0)
        sources = {"imu_ok": health.imu_ok, "gps_ok": health.gps_ok,
                   "mag_disturbed": health.mag_disturbed, "logging_ok": health.logging_ok,
                   "imu_expected": health.imu_expected, "log_dropped": int(log_dropped)}
        sources["restarts"] = {n: sup.state.restarts for n, sup in self.supervisors.items()}
        sources["failed"] = self.failed_sources()
        # MAVLink endpoints: all working, else name -> why not
        sources["mavlink_ok"] = self.links.ok
        sources["mavlink_down"] = dict(self.links.problems)
        return {
            "status": dataclasses.asdict(nav.status),
            "flags": None if flags is None else dataclasses.asdict(flags),
            "sources": sources,
            "gps_gate": None if gate is None else {
                "passed": gate.passed, "lowered_to_2d": gate.lowered_to_2d,
                "rejected": dict(sorted(gate.rejected.items()))},
            # the counters of the daemon's summary, so `companion review` reports the same
            "daemon": {"dropped_samples": self.dropped(), "imu_samples": s.imu_samples,
                       "imu_rejected": s.imu_rejected},
        }

    def status_line(self, now: int) -> str:
        s, est, nav = self.summary, self.last_est, self.nav
        truth_err = None if self.score is None else self.score.last
        pos_msg = self.position_message
        last_sent = self._last_sent
        rate = {k: s.sent.get(k, 0) - last_sent.get(k, 0) for k in (pos_msg, "ATTITUDE", "HEARTBEAT")}
        parts = [f"t={(now - self.t_start) / 1e9:5.1f}s", f"nav={nav.status.phase}",
                 self.health.summary()]
        for name in self.failed_sources():  # the STATUS line says why systemd will restart us
            st = self.supervisors[name].state
            parts.append(f"{name}=FAILED(after {st.restarts} restarts: {st.last_error[:60]})")
        if not self.links.ok:
            parts.append(self.links.summary())
        if est is not None:
            fix = GpsFixType(est.fix_type).name if est.fix_type in GpsFixType._value2member_map_ else est.fix_type
            parts.append(f"fix={fix}")
            parts.append(f"sats={est.satellites if est.satellites is not None else '-'}")
        else:
            parts.append("fix=-")
        parts.append(f"{pos_msg}={rate[pos_msg]}Hz ATT={rate['ATTITUDE']}Hz HB={rate['HEARTBEAT']}Hz")
        if est is not None:
            att = (f"{math.degrees(est.roll_rad):+5.1f}/{math.degrees(est.pitch_rad):+5.1f}/"
                   f"{math.degrees(est.yaw_rad):+6.1f}deg" if est.attitude_valid else "-")
            parts.append(f"pos={est.lat_deg:.7f},{est.lon_deg:.7f} att={att}")
            if truth_err is not None:
                parts.append(f"err pos={truth_err[0]:.2f}m att={truth_err[1]:.2f}deg")
        dropped = self.dropped()
        if dropped:
            parts.append(f"dropped={dropped}")
        return " ".join(parts)

    def summary_text(self) -> str:
        s = self.summary
        sent = ", ".join(f"{k} {v}" for k, v in sorted(s.sent.items())) or "nothing"
        text = (f"summary: {s.duration_s:.1f} s, phase {s.nav_phase}, imu {s.imu_samples} "
                f"({s.imu_rejected} not fused), mag {s.mag_samples}, gps {s.gps_fixes}, "
                f"dropped {s.dropped_samples}; sent {sent}")
        if s.log_dropped:
            text += f"; log records dropped {s.log_dropped} (disk too slow)"
        for name, (reason, _) in s.endpoint_problems.items():
            text += f"; MAVLink endpoint {name} down: {reason}"
        return text

    # -- the end ---------------------------------------------------------------------------
    def finish(self) -> RunSummary:
        """After the sources stopped: what was fed but not written, the summary (also in
        the log), the endpoints and the log closed. Returns the summary."""
        s, rec, bridge, score = self.summary, self.rec, self.bridge, self.score
        self.write_fed()  # fed but not yet written (an exception in between)
        s.duration_s = (self.clock_ns() - self.t_start) / 1e9
        s.dropped_samples = self.dropped()
        s.nav_phase = self.nav.status.phase
        s.endpoint_problems = {ep.name: (ep.problem, ep.stats.open_errors)
                               for ep in bridge.endpoints if ep.problem is not None}
        if score is not None and score.n:
            s.rms_pos_err_m = math.sqrt(score.pos_err_sq / score.n)
            s.max_pos_err_m = score.max_pos_m
            s.max_att_err_deg = score.max_att_deg
            s.rms_att_err_deg = math.sqrt(score.att_err_sq / max(1, score.n_att))
        for ep in bridge.endpoints:
            ep.close()
        self.closed = None
        if rec is not None:
            s.log_dropped = getattr(rec, "dropped_total", 0)
            rec.write_log("info", self.summary_text(), self.clock_ns())  # the run's summary, in the log too
            closed = self.closed = rec.close()  # drains the queue (bounded: companion.sink)
            if closed is not None:
                s.log_path = Path(closed["path"])
                if closed["complete"]:
                    s.log_counts = dict(closed["counts"])
                else:  # a failed write: count what is really on disk
                    from companion.recorder import read_mcap_counts

                    s.log_counts = read_mcap_counts(s.log_path)
        return s


__all__ = ["HEALTH_PERIOD_NS", "HOLD_FOR_IMU_MAX_NS", "NavSession", "NoBridge", "NullNotifier",
           "PassThroughEstimate", "RunSummary", "STATUS_PERIOD_NS", "Scheduler",
           "TRUTH_PERIOD_NS", "TruthScore", "gps_only_estimate", "truth_record"]
