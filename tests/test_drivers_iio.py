"""Kernel IIO backend (inv_mpu6050 + ak8975) against a FAKE SYSFS TREE.

There is no kernel IIO device in CI, so the test lays out a tmp dir exactly as the kernel
lays out /sys/bus/iio/devices/iio:deviceN (file names and value formats of the
inv_mpu6050 and ak8975 drivers) and stands in for /dev/iio:deviceN with a FIFO into which
the test writes buffer records packed with ``struct`` per the declared scan types. The
kernel's behaviour (record assembly, interrupt stamps) is therefore modelled, not run.
"""

import math
import os
import struct
import threading
import time
from pathlib import Path

import pytest

from drivers.errors import DeviceNotFound
from drivers.iio import (
    IioMpu9150Source,
    find_iio_device,
    parse_scan_type,
    record_layout,
)
from drivers.samples import ImuFlags, ImuSample, MagSample

ACCEL_SCALE = "0.001196"  # +-4 g, m/s^2 per LSB (inv_mpu6050 IIO_VAL_INT_PLUS_MICRO)
GYRO_SCALE = "0.000266181"  # +-500 dps, rad/s per LSB (IIO_VAL_INT_PLUS_NANO)
TEMP_SCALE, TEMP_OFFSET = "2.941176", "12420"  # milli-degC per LSB, LSB
MAG_SCALES = ("0.003164", "0.003187", "0.003070")  # gauss per LSB incl. fuse-ROM ASA


def w(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


def fake_tree(root: Path, with_temp=True, with_clock=True) -> tuple[Path, Path]:
    """iio:device0 = mpu9150 (buffered), iio:device1 = ak8975 (polled); returns (dev, mag)."""
    dev = root / "iio:device0"
    w(dev / "name", "mpu9150")
    w(dev / "in_accel_scale", ACCEL_SCALE)
    w(dev / "in_anglvel_scale", GYRO_SCALE)
    w(dev / "in_temp_scale", TEMP_SCALE)
    w(dev / "in_temp_offset", TEMP_OFFSET)
    w(dev / "sampling_frequency", "50")
    w(dev / "sampling_frequency_available", "10 20 50 100 200 500")
    if with_clock:
        w(dev / "current_timestamp_clock", "realtime")
    w(dev / "buffer" / "length", "1")
    w(dev / "buffer" / "enable", "0")
    w(dev / "buffer" / "watermark", "1")
    w(dev / "trigger" / "current_trigger", "mpu9150-dev0")
    scan = dev / "scan_elements"
    chans = [("in_accel_x", 0), ("in_accel_y", 1), ("in_accel_z", 2), ("in_anglvel_x", 4),
             ("in_anglvel_y", 5), ("in_anglvel_z", 6)]
    if with_temp:
        chans.append(("in_temp", 3))
    for name, idx in chans:
        w(scan / f"{name}_en", "0")
        w(scan / f"{name}_index", str(idx))
        w(scan / f"{name}_type", "be:s16/16>>0")
    w(scan / "in_timestamp_en", "0")
    w(scan / "in_timestamp_index", "7")
    w(scan / "in_timestamp_type", "le:s64/64>>0")
    mag = root / "iio:device1"
    w(mag / "name", "ak8975")
    for ax, s in zip("xyz", MAG_SCALES):
        w(mag / f"in_magn_{ax}_scale", s)
    for ax, r in zip("xyz", (100, -200, 300)):
        w(mag / f"in_magn_{ax}_raw", str(r))
    w(root / "iio:device2" / "name", "bmp280")  # an unrelated IIO device
    return dev, mag


def pack(accel, temp, gyro, ts_ns, with_temp=True) -> bytes:
    if with_temp:  # indices 0-2 accel, 3 temp, 4-6 gyro: 14 bytes, pad to 16, then s64
        return struct.pack(">3hh3h2x", *accel, temp, *gyro) + struct.pack("<q", ts_ns)
    return struct.pack(">3h3h4x", *accel, *gyro) + struct.pack("<q", ts_ns)


@pytest.mark.parametrize("s,raw,value", [
    ("be:s16/16>>0", b"\xff\xfe", -2),
    ("le:s16/16>>0", b"\xfe\xff", -2),
    ("be:u16/16>>0", b"\xff\xfe", 65534),
    ("le:u12/16>>4", (0xABC << 4).to_bytes(2, "little"), 0xABC),
    ("be:s24/32>>8", bytes([0xFF, 0xFF, 0xFE, 0x00]), -2),
    ("le:s64/64>>0", struct.pack("<q", -123456789012), -123456789012),
])
def test_scan_types(s, raw, value):
    assert parse_scan_type(s).decode(raw) == value


def test_bad_scan_type_and_layout_alignment():
    for bad in ("be:s16/16", "xx:s16/16>>0", "be:s17/16>>0", "be:s12/12>>0"):
        with pytest.raises(ValueError):
            parse_scan_type(bad)
    u8, s32, s64 = (parse_scan_type(t) for t in ("le:u8/8>>0", "le:s32/32>>0", "le:s64/64>>0"))
    layout, size = record_layout({"a": (0, u8), "b": (1, s32), "ts": (2, s64)})
    assert [(n, off) for n, off, _ in layout] == [("a", 0), ("b", 4), ("ts", 8)] and size == 16
    layout, size = record_layout({"b": (1, s32), "a": (0, u8)})
    assert [(n, off) for n, off, _ in layout] == [("a", 0), ("b", 4)] and size == 8


def test_find_device_by_name(tmp_path):
    dev, mag = fake_tree(tmp_path)
    assert find_iio_device(("mpu6050", "mpu9150"), tmp_path) == dev
    assert find_iio_device(("ak8975",), tmp_path) == mag
    assert find_iio_device(("nothing",), tmp_path) is None


class Fifo:
    """A FIFO standing in for /dev/iio:device0; opened O_RDWR so it never reports EOF."""

    def __init__(self, path: Path):
        os.mkfifo(path)
        self.path = path
        self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)

    def write(self, data: bytes) -> None:
        os.write(self.fd, data)

    def close(self) -> None:
        os.close(self.fd)


def test_buffered_samples_decode_to_si_with_monotonic_stamps(tmp_path):
    dev, mag = fake_tree(tmp_path / "sys")
    fifo = Fifo(tmp_path / "iio:device0")
    now = [10_000_000_000]
    src = IioMpu9150Source(dev_node=fifo.path, clock_ns=lambda: now[0],
                           sysfs_root=tmp_path / "sys", sampling_frequency_hz=100, mag_rate_hz=10)
    src.open()
    try:
        # The kernel's sysfs as the driver leaves it
        for ch in ("in_accel_x", "in_accel_z", "in_anglvel_y", "in_temp", "in_timestamp"):
            assert (dev / "scan_elements" / f"{ch}_en").read_text().strip() == "1"
        assert (dev / "buffer" / "enable").read_text().strip() == "1"
        assert (dev / "buffer" / "length").read_text().strip() == "128"
        assert (dev / "current_timestamp_clock").read_text().strip() == "monotonic"
        assert (dev / "sampling_frequency").read_text().strip() == "100"
        assert src.record_bytes == 24 and src.stats.timestamp_clock == "monotonic"
        t0 = 9_990_000_000
        recs = [((1000, -2000, 8192), -520, (131, -262, 32767), t0),
                ((0, 0, -32768), 0, (0, 0, 0), t0 + 10_000_000),
                ((1, 2, 3), 340, (4, 5, 6), t0 + 50_000_000)]  # 3 samples lost
        data = b"".join(pack(*r) for r in recs)
        fifo.write(data[:30])  # a partial record first: kept for the next read
        out = src.poll()
        fifo.write(data[30:])
        out += src.poll()
    finally:
        src.close()
        fifo.close()
    imu = [s for s in out if isinstance(s, ImuSample)]
    mags = [s for s in out if isinstance(s, MagSample)]
    assert len(imu) == 3 and len(mags) == 1
    a_s, g_s = float(ACCEL_SCALE), float(GYRO_SCALE)
    for s, (acc, temp, gyr, ts) in zip(imu, recs):
        assert s.t_mono_ns == ts
        assert s.accel_m_s2 == pytest.approx(tuple(v * a_s for v in acc), rel=1e-12)
        assert s.gyro_rad_s == pytest.approx(tuple(v * g_s for v in gyr), rel=1e-12)
        assert s.temp_c == pytest.approx((temp + 12420) * 2.941176e-3)
    assert imu[0].temp_c == pytest.approx(-520 / 340 + 36.53, abs=1e-3)  # datasheet formula
    assert imu[0].accel_m_s2[2] == pytest.approx(9.80, abs=0.01)  # 8192 LSB = 1 g at +-4 g
    assert imu[0].flags == ImuFlags.GYRO_SATURATED and imu[1].flags == ImuFlags.ACCEL_SATURATED
    assert imu[2].flags & ImuFlags.TIMESTAMP_RESYNC
    assert [s.seq for s in imu] == [0, 1, 5]
    # mag: raw * gauss/LSB * 100 = uT, then AK8975 -> accel axes (x <- y, y <- x, z <- -z)
    mx, my, mz = (r * float(s) * 100 for r, s in zip((100, -200, 300), MAG_SCALES))
    assert mags[0].mag_ut == pytest.approx((my, mx, -mz))
    assert (dev / "buffer" / "enable").read_text().strip() == "0"  # close() stops the buffer


def test_old_kernel_realtime_stamps_without_temp_channel(tmp_path):
    dev, _ = fake_tree(tmp_path / "sys", with_temp=False, with_clock=False)
    fifo = Fifo(tmp_path / "iio:device0")
    offset = 1_700_000_000_000_000_000
    src = IioMpu9150Source(device_dir=dev, dev_node=fifo.path, clock_ns=lambda: 5_000,
                           realtime_ns=lambda: 5_000 + offset, mag_device_dir=False)
    src.open()
    try:
        assert src.stats.timestamp_clock == "realtime" and src.record_bytes == 24
        fifo.write(pack((1, 2, 3), None, (4, 5, 6), offset + 42, with_temp=False))
        (s,) = src.poll()
    finally:
        src.close()
        fifo.close()
    assert s.t_mono_ns == 42 and math.isnan(s.temp_c) and s.gyro_rad_s[2] == pytest.approx(6 * float(GYRO_SCALE))


def test_missing_device_and_run_reopens(tmp_path):
    with pytest.raises(DeviceNotFound):
        IioMpu9150Source(sysfs_root=tmp_path).open()
    dev, _ = fake_tree(tmp_path / "sys")
    node = tmp_path / "iio:device0"
    src = IioMpu9150Source(dev_node=node, sysfs_root=tmp_path / "sys", mag_device_dir=False,
                           read_timeout_s=0.01)
    got, stop = [], threading.Event()
    th = threading.Thread(target=src.run, args=(stop, got.append), daemon=True)
    th.start()
    time.sleep(0.25)  # no char device yet: open fails, backoff
    assert src.stats.open_failures >= 1 and th.is_alive()
    fifo = Fifo(node)
    t = time.monotonic_ns()
    fifo.write(pack((1, 1, 1), 0, (2, 2, 2), t))
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    th.join(5)
    fifo.close()
    assert not th.is_alive() and len(got) == 1 and got[0].t_mono_ns == t
