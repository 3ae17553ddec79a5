"""u-blox UBX navigation messages -> ``GpsFix``; UBX configuration message builders.

Pure code: no I/O, no clock. Messages are pyubx2 ``UBXMessage`` objects (parsed in GET
mode, i.e. receiver output); the caller passes the host receive time of each.

Fix sources
  * NAV-PVT (M8 and later): one self-contained message per epoch; a fix is emitted as
    soon as it arrives. HNR-PVT (M8L/M8U high-rate fused output) likewise, as its own
    fixes (source ``ubx:HNR-PVT``), in between the NAV-PVT ones. Other navigation messages of the same epoch (same iTOW) are then
    only used for the week/leap-second state, never for a second fix.
  * Older receivers (Antaris 4, u-blox 5/6/7, timing firmware): NAV-SOL, NAV-POSLLH,
    NAV-VELNED, NAV-DOP, NAV-TIMEUTC, NAV-STATUS, NAV-TIMEGPS grouped by iTOW. The epoch
    is emitted when a message with another iTOW arrives, on NAV-EOE, or on ``flush()``.
    Without NAV-POSLLH the position comes from NAV-SOL's ECEF (WGS-84), and then the MSL
    altitude is unknown (None): the receiver's geoid model is not in NAV-SOL.

Fix type (MAVLink GPS_FIX_TYPE) from u-blox gpsFix + flags:
  gnssFixOK clear -> NO_FIX; 0 no fix, 1 dead reckoning only, 5 time only -> NO_FIX;
  2 -> FIX_2D; 3 and 4 (GNSS + dead reckoning) -> FIX_3D; a 3D fix with diffSoln ->
  DGPS; carrSoln 1 -> RTK_FLOAT, 2 -> RTK_FIXED (NAV-PVT only).
  With gpsFix 0 (or NAV-PVT invalidLlh) lat/lon/alt are None: the receiver outputs zeros.

Time: NAV-PVT's UTC fields when validDate and validTime; otherwise (and for old epochs
without a valid NAV-TIMEUTC) GPS week + iTOW (+ fTOW) minus leap seconds. The week comes
from NAV-TIMEGPS (weekValid) or NAV-SOL (wknSet); the leap seconds from NAV-TIMEGPS when
leapSValid (the receiver's value, which differs from today's 18 s in old captures), else
``drivers.gps_time.GPS_UTC_LEAP_S``.

Units: pyubx2 already applies the scale factors of the protocol description (lat/lon
1e-7 deg, headMot 1e-5 deg, DOP 0.01); lengths are converted here: NAV-PVT/POSLLH mm,
NAV-VELNED/NAV-SOL cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

from pyubx2 import SET, UBXMessage

from drivers.gps_time import GPS_UTC_LEAP_S, gps_week_ms_to_utc
from drivers.samples import GpsFix, GpsFixType

# u-blox gpsFix/fixType -> MAVLink fix type (before flags are applied)
UBX_FIX_TYPE: dict[int, GpsFixType] = {
    0: GpsFixType.NO_FIX,  # no fix
    1: GpsFixType.NO_FIX,  # dead reckoning only: not measured, not vouched for
    2: GpsFixType.FIX_2D,
    3: GpsFixType.FIX_3D,
    4: GpsFixType.FIX_3D,  # GNSS + dead reckoning combined
    5: GpsFixType.NO_FIX,  # time only
}
OLD_EPOCH_IDS = frozenset(
    {"NAV-SOL", "NAV-POSLLH", "NAV-VELNED", "NAV-DOP", "NAV-TIMEUTC", "NAV-STATUS"}
)

def _g(msg, name, default=None):
    v = getattr(msg, name, default)
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, (int, float)) and not (isinstance(v, float) and not math.isfinite(v)):
        return v
    return default


def _scaled(msg, name, divisor: float) -> float | None:
    """Field ``name`` divided by ``divisor`` (a unit conversion), None when absent."""
    v = _g(msg, name)
    return None if v is None else v / divisor


def _llh(msg) -> tuple[float | None, float | None, float | None, float | None]:
    """(lat deg, lon deg, alt MSL m, geoid separation m) of NAV-PVT/HNR-PVT/NAV-POSLLH
    (heights in mm)."""
    h_msl, h_ell = _g(msg, "hMSL"), _g(msg, "height")
    sep = None if h_msl is None or h_ell is None else (h_ell - h_msl) / 1000.0
    return _g(msg, "lat"), _g(msg, "lon"), _scaled(msg, "hMSL", 1000.0), sep


def _vel_ned(msg, divisor: float) -> tuple[float, float, float | None] | None:
    """velN/velE/velD divided by ``divisor``; None without the horizontal components."""
    vn, ve, vd = _g(msg, "velN"), _g(msg, "velE"), _g(msg, "velD")
    if vn is None or ve is None:
        return None
    return (vn / divisor, ve / divisor, None if vd is None else vd / divisor)


def map_fix_type(gps_fix: int | None, fix_ok: int | None, diff: int | None, carr: int | None = 0) -> GpsFixType:
    """u-blox fix type + flags -> MAVLink GPS_FIX_TYPE (module doc)."""
    if gps_fix is None:
        return GpsFixType.NO_FIX
    ft = UBX_FIX_TYPE.get(int(gps_fix), GpsFixType.NO_FIX)
    if not fix_ok:
        return GpsFixType.NO_FIX
    if ft >= GpsFixType.FIX_3D:
        if carr == 2:
            return GpsFixType.RTK_FIXED
        if carr == 1:
            return GpsFixType.RTK_FLOAT
        if diff:
            return GpsFixType.DGPS
    return ft


def _utc(year, month, day, hour, minute, sec, nano) -> datetime | None:
    try:
        base = datetime(int(year), int(month), int(day), int(hour), int(minute), tzinfo=timezone.utc)
    except (TypeError, ValueError):
        return None
    if sec is None or not 0 <= sec <= 60:
        return None
    # sec 60 (a leap second) and negative nano (the u-blox rounding) via timedelta
    return base + timedelta(seconds=int(sec), microseconds=round((nano or 0) / 1000))


@dataclass
class UbxAssemblerStats:
    messages: int = 0  # UBX messages fed
    used: int = 0  # navigation messages that contributed
    fixes: int = 0


@dataclass
class _OldEpoch:
    itow: int
    first_rx_ns: int
    msgs: dict[str, UBXMessage] = field(default_factory=dict)
    has_pvt: bool = False
    emitted: bool = False


class UbxFixAssembler:
    """Feed parsed UBX messages in receive order; get ``GpsFix`` objects out."""

    def __init__(self) -> None:
        self.stats = UbxAssemblerStats()
        self.week: int | None = None
        self.leap_s: int | None = None  # receiver's GPS-UTC leap seconds (when valid)
        self._epoch: _OldEpoch | None = None

    def reset(self) -> None:
        self._epoch = None

    @property
    def leap_seconds(self) -> int:
        return self.leap_s if self.leap_s is not None else GPS_UTC_LEAP_S

    def _gps_time(self, itow_ms, ftow_ns=0) -> datetime | None:
        if self.week is None or itow_ms is None:
            return None
        try:
            t = gps_week_ms_to_utc(self.week, int(itow_ms), self.leap_seconds)
            return t + timedelta(microseconds=round((ftow_ns or 0) / 1000))
        except (OverflowError, ValueError):
            return None

    def feed(self, msg: UBXMessage, t_rx_ns: int) -> list[GpsFix]:
        out: list[GpsFix] = []
        self.stats.messages += 1
        ident = getattr(msg, "identity", "")
        itow = _g(msg, "iTOW")
        if ident == "NAV-TIMEGPS":
            self.stats.used += 1
            if _g(msg, "weekValid") and _g(msg, "week") is not None:
                self.week = int(msg.week)
            if _g(msg, "leapSValid") and _g(msg, "leapS") is not None:
                self.leap_s = int(msg.leapS)
        elif ident == "NAV-SOL" and _g(msg, "wknSet") and _g(msg, "week"):
            self.week = int(msg.week)
        if ident == "HNR-PVT":  # high-rate fused solution (ADR/UDR): its own time base
            self.stats.used += 1
            self.stats.fixes += 1
            out.append(self._from_pvt(msg, t_rx_ns))
            return out
        if ident == "NAV-EOE":
            e = self._epoch
            if e is not None and e.itow == itow:
                out.extend(self._emit_old(e))
            return out
        if ident not in OLD_EPOCH_IDS and ident not in ("NAV-PVT", "NAV-TIMEGPS") or itow is None:
            return out
        e = self._epoch
        if e is None or e.itow != itow:
            if e is not None:
                out.extend(self._emit_old(e))
            e = self._epoch = _OldEpoch(itow=int(itow), first_rx_ns=t_rx_ns)
        if ident == "NAV-PVT":
            self.stats.used += 1
            e.has_pvt = True
            fix = self._from_pvt(msg, e.first_rx_ns)
            self.stats.fixes += 1
            out.append(fix)
            return out
        if ident in OLD_EPOCH_IDS:
            self.stats.used += 1
            e.msgs[ident] = msg
        return out

    def flush(self) -> list[GpsFix]:
        e = self._epoch
        return [] if e is None else self._emit_old(e)

    # -- NAV-PVT ------------------------------------------------------------------------
    def _from_pvt(self, m: UBXMessage, t_rx_ns: int) -> GpsFix:
        hnr = m.identity == "HNR-PVT"
        if hnr:  # same layout as NAV-PVT in the parts used here, other field names
            fix_type_raw = _g(m, "gpsFix")
            ft = map_fix_type(fix_type_raw, _g(m, "GPSfixOK"), _g(m, "DiffSoln"), 0)
        else:
            fix_type_raw = _g(m, "fixType")
            ft = map_fix_type(fix_type_raw, _g(m, "gnssFixOk"), _g(m, "diffSoln"), _g(m, "carrSoln", 0))
        lat = lon = alt = sep = None
        if fix_type_raw not in (None, 0) and not _g(m, "invalidLlh", 0):
            lat, lon, alt, sep = _llh(m)
        if lat is None or lon is None:
            lat = lon = None
            ft = min(ft, GpsFixType.NO_FIX)
        time_utc = None
        if _g(m, "validDate") and _g(m, "validTime"):
            time_utc = _utc(_g(m, "year"), _g(m, "month"), _g(m, "day"), _g(m, "hour"),
                            _g(m, "min"), _g(m, "second"), _g(m, "nano", 0))
        if time_utc is None:
            time_utc = self._gps_time(_g(m, "iTOW"))
        vel = _vel_ned(m, 1000.0)
        gs, head = _g(m, "gSpeed"), _g(m, "headMot")
        if vel is None and hnr and gs is not None and head is not None:  # HNR-PVT: no NED
            c = math.radians(head)
            vel = (gs / 1000.0 * math.cos(c), gs / 1000.0 * math.sin(c), None)
        return GpsFix(
            t_mono_ns=t_rx_ns,
            time_utc=time_utc,
            fix_type=GpsFixType(ft),
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=alt,
            geoid_sep_m=sep,
            vel_ned_m_s=vel,
            speed_m_s=None if gs is None else gs / 1000.0,
            course_deg=None if head is None else head % 360.0,
            satellites=_g(m, "numSV"),
            hdop=None,  # NAV-PVT carries only pDOP
            vdop=None,
            h_acc_m=_scaled(m, "hAcc", 1000.0),
            v_acc_m=_scaled(m, "vAcc", 1000.0),
            s_acc_m_s=_scaled(m, "sAcc", 1000.0),
            source=f"ubx:{m.identity}",
        )

    # -- older receivers: NAV-SOL/POSLLH/VELNED/DOP/TIMEUTC/STATUS ------------------------
    def _emit_old(self, e: _OldEpoch) -> list[GpsFix]:
        if e.emitted or e.has_pvt:
            e.emitted = True
            return []
        e.emitted = True
        sol, pos = e.msgs.get("NAV-SOL"), e.msgs.get("NAV-POSLLH")
        status = e.msgs.get("NAV-STATUS")
        if sol is None and pos is None:
            return []  # nothing that says where
        if sol is not None:
            gps_fix, fix_ok, diff = _g(sol, "gpsFix"), _g(sol, "gpsfixOK"), _g(sol, "diffSoln")
        elif status is not None:
            gps_fix, fix_ok, diff = _g(status, "gpsFix"), _g(status, "gpsFixOk"), _g(status, "diffSoln")
        else:
            gps_fix = fix_ok = diff = None  # POSLLH alone does not say whether it is a fix
        ft = map_fix_type(gps_fix, fix_ok, diff)
        lat = lon = alt = sep = None
        h_acc = v_acc = None
        source = "ubx:NAV-SOL"
        if pos is not None:
            source = "ubx:NAV-POSLLH"
            lat, lon, alt, sep = _llh(pos)
            h_acc, v_acc = _scaled(pos, "hAcc", 1000.0), _scaled(pos, "vAcc", 1000.0)
        elif sol is not None:
            xyz = [_g(sol, k) for k in ("ecefX", "ecefY", "ecefZ")]
            if all(v is not None for v in xyz) and any(xyz):
                # WGS-84 by pymap3d (drivers import nothing from fusion); imported here,
                # for the rare receiver without NAV-POSLLH: pymap3d's import brings dateutil
                # and its time zones, which the daemon otherwise never loads
                import pymap3d

                lat, lon, _h = (float(v) for v in pymap3d.ecef2geodetic(*(v / 100.0 for v in xyz)))
        if gps_fix == 0 or lat is None or lon is None or (lat == 0 and lon == 0):
            lat = lon = alt = sep = None  # no fix: the receiver outputs zeros
            ft = min(ft, GpsFixType.NO_FIX)
        sats = _g(sol, "numSV") if sol is not None else None
        s_acc = _scaled(sol, "sAcc", 100.0) if sol is not None else None
        vel = speed = course = None
        vel_msg = e.msgs.get("NAV-VELNED")
        if vel_msg is not None:
            vel = _vel_ned(vel_msg, 100.0)
            speed = _scaled(vel_msg, "gSpeed", 100.0)
            head = _g(vel_msg, "heading")
            course = None if head is None else head % 360.0
            vel_s_acc = _scaled(vel_msg, "sAcc", 100.0)
            if vel_s_acc is not None:
                s_acc = vel_s_acc
        hdop = vdop = None
        dop = e.msgs.get("NAV-DOP")
        if dop is not None:
            hdop, vdop = _g(dop, "hDOP"), _g(dop, "vDOP")
        time_utc = None
        tu = e.msgs.get("NAV-TIMEUTC")
        if tu is not None and _g(tu, "validUTC"):
            time_utc = _utc(_g(tu, "year"), _g(tu, "month"), _g(tu, "day"), _g(tu, "hour"),
                            _g(tu, "min"), _g(tu, "sec"), _g(tu, "nano", 0))
        if time_utc is None and (sol is None or (_g(sol, "towSet") and _g(sol, "wknSet"))):
            time_utc = self._gps_time(e.itow, _g(sol, "fTOW", 0) if sol is not None else 0)
        self.stats.fixes += 1
        return [GpsFix(
            t_mono_ns=e.first_rx_ns,
            time_utc=time_utc,
            fix_type=GpsFixType(ft),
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
            s_acc_m_s=s_acc,
            source=source,
        )]


# -- configuration builders (pure: bytes out) ----------------------------------------------
TIMEREF_UTC, TIMEREF_GPS = 0, 1


def _period_ms(rate_hz: float) -> int:
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)) or rate_hz <= 0:
        raise ValueError(f"rate_hz must be a positive number, not {rate_hz!r}")
    ms = round(1000.0 / rate_hz)
    if not 25 <= ms <= 65535:  # u-blox: >= 25 ms (40 Hz, F9/M10 limit), U2 field
        raise ValueError(f"rate {rate_hz} Hz gives a measurement period of {ms} ms (25..65535)")
    return ms


def cfg_rate_m8(rate_hz: float) -> bytes:
    """UBX-CFG-RATE (u-blox 6/7/8, still accepted by M9/F9): measRate ms, navRate 1,
    timeRef GPS."""
    return UBXMessage("CFG", "CFG-RATE", SET, measRate=_period_ms(rate_hz), navRate=1,
                      timeRef=TIMEREF_GPS).serialize()


DEFAULT_PORT_MESSAGES = ("UBX_NAV_PVT", "UBX_NAV_TIMEGPS")


def cfg_valset_rate(rate_hz: float, port: str = "UART1",
                    messages: tuple[str, ...] = DEFAULT_PORT_MESSAGES,
                    ram: bool = True, bbr: bool = False, flash: bool = False) -> bytes:
    """UBX-CFG-VALSET (M9/M10/F9 and later, configuration database): CFG-RATE-MEAS ms,
    CFG-RATE-NAV 1, CFG-RATE-TIMEREF GPS, and one output per navigation solution of each
    of ``messages`` (CFG-MSGOUT-<msg>_<port> = 1). Layers default to RAM only."""
    items = [("CFG_RATE_MEAS", _period_ms(rate_hz)), ("CFG_RATE_NAV", 1),
             ("CFG_RATE_TIMEREF", TIMEREF_GPS)]
    items += [(f"CFG_MSGOUT_{m}_{port}", 1) for m in messages]
    layers = (1 if ram else 0) | (2 if bbr else 0) | (4 if flash else 0)
    if not layers:
        raise ValueError("at least one configuration layer is needed")
    return UBXMessage.config_set(layers, 0, items).serialize()
