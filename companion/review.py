"""``review LOG.mcap``: a self-contained HTML report of one recorded run.

Figures (PNG, matplotlib Agg backend, base64-embedded ``<img>``; no external file, no JS):
accelerometer at rest before/after bias removal, roll/pitch/yaw, NED velocity, GPS-only vs
fused track in local metres, latitude/longitude over time; plus a summary table (duration,
distance, fix availability, GPS outages, filter resets, dropped IMU samples, MAVLink rates,
per-channel counts).

The log is read sequentially (``companion.logtools.iter_messages_robust``), which works for
complete and truncated/unclosed logs alike; a complete log's summary statistics give the
message count for the progress display (else the file size is used).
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
)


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
        self.nav: list[tuple] = []  # t, lat, lon, vn, ve, vd, roll, pitch, yaw
        self.health_status: dict | None = None  # the last /nav/health status (cumulative counters)
        self.att: list[tuple[int, float, float, float]] = []  # ATTITUDE t, r, p, y
        self.truth: list[tuple] = []  # t, lat, lon, vn, ve, vd, roll, pitch, yaw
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
            row = (t, _f(d.get("lat_deg")), _f(d.get("lon_deg")), *(_f(x) for x in v[:3]),
                   _f(d.get("roll_rad")), _f(d.get("pitch_rad")), _f(d.get("yaw_rad")))
            (self.nav if topic == "/nav/state" else self.truth).append(row)
        elif topic == "/nav/health":
            if isinstance(d.get("status"), dict):
                self.health_status = d["status"]
        elif topic == "/mavlink/out":
            name = str(d.get("name", "?"))
            self.mav_t[name].append(log_time)
            if name == "ATTITUDE":
                fl = d.get("fields") or {}
                self.att.append((log_time, _f(fl.get("roll")), _f(fl.get("pitch")),
                                 _f(fl.get("yaw"))))


# --- geometry / summary --------------------------------------------------------------------
def _local_ne(lat, lon, lat0, lon0) -> tuple[float, float]:
    """North, east [m] of (lat, lon) about (lat0, lon0) on the WGS-84 ellipsoid (height 0)."""
    n, e, _d = geodetic_to_ned(lat, lon, 0.0, lat0, lon0, 0.0)
    return n, e


def _fmt_s(x: float) -> str:
    return f"{x:.1f} s"


def _summary(d: _Data, truncated: bool, read_stop: str | None) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    dur = (d.t_last - d.t_first) / 1e9 if d.t_first is not None else 0.0
    rows.append(("Duration", _fmt_s(dur) + (" (truncated log: up to its last whole chunk)"
                                           if truncated else "")))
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
    # dropped IMU samples from seq gaps
    if d.imu_seq:
        dropped = gaps = restarts = 0
        for a, b in zip(d.imu_seq, d.imu_seq[1:]):
            if b > a + 1:
                dropped += b - a - 1
                gaps += 1
            elif b <= a:
                restarts += 1
        txt = f"{dropped} in {gaps} gaps of /imu/raw seq ({len(d.imu_seq)} samples)"
        if restarts:
            txt += f"; seq went back {restarts} times"
        rows.append(("Dropped samples", txt))
    else:
        rows.append(("Dropped samples", "no /imu/raw seq"))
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


def _figures(d: _Data) -> dict[str, tuple[str, str]]:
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
        cap = (f"Roll, pitch and yaw (true heading, 0 = north, wrapped to ±180°) from {src}"
               + (", with the simulator's truth dashed." if d.truth else "."))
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
    return out


# --- HTML ----------------------------------------------------------------------------------
_CSS = """body{font-family:sans-serif;max-width:960px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;
text-align:left;vertical-align:top}th{background:#eee}figure{margin:2em 0}
figure img{max-width:100%}figcaption{font-size:90%;color:#444}"""


def _html(log: Path, rows, figs) -> str:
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
    titles = dict(FIGURES)
    for fid, (b64, cap) in figs.items():
        parts.append(f"<figure id=\"{fid}\"><img alt=\"{e(titles.get(fid, fid))}\" "
                     f"src=\"data:image/png;base64,{b64}\">"
                     f"<figcaption><b>{e(titles.get(fid, fid))}.</b> {e(cap)}</figcaption>"
                     "</figure>")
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
    for ch, msg in iter_messages_robust(log, walk):
        d.add(ch.topic, msg.log_time, msg.publish_time, msg.data)
        n += 1
        if n % 50 == 0:
            prog.update(n, walk.good_end)
    if n == 0:
        raise ValueError(f"{log}: no readable message"
                         + (f" ({walk.stop_error})" if walk.stop_error else ""))
    prog.update(total or n, log.stat().st_size)
    truncated = not walk.footer
    rows = _summary(d, truncated, walk.stop_error)
    figs = _figures(d)
    out_html.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_html.with_name(out_html.name + ".tmp")
    tmp.write_text(_html(log, rows, figs), encoding="utf-8")
    tmp.replace(out_html)
    return ReviewReport(log=log, out_html=out_html, messages_read=n, counts=dict(d.counts),
                        truncated=truncated, read_stop=walk.stop_error,
                        figures=list(figs), summary=rows)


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
