"""Latency of the two-stage controller (2.9)-(2.11) on the 7-DoF slave with every Table 2.1 fixture.

The slave of ``deploy/scenarios/sec2_5_2_tracking.toml`` (elbow bar, wall, table,
image band with its 16 rows, orientation guide (2.35), joint range/speed/acceleration)
is driven through the scenario's operator script (sideways into the image band, then
back into the wall with the elbow on the bar), without the channel. Per control tick:

* ``step``: :meth:`TwoStageController.step` — every fixture's rows, the QP cascade and
  the per-fixture feedback from the duals;
* ``cascade``: :func:`solve_hierarchy` alone;
* ``raw QP``: the PIQP solves inside it (sum over the levels of one tick), measured
  by wrapping the backend — the floor.

Ticks with a binding hard fixture and with a violated soft one are reported apart.
Target (issue 12): step p99 < 1 ms (the slave period is 4 ms). The load average is
printed: on a shared machine compare figures within one run.

Run:  ``.venv/bin/python benchmarks/bench_fixtures.py [--seconds 16] [--set K=V ...]``
(``--set slave.options.posture_damping=0`` drops the third, redundancy level).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import teleop.common.control.qp_backends as qb
from teleop.channel.schemes.base import SlaveReference
from teleop.common.runtime.scenario import load_scenario
from teleop.master.operator import make_reference
from teleop.slave.position import PositionSlave

SCENARIO = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec2_5_2_tracking.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=16.0)
    ap.add_argument("--set", action="append", default=[], metavar="K=V", help="scenario override")
    args = ap.parse_args()
    sc = load_scenario(SCENARIO, args.set)
    st = PositionSlave(sc)
    ref = make_reference(sc.master.operator, sc.slave.environment, 3)
    qb.available_solvers()
    raw: list[float] = []
    inner = qb._REGISTRY["piqp"]

    def timed(*a):  # the raw PIQP dense solve
        t0 = time.perf_counter()
        out = inner(*a)
        raw.append(time.perf_counter() - t0)
        return out

    qb._REGISTRY["piqp"] = timed
    ctrl = st.controller
    orig = ctrl.step
    steps, cascades, raws, hard_on, soft_on = [], [], [], [], []

    def step(*a, **k):
        n0 = len(raw)
        t0 = time.perf_counter()
        res = orig(*a, **k)
        steps.append(time.perf_counter() - t0)
        cascades.append(res.solve_s)
        raws.append(sum(raw[n0:]))
        hard_on.append(any(o.active for f, o in res.fixtures.items() if ctrl.fixtures[[x.name for x in ctrl.fixtures].index(f)].hard))
        soft_on.append(any(o.active for f, o in res.fixtures.items() if not ctrl.fixtures[[x.name for x in ctrl.fixtures].index(f)].hard))
        return res

    ctrl.step = step  # type: ignore[method-assign]
    dt = st.dt
    z = np.zeros(3)
    n = int(args.seconds / dt)
    for k in range(n):
        t = k * dt
        x = np.array([ref.axis(t, i)[0] for i in range(3)])
        v = np.array([ref.axis(t, i)[1] for i in range(3)])
        st.step(t, dt, SlaveReference(x, v, z, z), 0.0)
    s, c, r = (np.array(a) * 1e3 for a in (steps, cascades, raws))
    h, so = np.array(hard_on), np.array(soft_on)
    print(f"bench_fixtures: {n} ticks of the sec2.5.2 slave, {len(ctrl.fixtures)} fixtures "
          f"({sum(f.hard for f in ctrl.fixtures)} hard), load average {os.getloadavg()[0]:.2f}")
    print(f"  ticks with a binding hard fixture {h.mean():.0%}, with a violated soft one {so.mean():.0%}")
    for name, a in (("step (rows + cascade + feedback)", s), ("cascade (solve_hierarchy)", c), ("raw QP (PIQP solves)", r)):
        print(f"  {name:34s} p50 {np.percentile(a, 50):.3f} ms  p99 {np.percentile(a, 99):.3f} ms  max {a.max():.3f} ms")
    for label, sel in (("hard active", h), ("free", ~h & ~so)):
        if sel.any():
            print(f"  step, {label:11s}: p50 {np.percentile(s[sel], 50):.3f} ms  p99 {np.percentile(s[sel], 99):.3f} ms")
    print(f"  target: step p99 < 1 ms -> {'met' if np.percentile(s, 99) < 1.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
