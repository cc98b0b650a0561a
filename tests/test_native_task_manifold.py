"""The compiled tick on the task manifold of Sec. 3.7 (3.61)-(3.62), ``kernel = "native"``.

The kernel accumulates each task's integral manifold Σ_i += M_i J_i Δδ and combines the
levels' M_i⁻¹ Σ_i by the null-space recursion of :func:`~teleop.common.control.mpsmc.sliding.null_space_sum`;
it must follow the numpy tick on the Sec. 3.7 controller (the regulation scenario's MPSMC
variant, the planar 4-DoF arm, three priority levels), with Σ_q, every Σ_i and the state
it leaves; ticks that need the QP go through the numpy cascade (the manifold updated
there once) or, with ``hierarchy = "daqp"``, stay in the kernel.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from teleop.common.control.mpsmc import MPSMC, TorqueLimit
from teleop.common.errors import ConfigError
from teleop.common.sim.mpsmc_sim import TARGET, build_controller, get_scenario
from teleop.common.sim.plants.planar4 import Q0, planar4_plant


def _close(a: np.ndarray, b: np.ndarray, rel: float) -> bool:
    scale = max(float(np.max(np.abs(a), initial=0.0)), 1.0)
    return bool(np.max(np.abs(a - b), initial=0.0) <= rel * scale)


def _sec37(kernel: str, hierarchy: str, scenario: str = "3.7.1-regulation", variant: str = "mpsmc",
           reach_limits: bool = True) -> MPSMC:
    """A Sec. 3.7 controller (``teleop sim``'s) on ``kernel``; ``reach_limits``: 500 N m
    torque limits with the sliding share, which the closed loop reaches (bench_mpsmc's)."""
    sc = get_scenario(scenario)
    ctrl, t0, _, _ = build_controller(sc, next(v for v in sc.variants if v.name == variant), kernel=kernel,
                                      hierarchy=hierarchy)
    if reach_limits:
        ctrl.limits = (TorqueLimit.symmetric(500.0, 4, sliding_share=True),)
    t0.set_reference(TARGET)
    return ctrl


def _sync(dst: MPSMC, src: MPSMC) -> None:
    """The controller state of ``src`` copied into ``dst`` (q̇_0, ∫u, the residual integrals,
    the task manifold's δ, Σ_i and σ_0(t_0))."""
    dst._nominal.value = src._nominal.value.copy()
    dst._sta.integral = src._sta.integral.copy()
    dst._res_int = [x.copy() for x in src._res_int]
    dst._delta_prev = src._delta_prev.copy()
    dst._sigma_int = [x.copy() for x in src._sigma_int]
    dst._sigma0 = [x.copy() for x in src._sigma0]


CASES = [  # (scenario, variant, 500 N m torque limits, hierarchy, ticks that need the QP at least)
    ("3.7.1-regulation", "mpsmc", True, "cascade", 50),  # measured 87 of 500
    ("3.7.1-regulation", "mpsmc", True, "daqp", 50),  # 92
    ("3.7.1-regulation", "mpsmc-no-ism", True, "cascade", 200),  # 442
    ("3.7.1-regulation", "mpsmc-no-null-space", True, "daqp", 50),  # 75
    ("3.7.3-joint-limits", "no-adaptation", False, "daqp", 200),  # 313: the joint limits
    ("3.7.2-contact", "regulation", False, "cascade", 20),  # 42: the forbidden box
    ("3.7.2-contact", "tracking", False, "daqp", 20),  # 42
    ("3.7.4-delay-contact", "delay", False, "daqp", 20),  # 42
]


@pytest.mark.parametrize(("scenario", "variant", "reach", "hierarchy", "min_qp"), CASES)
def test_native_task_manifold_tick_equals_the_numpy_tick(scenario: str, variant: str, reach: bool,
                                                         hierarchy: str, min_qp: int) -> None:
    """Tick by tick from the numpy controller's state: the manifold (Σ_q, every Σ_i) and
    v_smc to 1e-10; v_0 and τ to 1e-6. The looser bound is the numpy closed form's own: on
    this controller the lower-task damping of the second level takes the last free
    directions, so the third level's A P is rounding noise (singular values ~1e-15, all
    kept by the relative rank cut 1e-9 s_max) and adds ~1e-7 of noise to v_0, a different
    noise with the kernel's SVD (measured: 1e-7 at worst; the manifold 2e-13)."""
    a = _sec37("numpy", hierarchy, scenario, variant, reach)
    b = _sec37("native", hierarchy, scenario, variant, reach)
    assert a.config.manifold == b.config.manifold == "task"
    plant = planar4_plant()
    plant.reset(Q0)
    qp = 0
    n = 500
    for k in range(n):
        q, v = plant.q, plant.v
        if k:
            _sync(b, a)
        oa, ob = a.step(q, v), b.step(q, v)
        assert oa.status == ob.status and oa.qp_status == ob.qp_status, k
        for name, rel in (("sigma_q", 1e-10), ("v_smc", 1e-10), ("v0", 1e-6), ("tau", 1e-6), ("tau_requested", 1e-6)):
            assert _close(getattr(oa, name), getattr(ob, name), rel), (k, name, getattr(oa, name), getattr(ob, name))
        assert len(oa.task_sigma) == len(ob.task_sigma) == 3
        for x, y in zip(oa.task_sigma, ob.task_sigma, strict=True):
            assert _close(x, y, 1e-10), k
        qp += oa.qp is not None
        plant.step(oa.tau)
    assert np.abs(oa.sigma_q).max() > 1e-6  # a live manifold, not zeros
    assert qp >= min_qp  # ticks that need the QP: the numpy cascade, or DAQP in the kernel
    # the kernel ran every closed-form tick, and with DAQP every tick (finish() included)
    assert b._native.ticks == (n if hierarchy == "daqp" else n - qp)
    assert b._native.qp_ticks == (qp if hierarchy == "daqp" else 0)


@pytest.mark.parametrize("hierarchy", ["cascade", "daqp"])
def test_native_task_manifold_closed_loop_follows_the_numpy_one(hierarchy: str) -> None:
    """Each controller on its own plant for 4 s (the kernel's own state throughout, QP ticks
    in between): the same statuses, and joint trajectories within 1e-6 rad (measured:
    1e-8 after 700 ticks, 1e-7 after 1500)."""
    a, b = _sec37("numpy", hierarchy), _sec37("native", hierarchy)
    pa, pb = planar4_plant(), planar4_plant()
    pa.reset(Q0)
    pb.reset(Q0)
    for k in range(1000):
        oa, ob = a.step(pa.q, pa.v), b.step(pb.q, pb.v)
        assert oa.status == ob.status and (oa.qp is None) == (ob.qp is None), k
        pa.step(oa.tau)
        pb.step(ob.tau)
        assert np.abs(pa.q - pb.q).max() < 1e-6, k
    assert np.abs(pa.q - Q0).max() > 0.1  # it moved
    assert a.status_counts == b.status_counts


@pytest.mark.parametrize("scenario", ["3.7.1-regulation", "3.7.2-contact"])
def test_teleop_sim_runs_the_native_kernel(scenario: str) -> None:
    """``run_scenario(kernel="native")`` (``teleop sim --kernel native``): every variant on
    the kernel (the wall and forbidden box of 3.7.2 included), with metrics within 1e-5 of
    numpy's (relative) and the same tick statuses."""
    from teleop.common.sim.mpsmc_sim import run_scenario

    a = run_scenario(scenario, 1.0)
    b = run_scenario(scenario, 1.0, kernel="native", hierarchy="cascade")
    assert set(a) == set(b) and len(a) >= 2
    for name in a:
        assert a[name].statuses == b[name].statuses, name
        for key in ("ee_err_max", "ee_err_final", "phi_err_final", "tau_max", "sigma_rms", "forbidden_violation"):
            x, y = a[name].metrics[key], b[name].metrics[key]
            assert abs(x - y) <= 1e-5 * max(abs(x), 1e-3), (name, key, x, y)


def test_a_limit_the_kernel_lacks_is_refused_at_construction() -> None:
    from teleop.common.control.mpsmc import LinearInequality

    ctrl = _sec37("numpy", "cascade")
    with pytest.raises(ConfigError, match="LinearInequality") as ei:
        MPSMC(ctrl.model, replace(ctrl.config, kernel="native"), [ctrl.levels[0], ctrl.levels[1], ctrl.levels[2]],
              [LinearInequality(np.eye(4), np.ones(4))])
    assert ei.value.key == "kernel"
