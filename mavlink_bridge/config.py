"""Endpoint configuration in mavlink-router's vocabulary -> pymavlink URL and scheduling.

Entries (TOML tables or dicts; keys are case-insensitive, so mavlink-router's ``Device``,
``Baud``, ``Address``, ``Port``, ``Mode`` work too)::

    {type="serial", device="/dev/ttyAMA0", baud=921600}
    {type="udp", mode="client", address="127.0.0.1", port=14550}   # sends to   -> udpout:
    {type="udp", mode="server", address="0.0.0.0",   port=14550}   # binds, answers senders -> udpin:
    {type="tcp", mode="client", address="192.168.1.2", port=5760}  # connects   -> tcp:
    {type="tcp", mode="server", address="0.0.0.0",   port=5760}    # listens    -> tcpin:

each with optional ``messages=["GPS_INPUT", "HEARTBEAT", ...]`` (allow-list: only these are
sent there) and ``rates={ATTITUDE=20}`` (Hz, overriding the bridge's rate for this endpoint;
0 disables the message there), and ``name`` (for stats/logs). mavlink-router's UDP
``mode="normal"`` is accepted as "client"; a ``baud`` list (``"57600,115200"``) uses the first.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# the package __init__ (run before this module) has set MAVLINK20=1 for pymavlink
from pymavlink import mavutil

DEFAULT_SERIAL_BAUD = 115_200
MAX_RATE_HZ = 1000.0


@dataclass(frozen=True)
class EndpointConfig:
    url: str
    name: str
    messages: frozenset[str] | None = None  # None: every message the profile sends
    rates: dict[str, float] = field(default_factory=dict)


def known_message(name: str) -> bool:
    return hasattr(mavutil.mavlink, "MAVLINK_MSG_ID_" + name)


def _message_name(value) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"message names must be non-empty strings, got {value!r}")
    name = value.strip().upper()
    if not known_message(name):
        raise ValueError(f"unknown MAVLink message {value!r}")
    return name


def _port(value) -> int:
    try:
        port = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"port must be an integer, got {value!r}") from None
    if not 0 < port < 65536 or isinstance(value, bool):
        raise ValueError(f"port must be 1..65535, got {value!r}")
    return port


def _baud(value) -> int:
    if value is None:
        return DEFAULT_SERIAL_BAUD
    if isinstance(value, str):
        value = value.split(",")[0].strip()
    if isinstance(value, (list, tuple)):
        if not value:
            raise ValueError("empty baud list")
        value = value[0]
    try:
        baud = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"baud must be an integer, got {value!r}") from None
    if baud <= 0 or isinstance(value, bool):
        raise ValueError(f"baud must be > 0, got {value!r}")
    return baud


def parse_endpoint_config(entry: dict) -> EndpointConfig:
    """Validate one endpoint entry; raises ``ValueError`` with the offending key."""
    if not isinstance(entry, dict):
        raise ValueError(f"endpoint entry must be a table, got {type(entry).__name__}")
    d = {str(k).lower(): v for k, v in entry.items()}
    allowed = {"type", "mode", "device", "baud", "address", "port", "messages", "rates", "name"}
    unknown = set(d) - allowed
    if unknown:
        raise ValueError(f"unknown endpoint key(s): {sorted(unknown)}")
    kind = str(d.get("type", "")).lower()
    if kind in ("uart", "serial"):
        device = d.get("device")
        if not isinstance(device, str) or not device:
            raise ValueError("serial endpoint needs device=\"/dev/...\"")
        if "," in device:
            raise ValueError(f"device must not contain ',': {device!r}")
        url = f"{device},{_baud(d.get('baud'))}"
    elif kind in ("udp", "tcp"):
        mode = str(d.get("mode", "client")).lower()
        if kind == "udp" and mode == "normal":
            mode = "client"
        if mode not in ("client", "server"):
            raise ValueError(f"{kind} mode must be \"client\" or \"server\", got {mode!r}")
        address = d.get("address")
        if address is None:
            address = "0.0.0.0" if mode == "server" else None
        if not isinstance(address, str) or not address or ":" in address:
            raise ValueError(f"{kind} endpoint needs address=\"HOST\" (IPv4 or name)")
        port = _port(d.get("port"))
        scheme = {("udp", "client"): "udpout", ("udp", "server"): "udpin",
                  ("tcp", "client"): "tcp", ("tcp", "server"): "tcpin"}[(kind, mode)]
        url = f"{scheme}:{address}:{port}"
    else:
        raise ValueError(f"endpoint type must be serial, udp or tcp, got {d.get('type')!r}")

    messages = d.get("messages")
    if messages is not None:
        if isinstance(messages, str) or not hasattr(messages, "__iter__"):
            raise ValueError("messages must be a list of MAVLink message names")
        messages = frozenset(_message_name(m) for m in messages)
    rates_in = d.get("rates") or {}
    if not isinstance(rates_in, dict):
        raise ValueError("rates must be a table {MESSAGE = Hz}")
    rates: dict[str, float] = {}
    for k, v in rates_in.items():
        name = _message_name(k)
        try:
            hz = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"rate of {name} must be a number, got {v!r}") from None
        if not 0.0 <= hz <= MAX_RATE_HZ or isinstance(v, bool):
            raise ValueError(f"rate of {name} must be 0..{MAX_RATE_HZ:g} Hz, got {v!r}")
        rates[name] = hz
    name = d.get("name")
    if name is not None and not isinstance(name, str):
        raise ValueError("name must be a string")
    return EndpointConfig(url=url, name=name or url, messages=messages, rates=rates)
