"""A simulated NMEA GPS receiver writing to a real pseudo-terminal.

The real driver opens ``port_path`` (or the stable symlink ``link_path``) with pyserial.

Epochs fall on whole multiples of the measurement period in UTC (as real receivers
align them); the epoch at UTC ``u`` is measured at host time
``t0_ns + (u - utc_at_t0)``, and its sentences carry ``u``. So ``utc_at_t0`` sets where
the epochs fall between the IMU samples, not only the dates printed: on the real clock
(``time.monotonic_ns``, the default) it is the wall clock's now; on an injected
(simulated) clock it is ``SIM_UTC_AT_T0``, fixed, so that an accelerated run of a seed is
reproducible to the bit (``default_utc_at_t0``; docs/benchmarks.md, "Determinism").
Each epoch writes, in this order, GGA, GSA, GST, RMC, VTG (so VTG ends the cycle),
generated with pynmeagps.

Error model (per axis, NED): a first-order Gauss-Markov error (sigma 0.9 m north and
east, i.e. 1.27 m horizontal; 2.5 m down; time constant 45 s) plus white noise (0.3 m
horizontal, 0.5 m vertical). GST reports the total 1-sigma of that model. Velocity:
truth + white noise 0.07 m/s per axis; speed and course are derived from it.

Heights: the origin altitude is MSL; the geoid separation (height of the geoid above
the ellipsoid, GGA field 11) is a constant ``geoid_sep_m`` (default 25 m, about right for
Seoul), so ellipsoidal h = MSL + separation and GGA altitude = h - separation.
Geodetic conversion of the NED truth is exact WGS-84 through ECEF, by pymap3d
(``ned2geodetic``): an implementation independent of the estimator's ``fusion.geodesy``,
so a bug in the latter cannot cancel out against the truth (docs/architecture.md).
Latitude/longitude are written with 7 decimal places of minutes (pynmeagps high-precision
mode, ~0.2 mm), altitude with 3 decimals.

UART model (``baud``): a pty has no UART and ignores the baud rate, so the receiver
models one (the technique of ``tests/test_drivers_baud.py``). With ``baud`` set, before
writing each sentence the writer reads the slave's termios speeds (``tcgetattr`` ispeed
and ospeed: what the reader set when it opened the port) and writes the sentence only
when both equal ``baud``; otherwise it writes as many random bytes, which is what a UART
sampling at the wrong rate delivers (framing garbage). ``set_baud`` reconfigures the
receiver mid-stream (the ``gps_baud`` fault). ``baud=None`` (the default) models no UART:
every reader speed gets valid NMEA, as before. The garbage comes from its own random
stream, so the fix error sequence of a seed does not depend on it.
"""

from __future__ import annotations

import errno
import math
import os
import termios
import threading
import time
import tty
from dataclasses import dataclass
from datetime import date, datetime, timedelta, timezone
from datetime import time as dtime
from typing import Callable

import numpy as np
import pymap3d
from pynmeagps import GET, NMEAMessage

from drivers.sim.trajectory import Trajectory

NS_PER_S = 1_000_000_000
MS_PER_S = 1000
KNOT_M_S = 1852.0 / 3600.0
KMH_M_S = 1000.0 / 3600.0
GPS_RATE_MIN_HZ = 1.0
GPS_RATE_MAX_HZ = 10.0
WRITER_MAX_WAIT_S = 0.05  # the writer re-reads the (possibly simulated) clock this often

DEFAULT_GEOID_SEP_M = 25.0
GM_SIGMA_H_PER_AXIS_M = 0.9
GM_SIGMA_V_M = 2.5
GM_TAU_S = 45.0
WHITE_SIGMA_H_M = 0.3
WHITE_SIGMA_V_M = 0.5
VEL_NOISE_M_S = 0.07
SATS_MIN, SATS_MAX, SATS_START = 10, 14, 12
SAT_CHANGE_PROB_PER_EPOCH = 0.02
HDOP_AT_12_SATS = 0.95
HDOP_PER_SAT = 0.05  # fewer satellites, larger HDOP
VDOP_OVER_HDOP = 1.5
NO_FIX_DOP = 99.99
EPOCH_UTC = datetime(1970, 1, 1, tzinfo=timezone.utc)
DEFAULT_BAUD = 9600  # the NMEA 0183 rate: the simulated receiver's rate when the reader detects it
# The UTC at t0 of a simulated (injected) clock: fixed, within the WMM-2025 life span, and
# 37 ms past a whole second so that the epochs fall between the 5 ms ticks of the
# accelerated loops (benchmarks.tennis_court, benchmarks.soak), as a real receiver's do.
SIM_UTC_AT_T0 = datetime(2026, 1, 1, 0, 0, 0, 37_000, tzinfo=timezone.utc)


def ned_to_geodetic(
    n_m: float, e_m: float, d_m: float, lat0_deg: float, lon0_deg: float, h0_m: float
) -> tuple[float, float, float]:
    """(lat deg, lon deg, ellipsoidal h m) of a NED offset from (lat0, lon0, h0), WGS-84,
    by pymap3d."""
    lat, lon, h = pymap3d.ned2geodetic(n_m, e_m, d_m, lat0_deg, lon0_deg, h0_m)
    return float(lat), float(lon), float(h)


def matching_baud(reader_baud: int) -> int | None:
    """The receiver rate that a reader opening at ``reader_baud`` meets: that rate;
    ``DEFAULT_BAUD`` for 0 (the reader detects it); None (no UART model) for a rate that
    is not a standard termios speed."""
    baud = int(reader_baud) or DEFAULT_BAUD
    try:
        termios_speed(baud)
    except ValueError:
        return None
    return baud


def termios_speed(baud: int) -> int:
    """The termios speed constant of a standard rate (ValueError for any other)."""
    speed = getattr(termios, f"B{int(baud)}", None) if int(baud) > 0 else None
    if speed is None:
        raise ValueError(f"baud {baud!r} is not a standard termios rate")
    return speed


@dataclass(frozen=True, slots=True)
class SimFixTruth:
    """What the receiver model computed for one epoch (truth and the reported values)."""

    t_ns: int
    utc: datetime
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    reported_lat_deg: float | None
    reported_lon_deg: float | None
    reported_alt_msl_m: float | None
    has_fix: bool


def default_utc_at_t0(clock_ns: Callable[[], int]) -> datetime:
    """The UTC at t0 when none is given: the wall clock's now on the real monotonic clock
    (the demo: real time, the fixes' times are today's); ``SIM_UTC_AT_T0`` on any other
    (injected, simulated) clock. Reading the wall clock there made the epoch phase (where
    each GPS epoch falls among the IMU samples, ``utc_at_t0`` modulo the period) differ
    from run to run, so no two runs of one seed were the same."""
    return datetime.now(timezone.utc) if clock_ns is time.monotonic_ns else SIM_UTC_AT_T0


def _utc_us(t: datetime) -> int:
    if t.tzinfo is None:
        raise ValueError("utc_at_t0 must be timezone-aware")
    return (t - EPOCH_UTC) // timedelta(microseconds=1)


class SimGpsReceiver:
    """See the module docstring. Thread-safe fault hooks; ``start()``/``stop()``."""

    def __init__(
        self,
        trajectory: Trajectory,
        origin_lat_deg: float,
        origin_lon_deg: float,
        origin_alt_m: float,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        t0_ns: int | None = None,
        utc_at_t0: datetime | None = None,
        rate_hz: float = 5.0,
        seed: int = 0,
        talker: str = "GN",
        cold_start_s: float = 0.0,
        link_path: str | os.PathLike | None = None,
        geoid_sep_m: float = DEFAULT_GEOID_SEP_M,
        errors: bool = True,
        baud: int | None = None,
    ):
        if not GPS_RATE_MIN_HZ <= rate_hz <= GPS_RATE_MAX_HZ:
            raise ValueError(f"rate_hz must be in [{GPS_RATE_MIN_HZ}, {GPS_RATE_MAX_HZ}]")
        self.trajectory = trajectory
        self.origin = (float(origin_lat_deg), float(origin_lon_deg), float(origin_alt_m))
        self.clock_ns = clock_ns
        self.t0_ns = clock_ns() if t0_ns is None else int(t0_ns)
        self.utc_at_t0 = utc_at_t0 if utc_at_t0 is not None else default_utc_at_t0(clock_ns)
        self.period_ms = round(MS_PER_S / rate_hz)
        self.rate_hz = MS_PER_S / self.period_ms
        self.talker = talker
        self.cold_start_s = float(cold_start_s)
        self.link_path = os.fspath(link_path) if link_path is not None else None
        self.geoid_sep_m = float(geoid_sep_m)
        self.errors = errors
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 183]))
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._port_path: str | None = None
        self._frozen = False
        self._jump_ne_m = (0.0, 0.0)
        self._last_epoch: list[bytes] | None = None
        self._baud: int | None = None
        self._speed: int | None = None
        self.set_baud(baud)
        self._garble_rng = np.random.default_rng(np.random.SeedSequence([seed, 184]))
        self.epochs_written = 0
        self.bytes_dropped = 0
        self.sentences_garbled = 0  # written as garbage: the reader's speed was not ``baud``
        self.last_fix: SimFixTruth | None = None
        # Epoch schedule: UTC multiples of the period.
        self._u0_us = _utc_us(self.utc_at_t0)
        period_us = self.period_ms * 1000
        self._k_next = -(-self._u0_us // period_us)  # ceil
        # Error states.
        self._gm = np.zeros(3)
        self._gm_sigma = np.array([GM_SIGMA_H_PER_AXIS_M, GM_SIGMA_H_PER_AXIS_M, GM_SIGMA_V_M])
        self._white_sigma = np.array([WHITE_SIGMA_H_M, WHITE_SIGMA_H_M, WHITE_SIGMA_V_M])
        if errors:
            self._gm = self._rng.normal(0.0, 1.0, 3) * self._gm_sigma
        self._sats = SATS_START

    # -- port ---------------------------------------------------------------------------
    @property
    def port_path(self) -> str | None:
        with self._lock:
            return self._port_path

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._port_path = os.ttyname(slave)
        if self.link_path is not None:
            tmp = f"{self.link_path}.tmp{os.getpid()}"
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            os.symlink(self._port_path, tmp)
            os.replace(tmp, self.link_path)  # atomic: the link always names a live pty

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def start(self) -> None:
        with self._lock:
            if self._thread is not None:
                return
            self._open_pty()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-gps", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None:
            t.join(timeout=5.0)
        with self._lock:
            self._thread = None
            self._close_pty()
            self._unlink()

    def __enter__(self) -> "SimGpsReceiver":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- fault hooks --------------------------------------------------------------------
    def close_port(self) -> None:
        """Close both pty fds: the reader sees the device vanish (like a USB unplug), and
        remove ``link_path``, as udev removes a ``/dev/serial/by-id`` link on unplug.

        The link must go: the kernel frees the pty's number once the reader has closed
        it, and the next pty opened on the machine (another process's, e.g. a parallel
        test's simulated receiver) gets the same ``/dev/pts/N``. A link left naming it
        would hand the reader that other device's stream for as long as it lasts, which
        made an unplug look shorter than scheduled, or a replug later (issue 18)."""
        with self._lock:
            self._close_pty()
            self._port_path = None
            self._unlink()

    def _unlink(self) -> None:
        if self.link_path is not None:
            try:
                if os.path.islink(self.link_path):
                    os.unlink(self.link_path)
            except OSError:
                pass

    def reopen_port(self) -> str:
        """A new pty (replug); ``port_path`` and ``link_path`` name it. Returns the path."""
        with self._lock:
            self._close_pty()
            self._open_pty()
            return self._port_path

    def inject_bytes(self, data: bytes) -> None:
        with self._lock:
            self._write(bytes(data))

    def set_frozen(self, flag: bool) -> None:
        with self._lock:
            self._frozen = bool(flag)

    def set_jump_m(self, north_m: float, east_m: float) -> None:
        with self._lock:
            self._jump_ne_m = (float(north_m), float(east_m))

    @property
    def baud(self) -> int | None:
        """The receiver's UART rate (None: no UART model)."""
        return self._baud

    def set_baud(self, baud: int | None) -> None:
        """Reconfigure the receiver's UART to ``baud`` (None: no UART model)."""
        speed = None if baud is None else termios_speed(baud)
        with self._lock:
            self._baud = None if baud is None else int(baud)
            self._speed = speed

    def reader_speed_matches(self) -> bool:
        """Whether the reader's termios speeds equal the receiver's rate (module doc).
        True without a UART model or without a port (a write then drops anyway)."""
        if self._speed is None or self._slave is None:
            return True
        try:
            attrs = termios.tcgetattr(self._slave)
        except termios.error:
            return True
        return attrs[4] == attrs[5] == self._speed

    # -- writer -------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        if self._master is None:
            self.bytes_dropped += len(data)
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                self.bytes_dropped += len(view)  # nobody reads: drop, never block
                return
            except OSError as exc:
                if exc.errno not in (errno.EIO, errno.EBADF):
                    raise
                self.bytes_dropped += len(view)
                return
            view = view[n:]

    def epoch_time_ns(self, k: int) -> tuple[int, datetime]:
        """Host time and UTC of the epoch with UTC index k (UTC = k periods since 1970)."""
        u_us = k * self.period_ms * 1000
        t_ns = self.t0_ns + (u_us - self._u0_us) * 1000
        return t_ns, EPOCH_UTC + timedelta(microseconds=u_us)

    def _run(self) -> None:
        while not self._stop.is_set():
            t_ns, utc = self.epoch_time_ns(self._k_next)
            now = self.clock_ns()
            if now < t_ns:
                self._stop.wait(min(WRITER_MAX_WAIT_S, (t_ns - now) / NS_PER_S))
                continue
            self._k_next += 1
            with self._lock:
                if self._frozen and self._last_epoch is not None:
                    sentences = self._last_epoch
                else:
                    sentences = self.epoch_sentences(t_ns, utc)
                    self._last_epoch = sentences
                for sentence in sentences:  # the UART check comes before every sentence
                    if self.reader_speed_matches():
                        self._write(sentence)
                    else:
                        self.sentences_garbled += 1
                        self._write(self._garble_rng.integers(0, 256, len(sentence), dtype=np.uint8).tobytes())
                self.epochs_written += 1

    # -- sentence generation ------------------------------------------------------------
    def truth_geodetic(self, t_ns: int) -> tuple[float, float, float]:
        """True (lat deg, lon deg, alt MSL m) at host time ``t_ns``."""
        st = self.trajectory.state((t_ns - self.t0_ns) / NS_PER_S)
        lat0, lon0, alt0 = self.origin
        n, e, d = (float(x) for x in st.pos_ned_m)
        lat, lon, h = ned_to_geodetic(n, e, d, lat0, lon0, alt0 + self.geoid_sep_m)
        return lat, lon, h - self.geoid_sep_m

    def _step_errors(self) -> np.ndarray:
        if not self.errors:
            return np.zeros(3)
        phi = math.exp(-self.period_ms / MS_PER_S / GM_TAU_S)
        self._gm = phi * self._gm + math.sqrt(1.0 - phi * phi) * self._gm_sigma * self._rng.normal(0.0, 1.0, 3)
        return self._gm + self._white_sigma * self._rng.normal(0.0, 1.0, 3)

    def _step_sats(self) -> int:
        if self.errors and self._rng.random() < SAT_CHANGE_PROB_PER_EPOCH:
            self._sats = int(min(SATS_MAX, max(SATS_MIN, self._sats + self._rng.choice((-1, 1)))))
        return self._sats

    def epoch_bytes(self, t_ns: int, utc: datetime) -> bytes:
        """The sentences of the epoch measured at ``t_ns`` (advances the error model)."""
        return b"".join(self.epoch_sentences(t_ns, utc))

    def epoch_sentences(self, t_ns: int, utc: datetime) -> list[bytes]:
        """``epoch_bytes`` as one bytes object per sentence, in the order written."""
        st = self.trajectory.state((t_ns - self.t0_ns) / NS_PER_S)
        lat0, lon0, alt0 = self.origin
        err = self._step_errors()
        vel = np.asarray(st.vel_ned_m_s, dtype=float)
        if self.errors:
            vel = vel + self._rng.normal(0.0, VEL_NOISE_M_S, 3)
        sats = self._step_sats()
        jn, je = self._jump_ne_m
        n, e, d = (float(x) for x in st.pos_ned_m)
        h0 = alt0 + self.geoid_sep_m
        lat_t, lon_t, h_t = ned_to_geodetic(n, e, d, lat0, lon0, h0)
        lat, lon, h = ned_to_geodetic(n + err[0] + jn, e + err[1] + je, d + err[2], lat0, lon0, h0)
        alt_msl = h - self.geoid_sep_m
        has_fix = (t_ns - self.t0_ns) / NS_PER_S >= self.cold_start_s
        tod = dtime(utc.hour, utc.minute, utc.second, utc.microsecond)
        day: date = utc.date()
        tk = self.talker
        speed = math.hypot(vel[0], vel[1])
        course = math.degrees(math.atan2(vel[1], vel[0])) % 360.0
        hdop = HDOP_AT_12_SATS + HDOP_PER_SAT * (12 - sats)
        vdop = VDOP_OVER_HDOP * hdop
        pdop = math.hypot(hdop, vdop)
        sig = np.sqrt(self._gm_sigma**2 + self._white_sigma**2) if self.errors else np.full(3, 0.01)
        msgs: list[NMEAMessage] = []
        if has_fix:
            msgs.append(NMEAMessage(
                tk, "GGA", GET, hpnmeamode=True, time=tod, lat=lat, lon=lon, quality=1,
                numSV=sats, HDOP=f"{hdop:.2f}", alt=f"{alt_msl:.3f}", altUnit="M",
                sep=f"{self.geoid_sep_m:.1f}", sepUnit="M", diffAge="", diffStation=""))
            svids = {f"svid_{i + 1:02d}": (i * 3 + 2) for i in range(min(sats, 12))}
            svids.update({f"svid_{i + 1:02d}": "" for i in range(min(sats, 12), 12)})
            msgs.append(NMEAMessage(
                tk, "GSA", GET, opMode="A", navMode=3, **svids, PDOP=f"{pdop:.2f}",
                HDOP=f"{hdop:.2f}", VDOP=f"{vdop:.2f}", systemId=1))
            msgs.append(NMEAMessage(
                tk, "GST", GET, time=tod, rangeRms=f"{float(np.mean(sig)):.1f}",
                stdMajor=f"{sig[0]:.2f}", stdMinor=f"{sig[1]:.2f}", orient="0.0",
                stdLat=f"{sig[0]:.2f}", stdLong=f"{sig[1]:.2f}", stdAlt=f"{sig[2]:.2f}"))
            msgs.append(NMEAMessage(
                tk, "RMC", GET, hpnmeamode=True, time=tod, status="A", lat=lat, lon=lon,
                spd=f"{speed / KNOT_M_S:.3f}", cog=f"{course:.2f}", date=day, mv="", mvEW="",
                posMode="A", navStatus="V"))
            msgs.append(NMEAMessage(
                tk, "VTG", GET, cogt=f"{course:.2f}", cogtUnit="T", cogm="", cogmUnit="M",
                sogn=f"{speed / KNOT_M_S:.3f}", sognUnit="N", sogk=f"{speed / KMH_M_S:.3f}",
                sogkUnit="K", posMode="A"))
        else:  # no fix yet: empty fields, written as raw payloads (as receivers print them)
            hhmmss = f"{utc:%H%M%S}.{utc.microsecond // 10_000:02d}"
            dop = f"{NO_FIX_DOP:.2f}"
            raw = [
                ("GGA", [hhmmss, "", "", "", "", "0", "00", dop, "", "", "", "", "", ""]),
                ("GSA", ["A", "1"] + [""] * 12 + [dop, dop, dop, "1"]),
                ("GST", [hhmmss, "", "", "", "", "", "", ""]),
                ("RMC", [hhmmss, "V", "", "", "", "", "", "", f"{utc:%d%m%y}", "", "", "N", "V"]),
                ("VTG", ["", "", "", "", "", "", "", "", "N"]),
            ]
            msgs.extend(NMEAMessage(tk, mid, GET, payload=payload) for mid, payload in raw)
        self.last_fix = SimFixTruth(
            t_ns=t_ns, utc=utc, lat_deg=lat_t, lon_deg=lon_t, alt_msl_m=h_t - self.geoid_sep_m,
            reported_lat_deg=lat if has_fix else None, reported_lon_deg=lon if has_fix else None,
            reported_alt_msl_m=alt_msl if has_fix else None, has_fix=has_fix)
        return [m.serialize() for m in msgs]
