"""``review``: self-contained HTML report of a demo log (complete, truncated, damaged):
figures, summary, events, configuration, error against truth, counts that agree with the
daemon's."""

import base64
import json
import math
import re
import subprocess
from pathlib import Path

import pytest

from companion import review as review_mod
from companion.review import FIGURES, review
from conftest import REPO, demo_cmd

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ROWS = ("Duration", "Profile", "Calibration", "Damaged chunks",
        "Distance travelled (fused)", "Fix availability", "GPS outages",
        "Filter resets", "Dropped samples",
        "IMU samples lost before the daemon (gaps in /imu/raw seq)", "MAVLink GPS_INPUT rate",
        "Error vs truth: horizontal position", "Error vs truth: attitude",
        "Error vs truth: heading", "Reported accuracy vs truth: horizontal",
        "Reported accuracy vs truth: heading",
        "Messages /imu/raw", "Messages /nav/state", "Messages /mavlink/out")
# a GPS unplug and an IMU that stops answering for 1 s (the driver loses ~100 samples:
# gaps in the seq, which the daemon does not count as dropped)
# the unplug lasts 1 s beyond the 2 s staleness limit (at +2 s a loaded machine could
# deliver the fixes either side of the gap close enough that "GPS lost" never fired). It
# starts at 7 s: a loaded CI run once logged no "GPS lost" for an unplug at 5 s (cause not
# established; a late first fix on a slow start-up is the candidate), and the events are
# printed when it recurs.
FAULTS = ("--fault", "gps_unplug@7+3", "--fault", "imu_unresponsive@12+1")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, str]:
    logdir = tmp_path_factory.mktemp("review")
    # 20 s: the GPS is back at 10 s; a loaded CI run once ended a 14 s demo without "GPS regained"
    r = subprocess.run(demo_cmd(logdir, 20) + list(FAULTS), cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    logs = list(logdir.glob("*.mcap"))
    assert len(logs) == 1, list(logdir.iterdir())
    return logs[0], r.stdout


@pytest.fixture(scope="module")
def demo_log(demo_run) -> Path:
    return demo_run[0]


def check_html(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    assert "<script" not in text and "http://" not in text.replace(
        "http://www.w3.org", "") and 'src="http' not in text
    for fid, _title in FIGURES:
        m = re.search(rf'<figure id="{fid}"><img [^>]*src="data:image/png;base64,([^"]+)"'
                      r'>.*?<figcaption>(.+?)</figcaption></figure>', text, re.S)
        assert m, fid
        png = base64.b64decode(m.group(1), validate=True)
        assert png.startswith(PNG_MAGIC) and len(png) > 1000, fid
        assert m.group(2).strip()
    table = re.search(r'<table id="summary">(.*?)</table>', text, re.S).group(1)
    for row in ROWS:
        assert f'<th scope="row">{row}' in table.replace("&gt;", ">"), row
    return text


def test_review_complete_log(demo_log, tmp_path, capsys):
    out = tmp_path / "report.html"
    rep = review(demo_log, out, progress=True)
    assert out.exists() and not rep.truncated
    text = check_html(out)
    assert rep.figures == [f for f, _ in FIGURES]
    rows = dict(rep.summary)
    assert re.match(r"\d+ \(calibration restarts 0", rows["Filter resets"])  # /nav/health
    assert rows["Messages /imu/raw"] == str(rep.counts["/imu/raw"]) and rep.counts["/imu/raw"] > 500
    hz = float(rows["MAVLink GPS_INPUT rate"].split()[0])
    assert 5.0 < hz < 15.0  # the demo sends GPS_INPUT at 10 Hz
    # the truth is counted and overlaid (the legends are inside the PNGs, the captions say so)
    assert "Messages /sim/truth" in text and "truth dashed" in text
    err = capsys.readouterr().err
    assert "100%" in err and "5%" in err


def test_review_truncated_log(demo_log, tmp_path, capsys):
    cut = tmp_path / "cut.mcap.tmp"
    data = demo_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "cut.html"
    assert review_mod.main([str(cut), "-o", str(out), "-q"]) == 0
    assert "truncated" in capsys.readouterr().out
    check_html(out)
    rep = review(cut, tmp_path / "cut2.html", progress=False)
    assert rep.truncated and rep.read_stop
    assert 0 < rep.messages_read
    assert "Log state" in dict(rep.summary)


def test_review_garbage_exit_1(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00garbage" * 50)
    assert review_mod.main(["review", str(junk), "-o", str(tmp_path / "j.html")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "j.html").exists()


def _daemon_summary(stdout: str) -> dict:
    m = re.search(r"dropped (\d+)", stdout)
    e = re.search(r"horizontal RMS (\d+\.\d+) m, max (\d+\.\d+) m; attitude max "
                  r"(\d+\.\d+) deg, RMS (\d+\.\d+) deg", stdout)
    assert m and e, stdout[-2000:]
    return {"dropped": int(m.group(1)), "h_rms": float(e.group(1)), "h_max": float(e.group(2)),
            "att_max": float(e.group(3)), "att_rms": float(e.group(4))}


def test_counts_agree_with_the_daemon(demo_run, tmp_path):
    log, stdout = demo_run
    daemon = _daemon_summary(stdout)
    rows = dict(review(log, tmp_path / "r.html", progress=False).summary)
    assert rows["Dropped samples"].startswith(f"{daemon['dropped']} (the daemon's count")
    # the unresponsive IMU: samples the driver never got, reported apart with its own label
    lost = rows["IMU samples lost before the daemon (gaps in /imu/raw seq)"]
    assert int(lost.split()[0]) > 50 and "1 gaps" in lost


def test_error_against_truth_matches_the_daemon(demo_run, tmp_path):
    log, stdout = demo_run
    daemon = _daemon_summary(stdout)
    rep = review(log, tmp_path / "r.html", progress=False)
    te = rep.truth_error
    assert te is not None
    # the review interpolates the 20 Hz truth, the daemon asks the simulator: close, not equal
    assert te["horizontal_m"]["rms"] == pytest.approx(daemon["h_rms"], rel=0.15, abs=0.1)
    assert te["attitude_deg"]["max"] == pytest.approx(daemon["att_max"], rel=0.15, abs=0.3)
    assert te["attitude_deg"]["n"] < te["estimates"]  # the IMU outage is not scored
    # a 20 s walk has not turned yet: nothing has confirmed the magnetometer, so no heading
    # was claimed (heading_valid) and there is no heading error to score
    assert te["heading_deg"] is None
    rows = dict(rep.summary)
    assert rows["Error vs truth: heading"] == "no heading claimed (heading_valid never set)"
    assert rows["Error vs truth: attitude"].startswith("RMS ")
    assert te["heading_cover"] is None
    assert rows["Reported accuracy vs truth: heading"] == "nothing to score (no yaw_std_rad with an error)"
    # the demo's own reported accuracy covers its error (issue 11's honesty, on this log)
    assert te["horizontal_cover"]["within_pct"] >= 95.0, te["horizontal_cover"]
    text = (tmp_path / "r.html").read_text()
    assert 'id="fig-truth-error"' in text and "no /sim/truth" not in text


def test_events_table_profile_calibration_and_config(demo_log, tmp_path):
    rep = review(demo_log, tmp_path / "r.html", progress=False)
    ev = rep.events
    assert ev == sorted(ev, key=lambda e: e[0]) and all(e[0] >= 0 for e in ev)
    texts = [(src, text) for _t, src, text in ev]
    assert ("STATUSTEXT sent", "[ERROR] calibration missing") in texts
    assert ("STATUSTEXT sent", "[WARNING] GPS lost") in texts, ev
    assert ("STATUSTEXT sent", "[CRITICAL] IMU lost: attitude not published") in texts
    assert ("log", "warning: GPS regained") in texts, ev
    assert ("health", "IMU lost") in texts and ("health", "IMU ok") in texts
    assert any(src == "health" and t.startswith("navigator phase navigating") for src, t in texts)
    t_lost = [t for t, src, x in ev if x == "[WARNING] GPS lost"][0]
    assert 7.0 < t_lost < 12.0  # the unplug at 7 s, the 2 s staleness limit
    rows = dict(rep.summary)
    assert rows["Profile"].startswith("fusion robust at 100.0 Hz, MAVLink ardupilot")
    assert rows["Calibration"].startswith("missing: ")
    assert rows["Damaged chunks"].startswith("none (")
    assert rep.config["fusion.profile"] == "robust"
    assert rep.config["mavlink.profile"] == "ardupilot"
    assert json.loads(rep.config["mavlink.endpoints"])[0].startswith("udpout:")
    text = (tmp_path / "r.html").read_text()
    assert '<table id="events">' in text and '<table id="config">' in text
    assert "calibration missing" in text


def test_invalid_attitude_is_a_gap_not_zeros(demo_log):
    """During the IMU outage the daemon records GPS-only estimates (attitude_valid false,
    placeholder zeros): the review keeps them as NaN, so the figure shows a gap."""
    from companion.logtools import iter_messages_robust

    d = review_mod._Data()
    for ch, msg in iter_messages_robust(demo_log):
        d.add(ch.topic, msg.log_time, msg.publish_time, msg.data)
    invalid = [r for r, q in zip(d.nav, d.nav_q) if not q[1]]
    assert invalid, "the IMU outage left no GPS-only estimate"
    assert all(math.isnan(r[6]) and math.isnan(r[7]) and math.isnan(r[8]) for r in invalid)
    assert all(math.isfinite(r[1]) for r in invalid)  # the position is still drawn
    valid = [r for r, q in zip(d.nav, d.nav_q) if q[1]]
    assert valid and all(math.isfinite(r[6]) for r in valid)


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    spans = []
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=True)
        start = f.tell()
        for record in reader.records:
            end = f.tell()
            if isinstance(record, Chunk):
                spans.append((start, end))
            start = end
    return spans


def test_damaged_middle_chunk_is_reported_and_skipped(demo_log, tmp_path):
    spans = _chunk_spans(demo_log)
    assert len(spans) >= 5
    a, b = spans[len(spans) // 2]
    data = bytearray(demo_log.read_bytes())
    mid = (a + b) // 2  # inside the compressed records, away from the chunk's header
    data[mid:mid + 32] = bytes(x ^ 0xFF for x in data[mid:mid + 32])
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    good = review(demo_log, tmp_path / "good.html", progress=False)
    rep = review(bad, tmp_path / "bad.html", progress=False)
    assert not rep.truncated  # the file is whole (footer read): one chunk's content is bad
    assert len(rep.damaged_chunks) == 1 and rep.damaged_chunks[0][0] == a
    assert 0 < rep.messages_read < good.messages_read
    row = dict(rep.summary)["Damaged chunks"]
    assert row.startswith("1 skipped") and f"at byte {a}: log time" in row and "s lost" in row
    check_html(tmp_path / "bad.html")  # every figure and row still there
    # the walk went on past the damaged chunk: the daemon's closing summary is there
    assert any(x.startswith("info: summary: ") for _t, _s, x in rep.events)


def _quat_yaw(yaw_rad):
    return [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]


def test_reported_accuracy_against_truth_finds_the_overconfident_estimate(tmp_path):
    """A hand-made log: ten estimates 1 m off with h_acc 1 m, then one 3 m off with h_acc
    1 m; a valid heading 1 deg off with a 2 deg sigma, then 10 deg off with the same sigma.
    The review says what share the reported 1-sigma covered at 2x, and the worst ratio."""
    import pymap3d  # an independent geodesy, not the review's fusion.geodesy
    from mcap.writer import Writer

    lat0, lon0 = 37.5, 127.0
    path = tmp_path / "hand.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("json", "jsonschema", b"{}")
        ch = {t: w.register_channel(t, "json", sid) for t in ("/nav/state", "/sim/truth")}
        t0 = 1_000_000_000
        for i in range(12):
            t = t0 + i * 100_000_000
            truth = {"lat_deg": lat0, "lon_deg": lon0, "vel_ned_m_s": [0, 0, 0], "roll_rad": 0.0,
                     "pitch_rad": 0.0, "yaw_rad": 0.0, "quat_wxyz": _quat_yaw(0.0)}
            w.add_message(ch["/sim/truth"], t, json.dumps(truth).encode(), t)
            if i == 11:
                continue  # the last truth sample closes the interpolation window
            off_m = 3.0 if i == 10 else 1.0
            yaw = math.radians(10.0 if i == 10 else 1.0)
            lat, lon, _ = pymap3d.ned2geodetic(off_m, 0.0, 0.0, lat0, lon0, 0.0)
            est = {"lat_deg": lat, "lon_deg": lon, "vel_ned_m_s": [0, 0, 0], "roll_rad": 0.0,
                   "pitch_rad": 0.0, "yaw_rad": yaw, "quat_wxyz": _quat_yaw(yaw),
                   "attitude_valid": True, "heading_valid": True, "h_acc_m": 1.0,
                   "yaw_std_rad": math.radians(2.0)}
            w.add_message(ch["/nav/state"], t, json.dumps(est).encode(), t)
        w.finish()
    rep = review(path, tmp_path / "r.html", progress=False)
    h, y = rep.truth_error["horizontal_cover"], rep.truth_error["heading_cover"]
    assert h["n"] == 11 and h["within_pct"] == pytest.approx(100 * 10 / 11)
    assert h["worst_ratio"] == pytest.approx(3.0, rel=1e-3) and h["worst_t_s"] == pytest.approx(1.0)
    assert y["n"] == 11 and y["within_pct"] == pytest.approx(100 * 10 / 11)
    assert y["worst_ratio"] == pytest.approx(5.0, rel=1e-3)
    rows = dict(rep.summary)
    assert rows["Reported accuracy vs truth: horizontal"] == (
        "error <= 2x the reported 1-sigma (h_acc_m) in 90.9 % of 11 estimates; worst 3.0x at 1.0 s")
    assert rows["Reported accuracy vs truth: heading"].startswith(
        "error <= 2x the reported 1-sigma (yaw_std_rad, heading valid) in 90.9 % of 11")
