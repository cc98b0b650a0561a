"""Simulated plants: MuJoCo wrapper, contact law (3.81), planar arm of Sec. 3.7, 7-DoF arm."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.sim.plants import MujocoPlant, PlantError, Wall
from teleop.common.sim.plants.arm import arm_plant
from teleop.common.sim.plants.planar4 import (
    ESTIMATE,
    Q0,
    TRUE,
    planar4_mjcf,
    planar4_model,
    planar4_plant,
)


def _mass_matrix(plant):
    mujoco.mj_forward(plant.model, plant.data)
    M = np.zeros((plant.nv, plant.nv))
    mujoco.mj_fullM(plant.model, plant.data, M)
    return M


def test_start_pose_is_table_3_2():
    plant = planar4_plant()
    plant.reset(Q0)
    np.testing.assert_allclose(plant.site_position("ee")[:2], [0.897, -0.518], atol=5e-4)
    np.testing.assert_allclose(plant.site_position("joint3")[:2], [0.0, 2.828], atol=5e-4)
    R = plant.site_rotation("ee")
    assert np.arctan2(R[1, 0], R[0, 0]) == pytest.approx(-1.833, abs=5e-4)


def test_plant_is_the_true_table_and_the_model_the_estimate():
    plant = planar4_plant()
    q = Q0 + np.array([0.1, -0.3, 0.2, 0.4])
    plant.reset(q)
    true_kin = planar4_model(TRUE).compute(q, np.zeros(4))
    np.testing.assert_allclose(_mass_matrix(plant), true_kin.M, atol=1e-9)
    np.testing.assert_allclose(plant.data.qfrc_bias, true_kin.g, atol=1e-9)  # gravity along -y
    est_kin = planar4_model().compute(q, np.zeros(4))  # the controller's default: ESTIMATE
    assert np.abs(est_kin.M - true_kin.M).max() > 1.0  # 20 % errors are visible
    assert planar4_model().masses.tolist() == list(ESTIMATE.mass)


def test_control_period_must_be_a_whole_number_of_steps():
    with pytest.raises(ConfigError, match="whole multiple"):
        MujocoPlant(planar4_mjcf(timestep=0.001), 0.0045)
    assert MujocoPlant(planar4_mjcf(timestep=0.0005), 0.004).substeps == 8


def test_mujoco_warning_becomes_an_exception():
    plant = planar4_plant()
    plant.reset(Q0)
    with pytest.raises(PlantError) as exc:
        plant.step(np.full(4, 1e30))
    assert "mjWARN_BADQACC" in exc.value.warnings
    with pytest.raises(PlantError, match="non-finite"):
        plant.step(np.array([np.nan, 0, 0, 0]))


def test_friction_dissipates():
    plant = planar4_plant()
    plant.model.opt.gravity[:] = 0.0
    plant.reset(Q0, np.array([0.0, 0.0, 0.0, 1.0]))
    speeds = []
    for _ in range(100):
        plant.step(np.zeros(4))
        speeds.append(abs(plant.v[3]))
    # viscous 50 + Coulomb/static up to 40 N m on joint 4 stop it within 0.4 s
    assert speeds[-1] < 0.02 and speeds[0] < 1.0


def test_actuation_delay_is_a_fifo_of_commands():
    plant = planar4_plant(delay_steps=2)
    plant.reset(Q0)
    plant.prime_delay(np.full(4, 7.0))
    applied = []
    for k in range(5):
        plant.step(np.full(4, float(k)))
        applied.append(plant.applied_torque[0])
    assert applied == [7.0, 7.0, 0.0, 1.0, 2.0]


def test_wall_contact_law():
    wall = Wall("ee", (0, 2.0, 0), (0, 1.0, 0), stiffness=100.0, damping=350.0)
    assert wall.normal_force(-0.1, 1.0) == 0.0
    assert wall.normal_force(0.01, -1.0) == pytest.approx(1.0)  # leaving: K_e δ only
    assert wall.normal_force(0.01, 0.5) == pytest.approx(1.0 + 350 * 0.01 * 0.5)  # penetrating
    # applied through the plant: the EE pushed into a wall below it feels -K_e δ n
    plant = planar4_plant(walls=[Wall("ee", (0, -0.4, 0), (0, -1.0, 0), 100.0, 350.0)])
    plant.model.opt.gravity[:] = 0.0
    plant.reset(Q0)  # EE at y = -0.518: penetration 0.118 m, at rest
    plant.step(np.zeros(4))
    w = plant.environments[0]
    # pushed out (δ̇ < 0): no damping term, force +y on the robot
    assert w.force[1] == pytest.approx(100 * w.penetration) and w.force[0] == 0.0
    assert w.penetration == pytest.approx(0.118, abs=2e-3)


def test_arm_from_pinocchio_matches_pinocchio():
    model = RobotModel.panda()
    plant = arm_plant(model.pin_model, 0.004, sites={"ee": "panda_hand_tcp"})
    q = np.array([0.2, -np.pi / 4, 0.1, -3 * np.pi / 4, 0.3, np.pi / 2, np.pi / 4])
    plant.reset(q)
    kin = model.compute(q, np.zeros(7))
    np.testing.assert_allclose(_mass_matrix(plant), kin.M, atol=1e-9)
    np.testing.assert_allclose(plant.data.qfrc_bias, kin.g, atol=1e-9)
    np.testing.assert_allclose(plant.site_position("ee"), kin.pose()[1], atol=1e-9)
    np.testing.assert_allclose(plant.site_rotation("ee"), kin.pose()[0], atol=1e-9)
