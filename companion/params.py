"""The settings a field engineer tunes, as MAVLink parameters of component 191.

``PARAMS`` maps each parameter (a name of at most 16 characters, grouped by prefix) to
one configuration key, its MAV_PARAM_TYPE and its unit on the wire. A value set from a
ground station is validated by the same rules as the TOML file (``companion.config``:
the candidate configuration is built and checked whole, so a range, a choice or a
cross-key rule refuses it with the same reason ``run`` would give), kept in the overrides
file in the service's state directory (``mavlink.params_file``; the user's TOML is never
rewritten), then applied live where that is safe (``live``), otherwise kept for the next
start. The configuration plus the overrides is what every start uses
(``apply_overrides``), and ``companion run --check`` shows both.

A set back to the TOML's value removes the override. An override the daemon cannot use
(an unknown key after an upgrade, a value the TOML's other keys now make invalid, a
corrupt file) is skipped and reported; it never stops a start.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from companion.config import Config, ConfigError, config_from_dict
from mavlink_bridge.params import (
    C_CAST_EXACT_MAX,
    INTEGER_PARAM_TYPES,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_PARAM_TYPE_UINT8,
    SetOutcome,
)

OVERRIDES_VERSION = 1
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6
MIB = 1024 * 1024
REAL32_SIGNIFICANT_DIGITS = 7  # a float32 carries ~7.2 decimal digits: 8.3 stays 8.3


@dataclass(frozen=True)
class ParamDef:
    """One parameter: ``name`` on the wire, ``key`` in the configuration, ``mav_type``;
    ``scale``: wire value = config value x scale (GPS_LAT_MS is milliseconds of the
    config's seconds); ``choices``: a string setting sent as its index; ``zero_is``: the
    config value a wire 0 stands for (MAV_SYSID 0 = "auto"); ``live``: applied at once."""

    name: str
    key: str
    mav_type: int
    live: bool
    doc: str
    scale: float = 1.0
    choices: tuple[str, ...] | None = None
    zero_is: str | None = None

    def to_wire(self, config_value) -> float:
        if self.choices is not None:
            return float(self.choices.index(config_value))
        if self.zero_is is not None and config_value == self.zero_is:
            return 0.0
        if isinstance(config_value, bool):
            return 1.0 if config_value else 0.0
        return float(config_value) * self.scale

    def to_config(self, value: float, like):
        """The config value for wire ``value`` (``like``: the current config value, for
        its type); ``ValueError`` saying why it cannot be one."""
        integral = self.mav_type in INTEGER_PARAM_TYPES
        if integral and value != math.floor(value):
            raise ValueError(f"expected a whole number, got {value:g}")
        if integral and abs(value) >= C_CAST_EXACT_MAX:
            raise ValueError(f"{value:g} is beyond what the parameter can carry")
        if self.choices is not None:
            i = int(value)
            if not 0 <= i < len(self.choices):
                names = ", ".join(f"{k} {c}" for k, c in enumerate(self.choices))
                raise ValueError(f"expected one of {names}, got {value:g}")
            return self.choices[i]
        if self.zero_is is not None and value == 0:
            return self.zero_is
        if isinstance(like, bool):
            if value not in (0.0, 1.0):
                raise ValueError(f"expected 0 or 1, got {value:g}")
            return value == 1.0
        x = value / self.scale
        if isinstance(like, int) or integral:
            return int(round(x))
        return float(f"{x:.{REAL32_SIGNIFICANT_DIGITS}g}")


_F, _I, _U8 = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_UINT8

# In index order: the order a ground station lists them. Append new ones at the end of
# their group; an index is stable within a run only, names are the identity.
PARAMS: tuple[ParamDef, ...] = (
    ParamDef("FUS_DECL_DEG", "fusion.declination_deg", _F, True,
             "magnetic declination, deg east (used while FUS_DECL_SRC is 0)"),
    ParamDef("FUS_DECL_SRC", "fusion.declination_source", _U8, False,
             "declination source: 0 configured (FUS_DECL_DEG), 1 World Magnetic Model",
             choices=("configured", "wmm")),
    ParamDef("FUS_HDG_MAX", "fusion.heading_max_std_deg", _F, True,
             "robust: the yaw is sent only while its 1-sigma is below this, deg"),
    ParamDef("FUS_CAL_S", "fusion.calibration_s", _F, False, "at-rest calibration at start, s"),
    ParamDef("FUS_UPD_HZ", "fusion.update_rate_hz", _F, False, "navigator steps per second"),
    ParamDef("FUS_PROFILE", "fusion.profile", _U8, False, "0 paper, 1 robust",
             choices=("paper", "robust")),
    ParamDef("FUS_CORE", "fusion.core", _U8, False, "0 auto, 1 compiled, 2 reference",
             choices=("auto", "compiled", "reference")),
    ParamDef("GPS_LAT_MS", "fusion.gps_latency_s", _F, False,
             "receiver output delay: a fix is fused this long before its arrival, ms",
             scale=1000.0),
    ParamDef("GPS_BAUD", "gps.baudrate", _I, False, "receiver UART rate (0: detect)"),
    ParamDef("GPS_UBX_HZ", "gps.ubx_rate_hz", _F, False,
             "u-blox: configure this measurement rate on open (0: leave it)"),
    ParamDef("IMU_RATE_HZ", "imu.sample_rate_hz", _F, False, "MPU-9150 sample rate, Hz"),
    ParamDef("IMU_ACC_RNG", "imu.accel_range_g", _I, False, "accelerometer range: 2, 4, 8, 16 g"),
    ParamDef("IMU_GYR_RNG", "imu.gyro_range_dps", _I, False,
             "gyro range: 250, 500, 1000, 2000 deg/s"),
    ParamDef("IMU_DLPF", "imu.dlpf_cfg", _I, False, "CONFIG.DLPF_CFG 0..6"),
    ParamDef("IMU_MAG_HZ", "imu.mag_rate_hz", _F, False, "AK8975 measurement rate, Hz"),
    ParamDef("MAV_ATT_HZ", "mavlink.attitude_rate_hz", _F, True, "ATTITUDE rate, Hz"),
    ParamDef("MAV_GPS_HZ", "mavlink.gps_input_rate_hz", _F, True,
             "position message rate (GPS_INPUT, HIL_GPS, ...), Hz"),
    ParamDef("MAV_HB_HZ", "mavlink.heartbeat_rate_hz", _F, True, "HEARTBEAT rate, Hz"),
    ParamDef("MAV_GPS_ID", "mavlink.gps_id", _I, True,
             "GPS_INPUT.gps_id / HIL_GPS.id: the autopilot's GPS slot, zero-based"),
    ParamDef("MAV_AGP_ID", "mavlink.px4_aux_global_position_id", _I, False,
             "px4: GLOBAL_POSITION_SENSOR id (= EKF2_AGP0_ID; 0 not sent)"),
    ParamDef("MAV_SYSID", "mavlink.system_id", _I, False, "system id (0: the autopilot's)",
             zero_is="auto"),
    ParamDef("HLT_IMU_STALE", "health.imu_stale_s", _F, True,
             "no IMU sample for longer: IMU lost, ATTITUDE stops, s"),
    ParamDef("HLT_GPS_STALE", "health.gps_stale_s", _F, True,
             "no GPS fix for longer: GPS lost, s"),
    ParamDef("LIVE_PORT", "live.port", _I, False, "Foxglove live view port (0: off)"),
    ParamDef("LOG_ENABLE", "log.enabled", _U8, False, "record MCAP logs: 0 off, 1 on"),
    ParamDef("LOG_MAX_MB", "log.max_bytes", _I, False, "a new log file after this size, MiB",
             scale=1.0 / MIB),
    ParamDef("LOG_MAX_S", "log.max_duration_s", _F, False, "a new log file after this long, s"),
)
BY_NAME = {p.name: p for p in PARAMS}
BY_KEY = {p.key: p for p in PARAMS}


def config_value(cfg: Config, key: str):
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def with_values(cfg: Config, values: dict[str, object]) -> Config:
    """``cfg`` with dotted ``values`` replaced, validated whole (``ConfigError``)."""
    data = dataclasses.asdict(cfg)
    for key, value in values.items():
        section, name = key.split(".")
        data[section][name] = value
    return config_from_dict(data)


# -- the overrides file ---------------------------------------------------------------------
def load_overrides(path: str | Path) -> tuple[dict[str, object], list[str]]:
    """(dotted key -> value, problems) from the overrides file; a missing file is no
    overrides, an unreadable or corrupt one is reported and read as none."""
    if not path:
        return {}, []
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}, []
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return {}, [f"{p}: ignored, cannot be read: {exc}"]
    if not isinstance(data, dict) or not isinstance(data.get("overrides"), dict):
        return {}, [f"{p}: ignored, expected {{\"version\": {OVERRIDES_VERSION}, \"overrides\": {{...}}}}"]
    if data.get("version") != OVERRIDES_VERSION:
        return {}, [f"{p}: ignored, version {data.get('version')!r} (this daemon reads {OVERRIDES_VERSION})"]
    return dict(data["overrides"]), []


def save_overrides(path: str | Path, overrides: dict[str, object]) -> None:
    """Replace the overrides file whole (``companion.atomic``); ``OSError`` on failure."""
    from companion.atomic import write_atomic

    params = {BY_KEY[k].name: k for k in overrides if k in BY_KEY}
    write_atomic(Path(path), {"version": OVERRIDES_VERSION, "overrides": dict(sorted(overrides.items())),
                              "parameters": params})


@dataclass
class Overrides:
    """What a start made of the overrides file: the ``applied`` ones (key -> value),
    the ones ``skipped`` (key -> reason), file-level ``problems``, and the TOML's
    configuration they were applied to (``base``)."""

    path: str
    base: Config
    applied: dict[str, object] = dataclasses.field(default_factory=dict)
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)
    problems: list[str] = dataclasses.field(default_factory=list)

    def applied_lines(self) -> list[str]:
        """One line per override in force, beside the TOML's value."""
        out = []
        for key, value in self.applied.items():
            p = BY_KEY[key]
            out.append(f"{p.name} = {p.to_wire(value):g} ({key} = {value!r}; "
                       f"the config has {config_value(self.base, key)!r})")
        return out

    def skipped_lines(self) -> list[str]:
        """One line per override that could not be used, with why."""
        return [f"{key}: override skipped: {reason}" for key, reason in self.skipped.items()]

    def lines(self) -> list[str]:
        """Every problem, override and skipped override, for the log."""
        return self.problems + self.applied_lines() + self.skipped_lines()


def apply_overrides(cfg: Config, path: str | None = None) -> tuple[Config, Overrides]:
    """``cfg`` (the TOML's) with the overrides file's values applied one at a time, each
    validated with those before it; the ones that cannot be used are skipped."""
    path = cfg.mavlink.params_file if path is None else path
    raw, problems = load_overrides(path)
    report = Overrides(str(path), cfg, problems=problems)
    current = cfg
    for key, value in raw.items():
        if key not in BY_KEY:
            report.skipped[key] = "not a parameter of this version"
            continue
        try:
            current = with_values(current, {key: value})
        except ConfigError as exc:
            report.skipped[key] = str(exc)
            continue
        report.applied[key] = config_value(current, key)
    return current, report


# -- what a live set changes in the navigator (the daemon, and companion replay) -----------------
def apply_to_navigator(nav, key: str, value, cfg: Config) -> str | None:
    """Apply a live parameter that changes the navigator's output (the declination, the
    heading limit) to ``nav``; a note when it is not used. One place for both the daemon
    and ``companion replay`` (which reads the set from the log's ``/params``), so a replay
    changes the navigator at the same point as the run did."""
    if key == "fusion.declination_deg":
        if cfg.fusion.declination_source != "configured":
            return "FUS_DECL_SRC is 1: the World Magnetic Model's value stays in use"
        nav.set_declination_deg(value)
        return None
    if key == "fusion.heading_max_std_deg":
        if not hasattr(nav, "set_heading_max_std_deg"):
            return "not used by the paper profile"
        nav.set_heading_max_std_deg(value)
        return None
    raise KeyError(key)


NAVIGATOR_KEYS = frozenset({"fusion.declination_deg", "fusion.heading_max_std_deg"})


# -- the provider the parameter server asks ----------------------------------------------------
LiveApply = Callable[[object, Config], "str | None"]


class ParamTable:
    """``mavlink_bridge.params.ParamProvider`` over the configuration: values from the
    configuration in force (TOML + overrides); a set validated whole, saved to the
    overrides file, then applied by ``live[key](value, new_cfg)`` (which may return a
    note) or kept for the next start. A value that cannot be saved is not taken."""

    def __init__(self, cfg: Config, base: Config, path: str,
                 live: dict[str, LiveApply] | None = None,
                 overrides: dict[str, object] | None = None,
                 on_set: Callable[[str, SetOutcome], None] | None = None) -> None:
        self.cfg = cfg  # in force now, or stored for the next start
        self.base = base  # the TOML's
        self.path = path
        self.live = dict(live or {})
        self.overrides = dict(overrides or {})
        self.restart_needed: dict[str, object] = {}  # key -> value stored, not yet in force
        self._running = cfg  # what this run started with (restart-needed keys)
        self.on_set = on_set  # told of every set, taken or not (the daemon logs it)

    def names(self) -> list[str]:
        return [p.name for p in PARAMS]

    def value(self, name: str) -> float:
        p = BY_NAME[name]
        return p.to_wire(config_value(self.cfg, p.key))

    def mav_type(self, name: str) -> int:
        return BY_NAME[name].mav_type

    def set(self, name: str, value: float, mav_type: int) -> SetOutcome:
        outcome = self._set(name, value)
        if self.on_set is not None:
            self.on_set(name, outcome)
        return outcome

    def _set(self, name: str, value: float) -> SetOutcome:
        p = BY_NAME[name]
        old = self.value(name)
        current = config_value(self.cfg, p.key)
        try:
            new_value = p.to_config(value, current)
            new_cfg = with_values(self.cfg, {p.key: new_value})
        except (ValueError, ConfigError) as exc:
            reason = exc.reason if isinstance(exc, ConfigError) else str(exc)
            return SetOutcome(False, old, f"{name} not set: {reason}"[:200], MAV_SEVERITY_WARNING)
        overrides = dict(self.overrides)
        if new_value == config_value(self.base, p.key):
            overrides.pop(p.key, None)  # back to the TOML's value: no override
        else:
            overrides[p.key] = new_value
        try:
            save_overrides(self.path, overrides)
        except OSError as exc:
            return SetOutcome(False, old, f"{name} not set: cannot save {self.path}: "
                                          f"{exc.strerror or exc}", MAV_SEVERITY_WARNING)
        self.overrides = overrides
        self.cfg = new_cfg
        wire = self.value(name)
        if p.live and p.key in self.live:
            note = self.live[p.key](new_value, new_cfg)
            return SetOutcome(True, wire, f"{name} = {wire:g}" + (f" ({note})" if note else ""),
                              MAV_SEVERITY_INFO)
        if new_value == config_value(self._running, p.key):
            self.restart_needed.pop(p.key, None)
            return SetOutcome(True, wire, f"{name} = {wire:g}", MAV_SEVERITY_INFO)
        self.restart_needed[p.key] = new_value
        return SetOutcome(True, wire, f"{name} = {wire:g} (restart to apply)", MAV_SEVERITY_NOTICE)
