"""One line framer and one timestamp rule for every byte-stream source.

The rule: a line (an NMEA sentence, a gpsd JSON report) or a binary frame (UBX, in
``drivers.gps_stream``) is stamped with the host monotonic receive time of the read that
brought its FIRST byte: the closest host event to the receiver's output of it (transmission
time over a slow UART and the reader's own wake-up are then not added to it). Reads return
as soon as one byte is available, so the first byte of a burst is stamped when it arrives.

``ChunkClock`` keeps that rule for a buffer of pending bytes (a frame parser that looks
at arbitrary offsets); ``LineFramer`` is the line splitter of the serial line reader and
of the gpsd client (ends: LF, CR or CRLF; an over-long line is dropped and counted).
"""

from __future__ import annotations

import bisect


class ChunkClock:
    """Receive times of the bytes of a buffer that grows at its end and is consumed at its
    start: ``append(n, t)`` when ``n`` bytes arrived at ``t``; ``time_at(i)`` is the
    receive time of byte ``i``; ``consume(n)`` when the first ``n`` bytes are gone."""

    def __init__(self) -> None:
        self._starts: list[int] = []  # buffer offset where each pending read's bytes begin
        self._times: list[int] = []
        self._size = 0

    def clear(self) -> None:
        self._starts.clear()
        self._times.clear()
        self._size = 0

    def append(self, n: int, t_rx_ns: int) -> None:
        if n <= 0:
            return
        self._starts.append(self._size)
        self._times.append(t_rx_ns)
        self._size += n

    def time_at(self, i: int) -> int | None:
        if not self._starts:
            return None
        k = bisect.bisect_right(self._starts, i) - 1
        return self._times[max(k, 0)]

    def consume(self, n: int) -> None:
        if n <= 0:
            return
        if n >= self._size:
            self.clear()
            return
        k = bisect.bisect_right(self._starts, n) - 1  # the read holding the new first byte
        self._starts = [0] + [s - n for s in self._starts[k + 1:]]
        self._times = self._times[k:]
        self._size -= n


class LineFramer:
    """Bytes in, ``(line, t_first_byte_ns)`` out (line ends included); see module doc."""

    def __init__(self, max_line_bytes: int, cr_ends_line: bool = True) -> None:
        self.max_line_bytes = max_line_bytes
        self.cr_ends_line = cr_ends_line  # NMEA: CR, LF or CRLF; gpsd JSON: LF
        self.overlong = 0  # lines dropped for exceeding max_line_bytes
        self._buf = bytearray()
        self._t0: int | None = None

    def reset(self) -> None:
        self._buf.clear()
        self._t0 = None

    def feed(self, data: bytes, t_rx_ns: int) -> list[tuple[bytes, int]]:
        out: list[tuple[bytes, int]] = []
        ends = (b"\n", b"\r") if self.cr_ends_line else (b"\n",)
        for piece in data.splitlines(keepends=True):
            if self._t0 is None:
                self._t0 = t_rx_ns
            self._buf += piece
            if self._buf.endswith(ends):
                out.append((bytes(self._buf), self._t0))
                self.reset()
            elif len(self._buf) > self.max_line_bytes:
                self.reset()
                self.overlong += 1
        return out
