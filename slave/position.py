"""Slave station ``position``: a position-controlled 7-DoF arm with virtual fixtures (Ch. 2).

The plant is the Franka Panda (example-robot-data) in MuJoCo behind a tight joint
position loop, as the thesis assumes of a position-controlled robot ("a tight
position control loop has been already designed"): at every physics step the drive
applies the computed torque ``tau = M(q) (q̈_r + K_p (q_r − q) + K_d (q̇_r − q̇)) + h(q, q̇)``
(MuJoCo's own M and bias: the drive knows its robot), so that to the controller the
arm *is* a chain of double integrators whose states are the reference joint position
and velocity. Each control tick the station integrates the acceleration reference
q̈ of the two-stage controller exactly over the period (constant q̈):

    q_r' = q_r + q̇_r dt + ½ q̈ dt²,   q̇_r' = q̇_r + q̈ dt,

and the loop tracks the quadratic q_r(t) within the period.

Controller: :class:`~teleop.common.control.fixtures.TwoStageController` with the
scenario's ``[[slave.fixtures]]``; its Q, K_P, K_D come from ``[impedance]`` Ms, Ds, Ks
by (2.14). The desired slave position is the mapped delayed master position,
``p_0 + BubbleMapping(x_m^d)`` (scaling k_p = ``impedance.kp``, optional bubble).
The channel carries x_s = p − p_0 (TCP, world axes) and, as F_e, the fixtures'
feedback F_v,m (2.16)/(2.18): the force the slave exerts on the fixtures, which the
master renders as −k_f F_e^d.

Options (``[slave.options]``, all optional): ``q0`` (7) [rad], ``frame`` (task frame,
default ``panda_hand_tcp``), ``joint_gains`` [K_p [1/s²], K_d [1/s]] of the drive loop
(default [1e4, 200]), ``posture_damping`` [1/s], ``posture_weight``, ``solver``,
``soft_feedback`` (``"full"`` | ``"hard_term"``, the first term of (2.17) as in Fig. 2.6),
``bubble`` (radius per axis [m], default none), ``bubble_rate`` [1/s], ``camera``
and ``object`` tables (:mod:`teleop.common.vision`).

Logged: ``/slave/state`` (contact: a hard fixture is active), ``/position`` (joints,
reference, TCP, Euler angles, QP status), one ``/fixture/<name>`` per fixture
(active, violation in its unit, value, force), ``/loop/position`` in real time.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from teleop.channel.schemes.base import SlaveReference, SlaveView
from teleop.common.scenario.config import Scenario
from teleop.common.control.fixtures import (
    CoordinationGains,
    FixtureContext,
    StageResult,
    TickState,
    TwoStageController,
    build_fixtures,
)
from teleop.common.control.fixtures.orientation import euler_xyz
from teleop.common.control.mapping import BubbleMapping
from teleop.common.errors import ConfigError, ModelError
from teleop.common.control.hqp import available_solvers
from teleop.common.control.robot_model import RobotModel
from teleop.common.stations.base import SlaveStation
from teleop.common.validate import number

__all__ = ["FIXTURE_FIELDS", "JointPositionLoop", "POSITION_FIELDS", "PositionOptions", "PositionSlave",
           "euler_xyz"]

TCP = "panda_hand_tcp"
SITE = "ee"
#: a pose of the Franka Panda with the TCP at (0.307, 0, 0.487) m pointing down
READY: tuple[float, ...] = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)

POSITION_FIELDS: dict[str, str] = {
    "t": "number",          # tick time [s] (state after the tick)
    "q": "array",           # measured joint positions (7,) [rad]
    "q_ref": "array",       # reference joint positions (7,) [rad]
    "qd_ref": "array",      # reference joint velocities (7,) [rad/s]
    "qdd": "array",         # joint acceleration reference of the tick (7,) [rad/s^2]
    "x": "array",           # measured TCP position, world (3,) [m]
    "x_des": "array",       # desired TCP position (mapped master), world (3,) [m]
    "euler": "array",       # measured TCP XYZ Euler angles (3,) [rad]
    "tracking": "number",   # max |q - q_ref| of the drive loop [rad]
    "status": "string",     # controller status (ok | degraded:... | infeasible)
    "levels": "string",     # QP level statuses joined by ','
}
FIXTURE_FIELDS: dict[str, str] = {
    "t": "number",
    "hard": "boolean",      # hard (stage 1) or soft (stage 2)
    "unit": "string",       # unit of violation: m | rad | px
    "active": "boolean",    # hard: a row binds; soft: a row is violated
    "violation": "number",  # geometric violation of the measured state (>= 0) [its unit]
    "value": "array",       # the fixture's quantity (coordinate, angles, features)
    "F": "array",           # its feedback contribution (3,) [N]
}
TIMING_FIELDS: dict[str, str] = {"t": "number", "control": "number", "qp": "number", "plant": "number"}


@dataclass(frozen=True)
class PositionOptions:
    """``[slave.options]`` of the ``position`` slave (module docstring)."""

    q0: tuple[float, ...] = READY
    frame: str = TCP
    joint_gains: tuple[float, float] = (1e4, 200.0)
    posture_damping: float = 10.0
    posture_weight: float = 1e-3
    solver: str = "piqp"
    soft_feedback: str = "full"
    bubble: tuple[float, ...] = (float("inf"),) * 3
    bubble_rate: float = 2.0
    camera: Mapping[str, Any] | None = None
    object: Mapping[str, Any] | None = None

    @classmethod
    def from_table(cls, table: Mapping[str, Any], key: str) -> PositionOptions:
        known = {f.name for f in fields(cls)}
        for name in table:
            if name not in known:
                raise ConfigError(f"{key}.{name}", f"unknown option of a position slave; known: {', '.join(sorted(known))}")
        kw: dict[str, Any] = {}
        if "q0" in table:
            v = table["q0"]
            if not isinstance(v, (list, tuple)) or len(v) != 7:
                raise ConfigError(f"{key}.q0", f"needs 7 joint positions, got {v!r}")
            kw["q0"] = tuple(number(x, f"{key}.q0[{i}]") for i, x in enumerate(v))
        if "frame" in table:
            if not isinstance(table["frame"], str):
                raise ConfigError(f"{key}.frame", "must be a frame name")
            kw["frame"] = table["frame"]
        if "joint_gains" in table:
            v = table["joint_gains"]
            if not isinstance(v, (list, tuple)) or len(v) != 2:
                raise ConfigError(f"{key}.joint_gains", f"must be [K_p, K_d], got {v!r}")
            kw["joint_gains"] = (number(v[0], f"{key}.joint_gains[0]", lo=0.0, lo_open=True),
                                 number(v[1], f"{key}.joint_gains[1]", lo=0.0, lo_open=True))
        for name in ("posture_damping", "posture_weight", "bubble_rate"):
            if name in table:
                kw[name] = number(table[name], f"{key}.{name}", lo=0.0)
        if "soft_feedback" in table:
            if table["soft_feedback"] not in ("full", "hard_term"):
                raise ConfigError(f"{key}.soft_feedback", f"must be 'full' or 'hard_term', got {table['soft_feedback']!r}")
            kw["soft_feedback"] = table["soft_feedback"]
        if "solver" in table:
            if table["solver"] not in available_solvers():
                raise ConfigError(f"{key}.solver", f"unknown QP solver {table['solver']!r}; "
                                                   f"available: {', '.join(available_solvers())}")
            kw["solver"] = table["solver"]
        if "bubble" in table:
            v = table["bubble"]
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise ConfigError(f"{key}.bubble", f"needs 3 radii [m], got {v!r}")
            kw["bubble"] = tuple(number(x, f"{key}.bubble[{i}]", lo=0.0, lo_open=True, allow_inf=True)
                                 for i, x in enumerate(v))
        for name in ("camera", "object"):
            if name in table:
                if not isinstance(table[name], Mapping):
                    raise ConfigError(f"{key}.{name}", "must be a table")
                kw[name] = dict(table[name])
        return cls(**kw)


class JointPositionLoop:
    """The drive's tight joint position loop, applied at every physics step.

    A :class:`~teleop.common.sim.plants.mujoco_plant.Environment` of the plant: after
    ``mj_step1`` it adds ``M(q) (q̈_r + K_p e + K_d ė) + h(q, q̇)`` to the generalised
    force, with the reference the quadratic ``q_r(t)`` of the current period.
    """

    def __init__(self, kp: float, kd: float, nv: int) -> None:
        import mujoco

        self._mulM = mujoco.mj_mulM
        self.kp, self.kd = float(kp), float(kd)
        self.q0 = np.zeros(nv)
        self.v0 = np.zeros(nv)
        self.a = np.zeros(nv)
        self.t0 = 0.0
        self._acc = np.zeros(nv)
        self._tau = np.zeros(nv)

    def __repr__(self) -> str:
        return f"JointPositionLoop(K_p={self.kp:g}, K_d={self.kd:g}, computed torque)"

    def set(self, t0: float, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Reference of the period starting at ``t0``: q_r(t0) = q, q̇_r(t0) = v, q̈_r = a."""
        self.t0, self.q0, self.v0, self.a = float(t0), q.copy(), v.copy(), a.copy()

    def apply(self, plant: Any, qfrc: np.ndarray) -> None:
        m, d = plant.model, plant.data
        s = float(d.time) - self.t0
        qr = self.q0 + self.v0 * s + 0.5 * self.a * s * s
        vr = self.v0 + self.a * s
        acc = self.a + self.kp * (qr - d.qpos) + self.kd * (vr - d.qvel)
        self._mulM(m, d, self._tau, acc)
        qfrc += self._tau + d.qfrc_bias


class PositionSlave(SlaveStation):
    """The position-controlled panda with the two-stage controller and its fixtures.

    Raises:
        ConfigError: naming the key (``scenario.dof``, ``slave.options.<key>``,
            ``slave.fixtures[i].<key>``, ``slave.substep``).
    """

    def __init__(self, scenario: Scenario) -> None:
        if scenario.scenario.dof != 3:
            raise ConfigError("scenario.dof", f"the position slave teleoperates a 3-D position: needs dof = 3, "
                                              f"got {scenario.scenario.dof}")
        st = scenario.slave
        cam_table = st.options.get("camera")
        from teleop.common.stations.arm_view import prepare_offscreen_gl

        # before MuJoCo is first imported: EGL on a headless machine for the render mode
        prepare_offscreen_gl(isinstance(cam_table, Mapping) and cam_table.get("mode") == "render")
        import mujoco

        from teleop.common.sim.plants.arm import mjcf_from_pinocchio
        from teleop.common.sim.plants.mujoco_plant import MujocoPlant

        self.dof = 3
        self.dt = dt = st.period_ns * 1e-9
        opts = PositionOptions.from_table(st.options, "slave.options")
        self.options = opts
        imp = scenario.impedance
        frames = {opts.frame}
        for f in st.fixtures:
            if isinstance(f, Mapping) and isinstance(f.get("frame"), str):
                frames.add(f["frame"])
        if opts.camera is not None and isinstance(opts.camera.get("frame"), str):
            frames.add(opts.camera["frame"])
        try:
            self.robot = RobotModel.panda(extra_frames=sorted(frames - {TCP}))
        except ModelError as exc:  # an unknown frame of a fixture or the camera
            raise ConfigError("slave.fixtures", str(exc)) from exc
        r = self.robot
        q0 = np.array(opts.q0, dtype=float)
        if np.any(q0 < r.lower) or np.any(q0 > r.upper):
            raise ConfigError("slave.options.q0", f"outside the joint range [{r.lower}, {r.upper}]")
        kin0 = r.compute(q0, np.zeros(7))
        R0, p0 = kin0.pose(opts.frame)
        self.p0, self.R0 = np.array(p0), np.array(R0)
        self.camera = None
        if opts.camera is not None:
            from teleop.common.vision.camera import EyeInHandCamera

            self.camera = EyeInHandCamera.from_tables(opts.camera, opts.object, "slave.options", dt,
                                                      scenario.scenario.seed)
            if self.camera.mode == "render":
                from teleop.common.sim.camera_render import CameraRenderer

                self.camera.renderer_factory = CameraRenderer
        ctx = FixtureContext(opts.frame, r.lower, r.upper, kin0, self.camera)
        fixtures = build_fixtures(st.fixtures, "slave.fixtures", ctx)
        gains = CoordinationGains.from_impedance(imp.Ms, imp.Ds, imp.Ks)
        self.controller = TwoStageController(fixtures, gains, opts.frame, posture_damping=opts.posture_damping,
                                             posture_weight=opts.posture_weight, solver=opts.solver,
                                             soft_feedback=opts.soft_feedback)
        self.mapping = BubbleMapping(imp.kp, np.array(opts.bubble), opts.bubble_rate)
        # plant: the true robot (the same panda) behind the drive's position loop
        xml = mjcf_from_pinocchio(r.pin_model, {SITE: TCP}, timestep=st.substep)
        self.loop = JointPositionLoop(*opts.joint_gains, 7)
        try:
            self.plant = MujocoPlant(mujoco.MjModel.from_xml_string(xml), dt, environments=[self.loop])
        except ConfigError as exc:
            raise ConfigError("slave.substep", str(exc)) from exc
        self.plant.reset(q0)
        self.q_ref, self.qd_ref = q0.copy(), np.zeros(7)
        self.t = 0.0
        self.F = np.zeros(3)
        self.x_des = self.p0.copy()
        self.last: StageResult | None = None
        self.extra_topics: dict[str, Mapping[str, str]] = {"/position": POSITION_FIELDS,
                                                           "/loop/position": TIMING_FIELDS}
        for f in fixtures:
            self.extra_topics[f"/fixture/{f.name}"] = FIXTURE_FIELDS
        self._records: list[tuple[str, Mapping[str, Any]]] = []
        self._measure(0.0, np.zeros(7))

    def __repr__(self) -> str:
        return (f"PositionSlave(panda, {self.controller!r}, {self.mapping!r}, {self.loop!r}, "
                f"fixtures={[repr(f) for f in self.controller.fixtures]}, camera={self.camera!r})")

    # ------------------------------------------------------------------ state
    def tcp(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured TCP position, velocity (world) and rotation."""
        kin = self.robot.compute(self.plant.q, self.plant.v)
        R, p = kin.pose(self.options.frame)
        return np.array(p), np.array(kin.velocity(self.options.frame)[:3]), np.array(R)

    def view(self) -> SlaveView:
        p, v, _ = self._meas
        return SlaveView(p - self.p0, v.copy(), self.F.copy())

    def _tick_state(self, t: float, q: np.ndarray, v: np.ndarray, sensor: bool = True) -> TickState:
        """The fixtures' view of a state; ``sensor``: the camera measures (noise, rendering),
        else the true projection (judging violations)."""
        kin = self.robot.compute(q, v)
        s = TickState(kin, self.dt, t)
        if self.camera is not None:
            s.features, s.depths = self.camera.measure(t, kin) if sensor else self.camera.project(kin)
        return s

    def step(self, t: float, dt: float, ref: SlaveReference, extra_damping: float) -> None:
        c0 = time.perf_counter()
        x_d, v_d = self.mapping(np.asarray(ref.x_md, dtype=float), np.asarray(ref.v_md, dtype=float), dt)
        self.x_des = self.p0 + x_d
        s = self._tick_state(t, self.q_ref, self.qd_ref)
        res = self.controller.step(s, self.x_des, v_d, extra_damping)
        self.last = res
        a = res.qdd
        c1 = time.perf_counter()
        self.loop.set(self.plant.time, self.q_ref, self.qd_ref, a)
        self.plant.step(np.zeros(7))
        c2 = time.perf_counter()
        self.q_ref = self.q_ref + self.qd_ref * dt + 0.5 * a * dt * dt
        self.qd_ref = self.qd_ref + a * dt
        self.t = t + dt
        self.F = res.force.copy()
        self._measure(self.t, a)
        self._timing = {"t": t, "control": c1 - c0, "qp": res.solve_s, "plant": c2 - c1}

    def _measure(self, t: float, a: np.ndarray) -> None:
        """The measured state's records (violations are judged on the real arm)."""
        q, v = self.plant.q, self.plant.v
        s = self._tick_state(t, q, v, sensor=False)
        R, p = s.kin.pose(self.options.frame)
        self._meas = (np.array(p), np.array(s.kin.velocity(self.options.frame)[:3]), np.array(R))
        res = self.last
        recs: list[tuple[str, Mapping[str, Any]]] = [("/position", {
            "t": t, "q": q, "q_ref": self.q_ref.copy(), "qd_ref": self.qd_ref.copy(), "qdd": np.array(a),
            "x": self._meas[0], "x_des": self.x_des.copy(), "euler": euler_xyz(self._meas[2]),
            "tracking": float(np.abs(q - self.q_ref).max()),
            "status": "init" if res is None else res.status,
            "levels": "" if res is None else ",".join(res.levels)})]
        contact = False
        for f in self.controller.fixtures:
            viol, value = f.measure(s)
            out = None if res is None else res.fixtures[f.name]
            active = bool(out is not None and out.active)
            contact |= active and f.hard
            recs.append((f"/fixture/{f.name}", {"t": t, "hard": f.hard, "unit": f.unit, "active": active, "violation": float(viol),
                                                 "value": np.asarray(value, dtype=float),
                                                 "F": np.zeros(3) if out is None else out.force}))
        self._contact = contact
        self._records = recs

    def record(self) -> dict[str, Any]:
        return {"t": self.t, "x_s": (self._meas[0] - self.p0).tolist(), "v_s": self._meas[1].tolist(),
                "F_e": self.F.tolist(), "x_ref": (self.x_des - self.p0).tolist(), "contact": self._contact}

    def extra_records(self) -> list[tuple[str, Mapping[str, Any]]]:
        recs = list(self._records)
        if hasattr(self, "_timing"):
            recs.append(("/loop/position", self._timing))
        return recs

    def close(self) -> None:
        """Closes the camera's renderer, if any."""
        if self.camera is not None:
            self.camera.close()
