"""``mavlink_bridge.lag``: the GPS1_DELAY_MS that matches the daemon's GPS_INPUT, and its
``run --check`` row (issue 18, "Lag")."""

import dataclasses

import pytest

from companion.config import Config
from companion.preflight import Preflight
from mavlink_bridge.lag import (
    ARDUPILOT_GPS_DELAY_MAX_MS,
    GPS_INPUT_FRAME_BYTES,
    gps_delay_ms,
    transfer_ms,
)


def test_the_gps_input_frame_is_the_mavlink2_size_pymavlink_packs():
    import os

    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    # a yaw set (the payload's last field): MAVLink 2 sends the payload whole, the bound
    msg = mavlink2.MAVLink_gps_input_message(1, 0, 0, 0, 0, 3, 1, 2, 3.0, 0.8, 1.2, 0, 0, 0,
                                             0.2, 1.5, 3.0, 12, 36000)
    assert len(msg.pack(mav)) == GPS_INPUT_FRAME_BYTES == 10 + 65 + 2


def test_delay_is_the_software_latency_plus_the_uart_transfer_never_zero():
    assert transfer_ms(None) == 0.0
    assert transfer_ms(115200) == pytest.approx(77 * 10 / 115200 * 1000)
    assert gps_delay_ms(None) == 3  # a network link: the daemon's own latency
    assert gps_delay_ms(115200) == 10  # 3 + 6.5 ms, up
    assert gps_delay_ms(57600) == 17
    assert gps_delay_ms(921600) == 4
    assert gps_delay_ms(57600, signed=True) > gps_delay_ms(57600)
    assert 1 <= gps_delay_ms(10**9) and gps_delay_ms(300) == ARDUPILOT_GPS_DELAY_MAX_MS


def test_run_check_names_the_delay_on_each_open_ardupilot_endpoint_and_not_for_px4():
    from mavlink_bridge.link import MavlinkEndpoint

    cfg = Config()
    pf = Preflight(cfg, "test.toml")
    assert "GPS1_DELAY_MS = 3 " in pf.autopilot_lag(MavlinkEndpoint("udpout:127.0.0.1:14550"))
    assert "GPS1_DELAY_MS = 17 " in pf.autopilot_lag(MavlinkEndpoint("/dev/ttyAMA0,57600"))
    text = pf.autopilot_lag(MavlinkEndpoint("/dev/ttyS1", baud=921600))
    assert "GPS1_DELAY_MS = 4 " in text and "200 ms" in text and text.startswith("; ")
    px4 = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, profile="px4"))
    assert Preflight(px4, "test.toml").autopilot_lag(MavlinkEndpoint("udpout:127.0.0.1:14550")) == ""
