"""Component 191's parameters and commands on the real daemon process (`companion run`
on the simulated vehicle): a ground station lists and sets, a restart-needed value takes
effect at the next start from the overrides file, `run --check` shows the overrides, the
restart command ends the run with the status systemd restarts and a complete log; and
MAVProxy's own param module fetches the whole set."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, companion_cmd, free_udp_port
from test_mavlink_params import Ticker, fetch_all, set_with_retry

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from companion.config import Config  # noqa: E402
from companion.params import PARAMS, ParamTable  # noqa: E402
from mavlink_bridge.link import MavlinkBridge, MavlinkEndpoint  # noqa: E402

EXIT_RESTART = 75
REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32


def write_config(tmp_path: Path, port: int) -> Path:
    cfg = tmp_path / "config.toml"
    cfg.write_text(f"""
version = 1
[imu]
backend = "sim"
[gps]
backend = "sim"
[fusion]
calibration_file = ""
[mavlink]
endpoints = ["udpout:127.0.0.1:{port}"]
params_file = "{tmp_path / 'state' / 'param-overrides.json'}"
[log]
dir = "{tmp_path / 'logs'}"
""")
    return cfg


def start(cfg: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(companion_cmd("run", "--config", str(cfg), *extra), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_heartbeat(gcs, proc, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 191:
            return m
        assert proc.poll() is None, proc.communicate()
    raise AssertionError("no heartbeat from component 191")


def read_param(gcs, name, tries=10):
    for _ in range(tries):
        gcs.mav.param_request_read_send(1, 191, name.encode(), -1)
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        while m is not None and m.param_id != name:
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None:
            return m
    raise AssertionError(f"no PARAM_VALUE for {name}")


def mcap_logs(d: Path):
    from mcap.reader import make_reader

    out = []
    for path in sorted(d.glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            texts = [json.loads(m.data)["text"] for _, _, m in reader.iter_messages(topics=["/log"])]
        out.append((path, meta, texts))
    return out


def test_set_persists_restart_command_and_next_start(tmp_path):
    port = free_udp_port()
    cfg = write_config(tmp_path, port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        proc = start(cfg)
        try:
            wait_for_heartbeat(gcs, proc)
            values, count, _ = fetch_all(gcs)
            assert count == len(PARAMS) and values[0][0] == PARAMS[0].name
            time.sleep(4.0)  # navigating: the live sets below change the estimates sent
            assert set_with_retry(gcs, "FUS_HDG_MAX", 7.5, REAL32).param_value == 7.5  # live
            assert set_with_retry(gcs, "FUS_DECL_DEG", 3.0, REAL32).param_value == 3.0  # live
            assert set_with_retry(gcs, "FUS_UPD_HZ", 50.0, REAL32).param_value == 50.0  # restart
            assert set_with_retry(gcs, "IMU_ACC_RNG", 3.0, 6).param_value == 2.0  # refused
            texts = []
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline and not any("restart to apply" in t for t in texts):
                m = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
                if m is not None:
                    texts.append(m.text)
            assert "FUS_UPD_HZ = 50 (restart to apply)" in texts, texts
            # the restart command: ACK, then the run ends with the status systemd restarts
            gcs.mav.command_long_send(1, 191, 246, 0, 0, 1, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and (ack.command, ack.result) == (246, 0)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == EXIT_RESTART, err
        assert "restart requested over MAVLink" in err
        data = json.loads((tmp_path / "state" / "param-overrides.json").read_text())
        assert data["overrides"] == {"fusion.heading_max_std_deg": 7.5, "fusion.update_rate_hz": 50.0,
                                     "fusion.declination_deg": 3.0}
        (path, meta, texts), = mcap_logs(tmp_path / "logs")  # closed whole (not .tmp)
        # the live sets are in the log where the navigator took them: a replay is identical
        from companion.replay import replay

        rep = replay(path, tmp_path / "replayed.mcap")
        assert rep.params_applied == 2 and rep.identical, rep.lines()
        import companion.replay as replay_module  # and the record is what makes it so:

        real = replay_module.apply_to_navigator
        replay_module.apply_to_navigator = lambda *a: None  # the sets ignored
        try:
            assert not replay(path, tmp_path / "ignored.mcap").identical
        finally:
            replay_module.apply_to_navigator = real
        assert "parameter FUS_HDG_MAX = 7.5" in texts
        assert any(t.startswith("parameter IMU_ACC_RNG not set") for t in texts)
        assert json.loads(meta["companion.config"]["config_json"])["fusion"]["update_rate_hz"] == 100.0

        # --check shows the overrides beside the TOML's values
        r = subprocess.run(companion_cmd("run", "--config", str(cfg), "--check"), cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        assert "FUS_UPD_HZ = 50 (fusion.update_rate_hz = 50.0; the config has 100.0)" in r.stdout, r.stdout
        assert "FUS_HDG_MAX = 7.5" in r.stdout and "3 overrides in force" in r.stdout

        # the next start runs with them, and says so
        proc = start(cfg, "--duration", "6")
        try:
            wait_for_heartbeat(gcs, proc)
            assert read_param(gcs, "FUS_UPD_HZ").param_value == 50.0
            assert read_param(gcs, "FUS_HDG_MAX").param_value == 7.5
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 0, err
        assert "parameter override: FUS_UPD_HZ = 50" in err
        second = [m for p, m, _ in mcap_logs(tmp_path / "logs")]
        assert any(json.loads(m["companion.config"]["config_json"])["fusion"]["update_rate_hz"] == 50.0
                   for m in second)
    finally:
        gcs.close()


MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


@pytest.mark.skipif(not MAVPROXY.exists(), reason=f"MAVProxy not installed in this venv ({MAVPROXY} missing)")
def test_mavproxy_param_module_fetches_and_sets_component_191(tmp_path):
    """MAVProxy's own param module (not our ground-station code): `param fetch` of
    1:191, with its own retries of missed indices, `param save` of all of them, then
    `param set` (its PARAM_SET, retried until the PARAM_VALUE echo matches)."""
    port = free_udp_port()
    cfg = Config()
    t = ParamTable(cfg, cfg, str(tmp_path / "ov.json"))
    bridge = MavlinkBridge([MavlinkEndpoint(f"udpout:127.0.0.1:{port}")], param_provider=t)
    ticker = Ticker(bridge)
    saved = tmp_path / "saved.parm"
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", "--target-system=1",
         "--target-component=191", "--daemon", "--non-interactive", "--nowait", "--no-state",
         "--default-modules=param,misc", "--cmd=set param_ftp false",
         f"--cmd=repeat add 2 param save {saved}", "--cmd=repeat add 3 param set FUS_HDG_MAX 7.5",
         "--cmd=repeat add 3 param set IMU_RATE_HZ 300"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 40
        names: set[str] = set()
        while time.monotonic() < deadline and len(names) < len(PARAMS):
            time.sleep(0.5)
            if saved.exists():
                names = {line.split()[0] for line in saved.read_text().splitlines() if line.strip()}
            assert proc.poll() is None, proc.stdout.read()
        assert names == {p.name for p in PARAMS}, names
        lines = dict(line.split()[:2] for line in saved.read_text().splitlines() if line.strip())
        assert float(lines["GPS_BAUD"]) == 9600.0
        # MAVProxy's `param set` (once it has the name from the fetch): taken and kept
        while time.monotonic() < deadline and t.value("FUS_HDG_MAX") != 7.5:
            time.sleep(0.2)
        assert t.value("FUS_HDG_MAX") == 7.5
        assert t.overrides == {"fusion.heading_max_std_deg": 7.5}
        assert t.value("IMU_RATE_HZ") == 100.0  # refused, and the reason, longer than one
        # STATUSTEXT, reassembled by MAVProxy from its chunks:
        time.sleep(1.0)
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        ticker.close()
        bridge.close()
    text = out.decode(errors="replace")
    assert ("IMU_RATE_HZ not set: 300.0 is not 1000 Hz / (1 + n), n in 0..255 (DLPF_CFG 3); "
            "nearest: 250 or 333.333 Hz") in text, text[-3000:]


def test_unit_restarts_the_restart_status():
    """The restart command's exit status is one systemd restarts with this unit: not a
    success (Restart=on-failure restarts any other), not RestartPreventExitStatus."""
    unit = (REPO / "systemd" / "gps-ins-companion.service").read_text()
    settings = {}
    for line in unit.splitlines():
        if "=" in line and not line.startswith("#"):
            k, _, v = line.partition("=")
            settings.setdefault(k.strip(), []).append(v.strip())
    assert settings["Restart"] == ["on-failure"]
    prevented = {int(x) for v in settings.get("RestartPreventExitStatus", []) for x in v.split()}
    assert EXIT_RESTART not in prevented and EXIT_RESTART != 0
    from companion import cli
    from mavlink_bridge import commands

    assert cli.EXIT_RESTART == commands.EXIT_RESTART == EXIT_RESTART
