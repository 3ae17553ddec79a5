"""GPS week / time of week against published calendar facts."""

from datetime import datetime, timedelta, timezone

import pytest

from drivers.gps_time import gps_week_ms_to_utc, utc_to_gps_week_ms


@pytest.mark.parametrize(
    "utc, week, week_ms",
    [
        # GPS week 1930 began 2017-01-01 00:00:00 GPS time (a Sunday); UTC was 18 s behind.
        (datetime(2017, 1, 1, 0, 0, 0, tzinfo=timezone.utc), 1930, 18_000),
        (datetime(2016, 12, 31, 23, 59, 42, tzinfo=timezone.utc), 1930, 0),
        # The second week-number rollover (week 2048) was 2019-04-07 00:00:00 GPS time.
        (datetime(2019, 4, 6, 23, 59, 42, tzinfo=timezone.utc), 2048, 0),
        # Saturday 23:59:59.999 GPS time is the last millisecond of a week.
        (datetime(2019, 4, 13, 23, 59, 41, 999000, tzinfo=timezone.utc), 2048, 604_799_999),
    ],
)
def test_known_instants(utc, week, week_ms):
    assert utc_to_gps_week_ms(utc) == (week, week_ms)
    assert gps_week_ms_to_utc(week, week_ms) == utc


def test_round_trip_and_naive_rejected():
    t = datetime(2026, 12, 14, 19, 7, 32, 123000, tzinfo=timezone.utc)
    assert gps_week_ms_to_utc(*utc_to_gps_week_ms(t)) == t
    assert utc_to_gps_week_ms(t + timedelta(milliseconds=1))[1] == utc_to_gps_week_ms(t)[1] + 1
    with pytest.raises(ValueError):
        utc_to_gps_week_ms(datetime(2026, 1, 1))
