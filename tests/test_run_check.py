"""Issue 13: ``companion run --config F --check`` opens and probes everything the run will
use and prints a checklist; each failure exits 2 with one line naming the key.

Configs are built in tmp_path and the command runs as a subprocess. The GPS port of the
non-simulated configs is a real pseudo-terminal this test writes into (NMEA, UBX, noise or
nothing); with the "sim" backends the simulated bus and receiver are probed the same way.
"""

import json
import os
import pty
import socket
import subprocess
import threading
import tty

import pytest

from conftest import REPO, companion_cmd, free_tcp_port, free_udp_port


def check(cfg_path, timeout=90):
    return subprocess.run(companion_cmd("run", "--config", str(cfg_path), "--check"), cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def write_config(tmp_path, body: str, name="config.toml"):
    p = tmp_path / name
    p.write_text("version = 1\n" + body)
    return p


def sim_config(tmp_path, extra_imu="", fusion='calibration_file = ""', mavlink=None, log=None):
    port = free_udp_port()
    mavlink = mavlink if mavlink is not None else f'endpoints = ["udpout:127.0.0.1:{port}"]'
    log = log if log is not None else f'dir = "{tmp_path / "logs"}"'
    return write_config(tmp_path, f"""
[imu]
backend = "sim"
{extra_imu}
[gps]
backend = "sim"
[fusion]
{fusion}
[mavlink]
{mavlink}
[log]
{log}
""")


def stderr_line(r) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def item(r, key) -> str:
    """The checklist line of ``key`` ("  STATUS  key: text")."""
    found = [line for line in r.stdout.splitlines() if line.split()[1:2] == [key + ":"]]
    assert len(found) == 1, r.stdout
    return found[0].strip()


def write_calibration(path):
    from fusion.calibration_fit import CalibrationSet

    path.write_text(json.dumps(CalibrationSet(created_utc="2026-12-01T10:00:00Z",
                                              accel_poses=12).to_dict()))


# --- the simulated vehicle -------------------------------------------------------------------
def test_sim_everything_ok(tmp_path):
    cal = tmp_path / "calibration.json"
    write_calibration(cal)
    cfg = sim_config(tmp_path, fusion=f'calibration_file = "{cal}"')
    r = check(cfg)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stderr == ""
    assert item(r, "config") == f"ok    config: {cfg} (version 1)"
    assert item(r, "imu.bus") == "ok    imu.bus: simulated I2C bus: MPU-9150 WHO_AM_I 0x68 at 0x68; 100 Hz"
    assert item(r, "gps.port").startswith("ok    gps.port: simulated receiver at 9600 baud: NMEA (")
    assert item(r, "mavlink.endpoints[0]").startswith("ok    mavlink.endpoints[0]: udpout:127.0.0.1:")
    assert "set ArduPilot's GPS1_DELAY_MS = 3 and reboot" in item(r, "mavlink.endpoints[0]")
    assert item(r, "log.dir") .startswith(f"ok    log.dir: {tmp_path / 'logs'} does not exist yet; {tmp_path} is writable")
    assert "GiB free" in item(r, "log.dir")
    assert not (tmp_path / "logs").exists()  # the check creates nothing
    assert item(r, "fusion.calibration_file") == (
        f"ok    fusion.calibration_file: {cal} loads (version 1, 2026-12-01T10:00:00Z; fitted: accelerometer)")
    assert item(r, "mavlink.signing_key") == "--    mavlink.signing_key: signing off"
    assert r.stdout.strip().splitlines()[-1] == "check: OK"


def test_sim_detected_baud(tmp_path):
    cfg = write_config(tmp_path, f"""
[imu]
backend = "sim"
[gps]
backend = "sim"
baudrate = 0
[fusion]
calibration_file = ""
[mavlink]
endpoints = ["udpout:127.0.0.1:{free_udp_port()}"]
[log]
enabled = false
""")
    r = check(cfg)
    assert r.returncode == 0, r.stdout + r.stderr
    assert item(r, "gps.port").startswith("ok    gps.port: simulated receiver at 9600 baud (detected): NMEA")
    assert item(r, "log.dir") == "--    log.dir: logging off (log.enabled = false)"


def test_sample_rate_the_divider_cannot_make(tmp_path):
    r = check(sim_config(tmp_path, extra_imu="sample_rate_hz = 300.0"))
    assert r.returncode == 2
    assert stderr_line(r) == ("companion: config error: imu.sample_rate_hz: 300.0 is not 1000 Hz / (1 + n), "
                              "n in 0..255 (DLPF_CFG 3); nearest: 250 or 333.333 Hz")
    assert r.stdout == ""


def test_wrong_imu_address_on_the_sim_bus(tmp_path):
    r = check(sim_config(tmp_path, extra_imu="address = 0x69"))
    assert r.returncode == 2
    assert stderr_line(r) == ("companion: config error: imu.address: no device answers at 0x69 on simulated "
                              "I2C bus: [Errno 6] No such device or address (wiring, power, AD0 level?)")
    assert item(r, "imu.address").startswith("FAIL  imu.address: no device answers at 0x69")
    assert item(r, "gps.port").startswith("ok    gps.port:")  # the other checks still run


def test_unwritable_log_directory(tmp_path):
    (tmp_path / "afile").write_text("")
    r = check(sim_config(tmp_path, log=f'dir = "{tmp_path / "afile" / "logs"}"'))
    assert r.returncode == 2
    assert stderr_line(r) == (f"companion: config error: log.dir: {tmp_path / 'afile' / 'logs'}: "
                              f"{tmp_path / 'afile'} is not a directory")
    assert item(r, "log.dir").startswith("FAIL  log.dir:")
    r = check(sim_config(tmp_path, log='dir = "/proc/no-such/logs"'))
    assert r.returncode == 2
    assert stderr_line(r).startswith("companion: config error: log.dir: /proc/no-such/logs cannot be created in /proc")


def test_missing_calibration_file(tmp_path):
    missing = tmp_path / "none.json"
    r = check(sim_config(tmp_path, fusion=f'calibration_file = "{missing}"'))
    assert r.returncode == 2
    assert stderr_line(r) == (f"companion: config error: fusion.calibration_file: {missing} does not exist "
                              "(run `companion calibrate imu` and `mag`); or set fusion.calibration_file = \"\" "
                              "to run uncalibrated")


def test_invalid_calibration_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 1, "created_utc": "x", "accel_T": 3}')
    r = check(sim_config(tmp_path, fusion=f'calibration_file = "{bad}"'))
    assert r.returncode == 2
    assert stderr_line(r).startswith(f"companion: config error: fusion.calibration_file: invalid: {bad}: ")
    bad.write_text("{not json")
    r = check(sim_config(tmp_path, fusion=f'calibration_file = "{bad}"'))
    assert r.returncode == 2
    assert stderr_line(r).startswith(f"companion: config error: fusion.calibration_file: invalid: {bad}: ")


def test_bad_endpoint_is_a_config_error(tmp_path):
    r = check(sim_config(tmp_path, mavlink='endpoints = ["bogus:xyz"]'))
    assert r.returncode == 2
    assert stderr_line(r).startswith("companion: config error: mavlink.endpoints[0]: 'bogus:xyz': unknown scheme")


def test_endpoints_bind_resolve_open(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    bport = busy.getsockname()[1]
    refused = free_tcp_port()
    try:
        r = check(sim_config(tmp_path, mavlink=f'endpoints = ["udp:127.0.0.1:{bport}"]'))
        assert r.returncode == 2
        assert stderr_line(r) == (f"companion: config error: mavlink.endpoints[0]: udp:127.0.0.1:{bport}: "
                                  f"cannot listen on 127.0.0.1:{bport}: [Errno 98] Address already in use")
    finally:
        busy.close()
    r = check(sim_config(tmp_path, mavlink='endpoints = ["udpout:no-such-host.invalid:14550"]'))
    assert r.returncode == 2
    assert stderr_line(r).startswith("companion: config error: mavlink.endpoints[0]: udpout:no-such-host.invalid:14550: "
                                     "cannot resolve host 'no-such-host.invalid'")
    r = check(sim_config(tmp_path, mavlink='endpoints = [{type = "serial", device = "/dev/no-such-tty", baud = 921600}]'))
    assert r.returncode == 2
    assert stderr_line(r) == ("companion: config error: mavlink.endpoints[0]: /dev/no-such-tty,921600: "
                              "cannot open /dev/no-such-tty: [Errno 2] No such file or directory")
    # a TCP server that is not up now is a warning: the run retries it
    r = check(sim_config(tmp_path, mavlink=f'endpoints = ["tcp:127.0.0.1:{refused}", "udpin:127.0.0.1:{free_udp_port()}"]'))
    assert r.returncode == 0, r.stdout + r.stderr
    assert item(r, "mavlink.endpoints[0]") == (
        f"warn  mavlink.endpoints[0]: tcp:127.0.0.1:{refused}: cannot connect to 127.0.0.1:{refused}: "
        "[Errno 111] Connection refused (nobody listening now: the run retries)")
    assert item(r, "mavlink.endpoints[1]").startswith("ok    mavlink.endpoints[1]: udpin:127.0.0.1:")
    assert r.stdout.strip().splitlines()[-1] == "check: OK (1 warning(s))"


def test_signing_key_checked(tmp_path):
    key = tmp_path / "k"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o644)
    r = check(sim_config(tmp_path, mavlink=f'signing_key = "{key}"\nsigning_state = "{tmp_path / "s.json"}"'))
    assert r.returncode == 2 and stderr_line(r).startswith("companion: config error: mavlink.signing_key: ")
    key.chmod(0o600)
    r = check(sim_config(tmp_path, mavlink=f'signing_key = "{key}"\nsigning_state = "{tmp_path / "s.json"}"'))
    assert r.returncode == 0, r.stdout + r.stderr
    assert item(r, "mavlink.signing_key") == f"ok    mavlink.signing_key: {key}: a usable 32-byte key"


# --- real device paths: the I2C adapter, a serial port (a pty) -------------------------------
class PtyReceiver:
    """A pseudo-terminal whose far end writes ``chunk`` every 0.1 s (None: silent)."""

    def __init__(self, chunk: bytes | None):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.chunk = chunk
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.1):
            if self.chunk:
                try:
                    os.write(self.master, self.chunk)
                except OSError:
                    return
            else:
                try:  # drain whatever the checker writes, keep the pty open
                    os.set_blocking(self.master, False)
                    os.read(self.master, 4096)
                except OSError:
                    pass

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(timeout=2)
        os.close(self.master)
        os.close(self.slave)


def _nmea(body: str) -> bytes:
    c = 0
    for ch in body.encode():
        c ^= ch
    return f"${body}*{c:02X}\r\n".encode()


NMEA = (_nmea("GPGGA,120000.00,3733.99,N,12658.68,E,1,08,0.9,30.0,M,0.0,M,,")
        + _nmea("GPRMC,120000.00,A,3733.99,N,12658.68,E,0.0,0.0,011226,,,A"))


def device_config(tmp_path, gps_port, bus="/dev/null", protocol="nmea"):
    return write_config(tmp_path, f"""
[imu]
bus = "{bus}"
[gps]
port = "{gps_port}"
baudrate = 9600
protocol = "{protocol}"
[fusion]
calibration_file = ""
[mavlink]
endpoints = ["udpout:127.0.0.1:{free_udp_port()}"]
[log]
dir = "{tmp_path}"
""")


def test_i2c_bus_that_is_not_an_adapter_and_a_working_serial_gps(tmp_path):
    with PtyReceiver(NMEA) as rx:
        r = check(device_config(tmp_path, rx.path))
    assert r.returncode == 2
    assert stderr_line(r) == ("companion: config error: imu.bus: /dev/null is not an I2C adapter "
                              "(the I2C_FUNCS ioctl fails: [Errno 25] Inappropriate ioctl for device)")
    assert item(r, "imu.bus").startswith("FAIL  imu.bus: /dev/null is not an I2C adapter")
    gps = item(r, "gps.port")
    assert gps.startswith(f"ok    gps.port: {rx.path} at 9600 baud: NMEA (") and "NMEA sentences in 2 s" in gps
    assert item(r, "log.dir").startswith(f"ok    log.dir: {tmp_path} writable")


def test_run_without_check_names_the_i2c_key(tmp_path):
    with PtyReceiver(NMEA) as rx:
        r = subprocess.run(companion_cmd("run", "--config", str(device_config(tmp_path, rx.path)),
                                         "--duration", "1"),
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert stderr_line(r).startswith("companion: config error: imu.bus: /dev/null is not an I2C adapter")


def test_missing_devices(tmp_path):
    r = check(device_config(tmp_path, "/dev/no-such-gps", bus="/dev/i2c-97"))
    assert r.returncode == 2
    # the first failure is the one line on stderr; the checklist shows every one
    assert stderr_line(r) == ("companion: config error: imu.bus: I2C device /dev/i2c-97 does not exist "
                              "(is i2c-dev loaded and the bus enabled?)")
    assert item(r, "gps.port") == "FAIL  gps.port: serial device /dev/no-such-gps does not exist"
    assert r.stdout.strip().splitlines()[-1] == "check: 2 failed, 0 warning(s)"


def test_silent_serial_gps(tmp_path):
    with PtyReceiver(None) as rx:
        r = check(device_config(tmp_path, rx.path))
    assert item(r, "gps.port") == (f"FAIL  gps.port: no bytes from {rx.path} in 2 s at 9600 baud "
                                   "(receiver powered? its TX wired to this port's RX?)")
    assert r.returncode == 2  # stderr names imu.bus (/dev/null), the first failure


def test_ubx_only_receiver_with_protocol_nmea(tmp_path):
    from drivers.gps_ubx import cfg_rate_m8

    with PtyReceiver(cfg_rate_m8(5.0)) as rx:  # any checksum-valid UBX frame
        r = check(device_config(tmp_path, rx.path))
    assert item(r, "gps.protocol").startswith(
        f"FAIL  gps.protocol: \"nmea\", but {rx.path} sends UBX only (")
    assert r.returncode == 2
    with PtyReceiver(cfg_rate_m8(5.0) + NMEA) as rx:
        r = check(device_config(tmp_path, rx.path, protocol="auto"))
    assert item(r, "gps.port").startswith(f"ok    gps.port: {rx.path} at 9600 baud: NMEA+UBX (")


@pytest.mark.slow
def test_noise_at_every_rate(tmp_path):
    with PtyReceiver(bytes(range(0x80, 0xC0)) * 4) as rx:
        r = check(device_config(tmp_path, rx.path), timeout=120)
    assert item(r, "gps.baudrate").startswith(f"FAIL  gps.baudrate: 9600: ")
    assert item(r, "gps.baudrate").endswith("but no valid NMEA/UBX; nor at any other rate")


def test_wrong_fixed_baud_says_which_rate_the_receiver_uses():
    """The simulated receiver's UART at 38400, the config at 9600: framing noise; the
    check finds the rate that works (in-process, on the simulated vehicle)."""
    import dataclasses

    from companion.config import Config, GpsConfig, ImuConfig
    from companion.preflight import Preflight
    from drivers.sim.vehicle import SimVehicle

    cfg = dataclasses.replace(Config(), imu=ImuConfig(backend="sim"),
                              gps=GpsConfig(backend="sim", baudrate=9600))
    sim = SimVehicle(scenario="static", gps_baud=38400)
    try:
        pf = Preflight(cfg, "test", sim)
        pf.run()
    finally:
        sim.stop()
    (gps,) = [i for i in pf.items if i.key.startswith("gps.")]
    assert gps.status == "FAIL" and gps.key == "gps.baudrate"
    assert gps.text.endswith("but no valid NMEA/UBX; the receiver sends at 38400 baud "
                             "(set gps.baudrate = 38400, or 0 to detect)"), gps.text


class _Bus:
    """An smbus2-shaped bus whose reads fail with ``err`` (or return ``who``)."""

    def __init__(self, err=None, who=0x68):
        self.err, self.who = err, who

    def read_byte_data(self, addr, reg):
        if self.err is not None:
            raise OSError(self.err, os.strerror(self.err))
        return self.who

    def close(self):
        pass


@pytest.mark.parametrize("bus, says", [
    (_Bus(who=0x71), "WHO_AM_I at 0x68 on simulated I2C bus is 0x71 (MPU-9250), expected 0x68 (MPU-9150)"),
    (_Bus(err=16), "0x68 on simulated I2C bus is claimed by a kernel driver"),
    (_Bus(err=121), "no device answers at 0x68 on simulated I2C bus: [Errno 121] Remote I/O error"),
])
def test_who_am_i_answers(bus, says):
    import dataclasses
    import types

    from companion.config import Config, ConfigError, ImuConfig
    from companion.preflight import Preflight

    cfg = dataclasses.replace(Config(), imu=ImuConfig(backend="sim"))
    pf = Preflight(cfg, "test", types.SimpleNamespace(i2c_bus=bus))
    with pytest.raises(ConfigError) as info:
        pf.check_imu()  # the IMU item alone
    assert info.value.key == "imu.address" and info.value.reason.startswith(says), info.value.reason
