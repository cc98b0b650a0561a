"""The MPSMC controller: closed forms (3.15)/(3.64), inverse dynamics (3.2), statuses, safety."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from teleop.common.control.mpsmc import (
    MPSMC,
    Impedance,
    LinearInequality,
    MPSMCConfig,
    OrientationTask,
    PositionTask,
    StribeckFriction,
    TorqueLimit,
)
from teleop.common.errors import ConfigError
from teleop.common.sim.plants.planar4 import (
    EE_FRAME,
    JOINT3_FRAME,
    Q0,
    planar4_friction_estimate,
    planar4_model,
    planar4_plant,
)


def _tasks():
    t0 = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy", name="T0")
    t1 = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z", name="T1")
    t2 = PositionTask(JOINT3_FRAME, Impedance(1.0, 10.0, 10.0, dim=2), "xy", name="T2")
    t0.set_reference([2.0, 3.0])
    t1.set_reference(OrientationTask.planar(0.0))
    t2.set_reference([-1.0, 2.5])
    return t0, t1, t2


def _pinv_hierarchy(As, bs):
    """Closed-form hierarchy (2.1)/(3.64): v = Σ (A_i P_{i-1})⁺ (b_i - A_i v_{i-1})."""
    n = As[0].shape[1]
    v, P = np.zeros(n), np.eye(n)
    for A, b in zip(As, bs):
        AP = A @ P
        v = v + np.linalg.pinv(AP, rcond=1e-10) @ (b - A @ v)
        P = P - np.linalg.pinv(AP, rcond=1e-10) @ AP
    return v


@pytest.mark.parametrize("fast", [False, True])
def test_unconstrained_hierarchy_is_the_closed_form(fast):
    model = planar4_model()
    t0, t1, t2 = _tasks()
    cfg = MPSMCConfig(lower_task_damping=0.0, qp_regularization=1e-9, closed_form_fast_path=fast)
    ctrl = MPSMC(model, cfg, [t0, t1, t2])
    q, v = Q0 + 0.1, np.array([0.2, -0.1, 0.3, 0.0])
    out = ctrl.step(q, v)
    kin = model.compute(q, v)
    terms = [t.terms(kin) for t in (t0, t1, t2)]
    # level 0 alone: v_eq of (3.15) on the row space of J_0
    veq = np.linalg.pinv(terms[0].J) @ np.linalg.solve(t0.impedance.M, terms[0].b)
    np.testing.assert_allclose(terms[0].J @ out.v0, terms[0].J @ veq, atol=1e-6)
    expected = _pinv_hierarchy([tt.A for tt in terms], [tt.b for tt in terms])
    np.testing.assert_allclose(out.v0, expected, atol=1e-4)  # measured 1e-6 (QP), 1e-12 (closed form)
    assert out.status == "ok"
    assert out.qp_status == (("closed-form",) if fast else ("optimal",)) * 3
    assert (out.qp is None) == fast
    np.testing.assert_allclose(out.task_residual[0], 0.0, atol=1e-6)  # impedance met nominally


def test_fast_path_equals_the_cascade_and_yields_to_it_when_a_limit_acts():
    model = planar4_model()
    q, v = Q0 + 0.1, np.array([0.2, -0.1, 0.3, 0.0])
    outs = {}
    for fast in (False, True):
        t0, t1, t2 = _tasks()
        t2.weight = 0.3  # two weighted objectives (and the damping rows) in one level
        ctrl = MPSMC(model, MPSMCConfig(closed_form_fast_path=fast), [t0, [t1, t2]],
                     [TorqueLimit.symmetric(1e4, 4)])
        outs[fast] = ctrl.step(q, v)
    assert outs[True].qp is None and outs[False].qp is not None
    np.testing.assert_allclose(outs[True].v0, outs[False].v0, atol=1e-4)  # measured 3e-6
    t0, t1, t2 = _tasks()
    ctrl = MPSMC(model, MPSMCConfig(), [t0, [t1, t2]], [TorqueLimit.symmetric(100.0, 4)])
    out = ctrl.step(q, v)  # gravity alone needs ~350 N m on joint 2: the limit acts
    assert out.qp is not None and out.qp_status == ("optimal", "optimal")
    assert np.abs(out.tau).max() <= 100.0 + 1e-6
    assert np.any(np.abs(out.qp.dual("torque", level=0)) > 0)


def test_inverse_dynamics_3_2_and_standard_impedance():
    model = planar4_model()
    t0, t1, t2 = _tasks()
    fr = planar4_friction_estimate()
    ctrl = MPSMC(model, MPSMCConfig(sliding=False, manifold="task"), [t0, t1, t2], friction=fr)
    q, v, f = Q0, np.array([0.1, 0.0, -0.2, 0.3]), np.array([1.5, -0.5])
    out = ctrl.step(q, v, f_ext=f)
    kin = model.compute(q, v)
    J = kin.jacobian(EE_FRAME)[:2]
    expected = kin.M @ out.v0 + kin.h + fr.torque(v) - J.T @ f
    np.testing.assert_allclose(out.tau, expected, atol=1e-9)
    assert not np.any(out.v_smc) and not np.any(out.sigma_q)
    # a virtual force (haptic feedback of (4.5)) enters the impedance, not the cancellation
    ctrl2 = MPSMC(model, MPSMCConfig(sliding=False, manifold="task"), list(_tasks()), friction=fr)
    out2 = ctrl2.step(q, v, f_ext=f, f_virtual=np.array([-1.0, 0.5]))
    tt = ctrl2.impedance_task.terms(kin)
    np.testing.assert_allclose(tt.residual(out2.v0), 0.0, atol=1e-5)  # impedance sees f + f_virtual (ε bias 3e-6)
    np.testing.assert_allclose(ctrl2.impedance_task.force, f + [-1.0, 0.5])
    np.testing.assert_allclose(out2.tau, kin.M @ out2.v0 + kin.h + fr.torque(v) - J.T @ f, atol=1e-9)


def test_first_tick_is_on_the_manifold_with_ism():
    model = planar4_model()
    ctrl = MPSMC(model, MPSMCConfig(manifold="task"), list(_tasks()))
    out = ctrl.step(Q0, np.zeros(4))
    assert np.all(out.sigma_q == 0) and np.all(out.v_smc == 0)
    no_ism = MPSMC(model, MPSMCConfig(manifold="task", ism=False), list(_tasks()))
    out = no_ism.step(Q0, np.zeros(4))
    # σ_0(t_0) = D e(t_0) = 4 (x0 - target): the reaching phase starts from it
    np.testing.assert_allclose(out.task_sigma[0], 4 * (np.array([0.8966, -0.5176]) - [2.0, 3.0]), atol=1e-3)
    assert np.linalg.norm(out.v_smc) > 10


def test_sliding_share_keeps_the_total_torque_in_bounds():
    model = planar4_model()
    plant = planar4_plant()
    plant.reset(Q0)
    for share, check in ((True, True), (False, False)):
        plant.reset(Q0)
        ctrl = MPSMC(model, MPSMCConfig(manifold="task", clip_torque=False), list(_tasks()),
                     [TorqueLimit.symmetric(500.0, 4, sliding_share=share)], friction=planar4_friction_estimate())
        worst = 0.0
        for k in range(150):
            out = ctrl.step(plant.q, plant.v)
            worst = max(worst, float(np.abs(out.tau_requested).max()))
            plant.step(out.tau)
        if check:
            assert worst <= 500.0 + 1e-3  # measured 500.0000
        else:
            assert worst > 550.0  # measured ~1900 N m in 0.6 s


def test_infeasible_limits_are_relaxed_then_fall_back(caplog):
    model = planar4_model()
    # v0_1 <= -1 and v0_1 >= 1 together: no solution
    bad = LinearInequality(np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0]]), [-1.0, -1.0], name="contradiction")
    ctrl = MPSMC(model, MPSMCConfig(), list(_tasks()), [bad])
    out = ctrl.step(Q0, np.zeros(4))
    assert out.status == "relaxed" and np.all(np.isfinite(out.tau))
    bad.relaxable = False
    ctrl = MPSMC(model, MPSMCConfig(fallback_damping=30.0), list(_tasks()), [bad])
    v = np.array([0.5, 0.0, -0.5, 0.0])
    with caplog.at_level(logging.WARNING, logger="teleop.common.control.mpsmc.controller"):
        out = ctrl.step(Q0, v)
    assert out.status == "fallback" and out.qp_status[0] in ("infeasible", "failed")
    np.testing.assert_allclose(out.tau, model.compute(Q0, v).g - 30.0 * v)  # documented safe command
    assert any("fallback" in r.getMessage() for r in caplog.records)
    assert ctrl.status_counts["fallback"] == 1


def test_manifold_restarts_after_a_fallback():
    model = planar4_model()
    ctrl = MPSMC(model, MPSMCConfig(), list(_tasks()), [])
    ctrl.step(Q0, np.zeros(4))
    ctrl.step(Q0, np.array([0.3, 0, 0, 0]))  # Σ_q != 0 now
    ctrl.limits = (LinearInequality(np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0]]), [-1.0, -1.0]),)
    ctrl.limits[0].relaxable = False
    assert ctrl.step(Q0, np.zeros(4)).status == "fallback"
    ctrl.limits = ()
    out = ctrl.step(Q0, np.array([0.7, 0, 0, 0]))
    assert out.status == "ok" and np.all(out.sigma_q == 0)  # new t_0


def test_clipping_and_reported_request():
    model = planar4_model()
    ctrl = MPSMC(model, MPSMCConfig(), list(_tasks()), [TorqueLimit.symmetric(50.0, 4)])
    out = ctrl.step(Q0, np.zeros(4))
    assert np.abs(out.tau).max() <= 50.0 + 1e-9


def test_same_inputs_same_outputs():
    model = planar4_model()
    runs = []
    for _ in range(2):
        plant = planar4_plant()
        plant.reset(Q0)
        ctrl = MPSMC(model, MPSMCConfig(manifold="task"), list(_tasks()), friction=planar4_friction_estimate())
        taus = []
        for _ in range(50):
            out = ctrl.step(plant.q, plant.v)
            plant.step(out.tau)
            taus.append(out.tau)
        runs.append(np.array(taus))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_construction_checks():
    model = planar4_model()
    with pytest.raises(ConfigError, match="k1"):
        MPSMC(model, MPSMCConfig(k1=(1.0, 2.0)), list(_tasks()))
    with pytest.raises(ConfigError, match="friction"):
        MPSMC(model, MPSMCConfig(), list(_tasks()), friction=StribeckFriction([1.0], [1.0], [1.0], [1.0]))
    with pytest.raises(ConfigError, match="qp_solver"):
        MPSMC(model, MPSMCConfig(qp_solver="no-such-solver"), list(_tasks()))
    with pytest.raises(ConfigError):
        MPSMC(model, MPSMCConfig(), [])
    t0, t1, t2 = _tasks()
    with pytest.raises(ConfigError, match="name"):
        MPSMC(model, MPSMCConfig(), [t0, t0])
    assert "MPSMC(" in repr(MPSMC(model, MPSMCConfig(), [t0, [t1, t2]]))
