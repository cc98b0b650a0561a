"""The hierarchy of QPs in one call of DAQP's lexicographic active-set solver.

An alternative to the cascade of :func:`~teleop.common.control.hqp.solve_hierarchy`
for the same :class:`~teleop.common.control.hqp.Level` lists (thesis (2.2)-(2.3),
(3.65)-(3.67)): DAQP (Arnström, Bemporad and Axehill's dual active-set solver for small
dense QPs, in its hierarchical mode ``daqp_hiqp``) minimises
the violation of prioritised soft constraint levels one after the other in a single
active-set run, fixing each level's optimal slack before the next (the freezing of
(2.3c)), and returns the least-norm point of the last level's optimal set.

DAQP measures a soft row's violation on the row normalised to unit norm, so an
objective ``weight ||A x − b||²`` handed to it as soft rows ``A x = b`` would be
weighted by ``1/||a_i||²`` row by row. The objectives and soft inequalities are
therefore lifted into auxiliary variables whose own rows are unit rows:

    z = [x; r_0; s_0; r_1; s_1; ...]
    hard:     C x = d,  G x <= h                       constraints of level 0   (2.2b)
              √w_i A_i x − r_k,i = √w_i b_i            objectives of level k    (2.2a)
              G_s x − s_k <= h_s                       soft rows of level k     (2.2c)
    level k:  r_k = 0,  s_k = 0   (soft, minimised:  ||r_k||² + ||s_k||²)

The hard block is always feasible in (r, s). Level k's minimal violation is
``Σ w_i ||A_i x − b_i||² + ||max(0, G_s x − h_s)||²``, the cascade's level cost, and
DAQP holds it for the lower levels (the objectives at their optimal values (2.10),
the soft rows at their optimal slack). What is not the cascade's:

* the small Tikhonov term of every level is DAQP's: a soft level minimises
  ``ρ ||z||² + ||w||²`` (``rho_soft`` ρ = 1e-7, on the lifted z) where the cascade adds
  ``ε ||x||²`` (the MPSMC's ε = 1e-6), and the point returned is the least-norm one of
  the last level's optimal set. On the MPSMC's QP ticks the two agree to ~1e-6 relative
  at p50, within 1e-4 on at least 95 % of the ticks of the 4-DoF arm
  (``tests/test_lexqp.py``). Where they differ more there, the cascade holds an
  inequality whose multiplier only its ε term made positive: it keeps a torque row
  active that the lower levels did not need, and DAQP's lower-level cost is lower
  (426.9 against 725.5 on one tick). ``benchmarks/bench_lexqp.py`` counts where the two
  differ (on the Panda with tight torque limits, 414 of 1500 hierarchies, DAQP
  lexicographically better on 412).
* no multipliers: ``LevelResult.duals`` is empty (DAQP's hierarchical mode returns
  the slacks, not the levels' multipliers). The force rendering of chapter 2 needs
  the cascade's (2.17).
* one x: every ``LevelResult.x`` is the final solution (the cascade keeps each
  level's own).
* hard constraints on the first level only (every constraint the MPSMC builds is
  there); a constraint on a lower level is a :class:`QPError`.

Statuses: DAQP's exit 1 / 2 (optimal / soft-optimal), checked (:meth:`LexicographicHQP.run`:
z finite, the hard rows held): every level ``"optimal"``;
-1 (the hard rows are infeasible): level 0 ``"infeasible"``, the rest ``"skipped"``,
``x`` None, as the cascade reports it. Any other exit (iteration limit, a level DAQP
could not solve, an optimal exit that fails the check): the hierarchy is handed to :func:`solve_hierarchy`, and the result
says so in level 0's ``detail`` (counted in :attr:`LexicographicHQP.handed_over`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
from teleop.common.control.hqp import (
    Equality,
    HierarchyResult,
    Inequality,
    Level,
    LevelResult,
    solve_hierarchy,
)
from teleop.common.errors import QPError

__all__ = ["LexicographicHQP", "LiftedLayout", "available", "solve_lexicographic"]

_INF = 1e30  # DAQP's infinity (DAQP_INF)
_EQ = 5  # DAQP sense: equality (DAQP_ACTIVE + DAQP_IMMUTABLE)
_EMPTY = np.zeros(0)
_add_reduce = np.add.reduce
#: the flag :meth:`LexicographicHQP.run` reports for an optimal exit whose z is not
#: finite or breaks a hard row (not one of DAQP's exit flags)
UNVERIFIED = -100
#: relative violation of a hard row that still counts as held (the cascade's freeze_tol)
CHECK_TOL = 1e-7
#: structures whose arrays a solver keeps (a controller sees one or a few)
_MAX_LAYOUTS = 16


def _holds(lay: LiftedLayout, z: np.ndarray) -> bool:
    """z finite, and the first level's equalities and inequalities held to CHECK_TOL of
    their terms' size (``|G| |x| + |h|``, the scale of the rounding of ``G x − h``)."""
    if not math.isfinite(float(_add_reduce(z))):
        return False
    m = lay.m_eq + lay.m_in
    if not m:
        return True
    x = z[: lay.n]
    G, h = lay.A[:m, : lay.n], lay.bu[:m]
    r = G @ x - h
    if lay.m_eq:
        r[: lay.m_eq] = np.abs(r[: lay.m_eq])
    if r.max() <= 0.0:
        return True
    return bool((r <= CHECK_TOL * (np.abs(G) @ np.abs(x) + np.abs(h))).all())


def available() -> bool:
    """Whether the ``daqp`` package imports."""
    try:
        import daqp  # noqa: F401
    except ImportError:
        return False
    return True


class LiftedLayout:
    """The lifted problem's arrays for one structure, allocated once.

    Rows: hard equalities, hard inequalities, then per level its objective rows and
    soft rows (the hard block), then per level its unit rows (one DAQP level each).
    Only the x columns of the hard block and its bounds change from call to call
    (written here by :meth:`LexicographicHQP.solve`, or by the compiled MPSMC tick).

    Args:
        n: number of decision variables x.
        m_eq, m_in: rows of the first level's hard equalities and inequalities.
        sizes: per level, (objective rows, soft rows).
    """

    def __init__(self, n: int, m_eq: int, m_in: int, sizes: tuple[tuple[int, int], ...]) -> None:
        self.n, self.m_eq, self.m_in, self.sizes = n, m_eq, m_in, sizes
        m_lift = sum(a + b for a, b in sizes)
        self.N = N = n + m_lift
        self.m_hard = m_hard = m_eq + m_in + m_lift
        m = m_hard + m_lift
        self.A = np.zeros((m, N))
        self.bu = np.zeros(m)
        self.bl = np.zeros(m)
        self.sense = np.zeros(m, dtype=np.intc)
        self.sense[:m_eq] = _EQ
        self.bl[m_eq : m_eq + m_in] = -_INF
        bp = [m_hard]
        row, col = m_eq + m_in, n
        for a, b in sizes:
            ia = np.arange(a)
            self.A[row + ia, col + ia] = -1.0  # √w A x − r = √w b
            self.sense[row : row + a] = _EQ
            ib = np.arange(b)
            self.A[row + a + ib, col + a + ib] = -1.0  # G_s x − s <= h_s
            self.bl[row + a : row + a + b] = -_INF
            row, col = row + a + b, col + a + b
        col = n
        for a, b in sizes:
            k = np.arange(a + b)
            self.A[m_hard + (col - n) + k, col + k] = 1.0  # r = 0, s = 0 (soft at this level)
            self.sense[m_hard + col - n : m_hard + col - n + a + b] = _EQ
            col += a + b
            bp.append(m_hard + col - n)
        self.break_points = np.array(bp, dtype=np.intc)


class LexicographicHQP:
    """Solves hierarchies of :class:`Level` with DAQP, reusing its arrays per structure.

    Args:
        primal_tol: DAQP's primal feasibility tolerance (on unit-normed rows).
        rho_soft: DAQP's soft-constraint weight (its default is 1e-6). It sets how far a
            rounding change of the rows moves x: a 1e-15 relative change of the objective
            rows of the 7-DoF arm's QP ticks moved x by up to 5e-9 relative at 1e-6, 2e-10
            at 1e-7, 2e-9 at 1e-8; below that DAQP began to fail levels (4 of 191 at
            1e-9, 44 at 1e-10).
    """

    def __init__(self, primal_tol: float = 1e-9, rho_soft: float = 1e-7) -> None:
        if not available():
            raise QPError("the lexicographic hierarchy needs the daqp package (pip install daqp)", status="unknown_solver")
        import daqp

        self._solve = daqp.solve
        self.primal_tol = float(primal_tol)
        self.rho_soft = float(rho_soft)
        self._layouts: dict[tuple, LiftedLayout] = {}
        #: hierarchies DAQP did not finish, solved by the cascade instead
        self.handed_over = 0

    def solve(self, levels: Sequence[Level], n: int) -> HierarchyResult:
        """The hierarchy's solution (module docstring for what differs from the cascade).

        Raises:
            QPError: malformed input (types, column counts, a hard constraint below
                the first level, an empty hierarchy).
        """
        t0 = time.perf_counter()
        if not levels:
            raise QPError("levels is empty: a hierarchy needs at least one level")
        eqs: list[Equality] = []
        ins: list[Inequality] = []
        sizes = []
        for k, lv in enumerate(levels):
            if not isinstance(lv, Level):
                raise QPError(f"levels[{k}] is {type(lv).__name__}, expected Level")
            if lv.constraints and k > 0:
                raise QPError(f"{lv.name or f'level{k}'}: the lexicographic solver takes hard constraints on the first level only")
            sizes.append((sum(o.A.shape[0] for o in lv.objectives), sum(s.G.shape[0] for s in lv.soft)))
        for c in levels[0].constraints:
            if isinstance(c, Equality):
                eqs.append(c)
            elif isinstance(c, Inequality):
                ins.append(c)
            else:
                raise QPError(f"constraint {c!r} is {type(c).__name__}, expected Inequality or Equality")
        key = (n, sum(c.C.shape[0] for c in eqs), sum(c.G.shape[0] for c in ins), tuple(sizes))
        lay = self._layouts.get(key)
        if lay is None:
            if len(self._layouts) >= _MAX_LAYOUTS:  # limits whose row count varies: keep the cache bounded
                self._layouts.clear()
            lay = self._layouts[key] = LiftedLayout(*key)
        A, bu, bl = lay.A, lay.bu, lay.bl
        row = 0
        for c, M, rhs in [(c, c.C, c.d) for c in eqs] + [(c, c.G, c.h) for c in ins]:
            m = M.shape[0]
            if M.shape[1] != n:
                raise QPError(f"constraint {c.name!r} has {M.shape[1]} columns, n = {n}")
            A[row : row + m, :n] = M
            bu[row : row + m] = rhs
            if row < lay.m_eq:  # the equalities come first
                bl[row : row + m] = rhs
            row += m
        for lv in levels:
            for o in lv.objectives:
                m = o.A.shape[0]
                if o.A.shape[1] != n:
                    raise QPError(f"objective {o.name!r} has {o.A.shape[1]} columns, n = {n}")
                if o.weight == 1.0:
                    A[row : row + m, :n] = o.A
                    bu[row : row + m] = o.b
                else:
                    sw = math.sqrt(o.weight)
                    np.multiply(o.A, sw, out=A[row : row + m, :n])
                    np.multiply(o.b, sw, out=bu[row : row + m])
                bl[row : row + m] = bu[row : row + m]
                row += m
            for s in lv.soft:
                m = s.G.shape[0]
                if s.G.shape[1] != n:
                    raise QPError(f"soft row {s.name!r} has {s.G.shape[1]} columns, n = {n}")
                A[row : row + m, :n] = s.G
                bu[row : row + m] = s.h
                row += m
        z, flag, iters = self.run(lay)
        if flag == -1:
            res = [LevelResult(levels[0].name or "level0", "infeasible", float("nan"), _EMPTY, {}, None, iters,
                               "DAQP: the first level's hard rows are infeasible")]
            res += [LevelResult(lv.name or f"level{k}", "skipped", float("nan"), _EMPTY, {})
                    for k, lv in enumerate(levels[1:], 1)]
            return HierarchyResult(None, res, False, time.perf_counter() - t0)
        if flag not in (1, 2):
            self.handed_over += 1
            out = solve_hierarchy(levels, n)
            lv0 = out.levels[0]
            lv0.detail = f"DAQP exit {flag} after {iters} iterations; solved by the cascade" + (
                f" ({lv0.detail})" if lv0.detail else "")
            out.solve_time_s = time.perf_counter() - t0
            return out
        return self.result(lay, [lv.name or f"level{k}" for k, lv in enumerate(levels)], z, iters, t0)

    def run(self, lay: LiftedLayout) -> tuple[np.ndarray, int, int]:
        """One DAQP call on a filled layout: (z, DAQP's exit flag, iterations).

        An optimal exit (1, 2) is checked before it is returned: z finite, and the first
        level's hard rows held to ``CHECK_TOL (|G| |x| + |h|)`` (1e-7, the cascade's
        ``freeze_tol``); otherwise the flag is :data:`UNVERIFIED`, so that no caller takes
        an x that breaks a limit.
        """
        z, _, flag, info = self._solve(
            None, None, lay.A, lay.bu, lay.bl, lay.sense, break_points=lay.break_points,
            primal_tol=self.primal_tol, rho_soft=self.rho_soft,
        )
        flag = int(flag)
        if flag in (1, 2) and not _holds(lay, z):
            flag = UNVERIFIED
        return z, flag, int(info["iterations"])

    @staticmethod
    def result(lay: LiftedLayout, names: Sequence[str], z: np.ndarray, iterations: int, t0: float) -> HierarchyResult:
        """The :class:`HierarchyResult` of an optimal ``z`` (exit 1 or 2): every level optimal,
        its cost ``||r_k||² + ||s_k||²`` and slack ``max(0, s_k)``, ``x`` the final one."""
        n = lay.n
        x = z[:n].copy()
        res = []
        col = n
        for name, (a, b) in zip(names, lay.sizes):
            r = z[col : col + a]
            s = np.maximum(z[col + a : col + a + b], 0.0) if b else _EMPTY
            col += a + b
            res.append(LevelResult(name, "optimal", float(r @ r + s @ s), s, {}, x, iterations, "daqp"))
        return HierarchyResult(x, res, True, time.perf_counter() - t0)


def solve_lexicographic(levels: Sequence[Level], n: int) -> HierarchyResult:
    """One hierarchy with a fresh :class:`LexicographicHQP` (a controller keeps one)."""
    return LexicographicHQP().solve(levels, n)
