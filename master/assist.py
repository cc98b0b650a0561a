"""Intent-based assistance at a teleoperation master (thesis Sec. 6.3, at the master).

The operator's intent is estimated from the master's motion, seen in the slave workspace
(x_s = k_p x_m, (4.12)) and mapped onto the networks' unit cube; the predictor and the
classifier run at ``network_rate`` (5 Hz) on their own thread
(:class:`teleop.common.intent.worker.InferenceWorker`), never waited for in real time and
used exactly ``latency`` ticks after their sample in lockstep (reproducible). The
assistance velocity x'_a = alpha x'*_max n (6.9)-(6.13) is rendered by the master's local
controller as the force

    F_a = M_m x''_a + D_m x'_a

added to the right-hand side of (4.5): with K_m = 0 the master then moves as
x_m = x_h + x_a, x_h obeying (4.5) under the operator's force, which is (6.8) with the
master impedance as the admittance; so x'_h = x'_m - x'_a is the "admittance velocity"
of (6.10). x'_a follows the assistance's output at most ``accel_limit`` fast and |F_a| is
bounded by ``max_force``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
from teleop.common.errors import ConfigError
from teleop.common.intent.assist import Assistance, AssistanceState, WorkspaceMap, arbitration
from teleop.common.intent.data import DEFAULT_GOALS
from teleop.common.intent.worker import InferenceWorker, ProcessInferenceWorker
from teleop.common.scenario.config import AssistanceConfig, Scenario

__all__ = ["ASSIST_FIELDS", "MasterAssist", "fit_workspace"]

#: the ``/master/assist`` topic (master units); before the first estimate (``estimated``
#: false) the probabilities G0..G3 are zeros and the prediction is the position
ASSIST_FIELDS = {"t": "number", "F_a": "array", "v_a": "array", "alpha": "number", "vmax": "number",
                 "goal": "integer", "mode": "string", "estimated": "boolean", "p": "array", "x_pred": "array"}


def fit_workspace(goals: np.ndarray, net_goals: np.ndarray = np.array(DEFAULT_GOALS)) -> tuple[WorkspaceMap, float]:
    """Scale and offset mapping the networks' cube onto the workspace so that the networks'
    goals land nearest (least squares) on ``goals`` [m]; returns the map and the largest
    misfit [m]."""
    g, G = np.asarray(goals, dtype=float), np.asarray(net_goals, dtype=float)
    dg, dG = g - g.mean(axis=0), G - G.mean(axis=0)
    size = float(np.sum(dg * dG) / np.sum(dG * dG))
    origin = g.mean(axis=0) - size * G.mean(axis=0)
    wmap = WorkspaceMap(origin, size)
    return wmap, float(np.max(np.linalg.norm(np.array([wmap.to_robot(p) for p in G]) - g, axis=1)))


class MasterAssist:
    """The estimator, its thread and the assistance of one master.

    Args:
        cfg: ``[master.assist]``.
        dt: master control period [s]; rate: its rate [Hz].
        kp: position scaling (slave = kp x master).
        Mm, Dm: the master impedance (4.5) rendering the assistance.
        lockstep: estimates exactly ``cfg.latency`` ticks after their sample (else: the newest).
        estimator: ``step(pos, vel)``/``reset()`` in the networks' units, on a thread
            (default: the models of ``cfg.models``, else the shipped ones, on a thread or
            a process as ``cfg.worker`` says).
        base_dir: folder a relative ``models`` is taken from.
    """

    def __init__(self, cfg: AssistanceConfig, *, dt: float, rate: int, kp: float, Mm: float, Dm: float,
                 lockstep: bool, estimator: Any = None, base_dir: str | Path = ".") -> None:
        self.cfg, self.dt, self.kp, self.Mm, self.Dm = cfg, float(dt), float(kp), float(Mm), float(Dm)
        self.wmap, misfit = fit_workspace(np.array(cfg.goals))
        if self.wmap.size <= 0.0 or misfit > cfg.goal_tolerance:
            want = [[round(float(c), 4) for c in self.wmap.to_robot(p)] for p in DEFAULT_GOALS]
            raise ConfigError("master.assist.goals",
                              f"not laid out like the networks' goals G1..G3 (misfit {misfit:.4f} m > goal_tolerance "
                              f"{cfg.goal_tolerance:g} m); nearest such layout: {want}")
        self.rate_ticks = round(rate / cfg.network_rate)
        #: the goals in master coordinates (the assistance works on the master)
        self.goals = np.array(cfg.goals, dtype=float) / self.kp
        self.assistance = Assistance(self.goals, cfg.threshold, cfg.slope)
        if estimator is None:
            from teleop.common.intent.models import make_estimator

            models = None
            if cfg.models:
                models = Path(cfg.models) if Path(cfg.models).is_absolute() else Path(base_dir) / cfg.models
            try:
                estimator = make_estimator(models, cfg.classifier)  # here too: a bad folder fails now
            except ConfigError as exc:
                raise ConfigError("master.assist.models", str(exc)) from exc
            if cfg.worker == "process":
                estimator = None
                factory = functools.partial(make_estimator, models, cfg.classifier)
        if estimator is None:
            self.worker: Any = ProcessInferenceWorker(factory, lockstep=lockstep, latency=cfg.latency)
        else:
            self.worker = InferenceWorker(estimator, lockstep=lockstep, latency=cfg.latency)
        self.v_a = np.zeros(3)
        self.F_a = np.zeros(3)
        self._rest = 3  # start at rest: the first motion starts fresh networks
        self.state = AssistanceState(np.zeros(3), 0.0, 0.0, "off", -1)
        self.p: np.ndarray | None = None
        self.x_pred: np.ndarray | None = None

    @classmethod
    def from_scenario(cls, sc: Scenario, estimator: Any = None) -> MasterAssist:
        imp = sc.impedance
        return cls(sc.master.assist, dt=sc.master.period_ns * 1e-9, rate=sc.master.rate, kp=imp.kp, Mm=imp.Mm,
                   Dm=imp.Dm, lockstep=sc.scenario.clock == "lockstep", estimator=estimator, base_dir=sc.base_dir)

    def __repr__(self) -> str:
        return (f"MasterAssist(goals={self.goals.round(4).tolist()} m at the master, cube origin "
                f"{self.wmap.origin.round(4).tolist()} size {self.wmap.size:.4f} m (slave), {self.cfg.classifier} "
                f"at {self.cfg.network_rate:g} Hz, latency {self.cfg.latency})")

    def force(self, k: int, x: np.ndarray, v: np.ndarray, F_h: np.ndarray) -> np.ndarray:
        """F_a [N] for master tick ``k`` from its position x, velocity v and the operator's
        measured force F_h (master units)."""
        x, v = np.asarray(x, dtype=float), np.asarray(v, dtype=float)
        if k % self.rate_ticks == 0:  # a 5 Hz sample, in the slave workspace then the networks' cube
            moving = float(np.linalg.norm(self.kp * v)) > self.cfg.rest_speed
            reset = moving and self._rest >= 3  # a motion from rest starts fresh networks (as in training)
            self._rest = 0 if moving else self._rest + 1
            self.worker.submit(k, *self.wmap.to_net(self.kp * x, self.kp * v), reset=reset)
        est = self.worker.poll(k)
        if est is not None:
            self.p = np.asarray(est.probabilities, dtype=float)
            self.x_pred = self.wmap.to_robot(est.predicted_position) / self.kp
        xd_h = v - self.v_a  # the part of the motion the operator's force makes (6.8)
        if self.cfg.enabled:
            st = self.assistance.step(x, xd_h, F_h, self.p, self.x_pred)
        else:
            st = AssistanceState(np.zeros(3), 0.0 if self.p is None else arbitration(self.p), 0.0, "off", -1)
        self.state = st
        lim = self.cfg.accel_limit
        a = np.clip((st.velocity - self.v_a) / self.dt, -lim, lim)
        self.v_a = self.v_a + self.dt * a
        F = self.Mm * a + self.Dm * self.v_a
        n = float(np.linalg.norm(F))
        self.F_a = F if n <= self.cfg.max_force else F * (self.cfg.max_force / n)
        return self.F_a.copy()

    def record(self, t: float, x: np.ndarray) -> dict[str, Any]:
        st = self.state
        return {"t": t, "F_a": self.F_a.tolist(), "v_a": self.v_a.tolist(), "alpha": float(st.alpha),
                "vmax": float(st.vmax), "goal": int(st.goal), "mode": st.mode, "estimated": self.p is not None,
                "p": [0.0] * (len(self.goals) + 1) if self.p is None else self.p.tolist(),
                "x_pred": [float(c) for c in x] if self.x_pred is None else self.x_pred.tolist()}

    def close(self) -> None:
        self.worker.close()
