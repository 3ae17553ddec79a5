"""MAVLink 2 signing: key files, peers with right/wrong keys, require_signed, timestamps."""

import hashlib
import json
import os
import time
from datetime import datetime, timezone

import pytest

from conftest import drain, free_udp_port
from conftest import make_nav_estimate as make_est
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint, SigningConfig
from mavlink_bridge.signing import (
    SIGNING_EPOCH_UNIX_S,
    SigningKeyError,
    SigningTimestampStore,
    load_signing_key,
)
from pymavlink import mavutil

MS = 1_000_000
KEY = bytes(range(32))


def write_key(path, data: bytes, mode=0o600):
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


def test_key_file_formats(tmp_path):
    assert load_signing_key(write_key(tmp_path / "raw", KEY)) == KEY
    assert load_signing_key(write_key(tmp_path / "hex", KEY.hex().encode() + b"\n")) == KEY
    assert load_signing_key(write_key(tmp_path / "hexu", KEY.hex().upper().encode())) == KEY
    # a passphrase -> SHA-256, as MAVProxy's "signing setup PASSPHRASE"
    want = hashlib.sha256(b"correct horse battery").digest()
    assert load_signing_key(write_key(tmp_path / "pw", b"correct horse battery\n")) == want
    assert load_signing_key(write_key(tmp_path / "ro", KEY, 0o400)) == KEY
    for bad in (b"", b"\n\n", b"\xff\xfe" * 20):
        with pytest.raises(SigningKeyError):
            load_signing_key(write_key(tmp_path / "bad", bad))


def test_key_file_readable_by_others_refused(tmp_path):
    for mode in (0o644, 0o640, 0o604, 0o660):
        p = write_key(tmp_path / f"k{mode:o}", KEY, mode)
        with pytest.raises(PermissionError, match="chmod 600"):
            load_signing_key(p)
    with pytest.raises(FileNotFoundError):
        load_signing_key(tmp_path / "missing")


def test_key_from_systemd_credentials_directory(tmp_path, monkeypatch):
    write_key(tmp_path / "mavlink-signing", KEY.hex().encode(), 0o400)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    assert load_signing_key("credential:mavlink-signing") == KEY
    monkeypatch.delenv("CREDENTIALS_DIRECTORY")
    with pytest.raises(SigningKeyError, match="CREDENTIALS_DIRECTORY"):
        load_signing_key("credential:mavlink-signing")


def _signed_pair(peer_key, **signing_kw):
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    rx.setup_signing(peer_key, sign_outgoing=False)
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")],
                           signing=SigningConfig(KEY, **signing_kw))
    return rx, bridge


def test_peer_with_right_key_accepts(tmp_path):
    rx, bridge = _signed_pair(KEY, state_path=tmp_path / "sig.json")
    try:
        for i in range(20):
            bridge.tick(i * 100 * MS, make_est(), i * 100)
        msgs = drain(rx, timeout_s=0.3)
        assert {m.get_type() for m in msgs} == {"HEARTBEAT", "GPS_INPUT", "ATTITUDE"}
        assert rx.mav.signing.goodsig_count == len(msgs) >= 30
        assert rx.mav.signing.badsig_count == 0
        assert all(m.get_msgbuf()[2] & 0x01 for m in msgs)  # MAVLINK_IFLAG_SIGNED
    finally:
        bridge.close()
        rx.close()


def test_peer_with_wrong_key_rejects():
    rx, bridge = _signed_pair(b"\x55" * 32)
    try:
        for i in range(20):
            bridge.tick(i * 100 * MS, make_est(), i * 100)
        delivered = []
        bad = 0
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            m = rx.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            if m.get_type() == "BAD_DATA":
                bad += 1
            else:
                delivered.append(m)
        assert delivered == []
        assert rx.mav.signing.badsig_count >= 30 and bad >= 30
        assert rx.mav.signing.goodsig_count == 0
    finally:
        bridge.close()
        rx.close()


def test_require_signed_rejects_unsigned_incoming():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    bridge = MavlinkBridge([ep], signing=SigningConfig(KEY, require_signed=True))
    plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7,
                                       source_component=1)
    wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=8,
                                       source_component=1)
    wrong.setup_signing(b"\x11" * 32, sign_outgoing=True)
    good = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9,
                                      source_component=1)
    good.setup_signing(KEY, sign_outgoing=True)
    try:
        for _ in range(5):
            plain.mav.heartbeat_send(2, 3, 0, 0, 4)
            wrong.mav.heartbeat_send(2, 3, 0, 0, 4)
        time.sleep(0.05)
        bridge.tick(0, None, 0)
        assert bridge.received == [] and bridge.autopilot_system_id is None
        assert ep.stats.signature_rejected == 10
        good.mav.heartbeat_send(2, 3, 0, 0, 4)
        time.sleep(0.05)
        bridge.tick(10 * MS, None, 10)
        assert [m.get_srcSystem() for m in bridge.received] == [9]
        assert bridge.autopilot_system_id == 9
    finally:
        bridge.close()
        for c in (plain, wrong, good):
            c.close()


def test_without_require_signed_unsigned_incoming_accepted():
    port = free_udp_port()
    ep = MavlinkEndpoint(f"udpin:127.0.0.1:{port}")
    bridge = MavlinkBridge([ep], signing=SigningConfig(KEY, require_signed=False))
    plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7)
    try:
        plain.mav.heartbeat_send(2, 3, 0, 0, 4)
        time.sleep(0.05)
        bridge.tick(0, None, 0)
        assert len(bridge.received) == 1 and ep.stats.signature_rejected == 0
    finally:
        bridge.close()
        plain.close()


def _wire_timestamp(m) -> int:
    return int.from_bytes(bytes(m.get_msgbuf()[-12:-6]), "little")


def test_timestamp_persisted_and_monotonic_across_instances(tmp_path):
    state = tmp_path / "state" / "signing.json"
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    rx.setup_signing(KEY, sign_outgoing=False)
    future = datetime(2031, 1, 1, tzinfo=timezone.utc).timestamp()
    stamps = []
    for unix_now in (lambda: future, time.time, lambda: 0.0):  # wall clock jumps back twice
        bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")],
                               signing=SigningConfig(KEY, state_path=state,
                                                     unix_time_s=unix_now))
        t0 = 5_000 * MS
        for i in range(30):  # 3 s of bridge time: also a periodic persist would not cross
            bridge.tick(t0 + i * 100 * MS, make_est(), i * 100)
        bridge.close()
        msgs = drain(rx, timeout_s=0.3)
        assert msgs and rx.mav.signing.goodsig_count >= len(stamps) + len(msgs)
        stamps += [_wire_timestamp(m) for m in msgs]
        persisted = json.loads(state.read_text())["timestamp"]
        assert persisted > max(stamps)
        assert state.stat().st_mode & 0o777 == 0o600
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert stamps[0] >= (future - SIGNING_EPOCH_UNIX_S) * 100_000
    # timestamps advance with (bridge) time, not only by one per message
    assert stamps[-1] - stamps[0] > 3 * 2.9 * 100_000
    assert not list(state.parent.glob(".*.tmp"))
    rx.close()


def test_periodic_persist_keeps_a_lead_and_close_stores_exact(tmp_path):
    state = tmp_path / "s.json"
    store = SigningTimestampStore(state)
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{free_udp_port()}")],
                           signing=SigningConfig(KEY, state_path=state))
    for i in range(120):  # 12 s: one periodic write
        bridge.tick(i * 100 * MS, make_est(), i * 100)
    ahead = store.load()
    used = bridge.signing_timestamp
    assert ahead > used + 20 * 100_000  # a crash now cannot reuse timestamps
    bridge.close()
    assert used <= store.load() < ahead
    assert SigningTimestampStore(state).initial_timestamp(lambda: 0.0) == store.load() + 1
