"""Wall time of the default test matrix (``deploy/matrix_default.toml``).

Runs every cell of the matrix (144 cells of 10 s simulated time with three schemes;
a scheme not yet registered is skipped and said so) over the in-process transport
with one worker per core, writes the usual outputs to a temporary directory, and
prints the wall time, cells per minute, simulated seconds per wall second and the
load average before and after (other jobs on the machine slow it down).
Target: at least 100 cells of 10 s in under 10 minutes on a 2-core machine.

``--executors pool,dask`` (default: ``pool``) runs the matrix once per executor in the
same run (the process pool, then ``--executor dask`` on a LocalCluster of as many
workers) and prints cells/min of each and whether their deterministic columns agree.

``--live-demo S`` also runs a 1 kHz demo (both stations at 1 kHz, real time, S
seconds) twice, without and with a Foxglove client subscribed to every topic of both
stations (``--live``), and prints the deadline misses of each and the live drops.

Run:  ``.venv/bin/python benchmarks/bench_matrix.py [--jobs N] [--matrix FILE] [--out DIR]
[--executors pool,dask] [--live-demo S]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from teleop.matrix import jobs_for, run_matrix
from teleop.matrix.spec import load_matrix

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--matrix", default=str(ROOT / "deploy" / "matrix_default.toml"))
    p.add_argument("--jobs", type=int, default=None, help="workers (default: cores)")
    p.add_argument("--out", default=None, help="keep the outputs here (default: a temporary directory)")
    p.add_argument("--executors", default="pool", help="comma-separated: pool, dask (each in the same run)")
    p.add_argument("--live-demo", type=float, default=0.0, metavar="S",
                   help="also a 1 kHz demo of S s without and with a live client (0: skip)")
    args = p.parse_args()
    executors = [e.strip() for e in args.executors.split(",") if e.strip()]

    t_load = time.perf_counter()
    matrix = load_matrix(args.matrix)
    t_load = time.perf_counter() - t_load
    n = jobs_for("inproc", args.jobs)
    sim = sum(c.scenario.scenario.duration for c in matrix.cells)
    per_executor: dict[str, tuple[float, list[dict[str, Any]]]] = {}
    for executor in executors:
        load0 = os.getloadavg()
        with tempfile.TemporaryDirectory() as tmp:
            out = (Path(args.out) / executor) if args.out else Path(tmp)
            t0 = time.perf_counter()
            payload = run_matrix(matrix, out, n_jobs=n, progress=False, executor=executor)
            wall = time.perf_counter() - t0
        load1 = os.getloadavg()
        per_executor[executor] = (wall, payload["cells"])
        _print_run(matrix, executor, payload, wall, n, sim, t_load, load0, load1)
    if len(per_executor) > 1:
        _compare(per_executor)
    if args.live_demo > 0:
        _live_demo(args.live_demo)
    return 0


def _print_run(matrix: Any, executor: str, payload: dict[str, Any], wall: float, n: int, sim: float,
               t_load: float, load0: tuple[float, ...], load1: tuple[float, ...]) -> None:
    rows = payload["cells"]
    ok = [r for r in rows if r["status"] == "ok"]
    cpu = sum(r["wall_s"] for r in ok)
    print(f"matrix {matrix.name} [{executor}]: {len(rows)} cells ({len(ok)} ok), {sim:.0f} s simulated, "
          f"{n} worker(s) on {os.cpu_count()} cores; validation {t_load:.2f} s")
    if matrix.missing_schemes:
        print(f"  schemes missing (cells skipped): {', '.join(matrix.missing_schemes)}")
    print(f"  wall time {wall:.1f} s = {wall / 60:.2f} min, {60 * len(rows) / wall:.1f} cells/min, "
          f"{sim / wall:.1f} simulated s per wall s")
    print(f"  per cell: {cpu / max(1, len(ok)):.2f} s in its worker (mean), pool overhead "
          f"{wall - cpu / n:.1f} s")
    print(f"  load average (1 min) before {load0[0]:.2f}, after {load1[0]:.2f}")
    print(f"  target (100 cells of 10 s in < 10 min): {'met' if len(rows) >= 100 and wall < 600 else 'NOT met'}")


def _compare(per_executor: dict[str, tuple[float, list[dict[str, Any]]]]) -> None:
    from teleop.matrix.cell import DETERMINISTIC

    def same(a: Any, b: Any) -> bool:
        return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))

    names = list(per_executor)
    ref_wall, ref_rows = per_executor[names[0]]
    print("executors (same run): " + ", ".join(
        f"{e} {60 * len(r) / w:.1f} cells/min ({w:.1f} s)" for e, (w, r) in per_executor.items()))
    for e in names[1:]:
        rows = per_executor[e][1]
        diff = [f"{a['cell']}.{k}" for a, b in zip(ref_rows, rows, strict=True) for k in DETERMINISTIC
                if not same(a.get(k), b.get(k))]
        print(f"  {e} vs {names[0]}: " + ("identical deterministic columns" if not diff
                                          else f"{len(diff)} differences, e.g. {diff[:5]}"))


async def _subscribe_all(port: int, stop: threading.Event, counts: dict[str, int]) -> None:
    import websockets

    for _ in range(600):
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                          subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"])
            break
        except OSError:
            await asyncio.sleep(0.1)
    else:
        return
    try:
        while not stop.is_set():
            try:
                m = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                continue
            if isinstance(m, str):
                j = json.loads(m)
                if j["op"] == "advertise":
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": c["id"], "channelId": c["id"]} for c in j["channels"]]}))
            else:
                counts[str(port)] = counts.get(str(port), 0) + 1
    except websockets.ConnectionClosed:
        pass


def _live_demo(duration: float) -> None:
    from teleop.demo import free_port

    for live in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "teleop", "demo", "--duration", str(duration), "--out", tmp, "--no-plot",
                   "--set", "master.rate=1000", "--set", "slave.rate=1000"]
            counts: dict[str, int] = {}
            stop = threading.Event()
            threads = []
            if live:
                port = free_port()
                cmd += ["--live", f"127.0.0.1:{port}"]
                for pp in (port, port + 1):
                    th = threading.Thread(target=lambda pp=pp: asyncio.run(_subscribe_all(pp, stop, counts)))
                    th.start()
                    threads.append(th)
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=duration * 3 + 120)
            stop.set()
            for th in threads:
                th.join()
            if proc.returncode != 0:
                print(f"demo ({'live' if live else 'no live'}) failed: {proc.stdout}{proc.stderr}")
                continue
            misses, drops = {}, {}
            for role in ("master", "slave"):
                rep = json.loads((Path(tmp) / f"{role}.json").read_text())
                misses[role] = (rep["loop"]["deadline_misses"], rep["loop"]["steps"])
                drops[role] = rep.get("live", {}).get("dropped")
            what = f"with a live client ({sum(counts.values())} messages received)" if live else "without --live"
            print(f"1 kHz demo {duration:g} s {what}: deadline misses "
                  + ", ".join(f"{r} {m}/{s} ({100 * m / max(1, s):.2f} %)" for r, (m, s) in misses.items())
                  + (f"; live drops master {drops['master']}, slave {drops['slave']}" if live else ""))


if __name__ == "__main__":
    raise SystemExit(main())
