"""The fused navigation estimate handed from fusion to the bridge and the recorder."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime


@dataclass(frozen=True, slots=True)
class NavEstimate:
    """State of the navigator at ``t_mono_ns`` (host monotonic clock of the samples).

    Position is geodetic WGS-84 with altitude above mean sea level; velocity is NED;
    attitude is body FRD -> NED. Accuracies are 1-sigma from the filter covariance.
    """

    t_mono_ns: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    vel_ned_m_s: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # true heading, (-pi, pi], 0 = north, positive clockwise seen from above
    rate_body_rad_s: tuple[float, float, float]  # bias-corrected angular rate, body FRD
    pos_std_ned_m: tuple[float, float, float]
    vel_std_ned_m_s: tuple[float, float, float]
    fix_type: int  # MAVLink GPS_FIX_TYPE the estimate can vouch for (lowered in dead reckoning)
    satellites: int | None
    hdop: float | None
    vdop: float | None
    time_utc: datetime | None  # UTC of this estimate, carried from the last GPS fix time
    heading_valid: bool
    attitude_valid: bool
    dead_reckoning: bool  # no GPS fix fused recently
    profile: str  # "paper" or "robust"
    # 1-sigma of the yaw (rad) from the filter covariance; None where the profile does not
    # estimate it (paper). ``heading_valid`` already says whether the yaw may be used.
    yaw_std_rad: float | None = None

    @property
    def h_acc_m(self) -> float:
        n, e, _ = self.pos_std_ned_m
        return float((n * n + e * e) ** 0.5)

    @property
    def h_acc_axis_m(self) -> float:
        """The larger of the north and east 1-sigma: the per-axis horizontal accuracy that
        PX4's EKF2 takes ``eph`` to be (``pos_var = sq(max(eph, noise))`` on each axis,
        aux_global_position.cpp; the GPS path alike) and ArduPilot's EKF3 takes
        GPS_INPUT.horiz_accuracy to be (``R_OBS[3] = sq(gpsPosAccuracy)``, ``R_OBS[4] =
        R_OBS[3]``: north and east, AP_NavEKF3_PosVelFusion.cpp). ``h_acc_m`` is the
        radial figure (sqrt of the sum), about sqrt(2) x this for equal axes."""
        n, e, _ = self.pos_std_ned_m
        return float(max(n, e))

    @property
    def v_acc_m(self) -> float:
        return float(self.pos_std_ned_m[2])

    @property
    def s_acc_m_s(self) -> float:
        n, e, d = self.vel_std_ned_m_s
        return float((n * n + e * e + d * d) ** 0.5)

    @property
    def s_acc_axis_m_s(self) -> float:
        """The largest of the north, east and down velocity 1-sigma: the per-axis speed
        accuracy ArduPilot's EKF3 takes GPS_INPUT.speed_accuracy to be (the variance of
        each velocity axis, ``AP_NavEKF3_PosVelFusion.cpp``: ``R_OBS[0] = R_OBS[1] =
        sq(gpsSpdAccuracy)``, ``R_OBS[2]`` likewise); scored by ``benchmarks.consistency``
        ("vx"). ``s_acc_m_s`` is the 3-D norm (what GPS_INPUT carries)."""
        return float(max(self.vel_std_ned_m_s))
