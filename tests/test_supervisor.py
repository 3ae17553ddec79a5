"""Supervised sources (issue 12): a source thread that dies from an unexpected exception
is restarted with backoff and counted; one that keeps dying gives up (the daemon then stops
feeding the watchdog). In-process with a fake clock; the real process is in
``test_faults_supervisor.py``."""

import threading

import pytest

from companion.supervisor import SOURCE_MAX_RESTARTS, SourceSupervisor, supervise
from drivers.backoff import Backoff

S = 1_000_000_000


def test_restarts_until_too_many_crashes_in_the_window():
    sup = SourceSupervisor("imu", max_restarts=3, window_s=60.0)
    assert [sup.on_crash(t * S, "boom") for t in (0, 10, 20)] == [True, True, True]
    assert not sup.on_crash(30 * S, "boom again")  # the 4th within 60 s: give up
    assert sup.state.failed and sup.state.restarts == 3 and sup.state.last_error == "boom again"


def test_old_crashes_leave_the_window():
    sup = SourceSupervisor("gps", max_restarts=2, window_s=10.0)
    for t in range(0, 100, 6):  # one crash every 6 s: never more than 2 in 10 s
        assert sup.on_crash(t * S, "flaky")
    assert not sup.state.failed and sup.state.restarts == 17


def test_settings_validated():
    with pytest.raises(ValueError):
        SourceSupervisor("x", max_restarts=-1)
    with pytest.raises(ValueError):
        SourceSupervisor("x", window_s=0.0)


class CrashingSource:
    """Runs, raises ``crashes`` times (as a bug would), then returns when stopped."""

    def __init__(self, crashes):
        self.crashes = crashes
        self.runs = self.closes = 0

    def run(self, stop):
        self.runs += 1
        if self.runs <= self.crashes:
            raise ValueError(f"bug #{self.runs}")
        stop.wait(0.01)

    def close(self):
        self.closes += 1


def _supervise(src, stop, max_restarts):
    events, clock = [], [0]

    def now():
        clock[0] += S
        return clock[0]

    sup = SourceSupervisor("imu", max_restarts=max_restarts)
    supervise("imu", lambda: src.run(stop), stop, now, sup,
              on_event=lambda kind, st: events.append((kind, st.restarts)),
              cleanup=src.close, backoff=Backoff(0.001, 0.002))
    return sup, events


def test_a_crashing_source_is_restarted_and_closed_each_time():
    stop = threading.Event()
    src = CrashingSource(crashes=2)
    threading.Timer(0.2, stop.set).start()
    sup, events = _supervise(src, stop, SOURCE_MAX_RESTARTS)
    assert src.runs == 3 and src.closes == 2
    assert events == [("restarted", 1), ("restarted", 2)]
    assert not sup.state.failed and sup.state.last_error == "ValueError: bug #2"


def test_a_source_that_keeps_crashing_gives_up():
    stop = threading.Event()
    src = CrashingSource(crashes=100)
    sup, events = _supervise(src, stop, max_restarts=3)
    assert sup.state.failed and src.runs == 4  # 3 restarts, then the 4th crash gives up
    assert events[-1] == ("failed", 3)
