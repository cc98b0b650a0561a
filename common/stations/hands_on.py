"""The hands-on shared-control station of Sec. 6.3 (Fig. 6.9), simulated (chapter 6).

- :class:`HandsOnArm`: a Franka Panda (example-robot-data) in MuJoCo, position
  controlled: its joint servo (computed torque on its own model, 1 ms physics steps)
  tracks a joint reference obtained, every Ts, by the second-order inverse kinematics
  of Sec. 6.3.1 (pseudo-inverse for the 7th joint, joint-velocity damping in the null
  space) of the Cartesian reference x''_r, x'_r of (6.8), orientation held constant.
  The human pushes on the TCP; the wrist F/T sensor reads that force plus noise (the
  handle is taken as massless).
- :class:`SimulatedHuman`: a force source with a grip impedance K_g, D_g around a
  minimum-jerk intent (6.1) through a goal sequence (with an on-the-fly goal change).
- the networks run at 5 Hz on their own thread
  (:class:`teleop.common.intent.worker.InferenceWorker`), never waited for by the loop.
- :class:`AssistedLoop`: one Ts tick: sensor, admittance (6.7), assistance (6.9)-(6.13),
  inverse kinematics, servo and physics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.intent.assist import Admittance, Assistance, AssistanceState, WorkspaceMap, arbitration
from teleop.common.intent.minjerk import Quintic, min_jerk
from teleop.common.intent.worker import InferenceWorker
from teleop.common.sim.plants.arm import mjcf_from_pinocchio
from teleop.common.sim.plants.mujoco_plant import MujocoPlant
from teleop.common.stations.arm import PANDA_READY, SITE, ForceAtTcp

__all__ = ["HandsOnArm", "SimulatedHuman", "Segment", "AssistedLoop", "LoopLog", "TCP"]

TCP = "panda_hand_tcp"
_SITE = SITE  # the site ForceAtTcp pushes on


class HandsOnArm:
    """The position-controlled panda with a wrist force sensor (Sec. 6.3.1).

    Args:
        period: Ts [s] (4 ms), a whole multiple of ``substep``.
        force_law: ``law(t, x, v) -> F_h`` [N], the human's push on the TCP (world frame).
        force_noise: std of the F/T sensor noise [N].
        kd, kp: the Cartesian gains K_d [1/s] and K_p [1/s^2] of the inverse kinematics.
    """

    def __init__(self, period: float, force_law: Callable[[float, np.ndarray, np.ndarray], np.ndarray], *,
                 substep: float = 0.001, force_noise: float = 0.0, kd: float = 20.0, kp: float = 100.0,
                 servo_kp: float = 2500.0, servo_kd: float = 100.0, null_damping: float = 5.0,
                 q0: tuple[float, ...] = PANDA_READY, seed: int = 0) -> None:
        self.robot = RobotModel.panda()
        self.Ts = float(period)
        xml = mjcf_from_pinocchio(self.robot.pin_model, {_SITE: TCP}, timestep=substep)
        self.hand = ForceAtTcp(force_law, np.zeros(3))
        try:
            self.plant = MujocoPlant(xml, self.Ts, environments=[self.hand])
        except ConfigError as exc:
            raise ConfigError("assist.period", str(exc)) from exc
        self.q_ref = np.array(q0, dtype=float)
        self.v_ref = np.zeros(7)
        self.plant.reset(self.q_ref)
        k = self.robot.compute(self.q_ref, self.v_ref)
        R0, p0 = k.pose(TCP)
        self.R_ref, self.p0 = np.array(R0), np.array(p0)
        self.kd, self.kp, self.skp, self.skd, self.kn = kd, kp, servo_kp, servo_kd, null_damping
        self.force_noise = float(force_noise)
        self.rng = np.random.default_rng(seed)

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position [m] and velocity [m/s] (from the joint encoders)."""
        k = self.robot.compute(self.plant.q, self.plant.v)
        return np.array(k.pose(TCP)[1]), np.array(k.velocity(TCP)[:3])

    def wrist_force(self) -> np.ndarray:
        """The F/T sensor: the human force of the last physics step plus noise [N]."""
        return self.hand.force + self.rng.normal(0.0, self.force_noise, 3) if self.force_noise else self.hand.force.copy()

    def step(self, xdd_r: np.ndarray, xd_r: np.ndarray) -> None:
        """Inverse kinematics of the reference (6.8) at the joint reference, then one Ts of servo + physics."""
        k = self.robot.compute(self.q_ref, self.v_ref)
        R = np.array(k.pose(TCP)[0])
        J = np.array(k.jacobian(TCP))
        tw = np.array(k.velocity(TCP))
        a = np.concatenate([xdd_r + self.kd * (xd_r - tw[:3]), -self.kd * tw[3:] + self.kp * pin.log3(self.R_ref @ R.T)])
        a -= np.array(k.jdot_qdot(TCP))
        Jp = np.linalg.pinv(J, rcond=1e-4)
        qdd = Jp @ a - (np.eye(7) - Jp @ J) @ (self.kn * self.v_ref)
        self.v_ref = self.v_ref + self.Ts * qdd
        self.q_ref = self.q_ref + self.Ts * self.v_ref
        # The robot's joint position servo (computed torque on its own model).
        q, v = self.plant.q, self.plant.v
        km = self.robot.compute(q, v)
        tau = np.asarray(km.M) @ (qdd + self.skp * (self.q_ref - q) + self.skd * (self.v_ref - v)) + np.asarray(km.h)
        self.plant.step(tau)


@dataclass
class Segment:
    """One movement of the intent: towards ``target`` [m]; ``then`` = a second target
    the human switches to at ``switch`` (fraction of the first movement's duration)."""

    target: np.ndarray
    label: int  #: goal class of the target (0 = G0)
    then: np.ndarray | None = None
    then_label: int = 0
    switch: float = 0.5


class SimulatedHuman:
    """F_h = K_g (x_i - x) + D_g (x'_i - x') around a minimum-jerk intent x_i(t) (6.1).

    Each segment starts when the previous intent has ended and ``dwell`` [s] has passed;
    its duration is ``duration(distance)`` [s]. Attributes ``label`` and ``changed_at``
    tell the intended goal class over time (for the plots).
    """

    def __init__(self, segments: list[Segment], start: np.ndarray, stiffness: float, damping: float,
                 duration: Callable[[float], float], dwell: float = 1.0) -> None:
        self.segments, self.K, self.D, self.duration, self.dwell = segments, stiffness, damping, duration, dwell
        self.index = -1
        self._q: Quintic | None = None
        self._t0 = 0.0
        self._end = 0.0
        self._switch: tuple[float, Quintic] | None = None
        self.hold = np.asarray(start, dtype=float).copy()
        self.label = 0
        self.labels: list[tuple[float, int]] = []
        self.done = False

    def update(self, t: float) -> None:
        """Advance the intent plan (call once per control tick)."""
        if self.done:
            return
        if self._switch is not None and t >= self._switch[0]:
            ts, q2 = self._switch
            self._q, self._t0, self._end, self._switch = q2, ts, ts + q2.duration, None
            self.label = self.segments[self.index].then_label
            self.labels.append((ts, self.label))
        if t >= self._end + (self.dwell if self.index >= 0 else 0.0):
            self.index += 1
            if self.index >= len(self.segments):
                self.done = True
                return
            s = self.segments[self.index]
            x0 = self._intent(t)[0]
            T = self.duration(float(np.linalg.norm(s.target - x0)))
            self._q, self._t0, self._end = min_jerk(x0, s.target, T), t, t + T
            self.label = s.label
            self.labels.append((t, s.label))
            if s.then is not None:
                tc = np.array([s.switch * T])
                q2 = min_jerk(self._q.position(tc)[0], s.then,
                              self.duration(float(np.linalg.norm(s.then - self._q.position(tc)[0]))),
                              self._q.velocity(tc)[0], self._q.acceleration(tc)[0])
                self._switch = (t + s.switch * T, q2)

    def _intent(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self._q is None:
            return self.hold, np.zeros(3)
        tt = np.array([t - self._t0])
        return self._q.position(tt)[0], self._q.velocity(tt)[0]

    def force(self, t: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The push on the robot [N] (the force law of :class:`HandsOnArm`)."""
        xi, vi = self._intent(t)
        return self.K * (xi - x) + self.D * (vi - v)


@dataclass
class LoopLog:
    """Per-tick records of an :class:`AssistedLoop` run (lists of arrays)."""

    rows: dict[str, list] = field(default_factory=lambda: {k: [] for k in (
        "t", "x", "xd", "xd_h", "xd_a", "force", "alpha", "vmax", "goal", "p", "x_pred", "label", "power")})

    def append(self, **kw) -> None:
        for k, v in kw.items():
            self.rows[k].append(np.copy(v) if isinstance(v, np.ndarray) else v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.rows.items()}


class AssistedLoop:
    """One Ts tick of Fig. 6.9 on a :class:`HandsOnArm`.

    Args:
        arm, human: the station and its user.
        admittance: (6.7).
        assistance: (6.9)-(6.13), or None for the admittance alone.
        worker: the inference thread (needed with assistance; also run without, for the logs).
        wmap: robot workspace <-> networks' cube.
        rate_ticks: ticks between network samples (Ts = 4 ms, 5 Hz: 50).
        rest_speed [m/s], rest_samples: a rest of that many samples resets the networks'
            state at the next motion (the training trajectories start at rest).
    """

    def __init__(self, arm: HandsOnArm, human: SimulatedHuman, admittance: Admittance,
                 assistance: Assistance | None, worker: InferenceWorker | None, wmap: WorkspaceMap,
                 rate_ticks: int = 50, rest_speed: float = 0.01, rest_samples: int = 3, accel_limit: float = 5.0) -> None:
        self.arm, self.human, self.adm, self.assist, self.worker, self.wmap = arm, human, admittance, assistance, worker, wmap
        self.rate_ticks, self.rest_speed, self.rest_samples, self.accel_limit = rate_ticks, rest_speed, rest_samples, accel_limit
        self.tick = 0
        self._rest = rest_samples  # start at rest: the first motion starts fresh networks
        self._xd_a = np.zeros(3)
        self.log = LoopLog()
        self.segment_starts: list[int] = []

    def step(self) -> AssistanceState:
        arm, k = self.arm, self.tick
        t = k * arm.Ts
        self.human.update(t)
        x, xd = arm.tcp()
        f = arm.wrist_force()
        xdd_h, xd_h = self.adm.step(f)
        if self.worker is not None and k % self.rate_ticks == 0:
            moving = float(np.linalg.norm(xd)) > self.rest_speed
            reset = moving and self._rest >= self.rest_samples
            if reset:
                self.segment_starts.append(k // self.rate_ticks)
            self._rest = 0 if moving else self._rest + 1
            self.worker.submit(k, *self.wmap.to_net(x, xd), reset=reset)
        est = self.worker.poll(k) if self.worker is not None else None
        p = None if est is None else est.probabilities
        x_pred = None if est is None else self.wmap.to_robot(est.predicted_position)
        if self.assist is not None:
            st = self.assist.step(x, xd_h, f, p, x_pred)
        else:
            st = AssistanceState(np.zeros(3), 0.0 if p is None else arbitration(p), 0.0, "off", -1)
        xdd_a = np.clip((st.velocity - self._xd_a) / arm.Ts, -self.accel_limit, self.accel_limit)
        self._xd_a = st.velocity
        arm.step(xdd_h + xdd_a, xd_h + st.velocity)
        # The human's power on the robot over the tick (true force, measured velocity).
        x1, xd1 = arm.tcp()
        power = float(arm.hand.force @ xd1)
        self.log.append(t=t + arm.Ts, x=x1, xd=xd1, xd_h=xd_h, xd_a=st.velocity, force=arm.hand.force.copy(),
                        alpha=st.alpha, vmax=st.vmax, goal=st.goal,
                        p=np.full(self.assist.goals.shape[0] + 1 if self.assist else 4, np.nan) if p is None else p,
                        x_pred=np.full(3, np.nan) if x_pred is None else x_pred, label=self.human.label, power=power)
        self.tick += 1
        return st
