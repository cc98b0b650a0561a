"""Joint friction model of thesis (3.78) (viscous + Coulomb + Stribeck).

The same formula serves two roles that must never be mixed: the simulated plant
applies it with the *true* parameters of Table 3.1, and the controller adds it to its
estimated bias torque n̂(q, q̇) (thesis (3.1): "n comprises Coriolis, gravitational
and friction terms") with the *estimated* ones.

(3.78) as extracted reads ``tau_f = b q̇ + (tau_c + (tau_s - tau_c)^{-alpha|q̇|}) sgn(q̇)``;
the exponent lost its base in the PDF. The Stribeck model it names is
``tau_f = b q̇ + (tau_c + (tau_s - tau_c) exp(-alpha |q̇|)) sgn(q̇)``, which is what is
implemented (static friction tau_s at rest, decaying to tau_c with slope alpha).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from teleop.common.errors import ModelError

__all__ = ["StribeckFriction"]


def _param(value: object, name: str, n: int | None) -> np.ndarray:
    a = np.atleast_1d(np.asarray(value, dtype=float)).copy()
    if a.ndim != 1:
        raise ModelError(f"friction {name} must be a vector, got shape {a.shape}")
    if n is not None and a.shape != (n,):
        if a.shape == (1,):
            a = np.full(n, a[0])
        else:
            raise ModelError(f"friction {name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ModelError(f"friction {name} must be finite and >= 0, got {a}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class StribeckFriction:
    """Per-joint Stribeck friction torque (3.78).

    Attributes:
        viscous: b, shape (n,) [N m s/rad].
        coulomb: tau_c, shape (n,) [N m].
        static: tau_s, shape (n,) [N m].
        stribeck: alpha, shape (n,) [s/rad].
        smoothing: velocity scale eps of the sign, sgn(q̇) ≈ tanh(q̇/eps) [rad/s]; 0 is the
            exact sign. The plant uses a small eps so that an explicit physics step stays
            stable at rest; a controller estimate usually uses a larger one (the thesis's
            experiment linearises the friction model near zero velocity, Sec. 3.8).
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    static: np.ndarray
    stribeck: np.ndarray
    smoothing: float = 0.01

    def __post_init__(self) -> None:
        b = _param(self.viscous, "viscous", None)
        n = b.shape[0]
        object.__setattr__(self, "viscous", b)
        for name in ("coulomb", "static", "stribeck"):
            object.__setattr__(self, name, _param(getattr(self, name), name, n))
        if not (np.isfinite(self.smoothing) and self.smoothing >= 0):
            raise ModelError(f"friction smoothing must be finite and >= 0, got {self.smoothing!r}")
        # constant parts of (3.78), computed once (same values as per call)
        object.__setattr__(self, "_drop", self.static - self.coulomb)
        object.__setattr__(self, "_neg_alpha", -self.stribeck)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.viscous.shape[0])

    def scaled(self, factor: float, smoothing: float | None = None) -> StribeckFriction:
        """Copy with b, tau_c, tau_s and alpha multiplied by ``factor`` (an estimate)."""
        return StribeckFriction(
            self.viscous * factor,
            self.coulomb * factor,
            self.static * factor,
            self.stribeck * factor,
            self.smoothing if smoothing is None else smoothing,
        )

    def torque(self, qdot: np.ndarray) -> np.ndarray:
        """Friction torque opposing the motion, to be *added* to n(q, q̇).

        Args:
            qdot: joint velocities, shape (n,) [rad/s].

        Returns:
            tau_f, shape (n,) [N m]; the plant applies ``-tau_f``.
        """
        qd = np.asarray(qdot, dtype=float)
        sgn = np.tanh(qd / self.smoothing) if self.smoothing > 0 else np.sign(qd)
        return self.viscous * qd + (self.coulomb + self._drop * np.exp(self._neg_alpha * np.abs(qd))) * sgn

    def __repr__(self) -> str:
        f = lambda a: np.array2string(a, precision=3, separator=",")
        return (
            f"StribeckFriction(b={f(self.viscous)}, tau_c={f(self.coulomb)}, "
            f"tau_s={f(self.static)}, alpha={f(self.stribeck)}, eps={self.smoothing})"
        )
