"""``review LOG.mcap``: a self-contained HTML report of one recorded run.

Figures (PNG, matplotlib Agg backend, base64-embedded ``<img>``; no external file, no JS):
accelerometer at rest before/after bias removal, roll/pitch/yaw (gaps where the estimate's
attitude is not valid), NED velocity, GPS-only vs fused track in local metres,
latitude/longitude over time, and the error against the simulator's truth when the log
has ``/sim/truth``. Tables:

* summary: duration, distance, fix availability, GPS outages, filter resets, dropped
  samples (the daemon's own count, from ``/nav/health``, else its summary ``/log`` line)
  and, labelled apart, IMU samples lost before the daemon (gaps in ``/imu/raw`` seq),
  MAVLink rates, per-channel counts, damaged or skipped chunks, the profiles and the
  calibration in force (MCAP metadata ``companion.config`` / ``companion.calibration``),
  the error against truth (horizontal position, attitude, heading: RMS and max);
* events with their times: STATUSTEXT sent (``/mavlink/out``), ``/log`` records, health
  changes and resets (``/nav/health``: sources lost/regained, phase changes, filter and
  yaw resets);
* the run's configuration, key by key.

The log is read record by record (``companion.logtools.walk_records``, as ``log salvage``
does), which works for complete, truncated and damaged logs alike: a chunk whose content
fails its CRC or decompression is skipped and reported with the log time it covered; a
complete log's summary statistics give the message count for the progress display (else
the file size is used).
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from companion.logtools import WalkResult, iter_messages_robust, run_subcommand
from fusion.geodesy import geodetic_to_ned

OUTAGE_S = 1.0
FIGURES = (
    ("fig-accel-calibration", "Accelerometer at rest"),
    ("fig-attitude", "Roll, pitch, yaw"),
    ("fig-velocity", "NED velocity"),
    ("fig-track", "GPS-only vs fused track"),
    ("fig-latlon", "Latitude and longitude"),
    ("fig-truth-error", "Error against the simulator's truth"),
)
EVENTS_MAX = 500  # rows of the events table (the rest counted)
TRUTH_MAX_GAP_NS = 300_000_000  # truth interpolated only between samples this close
SEVERITY = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
SOURCE_TEXTS = {"imu_ok": ("IMU lost", "IMU ok"), "gps_ok": ("GPS lost", "GPS ok"),
                "logging_ok": ("logging stopped", "logging ok"),
                "mag_disturbed": ("magnetometer ok", "magnetometer disturbed")}
# /nav/health counters whose increase is an event: (where, key, text)
HEALTH_COUNTERS = (("status", "resets", "filter reset"),
                   ("status", "calibration_restarts", "calibration restarted"),
                   ("flags", "gps_resets", "position reset to the GPS"),
                   ("flags", "yaw_resets_gps", "yaw reset from GPS"),
                   ("flags", "yaw_resets_mag", "yaw reset from magnetometer"))


@dataclass
class ReviewReport:
    log: Path
    out_html: Path
    messages_read: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False  # the log had no footer (read up to its last whole chunk)
    read_stop: str | None = None
    figures: list[str] = field(default_factory=list)  # figure ids written
    summary: list[tuple[str, str]] = field(default_factory=list)  # the table rows
    events: list[tuple[float, str, str]] = field(default_factory=list)  # (s, source, text)
    config: dict[str, str] = field(default_factory=dict)  # dotted key -> value
    damaged_chunks: list[tuple[int, int, int, str]] = field(default_factory=list)
    truth_error: dict | None = None  # {"horizontal_m": {"rms","max","n"}, "attitude_deg"...}


# --- reading -------------------------------------------------------------------------------
def _total_messages(path: Path) -> int | None:
    """message_count from the summary statistics of a complete log, else None."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            return int(summary.statistics.message_count)
    except Exception:  # noqa: BLE001 - truncated: no summary
        pass
    return None


class _Progress:
    """Plain-text progress on stderr every 5 %."""

    def __init__(self, enabled: bool, total: int | None, size: int, stream=None):
        self.enabled = enabled
        self.total = total
        self.size = max(1, size)
        self.stream = stream or sys.stderr
        self.next_pct = 5

    def update(self, n_messages: int, byte_pos: int | None) -> None:
        if not self.enabled:
            return
        if self.total:
            pct = 100.0 * n_messages / self.total
        elif byte_pos is not None:
            pct = 100.0 * byte_pos / self.size
        else:
            return
        if pct >= self.next_pct:
            while self.next_pct <= pct:
                self.next_pct += 5
            shown = min(100, int(pct))
            bar = "#" * (shown // 5) + "." * (20 - shown // 5)
            of = f"/{self.total}" if self.total else ""
            print(f"review [{bar}] {shown:3d}% ({n_messages}{of} messages)",
                  file=self.stream, flush=True)


def _f(v) -> float:
    """JSON number or null -> float (nan for null/garbage)."""
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


class _Data:
    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.t_first: int | None = None
        self.t_last: int | None = None
        self.imu_t: list[int] = []
        self.imu_acc: list[tuple[float, float, float]] = []
        self.imu_gyro_norm: list[float] = []
        self.imu_seq: list[int] = []
        self.gps: list[tuple[int, int, float, float]] = []  # t, fix_type, lat, lon
        # t, lat, lon, vn, ve, vd, roll, pitch, yaw (attitude NaN where not valid)
        self.nav: list[tuple] = []
        # per nav row: (quat or None, attitude ok, heading ok, reported h_acc_m, yaw_std_rad)
        self.nav_q: list[tuple] = []
        self.health_status: dict | None = None  # the last /nav/health status (cumulative counters)
        self.health_prev: dict | None = None  # the previous /nav/health record
        self.daemon_counts: dict | None = None  # the last /nav/health "daemon" counters
        self.summary_text: str | None = None  # the daemon's closing "summary: ..." /log line
        self.events: list[tuple[int, str, str]] = []  # (log time, source, text)
        self.metadata: dict[str, dict] = {}
        self.att: list[tuple[int, float, float, float]] = []  # ATTITUDE t, r, p, y
        self.truth: list[tuple] = []  # t, lat, lon, vn, ve, vd, roll, pitch, yaw
        self.truth_q: list[tuple] = []  # per truth row: quat_wxyz
        self._truth_sorted: list[tuple] = []  # (truth row, quat) by time (_truth_errors)
        self._truth_t: list[int] = []
        self.mav_t: dict[str, list[int]] = defaultdict(list)

    def add(self, topic: str, log_time: int, publish_time: int, data: bytes) -> None:
        self.counts[topic] += 1
        if self.t_first is None or log_time < self.t_first:
            self.t_first = log_time
        if self.t_last is None or log_time > self.t_last:
            self.t_last = log_time
        try:
            d = json.loads(data)
        except ValueError:
            return
        if not isinstance(d, dict):
            return
        t = publish_time or log_time
        if topic == "/imu/raw":
            a = d.get("accel_m_s2") or [None] * 3
            g = d.get("gyro_rad_s") or [None] * 3
            self.imu_t.append(t)
            self.imu_acc.append(tuple(_f(x) for x in a[:3]))
            self.imu_gyro_norm.append(math.sqrt(sum(_f(x) ** 2 for x in g[:3])))
            seq = d.get("seq")
            if isinstance(seq, int):
                self.imu_seq.append(seq)
        elif topic == "/gps/fix":
            self.gps.append((t, int(d.get("fix_type") or 0), _f(d.get("lat_deg")),
                             _f(d.get("lon_deg"))))
        elif topic in ("/nav/state", "/sim/truth"):
            v = d.get("vel_ned_m_s") or [None] * 3
            att_ok = topic == "/sim/truth" or d.get("attitude_valid", True) is not False
            att = ((_f(d.get("roll_rad")), _f(d.get("pitch_rad")), _f(d.get("yaw_rad")))
                   if att_ok else (math.nan,) * 3)  # a placeholder attitude is a gap
            row = (t, _f(d.get("lat_deg")), _f(d.get("lon_deg")), *(_f(x) for x in v[:3]), *att)
            q = d.get("quat_wxyz")
            q = tuple(_f(x) for x in q[:4]) if isinstance(q, list) and len(q) >= 4 else None
            if topic == "/nav/state":
                self.nav.append(row)
                self.nav_q.append((q, att_ok, att_ok and d.get("heading_valid", True) is not False,
                                   _f(d.get("h_acc_m")), _f(d.get("yaw_std_rad"))))
            else:
                self.truth.append(row)
                self.truth_q.append(q)
        elif topic == "/nav/health":
            self._health(log_time, d)
        elif topic == "/log":
            text = str(d.get("text", ""))
            self.events.append((log_time, "log", f"{d.get('level', '?')}: {text}"))
            if text.startswith("summary: "):
                self.summary_text = text
        elif topic == "/mavlink/out":
            name = str(d.get("name", "?"))
            self.mav_t[name].append(log_time)
            fl = d.get("fields") or {}
            if name == "ATTITUDE":
                self.att.append((log_time, _f(fl.get("roll")), _f(fl.get("pitch")),
                                 _f(fl.get("yaw"))))
            elif name == "STATUSTEXT":
                sev = fl.get("severity")
                sev = SEVERITY[sev] if isinstance(sev, int) and 0 <= sev < len(SEVERITY) else sev
                self.events.append((log_time, "STATUSTEXT sent", f"[{sev}] {fl.get('text', '')}"))

    def _health(self, log_time: int, d: dict) -> None:
        """Changes between consecutive /nav/health records become events."""
        if isinstance(d.get("status"), dict):
            self.health_status = d["status"]
        if isinstance(d.get("daemon"), dict):
            self.daemon_counts = d["daemon"]
        prev = self.health_prev or {}
        self.health_prev = d
        st, pst = d.get("status") or {}, prev.get("status") or {}
        if st.get("phase") != pst.get("phase"):
            self.events.append((log_time, "health", f"navigator phase {st.get('phase')}"
                                + (f" (was {pst['phase']})" if pst.get("phase") else "")))
        src, psrc = d.get("sources") or {}, prev.get("sources")
        if isinstance(psrc, dict):
            for key, (off, on) in SOURCE_TEXTS.items():
                if key in src and key in psrc and bool(src[key]) != bool(psrc[key]):
                    self.events.append((log_time, "health", on if src[key] else off))
        for where, key, text in HEALTH_COUNTERS:
            a = (d.get(where) or {}).get(key)
            b = (prev.get(where) or {}).get(key, 0) if prev else 0
            if isinstance(a, int) and isinstance(b, int) and a > b:
                self.events.append((log_time, "health", f"{text} (total {a})"))

    def add_metadata(self, name: str, metadata: dict) -> None:
        self.metadata[name] = dict(metadata)


# --- geometry / summary --------------------------------------------------------------------
def _local_ne(lat, lon, lat0, lon0) -> tuple[float, float]:
    """North, east [m] of (lat, lon) about (lat0, lon0) on the WGS-84 ellipsoid (height 0)."""
    n, e, _d = geodetic_to_ned(lat, lon, 0.0, lat0, lon0, 0.0)
    return n, e


def _fmt_s(x: float) -> str:
    return f"{x:.1f} s"


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _yaw_of(q) -> float:
    """Yaw (rad) of a body -> NED quaternion (w, x, y, z), ZYX convention."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _truth_at(d: _Data, t: int):
    """(lat, lon, quat or None) of the truth at ``t``, interpolated between the two
    surrounding /sim/truth samples (quaternion: normalised lerp), or None outside."""
    import bisect

    ts = d._truth_t
    i = bisect.bisect_left(ts, t)
    if i < len(ts) and ts[i] == t:
        j = k = i
    elif 0 < i < len(ts):
        j, k = i - 1, i
    else:
        return None
    if ts[k] - ts[j] > TRUTH_MAX_GAP_NS:
        return None
    a = 0.0 if k == j else (t - ts[j]) / (ts[k] - ts[j])
    rj, rk = d._truth_sorted[j], d._truth_sorted[k]
    lat = rj[0][1] + a * (rk[0][1] - rj[0][1])
    lon = rj[0][2] + a * (rk[0][2] - rj[0][2])
    qj, qk = rj[1], rk[1]
    q = None
    if qj is not None and qk is not None:
        dot = sum(x * y for x, y in zip(qj, qk))
        sgn = -1.0 if dot < 0 else 1.0
        q = [(1 - a) * x + a * sgn * y for x, y in zip(qj, qk)]
        n = math.sqrt(sum(x * x for x in q)) or 1.0
        q = tuple(x / n for x in q)
    return lat, lon, q


COVER_SIGMAS = 2.0  # the honesty check: error <= this x the reported 1-sigma (issue 11)


def _truth_errors(d: _Data) -> tuple[list[tuple[int, float, float, float]], dict | None]:
    """Per /nav/state row: (t, horizontal m, attitude deg, heading deg), NaN where not
    scored (attitude: only while the estimate's attitude is valid; heading: while its
    heading is valid, i.e. what GPS_INPUT.yaw carries); and the RMS/max of each. Also
    whether the reported accuracy covered the error (``horizontal_cover``: error against
    ``h_acc_m``; ``heading_cover``: against ``yaw_std_rad`` while the heading is valid):
    the share within ``COVER_SIGMAS`` and the worst error / reported ratio, with its time."""
    if not d.truth or not d.nav:
        return [], None
    order = sorted(range(len(d.truth)), key=lambda i: d.truth[i][0])
    d._truth_sorted = [(d.truth[i], d.truth_q[i]) for i in order]
    d._truth_t = [r[0][0] for r in d._truth_sorted]
    out = []
    ratios: dict[str, list[tuple[float, int]]] = {"horizontal_cover": [], "heading_cover": []}
    for row, (q, att_ok, hdg_ok, h_acc, yaw_std) in zip(d.nav, d.nav_q):
        tr = _truth_at(d, row[0])
        if tr is None or not (math.isfinite(row[1]) and math.isfinite(row[2])):
            continue
        n, e = _local_ne(row[1], row[2], tr[0], tr[1])
        h = math.hypot(n, e)
        att = hdg = math.nan
        if tr[2] is not None and q is not None and att_ok and all(map(math.isfinite, q)):
            dot = abs(sum(x * y for x, y in zip(q, tr[2])))
            att = math.degrees(2.0 * math.acos(min(1.0, dot)))
            if hdg_ok and math.isfinite(row[8]):
                hdg = abs(_wrap180(math.degrees(row[8] - _yaw_of(tr[2]))))
                if math.isfinite(yaw_std) and yaw_std > 0.0:
                    ratios["heading_cover"].append((hdg / math.degrees(yaw_std), row[0]))
        if math.isfinite(h_acc) and h_acc > 0.0:
            ratios["horizontal_cover"].append((h / h_acc, row[0]))
        out.append((row[0], h, att, hdg))
    if not out:
        return [], None

    def stats(k):
        v = [r[k] for r in out if math.isfinite(r[k])]
        if not v:
            return None
        return {"rms": math.sqrt(sum(x * x for x in v) / len(v)), "max": max(v), "n": len(v)}

    def cover(v):
        if not v:
            return None
        worst, t_worst = max(v)
        return {"within_pct": 100.0 * sum(r <= COVER_SIGMAS for r, _ in v) / len(v), "n": len(v),
                "worst_ratio": worst, "worst_t_s": (t_worst - (d.t_first or 0)) / 1e9}

    return out, {"horizontal_m": stats(1), "attitude_deg": stats(2), "heading_deg": stats(3),
                 "estimates": len(d.nav), **{k: cover(v) for k, v in ratios.items()}}


def _flatten(prefix: str, value, out: dict[str, str]) -> None:
    if isinstance(value, dict) and value:
        for k in sorted(value):
            _flatten(f"{prefix}.{k}" if prefix else str(k), value[k], out)
    else:
        out[prefix] = json.dumps(value) if not isinstance(value, str) else value


def _config(d: _Data) -> tuple[dict[str, str], dict | None]:
    """(flattened config, parsed config) from the ``companion.config`` metadata."""
    meta = d.metadata.get("companion.config") or {}
    try:
        cfg = json.loads(meta.get("config_json", ""))
    except ValueError:
        return {}, None
    flat: dict[str, str] = {}
    if isinstance(cfg, dict):
        _flatten("", cfg, flat)
        if meta.get("companion_version"):
            flat["(companion version)"] = str(meta["companion_version"])
        return flat, cfg
    return {}, None


def _calibration_text(d: _Data) -> str:
    meta = d.metadata.get("companion.calibration")
    if meta is None:
        return "not recorded (no companion.calibration metadata)"
    raw = meta.get("calibration_json", "")
    if not raw:
        return f"missing: {meta.get('missing_reason') or 'no calibration'} (ran uncalibrated)"
    try:
        cal = json.loads(raw)
    except ValueError:
        return "recorded but unreadable"
    parts = [f"applied (created {cal.get('created_utc', '?')})"]
    if cal.get("accel_poses"):
        parts.append(f"accelerometer from {cal['accel_poses']} poses")
    if cal.get("mag_rms_residual_ut") is not None:
        parts.append(f"magnetometer residual {float(cal['mag_rms_residual_ut']):.2f} uT")
    return ", ".join(parts)


def _damaged_text(walk: WalkResult, t_first: int | None) -> str:
    if not walk.damaged:
        return f"none ({walk.chunks_ok} whole chunks read)"
    t0 = t_first or 0
    spans = "; ".join(
        f"at byte {off}: log time {(a - t0) / 1e9:.1f}-{(b - t0) / 1e9:.1f} s lost ({why})"
        for off, a, b, why in walk.damaged[:10])
    more = f"; {len(walk.damaged) - 10} more" if len(walk.damaged) > 10 else ""
    return (f"{len(walk.damaged)} skipped (content failed its CRC or decompression), "
            f"{walk.chunks_ok} read: {spans}{more}")


def _summary(d: _Data, truncated: bool, read_stop: str | None, walk: WalkResult | None = None,
             truth: dict | None = None) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    dur = (d.t_last - d.t_first) / 1e9 if d.t_first is not None else 0.0
    rows.append(("Duration", _fmt_s(dur) + (" (truncated log: up to its last whole chunk)"
                                           if truncated else "")))
    _flat, cfg = _config(d)
    if cfg is not None:
        fus, mav = cfg.get("fusion") or {}, cfg.get("mavlink") or {}
        rows.append(("Profile", f"fusion {fus.get('profile', '?')} at "
                     f"{fus.get('update_rate_hz', '?')} Hz, MAVLink {mav.get('profile', '?')}, "
                     f"IMU {(cfg.get('imu') or {}).get('sample_rate_hz', '?')} Hz"))
    else:
        rows.append(("Profile", "not recorded (no companion.config metadata)"))
    rows.append(("Calibration", _calibration_text(d)))
    if walk is not None:
        rows.append(("Damaged chunks", _damaged_text(walk, d.t_first)))
    # distance (fused): sum of horizontal steps between /nav/state positions
    pos = [(r[1], r[2]) for r in d.nav if math.isfinite(r[1]) and math.isfinite(r[2])]
    if pos:
        lat0, lon0 = pos[0]
        dist = 0.0
        prev = _local_ne(*pos[0], lat0, lon0)
        for la, lo in pos[1:]:
            cur = _local_ne(la, lo, lat0, lon0)
            dist += math.hypot(cur[0] - prev[0], cur[1] - prev[1])
            prev = cur
        rows.append(("Distance travelled (fused)", f"{dist:.1f} m"))
    else:
        rows.append(("Distance travelled (fused)", "no /nav/state position"))
    # fix availability, time-weighted: each fix holds until the next one (at most 1 s)
    if d.gps and dur > 0:
        good = 0.0
        gps = sorted(d.gps)
        for (t, ft, _la, _lo), nxt in zip(gps, gps[1:] + [None]):
            if ft >= 3:
                t_next = nxt[0] if nxt is not None else d.t_last
                good += min(max(0, t_next - t) / 1e9, OUTAGE_S)
        n3 = sum(1 for g in gps if g[1] >= 3)
        rows.append(("Fix availability (fix_type >= 3)",
                     f"{100.0 * min(good, dur) / dur:.1f} % of time "
                     f"({n3}/{len(gps)} fixes are 3D or better)"))
        with_pos = [g[0] for g in gps if g[1] >= 2 and math.isfinite(g[2])
                    and math.isfinite(g[3])]
        gaps = [(b - a) / 1e9 for a, b in zip(with_pos, with_pos[1:]) if (b - a) / 1e9 > OUTAGE_S]
        if with_pos:
            rows.append(("GPS outages (gap > 1 s between fixes with position)",
                         f"{len(gaps)}" + (f", longest {max(gaps):.1f} s" if gaps else "")
                         + f"; first position fix {(with_pos[0] - d.t_first) / 1e9:.1f} s "
                         "after log start"))
        else:
            rows.append(("GPS outages (gap > 1 s between fixes with position)",
                         "no fix with position in the log"))
    else:
        rows.append(("Fix availability (fix_type >= 3)", "no /gps/fix messages"))
        rows.append(("GPS outages (gap > 1 s between fixes with position)",
                     "no /gps/fix messages"))
    # filter resets
    st = d.health_status
    if st is not None:
        rows.append(("Filter resets", f"{st.get('resets', 0)} (calibration restarts "
                     f"{st.get('calibration_restarts', 0)}, rejected samples "
                     f"{st.get('rejected_samples', 0)}, GPS fixes rejected {st.get('gps_rejected', 0)})"))
    else:
        rows.append(("Filter resets", "not recorded (no /nav/health channel in this log)"))
    # dropped samples: the daemon's own count (its queue overflowed), as its summary says
    import re

    dc = d.daemon_counts
    m = re.search(r"dropped (\d+)", d.summary_text or "")
    if m:  # the final count
        rows.append(("Dropped samples", f"{m.group(1)} (the daemon's count: samples its "
                     "queue could not take; from its summary /log line)"))
    elif dc is not None and isinstance(dc.get("dropped_samples"), int):
        rows.append(("Dropped samples", f"{dc['dropped_samples']} (the daemon's count: "
                     "samples its queue could not take; the last /nav/health record)"))
    else:
        rows.append(("Dropped samples", "not recorded (no daemon counters in /nav/health "
                     "and no summary /log line)"))
    # lost before the daemon: gaps in the driver's sample counter (FIFO overflow, bus errors)
    label = "IMU samples lost before the daemon (gaps in /imu/raw seq)"
    if d.imu_seq:
        dropped = gaps = restarts = 0
        for a, b in zip(d.imu_seq, d.imu_seq[1:]):
            if b > a + 1:
                dropped += b - a - 1
                gaps += 1
            elif b <= a:
                restarts += 1
        txt = (f"{dropped} in {gaps} gaps of the driver's sample counter ({len(d.imu_seq)} "
               "samples recorded; FIFO overflow, bus errors, an unresponsive chip)")
        if restarts:
            txt += f"; seq went back {restarts} times"
        rows.append((label, txt))
    else:
        rows.append((label, "no /imu/raw seq"))
    if truth is not None:
        for key, label, unit in (("horizontal_m", "horizontal position", "m"),
                                 ("attitude_deg", "attitude", "deg"),
                                 ("heading_deg", "heading", "deg")):
            st = truth.get(key)
            rows.append((f"Error vs truth: {label}",
                         f"RMS {st['rms']:.2f} {unit}, max {st['max']:.2f} {unit} "
                         f"({st['n']} of {truth['estimates']} estimates)"
                         if st else "no heading claimed (heading_valid never set)"
                         if key == "heading_deg" else "no estimate to score"))
        for key, label, what in (("horizontal_cover", "horizontal", "h_acc_m"),
                                 ("heading_cover", "heading", "yaw_std_rad, heading valid")):
            c = truth.get(key)
            rows.append((f"Reported accuracy vs truth: {label}",
                         f"error <= {COVER_SIGMAS:g}x the reported 1-sigma ({what}) in "
                         f"{c['within_pct']:.1f} % of {c['n']} estimates; worst "
                         f"{c['worst_ratio']:.1f}x at {c['worst_t_s']:.1f} s" if c
                         else f"nothing to score (no {what.split(',')[0]} with an error)"))
    # MAVLink rates
    if d.mav_t:
        for name in sorted(d.mav_t):
            ts = sorted(d.mav_t[name])
            span = (ts[-1] - ts[0]) / 1e9
            rate = (len(ts) - 1) / span if span > 0 else 0.0
            rows.append((f"MAVLink {name} rate", f"{rate:.2f} Hz ({len(ts)} sent over "
                                                 f"{span:.1f} s)"))
    else:
        rows.append(("MAVLink rates", "no /mavlink/out messages"))
    for topic in sorted(d.counts):
        rows.append((f"Messages {topic}", str(d.counts[topic])))
    if truncated:
        rows.append(("Log state", f"no footer; read stopped: {read_stop}"))
    return rows


# --- figures -------------------------------------------------------------------------------
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _nodata(plt, text: str) -> str:
    fig, ax = plt.subplots(figsize=(7, 2))
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()
    return _png(fig)


def _rest_window(d: _Data) -> int:
    """Index of the end of the initial rest period: the 0.1 s running mean of each accel
    axis stays within 0.25 m/s^2 of its first-0.5 s median and the gyro norm's running
    mean below 0.05 rad/s; at most 10 s, at least 0.5 s (if there is data)."""
    n = len(d.imu_t)
    if n == 0:
        return 0
    t0 = d.imu_t[0]
    head = [a for t, a in zip(d.imu_t, d.imu_acc) if t - t0 <= 0.5e9]
    ref = []
    for k in range(3):
        vals = sorted(a[k] for a in head if math.isfinite(a[k]))
        ref.append(vals[len(vals) // 2] if vals else 0.0)
    win: list[int] = []
    end = n
    for i in range(n):
        dt = d.imu_t[i] - t0
        if dt > 10e9:
            end = i
            break
        win.append(i)
        while d.imu_t[i] - d.imu_t[win[0]] > 0.1e9:
            win.pop(0)
        if dt <= 0.5e9:
            continue
        g = sum(d.imu_gyro_norm[j] for j in win) / len(win)
        moved = g > 0.05
        for k in range(3):
            vals = [d.imu_acc[j][k] for j in win if math.isfinite(d.imu_acc[j][k])]
            if vals and abs(sum(vals) / len(vals) - ref[k]) > 0.25:
                moved = True
        if moved:
            end = win[0]
            break
    return max(end, 1)


def _figures(d: _Data, errors: list | None = None) -> dict[str, tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = d.t_first or 0
    ts = lambda t: (t - t0) / 1e9  # noqa: E731
    out: dict[str, tuple[str, str]] = {}

    # accel at rest
    end = _rest_window(d)
    if end >= 2:
        t = [ts(x) for x in d.imu_t[:end]]
        acc = d.imu_acc[:end]
        means = []
        for k in range(3):
            vals = [a[k] for a in acc if math.isfinite(a[k])]
            means.append(sum(vals) / len(vals) if vals else 0.0)
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        for k, lab in enumerate("xyz"):
            a1.plot(t, [a[k] for a in acc], lw=0.8, label=f"a{lab}")
            a2.plot(t, [a[k] - means[k] for a in acc], lw=0.8, label=f"a{lab} - mean")
        a1.set_ylabel("raw [m/s²]")
        a1.set_title("before: raw /imu/raw accelerometer (sensor axes)")
        a2.set_ylabel("raw - rest mean [m/s²]")
        a2.set_title("after: minus the per-axis mean over the rest window "
                     "(bias + gravity removed together)")
        a2.set_xlabel("time since log start [s]")
        for a in (a1, a2):
            a.grid(alpha=0.3)
            a.legend(loc="upper right", fontsize=8)
        span = t[-1] - t[0]
        cap = (f"Accelerometer over the initial rest window ({span:.1f} s, {end} samples; "
               f"detected as: 0.1 s mean of each accel axis within 0.25 m/s² of its start and "
               f"gyro < 0.05 rad/s, at most 10 s). Top: raw samples. Bottom: raw minus the window mean "
               f"(mean = {means[0]:+.3f}, {means[1]:+.3f}, {means[2]:+.3f} m/s²) — this "
               f"is a post-hoc illustration of removing a constant offset, not the "
               f"daemon's own calibration output (not recorded in the log).")
        out["fig-accel-calibration"] = (_png(fig), cap)
    else:
        out["fig-accel-calibration"] = (_nodata(plt, "no /imu/raw samples"),
                                        "Accelerometer at rest: no /imu/raw samples.")

    # attitude
    if d.nav:
        src, rows = "/nav/state", [(r[0], r[6], r[7], r[8]) for r in d.nav]
    elif d.att:
        src, rows = "/mavlink/out ATTITUDE", d.att
    else:
        src, rows = None, []
    if rows:
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for k, (ax, lab) in enumerate(zip(axes, ("roll", "pitch", "yaw"))):
            ax.plot([ts(r[0]) for r in rows], [math.degrees(r[k + 1]) for r in rows],
                    lw=1.0, label=f"estimate ({src})")
            if d.truth:
                ax.plot([ts(r[0]) for r in d.truth],
                        [math.degrees(r[6 + k]) for r in d.truth], "--", lw=0.9,
                        label="truth (/sim/truth)")
            ax.set_ylabel(f"{lab} [deg]")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time since log start [s]")
        gaps = sum(1 for q in d.nav_q if not q[1]) if src == "/nav/state" else 0
        cap = (f"Roll, pitch and yaw (true heading, 0 = north, wrapped to ±180°) from {src}"
               + (", with the simulator's truth dashed" if d.truth else "")
               + (f"; gaps where the estimate's attitude is not valid ({gaps} estimates, "
                  "e.g. the GPS-only output of an IMU outage)." if gaps else "."))
        out["fig-attitude"] = (_png(fig), cap)
    else:
        out["fig-attitude"] = (_nodata(plt, "no /nav/state nor ATTITUDE messages"),
                               "Roll, pitch, yaw: no attitude in the log.")

    # velocity
    if d.nav:
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for k, (ax, lab) in enumerate(zip(axes, ("north", "east", "down"))):
            ax.plot([ts(r[0]) for r in d.nav], [r[3 + k] for r in d.nav], lw=1.0,
                    label="fused (/nav/state)")
            if d.truth:
                ax.plot([ts(r[0]) for r in d.truth], [r[3 + k] for r in d.truth], "--",
                        lw=0.9, label="truth (/sim/truth)")
            ax.set_ylabel(f"v {lab} [m/s]")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time since log start [s]")
        out["fig-velocity"] = (_png(fig), "NED velocity of the fused estimate "
                               "(/nav/state vel_ned_m_s)"
                               + (", simulator truth dashed." if d.truth else "."))
    else:
        out["fig-velocity"] = (_nodata(plt, "no /nav/state messages"),
                               "NED velocity: no /nav/state messages.")

    # track + lat/lon
    gps_pos = [g for g in d.gps if g[1] >= 2 and math.isfinite(g[2]) and math.isfinite(g[3])]
    nav_pos = [r for r in d.nav if math.isfinite(r[1]) and math.isfinite(r[2])]
    truth_pos = [r for r in d.truth if math.isfinite(r[1]) and math.isfinite(r[2])]
    if gps_pos or nav_pos:
        lat0, lon0 = (gps_pos[0][2], gps_pos[0][3]) if gps_pos else (nav_pos[0][1],
                                                                      nav_pos[0][2])
        fig, ax = plt.subplots(figsize=(7, 7))
        if truth_pos:
            ne = [_local_ne(r[1], r[2], lat0, lon0) for r in truth_pos]
            ax.plot([p[1] for p in ne], [p[0] for p in ne], "-", color="0.6", lw=1.0,
                    label="truth (/sim/truth)")
        if gps_pos:
            ne = [_local_ne(g[2], g[3], lat0, lon0) for g in gps_pos]
            ax.plot([p[1] for p in ne], [p[0] for p in ne], ".", ms=3,
                    label="GPS only (/gps/fix)")
        if nav_pos:
            ne = [_local_ne(r[1], r[2], lat0, lon0) for r in nav_pos]
            ax.plot([p[1] for p in ne], [p[0] for p in ne], "-", lw=1.2,
                    label="fused (/nav/state)")
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        origin = "the first GPS fix" if gps_pos else "the first fused position"
        out["fig-track"] = (_png(fig), f"Horizontal track in local metres about {origin} "
                            f"({lat0:.7f}, {lon0:.7f}); GPS fixes with position "
                            f"(fix_type >= 2) as dots, fused estimate as a line.")
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        for ax, k_g, k_n, lab in ((a1, 2, 1, "latitude"), (a2, 3, 2, "longitude")):
            if gps_pos:
                ax.plot([ts(g[0]) for g in gps_pos], [g[k_g] for g in gps_pos], ".", ms=3,
                        label="GPS (/gps/fix)")
            if nav_pos:
                ax.plot([ts(r[0]) for r in nav_pos], [r[k_n] for r in nav_pos], "-",
                        lw=1.0, label="fused (/nav/state)")
            ax.set_ylabel(f"{lab} [deg]")
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=8)
        a2.set_xlabel("time since log start [s]")
        out["fig-latlon"] = (_png(fig), "WGS-84 latitude and longitude over time, GPS fixes "
                             "vs the fused estimate.")
    else:
        out["fig-track"] = (_nodata(plt, "no position in the log"),
                            "Track: no GPS fix nor fused position.")
        out["fig-latlon"] = (_nodata(plt, "no position in the log"),
                             "Latitude/longitude: no position in the log.")

    # error against the simulator's truth
    if errors:
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        for ax, k, lab in zip(axes, (1, 2, 3), ("horizontal [m]", "attitude [deg]",
                                                "|heading| [deg]")):
            ax.plot([ts(r[0]) for r in errors], [r[k] for r in errors], lw=1.0)
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axes[-1].set_xlabel("time since log start [s]")
        out["fig-truth-error"] = (_png(fig), (
            "Error of each /nav/state estimate against /sim/truth (interpolated at the "
            "estimate's time): horizontal position; attitude, the angle of the rotation "
            "between the two attitudes, only while the estimate's attitude is valid; "
            "heading, only while its heading is valid (what GPS_INPUT.yaw carries). Gaps "
            "are estimates not scored."))
    else:
        out["fig-truth-error"] = (_nodata(plt, "no /sim/truth in this log"),
                                  "Error against truth: the log has no /sim/truth "
                                  "(recorded by `companion demo` only).")
    return out


# --- HTML ----------------------------------------------------------------------------------
_CSS = """body{font-family:sans-serif;max-width:960px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;
text-align:left;vertical-align:top}th{background:#eee}figure{margin:2em 0}
figure img{max-width:100%}figcaption{font-size:90%;color:#444}"""


def _events(d: _Data) -> list[tuple[float, str, str]]:
    t0 = d.t_first or 0
    return [((t - t0) / 1e9, src, text) for t, src, text in sorted(d.events, key=lambda x: x[0])]


def _html(log: Path, rows, figs, events=(), config=None) -> str:
    e = html.escape
    parts = [
        "<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>Log review: {e(log.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>Log review: {e(log.name)}</h1>",
        "<h2>Summary</h2>", "<table id=\"summary\"><tr><th>Item</th><th>Value</th></tr>",
    ]
    for k, v in rows:
        parts.append(f"<tr><th scope=\"row\">{e(k)}</th><td>{e(v)}</td></tr>")
    parts.append("</table>")
    parts.append("<h2>Events</h2>")
    if events:
        parts.append("<table id=\"events\"><tr><th>Time [s]</th><th>Source</th>"
                     "<th>Event</th></tr>")
        for t, src, text in list(events)[:EVENTS_MAX]:
            parts.append(f"<tr><td>{t:.2f}</td><td>{e(src)}</td><td>{e(text)}</td></tr>")
        parts.append("</table>")
        if len(events) > EVENTS_MAX:
            parts.append(f"<p>{len(events) - EVENTS_MAX} more events not shown.</p>")
    else:
        parts.append("<p id=\"events\">No STATUSTEXT, /log record or health change in the log.</p>")
    titles = dict(FIGURES)
    for fid, (b64, cap) in figs.items():
        parts.append(f"<figure id=\"{fid}\"><img alt=\"{e(titles.get(fid, fid))}\" "
                     f"src=\"data:image/png;base64,{b64}\">"
                     f"<figcaption><b>{e(titles.get(fid, fid))}.</b> {e(cap)}</figcaption>"
                     "</figure>")
    parts.append("<h2>Configuration</h2>")
    if config:
        parts.append("<table id=\"config\"><tr><th>Key</th><th>Value</th></tr>")
        for k, v in config.items():
            parts.append(f"<tr><th scope=\"row\">{e(k)}</th><td>{e(v)}</td></tr>")
        parts.append("</table>")
    else:
        parts.append("<p id=\"config\">Not recorded (no companion.config metadata).</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def review(log: Path, out_html: Path, progress: bool = True) -> ReviewReport:
    """Read ``log`` (complete or truncated MCAP) and write the HTML report ``out_html``.
    Raises ``ValueError`` if the log has no readable message, ``OSError`` on I/O errors."""
    log, out_html = Path(log), Path(out_html)
    total = _total_messages(log)
    walk = WalkResult()
    d = _Data()
    prog = _Progress(progress, total, log.stat().st_size)
    n = 0
    for ch, record in iter_messages_robust(log, walk, with_metadata=True):
        if ch is None:
            d.add_metadata(record.name, record.metadata)
            continue
        d.add(ch.topic, record.log_time, record.publish_time, record.data)
        n += 1
        if n % 50 == 0:
            prog.update(n, walk.good_end)
    if n == 0:
        raise ValueError(f"{log}: no readable message"
                         + (f" ({walk.stop_error})" if walk.stop_error else ""))
    prog.update(total or n, log.stat().st_size)
    truncated = not walk.footer
    errors, truth = _truth_errors(d)
    rows = _summary(d, truncated, walk.stop_error, walk, truth)
    figs = _figures(d, errors)
    events = _events(d)
    config, _cfg = _config(d)
    out_html.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_html.with_name(out_html.name + ".tmp")
    tmp.write_text(_html(log, rows, figs, events, config), encoding="utf-8")
    tmp.replace(out_html)
    return ReviewReport(log=log, out_html=out_html, messages_read=n, counts=dict(d.counts),
                        truncated=truncated, read_stop=walk.stop_error,
                        figures=list(figs), summary=rows, events=events, config=config,
                        damaged_chunks=list(walk.damaged), truth_error=truth)


# --- command line --------------------------------------------------------------------------
def _cmd_review(args) -> int:
    log = Path(args.log)
    out = Path(args.output) if args.output else log.with_name(
        log.name.removesuffix(".tmp").removesuffix(".mcap") + ".html")
    try:
        rep = review(log, out, progress=not args.quiet)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {rep.out_html} ({rep.messages_read} messages"
          + (", truncated log" if rep.truncated else "") + ")")
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``review LOG.mcap [-o OUT.html] [-q]``; the command is in ``args.func``."""
    p = subparsers.add_parser("review", help="HTML report (figures + summary) of an MCAP log")
    p.add_argument("log", metavar="LOG.mcap", help="the log (a truncated .mcap.tmp works too)")
    p.add_argument("-o", "--output", metavar="OUT.html", default=None,
                   help="report file (default: LOG with .html)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_cmd_review)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m companion.review LOG.mcap [-o OUT.html]`` (a leading ``review`` is ok)."""
    return run_subcommand(add_parser, "review", argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["FIGURES", "ReviewReport", "add_parser", "main", "review"]
