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
from teleop.common.control.mpsmc import MPSMC, Impedance, MPSMCConfig, PositionTask, TorqueLimit
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.sim.mpsmc_sim import TARGET, build_controller, get_scenario
from teleop.common.sim.plants.planar4 import Q0, planar4_plant


def _close(a: np.ndarray, b: np.ndarray, rel: float) -> bool:
    scale = max(float(np.max(np.abs(a), initial=0.0)), 1.0)
    return bool(np.max(np.abs(a - b), initial=0.0) <= rel * scale)


def _sec37(kernel: str, hierarchy: str) -> MPSMC:
    sc = get_scenario("3.7.1-regulation")
    ctrl, t0, _, _ = build_controller(sc, next(v for v in sc.variants if v.name == "mpsmc"))
    ctrl.config = replace(ctrl.config, kernel=kernel, hierarchy=hierarchy)
    # torque limits the closed loop reaches (as bench_mpsmc's Sec. 3.7 set-up)
    ctrl.limits = (TorqueLimit.symmetric(500.0, 4, sliding_share=True),)
    t0.set_reference(TARGET)
    return ctrl


def _sync(dst: MPSMC, src: MPSMC) -> None:
    """The controller state of ``src`` copied into ``dst`` (q̇_0, ∫u, the residual integrals,
    the task manifold's δ and Σ_i)."""
    dst._nominal.value = src._nominal.value.copy()
    dst._sta.integral = src._sta.integral.copy()
    dst._res_int = [x.copy() for x in src._res_int]
    dst._delta_prev = src._delta_prev.copy()
    dst._sigma_int = [x.copy() for x in src._sigma_int]


@pytest.mark.parametrize("hierarchy", ["cascade", "daqp"])
def test_native_task_manifold_tick_equals_the_numpy_tick(hierarchy: str) -> None:
    """Tick by tick from the numpy controller's state: the manifold (Σ_q, every Σ_i) and
    v_smc to 1e-10; v_0 and τ to 1e-6. The looser bound is the numpy closed form's own: on
    this controller the lower-task damping of the second level takes the last free
    directions, so the third level's A P is rounding noise (singular values ~1e-15, all
    kept by the relative rank cut 1e-9 s_max) and adds ~1e-7 of noise to v_0, a different
    noise with the kernel's SVD (measured: 1e-7 at worst; the manifold 2e-13)."""
    a, b = _sec37("numpy", hierarchy), _sec37("native", hierarchy)
    assert a.config.manifold == b.config.manifold == "task" and b.config.null_space_sliding
    plant = planar4_plant()
    plant.reset(Q0)
    qp = 0
    for k in range(700):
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
    assert qp > 50  # ticks that need the QP: the numpy cascade, or DAQP in the kernel
    # the kernel ran every closed-form tick, and with DAQP every tick (finish() included)
    assert b._native.ticks == (700 if hierarchy == "daqp" else 700 - qp)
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


def test_task_manifold_without_ism_or_adaptation_is_refused_by_native() -> None:
    est = RobotModel.panda()
    for off in ({"ism": False}, {"adaptation": False}):
        imp = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3))
        cfg = replace(MPSMCConfig(kernel="native").with_variant("mpsmc"), **off)
        with pytest.raises(ConfigError, match="manifold 'task' without ism and adaptation") as ei:
            MPSMC(est, cfg, [imp], [TorqueLimit(-est.effort, est.effort, 7)])
        assert ei.value.key == "kernel"
