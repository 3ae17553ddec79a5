"""Configuration: a bad config exits with one line naming the key, never a traceback."""

import socket
import subprocess

import pytest

from companion.config import Config, ConfigError, config_from_dict, load_config
from conftest import REPO, companion_cmd


def _run_with(tmp_path, text, *extra):
    cfg = tmp_path / "config.toml"
    cfg.write_text(text)
    return subprocess.run(companion_cmd("run", "--config", str(cfg), *extra), cwd=REPO,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    "text, key",
    [
        ("version = 1\n[imu]\nbus = '/dev/i2c-99'\n[gps]\nport = '/dev/ttyNOPE'\n", "imu.bus"),
        # a simulated IMU beside a real receiver is allowed: the receiver's port is checked
        ("version = 1\n[imu]\nbackend='sim'\n[gps]\nbackend='serial'\nport = '/dev/ttyNOPE'\n", "gps.port"),
        ("version = 1\n[imu]\nbackend='tape'\n", "imu.backend"),
        ("version = 1\n[gps]\nbackend='gpsd'\ngpsd_port = 70000\n", "gps.gpsd_port"),
        ("version = 1\n[gps]\nbackend='gpsd'\ngpsd_host = ' '\n", "gps.gpsd_host"),
        ("version = 1\n[gps]\nbackend='dronecan'\ncan_interface = 'canbus9'\n", "gps.can_interface"),
        ("version = 1\n[gps]\nbackend='dronecan'\ncan_bitrate = 5\n", "gps.can_bitrate"),
        ("version = 1\n[imu]\nbackend='none'\n[gps]\nbackend='dronecan'\ncan_interface = 'slcan'\n"
         "can_channel = '/dev/ttyACM99'\n", "gps.can_channel"),
        ("version = 1\n[imu]\nbackend='none'\n[gps]\nbackend='dronecan'\ncan_channel = 'can77'\n",
         "gps.can_channel"),
        ("version = 1\n[imu]\nbackend='iio'\niio_device = '/sys/nope/iio:device7'\n[gps]\nbackend='sim'\n",
         "imu.iio_device"),
        ("version = 1\n[imu]\nsample_rte_hz = 100\n", "imu.sample_rte_hz"),
        ("version = 1\n[imu]\nsample_rate_hz = 'fast'\n", "imu.sample_rate_hz"),
        ("version = 1\n[gps]\nbaudrate = 9600.5\n", "gps.baudrate"),
        ("version = 1\n[imu]\naccel_range_g = 3\n", "imu.accel_range_g"),
        ("version = 1\n[mavlink]\nendpoints = []\n", "mavlink.endpoints"),
        ("version = 7\n", "version"),
        ("[imu]\n", "version"),
        ("version = 1\n[imu\n", "not valid TOML"),
        ("version = 1\nimu = 3\n", "imu"),
        # 1 kHz in groups of 100: one FIFO read per group would not fit half the FIFO
        ("version = 1\n[imu]\nsample_rate_hz = 1000\n[fusion]\nupdate_rate_hz = 10\n",
         "fusion.update_rate_hz"),
    ],
)
def test_bad_config_exits_with_one_line_naming_the_key(tmp_path, text, key):
    r = _run_with(tmp_path, text, "--check")
    assert r.returncode == 2, r
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert key in lines[0]


def test_missing_config_file(tmp_path):
    r = subprocess.run(companion_cmd("run", "--config", str(tmp_path / "nope.toml")), cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr


def test_example_config_parses_and_defaults_are_the_paper_set_up():
    cfg = load_config(REPO / "systemd" / "config.example.toml")
    assert cfg.imu.accel_range_g == 2 and cfg.imu.gyro_range_dps == 250  # the paper's ranges
    assert cfg.imu.sample_rate_hz == 100.0
    assert cfg.mavlink.component_id == 191


def test_example_config_lists_every_key():
    import dataclasses
    import tomllib

    raw = tomllib.loads((REPO / "systemd" / "config.example.toml").read_text())
    for section in dataclasses.fields(Config):
        if section.name == "version":
            continue
        keys = {f.name for f in dataclasses.fields(section.type if isinstance(section.type, type)
                                                   else type(getattr(Config(), section.name)))}
        assert section.name in raw, f"[{section.name}] missing from the example"
        assert keys - set(raw[section.name]) == set(), (section.name, keys - set(raw[section.name]))


def test_mixed_and_imu_less_configs_check(tmp_path):
    """A simulated part beside a real one, and no IMU, are valid configs; --check probes the
    real part (issue 13: gpsd reachable, the CAN interface opens)."""
    base = f"[fusion]\ncalibration_file = ''\n[log]\ndir = '{tmp_path}'\n"
    for text in ("version = 1\n[imu]\nbackend='none'\n[gps]\nbackend='sim'\n",
                 "version = 1\n[imu]\nbackend='sim'\n[gps]\nbackend='dronecan'\n"
                 "can_interface='udp_multicast'\ncan_channel='239.74.163.2'\n"):
        r = _run_with(tmp_path, text + base, "--check")
        assert r.returncode == 0, (text, r.stderr)
    # nothing listens on this port: gpsd is not reachable, and the line names the key
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _run_with(tmp_path, "version = 1\n[imu]\nbackend='sim'\n[gps]\nbackend='gpsd'\n"
                            f"gpsd_port = {port}\n" + base, "--check")
    assert r.returncode == 2 and "gps.gpsd_host" in r.stderr and "gpsd" in r.stderr, r.stderr


def test_types_are_checked_not_coerced():
    with pytest.raises(ConfigError) as ei:
        config_from_dict({"version": 1, "log": {"enabled": "yes"}})
    assert ei.value.key == "log.enabled"
    assert config_from_dict({"version": 1, "imu": {"sample_rate_hz": 200}}).imu.sample_rate_hz == 200.0
    assert isinstance(config_from_dict({"version": 1}), Config)


def test_sim_config_check_passes(tmp_path):
    # --check loads the calibration file and probes the log directory (issue 13): a sim
    # config passes with no calibration file configured and a log directory it can write
    r = _run_with(tmp_path, "version = 1\n[imu]\nbackend='sim'\n[gps]\nbackend='sim'\n"
                            f"[fusion]\ncalibration_file = ''\n[log]\ndir = '{tmp_path}'\n", "--check")
    assert r.returncode == 0, r.stderr
