"""Service life cycle under a fake systemd: READY, WATCHDOG cadence, STATUS, STOPPING, and
SIGTERM leaving a valid, indexed MCAP. The notify socket is a real AF_UNIX datagram socket."""

import os
import signal
import socket
import subprocess
import time

import pytest

from conftest import REPO, companion_cmd, free_udp_port

WATCHDOG_USEC = 2_000_000  # the daemon pings at half of this: every ~1 s


@pytest.fixture()
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(0.2)
    yield s, str(path)
    s.close()


def test_ready_watchdog_status_and_clean_stop(notify_socket, tmp_path):
    sock, path = notify_socket
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC=str(WATCHDOG_USEC))
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}",
                      "--log-dir", str(tmp_path / "logs")),
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    got = []  # (time, {key: value})
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 12.0:
            try:
                data = sock.recv(4096).decode()
            except socket.timeout:
                continue
            got.append((time.monotonic() - t0, dict(l.split("=", 1) for l in data.splitlines() if "=" in l)))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        while True:  # what it said while stopping
            try:
                data = sock.recv(4096).decode()
            except (socket.timeout, BlockingIOError):
                break
            got.append((time.monotonic() - t0, dict(l.split("=", 1) for l in data.splitlines() if "=" in l)))
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    ready = [t for t, d in got if d.get("READY") == "1"]
    assert len(ready) == 1
    wd = [t for t, d in got if d.get("WATCHDOG") == "1"]
    gaps = [b - a for a, b in zip(wd, wd[1:])]
    # pinged every ~1 s; systemd kills at WATCHDOG_USEC (a loaded CI core can delay one ping)
    assert len(wd) >= 8 and max(gaps) < WATCHDOG_USEC / 1e6, gaps
    assert sorted(gaps)[len(gaps) // 2] < WATCHDOG_USEC / 1e6 * 0.6, gaps  # at half the limit
    status = [d["STATUS"] for _, d in got if "STATUS" in d]
    assert any("nav=navigating" in s and "imu=ok" in s for s in status)
    assert got[-1][1].get("STOPPING") == "1" or any(d.get("STOPPING") == "1" for _, d in got)

    from mcap.reader import make_reader

    (log,) = list((tmp_path / "logs").glob("*.mcap"))
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 1000
    assert summary.chunk_indexes  # indexed
    with open(log, "rb") as f:
        texts = [m.data.decode() for _, _, m in make_reader(f).iter_messages(topics=["/log"])]
    assert any('"summary: ' in t for t in texts)  # the summary is written into the log on SIGTERM


def test_watchdog_pid_of_another_process_disables_the_pings():
    from companion.sdnotify import Notifier

    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "100", "WATCHDOG_PID": "1"}).watchdog_usec == 0
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "100"}).watchdog_usec == 100
    assert not Notifier({}).enabled and Notifier({}).ready() is False


def test_sighup_starts_a_new_log_file_and_both_are_whole(tmp_path):
    from mcap.reader import make_reader

    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}",
                      "--log-dir", str(logs)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        time.sleep(6.0)
        proc.send_signal(signal.SIGHUP)
        time.sleep(4.0)
        assert proc.poll() is None  # SIGHUP does not stop the daemon
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    files = sorted(logs.glob("*.mcap"))
    assert len(files) == 2 and not list(logs.glob("*.tmp")), files
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            topics = {c.topic for _, c, _ in reader.iter_messages(topics=["/imu/raw", "/gps/fix"])}
            assert topics == {"/imu/raw", "/gps/fix"}
            assert "companion.config" in {m.name for m in reader.iter_metadata()}
