"""companion.sink: the log's writer thread behind a bounded queue; the recorder's clock
anchor (UTC log time); the disk_stall fault kind; the log_dropping health event."""

import json
import threading
import time
from pathlib import Path

from mcap.reader import make_reader

from companion.health import HealthMonitor
from companion.recorder import CLOCK_METADATA, McapRecorder, RotatingRecorder
from companion.sink import SINK_RESUME_FRACTION, Sinks, SinkThread
from drivers.samples import ImuFlags, ImuSample
from drivers.sim.faults import FAULT_KINDS, FaultScript, parse_fault


class Target:
    """Records the calls; blocks in each while ``gate`` is clear."""

    def __init__(self):
        self.calls = []
        self.gate = threading.Event()
        self.gate.set()
        self.failed = False
        self.closed = False

    def __getattr__(self, name):
        if not name.startswith(("write_", "flush", "reopen", "note_clock_step")):
            raise AttributeError(name)

        def call(*args):
            self.gate.wait()
            self.calls.append((name, args))
            return True
        return call

    def close(self):
        self.gate.wait()
        self.closed = True
        return {"path": "x.mcap", "counts": {}, "complete": True}


def _wait(pred, timeout=5.0):
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout
        time.sleep(0.005)


def test_records_and_commands_reach_the_target_in_order():
    t = Target()
    s = SinkThread(t, max_records=100)
    s.write_log("info", "a", 1)
    s.write_metadata("m", {"k": "v"})
    s.write_health({"x": 1}, 2)
    s.flush()
    s.reopen()
    s.write_log("info", "b", 3)
    summary = s.close()
    assert [c[0] for c in t.calls] == ["write_log", "write_metadata", "write_health", "flush",
                                      "reopen", "write_log"]
    assert t.closed and summary["complete"] and summary["queue_dropped"] == 0
    assert not s.write_log("info", "after close", 4)


def test_a_full_queue_drops_counts_and_resumes_with_the_gap_recorded():
    t = Target()
    s = SinkThread(t, max_records=10)
    t.gate.clear()  # the disk stalls
    s.write_log("info", "first", 1)
    _wait(lambda: s.depth == 0)  # the writer took it and is blocked in it
    accepted = [s.write_log("info", f"r{i}", 10 + i) for i in range(30)]
    assert accepted == [True] * 10 + [False] * 20
    assert s.dropping and s.dropped_total == 20 and s.gaps == 1
    assert not s.write_log("info", "still full", 100)  # stays dropping until drained
    t.gate.set()
    _wait(lambda: s.depth == 0)
    assert s.write_log("info", "resumed", 200)
    assert not s.dropping
    s.close()
    texts = [c[1][1] for c in t.calls]
    assert texts[:11] == ["first"] + [f"r{i}" for i in range(10)]
    gap = texts[11]
    assert gap.startswith("21 records dropped between ") and "(disk stalled" in gap
    assert "t_mono_ns 20..100" in gap
    assert texts[12:] == ["resumed"]
    level = t.calls[11][1][0]
    assert level == "warning" and t.calls[11][1][2] == 200  # at the time logging resumed


def test_dropping_lasts_until_the_queue_drained_to_the_resume_share():
    t = Target()
    s = SinkThread(t, max_records=10)
    assert s.resume_records == int(10 * SINK_RESUME_FRACTION)
    t.gate.clear()
    s.write_log("info", "x", 0)
    _wait(lambda: s.depth == 0)
    for i in range(11):
        s.write_log("info", "y", i)
    assert s.dropping
    t.gate.set()
    s.close()


def test_putting_never_waits_for_a_stalled_target():
    t = Target()
    t.gate.clear()
    s = SinkThread(t, max_records=1000)
    sample = ImuSample(1, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), 25.0, ImuFlags(0), 0)
    t0 = time.perf_counter()
    for i in range(20_000):
        s.write_imu(sample, i)
    assert time.perf_counter() - t0 < 1.0
    assert s.dropped_total >= 19_000 - 1
    t.gate.set()
    s.close()


def test_close_is_bounded_when_the_disk_never_comes_back():
    t = Target()
    t.gate.clear()
    s = SinkThread(t, max_records=100)
    s.write_log("info", "x", 1)
    t0 = time.monotonic()
    summary = s.close(timeout_s=0.3)
    assert time.monotonic() - t0 < 1.5
    assert summary["complete"] is False and summary["stuck"] is True
    t.gate.set()


def test_sinks_fan_out_writes_and_keep_log_commands_to_the_log():
    a, b = Target(), Target()
    sinks = Sinks(SinkThread(a), SinkThread(b, gap_records=False))
    sinks.write_log("info", "both", 1)
    sinks.flush()
    sinks.write_metadata("m", {})
    sinks.close()
    assert [c[0] for c in a.calls] == ["write_log", "flush", "write_metadata"]
    assert [c[0] for c in b.calls] == ["write_log"]
    only_live = Sinks(None, SinkThread(Target()))
    assert only_live.final_path is None and not only_live.failed and only_live.close() is None


def test_disk_stall_blocks_the_recorders_file_writes_in_the_writer_thread(tmp_path):
    holder = {}
    rec = RotatingRecorder(tmp_path, "stall", io_hook=lambda: "sink" in holder and holder["sink"].io_hook())
    sink = holder["sink"] = SinkThread(rec, max_records=50)
    sink.stall_writes(0.6)
    t0 = time.monotonic()
    for i in range(200):  # never waits, though the file writes do
        sink.write_log("info", f"r{i}", 1_000_000 * i)
    sink.flush()
    assert time.monotonic() - t0 < 0.2
    summary = sink.close()
    assert time.monotonic() - t0 >= 0.5  # the flush waited for the stall to end
    assert summary["complete"] and summary["queue_dropped"] > 0


# --- the clock anchor --------------------------------------------------------------------
def _read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        md = [(m.name, m.metadata) for m in r.iter_metadata()]
        msgs = [(ch.topic, m.log_time, m.publish_time, m.data)
                for _, ch, m in r.iter_messages(log_time_order=False)]
    return md, msgs


def test_log_and_publish_time_are_utc_on_the_files_anchor(tmp_path):
    wall, mono = 1_797_000_000_000_000_000, 5_000_000_000
    rec = McapRecorder(tmp_path / "a.mcap", clock_anchor=(wall, mono))
    s = ImuSample(mono + 10, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), 25.0, ImuFlags(0), 0)
    rec.write_imu(s, mono + 20)
    rec.note_clock_step(wall + 3_600_000_000_000, mono + 30, 3_600_000_000_000)
    rec.write_log("info", "after the step", mono + 40)
    rec.close()
    md, msgs = _read(tmp_path / "a.mcap")
    clock = [d for name, d in md if name == CLOCK_METADATA]
    assert clock[0]["event"] == "anchor" and int(clock[0]["offset_ns"]) == wall - mono
    assert clock[1]["event"] == "step" and clock[1]["applied"] == "from the next file"
    (_, lt, pt, data), (_, lt2, _, _) = msgs
    assert (lt, pt) == (wall + 20, wall + 10)
    assert json.loads(data)["t_mono_ns"] == mono + 10  # the payload keeps the monotonic stamp
    assert lt2 == wall + 40  # the step is not applied inside the file: still monotonic


def test_each_rotated_file_is_anchored_afresh_and_replay_keeps_their_times(tmp_path):
    from companion.replay import replay

    anchors = iter([(1_000_000_000_000, 0), (2_000_000_000_000, 0), (3_000_000_000_000, 0)])
    rot = RotatingRecorder(tmp_path, "run", clock=lambda: next(anchors))
    for i in range(3):
        rot.write_imu(ImuSample(i, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), 25.0, ImuFlags(0), i), i)
        rot.write_metadata("companion.config_like", {"i": str(i)})
        if i < 2:
            rot.reopen()
    summary = rot.close()
    paths = [Path(p) for p in summary["paths"]]
    offsets = []
    for p in paths:
        md, msgs = _read(p)
        clock = [d for name, d in md if name == CLOCK_METADATA]
        assert len(clock) == 1  # its own anchor, the previous file's not copied
        offsets.append(int(clock[0]["offset_ns"]))
    assert offsets == [10**12, 2 * 10**12, 3 * 10**12]
    out = tmp_path / "replayed.mcap"
    replay(paths, out)
    _, got = _read(out)
    want = [m for p in paths for m in _read(p)[1]]
    assert [(t, lt, pt) for t, lt, pt, _ in got] == [(t, lt, pt) for t, lt, pt, _ in want]


# --- fault kind, health event --------------------------------------------------------------
def test_disk_stall_fault_kind_calls_the_daemons_hook():
    assert "disk_stall" in FAULT_KINDS
    f = parse_fault("disk_stall@0+3")
    assert (f.kind, f.start_s, f.duration_s) == ("disk_stall", 0.0, 3.0)

    from types import SimpleNamespace

    class Vehicle:
        t0_ns = time.monotonic_ns()
        clock_ns = staticmethod(time.monotonic_ns)
        gps = SimpleNamespace(close_port=None, reopen_port=None, baud=9600)
        i2c_bus = SimpleNamespace()

    got = []
    script = FaultScript(Vehicle(), [f], disk_stall=got.append)
    script.start()
    _wait(lambda: got)
    script.stop()
    assert got == [3.0] and script.applied == [("disk_stall", "apply")]


def test_log_dropping_is_an_event_once_per_stall():
    h = HealthMonitor(0.5, 2.0, 0)
    assert "log_dropping" not in h.check(1)
    assert "log_dropping" in h.check(2, log_dropping=True)
    assert "log_dropping" not in h.check(3, log_dropping=True)
    assert "log=DROPPING" in h.summary()
    assert "log_dropping" not in h.check(4)
    assert "log_dropping" in h.check(5, log_dropping=True)


def test_records_are_written_in_batches_and_a_deep_queue_wakes_the_writer(monkeypatch):
    """No wake-up per record: the writer sleeps SINK_BATCH_S, or until SINK_WAKE_RECORDS
    are queued (here the batch period is made long, so only the depth can wake it)."""
    from companion import sink

    monkeypatch.setattr(sink, "SINK_BATCH_S", 30.0)
    t = Target()
    s = SinkThread(t, max_records=10 * sink.SINK_WAKE_RECORDS)
    try:
        time.sleep(0.05)  # the writer is asleep in its batch wait
        for i in range(sink.SINK_WAKE_RECORDS - 1):
            s.write_log("info", str(i), i)
        time.sleep(0.3)
        assert t.calls == []  # below the depth: waits for the batch period
        s.write_log("info", "last", sink.SINK_WAKE_RECORDS)
        _wait(lambda: len(t.calls) == sink.SINK_WAKE_RECORDS)
        assert [c[1][1] for c in t.calls[:3]] == ["0", "1", "2"]
        s.write_log("info", "more", 0)
        s.flush()  # a command wakes it at once
        _wait(lambda: len(t.calls) == sink.SINK_WAKE_RECORDS + 2)
    finally:
        s.close()


def test_a_record_alone_is_written_within_the_batch_period():
    from companion import sink

    t = Target()
    s = SinkThread(t)
    try:
        t0 = time.monotonic()
        s.write_log("info", "one", 1)
        _wait(lambda: t.calls, timeout=5.0)
        assert time.monotonic() - t0 < sink.SINK_BATCH_S + 2.0
    finally:
        s.close()
