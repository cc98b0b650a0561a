"""The 4-DoF planar arm of thesis Sec. 3.7 (Table 3.1, Fig. 3.2).

Four revolute joints about z, links of length a = 2 m lying in the x-y plane, gravity
along -y. Table 3.1 lost its row labels in the PDF; read with the text (kinematics
known exactly, 20 % error on m, I, l) its rows are mass m, inertia I (about the CoM,
z axis), CoM distance l from the joint, length a, and the friction of (3.78): viscous
b, Coulomb τ_c, static τ_s, Stribeck slope α. Values are TRUE (ESTIMATE).

Two models are built from the same table, and nothing else connects them:

* :func:`planar4_mjcf` / :func:`planar4_plant`: the simulated plant, MuJoCo, TRUE values
  and TRUE friction;
* :func:`planar4_model` / :func:`planar4_friction_estimate`: the controller's
  pinocchio model (through :meth:`RobotModel.from_pinocchio`) and friction model,
  from the bracketed ESTIMATES.

Start pose: Table 3.2 gives the end effector at (0.897, -0.518) m, the third joint at
(0, 2.828) m and the last link at -1.833 rad. With a = 2 the third joint at distance
2√2 from the base means a right angle at joint 2; the non-folded solution is
q = (3π/4, -π/2, -π/2, -π/3): joint 2 at (-√2, √2), joint 4 at (√2, √2), last link
at -105° = -1.833 rad, end effector at (0.8966, -0.5176) m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.control.robot_model import RobotModel
from teleop.common.sim.plants.contact import Wall
from teleop.common.sim.plants.mujoco_plant import MujocoPlant

__all__ = [
    "EE_FRAME",
    "ESTIMATE",
    "JOINT3_FRAME",
    "Q0",
    "TRUE",
    "Planar4Parameters",
    "planar4_friction_estimate",
    "planar4_mjcf",
    "planar4_model",
    "planar4_plant",
]

EE_FRAME = "ee"  #: end-effector frame/site (tip of link 4)
JOINT3_FRAME = "joint3"  #: origin of the third joint (Task 2)
GRAVITY = 9.81  #: [m/s²], along -y

#: Start configuration of Table 3.2 [rad] (see module docstring).
Q0 = np.array([3 * np.pi / 4, -np.pi / 2, -np.pi / 2, -np.pi / 3])


@dataclass(frozen=True)
class Planar4Parameters:
    """One column set of Table 3.1 (per link / joint, shape (4,) each).

    Attributes:
        mass: m [kg].
        inertia: I about the CoM [kg m²].
        com: l, CoM distance from the joint along the link [m].
        length: a [m].
        viscous: b [N m s/rad].
        coulomb: τ_c [N m].
        static: τ_s [N m].
        stribeck: α [s/rad].
    """

    mass: tuple[float, ...]
    inertia: tuple[float, ...]
    com: tuple[float, ...]
    length: tuple[float, ...]
    viscous: tuple[float, ...]
    coulomb: tuple[float, ...]
    static: tuple[float, ...]
    stribeck: tuple[float, ...]

    def friction(self, smoothing: float) -> StribeckFriction:
        """The (3.78) friction model of these parameters."""
        return StribeckFriction(self.viscous, self.coulomb, self.static, self.stribeck, smoothing)


#: Table 3.1, true values.
TRUE = Planar4Parameters(
    mass=(10.0, 10.0, 6.0, 6.0),
    inertia=(3.0, 3.0, 2.0, 2.0),
    com=(1.0, 1.0, 1.0, 1.0),
    length=(2.0, 2.0, 2.0, 2.0),
    viscous=(25.0, 25.0, 50.0, 50.0),
    coulomb=(5.0, 5.0, 15.0, 15.0),
    static=(20.0, 20.0, 40.0, 40.0),
    stribeck=(15.0, 15.0, 15.0, 15.0),
)

#: Table 3.1, the controller's estimates (in brackets).
ESTIMATE = Planar4Parameters(
    mass=(12.0, 8.0, 7.2, 7.2),
    inertia=(3.6, 2.4, 2.4, 2.4),
    com=(1.2, 0.8, 1.2, 1.2),
    length=(2.0, 2.0, 2.0, 2.0),
    viscous=(20.0, 20.0, 40.0, 40.0),
    coulomb=(4.0, 4.0, 12.0, 12.0),
    static=(16.0, 16.0, 32.0, 32.0),
    stribeck=(12.0, 12.0, 12.0, 12.0),
)


def planar4_mjcf(params: Planar4Parameters = TRUE, timestep: float = 0.001) -> str:
    """MJCF of the arm (no collision geometry; friction is applied by the plant).

    Each body's inertial frame sits at (l, 0, 0) along its link with
    ``diaginertia = (I, I, I)``: only the z inertia acts in the plane, and equal
    entries satisfy MuJoCo's triangle inequality. Sites: ``joint3`` (origin of the third
    joint) and ``ee`` (tip of link 4).
    """
    body = ""
    close = ""
    for k in range(4):
        pos = "0 0 0" if k == 0 else f"{params.length[k - 1]} 0 0"
        a, m, inertia, com = params.length[k], params.mass[k], params.inertia[k], params.com[k]
        site = '<site name="joint3" pos="0 0 0" size="0.05"/>' if k == 2 else ""
        tip = f'<site name="ee" pos="{a} 0 0" size="0.05"/>' if k == 3 else ""
        body += (
            f'<body name="link{k + 1}" pos="{pos}">'
            f'<joint name="j{k + 1}" type="hinge" axis="0 0 1"/>'
            f'<inertial pos="{com} 0 0" mass="{m}" diaginertia="{inertia} {inertia} {inertia}"/>'
            f'<geom type="capsule" fromto="0 0 0 {a} 0 0" size="0.05" contype="0" conaffinity="0" mass="0"/>'
            f"{site}{tip}"
        )
        close += "</body>"
    return (
        '<mujoco model="planar4">'
        f'<option timestep="{timestep}" gravity="0 {-GRAVITY} 0" integrator="Euler">'
        '<flag contact="disable"/></option>'
        f"<worldbody>{body}{close}</worldbody></mujoco>"
    )


def planar4_plant(
    control_dt: float = 0.004,
    *,
    timestep: float = 0.001,
    delay_steps: int = 0,
    walls: Sequence[Wall] = (),
    friction_smoothing: float = 0.01,
) -> MujocoPlant:
    """The simulated arm: TRUE parameters and TRUE friction (3.78).

    Args:
        control_dt: controller period [s] (Sec. 3.7: 4 ms).
        timestep: physics step [s].
        delay_steps: actuation delay d (Sec. 3.7.4: 2).
        walls: compliant walls (3.81).
        friction_smoothing: ε of the plant's sgn(q̇) ≈ tanh(q̇/ε) [rad/s].
    """
    return MujocoPlant(
        planar4_mjcf(TRUE, timestep),
        control_dt,
        friction=TRUE.friction(friction_smoothing),
        delay_steps=delay_steps,
        environments=walls,
    )


def planar4_model(params: Planar4Parameters = ESTIMATE) -> RobotModel:
    """The controller's pinocchio model (default: the ESTIMATES of Table 3.1).

    Frames: ``ee`` (tip of link 4) and ``joint3`` (origin of joint 3). Joint limits and
    effort are left unbounded: the scenarios give them explicitly.
    """
    model = pin.Model()
    model.name = "planar4"
    model.gravity = pin.Motion(np.array([0.0, -GRAVITY, 0.0]), np.zeros(3))
    parent = 0
    for k in range(4):
        placement = pin.SE3(np.eye(3), np.array([params.length[k - 1] if k else 0.0, 0.0, 0.0]))
        jid = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{k + 1}")
        inertia = pin.Inertia(params.mass[k], np.array([params.com[k], 0.0, 0.0]), np.eye(3) * params.inertia[k])
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link{k + 1}", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY))
        parent = jid
    j3 = model.getJointId("j3")
    j4 = model.getJointId("j4")
    model.addFrame(pin.Frame(JOINT3_FRAME, j3, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    tip = pin.SE3(np.eye(3), np.array([params.length[3], 0.0, 0.0]))
    model.addFrame(pin.Frame(EE_FRAME, j4, 0, tip, pin.FrameType.OP_FRAME))
    return RobotModel.from_pinocchio(model, EE_FRAME, extra_frames=(JOINT3_FRAME,))


def planar4_friction_estimate(smoothing: float = 0.05) -> StribeckFriction:
    """The controller's friction model: ESTIMATES of Table 3.1, sgn smoothed with ε [rad/s]."""
    return ESTIMATE.friction(smoothing)
