"""Constraints of the MPC layer (3.65b)-(3.65d), as ``G v_0 <= h`` terms.

Each limit reads the tick's :class:`ControlContext` and returns an
:class:`~teleop.common.control.hqp.Inequality` on the nominal control v_0 (or ``None`` when it
has no row). The controller puts them in the first hierarchy level, so every level
keeps them (3.66b).

Position-type limits (joint range (3.65c), forbidden regions (3.65d)) are written on the
nominal integrator dynamics q̈ = v_0 (3.32), which is what the MPC "sees" once the
sliding mode compensates the uncertainty (Prop. 3.4.2). With prediction horizon N = 0
(Sec. 3.6.1) a position bound ``s(q) <= s_max`` needs a look-ahead to be enforceable
with bounded torque; we use

    s̈ <= (4 / h²) (s_max - s - h ṡ),

i.e. the predicted value ``s + h ṡ + (h²/4) s̈`` must respect the bound. In equality this
is ``(h s/2 + 1)² = 0``, a critically damped approach (double pole at -2/h) that
never overshoots the bound in continuous time; the plain Taylor prediction
``s + h ṡ + (h²/2) s̈`` of (3.72) gives poles at (-1 ± i)/h and overshoots by ~4 %.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from teleop.common.control.hqp import Inequality
from teleop.common.errors import ConfigError

__all__ = [
    "ControlContext",
    "ForbiddenBox",
    "HalfSpaceLimit",
    "JointPositionLimit",
    "Limit",
    "LinearInequality",
    "TorqueLimit",
]


@dataclass(frozen=True)
class ControlContext:
    """What a limit may read at one tick.

    Attributes:
        kin: the :class:`~teleop.common.control.robot_model.Kinematics` snapshot (measured or
            predicted, (3.75)).
        dt: control period T_s [s].
        B: estimated joint inertia B̂, shape (nv, nv).
        tau_bias: the v-independent torque n̂ + τ̂_f - Jᵀ F̂ of (3.2), shape (nv,) [N m].
        tau_smc: sliding-mode share B̂ v_smc of (3.68), shape (nv,) [N m].
    """

    kin: object
    dt: float
    B: np.ndarray
    tau_bias: np.ndarray
    tau_smc: np.ndarray


class Limit(ABC):
    """A hard constraint of the MPC layer.

    Attributes:
        name: label (QP dual names, logs).
        relaxable: whether the controller may turn it into a slack-relaxed soft
            constraint when the level with all limits is infeasible (torque limits are
            not relaxable: they are physical and always jointly feasible).
    """

    relaxable: bool = True

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    def inequality(self, ctx: ControlContext) -> Inequality | None:
        """The rows ``G v_0 <= h`` at this tick, or None when inactive."""

    def _satisfied(self, ctx: ControlContext, v0: np.ndarray) -> bool | None:
        """True when ``v0`` is known to satisfy this tick's rows without building them.

        The controller's closed-form fast path asks this first; ``None`` (the
        default, and the answer whenever in doubt) means "build :meth:`inequality`
        and check its rows".
        """
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


def _bounds(lower: object, upper: object, n: int | None, name: str) -> tuple[np.ndarray, np.ndarray]:
    lo = np.atleast_1d(np.asarray(lower, dtype=float))
    hi = np.atleast_1d(np.asarray(upper, dtype=float))
    if n is not None:
        lo = np.broadcast_to(lo, (n,)).copy() if lo.shape == (1,) else lo
        hi = np.broadcast_to(hi, (n,)).copy() if hi.shape == (1,) else hi
    if lo.shape != hi.shape or lo.ndim != 1 or (n is not None and lo.shape != (n,)):
        raise ConfigError(name, f"lower/upper must have shape ({n},), got {lo.shape} and {hi.shape}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo >= hi):
        raise ConfigError(name, f"need lower < upper (no NaN), got lower={lo}, upper={hi}")
    return lo, hi


def _horizon(h: float, name: str) -> float:
    if not (np.isfinite(h) and h > 0):
        raise ConfigError(name, f"horizon must be finite and > 0 [s], got {h!r}")
    return float(h)


class TorqueLimit(Limit):
    """Actuator saturation (3.65b), with or without the sliding-mode share (3.68).

    ``lower - share·τ_smc <= B̂ v_0 + n̂ + τ̂_f - Jᵀ F̂ <= upper - share·τ_smc`` where
    ``share`` is 1 when ``sliding_share`` is set: without it the MPC produces a v_0 that
    respects the bounds and the sliding mode added afterwards can exceed them (Sec. 3.6.2).

    Args:
        lower: torque lower bounds, shape (nv,) or scalar [N m].
        upper: torque upper bounds, shape (nv,) or scalar [N m].
        nv: number of joints.
        sliding_share: account for τ_smc = B̂ v_smc (3.68).
    """

    relaxable = False

    def __init__(self, lower: object, upper: object, nv: int, *, sliding_share: bool = True, name: str = "torque") -> None:
        super().__init__(name)
        self.lower, self.upper = _bounds(lower, upper, nv, "torque_limit")
        self.sliding_share = bool(sliding_share)

    @classmethod
    def symmetric(cls, limit: object, nv: int, *, sliding_share: bool = True) -> TorqueLimit:
        """|τ| <= limit, limit shape (nv,) or scalar [N m]."""
        lim = np.abs(np.broadcast_to(np.asarray(limit, dtype=float), (nv,)))
        return cls(-lim, lim, nv, sliding_share=sliding_share)

    def inequality(self, ctx: ControlContext) -> Inequality | None:
        shift = ctx.tau_bias + ctx.tau_smc if self.sliding_share else ctx.tau_bias
        up = self.upper - shift
        lo = self.lower - shift
        G = np.concatenate((ctx.B, -ctx.B))
        h = np.concatenate((up, -lo))
        if math.isfinite(h.sum()):  # every bound finite (the usual case): no row to drop
            return Inequality(G, h, self.name)
        keep = np.isfinite(h)
        if not np.any(keep):
            return None
        return Inequality(G[keep], h[keep], self.name)

    def _satisfied(self, ctx: ControlContext, v0: np.ndarray) -> bool | None:
        if type(self).inequality is not TorqueLimit.inequality:
            return None  # a subclass with rows of its own
        shift = ctx.tau_bias + ctx.tau_smc if self.sliding_share else ctx.tau_bias
        Bv = ctx.B @ v0  # rows [B; -B] v0 <= [up; -lo]; an infinite bound holds (its row is dropped)
        if (Bv <= self.upper - shift).all() and (-Bv <= -(self.lower - shift)).all():
            return True
        return None  # a row fails (or a bound is NaN): build the rows and check them

    def __repr__(self) -> str:
        return f"TorqueLimit(upper={np.array2string(self.upper, precision=1)}, sliding_share={self.sliding_share})"


def _damped_rows(
    S: np.ndarray, drift: np.ndarray, s: np.ndarray, sd: np.ndarray, lo: np.ndarray, hi: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``lo <= s <= hi`` for s̈ = S v_0 + drift with the look-ahead of the module doc."""
    c = 4.0 / (h * h)
    up = c * (hi - s - h * sd) - drift
    dn = c * (lo - s - h * sd) - drift  # S v0 >= dn  <=>  -S v0 <= -dn
    G = np.vstack([S, -S])
    hh = np.concatenate([up, -dn])
    keep = np.isfinite(hh)
    return G[keep], hh[keep]


class JointPositionLimit(Limit):
    """Joint range q_min <= q <= q_max (3.65c) on the nominal dynamics.

    Args:
        lower: lower bounds, shape (nv,) [rad] (``-inf`` for none).
        upper: upper bounds, shape (nv,) [rad] (``+inf`` for none).
        horizon: look-ahead h [s] of the module docstring (about 10-25 T_s).
    """

    def __init__(self, lower: object, upper: object, horizon: float = 0.1, name: str = "joint_limits") -> None:
        super().__init__(name)
        self.lower, self.upper = _bounds(lower, upper, None, "joint_limit")
        self.horizon = _horizon(horizon, "joint_limit.horizon")
        self._G: np.ndarray | None = None

    def _rows(self, n: int) -> None:
        if self.lower.shape != (n,):
            raise ConfigError("joint_limit", f"bounds have shape {self.lower.shape}, robot has nv={n}")
        if self._G is None:  # constant rows: built once
            up, lo = np.isfinite(self.upper), np.isfinite(self.lower)
            I = np.eye(n)
            self._G = np.vstack([I[up], -I[lo]])
            self._up, self._lo = np.flatnonzero(up), np.flatnonzero(lo)
            # every bound finite (the usual case): whole vectors instead of index copies
            self._all = bool(up.all() and lo.all())

    def inequality(self, ctx: ControlContext) -> Inequality | None:
        kin = ctx.kin
        self._rows(kin.v.shape[0])
        if not self._G.shape[0]:
            return None
        c = 4.0 / (self.horizon * self.horizon)
        pred = kin.q + self.horizon * kin.v
        if self._all:
            h = np.concatenate((c * (self.upper - pred), -c * (self.lower - pred)))
        else:
            h = np.concatenate([c * (self.upper[self._up] - pred[self._up]), -c * (self.lower[self._lo] - pred[self._lo])])
        return Inequality(self._G, h, self.name)

    def _satisfied(self, ctx: ControlContext, v0: np.ndarray) -> bool | None:
        if type(self).inequality is not JointPositionLimit.inequality:
            return None  # a subclass with rows of its own
        kin = ctx.kin
        self._rows(kin.v.shape[0])
        c = 4.0 / (self.horizon * self.horizon)
        pred = kin.q + self.horizon * kin.v
        # the rows [I; -I] v0 <= h of inequality() without the identity products; an
        # infinite bound gives an infinite right-hand side, i.e. holds (its row is dropped)
        if (v0 <= c * (self.upper - pred)).all() and (-v0 <= -c * (self.lower - pred)).all():
            return True
        return None  # a row fails: build the rows and check them

    def __repr__(self) -> str:
        return (
            f"JointPositionLimit(lower={np.array2string(self.lower, precision=3)}, "
            f"upper={np.array2string(self.upper, precision=3)}, horizon={self.horizon})"
        )


class HalfSpaceLimit(Limit):
    """Keep a frame's origin in the half-space ``nᵀ p <= c`` (a virtual wall, (3.65d)).

    Args:
        frame: frame name of the robot model (``None``: end effector).
        normal: outward normal n of the allowed side's boundary, shape (3,).
        offset: c [m].
        horizon: look-ahead h [s].
    """

    def __init__(self, frame: str | None, normal: Sequence[float], offset: float, horizon: float = 0.1, name: str | None = None) -> None:
        n = np.asarray(normal, dtype=float).reshape(3)
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0 or not np.isfinite(offset):
            raise ConfigError("half_space", f"need a finite non-zero normal and finite offset, got {normal!r}, {offset!r}")
        super().__init__(name or f"half_space:{frame or 'ee'}")
        self.frame = frame
        self.normal = n / np.linalg.norm(n)
        self.offset = float(offset) / np.linalg.norm(n)
        self.horizon = _horizon(horizon, "half_space.horizon")

    def inequality(self, ctx: ControlContext) -> Inequality | None:
        kin = ctx.kin
        n = self.normal
        p = kin.pose(self.frame)[1]
        J = kin.jacobian(self.frame)[:3]
        pd = kin.velocity(self.frame)[:3]
        a0 = kin.jdot_qdot(self.frame)[:3]
        S = (n @ J)[None, :]
        c = 4.0 / self.horizon**2
        h = np.array([c * (self.offset - n @ p - self.horizon * (n @ pd)) - n @ a0])
        return Inequality(S, h, self.name)


class ForbiddenBox(Limit):
    """Keep frames out of an axis-aligned box (the forbidden region of Sec. 3.7.2).

    The feasible set (outside a box) is not convex; at each tick the constraint is the
    face of largest signed distance of each frame (the separating face), i.e. a
    :class:`HalfSpaceLimit` that changes as the frame slides around the box.

    Args:
        frames: frame names to keep out.
        lower: box lower corner, shape (3,) [m] (``-inf`` for unbounded).
        upper: box upper corner, shape (3,) [m].
        horizon: look-ahead h [s].
    """

    def __init__(self, frames: Sequence[str | None], lower: Sequence[float], upper: Sequence[float], horizon: float = 0.1, name: str = "forbidden_box") -> None:
        super().__init__(name)
        self.frames = tuple(frames)
        self.lower, self.upper = _bounds(lower, upper, 3, "forbidden_box")
        self.horizon = _horizon(horizon, "forbidden_box.horizon")

    def signed_distance(self, p: np.ndarray) -> tuple[float, np.ndarray, float]:
        """(distance, n, c) of the separating face: the frame is outside if distance > 0.

        The returned half-space ``nᵀ p <= c`` is the outside of that face.
        """
        best = (-np.inf, np.zeros(3), 0.0)
        for k in range(3):
            for sign, bound in ((1.0, self.upper[k]), (-1.0, self.lower[k])):
                if not np.isfinite(bound):
                    continue
                d = sign * (p[k] - bound)  # > 0 outside past this face
                if d > best[0]:
                    n = np.zeros(3)
                    n[k] = -sign  # keep d >= 0  <=>  -sign p_k <= -sign bound
                    best = (d, n, -sign * bound)
        return best

    def inequality(self, ctx: ControlContext) -> Inequality | None:
        rows, hs = [], []
        kin = ctx.kin
        c = 4.0 / self.horizon**2
        for f in self.frames:
            p = kin.pose(f)[1]
            _, n, off = self.signed_distance(p)
            J = kin.jacobian(f)[:3]
            rows.append(n @ J)
            hs.append(c * (off - n @ p - self.horizon * (n @ kin.velocity(f)[:3])) - n @ kin.jdot_qdot(f)[:3])
        return Inequality(np.array(rows), np.array(hs), self.name)


class LinearInequality(Limit):
    """A constant ``A v_0 <= b`` (3.65d).

    Args:
        A: shape (r, nv).
        b: shape (r,).
    """

    def __init__(self, A: np.ndarray, b: np.ndarray, name: str = "linear") -> None:
        super().__init__(name)
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        self.b = np.atleast_1d(np.asarray(b, dtype=float))
        if self.A.shape[0] != self.b.shape[0] or not np.all(np.isfinite(self.A)) or np.any(np.isnan(self.b)):
            raise ConfigError("linear_inequality", f"A {self.A.shape} and b {self.b.shape} must match and be finite")

    def inequality(self, ctx: ControlContext) -> Inequality | None:
        if self.A.shape[1] != ctx.B.shape[0]:
            raise ConfigError("linear_inequality", f"A has {self.A.shape[1]} columns, robot has nv={ctx.B.shape[0]}")
        keep = np.isfinite(self.b)
        return Inequality(self.A[keep], self.b[keep], self.name) if np.any(keep) else None
