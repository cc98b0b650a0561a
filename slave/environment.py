"""The slave's environment: a unilateral wall with the contact law (3.81).

With penetration ``delta = x - x_e`` along the wall normal, the force the slave
exerts on the wall (positive into it; the thesis's (3.81) gives the reaction on the
robot, of opposite sign) is::

    F_e = K_e delta + D_e delta delta'   if delta > 0 and delta' > 0 (pressing in)
    F_e = K_e delta                      if delta > 0 and delta' <= 0 (withdrawing)
    F_e = 0                              otherwise

The damping grows with the penetration, so the wall neither pulls nor damps a light
touch; a plain linear damper would damp the contact so much that the delay-induced
instability of Sec. 4.6 never shows.
"""

from __future__ import annotations

from teleop.common.scenario.config import EnvironmentConfig

__all__ = ["Wall"]


class Wall:
    """Unilateral spring-damper wall of (3.81) on one axis."""

    def __init__(self, cfg: EnvironmentConfig) -> None:
        self.enabled = cfg.kind == "wall"
        self.axis = cfg.axis
        self.x_e = cfg.position
        self.Ke = cfg.stiffness
        self.De = cfg.damping

    def __repr__(self) -> str:
        if not self.enabled:
            return "Wall(none)"
        return f"Wall(axis={self.axis}, x_e={self.x_e}, Ke={self.Ke}, De={self.De})"

    def force(self, x: float, v: float) -> float:
        """Force on the wall [N] for slave position ``x`` [m], velocity ``v`` [m/s] (3.81)."""
        delta = x - self.x_e
        if delta <= 0.0:
            return 0.0
        if v > 0.0:
            return self.Ke * delta + self.De * delta * v
        return self.Ke * delta
