"""Master-to-slave position mapping: scaling and the bubble technique (Sec. 2.5.1-2.5.2).

Position scaling: ``x_d = k_p x_m`` (x2 in the preliminary experiment of Sec. 2.5.1).

Bubble (Sec. 2.5.2, after [48]): per master axis a threshold r_i. Inside it the slave
is position-controlled, outside it the excess is a velocity reference growing with
the distance::

    x_d,i = o_i + k_p clip(x_m,i, −r_i, r_i),       ȯ_i = k_v (x_m,i − clip(x_m,i, −r_i, r_i))

so the reference is continuous across the threshold and the whole slave workspace is
reached by drifting the origin o in rate mode. ``r_i = inf`` is plain scaling.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BubbleMapping"]


class BubbleMapping:
    """Scaling k_p with a per-axis bubble of radius r [m] and rate gain k_v [1/s].

    Args:
        scale: k_p.
        radius: r per axis, (dof,) [m] (inf: no bubble on that axis).
        rate_gain: k_v [1/s] (velocity of the origin per metre outside the bubble).
    """

    def __init__(self, scale: float, radius: np.ndarray, rate_gain: float) -> None:
        self.scale = float(scale)
        self.radius = np.asarray(radius, dtype=float)
        self.rate_gain = float(rate_gain)
        self.origin = np.zeros_like(self.radius)

    def __repr__(self) -> str:
        return f"BubbleMapping(k_p={self.scale:g}, r={self.radius.tolist()}, k_v={self.rate_gain:g})"

    def __call__(self, x_m: np.ndarray, v_m: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Maps one (delayed) master sample; advances the origin over ``dt`` [s].

        Returns:
            ``(x_d, v_d)``: desired slave displacement [m] and velocity [m/s] (dof,).
        """
        r = self.radius
        inside = np.abs(x_m) <= r
        clipped = np.clip(x_m, -r, r)
        rate = self.rate_gain * (x_m - clipped)
        x_d = self.origin + self.scale * clipped
        v_d = np.where(inside, self.scale * v_m, 0.0) + rate
        self.origin = self.origin + rate * dt
        return x_d, v_d
