"""Hierarchical quadratic programming: a cascade of QPs, one per priority level.

Implements the cascade of thesis Sec. 2.2, (2.2)-(2.3), as used by the
teleoperation controller (2.9)-(2.11) and by the hierarchy-preserving MPC of
Sec. 3.6.1, (3.65)-(3.67). The solver knows nothing of tasks: a :class:`Level` is a
list of least-squares objectives, hard constraints and soft inequalities.

Level k (0-based) solves, over x (shape (n,)) and the slack w_k of its soft rows::

    min_{x, w_k}  Σ_i weight_i ||A_i x − b_i||² + ||w_k||² + ε ||x||²
    s.t.  C x = d,  G x <= h            hard rows of levels 0..k          (2.2b), (2.9b)
          A_i x = A_i x*_j              objectives of levels j < k        (2.10), (3.66c)
          G_s x <= h_s + w*_j           soft rows of levels j < k         (2.3c), (2.11)
          G_s x <= h_s + w_k            soft rows of level k              (2.2c), (2.11d)

where x*_j is level j's solution and w*_j = max(0, G_s x*_j − h_s) its optimal slack.
The objectives of a level are frozen at their optimal *values* A_i x*_j (the residual
A_i x − b_i kept at r_i* = A_i x*_j − b_i). Since the level cost is strictly convex
in (A x, w), the optimal set of level j is exactly

    {x feasible: A_i x = A_i x*_j; G_s x = h_s + w*_j on the violated soft rows;
     every inequality with a positive multiplier active}

so a lower level can only use the freedom left and never worsen a higher level's
cost. That is how the rows are handed down (the numerically sound form of (2.3c)):

* *Held rows*: the objectives, the violated soft rows (w* > δ) and the strictly
  active inequalities (multiplier > 0 and slack ~ 0, judged on unit-norm rows with
  relative tolerance 1e-6) are held as equalities at their value at x*_j. They are
  eliminated exactly: level k solves for u in ``x = x*_{k-1} + Z u`` with Z an
  orthonormal basis of the null space of the held rows (SVD, rank threshold 1e-9 on
  the unit-normed rows). No band, no tolerance on the task values: with all rows
  held and nothing left free the level reduces to evaluating x*_{k-1}.
  Holding the active rows matters: two active rows with opposite null-space
  components (generic when a level is constrained) otherwise leave a feasible set
  with empty interior, on which an interior-point solver stalls.
* *Kept inequalities*: hard rows and satisfied soft rows (bound ``max(h_s, G_s x*_j)``)
  stay inequalities. A row with no component left in the free directions is not
  given to the solver: it is checked, and the level is ``"infeasible"`` if it is
  violated by more than δ.

Tolerance δ (``freeze_tol``, default 1e-7), per row ``δ = freeze_tol · (||G_i|| + |h_i|)``:
    (a) a soft row counts as violated (held at ``h + w*``) when its violation
    exceeds δ; a smaller violation is treated as satisfied (its bound becomes
    ``max(h, G x*)``, never tighter than the solution of the higher level);
    (b) the previous level's solution may violate a hard row by the solver's
    tolerance (~1e-9): such a rounding violation up to δ is kept (right-hand side
    clipped to 0 in the free coordinates: a lower level may keep, never worsen, it)
    so rounding cannot make a lower level infeasible. Hard constraints are never
    relaxed beyond that.

Multipliers (sign convention):
    For each level's QP with objective f(x, w) exactly as written above (no ½
    factor, as in thesis (2.12b)-(2.13)), the multipliers satisfy::

        ∇_x f + Σ_eq Cᵀ y + Σ_ineq Gᵀ z + Σ_held A_hᵀ y_h = 0,   z >= 0,   z ⊙ (G x − h) = 0

    and, for the current soft rows, ``2 w_k − z_soft = 0`` (so z_soft = 2 w*, the
    K_S w* of (2.17)). ``LevelResult.duals`` keys them by name: hard equalities and
    inequalities, objectives of higher levels (the λ_s,2 of (2.17)), soft rows of
    this or higher levels. Held rows (listed in ``LevelResult.held``) have signed
    multipliers, recovered from full-space stationarity by least squares: where
    held and kept rows are linearly dependent the split between them is not
    unique, their sum (what (2.17)-(2.18) use) is.
    Hard rows with no free direction left get multiplier 0 (the held rows carry it).

Failure handling:
    An infeasible or failed level stops the cascade: its status is ``"infeasible"``
    or ``"failed"``, later levels are ``"skipped"``, ``HierarchyResult.x`` is the
    last good level's solution (``None`` if level 0 fails) and ``success`` is False.
    A level the backend fails on (PIQP: max_iter, or "dual infeasible" on optima
    pinned only by the tiny ε along flat directions) is first retried with a larger
    ε, see :func:`solve_hierarchy`. :func:`solve_hierarchy` raises
    :class:`~teleop.common.errors.QPError` only for malformed input (shapes,
    non-finite values, duplicate names, unknown solver).

Cost:
    one dense QP per level (none for a level with no freedom left), plus an SVD of
    the held rows. Rows that could bind only after x moves by more than 1e6 are
    solved without and checked afterwards. ``benchmarks/bench_hqp.py`` measures it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dgesdd as _gesdd
from teleop.common.control.qp_backends import (
    Backend,
    QPOutput,
    available_solvers,
    get_backend,
)
from teleop.common.errors import QPError

__all__ = [
    "Equality",
    "HierarchyResult",
    "Inequality",
    "LeastSquares",
    "Level",
    "LevelResult",
    "available_solvers",
    "solve_hierarchy",
]


_add_reduce = np.add.reduce
_F64 = np.dtype(np.float64)
try:  # numpy.einsum without its dispatch layer (what np.einsum calls when optimize=False)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - other numpy layouts
    _einsum = np.einsum
_NO_LOWER: dict[int, np.ndarray] = {}


def _no_lower(m: int) -> np.ndarray:
    """Read-only ``np.full(m, -inf)`` (the lower bounds of one-sided rows), cached."""
    a = _NO_LOWER.get(m)
    if a is None:
        a = _NO_LOWER[m] = np.full(m, -np.inf)
        a.flags.writeable = False
    return a


def _finite(a: np.ndarray) -> bool:
    """All entries finite. A finite sum implies finite entries (inf and NaN
    propagate), so the entry-wise test runs only when the sum is not finite."""
    return math.isfinite(_add_reduce(a, axis=None)) or bool(np.all(np.isfinite(a)))


def _svd(a: np.ndarray, full_matrices: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``numpy.linalg.svd(a, full_matrices)`` for the small matrices of a control tick.

    Calls LAPACK's gesdd (the routine numpy uses) without numpy's per-call wrapper
    and returns C-ordered ``U, Vt`` like numpy; numpy itself runs whenever the
    input is not finite or LAPACK reports a problem, so that errors are numpy's.
    """
    if a.dtype == _F64 and a.ndim == 2 and a.size and math.isfinite(_add_reduce(a, axis=None)):
        u, s, vt, info = _gesdd(a, compute_uv=1, full_matrices=int(full_matrices))
        if info == 0:
            return np.ascontiguousarray(u), s, np.ascontiguousarray(vt)
    return np.linalg.svd(a, full_matrices=full_matrices)


def _plain(M: object, v: object) -> bool:
    """``M`` a finite float64 matrix and ``v`` a finite float64 vector of its row count:
    the arrays :func:`_matrix` / :func:`_vector` would return unchanged."""
    return (
        type(M) is np.ndarray
        and type(v) is np.ndarray
        and M.dtype == _F64
        and v.dtype == _F64
        and M.ndim == 2
        and v.shape == (M.shape[0],)
        and math.isfinite(_add_reduce(M, axis=None))
        and math.isfinite(_add_reduce(v))
    )


def _matrix(M: object, what: str) -> np.ndarray:
    a = np.asarray(M, dtype=float)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, 0)
    if a.ndim != 2:
        raise QPError(f"{what} must be a 2-D array, got shape {a.shape}")
    if not _finite(a):
        raise QPError(f"{what} has non-finite entries")
    return a


def _vector(v: object, rows: int, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = a.reshape(1)
    if a.shape != (rows,):
        raise QPError(f"{what} must have shape ({rows},) to match the matrix rows, got {a.shape}")
    if not _finite(a):
        raise QPError(f"{what} has non-finite entries: {a}")
    return a


@dataclass(frozen=True)
class LeastSquares:
    """Objective ``weight · ||A x − b||²``.

    Attributes:
        A: task matrix, shape (m, n).
        b: task target, shape (m,).
        weight: non-negative scalar weight (a diagonal Q is folded into A and b).
        name: key of its multipliers once frozen; auto-named ``"<level>.objective<i>"``
            if empty.
    """

    A: np.ndarray
    b: np.ndarray
    weight: float = 1.0
    name: str = ""

    def __post_init__(self) -> None:
        if not _plain(self.A, self.b):  # convert and check, naming what is wrong
            label = f"LeastSquares {self.name!r}"
            A = _matrix(self.A, f"{label}: A")
            object.__setattr__(self, "A", A)
            object.__setattr__(self, "b", _vector(self.b, A.shape[0], f"{label}: b"))
        w = self.weight if type(self.weight) is float else float(self.weight)
        if not (math.isfinite(w) and w >= 0.0):
            raise QPError(f"LeastSquares {self.name!r}: weight must be finite and >= 0, got {self.weight!r}")
        object.__setattr__(self, "weight", w)


@dataclass(frozen=True)
class Inequality:
    """Linear inequality ``G x <= h`` (finite rows only; leave unbounded rows out).

    Attributes:
        G: shape (m, n).
        h: shape (m,), finite.
        name: unique key of its multipliers.
    """

    G: np.ndarray
    h: np.ndarray
    name: str

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise QPError("Inequality needs a non-empty name (the key of its multipliers)")
        if not _plain(self.G, self.h):  # convert and check, naming what is wrong
            label = f"Inequality {self.name!r}"
            G = _matrix(self.G, f"{label}: G")
            object.__setattr__(self, "G", G)
            object.__setattr__(self, "h", _vector(self.h, G.shape[0], f"{label}: h"))

    @classmethod
    def bounds(cls, G: np.ndarray, lower: np.ndarray, upper: np.ndarray, name: str) -> Inequality:
        """Two-sided ``lower <= G x <= upper`` as ``[G; −G] x <= [upper; −lower]``.

        Rows whose bound is infinite are dropped (e.g. ``RobotModel.effort == inf``),
        so the multiplier vector has one entry per *finite* bound: the upper rows
        first, then the lower rows.
        """
        G = _matrix(G, f"Inequality {name!r}: G")
        lo = np.broadcast_to(np.asarray(lower, dtype=float), (G.shape[0],))
        up = np.broadcast_to(np.asarray(upper, dtype=float), (G.shape[0],))
        if np.any(np.isnan(lo)) or np.any(np.isnan(up)):
            raise QPError(f"Inequality {name!r}: NaN bound")
        iu, il = np.isfinite(up), np.isfinite(lo)
        return cls(np.vstack([G[iu], -G[il]]), np.concatenate([up[iu], -lo[il]]), name)


@dataclass(frozen=True)
class Equality:
    """Linear equality ``C x = d``.

    Attributes:
        C: shape (m, n).
        d: shape (m,).
        name: unique key of its multipliers.
    """

    C: np.ndarray
    d: np.ndarray
    name: str

    def __post_init__(self) -> None:
        label = f"Equality {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise QPError("Equality needs a non-empty name (the key of its multipliers)")
        C = _matrix(self.C, f"{label}: C")
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "d", _vector(self.d, C.shape[0], f"{label}: d"))


@dataclass
class Level:
    """One priority level of the hierarchy.

    Attributes:
        objectives: least-squares terms minimised at this level.
        constraints: hard constraints, enforced at this level and every lower one.
        soft: inequalities relaxed by a slack w minimised at this level (2.2c), then
            frozen at their optimal slack w* for lower levels (2.3c).
        name: label used in results and auto-generated objective names.
    """

    objectives: list[LeastSquares] = field(default_factory=list)
    constraints: list[Inequality | Equality] = field(default_factory=list)
    soft: list[Inequality] = field(default_factory=list)
    name: str = ""


@dataclass
class LevelResult:
    """Outcome of one level of the cascade.

    Attributes:
        name: level name (``"level<k>"`` if the level has none).
        status: ``"optimal"``, ``"infeasible"``, ``"failed"`` or ``"skipped"``.
        cost: level cost ``Σ weight ||A x − b||² + ||w||²`` at its solution (without
            the regularisation); NaN unless optimal.
        slack: optimal slack w* of this level's soft rows in declaration order,
            shape (Σ rows,) (length 0 if none or not optimal).
        duals: multipliers of this level's QP keyed by constraint name (see module
            docstring for the sign convention).
        x: this level's solution, shape (n,), or None unless optimal (the stage
            optimum q̈_{s,1} of (2.10)/(2.13) is ``levels[0].x``).
        iterations: solver iterations (-1 if unknown).
        detail: solver status text.
        held: for each name, the rows (indices into its multiplier vector) held as
            equalities at this level because a higher level fixed them: objectives,
            violated soft rows and strictly active inequalities of higher levels.
            Their multipliers are signed; every other inequality multiplier is >= 0.
        regularization: the ε this level was solved with (the requested one, or the
            larger one of a retry).
    """

    name: str
    status: str
    cost: float
    slack: np.ndarray
    duals: dict[str, np.ndarray]
    x: np.ndarray | None = None
    iterations: int = -1
    detail: str = ""
    held: dict[str, np.ndarray] = field(default_factory=dict)
    regularization: float = float("nan")


@dataclass
class HierarchyResult:
    """Outcome of :func:`solve_hierarchy`.

    Attributes:
        x: solution of the last level solved, shape (n,); None if level 0 failed.
        levels: one result per level, in priority order.
        success: every level solved to optimality.
        solve_time_s: wall time of the whole cascade [s].
    """

    x: np.ndarray | None
    levels: list[LevelResult]
    success: bool
    solve_time_s: float

    @property
    def last_solved(self) -> int:
        """Index of the last optimal level (-1 if none)."""
        k = -1
        for i, lv in enumerate(self.levels):
            if lv.status != "optimal":
                break
            k = i
        return k

    def dual(self, name: str, level: int = -1) -> np.ndarray:
        """Multipliers of constraint ``name`` at a level's QP.

        Args:
            name: constraint (or frozen objective / soft row) name.
            level: level index; -1 (default) is the last level solved.

        Raises:
            KeyError: the level was not solved, or has no row of that name.
        """
        k = self.last_solved if level == -1 else level
        if k < 0 or k >= len(self.levels) or self.levels[k].status != "optimal":
            raise KeyError(f"level {level} has no multipliers (levels: {[lv.status for lv in self.levels]})")
        duals = self.levels[k].duals
        if name not in duals:
            raise KeyError(f"no constraint {name!r} at level {k}; names: {sorted(duals)}")
        return duals[name]


# ----------------------------------------------------------------------- solver
#: Rank threshold of the held (equality) rows, unit-normed, relative to their
#: largest singular value: directions below it count as still free.
_RANK_RTOL = 1e-9
#: A row whose norm in the remaining free directions is below this fraction of its
#: norm is fully fixed by the higher levels: it is checked, not handed to the solver.
_FIXED_ROW_RTOL = 1e-9
#: An inequality is strictly active when its unit-row multiplier exceeds this
#: fraction of (1 + the level's largest one) and its unit-row slack is below it.
_ACTIVE_RTOL = 1e-6
#: Rows of a level that bind only after x moves by more than this (times
#: 1 + |x_prev|) are solved without, then checked (and re-added if violated).
_FAR_ROW = 1e6


def _retry_regularizations(reg: float) -> tuple[float, ...]:
    """Regularisations tried, in order, after a level failed with ε = ``reg``."""
    return (max(100.0 * reg, 1e-7), max(1e4 * reg, 1e-5))


def _row_norms(M: np.ndarray) -> np.ndarray:
    return np.sqrt(_einsum("ij,ij->i", M, M))


def _inv(norms: np.ndarray) -> np.ndarray:
    if norms.size and norms.min() > 0.0:  # the usual case: no zero row
        return 1.0 / norms
    out = np.ones_like(norms)
    np.divide(1.0, norms, out=out, where=norms > 0.0)
    return out


class _Names:
    """Every named row set of the hierarchy: id and size."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.sizes: list[int] = []
        self.total = 0
        self.where: dict[str, tuple[str, str]] = {}

    def claim(self, name: str, size: int, label: str, kind: str) -> int:
        """Register ``name`` (``label`` and ``kind`` say where, for the duplicate message)."""
        if name in self.where:
            raise QPError(
                f"duplicate name {name!r}: {label} {kind} and {' '.join(self.where[name])} (names key the multipliers)"
            )
        self.where[name] = (label, kind)
        self.names.append(name)
        self.sizes.append(size)
        self.total += size
        return len(self.names) - 1


class _Rows:
    """Stacked rows ``M x (<= or =) rhs`` kept as blocks of one named row set each.

    A block is ``(owner, pos, M, rhs)``: its rows are rows ``pos`` (None: all, in
    order) of the name with id ``owner``. Stacked arrays are built on first use.
    """

    def __init__(self, n: int) -> None:
        self._n = n
        self.blocks: list[tuple[int, np.ndarray | None, np.ndarray, np.ndarray]] = []
        self._M: np.ndarray | None = None
        self._rhs: np.ndarray | None = None
        self._norm: np.ndarray | None = None
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def add(self, M: np.ndarray, rhs: np.ndarray, owner: int, pos: np.ndarray | None = None) -> None:
        if M.shape[0]:
            self.blocks.append((owner, pos, M, rhs))
            self._count += rhs.shape[0]
            self._M = self._rhs = self._norm = None

    @property
    def M(self) -> np.ndarray:
        if self._M is None:
            b = self.blocks
            self._M = b[0][2] if len(b) == 1 else np.concatenate([x[2] for x in b]) if b else np.zeros((0, self._n))
        return self._M

    @property
    def rhs(self) -> np.ndarray:
        if self._rhs is None:
            b = self.blocks
            self._rhs = b[0][3] if len(b) == 1 else np.concatenate([x[3] for x in b]) if b else np.zeros(0)
        return self._rhs

    @property
    def norm(self) -> np.ndarray:
        if self._norm is None:
            self._norm = _row_norms(self.M)
        return self._norm

    def locate(self, i: int) -> tuple[int, int]:
        """(owner, row of the owner) of stacked row i."""
        for owner, pos, _, rhs in self.blocks:
            m = rhs.shape[0]
            if i < m:
                return owner, i if pos is None else int(pos[i])
            i -= m
        raise IndexError(i)

    def scatter(self, values: np.ndarray, duals: dict[str, np.ndarray], names: _Names) -> None:
        """Write one value per stacked row into the owners' vectors of ``duals``."""
        r = 0
        for owner, pos, _, rhs in self.blocks:
            m = rhs.shape[0]
            name = names.names[owner]
            vec = duals.get(name)
            if vec is None:
                vec = duals[name] = np.zeros(names.sizes[owner])
            if pos is None:
                vec[:m] = values[r : r + m]
            else:
                vec[pos] = values[r : r + m]
            r += m

    def take(self, mask: np.ndarray) -> _Rows:
        """The rows where ``mask`` is True, blocks kept apart."""
        out = _Rows(self._n)
        r = 0
        for owner, pos, M, rhs in self.blocks:
            m = rhs.shape[0]
            sel = mask[r : r + m].nonzero()[0]
            r += m
            if sel.size == m:
                out.blocks.append((owner, pos, M, rhs))
            elif sel.size:
                out.blocks.append((owner, sel if pos is None else pos[sel], M[sel], rhs[sel]))
            out._count += sel.size
        if self._norm is not None:
            out._norm = self._norm[mask]
        return out


def _check(levels: Sequence[Level], n: int, names: _Names) -> list[tuple[list[int], list[int], list[int]]]:
    """Validate columns, claim names; per level: ids of objectives, constraints, soft rows."""
    ids = []
    for k, lv in enumerate(levels):
        if not isinstance(lv, Level):
            raise QPError(f"levels[{k}] is {type(lv).__name__}, expected Level")
        label = lv.name or f"level{k}"
        obj, cons, soft = [], [], []
        for i, o in enumerate(lv.objectives):
            if not isinstance(o, LeastSquares):
                raise QPError(f"{label}: objectives[{i}] is {type(o).__name__}, expected LeastSquares")
            if o.A.shape[1] != n:
                raise QPError(f"{label}: objective {o.name or i!r}: A has {o.A.shape[1]} columns, n = {n}")
            obj.append(names.claim(o.name or f"{label}.objective{i}", o.A.shape[0], label, "objective"))
        for i, c in enumerate(lv.constraints):
            if isinstance(c, Inequality):
                M = c.G
            elif isinstance(c, Equality):
                M = c.C
            else:
                raise QPError(f"{label}: constraints[{i}] is {type(c).__name__}, expected Inequality or Equality")
            if M.shape[1] != n:
                raise QPError(f"{label}: constraint {c.name!r} has {M.shape[1]} columns, n = {n}")
            cons.append(names.claim(c.name, M.shape[0], label, "constraint"))
        for i, s in enumerate(lv.soft):
            if not isinstance(s, Inequality):
                raise QPError(f"{label}: soft[{i}] is {type(s).__name__}, expected Inequality")
            if s.G.shape[1] != n:
                raise QPError(f"{label}: soft row {s.name!r} has {s.G.shape[1]} columns, n = {n}")
            soft.append(names.claim(s.name, s.G.shape[0], label, "soft row"))
        ids.append((obj, cons, soft))
    return ids


@dataclass
class _Frozen:
    """What levels < k hand down to level k (plus level k's own hard rows)."""

    ineq: _Rows  # hard inequalities, satisfied soft rows
    eq: _Rows  # user equalities
    held: _Rows  # objectives, violated soft rows, strictly active inequalities
    x: np.ndarray | None = None  # previous level's solution


def _failed(label: str, status: str, detail: str, iterations: int = -1) -> LevelResult:
    return LevelResult(label, status, float("nan"), np.zeros(0), {}, None, iterations, detail)


def _infeasible(label: str, names: _Names, rows: _Rows, bad: np.ndarray) -> LevelResult:
    i = int(bad.nonzero()[0][0])
    owner, row = rows.locate(i)
    return _failed(
        label, "infeasible", f"row {row} of {names.names[owner]!r} is fixed by higher-priority optima and violated"
    )


def _qp(
    backend: Backend,
    Pu: np.ndarray,
    qu: np.ndarray,
    Mi: np.ndarray,
    ri: np.ndarray,
    si: np.ndarray,
    Me: np.ndarray,
    re: np.ndarray,
    Ms: np.ndarray,
    rs: np.ndarray,
) -> QPOutput:
    """One level's QP over (u, w): rows ``Mi u <= ri``, ``Me u = re``, ``Ms u − w <= rs``.

    Rows are handed to the backend with unit norm (a joint-limit row scaled by
    T²/2 ~ 5e-7 next to torque rows ~ 1 otherwise makes PIQP call a feasible level
    infeasible); ``si`` is 1 / norm of the ``Mi`` rows. The returned multipliers
    are scaled back to the rows as given.
    """
    nz, mi, ns, me = Pu.shape[0], ri.shape[0], rs.shape[0], re.shape[0]
    N = nz + ns
    if ns:
        P = np.zeros((N, N), order="F")
        P[:nz, :nz] = Pu
        idx = np.arange(nz, N)
        P[idx, idx] = 2.0
        q = np.zeros(N)
        q[:nz] = qu
        ss = 1.0 / np.sqrt(_einsum("ij,ij->i", Ms, Ms) + 1.0)
        sF = np.concatenate([si, ss])
        F = np.zeros((mi + ns, N), order="F")
        F[:mi, :nz] = Mi * si[:, None]
        F[mi:, :nz] = Ms * ss[:, None]
        F[np.arange(mi, mi + ns), idx] = -ss
        up = np.concatenate([ri * si, rs * ss])
    else:
        P, q, sF = Pu, qu, si
        F = Mi * si[:, None]
        up = ri * si
    if me:
        sE = _inv(_row_norms(Me))
        E = np.zeros((me, N), order="F")
        E[:, :nz] = Me * sE[:, None]
        e = re * sE
    else:
        E, e = np.zeros((0, N)), re
    out = backend(P, q, E, e, F, _no_lower(mi + ns), up)
    if out.status == "optimal":
        out.zu = out.zu * sF
        out.zl = out.zl * sF
        if me:
            out.y = out.y * sE
    return out


def _solve_level(
    backend: Backend,
    lv: Level,
    soft_ids: list[int],
    label: str,
    n: int,
    fz: _Frozen,
    names: _Names,
    reg: float,
    tol: float,
) -> tuple[LevelResult, np.ndarray]:
    """Solve one level in the free directions of the held rows (module docstring).

    Returns the level result and the multipliers of ``fz.ineq`` (for freezing).
    """
    # free directions: x = xb + Z u, Z an orthonormal basis of null(held rows)
    Z = xb = svd = None
    if len(fz.held):
        D = _inv(fz.held.norm)
        U, S, Vt = _svd(fz.held.M * D[:, None])
        r = int(np.count_nonzero(S > _RANK_RTOL * S[0]))
        Z = Vt[r:].T
        xb = fz.x
        svd = (U[:, :r], S[:r], Vt[:r], D)
    nz = n if Z is None else Z.shape[1]

    # objective in x: f = ½ xᵀ H x + cᵀ x + const (+ ||w||²)
    H = np.zeros((n, n))
    c = np.zeros(n)
    for o in lv.objectives:
        if o.weight:
            WA = (2.0 * o.weight) * o.A.T
            H += WA @ o.A
            c -= WA @ o.b
    H.reshape(-1)[:: n + 1] += 2.0 * reg  # the diagonal, through a view

    # rows in the free coordinates; rows fully fixed by higher levels are checked
    Gi, hi, ni = fz.ineq.M, fz.ineq.rhs, fz.ineq.norm
    Ce, de = fz.eq.M, fz.eq.rhs
    keep_i = keep_e = None
    if Z is None:
        Mi, ri, mn, Me, re = Gi, hi, ni, Ce, de
    else:
        Mi, ri = Gi @ Z, hi - Gi @ xb
        mn = _row_norms(Mi)
        lim = tol * (ni + np.abs(hi))
        fixed = mn <= _FIXED_ROW_RTOL * ni
        if fixed.any():
            bad = fixed & (ri < -lim)
            if bad.any():
                return _infeasible(label, names, fz.ineq, bad), np.zeros(0)
            keep_i = (~fixed).nonzero()[0]
            Mi, ri, lim, mn = Mi[keep_i], ri[keep_i], lim[keep_i], mn[keep_i]
        # rounding of the previous level: a hard row violated by <= δ may stay so
        ri[(ri < 0.0) & (ri >= -lim)] = 0.0
        if len(fz.eq):
            ne = fz.eq.norm
            Me, re = Ce @ Z, de - Ce @ xb
            fixed = _row_norms(Me) <= _FIXED_ROW_RTOL * ne
            if fixed.any():
                bad = fixed & (np.abs(re) > tol * (ne + np.abs(de)))
                if bad.any():
                    return _infeasible(label, names, fz.eq, bad), np.zeros(0)
                keep_e = (~fixed).nonzero()[0]
                Me, re = Me[keep_e], re[keep_e]
        else:
            Me, re = Ce[:, :nz], de
    if lv.soft:
        Gs = np.concatenate([s.G for s in lv.soft])
        hs = np.concatenate([s.h for s in lv.soft])
        Ms, rs = (Gs, hs) if Z is None else (Gs @ Z, hs - Gs @ xb)
    else:  # no soft row: nothing to project
        Gs, Ms, rs = None, np.zeros((0, nz)), np.zeros(0)
    mi, me = ri.shape[0], re.shape[0]

    if nz == 0:  # x fully fixed by the higher levels: w = max(0, G_s x − h_s)
        u = np.zeros(0)
        w = np.maximum(0.0, -rs)
        zk, y, z_soft = np.zeros(mi), np.zeros(me), 2.0 * w
        iterations, detail = 0, "fixed by higher levels"
    else:
        if Z is None:
            Pu, qu = H, c
        else:
            Pu, qu = Z.T @ H @ Z, Z.T @ (H @ xb + c)
        # rows that only bind after a move of more than _FAR_ROW are left out and
        # checked afterwards (a row nearly orthogonal to the free directions would
        # otherwise reach PIQP with a bound of ~1e9 and stall it)
        si = _inv(mn)
        far = ri * si > _FAR_ROW * (1.0 + (0.0 if xb is None else float(np.abs(xb).max())))
        near = None if not far.any() else (~far).nonzero()[0]
        for _ in range(2):
            sub = (Mi, ri, si) if near is None else (Mi[near], ri[near], si[near])
            out = _qp(backend, Pu, qu, sub[0], sub[1], sub[2], Me, re, Ms, rs)
            if out.status != "optimal" or out.z is None:
                return _failed(label, out.status, out.detail, out.iterations), np.zeros(0)
            u = out.z[:nz]
            if near is None or np.all(Mi[far] @ u <= ri[far]):
                break
            near = None  # a far row binds after all: solve again with every row
        u, w = out.z[:nz], out.z[nz:]
        m_sub = mi if near is None else near.size
        zF = out.zu - out.zl
        if near is None:
            zk = zF[:m_sub]
        else:
            zk = np.zeros(mi)
            zk[near] = zF[:m_sub]
        z_soft, y = zF[m_sub:], out.y
        iterations, detail = out.iterations, out.detail

    x = u if Z is None else xb + Z @ u
    # multipliers of every row of the stacks, dropped rows 0
    if keep_i is None:
        z_i = zk
    else:
        z_i = np.zeros(len(fz.ineq))
        z_i[keep_i] = zk
    if keep_e is None:
        y_e = y
    else:
        y_e = np.zeros(len(fz.eq))
        y_e[keep_e] = y
    duals: dict[str, np.ndarray] = {}
    fz.ineq.scatter(z_i, duals, names)
    fz.eq.scatter(y_e, duals, names)
    r = 0
    for s_, i in zip(lv.soft, soft_ids):
        m = s_.h.shape[0]
        duals[names.names[i]] = z_soft[r : r + m]
        r += m
    if svd is not None:
        # multipliers of the held rows from full stationarity: A_hᵀ y_h = −grad
        grad = H @ x + c + Gi.T @ z_i
        if Gs is not None:
            grad += Gs.T @ z_soft
        if len(fz.eq):
            grad += Ce.T @ y_e
        Ur, Sr, Vr, D = svd
        fz.held.scatter(-D * (Ur @ ((Vr @ grad) / Sr)), duals, names)

    cost = float(w @ w)
    for o in lv.objectives:
        res = o.A @ x - o.b
        cost += o.weight * float(res @ res)
    held: dict[str, np.ndarray] = {}
    for owner, pos, _, rhs in fz.held.blocks:
        rows = np.arange(rhs.shape[0]) if pos is None else pos
        name = names.names[owner]
        held[name] = np.sort(np.concatenate([held[name], rows])) if name in held else rows
    return LevelResult(label, "optimal", cost, np.array(w), duals, x, iterations, detail, held, reg), z_i


def _freeze(
    lv: Level, obj_ids: list[int], soft_ids: list[int], x: np.ndarray, z_i: np.ndarray, fz: _Frozen, tol: float
) -> None:
    """Hand a level's optimal set down to the lower levels: (2.3c), (2.10), (3.66c).

    The optimal set of a convex QP is {x feasible: A x = A x*, and every inequality
    with a positive multiplier active}. So objectives, violated soft rows and
    strictly active inequalities (multiplier > 0, slack ~ 0) are held as equalities
    at their current value; the other inequalities stay inequalities.
    """
    if len(fz.ineq):
        rows = fz.ineq
        zu = z_i * rows.norm
        cand = (zu > _ACTIVE_RTOL * (1.0 + float(zu.max()))).nonzero()[0]
        active = np.zeros(zu.shape, dtype=bool)
        if cand.size:
            inv = 1.0 / rows.norm[cand]
            h_c = rows.rhs[cand]
            slack = (h_c - rows.M[cand] @ x) * inv
            active[cand] = slack <= _ACTIVE_RTOL * (1.0 + np.abs(h_c) * inv)
        if active.any():
            for owner, pos, M, _ in rows.take(active).blocks:
                fz.held.add(M, M @ x, owner, pos)
            fz.ineq = rows.take(~active)
    for o, i in zip(lv.objectives, obj_ids):
        if o.weight:
            fz.held.add(o.A, o.A @ x, i)
    for s, i in zip(lv.soft, soft_ids):
        val = s.G @ x
        norm = _row_norms(s.G)
        violated = val - s.h > tol * (norm + np.abs(s.h))
        if violated.any():  # at the optimum a violated row holds with equality: G x = h + w*
            iv = violated.nonzero()[0]
            fz.held.add(s.G[iv], val[iv], i, iv)
        if not violated.all():  # a satisfied row stays satisfied
            ok = (~violated).nonzero()[0]
            fz.ineq.add(s.G[ok], np.maximum(s.h[ok], val[ok]), i, ok)
    fz.x = x


def solve_hierarchy(
    levels: Sequence[Level],
    n: int,
    *,
    solver: str = "piqp",
    regularization: float = 1e-8,
    freeze_tol: float = 1e-7,
) -> HierarchyResult:
    """Solve a strict hierarchy of QPs (thesis (2.2)-(2.3), (3.65)-(3.67)).

    Args:
        levels: priority levels, highest first.
        n: number of decision variables (e.g. nv joint accelerations).
        solver: backend name, see :func:`available_solvers`.
        regularization: ε >= 0 of the ``ε ||x||²`` term added at every level: picks
            the least-norm optimum along directions no row constrains, and acts as a
            damped-least-squares damping near singular tasks, biasing x by about
            ε / σ_min² relative. A level the backend fails on is retried once with
            ``max(100 ε, 1e-7)``, then ``max(1e4 ε, 1e-5)`` (noted in its ``detail``
            and ``regularization``).
        freeze_tol: relative tolerance δ of the frozen rows (module docstring).

    Returns:
        The hierarchical solution, per-level statuses, slacks and multipliers. Never
        raises for an infeasible level: see ``success`` and ``levels[k].status``.

    Raises:
        QPError: malformed input or unknown solver.
    """
    t0 = time.perf_counter()
    backend = get_backend(solver)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise QPError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    reg = float(regularization)
    if not (math.isfinite(reg) and reg >= 0):
        raise QPError(f"regularization must be finite and >= 0, got {regularization!r}")
    tol = float(freeze_tol)
    if not (math.isfinite(tol) and tol >= 0):
        raise QPError(f"freeze_tol must be finite and >= 0, got {freeze_tol!r}")
    if len(levels) == 0:
        raise QPError("levels is empty: a hierarchy needs at least one level")
    names = _Names()
    ids = _check(levels, n, names)

    fz = _Frozen(_Rows(n), _Rows(n), _Rows(n))
    results: list[LevelResult] = []
    ok = True
    for k, lv in enumerate(levels):
        label = lv.name or f"level{k}"
        if not ok:
            results.append(LevelResult(label, "skipped", float("nan"), np.zeros(0), {}))
            continue
        obj_ids, cons_ids, soft_ids = ids[k]
        for cst, i in zip(lv.constraints, cons_ids):
            if isinstance(cst, Equality):
                fz.eq.add(cst.C, cst.d, i)
            else:
                fz.ineq.add(cst.G, cst.h, i)
        res, z_i = _solve_level(backend, lv, soft_ids, label, n, fz, names, reg, tol)
        for retry in _retry_regularizations(reg) if res.status == "failed" else ():
            if res.status != "failed":
                break
            # PIQP stalls (max_iter, or "dual infeasible") on some levels whose optimum
            # is pinned only by the tiny ε along flat directions; a larger ε fixes them
            res, z_i = _solve_level(backend, lv, soft_ids, label, n, fz, names, retry, tol)
            res.detail = f"{res.detail} (retried with regularization {retry:g})"
        results.append(res)
        if res.status != "optimal" or res.x is None:
            ok = False
            continue
        if k + 1 < len(levels):
            _freeze(lv, obj_ids, soft_ids, res.x, z_i, fz, tol)
        else:
            fz.x = res.x
    return HierarchyResult(fz.x, results, ok, time.perf_counter() - t0)
