"""Truth trajectories for the simulated vehicle.

A trajectory is a smooth kinematic path valid for every ``t_s >= 0``: position is C2
(acceleration continuous), angular rate is continuous. Each scenario rests level for
``REST_S`` seconds (so the fusion can calibrate sensor biases), then moves; looping
scenarios repeat their lap forever.

Paths are loops of straights and right turns. A turn is a clothoid ramp (curvature rising
linearly with arc length), a circular arc, and a mirrored ramp, so curvature, hence
yaw rate and lateral acceleration, is continuous. Speed changes follow a cubic smoothstep
in time, so the along-track acceleration is continuous too.

``state(t)`` evaluates one instant; ``states(t_array)`` evaluates many in one vectorised
pass (the IMU model's batches), the same formulas as polynomials in the local arc
length / time, equal to ``state`` to rounding.

Frames: NED about the trajectory origin (the vehicle's start point), body FRD, quaternion
scalar-first body -> NED. Yaw 0 = north, positive clockwise seen from above. The vehicle
stays level (roll = pitch = 0), so the body rate is (0, 0, yaw rate) exactly.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from drivers.sim.rotations import AXIS_Z, quat_from_axis_angle

REST_S = 8.0  # initial stand-still, level, for bias calibration

TENNIS_COURT_LENGTH_M = 23.77  # doubles court
TENNIS_COURT_WIDTH_M = 10.97
WALK_SPEED_M_S = 1.4
WALK_TURN_RADIUS_M = 1.5  # radius of the circular part of a walker's corner (peak 53 deg/s)
WALK_CLOTHOID_M = 1.0  # curvature ramp length on each side of that arc (a ~2.4 s turn)
WALK_START_ACCEL_S = 2.0  # time from rest to walking speed
WALK_BOB_FREQ_HZ = 1.8  # step frequency
WALK_BOB_RAMP_S = 1.0  # the bob fades in over this long after the walk starts

CAR_LOOP_NORTH_M = 300.0
CAR_LOOP_EAST_M = 150.0
CAR_CRUISE_M_S = 15.0
CAR_TURN_M_S = 10.0
CAR_TURN_RADIUS_M = 25.0
CAR_CLOTHOID_M = 10.0
CAR_MEAN_ACCEL_M_S2 = 2.0  # mean along-track acceleration of a speed change

# 16-point Gauss-Legendre rule on [-1, 1] for the position integral inside clothoid ramps.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)

# Vectorised evaluation (``states``): polynomials as powers @ coefficients.
_POW = np.arange(6.0)
_GL_U = 0.5 * (_GL_X + 1.0)  # the rule's nodes on [0, 1]
# Heading terms (c0, c1 sigma, c2 sigma^2) -> (psi, psi / 2, psi at the 16 nodes x = sigma u).
_HEADING_COLS = np.hstack([np.array([[1.0, 0.5]] * 3), np.vstack([np.ones(16), _GL_U, _GL_U**2])])
_LAP_ANGLES = np.array([2.0 * math.pi, math.pi])  # a lap's turn in psi, psi / 2


@dataclass(frozen=True, slots=True)
class TruthState:
    """Kinematic truth at ``t_s`` seconds after the trajectory origin."""

    t_s: float
    pos_ned_m: np.ndarray  # (3,) NED offset from the start point
    vel_ned_m_s: np.ndarray  # (3,)
    acc_ned_m_s2: np.ndarray  # (3,) kinematic acceleration (gravity not included)
    quat_wxyz: np.ndarray  # (4,) body FRD -> NED
    rate_body_rad_s: np.ndarray  # (3,) body FRD angular rate


class Trajectory(Protocol):
    """What the simulators need from a trajectory.

    A trajectory may also have ``states(t_s) -> TruthStates``: ``state`` at an array of
    instants in one vectorised pass, equal to it to rounding (``LoopTrajectory`` and
    ``StaticTrajectory`` do); users fall back to ``state`` per instant without it."""

    @property
    def duration_s(self) -> float:
        """Length of the scripted part (rest + at least one lap); state() is valid beyond."""

    def state(self, t_s: float) -> TruthState:
        """Truth at ``t_s`` (>= 0; negative times are clamped to 0, at rest)."""


@dataclass(frozen=True, slots=True)
class TruthStates:
    """``TruthState`` at n instants, stacked: ``t_s`` (n,), the vectors (n, 3), quat (n, 4).
    The arrays may be views of one buffer: treat them as read-only."""

    t_s: np.ndarray
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    acc_ned_m_s2: np.ndarray
    quat_wxyz: np.ndarray
    rate_body_rad_s: np.ndarray

    @classmethod
    def stack(cls, states: Sequence[TruthState]) -> "TruthStates":
        """The states of a list of ``TruthState`` (what ``states`` equals to rounding)."""
        return cls(
            t_s=np.array([s.t_s for s in states], dtype=float),
            pos_ned_m=np.array([s.pos_ned_m for s in states], dtype=float).reshape(-1, 3),
            vel_ned_m_s=np.array([s.vel_ned_m_s for s in states], dtype=float).reshape(-1, 3),
            acc_ned_m_s2=np.array([s.acc_ned_m_s2 for s in states], dtype=float).reshape(-1, 3),
            quat_wxyz=np.array([s.quat_wxyz for s in states], dtype=float).reshape(-1, 4),
            rate_body_rad_s=np.array([s.rate_body_rad_s for s in states], dtype=float).reshape(-1, 3),
        )


# ---------------------------------------------------------------------------------------
# Path geometry: heading and curvature as functions of arc length s.


@dataclass(frozen=True, slots=True)
class _Segment:
    kind: str  # "straight" | "ramp_in" | "arc" | "ramp_out"
    s0_m: float
    length_m: float
    n0_m: float  # start position
    e0_m: float
    psi0_rad: float  # start heading
    kappa_max_per_m: float  # arc curvature (positive = right turn)

    def heading_curvature(self, sigma: float) -> tuple[float, float]:
        k = self.kappa_max_per_m
        if self.kind == "straight":
            return self.psi0_rad, 0.0
        if self.kind == "arc":
            return self.psi0_rad + k * sigma, k
        if self.kind == "ramp_in":
            return self.psi0_rad + k * sigma * sigma / (2.0 * self.length_m), k * sigma / self.length_m
        # ramp_out
        return (
            self.psi0_rad + k * (sigma - sigma * sigma / (2.0 * self.length_m)),
            k * (1.0 - sigma / self.length_m),
        )

    def heading_poly(self) -> tuple[float, float, float, float, float]:
        """(c0, c1, c2, k0, k1): heading = c0 + c1 sigma + c2 sigma^2, curvature = k0 + k1
        sigma, for every kind (``heading_curvature`` as polynomials)."""
        k, L, p0 = self.kappa_max_per_m, self.length_m, self.psi0_rad
        if self.kind == "straight":
            return p0, 0.0, 0.0, 0.0, 0.0
        if self.kind == "arc":
            return p0, k, 0.0, k, 0.0
        if self.kind == "ramp_in":
            return p0, 0.0, k / (2.0 * L), 0.0, k / L
        return p0, k, -k / (2.0 * L), k, -k / L

    def position(self, sigma: float) -> tuple[float, float]:
        p0 = self.psi0_rad
        if self.kind == "straight":
            return self.n0_m + sigma * math.cos(p0), self.e0_m + sigma * math.sin(p0)
        if self.kind == "arc":
            k = self.kappa_max_per_m
            p = p0 + k * sigma
            return (
                self.n0_m + (math.sin(p) - math.sin(p0)) / k,
                self.e0_m - (math.cos(p) - math.cos(p0)) / k,
            )
        if sigma <= 0.0:
            return self.n0_m, self.e0_m
        x = 0.5 * sigma * (_GL_X + 1.0)
        k, L = self.kappa_max_per_m, self.length_m
        if self.kind == "ramp_in":
            psi = p0 + k * x * x / (2.0 * L)
        else:
            psi = p0 + k * (x - x * x / (2.0 * L))
        half = 0.5 * sigma
        return (
            self.n0_m + half * float(np.dot(_GL_W, np.cos(psi))),
            self.e0_m + half * float(np.dot(_GL_W, np.sin(psi))),
        )


def _turn_setback(radius_m: float, clothoid_m: float, angle_rad: float) -> float:
    """Distance from the turn start to the corner vertex (symmetric turn)."""
    seg = _build_turn(0.0, 0.0, 0.0, 0.0, radius_m, clothoid_m, angle_rad)
    end = seg[-1]
    n_end, e_end = end.position(end.length_m)
    # Incoming line is e = 0 heading north; outgoing line heads along angle_rad through the
    # end point. Vertex = intersection, on e = 0: n = n_end - e_end / tan(angle).
    return n_end - e_end / math.tan(angle_rad)


def _build_turn(
    s0: float, n0: float, e0: float, psi0: float, radius_m: float, clothoid_m: float, angle_rad: float
) -> list[_Segment]:
    k = 1.0 / radius_m
    arc_len = angle_rad * radius_m - clothoid_m
    if arc_len < 0.0:
        raise ValueError("clothoid ramps too long for this turn angle and radius")
    segs: list[_Segment] = []
    s, n, e, psi = s0, n0, e0, psi0
    for kind, length in (("ramp_in", clothoid_m), ("arc", arc_len), ("ramp_out", clothoid_m)):
        seg = _Segment(kind, s, length, n, e, psi, k)
        segs.append(seg)
        n, e = seg.position(length)
        psi, _ = seg.heading_curvature(length)
        s += length
    return segs


class _LoopPath:
    """A closed rectangle walked clockwise (right turns), starting at the origin heading north
    at the start of the first straight. Arc length s is unbounded (laps repeat)."""

    def __init__(self, north_m: float, east_m: float, radius_m: float, clothoid_m: float):
        quarter = math.pi / 2.0
        c = _turn_setback(radius_m, clothoid_m, quarter)
        if north_m <= 2 * c or east_m <= 2 * c:
            raise ValueError("rectangle too small for its corners")
        segs: list[_Segment] = []
        s, n, e, psi = 0.0, 0.0, 0.0, 0.0
        self.straight_lengths_m: list[float] = []
        for side in (north_m, east_m, north_m, east_m):
            length = side - 2.0 * c
            seg = _Segment("straight", s, length, n, e, psi, 0.0)
            segs.append(seg)
            self.straight_lengths_m.append(length)
            n, e = seg.position(length)
            s += length
            turn = _build_turn(s, n, e, psi, radius_m, clothoid_m, quarter)
            segs.extend(turn)
            n, e = turn[-1].position(turn[-1].length_m)
            psi += quarter
            s += sum(g.length_m for g in turn)
        self.segments = segs
        self.lap_length_m = s
        self.turn_length_m = quarter * radius_m + clothoid_m
        self.setback_m = c
        self.closure_error_m = math.hypot(n, e)  # ~1e-12 for a well-built loop
        self._starts = [g.s0_m for g in segs]
        self._starts_a = np.array(self._starts)
        # Per segment: start, length, heading/curvature polynomial (5), start north, east.
        self._seg_table = np.array([(g.s0_m, g.length_m, *g.heading_poly(), g.n0_m, g.e0_m) for g in segs])

    def at(self, s_m: float) -> tuple[float, float, float, float]:
        """(north, east, heading, curvature) at arc length s (any s >= 0)."""
        lap, s_in = divmod(s_m, self.lap_length_m)
        i = max(0, bisect.bisect_right(self._starts, s_in) - 1)
        seg = self.segments[i]
        sigma = min(s_in - seg.s0_m, seg.length_m)
        n, e = seg.position(sigma)
        psi, kappa = seg.heading_curvature(sigma)
        return n, e, psi + lap * 2.0 * math.pi, kappa

    def at_many(self, s_m: np.ndarray) -> tuple[np.ndarray, ...]:
        """``at`` for an array of arc lengths, same values to rounding, plus the heading's
        trigonometry: (north, east, curvature, cos psi, sin psi, cos psi/2, sin psi/2).
        Positions use the 16-point Gauss-Legendre rule on every segment kind (exact on
        straights, ~1e-15 relative on arcs, as ``position`` on the ramps)."""
        lap, s_in = np.divmod(s_m, self.lap_length_m)
        # s_in >= 0 = the first start: the index is never -1.
        g = self._seg_table[np.searchsorted(self._starts_a, s_in, side="right") - 1]
        sigma = np.minimum(s_in - g[:, 0], g[:, 1])
        ang = (g[:, 2:5] * sigma[:, None] ** _POW[:3]) @ _HEADING_COLS  # psi, psi/2, at the nodes
        ang[:, 0:2] += lap[:, None] * _LAP_ANGLES
        trig = np.empty((len(sigma), 2, ang.shape[1]))
        np.cos(ang, out=trig[:, 0])
        np.sin(ang, out=trig[:, 1])
        ne = g[:, 7:9] + (0.5 * sigma)[:, None] * (trig[:, :, 2:] @ _GL_W)
        kappa = g[:, 5] + g[:, 6] * sigma
        return ne[:, 0], ne[:, 1], kappa, trig[:, 0, 0], trig[:, 1, 0], trig[:, 0, 1], trig[:, 1, 1]


# ---------------------------------------------------------------------------------------
# Speed schedule: piecewise cubic-smoothstep speed transitions in time.


@dataclass(frozen=True, slots=True)
class _SpeedPiece:
    t0_s: float
    dur_s: float
    v0_m_s: float
    v1_m_s: float
    s0_m: float

    @property
    def dist_m(self) -> float:
        return self.dur_s * 0.5 * (self.v0_m_s + self.v1_m_s)

    def eval(self, tau: float) -> tuple[float, float, float]:
        """(distance since piece start, speed, along-track acceleration)."""
        dv = self.v1_m_s - self.v0_m_s
        T = self.dur_s
        if dv == 0.0 or T == 0.0:
            return self.v0_m_s * tau, self.v0_m_s, 0.0
        u = tau / T
        smooth = u * u * (3.0 - 2.0 * u)
        dist = self.v0_m_s * tau + dv * T * (u**3 - 0.5 * u**4)
        return dist, self.v0_m_s + dv * smooth, dv * 6.0 * u * (1.0 - u) / T


class _SpeedSchedule:
    """An initial list of pieces, then a periodic list repeated forever."""

    def __init__(self, initial: list[tuple[float, float, float]], periodic: list[tuple[float, float, float]]):
        def build(spec, t, s):
            out = []
            for dur, v0, v1 in spec:
                p = _SpeedPiece(t, dur, v0, v1, s)
                out.append(p)
                t += dur
                s += p.dist_m
            return out, t, s

        self.initial, self.t_periodic_s, self.s_periodic_m = build(initial, 0.0, 0.0)
        self.periodic, t_end, s_end = build(periodic, self.t_periodic_s, self.s_periodic_m)
        self.period_s = t_end - self.t_periodic_s
        self.period_dist_m = s_end - self.s_periodic_m
        self._t_init = [p.t0_s for p in self.initial]
        self._t_per = [p.t0_s for p in self.periodic]
        # Vectorised form: all pieces; distance, speed, acceleration as quartics in tau.
        pieces = self.initial + self.periodic
        self._t0_a = np.array([p.t0_s for p in pieces])
        coef = np.zeros((len(pieces), 3, 5))
        for k, p in enumerate(pieces):
            dv, T = p.v1_m_s - p.v0_m_s, p.dur_s
            coef[k, 0, 1] = coef[k, 1, 0] = p.v0_m_s
            if dv != 0.0 and T != 0.0:
                coef[k, 0, 3], coef[k, 0, 4] = dv / T**2, -0.5 * dv / T**3
                coef[k, 1, 2], coef[k, 1, 3] = 3.0 * dv / T**2, -2.0 * dv / T**3
                coef[k, 2, 1], coef[k, 2, 2] = 6.0 * dv / T**2, -6.0 * dv / T**3
        # Per piece: start time, start distance, then the (3, 5) coefficients.
        self._piece_table = np.hstack([self._t0_a[:, None], np.array([[p.s0_m] for p in pieces]),
                                       coef.reshape(len(pieces), 15)])

    def at(self, t_s: float) -> tuple[float, float, float]:
        if t_s < self.t_periodic_s:
            i = max(0, bisect.bisect_right(self._t_init, t_s) - 1)
            p = self.initial[i]
            d, v, a = p.eval(t_s - p.t0_s)
            return p.s0_m + d, v, a
        n, tau = divmod(t_s - self.t_periodic_s, self.period_s)
        tt = self.t_periodic_s + tau
        i = max(0, bisect.bisect_right(self._t_per, tt) - 1)
        p = self.periodic[i]
        d, v, a = p.eval(tt - p.t0_s)
        return p.s0_m + n * self.period_dist_m + d, v, a

    def at_many(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``at`` for an array of times >= 0 (same values to rounding)."""
        tp = self.t_periodic_s
        lap, tau = np.divmod(np.maximum(t_s - tp, 0.0), self.period_s)
        tt = np.minimum(t_s, tp) + tau  # before tp: t itself (lap = tau = 0)
        # tt >= 0 = the first start: the index is never -1.
        g = self._piece_table[np.searchsorted(self._t0_a, tt, side="right") - 1]
        dva = np.einsum("nkp,np->nk", g[:, 2:].reshape(-1, 3, 5), (tt - g[:, 0])[:, None] ** _POW[:5])
        return g[:, 1] + lap * self.period_dist_m + dva[:, 0], dva[:, 1], dva[:, 2]


# ---------------------------------------------------------------------------------------
# Trajectories.


def _level_state(t_s: float, n: float, e: float, d: float, psi: float, v: float, a_t: float,
                 kappa: float, vd: float = 0.0, ad: float = 0.0) -> TruthState:
    c, s = math.cos(psi), math.sin(psi)
    a_n = v * v * kappa
    return TruthState(
        t_s=t_s,
        pos_ned_m=np.array([n, e, d]),
        vel_ned_m_s=np.array([v * c, v * s, vd]),
        acc_ned_m_s2=np.array([a_t * c - a_n * s, a_t * s + a_n * c, ad]),
        quat_wxyz=quat_from_axis_angle(AXIS_Z, psi),  # level: yaw only
        rate_body_rad_s=np.array([0.0, 0.0, v * kappa]),
    )


def _level_states(t_s: np.ndarray, n, e, v, a_t, kappa, cos_psi, sin_psi, cos_half, sin_half,
                  bob: np.ndarray | None = None) -> TruthStates:
    """``_level_state`` at n instants (arrays (n,) or scalars; ``bob`` (n, 3): d, vd, ad)."""
    a_n = v * v * kappa
    out = np.zeros((len(t_s), 16))  # pos, vel, acc, quat, rate
    out[:, 0] = n
    out[:, 1] = e
    out[:, 3] = v * cos_psi
    out[:, 4] = v * sin_psi
    out[:, 6] = a_t * cos_psi - a_n * sin_psi
    out[:, 7] = a_t * sin_psi + a_n * cos_psi
    if bob is not None:
        out[:, (2, 5, 8)] = bob  # down position, velocity, acceleration
    out[:, 9] = cos_half  # quat_from_axis_angle(AXIS_Z, psi)
    out[:, 12] = sin_half
    out[:, 15] = v * kappa
    return TruthStates(t_s, out[:, 0:3], out[:, 3:6], out[:, 6:9], out[:, 9:13], out[:, 13:16])


class LoopTrajectory:
    """Rest, then laps of a rounded rectangle at a scheduled speed (see module doc)."""

    def __init__(
        self,
        north_m: float,
        east_m: float,
        cruise_m_s: float,
        turn_m_s: float,
        turn_radius_m: float,
        clothoid_m: float,
        start_accel_s: float,
        mean_accel_m_s2: float,
        rest_s: float = REST_S,
        bob_amplitude_m: float = 0.0,
        bob_freq_hz: float = WALK_BOB_FREQ_HZ,
    ):
        if cruise_m_s <= 0 or turn_m_s <= 0 or turn_m_s > cruise_m_s:
            raise ValueError("need 0 < turn speed <= cruise speed")
        if rest_s < 0:
            raise ValueError("rest_s must be >= 0")
        self.path = _LoopPath(north_m, east_m, turn_radius_m, clothoid_m)
        self.rest_s = float(rest_s)
        self.bob_amplitude_m = float(bob_amplitude_m)
        self.bob_omega_rad_s = 2.0 * math.pi * bob_freq_hz
        self._bob_coef = self._bob_coefficients()
        turn_len = self.path.turn_length_m
        dv = cruise_m_s - turn_m_s
        t_change = dv / mean_accel_m_s2 if dv > 0 else 0.0
        d_change = t_change * 0.5 * (cruise_m_s + turn_m_s)

        def straight(length: float, v_in: float, t_in: float) -> list[tuple[float, float, float]]:
            d_in = t_in * 0.5 * (v_in + cruise_m_s)
            cruise = length - d_in - d_change
            if cruise < 0:
                raise ValueError("straight too short for the speed changes")
            out = [(t_in, v_in, cruise_m_s)] if t_in > 0 else []
            out.append((cruise / cruise_m_s, cruise_m_s, cruise_m_s))
            if t_change > 0:
                out.append((t_change, cruise_m_s, turn_m_s))
            return out

        turn = [(turn_len / turn_m_s, turn_m_s, turn_m_s)]
        lengths = self.path.straight_lengths_m
        initial = [(self.rest_s, 0.0, 0.0)] if self.rest_s > 0 else []
        initial += straight(lengths[0], 0.0, start_accel_s)
        periodic = []
        for length in (lengths[1], lengths[2], lengths[3], lengths[0]):
            periodic += turn + straight(length, turn_m_s, t_change)
        self.speed = _SpeedSchedule(initial, periodic)
        self.t_move_s = self.rest_s
        # The schedule covers the first straight, then periodic laps starting at turn 1.
        if abs(self.speed.period_dist_m - self.path.lap_length_m) > 1e-6:
            raise AssertionError("speed schedule and path disagree")  # construction bug
        # Scripted part: rest, the first straight, then one full periodic lap.
        self._duration_s = self.speed.t_periodic_s + self.speed.period_s

    @property
    def duration_s(self) -> float:
        return self._duration_s

    @property
    def lap_length_m(self) -> float:
        return self.path.lap_length_m

    @property
    def lap_period_s(self) -> float:
        return self.speed.period_s

    def state(self, t_s: float) -> TruthState:
        t = max(0.0, float(t_s))
        s, v, a_t = self.speed.at(t)
        n, e, psi, kappa = self.path.at(s)
        d = vd = ad = 0.0
        if self.bob_amplitude_m > 0.0 and t > self.t_move_s:
            d, vd, ad = self._bob(t - self.t_move_s)
        return _level_state(t, n, e, d, psi, v, a_t, kappa, vd, ad)

    def states(self, t_s: np.ndarray) -> TruthStates:
        """``state`` at the instants ``t_s`` (1-D), vectorised (same values to rounding)."""
        t = np.maximum(np.asarray(t_s, dtype=float).reshape(-1), 0.0)
        s, v, a_t = self.speed.at_many(t)
        n, e, kappa, c, sn, ch, sh = self.path.at_many(s)
        bob = self._bob_many(t - self.t_move_s) if self.bob_amplitude_m > 0.0 else None
        return _level_states(t, n, e, v, a_t, kappa, c, sn, ch, sh, bob)

    def _bob_coefficients(self) -> np.ndarray:
        """(12, 3) K with (d, vd, ad) = (u^p * (sin, cos) w tau)_(p, j) @ K, u = min(tau/T, 1):
        ``_bob``'s envelope polynomials in u combined with the sine and cosine."""
        A, w, T = self.bob_amplitude_m, self.bob_omega_rad_s, WALK_BOB_RAMP_S
        env = np.zeros((6, 3))  # powers of u -> env, d_env, dd_env
        env[3:6, 0] = (10.0, -15.0, 6.0)
        env[2:5, 1] = np.array([30.0, -60.0, 30.0]) / T
        env[1:4, 2] = np.array([60.0, -180.0, 120.0]) / (T * T)
        mix = np.zeros((3, 2, 3))  # (env, d_env, dd_env) x (sin, cos) -> (d, vd, ad)
        mix[0, 0] = (-A, 0.0, A * w * w)
        mix[0, 1] = (0.0, -A * w, 0.0)
        mix[1, 0] = (0.0, -A, 0.0)
        mix[1, 1] = (0.0, 0.0, -2.0 * A * w)
        mix[2, 0] = (0.0, 0.0, -A)
        return np.einsum("pe,ejk->pjk", env, mix).reshape(12, 3)

    def _bob_many(self, tau: np.ndarray) -> np.ndarray:
        """``_bob`` for an array, (n, 3) columns d, vd, ad (zero where tau <= 0, as ``state``)."""
        tau = np.maximum(tau, 0.0)
        u = np.minimum(tau * (1.0 / WALK_BOB_RAMP_S), 1.0)  # the envelope is 1, 0, 0 from u = 1
        wt = self.bob_omega_rad_s * tau
        sc = np.empty((len(tau), 2))
        np.sin(wt, out=sc[:, 0])
        np.cos(wt, out=sc[:, 1])
        up = u[:, None] ** _POW
        return (up[:, :, None] * sc[:, None, :]).reshape(-1, 12) @ self._bob_coef

    def _bob(self, tau: float) -> tuple[float, float, float]:
        """Vertical walking bob d = -A env(tau) sin(w tau), quintic fade-in envelope."""
        A, w, T = self.bob_amplitude_m, self.bob_omega_rad_s, WALK_BOB_RAMP_S
        if tau >= T:
            env, d_env, dd_env = 1.0, 0.0, 0.0
        else:
            u = tau / T
            env = u**3 * (10 - 15 * u + 6 * u * u)
            d_env = 30 * u * u * (1 - u) ** 2 / T
            dd_env = 60 * u * (1 - u) * (1 - 2 * u) / (T * T)
        sn, cs = math.sin(w * tau), math.cos(w * tau)
        d = -A * env * sn
        vd = -A * (d_env * sn + env * w * cs)
        ad = -A * (dd_env * sn + 2 * d_env * w * cs - env * w * w * sn)
        return d, vd, ad


class StaticTrajectory:
    """At rest, level, at the origin, forever (``duration_s`` is a nominal 60 s)."""

    def __init__(self, yaw_rad: float = 0.0, duration_s: float = 60.0):
        self.yaw_rad = float(yaw_rad)
        self._duration_s = float(duration_s)

    @property
    def duration_s(self) -> float:
        return self._duration_s

    def state(self, t_s: float) -> TruthState:
        return _level_state(max(0.0, float(t_s)), 0.0, 0.0, 0.0, self.yaw_rad, 0.0, 0.0, 0.0)

    def states(self, t_s: np.ndarray) -> TruthStates:
        """``state`` at the instants ``t_s`` (1-D), vectorised."""
        t = np.maximum(np.asarray(t_s, dtype=float).reshape(-1), 0.0)
        y = self.yaw_rad
        return _level_states(t, 0.0, 0.0, 0.0, 0.0, 0.0, math.cos(y), math.sin(y),
                             math.cos(y / 2), math.sin(y / 2))


def tennis_court(bob_amplitude_m: float = 0.0) -> LoopTrajectory:
    """The paper's walk around a doubles tennis court, clockwise, laps repeat."""
    return LoopTrajectory(
        TENNIS_COURT_LENGTH_M,
        TENNIS_COURT_WIDTH_M,
        cruise_m_s=WALK_SPEED_M_S,
        turn_m_s=WALK_SPEED_M_S,
        turn_radius_m=WALK_TURN_RADIUS_M,
        clothoid_m=WALK_CLOTHOID_M,
        start_accel_s=WALK_START_ACCEL_S,
        mean_accel_m_s2=1.0,  # unused: constant walking speed
        bob_amplitude_m=bob_amplitude_m,
    )


def car_drive() -> LoopTrajectory:
    """A 300 m x 150 m block driven at 15 m/s, slowing to 10 m/s for 25 m radius corners."""
    return LoopTrajectory(
        CAR_LOOP_NORTH_M,
        CAR_LOOP_EAST_M,
        cruise_m_s=CAR_CRUISE_M_S,
        turn_m_s=CAR_TURN_M_S,
        turn_radius_m=CAR_TURN_RADIUS_M,
        clothoid_m=CAR_CLOTHOID_M,
        start_accel_s=CAR_CRUISE_M_S / CAR_MEAN_ACCEL_M_S2,
        mean_accel_m_s2=CAR_MEAN_ACCEL_M_S2,
    )


WALK_BOB_DEFAULT_M = 0.02

SCENARIOS: dict[str, Callable[[], Trajectory]] = {
    "tennis_court": tennis_court,
    "tennis_court_bob": lambda: tennis_court(bob_amplitude_m=WALK_BOB_DEFAULT_M),
    "car_drive": car_drive,
    "static": StaticTrajectory,
}
DEFAULT_SCENARIO = "tennis_court"


def make_trajectory(name: str = DEFAULT_SCENARIO) -> Trajectory:
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}") from None
    return factory()
