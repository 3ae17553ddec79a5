"""Per-source staleness and the health events the daemon reports (STATUSTEXT, STATUS).

Pure bookkeeping on the sample timestamps the daemon hands in; no clock of its own.

Wall-clock steps: the daemon times everything on the monotonic clock, so a step of the
system (wall) clock — NTP or GPS time setting it at boot, an operator's ``date -s`` —
must change nothing but is worth saying. ``check(now_ns, wall_ns=...)`` compares
``wall - monotonic`` with its value at the previous check; a change of more than
``clock_step_s`` (default 1 s; NTP slews at most 0.5 ms/s, so a slew never trips it) is
the event ``clock_stepped``, with the size in ``last_clock_step_s``.

What the ground station is told besides the events (``mav_state``, ``sensor_health``,
``reannounce``):

* HEARTBEAT ``system_status``: CRITICAL while the IMU is lost, and after a filter reset
  for at least ``RESET_CRITICAL_S`` and until the next good estimate (attitude valid);
  STANDBY while booting, calibrating or waiting for the GPS (no navigation yet); ACTIVE
  while navigating.
* SYS_STATUS health bits (``mavlink_bridge.messages.sensor_health_bits``): gyro/accel with
  the IMU, mag with the IMU and not disturbed nor inconsistent, GPS with position fixes.
* Conditions that last (calibration missing, IMU lost, GPS lost, logging stopped,
  magnetic disturbance, magnetometer inconsistent) are announced again every
  ``REANNOUNCE_S`` while they last, so a ground station that connects later sees them.
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000
CLOCK_STEP_S = 1.0  # (wall - monotonic) changing by more than this between checks: a step
REANNOUNCE_S = 30.0  # a persistent condition's STATUSTEXT again after this, while it lasts
RESET_CRITICAL_S = 3.0  # HEARTBEAT CRITICAL at least this long after a filter reset

# MAV_STATE values (common.xml; mavlink_bridge.messages.MavState): no bridge import here
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
NOT_YET_NAVIGATING_PHASES = frozenset({"calibrating", "waiting_gps"})
# the conditions that last, by event key (re-announced while they hold)
PERSISTENT_EVENTS = ("calibration_missing", "imu_lost", "gps_lost", "logging_stopped",
                     "magnetic_disturbance", "mag_inconsistent")


class HealthMonitor:
    """Tracks when each source last delivered and turns changes into event keys
    (``mavlink_bridge.link.HEALTH_TEXTS``): ``imu_lost``/``imu_regained``,
    ``gps_lost``/``gps_regained``, ``magnetic_disturbance``, ``logging_stopped``,
    ``filter_reset``, ``yaw_reset_gps``/``yaw_reset_mag``, ``tilt_reset``, ``mag_inconsistent``,
    ``clock_stepped``, ``log_dropping`` (the log's queue is full: records dropped)."""

    def __init__(self, imu_stale_s: float, gps_stale_s: float, t_start_ns: int,
                 clock_step_s: float = CLOCK_STEP_S, imu_expected: bool = True):
        """``imu_expected`` False (``imu.backend = "none"``): there is no IMU to lose; it is
        never reported lost, and the summary says ``imu=none``."""
        self.imu_expected = imu_expected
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
        self.calibration_missing = False  # the daemon sets it (no installation calibration)
        self.log_dropping = False
        self.events: dict[str, int] = {}  # event key -> times raised
        self._announced: dict[str, int] = {}  # persistent event key -> last announced (ns)
        self._reset_ns: int | None = None  # last filter reset, while not yet recovered
        self._good_since_reset = True

    def set_stale(self, *, imu_stale_s: float | None = None, gps_stale_s: float | None = None) -> None:
        """Change the staleness limits while running (HLT_IMU_STALE, HLT_GPS_STALE)."""
        if imu_stale_s is not None:
            self._imu_stale_ns = int(imu_stale_s * NS_PER_S)
        if gps_stale_s is not None:
            self._gps_stale_ns = int(gps_stale_s * NS_PER_S)

    def announced(self, event: str, now_ns: int) -> None:
        """``event`` was just sent (raised by ``check`` or by the daemon itself, e.g.
        ``calibration_missing`` at start): its next re-announcement is REANNOUNCE_S on."""
        self._announced[event] = now_ns

    def on_estimate(self, est) -> None:
        """The navigator's output (None: none yet). A good one (attitude valid) ends the
        CRITICAL state of a filter reset once RESET_CRITICAL_S have passed."""
        if est is not None and getattr(est, "attitude_valid", False):
            self._good_since_reset = True

    def active_conditions(self) -> list[str]:
        """The persistent conditions (event keys) that hold now."""
        holds = {
            "calibration_missing": self.calibration_missing,
            "imu_lost": not self.imu_ok and bool(self.events.get("imu_lost")),
            "gps_lost": not self.gps_ok and bool(self.events.get("gps_lost")),
            "logging_stopped": not self.logging_ok,
            "magnetic_disturbance": self.mag_disturbed,
            "mag_inconsistent": self.mag_inconsistent,
        }
        return [k for k in PERSISTENT_EVENTS if holds[k]]

    def reannounce(self, now_ns: int, period_s: float | None = None) -> list[str]:
        """Persistent conditions whose last announcement is ``period_s`` (default
        ``REANNOUNCE_S``) old: to be sent again now (and marked announced)."""
        out = []
        period_ns = int((REANNOUNCE_S if period_s is None else period_s) * NS_PER_S)
        for key in self.active_conditions():
            last = self._announced.get(key)
            if last is None or now_ns - last >= period_ns:
                out.append(key)
                self._announced[key] = now_ns
        return out

    def mav_state(self, now_ns: int, phase: str, navigating: bool) -> int:
        """HEARTBEAT system_status (module doc). ``phase``: the navigator's; ``navigating``:
        an estimate is being produced."""
        if not self.imu_ok and self.events.get("imu_lost"):
            return MAV_STATE_CRITICAL
        if self._reset_ns is not None:
            if now_ns - self._reset_ns < RESET_CRITICAL_S * NS_PER_S or not self._good_since_reset:
                return MAV_STATE_CRITICAL
            self._reset_ns = None
        if phase in NOT_YET_NAVIGATING_PHASES or not navigating:
            return MAV_STATE_STANDBY
        return MAV_STATE_ACTIVE

    def sensor_health(self) -> int:
        """SYS_STATUS health bits (``mavlink_bridge.messages.sensor_health_bits``)."""
        from mavlink_bridge.messages import sensor_health_bits

        return sensor_health_bits(imu_ok=self.imu_ok, gps_ok=self.gps_ok,
                                  mag_ok=not (self.mag_disturbed or self.mag_inconsistent))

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
        sources = [("gps", self._t_gps, self._gps_stale_ns, self.gps_ok)]
        if self.imu_expected:
            sources.insert(0, ("imu", self._t_imu, self._imu_stale_ns, self.imu_ok))
        for name, t_last, stale_ns, was_ok in sources:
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
            if e in PERSISTENT_EVENTS:
                self._announced[e] = now_ns
            if e == "filter_reset":
                self._reset_ns = now_ns
                self._good_since_reset = False
        return out

    def summary(self) -> str:
        imu = ("ok" if self.imu_ok else "LOST") if self.imu_expected else "none"
        parts = [f"imu={imu}", f"gps={'ok' if self.gps_ok else 'LOST'}"]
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
