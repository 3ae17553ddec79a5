"""The ``GPS1_DELAY_MS`` that matches the daemon's GPS_INPUT (issue 18, "Lag").

ArduPilot (``AP_GPS::get_lag``, libraries/AP_GPS/AP_GPS.cpp): with ``GPS1_DELAY_MS > 0``
the GPS measurement is taken to be that old ("the user is always right"); with 0 the
driver's default applies, and a MAVLink GPS (``AP_GPS_MAV``, no override of
``AP_GPS_Backend::get_lag``) is taken to be 200 ms old. The parameter's range is 0-250 ms
and it needs a reboot. EKF3 then fuses the position as of ``receipt - lag``.

The daemon's GPS_INPUT is the output predictor's estimate at the newest IMU sample (not
a fix from the past), so its age on arrival is the daemon's own output latency plus the
link's transfer time:

* software: ``benchmarks.latency`` (robust profile, 100 Hz, simulated bus), GPS_INPUT
  receipt minus the estimate's sample instant: p50 2.3 ms, p99 4.4 ms, max 5.5 ms
  (2026-12-20, this 2-core VM); a real 400 kHz I2C bus adds the FIFO read's transfer,
  about 0.6 ms for two samples (docs/benchmarks.md). ``SOFTWARE_LATENCY_MS`` = 3;
* the link: a MAVLink 2 GPS_INPUT frame is ``GPS_INPUT_FRAME_BYTES`` (10-byte header +
  65-byte payload with the yaw extension + 2-byte CRC; + 13 signature bytes when signed),
  at 10 bits a byte on a UART (start, 8 data, stop); a UDP or TCP link adds nothing
  measurable here.

The recommendation rounds the sum up to whole milliseconds and is never 0 (0 would mean
200 ms). With the README's default 200 ms, EKF3's yaw overshot by up to 9 deg in the
first turn and its position ran 2.3 m off on a driven rover (issue 18's SITL run).
"""

from __future__ import annotations

import math

ARDUPILOT_DEFAULT_MAV_GPS_LAG_MS = 200  # AP_GPS_Backend::get_lag, used when GPS1_DELAY_MS = 0
ARDUPILOT_GPS_DELAY_MAX_MS = 250  # GPS1_DELAY_MS @Range 0 250
SOFTWARE_LATENCY_MS = 3.0  # module doc: p50 2.3, p99 4.4 ms + the I2C FIFO transfer
MAVLINK2_HEADER_BYTES = 10
MAVLINK2_CRC_BYTES = 2
MAVLINK2_SIGNATURE_BYTES = 13
GPS_INPUT_PAYLOAD_BYTES = 65  # common.xml GPS_INPUT (id 232): 63 + the yaw extension (uint16)
GPS_INPUT_FRAME_BYTES = MAVLINK2_HEADER_BYTES + GPS_INPUT_PAYLOAD_BYTES + MAVLINK2_CRC_BYTES
UART_BITS_PER_BYTE = 10  # start + 8 data + stop


def transfer_ms(baud: int | None, signed: bool = False) -> float:
    """Time to send one GPS_INPUT frame over a UART at ``baud`` (None: a network link, 0)."""
    if not baud:
        return 0.0
    nbytes = GPS_INPUT_FRAME_BYTES + (MAVLINK2_SIGNATURE_BYTES if signed else 0)
    return 1000.0 * nbytes * UART_BITS_PER_BYTE / float(baud)


def gps_delay_ms(baud: int | None, signed: bool = False) -> int:
    """The ``GPS1_DELAY_MS`` to set for a GPS_INPUT link at ``baud`` (None: network)."""
    ms = math.ceil(SOFTWARE_LATENCY_MS + transfer_ms(baud, signed))
    return int(min(ARDUPILOT_GPS_DELAY_MAX_MS, max(1, ms)))


def gps_delay_text(baud: int | None, signed: bool = False) -> str:
    """One line for ``run --check`` and the docs."""
    link = "a network link" if not baud else (
        f"{GPS_INPUT_FRAME_BYTES + (MAVLINK2_SIGNATURE_BYTES if signed else 0)} bytes at {baud} baud: "
        f"{transfer_ms(baud, signed):.1f} ms")
    return (f"set ArduPilot's GPS1_DELAY_MS = {gps_delay_ms(baud, signed)} and reboot: GPS_INPUT is "
            f"about that old on arrival (the daemon {SOFTWARE_LATENCY_MS:g} ms + {link}); "
            f"0 makes EKF3 assume {ARDUPILOT_DEFAULT_MAV_GPS_LAG_MS} ms")
