"""GNSS fixes from a running gpsd, over its JSON protocol on TCP (stdlib socket + json).

Why not the ``gps`` client module: PyPI's ``gps`` is gpsd 3.19 (2019) and is not kept in
step with gpsd (3.22 on Debian 12, 3.27 upstream); Debian's ``python3-gps`` matches the
system gpsd but is installed for the system interpreter only (/usr/lib/python3/dist-packages),
not for this project's venv. The protocol is small and stable (gpsd_json(5)): one JSON
object per line, so speaking it by hand costs ~100 lines and no dependency.

Protocol: after connecting, gpsd sends VERSION; we send ``?WATCH={"enable":true,"json":true}``
(optionally with "device") and get DEVICES/WATCH/DEVICE, then per navigation cycle SKY, GST
and TPV reports. Mapping to ``GpsFix``:

- TPV ``mode`` 0/1 -> NO_FIX, 2 -> FIX_2D, 3 -> FIX_3D; then ``status`` (gps_fix_t.status):
  2 DGPS -> DGPS, 3 RTK fixed -> RTK_FIXED, 4 RTK float -> RTK_FLOAT (these three only with
  mode 3: MAVLink's DGPS/RTK types are 3D fixes), 5 dead reckoning only and 8 simulated ->
  NO_FIX (not a measured position, as in ``drivers.gps_nmea``; lat/lon still reported),
  7 surveyed time-mode position -> STATIC; 0/1/6 (GNSS+DR)/9 (P(Y)) keep the mode's type.
- lat/lon deg; ``altMSL`` (gpsd >= 3.20) else ``alt`` (older gpsd: MSL); ``geoidSep``;
  ``speed`` m/s; ``track`` deg true; velocity ``velN/velE/velD`` (gpsd >= 3.20) else
  (speed cos track, speed sin track, -climb); ``time`` ISO 8601 UTC.
- SKY: ``uSat`` (else the count of satellites with ``used``), ``hdop``, ``vdop``; the latest
  SKY no older than ``SKY_MAX_AGE_S`` is used.
- Accuracies. gpsd's TPV ``epx/epy/epv/eps/eph`` are documented as "certainty unknown": gpsd
  fills them from its own error model (DOP x a UERE stated as 95 % confidence), or copies
  a receiver's value (NMEA GST deviations, u-blox hAcc/vAcc, which are 1-sigma). So:
  1. a GST report with the TPV's exact time is used as is: h_acc = hypot(lat, lon)
     (1-sigma m, as ``drivers.gps_nmea``), v_acc = alt;
  2. else the ep* values are taken as 95 % per-axis bounds and scaled by ``ep_to_sigma``
     (default 1/1.96): h_acc = hypot(epx, epy) * k, else eph * k; v_acc = epv * k,
     s_acc = eps * k. Pass ``ep_to_sigma=1.0`` for a gpsd that relays 1-sigma receiver
     accuracies (u-blox binary).

Emission: one ``GpsFix`` per TPV, at once (no waiting for the next report). While gpsd is
still learning a receiver's cycle it reports several TPVs for the same time; only the first
TPV of a time is emitted (``stats.tpv_same_time``); for TPVs without a time (gpsd has not
seen a date yet) a repeat of the previous mode and position counts as the same epoch; TPVs
with neither (no fix) are all emitted. The first epoch of a session can therefore come out
as FIX_2D (gpsd's first TPV of it, before the altitude sentence). ``t_mono_ns`` is the host
monotonic time at which the first byte of the TPV line arrived: gpsd's own latency (it
reports at the end of the receiver's cycle) is included.
``time_utc`` is gpsd's: gpsd 3.22 moves old captures by 1024 GPS weeks (rollover logic).

``run()`` never raises: connection refused, gpsd restarts and silent sockets (no data for
``IDLE_TIMEOUT_S``) close the socket, count it and reconnect with backoff 0.1 s doubling
to 2 s.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Callable

from drivers.errors import DeviceNotFound
from drivers.framing import LineFramer
from drivers.plausible import FixGate
from drivers.samples import GpsFix, GpsFixType
from drivers.source import run_source

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 2947  # IANA-registered gpsd port
EP95_TO_SIGMA = 1.0 / 1.96  # a 1-D 95 % bound of a Gaussian is 1.96 sigma
CONNECT_TIMEOUT_S = 2.0
READ_TIMEOUT_S = 0.1
IDLE_TIMEOUT_S = 5.0  # gpsd sends nothing while no device reports: reconnect after this
SKY_MAX_AGE_S = 2.0
MAX_LINE_BYTES = 1 << 16  # a SKY with 100+ satellites is ~10 kB
RECV_CHUNK_BYTES = 65536
NS_PER_S = 1_000_000_000

MODE_FIX = {0: GpsFixType.NO_FIX, 1: GpsFixType.NO_FIX, 2: GpsFixType.FIX_2D,
            3: GpsFixType.FIX_3D}
STATUS_DGPS, STATUS_RTK_FIX, STATUS_RTK_FLT = 2, 3, 4
STATUS_DR, STATUS_TIME, STATUS_SIM = 5, 7, 8
STATUS_3D_UPGRADE = {STATUS_DGPS: GpsFixType.DGPS, STATUS_RTK_FIX: GpsFixType.RTK_FIXED,
                     STATUS_RTK_FLT: GpsFixType.RTK_FLOAT}


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    x = float(v)
    return x if math.isfinite(x) else None


def parse_gpsd_time(s) -> datetime | None:
    """gpsd's ISO 8601 UTC time ("2015-06-19T18:11:41.000Z") -> aware datetime, or None."""
    if not isinstance(s, str) or not s:
        return None
    try:
        t = datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        return None
    return t.astimezone(timezone.utc) if t.tzinfo else t.replace(tzinfo=timezone.utc)


def tpv_fix_type(tpv: dict) -> GpsFixType:
    mode = tpv.get("mode")
    fix = MODE_FIX.get(mode if isinstance(mode, int) else 0, GpsFixType.NO_FIX)
    status = tpv.get("status")
    if status in (STATUS_DR, STATUS_SIM):
        return GpsFixType.NO_FIX
    if status == STATUS_TIME and fix >= GpsFixType.FIX_2D:
        return GpsFixType.STATIC
    if status in STATUS_3D_UPGRADE and fix == GpsFixType.FIX_3D:
        return STATUS_3D_UPGRADE[status]
    return fix


def sky_satellites_used(sky: dict) -> int | None:
    u = sky.get("uSat")
    if isinstance(u, int) and not isinstance(u, bool):
        return u
    sats = sky.get("satellites")
    if isinstance(sats, list):
        return sum(1 for s in sats if isinstance(s, dict) and s.get("used") is True)
    return None


def tpv_to_fix(tpv: dict, t_mono_ns: int, sky: dict | None = None, gst: dict | None = None,
               ep_to_sigma: float = EP95_TO_SIGMA, source: str = "gpsd") -> GpsFix:
    """One TPV (+ the epoch's SKY and GST, when known) -> ``GpsFix``. Pure."""
    lat, lon = _num(tpv.get("lat")), _num(tpv.get("lon"))
    alt = _num(tpv.get("altMSL"))
    if alt is None:
        alt = _num(tpv.get("alt"))
    speed, track, climb = _num(tpv.get("speed")), _num(tpv.get("track")), _num(tpv.get("climb"))
    vn, ve, vd = _num(tpv.get("velN")), _num(tpv.get("velE")), _num(tpv.get("velD"))
    if vd is None and climb is not None:
        vd = -climb
    if vn is not None and ve is not None:
        vel = (vn, ve, vd)
    elif speed is not None and track is not None:
        c = math.radians(track)
        vel = (speed * math.cos(c), speed * math.sin(c), vd)
    else:
        vel = None
    h_acc = v_acc = None
    if gst is not None:
        g_lat, g_lon = _num(gst.get("lat")), _num(gst.get("lon"))
        if g_lat is not None and g_lon is not None:
            h_acc = math.hypot(g_lat, g_lon)
        v_acc = _num(gst.get("alt"))
    epx, epy, eph = _num(tpv.get("epx")), _num(tpv.get("epy")), _num(tpv.get("eph"))
    if h_acc is None:
        if epx is not None and epy is not None:
            h_acc = math.hypot(epx, epy) * ep_to_sigma
        elif eph is not None:
            h_acc = eph * ep_to_sigma
    epv, eps = _num(tpv.get("epv")), _num(tpv.get("eps"))
    if v_acc is None and epv is not None:
        v_acc = epv * ep_to_sigma
    s_acc = None if eps is None else eps * ep_to_sigma
    sky = sky or {}
    return GpsFix(
        t_mono_ns=t_mono_ns,
        time_utc=parse_gpsd_time(tpv.get("time")),
        fix_type=tpv_fix_type(tpv),
        lat_deg=lat,
        lon_deg=lon,
        alt_msl_m=alt,
        geoid_sep_m=_num(tpv.get("geoidSep")),
        vel_ned_m_s=vel,
        speed_m_s=speed,
        course_deg=None if track is None else track % 360.0,
        satellites=sky_satellites_used(sky) if sky else None,
        hdop=_num(sky.get("hdop")),
        vdop=_num(sky.get("vdop")),
        h_acc_m=h_acc,
        v_acc_m=v_acc,
        s_acc_m_s=s_acc,
        source=source,
    )


@dataclass
class GpsdSourceStats:
    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0  # an open connection failed, closed or went silent
    lines: int = 0
    rejected: int = 0  # not JSON, not an object, over-long
    tpv: int = 0
    tpv_same_time: int = 0  # later TPVs of an already emitted time (not emitted)
    sky: int = 0
    gst: int = 0
    errors: int = 0  # gpsd ERROR reports
    fixes: int = 0


class GpsdSource:
    """Connect to gpsd at ``host:port`` and emit ``GpsFix`` objects."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 clock_ns: Callable[[], int] = time.monotonic_ns, device: str | None = None,
                 ep_to_sigma: float = EP95_TO_SIGMA, read_timeout_s: float = READ_TIMEOUT_S,
                 idle_timeout_s: float = IDLE_TIMEOUT_S, latency_s: float = 0.0):
        """``device``: watch only this gpsd device path (None: every device)."""
        if not (math.isfinite(ep_to_sigma) and ep_to_sigma > 0):
            raise ValueError("ep_to_sigma must be positive")
        self.host, self.port, self.device = host, int(port), device
        self.clock_ns = clock_ns
        self.ep_to_sigma = ep_to_sigma
        self.read_timeout_s = read_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self.stats = GpsdSourceStats()
        self.gate = FixGate()
        self._latency_s = float(latency_s)
        self.version: dict | None = None  # gpsd's VERSION report
        self._sock: socket.socket | None = None
        self._reset_stream()

    def _reset_stream(self) -> None:
        self.framer = LineFramer(MAX_LINE_BYTES, cr_ends_line=False)  # JSON lines end in LF
        self._sky: dict | None = None
        self._sky_t_ns = 0
        self._gst: dict | None = None
        self._last_key: object = None
        self._last_rx_ns: int | None = None

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def watch_command(self) -> bytes:
        arg = {"enable": True, "json": True}
        if self.device:
            arg["device"] = self.device
        return b"?WATCH=" + json.dumps(arg, separators=(",", ":")).encode() + b"\n"

    def open(self) -> None:
        """Connect and start watching. Raises ``DeviceNotFound`` when gpsd is unreachable."""
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=CONNECT_TIMEOUT_S)
        except OSError as exc:
            self.stats.connect_failures += 1
            raise DeviceNotFound(f"cannot connect to gpsd at {self.host}:{self.port}: {exc}") from exc
        try:
            sock.settimeout(self.read_timeout_s)
            sock.sendall(self.watch_command())
        except OSError as exc:
            sock.close()
            self.stats.connect_failures += 1
            raise DeviceNotFound(f"gpsd at {self.host}:{self.port} refused WATCH: {exc}") from exc
        self._sock = sock
        self.stats.connects += 1
        self._reset_stream()
        self._last_rx_ns = self.clock_ns()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def poll(self) -> list[GpsFix]:
        """Receive what arrives within the read timeout; return new fixes. Raises
        ``OSError`` (``ConnectionError`` on EOF, ``TimeoutError`` when silent too long)."""
        if self._sock is None:
            raise ConnectionError("not connected")
        try:
            data = self._sock.recv(RECV_CHUNK_BYTES)
        except socket.timeout:
            now = self.clock_ns()
            if self._last_rx_ns is not None and now - self._last_rx_ns > self.idle_timeout_s * NS_PER_S:
                raise TimeoutError(f"gpsd silent for {self.idle_timeout_s} s") from None
            return []
        if not data:
            raise ConnectionError("gpsd closed the connection")
        now = self.clock_ns()
        self._last_rx_ns = now
        return self.feed_bytes(data, now)

    def feed_bytes(self, data: bytes, t_rx_ns: int) -> list[GpsFix]:
        """Split ``data`` (received at ``t_rx_ns``) into lines and process each; a line is
        stamped with the receive time of its first byte (``drivers.framing``)."""
        fixes: list[GpsFix] = []
        before = self.framer.overlong
        for line, t0 in self.framer.feed(data, t_rx_ns):
            fixes.extend(self.feed_line(line, t0))
        self.stats.rejected += self.framer.overlong - before
        return fixes

    def feed_line(self, line: bytes, t_rx_ns: int) -> list[GpsFix]:
        """Process one gpsd report line. Pure apart from this source's epoch state."""
        line = line.strip()
        if not line:
            return []
        self.stats.lines += 1
        try:
            obj = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            self.stats.rejected += 1
            return []
        if not isinstance(obj, dict):
            self.stats.rejected += 1
            return []
        cls = obj.get("class")
        if self.device and cls in ("TPV", "SKY", "GST") and obj.get("device") not in (None, self.device):
            return []
        if cls == "TPV":
            return self._tpv(obj, t_rx_ns)
        if cls == "SKY":
            self.stats.sky += 1
            self._sky, self._sky_t_ns = obj, t_rx_ns
        elif cls == "GST":
            self.stats.gst += 1
            self._gst = obj
        elif cls == "VERSION":
            self.version = obj
        elif cls == "ERROR":
            self.stats.errors += 1
        return []

    def _tpv(self, tpv: dict, t_rx_ns: int) -> list[GpsFix]:
        self.stats.tpv += 1
        t = tpv.get("time")
        # Same epoch: same time; without a time (no date seen yet), the same mode+position.
        # Reports with neither (no fix) are all emitted: they say "receiver alive, no fix".
        if isinstance(t, str) and t:
            key = t
        elif "lat" in tpv:
            key = (tpv.get("mode"), tpv.get("lat"), tpv.get("lon"), tpv.get("altMSL", tpv.get("alt")))
        else:
            key = None
        if key is not None and key == self._last_key:
            self.stats.tpv_same_time += 1
            return []
        self._last_key = key
        sky = self._sky
        if sky is not None and t_rx_ns - self._sky_t_ns > SKY_MAX_AGE_S * NS_PER_S:
            sky = None
        gst = self._gst if self._gst is not None and t and self._gst.get("time") == t else None
        dev = tpv.get("device")
        fix = tpv_to_fix(tpv, t_rx_ns, sky, gst, self.ep_to_sigma,
                         source=f"gpsd:{dev}" if isinstance(dev, str) else "gpsd")
        self.stats.fixes += 1
        return [fix]

    # -- the Source protocol (drivers.source) ---------------------------------------------
    FAILURES = (OSError,)

    @property
    def latency_s(self) -> float:
        """Receiver output delay, as configured (gpsd's own delay is in the stamp)."""
        return self._latency_s

    def progress(self) -> int:
        return self.stats.lines

    def on_failure(self, exc: BaseException) -> None:
        self.stats.disconnects += 1

    def run(self, stop_event: threading.Event, emit: Callable[[GpsFix], None]) -> None:
        """Receive and emit fixes until ``stop_event`` is set; reconnect when gpsd fails
        (``drivers.source.run_source``; implausible fixes dropped and counted in ``gate``)."""
        run_source(self, stop_event, emit, gate=self.gate)
