"""Integral sliding manifolds and the super-twisting law (thesis Sec. 3.3-3.5, 4.2).

Manifolds. The nominal joint velocity ``q̇_0(t) = q̇(t_0) + ∫ v_0`` of (3.46) is kept by
:class:`NominalVelocity`; ``δ = q̇ - q̇_0`` is the joint-space integral sliding variable
Σ_q of (3.46)/(4.3). For a task i with impedance (M_i, D_i, K_i) the full integral
manifold (3.33)-(3.34) is Σ_i = ∫ M_i J_i (q̈ - v_0) dτ = ∫ M_i J_i dδ. The controller
accumulates it as ``Σ_i += M_i J_i Δδ`` with Δδ the change of δ over one period: exact
(zero) for the nominal plant whatever J does within the period, where integrating
σ̇ by rectangles leaves an O(T_s) bias. (Using ``M_i J_i δ`` instead would leak the
uncompensated null-space drift of δ into the task when null-space sliding is off.)
Then

    Σ_i = ∫ M_i J_i dδ + [no ISM] σ_i(t_0) + [no adaptation] ∫ I_i(v_0) dτ

reproduces every variant of the thesis: with ISM and adaptation it is (3.33)/(3.71);
with ISM and no adaptation it is σ_i - σ_i(t_0) (3.35), valid only while v_0 is the
nominal solution of σ̇_i; without ISM it is σ_i (3.12)/(3.60) (reaching phase), or
σ_i - ∫σ̇_i,nom with the adaptation of (3.69)-(3.71). Here σ_i(t_0) = M_i ė_i + D_i e_i
at t_0 (the integral terms of (3.12) start at zero) and I_i(v_0) is the residual of the
task's QP level.

Projection (3.61)-(3.63): the task manifolds, scaled to joint velocities by M_i⁻¹, are
combined by :func:`null_space_sum` (see there why the recursive form of the
projection is used). The M_i⁻¹ scaling makes Σ_q = δ when the stack spans R^n; it
is the thesis's J⁺ Σ for M = I (Table 3.2) and keeps k1, k2 meaningful for other
impedances.

Which manifolds get which form: ``ism`` and ``adaptation`` act on the impedance
manifold Σ_0 (the one of Fig. 3.6 and of (3.69)-(3.71)); the lower-priority manifolds
always use the full integral form (3.33), as Sec. 3.5 requires ("the full form of
(3.33) has to be used"), since v_0 is not a nominal solution of their σ̇_i (they
conflict: Σ m_i = 5 > n = 4 on the planar arm).

Super-twisting. (3.55) with the smoothed unit vector (3.80), written with the sign of
(4.4): Σ_q > 0 means "faster than the nominal system", so the correction is negative,

    v_smc = -k1 √‖Σ_q‖ u(Σ_q) - k2 ∫ u(Σ_q) dτ,   u(s) = s / (‖s‖ + ε).

(3.55) as printed has "+" because there Σ = ∫ I with x̃ = x_r - x, the opposite sign.
The element-wise form of (4.4) uses ``√|s_j| sgn(s_j)`` with sgn(s) ≈ s / (|s| + ε).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from teleop.common.control.hqp import _svd
from teleop.common.errors import ConfigError

_F64 = np.dtype(np.float64)
_matmul, _multiply = np.matmul, np.multiply

__all__ = ["NominalVelocity", "SuperTwisting", "null_space_sum", "smooth_sign", "unit_vector"]


def unit_vector(s: np.ndarray, eps: float) -> np.ndarray:
    """Smoothed unit vector s / (‖s‖ + eps) of (3.80), shape like s."""
    return s / (_norm(s) + eps)


def _norm(s: np.ndarray) -> float:
    """‖s‖ of a vector, as numpy.linalg.norm computes it (√(s·s)), without its wrapper."""
    s = np.asarray(s, dtype=float)
    if s.ndim != 1:
        return float(np.linalg.norm(s))
    return math.sqrt(s.dot(s))


def smooth_sign(s: np.ndarray, eps: float) -> np.ndarray:
    """Element-wise smoothed sign s / (|s| + eps) (the (3.80) idea applied to (4.4))."""
    return s / (np.abs(s) + eps)


class SuperTwisting:
    """Super-twisting second-order sliding mode, (3.55) or (4.4), discretised at T_s.

    Args:
        k1: proportional gain(s), scalar or shape (n,) [(rad/s)^½ / s].
        k2: integral gain(s), scalar or shape (n,) [rad/s²].
        n: dimension of the sliding variable.
        dt: period T_s [s].
        eps: smoothing ε of the unit vector (3.80) [rad/s].
        law: ``"unit_vector"`` (3.55) or ``"elementwise"`` (4.4).
    """

    LAWS = ("unit_vector", "elementwise")

    def __init__(self, k1: float | Sequence[float], k2: float | Sequence[float], n: int, dt: float, eps: float = 1e-3, law: str = "unit_vector") -> None:
        if law not in self.LAWS:
            raise ConfigError("smc_law", f"unknown law {law!r}; known: {self.LAWS}")
        self.k1 = np.broadcast_to(np.asarray(k1, dtype=float), (n,)).copy()
        self.k2 = np.broadcast_to(np.asarray(k2, dtype=float), (n,)).copy()
        self.dt = float(dt)
        self.eps = float(eps)
        self.law = law
        self.integral = np.zeros(n)  #: ∫ u(Σ_q) dτ, shape (n,) [s]
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (s, u(s)) of the last control()

    def reset(self) -> None:
        """Zero the integral state (new t_0)."""
        self.integral[:] = 0.0
        self._last = None

    def _u(self, s: np.ndarray) -> np.ndarray:
        return unit_vector(s, self.eps) if self.law == "unit_vector" else smooth_sign(s, self.eps)

    def control(self, s: np.ndarray) -> np.ndarray:
        """v_smc for the current sliding variable (integral state of previous ticks).

        Args:
            s: Σ_q, shape (n,) [rad/s].

        Returns:
            v_smc, shape (n,) [rad/s²].
        """
        if self.law == "unit_vector":
            nrm = _norm(s)
            u = s / (nrm + self.eps)  # unit_vector(s, eps), the same operations
            prop = math.sqrt(nrm) * u
        else:
            u = smooth_sign(s, self.eps)
            prop = np.sqrt(np.abs(s)) * u
        self._last = (s, u)
        return -self.k1 * prop - self.k2 * self.integral

    def advance(self, s: np.ndarray) -> None:
        """Integrate u(Σ_q) over the period just commanded (rectangle, held input)."""
        self.integral += self.dt * self._u(s)

    def _advance_controlled(self, s: np.ndarray) -> None:
        """:meth:`advance` for the ``s`` just given to :meth:`control` (the same array
        object, not changed since): reuses the u(s) that :meth:`control` computed."""
        last = self._last
        self._last = None
        self.integral += self.dt * (last[1] if last is not None and last[0] is s else self._u(s))

    def __repr__(self) -> str:
        return f"SuperTwisting(law={self.law!r}, k1={self.k1.tolist()}, k2={self.k2.tolist()}, eps={self.eps}, dt={self.dt})"


class NominalVelocity:
    """q̇_0(t) = q̇(t_0) + ∫_{t_0}^t v_0 dτ of (3.46), exact for v_0 held over each period."""

    def __init__(self, n: int, dt: float) -> None:
        self.dt = float(dt)
        self.value = np.zeros(n)  #: q̇_0, shape (n,) [rad/s]

    def reset(self, qdot: np.ndarray) -> None:
        """Start at the measured velocity (Σ_q(t_0) = 0)."""
        self.value = np.array(qdot, dtype=float)

    def advance(self, v0: np.ndarray) -> None:
        """Integrate the nominal control applied over the period just commanded."""
        self.value = self.value + self.dt * v0


def null_space_sum(jacobians: Sequence[np.ndarray], vectors: Sequence[np.ndarray], rcond: float = 1e-6) -> np.ndarray:
    """Hierarchical combination of task-space sliding variables into Σ_q (3.61)-(3.63).

    Σ_{q,0} = J_0⁺ w_0,  Σ_{q,i} = Σ_{q,i-1} + (J_i P_{i-1})⁺ (w_i - J_i Σ_{q,i-1}),
    P_i the null-space projector of [J_0; ...; J_i].

    (3.62) as printed sums ``P_{i-1} J_i⁺ Σ_i``. That sum equals the recursion above
    when the tasks are mutually orthogonal, but otherwise maps δ = q̇ - q̇_0 to Σ_q
    through a non-symmetric matrix that can have eigenvalues of negative real part,
    and the super-twisting law (which needs Σ̇_q ≈ δ̇) then diverges (measured on the
    planar arm of Sec. 3.7 as soon as the manifolds start off zero). The recursion is
    the redundancy resolution (3.64)/(2.1) applied to the manifolds: it keeps the
    priority (Σ_{q} = 0 gives Σ_0 = 0, then Σ_1 = 0 at best, ...) and gives Σ_q = δ
    exactly when the stacked Jacobians span R^n.

    Args:
        jacobians: J_i, shapes (m_i, n), highest priority first.
        vectors: w_i, shapes (m_i,) (task manifolds scaled to joint velocities).
        rcond: relative cut-off of the pseudo-inverses' singular values.

    Returns:
        Σ_q, shape (n,).
    """
    n = jacobians[0].shape[1]
    out = P = None  # Σ = 0 and P = I before the first level
    last = len(jacobians) - 1
    for k, (J, w) in enumerate(zip(jacobians, vectors)):
        JP = J if P is None else J @ P
        JPp = _pinv(JP, rcond)
        out = JPp @ w if out is None else out + JPp @ (w - J @ out)
        if k < last:
            P = (_eye(n) if P is None else P) - JPp @ JP
    return np.zeros(n) if out is None else out


_EYE: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    """Read-only ``np.eye(n)``, cached (only ever read: ``I - X`` makes a new array)."""
    a = _EYE.get(n)
    if a is None:
        a = _EYE[n] = np.eye(n)
        a.flags.writeable = False
    return a


def _pinv(a: np.ndarray, rcond: float) -> np.ndarray:
    """``numpy.linalg.pinv(a, rcond=rcond)`` of a real 2-D array, step for step, with
    the SVD called without numpy's per-call wrapper (:func:`~teleop.common.control.hqp._svd`)."""
    if type(a) is not np.ndarray:
        a = np.asarray(a)
    if a.ndim != 2 or a.dtype != _F64 or not a.size:
        return np.linalg.pinv(a, rcond=rcond)
    u, s, vt = _svd(a, full_matrices=False)
    # as numpy.linalg.pinv: discard small singular values, then Vᵀᵀ diag(1/s) Uᵀ
    # (s is sorted in descending order: s[0] is its maximum)
    if s[-1] > rcond * s[0]:  # nothing to discard
        s = np.divide(1, s, out=s)
    else:
        large = s > rcond * s[0]
        s = np.divide(1, s, where=large, out=s)
        s[~large] = 0
    # ``x.T`` is the view ``np.transpose(x)`` returns for a 2-D array, without its wrapper
    return _matmul(vt.T, _multiply(s[:, None], u.T))
