"""Tests of teleop.common.control.hqp: closed-form hierarchy (2.1), priorities with hard and
soft inequalities (2.2)-(2.3), KKT conditions of the returned multipliers,
failure statuses and input validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teleop.common.control.hqp import (
    Equality,
    HierarchyResult,
    Inequality,
    LeastSquares,
    Level,
    available_solvers,
    solve_hierarchy,
)
from teleop.common.errors import QPError

REG = 1e-8  # the default


def closed_form(As: list[np.ndarray], bs: list[np.ndarray], n: int) -> np.ndarray:
    """Recursive pseudo-inverse with null-space projectors, thesis (2.1)."""
    x = np.zeros(n)
    P = np.eye(n)
    stacked = np.zeros((0, n))
    for A, b in zip(As, bs):
        x = x + np.linalg.pinv(A @ P, rcond=1e-10) @ (b - A @ x)
        stacked = np.vstack([stacked, A])
        P = np.eye(n) - np.linalg.pinv(stacked, rcond=1e-10) @ stacked
    return x


def level_cost(lv: Level, x: np.ndarray) -> float:
    """Σ weight ||A x − b||² + ||max(0, G x − h)||² (the slack part at its optimum)."""
    c = sum(o.weight * float(np.sum((o.A @ x - o.b) ** 2)) for o in lv.objectives)
    return c + sum(float(np.sum(np.maximum(0.0, s.G @ x - s.h) ** 2)) for s in lv.soft)


# ------------------------------------------------------------------ KKT check
def _ineq_residuals(
    worst: dict[str, float], x: np.ndarray, held: dict[str, np.ndarray], G: np.ndarray,
    bound: np.ndarray, z: np.ndarray, name: str, allowed: float,
) -> None:
    """Primal, dual-sign and complementarity residuals of ``G x <= bound`` rows."""
    free = np.ones(len(z), dtype=bool)
    free[held.get(name, np.zeros(0, dtype=int))] = False  # held rows: signed multipliers
    viol = G @ x - bound
    worst["primal"] = max(worst["primal"], float(np.max(viol - allowed, initial=0.0)))
    worst["dual"] = max(worst["dual"], float(np.max(-z[free], initial=0.0)))
    worst["compl"] = max(worst["compl"], float(np.max(np.abs(z[free] * viol[free]), initial=0.0)))


def kkt_residuals(levels: list[Level], res: HierarchyResult, reg: float = REG) -> list[dict[str, float]]:
    """Worst KKT residuals of every solved level, rebuilt from the level data only.

    Complementarity and stationarity are relative to 1 + the largest multiplier of
    the level; primal and dual feasibility are absolute.
    """
    out = []
    for k, lr in enumerate(res.levels):
        if lr.status != "optimal":
            break
        x, duals, held = lr.x, lr.duals, lr.held
        assert x is not None
        lv = levels[k]
        assert lr.regularization in (reg, max(100 * reg, 1e-7), max(1e4 * reg, 1e-5)), lr.regularization
        grad = 2.0 * lr.regularization * x
        for o in lv.objectives:
            grad += 2.0 * o.weight * o.A.T @ (o.A @ x - o.b)
        stat_w = 0.0
        worst = {"primal": 0.0, "dual": 0.0, "compl": 0.0}

        for j in range(k + 1):
            for c in levels[j].constraints:
                if isinstance(c, Equality):
                    grad = grad + c.C.T @ duals[c.name]
                    worst["primal"] = max(worst["primal"], float(np.max(np.abs(c.C @ x - c.d))))
                else:
                    grad = grad + c.G.T @ duals[c.name]
                    _ineq_residuals(worst, x, held, c.G, c.h, duals[c.name], c.name, 0.0)
        for j in range(k):
            xj = res.levels[j].x
            for i, o in enumerate(levels[j].objectives):
                name = o.name or f"{levels[j].name or f'level{j}'}.objective{i}"
                grad = grad + o.A.T @ duals[name]
                worst["primal"] = max(worst["primal"], float(np.max(np.abs(o.A @ (x - xj)))))
            for s in levels[j].soft:
                # a satisfied soft row keeps the bound max(h, G x_j); freeze_tol allows
                # a violation below δ to count as satisfied
                grad = grad + s.G.T @ duals[s.name]
                _ineq_residuals(worst, x, held, s.G, np.maximum(s.h, s.G @ xj), duals[s.name], s.name,
                                1e-7 * (1 + np.abs(s.h)))
        row = 0
        for s in lv.soft:
            m = s.G.shape[0]
            z = duals[s.name]
            w = lr.slack[row : row + m]
            row += m
            grad = grad + s.G.T @ z
            stat_w = max(stat_w, float(np.max(np.abs(2.0 * w - z))))
            viol = s.G @ x - s.h - w
            worst["primal"] = max(worst["primal"], float(np.max(viol)))
            worst["dual"] = max(worst["dual"], float(np.max(-z)))
            worst["compl"] = max(worst["compl"], float(np.max(np.abs(z * viol))))
        worst["stationarity"] = max(float(np.max(np.abs(grad))), stat_w)
        # interior-point tolerances are relative: scale by the multipliers' size
        scale = 1.0 + max((float(np.max(np.abs(v), initial=0.0)) for v in duals.values()), default=0.0)
        worst["compl"] /= scale
        worst["stationarity"] /= scale
        out.append(worst)
    return out


def assert_kkt(levels: list[Level], res: HierarchyResult, tol: float = 1e-6) -> None:
    for k, r in enumerate(kkt_residuals(levels, res)):
        for key, value in r.items():
            assert value < tol, f"level {k}: {key} residual {value:.3g}"


# --------------------------------------------------------- closed form (2.1)
@pytest.mark.parametrize("seed", range(12))
def test_equality_tasks_match_recursive_pseudo_inverse(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 7
    sizes = [[3, 2, 4], [6, 3], [2, 2, 2, 3]][seed % 3]  # sum >= n: conflicting tasks
    As, bs = [], []
    for m in sizes:
        while True:  # avoid nearly dependent draws: (2.1) itself is then ill-posed
            A = rng.standard_normal((m, n))
            if np.linalg.svd(np.vstack([*As, A])[:n], compute_uv=False)[-1] > 0.2:
                break
        As.append(A)
        bs.append(rng.standard_normal(m))
    levels = [Level(objectives=[LeastSquares(A, b, name=f"t{i}")]) for i, (A, b) in enumerate(zip(As, bs))]
    res = solve_hierarchy(levels, n, regularization=REG)
    assert res.success
    np.testing.assert_allclose(res.x, closed_form(As, bs, n), atol=1e-6)
    assert levels[-1].objectives and res.levels[-1].cost > 1e-3  # the last task really conflicts
    assert_kkt(levels, res)


def test_weights_inside_a_level_are_weighted_least_squares() -> None:
    rng = np.random.default_rng(1)
    A1, A2 = rng.standard_normal((3, 4)), rng.standard_normal((3, 4))
    b1, b2 = rng.standard_normal(3), rng.standard_normal(3)
    res = solve_hierarchy([Level(objectives=[LeastSquares(A1, b1, 4.0), LeastSquares(A2, b2, 0.25)])], 4)
    x = np.linalg.solve(4.0 * A1.T @ A1 + 0.25 * A2.T @ A2, 4.0 * A1.T @ b1 + 0.25 * A2.T @ b2)
    np.testing.assert_allclose(res.x, x, atol=1e-7)
    assert res.levels[0].cost == pytest.approx(4.0 * np.sum((A1 @ x - b1) ** 2) + 0.25 * np.sum((A2 @ x - b2) ** 2))


def test_multiplier_sign_convention_on_a_1d_problem() -> None:
    # min (x − 2)² s.t. x <= 1: 2 (x − 2) + z = 0 at x = 1 gives z = 2 (no ½ factor)
    res = solve_hierarchy([Level([LeastSquares([[1.0]], [2.0])], [Inequality([[1.0]], [1.0], "wall")])], 1)
    assert res.x == pytest.approx([1.0], abs=1e-7)
    assert res.dual("wall") == pytest.approx([2.0], abs=1e-6)
    # equality: min (x − 2)² s.t. x = 1: 2 (1 − 2) + y = 0 gives y = 2
    res = solve_hierarchy([Level([LeastSquares([[1.0]], [2.0])], [Equality([[1.0]], [1.0], "pin")])], 1)
    assert res.dual("pin") == pytest.approx([2.0], abs=1e-6)


# ----------------------------------------------------------- inequalities
def test_hard_inequality_of_level0_binds_every_lower_level() -> None:
    rng = np.random.default_rng(2)
    n = 5
    G = np.vstack([np.eye(n), -np.eye(n)])
    h = np.full(2 * n, 0.5)
    levels = [
        Level([LeastSquares(rng.standard_normal((2, n)), np.array([3.0, -3.0]), name="task")], [Inequality(G, h, "box")]),
        Level([LeastSquares(np.eye(n), np.full(n, 10.0), name="far")]),  # pulls out of the box
    ]
    res = solve_hierarchy(levels, n)
    assert res.success
    assert np.all(G @ res.x <= h + 1e-8)
    assert np.any(G @ res.x > h - 1e-6)  # the box is active: the check is not vacuous
    assert level_cost(levels[0], res.x) == pytest.approx(res.levels[0].cost, rel=1e-7, abs=1e-9)
    assert_kkt(levels, res)


def test_soft_inequality_is_violated_only_as_much_as_needed() -> None:
    # level 0 wants x0 = 1; level 1 soft: x0 <= 0.5, x1 <= -1; level 2 wants x1 = 0
    levels = [
        Level([LeastSquares([[1.0, 0.0]], [1.0], name="track")]),
        Level(soft=[Inequality(np.eye(2), np.array([0.5, -1.0]), "fixture")]),
        Level([LeastSquares([[0.0, 1.0]], [0.0], name="rest")]),
    ]
    res = solve_hierarchy(levels, 2)
    assert res.success
    np.testing.assert_allclose(res.x, [1.0, -1.0], atol=1e-7)
    np.testing.assert_allclose(res.levels[1].slack, [0.5, 0.0], atol=1e-7)
    assert res.levels[1].cost == pytest.approx(0.25, abs=1e-7)
    # (2.17): at level 1 the violated soft row is pushed by the frozen task, 2 w* = z
    np.testing.assert_allclose(res.dual("fixture", 1), [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(res.dual("track", 1), [-1.0], atol=1e-6)
    # level 2 keeps the satisfied soft row as a hard one and the violated one fixed
    assert res.levels[2].held["fixture"].tolist() == [0]
    assert_kkt(levels, res)


def test_lower_level_never_worsens_a_higher_level() -> None:
    rng = np.random.default_rng(3)
    n = 6
    G = rng.standard_normal((8, n))
    h = G @ rng.uniform(-0.2, 0.2, n) + 0.1  # feasible around a known point
    levels = [
        Level([LeastSquares(rng.standard_normal((3, n)), 5 * rng.standard_normal(3), name="a")], [Inequality(G, h, "hard")]),
        Level([LeastSquares(rng.standard_normal((2, n)), 5 * rng.standard_normal(2), name="b")],
              soft=[Inequality(rng.standard_normal((2, n)), -np.ones(2), "soft_b")]),
        Level([LeastSquares(np.eye(n), 10 * rng.standard_normal(n), name="c")]),
    ]
    res = solve_hierarchy(levels, n)
    assert res.success
    for k in range(3):
        own = res.levels[k].cost
        assert level_cost(levels[k], res.x) <= own * (1 + 1e-6) + 1e-8, k
    # and each level is optimal for itself: solving it alone under the same hard
    # rows cannot do better than its cost in the hierarchy for level 0
    alone = solve_hierarchy(levels[:1], n)
    assert res.levels[0].cost == pytest.approx(alone.levels[0].cost, rel=1e-7)
    assert_kkt(levels, res)


def test_active_hard_rows_pin_the_remaining_freedom() -> None:
    # level 0: task pushes into two bounds; its optimal set is a single point, so
    # level 1 (which would like to move) must return the same x
    levels = [
        Level([LeastSquares(np.array([[1.0, 1.0]]), [4.0], name="sum")],
              [Inequality(np.eye(2), np.array([1.0, 1.5]), "ub")]),
        Level([LeastSquares(np.eye(2), np.array([-5.0, 5.0]), name="pull")]),
    ]
    res = solve_hierarchy(levels, 2)
    assert res.success
    np.testing.assert_allclose(res.x, [1.0, 1.5], atol=1e-7)
    np.testing.assert_allclose(res.levels[1].x, res.levels[0].x, atol=1e-9)
    np.testing.assert_allclose(res.dual("ub", 0), [3.0, 3.0], atol=1e-6)
    assert_kkt(levels, res)


# -------------------------------------------------------------- failures
def test_contradictory_hard_constraints_at_level1_stop_the_cascade() -> None:
    levels = [
        Level([LeastSquares(np.eye(2), np.ones(2), name="go")]),
        Level(constraints=[Inequality(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0]), "contradiction")]),
        Level([LeastSquares(np.eye(2), np.zeros(2), name="later")]),
    ]
    res = solve_hierarchy(levels, 2)
    assert not res.success
    assert [lv.status for lv in res.levels] == ["optimal", "infeasible", "skipped"]
    np.testing.assert_allclose(res.x, res.levels[0].x)
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-7)
    assert res.last_solved == 0
    with pytest.raises(KeyError, match="no multipliers"):
        res.dual("contradiction", 1)
    with pytest.raises(KeyError, match="no constraint 'go' at level 0"):
        res.dual("go")  # objectives have multipliers only once frozen


def test_infeasible_level0_returns_no_solution() -> None:
    bad = Inequality(np.array([[1.0], [-1.0]]), np.array([-1.0, -1.0]), "bad")
    res = solve_hierarchy([Level([LeastSquares([[1.0]], [0.0])], [bad]), Level()], 1)
    assert res.x is None and not res.success
    assert [lv.status for lv in res.levels] == ["infeasible", "skipped"]
    with pytest.raises(KeyError):
        res.dual("bad")


def test_row_fixed_by_higher_priority_and_violated_is_infeasible() -> None:
    # level 0 fixes x0 = 2 exactly; level 1 adds x0 <= 1: nothing left to move
    levels = [
        Level([LeastSquares([[1.0, 0.0]], [2.0], name="x0")]),
        Level(constraints=[Inequality([[1.0, 0.0]], [1.0], "late_limit")]),
    ]
    res = solve_hierarchy(levels, 2)
    assert res.levels[1].status == "infeasible" and "late_limit" in res.levels[1].detail
    np.testing.assert_allclose(res.x, [2.0, 0.0], atol=1e-7)


# ------------------------------------------------------------ validation
def test_malformed_input_raises_qperror_naming_the_problem() -> None:
    with pytest.raises(QPError, match=r"'reach'.*b must have shape \(3,\)"):
        LeastSquares(np.ones((3, 2)), np.ones(2), name="reach")
    with pytest.raises(QPError, match="'wall': h has non-finite"):
        Inequality(np.ones((1, 2)), [np.inf], "wall")
    with pytest.raises(QPError, match="non-finite"):
        Equality(np.array([[np.nan, 1.0]]), [0.0], "eq")
    with pytest.raises(QPError, match="weight"):
        LeastSquares(np.ones((1, 2)), [0.0], weight=-1.0)
    with pytest.raises(QPError, match="non-empty name"):
        Inequality(np.ones((1, 2)), [0.0], "")
    with pytest.raises(QPError, match=r"'reach'.*3 columns, n = 2"):
        solve_hierarchy([Level([LeastSquares(np.ones((1, 3)), [0.0], name="reach")])], 2)
    with pytest.raises(QPError, match="duplicate name 'lim'"):
        c = Inequality(np.ones((1, 2)), [0.0], "lim")
        solve_hierarchy([Level(constraints=[c]), Level(soft=[c])], 2)
    with pytest.raises(QPError, match="n must be a positive integer"):
        solve_hierarchy([Level()], 0)
    with pytest.raises(QPError, match="empty"):
        solve_hierarchy([], 2)
    with pytest.raises(QPError, match="expected LeastSquares"):
        solve_hierarchy([Level(objectives=[Inequality(np.ones((1, 2)), [0.0], "x")])], 2)  # type: ignore[list-item]


def test_unknown_solver_lists_the_available_ones() -> None:
    with pytest.raises(QPError) as info:
        solve_hierarchy([Level()], 2, solver="cplex9000")
    assert "cplex9000" in str(info.value)
    for name in available_solvers():
        assert name in str(info.value)
    assert "piqp" in available_solvers() and info.value.status == "unknown_solver"


def test_bounds_helper_drops_infinite_rows() -> None:
    ineq = Inequality.bounds(np.eye(3), [-1.0, -np.inf, -2.0], [1.0, 2.0, np.inf], "tau")
    assert ineq.G.shape == (4, 3)
    np.testing.assert_array_equal(ineq.h, [1.0, 2.0, 1.0, 2.0])


# ------------------------------------------------------------ backends
def test_qpsolvers_backend_agrees_with_native_piqp() -> None:
    rng = np.random.default_rng(4)
    n = 5
    G = rng.standard_normal((6, n))
    levels = [
        Level([LeastSquares(rng.standard_normal((3, n)), 3 * rng.standard_normal(3), name="a")],
              [Inequality(G, G @ np.zeros(n) + 0.2, "hard")]),
        Level([LeastSquares(np.eye(n), rng.standard_normal(n), name="b")],
              soft=[Inequality(rng.standard_normal((2, n)), -np.ones(2), "soft")]),
    ]
    native = solve_hierarchy(levels, n, solver="piqp")
    other = solve_hierarchy(levels, n, solver="qpsolvers/piqp")
    assert native.success and other.success
    np.testing.assert_allclose(other.x, native.x, atol=1e-6)
    for name in ("hard", "soft", "a"):
        np.testing.assert_allclose(other.dual(name), native.dual(name), atol=1e-5)
    assert_kkt(levels, other)


# ------------------------------------------------------ property: KKT holds
@st.composite
def hierarchies(draw: st.DrawFn) -> tuple[list[Level], int]:
    seed = draw(st.integers(0, 2**31 - 1))
    n = draw(st.integers(2, 6))
    depth = draw(st.integers(1, 3))
    rng = np.random.default_rng(seed)
    # hard rows (level 0 only, as in (2.9) and (3.65)) all hold at x0, so the
    # hierarchy is feasible; hard rows added at a lower level may legitimately
    # conflict with the higher optima (see the infeasibility tests)
    x0 = rng.uniform(-1, 1, n)
    levels = []
    for k in range(depth):
        m = int(rng.integers(1, n + 1))
        objectives = [LeastSquares(rng.standard_normal((m, n)), 3 * rng.standard_normal(m), rng.uniform(0.1, 3), f"o{k}")]
        cons: list[Inequality | Equality] = []
        if k == 0 and rng.random() < 0.8:
            G = rng.standard_normal((int(rng.integers(1, 2 * n)), n))
            cons.append(Inequality(G, G @ x0 + rng.uniform(0, 0.5, G.shape[0]), f"h{k}"))
        if k == 0 and rng.random() < 0.3:
            C = rng.standard_normal((1, n))
            cons.append(Equality(C, C @ x0, f"e{k}"))
        soft = []
        if rng.random() < 0.6:
            Gs = rng.standard_normal((int(rng.integers(1, n + 1)), n))
            soft.append(Inequality(Gs, Gs @ x0 - rng.uniform(0, 1, Gs.shape[0]), f"s{k}"))
        levels.append(Level(objectives, cons, soft, f"L{k}"))
    return levels, n


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hierarchies())
def test_kkt_conditions_hold_at_every_level(case: tuple[list[Level], int]) -> None:
    levels, n = case
    res = solve_hierarchy(levels, n, regularization=REG)
    assert res.success, [(lv.status, lv.detail) for lv in res.levels]
    assert_kkt(levels, res, tol=1e-5)
    for k in range(len(levels)):  # priorities: the final x is optimal for every level
        assert level_cost(levels[k], res.x) <= res.levels[k].cost * (1 + 1e-6) + 1e-7
