"""Issue 16 item 6: ``companion run`` and ``companion demo`` load nothing that only review,
calibration, replay, the log tools or the benchmarks use, nor an unconfigured backend.

Each case runs the command in a fresh interpreter (``companion.cli.main`` in a child
process, which then writes its ``sys.modules`` and peak RSS to a file) and checks the
module names against the forbidden list. ``run`` uses real-device backends: the GPS on a
serial port (a pseudo-terminal written here), no IMU (GPS pass-through), the MCAP log on,
MAVLink to a local UDP port: so the simulator must not be loaded either.
"""

from __future__ import annotations

import functools
import json
import os
import pty
import subprocess
import sys
import threading
import tty

import pytest

from conftest import REPO, free_udp_port

# used only by review, calibration, replay, the benchmarks, or backends not configured
ALWAYS_FORBIDDEN = (
    "matplotlib", "scipy", "filterpy", "pygeomag", "dronecan", "can", "foxglove",
    "benchmarks", "companion.review", "companion.calibrate", "companion.replay",
    "companion.gps_decode", "fusion.declination", "drivers.gpsd_client",
    "drivers.dronecan_gnss", "drivers.iio", "companion.live",
)
# ... and, with no "sim" backend configured, the simulated vehicle and its geodesy; with
# an NMEA receiver at a fixed rate (gps.protocol "nmea", gps.baudrate not 0), the UBX
# decoder (needed by protocol "auto" and by baud detection)
RUN_FORBIDDEN = ALWAYS_FORBIDDEN + ("drivers.sim", "pymap3d", "dateutil", "pyubx2", "pyrtcm",
                                    "drivers.gps_stream")

CHILD = r"""
import json, sys
out, argv = sys.argv[1], sys.argv[2:]
from companion.cli import main
rc = main(argv)
hwm = next((int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")), None)
with open(out, "w") as f:
    json.dump({"rc": rc, "modules": sorted(sys.modules), "vm_hwm_kib": hwm}, f)
"""


def _nmea(body: str) -> bytes:
    return f"${body}*{functools.reduce(lambda a, c: a ^ ord(c), body, 0):02X}\r\n".encode()


class _PtyGps:
    """A pseudo-terminal whose far end writes a GGA + RMC pair every 0.2 s."""

    CHUNK = (_nmea("GPGGA,120000.00,3733.990,N,12658.680,E,1,08,0.9,30.0,M,18.0,M,,")
             + _nmea("GPRMC,120000.00,A,3733.990,N,12658.680,E,0.0,0.0,010326,,,A"))

    def __init__(self):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        os.set_blocking(self.master, False)
        while not self._stop.wait(0.2):
            try:
                os.write(self.master, self.CHUNK)
                os.read(self.master, 4096)  # whatever the driver writes
            except BlockingIOError:
                pass
            except OSError:
                return

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(2.0)
        os.close(self.master)
        os.close(self.slave)


def _run_child(tmp_path, *argv: str) -> dict:
    out = tmp_path / "modules.json"
    r = subprocess.run([sys.executable, "-c", CHILD, str(out), *argv], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and out.exists(), (r.stdout[-2000:], r.stderr[-2000:])
    res = json.loads(out.read_text())
    assert res["rc"] == 0, r.stderr[-2000:]
    return res


def _loaded(modules: list[str], names) -> list[str]:
    """The ``modules`` that are one of ``names`` or inside one of those packages."""
    return [m for m in modules if any(m == n or m.startswith(n + ".") for n in names)]


def test_run_with_real_backends_loads_no_tool_or_simulator_module(tmp_path):
    with _PtyGps() as gps:
        cfg = tmp_path / "config.toml"
        cfg.write_text(f"""version = 1
[imu]
backend = "none"
[gps]
backend = "serial"
port = "{gps.path}"
baudrate = 9600
[fusion]
calibration_file = ""
[mavlink]
endpoints = ["udpout:127.0.0.1:{free_udp_port()}"]
[log]
dir = "{tmp_path / 'logs'}"
""")
        res = _run_child(tmp_path, "run", "--config", str(cfg), "--duration", "1.5")
    mods = res["modules"]
    # the run did run: the daemon, its GPS driver, the bridge and the recorder are loaded
    for needed in ("companion.daemon", "drivers.gps_serial", "mavlink_bridge.link",
                   "companion.recorder", "mcap", "numpy"):
        assert needed in mods, needed
    assert _loaded(mods, RUN_FORBIDDEN) == []
    with open(os.environ.get("LEAN_MODULES_OUT", os.devnull), "w") as f:  # for the report
        json.dump(res, f)
    print(f"companion run: {len(mods)} modules, peak RSS {res['vm_hwm_kib'] / 1024:.1f} MiB")


def test_demo_loads_no_tool_module(tmp_path):
    res = _run_child(tmp_path, "demo", "--duration", "1", "--log-dir", str(tmp_path / "logs"),
                     "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}")
    mods = res["modules"]
    for needed in ("companion.daemon", "drivers.sim.vehicle", "companion.recorder"):
        assert needed in mods, needed
    assert _loaded(mods, ALWAYS_FORBIDDEN) == []
    print(f"companion demo: {len(mods)} modules, peak RSS {res['vm_hwm_kib'] / 1024:.1f} MiB")


def test_the_lazy_parser_is_the_whole_parser():
    """``_build_parser(command)`` builds only that command; the whole parser (no command)
    has exactly the commands ``_command_word`` knows, in order, each registered by the
    module ``_TOOL_COMMANDS`` names."""
    import argparse

    from companion import cli

    def commands(parser) -> list[str]:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return list(sub.choices)

    assert commands(cli._build_parser()) == list(cli._ALL_COMMANDS)
    for name in cli._ALL_COMMANDS:
        assert commands(cli._build_parser(name)) == [name]


@pytest.mark.parametrize("argv, word", [
    (["demo", "--duration", "5"], "demo"),
    (["-v", "run", "--check"], "run"),
    (["review", "x.mcap"], "review"),
    (["log", "salvage", "x"], "log"),
    ([], None),
    (["--help"], None),
    (["-h", "demo"], None),
    (["--version"], None),
    (["bogus"], None),  # the whole parser: its error names the choices
])
def test_command_word(argv, word):
    from companion.cli import _command_word

    assert _command_word(argv) == word
