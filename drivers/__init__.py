"""Sensor drivers: each yields typed, frozen samples with monotonic timestamps.

Only the adapter modules import hardware libraries (smbus2, pyserial); everything else
takes a bus or a port as an argument, so the simulated vehicle in ``drivers.sim`` drives
the very same code the vehicle runs.
"""
