"""CPU time per tick of this checkout beside a git revision's, interleaved in one run (issue 15).

On a shared machine the wall-clock p99 measures the load; the CPU time of the
controlling thread (``time.thread_time_ns``) much less so, and alternating the two
code versions round by round puts them under the same load. Each round runs, in a
fresh interpreter per version:

* the three controllers of ``bench_mpsmc.py`` closed-loop on their MuJoCo plant
  (``MPSMC.step`` CPU time per tick, split into the closed-form fast path and the
  ticks that run the QP cascade);
* ``bench_arm.py --skip-realtime`` at 1 kHz (both arm stations in lockstep, in
  process): node step CPU time, MPSMC and plant times.

The revision is exported with ``git archive`` into a temporary folder laid out as
the ``teleop`` namespace and put first on ``PYTHONPATH`` (the editable install of
this checkout comes after it on the import path). The benchmark scripts themselves are
this checkout's in both cases.

Run:  ``.venv/bin/python benchmarks/bench_cpu_compare.py [--baseline main] [--rounds 3] [--ticks 1200]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: the ``teleop`` namespace's folders (pyproject.toml's package-dir)
PACKAGES = {"common": "common", "master": "master", "slave": "slave", "channel": "channel"}

_MPSMC = r"""
import gc, sys, time
import numpy as np
sys.path.insert(0, {bench!r})
import bench_mpsmc as b
N = {ticks}
for name, setup in (("4dof-3.7", b._setup_4dof_37), ("4dof-2lvl", b._setup_4dof_2lvl), ("7dof-2lvl", b._setup_7dof)):
    ctrl, plant, force = setup()
    gc.collect(); gc.freeze(); gc.disable()
    ts, cf = [], []
    tt = time.thread_time_ns
    for k in range(N):
        q, v = plant.q, plant.v
        f = force(k)
        t0 = tt(); out = ctrl.step(q, v, f_ext=f); t1 = tt()
        ts.append(t1 - t0); cf.append(out.qp is None)
        plant.step(out.tau)
    gc.enable()
    ts = np.array(ts[50:]) / 1e3; cf = np.array(cf[50:])
    s = f"  MPSMC {{name:10s}} CPU/tick"
    if cf.any():
        s += f"  closed form p50 {{np.percentile(ts[cf], 50):6.1f}} p99 {{np.percentile(ts[cf], 99):6.1f}} us ({{cf.mean() * 100:.0f}} %)"
    if (~cf).any():
        s += f"  QP cascade p50 {{np.percentile(ts[~cf], 50):6.1f}} p99 {{np.percentile(ts[~cf], 99):6.1f}} us"
    print(s, flush=True)
"""


def _export(rev: str, dest: Path) -> Path:
    """``git archive rev`` laid out as the ``teleop`` namespace under ``dest/pkg``."""
    src = dest / "src"
    src.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    pkg = dest / "pkg" / "teleop"
    shutil.copytree(src / "apps", pkg)
    for name, folder in PACKAGES.items():
        shutil.copytree(src / folder, pkg / name)
    return dest / "pkg"


def _run(label: str, pythonpath: str | None, ticks: int, arm_ticks: int) -> None:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    print(f"{label}  (load average {os.getloadavg()[0]:.2f})", flush=True)
    code = _MPSMC.format(bench=str(ROOT / "benchmarks"), ticks=ticks)
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    arm = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_arm.py"), "--skip-realtime", "--rates", "1000",
         "--ticks", str(arm_ticks)], env=env, check=True, capture_output=True, text=True,
    ).stdout
    keep = ("node step", "MPSMC ", "plant ", "rest of node")
    for line in arm.splitlines():
        if any(k in line for k in keep):
            print("  arm " + line.strip(), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="main", help="git revision to compare with (default main)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=1200, help="MPSMC ticks per controller (default 1200)")
    ap.add_argument("--arm-ticks", type=int, default=1500, help="bench_arm in-process ticks (default 1500)")
    args = ap.parse_args()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench_cpu_compare_") as tmp:
        base = _export(args.baseline, Path(tmp))
        for r in range(1, args.rounds + 1):
            _run(f"round {r}: baseline {args.baseline}", str(base), args.ticks, args.arm_ticks)
            _run(f"round {r}: this checkout ({head} + working tree)", None, args.ticks, args.arm_ticks)


if __name__ == "__main__":
    main()
