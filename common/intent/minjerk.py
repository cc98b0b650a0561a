"""Minimum-jerk motions: the quintic that minimises the jerk cost (6.1).

Between a start state (x0, v0, a0) and a rest state at xf over a duration T, the
minimiser of C = int ||x'''||^2 dt is, per axis, the quintic whose six coefficients meet
the six boundary conditions (the Euler-Lagrange equation of (6.1) is x^(6) = 0). Started
at rest it is the classic x0 + (xf - x0) (10 s^3 - 15 s^4 + 6 s^5), s = t / T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Quintic", "min_jerk", "jerk_cost"]


@dataclass(frozen=True)
class Quintic:
    """x(t) = sum_k c[k] t^k for t in [0, T], held at x(T) afterwards.

    Attributes:
        coeffs: shape (6, d), coefficient of t^k in row k.
        duration: T in [s].
    """

    coeffs: np.ndarray
    duration: float

    def _basis(self, t: np.ndarray, order: int) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        rows = []
        for k in range(6):
            if k < order:
                rows.append(np.zeros_like(t))
            else:
                f = float(np.prod(np.arange(k - order + 1, k + 1)))
                rows.append(f * t ** (k - order))
        return np.stack(rows, axis=-1)  # (..., 6)

    def position(self, t: np.ndarray) -> np.ndarray:
        """Shape (n, d) at the times t [s] (held at the end point after T)."""
        return self._basis(t, 0) @ self.coeffs

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Shape (n, d); zero after T."""
        t = np.asarray(t, dtype=float)
        return (self._basis(t, 1) @ self.coeffs) * (t <= self.duration)[..., None]

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return (self._basis(t, 2) @ self.coeffs) * (t <= self.duration)[..., None]

    def jerk(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return (self._basis(t, 3) @ self.coeffs) * (t <= self.duration)[..., None]


def min_jerk(
    x0: np.ndarray,
    xf: np.ndarray,
    duration: float,
    v0: np.ndarray | None = None,
    a0: np.ndarray | None = None,
) -> Quintic:
    """The minimum-jerk motion (6.1) from (x0, v0, a0) to xf at rest after ``duration`` [s]."""
    if not duration > 0.0:
        raise ValueError(f"duration must be > 0, got {duration}")
    x0 = np.atleast_1d(np.asarray(x0, dtype=float))
    xf = np.atleast_1d(np.asarray(xf, dtype=float))
    v0 = np.zeros_like(x0) if v0 is None else np.asarray(v0, dtype=float)
    a0 = np.zeros_like(x0) if a0 is None else np.asarray(a0, dtype=float)
    T = float(duration)
    c = np.zeros((6, x0.size))
    c[0], c[1], c[2] = x0, v0, a0 / 2.0
    # Remaining conditions at T: x = xf, v = 0, a = 0 for c3, c4, c5.
    A = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    rhs = np.stack([xf - c[0] - c[1] * T - c[2] * T**2, -c[1] - 2 * c[2] * T, -2 * c[2] * np.ones_like(x0)])
    c[3:] = np.linalg.solve(A, rhs)
    return Quintic(c, T)


def jerk_cost(q: Quintic, n: int = 2001) -> float:
    """The cost (6.1), int_0^T ||x'''||^2 dt, by Simpson's rule on n points."""
    from scipy.integrate import simpson

    t = np.linspace(0.0, q.duration, n)
    return float(simpson(np.sum(q.jerk(t) ** 2, axis=1), x=t))
