"""The operator model: a position regulator with grip impedance (thesis Sec. 4.6).

The operator tracks a scripted reference ``x_r(t)`` through a grip of stiffness K_h,
damping D_h and hand mass M_h::

    F_h = K_h (x_r - x_m) + D_h (x_r' - x_m') - M_h x_m''

Scripts: ``press`` (rest, approach the wall and press ``depth`` past it, hold,
release back to the start, rest), ``waypoints`` (minimum-jerk segments between the
rows ``[t, x0, ...]``) and ``free`` (a 0.5 Hz, 5 cm free-space motion of every axis).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from teleop.common.scenario.config import EnvironmentConfig, OperatorConfig

__all__ = ["Reference", "make_reference"]


def _min_jerk(s: float) -> tuple[float, float]:
    """Minimum-jerk blend: (position, d/ds) for s in [0, 1]."""
    if s <= 0.0:
        return 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0
    s2 = s * s
    return s2 * s * (10.0 - 15.0 * s + 6.0 * s2), 30.0 * s2 * (1.0 - 2.0 * s + s2)


class Reference:
    """Piecewise minimum-jerk reference through waypoints, per axis.

    Args:
        waypoints: rows ``(t, x_0, ..., x_{dof-1})`` with increasing t [s], [m]; held
            before the first and after the last row.
    """

    def __init__(self, waypoints: Sequence[Sequence[float]]) -> None:
        self.times = [float(w[0]) for w in waypoints]
        self.points = [tuple(float(x) for x in w[1:]) for w in waypoints]
        self.dof = len(self.points[0])
        self._i = 0

    def __repr__(self) -> str:
        return f"Reference({len(self.times)} waypoints, {self.times[0]:g}..{self.times[-1]:g} s)"

    def axis(self, t: float, k: int) -> tuple[float, float]:
        """Reference position [m] and velocity [m/s] of axis ``k`` at time ``t``."""
        return self.at(t)[k]

    def at(self, t: float) -> list[tuple[float, float]]:
        """(position [m], velocity [m/s]) of every axis at ``t``: the minimum-jerk blend
        of the segment holding ``t`` (found once for all axes)."""
        times = self.times
        if t <= times[0]:
            return [(x, 0.0) for x in self.points[0]]
        if t >= times[-1]:
            return [(x, 0.0) for x in self.points[-1]]
        i = self._i
        if not (times[i] <= t < times[i + 1]):
            i = 0
            while t >= times[i + 1]:
                i += 1
            self._i = i
        t0, t1 = times[i], times[i + 1]
        p, dp = _min_jerk((t - t0) / (t1 - t0))
        h = t1 - t0
        return [(a + (b - a) * p, (b - a) * dp / h) for a, b in zip(self.points[i], self.points[i + 1])]


class FreeMotion:
    """0.5 Hz, 5 cm sinusoid on every axis (free-space tracking)."""

    def __init__(self, dof: int, start: float, amplitude: float = 0.05, frequency: float = 0.5) -> None:
        self.dof, self.start, self.a, self.w = dof, start, amplitude, 2 * math.pi * frequency

    def __repr__(self) -> str:
        return f"FreeMotion(a={self.a} m, f={self.w / (2 * math.pi):g} Hz)"

    def axis(self, t: float, k: int) -> tuple[float, float]:
        if t <= self.start:
            return 0.0, 0.0
        s = t - self.start
        ramp = min(1.0, s)
        phase = self.w * s + k * 0.5
        return ramp * self.a * math.sin(phase), ramp * self.a * self.w * math.cos(phase)

    def at(self, t: float) -> list[tuple[float, float]]:
        """:meth:`axis` of every axis at ``t``."""
        return [self.axis(t, k) for k in range(self.dof)]


def make_reference(op: OperatorConfig, env: EnvironmentConfig, dof: int) -> Reference | FreeMotion:
    """The operator's reference for a scenario's script."""
    if op.script == "waypoints":
        return Reference(op.waypoints)
    if op.script == "free":
        return FreeMotion(dof, op.start_delay)
    axis = env.axis if env.kind == "wall" else 0
    target = (env.position if env.kind == "wall" else 0.1) + op.depth
    zero = [0.0] * dof
    pressed = list(zero)
    pressed[axis] = target
    t0 = op.start_delay
    t1 = t0 + op.approach_time
    t2 = t1 + op.hold_time
    t3 = t2 + op.release_time
    return Reference([[0.0, *zero], [t0, *zero], [t1, *pressed], [t2, *pressed], [t3, *zero]])
