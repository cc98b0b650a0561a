"""Task terms (3.59)/(3.79): Jacobians and J̇q̇ against finite differences, the QP rows."""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.control.mpsmc import (
    Impedance,
    JointTask,
    OrientationTask,
    PositionTask,
)
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.sim.plants.planar4 import EE_FRAME, JOINT3_FRAME, Q0, planar4_model

H = 1e-6


@pytest.fixture(scope="module")
def planar():
    return planar4_model()


@pytest.fixture(scope="module")
def panda():
    return RobotModel.panda()


def _fd_check(model, task, q, v):
    """J against de/dq and J̇q̇ against d(J q̇)/dt along q + t q̇ (central differences)."""
    tt = task.terms(model.compute(q, v))
    n = model.nv
    Jfd = np.zeros_like(tt.J)
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = H
        ep = task.terms(model.compute(q + dq, v)).e
        em = task.terms(model.compute(q - dq, v)).e
        Jfd[:, i] = (ep - em) / (2 * H)
    np.testing.assert_allclose(tt.J, Jfd, atol=1e-6)
    Jp = task.terms(model.compute(q + H * v, v)).J
    Jm = task.terms(model.compute(q - H * v, v)).J
    np.testing.assert_allclose(tt.drift, (Jp - Jm) @ v / (2 * H), atol=1e-5)
    np.testing.assert_allclose(tt.e_dot, tt.J @ v, atol=1e-12)  # references at rest
    return tt


def test_planar_position_tasks_fd(planar):
    rng = np.random.default_rng(0)
    for frame in (EE_FRAME, JOINT3_FRAME):
        task = PositionTask(frame, Impedance(1.0, 4.0, 4.0, dim=2), "xy")
        task.set_reference([2.0, 3.0])
        for _ in range(3):
            _fd_check(planar, task, Q0 + rng.normal(scale=0.5, size=4), rng.normal(size=4))


def test_planar_orientation_is_the_angle_sum(planar):
    task = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z")
    task.set_reference(OrientationTask.planar(0.0))
    tt = _fd_check(planar, task, Q0, np.array([0.3, -0.2, 0.5, 0.1]))
    assert tt.e[0] == pytest.approx(np.sum(Q0), abs=1e-12)  # -1.833 rad of Table 3.2
    np.testing.assert_allclose(tt.J, [[1, 1, 1, 1]])


def test_panda_tasks_fd(panda):
    rng = np.random.default_rng(1)
    q = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
    v = rng.normal(size=7)
    pos = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3))
    pos.set_reference([0.3, 0.0, 0.5])
    _fd_check(panda, pos, q, v)
    ori = OrientationTask("panda_hand_tcp", Impedance(1.0, 20.0, 100.0, dim=3))
    ori.set_reference(panda.compute(q, v).pose()[0])  # at the reference, d log3 = ω exactly
    _fd_check(panda, ori, q, v)
    jt = JointTask(7, Impedance(1.0, 10.0, 0.0, dim=7))
    _fd_check(panda, jt, q, v)


def test_qp_row_is_the_nominal_impedance_equation(planar):
    # A v0 - b = M (J v0 + J̇ q̇ - ẍ_r) + D ė + K e - F  (σ̇ of (3.13) with q̈ = v0)
    imp = Impedance(np.diag([1.0, 2.0]), np.diag([4.0, 3.0]), np.diag([4.0, 5.0]))
    task = PositionTask(EE_FRAME, imp, "xy")
    task.set_reference([2.0, 3.0], [0.1, 0.2], [0.3, -0.1])
    task.set_force([1.0, -2.0])
    v, v0 = np.array([0.1, 0.2, -0.3, 0.4]), np.array([1.0, -1.0, 0.5, 0.2])
    tt = task.terms(planar.compute(Q0, v))
    xdd = tt.J @ v0 + tt.drift
    expected = imp.M @ (xdd - [0.3, -0.1]) + imp.D @ tt.e_dot + imp.K @ tt.e - [1.0, -2.0]
    np.testing.assert_allclose(tt.residual(v0), expected, atol=1e-12)
    np.testing.assert_allclose(tt.sigma0_rate, imp.M @ tt.e_dot + imp.D @ tt.e)


def test_trajectory_reference_is_evaluated_at_the_given_time(planar):
    task = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy")
    task.set_trajectory(lambda t: (np.array([t, 0.0]), np.array([1.0, 0.0]), np.zeros(2)))
    kin = planar.compute(Q0, np.zeros(4))
    e1, e2 = task.terms(kin, 1.0).e, task.terms(kin, 2.0).e
    np.testing.assert_allclose(e1 - e2, [1.0, 0.0])


def test_task_argument_checks():
    with pytest.raises(ConfigError):
        PositionTask("ee", Impedance(1.0, 1.0, 1.0, dim=2), "xyz")  # dim mismatch
    with pytest.raises(ConfigError):
        PositionTask("ee", Impedance(1.0, 1.0, 1.0, dim=2), "xw")
    task = PositionTask("ee", Impedance(1.0, 1.0, 1.0, dim=2), "xy")
    with pytest.raises(ConfigError):
        task.set_reference([1.0, 2.0, 3.0])
    with pytest.raises(ConfigError):
        task.set_force([np.nan, 0.0])
    with pytest.raises(ConfigError):
        OrientationTask("ee", Impedance(1.0, 1.0, 1.0, dim=3)).set_reference(2 * np.eye(3))
    with pytest.raises(ConfigError):
        JointTask(4, Impedance(1.0, 1.0, 0.0, dim=2), joints=[0, 7])
