"""Tasks of the MPSMC: each one is a desired second-order task dynamics (3.59), (3.79).

A task ``i`` with impedance (M_i, D_i, K_i) asks that its error ``e_i = x_i - x_{r,i}``
obey ``I_i = M_i ë_i + D_i ė_i + K_i e_i - F_i = 0`` (3.4)/(3.79), the external force
F_i being used only by the first (impedance) task. With ``ẍ_i = J_i q̈ + J̇_i q̇`` and the
nominal integrator dynamics q̈ = v_0 (3.32) this is linear in v_0:

    I_i(v_0) = A_i v_0 - b_i,   A_i = M_i J_i,
    b_i = M_i (ẍ_{r,i} - J̇_i q̇) - D_i ė_i - K_i e_i + F_i,

the sliding-manifold derivative σ̇_i evaluated with the nominal dynamics, which the MPC
levels minimise ((3.65a), (3.66a)); with no active constraint the least-squares
solution of the first one is the equivalent control v_eq (3.15).

(3.79) as extracted reads ``J1 q̈ + J1 q̇ + K_d1 φ̇ - K_p1 e_φ = J1 q̈ - b1``: the second
``J1`` is J̇1 and the sign of the last terms follows from e_φ = φ_r - φ; here
``e = φ - φ_r``, so b1 = -J̇1 q̇ - K_d1 φ̇ - K_p1 e (with M = 1 as in Table 3.2).

Terms are mink-style: a task reads the tick's :class:`~teleop.common.control.robot_model.Kinematics`
snapshot and returns :class:`TaskTerms`; the controller turns them into
:class:`~teleop.common.control.hqp.LeastSquares` objectives. Tasks never see the solver.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from teleop.common.control.hqp import LeastSquares
from teleop.common.control.mpsmc.impedance import Impedance
from teleop.common.control.robot_model import Kinematics
from teleop.common.errors import ConfigError

_add_reduce = np.add.reduce
_F64 = np.dtype(np.float64)

__all__ = ["JointTask", "OrientationTask", "PositionTask", "Task", "TaskTerms"]

#: A pre-planned reference: time [s] -> (position, velocity, acceleration).
Trajectory = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]

_AXES = {"x": 0, "y": 1, "z": 2}


def _axes(axes: str | Sequence[int]) -> np.ndarray:
    if isinstance(axes, str):
        try:
            idx = [_AXES[c] for c in axes]
        except KeyError as exc:
            raise ConfigError("task.axes", f"unknown axis in {axes!r}; use a subset of 'xyz'") from exc
    else:
        idx = [int(a) for a in axes]
    if not idx or len(set(idx)) != len(idx) or any(not 0 <= a < 3 for a in idx):
        raise ConfigError("task.axes", f"axes must be distinct values in 0..2, got {axes!r}")
    return np.array(idx, dtype=int)


def _task_axes(axes: str | Sequence[int], impedance: Impedance) -> np.ndarray:
    """:func:`_axes`, checked against the impedance's dimension."""
    idx = _axes(axes)
    if impedance.dim != len(idx):
        raise ConfigError("task.impedance", f"dimension {impedance.dim} != number of axes {len(idx)}")
    return idx


def _selector(idx: np.ndarray, offset: int = 0) -> slice | np.ndarray:
    """``offset + idx`` as a slice when the indices are consecutive and ascending
    (basic indexing: a view, not a copy), else as an index array."""
    idx = np.asarray(idx) + offset
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


@dataclass(frozen=True)
class TaskTerms:
    """What one task contributes at one tick (all in task coordinates).

    Attributes:
        J: task Jacobian J_i, shape (m, nv).
        drift: J̇_i q̇, shape (m,).
        e: error x - x_r, shape (m,).
        e_dot: error rate, shape (m,).
        A: M_i J_i, shape (m, nv).
        b: right-hand side of the nominal impedance equation, shape (m,).
        sigma0_rate: M_i ė_i + D_i e_i, the non-integral part of σ_i (3.12)/(3.60),
            used for σ_i(t_0), shape (m,).
    """

    J: np.ndarray
    drift: np.ndarray
    e: np.ndarray
    e_dot: np.ndarray
    A: np.ndarray
    b: np.ndarray
    sigma0_rate: np.ndarray

    def residual(self, v0: np.ndarray) -> np.ndarray:
        """Nominal impedance error I_i(v_0) = σ̇_i = A v_0 - b, shape (m,)."""
        return self.A @ v0 - self.b


_new = object.__new__


def _terms(
    J: np.ndarray, drift: np.ndarray, e: np.ndarray, e_dot: np.ndarray, A: np.ndarray, b: np.ndarray, s0: np.ndarray
) -> TaskTerms:
    """``TaskTerms(J, drift, e, e_dot, A, b, s0)`` without the frozen dataclass's
    ``__init__`` (one ``object.__setattr__`` per field, about a microsecond a tick):
    the same fields, the instance as frozen as one built by its constructor."""
    tt = _new(TaskTerms)
    tt.__dict__.update(J=J, drift=drift, e=e, e_dot=e_dot, A=A, b=b, sigma0_rate=s0)
    return tt


class Task(ABC):
    """Base class: a desired task impedance plus its reference.

    Subclasses implement :meth:`_kinematics` (error, error rate, Jacobian, drift).

    Attributes:
        name: label of the task (QP level names, logs).
        impedance: desired (M, D, K) of the task.
        weight: Q_i of (3.65a)/(3.66a), > 0.
    """

    def __init__(self, name: str, impedance: Impedance, weight: float = 1.0) -> None:
        if not (np.isfinite(weight) and weight > 0):
            raise ConfigError(f"{name}.weight", f"must be finite and > 0, got {weight!r}")
        self.name = name
        self.impedance = impedance
        self.weight = float(weight)
        self.dim = impedance.dim
        self._force = np.zeros(self.dim)
        self._trajectory: Trajectory | None = None

    # ----------------------------------------------------------- references
    def set_force(self, force: np.ndarray | None) -> None:
        """External force on the robot in task coordinates, shape (m,) [N] (zero if None)."""
        if force is None:
            self._force = np.zeros(self.dim)
            return
        f = np.asarray(force, dtype=float)
        if f.ndim != 1:
            f = f.reshape(-1)
        # a finite sum implies finite entries; the entry-wise test only otherwise
        if f.shape != (self.dim,) or not (math.isfinite(_add_reduce(f)) or np.all(np.isfinite(f))):
            raise ConfigError(f"{self.name}.force", f"must be finite with shape ({self.dim},), got {force!r}")
        self._force = f

    @property
    def force(self) -> np.ndarray:
        """The force last set, shape (m,) [N]."""
        return self._force

    def set_trajectory(self, trajectory: Trajectory | None) -> None:
        """Pre-planned reference t -> (x_r, ẋ_r, ẍ_r); ``None`` returns to the held reference.

        With actuation-delay prediction the controller evaluates it at t + d T_s (3.75).
        """
        self._trajectory = trajectory

    @abstractmethod
    def set_reference(self, *args: np.ndarray) -> None:
        """Hold a reference (task-specific arguments, see subclasses)."""

    @abstractmethod
    def _reference_at(self, t: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (x_r, ẋ_r, ẍ_r) at time t (the held one if no trajectory)."""

    @abstractmethod
    def _kinematics(
        self, kin, ref: tuple[np.ndarray, np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(e, ė, J, J̇q̇) of the task at the snapshot for the reference."""

    def _acceleration(self, ref) -> np.ndarray:
        """ẍ_r in task coordinates from a reference tuple, shape (m,)."""
        return ref[2]

    # ----------------------------------------------------------------- terms
    def terms(self, kin, t: float | None = None) -> TaskTerms:
        """Evaluate the task at a snapshot.

        Args:
            kin: :class:`~teleop.common.control.robot_model.Kinematics` of this tick (or of the
                predicted state, (3.75)).
            t: time of the snapshot [s], for a pre-planned trajectory.
        """
        ref = self._reference_at(t)
        e, e_dot, J, drift = self._kinematics(kin, ref)
        imp = self.impedance
        A = imp.M @ J
        b = imp.M @ (self._acceleration(ref) - drift) - imp.D @ e_dot - imp.K @ e + self._force
        return _terms(J, drift, e, e_dot, A, b, imp.M @ e_dot + imp.D @ e)

    def objective(self, terms: TaskTerms) -> LeastSquares:
        """The QP term ``Q_i ||A_i v_0 - b_i||²`` of (3.65a)/(3.66a) for these terms."""
        return LeastSquares(terms.A, terms.b, self.weight, self.name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, {self.impedance!r}, weight={self.weight})"


class _VectorReferenceTask(Task):
    """Task whose reference is a plain vector (positions or joint angles)."""

    def __init__(self, name: str, impedance: Impedance, weight: float) -> None:
        super().__init__(name, impedance, weight)
        m = self.dim
        self._ref = (np.zeros(m), np.zeros(m), np.zeros(m))

    def set_reference(
        self, x: np.ndarray, xd: np.ndarray | None = None, xdd: np.ndarray | None = None
    ) -> None:
        """Hold x_r [m or rad], ẋ_r, ẍ_r (zero when omitted), each shape (m,)."""
        m = self.dim
        if (type(x) is np.ndarray and type(xd) is np.ndarray and type(xdd) is np.ndarray
                and x.dtype == _F64 and xd.dtype == _F64 and xdd.dtype == _F64
                and x.shape == xd.shape == xdd.shape == (m,)
                and math.isfinite(_add_reduce(x) + _add_reduce(xd) + _add_reduce(xdd))):
            # float vectors of the right shape whose sums are finite: every entry is
            # finite; the same arrays (as views) as the general path below stores
            self._ref = (x.reshape(-1), xd.reshape(-1), xdd.reshape(-1))
            return
        vals = []
        for label, a in (("x", x), ("xd", xd), ("xdd", xdd)):
            a = np.zeros(m) if a is None else np.asarray(a, dtype=float).reshape(-1)
            # a finite sum implies finite entries; the entry-wise test only otherwise
            if a.shape != (m,) or not (math.isfinite(a.sum()) or np.all(np.isfinite(a))):
                raise ConfigError(f"{self.name}.reference.{label}", f"must be finite with shape ({m},), got {a!r}")
            vals.append(a)
        self._ref = (vals[0], vals[1], vals[2])

    def _reference_at(self, t: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._trajectory is not None and t is not None:
            x, xd, xdd = self._trajectory(t)
            return (np.asarray(x, float), np.asarray(xd, float), np.asarray(xdd, float))
        return self._ref


class PositionTask(_VectorReferenceTask):
    """Position of a frame along some world axes (Task 0 and Task 2 of Sec. 3.7).

    Args:
        frame: frame name of the robot model (``None``: its end-effector frame).
        impedance: desired impedance, dimension = number of axes.
        axes: world axes, e.g. ``"xy"`` for the planar arm or ``"xyz"``.
        weight: Q_i.
        name: label (default ``"position:<frame>"``).
    """

    def __init__(
        self,
        frame: str | None,
        impedance: Impedance,
        axes: str | Sequence[int] = "xyz",
        weight: float = 1.0,
        name: str | None = None,
    ) -> None:
        self.axes = _task_axes(axes, impedance)
        self.frame = frame
        self._sel, self._sel_of = _selector(self.axes), self.axes
        super().__init__(name or f"position:{frame or 'ee'}", impedance, weight)

    def _kinematics(self, kin, ref):
        if self._sel_of is not self.axes:  # axes are public: follow a reassignment
            self._sel, self._sel_of = _selector(self.axes), self.axes
        ax, frame = self._sel, self.frame
        if type(kin) is Kinematics:  # one lookup for the four frame terms
            _, p, J, a, pd = kin._frame(frame)
            return p[ax] - ref[0], pd[ax] - ref[1], J[ax], a[ax]
        p = kin.pose(frame)[1][ax]
        J = kin.jacobian(frame)[ax]
        pd = kin.velocity(frame)[ax]
        return p - ref[0], pd - ref[1], J, kin.jdot_qdot(frame)[ax]


class OrientationTask(Task):
    """Orientation of a frame (Task 1 of Sec. 3.7, the constant wrist of Sec. 3.8).

    The error is the world-aligned rotation vector ``e = log3(R R_rᵀ)`` restricted to
    ``axes``; its rate is taken as ``ω - ω_r`` (exact for a rotation about a fixed axis,
    as on the planar arm, and to first order otherwise).

    Args:
        frame: frame name (``None``: end effector).
        impedance: desired (M, K_d, K_p) of the orientation, dimension = number of axes.
        axes: world rotation axes (``"z"`` on the planar arm).
        weight: Q_i.
        name: label.
    """

    def __init__(
        self,
        frame: str | None,
        impedance: Impedance,
        axes: str | Sequence[int] = "xyz",
        weight: float = 1.0,
        name: str | None = None,
    ) -> None:
        self.axes = _task_axes(axes, impedance)
        self.frame = frame
        self._sel_of = self.axes
        self._sel, self._rows = _selector(self.axes), _selector(self.axes, 3)
        super().__init__(name or f"orientation:{frame or 'ee'}", impedance, weight)
        self._R = np.eye(3)
        self._w = np.zeros(3)
        self._wd = np.zeros(3)

    def set_reference(
        self, R: np.ndarray, omega: np.ndarray | None = None, omega_dot: np.ndarray | None = None
    ) -> None:
        """Hold R_r (3, 3) and the world angular velocity/acceleration (3,) [rad/s, rad/s²]."""
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ConfigError(f"{self.name}.reference.R", f"must be a rotation matrix, got {R!r}")
        self._R = R
        self._w = np.zeros(3) if omega is None else np.asarray(omega, dtype=float).reshape(3)
        self._wd = np.zeros(3) if omega_dot is None else np.asarray(omega_dot, dtype=float).reshape(3)

    @staticmethod
    def planar(angle: float) -> np.ndarray:
        """Rotation about z by ``angle`` [rad] (reference of a planar arm's orientation)."""
        return np.array(pin.utils.rotate("z", float(angle)))

    def _reference_at(self, t):
        if self._trajectory is not None and t is not None:
            R, w, wd = self._trajectory(t)
            return (np.asarray(R, float), np.asarray(w, float), np.asarray(wd, float))
        return (self._R, self._w, self._wd)

    def _selectors(self) -> tuple[slice | np.ndarray, slice | np.ndarray]:
        if self._sel_of is not self.axes:  # axes are public: follow a reassignment
            self._sel_of = self.axes
            self._sel, self._rows = _selector(self.axes), _selector(self.axes, 3)
        return self._sel, self._rows

    def _acceleration(self, ref) -> np.ndarray:
        return ref[2][self._selectors()[0]]

    def _kinematics(self, kin, ref):
        ax, rows = self._selectors()
        frame = self.frame
        if type(kin) is Kinematics:  # one lookup for the four frame terms
            R, _, J, a, w = kin._frame(frame)
            return pin.log3(R @ ref[0].T)[ax], w[rows] - ref[1][ax], J[rows], a[rows]
        R = kin.pose(frame)[0]
        e = pin.log3(R @ ref[0].T)[ax]
        J = kin.jacobian(frame)[rows]
        w = kin.velocity(frame)[rows]
        return e, w - ref[1][ax], J, kin.jdot_qdot(frame)[rows]

class JointTask(_VectorReferenceTask):
    """Joint-space task q̈ + M⁻¹(D (q̇ - q̇_r) + K (q - q_r)) = q̈_r on some joints.

    With ``K = 0`` it is the "minimal joint velocity" redundancy resolution of Sec. 3.8
    (q̈ = -M⁻¹ D q̇); with K > 0 a posture task.

    Args:
        nv: number of joints of the robot.
        impedance: desired (M, D, K), dimension = number of selected joints.
        joints: indices of the joints (all if None).
        weight: Q_i.
        name: label.
    """

    def __init__(
        self,
        nv: int,
        impedance: Impedance,
        joints: Sequence[int] | None = None,
        weight: float = 1.0,
        name: str = "joints",
    ) -> None:
        idx = np.arange(nv) if joints is None else np.asarray(joints, dtype=int)
        if impedance.dim != len(idx) or len(set(idx.tolist())) != len(idx) or np.any((idx < 0) | (idx >= nv)):
            raise ConfigError("task.joints", f"bad joint selection {joints!r} for nv={nv}, impedance dim {impedance.dim}")
        self.joints = idx
        self._sel, self._sel_of = _selector(idx), idx
        self._S = np.eye(nv)[idx]
        super().__init__(name, impedance, weight)

    def _kinematics(self, kin, ref):
        if self._sel_of is not self.joints:  # joints are public: follow a reassignment
            self._sel, self._sel_of = _selector(self.joints), self.joints
        sel = self._sel
        return kin.q[sel] - ref[0], kin.v[sel] - ref[1], self._S, np.zeros(self.dim)
