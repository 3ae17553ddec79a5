"""GPS time from UTC: week number and time of week, leap seconds applied.

GPS time = UTC + leap seconds (18 s since 2017-01-01, IERS Bulletin C). The GPS epoch is
1980-01-06 00:00:00 UTC (GPS time was equal to UTC then).
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

GPS_EPOCH_UTC = datetime(1980, 1, 6, tzinfo=timezone.utc)
GPS_UTC_LEAP_S = 18  # GPS - UTC since 2017-01-01
SECONDS_PER_WEEK = 604_800
MS_PER_WEEK = SECONDS_PER_WEEK * 1000


def utc_to_gps_week_ms(t_utc: datetime, leap_s: int = GPS_UTC_LEAP_S) -> tuple[int, int]:
    """Return (GPS week, milliseconds of week) for a timezone-aware UTC time, rounded to ms."""
    if t_utc.tzinfo is None:
        raise ValueError("t_utc must be timezone-aware (UTC)")
    delta = t_utc - GPS_EPOCH_UTC + timedelta(seconds=leap_s)
    total_ms = (delta.days * 86_400 + delta.seconds) * 1000 + round(delta.microseconds / 1000)
    week, ms = divmod(total_ms, MS_PER_WEEK)
    return int(week), int(ms)


def gps_week_ms_to_utc(week: int, week_ms: int, leap_s: int = GPS_UTC_LEAP_S) -> datetime:
    """Inverse of :func:`utc_to_gps_week_ms`."""
    return GPS_EPOCH_UTC + timedelta(
        weeks=week, milliseconds=week_ms, seconds=-leap_s
    )
