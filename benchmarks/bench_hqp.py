"""Latency of :func:`teleop.common.control.hqp.solve_hierarchy` on an MPSMC-sized problem.

Problem (Franka Panda, x = q̈, n = 7), as the controller builds it at 1 kHz:
    level 0: impedance-like task ``J q̈ = ẍ_d − J̇ q̇`` (6 rows), hard torque bounds
             ``−τ_max <= M q̈ + h <= τ_max`` (14 rows) and joint-position limits
             ``q + q̇ T + ½ q̈ T² <= q_max`` on 4 joints near a limit (4 rows);
    level 1: joint-velocity damping ``q̈ = −K_d q̇`` (7 rows).

The floor is one raw PIQP dense solve of a QP of the same size (7 variables,
both tasks stacked in the objective, the same 18 inequality rows), with the
settings of the hierarchy's backend, measured in the same run: as given (badly
scaled rows), with unit-norm rows (what the hierarchy hands PIQP), and through
``qpsolvers.solve_problem`` (PIQP's own defaults).

The load average is printed with the figures: on a shared machine compare them only
within one run or at similar load.

Run:  ``.venv/bin/python benchmarks/bench_hqp.py [--ticks 3000]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import piqp
import qpsolvers
from teleop.common.control.hqp import Inequality, LeastSquares, Level, solve_hierarchy
from teleop.common.control.qp_backends import PIQP_SETTINGS
from teleop.common.control.robot_model import RobotModel


def _problems(robot: RobotModel, ticks: int, seed: int = 0) -> list[tuple[list[Level], tuple]]:
    rng = np.random.default_rng(seed)
    T = 1e-3
    mid = 0.5 * (robot.lower + robot.upper)
    out = []
    for _ in range(ticks):
        q = mid + rng.uniform(-0.3, 0.3, robot.nq)
        v = rng.uniform(-1.0, 1.0, robot.nv)
        k = robot.compute(q, v)
        J = k.jacobian()
        xdd = rng.uniform(-20.0, 20.0, 6) - k.jdot_qdot()
        tau_max = robot.effort
        joints = np.arange(4)
        S = np.eye(robot.nv)[joints]
        # limits placed so that the rows cap q̈ of those joints in [-5, 30] rad/s²:
        # near a limit, sometimes active, always feasible together with the torques
        q_max = q[joints] + v[joints] * T + 0.5 * T**2 * rng.uniform(-5.0, 30.0, joints.size)
        G_lim = 0.5 * T**2 * S
        h_lim = q_max - q[joints] - v[joints] * T
        levels = [
            Level(
                objectives=[LeastSquares(J, xdd, name="impedance")],
                constraints=[
                    Inequality.bounds(k.M, -tau_max - k.h, tau_max - k.h, "torque"),
                    Inequality(G_lim, h_lim, "joint_limits"),
                ],
                name="impedance",
            ),
            Level(objectives=[LeastSquares(np.eye(robot.nv), -10.0 * v, name="damping")], name="posture"),
        ]
        G = np.vstack([k.M, -k.M, G_lim])
        h = np.concatenate([tau_max - k.h, tau_max + k.h, h_lim])
        # level 0's own QP (task + the default ε = 1e-8), and a weighted
        # single-QP stand-in for the whole hierarchy (damping task weighted 1e-2)
        P0 = 2 * (J.T @ J) + 2e-8 * np.eye(robot.nv)
        c0 = -2 * J.T @ xdd
        P = 2 * (J.T @ J) + 2e-2 * np.eye(robot.nv)
        c = -2 * J.T @ xdd + 2e-2 * 10.0 * v
        out.append((levels, (P, c, G, h, P0, c0)))
    return out


def _raw_piqp(P: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray:
    s = piqp.DenseSolver()
    s.settings.verbose = False
    for key, value in PIQP_SETTINGS.items():
        setattr(s.settings, key, value)
    s.setup(np.asfortranarray(P), c, None, None, np.asfortranarray(G), np.full(h.shape, -np.inf), h, None, None)
    s.solve()
    return s.result.x


def _stats(ts: list[float]) -> str:
    a = np.array(ts) * 1e6
    return f"p50 {np.percentile(a, 50):7.1f} us   p99 {np.percentile(a, 99):7.1f} us   max {a.max():7.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    args = ap.parse_args()
    robot = RobotModel.panda()
    probs = _problems(robot, args.ticks)
    for levels, _ in probs[:50]:  # warm-up
        solve_hierarchy(levels, robot.nv)
    # time spent inside PIQP by the hierarchy, measured by wrapping its backend
    import teleop.common.control.qp_backends as qb

    qb.available_solvers()
    inner = qb._REGISTRY["piqp"]
    t_piqp: list[float] = []

    def timed(*a: np.ndarray) -> qb.QPOutput:
        t = time.perf_counter()
        out = inner(*a)
        t_piqp.append(time.perf_counter() - t)
        return out

    qb._REGISTRY["piqp"] = timed

    t_h, t_inner, t_raw, t_raws, t_qps, t_l0 = [], [], [], [], [], []
    fails = active = 0
    for levels, (P, c, G, h, P0, c0) in probs:
        t0 = time.perf_counter()
        r = solve_hierarchy(levels, robot.nv)
        t_h.append(time.perf_counter() - t0)
        t_inner.append(r.solve_time_s)
        fails += not r.success
        if r.success:
            active += bool(np.any(r.dual("torque", 0) > 1e-6) or np.any(r.dual("joint_limits", 0) > 1e-6))
        t0 = time.perf_counter()
        _raw_piqp(P, c, G, h)
        t_raw.append(time.perf_counter() - t0)
        s = 1.0 / np.linalg.norm(G, axis=1)
        Gs, hs = G * s[:, None], h * s
        t0 = time.perf_counter()
        _raw_piqp(P, c, Gs, hs)
        t_raws.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _raw_piqp(P0, c0, Gs, hs)
        t_l0.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        qpsolvers.solve_problem(qpsolvers.Problem(P, c, G, h), solver="piqp")
        t_qps.append(time.perf_counter() - t0)

    n_piqp = len(t_piqp)
    t_piqp = [sum(t_piqp) / len(probs)]
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{len(probs)} ticks, n = {robot.nv}, 2 levels, 18 hard rows; "
          f"{fails} failed, {active} with an active constraint; load average {load} on {os.cpu_count()} CPUs")
    print(f"solve_hierarchy (2 QPs)     {_stats(t_h)}")
    print(f"  of which inside PIQP      mean {np.mean(t_piqp) * 1e6:7.1f} us  ({n_piqp / len(probs):.2f} solves/tick:"
          " level 1 needs none when level 0 leaves no freedom)")
    print("floor, one raw PIQP solve of the same size (setup + solve), rows pre-scaled to unit norm:")
    print(f"  level 0's QP (task + eps)    {_stats(t_l0)}")
    print(f"  weighted single QP stand-in  {_stats(t_raws)}")
    print(f"  same, rows as given          {_stats(t_raw)}")
    print(f"  same via qpsolvers (default) {_stats(t_qps)}")
    print(f"ratio p50 hierarchy / level-0 floor  {np.median(t_h) / np.median(t_l0):.2f}")


if __name__ == "__main__":
    main()
