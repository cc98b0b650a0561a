"""Super-twisting (3.55)/(4.4) with (3.80), nominal velocity (3.46), projection (3.61)-(3.63)."""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.control.mpsmc import (
    NominalVelocity,
    SuperTwisting,
    null_space_sum,
    smooth_sign,
    unit_vector,
)
from teleop.common.errors import ConfigError


def test_smoothed_unit_vector_and_sign():
    s = np.array([3.0, 4.0])
    np.testing.assert_allclose(unit_vector(s, 1e-3), s / 5.001)
    np.testing.assert_allclose(smooth_sign(np.array([-2.0, 0.0]), 1e-3), [-2 / 2.001, 0.0])


@pytest.mark.parametrize("law", ["unit_vector", "elementwise"])
def test_super_twisting_rejects_a_lipschitz_disturbance(law):
    # Σ̇ = v_smc + d(t): the integral term must learn d, the sliding variable stays tiny.
    dt = 0.004
    sta = SuperTwisting(15.0, 50.0, 2, dt, 1e-3, law)
    s = np.zeros(2)
    worst_late = 0.0
    for k in range(2500):
        t = k * dt
        d = np.array([3.0 * np.sin(t), 2.0 + np.cos(2 * t)])  # |ḋ| <= 3.6 < k2
        u = sta.control(s)
        sta.advance(s)
        s = s + dt * (u + d)
        if t > 2.0:
            worst_late = max(worst_late, float(np.linalg.norm(s)))
    # measured: 3.3e-4 (unit_vector), 4.0e-4 (elementwise) rad/s; without control Σ would reach ~20
    assert worst_late < 2e-3
    np.testing.assert_allclose(50.0 * sta.integral, [3.0 * np.sin(10.0), 2.0 + np.cos(20.0)], atol=0.05)


def test_super_twisting_sign_opposes_the_sliding_variable():
    sta = SuperTwisting(15.0, 50.0, 3, 0.004)
    s = np.array([0.1, -0.2, 0.0])
    u = sta.control(s)
    assert u[0] < 0 < u[1] and u[2] == 0.0
    with pytest.raises(ConfigError):
        SuperTwisting(1.0, 1.0, 1, 0.004, law="first_order")


def test_nominal_velocity_integrates_v0():
    nv = NominalVelocity(2, 0.004)
    nv.reset(np.array([1.0, -1.0]))
    for _ in range(250):
        nv.advance(np.array([2.0, 0.0]))
    np.testing.assert_allclose(nv.value, [3.0, -1.0])


def test_projection_recovers_delta_when_the_tasks_span_the_joints():
    rng = np.random.default_rng(0)
    J0, J1, J2 = rng.normal(size=(2, 4)), rng.normal(size=(1, 4)), rng.normal(size=(2, 4))  # 5 rows > 4
    delta = rng.normal(size=4)
    s = null_space_sum([J0, J1, J2], [J0 @ delta, J1 @ delta, J2 @ delta])
    np.testing.assert_allclose(s, delta, atol=1e-10)


def test_projection_keeps_the_priority_of_the_first_task():
    rng = np.random.default_rng(1)
    J0, J1 = rng.normal(size=(2, 4)), rng.normal(size=(3, 4))
    w0, w1 = rng.normal(size=2), rng.normal(size=3)  # conflicting: 5 equations, 4 unknowns
    s = null_space_sum([J0, J1], [w0, w1])
    np.testing.assert_allclose(J0 @ s, w0, atol=1e-10)  # the first manifold is met exactly
    # the second is met at best in the null space of the first
    P0 = np.eye(4) - np.linalg.pinv(J0) @ J0
    grad = (J1 @ P0).T @ (J1 @ s - w1)
    np.testing.assert_allclose(grad, 0.0, atol=1e-10)
