"""``companion replay``: run a fresh navigator over a recorded log, offline.

The daemon writes each raw sample (``/imu/raw``, ``/mag/raw``, ``/gps/fix``) right after
feeding it to the navigator, and ``/nav/state`` each time the navigator's ``estimate()``
was computed (and was not None). Reading the records in file (write) order, not sorted
by log time, therefore gives back the exact sequence of navigator calls: every raw
sample is rebuilt exactly from its JSON (Python's json round-trips floats exactly;
``time_utc`` is the ``datetime.isoformat()`` string the recorder wrote, parsed back by
``datetime.fromisoformat`` to the identical aware UTC datetime, microseconds included),
rotated by the recorded mounting and fed to a new navigator the way the daemon feeds it
(``companion.daemon.NavigatorFeed``: the same IMU integration groups); at each recorded
``/nav/state`` position (and each ``/nav/none``: an ``estimate()`` that gave None live)
``estimate()`` is called and the replayed state is written to the
output with the recorded log time. The output also gets the raw channels (re-encoded
from the rebuilt samples: their bytes are checked against the recorded ones) and
``/sim/truth``, plus the Foxglove channels the recorder derives.

The configuration is the recorded one (MCAP metadata ``companion.config``), or
``--config FILE``; ``--profile`` overrides the fusion profile. With the recorded profile
and configuration, every replayed ``/nav/state`` payload must equal the recorded one
byte for byte: the report says whether it did. The output is deterministic: the same
inputs and configuration give the same bytes (no wall-clock time read). Log and publish
times are the recorded ones: the output is anchored on the recorded ``companion.clock``
anchor (UTC = monotonic + offset), each segment of a rotated run on its own.

A truncated or unclosed log (``.mcap.tmp``) replays what it has: every whole chunk.
Several files (the segments of a rotated run, in order) replay as one run.

As in the daemon, IMU samples flagged ``UNTRUSTED_IMU_FLAGS`` (saturated/stuck) are
not fused. The daemon's one source-health decision that changes the output, GPS
pass-through while the IMU is lost (``estimate()`` not called), is recorded with each
state (``profile = "gps-only"``); at such a state the replay makes the daemon's same
call (``NavSession.pass_through`` at the state's ``t_mono_ns``, from the fixes fed so
far), so these states are reproduced bit for bit too, not copied.

Limit: a raw value that was non-finite was recorded as ``null``; an IMU/mag ``null`` is
fed back as NaN (the navigator rejects it either way), a GPS ``null`` as None.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Iterable, Sequence


from companion.config import Config, config_from_dict, load_config
from companion.health import HealthMonitor
from companion.logtools import WalkResult, iter_messages_robust, run_subcommand
from companion.recorder import (
    TOPIC_GPS,
    TOPIC_IMU,
    TOPIC_LOG,
    TOPIC_MAG,
    TOPIC_NAV,
    TOPIC_NAV_NONE,
    TOPIC_PARAMS,
    TOPIC_TRUTH,
    CLOCK_METADATA,
    McapRecorder,
    encode_imu,
    encode_json,
    encode_mag,
)
from drivers.samples import GpsFix, GpsFixType, ImuFlags, ImuSample, MagSample
from companion.daemon import (
    CALIBRATION_METADATA,
    CONFIG_METADATA,
    NavigatorFeed,
    make_navigator,
    sensor_to_body_maps,
)
from companion.params import apply_to_navigator
from companion.session import NavSession, NoBridge
from fusion.calibration_fit import CalibrationSet
from fusion.frames import mounting_matrix

REPLAY_METADATA = "companion.replay"
GAP_MARK = b" records dropped between "  # companion.sink's gap /log record
RAW_TOPICS = (TOPIC_IMU, TOPIC_MAG, TOPIC_GPS)
PROFILES = ("paper", "robust")


class ReplayError(Exception):
    """The replay could not run (no input, unreadable config, bad profile)."""


@dataclass
class ReplayReport:
    logs: list[Path]
    out: Path
    profile: str = ""
    recorded_profile: str | None = None
    config_source: str = ""  # "recorded", "file", "argument" or "default"
    config_changed: bool = False  # the configuration used differs from the recorded one
    fed: dict[str, int] = field(default_factory=dict)  # raw samples fed, per channel
    states_recorded: int = 0  # /nav/state records in the input (estimate() calls)
    states_written: int = 0  # replayed estimates written (estimate() not None)
    states_none: int = 0  # positions where the replayed estimate() returned None
    states_equal: int = 0  # replayed payload == recorded payload, byte for byte
    states_different: int = 0
    states_passthrough: int = 0  # "gps-only" states (IMU lost live): the pass-through, replayed
    not_fused: int = 0  # IMU samples recorded but not fused (flagged saturated/stuck)
    nones_recorded: int = 0  # /nav/none records: estimate() computed live and None
    nones_different: int = 0  # ... where the replayed estimate() was not None
    first_difference: str | None = None  # "state #i (log_time t): field a != b"
    raw_reencode_mismatches: int = 0  # raw records whose rebuilt sample encodes differently
    undecodable: int = 0  # raw/state records whose JSON could not be rebuilt (skipped)
    params_applied: int = 0  # /params records: live parameter sets applied at their place
    complete: bool = True  # every input had its footer
    stop_reasons: list[str] = field(default_factory=list)  # why a truncated input ended
    # "N records dropped between ..." /log records: the live log's queue overflowed
    # (companion.sink), samples are missing and states after it need not match
    log_gaps: list[str] = field(default_factory=list)

    @property
    def comparable(self) -> bool:
        """Same profile and configuration as recorded: states must be identical."""
        return not self.config_changed and self.profile == (self.recorded_profile or self.profile)

    @property
    def identical(self) -> bool:
        """Every recorded state was replayed and is byte-identical (and no raw mismatch)."""
        return (self.states_equal == self.states_recorded == self.states_written
                and self.nones_different == 0
                and self.raw_reencode_mismatches == 0 and self.undecodable == 0)

    def lines(self) -> list[str]:
        out = [f"replayed {', '.join(str(p) for p in self.logs)} -> {self.out}",
               f"profile {self.profile} (recorded: {self.recorded_profile or 'unknown'}), "
               f"config {self.config_source}" + (" (changed)" if self.config_changed else "")]
        if not self.complete:
            out.append("input truncated: replayed every whole chunk ("
                       + "; ".join(self.stop_reasons) + ")")
        out.append("fed: " + ", ".join(f"{t} {self.fed.get(t, 0)}" for t in RAW_TOPICS)
                   + (f" ({self.not_fused} IMU samples not fused: flagged)"
                      if self.not_fused else ""))
        for gap in self.log_gaps:
            out.append(f"log gap (states after it need not match): {gap}")
        if self.states_passthrough:
            out.append(f"{self.states_passthrough} gps-only states (IMU lost live) "
                       "replayed from the fixes")
        if self.params_applied:
            out.append(f"{self.params_applied} live parameter set(s) applied where the run applied them")
        out.append(f"states: {self.states_written} written at {self.states_recorded} recorded "
                   f"positions ({self.states_none} None)"
                   + (f"; {self.nones_recorded} recorded None calls "
                      f"({self.nones_different} not None)" if self.nones_recorded else ""))
        if self.comparable:
            verdict = "IDENTICAL" if self.identical else "DIFFERENT"
            out.append(f"vs recorded: {verdict}: {self.states_equal} equal, "
                       f"{self.states_different} different"
                       + (f"; first: {self.first_difference}" if self.first_difference else ""))
        else:
            out.append(f"vs recorded (profile/config changed): {self.states_equal} equal, "
                       f"{self.states_different} different")
        if self.raw_reencode_mismatches or self.undecodable:
            out.append(f"raw: {self.raw_reencode_mismatches} re-encoding mismatches, "
                       f"{self.undecodable} undecodable records")
        return out


# --- rebuilding the samples -------------------------------------------------------------
def _f(v: Any) -> Any:
    """A recorded IMU/mag number: null (non-finite when recorded) -> NaN, else as is."""
    return float("nan") if v is None else v


def _vec_f(v: Sequence) -> tuple:
    return tuple(_f(x) for x in v)


def parse_time_utc(v: str | None) -> datetime | None:
    """The recorder's ``datetime.isoformat()`` string back to the identical datetime."""
    return None if v is None else datetime.fromisoformat(v)


def imu_from_json(d: dict) -> ImuSample:
    return ImuSample(t_mono_ns=d["t_mono_ns"], accel_m_s2=_vec_f(d["accel_m_s2"]),
                     gyro_rad_s=_vec_f(d["gyro_rad_s"]), temp_c=_f(d["temp_c"]),
                     flags=ImuFlags(d["flags"]), seq=d["seq"])


def mag_from_json(d: dict) -> MagSample:
    return MagSample(t_mono_ns=d["t_mono_ns"], mag_ut=_vec_f(d["mag_ut"]),
                     flags=ImuFlags(d["flags"]))


def gps_from_json(d: dict) -> GpsFix:
    ft = d["fix_type"]
    vel = d.get("vel_ned_m_s")
    return GpsFix(
        t_mono_ns=d["t_mono_ns"],
        time_utc=parse_time_utc(d.get("time_utc")),
        fix_type=GpsFixType(ft) if ft in GpsFixType._value2member_map_ else ft,
        lat_deg=d.get("lat_deg"), lon_deg=d.get("lon_deg"), alt_msl_m=d.get("alt_msl_m"),
        geoid_sep_m=d.get("geoid_sep_m"),
        vel_ned_m_s=None if vel is None else tuple(vel),
        speed_m_s=d.get("speed_m_s"), course_deg=d.get("course_deg"),
        satellites=d.get("satellites"), hdop=d.get("hdop"), vdop=d.get("vdop"),
        h_acc_m=d.get("h_acc_m"), v_acc_m=d.get("v_acc_m"), s_acc_m_s=d.get("s_acc_m_s"),
        source=d.get("source", ""),
    )


_REBUILD = {TOPIC_IMU: imu_from_json, TOPIC_MAG: mag_from_json, TOPIC_GPS: gps_from_json}


# --- the navigator, as the daemon builds and feeds it -----------------------------------
GPS_ONLY_PROFILE = "gps-only"  # the daemon's pass-through estimate while the IMU is lost


def state_from_json(d: dict):
    """A recorded ``/nav/state`` back to the ``NavEstimate`` (exact, as the raw samples)."""
    from fusion.estimate import NavEstimate

    names = {f.name for f in dataclasses.fields(NavEstimate)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
    kw["time_utc"] = parse_time_utc(kw.get("time_utc"))
    return NavEstimate(**kw)


def _config_json(cfg: Config) -> str:
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


def _first_difference(recorded: bytes, replayed: bytes) -> str:
    try:
        a, b = json.loads(recorded), json.loads(replayed)
    except ValueError:
        return "payload not JSON"
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<absent>") != b.get(k, "<absent>"):
            return f"{k}: recorded {a.get(k, '<absent>')!r} != replayed {b.get(k, '<absent>')!r}"
    return "same values, different bytes"


def _records(logs: Iterable[Path], report: ReplayReport):
    """(kind, payload) over every input in order: ("metadata", Metadata) or
    ("message", (topic, Message))."""
    for log in logs:
        walk = WalkResult()
        for ch, record in iter_messages_robust(log, walk, with_metadata=True):
            if ch is None:
                yield "metadata", record
            else:
                yield "message", (ch.topic, record)
        if walk.header is None:
            raise ReplayError(f"{log}: not an MCAP file ({walk.stop_error or 'empty'})")
        if not walk.footer:
            report.complete = False
            report.stop_reasons.append(f"{log.name}: {walk.stop_error or 'end of file'}")


class _CheckedRecorder:
    """The output recorder as the session (``companion.session.NavSession``) writes the
    raw samples into it: each sample encoded once, by the recorder's own encoder,
    checked against the recorded bytes (``expected``, set before each sample) and
    written as it is. Replay's one difference on the raw path, injected."""

    def __init__(self, rec: McapRecorder, report: ReplayReport) -> None:
        self.rec = rec
        self.report = report
        self.expected = b""

    def _check(self, ok: bool, data: bytes) -> bool:
        if not ok:  # pragma: no cover - writer refused
            self.report.undecodable += 1
        if data != self.expected:
            self.report.raw_reencode_mismatches += 1
        return ok

    def write_imu(self, item, lt: int) -> bool:
        data = encode_imu(item)
        return self._check(self.rec.write_encoded(TOPIC_IMU, data, lt, item.t_mono_ns), data)

    def write_mag(self, item, lt: int) -> bool:
        data = encode_mag(item)
        return self._check(self.rec.write_encoded(TOPIC_MAG, data, lt, item.t_mono_ns), data)

    def write_gps(self, item, lt: int) -> bool:
        ok = self.rec.write_gps(item, lt)  # (+ the derived /gps/location)
        return self._check(ok, _reencode(TOPIC_GPS, item))


# --- replay -------------------------------------------------------------------------------
def replay(
    log: Path | Sequence[Path],
    out: Path,
    *,
    profile: str | None = None,
    config: Config | None = None,
    config_source: str | None = None,
) -> ReplayReport:
    """Replay ``log`` (one file, or the ordered segments of one run) into ``out``.

    ``config``: the configuration to use instead of the recorded one (``config_source``
    names where it came from, for the report). ``profile``: "paper" or "robust",
    overriding the configuration's fusion profile."""
    logs = [Path(log)] if isinstance(log, (str, Path)) else [Path(p) for p in log]
    if not logs:
        raise ReplayError("no input log")
    for p in logs:
        if not p.is_file():
            raise ReplayError(f"{p}: no such file")
    if profile is not None and profile not in PROFILES:
        raise ReplayError(f"profile must be one of {', '.join(PROFILES)}; got {profile!r}")
    out = Path(out)
    out_final = out if out.suffix == ".mcap" else out.with_name(out.name + ".mcap")
    if any(out_final.resolve() == p.resolve() for p in logs):
        raise ReplayError("output must differ from the input")
    report = ReplayReport(logs=logs, out=out_final)

    recorded_cfg: Config | None = None
    recorded_json: str | None = None
    nav = feed = rec = session = checked = run_cfg = None
    calibration = None  # the recorded installation calibration (metadata), if any
    # the recorded clock anchor (metadata companion.clock): the output is anchored the same
    # way, so it has the recorded log and publish times (UTC); 0 for logs before anchors
    anchor: tuple[int, int] | None = None
    off = 0  # recorded log_time - monotonic

    def start() -> None:
        nonlocal nav, feed, rec, session, checked, run_cfg
        if config is not None:
            cfg, report.config_source = config, config_source or "argument"
        elif recorded_cfg is not None:
            cfg, report.config_source = recorded_cfg, "recorded"
        else:
            cfg, report.config_source = Config(), "default (no recorded config)"
        if profile is not None:
            cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion,
                                                                      profile=profile))
        run_cfg = cfg
        report.profile = cfg.fusion.profile
        report.recorded_profile = recorded_cfg.fusion.profile if recorded_cfg else None
        used_json = _config_json(cfg)
        # compared as parsed (defaults filled in): a log from before a config key existed
        # (e.g. [live]) is not "changed" because its JSON lacks the key
        report.config_changed = recorded_cfg is None or used_json != _config_json(recorded_cfg)
        nav = make_navigator(cfg, calibration)
        feed = NavigatorFeed.for_config(
            nav, sensor_to_body_maps(mounting_matrix(cfg.imu.mounting), calibration), cfg)
        rec = McapRecorder(out_final, clock_anchor=anchor)
        if rec.failed:
            raise ReplayError(f"{out_final}: {rec.failure_reason}")
        from companion import __version__

        rec.write_metadata(CONFIG_METADATA, {"config_json": used_json,
                                             "companion_version": __version__})
        rec.write_metadata(REPLAY_METADATA, {
            "source": ",".join(p.name for p in logs),
            "profile": cfg.fusion.profile,
            "config_source": report.config_source,
        })
        # the daemon's session feeds and records the raw samples; no bridge (nothing is
        # published) and the states are replayed at their recorded positions (below)
        checked = _CheckedRecorder(rec, report)
        session = NavSession(nav=nav, feed=feed, bridge=NoBridge(), rec=checked,
                             health=HealthMonitor(cfg.health.imu_stale_s,
                                                  cfg.health.gps_stale_s, 0),
                             clock_ns=lambda: 0, t_start_ns=0,
                             gps_stale_s=cfg.health.gps_stale_s)

    try:
        for kind, payload in _records(logs, report):
            if kind == "metadata":
                if payload.name == CLOCK_METADATA and payload.metadata.get("event") == "anchor":
                    md = payload.metadata
                    anchor = (int(md["wall_ns"]), int(md["mono_ns"]))
                    off = anchor[0] - anchor[1]
                    if rec is not None and rec.clock_offset_ns != off:  # a later segment's
                        rec.set_clock_anchor(*anchor, reason=md.get("reason", "segment"))
                if payload.name == CALIBRATION_METADATA and nav is None:
                    text = payload.metadata.get("calibration_json", "")
                    calibration = CalibrationSet.from_dict(json.loads(text)) if text else None
                if payload.name == CONFIG_METADATA and recorded_cfg is None and nav is None:
                    recorded_json = payload.metadata.get("config_json")
                    try:
                        recorded_cfg = config_from_dict(json.loads(recorded_json))
                    except Exception as e:  # noqa: BLE001 - reported, replay can go on
                        if config is None:
                            raise ReplayError(f"recorded config unreadable: {e}") from e
                continue
            topic, msg = payload
            lt = msg.log_time - off  # the monotonic receive time
            if topic not in _REBUILD and topic not in (TOPIC_NAV, TOPIC_NAV_NONE,
                                                       TOPIC_TRUTH, TOPIC_PARAMS):
                if topic == TOPIC_LOG and GAP_MARK in msg.data:
                    try:
                        report.log_gaps.append(json.loads(msg.data)["text"])
                    except (ValueError, KeyError, TypeError):
                        report.log_gaps.append("(unreadable)")
                continue
            if nav is None:
                start()
            if topic in _REBUILD:
                try:
                    item = _REBUILD[topic](json.loads(msg.data))
                except (ValueError, KeyError, TypeError):
                    report.undecodable += 1
                    continue
                checked.expected = msg.data
                session.on_sample(item, lt)
                session.write_fed()  # at once: the file order is the order fed
            elif topic == TOPIC_NAV:
                report.states_recorded += 1
                try:
                    recorded = json.loads(msg.data)
                except ValueError:
                    recorded = {}
                passthrough = recorded.get("profile") == GPS_ONLY_PROFILE
                if passthrough:
                    # IMU lost live (the decision, recorded with the state): the daemon
                    # passed the GPS through at t_mono_ns; the same call from the fixes fed
                    report.states_passthrough += 1
                    t_state = recorded.get("t_mono_ns")
                    est = session.pass_through(int(t_state)) if isinstance(t_state, int) else None
                else:
                    est = nav.estimate()
                if est is None:
                    report.states_none += 1
                    report.states_different += 1
                    if report.first_difference is None:
                        report.first_difference = (f"state #{report.states_recorded} "
                                                   f"(log_time {msg.log_time}): replayed None")
                    continue
                data = encode_json(McapRecorder.state_payload(est))
                rec.write_state(est, lt, encoded=data)
                report.states_written += 1
                if data == msg.data:
                    report.states_equal += 1
                else:
                    report.states_different += 1
                    if report.first_difference is None:
                        report.first_difference = (
                            f"state #{report.states_recorded} (log_time {msg.log_time}): "
                            + _first_difference(msg.data, data))
            elif topic == TOPIC_NAV_NONE:  # estimate() was computed live and was None
                report.nones_recorded += 1
                est = nav.estimate()
                if est is None:
                    rec.write_no_state(lt, nav.status.phase)
                else:
                    report.nones_different += 1
                    if report.first_difference is None:
                        report.first_difference = (f"/nav/none (log_time {msg.log_time}): "
                                                   "replayed an estimate")
            elif topic == TOPIC_PARAMS:  # a live parameter set: the navigator changes here
                try:
                    change = json.loads(msg.data)
                    apply_to_navigator(nav, change["key"], change["value"], run_cfg)
                except (ValueError, KeyError, TypeError) as e:
                    report.undecodable += 1
                    if report.first_difference is None:
                        report.first_difference = f"/params (log_time {msg.log_time}) not applied: {e}"
                    continue
                report.params_applied += 1
                rec.write_encoded(TOPIC_PARAMS, msg.data, lt, lt)
            else:  # /sim/truth, copied as recorded (the bytes, not decoded)
                rec.write_encoded(TOPIC_TRUTH, msg.data, lt, msg.publish_time - off)
        if nav is None:
            start()  # no message at all: an empty output, still a valid MCAP
    finally:
        if rec is not None:
            summary = rec.close()
            if summary["failed"]:
                raise ReplayError(f"{out_final}: {summary['failure_reason']}")
    if session is not None:
        s = session.summary
        report.not_fused = s.imu_rejected
        report.fed = {TOPIC_IMU: s.imu_samples - s.imu_rejected, TOPIC_MAG: s.mag_samples,
                      TOPIC_GPS: s.gps_fixes}
    else:
        report.fed = {t: 0 for t in RAW_TOPICS}
    return report


def _reencode(topic: str, item) -> bytes:
    return encode_json({f.name: getattr(item, f.name) for f in dataclasses.fields(item)})


# --- command line -------------------------------------------------------------------------
def _cmd_replay(args) -> int:
    cfg = None
    source = None
    if args.config:
        from companion.config import ConfigError

        try:
            cfg = load_config(args.config)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        source = f"file {args.config}"
    try:
        report = replay([Path(p) for p in args.logs], Path(args.output), profile=args.profile,
                        config=cfg, config_source=source)
    except (ReplayError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for line in report.lines():
        print(line)
    if args.check and not (report.comparable and report.identical):
        return 2
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``replay LOG.mcap [LOG2.mcap ...] [--config FILE] [--profile paper|robust]
    -o OUT.mcap`` on an ``add_subparsers()`` object; the command is ``args.func``."""
    p = subparsers.add_parser(
        "replay", help="re-run the navigator over a recorded log",
        description="Feed the raw samples of a recorded MCAP log (in file order) to a fresh "
                    "navigator and write the replayed /nav/state at each recorded position. "
                    "With the recorded profile and config the states must be identical.")
    p.add_argument("logs", nargs="+", metavar="LOG.mcap",
                   help="the log (several: the segments of one rotated run, in order)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML config to use instead of the one recorded in the log")
    p.add_argument("--profile", choices=PROFILES, default=None,
                   help="fusion profile (default: the config's)")
    p.add_argument("-o", "--output", metavar="OUT.mcap", required=True, help="output log")
    p.add_argument("--check", action="store_true",
                   help="exit 2 unless every replayed state equals the recorded one")
    p.set_defaults(func=_cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m companion.replay LOG.mcap -o OUT.mcap``."""
    return run_subcommand(add_parser, "replay", argv)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["ReplayError", "ReplayReport", "add_parser", "main", "replay"]
