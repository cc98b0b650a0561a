"""Step time and real-time deadline misses of the ``arm`` stations (issue 7).

Prints, on this machine, in one run:

1. per-station step time at 250 Hz and 1 kHz, in process (no transport): the
   station's ``step`` (MuJoCo plant period + MPSMC + QP), split into the controller
   (``MPSMC.step``: pinocchio model, task terms, sliding mode, closed-form hierarchy or
   QP cascade, inverse dynamics), its QP share, and the plant (physics sub-steps with
   friction and the grip/slab force law); and the whole node step (channel, watchdog,
   scheme, station, encode, memory records), p50 and p99 over a Sec. 4.7 press
   (``deploy/scenarios/sec4_7_arm.toml``) with the cyclic GC frozen as in the real-time
   loop;
2. a real-time run of both station processes over Zenoh on loopback at 250 Hz and at
   1 kHz (``--seconds`` each, default 20): steps, deadline misses (a step ending after
   its period), step time p50/p99 and where it goes (``/loop/arm``: controller, plant;
   the rest is node, Zenoh and MCAP logging), start-of-step lateness p99.

Target (issue 7): both stations hold 1 kHz with p99 step <= 400 us and misses <= 0.1 %.
Other sessions share the 2 cores of this machine: the load average before and after
each real-time run is printed beside its figures.

Usage: ``.venv/bin/python benchmarks/bench_arm.py [--seconds 20] [--ticks 1500] [--rates 250,1000]
[--skip-realtime]``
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


def bench_inprocess(rate: int, ticks: int) -> dict[str, float]:
    """Times ``ticks`` steps of each station node in lockstep, in this process."""
    import teleop.master  # noqa: F401  (registers the station factories)
    import teleop.slave  # noqa: F401
    from teleop.channel.transport import LoopbackPair
    from teleop.common.runtime.drivers import LockstepInbox
    from teleop.common.runtime.node import StationNode

    sc = load_scenario(SCENARIO, RATES[rate] + [f"scenario.duration={ticks / rate + 0.1}"])
    pair = LoopbackPair()
    nodes = {"master": StationNode("master", sc, send=pair.master.send, schedule="stamp", memory=True),
             "slave": StationNode("slave", sc, send=pair.slave.send, schedule="stamp", memory=True)}
    ep = {"master": pair.master, "slave": pair.slave}
    inbox = {r: LockstepInbox(n) for r, n in nodes.items()}
    times: dict[str, dict[str, list[float]]] = {r: {"node": [], "station": [], "control": [], "qp": [], "plant": []}
                                                for r in nodes}
    for n in nodes.values():
        n.publish()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for _ in range(ticks):
            for role in ("master", "slave"):
                node = nodes[role]
                t_ns = node.k * node.period_ns
                inbox[role].feed(ep[role].drain(), t_ns)
                inbox[role].admit_until(t_ns)
                t0 = time.perf_counter()
                node.step()
                t1 = time.perf_counter()
                tm = node.station.core.timing
                rec = times[role]
                rec["node"].append(t1 - t0)
                rec["station"].append(tm["control"] + tm["plant"])
                rec["control"].append(tm["control"])
                rec["qp"].append(tm["qp"])
                rec["plant"].append(tm["plant"])
    finally:
        gc.enable()
        gc.unfreeze()
    print(f"\nin process, {rate} Hz ({1e6 / rate:.0f} us period), {ticks} ticks per station, "
          f"{nodes['slave'].scenario.slave.substeps} physics steps per tick:")
    out = {}
    for role, rec in times.items():
        skip = 20  # first ticks: caches, allocators
        arm = nodes[role].recorder.columns("/arm")
        qp_cf = float(np.mean([s.startswith("closed-form") for s in arm["qp"]]))
        print(f"  {role:6s} station step  {_pct(rec['station'][skip:])}   (closed-form fast path on {qp_cf:.1%} of ticks)")
        print(f"         MPSMC          {_pct(rec['control'][skip:])}")
        print(f"           of which QP  {_pct(rec['qp'][skip:])}")
        print(f"         plant          {_pct(rec['plant'][skip:])}")
        print(f"         node step      {_pct(rec['node'][skip:])}")
        out[f"{role}_station_p99"] = float(np.percentile(rec["station"][skip:], 99))
    return out


def bench_realtime(rate: int, seconds: float) -> dict[str, dict[str, float]]:
    """Runs both station processes in real time; returns their loop figures."""
    out_dir = Path(tempfile.mkdtemp(prefix=f"bench_arm_{rate}_"))
    ov = RATES[rate] + [f"scenario.duration={seconds}", 'scenario.clock="realtime"',
                        # a long hold: the press lasts the whole run
                        f"master.operator.hold_time={max(1.0, seconds - 6.0)}"]
    ov += loopback_overrides(free_port(), f"teleop/bench-arm-{uuid.uuid4().hex[:8]}")
    load0 = os.getloadavg()[0]
    rc_m, rc_s, text = run_pair(SCENARIO, ov, out_dir, timeout_s=seconds * 3 + 90)
    load1 = os.getloadavg()[0]
    print(f"\nreal time, two processes over Zenoh, {rate} Hz, {seconds:g} s "
          f"(load average {load0:.2f} before, {load1:.2f} after; logs in {out_dir}):")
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
              f"({rep['deadline_miss_ratio']:.2%}), rate {rep['steps_per_s']:.1f}/s, MPSMC statuses "
              f"{ {str(k): int(v) for k, v in statuses.items()} }")
        print(f"         step      {_pct(st)}   start lateness p99 {np.percentile(loop['period_error'], 99) * 1e6:.0f} us")
        print(f"         MPSMC     {_pct(arm_t['control'])}   (QP {_pct(arm_t['qp'])})")
        print(f"         plant     {_pct(arm_t['plant'])}")
        print(f"         rest      {_pct(rest)}   (node, channel, Zenoh put, MCAP writes)")
        res[role] = {"miss_ratio": rep["deadline_miss_ratio"], "p99": float(np.percentile(st, 99))}
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="length of each real-time run [s] (default 20)")
    p.add_argument("--ticks", type=int, default=1500, help="in-process ticks per station and rate (default 1500)")
    p.add_argument("--skip-realtime", action="store_true", help="only the in-process timing")
    p.add_argument("--rates", default="250,1000", help="control rates to run, comma-separated (default 250,1000)")
    args = p.parse_args()
    rates = [int(r) for r in args.rates.split(",")]
    for rate in rates:
        bench_inprocess(rate, args.ticks)
    if args.skip_realtime:
        return
    met = True
    lines = []
    for rate in rates:
        r = bench_realtime(rate, args.seconds)
        if not r:
            met = False
        for role, v in r.items():
            lines.append(f"{rate} Hz {role}: p99 step {v['p99'] * 1e6:.0f} us, misses {v['miss_ratio']:.2%}")
            if rate == 1000:
                met = met and v["p99"] <= 400e-6 and v["miss_ratio"] <= 1e-3
    met = met and 1000 in rates
    print("\ntarget (both stations at 1 kHz, p99 step <= 400 us, misses <= 0.1 %):")
    for line in lines:
        print("  " + line)
    print("  -> " + ("met" if met else "NOT met"))

if __name__ == "__main__":
    main()
