"""No state is final (issue 11): the robust navigator recovers its own wrong yaw, in-process
on the simulated car (``benchmarks.tennis_court.run_sim``: register-level IMU behind the
real driver, NMEA GPS, a simulated clock), seeded. The same cases run on the real daemon
process in ``test_faults_recovery.py``; here the magnetometer can be switched off, so the
GPS-velocity yaw estimator (EKF-GSF) and the persistent-rejection resets are tested alone.

The car (``car_drive``): rest to 9 s, accelerates to 15 m/s, corners at about 29-33 s,
40-44 s, 62-66 s, 74-78 s, 96-100 s. Heading error = estimate yaw - simulator truth yaw.
"""

import math

import numpy as np
import pytest

from benchmarks.tennis_court import run_sim
from drivers.sim.faults import MAG_FAULT_HARD_IRON_UT
from fusion.robust import RobustNavigator, RobustSettings

HEADING_OK_DEG = 5.0


class Probe:
    """A run_sim hook: faults at their times, and (t_s, yaw error deg, heading_valid)
    every 0.1 s of simulated time; ``detail`` also has the reported yaw 1-sigma (deg) and
    whether the GPS yaw estimator is valid: (t_s, error, sigma, heading_valid, gps_yaw_valid)."""

    def __init__(self, nav, actions):
        self.nav = nav
        self.actions = sorted(actions, key=lambda a: a[0])  # [(t_s, callable(vehicle, nav))]
        self.rows = []
        self.detail = []
        self.restarts = []  # (t_s, health.attitude_restarts)
        self._next = 0.0

    def __call__(self, v, t_s):
        while self.actions and self.actions[0][0] <= t_s:
            self.actions.pop(0)[1](v, self.nav)
        if t_s >= self._next:
            self._next = t_s + 0.1
            est = self.nav.estimate()
            if est is not None:
                tr = v.truth_at(est.t_mono_ns)
                err = math.degrees(abs(math.remainder(est.yaw_rad - tr.yaw_rad, 2 * math.pi)))
                self.rows.append((t_s, err, est.heading_valid))
                self.detail.append((t_s, err, math.degrees(est.yaw_std_rad), est.heading_valid,
                                    self.nav.health.gps_yaw_valid))
                self.restarts.append((t_s, self.nav.health.attitude_restarts))

    def errors(self, t_from, t_to):
        return [e for t, e, _ in self.rows if t_from <= t < t_to]


def _run(settings, actions, duration_s, seed=3, scenario="car_drive"):
    nav = RobustNavigator(settings)
    probe = Probe(nav, actions)
    run_sim(nav, duration_s, seed=seed, hook=probe, scenario=scenario, gps_rate_hz=10.0)
    return nav, probe


def _yaw_error(deg):
    return lambda v, nav: nav.perturb_yaw(math.radians(deg))


def _imu(flag):
    return lambda v, nav: v.i2c_bus.set_unresponsive(flag)


NO_MAG = RobustSettings(use_mag=False, gps_latency_s=0.0)


@pytest.fixture(scope="module")
def no_mag_run():
    return _run(NO_MAG, [(29.5, _imu(True)), (32.5, _imu(False)),
                         (50.0, _yaw_error(90.0)), (75.0, _yaw_error(180.0))], 100.0)


def test_without_a_magnetometer_the_yaw_comes_from_gps(no_mag_run):
    nav, probe = no_mag_run
    # aligned while driving the first straight, right from then on
    assert max(probe.errors(20.0, 29.0)) < HEADING_OK_DEG


def test_imu_gap_at_a_corner_without_magnetometer(no_mag_run):
    nav, probe = no_mag_run
    after = probe.errors(42.5, 50.0)  # 10 s after the IMU's return
    assert len(after) > 60 and max(after) < HEADING_OK_DEG, max(after)
    assert nav.health.attitude_restarts == 1
    # never a confident wrong yaw around the gap
    valid = [e for t, e, ok in probe.rows if 32.5 <= t < 50.0 and ok]
    assert valid and max(valid) < 10.0, max(valid)


@pytest.mark.parametrize("t_fault,deg", [(50.0, 90.0), (75.0, 180.0)])
def test_forced_yaw_error_without_magnetometer(no_mag_run, t_fault, deg):
    nav, probe = no_mag_run
    assert min(probe.errors(t_fault + 0.1, t_fault + 0.5)) > deg - 20  # corrupted
    later = probe.errors(t_fault + 20.0, t_fault + 25.0)
    assert len(later) > 40 and max(later) < HEADING_OK_DEG, max(later)


def test_yaw_resets_are_counted(no_mag_run):
    nav, _ = no_mag_run
    h = nav.health
    assert h.yaw_resets_gps >= 3 and h.yaw_resets_mag == 0  # gap, 90, 180
    assert not h.yaw_recovering
    assert h.gps_yaw_valid and abs(math.remainder(h.gps_yaw_rad - nav.ekf.yaw_rad, 2 * math.pi)) < 0.1


def test_a_wrong_hard_iron_offset_is_flagged_and_gps_takes_the_heading():
    def hard_iron(v, nav):
        v.i2c_bus.mag.fault_hard_iron_ut = np.asarray(MAG_FAULT_HARD_IRON_UT, float)

    nav, probe = _run(RobustSettings(gps_latency_s=0.0), [(0.0, hard_iron)], 70.0)
    h = nav.health
    assert h.mag_inconsistent and h.mag_inconsistent_count >= 1
    assert h.heading_source == "gps_yaw"
    late = probe.errors(30.0, 70.0)
    assert len(late) > 300 and max(late) < HEADING_OK_DEG, max(late)


def test_with_a_good_magnetometer_nothing_is_reset():
    nav, probe = _run(RobustSettings(gps_latency_s=0.0), [], 70.0, seed=5)
    h = nav.health
    assert not h.mag_inconsistent and h.yaw_resets_gps == 0 and h.yaw_resets_mag == 0
    assert h.heading_source == "mag"
    assert max(probe.errors(12.0, 70.0)) < HEADING_OK_DEG


def test_heading_is_not_reported_while_recovering_or_too_uncertain():
    """GPS_INPUT.yaw carries a heading only when ``heading_valid``: the yaw's 1-sigma below
    ``fusion.heading_max_std_deg`` and no recovery in progress."""
    import dataclasses

    from companion.config import Config
    from companion.daemon import make_navigator
    from mavlink_bridge.messages import CDEG_UNKNOWN, gps_input_fields

    cfg = Config()
    cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, heading_max_std_deg=0.5))
    strict = make_navigator(cfg)
    assert strict.settings.heading_valid_max_std_rad == pytest.approx(math.radians(0.5))
    nav, probe = _run(NO_MAG, [(29.5, _imu(True)), (32.5, _imu(False))], 40.0)
    # right after the IMU's return (the attitude restarted) no heading is claimed until a
    # source sets it again
    t_restart = min(t for t, n in probe.restarts if n >= 1)
    assert not any(ok for t, _, ok in probe.rows if t_restart <= t < t_restart + 0.2)
    est = nav.estimate()
    assert est.heading_valid and est.yaw_std_rad < math.radians(5.0)
    assert gps_input_fields(est, 0)["yaw"] != CDEG_UNKNOWN
    nav._heading_lost("test")  # noqa: SLF001 - a recovery in progress
    est = nav.estimate()
    assert not est.heading_valid and gps_input_fields(est, 0)["yaw"] == CDEG_UNKNOWN


def _mag_offset(on):
    def act(v, nav):
        v.i2c_bus.mag.fault_hard_iron_ut = np.asarray(
            MAG_FAULT_HARD_IRON_UT if on else (0.0, 0.0, 0.0), float)
    return act


def _walk_with_mag_offset_from(t_fault_s, duration_s=45.0, t_fault_end_s=None, imu_gap=None):
    """The tennis-court walk (rest to ~9 s, a straight at 1.4 m/s, the first turn at ~24 s:
    the GPS yaw estimator cannot converge before it), with the hard-iron offset switched on
    at ``t_fault_s`` (and off at ``t_fault_end_s``). Rows: ``Probe.detail``."""
    actions = [] if t_fault_s is None else [(t_fault_s, _mag_offset(True))]
    if t_fault_end_s is not None:
        actions.append((t_fault_end_s, _mag_offset(False)))
    if imu_gap is not None:
        actions += [(imu_gap[0], _imu(True)), (imu_gap[1], _imu(False))]
    nav, probe = _run(RobustSettings(gps_latency_s=0.0), actions, duration_s,
                      scenario="tennis_court")
    return nav, probe.detail


def test_an_iron_offset_appearing_mid_walk_is_never_reported_as_a_good_heading():
    """The magnetometer is the only yaw source on a straight walk (yaw is not observable
    from GPS without a turn); an offset that appears then would pull the yaw ~30 deg off
    (it did before the heading-innovation test of issue 17; now it is not fused). Its
    error is not averaged away by more updates, so an unconfirmed magnetometer heading is
    reported with >= 15 deg 1-sigma and never as heading_valid (GPS_INPUT.yaw stays
    0 = unknown); once the first turn lets the GPS yaw estimator converge, the heading
    comes from GPS and the magnetometer, contradicting it, is not fused (nor flagged late
    and fused in the meantime)."""
    nav, rows = _walk_with_mag_offset_from(5.0)
    # the offset steps the heading innovation by ~40 deg: judged disturbed at once
    # (fusion.mag_control), never fused; before issue 17 it pulled the yaw 20-30 deg off
    assert max(e for t, e, *_ in rows if 5.0 <= t < 24.0) < HEADING_OK_DEG
    assert nav.health.mag_disturbed_count > 0
    bad_valid = [(t, e) for t, e, _, ok, _ in rows if ok and e > 10.0]
    assert not bad_valid, bad_valid[:5]
    covered = [e / sd for t, e, sd, _, _ in rows if t >= 5.0]
    assert max(covered) < 2.5, max(covered)  # the reported 1-sigma covers the error
    t_gsf = min(t for t, *_, g in rows if g)
    late = [e for t, e, *_ in rows if t >= t_gsf + 10.0]
    assert len(late) > 50 and max(late) < HEADING_OK_DEG, max(late)
    assert nav.health.heading_source == "gps_yaw"


def test_a_magnetometer_heading_is_valid_once_gps_has_confirmed_it():
    nav, rows = _walk_with_mag_offset_from(None, 40.0)
    assert all(e < HEADING_OK_DEG for t, e, *_ in rows if t >= 4.0)
    # before the first turn nothing has confirmed the magnetometer: honest, not valid
    assert not any(ok for t, _, _, ok, g in rows if 4.0 <= t < 20.0)
    assert all(sd >= 15.0 for t, _, sd, _, g in rows if 4.0 <= t < 20.0)
    t_gsf = min(t for t, *_, g in rows if g)
    assert t_gsf < 30.0
    after = [(sd, ok) for t, _, sd, ok, _ in rows if t >= t_gsf + 2.0]
    assert after and all(ok and sd < 5.0 for sd, ok in after)
    assert nav.health.heading_source == "mag" and not nav.health.mag_inconsistent


def test_after_a_wrong_magnetometer_and_an_imu_gap_the_reported_heading_covers_its_error():
    """The offset from 5 to 25 s, the IMU silent from 18 to 21 s (the yaw restarts from the
    still-wrong magnetometer); after the first turn the GPS yaw estimator and the mended
    magnetometer agree while the state's yaw is still walking back: its reported 1-sigma is
    at least half its distance to the GPS estimate, so no heading_valid estimate is more
    than 2.5 sigma or 10 deg off, and none is valid before the GPS estimate converged."""
    _, rows = _walk_with_mag_offset_from(5.0, 45.0, t_fault_end_s=25.0, imu_gap=(18.0, 21.0))
    valid = [(t, e, sd) for t, e, sd, ok, _ in rows if ok and t >= 5.0]
    assert valid, "never valid again"
    assert all(e < 10.0 and e < 2.5 * sd for _, e, sd in valid), \
        max(valid, key=lambda r: r[1] / r[2])
    t_gsf = min(t for t, *_, g in rows if g and t >= 21.0)
    assert min(t for t, *_ in valid) >= t_gsf
    # the offset was seen before the gap: its heading does not set the yaw after it
    # (the disturbance is kept while the yaw is unknown; fusion.mag_control)
    assert max(e for t, e, *_ in rows if 21.5 <= t < 25.0) < HEADING_OK_DEG


def test_at_rest_with_a_hard_iron_offset_no_yaw_is_claimed():
    """Issue 11's note / issue 17: a vehicle at rest with an uncalibrated hard-iron offset
    from power-on (``MAG_FAULT_HARD_IRON_UT``, up to ~55 deg of heading). Nothing at rest can
    tell that heading from a good one: the offset is in the reference the magnetometer
    learned, and the GPS yaw estimator needs motion. The heading stays unverified (reported
    1-sigma >= 15 deg), never ``heading_valid``, so GPS_INPUT carries no yaw (measured:
    error up to 38 deg, sigma 15 deg)."""
    from mavlink_bridge.messages import CDEG_UNKNOWN, gps_input_fields

    def hard_iron(v, nav):
        v.i2c_bus.mag.fault_hard_iron_ut = np.asarray(MAG_FAULT_HARD_IRON_UT, float)

    nav, probe = _run(RobustSettings(gps_latency_s=0.0), [(0.0, hard_iron)], 60.0, scenario="static")
    assert len(probe.detail) > 400
    assert max(e for _, e, *_ in probe.detail) > 20.0  # the offset does turn the heading
    assert not any(ok for _, _, _, ok, _ in probe.detail)
    assert min(sd for _, _, sd, _, _ in probe.detail) >= 15.0
    assert gps_input_fields(nav.estimate(), 0)["yaw"] == CDEG_UNKNOWN
