"""QP backends for the hierarchical solver, in a registry keyed by name.

Every backend solves one dense convex QP in the form

    minimise    ½ zᵀ P z + cᵀ z
    subject to  E z = e
                l <= F z <= u        (entries of l may be -inf, of u +inf)

and returns the multipliers with the sign convention of the hierarchy
(:mod:`teleop.common.control.hqp`): stationarity ``P z + c + Eᵀ y + Fᵀ (z_u − z_l) = 0``
with ``z_u, z_l >= 0``.

Backends:
    * ``"piqp"``: PIQP's dense interface called directly (native two-sided rows,
      no conversion layer); the default.
    * ``"qpsolvers/<name>"`` for every solver qpsolvers finds installed, and the bare
      ``<name>`` when no native backend owns it: the two-sided rows are stacked as
      ``[F; −F] z <= [u; −l]`` and handed to :func:`qpsolvers.solve_problem`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from teleop.common.errors import QPError

__all__ = ["QPOutput", "available_solvers", "get_backend"]


@dataclass
class QPOutput:
    """Raw result of one QP.

    Attributes:
        status: ``"optimal"``, ``"infeasible"`` or ``"failed"``.
        detail: backend status text (for logs and errors).
        z: primal solution, shape (N,), or None.
        y: equality multipliers, shape (m_E,).
        zu: upper-bound multipliers of the F rows, shape (m_F,), >= 0.
        zl: lower-bound multipliers of the F rows, shape (m_F,), >= 0.
        iterations: solver iterations (-1 if unknown).
    """

    status: str
    detail: str
    z: np.ndarray | None
    y: np.ndarray
    zu: np.ndarray
    zl: np.ndarray
    iterations: int = -1


Backend = Callable[
    [np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], QPOutput
]


def _solve_piqp(
    P: np.ndarray, c: np.ndarray, E: np.ndarray, e: np.ndarray, F: np.ndarray, l: np.ndarray, u: np.ndarray
) -> QPOutput:
    import piqp

    solver = piqp.DenseSolver()
    settings = solver.settings
    settings.verbose = False
    for key, value in PIQP_SETTINGS.items():
        setattr(settings, key, value)
    solver.setup(
        np.asfortranarray(P),
        c,
        np.asfortranarray(E) if E.shape[0] else None,
        e if E.shape[0] else None,
        np.asfortranarray(F) if F.shape[0] else None,
        l if F.shape[0] else None,
        u if F.shape[0] else None,
        None,
        None,
    )
    st = solver.solve()
    res = solver.result
    it = int(res.info.iter)
    if st == piqp.PIQP_SOLVED:
        z = np.array(res.x)
        # a finite sum implies finite entries; the entry-wise test only otherwise
        if math.isfinite(z.sum()) or np.all(np.isfinite(z)):
            return QPOutput(
                "optimal", _status_text(st), z, np.array(res.y), np.array(res.z_u), np.array(res.z_l), it
            )
        return QPOutput("failed", f"{st} with non-finite x", None, _e(), _e(), _e(), it)
    status = "infeasible" if st == piqp.PIQP_PRIMAL_INFEASIBLE else "failed"
    return QPOutput(status, str(st), None, _e(), _e(), _e(), it)


_STATUS_TEXT: dict[object, str] = {}


def _status_text(st: object) -> str:
    """``str(st)`` of a PIQP status, cached (it costs about a microsecond)."""
    text = _STATUS_TEXT.get(st)
    if text is None:
        text = _STATUS_TEXT[st] = str(st)
    return text


def _e() -> np.ndarray:
    return np.zeros(0)


def _qpsolvers_backend(name: str) -> Backend:
    def solve(
        P: np.ndarray,
        c: np.ndarray,
        E: np.ndarray,
        e: np.ndarray,
        F: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
    ) -> QPOutput:
        import qpsolvers

        up = np.flatnonzero(np.isfinite(u))
        lo = np.flatnonzero(np.isfinite(l))
        G = np.vstack([F[up], -F[lo]]) if F.shape[0] else None
        h = np.concatenate([u[up], -l[lo]]) if F.shape[0] else None
        if G is not None and G.shape[0] == 0:
            G = h = None
        problem = qpsolvers.Problem(
            P, c, G, h, E if E.shape[0] else None, e if E.shape[0] else None
        )
        try:
            sol = qpsolvers.solve_problem(problem, solver=name)
        except Exception as exc:  # noqa: BLE001 - a backend crash is a failed level, not an abort
            return QPOutput("failed", f"{type(exc).__name__}: {exc}", None, _e(), _e(), _e())
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            # qpsolvers does not tell infeasible from failed uniformly; ask the solution
            return QPOutput("infeasible" if _looks_infeasible(sol) else "failed", "not found", None, _e(), _e(), _e())
        m = F.shape[0]
        zu, zl = np.zeros(m), np.zeros(m)
        zg = np.zeros(len(up) + len(lo)) if sol.z is None else np.asarray(sol.z)
        zu[up] = zg[: len(up)]
        zl[lo] = zg[len(up) :]
        y = np.zeros(E.shape[0]) if sol.y is None else np.asarray(sol.y)
        return QPOutput("optimal", "found", np.asarray(sol.x, dtype=float), y, zu, zl)

    solve.__name__ = f"qpsolvers_{name}"
    return solve


def _looks_infeasible(sol: object) -> bool:
    extras = getattr(sol, "extras", {}) or {}
    text = " ".join(str(v) for v in extras.values()).lower()
    return "infeas" in text


#: PIQP settings applied to every solve (attribute names of ``piqp.Settings``).
#: PIQP settings applied to every solve (attribute names of ``piqp.Settings``);
#: tolerances are PIQP's defaults (eps_abs 1e-8, eps_rel 1e-9).
PIQP_SETTINGS: dict[str, float | int | bool] = {
    # one thread: a 7-variable QP gains nothing from threads, and on a loaded 2-core
    # machine the default pool turned a 70 us solve into a 3 ms p99
    "num_threads": 1,
    # scale the cost in the Ruiz equilibration too: on levels whose optimum is only
    # pinned by the small regularisation (flat directions bounded by nothing but
    # ε ||x||²) PIQP otherwise often needs 60-250 iterations
    "preconditioner_scale_cost": True,
}

_NATIVE: dict[str, Backend] = {"piqp": _solve_piqp}


def _registry() -> dict[str, Backend]:
    import qpsolvers

    reg: dict[str, Backend] = {}
    try:
        import piqp  # noqa: F401

        reg.update(_NATIVE)
    except ImportError:  # pragma: no cover - piqp is a dependency
        pass
    for name in qpsolvers.available_solvers:
        reg[f"qpsolvers/{name}"] = _qpsolvers_backend(name)
        reg.setdefault(name, reg[f"qpsolvers/{name}"])
    return reg


_REGISTRY: dict[str, Backend] | None = None


def available_solvers() -> list[str]:
    """Names accepted by ``solve_hierarchy(..., solver=name)``, sorted."""
    global _REGISTRY
    if _REGISTRY is None:
        _REGISTRY = _registry()
    return sorted(_REGISTRY)


def get_backend(name: str) -> Backend:
    """Backend registered under ``name``.

    Raises:
        QPError: unknown name; the message lists the available ones.
    """
    available_solvers()
    assert _REGISTRY is not None
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise QPError(
            f"unknown QP solver {name!r}; available solvers: {', '.join(sorted(_REGISTRY))}",
            status="unknown_solver",
        ) from None
