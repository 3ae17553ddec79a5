"""The command microservice of component 191 (COMMAND_LONG / COMMAND_INT -> COMMAND_ACK),
and which links get ATTITUDE (an autopilot's link only when asked)."""

import time

import pytest

from conftest import free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.commands import (
    MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
)
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint
from mavlink_bridge.messages import COMPANION_CAPABILITIES, software_version_int
from pymavlink import mavutil

MS = 1_000_000
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
ID = mavutil.mavlink


class Rig:
    """A bridge listening on UDP, a pymavlink ground station (255:190) sending to it, and
    a clock the test advances: each ``step`` ticks the bridge once."""

    def __init__(self, **bridge_kw):
        port = free_udp_port()
        self.ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
        self.bridge = MavlinkBridge([self.ep], **bridge_kw)
        self.gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                              source_component=190)
        self.t_ns = 0
        self.sent = []
        # a ground station's heartbeat: the listening link now has a peer to send to
        self.gcs.mav.heartbeat_send(ID.MAV_TYPE_GCS, ID.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def step(self, est=None, n=1):
        for _ in range(n):
            time.sleep(0.02)
            self.t_ns += 10 * MS
            self.sent += self.bridge.tick(self.t_ns, est, self.t_ns // MS)

    def replies(self, types=("COMMAND_ACK",), timeout_s=0.3):
        out, deadline = [], time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.gcs.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() in types:
                out.append(m)
        return out

    def command(self, command, *params, target=(1, 191), est=None, kind="long"):
        p = list(params) + [0.0] * (7 - len(params))
        if kind == "long":
            self.gcs.mav.command_long_send(*target, command, 0, *p)
        else:  # COMMAND_INT: param1-4, x, y (int), z
            self.gcs.mav.command_int_send(*target, 0, command, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
        self.step(est)

    def close(self):
        self.bridge.close()
        self.gcs.close()


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        r = Rig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_request_message_acks_then_sends_on_the_asking_link(rig):
    r = rig()
    # GPS_RAW_INT: one this profile does not stream, so the one that comes is the answer
    r.command(MAV_CMD_REQUEST_MESSAGE, ID.MAVLINK_MSG_ID_GPS_RAW_INT, est=make_est())
    got = r.replies(("COMMAND_ACK", "GPS_RAW_INT"))
    assert [m.get_type() for m in got] == ["COMMAND_ACK", "GPS_RAW_INT"]
    ack = got[0]
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED, 255, 190)


def test_request_autopilot_version_says_c_cast_parameters(rig):
    r = rig(software_version="1.4.2")
    r.command(MAV_CMD_REQUEST_MESSAGE, ID.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    got = {m.get_type(): m for m in r.replies(("COMMAND_ACK", "AUTOPILOT_VERSION"))}
    assert got["COMMAND_ACK"].result == MAV_RESULT_ACCEPTED
    caps = got["AUTOPILOT_VERSION"].capabilities
    assert caps == COMPANION_CAPABILITIES
    assert caps & ID.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not caps & ID.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert got["AUTOPILOT_VERSION"].flight_sw_version == (1 << 24 | 4 << 16 | 2 << 8)
    assert software_version_int("0.1.0.dev3+g1234") == 1 << 16  # a development suffix: dropped
    assert software_version_int("not a version") == 0


@pytest.mark.parametrize("message_id, est, result", [
    (ID.MAVLINK_MSG_ID_MISSION_CURRENT, None, MAV_RESULT_DENIED),  # not one we publish
    (ID.MAVLINK_MSG_ID_ATTITUDE, None, MAV_RESULT_TEMPORARILY_REJECTED),  # nothing to send yet
    (ID.MAVLINK_MSG_ID_ATTITUDE, "invalid", MAV_RESULT_TEMPORARILY_REJECTED),
    (ID.MAVLINK_MSG_ID_HEARTBEAT, None, MAV_RESULT_ACCEPTED),  # needs no estimate
])
def test_request_message_refusals(rig, message_id, est, result):
    r = rig()
    if est == "invalid":
        est = make_est(attitude_valid=False)
    r.command(MAV_CMD_REQUEST_MESSAGE, message_id, est=est)
    acks = r.replies()
    assert [a.result for a in acks] == [result]


def test_unknown_command_unsupported_and_command_int_answered_too(rig):
    r = rig()
    r.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.command(MAV_CMD_DO_SET_MODE, 1, kind="int")
    r.command(MAV_CMD_REQUEST_MESSAGE, ID.MAVLINK_MSG_ID_HEARTBEAT, kind="int")
    acks = r.replies()
    assert [(a.command, a.result) for a in acks] == [
        (MAV_CMD_COMPONENT_ARM_DISARM, MAV_RESULT_UNSUPPORTED),
        (MAV_CMD_DO_SET_MODE, MAV_RESULT_UNSUPPORTED),
        (MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_ACCEPTED)]
    assert r.bridge.stats["commands"] == {"unsupported": 2, "accepted": 1}


def test_commands_to_others_are_not_answered(rig):
    r = rig()
    r.command(MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 1))  # the autopilot's
    r.command(MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(2, 191))  # another vehicle's
    r.command(MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 0))  # to all: not ours, the autopilot answers
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1, 0, target=(1, 0))  # an autopilot reboot, to all
    assert r.replies() == []
    # ours, to all: answered
    r.command(MAV_CMD_REQUEST_MESSAGE, ID.MAVLINK_MSG_ID_HEARTBEAT, target=(1, 0))
    assert [a.result for a in r.replies()] == [MAV_RESULT_ACCEPTED]


def test_set_message_interval_on_the_asking_link(rig):
    r = rig()
    est = make_est()
    hz = lambda name: sum(1 for n, _ in r.sent if n == name)  # noqa: E731 - per 100 ticks = Hz
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_GPS_RAW_INT, 50_000, est=est)
    assert [a.result for a in r.replies()] == [MAV_RESULT_ACCEPTED]
    r.sent.clear()
    r.step(est, n=100)
    assert 18 <= hz("GPS_RAW_INT") <= 21  # 20 Hz asked, over 1 s
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_GPS_RAW_INT, -1, est=est)
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_MISSION_CURRENT, 100_000, est=est)
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_ATTITUDE, 1_000, est=est)  # 1 kHz
    assert [a.result for a in r.replies()] == [MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED,
                                               MAV_RESULT_DENIED]
    r.sent.clear()
    r.step(est, n=50)
    assert hz("GPS_RAW_INT") == 0
    # 0: back to the configured rate
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_ATTITUDE, 200_000, est=est)
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_ATTITUDE, 0, est=est)
    assert r.ep.rates.get("ATTITUDE") is None


def test_reboot_policy_and_onboard_actions(rig):
    calls = []

    def handler(cmd, bridge):
        calls.append(cmd)
        return (MAV_RESULT_TEMPORARILY_REJECTED, "restart refused: the autopilot is armed") \
            if len(calls) == 1 else (MAV_RESULT_ACCEPTED, "restarting the service")

    r = rig(reboot_handler=handler)
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 2)  # shut the computer down: not ours to do
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 3)  # reboot to a bootloader
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 0)  # nothing for the companion
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1)  # refused by the handler
    assert r.bridge.restart_requested is None
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1)  # accepted
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1)  # a retry: accepted, not asked again
    r.step(n=30)
    acks = r.replies(("COMMAND_ACK", "STATUSTEXT"))
    assert [a.result for a in acks if a.get_type() == "COMMAND_ACK"] == [
        MAV_RESULT_UNSUPPORTED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_ACCEPTED,
        MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_ACCEPTED, MAV_RESULT_ACCEPTED]
    texts = [a.text for a in acks if a.get_type() == "STATUSTEXT"]
    assert "restart refused: the autopilot is armed" in texts and "restarting the service" in texts
    assert len(calls) == 2 and r.bridge.restart_requested is not None


def test_reboot_without_a_handler_unsupported(rig):
    r = rig()
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1)
    assert [a.result for a in r.replies()] == [MAV_RESULT_UNSUPPORTED]


def test_armed_state_learned_from_the_autopilot_heartbeat(rig):
    r = rig()
    ap = mavutil.mavlink_connection(f"udpout:{r.ep.address}", source_system=1, source_component=1)
    try:
        ap.mav.heartbeat_send(ID.MAV_TYPE_GROUND_ROVER, ID.MAV_AUTOPILOT_ARDUPILOTMEGA,
                              ID.MAV_MODE_FLAG_SAFETY_ARMED | ID.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, 4)
        r.step()
        assert r.ep.autopilot_armed
        ap.mav.heartbeat_send(ID.MAV_TYPE_GROUND_ROVER, ID.MAV_AUTOPILOT_ARDUPILOTMEGA,
                              ID.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, 3)
        r.step()
        assert not r.ep.autopilot_armed
    finally:
        ap.close()


# -- ATTITUDE and the autopilot's link --------------------------------------------------------------
def _autopilot_on(rig_obj):
    ap = mavutil.mavlink_connection(f"udpout:{rig_obj.ep.address}", source_system=1, source_component=1)
    ap.mav.heartbeat_send(ID.MAV_TYPE_GROUND_ROVER, ID.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
    return ap


def test_ardupilot_attitude_not_handed_to_the_autopilot_unless_asked(rig):
    r = rig()
    est = make_est()
    r.step(est, n=20)
    assert any(n == "ATTITUDE" for n, _ in r.sent)  # no autopilot heard: a ground station's link
    ap = _autopilot_on(r)
    try:
        r.step(est)
        r.sent.clear()
        r.step(est, n=50)
        names = [n for n, _ in r.sent]
        assert "GPS_INPUT" in names and "ATTITUDE" not in names
        assert r.bridge.withheld["ATTITUDE"] >= 4
        assert r.bridge.stats["withheld"] == dict(r.bridge.withheld)
        # asked for, on that link (a ground station behind the autopilot): sent
        r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_ATTITUDE, 100_000, est=est)
        r.sent.clear()
        r.step(est, n=50)
        assert sum(1 for n, _ in r.sent if n == "ATTITUDE") >= 4
    finally:
        ap.close()


def test_configured_attitude_rate_counts_as_asked(rig):
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}", rates={"ATTITUDE": 10})
    bridge = MavlinkBridge([ep])
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        ap.mav.heartbeat_send(ID.MAV_TYPE_GROUND_ROVER, ID.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
        sent, t = [], 0
        for _ in range(60):
            time.sleep(0.01)
            t += 10 * MS
            sent += bridge.tick(t, make_est(), t // MS)
        assert ep.autopilot_system_id == 1
        assert sum(1 for n, _ in sent if n == "ATTITUDE") >= 5
    finally:
        bridge.close()
        ap.close()


def test_nan_or_infinite_parameters_are_denied_not_a_crash(rig):
    """A NaN message id or onboard action (found by the fuzz test in test_mavlink_params)
    once raised out of the tick; now the command is DENIED."""
    r = rig()
    nan, inf = float("nan"), float("inf")
    r.command(MAV_CMD_REQUEST_MESSAGE, nan)
    r.command(MAV_CMD_SET_MESSAGE_INTERVAL, ID.MAVLINK_MSG_ID_ATTITUDE, inf)
    r.command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, nan)
    assert [a.result for a in r.replies()] == [MAV_RESULT_DENIED] * 3
    assert r.bridge.service_errors == 0 and r.bridge.restart_requested is None
