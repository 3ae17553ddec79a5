"""The simulated vehicle end to end through the real drivers (real clock, pty, threads)."""

import math
import threading
import time
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from drivers.gps_serial import GpsSerialSource
from drivers.mpu9150 import Mpu9150Config, Mpu9150Driver
from drivers.samples import GpsFixType, ImuSample, MagSample
from drivers.sim.mpu9150_model import ErrorModel
from drivers.sim.vehicle import DEFAULT_ORIGIN, SimVehicle
from fusion.frames import mounting_matrix

G = 9.80665


def test_truth_at_is_geodetic_and_consistent():
    utc0 = datetime(2024, 5, 6, 1, 2, 3, tzinfo=timezone.utc)
    v = SimVehicle("tennis_court", clock_ns=lambda: 1_000, utc_at_t0=utc0)
    rest = v.truth_at(1_000 + 2 * 10**9)
    assert (rest.lat_deg, rest.lon_deg) == pytest.approx(DEFAULT_ORIGIN[:2], abs=1e-12)
    assert rest.alt_msl_m == pytest.approx(DEFAULT_ORIGIN[2], abs=1e-6)
    assert rest.time_utc == utc0 + timedelta(seconds=2)
    walk = v.truth_at(1_000 + 20 * 10**9)  # on the first (northbound) side
    assert walk.yaw_rad == pytest.approx(0.0, abs=1e-12) and walk.roll_rad == 0.0
    assert walk.vel_ned_m_s == pytest.approx((1.4, 0.0, 0.0))
    north_m = (walk.lat_deg - DEFAULT_ORIGIN[0]) * math.radians(1) * 6_356_000
    assert north_m == pytest.approx(walk.pos_ned_m[0], rel=0.01)
    east = v.truth_at(1_000 + 27 * 10**9)
    assert east.yaw_rad == pytest.approx(math.pi / 2, abs=1e-9)
    with pytest.raises(ValueError):
        SimVehicle("nowhere")


def test_vehicle_drives_both_real_drivers():
    with SimVehicle("tennis_court", seed=5, gps_rate_hz=10.0, error_model=ErrorModel.default(5)) as v:
        drv = Mpu9150Driver(v.i2c_bus, Mpu9150Config(sample_rate_hz=v.imu_rate_hz))
        drv.open()
        gps = GpsSerialSource(v.gps_port_path, baudrate=115200)
        imu, fixes, stop = [], [], threading.Event()
        threads = [threading.Thread(target=drv.run, args=(stop, imu.append), daemon=True),
                   threading.Thread(target=gps.run, args=(stop, fixes.append), daemon=True)]
        for th in threads:
            th.start()
        deadline = time.monotonic() + 10.0
        while (len(fixes) < 8 or sum(isinstance(s, ImuSample) for s in imu) < 150) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        for th in threads:
            th.join(timeout=5)
    # the reader may open the port mid-epoch: a first fix assembled without its GGA has no
    # altitude and is honestly 2D (drivers.plausible); every whole epoch after it is 3D
    assert len(fixes) >= 8 and all(f.fix_type == GpsFixType.FIX_3D for f in fixes[1:])
    assert fixes[0].fix_type == GpsFixType.FIX_3D or fixes[0].alt_msl_m is None
    fixes = [f for f in fixes if f.alt_msl_m is not None]
    for f in fixes:
        truth = v.truth_at(f.t_mono_ns)
        assert abs(f.lat_deg - truth.lat_deg) * 111_000 < 8.0
        assert abs(f.alt_msl_m - truth.alt_msl_m) < 15.0
    samples = [s for s in imu if isinstance(s, ImuSample)]
    mags = [s for s in imu if isinstance(s, MagSample)]
    assert len(samples) >= 150 and mags
    mount = mounting_matrix("chip_up_x_forward")
    acc_body = np.array([mount @ np.array(s.accel_m_s2) for s in samples])
    assert np.mean(acc_body[:, 2]) == pytest.approx(-G, abs=0.1)  # resting, level
    assert np.allclose(np.mean(acc_body[:, :2], axis=0), 0.0, atol=0.1)
    dt = np.diff([s.t_mono_ns for s in samples]) / 1e6
    assert np.median(dt) == pytest.approx(10.0, rel=0.01)
