"""The one place where drivers, fusion, the MAVLink bridge and the recorder are wired.

Threads: one per sensor source (the driver's own ``run`` loop) pushing typed samples into
one queue (the IMU driver: one list per FIFO read); the fusion loop (the caller's thread)
drains it in arrival order, feeds the navigator (``NavigatorFeed``: IMU samples integrated
to ``fusion.update_rate_hz``), ticks the bridge, then records everything (in the order fed,
so replay makes the same calls): recording only queues each record for the log's writer
thread and the live view's (``companion.sink``), so the loop never waits for the disk or
a viewer. The IMU driver
reads its FIFO just after each group's last sample, so the estimate sent is at most about
a read's margin older than the newest sample; a message carrying the estimate that falls
due between reads waits for the next one (``HOLD_FOR_IMU_MAX_NS``) rather than going out
with an older estimate. The simulated vehicle, when used, is
just another set of devices: an smbus2-shaped bus and a pseudo-terminal that the same
drivers open.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from companion import __version__
from companion.config import Config
from companion.health import EndpointHealth, HealthMonitor
from drivers.gps_time import utc_to_gps_week_ms
from drivers.samples import GpsFix, GpsFixType, ImuFlags, ImuSample, MagSample
from fusion.frames import mounting_matrix
from fusion.estimate import NavEstimate
from fusion.gps_input import FixMeta, estimate_from_fix, gps_velocity_ned
from fusion.imu_integrator import ImuIntegrator, group_size

log = logging.getLogger("companion")

QUEUE_MAX_SAMPLES = 20_000  # items (a sample, or an IMU FIFO read): the loop never falls that far behind
LOOP_WAIT_S = 0.01  # longest wait for a sample before the loop ticks the bridge anyway
HOLD_FOR_IMU_MAX_NS = 25_000_000  # estimate messages wait at most this for a fresh IMU step
STATUS_PERIOD_NS = 1_000_000_000
TRUTH_PERIOD_NS = 50_000_000
HEALTH_PERIOD_NS = 100_000_000  # staleness checked at 10 Hz
UNTRUSTED_IMU_FLAGS = ImuFlags.ACCEL_SATURATED | ImuFlags.GYRO_SATURATED | ImuFlags.STUCK_AXIS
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
CONFIG_METADATA = "companion.config"  # MCAP metadata: the run's configuration (for replay)
CALIBRATION_METADATA = "companion.calibration"  # the installation calibration in force  # simulator truth recorded at 20 Hz (demo only)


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


def make_navigator(cfg: Config):
    """The navigator of ``cfg.fusion.profile`` with the configured settings."""
    f = cfg.fusion
    if f.profile == "robust":
        from fusion.robust import RobustNavigator, RobustSettings

        return RobustNavigator(
            RobustSettings(calibration_s=f.calibration_s, declination_deg=f.declination_deg,
                           gps_latency_s=f.gps_latency_s,
                           heading_valid_max_std_rad=math.radians(f.heading_max_std_deg))
        )
    from fusion.navigator import PaperNavigator, PaperSettings

    return PaperNavigator(
        PaperSettings(calibration_s=f.calibration_s, declination_deg=f.declination_deg)
    )


def untrusted(sample: ImuSample) -> bool:
    """Flagged saturated or stuck: recorded, never fused (tested for zero first: an
    ``enum.Flag`` ``&`` costs microseconds on the hot path)."""
    return bool(sample.flags) and bool(sample.flags & UNTRUSTED_IMU_FLAGS)


def feed_sample(nav, maps, item) -> bool:
    """One sample into the navigator, in body axes through ``maps`` (``sensor_to_body_maps``);
    False for an IMU sample flagged untrusted (saturated or stuck), which is not fused.
    ``NavigatorFeed`` (the daemon's and ``companion replay``'s way in) uses this for
    every sample it does not integrate."""
    (acc_A, acc_c), (gyr_A, gyr_c), (mag_A, mag_c) = maps
    if isinstance(item, ImuSample):
        if untrusted(item):
            return False
        nav.on_imu(item.t_mono_ns, acc_A @ np.asarray(item.accel_m_s2) - acc_c,
                   gyr_A @ np.asarray(item.gyro_rad_s) - gyr_c)
    elif isinstance(item, MagSample):
        nav.on_mag(item.t_mono_ns, mag_A @ np.asarray(item.mag_ut) - mag_c)
    elif isinstance(item, GpsFix):
        nav.on_gps(item)
    return True


class NavigatorFeed:
    """Raw samples into the navigator, the one way the daemon and ``companion replay`` do
    it: untrusted IMU samples (saturated, stuck) dropped; IMU samples integrated in
    seq-aligned groups of ``group_size(imu rate, fusion.update_rate_hz)`` into one step
    each (``fusion.imu_integrator``; a group of one passes through unchanged); the
    installation maps (``sensor_to_body_maps``) applied once per step (they are affine,
    so mapping the group mean is mapping each sample)."""

    def __init__(self, nav, maps, group_n: int = 1, sample_period_s: float = 0.01) -> None:
        self.nav = nav
        self.maps = maps
        self.integrator = ImuIntegrator(group_n, sample_period_s)
        self.imu_steps = 0  # navigator IMU steps taken

    @classmethod
    def for_config(cls, nav, maps, cfg: Config) -> "NavigatorFeed":
        rate = cfg.imu.sample_rate_hz
        return cls(nav, maps, group_size(rate, cfg.fusion.update_rate_hz), 1.0 / rate)

    def feed(self, item) -> bool:
        """False for an IMU sample flagged untrusted, which is not fused."""
        if type(item) is not ImuSample or self.integrator.n == 1:
            ok = feed_sample(self.nav, self.maps, item)
            if ok and type(item) is ImuSample:
                self.imu_steps += 1
            return ok
        if untrusted(item):
            return False
        flags = item.flags
        steps = self.integrator.add(item.t_mono_ns, item.accel_m_s2, item.gyro_rad_s, item.seq,
                                    bool(flags and flags & ImuFlags.TIMESTAMP_RESYNC))
        if steps:
            (acc_A, acc_c), (gyr_A, gyr_c), _ = self.maps
            on_imu = self.nav.on_imu
            for t_ns, acc, gyr in steps:
                on_imu(t_ns, acc_A @ np.array(acc) - acc_c, gyr_A @ np.array(gyr) - gyr_c)
            self.imu_steps += len(steps)
        return True


def load_calibration(path: str):
    """(CalibrationSet or None, reason it is missing or None). Never raises: a missing or
    bad file means running uncalibrated, which the daemon reports."""
    import json as _json

    from fusion.calibration_fit import CalibrationSet

    if not path:
        return None, "no calibration file configured"
    try:
        with open(path, encoding="utf-8") as f:
            return CalibrationSet.from_dict(_json.load(f)), None
    except FileNotFoundError:
        return None, f"{path} does not exist (run `companion calibrate imu` and `mag`)"
    except (OSError, ValueError) as exc:
        return None, f"{path}: {exc}"


def sensor_to_body_maps(mount: np.ndarray, cal):
    """Affine maps (A, c) with ``body = A @ sensor - c`` for accel, gyro and mag: the
    installation calibration (sensor axes) then the mounting rotation, folded into one
    matrix each so the hot path does one product per vector. The gyro bias is left to the
    at-rest calibration at every start (it drifts with temperature)."""
    zero = np.zeros(3)
    if cal is None:
        return (mount, zero), (mount, zero), (mount, zero)
    acc_A = mount @ np.linalg.inv(np.asarray(cal.accel_T, float))
    mag_A = mount @ np.asarray(cal.mag_soft_iron, float)
    return ((acc_A, acc_A @ np.asarray(cal.accel_bias_m_s2, float)), (mount, zero),
            (mag_A, mag_A @ np.asarray(cal.mag_hard_iron_ut, float)))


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


class Daemon:
    """Drivers -> fusion -> bridge + recorder, for a duration or until stopped."""

    def __init__(
        self,
        cfg: Config,
        *,
        sim_vehicle=None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        status_out=None,
        notifier=None,
    ):
        self.cfg = cfg
        self.sim = sim_vehicle
        self.clock_ns = clock_ns
        self.status_out = status_out
        self.stop_event = threading.Event()
        self.reopen_requested = False  # SIGHUP: start a new log file from the loop
        self._nav_faults: collections.deque = collections.deque()  # test hook (demo --fault)
        self.supervisors: dict = {}  # source name -> companion.supervisor.SourceSupervisor
        self._source_events: collections.deque = collections.deque()  # (kind, name), from threads
        self.log_sink = None  # the log's SinkThread (companion.sink), once running
        self.live_problem: str | None = None  # why the configured live view is not running
        # Sources append, the fusion loop pops: deque.append/popleft are atomic, and the
        # event wakes the loop (cleared before each drain, so no wake-up is lost). Cheaper
        # than queue.Queue's lock + condition per item at 1 kHz.
        self.queue: collections.deque = collections.deque()
        self._arrived = threading.Event()
        self.dropped = 0
        self._threads: list[threading.Thread] = []
        self._gps_source = None
        self.calibration, self.calibration_error = load_calibration(cfg.fusion.calibration_file)
        self._maps = sensor_to_body_maps(mounting_matrix(cfg.imu.mounting), self.calibration)
        self.summary = RunSummary()
        self.position_message = "GPS_INPUT"  # the profile's position message (status line)
        if notifier is None:
            from companion.sdnotify import Notifier

            notifier = Notifier()
        self.notifier = notifier

    # -- construction -------------------------------------------------------------------
    def _make_imu(self):
        """The IMU source of ``imu.backend`` (None for "none"), on the simulated vehicle's
        I2C bus for "sim" (the other part may be real: bench-testing one sensor)."""
        icfg = self.cfg.imu
        if icfg.backend == "none":
            return None
        if icfg.backend == "iio":
            from drivers.iio import SYSFS_IIO_DEVICES, IioMpu9150Source

            dev = icfg.iio_device or None
            return IioMpu9150Source(
                device_dir=dev,
                dev_node=icfg.iio_dev_node or None,
                # the ak8975 is its own IIO device beside the MPU's
                sysfs_root=os.path.dirname(os.path.normpath(dev)) if dev else SYSFS_IIO_DEVICES,
                sampling_frequency_hz=round(icfg.sample_rate_hz),
                mag_rate_hz=icfg.mag_rate_hz,
                clock_ns=self.clock_ns,
            )
        from drivers.mpu9150 import Mpu9150Config, Mpu9150Driver

        if icfg.backend == "sim":
            bus = self._sim_for("imu.backend").i2c_bus
        else:
            from companion.preflight import open_i2c_bus

            bus = open_i2c_bus(icfg.bus)  # ConfigError("imu.bus") when it is no I2C adapter
        dcfg = Mpu9150Config(
            address=icfg.address,
            accel_range_g=icfg.accel_range_g,
            gyro_range_dps=icfg.gyro_range_dps,
            dlpf_cfg=icfg.dlpf_cfg,
            sample_rate_hz=icfg.sample_rate_hz,
            mag_rate_hz=icfg.mag_rate_hz,
            # read the FIFO just after each integration group's last sample
            read_batch_samples=group_size(icfg.sample_rate_hz, self.cfg.fusion.update_rate_hz),
        )
        return Mpu9150Driver(bus, dcfg, clock_ns=self.clock_ns)

    def _sim_for(self, key: str):
        if self.sim is None:
            from companion.config import ConfigError

            raise ConfigError(key, '"sim" needs the simulated vehicle (companion run makes it)')
        return self.sim

    def _make_gps(self):
        """The GPS source of ``gps.backend``; each runs in ``drivers.source.run_source``,
        whose plausibility gate every fix passes."""
        g = self.cfg.gps
        latency = self.cfg.fusion.gps_latency_s
        if g.backend == "gpsd":
            from drivers.gpsd_client import GpsdSource

            return GpsdSource(g.gpsd_host, g.gpsd_port, clock_ns=self.clock_ns,
                              device=g.gpsd_device or None, latency_s=latency)
        if g.backend == "dronecan":
            from drivers.dronecan_gnss import DroneCanGnssSource

            return DroneCanGnssSource(g.can_channel, interface=g.can_interface,
                                      clock_ns=self.clock_ns, bitrate=g.can_bitrate,
                                      source_node_id=g.can_source_node or None, latency_s=latency)
        from drivers.gps_serial import GpsSerialSource

        if g.backend == "sim":
            sim = self._sim_for("gps.backend")
            port = sim.gps_link_path or sim.gps_port_path
        else:
            port = g.port
        return GpsSerialSource(port, baudrate=g.baudrate, clock_ns=self.clock_ns, protocol=g.protocol,
                               ubx_rate_hz=g.ubx_rate_hz or None, latency_s=latency)

    def _make_bridge(self):
        from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint, SigningConfig

        m = self.cfg.mavlink
        src = {"source_system": m.system_id if isinstance(m.system_id, int) else 1,
               "source_component": m.component_id}
        eps = [
            MavlinkEndpoint.from_config(ep, **src) if isinstance(ep, dict) else MavlinkEndpoint(ep, **src)
            for ep in m.endpoints
        ]
        signing = None
        if m.signing_key:
            from mavlink_bridge.signing import load_signing_key

            signing = SigningConfig(load_signing_key(m.signing_key), require_signed=m.require_signed,
                                    state_path=m.signing_state)
        return MavlinkBridge(
            eps,
            gps_id=m.gps_id,
            attitude_rate_hz=m.attitude_rate_hz,
            gps_input_rate_hz=m.gps_input_rate_hz,
            heartbeat_rate_hz=m.heartbeat_rate_hz,
            profile=m.profile,
            system_id=m.system_id,
            vehicle_type=m.vehicle_type,
            signing=signing,
            aux_global_position_id=m.px4_aux_global_position_id,
        )

    def _make_recorder(self):
        """The sinks (``companion.sink``): the MCAP log and the live view, each on its own
        thread behind a bounded queue; None when neither is configured."""
        from companion.sink import Sinks, SinkThread

        log_sink = live_sink = None
        if self.cfg.log.enabled:
            log_sink = SinkThread(self._make_log_file(), name="log-writer",
                                  max_records=self.cfg.log.queue_max_records,
                                  clock_ns=self.clock_ns)
        if self.cfg.live.port:
            from companion.live import LIVE_QUEUE_MAX_RECORDS, LiveUnavailable, start_live

            try:
                live = start_live(self.cfg.live, clock_anchor=self._clock_anchor())
            except LiveUnavailable as exc:  # navigation never depends on it
                self.live_problem = f"live view off: {exc}"
                log.error("%s", self.live_problem)
            else:
                live_sink = SinkThread(live, name="live-view", max_records=LIVE_QUEUE_MAX_RECORDS,
                                       gap_records=False, clock_ns=self.clock_ns)
        self.log_sink = log_sink
        if log_sink is None and live_sink is None:
            return None
        return Sinks(log_sink, live_sink)

    def _clock_anchor(self) -> tuple[int, int]:
        """(wall, monotonic) read together: the log's UTC = monotonic + wall - monotonic."""
        return time.time_ns(), self.clock_ns()

    def _log_io_hook(self) -> None:
        sink = self.log_sink
        if sink is not None:
            sink.io_hook()

    def _make_log_file(self):
        from companion.recorder import RotatingRecorder

        lc = self.cfg.log
        d = Path(lc.dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # navigation goes on without a log; the health check says so
            log.error("cannot create log directory %s: %s", d, exc)
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        return RotatingRecorder(d, f"companion-{stamp}", max_bytes=lc.max_bytes,
                                max_duration_s=lc.max_duration_s, clock=self._clock_anchor,
                                io_hook=self._log_io_hook)

    # -- plumbing -----------------------------------------------------------------------
    def _emit(self, sample) -> None:
        """One sample, or a list of them (one IMU FIFO read)."""
        if len(self.queue) >= QUEUE_MAX_SAMPLES:
            self.dropped += len(sample) if type(sample) is list else 1
            return
        self.queue.append(sample)
        self._arrived.set()

    def _start_source(self, name: str, source, **run_kw) -> None:
        """The source's ``run`` on its own thread, supervised (``companion.supervisor``):
        restarted with backoff after an unexpected exception, given up after repeated
        ones (then the watchdog is no longer fed)."""
        from companion.supervisor import SourceSupervisor, supervise

        sup = self.supervisors[name] = SourceSupervisor(name)

        def target():
            supervise(name, lambda: source.run(self.stop_event, self._emit, **run_kw),
                      self.stop_event, self.clock_ns, sup,
                      on_event=lambda kind, st: self._source_events.append((kind, st.name)),
                      cleanup=getattr(source, "close", None))

        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self.stop_event.set()

    def failed_sources(self) -> list[str]:
        """Sources whose supervisor gave up (the service needs a restart)."""
        return [n for n, sup in self.supervisors.items() if sup.state.failed]

    def request_reopen(self) -> None:
        """Signal-safe: the fusion loop closes the current log and opens the next."""
        self.reopen_requested = True

    # -- the loop -----------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> RunSummary:
        imu = self._make_imu()  # None: imu.backend = "none" (GPS pass-through)
        if imu is not None:
            imu.open()
        gps = self._gps_source = self._make_gps()
        nav = make_navigator(self.cfg)
        bridge = self._make_bridge()
        self.position_message = bridge.position_message  # the status line counts it
        rec = self._make_recorder()
        if rec is not None:
            rec.write_metadata(CONFIG_METADATA, {
                "config_json": json.dumps(dataclasses.asdict(self.cfg), sort_keys=True),
                "companion_version": __version__,
            })
            rec.write_metadata(CALIBRATION_METADATA, {
                "calibration_json": "" if self.calibration is None else json.dumps(
                    self.calibration.to_dict(), sort_keys=True),
                "missing_reason": self.calibration_error or "",
            })
        self.summary.log_path = rec.final_path if rec is not None else None
        if rec is not None and self.live_problem:
            rec.write_log("error", self.live_problem, self.clock_ns())

        t_start = self.clock_ns()
        t_end = None if duration_s is None else t_start + int(duration_s * 1e9)
        if imu is not None:
            self._start_source("imu", imu, batch=True)
        self._start_source("gps", gps)

        next_status = t_start + STATUS_PERIOD_NS
        notifier = self.notifier
        ready_sent = False
        # WATCHDOG=1 from this loop (not a side thread), at half the configured interval.
        wd_period_ns = notifier.watchdog_usec * 500 if notifier.watchdog_usec else 0
        next_wd = t_start
        next_truth = t_start
        last_sent: dict[str, int] = {}
        s = self.summary
        score = TruthScore() if self.sim is not None else None
        hcfg = self.cfg.health
        health = self.health = HealthMonitor(hcfg.imu_stale_s, hcfg.gps_stale_s, t_start,
                                             imu_expected=imu is not None)
        links = self.links = EndpointHealth()
        s.endpoints = [ep.name for ep in bridge.endpoints]
        next_health = t_start
        health.calibration_missing = self.calibration is None
        bridge.system_status = health.mav_state(t_start, nav.status.phase, False)
        log_dropped_seen = 0  # the log queue's drop count at the last health check
        if self.calibration is None:
            log.warning("calibration missing: %s", self.calibration_error)
            bridge.health_event("calibration_missing", t_start)
            health.announced("calibration_missing", t_start)
            if rec is not None:
                rec.write_log("warning", f"calibration missing: {self.calibration_error}", t_start)
        last_est: list = [None]  # the latest estimate computed (for the status line)
        last_fix: list = [None]  # the latest fix with a position (GPS-only degraded mode)
        fix_meta = FixMeta()
        feed = NavigatorFeed.for_config(nav, self._maps, self.cfg)
        steps_at_tick = 0  # feed.imu_steps at the last bridge tick
        to_record: list = []  # raw samples fed since the last tick: (write, sample, recv_ns)

        def write_fed():
            """The raw samples fed since the last tick, into the log in the order fed."""
            for write, x, t_ns in to_record:
                write(x, t_ns)
            to_record.clear()
        last_step_ns: int | None = None  # when the navigator last took an IMU step

        computed: list = []  # (estimate or None, when, from the navigator?): recorded after the tick

        def estimate():
            """Called by the bridge only when a message carrying the estimate is due: the
            navigator's output is computed (and recorded, after the tick) at the rate it
            is sent."""
            from_nav = health.imu_ok or last_fix[0] is None
            if from_nav:
                est = nav.estimate()
                health.on_estimate(est)
            else:  # IMU lost or none: pass the GPS through, no attitude, no yaw; an
                # accuracy the receiver did not give is sent as unknown (a zero sigma: the
                # bridge sets its ignore bit), never a made-up one
                est = gps_only_estimate(last_fix[0], self.clock_ns(), fix_meta,
                                        stale_s=hcfg.gps_stale_s)
            last_est[0] = est
            computed.append((est, self.clock_ns(), from_nav))
            return est

        def record_computed():
            """The estimate of the tick just sent, in the log (before /mavlink/out, after
            the raw samples it came from: a replay makes the same call at this place)."""
            est, t_ns, from_nav = computed.pop()
            if est is None:
                if rec and from_nav:
                    rec.write_no_state(t_ns, nav.status.phase)
                return
            if rec:
                rec.write_state(est, t_ns)
            if score is not None:
                score.add(est, self.sim.truth_at(est.t_mono_ns), nav.status.phase == "navigating")
        try:
            while not self.stop_event.is_set():
                now = self.clock_ns()
                if t_end is not None and now >= t_end:
                    break
                pending = self.queue
                if not pending:
                    self._arrived.wait(LOOP_WAIT_S)
                self._arrived.clear()  # before draining: a later arrival sets it again
                while pending:
                    item = pending.popleft()
                    recv_ns = self.clock_ns()
                    n_imu = s.imu_samples
                    for x in item if type(item) is list else (item,):
                        # Each raw sample is recorded in the order it was fed, before the
                        # estimate computed from it (the file order is the call order, which
                        # replay follows); the writes themselves wait until after the send.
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
                            if x.has_position and fix_meta.observe(x):
                                if last_fix[0] is None:
                                    self._first_fix(x, nav, rec, recv_ns)
                                last_fix[0] = x
                                health.on_position_fix(recv_ns)
                    if s.imu_samples != n_imu:
                        health.on_imu(recv_ns)

                now = self.clock_ns()
                fresh = feed.imu_steps != steps_at_tick
                steps_at_tick = feed.imu_steps
                if fresh:
                    last_step_ns = now
                # between IMU reads, estimate messages wait for the next (fresher) step
                hold = (not fresh and last_step_ns is not None
                        and now - last_step_ns < HOLD_FOR_IMU_MAX_NS)
                if not ready_sent and (imu is None or s.imu_samples > 0) and s.gps_fixes > 0:
                    ready_sent = True
                    notifier.ready("sensors delivering; calibrating")
                # a source that gave up: no more WATCHDOG=1, so that systemd restarts us
                if wd_period_ns and now >= next_wd and not self.failed_sources():
                    next_wd = now + wd_period_ns
                    notifier.watchdog()
                time_boot_ms = (now - t_start) // 1_000_000
                sent = bridge.tick(now, estimate, time_boot_ms, hold_estimate=hold)
                write_fed()
                if computed:
                    record_computed()
                for name, fields in sent:
                    s.sent[name] = s.sent.get(name, 0) + 1
                    if rec:
                        rec.write_mavlink(name, fields, now)

                if self.sim is not None and now >= next_truth:
                    next_truth += TRUTH_PERIOD_NS
                    truth = self.sim.truth_at(now)
                    if rec:
                        rec.write_truth(self._truth_record(truth, now, time_boot_ms), now)

                if now >= next_health:
                    next_health = now + HEALTH_PERIOD_NS
                    nav_health = getattr(nav, "health", None)
                    wall_ns = time.time_ns()  # (only to notice a wall-clock step)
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
                            rec.dropping or rec.dropped_total != log_dropped_seen),
                    ):
                        self._report_event(event, now, bridge, rec)
                        if event == "clock_stepped" and rec is not None:  # noted, not applied
                            rec.note_clock_step(wall_ns, now,
                                                round(health.last_clock_step_s * 1e9))
                    log_dropped_seen = 0 if rec is None else rec.dropped_total
                    for name, reason in links.update(bridge.endpoint_problems):
                        self._report_endpoint(name, reason, now, rec)
                    self._health_to_mavlink(now, nav, health, bridge, rec)

                while self._nav_faults:
                    self._apply_nav_fault(self._nav_faults.popleft(), nav, rec, now)
                while self._source_events:
                    kind, name = self._source_events.popleft()
                    self._report_event(f"{name}_source_{kind}", now, bridge, rec)

                if self.reopen_requested and rec is not None:
                    self.reopen_requested = False
                    rec.reopen()  # the writer thread closes this file, opens the next

                if now >= next_status:
                    next_status += STATUS_PERIOD_NS
                    if rec is not None:
                        hrec = self._health_record(nav, health, links, rec.dropped_total)
                        if rec.live is not None:
                            hrec["sources"]["live_dropped"] = rec.live.dropped_total
                        rec.write_health(hrec, now)
                        rec.flush()  # a quiet second still reaches the disk
                    line = self._status_line(now, t_start, last_est[0], nav, s, last_sent,
                                             None if score is None else score.last)
                    last_sent = dict(s.sent)
                    if self.status_out is not None:
                        self.status_out(line)
                    notifier.status(line)
        finally:
            notifier.stopping()
            self.stop_event.set()
            write_fed()  # fed but not yet written (an exception in between)
            for t in self._threads:
                t.join(timeout=2.0)
            s.duration_s = (self.clock_ns() - t_start) / 1e9
            s.dropped_samples = self.dropped
            s.nav_phase = nav.status.phase
            s.endpoint_problems = {ep.name: (ep.problem, ep.stats.open_errors)
                                   for ep in bridge.endpoints if ep.problem is not None}
            if score is not None and score.n:
                s.rms_pos_err_m = math.sqrt(score.pos_err_sq / score.n)
                s.max_pos_err_m = score.max_pos_m
                s.max_att_err_deg = score.max_att_deg
                s.rms_att_err_deg = math.sqrt(score.att_err_sq / max(1, score.n_att))
            for ep in bridge.endpoints:
                ep.close()
            if rec is not None:
                s.log_dropped = rec.dropped_total
                rec.write_log("info", self._summary_text(), self.clock_ns())  # the run's summary, in the log too
                closed = rec.close()  # drains the queue (bounded: companion.sink)
            if rec is not None and closed is not None:
                s.log_path = Path(closed["path"])
                if closed["complete"]:
                    s.log_counts = dict(closed["counts"])
                else:  # a failed write: count what is really on disk
                    from companion.recorder import read_mcap_counts

                    s.log_counts = read_mcap_counts(s.log_path)
        return s

    def _summary_text(self) -> str:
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

    def _health_record(self, nav, health, links=None, log_dropped: int = 0) -> dict:
        flags = getattr(nav, "health", None)
        gate = getattr(self._gps_source, "gate", None)  # the drivers' plausibility gate
        sources = {"imu_ok": health.imu_ok, "gps_ok": health.gps_ok,
                   "mag_disturbed": health.mag_disturbed, "logging_ok": health.logging_ok,
                   "imu_expected": health.imu_expected, "log_dropped": int(log_dropped)}
        sources["restarts"] = {n: sup.state.restarts for n, sup in self.supervisors.items()}
        sources["failed"] = self.failed_sources()
        if links is not None:  # MAVLink endpoints: all working, else name -> why not
            sources["mavlink_ok"] = links.ok
            sources["mavlink_down"] = dict(links.problems)
        return {
            "status": dataclasses.asdict(nav.status),
            "flags": None if flags is None else dataclasses.asdict(flags),
            "sources": sources,
            "gps_gate": None if gate is None else {
                "passed": gate.passed, "lowered_to_2d": gate.lowered_to_2d,
                "rejected": dict(sorted(gate.rejected.items()))},
            # the counters of the daemon's summary, so `companion review` reports the same
            "daemon": {"dropped_samples": self.dropped, "imu_samples": self.summary.imu_samples,
                       "imu_rejected": self.summary.imu_rejected},
        }

    @staticmethod
    def _report_endpoint(name: str, reason: str | None, now_ns: int, rec) -> None:
        """An endpoint went down (or down for another reason), or works again: a warning
        on stderr and in /log; it is retried with backoff meanwhile."""
        if reason is None:
            level, text = "info", f"MAVLink endpoint {name}: up"
            log.info(text)
        else:
            level, text = "warning", f"MAVLink endpoint {name}: {reason} (retrying)"
            log.warning(text)
        if rec is not None:
            rec.write_log(level, text, now_ns)

    def _first_fix(self, fix, nav, rec, now_ns: int) -> None:
        """Things that wait for a position: the World Magnetic Model declination."""
        if self.cfg.fusion.declination_source != "wmm":
            return
        from fusion.declination import declination_deg

        when = fix.time_utc or datetime.now(timezone.utc)
        try:
            d = declination_deg(fix.lat_deg, fix.lon_deg, fix.alt_msl_m or 0.0, when)
        except ValueError as exc:  # outside the model's life span: keep the configured value
            log.warning("WMM declination unavailable (%s); using %.2f deg", exc,
                        self.cfg.fusion.declination_deg)
            return
        nav.set_declination_deg(d)
        text = f"declination {d:+.2f} deg (WMM-2025 at {fix.lat_deg:.4f}, {fix.lon_deg:.4f})"
        log.info(text)
        if rec is not None:
            rec.write_log("info", text, now_ns)

    def inject_disk_stall(self, seconds: float) -> None:
        """Test hook (``demo --fault disk_stall@T+D``, from the fault thread): the log's
        file writes block for ``seconds``, in its writer thread (``companion.sink``)."""
        sink = self.log_sink
        if sink is not None:
            sink.stall_writes(seconds)

    def inject_nav_fault(self, kind: str) -> None:
        """Test hook (``demo --fault yaw_error_90@T``, from the fault thread): the fusion
        loop corrupts the navigator's yaw at its next tick (``drivers.sim.faults.NAV_FAULTS``)."""
        self._nav_faults.append(kind)

    @staticmethod
    def _apply_nav_fault(kind: str, nav, rec, now_ns: int) -> None:
        from drivers.sim.faults import NAV_FAULTS

        deg = NAV_FAULTS[kind]
        nav.perturb_yaw(math.radians(deg))
        text = f"fault injected (test hook): navigator yaw rotated by {deg:+.0f} deg"
        log.warning(text)
        if rec is not None:
            rec.write_log("warning", text, now_ns)

    def _report_event(self, event: str, now_ns: int, bridge, rec) -> None:
        from mavlink_bridge.link import HEALTH_TEXTS

        text = HEALTH_TEXTS[event][0]
        log.warning("health: %s", text)
        bridge.health_event(event, now_ns)
        if rec is not None:
            rec.write_log("warning", text, now_ns)
        if event == "logging_stopped" and rec is not None:
            log.error("logging stopped: %s; navigation and MAVLink go on", rec.failure_reason)

    @staticmethod
    def _health_to_mavlink(now_ns: int, nav, health, bridge, rec) -> None:
        """After each health check: HEARTBEAT system_status and SYS_STATUS health from the
        monitor, and the conditions that last announced again every REANNOUNCE_S
        (``companion.health``), past the STATUSTEXT de-duplication."""
        from mavlink_bridge.link import HEALTH_TEXTS

        phase = nav.status.phase
        bridge.system_status = health.mav_state(now_ns, phase, phase == "navigating")
        bridge.sensors_health = health.sensor_health()
        for event in health.reannounce(now_ns):
            bridge.health_event(event, now_ns, repeat=True)
            if rec is not None:
                rec.write_log("warning", f"{HEALTH_TEXTS[event][0]} (still)", now_ns)

    def _truth_record(self, truth, now_ns: int, time_boot_ms: int) -> dict:
        week, week_ms = utc_to_gps_week_ms(self.sim.utc_at(now_ns))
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

    def _status_line(self, now, t_start, est, nav, s, last_sent, truth_err) -> str:
        pos_msg = self.position_message
        rate = {k: s.sent.get(k, 0) - last_sent.get(k, 0) for k in (pos_msg, "ATTITUDE", "HEARTBEAT")}
        parts = [f"t={(now - t_start) / 1e9:5.1f}s", f"nav={nav.status.phase}", self.health.summary()]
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
        if self.dropped:
            parts.append(f"dropped={self.dropped}")
        return " ".join(parts)
