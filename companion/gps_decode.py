"""``gps-decode CAPTURE``: decode a raw receiver capture (NMEA, UBX or mixed) to JSON.

One JSON object per fix on stdout; one JSON line of counts (accepted/rejected items by
kind, and the fixes the driver's plausibility gate, ``drivers.plausible.FixGate``, rejected
or lowered to 2D) on stderr: the fixes are what the daemon's GPS source would emit. gpsd test-log ``#`` comment lines are skipped; anything else that is not
a verified sentence or frame (e.g. tcp-torture's ``|`` delay cookies, which break the
sentences they sit in) is counted as rejected. ``-`` reads standard input. Exit 0 even on
garbage; 2 if the file cannot be read; a closed stdout (``| head``) ends it quietly.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime
from pathlib import Path

from companion.recorder import to_jsonable
from drivers.gps_stream import GnssFixAssembler
from drivers.plausible import FixGate
from drivers.samples import GpsFix

CHUNK_BYTES = 4096  # feed like a UART read would: frames straddle chunks


def _iso(t: datetime | None) -> str | None:
    if t is None:
        return None
    s = t.isoformat(timespec="milliseconds" if t.microsecond % 1000 == 0 else "microseconds")
    return s.replace("+00:00", "Z")


def fix_to_json(f: GpsFix) -> dict:
    """Plain JSON types (``recorder.to_jsonable``: non-finite floats -> None, tuples ->
    lists, the fix-type enum -> int); the time is ISO 8601 with a ``Z``."""
    return to_jsonable({
        "time": _iso(f.time_utc),
        "lat": f.lat_deg,
        "lon": f.lon_deg,
        "alt_msl": f.alt_msl_m,
        "fix_type": f.fix_type,
        "satellites": f.satellites,
        "hdop": f.hdop,
        "vdop": f.vdop,
        "h_acc": f.h_acc_m,
        "v_acc": f.v_acc_m,
        "s_acc": f.s_acc_m_s,
        "speed": f.speed_m_s,
        "course": f.course_deg,
        "vel_ned": f.vel_ned_m_s,
        "source": f.source,
    })


def decode_bytes(data: bytes, prefer_ubx: bool = False) -> tuple[list[GpsFix], dict]:
    """Decode a whole capture in-process: (fixes, counts)."""
    asm = GnssFixAssembler(prefer_ubx=prefer_ubx)
    gate = FixGate()  # the one the drivers' source loop applies (drivers.source)
    fixes: list[GpsFix] = []
    for off in range(0, len(data), CHUNK_BYTES):
        fixes.extend(gate.filter(asm.feed_bytes(data[off:off + CHUNK_BYTES], off)))
    fixes.extend(gate.filter(asm.flush(len(data))))
    st = asm.stats
    counts = {
        "fixes": len(fixes),
        "accepted": dict(sorted(st.accepted.items())),
        "rejected": dict(sorted(st.rejected.items())),
        "garbage_bytes": st.garbage_bytes,
        "nmea_assembler_rejected": asm.nmea.stats.rejected,
        "implausible": dict(sorted(gate.rejected.items())),
        "lowered_to_2d": gate.lowered_to_2d,
    }
    return fixes, counts


def decode_file(path: str | Path, prefer_ubx: bool = False) -> tuple[list[GpsFix], dict]:
    """``path`` "-": standard input."""
    data = sys.stdin.buffer.read() if str(path) == "-" else Path(path).read_bytes()
    return decode_bytes(data, prefer_ubx=prefer_ubx)


def _build_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("capture", metavar="CAPTURE",
                   help="raw receiver capture file (NMEA/UBX/mixed); - reads standard input")
    p.add_argument("--prefer-ubx", action="store_true",
                   help="drop NMEA fixes once the receiver has produced a UBX fix")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gps-decode", description=__doc__.splitlines()[0])
    try:
        return _run(_build_parser(parser).parse_args(sys.argv[1:] if argv is None else argv))
    except BrokenPipeError:
        from companion.cli import EXIT_BROKEN_PIPE, _quiet_stdout

        _quiet_stdout()
        return EXIT_BROKEN_PIPE


def _run(args: argparse.Namespace) -> int:
    try:
        fixes, counts = decode_file(args.capture, prefer_ubx=args.prefer_ubx)
    except OSError as exc:
        print(json.dumps({"error": f"cannot read {args.capture}: {exc}"}), file=sys.stderr)
        return 2
    out = sys.stdout
    for f in fixes:
        out.write(json.dumps(fix_to_json(f)) + "\n")
    out.flush()
    print(json.dumps(counts), file=sys.stderr)
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``gps-decode CAPTURE`` on an ``argparse`` subparsers object; the command
    is in ``args.func`` (returns the exit code)."""
    p = subparsers.add_parser("gps-decode", help="decode a raw GNSS capture to JSON fixes",
                              description=__doc__.splitlines()[0])
    _build_parser(p)
    p.set_defaults(func=_run)
    return p


if __name__ == "__main__":
    raise SystemExit(main())
