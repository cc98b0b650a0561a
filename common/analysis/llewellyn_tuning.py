"""Optimal impedance tuning of the delayed teleoperator, thesis problem (4.31).

    max_{D_m, M_s, D_s, K_s}  w_0                                   (4.31a)
    s.t.  0 < D_m <= D_m_max                                       (4.31b)
          0 < M_s_min <= M_s                                       (4.31c)
          0 < D_s                                                  (4.31d)
          0 < K_s << K_c,tau      (here: K_s <= margin * K_c,tau)  (4.31e)
          tau = tau_c                                              (4.31f)
          D_s = 2 sqrt(M_s K_s)                                    (4.31g)

w_0 is the closed form (4.26) of :func:`teleop.common.analysis.llewellyn.crossing_frequency`;
(4.31g) is eliminated (``K_s = D_s^2 / (4 M_s)``) and (4.31f) substituted into
K_c,tau, leaving three variables searched in log space by
``scipy.optimize.differential_evolution`` (fixed seed, so deterministic) and
polished with SLSQP.

What the solution looks like (derived here, checked by the tests): w_0 grows with
D_m and falls with M_s, and with (4.31g) it is unimodal in D_s with its peak at
``D_s = 3/4 D_m / (k_p k_f)``. So D_m = D_m_max, M_s = M_s_min, and D_s is either
that peak or, when (4.31e) binds, the largest D_s it allows. This reproduces the
thesis's tunings:

* Sec. 4.6 (D_m_max = 20, M_s_min = 0.2, k_p = k_f = 1, 0.4 s round trip): (4.31e)
  binds; with ``margin = 0.81`` the optimum is D_s = 5.60, K_s = 39.2, tau = tau_c =
  0.0189 s, the thesis's tau to its 3 digits (it reports the rounded D_s = 6, K_s = 40).
  Hence the default margin 0.8.
* Sec. 4.7 (D_m_max = 10, M_s_min = 3): (4.31e) is slack for margin >= 0.3; the
  optimum D_s = 7.5 gives tau_c = 0.3464 s, the thesis's tau (the experiment then
  used D_s = 10, K_s = 8.33 = 10^2 / 12, critically damped but not optimal).
* Fig. 4.1 (D_m_max = 50, M_s_min = 0.5): D_s = 37.5, K_s = 703, w_0 = 64.95 rad/s
  against the reported D_s = 39, K_s = 759, w_0 = 64.87 rad/s: the objective is flat
  there (0.13 % apart), the reported point is a loosely converged optimum. It needs
  (4.31e) slack, i.e. a round trip <= 75 ms at margin 0.8 (the figure's delay is not
  given in the text).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import Bounds, NonlinearConstraint, differential_evolution, minimize
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    StabilityCertificate,
    _check_delay,
    _check_value,
    _critical_filter_constant,
    _critical_stiffness,
    _crossing_frequency,
    certificate,
)
from teleop.common.errors import AnalysisError

__all__ = ["TuningProblem", "TuningResult", "tune", "DEFAULT_MARGIN"]

#: Default factor for the "much less than" of (4.31e): K_s <= margin * K_c,tau.
#: 0.8 reproduces the thesis's Sec. 4.6 tuning (see the module docstring).
DEFAULT_MARGIN = 0.8

#: Search box of the free variables, relative to the bounds (log space).
_DM_RANGE = 1e-3  # D_m in [1e-3, 1] * D_m_max
_MS_RANGE = 1e3  # M_s in [1, 1e3] * M_s_min
_DS_RANGE = 1e-6  # D_s in [1e-6, 1] * D_m_max / (k_p k_f) (w_0 = 0 above)

#: Relative tolerance for calling a bound active.
_ACTIVE_RTOL = 1e-5


@dataclass(frozen=True)
class TuningProblem:
    """Inputs of the tuning problem (4.31).

    Attributes:
        round_trip_delay: worst-case round trip d_rt = d1 + d2 [s], >= 0.
        Dm_max: largest master damping the operator accepts, (4.31b) [N s/m], > 0.
        Ms_min: smallest slave mass the robot's elasticity allows, (4.31c) [kg], > 0.
        kp: position scaling [-], > 0 (given by the task, not optimised).
        kf: force scaling [-], > 0 (given by the task, not optimised).
        Mm: master mass [kg], > 0; does not enter stability (Sec. 4.4.2); None
            means ``Ms_min``, as in the thesis's tunings where M_m = M_s.
        Km: master stiffness [N/m], >= 0; does not enter stability.
        margin: the "<<" of (4.31e) as ``K_s <= margin * K_c,tau`` [-], in (0, 1].
        Ks_min: smallest acceptable slave stiffness (position tracking) [N/m],
            >= 0; an extra bound, not in (4.31); 0 means none.
        seed: seed of the differential evolution (the result is deterministic).

    Raises:
        AnalysisError: naming the first invalid field.
    """

    round_trip_delay: float
    Dm_max: float
    Ms_min: float
    kp: float = 1.0
    kf: float = 1.0
    Mm: float | None = None
    Km: float = 0.0
    margin: float = DEFAULT_MARGIN
    Ks_min: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        checks: list[tuple[str, str, str, bool]] = [
            ("Dm_max", "maximum master damping", "N s/m", False),
            ("Ms_min", "minimum slave mass", "kg", False),
            ("kp", "position scaling k_p", "-", False),
            ("kf", "force scaling k_f", "-", False),
            ("Km", "master stiffness", "N/m", True),
            ("margin", "stiffness margin", "-", False),
            ("Ks_min", "minimum slave stiffness", "N/m", True),
        ]
        object.__setattr__(self, "round_trip_delay", _check_delay(self.round_trip_delay))
        for name, what, unit, allow_zero in checks:
            value = _check_value(name, getattr(self, name), what, unit, allow_zero=allow_zero)
            object.__setattr__(self, name, value)
        if self.margin > 1.0:
            raise AnalysisError(
                "margin", f"stiffness margin must be in (0, 1] (K_s <= margin K_c,tau), got {self.margin}"
            )
        mm = self.Ms_min if self.Mm is None else self.Mm
        object.__setattr__(self, "Mm", _check_value("Mm", mm, "master mass", "kg", allow_zero=False))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise AnalysisError("seed", f"seed must be an integer, got {self.seed!r}")

    @property
    def kpkf(self) -> float:
        """Loop scaling k_p k_f [-]."""
        return self.kp * self.kf


@dataclass(frozen=True)
class TuningResult:
    """Solution of (4.31) with its certificate.

    Attributes:
        params: the tuning; ``tau = tau_c`` (4.31f), ``D_s = 2 sqrt(M_s K_s)`` (4.31g).
        omega_0: the maximised crossing frequency (4.26) [rad/s].
        stiffness_ratio: ``K_s / K_c,tau`` [-] (<= ``problem.margin``).
        active: the inequality constraints that bind at the solution, among
            ``"Dm_max"``, ``"Ms_min"``, ``"stiffness"`` (4.31e), ``"Ks_min"``.
        certificate: :func:`teleop.common.analysis.llewellyn.certificate` of ``params`` at
            the problem's delay (margin 1).
        problem: the inputs.
        nfev: objective evaluations used.
    """

    params: ImpedanceParams
    omega_0: float
    stiffness_ratio: float
    active: tuple[str, ...]
    certificate: StabilityCertificate
    problem: TuningProblem = field(repr=False)
    nfev: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "params": self.params.as_dict(),
            "omega_0": self.omega_0,
            "stiffness_ratio": self.stiffness_ratio,
            "active": list(self.active),
            "nfev": self.nfev,
        }


# z = (log Dm, log Ms, log Ds); arrays of shape (3,) or (3, n) (vectorised DE).


def _unpack(z: NDArray[np.float64]) -> tuple[Any, Any, Any, Any]:
    Dm, Ms, Ds = np.exp(z[0]), np.exp(z[1]), np.exp(z[2])
    return Dm, Ms, Ds, Ds * Ds / (4.0 * Ms)  # (4.31g)


def _stiffness_slack(z: NDArray[np.float64], pb: TuningProblem) -> Any:
    """``1 - K_s / (margin K_c,tau)`` with tau = tau_c (4.31e)-(4.31f); >= 0 feasible."""
    Dm, Ms, Ds, Ks = _unpack(z)
    k = pb.kpkf
    tau = _critical_filter_constant(Dm, Ms, Ds, k)
    return 1.0 - Ks / (pb.margin * _critical_stiffness(Dm, Ds, k, tau, pb.round_trip_delay))


def _bounds(pb: TuningProblem) -> Bounds:
    ds_hi = pb.Dm_max / pb.kpkf
    lo = [math.log(pb.Dm_max * _DM_RANGE), math.log(pb.Ms_min), math.log(ds_hi * _DS_RANGE)]
    hi = [math.log(pb.Dm_max), math.log(pb.Ms_min * _MS_RANGE), math.log(ds_hi)]
    return Bounds(lo, hi)


def _as_constraint(values: Any, z: NDArray[np.float64]) -> NDArray[np.float64]:
    """Shape (1,) for one point, (1, S) for S points (vectorised DE)."""
    v = np.asarray(values, dtype=float)
    return v.reshape(1, -1) if np.ndim(z) == 2 else v.reshape(1)


def _constraints(pb: TuningProblem) -> list[NonlinearConstraint]:
    cons = [NonlinearConstraint(lambda z: _as_constraint(_stiffness_slack(z, pb), z), 0.0, np.inf)]
    if pb.Ks_min > 0.0:
        log_ks_min = math.log(pb.Ks_min)
        cons.append(NonlinearConstraint(
            lambda z: _as_constraint(2.0 * z[2] - z[1] - math.log(4.0) - log_ks_min, z),
            0.0, np.inf,
        ))
    return cons


def _solve(objective: Any, pb: TuningProblem) -> tuple[NDArray[np.float64], int]:
    """Differential evolution (seeded) then SLSQP polish; returns (z, nfev)."""
    bounds = _bounds(pb)
    cons = _constraints(pb)
    de = differential_evolution(
        objective, bounds, constraints=cons, rng=pb.seed, tol=1e-10, atol=0.0,
        maxiter=400, popsize=20, polish=False, init="sobol",
        vectorized=True, updating="deferred",
    )
    z, nfev = np.asarray(de.x, dtype=float), int(de.nfev)

    def scalar(z: NDArray[np.float64]) -> float:
        return float(np.asarray(objective(z)).reshape(()))

    slsqp_cons = [{"type": "ineq", "fun": c.fun} for c in cons]
    pol = minimize(scalar, z, method="SLSQP", bounds=bounds, constraints=slsqp_cons,
                   options={"ftol": 1e-14, "maxiter": 500})
    nfev += int(pol.nfev)
    if pol.success and scalar(pol.x) <= scalar(z) and all(
        float(c.fun(pol.x)[0]) >= -1e-9 for c in cons
    ):
        z = np.asarray(pol.x, dtype=float)
    return z, nfev


def _project_feasible(z: NDArray[np.float64], pb: TuningProblem) -> NDArray[np.float64]:
    """Shrink D_s until (4.31e) holds exactly (the slack is decreasing in D_s)."""
    if _stiffness_slack(z, pb) >= 0.0:
        return z
    lo, hi = z[2] - 1e-3, z[2]
    for _ in range(200):  # bisection on log D_s
        mid = 0.5 * (lo + hi)
        if _stiffness_slack(np.array([z[0], z[1], mid]), pb) >= 0.0:
            lo = mid
        else:
            hi = mid
    return np.array([z[0], z[1], lo])


def _snap_to_bounds(z: NDArray[np.float64], pb: TuningProblem) -> NDArray[np.float64]:
    """Put D_m, M_s exactly on D_m_max, M_s_min when within rounding of them."""
    z = np.array(z, dtype=float)
    if z[0] >= math.log(pb.Dm_max) - 1e-9:
        z[0] = math.log(pb.Dm_max)
    if z[1] <= math.log(pb.Ms_min) + 1e-9:
        z[1] = math.log(pb.Ms_min)
    return z


def _max_feasible_stiffness(pb: TuningProblem) -> float:
    """Largest K_s compatible with (4.31b)-(4.31g) (ignoring Ks_min) [N/m]."""
    free = TuningProblem(
        round_trip_delay=pb.round_trip_delay, Dm_max=pb.Dm_max, Ms_min=pb.Ms_min,
        kp=pb.kp, kf=pb.kf, Mm=pb.Mm, Km=pb.Km, margin=pb.margin, seed=pb.seed,
    )
    z, _ = _solve(lambda z: -(2.0 * z[2] - z[1]), free)
    z = _project_feasible(_snap_to_bounds(z, free), free)
    return float(_unpack(z)[3])


def tune(problem: TuningProblem) -> TuningResult:
    """Solve (4.31): the tuning with the largest w_0 that the bounds allow.

    Args:
        problem: delay, bounds, scalings and margin.

    Returns:
        The tuning, with tau = tau_c and its stability certificate.

    Raises:
        AnalysisError: ``"Ks_min"`` when no tuning reaches the requested minimum
            slave stiffness under (4.31e) (the message gives the largest feasible one).
            Without ``Ks_min`` the problem is always feasible (small D_s satisfies
            (4.31e)).
    """
    pb = problem
    if pb.Ks_min > 0.0:
        ks_max = _max_feasible_stiffness(pb)
        if pb.Ks_min > ks_max * (1.0 + 1e-6):
            raise AnalysisError(
                "Ks_min",
                f"infeasible: K_s <= {pb.margin:g} K_c,tau (4.31e) with D_m <= {pb.Dm_max:g}, "
                f"M_s >= {pb.Ms_min:g}, D_s = 2 sqrt(M_s K_s) and a {pb.round_trip_delay:g} s "
                f"round trip allows at most K_s = {ks_max:.6g} N/m, below Ks_min = "
                f"{pb.Ks_min:g} N/m; lower Ks_min, raise Dm_max or margin, or shorten the delay",
            )
    k = pb.kpkf
    w_ref = pb.Dm_max / (k * pb.Ms_min)  # scale of w_0 (w_0 = O(D_m / (k M_s)))

    def objective(z: NDArray[np.float64]) -> Any:
        Dm, Ms, Ds, Ks = _unpack(z)
        return -_crossing_frequency(Dm, Ms, Ds, Ks, k) / w_ref

    z, nfev = _solve(objective, pb)
    z = _snap_to_bounds(z, pb)
    z = _project_feasible(z, pb)
    Dm, Ms, Ds, Ks = (float(v) for v in _unpack(z))
    # exp(log(x)) may differ from x in the last bit: report the bounds exactly.
    Dm = pb.Dm_max if abs(Dm / pb.Dm_max - 1.0) < 1e-12 else Dm
    Ms = pb.Ms_min if abs(Ms / pb.Ms_min - 1.0) < 1e-12 else Ms
    Ks = Ds * Ds / (4.0 * Ms)
    if pb.Ks_min > 0.0 and Ks < pb.Ks_min:  # rounding at an active Ks_min
        Ks = pb.Ks_min
        Ds = 2.0 * math.sqrt(Ms * Ks)
    tau = float(_critical_filter_constant(Dm, Ms, Ds, k))  # (4.31f)
    params = ImpedanceParams(Mm=float(pb.Mm), Dm=Dm, Km=pb.Km, Ms=Ms, Ds=Ds, Ks=Ks,
                             kp=pb.kp, kf=pb.kf, tau=tau)
    cert = certificate(params, pb.round_trip_delay)
    ratio = cert.stiffness_ratio
    active = []
    if Dm >= pb.Dm_max * (1.0 - _ACTIVE_RTOL):
        active.append("Dm_max")
    if Ms <= pb.Ms_min * (1.0 + _ACTIVE_RTOL):
        active.append("Ms_min")
    if ratio >= pb.margin * (1.0 - _ACTIVE_RTOL):
        active.append("stiffness")
    if pb.Ks_min > 0.0 and Ks <= pb.Ks_min * (1.0 + _ACTIVE_RTOL):
        active.append("Ks_min")
    return TuningResult(
        params=params,
        omega_0=float(_crossing_frequency(Dm, Ms, Ds, Ks, k)),
        stiffness_ratio=ratio,
        active=tuple(active),
        certificate=cert,
        problem=pb,
        nfev=nfev,
    )
