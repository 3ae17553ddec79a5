"""MPU-9150 through the Linux kernel's IIO drivers (``inv_mpu6050`` + ``ak8975``) instead of
user-space I2C: the kernel reads the chip FIFO and stamps each sample on interrupt.

Accel/gyro/temperature come from the IIO buffer: ``scan_elements/*_en`` enable the channels,
``*_index`` orders them, ``*_type`` (``be:s16/16>>0``: endianness, signedness, real bits /
storage bits, shift) says how each is stored; a record holds the enabled channels in index
order, each aligned to its own storage size, the record padded to its largest element
(as ``iio_generic_buffer`` and libiio compute it). ``buffer/length`` and ``buffer/enable``
start the stream; records are read from ``/dev/iio:deviceN``.

Units: IIO's ``in_accel_scale`` gives m/s^2 per LSB and ``in_anglvel_scale`` rad/s per LSB
(IIO ABI), so ``value = raw * scale`` is already SI; temperature is
``(raw + in_temp_offset) * in_temp_scale`` in milli-degrees C.

Timestamps: the ``in_timestamp`` channel (s64 ns) is the kernel's interrupt time of the
sample, on the clock named in ``current_timestamp_clock`` (default "realtime"). ``open()``
writes "monotonic" there, so the stamps are CLOCK_MONOTONIC, the clock of Python's
``time.monotonic_ns`` (the default ``clock_ns``), and are used as ``t_mono_ns`` unchanged.
When the kernel refuses (old kernel, read-only sysfs) the realtime stamps are moved by the
realtime - monotonic offset measured at open (``stats.timestamp_clock`` says which). A gap
of more than ``GAP_PERIODS`` sample periods between stamps sets ``TIMESTAMP_RESYNC`` and
skips ``seq`` by the estimated number of lost samples.

Magnetometer: on an MPU-9150 the kernel exposes the AK8975 as its own IIO device (name
"ak8975", behind the MPU's I2C bypass gate) without a buffer. It is polled at ``mag_rate_hz``
through ``in_magn_{x,y,z}_raw`` (each read is a single measurement in the kernel, ~8 ms);
``in_magn_*_scale`` is gauss per LSB with the fuse-ROM sensitivity already applied, so
uT = raw * scale * 100; then the AK8975 -> accel axes remap (``drivers.mpu9150``). A mag
sample is stamped with ``clock_ns`` at the middle of the three reads.

No temperature channel in the buffer (older kernels): ``temp_c`` is NaN, never made up.
Sysfs paths are parameters (``sysfs_root``, ``dev_node``) so tests can use a fake tree.
"""

from __future__ import annotations

import errno
import math
import os
import re
import select
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from drivers.errors import DeviceNotFound
from drivers.mpu9150 import ak8975_to_accel_axes
from drivers.samples import ImuFlags, ImuSample, MagSample
from drivers.source import run_source

SYSFS_IIO_DEVICES = "/sys/bus/iio/devices"
IMU_NAMES = ("mpu9150", "mpu6050", "mpu6500", "mpu9250")
MAG_NAMES = ("ak8975",)
ACCEL = ("in_accel_x", "in_accel_y", "in_accel_z")
GYRO = ("in_anglvel_x", "in_anglvel_y", "in_anglvel_z")
TEMP = "in_temp"
TIMESTAMP = "in_timestamp"
GAUSS_TO_UT = 100.0
MILLI = 1e-3
NS_PER_S = 1_000_000_000
DEFAULT_BUFFER_LENGTH = 128  # records in the kernel buffer
READ_TIMEOUT_S = 0.02
MAX_READ_RECORDS = 64
GAP_PERIODS = 3.0
INT16_MIN, INT16_MAX = -32768, 32767

_TYPE_RE = re.compile(r"^(be|le):([su])(\d+)/(\d+)(?:X(\d+))?>>(\d+)$")


@dataclass(frozen=True)
class ScanType:
    """One ``scan_elements/*_type`` string, parsed."""

    big_endian: bool
    signed: bool
    realbits: int
    storagebits: int
    shift: int
    repeat: int = 1

    @property
    def nbytes(self) -> int:
        return self.storagebits // 8 * self.repeat

    def decode(self, data: bytes) -> int:
        v = int.from_bytes(data[: self.storagebits // 8], "big" if self.big_endian else "little")
        v = (v >> self.shift) & ((1 << self.realbits) - 1)
        if self.signed and v & (1 << (self.realbits - 1)):
            v -= 1 << self.realbits
        return v


def parse_scan_type(s: str) -> ScanType:
    """``"be:s16/16>>0"`` -> ScanType. Raises ValueError on anything else."""
    m = _TYPE_RE.match(s.strip())
    if not m:
        raise ValueError(f"not an IIO scan type: {s!r}")
    end, sign, real, storage, rep, shift = m.groups()
    t = ScanType(end == "be", sign == "s", int(real), int(storage), int(shift),
                 int(rep) if rep else 1)
    if t.storagebits % 8 or not 0 < t.realbits <= t.storagebits or t.shift >= t.storagebits:
        raise ValueError(f"inconsistent IIO scan type: {s!r}")
    return t


def record_layout(channels: dict[str, tuple[int, ScanType]]) -> tuple[list[tuple[str, int, ScanType]], int]:
    """Enabled channels {name: (index, type)} -> ([(name, byte offset, type)], record size).
    Each element aligned to its storage size; the record padded to the largest one."""
    out, off, largest = [], 0, 1
    for name, (_, t) in sorted(channels.items(), key=lambda kv: kv[1][0]):
        size = t.storagebits // 8
        if off % size:
            off += size - off % size
        out.append((name, off, t))
        off += t.nbytes
        largest = max(largest, size)
    if off % largest:
        off += largest - off % largest
    return out, off


def decode_record(rec: bytes, layout) -> dict[str, int]:
    return {name: t.decode(rec[off: off + t.nbytes]) for name, off, t in layout}


def find_iio_device(names, sysfs_root: str | os.PathLike = SYSFS_IIO_DEVICES) -> Path | None:
    """The first ``iio:deviceN`` whose ``name`` is one of ``names`` (lowest N first)."""
    root = Path(sysfs_root)
    try:
        devs = sorted(root.glob("iio:device*"), key=lambda p: int(p.name[10:] or 0))
    except (OSError, ValueError):
        return None
    for d in devs:
        try:
            if (d / "name").read_text().strip() in names:
                return d
        except OSError:
            continue
    return None


def _read(path: Path) -> str:
    return path.read_text().strip()


def _write(path: Path, value) -> None:
    with open(path, "w") as f:
        f.write(f"{value}\n")


@dataclass
class IioStats:
    opens: int = 0
    open_failures: int = 0
    samples: int = 0
    mag_samples: int = 0
    mag_errors: int = 0
    read_errors: int = 0  # the char device failed: closed and reopened
    resyncs: int = 0
    timestamp_clock: str = ""  # "monotonic", or "realtime" (offset-corrected)


class IioMpu9150Source:
    """The kernel's inv_mpu6050 IIO device (+ ak8975) as an ImuSample/MagSample source."""

    def __init__(self, device_dir: str | os.PathLike | None = None,
                 dev_node: str | os.PathLike | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sampling_frequency_hz: int | None = None,
                 mag_device_dir: str | os.PathLike | None | bool = True,
                 mag_rate_hz: float = 50.0,
                 buffer_length: int = DEFAULT_BUFFER_LENGTH,
                 sysfs_root: str | os.PathLike = SYSFS_IIO_DEVICES,
                 read_timeout_s: float = READ_TIMEOUT_S,
                 realtime_ns: Callable[[], int] = time.time_ns):
        """``device_dir`` None: find the device whose ``name`` is mpu9150/mpu6050/...;
        ``dev_node`` None: /dev/<device dir name>. ``mag_device_dir`` True: find "ak8975",
        False/None: no magnetometer, a path: that device. ``sampling_frequency_hz`` None:
        keep the kernel's setting."""
        if buffer_length < 2:
            raise ValueError("buffer_length must be >= 2")
        if mag_rate_hz < 0:
            raise ValueError("mag_rate_hz must be >= 0")
        self.device_dir = Path(device_dir) if device_dir else None
        self.dev_node = Path(dev_node) if dev_node else None
        self.clock_ns = clock_ns
        self.realtime_ns = realtime_ns
        self.sampling_frequency_hz = sampling_frequency_hz
        self.mag_device_dir = mag_device_dir
        self.mag_rate_hz = mag_rate_hz
        self.buffer_length = buffer_length
        self.sysfs_root = Path(sysfs_root)
        self.read_timeout_s = read_timeout_s
        self.stats = IioStats()
        self._fd: int | None = None
        self._rest = b""
        self._dev: Path | None = None
        self._mag: Path | None = None
        self._mag_scale = (1.0, 1.0, 1.0)
        self._next_mag_ns = 0
        self.layout: list = []
        self.record_bytes = 0
        self.accel_scale = self.gyro_scale = 1.0
        self.temp_scale_mc = self.temp_offset = None
        self.sample_period_ns: float | None = None
        self._ts_offset_ns = 0
        self._last_ts: int | None = None
        self._seq = 0

    @property
    def is_open(self) -> bool:
        return self._fd is not None

    # -- set-up ----------------------------------------------------------------------
    def open(self) -> None:
        """Configure the IIO buffer and open the char device. Raises ``DeviceNotFound``."""
        self.close()
        try:
            self._open()
        except (OSError, ValueError) as exc:
            self.stats.open_failures += 1
            self.close()
            raise DeviceNotFound(f"IIO MPU-9150 not usable: {exc}") from exc
        self.stats.opens += 1

    def _open(self) -> None:
        dev = self.device_dir or find_iio_device(IMU_NAMES, self.sysfs_root)
        if dev is None or not (dev / "name").is_file():
            raise FileNotFoundError(f"no IIO device named {'/'.join(IMU_NAMES)} in {self.sysfs_root}")
        self._dev = dev
        scan = dev / "scan_elements"
        _write(dev / "buffer" / "enable", 0)  # scan elements can only change when off
        clock_file = dev / "current_timestamp_clock"  # absent on old kernels (added in 4.10)
        clock = "realtime"
        if clock_file.is_file():
            try:
                _write(clock_file, "monotonic")
            except OSError:
                pass
            clock = _read(clock_file)
        if clock == "monotonic":
            self._ts_offset_ns = 0
        else:  # realtime stamps: move onto the monotonic clock (offset measured now)
            self._ts_offset_ns = self.realtime_ns() - self.clock_ns()
        self.stats.timestamp_clock = "monotonic" if clock == "monotonic" else "realtime"
        if self.sampling_frequency_hz is not None:
            _write(dev / "sampling_frequency", int(self.sampling_frequency_hz))
        freq = float(_read(dev / "sampling_frequency"))
        self.sample_period_ns = NS_PER_S / freq if freq > 0 else None
        self.accel_scale = float(_read(dev / "in_accel_scale"))
        self.gyro_scale = float(_read(dev / "in_anglvel_scale"))
        wanted = list(ACCEL) + list(GYRO) + [TEMP, TIMESTAMP]
        channels: dict[str, tuple[int, ScanType]] = {}
        for ch in wanted:
            if not (scan / f"{ch}_en").exists():
                if ch == TEMP:
                    continue  # older kernels: no temperature in the buffer
                raise FileNotFoundError(f"{scan / (ch + '_en')} missing")
            _write(scan / f"{ch}_en", 1)
            channels[ch] = (int(_read(scan / f"{ch}_index")), parse_scan_type(_read(scan / f"{ch}_type")))
        if TEMP in channels:
            self.temp_scale_mc = float(_read(dev / "in_temp_scale"))
            self.temp_offset = float(_read(dev / "in_temp_offset")) if (dev / "in_temp_offset").exists() else 0.0
        self.layout, self.record_bytes = record_layout(channels)
        trig = dev / "trigger" / "current_trigger"
        if trig.exists() and not _read(trig):  # the driver's own data-ready trigger
            _write(trig, f"{_read(dev / 'name')}-dev{dev.name[10:]}")
        _write(dev / "buffer" / "length", self.buffer_length)
        _write(dev / "buffer" / "enable", 1)
        node = self.dev_node or Path("/dev") / dev.name
        self._fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
        self._rest = b""
        self._last_ts = None
        self._open_mag()

    def _open_mag(self) -> None:
        self._mag = None
        if not self.mag_device_dir or self.mag_rate_hz == 0:
            return
        mag = (find_iio_device(MAG_NAMES, self.sysfs_root) if self.mag_device_dir is True
               else Path(self.mag_device_dir))
        if mag is None:
            return
        scales = []
        for ax in "xyz":
            p = mag / f"in_magn_{ax}_scale"
            scales.append(float(_read(p if p.exists() else mag / "in_magn_scale")))
        self._mag, self._mag_scale = mag, tuple(scales)
        self._next_mag_ns = self.clock_ns()

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
        if self._dev is not None:
            try:
                _write(self._dev / "buffer" / "enable", 0)
            except OSError:
                pass

    # -- data ------------------------------------------------------------------------
    def decode(self, rec: bytes) -> ImuSample:
        """One buffer record -> ImuSample (updates seq/gap state)."""
        v = decode_record(rec, self.layout)
        ts = v[TIMESTAMP] - self._ts_offset_ns
        flags = ImuFlags.NONE
        raw_a = [v[c] for c in ACCEL]
        raw_g = [v[c] for c in GYRO]
        if any(r in (INT16_MIN, INT16_MAX) for r in raw_a):
            flags |= ImuFlags.ACCEL_SATURATED
        if any(r in (INT16_MIN, INT16_MAX) for r in raw_g):
            flags |= ImuFlags.GYRO_SATURATED
        if self._last_ts is not None and self.sample_period_ns:
            dt = ts - self._last_ts
            if dt > GAP_PERIODS * self.sample_period_ns or dt <= 0:
                flags |= ImuFlags.TIMESTAMP_RESYNC
                self.stats.resyncs += 1
                if dt > 0:
                    self._seq += max(0, round(dt / self.sample_period_ns) - 1)
        self._last_ts = ts
        temp = math.nan
        if TEMP in v and self.temp_scale_mc is not None:
            temp = (v[TEMP] + self.temp_offset) * self.temp_scale_mc * MILLI
        s = ImuSample(
            t_mono_ns=ts,
            accel_m_s2=tuple(r * self.accel_scale for r in raw_a),
            gyro_rad_s=tuple(r * self.gyro_scale for r in raw_g),
            temp_c=temp,
            flags=flags,
            seq=self._seq,
        )
        self._seq += 1
        self.stats.samples += 1
        return s

    def read_mag(self) -> MagSample | None:
        """One magnetometer reading through sysfs (None on a read error, counted)."""
        if self._mag is None:
            return None
        t1 = self.clock_ns()
        try:
            raw = [int(_read(self._mag / f"in_magn_{ax}_raw")) for ax in "xyz"]
        except (OSError, ValueError):
            self.stats.mag_errors += 1
            return None
        t2 = self.clock_ns()
        ut = [r * s * GAUSS_TO_UT for r, s in zip(raw, self._mag_scale)]
        self.stats.mag_samples += 1
        return MagSample(t_mono_ns=(t1 + t2) // 2, mag_ut=ak8975_to_accel_axes(ut))

    def poll(self) -> list[ImuSample | MagSample]:
        """Wait up to the read timeout for records; return the decoded samples (and a mag
        sample when one is due). Raises ``OSError`` when the char device fails."""
        if self._fd is None:
            raise OSError(errno.EBADF, "IIO device not open")
        out: list[ImuSample | MagSample] = []
        ready, _, _ = select.select([self._fd], [], [], self.read_timeout_s)
        if ready:
            try:
                data = os.read(self._fd, MAX_READ_RECORDS * self.record_bytes)
            except BlockingIOError:
                data = None
            if data == b"":
                raise OSError(errno.ENODEV, "IIO char device closed")
            if data:
                buf = self._rest + data
                n = len(buf) // self.record_bytes
                for i in range(n):
                    out.append(self.decode(buf[i * self.record_bytes:(i + 1) * self.record_bytes]))
                self._rest = buf[n * self.record_bytes:]
        if self._mag is not None and self.clock_ns() >= self._next_mag_ns:
            self._next_mag_ns += round(NS_PER_S / self.mag_rate_hz)
            self._next_mag_ns = max(self._next_mag_ns, self.clock_ns())
            m = self.read_mag()
            if m is not None:
                out.append(m)
        return out

    # -- the Source protocol (drivers.source) ---------------------------------------------
    FAILURES = (OSError,)

    @property
    def latency_s(self) -> float:
        """0: the stamps are the kernel's interrupt times of the samples themselves."""
        return 0.0

    def progress(self) -> int:
        return self.stats.samples + self.stats.mag_samples

    def on_failure(self, exc: BaseException) -> None:
        self.stats.read_errors += 1

    def run(self, stop_event: threading.Event, emit: Callable, batch: bool = False) -> None:
        """Emit samples until ``stop_event`` is set; reopen (with backoff) on failures
        (``drivers.source.run_source``). ``batch``: one list per read, as the MPU-9150
        driver's ``run(batch=True)``."""
        run_source(self, stop_event, emit, batch=batch)
