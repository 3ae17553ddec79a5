"""IMU down-sampling to the navigator's update rate: delta angles with coning correction.

A 1 kHz IMU gives the navigator nothing a 100 Hz step cannot use (the paper processes at
100 Hz), and running a filter step per raw sample costs ten times the CPU. As PX4 does
(``sensors/vehicle_imu``: ``IMU_INTEG_RATE``, the ``IntegratorConing`` of
``src/lib/sensor_calibration``/``Integrator.hpp``), consecutive samples are integrated into
one delta angle and one delta velocity per group, and the navigator takes one step per
group with the group's mean rates (delta / duration), stamped at the group's last sample.

Groups are ``N`` consecutive samples by the driver's sample counter: a group ends at the
sample with ``seq % N == N - 1``. That is also where an aligned FIFO reader
(``drivers.mpu9150``, ``read_batch_samples = N``) reads, so a group is complete as soon as
the read that carries its last sample arrives (no added latency), and grouping depends on
the samples alone, so an offline replay of the recorded samples makes the same steps. A
sample of another group than the one being filled (samples were lost, or rejected), or a
sample flagged as a timestamp re-synchronisation, first closes the partial group.

Delta angle: each sample's rate is held over one nominal sample period ``T``
(``d_alpha_i = w_i T``); the coning correction is PX4's (Riseborough / Challinger after
Savage, "Strapdown Inertial Navigation Integration Algorithm Design Part 1", JGCD 1998):
``beta += 0.5 (alpha + d_alpha_prev / 6) x d_alpha_i`` with ``alpha`` the group's delta
angle so far and ``d_alpha_prev`` the previous sample's (across groups), and the group's
delta angle is ``alpha + beta`` (the two-sample form of Savage's eq. for beta_m). Delta velocity is the plain sum (PX4 uses no sculling term either).
With ``N = 1`` samples pass through unchanged (bit for bit).

Pure: no clock, no I/O; times come in with the samples.
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000


def group_size(sample_rate_hz: float, update_rate_hz: float) -> int:
    """Samples per navigator step: ``round(sample rate / update rate)``, at least 1."""
    if not (sample_rate_hz > 0 and update_rate_hz > 0):
        raise ValueError("rates must be > 0 Hz")
    return max(1, round(sample_rate_hz / update_rate_hz))


class ImuIntegrator:
    """Groups of ``n`` samples -> (t_ns, mean specific force, coning-corrected mean rate).

    ``add`` returns the steps completed by that sample (none, one, or two when a partial
    group is closed first), each ``(t_last_ns, (fx, fy, fz), (wx, wy, wz))``."""

    __slots__ = ("n", "period_s", "_group", "_k", "_t", "_a", "_alpha", "_beta",
                 "_last_dalpha", "groups", "partial_groups")

    def __init__(self, n: int, sample_period_s: float) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError("n must be an integer >= 1")
        if not sample_period_s > 0:
            raise ValueError("sample_period_s must be > 0")
        self.n = n
        self.period_s = float(sample_period_s)
        self.groups = 0  # steps emitted
        self.partial_groups = 0  # of which closed before their last sample (gaps, resyncs)
        self._last_dalpha = (0.0, 0.0, 0.0)
        self._group: int | None = None
        self._clear()

    def _clear(self) -> None:
        self._k = 0
        self._t = 0
        self._a = [0.0, 0.0, 0.0]
        self._alpha = [0.0, 0.0, 0.0]
        self._beta = [0.0, 0.0, 0.0]

    def _emit(self) -> tuple[int, tuple[float, float, float], tuple[float, float, float]]:
        k = self._k
        dt = k * self.period_s
        a, al, be = self._a, self._alpha, self._beta
        out = (self._t, (a[0] / k, a[1] / k, a[2] / k),
               ((al[0] + be[0]) / dt, (al[1] + be[1]) / dt, (al[2] + be[2]) / dt))
        self.groups += 1
        if k < self.n:
            self.partial_groups += 1
        self._clear()
        return out

    def add(self, t_ns: int, accel, gyro, seq: int, resync: bool = False) -> list:
        """One sample (sensor or body axes: the caller's choice, kept throughout)."""
        n = self.n
        if n == 1:
            self.groups += 1
            return [(t_ns, accel, gyro)]
        out = []
        group = seq // n
        if self._k and (resync or group != self._group):
            out.append(self._emit())
        self._group = group
        T = self.period_s
        d0, d1, d2 = gyro[0] * T, gyro[1] * T, gyro[2] * T
        be, al, a, ld = self._beta, self._alpha, self._a, self._last_dalpha
        c0, c1, c2 = al[0] + ld[0] / 6.0, al[1] + ld[1] / 6.0, al[2] + ld[2] / 6.0
        be[0] += 0.5 * (c1 * d2 - c2 * d1)
        be[1] += 0.5 * (c2 * d0 - c0 * d2)
        be[2] += 0.5 * (c0 * d1 - c1 * d0)
        self._last_dalpha = (d0, d1, d2)
        al[0] += d0
        al[1] += d1
        al[2] += d2
        a[0] += accel[0]
        a[1] += accel[1]
        a[2] += accel[2]
        self._k += 1
        self._t = t_ns
        if seq % n == n - 1:
            out.append(self._emit())
        return out

    def flush(self) -> list:
        """The partial group, if any (end of a run)."""
        return [self._emit()] if self._k else []

