"""Exponential backoff for reopening a vanished device, one mechanism for every source."""

from __future__ import annotations

import threading


class Backoff:
    """Waits ``initial_s``, doubling up to ``max_s`` after each wait; ``reset()`` once the
    device works again. Waits on the caller's stop event so a stop is never delayed."""

    def __init__(self, initial_s: float, max_s: float):
        if not 0 < initial_s <= max_s:
            raise ValueError("need 0 < initial_s <= max_s")
        self.initial_s = initial_s
        self.max_s = max_s
        self.current_s = initial_s

    def reset(self) -> None:
        self.current_s = self.initial_s

    def next_delay_s(self) -> float:
        """The wait before the next attempt, doubling the one after (for callers that
        schedule the retry themselves instead of sleeping: the MAVLink endpoints)."""
        delay = self.current_s
        self.current_s = min(2.0 * self.current_s, self.max_s)
        return delay

    def wait(self, stop_event: threading.Event) -> None:
        stop_event.wait(self.next_delay_s())
