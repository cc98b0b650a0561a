"""The hierarchy in one DAQP call (``teleop.common.control.lexqp``, ``hierarchy = "daqp"``).

* small hierarchies with known optima: priorities, a level whose rows have different
  norms (what the lifting into residual variables is for), hard and soft inequalities,
  an infeasible first level, malformed input;
* random hierarchies against the cascade of :func:`solve_hierarchy`: never worse in the
  lexicographic order of the level costs, feasible;
* the MPSMC's own QP ticks (the 4-DoF two-level arm of bench_mpsmc): the same v_0 as the
  cascade to ~ε on almost every tick, better where they differ;
* the compiled tick with ``hierarchy = "daqp"`` (the kernel fills the lifted rows) equals
  the numpy tick with the same hierarchy to rounding, and keeps QP ticks in the kernel;
* config: the key is validated, and a missing daqp is a ConfigError on ``hierarchy``.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from teleop.common.control.hqp import Equality, Inequality, LeastSquares, Level, solve_hierarchy
from teleop.common.control.lexqp import LexicographicHQP, solve_lexicographic
from teleop.common.control.mpsmc import MPSMC, Impedance, MPSMCConfig, PositionTask
from teleop.common.errors import ConfigError, QPError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_native_kernel import _close, _panda_pair  # noqa: E402


def _ls(A, b, w=1.0, name=""):
    return LeastSquares(np.atleast_2d(np.asarray(A, dtype=float)), np.atleast_1d(np.asarray(b, dtype=float)), w, name)


def test_a_lower_level_uses_only_the_freedom_left() -> None:
    # level 0: x1 + x2 = 1; level 1: x1 = 2, x2 = 0 -> min (x1-2)^2 + x2^2 on the line: (1.5, -0.5)
    res = solve_lexicographic([Level([_ls([[1, 1]], [1])]), Level([_ls(np.eye(2), [2, 0])])], 2)
    assert res.success and [lv.status for lv in res.levels] == ["optimal", "optimal"]
    assert np.allclose(res.x, [1.5, -0.5], atol=1e-9)
    assert res.levels[0].cost == pytest.approx(0.0, abs=1e-12)
    assert res.levels[1].cost == pytest.approx(0.5, rel=1e-8)


def test_rows_of_different_norms_are_weighted_as_written() -> None:
    # one level, 10 x = 10 and x = 0: least squares gives 100/101. DAQP's own soft rows are
    # unit-normed (they would give 1/2); the residual variables keep ||A x - b||^2.
    res = solve_lexicographic([Level([_ls([[10.0]], [10.0]), _ls([[1.0]], [0.0])])], 1)
    assert res.x[0] == pytest.approx(100.0 / 101.0, rel=1e-9)
    # and a weight is a weight: 4 (x - 1)^2 + x^2 -> 4/5
    res = solve_lexicographic([Level([_ls([[1.0]], [1.0], 4.0), _ls([[1.0]], [0.0])])], 1)
    assert res.x[0] == pytest.approx(0.8, rel=1e-9)
    assert res.levels[0].cost == pytest.approx(4 * 0.04 + 0.64, rel=1e-8)


def test_hard_rows_bind_and_equalities_hold() -> None:
    lv0 = Level([_ls([[1, 0]], [3.0])], [Inequality(np.array([[1.0, 0.0]]), np.array([1.0]), "cap"),
                                         Equality(np.array([[0.0, 1.0]]), np.array([2.0]), "pin")])
    res = solve_lexicographic([lv0], 2)
    assert np.allclose(res.x, [1.0, 2.0], atol=1e-9)
    assert res.levels[0].cost == pytest.approx(4.0, rel=1e-8)


def test_soft_rows_keep_their_optimal_slack_below() -> None:
    # level 0: hard x <= 1, soft x >= 2 (slack 1 at best); level 1 wants x = 0 but may not
    # worsen level 0's slack
    lv0 = Level([], [Inequality(np.array([[1.0]]), np.array([1.0]), "cap")],
                [Inequality(np.array([[-1.0]]), np.array([-2.0]), "reach")])
    res = solve_lexicographic([lv0, Level([_ls([[1.0]], [0.0])])], 1)
    assert res.x[0] == pytest.approx(1.0, abs=1e-8)
    assert np.allclose(res.levels[0].slack, [1.0], atol=1e-8)
    assert res.levels[1].cost == pytest.approx(1.0, rel=1e-7)


def test_infeasible_hard_rows_are_reported_like_the_cascade() -> None:
    lv0 = Level([_ls([[1.0]], [0.0])], [Inequality(np.array([[1.0], [-1.0]]), np.array([1.0, -2.0]), "box")])
    res = solve_lexicographic([lv0, Level([_ls([[1.0]], [0.0])])], 1)
    assert not res.success and res.x is None
    assert [lv.status for lv in res.levels] == ["infeasible", "skipped"]
    casc = solve_hierarchy([lv0, Level([_ls([[1.0]], [0.0])])], 1)
    assert [lv.status for lv in casc.levels] == ["infeasible", "skipped"]


def test_an_optimal_exit_that_breaks_a_hard_row_goes_to_the_cascade() -> None:
    """DAQP's answer is checked, not trusted: a z that breaks a limit row is handed over."""
    lex = LexicographicHQP()
    real = lex._solve

    def off_by_one(*args, **kw):
        z, fval, flag, info = real(*args, **kw)
        z = z.copy()
        z[0] += 1.0  # x = 2 breaks x <= 1
        return z, fval, flag, info

    lex._solve = off_by_one
    lv0 = Level([_ls([[1.0]], [3.0])], [Inequality(np.array([[1.0]]), np.array([1.0]), "cap")])
    res = lex.solve([lv0], 1)
    assert lex.handed_over == 1
    assert "solved by the cascade" in res.levels[0].detail
    assert res.success and res.x[0] == pytest.approx(1.0, abs=1e-7)


def test_malformed_hierarchies_are_refused() -> None:
    with pytest.raises(QPError, match="empty"):
        solve_lexicographic([], 2)
    with pytest.raises(QPError, match="first level only"):
        solve_lexicographic([Level([_ls([[1.0]], [0.0])]),
                             Level([], [Inequality(np.array([[1.0]]), np.array([1.0]), "late")])], 1)
    with pytest.raises(QPError, match="columns"):
        solve_lexicographic([Level([_ls([[1.0, 2.0]], [0.0])])], 3)
    with pytest.raises(QPError, match="expected Level"):
        solve_lexicographic(["level"], 1)  # type: ignore[list-item]


def _lex_not_worse(a: list[float], b: list[float], tol: float = 1e-5, floor: float = 1e-12) -> bool:
    """Level costs ``a`` no worse than ``b`` in the lexicographic order: levels within
    ``floor + tol·|b|`` count as equal (both solvers regularise each level slightly)."""
    for x, y in zip(a, b, strict=True):
        band = floor + tol * abs(y)
        if x < y - band:
            return True  # strictly better at this level: lower ones may be anything
        if x > y + band:
            return False
    return True


@pytest.mark.parametrize("seed", range(12))
def test_random_hierarchies_never_worse_than_the_cascade(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    G = rng.standard_normal((8, n))
    h = rng.uniform(0.05, 1.0, 8)  # x = 0 is feasible, some rows bind
    levels = [
        Level([_ls(rng.standard_normal((2, n)), rng.standard_normal(2) * 3, name="t0")], [Inequality(G, h, "box")]),
        Level([_ls(rng.standard_normal((3, n)), rng.standard_normal(3) * 3, name="t1")]),
        Level([_ls(rng.standard_normal((3, n)), rng.standard_normal(3) * 3, 0.5, name="t2")]),
    ]
    lex = solve_lexicographic(levels, n)
    casc = solve_hierarchy(levels, n, regularization=1e-9)
    assert lex.success and casc.success
    assert np.max(G @ lex.x - h) <= 1e-7
    costs = lambda x: [sum(o.weight * float(np.sum((o.A @ x - o.b) ** 2)) for o in lv.objectives) for lv in levels]
    # both solve each level with a small Tikhonov term (the cascade's ε = 1e-9, DAQP's
    # rho_soft = 1e-7 on the lifted variables): a level may differ by ~1e-7 ||x||^2
    assert _lex_not_worse(costs(lex.x), costs(casc.x)), (costs(lex.x), costs(casc.x))
    assert np.allclose([lv.cost for lv in lex.levels], costs(lex.x), rtol=1e-7, atol=1e-9)


def _planar_pair(hierarchies=("cascade", "daqp"), kernels=("numpy", "numpy")):
    from teleop.common.sim.mpsmc_sim import two_level_controller
    from teleop.common.sim.plants.planar4 import Q0, planar4_plant

    ctrls = [two_level_controller(MPSMCConfig(hierarchy=h, kernel=k)) for h, k in zip(hierarchies, kernels, strict=True)]
    plant = planar4_plant()
    plant.reset(Q0)
    return ctrls, plant


def test_mpsmc_qp_ticks_match_the_cascade_and_are_never_worse() -> None:
    """The same QP ticks solved both ways: v_0 within 1e-4 relative on at least 95 % of them
    (the difference is the cascade's ε = 1e-6 at every level); where they differ more, the
    lexicographic solution has the lower cost at the first level that differs: the cascade
    held torque rows whose multiplier only its ε term made positive, or left the first
    level's cost at ~1e-7 (its ε bias) where DAQP's is ~0."""
    (ctrl, _), plant = _planar_pair(("cascade", "cascade"))
    lex = LexicographicHQP()
    close = far = 0
    for _ in range(1200):
        levels_seen = []
        orig = ctrl._hqp
        ctrl._hqp = lambda lv, orig=orig: (levels_seen.append(lv), orig(lv))[1]  # type: ignore[method-assign]
        out = ctrl.step(plant.q, plant.v, f_ext=np.zeros(2))
        ctrl._hqp = orig  # type: ignore[method-assign]
        plant.step(out.tau)
        for levels in levels_seen:
            a, b = out.qp, lex.solve(levels, ctrl.nv)
            assert b.success and a.success
            err = np.linalg.norm(a.x - b.x) / max(1.0, np.linalg.norm(a.x))
            if err <= 1e-4:
                close += 1
            else:
                far += 1
                assert _lex_not_worse([lv.cost for lv in b.levels], [lv.cost for lv in a.levels])
    assert close + far >= 50, "the run did not reach the torque limits"
    assert close >= 0.95 * (close + far), (close, far)


def test_mpsmc_with_daqp_holds_the_torque_limits_in_closed_loop() -> None:
    (ctrl, _), plant = _planar_pair(("daqp", "daqp"))
    qp = 0
    for _ in range(800):
        out = ctrl.step(plant.q, plant.v, f_ext=np.zeros(2))
        assert out.status == "ok"
        assert np.all(np.abs(out.tau) <= 500.0 + 1e-9)
        qp += out.qp is not None
        plant.step(out.tau)
    assert qp > 20
    assert ctrl._lex is not None and ctrl._lex.handed_over == 0


def _run_daqp_pair(ctrls, plant, ticks, force, rel) -> int:
    a, b = ctrls
    qp = 0
    for k in range(ticks):
        f = force()
        oa = a.step(plant.q, plant.v, f_ext=f, f_virtual=0.1 * f if f.shape == (3,) else None)
        ob = b.step(plant.q, plant.v, f_ext=f, f_virtual=0.1 * f if f.shape == (3,) else None)
        assert oa.status == ob.status and oa.qp_status == ob.qp_status, k
        for name in ("tau", "tau_requested", "v0", "v_smc", "sigma_q"):
            assert _close(getattr(oa, name), getattr(ob, name), rel), (k, name)
        for x, y in zip(oa.task_residual + oa.task_error, ob.task_residual + ob.task_error, strict=True):
            assert _close(x, y, rel), k
        qp += oa.qp is not None
        plant.step(oa.tau)
    # every tick, QP ticks included, went through the compiled kernel
    assert b._native.ticks == ticks and b._native.qp_ticks == qp
    return qp


def test_native_kernel_with_daqp_equals_the_numpy_tick_on_the_planar_arm() -> None:
    ctrls, plant = _planar_pair(("daqp", "daqp"), ("numpy", "native"))
    qp = _run_daqp_pair(ctrls, plant, 600, lambda: np.zeros(2), 1e-9)  # measured: 5e-11
    assert qp > 20


def test_native_kernel_with_daqp_equals_the_numpy_tick_on_the_panda() -> None:
    ctrls, plant, push = _panda_pair(effort_scale=0.25)  # tight torque limits: most ticks need the QP
    for c in ctrls:
        c.config = replace(c.config, hierarchy="daqp")
    qp = _run_daqp_pair(ctrls, plant, 300, lambda: push.force.copy(), 1e-8)  # measured: 8e-10
    assert qp > 100


def test_hierarchy_key_is_validated() -> None:
    with pytest.raises(ConfigError) as ei:
        MPSMCConfig(hierarchy="osqp")
    assert ei.value.key == "hierarchy"


def test_missing_daqp_is_a_config_error(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "daqp", None)  # import raises ImportError
    from teleop.common.control.robot_model import RobotModel

    est = RobotModel.panda()
    imp = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3))
    with pytest.raises(ConfigError, match="daqp") as ei:
        MPSMC(est, MPSMCConfig(hierarchy="daqp"), [imp])
    assert ei.value.key == "hierarchy"
    MPSMC(est, MPSMCConfig(), [imp])  # the cascade does not need it


def test_arm_option_hierarchy_is_validated() -> None:
    from teleop.common.stations.arm import ArmOptions

    with pytest.raises(ConfigError) as ei:
        ArmOptions.from_table({"hierarchy": "osqp"}, "slave.options")
    assert ei.value.key == "slave.options.hierarchy"
    assert ArmOptions.from_table({"hierarchy": "daqp"}, "slave.options").hierarchy == "daqp"


def test_the_kernel_finishes_only_a_step_that_waits_for_its_v0() -> None:
    ctrls, plant = _planar_pair(("daqp", "daqp"), ("numpy", "native"))
    b = ctrls[1]
    with pytest.raises(RuntimeError, match="no step waiting"):
        b._native._k.finish(np.zeros(4), b._nominal.value, b._sta.integral)
    with pytest.raises(ValueError, match="bind_qp"):
        b._native._k.bind_qp(np.zeros((3, 4)), np.zeros(3), np.zeros(3))  # fewer rows than the hierarchy's
