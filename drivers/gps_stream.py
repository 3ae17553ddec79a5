"""Mixed GNSS byte streams: NMEA 0183 + u-blox UBX (+ RTCM3, skipped) from one UART.

``GnssStreamParser.feed(chunk)`` takes arbitrary byte chunks and returns complete,
verified items; partial frames wait for the next chunk. Protocol detection is per frame,
by its first bytes: ``$``/``!`` NMEA, ``B5 62`` UBX, ``D3`` + 6 zero bits RTCM3, ``#`` at
the start of a line a gpsd test-log comment (printable line, dropped). Everything else is
garbage: skipped up to the next candidate start, counted once per run. A candidate that
fails (bad checksum, non-ASCII byte in a "sentence", absurd length) is rejected and the
scan resumes one byte after its start, so a frame hidden behind a false start is found.
Nothing raises: every failure is counted in ``stats.rejected`` by kind.

Checksums: UBX Fletcher-8 and RTCM3 CRC-24Q are computed here, before any parsing,
because the resynchronisation decision (skip the whole frame vs. one byte) must not
depend on whether pyubx2 knows the message type; a frame with a good checksum is then
parsed by ``pyubx2.UBXReader.parse`` (which verifies the checksum again). NMEA sentences
go to ``drivers.gps_nmea.parse_nmea_line`` and must carry a verified ``*hh`` checksum.

Quirks handled: LF-only or CR-only line ends; ``$$GNGGA`` doubled start (the first ``$``
is dropped silently); a sentence cut short by the next ``$`` (counted ``nmea_truncated``);
pyubx2/pynmeagps exceptions of any type (incl. UnicodeDecodeError on ``$G\\xff``).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Union

from pynmeagps import NMEAMessage
from pyubx2 import GET, UBXMessage, UBXReader, VALCKSUM

from drivers.framing import ChunkClock
from drivers.gps_nmea import NmeaFixAssembler, checksum_ok, parse_nmea_line
from drivers.gps_ubx import UbxFixAssembler
from drivers.samples import GpsFix

MAX_NMEA_BYTES = 1024  # NMEA says 82; real receivers send up to ~250 (long proprietaries)
MAX_UBX_PAYLOAD = 8192  # RXM-RAWX with 255 measurements is 8176 bytes
MAX_COMMENT_BYTES = 1024
_CANDIDATE = re.compile(rb"[$!#\xb5\xd3]")
_PRINTABLE = frozenset(range(0x20, 0x7F)) | {0x09}


def ubx_checksum(body: bytes) -> bytes:
    """8-bit Fletcher over class, id, length and payload (u-blox interface description)."""
    a = b = 0
    for x in body:
        a = (a + x) & 0xFF
        b = (b + a) & 0xFF
    return bytes((a, b))


def _crc24q_table() -> list[int]:
    tab = []
    for i in range(256):
        c = i << 16
        for _ in range(8):
            c <<= 1
            if c & 0x1000000:
                c ^= 0x1864CFB
        tab.append(c & 0xFFFFFF)
    return tab


_CRC24Q = _crc24q_table()


def crc24q(data: bytes) -> int:
    crc = 0
    for x in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ _CRC24Q[((crc >> 16) ^ x) & 0xFF]
    return crc


def _incomplete(final: bool) -> tuple[int, None]:
    """A frame not complete yet: wait for more bytes (step 0), or, at the end of input,
    give up on this start byte (step 1)."""
    return (1, None) if final else (0, None)


@dataclass(frozen=True, slots=True)
class StreamItem:
    kind: str  # "nmea" or "ubx"
    msg: Union[NMEAMessage, UBXMessage]
    raw: bytes
    t_rx_ns: int | None = None  # receive time of the frame's first byte (drivers.framing)


@dataclass
class StreamStats:
    accepted: Counter = field(default_factory=Counter)  # nmea, ubx, rtcm3, comment, ...
    rejected: Counter = field(default_factory=Counter)  # by kind
    garbage_bytes: int = 0


class GnssStreamParser:
    """Split a mixed byte stream into verified NMEA sentences and UBX frames (module doc)."""

    def __init__(self, strip_comments: bool = True) -> None:
        self.strip_comments = strip_comments
        self.stats = StreamStats()
        self._buf = bytearray()
        self._clock = ChunkClock()  # receive times of _buf's bytes
        self._at_line_start = True  # the byte before _buf[0] ended a line (or none yet)
        self._in_garbage = False

    def reset(self) -> None:
        self._buf.clear()
        self._clock.clear()
        self._at_line_start = True
        self._in_garbage = False

    # -- public -----------------------------------------------------------------------------
    def feed(self, data: bytes, t_rx_ns: int | None = None) -> list[StreamItem]:
        """Add bytes (received at ``t_rx_ns``); return the items they complete, each
        stamped with the receive time of its first byte. Never raises."""
        try:
            if t_rx_ns is not None:
                self._clock.append(len(data), t_rx_ns)
            self._buf += data
            return self._scan(final=False)
        except Exception:  # noqa: BLE001 - defensive: a parser bug must not kill the reader
            self.stats.rejected["internal"] += 1
            self.reset()
            return []

    def flush(self) -> list[StreamItem]:
        """End of input: the pending bytes are given a last chance (an NMEA sentence without
        its line end), the rest is counted as truncated."""
        try:
            out = self._scan(final=True)
        except Exception:  # noqa: BLE001
            self.stats.rejected["internal"] += 1
            out = []
        self.reset()
        return out

    # -- internals --------------------------------------------------------------------------
    def _skip(self, buf: bytearray, i: int, j: int) -> None:
        """Bytes i..j are between items: line ends and blanks are fine, the rest garbage."""
        if j > i:
            self._garbage(len(bytes(buf[i:j]).translate(None, b"\r\n \t")))

    def _garbage(self, n: int) -> None:
        if n <= 0:
            return
        self.stats.garbage_bytes += n
        if not self._in_garbage:
            self.stats.rejected["garbage"] += 1
            self._in_garbage = True

    def _reject(self, kind: str) -> None:
        self.stats.rejected[kind] += 1
        self._in_garbage = False

    def _accept(self, kind: str) -> None:
        self.stats.accepted[kind] += 1
        self._in_garbage = False

    def _scan(self, final: bool) -> list[StreamItem]:
        out: list[StreamItem] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            m = _CANDIDATE.search(buf, i)
            if m is None:
                self._skip(buf, i, n)
                i = n
                break
            j = m.start()
            self._skip(buf, i, j)
            line_start = (buf[j - 1] in (0x0A, 0x0D)) if j > 0 else self._at_line_start
            c = buf[j]
            if c in (0x24, 0x21):  # $ !
                step, item = self._nmea(buf, j, final)
            elif c == 0xB5:
                step, item = self._ubx(buf, j, final)
            elif c == 0xD3:
                step, item = self._rtcm3(buf, j, final)
            else:  # '#'
                step, item = self._comment(buf, j, final, line_start)
            if step == 0:  # incomplete: wait for more bytes
                i = j
                break
            if item is not None:
                t = self._clock.time_at(j)
                out.append(item if t is None else StreamItem(item.kind, item.msg, item.raw, t))
            i = j + step
        if i > 0:
            self._at_line_start = buf[i - 1] in (0x0A, 0x0D)
            del buf[:i]
            self._clock.consume(i)
        if final and buf:
            self._reject("truncated")
            buf.clear()
            self._clock.clear()
        return out

    def _nmea(self, buf: bytearray, j: int, final: bool) -> tuple[int, StreamItem | None]:
        n = len(buf)
        k = j + 1
        if k < n and buf[k] == 0x24 and buf[j] == 0x24:  # "$$GNGGA": drop the first '$'
            self.stats.accepted["doubled_start"] += 1
            return 1, None
        limit = min(n, j + MAX_NMEA_BYTES)
        while k < limit:
            x = buf[k]
            if x in (0x0D, 0x0A):
                break
            if x in (0x24, 0x21):  # the next sentence starts: this one was cut short
                self._reject("nmea_truncated")
                return k - j, None
            if x not in _PRINTABLE:
                self._reject("nmea_binary")  # a '$' in binary noise
                return 1, None
            k += 1
        else:
            if k >= j + MAX_NMEA_BYTES:
                self._reject("nmea_too_long")
                return 1, None
            if not final:
                return 0, None
        line = bytes(buf[j:k])
        step = k - j
        if len(line) < 6:
            self._reject("nmea_malformed")
            return step, None
        try:
            msg = parse_nmea_line(line + b"\r\n")
        except Exception:  # noqa: BLE001 - pynmeagps raises many types on garbage
            msg = None
            kind = "nmea_checksum" if b"*" in line else "nmea_malformed"
        else:
            kind = "nmea_malformed"
        if msg is None:
            self._reject(kind)
            return step, None
        if not checksum_ok(msg):
            self._reject("nmea_checksum")
            return step, None
        self._accept("nmea")
        return step, StreamItem("nmea", msg, line)

    def _ubx(self, buf: bytearray, j: int, final: bool) -> tuple[int, StreamItem | None]:
        n = len(buf)
        if n - j < 2:
            return _incomplete(final)
        if buf[j + 1] != 0x62:
            self._garbage(1)
            return 1, None
        if n - j < 6:
            return _incomplete(final)
        length = buf[j + 4] | (buf[j + 5] << 8)
        if length > MAX_UBX_PAYLOAD:
            self._reject("ubx_length")
            return 1, None
        total = 8 + length
        if n - j < total:
            return _incomplete(final)
        frame = bytes(buf[j:j + total])
        if ubx_checksum(frame[2:-2]) != frame[-2:]:
            self._reject("ubx_checksum")
            return 1, None
        try:
            msg = UBXReader.parse(frame, validate=VALCKSUM, msgmode=GET)
        except Exception:  # noqa: BLE001 - unknown message types, payload size mismatches
            msg = None
        if msg is None:
            self._reject("ubx_unparsed")
            return total, None
        self._accept("ubx")
        return total, StreamItem("ubx", msg, frame)

    def _rtcm3(self, buf: bytearray, j: int, final: bool) -> tuple[int, StreamItem | None]:
        n = len(buf)
        if n - j < 3:
            return _incomplete(final)
        if buf[j + 1] & 0xFC:
            self._garbage(1)
            return 1, None
        length = ((buf[j + 1] & 0x03) << 8) | buf[j + 2]
        total = 3 + length + 3
        if n - j < total:
            return _incomplete(final)
        frame = bytes(buf[j:j + total])
        if crc24q(frame[:-3]) != int.from_bytes(frame[-3:], "big"):
            self._garbage(1)  # 0xD3 is a common byte in binary data: not worth a count
            return 1, None
        self._accept("rtcm3")  # corrections for the receiver: not decoded
        return total, None

    def _comment(self, buf: bytearray, j: int, final: bool, line_start: bool) -> tuple[int, StreamItem | None]:
        if not (self.strip_comments and line_start):
            self._garbage(1)
            return 1, None
        n = len(buf)
        k = j + 1
        limit = min(n, j + MAX_COMMENT_BYTES)
        while k < limit and buf[k] not in (0x0A, 0x0D):
            if buf[k] not in _PRINTABLE:
                self._garbage(1)
                return 1, None
            k += 1
        if k >= limit and not final and k < j + MAX_COMMENT_BYTES:
            return 0, None
        if k >= j + MAX_COMMENT_BYTES:
            self._garbage(1)
            return 1, None
        self._accept("comment")
        return k - j, None


class GnssFixAssembler:
    """Dispatch a mixed stream: NMEA to ``NmeaFixAssembler``, UBX to ``UbxFixAssembler``.

    ``prefer_ubx``: a receiver that outputs both describes each epoch twice; once a UBX
    fix has been produced, NMEA fixes are dropped (counted ``stats.accepted
    ["nmea_fix_suppressed"]``) until ``reset()``. Set False to get every fix.
    """

    def __init__(self, prefer_ubx: bool = True) -> None:
        self.parser = GnssStreamParser()
        self.nmea = NmeaFixAssembler()
        self.ubx = UbxFixAssembler()
        self.prefer_ubx = prefer_ubx
        self._ubx_seen = False

    @property
    def stats(self) -> StreamStats:
        return self.parser.stats

    def reset(self) -> None:
        self.parser.reset()
        self.nmea.reset()
        self.ubx.reset()
        self._ubx_seen = False

    def feed_items(self, items: Iterable[StreamItem], t_rx_ns: int) -> list[GpsFix]:
        out: list[GpsFix] = []
        for it in items:
            t = it.t_rx_ns if it.t_rx_ns is not None else t_rx_ns
            try:
                if it.kind == "ubx":
                    fixes = self.ubx.feed(it.msg, t)
                else:
                    fixes = self.nmea.feed(it.msg, t)
            except Exception:  # noqa: BLE001 - odd content must never stop the stream
                self.parser.stats.rejected[f"{it.kind}_assembly"] += 1
                continue
            out.extend(self._filter(fixes))
        return out

    def _filter(self, fixes: list[GpsFix]) -> list[GpsFix]:
        kept = []
        for f in fixes:
            if f.source.startswith("ubx:"):
                self._ubx_seen = True
            elif self.prefer_ubx and self._ubx_seen:
                self.parser.stats.accepted["nmea_fix_suppressed"] += 1
                continue
            kept.append(f)
        return kept

    def feed_bytes(self, data: bytes, t_rx_ns: int) -> list[GpsFix]:
        """Bytes received at ``t_rx_ns`` in; completed fixes out. Never raises."""
        return self.feed_items(self.parser.feed(data, t_rx_ns), t_rx_ns)

    def flush(self, t_rx_ns: int = 0) -> list[GpsFix]:
        out = self.feed_items(self.parser.flush(), t_rx_ns)
        for fixes in (self.ubx.flush(), self.nmea.flush()):
            out.extend(self._filter(fixes))
        return out
