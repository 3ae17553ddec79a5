"""companion.daemon.fifo_read_batch: whole integration groups per FIFO read, as many as
fit FIFO_READ_PERIOD_S, the estimate-hold bound, the magnetometer's period and half the
FIFO (drivers.mpu9150.MAX_READ_BATCH_SAMPLES)."""

from __future__ import annotations

import pytest

from companion.daemon import FIFO_READ_PERIOD_S, fifo_read_batch
from companion.session import HOLD_FOR_IMU_MAX_NS
from drivers.mpu9150 import MAX_READ_BATCH_SAMPLES
from fusion.imu_integrator import group_size


@pytest.mark.parametrize("imu_hz,update_hz,mag_hz,expect", [
    (100, 100, 50, 2),     # a read every 20 ms (was every sample: 100 wake-ups a second)
    (1000, 100, 50, 20),   # two groups of ten
    (200, 100, 50, 4),
    (50, 100, 50, 1),      # slower than the steps: one sample a read
    (100, 100, 100, 1),    # a 10 ms magnetometer: reads every 10 ms
    (100, 100, 0, 2),      # no magnetometer: FIFO_READ_PERIOD_S alone
    (1000, 1000, 50, 20),
])
def test_batches(imu_hz, update_hz, mag_hz, expect):
    assert fifo_read_batch(imu_hz, update_hz, mag_hz) == expect


@pytest.mark.parametrize("imu_hz", [4.0, 10.0, 50.0, 100.0, 125.0, 200.0, 250.0, 500.0, 1000.0])
@pytest.mark.parametrize("update_hz", [10.0, 50.0, 100.0, 200.0, 1000.0])
@pytest.mark.parametrize("mag_hz", [0.0, 10.0, 50.0, 100.0])
def test_every_rate_gets_whole_groups_within_the_bounds(imu_hz, update_hz, mag_hz):
    n = fifo_read_batch(imu_hz, update_hz, mag_hz)
    g = group_size(imu_hz, update_hz)
    assert n >= g and n % g == 0
    if n > g:  # more than the one group every read needs: within every bound
        assert n <= MAX_READ_BATCH_SAMPLES
        period_s = n / imu_hz
        assert period_s <= FIFO_READ_PERIOD_S + 1e-9
        assert period_s <= HOLD_FOR_IMU_MAX_NS * 1e-9
        if mag_hz:
            assert period_s <= 1.0 / mag_hz + 1e-9
