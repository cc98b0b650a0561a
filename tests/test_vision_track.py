"""The alpha-beta filter of the occluder's velocity (common/vision/track.py) on synthetic fixes."""

from __future__ import annotations

import numpy as np

from teleop.common.vision.track import AlphaBeta


def test_alpha_beta_follows_a_constant_velocity_with_kalatas_noise():
    """Noisy fixes (σ_z = 1 cm at 20 Hz) of a point sliding at 0.1 m/s: the estimate
    converges to the velocity, and its spread is Kalata's σ_v = σ_z √(2β²/(α(4−2α−β)))/T."""
    rng = np.random.default_rng(3)
    f, T, V, sz = AlphaBeta(), 0.05, np.array([0.1, -0.05, 0.0]), 0.01
    f.reset(0.0, np.zeros(3) + rng.normal(0.0, sz, 3))
    est = np.array([f.update(k * T, k * T * V + rng.normal(0.0, sz, 3)).copy() for k in range(1, 4001)])
    a, b = f.alpha, f.beta
    assert b == a * a / (2 - a)
    tail = est[40:]
    np.testing.assert_allclose(tail.mean(axis=0), V, atol=0.005)
    sigma_v = sz * np.sqrt(2 * b * b / (a * (4 - 2 * a - b))) / T
    assert abs(f.velocity_noise(sz, T) - sigma_v) < 1e-12 and abs(f.velocity_noise(1.0, 1.0) - 0.198) < 1e-3
    assert 0.85 * sigma_v < tail.std(axis=0).mean() < 1.15 * sigma_v, (tail.std(axis=0), sigma_v)
    # picks a velocity step up within a few frames (from rest)
    g = AlphaBeta()
    g.reset(0.0, np.zeros(3))
    v = [g.update(k * T, k * T * V)[0] for k in range(1, 6)]
    assert v[2] > 0.5 * V[0] and abs(v[4] - V[0]) < 0.3 * V[0], v


def test_alpha_beta_reset_starts_at_rest():
    f = AlphaBeta()
    f.reset(0.0, np.zeros(3))
    f.update(0.05, np.array([0.01, 0.0, 0.0]))
    assert f.v[0] > 0
    f.reset(1.0, np.ones(3))
    assert np.all(f.v == 0) and np.all(f.x == 1.0) and f.t == 1.0
