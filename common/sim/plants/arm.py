"""A MuJoCo plant built from a pinocchio model (the 7-DoF arm of the tests).

:func:`mjcf_from_pinocchio` writes one body per joint with the model's joint
placements, inertias and revolute axes (no geometry, contacts off), plus one site per
requested frame. The plant built from the *nominal* model is the "true" robot; the
controller is given a perturbed copy (:meth:`RobotModel.perturbed`), so the model
error is known and reproducible.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pinocchio as pin
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.errors import ModelError
from teleop.common.sim.plants.mujoco_plant import Environment, MujocoPlant

__all__ = ["arm_plant", "mjcf_from_pinocchio"]

_AXES = {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0), "JointModelRZ": (0, 0, 1)}


def _f(a: np.ndarray) -> str:
    return " ".join(f"{x:.10g}" for x in np.asarray(a, dtype=float).ravel())


def _quat(R: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(np.asarray(R, dtype=float))  # x, y, z, w
    return np.array([q.w, q.x, q.y, q.z])


def mjcf_from_pinocchio(model: pin.Model, sites: Mapping[str, str] = {}, timestep: float = 0.001) -> str:
    """MJCF of a pinocchio model of revolute joints (serial or tree).

    Args:
        model: pinocchio model (its own gravity is used).
        sites: MuJoCo site name -> pinocchio frame name.
        timestep: physics step [s].

    Raises:
        ModelError: a joint that is not revolute, or an unknown frame.
    """
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(model.parents[j], []).append(j)
    site_of: dict[int, list[str]] = {}
    for sname, fname in sites.items():
        if not model.existFrame(fname):
            raise ModelError(f"frame {fname!r} not in model {model.name!r}")
        f = model.frames[model.getFrameId(fname)]
        P = f.placement
        site_of.setdefault(f.parentJoint, []).append(
            f'<site name="{sname}" pos="{_f(P.translation)}" quat="{_f(_quat(P.rotation))}" size="0.01"/>'
        )

    def body(j: int) -> str:
        jm = model.joints[j]
        name = jm.shortname()
        if name in _AXES:
            axis = np.array(_AXES[name], dtype=float)
        elif name == "JointModelRevoluteUnaligned":
            axis = np.array(jm.extract().axis, dtype=float)
        else:
            raise ModelError(f"joint {model.names[j]!r} is {name}: only revolute joints are supported")
        P = model.jointPlacements[j]
        I = model.inertias[j]
        Ic = np.array(I.inertia)
        full = [Ic[0, 0], Ic[1, 1], Ic[2, 2], Ic[0, 1], Ic[0, 2], Ic[1, 2]]
        inner = "".join(body(c) for c in children.get(j, []))
        return (
            f'<body name="{model.names[j]}" pos="{_f(P.translation)}" quat="{_f(_quat(P.rotation))}">'
            f'<joint name="{model.names[j]}" type="hinge" axis="{_f(axis)}"/>'
            f'<inertial pos="{_f(I.lever)}" mass="{I.mass:.10g}" fullinertia="{_f(full)}"/>'
            f'{"".join(site_of.get(j, []))}{inner}</body>'
        )

    g = np.array(model.gravity.linear)
    world = "".join(body(c) for c in children.get(0, []))
    return (
        f'<mujoco model="{model.name or "arm"}">'
        f'<compiler angle="radian" balanceinertia="false"/>'
        f'<option timestep="{timestep}" gravity="{_f(g)}" integrator="Euler"><flag contact="disable"/></option>'
        f"<worldbody>{world}</worldbody></mujoco>"
    )


def arm_plant(
    model: pin.Model,
    control_dt: float,
    *,
    sites: Mapping[str, str] = {},
    friction: StribeckFriction | None = None,
    timestep: float = 0.001,
    delay_steps: int = 0,
    environments: Sequence[Environment] = (),
    kernel: str = "numpy",
) -> MujocoPlant:
    """A :class:`MujocoPlant` of a pinocchio model (the 'true' robot of a test)."""
    return MujocoPlant(
        mjcf_from_pinocchio(model, sites, timestep),
        control_dt,
        friction=friction,
        delay_steps=delay_steps,
        environments=environments,
        kernel=kernel,
    )
