"""The run's one time base (issue 11, item 1): clock offset and measured delays.

Runs both station processes over Zenoh on loopback in real time (``--seconds``,
default 5, the default Sec. 4.6 scenario with its 20-200 ms variable delay), the
slave's clock skewed by ``--skew-ms`` (default 137: one machine has one clock, so the
skew is the truth the estimate must recover), and prints:

1. the estimated offset (slave clock - master clock), its error against the skew and
   its uncertainty (half the best of 16 round trips);
2. per direction, measured minus injected delay of the delivered packets [ms]:
   min / p50 / p99 / max, the share inside [0, 5] ms, and its split into the
   transport part (arrival minus send) and the receiver's lateness (its step grid);
3. the gap between the two logs' first state records in absolute log time;
4. deadline misses and the load average before and after (other sessions share the
   machine's cores).

Targets: offset within 1 ms of the truth; measured - injected in [0, 5] ms for 99 % of
the packets both ways; first records within one period.

Usage: ``.venv/bin/python benchmarks/bench_time_base.py [--seconds 5] [--skew-ms 137]``
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import uuid
from pathlib import Path

import numpy as np
from teleop.common.runtime.mcaplog import read_arrays
from teleop.demo import free_port, loopback_overrides


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--skew-ms", type=float, default=137.0)
    args = ap.parse_args()
    skew_ns = round(args.skew_ms * 1e6)
    with tempfile.TemporaryDirectory(prefix="bench-time-base-") as tmp:
        out = Path(tmp)
        ov = [f"scenario.duration={args.seconds}", 'scenario.clock="realtime"',
              *loopback_overrides(free_port(), f"teleop/bench-{uuid.uuid4().hex[:6]}")]
        load0 = os.getloadavg()[0]
        rc = _run_skewed(ov, out, skew_ns)  # the skew reaches the slave only
        load1 = os.getloadavg()[0]
        if rc:
            raise SystemExit(f"stations failed: {rc}")
        reports = {r: json.loads((out / f"{r}.json").read_text()) for r in ("master", "slave")}
        tb = reports["slave"]["time_base"]
        print(f"offset slave - master: {tb['offset_ns'] * 1e-6:+.4f} ms (truth {args.skew_ms:+.4f} ms, "
              f"error {(tb['offset_ns'] - skew_ns) * 1e-6:+.4f} ms), uncertainty {tb['uncertainty_ns'] * 1e-6:.4f} ms, "
              f"best round trip {tb['rtt_ns'] * 1e-6:.4f} ms of {tb['exchanges']}")
        logs = {r: read_arrays(out / f"{r}.mcap") for r in ("master", "slave")}
        for r, direction in (("slave", "master -> slave"), ("master", "slave -> master")):
            rx = logs[r]["/channel/rx"]
            sel = rx["event"] == "delivered"
            ex = (rx["measured_delay"][sel] - rx["injected_delay"][sel]) * 1e3
            lat = rx["lateness"][sel] * 1e3
            p = np.percentile(ex, [0, 50, 99, 100])
            inside = ((ex >= 0) & (ex <= 5)).mean()
            print(f"{direction}: {sel.sum()} delivered, measured - injected [ms] min {p[0]:.3f} p50 {p[1]:.3f} "
                  f"p99 {p[2]:.3f} max {p[3]:.3f}; in [0, 5] ms: {inside * 100:.2f} %; transport p50/p99 "
                  f"{np.percentile(ex - lat, 50):.3f}/{np.percentile(ex - lat, 99):.3f}, lateness p50/p99 "
                  f"{np.percentile(lat, 50):.3f}/{np.percentile(lat, 99):.3f}")
        gap = (logs["master"]["/master/state"]["log_time"][0] - logs["slave"]["/slave/state"]["log_time"][0]) * 1e3
        print(f"first state records: master - slave = {gap:+.3f} ms in absolute log time")
        print("deadline misses: " + ", ".join(f"{r} {reports[r]['loop']['deadline_misses']}/{reports[r]['loop']['steps']}"
                                              for r in reports) + f"; load average {load0:.2f} -> {load1:.2f}")


def _run_skewed(ov: list[str], out: Path, skew_ns: int) -> dict[str, int]:
    import subprocess
    import sys

    base = [sys.executable, "-m", "teleop"]
    args = [a for o in ov for a in ("--set", o)] + ["--out", str(out), "--quiet"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("TELEOP_TEST_CLOCK_SKEW_NS", None)
    procs = {"slave": subprocess.Popen([*base, "slave", *args], env={**env, "TELEOP_TEST_CLOCK_SKEW_NS": str(skew_ns)}),
             "master": subprocess.Popen([*base, "master", *args], env=env)}
    codes = {r: p.wait(120) for r, p in procs.items()}
    return {r: c for r, c in codes.items() if c != 0}


if __name__ == "__main__":
    main()
