"""Robust navigator on the simulated vehicle (register-level IMU behind the real driver,
NMEA GPS), in-process on a simulated clock (benchmarks.tennis_court.run_sim), seeded.

Numbers measured when written (60 s walk, scored from 5 s after the walk starts):
seed 4: robust 0.842 m vs GPS-only 1.014 m (ratio 0.83), attitude max 1.84 deg;
white-noise-only GPS (the simulator's correlated part switched off): tracking 0.13 m vs
the fixes' 0.42 m (ratio ~0.3)."""

import numpy as np
import pytest

import drivers.sim.gps_receiver as gps_receiver
from benchmarks.tennis_court import run_sim
from drivers.sim.trajectory import REST_S
from fusion.robust import RobustNavigator, RobustSettings

SETTLE_T_S = REST_S + 5.0
DURATION_S = 60.0


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_robust_beats_gps_only_on_the_simulated_walk():
    nav = RobustNavigator(RobustSettings())
    run = run_sim(nav, DURATION_S, seed=4)
    h = run.horizontal(SETTLE_T_S)
    gps = run.gps_horizontal(SETTLE_T_S)
    att = run.attitude(SETTLE_T_S)
    assert h.size > 800 and gps.size > 200
    ratio = _rms(h) / _rms(gps)
    # measured 0.83; the correlated GPS error (floor ~0.92 x GPS-only for this seed) bounds it
    assert ratio < 0.92, ratio
    assert _rms(h) < 1.0  # measured 0.84 m
    assert float(np.max(att)) < 3.0  # measured 1.84 deg
    assert _rms(att) < 1.5  # measured 0.84 deg
    hl = nav.health
    assert hl.filter_resets == 0 and hl.gps_resets == 0
    assert hl.gps_pos_gated <= 3  # a few percent-level gates at most (measured 0)
    assert nav.status.phase == "navigating"


@pytest.fixture
def white_only_gps(monkeypatch):
    """The simulator's GPS with its Gauss-Markov part off (white noise only): the part of
    the GPS error a loosely coupled filter can remove."""
    monkeypatch.setattr(gps_receiver, "GM_SIGMA_H_PER_AXIS_M", 0.0)
    monkeypatch.setattr(gps_receiver, "GM_SIGMA_V_M", 0.0)


def test_robust_removes_the_white_part_of_the_gps_error(white_only_gps):
    nav = RobustNavigator(RobustSettings(gps_latency_s=0.0))  # the simulator has no latency
    run = run_sim(nav, 40.0, seed=3)
    h = run.horizontal(SETTLE_T_S)
    gps = run.gps_horizontal(SETTLE_T_S)
    # issue 4 target on the walk, met for white GPS noise: <= 0.6 x GPS-only (measured ~0.3)
    assert _rms(h) <= 0.6 * _rms(gps), (_rms(h), _rms(gps))
    assert float(np.max(run.attitude(SETTLE_T_S))) < 3.0
