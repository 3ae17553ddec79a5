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
0 disables the message there), ``params`` ("off", "read-only" or "read-write": the
parameter protocol on this link, overriding ``mavlink.params``) and ``name`` (for
stats/logs). mavlink-router's UDP
``mode="normal"`` is accepted as "client"; a ``baud`` list (``"57600,115200"``) uses the first.

Connection strings (``parse_endpoint_url``), as ``pymavlink.mavutil.mavlink_connection``
reads them::

    udpout:HOST:PORT     send to HOST:PORT
    udpin:HOST:PORT      listen on HOST:PORT, answer whoever sent to us
    udp:HOST:PORT        pymavlink's legacy form: listen, the same as udpin
    tcp:HOST:PORT        connect to a TCP server
    tcpin:HOST:PORT      listen for one TCP client
    /dev/ttyAMA0,921600  a serial device (absolute path) at a baud rate (default 115200)

Anything else (another scheme, a port that is not 1..65535, a relative device path) is a
``ValueError`` saying what was expected; whether a host resolves or a port is free is
found out when the endpoint opens (``mavlink_bridge.link``), and retried.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# the package __init__ (run before this module) has set MAVLINK20=1 for pymavlink
from pymavlink import mavutil

from mavlink_bridge.params import PARAM_MODES

DEFAULT_SERIAL_BAUD = 115_200
MAX_SERIAL_BAUD = 12_000_000
MAX_RATE_HZ = 1000.0
# scheme -> (kind the link opens, what it does); "udp:" listens, as in pymavlink
URL_SCHEMES = {
    "udpout": ("udpout", "send to HOST:PORT"),
    "udpin": ("udpin", "listen on HOST:PORT"),
    "udp": ("udpin", "listen on HOST:PORT (pymavlink's udp: is udpin:)"),
    "tcp": ("tcp", "connect to HOST:PORT"),
    "tcpin": ("tcpin", "listen on HOST:PORT for a TCP client"),
}
_UNSUPPORTED = ("udpbcast", "mcast", "ws", "wss", "wsserver", "uds", "unix", "csv")


@dataclass(frozen=True)
class EndpointUrl:
    """A parsed connection string: ``kind`` is udpout, udpin, tcp, tcpin or serial;
    ``address`` is "HOST:PORT" or the serial device."""

    kind: str
    address: str
    baud: int | None = None  # serial only

    @property
    def host_port(self) -> tuple[str, int]:
        host, _, port = self.address.rpartition(":")
        return host, int(port)


def parse_endpoint_url(url, baud: int | None = None) -> EndpointUrl:
    """Validate a pymavlink connection string (module doc); ``ValueError`` saying what is
    wrong and what was expected. ``baud``: a serial device's rate when the URL has none."""
    if not isinstance(url, str):
        raise ValueError(f"expected a connection string or a table, got {url!r}")
    text = url.strip()
    if not text:
        raise ValueError("empty endpoint")
    forms = "udpout:HOST:PORT, udpin:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/DEVICE,BAUD"
    scheme, sep, rest = text.partition(":")
    if sep and not text.startswith("/"):
        if scheme.lower() in URL_SCHEMES:
            kind = URL_SCHEMES[scheme.lower()][0]
            host, sep2, port = rest.rpartition(":")
            if not sep2 or not host:
                raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT")
            if ":" in host:
                raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT (IPv4 address or name; IPv6 is not supported)")
            if not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"{url!r}: port must be 1..65535, got {port!r}")
            return EndpointUrl(kind, f"{host}:{int(port)}")
        if scheme.lower() in _UNSUPPORTED:
            raise ValueError(f"{url!r}: the {scheme}: form is not supported here (use {forms})")
        if scheme.replace(".", "").replace("-", "").isalnum() and rest.isdigit():
            raise ValueError(f"{url!r}: no scheme: write udpin:{text} (listen) or udpout:{text} (send)")
        raise ValueError(f"{url!r}: unknown scheme {scheme!r} (expected {forms})")
    device, sep, baud_text = text.partition(",")
    if not device.startswith("/"):
        raise ValueError(f"{url!r}: a serial device is an absolute path (expected {forms})")
    if sep:
        if not baud_text.strip().isdigit():
            raise ValueError(f"{url!r}: serial URL must be DEVICE,BAUD with an integer baud rate")
        rate = int(baud_text)
    else:
        rate = DEFAULT_SERIAL_BAUD if baud is None else int(baud)
    if not 0 < rate <= MAX_SERIAL_BAUD:
        raise ValueError(f"{url!r}: baud rate must be 1..{MAX_SERIAL_BAUD}, got {rate}")
    return EndpointUrl("serial", device, rate)


@dataclass(frozen=True)
class EndpointConfig:
    url: str
    name: str
    messages: frozenset[str] | None = None  # None: every message the profile sends
    rates: dict[str, float] = field(default_factory=dict)
    params: str | None = None  # parameter protocol here: off, read-only, read-write (None: the bridge's)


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
    allowed = {"type", "mode", "device", "baud", "address", "port", "messages", "rates", "name",
               "params"}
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
    params = d.get("params")
    if params is not None and params not in PARAM_MODES:
        raise ValueError(f"params must be one of {', '.join(PARAM_MODES)}, got {params!r}")
    parse_endpoint_url(url)  # the same rules as a connection string (port, device path)
    return EndpointConfig(url=url, name=name or url, messages=messages, rates=rates, params=params)
