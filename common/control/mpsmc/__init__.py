"""Model predictive sliding mode control (MPSMC), thesis chapter 3.

One controller for both teleoperation stations: robust operational-space impedance
control of a torque-controlled, possibly redundant arm with an estimated model.

Typical use::

    from teleop.common.control.mpsmc import MPSMC, MPSMCConfig, Impedance, PositionTask, TorqueLimit

    imp = PositionTask("ee", Impedance(M=2.0, D=40.0, K=200.0, dim=3))
    ctrl = MPSMC(model, MPSMCConfig(dt=0.004), tasks=[imp], limits=[TorqueLimit.symmetric(model.effort, model.nv)])
    imp.set_reference(x_r, xd_r, xdd_r)
    out = ctrl.step(q, qdot, f_ext=F_h)      # out.tau, out.status
"""

from teleop.common.control.mpsmc.config import VARIANTS, MPSMCConfig
from teleop.common.control.mpsmc.controller import MPSMC, STATUSES, ControlOutput
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.control.mpsmc.impedance import DesiredDynamics, Impedance
from teleop.common.control.mpsmc.limits import (
    ControlContext,
    ForbiddenBox,
    HalfSpaceLimit,
    JointPositionLimit,
    Limit,
    LinearInequality,
    TorqueLimit,
)
from teleop.common.control.mpsmc.prediction import DelayPredictor
from teleop.common.control.mpsmc.sliding import (
    NominalVelocity,
    SuperTwisting,
    null_space_sum,
    smooth_sign,
    unit_vector,
)
from teleop.common.control.mpsmc.tasks import (
    JointTask,
    OrientationTask,
    PositionTask,
    Task,
    TaskTerms,
)

__all__ = [
    "MPSMC",
    "STATUSES",
    "VARIANTS",
    "ControlContext",
    "ControlOutput",
    "DelayPredictor",
    "DesiredDynamics",
    "ForbiddenBox",
    "HalfSpaceLimit",
    "Impedance",
    "JointPositionLimit",
    "JointTask",
    "Limit",
    "LinearInequality",
    "MPSMCConfig",
    "NominalVelocity",
    "OrientationTask",
    "PositionTask",
    "StribeckFriction",
    "SuperTwisting",
    "Task",
    "TaskTerms",
    "TorqueLimit",
    "null_space_sum",
    "smooth_sign",
    "unit_vector",
]
