"""Live view: a Foxglove WebSocket server in the daemon (``[live] port``, ``demo --live-port``).

Foxglove ("Open connection" -> Foxglove WebSocket, ``ws://HOST:PORT``) opens the running
vehicle as it opens a log: the same channels, the same JSON Schemas and the same JSON
payloads as the MCAP log (``companion.recorder.SCHEMAS``; :class:`LiveChannels` shares the
recorder's ``write_*`` code through ``ChannelEncoder``), with the same UTC log times. It is
served by the foxglove-sdk package (the optional extra ``live``: ``pip install
'gps-ins-companion[live]'``), which speaks the ``foxglove.sdk.v1`` WebSocket subprotocol.

The daemon feeds it from its own sink thread (``companion.sink.SinkThread``, bound
``LIVE_QUEUE_MAX_RECORDS``): the fusion loop only queues, so a dead or slow viewer never
slows navigation; records it cannot take are dropped (counted, not written anywhere). A
channel nobody subscribed to costs no encoding. Past the sink, the SDK keeps a backlog of
``LIVE_CLIENT_BACKLOG`` messages per client and drops the oldest for a slow one.

No authentication and no TLS: anyone who can reach ``host:port`` sees the vehicle's
position, attitude and everything in the log. It binds to 127.0.0.1 (this machine only)
unless ``[live] host`` says otherwise; ``0.0.0.0`` exposes it on every network the
companion is on (a telemetry radio's IP link, the field Wi-Fi). Prefer an SSH tunnel
(``ssh -L 8765:127.0.0.1:8765 companion``) to exposing it.

A missing package or a port in use is said once (stderr and ``/log``) and the daemon runs
without the live view: navigation never depends on it.
"""

from __future__ import annotations

import logging

from companion.recorder import SCHEMAS, ChannelEncoder, encode_json

log = logging.getLogger("companion.live")

LIVE_QUEUE_MAX_RECORDS = 2048  # records queued for the live view's thread at most
LIVE_CLIENT_BACKLOG = 1024  # messages the SDK buffers per client (oldest dropped beyond)
LIVE_SERVER_NAME = "gps-ins-companion"


class LiveUnavailable(Exception):
    """The live view cannot start (package missing, port in use): the reason."""


class LiveChannels(ChannelEncoder):
    """The recorder's channels on a foxglove-sdk ``Context`` served over WebSocket."""

    def __init__(self, server, context, channels: dict, clock_offset_ns: int = 0) -> None:
        self.server = server
        self.context = context
        self.channels = channels  # topic -> foxglove.Channel
        self.clock_offset_ns = int(clock_offset_ns)
        self.foxglove = True
        self.pose_origin = None
        self.sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    def _write(self, topic: str, payload, log_time_ns: int, publish_time_ns: int,
               encoder=None) -> bool:
        ch = self.channels.get(topic)
        if ch is None:
            return False
        if not ch.has_sinks():  # nobody subscribed: no encoding
            return True
        data = encode_json(payload) if encoder is None else encoder(payload)
        ch.log(data, log_time=int(log_time_ns) + self.clock_offset_ns)
        self.sent += 1
        return True

    def write_metadata(self, name: str, data: dict[str, str]) -> bool:
        return True  # not carried by the WebSocket protocol (the log has it)

    def close(self) -> dict:
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            log.exception("live view: stopping the server")
        return {}


def start_live(cfg, clock_anchor: tuple[int, int] = (0, 0)) -> LiveChannels:
    """The server on ``cfg.host:cfg.port`` (``companion.config.LiveConfig``) with every
    channel of the log advertised; ``LiveUnavailable`` when foxglove-sdk is missing or
    the port cannot be bound (the daemon says so and runs without it)."""
    try:
        import foxglove
    except ImportError:
        raise LiveUnavailable("the foxglove-sdk package is not installed "
                              "(pip install 'gps-ins-companion[live]')") from None
    ctx = foxglove.Context()
    schemas: dict[str, object] = {}
    channels = {}
    for topic, (name, schema) in SCHEMAS.items():
        sch = schemas.get(name)
        if sch is None:
            sch = schemas[name] = foxglove.Schema(name=name, encoding="jsonschema",
                                                  data=encode_json(schema))
        channels[topic] = foxglove.Channel(topic, schema=sch, message_encoding="json",
                                           context=ctx)
    try:
        server = foxglove.start_server(name=LIVE_SERVER_NAME, host=cfg.host, port=cfg.port,
                                       context=ctx, message_backlog_size=LIVE_CLIENT_BACKLOG)
    except Exception as exc:  # noqa: BLE001 - port in use, bad address: run without it
        raise LiveUnavailable(f"cannot serve on {cfg.host}:{cfg.port}: {exc}") from None
    wall_ns, mono_ns = clock_anchor
    log.info("live view: Foxglove WebSocket on ws://%s:%d (no authentication)", cfg.host,
             server.port)
    return LiveChannels(server, ctx, channels, wall_ns - mono_ns)
