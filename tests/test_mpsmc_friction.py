"""Stribeck friction (3.78)."""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.control.mpsmc import StribeckFriction
from teleop.common.errors import ModelError


def _f(smoothing=0.0):
    return StribeckFriction([25.0, 50.0], [5.0, 15.0], [20.0, 40.0], [15.0, 15.0], smoothing)


def test_values_of_the_stribeck_curve():
    f = _f()
    # just above rest: static friction tau_s; at speed: b v + tau_c + (tau_s - tau_c) e^{-alpha v}
    np.testing.assert_allclose(f.torque([1e-9, -1e-9]), [20.0, -40.0], atol=1e-6)
    v = 0.1
    expected = 25 * v + 5 + 15 * np.exp(-1.5)
    assert f.torque([v, 0.0])[0] == pytest.approx(expected)
    assert f.torque([0.0, 0.0]).tolist() == [0.0, 0.0]


def test_friction_is_odd_and_dissipative():
    f = _f(0.01)
    v = np.linspace(-2, 2, 101)
    for j in range(2):
        tau = np.array([f.torque(np.array([x, x]))[j] for x in v])
        np.testing.assert_allclose(tau, -tau[::-1], atol=1e-12)
        assert np.all(tau * v >= 0)


def test_smoothing_bounds_the_slope_at_rest():
    f = _f(0.01)
    slope = (f.torque([1e-4, 0])[0] - f.torque([-1e-4, 0])[0]) / 2e-4
    # tanh(v/eps): slope ~ tau_s/eps + b = 20/0.01 + 25, finite
    assert slope == pytest.approx(20 / 0.01 + 25, rel=2e-3)  # minus alpha (tau_s - tau_c) tanh(1e-2) = 2.25


def test_scaled_estimate_and_validation():
    est = _f().scaled(0.8)
    np.testing.assert_allclose(est.static, [16.0, 32.0])
    with pytest.raises(ModelError):
        StribeckFriction([1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ModelError):
        StribeckFriction([-1.0], [1.0], [1.0], [1.0])
