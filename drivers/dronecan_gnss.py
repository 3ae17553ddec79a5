"""GNSS fixes from a DroneCAN receiver: ``uavcan.equipment.gnss.Fix2`` (+ ``Auxiliary``).

The only module that imports ``dronecan`` (PyPI 1.0.27, over python-can >= 4.3). The node
is passive (anonymous) unless a ``node_id`` is given; it only listens.

dronecan 1.0.27 with python-can 4.x has two defects, both worked around in ONE place,
:func:`open_dronecan_node` (which every node of this project is made with, the tests' too):
its ``PythonCAN`` driver passes ``Bus.recv`` a timeout in milliseconds (python-can wants
seconds: a 0.1 s spin would block 100 s), and calls ``Bus.flush_tx_buffer()`` after every
send, which raises ``NotImplementedError`` on the ``virtual`` and ``socketcan`` buses (so
every send is reported failed). :class:`_DronecanBusAdapter` wraps the driver's python-can
bus: recv timeout / 1000, flush's NotImplementedError ignored; it also records a receive
error, because dronecan swallows (logs) those, so :meth:`DroneCanGnssSource.poll` can
report a dead bus and ``run()`` can reopen it.

Fix2 -> ``GpsFix``:
- status 0 no fix, 1 time only -> NO_FIX; 2 -> FIX_2D; 3 -> FIX_3D, refined by ``mode``
  (only for 3D fixes, as MAVLink's types are 3D): DGPS -> DGPS, RTK + sub_mode
  RTK_FLOAT(0) / RTK_FIXED(1) -> RTK_FLOAT / RTK_FIXED, PPP -> PPP.
- latitude/longitude_deg_1e8 -> deg; height_msl_mm -> alt_msl_m; geoid_sep_m =
  (height_ellipsoid_mm - height_msl_mm) / 1000; ned_velocity (m/s, NaN -> None) ->
  vel_ned_m_s, speed = hypot(vn, ve), course = atan2(ve, vn) (None below
  ``COURSE_MIN_SPEED_M_S``, where it is noise); sats_used.
- covariance (UAVCAN convention: 0 elements unknown, 1 all diagonal, 6 the diagonal, 36
  the row-major 6x6; order pos N E D, vel N E D; m^2, (m/s)^2): h_acc_m = sqrt(var_N +
  var_E) (1-sigma radial, like ``drivers.gps_nmea``'s hypot(stdLat, stdLon); note that
  ArduPilot's AP_Periph sends var_N = var_E = hAcc^2, which gives sqrt(2) hAcc here),
  v_acc_m = sqrt(var_D), s_acc_m_s = sqrt(mean of the velocity variances) (ArduPilot's
  formula, recovering the sender's sAcc). NaN elements -> None.
- gnss_timestamp (usec since 1970 in ``gnss_time_standard``) -> time_utc: UTC as is;
  GPS - (num_leap_seconds - 9) s; TAI - (num_leap_seconds + 10) s; num_leap_seconds
  unknown (0): the current 18 s GPS-UTC (``drivers.gps_time``); NONE or 0 -> None.
- Auxiliary: hdop, vdop (NaN -> None); the latest Auxiliary from the same node no older
  than ``AUX_MAX_AGE_S`` is used. ``satellites`` is Fix2's sats_used.

``t_mono_ns`` is our injected clock read when the transfer's last frame has been handled
(dronecan's frame stamps use time.monotonic, not the injected clock).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import warnings
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from typing import Callable

import dronecan
from dronecan.driver.python_can import PythonCAN

from drivers.errors import DeviceNotFound
from drivers.gps_time import GPS_UTC_LEAP_S
from drivers.plausible import FixGate
from drivers.samples import GpsFix, GpsFixType
from drivers.source import run_source

DEFAULT_BITRATE = 1_000_000  # DroneCAN's usual 1 Mbit/s
SPIN_TIMEOUT_S = 0.05
AUX_MAX_AGE_S = 2.0
COURSE_MIN_SPEED_M_S = 0.05
NS_PER_S = 1_000_000_000
MS_PER_S = 1000.0
DEG_1E8 = 1e8
MM_PER_M = 1000.0
UNIX_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
GPS_MINUS_UTC_FROM_LEAP = -9  # UTC = GPS - num_leap_seconds + 9 (Fix2.uavcan)
TAI_MINUS_UTC_FROM_LEAP = 10  # UTC = TAI - num_leap_seconds - 10
GPS_TAI_OFFSET_S = 19  # GPS = TAI - 19

STATUS_NO_FIX, STATUS_TIME_ONLY, STATUS_2D_FIX, STATUS_3D_FIX = 0, 1, 2, 3
MODE_SINGLE, MODE_DGPS, MODE_RTK, MODE_PPP = 0, 1, 2, 3
SUB_MODE_RTK_FLOAT, SUB_MODE_RTK_FIXED = 0, 1
TIME_NONE, TIME_TAI, TIME_UTC, TIME_GPS = 0, 1, 2, 3
COV_DIAG_6 = (0, 7, 14, 21, 28, 35)  # diagonal of a row-major 6x6

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# The one place where dronecan 1.0.27 + python-can 4.x is made to work


class _DronecanBusAdapter:
    """Wraps the python-can bus inside dronecan's ``PythonCAN`` driver (see module doc)."""

    def __init__(self, bus):
        self._bus = bus
        self.rx_error: BaseException | None = None

    def recv(self, timeout=None):
        # dronecan: ``timeout = -1 if None else timeout * 1000``
        t = None if timeout is None or timeout < 0 else timeout / MS_PER_S
        try:
            return self._bus.recv(timeout=t)
        except Exception as exc:  # dronecan would only log it: remember for poll()
            self.rx_error = exc
            raise

    def flush_tx_buffer(self):
        try:
            self._bus.flush_tx_buffer()
        except NotImplementedError:
            pass  # virtual and socketcan buses have nothing to flush

    def __getattr__(self, name):
        return getattr(self._bus, name)


def open_dronecan_node(channel: str, interface: str = "socketcan", node_id: int | None = None,
                       bitrate: int = DEFAULT_BITRATE, **node_kwargs):
    """A ``dronecan.node.Node`` on python-can ``interface``/``channel`` with the two
    workarounds applied. Returns (node, adapter). Raises whatever python-can raises."""
    with warnings.catch_warnings():  # dronecan passes python-can's deprecated ``bustype``
        warnings.filterwarnings("ignore", message=".*'bustype' argument is deprecated",
                                category=DeprecationWarning)
        driver = PythonCAN(channel, bustype=interface, bitrate=bitrate)
    adapter = _DronecanBusAdapter(driver._bus)
    driver._bus = adapter  # the writer thread and receive() look the attribute up per call
    try:
        node = dronecan.node.Node(driver, node_id=node_id, **node_kwargs)
    except Exception:
        driver.close()
        raise
    return node, adapter


# ---------------------------------------------------------------------------------------
# Pure decoding


def _finite(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def fix2_fix_type(status: int, mode: int, sub_mode: int) -> GpsFixType:
    if status == STATUS_2D_FIX:
        return GpsFixType.FIX_2D
    if status != STATUS_3D_FIX:
        return GpsFixType.NO_FIX
    if mode == MODE_DGPS:
        return GpsFixType.DGPS
    if mode == MODE_RTK:
        return GpsFixType.RTK_FIXED if sub_mode == SUB_MODE_RTK_FIXED else GpsFixType.RTK_FLOAT
    if mode == MODE_PPP:
        return GpsFixType.PPP
    return GpsFixType.FIX_3D


def gnss_time_to_utc(usec: int, standard: int, num_leap_seconds: int) -> datetime | None:
    """Fix2 ``gnss_timestamp.usec`` in ``gnss_time_standard`` -> UTC (None if unknown)."""
    if not usec or standard == TIME_NONE:
        return None
    if standard == TIME_UTC:
        offset_s = 0
    elif standard == TIME_GPS:
        offset_s = num_leap_seconds + GPS_MINUS_UTC_FROM_LEAP if num_leap_seconds else GPS_UTC_LEAP_S
    elif standard == TIME_TAI:
        offset_s = (num_leap_seconds + TAI_MINUS_UTC_FROM_LEAP if num_leap_seconds
                    else GPS_UTC_LEAP_S + GPS_TAI_OFFSET_S)
    else:
        return None
    return UNIX_EPOCH + timedelta(microseconds=int(usec) - offset_s * 1_000_000)


def covariance_diagonal(cov) -> list[float | None] | None:
    """UAVCAN covariance array -> the 6 diagonal variances (None: NaN), or None if absent."""
    c = [_finite(x) for x in cov]
    if len(c) == 1:
        return c * 6
    if len(c) == 6:
        return c
    if len(c) == 36:
        return [c[i] for i in COV_DIAG_6]
    return None


def _sqrt(v: float | None) -> float | None:
    return None if v is None or v < 0 else math.sqrt(v)


def fix2_to_gps_fix(msg, t_mono_ns: int, aux=None, source: str = "dronecan") -> GpsFix:
    """A ``uavcan.equipment.gnss.Fix2`` (any object with its fields) -> ``GpsFix``. Pure."""
    fix_type = fix2_fix_type(int(msg.status), int(msg.mode), int(msg.sub_mode))
    vel = [_finite(v) for v in msg.ned_velocity]
    vn, ve, vd = (vel + [None, None, None])[:3]
    vel_ned = (vn, ve, vd) if vn is not None and ve is not None else None
    speed = math.hypot(vn, ve) if vel_ned else None
    course = None
    if speed is not None and speed >= COURSE_MIN_SPEED_M_S:
        course = math.degrees(math.atan2(ve, vn)) % 360.0
    h_acc = v_acc = s_acc = None
    diag = covariance_diagonal(msg.covariance)
    if diag is not None:
        if diag[0] is not None and diag[1] is not None:
            h_acc = _sqrt(diag[0] + diag[1])
        v_acc = _sqrt(diag[2])
        if None not in diag[3:6]:
            s_acc = _sqrt(sum(diag[3:6]) / 3.0)
    has_pos = int(msg.status) >= STATUS_2D_FIX
    h_msl, h_ell = int(msg.height_msl_mm), int(msg.height_ellipsoid_mm)
    return GpsFix(
        t_mono_ns=t_mono_ns,
        time_utc=gnss_time_to_utc(int(msg.gnss_timestamp.usec), int(msg.gnss_time_standard),
                                  int(msg.num_leap_seconds)),
        fix_type=fix_type,
        lat_deg=int(msg.latitude_deg_1e8) / DEG_1E8 if has_pos else None,
        lon_deg=int(msg.longitude_deg_1e8) / DEG_1E8 if has_pos else None,
        alt_msl_m=h_msl / MM_PER_M if int(msg.status) == STATUS_3D_FIX else None,
        geoid_sep_m=(h_ell - h_msl) / MM_PER_M if int(msg.status) == STATUS_3D_FIX else None,
        vel_ned_m_s=vel_ned if has_pos else None,
        speed_m_s=speed if has_pos else None,
        course_deg=course if has_pos else None,
        satellites=int(msg.sats_used),
        hdop=_finite(aux.hdop) if aux is not None else None,
        vdop=_finite(aux.vdop) if aux is not None else None,
        h_acc_m=h_acc,
        v_acc_m=v_acc,
        s_acc_m_s=s_acc,
        source=source,
    )


# ---------------------------------------------------------------------------------------
# The source


@dataclass
class DroneCanStats:
    opens: int = 0
    open_failures: int = 0
    bus_errors: int = 0  # receive errors: the bus was closed and reopened
    fix2: int = 0
    auxiliary: int = 0
    decode_errors: int = 0
    ignored_nodes: int = 0  # transfers from a node other than ``source_node_id``
    fixes: int = 0


class DroneCanGnssSource:
    """Listen on a CAN bus for Fix2 (+ Auxiliary) and emit ``GpsFix`` objects."""

    def __init__(self, bus_channel: str, interface: str = "socketcan", node_id: int | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, bitrate: int = DEFAULT_BITRATE,
                 source_node_id: int | None = None, spin_timeout_s: float = SPIN_TIMEOUT_S,
                 latency_s: float = 0.0):
        """``interface``: python-can interface ("socketcan", "virtual", ...). ``node_id``:
        None for a passive listener. ``source_node_id``: accept only this GNSS node."""
        if node_id is not None and not 1 <= node_id <= 127:
            raise ValueError("node_id must be None (passive) or 1..127")
        self.bus_channel, self.interface, self.node_id = bus_channel, interface, node_id
        self.clock_ns = clock_ns
        self.bitrate = bitrate
        self.source_node_id = source_node_id
        self.spin_timeout_s = spin_timeout_s
        self.stats = DroneCanStats()
        self.gate = FixGate()
        self._latency_s = float(latency_s)
        self._polls = 0
        self._node = None
        self._adapter: _DronecanBusAdapter | None = None
        self._pending: list[GpsFix] = []
        self._aux: dict[int, tuple[int, object]] = {}  # node id -> (t_ns, Auxiliary)

    @property
    def is_open(self) -> bool:
        return self._node is not None

    def open(self) -> None:
        """Open the bus. Raises ``DeviceNotFound`` when python-can cannot open it."""
        self.close()
        try:
            node, adapter = open_dronecan_node(self.bus_channel, self.interface, self.node_id,
                                               self.bitrate)
        except Exception as exc:  # python-can raises CanError, OSError, ValueError, ...
            self.stats.open_failures += 1
            raise DeviceNotFound(
                f"cannot open CAN {self.interface}:{self.bus_channel}: {exc}") from exc
        gnss = dronecan.uavcan.equipment.gnss
        node.add_handler(gnss.Fix2, self._on_fix2)
        node.add_handler(gnss.Auxiliary, self._on_aux)
        self._node, self._adapter = node, adapter
        self._pending.clear()
        self._aux.clear()
        self.stats.opens += 1

    def close(self) -> None:
        node, self._node = self._node, None
        self._adapter = None
        if node is not None:
            try:
                node.close()
            except Exception:  # noqa: BLE001 - closing a broken bus must not fail
                log.debug("closing the DroneCAN node failed", exc_info=True)

    def _wanted(self, event) -> bool:
        if self.source_node_id is not None and event.transfer.source_node_id != self.source_node_id:
            self.stats.ignored_nodes += 1
            return False
        return True

    def _on_aux(self, event) -> None:
        if self._wanted(event):
            self.stats.auxiliary += 1
            self._aux[event.transfer.source_node_id] = (self.clock_ns(), event.message)

    def _on_fix2(self, event) -> None:
        if not self._wanted(event):
            return
        self.stats.fix2 += 1
        now = self.clock_ns()
        nid = event.transfer.source_node_id
        aux = self._aux.get(nid)
        aux_msg = aux[1] if aux is not None and now - aux[0] <= AUX_MAX_AGE_S * NS_PER_S else None
        try:
            fix = fix2_to_gps_fix(event.message, now, aux_msg, source=f"dronecan:{nid}")
        except (TypeError, ValueError, AttributeError):
            self.stats.decode_errors += 1
            return
        self.stats.fixes += 1
        self._pending.append(fix)

    def poll(self) -> list[GpsFix]:
        """Spin the node for up to the spin timeout; return the fixes decoded. Raises
        ``OSError`` when the bus failed (dronecan itself only logs receive errors)."""
        if self._node is None:
            raise ConnectionError("CAN bus not open")
        self._node.spin(self.spin_timeout_s)
        if self._adapter is not None and self._adapter.rx_error is not None:
            exc, self._adapter.rx_error = self._adapter.rx_error, None
            raise OSError(f"CAN receive failed: {exc}") from exc
        out, self._pending = self._pending, []
        self._polls += 1
        return out

    # -- the Source protocol (drivers.source) ---------------------------------------------
    # any bus/driver failure (python-can and dronecan raise many types): reopen, never raise
    FAILURES = (Exception,)

    @property
    def latency_s(self) -> float:
        """Receiver output delay, as configured."""
        return self._latency_s

    def progress(self) -> int:
        return self._polls  # a poll that returned is a working bus (the bus is quiet between fixes)

    def on_failure(self, exc: BaseException) -> None:
        self.stats.bus_errors += 1
        log.debug("DroneCAN bus failed", exc_info=exc)

    def run(self, stop_event: threading.Event, emit: Callable[[GpsFix], None]) -> None:
        """Emit fixes until ``stop_event`` is set; reopen the bus (backoff) when it fails
        (``drivers.source.run_source``; implausible fixes dropped and counted in ``gate``)."""
        run_source(self, stop_event, emit, gate=self.gate)
