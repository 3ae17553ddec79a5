"""The shared driver machinery: one Source loop (reopen with backoff, the plausibility
gate), one line framer and one timestamp rule (a line or frame is stamped with the receive
time of its first byte, in the line reader and in the mixed NMEA/UBX stream alike)."""

import math
import threading
from datetime import datetime, timezone

import pytest

from drivers import plausible as P
from drivers.errors import DeviceNotFound
from drivers.framing import ChunkClock, LineFramer
from drivers.gps_serial import GpsSerialSource
from drivers.samples import GpsFix, GpsFixType
from drivers.source import Source, run_source

T = datetime(2026, 3, 1, 12, 0, 0, tzinfo=timezone.utc)


def fix(**kw):
    base = dict(t_mono_ns=1, time_utc=T, fix_type=GpsFixType.FIX_3D, lat_deg=52.5, lon_deg=13.4,
                alt_msl_m=40.0, geoid_sep_m=40.0, vel_ned_m_s=(1.0, 2.0, None), speed_m_s=2.2,
                course_deg=63.0, satellites=12, hdop=0.8, vdop=1.2, h_acc_m=1.5, v_acc_m=3.0,
                s_acc_m_s=0.2, source="test")
    base.update(kw)
    return GpsFix(**base)


# --- the plausibility gate ---------------------------------------------------------------

@pytest.mark.parametrize("field,value", [
    ("lat_deg", 90.0000001), ("lat_deg", -3.6e11), ("lon_deg", 180.5), ("lon_deg", 1.4e12),
    ("alt_msl_m", P.ALT_MAX_M + 1), ("alt_msl_m", P.ALT_MIN_M - 1), ("alt_msl_m", math.nan),
    ("speed_m_s", 5.6e10), ("speed_m_s", P.SPEED_MAX_M_S + 0.1), ("speed_m_s", -1.0),
    ("vel_ned_m_s", (600.0, 0.0, None)), ("vel_ned_m_s", (400.0, 400.0, None)),
    ("vel_ned_m_s", (1.0, 1.0, math.inf)), ("vel_ned_m_s", (1.0, 1.0, -900.0)),
    ("hdop", -0.1), ("vdop", math.inf), ("hdop", 6e96), ("h_acc_m", -1.0), ("v_acc_m", math.nan),
    ("s_acc_m_s", -0.5), ("geoid_sep_m", 400.0), ("course_deg", 360.0), ("course_deg", -1.0),
    ("satellites", -1), ("satellites", 9_000_000_000),
])
def test_each_implausible_value_rejects_the_fix(field, value):
    gate = P.FixGate()
    f = fix(**{field: value})
    assert P.implausible(f) == field
    assert gate.check(f) is None and gate.rejected == {field: 1} and gate.passed == 0


def test_limits_themselves_and_unknowns_pass():
    ok = [fix(), fix(lat_deg=-90.0, lon_deg=180.0), fix(alt_msl_m=P.ALT_MAX_M, speed_m_s=P.SPEED_MAX_M_S),
          fix(alt_msl_m=-430.0, hdop=99.99, vdop=0.0), fix(vel_ned_m_s=(-515.0, 0.0, 515.0)),
          fix(fix_type=GpsFixType.NO_FIX, lat_deg=None, lon_deg=None, alt_msl_m=None, hdop=None,
              vel_ned_m_s=None, speed_m_s=None, course_deg=None, satellites=None)]
    gate = P.FixGate()
    assert [gate.check(f) for f in ok] == ok and gate.passed == len(ok) and not gate.rejected


@pytest.mark.parametrize("ft", [GpsFixType.FIX_3D, GpsFixType.DGPS, GpsFixType.RTK_FIXED,
                                GpsFixType.RTK_FLOAT, GpsFixType.STATIC, GpsFixType.PPP])
def test_a_fix_without_altitude_is_never_3d(ft):
    gate = P.FixGate()
    out = gate.check(fix(fix_type=ft, alt_msl_m=None))
    assert out.fix_type == GpsFixType.FIX_2D and gate.lowered_to_2d == 1
    assert gate.check(fix(fix_type=GpsFixType.FIX_2D, alt_msl_m=None)).fix_type == GpsFixType.FIX_2D
    assert gate.lowered_to_2d == 1


def test_gps_decode_of_a_dgps_gga_without_altitude_says_2d():
    """saab-r4.log: GGA quality 2 (DGPS) with an empty altitude; gpsd's .chk says mode 2."""
    from companion.gps_decode import decode_file
    from conftest import corpus

    fixes, counts = decode_file(corpus("saab-r4.log"))
    with_pos = [f for f in fixes if f.has_position]
    assert with_pos and all(f.alt_msl_m is None for f in with_pos)
    assert all(f.fix_type == GpsFixType.FIX_2D for f in with_pos)
    assert counts["lowered_to_2d"] == len(with_pos)


# --- one Source loop -------------------------------------------------------------------

class FakeSource:
    FAILURES = (OSError,)
    latency_s = 0.0

    def __init__(self, script):
        self.script = list(script)  # per poll: a list of items, or an exception
        self.is_open = False
        self.opens = self.failures = self.closes = 0
        self.n = 0

    def open(self):
        if self.opens == 0 and self.script and self.script[0] == "refuse":
            self.script.pop(0)
            self.opens += 1
            raise DeviceNotFound("not yet")
        self.opens += 1
        self.is_open = True

    def poll(self):
        if not self.script:
            return []
        x = self.script.pop(0)
        if isinstance(x, BaseException):
            raise x
        self.n += len(x)
        return x

    def close(self):
        self.closes += 1
        self.is_open = False

    def on_failure(self, exc):
        self.failures += 1

    def progress(self):
        return self.n


def test_run_source_reopens_after_failures_and_gates_fixes():
    good, bad = fix(t_mono_ns=5), fix(lat_deg=3.6e11)
    src = FakeSource(["refuse", [good], OSError("gone"), [bad, fix(t_mono_ns=6, alt_msl_m=None)], [7]])
    assert isinstance(src, Source)
    gate, got, stop = P.FixGate(), [], threading.Event()

    def emit(x):
        got.append(x)
        if len(got) == 3:
            stop.set()

    th = threading.Thread(target=run_source, args=(src, stop, emit), kwargs={"gate": gate}, daemon=True)
    th.start()
    th.join(10)
    assert not th.is_alive()
    assert got[0] == good and got[1].fix_type == GpsFixType.FIX_2D and got[2] == 7  # non-fixes pass as is
    assert gate.rejected == {"lat_deg": 1}
    assert src.opens == 3 and src.failures == 1 and src.closes >= 2  # refused, failed, reopened


def test_real_sources_satisfy_the_protocol(tmp_path):
    from drivers.dronecan_gnss import DroneCanGnssSource
    from drivers.gpsd_client import GpsdSource
    from drivers.iio import IioMpu9150Source

    for s in (GpsSerialSource(str(tmp_path / "tty"), latency_s=0.1), GpsdSource(latency_s=0.1),
              DroneCanGnssSource("can0", latency_s=0.1), IioMpu9150Source(sysfs_root=tmp_path)):
        assert isinstance(s, Source), type(s)
        assert s.latency_s in (0.0, 0.1) and not s.is_open


# --- one framer, one timestamp rule ------------------------------------------------------

def test_chunk_clock_gives_each_byte_its_read_time():
    c = ChunkClock()
    c.append(3, 10)
    c.append(4, 20)
    assert [c.time_at(i) for i in range(7)] == [10, 10, 10, 20, 20, 20, 20]
    c.consume(2)
    assert [c.time_at(i) for i in range(5)] == [10, 20, 20, 20, 20]
    c.consume(1)
    c.append(1, 30)
    assert [c.time_at(i) for i in range(5)] == [20, 20, 20, 20, 30]
    c.consume(5)
    assert c.time_at(0) is None


def test_line_framer_stamps_the_first_byte_and_drops_overlong():
    f = LineFramer(16)
    assert f.feed(b"$GP", 1) == []
    assert f.feed(b"ABC\r\n$X", 2) == [(b"$GPABC\r\n", 1)]
    assert f.feed(b"Y\n", 3) == [(b"$XY\n", 2)]
    assert f.feed(b"0123456789abcdefXYZ", 4) == [] and f.overlong == 1
    j = LineFramer(64, cr_ends_line=False)
    assert j.feed(b'{"a":1}\r', 5) == [] and j.feed(b"\n", 6) == [(b'{"a":1}\r\n', 5)]


def nmea(body: str) -> bytes:
    x = 0
    for b in body.encode():
        x ^= b
    return f"${body}*{x:02X}\r\n".encode()


def epoch(hhmmss: str) -> bytes:
    return (nmea(f"GPGGA,{hhmmss},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
            + nmea(f"GPRMC,{hhmmss},A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W"))


@pytest.mark.parametrize("protocol", ["nmea", "auto"])
def test_line_reader_and_mixed_stream_stamp_alike(protocol):
    """An epoch whose first sentence arrives over three reads (t = 100, 200, 300) is stamped
    100 by the NMEA line reader and by the mixed NMEA/UBX stream alike (the mixed stream
    used to stamp it 200: the read that completed the sentence)."""
    src = GpsSerialSource("/dev/null", protocol=protocol)
    first = epoch("123519")
    out = []
    for t, part in ((100, first[:20]), (200, first[20:90]), (300, first[90:])):
        out += src.feed_bytes(part, t)
    for t, tod in ((400, "123520"), (500, "123521"), (600, "123522")):
        out += src.feed_bytes(epoch(tod), t)
    assert [f.t_mono_ns for f in out][:3] == [100, 400, 500], [(f.t_mono_ns, f.time_utc) for f in out]


def test_echo_sounder_stream_fixes_name_the_receiver_and_are_2d_without_altitude():
    """bundg_zeus_9.log: a chartplotter's NMEA mix, the echo sounder's SD sentences among the
    GPS's; epochs without a GGA (RMC + GLL only) have no altitude: 2D (gpsd's .chk carries
    mode 3 over from the GSA), and the position is the GP talker's, not "SD"."""
    from companion.gps_decode import decode_file
    from conftest import corpus

    fixes, _ = decode_file(corpus("bundg_zeus_9.log"))
    assert len(fixes) > 100
    assert all(f.source == "nmea:GP" for f in fixes), {f.source for f in fixes}
    assert all((f.alt_msl_m is None) == (f.fix_type <= GpsFixType.FIX_2D) for f in fixes if f.has_position)
    assert any(f.alt_msl_m is None and f.fix_type == GpsFixType.FIX_2D for f in fixes)
