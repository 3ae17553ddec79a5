"""MAVLink output: pure message building (``messages``) apart from the link (``link``).

Importing this package selects MAVLink 2 for pymavlink: ``MAVLINK20=1`` must be in the
environment *before* ``pymavlink.mavutil`` is first imported, or pymavlink loads the
MAVLink 1 definitions (whose ``GPS_INPUT`` has no ``yaw`` and which cannot sign).
``mavlink_bridge.link`` also re-selects the dialect if pymavlink was imported earlier.
"""

import os

os.environ["MAVLINK20"] = "1"
