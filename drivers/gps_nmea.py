"""NMEA 0183 epoch assembly: parsed sentences in, one ``GpsFix`` per receiver epoch out.

Pure code: no I/O, no clock (the caller passes the host receive time of each sentence).

Epochs. The sentences of one navigation epoch share one UTC time of day; sentences
without a time (GSA, VTG, GSV) belong to the epoch in progress. A fix is emitted at the
end of its epoch without waiting for the next one: after the first complete cycle the
assembler learns the cycle's last sentence type (the "cycle ender", as gpsd does) and
emits when it arrives; until then, or when the ender goes missing, it emits when the time
changes. Unknown sentence types (GSV, GBS, TXT, proprietary) take part in the cycle
learning but carry no data. Multi-part GSV ends the cycle only on its last part.

A wrongly learned ender (e.g. a GLL that starts the cycle, learned from an epoch whose
GGA was corrupted) would cut every later epoch short. So a new sentence type that arrives
with the time of the epoch just emitted is never dropped: the ender is forgotten (learned
again when the time next changes), the epoch is reopened and collects the rest of its
sentences, and when it ends it is emitted a second time only if its position differs from
(or was missing in) the fix already emitted for it.

Mapping of GGA quality to ``GpsFixType`` (MAVLink GPS_FIX_TYPE):
  0 invalid -> NO_FIX; 1 GPS and 3 PPS -> FIX_3D if an altitude is given, else FIX_2D
  (and any 3D-class type without an altitude, e.g. DGPS, is lowered to FIX_2D by the
  drivers' plausibility gate, ``drivers.plausible``, on the way out);
  2 DGPS -> DGPS; 4 RTK fixed -> RTK_FIXED; 5 RTK float -> RTK_FLOAT;
  6 dead reckoning, 7 manual input, 8 simulator -> NO_FIX (a position the receiver did not
  measure is not vouched for; lat/lon are still reported, ``has_position`` is False).
  A GSA navigation mode of 2 lowers a 3D fix to FIX_2D, a mode of 1 lowers any fix to
  NO_FIX. Without GGA, RMC status A gives FIX_2D (RMC has no altitude), or per its mode
  indicator (D -> DGPS, R -> RTK_FIXED, F -> RTK_FLOAT, E/N -> NO_FIX).
  Without GGA, a GNS sentence comes first: its mode indicator has one character per
  constellation (GPS, GLONASS, Galileo, BeiDou, ...; N = no fix there); the best one counts
  (R > F > D > A/P; A/P give FIX_3D with an altitude, else FIX_2D; all N/E/M/S -> NO_FIX).
  Without GGA, GNS and RMC, GLL gives the position: status A with mode A/D/P/R/F (or no
  mode, NMEA < 2.3) -> FIX_2D/DGPS/RTK per the RMC table; status V or mode N/E -> NO_FIX.
  Position precedence: GGA, GNS, RMC, GLL (the first that is valid and has lat/lon).

Other fields: altitude is MSL (GGA, else GNS), ``geoid_sep_m`` the GGA/GNS separation; speed and course
from RMC, else VTG; ``vel_ned_m_s = (speed cos course, speed sin course, None)``;
``h_acc_m = hypot(GST stdLat, stdLong)``, ``v_acc_m = GST stdAlt``; HDOP from GGA (else
GSA), VDOP from GSA; date from RMC or ZDA (the latest seen, with a midnight roll-over);
``time_utc`` is None until a date has been seen. ``t_mono_ns`` is the receive time of
the epoch's first sentence. Sentences whose checksum does not verify are never used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import date, datetime, time, timedelta, timezone

from pynmeagps import NMEAMessage, NMEAReader, VALCKSUM
from pynmeagps.nmeahelpers import generate_checksum

from drivers.samples import GpsFix, GpsFixType

KNOT_M_S = 1852.0 / 3600.0
KMH_M_S = 1000.0 / 3600.0
SECONDS_PER_DAY = 86_400
MIDNIGHT_ROLLOVER_S = SECONDS_PER_DAY / 2  # a time of day this much earlier is the next day
ENDER_MISS_LIMIT = 2  # forget a learned ender after this many epochs ended without it

GGA_QUALITY_FIX: dict[int, GpsFixType] = {
    0: GpsFixType.NO_FIX,
    1: GpsFixType.FIX_3D,
    2: GpsFixType.DGPS,
    3: GpsFixType.FIX_3D,
    4: GpsFixType.RTK_FIXED,
    5: GpsFixType.RTK_FLOAT,
    6: GpsFixType.NO_FIX,
    7: GpsFixType.NO_FIX,
    8: GpsFixType.NO_FIX,
}
RMC_MODE_FIX: dict[str, GpsFixType] = {
    "A": GpsFixType.FIX_2D,
    "D": GpsFixType.DGPS,
    "R": GpsFixType.RTK_FIXED,
    "F": GpsFixType.RTK_FLOAT,
    "P": GpsFixType.FIX_2D,
    "E": GpsFixType.NO_FIX,
    "N": GpsFixType.NO_FIX,
    "M": GpsFixType.NO_FIX,
    "S": GpsFixType.NO_FIX,
}
GNS_MODE_RANK = {"R": 4, "F": 3, "D": 2, "A": 1, "P": 1}  # best constellation mode wins


def _num(v) -> float | None:
    if isinstance(v, bool) or v is None or v == "":
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _int(v) -> int | None:
    x = _num(v)
    return None if x is None else int(x)


def checksum_ok(msg: NMEAMessage) -> bool:
    """True when the sentence's transmitted checksum matches its content."""
    cs = getattr(msg, "checksum", None)
    if not cs:
        return False
    try:
        return cs.upper() == generate_checksum(msg.talker, msg.msgID, msg.payload)
    except Exception:  # noqa: BLE001 - anything odd in a message means "not verified"
        return False


def parse_nmea_line(line: bytes) -> NMEAMessage | None:
    """Parse one sentence (with or without CRLF), checksum verified. Raises on garbage
    (any exception type pynmeagps or decoding may raise); returns None when pynmeagps
    cannot make sense of it."""
    return NMEAReader.parse(line, validate=VALCKSUM)


@dataclass
class AssemblerStats:
    sentences: int = 0
    rejected: int = 0  # bad checksum, unusable sentence
    fixes: int = 0


@dataclass
class _Epoch:
    tod: time | None
    first_rx_ns: int
    types: list[str] = field(default_factory=list)
    emitted: bool = False
    talker: str = ""
    gga: NMEAMessage | None = None
    rmc: NMEAMessage | None = None
    gsa: NMEAMessage | None = None
    gst: NMEAMessage | None = None
    vtg: NMEAMessage | None = None
    zda: NMEAMessage | None = None
    gns: NMEAMessage | None = None
    gll: NMEAMessage | None = None
    emitted_fix: bool = False  # a fix was emitted for this epoch
    emitted_pos: tuple[float, float] | None = None  # its position, if any
    reopened: bool = False  # emitted once, then reopened by a late sentence


def _cycle_key(msg: NMEAMessage) -> str | None:
    """Sentence key for cycle learning; None for a GSV part that is not the last."""
    mid = msg.msgID
    if mid == "GSV":
        num, total = _int(getattr(msg, "msgNum", None)), _int(getattr(msg, "numMsg", None))
        if num is not None and total is not None and num < total:
            return None
    return mid


def _rmc_gll_fix(msg: NMEAMessage) -> GpsFixType:
    """RMC or GLL: status A is a fix, graded by the mode indicator (NMEA 2.3+)."""
    if getattr(msg, "status", "") != "A":
        return GpsFixType.NO_FIX
    return RMC_MODE_FIX.get(getattr(msg, "posMode", "") or "", GpsFixType.FIX_2D)


def _gns_fix(msg: NMEAMessage) -> GpsFixType:
    """GNS: one mode character per constellation; the best one counts (module doc)."""
    mode = str(getattr(msg, "posMode", "") or "").upper()
    best = max((GNS_MODE_RANK.get(c, 0) for c in mode), default=0)
    return {4: GpsFixType.RTK_FIXED, 3: GpsFixType.RTK_FLOAT, 2: GpsFixType.DGPS,
            1: GpsFixType.FIX_3D}.get(best, GpsFixType.NO_FIX)


class NmeaFixAssembler:
    """Feed parsed sentences in receive order; get ``GpsFix`` objects out (module doc)."""

    def __init__(self) -> None:
        self.stats = AssemblerStats()
        self.cycle_ender: str | None = None
        self._epoch: _Epoch | None = None
        self._orphans: list[tuple[NMEAMessage, int]] = []  # timeless, before a timed one
        self._epochs_seen = 0
        self._ender_misses = 0
        self._date: date | None = None
        self._last_tod_s: float | None = None

    def reset(self) -> None:
        """Drop the epoch in progress (e.g. after the port was lost); keep what was learned."""
        self._epoch = None
        self._orphans.clear()

    def feed(self, msg: NMEAMessage, t_rx_ns: int) -> list[GpsFix]:
        """Add one sentence; return the fixes it completes (usually none or one)."""
        out: list[GpsFix] = []
        self.stats.sentences += 1
        if not checksum_ok(msg):
            self.stats.rejected += 1
            return out
        tod = getattr(msg, "time", None)
        if not isinstance(tod, time):
            tod = None
        e = self._epoch
        key = _cycle_key(msg)
        if tod is not None and e is not None and e.emitted and tod == e.tod:
            if key is not None and key not in e.types:
                # A late sentence of the epoch just emitted: the ender was wrong (module
                # doc). Forget it and reopen the epoch rather than drop the data.
                self.cycle_ender = None
                self._ender_misses = 0
                e.emitted = False
                e.reopened = True
                self._apply(e, msg)
                return out
            # Otherwise the receiver repeats a whole epoch (a frozen output): a new epoch.
        if tod is not None:
            if e is None or e.emitted or e.tod is None or tod != e.tod:
                if e is not None and not e.emitted:
                    out.extend(self._emit(e))
                if e is not None:
                    self._learn(e)
                first_rx = min([t for _, t in self._orphans] + [t_rx_ns])
                e = self._epoch = _Epoch(tod=tod, first_rx_ns=first_rx)
                self._epochs_seen += 1
                for om, _ in self._orphans:
                    self._apply(e, om)
                self._orphans.clear()
        elif e is None or e.emitted:
            self._orphans.append((msg, t_rx_ns))
            return out
        self._apply(e, msg)
        if key is not None and self.cycle_ender is not None and key == self.cycle_ender:
            out.extend(self._emit(e))
        return out

    def flush(self) -> list[GpsFix]:
        """Emit the epoch in progress (end of input)."""
        e = self._epoch
        if e is None or e.emitted:
            return []
        return self._emit(e)

    # -- internals ------------------------------------------------------------------------
    def _learn(self, e: _Epoch) -> None:
        """Learn the cycle ender from a finished epoch (not the first: it may be partial)."""
        last = e.types[-1] if e.types else None
        if self.cycle_ender is None:
            if self._epochs_seen >= 2 and last is not None:
                self.cycle_ender = last
            return
        if self.cycle_ender in e.types:
            self._ender_misses = 0
        else:
            self._ender_misses += 1
            if self._ender_misses >= ENDER_MISS_LIMIT:
                self.cycle_ender = last  # the receiver's output changed: relearn
                self._ender_misses = 0

    def _apply(self, e: _Epoch, msg: NMEAMessage) -> None:
        key = _cycle_key(msg)
        if key is not None:
            e.types.append(key)
        mid = msg.msgID
        if not e.talker:
            e.talker = msg.talker
        if mid == "GGA":
            e.gga, e.talker = msg, msg.talker
        elif mid == "RMC":
            e.rmc = msg
        elif mid == "GSA":
            e.gsa = msg  # several per epoch on multi-GNSS receivers: DOPs are the same
        elif mid == "GST":
            e.gst = msg
        elif mid == "VTG":
            e.vtg = msg
        elif mid == "ZDA":
            e.zda = msg
        elif mid == "GNS":
            e.gns = msg
        elif mid == "GLL":
            e.gll = msg

    def _epoch_date(self, e: _Epoch) -> date | None:
        d = None
        if e.rmc is not None and isinstance(getattr(e.rmc, "date", None), date):
            d = e.rmc.date
        elif e.zda is not None:
            y, m, dd = (_int(getattr(e.zda, a, None)) for a in ("year", "month", "day"))
            if y and m and dd:
                try:
                    d = date(y, m, dd)
                except ValueError:
                    d = None
        tod_s = None
        if e.tod is not None:
            tod_s = e.tod.hour * 3600 + e.tod.minute * 60 + e.tod.second + e.tod.microsecond * 1e-6
        if d is not None:
            self._date = d
        elif self._date is not None and tod_s is not None and self._last_tod_s is not None:
            if tod_s < self._last_tod_s - MIDNIGHT_ROLLOVER_S:
                self._date = self._date + timedelta(days=1)
        if tod_s is not None:
            self._last_tod_s = tod_s
        return self._date

    def _emit(self, e: _Epoch) -> list[GpsFix]:
        e.emitted = True
        fix = self._build(e)
        if fix is None:
            return []
        pos = (fix.lat_deg, fix.lon_deg) if fix.lat_deg is not None else None
        if e.reopened:
            e.reopened = False
            if e.emitted_fix and (pos is None or pos == e.emitted_pos):
                return []  # the amended epoch adds no position: nothing new to say
        e.emitted_fix, e.emitted_pos = True, pos
        self.stats.fixes += 1
        return [fix]

    def _build(self, e: _Epoch) -> GpsFix | None:
        gga, rmc, gsa, gst, vtg = e.gga, e.rmc, e.gsa, e.gst, e.vtg
        gns, gll = e.gns, e.gll
        if gga is None and rmc is None and gns is None and gll is None:
            return None  # nothing that says where or whether there is a fix
        lat = lon = alt = sep = None
        sats = None
        hdop = vdop = None
        talker = e.talker  # the talker of the sentence the position comes from, once known
        if gga is not None:
            talker = gga.talker
            quality = _int(getattr(gga, "quality", None))
            fix_type = GGA_QUALITY_FIX.get(quality, GpsFixType.NO_FIX) if quality is not None else GpsFixType.NO_FIX
            lat, lon = _num(getattr(gga, "lat", None)), _num(getattr(gga, "lon", None))
            alt, sep = _num(getattr(gga, "alt", None)), _num(getattr(gga, "sep", None))
            sats = _int(getattr(gga, "numSV", None))
            hdop = _num(getattr(gga, "HDOP", None))
            if fix_type == GpsFixType.FIX_3D and alt is None:
                fix_type = GpsFixType.FIX_2D
        else:
            fix_type = GpsFixType.NO_FIX
            if gns is not None:  # satellites and HDOP are meaningful without a fix too
                sats, hdop = _int(getattr(gns, "numSV", None)), _num(getattr(gns, "HDOP", None))
            for msg, kind in ((gns, "GNS"), (rmc, "RMC"), (gll, "GLL")):
                if msg is None:
                    continue
                ft = _gns_fix(msg) if kind == "GNS" else _rmc_gll_fix(msg)
                mlat, mlon = _num(getattr(msg, "lat", None)), _num(getattr(msg, "lon", None))
                if ft != GpsFixType.NO_FIX and mlat is not None and mlon is not None:
                    fix_type, lat, lon = ft, mlat, mlon
                    talker = msg.talker
                    if kind == "GNS":
                        alt, sep = _num(getattr(msg, "alt", None)), _num(getattr(msg, "sep", None))
                        if fix_type == GpsFixType.FIX_3D and alt is None:
                            fix_type = GpsFixType.FIX_2D
                    break
        if lat is None and rmc is not None and getattr(rmc, "status", "") == "A":
            lat, lon = _num(getattr(rmc, "lat", None)), _num(getattr(rmc, "lon", None))
        if lat is None or lon is None:
            lat = lon = None
            fix_type = min(fix_type, GpsFixType.NO_FIX)
        if gsa is not None:
            nav_mode = _int(getattr(gsa, "navMode", None))
            if nav_mode == 1:
                fix_type = GpsFixType.NO_FIX
            elif nav_mode == 2 and fix_type == GpsFixType.FIX_3D:
                fix_type = GpsFixType.FIX_2D
            if hdop is None:
                hdop = _num(getattr(gsa, "HDOP", None))
            vdop = _num(getattr(gsa, "VDOP", None))
        speed = course = None
        if rmc is not None:
            knots = _num(getattr(rmc, "spd", None))
            speed = None if knots is None else knots * KNOT_M_S
            course = _num(getattr(rmc, "cog", None))
        if vtg is not None:
            if speed is None:
                kmh, knots = _num(getattr(vtg, "sogk", None)), _num(getattr(vtg, "sogn", None))
                speed = kmh * KMH_M_S if kmh is not None else (None if knots is None else knots * KNOT_M_S)
            if course is None:
                course = _num(getattr(vtg, "cogt", None))
        if course is not None:
            course = course % 360.0
        vel = None
        if speed is not None and course is not None:
            c = math.radians(course)
            vel = (speed * math.cos(c), speed * math.sin(c), None)
        elif speed is not None and speed == 0.0:
            vel = (0.0, 0.0, None)
        h_acc = v_acc = None
        if gst is not None:
            s_lat, s_lon = _num(getattr(gst, "stdLat", None)), _num(getattr(gst, "stdLong", None))
            if s_lat is not None and s_lon is not None:
                h_acc = math.hypot(s_lat, s_lon)
            v_acc = _num(getattr(gst, "stdAlt", None))
        d = self._epoch_date(e)
        time_utc = None
        if d is not None and e.tod is not None:
            time_utc = datetime.combine(d, e.tod.replace(tzinfo=None), tzinfo=timezone.utc)
        return GpsFix(
            t_mono_ns=e.first_rx_ns,
            time_utc=time_utc,
            fix_type=GpsFixType(fix_type),
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            geoid_sep_m=sep,
            vel_ned_m_s=vel,
            speed_m_s=speed,
            course_deg=course,
            satellites=sats,
            hdop=hdop,
            vdop=vdop,
            h_acc_m=h_acc,
            v_acc_m=v_acc,
            s_acc_m_s=None,
            # not an echo sounder's "SD" that happened to start the epoch
            source=f"nmea:{talker}",
        )
