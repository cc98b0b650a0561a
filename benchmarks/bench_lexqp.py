"""The MPSMC's QP hierarchies solved both ways: the cascade (PIQP per level) and DAQP's
lexicographic solver in one call (``teleop.common.control.lexqp``).

Each problem runs in closed loop on the cascade (bench_mpsmc.py's set-ups: the 4-DoF
two-level arm, the Sec. 3.7 controller, and the Panda with torque limits at a quarter of
its efforts, so that most of its ticks need the QP); every hierarchy it solved is then
solved again by both solvers, side by side, outside the loop. Printed per problem: the
time of each (p50 / p99), how far apart the two v_0 are (relative), and on how many
hierarchies they differ by more than 1e-3 with which of the two lexicographically better
(the first level whose cost differs by more than 1e-12 + 1e-5 of it decides).

Run:  ``.venv/bin/python benchmarks/bench_lexqp.py [--ticks 1500]``
"""

from __future__ import annotations

import argparse
import functools
import gc
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from teleop.common.control.hqp import solve_hierarchy
from teleop.common.control.lexqp import LexicographicHQP

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_mpsmc as _bm  # noqa: E402


PROBLEMS = {"4dof-2lvl": _bm._setup_4dof_2lvl, "4dof-3.7": _bm._setup_4dof_37,
            "7dof-tight": functools.partial(_bm._setup_7dof, effort_scale=0.25)}


def _capture(setup, ticks: int) -> tuple[list, int]:
    ctrl, plant, force = setup()
    ctrl.config = replace(ctrl.config, hierarchy="cascade")
    seen: list = []
    orig = ctrl._hqp
    ctrl._hqp = lambda levels: (seen.append(levels), orig(levels))[1]  # type: ignore[method-assign]
    for k in range(ticks):
        out = ctrl.step(plant.q, plant.v, f_ext=force(k))
        plant.step(out.tau)
    return seen, ctrl.nv


def _better(a: list[float], b: list[float]) -> str:
    for x, y in zip(a, b, strict=True):
        band = 1e-12 + 1e-5 * abs(y)
        if x < y - band:
            return "lexicographic"
        if x > y + band:
            return "cascade"
    return "equal"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1500)
    args = ap.parse_args()
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs")
    for name, setup in PROBLEMS.items():
        hierarchies, nv = _capture(setup, args.ticks)
        lex = LexicographicHQP()
        tc, tl, err, verdict = [], [], [], {"lexicographic": 0, "cascade": 0, "equal": 0}
        gc.collect()
        gc.disable()
        try:
            for levels in hierarchies:
                t0 = time.perf_counter()
                a = solve_hierarchy(levels, nv, regularization=1e-6)
                t1 = time.perf_counter()
                b = lex.solve(levels, nv)
                t2 = time.perf_counter()
                tc.append(t1 - t0)
                tl.append(t2 - t1)
                if a.x is None or b.x is None:
                    continue
                e = float(np.linalg.norm(a.x - b.x) / max(1.0, np.linalg.norm(a.x)))
                err.append(e)
                if e > 1e-3:
                    costs = lambda r: [lv.cost for lv in r.levels]  # noqa: E731
                    verdict[_better(costs(b), costs(a))] += 1
        finally:
            gc.enable()
        e = np.array(err)
        us = lambda v: f"p50 {np.percentile(v, 50) * 1e6:6.1f} / p99 {np.percentile(v, 99) * 1e6:6.1f} us"  # noqa: E731
        print(f"\n{name}: {len(hierarchies)} hierarchies from {args.ticks} ticks (nv = {nv}), "
              f"DAQP handed {lex.handed_over} to the cascade")
        print(f"  cascade (PIQP per level)  {us(tc)}")
        print(f"  DAQP, one call            {us(tl)}   ratio x{np.median(tc) / np.median(tl):.1f} at p50")
        print(f"  |v0 difference| / |v0|    p50 {np.percentile(e, 50):.1e}  p99 {np.percentile(e, 99):.1e}  "
              f"max {e.max():.1e}")
        print(f"  differ by > 1e-3: {int((e > 1e-3).sum())}; lexicographically better there: "
              f"DAQP {verdict['lexicographic']}, cascade {verdict['cascade']}, equal {verdict['equal']}")


if __name__ == "__main__":
    main()
