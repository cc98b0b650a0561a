"""Limits of the MPC layer (3.65b)-(3.65d), (3.68)."""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.control.mpsmc import (
    ControlContext,
    ForbiddenBox,
    HalfSpaceLimit,
    JointPositionLimit,
    LinearInequality,
    TorqueLimit,
)
from teleop.common.errors import ConfigError
from teleop.common.sim.plants.planar4 import JOINT3_FRAME, Q0, planar4_model


@pytest.fixture(scope="module")
def model():
    return planar4_model()


def _ctx(model, q=Q0, v=None, tau_smc=None):
    v = np.zeros(4) if v is None else v
    tau_smc = np.zeros(4) if tau_smc is None else tau_smc
    kin = model.compute(q, v)
    return ControlContext(kin, 0.004, kin.M, kin.h, tau_smc)


def test_torque_rows_with_and_without_the_sliding_share(model):
    tau_smc = np.array([50.0, -20.0, 0.0, 5.0])
    ctx = _ctx(model, tau_smc=tau_smc)
    v0 = np.array([1.0, -2.0, 0.5, 0.3])
    tau_nom = ctx.B @ v0 + ctx.tau_bias
    for share in (True, False):
        ineq = TorqueLimit.symmetric(500.0, 4, sliding_share=share).inequality(ctx)
        slack = ineq.h - ineq.G @ v0  # >= 0 iff satisfied
        total = tau_nom + (tau_smc if share else 0.0)
        np.testing.assert_allclose(slack, np.concatenate([500 - total, total + 500]))


def test_joint_limit_approach_is_critically_damped():
    # s̈ = (4/h²)(s_max - s - h ṡ) in equality: never past the bound
    lim = JointPositionLimit([-np.inf], [1.0], horizon=0.1)
    s, sd, dt = 0.0, 3.0, 1e-4
    worst = -np.inf
    for _ in range(20000):
        a = (4 / 0.01) * (1.0 - s - 0.1 * sd)
        sd += dt * a
        s += dt * sd
        worst = max(worst, s)
    assert worst <= 1.0 + 1e-6 and s == pytest.approx(1.0, abs=1e-6)
    assert lim.horizon == 0.1


def test_joint_limit_rows(model):
    lim = JointPositionLimit([-np.inf, -2.0, -np.inf, -np.inf], [np.inf, np.inf, -1.0, np.inf], horizon=0.1)
    v = np.array([0.0, -1.0, 2.0, 0.0])
    ineq = lim.inequality(_ctx(model, v=v))
    assert ineq.G.shape == (2, 4)  # infinite bounds give no row
    # upper row of joint 3: v0_3 <= 400 (-1 - q3 - 0.1 q̇3)
    up = next(i for i in range(2) if ineq.G[i, 2] == 1.0)
    assert ineq.h[up] == pytest.approx(400 * (-1.0 - Q0[2] - 0.2))


def test_half_space_and_box_rows(model):
    v = np.array([0.3, -0.2, 0.1, 0.0])
    ctx = _ctx(model, v=v)
    kin = ctx.kin
    p = kin.pose(JOINT3_FRAME)[1]  # (0, 2.828)
    wall = HalfSpaceLimit(JOINT3_FRAME, [0, 2.0, 0], 2 * 3.0, horizon=0.2)  # y <= 3
    ineq = wall.inequality(ctx)
    J = kin.jacobian(JOINT3_FRAME)[1]
    np.testing.assert_allclose(ineq.G[0], J)
    expected = 100 * (3.0 - p[1] - 0.2 * (J @ v)) - kin.jdot_qdot(JOINT3_FRAME)[1]
    assert ineq.h[0] == pytest.approx(expected)
    box = ForbiddenBox([JOINT3_FRAME], (-4, -1, -1), (-1.5, 2.55, 1), horizon=0.3)
    d, n, c = box.signed_distance(p)
    # joint 3 at y = 2.828 is above the box's top face (distance 0.278) and right of its
    # x face (distance 1.5): the separating face is x = -1.5, kept as -x <= 1.5
    assert d == pytest.approx(1.5) and n.tolist() == [-1.0, 0.0, 0.0] and c == pytest.approx(1.5)
    assert box.inequality(ctx).G.shape == (1, 4)
    with pytest.raises(ConfigError):
        ForbiddenBox([JOINT3_FRAME], (0, 0, 0), (0, 1, 1))


def test_linear_inequality(model):
    lin = LinearInequality(np.eye(4)[:2], [1.0, np.inf])
    ineq = lin.inequality(_ctx(model))
    assert ineq.G.shape == (1, 4)  # the infinite row is dropped
    with pytest.raises(ConfigError):
        LinearInequality(np.eye(3), [1, 2, 3]).inequality(_ctx(model))
