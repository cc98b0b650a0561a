"""Desired impedance (3.4) and its exact evolution (the reference of every Sec. 3.7 error)."""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.control.mpsmc import DesiredDynamics, Impedance
from teleop.common.errors import ConfigError


def test_impedance_expansion_and_checks():
    imp = Impedance(1.0, 4.0, 4.0, dim=2)
    np.testing.assert_array_equal(imp.M, np.eye(2))
    np.testing.assert_array_equal(imp.acceleration(np.array([1.0, 0]), np.zeros(2), np.array([0, 2.0])), [-4.0, 2.0])
    with pytest.raises(ConfigError, match="positive definite"):
        Impedance(-1.0, 1.0, 1.0, dim=1)
    with pytest.raises(ConfigError, match="semidefinite"):
        Impedance(1.0, -1.0, 1.0, dim=1)
    with pytest.raises(ConfigError):
        Impedance(1.0, 1.0, 1.0)  # scalar needs dim
    with pytest.raises(ConfigError, match="symmetric"):
        Impedance(np.array([[1.0, 0.5], [0.0, 1.0]]), 1.0, 1.0)


def test_regulation_matches_the_critically_damped_closed_form():
    # M = 1, D = 4, K = 4 (Table 3.2): e(t) = e0 (1 + 2t) e^{-2t}
    imp = Impedance(1.0, 4.0, 4.0, dim=2)
    x0 = np.array([0.897, -0.518])
    target = np.array([2.0, 3.0])
    dd = DesiredDynamics(imp, x0)
    dt = 0.004
    for _ in range(500):
        dd.step(dt, target)
    t = 2.0
    expected = target + (x0 - target) * (1 + 2 * t) * np.exp(-2 * t)
    np.testing.assert_allclose(dd.x, expected, atol=1e-12)


def test_constant_force_gives_static_deflection():
    imp = Impedance(2.0, 40.0, 200.0, dim=3)
    dd = DesiredDynamics(imp, np.zeros(3))
    f = np.array([0, 0, 10.0])
    for _ in range(2000):
        dd.step(0.004, np.zeros(3), force=f)
    np.testing.assert_allclose(dd.x, f / 200.0, atol=1e-9)


def test_tracking_a_ramp_keeps_zero_error_when_started_on_it():
    imp = Impedance(1.0, 4.0, 4.0, dim=1)
    dd = DesiredDynamics(imp, [0.0], [0.5])
    for k in range(250):
        t = k * 0.004
        dd.step(0.004, [0.5 * t], [0.5], [0.0])
    assert dd.x[0] == pytest.approx(0.5 * 1.0, abs=1e-12)
