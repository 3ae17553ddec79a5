"""Driver-layer exceptions. The service decides whether to retry, degrade or exit."""

from __future__ import annotations


class DriverError(Exception):
    """Base class of every error a driver raises."""


class DeviceNotFound(DriverError):
    """Nothing answered at the address / port (absent, unpowered, wrong bus)."""


class WrongDevice(DeviceNotFound):
    """Something answered, but it is not the expected chip (e.g. WHO_AM_I mismatch)."""


class BusError(DriverError):
    """A bus transaction kept failing after the driver's retries."""
