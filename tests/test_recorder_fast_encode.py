"""encode_imu / encode_mag give exactly the bytes of the generic encode_json path."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from companion.recorder import _fields_of, encode_imu, encode_json, encode_mag
from drivers.samples import ImuFlags, ImuSample, MagSample

_SPECIAL = [0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324,
            -5e-324, 2.2250738585072014e-308, 1e-7, 1e16, 1.0, 123456789.123456789,
            9.80665, 1 / 3, 1e22, 1e-5, 0.1]


def _rand_float(rng: np.random.Generator) -> float:
    r = rng.random()
    if r < 0.3:
        return float(rng.choice(_SPECIAL))
    if r < 0.5:  # any bit pattern (subnormals, NaN payloads, huge/tiny)
        return struct.unpack("<d", rng.bytes(8))[0]
    if r < 0.7:
        return float(rng.normal(0, 1) * 10.0 ** rng.integers(-30, 30))
    return float(rng.normal(0, 20))


def _rand_flags(rng: np.random.Generator):
    v = int(rng.integers(0, 64))
    return ImuFlags(v) if rng.random() < 0.8 else v


def _generic(sample) -> bytes:
    return encode_json(_fields_of(sample))


def test_imu_fast_encoder_equals_generic() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20000):
        s = ImuSample(int(rng.integers(-2**62, 2**63 - 1)),
                      tuple(_rand_float(rng) for _ in range(3)),
                      tuple(_rand_float(rng) for _ in range(3)), _rand_float(rng),
                      _rand_flags(rng), int(rng.integers(0, 2**40)))
        assert encode_imu(s) == _generic(s), s


def test_mag_fast_encoder_equals_generic() -> None:
    rng = np.random.default_rng(8)
    for _ in range(20000):
        s = MagSample(int(rng.integers(0, 2**63 - 1)), tuple(_rand_float(rng) for _ in range(3)),
                      _rand_flags(rng))
        assert encode_mag(s) == _generic(s), s


@pytest.mark.parametrize("sample", [
    ImuSample(1, (np.float64(1.5), 0.0, -0.0), (1, 2, 3), np.float32(20.25), ImuFlags.NONE, 0),
    ImuSample(True, [0.1, 0.2, 0.3], (0.0, 0.0, 0.0), 20, ImuFlags(63), np.int64(5)),
    ImuSample(np.int64(10), np.array([1.0, np.nan, 2.0]), (0.0, math.inf, 0.0), math.nan, 3, 1),
    ImuSample(10, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), 7.0,
              ImuFlags.ACCEL_SATURATED | ImuFlags.TIMESTAMP_RESYNC, 2),
    ImuSample(10, (1e308, 1e308, 1e308), (1e308, 1e308, 1e308), 1e308, 0, 2),  # sum overflows
])
def test_imu_unusual_types_fall_back_to_the_same_bytes(sample) -> None:
    assert encode_imu(sample) == _generic(sample)


@pytest.mark.parametrize("sample", [
    MagSample(5, (np.float64(1.0), 2, -0.0), ImuFlags.MAG_OVERFLOW),
    MagSample(5, [math.nan, 1.0, 2.0], 0),
    MagSample(5, np.array([1.0, 2.0, 3.0]), ImuFlags(48)),
])
def test_mag_unusual_types_fall_back_to_the_same_bytes(sample) -> None:
    assert encode_mag(sample) == _generic(sample)


def test_driver_samples_use_the_fast_path_fields() -> None:
    # The encoder writes the fields in declaration order: a new field must be added there.
    assert [f.name for f in dataclasses.fields(ImuSample)] == \
        ["t_mono_ns", "accel_m_s2", "gyro_rad_s", "temp_c", "flags", "seq"]
    assert [f.name for f in dataclasses.fields(MagSample)] == ["t_mono_ns", "mag_ut", "flags"]
