"""The MAVLink command microservice of component 191 (https://mavlink.io/en/services/command.html).

COMMAND_LONG and COMMAND_INT addressed to this component are each answered with one
COMMAND_ACK (to the sender's system and component). A ground station retries a command
it got no ACK for, with ``confirmation`` counting up: every copy is answered (a requested
message is sent again, which is what the retry wants; a restart already under way is
ACCEPTED again and not started twice).

- ``MAV_CMD_REQUEST_MESSAGE`` (512): param1 the message id. One of the messages this
  profile builds is sent once after the ACK, on the link the request came on. A message
  we do not publish: MAV_RESULT_DENIED; one we publish that cannot be built right now (no
  estimate yet, attitude not valid): MAV_RESULT_TEMPORARILY_REJECTED (the spec: "not
  possible now ... retry later"), and nothing is sent.
- ``MAV_CMD_SET_MESSAGE_INTERVAL`` (511): param1 the id, param2 the interval in us (-1:
  stop, 0: the configured rate). For the link the request came on, so a ground station
  behind the autopilot asks for ATTITUDE without handing it to every other link's peers.
- ``MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN`` (246): param2 ("onboard computer") 1 restarts the
  service: the daemon ends its run cleanly (logs closed) and exits with
  ``EXIT_RESTART``, which systemd's ``Restart=on-failure`` restarts. param2 0 (nothing
  for the companion, e.g. an autopilot reboot sent to every component) is ACCEPTED and
  nothing is done; 2 (shut the computer down) and 3 (reboot to the bootloader) are
  UNSUPPORTED: the service has no right to and should not. Refused (TEMPORARILY_REJECTED)
  while the autopilot is armed or the vehicle moves under ``mavlink.reboot = "disarmed"``,
  DENIED under ``"never"``.
- Anything else addressed to us: MAV_RESULT_UNSUPPORTED. A command addressed to every
  component (target_component 0) is answered only when it is one of ours: the others are
  the autopilot's, and an UNSUPPORTED from us would read as its answer.

Pure: ``CommandServer.handle`` returns what to do; the bridge does it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
ONBOARD_NOTHING, ONBOARD_REBOOT, ONBOARD_SHUTDOWN, ONBOARD_BOOTLOADER = 0, 1, 2, 3
OUR_COMMANDS = frozenset({MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE,
                          MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN})
MAX_MESSAGE_RATE_HZ = 100.0  # SET_MESSAGE_INTERVAL below 10 ms is refused
EXIT_RESTART = 75  # EX_TEMPFAIL: not RestartPreventExitStatus=2, so systemd restarts us
REBOOT_POLICIES = ("disarmed", "always", "never")
MAV_COMP_ID_ALL = 0
COMMAND_MESSAGES = frozenset({"COMMAND_LONG", "COMMAND_INT"})


@dataclass(frozen=True)
class Command:
    """One command to us: what the bridge is asked to do (``action``: request_message,
    set_interval, reboot, none) with its arguments, and how to ACK it."""

    command: int
    action: str
    src_system: int
    src_component: int
    message_id: int = 0
    interval_us: float = 0.0
    result: int = MAV_RESULT_ACCEPTED  # for action "none": the ACK's result
    broadcast: bool = False  # sent to every component: answered only when carried out


def ack_fields(cmd: Command, result: int) -> dict:
    return {"command": cmd.command, "result": int(result), "progress": 0, "result_param2": 0,
            "target_system": cmd.src_system, "target_component": cmd.src_component}


class CommandServer:
    """COMMAND_LONG / COMMAND_INT to one component (module doc)."""

    def __init__(self) -> None:
        self.stats: Counter[str] = Counter()  # ACKs sent, by result name

    def handle(self, msg, own: tuple[int, int]) -> Command | None:
        """The command ``msg`` carries for the component ``own`` = (system id, component
        id), or None (not a command, not to it)."""
        if msg.get_type() not in COMMAND_MESSAGES:
            return None
        if int(msg.target_system) != own[0]:
            return None
        cmd_id = int(msg.command)
        tc = int(msg.target_component)
        if tc != own[1] and not (tc == MAV_COMP_ID_ALL and cmd_id in OUR_COMMANDS):
            return None
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kw = {"broadcast": tc != own[1]}
        p1, p2 = float(msg.param1), float(msg.param2)
        if cmd_id in OUR_COMMANDS and not (math.isfinite(p1) and math.isfinite(p2)):
            # NaN or infinity where an id or an action is expected: not a valid command
            return Command(cmd_id, "none", *src, result=MAV_RESULT_DENIED, **kw)
        if cmd_id == MAV_CMD_REQUEST_MESSAGE:
            return Command(cmd_id, "request_message", *src, message_id=int(p1), **kw)
        if cmd_id == MAV_CMD_SET_MESSAGE_INTERVAL:
            return Command(cmd_id, "set_interval", *src, message_id=int(p1), interval_us=p2, **kw)
        if cmd_id == MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            action = round(p2)
            if action == ONBOARD_REBOOT:
                return Command(cmd_id, "reboot", *src, **kw)
            if kw["broadcast"]:  # an autopilot reboot sent to every component: not ours
                return None
            if action == ONBOARD_NOTHING:
                return Command(cmd_id, "none", *src, result=MAV_RESULT_ACCEPTED)
            return Command(cmd_id, "none", *src, result=MAV_RESULT_UNSUPPORTED)
        if kw["broadcast"]:
            return None
        return Command(cmd_id, "none", *src, result=MAV_RESULT_UNSUPPORTED)

    def count(self, result: int) -> None:
        names = {0: "accepted", 1: "temporarily_rejected", 2: "denied", 3: "unsupported",
                 4: "failed"}
        self.stats[names.get(result, str(result))] += 1
