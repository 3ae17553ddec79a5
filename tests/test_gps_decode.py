"""gps-decode over every gpsd regression capture: no exceptions, positions agree with gpsd."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.gps_decode import decode_file, fix_to_json

from conftest import REPO
from conftest import shared_dir as conftest_shared_dir
MIN_FOUND = 0.95

# Captures where gpsd reports positions our decoder legitimately does not (minimum share of
# gpsd's distinct positions that must still be found). Both are limits of what we decode, not
# stream-splitting errors.
EXCEPTIONS = {
    # Chart plotter: GGA and GLL of one epoch carry positions that differ in the last digit
    # and gpsd reports both; drivers.gps_nmea emits one fix per epoch (GGA first). 54%.
    "bundg_zeus_9.log": 0.54,
    # Teseo/Trimble: one of gpsd's 4 positions comes from the proprietary $PERC,GPavp. 75%.
    "ericsson-gru04-02-70sec.log": 0.75,
}


def shared_dir():
    base = conftest_shared_dir()
    return base if base is not None and (base / "corpus" / "gpsd").is_dir() else None


def captures():
    base = shared_dir()
    if base is None:
        return []
    root = base / "corpus" / "gpsd"
    return sorted(root.glob("nmea/*.log")) + sorted(root.glob("ubx/*.log"))


NEEDS_CORPUS = pytest.mark.skipif(
    not captures(), reason="gpsd corpus not available (needs the shared folder beside the repository)")


def gpsd_positions(chk: Path) -> set[tuple[float, float]]:
    pos = set()
    for line in chk.read_text(errors="replace").splitlines():
        if line.startswith('{"class":"TPV"'):
            tpv = json.loads(line)
            if tpv.get("mode", 0) >= 2 and "lat" in tpv and "lon" in tpv:
                pos.add((tpv["lat"], tpv["lon"]))
    return pos


def _found_share(expected, fixes) -> float:
    # Bucketed look-up: a gpsd position is found when one of our fixes is within 1e-6 deg.
    # Time is not compared (gpsd's +1024-week roll-over compensation shifts some dates).
    # Our fix type is not compared either: e.g. u-blox timing receivers in time-only mode
    # are NO_FIX for us (brief) and 3D for gpsd; the position must still be the same.
    buckets: dict[tuple[int, int], list] = {}
    for f in fixes:
        if f.lat_deg is not None and f.lon_deg is not None:
            buckets.setdefault((round(f.lat_deg * 1e4), round(f.lon_deg * 1e4)), []).append(f)
    hits = 0
    for lat, lon in expected:
        bl, bo = round(lat * 1e4), round(lon * 1e4)
        cands = [f for dl in (-1, 0, 1) for do in (-1, 0, 1) for f in buckets.get((bl + dl, bo + do), [])]
        hits += any(abs(f.lat_deg - lat) <= 1e-6 and abs(f.lon_deg - lon) <= 1e-6 for f in cands)
    return hits / len(expected)


@NEEDS_CORPUS
def test_every_capture_decodes_and_matches_gpsd_positions():
    paths = captures()
    assert len(paths) >= 100
    report, failures, total_fixes = [], [], 0
    for path in paths:
        fixes, counts = decode_file(path)  # in-process; raises nothing by contract
        total_fixes += len(fixes)
        for f in fixes:
            json.dumps(fix_to_json(f))  # every fix serialises
        chk = path.with_name(path.name + ".chk")
        if not chk.is_file():
            continue
        expected = gpsd_positions(chk)
        if not expected:
            continue
        share = _found_share(expected, fixes)
        need = EXCEPTIONS.get(path.name, MIN_FOUND)
        report.append(f"{path.parent.name}/{path.name}: {share:.0%} of {len(expected)}")
        if share < need:
            failures.append(f"{path.name}: {share:.0%} < {need:.0%}")
    assert not failures, failures
    assert len(report) >= 90 and total_fixes > 3000


@NEEDS_CORPUS
@pytest.mark.parametrize("name", ["ublox-neo-m8n.log", "ublox-zed-f9r.log", "navisys-gr701w.log"])
def test_ubx_captures_give_ubx_fixes(name):
    path = shared_dir() / "corpus/gpsd/ubx" / name
    fixes, counts = decode_file(path)
    ubx = [f for f in fixes if f.source.startswith("ubx:")]
    assert ubx and all(f.time_utc is not None for f in ubx if f.has_position)
    assert counts["accepted"]["ubx"] > 0


@NEEDS_CORPUS
def test_mixed_capture_counts_rtcm3_and_prefer_ubx_drops_nmea_fixes():
    path = shared_dir() / "corpus/gpsd/ubx/ublox-zed-f9r.log"
    fixes, counts = decode_file(path)
    assert counts["accepted"]["rtcm3"] > 100 and counts["accepted"]["nmea"] > 100
    assert {f.source.split(":")[0] for f in fixes} == {"nmea", "ubx"}
    only, counts2 = decode_file(path, prefer_ubx=True)
    first_ubx = next(i for i, f in enumerate(only) if f.source.startswith("ubx:"))
    assert all(f.source.startswith("ubx:") for f in only[first_ubx:])
    assert counts2["accepted"]["nmea_fix_suppressed"] > 0


@NEEDS_CORPUS
def test_tcp_torture_pipes_are_garbage_not_fatal():
    fixes, counts = decode_file(shared_dir() / "corpus/gpsd/nmea/tcp-torture.log")
    assert counts["accepted"]["comment"] > 0  # gpsd '#' header lines stripped
    assert fixes and all(f.source.startswith("nmea:") for f in fixes)


@NEEDS_CORPUS
def test_cli_subprocess_on_one_capture():
    path = shared_dir() / "corpus/gpsd/ubx/ublox-neo-m8n.log"
    proc = subprocess.run([sys.executable, "-m", "companion.gps_decode", str(path)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(rows) >= 20
    keys = {"time", "lat", "lon", "alt_msl", "fix_type", "satellites", "hdop", "h_acc", "v_acc",
            "s_acc", "source"}
    assert all(keys <= r.keys() for r in rows)
    good = [r for r in rows if r["fix_type"] >= 3]
    assert good and all(r["time"].endswith("Z") and r["h_acc"] is not None for r in good)
    err = [json.loads(line) for line in proc.stderr.splitlines()]
    assert len(err) == 1 and "rejected" in err[0] and err[0]["fixes"] == len(rows)


def test_cli_on_garbage_and_missing_file(tmp_path, capsys):
    from companion.gps_decode import main
    junk = tmp_path / "junk.log"
    junk.write_bytes(b"\xb5b\x01\x07\xff\xff" + bytes(range(256)) * 4 + b"$G\xff\xfe\r\n|||\n")
    assert main([str(junk)]) == 0
    out, err = capsys.readouterr()
    assert out == "" and json.loads(err)["fixes"] == 0
    assert main([str(tmp_path / "absent.log")]) == 2


def test_add_parser_registers_the_subcommand(tmp_path, capsys):
    import argparse
    from companion.gps_decode import add_parser
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="cmd"))
    f = tmp_path / "empty.log"
    f.write_bytes(b"")
    args = ap.parse_args(["gps-decode", str(f)])
    assert args.func(args) == 0
