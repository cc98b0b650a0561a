"""The same controller on a 7-DoF arm (Franka Panda of example-robot-data, Sec. 3.8 setup).

The plant is MuJoCo built from the nominal URDF inertias plus Stribeck joint friction;
the controller has the model with every mass, CoM and inertia off by up to 20 %
(``RobotModel.perturbed(0.2, seed=3)``) and no friction model. It holds a Cartesian
impedance (M = 2 kg, D = 40 N s/m, K = 200 N/m) to a set point 5 cm away while an
operator pushes 10 N for 0.5 s (measured force, F_ext of (4.5)); redundancy: constant
orientation plus minimal joint velocity in one lower level (the two-level QP).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from teleop.common.control.mpsmc import (
    MPSMC,
    DesiredDynamics,
    Impedance,
    JointPositionLimit,
    JointTask,
    MPSMCConfig,
    OrientationTask,
    PositionTask,
    StribeckFriction,
    TorqueLimit,
)
from teleop.common.control.robot_model import RobotModel
from teleop.common.sim.plants.arm import arm_plant
from teleop.common.sim.plants.contact import SiteForce

Q_READY = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
TCP = "panda_hand_tcp"


def _run(sliding: bool, duration: float = 2.5) -> dict[str, float]:
    true = RobotModel.panda()
    est = true.perturbed(0.2, seed=3)
    tc = np.array([0.8] * 4 + [0.4] * 3)
    friction = StribeckFriction(np.full(7, 0.2), tc, 1.5 * tc, np.full(7, 10.0), smoothing=0.05)
    push = SiteForce("ee", lambda t: np.array([0.0, 0.0, 10.0]) if 1.0 <= t < 1.5 else np.zeros(3))
    plant = arm_plant(true.pin_model, 0.004, sites={"ee": TCP}, friction=friction, environments=[push])
    plant.reset(Q_READY)
    # light wrist links with ~1 N m friction need larger super-twisting gains than Sec. 3.7
    cfg = MPSMCConfig(dt=0.004, sliding=sliding, manifold="joint", k1=30.0, k2=200.0)
    imp = PositionTask(TCP, Impedance(2.0, 40.0, 200.0, dim=3), "xyz", name="ee")
    ori = OrientationTask(TCP, Impedance(1.0, 20.0, 100.0, dim=3), "xyz", name="orientation")
    jv = JointTask(7, Impedance(1.0, 10.0, 0.0, dim=7), weight=0.01, name="joint_velocity")
    R0, p0 = est.compute(Q_READY, np.zeros(7)).pose(TCP)
    ori.set_reference(R0)
    target = p0 + np.array([0.05, 0.0, 0.0])
    imp.set_reference(target)
    limits = [TorqueLimit(-est.effort, est.effort, 7), JointPositionLimit(est.lower, est.upper, horizon=0.2)]
    ctrl = MPSMC(est, cfg, [imp, [ori, jv]], limits)
    desired = DesiredDynamics(imp.impedance, plant.site_position("ee"))
    e, eo, tau_max = [], [], 0.0
    for k in range(round(duration / 0.004)):
        f = push.force.copy()
        out = ctrl.step(plant.q, plant.v, f_ext=f, t=k * 0.004)
        assert out.status == "ok"
        tau_max = max(tau_max, float(np.max(np.abs(out.tau) / est.effort)))
        e.append(np.linalg.norm(plant.site_position("ee") - desired.x))
        eo.append(np.linalg.norm(pin.log3(plant.site_rotation("ee") @ R0.T)))
        plant.step(out.tau)
        desired.step(0.004, target, force=f)
    e, eo = np.array(e), np.array(eo)
    return {
        "ee_err_max": e.max(),
        "ee_err_final": e[-50:].mean(),
        "ori_err_max": eo.max(),
        "ori_err_final": eo[-50:].mean(),
        "qd_final": float(np.abs(plant.v).max()),
        "tau_ratio_max": tau_max,
    }


@pytest.fixture(scope="module")
def runs():
    return {"mpsmc": _run(True), "impedance": _run(False)}


def test_panda_holds_the_cartesian_impedance(runs):
    m = runs["mpsmc"]
    # measured: |x - x_d| max 3.3 mm over the step and the 10 N push, 0.02 mm at the end
    assert m["ee_err_max"] < 0.008
    assert m["ee_err_final"] < 5e-4
    # measured: orientation error max 0.019 rad, final 2e-4 rad; joint speed at the end 3e-4 rad/s
    assert m["ori_err_max"] < 0.05 and m["ori_err_final"] < 0.005
    assert m["qd_final"] < 0.01
    assert m["tau_ratio_max"] <= 1.0 + 1e-9  # torque limits of the URDF


def test_standard_impedance_is_worse_on_the_same_arm(runs):
    # measured: 15 mm max, 4.0 mm final; orientation 0.056 rad max, 0.036 final
    assert runs["impedance"]["ee_err_max"] > 2 * runs["mpsmc"]["ee_err_max"]
    assert runs["impedance"]["ee_err_final"] > 5 * runs["mpsmc"]["ee_err_final"]
    assert runs["impedance"]["ori_err_final"] > 3 * runs["mpsmc"]["ori_err_final"]
