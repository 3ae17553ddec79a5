"""No state is final: the robust navigator recovers its own wrong yaw, on the real daemon
process (marker ``faults``).

Two daemons run side by side on the simulated car (``--scenario car_drive``: a block
driven at 10-15 m/s, corners at about 29-33 s, 40-44 s, 62-66 s, 74-78 s, 96-100 s):

- run A meets an IMU that stops answering for 3 s in the first corner (the car turns
  ~70 deg while nothing is integrated), then the test hook ``yaw_error_90`` on a straight
  and ``yaw_error_180`` before the fourth corner: the navigator's attitude is turned about
  the vertical without its covariance knowing (``drivers.sim.faults.NAV_FAULTS``);
- run B drives with a magnetometer that reads a hard-iron offset no calibration removed,
  for the whole drive (``mag_hard_iron``).

The heading error is measured against the simulator's truth recorded in the same log
(``/sim/truth``, 20 Hz), at every ``/nav/state``. Bounds (issue 11): < 5 deg within 10 s
of the IMU's return, < 5 deg within 20 s of a forced 90 or 180 deg error, and with the
wrong magnetometer the heading comes from GPS with the magnetometer flagged. A STATUSTEXT
names every yaw reset.
"""

import json
import math
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import REPO, companion_cmd, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

pytestmark = pytest.mark.faults

RUN_A_S = 102.0
FAULTS_A = ["imu_unresponsive@29.5+3", "yaw_error_90@50", "yaw_error_180@75"]
RUN_B_S = 80.0
FAULTS_B = ["mag_hard_iron@0+600"]
HEADING_OK_DEG = 5.0


def _start(tmp, faults, name):
    logdir = tmp / name
    logdir.mkdir()
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    cmd = companion_cmd("demo", "--duration", "600", "--profile", "robust", "--seed", "3",
                        "--scenario", "car_drive", "--endpoint", f"udpout:127.0.0.1:{port}",
                        "--log-dir", str(logdir))
    for f in faults:
        cmd += ["--fault", f]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return {"proc": proc, "listener": listener, "logdir": logdir, "texts": [], "t0": time.monotonic()}


def _poll(run):
    while True:
        m = run["listener"].recv_match(blocking=False)
        if m is None:
            return
        if m.get_type() == "STATUSTEXT":
            run["texts"].append((time.monotonic() - run["t0"], m.text))


def _finish(run):
    proc = run["proc"]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    _poll(run)
    run["listener"].close()
    (path,) = run["logdir"].glob("*.mcap")
    from mcap.reader import make_reader

    log: dict = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            log.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    run.update(rc=proc.returncode, out=out, err=err, log=log)
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recovery")
    a = _start(tmp, FAULTS_A, "a")
    b = _start(tmp, FAULTS_B, "b")
    t_end = {"a": a["t0"] + RUN_A_S, "b": b["t0"] + RUN_B_S}
    live = {"a": a, "b": b}
    done = {}
    try:
        while live:
            for k in list(live):
                _poll(live[k])
                assert live[k]["proc"].poll() is None, f"daemon {k} died: " + live[k]["proc"].stderr.read()
                if time.monotonic() >= t_end[k]:
                    done[k] = _finish(live.pop(k))
            time.sleep(0.05)
    finally:
        for r in live.values():
            r["proc"].kill()
    return done


def heading_errors(log):
    """[(log time ns, |yaw error| deg, heading_valid)] of every /nav/state against the
    truth interpolated at the state's time (yaw unwrapped before interpolating)."""
    truth = log["/sim/truth"]
    tt = np.array([d["t_mono_ns"] for _, d in truth], dtype=float)
    ty = np.unwrap([d["yaw_rad"] for _, d in truth])
    out = []
    for lt, d in log["/nav/state"]:
        t = float(d["t_mono_ns"])
        if not (tt[0] <= t <= tt[-1]):
            continue
        ref = float(np.interp(t, tt, ty))
        err = math.degrees(abs(math.remainder(d["yaw_rad"] - ref, 2 * math.pi)))
        out.append((lt, err, d["heading_valid"]))
    return out


def _log_time(log, text):
    return [lt for lt, d in log["/log"] if text in d.get("text", d.get("message", ""))]


def _window(errs, t_from, t_to):
    return [e for lt, e, _ in errs if t_from <= lt < t_to]


def test_both_daemons_ran_and_exited_cleanly(runs):
    for k, r in runs.items():
        assert r["rc"] == 0, (k, r["err"][-2000:])
        assert "Traceback" not in r["err"], (k, r["err"][-2000:])


def test_heading_recovers_within_10_s_of_an_imu_outage_at_a_corner(runs):
    log = runs["a"]["log"]
    errs = heading_errors(log)
    (t_back,) = _log_time(log, "IMU regained")[:1]
    (t_next,) = _log_time(log, "navigator yaw rotated by +90")
    after = _window(errs, t_back + 10e9, t_next)
    assert len(after) > 40
    assert max(after) < HEADING_OK_DEG, max(after)
    # never left at its value from before the gap: the first heading reported valid
    # after the return is already close
    valid = [e for lt, e, ok in errs if t_back <= lt < t_next and ok]
    assert valid and valid[0] < 10.0, valid[:5]


@pytest.mark.parametrize("deg", [90, 180])
def test_a_forced_yaw_error_is_recovered_within_20_s(runs, deg):
    log = runs["a"]["log"]
    errs = heading_errors(log)
    (t_fault,) = _log_time(log, f"navigator yaw rotated by +{deg}")
    right_after = _window(errs, t_fault + 0.2e9, t_fault + 1e9)
    assert right_after and min(right_after) > deg - 20  # the hook did corrupt the state
    t_next = min([t for t in _log_time(log, "navigator yaw rotated by") if t > t_fault] or [math.inf])
    later = _window(errs, t_fault + 20e9, t_next)
    assert len(later) > 40 and max(later) < HEADING_OK_DEG, max(later)


def test_every_yaw_reset_is_announced_and_counted(runs):
    r = runs["a"]
    resets = [t for t, s in r["texts"] if s.startswith("yaw reset from")]
    assert len(resets) >= 3, r["texts"]
    flags = r["log"]["/nav/health"][-1][1]["flags"]
    assert flags["yaw_resets_gps"] + flags["yaw_resets_mag"] >= 3
    assert flags["attitude_restarts"] >= 1


def test_a_wrong_magnetometer_is_flagged_and_the_heading_comes_from_gps(runs):
    r = runs["b"]
    log = r["log"]
    errs = heading_errors(log)
    t0 = log["/nav/state"][0][0]
    late = [e for lt, e, _ in errs if lt > t0 + 50e9]
    assert len(late) > 100 and max(late) < HEADING_OK_DEG, max(late)
    flags = log["/nav/health"][-1][1]["flags"]
    assert flags["mag_inconsistent"] and flags["mag_inconsistent_count"] >= 1
    assert flags["heading_source"] == "gps_yaw"
    assert any(s.startswith("magnetometer heading disagrees") for _, s in r["texts"]), r["texts"]
    # while the heading is reported valid it is right (no confident wrong yaw)
    valid_late = [e for lt, e, ok in errs if ok and lt > t0 + 50e9]
    assert valid_late and max(valid_late) < HEADING_OK_DEG
