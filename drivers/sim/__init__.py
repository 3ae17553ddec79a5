"""Simulated vehicle: truth trajectories, a register-level MPU-9150 + AK8975 on an
smbus2-shaped bus, and an NMEA GPS receiver on a real pseudo-terminal.

Nothing here runs at import; the simulators are driven by an injected monotonic clock.
"""
