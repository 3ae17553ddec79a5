"""Baud-rate auto-detection (drivers.baud) and GpsSerialSource(baudrate="auto").

Simulated receiver over a REAL pty (os.openpty). A pty has no UART and ignores the baud
rate: bytes written to the master arrive at the slave whatever speed is set. So the
simulated receiver models the UART itself: it has a configured speed (``baud``), and
before writing each sentence its thread reads the slave's current termios speed
(``termios.tcgetattr(slave_fd)[4]`` / ``[5]``, the ispeed/ospeed that the reader under
test set through pyserial when it opened the port at a candidate rate). When both equal
the receiver's speed it writes a valid, checksummed NMEA sentence (or UBX frame);
otherwise it writes random bytes, which is what a UART sampling at the wrong rate
delivers (framing garbage). Switching the receiver's speed mid-stream (``set_baud``)
models a receiver reconfigured to another rate. Because the speed is checked before every
sentence, at most one valid sentence can slip out after the reader changes its rate,
which is why detection requires two.
"""

import os
import random
import termios
import threading
import time
import tty
from functools import reduce

import pytest
import serial

from drivers.baud import DEFAULT_CANDIDATES, detect_baud
from drivers.gps_serial import GpsSerialSource
from drivers.gps_stream import ubx_checksum

SPEED = {b: getattr(termios, f"B{b}") for b in (4800, 9600, 19200, 38400, 57600, 115200, 230400)}


def nmea(body: str) -> bytes:
    cs = reduce(lambda a, c: a ^ ord(c), body, 0)
    return f"${body}*{cs:02X}\r\n".encode()


def ubx_nav_pvt() -> bytes:
    body = bytes((0x01, 0x07, 92, 0)) + bytes(92)
    return b"\xb5\x62" + body + ubx_checksum(body)


class PtyReceiver:
    """A GNSS receiver at a fixed baud behind a pty (module doc)."""

    def __init__(self, baud: int, protocol: str = "nmea", seed: int = 1):
        self.baud = baud
        self.protocol = protocol
        self.rng = random.Random(seed)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.valid_written = 0
        self._k = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)

    def set_baud(self, baud: int) -> None:
        self.baud = baud

    def reader_speed_matches(self) -> bool:
        attrs = termios.tcgetattr(self.slave)
        return attrs[4] == attrs[5] == SPEED[self.baud]

    def _sentences(self):
        k = self._k
        self._k += 1
        s = (k // 10) % 60
        t = f"1200{s:02d}.{k % 10}0"
        lat = f"4807.{k % 1000:03d}0"
        if self.protocol == "ubx":
            return [ubx_nav_pvt()]
        return [nmea(f"GPRMC,{t},A,{lat},N,01131.000,E,0.5,90.0,010125,,,A"),
                nmea(f"GPGGA,{t},{lat},N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")]

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            pass  # nobody reads: the pty buffer is full, like a UART with no listener

    def _run(self):
        while not self._stop.is_set():
            for s in self._sentences():
                if self.reader_speed_matches():
                    self._write(s)
                    self.valid_written += 1
                else:
                    self._write(bytes(self.rng.randrange(256) for _ in range(len(s))))
                self._stop.wait(0.01)


@pytest.mark.parametrize("baud", [9600, 115200, 4800])
def test_detect_baud_over_a_real_pty(baud):
    with PtyReceiver(baud) as rx:
        t0 = time.monotonic()
        assert detect_baud(rx.path, per_baud_s=0.5) == baud
        # rates are tried in order and left as soon as one matches
        assert time.monotonic() - t0 < 0.5 * (DEFAULT_CANDIDATES.index(baud) + 1) + 0.5


def test_detect_baud_accepts_one_ubx_frame():
    with PtyReceiver(57600, protocol="ubx") as rx:
        assert detect_baud(rx.path, per_baud_s=0.5) == 57600


def test_detect_baud_gives_none_when_no_rate_matches():
    with PtyReceiver(19200) as rx:  # not a candidate: garbage at every tried rate
        t0 = time.monotonic()
        assert detect_baud(rx.path, candidates=(9600, 38400, 4800), per_baud_s=0.3) is None
        assert 0.85 < time.monotonic() - t0 < 2.0


def test_detect_baud_unopenable_port_raises_and_stop_abandons(tmp_path):
    with pytest.raises((serial.SerialException, OSError)):
        detect_baud(str(tmp_path / "absent"), per_baud_s=0.1)
    with PtyReceiver(230400) as rx:
        assert detect_baud(rx.path, per_baud_s=5.0, should_stop=lambda: True) is None


class FakeSerial:
    """open_serial stand-in: per-rate canned bytes, read once."""

    def __init__(self, data_by_baud, opened):
        self.data_by_baud, self.opened = data_by_baud, opened

    def __call__(self, path, baud, timeout=None):
        self.opened.append(baud)
        chunks = [self.data_by_baud.get(baud, b"")]

        class _Port:
            in_waiting = 0

            def read(self, n):
                time.sleep(0.001)
                return chunks.pop() if chunks else b""

            def reset_input_buffer(self):
                pass

            def close(self):
                pass
        return _Port()


def test_detect_baud_needs_two_valid_sentences_and_checks_checksums():
    good = nmea("GPGGA,120000.00,4807.0000,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    bad = good.replace(b"*", b"0*")  # content changed, checksum now wrong
    opened = []
    fake = FakeSerial({9600: good + b"\x00\xff" + bad * 3, 38400: good + good}, opened)
    assert detect_baud("/dev/fake", per_baud_s=0.05, open_serial=fake) == 38400
    assert opened == [9600, 38400]  # one good sentence at 9600 was not enough


def _wait(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_serial_source_auto_baud_detects_and_recovers_from_a_baud_switch():
    with PtyReceiver(57600) as rx:
        src = GpsSerialSource(rx.path, baudrate="auto", detect_per_baud_s=0.4,
                              redetect_after_s=1.0)
        fixes, stop = [], threading.Event()
        th = threading.Thread(target=src.run, args=(stop, fixes.append), daemon=True)
        th.start()
        try:
            assert _wait(lambda: len(fixes) >= 5), src.stats
            assert src.stats.baudrate == 57600 and src.stats.baud_detections == 1
            rx.set_baud(4800)  # the receiver is reconfigured: garbage at 57600 from now on
            n = len(fixes)
            assert _wait(lambda: src.stats.baudrate == 4800, timeout_s=15.0), src.stats
            assert _wait(lambda: len(fixes) >= n + 5), src.stats
            assert src.stats.redetects >= 1 and src.stats.baud_detections >= 2
            assert all(f.has_position for f in fixes)
        finally:
            stop.set()
            th.join(timeout=15)
        assert not th.is_alive()


def test_serial_source_auto_baud_without_a_matching_rate_retries():
    with PtyReceiver(19200) as rx:
        src = GpsSerialSource(rx.path, baudrate=0, baud_candidates=(9600, 38400),
                              detect_per_baud_s=0.2)
        fixes, stop = [], threading.Event()
        th = threading.Thread(target=src.run, args=(stop, fixes.append), daemon=True)
        th.start()
        try:
            assert _wait(lambda: src.stats.baud_detect_failures >= 2), src.stats
            assert fixes == [] and src.stats.opens == 0 and src.stats.open_failures >= 2
            rx.set_baud(38400)
            assert _wait(lambda: len(fixes) >= 3), src.stats
            assert src.stats.baudrate == 38400
        finally:
            stop.set()
            th.join(timeout=10)


def test_fixed_baud_is_validated():
    with pytest.raises(ValueError):
        GpsSerialSource("/dev/null", baudrate=-5)
    assert GpsSerialSource("/dev/null", baudrate="auto").auto_baud
    assert not GpsSerialSource("/dev/null").auto_baud
