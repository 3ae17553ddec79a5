"""Through MAVProxy as a real router: bridge -> udpin P1 [MAVProxy] udpout P2 -> listener."""

import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import assert_fields_equal, free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
from mavlink_bridge.messages import gps_input_fields
from pymavlink import mavutil

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
pytestmark = pytest.mark.skipif(
    not MAVPROXY.exists(),
    reason=f"MAVProxy not installed in this venv ({MAVPROXY} missing): pip install MAVProxy",
)


def test_gps_input_and_heartbeat_routed_through_mavproxy(tmp_path):
    p1, p2 = free_udp_port(), free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p2}")
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{p1}",
         f"--out=udpout:127.0.0.1:{p2}", "--daemon", "--non-interactive", "--nowait",
         "--no-state", "--default-modules=", "--mav20"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        cwd=tmp_path)
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{p1}")])
    est = make_est()
    got = {}
    try:
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 20.0 and not {"HEARTBEAT", "GPS_INPUT"} <= set(got):
            bridge.tick(time.monotonic_ns(), est, k * 10)
            k += 1
            while (m := rx.recv_match(blocking=False)) is not None:
                if m.get_srcComponent() == 191:
                    got.setdefault(m.get_type(), m)
            time.sleep(0.01)
            assert proc.poll() is None, proc.stdout.read().decode(errors="replace")
        assert {"HEARTBEAT", "GPS_INPUT"} <= set(got), got
        hb = got["HEARTBEAT"]
        assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot) == (1, 191, 18, 8)
        assert got["GPS_INPUT"].get_msgbuf()[0] == 0xFD
        assert_fields_equal(got["GPS_INPUT"].to_dict(), gps_input_fields(est))
        # MAVProxy's own GCS heartbeat (autopilot INVALID) must not be taken for an autopilot
        bridge.tick(time.monotonic_ns(), est, 0)
        assert bridge.autopilot_system_id is None
    finally:
        bridge.close()
        rx.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
