"""Wall time of the default test matrix (``deploy/matrix_default.toml``).

Runs every cell of the matrix (144 cells of 10 s simulated time with three schemes;
a scheme not yet registered is skipped and said so) over the in-process transport
with one worker per core, writes the usual outputs to a temporary directory, and
prints the wall time, cells per minute, simulated seconds per wall second and the
load average before and after (other jobs on the machine slow it down).
Target: at least 100 cells of 10 s in under 10 minutes on a 2-core machine.

Run:  ``.venv/bin/python benchmarks/bench_matrix.py [--jobs N] [--matrix FILE] [--out DIR]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from teleop.matrix import jobs_for, run_matrix
from teleop.matrix.spec import load_matrix

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--matrix", default=str(ROOT / "deploy" / "matrix_default.toml"))
    p.add_argument("--jobs", type=int, default=None, help="workers (default: cores)")
    p.add_argument("--out", default=None, help="keep the outputs here (default: a temporary directory)")
    args = p.parse_args()

    t_load = time.perf_counter()
    matrix = load_matrix(args.matrix)
    t_load = time.perf_counter() - t_load
    n = jobs_for("inproc", args.jobs)
    sim = sum(c.scenario.scenario.duration for c in matrix.cells)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        t0 = time.perf_counter()
        payload = run_matrix(matrix, out, n_jobs=n, progress=False)
        wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    rows = payload["cells"]
    ok = [r for r in rows if r["status"] == "ok"]
    cpu = sum(r["wall_s"] for r in ok)
    print(f"matrix {matrix.name}: {len(rows)} cells ({len(ok)} ok), {sim:.0f} s simulated, "
          f"{n} worker(s) on {os.cpu_count()} cores; validation {t_load:.2f} s")
    if matrix.missing_schemes:
        print(f"  schemes missing (cells skipped): {', '.join(matrix.missing_schemes)}")
    print(f"  wall time {wall:.1f} s = {wall / 60:.2f} min, {60 * len(rows) / wall:.1f} cells/min, "
          f"{sim / wall:.1f} simulated s per wall s")
    print(f"  per cell: {cpu / max(1, len(ok)):.2f} s in its worker (mean), pool overhead "
          f"{wall - cpu / n:.1f} s")
    print(f"  load average (1 min) before {load0[0]:.2f}, after {load1[0]:.2f}")
    print(f"  target (100 cells of 10 s in < 10 min): {'met' if len(rows) >= 100 and wall < 600 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
