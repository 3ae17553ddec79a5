"""MCAP log tools: ``log salvage`` recovers a truncated or unclosed log.

A log cut before its footer (``NAME.mcap.tmp`` left by SIGKILL or a power cut, or a file
whose write failed) has no summary/index, so ``mcap.reader.make_reader`` refuses it, but
its records are still there in order. :func:`salvage` walks them with
``mcap.stream_reader.StreamReader`` (``emit_chunks=True`` so a damaged chunk can be skipped
by itself), keeps every whole chunk and every whole record outside chunks (schemas,
channels, messages, metadata, attachments), and re-writes them with ``mcap.writer.Writer``
into a new, fully indexed MCAP. The reading stops at the first torn record (normally the
last chunk, cut mid-write); the bytes from there to the end of the file are reported as
discarded.

Notes on the StreamReader: ``skip_magic`` stays ``False`` (the recorder's files start with
the MCAP magic, and checking it is what rejects a non-MCAP file); at a cut the reader
raises ``mcap.exceptions.EndOfFile`` (or ``struct.error`` / a zstd error for a record
torn in its header or body), which is where the salvage stops.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

SALVAGED_SUFFIX = ".salvaged.mcap"
CHUNK_SIZE = 256 * 1024  # same as the recorder


class SalvageError(Exception):
    """Nothing at all could be recovered (not an MCAP file, or cut inside its first chunk)."""


@dataclass
class WalkResult:
    """What a sequential walk over an MCAP file found (filled in while iterating)."""

    file_size: int = 0
    header: Header | None = None
    good_end: int = 0  # offset just after the last whole record read
    chunks_ok: int = 0
    chunks_bad: int = 0  # whole chunk records whose content failed to decode (CRC, zstd)
    # each damaged chunk: (file offset, message_start_time, message_end_time, reason)
    damaged: list[tuple[int, int, int, str]] = field(default_factory=list)
    footer: bool = False  # the file is complete (footer read)
    data_end: bool = False
    stop_error: str | None = None  # why the walk stopped before the footer

    @property
    def bytes_discarded(self) -> int:
        return max(0, self.file_size - self.good_end)


def walk_records(f, result: WalkResult) -> Iterator[object]:
    """Records of the MCAP open in binary file ``f``, chunks broken up into their records,
    until the footer or the first torn/damaged record. Never raises for a damaged file:
    the reason is left in ``result.stop_error``. ``f`` must support ``tell()``."""
    try:
        f.seek(0, os.SEEK_END)
        result.file_size = f.tell()
        f.seek(0)
    except OSError:
        pass
    reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False)
    try:
        start = f.tell()
        for record in reader.records:
            end = f.tell()
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as e:  # noqa: BLE001 - a whole chunk with bad content: skip it
                    result.chunks_bad += 1
                    result.damaged.append((start, int(record.message_start_time),
                                           int(record.message_end_time),
                                           f"{type(e).__name__}: {e}".rstrip(": ")[:200]))
                    result.good_end = start = end
                    continue
                result.chunks_ok += 1
                result.good_end = start = end
                yield from inner
                continue
            if isinstance(record, Header):
                result.header = record
            elif isinstance(record, DataEnd):
                result.data_end = True
            elif isinstance(record, Footer):
                result.footer = True
                end = result.file_size or f.tell() + 8  # trailing magic follows
            result.good_end = start = end
            yield record
    except Exception as e:  # noqa: BLE001 - EndOfFile, InvalidMagic, struct, zstd, ...
        result.stop_error = f"{type(e).__name__}: {e}".rstrip(": ")
    if result.footer:
        result.good_end = result.file_size


def iter_messages_robust(
    path: Path, result: WalkResult | None = None, *, with_metadata: bool = False
) -> Iterator[tuple[Channel | None, Message | Metadata]]:
    """(channel, message) for every whole message of a complete or truncated MCAP, in file
    order. Messages on a channel never defined in a readable record are skipped.
    ``with_metadata``: metadata records come too, in file order, as (None, Metadata)."""
    result = result if result is not None else WalkResult()
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        for record in walk_records(f, result):
            if isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is not None:
                    yield ch, record
            elif with_metadata and isinstance(record, Metadata):
                yield None, record


CLOCK_METADATA = "companion.clock"  # (companion.recorder writes it; here to read it)


def clock_offset_ns(path: Path) -> int:
    """``log_time - monotonic`` of a log: the ``offset_ns`` of its first ``companion.clock``
    anchor (UTC log time, README "Log time"), 0 for a log without one (monotonic log
    time). Read sequentially: works on truncated logs; the anchor is near the start."""
    with open(path, "rb") as f:
        for record in walk_records(f, WalkResult()):
            if isinstance(record, Metadata) and record.name == CLOCK_METADATA \
                    and record.metadata.get("event") == "anchor":
                return int(record.metadata["offset_ns"])
            if isinstance(record, Message):  # the anchor comes before any message
                return 0
    return 0


# --- salvage -------------------------------------------------------------------------------
@dataclass
class SalvageReport:
    src: Path
    dst: Path | None
    messages: dict[str, int] = field(default_factory=dict)  # recovered, per topic
    chunks_recovered: int = 0
    chunks_damaged: int = 0  # whole chunks skipped because their content did not decode
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    orphan_messages: int = 0  # messages whose channel record was lost (not written)
    bytes_read: int = 0  # offset of the end of the last whole record
    bytes_discarded: int = 0  # from there to the end of the source (the torn tail)
    source_size: int = 0
    source_complete: bool = False  # the source had its footer (nothing to salvage really)
    stop_reason: str | None = None  # the error that ended the read, None if footer reached

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    def lines(self) -> list[str]:
        out = [
            f"salvaged {self.src} -> {self.dst}",
            f"source: {self.source_size} bytes, "
            + ("complete (footer present)" if self.source_complete
               else f"unfinished; read stopped at byte {self.bytes_read}: {self.stop_reason}"),
            f"recovered: {self.total_messages} messages in {self.chunks_recovered} chunks, "
            f"{self.schemas} schemas, {self.channels} channels"
            + (f", {self.metadata} metadata" if self.metadata else "")
            + (f", {self.attachments} attachments" if self.attachments else ""),
        ]
        for topic in sorted(self.messages):
            out.append(f"  {topic}: {self.messages[topic]}")
        out.append(f"discarded: {self.bytes_discarded} bytes at the tail"
                   + (f", {self.chunks_damaged} damaged chunks" if self.chunks_damaged else "")
                   + (f", {self.orphan_messages} messages without a channel"
                      if self.orphan_messages else ""))
        return out


def default_output(src: Path) -> Path:
    """``x.mcap.tmp`` / ``x.mcap`` / ``x`` -> ``x.salvaged.mcap`` beside it."""
    name = src.name
    for suffix in (".tmp", ".mcap"):
        if name.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
    return src.with_name(name + SALVAGED_SUFFIX)


def salvage(src: Path, dst: Path) -> SalvageReport:
    """Copy every whole record of ``src`` (truncated or not) into a new indexed MCAP ``dst``.

    Schemas, channels (topic, encodings, metadata), messages (log/publish time, sequence,
    data), metadata and attachments are kept; ids are re-assigned by the writer in the
    order first seen (for the recorder's files they come out identical). Raises
    :class:`SalvageError` (and leaves no ``dst``) if nothing is recoverable, ``OSError``
    if ``src`` cannot be read or ``dst`` written."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise SalvageError("output must differ from the input")
    report = SalvageReport(src=src, dst=dst)
    walk = WalkResult()
    tmp = dst.with_name(dst.name + ".part")
    schema_map: dict[int, int] = {0: 0}
    channel_map: dict[int, int] = {}
    topics: dict[int, str] = {}
    counts: Counter[str] = Counter()
    writer: Writer | None = None
    out = None
    try:
        with open(src, "rb") as f:
            out = open(tmp, "wb")
            writer = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            started = False

            def ensure_started() -> None:
                nonlocal started
                if not started:
                    h = walk.header
                    writer.start(profile=h.profile if h else "",
                                 library=(h.library if h and h.library else "unknown")
                                 + "; salvaged by companion.logtools")
                    started = True

            for record in walk_records(f, walk):
                if isinstance(record, Header):
                    ensure_started()
                elif isinstance(record, Schema):
                    if record.id not in schema_map:
                        ensure_started()
                        schema_map[record.id] = writer.register_schema(
                            name=record.name, encoding=record.encoding, data=record.data)
                        report.schemas += 1
                elif isinstance(record, Channel):
                    if record.id not in channel_map:
                        ensure_started()
                        # a channel whose schema was lost is kept schemaless (id 0)
                        channel_map[record.id] = writer.register_channel(
                            topic=record.topic, message_encoding=record.message_encoding,
                            schema_id=schema_map.get(record.schema_id, 0),
                            metadata=dict(record.metadata))
                        topics[record.id] = record.topic
                        report.channels += 1
                elif isinstance(record, Message):
                    cid = channel_map.get(record.channel_id)
                    if cid is None:
                        report.orphan_messages += 1
                        continue
                    writer.add_message(channel_id=cid, log_time=record.log_time,
                                       data=record.data, publish_time=record.publish_time,
                                       sequence=record.sequence)
                    counts[topics[record.channel_id]] += 1
                elif isinstance(record, Metadata):
                    ensure_started()
                    writer.add_metadata(record.name, dict(record.metadata))
                    report.metadata += 1
                elif isinstance(record, Attachment):
                    ensure_started()
                    writer.add_attachment(create_time=record.create_time,
                                          log_time=record.log_time, name=record.name,
                                          media_type=record.media_type, data=record.data)
                    report.attachments += 1
                # index, statistics, summary records: rebuilt by the writer
            report.messages = dict(counts)
            report.chunks_recovered = walk.chunks_ok
            report.chunks_damaged = walk.chunks_bad
            report.bytes_read = walk.good_end
            report.source_size = walk.file_size
            report.bytes_discarded = walk.bytes_discarded
            report.source_complete = walk.footer
            report.stop_reason = None if walk.footer else (walk.stop_error or "end of file")
            if walk.header is None:
                raise SalvageError(f"{src}: not an MCAP file ({walk.stop_error or 'empty'})")
            if not counts:  # metadata alone (the run's config) is no recording
                raise SalvageError(f"{src}: nothing recoverable: no whole chunk of messages "
                                   f"after the header ({walk.stop_error or 'end of file'})")
            writer.finish()
            out.close()
            out = None
        os.replace(tmp, dst)
        return report
    finally:
        if out is not None:
            try:
                out.close()
            except OSError:
                pass
        if tmp.exists():
            try:
                tmp.unlink()
            except OSError:
                pass


# --- command line --------------------------------------------------------------------------
def _cmd_salvage(args) -> int:
    src = Path(args.file)
    dst = Path(args.output) if args.output else default_output(src)
    try:
        report = salvage(src, dst)
    except (SalvageError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for line in report.lines():
        print(line)
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``log salvage FILE [-o OUT]`` on an ``add_subparsers()`` object. The
    command function is in ``args.func`` (returns the exit code)."""
    p = subparsers.add_parser("log", help="MCAP log tools (salvage)")
    sub = p.add_subparsers(dest="log_command", required=True)
    s = sub.add_parser("salvage", help="recover a truncated/unclosed MCAP log (.mcap.tmp)",
                       description="Copy every whole chunk of a truncated or unclosed MCAP "
                                   "into a new, indexed MCAP.")
    s.add_argument("file", metavar="FILE", help="the damaged log, e.g. NAME.mcap.tmp")
    s.add_argument("-o", "--output", metavar="OUT", default=None,
                   help=f"output file (default: FILE with {SALVAGED_SUFFIX})")
    s.set_defaults(func=_cmd_salvage)
    return p


def run_subcommand(add_parser_fn, command: str, argv: list[str] | None = None) -> int:
    """Run one ``companion`` sub-command standalone (``python -m companion.X``): register it
    with ``add_parser_fn`` on a ``companion`` parser, prepend ``command`` to ``argv`` unless
    it is already there, and return ``args.func(args)``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from companion.argtypes import OneLineParser

    parser = OneLineParser(prog="companion")
    add_parser_fn(parser.add_subparsers(dest="command", required=True))
    if argv[:1] != [command]:
        argv = [command, *argv]
    args = parser.parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    """``python -m companion.logtools salvage FILE [-o OUT]`` (also accepts a leading ``log``)."""
    return run_subcommand(add_parser, "log", argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "SalvageError",
    "SalvageReport",
    "WalkResult",
    "add_parser",
    "default_output",
    "iter_messages_robust",
    "main",
    "run_subcommand",
    "salvage",
    "walk_records",
]
