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
        "Error vs truth: heading",
        "Messages /imu/raw", "Messages /nav/state", "Messages /mavlink/out")
# a GPS unplug and an IMU that stops answering for 1 s (the driver loses ~100 samples:
# gaps in the seq, which the daemon does not count as dropped)
# the unplug lasts 1 s beyond the 2 s staleness limit (at +2 s a loaded machine could
# deliver the fixes either side of the gap close enough that "GPS lost" never fired)
FAULTS = ("--fault", "gps_unplug@5+3", "--fault", "imu_unresponsive@9+1")


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, str]:
    logdir = tmp_path_factory.mktemp("review")
    # 18 s: the GPS is back at 8 s; a loaded CI run once ended a 14 s demo without "GPS regained"
    r = subprocess.run(demo_cmd(logdir, 18) + list(FAULTS), cwd=REPO, capture_output=True,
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
    # an 18 s walk has not turned yet: nothing has confirmed the magnetometer, so no heading
    # was claimed (heading_valid) and there is no heading error to score
    assert te["heading_deg"] is None
    rows = dict(rep.summary)
    assert rows["Error vs truth: heading"] == "no heading claimed (heading_valid never set)"
    assert rows["Error vs truth: attitude"].startswith("RMS ")
    text = (tmp_path / "r.html").read_text()
    assert 'id="fig-truth-error"' in text and "no /sim/truth" not in text


def test_events_table_profile_calibration_and_config(demo_log, tmp_path):
    rep = review(demo_log, tmp_path / "r.html", progress=False)
    ev = rep.events
    assert ev == sorted(ev, key=lambda e: e[0]) and all(e[0] >= 0 for e in ev)
    texts = [(src, text) for _t, src, text in ev]
    assert ("STATUSTEXT sent", "[ERROR] calibration missing") in texts
    assert ("STATUSTEXT sent", "[WARNING] GPS lost") in texts
    assert ("STATUSTEXT sent", "[CRITICAL] IMU lost: attitude not published") in texts
    assert ("log", "warning: GPS regained") in texts
    assert ("health", "IMU lost") in texts and ("health", "IMU ok") in texts
    assert any(src == "health" and t.startswith("navigator phase navigating") for src, t in texts)
    t_lost = [t for t, src, x in ev if x == "[WARNING] GPS lost"][0]
    assert 5.0 < t_lost < 10.0  # the unplug at 5 s, the 2 s staleness limit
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
