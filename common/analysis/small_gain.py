"""Transparency and small-gain stability of the two-stage teleoperator (thesis Sec. 2.4.1).

The 1-DoF two-port of (2.19)-(2.22): master ``Z_m = M_m s + D_m`` (2.21a), slave
``Z_s = M_s s`` (2.21b) with M_s = 2Q, coupler ``C = D_s + K_s / s`` (2.21c) with
D_s = 2Q K_D, K_s = 2Q K_P (2.14). With the position scaling k_p and force scaling k_f
of the stations, the coupler seen at the master is ``k_p k_f C`` (the slave tracks
k_p x_m and the master renders k_f F_v).

Transparency: the transmitted impedance (2.24) ``Z_th = Z_m + C Z_e / (Z_e + Z_s + C)``
tends to ``Z_m + C`` on a rigid fixture (2.25a) and to ``Z_m`` in free motion (2.25b).

Stability with delay τ each way: loop (2.27)
``L = C Z_e e^{−2τs} / ((Z_h + Z_m)(Z_e + Z_s + C))``; every factor of the denominator is
passive, so the small-gain theorem gives the delay-independent condition (2.28)
``|C Z_e| < |Z_h + Z_m| |Z_e + Z_s + C|`` ∀ω, which for a rigid fixture is (2.29)
``|C| < |Z_h + Z_m|``, expanded as (2.30)
``D² + K²/ω² < (D_m + D_h)² + ((M_m + M_h) ω − K_h/ω)²`` — hence K < K_h at low frequency
(2.31) and the rule of thumb D ≪ D_m + D_h (2.32). The operator is
``Z_h = M_h s + D_h + K_h / s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop.common.errors import AnalysisError

__all__ = ["TeleoperatorModel", "small_gain_margin", "transmitted_impedance"]


@dataclass(frozen=True)
class TeleoperatorModel:
    """The impedances of Sec. 2.4.1 (SI units), scalings included.

    Attributes:
        Mm, Dm: master (2.4).
        Ms, Ds, Ks: slave/coupler from (2.14) (Ms = 2Q, Ds = 2Q K_D, Ks = 2Q K_P).
        Mh, Dh, Kh: the operator's hand (2.27).
        kp, kf: position and force scaling (the coupler seen at the master is kp kf C).
    """

    Mm: float
    Dm: float
    Ms: float
    Ds: float
    Ks: float
    Mh: float = 0.0
    Dh: float = 0.0
    Kh: float = 0.0
    kp: float = 1.0
    kf: float = 1.0

    def __post_init__(self) -> None:
        for name in ("Mm", "Dm", "Ms", "Ds", "Ks", "Mh", "Dh", "Kh", "kp", "kf"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise AnalysisError(name, f"must be finite and >= 0, got {v!r}")
        if self.Ms <= 0:
            raise AnalysisError("Ms", "must be > 0 (M_s = 2Q, Q > 0)")

    @classmethod
    def from_scenario(cls, sc: object) -> TeleoperatorModel:
        """From a scenario's ``[impedance]`` and ``[master.operator]`` tables."""
        imp, op = sc.impedance, sc.master.operator  # type: ignore[attr-defined]
        return cls(imp.Mm, imp.Dm, imp.Ms, imp.Ds, imp.Ks, op.mass, op.damping, op.stiffness, imp.kp, imp.kf)

    def Zm(self, s: np.ndarray) -> np.ndarray:
        return self.Mm * s + self.Dm

    def Zs(self, s: np.ndarray) -> np.ndarray:
        return self.Ms * s

    def C(self, s: np.ndarray) -> np.ndarray:
        """Coupler (2.21c) as seen at the master, k_p k_f (D_s + K_s / s)."""
        return self.kp * self.kf * (self.Ds + self.Ks / s)

    def Zh(self, s: np.ndarray) -> np.ndarray:
        return self.Mh * s + self.Dh + self.Kh / s


def transmitted_impedance(model: TeleoperatorModel, omega: np.ndarray, Ze: np.ndarray | float) -> np.ndarray:
    """Z_th(jω) of (2.24) for an environment impedance Z_e(jω) (``np.inf``: rigid, (2.25a))."""
    s = 1j * np.asarray(omega, dtype=float)
    C = model.C(s)
    if np.isscalar(Ze) and np.isinf(Ze):
        return model.Zm(s) + C
    Ze = np.asarray(Ze)
    return model.Zm(s) + C * Ze / (Ze + model.Zs(s) + C)


@dataclass(frozen=True)
class SmallGainResult:
    """(2.28)/(2.29) over a frequency grid.

    Attributes:
        satisfied: the condition holds at every ω of the grid.
        margin: min over ω of |Z_h + Z_m| / |C| (rigid) or of the ratio of (2.28) (> 1: holds).
        omega_worst: where the margin is smallest [rad/s].
        low_frequency: (2.31) K < K_h (the ω → 0 limit of (2.30)).
        damping_rule: (2.32) D_s < D_m + D_h (the ω → ∞ limit).
    """

    satisfied: bool
    margin: float
    omega_worst: float
    low_frequency: bool
    damping_rule: bool


def small_gain_margin(model: TeleoperatorModel, Ze: object = np.inf,
                      omega: np.ndarray | None = None) -> SmallGainResult:
    """The small-gain condition (2.28) (or (2.29) for ``Ze = inf``) over ω.

    Args:
        model: the teleoperator.
        Ze: ``np.inf`` (rigid fixture) or a callable ``s -> Z_e(s)``.
        omega: frequency grid [rad/s] (default 1e-2..1e4, log-spaced).
    """
    w = np.logspace(-2, 4, 2000) if omega is None else np.asarray(omega, dtype=float)
    s = 1j * w
    C = model.C(s)
    rhs = np.abs(model.Zh(s) + model.Zm(s))
    if isinstance(Ze, float) and np.isinf(Ze):
        ratio = rhs / np.abs(C)
    else:
        Z = np.asarray(Ze(s))  # type: ignore[operator]
        ratio = rhs * np.abs(Z + model.Zs(s) + C) / np.maximum(np.abs(C * Z), 1e-300)
    i = int(np.argmin(ratio))
    g = model.kp * model.kf
    return SmallGainResult(bool(np.all(ratio > 1.0)), float(ratio[i]), float(w[i]),
                           bool(g * model.Ks < model.Kh), bool(g * model.Ds < model.Dm + model.Dh))
