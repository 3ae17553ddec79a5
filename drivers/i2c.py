"""The one adapter that opens a real I2C bus. Everything else takes an smbus2-shaped bus."""

from __future__ import annotations


def open_smbus(bus: int | str):
    """Open ``/dev/i2c-N`` (an int N) or a device path as an ``smbus2.SMBus``."""
    from smbus2 import SMBus  # imported only when real hardware is asked for

    return SMBus(bus)
