"""GPS-only vs paper vs robust on the simulated tennis-court walk, in-process.

    python -m benchmarks.tennis_court [--duration S] [--seed N] [--settle S]

The simulated vehicle (``drivers.sim.vehicle.SimVehicle``: register-level MPU-9150 /
AK8975 behind the real ``Mpu9150Driver``, NMEA GPS at 5 Hz with a Gauss-Markov correlated
error, 0.9 m per horizontal axis, tau 45 s, plus 0.3 m white) runs on a *simulated* clock:
the loop advances it by 5 ms, polls the driver, and feeds every GPS epoch's sentences
(``drivers.gps_nmea``) at the epoch instant (the simulator has no output latency; the
fix's ``t_mono_ns`` is the arrival of its first byte). So a run is much faster than real
time and reproducible to the bit for a seed: on the simulated clock the vehicle's UTC
origin, which places the GPS epochs among the IMU samples, is the fixed
``drivers.sim.gps_receiver.SIM_UTC_AT_T0``, not the wall clock (docs/benchmarks.md,
"Determinism"; tests/test_determinism.py). This is the same data path as ``companion demo``
(mounting ``chip_up_x_forward``, accel +-2 g, gyro 250 dps, 100 Hz, mag 50 Hz), without
the threads, pty and MAVLink.

Scoring (JSON lines, one per estimator):
- ``gps_only``: the raw fixes against the truth at the fix times.
- ``gm_floor``: the simulator's correlated (Gauss-Markov) part of the GPS error alone at
  the fix times: what a filter that removed all the white noise would still have. No
  loosely coupled filter can remove the correlated part (it is indistinguishable from
  the position), so ``gm_floor / gps_only`` is the best achievable ratio for the seed.
- navigators: ``estimate()`` against ``truth_at(est.t_mono_ns)`` every 50 ms once
  navigating and ``--settle`` s after the walk starts (default 0: from the first
  estimate): horizontal RMS / max (m), attitude (quaternion angle) RMS / max (deg), and
  ``ratio_to_gps_only`` (horizontal RMS / gps_only RMS).
- ``tracking_rms_m``: the horizontal error relative to the GPS's correlated error
  (``estimate - truth - gm``, gm interpolated at the estimate times); for ``gps_only``
  that is its white noise alone. It shows how well a filter uses what the GPS *can*
  tell it (white-noise smoothing, lag), which the total RMS hides under the correlated
  error; ``tracking_ratio_to_gps_only`` compares it with the fixes' white noise.

Estimators: ``paper`` (defaults), ``robust`` (defaults, as ``companion demo --profile
robust`` builds it) and ``robust_latency0`` (``gps_latency_s = 0``: the latency the
simulator actually has).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.gps_nmea import NmeaFixAssembler, parse_nmea_line
from drivers.mpu9150 import Mpu9150Config, Mpu9150Driver
from drivers.samples import ImuSample, MagSample
from drivers.sim.trajectory import REST_S
from drivers.sim.vehicle import SimVehicle
from fusion.frames import mounting_matrix
from fusion.geodesy import geodetic_to_ned

TICK_NS = 5_000_000
SCORE_EVERY_TICKS = 10  # 20 Hz
T_START_NS = 1_000_000_000_000


def _quat_angle_deg(q1, q2) -> float:
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


@dataclass
class SimRun:
    """Errors collected from one simulated run."""

    t_s: list = field(default_factory=list)  # truth time of the scored estimates
    err_ned_m: list = field(default_factory=list)  # estimate - truth, NED m
    att_err_deg: list = field(default_factory=list)
    gps_t_s: list = field(default_factory=list)
    gps_err_ned_m: list = field(default_factory=list)  # raw fix - truth at the fix time
    gps_gm_ned_m: list = field(default_factory=list)  # the simulator's correlated part
    navigator: object = None

    def horizontal(self, settle_t_s: float = 0.0) -> np.ndarray:
        e = np.asarray(self.err_ned_m, float).reshape(-1, 3)
        t = np.asarray(self.t_s, float)
        return np.hypot(e[:, 0], e[:, 1])[t >= settle_t_s]

    def tracking(self, settle_t_s: float = 0.0) -> np.ndarray:
        """Horizontal error relative to the GPS's correlated error (interpolated at the
        estimate times): how well the filter follows what the GPS can tell it."""
        e = np.asarray(self.err_ned_m, float).reshape(-1, 3)
        t = np.asarray(self.t_s, float)
        gm = np.asarray(self.gps_gm_ned_m, float).reshape(-1, 3)
        tg = np.asarray(self.gps_t_s, float)
        if tg.size == 0 or t.size == 0:
            return np.zeros(0)
        dn = e[:, 0] - np.interp(t, tg, gm[:, 0])
        de = e[:, 1] - np.interp(t, tg, gm[:, 1])
        return np.hypot(dn, de)[t >= settle_t_s]

    def gps_tracking(self, settle_t_s: float = 0.0) -> np.ndarray:
        e = np.asarray(self.gps_err_ned_m, float).reshape(-1, 3) - np.asarray(self.gps_gm_ned_m, float).reshape(-1, 3)
        return np.hypot(e[:, 0], e[:, 1])[np.asarray(self.gps_t_s, float) >= settle_t_s]

    def attitude(self, settle_t_s: float = 0.0) -> np.ndarray:
        return np.asarray(self.att_err_deg, float)[np.asarray(self.t_s, float) >= settle_t_s]

    def gps_horizontal(self, settle_t_s: float = 0.0) -> np.ndarray:
        e = np.asarray(self.gps_err_ned_m, float).reshape(-1, 3)
        return np.hypot(e[:, 0], e[:, 1])[np.asarray(self.gps_t_s, float) >= settle_t_s]

    def gm_horizontal(self, settle_t_s: float = 0.0) -> np.ndarray:
        e = np.asarray(self.gps_gm_ned_m, float).reshape(-1, 3)
        return np.hypot(e[:, 0], e[:, 1])[np.asarray(self.gps_t_s, float) >= settle_t_s]


def run_sim(nav, duration_s: float = 40.0, seed: int = 3, on_estimate: Callable | None = None,
            hook: Callable | None = None, gps: bool = True, **vehicle_kwargs) -> SimRun:
    """Drive ``nav`` (any navigator with the PaperNavigator API) with the simulated vehicle
    for ``duration_s`` of simulated time (from the vehicle's time origin).
    ``on_estimate(est, truth)`` (optional) sees every scored estimate with its
    ``SimVehicle.truth_at`` sample (``benchmarks.consistency``). ``hook(vehicle, t_s)``, if
    given, runs every tick before the sensors are read (faults, probes).
    ``gps=False``: no fix reaches ``nav`` (attitude only, e.g. the magnet sweep).
    ``vehicle_kwargs`` go to ``SimVehicle`` (e.g. ``gps_errors=False``, ``scenario``)."""
    clk = [T_START_NS]

    def now() -> int:
        return clk[0]

    def sleep(s: float) -> None:
        clk[0] += max(0, int(s * 1e9))

    v = SimVehicle(clock_ns=now, seed=seed, **vehicle_kwargs)
    drv = Mpu9150Driver(
        v.i2c_bus,
        Mpu9150Config(accel_range_g=2, gyro_range_dps=250, sample_rate_hz=100),
        clock_ns=now,
        sleep=sleep,
    )
    drv.open()
    mount = mounting_matrix("chip_up_x_forward")
    g = v.gps
    k = g._u0_us // (g.period_ms * 1000) + 1
    asm = NmeaFixAssembler()
    out = SimRun(navigator=nav)
    t_end = v.t0_ns + int(duration_s * 1e9)
    tick = 0
    while clk[0] < t_end:
        clk[0] += TICK_NS
        tick += 1
        if hook is not None:
            hook(v, (clk[0] - v.t0_ns) / 1e9)
        for smp in drv.poll():
            if isinstance(smp, ImuSample):
                nav.on_imu(smp.t_mono_ns, mount @ np.asarray(smp.accel_m_s2), mount @ np.asarray(smp.gyro_rad_s))
            elif isinstance(smp, MagSample):
                nav.on_mag(smp.t_mono_ns, mount @ np.asarray(smp.mag_ut))
        while gps and g.epoch_time_ns(k)[0] <= clk[0]:
            t, u = g.epoch_time_ns(k)
            data = g.epoch_bytes(t, u)
            gm = np.array(getattr(g, "_gm", np.zeros(3)), float)  # correlated error part
            k += 1
            for line in data.split(b"\r\n"):
                if not line:
                    continue
                msg = parse_nmea_line(line + b"\r\n")
                if msg is None:
                    continue
                for fix in asm.feed(msg, t):
                    if fix.lat_deg is not None and fix.lon_deg is not None:
                        tr = v.truth_at(fix.t_mono_ns)
                        alt = fix.alt_msl_m if fix.alt_msl_m is not None else tr.alt_msl_m
                        out.gps_t_s.append(tr.t_s)
                        out.gps_err_ned_m.append(
                            geodetic_to_ned(fix.lat_deg, fix.lon_deg, alt, tr.lat_deg, tr.lon_deg, tr.alt_msl_m)
                        )
                        out.gps_gm_ned_m.append(tuple(gm))
                    nav.on_gps(fix)
        if tick % SCORE_EVERY_TICKS == 0:
            est = nav.estimate()
            if est is not None and nav.status.phase == "navigating":
                tr = v.truth_at(est.t_mono_ns)
                out.t_s.append(tr.t_s)
                out.err_ned_m.append(
                    geodetic_to_ned(est.lat_deg, est.lon_deg, est.alt_msl_m, tr.lat_deg, tr.lon_deg, tr.alt_msl_m)
                )
                out.att_err_deg.append(_quat_angle_deg(est.quat_wxyz, tr.quat_wxyz))
                if on_estimate is not None:
                    on_estimate(est, tr)
    drv.close()
    return out


def _rms(x: np.ndarray) -> float | None:
    return None if x.size == 0 else float(np.sqrt(np.mean(np.square(x))))


def _max(x: np.ndarray) -> float | None:
    return None if x.size == 0 else float(np.max(x))


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(x, nd)


def estimators() -> dict[str, Callable[[], object]]:
    from fusion.navigator import PaperNavigator, PaperSettings
    from fusion.robust import RobustNavigator, RobustSettings

    return {
        "paper": lambda: PaperNavigator(PaperSettings()),
        "robust": lambda: RobustNavigator(RobustSettings()),
        "robust_latency0": lambda: RobustNavigator(RobustSettings(gps_latency_s=0.0)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=40.0, metavar="S", help="simulated seconds (default 40)")
    ap.add_argument("--seed", type=int, default=3, help="simulator seed (default 3)")
    ap.add_argument("--settle", type=float, default=0.0, metavar="S",
                    help="score only from S seconds after the walk starts (default 0: every estimate)")
    ap.add_argument("--profiles", default="paper,robust,robust_latency0", help="comma-separated estimators")
    a = ap.parse_args(argv)
    settle_t = REST_S + a.settle if a.settle > 0 else 0.0
    gps = None
    for name in a.profiles.split(","):
        make = estimators()[name]
        run = run_sim(make(), a.duration, a.seed)
        if gps is None:
            gh, gmh = run.gps_horizontal(settle_t), run.gm_horizontal(settle_t)
            gps = _rms(gh)
            base = {"seed": a.seed, "duration_s": a.duration, "settle_s": a.settle}
            gtr = _rms(run.gps_tracking(settle_t))
            print(json.dumps({**base, "profile": "gps_only", "fixes": int(gh.size),
                              "horizontal_rms_m": _r(gps), "horizontal_max_m": _r(_max(gh)), "ratio_to_gps_only": 1.0,
                              "tracking_rms_m": _r(gtr)}))
            print(json.dumps({**base, "profile": "gm_floor", "horizontal_rms_m": _r(_rms(gmh)),
                              "horizontal_max_m": _r(_max(gmh)),
                              "ratio_to_gps_only": _r(_rms(gmh) / gps if gps else None)}))
        h, att = run.horizontal(settle_t), run.attitude(settle_t)
        rms = _rms(h)
        trk = _rms(run.tracking(settle_t))
        print(json.dumps({
            "seed": a.seed, "duration_s": a.duration, "settle_s": a.settle, "profile": name,
            "samples": int(h.size),
            "horizontal_rms_m": _r(rms), "horizontal_max_m": _r(_max(h)),
            "attitude_rms_deg": _r(_rms(att), 2), "attitude_max_deg": _r(_max(att), 2),
            "ratio_to_gps_only": _r(rms / gps if rms is not None and gps else None),
            "tracking_rms_m": _r(trk), "tracking_ratio_to_gps_only": _r(trk / gtr if trk is not None and gtr else None),
        }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
