"""CPU time per tick of this checkout beside a git revision's, interleaved in one run (issue 15).

On a shared machine the wall-clock p99 measures the load; the CPU time of the
controlling thread (``time.thread_time_ns``) much less so, and alternating the two
code versions round by round puts them under the same load. Each round runs, in a
fresh interpreter per version:

* the three controllers of ``bench_mpsmc.py`` closed-loop on their MuJoCo plant
  (``MPSMC.step`` CPU time per tick, split into the closed-form fast path and the
  ticks that run the QP cascade);
* the ideal stations of ``sec4_6.toml`` at 1 kHz in lockstep, in process: node step
  CPU time p50/p99;
* ``bench_arm.py --skip-realtime`` at 1 kHz (both arm stations in lockstep, in
  process): node step CPU time, MPSMC and plant times.

The revision is exported with ``git archive`` into a temporary folder laid out as
the ``teleop`` namespace and put first on ``PYTHONPATH`` (the editable install of
this checkout comes after it on the import path); its compiled kernels are built from its
own C sources with its ``setup.py``. The benchmark scripts themselves are
this checkout's in both cases.

Run:  ``.venv/bin/python benchmarks/bench_cpu_compare.py [--baseline main] [--rounds 3] [--ticks 1200]
[--kernels numpy,native] [--components] [--plant-kernel native] [--realtime 20]`` (``--components``: the per-part CPU table of
``bench_arm.py --components`` for both versions).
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

_IDEAL = r"""
import gc, sys, tempfile, time
from pathlib import Path
import numpy as np
import teleop.master, teleop.slave
from teleop.channel.transport import LoopbackPair
from teleop.common.runtime.drivers import LockstepInbox
from teleop.common.runtime.mcaplog import McapLog
from teleop.common.runtime.node import StationNode
from teleop.common.runtime.scenario import load_scenario
N = {ticks}
sc = load_scenario({scenario!r}, ["master.rate=1000", "slave.rate=1000", f"scenario.duration={{N / 1000 + 0.1}}"])
pair = LoopbackPair()
tmp = Path(tempfile.mkdtemp(prefix="cpu_compare_ideal_"))
logs = {{r: McapLog(tmp / f"{{r}}.mcap", chunk_size=sc.log.chunk_size, flush_interval_s=None, background=True)
        for r in ("master", "slave")}}
nodes = {{r: StationNode(r, sc, send=getattr(pair, r).send, schedule="stamp", log=logs[r]) for r in ("master", "slave")}}
ep = {{"master": pair.master, "slave": pair.slave}}
inbox = {{r: LockstepInbox(n) for r, n in nodes.items()}}
for n in nodes.values():
    n.publish()
cpu = {{r: [] for r in nodes}}
tt = time.thread_time_ns
gc.collect(); gc.freeze(); gc.disable()
for _ in range(N):
    for role in ("master", "slave"):
        node = nodes[role]
        t_ns = node.k * node.period_ns
        c0 = tt()
        inbox[role].feed(ep[role].drain(), t_ns)
        inbox[role].admit_until(t_ns)
        node.step()
        cpu[role].append(tt() - c0)
gc.enable()
for lg in logs.values():
    lg.close()
for role, c in cpu.items():
    c = np.array(c[50:]) / 1e3
    print(f"  ideal {{role:6s}} node step CPU p50 {{np.percentile(c, 50):6.1f}} p99 {{np.percentile(c, 99):6.1f}} us "
          f"(sec4_6, 1 kHz, lockstep in process)", flush=True)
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
    # the compiled MPSMC tick and plant period are build products, not in git: the
    # revision's own C sources are built with its setup.py (else ``kernel="native"`` is
    # refused there, or would run this checkout's kernel)
    if (src / "setup.py").is_file():
        subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=src, check=True,
                       capture_output=True)
        for so in src.glob("common/**/_*.so"):
            shutil.copy2(so, pkg / so.relative_to(src))
    return dest / "pkg"


def _run(label: str, pythonpath: str | None, ticks: int, arm_ticks: int, kernels: str = "numpy,native",
         components: bool = False, mpsmc: bool = True, plant_kernel: str = "numpy", realtime_s: float = 0.0) -> None:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    print(f"{label}  (load average {os.getloadavg()[0]:.2f})", flush=True)
    code = _MPSMC.format(bench=str(ROOT / "benchmarks"), ticks=ticks)
    if mpsmc:
        subprocess.run([sys.executable, "-c", code], env=env, check=True)
    ideal = _IDEAL.format(ticks=max(arm_ticks, 2000), scenario=str(ROOT / "deploy" / "scenarios" / "sec4_6.toml"))
    subprocess.run([sys.executable, "-c", ideal], env=env, check=True)
    arm = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_arm.py"), "--skip-realtime", "--rates", "1000",
         "--ticks", str(arm_ticks), "--kernels", kernels]
        + (["--components"] if components else []) + (["--plant-kernel", plant_kernel] if plant_kernel != "numpy" else []),
        env=env, check=True, capture_output=True, text=True,
    ).stdout
    keep = ("node step", "MPSMC ", "plant", "rest of node", "in process, MPSMC kernel", "CPU per tick of each",
            "station", "channel", "recorder", "publish", "node:", "master:", "slave:")
    for line in arm.splitlines():
        if any(k in line for k in keep):
            print("  arm " + line.strip(), flush=True)
    if realtime_s > 0:  # both arm station processes in real time (they inherit PYTHONPATH)
        rt = subprocess.run(
            [sys.executable, str(ROOT / "benchmarks" / "bench_arm.py"), "--rates", "1000", "--ticks", "100",
             "--duration", str(realtime_s), "--kernels", kernels]
            + (["--plant-kernel", plant_kernel] if plant_kernel != "numpy" else []),
            env=env, check=True, capture_output=True, text=True,
        ).stdout
        for line in rt.splitlines():
            if "real time, kernel" in line:
                print("  rt  " + line.strip(), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="main", help="git revision to compare with (default main)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=1200, help="MPSMC ticks per controller (default 1200)")
    ap.add_argument("--arm-ticks", type=int, default=1500, help="bench_arm in-process ticks (default 1500)")
    ap.add_argument("--kernels", default="numpy,native", help="bench_arm --kernels (default numpy,native)")
    ap.add_argument("--components", action="store_true", help="bench_arm --components: CPU per tick of each part")
    ap.add_argument("--arm-only", action="store_true", help="only bench_arm (not the three bench_mpsmc controllers)")
    ap.add_argument("--plant-kernel", choices=("numpy", "native"), default="numpy",
                    help="bench_arm --plant-kernel: the stations' plant period in Python (default) or compiled")
    ap.add_argument("--realtime", type=float, default=0.0, metavar="S",
                    help="also run both arm stations in real time for S seconds per round and version "
                         "(deadline misses, step p50/p99)")
    args = ap.parse_args()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench_cpu_compare_") as tmp:
        base = _export(args.baseline, Path(tmp))
        for r in range(1, args.rounds + 1):
            _run(f"round {r}: baseline {args.baseline}", str(base), args.ticks, args.arm_ticks, args.kernels,
                 args.components, not args.arm_only, args.plant_kernel, args.realtime)
            _run(f"round {r}: this checkout ({head} + working tree)", None, args.ticks, args.arm_ticks, args.kernels,
                 args.components, not args.arm_only, args.plant_kernel, args.realtime)


if __name__ == "__main__":
    main()
