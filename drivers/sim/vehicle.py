"""The simulated vehicle: one truth trajectory behind an I2C bus (MPU-9150 + AK8975) and
an NMEA GPS on a pseudo-terminal, all on one injected monotonic clock.

The truth time origin ``t0_ns`` is taken when the vehicle is constructed; the scenario's
rest period starts then. Its UTC, ``utc_at_t0`` (when not given): the wall clock's now on
the real clock, a fixed ``SIM_UTC_AT_T0`` on an injected clock
(``drivers.sim.gps_receiver.default_utc_at_t0``): it places the GPS epochs among the IMU
samples, so with it fixed a simulated-clock run of a seed is reproducible to the bit.
The IMU rate is whatever the driver writes into the registers (``imu_rate_hz`` is only
the suggested driver setting). ``gps_baud`` is the receiver's UART
rate (``drivers.sim.gps_receiver``; None: no UART model, any reader speed gets NMEA).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Callable, Sequence

import numpy as np

from drivers.sim.gps_receiver import SimGpsReceiver, default_utc_at_t0
from drivers.sim.rotations import euler_from_quat
from drivers.sim.mpu9150_model import (
    DEFAULT_MAG_FIELD_NED_UT,
    ErrorModel,
    SimI2CBus,
    build_mpu9150_bus,
)
from drivers.sim.trajectory import DEFAULT_SCENARIO, Trajectory, make_trajectory
from drivers.frames_vocab import DEFAULT_MOUNTING

DEFAULT_ORIGIN = (37.5665, 126.9780, 30.0)  # Seoul City Hall, alt MSL m
NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Truth at one host monotonic time: geodetic position (MSL), NED velocity, attitude."""

    t_mono_ns: int
    t_s: float  # seconds since the vehicle's time origin
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    pos_ned_m: tuple[float, float, float]  # offset from the origin
    vel_ned_m_s: tuple[float, float, float]
    acc_ned_m_s2: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    quat_wxyz: tuple[float, float, float, float]
    rate_body_rad_s: tuple[float, float, float]
    time_utc: datetime


def _t(v) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(v).reshape(-1))


class SimVehicle:
    """See the module docstring. ``start()``/``stop()`` run the GPS writer thread."""

    def __init__(
        self,
        scenario: str | Trajectory = DEFAULT_SCENARIO,
        origin: tuple[float, float, float] = DEFAULT_ORIGIN,
        imu_rate_hz: float = 100.0,
        gps_rate_hz: float = 5.0,
        seed: int = 0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        utc_at_t0: datetime | None = None,
        mounting: str | np.ndarray = DEFAULT_MOUNTING,
        mag_field_ned_ut: Sequence[float] = DEFAULT_MAG_FIELD_NED_UT,
        declination_deg: float = 0.0,
        gps_link_path: str | os.PathLike | None = None,
        error_model: ErrorModel | None = None,
        gps_cold_start_s: float = 0.0,
        gps_errors: bool = True,
        gps_baud: int | None = None,
    ):
        self.scenario = scenario if isinstance(scenario, str) else type(scenario).__name__
        self.trajectory: Trajectory = (
            make_trajectory(scenario) if isinstance(scenario, str) else scenario
        )
        self.origin = tuple(float(x) for x in origin)
        self.imu_rate_hz = float(imu_rate_hz)
        self.clock_ns = clock_ns
        self.t0_ns = int(clock_ns())
        self.utc_at_t0 = utc_at_t0 if utc_at_t0 is not None else default_utc_at_t0(clock_ns)
        self.error_model = error_model if error_model is not None else ErrorModel.default(seed)
        self.i2c_bus: SimI2CBus = build_mpu9150_bus(
            self.trajectory,
            clock_ns=clock_ns,
            t0_ns=self.t0_ns,
            error_model=self.error_model,
            mounting=mounting,
            seed=seed,
            mag_field_ned_ut=mag_field_ned_ut,
            declination_deg=declination_deg,
        )
        lat0, lon0, alt0 = self.origin
        self.gps = SimGpsReceiver(
            self.trajectory,
            lat0,
            lon0,
            alt0,
            clock_ns=clock_ns,
            t0_ns=self.t0_ns,
            utc_at_t0=self.utc_at_t0,
            rate_hz=gps_rate_hz,
            seed=seed,
            cold_start_s=gps_cold_start_s,
            link_path=gps_link_path,
            errors=gps_errors,
            baud=gps_baud,
        )

    @property
    def gps_port_path(self) -> str | None:
        """Current pty slave path (changes after ``gps.reopen_port()``)."""
        return self.gps.port_path

    @property
    def gps_link_path(self) -> str | None:
        return self.gps.link_path

    def start(self) -> "SimVehicle":
        self.gps.start()
        return self

    def stop(self) -> None:
        self.gps.stop()
        self.i2c_bus.close()

    def __enter__(self) -> "SimVehicle":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def utc_at(self, t_mono_ns: int) -> datetime:
        return self.utc_at_t0 + timedelta(microseconds=(t_mono_ns - self.t0_ns) / 1000)

    def truth_at(self, t_mono_ns: int) -> TruthSample:
        t_s = (t_mono_ns - self.t0_ns) / NS_PER_S
        st = self.trajectory.state(t_s)
        lat, lon, alt = self.gps.truth_geodetic(t_mono_ns)
        roll, pitch, yaw = euler_from_quat(st.quat_wxyz)
        return TruthSample(
            t_mono_ns=int(t_mono_ns),
            t_s=t_s,
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            pos_ned_m=_t(st.pos_ned_m),
            vel_ned_m_s=_t(st.vel_ned_m_s),
            acc_ned_m_s2=_t(st.acc_ned_m_s2),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=yaw,
            quat_wxyz=_t(st.quat_wxyz),
            rate_body_rad_s=_t(st.rate_body_rad_s),
            time_utc=self.utc_at(t_mono_ns),
        )
