"""systemd/config.example.toml lists every key of the config dataclasses, and nothing else."""

import dataclasses
import tomllib
import typing

from companion.config import Config, load_config
from conftest import REPO

EXAMPLE = REPO / "systemd" / "config.example.toml"


def _keys(cls, prefix: str = "") -> set[str]:
    out = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out |= _keys(tp, f"{prefix}{f.name}.")
        else:
            out.add(f"{prefix}{f.name}")
    return out


def _toml_keys(data: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in data.items():
        if isinstance(v, dict) and not prefix:  # a section ([imu]...), not a value table
            out |= _toml_keys(v, f"{k}.")
        else:
            out.add(f"{prefix}{k}")
    return out


def test_example_lists_every_key_and_only_known_ones():
    data = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    want, have = _keys(Config), _toml_keys(data)
    assert want - have == set(), f"keys missing from {EXAMPLE.name}"
    assert have - want == set(), f"unknown keys in {EXAMPLE.name}"
    load_config(EXAMPLE)  # and it is a valid config


def test_example_values_are_the_defaults():
    """Every value shown is the default, but the endpoints (an example wiring)."""
    cfg, default = load_config(EXAMPLE), Config()
    differ = {f"{sec}.{k}" for sec in ("imu", "gps", "fusion", "mavlink", "log", "health", "sim")
              for k, v in dataclasses.asdict(getattr(cfg, sec)).items()
              if v != dataclasses.asdict(getattr(default, sec))[k]}
    assert differ == {"mavlink.endpoints"}, differ  # a serial autopilot + a GCS
