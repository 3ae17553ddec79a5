"""Magnetic disturbances (issue 17): ``fusion.mag_control`` and the simulator's magnets.

The sweep: no GPS, the simulated vehicle at rest (``static``, facing north) and walking
(``tennis_court``, turning at the court's corners), a magnet fixed to the body
(``mag_magnet``) of 5, 10, 20, 40, 80 and 160 uT from 20 to 50 s, in process on the
simulated clock (``benchmarks.tennis_court.run_sim``: register-level MPU-9150 and AK8975
behind the real driver), seeded. Each run has two peers of the same seed, run alongside:

* *undisturbed*: no magnet;
* *gyro alone*: no magnet, and no magnetometer sample reaches the navigator during the
  window: the heading the gyro alone keeps over the disturbance.

Bounds:

* during the disturbance the heading error stays within the gyro-alone run's error plus
  ``DETECTION_MARGIN_DEG`` (the pull of the few updates before the step is seen). For the
  simulated MPU-9150 the gyro alone drifts, at rest, by 3-sigma about 0.43 deg over the
  30 s (rate noise 0.005 deg/s/sqrt(Hz): 0.03 deg; the 3 s calibration's bias error
  0.003 deg/s: 0.09 deg; its bias random walk 2e-5 rad/s/sqrt(s): 0.11 deg; sigma 0.14);
  walking, its scale-factor errors add with every turn;
* within 10 s after the magnet goes, the heading is within 2 deg of the undisturbed run
  (the simulator's residual iron error, about 2 deg at this seed, is the same in both);
* the reported yaw 1-sigma covers the error: >= 95 % of the samples within 2 sigma.
"""

import math

import numpy as np
import pytest

from benchmarks.tennis_court import run_sim
from drivers.sim.faults import Fault, _magnet, _structure, parse_fault
from fusion.frames import quat_to_euler
from fusion.mag_control import MagDisturbance, MagDisturbanceSettings
from fusion.robust import RobustNavigator, RobustSettings

T_ON_S, DUR_S, TOTAL_S = 20.0, 30.0, 62.0
STRENGTHS_UT = (5, 10, 20, 40, 80, 160)
DETECTION_MARGIN_DEG = 1.0
AFTER_DEG = 2.0
# The limit of detection: a field change whose heading effect stays below the heading
# tolerance (10 deg: a real magnetometer's own heading error moves by up to 6 deg with the
# orientation on BROAD's undisturbed trials) is not seen. It pulls the yaw by at most that
# effect, and the fusion (time constant ~20 s) follows part of it: bound half the
# tolerance plus the detection margin. Cases: a slowly rising earth-fixed field (its step
# grows slower than the reference follows), and a 5 uT body-fixed magnet while walking
# (at most 12.8 deg of heading, less at most headings). Measured: up to 4.9 deg.
UNDETECTABLE_MARGIN_DEG = 6.0


def _heading_rows(kind=None, strength=0.0, scenario="static", drop_mag=False, seed=3):
    """(t_s, heading error deg, reported yaw sigma deg) every 0.1 s, and the navigator."""
    nav = RobustNavigator(RobustSettings(gps_latency_s=0.0))
    if drop_mag:  # the gyro alone through the window
        on_mag = nav.on_mag
        clock = {"t": 0.0}

        def gated(t_ns, m):
            if not T_ON_S <= clock["t"] < T_ON_S + DUR_S:
                on_mag(t_ns, m)

        nav.on_mag = gated
    rows = []
    st = {"next": 0.0, "on": False, "off": False}
    fault = Fault(kind or "mag_magnet", T_ON_S, DUR_S, strength)

    def hook(v, t_s):
        if drop_mag:
            clock["t"] = t_s
        if kind is not None and not st["on"] and t_s >= T_ON_S:
            act = _magnet(v.i2c_bus, strength) if kind == "mag_magnet" else _structure(v.i2c_bus, fault)
            st["undo"] = act[1]
            act[0]()
            st["on"] = True
        if st["on"] and not st["off"] and t_s >= T_ON_S + DUR_S:
            st["undo"]()
            st["off"] = True
        if t_s >= st["next"]:
            st["next"] = t_s + 0.1
            q = nav.attitude_wxyz()
            if q is None or nav._t_filt_ns is None:  # noqa: SLF001 (the filter's time)
                return
            tr = v.truth_at(nav._t_filt_ns)  # noqa: SLF001
            yaw = quat_to_euler(np.array(q))[2]
            err = math.degrees(abs(math.remainder(yaw - tr.yaw_rad, 2 * math.pi)))
            rows.append((round(t_s, 1), err, math.degrees(nav.reported_yaw_std_rad())))

    run_sim(nav, TOTAL_S, seed=seed, hook=hook, gps=False, scenario=scenario)
    return rows, nav


@pytest.fixture(scope="module", params=["static", "tennis_court"])
def peers(request):
    scenario = request.param
    undisturbed = {t: e for t, e, _ in _heading_rows(scenario=scenario)[0]}
    gyro_alone = {t: e for t, e, _ in _heading_rows(scenario=scenario, drop_mag=True)[0]}
    return scenario, undisturbed, gyro_alone


def _check(rows, undisturbed, gyro_alone, margin_deg):
    during = [(t, e - gyro_alone[t]) for t, e, _ in rows if T_ON_S <= t < T_ON_S + DUR_S and t in gyro_alone]
    assert len(during) > 250
    worst = max(during, key=lambda r: r[1])
    assert worst[1] <= margin_deg, f"heading error above the gyro alone's by {worst[1]:.2f} deg at {worst[0]} s"
    after = [(t, abs(e - undisturbed[t])) for t, e, _ in rows
             if T_ON_S + DUR_S + 10.0 <= t < TOTAL_S and t in undisturbed]
    assert len(after) > 15
    worst = max(after, key=lambda r: r[1])
    assert worst[1] <= AFTER_DEG, f"10 s after the disturbance went: {worst[1]:.2f} deg from the undisturbed run at {worst[0]} s"
    covered = np.mean([e <= 2.0 * sd for t, e, sd in rows if t >= 5.0])
    assert covered >= 0.95, covered


# Known failures (issue 17 stays open): below the tolerances (heading 10 deg, field vector
# 14 % of |B|, 6.2 uT) a magnet is a hard-iron error the magnetometer cannot tell from its
# own: walking, the 5 uT magnet appears at a heading where its effect is under 10 deg and
# is followed; a slowly rising earth-fixed field is followed before it passes them. The
# yaw they pulled takes longer than 10 s to come back at the magnetometer's gain.
KNOWN_FAILURES = {("tennis_court", "mag_magnet", 5),
                  ("static", "mag_structure", 5), ("tennis_court", "mag_structure", 5),
                  ("tennis_court", "mag_structure", 20)}


def _known(request, scenario, kind, strength):
    """Runs the case anyway: strict, so one that starts to pass is reported."""
    if (scenario, kind, strength) in KNOWN_FAILURES:
        request.applymarker(pytest.mark.xfail(
            strict=True, reason="issue 17 open: a disturbance below the heading tolerance"))


@pytest.mark.parametrize("strength", STRENGTHS_UT)
def test_a_magnet_fixed_to_the_body_never_turns_the_heading(request, peers, strength):
    scenario, undisturbed, gyro_alone = peers
    _known(request, scenario, "mag_magnet", strength)
    rows, nav = _heading_rows("mag_magnet", strength, scenario)
    weak = scenario != "static" and strength < 10
    _check(rows, undisturbed, gyro_alone, UNDETECTABLE_MARGIN_DEG if weak else DETECTION_MARGIN_DEG)
    st = nav.mag.status
    if not weak:
        assert st.disturbed_samples > 0.5 * DUR_S * 50  # AK8975 at ~50 Hz: disturbed most of it
    assert st.new_fields == 0  # a body-fixed magnet never passes as a new earth field
    assert nav.health.yaw_resets_mag == 0


@pytest.mark.parametrize("strength", (5, 20, 80))
def test_an_earth_fixed_disturbance_passed_by(request, peers, strength):
    scenario, undisturbed, gyro_alone = peers
    _known(request, scenario, "mag_structure", strength)
    rows, nav = _heading_rows("mag_structure", strength, scenario)
    _check(rows, undisturbed, gyro_alone, UNDETECTABLE_MARGIN_DEG)
    assert nav.health.yaw_resets_mag == 0


def test_the_fault_specs_parse_with_a_strength():
    f = parse_fault("mag_magnet@12+30:40")
    assert (f.kind, f.start_s, f.duration_s, f.value) == ("mag_magnet", 12.0, 30.0, 40.0)
    assert parse_fault("mag_structure@5+10").value is None
    with pytest.raises(ValueError, match="takes no :VALUE"):
        parse_fault("gps_unplug@5+3:10")


# ------------------------------------------------------------------- the detector alone
B_UT, B_H_UT = math.hypot(22.0, 42.0), 22.0  # the simulator's field: 47.4 uT, 22 uT horizontal
DIP = math.atan2(42.0, 22.0)


def _feed(det, n, norm, dip, innov, dt=0.02, gyro=0.0, yaw_var=1e-4):
    out = None
    for _ in range(n):
        out = det.judge(dt, norm, dip, innov, yaw_var, gyro)
    return out


def _perpendicular_magnet(d_ut):
    """Norm, dip and heading turn of a horizontal magnet perpendicular to magnetic north."""
    h = math.hypot(B_H_UT, d_ut)
    return math.hypot(h, 42.0), math.atan2(42.0, h), math.atan2(d_ut, B_H_UT)


def test_a_magnet_is_not_let_in_where_its_heading_effect_happens_to_be_small():
    """A body-fixed magnet's heading effect comes and goes as the body turns (10 uT: 24 deg
    across north, 0 along it); its departure from the reference field vector stays |d|."""
    s = MagDisturbanceSettings()
    det = MagDisturbance(s)
    det.learn(B_UT, DIP)
    ref = (B_H_UT, 0.0, 42.0)  # NED, facing north

    def feed(n, innov, vec):
        out = None
        for _ in range(n):
            out = det.judge(0.02, math.sqrt(sum(x * x for x in vec)), math.atan2(vec[2], math.hypot(vec[0], vec[1])),
                            innov, 1e-4, 0.0, vec)
        return out

    assert not feed(100, 0.0, ref)
    turn = math.atan2(10.0, B_H_UT)  # 10 uT east: 24 deg of heading
    assert feed(10, turn, (B_H_UT, 10.0, 42.0)) and det.status.reason == "heading"
    # the body turned: the magnet now lies along north, no heading effect, +10 uT of norm
    assert feed(100, 0.0, (B_H_UT + 10.0, 0.0, 42.0))
    assert not feed(100, 0.0, ref)  # the magnet gone: back


def test_a_5_ut_magnet_across_north_is_seen_by_its_heading_not_by_norm_or_dip():
    norm, dip, turn = _perpendicular_magnet(5.0)
    assert abs(norm - B_UT) / B_UT < 0.006 and abs(math.degrees(dip - DIP)) < 0.7
    assert math.degrees(turn) == pytest.approx(12.8, abs=0.05)
    det = MagDisturbance(MagDisturbanceSettings())
    det.learn(B_UT, DIP)
    assert not _feed(det, 50, B_UT, DIP, 0.0)
    assert _feed(det, 3, norm, dip, turn)
    assert det.status.reason == "heading" and det.ambiguous_rad() > math.radians(6.0)


def test_a_swinging_field_never_counts_as_undisturbed():
    """A magnet near the sensor swings |m| through 20-64 uT (issue 17's held-out trial):
    samples that pass alone never make the field undisturbed, only min_undisturbed_s of
    them in a row."""
    det = MagDisturbance(MagDisturbanceSettings())
    det.learn(44.0, DIP)
    _feed(det, 20, 44.0, DIP, 0.0)
    t, seen, passing = 0.0, False, 0
    for _ in range(3000):  # 60 s at 50 Hz, the norm swinging at 0.7 Hz
        t += 0.02
        n = 42.0 + 22.0 * math.sin(2 * math.pi * 0.7 * t)
        passing += abs(n - 44.0) <= 0.2 * 44.0
        disturbed = det.judge(0.02, n, DIP, 0.0, 1e-4, 0.5)
        seen = seen or disturbed
        assert disturbed or not seen, t
    assert passing > 500  # many samples pass alone
    assert det.status.new_fields == 0


def test_a_new_field_is_accepted_only_while_rotating_with_it():
    s = MagDisturbanceSettings()
    det = MagDisturbance(s)
    det.learn(B_UT, DIP)
    _feed(det, 50, B_UT, DIP, 0.0)
    new = 0.7 * B_UT  # the sensor is now next to steel, for good
    assert _feed(det, int(2 * s.new_time_s / 0.02), new, DIP, 0.0, gyro=0.0)  # at rest: never
    assert _feed(det, int(0.9 * s.new_time_s / 0.02), new, DIP, 0.0, gyro=math.radians(30.0))
    assert not _feed(det, int(0.2 * s.new_time_s / 0.02), new, DIP, 0.0, gyro=math.radians(30.0))
    assert det.status.new_fields == 1 and det.status.ref_norm_ut == pytest.approx(new, rel=0.01)


def test_a_yaw_that_drifted_while_disturbed_meets_the_returning_field():
    """The heading tolerance grows with the yaw variance gained while disturbed."""
    det = MagDisturbance(MagDisturbanceSettings())
    det.learn(B_UT, DIP)
    _feed(det, 50, B_UT, DIP, 0.0, yaw_var=math.radians(1.0) ** 2)
    assert _feed(det, 500, 0.5 * B_UT, DIP, 0.0, yaw_var=math.radians(1.0) ** 2)
    drift = math.radians(8.0)  # more than the tolerance alone
    assert _feed(det, 5, B_UT, DIP, drift, yaw_var=math.radians(1.0) ** 2)
    assert not _feed(det, 50, B_UT, DIP, drift, yaw_var=math.radians(1.0) ** 2 + math.radians(3.0) ** 2)


def test_a_yaw_reset_moves_the_learned_innovation():
    det = MagDisturbance(MagDisturbanceSettings())
    det.learn(B_UT, DIP)
    _feed(det, 50, B_UT, DIP, 0.0)
    det.shift_heading(math.radians(90.0))  # the state's yaw was reset by +90 deg
    assert not _feed(det, 50, B_UT, DIP, math.radians(-90.0))


def test_a_silent_magnetometer_is_no_evidence_of_an_undisturbed_field():
    """The first sample after an IMU gap of 3 s must not clear a disturbance by itself."""
    det = MagDisturbance(MagDisturbanceSettings())
    det.learn(B_UT, DIP)
    _feed(det, 50, B_UT, DIP, 0.0)
    assert _feed(det, 10, 0.6 * B_UT, DIP, 0.0)
    assert det.judge(3.0, B_UT, DIP, 0.0, 1e-4, 0.0)  # one sample, 3 s later: still disturbed
    assert not _feed(det, 50, B_UT, DIP, 0.0)


def test_a_disturbance_is_kept_while_the_yaw_is_unknown():
    """After an IMU gap the yaw is lost; a magnet seen before it may match the yaw-free
    parts of the field at this attitude, and would then set a wrong yaw."""
    s = MagDisturbanceSettings()
    det = MagDisturbance(s)
    det.learn(B_UT, DIP)
    ref = (B_H_UT, 0.0, 42.0)
    for _ in range(100):
        det.judge(0.02, B_UT, DIP, 0.0, 1e-4, 0.0, ref)
    magnet = (B_H_UT, 10.0, 42.0)  # 10 uT east
    turn = math.atan2(10.0, B_H_UT)
    n = math.sqrt(sum(x * x for x in magnet))
    dip = math.atan2(42.0, math.hypot(magnet[0], magnet[1]))
    for _ in range(5):
        det.judge(0.02, n, dip, turn, 1e-4, 0.0, magnet)
    for _ in range(20):
        assert det.judge(0.02, n, dip, turn, 1e-4, 0.0, magnet)
    det.forget_heading()  # the IMU gap: the yaw is unknown
    # the body turned in the gap: the magnet (10 uT) now leaves |B_h| and the vertical as
    # learned, only the horizontal direction differs, which no test can see without a yaw
    m2 = (B_H_UT - 100.0 / (2 * B_H_UT), math.sqrt(100.0 - (100.0 / (2 * B_H_UT)) ** 2), 42.0)
    assert math.hypot(m2[0], m2[1]) == pytest.approx(B_H_UT)
    for _ in range(200):
        assert det.judge(0.02, B_UT, DIP, math.nan, 1e-4, 0.0, m2)
    det.heading_set()  # the GPS yaw estimator set the yaw; the magnet is gone
    assert not _feed_vec(det, 100, ref)


def _feed_vec(det, n, vec, innov=0.0):
    out = None
    norm = math.sqrt(sum(x * x for x in vec))
    dip = math.atan2(vec[2], math.hypot(vec[0], vec[1]))
    for _ in range(n):
        out = det.judge(0.02, norm, dip, innov, 1e-4, 0.0, vec)
    return out
