"""Step time of the MPSMC controller beside its floor, for the 4-DoF and the 7-DoF arm.

What is timed (one control tick, ``MPSMC.step``): kinematics and dynamics of the
estimated model (pinocchio ``computeAllTerms`` + frame terms), the task terms, the
sliding variable and super-twisting law, the limits, the hierarchical QP
(``teleop.common.control.hqp.solve_hierarchy`` on PIQP) and the inverse dynamics (3.2).

The floor, measured in the same run on the same ticks:
    * ``pinocchio``: ``RobotModel.compute(q, v)`` alone (what any controller must pay
      for B(q), n(q, q̇), J, J̇q̇ of its frames);
    * ``native QP``: the PIQP dense setup + solve calls that the hierarchy issued at
      that tick, replayed alone (captured at the backend boundary), summed per tick.
      On a tick where the closed-form fast path (3.64) holds no QP is solved; to keep a
      QP floor beside it, ``--no-fast-path`` times the controller with the cascade on
      every tick.

Problems (closed loop on the MuJoCo plant, so the states and active sets are the real
ones):
    * ``4dof-3.7``: the Sec. 3.7 controller (task manifold (3.62), three levels T0,
      T1, T2, 500 N m torque limits with the sliding share), 3.7.1 regulation;
    * ``4dof-2lvl``: joint manifold (3.46), two levels (T0; T1 + T2), torque limits;
    * ``7dof-2lvl``: Franka Panda, joint manifold, two levels (Cartesian impedance;
      constant orientation + minimal joint velocity), URDF torque limits and joint
      limits, 20 % inertial error, friction, a 10 N push.

The garbage collector is frozen and disabled while timing (a real-time loop would do
the same); ``--gc`` keeps it on. Ticks run back to back by default; ``--pace HZ``
paces them like :func:`teleop.common.runtime.drivers.realtime_loop` (sleep, then a 200 us
busy tail before each tick): on a virtual machine the idle gaps leave the caches
cold and the same step then takes longer, which is what a station loop sees.

The load average of the machine is printed with the figures: on a shared 2-core
machine the p99 is set by other processes as much as by the controller, so compare
figures only within one run (or interleaved runs) and at similar load.

Kernels: each joint-manifold problem runs once per ``--kernels`` entry (default
``numpy,native``): the numpy reference path and the opt-in compiled closed-form tick
(:mod:`teleop.common.control.mpsmc.native`), side by side, each with its wall time and
its CPU time on the thread (``time.thread_time``; less sensitive to other processes).

Hierarchies: each problem also runs once per ``--hierarchies`` entry (default
``cascade,daqp``): the cascade of PIQP QPs (:func:`teleop.common.control.hqp.solve_hierarchy`,
the default) and the whole hierarchy in one DAQP call (:mod:`teleop.common.control.lexqp`;
with the native kernel the QP ticks then stay in the compiled call).

The issue-15 targets are printed at the end with met / NOT met: the 7-DoF step on the
closed-form path p99 <= 150 us, the 4-DoF ticks that run the QP cascade p99 <= 300 us.

Run:  ``.venv/bin/python benchmarks/bench_mpsmc.py [--ticks 1500] [--gc] [--pace HZ] [--kernels numpy,native]
[--hierarchies cascade,daqp]``
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from dataclasses import replace

import numpy as np
from teleop.common.control import qp_backends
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
from teleop.common.control.robot_model import RobotModel
from teleop.common.sim.mpsmc_sim import TARGET, build_controller, get_scenario
from teleop.common.sim.plants.arm import arm_plant
from teleop.common.sim.plants.contact import SiteForce
from teleop.common.sim.plants.planar4 import (
    EE_FRAME,
    JOINT3_FRAME,
    Q0,
    planar4_friction_estimate,
    planar4_model,
    planar4_plant,
)


class _Recorder:
    """Wraps the registered PIQP backend and keeps the arguments of every call."""

    def __init__(self, backend):
        self.backend = backend
        self.calls: list[tuple] = []

    def __call__(self, *args):
        self.calls.append(tuple(np.array(a, copy=True) for a in args))
        return self.backend(*args)


def _setup_4dof_37():
    sc = get_scenario("3.7.1-regulation")
    variant = next(v for v in sc.variants if v.name == "mpsmc")
    ctrl, t0, _, _ = build_controller(sc, variant)
    ctrl.limits = (TorqueLimit.symmetric(500.0, 4, sliding_share=True),)
    t0.set_reference(TARGET)
    plant = planar4_plant()
    plant.reset(Q0)
    return ctrl, plant, lambda k: None


def _setup_4dof_2lvl():
    # teleop.common.sim.mpsmc_sim.two_level_controller() written out: bench_cpu_compare.py
    # runs this file against older revisions, which do not have it
    model = planar4_model()
    t0 = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy", name="T0")
    t1 = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z", name="T1")
    t2 = PositionTask(JOINT3_FRAME, Impedance(1.0, 10.0, 10.0, dim=2), "xy", name="T2")
    t0.set_reference(TARGET)
    t1.set_reference(OrientationTask.planar(0.0))
    t2.set_reference([-1.0, 2.5])
    ctrl = MPSMC(model, MPSMCConfig(), [t0, [t1, t2]], [TorqueLimit.symmetric(500.0, 4)], friction=planar4_friction_estimate())
    plant = planar4_plant()
    plant.reset(Q0)
    return ctrl, plant, lambda k: None


def _setup_7dof(effort_scale: float = 1.0):
    true = RobotModel.panda()
    est = true.perturbed(0.2, seed=3)
    tc = np.array([0.8] * 4 + [0.4] * 3)
    fr = StribeckFriction(np.full(7, 0.2), tc, 1.5 * tc, np.full(7, 10.0), smoothing=0.05)
    push = SiteForce("ee", lambda t: np.array([0.0, 0.0, 10.0]) if 1.0 <= (t % 3.0) < 1.5 else np.zeros(3))
    plant = arm_plant(true.pin_model, 0.004, sites={"ee": "panda_hand_tcp"}, friction=fr, environments=[push])
    q0 = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
    plant.reset(q0)
    imp = PositionTask("panda_hand_tcp", Impedance(2.0, 40.0, 200.0, dim=3), "xyz", name="ee")
    ori = OrientationTask("panda_hand_tcp", Impedance(1.0, 20.0, 100.0, dim=3), "xyz", name="orientation")
    jv = JointTask(7, Impedance(1.0, 10.0, 0.0, dim=7), weight=0.01, name="joint_velocity")
    R0, p0 = est.compute(q0, np.zeros(7)).pose()
    ori.set_reference(R0)
    imp.set_reference(p0 + [0.05, 0, 0])
    ctrl = MPSMC(est, MPSMCConfig(k1=30.0, k2=200.0), [imp, [ori, jv]],
                 [TorqueLimit(-effort_scale * est.effort, effort_scale * est.effort, 7),
                  JointPositionLimit(est.lower, est.upper, horizon=0.2)])

    def force(k):
        return push.force.copy()

    return ctrl, plant, force


def _pct(a: np.ndarray) -> str:
    return f"p50 {np.percentile(a, 50) * 1e6:7.1f} us  p99 {np.percentile(a, 99) * 1e6:7.1f} us"


def _load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} CPUs"


def _wait_until(t_next: float, spin_s: float = 2e-4) -> None:
    """Sleep until ``spin_s`` before ``t_next``, then spin (as the real-time loop does)."""
    remaining = t_next - time.perf_counter()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while time.perf_counter() < t_next:
        pass


def bench(
    name: str, setup, ticks: int, keep_gc: bool, fast_path: bool = True, pace_hz: float = 0.0, kernel: str = "numpy",
    hierarchy: str = "cascade",
) -> dict[str, np.ndarray]:
    ctrl, plant, force = setup()
    if hierarchy != "cascade":
        ctrl.config = replace(ctrl.config, hierarchy=hierarchy)
    if not fast_path:
        ctrl.config = replace(ctrl.config, closed_form_fast_path=False)
    if kernel != "numpy":
        ctrl.config = replace(ctrl.config, kernel=kernel)  # packed at the first tick (ConfigError if unusable)
    qp_backends.available_solvers()
    rec = _Recorder(qp_backends._REGISTRY["piqp"])
    qp_backends._REGISTRY["piqp"] = rec
    try:
        step, cpu, model_t, sliding_t, qp_t, floor_pin, floor_qp, nqp, cf = [], [], [], [], [], [], [], [], []
        if not keep_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        t_next = time.perf_counter()
        for k in range(ticks):
            if pace_hz > 0:
                t_next += 1.0 / pace_hz
                _wait_until(t_next)
            q, v = plant.q, plant.v
            f = force(k)
            rec.calls.clear()
            c0 = time.thread_time()
            t0 = time.perf_counter()
            out = ctrl.step(q, v, f_ext=f)
            t1 = time.perf_counter()
            cpu.append(time.thread_time() - c0)
            step.append(t1 - t0)
            model_t.append(out.timings["model"])
            sliding_t.append(out.timings["sliding"])
            qp_t.append(out.timings["qp"])
            calls = list(rec.calls)
            plant.step(out.tau)
            # floor, same state, same tick
            t2 = time.perf_counter()
            ctrl.model.compute(q, v)
            floor_pin.append(time.perf_counter() - t2)
            t3 = time.perf_counter()
            for args in calls:
                rec.backend(*args)
            floor_qp.append(time.perf_counter() - t3)
            nqp.append(len(calls))
            cf.append(out.qp is None)
    finally:
        qp_backends._REGISTRY["piqp"] = rec.backend
        gc.enable()
    r = {k: np.array(v)[50:] for k, v in {"step": step, "cpu": cpu, "model": model_t, "sliding": sliding_t, "qp": qp_t,
                                              "floor_pin": floor_pin, "floor_qp": floor_qp, "nqp": nqp, "cf": cf}.items()}
    floor = r["floor_pin"] + r["floor_qp"]
    fast = r["cf"].astype(bool)
    print(f"\n{name}, kernel {kernel!r}, hierarchy {hierarchy!r}  ({ticks - 50} ticks timed; closed-form fast path on {fast.mean() * 100:.1f} % of them, "
          f"{np.mean(r['nqp']):.2f} PIQP calls/tick on average; statuses {ctrl.status_counts}; {_load()})")
    print(f"  controller step          {_pct(r['step'])}   CPU (thread time) {_pct(r['cpu'])}")
    print(f"    model + task terms     {_pct(r['model'])}")
    print(f"    sliding mode           {_pct(r['sliding'])}")
    print(f"    hierarchical QP        {_pct(r['qp'])}")
    rest = r["step"] - r["model"] - r["sliding"] - r["qp"]
    print(f"    limits/ID/bookkeeping  {_pct(rest)}")
    print(f"  floor: pinocchio         {_pct(r['floor_pin'])}")
    print(f"  floor: native PIQP calls {_pct(r['floor_qp'])}")
    print(f"  floor: sum               {_pct(floor)}")
    print(f"  overhead over the floor  p50 {np.percentile(r['step'] - floor, 50) * 1e6:7.1f} us")
    if (~fast).any():
        print(f"  ticks that ran the QP cascade: step {_pct(r['step'][~fast])}, QP {_pct(r['qp'][~fast])}")
        print(f"    their floor: pinocchio + native PIQP {_pct(floor[~fast])}   (PIQP alone {_pct(r['floor_qp'][~fast])})")
    if fast.any():
        print(f"  ticks on the fast path:        step {_pct(r['step'][fast])}")
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--gc", action="store_true", help="keep the garbage collector enabled")
    ap.add_argument("--no-fast-path", action="store_true", help="run the QP cascade on every tick")
    ap.add_argument("--pace", type=float, default=0.0, metavar="HZ",
                    help="pace the ticks at HZ like the real-time loop (default: back to back)")
    ap.add_argument("--kernels", default="numpy,native",
                    help="MPSMCConfig.kernel values to run side by side (default numpy,native)")
    ap.add_argument("--hierarchies", default="cascade,daqp",
                    help="MPSMCConfig.hierarchy values to run side by side (default cascade,daqp)")
    args = ap.parse_args()
    kernels = [k for k in args.kernels.split(",") if k]
    hierarchies = [h for h in args.hierarchies.split(",") if h]
    pacing = f"paced at {args.pace:g} Hz" if args.pace > 0 else "back to back"
    print(f"{_load()}; ticks {pacing}; kernels {kernels}; hierarchies {hierarchies}")
    res = {}
    for name, setup in (("4dof-3.7", _setup_4dof_37), ("4dof-2lvl", _setup_4dof_2lvl), ("7dof-2lvl", _setup_7dof)):
        for kernel in kernels:
            for hier in hierarchies:
                res[name, kernel, hier] = bench(name, setup, args.ticks, args.gc, not args.no_fast_path, args.pace,
                                                kernel, hier)
    print(f"\ntargets (issue 15; {_load()}):")
    for kernel in kernels:
        r7 = res.get(("7dof-2lvl", kernel, hierarchies[0])) if hierarchies else None
        if r7 is None:
            continue
        cfm = r7["cf"].astype(bool)
        if cfm.any():
            cf7, cpu7, fl = r7["step"][cfm], r7["cpu"][cfm], r7["floor_pin"][cfm]
            p50, p99 = np.percentile(cf7, 50) * 1e6, np.percentile(cf7, 99) * 1e6
            print(f"  7-DoF MPSMC step (closed-form path), kernel {kernel!r}: p50 {p50:.0f} / p99 {p99:.0f} us, CPU p50 "
                  f"{np.percentile(cpu7, 50) * 1e6:.0f} / p99 {np.percentile(cpu7, 99) * 1e6:.0f} us (floor, pinocchio: "
                  f"p50 {np.percentile(fl, 50) * 1e6:.0f} / p99 {np.percentile(fl, 99) * 1e6:.0f} us) vs p99 <= 150 us: "
                  f"{'met' if p99 <= 150 else 'NOT met'} (CPU p99: {'met' if np.percentile(cpu7, 99) * 1e6 <= 150 else 'NOT met'})")
    for name in ("4dof-3.7", "4dof-2lvl"):
        for kernel in kernels:
            for hier in hierarchies:
                r = res.get((name, kernel, hier))
                if r is None:
                    continue
                qp = ~r["cf"].astype(bool)
                if qp.any():
                    p50, p99 = np.percentile(r["step"][qp], 50) * 1e6, np.percentile(r["step"][qp], 99) * 1e6
                    where = ("  (the cascade is numpy's on either kernel)" if kernel != "numpy" and hier == "cascade"
                             else "  (in the compiled kernel)" if kernel != "numpy" else "")
                    print(f"  {name} ticks that run the QP, kernel {kernel!r}, hierarchy {hier!r}: p50 {p50:.0f} / "
                          f"p99 {p99:.0f} us vs p99 <= 300 us: {'met' if p99 <= 300 else 'NOT met'}{where}")


if __name__ == "__main__":
    main()
