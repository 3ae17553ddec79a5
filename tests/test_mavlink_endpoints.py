"""Endpoints: mavlink-router-style config, several at once, slow/dead/restarted peers, fuzz."""

import os
import re
import select
import pty
import socket
import time
import tty
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import assert_fields_equal, drain, free_tcp_port, free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.config import parse_endpoint_config, parse_endpoint_url
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
from mavlink_bridge.messages import gps_input_fields
from pymavlink import mavutil

MS = 1_000_000


# --- config ---------------------------------------------------------------------------------
@pytest.mark.parametrize("entry, url", [
    ({"type": "serial", "device": "/dev/ttyAMA0", "baud": 921600}, "/dev/ttyAMA0,921600"),
    ({"Type": "uart", "Device": "/dev/ttyS1", "Baud": "57600,115200"}, "/dev/ttyS1,57600"),
    ({"type": "serial", "device": "/dev/ttyUSB0"}, "/dev/ttyUSB0,115200"),
    ({"type": "udp", "mode": "client", "address": "127.0.0.1", "port": 14550},
     "udpout:127.0.0.1:14550"),
    ({"type": "udp", "mode": "normal", "address": "10.0.0.2", "port": 14550},
     "udpout:10.0.0.2:14550"),
    ({"type": "udp", "mode": "server", "address": "0.0.0.0", "port": 14555},
     "udpin:0.0.0.0:14555"),
    ({"type": "udp", "mode": "server", "port": 14555}, "udpin:0.0.0.0:14555"),
    ({"type": "tcp", "mode": "client", "address": "192.168.1.2", "port": 5760},
     "tcp:192.168.1.2:5760"),
    ({"type": "tcp", "mode": "server", "address": "127.0.0.1", "port": 5761},
     "tcpin:127.0.0.1:5761"),
])
def test_parse_endpoint_config_urls(entry, url):
    assert parse_endpoint_config(entry).url == url


def test_parse_endpoint_config_messages_and_rates():
    cfg = parse_endpoint_config({"type": "udp", "address": "127.0.0.1", "port": 14550,
                                 "messages": ["gps_input", "HEARTBEAT"],
                                 "rates": {"ATTITUDE": 20, "GPS_INPUT": 0}, "name": "gcs"})
    assert cfg.messages == {"GPS_INPUT", "HEARTBEAT"} and cfg.name == "gcs"
    assert cfg.rates == {"ATTITUDE": 20.0, "GPS_INPUT": 0.0}


@pytest.mark.parametrize("entry", [
    {"type": "can", "device": "can0"},
    {"type": "serial"},
    {"type": "serial", "device": "/dev/ttyS0", "baud": "fast"},
    {"type": "udp", "mode": "client", "port": 14550},
    {"type": "udp", "mode": "eavesdropping", "address": "1.2.3.4", "port": 1},
    {"type": "tcp", "address": "h", "port": 70000},
    {"type": "tcp", "address": "h", "port": "x"},
    {"type": "udp", "address": "h", "port": 1, "messages": ["NOT_A_MESSAGE"]},
    {"type": "udp", "address": "h", "port": 1, "messages": "GPS_INPUT"},
    {"type": "udp", "address": "h", "port": 1, "rates": {"ATTITUDE": -1}},
    {"type": "udp", "address": "h", "port": 1, "rates": {"ATTITUDE": "x"}},
    {"type": "udp", "address": "h", "port": 1, "bogus": 1},
    "udp",
])
def test_parse_endpoint_config_errors(entry):
    with pytest.raises(ValueError):
        parse_endpoint_config(entry)


def test_several_endpoints_from_config_with_own_schedules():
    p1, p2, p3 = free_udp_port(), free_udp_port(), free_tcp_port()
    rx1 = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p1}")
    rx2 = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p2}")
    eps = [
        MavlinkEndpoint.from_config({"type": "udp", "address": "127.0.0.1", "port": p1,
                                     "messages": ["GPS_INPUT"]}),
        MavlinkEndpoint.from_config({"type": "udp", "address": "127.0.0.1", "port": p2,
                                     "rates": {"ATTITUDE": 25, "GPS_INPUT": 10}}),
        MavlinkEndpoint.from_config({"type": "tcp", "mode": "server", "address": "127.0.0.1",
                                     "port": p3, "name": "gcs-tcp"}),
    ]
    bridge = MavlinkBridge(eps)
    tcp = mavutil.mavlink_connection(f"tcp:127.0.0.1:{p3}")
    try:
        for i in range(200):  # 2 s
            bridge.tick(i * 10 * MS, make_est(), i * 10)
        c1 = Counter(m.get_type() for m in drain(rx1, timeout_s=0.2))
        c2 = Counter(m.get_type() for m in drain(rx2, timeout_s=0.2))
        c3 = Counter(m.get_type() for m in drain(tcp, timeout_s=0.2))
        assert c1 == {"GPS_INPUT": 10}
        assert c2 == {"HEARTBEAT": 2, "GPS_INPUT": 20, "ATTITUDE": 50}
        assert c3["GPS_INPUT"] >= 9 and c3["ATTITUDE"] >= 19  # from its accept on
        assert "gcs-tcp" in bridge.stats["endpoints"]
    finally:
        bridge.close()
        for c in (rx1, rx2, tcp):
            c.close()


# --- serial over a real pty -------------------------------------------------------------------
def test_serial_endpoint_over_pty_full_gps_input():
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    assert path.startswith("/dev/pts/")
    bridge = MavlinkBridge([MavlinkEndpoint(f"{path},115200")])
    try:
        est = make_est()
        sent = dict(bridge.tick(0, est, 0))
        time.sleep(0.05)
        parser = mavutil.mavlink.MAVLink(None)
        data = b""
        deadline = time.monotonic() + 1.0
        msgs = []
        while time.monotonic() < deadline and len(msgs) < 3:
            # wait with a timeout: nothing arriving must fail the test, not hang it
            if not select.select([master], [], [], max(0.0, deadline - time.monotonic()))[0]:
                break
            data = os.read(master, 4096)
            msgs += parser.parse_buffer(data) or []
        assert [m.get_type() for m in msgs] == ["HEARTBEAT", "GPS_INPUT", "ATTITUDE"]
        assert_fields_equal(msgs[1].to_dict(), gps_input_fields(est))
        assert sent["GPS_INPUT"] == gps_input_fields(est)
        # and it reads: a heartbeat written into the master reaches the bridge
        peer = mavutil.mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
        os.write(master, peer.heartbeat_encode(1, 3, 0, 0, 4).pack(peer))
        time.sleep(0.05)
        bridge.tick(10 * MS, None, 10)
        assert bridge.autopilot_system_id == 3
    finally:
        bridge.close()
        os.close(master)
        os.close(slave)


def test_serial_pty_nobody_reading_never_blocks():
    master, slave = pty.openpty()
    tty.setraw(slave)
    ep = MavlinkEndpoint(f"{os.ttyname(slave)},115200")
    try:
        t = time.monotonic()
        for _ in range(3000):  # ~150 kB into a pty nobody reads
            ep.send("GPS_INPUT", gps_input_fields(make_est()))
        assert time.monotonic() - t < 2.0
        assert ep.stats.dropped_backpressure > 0 and ep.stats.send_errors == 0
        # what did get through is whole frames
        parser = mavutil.mavlink.MAVLink(None)
        os.set_blocking(master, False)
        types = Counter()
        try:
            while chunk := os.read(master, 65536):
                for m in parser.parse_buffer(chunk) or []:
                    types[m.get_type()] += 1
        except BlockingIOError:
            pass
        assert types["GPS_INPUT"] > 10 and types["BAD_DATA"] == 0
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


# --- a TCP client that stops reading ------------------------------------------------------------
def test_stalled_tcp_reader_does_not_slow_the_others():
    tcp_port, udp_port = free_tcp_port(), free_udp_port()
    slow_ep = MavlinkEndpoint(f"tcpin:127.0.0.1:{tcp_port}", rates={"ATTITUDE": 100})
    fast_ep = MavlinkEndpoint(f"udpout:127.0.0.1:{udp_port}")
    bridge = MavlinkBridge([slow_ep, fast_ep])
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}")
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", tcp_port))
    try:
        for _ in range(100):
            slow_ep.poll()  # accept
            if slow_ep.conn.port is not None:
                break
            time.sleep(0.005)
        slow_ep.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        big = {"severity": 6, "text": "x" * 50, "id": 0, "chunk_seq": 0}
        for _ in range(20000):  # fill kernel buffers and the 64 KiB frame queue
            slow_ep.send("STATUSTEXT", big)
            if slow_ep.stats.dropped_backpressure > 100:
                break
        assert slow_ep.stats.dropped_backpressure > 100
        drops_before = slow_ep.stats.dropped_backpressure

        est = make_est()
        got = Counter()
        worst_tick = 0.0
        t_start = time.monotonic()
        k = 0
        while time.monotonic() - t_start < 3.0:
            t = time.monotonic()
            bridge.tick(time.monotonic_ns(), est, k * 10)
            worst_tick = max(worst_tick, time.monotonic() - t)
            while (m := rx.recv_match(blocking=False)) is not None:
                got[m.get_type()] += 1
            k += 1
            time.sleep(max(0.0, t_start + k * 0.01 - time.monotonic()))
        elapsed = time.monotonic() - t_start
        for m in drain(rx, timeout_s=0.1):
            got[m.get_type()] += 1
        assert abs(got["GPS_INPUT"] - (elapsed * 5 + 1)) <= 0.1 * elapsed * 5 + 1
        assert abs(got["ATTITUDE"] - (elapsed * 10 + 1)) <= 0.1 * elapsed * 10 + 1
        assert worst_tick < 0.05
        # still full: it keeps dropping whole frames (how many depends on how much the
        # kernel's loopback buffers absorb on this machine)
        assert slow_ep.stats.dropped_backpressure > drops_before
        assert slow_ep.stats.send_errors == 0 and fast_ep.stats.dropped_backpressure == 0

        # the stalled reader resumes: it sees only whole frames, no torn one
        stalled.setblocking(False)
        parser = mavutil.mavlink.MAVLink(None)
        types = Counter()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                chunk = stalled.recv(65536)
            except BlockingIOError:
                slow_ep.send("HEARTBEAT", {"type": 18, "autopilot": 8, "base_mode": 0,
                                           "custom_mode": 0, "system_status": 4,
                                           "mavlink_version": 3})
                time.sleep(0.01)
                continue
            for m in parser.parse_buffer(chunk) or []:
                types[m.get_type()] += 1
            if types["HEARTBEAT"] >= 1 and types["STATUSTEXT"] > 100:
                break
        assert types["BAD_DATA"] == 0 and types["STATUSTEXT"] > 100
    finally:
        stalled.close()
        bridge.close()
        rx.close()


# --- the receiving end killed and restarted ---------------------------------------------------------
def _run_until(bridge, predicate, timeout_s, est):
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < timeout_s:
        bridge.tick(time.monotonic_ns(), est, k)
        if predicate():
            return time.monotonic() - t0
        k += 1
        time.sleep(0.01)
    return None


def _gps_input_arrived(conn):
    """A predicate for ``_run_until``: has ``conn`` received a GPS_INPUT yet?"""
    got = []

    def received():
        while (m := conn.recv_match(blocking=False)) is not None:
            if m.get_type() == "GPS_INPUT":
                got.append(m)
        return bool(got)

    return received


def test_tcp_server_peer_restarted_resumes_within_2s():
    port = free_tcp_port()
    ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}")
    bridge = MavlinkBridge([ep], gps_input_rate_hz=10)
    est = make_est()
    try:
        for _round in range(2):
            server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}")
            dt = _run_until(bridge, _gps_input_arrived(server), 5.0, est)
            assert dt is not None and dt < 2.0, (dt, ep.last_error)
            # kill the peer mid-run, keep ticking for a while with nobody there
            server.close()
            assert _run_until(bridge, lambda: False, 1.5, est) is None
        assert ep.stats.disconnects >= 1 and ep.stats.opens >= 2
    finally:
        bridge.close()


def test_udpin_listener_rebound_resumes_within_2s():
    port = free_udp_port()
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")],
                           gps_input_rate_hz=10)
    est = make_est()
    try:
        for _round in range(2):
            rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
            dt = _run_until(bridge, _gps_input_arrived(rx), 5.0, est)
            assert dt is not None and dt < 2.0
            rx.close()
            _run_until(bridge, lambda: False, 1.0, est)  # ICMP unreachable: counted, no raise
    finally:
        bridge.close()


# --- fuzzed bytes into every input endpoint type ----------------------------------------------------
def _valid_frames():
    peer = mavutil.mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
    return [peer.heartbeat_encode(2, 3, 0, 0, 4).pack(peer),
            peer.system_time_encode(1_700_000_000_000_000, 42).pack(peer),
            peer.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(peer)]


FUZZ = st.one_of(
    st.binary(min_size=1, max_size=400),
    st.lists(st.sampled_from(_valid_frames()), min_size=1, max_size=5).map(b"".join),
    st.tuples(st.sampled_from(_valid_frames()), st.integers(0, 40), st.integers(0, 255)).map(
        lambda t: t[0][: t[1]] + bytes([t[2]]) + t[0][t[1] + 1:]),  # one corrupted byte
)


class _Feeder:
    """An input endpoint of each kind and a way to push bytes into it."""

    def __init__(self, kind):
        self.kind = kind
        self.closers = []
        if kind == "udp-server":
            port = free_udp_port()
            self.ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.closers.append(s.close)
            self.push = lambda b: s.sendto(b, ("127.0.0.1", port))
        elif kind == "tcp-server":
            port = free_tcp_port()
            self.ep = MavlinkEndpoint(f"tcpin:127.0.0.1:{port}")
            s = socket.create_connection(("127.0.0.1", port))
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no Nagle hold-back
            self.closers.append(s.close)
            self.push = s.sendall
        elif kind == "tcp-client":
            port = free_tcp_port()
            lsock = socket.create_server(("127.0.0.1", port))
            self.ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}")
            lsock.settimeout(2.0)
            conn, _ = lsock.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for _ in range(100):
                self.ep.poll()
                if self.ep.connected:
                    break
                time.sleep(0.005)
            self.closers += [conn.close, lsock.close]
            self.push = conn.sendall
        else:
            master, slave = pty.openpty()
            tty.setraw(slave)
            self.ep = MavlinkEndpoint(f"{os.ttyname(slave)},115200")
            self.closers += [lambda: os.close(master), lambda: os.close(slave)]
            self.push = lambda b: os.write(master, b)
        self.bridge = MavlinkBridge([self.ep])
        assert self.ep.connected or kind == "tcp-client"

    def close(self):
        self.bridge.close()
        for c in self.closers:
            c()


@pytest.mark.parametrize("kind", ["udp-server", "tcp-server", "tcp-client", "serial-pty"])
def test_fuzzed_bytes_never_raise_out_of_the_bridge(kind):
    f = _Feeder(kind)
    ticks = [0]
    try:

        @settings(max_examples=150, deadline=None,
                  suppress_health_check=[HealthCheck.too_slow,
                                         HealthCheck.function_scoped_fixture])
        @given(FUZZ)
        def feed(data):
            f.push(data)
            ticks[0] += 1
            f.bridge.tick(ticks[0] * 10 * MS, make_est(), ticks[0])

        feed()
        # the link still works after the fuzzing: flush any half frame, then a valid one
        f.push(b"\x00" * 600)

        def settle():  # poll reads at most 256 messages per tick: drain the backlog
            # A serial read error (a pty can report readiness and return no data under load)
            # drops and reopens the port after a backoff; pyserial flushes input on open, so
            # wait for the link to be back before a frame is pushed and counted.
            stable = 0
            before = None
            deadline = time.monotonic() + 15.0
            while stable < 3 or not f.ep.connected:
                assert time.monotonic() < deadline, f"link never came back: {f.ep.last_error}"
                now = (f.ep.stats.received, f.ep.stats.bad_frames, f.ep.stats.opens)
                stable = stable + 1 if now == before else 0
                before = now
                time.sleep(0.03)
                for _ in range(5):
                    f.bridge.tick(10**12, None, 0)

        settle()
        received = f.ep.stats.received
        f.push(_valid_frames()[0])
        settle()
        assert f.ep.stats.received == received + 1, (f.ep.stats, f.ep.last_error)
        assert f.ep.stats.bad_frames > 0
    finally:
        f.close()


def test_a_serial_read_error_reopens_the_port_and_the_link_works_again():
    """A read that raises (pyserial: "device reports readiness to read but returned no data",
    an unplugged USB adapter) closes the port, counts it, and reopens it after the backoff."""
    import serial

    now = [0]
    master, slave = pty.openpty()
    tty.setraw(slave)
    ep = MavlinkEndpoint(f"{os.ttyname(slave)},115200", clock_ns=lambda: now[0])
    try:
        assert ep.connected
        real = ep.conn.recv_match

        def fail_once(*a, **k):
            ep.conn.recv_match = real
            raise serial.SerialException("device reports readiness to read but returned no data")

        ep.conn.recv_match = fail_once
        os.write(master, b"\x00")  # the port reports readiness, as an unplugged adapter's does
        time.sleep(0.05)
        assert ep.poll() == []
        assert (ep.stats.recv_errors, ep.stats.disconnects, ep.connected) == (1, 1, False)
        assert "returned no data" in ep.last_error
        ep.poll()
        assert not ep.connected  # still inside the reopen backoff
        now[0] += 60 * 10**9
        ep.poll()
        assert ep.connected and ep.stats.opens == 2
        os.write(master, _valid_frames()[0])
        deadline = time.monotonic() + 5
        got = []
        while not got and time.monotonic() < deadline:
            got = ep.poll()
            time.sleep(0.01)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


# --- connection strings, and links that are unreachable or busy (issue 13) --------------------
@pytest.mark.parametrize("url, kind, address, baud", [
    ("udpout:127.0.0.1:14550", "udpout", "127.0.0.1:14550", None),
    ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0:14550", None),
    ("udp:127.0.0.1:14550", "udpin", "127.0.0.1:14550", None),  # pymavlink: udp: listens
    ("tcp:gcs.local:5760", "tcp", "gcs.local:5760", None),
    ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0:5760", None),
    ("/dev/ttyAMA0,921600", "serial", "/dev/ttyAMA0", 921600),
    ("/dev/ttyUSB0", "serial", "/dev/ttyUSB0", 115200),
    ("/dev/serial/by-path/platform-usb-0:1.3:1.0-port0,57600", "serial",
     "/dev/serial/by-path/platform-usb-0:1.3:1.0-port0", 57600),
])
def test_connection_string_forms(url, kind, address, baud):
    parsed = parse_endpoint_url(url)
    assert (parsed.kind, parsed.address, parsed.baud) == (kind, address, baud)


@pytest.mark.parametrize("url, says", [
    ("bogus:xyz", "unknown scheme 'bogus'"),
    ("udpout:127.0.0.1:14550o", "port must be 1..65535"),
    ("udpout:127.0.0.1:0", "port must be 1..65535"),
    ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),
    ("127.0.0.1:14550", "udpin:127.0.0.1:14550 (listen) or udpout:127.0.0.1:14550 (send)"),
    ("ttyS0,57600", "absolute path"),
    ("/dev/ttyS0,fast", "integer baud"),
    ("/dev/ttyS0,0", "baud rate must be"),
    ("mcast:", "not supported"),
    ("udpout:::1:14550", "IPv6"),
])
def test_bad_connection_strings_say_what_is_expected(url, says):
    with pytest.raises(ValueError, match=re.escape(says)):
        parse_endpoint_url(url)


class FakeClock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def _hb(ep):
    return ep.send("HEARTBEAT", {"type": 18, "autopilot": 8, "base_mode": 0, "custom_mode": 0,
                                 "system_status": 4})


def test_refused_tcp_is_reported_retried_with_backoff_and_recovers():
    port = free_tcp_port()
    clock = FakeClock()
    ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}", clock_ns=clock)
    try:
        deadline = time.monotonic() + 2.0
        while ep.problem is None and time.monotonic() < deadline:
            _hb(ep)  # a refused non-blocking connect may need a second look
            time.sleep(0.01)
        assert not ep.connected and ep.problem_kind == "connect"
        assert ep.problem == f"cannot connect to 127.0.0.1:{port}: [Errno 111] Connection refused"
        errors = ep.stats.open_errors
        _hb(ep)
        assert ep.stats.open_errors == errors  # within the backoff: no new attempt
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", port))
        server.listen(1)
        try:
            clock.t += 1_000_000_000  # past the backoff (0.5 s, then 1 s)
            deadline = time.monotonic() + 2.0
            while not ep.connected and time.monotonic() < deadline:
                _hb(ep)
                time.sleep(0.01)
            assert ep.connected and ep.problem is None
        finally:
            server.close()
    finally:
        ep.close()


@pytest.mark.parametrize("scheme", ["udpin", "udp", "tcpin"])
def test_port_already_bound_is_reported_and_retried(scheme):
    kind = socket.SOCK_STREAM if scheme == "tcpin" else socket.SOCK_DGRAM
    other = socket.socket(socket.AF_INET, kind)  # no SO_REUSEADDR: the port is taken
    other.bind(("127.0.0.1", 0))
    port = other.getsockname()[1]
    if kind == socket.SOCK_STREAM:
        other.listen(1)
    clock = FakeClock()
    ep = MavlinkEndpoint(f"{scheme}:127.0.0.1:{port}", clock_ns=clock)
    try:
        assert not ep.connected and ep.problem_kind == "listen"
        assert ep.problem == f"cannot listen on 127.0.0.1:{port}: [Errno 98] Address already in use"
        assert MavlinkBridge([ep]).endpoint_problems == {f"{scheme}:127.0.0.1:{port}": ep.problem}
        other.close()
        clock.t += 1_000_000_000
        ep.poll()
        assert ep.connected and ep.problem is None and ep.stats.open_errors == 1
    finally:
        other.close()
        ep.close()


def test_unresolvable_host_is_reported_without_blocking():
    ep = MavlinkEndpoint("udpout:no-such-host.invalid:14550")
    try:
        t0 = time.monotonic()
        _hb(ep)  # the name is resolved on a helper thread: this returns at once
        assert time.monotonic() - t0 < 0.1
        deadline = time.monotonic() + 10.0
        while ep.problem is None and time.monotonic() < deadline:
            _hb(ep)
            time.sleep(0.02)
        assert ep.problem_kind == "resolve" and not ep.connected
        assert ep.problem.startswith("cannot resolve host 'no-such-host.invalid'")
        assert ep.stats.dropped_no_peer >= 1
    finally:
        ep.close()


def test_host_name_resolved_then_sent_to():
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    ep = MavlinkEndpoint(f"udpout:localhost:{port}")
    try:
        deadline = time.monotonic() + 5.0
        while not ep.connected and time.monotonic() < deadline:
            _hb(ep)
            time.sleep(0.01)
        assert _hb(ep) and ep.problem is None
        assert any(m.get_type() == "HEARTBEAT" for m in drain(rx, timeout_s=0.3))
    finally:
        ep.close()
        rx.close()


def test_missing_serial_device_reported_then_opened_when_it_appears(tmp_path):
    link = tmp_path / "autopilot"  # a stable name, as udev's /dev/serial/by-id/...
    clock = FakeClock()
    ep = MavlinkEndpoint(f"{link},921600", clock_ns=clock)
    master, slave = pty.openpty()
    try:
        assert not ep.connected and ep.problem_kind == "open"
        assert ep.problem == f"cannot open {link}: [Errno 2] No such file or directory"
        tty.setraw(slave)
        os.symlink(os.ttyname(slave), link)
        clock.t += 1_000_000_000
        assert _hb(ep) and ep.connected and ep.problem is None
        r, _, _ = select.select([master], [], [], 1.0)
        assert r and os.read(master, 512)[:1] == b"\xfd"  # a MAVLink 2 frame
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


def test_serial_table_form_with_baud_over_a_pty():
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    ep = MavlinkEndpoint.from_config({"type": "serial", "device": path, "baud": 921600})
    try:
        assert ep.url == f"{path},921600" and ep.connected
        assert _hb(ep)
        r, _, _ = select.select([master], [], [], 1.0)
        assert r and os.read(master, 512)[:1] == b"\xfd"
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


def test_poll_reads_only_when_worth_it_and_every_frame_of_one_datagram():
    """``poll`` calls pymavlink's recv only when the socket is readable or a whole frame
    is buffered: nothing readable, no call; one datagram of three frames, all three."""
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        calls = []
        real = ep.conn.recv_match
        ep.conn.recv_match = lambda *a, **k: calls.append(1) or real(*a, **k)
        assert ep.poll() == [] and calls == []  # idle: not even asked
        tx.sendto(b"".join(_valid_frames()), ("127.0.0.1", port))
        time.sleep(0.05)
        got = ep.poll()
        assert [m.get_type() for m in got] == ["HEARTBEAT", "SYSTEM_TIME", "ATTITUDE"]
        assert ep.poll() == []
    finally:
        tx.close()
        ep.close()
