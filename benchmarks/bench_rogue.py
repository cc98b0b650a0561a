"""A rogue process against a real run, at scale: 1e5 packets per hostile class.

Runs the default Sec. 4.6 scenario in real time as two station processes over Zenoh,
with the rogue of ``tests/_rogue.py`` on the master's listen port sending
``--per-class`` packets of each class on both state keys, and prints what each
station received, rejected (by reason), delivered, the safety counters, the peak
contact force and rendered feedback, the longest pause in deliveries, deadline
misses, and the receive-path cost per packet measured in-process (codec + sanity +
rejection log) for each class.

    python benchmarks/bench_rogue.py [--per-class 100000] [--duration 30]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from _support import make_scenario  # noqa: E402
from teleop.common.runtime.mcaplog import is_complete, read_arrays  # noqa: E402
from teleop.common.scenario.safety import safety_limits  # noqa: E402
from teleop.demo import free_port, loopback_overrides, run_pair  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--per-class", type=int, default=100_000)
    p.add_argument("--duration", type=float, default=90.0, help="run length [s] (the attack must fit)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    from test_rogue import previous_run_packets  # the same previous run as the test

    tmp = Path(args.out or tempfile.mkdtemp(prefix="bench_rogue_"))
    tmp.mkdir(parents=True, exist_ok=True)
    previous = tmp / "previous.msgpack"
    previous_run_packets(previous)
    ov = [f"scenario.duration={args.duration}", "master.operator.hold_time=" + str(args.duration - 5.0)]
    sc = make_scenario(*ov)
    safe = safety_limits(sc)
    port = free_port()
    prefix = f"teleop/bench-rogue-{uuid.uuid4().hex[:8]}"
    limits = {"workspace": safe.workspace, "velocity": safe.velocity, "force": safe.force}
    print(f"load average before: {os.getloadavg()}")
    t0 = time.perf_counter()
    rogue = subprocess.Popen(
        [sys.executable, str(HERE.parent / "tests" / "_rogue.py"), "--port", str(port), "--prefix", prefix,
         "--per-class", str(args.per_class), "--previous", str(previous), "--limits", json.dumps(limits)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp / "run"
    rc_m, rc_s, text = run_pair(None, ['scenario.clock="realtime"', *ov, *loopback_overrides(port, prefix)],
                                out, timeout_s=args.duration * 3 + 60)
    r_out, r_err = rogue.communicate(timeout=120)
    wall = time.perf_counter() - t0
    print(f"stations exit {rc_m}/{rc_s} in {wall:.1f} s; logs complete: "
          f"{[is_complete(out / f'{r}.mcap') for r in ('master', 'slave')]}")
    if text.strip():
        print(text[-2000:])
    try:
        rep = json.loads(r_out.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        print("rogue failed:", r_err[-2000:])
        return 1
    for cls, (a, b) in rep.get("windows", {}).items():
        n = 2 * args.per_class
        print(f"  rogue {cls:16s} {n} packets in {b - a:6.2f} s ({n / max(b - a, 1e-9):8.0f}/s)")
    for role in ("master", "slave"):
        r = json.loads((out / f"{role}.json").read_text())
        ch, loop = r["channel"], r["loop"]
        rx = read_arrays(out / f"{role}.mcap", ["/channel/rx"])["/channel/rx"]
        t = rx["t"][rx["event"] == "delivered"]
        gap = float(np.diff(t).max()) if len(t) > 1 else float("nan")
        print(f"{role}: received {ch['received']}, rejected {ch['rejected']}, duplicate {ch['duplicate']}, "
              f"delivered {ch['delivered']}, watchdog trips {ch['watchdog_trips']}, safety {r['safety']}")
        print(f"  rejected by reason: {dict(sorted(ch['rejected_by_reason'].items()))}")
        print(f"  longest pause in deliveries {gap * 1e3:.1f} ms; deadline misses {loop['deadline_misses']} "
              f"({loop['deadline_miss_ratio'] * 100:.2f} %), step p99 {loop['step_time_p99_s'] * 1e6:.0f} us")
    s = read_arrays(out / "slave.mcap", ["/slave/state"])["/slave/state"]
    m = read_arrays(out / "master.mcap", ["/master/state"])["/master/state"]
    print(f"peak contact force {np.abs(s['F_e']).max():.2f} N, peak rendered feedback "
          f"{np.abs(m['F_fb']).max():.2f} N (target: < 20 N; genuine run 7.4 N)")
    _receive_cost(args.per_class)
    return 0 if rc_m == 0 and rc_s == 0 else 1


def _receive_cost(n: int) -> None:
    """In-process cost of Link.accept per packet, for each class (one slave link)."""
    import random

    import msgpack
    import teleop.master  # noqa: F401
    import teleop.slave  # noqa: F401
    from _rogue import CLASSES, _build
    from teleop.common.runtime.node import StationNode
    from test_rogue import previous_run_packets

    sc = make_scenario()
    safe = safety_limits(sc)
    node = StationNode("slave", sc, send=lambda b: None, schedule="arrival", run_id=7)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rogue_cost_"))
    previous_run_packets(tmp / "prev.msgpack")
    prev = msgpack.unpackb((tmp / "prev.msgpack").read_bytes(), raw=False)
    good = [{"v": 2, "type": "master_state", "run": 7, "seq": k, "step": k, "t": k * 1e-3, "wall": 0,
             "x_m": [0.0], "v_m": [0.0], "F_h": [0.0], "F_ed": [0.0]} for k in range(1000, 1500)]
    seen = {"master": good, "slave": good}
    limits = {"workspace": safe.workspace, "velocity": safe.velocity, "force": safe.force}
    rng = random.Random(1)
    n = min(n, 100_000)
    for cls in CLASSES:
        pk = _build(cls, "master", n, rng, seen, prev, limits, {"master": 1e-3, "slave": 4e-3})
        link = node.link
        t0 = time.perf_counter()
        for raw in pk:
            link.accept(raw, 1_500_000_000)
        dt = time.perf_counter() - t0
        print(f"  receive path, {cls:16s}: {dt / n * 1e6:6.2f} us/packet")


if __name__ == "__main__":
    sys.exit(main())
