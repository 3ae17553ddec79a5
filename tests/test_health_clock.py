"""HealthMonitor's wall-clock step detector: (wall - monotonic) compared between checks."""

from companion.health import CLOCK_STEP_S, HealthMonitor
from mavlink_bridge.link import HEALTH_TEXTS, MavSeverity

S = 1_000_000_000
WALL0 = 1_790_000_000 * S  # a wall clock in 2026


def _monitor(**kw):
    return HealthMonitor(imu_stale_s=0.5, gps_stale_s=2.0, t_start_ns=0, **kw)


def _run(h, wall_of_mono, seconds=10.0, hz=10):
    """check() at ``hz`` with both sources fresh; returns [(t_s, event)]."""
    out = []
    for k in range(int(seconds * hz)):
        t = k * S // hz
        h.on_imu(t)
        h.on_position_fix(t)
        out += [(k / hz, e) for e in h.check(t, wall_ns=wall_of_mono(t))]
    return [(t, e) for t, e in out if e == "clock_stepped"]


def test_a_step_forward_and_back_is_one_event_each_with_its_size():
    h = _monitor()
    steps = _run(h, lambda t: WALL0 + t + (3600 * S if 3 * S <= t < 7 * S else 0))
    assert steps == [(3.0, "clock_stepped"), (7.0, "clock_stepped")]
    assert h.clock_steps == 2 and h.last_clock_step_s == -3600.0
    assert h.events["clock_stepped"] == 2


def test_jitter_and_an_ntp_slew_are_not_steps():
    h = _monitor()
    # 50 ms of read jitter either way, and the fastest NTP slew (500 ppm) for 100 s
    jitter = [0, 50_000_000, -50_000_000, 20_000_000]
    steps = _run(h, lambda t: WALL0 + t + t // 2000 + jitter[(t // (S // 10)) % 4], seconds=100.0)
    assert steps == [] and h.clock_steps == 0


def test_the_threshold_and_the_first_check():
    h = _monitor()
    assert h.check(0, wall_ns=WALL0) == []  # the first check only records the offset
    h.on_imu(S)
    h.on_position_fix(S)
    h.check(S, wall_ns=WALL0 + S)
    assert "clock_stepped" not in h.check(2 * S, wall_ns=WALL0 + 2 * S + int(0.9 * CLOCK_STEP_S * S))
    assert "clock_stepped" in h.check(3 * S, wall_ns=WALL0 + 3 * S + int(2.1 * CLOCK_STEP_S * S))
    assert abs(h.last_clock_step_s - 1.2 * CLOCK_STEP_S) < 1e-6
    h2 = _monitor(clock_step_s=5.0)
    h2.check(0, wall_ns=WALL0)
    assert "clock_stepped" not in h2.check(S // 10, wall_ns=WALL0 + 4 * S)
    assert "clock_stepped" in h2.check(2 * S // 10, wall_ns=WALL0 + 10 * S)


def test_without_wall_ns_nothing_changes():
    h = _monitor()
    assert _run(h, lambda t: None) == [] and h.clock_steps == 0
    t = 10 * S
    h.on_imu(t)
    h.on_position_fix(t)
    assert h.check(t, wall_ns=WALL0) == []  # the first wall reading: only recorded
    assert h.check(t + S // 10, wall_ns=WALL0 + 3600 * S) == ["clock_stepped"]


def test_the_step_has_a_warning_text_that_fits_a_statustext():
    text, severity = HEALTH_TEXTS["clock_stepped"]
    assert severity == MavSeverity.WARNING and len(text) <= 50
