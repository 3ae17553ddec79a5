"""MAVLink endpoints (pymavlink transports that never raise nor block) and the bridge.

``MavlinkEndpoint`` wraps ``pymavlink.mavutil`` connections. pymavlink's own transports
swallow send errors (so nothing could be counted), print to stdout, and its TCP client
connects with a blocking ``connect`` and ``time.sleep`` retries; so the endpoint uses
thin subclasses whose ``write`` raises ``OSError`` and whose TCP client adopts a socket
connected here without blocking. Parsing, encoding, sequence numbers and signing stay
pymavlink's.

``MavlinkBridge.tick`` is driven by the caller's monotonic time and reads no clock; the
endpoints read an injectable clock only for reopen backoff (and signing reads the wall
clock once, at start, for its initial timestamp).

Nothing an endpoint does can block the others or the caller: every socket and tty is
non-blocking; stream transports (TCP, serial) queue whole frames up to a bound and drop
whole frames beyond it (``dropped_backpressure``), so a reader that stalls only loses its
own messages and never receives a torn frame.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import math
import os
import select
import socket
import struct
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

from fusion.estimate import NavEstimate
from drivers.backoff import Backoff
from mavlink_bridge.config import EndpointConfig, parse_endpoint_config, parse_endpoint_url
from mavlink_bridge.messages import (
    COMPANION_COMPONENT_ID,
    DEFAULT_SOURCE_SYSTEM_ID,
    GPS_FIX_TYPE_3D,
    MAV_AUTOPILOT_GENERIC,
    MAV_AUTOPILOT_INVALID,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_TYPE_GROUND_ROVER,
    SENSORS_GPS_INS,
    MavSeverity,
    MavState,
    attitude_fields,
    autopilot_version_fields,
    global_position_int_fields,
    global_position_sensor_fields,
    gps_input_fields,
    gps_raw_int_fields,
    heartbeat_fields,
    hil_gps_fields,
    statustext_chunks,
    sys_status_fields,
)
from mavlink_bridge.autopilot_check import AutopilotCheck
from mavlink_bridge.commands import (
    COMMAND_MESSAGES,
    MAX_MESSAGE_RATE_HZ,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    Command,
    CommandServer,
    ack_fields,
)
from mavlink_bridge.lag import gps_delay_ms
from mavlink_bridge.params import PARAM_MESSAGES, PARAM_MODES, ParamProvider, ParamServer
from mavlink_bridge.signing import (
    PERSIST_INTERVAL_S,
    PERSIST_LEAD_S,
    TICKS_PER_S,
    SigningTimestampStore,
)

# pymavlink after the package __init__, which has set MAVLINK20=1
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # pymavlink was imported before this package set MAVLINK20: reload as MAVLink 2.
    mavutil.set_dialect(mavutil.current_dialect)

log = logging.getLogger("companion.mavlink")

NS_PER_S = 1_000_000_000
REOPEN_BACKOFF_MIN_S = 0.5
REOPEN_BACKOFF_MAX_S = 1.0  # a restarted peer is reached again within ~1 s
TCP_CONNECT_TIMEOUT_S = 3.0  # a pending non-blocking connect older than this is abandoned
TCP_TX_BUFFER_MAX_BYTES = 64 * 1024  # whole frames queued while the kernel buffer is full
SERIAL_TX_BUFFER_MAX_BYTES = 8 * 1024  # ~0.7 s at 115200 baud: older data is not worth sending
POLL_MAX_MESSAGES = 256  # per poll() call, so a flood cannot stall the caller

_WOULD_BLOCK = (errno.EAGAIN, errno.EWOULDBLOCK)
MAV_MODE_FLAG_SAFETY_ARMED = 128  # HEARTBEAT.base_mode: the autopilot is armed
# with signing on, these are accepted only signed (issue 18): they change the component
SIGNED_ONLY_MESSAGE_IDS = frozenset({mavutil.mavlink.MAVLINK_MSG_ID_PARAM_SET,
                                     mavutil.mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
                                     mavutil.mavlink.MAVLINK_MSG_ID_COMMAND_INT})


class _NoPeer(Exception):
    """Nothing to send to yet (server socket without client, TCP not connected)."""


class _UdpOut(mavutil.mavudp):
    def write(self, buf):
        if self.destination_addr[0] != self.resolved_destination_addr:
            self.resolved_destination_addr = self.destination_addr[0]
            self.destination_addr = (
                socket.gethostbyname(self.destination_addr[0]),
                self.destination_addr[1],
            )
        self.port.sendto(buf, self.destination_addr)


class _UdpIn(mavutil.mavudp):
    def write(self, buf):
        if not self.clients:
            raise _NoPeer("no UDP client has sent to us yet")
        for address in list(self.clients):
            self.port.sendto(buf, address)


class _StreamTx:
    """Whole-frame transmit queue for a non-blocking stream (no torn frames).

    ``send`` writes what it can and returns the byte count, or raises ``BlockingIOError``.
    """

    def __init__(self, max_bytes: int = TCP_TX_BUFFER_MAX_BYTES) -> None:
        self.out = bytearray()
        self.max_bytes = max_bytes

    def write(self, send: Callable[[bytes], int], buf: bytes) -> None:
        if len(self.out) + len(buf) > self.max_bytes:
            self.flush(send)
            if len(self.out) + len(buf) > self.max_bytes:
                raise BlockingIOError(errno.ENOBUFS, "transmit queue full: frame dropped")
        self.out += buf
        self.flush(send)

    def flush(self, send: Callable[[bytes], int]) -> None:
        while self.out:
            try:
                n = send(bytes(self.out))
            except BlockingIOError:
                return
            if not n or n <= 0:
                return
            del self.out[:n]


class _TcpClient(mavutil.mavtcp):
    """pymavlink TCP client adopting an already connected non-blocking socket."""

    def __init__(self, sock: socket.socket, device: str, **kwargs) -> None:
        self._adopt = sock
        self._tx = _StreamTx()
        self.peer_closed = False
        super().__init__(device, autoreconnect=False, retries=0, **kwargs)

    def do_connect(self):
        self.port = self._adopt
        self.port.setblocking(False)
        mavutil.set_close_on_exec(self.port.fileno())
        self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def reconnect(self):  # the endpoint reconnects, with backoff
        self.peer_closed = True

    # pymavlink's versions print to stdout, then call reconnect()
    handle_disconnect = handle_eof = reconnect

    def recv(self, n=None):
        if self.peer_closed:
            return b""
        return super().recv(n)

    def write(self, buf):
        if self.peer_closed:
            raise ConnectionResetError(errno.ECONNRESET, "TCP peer closed")
        try:
            self._tx.write(self.port.send, buf)
        except BlockingIOError:
            raise
        except OSError as e:
            if e.errno in (errno.ECONNRESET, errno.EPIPE, errno.ENOTCONN):
                self.peer_closed = True
            raise


class _TcpServer(mavutil.mavtcpin):
    """pymavlink TCP server; one client at a time, accepted in ``recv``."""

    def __init__(self, *args, **kwargs) -> None:
        self._tx = _StreamTx()
        super().__init__(*args, **kwargs)

    def _drop_client(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except OSError:
                pass
        self.port = None
        self.fd = self.listen.fileno()
        self._tx = _StreamTx()

    def recv(self, n=None):
        if self.port is not None:
            try:
                data = self.port.recv(n or self.mav.bytes_needed())
            except BlockingIOError:
                return b""
            except OSError:
                self._drop_client()
                return b""
            if data == b"":  # EOF: the client left; listen for the next one
                self._drop_client()
            return data
        return super().recv(n)

    def write(self, buf):
        if self.port is None:
            raise _NoPeer("no TCP client connected")
        try:
            self._tx.write(self.port.send, buf)
        except BlockingIOError:
            raise
        except OSError:
            self._drop_client()
            raise


class _Serial(mavutil.mavserial):
    """pymavlink serial port written through a non-blocking fd and a whole-frame queue."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._tx = _StreamTx(SERIAL_TX_BUFFER_MAX_BYTES)
        self._wfd = self.port.fileno()
        flags = fcntl.fcntl(self._wfd, fcntl.F_GETFL)
        fcntl.fcntl(self._wfd, fcntl.F_SETFL, flags | os.O_NONBLOCK)

    def _send(self, data: bytes) -> int:
        return os.write(self._wfd, data)

    def write(self, buf):
        self._tx.write(self._send, bytes(buf))


@dataclass
class EndpointStats:
    """Counters of one endpoint (all monotonic, never reset)."""

    sent: int = 0  # messages handed to the transport
    send_errors: int = 0  # transport raised (socket/serial error)
    dropped_no_peer: int = 0  # not connected / no client to send to
    dropped_backpressure: int = 0  # whole frames dropped: the reader is too slow (queue full)
    encode_errors: int = 0  # fields pymavlink could not pack (bug upstream)
    received: int = 0  # valid MAVLink messages parsed
    bad_frames: int = 0  # pymavlink BAD_DATA (garbage, bad CRC, bad length)
    unknown_messages: int = 0  # well-framed, but a message id our dialect does not know
    signature_rejected: int = 0  # signing on: unsigned (require_signed) or bad signature
    recv_errors: int = 0
    opens: int = 0
    open_errors: int = 0
    disconnects: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class _Resolver:
    """A host name resolved on a helper thread (``getaddrinfo`` can block for seconds
    when DNS is unreachable; the fusion loop must not). ``result`` is the IPv4 address,
    ``error`` the reason it failed; both None while it runs."""

    def __init__(self, host: str) -> None:
        self.host = host
        self.result: str | None = None
        self.error: str | None = None
        self.done = threading.Event()
        threading.Thread(target=self._run, name=f"resolve-{host}", daemon=True).start()

    def _run(self) -> None:
        try:
            infos = socket.getaddrinfo(self.host, None, socket.AF_INET)
            self.result = infos[0][4][0]
        except (OSError, IndexError) as e:
            self.error = f"cannot resolve host {self.host!r}: {e}"
        finally:
            self.done.set()


def _is_ipv4(host: str) -> bool:
    try:
        socket.inet_aton(host)
    except OSError:
        return False
    return host.count(".") == 3


class MavlinkEndpoint:
    """One MAVLink link. ``send`` and ``poll`` never raise and never block for long.

    URL forms (``mavlink_bridge.config.parse_endpoint_url``; a bad one is a ``ValueError``):
    ``udpout:HOST:PORT``, ``udpin:HOST:PORT`` (and pymavlink's ``udp:HOST:PORT``, which
    listens too), ``tcp:HOST:PORT`` (client), ``tcpin:HOST:PORT`` (server, one client),
    serial ``/dev/ttyX,BAUD`` or ``/dev/ttyX`` with ``baud``. A host name is resolved on
    a helper thread. A link that cannot be opened (no such host, port in use, connection
    refused, no such device) or a TCP peer that went away is reopened on later calls
    with backoff 0.5 s doubling to 1 s (``drivers.backoff.Backoff``); ``problem`` says
    why it is down meanwhile (None while it works).

    ``messages`` (allow-list of message names) and ``rates`` (``{name: Hz}``, 0 disables)
    are per-endpoint scheduling for ``MavlinkBridge``; ``from_config`` builds an endpoint
    from a mavlink-router-style entry (see ``mavlink_bridge.config``).
    """

    def __init__(
        self,
        url: str,
        source_system: int = DEFAULT_SOURCE_SYSTEM_ID,
        source_component: int = COMPANION_COMPONENT_ID,
        *,
        baud: int | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        messages: Iterable[str] | None = None,
        rates: dict[str, float] | None = None,
        name: str | None = None,
        params: str | None = None,
    ) -> None:
        self.url = url
        self.name = name or url
        parsed = parse_endpoint_url(url, baud)
        self.kind, self._address, self._baud = parsed.kind, parsed.address, parsed.baud
        self._resolver: _Resolver | None = None
        self._resolved: str | None = None  # "IP:PORT" once the host name is resolved
        self.problem: str | None = None  # why the link is down / failing (None: fine)
        self.problem_kind: str | None = None  # resolve, listen, open, connect, send
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self.messages: frozenset[str] | None = (
            None if messages is None else frozenset(m.upper() for m in messages)
        )
        self.rates: dict[str, float] = {k.upper(): float(v) for k, v in (rates or {}).items()}
        self.configured_rates = dict(self.rates)  # as configured (SET_MESSAGE_INTERVAL's "default")
        if params is not None and params not in PARAM_MODES:
            raise ValueError(f"params must be one of {PARAM_MODES}, got {params!r}")
        self.params: str | None = params  # parameter protocol here (None: the bridge's mode)
        self.autopilot_armed = False  # from the autopilot's HEARTBEAT.base_mode on this link
        self._clock_ns = clock_ns
        self.stats = EndpointStats()
        self._signing_key: bytes | None = None
        self._require_signed = False
        self._signing_ts = 0
        self._link_id: int | None = None
        self.conn: mavutil.mavfile | None = None
        self.last_error: str | None = None
        self.autopilot_system_id: int | None = None
        self.autopilot_component_id: int | None = None
        self._backoff = Backoff(REOPEN_BACKOFF_MIN_S, REOPEN_BACKOFF_MAX_S)
        self._next_open_ns = 0
        self._pending_sock: socket.socket | None = None
        self._pending_since_ns = 0
        self._closed = False
        self._try_open()

    @classmethod
    def from_config(cls, entry: dict | EndpointConfig, **kwargs) -> "MavlinkEndpoint":
        """An endpoint from a mavlink-router-style dict (or a parsed ``EndpointConfig``)."""
        cfg = entry if isinstance(entry, EndpointConfig) else parse_endpoint_config(entry)
        return cls(cfg.url, messages=cfg.messages, rates=cfg.rates, name=cfg.name,
                   params=cfg.params, **kwargs)

    def allows(self, name: str) -> bool:
        return self.messages is None or name in self.messages

    def asked_for(self, name: str) -> bool:
        """``name`` is named for this link: in its allow-list or its rates (configured, or
        set by MAV_CMD_SET_MESSAGE_INTERVAL)."""
        return (self.messages is not None and name in self.messages) or self.rates.get(name, 0.0) > 0.0

    def set_source(self, system: int | None = None, component: int | None = None) -> None:
        """Change the (system, component) of outgoing messages, now and after reopens."""
        if system is not None:
            self.source_system = int(system)
        if component is not None:
            self.source_component = int(component)
        if self.conn is not None:
            self.conn.mav.srcSystem = self.source_system
            self.conn.mav.srcComponent = self.source_component

    # -- signing -------------------------------------------------------------------------
    def setup_signing(self, key: bytes, *, require_signed: bool = False,
                      initial_timestamp: int = 0, link_id: int | None = None) -> None:
        """Sign every outgoing frame with ``key``; with ``require_signed`` drop (and count)
        incoming frames that are unsigned or badly signed, else accept unsigned ones."""
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self._signing_key = bytes(key)
        self._require_signed = bool(require_signed)
        self._signing_ts = max(self._signing_ts, int(initial_timestamp))
        if link_id is not None:
            self._link_id = int(link_id) & 0xFF
        if self.conn is not None:
            self._apply_signing(self.conn)

    def _allow_unsigned(self, mav, msg_id) -> bool:
        """pymavlink's question for an unsigned frame while signing is on: refused with
        ``require_signed``, and always for what changes us (PARAM_SET, COMMAND_LONG,
        COMMAND_INT): with signing on, only a holder of the key may do that."""
        return not self._require_signed and msg_id not in SIGNED_ONLY_MESSAGE_IDS

    def _apply_signing(self, conn) -> None:
        if self._signing_key is None:
            return
        conn.setup_signing(self._signing_key, sign_outgoing=True,
                           allow_unsigned_callback=self._allow_unsigned,
                           initial_timestamp=self._signing_ts, link_id=self._link_id)
        self._link_id = conn.mav.signing.link_id

    @property
    def signing_timestamp(self) -> int:
        """The next timestamp this endpoint signs with (0 without signing)."""
        if self.conn is not None and self._signing_key is not None:
            self._signing_ts = max(self._signing_ts, int(self.conn.mav.signing.timestamp))
        return self._signing_ts

    def advance_signing_timestamp(self, timestamp: int) -> None:
        """Raise (never lower) the signing timestamp, e.g. to the now-based value."""
        self._signing_ts = max(self.signing_timestamp, int(timestamp))
        if self.conn is not None and self._signing_key is not None:
            self.conn.mav.signing.timestamp = self._signing_ts

    # -- life cycle ----------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """Transport open (for tcpin/udpin: listening, maybe without a client)."""
        return self.conn is not None

    @property
    def address(self) -> str:
        """HOST:PORT or the serial device, as configured."""
        return self._address

    @property
    def reopen_due_ns(self) -> int | None:
        """When the next attempt to open this link is due (None: open, closed, or a TCP
        connect pending: checked at every poll)."""
        if self.conn is not None or self._closed or self._pending_sock is not None:
            return None
        return self._next_open_ns

    @property
    def baud(self) -> int | None:
        """A serial endpoint's rate (None for network links)."""
        return self._baud

    def _open_failed(self, exc: BaseException | str, kind: str | None = None) -> None:
        self.stats.open_errors += 1
        self.last_error = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
        if kind is None:
            kind = {"udpin": "listen", "tcpin": "listen", "tcp": "connect",
                    "serial": "open"}.get(self.kind, "open")
        what = {"listen": f"cannot listen on {self._address}",
                "connect": f"cannot connect to {self._address}",
                "open": f"cannot open {self._address}" if self.kind == "serial"
                        else f"cannot send to {self._address}",
                "resolve": "", "send": ""}[kind]
        self.problem = f"{what}: {self._reason(exc)}" if what else self._reason(exc)
        self.problem_kind = kind
        self._schedule_reopen()

    @staticmethod
    def _reason(exc: BaseException | str) -> str:
        if isinstance(exc, str):
            return exc
        if isinstance(exc, OSError) and isinstance(exc.errno, int) and exc.errno > 0:
            return f"[Errno {exc.errno}] {os.strerror(exc.errno)}"  # pyserial repeats the path
        return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__

    def _schedule_reopen(self) -> None:
        self._next_open_ns = self._clock_ns() + int(self._backoff.next_delay_s() * NS_PER_S)

    def _opened(self, conn: mavutil.mavfile) -> None:
        self._apply_signing(conn)
        self.conn = conn
        self.stats.opens += 1
        self.problem = self.problem_kind = None
        self._backoff.reset()

    def _target(self) -> str | None:
        """HOST:PORT with the host as an IPv4 address (serial: the device); None while a
        name is being resolved (the failure, if any, is reported through _open_failed)."""
        if self.kind == "serial":
            return self._address
        host, _, port = self._address.rpartition(":")
        if _is_ipv4(host):
            return self._address
        if self._resolved is not None:
            return self._resolved
        if self._resolver is None:
            self._resolver = _Resolver(host)
        r = self._resolver
        if not r.done.is_set():
            return None
        self._resolver = None
        if r.result is None:
            self._open_failed(r.error or f"cannot resolve host {host!r}", "resolve")
            return None
        self._resolved = f"{r.result}:{port}"
        return self._resolved

    def _kwargs(self) -> dict:
        return {"source_system": self.source_system, "source_component": self.source_component}

    def _try_open(self) -> None:
        if self._closed or self.conn is not None:
            return
        if self._pending_sock is not None:
            self._check_tcp_connect()
            return
        if self._clock_ns() < self._next_open_ns:
            return
        target = self._target()
        if target is None:
            return
        try:
            if self.kind == "udpout":
                self._opened(_UdpOut(target, input=False, **self._kwargs()))
            elif self.kind == "udpin":
                self._opened(_UdpIn(target, input=True, **self._kwargs()))
            elif self.kind == "tcpin":
                self._opened(_TcpServer(target, **self._kwargs()))
            elif self.kind == "serial":
                self._opened(_Serial(target, baud=self._baud, **self._kwargs()))
            else:
                self._start_tcp_connect(target)
        except Exception as e:  # noqa: BLE001 - any open failure means "retry later"
            self._resolved = None  # a name is resolved again on the next attempt
            self._open_failed(e)

    def _start_tcp_connect(self, target: str) -> None:
        host, _, port = target.rpartition(":")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        err = sock.connect_ex((host, int(port)))
        if err not in (0, errno.EINPROGRESS, errno.EALREADY, *_WOULD_BLOCK):
            sock.close()
            raise ConnectionRefusedError(err, os.strerror(err))
        self._pending_sock = sock
        self._pending_since_ns = self._clock_ns()
        self._check_tcp_connect()

    def _check_tcp_connect(self) -> None:
        sock = self._pending_sock
        assert sock is not None
        try:
            _, writable, _ = select.select([], [sock], [], 0)
            if not writable:
                if self._clock_ns() - self._pending_since_ns > TCP_CONNECT_TIMEOUT_S * NS_PER_S:
                    raise TimeoutError(errno.ETIMEDOUT, "TCP connect timed out")
                return
            err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err != 0:
                raise ConnectionRefusedError(err, os.strerror(err))
            self._pending_sock = None
            self._opened(_TcpClient(sock, self._address, **self._kwargs()))
        except Exception as e:  # noqa: BLE001
            self._pending_sock = None
            try:
                sock.close()
            except OSError:
                pass
            self._open_failed(e)

    def _drop_connection(self, reason: str) -> None:
        """Close a broken client connection and schedule a reconnect with backoff."""
        self.stats.disconnects += 1
        self.last_error = reason
        self.problem, self.problem_kind = f"disconnected: {reason}", "connect"
        self._resolved = None
        self.signing_timestamp  # keep the last one for the next connection  # noqa: B018
        self._close_conn()
        self._schedule_reopen()

    def _close_conn(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass

    def close(self) -> None:
        self._closed = True
        if self._pending_sock is not None:
            try:
                self._pending_sock.close()
            except OSError:
                pass
            self._pending_sock = None
        self._close_conn()

    # -- I/O -----------------------------------------------------------------------------
    def send(self, name: str, fields: dict) -> bool:
        """Encode ``name`` (e.g. ``"GPS_INPUT"``) from ``fields`` and send it. Never raises."""
        self._try_open()
        conn = self.conn
        if conn is None:
            self.stats.dropped_no_peer += 1
            return False
        try:
            args = {k: (v.encode("utf-8") if isinstance(v, str) else v) for k, v in fields.items()}
            msg = getattr(conn.mav, name.lower() + "_encode")(**args)
        except Exception as e:  # noqa: BLE001
            self.stats.encode_errors += 1
            self.last_error = f"encode {name}: {type(e).__name__}: {e}"
            return False
        try:
            conn.mav.send(msg)
        except _NoPeer:
            self.stats.dropped_no_peer += 1
            return False
        except BlockingIOError:  # queue/socket buffer full: this whole frame is dropped
            self.stats.dropped_backpressure += 1
            return False
        except struct.error as e:  # a field out of its wire type's range: packing failed
            self.stats.encode_errors += 1
            self.last_error = f"pack {name}: {e}"
            return False
        except Exception as e:  # noqa: BLE001 - OSError, serial errors, anything
            self.stats.send_errors += 1
            self.last_error = f"send {name}: {type(e).__name__}: {e}"
            if getattr(conn, "peer_closed", False):
                self._drop_connection(self.last_error)
            else:  # e.g. network unreachable: the link stays open, the sends fail
                self.problem = f"cannot send to {self._address}: {self._reason(e)}"
                self.problem_kind = "send"
            return False
        self.stats.sent += 1
        if self.problem_kind == "send":
            self.problem = self.problem_kind = None
        return True

    def poll(self, max_messages: int = POLL_MAX_MESSAGES) -> list:
        """Read pending incoming messages without blocking; returns the valid ones."""
        self._try_open()
        conn = self.conn
        out = []
        if conn is None:
            return out
        for _ in range(max_messages):
            if not self._worth_reading(conn):
                break
            try:
                msg = conn.recv_match(blocking=False)
            except Exception as e:  # noqa: BLE001
                self.stats.recv_errors += 1
                self.last_error = f"recv: {type(e).__name__}: {e}"
                if self.kind == "serial" and self.conn is conn:  # e.g. pty hang-up: reopen
                    self._drop_connection(self.last_error)
                break
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if getattr(msg, "reason", "") == "Invalid signature":
                    self.stats.signature_rejected += 1
                else:
                    self.stats.bad_frames += 1
                continue
            if mtype.startswith("UNKNOWN_"):
                self.stats.unknown_messages += 1
                continue
            self.stats.received += 1
            self._learn(msg)
            out.append(msg)
        if getattr(conn, "peer_closed", False) and self.conn is conn:
            self._drop_connection("TCP peer closed")
        return out

    @staticmethod
    def _worth_reading(conn) -> bool:
        """Bytes wait in the kernel (``select`` with no timeout), or the parser already
        holds a whole frame (a datagram of several messages): only then is pymavlink's
        ``recv_match`` called. On an empty non-blocking socket it raises and catches
        EAGAIN and parses nothing, 30-35 us a call (``benchmarks.profile``: mavudp.recv),
        at every tick of every endpoint; the check costs a few."""
        mav = conn.mav
        if mav.buf_len() >= mav.expected_length:
            return True
        fd = getattr(conn, "fd", None)
        if fd is None:
            return True
        try:
            readable, _, _ = select.select((fd,), (), (), 0)
        except (OSError, ValueError):  # a closed fd: let recv report it
            return True
        return bool(readable)

    def is_own(self, msg) -> bool:
        """``msg`` carries this endpoint's own (system, component): an echo of ours."""
        return (msg.get_srcSystem(), msg.get_srcComponent()) == (self.source_system,
                                                                 self.source_component)

    def _learn(self, msg) -> None:
        if msg.get_type() != "HEARTBEAT" or self.is_own(msg):
            return
        if getattr(msg, "autopilot", MAV_AUTOPILOT_INVALID) == MAV_AUTOPILOT_INVALID:
            return
        self.autopilot_system_id = msg.get_srcSystem()
        self.autopilot_component_id = msg.get_srcComponent()
        self.autopilot_armed = bool(int(msg.base_mode) & MAV_MODE_FLAG_SAFETY_ARMED)

    def __repr__(self) -> str:
        return f"MavlinkEndpoint({self.name!r}, connected={self.connected})"


PROFILES = ("ardupilot", "px4", "standalone")

# message -> which bridge rate argument sets its default (None: a fixed default below)
_PROFILE_MESSAGES: dict[str, tuple[tuple[str, str | None, float], ...]] = {
    # ArduPilot: GPS_INPUT (GPS1_TYPE=14) from the companion's own component 191.
    "ardupilot": (
        ("HEARTBEAT", "heartbeat", 1.0),
        ("GPS_INPUT", "gps", 5.0),
        ("ATTITUDE", "attitude", 10.0),
    ),
    # PX4: HIL_GPS (MAV_USEHILGPS=1), accepted only from the autopilot's own system id,
    # and GLOBAL_POSITION_SENSOR (aux global position, newer PX4: EKF2_AGP0_ID = its id) at
    # the same rate while aux_global_position_id >= 1. ATTITUDE is off by default (it would
    # come from the vehicle's system id: GCSs might mix it with the autopilot's).
    "px4": (
        ("HEARTBEAT", "heartbeat", 1.0),
        ("HIL_GPS", "gps", 5.0),
        ("GLOBAL_POSITION_SENSOR", "aux", 5.0),
        ("ATTITUDE", None, 0.0),
    ),
    # No autopilot: the unit is the vehicle (component 1) for QGroundControl.
    "standalone": (
        ("HEARTBEAT", "heartbeat", 1.0),
        ("GLOBAL_POSITION_INT", "gps", 5.0),
        ("GPS_RAW_INT", "gps", 5.0),
        ("ATTITUDE", "attitude", 10.0),
        ("SYS_STATUS", None, 1.0),
    ),
}

# Health events the daemon reports (bridge.health_event(key)): text, severity.
# px4 profile: STATUSTEXT carries the autopilot's system id (with component 191), so a
# ground station's message view would show it as the autopilot's words; the text names
# its origin (issue 18)
PX4_TEXT_PREFIX = "companion: "
HEALTH_TEXTS: dict[str, tuple[str, int]] = {
    "gps_lost": ("GPS lost", MavSeverity.WARNING),
    "gps_regained": ("GPS regained", MavSeverity.INFO),
    "magnetic_disturbance": ("magnetic disturbance", MavSeverity.WARNING),
    "calibration_missing": ("calibration missing", MavSeverity.ERROR),
    "logging_stopped": ("logging stopped", MavSeverity.ERROR),
    "imu_lost": ("IMU lost: attitude not published", MavSeverity.CRITICAL),
    "imu_regained": ("IMU regained", MavSeverity.INFO),
    "filter_reset": ("navigation filter reset", MavSeverity.WARNING),
    "imu_source_restarted": ("IMU source restarted after an error", MavSeverity.WARNING),
    "gps_source_restarted": ("GPS source restarted after an error", MavSeverity.WARNING),
    "imu_source_failed": ("IMU source failed: service restart needed", MavSeverity.CRITICAL),
    "gps_source_failed": ("GPS source failed: service restart needed", MavSeverity.CRITICAL),
    "yaw_reset_gps": ("yaw reset from GPS", MavSeverity.WARNING),
    "yaw_reset_mag": ("yaw reset from magnetometer", MavSeverity.WARNING),
    "mag_inconsistent": ("magnetometer heading disagrees with GPS: not used", MavSeverity.WARNING),
    "tilt_reset": ("attitude re-levelled (tilt reset)", MavSeverity.WARNING),
    "clock_stepped": ("system clock stepped; timing is monotonic", MavSeverity.WARNING),
    "log_dropping": ("log dropping records: disk too slow", MavSeverity.WARNING),
}

_OPPOSITE_EVENTS = {"gps_lost": "gps_regained", "gps_regained": "gps_lost",
                    "imu_lost": "imu_regained", "imu_regained": "imu_lost"}
STATUSTEXT_DEDUP_S = 5.0  # the same text+severity again within this is dropped
# (a re-announcement of a persistent condition, health_event(repeat=True), is not)
# The position message each profile sends (the one the daemon's status line counts).
POSITION_MESSAGES = {"ardupilot": "GPS_INPUT", "px4": "HIL_GPS",
                     "standalone": "GLOBAL_POSITION_INT"}
AUX_GLOBAL_POSITION_ID = 1  # GLOBAL_POSITION_SENSOR.id (PX4 EKF2_AGP0_ID; 0 = not sent)
STATUSTEXT_MIN_INTERVAL_S = 0.2  # at most 5 STATUSTEXT per second, one per tick
STATUSTEXT_QUEUE_MAX = 16  # beyond this the oldest queued text is dropped
GPS_TIME_RESYNC_S: float | None = None  # None: a GPS time going back is skipped forever
INCOMING_TYPES = frozenset(
    {"HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "STATUSTEXT"}
)


_MESSAGES_WITHOUT_ESTIMATE = frozenset({"HEARTBEAT"})
# what MAV_CMD_REQUEST_MESSAGE / SET_MESSAGE_INTERVAL may ask for: what _build builds
REQUESTABLE_MESSAGES = frozenset({"HEARTBEAT", "SYS_STATUS", "GPS_INPUT", "HIL_GPS", "ATTITUDE",
                                  "GLOBAL_POSITION_SENSOR", "GLOBAL_POSITION_INT", "GPS_RAW_INT"})


def _text_key(chunks: list[dict]) -> tuple:
    """What de-duplication compares: the STATUSTEXT as sent (the whole text, every chunk's,
    and the severity)."""
    return "".join(c["text"] for c in chunks), chunks[0]["severity"]


class _Schedule:
    """Evenly spaced due times on the caller's clock (re-anchored when far behind)."""

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
        self.rate_hz = rate_hz
        self.period_ns = max(1, round(NS_PER_S / rate_hz))
        self.next_due_ns: int | None = None

    def due(self, t_mono_ns: int) -> bool:
        if self.next_due_ns is None or self.next_due_ns - t_mono_ns > 2 * self.period_ns:
            self.next_due_ns = t_mono_ns  # first call, or the clock jumped back
        if t_mono_ns < self.next_due_ns:
            return False
        self.next_due_ns += self.period_ns
        if self.next_due_ns <= t_mono_ns:  # more than a period behind: re-anchor
            self.next_due_ns = t_mono_ns + self.period_ns
        return True


class _MonotonicGpsTime:
    """Refuses a GPS time that would go back relative to the last one sent.

    An estimate whose time is below the last sent one is skipped (counted); equal times
    pass. With ``resync_s`` set, a time that stays behind for that long (a receiver that
    corrected its date) is accepted once as the new reference (counted as a resync).
    """

    def __init__(self, resync_s: float | None) -> None:
        self.last = None
        self.skipped = 0
        self.resyncs = 0
        self._resync_ns = None if resync_s is None else int(resync_s * NS_PER_S)
        self._behind_since: int | None = None

    def accept(self, value, t_mono_ns: int) -> bool:
        if self.last is None or value >= self.last:
            self.last = value
            self._behind_since = None
            return True
        if self._behind_since is None:
            self._behind_since = t_mono_ns
        if self._resync_ns is not None and t_mono_ns - self._behind_since >= self._resync_ns:
            self.resyncs += 1
            self.last = value
            self._behind_since = None
            return True
        self.skipped += 1
        return False


@dataclass
class SigningConfig:
    """MAVLink 2 signing for every endpoint of a bridge (see ``mavlink_bridge.signing``)."""

    key: bytes
    require_signed: bool = False
    state_path: str | os.PathLike | None = None
    unix_time_s: Callable[[], float] = time.time


@dataclass
class IncomingMessage:
    """A message from another system/component, for the daemon to log."""

    name: str
    src_system: int
    src_component: int
    fields: dict
    t_mono_ns: int
    endpoint: str


@dataclass
class _Text:
    chunks: list[dict]  # one STATUSTEXT, or a long text's chunks
    key: tuple


class MavlinkBridge:
    """Sends each profile's messages at fixed rates to every endpoint; reads what comes in.

    Profiles: ``"ardupilot"`` (HEARTBEAT 1 Hz, GPS_INPUT, ATTITUDE; the default, as before),
    ``"px4"`` (HEARTBEAT, HIL_GPS, GLOBAL_POSITION_SENSOR with ``aux_global_position_id``
    (default 1; 0: not sent); ATTITUDE opt-in with ``rates``), ``"standalone"`` (the unit
    is the vehicle: HEARTBEAT from component 1 with ``vehicle_type`` and
    MAV_AUTOPILOT_GENERIC, GLOBAL_POSITION_INT, GPS_RAW_INT, ATTITUDE, SYS_STATUS). ``rates`` overrides bridge-wide rates (Hz, 0 disables); an endpoint's own
    ``rates``/``messages`` override again for that endpoint.

    ``system_id``: ``None`` keeps each endpoint's source_system; an int sets it on all;
    ``"auto"`` adopts the system id of the first autopilot heartbeat heard (autopilot !=
    MAV_AUTOPILOT_INVALID) on every endpoint (PX4 takes HIL_GPS only from its own sysid).
    """

    def __init__(
        self,
        endpoints: list[MavlinkEndpoint],
        gps_id: int = 0,
        attitude_rate_hz: float = 10.0,
        gps_input_rate_hz: float = 5.0,
        heartbeat_rate_hz: float = 1.0,
        *,
        profile: str = "ardupilot",
        system_id: int | str | None = None,
        vehicle_type: int = MAV_TYPE_GROUND_ROVER,
        rates: dict[str, float] | None = None,
        signing: SigningConfig | None = None,
        sensors_present: int = SENSORS_GPS_INS,
        aux_global_position_id: int = AUX_GLOBAL_POSITION_ID,
        statustext_dedup_s: float = STATUSTEXT_DEDUP_S,
        statustext_min_interval_s: float = STATUSTEXT_MIN_INTERVAL_S,
        gps_time_resync_s: float | None = GPS_TIME_RESYNC_S,
        incoming_types: Iterable[str] = INCOMING_TYPES,
        param_provider: ParamProvider | None = None,
        params_mode: str = "read-write",
        reboot_handler: Callable[[Command, "MavlinkBridge"], tuple[int, str | None]] | None = None,
        software_version: str = "",
        check_autopilot: bool = True,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
        if not (system_id is None or system_id == "auto"
                or (isinstance(system_id, int) and 1 <= system_id <= 255)):
            raise ValueError(f"system_id must be 1..255, 'auto' or None, got {system_id!r}")
        self.endpoints = list(endpoints)
        self.profile = profile
        self.gps_id = int(gps_id)
        if not 0 <= int(aux_global_position_id) <= 255:
            raise ValueError(f"aux_global_position_id must be 0..255, got {aux_global_position_id}")
        self.aux_global_position_id = int(aux_global_position_id)
        # HEARTBEAT.system_status and SYS_STATUS health: the caller's (the daemon sets both
        # from its health monitor, ``companion.health``); None health: from the estimate.
        self.system_status: int = MavState.ACTIVE
        self.sensors_health: int | None = None
        self.vehicle_type = int(vehicle_type)
        self.sensors_present = int(sensors_present)
        self.load_permille = 0  # SYS_STATUS.load; the daemon may set it
        self.system_id_mode = system_id
        by_arg = {"heartbeat": heartbeat_rate_hz, "gps": gps_input_rate_hz,
                  "attitude": attitude_rate_hz,
                  "aux": gps_input_rate_hz if self.aux_global_position_id >= 1 else 0.0}
        self.rates: dict[str, float] = {}
        for name, arg, default in _PROFILE_MESSAGES[profile]:
            self.rates[name] = float(by_arg[arg]) if arg is not None else default
        for name, hz in (rates or {}).items():
            self.rates[name.upper()] = float(hz)
        self._rate_args = {name: arg for name, arg, _ in _PROFILE_MESSAGES[profile]}
        self.message_order = [n for n, _, _ in _PROFILE_MESSAGES[profile]]
        self.message_order += [n for n in self.rates if n not in self.message_order]
        # per endpoint (same order as self.endpoints): its (name, schedule), in message_order
        self._schedules: list[list[tuple[str, _Schedule]]] = [[] for _ in self.endpoints]
        for i in range(len(self.endpoints)):
            self._reschedule(i)
        # ardupilot: ArduPilot does not use ATTITUDE from a companion, and forwards it to its
        # other links, where a ground station would get a second attitude for the vehicle;
        # so it goes only where no autopilot is heard, or where it is asked for (issue 18)
        self._not_to_autopilot = frozenset({"ATTITUDE"} if profile == "ardupilot" else ())
        self.withheld: Counter[str] = Counter()  # messages not sent to an autopilot's link

        if profile == "standalone":
            for ep in self.endpoints:
                ep.set_source(component=MAV_COMP_ID_AUTOPILOT1)
        if isinstance(system_id, int):
            for ep in self.endpoints:
                ep.set_source(system=system_id)

        self.counts: Counter[str] = Counter()  # messages sent to >= 1 endpoint, by name
        self.build_errors: Counter[str] = Counter()  # estimates dropped (NaN/Inf), by name
        self.last_build_error: str | None = None
        self.last_endpoint_counts: dict[str, int] = {}  # endpoints reached, last tick
        self.received: list = []  # every message polled in the last tick
        self.incoming: list[IncomingMessage] = []  # the last tick's messages of interest

        # the parameter and command microservices of our component
        if params_mode not in PARAM_MODES:
            raise ValueError(f"params_mode must be one of {PARAM_MODES}, got {params_mode!r}")
        self.params_mode = params_mode
        self.params: ParamServer | None = None if param_provider is None else ParamServer(param_provider)
        self.commands = CommandServer()
        self.service_errors = 0  # parameter/command messages that raised (logged, not fatal)
        self.reboot_handler = reboot_handler
        self.restart_requested: Command | None = None  # a restart command accepted
        self.software_version = software_version
        # the autopilot's parameters that decide whether it uses what we send, read once
        # it is heard, a likely mismatch announced (mavlink_bridge.autopilot_check)
        self.autopilot_check = AutopilotCheck(profile, aux_global_position_id=self.aux_global_position_id) \
            if check_autopilot else None
        self._commands: list[tuple[int, Command]] = []  # (endpoint index, command) this tick
        self._replies: list[tuple[int, str, dict]] = []  # (endpoint index, name, fields)
        self.incoming_types = frozenset(incoming_types)
        self.home_alt_msl_m: float | None = None  # first 3D fix (GLOBAL_POSITION_INT)
        self._time_guards = {n: _MonotonicGpsTime(gps_time_resync_s)
                             for n in ("GPS_INPUT", "HIL_GPS")}
        self._last_tick_ns: int | None = None

        # autopilot learned from its heartbeat; its clock from SYSTEM_TIME
        self.autopilot_component_id: int | None = None
        self._autopilot_system_id: int | None = None
        self.autopilot_time_offset_ns: int | None = None  # autopilot unix ns - our mono ns
        self.autopilot_boot_offset_ns: int | None = None  # autopilot boot ns - our mono ns
        self.system_time_received = 0

        # STATUSTEXT queue
        self._texts: deque[_Text] = deque()
        self._text_seen: dict[tuple, int] = {}
        self._text_dedup_ns = int(statustext_dedup_s * NS_PER_S)
        self._text_interval_ns = int(statustext_min_interval_s * NS_PER_S)
        self._text_next_ns: int | None = None
        self._text_id = 0  # the last long text's STATUSTEXT.id (1..65535, cycling)
        self.statustext_stats: Counter[str] = Counter()  # queued, sent, deduplicated, dropped

        # signing
        self.signing = signing
        self._signing_store: SigningTimestampStore | None = None
        self._signing_base_ts = 0
        self._signing_t0_ns: int | None = None
        self._signing_next_persist_ns: int | None = None
        if signing is not None:
            self._signing_store = SigningTimestampStore(signing.state_path)
            self._signing_base_ts = self._signing_store.initial_timestamp(signing.unix_time_s)
            for ep in self.endpoints:
                ep.setup_signing(signing.key, require_signed=signing.require_signed,
                                 initial_timestamp=self._signing_base_ts)
            self._signing_store.save(self._signing_base_ts + int(PERSIST_LEAD_S * TICKS_PER_S))

    # -- state -----------------------------------------------------------------------------
    @property
    def position_message(self) -> str:
        """The profile's position message (GPS_INPUT, HIL_GPS, GLOBAL_POSITION_INT)."""
        return POSITION_MESSAGES[self.profile]

    @property
    def stats(self) -> dict:
        return {
            "endpoints": {ep.name: ep.stats.as_dict() for ep in self.endpoints},
            "messages": dict(self.counts),
            "build_errors": dict(self.build_errors),
            "gps_time_skipped": {n: g.skipped for n, g in self._time_guards.items()},
            "gps_time_resyncs": {n: g.resyncs for n, g in self._time_guards.items()},
            "statustext": dict(self.statustext_stats),
            "withheld": dict(self.withheld),  # not sent to an autopilot's link (ATTITUDE)
            "params": dict(self.params.stats) if self.params is not None else {},
            "commands": dict(self.commands.stats),  # COMMAND_ACKs by result
            "service_errors": self.service_errors,
        }

    @property
    def endpoint_problems(self) -> dict[str, str]:
        """Endpoint name -> why it is down or failing, for the endpoints that are."""
        return {ep.name: ep.problem for ep in self.endpoints if ep.problem is not None}

    @property
    def gps_time_skipped(self) -> int:
        """Estimates not sent because their GPS time would have gone backwards."""
        return sum(g.skipped for g in self._time_guards.values())

    @property
    def autopilot_system_id(self) -> int | None:
        if self._autopilot_system_id is not None:
            return self._autopilot_system_id
        for ep in self.endpoints:
            if ep.autopilot_system_id is not None:
                return ep.autopilot_system_id
        return None

    @property
    def signing_timestamp(self) -> int:
        return max((ep.signing_timestamp for ep in self.endpoints), default=0)

    def autopilot_unix_time_ns(self, t_mono_ns: int) -> int | None:
        """The autopilot's Unix time at our monotonic ``t_mono_ns`` (from SYSTEM_TIME)."""
        if self.autopilot_time_offset_ns is None:
            return None
        return t_mono_ns + self.autopilot_time_offset_ns

    # -- STATUSTEXT --------------------------------------------------------------------------
    def statustext(self, text: str, severity: int = MavSeverity.WARNING,
                   t_mono_ns: int | None = None, *, repeat: bool = False) -> bool:
        """Queue a STATUSTEXT for the next tick; False if deduplicated.

        The same text and severity within ``statustext_dedup_s`` (of ``t_mono_ns``, default
        the last tick's time) is dropped, unless ``repeat`` (a deliberate re-announcement
        of a condition that lasts); the same text already queued is always dropped. The
        queue keeps the newest 16.
        """
        chunks = self._statustext_chunks(text, severity)
        key = _text_key(chunks)
        now = t_mono_ns if t_mono_ns is not None else self._last_tick_ns
        last = self._text_seen.get(key)
        if any(t.key == key for t in self._texts) or (
            not repeat and last is not None and now is not None
            and now - last < self._text_dedup_ns
        ):
            self.statustext_stats["deduplicated"] += 1
            return False
        if now is not None:
            self._text_seen[key] = now
        if len(self._texts) >= STATUSTEXT_QUEUE_MAX:
            self._texts.popleft()
            self.statustext_stats["dropped"] += 1
        if len(chunks) > 1:  # a new id for each long text (common.xml: "unique (opaque)")
            self._text_id = self._text_id % 65535 + 1
            for c in chunks:
                c["id"] = self._text_id
        self._texts.append(_Text(chunks, key))
        self.statustext_stats["queued"] += 1
        return True

    def _profile_text(self, text: str) -> str:
        """The text as this profile sends it: in the px4 profile it goes out with the
        autopilot's system id (HIL_GPS needs it), so a ground station shows it as the
        autopilot's words unless it says whose it is (``PX4_TEXT_PREFIX``)."""
        return PX4_TEXT_PREFIX + text if self.profile == "px4" else text

    def _statustext_chunks(self, text: str, severity: int) -> list[dict]:
        """All STATUSTEXT of ``text`` as this profile sends it: chunks when it is longer
        than one (``messages.statustext_chunks``; their id is set when queued)."""
        return statustext_chunks(self._profile_text(text), severity, 1)

    def health_event(self, event: str, t_mono_ns: int | None = None, *,
                     repeat: bool = False) -> bool:
        """Queue the STATUSTEXT of a health event (a key of ``HEALTH_TEXTS``). An event
        re-arms its opposite (``gps_regained`` -> ``gps_lost``...): lost, regained, lost
        again within the de-duplication window are three real events, all sent.
        ``repeat``: the periodic re-announcement of a condition that lasts
        (``companion.health.REANNOUNCE_S``), never de-duplicated away."""
        text, severity = HEALTH_TEXTS[event]
        queued = self.statustext(text, severity, t_mono_ns, repeat=repeat)
        other = _OPPOSITE_EVENTS.get(event)
        if queued and other is not None:
            self._text_seen.pop(_text_key(self._statustext_chunks(*HEALTH_TEXTS[other])), None)
        return queued

    def _due_statustext(self, t_mono_ns: int) -> list[dict] | None:
        if not self._texts:
            return None
        if self._text_next_ns is not None and t_mono_ns < self._text_next_ns:
            return None
        self._text_next_ns = t_mono_ns + self._text_interval_ns
        text = self._texts.popleft()
        self._text_seen[text.key] = t_mono_ns
        return text.chunks

    # -- I/O -----------------------------------------------------------------------------------
    def send_now(self, name: str, fields: dict) -> int:
        """Send one message to every endpoint that allows it; returns endpoints reached."""
        n = sum(1 for ep in self.endpoints if ep.allows(name) and ep.send(name, fields))
        if n:
            self.counts[name] += 1
        return n

    def tick(
        self,
        t_mono_ns: int,
        est: NavEstimate | None | Callable[[], NavEstimate | None],
        time_boot_ms: int,
        hold_estimate: bool = False,
    ) -> list[tuple[str, dict]]:
        """Send what is due at ``t_mono_ns``; returns the (name, fields) sent to >= 1 endpoint.

        ``est`` may be a zero-argument callable: it is then called at most once, and only
        when a message that carries the estimate is due, so the caller's navigator computes
        an output only at the rate something is sent. ``hold_estimate``: the caller expects
        a fresher estimate within moments (an IMU read is due); messages carrying the
        estimate stay due until a tick without it, so what goes out is never older than
        needed (latency), and nothing else waits."""
        self._last_tick_ns = t_mono_ns
        self.received = []
        self.incoming = []
        for i, ep in enumerate(self.endpoints):
            msgs = ep.poll()
            self.received.extend(msgs)
            for m in msgs:
                self._handle_incoming(ep, m, t_mono_ns, i)
        self._adopt_system_id()
        self._signing_tick(t_mono_ns)
        due_by_ep = [{n for n, sched in scheds  # a held message is not asked (stays due)
                      if (not hold_estimate or n in _MESSAGES_WITHOUT_ESTIMATE)
                      and sched.due(t_mono_ns)}
                     for scheds in self._schedules]
        wanted = set().union(*due_by_ep)
        if callable(est):
            est = est() if (wanted - _MESSAGES_WITHOUT_ESTIMATE or self._commands) else None
        if est is not None and self.home_alt_msl_m is None and est.fix_type >= GPS_FIX_TYPE_3D:
            self._set_home_alt(est)

        sent: list[tuple[str, dict]] = []
        self.last_endpoint_counts = {}
        for name in self.message_order:
            if name not in wanted:
                continue
            fields = self._build(name, est, t_mono_ns, time_boot_ms)  # once, for all endpoints
            if fields is None:
                continue
            n = 0
            for ep, due in zip(self.endpoints, due_by_ep):
                if name not in due:
                    continue
                if (name in self._not_to_autopilot and ep.autopilot_system_id is not None
                        and not ep.asked_for(name)):
                    self.withheld[name] += 1
                    continue
                n += ep.send(name, fields)
            self.last_endpoint_counts[name] = n
            if n:
                self.counts[name] += 1
                sent.append((name, fields))

        self._serve(est, t_mono_ns, time_boot_ms, sent)

        chunks = self._due_statustext(t_mono_ns)
        if chunks is not None:  # a long text's chunks back to back, for reassembly
            n = 0
            for fields in chunks:
                n = self.send_now("STATUSTEXT", fields)
                if n:
                    sent.append(("STATUSTEXT", fields))
            self.last_endpoint_counts["STATUSTEXT"] = n
            if n:
                self.statustext_stats["sent"] += 1
        return sent

    def _set_home_alt(self, est: NavEstimate) -> None:
        """The first finite 3D-fix altitude is home (GLOBAL_POSITION_INT.relative_alt)."""
        try:
            alt = float(est.alt_msl_m)
        except (TypeError, ValueError):
            return
        if math.isfinite(alt):
            self.home_alt_msl_m = alt

    def _build(self, name: str, est: NavEstimate | None, t_mono_ns: int,
               time_boot_ms: int) -> dict | None:
        try:
            if name == "HEARTBEAT":
                if self.profile == "standalone":
                    return heartbeat_fields(self.system_status, mav_type=self.vehicle_type,
                                            autopilot=MAV_AUTOPILOT_GENERIC)
                return heartbeat_fields(self.system_status)
            if name == "SYS_STATUS":
                errors = sum(ep.stats.bad_frames for ep in self.endpoints)
                return sys_status_fields(est, sensors_present=self.sensors_present,
                                         load_permille=self.load_permille, errors_comm=errors,
                                         sensors_health=self.sensors_health)
            if est is None:
                return None
            if name == "GPS_INPUT":
                f = gps_input_fields(est, self.gps_id)
                if not self._time_guards[name].accept((f["time_week"], f["time_week_ms"]),
                                                      t_mono_ns):
                    return None
                return f
            if name == "HIL_GPS":
                f = hil_gps_fields(est, self.gps_id)
                if not self._time_guards[name].accept(f["time_usec"], t_mono_ns):
                    return None
                return f
            if name == "ATTITUDE":
                return attitude_fields(est, time_boot_ms) if est.attitude_valid else None
            if name == "GLOBAL_POSITION_SENSOR":
                age_us = max(0, (t_mono_ns - est.t_mono_ns) // 1000)
                return global_position_sensor_fields(est, self.aux_global_position_id, age_us)
            if name == "GLOBAL_POSITION_INT":
                return global_position_int_fields(est, time_boot_ms, self.home_alt_msl_m)
            if name == "GPS_RAW_INT":
                return gps_raw_int_fields(est)
        except ValueError as e:
            self.build_errors[name] += 1
            self.last_build_error = f"{name}: {e}"
            return None
        self.build_errors[name] += 1
        self.last_build_error = f"{name}: no builder for this message"
        return None

    def next_due_ns(self) -> int | None:
        """The earliest monotonic time at which a tick has something to do: a message's
        schedule, a queued text's turn, a reply or a parameter list to stream (now: 0), an
        autopilot parameter read, a link's reopen; None when nothing is scheduled. The
        daemon sleeps until then (or a sample), instead of ticking on a fixed period."""
        if self._replies or self._commands or (self.params is not None and self.params.streaming):
            return 0
        due: list[int] = []
        for scheds in self._schedules:
            for _, sched in scheds:
                if sched.next_due_ns is None:
                    return 0
                due.append(sched.next_due_ns)
        if self._texts:
            due.append(self._text_next_ns or 0)
        check = self.autopilot_check
        if check is not None and check.enabled:
            t = check.next_poll_ns()
            if t is not None:
                due.append(t)
        for ep in self.endpoints:
            t = ep.reopen_due_ns
            if t is not None:
                due.append(t)
        return min(due) if due else None

    # -- rates ----------------------------------------------------------------------------------
    def _reschedule(self, i: int) -> None:
        """Endpoint ``i``'s schedules from the rates now in force (its own, then the
        bridge's); a message whose rate did not change keeps its phase."""
        ep = self.endpoints[i]
        old = dict(self._schedules[i])
        scheds = []
        for name in self.message_order:
            hz = ep.rates.get(name, self.rates.get(name, 0.0))
            if hz > 0.0 and ep.allows(name):
                keep = old.get(name)
                scheds.append((name, keep if keep is not None and keep.rate_hz == hz
                               else _Schedule(hz)))
        self._schedules[i] = scheds

    def set_rate(self, arg: str, rate_hz: float) -> None:
        """Change a bridge-wide rate while running: ``arg`` is "attitude", "gps" or
        "heartbeat", as the constructor's ``*_rate_hz`` (endpoints' own rates still win)."""
        if arg not in ("attitude", "gps", "heartbeat"):
            raise ValueError(f"unknown rate {arg!r}")
        for name, a in self._rate_args.items():
            if a == arg or (arg == "gps" and a == "aux" and self.aux_global_position_id >= 1):
                self.rates[name] = float(rate_hz)
        for i in range(len(self.endpoints)):
            self._reschedule(i)

    # -- services: parameters and commands ---------------------------------------------------------
    def _serve(self, est, t_mono_ns: int, time_boot_ms: int, sent: list) -> None:
        """This tick's commands carried out and answered, parameter replies and the next
        part of any parameter list, each on the link it was asked on."""
        commands, self._commands = self._commands, []
        for i, cmd in commands:
            try:
                self._command(i, cmd, est, t_mono_ns, time_boot_ms)
            except Exception as e:  # noqa: BLE001 - a command must never stop the tick
                self.service_errors += 1
                log.warning("MAVLink command %d not carried out: %s: %s", cmd.command,
                            type(e).__name__, e)
        if self.params is not None:
            for i in range(len(self.endpoints)):
                for name, fields in self.params.pending(i):
                    self._replies.append((i, name, fields))
        check = self.autopilot_check
        if check is not None and check.enabled:
            for i in range(len(self.endpoints)):
                requests, texts = check.poll(i, t_mono_ns, self._gps_delay_ms(i))
                self._replies.extend((i, n, f) for n, f in requests)
                self._announce(texts, t_mono_ns)
        replies, self._replies = self._replies, []
        for i, name, fields in replies:
            if self.endpoints[i].send(name, fields):
                self.counts[name] += 1
                sent.append((name, fields))

    def _gps_delay_ms(self, i: int) -> int:
        ep = self.endpoints[i]
        return gps_delay_ms(ep.baud, signed=self.signing is not None)

    def _announce(self, texts: list[tuple[str, int]], t_mono_ns: int) -> None:
        """The autopilot check's findings: a STATUSTEXT each, and the daemon's log."""
        for text, severity in texts:
            log.warning("autopilot parameters: %s", text)
            self.statustext(text, severity, t_mono_ns)

    def _command(self, i: int, cmd: Command, est, t_mono_ns: int, time_boot_ms: int) -> None:
        message = None
        if cmd.action == "request_message":
            result, message = self._requested(cmd.message_id, est, t_mono_ns, time_boot_ms)
        elif cmd.action == "set_interval":
            result = self._set_interval(i, cmd.message_id, cmd.interval_us)
        elif cmd.action == "reboot":
            if self.restart_requested is not None:
                result, text = MAV_RESULT_ACCEPTED, None  # a retry: already under way
            elif self.reboot_handler is None:
                result, text = MAV_RESULT_UNSUPPORTED, None
            else:
                result, text = self.reboot_handler(cmd, self)
            if result == MAV_RESULT_ACCEPTED:
                self.restart_requested = cmd
            if text:
                self.statustext(text, MavSeverity.NOTICE if result == MAV_RESULT_ACCEPTED
                                else MavSeverity.WARNING, t_mono_ns)
        else:
            result = cmd.result
        if cmd.broadcast and result in (MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED):
            return  # not ours to answer: the addressed component does
        self.commands.count(result)
        self._replies.append((i, "COMMAND_ACK", ack_fields(cmd, result)))
        if message is not None:
            self._replies.append((i, *message))

    def _requested(self, message_id: int, est, t_mono_ns: int, time_boot_ms: int):
        """(result, (name, fields) or None) for MAV_CMD_REQUEST_MESSAGE."""
        entry = mavutil.mavlink.mavlink_map.get(int(message_id))
        name = getattr(entry, "msgname", None)
        if name == "AUTOPILOT_VERSION":
            return MAV_RESULT_ACCEPTED, (name, autopilot_version_fields(self.software_version))
        if name not in REQUESTABLE_MESSAGES:
            return MAV_RESULT_DENIED, None
        fields = self._build(name, est, t_mono_ns, time_boot_ms)
        if fields is None:  # no estimate yet, attitude not valid, GPS time going back
            return MAV_RESULT_TEMPORARILY_REJECTED, None
        return MAV_RESULT_ACCEPTED, (name, fields)

    def _set_interval(self, i: int, message_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for endpoint ``i``: the result."""
        entry = mavutil.mavlink.mavlink_map.get(int(message_id))
        name = getattr(entry, "msgname", None)
        ep = self.endpoints[i]
        if name not in REQUESTABLE_MESSAGES or not ep.allows(name):
            return MAV_RESULT_DENIED
        if interval_us == -1:
            ep.rates[name] = 0.0
        elif interval_us == 0:
            if name in ep.configured_rates:
                ep.rates[name] = ep.configured_rates[name]
            else:
                ep.rates.pop(name, None)
        elif interval_us > 0 and 1e6 / interval_us <= MAX_MESSAGE_RATE_HZ:
            ep.rates[name] = 1e6 / interval_us
        else:
            return MAV_RESULT_DENIED
        if name not in self.message_order:
            self.message_order.append(name)
        self._reschedule(i)
        return MAV_RESULT_ACCEPTED

    # -- incoming --------------------------------------------------------------------------------
    def _service(self, ep: MavlinkEndpoint, msg, name: str, t_mono_ns: int, i: int) -> None:
        """A parameter request or a command for the parameter and command services."""
        own = (ep.source_system, ep.source_component)
        if name in PARAM_MESSAGES:
            if self.params is not None:
                replies, texts = self.params.handle(i, msg, ep.params or self.params_mode, own)
                self._replies.extend((i, n, f) for n, f in replies)
                for text, severity in texts:
                    self.statustext(text, severity, t_mono_ns)
            return
        cmd = self.commands.handle(msg, own)
        if cmd is not None:
            self._commands.append((i, cmd))

    def _handle_incoming(self, ep: MavlinkEndpoint, msg, t_mono_ns: int, i: int = 0) -> None:
        name = msg.get_type()
        if ep.is_own(msg):
            return
        if name in PARAM_MESSAGES or name in COMMAND_MESSAGES:
            try:
                self._service(ep, msg, name, t_mono_ns, i)
            except Exception as e:  # noqa: BLE001 - a message must never stop the tick
                self.service_errors += 1
                log.warning("MAVLink %s from %d:%d not handled: %s: %s", name, msg.get_srcSystem(),
                            msg.get_srcComponent(), type(e).__name__, e)
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        check = self.autopilot_check
        if check is not None and check.enabled:
            if name == "HEARTBEAT" and ep.autopilot_system_id is not None and src == (
                    ep.autopilot_system_id, ep.autopilot_component_id):
                check.start(i, src, t_mono_ns)
            elif name == "PARAM_VALUE":
                self._announce(check.on_param_value(i, msg, self._gps_delay_ms(i)), t_mono_ns)
        if (name == "HEARTBEAT" and self._autopilot_system_id is None
                and getattr(msg, "autopilot", MAV_AUTOPILOT_INVALID) != MAV_AUTOPILOT_INVALID):
            self._autopilot_system_id, self.autopilot_component_id = src
        if name == "SYSTEM_TIME" and src == (self._autopilot_system_id,
                                             self.autopilot_component_id):
            self.system_time_received += 1
            if msg.time_unix_usec > 0:
                self.autopilot_time_offset_ns = msg.time_unix_usec * 1000 - t_mono_ns
            self.autopilot_boot_offset_ns = msg.time_boot_ms * 1_000_000 - t_mono_ns
        if name in self.incoming_types:
            fields = msg.to_dict()
            fields.pop("mavpackettype", None)
            self.incoming.append(IncomingMessage(name, src[0], src[1], fields, t_mono_ns,
                                                 ep.name))

    def _adopt_system_id(self) -> None:
        if self.system_id_mode != "auto" or self._autopilot_system_id is None:
            return
        for ep in self.endpoints:
            if ep.source_system != self._autopilot_system_id:
                ep.set_source(system=self._autopilot_system_id)

    # -- signing ---------------------------------------------------------------------------------
    def _signing_tick(self, t_mono_ns: int) -> None:
        if self._signing_store is None:
            return
        if self._signing_t0_ns is None:
            self._signing_t0_ns = t_mono_ns
            self._signing_next_persist_ns = t_mono_ns + int(PERSIST_INTERVAL_S * NS_PER_S)
        elapsed = max(0, t_mono_ns - self._signing_t0_ns)
        now_ts = self._signing_base_ts + elapsed * TICKS_PER_S // NS_PER_S
        for ep in self.endpoints:
            ep.advance_signing_timestamp(now_ts)
        if t_mono_ns >= self._signing_next_persist_ns:
            self._signing_next_persist_ns = t_mono_ns + int(PERSIST_INTERVAL_S * NS_PER_S)
            self._signing_store.save(self.signing_timestamp + int(PERSIST_LEAD_S * TICKS_PER_S))

    def close(self) -> None:
        if self._signing_store is not None:
            self._signing_store.save(self.signing_timestamp, allow_lower=True)
        for ep in self.endpoints:
            ep.close()
