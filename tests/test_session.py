"""``companion.session.NavSession`` in process, on a fake clock: the logic of the daemon's
loop (timers, publishing rates, GPS pass-through, health events, record order) without a
subprocess. The sources are the simulated vehicle's (chip model on its smbus2-shaped bus
read by the real ``Mpu9150Driver``, NMEA epochs through ``GpsSerialSource.feed_bytes``),
the bridge a real ``MavlinkBridge`` sending to a local UDP socket, the log a recording
stand-in with the recorder's ``write_*`` interface. The subprocess tests
(``test_daemon_lifecycle``, ``test_e2e_demo``, ...) still prove the real process."""

from __future__ import annotations

import socket

import pytest

from benchmarks.soak import FakeClock, NS_PER_S
from companion.config import Config
from companion.daemon import NavigatorFeed, make_navigator, sensor_to_body_maps
from companion.health import HealthMonitor
from companion.session import (
    HEALTH_PERIOD_NS,
    STATUS_PERIOD_NS,
    TRUTH_PERIOD_NS,
    NavSession,
    PassThroughEstimate,
    Scheduler,
)
from drivers.gps_serial import GpsSerialSource
from drivers.mpu9150 import Mpu9150Config, Mpu9150Driver
from drivers.samples import GpsFix, GpsFixType
from drivers.sim.vehicle import SimVehicle
from fusion.frames import mounting_matrix
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint

IMU_RATE_HZ = 100.0


class RecordingSink:
    """The recorder's interface, keeping (topic, log time, payload) in write order."""

    failed = False
    failure_reason = None
    dropping = False
    dropped_total = 0
    live = None

    def __init__(self) -> None:
        self.records: list[tuple[str, int, object]] = []
        self.flushes = 0
        self.closed = False

    def _add(self, topic, t_ns, payload=None):
        self.records.append((topic, t_ns, payload))
        return True

    def write_imu(self, x, t):
        return self._add("imu", t, x)

    def write_mag(self, x, t):
        return self._add("mag", t, x)

    def write_gps(self, x, t):
        return self._add("gps", t, x)

    def write_state(self, est, t):
        return self._add("state", t, est)

    def write_no_state(self, t, phase=""):
        return self._add("none", t, phase)

    def write_mavlink(self, name, fields, t):
        return self._add("mavlink", t, name)

    def write_truth(self, d, t):
        return self._add("truth", t, d)

    def write_health(self, d, t):
        return self._add("health", t, d)

    def write_log(self, level, text, t):
        return self._add("log", t, text)

    def note_clock_step(self, *a):
        pass

    def flush(self):
        self.flushes += 1

    def reopen(self):
        self._add("reopen", 0)

    def close(self):
        self.closed = True
        return None

    def topics(self, topic):
        return [r for r in self.records if r[0] == topic]


class Notes:
    """The systemd notifier's interface, recording."""

    watchdog_usec = 2_000_000  # WATCHDOG=1 every second

    def __init__(self):
        self.calls: list[tuple[str, str]] = []

    def ready(self, text=""):
        self.calls.append(("ready", text))

    def watchdog(self):
        self.calls.append(("watchdog", ""))

    def status(self, text):
        self.calls.append(("status", text))

    def stopping(self):
        self.calls.append(("stopping", ""))

    def count(self, kind):
        return sum(1 for k, _ in self.calls if k == kind)


class Rig:
    """The simulated vehicle, its drivers and one session on a fake clock (as the soak)."""

    def __init__(self, *, truth=True, calibrated=True):
        self.clock = clock = FakeClock()
        self.cfg = cfg = Config()
        self.v = v = SimVehicle(scenario="car_drive", clock_ns=clock, seed=3,
                                imu_rate_hz=IMU_RATE_HZ, gps_rate_hz=5.0)
        self.drv = Mpu9150Driver(v.i2c_bus, Mpu9150Config(accel_range_g=2, gyro_range_dps=250,
                                                          sample_rate_hz=IMU_RATE_HZ),
                                 clock_ns=clock, sleep=clock.sleep)
        self.drv.open()
        self.gps_src = GpsSerialSource("/dev/null-session", clock_ns=clock)
        self.k_gps = v.gps._u0_us // (v.gps.period_ms * 1000) + 1
        self.nav = make_navigator(cfg)
        feed = NavigatorFeed.for_config(
            self.nav, sensor_to_body_maps(mounting_matrix(cfg.imu.mounting), None), cfg)
        self.peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer.bind(("127.0.0.1", 0))
        self.peer.setblocking(False)
        port = self.peer.getsockname()[1]
        self.bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}", clock_ns=clock)],
                                    gps_input_rate_hz=cfg.mavlink.gps_input_rate_hz,
                                    attitude_rate_hz=cfg.mavlink.attitude_rate_hz)
        self.rec = RecordingSink()
        self.notes = Notes()
        t0 = clock()
        self.health = HealthMonitor(cfg.health.imu_stale_s, cfg.health.gps_stale_s, t0)
        self.session = NavSession(
            nav=self.nav, feed=feed, bridge=self.bridge, rec=self.rec, health=self.health,
            clock_ns=clock, t_start_ns=t0, notifier=self.notes, truth=v if truth else None,
            gps_stale_s=cfg.health.gps_stale_s, wall_ns=lambda: clock() + 10**18,
            calibration_missing=None if calibrated else "no calibration file configured")
        self.imu_on = True

    def due_gps(self, now: int) -> list:
        """The fixes of the GPS epochs due by ``now``."""
        g, items = self.v.gps, []
        while True:
            t_ep, utc = g.epoch_time_ns(self.k_gps)
            if t_ep > now:
                return items
            items.extend(self.gps_src.feed_bytes(g.epoch_bytes(t_ep, utc), t_ep))
            self.k_gps += 1

    def run(self, seconds: float) -> None:
        """The soak's loop: poll the IMU (unless silenced), feed due GPS epochs, tick."""
        clock, s = self.clock, self.session
        t_end = clock() + int(seconds * NS_PER_S)
        while clock() < t_end:
            now = clock()
            items = self.drv.poll() if self.imu_on else []
            items += self.due_gps(now)
            if items:
                items.sort(key=lambda it: it.t_mono_ns)
                s.on_sample(items, now)
            s.tick(now)
            clock.sleep(self.drv.next_wait_s() if self.imu_on else 0.01)

    def sent(self, name: str) -> int:
        return self.session.summary.sent.get(name, 0)

    def close(self):
        self.session.finish()
        self.peer.close()
        self.drv.close()
        self.v.i2c_bus.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_scheduler_named_periodic_tasks():
    sch, ran = Scheduler(), []
    sch.every("fixed", 100, lambda t: ran.append(("fixed", t)), first_ns=100, catch_up=True)
    sch.every("from_now", 100, lambda t: ran.append(("from_now", t)), first_ns=0)
    sch.every("always", 0, lambda t: None, first_ns=0)
    sch.every("refuses", 50, lambda t: False, first_ns=0)
    assert sch.run_due(0) == ["from_now", "always"]
    assert sch.run_due(150) == ["fixed", "from_now", "always"]
    assert sch.next_due("fixed") == 200 and sch.next_due("from_now") == 250
    assert sch.next_due("refuses") == 0  # not done: due again at the next call
    assert sch.run_due(420) == ["fixed", "from_now", "always"]
    assert sch.next_due("fixed") == 300  # a fixed cadence catches up one period a call
    with pytest.raises(ValueError):
        sch.every("fixed", 1, lambda t: None, first_ns=0)


def test_timer_cadence_and_rates(rig):
    rig.run(10.05)
    s, tasks = rig.session, rig.session.scheduler.tasks
    # status 1 Hz (first after a second), health 10 Hz, truth 20 Hz, watchdog 1 Hz here
    assert tasks["status"].runs == 10
    assert abs(tasks["health"].runs - 10 * NS_PER_S / HEALTH_PERIOD_NS) <= 2
    assert abs(tasks["truth"].runs - 10 * NS_PER_S / TRUTH_PERIOD_NS) <= 1
    assert abs(tasks["watchdog"].runs - 11) <= 1
    assert STATUS_PERIOD_NS == NS_PER_S
    assert len(rig.rec.topics("health")) == 10 and rig.rec.flushes == 10
    assert len(rig.rec.topics("truth")) == tasks["truth"].runs
    assert rig.notes.count("status") == 10 and rig.notes.count("ready") == 1
    assert rig.notes.count("watchdog") == tasks["watchdog"].runs
    # truth 20 Hz on a fixed cadence from the start
    t_truth = [t for _, t, _ in rig.rec.topics("truth")]
    assert all(abs((b - a) - TRUTH_PERIOD_NS) < 15_000_000 for a, b in zip(t_truth, t_truth[1:]))
    # navigating: GPS_INPUT and ATTITUDE at their configured 10 Hz, HEARTBEAT at 1 Hz
    assert rig.nav.status.phase == "navigating"
    before = {k: rig.sent(k) for k in ("GPS_INPUT", "ATTITUDE", "HEARTBEAT")}
    rig.run(5.0)
    assert rig.cfg.mavlink.gps_input_rate_hz == 10.0
    assert 48 <= rig.sent("GPS_INPUT") - before["GPS_INPUT"] <= 51
    assert 48 <= rig.sent("ATTITUDE") - before["ATTITUDE"] <= 51
    assert 4 <= rig.sent("HEARTBEAT") - before["HEARTBEAT"] <= 6
    got = 0
    while True:
        try:
            got += len(rig.peer.recv(4096)) > 0
        except BlockingIOError:
            break
    assert got >= rig.sent("GPS_INPUT")  # really on the wire
    # the demo's truth score
    assert s.score.n > 0 and s.score.max_pos_m < 20.0
    assert "err pos=" in rig.notes.calls[-1][1]


def test_the_loop_wakes_only_for_a_sample_or_something_due(rig):
    """The daemon's loop sleeps until the next IMU read or ``next_wake_ns`` (issue 16
    item 4): every timer and message keeps its rate, a tick never finds nothing due but
    then says "now" again (no busy loop), and the loop ticks far less than a fixed 10 ms
    period would (100 a second)."""
    clock, s, g = rig.clock, rig.session, rig.v.gps
    rig.run(3.0)  # navigating first
    before = {k: rig.sent(k) for k in ("GPS_INPUT", "ATTITUDE", "HEARTBEAT")}
    runs0 = {k: t.runs for k, t in s.scheduler.tasks.items()}
    t_end, ticks, timer_wakes = clock() + 10 * NS_PER_S, 0, 0
    while clock() < t_end:
        now = clock()
        items = rig.drv.poll() + rig.due_gps(now)
        if items:
            s.on_sample(sorted(items, key=lambda it: it.t_mono_ns), now)
        s.tick(now)
        ticks += 1
        wake = s.next_wake_ns(now)
        assert wake is not None and wake > now, (wake, now)  # nothing is left due "now"
        t_imu = now + int(rig.drv.next_wait_s() * NS_PER_S)
        t_gps = g.epoch_time_ns(rig.k_gps)[0]
        timer_wakes += wake < min(t_imu, t_gps)
        clock.sleep(max(1, min(wake, t_imu, t_gps) - now) / NS_PER_S)
    assert 98 <= rig.sent("GPS_INPUT") - before["GPS_INPUT"] <= 101
    assert 98 <= rig.sent("ATTITUDE") - before["ATTITUDE"] <= 101
    assert 9 <= rig.sent("HEARTBEAT") - before["HEARTBEAT"] <= 11
    assert s.scheduler.tasks["health"].runs - runs0["health"] >= 99
    assert s.scheduler.tasks["status"].runs - runs0["status"] == 10
    # the timers' own wakes: health 10 Hz, truth 20 Hz, status, watchdog, heartbeat 1 Hz,
    # the messages that are not held for an IMU read: well under a 10 ms tick's 100 a second
    assert timer_wakes <= 10 * (10 + 20 + 1 + 1 + 1 + 10)


def test_record_order_is_feed_order(rig):
    """Raw samples, then the estimate computed from them, then the MAVLink sent."""
    rig.run(8.0)
    recs = rig.rec.records
    idx_state = [i for i, r in enumerate(recs) if r[0] == "state"]
    assert idx_state
    for i in idx_state:
        topic, t_state, est = recs[i]
        # the raw records just before it (its tick's) are no newer than the estimate
        j = i - 1
        while j >= 0 and recs[j][0] in ("imu", "mag", "gps") and recs[j][1] == t_state:
            assert recs[j][2].t_mono_ns <= est.t_mono_ns
            j -= 1
        # a state is computed only for a message that carries it: sent in the same tick,
        # recorded right after it
        assert recs[i + 1][0] == "mavlink" and recs[i + 1][1] == t_state, recs[i + 1]
    assert any(r[0] == "none" for r in recs)  # /nav/none while calibrating
    imu_t = [r[2].t_mono_ns for r in recs if r[0] == "imu"]
    assert imu_t == sorted(imu_t)


def test_imu_silence_passes_gps_through_and_back(rig):
    rig.run(8.0)
    assert rig.health.imu_ok and rig.nav.status.phase == "navigating"
    att0, gi0 = rig.sent("ATTITUDE"), rig.sent("GPS_INPUT")
    rig.imu_on = False
    rig.run(3.0)
    assert not rig.health.imu_ok
    assert isinstance(rig.session.last_est, (PassThroughEstimate,)) or \
        rig.session.last_est.profile == "gps-only"
    assert not rig.session.last_est.attitude_valid
    # GPS_INPUT goes on from the receiver; ATTITUDE stops
    assert rig.sent("GPS_INPUT") - gi0 >= 20
    assert rig.sent("ATTITUDE") - att0 <= 10
    logs = [t for _, _, t in rig.rec.topics("log")]
    assert any("IMU" in t for t in logs), logs
    states = [e for _, _, e in rig.rec.topics("state")]
    assert states[-1].profile == "gps-only"
    rig.drv.poll()  # the FIFO overflowed meanwhile: the driver recovers
    rig.imu_on = True
    rig.run(3.0)
    assert rig.health.imu_ok
    assert rig.session.last_est is None or rig.session.last_est.profile != "gps-only"
    assert rig.sent("ATTITUDE") - att0 > 10


def test_health_events_calibration_missing_and_source_events():
    r = Rig(truth=False, calibrated=False)
    try:
        assert "truth" not in r.session.scheduler.tasks
        assert any("calibration" in t for _, _, t in r.rec.topics("log"))
        r.session.source_events.append(("restarted", "gps"))
        r.run(1.05)
        logs = [t for _, _, t in r.rec.topics("log")]
        assert any("calibration" in t for t in logs)
        assert len(logs) >= 2, logs  # the source event reported
        assert "STATUSTEXT" in r.session.summary.sent
        hrec = r.rec.topics("health")[-1][2]
        assert hrec["sources"]["imu_ok"] is True and hrec["daemon"]["imu_samples"] > 0
        r.session.reopen_requested = True
        r.run(0.05)
        assert r.rec.topics("reopen")
    finally:
        r.close()
    assert r.rec.closed
    assert r.rec.topics("log")[-1][2].startswith("summary: ")


def test_failed_source_stops_the_watchdog(rig):
    class Sup:
        class state:
            failed = True
            restarts = 5
            last_error = "boom"

    rig.run(2.0)
    n = rig.notes.count("watchdog")
    rig.session.supervisors["gps"] = Sup()
    rig.run(3.0)
    assert rig.notes.count("watchdog") == n
    assert "gps=FAILED(after 5 restarts: boom)" in rig.notes.calls[-1][1]


def test_gps_only_without_imu_synthetic_samples():
    """imu.backend = "none": synthetic fixes only, passed through at the GPS_INPUT rate."""
    clock = FakeClock()
    cfg = Config()
    nav = make_navigator(cfg)
    feed = NavigatorFeed.for_config(nav, sensor_to_body_maps(mounting_matrix(cfg.imu.mounting),
                                                             None), cfg)

    class Bridge:  # the bridge's interface: asks for the estimate at 10 Hz
        endpoints: list = []
        endpoint_problems: dict = {}
        position_message = "GPS_INPUT"
        system_status = sensors_health = None

        def __init__(self):
            self.events, self.next = [], 0
            self.ests = []

        def health_event(self, event, t, repeat=False):
            self.events.append(event)

        def tick(self, now, est, time_boot_ms, hold_estimate=False):
            if now < self.next:
                return []
            self.next = now + 100_000_000
            e = est()
            self.ests.append(e)
            return [("GPS_INPUT", {})] if e is not None else []

    t0 = clock()
    health = HealthMonitor(cfg.health.imu_stale_s, cfg.health.gps_stale_s, t0, imu_expected=False)
    bridge, notes = Bridge(), Notes()
    s = NavSession(nav=nav, feed=feed, bridge=bridge, rec=None, health=health, clock_ns=clock,
                   t_start_ns=t0, notifier=notes, imu_expected=False, gps_stale_s=2.0)
    for k in range(50):  # 5 s of 10 Hz ticks, a fix at 5 Hz
        if k % 2 == 0:
            s.on_sample(GpsFix(t_mono_ns=clock(), time_utc=None, fix_type=GpsFixType.FIX_3D,
                               lat_deg=37.0 + k * 1e-6, lon_deg=127.0, alt_msl_m=10.0,
                               satellites=9, hdop=0.9, speed_m_s=1.0, course_deg=0.0),
                        clock())
        s.tick(clock())
        clock.sleep(0.1)
    assert notes.count("ready") == 1  # without an IMU, fixes alone make it ready
    assert s.summary.sent["GPS_INPUT"] >= 45
    assert all(e.profile == "gps-only" and not e.attitude_valid for e in bridge.ests if e)
    assert s.scheduler.tasks["status"].runs == 4
