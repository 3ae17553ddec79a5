"""``companion calibrate imu|mag``: guided installation calibration, written as a
versioned JSON ``CalibrationSet`` (see docs/calibration.md).

- ``imu``: gyro bias at rest, then ``len(POSES)`` (12) static poses (6 faces, 6 tilted)
  prompted one by one; each is ``--pose-seconds`` (2 s) of samples after a settling
  time, checked for stillness (per-axis std of accel and gyro) and for being a new
  direction, and redone if not. ``fit_accel_poses`` (full model) gives ``T`` and ``b``.
- ``mag``: the person turns the unit slowly through all orientations while a live line
  shows octants and sphere bins covered; it stops when the coverage suffices (or after
  ``--duration``). ``fit_mag_ellipsoid`` gives the hard and soft iron.

The result is merged with the other half of an existing file (``imu`` keeps its mag
part and vice versa) and written atomically (tmp + fsync + rename, mode 0644) to
``--out``, else ``fusion.calibration_file`` of the config, else
``/var/lib/gps-ins-companion/calibration.json``. A "poor" verdict is not written
unless ``--force``.

``--sim``: a simulated MPU-9150 (``drivers.sim``) on a ``PoseTrajectory`` that this
command turns into each requested pose (and tumbles for ``mag``); the clock is simulated
and advanced by the command, so the whole procedure runs in seconds on any machine. The
unit is the demo's: the same error model and seed as ``companion demo --seed N``'s
vehicle (``SimVehicle``'s default, ``ErrorModel.default(seed)``), so ``companion demo
--calibration FILE`` applies the result to the unit it was measured on. ``--sim-raw``
models a raw installation instead (``calibration_demo_error_model``: accelerometer
scale +-2 %, bias +-0.3 m/s^2, hard iron +-15 uT), to see a fit remove large errors; its
result belongs to that unit, not to the demo's. Without ``--out`` a simulated calibration
goes to ``./calibration-sim.json``, never to the daemon's file.

Exit codes: 0 written (good or acceptable, or poor with ``--force``), 1 poor / aborted /
device error, 2 bad configuration or arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from companion.atomic import write_atomic  # re-exported (tests, older callers)

DEFAULT_CALIBRATION_FILE = "/var/lib/gps-ins-companion/calibration.json"
SIM_DEFAULT_OUT = "calibration-sim.json"
STANDARD_GRAVITY_M_S2 = 9.80665
NS_PER_S = 1_000_000_000

# (prompt, up direction in sensor axes: the chip axis that should point up)
_S = 1.0 / math.sqrt(2.0)
POSES: list[tuple[str, tuple[float, float, float]]] = [
    ("Place the unit level, component side up (chip +z up)", (0.0, 0.0, 1.0)),
    ("Turn it upside down, component side down (chip +z down)", (0.0, 0.0, -1.0)),
    ("Stand it on its left side (chip +y axis pointing down)", (0.0, -1.0, 0.0)),
    ("Stand it on its right side (chip +y axis pointing up)", (0.0, 1.0, 0.0)),
    ("Stand it on its front edge, nose down (chip +x axis pointing down)", (-1.0, 0.0, 0.0)),
    ("Stand it on its back edge, nose up (chip +x axis pointing up)", (1.0, 0.0, 0.0)),
    ("Component side up, tilted about 45 deg nose up (prop the front edge)", (_S, 0.0, _S)),
    ("Component side up, tilted about 45 deg onto its left side", (0.0, -_S, _S)),
    ("Component side down, tilted about 45 deg nose down", (-_S, 0.0, -_S)),
    ("Component side down, tilted about 45 deg onto its right side", (0.0, _S, -_S)),
    ("On its left side, tilted about 45 deg nose up", (_S, -_S, 0.0)),
    ("On its right side, tilted about 45 deg nose down", (-_S, _S, 0.0)),
]

# Stillness: per-axis std over a pose window. The MPU-9150 noise at DLPF 3 is ~0.026 m/s^2
# and ~0.0006 rad/s per sample; a unit resting on a table stays well below these limits,
# one held in the hand or still rocking does not.
STILL_ACCEL_STD_M_S2 = 0.08
STILL_GYRO_STD_RAD_S = 0.01
MAX_ATTEMPTS = 3  # per pose, then the procedure is aborted
MIN_POSE_SEPARATION_DEG = 10.0  # a pose closer than this to an accepted one is redone
WRONG_POSE_WARN_DEG = 35.0  # farther than this from the requested pose: a warning only

# Verdict thresholds, accelerometer (residual RMS of |u| - g; 1-sigma of the fit)
ACCEL_GOOD = {"rms_m_s2": 0.02, "T_std": 0.002, "bias_std_m_s2": 0.01}
ACCEL_ACCEPTABLE = {"rms_m_s2": 0.05, "T_std": 0.005, "bias_std_m_s2": 0.03}
# Verdict thresholds, magnetometer (residual RMS of |W (m - c)| - B; coverage of the sphere)
MAG_GOOD = {"rms_ut": 1.0, "coverage": 0.5, "octants": 8}
MAG_ACCEPTABLE = {"rms_ut": 2.5, "coverage": 0.3, "octants": 6}
MAG_STOP_COVERAGE = 0.6  # live coverage at which the collection stops (with all 8 octants)
MAG_MIN_S = 15.0  # collect at least this long
MAG_MIN_SAMPLES = 200


class CalibrationAborted(Exception):
    """The procedure cannot go on (pose never still, no input, too few samples)."""


# ---------------------------------------------------------------- devices
class _FakeClock:
    """Simulated monotonic clock: ``sleep`` advances it instantly."""

    def __init__(self, start_ns: int = 1_000 * NS_PER_S):
        self.now_ns = int(start_ns)

    def clock_ns(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += max(1, int(round(seconds * NS_PER_S)))


class Device:
    """The MPU-9150 driver plus its clock, and in ``--sim`` the pose-holding vehicle."""

    def __init__(self, driver, clock_ns: Callable[[], int], sleep: Callable[[float], None],
                 *, pose_traj=None, vehicle=None, description: str = ""):
        self.driver = driver
        self.clock_ns = clock_ns
        self.sleep = sleep
        self.pose_traj = pose_traj
        self.vehicle = vehicle
        self.description = description
        self._shake_next = False

    @property
    def simulated(self) -> bool:
        return self.pose_traj is not None

    def sim_t_s(self) -> float:
        return (self.clock_ns() - self.vehicle.t0_ns) / NS_PER_S

    def sim_pose(self, up_sensor, yaw_rad: float, shake: bool = False) -> None:
        if self.pose_traj is None:
            return
        t = self.sim_t_s()
        self.pose_traj.hold_up(t, up_sensor, yaw_rad)
        if shake:
            self.pose_traj.shake(t)

    def sim_tumble(self) -> None:
        if self.pose_traj is not None:
            self.pose_traj.tumble(self.sim_t_s())

    def collect(self, seconds: float, progress: Callable[[float, list, list], None] | None = None,
                stop: Callable[[float, list, list], bool] | None = None):
        """(imu samples, mag samples) over ``seconds`` (or until ``stop`` says so)."""
        from drivers.samples import MagSample

        imu: list = []
        mag: list = []
        t0 = self.clock_ns()
        last_progress = -1.0
        while True:
            elapsed = (self.clock_ns() - t0) / NS_PER_S
            if elapsed >= seconds or (stop is not None and stop(elapsed, imu, mag)):
                return imu, mag
            for s in self.driver.poll():
                (mag if isinstance(s, MagSample) else imu).append(s)
            if progress is not None and elapsed - last_progress >= 0.25:
                last_progress = elapsed
                progress(elapsed, imu, mag)
            self.sleep(self.driver.next_wait_s())

    def wait(self, seconds: float) -> None:
        """Let time pass while draining the chip (settling after a pose change)."""
        self.collect(seconds)

    def close(self) -> None:
        try:
            self.driver.close()
        finally:
            if self.vehicle is not None:
                self.vehicle.stop()


def _mpu_config(cfg, *, mag: bool):
    from drivers.mpu9150 import Mpu9150Config

    return Mpu9150Config(
        accel_range_g=cfg.imu.accel_range_g,
        gyro_range_dps=cfg.imu.gyro_range_dps,
        dlpf_cfg=cfg.imu.dlpf_cfg,
        sample_rate_hz=cfg.imu.sample_rate_hz,
        mag_rate_hz=cfg.imu.mag_rate_hz if mag else 0.0,
        address=cfg.imu.address,
    )


def open_device(cfg, *, sim: bool, mag: bool, seed: int = 0, sim_raw: bool = False) -> Device:
    """The configured MPU-9150 (``imu.bus``, ``imu.address``, ranges), or the simulator:
    the demo's unit of ``seed``, or with ``sim_raw`` a raw installation (module doc)."""
    from drivers.mpu9150 import Mpu9150Driver

    mcfg = _mpu_config(cfg, mag=mag)
    if sim:
        from drivers.sim.poses import PoseTrajectory, calibration_demo_error_model
        from drivers.sim.vehicle import SimVehicle

        clock = _FakeClock()
        traj = PoseTrajectory(mounting=cfg.imu.mounting)
        # error_model None: SimVehicle's default for ``seed``, the demo vehicle's own unit
        vehicle = SimVehicle(scenario=traj, clock_ns=clock.clock_ns, seed=seed, mounting=cfg.imu.mounting,
                             imu_rate_hz=cfg.imu.sample_rate_hz,
                             error_model=calibration_demo_error_model(seed) if sim_raw else None)
        drv = Mpu9150Driver(vehicle.i2c_bus, mcfg, clock_ns=clock.clock_ns, sleep=clock.sleep)
        unit = ("raw installation errors" if sim_raw
                else "the unit of `companion demo --seed " + str(seed) + "`")
        dev = Device(drv, clock.clock_ns, clock.sleep, pose_traj=traj, vehicle=vehicle,
                     description=f"simulated MPU-9150 ({unit}, seed {seed})")
    else:
        from drivers.i2c import open_smbus

        bus_spec = cfg.imu.bus
        bus = open_smbus(int(bus_spec) if bus_spec.isdigit() else bus_spec)
        drv = Mpu9150Driver(bus, mcfg)
        dev = Device(drv, time.monotonic_ns, time.sleep,
                     description=f"MPU-9150 at 0x{cfg.imu.address:02X} on {bus_spec}")
    drv.open()
    if mag and not drv.has_magnetometer:
        dev.close()
        raise CalibrationAborted("no AK8975 magnetometer answers (an MPU-6050?)")
    return dev


# ---------------------------------------------------------------- console
class Console:
    """Prompts and progress lines. ``assume_yes``: never wait for Enter."""

    def __init__(self, out=None, inp=None, assume_yes: bool = False):
        self.out = out if out is not None else sys.stdout
        self.inp = inp if inp is not None else sys.stdin
        self.assume_yes = assume_yes
        self.tty = hasattr(self.out, "isatty") and self.out.isatty()

    def say(self, line: str = "") -> None:
        print(line, file=self.out, flush=True)

    def prompt(self, text: str) -> None:
        if self.assume_yes:
            self.say(f"{text}.")
            return
        print(f"{text}, then press Enter (Ctrl-C aborts) ", end="", file=self.out, flush=True)
        line = self.inp.readline()
        if not line:
            raise CalibrationAborted("no input (end of file): run with --yes for unattended use")

    def progress(self, text: str) -> None:
        if self.tty:
            print(f"\r\x1b[K  {text}", end="", file=self.out, flush=True)

    def end_progress(self) -> None:
        if self.tty:
            print("\r\x1b[K", end="", file=self.out, flush=True)


def _bar(frac: float, width: int = 20) -> str:
    n = max(0, min(width, int(round(frac * width))))
    return "[" + "#" * n + "-" * (width - n) + "]"


def _fmt3(v, fmt: str = "{:+.4f}") -> str:
    return "(" + ", ".join(fmt.format(float(x)) for x in v) + ")"


# ---------------------------------------------------------------- imu procedure
@dataclasses.dataclass
class PoseStats:
    n: int
    accel_mean: tuple
    accel_std_max: float
    gyro_mean: tuple
    gyro_std_max: float
    saturated: int

    def still(self, expected_n: int) -> tuple[bool, str]:
        if self.n < max(10, int(0.8 * expected_n)):
            return False, f"only {self.n} samples (expected ~{expected_n})"
        if self.saturated:
            return False, f"{self.saturated} saturated samples"
        if self.accel_std_max > STILL_ACCEL_STD_M_S2:
            return False, f"accel std {self.accel_std_max:.3f} m/s^2 > {STILL_ACCEL_STD_M_S2}"
        if self.gyro_std_max > STILL_GYRO_STD_RAD_S:
            return False, f"gyro std {self.gyro_std_max:.4f} rad/s > {STILL_GYRO_STD_RAD_S}"
        return True, "still"


def _pose_stats(imu: list) -> PoseStats:
    import numpy as np

    from drivers.samples import ImuFlags

    bad = ImuFlags.ACCEL_SATURATED | ImuFlags.GYRO_SATURATED
    sat = sum(1 for s in imu if s.flags & bad)
    good = [s for s in imu if not s.flags & bad]
    if len(good) < 2:
        return PoseStats(len(good), (math.nan,) * 3, math.inf, (math.nan,) * 3, math.inf, sat)
    a = np.array([s.accel_m_s2 for s in good])
    g = np.array([s.gyro_rad_s for s in good])
    return PoseStats(len(good), tuple(a.mean(0)), float(a.std(0, ddof=1).max()),
                     tuple(g.mean(0)), float(g.std(0, ddof=1).max()), sat)


def _collect_still(dev: Device, con: Console, seconds: float, settle_s: float, label: str) -> tuple[PoseStats, list]:
    dev.wait(settle_s)

    def prog(el, imu, mag):
        con.progress(f"{label}: {_bar(el / seconds)} {el:4.1f}/{seconds:.1f} s, {len(imu)} samples")

    imu, _ = dev.collect(seconds, progress=prog)
    con.end_progress()
    return _pose_stats(imu), imu


def accel_verdict(fit) -> tuple[str, str]:
    """("good" | "acceptable" | "poor", the figures and thresholds)."""
    import numpy as np

    nT = 6 if fit.model == "full" else 3
    t_std = float(np.max(fit.param_std[:nT]))
    b_std = float(np.max(fit.param_std[nT:]))
    figs = (f"residual RMS {fit.rms_residual_m_s2:.4f} m/s^2, T 1-sigma {t_std:.5f}, "
            f"bias 1-sigma {b_std:.4f} m/s^2")
    level = "poor"
    for name, th in (("good", ACCEL_GOOD), ("acceptable", ACCEL_ACCEPTABLE)):
        if fit.rms_residual_m_s2 <= th["rms_m_s2"] and t_std <= th["T_std"] and b_std <= th["bias_std_m_s2"]:
            level = name
            break
    th = (f"good: RMS <= {ACCEL_GOOD['rms_m_s2']} m/s^2, T 1-sigma <= {ACCEL_GOOD['T_std']}, "
          f"bias 1-sigma <= {ACCEL_GOOD['bias_std_m_s2']} m/s^2; acceptable: <= {ACCEL_ACCEPTABLE['rms_m_s2']}"
          f" / {ACCEL_ACCEPTABLE['T_std']} / {ACCEL_ACCEPTABLE['bias_std_m_s2']}")
    return level, f"{figs} ({th})"


def mag_verdict(fit) -> tuple[str, str]:
    figs = (f"residual RMS {fit.rms_residual_ut:.2f} uT, {fit.octants_covered}/8 octants, "
            f"{fit.sphere_coverage:.0%} of the sphere")
    level = "poor"
    for name, th in (("good", MAG_GOOD), ("acceptable", MAG_ACCEPTABLE)):
        if (fit.rms_residual_ut <= th["rms_ut"] and fit.sphere_coverage >= th["coverage"]
                and fit.octants_covered >= th["octants"]):
            level = name
            break
    th = (f"good: RMS <= {MAG_GOOD['rms_ut']} uT, coverage >= {MAG_GOOD['coverage']:.0%}, 8 octants; "
          f"acceptable: <= {MAG_ACCEPTABLE['rms_ut']} uT, >= {MAG_ACCEPTABLE['coverage']:.0%}, "
          f">= {MAG_ACCEPTABLE['octants']} octants")
    return level, f"{figs} ({th})"


def run_imu(dev: Device, con: Console, *, gravity_m_s2: float, pose_seconds: float = 2.0,
            rest_seconds: float = 3.0, sim_shake_pose: int | None = None):
    """The guided gyro-bias + static-pose procedure; returns (fit, gyro_bias, attempts)."""
    import numpy as np

    from fusion.calibration import CalibrationSettings, RestCalibrator
    from fusion.calibration_fit import fit_accel_poses

    settle = 0.5 if dev.simulated else 1.0
    rate = dev.driver.config.sample_rate_hz
    n_steps = len(POSES) + 1
    # -- step 1: gyro bias at rest
    gyro_bias = None
    for attempt in range(1, MAX_ATTEMPTS + 1):
        con.prompt(f"step 1/{n_steps}: gyro bias. {POSES[0][0]}, on a steady surface, and do not touch it")
        dev.sim_pose(POSES[0][1], 0.0, shake=(sim_shake_pose == 0 and attempt == 1))
        st, imu = _collect_still(dev, con, rest_seconds, settle, "rest")
        ok, why = st.still(int(rest_seconds * rate))
        if ok:
            rc = RestCalibrator(CalibrationSettings(duration_s=rest_seconds, method="mean"))
            for s in imu:
                rc.add(s.t_mono_ns, np.asarray(s.accel_m_s2), np.asarray(s.gyro_rad_s))
            res = rc.result()
            gyro_bias = np.asarray(res.gyro_bias_rad_s)
            con.say(f"  rest {rest_seconds:.1f} s: {res.sample_count} samples, gyro bias "
                    f"{_fmt3(gyro_bias, '{:+.5f}')} rad/s, gyro std {max(res.gyro_std_rad_s):.5f} rad/s: still")
            break
        con.say(f"  not still ({why}): redo (attempt {attempt}/{MAX_ATTEMPTS})")
    if gyro_bias is None:
        raise CalibrationAborted("the unit was never still for the gyro bias")
    # -- static poses
    means: list[np.ndarray] = []
    attempts = 0
    for i, (text, up) in enumerate(POSES):
        accepted = False
        for attempt in range(1, MAX_ATTEMPTS + 1):
            attempts += 1
            con.prompt(f"step {i + 2}/{n_steps}: pose {i + 1}/{len(POSES)}. {text}")
            dev.sim_pose(up, yaw_rad=0.5 * i, shake=(sim_shake_pose == i + 1 and attempt == 1))
            st, _ = _collect_still(dev, con, pose_seconds, settle, f"pose {i + 1}")
            ok, why = st.still(int(pose_seconds * rate))
            a = np.asarray(st.accel_mean)
            line = (f"  pose {i + 1}: {st.n} samples, mean {_fmt3(a, '{:+.3f}')} m/s^2, "
                    f"accel std {st.accel_std_max:.3f} m/s^2, gyro std {st.gyro_std_max:.4f} rad/s")
            if not ok:
                con.say(f"{line}: NOT STILL ({why}): redo (attempt {attempt}/{MAX_ATTEMPTS})")
                continue
            u = a / np.linalg.norm(a)
            close = [k for k, m in enumerate(means)
                     if math.degrees(math.acos(max(-1.0, min(1.0, float(u @ (m / np.linalg.norm(m))))))) < MIN_POSE_SEPARATION_DEG]
            if close:
                con.say(f"{line}: same orientation as pose {close[0] + 1}: redo (attempt {attempt}/{MAX_ATTEMPTS})")
                continue
            off = math.degrees(math.acos(max(-1.0, min(1.0, float(u @ np.asarray(up))))))
            note = f" (note: {off:.0f} deg from the requested pose; kept, any distinct pose helps)" \
                if off > WRONG_POSE_WARN_DEG else ""
            con.say(f"{line}: still{note}")
            means.append(a)
            accepted = True
            break
        if not accepted:
            raise CalibrationAborted(f"pose {i + 1} was not taken after {MAX_ATTEMPTS} attempts")
    fit = fit_accel_poses(np.array(means), gravity_m_s2, model="full")
    return fit, gyro_bias, attempts


def run_mag(dev: Device, con: Console, *, duration_s: float = 90.0):
    """The guided rotation; returns the ellipsoid fit."""
    import numpy as np

    from drivers.samples import ImuFlags
    from fusion.calibration_fit import fit_mag_ellipsoid, sphere_coverage

    con.prompt("Hold the unit away from steel and electronics. Rotate it slowly through all "
               "orientations (every face up and down, turning about every axis) for 30-60 s")
    dev.sim_tumble()
    bad = ImuFlags.MAG_OVERFLOW | ImuFlags.MAG_DATA_ERROR
    state = {"cov": (0, 0.0), "n": 0}

    def coverage(mag: list):
        m = np.array([s.mag_ut for s in mag if not s.flags & bad])
        if m.shape[0] < 10:
            return 0, 0.0
        centre = 0.5 * (m.max(0) + m.min(0))  # a rough hard-iron estimate for the live view
        return sphere_coverage(m - centre)

    def update(el, imu, mag):
        if len(mag) - state["n"] >= 25 or state["n"] == 0:
            state["cov"], state["n"] = coverage(mag), len(mag)

    def prog(el, imu, mag):
        update(el, imu, mag)
        o, c = state["cov"]
        con.progress(f"mag: {len(mag)} samples, {o}/8 octants, {c:.0%} of the sphere {_bar(c)} {el:4.1f} s")

    def stop(el, imu, mag):
        update(el, imu, mag)
        o, c = state["cov"]
        return el >= MAG_MIN_S and len(mag) >= MAG_MIN_SAMPLES and o == 8 and c >= MAG_STOP_COVERAGE

    _, mag = dev.collect(duration_s, progress=prog, stop=stop)
    con.end_progress()
    good = [s.mag_ut for s in mag if not s.flags & bad]
    o, c = coverage(mag)
    elapsed = (mag[-1].t_mono_ns - mag[0].t_mono_ns) / NS_PER_S if mag else 0.0
    reason = "coverage reached" if (o == 8 and c >= MAG_STOP_COVERAGE) else f"time limit {duration_s:g} s"
    con.say(f"  mag: {len(good)} samples over {elapsed:.1f} s ({len(mag) - len(good)} flagged), "
            f"{o}/8 octants, {c:.0%} of the sphere: {reason}")
    if len(good) < MAG_MIN_SAMPLES:
        raise CalibrationAborted(f"only {len(good)} magnetometer samples (need {MAG_MIN_SAMPLES})")
    try:
        return fit_mag_ellipsoid(np.array(good))
    except ValueError as exc:
        raise CalibrationAborted(f"the samples do not determine an ellipsoid: {exc}") from None


# ---------------------------------------------------------------- file
def load_existing(path: Path):
    """(CalibrationSet or None, a note). An unreadable file is reported, not merged."""
    from fusion.calibration_fit import CalibrationSet

    if not path.exists():
        return None, "no existing file"
    try:
        return CalibrationSet.from_dict(json.loads(path.read_text(encoding="utf-8"))), "merged with the existing file"
    except (OSError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
        return None, f"existing file not usable ({exc}); its other half is reset"


def merge(new, existing, part: str):
    """``new`` with the other half (mag for ``imu``, accel + gyro for ``mag``) from ``existing``."""
    if existing is None:
        return new
    keep = (("mag_hard_iron_ut", "mag_soft_iron", "mag_field_ut", "mag_rms_residual_ut",
             "mag_sphere_coverage", "mag_octants_covered") if part == "imu" else
            ("accel_T", "accel_bias_m_s2", "gyro_bias_rad_s", "accel_rms_residual_m_s2", "accel_poses"))
    return dataclasses.replace(new, **{k: getattr(existing, k) for k in keep})


# ---------------------------------------------------------------- command
def _load_cfg(args):
    from companion.config import DEFAULT_CONFIG_PATH, Config, load_config

    if args.config:
        return load_config(args.config)
    if not args.sim and DEFAULT_CONFIG_PATH.exists():
        return load_config(DEFAULT_CONFIG_PATH)
    return Config()


def _out_path(args, cfg) -> Path:
    if args.out:
        return Path(args.out)
    if args.sim:
        return Path(SIM_DEFAULT_OUT)
    return Path(getattr(cfg.fusion, "calibration_file", None) or DEFAULT_CALIBRATION_FILE)


def _sim_check_imu(con: Console, dev: Device, fit, gyro_bias) -> None:
    import numpy as np

    from drivers.sim.poses import expected_calibration

    exp = expected_calibration(dev.vehicle.error_model)
    dT = float(np.max(np.abs(fit.T - exp["accel_T"])))
    db = float(np.max(np.abs(fit.bias_m_s2 - exp["accel_bias_m_s2"])))
    dg = float(np.max(np.abs(gyro_bias - exp["gyro_bias_rad_s"])))
    con.say(f"sim check: injected bias {_fmt3(exp['accel_bias_m_s2'], '{:+.3f}')} m/s^2; errors of the fit: "
            f"T max {dT:.5f}, accel bias max {db:.4f} m/s^2, gyro bias max {dg:.5f} rad/s")


def _sim_check_mag(con: Console, dev: Device, fit) -> None:
    import numpy as np

    from drivers.sim.poses import expected_calibration

    exp = expected_calibration(dev.vehicle.error_model)
    dc = float(np.max(np.abs(fit.hard_iron_ut - exp["mag_hard_iron_ut"])))
    Wn = fit.soft_iron / np.cbrt(np.linalg.det(fit.soft_iron))
    Sn = exp["mag_soft_iron_inv"] / np.cbrt(np.linalg.det(exp["mag_soft_iron_inv"]))
    con.say(f"sim check: injected hard iron {_fmt3(exp['mag_hard_iron_ut'], '{:+.2f}')} uT; errors of the fit: "
            f"hard iron max {dc:.3f} uT, soft iron (normalised) max {float(np.max(np.abs(Wn - Sn))):.4f}")


def _cmd_calibrate(args) -> int:
    from companion.config import ConfigError
    from drivers.errors import DriverError
    from fusion.calibration_fit import CalibrationSet

    con = Console(assume_yes=args.yes)
    try:
        cfg = _load_cfg(args)
    except ConfigError as exc:
        print(f"companion calibrate: config error: {exc}", file=sys.stderr)
        return 2
    sim = args.sim or cfg.imu.backend == "sim"
    args.sim = sim
    out = _out_path(args, cfg)
    if args.latitude is not None and not sim:
        from fusion.geodesy import normal_gravity_m_s2

        g = normal_gravity_m_s2(args.latitude, args.altitude)
        g_note = f"normal gravity at {args.latitude:g} deg, {args.altitude:g} m"
    else:
        g = STANDARD_GRAVITY_M_S2
        g_note = "the simulator's" if sim else "standard; pass --latitude for the local value"
    try:
        dev = open_device(cfg, sim=sim, mag=args.what == "mag", seed=args.seed,
                          sim_raw=getattr(args, "sim_raw", False))
    except (DriverError, OSError) as exc:
        print(f"companion calibrate: device error: {exc}", file=sys.stderr)
        return 1
    except CalibrationAborted as exc:
        print(f"companion calibrate: {exc}", file=sys.stderr)
        return 1
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    try:
        con.say(f"companion calibrate {args.what}: {dev.description}; output {out}")
        if args.what == "imu":
            con.say(f"gravity {g:.5f} m/s^2 ({g_note}); {len(POSES)} poses of {args.pose_seconds:g} s, "
                    f"still = accel std <= {STILL_ACCEL_STD_M_S2} m/s^2 and gyro std <= {STILL_GYRO_STD_RAD_S} rad/s")
            fit, gyro_bias, attempts = run_imu(dev, con, gravity_m_s2=g, pose_seconds=args.pose_seconds,
                                               rest_seconds=cfg.fusion.calibration_s,
                                               sim_shake_pose=args.sim_shake)
            con.say(f"fit: {fit.model} model, {fit.n_poses} poses ({fit.distinct_poses} distinct, "
                    f"{attempts - fit.n_poses} redone), residual RMS {fit.rms_residual_m_s2:.4f} m/s^2 "
                    f"(max {fit.max_residual_m_s2:.4f})")
            con.say(f"  scale {_fmt3(fit.scale, '{:.5f}')}, bias {_fmt3(fit.bias_m_s2, '{:+.4f}')} m/s^2, "
                    f"misalignment (lower) {_fmt3([fit.misalignment[1, 0], fit.misalignment[2, 0], fit.misalignment[2, 1]], '{:+.5f}')}")
            if dev.simulated:
                _sim_check_imu(con, dev, fit, gyro_bias)
            level, detail = accel_verdict(fit)
            new = CalibrationSet.from_fits(created, accel=fit, gyro_bias_rad_s=tuple(float(x) for x in gyro_bias))
        else:
            fit = run_mag(dev, con, duration_s=args.duration)
            con.say(f"fit: hard iron {_fmt3(fit.hard_iron_ut, '{:+.2f}')} uT, field {fit.field_ut:.2f} uT, "
                    f"radii {_fmt3(fit.radii_ut, '{:.2f}')} uT, residual RMS {fit.rms_residual_ut:.3f} uT "
                    f"(max {fit.max_residual_ut:.3f})")
            if dev.simulated:
                _sim_check_mag(con, dev, fit)
            level, detail = mag_verdict(fit)
            new = CalibrationSet.from_fits(created, mag=fit)
    except CalibrationAborted as exc:
        con.end_progress()
        print(f"companion calibrate: aborted: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        con.end_progress()
        print("\ncompanion calibrate: interrupted; nothing written", file=sys.stderr)
        return 1
    except ValueError as exc:  # a degenerate fit
        print(f"companion calibrate: fit failed: {exc}", file=sys.stderr)
        return 1
    finally:
        dev.close()
    con.say(f"verdict: {level}: {detail}")
    if level == "poor" and not args.force:
        con.say(f"not written (a poor calibration would replace {out}); use --force to write it anyway")
        return 1
    existing, note = load_existing(out)
    merged = merge(new, existing, args.what)
    try:
        write_atomic(out, merged.to_dict())
    except OSError as exc:
        print(f"companion calibrate: cannot write {out}: {exc}", file=sys.stderr)
        return 1
    part = "accelerometer + gyro bias" if args.what == "imu" else "magnetometer"
    con.say(f"wrote {out} ({part}; {note})")
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``calibrate imu|mag`` on an ``add_subparsers()`` object (``args.func``)."""
    p = subparsers.add_parser(
        "calibrate", help="guided accelerometer/gyro (imu) or magnetometer (mag) calibration",
        description="Guided installation calibration. imu: gyro bias at rest, then 12 static poses; "
                    "mag: rotate the unit through all orientations. Writes a versioned JSON calibration file.")
    p.add_argument("what", choices=("imu", "mag"), help="imu: accelerometer + gyro bias; mag: magnetometer")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="config file for the device and fusion.calibration_file "
                        "(default /etc/gps-ins-companion/config.toml if it exists)")
    p.add_argument("--sim", action="store_true",
                   help="use the demo's simulated MPU-9150 (same unit as `companion demo --seed N`; "
                        "fast, simulated clock)")
    p.add_argument("--sim-raw", action="store_true",
                   help="with --sim: a raw installation with large errors instead (its result does "
                        "not fit the demo's unit)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help=f"calibration file (default: fusion.calibration_file, else {DEFAULT_CALIBRATION_FILE}; "
                        f"with --sim: ./{SIM_DEFAULT_OUT})")
    p.add_argument("--yes", action="store_true", help="do not wait for Enter between steps (scripts, tests)")
    p.add_argument("--force", action="store_true", help="write the result even if the verdict is poor")
    from companion import argtypes

    p.add_argument("--pose-seconds", type=argtypes.number(0.5, 60.0, unit="s"), default=2.0, metavar="S",
                   help="samples per pose, 0.5..60 (default 2)")
    p.add_argument("--duration", type=argtypes.number(5.0, 3600.0, unit="s"), default=90.0, metavar="S",
                   help="mag: stop after S seconds (5..3600) even if the coverage is short (default 90)")
    p.add_argument("--latitude", type=argtypes.number(-90.0, 90.0, unit="deg"), default=None, metavar="DEG",
                   help="imu: use the WGS-84 normal gravity here instead of 9.80665 m/s^2")
    p.add_argument("--altitude", type=argtypes.number(*argtypes.ORIGIN_ALT_RANGE_M, unit="m"), default=0.0,
                   metavar="M", help="height for --latitude (default 0)")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="--sim: simulator seed, the demo's --seed (default 0)")
    p.add_argument("--sim-shake", type=argtypes.number(0, len(POSES), integer=True), default=None, metavar="N",
                   help="--sim: keep the unit rocking during the first attempt at pose N (0 = the rest step), "
                        "to show the stillness check")
    p.set_defaults(func=_cmd_calibrate)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m companion.calibrate imu|mag [...]`` (also accepts a leading ``calibrate``)."""
    from companion.logtools import run_subcommand

    return run_subcommand(add_parser, "calibrate", argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "ACCEL_ACCEPTABLE",
    "ACCEL_GOOD",
    "MAG_ACCEPTABLE",
    "MAG_GOOD",
    "POSES",
    "CalibrationAborted",
    "Console",
    "Device",
    "accel_verdict",
    "add_parser",
    "load_existing",
    "mag_verdict",
    "main",
    "merge",
    "open_device",
    "run_imu",
    "run_mag",
    "write_atomic",
]
