"""Per-source staleness and the health events the daemon reports (STATUSTEXT, STATUS).

Pure bookkeeping on the sample timestamps the daemon hands in; no clock of its own.

Wall-clock steps: the daemon times everything on the monotonic clock, so a step of the
system (wall) clock — NTP or GPS time setting it at boot, an operator's ``date -s`` —
must change nothing but is worth saying. ``check(now_ns, wall_ns=...)`` compares
``wall - monotonic`` with its value at the previous check; a change of more than
``clock_step_s`` (default 1 s; NTP slews at most 0.5 ms/s, so a slew never trips it) is
the event ``clock_stepped``, with the size in ``last_clock_step_s``.
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000
CLOCK_STEP_S = 1.0  # (wall - monotonic) changing by more than this between checks: a step


class HealthMonitor:
    """Tracks when each source last delivered and turns changes into event keys
    (``mavlink_bridge.link.HEALTH_TEXTS``): ``imu_lost``/``imu_regained``,
    ``gps_lost``/``gps_regained``, ``magnetic_disturbance``, ``logging_stopped``,
    ``filter_reset``, ``yaw_reset_gps``/``yaw_reset_mag``, ``mag_inconsistent``,
    ``clock_stepped``, ``log_dropping`` (the log's queue is full: records dropped)."""

    def __init__(self, imu_stale_s: float, gps_stale_s: float, t_start_ns: int,
                 clock_step_s: float = CLOCK_STEP_S):
        self._imu_stale_ns = int(imu_stale_s * NS_PER_S)
        self._gps_stale_ns = int(gps_stale_s * NS_PER_S)
        self._t_imu: int | None = None
        self._t_gps: int | None = None
        self._t_start = t_start_ns
        self._counts: dict[str, int] = {}  # event key -> navigator counter at the last check
        self._clock_step_ns = int(clock_step_s * NS_PER_S)
        self._wall_offset_ns: int | None = None  # wall - monotonic at the previous check
        self.clock_steps = 0
        self.last_clock_step_s = 0.0  # signed: > 0 the wall clock jumped forward
        self.imu_ok = False
        self.gps_ok = False
        self.mag_disturbed = False
        self.mag_inconsistent = False  # the magnetometer's heading disagrees with GPS's
        self.logging_ok = True
        self.log_dropping = False
        self.events: dict[str, int] = {}  # event key -> times raised

    def on_imu(self, t_recv_ns: int) -> None:
        self._t_imu = t_recv_ns

    def on_position_fix(self, t_recv_ns: int) -> None:
        """A fresh fix with a position (the caller drops stale, repeated fixes)."""
        self._t_gps = t_recv_ns

    def check(self, now_ns: int, *, mag_disturbed: bool = False, logging_ok: bool = True,
              filter_resets: int = 0, wall_ns: int | None = None,
              mag_inconsistent: bool = False,
              counters: dict[str, int] | None = None,
              log_dropping: bool = False) -> list[str]:
        """Events raised since the last check, in a stable order. A source that never
        delivered is reported lost once its staleness limit has passed since start.
        ``wall_ns``: the wall clock (``time.time_ns()``) read together with ``now_ns``
        (monotonic); None skips the clock-step check (module doc). ``counters``: event key
        -> a navigator counter (``yaw_reset_gps``: yaw resets from GPS, ...); each increase
        is the event once (``filter_resets`` is the counter of ``filter_reset``)."""
        out: list[str] = []
        for name, t_last, stale_ns, was_ok in (
            ("imu", self._t_imu, self._imu_stale_ns, self.imu_ok),
            ("gps", self._t_gps, self._gps_stale_ns, self.gps_ok),
        ):
            ok = t_last is not None and now_ns - t_last <= stale_ns
            if was_ok and not ok:
                out.append(f"{name}_lost")
            elif ok and not was_ok and self.events.get(f"{name}_lost"):
                out.append(f"{name}_regained")
            elif t_last is None and now_ns - self._t_start > stale_ns and not self.events.get(f"{name}_lost"):
                out.append(f"{name}_lost")
            setattr(self, f"{name}_ok", ok)
        if mag_disturbed and not self.mag_disturbed:
            out.append("magnetic_disturbance")
        self.mag_disturbed = mag_disturbed
        if not logging_ok and self.logging_ok:
            out.append("logging_stopped")
        if log_dropping and not self.log_dropping:  # each stall once, when it starts
            out.append("log_dropping")
        self.log_dropping = log_dropping
        if mag_inconsistent and not self.mag_inconsistent:
            out.append("mag_inconsistent")
        self.mag_inconsistent = mag_inconsistent
        for key, n in {"filter_reset": filter_resets, **(counters or {})}.items():
            if n > self._counts.get(key, 0):  # the navigator reset (part of) itself
                out.append(key)
            self._counts[key] = n
        self.logging_ok = logging_ok
        if wall_ns is not None:
            offset = int(wall_ns) - int(now_ns)
            if self._wall_offset_ns is not None:
                step = offset - self._wall_offset_ns
                if abs(step) > self._clock_step_ns:
                    out.append("clock_stepped")
                    self.clock_steps += 1
                    self.last_clock_step_s = step / NS_PER_S
            self._wall_offset_ns = offset
        for e in out:
            self.events[e] = self.events.get(e, 0) + 1
        return out

    def summary(self) -> str:
        parts = [f"imu={'ok' if self.imu_ok else 'LOST'}", f"gps={'ok' if self.gps_ok else 'LOST'}"]
        if self.mag_disturbed:
            parts.append("mag=DISTURBED")
        if self.mag_inconsistent:
            parts.append("mag=INCONSISTENT")
        if not self.logging_ok:
            parts.append("log=STOPPED")
        elif self.log_dropping:
            parts.append("log=DROPPING")
        return " ".join(parts)


class EndpointHealth:
    """Which MAVLink endpoints are down or failing (``MavlinkBridge.endpoint_problems``:
    name -> reason) and what changed since the last update, for the daemon to report
    once per change (warning on stderr and in /log, the STATUS line, /nav/health)."""

    def __init__(self) -> None:
        self.problems: dict[str, str] = {}

    def update(self, problems: dict[str, str]) -> list[tuple[str, str | None]]:
        """(name, reason) for each endpoint newly down or down for another reason;
        (name, None) for each one that works again."""
        changes: list[tuple[str, str | None]] = [
            (name, reason) for name, reason in problems.items()
            if self.problems.get(name) != reason]
        changes += [(name, None) for name in self.problems if name not in problems]
        self.problems = dict(problems)
        return changes

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        """"" while every endpoint works, else ``mavlink=DOWN(name;...)``."""
        return "" if self.ok else f"mavlink=DOWN({';'.join(self.problems)})"
