"""The dual-arm slave scene of chapter 5: two position-controlled pandas on a common base.

One MuJoCo model holds both arms (the single panda of :func:`mjcf_from_pinocchio`
attached twice, prefixes ``c_`` for the camera arm and ``t_`` for the teleoperated
arm, at the scenario's base positions), a floor, the goal (a box, geom group 2) and the
convex occluder (a box on a mocap body, geom group 1, so a script can move it). Each
arm sits behind the drive's tight joint position loop
(:class:`~teleop.slave.position.JointPositionLoop`'s computed torque, here
:class:`_Loop` over the 14 joints): the controller's joint velocity references are
integrated and tracked.

Kinematics for the controller come from pinocchio (one panda model, shifted by each
base), joints ordered camera arm then teleoperated arm.

:meth:`DualArmScene.hidden` is the judge of occlusion that the summary uses: a ray
(``mujoco.mj_ray``) from the camera's optical centre towards a point, against the
occluder's geom group only; the point is hidden when the ray meets the occluder before
the point.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from teleop.common.control.robot_model import RobotModel

__all__ = ["Box", "DualArmScene"]

TCP = "panda_hand_tcp"


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre (3,) [m], full extents (3,) [m]."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]

    @cached_property
    def _offsets(self) -> np.ndarray:
        """The eight corners' offsets from the centre, (8, 3), in :meth:`vertices`' order."""
        h = 0.5 * np.asarray(self.size, float)
        return np.array([h * np.array([sx, sy, sz]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

    def vertices(self, center: np.ndarray | None = None) -> np.ndarray:
        """The eight corners (8, 3) [m], about ``center`` (default: the box's own); a new array."""
        c = np.asarray(self.center if center is None else center, float)
        return c + self._offsets

    def top(self, center: np.ndarray | None = None) -> np.ndarray:
        """Centre of the top face (what a camera above sees of the goal)."""
        c = np.asarray(self.center if center is None else center, float)
        return c + np.array([0.0, 0.0, 0.5 * self.size[2]])


class _Loop:
    """Computed-torque joint position loop over all joints (see slave.position.JointPositionLoop)."""

    def __init__(self, kp: float, kd: float, nv: int) -> None:
        import mujoco

        self._mulM = mujoco.mj_mulM
        self.kp, self.kd = kp, kd
        self.q0, self.v0, self.t0 = np.zeros(nv), np.zeros(nv), 0.0
        self._tau = np.zeros(nv)

    def set(self, t0: float, q: np.ndarray, v: np.ndarray) -> None:
        self.t0, self.q0, self.v0 = float(t0), q.copy(), v.copy()

    def apply(self, plant: Any, qfrc: np.ndarray) -> None:
        m, d = plant.model, plant.data
        s = float(d.time) - self.t0
        acc = self.kp * (self.q0 + self.v0 * s - d.qpos) + self.kd * (self.v0 - d.qvel)
        self._mulM(m, d, self._tau, acc)
        qfrc += self._tau + d.qfrc_bias


class DualArmScene:
    """Both arms, the goal and the occluder; :meth:`step` tracks a joint velocity reference."""

    def __init__(self, camera_base: np.ndarray, tool_base: np.ndarray, goal: Box, occluder: Box, q0: np.ndarray,
                 dt: float, substep: float, joint_gains: tuple[float, float] = (1e4, 200.0),
                 camera_frame: str = TCP, fovy_deg: float = 51.3, camera_roll: float = 0.0,
                 image_size: tuple[int, int] = (480, 640)) -> None:
        import mujoco

        from teleop.common.sim.plants.arm import mjcf_from_pinocchio
        from teleop.common.sim.plants.mujoco_plant import MujocoPlant

        self._mj = mujoco
        self._renderer: Any = None
        #: (height, width) [px] of :meth:`render`'s image
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.robot = RobotModel.panda(extra_frames=[] if camera_frame == TCP else [camera_frame])
        self.camera_frame = camera_frame
        #: the camera's mounting about its optical axis [rad] (Fig. 5.11: sideways)
        c, sn = np.cos(camera_roll), np.sin(camera_roll)
        self.R_mount = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        self.bases = (np.asarray(camera_base, float), np.asarray(tool_base, float))
        self.goal, self.occluder = goal, occluder
        xml = mjcf_from_pinocchio(self.robot.pin_model, {"tcp": TCP, "eye": camera_frame}, timestep=substep)
        spec = mujoco.MjSpec()
        spec.option.timestep = substep
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        for prefix, base in (("c_", self.bases[0]), ("t_", self.bases[1])):
            child = mujoco.MjSpec.from_string(xml)
            frame = spec.worldbody.add_frame(pos=base.tolist())
            spec.attach(child, prefix=prefix, frame=frame)
        world = spec.worldbody
        floor = world.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05],
                               rgba=[0.92, 0.92, 0.92, 1.0], group=0)
        floor.name = "floor"
        g = world.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(goal.center),
                           size=(0.5 * np.asarray(goal.size)).tolist(), rgba=[1.0, 0.5, 0.0, 1.0], group=2)
        g.name = "goal"
        ob = world.add_body(name="occluder", mocap=True, pos=list(occluder.center))
        og = ob.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=(0.5 * np.asarray(occluder.size)).tolist(),
                         rgba=[0.1, 0.7, 0.2, 1.0], group=1)
        og.name = "occluder"
        site = next(s for s in spec.sites if s.name == "c_eye")
        cam = site.parent.add_camera()
        cam.name = "eye"
        cam.pos = np.asarray(site.pos, float).tolist()
        out = np.zeros(4)
        q_roll = np.array([np.cos(camera_roll / 2), 0.0, 0.0, np.sin(camera_roll / 2)])
        q_mid = np.zeros(4)
        mujoco.mju_mulQuat(q_mid, np.asarray(site.quat, float), q_roll)
        mujoco.mju_mulQuat(out, q_mid, np.array([0.0, 1.0, 0.0, 0.0]))
        cam.quat = out.tolist()
        cam.fovy = fovy_deg
        light = world.add_light()
        light.pos = [0.5, 0.0, 2.5]
        light.dir = [0.0, 0.0, -1.0]
        # no shadow map: on a software (llvmpipe) EGL context its pass is ~50 of the ~55 ms
        # of a 640x480 frame; shadows only darken the floor, which segmentation ignores
        spec.visual.quality.shadowsize = 0
        model = spec.compile()
        self.loop = _Loop(*joint_gains, model.nv)
        self.plant = MujocoPlant(model, dt, environments=[self.loop])
        self.q_ref = np.asarray(q0, float).copy()
        self.plant.reset(self.q_ref)
        self.occluder_center = np.asarray(occluder.center, float).copy()
        self._occ_geom = model.geom("occluder").id
        self._geomgroup = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)
        self.lower = np.concatenate([self.robot.lower, self.robot.lower])
        self.upper = np.concatenate([self.robot.upper, self.robot.upper])

    @property
    def q(self) -> np.ndarray:
        return np.asarray(self.plant.q, float)

    @property
    def v(self) -> np.ndarray:
        return np.asarray(self.plant.v, float)

    def kinematics(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Camera pose and Jacobian (6, 14), tool point and Jacobian (3, 14), world frame, at
        the 14 joint positions ``q`` (positions only: the arms are position-controlled)."""
        Rc, oc, Jc = self.robot.frame_pose_jacobian(q[:7], self.camera_frame)
        _, pt, Jt = self.robot.frame_pose_jacobian(q[7:], TCP)
        J_c = np.zeros((6, 14))
        J_c[:, :7] = Jc
        J_t = np.zeros((3, 14))
        J_t[:, 7:] = Jt[:3]
        return {"R_c": np.array(Rc) @ self.R_mount, "o_c": np.array(oc) + self.bases[0], "J_c": J_c,
                "p_tool": np.array(pt) + self.bases[1], "J_tool": J_t}

    def move_occluder(self, center: np.ndarray) -> None:
        self.occluder_center = np.asarray(center, float).copy()
        self.plant.data.mocap_pos[0] = self.occluder_center

    def step(self, qd: np.ndarray) -> None:
        """One control period: integrate the velocity reference and track it."""
        self.loop.set(self.plant.time, self.q_ref, qd)
        self.plant.step(np.zeros(14))
        self.q_ref = self.q_ref + qd * self.plant.control_dt

    def render(self) -> np.ndarray:
        """The eye-in-hand camera's RGB image (h, w, 3) uint8 at the plant's state (MuJoCo
        offscreen; ``MUJOCO_GL=egl`` on a headless machine, set before MuJoCo loads)."""
        mj = self._mj
        if self._renderer is None:
            self._renderer = mj.Renderer(self.plant.model, *self.image_size)
        mj.mj_kinematics(self.plant.model, self.plant.data)
        mj.mj_camlight(self.plant.model, self.plant.data)
        self._renderer.update_scene(self.plant.data, camera="eye")
        return self._renderer.render()

    def hidden(self, o_c: np.ndarray, point: np.ndarray) -> bool:
        """Whether the occluder hides ``point`` from the camera at ``o_c`` (mj_ray)."""
        mj = self._mj
        d = np.asarray(point, float) - o_c
        dist = float(np.linalg.norm(d))
        geomid = np.array([-1], dtype=np.int32)
        hit = mj.mj_ray(self.plant.model, self.plant.data, np.asarray(o_c, float), d / dist, self._geomgroup, 1, -1,
                        geomid)
        return bool(hit >= 0 and hit < dist - 1e-6 and geomid[0] == self._occ_geom)
