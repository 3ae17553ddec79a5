"""The bridge on real sockets, checked by independent pymavlink peers."""

import os
import pty
import socket
import subprocess
import sys
import time
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import REPO, drain, free_tcp_port, free_udp_port, make_nav_estimate
from fusion.estimate import NavEstimate
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
from mavlink_bridge.messages import attitude_fields, gps_input_fields, heartbeat_fields
from pymavlink import mavutil

MS = 1_000_000  # ns per ms


def make_est(**kw) -> NavEstimate:
    return make_nav_estimate(**{"vel_ned_m_s": (1.0, 2.0, -0.5),
                                "vel_std_ned_m_s": (0.1, 0.1, 0.15), **kw})


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 1_000 * 1_000_000_000

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, s: float) -> None:
        self.t_ns += int(s * 1e9)


@pytest.fixture
def udp_pair():
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    ep = MavlinkEndpoint(f"udpout:127.0.0.1:{port}")
    yield rx, ep
    ep.close()
    rx.close()


def test_mavlink2_selected_by_package_import():
    assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == "2.0"
    assert "yaw" in mavutil.mavlink.MAVLink_gps_input_message.fieldnames


@pytest.mark.parametrize("order", ["bridge-first", "pymavlink-first"])
def test_mavlink2_regardless_of_import_order(order):
    imports = ("import mavlink_bridge.link; from pymavlink import mavutil"
               if order == "bridge-first"
               else "from pymavlink import mavutil; import mavlink_bridge.link")
    code = (f"{imports}\n"
            "import mavlink_bridge.link as L\n"
            "ep = L.MavlinkEndpoint('udpout:127.0.0.1:9')\n"
            "m = ep.conn.mav.gps_input_encode(**{k: 0 for k in "
            "mavutil.mavlink.MAVLink_gps_input_message.fieldnames})\n"
            "print(m.pack(ep.conn.mav)[0], 'yaw' in m.fieldnames)\n")
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=30, check=True).stdout.split()
    assert out == ["253", "True"]


def test_heartbeat_gps_input_attitude_decoded_by_independent_peer(udp_pair):
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep], gps_id=0)
    est = make_est()
    sent = bridge.tick(5_000 * MS, est, time_boot_ms=4321)
    assert [n for n, _ in sent] == ["HEARTBEAT", "GPS_INPUT", "ATTITUDE"]
    msgs = {m.get_type(): m for m in drain(rx, want=3)}
    assert set(msgs) == {"HEARTBEAT", "GPS_INPUT", "ATTITUDE"}
    for m in msgs.values():
        assert m.get_msgbuf()[0] == 0xFD  # MAVLink 2 frame
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
    hb = msgs["HEARTBEAT"]
    assert (hb.type, hb.autopilot, hb.system_status) == (18, 8, 4)

    expected = gps_input_fields(est, gps_id=0)
    assert dict(sent)["GPS_INPUT"] == expected
    got = msgs["GPS_INPUT"].to_dict()
    for k, v in expected.items():
        if isinstance(v, float):
            assert got[k] == pytest.approx(v, rel=1e-6, abs=1e-6), k  # float32 on the wire
        else:
            assert got[k] == v, k
    assert got["yaw"] == 13500

    att = msgs["ATTITUDE"].to_dict()
    for k, v in attitude_fields(est, 4321).items():
        assert att[k] == pytest.approx(v, rel=1e-6, abs=1e-7), k
    assert ep.stats.sent == 3 and ep.stats.send_errors == 0


def test_rates_from_synthetic_time(udp_pair):
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep], attitude_rate_hz=10.0, gps_input_rate_hz=5.0,
                           heartbeat_rate_hz=1.0)
    est = make_est()
    returned: Counter[str] = Counter()
    t0 = 777 * MS
    for i in range(1000):  # 100 Hz for 10 s
        for name, _ in bridge.tick(t0 + i * 10 * MS, est, i * 10):
            returned[name] += 1
    got = Counter(m.get_type() for m in drain(rx, timeout_s=0.3))
    for counts in (returned, got, bridge.counts):
        assert abs(counts["GPS_INPUT"] - 50) <= 1
        assert abs(counts["ATTITUDE"] - 100) <= 1
        assert abs(counts["HEARTBEAT"] - 10) <= 1


def test_estimate_provider_called_once_and_only_when_a_message_needs_it(udp_pair):
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep], attitude_rate_hz=10.0, gps_input_rate_hz=5.0,
                           heartbeat_rate_hz=1.0)
    est = make_est()
    calls = []

    def provider():
        calls.append(1)
        return est

    ticks_with_estimate = 0
    for i in range(1000):  # 100 Hz for 10 s
        sent = {n for n, _ in bridge.tick(i * 10 * MS, provider, i * 10)}
        ticks_with_estimate += bool(sent & {"GPS_INPUT", "ATTITUDE"})
    # ATTITUDE at 10 Hz covers GPS_INPUT's 5 Hz ticks: one call per tick that sent either
    assert len(calls) == ticks_with_estimate
    assert abs(len(calls) - 100) <= 1
    assert abs(bridge.counts["GPS_INPUT"] - 50) <= 1 and abs(bridge.counts["HEARTBEAT"] - 10) <= 1


def test_hold_estimate_defers_estimate_messages_to_the_next_tick_only(udp_pair):
    """hold_estimate (the daemon: an IMU read is due within moments): ATTITUDE/GPS_INPUT
    due now wait, unconsumed, for the next tick without the hold; HEARTBEAT never waits;
    the rates are unchanged."""
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep], attitude_rate_hz=10.0, gps_input_rate_hz=10.0,
                           heartbeat_rate_hz=1.0)
    est = make_est()
    calls = []

    def provider():
        calls.append(1)
        return est

    first = bridge.tick(0, provider, 0, hold_estimate=True)
    assert [n for n, _ in first] == ["HEARTBEAT"] and not calls
    assert {n for n, _ in bridge.tick(2 * MS, provider, 2)} == {"GPS_INPUT", "ATTITUDE"}
    sent = Counter()
    for i in range(1, 1000):  # 10 s of ticks every 10 ms; every other one holds
        for n, _ in bridge.tick(i * 10 * MS, provider, i * 10, hold_estimate=bool(i % 2)):
            sent[n] += 1
    assert abs(sent["ATTITUDE"] - 99) <= 1 and abs(sent["GPS_INPUT"] - 99) <= 1
    assert abs(sent["HEARTBEAT"] - 9) <= 1


def test_schedule_even_spacing_and_reanchor():
    ep = MavlinkEndpoint(f"udpout:127.0.0.1:{free_udp_port()}")
    bridge = MavlinkBridge([ep], gps_input_rate_hz=5.0)
    est = make_est()
    times = []
    # jittery 100 Hz ticks, a 3 s stall, then more: no burst after the stall
    t = 0
    for i in range(600):
        t += (10 + (3 if i % 2 else -3)) * MS
        if i == 300:
            t += 3_000 * MS
        if any(n == "GPS_INPUT" for n, _ in bridge.tick(t, est, t // MS)):
            times.append(t)
    gaps = [(b - a) / MS for a, b in zip(times, times[1:])]
    assert min(gaps) >= 190 and max(g for g in gaps if g < 1000) <= 215
    assert sum(1 for g in gaps if g < 150) == 0  # no catch-up burst
    ep.close()


def test_no_estimate_sends_heartbeat_only_and_no_attitude_when_invalid(udp_pair):
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep])
    assert [n for n, _ in bridge.tick(0, None, 0)] == ["HEARTBEAT"]
    est = make_est(attitude_valid=False, fix_type=1, heading_valid=False)
    sent = dict(bridge.tick(1_000 * MS, est, 1000))
    assert set(sent) == {"HEARTBEAT", "GPS_INPUT"}
    assert sent["GPS_INPUT"]["fix_type"] == 1 and sent["GPS_INPUT"]["yaw"] == 0


def test_nan_estimate_counted_and_dropped(udp_pair):
    rx, ep = udp_pair
    bridge = MavlinkBridge([ep])
    sent = bridge.tick(0, make_est(lat_deg=float("nan"), roll_rad=float("inf")), 0)
    assert [n for n, _ in sent] == ["HEARTBEAT"]
    assert bridge.build_errors == {"GPS_INPUT": 1, "ATTITUDE": 1}


def test_tcp_client_connects_when_server_appears_and_reconnects():
    clock = FakeClock()
    port = free_tcp_port()
    ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}", clock_ns=clock)
    hb = heartbeat_fields()
    t = time.monotonic()
    assert not ep.connected and ep.stats.open_errors == 1
    assert ep.send("HEARTBEAT", hb) is False
    assert time.monotonic() - t < 0.5

    def send_until_connected():
        for _ in range(200):
            if ep.send("HEARTBEAT", hb):
                return True
            time.sleep(0.005)
        return False

    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}")
    try:
        assert ep.send("HEARTBEAT", hb) is False  # still backing off: no attempt yet
        clock.advance(0.6)
        assert send_until_connected()
        assert [m.get_type() for m in drain(server, want=1)] == ["HEARTBEAT"]
    finally:
        server.close()

    # the peer goes away: errors are counted, nothing raises, a reconnect is scheduled
    for _ in range(200):
        ep.poll()
        ep.send("HEARTBEAT", hb)
        if ep.stats.disconnects:
            break
        time.sleep(0.005)
    assert ep.stats.disconnects == 1 and not ep.connected

    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}")
    try:
        clock.advance(5.0)
        assert send_until_connected()
        assert "HEARTBEAT" in [m.get_type() for m in drain(server, want=1)]
        assert ep.stats.opens == 2
    finally:
        server.close()
        ep.close()


def test_tcpin_endpoint_serves_a_client():
    port = free_tcp_port()
    ep = MavlinkEndpoint(f"tcpin:127.0.0.1:{port}")
    try:
        assert ep.send("HEARTBEAT", heartbeat_fields()) is False  # no client yet
        assert ep.stats.dropped_no_peer == 1
        client = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}")
        try:
            for _ in range(100):
                ep.poll()  # accepts the client
                if ep.send("HEARTBEAT", heartbeat_fields()):
                    break
                time.sleep(0.005)
            assert [m.get_type() for m in drain(client, want=1)] == ["HEARTBEAT"]
        finally:
            client.close()
    finally:
        ep.close()


def test_dead_endpoints_never_raise_nor_block():
    good_port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{good_port}")
    eps = [
        MavlinkEndpoint(f"udpout:127.0.0.1:{free_udp_port()}"),  # nobody listens
        MavlinkEndpoint(f"tcp:127.0.0.1:{free_tcp_port()}"),  # refused
        MavlinkEndpoint(f"tcp:127.0.0.1:{free_tcp_port()}"),  # refused
        MavlinkEndpoint("/dev/ttyDOESNOTEXIST,57600"),
        MavlinkEndpoint("/dev/ttyDOESNOTEXIST2", baud=921600),
        MavlinkEndpoint(f"udpin:127.0.0.1:{free_udp_port()}"),  # no client yet
        MavlinkEndpoint(f"udpout:127.0.0.1:{good_port}"),
    ]
    bridge = MavlinkBridge(eps)
    est = make_est()
    t = time.monotonic()
    for i in range(300):
        bridge.tick(i * 10 * MS, est, i * 10)
    elapsed = time.monotonic() - t
    assert elapsed < 2.0
    got = Counter(m.get_type() for m in drain(rx, timeout_s=0.2))
    assert got["GPS_INPUT"] == bridge.counts["GPS_INPUT"] == 15
    assert got["HEARTBEAT"] == 3
    st_ = bridge.stats["endpoints"]
    assert st_[eps[-1].url]["sent"] == 3 + 15 + 30
    assert st_[eps[0].url]["sent"] == 48  # UDP cannot know nobody listens
    for ep in eps[1:6]:
        assert st_[ep.url]["sent"] == 0, (ep.url, st_[ep.url], ep.last_error)
    assert st_[eps[1].url]["open_errors"] >= 1
    assert st_[eps[3].url]["open_errors"] >= 1
    bridge.close()
    rx.close()


def test_tcp_connect_that_never_completes_does_not_block():
    # a listener that never accepts, with its queue full: further SYNs go unanswered
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(0)
    port = lsock.getsockname()[1]
    fillers = []
    for _ in range(3):
        c = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        c.setblocking(False)
        c.connect_ex(("127.0.0.1", port))
        fillers.append(c)
    time.sleep(0.05)
    clock = FakeClock()
    t = time.monotonic()
    ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}", clock_ns=clock)
    try:
        for _ in range(50):
            assert ep.send("HEARTBEAT", heartbeat_fields()) is False
            ep.poll()
        assert time.monotonic() - t < 0.5
        assert not ep.connected
        clock.advance(3.5)  # past the connect timeout: abandoned, retried later
        ep.send("HEARTBEAT", heartbeat_fields())
        assert ep.stats.open_errors == 1 and "TimeoutError" in ep.last_error
    finally:
        ep.close()
        for c in fillers:
            c.close()
        lsock.close()


def test_serial_endpoint_over_pty():
    master, slave = pty.openpty()
    try:
        import tty

        tty.setraw(slave)
        ep = MavlinkEndpoint(f"{os.ttyname(slave)},57600")
        assert ep.connected, ep.last_error
        assert ep.send("HEARTBEAT", heartbeat_fields())
        time.sleep(0.05)
        data = os.read(master, 4096)
        parser = mavutil.mavlink.MAVLink(None)
        msgs = parser.parse_buffer(data)
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
        assert data[0] == 0xFD
        ep.close()
    finally:
        os.close(master)
        os.close(slave)


def test_learns_autopilot_system_id_from_heartbeat():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}", source_system=1)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                     source_component=190)
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7,
                                    source_component=1)
    try:
        gcs.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, MAV_AUTOPILOT_INVALID
        time.sleep(0.02)
        ep.poll()
        assert ep.autopilot_system_id is None and ep.stats.received == 1
        ap.mav.heartbeat_send(10, 3, 0, 0, 4)  # ground rover, ArduPilot
        time.sleep(0.02)
        ep.poll()
        assert (ep.autopilot_system_id, ep.autopilot_component_id) == (7, 1)
        # a udpin endpoint answers the clients that spoke to it
        assert ep.send("HEARTBEAT", heartbeat_fields())
    finally:
        ep.close()
        gcs.close()
        ap.close()


def test_fuzzed_bytes_into_udpin_never_raise_and_count_bad_frames():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:

        @settings(max_examples=300, deadline=None,
                  suppress_health_check=[HealthCheck.too_slow])
        @given(st.binary(min_size=1, max_size=300))
        def feed(data):
            tx.sendto(data, ("127.0.0.1", port))
            ep.poll()

        feed()
        # garbage then a valid frame: the garbage is counted, the frame still parses
        before = ep.stats.bad_frames
        for _ in range(3):  # flush any half frame left in the parser by the fuzzing
            tx.sendto(b"\x00" * 300, ("127.0.0.1", port))
            ep.poll()
        tx.sendto(b"\x01\x02garbage", ("127.0.0.1", port))
        ep.poll()
        assert ep.stats.bad_frames > before
        peer = mavutil.mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
        frame = peer.heartbeat_encode(2, 3, 0, 0, 4).pack(peer)
        received = ep.stats.received
        tx.sendto(frame, ("127.0.0.1", port))
        time.sleep(0.01)
        ep.poll()
        assert ep.stats.received == received + 1
        assert ep.autopilot_system_id == 9
        assert ep.stats.recv_errors == 0
    finally:
        tx.close()
        ep.close()


def test_bad_urls_raise_value_error():
    for url in ("udpout:nohost", "tcp:127.0.0.1", "bogus:xyz", "udpout:127.0.0.1:14550o",
                "udpout:127.0.0.1:70000", "127.0.0.1:14550", "ttyS0,57600", "/dev/ttyS0,fast",
                "mcast:", ""):
        with pytest.raises(ValueError):
            MavlinkEndpoint(url)


def test_encode_error_counted_not_raised(udp_pair):
    _, ep = udp_pair
    assert ep.send("HEARTBEAT", {"type": 18}) is False
    assert ep.send("NO_SUCH_MESSAGE", {}) is False
    assert ep.send("HEARTBEAT", {**heartbeat_fields(), "type": 999}) is False  # uint8 overflow
    assert ep.stats.encode_errors == 3 and ep.stats.send_errors == 0
