"""Step time, CPU time and real-time deadline misses of the ``arm`` stations (issues 7, 15).

Prints, on this machine, in one run:

1. in process, per station and rate (no transport, MCAP log written by a writer
   process and handed to it after each step, as in the station processes): the station's ``step`` (MuJoCo
   plant period + MPSMC + QP), split into the controller (``MPSMC.step``), its QP share
   and the plant; the whole node step (channel, watchdog, scheme, station, encode,
   records) and its CPU time on the thread (``time.thread_time_ns``), p50 and p99 over
   a Sec. 4.7 press (``deploy/scenarios/sec4_7_arm.toml``), with the cyclic GC frozen
   and off as in the real-time loop. Beside each, its floor measured on the same
   ticks: bare pinocchio ``computeAllTerms`` on the controller's model (what any
   controller pays for B, n, J), bare ``mj_step`` x the physics sub-steps of a
   period on a scratch copy of the plant's state; and the ratio;
2. a real-time run of both station processes over Zenoh on loopback at each rate
   (``--duration`` s each, default 20): steps, deadline misses (a step ending after
   its period), step time and step CPU time p50/p99, where the time goes (``/loop/arm``:
   controller, plant; the rest is node, channel, Zenoh put, MCAP encoding), start
   lateness, beside the floors of 1;
3. the targets of issue 15 with met / NOT met: both stations at 1 kHz real time with
   deadline misses <= 0.1 % and p99 step <= 400 us; the 7-DoF MPSMC step (closed-form
   path) p99 <= 150 us (in process, at 1 kHz).

Other sessions may share the cores of this machine: the load average before and after
each run is printed beside its figures; on a loaded machine the wall-clock figures
(misses, p99) measure the load, the CPU times much less so.

The headline (issue 15): ``.venv/bin/python benchmarks/bench_arm.py --duration 60 --rates 1000``.
``--rt-priority N`` runs the station processes with ``TELEOP_RT_PRIORITY=N``
(``SCHED_FIFO``, where the OS allows; without it the scenario's ``rt_priority``, 10 by
default; ``--rt-priority 0``: normal scheduling); ``--pin`` pins the master's loop to
CPU 0 and the slave's to CPU 1.

``--kernels numpy,native`` (the default) runs every part once per value of the
stations' ``kernel`` option, side by side: the numpy reference path of the MPSMC and
its opt-in compiled closed-form tick (:mod:`teleop.common.control.mpsmc.native`); the
MPSMC's CPU time on the thread is printed beside its wall time.

``--components`` adds a lockstep pass that times every part of both node steps per tick
(CPU time on the thread): MPSMC; the plant split into MuJoCo's own ``mj_step1`` +
``mj_step2`` and the Python around them (friction, the environment force hook,
``_check``); the station's TCP/sensor reads; the channel's receive and deliver path;
the recorder's writes (encode + queue); the publish (view, encode, put); and the node
step against its CPU budget at 1 kHz (p99 <= 400 us: met / NOT met).

Usage: ``.venv/bin/python benchmarks/bench_arm.py [--duration 20] [--ticks 1500] [--rates 250,1000]
[--skip-realtime] [--rt-priority N] [--pin] [--kernels numpy,native] [--components]
[--plant-kernel numpy|native]`` (``--plant-kernel native``: the stations' opt-in compiled plant
period, ``options.plant_kernel``).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
from teleop.common.runtime.mcaplog import read_arrays
from teleop.common.runtime.scenario import load_scenario
from teleop.demo import free_port, loopback_overrides, run_pair

SCENARIO = str(Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "sec4_7_arm.toml")
RATES = {250: ["master.rate=250", "slave.rate=250"], 1000: ["master.rate=1000", "slave.rate=1000"]}


def _pct(a: np.ndarray) -> str:
    a = np.asarray(a, dtype=float)
    return f"p50 {np.percentile(a, 50) * 1e6:7.0f} us  p99 {np.percentile(a, 99) * 1e6:7.0f} us"


def _floors(core, scratch) -> tuple[float, float]:
    """Bare pinocchio ``computeAllTerms`` and bare ``mj_step`` x sub-steps at the core's
    current state, on their own data (the station's are not touched) [s]."""
    import mujoco
    import pinocchio as pin

    pdata, mdata = scratch
    q, v = core.plant.data.qpos, core.plant.data.qvel
    t0 = time.perf_counter()
    pin.computeAllTerms(core.ctrl.model.pin_model, pdata, q, v)
    t1 = time.perf_counter()
    m = core.plant.model
    mdata.qpos[:] = q
    mdata.qvel[:] = v
    mdata.qfrc_applied[:] = core.plant.data.qfrc_applied
    t2 = time.perf_counter()
    for _ in range(core.plant.substeps):
        mujoco.mj_step(m, mdata)
    t3 = time.perf_counter()
    return t1 - t0, t3 - t2


def _ratio(a: np.ndarray, b: np.ndarray) -> str:
    return (f"x{np.percentile(a, 50) / max(np.percentile(b, 50), 1e-12):5.1f} p50, "
            f"x{np.percentile(a, 99) / max(np.percentile(b, 99), 1e-12):5.1f} p99")


#: the stations' ``plant_kernel`` option in every run (``--plant-kernel``)
PLANT_KERNEL = ["numpy"]


def _kernel_overrides(kernel: str) -> list[str]:
    pk = PLANT_KERNEL[0]
    ov = [f'master.options.kernel="{kernel}"', f'slave.options.kernel="{kernel}"']
    if pk != "numpy":  # (only then: a revision without the option runs the default too)
        ov += [f'master.options.plant_kernel="{pk}"', f'slave.options.plant_kernel="{pk}"']
    return ov


class _CpuTimed:
    """Wraps a controller's ``step`` to keep its CPU time on the thread (``thread_time_ns``)."""

    def __init__(self, ctrl) -> None:
        self.step_fn, self.cpu = ctrl.step, 0.0

    def __call__(self, *a, **kw):
        c0 = time.thread_time_ns()
        out = self.step_fn(*a, **kw)
        self.cpu = (time.thread_time_ns() - c0) * 1e-9
        return out


def bench_inprocess(rate: int, ticks: int, kernel: str = "numpy") -> dict[str, dict[str, np.ndarray]]:
    """Times ``ticks`` steps of each station node in lockstep, in this process."""
    import mujoco
    import teleop.master  # noqa: F401  (registers the station factories)
    import teleop.slave  # noqa: F401
    from teleop.channel.transport import LoopbackPair
    from teleop.common.runtime.drivers import LockstepInbox
    from teleop.common.runtime.mcaplog import McapLog
    from teleop.common.runtime.node import StationNode

    sc = load_scenario(SCENARIO, RATES[rate] + [f"scenario.duration={ticks / rate + 0.1}"] + _kernel_overrides(kernel))
    pair = LoopbackPair()
    tmp = Path(tempfile.mkdtemp(prefix="bench_arm_inproc_"))
    logs = {r: McapLog(tmp / f"{r}.mcap", chunk_size=sc.log.chunk_size, flush_interval_s=None, background="process")
            for r in ("master", "slave")}
    nodes = {r: StationNode(r, sc, send=getattr(pair, r).send, schedule="stamp", log=logs[r])
             for r in ("master", "slave")}
    ep = {"master": pair.master, "slave": pair.slave}
    inbox = {r: LockstepInbox(n) for r, n in nodes.items()}
    keys = ("node", "cpu", "station", "control", "control_cpu", "qp", "plant", "floor_pin", "floor_mj", "closed_form")
    times: dict[str, dict[str, list[float]]] = {r: {k: [] for k in keys} for r in nodes}
    scratch = {r: (n.station.core.ctrl.model.pin_model.createData(), mujoco.MjData(n.station.core.plant.model))
               for r, n in nodes.items()}
    timers = {}
    for r, n in nodes.items():
        ctrl = n.station.core.ctrl
        timers[r] = ctrl.step = _CpuTimed(ctrl)  # an instance attribute shadows the method
    for n in nodes.values():
        n.publish()
    load0 = os.getloadavg()[0]
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for _ in range(ticks):
            for role in ("master", "slave"):
                node = nodes[role]
                t_ns = node.k * node.period_ns
                c0 = time.thread_time_ns()
                t0 = time.perf_counter()
                inbox[role].feed(ep[role].drain(), t_ns)
                inbox[role].admit_until(t_ns)
                node.step()
                t1 = time.perf_counter()
                c1 = time.thread_time_ns()
                core = node.station.core
                tm = core.timing
                rec = times[role]
                rec["node"].append(t1 - t0)
                rec["cpu"].append((c1 - c0) * 1e-9)
                rec["station"].append(tm["control"] + tm["plant"])
                rec["control"].append(tm["control"])
                rec["control_cpu"].append(timers[role].cpu)
                rec["qp"].append(tm["qp"])
                rec["plant"].append(tm["plant"])
                rec["closed_form"].append(core.last.qp is None)
                fp, fm = _floors(core, scratch[role])
                rec["floor_pin"].append(fp)
                rec["floor_mj"].append(fm)
                logs[role].pump()  # as the real-time loop does, after the step
    finally:
        gc.enable()
        gc.unfreeze()
        for lg in logs.values():
            lg.close()
    print(f"\nin process, MPSMC kernel {kernel!r}, {rate} Hz ({1e6 / rate:.0f} us period), {ticks} ticks per station, "
          f"{nodes['slave'].scenario.slave.substeps} physics steps per tick (load average {load0:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after):")
    out = {}
    skip = 20  # first ticks: caches, allocators
    for role, rec in times.items():
        r = {k: np.asarray(v[skip:], dtype=float) for k, v in rec.items()}
        floor = r["floor_pin"] + r["floor_mj"]
        print(f"  {role:6s} node step      {_pct(r['node'])}   CPU {_pct(r['cpu'])}")
        print(f"         station step   {_pct(r['station'])}   floor {_pct(floor)}   {_ratio(r['station'], floor)}")
        print(f"         MPSMC          {_pct(r['control'])}   floor (pinocchio computeAllTerms) "
              f"{_pct(r['floor_pin'])}   {_ratio(r['control'], r['floor_pin'])}   "
              f"(closed-form fast path on {r['closed_form'].mean():.1%} of ticks)")
        print(f"           its CPU      {_pct(r['control_cpu'])}")
        print(f"           of which QP  {_pct(r['qp'])}")
        print(f"         plant          {_pct(r['plant'])}   floor (mj_step x sub-steps) {_pct(r['floor_mj'])}   "
              f"{_ratio(r['plant'], r['floor_mj'])}")
        rest = r["node"] - r["station"]
        print(f"         rest of node   {_pct(rest)}   (channel, watchdog, scheme, encode, records)")
        out[role] = r
    return out


class _Acc:
    """CPU time on the thread (``thread_time_ns``) and calls of one wrapped function."""

    __slots__ = ("calls", "ns")

    def __init__(self) -> None:
        self.ns = self.calls = 0


def _timed(fn, acc: _Acc):
    tt = time.thread_time_ns

    def wrapper(*a, **kw):
        c0 = tt()
        try:
            return fn(*a, **kw)
        finally:
            acc.ns += tt() - c0
            acc.calls += 1
    return wrapper


#: CPU budget of a whole node step at 1 kHz (issue 15: step p99 <= 400 us)
NODE_CPU_BUDGET_S = 400e-6


def bench_components(rate: int, ticks: int, kernel: str = "numpy") -> dict[str, dict[str, float]]:
    """CPU time per tick of each part of both station nodes, in lockstep in this process.

    Every part is wrapped in a ``thread_time_ns`` accumulator (about 0.3 us per call
    of its own, inside the figure), so the parts sum to a little more than the plain
    node step of :func:`bench_inprocess`; ``mj_step1``/``mj_step2`` are MuJoCo's own C
    work, everything else in ``plant`` is the Python wrapper around it.
    """
    import mujoco
    import teleop.master  # noqa: F401
    import teleop.slave  # noqa: F401
    from teleop.channel.transport import LoopbackPair
    from teleop.common.runtime.drivers import LockstepInbox
    from teleop.common.runtime.mcaplog import McapLog
    from teleop.common.runtime.node import StationNode

    sc = load_scenario(SCENARIO, RATES[rate] + [f"scenario.duration={ticks / rate + 0.2}"] + _kernel_overrides(kernel))
    pair = LoopbackPair()
    tmp = Path(tempfile.mkdtemp(prefix="bench_arm_parts_"))
    logs = {r: McapLog(tmp / f"{r}.mcap", chunk_size=sc.log.chunk_size, flush_interval_s=None, background="process")
            for r in ("master", "slave")}
    nodes = {r: StationNode(r, sc, send=getattr(pair, r).send, schedule="stamp", log=logs[r])
             for r in ("master", "slave")}
    ep = {"master": pair.master, "slave": pair.slave}
    inbox = {r: LockstepInbox(n) for r, n in nodes.items()}
    parts = ("node step", "station step", "MPSMC", "plant", "plant: mj_step1+mj_step2", "plant: friction",
             "plant: environment hook", "plant: _check", "station: TCP, sensor, reference", "channel: receive",
             "channel: deliver", "recorder writes", "publish (view, encode, put)")
    acc = {r: {k: _Acc() for k in parts} for r in nodes}
    current = {"role": "master"}
    mj = {name: getattr(mujoco, name) for name in ("mj_step1", "mj_step2")}
    mj_acc = {r: acc[r]["plant: mj_step1+mj_step2"] for r in nodes}

    def mj_wrap(fn):
        tt = time.thread_time_ns

        def w(m, d):
            c0 = tt()
            fn(m, d)
            a = mj_acc[current["role"]]
            a.ns += tt() - c0
        return w

    for name, fn in mj.items():
        setattr(mujoco, name, mj_wrap(fn))
    try:
        for r, n in nodes.items():
            a, core = acc[r], n.station.core
            plant = core.plant
            core.ctrl.step = _timed(core.ctrl.step, a["MPSMC"])
            plant.step = _timed(plant.step, a["plant"])
            object.__setattr__(plant.friction, "torque", _timed(plant.friction.torque, a["plant: friction"]))
            core.law.apply = _timed(core.law.apply, a["plant: environment hook"])
            plant._check = _timed(plant._check, a["plant: _check"])
            n.station.step = _timed(n.station.step, a["station step"])
            core.tcp = _timed(core.tcp, a["station: TCP, sensor, reference"])
            core.measure = _timed(core.measure, a["station: TCP, sensor, reference"])
            n.recorder.write = _timed(n.recorder.write, a["recorder writes"])
            n.publish = _timed(n.publish, a["publish (view, encode, put)"])
            n.link.deliver = _timed(n.link.deliver, a["channel: deliver"])
            inbox[r].feed = _timed(inbox[r].feed, a["channel: receive"])
            inbox[r].admit_until = _timed(inbox[r].admit_until, a["channel: receive"])
        for n in nodes.values():
            n.publish()

        def run(count: int) -> None:
            tt = time.thread_time_ns
            for _ in range(count):
                for role in ("master", "slave"):
                    current["role"] = role
                    node = nodes[role]
                    t_ns = node.k * node.period_ns
                    c0 = tt()
                    inbox[role].feed(ep[role].drain(), t_ns)
                    inbox[role].admit_until(t_ns)
                    node.step()
                    a = acc[role]["node step"]
                    a.ns += tt() - c0
                    a.calls += 1
                    logs[role].pump()

        run(20)
        for r in acc.values():
            for a in r.values():
                a.ns = a.calls = 0
        load0 = os.getloadavg()[0]
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            run(ticks)
        finally:
            gc.enable()
            gc.unfreeze()
    finally:
        for name, fn in mj.items():
            setattr(mujoco, name, fn)
        for lg in logs.values():
            lg.close()
    print(f"\nCPU per tick of each part (thread time, lockstep in process, MPSMC kernel {kernel!r}, {rate} Hz, "
          f"{ticks} ticks, load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after; each wrapper adds "
          f"~0.3 us per call):")
    out: dict[str, dict[str, float]] = {}
    for role, a in acc.items():
        per = {k: v.ns / ticks * 1e-3 for k, v in a.items()}
        plant_py = per["plant"] - per["plant: mj_step1+mj_step2"]
        node_rest = (per["node step"] - per["station step"] - per["channel: receive"] - per["channel: deliver"]
                     - per["recorder writes"] - per["publish (view, encode, put)"])
        station_rest = per["station step"] - per["MPSMC"] - per["plant"] - per["station: TCP, sensor, reference"]
        print(f"  {role}:")
        native_plant = PLANT_KERNEL[0] == "native"
        for k in parts:
            if native_plant and k.startswith("plant: ") and k != "plant: _check":
                continue  # inside the one compiled call (plant_kernel = "native"): not seen from Python
            print(f"    {k:34s} {per[k]:7.1f} us")
        if native_plant:
            print(f"    {'plant: compiled period + _check':34s} {per['plant']:7.1f} us   (plant_kernel 'native')")
        else:
            print(f"    {'plant: Python around mj_step':34s} {plant_py:7.1f} us")
        print(f"    {'station: rest (records, FIR, log3)':34s} {station_rest:7.1f} us")
        print(f"    {'node: rest (watchdog, scheme, ...)':34s} {node_rest:7.1f} us")
        out[role] = {**per, "plant python": plant_py, "node rest": node_rest}
    return out


def bench_realtime(rate: int, seconds: float, floors: dict[str, dict[str, np.ndarray]] | None = None,
                   rt_priority: int | None = None, pin: bool = False, kernel: str = "numpy",
                   writer: str = "auto") -> dict[str, dict[str, float]]:
    """Runs both station processes in real time (``log.writer`` = ``writer``); returns their loop figures."""
    out_dir = Path(tempfile.mkdtemp(prefix=f"bench_arm_{rate}_{kernel}_{writer}_"))
    ov = RATES[rate] + _kernel_overrides(kernel) + [f"scenario.duration={seconds}", 'scenario.clock="realtime"',
                        f'log.writer="{writer}"',
                        # a long hold: the press lasts the whole run
                        f"master.operator.hold_time={max(1.0, seconds - 6.0)}"]
    ov += loopback_overrides(free_port(), f"teleop/bench-arm-{uuid.uuid4().hex[:8]}")
    load0 = os.getloadavg()[0]
    env = {}
    if rt_priority is not None:
        env["TELEOP_RT_PRIORITY"] = str(rt_priority)
    if pin:
        env.update(TELEOP_CPUS_MASTER="0", TELEOP_CPUS_SLAVE=str(min(1, (os.cpu_count() or 1) - 1)))
    rc_m, rc_s, text = run_pair(SCENARIO, ov, out_dir, timeout_s=seconds * 3 + 90, env=env)
    load1 = os.getloadavg()[0]
    print(f"\nreal time, MPSMC kernel {kernel!r}, log writer {writer!r}, two processes over Zenoh, {rate} Hz, {seconds:g} s "
          f"(load average {load0:.2f} before, {load1:.2f} after; logs in {out_dir}"
          f"{'' if rt_priority is None else ('; SCHED_FIFO %d' % rt_priority if rt_priority else '; normal scheduling')}"
          f"{'; master loop on CPU 0, slave loop on CPU 1' if pin else ''}):")
    if rc_m or rc_s:
        print(f"  stations failed (master {rc_m}, slave {rc_s}):\n{text}")
        return {}
    res = {}
    for role in ("master", "slave"):
        rep = json.loads((out_dir / f"{role}.json").read_text())["loop"]
        logs = read_arrays(out_dir / f"{role}.mcap", ["/loop", "/loop/arm", "/arm"])
        loop, arm_t = logs["/loop"], logs["/loop/arm"]
        st = np.asarray(loop["step_time"])
        statuses = dict(zip(*np.unique(logs["/arm"]["status"], return_counts=True)))
        rest = st - arm_t["control"] - arm_t["plant"]
        print(f"  {role:6s} steps {rep['steps']}, deadline misses {rep['deadline_misses']} "
              f"({rep['deadline_miss_ratio']:.2%}), rate {rep['steps_per_s']:.1f}/s, {rep.get('scheduling', '?')}, "
              f"MPSMC statuses "
              f"{ {str(k): int(v) for k, v in statuses.items()} }")
        cpu = np.asarray(loop["cpu_time"]) if "cpu_time" in loop else np.full_like(st, np.nan)
        print(f"         step      {_pct(st)}   start lateness p99 {np.percentile(loop['period_error'], 99) * 1e6:.0f} us")
        print(f"         step CPU  {_pct(cpu)}   (thread time of the loop)")
        if floors and role in floors:
            f = floors[role]["floor_pin"] + floors[role]["floor_mj"]
            print(f"         floor     {_pct(f)}   (pinocchio + mj_step, in process)   step {_ratio(st, f)}")
        print(f"         MPSMC     {_pct(arm_t['control'])}   (QP {_pct(arm_t['qp'])})")
        print(f"         plant     {_pct(arm_t['plant'])}")
        print(f"         rest      {_pct(rest)}   (node, channel, Zenoh put, MCAP encoding)")
        res[role] = {"miss_ratio": rep["deadline_miss_ratio"], "p99": float(np.percentile(st, 99)),
                     "cpu_p99": float(np.nanpercentile(cpu, 99)), "cpu_p50": float(np.nanpercentile(cpu, 50)),
                     "p50": float(np.percentile(st, 50))}
    return res


def _verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", "--seconds", dest="duration", type=float, default=20.0,
                   help="length of each real-time run [s] (default 20; the issue-15 headline: 60)")
    p.add_argument("--ticks", type=int, default=1500, help="in-process ticks per station and rate (default 1500)")
    p.add_argument("--skip-realtime", action="store_true", help="only the in-process timing")
    p.add_argument("--rates", default="250,1000", help="control rates to run, comma-separated (default 250,1000)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run the station processes with TELEOP_RT_PRIORITY=N (SCHED_FIFO where allowed)")
    p.add_argument("--pin", action="store_true",
                   help="pin the master's loop to CPU 0 and the slave's to CPU 1 (TELEOP_CPUS_MASTER/SLAVE)")
    p.add_argument("--plant-kernel", choices=("numpy", "native"), default="numpy",
                   help="the stations' plant_kernel option: the plant's period in Python (default) or compiled")
    p.add_argument("--components", action="store_true",
                   help="also time each part of the node step (plant wrapper, channel, recorder, ...) per tick")
    p.add_argument("--kernels", default="numpy,native",
                   help="the stations' MPSMC kernel option values to run side by side (default numpy,native)")
    p.add_argument("--log-writers", default="auto",
                   help="the stations' log.writer values to run side by side in real time, comma-separated "
                        "(auto = a writer process; e.g. process,thread)")
    args = p.parse_args()
    PLANT_KERNEL[0] = args.plant_kernel
    rates = [int(r) for r in args.rates.split(",")]
    kernels = [k for k in args.kernels.split(",") if k]
    writers = [w for w in args.log_writers.split(",") if w]
    print(f"bench_arm: {os.cpu_count()} CPUs, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}, "
          f"kernels {kernels}, plant kernel {args.plant_kernel!r}")
    inproc = {(rate, kernel): bench_inprocess(rate, args.ticks, kernel) for rate in rates for kernel in kernels}
    parts = {}
    if args.components:
        parts = {(rate, kernel): bench_components(rate, args.ticks, kernel) for rate in rates for kernel in kernels}
    lines = []
    if 1000 in rates:
        for kernel in kernels:
            for role, r in inproc[1000, kernel].items():
                cfm = r["closed_form"].astype(bool)
                cf, cfc = r["control"][cfm], r["control_cpu"][cfm]
                if cf.size:
                    p50, p99 = np.percentile(cf, 50) * 1e6, np.percentile(cf, 99) * 1e6
                    fl = np.percentile(r["floor_pin"], 99) * 1e6
                    lines.append(f"7-DoF MPSMC step (closed form), kernel {kernel!r}, {role:6s}, in process 1 kHz: p50 "
                                 f"{p50:.0f} / p99 {p99:.0f} us, CPU p50 {np.percentile(cfc, 50) * 1e6:.0f} / p99 "
                                 f"{np.percentile(cfc, 99) * 1e6:.0f} us (floor p99 {fl:.0f} us) vs p99 <= 150 us: "
                                 f"{_verdict(p99 <= 150)}")
            for role, r in inproc[1000, kernel].items():
                st = r["station"]
                cpu99 = np.percentile(r["cpu"], 99)
                lines.append(f"arm station step (MPSMC + plant), kernel {kernel!r}, {role:6s}, in process 1 kHz: p50 "
                             f"{np.percentile(st, 50) * 1e6:.0f} / p99 {np.percentile(st, 99) * 1e6:.0f} us; node step "
                             f"CPU p50 {np.percentile(r['cpu'], 50) * 1e6:.0f} / p99 "
                             f"{cpu99 * 1e6:.0f} us vs CPU p99 <= {NODE_CPU_BUDGET_S * 1e6:.0f} us: "
                             f"{_verdict(cpu99 <= NODE_CPU_BUDGET_S)}")
    for (rate, kernel), per_role in parts.items():
        if rate != 1000:
            continue
        for role, per in per_role.items():
            if PLANT_KERNEL[0] == "native":
                lines.append(f"plant (compiled period, plant_kernel 'native'), kernel {kernel!r}, {role:6s}: "
                             f"{per['plant']:.0f} us CPU per tick (no target of its own)")
                continue
            lines.append(f"plant wrapper, kernel {kernel!r}, {role:6s}: {per['plant']:.0f} us CPU per tick, of which "
                         f"{per['plant python']:.0f} us Python around mj_step1+mj_step2 "
                         f"({per['plant: mj_step1+mj_step2']:.0f} us) (no target of its own)")
    if not args.skip_realtime:
        for rate in rates:
            for kernel, writer in ((k, w) for k in kernels for w in writers):
                r = bench_realtime(rate, args.duration, inproc.get((rate, kernel)), args.rt_priority, args.pin, kernel,
                                   writer)
                if rate != 1000:
                    continue
                if not r:
                    lines.append(f"arm stations at 1 kHz real time, kernel {kernel!r}, log writer {writer!r}: "
                                 "the run failed: NOT met")
                for role, v in r.items():
                    lines.append(f"arm {role:6s} 1 kHz real time, kernel {kernel!r}, log writer {writer!r}: deadline misses "
                                 f"{v['miss_ratio']:.3%} vs <= 0.1 %: {_verdict(v['miss_ratio'] <= 1e-3)}; step p50 "
                                 f"{v['p50'] * 1e6:.0f} / p99 {v['p99'] * 1e6:.0f} us vs p99 <= 400 us: "
                                 f"{_verdict(v['p99'] <= 400e-6)} (CPU p50 {v['cpu_p50'] * 1e6:.0f} / p99 "
                                 f"{v['cpu_p99'] * 1e6:.0f} us)")
    print(f"\ntargets (issue 15; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}):")
    if not lines:
        print("  (none at these rates: the targets are at 1000 Hz)")
    for line in lines:
        print("  " + line)


if __name__ == "__main__":
    main()
