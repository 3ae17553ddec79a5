"""The MAVLink parameter microservice of component 191 (https://mavlink.io/en/services/parameter.html).

``ParamServer`` answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name, or by index when
``param_index`` >= 0) and PARAM_SET addressed to this component, each with PARAM_VALUE
carrying ``param_count`` and ``param_index``, so a ground station knows when it has them
all and re-reads the indices it missed. It holds no values: a ``ParamProvider`` (the
daemon's ``companion.params.ParamTable``) lists them, validates and applies a set, and
keeps it. Pure protocol: no I/O, no clock; replies are returned as ``(name, fields)``.

Rules from the spec, and where a choice was needed:

- **Encoding.** Values travel as the float ``param_value``; integer types are C-cast
  (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST``: the integer's value as a float, as
  ArduPilot and MAVProxy do, not PX4's byte-wise copy). Every integer here is below 2**24,
  so the float holds it exactly. ``AUTOPILOT_VERSION`` (on MAV_CMD_REQUEST_MESSAGE) says so.
- **A refused set** is answered with PARAM_VALUE carrying the value still in force (the
  spec: "the component should respond with PARAM_VALUE containing the current value"),
  and the reason goes out as a STATUSTEXT (returned by the provider).
- **Unknown name or index:** no PARAM_VALUE ("there is no formal way for the drone to
  signal when an invalid parameter is requested"; ArduPilot and MAVSDK stay silent, and
  PARAM_ERROR is still work in progress); a set of an unknown name also gets a
  STATUSTEXT. Counted (``unknown``).
- **Targets:** a list or read request to this component or to all components
  (target_component 0: "all components must respond to parameter request messages
  addressed to their ID or the ID MAV_COMP_ID_ALL"); a set only to this component.
- **Index in the reply to a set:** the parameter's real index (MAVSDK does; ArduPilot
  sends 65535, which MAVProxy also accepts).
- **A list** is streamed ``LIST_PER_TICK`` values per tick (a serial link to the
  autopilot is shared with its own traffic); a second request restarts it.
- **Modes** per endpoint: ``"read-write"``, ``"read-only"`` (a set is refused, with the
  current value and a STATUSTEXT) and ``"off"`` (nothing is answered: the component does
  not offer the service there).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
INTEGER_PARAM_TYPES = frozenset({1, 2, 3, 4, 5, 6, 7, 8})  # UINT8 .. INT64
PARAM_ID_MAX_CHARS = 16  # PARAM_VALUE.param_id is char[16] (no terminator at 16)
C_CAST_EXACT_MAX = 2 ** 24  # integers up to this are exact as float32 (C-cast encoding)
LIST_PER_TICK = 8  # PARAM_VALUE per endpoint per bridge tick while a list is streamed
PARAM_MODES = ("off", "read-only", "read-write")
PARAM_MESSAGES = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})
MAV_COMP_ID_ALL = 0


@dataclass(frozen=True)
class SetOutcome:
    """What a PARAM_SET came to: ``accepted``; ``value`` (now in force or stored for the
    next start) is echoed in PARAM_VALUE either way; ``text``: a STATUSTEXT for the ground
    station (a refusal's reason, or "takes effect after a restart"), with ``severity``."""

    accepted: bool
    value: float
    text: str | None = None
    severity: int = 6  # MAV_SEVERITY_INFO


class ParamProvider(Protocol):
    def names(self) -> list[str]: ...  # in index order (stable for the run)
    def value(self, name: str) -> float: ...
    def mav_type(self, name: str) -> int: ...
    def set(self, name: str, value: float, mav_type: int) -> SetOutcome: ...


def param_value_fields(name: str, value: float, mav_type: int, count: int, index: int) -> dict:
    """PARAM_VALUE's fields (C-cast: an integer type's value is its float)."""
    return {"param_id": name, "param_value": float(value), "param_type": int(mav_type),
            "param_count": int(count), "param_index": int(index)}


def decode_param_id(raw) -> str:
    """PARAM_*.param_id as pymavlink gives it (str, or bytes when it is not valid text),
    up to the first NUL."""
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\0", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\0", 1)[0]


class ParamServer:
    """PARAM_* handling for one component (module doc). ``handle`` takes one incoming
    message and returns the replies for the endpoint it came on, plus texts for the ground
    station; ``pending(key)`` the next part of a list being streamed on that endpoint."""

    def __init__(self, provider: ParamProvider) -> None:
        self.provider = provider
        self._names = list(provider.names())
        self._index = {n: i for i, n in enumerate(self._names)}
        for n in self._names:
            if not 0 < len(n) <= PARAM_ID_MAX_CHARS:
                raise ValueError(f"parameter name {n!r}: 1..{PARAM_ID_MAX_CHARS} characters")
        self._streams: dict[object, int] = {}  # endpoint key -> next index to send
        self.stats: Counter[str] = Counter()  # list, read, set_accepted, set_refused, unknown

    @property
    def count(self) -> int:
        return len(self._names)

    @property
    def streaming(self) -> bool:
        """A list is being streamed on some link (more values due at the next tick)."""
        return bool(self._streams)

    @staticmethod
    def _for_us(msg, own: tuple[int, int], *, allow_all: bool) -> bool:
        ts, tc = int(msg.target_system), int(msg.target_component)
        return ts == own[0] and (tc == own[1] or (allow_all and tc == MAV_COMP_ID_ALL))

    def _value(self, i: int) -> tuple[str, dict]:
        name = self._names[i]
        p = self.provider
        return "PARAM_VALUE", param_value_fields(name, p.value(name), p.mav_type(name),
                                                 self.count, i)

    def handle(self, key, msg, mode: str, own: tuple[int, int]
               ) -> tuple[list[tuple[str, dict]], list[tuple[str, int]]]:
        """(replies for endpoint ``key``, STATUSTEXTs (text, severity)) for ``msg``, to the
        component ``own`` = (system id, component id); both empty for a message that is
        not a parameter request to it."""
        name = msg.get_type()
        if mode == "off" or name not in PARAM_MESSAGES:
            return [], []
        if name == "PARAM_REQUEST_LIST":
            if not self._for_us(msg, own, allow_all=True):
                return [], []
            self.stats["list"] += 1
            self._streams[key] = 0
            return self.pending(key), []
        if not self._for_us(msg, own, allow_all=name == "PARAM_REQUEST_READ"):
            return [], []
        if name == "PARAM_REQUEST_READ":
            i = int(msg.param_index)
            if i < 0:
                i = self._index.get(decode_param_id(msg.param_id), -1)
            if not 0 <= i < self.count:
                self.stats["unknown"] += 1
                return [], []
            self.stats["read"] += 1
            return [self._value(i)], []
        # PARAM_SET
        pid = decode_param_id(msg.param_id)
        i = self._index.get(pid)
        if i is None:
            self.stats["unknown"] += 1
            return [], [(f"no parameter {pid}", 4)]
        if mode != "read-write":
            self.stats["set_refused"] += 1
            return [self._value(i)], [(f"{pid} not set: parameters are read-only on this link", 4)]
        value = float(msg.param_value)
        if not math.isfinite(value):
            outcome = SetOutcome(False, self.provider.value(pid), f"{pid} not set: not a number", 4)
        else:
            outcome = self.provider.set(pid, value, int(msg.param_type))
        self.stats["set_accepted" if outcome.accepted else "set_refused"] += 1
        reply = param_value_fields(pid, outcome.value, self.provider.mav_type(pid), self.count, i)
        texts = [(outcome.text, outcome.severity)] if outcome.text else []
        return [("PARAM_VALUE", reply)], texts

    def pending(self, key) -> list[tuple[str, dict]]:
        """The next ``LIST_PER_TICK`` values of a list being streamed on ``key``."""
        start = self._streams.get(key)
        if start is None:
            return []
        stop = min(self.count, start + LIST_PER_TICK)
        if stop >= self.count:
            del self._streams[key]
        else:
            self._streams[key] = stop
        return [self._value(i) for i in range(start, stop)]
