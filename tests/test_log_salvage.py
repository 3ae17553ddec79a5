"""``log salvage``: recover a SIGKILLed daemon's ``.mcap.tmp`` (and hand-cut files)."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from companion import logtools
from companion.logtools import SalvageError, default_output, salvage
from conftest import REPO, demo_cmd

RECORD_S = 12.0


def whole_chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, end offset, messages) of every whole, decodable chunk, counted
    independently of companion.logtools by walking the raw records."""
    out = []
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        start = f.tell()
        try:
            for rec in reader.records:
                end = f.tell()
                if isinstance(rec, Chunk):
                    inner = breakup_chunk(rec, validate_crc=True)
                    out.append((start, end, sum(isinstance(r, Message) for r in inner)))
                start = end
        except Exception:  # noqa: BLE001 - the torn end
            pass
    return out


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, ch, m in reader.iter_messages(log_time_order=False)]
    return summary, msgs


@pytest.fixture(scope="module")
def killed_log(tmp_path_factory) -> Path:
    """A .mcap.tmp left by SIGKILL after ~12 s of recording."""
    logdir = tmp_path_factory.mktemp("killed")
    proc = subprocess.Popen(demo_cmd(logdir, 600), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while not list(logdir.glob("*.mcap.tmp")) and time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"demo exited early: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.1)
        time.sleep(RECORD_S)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    tmps = list(logdir.glob("*.mcap.tmp"))
    assert len(tmps) == 1, list(logdir.iterdir())
    return tmps[0]


def test_killed_log_is_unreadable_but_salvageable(killed_log, tmp_path):
    with open(killed_log, "rb") as f, pytest.raises(Exception):
        list(make_reader(f).iter_messages())
    chunks = whole_chunks(killed_log)
    assert len(chunks) >= 2, chunks  # 12 s at 256 KiB chunks
    expected = sum(n for _a, _b, n in chunks)

    out = tmp_path / "out.mcap"
    rep = salvage(killed_log, out)
    summary, msgs = read_all(out)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(msgs) == rep.total_messages
    assert len(msgs) >= expected
    assert rep.chunks_recovered >= len(chunks)
    assert rep.bytes_discarded == killed_log.stat().st_size - rep.bytes_read
    assert not rep.source_complete and rep.stop_reason
    for topic in ("/imu/raw", "/gps/fix", "/nav/state", "/mavlink/out"):
        assert rep.messages.get(topic, 0) > 0, rep.messages
    # same schemas and channels, same messages (times, sequence, data) in the same order
    assert {s.name for s in summary.schemas.values()} >= {"companion.ImuSample",
                                                          "companion.NavEstimate"}
    assert {c.topic for c in summary.channels.values()} >= {"/imu/raw", "/log"}
    orig = []
    topics = {}
    with open(killed_log, "rb") as f:
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Channel):
                    topics[r.id] = r.topic
                elif isinstance(r, Message):
                    orig.append((topics[r.channel_id], r.log_time, r.publish_time,
                                 r.sequence, r.data))
        except Exception:  # noqa: BLE001
            pass
    assert msgs == orig[: len(msgs)]
    json.loads(msgs[0][4])
    with open(killed_log, "rb") as f:
        src_schemas = {}
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Schema):
                    src_schemas[r.name] = (r.encoding, r.data)
        except Exception:  # noqa: BLE001
            pass
    assert {s.name: (s.encoding, s.data) for s in summary.schemas.values()} == src_schemas


def test_hand_truncated_mid_chunk(killed_log, tmp_path):
    chunks = whole_chunks(killed_log)
    (_, e0, n0), (s1, e1, _) = chunks[0], chunks[1]
    cut = tmp_path / "cut.mcap"
    data = killed_log.read_bytes()
    cut.write_bytes(data[: (s1 + e1) // 2])  # in the middle of the second chunk
    rep = salvage(cut, tmp_path / "cut.salvaged.mcap")
    assert rep.chunks_recovered == 1
    assert rep.total_messages == n0
    assert rep.bytes_read >= e0 and rep.bytes_read <= s1
    assert rep.bytes_discarded == (s1 + e1) // 2 - rep.bytes_read > 0
    summary, msgs = read_all(tmp_path / "cut.salvaged.mcap")
    assert summary.statistics.message_count == n0 == len(msgs)


def test_complete_log_round_trips(killed_log, tmp_path):
    first = tmp_path / "a.mcap"
    rep1 = salvage(killed_log, first)
    rep2 = salvage(first, tmp_path / "b.mcap")  # a complete file: everything, no tail
    assert rep2.source_complete and rep2.bytes_discarded == 0 and rep2.stop_reason is None
    assert rep2.messages == rep1.messages
    assert read_all(first)[1] == read_all(tmp_path / "b.mcap")[1]


def test_cli_default_output_and_report(killed_log, tmp_path, capsys):
    src = tmp_path / "companion-x.mcap.tmp"
    src.write_bytes(killed_log.read_bytes())
    assert default_output(src) == tmp_path / "companion-x.salvaged.mcap"
    assert default_output(Path("a/b.mcap")) == Path("a/b.salvaged.mcap")
    assert logtools.main(["log", "salvage", str(src)]) == 0
    out = capsys.readouterr().out
    assert "recovered:" in out and "/imu/raw:" in out and "discarded:" in out
    assert (tmp_path / "companion-x.salvaged.mcap").exists()
    # wired into another parser the way companion.cli will
    import argparse

    p = argparse.ArgumentParser()
    logtools.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["log", "salvage", str(src), "-o", str(tmp_path / "o.mcap")])
    assert args.func(args) == 0 and (tmp_path / "o.mcap").exists()


def test_garbage_exits_1_with_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all\n" * 100)
    r = subprocess.run([sys.executable, "-m", "companion.logtools", "salvage", str(junk)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("error:")
    assert not default_output(junk).exists()
    assert not list(tmp_path.glob("*.part"))


def test_cut_inside_first_chunk_is_nothing(killed_log, tmp_path):
    s0, e0, _n = whole_chunks(killed_log)[0]
    cut = tmp_path / "early.mcap.tmp"
    cut.write_bytes(killed_log.read_bytes()[: (s0 + e0) // 2])
    with pytest.raises(SalvageError):
        salvage(cut, tmp_path / "early.salvaged.mcap")
    assert not (tmp_path / "early.salvaged.mcap").exists()
    assert logtools.main(["salvage", str(cut)]) == 1
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert logtools.main(["salvage", str(empty)]) == 1
