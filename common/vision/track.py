"""A filtered velocity estimate of a measured object (the occluder's own motion, Sec. 5.3.1).

The camera frames (20 Hz) give the occluder's pose by PnP; the raw frame-to-frame change
of its centre is mostly PnP error (1-2.5 cm per frame at 9-11 cm: 10^3-10^4 px/s in the
image). An alpha-beta filter (a steady-state Kalman filter of a constant-velocity model)
smooths it. With z_k the measured centre at frame k, T_k the time since the previous one:

    x̂⁻ = x̂ + T_k v̂,   r = z_k − x̂⁻,   x̂ ← x̂⁻ + α r,   v̂ ← v̂ + (β / T_k) r,

and β = α² / (2 − α) (Benedict-Bordner: the gains of the optimal filter for a random
walk in velocity; α = 0.2 gives β = 0.022). Its steady-state velocity noise is
σ_v = σ_z √(2β² / (α (4 − 2α − β))) / T (Kalata), 0.037 σ_z / T: 7 mm/s from σ_z = 1 cm
at T = 50 ms, against the ~0.1 m/s the moving occluder slides at.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["AlphaBeta"]


@dataclass
class AlphaBeta:
    """Position and velocity of a point (3,) from noisy position fixes (module docstring)."""

    alpha: float = 0.2
    x: np.ndarray | None = None
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t: float = 0.0

    @property
    def beta(self) -> float:
        return self.alpha ** 2 / (2.0 - self.alpha)

    def update(self, t: float, z: np.ndarray) -> np.ndarray:
        """Takes the fix ``z`` at time ``t`` [s]; returns the velocity estimate [per s]."""
        z = np.asarray(z, float)
        if self.x is None or t <= self.t:
            if self.x is None:
                self.x = z.copy()
            self.t = t
            return self.v
        T = t - self.t
        pred = self.x + T * self.v
        r = z - pred
        self.x = pred + self.alpha * r
        self.v = self.v + (self.beta / T) * r
        self.t = t
        return self.v
