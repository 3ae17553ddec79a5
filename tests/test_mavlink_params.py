"""The parameter microservice of component 191: the table over the configuration, the
overrides file, the protocol (list, read, set; count and index), read-only and off modes,
a pymavlink ground station's whole handshake through a lossy link, and signing."""

import dataclasses
import json
import random
import socket
import threading
import time

import pytest

from companion.config import Config
from companion.params import (
    BY_NAME,
    PARAMS,
    ParamTable,
    apply_overrides,
    config_value,
    load_overrides,
)
from conftest import free_udp_port
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint, SigningConfig
from mavlink_bridge.params import (
    LIST_PER_TICK,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_PARAM_TYPE_UINT8,
    PARAM_ID_MAX_CHARS,
    ParamServer,
)
from pymavlink import mavutil

MS = 1_000_000
KEY = bytes(range(32))
OWN = (1, 191)


def table(tmp_path, cfg=None, **kw) -> ParamTable:
    cfg = cfg or Config()
    return ParamTable(cfg, cfg, str(tmp_path / "state" / "param-overrides.json"), **kw)


# -- the table ------------------------------------------------------------------------------
def test_every_parameter_names_a_config_key_and_round_trips_its_default():
    cfg = Config()
    names = [p.name for p in PARAMS]
    assert len(set(names)) == len(names)
    for p in PARAMS:
        assert 0 < len(p.name) <= PARAM_ID_MAX_CHARS and p.name == p.name.upper()
        assert p.name.split("_")[0] in ("FUS", "GPS", "IMU", "MAV", "HLT", "LIVE", "LOG"), p.name
        value = config_value(cfg, p.key)
        assert p.to_config(p.to_wire(value), value) == value, p.name


def test_wire_units_and_types():
    lat = BY_NAME["GPS_LAT_MS"]  # milliseconds on the wire, seconds in the config
    assert (lat.mav_type, lat.to_wire(0.1), lat.to_config(250.0, 0.1)) == (MAV_PARAM_TYPE_REAL32, 100.0, 0.25)
    mb = BY_NAME["LOG_MAX_MB"]
    assert mb.mav_type == MAV_PARAM_TYPE_INT32 and mb.to_wire(256 * 2**20) == 256.0
    assert mb.to_config(64.0, 1) == 64 * 2**20
    sysid = BY_NAME["MAV_SYSID"]
    assert sysid.to_wire("auto") == 0.0 and sysid.to_config(0.0, 1) == "auto"
    assert sysid.to_config(42.0, "auto") == 42
    prof = BY_NAME["FUS_PROFILE"]
    assert prof.mav_type == MAV_PARAM_TYPE_UINT8 and prof.to_wire("robust") == 1.0
    assert prof.to_config(0.0, "robust") == "paper"
    with pytest.raises(ValueError, match="0 paper, 1 robust"):
        prof.to_config(2.0, "robust")
    with pytest.raises(ValueError, match="whole number"):
        BY_NAME["IMU_ACC_RNG"].to_config(2.5, 2)
    with pytest.raises(ValueError, match="0 or 1"):
        BY_NAME["LOG_ENABLE"].to_config(2.0, True)
    # a float32 carries ~7 digits: 8.3 sent as float32 is kept as 8.3, not 8.300000190734863
    import numpy as np

    assert BY_NAME["FUS_DECL_DEG"].to_config(float(np.float32(8.3)), 0.0) == 8.3


def test_set_live_parameter_is_applied_saved_and_echoed(tmp_path):
    applied = []
    t = table(tmp_path, live={"fusion.heading_max_std_deg": lambda v, cfg: applied.append(v)})
    out = t.set("FUS_HDG_MAX", 7.5, MAV_PARAM_TYPE_REAL32)
    assert out.accepted and out.value == 7.5 and applied == [7.5]
    assert "restart" not in out.text
    data = json.loads((tmp_path / "state" / "param-overrides.json").read_text())
    assert data["overrides"] == {"fusion.heading_max_std_deg": 7.5}
    assert data["parameters"] == {"FUS_HDG_MAX": "fusion.heading_max_std_deg"}
    assert t.value("FUS_HDG_MAX") == 7.5


def test_set_restart_parameter_is_saved_and_marked(tmp_path):
    t = table(tmp_path)
    out = t.set("FUS_UPD_HZ", 50.0, MAV_PARAM_TYPE_REAL32)
    assert out.accepted and out.value == 50.0 and "restart" in out.text
    assert t.restart_needed == {"fusion.update_rate_hz": 50.0}
    # set back to what this run has: nothing pending, and no override (the TOML's value)
    out = t.set("FUS_UPD_HZ", 100.0, MAV_PARAM_TYPE_REAL32)
    assert out.accepted and "restart" not in out.text and t.restart_needed == {}
    assert json.loads((tmp_path / "state" / "param-overrides.json").read_text())["overrides"] == {}


@pytest.mark.parametrize("name, value, reason", [
    ("IMU_ACC_RNG", 3.0, "is not one of 2, 4, 8, 16"),  # the config's choices
    ("FUS_HDG_MAX", 90.0, "outside [0.5, 45.0]"),  # the config's range
    ("IMU_RATE_HZ", 300.0, "nearest: 250 or 333.333 Hz"),  # the MPU-9150 divider rule
    ("MAV_GPS_ID", 1.5, "whole number"),
    ("LOG_ENABLE", 7.0, "0 or 1"),
])
def test_bad_value_refused_with_the_old_value_and_the_reason(tmp_path, name, value, reason):
    t = table(tmp_path)
    old = t.value(name)
    out = t.set(name, value, BY_NAME[name].mav_type)
    assert not out.accepted and out.value == old and reason in out.text
    assert not (tmp_path / "state" / "param-overrides.json").exists()
    assert t.value(name) == old


def test_a_value_that_cannot_be_saved_is_not_taken(tmp_path):
    (tmp_path / "state").write_text("a file where the state directory should be")
    applied = []
    t = table(tmp_path, live={"fusion.heading_max_std_deg": lambda v, cfg: applied.append(v)})
    out = t.set("FUS_HDG_MAX", 7.5, MAV_PARAM_TYPE_REAL32)
    assert not out.accepted and out.value == 5.0 and "cannot save" in out.text
    assert applied == [] and t.value("FUS_HDG_MAX") == 5.0


def test_overrides_applied_over_the_toml_and_bad_ones_skipped(tmp_path):
    path = tmp_path / "ov.json"
    path.write_text(json.dumps({"version": 1, "overrides": {
        "fusion.heading_max_std_deg": 8.0, "imu.accel_range_g": 3, "nope.key": 1,
        "fusion.update_rate_hz": 50.0}}))
    base = dataclasses.replace(Config(), mavlink=dataclasses.replace(Config().mavlink,
                                                                     params_file=str(path)))
    cfg, report = apply_overrides(base)
    assert cfg.fusion.heading_max_std_deg == 8.0 and cfg.fusion.update_rate_hz == 50.0
    assert cfg.imu.accel_range_g == 2  # skipped: not a valid range
    assert set(report.applied) == {"fusion.heading_max_std_deg", "fusion.update_rate_hz"}
    assert set(report.skipped) == {"imu.accel_range_g", "nope.key"}
    lines = "\n".join(report.lines())
    assert "FUS_HDG_MAX = 8 (fusion.heading_max_std_deg = 8.0; the config has 5.0)" in lines
    assert "imu.accel_range_g: override skipped" in lines


@pytest.mark.parametrize("content, problem", [
    ("{not json", "cannot be read"),
    (json.dumps({"version": 9, "overrides": {}}), "version 9"),
    (json.dumps([1, 2]), "expected"),
])
def test_corrupt_overrides_file_is_reported_and_ignored(tmp_path, content, problem):
    path = tmp_path / "ov.json"
    path.write_text(content)
    overrides, problems = load_overrides(path)
    assert overrides == {} and len(problems) == 1 and problem in problems[0]
    base = dataclasses.replace(Config(), mavlink=dataclasses.replace(Config().mavlink,
                                                                     params_file=str(path)))
    cfg, report = apply_overrides(base)
    assert cfg == base and report.problems == problems


# -- the protocol (real pymavlink frames, parsed) ------------------------------------------------
class Gcs:
    """Encodes requests as a ground station (255:190) would and parses them back."""

    def __init__(self):
        self.tx = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavutil.mavlink.MAVLink(None)

    def __getattr__(self, name):  # gcs.param_set(...) -> the parsed message
        encode = getattr(self.tx, name + "_encode")

        def make(*args):
            buf = encode(*args).pack(self.tx)
            return self.rx.parse_buffer(buf)[0]
        return make


def test_list_is_streamed_with_count_and_index(tmp_path):
    t = table(tmp_path)
    server = ParamServer(t)
    gcs = Gcs()
    replies, texts = server.handle("ep", gcs.param_request_list(1, 191), "read-write", OWN)
    assert len(replies) == LIST_PER_TICK and texts == []
    got = list(replies)
    while (more := server.pending("ep")):
        assert len(more) <= LIST_PER_TICK
        got += more
    assert server.pending("ep") == []
    assert [f["param_index"] for _, f in got] == list(range(len(PARAMS)))
    assert {f["param_count"] for _, f in got} == {len(PARAMS)}
    assert [f["param_id"] for _, f in got] == [p.name for p in PARAMS]
    assert all(f["param_value"] == t.value(f["param_id"]) for _, f in got)


def test_read_by_name_by_index_and_unknown(tmp_path):
    server = ParamServer(table(tmp_path))
    gcs = Gcs()
    (_, f), = server.handle("ep", gcs.param_request_read(1, 191, b"GPS_LAT_MS", -1), "read-write", OWN)[0]
    assert (f["param_id"], f["param_index"]) == ("GPS_LAT_MS", [p.name for p in PARAMS].index("GPS_LAT_MS"))
    (_, f), = server.handle("ep", gcs.param_request_read(1, 191, b"", 3), "read-write", OWN)[0]
    assert f["param_id"] == PARAMS[3].name
    assert server.handle("ep", gcs.param_request_read(1, 191, b"NO_SUCH", -1), "read-write", OWN) == ([], [])
    assert server.handle("ep", gcs.param_request_read(1, 191, b"", 999), "read-write", OWN) == ([], [])
    assert server.stats["unknown"] == 2


def test_targets(tmp_path):
    server = ParamServer(table(tmp_path))
    gcs = Gcs()
    # another component's, another system's: not ours
    assert server.handle("ep", gcs.param_request_list(1, 1), "read-write", OWN) == ([], [])
    assert server.handle("ep", gcs.param_request_list(2, 191), "read-write", OWN) == ([], [])
    assert server.handle("ep", gcs.param_set(1, 1, b"FUS_HDG_MAX", 7.0, 9), "read-write", OWN) == ([], [])
    # every component: a list and a read are answered, a set is not (it names one)
    assert server.handle("ep", gcs.param_request_list(1, 0), "read-write", OWN)[0]
    assert server.handle("ep", gcs.param_request_read(1, 0, b"FUS_HDG_MAX", -1), "read-write", OWN)[0]
    assert server.handle("ep", gcs.param_set(1, 0, b"FUS_HDG_MAX", 7.0, 9), "read-write", OWN) == ([], [])


def test_read_only_refuses_with_the_current_value_and_off_is_silent(tmp_path):
    t = table(tmp_path)
    server = ParamServer(t)
    gcs = Gcs()
    replies, texts = server.handle("ep", gcs.param_set(1, 191, b"FUS_HDG_MAX", 7.0, 9), "read-only", OWN)
    assert replies[0][1]["param_value"] == 5.0 and "read-only" in texts[0][0]
    assert t.value("FUS_HDG_MAX") == 5.0
    for msg in (gcs.param_request_list(1, 191), gcs.param_request_read(1, 191, b"FUS_HDG_MAX", -1),
                gcs.param_set(1, 191, b"FUS_HDG_MAX", 7.0, 9)):
        assert server.handle("ep", msg, "off", OWN) == ([], [])
    assert t.value("FUS_HDG_MAX") == 5.0


def test_nan_refused(tmp_path):
    server = ParamServer(table(tmp_path))
    replies, texts = server.handle("ep", Gcs().param_set(1, 191, b"FUS_HDG_MAX", float("nan"), 9),
                                   "read-write", OWN)
    assert replies[0][1]["param_value"] == 5.0 and "not a number" in texts[0][0]


# -- through real sockets: a ground station's handshake over a lossy link ----------------------------
class LossyRelay:
    """UDP between a ground station and the bridge dropping a seeded share of the
    datagrams each way (a radio link's losses)."""

    def __init__(self, bridge_port: int, loss: float, seed: int = 1):
        self.rng = random.Random(seed)
        self.loss = loss
        self.gcs_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs_side.bind(("127.0.0.1", 0))
        self.port = self.gcs_side.getsockname()[1]
        self.bridge_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.bridge_side.bind(("127.0.0.1", 0))
        self.bridge_addr = ("127.0.0.1", bridge_port)
        self.gcs_addr = None
        self.dropped = 0
        self.stop = threading.Event()
        for sock in (self.gcs_side, self.bridge_side):
            sock.settimeout(0.02)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _pass(self, data, sock, addr):
        if self.rng.random() < self.loss:
            self.dropped += 1
        elif addr is not None:
            sock.sendto(data, addr)

    def _run(self):
        while not self.stop.is_set():
            for src, dst in ((self.gcs_side, "bridge"), (self.bridge_side, "gcs")):
                try:
                    data, addr = src.recvfrom(65536)
                except (TimeoutError, BlockingIOError):
                    continue
                if dst == "bridge":
                    self.gcs_addr = addr
                    self._pass(data, self.bridge_side, self.bridge_addr)
                else:
                    self._pass(data, self.gcs_side, self.gcs_addr)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.gcs_side.close()
        self.bridge_side.close()


class Ticker:
    """The bridge ticked every 10 ms on its own thread, as the daemon's loop does."""

    def __init__(self, bridge):
        self.bridge = bridge
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0 = time.monotonic_ns()
        while not self.stop.is_set():
            now = time.monotonic_ns()
            self.bridge.tick(now, None, (now - t0) // MS)
            time.sleep(0.01)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)


def fetch_all(gcs, target=(1, 191), timeout_s=20.0):
    """The parameter protocol as a ground station runs it: PARAM_REQUEST_LIST, collect by
    index, then PARAM_REQUEST_READ each missing index (retried) until param_count are in."""
    values, count = {}, None
    deadline = time.monotonic() + timeout_s
    gcs.mav.param_request_list_send(*target)
    last_rx = time.monotonic()
    requests = 1
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
        if m is not None and (m.get_srcSystem(), m.get_srcComponent()) == target:
            count = m.param_count
            values[m.param_index] = (m.param_id, m.param_value, m.param_type)
            last_rx = time.monotonic()
        if count is not None and len(values) == count:
            return values, count, requests
        if time.monotonic() - last_rx > 0.3:  # quiet: ask again for what is missing
            last_rx = time.monotonic()
            if count is None:
                gcs.mav.param_request_list_send(*target)
            else:
                for i in [i for i in range(count) if i not in values][:10]:
                    gcs.mav.param_request_read_send(*target, b"", i)
            requests += 1
    raise AssertionError(f"only {len(values)} of {count} parameters after {timeout_s} s")


def set_with_retry(gcs, name: str, value: float, mav_type: int, target=(1, 191), tries=10):
    """PARAM_SET until its PARAM_VALUE echo comes back (a lost set or a lost echo)."""
    for _ in range(tries):
        gcs.mav.param_set_send(*target, name.encode(), value, mav_type)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
            if m is not None and m.param_id == name:
                return m
    raise AssertionError(f"no PARAM_VALUE for {name} after {tries} tries")


@pytest.fixture
def served(tmp_path):
    """(bridge port, table, bridge) with the bridge ticking on a thread."""
    made = []

    def make(**bridge_kw):
        port = free_udp_port()
        applied = {}
        t = table(tmp_path, live={"fusion.heading_max_std_deg":
                                  lambda v, cfg: applied.setdefault("hdg", v)})
        t.applied = applied
        bridge = MavlinkBridge([MavlinkEndpoint(f"udpin:127.0.0.1:{port}")], param_provider=t,
                               **bridge_kw)
        ticker = Ticker(bridge)
        made.append((ticker, bridge))
        return port, t, bridge

    yield make
    for ticker, bridge in made:
        ticker.close()
        bridge.close()


def test_ground_station_lists_and_sets_through_a_lossy_link(served):
    port, t, bridge = served()
    relay = LossyRelay(port, loss=0.3, seed=4)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{relay.port}", source_system=255,
                                     source_component=190)
    try:
        values, count, requests = fetch_all(gcs)
        assert count == len(PARAMS) and requests > 1 and relay.dropped > 0  # losses were retried
        assert [values[i][0] for i in range(count)] == [p.name for p in PARAMS]
        for i, p in enumerate(PARAMS):
            assert values[i][1] == pytest.approx(t.value(p.name), rel=1e-6)
            assert values[i][2] == p.mav_type
        echo = set_with_retry(gcs, "FUS_HDG_MAX", 9.0, MAV_PARAM_TYPE_REAL32)
        assert echo.param_value == 9.0 and echo.param_count == count
        assert echo.param_index == [p.name for p in PARAMS].index("FUS_HDG_MAX")
        assert t.applied == {"hdg": 9.0}  # live: applied at once
        assert json.loads(open(t.path).read())["overrides"] == {"fusion.heading_max_std_deg": 9.0}
        bad = set_with_retry(gcs, "FUS_HDG_MAX", 99.0, MAV_PARAM_TYPE_REAL32)
        assert bad.param_value == 9.0  # refused: the value in force echoed
    finally:
        gcs.close()
        relay.close()


def test_params_off_is_silent(served):
    port, t, bridge = served(params_mode="off")
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        gcs.mav.param_request_list_send(1, 191)
        gcs.mav.param_request_read_send(1, 191, b"FUS_HDG_MAX", -1)
        gcs.mav.param_set_send(1, 191, b"FUS_HDG_MAX", 9.0, MAV_PARAM_TYPE_REAL32)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            m = gcs.recv_match(blocking=True, timeout=0.05)
            assert m is None or m.get_type() not in ("PARAM_VALUE", "STATUSTEXT"), m
        assert t.value("FUS_HDG_MAX") == 5.0
    finally:
        gcs.close()


def test_endpoint_mode_overrides_the_bridge_mode(tmp_path):
    """A link configured ``params = "read-only"`` refuses a set though the bridge's mode is
    read-write; an unknown mode is a config error."""
    from mavlink_bridge.config import parse_endpoint_config

    with pytest.raises(ValueError, match="params must be one of"):
        parse_endpoint_config({"type": "udp", "mode": "server", "port": 14999, "params": "rw"})
    port = free_udp_port()
    t = table(tmp_path)
    ep = MavlinkEndpoint.from_config({"type": "udp", "mode": "server", "address": "127.0.0.1",
                                      "port": port, "params": "read-only"})
    bridge = MavlinkBridge([ep], param_provider=t, params_mode="read-write")
    ticker = Ticker(bridge)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        echo = set_with_retry(gcs, "FUS_HDG_MAX", 9.0, MAV_PARAM_TYPE_REAL32)
        assert echo.param_value == 5.0 and t.value("FUS_HDG_MAX") == 5.0
    finally:
        gcs.close()
        ticker.close()
        bridge.close()


def test_signing_refuses_an_unsigned_set_and_takes_a_signed_one(served):
    port, t, bridge = served(signing=SigningConfig(KEY, require_signed=False))
    plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254, source_component=190)
    signed.setup_signing(KEY, sign_outgoing=True)
    try:
        plain.mav.param_set_send(1, 191, b"FUS_HDG_MAX", 9.0, MAV_PARAM_TYPE_REAL32)
        plain.mav.command_long_send(1, 191, 246, 0, 0, 1, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        assert t.value("FUS_HDG_MAX") == 5.0 and bridge.restart_requested is None
        assert bridge.endpoints[0].stats.signature_rejected == 2
        # an unsigned read is still answered (it changes nothing)
        plain.mav.param_request_read_send(1, 191, b"FUS_HDG_MAX", -1)
        m = plain.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
        assert m is not None and m.param_value == 5.0
        echo = set_with_retry(signed, "FUS_HDG_MAX", 9.0, MAV_PARAM_TYPE_REAL32)
        assert echo.param_value == 9.0 and t.value("FUS_HDG_MAX") == 9.0
    finally:
        plain.close()
        signed.close()


def test_docs_table_matches_the_parameters():
    """docs/mavlink.md's table lists every parameter with its key, type and live/restart."""
    from conftest import REPO

    names = {1: "UINT8", 6: "INT32", 9: "REAL32"}
    rows = {}
    for line in (REPO / "docs" / "mavlink.md").read_text().splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0] in BY_NAME:
            rows[cells[0]] = cells[1:4]
    assert set(rows) == set(BY_NAME)
    for p in PARAMS:
        assert rows[p.name] == [p.key, names[p.mav_type], "live" if p.live else "restart"], p.name
    assert f"protocol: {len(PARAMS)} parameters" in (REPO / "README.md").read_text()


# -- bad input: whatever a link sends, the services answer or ignore, never raise ------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)
_NAMES = st.one_of(st.sampled_from([p.name for p in PARAMS]),
                   st.binary(min_size=0, max_size=16).map(lambda b: b.decode("latin-1")))
_REQUESTS = st.one_of(
    st.builds(lambda t, c: ("param_request_list", (t, c)), st.integers(0, 255), st.sampled_from([0, 1, 191, 255])),
    st.builds(lambda n, i: ("param_request_read", (1, 191, n.encode("latin-1")[:16], i)), _NAMES,
              st.integers(-32768, 32767)),
    st.builds(lambda n, v, ty: ("param_set", (1, 191, n.encode("latin-1")[:16], v, ty)), _NAMES, _FLOATS,
              st.integers(0, 255)),
    st.builds(lambda c, p: ("command_long", (1, 191, c, 0, *p)),
              st.one_of(st.sampled_from([246, 511, 512]), st.integers(0, 65535)),
              st.lists(_FLOATS, min_size=7, max_size=7)),
)


def test_fuzzed_parameter_and_command_messages_never_raise(tmp_path):
    import dataclasses as dc

    t = table(tmp_path)
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpin:127.0.0.1:{free_udp_port()}")], param_provider=t,
                           reboot_handler=lambda cmd, b: (1, "refused in the test"))
    gcs = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavutil.mavlink.MAVLink(None)
    now = [0]

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(_REQUESTS, min_size=1, max_size=6))
    def run(requests):
        ep = bridge.endpoints[0]
        for kind, args in requests:
            msg = rx.parse_buffer(getattr(gcs, kind + "_encode")(*args).pack(gcs))[0]
            bridge._handle_incoming(ep, msg, now[0], 0)  # noqa: SLF001 - as a poll would
        now[0] += 10 * MS
        sent = bridge.tick(now[0], None, now[0] // MS)
        for name, fields in sent:  # every reply encodes on the wire
            getattr(gcs, name.lower() + "_encode")(**{k: (v.encode() if isinstance(v, str) else v)
                                                    for k, v in fields.items()}).pack(gcs)
        # the configuration in force is still one the TOML rules accept
        from companion.config import config_from_dict
        config_from_dict(dc.asdict(t.cfg))
        assert bridge.restart_requested is None
        assert bridge.service_errors == 0  # nothing raised (a raise is caught and counted)

    try:
        run()
    finally:
        bridge.close()


def test_run_check_lists_overrides_and_warns_of_skipped_ones(tmp_path):
    from companion.preflight import OK, WARN, Preflight

    path = tmp_path / "state" / "ov.json"
    path.parent.mkdir()
    path.write_text(json.dumps({"version": 1, "overrides": {
        "fusion.heading_max_std_deg": 8.0, "imu.accel_range_g": 3}}))
    base = dataclasses.replace(Config(), mavlink=dataclasses.replace(Config().mavlink,
                                                                     params_file=str(path)))
    cfg, report = apply_overrides(base)
    pf = Preflight(cfg, "config.toml", overrides=report)
    pf.check_params()
    items = [(i.status, i.text) for i in pf.items if i.key == "mavlink.params_file"]
    assert (OK, "override FUS_HDG_MAX = 8 (fusion.heading_max_std_deg = 8.0; the config has 5.0)") in items
    assert any(st == WARN and "imu.accel_range_g: override skipped" in t for st, t in items)
    assert any(st == OK and "1 override in force" in t for st, t in items)
    # a state directory that cannot be written: sets would be refused, and it says so
    blocked = dataclasses.replace(cfg, mavlink=dataclasses.replace(
        cfg.mavlink, params_file=str(tmp_path / "a-file" / "ov.json")))
    (tmp_path / "a-file").write_text("")
    pf = Preflight(blocked, "config.toml", overrides=report)
    pf.check_params()
    assert any(i.status == WARN and "will be refused" in i.text for i in pf.items)
