"""Shared control of Sec. 6.3: admittance (6.7) and the assistance (6.9)-(6.13).

The robot is position controlled with shared control at velocity level: the reference
velocity is x'_r = x'_h + x'_a (6.8), x'_h from the admittance of the measured human
force and x'_a = alpha x'*_max n (6.9) from the intention estimate. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ["Admittance", "Assistance", "WorkspaceMap", "arbitration", "smoothed_max"]


class Admittance:
    """M x''_h + D x'_h = F_h (6.7), integrated at Ts (semi-implicit Euler); M, D scalar x I_3."""

    def __init__(self, mass: float, damping: float, period: float) -> None:
        if mass <= 0:
            raise ConfigError("assist.mass", f"must be > 0 [kg], got {mass}")
        if damping <= 0:
            raise ConfigError("assist.damping", f"must be > 0 [N s/m], got {damping}")
        if period <= 0:
            raise ConfigError("assist.period", f"must be > 0 [s], got {period}")
        self.M, self.D, self.Ts = float(mass), float(damping), float(period)
        self.velocity = np.zeros(3)
        self.acceleration = np.zeros(3)

    def reset(self) -> None:
        self.velocity[:] = 0.0
        self.acceleration[:] = 0.0

    def step(self, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One period with the measured human force F_h [N]; returns (x''_h, x'_h)."""
        self.acceleration = (np.asarray(force, dtype=float) - self.D * self.velocity) / self.M
        self.velocity = self.velocity + self.Ts * self.acceleration
        return self.acceleration.copy(), self.velocity.copy()


def arbitration(p: np.ndarray) -> float:
    """alpha = 1 - H / H_max = 1 + sum p log p / log N_g (6.13), in [0, 1]."""
    p = np.clip(np.asarray(p, dtype=float), 0.0, 1.0)
    p = p / p.sum()
    nz = p[p > 0]
    return float(np.clip(1.0 + np.sum(nz * np.log(nz)) / math.log(p.size), 0.0, 1.0))


def smoothed_max(vmax: float, distance: float, slope: float) -> float:
    """x'*_max = 2 x'_max / (1 + exp(-2 k d / x'_max)) - x'_max (6.11): 0 at the goal, slope k."""
    if vmax <= 0.0:
        return 0.0
    z = 2.0 * slope * distance / vmax
    return float(vmax * math.tanh(z / 2.0))  # the same logistic, written without overflow


@dataclass
class AssistanceState:
    """What the assistance did at one step (for logs and plots)."""

    velocity: np.ndarray  #: x'_a [m/s]
    alpha: float
    vmax: float  #: x'_max,k
    mode: str  #: "goal" (6.10) or "prediction" (6.12) or "off"
    goal: int  #: the estimated goal class (0 = G0 / prediction)


class Assistance:
    """The assistance velocity (6.9) with (6.10)-(6.12) and the arbitration (6.13).

    Args:
        goals: predefined goal positions G1..Gn, shape (n, 3) [m].
        threshold: least probability of the most probable predefined goal for (6.10).
        slope: k of (6.11) [1/s].
    """

    def __init__(self, goals: np.ndarray, threshold: float = 0.6, slope: float = 3.0) -> None:
        goals = np.asarray(goals, dtype=float)
        if goals.ndim != 2 or goals.shape[1] != 3:
            raise ConfigError("assist.goals", "need an (n, 3) array of goal positions")
        if not 0.0 < threshold <= 1.0:
            raise ConfigError("assist.threshold", f"must be in (0, 1], got {threshold}")
        if slope <= 0:
            raise ConfigError("assist.slope", f"must be > 0 [1/s], got {slope}")
        self.goals, self.threshold, self.slope = goals, float(threshold), float(slope)
        self.reset()

    def reset(self) -> None:
        self.vmax = 0.0
        self._goal = -1

    def step(self, x: np.ndarray, xd_h: np.ndarray, force: np.ndarray, p: np.ndarray | None,
             x_pred: np.ndarray | None) -> AssistanceState:
        """x'_a for the current position x, admittance velocity x'_h, measured force F_h,
        goal probabilities p (G0..Gn) and predicted position x_{k+1}; ``p=None``: off."""
        if p is None:
            return AssistanceState(np.zeros(3), 0.0, 0.0, "off", -1)
        p = np.asarray(p, dtype=float)
        best = int(np.argmax(p))
        goal = best if best > 0 and p[best] >= self.threshold else 0
        if goal != self._goal:  # x'_max is reset when the estimated goal changes
            self.vmax, self._goal = 0.0, goal
        target = self.goals[goal - 1] if goal > 0 else (x if x_pred is None else np.asarray(x_pred, dtype=float))
        d = target - x
        dist = float(np.linalg.norm(d))
        if dist < 1e-9:
            return AssistanceState(np.zeros(3), arbitration(p), self.vmax, "goal" if goal else "prediction", goal)
        n = d / dist
        along = float(xd_h @ n)
        fn = float(np.asarray(force) @ n)
        pushing = fn >= 0.0 if goal > 0 else fn > 0.0  # (6.10) vs (6.12)
        self.vmax = max(self.vmax, along) if pushing else max(0.0, along)
        alpha = arbitration(p)
        vstar = smoothed_max(self.vmax, dist, self.slope) if goal > 0 else self.vmax
        return AssistanceState(alpha * vstar * n, alpha, self.vmax, "goal" if goal else "prediction", goal)


@dataclass(frozen=True)
class WorkspaceMap:
    """Robot workspace cube <-> the networks' unit cube: p_net = (p - origin) / size."""

    origin: np.ndarray
    size: float

    def to_net(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.asarray(p) - self.origin) / self.size, np.asarray(v) / self.size

    def to_robot(self, p_net: np.ndarray) -> np.ndarray:
        return self.origin + self.size * np.asarray(p_net)
