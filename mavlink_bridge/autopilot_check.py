"""What the autopilot's own parameters say about how it will take our messages (issue 18).

Once an autopilot's HEARTBEAT is heard on a link, the few parameters that decide whether
it uses what we send are read from it (PARAM_REQUEST_READ by name, retried every
``RETRY_S`` up to ``ATTEMPTS`` times; a parameter with an older name is asked by both),
and each likely mismatch is announced once: as a STATUSTEXT a ground station shows, and
in the daemon's log. Nothing is ever set on the autopilot.

ArduPilot (profile "ardupilot"; integer parameters C-cast):

- ``GPS1_TYPE`` (``GPS_TYPE`` before 4.5) must be 14 (MAVLink) for GPS_INPUT to be used.
- ``EK3_SRC1_YAW`` 2 (GPS) or 3 (GPS with compass fallback): EKF3 aligns its yaw only
  from a GPS_INPUT.yaw (``AP_NavEKF3_MagFusion.cpp``: without a stored GPS yaw sample it
  fuses a predicted yaw and ``yawAlignComplete`` stays false), and the daemon sends a yaw
  only once its 1-sigma is below ``fusion.heading_max_std_deg``: after the vehicle has
  moved (README "Autopilot set-up"). A vehicle that arms at rest gets no position until
  then; 1 (the autopilot's compass) is the source for it. 0: EKF3 has no yaw at all.
- ``GPS1_DELAY_MS`` (``GPS_DELAY_MS``): 0 makes EKF3 take GPS_INPUT as 200 ms old; the
  value that matches this link is ``mavlink_bridge.lag.gps_delay_ms`` (a few ms). More
  than ``DELAY_TOLERANCE_MS`` from it is announced.

PX4 (profile "px4"; integer parameters byte-wise, as PX4 encodes them):

- ``MAV_USEHILGPS`` 1 takes HIL_GPS; ``EKF2_AGP0_ID`` equal to our
  GLOBAL_POSITION_SENSOR id takes that (PX4 1.18+). Neither: PX4 uses nothing we send.

Pure: no I/O, no clock; the bridge sends the requests and feeds the replies.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from mavlink_bridge.lag import ARDUPILOT_DEFAULT_MAV_GPS_LAG_MS
from mavlink_bridge.params import INTEGER_PARAM_TYPES, decode_param_id

RETRY_S = 2.0
ATTEMPTS = 5
DELAY_TOLERANCE_MS = 20  # GPS1_DELAY_MS this far from ours moves EKF3's fusion time visibly
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
GPS_TYPE_MAVLINK = 14
EK3_YAW_NONE, EK3_YAW_COMPASS, EK3_YAW_GPS, EK3_YAW_GPS_COMPASS = 0, 1, 2, 3

# each: the names to ask (newest first; the first answered counts)
ARDUPILOT_PARAMS = (("GPS1_TYPE", "GPS_TYPE"), ("EK3_SRC1_YAW",), ("GPS1_DELAY_MS", "GPS_DELAY_MS"))
PX4_PARAMS = (("MAV_USEHILGPS",), ("EKF2_AGP0_ID",))


def decode_value(value: float, param_type: int, bytewise: bool) -> float:
    """A PARAM_VALUE's number: C-cast (the float is the value) or, for PX4's integers,
    byte-wise (the float's four bytes are the integer's)."""
    if bytewise and param_type in INTEGER_PARAM_TYPES:
        raw = struct.pack("<f", value)
        signed = param_type in (2, 4, 6, 8)  # INT8, INT16, INT32, INT64
        return float(int.from_bytes(raw, "little", signed=signed))
    return float(value)


@dataclass
class _LinkCheck:
    target: tuple[int, int]
    started_ns: int
    next_ns: int
    attempts: int = 0
    values: dict[str, float] = field(default_factory=dict)
    done: bool = False


class AutopilotCheck:
    """The read-and-judge of the module doc, per link (``key``)."""

    def __init__(self, profile: str, *, aux_global_position_id: int = 0) -> None:
        self.profile = profile
        self.groups = {"ardupilot": ARDUPILOT_PARAMS, "px4": PX4_PARAMS}.get(profile, ())
        self.aux_id = int(aux_global_position_id)
        self.bytewise = profile == "px4"
        self._links: dict[object, _LinkCheck] = {}
        self.findings: list[str] = []  # every mismatch announced, in order

    @property
    def enabled(self) -> bool:
        return bool(self.groups)

    def start(self, key, target: tuple[int, int], t_ns: int) -> None:
        """An autopilot ``target`` = (system, component) was heard on link ``key``."""
        if self.enabled and key not in self._links:
            self._links[key] = _LinkCheck(target, t_ns, t_ns)

    def next_poll_ns(self) -> int | None:
        """When ``poll`` next has something to do on any link (None: nothing pending)."""
        due = [lc.next_ns for lc in self._links.values() if not lc.done]
        return min(due) if due else None

    def _missing(self, lc: _LinkCheck) -> list[str]:
        return [n for g in self.groups if not any(x in lc.values for x in g) for n in g]

    def poll(self, key, t_ns: int, lag_ms: int) -> tuple[list[tuple[str, dict]], list[tuple[str, int]]]:
        """(PARAM_REQUEST_READ messages to send on ``key`` now, the mismatches found when
        the last attempt went unanswered: judged on what was read)."""
        lc = self._links.get(key)
        if lc is None or lc.done or t_ns < lc.next_ns:
            return [], []
        if lc.attempts >= ATTEMPTS:
            return [], self._judge(lc, lag_ms)
        lc.attempts += 1
        lc.next_ns = t_ns + int(RETRY_S * 1e9)
        return [("PARAM_REQUEST_READ", {"target_system": lc.target[0], "target_component": lc.target[1],
                                        "param_id": name, "param_index": -1})
                for name in self._missing(lc)], []

    def on_param_value(self, key, msg, lag_ms: int) -> list[tuple[str, int]]:
        """A PARAM_VALUE heard on ``key``: the mismatches it completes, as (text, severity)
        STATUSTEXTs, once all are read (or asked ``ATTEMPTS`` times)."""
        lc = self._links.get(key)
        if lc is None or lc.done or (msg.get_srcSystem(), msg.get_srcComponent()) != lc.target:
            return []
        name = decode_param_id(msg.param_id)
        if not any(name in g for g in self.groups):
            return []
        lc.values[name] = decode_value(float(msg.param_value), int(msg.param_type), self.bytewise)
        if self._missing(lc):
            return []
        return self._judge(lc, lag_ms)

    def _first(self, lc: _LinkCheck, group: tuple[str, ...]) -> tuple[str, float] | None:
        for n in group:
            if n in lc.values:
                return n, lc.values[n]
        return None

    def _judge(self, lc: _LinkCheck, lag_ms: int) -> list[tuple[str, int]]:
        lc.done = True
        out: list[tuple[str, int]] = []
        if self.profile == "ardupilot":
            gps_type, yaw, delay = (self._first(lc, g) for g in ARDUPILOT_PARAMS)
            if gps_type is not None and int(gps_type[1]) != GPS_TYPE_MAVLINK:
                out.append((f"{gps_type[0]}={int(gps_type[1])}: set {GPS_TYPE_MAVLINK} to use GPS_INPUT",
                            MAV_SEVERITY_WARNING))
            if yaw is not None and int(yaw[1]) in (EK3_YAW_GPS, EK3_YAW_GPS_COMPASS):
                out.append((f"EK3_SRC1_YAW={int(yaw[1])}: no yaw at rest: use 1 (compass)",
                            MAV_SEVERITY_NOTICE))
            elif yaw is not None and int(yaw[1]) == EK3_YAW_NONE:
                out.append(("EK3_SRC1_YAW=0: EKF3 has no yaw source", MAV_SEVERITY_WARNING))
            if delay is not None:
                d = int(delay[1])
                if d == 0:
                    out.append((f"{delay[0]}=0 (EKF3 assumes {ARDUPILOT_DEFAULT_MAV_GPS_LAG_MS} ms): "
                                f"set {lag_ms}", MAV_SEVERITY_WARNING))
                elif abs(d - lag_ms) > DELAY_TOLERANCE_MS:
                    out.append((f"{delay[0]}={d} (GPS_INPUT is {lag_ms} ms old): set {lag_ms}",
                                MAV_SEVERITY_WARNING))
        elif self.profile == "px4":
            hil, agp = (self._first(lc, g) for g in PX4_PARAMS)
            hil_on = hil is not None and int(hil[1]) == 1
            agp_on = agp is not None and self.aux_id >= 1 and int(agp[1]) == self.aux_id
            if hil is not None and not hil_on and not agp_on:
                out.append(("PX4 uses none: set MAV_USEHILGPS=1" if agp is None or self.aux_id < 1
                            else f"PX4 uses none: EKF2_AGP0_ID={self.aux_id}", MAV_SEVERITY_WARNING))
        self.findings += [t for t, _ in out]
        return out
