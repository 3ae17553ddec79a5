"""The one place where drivers, fusion, the MAVLink bridge and the recorder are wired.

Threads: one per sensor source (the driver's own ``run`` loop) pushing typed samples into
one queue (the IMU driver: one list per FIFO read); the fusion loop (the caller's thread)
drains it in arrival order into one ``companion.session.NavSession`` (the pipeline's
order and timers, shared with ``companion replay`` and the soak), which feeds the
navigator (``NavigatorFeed``: IMU samples integrated to ``fusion.update_rate_hz``),
ticks the bridge, then records everything (in the order fed,
so replay makes the same calls): recording only queues each record for the log's writer
thread and the live view's (``companion.sink``), so the loop never waits for the disk or
a viewer. The IMU driver
reads its FIFO just after an integration group's last sample, whole groups about every
``FIFO_READ_PERIOD_S`` (20 ms: ``fifo_read_batch``), so the estimate sent is at most about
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
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from companion import __version__
from companion.config import Config
from companion.health import HealthMonitor
from companion.session import (  # noqa: F401 - re-exported: the daemon's names before the session
    HEALTH_PERIOD_NS,
    HOLD_FOR_IMU_MAX_NS,
    STATUS_PERIOD_NS,
    TRUTH_PERIOD_NS,
    NavSession,
    PassThroughEstimate,
    RunSummary,
    TruthScore,
    gps_only_estimate,
    horizontal_error_m,
    nav_event_counters,
    quat_angle_deg,
)
from drivers.samples import GpsFix, ImuFlags, ImuSample, MagSample
from fusion.frames import mounting_matrix
from fusion.imu_integrator import ImuIntegrator, group_size

log = logging.getLogger("companion")

QUEUE_MAX_SAMPLES = 20_000  # items (a sample, or an IMU FIFO read): the loop never falls that far behind
# The loop sleeps until a sample arrives or the next tick has something due
# (``NavSession.next_wake_ns``: a message's schedule, a timer, a reopen), never on a fixed
# period; at most this long, which bounds how late an incoming MAVLink message (a
# parameter request, a command) and a source's event are seen when nothing else wakes it.
LOOP_WAIT_MAX_S = 0.05
# CPython hands the GIL to a waiting thread only every switch interval (default 5 ms): the
# fusion loop, woken by an IMU read, waited up to that long for the log writer or a driver
# thread, which set the p99 of GPS_INPUT at 1 kHz (benchmarks.latency: 5.3-7.1 ms at 5 ms,
# 3.2-4.4 ms at 1 ms, the same CPU within noise). Set for the daemon's run, then restored.
GIL_SWITCH_INTERVAL_S = 0.001
# The IMU thread reads the FIFO about this often (whole integration groups per read): each
# read is a wake-up of the IMU thread and of the fusion loop (60-110 us of CPU each on a VM,
# benchmarks.wakeup_cost) and three I2C transfers. Bounded by HOLD_FOR_IMU_MAX_NS (an
# estimate message due between reads waits for the next one, so what goes out stays as
# fresh as the newest sample) and by the magnetometer's period (it rides the reads: one
# single measurement triggered at a read is read at the next).
FIFO_READ_PERIOD_S = 0.02
UNTRUSTED_IMU_FLAGS = ImuFlags.ACCEL_SATURATED | ImuFlags.GYRO_SATURATED | ImuFlags.STUCK_AXIS
# MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN under mavlink.reboot = "disarmed": refused above this
# ground speed (a walking pace; the estimate's noise at rest is centimetres per second)
REBOOT_MAX_SPEED_M_S = 0.5
RESTART_GRACE_NS = 200_000_000  # after a restart command: the ACK and texts go out first


CONFIG_METADATA = "companion.config"  # MCAP metadata: the run's configuration (for replay)
CALIBRATION_METADATA = "companion.calibration"  # the installation calibration in force


def make_navigator(cfg: Config, calibration=None):
    """The navigator of ``cfg.fusion.profile`` with the configured settings. The robust
    one says once, in the log, which navigation core runs (``fusion.core``): a warning
    where the compiled core was not built and the Python reference stands in.
    ``calibration``: the installation calibration applied (a ``CalibrationSet``); with a
    fitted accelerometer the filter's accelerometer-bias prior is what the fit leaves
    (``fusion.robust.CALIBRATED_ACCEL_BIAS_STD_M_S2``) instead of the uncalibrated one."""
    f = cfg.fusion
    if f.profile == "robust":
        from fusion.robust import RobustNavigator, RobustSettings, calibrated_accel_ekf

        from companion.config import check_navigation_core
        from fusion import navcore

        line = check_navigation_core(cfg)  # ConfigError: "compiled" where it was not built
        (log.warning if navcore.falls_back(f.core) else log.info)(line)
        accel_fitted = calibration is not None and calibration.accel_rms_residual_m_s2 is not None
        extra = {"ekf": calibrated_accel_ekf()} if accel_fitted else {}
        return RobustNavigator(
            RobustSettings(calibration_s=f.calibration_s, declination_deg=f.declination_deg,
                           gps_latency_s=f.gps_latency_s,
                           heading_valid_max_std_rad=math.radians(f.heading_max_std_deg), **extra),
            core=f.core,
        )
    from fusion.navigator import PaperNavigator, PaperSettings

    return PaperNavigator(
        PaperSettings(calibration_s=f.calibration_s, declination_deg=f.declination_deg)
    )


def fifo_read_batch(imu_rate_hz: float, update_rate_hz: float, mag_rate_hz: float = 0.0) -> int:
    """Samples per aligned FIFO read (``Mpu9150Config.read_batch_samples``): whole groups of
    ``group_size(imu_rate_hz, update_rate_hz)``, as many as fit ``FIFO_READ_PERIOD_S``, the
    magnetometer's period and half the FIFO (``drivers.mpu9150.MAX_READ_BATCH_SAMPLES``);
    at least one group. 100 Hz: 2 samples (a read every 20 ms); 1 kHz with 100 Hz steps: 20."""
    from drivers.mpu9150 import MAX_READ_BATCH_SAMPLES

    group = group_size(imu_rate_hz, update_rate_hz)
    period_s = min(FIFO_READ_PERIOD_S, HOLD_FOR_IMU_MAX_NS * 1e-9)
    if mag_rate_hz > 0:
        period_s = min(period_s, 1.0 / mag_rate_hz)
    groups = max(1, int(period_s * imu_rate_hz / group + 1e-9))
    groups = min(groups, max(1, MAX_READ_BATCH_SAMPLES // group))
    return group * groups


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


def write_run_metadata(rec, cfg: Config, calibration, missing_reason: str) -> None:
    """The metadata a run's log starts with, which ``companion replay`` reads: the
    configuration and the installation calibration in force (or why there is none)."""
    rec.write_metadata(CONFIG_METADATA, {
        "config_json": json.dumps(dataclasses.asdict(cfg), sort_keys=True),
        "companion_version": __version__,
    })
    rec.write_metadata(CALIBRATION_METADATA, {
        "calibration_json": "" if calibration is None else json.dumps(
            calibration.to_dict(), sort_keys=True),
        "missing_reason": missing_reason,
    })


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
        overrides=None,
    ):
        """``overrides``: what ``companion.params.apply_overrides`` made of the parameter
        overrides file for ``cfg`` (None: ``cfg`` is taken as the TOML's, without any)."""
        from companion.params import Overrides

        self.cfg = cfg
        self.overrides = overrides if overrides is not None else Overrides(cfg.mavlink.params_file, cfg)
        self.sim = sim_vehicle
        self.clock_ns = clock_ns
        self.status_out = status_out
        self.stop_event = threading.Event()
        self.reopen_requested = False  # SIGHUP: start a new log file from the loop
        self.session = None  # the run's NavSession (companion.session), once running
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
            # read the FIFO just after an integration group's last sample, whole groups per read
            read_batch_samples=fifo_read_batch(icfg.sample_rate_hz, self.cfg.fusion.update_rate_hz,
                                               icfg.mag_rate_hz),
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

    def _make_params(self, nav):
        """The parameter table component 191 serves (``companion.params``), with what
        applies each live parameter to this run."""
        from companion.params import NAVIGATOR_KEYS, ParamTable, apply_to_navigator

        def navigator(key):
            def apply(v, cfg):
                note = apply_to_navigator(nav, key, v, cfg)
                if note is None and self.session is not None:  # replay changes it there too
                    self.session.record_param(key, v)
                return note
            return apply

        def rate(arg):
            return lambda v, cfg: self._bridge.set_rate(arg, v)

        def gps_id(v, cfg):
            self._bridge.gps_id = int(v)

        def imu_stale(v, cfg):
            self.health.set_stale(imu_stale_s=v)

        def gps_stale(v, cfg):
            self.health.set_stale(gps_stale_s=v)
            self.session.gps_stale_s = v

        live = {key: navigator(key) for key in NAVIGATOR_KEYS}
        live |= {"mavlink.attitude_rate_hz": rate("attitude"),
                "mavlink.gps_input_rate_hz": rate("gps"),
                "mavlink.heartbeat_rate_hz": rate("heartbeat"), "mavlink.gps_id": gps_id,
                "health.imu_stale_s": imu_stale, "health.gps_stale_s": gps_stale}
        return ParamTable(self.cfg, self.overrides.base, self.overrides.path, live=live,
                          overrides=self.overrides.applied, on_set=self._param_set)

    def _param_set(self, name: str, outcome) -> None:
        """A PARAM_SET, taken or refused: in the service's log and the MCAP log."""
        text = outcome.text or f"{name} = {outcome.value:g}"
        (log.info if outcome.accepted else log.warning)("parameter %s", text)
        session = self.session
        if session is not None and session.rec is not None:
            session.rec.write_log("info" if outcome.accepted else "warning", f"parameter {text}",
                                  self.clock_ns())

    def _reboot(self, cmd, bridge):
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (restart the service) under ``mavlink.reboot``:
        (MAV_RESULT, text)."""
        from mavlink_bridge.commands import (
            MAV_RESULT_ACCEPTED,
            MAV_RESULT_DENIED,
            MAV_RESULT_TEMPORARILY_REJECTED,
        )

        policy = self.cfg.mavlink.reboot
        if policy == "never":
            return MAV_RESULT_DENIED, "restart refused: mavlink.reboot is never"
        if policy == "disarmed":
            if any(ep.autopilot_armed for ep in bridge.endpoints):
                return MAV_RESULT_TEMPORARILY_REJECTED, "restart refused: the autopilot is armed"
            est = self.session.last_est if self.session is not None else None
            if est is not None:
                speed = math.hypot(est.vel_ned_m_s[0], est.vel_ned_m_s[1])
                if speed > REBOOT_MAX_SPEED_M_S:
                    return MAV_RESULT_TEMPORARILY_REJECTED, f"restart refused: moving at {speed:.1f} m/s"
        log.warning("restart requested by MAVLink command from %d:%d", cmd.src_system, cmd.src_component)
        return MAV_RESULT_ACCEPTED, "restarting the service"

    def _make_bridge(self, params=None):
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
            param_provider=params,
            params_mode=m.params,
            reboot_handler=self._reboot,
            software_version=__version__,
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
        session = self.session
        if session is not None:
            session.reopen_requested = True

    # -- the loop -----------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> RunSummary:
        """Wiring: the sources, the navigator, the bridge and the sinks built, the
        sources started on their threads, the queue drained into one ``NavSession``
        (``companion.session``) ticked after each drain, then everything stopped."""
        imu = self._make_imu()  # None: imu.backend = "none" (GPS pass-through)
        if imu is not None:
            imu.open()
        gps = self._gps_source = self._make_gps()
        nav = make_navigator(self.cfg, self.calibration)
        params = self._make_params(nav)
        bridge = self._bridge = self._make_bridge(params)
        for line in self.overrides.lines():
            log.info("parameter override: %s", line)
        self.position_message = bridge.position_message  # the status line counts it
        rec = self._make_recorder()
        if rec is not None:
            write_run_metadata(rec, self.cfg, self.calibration, self.calibration_error or "")
        self.summary.log_path = rec.final_path if rec is not None else None
        if rec is not None and self.live_problem:
            rec.write_log("error", self.live_problem, self.clock_ns())
        if rec is not None:
            for line in self.overrides.lines():
                rec.write_log("info", f"parameter override: {line}", self.clock_ns())

        t_start = self.clock_ns()
        t_end = None if duration_s is None else t_start + int(duration_s * 1e9)
        if imu is not None:
            self._start_source("imu", imu, batch=True)
        self._start_source("gps", gps)

        hcfg = self.cfg.health
        health = self.health = HealthMonitor(hcfg.imu_stale_s, hcfg.gps_stale_s, t_start,
                                             imu_expected=imu is not None)
        session = self.session = NavSession(
            nav=nav, feed=NavigatorFeed.for_config(nav, self._maps, self.cfg), bridge=bridge,
            rec=rec, health=health, clock_ns=self.clock_ns, t_start_ns=t_start,
            summary=self.summary, notifier=self.notifier, truth=self.sim,
            status_out=self.status_out, supervisors=self.supervisors,
            dropped=lambda: self.dropped, gps_gate=lambda: getattr(gps, "gate", None),
            nav_faults=self._nav_faults, source_events=self._source_events,
            gps_stale_s=hcfg.gps_stale_s,
            first_fix=lambda fix, now_ns: self._first_fix(fix, nav, rec, now_ns),
            calibration_missing=None if self.calibration is not None else self.calibration_error,
            imu_expected=imu is not None)
        self.links = session.links
        session.reopen_requested = self.reopen_requested
        restart_at = None
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        try:
            while not self.stop_event.is_set():
                now = self.clock_ns()
                if t_end is not None and now >= t_end:
                    break
                pending = self.queue
                if not pending:
                    wake = session.next_wake_ns(now)
                    if t_end is not None:
                        wake = t_end if wake is None else min(wake, t_end)
                    timeout = LOOP_WAIT_MAX_S if wake is None else (wake - now) * 1e-9
                    self._arrived.wait(min(LOOP_WAIT_MAX_S, max(0.0, timeout)))
                self._arrived.clear()  # before draining: a later arrival sets it again
                while pending:
                    session.on_sample(pending.popleft(), self.clock_ns())
                session.tick(self.clock_ns())
                if bridge.restart_requested is not None:
                    if restart_at is None:  # the ACK went out this tick; texts follow
                        restart_at = self.clock_ns() + RESTART_GRACE_NS
                        self.summary.restart_requested = True
                    elif self.clock_ns() >= restart_at:
                        break
        finally:
            self.notifier.stopping()
            self.stop_event.set()
            session.write_fed()  # fed but not yet written (an exception in between)
            for t in self._threads:
                t.join(timeout=2.0)
            sys.setswitchinterval(switch_interval)
            session.finish()
        return self.summary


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
