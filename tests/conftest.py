import contextlib
import math
import os
import socket
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import pytest

# pymavlink picks its MAVLink version at import: the tests listen with MAVLink 2 like the daemon.
os.environ.setdefault("MAVLINK20", "1")

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path | None:
    """The shared data folder beside the repository (``benchmarks.shared_data``), or None."""
    from benchmarks.shared_data import shared_dir as _shared

    cand = _shared()
    return cand if cand.is_dir() else None


def corpus(name: str, kind: str = "nmea") -> Path:
    """A gpsd regression capture from ``shared/corpus/gpsd/KIND/NAME``; skips with the
    reason where the shared folder is absent."""
    import pytest

    base = shared_dir()
    path = base / "corpus" / "gpsd" / kind / name if base else None
    if path is None or not path.is_file():
        pytest.skip(f"gpsd corpus capture {kind}/{name} not available (needs the shared folder beside the repository)")
    return path


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def companion_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


def demo_cmd(log_dir: Path, duration_s: float) -> list[str]:
    """``companion demo`` recording into ``log_dir``, MAVLink out to a free local UDP port."""
    return companion_cmd("demo", "--duration", f"{duration_s:g}", "--endpoint",
                         f"udpout:127.0.0.1:{free_udp_port()}", "--log-dir", str(log_dir))


# --- MAVLink tests (tests/test_mavlink_*.py) ---------------------------------------------
NAV_T0_UTC = datetime(2026, 3, 1, 12, 0, 0, 250_000, tzinfo=timezone.utc)


def make_nav_estimate(**kw):
    """A healthy 3D-fix ``NavEstimate`` (Sydney, 5 m/s NE, heading 135 deg); ``kw`` overrides."""
    from fusion.estimate import NavEstimate

    base = dict(
        t_mono_ns=1, lat_deg=-33.8567844, lon_deg=151.2152967, alt_msl_m=12.25,
        vel_ned_m_s=(3.0, 4.0, -0.5), quat_wxyz=(1.0, 0.0, 0.0, 0.0), roll_rad=0.1,
        pitch_rad=-0.05, yaw_rad=math.radians(135.0), rate_body_rad_s=(0.01, 0.02, -0.03),
        pos_std_ned_m=(0.9, 1.2, 2.0), vel_std_ned_m_s=(0.1, 0.2, 0.2), fix_type=3,
        satellites=12, hdop=0.7, vdop=1.1, time_utc=NAV_T0_UTC,
        heading_valid=True, attitude_valid=True, dead_reckoning=False, profile="robust",
    )
    base.update(kw)
    return NavEstimate(**base)


def drain(conn, timeout_s: float = 0.5, want: int | None = None) -> list:
    """Receive MAVLink messages (BAD_DATA left out) until ``want`` arrived or nothing came
    for ``timeout_s``."""
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is None:
            continue
        if m.get_type() != "BAD_DATA":
            out.append(m)
            deadline = time.monotonic() + timeout_s
        if want is not None and len(out) >= want:
            break
    return out


def assert_fields_equal(got: dict, expected: dict, rel=1e-6):
    """Decoded MAVLink fields vs the built ones: floats to float32 precision, NaN as NaN."""
    for k, v in expected.items():
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(got[k]), k
        elif isinstance(v, float):
            assert got[k] == pytest.approx(v, rel=rel, abs=1e-6), k  # float32 on the wire
        else:
            assert got[k] == v, k


# Real-time cadence in real-process tests. The suite runs three workers on CI's two cores,
# so any process here can be descheduled for a few hundred ms at a time: one late message
# is the machine, not the daemon. What a test can prove is that nothing STALLS (no gap near
# the length of the fault it injects) and that late gaps stay rare; the real-time jitter
# itself is measured by benchmarks.latency ("gap" rows). ArduPilot itself judges GPS health
# on the AVERAGE interval (~215 ms, FIELD-NOTES), so a rare late message is harmless there.
STALL_S = 1.0  # a gap this long is a stall, never jitter: the faults injected last >= 2 s
LATE_FRACTION_MAX = 0.03  # at most this share of the gaps may exceed the test's limit


def assert_steady_cadence(times_s, limit_s: float, *, stall_s: float = STALL_S,
                          late_fraction_max: float = LATE_FRACTION_MAX) -> None:
    """Arrival (or send) times of a periodic message: no gap reaches ``stall_s``, and at
    most ``late_fraction_max`` of the gaps exceed ``limit_s``."""
    t = sorted(float(x) for x in times_s)
    assert len(t) >= 10, f"only {len(t)} messages"
    gaps = [b - a for a, b in zip(t, t[1:])]
    worst = max(gaps)
    assert worst < stall_s, f"stalled: a {worst:.3f} s gap at t={t[gaps.index(worst)]:.2f} s"
    late = [round(g, 3) for g in gaps if g > limit_s]
    assert len(late) <= late_fraction_max * len(gaps), (
        f"{len(late)} of {len(gaps)} gaps over {limit_s} s: {late}")


@contextlib.contextmanager
def running_gps_source(port, join_timeout_s: float = 10.0, **kw):
    """A real ``GpsSerialSource`` (keyword arguments as its own) with its ``run`` thread
    on ``port``: yields (source, fixes so far); stopped, and checked to have ended, when
    the block is left."""
    from drivers.gps_serial import GpsSerialSource

    src = GpsSerialSource(port, **kw)
    fixes, stop = [], threading.Event()
    th = threading.Thread(target=src.run, args=(stop, fixes.append), daemon=True)
    th.start()
    try:
        yield src, fixes
    finally:
        stop.set()
        th.join(timeout=join_timeout_s)
    assert not th.is_alive()


@pytest.fixture
def peer():
    """``make(**bridge_kw) -> (rx, bridge)``: a real pymavlink listener on a free UDP port
    and a ``MavlinkBridge`` sending to it; both closed after the test."""
    from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
    from pymavlink import mavutil

    conns = []

    def make(**bridge_kw):
        port = free_udp_port()
        rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")], **bridge_kw)
        conns.append((rx, bridge))
        return rx, bridge

    yield make
    for rx, bridge in conns:
        bridge.close()
        rx.close()
