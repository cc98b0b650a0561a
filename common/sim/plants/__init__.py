"""Simulated plants: a thin MuJoCo wrapper, compliant contact (3.81), the 4-DoF planar
arm of Sec. 3.7 and a 7-DoF arm built from a pinocchio model."""

from teleop.common.sim.plants.contact import Wall
from teleop.common.sim.plants.mujoco_plant import Environment, MujocoPlant, PlantError

__all__ = ["Environment", "MujocoPlant", "PlantError", "Wall"]
