"""Serial baud-rate auto-detection for GNSS receivers (NMEA and/or u-blox UBX).

``detect_baud`` opens the port at each candidate rate in turn, reads for up to
``per_baud_s`` and accepts the first rate at which the stream contains at least
``MIN_NMEA`` NMEA sentences whose ``*hh`` checksum verifies, or one UBX frame whose
Fletcher-8 checksum verifies (``drivers.gps_stream.GnssStreamParser`` does the
splitting and checking; RTCM3 frames are verified by CRC-24Q there too but do not count:
a receiver configured for RTCM only is not a GNSS fix source). At the wrong rate a UART
delivers framing garbage, in which a checksum-valid sentence is vanishingly unlikely; two
sentences are required so that one sentence that straddles the switch of rates cannot
decide. A rate is left as soon as it is accepted; a silent receiver costs
``len(candidates) * per_baud_s``.

Errors: an open that fails at every candidate (no such device, permission) re-raises the
last error (``serial.SerialException``/``OSError``), so the caller can tell "no device"
from "device, but no rate matched" (``None``). Read errors (device vanished mid-probe) are
raised as they come.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable, Iterable

import serial

if TYPE_CHECKING:
    from drivers.gps_stream import GnssStreamParser

DEFAULT_CANDIDATES = (9600, 38400, 115200, 4800, 57600, 230400)
MIN_NMEA = 2
MIN_UBX = 1
READ_TIMEOUT_S = 0.05


def stream_looks_valid(parser: GnssStreamParser) -> bool:
    acc = parser.stats.accepted
    return acc["nmea"] >= MIN_NMEA or acc["ubx"] >= MIN_UBX


def detect_baud(
    port_path: str,
    candidates: Iterable[int] = DEFAULT_CANDIDATES,
    per_baud_s: float = 1.5,
    open_serial: Callable[..., serial.Serial] = serial.Serial,
    clock: Callable[[], float] = time.monotonic,
    should_stop: Callable[[], bool] | None = None,
) -> int | None:
    """Return the first rate of ``candidates`` at which valid NMEA/UBX arrives, else None
    (module doc). ``open_serial(port_path, baudrate, timeout=...)`` opens the port;
    ``should_stop()`` returning True abandons the search (None is returned)."""
    last_exc: BaseException | None = None
    opened_any = False
    for baud in candidates:
        if should_stop is not None and should_stop():
            return None
        try:
            ser = open_serial(port_path, baud, timeout=READ_TIMEOUT_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            last_exc = exc
            continue
        opened_any = True
        try:
            if _probe(ser, per_baud_s, clock, should_stop):
                return baud
        finally:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass
    if not opened_any and last_exc is not None:
        raise last_exc
    return None


def _probe(ser: serial.Serial, per_baud_s: float, clock: Callable[[], float],
           should_stop: Callable[[], bool] | None) -> bool:
    try:
        ser.reset_input_buffer()  # bytes received at the previous rate are not evidence
    except (serial.SerialException, OSError, AttributeError):
        pass
    from drivers.gps_stream import GnssStreamParser  # pyubx2: loaded when a rate is detected

    parser = GnssStreamParser()
    deadline = clock() + per_baud_s
    while clock() < deadline and not (should_stop is not None and should_stop()):
        data = ser.read(max(1, min(getattr(ser, "in_waiting", 0) or 0, 4096)))
        if data:
            parser.feed(data)
            if stream_looks_valid(parser):
                return True
    return False
