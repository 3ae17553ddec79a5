"""`companion run --config` end to end on the simulated vehicle with a config that uses the
bridge's options: a mavlink-router-style endpoint table, the standalone profile and MAVLink 2
signing with a 0600 key file. An independent pymavlink peer holding the key checks it."""

import os
import signal
import subprocess
import time

from conftest import REPO, companion_cmd, free_udp_port

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

KEY = bytes(range(32))


def test_signed_standalone_vehicle_from_config(tmp_path):
    key = tmp_path / "signing.key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    port = free_udp_port()
    cfg = tmp_path / "config.toml"
    cfg.write_text(f"""
version = 1
[imu]
backend = "sim"
[gps]
backend = "sim"
[mavlink]
profile = "standalone"
system_id = 7
signing_key = "{key}"
signing_state = "{tmp_path / 'signing.json'}"
endpoints = [{{type = "udp", mode = "client", address = "127.0.0.1", port = {port}}}]
[log]
dir = "{tmp_path / 'logs'}"
""")
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    rx.setup_signing(KEY, sign_outgoing=False)
    proc = subprocess.Popen(companion_cmd("run", "--config", str(cfg)), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msgs = []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 14.0:
            m = rx.recv_match(blocking=True, timeout=0.5)
            if m is not None and m.get_type() != "BAD_DATA":
                msgs.append(m)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        rx.close()
    assert proc.returncode == 0, err
    types = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ATTITUDE", "SYS_STATUS"} <= types
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert all(m.get_srcSystem() == 7 and m.get_srcComponent() == 1 for m in hb)  # the vehicle itself
    assert rx.mav.signing.goodsig_count == len(msgs) > 50 and rx.mav.signing.badsig_count == 0
    assert (tmp_path / "signing.json").exists()  # the timestamp persisted for the next start


def test_group_readable_key_is_a_config_error(tmp_path):
    key = tmp_path / "signing.key"
    key.write_bytes(KEY)
    key.chmod(0o640)
    cfg = tmp_path / "config.toml"
    cfg.write_text(f'version = 1\n[imu]\nbackend = "sim"\n[gps]\nbackend = "sim"\n[fusion]\ncalibration_file = ""\n'
                   f'[mavlink]\nsigning_key = "{key}"\n[log]\ndir = "{tmp_path / "logs"}"\n')
    r = subprocess.run(companion_cmd("run", "--config", str(cfg), "--check"), cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "mavlink.signing_key" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
