"""Sinks: the log (and the live view) on their own threads, behind bounded queues.

The fusion loop must never wait for the disk: ArduPilot calls the GPS unhealthy after
~200 ms without a GPS_INPUT, and an SD card can stall for seconds. So the loop only
appends each record (the ``write_*`` call and its arguments, not yet encoded) to a
:class:`SinkThread`'s queue; the sink's own thread encodes and writes them, in the order
they were put (one FIFO: the file order stays the feed order that ``companion replay``
follows), and owns the file (what is queued is encoded later, on that thread: the samples,
estimates and fixes are frozen dataclasses of tuples, and the daemon builds a fresh dict
for each health, truth and MAVLink record, so nothing queued changes under it): rotation, ``reopen()`` (SIGHUP), ``flush()`` (each second)
and ``close()`` run there too, as queued commands. The writer takes the records in
batches (at most every ``SINK_BATCH_S``), not one wake-up per record (``SinkThread._run``).

The queue is bounded (``SINK_QUEUE_MAX_RECORDS``, or ``log.queue_max_records``). When it
is full the new records are dropped, never waited for, and counted; dropping goes on until
the queue has drained to ``SINK_RESUME_FRACTION`` of its bound (one gap per stall, not a
record in, a record out), then the gap is written into the log before the records that
follow it: a ``/log`` record "N records dropped between T1 and T2 (disk stalled)" (UTC of
the first and last record dropped). ``dropped_total`` and ``dropping`` are read by the
daemon for ``/nav/health`` (``sources.log_dropped``) and the ``log_dropping`` health event
(STATUSTEXT). A log with a gap does not replay bit for bit past the gap (samples are
missing), which the ``/log`` record says.

``close(timeout_s)`` drains what is queued and closes the file, waiting at most
``SINK_CLOSE_TIMEOUT_S``: a disk that stays stuck leaves the ``.mcap.tmp`` (salvageable)
rather than a daemon that does not stop.

``stall_writes(seconds)`` is the ``disk_stall`` fault's hook (``drivers.sim.faults``): the
target's file writes (``McapRecorder(io_hook=)``) block for that long, in the writer
thread, as a slow card's would.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from datetime import datetime, timezone
from typing import Callable

log = logging.getLogger("companion.sink")

SINK_QUEUE_MAX_RECORDS = 8192  # records queued at most: ~35 s of the 100 Hz demo, ~7 s at 1 kHz
SINK_RESUME_FRACTION = 0.5  # after a drop, records are taken again below this share of the bound
SINK_CLOSE_TIMEOUT_S = 5.0  # close() waits at most this for the queue to drain and the file to close
SINK_BATCH_S = 0.05  # records wait up to this long to be written, in one batch
SINK_WAKE_RECORDS = 512  # ...or until this many are queued (commands wake the writer at once)
SINK_YIELD_EVERY = 16  # the writer offers the GIL back after every this many records
_STALL_POLL_S = 0.05

_COMMANDS = frozenset({"flush", "reopen", "close", "note_clock_step", "write_metadata"})


def _utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, timezone.utc).isoformat(timespec="milliseconds")


class SinkThread:
    """The ``write_*`` API of ``target`` (a ``RotatingRecorder``, ``McapRecorder`` or
    ``companion.live.LiveChannels``), queued and run on a thread of its own (module doc).
    ``gap_records``: write the "records dropped" ``/log`` record after a gap (the log)."""

    def __init__(self, target, *, name: str = "log-writer",
                 max_records: int = SINK_QUEUE_MAX_RECORDS, gap_records: bool = True,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if max_records < 1:
            raise ValueError(f"max_records must be >= 1, got {max_records}")
        self.target = target
        self.name = name
        self.max_records = int(max_records)
        self.resume_records = int(max_records * SINK_RESUME_FRACTION)
        self.gap_records = gap_records
        self.clock_ns = clock_ns
        self._q: collections.deque = collections.deque()
        self._arrived = threading.Event()
        self._put_lock = threading.Lock()
        self.dropped_total = 0  # records dropped because the queue was full
        self.gaps = 0  # times dropping started
        self.dropping = False
        self._gap_n = 0
        self._gap_first_ns = 0
        self._gap_last_ns = 0
        self.max_depth = 0  # deepest the queue has been
        self.errors = 0  # target calls that raised (logged; the thread goes on)
        self._stall_until_ns = 0
        self._closed = False
        self._summary: dict | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # -- the producer side (the fusion loop): never blocks ---------------------------------
    def _put(self, method: str, args: tuple, t_ns: int) -> bool:
        with self._put_lock:
            if self._closed:
                return False
            n = len(self._q)
            if self.dropping:
                if n > self.resume_records:
                    self._drop(t_ns)
                    return False
                self.dropping = False
                if self.gap_records and self._gap_n:
                    self._q.append(("write_log", ("warning", self.gap_text(), t_ns)))
            elif n >= self.max_records:
                self.dropping = True
                self.gaps += 1
                self._gap_n = 0
                self._gap_first_ns = t_ns
                self._drop(t_ns)
                return False
            self._q.append((method, args))
            if n >= self.max_depth:
                self.max_depth = n + 1
        if n + 1 == SINK_WAKE_RECORDS:  # else the writer's next batch takes it (see _run)
            self._arrived.set()
        return True

    def _drop(self, t_ns: int) -> None:
        self.dropped_total += 1
        self._gap_n += 1
        self._gap_last_ns = t_ns

    def gap_text(self) -> str:
        off = getattr(self.target, "clock_offset_ns", None)
        if off is None:
            cur = getattr(self.target, "current", None)
            off = getattr(cur, "clock_offset_ns", 0)
        return (f"{self._gap_n} records dropped between {_utc(self._gap_first_ns + off)} and "
                f"{_utc(self._gap_last_ns + off)} (disk stalled; t_mono_ns "
                f"{self._gap_first_ns}..{self._gap_last_ns}; replay is not exact past here)")

    def _command(self, method: str, args: tuple = ()) -> None:
        """Commands bypass the bound (they are few, and must not be lost)."""
        with self._put_lock:
            if self._closed:
                return
            self._q.append((method, args))
        self._arrived.set()

    def write_imu(self, sample, log_time_ns: int) -> bool:
        return self._put("write_imu", (sample, log_time_ns), log_time_ns)

    def write_mag(self, sample, log_time_ns: int) -> bool:
        return self._put("write_mag", (sample, log_time_ns), log_time_ns)

    def write_gps(self, fix, log_time_ns: int) -> bool:
        return self._put("write_gps", (fix, log_time_ns), log_time_ns)

    def write_state(self, est, log_time_ns: int) -> bool:
        return self._put("write_state", (est, log_time_ns), log_time_ns)

    def write_no_state(self, log_time_ns: int, phase: str = "") -> bool:
        return self._put("write_no_state", (log_time_ns, phase), log_time_ns)

    def write_mavlink(self, name: str, fields: dict, log_time_ns: int,
                      endpoints: int | None = None) -> bool:
        return self._put("write_mavlink", (name, fields, log_time_ns, endpoints), log_time_ns)

    def write_truth(self, truth: dict, log_time_ns: int) -> bool:
        return self._put("write_truth", (truth, log_time_ns), log_time_ns)

    def write_health(self, health: dict, log_time_ns: int) -> bool:
        return self._put("write_health", (health, log_time_ns), log_time_ns)

    def write_log(self, level: str, text: str, log_time_ns: int) -> bool:
        return self._put("write_log", (level, text, log_time_ns), log_time_ns)

    def write_param(self, change: dict, log_time_ns: int) -> bool:
        return self._put("write_param", (change, log_time_ns), log_time_ns)

    def write_metadata(self, name: str, data: dict[str, str]) -> bool:
        self._command("write_metadata", (name, dict(data)))
        return True

    def note_clock_step(self, wall_ns: int, mono_ns: int, step_ns: int) -> None:
        self._command("note_clock_step", (wall_ns, mono_ns, step_ns))

    def flush(self) -> None:
        self._command("flush")

    def reopen(self) -> None:
        """SIGHUP: the writer thread closes the current file and starts the next."""
        self._command("reopen")

    def stall_writes(self, seconds: float) -> None:
        """The ``disk_stall`` fault: every file write blocks until ``seconds`` from now."""
        self._stall_until_ns = self.clock_ns() + int(seconds * 1e9)
        log.warning("fault injected (test hook): log writes stall for %.1f s", seconds)

    def io_hook(self) -> None:
        """``McapRecorder(io_hook=)``: blocks (in the writer thread) while stalled."""
        while self.clock_ns() < self._stall_until_ns:
            time.sleep(_STALL_POLL_S)

    # -- state the daemon reads -------------------------------------------------------------
    @property
    def depth(self) -> int:
        return len(self._q)

    @property
    def failed(self) -> bool:
        return bool(getattr(self.target, "failed", False))

    @property
    def failure_reason(self) -> str | None:
        return getattr(self.target, "failure_reason", None)

    @property
    def final_path(self):
        return getattr(self.target, "final_path", None)

    # -- the writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        """Batches: the writer sleeps ``SINK_BATCH_S`` (a command, or a queue of
        ``SINK_WAKE_RECORDS``, wakes it early), then writes all that is queued. Waking for
        every record (1 kHz and more) cost as much CPU as the encoding and took the GIL
        from the fusion loop in the middle of its sends; while it writes, the GIL is offered
        back (``time.sleep(0)``) every ``SINK_YIELD_EVERY`` records, so the loop waits for
        at most a few records' encoding, not the interpreter's 5 ms switch interval."""
        q, target = self._q, self.target
        sleep = time.sleep
        n = 0
        while True:
            if len(q) < SINK_WAKE_RECORDS:
                self._arrived.wait(SINK_BATCH_S)
            self._arrived.clear()
            while q:
                n += 1
                if n % SINK_YIELD_EVERY == 0:
                    sleep(0)
                method, args = q.popleft()
                if method == "close":
                    self._finish()
                    return
                try:
                    fn = getattr(target, method, None)
                    if fn is None:
                        continue
                    result = fn(*args)
                    if method == "reopen" and result is not None:
                        log.info("SIGHUP: log continues in %s", result)
                except Exception:  # noqa: BLE001 - a bad record must not stop the log
                    self.errors += 1
                    if self.errors <= 3:
                        log.exception("%s: %s failed", self.name, method)

    def _finish(self) -> None:
        close = getattr(self.target, "close", None)
        try:
            self._summary = close() if close is not None else {}
        except Exception:  # noqa: BLE001
            log.exception("%s: close failed", self.name)
            self._summary = {}

    def close(self, timeout_s: float = SINK_CLOSE_TIMEOUT_S) -> dict:
        """Drain the queue, close the target; at most ``timeout_s``. The target's summary
        (``complete: False`` and ``stuck: True`` when the writer did not finish in time)."""
        if self._thread.is_alive():
            with self._put_lock:
                if not self._closed:
                    self._q.append(("close", ()))
                    self._closed = True
            self._arrived.set()
            self._thread.join(timeout_s)
        if self._summary is not None:
            out = dict(self._summary)
        else:
            log.error("%s: not closed within %.1f s (%d records still queued)", self.name,
                      timeout_s, len(self._q))
            summary = getattr(self.target, "summary", None)
            try:
                out = dict(summary()) if summary is not None else {}
            except Exception:  # noqa: BLE001
                out = {}
            out["complete"] = False
            out["stuck"] = True
        out["queue_dropped"] = self.dropped_total
        return out


_WRITES = ("write_imu", "write_mag", "write_gps", "write_state", "write_no_state",
           "write_mavlink", "write_truth", "write_health", "write_log", "write_param")


class Sinks:
    """What the daemon records into: the log's :class:`SinkThread` and the live view's,
    either may be None. Each ``write_*`` goes to both (with one of them, straight to it);
    metadata, flush, reopen and clock notes go to the log only. ``failed``,
    ``dropping``, ``dropped_total`` and ``final_path`` are the log's."""

    def __init__(self, log_sink: SinkThread | None, live_sink: SinkThread | None = None) -> None:
        self.log = log_sink
        self.live = live_sink
        both = [s for s in (log_sink, live_sink) if s is not None]
        for name in _WRITES:
            if len(both) == 1:
                setattr(self, name, getattr(both[0], name))
            else:
                setattr(self, name, self._fan(getattr(log_sink, name), getattr(live_sink, name)))

    @staticmethod
    def _fan(a, b):
        def write(*args):
            ok = a(*args)
            b(*args)
            return ok
        return write

    def write_metadata(self, name: str, data: dict[str, str]) -> bool:
        return self.log.write_metadata(name, data) if self.log is not None else False

    def note_clock_step(self, wall_ns: int, mono_ns: int, step_ns: int) -> None:
        if self.log is not None:
            self.log.note_clock_step(wall_ns, mono_ns, step_ns)

    def flush(self) -> None:
        if self.log is not None:
            self.log.flush()

    def reopen(self) -> None:
        if self.log is not None:
            self.log.reopen()

    def stall_writes(self, seconds: float) -> None:
        if self.log is not None:
            self.log.stall_writes(seconds)

    @property
    def failed(self) -> bool:
        return self.log is not None and self.log.failed

    @property
    def failure_reason(self) -> str | None:
        return None if self.log is None else self.log.failure_reason

    @property
    def dropping(self) -> bool:
        return self.log is not None and self.log.dropping

    @property
    def dropped_total(self) -> int:
        return 0 if self.log is None else self.log.dropped_total

    @property
    def final_path(self):
        return None if self.log is None else self.log.final_path

    def close(self, timeout_s: float = SINK_CLOSE_TIMEOUT_S) -> dict | None:
        """Close the live view, then drain and close the log; the log's summary (None
        without a log)."""
        if self.live is not None:
            self.live.close(timeout_s)
        return None if self.log is None else self.log.close(timeout_s)
