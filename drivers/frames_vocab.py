"""Frame vocabulary shared by the drivers, the simulator and the estimator.

Only names and constants live here, no attitude maths: the chip mountings (sensor axes ->
body FRD) and the conventions they assume. ``fusion.frames`` re-exports them and holds the
estimator's rotation code; the simulator (``drivers.sim``) has its own, independent
rotation code (``drivers.sim.rotations``), so the two can check each other. ``drivers``
imports nothing from ``fusion`` (tests/test_drivers_import_rule.py).

- Body frame: FRD (x forward, y right, z down).
- Navigation frame: local NED (x north, y east, z down).
- Sensor frame: the MPU-9150 chip axes. A chip mounted flat, component side up, with its
  x axis pointing forward has y pointing left and z up, so the default mounting rotation
  (sensor -> body) is diag(1, -1, -1).
- Quaternions: Hamilton, scalar first [w, x, y, z], body -> NED (``v_ned = R(q) @ v_body``).
  Euler angles: aerospace ZYX (yaw psi, pitch theta, roll phi).
"""

from __future__ import annotations

import numpy as np

# Sensor (chip) axes -> body FRD, for named mountings (x forward in every case).
MOUNTINGS: dict[str, np.ndarray] = {
    "chip_up_x_forward": np.diag([1.0, -1.0, -1.0]),  # component side up (default)
    "chip_down_x_forward": np.diag([1.0, 1.0, 1.0]),  # component side down: chip axes = FRD
}
DEFAULT_MOUNTING = "chip_up_x_forward"


def mounting_matrix(name: str) -> np.ndarray:
    """Rotation matrix taking sensor-frame vectors to body FRD for a named mounting."""
    try:
        return MOUNTINGS[name].copy()
    except KeyError:
        raise ValueError(f"unknown mounting {name!r}; known: {sorted(MOUNTINGS)}") from None


__all__ = ["DEFAULT_MOUNTING", "MOUNTINGS", "mounting_matrix"]
