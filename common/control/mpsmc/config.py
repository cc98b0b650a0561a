"""Typed, validated configuration of the MPSMC controller.

One frozen dataclass; every field has a comment and is checked at construction, so a
bad value fails before anything runs with :class:`~teleop.common.errors.ConfigError`
naming the key. :data:`VARIANTS` holds the comparison variants of thesis Sec. 3.7 as
named overrides (a registry keyed by the name written in a scenario).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
from teleop.common.errors import ConfigError

__all__ = ["VARIANTS", "MPSMCConfig"]

MANIFOLDS = ("joint", "task")
KERNELS = ("numpy", "native")
HIERARCHIES = ("cascade", "daqp")
SMC_LAWS = ("unit_vector", "elementwise")


def _gain(value: float | Sequence[float], key: str) -> float | tuple[float, ...]:
    a = np.atleast_1d(np.asarray(value, dtype=float))
    if a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ConfigError(key, f"must be finite and >= 0 (scalar or per joint), got {value!r}")
    return float(a[0]) if np.ndim(value) == 0 else tuple(float(x) for x in a)


@dataclass(frozen=True)
class MPSMCConfig:
    """Configuration of :class:`~teleop.common.control.mpsmc.controller.MPSMC`.

    Attributes:
        dt: control period T_s [s] (Sec. 3.7: 4 ms).
        sliding: apply the sliding-mode correction v_smc; ``False`` is the standard
            impedance control of Sec. 3.2 (v = v_0, inverse dynamics (3.2) only).
        manifold: ``"joint"``: Σ_q = q̇ - q̇_0 (3.46)/(4.3), integral by construction and
            sensitive in all of R^n (the stations' choice); ``"task"``: task-space
            manifolds projected with (3.61)-(3.62) (the form of Sec. 3.7's comparison).
        ism: integral sliding mode (Sec. 3.4) on the impedance manifold: it starts
            at zero (3.35). ``False``: σ of (3.12), with a reaching phase. The
            lower-priority manifolds always use the full integral form (3.33), as
            Sec. 3.5 requires. Task manifold only.
        null_space_sliding: project the lower-priority manifolds into the null space
            of the higher ones (3.61)-(3.62); ``False`` keeps only J_0⁺ Σ_0. Task
            manifold only.
        adaptation: manifold adaptation (3.69)-(3.71) of the impedance manifold:
            subtract the integral of its QP residual, so that a constraint-induced
            departure from the nominal dynamics is not fought by the sliding mode
            (with ``ism`` this is the full ISM (3.33); without, σ - ∫σ̇_nom). Task
            manifold only (the lower manifolds always have it, see ``ism``).
        smc_law: ``"unit_vector"`` (3.55) with (3.80), or ``"elementwise"`` (4.4).
        k1: super-twisting proportional gain, scalar or per joint (Sec. 3.7: 15).
        k2: super-twisting integral gain, scalar or per joint (Sec. 3.7: 50).
        unit_eps: ε of the smoothed unit vector (3.80) [rad/s] (Sec. 3.7: 1e-3).
        delay_steps: known actuation delay d in periods (Sec. 3.7.4: 2); 0 for none.
        predict_delay: use the d-step prediction (3.72)-(3.77); needs delay_steps > 0.
        clip_torque: clip the final torque to the torque limits (and the model's
            effort limits); the requested value is always reported.
        qp_solver: backend name of :func:`~teleop.common.control.hqp.solve_hierarchy`.
        qp_regularization: Tikhonov term ε ||v_0||² of every QP level. The levels'
            Hessians are singular (an m-row task on n joints); PIQP then needs ε of
            about 1e-7 or more to pick the least-norm optimum reliably (measured: with
            1e-8 a feasible level came back "dual infeasible"); 1e-6 biases v_0 by
            ~ε/σ_min², far below the sliding-mode tolerance.
        relax_infeasible: when the first level is infeasible, retry with the
            relaxable limits (joint range, regions) slack-relaxed (2.2c) before
            falling back.
        fallback_damping: joint damping of the safe command [N m s/rad], scalar or
            per joint (see :meth:`MPSMC.safe_command`).
        pinv_rcond: relative singular-value cut-off of the manifold pseudo-inverses.
        closed_form_fast_path: first compute the hierarchy in closed form (3.64) and
            keep it when it satisfies every limit row (then it is the cascade's optimum,
            Sec. 3.6.1); run the QP cascade only when a limit would be violated.
        lower_task_damping: λ of a damped-least-squares term λ² ||v_0||² added to every
            lower-priority level [1] (0: none). Near a singularity of a
            lower-priority task (e.g. the conflicting Task 2 of Sec. 3.7 when links 1-2
            align) its undamped least-squares solution grows as 1/σ_min; the damping
            bounds it by ~1/(2λ) and leaves the impedance level exact.
        kernel: ``"numpy"`` (default; the reference path, bit-for-bit the lockstep
            golden results) or ``"native"``: the closed-form tick fused in one compiled
            call (:mod:`~teleop.common.control.mpsmc.native`), equal to the numpy path to
            rounding (not bit-for-bit). Joint manifold only; the QP cascade, when a
            limit row fails, stays numpy's (with ``hierarchy = "daqp"`` such a tick stays
            in the kernel: it fills the lifted hierarchy, DAQP solves it).
        hierarchy: how a tick that needs the QP solves (3.65)-(3.67): ``"cascade"``
            (default; one ``qp_solver`` QP per level, :func:`~teleop.common.control.hqp.solve_hierarchy`,
            the golden results) or ``"daqp"``: the whole hierarchy in one call of DAQP's
            lexicographic active-set solver (:mod:`~teleop.common.control.lexqp`; DAQP's
            own small regularisation in place of ``qp_regularization``, no multipliers;
            needs the ``daqp`` package).
    """

    dt: float = 0.004
    sliding: bool = True
    manifold: str = "joint"
    ism: bool = True
    null_space_sliding: bool = True
    adaptation: bool = True
    smc_law: str = "unit_vector"
    k1: float | tuple[float, ...] = 15.0
    k2: float | tuple[float, ...] = 50.0
    unit_eps: float = 1e-3
    delay_steps: int = 0
    predict_delay: bool = False
    clip_torque: bool = True
    qp_solver: str = "piqp"
    qp_regularization: float = 1e-6
    relax_infeasible: bool = True
    fallback_damping: float | tuple[float, ...] = 5.0
    pinv_rcond: float = 1e-6
    lower_task_damping: float = 0.1
    closed_form_fast_path: bool = True
    kernel: str = "numpy"
    hierarchy: str = "cascade"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool" and not isinstance(v, bool | np.bool_):
                raise ConfigError(f.name, f"must be a bool, got {v!r}")
        if not (isinstance(self.dt, int | float) and np.isfinite(self.dt) and self.dt > 0):
            raise ConfigError("dt", f"must be finite and > 0 [s], got {self.dt!r}")
        if self.manifold not in MANIFOLDS:
            raise ConfigError("manifold", f"unknown manifold {self.manifold!r}; known: {MANIFOLDS}")
        if self.kernel not in KERNELS:
            raise ConfigError("kernel", f"unknown kernel {self.kernel!r}; known: {KERNELS}")
        if self.hierarchy not in HIERARCHIES:
            raise ConfigError("hierarchy", f"unknown hierarchy solver {self.hierarchy!r}; known: {HIERARCHIES}")
        if self.smc_law not in SMC_LAWS:
            raise ConfigError("smc_law", f"unknown law {self.smc_law!r}; known: {SMC_LAWS}")
        if self.manifold == "joint":
            for key in ("ism", "null_space_sliding", "adaptation"):
                if not getattr(self, key):
                    raise ConfigError(
                        key,
                        "the joint manifold (3.46) is integral, adapted and covers all of R^n by "
                        "construction; use manifold='task' to switch this off",
                    )
        object.__setattr__(self, "k1", _gain(self.k1, "k1"))
        object.__setattr__(self, "k2", _gain(self.k2, "k2"))
        object.__setattr__(self, "fallback_damping", _gain(self.fallback_damping, "fallback_damping"))
        if not (np.isfinite(self.unit_eps) and self.unit_eps > 0):
            raise ConfigError("unit_eps", f"must be finite and > 0, got {self.unit_eps!r}")
        if not isinstance(self.delay_steps, int | np.integer) or isinstance(self.delay_steps, bool) or self.delay_steps < 0:
            raise ConfigError("delay_steps", f"must be an integer >= 0, got {self.delay_steps!r}")
        if self.predict_delay and self.delay_steps == 0:
            raise ConfigError("predict_delay", "needs delay_steps > 0")
        if not isinstance(self.qp_solver, str) or not self.qp_solver:
            raise ConfigError("qp_solver", f"must be a backend name, got {self.qp_solver!r}")
        if not (np.isfinite(self.qp_regularization) and self.qp_regularization >= 0):
            raise ConfigError("qp_regularization", f"must be finite and >= 0, got {self.qp_regularization!r}")
        if not (np.isfinite(self.lower_task_damping) and self.lower_task_damping >= 0):
            raise ConfigError("lower_task_damping", f"must be finite and >= 0, got {self.lower_task_damping!r}")
        if not (np.isfinite(self.pinv_rcond) and 0 < self.pinv_rcond < 1):
            raise ConfigError("pinv_rcond", f"must be in (0, 1), got {self.pinv_rcond!r}")

    def with_variant(self, name: str) -> MPSMCConfig:
        """Copy with the overrides of a named comparison variant (see :data:`VARIANTS`).

        Raises:
            ConfigError: unknown variant name (the message lists the known ones).
        """
        if name not in VARIANTS:
            raise ConfigError("variant", f"unknown variant {name!r}; known: {sorted(VARIANTS)}")
        return replace(self, **VARIANTS[name])


#: The comparison variants of Sec. 3.7.1, as overrides of a task-manifold config.
VARIANTS: dict[str, dict[str, object]] = {
    "impedance": {"sliding": False, "manifold": "task"},
    "mpsmc-no-ism": {"sliding": True, "manifold": "task", "ism": False, "null_space_sliding": True},
    "mpsmc-no-null-space": {"sliding": True, "manifold": "task", "ism": True, "null_space_sliding": False},
    "mpsmc": {"sliding": True, "manifold": "task", "ism": True, "null_space_sliding": True},
    "mpsmc-joint": {"sliding": True, "manifold": "joint", "ism": True, "null_space_sliding": True, "adaptation": True},
}
