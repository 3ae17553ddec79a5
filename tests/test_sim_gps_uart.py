"""The simulated receiver's UART model (``baud``) and the ``gps_baud`` fault, over a real pty.

A pty ignores the baud rate; the receiver reads the reader's termios speed before every
sentence and writes NMEA only when it equals its own rate, else framing garbage
(``drivers.sim.gps_receiver`` module doc). The daemon-level case is in test_faults.py.
"""

import time
from datetime import datetime, timezone

import pytest

from drivers.sim.faults import GPS_BAUD_FAULT_TO, FaultScript, parse_fault
from drivers.sim.gps_receiver import DEFAULT_BAUD, SimGpsReceiver, matching_baud, termios_speed
from drivers.sim.trajectory import make_trajectory
from drivers.sim.vehicle import SimVehicle

from conftest import running_gps_source


def _sim(**kw):
    return SimGpsReceiver(make_trajectory("static"), 37.5665, 126.978, 30.0, rate_hz=10.0,
                          utc_at_t0=datetime(2024, 5, 6, 12, 0, 0, tzinfo=timezone.utc), **kw)


def _wait(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_without_a_uart_model_every_reader_speed_gets_nmea():
    with _sim() as sim, running_gps_source(sim.port_path, baudrate=4800) as (src, fixes):
        assert sim.baud is None
        assert _wait(lambda: len(fixes) >= 5), src.stats
    assert sim.sentences_garbled == 0


def test_a_reader_at_the_receivers_rate_gets_nmea_any_other_gets_garbage():
    with _sim(baud=9600) as sim:
        with running_gps_source(sim.port_path, baudrate=38400) as (src, fixes):
            assert _wait(lambda: src.stats.rejected >= 10), src.stats
            assert sim.reader_speed_matches() is False
            assert fixes == [] and sim.sentences_garbled > 0
        with running_gps_source(sim.port_path, baudrate=9600) as (src, fixes):
            assert _wait(lambda: len(fixes) >= 5), src.stats
            assert sim.reader_speed_matches() is True
            assert all(f.has_position for f in fixes)


def test_a_receiver_switching_rate_is_followed_by_an_auto_baud_reader():
    with _sim(baud=9600) as sim, running_gps_source(sim.port_path, baudrate=0, baud_candidates=(9600, 38400),
                                          detect_per_baud_s=0.4, redetect_after_s=0.8) as (src, fixes):
        assert _wait(lambda: len(fixes) >= 5), src.stats
        assert src.stats.baudrate == 9600
        sim.set_baud(38400)
        assert _wait(lambda: src.stats.baudrate == 38400, timeout_s=15.0), src.stats
        n = len(fixes)
        assert _wait(lambda: len(fixes) >= n + 5), src.stats
        sim.set_baud(9600)
        assert _wait(lambda: src.stats.baudrate == 9600, timeout_s=15.0), src.stats
        n = len(fixes)
        assert _wait(lambda: len(fixes) >= n + 5), src.stats
    assert src.stats.redetects >= 2 and src.stats.baud_detections >= 3


def test_the_gps_baud_fault_switches_away_and_back():
    assert parse_fault("gps_baud@8+6").duration_s == 6.0
    for before, during in ((9600, GPS_BAUD_FAULT_TO), (GPS_BAUD_FAULT_TO, 9600), (None, GPS_BAUD_FAULT_TO)):
        v = SimVehicle(scenario="static", gps_baud=before)
        try:
            script = FaultScript(v, [parse_fault("gps_baud@0+0.3")])
            script.start()
            assert _wait(lambda: ("gps_baud", "apply") in script.applied, 5.0)
            seen = v.gps.baud
            assert _wait(lambda: ("gps_baud", "undo") in script.applied, 5.0)
            script.stop()
            assert (seen, v.gps.baud) == (during, before)
        finally:
            v.stop()


def test_the_rate_matching_a_reader_and_termios_speeds():
    assert matching_baud(0) == DEFAULT_BAUD == 9600  # detected: a receiver at the NMEA rate
    assert matching_baud(115200) == 115200
    assert matching_baud(250000) is None  # no termios constant: no UART model
    with pytest.raises(ValueError):
        termios_speed(12345)
    with pytest.raises(ValueError):
        _sim(baud=12345)
