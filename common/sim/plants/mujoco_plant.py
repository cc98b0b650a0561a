"""A thin MuJoCo plant wrapper (dm_control ``Physics`` style).

It exchanges with the controller only what real hardware would: joint positions and
velocities out, joint torques in, and the readings of explicit sensors (an
end-effector force sensor). It never exposes the model's inertial parameters to the
control code. Joint friction (3.78) and environment forces are applied as generalised
forces at every physics step; an actuation delay of d control periods is a FIFO of
torque commands. MuJoCo warnings (bad qacc, non-finite state, ...) raise
:class:`PlantError`.
"""

from __future__ import annotations

import ctypes
import math
from collections import deque
from collections.abc import Sequence
from typing import Protocol

import mujoco
import numpy as np
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.errors import ConfigError, TeleopError

_add_reduce = np.add.reduce

__all__ = ["KERNELS", "Environment", "MujocoPlant", "PlantError"]

#: values of MujocoPlant's ``kernel``
KERNELS = ("numpy", "native")


class PlantError(TeleopError, RuntimeError):
    """The simulation diverged or MuJoCo raised a warning.

    Attributes:
        time: simulation time of the failure [s].
        warnings: names of the MuJoCo warnings that fired.
    """

    def __init__(self, message: str, time: float = float("nan"), warnings: Sequence[str] = ()) -> None:
        self.time = time
        self.warnings = tuple(warnings)
        super().__init__(f"t={time:.4f} s: {message}")


class Environment(Protocol):
    """Something that pushes on the robot (a wall, a hand): called every physics step."""

    def apply(self, plant: MujocoPlant, qfrc: np.ndarray) -> None:
        """Add this environment's generalised force to ``qfrc`` (shape (nv,))."""


_WARNINGS = [(int(getattr(mujoco.mjtWarning, n)), n) for n in dir(mujoco.mjtWarning) if n.startswith("mjWARN_")]


class MujocoPlant:
    """MuJoCo model stepped at a control period that is a whole number of physics steps.

    Args:
        model: compiled :class:`mujoco.MjModel` or an MJCF string.
        control_dt: controller period [s]; must be a whole multiple of the model timestep.
        friction: true joint friction (3.78) applied as ``-τ_f(q̇)`` (None: none).
        delay_steps: actuation delay d [periods]: the torque given to :meth:`step` at
            tick k acts during tick k+d.
        environments: external force generators, called at every physics step.
        kernel: ``"numpy"`` (default: the Python physics-step loop below) or
            ``"native"``: the whole control period in one compiled call
            (``_plant.c``: friction with libm's tanh/exp, so equal to the numpy path to
            rounding, not bit for bit); needs at most one environment, one that
            offers ``native_spec()`` (:class:`~teleop.common.stations.arm.ForceAtTcp`).

    Raises:
        ConfigError: period not a whole multiple of the timestep, bad delay, bad friction
            size, an unknown ``kernel`` or one the environments or the build cannot serve
            (key ``"kernel"``).
    """

    def __init__(
        self,
        model: mujoco.MjModel | str,
        control_dt: float,
        *,
        friction: StribeckFriction | None = None,
        delay_steps: int = 0,
        environments: Sequence[Environment] = (),
        kernel: str = "numpy",
    ) -> None:
        self.model = mujoco.MjModel.from_xml_string(model) if isinstance(model, str) else model
        self.data = mujoco.MjData(self.model)
        ts = float(self.model.opt.timestep)
        ratio = control_dt / ts
        if not (np.isfinite(control_dt) and control_dt > 0) or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ConfigError(
                "control_dt",
                f"control period {control_dt} s is not a whole multiple of the physics step {ts} s",
            )
        self.control_dt = float(control_dt)
        self.substeps = round(ratio)
        self.nv = int(self.model.nv)
        if friction is not None and friction.n != self.nv:
            raise ConfigError("plant.friction", f"has {friction.n} joints, model has nv={self.nv}")
        self.friction = friction
        if not isinstance(delay_steps, int) or delay_steps < 0:
            raise ConfigError("plant.delay_steps", f"must be an integer >= 0, got {delay_steps!r}")
        self.delay_steps = delay_steps
        self._fifo: deque[np.ndarray] = deque()
        self.environments = list(environments)
        self._qfrc = np.zeros(self.nv)  # the generalised force of a physics step (scratch)
        self.applied_torque = np.zeros(self.nv)  #: actuator torque of the last tick [N m]
        #: the friction torque tau_f(q') of the last tick's first physics step, i.e. at
        #: the tick's start state (None before a step, or without friction) [N m]
        self.friction_torque_start: np.ndarray | None = None
        self.joint_names = tuple(self.model.joint(i).name for i in range(self.model.njnt))
        if kernel not in KERNELS:
            raise ConfigError("kernel", f"must be one of {', '.join(map(repr, KERNELS))}, got {kernel!r}")
        self.kernel = kernel
        #: kernel "native": the force site's (x, v) computed at the end of the last period
        self.fresh_site_state: tuple[np.ndarray, np.ndarray] | None = None
        self._native: _NativePeriod | None = _NativePeriod(self) if kernel == "native" else None
        self._wnum = self.data.warning.number  # a live (strided) view of the warning counters
        # live views of the state, for _check (the data's buffers live as long as it does)
        self._qpos_live, self._qvel_live = self.data.qpos, self.data.qvel
        self._warn0_bytes = b""
        self._warn0 = self._warning_counts()
        self._t_start = 0.0

    # ------------------------------------------------------------- accessors
    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        """Joint positions, shape (nq,) [rad] (a copy: the 'encoder reading')."""
        return self.data.qpos.copy()

    @property
    def v(self) -> np.ndarray:
        """Joint velocities, shape (nv,) [rad/s] (a copy)."""
        return self.data.qvel.copy()

    def site_id(self, name: str) -> int:
        """Index of a site by name (ConfigError listing the sites if unknown)."""
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            names = [self.model.site(i).name for i in range(self.model.nsite)]
            raise ConfigError("site", f"unknown site {name!r}; sites: {names}")
        return sid

    def site_position(self, name: str) -> np.ndarray:
        """World position of a site, shape (3,) [m]."""
        return self.data.site_xpos[self.site_id(name)].copy()

    def site_rotation(self, name: str) -> np.ndarray:
        """World rotation of a site, shape (3, 3)."""
        return self.data.site_xmat[self.site_id(name)].reshape(3, 3).copy()

    def site_velocity(self, name: str) -> np.ndarray:
        """World linear velocity of a site, shape (3,) [m/s]."""
        v6 = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.site_id(name), v6, 0)
        return v6[3:].copy()

    # ------------------------------------------------------------- stepping
    def reset(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Set the state (time 0), clear the delay line and forward the kinematics."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0 if v is None else v
        self._fifo.clear()
        self.fresh_site_state = None
        mujoco.mj_forward(self.model, self.data)
        self._warn0 = self._warning_counts()

    def prime_delay(self, tau: np.ndarray) -> None:
        """Fill the delay line with ``tau`` (the command held before t_0)."""
        self._fifo.clear()
        for _ in range(self.delay_steps):
            self._fifo.append(np.array(tau, dtype=float))

    def step(self, tau: np.ndarray) -> None:
        """Advance one control period with the commanded joint torque ``tau`` (shape (nv,)).

        Raises:
            PlantError: a MuJoCo warning fired or the state became non-finite.
        """
        tau = np.asarray(tau, dtype=float).reshape(self.nv)
        # a finite sum implies finite entries; the entry-wise test only otherwise
        if not (math.isfinite(_add_reduce(tau)) or np.all(np.isfinite(tau))):
            raise PlantError(f"non-finite torque command {tau}", self.time)
        if self.delay_steps:
            if not self._fifo:
                self.prime_delay(tau)
            self._fifo.append(tau.copy())
            tau = self._fifo.popleft()
        self.applied_torque = tau
        d = self.data
        self._t_start = d.time
        if self._native is not None:
            self._native.step(tau)
            self._check()
            return
        m = self.model
        friction = self.friction
        envs = self.environments
        qfrc = self._qfrc
        applied = d.qfrc_applied
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        for i in range(self.substeps):
            # mj_step1 computes the position/velocity stages, so friction and the
            # environments see the current state; mj_step2 then integrates.
            step1(m, d)
            if friction is not None:
                tf = friction.torque(d.qvel)
                if i == 0:
                    self.friction_torque_start = tf
                np.subtract(tau, tf, out=qfrc)  # = tau.copy(); qfrc -= tau_f
            else:
                qfrc[:] = tau
            for env in envs:
                env.apply(self, qfrc)
            applied[:] = qfrc
            step2(m, d)
        self._check()

    def _warning_counts(self) -> np.ndarray:
        """MuJoCo's warning counters, in ``mjtWarning`` order (a copy)."""
        counts = self._wnum.copy()
        self._warn0_bytes = counts.tobytes()
        return counts

    def _check(self) -> None:
        counts = self._wnum  # a live view of the data's counters
        # unchanged bytes: no counter rose (the common case, without two numpy calls)
        if counts.tobytes() != self._warn0_bytes and (counts > self._warn0).any():
            counts = self._warning_counts()
            fired = [n for i, n in _WARNINGS if counts[i] > self._warn0[i]]
            self._warn0 = counts
            # MuJoCo resets the data on a bad qacc: report the time the tick started
            raise PlantError("MuJoCo warning(s) " + ", ".join(fired), float(self._t_start), fired)
        qpos, qvel = self._qpos_live, self._qvel_live
        if not (math.isfinite(_add_reduce(qpos) + _add_reduce(qvel))
                or (np.isfinite(qpos).all() and np.isfinite(qvel).all())):
            raise PlantError("non-finite state", self.time)

    def __repr__(self) -> str:
        return (
            f"MujocoPlant(kernel={self.kernel!r}, nv={self.nv}, timestep={self.model.opt.timestep}, substeps={self.substeps}, "
            f"delay_steps={self.delay_steps}, friction={self.friction!r}, environments={self.environments!r})"
        )


class _NativePeriod:
    """The arguments of ``_plant.step`` for one plant, packed once (``kernel="native"``)."""

    def __init__(self, plant: MujocoPlant) -> None:
        try:
            from teleop.common.sim.plants import _plant
        except ImportError as exc:
            raise ConfigError("kernel", "'native' needs the compiled plant period teleop.common.sim.plants._plant, "
                                        f"which is not built (a C compiler at install time): {exc}") from None
        envs = plant.environments
        specs = [getattr(e, "native_spec", None) for e in envs]
        if len(envs) > 1 or any(s is None for s in specs):
            raise ConfigError("kernel", f"'native' serves at most one environment offering native_spec() "
                                        f"(a force law at one site), got {envs!r}")
        self._step = _plant.step
        self.plant = plant
        self.env = envs[0] if envs else None
        m, d = plant.model, plant.data
        lib = ctypes.CDLL(_libmujoco())
        fns = tuple(ctypes.cast(getattr(lib, n), ctypes.c_void_p).value for n in
                    ("mj_step1", "mj_step2", "mj_objectVelocity", "mj_applyFT", "mj_kinematics", "mj_comPos",
                     "mj_comVel"))
        fr = plant.friction
        if fr is None:
            z = np.zeros(plant.nv)
            friction = (0, z, z, z, z, 0.0)
        else:
            friction = (1, np.ascontiguousarray(fr.viscous), np.ascontiguousarray(fr.coulomb),
                        np.ascontiguousarray(fr._drop), np.ascontiguousarray(fr._neg_alpha), float(fr.smoothing))
        self._friction = friction
        # views of the data's own buffers: they stay valid for the data's lifetime
        self._head = (fns, m._address, d._address, plant.nv, plant.substeps)
        self._qvel, self._qfrc, self._xpos = d.qvel, d.qfrc_applied, d.site_xpos
        #: a force law given per period (``period_law(t0, ts, n)``, ForceAtTcp's grip), or None
        self._period_law = None
        if self.env is not None:
            law, origin, sid, body = self.env.native_spec(plant)
            self._site = (law, np.ascontiguousarray(origin, dtype=float), int(mujoco.mjtObj.mjOBJ_SITE), sid, body)
            self._period_law = getattr(self.env, "period_law", None)
        else:
            self._site = (None, np.zeros(3), 0, 0, 0)
        self._ts = float(m.opt.timestep)

    def step(self, tau: np.ndarray) -> None:
        d = self.plant.data
        fns, maddr, daddr, nv, n = self._head
        xpos = self._xpos if self._xpos.size else np.zeros(3)
        t0 = d.time
        site = self._site
        if self._period_law is not None:
            site = (self._period_law(t0, self._ts, n), *site[1:])
        tau_f0, force, site = self._step(fns, maddr, daddr, nv, n, t0, self._ts, np.ascontiguousarray(tau),
                                         self._qvel, self._qfrc, xpos, self._friction, site)
        if self.plant.friction is not None:
            self.plant.friction_torque_start = tau_f0
        if self.env is not None and force is not None:
            self.env.force = force
        #: the site's (x, v) at the period's end, kinematics already forwarded (read once by
        #: ForceAtTcp.state(fresh=True)); None when nothing was computed
        self.plant.fresh_site_state = site


def _libmujoco() -> str:
    """Path of the libmujoco the mujoco package loaded."""
    import glob
    import os

    found = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*"))) or \
        sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco*.dylib")))
    if not found:
        raise ConfigError("kernel", f"'native' found no libmujoco beside {mujoco.__file__}")
    return found[0]
