"""``companion run --check``: open and probe everything the run will use, as a checklist.

Each item names the config key it concerns and says ``ok``, ``warn`` (works now, but
worth knowing), ``FAIL`` (the run would not work: exit 2) or ``--`` (not used):

- ``imu.bus``: the I2C device opens and is an I2C adapter (smbus2's ``I2C_FUNCS`` ioctl),
  then ``imu.address``: the MPU-9150's WHO_AM_I (0x75) reads 0x68 there. Only reads: a
  running daemon's chip is not reset.
- ``gps.port``: the serial port opens at ``gps.baudrate`` and delivers checksum-valid
  NMEA or UBX within ``GPS_PROBE_S`` (the protocol and count are reported); with
  ``gps.baudrate = 0`` the rate is detected first (``drivers.baud.detect_baud``); at a
  fixed rate that gives only noise, the other rates are tried to say which one works.
- ``mavlink.endpoints[i]``: each endpoint opens as the run would open it: listening
  sockets bind, host names resolve, serial devices open (a failure is ``FAIL``); a TCP
  server that refuses now is ``warn`` (the run retries it). With the ardupilot profile an
  open endpoint's row also says which ``GPS1_DELAY_MS`` matches it (``mavlink_bridge.lag``).
- ``log.dir``: created if missing and writable (a file is written and removed), with its
  free space (``warn`` below ``LOG_MIN_FREE_BYTES``).
- ``fusion.calibration_file``: loads as the daemon loads it (``""``: not used).
- ``mavlink.signing_key``: readable, 0600, 32 bytes; ``mavlink.signing_state``'s
  directory writable (``warn`` otherwise: the timestamp would not persist).

With ``imu.backend``/``gps.backend = "sim"`` the simulated devices are probed the same
way: WHO_AM_I on the smbus2-shaped simulated bus, bytes from the pseudo-terminal the
simulated receiver writes into. ``gps.backend = "gpsd"``: a TCP connection to
``gps.gpsd_host:gpsd_port`` must get gpsd's VERSION greeting; ``"dronecan"``: the CAN
interface exists and is up (socketcan ``operstate``; a serial adapter's device) and
python-can opens it; ``imu.backend = "iio"``: the IIO device directory is found;
``"none"``: nothing to probe.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from companion.config import Config, ConfigError

GPS_PROBE_S = 2.0  # bytes read from the GPS port (a 1 Hz receiver sends two epochs)
ENDPOINT_PROBE_S = 2.0  # longest wait for a name to resolve / a TCP connect to finish
LOG_MIN_FREE_BYTES = 256 * 1024 * 1024  # below this the log directory is a warning

OK, WARN, FAIL, SKIP = "ok", "warn", "FAIL", "--"


@dataclass
class CheckItem:
    status: str  # OK, WARN, FAIL, SKIP
    key: str  # the config key it concerns
    text: str

    def line(self) -> str:
        return f"  {self.status:<4}  {self.key}: {self.text}"


def i2c_bus_path(bus: str) -> str:
    return bus if bus.startswith("/") else f"/dev/i2c-{bus}"


def open_i2c_bus(bus: str):
    """The configured I2C adapter as an ``smbus2.SMBus``; ``ConfigError("imu.bus")`` naming
    the cause when the device is missing, not accessible, or not an I2C adapter."""
    from drivers.i2c import open_smbus

    path = i2c_bus_path(bus)
    if not os.path.exists(path):
        raise ConfigError("imu.bus", f"I2C device {path} does not exist (is i2c-dev loaded and the bus enabled?)")
    try:
        return open_smbus(path)
    except OSError as exc:
        if exc.errno == errno.ENOTTY:
            raise ConfigError("imu.bus", f"{path} is not an I2C adapter (the I2C_FUNCS ioctl fails: "
                                         f"[Errno {exc.errno}] {os.strerror(exc.errno)})") from None
        if exc.errno == errno.EACCES:
            raise ConfigError("imu.bus", f"cannot open {path}: permission denied (is the user in group i2c?)") from None
        raise ConfigError("imu.bus", f"cannot open {path}: {_oserr(exc)}") from None


def _oserr(exc: BaseException) -> str:
    if isinstance(exc, OSError) and isinstance(exc.errno, int) and exc.errno > 0:
        return f"[Errno {exc.errno}] {os.strerror(exc.errno)}"
    return str(exc) or type(exc).__name__


def _writable_dir(key: str, d: Path) -> Path:
    """``d``, or its nearest existing ancestor when ``d`` is still to be created, after
    writing (and removing) a file there; ``ConfigError(key)`` if that fails. Nothing is
    left behind, nothing created."""
    base = d
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise ConfigError(key, f"{d}: {base} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=base, prefix=".companion-check-"):
            pass
    except OSError as exc:
        what = f"{d} is not writable" if base == d else f"{d} cannot be created in {base}"
        raise ConfigError(key, f"{what}: {_oserr(exc)}") from None
    return base


class Preflight:
    """Runs the checks of the module doc on ``cfg``; ``sim`` is the simulated vehicle
    (not started) when the backends are "sim"."""

    def __init__(self, cfg: Config, config_path: str, sim=None, gps_probe_s: float = GPS_PROBE_S,
                 on_item=None, overrides=None):
        """``on_item(item)`` is called as each item is decided (to print it at once);
        ``overrides``: what ``companion.params.apply_overrides`` made of the parameter
        overrides file (``cfg`` is then the TOML's plus them)."""
        self.on_item = on_item
        self.overrides = overrides
        self.cfg = cfg
        self.config_path = config_path
        self.sim = sim
        self.gps_probe_s = gps_probe_s
        self.items: list[CheckItem] = []

    def _add(self, status: str, key: str, text: str) -> CheckItem:
        item = CheckItem(status, key, text)
        self.items.append(item)
        if self.on_item is not None:
            self.on_item(item)
        return item

    @property
    def failures(self) -> list[CheckItem]:
        return [i for i in self.items if i.status == FAIL]

    def run(self) -> list[CheckItem]:
        self._add(OK, "config", f"{self.config_path} (version {self.cfg.version})")
        for check in (self.check_imu, self.check_gps, self.check_endpoints, self.check_log_dir,
                      self.check_calibration, self.check_signing, self.check_live, self.check_core,
                      self.check_params):
            try:
                check()
            except ConfigError as exc:
                self._add(FAIL, exc.key, exc.reason)
        return self.items

    # -- IMU -----------------------------------------------------------------------------
    def check_imu(self) -> None:
        from drivers import mpu9150_regs as R

        icfg = self.cfg.imu
        if icfg.backend == "none":
            self._add(SKIP, "imu.backend", "none: the receiver's fix is passed through, no attitude")
            return
        if icfg.backend == "iio":
            from companion.config import check_iio_device

            self._add(OK, "imu.iio_device", f"{check_iio_device(self.cfg)}: kernel IIO device")
            return
        if icfg.backend == "sim":
            bus, where, owned = self.sim.i2c_bus, "simulated I2C bus", False
        else:
            bus, owned = open_i2c_bus(icfg.bus), True
            where = f"{i2c_bus_path(icfg.bus)} (an I2C adapter)"
        try:
            try:
                who = bus.read_byte_data(icfg.address, R.WHO_AM_I)
            except OSError as exc:
                if exc.errno == errno.EBUSY:
                    raise ConfigError("imu.address", (
                        f"0x{icfg.address:02X} on {where} is claimed by a kernel driver "
                        "(inv_mpu6050 loaded? unbind it, or it owns the chip)")) from None
                raise ConfigError("imu.address", f"no device answers at 0x{icfg.address:02X} on {where}: "
                                                 f"{_oserr(exc)} (wiring, power, AD0 level?)") from None
        finally:
            if owned:
                bus.close()
        if who != R.WHO_AM_I_MPU9150:
            other = R.WHO_AM_I_OTHERS.get(who, "an unknown device")
            raise ConfigError("imu.address", f"WHO_AM_I at 0x{icfg.address:02X} on {where} is 0x{who:02X} "
                                             f"({other}), expected 0x{R.WHO_AM_I_MPU9150:02X} (MPU-9150)")
        self._add(OK, "imu.bus", f"{where}: MPU-9150 WHO_AM_I 0x{who:02X} at 0x{icfg.address:02X}; "
                                 f"{icfg.sample_rate_hz:g} Hz")

    # -- GPS -----------------------------------------------------------------------------
    def check_gps(self) -> None:
        g = self.cfg.gps
        if g.backend == "gpsd":
            self._probe_gpsd()
            return
        if g.backend == "dronecan":
            self._probe_can()
            return
        if g.backend == "sim":
            self.sim.start()  # the simulated receiver writes into a real pty from now on
            port, label = self.sim.gps_port_path, "simulated receiver"
        else:
            port, label = g.port, g.port
            if not os.path.exists(port):
                raise ConfigError("gps.port", f"serial device {port} does not exist")
        self._probe_gps(port, label)

    def _probe_gpsd(self) -> None:
        """gpsd reachable: it greets every client with a VERSION object."""
        import json
        import socket

        g = self.cfg.gps
        where = f"gpsd at {g.gpsd_host}:{g.gpsd_port}"
        try:
            with socket.create_connection((g.gpsd_host, g.gpsd_port), timeout=GPS_PROBE_S) as sock:
                sock.settimeout(GPS_PROBE_S)
                line = sock.makefile("rb").readline(4096)
        except OSError as exc:
            raise ConfigError("gps.gpsd_host", f"{where}: {_oserr(exc)} (is gpsd running?)") from None
        try:
            hello = json.loads(line)
        except ValueError:
            hello = {}
        if hello.get("class") != "VERSION":
            raise ConfigError("gps.gpsd_port", f"{where} answered {line[:60]!r}, not gpsd's VERSION")
        self._add(OK, "gps.gpsd_host", f"{where}: gpsd {hello.get('release', '?')}")

    def _probe_can(self) -> None:
        """The CAN interface exists and is up, and python-can opens it."""
        from companion.config import check_can_channel

        g = self.cfg.gps
        what = check_can_channel(self.cfg)
        try:
            import can

            bus = can.Bus(interface=g.can_interface, channel=g.can_channel, bitrate=g.can_bitrate)
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds
            raise ConfigError("gps.can_channel", f"python-can cannot open {what}: {exc}") from None
        bus.shutdown()
        self._add(OK, "gps.can_channel", f"{what} opens, {g.can_bitrate} bit/s")

    def _probe_gps(self, port: str, label: str) -> None:
        import serial

        from drivers.baud import DEFAULT_CANDIDATES, detect_baud

        g = self.cfg.gps
        baud = g.baudrate
        detected = ""
        if baud == 0:
            try:
                baud = detect_baud(port, DEFAULT_CANDIDATES)
            except (serial.SerialException, OSError) as exc:
                raise ConfigError("gps.port", self._open_error(port, exc)) from None
            if baud is None:
                raise ConfigError("gps.baudrate", (
                    f"0 (detect): no valid NMEA/UBX from {label} at any of "
                    f"{', '.join(map(str, DEFAULT_CANDIDATES))} baud"))
            detected = " (detected)"
        try:
            n_bytes, acc = self._sample(port, baud)
        except (serial.SerialException, OSError) as exc:
            raise ConfigError("gps.port", self._open_error(port, exc)) from None
        nmea, ubx = acc.get("nmea", 0), acc.get("ubx", 0)
        if nmea == 0 and ubx == 0:
            if n_bytes == 0:
                raise ConfigError("gps.port", (
                    f"no bytes from {label} in {self.gps_probe_s:g} s at {baud} baud "
                    "(receiver powered? its TX wired to this port's RX?)"))
            others = tuple(b for b in DEFAULT_CANDIDATES if b != baud)
            try:
                right = detect_baud(port, others)
            except (serial.SerialException, OSError):
                right = None
            hint = (f"the receiver sends at {right} baud (set gps.baudrate = {right}, or 0 to detect)"
                    if right else "nor at any other rate")
            raise ConfigError("gps.baudrate", (
                f"{baud}: {n_bytes} bytes from {label} in {self.gps_probe_s:g} s but no valid "
                f"NMEA/UBX; {hint}"))
        if g.protocol == "nmea" and nmea == 0:
            raise ConfigError("gps.protocol", (
                f"\"nmea\", but {label} sends UBX only ({ubx} frames in {self.gps_probe_s:g} s): "
                "set gps.protocol = \"auto\""))
        kinds = "+".join(k for k, n in (("NMEA", nmea), ("UBX", ubx)) if n)
        counts = ", ".join(f"{n} {w}" for n, w in ((nmea, "NMEA sentences"), (ubx, "UBX frames")) if n)
        self._add(OK, "gps.port", f"{label} at {baud} baud{detected}: {kinds} ({counts} in "
                                  f"{self.gps_probe_s:g} s)")

    @staticmethod
    def _open_error(port: str, exc: BaseException) -> str:
        err = getattr(exc, "errno", None)
        if err == errno.EACCES:
            return f"cannot open {port}: permission denied (is the user in group dialout?)"
        return f"cannot open {port}: {_oserr(exc)}"

    def _sample(self, port: str, baud: int) -> tuple[int, dict]:
        """(bytes read, accepted items by kind) from ``port`` at ``baud`` for the probe time."""
        import serial

        from drivers.gps_stream import GnssStreamParser

        parser = GnssStreamParser()
        n = 0
        with serial.Serial(port, baud, timeout=0.05) as ser:
            try:
                ser.reset_input_buffer()
            except (serial.SerialException, OSError):
                pass
            deadline = time.monotonic() + self.gps_probe_s
            while time.monotonic() < deadline:
                data = ser.read(max(1, min(ser.in_waiting or 0, 4096)))
                if data:
                    n += len(data)
                    parser.feed(data)
        return n, dict(parser.stats.accepted)

    # -- MAVLink -------------------------------------------------------------------------
    def check_endpoints(self) -> None:
        from mavlink_bridge.link import MavlinkEndpoint

        m = self.cfg.mavlink
        src = {"source_system": m.system_id if isinstance(m.system_id, int) else 1,
               "source_component": m.component_id}
        eps = [MavlinkEndpoint.from_config(ep, **src) if isinstance(ep, dict) else MavlinkEndpoint(ep, **src)
               for ep in m.endpoints]
        try:
            deadline = time.monotonic() + ENDPOINT_PROBE_S
            while time.monotonic() < deadline and any(
                    not ep.connected and ep.problem is None for ep in eps):
                for ep in eps:
                    ep.poll()
                time.sleep(0.02)
            for i, ep in enumerate(eps):
                key = f"mavlink.endpoints[{i}]"
                if ep.connected:
                    does = {"udpout": "sends to", "udpin": "listening on", "tcpin": "listening on",
                            "tcp": "connected to", "serial": "open:"}[ep.kind]
                    where = ep.url if ep.kind == "serial" else ep.address
                    self._add(OK, key, f"{ep.name}: {does} {where}{self.autopilot_lag(ep)}")
                elif ep.problem_kind == "connect":
                    self._add(WARN, key, f"{ep.name}: {ep.problem} (nobody listening now: the run retries)")
                elif ep.problem is not None:
                    self._add(FAIL, key, f"{ep.name}: {ep.problem}")
                else:
                    self._add(WARN, key, f"{ep.name}: no answer within {ENDPOINT_PROBE_S:g} s (the run retries)")
        finally:
            for ep in eps:
                ep.close()

    def autopilot_lag(self, ep) -> str:
        """The ardupilot profile: the ``GPS1_DELAY_MS`` that matches endpoint ``ep`` (a
        ``MavlinkEndpoint``), as a clause for its row ("" for the other profiles)."""
        from mavlink_bridge.lag import gps_delay_text

        m = self.cfg.mavlink
        if m.profile != "ardupilot":
            return ""
        baud = ep.baud if ep.kind == "serial" else None
        return "; " + gps_delay_text(baud, signed=bool(m.signing_key))

    # -- log -----------------------------------------------------------------------------
    def check_log_dir(self) -> None:
        lc = self.cfg.log
        if not lc.enabled:
            self._add(SKIP, "log.dir", "logging off (log.enabled = false)")
            return
        d = Path(lc.dir)
        base = _writable_dir("log.dir", d)
        free = shutil.disk_usage(base).free
        text = (f"{d} writable" if base == d else
                f"{d} does not exist yet; {base} is writable (the run creates it)")
        text += f", {free / 2**30:.1f} GiB free"
        if free < LOG_MIN_FREE_BYTES:
            self._add(WARN, "log.dir", text + f" (less than {LOG_MIN_FREE_BYTES // 2**20} MiB: logging "
                                              "will stop when it is full)")
        else:
            self._add(OK, "log.dir", text)

    # -- parameters ----------------------------------------------------------------------
    def check_params(self) -> None:
        """The parameter protocol's mode, the overrides applied over the TOML (each with
        the TOML's value), the ones skipped, and whether a set could be saved."""
        m = self.cfg.mavlink
        if m.params == "off":
            self._add(SKIP, "mavlink.params", "parameter protocol off (mavlink.params = \"off\")")
        else:
            self._add(OK, "mavlink.params", f"component {m.component_id} serves its parameters "
                                            f"({m.params})")
        ov = self.overrides
        if ov is None:
            from companion.params import apply_overrides

            _, ov = apply_overrides(self.cfg)
        for problem in ov.problems:
            self._add(WARN, "mavlink.params_file", problem)
        for line in ov.applied_lines():
            self._add(OK, "mavlink.params_file", f"override {line}")
        for line in ov.skipped_lines():
            self._add(WARN, "mavlink.params_file", f"override {line}")
        if m.params == "read-write":
            path = Path(m.params_file)
            try:
                _writable_dir("mavlink.params_file", path.parent)
            except ConfigError as exc:
                self._add(WARN, exc.key, f"{exc.reason}: a value set from a ground station "
                                         "will be refused (it could not be kept)")
                return
            n = len(ov.applied)
            self._add(OK, "mavlink.params_file",
                      f"{path}: {n} override{'s' if n != 1 else ''} in force" if n
                      else f"{path}: no overrides; sets from a ground station are kept here")

    # -- live view -----------------------------------------------------------------------
    def check_live(self) -> None:
        """``[live]``: foxglove-sdk importable and ``host:port`` bindable (companion.live)."""
        lc = self.cfg.live
        if not lc.port:
            self._add(SKIP, "live.port", "live view off (live.port = 0)")
            return
        import importlib.util
        import socket

        if importlib.util.find_spec("foxglove") is None:
            raise ConfigError("live.port", "the foxglove-sdk package is not installed "
                                           "(pip install 'gps-ins-companion[live]')")
        try:
            with socket.create_server((lc.host, lc.port)):
                pass
        except OSError as exc:
            raise ConfigError("live.port", f"cannot listen on {lc.host}:{lc.port}: "
                                           f"{_oserr(exc)}") from None
        exposed = "" if lc.host in ("127.0.0.1", "::1", "localhost") else \
            " (reachable from the network: no authentication)"
        self._add(WARN if exposed else OK, "live.port",
                  f"ws://{lc.host}:{lc.port} can listen{exposed}")

    # -- navigation core -----------------------------------------------------------------
    def check_core(self) -> None:
        from companion.config import check_navigation_core
        from fusion import navcore

        if self.cfg.fusion.profile != "robust":
            self._add(SKIP, "fusion.core", "the paper profile has no compiled core")
            return
        line = check_navigation_core(self.cfg)  # ConfigError: "compiled" where not built
        self._add(WARN if navcore.falls_back(self.cfg.fusion.core) else OK, "fusion.core", line)

    # -- calibration ---------------------------------------------------------------------
    def check_calibration(self) -> None:
        path = self.cfg.fusion.calibration_file
        if not path:
            self._add(SKIP, "fusion.calibration_file", "none configured: the run is uncalibrated")
            return
        from companion.daemon import load_calibration

        cal, reason = load_calibration(path)
        if cal is None:
            raise ConfigError("fusion.calibration_file", (
                f"{reason}; or set fusion.calibration_file = \"\" to run uncalibrated"
                if reason and "does not exist" in reason else f"invalid: {reason}"))
        parts = [p for p, fitted in (("accelerometer", cal.accel_poses is not None),
                                     ("magnetometer", cal.mag_rms_residual_ut is not None)) if fitted]
        self._add(OK, "fusion.calibration_file", (
            f"{path} loads (version {cal.version}, {cal.created_utc}; fitted: "
            f"{' + '.join(parts) or 'nothing'})"))

    # -- signing -------------------------------------------------------------------------
    def check_signing(self) -> None:
        m = self.cfg.mavlink
        if not m.signing_key:
            self._add(SKIP, "mavlink.signing_key", "signing off")
            return
        from mavlink_bridge.signing import load_signing_key

        try:
            load_signing_key(m.signing_key)
        except (OSError, ValueError) as exc:
            raise ConfigError("mavlink.signing_key", str(exc)) from None
        self._add(OK, "mavlink.signing_key", f"{m.signing_key}: a usable 32-byte key")
        try:
            _writable_dir("mavlink.signing_state", Path(m.signing_state).parent)
        except ConfigError as exc:
            self._add(WARN, "mavlink.signing_state", f"{exc.reason}: the signing timestamp will not persist")
