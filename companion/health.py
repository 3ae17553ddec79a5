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
    ``filter_reset``, ``tilt_reset``, ``clock_stepped``."""

    def __init__(self, imu_stale_s: float, gps_stale_s: float, t_start_ns: int,
                 clock_step_s: float = CLOCK_STEP_S):
        self._imu_stale_ns = int(imu_stale_s * NS_PER_S)
        self._gps_stale_ns = int(gps_stale_s * NS_PER_S)
        self._t_imu: int | None = None
        self._t_gps: int | None = None
        self._t_start = t_start_ns
        self._filter_resets = 0
        self._tilt_resets = 0
        self._clock_step_ns = int(clock_step_s * NS_PER_S)
        self._wall_offset_ns: int | None = None  # wall - monotonic at the previous check
        self.clock_steps = 0
        self.last_clock_step_s = 0.0  # signed: > 0 the wall clock jumped forward
        self.imu_ok = False
        self.gps_ok = False
        self.mag_disturbed = False
        self.logging_ok = True
        self.events: dict[str, int] = {}  # event key -> times raised

    def on_imu(self, t_recv_ns: int) -> None:
        self._t_imu = t_recv_ns

    def on_position_fix(self, t_recv_ns: int) -> None:
        """A fresh fix with a position (the caller drops stale, repeated fixes)."""
        self._t_gps = t_recv_ns

    def check(self, now_ns: int, *, mag_disturbed: bool = False, logging_ok: bool = True,
              filter_resets: int = 0, tilt_resets: int = 0, wall_ns: int | None = None) -> list[str]:
        """Events raised since the last check, in a stable order. A source that never
        delivered is reported lost once its staleness limit has passed since start.
        ``wall_ns``: the wall clock (``time.time_ns()``) read together with ``now_ns``
        (monotonic); None skips the clock-step check (module doc)."""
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
        if filter_resets > self._filter_resets:  # the navigator reset itself (non-finite state)
            out.append("filter_reset")
        self._filter_resets = filter_resets
        if tilt_resets > self._tilt_resets:  # robust: re-levelled after persistent gravity gating
            out.append("tilt_reset")
        self._tilt_resets = tilt_resets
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
        if not self.logging_ok:
            parts.append("log=STOPPED")
        return " ".join(parts)
