"""The Foxglove WebSocket live view (companion.live) on the real daemon process.

A real WebSocket client (``websockets``, subprotocol ``foxglove.sdk.v1``) gets the
server's ``serverInfo`` and ``advertise``, subscribes, and decodes the binary message
frames (opcode 0x01, uint32 subscription id, uint64 log time ns, payload) while
``companion demo --live-port`` runs; a second viewer subscribes to every channel and never
reads a byte (a dead or slow viewer), while an independent pymavlink listener checks that
GPS_INPUT keeps its 10 Hz. Then the config: ``[live]`` validated, the example config has
every key of the dataclasses.
"""

import asyncio
import base64
import json
import os
import signal
import socket
import struct
import subprocess
import time
import tomllib

import numpy as np
import pytest

from conftest import REPO, assert_steady_cadence, companion_cmd, free_tcp_port, free_udp_port

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from pymavlink import mavutil  # noqa: E402

from companion.config import Config, ConfigError, config_from_dict  # noqa: E402
from companion.recorder import SCHEMAS  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


def _dead_viewer(port: int, channel_ids: list[int]) -> socket.socket:
    """A client that subscribes to every channel, then never reads (tiny receive buffer)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
    payload = json.dumps({"op": "subscribe", "subscriptions": [
        {"id": 100 + i, "channelId": c} for i, c in enumerate(channel_ids)]}).encode()
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
    s.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    return s


async def _viewer(port: int, seconds: float) -> dict:
    """Connect, subscribe to every channel, decode what arrives for ``seconds``."""
    out = {"server_info": None, "channels": {}, "messages": {}, "dead": None}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                  max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        t0 = time.monotonic()
        while len(out["channels"]) < len(SCHEMAS):
            assert time.monotonic() - t0 < 10, out["channels"].keys()
            frame = await asyncio.wait_for(ws.recv(), 10)
            assert isinstance(frame, str)
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                out["server_info"] = msg
            elif msg["op"] == "advertise":
                for ch in msg["channels"]:
                    out["channels"][ch["topic"]] = ch
        subs = {i + 1: ch["topic"] for i, ch in enumerate(out["channels"].values())}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": out["channels"][t]["id"]} for sid, t in subs.items()]}))
        out["dead"] = _dead_viewer(port, [ch["id"] for ch in out["channels"].values()])
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                frame = await asyncio.wait_for(ws.recv(), 1.0)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                out["messages"].setdefault(subs[sid], []).append(
                    (log_time, json.loads(frame[13:])))
    return out


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("live")
    port, mav_port = free_tcp_port(), free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mav_port}", source_system=250)
    proc = subprocess.Popen(
        companion_cmd("demo", "--duration", "600", "--live-port", str(port), "--endpoint",
                      f"udpout:127.0.0.1:{mav_port}", "--log-dir", str(logdir)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gps_input = []

    def listen():
        while proc.poll() is None:
            m = listener.recv_match(type="GPS_INPUT", blocking=True, timeout=0.5)
            if m is not None:
                gps_input.append(time.monotonic())

    import threading

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        while True:  # the server is up once it accepts
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert proc.poll() is None, proc.stderr.read()
                assert time.monotonic() - t0 < 20, "live view never listened"
                time.sleep(0.2)
        view = asyncio.run(_viewer(port, 8.0))
        time.sleep(4.0)  # the dead viewer is still connected, its buffers full
        assert proc.poll() is None, proc.stderr.read()
        t_stop = time.monotonic()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        t.join(timeout=2)
        listener.close()
    if view.get("dead") is not None:
        view["dead"].close()
    return {"view": view, "rc": proc.returncode, "err": err, "gps_input": gps_input,
            "t0": t0, "t_stop": t_stop,
            "log": sorted(logdir.glob("*.mcap"))}


def test_serves_the_logs_channels_and_schemas(live_run):
    view = live_run["view"]
    assert view["server_info"]["name"] == "gps-ins-companion"
    assert set(view["channels"]) == set(SCHEMAS)
    for topic, (name, schema) in SCHEMAS.items():
        ch = view["channels"][topic]
        assert ch["encoding"] == "json" and ch["schemaName"] == name
        assert ch["schemaEncoding"] == "jsonschema" and json.loads(ch["schema"]) == schema


def test_messages_decode_with_utc_log_time(live_run):
    msgs = live_run["view"]["messages"]
    for topic in ("/imu/raw", "/gps/fix", "/nav/state", "/nav/location", "/nav/pose",
                  "/mavlink/out", "/nav/health", "/sim/truth"):
        assert msgs.get(topic), topic
    assert len(msgs["/imu/raw"]) > 50 * 6  # 100 Hz for 8 s, some lost to start-up
    state = msgs["/nav/state"][-1][1]
    assert set(SCHEMAS["/nav/state"][1]["required"]) <= set(state)
    lt = [t for t, _ in msgs["/imu/raw"]]
    assert all(b >= a for a, b in zip(lt, lt[1:]))
    assert abs(lt[-1] / 1e9 - time.time()) < 600  # UTC ns, as in the log
    sources = msgs["/nav/health"][-1][1]["sources"]
    assert sources["log_dropped"] == 0 and isinstance(sources["live_dropped"], int)


def test_a_dead_viewer_never_slows_navigation(live_run):
    assert live_run["rc"] == 0, live_run["err"]
    assert "Traceback" not in live_run["err"]
    t = np.array(live_run["gps_input"])
    assert t[-1] > live_run["t_stop"] - 0.5, (t[-1] - live_run["t0"], live_run["t_stop"] - live_run["t0"])
    t = t[t > t[0] + 3.0]
    assert t[-1] - t[0] > 5.0
    assert_steady_cadence(t, 0.15)  # never stalled by the viewer; late gaps rare (CI's load)


def test_live_config_is_validated():
    assert Config().live.port == 0 and Config().live.host == "127.0.0.1"  # off, local only
    cfg = config_from_dict({"version": 1, "live": {"port": 8765}})
    assert cfg.live.port == 8765
    for bad, key in (({"port": 70000}, "live.port"), ({"port": "8765"}, "live.port"),
                     ({"port": 8765, "host": ""}, "live.host"), ({"bogus": 1}, "live.bogus")):
        with pytest.raises(ConfigError) as ei:
            config_from_dict({"version": 1, "live": bad})
        assert ei.value.key == key
    with pytest.raises(ConfigError) as ei:
        config_from_dict({"version": 1, "log": {"queue_max_records": 1}})
    assert ei.value.key == "log.queue_max_records"


def test_example_config_has_the_live_and_log_keys_of_the_dataclasses():
    import dataclasses

    from companion.config import LiveConfig, LogConfig

    with open(REPO / "systemd" / "config.example.toml", "rb") as f:
        example = tomllib.load(f)
    assert set(example["live"]) == {f.name for f in dataclasses.fields(LiveConfig)}
    assert set(example["log"]) == {f.name for f in dataclasses.fields(LogConfig)}
    cfg = config_from_dict(example)
    assert cfg.live == LiveConfig() and cfg.log.queue_max_records == LogConfig().queue_max_records


def test_demo_live_port_is_range_checked():
    r = subprocess.run(companion_cmd("demo", "--live-port", "99999"), cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--live-port" in r.stderr


def test_run_check_probes_the_live_port():
    import dataclasses

    from companion.config import LiveConfig
    from companion.preflight import FAIL, OK, SKIP, WARN, Preflight

    def check(live):
        pf = Preflight(dataclasses.replace(Config(), live=live), "cfg.toml")
        try:
            pf.check_live()
        except ConfigError as exc:
            return FAIL, exc.key, exc.reason
        (item,) = pf.items
        return item.status, item.key, item.text

    assert check(LiveConfig())[:2] == (SKIP, "live.port")
    port = free_tcp_port()
    assert check(LiveConfig(port=port))[:2] == (OK, "live.port")
    status, _, text = check(LiveConfig(port=port, host="0.0.0.0"))
    assert status == WARN and "no authentication" in text
    with socket.create_server(("127.0.0.1", 0)) as busy:
        status, key, reason = check(LiveConfig(port=busy.getsockname()[1]))
    assert (status, key) == (FAIL, "live.port") and "cannot listen" in reason


def test_a_port_in_use_is_said_and_the_daemon_runs_without_the_live_view(tmp_path):
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        r = subprocess.run(companion_cmd("demo", "--duration", "3", "--live-port", str(port),
                                         "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}",
                                         "--log-dir", str(tmp_path)),
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"live view off: cannot serve on 127.0.0.1:{port}" in r.stderr
    from companion.logtools import iter_messages_robust

    (path,) = tmp_path.glob("*.mcap")
    texts = [json.loads(m.data)["text"] for ch, m in iter_messages_robust(path) if ch.topic == "/log"]
    assert any(t.startswith("live view off: cannot serve") for t in texts), texts
