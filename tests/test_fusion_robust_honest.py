"""Honest reported accuracy of the robust profile (docs/robust.md "Honest accuracy"):
the reported 1-sigma (``NavEstimate.h_acc_m`` etc., what GPS_INPUT / HIL_GPS / the
recorder carry) must cover the real error when the receiver's error is correlated in
time, and grow in dead reckoning."""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np

from benchmarks.consistency import Epochs, sim_epochs, summarize
from benchmarks.tennis_court import run_sim
from drivers.samples import GpsFix, GpsFixType
from fusion.geodesy import geodetic_to_ned, ned_to_geodetic
from fusion.robust import RobustNavigator, RobustSettings

G = 9.80665
LAT0, LON0, ALT0 = 48.1, 11.6, 520.0


def test_simulated_car_drive_reported_accuracy_covers_the_error():
    # 2 simulated minutes, scored after 30 s of navigation. Before the model: 8 % of the
    # epochs within 2x, median reported 0.33 m against 1.55 m RMS (measured, seeds 0-2).
    ep = sim_epochs("car_drive", seed=1, duration_s=120.0).since(30.0)
    h = summarize(ep)["horizontal"]
    assert h["n"] > 1000
    assert h["within_2x"] >= 0.95, h
    assert h["median_over_rms"] <= 3.0, h
    assert h["median_over_rms"] >= 0.5, h  # and not far below the error either


def _gm_step(x, sigma, tau, dt, rng):
    phi = math.exp(-dt / tau)
    return phi * x + math.sqrt(1 - phi * phi) * sigma * rng.normal(0.0, 1.0, x.shape)


def test_stationary_receiver_with_correlated_error_reports_about_its_h_acc():
    """A receiver at rest with a Gauss-Markov error (1 m per horizontal axis, tau 30 s,
    plus 0.2 m white) reporting its total 1-sigma: the filter's own P shrinks as
    1/sqrt(N) fixes, the reported accuracy stays at about the receiver's h_acc."""
    rng = np.random.default_rng(5)
    nav = RobustNavigator(RobustSettings(gps_latency_s=0.0, use_mag=False))
    sig_h, sig_v, white = 1.0, 2.0, 0.2
    h_acc = math.sqrt(2 * (sig_h**2 + white**2))
    v_acc = math.sqrt(sig_v**2 + white**2)
    gm = rng.normal(0.0, 1.0, 3) * np.array([sig_h, sig_h, sig_v])
    t0 = 1_000_000_000
    utc0 = datetime(2024, 6, 1, tzinfo=timezone.utc)
    reported, raw = [], []
    for k in range(100 * 150):  # 150 s at 100 Hz, fixes at 5 Hz
        t = t0 + k * 10_000_000
        nav.on_imu(t, np.array([0.0, 0.0, -G]) + rng.normal(0, 0.02, 3), rng.normal(0, 0.002, 3))
        if k % 20 == 0:
            gm = _gm_step(gm, np.array([sig_h, sig_h, sig_v]), 30.0, 0.2, rng)
            e = gm + white * rng.normal(0.0, 1.0, 3)
            lat, lon, alt = ned_to_geodetic(e[0], e[1], e[2], LAT0, LON0, ALT0)
            nav.on_gps(GpsFix(t_mono_ns=t, time_utc=utc0 + timedelta(seconds=k / 100), fix_type=GpsFixType.FIX_3D,
                              lat_deg=lat, lon_deg=lon, alt_msl_m=alt, h_acc_m=h_acc, v_acc_m=v_acc,
                              vel_ned_m_s=tuple(rng.normal(0, 0.05, 3)), s_acc_m_s=0.1))
        if k % 100 == 0 and k > 100 * 30:
            est = nav.estimate()
            reported.append((est.h_acc_m, est.v_acc_m))
            P = nav.covariance()
            raw.append(math.sqrt(P[0, 0] + P[1, 1]))
    rep = np.array(reported)
    # the filter's own covariance would claim far better than the receiver (the bug) ...
    assert np.median(raw) < 0.3 * h_acc, np.median(raw)
    # ... the reported accuracy is the receiver's own, not h_acc / sqrt(N)
    assert np.all(rep[:, 0] >= 0.95 * h_acc) and np.all(rep[:, 0] <= 1.3 * h_acc), rep[:, 0]
    assert np.all(rep[:, 1] >= 0.95 * v_acc) and np.all(rep[:, 1] <= 1.3 * v_acc), rep[:, 1]


class _GpsOutage:
    """A navigator whose GPS input is cut between two simulated times (s since t0)."""

    def __init__(self, nav, t0_ns: int, start_s: float, end_s: float) -> None:
        self._nav, self._t0, self._win = nav, t0_ns, (start_s, end_s)

    def on_gps(self, fix) -> None:
        t = (fix.t_mono_ns - self._t0) * 1e-9
        if not (self._win[0] <= t < self._win[1]):
            self._nav.on_gps(fix)

    def __getattr__(self, name):
        return getattr(self._nav, name)


def test_dead_reckoning_accuracy_grows_and_covers_the_drift():
    from benchmarks.tennis_court import T_START_NS

    start, end = 60.0, 80.0  # a 20 s outage on the simulated car drive (15 m/s)
    ep = Epochs()
    nav = RobustNavigator(RobustSettings())
    wrapped = _GpsOutage(nav, T_START_NS, start, end)
    flags = []

    def on_estimate(est, tr) -> None:
        e = geodetic_to_ned(est.lat_deg, est.lon_deg, est.alt_msl_m, tr.lat_deg, tr.lon_deg, tr.alt_msl_m)
        ep.add(tr.t_s, e, est.h_acc_m, est.v_acc_m, np.subtract(est.vel_ned_m_s, tr.vel_ned_m_s), est.s_acc_m_s)
        flags.append((tr.t_s, est.dead_reckoning))

    run_sim(wrapped, 90.0, seed=2, on_estimate=on_estimate, scenario="car_drive")
    t = np.array(ep.t)
    acc, err = np.array(ep.acc_h), np.array(ep.err_h)
    inside = (t >= start + 0.5) & (t < end)
    a = acc[inside]
    assert a.size > 300
    assert np.all(np.diff(a) > -0.05), "the reported accuracy must not shrink in dead reckoning"
    assert a[-1] > 1.5 * a[0]
    assert a[0] >= 1.2  # at least the receiver's own h_acc (GST total: 1.34 m) from the start
    assert np.mean(err[inside] <= 2.0 * a) >= 0.95
    s_acc, s_err = np.array(ep.acc_s)[inside], np.array(ep.err_s)[inside]
    assert s_acc[-1] > s_acc[0]
    assert np.mean(s_err <= 2.0 * s_acc) >= 0.9
    dr = [f for tt, f in flags if start + 3.0 <= tt < end]
    assert dr and all(dr)
