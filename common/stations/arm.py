"""The simulated 7-DoF arm behind the ``arm`` stations (thesis Secs. 4.2-4.3, 4.7).

One :class:`ArmCore` is one station's robot and local controller: a Franka Panda
(example-robot-data) simulated in MuJoCo with its *true* inertias and joint friction,
driven at the control rate by the MPSMC of chapter 3, which knows only an *estimated*
model (every body's mass, CoM and inertia off by up to ``model_error``) and, unless
told otherwise, nothing of the friction. The master (:mod:`teleop.master.arm`) and the
slave (:mod:`teleop.slave.arm`) differ only in the external force acting on the arm
and in the reference and forces they give the controller.

Task frame. The teleoperation channel carries the end-effector (``panda_hand_tcp``)
position along the world axes *relative to its start*, ``x = p - p(0)`` [m], so the
master's and the slave's workspace origins map onto each other and x_m, x_s start at
0 like the ideal stations' (the arms are kinematically identical, k_p = 1 as in
Sec. 4.7). Forces are world-aligned too.

Controller (Secs. 4.2-4.3). Level 1: the Cartesian impedance task ``M ë + D ė + K e = F``
on the TCP position (e = x - x_r, F the force *on* the robot), with the torque limits
of the URDF and the joint range; level 2 (redundancy, "keeping a constant wrist
orientation and minimizing joint velocities"): the start orientation held by an
orientation impedance plus a weighted joint-velocity damping task. ``controller``
selects the MPSMC (joint manifold (4.3)-(4.4), the stations' choice), the MPSMC on task
manifolds (3.61)-(3.62), or plain impedance control (no sliding mode, Sec. 3.2).

Plant. MuJoCo, Euler integration at ``substep`` (a divisor of the control period),
contacts off; per physics step the joint friction ``-tau_f(q')`` (Coulomb + viscous, or
Stribeck (3.78)) and the station's external force at the TCP (the operator's grip or
the slab's wall force (3.81)) are applied as generalised forces. Optional effects of
the thesis's platform (Sec. 4.7): a torque FIR filter and an actuation delay of d
periods, compensated by the controller's d-step prediction (3.72)-(3.77).

Options (``[master.options]`` / ``[slave.options]``, all optional; see
:class:`ArmOptions` for units and defaults): ``model_error``, ``controller``, ``k1``,
``k2``, ``smc_law``, ``friction_viscous``, ``friction_coulomb``, ``friction_static``,
``friction_stribeck``, ``friction_smoothing``, ``friction_estimate``,
``actuation_delay``, ``torque_fir``, ``predict``, ``force_noise``, ``force_sensor``,
``observer_gain``, ``q0``, ``orientation_impedance``, ``joint_damping``,
``joint_weight``, ``kernel``, ``hierarchy``, ``plant_kernel``, ``viewer``, ``render_dir``, ``render_fps``, ``render_size``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin
from teleop.common.control.mpsmc import (
    MPSMC,
    ControlOutput,
    Impedance,
    JointPositionLimit,
    JointTask,
    MPSMCConfig,
    OrientationTask,
    PositionTask,
    StribeckFriction,
    TorqueLimit,
)
from teleop.common.control.mpsmc.config import HIERARCHIES, KERNELS
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.scenario.config import Scenario, StationConfig
from teleop.common.sim.plants.arm import mjcf_from_pinocchio
from teleop.common.sim.plants.mujoco_plant import KERNELS as PLANT_KERNELS
from teleop.common.sim.plants.mujoco_plant import MujocoPlant
from teleop.common.validate import boolean, choice, number

_OBJ_SITE = int(mujoco.mjtObj.mjOBJ_SITE)
_object_velocity = mujoco.mj_objectVelocity
_apply_ft = mujoco.mj_applyFT

__all__ = [
    "ARM_FIELDS",
    "ARM_TIMING_FIELDS",
    "CONTROLLERS",
    "PANDA_READY",
    "TCP",
    "ArmCore",
    "ArmOptions",
    "ForceAtTcp",
    "TorqueFIR",
    "check_arm_scenario",
]

#: Franka Panda "ready" configuration [rad]: TCP at (0.307, 0, 0.487) m, pointing down.
PANDA_READY: tuple[float, ...] = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
#: pinocchio frame of the end effector (the task frame's origin)
TCP = "panda_hand_tcp"
#: MuJoCo site at the TCP
SITE = "ee"
#: ``controller`` option -> MPSMCConfig variant (None: the config's own joint manifold)
CONTROLLERS: dict[str, str | None] = {"mpsmc": None, "mpsmc-task": "mpsmc", "impedance": "impedance"}
_FORCE_SENSORS = ("ideal", "observer")
_SALT = {"master": 1, "slave": 2}

#: ``/arm`` topic fields: one record per control tick, every value at the tick's start
#: time ``t`` except ``tau_applied`` (held over the period that follows).
ARM_FIELDS: dict[str, str] = {
    "t": "number",            # tick time [s]
    "q": "array",             # joint positions (7,) [rad]
    "qd": "array",            # joint velocities (7,) [rad/s]
    "x": "array",             # TCP position in the task frame, p - p(0) (3,) [m]
    "xd": "array",            # TCP velocity (3,) [m/s]
    "x_r": "array",           # impedance reference x_r (task frame) (3,) [m]
    "xd_r": "array",          # its velocity (3,) [m/s]
    "xdd_r": "array",         # its acceleration (3,) [m/s^2]
    "f_ext": "array",         # measured external force on the robot given to the MPSMC (3,) [N]
    "f_virtual": "array",     # virtual force of the impedance only (-k_f F_e^d, hold damping) (3,) [N]
    "e_ori": "number",        # wrist orientation error |log3(R R_0^T)| [rad]
    "tau": "array",           # torque commanded by the MPSMC, clipped (7,) [N m]
    "tau_req": "array",       # torque before clipping (7,) [N m]
    "tau_applied": "array",   # torque acting on the plant over this period (FIR, delay) (7,) [N m]
    "tau_friction": "array",  # true joint friction tau_f(q') of the plant at t (7,) [N m] (ground truth)
    "v0": "array",            # nominal auxiliary control (7,) [rad/s^2]
    "v_smc": "array",         # sliding-mode auxiliary control (7,) [rad/s^2]
    "sigma": "array",         # joint sliding variable Sigma_q (4.3) (7,) [rad/s]
    "status": "string",       # MPSMC tick status: ok | degraded | relaxed | fallback
    "qp": "string",           # QP level statuses joined by ',' ("closed-form" on the fast path)
    "saturated": "boolean",   # torque clipped to the limits
}
#: ``/loop/arm`` topic fields (real-time runs only): where a station step's time goes.
ARM_TIMING_FIELDS: dict[str, str] = {"t": "number", "control": "number", "qp": "number", "plant": "number"}


# ------------------------------------------------------------------------- options
def _vec(value: Any, key: str, n: int, *, lo: float | None = None, lo_open: bool = False) -> tuple[float, ...]:
    """A scalar (broadcast) or a list of ``n`` numbers."""
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ConfigError(key, f"needs {n} numbers (or one scalar), got {len(value)}")
        return tuple(number(v, f"{key}[{i}]", lo=lo, lo_open=lo_open) for i, v in enumerate(value))
    x = number(value, key, lo=lo, lo_open=lo_open)
    return (x,) * n


@dataclass(frozen=True)
class ArmOptions:
    """The ``options`` table of an ``arm`` station, validated.

    Attributes:
        model_error: relative inertial error of the controller's model, in [0, 1)
            (:meth:`RobotModel.perturbed`, seeded from ``scenario.seed`` and the role).
        controller: ``"mpsmc"`` (joint manifold (4.3), default), ``"mpsmc-task"``
            (task manifolds (3.61)-(3.62)) or ``"impedance"`` (no sliding mode).
        k1: super-twisting gain, scalar or 7 values [(rad/s)^0.5/s]
            (default 30 on joints 1-4, 40 on the wrist).
        k2: super-twisting integral gain, scalar or 7 values [rad/s^2]
            (default 50 on joints 1-4, 400, 400, 2000 on the wrist). The wrist links
            are light (B_55, B_66 ≈ 0.05, B_77 ≈ 0.007 kg m² against 0.5-1.5 on
            joints 1-4), so the same friction torque is a 10-100 times larger
            acceleration disturbance there; measured on a 4 s free-motion run with
            the default friction, a uniform k2 = 200 left |Σ_7| at 2 rad/s rms and an
            impedance error of 1.2 N rms, these gains 0.02 rad/s and 0.13 N.
        smc_law: ``"unit_vector"`` (3.55)/(3.80) or ``"elementwise"`` (4.4).
        friction_viscous: plant viscous friction b, scalar or 7 [N m s/rad].
        friction_coulomb: plant Coulomb friction tau_c, scalar or 7 [N m].
        friction_static: plant static friction tau_s (default: = tau_c, no Stribeck
            effect), scalar or 7 [N m].
        friction_stribeck: Stribeck decay alpha [s/rad] (used when tau_s != tau_c).
        friction_smoothing: velocity scale of the plant's smoothed sign [rad/s].
        friction_estimate: fraction of the true friction the controller models (0:
            unmodelled; 1: exact), in [0, 2].
        actuation_delay: plant actuation delay d [control periods].
        torque_fir: taps of an FIR filter on the commanded torque (normalised to sum
            1; empty: none), oldest-last: ``tau_f[k] = sum_i w_i tau[k - i]``.
        predict: compensate delay + FIR group delay with the d-step prediction
            (3.72)-(3.77) (only when there is a delay).
        force_noise: std of the force sensor's white noise [N] (master wrist F/T,
            slave end-effector force), seeded.
        force_sensor: ``"ideal"`` (the applied force, + noise) or ``"observer"`` (a
            generalised-momentum observer on the estimated model, thesis Sec. 4.7).
        observer_gain: bandwidth K_O of the momentum observer [1/s].
        q0: start configuration (7,) [rad].
        orientation_impedance: (M, D, K) of the wrist orientation task [kg m^2,
            N m s/rad, N m/rad] (M = 1 as in Table 3.2).
        joint_damping: D of the minimal-joint-velocity task [1/s].
        joint_weight: its weight against the orientation task.
        kernel: ``"numpy"`` (default) or ``"native"``: the MPSMC's closed-form tick in
            one compiled call (:mod:`teleop.common.control.mpsmc.native`; equal to the
            numpy path to rounding, not bit for bit; the joint-manifold controllers
            ``mpsmc`` only).
        hierarchy: ``"cascade"`` (default) or ``"daqp"``: how a tick that needs the QP
            solves the hierarchy (``MPSMCConfig.hierarchy``; ``"daqp"``: one call of DAQP's
            lexicographic solver, :mod:`teleop.common.control.lexqp`; with ``kernel =
            "native"`` such ticks stay in the compiled kernel).
        plant_kernel: ``"numpy"`` (default) or ``"native"``: the simulated plant's
            control period (physics steps, friction (3.78), the station's force at the
            TCP) in one compiled call (``common/sim/plants/_plant.c``; equal to the numpy
            path to rounding, not bit for bit).
        viewer: open MuJoCo's passive viewer when a display exists.
        render_dir: write PNG frames of the arm there (offscreen; "" for none).
        render_fps: frame rate of ``render_dir`` [1/s].
        render_size: (width, height) of the frames [px].
    """

    model_error: float = 0.2
    controller: str = "mpsmc"
    k1: tuple[float, ...] = (30.0,) * 4 + (40.0,) * 3
    k2: tuple[float, ...] = (50.0,) * 4 + (400.0, 400.0, 2000.0)
    smc_law: str = "unit_vector"
    friction_viscous: tuple[float, ...] = (0.2,) * 7
    friction_coulomb: tuple[float, ...] = (0.8,) * 4 + (0.4,) * 3
    friction_static: tuple[float, ...] | None = None
    friction_stribeck: tuple[float, ...] = (10.0,) * 7
    friction_smoothing: float = 0.05
    friction_estimate: float = 0.0
    actuation_delay: int = 0
    torque_fir: tuple[float, ...] = ()
    predict: bool = True
    force_noise: float = 0.0
    force_sensor: str = "ideal"
    observer_gain: float = 50.0
    q0: tuple[float, ...] = PANDA_READY
    orientation_impedance: tuple[float, float, float] = (1.0, 20.0, 100.0)
    joint_damping: float = 10.0
    joint_weight: float = 0.01
    kernel: str = "numpy"
    hierarchy: str = "cascade"
    plant_kernel: str = "numpy"
    viewer: bool = False
    render_dir: str = ""
    render_fps: float = 25.0
    render_size: tuple[int, int] = (640, 480)

    @classmethod
    def from_table(cls, table: Mapping[str, Any], key: str) -> ArmOptions:
        """Validates an options table.

        Args:
            table: the station's ``options`` table.
            key: its dotted key (``"master.options"``), named in errors.

        Raises:
            ConfigError: ``"<key>.<name>"`` of an unknown key or a bad value.
        """
        known = {f.name for f in fields(cls)}
        for name in table:
            if name not in known:
                raise ConfigError(f"{key}.{name}", f"unknown option of an arm station; known: {', '.join(sorted(known))}")
        kw: dict[str, Any] = {}
        g = table.get
        k = lambda name: f"{key}.{name}"
        if "model_error" in table:
            kw["model_error"] = number(g("model_error"), k("model_error"), lo=0.0, hi=1.0, hi_open=True)
        if "controller" in table:
            kw["controller"] = choice(g("controller"), k("controller"), tuple(CONTROLLERS))
        for name in ("k1", "k2", "friction_viscous", "friction_coulomb", "friction_static", "friction_stribeck"):
            if name in table:
                kw[name] = _vec(g(name), k(name), 7, lo=0.0)
        if "smc_law" in table:
            kw["smc_law"] = choice(g("smc_law"), k("smc_law"), ("unit_vector", "elementwise"))
        if "kernel" in table:
            kw["kernel"] = choice(g("kernel"), k("kernel"), KERNELS)
        if "hierarchy" in table:
            kw["hierarchy"] = choice(g("hierarchy"), k("hierarchy"), HIERARCHIES)
        if "plant_kernel" in table:
            kw["plant_kernel"] = choice(g("plant_kernel"), k("plant_kernel"), PLANT_KERNELS)
        if "friction_smoothing" in table:
            kw["friction_smoothing"] = number(g("friction_smoothing"), k("friction_smoothing"), lo=0.0)
        if "friction_estimate" in table:
            kw["friction_estimate"] = number(g("friction_estimate"), k("friction_estimate"), lo=0.0, hi=2.0)
        if "actuation_delay" in table:
            d = g("actuation_delay")
            if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 50:
                raise ConfigError(k("actuation_delay"), f"must be an integer in [0, 50] [periods], got {d!r}")
            kw["actuation_delay"] = d
        if "torque_fir" in table:
            taps = g("torque_fir")
            if not isinstance(taps, (list, tuple)) or len(taps) > 200:
                raise ConfigError(k("torque_fir"), f"must be a list of at most 200 taps, got {taps!r}")
            w = tuple(number(v, f"{k('torque_fir')}[{i}]", lo=0.0) for i, v in enumerate(taps))
            if w and sum(w) <= 0:
                raise ConfigError(k("torque_fir"), "taps must not all be zero")
            kw["torque_fir"] = tuple(x / sum(w) for x in w) if w else ()
        for name in ("predict", "viewer"):
            if name in table:
                kw[name] = boolean(g(name), k(name))
        if "force_noise" in table:
            kw["force_noise"] = number(g("force_noise"), k("force_noise"), lo=0.0)
        if "force_sensor" in table:
            kw["force_sensor"] = choice(g("force_sensor"), k("force_sensor"), _FORCE_SENSORS)
        if "observer_gain" in table:
            kw["observer_gain"] = number(g("observer_gain"), k("observer_gain"), lo=0.0, lo_open=True)
        if "q0" in table:
            kw["q0"] = _vec(g("q0"), k("q0"), 7)
        if "orientation_impedance" in table:
            v = g("orientation_impedance")
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise ConfigError(k("orientation_impedance"), f"must be [M, D, K], got {v!r}")
            kw["orientation_impedance"] = (
                number(v[0], k("orientation_impedance") + "[0]", lo=0.0, lo_open=True),
                number(v[1], k("orientation_impedance") + "[1]", lo=0.0),
                number(v[2], k("orientation_impedance") + "[2]", lo=0.0),
            )
        if "joint_damping" in table:
            kw["joint_damping"] = number(g("joint_damping"), k("joint_damping"), lo=0.0)
        if "joint_weight" in table:
            kw["joint_weight"] = number(g("joint_weight"), k("joint_weight"), lo=0.0, lo_open=True)
        if "render_dir" in table:
            rd = g("render_dir")
            if not isinstance(rd, str):
                raise ConfigError(k("render_dir"), f"must be a path string, got {rd!r}")
            kw["render_dir"] = rd
        if "render_fps" in table:
            kw["render_fps"] = number(g("render_fps"), k("render_fps"), lo=0.0, lo_open=True, hi=1000.0)
        if "render_size" in table:
            v = g("render_size")
            if (not isinstance(v, (list, tuple)) or len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, int) or not 16 <= x <= 4096 for x in v)):
                raise ConfigError(k("render_size"), f"must be [width, height] in pixels (16..4096), got {v!r}")
            kw["render_size"] = (int(v[0]), int(v[1]))
        return cls(**kw)

    @property
    def fir_delay(self) -> float:
        """Group delay of the torque FIR [periods]: sum_i i w_i (0 without a filter)."""
        return float(sum(i * w for i, w in enumerate(self.torque_fir)))

    @property
    def prediction_steps(self) -> int:
        """Steps d of the controller's prediction (3.72)-(3.77): delay + rounded FIR delay."""
        if not self.predict:
            return 0
        return self.actuation_delay + round(self.fir_delay)


def check_arm_scenario(scenario: Scenario, role: str) -> StationConfig:
    """Checks what an ``arm`` station needs of the scenario; returns its station table.

    Raises:
        ConfigError: ``scenario.dof`` is not 3, or the physics step does not divide
            the control period (``<role>.substep``), or is too coarse for the arm.
    """
    if scenario.scenario.dof != 3:
        raise ConfigError("scenario.dof", f"an arm station teleoperates the end-effector position: needs dof = 3, "
                                          f"got {scenario.scenario.dof}")
    st: StationConfig = getattr(scenario, role)
    period = 1.0 / st.rate
    n = period / st.substep
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ConfigError(f"{role}.substep", f"MuJoCo timestep {st.substep:g} s does not divide the control "
                                             f"period {period:g} s")
    if st.substep > 2e-3:
        raise ConfigError(f"{role}.substep", f"MuJoCo timestep {st.substep:g} s is too coarse for the arm's "
                                             "friction and contact (at most 2e-3 s)")
    return st


# ------------------------------------------------------------------------ plant parts
class TorqueFIR:
    """FIR filter on the commanded joint torque: ``y[k] = sum_i w_i u[k - i]``.

    The history starts filled with the first command (the torque held before t_0).

    Args:
        taps: weights w_0, w_1, ... (normalised), shape (L,).
        n: number of joints.
    """

    def __init__(self, taps: Sequence[float], n: int) -> None:
        self.taps = np.asarray(taps, dtype=float)
        self.n = n
        self._hist: deque[np.ndarray] = deque(maxlen=len(self.taps))

    def __repr__(self) -> str:
        return f"TorqueFIR({len(self.taps)} taps, group delay {float(np.arange(len(self.taps)) @ self.taps):g} periods)"

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """Filters one command (n,) [N m]; returns the filtered torque (n,)."""
        if not len(self.taps):
            return u
        h = self._hist
        if not h:
            h.extend(np.array(u, dtype=float) for _ in range(len(self.taps)))
        h.appendleft(np.array(u, dtype=float))
        out = np.zeros(self.n)
        for w, x in zip(self.taps, h):
            out += w * x
        return out


class ForceAtTcp:
    """A world-aligned force at the TCP site, evaluated at every physics step.

    The force law ``law(t, x, v) -> F`` (force on the robot [N], shape (3,)) reads the
    plant time t [s] and the TCP position in the task frame x [m] and velocity v
    [m/s]; this is how the operator's grip (master) and the slab (3.81) (slave) act.

    Attributes:
        force: the force applied at the last physics step, shape (3,) [N] (what an
            ideal wrist force sensor reads).
    """

    def __init__(self, law: Callable[[float, np.ndarray, np.ndarray], np.ndarray], origin: np.ndarray,
                 native_law: tuple | Callable[[float, float, int], tuple] | None = None) -> None:
        self.law = law
        #: the same law as numbers the compiled plant period evaluates itself (no Python
        #: call per physics step), or None: ``(1, axis, x_e, K_e, D_e)``, the slab (3.81);
        #: or a callable ``(t0, ts, n) -> (2, K_h, D_h, refs)`` giving a period's grip, refs
        #: the (n, 6) references (x_r, x_r') at the physics-step times t0, t0 + ts, ...
        self.native_law = native_law
        self.origin = np.asarray(origin, dtype=float).copy()
        self.force = np.zeros(3)
        self._sid: int | None = None
        self._ids: tuple[int, int] | None = None  # (site, body) ids
        self._v6 = np.zeros(6)
        self._zero = np.zeros(3)

    def __repr__(self) -> str:
        return f"ForceAtTcp({self.law!r})"

    def state(self, plant: MujocoPlant, fresh: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (task frame) [m] and world velocity [m/s], each (3,).

        Args:
            plant: the plant.
            fresh: recompute the kinematics of the current state first (after
                ``mj_step2`` the kinematic quantities are those of the physics step's
                start); inside a physics step (after ``mj_step1``) they are current.
        """
        if self._sid is None:
            self._sid = plant.site_id(SITE)
        m, d = plant.model, plant.data
        if fresh:
            done = plant.fresh_site_state  # the compiled period did exactly this at its end
            if done is not None:
                plant.fresh_site_state = None
                return done
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_comVel(m, d)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._sid, self._v6, 0)
        return d.site_xpos[self._sid] - self.origin, self._v6[3:].copy()

    def native_spec(self, plant: MujocoPlant) -> tuple[Callable[[float, np.ndarray, np.ndarray], np.ndarray],
                                                         np.ndarray, int, int]:
        """(law, origin, site id, body id): what the compiled plant period (``MujocoPlant(kernel="native")``)
        needs to evaluate this force at every physics step (:attr:`native_law` where given, else
        the callable); it sets :attr:`force` after the period."""
        if self._sid is None:
            self._sid = plant.site_id(SITE)
        law = self.native_law if isinstance(self.native_law, tuple) else self.law
        return law, self.origin, self._sid, int(plant.model.site_bodyid[self._sid])

    @property
    def period_law(self) -> Callable[[float, float, int], tuple] | None:
        """:attr:`native_law` where it is given per period (the grip), else None."""
        nl = self.native_law
        return None if nl is None or isinstance(nl, tuple) else nl

    def apply(self, plant: MujocoPlant, qfrc: np.ndarray) -> None:
        """Adds the force's generalised force to ``qfrc`` (MujocoPlant environment hook).

        The same as ``F = law(t, *state(plant))`` and ``mj_applyFT`` at the site, with
        the site's ids looked up once.
        """
        ids = self._ids
        if ids is None:
            if self._sid is None:
                self._sid = plant.site_id(SITE)
            sid = self._sid
            ids = self._ids = (sid, int(plant.model.site_bodyid[sid]))
        sid, body = ids
        m, d = plant.model, plant.data
        v6 = self._v6
        _object_velocity(m, d, _OBJ_SITE, sid, v6, 0)
        p = d.site_xpos[sid]
        f = np.asarray(self.law(d.time, p - self.origin, v6[3:].copy()), dtype=float)
        self.force = f
        if f[0] != 0.0 or f[1] != 0.0 or f[2] != 0.0:
            _apply_ft(m, d, f, self._zero, p, body, qfrc)


def _visual_model(xml: str, wall: tuple[int, float] | None, origin: np.ndarray | None) -> mujoco.MjModel:
    """The plant model with capsule links, a floor and the slab added for viewing only.

    The geoms carry no mass (every body has an explicit ``<inertial>``) and contacts
    are off, so the dynamics are those of the bare model.
    """
    spec = mujoco.MjSpec.from_string(xml)
    bodies = [b for b in spec.bodies if b.name != "world"]
    for b in bodies:
        kids = list(b.bodies)
        for c in kids:
            p = np.asarray(c.pos, dtype=float)
            if np.linalg.norm(p) > 1e-3:
                gm = b.add_geom()
                gm.type = mujoco.mjtGeom.mjGEOM_CAPSULE
                gm.fromto = [0.0, 0.0, 0.0, *p.tolist()]
                gm.size = [0.045, 0.0, 0.0]
                gm.rgba = [0.85, 0.85, 0.88, 1.0]
                gm.contype = gm.conaffinity = 0
        sph = b.add_geom()
        sph.type = mujoco.mjtGeom.mjGEOM_SPHERE
        sph.size = [0.055, 0.0, 0.0]
        sph.rgba = [0.3, 0.3, 0.35, 1.0]
        sph.contype = sph.conaffinity = 0
    world = spec.worldbody
    if bodies:  # pedestal up to the first joint
        base = world.add_geom()
        base.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        base.fromto = [0.0, 0.0, 0.0, *np.asarray(bodies[0].pos, dtype=float).tolist()]
        base.size = [0.06, 0.0, 0.0]
        base.rgba = [0.3, 0.3, 0.35, 1.0]
        base.contype = base.conaffinity = 0
    for site in spec.sites:  # the TCP, in red
        body = site.parent
        tip = body.add_geom()
        tip.type = mujoco.mjtGeom.mjGEOM_SPHERE
        tip.pos = np.asarray(site.pos, dtype=float).tolist()
        tip.size = [0.025, 0.0, 0.0]
        tip.rgba = [0.85, 0.15, 0.1, 1.0]
        tip.contype = tip.conaffinity = 0
        hand = body.add_geom()
        hand.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        hand.fromto = [0.0, 0.0, 0.0, *tip.pos.tolist()]
        hand.size = [0.03, 0.0, 0.0]
        hand.rgba = [0.85, 0.85, 0.88, 1.0]
        hand.contype = hand.conaffinity = 0
    floor = world.add_geom()
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [1.5, 1.5, 0.05]
    floor.rgba = [0.55, 0.6, 0.65, 1.0]
    floor.contype = floor.conaffinity = 0
    light = world.add_light()
    light.pos = [0.5, -0.5, 2.5]
    light.dir = [-0.2, 0.2, -1.0]
    if wall is not None and origin is not None:
        axis, x_e = wall
        centre = np.array(origin, dtype=float)
        centre[axis] += x_e + 0.01
        half = [0.15, 0.15, 0.15]
        half[axis] = 0.01
        slab = world.add_geom()
        slab.type = mujoco.mjtGeom.mjGEOM_BOX
        slab.pos = centre.tolist()
        slab.size = half
        slab.rgba = [0.6, 0.65, 0.75, 0.8]
        slab.contype = slab.conaffinity = 0
    return spec.compile()


class MomentumObserver:
    """Generalised-momentum observer of the external joint torque (thesis Sec. 4.7).

    ``r = K_O (B̂ q' - ∫ (tau - τ̂_f + Ĉᵀ q' - ĝ + r) dt - p_0)``, discretised at the
    control period with the *estimated* model (pinocchio, its own data); the external
    force on the robot at the TCP is ``F̂ = (J_pᵀ)⁺ r``. Unmodelled friction and model
    error appear in F̂: that is the sensor's real error. With the MPSMC it matters more
    than the observer's bandwidth: the sliding mode cancels the model error, the
    observer reads that cancelling torque as an external force, and the impedance then
    yields to it. Measured on the Sec. 4.7 press: with the exact model and no friction
    the hold force reads 1.17 N for 1.19 N true; with 20 % model error and the default
    friction 1.6 N in free motion (and ~0.9 N rms on the other axes), and the slave
    stops short of the slab.

    Args:
        model: the estimated model.
        gain: K_O [1/s].
        dt: period [s].
        friction: the controller's friction estimate, subtracted from the torque
            (None: friction is read as external torque).
    """

    def __init__(self, model: RobotModel, gain: float, dt: float, friction: StribeckFriction | None = None) -> None:
        self.friction = friction
        self._model = model.pin_model
        self._data = self._model.createData()
        self._fid = self._model.getFrameId(TCP)
        self.gain, self.dt = float(gain), float(dt)
        self._integral: np.ndarray | None = None
        self.r = np.zeros(self._model.nv)

    def __repr__(self) -> str:
        return f"MomentumObserver(K_O={self.gain} 1/s)"

    def update(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Advances with the state now and the torque applied over the last period.

        Returns:
            F̂, the estimated external force on the robot at the TCP, shape (3,) [N].
        """
        m, d = self._model, self._data
        pin.crba(m, d, q)
        B = np.triu(d.M) + np.triu(d.M, 1).T
        p = B @ v
        C = pin.computeCoriolisMatrix(m, d, q, v)
        g = pin.computeGeneralizedGravity(m, d, q)
        if self._integral is None:
            self._integral = p.copy()
        else:
            tau_f = self.friction.torque(v) if self.friction is not None else 0.0
            self._integral += self.dt * (tau - tau_f + C.T @ v - g + self.r)
        self.r = self.gain * (p - self._integral)
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        Jp = pin.getFrameJacobian(m, d, self._fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        return np.linalg.lstsq(Jp.T, self.r, rcond=None)[0]


# ----------------------------------------------------------------------------- core
class ArmCore:
    """One simulated panda and its MPSMC: what an ``arm`` station steps.

    Args:
        role: ``"master"`` or ``"slave"``.
        scenario: the validated scenario (``scenario.seed`` seeds the model error
            and the sensor noise).
        impedance: desired (M, D, K) of the Cartesian task, scalars [kg, Ns/m, N/m]
            ((4.5) for the master, (4.10) for the slave).
        options: the station's :class:`ArmOptions`.
        force_law: the external force on the robot at the TCP, ``(t, x, v) -> F``.
        wall: (axis, x_e) of the slab, for the view only.
        native_law: ``force_law`` as numbers, for ``plant_kernel = "native"`` (see
            :attr:`ForceAtTcp.native_law`); None: the compiled period calls ``force_law``.

    Raises:
        ConfigError: a physics step that does not divide the period.
    """

    def __init__(self, role: str, scenario: Scenario, impedance: tuple[float, float, float],
                 options: ArmOptions, force_law: Callable[[float, np.ndarray, np.ndarray], np.ndarray],
                 wall: tuple[int, float] | None = None,
                 native_law: tuple | Callable[[float, float, int], tuple] | None = None) -> None:
        st = check_arm_scenario(scenario, role)
        self.role = role
        self.options = o = options
        self.dt = dt = st.period_ns * 1e-9
        seed = scenario.scenario.seed * 16 + _SALT[role]
        true = RobotModel.panda()
        self.model = est = true.perturbed(o.model_error, seed=seed) if o.model_error > 0 else true
        static = o.friction_static if o.friction_static is not None else o.friction_coulomb
        self.friction = StribeckFriction(np.array(o.friction_viscous), np.array(o.friction_coulomb),
                                         np.array(static), np.array(o.friction_stribeck),
                                         smoothing=o.friction_smoothing)
        q0 = np.array(o.q0, dtype=float)
        if np.any(q0 < true.lower) or np.any(q0 > true.upper):
            raise ConfigError(f"{role}.options.q0", f"outside the joint range [{true.lower}, {true.upper}]")
        kin0 = true.compute(q0, np.zeros(7))
        R0, p0 = kin0.pose(TCP)
        self.p0 = np.array(p0)
        self.R0 = np.array(R0)
        self.law = ForceAtTcp(force_law, self.p0, native_law)
        xml = mjcf_from_pinocchio(true.pin_model, {SITE: TCP}, timestep=st.substep)
        visual = o.viewer or bool(o.render_dir)
        mjmodel = _visual_model(xml, wall, self.p0) if visual else mujoco.MjModel.from_xml_string(xml)
        try:
            self.plant = MujocoPlant(mjmodel, dt, friction=self.friction, delay_steps=o.actuation_delay,
                                     environments=[self.law], kernel=o.plant_kernel)
        except ConfigError as exc:
            if exc.key == "kernel":
                raise ConfigError(f"{role}.options.plant_kernel", exc.message) from exc
            raise ConfigError(f"{role}.substep", str(exc)) from exc
        self.plant.reset(q0)
        self.fir = TorqueFIR(o.torque_fir, 7)

        # the controller: estimated model only (Secs. 4.2-4.3)
        d = o.prediction_steps
        cfg = MPSMCConfig(dt=dt, k1=o.k1, k2=o.k2, smc_law=o.smc_law, delay_steps=d, predict_delay=d > 0,
                          kernel=o.kernel, hierarchy=o.hierarchy)
        variant = CONTROLLERS[o.controller]
        if variant is not None:
            cfg = cfg.with_variant(variant)
        M, D, K = impedance
        self.task = PositionTask(TCP, Impedance(M, D, K, dim=3), "xyz", name="ee")
        Mo, Do, Ko = o.orientation_impedance
        self.orientation = OrientationTask(TCP, Impedance(Mo, Do, Ko, dim=3), name="orientation")
        self.orientation.set_reference(self.R0)
        self.joints = JointTask(7, Impedance(1.0, o.joint_damping, 0.0, dim=7), weight=o.joint_weight,
                                name="joint_velocity")
        limits = [TorqueLimit(-est.effort, est.effort, 7), JointPositionLimit(est.lower, est.upper, horizon=0.2)]
        fest = self.friction.scaled(o.friction_estimate, smoothing=max(o.friction_smoothing, 0.05)) \
            if o.friction_estimate > 0 else None
        try:
            self.ctrl = MPSMC(est, cfg, [self.task, [self.orientation, self.joints]], limits, friction=fest)
        except ConfigError as exc:
            if exc.key not in ("kernel", "hierarchy"):
                raise
            raise ConfigError(f"{role}.options.{exc.key}", exc.message) from exc
        self.task.set_reference(self.p0)
        self._ref = (np.zeros(3), np.zeros(3), np.zeros(3))
        self.rng = np.random.default_rng(seed + 8)
        self.observer = MomentumObserver(est, o.observer_gain, dt, fest) if o.force_sensor == "observer" else None
        self._tau_applied_last = np.zeros(7)
        self.last: ControlOutput | None = None
        self.record: dict[str, Any] = {}
        self._tcp_cache: tuple[np.ndarray, np.ndarray] | None = None
        self.timing: dict[str, float] = {}
        self.view: Any = None
        if visual:
            from teleop.common.stations.arm_view import ArmView

            self.view = ArmView(role, self.plant, o, scenario.master.rate if role == "master" else scenario.slave.rate)

    def __repr__(self) -> str:
        o = self.options
        return (f"ArmCore({self.role}, panda, model_error={o.model_error}, controller={o.controller!r}, "
                f"{self.ctrl.config!r}, task={self.task!r}, plant={self.plant!r}, fir={self.fir!r}, "
                f"sensor={o.force_sensor!r}, noise={o.force_noise} N)")

    # --------------------------------------------------------------- measurements
    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position in the task frame [m] and velocity [m/s] now, each (3,)."""
        x, v = self.law.state(self.plant, fresh=True)
        self._tcp_cache = (x.copy(), v)
        return x.copy(), v

    def _tcp_now(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`tcp`, reusing the values of a call since the last physics step (the
        stations read the TCP after each step; the next tick starts from that state)."""
        c = self._tcp_cache
        if c is None:
            return self.tcp()
        return c[0].copy(), c[1].copy()

    def measure(self, true_force: np.ndarray) -> np.ndarray:
        """The force sensor: external force on the robot now, shape (3,) [N].

        ``"ideal"``: ``true_force`` plus the configured white noise; ``"observer"``:
        the momentum observer's estimate from q, q' and the torque applied over the
        last period.
        """
        if self.observer is not None:
            f = self.observer.update(self.plant.q, self.plant.v, self._tau_applied_last)
        else:
            f = np.array(true_force, dtype=float)
        if self.options.force_noise > 0:
            f = f + self.rng.normal(0.0, self.options.force_noise, 3)
        return f

    # ---------------------------------------------------------------------- step
    def set_reference(self, x_r: np.ndarray, xd_r: np.ndarray, xdd_r: np.ndarray, t: float) -> None:
        """Impedance reference in the task frame at time ``t`` [s]: (3,) each [m, m/s, m/s^2].

        Held over the period as a constant-acceleration trajectory, so that the
        d-step prediction (3.75) evaluates it d periods ahead.
        """
        self._ref = (np.array(x_r, dtype=float), np.array(xd_r, dtype=float), np.array(xdd_r, dtype=float))
        if self.ctrl.config.predict_delay:
            p0, x0, v0, a0 = self.p0, *self._ref

            def trajectory(tt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
                s = tt - t
                return p0 + x0 + v0 * s + 0.5 * a0 * s * s, v0 + a0 * s, a0

            self.task.set_trajectory(trajectory)
        else:
            self.task.set_reference(self.p0 + self._ref[0], self._ref[1], self._ref[2])

    def step(self, t: float, f_ext: np.ndarray, f_virtual: np.ndarray) -> ControlOutput:
        """One control tick at ``t`` [s] and one control period of physics.

        Args:
            t: tick time [s].
            f_ext: measured external force on the robot at the TCP, (3,) [N].
            f_virtual: force entering the impedance only, (3,) [N].

        Returns:
            The MPSMC's output of this tick.
        """
        plant = self.plant
        q, v = plant.q, plant.v
        x, xd = self._tcp_now()
        R = plant.data.site_xmat[self.law._sid].reshape(3, 3)
        r = pin.log3(R @ self.R0.T)
        r0, r1, r2 = r.tolist()
        # |r| as OpenBLAS's ddot sums three terms (in order, no FMA: the same bits on the
        # golden test's kernels), without a BLAS call that releases the GIL mid-step
        e_ori = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        c0 = time.perf_counter()
        out = self.ctrl.step(q, v, f_ext=f_ext, t=t, f_virtual=f_virtual)
        c1 = time.perf_counter()
        tau = self.fir(out.tau)
        plant.step(tau)
        self._tcp_cache = None
        c2 = time.perf_counter()
        self._tau_applied_last = plant.applied_torque.copy()
        self.last = out
        x_r, xd_r, xdd_r = self._ref
        self.record = {
            "t": t, "q": q, "qd": v, "x": x, "xd": xd, "x_r": x_r, "xd_r": xd_r, "xdd_r": xdd_r,
            "f_ext": np.array(f_ext, dtype=float), "f_virtual": np.array(f_virtual, dtype=float), "e_ori": e_ori,
            "tau": np.array(out.tau), "tau_req": np.array(out.tau_requested), "tau_applied": self._tau_applied_last,
            # the plant's first physics step evaluated tau_f at this very q' (mj_step1
            # leaves qvel alone): the same array as self.friction.torque(v)
            "tau_friction": plant.friction_torque_start, "v0": np.array(out.v0), "v_smc": np.array(out.v_smc),
            "sigma": np.array(out.sigma_q),
            "status": out.status, "qp": ",".join(out.qp_status), "saturated": bool(out.saturated),
        }
        self.timing = {"t": t, "control": c1 - c0, "qp": float(out.timings.get("qp", 0.0)), "plant": c2 - c1}
        if self.view is not None:
            self.view.update(t + self.dt)
        return out

    def close(self) -> None:
        """Closes the viewer/renderer, if any."""
        if self.view is not None:
            self.view.close()


