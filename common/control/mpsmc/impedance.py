"""Desired impedance M ë + D ė + K e = F and its exact evolution (thesis (3.4)).

Sign convention used throughout :mod:`teleop.common.control.mpsmc`: ``e = x - x_r`` is the task
error and ``F`` the external force acting *on* the robot at the task frame (what a
force sensor at the end effector, or the operator's hand F_h, applies to it). The
thesis writes (3.4) with ``x̃ = x_r - x`` and ``F̂_e`` the force the robot exerts on the
environment; multiplying by -1 gives the same law with ``F = -F̂_e``, which is also the
form of the station impedances (4.5) and (4.10).

:class:`DesiredDynamics` integrates the desired impedance itself, driven by the same
reference and measured force as the controller: Sec. 3.7 measures every error "with
respect to the evolution of a system with the exact desired dynamics".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from teleop.common.errors import ConfigError

__all__ = ["DesiredDynamics", "Impedance"]


def _matrix(value: object, m: int | None, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        if m is None:
            raise ConfigError(name, "a scalar needs the task dimension")
        a = a * np.eye(m)
    elif a.ndim == 1:
        a = np.diag(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or (m is not None and a.shape[0] != m):
        raise ConfigError(name, f"must be a scalar, a diagonal (m,) or an (m, m) matrix; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(name, f"non-finite entries {a}")
    if not np.allclose(a, a.T, atol=1e-12):
        raise ConfigError(name, "must be symmetric")
    a = a.copy()
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Impedance:
    """Desired task impedance M ë + D ė + K e = F (3.4), (4.5), (4.10).

    Attributes:
        M: inertia, shape (m, m), positive definite [kg] (or [kg m²] for rotations).
        D: damping, shape (m, m), positive semidefinite [N s/m].
        K: stiffness, shape (m, m), positive semidefinite [N/m].

    Scalars and diagonals are expanded; give ``dim`` when all three are scalars.
    """

    M: np.ndarray
    D: np.ndarray
    K: np.ndarray
    dim: int | None = None
    M_inv: np.ndarray = field(init=False, repr=False)  #: M⁻¹, set at construction

    def __post_init__(self) -> None:
        m = self.dim
        for v in (self.M, self.D, self.K):
            if np.ndim(v) >= 1:
                m = np.shape(v)[0]
                break
        M = _matrix(self.M, m, "impedance.M")
        m = M.shape[0]
        D = _matrix(self.D, m, "impedance.D")
        K = _matrix(self.K, m, "impedance.K")
        if np.linalg.eigvalsh(M)[0] <= 0:
            raise ConfigError("impedance.M", f"must be positive definite, eigenvalues {np.linalg.eigvalsh(M)}")
        for name, X in (("impedance.D", D), ("impedance.K", K)):
            if np.linalg.eigvalsh(X)[0] < -1e-12:
                raise ConfigError(name, f"must be positive semidefinite, eigenvalues {np.linalg.eigvalsh(X)}")
        object.__setattr__(self, "M", M)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dim", m)
        Minv = np.linalg.inv(M)
        Minv.flags.writeable = False
        object.__setattr__(self, "M_inv", Minv)


    def acceleration(self, e: np.ndarray, e_dot: np.ndarray, force: np.ndarray | None = None) -> np.ndarray:
        """Error acceleration ë = M⁻¹ (F - D ė - K e) the impedance prescribes, shape (m,)."""
        f = -self.D @ e_dot - self.K @ e
        if force is not None:
            f = f + force
        return self.M_inv @ f

    def __repr__(self) -> str:
        d = lambda a: np.array2string(np.diag(a), precision=4, separator=",")
        return f"Impedance(M={d(self.M)}, D={d(self.D)}, K={d(self.K)})"


class DesiredDynamics:
    """The exact desired dynamics: a point that obeys the impedance perfectly.

    State ``x_d, ẋ_d`` (task coordinates) obeys
    ``M (ẍ_d - ẍ_r) + D (ẋ_d - ẋ_r) + K (x_d - x_r) = F``. In error coordinates
    ``ε = x_d - x_r`` this is the linear time-invariant ``M ε̈ + D ε̇ + K ε = F``,
    independent of the reference, so each step is the exact zero-order-hold solution
    ``[ε; ε̇]⁺ = Φ [ε; ε̇] + Γ F`` (matrix exponential, cached per dt) with F held; the
    reference at the end of the step is extrapolated with its velocity and
    acceleration (exact for a piecewise-constant-acceleration profile). For an
    orientation task the coordinates are the error coordinates themselves (pass
    ``x_r = 0``).
    """

    def __init__(self, impedance: Impedance, x0: np.ndarray, xd0: np.ndarray | None = None) -> None:
        """Start the model at the robot's initial task state.

        Args:
            impedance: the desired impedance.
            x0: initial position, shape (m,).
            xd0: initial velocity, shape (m,) (zero if omitted).
        """
        m = impedance.dim
        self.impedance = impedance
        self.x = np.array(x0, dtype=float).reshape(m)
        self.xd = np.zeros(m) if xd0 is None else np.array(xd0, dtype=float).reshape(m)
        self._dt = None
        self._Phi = self._Gam = None

    def _discretise(self, dt: float) -> None:
        from scipy.linalg import expm

        imp = self.impedance
        m = imp.dim
        A = np.zeros((2 * m, 2 * m))
        A[:m, m:] = np.eye(m)
        A[m:, :m] = -imp.M_inv @ imp.K
        A[m:, m:] = -imp.M_inv @ imp.D
        Bc = np.vstack([np.zeros((m, m)), imp.M_inv])
        aug = np.zeros((3 * m, 3 * m))
        aug[: 2 * m, : 2 * m] = A
        aug[: 2 * m, 2 * m :] = Bc
        E = expm(aug * dt)
        self._Phi, self._Gam, self._dt = E[: 2 * m, : 2 * m], E[: 2 * m, 2 * m :], dt

    def step(
        self,
        dt: float,
        x_r: np.ndarray,
        xd_r: np.ndarray | None = None,
        xdd_r: np.ndarray | None = None,
        force: np.ndarray | None = None,
    ) -> None:
        """Advance by ``dt`` [s]; the reference is the one at the start of the step."""
        m = self.impedance.dim
        xr = np.asarray(x_r, dtype=float).reshape(m)
        vr = np.zeros(m) if xd_r is None else np.asarray(xd_r, dtype=float).reshape(m)
        ar = np.zeros(m) if xdd_r is None else np.asarray(xdd_r, dtype=float).reshape(m)
        if dt != self._dt:
            self._discretise(dt)
        z = np.concatenate([self.x - xr, self.xd - vr])
        z = self._Phi @ z
        if force is not None:
            z = z + self._Gam @ np.asarray(force, dtype=float).reshape(m)
        self.x = xr + vr * dt + 0.5 * ar * dt * dt + z[:m]
        self.xd = vr + ar * dt + z[m:]

    def __repr__(self) -> str:
        return f"DesiredDynamics({self.impedance!r}, x={np.array2string(self.x, precision=4)})"
