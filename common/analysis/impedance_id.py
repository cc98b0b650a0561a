"""Apparent impedance of a station, identified from its logged signals (least squares).

A station that enforces ``M e'' + D e' + K e = F`` (master (4.5): e = x_m,
F = F_h - k_f F_e^d; slave (4.10): e = x~ = x_s - k_p x_m^d, F = -F_e) is identified
from the ``/arm`` records of a run by regressing F on (e'', e', e) over every tick and
axis::

    e_k   = x_k - x_r,k        e'_k = x'_k - x_r,k'
    e''_k = (x'_{k+1} - x'_k) / T_s - x_r,k''

The forward difference is the acceleration the tick held over its period: the MPSMC
computes one nominal control per tick from the state at its start (zero-order hold),
so a controller that enforces the impedance makes exactly this relation hold; a
central difference would smear it over two ticks. F is what the tick gave the
controller as external plus virtual force (``f_ext + f_virtual``, the measured force).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["ApparentImpedance", "identify_impedance"]


@dataclass(frozen=True)
class ApparentImpedance:
    """Least-squares estimate of (M, D, K) [kg, Ns/m, N/m] and its fit.

    Attributes:
        M: apparent mass [kg].
        D: apparent damping [Ns/m].
        K: apparent stiffness [N/m].
        residual_rms: RMS of F - (M e'' + D e' + K e) [N].
        force_rms: RMS of F over the samples [N] (the scale of the residual).
        samples: number of (tick, axis) samples used.
    """

    M: float
    D: float
    K: float
    residual_rms: float
    force_rms: float
    samples: int

    def errors(self, M: float, D: float, K: float) -> dict[str, float]:
        """Relative errors |est - want| / want (absolute where want is 0) of M, D, K."""
        out = {}
        for name, est, want in (("M", self.M, M), ("D", self.D, D), ("K", self.K, K)):
            out[name] = abs(est - want) / abs(want) if want else abs(est)
        return out


def identify_impedance(runs: Sequence[Mapping[str, np.ndarray]], dt: float, *, skip: float = 0.2) -> ApparentImpedance:
    """Identifies (M, D, K) from the ``/arm`` columns of one or more runs.

    Args:
        runs: ``/arm`` columns of each run (``t``, ``x``, ``xd``, ``x_r``, ``xd_r``,
            ``xdd_r``, ``f_ext``, ``f_virtual``; vectors (N, 3)).
        dt: control period T_s [s].
        skip: seconds left out at the start of each run (controller start-up) [s].

    Returns:
        The estimate.
    """
    rows, rhs = [], []
    for c in runs:
        keep = np.asarray(c["t"])[:-1] >= skip
        e = (c["x"] - c["x_r"])[:-1][keep]
        ed = (c["xd"] - c["xd_r"])[:-1][keep]
        edd = ((c["xd"][1:] - c["xd"][:-1]) / dt - c["xdd_r"][:-1])[keep]
        F = (c["f_ext"] + c["f_virtual"])[:-1][keep]
        rows.append(np.stack([edd.ravel(), ed.ravel(), e.ravel()], axis=1))
        rhs.append(F.ravel())
    X = np.concatenate(rows)
    y = np.concatenate(rhs)
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = y - X @ theta
    return ApparentImpedance(float(theta[0]), float(theta[1]), float(theta[2]),
                             float(np.sqrt(np.mean(res ** 2))), float(np.sqrt(np.mean(y ** 2))), int(y.size))
