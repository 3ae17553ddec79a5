"""Scheduled faults on the simulated vehicle, for the fault-injection suite and demos.

A fault spec is ``KIND@START[+DURATION]`` (seconds from the vehicle's start), e.g.
``gps_unplug@12+3`` (the USB receiver vanishes at 12 s and comes back 3 s later) or
``i2c_eio@10`` (a burst of I2C errors at 10 s). A fault that lasts (every kind but the
one-off bursts ``gps_garbage``, ``i2c_eio`` and the navigator hooks) lasts
``DEFAULT_FAULT_DURATION_S`` (5 s) when the spec gives no ``+DURATION``. Each fault acts
through the hooks the simulated devices already have, so the daemon meets it through its
real drivers.

``mag_hard_iron@START+DUR``: the magnetometer reads an extra hard-iron offset
(``MAG_FAULT_HARD_IRON_UT``) that no calibration removed: its heading is wrong by an
amount that depends on the heading, while |m| and the dip change less than a
disturbance test notices at many headings.

``yaw_error_90@T``, ``yaw_error_180@T``: a test hook on the navigator, not the vehicle:
the daemon rotates the navigator's attitude about the vertical by 90 or 180 degrees
(its covariance untouched: a corrupted state the filter does not know about), to test
that every estimate recovers from its own wrong state (``NAV_FAULTS``).

``imu_crash@START+DUR``: every I2C transaction raises an exception no driver expects
(``SimulatedDriverBug``): the IMU thread dies as from a bug, and the daemon's source
supervisor restarts it (given up after repeated crashes: the watchdog stops).

``disk_stall@START+DUR``: a hook on the daemon, not the vehicle: the log's file writes
block for DUR seconds in its writer thread, as a slow SD card's do (``companion.sink``;
the daemon sets ``FaultScript.disk_stall``). Navigation and MAVLink must not notice; the
log drops what its queue cannot hold and says so.

``mag_magnet@START+DUR:UT``: a magnet of UT microtesla fixed to the body (a phone, a
tool, a motor's field) appears at START and goes after DUR: an extra field along
``MAG_MAGNET_DIR_AK`` in the AK8975's axes, which turns with the body. Default
strength ``MAG_MAGNET_DEFAULT_UT``. At the static scenario's heading (north, level) the
direction is horizontal and perpendicular to the field's horizontal part: the heading
turns by ``atan(UT / 22 uT)`` (12.8 deg for 5 uT) while the norm and dip change least
(0.5 % and 0.6 deg for 5 uT), the hardest case for a norm and dip test.

``mag_structure@START+DUR:UT``: an earth-fixed disturbance the vehicle passes (a steel
structure, a parked car): an extra field of peak UT microtesla, fixed in NED along
``MAG_STRUCTURE_DIR_NED`` (east: perpendicular to magnetic north), rising and falling as
``sin^2(pi (t - START) / DUR)`` over the pass. It does not turn with the body.

``gps_baud@START+DUR``: the receiver's UART is reconfigured from its rate to another
(``GPS_BAUD_FAULT_TO``: 9600 -> 38400; a receiver already at 38400 goes to 9600) and back
at the end. A reader at a fixed rate sees framing garbage meanwhile; one in auto-baud mode
(``gps.baudrate = 0``) detects the new rate, and the old one again after the undo.
"""

from __future__ import annotations

import errno
import os
import re
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

NS_PER_S = 1_000_000_000
DEFAULT_FAULT_DURATION_S = 5.0  # a lasting fault given as KIND@START, without +DURATION
I2C_ERROR_BURST = 20  # bus transactions that fail in one i2c_eio burst (a glitch, not a dead bus)
GPS_GARBAGE_BYTES = 4096  # random bytes in one gps_garbage burst
GPS_JUMP_NORTH_M = 100.0  # offset of a gps_jump
GPS_BAUD_FAULT_TO = 38400  # the rate a gps_baud fault switches the receiver to
GPS_BAUD_FAULT_ALT = 9600  # ... when the receiver already runs at GPS_BAUD_FAULT_TO
# 18 uT along the AK8975 x axis (40 % of the simulated 47 uT field, 80 % of its 22 uT
# horizontal part): heading errors up to ~55 deg, |m| within +-40 %
MAG_FAULT_HARD_IRON_UT = (18.0, 0.0, 0.0)
MAG_MAGNET_DIR_AK = (1.0, 0.0, 0.0)  # AK8975 x = the sensor y = the body's left at chip_up_x_forward
MAG_MAGNET_DEFAULT_UT = 20.0
MAG_STRUCTURE_DIR_NED = (0.0, 1.0, 0.0)  # east
MAG_STRUCTURE_DEFAULT_UT = 20.0
# navigator faults (a test hook, applied by the daemon): kind -> yaw rotation, degrees
NAV_FAULTS = {"yaw_error_90": 90.0, "yaw_error_180": 180.0}


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float = 0.0
    value: float | None = None  # KIND@START+DUR:VALUE (the kinds that take one: VALUED_FAULTS)


def _baud_switch(gps) -> tuple[Callable[[], None], Callable[[], None]]:
    """(apply, undo) of a gps_baud fault: to the other rate, then back to the one before."""
    before: list = []

    def apply() -> None:
        before.append(gps.baud)
        gps.set_baud(GPS_BAUD_FAULT_ALT if gps.baud == GPS_BAUD_FAULT_TO else GPS_BAUD_FAULT_TO)

    def undo() -> None:
        if before:
            gps.set_baud(before.pop())

    return apply, undo


def _magnet(bus, strength_ut: float) -> tuple[Callable[[], None], Callable[[], None]]:
    d = np.asarray(MAG_MAGNET_DIR_AK, float)
    d = d / np.linalg.norm(d) * strength_ut
    return (lambda: _set_mag_offset(bus, d)), (lambda: _set_mag_offset(bus, (0.0, 0.0, 0.0)))


def _structure(bus, f: "Fault") -> tuple[Callable[[], None], Callable[[], None]]:
    peak = f.value if f.value is not None else MAG_STRUCTURE_DEFAULT_UT
    d = np.asarray(MAG_STRUCTURE_DIR_NED, float)
    d = d / np.linalg.norm(d) * peak

    def field(t_s: float) -> np.ndarray:
        x = (t_s - f.start_s) / f.duration_s
        return d * (np.sin(np.pi * x) ** 2 if 0.0 <= x <= 1.0 else 0.0)

    def set_(fn) -> None:
        if bus.mag is not None:
            bus.mag.fault_earth_field_ned_ut = fn

    return (lambda: set_(field)), (lambda: set_(None))


def _faults(vehicle, f: "Fault | None" = None) -> dict[str, tuple[Callable[[], None], Callable[[], None] | None]]:
    """kind -> (apply, undo). ``undo`` runs after DURATION (None: a one-off). ``f``: the
    fault being built (its ``value`` for the kinds that take one)."""
    gps, bus = vehicle.gps, vehicle.i2c_bus
    value = None if f is None else f.value
    valued = {}
    if f is not None and f.kind == "mag_magnet":
        valued["mag_magnet"] = _magnet(bus, value if value is not None else MAG_MAGNET_DEFAULT_UT)
    if f is not None and f.kind == "mag_structure":
        valued["mag_structure"] = _structure(bus, f)
    return {**valued,
        "gps_unplug": (gps.close_port, gps.reopen_port),
        "gps_garbage": (lambda: gps.inject_bytes(os.urandom(GPS_GARBAGE_BYTES)), None),
        "gps_freeze": (lambda: gps.set_frozen(True), lambda: gps.set_frozen(False)),
        "gps_jump": (lambda: gps.set_jump_m(GPS_JUMP_NORTH_M, 0.0), lambda: gps.set_jump_m(0.0, 0.0)),
        "gps_baud": _baud_switch(gps),
        "i2c_eio": (lambda: bus.inject_errors(I2C_ERROR_BURST, errno.EIO), None),
        "imu_unresponsive": (lambda: bus.set_unresponsive(True), lambda: bus.set_unresponsive(False)),
        "imu_saturate": (lambda: bus.force_saturation(True), lambda: bus.force_saturation(False)),
        "imu_crash": (lambda: bus.set_crashing(True), lambda: bus.set_crashing(False)),
        "mag_hard_iron": (lambda: _set_mag_offset(bus, MAG_FAULT_HARD_IRON_UT),
                          lambda: _set_mag_offset(bus, (0.0, 0.0, 0.0))),
    }


def _set_mag_offset(bus, offset_ut) -> None:
    if bus.mag is not None:
        bus.mag.fault_hard_iron_ut = np.asarray(offset_ut, dtype=float)


DAEMON_FAULTS = ("disk_stall",)  # hooks on the daemon itself, given the duration
VALUED_FAULTS = ("mag_magnet", "mag_structure")  # take KIND@START+DUR:VALUE (uT)
FAULT_KINDS = ("gps_unplug", "gps_garbage", "gps_freeze", "gps_jump", "gps_baud", "i2c_eio",
               "imu_unresponsive", "imu_saturate", "mag_hard_iron", *VALUED_FAULTS, "imu_crash",
               *NAV_FAULTS, *DAEMON_FAULTS)
_SPEC = re.compile(r"^(?P<kind>[a-z0-9_]+)@(?P<start>\d+(\.\d+)?)(\+(?P<dur>\d+(\.\d+)?))?"
                   r"(:(?P<value>\d+(\.\d+)?))?$")


def parse_fault(spec: str) -> Fault:
    """``KIND@START[+DURATION]`` -> Fault; ValueError naming the problem."""
    m = _SPEC.match(spec.strip())
    if m is None:
        raise ValueError(f"fault {spec!r}: expected KIND@START[+DURATION][:VALUE] (seconds, uT)")
    kind = m.group("kind")
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {spec!r}: unknown kind {kind!r} (known: {', '.join(FAULT_KINDS)})")
    dur = m.group("dur")
    if dur is not None and float(dur) <= 0.0:
        raise ValueError(f"fault {spec!r}: the duration must be > 0 s")
    value = m.group("value")
    if value is not None and kind not in VALUED_FAULTS:
        raise ValueError(f"fault {spec!r}: {kind} takes no :VALUE (only {', '.join(VALUED_FAULTS)})")
    return Fault(kind, float(m.group("start")),
                 DEFAULT_FAULT_DURATION_S if dur is None else float(dur),
                 None if value is None else float(value))


class FaultScript:
    """Applies faults at their times on the vehicle's clock, from one background thread."""

    def __init__(self, vehicle, faults: list[Fault], sleep: Callable[[float], None] | None = None,
                 nav_fault: Callable[[str], None] | None = None,
                 disk_stall: Callable[[float], None] | None = None):
        """``nav_fault(kind)`` applies a ``NAV_FAULTS`` kind, ``disk_stall(seconds)`` a
        ``disk_stall`` (the daemon's hooks; set them before ``start``, or faults of those
        kinds are skipped)."""
        self.vehicle = vehicle
        self.nav_fault = nav_fault
        self.disk_stall = disk_stall
        self.applied: list[tuple[str, str]] = []  # (kind, "apply"|"undo") in order
        steps = []
        for f in faults:
            actions = _faults(vehicle, f)
            if f.kind in NAV_FAULTS:
                steps.append((f.start_s, f.kind, "apply", lambda k=f.kind: self._nav(k)))
                continue
            if f.kind == "disk_stall":  # one call: the hook blocks the writes for DUR
                steps.append((f.start_s, f.kind, "apply",
                              lambda d=f.duration_s: self._disk_stall(d)))
                continue
            apply, undo = actions[f.kind]
            steps.append((f.start_s, f.kind, "apply", apply))
            if undo is not None:
                steps.append((f.start_s + f.duration_s, f.kind, "undo", undo))
        self._steps = sorted(steps, key=lambda s: s[0])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _nav(self, kind: str) -> None:
        if self.nav_fault is not None:
            self.nav_fault(kind)

    def _disk_stall(self, seconds: float) -> None:
        if self.disk_stall is not None:
            self.disk_stall(seconds)

    def start(self) -> None:
        if self._steps:
            self._thread = threading.Thread(target=self._run, name="sim-faults", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        v = self.vehicle
        for at_s, kind, what, action in self._steps:
            due_ns = v.t0_ns + int(at_s * NS_PER_S)
            while not self._stop.is_set():
                wait = (due_ns - v.clock_ns()) / NS_PER_S
                if wait <= 0:
                    break
                self._stop.wait(min(wait, 0.1))
            if self._stop.is_set():
                return
            action()
            self.applied.append((kind, what))
