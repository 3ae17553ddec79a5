"""TOML configuration, versioned and validated.

Every error names the key and the reason in one line (``ConfigError``), so that
``companion run --config FILE`` can exit with that line instead of a traceback.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

CONFIG_VERSION = 1
DEFAULT_CONFIG_PATH = Path("/etc/gps-ins-companion/config.toml")


class ConfigError(ValueError):
    """A configuration problem, with the dotted key it concerns."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason


@dataclass(frozen=True)
class ImuConfig:
    # "i2c" (Linux /dev/i2c-N through smbus2), "iio" (the kernel's inv_mpu6050 + ak8975
    # drivers), "sim" (the simulated vehicle's IMU) or "none" (no IMU: the receiver's fix is
    # passed through as GPS_INPUT, no ATTITUDE)
    backend: str = "i2c"
    bus: str = "/dev/i2c-1"  # device path, or a bus number as a string ("1")
    address: int = 0x68  # MPU-9150 I2C address (0x68 with AD0 low, 0x69 high)
    accel_range_g: int = 2  # +-2/4/8/16 g (the paper uses +-2 g)
    gyro_range_dps: int = 250  # +-250/500/1000/2000 deg/s (the paper uses +-250)
    dlpf_cfg: int = 3  # CONFIG.DLPF_CFG 0..6 (3: ~44 Hz accel / 42 Hz gyro bandwidth)
    sample_rate_hz: float = 100.0  # the paper processes at 100 Hz; up to 1000
    mag_rate_hz: float = 50.0  # AK8975 single-measurement trigger rate
    mounting: str = "chip_up_x_forward"  # see fusion.frames.MOUNTINGS
    # iio: the IIO device's sysfs directory ("" = the first named mpu9150/mpu6050/... under
    # /sys/bus/iio/devices); its magnetometer (ak8975) is looked up beside it
    iio_device: str = ""
    iio_dev_node: str = ""  # iio: the buffer's character device ("" = /dev/<device dir name>)


@dataclass(frozen=True)
class GpsConfig:
    # "serial" (NMEA/UBX over a UART or USB port), "gpsd" (a running gpsd's JSON),
    # "dronecan" (uavcan.equipment.gnss.Fix2 on a CAN bus, python-can) or "sim"
    backend: str = "serial"
    port: str = "/dev/ttyAMA0"
    baudrate: int = 9600  # 0: detect the receiver's rate on every (re)open
    protocol: str = "nmea"  # "nmea", or "auto": NMEA + u-blox UBX (+ RTCM3 skipped) mixed
    ubx_rate_hz: float = 0.0  # > 0: configure a u-blox receiver to this rate + NAV-PVT on open
    gpsd_host: str = "127.0.0.1"  # gpsd: where gpsd listens
    gpsd_port: int = 2947
    gpsd_device: str = ""  # gpsd: watch only this device path ("" = every device)
    can_interface: str = "socketcan"  # dronecan: python-can interface (socketcan, slcan, ...)
    can_channel: str = "can0"  # dronecan: e.g. "can0", or "/dev/ttyACM0" for slcan
    can_bitrate: int = 1_000_000  # dronecan: bit/s (DroneCAN's usual 1 Mbit/s)
    can_source_node: int = 0  # dronecan: accept Fix2 only from this node id (0 = any node)


@dataclass(frozen=True)
class FusionConfig:
    profile: str = "robust"  # "robust": 15-state error-state EKF (default); "paper": Kwon 2015 equation by equation
    declination_deg: float = 0.0  # magnetic declination, east positive (configured value)
    # "configured": declination_deg; "wmm": World Magnetic Model 2025 at the first fix
    declination_source: str = "configured"
    calibration_s: float = 3.0  # rest period at start-up used for bias calibration
    gps_latency_s: float = 0.1  # receiver output delay; robust fuses each fix at arrival - this
    # navigator steps per second: IMU samples are integrated (coning-corrected delta angles)
    # in groups of round(imu.sample_rate_hz / this); the paper processes at 100 Hz
    update_rate_hz: float = 100.0
    # robust: the yaw is reported (GPS_INPUT.yaw, HIL_GPS / GPS_RAW_INT heading...) only while
    # its 1-sigma is below this and no yaw recovery is in progress; otherwise "no yaw"
    heading_max_std_deg: float = 5.0
    # installation calibration (`companion calibrate imu|mag`); "" = none
    calibration_file: str = "/var/lib/gps-ins-companion/calibration.json"
    # robust: the filters' hot kernels compiled (fusion._navcore, built at install where a C
    # compiler is found) or in the Python reference: "auto" (compiled where built),
    # "compiled" (refuse to start without it), "reference"
    core: str = "auto"


@dataclass(frozen=True)
class MavlinkConfig:
    # each a pymavlink connection string ("udpout:127.0.0.1:14550", "/dev/ttyAMA0,921600")
    # or a mavlink-router-style table {type="serial", device=..., baud=..., messages=[...]}
    endpoints: list[str | dict] = field(default_factory=lambda: ["udpout:127.0.0.1:14550"])
    profile: str = "ardupilot"  # "ardupilot" (GPS_INPUT), "px4" (HIL_GPS), "standalone"
    system_id: int | str = 1  # the vehicle's system id, or "auto": learned from the autopilot
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    vehicle_type: int = 10  # MAV_TYPE of the standalone profile (10: ground rover)
    signing_key: str = ""  # path of a 0600 key file, or "credential:NAME" (systemd); "" = off
    require_signed: bool = False  # reject unsigned incoming frames (needs signing_key)
    signing_state: str = "/var/lib/gps-ins-companion/signing-timestamp.json"
    gps_id: int = 0  # zero-based GPS slot on the autopilot (ArduPilot drops a mismatch)
    # px4 profile: GLOBAL_POSITION_SENSOR's id, PX4's aux global position source (set
    # EKF2_AGP0_ID to the same value; 0 disables it in PX4, and here: not sent)
    px4_aux_global_position_id: int = 1
    attitude_rate_hz: float = 10.0
    gps_input_rate_hz: float = 10.0  # ArduPilot calls a GPS unhealthy beyond ~215 ms between updates
    heartbeat_rate_hz: float = 1.0
    # the MAVLink parameter protocol on component 191 (companion.params): "read-write",
    # "read-only" or "off"; an endpoint table's own params = ... overrides it there
    params: str = "read-write"
    # values set from a ground station, kept here (never in this file); applied over it
    params_file: str = "/var/lib/gps-ins-companion/param-overrides.json"
    # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (onboard computer: restart the service):
    # "disarmed" (refused while the autopilot is armed or the vehicle moves), "always", "never"
    reboot: str = "disarmed"


@dataclass(frozen=True)
class HealthConfig:
    imu_stale_s: float = 0.5  # no IMU sample for longer: IMU lost, ATTITUDE stops
    gps_stale_s: float = 2.0  # no GPS fix with a position for longer: GPS lost


@dataclass(frozen=True)
class LogConfig:
    enabled: bool = True
    dir: str = "/var/lib/gps-ins-companion/logs"
    max_bytes: int = 256 * 1024 * 1024  # a new file after this size
    max_duration_s: float = 3600.0  # or after this long
    # records queued for the log's writer thread at most; beyond, new ones are dropped
    # and counted (the navigation never waits for the disk): companion.sink
    queue_max_records: int = 8192


@dataclass(frozen=True)
class LiveConfig:
    """The Foxglove WebSocket live view (``companion.live``; the optional extra ``live``)."""
    port: int = 0  # 0: off; e.g. 8765 (Foxglove's default)
    host: str = "127.0.0.1"  # no authentication: anyone reaching host:port sees the vehicle


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "tennis_court"
    origin: list[float] = field(default_factory=lambda: [37.5665, 126.9780, 30.0])
    seed: int = 0
    gps_rate_hz: float = 5.0


@dataclass(frozen=True)
class Config:
    version: int = CONFIG_VERSION
    imu: ImuConfig = field(default_factory=ImuConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    log: LogConfig = field(default_factory=LogConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    sim: SimConfig = field(default_factory=SimConfig)


_CHOICES: dict[str, tuple] = {
    "imu.backend": ("i2c", "iio", "sim", "none"),
    "gps.backend": ("serial", "gpsd", "dronecan", "sim"),
    "gps.protocol": ("nmea", "auto"),
    "fusion.profile": ("paper", "robust"),
    "fusion.declination_source": ("configured", "wmm"),
    "fusion.core": ("auto", "compiled", "reference"),
    "mavlink.profile": ("ardupilot", "px4", "standalone"),
    "mavlink.params": ("off", "read-only", "read-write"),
    "mavlink.reboot": ("disarmed", "always", "never"),
    "imu.accel_range_g": (2, 4, 8, 16),
    "imu.address": (0x68, 0x69),  # the MPU-9150's AD0 low / high
    "imu.gyro_range_dps": (250, 500, 1000, 2000),
}
_RANGES: dict[str, tuple[float, float]] = {
    "imu.dlpf_cfg": (0, 6),
    "imu.sample_rate_hz": (4.0, 1000.0),
    "imu.mag_rate_hz": (1.0, 100.0),
    "fusion.declination_deg": (-180.0, 180.0),
    "fusion.calibration_s": (0.5, 60.0),
    "gps.ubx_rate_hz": (0.0, 25.0),
    "gps.gpsd_port": (1, 65535),
    "gps.can_bitrate": (10_000, 8_000_000),  # CAN 2.0 from 10 kbit/s; CAN FD data phase up to 8 Mbit/s
    "gps.can_source_node": (0, 127),
    "fusion.gps_latency_s": (0.0, 1.0),
    "fusion.update_rate_hz": (10.0, 1000.0),
    "fusion.heading_max_std_deg": (0.5, 45.0),
    "mavlink.component_id": (1, 255),
    "mavlink.vehicle_type": (0, 255),
    "health.imu_stale_s": (0.05, 10.0),
    "health.gps_stale_s": (0.2, 60.0),
    "mavlink.gps_id": (0, 9),
    "mavlink.px4_aux_global_position_id": (0, 255),
    "mavlink.attitude_rate_hz": (0.1, 100.0),
    "mavlink.gps_input_rate_hz": (1.0, 20.0),
    "mavlink.heartbeat_rate_hz": (0.1, 10.0),
    "sim.gps_rate_hz": (1.0, 10.0),
    "log.max_bytes": (1024 * 1024, 1 << 40),
    "log.max_duration_s": (10.0, 7 * 86400.0),
    "log.queue_max_records": (16, 10_000_000),
    "live.port": (0, 65535),
}


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value, tp):
    """Check ``value`` against the annotated type ``tp``; return the value to store."""
    origin = typing.get_origin(tp)
    if origin is types.UnionType:  # the first member type that accepts the value
        errors = []
        for member in typing.get_args(tp):
            try:
                return _coerce(key, value, member)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, " or ".join(errors))
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {value!r}")
        return value
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(key, f"expected a list of {_type_name(item_tp)}, got {value!r}")
        return [_coerce(f"{key}[{i}]", v, item_tp) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")  # programming error


def _build(cls, data: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            dotted = f"{prefix}{key}"
            raise ConfigError(dotted, f"unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        dotted = f"{prefix}{f.name}"
        tp = hints[f.name]
        value = data[f.name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(dotted, f"expected a [{dotted}] table, got {value!r}")
            kwargs[f.name] = _build(tp, value, dotted + ".")
            continue
        value = _coerce(dotted, value, tp)
        if dotted in _CHOICES and value not in _CHOICES[dotted]:
            choices = ", ".join(repr(c) for c in _CHOICES[dotted])
            raise ConfigError(dotted, f"{value!r} is not one of {choices}")
        if dotted in _RANGES:
            lo, hi = _RANGES[dotted]
            if not lo <= value <= hi:
                raise ConfigError(dotted, f"{value!r} is outside [{lo}, {hi}]")
        kwargs[f.name] = value
    return cls(**kwargs)


def _check_semantics(cfg: Config) -> None:
    from fusion.frames import MOUNTINGS

    if cfg.version != CONFIG_VERSION:
        raise ConfigError("version", f"this daemon reads config version {CONFIG_VERSION}, got {cfg.version}")
    problem = imu_rate_problem(cfg.imu.sample_rate_hz, cfg.imu.dlpf_cfg)
    if problem is not None:
        raise ConfigError("imu.sample_rate_hz", problem)
    if cfg.imu.mounting not in MOUNTINGS:
        raise ConfigError("imu.mounting", f"unknown mounting {cfg.imu.mounting!r} (known: {', '.join(sorted(MOUNTINGS))})")
    if cfg.gps.baudrate != 0 and not 1200 <= cfg.gps.baudrate <= 921600:
        raise ConfigError("gps.baudrate", f"{cfg.gps.baudrate!r} is outside [1200, 921600] (0: autodetect)")
    if cfg.gps.backend == "gpsd" and not cfg.gps.gpsd_host.strip():
        raise ConfigError("gps.gpsd_host", "empty host name")
    if cfg.gps.backend == "dronecan":
        from can.interfaces import VALID_INTERFACES

        if cfg.gps.can_interface not in VALID_INTERFACES:
            raise ConfigError("gps.can_interface", (
                f"{cfg.gps.can_interface!r} is not a python-can interface "
                f"(known: {', '.join(sorted(VALID_INTERFACES))})"))
        if not cfg.gps.can_channel.strip():
            raise ConfigError("gps.can_channel", "empty CAN channel")
    if len(cfg.sim.origin) != 3:
        raise ConfigError("sim.origin", "expected [lat_deg, lon_deg, alt_msl_m]")
    lat, lon, _ = cfg.sim.origin
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise ConfigError("sim.origin", f"latitude/longitude out of range: {cfg.sim.origin!r}")
    from drivers.mpu9150 import MAX_READ_BATCH_SAMPLES
    from fusion.imu_integrator import group_size

    group = group_size(cfg.imu.sample_rate_hz, cfg.fusion.update_rate_hz)
    if group > MAX_READ_BATCH_SAMPLES:  # one FIFO read per group must fit half the FIFO
        raise ConfigError("fusion.update_rate_hz", (
            f"{cfg.fusion.update_rate_hz:g} Hz makes groups of {group} IMU samples at "
            f"{cfg.imu.sample_rate_hz:g} Hz; at most {MAX_READ_BATCH_SAMPLES} fit one FIFO read "
            f"(use >= {cfg.imu.sample_rate_hz / MAX_READ_BATCH_SAMPLES:.1f} Hz)"))
    if not cfg.mavlink.endpoints:
        raise ConfigError("mavlink.endpoints", "at least one endpoint is required")
    from mavlink_bridge.config import parse_endpoint_config, parse_endpoint_url

    for i, ep in enumerate(cfg.mavlink.endpoints):
        try:
            parse_endpoint_config(ep) if isinstance(ep, dict) else parse_endpoint_url(ep)
        except ValueError as exc:
            raise ConfigError(f"mavlink.endpoints[{i}]", str(exc)) from None
    sid = cfg.mavlink.system_id
    if isinstance(sid, str) and sid != "auto":
        raise ConfigError("mavlink.system_id", f"expected 1..255 or \"auto\", got {sid!r}")
    if isinstance(sid, int) and not 1 <= sid <= 255:
        raise ConfigError("mavlink.system_id", f"{sid!r} is outside [1, 255]")
    if cfg.live.port and not cfg.live.host.strip():
        raise ConfigError("live.host", "expected an address to bind, e.g. \"127.0.0.1\"")
    if cfg.mavlink.require_signed and not cfg.mavlink.signing_key:
        raise ConfigError("mavlink.require_signed", "needs mavlink.signing_key")


def imu_rate_problem(rate_hz: float, dlpf_cfg: int = 3) -> str | None:
    """Why the MPU-9150 cannot sample at ``rate_hz`` (its gyro output rate divided by
    1 + SMPLRT_DIV, an integer 0..255: 1 kHz with the DLPF on, 8 kHz with DLPF_CFG 0),
    with the nearest rates it can; None if it can. Not rounded: the timestamps and the
    fusion step follow the configured rate, so it must be the one the chip runs at."""
    from drivers.mpu9150 import Mpu9150Config

    try:
        Mpu9150Config(sample_rate_hz=rate_hz, dlpf_cfg=dlpf_cfg)
    except ValueError as exc:
        return str(exc).removeprefix("sample_rate_hz ")
    return None


def config_from_dict(data: dict) -> Config:
    """Build and validate a Config from parsed TOML."""
    if "version" not in data:
        raise ConfigError("version", f"missing (this daemon reads version = {CONFIG_VERSION})")
    cfg = _build(Config, data, "")
    _check_semantics(cfg)
    return cfg


def load_config(path: str | os.PathLike) -> Config:
    """Read, parse and validate a TOML config file; raises ConfigError naming the key."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError("", f"config file {p} does not exist") from None
    except OSError as exc:
        raise ConfigError("", f"cannot read config file {p}: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"{p}: not valid TOML: {exc}") from None
    return config_from_dict(data)


def check_devices(cfg: Config) -> None:
    """Fail early, naming the key, when a configured device node does not exist or the
    I2C bus is not an I2C adapter (``run`` without ``--check``; ``companion.preflight``
    probes deeper)."""
    if cfg.imu.backend == "i2c":
        from companion.preflight import open_i2c_bus

        open_i2c_bus(cfg.imu.bus).close()
    if cfg.imu.backend == "iio":
        check_iio_device(cfg)
    if cfg.gps.backend == "serial" and not os.path.exists(cfg.gps.port):
        raise ConfigError("gps.port", f"serial device {cfg.gps.port} does not exist")
    if cfg.gps.backend == "dronecan":
        check_can_channel(cfg)
    check_signing_key(cfg)
    check_navigation_core(cfg)


def check_navigation_core(cfg: Config) -> str:
    """The line saying which navigation core runs (``fusion.navcore``); ConfigError for
    ``fusion.core = "compiled"`` where the compiled core was not built."""
    from fusion import navcore

    if cfg.fusion.core == "compiled" and not navcore.available():
        raise ConfigError("fusion.core", (
            f'"compiled", but {navcore.UNAVAILABLE_REASON}: reinstall with a C compiler and '
            'Python headers (apt install gcc python3-dev), or set fusion.core = "auto"'))
    return navcore.describe(cfg.fusion.core)


def check_iio_device(cfg: Config) -> str:
    """The IIO device directory of ``imu.backend = "iio"`` (found by name when not
    configured); ConfigError naming the key otherwise."""
    if not cfg.imu.iio_device:
        from drivers.iio import IMU_NAMES, SYSFS_IIO_DEVICES, find_iio_device

        found = find_iio_device(IMU_NAMES, SYSFS_IIO_DEVICES)
        if found is None:
            raise ConfigError("imu.iio_device", (
                f"no IIO device named {'/'.join(IMU_NAMES)} under {SYSFS_IIO_DEVICES} "
                "(is the inv_mpu6050 driver bound? or name the device)"))
        return str(found)
    if not os.path.isfile(os.path.join(cfg.imu.iio_device, "name")):
        raise ConfigError("imu.iio_device", f"{cfg.imu.iio_device} is not an IIO device directory (no 'name' file)")
    if cfg.imu.iio_dev_node and not os.path.exists(cfg.imu.iio_dev_node):
        raise ConfigError("imu.iio_dev_node", f"IIO character device {cfg.imu.iio_dev_node} does not exist")
    return cfg.imu.iio_device


def check_can_channel(cfg: Config) -> str:
    """The CAN channel of ``gps.backend = "dronecan"`` exists (a socketcan network
    interface, up; a serial adapter's device); ConfigError naming the key otherwise.
    Returns a description."""
    g = cfg.gps
    if g.can_interface == "socketcan":
        net = f"/sys/class/net/{g.can_channel}"
        hint = f"(ip link set {g.can_channel} up type can bitrate {g.can_bitrate})"
        if not os.path.exists(net):
            raise ConfigError("gps.can_channel", f"no CAN network interface {g.can_channel!r} {hint}")
        try:
            state = Path(net, "operstate").read_text().strip()
        except OSError:
            state = "unknown"
        if state == "down":
            raise ConfigError("gps.can_channel", f"CAN interface {g.can_channel} is down {hint}")
        return f"socketcan {g.can_channel} ({state})"
    if g.can_interface in ("slcan", "serial"):
        dev = g.can_channel.split("@")[0]
        if not os.path.exists(dev):
            raise ConfigError("gps.can_channel", f"serial CAN adapter {g.can_channel} does not exist")
        return f"{g.can_interface} {g.can_channel}"
    return f"{g.can_interface} {g.can_channel}"


def check_signing_key(cfg: Config) -> None:
    """The MAVLink signing key must be readable, 0600 and 32 bytes (or hex / passphrase)."""
    if not cfg.mavlink.signing_key:
        return
    from mavlink_bridge.signing import load_signing_key

    try:
        load_signing_key(cfg.mavlink.signing_key)
    except (OSError, ValueError) as exc:
        raise ConfigError("mavlink.signing_key", str(exc)) from None

