"""MAVLink endpoints (pymavlink transports that never raise nor block) and the bridge.

``MavlinkEndpoint`` wraps ``pymavlink.mavutil`` connections. pymavlink's own transports
swallow send errors (so nothing could be counted), print to stdout, and its TCP client
connects with a blocking ``connect`` and ``time.sleep`` retries; so the endpoint uses
thin subclasses whose ``write`` raises ``OSError`` and whose TCP client adopts a socket
connected here without blocking. Parsing, encoding, sequence numbers and signing stay
pymavlink's.

``MavlinkBridge.tick`` is driven by the caller's monotonic time and reads no clock; the
endpoints read an injectable clock only for reopen backoff.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Callable

import mavlink_bridge  # noqa: F401  (sets MAVLINK20=1 before pymavlink is imported)
from fusion.estimate import NavEstimate
from mavlink_bridge.messages import (
    COMPANION_COMPONENT_ID,
    DEFAULT_SOURCE_SYSTEM_ID,
    MAV_AUTOPILOT_INVALID,
    MavState,
    attitude_fields,
    gps_input_fields,
    heartbeat_fields,
)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # pymavlink was imported before this package set MAVLINK20: reload as MAVLink 2.
    mavutil.set_dialect(mavutil.current_dialect)

NS_PER_S = 1_000_000_000
REOPEN_BACKOFF_MIN_S = 0.5
REOPEN_BACKOFF_MAX_S = 5.0
TCP_CONNECT_TIMEOUT_S = 3.0  # a pending non-blocking connect older than this is abandoned
TCP_TX_BUFFER_MAX_BYTES = 64 * 1024  # whole frames queued while the kernel buffer is full
SERIAL_WRITE_TIMEOUT_S = 0.02
POLL_MAX_MESSAGES = 256  # per poll() call, so a flood cannot stall the caller
DEFAULT_SERIAL_BAUD = 115_200

_WOULD_BLOCK = (errno.EAGAIN, errno.EWOULDBLOCK)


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
    """Whole-frame transmit queue for a non-blocking stream socket (no torn frames)."""

    def __init__(self) -> None:
        self.out = bytearray()

    def write(self, sock: socket.socket, buf: bytes) -> None:
        if len(self.out) + len(buf) > TCP_TX_BUFFER_MAX_BYTES:
            self.flush(sock)
            if len(self.out) + len(buf) > TCP_TX_BUFFER_MAX_BYTES:
                raise BlockingIOError(errno.ENOBUFS, "TCP transmit queue full")
        self.out += buf
        self.flush(sock)

    def flush(self, sock: socket.socket) -> None:
        while self.out:
            try:
                n = sock.send(self.out)
            except BlockingIOError:
                return
            if n <= 0:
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

    def handle_disconnect(self):
        self.peer_closed = True

    def handle_eof(self):
        self.peer_closed = True

    def reconnect(self):  # the endpoint reconnects, with backoff
        self.peer_closed = True

    def recv(self, n=None):
        if self.peer_closed:
            return b""
        return super().recv(n)

    def write(self, buf):
        if self.peer_closed:
            raise ConnectionResetError(errno.ECONNRESET, "TCP peer closed")
        try:
            self._tx.write(self.port, buf)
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
            self._tx.write(self.port, buf)
        except BlockingIOError:
            raise
        except OSError:
            self._drop_client()
            raise


class _Serial(mavutil.mavserial):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        try:
            self.port.write_timeout = SERIAL_WRITE_TIMEOUT_S
        except Exception:
            pass

    def write(self, buf):
        try:
            return self.port.write(bytes(buf))
        except OSError:
            raise
        except Exception as e:  # serial.SerialTimeoutException etc.
            raise OSError(errno.EIO, f"serial write failed: {e}") from e


@dataclass
class EndpointStats:
    """Counters of one endpoint (all monotonic, never reset)."""

    sent: int = 0  # messages handed to the transport
    send_errors: int = 0  # transport raised (socket/serial error, queue full)
    dropped_no_peer: int = 0  # not connected / no client to send to
    encode_errors: int = 0  # fields pymavlink could not pack (bug upstream)
    received: int = 0  # valid MAVLink messages parsed
    bad_frames: int = 0  # pymavlink BAD_DATA (garbage, bad CRC, bad length)
    recv_errors: int = 0
    opens: int = 0
    open_errors: int = 0
    disconnects: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


def _parse_url(url: str, baud: int | None) -> tuple[str, str, int | None]:
    """-> (kind, address, baud) with kind in udpout, udpin, tcp, tcpin, serial."""
    for prefix in ("udpout", "udpin", "tcpin", "tcp"):
        if url.startswith(prefix + ":"):
            address = url[len(prefix) + 1 :]
            host, sep, port = address.rpartition(":")
            if not sep or not host or not port.isdigit():
                raise ValueError(f"{prefix} URL must be {prefix}:HOST:PORT, got {url!r}")
            return prefix, address, None
    if url.startswith(("udp:", "udpbcast:", "mcast:", "ws:", "wss:", "uds:", "unix:")):
        raise ValueError(f"unsupported MAVLink URL scheme: {url!r}")
    device, sep, baud_text = url.partition(",")
    if sep:
        if not baud_text.isdigit():
            raise ValueError(f"serial URL must be DEVICE,BAUD, got {url!r}")
        return "serial", device, int(baud_text)
    if not device:
        raise ValueError("empty MAVLink URL")
    return "serial", device, baud if baud is not None else DEFAULT_SERIAL_BAUD


class MavlinkEndpoint:
    """One MAVLink link. ``send`` and ``poll`` never raise and never block for long.

    URL forms: ``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcp:HOST:PORT`` (client),
    ``tcpin:HOST:PORT`` (server, one client), serial ``/dev/ttyX,BAUD`` or ``/dev/ttyX``
    with ``baud``. A link that cannot be opened (or a TCP peer that went away) is
    reopened on later calls with backoff 0.5 s doubling to 5 s.
    """

    def __init__(
        self,
        url: str,
        source_system: int = DEFAULT_SOURCE_SYSTEM_ID,
        source_component: int = COMPANION_COMPONENT_ID,
        *,
        baud: int | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.url = url
        self.kind, self._address, self._baud = _parse_url(url, baud)
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self._clock_ns = clock_ns
        self.stats = EndpointStats()
        self.conn: mavutil.mavfile | None = None
        self.last_error: str | None = None
        self.autopilot_system_id: int | None = None
        self.autopilot_component_id: int | None = None
        self._backoff_s = REOPEN_BACKOFF_MIN_S
        self._next_open_ns = 0
        self._pending_sock: socket.socket | None = None
        self._pending_since_ns = 0
        self._closed = False
        self._try_open()

    # -- life cycle ----------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """Transport open (for tcpin/udpin: listening, maybe without a client)."""
        return self.conn is not None

    def _open_failed(self, exc: BaseException) -> None:
        self.stats.open_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self._schedule_reopen()

    def _schedule_reopen(self) -> None:
        self._next_open_ns = self._clock_ns() + int(self._backoff_s * NS_PER_S)
        self._backoff_s = min(self._backoff_s * 2.0, REOPEN_BACKOFF_MAX_S)

    def _opened(self, conn: mavutil.mavfile) -> None:
        self.conn = conn
        self.stats.opens += 1
        self._backoff_s = REOPEN_BACKOFF_MIN_S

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
        try:
            if self.kind == "udpout":
                self._opened(_UdpOut(self._address, input=False, **self._kwargs()))
            elif self.kind == "udpin":
                self._opened(_UdpIn(self._address, input=True, **self._kwargs()))
            elif self.kind == "tcpin":
                self._opened(_TcpServer(self._address, **self._kwargs()))
            elif self.kind == "serial":
                self._opened(_Serial(self._address, baud=self._baud, **self._kwargs()))
            else:
                self._start_tcp_connect()
        except Exception as e:  # noqa: BLE001 - any open failure means "retry later"
            self._open_failed(e)

    def _start_tcp_connect(self) -> None:
        host, _, port = self._address.rpartition(":")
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
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass
        self._schedule_reopen()

    def close(self) -> None:
        self._closed = True
        if self._pending_sock is not None:
            try:
                self._pending_sock.close()
            except OSError:
                pass
            self._pending_sock = None
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass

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
        except struct.error as e:  # a field out of its wire type's range: packing failed
            self.stats.encode_errors += 1
            self.last_error = f"pack {name}: {e}"
            return False
        except Exception as e:  # noqa: BLE001 - OSError, serial errors, anything
            self.stats.send_errors += 1
            self.last_error = f"send {name}: {type(e).__name__}: {e}"
            if getattr(conn, "peer_closed", False):
                self._drop_connection(self.last_error)
            return False
        self.stats.sent += 1
        return True

    def poll(self, max_messages: int = POLL_MAX_MESSAGES) -> list:
        """Read pending incoming messages without blocking; returns the valid ones."""
        self._try_open()
        conn = self.conn
        out = []
        if conn is None:
            return out
        for _ in range(max_messages):
            try:
                msg = conn.recv_match(blocking=False)
            except Exception as e:  # noqa: BLE001
                self.stats.recv_errors += 1
                self.last_error = f"recv: {type(e).__name__}: {e}"
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                self.stats.bad_frames += 1
                continue
            self.stats.received += 1
            self._learn(msg)
            out.append(msg)
        if getattr(conn, "peer_closed", False) and self.conn is conn:
            self._drop_connection("TCP peer closed")
        return out

    def _learn(self, msg) -> None:
        if msg.get_type() != "HEARTBEAT":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.source_system, self.source_component):
            return
        if getattr(msg, "autopilot", MAV_AUTOPILOT_INVALID) == MAV_AUTOPILOT_INVALID:
            return
        self.autopilot_system_id, self.autopilot_component_id = src

    def __repr__(self) -> str:
        return f"MavlinkEndpoint({self.url!r}, connected={self.connected})"


class _Schedule:
    """Evenly spaced due times on the caller's clock (re-anchored when far behind)."""

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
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


class MavlinkBridge:
    """Sends HEARTBEAT, GPS_INPUT and ATTITUDE at fixed rates to every endpoint."""

    def __init__(
        self,
        endpoints: list[MavlinkEndpoint],
        gps_id: int = 0,
        attitude_rate_hz: float = 10.0,
        gps_input_rate_hz: float = 5.0,
        heartbeat_rate_hz: float = 1.0,
    ) -> None:
        self.endpoints = list(endpoints)
        self.gps_id = int(gps_id)
        self.system_status: int = MavState.ACTIVE
        self._schedules = {
            "HEARTBEAT": _Schedule(heartbeat_rate_hz),
            "GPS_INPUT": _Schedule(gps_input_rate_hz),
            "ATTITUDE": _Schedule(attitude_rate_hz),
        }
        self.counts: Counter[str] = Counter()  # messages sent to >= 1 endpoint, by name
        self.build_errors: Counter[str] = Counter()  # estimates dropped (NaN/Inf), by name
        self.last_build_error: str | None = None
        self.last_endpoint_counts: dict[str, int] = {}  # endpoints reached, last tick
        self.received: list = []  # messages polled in the last tick

    @property
    def stats(self) -> dict:
        return {
            "endpoints": {ep.url: ep.stats.as_dict() for ep in self.endpoints},
            "messages": dict(self.counts),
            "build_errors": dict(self.build_errors),
        }

    @property
    def autopilot_system_id(self) -> int | None:
        for ep in self.endpoints:
            if ep.autopilot_system_id is not None:
                return ep.autopilot_system_id
        return None

    def send_now(self, name: str, fields: dict) -> int:
        """Send one message (e.g. STATUSTEXT) to every endpoint; returns endpoints reached."""
        n = sum(1 for ep in self.endpoints if ep.send(name, fields))
        if n:
            self.counts[name] += 1
        return n

    def tick(
        self, t_mono_ns: int, est: NavEstimate | None, time_boot_ms: int
    ) -> list[tuple[str, dict]]:
        """Send what is due at ``t_mono_ns``; returns the (name, fields) sent to >= 1 endpoint."""
        self.received = []
        for ep in self.endpoints:
            self.received.extend(ep.poll())

        due: list[tuple[str, dict]] = []
        if self._schedules["HEARTBEAT"].due(t_mono_ns):
            due.append(("HEARTBEAT", heartbeat_fields(self.system_status)))
        if self._schedules["GPS_INPUT"].due(t_mono_ns) and est is not None:
            self._build(due, "GPS_INPUT", gps_input_fields, est, self.gps_id)
        if self._schedules["ATTITUDE"].due(t_mono_ns) and est is not None and est.attitude_valid:
            self._build(due, "ATTITUDE", attitude_fields, est, time_boot_ms)

        sent: list[tuple[str, dict]] = []
        self.last_endpoint_counts = {}
        for name, fields in due:
            n = self.send_now(name, fields)
            self.last_endpoint_counts[name] = n
            if n:
                sent.append((name, fields))
        return sent

    def _build(self, due: list, name: str, builder, *args) -> None:
        try:
            due.append((name, builder(*args)))
        except ValueError as e:
            self.build_errors[name] += 1
            self.last_build_error = f"{name}: {e}"

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
