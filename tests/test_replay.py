"""companion replay: a recorded demo replays to the same /nav/state bytes, deterministically."""

import hashlib
import json
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from companion.logtools import iter_messages_robust
from companion.replay import ReplayError, main, replay
from conftest import REPO, companion_cmd, demo_cmd, free_udp_port

RUN_S = 12


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("demo")
    out = subprocess.run(demo_cmd(d, RUN_S) + ["--profile", "paper"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    (log,) = sorted(d.glob("*.mcap"))
    return log


def test_robust_log_replays_bit_identical_too(tmp_path):
    """The default profile: its estimate() also folds pending covariance, so replay must
    call it at exactly the recorded points (/nav/state and /nav/none)."""
    out = subprocess.run(demo_cmd(tmp_path, 10) + ["--profile", "robust"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    (log,) = sorted(tmp_path.glob("*.mcap"))
    rep = replay(log, tmp_path / "replayed.mcap")
    assert rep.profile == "robust" and rep.identical, rep.lines()
    live = [m.data for m in by_topic(log)["/nav/state"]]
    again = [m.data for m in by_topic(tmp_path / "replayed.mcap")["/nav/state"]]
    assert again == live and len(live) > 50


def test_1khz_log_replays_bit_identical_through_the_same_integration_groups(tmp_path):
    """At 1 kHz the daemon integrates groups of 10 samples (fusion.update_rate_hz 100,
    grouped by the driver's seq, not by how the FIFO reads fell): replaying the recorded
    samples makes the same navigator steps, so every state is the same bytes."""
    out = subprocess.run(demo_cmd(tmp_path, 8) + ["--profile", "robust", "--imu-rate", "1000"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    (log,) = sorted(tmp_path.glob("*.mcap"))
    rep = replay(log, tmp_path / "replayed.mcap")
    assert rep.identical, rep.lines()
    topics = by_topic(log)
    assert len(topics["/imu/raw"]) > 6000 and len(topics["/nav/state"]) > 30


def by_topic(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for ch, m in iter_messages_robust(path):
        out.setdefault(ch.topic, []).append(m)
    return out


def sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_replay_is_bit_identical(demo_log, tmp_path):
    out = tmp_path / "replayed.mcap"
    rep = replay(demo_log, out)
    live, again = by_topic(demo_log), by_topic(out)
    assert rep.config_source == "recorded" and rep.profile == "paper" and rep.comparable
    assert rep.fed == {t: len(live[t]) for t in ("/imu/raw", "/mag/raw", "/gps/fix")}
    assert rep.fed["/imu/raw"] > 90 * (RUN_S - 2)
    n = len(live["/nav/state"])
    assert n > 20 and rep.states_recorded == rep.states_written == rep.states_equal == n
    assert rep.identical and rep.raw_reencode_mismatches == 0 and rep.complete
    # every replayed state, byte for byte, at the same log time
    assert [(m.log_time, m.publish_time, m.data) for m in again["/nav/state"]] == \
           [(m.log_time, m.publish_time, m.data) for m in live["/nav/state"]]
    for topic in ("/imu/raw", "/mag/raw", "/gps/fix", "/sim/truth"):
        assert [(m.log_time, m.data) for m in again[topic]] == \
               [(m.log_time, m.data) for m in live[topic]], topic
    assert "/mavlink/out" not in again
    assert len(again["/nav/location"]) == len(again["/nav/pose"]) == n
    assert any("IDENTICAL" in line for line in rep.lines())


def test_replay_twice_gives_identical_files(demo_log, tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b" / "other-name.mcap"
    b.parent.mkdir()
    replay(demo_log, a)
    replay(demo_log, b)
    assert sha256(a) == sha256(b)
    with open(a, "rb") as f:
        r = make_reader(f)
        assert r.get_header().library == "gps-ins-companion"
        md = {m.name: m.metadata for m in r.iter_metadata()}
    assert md["companion.replay"]["source"] == demo_log.name
    assert json.loads(md["companion.config"]["config_json"])["fusion"]["profile"] == "paper"


def test_profile_robust_replays_different_states(demo_log, tmp_path):
    out = tmp_path / "robust.mcap"
    rep = replay(demo_log, out, profile="robust")
    assert rep.profile == "robust" and rep.recorded_profile == "paper" and not rep.comparable
    assert rep.states_written > 10 and rep.states_equal == 0
    states = [json.loads(m.data) for m in by_topic(out)["/nav/state"]]
    assert len(states) == rep.states_written
    assert {s["profile"] for s in states} == {"robust"}
    live = {m.log_time: m.data for m in by_topic(demo_log)["/nav/state"]}
    got = {m.log_time: m.data for m in by_topic(out)["/nav/state"]}
    assert set(got) <= set(live) and all(got[t] != live[t] for t in got)


def test_truncated_log_replays_what_it_has(demo_log, tmp_path):
    data = demo_log.read_bytes()
    cut = tmp_path / "cut.mcap.tmp"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    kept = by_topic(cut)
    assert 0 < len(kept["/imu/raw"]) < len(by_topic(demo_log)["/imu/raw"])
    rep = replay(cut, tmp_path / "cut-replayed.mcap")
    assert not rep.complete and rep.stop_reasons
    assert rep.config_source == "recorded"
    assert rep.fed["/imu/raw"] == len(kept["/imu/raw"])
    n = len(kept.get("/nav/state", []))
    assert rep.states_written == rep.states_equal == n and rep.identical
    again = by_topic(tmp_path / "cut-replayed.mcap")
    assert [m.data for m in again.get("/nav/state", [])] == [m.data for m in kept.get("/nav/state", [])]


def test_config_file_and_cli(demo_log, tmp_path, capsys):
    assert main([str(demo_log), "-o", str(tmp_path / "c.mcap"), "--check"]) == 0
    assert "IDENTICAL" in capsys.readouterr().out
    toml = tmp_path / "c.toml"
    toml.write_text('version = 1\n[fusion]\nprofile = "robust"\ncalibration_s = 2.0\n')
    assert main(["replay", str(demo_log), "--config", str(toml), "-o",
                 str(tmp_path / "d.mcap")]) == 0
    out = capsys.readouterr().out
    assert "profile robust" in out and "changed" in out
    assert main([str(demo_log), "--profile", "robust", "-o", str(tmp_path / "e.mcap"),
                 "--check"]) == 2
    assert main([str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "f.mcap")]) == 1
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(ReplayError):
        replay(demo_log, demo_log)


def test_segments_replay_as_one_run(demo_log, tmp_path):
    """The log re-recorded as rotated segments replays exactly like the single file."""
    from companion.recorder import RotatingRecorder
    from companion.replay import gps_from_json, imu_from_json, mag_from_json, parse_time_utc
    from fusion.estimate import NavEstimate

    with open(demo_log, "rb") as f:
        md = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    (tmp_path / "seg").mkdir()
    rot = RotatingRecorder(tmp_path / "seg", "run", max_duration_s=4.0)
    rot.write_metadata("companion.config", md["companion.config"])
    rebuild = {"/imu/raw": (imu_from_json, rot.write_imu),
               "/mag/raw": (mag_from_json, rot.write_mag),
               "/gps/fix": (gps_from_json, rot.write_gps)}
    for ch, m in iter_messages_robust(demo_log):
        d = json.loads(m.data)
        if ch.topic in rebuild:
            fn, write = rebuild[ch.topic]
            write(fn(d), m.log_time)
        elif ch.topic == "/nav/state":
            for k in ("h_acc_m", "v_acc_m", "s_acc_m_s"):
                d.pop(k)
            d["time_utc"] = parse_time_utc(d["time_utc"])
            d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
            rot.write_state(NavEstimate(**d), m.log_time)
    summary = rot.close()
    segs = [Path(p) for p in summary["paths"]]
    assert len(segs) >= 3 and summary["complete"]
    rep = replay(segs, tmp_path / "segs-replayed.mcap")
    assert rep.identical and rep.config_source == "recorded"
    single = replay(demo_log, tmp_path / "single.mcap")
    assert rep.states_written == single.states_written
    assert [m.data for m in by_topic(tmp_path / "segs-replayed.mcap")["/nav/state"]] == \
           [m.data for m in by_topic(demo_log)["/nav/state"]]


def test_recorded_none_estimates_are_called_again(tmp_path):
    """``/nav/none`` (estimate() computed live, None) makes the replay call estimate() too."""
    import dataclasses

    from companion.config import Config
    from companion.recorder import McapRecorder
    from drivers.samples import ImuSample

    log = tmp_path / "none.mcap"
    rec = McapRecorder(log)
    rec.write_metadata("companion.config",
                       {"config_json": json.dumps(dataclasses.asdict(Config()), sort_keys=True)})
    for i in range(50):
        t = 1_000_000_000 + i * 10_000_000
        rec.write_imu(ImuSample(t, (0.0, 0.0, -9.80665), (0.0, 0.0, 0.0), 30.0, seq=i), t)
        if i % 10 == 9:
            rec.write_no_state(t, "calibrating")
    rec.close()
    rep = replay(log, tmp_path / "none-replayed.mcap")
    assert rep.config_source == "recorded" and not rep.config_changed
    assert rep.nones_recorded == 5 and rep.nones_different == 0 and rep.identical
    assert [m.data for m in by_topic(tmp_path / "none-replayed.mcap")["/nav/none"]] == \
           [m.data for m in by_topic(log)["/nav/none"]]


def test_flagged_imu_samples_are_not_fed(tmp_path):
    from companion import daemon
    from companion.recorder import McapRecorder
    from drivers.samples import ImuFlags, ImuSample

    log = tmp_path / "flagged.mcap"
    rec = McapRecorder(log)
    rec.write_imu(ImuSample(1, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), 30.0,
                            flags=ImuFlags.GYRO_SATURATED), 1)
    rec.close()
    rep = replay(log, tmp_path / "flagged-replayed.mcap", config=daemon.Config())
    if getattr(daemon, "UNTRUSTED_IMU_FLAGS", 0) & ImuFlags.GYRO_SATURATED:
        assert rep.not_fused == 1 and rep.fed["/imu/raw"] == 0


def test_gps_only_states_of_an_imu_outage_replay_bit_for_bit(tmp_path, monkeypatch):
    """issue 12: the IMU-health decision (pass-through while the IMU is lost) is recorded
    with each state, and replay makes the same call from the recorded fixes: the gps-only
    states are reproduced, not copied."""
    logdir = tmp_path / "outage"
    r = subprocess.run(companion_cmd("demo", "--duration", "12", "--profile", "robust",
                                     "--fault", "imu_unresponsive@6+2",
                                     "--endpoint", f"udpout:127.0.0.1:{free_udp_port()}",
                                     "--log-dir", str(logdir)),
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    (log,) = logdir.glob("*.mcap")
    rep = replay(log, tmp_path / "outage-replayed.mcap")
    assert rep.states_passthrough >= 5, rep.lines()
    assert rep.identical and rep.states_different == 0, rep.lines()
    got = [m.data for m in by_topic(tmp_path / "outage-replayed.mcap")["/nav/state"]]
    assert got == [m.data for m in by_topic(log)["/nav/state"]]
    # computed, not copied: the replay's pass-through call made 1 ns later changes exactly
    # the gps-only states
    from companion.session import NavSession

    real = NavSession.pass_through
    monkeypatch.setattr(NavSession, "pass_through", lambda self, t: real(self, t + 1))
    other = replay(log, tmp_path / "outage-shifted.mcap")
    assert other.states_different == other.states_passthrough == rep.states_passthrough, other.lines()


def test_log_time_is_utc_and_replay_keeps_every_recorded_time(demo_log, tmp_path):
    """Log and publish times are UTC ns (issue 13 item 4) on the recorded anchor
    (``companion.clock``); the payloads keep the monotonic ``t_mono_ns``; the replay has
    the recorded log and publish times on every channel it writes, Foxglove ones too."""
    import time

    with open(demo_log, "rb") as f:
        clock = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "companion.clock"]
    assert [c["event"] for c in clock] == ["anchor"]
    off = int(clock[0]["offset_ns"])
    assert off == int(clock[0]["wall_ns"]) - int(clock[0]["mono_ns"])
    live = by_topic(demo_log)
    for m in live["/imu/raw"] + live["/nav/state"]:
        assert m.publish_time == json.loads(m.data)["t_mono_ns"] + off
    assert abs(live["/imu/raw"][0].log_time / 1e9 - time.time()) < 3600  # today, not 1970
    pose = json.loads(live["/nav/pose"][0].data)["timestamp"]
    assert pose["sec"] * 10**9 + pose["nsec"] == live["/nav/pose"][0].publish_time
    out = tmp_path / "replayed.mcap"
    replay(demo_log, out)
    again = by_topic(out)
    for topic in ("/imu/raw", "/mag/raw", "/gps/fix", "/gps/location", "/nav/state",
                  "/nav/location", "/nav/pose", "/nav/none", "/sim/truth"):
        assert [(m.log_time, m.publish_time, m.data) for m in again.get(topic, [])] == \
               [(m.log_time, m.publish_time, m.data) for m in live.get(topic, [])], topic


def test_a_log_from_before_the_live_and_queue_keys_is_still_comparable(demo_log, tmp_path):
    """A recorded config without keys added since ([live], log.queue_max_records) parses
    with their defaults and is the config in force: replay --check still passes."""
    from companion.recorder import McapRecorder

    old = tmp_path / "old.mcap"
    rec = McapRecorder(old)  # no clock anchor: monotonic times, as such a log had
    with open(demo_log, "rb") as f:
        r = make_reader(f)
        md = [(x.name, dict(x.metadata)) for x in r.iter_metadata()]
    for name, data in md:
        if name == "companion.config":
            cfg = json.loads(data["config_json"])
            cfg.pop("live")
            cfg["log"].pop("queue_max_records")
            data = dict(data, config_json=json.dumps(cfg, sort_keys=True))
        if name != "companion.clock":
            rec.write_metadata(name, data)
    for ch, m in iter_messages_robust(demo_log):
        rec.write_encoded(ch.topic, m.data, m.log_time, m.publish_time)
    rec.close()
    rep = replay(old, tmp_path / "out.mcap")
    assert rep.config_source == "recorded" and not rep.config_changed and rep.comparable
    assert rep.identical
