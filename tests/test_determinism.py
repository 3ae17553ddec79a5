"""Simulated runs on an injected clock are reproducible to the bit for a seed
(docs/benchmarks.md, "Determinism").

The cause this guards against: the simulator took its UTC origin (``utc_at_t0``) from the
wall clock even on a simulated clock. GPS epochs sit on whole multiples of the period in
UTC, so that origin modulo the period (the phase) decided where each fix fell among the
IMU samples, and every run of a seed differed (third digits of benchmarks.consistency).
An injected clock now gets the fixed ``SIM_UTC_AT_T0``.

Compared: every scored estimate's floats (``float.hex``: bit for bit) and the raw fixes'
errors, from ``benchmarks.tennis_court.run_sim`` (twice in this process, once in a child
process with another ``PYTHONHASHSEED``) and from the daemon's session on the soak's fake
clock (``benchmarks.soak.run_soak``: NavigatorFeed, NavSession, recorder, MAVLink).
A different seed, or a different UTC phase, must change them (the comparison can fail)."""

import hashlib
import io
import os
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

from benchmarks.tennis_court import run_sim
from drivers.sim.gps_receiver import SIM_UTC_AT_T0, default_utc_at_t0
from fusion.robust import RobustNavigator, RobustSettings

REPO = Path(__file__).resolve().parents[1]
DURATION_S = 20.0  # calibration, then ~15 s navigating (~340 scored estimates)
SEED = 3


def _floats(est) -> tuple:
    vals = (est.lat_deg, est.lon_deg, est.alt_msl_m, *est.vel_ned_m_s, *est.quat_wxyz,
            est.h_acc_m, est.v_acc_m, est.s_acc_m_s)
    return (est.t_mono_ns, *(float(v).hex() for v in vals))


def sim_trace(seed: int = SEED, duration_s: float = DURATION_S, **vehicle_kwargs) -> list:
    """The scored estimates and the fixes' errors of one ``run_sim`` (robust defaults)."""
    rows: list = []
    run = run_sim(RobustNavigator(RobustSettings()), duration_s, seed,
                  on_estimate=lambda est, tr: rows.append(_floats(est)), **vehicle_kwargs)
    rows += [tuple(float(v).hex() for v in e) for e in run.gps_err_ned_m]
    return rows


def digest(rows: list) -> str:
    return hashlib.sha256(repr(rows).encode()).hexdigest()


def test_default_utc_origin_is_fixed_on_an_injected_clock_only():
    assert default_utc_at_t0(lambda: 123) == SIM_UTC_AT_T0
    real = default_utc_at_t0(time.monotonic_ns)  # the demo: real time, today's fixes
    assert abs(real - datetime.now(timezone.utc)) < timedelta(seconds=5)


def test_run_sim_is_bit_reproducible_for_a_seed():
    a, b = sim_trace(), sim_trace()
    assert len(a) > 300
    assert a == b
    assert sim_trace(SEED + 1) != a  # the seed matters
    # the phase of the UTC origin matters (what the wall clock used to vary per run)
    assert sim_trace(utc_at_t0=SIM_UTC_AT_T0 + timedelta(milliseconds=1)) != a
    # and a child process with another string-hash seed reproduces it
    code = ("import sys; sys.path.insert(0, 'tests'); import test_determinism as t; "
            "print(t.digest(t.sim_trace()))")
    env = {**os.environ, "PYTHONHASHSEED": "4242"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    assert out[-1] == digest(a)


def test_the_daemon_session_on_a_fake_clock_is_bit_reproducible(monkeypatch):
    import companion.session as session
    from benchmarks.soak import run_soak

    rows: list = []
    estimate = session.NavSession.estimate

    def recorded(self):
        est = estimate(self)
        rows.append(None if est is None else (*_floats(est), str(est.time_utc)))
        return est

    monkeypatch.setattr(session.NavSession, "estimate", recorded)

    def trace(seed: int) -> list:
        rows.clear()
        run_soak(hours=DURATION_S / 3600, profile="robust", scenario="car_drive", seed=seed,
                 report_s=DURATION_S, warmup_s=0.0, out=io.StringIO())
        return list(rows)

    a = trace(1)
    assert sum(r is not None for r in a) > 100
    assert trace(1) == a
    assert trace(2) != a
