"""``review``: self-contained HTML report of a demo log (complete and truncated)."""

import base64
import re
import subprocess
from pathlib import Path

import pytest

from companion import review as review_mod
from companion.review import FIGURES, review
from conftest import REPO, demo_cmd

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ROWS = ("Duration", "Distance travelled (fused)", "Fix availability", "GPS outages",
        "Filter resets", "Dropped samples", "MAVLink GPS_INPUT rate",
        "Messages /imu/raw", "Messages /nav/state", "Messages /mavlink/out")


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory) -> Path:
    logdir = tmp_path_factory.mktemp("review")
    r = subprocess.run(demo_cmd(logdir, 12), cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    logs = list(logdir.glob("*.mcap"))
    assert len(logs) == 1, list(logdir.iterdir())
    return logs[0]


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
    assert rows["Filter resets"].startswith("0 (calibration restarts 0")  # from /nav/health
    assert rows["Dropped samples"].startswith("0 in 0 gaps")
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
