"""A stalled disk on the real daemon process (marker ``faults``): ``disk_stall@10+3``.

The log's file writes block for 3 s in its writer thread (``companion.sink``), as a slow
SD card's do. An independent pymavlink listener checks that GPS_INPUT never pauses (the
fusion loop only queues records), and the log is read back afterwards: whole (the MCAP
reader with its index), with records after the stall, and the drop accounted for (a
``/log`` record with the count and the interval, ``/nav/health`` ``sources.log_dropped``,
the ``log_dropping`` STATUSTEXT). The queue is made small (``--log-queue``) so that 3 s
overflow it at the demo's 100 Hz.
"""

import json
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import REPO, assert_steady_cadence, companion_cmd, free_udp_port

from pymavlink import mavutil  # noqa: E402  (MAVLINK20 set by conftest)

pytestmark = pytest.mark.faults

STALL_AT_S, STALL_S = 10.0, 3.0
RUN_S = 20.0
QUEUE = 256  # records: ~1.1 s of the demo's log, so a 3 s stall must drop
GPS_INPUT_MAX_GAP_S = 0.150  # well inside ArduPilot's ~215 ms (an average of the gaps, FIELD-NOTES)


@pytest.fixture(scope="module")
def stall_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("disk_stall")
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    cmd = companion_cmd("demo", "--duration", "600", "--seed", "3", "--endpoint",
                        f"udpout:127.0.0.1:{port}", "--log-dir", str(logdir),
                        "--log-queue", str(QUEUE), "--fault", f"disk_stall@{STALL_AT_S:g}+{STALL_S:g}")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msgs = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < RUN_S:
            m = listener.recv_match(blocking=True, timeout=0.5)
            if m is not None and m.get_type() != "BAD_DATA":
                msgs.append((time.monotonic() - t0, m))
            assert proc.poll() is None, "the daemon died: " + proc.stderr.read()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        listener.close()
    paths = sorted(logdir.glob("*.mcap"))
    return {"msgs": msgs, "rc": proc.returncode, "out": out, "err": err, "paths": paths}


def _read(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # the index is there: the file was closed whole
        assert summary is not None and summary.statistics is not None
        msgs = [(ch.topic, m.log_time, json.loads(m.data))
                for _, ch, m in reader.iter_messages(log_time_order=False)]
        assert len(msgs) == summary.statistics.message_count
    return msgs


def test_daemon_runs_through_and_exits_cleanly(stall_run):
    assert stall_run["rc"] == 0, stall_run["err"]
    assert "Traceback" not in stall_run["err"]
    assert "log writes stall" in stall_run["err"]  # the fault was applied


def test_gps_input_never_pauses_while_the_disk_stalls(stall_run):
    t = np.array([t for t, m in stall_run["msgs"] if m.get_type() == "GPS_INPUT"])
    t = t[t > 3.0]  # after start-up
    assert t[-1] > STALL_AT_S + STALL_S + 3.0
    gaps = np.diff(t)
    during = gaps[(t[1:] > STALL_AT_S - 1.0) & (t[1:] < STALL_AT_S + STALL_S + 3.0)]
    assert during.size > 10 * STALL_S
    assert_steady_cadence(t, GPS_INPUT_MAX_GAP_S)  # a 3 s stall of the disk is not one of the GPS


def test_the_drop_is_said_on_the_wire(stall_run):
    from mavlink_bridge.link import HEALTH_TEXTS

    text = HEALTH_TEXTS["log_dropping"][0]
    texts = [(t, m.text) for t, m in stall_run["msgs"] if m.get_type() == "STATUSTEXT"]
    assert any(s == text and t > STALL_AT_S - 1.0 for t, s in texts), texts


def test_log_is_whole_continues_after_the_stall_and_accounts_for_the_gap(stall_run):
    (path,) = stall_run["paths"]
    msgs = _read(path)
    gap = [(lt, d["text"]) for topic, lt, d in msgs
           if topic == "/log" and "records dropped between" in d["text"]]
    assert len(gap) == 1, gap
    gap_lt, text = gap[0]
    m = re.match(r"(\d+) records dropped between (\S+) and (\S+) \(disk stalled", text)
    assert m, text
    n = int(m.group(1))
    assert n > 0
    # records after the stall: the estimate, the raw samples, MAVLink, for seconds on
    after = [(topic, lt) for topic, lt, _ in msgs if lt > gap_lt]
    topics_after = {topic for topic, _ in after}
    assert {"/imu/raw", "/gps/fix", "/nav/state", "/mavlink/out", "/nav/health"} <= topics_after
    assert max(lt for _, lt in after) - gap_lt > 3e9
    # the counter in /nav/health, and the run's summary in /log
    health = [d["sources"]["log_dropped"] for topic, _, d in msgs if topic == "/nav/health"]
    assert health[0] == 0 and health[-1] == n
    assert any(f"log records dropped {n}" in d["text"] for topic, _, d in msgs if topic == "/log")
    # log time is UTC (ns since the epoch) and runs forward in the file
    imu = [lt for topic, lt, _ in msgs if topic == "/imu/raw"]
    assert all(b >= a for a, b in zip(imu, imu[1:]))
    assert abs(imu[-1] / 1e9 - time.time()) < 600


def test_sigterm_while_the_disk_is_stuck_exits_within_the_close_bound(tmp_path):
    """SIGTERM during a stall that outlasts it: the daemon drains for at most
    SINK_CLOSE_TIMEOUT_S, exits, and leaves the ``.mcap.tmp`` whose whole chunks
    (everything before the stall) salvage reads."""
    from companion.logtools import salvage
    from companion.sink import SINK_CLOSE_TIMEOUT_S

    port = free_udp_port()
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--endpoint", f"udpout:127.0.0.1:{port}",
                      "--log-dir", str(tmp_path), "--fault", "disk_stall@4+120"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(8.0)
    assert proc.poll() is None, proc.stderr.read()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == 0, err
    assert took < SINK_CLOSE_TIMEOUT_S + 5.0, took
    assert "not closed within" in err
    (tmp,) = tmp_path.glob("*.mcap.tmp")
    rep = salvage(tmp, tmp_path / "rescued.mcap")
    assert rep.messages.get("/imu/raw", 0) > 100 * 2  # the seconds before the stall


def test_replay_of_the_stalled_log_says_where_the_gap_is(stall_run):
    from companion.replay import replay

    (path,) = stall_run["paths"]
    rep = replay(path, path.with_name("replayed.mcap"))
    assert len(rep.log_gaps) == 1 and "records dropped between" in rep.log_gaps[0]
    assert any(line.startswith("log gap") for line in rep.lines())
    assert rep.complete and rep.states_written > 50
