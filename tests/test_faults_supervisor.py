"""Supervised sources on the real daemon process (marker ``faults``): the simulated bus
raises an exception no driver expects (``--fault imu_crash@START+DUR``). The IMU thread
dies as from a bug; the supervisor restarts it (STATUSTEXT "IMU source restarted after an
error", attitude resumes) and, while the crashes go on, gives up after
``SOURCE_MAX_RESTARTS``: STATUSTEXT "IMU source failed", the STATUS line says so, and
WATCHDOG=1 stops, so that systemd (WatchdogSec) restarts the service."""

import os
import signal
import socket
import subprocess
import time

import pytest

from conftest import REPO, companion_cmd, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from companion.supervisor import (  # noqa: E402
    SOURCE_MAX_RESTARTS,
    SOURCE_RESTART_BACKOFF_INITIAL_S,
    SOURCE_RESTART_BACKOFF_MAX_S,
)

pytestmark = pytest.mark.faults

WATCHDOG_USEC = 2_000_000
CRASH_START_S = 4.0


def _give_up_after_s():
    """Crash, wait the backoff, crash...: the restarts' waits before the last crash."""
    waits, d = [], SOURCE_RESTART_BACKOFF_INITIAL_S
    for _ in range(SOURCE_MAX_RESTARTS):
        waits.append(d)
        d = min(2 * d, SOURCE_RESTART_BACKOFF_MAX_S)
    return sum(waits)


def test_a_crashing_imu_thread_is_restarted_then_given_up(tmp_path):
    path = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(path))
    ns.setblocking(False)
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC=str(WATCHDOG_USEC))
    run_s = CRASH_START_S + _give_up_after_s() + 6.0
    # first one short crash (restarted), then crashes that do not stop (given up)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                      "--log-dir", str(tmp_path / "logs"),
                      "--fault", f"imu_crash@{CRASH_START_S:g}+0.05",
                      "--fault", f"imu_crash@{CRASH_START_S + 3:g}+600"),
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    notes, texts, att = [], [], []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < run_s + 3:
            m = listener.recv_match(blocking=True, timeout=0.05)
            now = time.monotonic() - t0
            if m is not None and m.get_type() == "STATUSTEXT":
                texts.append((now, m.text))
            elif m is not None and m.get_type() == "ATTITUDE":
                att.append(m.time_boot_ms / 1000.0)  # the daemon's clock, as the faults
            while True:
                try:
                    data = ns.recv(4096).decode()
                except BlockingIOError:
                    break
                notes.append((now, dict(l.split("=", 1) for l in data.splitlines() if "=" in l)))
            assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
        ns.close()
    assert proc.returncode == 0, err[-3000:]
    restarted = [t for t, s in texts if s.startswith("IMU source restarted")]
    failed = [t for t, s in texts if s.startswith("IMU source failed")]
    assert restarted and failed, texts
    # after the first (short) crash the IMU came back: attitude went out again, well after
    # the crash (past the restart and health.imu_stale_s) and before the second one. On the daemon's
    # clock (time_boot_ms): this process's clock also holds the daemon's start-up, which
    # took 1.7 s on a loaded machine and emptied a window drawn on it.
    after = CRASH_START_S + SOURCE_RESTART_BACKOFF_INITIAL_S + 1.0
    assert any(after < t < CRASH_START_S + 3 for t in att), (after, [t for t in att if t > CRASH_START_S][:5])
    wd = [t for t, d in notes if d.get("WATCHDOG") == "1"]
    assert wd and max(wd) < failed[0] + WATCHDOG_USEC / 1e6, (wd[-3:], failed)  # pings stopped
    assert not [t for t in wd if t > failed[0] + 2.0]
    status = [d["STATUS"] for t, d in notes if "STATUS" in d and t > failed[0] + 1.5]
    assert status and "imu=FAILED" in status[-1], status[-1:]
    assert "imu source gave up" in err
