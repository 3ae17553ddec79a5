"""One Source protocol and one reopen-with-backoff loop for every sensor source.

A source (``GpsSerialSource``, ``GpsdSource``, ``DroneCanGnssSource``, ``IioMpu9150Source``)
has ``open()`` (raises ``DeviceNotFound`` when the device cannot be had), ``poll()``
(waits at most its read timeout, returns the new samples; raises one of the source's
``FAILURES`` when the open device failed), ``close()``, ``is_open``, and ``latency_s``:
how much older than its host stamp a sample's measurement is known to be (0 where the
stamp is the measurement's own, e.g. the kernel's IIO interrupt time; a GPS source's
receiver output delay is the configuration's ``fusion.gps_latency_s``).

``run_source`` is the loop every one of them runs in the daemon: open (backoff 0.1 s
doubling to 2 s while it fails), poll, emit; on a failure the source counts it
(``on_failure``), is closed and reopened after the backoff; the backoff is reset once data
flows again (``progress()`` changed). GPS fixes pass the plausibility gate
(``drivers.plausible.FixGate``) here, the one place every GPS source goes through.

The user-space MPU-9150 driver (``drivers.mpu9150``) keeps a loop of its own: a failed
I2C poll is retried as it is (chip state and FIFO kept) up to 8 times before the chip is
re-initialised, which a close-and-reopen loop would lose (a sample gap for every glitch).
"""

from __future__ import annotations

import threading
from typing import Callable, Protocol, runtime_checkable

from drivers.backoff import Backoff
from drivers.errors import DeviceNotFound
from drivers.samples import GpsFix

REOPEN_BACKOFF_INITIAL_S = 0.1
REOPEN_BACKOFF_MAX_S = 2.0


@runtime_checkable
class Source(Protocol):
    FAILURES: tuple[type[BaseException], ...]

    @property
    def is_open(self) -> bool: ...

    @property
    def latency_s(self) -> float: ...

    def open(self) -> None: ...

    def poll(self) -> list: ...

    def close(self) -> None: ...

    def on_failure(self, exc: BaseException) -> None:
        """Count the failure and drop partial decode state (the loop closes the source)."""

    def progress(self) -> int:
        """A counter that grows while the device delivers data (lines, frames, samples)."""


def run_source(source, stop_event: threading.Event, emit: Callable, *, gate=None,
               after_poll: Callable[[], None] | None = None,
               backoff: Backoff | None = None, batch: bool = False) -> None:
    """Open, poll and emit until ``stop_event`` is set; never raises for a device failure.
    ``gate``: a ``FixGate`` every ``GpsFix`` passes (dropped when implausible).
    ``after_poll``: called after each successful poll (e.g. the serial re-detection).
    ``batch``: emit each poll's samples as one list (no gate: IMU sources)."""
    backoff = backoff or Backoff(REOPEN_BACKOFF_INITIAL_S, REOPEN_BACKOFF_MAX_S)
    failures = tuple(source.FAILURES)
    try:
        while not stop_event.is_set():
            if not source.is_open:
                try:
                    source.open()
                except DeviceNotFound:
                    backoff.wait(stop_event)
                    continue
            before = source.progress()
            try:
                items = source.poll()
            except failures as exc:
                source.on_failure(exc)
                source.close()
                backoff.wait(stop_event)  # a device that opens but fails must not spin
                continue
            if source.progress() != before:
                backoff.reset()  # data flows: the device is healthy
            if batch:
                if items:
                    emit(items)
                items = ()
            for item in items:
                if gate is not None and type(item) is GpsFix:
                    item = gate.check(item)
                    if item is None:
                        continue
                emit(item)
            if after_poll is not None:
                after_poll()
    finally:
        source.close()
