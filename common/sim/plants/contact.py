"""Compliant environment contact of thesis (3.81).

A flat wall ``nᵀ (p - p_0) <= 0`` (n points *into* the wall) pushes on a robot point
with penetration δ = nᵀ (p - p_0) > 0:

    |F| = K_e δ              if δ̇ <= 0   (leaving or at rest)
    |F| = K_e δ + D_e δ δ̇    if δ̇ > 0    (penetrating)

directed along -n, so the damping is proportional to penetration and vanishes at
first contact (no impulsive force) and on release (no sticking). (3.81) writes the
same with F_e = -K_e δ - D_e δ δ̇ as a signed normal force.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from teleop.common.errors import ConfigError

__all__ = ["SiteForce", "Wall"]


class Wall:
    """Spring-damper wall of (3.81) acting on one site of the plant.

    Args:
        site: name of the robot site that touches the wall.
        point: a point p_0 of the wall surface, shape (3,) [m].
        normal: direction into the wall, shape (3,).
        stiffness: K_e [N/m] (Sec. 3.7.2: 100).
        damping: D_e [N s/m²] (Sec. 3.7.2: 350).

    Attributes:
        force: last force on the robot, world frame, shape (3,) [N] (the reading of an
            ideal end-effector force sensor).
        penetration: last δ [m].
    """

    def __init__(self, site: str, point: Sequence[float], normal: Sequence[float], stiffness: float = 100.0, damping: float = 350.0) -> None:
        n = np.asarray(normal, dtype=float).reshape(3)
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise ConfigError("wall.normal", f"must be a finite non-zero vector, got {normal!r}")
        if not (np.isfinite(stiffness) and stiffness >= 0 and np.isfinite(damping) and damping >= 0):
            raise ConfigError("wall", f"stiffness and damping must be finite and >= 0, got {stiffness!r}, {damping!r}")
        self.site = site
        self.point = np.asarray(point, dtype=float).reshape(3)
        self.normal = n / np.linalg.norm(n)
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        self.force = np.zeros(3)
        self.penetration = 0.0
        self._sid: int | None = None

    def normal_force(self, delta: float, delta_dot: float) -> float:
        """Magnitude of the wall reaction (3.81) [N], >= 0."""
        if delta <= 0:
            return 0.0
        f = self.stiffness * delta
        if delta_dot > 0:
            f += self.damping * delta * delta_dot
        return f

    def apply(self, plant, qfrc: np.ndarray) -> None:
        """Add the wall's generalised force to ``qfrc`` (called every physics step)."""
        if self._sid is None:
            self._sid = plant.site_id(self.site)
        m, d = plant.model, plant.data
        p = d.site_xpos[self._sid]
        v6 = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._sid, v6, 0)
        delta = float(self.normal @ (p - self.point))
        f = self.normal_force(delta, float(self.normal @ v6[3:]))
        self.penetration = delta
        self.force = -f * self.normal
        if f > 0:
            mujoco.mj_applyFT(m, d, self.force, np.zeros(3), p.copy(), int(m.site_bodyid[self._sid]), qfrc)

    def __repr__(self) -> str:
        return f"Wall(site={self.site!r}, point={self.point.tolist()}, normal={self.normal.tolist()}, Ke={self.stiffness}, De={self.damping})"


class SiteForce:
    """A prescribed force on a robot site (an operator's push, a payload): ``F(t)``.

    Args:
        site: name of the site it acts on.
        profile: time [s] -> force, world frame, shape (3,) [N].

    Attributes:
        force: last force applied, shape (3,) [N] (what an ideal sensor reads).
    """

    def __init__(self, site: str, profile) -> None:
        self.site = site
        self.profile = profile
        self.force = np.zeros(3)
        self._sid: int | None = None

    def apply(self, plant, qfrc: np.ndarray) -> None:
        """Add the force's generalised force to ``qfrc`` (called every physics step)."""
        if self._sid is None:
            self._sid = plant.site_id(self.site)
        m, d = plant.model, plant.data
        self.force = np.asarray(self.profile(float(d.time)), dtype=float).reshape(3)
        if np.any(self.force):
            p = d.site_xpos[self._sid].copy()
            mujoco.mj_applyFT(m, d, self.force, np.zeros(3), p, int(m.site_bodyid[self._sid]), qfrc)

    def __repr__(self) -> str:
        return f"SiteForce(site={self.site!r})"
