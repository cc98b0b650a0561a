"""MCAP writers side by side: the log's own path against foxglove-sdk's Rust writer (issue 15).

Writes the same stream — per control tick one ``/arm`` record (the arm station's ~1.9 kB
JSON of 94 numbers) and five small records, as a 1 kHz arm station logs — with:

* ``McapLog`` (pure Python ``mcap`` writer, this project's one-call message appender),
  in line: every chunk is finished, zstd-compressed and written by the caller;
* ``McapLog(background=True)``: the caller encodes and queues, a writer thread does
  the chunks (what the station processes use in real time);
* ``mcap`` ``Writer.add_message`` as is (the path before issue 15);
* ``foxglove-sdk`` (``foxglove.open_mcap`` + ``Channel.log(bytes)``): the writer in Rust,
  zstd chunks of the same size.

All four get the bytes encoded by the same ``orjson`` call; printed per tick: the
caller's CPU time (``time.thread_time_ns``) p50 / p99 / max, its wall time p99 / max (a
wait for the GIL shows there), the process CPU time per
tick (writer threads included) and the file size. The worst tick is the one that
finishes a chunk in line: that is what a control step would pay.

With ``--slack-us`` (default 500) the loop sleeps after each tick as a 1 kHz control
loop does, so a writer thread works in that slack; ``--slack-us 0`` runs back to back
(a writer thread then contends for the GIL: the caller may wait up to CPython's 5 ms
switch interval).

Usage: ``.venv/bin/python benchmarks/bench_mcap_writers.py [--ticks 20000] [--slack-us 500]``
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson
from teleop.common.runtime.mcaplog import McapLog, read_messages

CHUNK = 1 << 18  # the scenario's default [log] chunk_size


def _stream(ticks: int):
    rng = np.random.default_rng(1)
    arm = {k: rng.random(7) for k in ("q", "qd", "tau", "tau_req", "tau_applied", "tau_friction", "v0", "v_smc",
                                      "sigma")}
    arm.update({k: rng.random(3) for k in ("x", "xd", "x_r", "xd_r", "xdd_r", "f_ext", "f_virtual")})
    arm.update(e_ori=0.01, status="ok", qp="closed-form,closed-form", saturated=False)
    small = {"t": 0.0, "a": 1.0, "b": 2.0}
    for k in range(ticks):
        arm["t"] = small["t"] = k * 1e-3
        yield k * 1_000_000, arm, small


def _props(rec: dict) -> dict[str, str]:
    return {k: "array" if isinstance(v, np.ndarray) else "boolean" if isinstance(v, bool)
            else "string" if isinstance(v, str) else "number" for k, v in rec.items()}


def run(kind: str, ticks: int, path: Path, slack_s: float = 0.0) -> dict[str, float]:
    import foxglove

    enc = lambda r: orjson.dumps(r, option=orjson.OPT_SERIALIZE_NUMPY)  # noqa: E731
    arm0, small0 = next(_stream(1))[1:]
    if kind == "foxglove":
        ctx = foxglove.Context()
        opts = foxglove.mcap.MCAPWriteOptions(compression=foxglove.mcap.MCAPCompression.Zstd, chunk_size=CHUNK)
        writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx, writer_options=opts)
        ch_arm = foxglove.Channel("/arm", message_encoding="json", context=ctx,
                                  schema=foxglove.Schema(name="arm", encoding="jsonschema", data=b"{}"))
        ch_small = [foxglove.Channel(f"/s{i}", message_encoding="json", context=ctx,
                                     schema=foxglove.Schema(name=f"s{i}", encoding="jsonschema", data=b"{}"))
                    for i in range(5)]

        def write(t, arm, small):
            ch_arm.log(enc(arm), log_time=t)
            data = enc(small)
            for c in ch_small:
                c.log(data, log_time=t)

        close = writer.close
    else:
        log = McapLog(path, chunk_size=CHUNK, flush_interval_s=None, background=kind == "McapLog background")
        if kind == "mcap Writer.add_message":
            log._append = None
        log.add_topic("/arm", _props(arm0))
        for i in range(5):
            log.add_topic(f"/s{i}", _props(small0))

        def write(t, arm, small):
            log.write("/arm", t, arm)
            for i in range(5):
                log.write(f"/s{i}", t, small)

        close = log.close
    cpu = np.empty(ticks)
    wall = np.empty(ticks)
    gc.collect()
    gc.disable()
    p0 = time.process_time()
    for k, (t, arm, small) in enumerate(_stream(ticks)):
        w0 = time.perf_counter_ns()
        c0 = time.thread_time_ns()
        write(t, arm, small)
        cpu[k] = time.thread_time_ns() - c0
        wall[k] = time.perf_counter_ns() - w0
        if slack_s > 0:
            time.sleep(slack_s)  # the slack between control steps
        elif k % 50 == 0:
            time.sleep(0)
    close()
    proc = time.process_time() - p0
    gc.enable()
    return {"p50": np.percentile(cpu, 50) / 1e3, "p99": np.percentile(cpu, 99) / 1e3, "max": cpu.max() / 1e3,
            "wp99": np.percentile(wall, 99) / 1e3, "wmax": wall.max() / 1e3,
            "proc": proc / ticks * 1e6, "size": path.stat().st_size / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--slack-us", type=float, default=500.0,
                    help="sleep after each tick, as a 1 kHz loop's slack (default 500; 0: back to back)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_mcap_"))
    print(f"{args.ticks} ticks of 1 /arm + 5 small records, chunks of {CHUNK >> 10} KiB zstd; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {args.slack_us:g} us of sleep after each tick")
    print(f"{'writer':26s} {'caller CPU/tick p50 / p99 / max':>33s} {'wall p99 / max':>16s} "
          f"{'process CPU/tick':>17s} {'file':>8s}   [us]")
    for kind in ("McapLog", "McapLog background", "mcap Writer.add_message", "foxglove"):
        path = tmp / f"{kind.replace(' ', '_')}.mcap"
        r = run(kind, args.ticks, path, args.slack_us * 1e-6)
        n = len(list(read_messages(path))) if kind != "foxglove" else None
        print(f"{kind:26s} {r['p50']:14.1f} / {r['p99']:6.1f} / {r['max']:6.0f} {r['wp99']:7.0f} / {r['wmax']:6.0f} "
              f"{r['proc']:15.1f} us "
              f"{r['size']:6.2f} MB" + (f"  ({n} messages read back)" if n is not None else ""))


if __name__ == "__main__":
    main()
