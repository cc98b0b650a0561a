"""Chapter 5 timings: the dual-arm controller step (14 joints, all constraints: FoV,
joint limits, robust occlusion rows, one QP) and the station tick, over the nominal
lockstep run of ``sec5_5_occlusion.toml``. Prints p50/p99 [ms] against the issue's
targets (controller p99 < 2 ms; a vision step < 50 ms for 20 Hz). The ``geometric``
vision mode projects known models inside the controller step; the ``render`` mode
(MuJoCo image + OpenCV + solvePnP) is not built, so no render figure is printed.

    .venv/bin/python benchmarks/bench_vision.py [--duration 8]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from teleop.channel.schemes.base import SlaveReference
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave

SCEN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec5_5_occlusion.toml"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=8.0)
    a = ap.parse_args()
    sc = load_scenario(SCEN, ["scenario.clock=lockstep"])
    s = DualArmSlave(sc)
    wp = np.array(sc.master.operator.waypoints)
    servo_step = s.servo.step
    ctl: dict[str, list[float]] = {}

    def timed(state, x):
        t0 = time.perf_counter()
        out = servo_step(state, x)
        ctl.setdefault(state, []).append(time.perf_counter() - t0)
        return out

    s.servo.step = timed  # type: ignore[method-assign]
    tick = []
    n = int(round(a.duration / s.dt))
    for k in range(n):
        t = k * s.dt
        xm = np.array([np.interp(t, wp[:, 0], wp[:, i]) for i in (1, 2, 3)])
        t0 = time.perf_counter()
        s.step(t, s.dt, SlaveReference(xm, np.zeros(3), np.zeros(3), np.zeros(3)), 0.0)
        tick.append(time.perf_counter() - t0)
    allc = np.concatenate([np.array(v) for v in ctl.values()]) * 1e3
    print(f"controller step (features + QP, 14 DoF), {allc.size} ticks: p50 {np.percentile(allc, 50):.2f} ms, "
          f"p99 {np.percentile(allc, 99):.2f} ms (target p99 < 2 ms: {'met' if np.percentile(allc, 99) < 2 else 'NOT met'})")
    for st, v in ctl.items():
        v = np.array(v) * 1e3
        print(f"  in {st}: {v.size} ticks, p50 {np.percentile(v, 50):.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    tk = np.array(tick) * 1e3
    print(f"station tick (controller + plant + mj_ray judge + logs): p50 {np.percentile(tk, 50):.2f} ms, "
          f"p99 {np.percentile(tk, 99):.2f} ms (period {s.dt * 1e3:.0f} ms)")
    print("vision step (render + detection + PnP): not built (geometric mode only)")


if __name__ == "__main__":
    main()
