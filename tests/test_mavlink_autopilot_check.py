"""The autopilot's own parameters read at start-up and a likely mismatch announced
(``mavlink_bridge.autopilot_check``), against a pymavlink autopilot that answers
PARAM_REQUEST_READ as ArduPilot (C-cast) or PX4 (byte-wise integers) do."""

import struct
import time

import pytest

from conftest import free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.autopilot_check import ATTEMPTS, RETRY_S, decode_value
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
from pymavlink import mavutil

MS = 1_000_000
ID = mavutil.mavlink


class FakeAutopilot:
    """An autopilot (1:1) on UDP with a parameter table; answers reads by name."""

    def __init__(self, bridge_port: int, params: dict, kind=ID.MAV_AUTOPILOT_ARDUPILOTMEGA):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{bridge_port}", source_system=1,
                                               source_component=1)
        self.params, self.kind, self.asked = params, kind, []

    def heartbeat(self):
        self.conn.mav.heartbeat_send(ID.MAV_TYPE_GROUND_ROVER, self.kind, 0, 0, ID.MAV_STATE_STANDBY)

    def serve(self):
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() != "PARAM_REQUEST_READ" or (m.target_system, m.target_component) != (1, 1):
                continue
            self.asked.append(m.param_id)
            if m.param_id not in self.params:
                continue
            value, ptype = self.params[m.param_id]
            if self.kind == ID.MAV_AUTOPILOT_PX4 and ptype == ID.MAV_PARAM_TYPE_INT32:
                value = struct.unpack("<f", struct.pack("<i", int(value)))[0]  # byte-wise
            self.conn.mav.param_value_send(m.param_id.encode(), value, ptype, len(self.params), 0)


def run(params, profile="ardupilot", kind=ID.MAV_AUTOPILOT_ARDUPILOTMEGA, seconds=1.0, baud=None, **kw):
    port = free_udp_port()
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpin:127.0.0.1:{port}")], profile=profile, **kw)
    ap = FakeAutopilot(port, params, kind)
    t, texts = 0, []
    try:
        steps = int(seconds / 0.01)
        for k in range(steps):
            if k % 100 == 0:
                ap.heartbeat()
            time.sleep(0.002)
            t += 10 * MS
            for name, fields in bridge.tick(t, make_est(), t // MS):
                if name == "STATUSTEXT":
                    texts.append(fields["text"])
            ap.serve()
        return bridge, ap, texts
    finally:
        bridge.close()
        ap.conn.close()


I8, U8, I32, F = ID.MAV_PARAM_TYPE_INT8, ID.MAV_PARAM_TYPE_UINT8, ID.MAV_PARAM_TYPE_INT32, ID.MAV_PARAM_TYPE_REAL32
GOOD_ARDUPILOT = {"GPS1_TYPE": (14, I8), "EK3_SRC1_YAW": (1, I8), "GPS1_DELAY_MS": (3, ID.MAV_PARAM_TYPE_INT16)}


def test_matching_ardupilot_says_nothing():
    bridge, ap, texts = run(GOOD_ARDUPILOT)
    assert {"GPS1_TYPE", "EK3_SRC1_YAW", "GPS1_DELAY_MS"} <= set(ap.asked)
    assert texts == [] and bridge.autopilot_check.findings == []


def test_ardupilot_mismatches_announced_once():
    bridge, ap, texts = run({"GPS1_TYPE": (1, I8), "EK3_SRC1_YAW": (3, I8),
                             "GPS1_DELAY_MS": (0, ID.MAV_PARAM_TYPE_INT16)}, seconds=2.0)
    assert texts == ["GPS1_TYPE=1: set 14 to use GPS_INPUT",
                     "EK3_SRC1_YAW=3: no yaw at rest: use 1 (compass)",
                     "GPS1_DELAY_MS=0 (EKF3 assumes 200 ms): set 3"]
    assert all(len(t) <= 50 for t in texts)  # one STATUSTEXT each, not cut


def test_older_names_and_a_far_delay():
    bridge, ap, texts = run({"GPS_TYPE": (14, I8), "EK3_SRC1_YAW": (2, I8),
                             "GPS_DELAY_MS": (120, ID.MAV_PARAM_TYPE_INT16)}, seconds=3.0)
    assert "GPS1_TYPE" in ap.asked and "GPS_TYPE" in ap.asked
    assert texts == ["EK3_SRC1_YAW=2: no yaw at rest: use 1 (compass)",
                     "GPS_DELAY_MS=120 (GPS_INPUT is 3 ms old): set 3"]


def test_a_silent_autopilot_is_asked_a_bounded_number_of_times():
    bridge, ap, texts = run({}, seconds=ATTEMPTS * RETRY_S + 1.0)
    assert ap.asked.count("EK3_SRC1_YAW") == ATTEMPTS and texts == []


def test_px4_byte_wise_integers():
    assert decode_value(struct.unpack("<f", struct.pack("<i", 1))[0], I32, bytewise=True) == 1.0
    assert decode_value(1.0, I32, bytewise=False) == 1.0
    assert decode_value(2.5, F, bytewise=True) == 2.5
    bridge, ap, texts = run({"MAV_USEHILGPS": (1, I32), "EKF2_AGP0_ID": (0, I32)}, profile="px4",
                            kind=ID.MAV_AUTOPILOT_PX4, system_id=1)
    assert texts == []
    bridge, ap, texts = run({"MAV_USEHILGPS": (0, I32), "EKF2_AGP0_ID": (0, I32)}, profile="px4",
                            kind=ID.MAV_AUTOPILOT_PX4, system_id=1)
    assert texts == ["companion: PX4 uses none: EKF2_AGP0_ID=1"]
    bridge, ap, texts = run({"MAV_USEHILGPS": (0, I32), "EKF2_AGP0_ID": (1, I32)}, profile="px4",
                            kind=ID.MAV_AUTOPILOT_PX4, system_id=1)
    assert texts == []  # GLOBAL_POSITION_SENSOR alone is used


@pytest.mark.parametrize("profile", ["standalone"])
def test_no_autopilot_profile_asks_nothing(profile):
    bridge, ap, texts = run(GOOD_ARDUPILOT, profile=profile)
    assert ap.asked == [] and texts == []
