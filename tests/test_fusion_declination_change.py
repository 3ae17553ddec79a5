"""A declination changed while running (the World Magnetic Model's value at the first
fix, a ground station's FUS_DECL_DEG): every magnetometer heading moves by the change at
once, so the yaw moves with it and the change is not taken for a magnetic disturbance.

The simulated vehicle's earth field has a 15 deg declination; the navigator starts with
0 (the configured default before a fix) and is told 15 deg at 12 s, after its heading was
set from the magnetometer. Peer: the same seed told 15 deg from the start."""

import math

import numpy as np

from benchmarks.tennis_court import run_sim
from fusion.frames import quat_to_euler
from fusion.robust import RobustNavigator, RobustSettings

DECLINATION_DEG = 15.0
T_CHANGE_S = 12.0


def _run(initial_deg: float, change: bool, scenario: str = "static"):
    nav = RobustNavigator(RobustSettings(gps_latency_s=0.0, declination_deg=initial_deg))
    rows, st = [], {"changed": False, "next": 0.0, "disturbed": 0}

    def hook(v, t_s):
        if change and not st["changed"] and t_s >= T_CHANGE_S:
            nav.set_declination_deg(DECLINATION_DEG)
            st["changed"] = True
        if t_s >= st["next"]:
            st["next"] = t_s + 0.1
            q = nav.attitude_wxyz()
            if q is None or nav._t_filt_ns is None:  # noqa: SLF001
                return
            tr = v.truth_at(nav._t_filt_ns)  # noqa: SLF001
            err = math.degrees(math.remainder(quat_to_euler(np.array(q))[2] - tr.yaw_rad, 2 * math.pi))
            rows.append((round(t_s, 1), err, math.degrees(nav.reported_yaw_std_rad()),
                         nav.mag.disturbed))

    run_sim(nav, 30.0, seed=3, hook=hook, gps=False, scenario=scenario,
            declination_deg=DECLINATION_DEG)
    return rows, nav


def test_declination_change_moves_the_yaw_at_once_and_is_no_disturbance():
    rows, nav = _run(0.0, change=True)
    peer, _ = _run(DECLINATION_DEG, change=False)
    before = [e for t, e, _, _ in rows if 8.0 <= t < T_CHANGE_S]
    assert before and all(abs(abs(e) - DECLINATION_DEG) < 3.0 for e in before)  # off by the declination
    peer_err = {t: e for t, e, _, _ in peer}
    after = [(t, e) for t, e, _, _ in rows if t >= T_CHANGE_S + 0.2]
    assert max(abs(e - peer_err[t]) for t, e in after) < 1.0  # as if told from the start
    assert not any(d for t, _, _, d in rows if t >= T_CHANGE_S)  # not a magnetic disturbance
    covered = np.mean([abs(e) <= 2.0 * sd for t, e, sd, _ in rows if t >= 5.0])
    assert covered >= 0.95, covered  # the error before the change is within the yaw sigma too
