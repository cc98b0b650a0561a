"""The opt-in compiled MPSMC tick (``kernel = "native"``) against the numpy path.

The numpy path is the reference (its lockstep results are pinned bit for bit by
``test_lockstep_golden.py``); the native kernel must give the same results to rounding:

* per tick, the two controllers fed the same measured states: torques within 1e-9
  relative, every other output (v_0, v_smc, Σ_q, residuals, errors) likewise;
* on ticks where the closed form fails a limit row the native controller runs the
  numpy QP cascade, with the same result;
* in closed loop, both arm stations of ``sec4_7_arm`` in lockstep for 1.2 s at 1 kHz
  (the golden run's set-up: approach, contact with the slab): joint and TCP
  trajectories within 1e-9 (rad, m), torques within 1e-9 relative;
* a kernel that is not built or cannot serve the controller is a ConfigError on the
  ``kernel`` key, never a silent numpy run.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from teleop.common.control.mpsmc import (
    MPSMC,
    Impedance,
    JointPositionLimit,
    JointTask,
    MPSMCConfig,
    OrientationTask,
    PositionTask,
    StribeckFriction,
    TorqueLimit,
)
from teleop.common.control.mpsmc import native
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError
from teleop.common.sim.plants.arm import arm_plant
from teleop.common.sim.plants.contact import SiteForce

ROOT = Path(__file__).resolve().parent.parent
ARM = str(ROOT / "deploy" / "scenarios" / "sec4_7_arm.toml")
Q0 = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])


def _panda_pair(kernel_b: str = "native", *, effort_scale: float = 1.0, friction: bool = True, law: str = "unit_vector",
                delay: int = 0, sliding: bool = True, clip: bool = True):
    """Two identical 7-DoF controllers (numpy, and ``kernel_b``), the plant and its push."""
    true = RobotModel.panda()
    est = true.perturbed(0.2, seed=3)
    tc = np.array([0.8] * 4 + [0.4] * 3)
    fr = StribeckFriction(np.full(7, 0.2), tc, 1.5 * tc, np.full(7, 10.0), smoothing=0.05)
    push = SiteForce("ee", lambda t: np.array([0.0, 0.0, 10.0]) if 0.2 <= t < 0.5 else np.zeros(3))
    plant = arm_plant(true.pin_model, 0.002, sites={"ee": "panda_hand_tcp"}, friction=fr, environments=[push])
    plant.reset(Q0)
    ctrls = []
    for kernel in ("numpy", kernel_b):
        imp = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3), "xyz", name="ee")
        ori = OrientationTask("panda_hand_tcp", Impedance(1.0, 20.0, 100.0, dim=3), "xyz", name="orientation")
        jv = JointTask(7, Impedance(1.0, 10.0, 0.0, dim=7), weight=0.01, name="joint_velocity")
        R0, p0 = est.compute(Q0, np.zeros(7)).pose()
        ori.set_reference(R0)
        imp.set_reference(p0 + [0.05, 0, 0], [0.01, 0, 0])
        cfg = MPSMCConfig(dt=0.002, k1=30.0, k2=200.0, smc_law=law, kernel=kernel, delay_steps=delay,
                          predict_delay=delay > 0, sliding=sliding, clip_torque=clip)
        eff = effort_scale * est.effort
        ctrls.append(MPSMC(est, cfg, [imp, [ori, jv]],
                           [TorqueLimit(-eff, eff, 7), JointPositionLimit(est.lower, est.upper, horizon=0.2)],
                           friction=fr.scaled(0.5) if friction else None))
    return ctrls, plant, push


def _close(a: np.ndarray, b: np.ndarray, rel: float = 1e-9) -> bool:
    scale = max(float(np.max(np.abs(a), initial=0.0)), 1.0)
    return bool(np.max(np.abs(a - b), initial=0.0) <= rel * scale)


def _run_pair(ctrls, plant, push, ticks: int) -> tuple[int, int]:
    """Both controllers on the numpy controller's closed loop; per-tick outputs compared."""
    a, b = ctrls
    worst = 0.0
    qp_ticks = 0
    for k in range(ticks):
        q, v = plant.q, plant.v
        f = push.force.copy()
        oa = a.step(q, v, f_ext=f, f_virtual=0.1 * f)
        ob = b.step(q, v, f_ext=f, f_virtual=0.1 * f)
        assert oa.status == ob.status and oa.qp_status == ob.qp_status, k
        assert oa.saturated == ob.saturated, k
        for name in ("tau", "tau_requested", "v0", "v_smc", "sigma_q"):
            x, y = getattr(oa, name), getattr(ob, name)
            assert _close(x, y), (k, name, x, y)
        for x, y in zip(oa.task_residual + oa.task_error, ob.task_residual + ob.task_error, strict=True):
            assert _close(x, y), k
        worst = max(worst, float(np.max(np.abs(oa.tau - ob.tau)) / max(np.max(np.abs(oa.tau)), 1.0)))
        qp_ticks += oa.qp is not None
        plant.step(oa.tau)
    assert a.status_counts == b.status_counts
    assert worst < 1e-9
    # the native controller really ran its kernel on every closed-form tick (a kernel
    # that always handed back to numpy would pass the comparisons above trivially)
    assert b._native is not None and b._native.ticks == ticks - qp_ticks, (b._native.ticks, ticks, qp_ticks)
    return qp_ticks, ticks


@pytest.mark.parametrize("law", ["unit_vector", "elementwise"])
def test_native_tick_equals_numpy_tick(law: str) -> None:
    ctrls, plant, push = _panda_pair(law=law)
    qp, n = _run_pair(ctrls, plant, push, 400)
    assert qp == 0  # every tick on the closed-form path: all of them went through the kernel


def test_native_without_friction_estimate_and_with_delay_prediction() -> None:
    ctrls, plant, push = _panda_pair(friction=False, delay=2)
    _run_pair(ctrls, plant, push, 300)


def test_native_without_sliding_mode_and_without_clipping() -> None:
    ctrls, plant, push = _panda_pair(sliding=False, clip=False)
    _run_pair(ctrls, plant, push, 200)
    assert not np.any(ctrls[1]._sta.integral)


def test_limit_ticks_run_the_numpy_cascade() -> None:
    # torque limits tight enough that the closed form fails them on some ticks
    ctrls, plant, push = _panda_pair(effort_scale=0.25)
    qp, n = _run_pair(ctrls, plant, push, 300)
    assert 0 < qp < n


def test_kernel_reads_pinocchios_inertia_in_place_as_the_symmetric_copy() -> None:
    """The tick hands the kernel pinocchio's own data.M (column-major, upper triangle only);
    a twin controller handed compute()'s symmetric C-ordered copy instead gives the same
    bits on every tick (the kernel's symmetrisation is compute()'s)."""
    (_, a), plant, push = _panda_pair()
    (_, b), _, _ = _panda_pair()
    views = b.model.compute_views

    def copied(q, v, fids):
        qv, vv, M, h, frames = views(q, v, fids)
        full = np.triu(np.asarray(M))
        return qv, vv, np.ascontiguousarray(full + np.triu(full, 1).T), h.copy(), frames

    b.model.compute_views = copied
    for k in range(150):
        q, v = plant.q, plant.v
        f = push.force.copy()
        oa = a.step(q, v, f_ext=f)
        ob = b.step(q, v, f_ext=f)
        for name in ("tau", "tau_requested", "v0", "v_smc", "sigma_q"):
            np.testing.assert_array_equal(getattr(oa, name), getattr(ob, name), err_msg=f"{k} {name}")
        plant.step(oa.tau)
    assert not np.asarray(a.model._data.M).flags.c_contiguous  # the in-place path really ran
    assert a._native.ticks == b._native.ticks == 150


def test_native_state_matches_after_a_run() -> None:
    ctrls, plant, push = _panda_pair()
    _run_pair(ctrls, plant, push, 200)
    a, b = ctrls
    assert _close(a._nominal.value, b._nominal.value)
    assert _close(a._sta.integral, b._sta.integral)
    for x, y in zip(a._res_int, b._res_int, strict=True):
        assert _close(x, y)
    assert a.time == b.time


def test_arm_stations_lockstep_native_equals_numpy(tmp_path: Path) -> None:
    from teleop.common.runtime.mcaplog import read_arrays
    from teleop.common.runtime.scenario import load_scenario
    from teleop.runner import run_inprocess

    base = ["scenario.duration=1.2", "master.rate=1000", "slave.rate=1000", "master.operator.start_delay=0.05",
            "master.operator.approach_time=0.6", "master.operator.depth=0.3"]
    logs = {}
    for kernel in ("numpy", "native"):
        out = tmp_path / kernel
        ov = base + [f'master.options.kernel="{kernel}"', f'slave.options.kernel="{kernel}"']
        run_inprocess(load_scenario(ARM, ov), log_dir=out, memory=False)
        logs[kernel] = {r: read_arrays(out / f"{r}.mcap", ["/arm"])["/arm"] for r in ("master", "slave")}
    for role in ("master", "slave"):
        a, b = logs["numpy"][role], logs["native"][role]
        assert len(a["t"]) == len(b["t"]) >= 1100
        assert np.array_equal(a["t"], b["t"])
        assert list(a["status"]) == list(b["status"])
        for key in ("q", "x", "xd"):
            assert np.max(np.abs(np.asarray(a[key]) - np.asarray(b[key]))) <= 1e-9, (role, key)
        for key in ("tau", "tau_req"):
            assert _close(np.asarray(a[key]), np.asarray(b[key])), (role, key)
    # the slave reached the slab: contact force in the run (the comparison covers it)
    assert np.max(np.abs(np.asarray(logs["native"]["slave"]["f_ext"]))) > 1.0


def test_bad_kernel_name_is_a_config_error() -> None:
    with pytest.raises(ConfigError) as ei:
        MPSMCConfig(kernel="fortran")
    assert ei.value.key == "kernel"


def test_unbuilt_kernel_fails_clearly(monkeypatch) -> None:
    import teleop.common.control.mpsmc as pkg

    monkeypatch.setitem(sys.modules, "teleop.common.control.mpsmc._kernel", None)  # import raises ImportError
    monkeypatch.delattr(pkg, "_kernel", raising=False)
    est = RobotModel.panda()
    imp = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3))
    with pytest.raises(ConfigError, match="pip install -e") as ei:
        MPSMC(est, MPSMCConfig(kernel="native"), [imp])
    assert ei.value.key == "kernel"
    assert not native.available()
    MPSMC(est, MPSMCConfig(), [imp])  # the numpy path does not need it


def test_arm_option_kernel_is_validated() -> None:
    from teleop.common.runtime.scenario import load_scenario
    from teleop.common.stations.arm import ArmOptions

    with pytest.raises(ConfigError) as ei:
        ArmOptions.from_table({"kernel": "cuda"}, "master.options")
    assert ei.value.key == "master.options.kernel"
    assert ArmOptions.from_table({"kernel": "native"}, "master.options").kernel == "native"
    # the task manifold (controller "mpsmc-task") runs in the kernel too
    sc = load_scenario(ARM, ['master.options.kernel="native"', 'master.options.controller="mpsmc-task"'])
    from teleop.common.stations.arm import ArmCore

    core = ArmCore("master", sc, (2.0, 40.0, 200.0), ArmOptions.from_table(dict(sc.master.options), "master.options"),
                   lambda t, x, v: np.zeros(3))
    assert core.ctrl.config.manifold == "task"
    for k in range(20):
        out = core.step(k * core.dt, np.zeros(3), np.zeros(3))
        assert out.status == "ok" and len(out.task_sigma) == len(core.ctrl.tasks)
    assert core.ctrl._native.ticks == 20


def test_replaced_config_repacks_the_kernel() -> None:
    ctrls, plant, push = _panda_pair()
    a, b = ctrls
    for c in ctrls:
        c.config = replace(c.config, k2=100.0)
        c._sta.k2[:] = 100.0
    _run_pair(ctrls, plant, push, 50)
    assert b._native.config is b.config


def test_native_on_the_planar_arm_with_axis_subsets_and_cascade_ticks() -> None:
    """The 4-DoF two-level set-up of bench_mpsmc (xy position, z orientation, a second frame's
    xy position; about a tenth of its ticks run the QP cascade)."""
    from teleop.common.sim.mpsmc_sim import two_level_controller
    from teleop.common.sim.plants.planar4 import Q0 as Q4, planar4_plant

    ctrls = [two_level_controller(MPSMCConfig(kernel=kernel)) for kernel in ("numpy", "native")]
    plant = planar4_plant()
    plant.reset(Q4)

    class _NoPush:
        force = np.zeros(2)

    qp, n = _run_pair(ctrls, plant, _NoPush(), 400)
    assert 0 < qp < n
