"""HealthMonitor: staleness turned into events, from the timestamps handed in."""

from companion.health import HealthMonitor

S = 1_000_000_000


def test_lost_and_regained_once_each():
    h = HealthMonitor(imu_stale_s=0.5, gps_stale_s=2.0, t_start_ns=0)
    events = []
    for k in range(0, 100):  # 10 s at 10 Hz: IMU stops 3-5 s; GPS (5 Hz) stops 4-8 s, last fix at 3.8 s
        t = k * S // 10
        if not 3 * S <= t < 5 * S:
            h.on_imu(t)
        if not 4 * S <= t < 8 * S and k % 2 == 0:
            h.on_position_fix(t)
        events += [(round(t / S, 1), e) for e in h.check(t)]
    assert events == [(3.5, "imu_lost"), (5.0, "imu_regained"), (5.9, "gps_lost"), (8.0, "gps_regained")]


def test_fixes_stopping_and_logging_failing_and_never_seen_are_reported():
    h = HealthMonitor(imu_stale_s=0.5, gps_stale_s=1.0, t_start_ns=0)
    out = []
    for k in range(40):
        t = k * S // 10
        h.on_imu(t)
        if k <= 10:
            h.on_position_fix(t)  # fresh fixes until 1 s
        out += h.check(t, logging_ok=k < 20)
    assert out == ["logging_stopped", "gps_lost"]  # 2.0 s: log fails; 2.1 s: 1.1 s after the last fix (1.0 s)
    h2 = HealthMonitor(imu_stale_s=0.5, gps_stale_s=1.0, t_start_ns=0)
    assert h2.check(2 * S) == ["imu_lost", "gps_lost"] and h2.check(3 * S) == []


def test_a_filter_reset_is_an_event_once_per_reset():
    h = HealthMonitor(imu_stale_s=0.5, gps_stale_s=1.0, t_start_ns=0)
    h.on_imu(0)
    h.on_position_fix(0)
    assert h.check(S // 10, filter_resets=0) == []
    assert h.check(2 * S // 10, filter_resets=1) == ["filter_reset"]
    assert h.check(3 * S // 10, filter_resets=1) == []


def test_no_imu_configured_is_never_lost():
    """imu.backend = "none": there is no IMU to lose; GPS staleness still works."""
    from companion.health import HealthMonitor

    h = HealthMonitor(0.5, 2.0, 0, imu_expected=False)
    h.on_position_fix(1_000_000_000)
    events = h.check(1_500_000_000) + h.check(10_000_000_000) + h.check(60_000_000_000)
    assert "imu_lost" not in events and events == ["gps_lost"]
    assert h.summary().startswith("imu=none gps=LOST")


def test_a_tilt_reset_is_an_event_once_per_reset():
    from mavlink_bridge.link import HEALTH_TEXTS

    h = HealthMonitor(imu_stale_s=0.5, gps_stale_s=1.0, t_start_ns=0)
    h.on_imu(0)
    h.on_position_fix(0)
    assert h.check(S // 10, counters={"tilt_reset": 0}) == []
    assert h.check(2 * S // 10, counters={"tilt_reset": 1}) == ["tilt_reset"]
    assert h.check(3 * S // 10, counters={"tilt_reset": 1}) == []
    assert "tilt_reset" in HEALTH_TEXTS
