"""Issue 13: the command line fails loudly in one line and checks deeply.

Each reproduction runs ``python -m companion.cli`` as a subprocess, as an operator would.
"""

import json
import re
import socket
import subprocess
import sys

import pytest

from conftest import REPO, companion_cmd, free_tcp_port, free_udp_port

from companion import __version__


def run_cli(*args, timeout=60, **kw):
    return subprocess.run(companion_cmd(*args), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, **kw)


def one_error_line(r) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


# --- numeric arguments, range-checked --------------------------------------------------------
@pytest.mark.parametrize("args, line", [
    (["demo", "--imu-rate", "5000"], "companion: config error: --imu-rate: 5000 is outside [4, 1000] Hz"),
    (["demo", "--imu-rate", "0"], "companion: config error: --imu-rate: 0 is outside [4, 1000] Hz"),
    (["demo", "--imu-rate", "300"], "companion: config error: --imu-rate: 300.0 is not 1000 Hz / (1 + n)"),
    (["demo", "--gps-rate", "0"], "companion: config error: --gps-rate: 0 is outside [1, 10] Hz"),
    (["demo", "--gps-rate", "50"], "companion: config error: --gps-rate: 50 is outside [1, 10] Hz"),
    (["demo", "--duration", "-1"], "companion: config error: --duration: -1: a duration must be"),
    (["demo", "--duration", "nan"], "companion: config error: --duration: nan: a duration must be"),
    (["run", "--duration", "0"], "companion: config error: --duration: 0: a duration must be"),
    (["demo", "--origin", "100,0,0"], "companion: config error: --origin: latitude 100 is outside"),
    (["demo", "--origin", "0,200,0"], "companion: config error: --origin: longitude 200 is outside"),
    (["demo", "--origin", "1,2"], "companion: config error: --origin: expected LAT,LON,ALT_M"),
    (["demo", "--gps-baud", "12"], "companion: config error: --gps-baud: expected a baud rate"),
    (["demo", "--seed", "-1"], "companion: config error: --seed: -1 is outside [0, 4294967295]"),
    (["demo", "--fault", "gps_jump@10+0"], "companion: config error: --fault: fault 'gps_jump@10+0': the duration must be > 0 s"),
    (["demo", "--fault", "nope@1"], "companion: config error: --fault: fault 'nope@1': unknown kind"),
    (["demo", "--endpoint", "bogus:xyz"], "companion: config error: --endpoint: 'bogus:xyz': unknown scheme 'bogus'"),
    (["demo", "--endpoint", "udpout:127.0.0.1:14550o"], "companion: config error: --endpoint: 'udpout:127.0.0.1:14550o': port must be 1..65535"),
    (["calibrate", "imu", "--sim", "--pose-seconds", "0"], "companion: config error: --pose-seconds: 0 is outside"),
    (["calibrate", "mag", "--sim", "--latitude", "91"], "companion: config error: --latitude: 91 is outside"),
    (["demo", "--no-such-flag"], "companion: error: unrecognized arguments: --no-such-flag"),
])
def test_bad_argument_is_one_line_exit_2(args, line):
    r = run_cli(*args)
    assert r.returncode == 2, r.stderr
    assert one_error_line(r).startswith(line)


def test_negative_coordinates_as_typed():
    from companion.argtypes import join_negative_values
    from companion.cli import _VALUE_OPTIONS, _build_parser

    for argv in (["demo", "--origin", "-33.86,151.21,20"], ["demo", "--origin=-33.86,151.21,20"]):
        args = _build_parser().parse_args(join_negative_values(argv, _VALUE_OPTIONS))
        assert args.origin == [-33.86, 151.21, 20.0]
    args = _build_parser().parse_args(join_negative_values(
        ["demo", "--origin", "-33.86,-70.5,-5", "--duration", "3"], _VALUE_OPTIONS))
    assert args.origin == [-33.86, -70.5, -5.0] and args.duration == 3.0


def test_fault_without_duration_lasts_the_documented_default():
    from drivers.sim.faults import DEFAULT_FAULT_DURATION_S, parse_fault

    assert DEFAULT_FAULT_DURATION_S == 5.0
    assert parse_fault("gps_jump@10").duration_s == DEFAULT_FAULT_DURATION_S
    assert parse_fault("gps_jump@10+2").duration_s == 2.0
    r = run_cli("demo", "--help")
    assert "default 5 s" in " ".join(r.stdout.split())
    assert "without `+DUR` a fault lasts 5 s" in (REPO / "README.md").read_text()


def test_fault_without_duration_acts_in_the_demo():
    """gps_jump@1 (no +DUR) moves the simulated fix for 5 s: the daemon sees it."""
    from drivers.sim.faults import FaultScript, parse_fault
    from drivers.sim.vehicle import SimVehicle

    with SimVehicle(scenario="static") as v:
        script = FaultScript(v, [parse_fault("gps_jump@0.1")], sleep=None)
        script.start()
        try:
            import time

            time.sleep(0.5)
            assert script.applied == [("gps_jump", "apply")]  # not undone at once any more
        finally:
            script.stop()


def test_version():
    r = run_cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"companion {__version__}"


# --- output into a closed pipe; standard input ------------------------------------------------
def test_gps_decode_into_head_ends_quietly():
    lines = []
    for i in range(3000):
        body = f"GPGGA,{12 + i // 3600:02d}{(i // 60) % 60:02d}{i % 60:02d}.00,3733.99,N,12658.68,E,1,08,0.9,30.0,M,0.0,M,,"
        lines.append(f"${body}*{_xor(body):02X}\r\n")
    data = "".join(lines).encode()
    pipeline = f"{sys.executable} -m companion.cli gps-decode - | head -n 2"
    r = subprocess.run(["bash", "-o", "pipefail", "-c", pipeline], cwd=REPO, input=data,
                       capture_output=True, timeout=60)
    assert len(r.stdout.decode().splitlines()) == 2
    assert json.loads(r.stdout.decode().splitlines()[0])["lat"] == pytest.approx(37.5665, abs=1e-3)
    assert b"Traceback" not in r.stderr and b"BrokenPipe" not in r.stderr, r.stderr
    assert r.returncode in (0, 141)  # 141 = 128 + SIGPIPE, as `yes | head`


def _xor(body: str) -> int:
    c = 0
    for ch in body.encode():
        c ^= ch
    return c


def test_gps_decode_reads_standard_input():
    body = "GPGGA,120000.00,3733.99,N,12658.68,E,1,08,0.9,30.0,M,0.0,M,,"
    data = f"${body}*{_xor(body):02X}\r\n" * 3
    r = run_cli("gps-decode", "-", input=data)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) >= 1
    assert json.loads(r.stderr.strip().splitlines()[-1])["accepted"]["nmea"] == 3


# --- endpoints at run time: unreachable or busy is said, everywhere, and retried --------------
def test_unreachable_and_busy_endpoints_are_reported_and_retried(tmp_path):
    refused = free_tcp_port()
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    busy_port = busy.getsockname()[1]
    good = free_udp_port()
    try:
        r = run_cli("demo", "--duration", "3", "--log-dir", str(tmp_path),
                    "--endpoint", f"tcp:127.0.0.1:{refused}",
                    "--endpoint", f"udp:127.0.0.1:{busy_port}",
                    "--endpoint", f"udpout:127.0.0.1:{good}", timeout=90)
    finally:
        busy.close()
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert (f"WARNING companion: MAVLink endpoint tcp:127.0.0.1:{refused}: cannot connect to "
            f"127.0.0.1:{refused}: [Errno 111] Connection refused (retrying)") in r.stderr
    assert (f"MAVLink endpoint udp:127.0.0.1:{busy_port}: cannot listen on 127.0.0.1:{busy_port}: "
            "[Errno 98] Address already in use (retrying)") in r.stderr
    assert r.stderr.count(f"MAVLink endpoint tcp:127.0.0.1:{refused}:") == 1  # once, not per retry
    status = [line for line in r.stdout.splitlines() if line.startswith("t=")]
    assert status and all(f"mavlink=DOWN(tcp:127.0.0.1:{refused};udp:127.0.0.1:{busy_port})" in line
                          for line in status)
    assert re.search(rf"MAVLink endpoint tcp:127.0.0.1:{refused}: DOWN at the end: .*refused "
                     r"\((\d+) failed attempts\)", r.stdout)
    attempts = int(re.search(r"refused \((\d+) failed attempts\)", r.stdout).group(1))
    assert attempts >= 3  # retried with backoff (0.5 s doubling to 1 s) for 3 s
    (sent,) = [line for line in r.stdout.splitlines() if line.startswith("MAVLink sent: ")]
    assert "HEARTBEAT" in sent  # the good endpoint carries on

    from mcap.reader import make_reader

    (log,) = tmp_path.glob("*.mcap")
    with open(log, "rb") as f:
        msgs = [(ch.topic, json.loads(m.data)) for _, ch, m in
                make_reader(f).iter_messages(topics=["/log", "/nav/health"])]
    texts = [d["text"] for t, d in msgs if t == "/log"]
    assert any(f"MAVLink endpoint tcp:127.0.0.1:{refused}: cannot connect" in t for t in texts)
    health = [d["sources"] for t, d in msgs if t == "/nav/health"]
    assert health and all(h["mavlink_ok"] is False for h in health)
    assert set(health[-1]["mavlink_down"]) == {f"tcp:127.0.0.1:{refused}", f"udp:127.0.0.1:{busy_port}"}


def test_nothing_reachable_says_so_in_the_summary():
    r = run_cli("demo", "--duration", "1.5", "--no-log", "--endpoint", "/dev/no-such-autopilot,57600")
    assert r.returncode == 0, r.stderr
    assert "MAVLink sent: nothing (no endpoint reached)" in r.stdout
    assert "cannot open /dev/no-such-autopilot: [Errno 2] No such file or directory" in r.stderr


def test_bad_endpoint_in_config_is_a_config_error(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('version = 1\n[imu]\nbackend = "sim"\n[gps]\nbackend = "sim"\n'
                   '[mavlink]\nendpoints = ["udpout:127.0.0.1:14550", "bogus:xyz"]\n')
    r = run_cli("run", "--config", str(cfg))
    assert r.returncode == 2
    assert one_error_line(r).startswith("companion: config error: mavlink.endpoints[1]: 'bogus:xyz': unknown scheme")


def test_unwritable_log_dir_is_said_in_the_summary():
    r = run_cli("demo", "--duration", "1.5", "--log-dir", "/proc/no-such-dir")
    assert r.returncode == 0, r.stderr
    assert "ERROR companion: cannot create log directory /proc/no-such-dir" in r.stderr
    assert r.stdout.strip().splitlines()[-1] == (
        "log: none written in /proc/no-such-dir (logging stopped: see the errors above)")
