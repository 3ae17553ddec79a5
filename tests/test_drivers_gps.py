"""NMEA epoch assembly, the pyserial source over a real pty, and the simulated receiver."""

import json
import math
import os
import time
from datetime import datetime, timedelta, timezone
from functools import reduce
from pathlib import Path

import pytest
from pynmeagps import VALNONE, NMEAReader

from drivers.gps_nmea import NmeaFixAssembler, parse_nmea_line
from drivers.gps_serial import GpsSerialSource
from conftest import corpus, running_gps_source, shared_dir
from drivers.samples import GpsFixType
from drivers.sim.gps_receiver import SimGpsReceiver
from drivers.sim.trajectory import make_trajectory

KNOT = 1852.0 / 3600.0


def nmea(body: str, bad: bool = False) -> bytes:
    cs = reduce(lambda a, c: a ^ ord(c), body, 0) ^ (0x55 if bad else 0)
    return f"${body}*{cs:02X}\r\n".encode()


def epoch(t: str, date="060524", lat="3733.99074", lon="12658.68074", quality=1, alt="30.12",
          spd="2.72", cog="90.00"):
    return [
        nmea(f"GNRMC,{t},A,{lat},N,{lon},E,{spd},{cog},{date},,,A"),
        nmea(f"GNVTG,{cog},T,,M,{spd},N,5.04,K,A"),
        nmea(f"GNGGA,{t},{lat},N,{lon},E,{quality},12,0.90,{alt},M,25.0,M,,"),
        nmea("GNGSA,A,3,02,05,08,11,14,17,20,23,26,29,,,1.50,0.90,1.20"),
        nmea(f"GNGST,{t},1.5,1.2,1.0,30.0,1.20,0.90,2.50"),
    ]


def feed_all(asm, lines, t0_ns=0, step_ns=1_000_000):
    fixes = []
    for i, line in enumerate(lines):
        fixes += asm.feed(parse_nmea_line(line), t0_ns + i * step_ns)
    return fixes


# ---------------------------------------------------------------------------------------
# Assembler on hand-written sentences


def test_assembler_builds_complete_fixes_and_learns_the_cycle_ender():
    asm = NmeaFixAssembler()
    e1, e2, e3 = epoch("123456.00"), epoch("123457.00"), epoch("123458.00")
    # Before learning, epoch 1 is emitted when the time changes (first sentence of epoch 2).
    out = feed_all(asm, e1, t0_ns=1_000_000_000)
    assert out == []
    out = asm.feed(parse_nmea_line(e2[0]), 2_000_000_000)
    assert len(out) == 1
    fix = out[0]
    assert fix.t_mono_ns == 1_000_000_000  # first byte of the epoch's first sentence
    assert fix.time_utc == datetime(2024, 5, 6, 12, 34, 56, tzinfo=timezone.utc)
    assert fix.fix_type == GpsFixType.FIX_3D
    assert fix.lat_deg == pytest.approx(37 + 33.99074 / 60, abs=1e-9)
    assert fix.lon_deg == pytest.approx(126 + 58.68074 / 60, abs=1e-9)
    assert fix.alt_msl_m == 30.12 and fix.geoid_sep_m == 25.0
    assert fix.speed_m_s == pytest.approx(2.72 * KNOT)
    assert fix.course_deg == 90.0
    vn, ve, vd = fix.vel_ned_m_s
    assert vn == pytest.approx(0.0, abs=1e-12) and ve == pytest.approx(2.72 * KNOT) and vd is None
    assert fix.satellites == 12 and fix.hdop == 0.9 and fix.vdop == 1.2
    assert fix.h_acc_m == pytest.approx(math.hypot(1.2, 0.9)) and fix.v_acc_m == 2.5
    assert fix.s_acc_m_s is None and fix.source == "nmea:GN" and fix.has_position
    # Rest of epoch 2; by its end the ender (GST, the last type of epoch 1) is known...
    out = feed_all(asm, e2[1:], t0_ns=2_000_000_000)
    assert asm.cycle_ender is None  # learned from the first *complete* cycle
    # ...epoch 3 starts: epoch 2 is emitted on the time change and GST is learned.
    out = feed_all(asm, e3[:4], t0_ns=3_000_000_000)
    assert len(out) == 1 and out[0].time_utc.second == 57
    assert asm.cycle_ender == "GST"
    # From now on, the fix comes out with the ender, without waiting for the next epoch.
    out = asm.feed(parse_nmea_line(e3[4]), 3_500_000_000)
    assert len(out) == 1 and out[0].time_utc.second == 58 and out[0].t_mono_ns == 3_000_000_000
    assert asm.flush() == []


@pytest.mark.parametrize(
    "quality,expected",
    [(0, GpsFixType.NO_FIX), (1, GpsFixType.FIX_3D), (2, GpsFixType.DGPS), (3, GpsFixType.FIX_3D),
     (4, GpsFixType.RTK_FIXED), (5, GpsFixType.RTK_FLOAT), (6, GpsFixType.NO_FIX),
     (7, GpsFixType.NO_FIX), (8, GpsFixType.NO_FIX)],
)
def test_gga_quality_mapping(quality, expected):
    asm = NmeaFixAssembler()
    feed_all(asm, epoch("010203.00", quality=quality))
    (fix,) = asm.flush()
    assert fix.fix_type == expected


def test_2d_when_no_altitude_or_gsa_says_2d_and_no_fix_when_gsa_says_1():
    asm = NmeaFixAssembler()
    feed_all(asm, epoch("010203.00", alt=""))
    assert asm.flush()[0].fix_type == GpsFixType.FIX_2D
    asm = NmeaFixAssembler()
    lines = epoch("010203.00")
    lines[3] = nmea("GNGSA,A,2,02,05,08,,,,,,,,,,2.50,1.90,")
    feed_all(asm, lines)
    (fix,) = asm.flush()
    assert fix.fix_type == GpsFixType.FIX_2D and fix.vdop is None
    lines[3] = nmea("GNGSA,A,1,,,,,,,,,,,,,99.99,99.99,99.99")
    asm = NmeaFixAssembler()
    feed_all(asm, lines)
    assert asm.flush()[0].fix_type == GpsFixType.NO_FIX


def test_no_date_means_no_utc_and_zda_supplies_a_date():
    asm = NmeaFixAssembler()
    feed_all(asm, [nmea("GPGGA,235959.50,3733.99074,N,12658.68074,E,1,08,1.1,30.0,M,25.0,M,,")])
    (fix,) = asm.flush()
    assert fix.time_utc is None and fix.fix_type == GpsFixType.FIX_3D and fix.source == "nmea:GP"
    asm = NmeaFixAssembler()
    feed_all(asm, [nmea("GPGGA,235959.50,3733.99074,N,12658.68074,E,1,08,1.1,30.0,M,25.0,M,,"),
                   nmea("GPZDA,235959.50,31,12,2023,00,00")])
    (fix,) = asm.flush()
    assert fix.time_utc == datetime(2023, 12, 31, 23, 59, 59, 500000, tzinfo=timezone.utc)
    # midnight roll-over carries the date forward without a new RMC/ZDA
    feed_all(asm, [nmea("GPGGA,000000.50,3733.99074,N,12658.68074,E,1,08,1.1,30.0,M,25.0,M,,")])
    (fix,) = asm.flush()
    assert fix.time_utc == datetime(2024, 1, 1, 0, 0, 0, 500000, tzinfo=timezone.utc)


def test_other_talkers_and_qz():
    for talker in ("GP", "GL", "GA", "BD", "GB", "QZ"):
        msg = parse_nmea_line(nmea(f"{talker}GGA,120000.00,3733.99074,N,12658.68074,E,1,08,1.1,30.0,M,25.0,M,,"))
        asm = NmeaFixAssembler()
        asm.feed(msg, 0)
        (fix,) = asm.flush()
        assert fix.source == f"nmea:{talker}" and fix.has_position


@pytest.mark.parametrize(
    "mode,alt,expected",
    [("AANN", "1482.5", GpsFixType.FIX_3D), ("NNNN", "1482.5", GpsFixType.NO_FIX),
     ("NDAN", "1482.5", GpsFixType.DGPS), ("AR", "1482.5", GpsFixType.RTK_FIXED),
     ("FA", "", GpsFixType.RTK_FLOAT), ("A", "", GpsFixType.FIX_2D), ("EN", "12.0", GpsFixType.NO_FIX)],
)
def test_gns_gives_the_position_without_gga(mode, alt, expected):
    asm = NmeaFixAssembler()
    lines = [nmea(f"GNGNS,{t},4111.59903,N,11156.54809,W,{mode},13,0.93,{alt},-016.5,,")
             for t in ("213712.000", "213713.000")]
    fixes = feed_all(asm, lines) + asm.flush()
    f = fixes[0]
    assert f.fix_type == expected and f.satellites == 13 and f.hdop == 0.93
    if expected == GpsFixType.NO_FIX:
        assert not f.has_position
    else:
        assert f.lat_deg == pytest.approx(41 + 11.59903 / 60) and f.lon_deg < -111.9
        assert f.alt_msl_m == (float(alt) if alt else None) and f.geoid_sep_m == -16.5


@pytest.mark.parametrize(
    "tail,expected",
    [("A,A", GpsFixType.FIX_2D), ("A", GpsFixType.FIX_2D), ("A,D", GpsFixType.DGPS),
     ("V,N", GpsFixType.NO_FIX), ("A,N", GpsFixType.NO_FIX), ("A,E", GpsFixType.NO_FIX)],
)
def test_gll_gives_the_position_of_a_gll_only_epoch(tail, expected):
    asm = NmeaFixAssembler()
    lines = [nmea(f"INGLL,4426.1130,N,07140.5579,W,{t},{tail}") for t in ("194102", "194106")]
    f = (feed_all(asm, lines) + asm.flush())[0]
    assert f.fix_type == expected and f.alt_msl_m is None
    assert f.has_position == (expected != GpsFixType.NO_FIX)
    if f.has_position:
        assert f.lat_deg == pytest.approx(44 + 26.1130 / 60) and f.source == "nmea:IN"


def test_gga_wins_over_gns_rmc_and_gll_of_the_same_epoch():
    asm = NmeaFixAssembler()
    t = "123456.00"
    lines = [nmea(f"GPGLL,3733.00000,N,12658.00000,E,{t},A,A"),
             nmea(f"GNGNS,{t},3733.10000,N,12658.10000,E,AA,10,1.0,10.0,25.0,,"),
             *epoch(t)[::-1]]
    f = (feed_all(asm, lines) + asm.flush())[0]
    assert f.lat_deg == pytest.approx(37 + 33.99074 / 60) and f.fix_type == GpsFixType.FIX_3D


def test_a_wrongly_learned_gll_ender_does_not_drop_the_gga_rmc_that_follow():
    """triton400: GLL starts each cycle; one epoch's GGA is corrupted, so GLL is learned as
    the cycle ender. The GGA/RMC that follow in the same second must still be used."""
    def cyc(t, lat, gga=True):
        out = [nmea(f"GPGLL,{lat},N,08011.3892,W,{t}.000,A,A")]
        if gga:
            out.append(nmea(f"GPGGA,{t}.00,{lat},N,08011.3892,W,1,06,1.5,00016,M,-0028,M,,"))
            out.append(nmea(f"GPRMC,{t}.0,A,{lat},N,08011.3892,W,0.00,219.6,010413,,"))
        out.append(nmea("GPGSA,A,3,08,07,11,28,17,26,,,,,,,02.6,01.5,02.1"))
        out.append(nmea("GPGSV,1,1,01,08,75,303,44"))
        return out
    asm = NmeaFixAssembler()
    lines = cyc("030129", "2638.1726") + [nmea("GPGLL,2638.1727,N,08011.3892,W,030130.000,A,A")]
    lines += cyc("030131", "2638.1728") + cyc("030132", "2638.1750") + cyc("030133", "2638.1760")
    fixes = feed_all(asm, lines) + asm.flush()
    assert asm.cycle_ender == "GSV"  # relearned after the GGA came "late"
    lats = [round((f.lat_deg - 26) * 60, 4) for f in fixes]
    assert lats == [38.1726, 38.1727, 38.1728, 38.175, 38.176]  # no epoch lost, none doubled
    assert [f.fix_type for f in fixes] == [GpsFixType.FIX_3D, GpsFixType.FIX_2D,
                                          GpsFixType.FIX_2D, GpsFixType.FIX_3D, GpsFixType.FIX_3D]
    assert fixes[-1].alt_msl_m == 16.0 and fixes[-1].time_utc.second == 33


def test_reopened_epoch_emits_again_only_with_a_new_position():
    asm = NmeaFixAssembler()
    asm.cycle_ender = "GLL"  # wrongly learned
    asm._epochs_seen = 5
    t = "100000"
    out = asm.feed(parse_nmea_line(nmea(f"GPGLL,4000.0000,N,00800.0000,E,{t},V,N")), 1)
    assert len(out) == 1 and out[0].fix_type == GpsFixType.NO_FIX  # emitted at the "ender"
    out = asm.feed(parse_nmea_line(nmea(f"GPGGA,{t},4000.0001,N,00800.0000,E,1,08,1.0,5.0,M,0,M,,")), 2)
    assert out == [] and asm.cycle_ender is None  # reopened, ender forgotten
    out = asm.feed(parse_nmea_line(nmea("GPGGA,100001,4000.0002,N,00800.0000,E,1,08,1.0,5.0,M,0,M,,")), 3)
    # The time change emits the corrected fix (it adds a position), relearns GGA as the
    # ender, and the new epoch's GGA is emitted at once.
    assert [f.t_mono_ns for f in out] == [1, 3] and all(f.has_position for f in out)
    assert asm.cycle_ender == "GGA"
    # A late sentence that adds no new position re-opens the epoch but emits nothing more.
    out = asm.feed(parse_nmea_line(nmea("GPGLL,4000.0002,N,00800.0000,E,100001,A,A")), 4)
    assert out == [] and asm.flush() == []


def test_bad_checksum_never_yields_a_fix():
    with pytest.raises(Exception):
        parse_nmea_line(nmea("GNGGA,123456.00,3733.99074,N,12658.68074,E,1,12,0.90,30.12,M,25.0,M,,", bad=True))
    # Even a message parsed without validation is checked by the assembler.
    asm = NmeaFixAssembler()
    for i, body in enumerate(["GNGGA,123456.00,3733.99074,N,12658.68074,E,1,12,0.90,30.12,M,25.0,M,,",
                              "GNRMC,123456.00,A,3733.99074,N,12658.68074,E,2.72,90.00,060524,,,A",
                              "GNGGA,123457.00,3733.99074,N,12658.68074,E,1,12,0.90,30.12,M,25.0,M,,"]):
        msg = NMEAReader.parse(nmea(body, bad=True), validate=VALNONE)
        assert msg is not None
        assert asm.feed(msg, i) == []
    assert asm.flush() == [] and asm.stats.rejected == 3 and asm.stats.fixes == 0
    # Over the line: garbage and corrupted sentences are counted, never fatal.
    src = GpsSerialSource("/dev/null")
    junk = b"\x00\xff\xfe$G\xff\xfe\r\n$GPGGA,no,checksum\r\n" + nmea("GNGGA,1,2,3", bad=True) + b"$$$\r\n"
    assert src.feed_bytes(junk, 0) == [] and src.assembler.flush() == []
    assert src.stats.rejected == 4 and src.stats.fixes == 0


def test_feed_bytes_splits_lines_strips_comments_and_stamps_the_first_byte():
    src = GpsSerialSource("/dev/null")
    lines = b"# Name: test capture\n" + b"".join(epoch("123456.00")) + b"".join(epoch("123457.00"))
    cut = lines.index(b"GNGGA") + 10  # a sentence split across two reads
    assert src.feed_bytes(lines[:cut], 111) == []
    out = src.feed_bytes(lines[cut:], 222)
    assert len(out) == 1 and out[0].t_mono_ns == 111
    assert src.stats.comments == 1 and src.stats.rejected == 0
    (last,) = src.assembler.flush()
    assert last.t_mono_ns == 222 and last.time_utc.second == 57


# ---------------------------------------------------------------------------------------
# Real captures (gpsd regression suite)


def _gpsd_tpv_by_time(chk: Path) -> dict:
    best = {}
    for line in chk.read_text(errors="replace").splitlines():
        if line.startswith("{") and '"class":"TPV"' in line:
            tpv = json.loads(line)
            if "time" in tpv and "lat" in tpv:
                best[tpv["time"]] = tpv  # the last, most complete report of the epoch
    return best


def test_gr8013_capture_matches_gpsd():
    path = corpus("gr8013-w.log")
    src = GpsSerialSource(str(path))
    fixes = src.feed_bytes(path.read_bytes(), 0) + src.assembler.flush()
    expected = _gpsd_tpv_by_time(path.with_name(path.name + ".chk"))
    assert len(fixes) == len(expected) == 3
    assert src.assembler.cycle_ender == "GBS"
    for fix in fixes:
        tpv = expected[fix.time_utc.strftime("%Y-%m-%dT%H:%M:%S.000Z")]
        assert fix.fix_type == GpsFixType.FIX_3D and tpv["mode"] == 3
        assert fix.lat_deg == pytest.approx(tpv["lat"], abs=1e-8)
        assert fix.lon_deg == pytest.approx(tpv["lon"], abs=1e-8)
        assert fix.alt_msl_m == pytest.approx(tpv["altMSL"], abs=1e-6)
        assert fix.geoid_sep_m == pytest.approx(tpv["geoidSep"], abs=1e-6)
        assert fix.speed_m_s == pytest.approx(tpv["speed"], abs=1e-3)
        assert fix.h_acc_m == pytest.approx(math.hypot(4.7, 1.9)) and fix.v_acc_m == 5.3
        assert fix.satellites == 12 and fix.hdop == 0.93 and fix.vdop == 1.29
    assert src.stats.rejected == 0 and src.stats.comments > 0


def test_ublox_lea5q_capture_is_no_fix_throughout():
    path = corpus("ublox-lea-5q.log")
    src = GpsSerialSource(str(path))
    fixes = src.feed_bytes(path.read_bytes(), 0)
    assert len(fixes) >= 8 and src.assembler.cycle_ender == "GST"
    assert all(f.fix_type == GpsFixType.NO_FIX and not f.has_position for f in fixes)
    assert all(f.time_utc.date().isoformat() == "2011-02-02" for f in fixes[1:])
    assert fixes[0].time_utc is None  # no RMC date seen yet in the first epoch


def test_capture_with_every_gga_corrupted_gives_only_2d_rmc_fixes():
    path = corpus("firefly-II.log")  # all 23 $GPGGA carry wrong checksums
    src = GpsSerialSource(str(path))
    fixes = src.feed_bytes(path.read_bytes(), 0) + src.assembler.flush()
    assert fixes and src.stats.rejected >= 23
    assert all(f.fix_type == GpsFixType.FIX_2D and f.alt_msl_m is None for f in fixes)


def test_every_corpus_capture_parses_without_exceptions():
    base = shared_dir()
    if base is None or not (base / "corpus/gpsd/nmea").is_dir():
        pytest.skip("gpsd corpus not available (needs the shared folder beside the repository)")
    total = 0
    for path in sorted((base / "corpus/gpsd/nmea").glob("*.log")):
        src = GpsSerialSource(str(path))
        total += len(src.feed_bytes(path.read_bytes(), 0) + src.assembler.flush())
    assert total > 1000


# ---------------------------------------------------------------------------------------
# Simulated receiver


def _sim(clock=None, **kw):
    utc0 = datetime(2024, 5, 6, 12, 0, 0, 123456, tzinfo=timezone.utc)
    clock = clock or time.monotonic_ns
    return SimGpsReceiver(make_trajectory(kw.pop("scenario", "tennis_court")), 37.5665, 126.978, 30.0,
                          clock_ns=clock, t0_ns=kw.pop("t0_ns", clock()), utc_at_t0=utc0, **kw)


def test_sim_sentences_decode_to_truth_plus_bounded_error():
    sim = _sim(clock=lambda: 0, t0_ns=0, rate_hz=5.0, seed=1)
    src = GpsSerialSource("/dev/null")
    fixes = []
    errs = []
    k0 = sim._k_next
    for k in range(k0, k0 + 600):  # two minutes at 5 Hz
        t_ns, utc = sim.epoch_time_ns(k)
        fixes += src.feed_bytes(sim.epoch_bytes(t_ns, utc), t_ns)
        truth = sim.last_fix
        errs.append(truth)
    assert len(fixes) == 600 and src.stats.rejected == 0  # the last one ends with its VTG
    assert src.assembler.cycle_ender == "VTG"
    dn, de, du = [], [], []
    for fix, truth in zip(fixes, errs):
        assert fix.time_utc == truth.utc.replace(microsecond=truth.utc.microsecond // 10000 * 10000)
        assert fix.fix_type == GpsFixType.FIX_3D and 10 <= fix.satellites <= 14
        assert 0.8 <= fix.hdop <= 1.2 and fix.geoid_sep_m == 25.0
        assert fix.lat_deg == pytest.approx(truth.reported_lat_deg, abs=2e-9)  # 7-digit minutes
        assert fix.alt_msl_m == pytest.approx(truth.reported_alt_msl_m, abs=1e-3)
        dn.append((fix.lat_deg - truth.lat_deg) * 111_000)
        de.append((fix.lon_deg - truth.lon_deg) * 111_000 * math.cos(math.radians(37.5665)))
        du.append(fix.alt_msl_m - truth.alt_msl_m)
        assert fix.h_acc_m == pytest.approx(math.hypot(0.95, 0.95), abs=0.02)
    # Errors are metres, not tens of metres, and correlated (GM, tau 45 s).
    assert max(abs(x) for x in dn + de) < 5.0 and max(abs(x) for x in du) < 10.0
    assert abs(dn[10] - dn[11]) < 1.5
    # Epochs sit on whole 200 ms of UTC; the first one follows utc_at_t0.
    assert fixes[0].time_utc.microsecond % 200_000 == 0
    # The walk has begun by the end: speed ~1.4 m/s from the course/speed fields.
    assert fixes[-1].speed_m_s == pytest.approx(1.4, abs=0.3)


def test_sim_cold_start_and_jump():
    sim = _sim(clock=lambda: 0, t0_ns=0, rate_hz=1.0, cold_start_s=3.0, seed=2)
    src = GpsSerialSource("/dev/null")
    fixes = []
    for k in range(sim._k_next, sim._k_next + 8):
        if k == sim._k_next + 6:
            sim.set_jump_m(100.0, 0.0)
        t_ns, utc = sim.epoch_time_ns(k)
        fixes += src.feed_bytes(sim.epoch_bytes(t_ns, utc), t_ns)
    types = [f.fix_type for f in fixes]
    assert types[:3] == [GpsFixType.NO_FIX] * 3 and set(types[3:]) == {GpsFixType.FIX_3D}
    assert fixes[0].time_utc is not None and not fixes[0].has_position
    jump_m = (fixes[6].lat_deg - fixes[5].lat_deg) * 111_000
    assert jump_m == pytest.approx(100.0, abs=5.0)


def _wait(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _running_source(port):
    """A ``GpsSerialSource.run`` thread on ``port`` at 115200 (``conftest.running_gps_source``)."""
    return running_gps_source(port, join_timeout_s=5.0, baudrate=115200)


def test_serial_source_over_a_real_pty():
    sim = _sim(rate_hz=10.0, seed=3)
    sim.start()
    try:
        assert sim.port_path and os.path.exists(sim.port_path)
        with _running_source(sim.port_path) as (src, fixes):
            assert _wait(lambda: len(fixes) >= 10), src.stats
    finally:
        sim.stop()
    assert src.stats.rejected == 0
    for fix in fixes:
        t_epoch_ns = sim.t0_ns + (fix.time_utc - sim.utc_at_t0) // timedelta(microseconds=1) * 1000
        lag_ns = fix.t_mono_ns - t_epoch_ns
        assert -10_000_000 <= lag_ns < 500_000_000  # received just after the measurement
        lat, lon, alt = sim.truth_geodetic(t_epoch_ns)
        assert abs(fix.lat_deg - lat) * 111_000 < 8.0 and abs(fix.alt_msl_m - alt) < 15.0
    times = [f.time_utc for f in fixes]
    assert all(b - a == timedelta(milliseconds=100) for a, b in zip(times, times[1:]))


def test_serial_source_survives_unplug_and_replug_through_the_stable_link(tmp_path):
    link = tmp_path / "gps-by-id"
    sim = _sim(rate_hz=10.0, seed=4, link_path=link)
    sim.start()
    try:
        first_path = sim.port_path
        assert os.path.realpath(link) == first_path
        with _running_source(str(link)) as (src, fixes):
            assert _wait(lambda: len(fixes) >= 3), src.stats
            sim.close_port()
            assert _wait(lambda: src.stats.disconnects >= 1)
            n_before = len(fixes)
            time.sleep(0.3)  # the device stays away for a while
            new_path = sim.reopen_port()
            assert os.path.realpath(link) == new_path == sim.port_path
            assert _wait(lambda: len(fixes) >= n_before + 5), src.stats
            # noise on the line is counted and skipped
            sim.inject_bytes(b"\x00\xff garbage \xfe\r\n$GPGGA,broken*00\r\n")
            assert _wait(lambda: src.stats.rejected >= 2)
            n = len(fixes)
            assert _wait(lambda: len(fixes) >= n + 3)
            # a frozen receiver repeats its last epoch verbatim
            sim.set_frozen(True)
            time.sleep(0.25)
            n = len(fixes)
            assert _wait(lambda: len(fixes) >= n + 3)
            assert len({f.time_utc for f in fixes[n:]}) == 1
            sim.set_frozen(False)
    finally:
        sim.stop()
    assert src.stats.opens >= 2 and src.stats.disconnects >= 1
    assert not link.exists()


def test_an_unplugged_receiver_s_pty_number_taken_by_another_device_is_never_read(tmp_path):
    """The unplug removes the stable link, as udev does. The kernel hands the freed
    ``/dev/pts/N`` to the next pty opened (here another receiver, elsewhere a parallel
    test's), and a link left behind made the reader take that device's stream for the
    unplugged one: the cause of the short unplugs and late "GPS regained" (issue 18)."""
    link = tmp_path / "gps-by-id"
    sim = _sim(rate_hz=10.0, seed=4, link_path=link)
    sim.start()
    other = None
    try:
        with _running_source(str(link)) as (src, fixes):
            assert _wait(lambda: len(fixes) >= 3), src.stats
            old_pts = sim.port_path
            sim.close_port()
            assert not os.path.lexists(link)  # unplugged: the by-id name is gone
            assert _wait(lambda: src.stats.disconnects >= 1)
            time.sleep(0.3)  # the reader has closed the old pty: its number is free
            n_before = len(fixes)
            other = SimGpsReceiver(make_trajectory("static"), -33.8688, 151.2093, 30.0,
                                   rate_hz=10.0, seed=9)
            other.start()
            reused = other.port_path == old_pts
            time.sleep(1.5)
            assert len(fixes) == n_before, ("read another device through the unplugged link",
                                            reused, fixes[n_before:][:2])
            sim.reopen_port()
            assert _wait(lambda: len(fixes) >= n_before + 5), src.stats
            assert all(abs(f.lat_deg - 37.5665) < 0.01 for f in fixes[n_before:])
    finally:
        sim.stop()
        if other is not None:
            other.stop()


def test_writer_never_blocks_when_nobody_reads():
    sim = _sim(rate_hz=10.0)
    sim.start()
    try:
        t = time.monotonic()
        for _ in range(20):
            sim.inject_bytes(b"x" * 4096)  # far more than a pty buffer holds
        assert time.monotonic() - t < 2.0
        assert sim.bytes_dropped > 0
        n = sim.epochs_written
        assert _wait(lambda: sim.epochs_written >= n + 3)  # the writer thread still runs
    finally:
        sim.stop()
