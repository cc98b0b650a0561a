"""MuJoCo offscreen images of the eye-in-hand camera (the ``render`` measurement mode).

The scene is the slave panda (kinematics only: it is posed, never stepped) on a white
floor with the square object in black, and a MuJoCo camera on the camera frame: MuJoCo
cameras look along their −z with y up, so the camera is the frame rotated by π about
its x axis (optical axis +z, u along x, v along y of the pinhole model (5.1)), with the
vertical field of view of the intrinsics, ``fovy = 2 atan(h / (2 f_v))``. A headless
machine needs ``MUJOCO_GL=egl`` before MuJoCo is first imported (the position slave
sets it when ``camera.mode = "render"``). The station hands this renderer to the camera
(:attr:`~teleop.common.vision.camera.EyeInHandCamera.renderer_factory`): geometry lives
in ``vision``, the simulated scene here.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["CameraRenderer"]


class CameraRenderer:
    """Renders what the station's :class:`~teleop.common.vision.camera.EyeInHandCamera` sees."""

    def __init__(self, camera: Any) -> None:
        import mujoco

        from teleop.common.sim.plants.arm import mjcf_from_pinocchio
        from teleop.common.control.robot_model import RobotModel

        self._mj = mujoco
        robot = RobotModel.panda()
        spec = mujoco.MjSpec.from_string(mjcf_from_pinocchio(robot.pin_model, {"eye": camera.frame}))
        site = next(s for s in spec.sites if s.name == "eye")
        cam = site.parent.add_camera()
        cam.name = "eye"
        cam.pos = np.asarray(site.pos, dtype=float).tolist()
        q_site = np.asarray(site.quat, dtype=float)
        q_flip = np.array([0.0, 1.0, 0.0, 0.0])  # π about x
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, q_site, q_flip)
        cam.quat = out.tolist()
        c = camera.cam
        cam.fovy = math.degrees(2.0 * math.atan(c.height / (2.0 * c.fv)))
        world = spec.worldbody
        floor = world.add_geom()
        floor.type = mujoco.mjtGeom.mjGEOM_PLANE
        floor.size = [2.0, 2.0, 0.05]
        floor.rgba = [0.92, 0.92, 0.92, 1.0]
        corners = camera.corners
        centre = corners.mean(axis=0)
        half = 0.5 * (corners.max(axis=0) - corners.min(axis=0))
        box = world.add_geom()
        box.type = mujoco.mjtGeom.mjGEOM_BOX
        box.pos = (centre + np.array([0.0, 0.0, 5e-4])).tolist()
        box.size = [float(half[0]), float(half[1]), 5e-4]
        box.rgba = [0.05, 0.05, 0.05, 1.0]
        light = world.add_light()
        light.pos = [0.5, 0.0, 2.5]
        light.dir = [0.0, 0.0, -1.0]
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, c.height, c.width)

    def render(self, kin: Any) -> np.ndarray:
        """RGB image (h, w, 3) uint8 at the kinematic state ``kin``."""
        mj = self._mj
        self.data.qpos[:] = kin.q
        mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera="eye")
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()
