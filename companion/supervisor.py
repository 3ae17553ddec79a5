"""Supervised source threads: a source whose ``run`` dies from an unexpected exception is
restarted with backoff, counted and reported; one that keeps dying gives up, and then the
daemon stops feeding the systemd watchdog so that systemd restarts the whole service.

Device failures (a USB receiver unplugged, I2C errors) never reach this: each source's own
loop reopens its device (``drivers.source.run_source``, the MPU-9150 driver's retries).
What reaches it is a bug or an unforeseen condition that escaped a driver: without a
supervisor the thread would stay dead while the fusion loop kept feeding the watchdog —
a permanent "IMU lost" that systemd never sees.

``SourceSupervisor`` is bookkeeping on timestamps the caller hands in (a fake clock in
tests); ``supervise`` is the thread body the daemon runs.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Callable

from drivers.backoff import Backoff

log = logging.getLogger("companion")

NS_PER_S = 1_000_000_000
SOURCE_RESTART_BACKOFF_INITIAL_S = 0.5  # first restart after a crash
SOURCE_RESTART_BACKOFF_MAX_S = 8.0
SOURCE_MAX_RESTARTS = 5  # crashes within SOURCE_RESTART_WINDOW_S before giving up
SOURCE_RESTART_WINDOW_S = 120.0


@dataclass
class SourceState:
    """What the daemon reports about one supervised source (``/nav/health``, STATUS)."""

    name: str
    restarts: int = 0  # crashes survived by a restart
    failed: bool = False  # gave up: the watchdog is no longer fed
    last_error: str = ""
    crash_times_ns: list[int] = field(default_factory=list)


class SourceSupervisor:
    """Decides, per crash, whether to restart a source or give up."""

    def __init__(self, name: str, max_restarts: int = SOURCE_MAX_RESTARTS,
                 window_s: float = SOURCE_RESTART_WINDOW_S) -> None:
        if max_restarts < 0 or not window_s > 0:
            raise ValueError("max_restarts must be >= 0 and window_s > 0")
        self.state = SourceState(name)
        self._max = max_restarts
        self._window_ns = int(window_s * NS_PER_S)

    def on_crash(self, t_ns: int, error: str) -> bool:
        """A crash at ``t_ns``; True: restart it, False: give up (``state.failed``)."""
        st = self.state
        st.last_error = error
        st.crash_times_ns = [t for t in st.crash_times_ns if t_ns - t < self._window_ns] + [t_ns]
        if len(st.crash_times_ns) > self._max:
            st.failed = True
            return False
        st.restarts += 1
        return True


def supervise(name: str, run: Callable[[], None], stop_event: threading.Event,
              clock_ns: Callable[[], int], supervisor: SourceSupervisor,
              on_event: Callable[[str, SourceState], None] | None = None,
              cleanup: Callable[[], None] | None = None,
              backoff: Backoff | None = None) -> None:
    """Thread body: ``run()`` until it returns (the stop event) or gives up after crashes.
    ``on_event(kind, state)``: "restarted" or "failed" (from this thread). ``cleanup()``
    runs after each crash (close the device, so that the next ``run`` opens it anew)."""
    backoff = backoff or Backoff(SOURCE_RESTART_BACKOFF_INITIAL_S, SOURCE_RESTART_BACKOFF_MAX_S)
    while not stop_event.is_set():
        try:
            run()
            return
        except Exception as exc:  # noqa: BLE001 - any escape from a source is supervised
            text = f"{type(exc).__name__}: {exc}"
            log.exception("%s source stopped with an error", name)
            if cleanup is not None:
                try:
                    cleanup()
                except Exception:  # noqa: BLE001 - the device may be half open
                    log.debug("%s cleanup after a crash failed", name, exc_info=True)
            if not supervisor.on_crash(clock_ns(), text):
                log.critical("%s source gave up after %d restarts (%s): the watchdog is no "
                             "longer fed", name, supervisor.state.restarts, text)
                if on_event is not None:
                    on_event("failed", supervisor.state)
                return
            if on_event is not None:
                on_event("restarted", supervisor.state)
            backoff.wait(stop_event)
