"""The specialised PaperKalman.predict equals filterpy's general predict (F = H = I, B = dt I)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.geodesy import m2d_factors, wrap_lon_deg
from fusion.kalman_paper import PaperKalman, PaperKalmanSettings, _m_per_deg


def _reference_predict(pk: PaperKalman, v, dt: float) -> None:
    """The previous implementation: filterpy's general ``predict``."""
    x = pk.kf.x
    lat, alt = float(x[0, 0]), float(x[2, 0])
    f_lat, f_lon, f_alt = m2d_factors(lat, exact=pk.settings.exact_m2d, alt_m=alt)
    u = np.array([[f_lat * v[0]], [f_lon * v[1]], [f_alt * v[2]]])
    B = np.eye(3) * dt
    s = pk.settings
    mn, me = _m_per_deg(lat, alt)
    Q = np.diag([s.q_horiz_m2_s * dt / (mn * mn), s.q_horiz_m2_s * dt / (me * me),
                 s.q_vert_m2_s * dt])
    pk.kf.predict(u=u, B=B, Q=Q)
    lon = float(pk.kf.x[1, 0])
    if not -180.0 <= lon < 180.0:
        pk.kf.x[1, 0] = wrap_lon_deg(lon)


@pytest.mark.parametrize("exact", [True, False])
@pytest.mark.parametrize("seed", range(4))
def test_predict_matches_filterpy(exact: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    settings = PaperKalmanSettings(exact_m2d=exact)
    fast, ref = PaperKalman(settings), PaperKalman(settings)
    lat0 = float(rng.uniform(-85, 85))
    lon0 = float(rng.choice([rng.uniform(-180, 180), 179.99999, -179.99999]))
    alt0 = float(rng.uniform(-100, 3000))
    std = (float(rng.uniform(0.5, 5)), float(rng.uniform(0.5, 5)), float(rng.uniform(1, 10)))
    for pk in (fast, ref):
        pk.initialise(lat0, lon0, alt0, std)
    max_x = max_p = 0.0
    for k in range(3000):
        v = tuple(float(a) for a in rng.normal(0.0, 30.0, 3))
        dt = float(rng.choice([0.001, 0.01, rng.uniform(1e-4, 0.05)]))
        fast.predict(v, dt)
        _reference_predict(ref, v, dt)
        if k % 100 == 99:  # a GPS update now and then (filterpy's update on both)
            fix = (fast.lat_deg + float(rng.normal(0, 1e-5)),
                   fast.lon_deg + float(rng.normal(0, 1e-5)), fast.alt_m + float(rng.normal(0, 2)))
            for pk in (fast, ref):
                pk.update(*fix, std)
        max_x = max(max_x, float(np.max(np.abs(fast.kf.x - ref.kf.x))))
        max_p = max(max_p, float(np.max(np.abs(fast.kf.P - ref.kf.P))))
        assert -180.0 <= fast.lon_deg < 180.0
    assert max_x <= 1e-12 and max_p <= 1e-12
    # In fact bit-identical: the general products only add exact zeros.
    assert np.array_equal(fast.kf.x, ref.kf.x) and np.array_equal(fast.kf.P, ref.kf.P)
    assert fast.kf.x.shape == (3, 1) and fast.kf.P.shape == (3, 3)
    # The per-step matrices still hold the last step's values.
    assert fast._B[0, 0] == fast._B[2, 2] == dt and math.isfinite(fast._Q[0, 0])
