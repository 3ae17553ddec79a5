"""NMEA GPS over a serial port (pyserial): lines -> pynmeagps -> ``NmeaFixAssembler``.

The only module that imports pyserial. ``run()`` survives the device vanishing (USB
unplug, pty closed): it closes the port, counts it, and reopens the same path with
backoff (0.1 s doubling to 2 s) until it is back. Configure a stable path (udev's
``/dev/serial/by-id/...``) so a replugged device is found again.

Timestamps (``drivers.framing``, one rule for lines and binary frames): a fix's
``t_mono_ns`` is the host monotonic time at which the first byte of the epoch's first
sentence (or UBX frame) arrived (the closest host event to the measurement; output
latency and transmission time of the receiver are not removed). A read returns as soon
as one byte is available, so the first byte of a burst is stamped when it arrives.

Baud rate: ``baudrate=0`` or ``"auto"`` detects the rate (``drivers.baud.detect_baud``)
on every (re)open; the rate in use is ``stats.baudrate``. In auto mode a port that has
delivered no valid sentence/frame for ``redetect_after_s`` (the receiver changed its rate,
or it was replaced by one at another rate) is closed and detected again
(``stats.redetects``). No rate matching counts as an open failure (``stats.open_failures``
and ``stats.baud_detect_failures``) and is retried with the reopen backoff.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import serial

from drivers.baud import DEFAULT_CANDIDATES, detect_baud
from drivers.errors import DeviceNotFound
from drivers.framing import LineFramer
from drivers.gps_nmea import NmeaFixAssembler, parse_nmea_line
from drivers.plausible import FixGate
from drivers.samples import GpsFix
from drivers.source import run_source

READ_TIMEOUT_S = 0.05
MAX_LINE_BYTES = 256  # NMEA allows 82; longer "lines" are noise
READ_CHUNK_MAX_BYTES = 4096
REDETECT_AFTER_S = 3.0  # auto baud: no valid sentence for this long -> detect again


@dataclass
class GpsSourceStats:
    lines: int = 0
    rejected: int = 0  # malformed lines, bad checksums, noise
    comments: int = 0  # gpsd-style '#' lines
    fixes: int = 0
    disconnects: int = 0  # the open port failed under us
    open_failures: int = 0
    opens: int = 0
    baudrate: int | None = None  # the rate the port is (or was last) open at
    baud_detections: int = 0  # successful auto detections
    baud_detect_failures: int = 0  # auto detection found no rate
    redetects: int = 0  # auto mode: port closed for silence/garbage, detect again
    configs_sent: int = 0  # UBX rate/message configurations written on open (ubx_rate_hz)


class GpsSerialSource:
    """Read NMEA from ``port`` and emit ``GpsFix`` objects."""

    def __init__(
        self,
        port: str,
        baudrate: int | str = 9600,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        read_timeout_s: float = READ_TIMEOUT_S,
        protocol: str = "nmea",
        baud_candidates: tuple[int, ...] = DEFAULT_CANDIDATES,
        detect_per_baud_s: float = 1.5,
        redetect_after_s: float = REDETECT_AFTER_S,
        ubx_rate_hz: float | None = None,
        latency_s: float = 0.0,
    ):
        """``protocol``: "nmea" (line reader, the default) or "auto" (NMEA + UBX + RTCM3
        mixed stream via ``drivers.gps_stream.GnssFixAssembler``; UBX fixes preferred).
        ``baudrate``: a rate, or 0 / "auto" for detection (module doc).
        ``ubx_rate_hz``: on every (re)open, configure a u-blox receiver to this navigation
        rate and to output NAV-PVT (+ NAV-TIMEGPS): UBX-CFG-RATE for M8 and older, then
        UBX-CFG-VALSET (RAM layer) for M9/M10/F9; a receiver ignores the one it does not
        know (NAKs are not waited for: the fixes that follow show what took)."""
        if protocol not in ("nmea", "auto"):
            raise ValueError(f"protocol must be 'nmea' or 'auto', not {protocol!r}")
        self.auto_baud = baudrate == 0 or baudrate == "auto"
        if not self.auto_baud and not (isinstance(baudrate, int) and baudrate > 0):
            raise ValueError(f"baudrate must be a positive int, 0 or 'auto', not {baudrate!r}")
        self.baud_candidates = tuple(baud_candidates)
        self.detect_per_baud_s = detect_per_baud_s
        self.redetect_after_s = redetect_after_s
        self._last_valid_ns = 0
        self._stop_event: threading.Event | None = None
        self.protocol = protocol
        self.ubx_rate_hz = ubx_rate_hz
        if ubx_rate_hz is not None:
            from drivers.gps_ubx import cfg_rate_m8, cfg_valset_rate

            self._ubx_config = cfg_rate_m8(ubx_rate_hz) + cfg_valset_rate(ubx_rate_hz)
        else:
            self._ubx_config = b""
        self.gnss = None
        if protocol == "auto":  # pyubx2 (and pyrtcm) loaded only for a mixed stream
            from drivers.gps_stream import GnssFixAssembler

            self.gnss = GnssFixAssembler()
        self.port = port
        self.baudrate = baudrate
        self.clock_ns = clock_ns
        self.read_timeout_s = read_timeout_s
        self.assembler = NmeaFixAssembler()
        self.stats = GpsSourceStats()
        self.gate = FixGate()  # implausible fixes: dropped in run(), counted here
        self._latency_s = float(latency_s)
        self._ser: serial.Serial | None = None
        self.framer = LineFramer(MAX_LINE_BYTES)

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the port. Raises ``DeviceNotFound`` when it cannot be opened."""
        self.close()
        try:
            baud = self._detect() if self.auto_baud else self.baudrate
            self._ser = serial.Serial(self.port, baud, timeout=self.read_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.stats.open_failures += 1
            raise DeviceNotFound(f"cannot open GPS port {self.port}: {exc}") from exc
        self.stats.opens += 1
        self.stats.baudrate = baud
        if self._ubx_config:
            try:
                self._ser.write(self._ubx_config)
                self.stats.configs_sent += 1
            except (serial.SerialException, OSError) as exc:
                self.close()
                self.stats.open_failures += 1
                raise DeviceNotFound(f"cannot configure GPS on {self.port}: {exc}") from exc
        self._last_valid_ns = self.clock_ns()
        self.framer.reset()
        self.assembler.reset()
        if self.gnss is not None:
            self.gnss.reset()

    def _detect(self, should_stop: Callable[[], bool] | None = None) -> int:
        baud = detect_baud(self.port, self.baud_candidates, self.detect_per_baud_s,
                           should_stop=should_stop or self._should_stop)
        if baud is None:
            self.stats.baud_detect_failures += 1
            raise serial.SerialException(
                f"no valid NMEA/UBX at any of {self.baud_candidates} baud")
        self.stats.baud_detections += 1
        return baud

    def _should_stop(self) -> bool:
        return self._stop_event is not None and self._stop_event.is_set()

    def needs_redetect(self) -> bool:
        """Auto baud only: no valid sentence/frame for ``redetect_after_s``."""
        return (self.auto_baud and self._ser is not None
                and self.clock_ns() - self._last_valid_ns > self.redetect_after_s * 1e9)

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def poll(self) -> list[GpsFix]:
        """Read what is available (waiting at most the read timeout) and return new fixes.
        Raises ``serial.SerialException``/``OSError`` when the device is gone."""
        if self._ser is None:
            raise serial.SerialException("port not open")
        ser = self._ser
        waiting = ser.in_waiting
        data = ser.read(min(max(1, waiting), READ_CHUNK_MAX_BYTES))
        if not data:
            return []
        now = self.clock_ns()
        return self.feed_bytes(data, now)

    def feed_bytes(self, data: bytes, t_rx_ns: int) -> list[GpsFix]:
        """Split ``data`` (received at ``t_rx_ns``) into lines and process them; each line
        is stamped with the receive time of its first byte (``drivers.framing``)."""
        if self.gnss is not None:
            return self._feed_mixed(data, t_rx_ns)
        fixes: list[GpsFix] = []
        before = self.framer.overlong
        for line, t0 in self.framer.feed(data, t_rx_ns):
            fixes.extend(self._line(line, t0))
        self.stats.rejected += self.framer.overlong - before
        return fixes

    def _feed_mixed(self, data: bytes, t_rx_ns: int) -> list[GpsFix]:
        """protocol "auto": a frame is stamped with the receive time of its first byte, as
        the line reader's lines (``drivers.framing``: one rule)."""
        st = self.gnss.stats
        before_items = sum(st.accepted[k] for k in ("nmea", "ubx", "rtcm3"))
        before_rej, before_com = sum(st.rejected.values()), st.accepted["comment"]
        fixes = self.gnss.feed_bytes(data, t_rx_ns)
        new_items = sum(st.accepted[k] for k in ("nmea", "ubx", "rtcm3")) - before_items
        if new_items:
            self._last_valid_ns = self.clock_ns()
        self.stats.lines += new_items
        self.stats.rejected += sum(st.rejected.values()) - before_rej
        self.stats.comments += st.accepted["comment"] - before_com
        self.stats.fixes += len(fixes)
        return fixes

    def _line(self, raw: bytes, t_rx_ns: int) -> list[GpsFix]:
        line = raw.strip()
        if not line:
            return []
        self.stats.lines += 1
        if line.startswith(b"#"):
            self.stats.comments += 1
            return []
        # Keep the last sentence start: drops noise before it on the same line and the
        # doubled start character some firmware sends ("$$GNGGA", ST Teseo). The checksum
        # still guards the content.
        start = line.rfind(b"$")
        if start < 0:
            self.stats.rejected += 1
            return []
        line = line[start:]
        try:
            msg = parse_nmea_line(line)
        except Exception:  # noqa: BLE001 - any malformed line is counted, never fatal
            self.stats.rejected += 1
            return []
        if msg is None:
            self.stats.rejected += 1
            return []
        before = self.assembler.stats.rejected
        fixes = self.assembler.feed(msg, t_rx_ns)
        self.stats.rejected += self.assembler.stats.rejected - before
        if self.assembler.stats.rejected == before:
            self._last_valid_ns = self.clock_ns()
        self.stats.fixes += len(fixes)
        return fixes

    # -- the Source protocol (drivers.source) ---------------------------------------------
    FAILURES = (serial.SerialException, OSError)

    @property
    def latency_s(self) -> float:
        """Receiver output delay, as configured (a UART stamp is the first byte's arrival)."""
        return self._latency_s

    def progress(self) -> int:
        return self.stats.lines

    def on_failure(self, exc: BaseException) -> None:
        self.stats.disconnects += 1
        self._reset_decoders()

    def _reset_decoders(self) -> None:
        self.assembler.reset()
        if self.gnss is not None:
            self.gnss.reset()

    def _redetect_if_silent(self) -> None:
        if self.needs_redetect():
            self.stats.redetects += 1
            self.close()
            self._reset_decoders()

    def run(self, stop_event: threading.Event, emit: Callable[[GpsFix], None]) -> None:
        """Read and emit fixes until ``stop_event`` is set; reopen the port when it fails
        (``drivers.source.run_source``; implausible fixes dropped and counted in ``gate``)."""
        self._stop_event = stop_event
        try:
            run_source(self, stop_event, emit, gate=self.gate, after_poll=self._redetect_if_silent)
        finally:
            self._stop_event = None
