"""DroneCAN GNSS source: Fix2/Auxiliary decoding (pure) and a round trip on python-can's
in-process ``virtual`` bus, where a second, real dronecan node (node id 42) broadcasts
messages serialised by dronecan itself and our passive source decodes them."""

import math
import struct
import threading
import time
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

import dronecan
import pytest

from drivers.dronecan_gnss import (
    DroneCanGnssSource,
    _DronecanBusAdapter,
    covariance_diagonal,
    fix2_fix_type,
    fix2_to_gps_fix,
    gnss_time_to_utc,
    open_dronecan_node,
)
from drivers.errors import DeviceNotFound
from drivers.samples import GpsFixType

GNSS = dronecan.uavcan.equipment.gnss
T_UTC = datetime(2026, 3, 1, 12, 0, 0, 250_000, tzinfo=timezone.utc)
T_UTC_US = int((T_UTC - datetime(1970, 1, 1, tzinfo=timezone.utc)).total_seconds()) * 1_000_000 + 250_000


def f16(x: float) -> float:
    return struct.unpack("<e", struct.pack("<e", x))[0]


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.mark.parametrize("status,mode,sub,expected", [
    (0, 0, 0, GpsFixType.NO_FIX), (1, 0, 0, GpsFixType.NO_FIX), (2, 0, 0, GpsFixType.FIX_2D),
    (2, 1, 0, GpsFixType.FIX_2D), (2, 2, 1, GpsFixType.FIX_2D), (3, 0, 0, GpsFixType.FIX_3D),
    (3, 1, 0, GpsFixType.DGPS), (3, 1, 1, GpsFixType.DGPS), (3, 2, 0, GpsFixType.RTK_FLOAT),
    (3, 2, 1, GpsFixType.RTK_FIXED), (3, 3, 0, GpsFixType.PPP), (3, 9, 0, GpsFixType.FIX_3D),
])
def test_status_mode_submode_to_fix_type(status, mode, sub, expected):
    assert fix2_fix_type(status, mode, sub) == expected


@pytest.mark.parametrize("standard,leap,offset_s", [
    (2, 0, 0), (2, 27, 0), (3, 27, 18), (3, 0, 18), (1, 27, 37), (1, 0, 37),
])
def test_time_standards_to_utc(standard, leap, offset_s):
    assert gnss_time_to_utc(T_UTC_US + offset_s * 1_000_000, standard, leap) == T_UTC


def test_unknown_time_and_covariance_forms():
    assert gnss_time_to_utc(T_UTC_US, 0, 27) is None and gnss_time_to_utc(0, 2, 0) is None
    assert covariance_diagonal([]) is None
    assert covariance_diagonal([2.0]) == [2.0] * 6
    assert covariance_diagonal([1, 2, 3, 4, 5, float("nan")]) == [1, 2, 3, 4, 5, None]
    full = [0.0] * 36
    for k, i in enumerate((0, 7, 14, 21, 28, 35)):
        full[i] = k + 1.0
    assert covariance_diagonal(full) == [1, 2, 3, 4, 5, 6]
    assert covariance_diagonal([1.0, 2.0]) is None  # not a UAVCAN form: unknown


def test_time_only_status_has_no_position():
    msg = SimpleNamespace(status=1, mode=0, sub_mode=0, ned_velocity=[0, 0, 0], covariance=[],
                          height_msl_mm=0, height_ellipsoid_mm=0, latitude_deg_1e8=0,
                          longitude_deg_1e8=0, sats_used=3, num_leap_seconds=0,
                          gnss_time_standard=2, gnss_timestamp=SimpleNamespace(usec=T_UTC_US))
    fix = fix2_to_gps_fix(msg, 7)
    assert fix.fix_type == GpsFixType.NO_FIX and fix.time_utc == T_UTC
    assert fix.lat_deg is None and fix.alt_msl_m is None and fix.vel_ned_m_s is None
    assert fix.h_acc_m is None and not fix.has_position


def test_adapter_converts_ms_timeouts_and_ignores_missing_flush():
    calls = []

    class Bus:
        def recv(self, timeout=None):
            calls.append(timeout)

        def flush_tx_buffer(self):
            raise NotImplementedError

        channel_info = "fake"

    a = _DronecanBusAdapter(Bus())
    a.recv(timeout=100)  # dronecan means 0.1 s
    a.recv(timeout=-1)  # dronecan's "None": block
    a.flush_tx_buffer()
    assert calls == [0.1, None] and a.channel_info == "fake"


def make_fix2(i: int):
    m = GNSS.Fix2()
    m.latitude_deg_1e8 = 5251480916 + 1000 * i
    m.longitude_deg_1e8 = -1346426516 - 777 * i
    m.height_ellipsoid_mm = 104_700 + i
    m.height_msl_mm = 62_600 + i
    m.ned_velocity = [1.1 + i, -2.2, 0.3]
    m.sats_used = 12 + i
    m.status, m.mode, m.sub_mode = [(3, 2, 1), (3, 2, 0), (3, 1, 1), (2, 0, 0), (3, 0, 0)][i % 5]
    m.covariance = [0.25, 0.36, 1.21, 0.01, 0.02, 0.04]
    m.gnss_time_standard = 3  # GPS time
    m.num_leap_seconds = 27
    m.gnss_timestamp.usec = T_UTC_US + 18_000_000 + 200_000 * i
    return m


def test_fix2_round_trip_over_virtual_bus_field_by_field():
    channel = f"gnss-{time.monotonic_ns()}"
    src = DroneCanGnssSource(channel, interface="virtual", spin_timeout_s=0.02)
    got, stop = [], threading.Event()
    th = threading.Thread(target=src.run, args=(stop, got.append), daemon=True)
    th.start()
    deadline = time.monotonic() + 5
    while not src.is_open and time.monotonic() < deadline:
        time.sleep(0.01)
    tx, _ = open_dronecan_node(channel, "virtual", node_id=42)
    other, _ = open_dronecan_node(channel, "virtual", node_id=43)
    try:
        aux = GNSS.Auxiliary()
        aux.hdop, aux.vdop, aux.sats_visible, aux.sats_used = 0.93, 1.29, 20, 12
        for k in ("gdop", "pdop", "tdop", "ndop", "edop"):
            setattr(aux, k, float("nan"))
        tx.broadcast(aux)
        tx.spin(0.05)
        sent = [make_fix2(i) for i in range(5)]
        for m in sent:
            tx.broadcast(m)
            tx.spin(0.02)  # the writer thread sends; feedback drained
        other.broadcast(make_fix2(9))  # a second GNSS node: also decoded, tagged by id
        other.spin(0.02)
        while len(got) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        th.join(5)
        tx.close()
        other.close()
    assert not th.is_alive()
    assert len(got) == 6, (got, src.stats)
    assert src.stats.auxiliary == 1 and src.stats.fix2 == 6 and src.stats.bus_errors == 0
    expected_types = [GpsFixType.RTK_FIXED, GpsFixType.RTK_FLOAT, GpsFixType.DGPS,
                      GpsFixType.FIX_2D, GpsFixType.FIX_3D]
    for i, (m, fix) in enumerate(zip(sent, got)):
        assert fix.source == "dronecan:42"
        assert fix.fix_type == expected_types[i]
        assert fix.lat_deg == (5251480916 + 1000 * i) / 1e8
        assert fix.lon_deg == (-1346426516 - 777 * i) / 1e8
        if m.status == 3:
            assert fix.alt_msl_m == (62_600 + i) / 1000 and fix.geoid_sep_m == 42.1
        else:
            assert fix.alt_msl_m is None and fix.geoid_sep_m is None
        vn, ve, vd = f32(1.1 + i), f32(-2.2), f32(0.3)
        assert fix.vel_ned_m_s == (vn, ve, vd)
        assert fix.speed_m_s == pytest.approx(math.hypot(vn, ve))
        assert fix.course_deg == pytest.approx(math.degrees(math.atan2(ve, vn)) % 360)
        assert fix.satellites == 12 + i
        assert fix.time_utc == T_UTC + timedelta(microseconds=200_000 * i)  # GPS - 18 s
        assert fix.hdop == f16(0.93) and fix.vdop == f16(1.29)
        assert fix.h_acc_m == pytest.approx(math.sqrt(f16(0.25) + f16(0.36)))
        assert fix.v_acc_m == pytest.approx(math.sqrt(f16(1.21)))
        assert fix.s_acc_m_s == pytest.approx(math.sqrt((f16(0.01) + f16(0.02) + f16(0.04)) / 3))
        assert fix.has_position
    assert got[5].source == "dronecan:43" and got[5].hdop is None  # no Auxiliary from 43
    assert all(a.t_mono_ns <= b.t_mono_ns for a, b in zip(got, got[1:]))


def test_source_node_filter_and_poll_honours_its_timeout():
    channel = f"gnss-{time.monotonic_ns()}"
    src = DroneCanGnssSource(channel, interface="virtual", source_node_id=42, spin_timeout_s=0.05)
    src.open()
    tx, _ = open_dronecan_node(channel, "virtual", node_id=43)
    try:
        t0 = time.monotonic()
        assert src.poll() == []
        assert time.monotonic() - t0 < 0.5  # dronecan alone would wait 50 s (ms as s)
        tx.broadcast(make_fix2(0))
        tx.spin(0.05)
        fixes = []
        for _ in range(10):
            fixes += src.poll()
        assert fixes == [] and src.stats.ignored_nodes == 1
    finally:
        tx.close()
        src.close()


def test_unopenable_bus_raises_device_not_found_and_run_survives():
    src = DroneCanGnssSource("can-does-not-exist-0", interface="socketcan")
    with pytest.raises(DeviceNotFound):
        src.open()
    stop = threading.Event()
    th = threading.Thread(target=src.run, args=(stop, lambda f: None), daemon=True)
    th.start()
    time.sleep(0.35)
    stop.set()
    th.join(5)
    assert not th.is_alive() and src.stats.open_failures >= 3
    with pytest.raises(ValueError):
        DroneCanGnssSource("x", node_id=0)
