"""UBX NAV-PVT/old-epoch mapping, config builders, and the mixed-stream splitter (fuzzed)."""

import math
from datetime import datetime, timezone
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyubx2 import GET, SET, UBXMessage, UBXReader

from drivers.gps_stream import GnssFixAssembler, GnssStreamParser, crc24q, ubx_checksum
from drivers.gps_ubx import UbxFixAssembler, cfg_rate_m8, cfg_valset_rate, map_fix_type
from drivers.samples import GpsFixType
from benchmarks.shared_data import shared_path
from fusion.geodesy import ecef_to_geodetic

REPO = Path(__file__).resolve().parents[1]


def shared_capture(rel: str) -> bytes | None:
    p = shared_path("corpus", "gpsd", rel)
    return p.read_bytes() if p.is_file() else None


def pvt(**kw) -> UBXMessage:
    base = dict(iTOW=123_456_000, year=2024, month=5, day=6, hour=12, min=34, second=56,
                validDate=1, validTime=1, nano=250_000_000, fixType=3, gnssFixOk=1,
                numSV=14, lat=37.5665123, lon=126.9780456, height=62_345, hMSL=30_123,
                hAcc=1_234, vAcc=2_345, velN=1_000, velE=-2_000, velD=300, gSpeed=2_236,
                headMot=296.56, sAcc=150, pDOP=1.45)
    base.update(kw)
    return UBXMessage("NAV", "NAV-PVT", GET, **base)


def roundtrip(msg: UBXMessage) -> UBXMessage:
    return UBXReader.parse(msg.serialize())


def test_nav_pvt_field_mapping():
    (fix,) = UbxFixAssembler().feed(roundtrip(pvt()), 777)
    assert fix.t_mono_ns == 777 and fix.source == "ubx:NAV-PVT"
    assert fix.fix_type == GpsFixType.FIX_3D and fix.has_position
    assert fix.lat_deg == pytest.approx(37.5665123, abs=1e-9)
    assert fix.lon_deg == pytest.approx(126.9780456, abs=1e-9)
    assert fix.alt_msl_m == pytest.approx(30.123) and fix.geoid_sep_m == pytest.approx(32.222)
    assert fix.vel_ned_m_s == pytest.approx((1.0, -2.0, 0.3))
    assert fix.speed_m_s == pytest.approx(2.236) and fix.course_deg == pytest.approx(296.56)
    assert fix.satellites == 14 and fix.hdop is None and fix.vdop is None
    assert (fix.h_acc_m, fix.v_acc_m, fix.s_acc_m_s) == pytest.approx((1.234, 2.345, 0.15))
    assert fix.time_utc == datetime(2024, 5, 6, 12, 34, 56, 250_000, tzinfo=timezone.utc)


@pytest.mark.parametrize("kw, expected", [
    (dict(fixType=0), GpsFixType.NO_FIX),
    (dict(fixType=1), GpsFixType.NO_FIX),  # dead reckoning only
    (dict(fixType=2), GpsFixType.FIX_2D),
    (dict(fixType=3), GpsFixType.FIX_3D),
    (dict(fixType=5), GpsFixType.NO_FIX),  # time only
    (dict(fixType=3, gnssFixOk=0), GpsFixType.NO_FIX),
    (dict(fixType=3, diffSoln=1), GpsFixType.DGPS),
    (dict(fixType=3, diffSoln=1, carrSoln=1), GpsFixType.RTK_FLOAT),
    (dict(fixType=3, diffSoln=1, carrSoln=2), GpsFixType.RTK_FIXED),
])
def test_nav_pvt_fix_type_mapping(kw, expected):
    (fix,) = UbxFixAssembler().feed(roundtrip(pvt(**kw)), 0)
    assert fix.fix_type == expected
    if kw["fixType"] == 0:
        assert fix.lat_deg is None and not fix.has_position  # zeros are not a position


def test_invalid_time_falls_back_to_week_and_receiver_leap_seconds():
    asm = UbxFixAssembler()
    asm.feed(roundtrip(UBXMessage("NAV", "NAV-TIMEGPS", GET, iTOW=100_000, week=2000, leapS=17,
                                  towValid=1, weekValid=1, leapSValid=1)), 0)
    assert asm.week == 2000 and asm.leap_s == 17
    (fix,) = asm.feed(roundtrip(pvt(iTOW=200_000, validDate=0, validTime=0)), 1)
    # GPS week 2000 starts 2018-05-06 00:00:00 GPS; 200 s later minus 17 s
    assert fix.time_utc == datetime(2018, 5, 6, 0, 3, 3, tzinfo=timezone.utc)


def test_old_receiver_epoch_grouped_by_itow():
    asm = UbxFixAssembler()
    itow = 300_000
    x, y, z = -2_694_685.473, -4_293_642.366, 3_857_878.924  # some point in California
    lat, lon, _ = ecef_to_geodetic(x, y, z)
    msgs = [
        UBXMessage("NAV", "NAV-SOL", GET, iTOW=itow, week=1800, gpsFix=3, gpsfixOK=1, wknSet=1,
                   towSet=1, ecefX=round(x * 100), ecefY=round(y * 100), ecefZ=round(z * 100),
                   sAcc=40, numSV=9, pDOP=1.8),
        UBXMessage("NAV", "NAV-VELNED", GET, iTOW=itow, velN=100, velE=0, velD=-10, gSpeed=100,
                   heading=0, sAcc=30),
        UBXMessage("NAV", "NAV-DOP", GET, iTOW=itow, hDOP=0.9, vDOP=1.4),
    ]
    out = []
    for m in msgs:
        out += asm.feed(roundtrip(m), 5)
    assert out == []  # the epoch is still open
    (fix,) = asm.flush()
    assert fix.source == "ubx:NAV-SOL" and fix.fix_type == GpsFixType.FIX_3D
    assert fix.lat_deg == pytest.approx(lat, abs=1e-7) and fix.alt_msl_m is None
    assert fix.vel_ned_m_s == pytest.approx((1.0, 0.0, -0.1)) and fix.s_acc_m_s == pytest.approx(0.3)
    assert fix.hdop == pytest.approx(0.9) and fix.vdop == pytest.approx(1.4) and fix.satellites == 9
    assert fix.time_utc is not None and fix.time_utc.year == 2014


def test_nav_sol_ecef_conversion_round_trip():
    lat, lon, h = 46.4046486, -117.0204620, 232.96
    a, e2 = 6378137.0, 6.69437999014e-3
    n = a / math.sqrt(1 - e2 * math.sin(math.radians(lat)) ** 2)
    x = (n + h) * math.cos(math.radians(lat)) * math.cos(math.radians(lon))
    y = (n + h) * math.cos(math.radians(lat)) * math.sin(math.radians(lon))
    z = (n * (1 - e2) + h) * math.sin(math.radians(lat))
    assert ecef_to_geodetic(x, y, z) == pytest.approx((lat, lon, h), abs=1e-6)


def test_map_fix_type_gnss_plus_dr_is_3d():
    assert map_fix_type(4, 1, 0) == GpsFixType.FIX_3D


# -- config builders ---------------------------------------------------------------------
def test_cfg_rate_m8_parses_back():
    msg = UBXReader.parse(cfg_rate_m8(5), msgmode=SET)
    assert msg.identity == "CFG-RATE"
    assert (msg.measRate, msg.navRate, msg.timeRef) == (200, 1, 1)
    assert UBXReader.parse(cfg_rate_m8(1), msgmode=SET).measRate == 1000
    with pytest.raises(ValueError):
        cfg_rate_m8(0)
    with pytest.raises(ValueError):
        cfg_rate_m8(100)  # 10 ms is faster than any u-blox receiver


def test_cfg_valset_rate_parses_back():
    msg = UBXReader.parse(cfg_valset_rate(10), msgmode=SET)
    assert msg.identity == "CFG-VALSET" and msg.ram == 1 and msg.bbr == 0 and msg.flash == 0
    assert msg.CFG_RATE_MEAS == 100 and msg.CFG_RATE_NAV == 1 and msg.CFG_RATE_TIMEREF == 1
    assert msg.CFG_MSGOUT_UBX_NAV_PVT_UART1 == 1 and msg.CFG_MSGOUT_UBX_NAV_TIMEGPS_UART1 == 1
    usb = UBXReader.parse(cfg_valset_rate(2, port="USB", bbr=True), msgmode=SET)
    assert usb.CFG_MSGOUT_UBX_NAV_PVT_USB == 1 and usb.bbr == 1 and usb.CFG_RATE_MEAS == 500


# -- stream splitter ---------------------------------------------------------------------
NMEA_GGA = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n"


def rtcm3_frame(payload: bytes) -> bytes:
    body = bytes((0xD3, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return body + crc24q(body).to_bytes(3, "big")


def test_checksum_helpers_agree_with_pyubx2():
    frame = pvt().serialize()
    assert ubx_checksum(frame[2:-2]) == frame[-2:]
    assert crc24q(b"123456789") == 0xCDE703  # CRC-24Q check value


def test_mixed_stream_split_byte_by_byte():
    frame = pvt().serialize()
    stream = (b"# Name: test\n" + b"\x00\xff junk" + NMEA_GGA + frame + rtcm3_frame(b"\x3e\xd0" + bytes(20))
              + b"$$GPGGA,123520,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*4D\r\n" + frame)
    p = GnssStreamParser()
    items = []
    for i in range(len(stream)):
        items += p.feed(stream[i:i + 1])
    items += p.flush()
    assert [it.kind for it in items] == ["nmea", "ubx", "nmea", "ubx"]
    assert p.stats.accepted["rtcm3"] == 1 and p.stats.accepted["comment"] == 1
    assert p.stats.accepted["doubled_start"] == 1
    assert p.stats.rejected["garbage"] == 1 and sum(p.stats.rejected.values()) == 1


def test_pyubx2_unicode_quirk_line_is_rejected_not_raised():
    p = GnssStreamParser()
    assert p.feed(b"$G\xff\xfe\r\n") == [] and p.flush() == []
    assert p.stats.rejected["nmea_binary"] == 1
    asm = GnssFixAssembler()
    assert asm.feed_bytes(b"$G\xff\xfe\r\n" + NMEA_GGA, 0) == []


def test_corrupted_ubx_checksum_never_yields_a_fix_and_resyncs():
    good = pvt().serialize()
    bad = bytearray(good)
    bad[-1] ^= 0x01
    asm = GnssFixAssembler()
    assert asm.feed_bytes(bytes(bad), 0) == []
    assert asm.stats.rejected["ubx_checksum"] == 1
    (fix,) = asm.feed_bytes(good, 1)  # the next good frame is found
    assert fix.source == "ubx:NAV-PVT"


def test_false_ubx_header_inside_nmea_does_not_hide_a_real_frame():
    good = pvt().serialize()
    stream = b"\xb5\x62\x01\x07\x10\x00" + good  # a fake header claiming 16 bytes
    asm = GnssFixAssembler()
    fixes = asm.feed_bytes(stream, 0) + asm.flush()
    assert len(fixes) == 1


def _corrupt_every_frame_checksum(data: bytes) -> bytes:
    """Flip the checksum of every valid UBX frame found by our splitter."""
    out = bytearray(data)
    i = 0
    while (i := out.find(b"\xb5\x62", i)) >= 0:
        if i + 6 <= len(out):
            ln = out[i + 4] | out[i + 5] << 8
            end = i + 8 + ln
            if end <= len(out) and ubx_checksum(bytes(out[i + 2:end - 2])) == bytes(out[end - 2:end]):
                out[end - 1] ^= 0x5A
                i = end
                continue
        i += 1
    return bytes(out)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600), st.lists(st.integers(1, 64), min_size=1, max_size=20))
def test_fuzz_random_bytes_never_raise(data, cuts):
    asm = GnssFixAssembler()
    pos, k = 0, 0
    while pos < len(data):
        n = cuts[k % len(cuts)]
        asm.feed_bytes(data[pos:pos + n], pos)
        pos, k = pos + n, k + 1
    asm.flush()


UBX_CAPTURE = shared_capture("ubx/ublox-zed-f9r.log")


@pytest.mark.skipif(UBX_CAPTURE is None, reason="gpsd corpus not available")
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 150_000), st.integers(200, 6000),
       st.lists(st.tuples(st.integers(0, 5999), st.integers(0, 255)), max_size=30))
def test_fuzz_mutated_real_capture_never_raises(start, length, edits):
    chunk = bytearray(UBX_CAPTURE[start:start + length])
    for off, val in edits:
        if chunk:
            chunk[off % len(chunk)] = val
    asm = GnssFixAssembler(prefer_ubx=False)
    asm.feed_bytes(bytes(chunk), 0)
    asm.flush()


NEO_M8N_CAPTURE = shared_capture("ubx/ublox-neo-m8n.log")  # UBX only


@pytest.mark.skipif(NEO_M8N_CAPTURE is None, reason="gpsd corpus not available")
def test_capture_with_every_ubx_checksum_corrupted_gives_no_ubx_fix():
    data = NEO_M8N_CAPTURE
    asm = GnssFixAssembler()
    assert [f for f in asm.feed_bytes(data, 0) + asm.flush() if f.source.startswith("ubx:")]
    bad = _corrupt_every_frame_checksum(data)
    asm = GnssFixAssembler()
    assert asm.feed_bytes(bad, 0) + asm.flush() == []
    assert asm.stats.rejected["ubx_checksum"] >= 50


def test_serial_source_auto_protocol_reads_a_mixed_stream():
    from drivers.gps_serial import GpsSerialSource
    src = GpsSerialSource("/dev/null", protocol="auto")
    frame = pvt().serialize()
    data = b"# comment\n" + NMEA_GGA + frame + b"\xff\x00" + frame
    fixes = src.feed_bytes(data[:40], 1) + src.feed_bytes(data[40:], 2)
    assert [f.source for f in fixes] == ["ubx:NAV-PVT", "ubx:NAV-PVT"]
    assert src.stats.comments == 1 and src.stats.lines == 3 and src.stats.rejected == 1
    with pytest.raises(ValueError):
        GpsSerialSource("/dev/null", protocol="sirf")


def test_serial_source_configures_a_ublox_receiver_on_every_open():
    """``ubx_rate_hz``: CFG-RATE (M8) and CFG-VALSET (M9/M10/F9) go out on each (re)open;
    the receiver side of a real pty reads and parses them with pyubx2."""
    import os
    import pty
    import tty

    from pyubx2 import UBXReader

    from drivers.gps_serial import GpsSerialSource

    master, slave = pty.openpty()
    tty.setraw(slave)
    try:
        src = GpsSerialSource(os.ttyname(slave), 115200, ubx_rate_hz=10.0)
        for _ in range(2):  # open, then a reopen (replug)
            src.open()
            data = b""
            while len(data) < 14 or data.count(b"\xb5\x62") < 2:
                data += os.read(master, 4096)
            msgs = []
            while data.startswith(b"\xb5\x62"):
                n = 8 + int.from_bytes(data[4:6], "little")
                msgs.append(UBXReader.parse(data[:n], msgmode=1))  # SET
                data = data[n:]
            ids = [m.identity for m in msgs]
            assert ids == ["CFG-RATE", "CFG-VALSET"], ids
            assert msgs[0].measRate == 100 and msgs[0].navRate == 1
        assert src.stats.configs_sent == 2
        src.close()
    finally:
        os.close(master)
        os.close(slave)
