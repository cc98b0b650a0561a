"""A filtered velocity estimate of a measured object (the occluder's own motion, Sec. 5.3.1).

The camera frames (20 Hz) give the occluder's pose by PnP; the raw frame-to-frame change
of its centre is mostly PnP error (1-2.5 cm per frame at 9-11 cm: 10^3-10^4 px/s in the
image). An alpha-beta filter (a steady-state Kalman filter of a constant-velocity model)
smooths it. With z_k the measured centre at frame k, T_k the time since the previous one:

    x̂⁻ = x̂ + T_k v̂,   r = z_k − x̂⁻,   x̂ ← x̂⁻ + α r,   v̂ ← v̂ + (β / T_k) r,

and β = α² / (2 − α) (Benedict-Bordner: the gains of the optimal filter for a random
walk in velocity). Its steady-state velocity noise is (Kalata)

    σ_v = σ_z √(2β² / (α (4 − 2α − β))) / T,

and it follows a step in velocity within about 1/√β frames. α = 0.5 (β = 1/6) gives
σ_v = 0.198 σ_z / T, 4 cm/s from σ_z = 1 cm at T = 50 ms, against the ~0.11 m/s the
moving occluder slides at, and picks the motion up within ~3 frames: it starts as the
occluder enters the view, and with α = 0.3 (1.5 cm/s) the estimate came too late to keep
S_O going through the slide (2 S_O entries in the render-mode moving occluder, 1 at 0.5).
Measured there against the scene's motion (α = 0.5): |v̂ − v| 4 cm/s at p50, 16 cm/s at p90
while the occluder slides (its image speed estimated at 140 px/s p50, true 146); at rest
the estimate's image speed is 20 px/s at p50 before the slide and 44 px/s at p50, 342 px/s
at most after it (the occluder then 0.1 m from the camera and cut by the image border).
(Those are |v̂| f / Z; the image-plane speed through the interaction matrix, which the
robust rows' ``rate_source = "estimate"`` uses, reads 99 px/s at p50 while sliding, true
110, and 10.5 px/s at p50 at rest: ``DualArmSlave._rate_excess`` gates it at 3 σ_v.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["AlphaBeta"]


@dataclass
class AlphaBeta:
    """Position and velocity of a point (3,) from noisy position fixes (module docstring)."""

    alpha: float = 0.5
    x: np.ndarray | None = None
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t: float = 0.0

    @property
    def beta(self) -> float:
        return self.alpha ** 2 / (2.0 - self.alpha)

    def velocity_noise(self, sigma_z: float, T: float) -> float:
        """Kalata's steady-state velocity noise σ_v of fixes with noise ``sigma_z`` every ``T`` [s]."""
        a, b = self.alpha, self.beta
        return sigma_z * float(np.sqrt(2.0 * b * b / (a * (4.0 - 2.0 * a - b)))) / T

    def reset(self, t: float, z: np.ndarray) -> None:
        """Starts a new track at the fix ``z`` (time ``t``), at rest."""
        self.x, self.v, self.t = np.asarray(z, float).copy(), np.zeros_like(np.asarray(z, float)), t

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
