"""fusion.imu_integrator: seq-aligned groups, pass-through at N = 1, coning correction.

The reference for the coning test is the rotation a per-sample strapdown would have
applied: the product of exp(w_i T) over the group's samples (scipy's Rotation), against
which one step with the group's delta angle is compared, with and without the correction.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.imu_integrator import ImuIntegrator, group_size

T = 0.001  # 1 kHz


def test_group_size():
    assert group_size(1000, 100) == 10
    assert group_size(100, 100) == 1
    assert group_size(50, 100) == 1
    assert group_size(200, 100) == 2
    with pytest.raises(ValueError):
        group_size(0, 100)


def test_n1_is_an_exact_pass_through():
    it = ImuIntegrator(1, 0.01)
    a, g = (0.1, -0.2, 9.81), (0.01, 0.02, -0.03)
    assert it.add(123, a, g, seq=7) == [(123, a, g)]


def test_groups_end_at_seq_multiple_and_mean_the_samples():
    it = ImuIntegrator(4, T)
    out = []
    for seq in range(2, 12):  # starts mid-group: the first group is partial
        out += it.add(seq * 1_000_000, (float(seq), 0.0, 0.0), (0.0, 0.0, 0.0), seq)
    # groups: {2,3} (partial: seq 3 ends group 0), {4..7}, {8..11}
    assert [o[0] for o in out] == [3_000_000, 7_000_000, 11_000_000]
    assert [o[1][0] for o in out] == [2.5, 5.5, 9.5]
    assert it.groups == 3


def test_lost_samples_and_resync_close_the_partial_group():
    it = ImuIntegrator(4, T)
    z = (0.0, 0.0, 0.0)
    assert it.add(1, (1.0, 0, 0), z, 4) == []
    assert it.add(2, (3.0, 0, 0), z, 5) == []
    out = it.add(3, (9.0, 0, 0), z, 9)  # 6..8 lost: group 1 closes with what it had
    assert out == [(2, (2.0, 0.0, 0.0), (0.0, 0.0, 0.0))]
    out = it.add(4, (5.0, 0, 0), z, 10, resync=True)
    assert out[0][0] == 3 and out[0][1][0] == 9.0
    assert it.partial_groups == 2
    assert it.flush()[0][1][0] == 5.0 and it.flush() == []


def test_constant_rate_gives_that_rate():
    it = ImuIntegrator(10, T)
    w = (0.3, -0.2, 0.5)
    out = []
    for seq in range(20):
        out += it.add(seq, (0.0, 0.0, -9.8), w, seq)
    # parallel increments have no coning term
    np.testing.assert_allclose(out[1][2], w, rtol=1e-12)
    np.testing.assert_allclose(out[1][1], (0.0, 0.0, -9.8))


def coning_rates(t):
    """Body rates of classic coning motion: half-angle theta, cone frequency Omega
    (Savage 1998): w = [-2 sin^2(theta/2) Omega, -sin(theta) Omega sin(Omega t),
    sin(theta) Omega cos(Omega t)]."""
    th, om = math.radians(5.0), 2 * math.pi * 20.0
    return np.array([-2 * math.sin(th / 2) ** 2 * om,
                     -math.sin(th) * om * np.sin(om * t), math.sin(th) * om * np.cos(om * t)])


def test_coning_correction_matches_the_per_sample_rotation_better():
    n = 10
    it = ImuIntegrator(n, T)
    seqs = range(0, 200)
    rates = [coning_rates(k * T) for k in seqs]
    out = []
    for k, w in zip(seqs, rates):
        out += it.add(k, (0.0, 0.0, 0.0), tuple(w), k)
    err_corr, err_plain = [], []
    for g, step in enumerate(out[1:], start=1):  # group 0 has no previous sample
        ws = rates[g * n:(g + 1) * n]
        ref = Rotation.identity()
        for w in ws:  # per-sample strapdown: q <- q exp(w T)
            ref = ref * Rotation.from_rotvec(np.asarray(w) * T)
        one = Rotation.from_rotvec(np.asarray(step[2]) * n * T)
        plain = Rotation.from_rotvec(np.sum(ws, axis=0) * T)
        err_corr.append((ref.inv() * one).magnitude())
        err_plain.append((ref.inv() * plain).magnitude())
    assert max(err_corr) < 0.1 * max(err_plain)
    assert max(err_plain) > 1e-6  # the motion does cone
