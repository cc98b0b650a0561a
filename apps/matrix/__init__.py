"""``teleop matrix``: the delay-injection test matrix.

::

    teleop matrix MATRIX.toml [--out DIR] [--only LABEL ...] [--transport inproc|zenoh]
                  [--jobs N] [--set KEY=VALUE ...] [--list] [--keep-logs] [--no-progress]

Loads the matrix file (format: :mod:`teleop.matrix.spec`), validates every cell's
scenario before anything runs, then runs the cells in parallel worker processes
(``--jobs``, default: the number of cores; for ``zenoh`` half of them, each cell
being two processes) with a progress bar. Each cell runs in lockstep, deterministic
from its seed, over the in-process transport (default, fast) or over Zenoh between
two real station processes (``--transport zenoh``); both give the same numbers
(:mod:`teleop.matrix.cell`). A cell that raises is reported with its traceback, and
a worker process that dies is found and reported, while the other cells complete.

Outputs in ``--out`` (default ``matrix-NAME``): ``results.csv``, ``results.json``,
``report.md`` and the stability maps (:mod:`teleop.matrix.report`).

``--only LABEL`` (repeatable; a label or a shell-style pattern) reruns those cells
only, keeps their files in ``DIR/cells/LABEL/`` (``scenario.toml``, ``master.mcap``,
``slave.mcap``, ``result.json``) and compares each with the row of the last full
run in ``DIR/results.json``: a rerun reproduces it bit for bit. It leaves the
matrix-level outputs alone. ``--keep-logs`` keeps every cell's files in a full run.
``--list`` prints the cells and exits.

Exit status: 0 when every cell ran and every expectation holds; 1 when a cell
failed or an expectation is violated (the cells are named); 2 for a malformed
matrix file or bad arguments (nothing ran).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from teleop.common.errors import ConfigError
from teleop.matrix.cell import DETERMINISTIC, CellJob, failed_row, run_cell
from teleop.matrix.spec import Matrix, check_expectations, load_matrix

__all__ = ["add_arguments", "execute", "jobs_for", "run", "run_matrix"]

#: Runs one cell in a worker; must be a picklable (module-level) function.
CellFn = Callable[[CellJob], dict[str, Any]]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``teleop matrix``."""
    p.add_argument("matrix", metavar="MATRIX.toml", help="the matrix file")
    p.add_argument("--out", "-o", metavar="DIR", help="output directory (default: matrix-NAME)")
    p.add_argument("--only", action="append", default=[], metavar="LABEL",
                   help="run only this cell (label or shell pattern; repeatable) and keep its logs "
                        "in DIR/cells/LABEL/")
    p.add_argument("--transport", choices=("inproc", "zenoh"), default="inproc",
                   help="in-process (default, fast) or two real processes over Zenoh per cell")
    p.add_argument("--jobs", "-j", type=int, metavar="N",
                   help="parallel cells (default: cores; zenoh: cores / 2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key of every cell's base (repeatable)")
    p.add_argument("--keep-logs", action="store_true", help="keep every cell's files in DIR/cells/")
    p.add_argument("--list", action="store_true", help="list the cells and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cell-timeout", type=float, metavar="S",
                   help="wall-time limit of a zenoh cell [s] (default: 60 + 10 x duration)")


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def jobs_for(transport: str, requested: int | None) -> int:
    """Worker count: as requested, else the cores (half of them for zenoh)."""
    if requested is not None:
        return max(1, requested)
    n = _cores()
    return max(1, n // 2) if transport == "zenoh" else n


# ---------------------------------------------------------------------------------------
# Execution.

_started: Path | None = None  # the worker's directory of "cell started" marks


def _init_worker(marks: str) -> None:
    global _started
    _started = Path(marks)


def _worker(fn: CellFn, job: CellJob) -> dict[str, Any]:
    if _started is not None:  # a file, not a queue: it survives the worker dying next
        (_started / str(job.index)).touch()
    return fn(job)


def _isolated_target(fn: CellFn, job: CellJob, conn: Any) -> None:
    conn.send(fn(job))
    conn.close()


def _run_isolated(ctx: Any, fn: CellFn, job: CellJob) -> dict[str, Any]:
    """Runs one cell alone in a fresh process, so that a crash is pinned on it."""
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_isolated_target, args=(fn, job, send), daemon=True)
    proc.start()
    send.close()
    result = None
    try:
        result = recv.recv()
    except EOFError:
        pass
    proc.join()
    if result is not None:
        return result
    code = proc.exitcode
    what = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    return failed_row(job, "crashed", f"worker process died ({what}) while running the cell")


def execute(jobs: Sequence[CellJob], *, n_jobs: int, progress: bool = True, desc: str = "matrix",
            cell_fn: CellFn = run_cell, on_row: Callable[[dict[str, Any]], None] | None = None
            ) -> list[dict[str, Any]]:
    """Runs cells in parallel worker processes and returns their rows in job order.

    A cell that raises gives a ``failed`` row (with its traceback, from the cell
    function). A worker that dies breaks the pool: the cells that had started and not
    finished are then rerun one by one, each in a process of its own, so the one that
    crashes is reported as ``crashed`` (with the exit code) and the others complete;
    the cells not yet started go to a fresh pool.

    Args:
        jobs: the cells.
        n_jobs: worker processes.
        progress: show a progress bar (tqdm, on stderr).
        desc: progress-bar label.
        cell_fn: the function a worker runs per cell (:func:`run_cell`; a test may
            pass another module-level function).
        on_row: called with each row as it arrives.
    """
    from tqdm import tqdm

    ctx = mp.get_context("spawn")
    rows: dict[int, dict[str, Any]] = {}
    n_fail = 0
    bar = tqdm(total=len(jobs), desc=desc, unit="cell", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)

    def done(job: CellJob, row: dict[str, Any]) -> None:
        nonlocal n_fail
        rows[job.index] = row
        if row.get("status") != "ok":
            n_fail += 1
            bar.set_postfix(failed=n_fail)
            bar.write(f"cell {job.label}: {row.get('status')}: {row.get('error')}", file=sys.stderr)
        bar.update(1)
        if on_row is not None:
            on_row(row)

    pending = list(jobs)
    marks = Path(tempfile.mkdtemp(prefix="teleop-matrix-marks-"))
    try:
        while pending:
            broken = False
            with ProcessPoolExecutor(max_workers=min(n_jobs, len(pending)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(str(marks),)) as pool:
                futs: dict[Future[dict[str, Any]], CellJob] = {
                    pool.submit(_worker, cell_fn, j): j for j in pending}
                waiting = set(futs)
                while waiting:
                    finished, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        job = futs[fut]
                        try:
                            done(job, fut.result())
                        except BrokenProcessPool:
                            broken = True
                        except Exception as exc:  # noqa: BLE001 - e.g. a row that cannot be pickled
                            done(job, failed_row(job, "failed", f"{type(exc).__name__}: {exc}",
                                                 traceback.format_exc()))
            left = [j for j in pending if j.index not in rows]
            if not broken:
                break
            started = {int(p.name) for p in marks.iterdir()}
            suspects = [j for j in left if j.index in started] or left[:n_jobs]
            for j in suspects:  # one at a time, each alone: the crash is pinned on its cell
                done(j, _run_isolated(ctx, cell_fn, j))
            pending = [j for j in left if j.index not in rows]
    finally:
        bar.close()
        shutil.rmtree(marks, ignore_errors=True)
    return [rows[j.index] for j in jobs]


# ---------------------------------------------------------------------------------------
# The command.

def _select(matrix: Matrix, patterns: Sequence[str]) -> list[int]:
    """Indices of the cells matching ``--only`` patterns.

    Raises:
        ConfigError: a pattern matches no cell (or only excluded ones).
    """
    import difflib

    labels = [c.label for c in matrix.cells]
    chosen: list[int] = []
    for pat in patterns:
        hits = [i for i, lab in enumerate(labels) if lab == pat or fnmatch.fnmatchcase(lab, pat)]
        if not hits:
            ex = [e for e in matrix.excluded if e[0] == pat or fnmatch.fnmatchcase(e[0], pat)]
            if ex:
                raise ConfigError("--only", f"cell {ex[0][0]!r} is excluded: {ex[0][2]}")
            close = difflib.get_close_matches(pat, labels, n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else "; see --list"
            raise ConfigError("--only", f"no cell matches {pat!r}{hint}")
        chosen.extend(i for i in hits if i not in chosen)
    return chosen


def _jobs(matrix: Matrix, indices: Sequence[int], transport: str, log_root: Path | None,
          timeout_s: float | None) -> list[CellJob]:
    out = []
    for i in indices:
        c = matrix.cells[i]
        dur = c.scenario.scenario.duration
        out.append(CellJob(index=c.index, label=c.label, axes=dict(c.axes), data=c.data,
                           base_dir=str(matrix.base_dir), transport=transport,  # type: ignore[arg-type]
                           log_dir=None if log_root is None else str(log_root / c.label),
                           timeout_s=timeout_s if timeout_s is not None else 60.0 + 10.0 * dur))
    return out


def run_matrix(matrix: Matrix, out: Path, *, transport: str = "inproc", n_jobs: int | None = None,
               progress: bool = True, keep_logs: bool = False, cell_fn: CellFn = run_cell,
               cell_timeout: float | None = None) -> dict[str, Any]:
    """Runs every cell of a loaded matrix and writes the outputs to ``out``.

    Returns:
        The ``results.json`` payload (plus ``"exit"``: the exit status).
    """
    from teleop.common.runtime.versions import versions
    from teleop.matrix.cell import COLUMNS
    from teleop.matrix.report import (
        csv_columns,
        plot_stability_maps,
        write_csv,
        write_json,
        write_report,
    )

    n = jobs_for(transport, n_jobs)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(matrix, range(len(matrix.cells)), transport, out / "cells" if keep_logs else None, cell_timeout)
    t0 = time.perf_counter()
    rows = execute(jobs, n_jobs=n, progress=progress, desc=matrix.name, cell_fn=cell_fn)
    wall = time.perf_counter() - t0
    results = check_expectations(matrix, rows)
    run_info = {"transport": transport, "jobs": n, "wall_s": wall, "cells": len(rows),
                "cells_per_min": 60.0 * len(rows) / wall if wall > 0 else 0.0, "versions": versions()}
    write_csv(out / "results.csv", rows, csv_columns(matrix))
    maps = plot_stability_maps(out, matrix, rows)
    write_report(out / "report.md", matrix, rows, results, run_info, maps)
    failed = [r["cell"] for r in rows if r.get("status") != "ok"]
    violated = [res for res in results if not res.ok]
    payload = {
        "matrix": {"name": matrix.name, "file": str(matrix.path), "description": matrix.description,
                   "axes": {a: matrix.labels(a) for a in matrix.axes}, "settings": matrix.settings},
        "missing": [{"value": v.where, "reason": why} for v, why in matrix.skipped],
        "missing_schemes": matrix.missing_schemes,
        "excluded": [{"cell": lab, "axes": axes, "reason": why} for lab, axes, why in matrix.excluded],
        "cells": rows,
        "expectations": [{"index": r.expectation.index, "describe": r.expectation.describe(),
                          "reason": r.expectation.reason, "checked": r.checked, "ok": r.ok,
                          "violations": [{"cell": c, "failed": m} for c, m in r.violations]}
                         for r in results],
        "columns": [{"name": c.name, "unit": c.unit, "doc": c.doc, "deterministic": c.deterministic}
                    for c in COLUMNS],
        "run": run_info,
        "failed": failed,
    }
    write_json(out / "results.json", payload)
    payload["exit"] = 1 if failed or violated else 0
    payload["_results"] = results
    payload["_maps"] = maps
    return payload


def _fmt(x: Any) -> str:
    return "n/a" if x is None else f"{x:.4f}"


def _compare(row: Mapping[str, Any], old: Mapping[str, Any]) -> list[str]:
    """Deterministic columns where a rerun differs from the recorded row."""
    import math

    diff = []
    for k in DETERMINISTIC:
        a, b = row.get(k), old.get(k)
        if isinstance(a, float) and not math.isfinite(a):
            a = None  # results.json stores non-finite numbers as null
        if a != b:
            diff.append(f"{k}: {b!r} -> {a!r}")
    return diff


def _rerun(matrix: Matrix, out: Path, args: argparse.Namespace, n_jobs: int) -> int:
    from teleop.matrix.report import jsonable, write_json

    indices = _select(matrix, args.only)
    jobs = _jobs(matrix, indices, args.transport, out / "cells", args.cell_timeout)
    rows = execute(jobs, n_jobs=min(n_jobs, len(jobs)), progress=not args.no_progress,
                   desc=f"{matrix.name} (--only)")
    old: dict[str, Mapping[str, Any]] = {}
    prev = out / "results.json"
    if prev.is_file():
        try:
            old = {r["cell"]: r for r in json.loads(prev.read_text()).get("cells", [])}
        except (ValueError, KeyError, TypeError):
            old = {}
    bad = False
    for job, row in zip(jobs, rows, strict=True):
        write_json(Path(job.log_dir or out) / "result.json", row)
        print(f"{row['cell']}: {row['status']}" + (f" ({row['error']})" if row["status"] != "ok" else ""))
        if row["status"] != "ok":
            bad = True
            print(row.get("traceback", ""), file=sys.stderr)
            continue
        print(f"  stable {row['stable']}, certified {row['certified']}, max F {row['max_contact_force']:.3f} N, "
              f"fidelity {_fmt(row['fidelity_hold'])}, dropped {row['dropped']}, rejected {row['rejected']}, "
              f"wall {row['wall_s']:.2f} s; logs in {job.log_dir}/")
        if row["cell"] in old:
            diff = _compare(jsonable(row), old[row["cell"]])
            if old[row["cell"]].get("status") != "ok":
                print(f"  {prev}: that cell had {old[row['cell']].get('status')}")
            elif diff:
                print(f"  differs from {prev}: " + "; ".join(diff))
            else:
                print(f"  identical to {prev} (every deterministic column)")
    results = check_expectations(matrix, rows)
    for res in results:
        for cell, msgs in res.violations:
            bad = True
            print(f"expectation violated: {res.expectation.describe()}: {cell}: {'; '.join(msgs)}")
    return 1 if bad else 0


def run(args: argparse.Namespace) -> int:
    """``teleop matrix``: see the module docstring for the exit status."""
    try:
        matrix = load_matrix(args.matrix, args.overrides)
        if args.jobs is not None and args.jobs < 1:
            raise ConfigError("--jobs", f"must be at least 1, got {args.jobs}")
        selected = _select(matrix, args.only) if args.only else None
    except ConfigError as exc:
        print(f"teleop matrix: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"matrix-{matrix.name}")
    n_jobs = jobs_for(args.transport, args.jobs)
    if matrix.skipped:
        for value, why in matrix.skipped:
            print(f"teleop matrix: skipping {value.where}: {why}", file=sys.stderr)
    if args.list:
        for c in matrix.cells:
            print(c.label)
        for label, _, why in matrix.excluded:
            print(f"{label}  (excluded: {why})")
        return 0
    try:
        if selected is not None:
            return _rerun(matrix, out, args, n_jobs)
        print(f"teleop matrix: {matrix.name}: {len(matrix.cells)} cells ({len(matrix.excluded)} excluded), "
              f"{args.transport}, {n_jobs} worker(s) -> {out}/")
        payload = run_matrix(matrix, out, transport=args.transport, n_jobs=n_jobs,
                             progress=not args.no_progress, keep_logs=args.keep_logs,
                             cell_timeout=args.cell_timeout)
    except KeyboardInterrupt:
        print("teleop matrix: interrupted", file=sys.stderr)
        return 130
    rows = payload["cells"]
    from teleop.matrix.report import reading

    for line in reading(matrix, rows):
        print(line)
    for cell in payload["failed"]:
        print(f"FAILED cell {cell} (traceback in {out}/results.json)")
    for res in payload["_results"]:
        if not res.ok:
            print(f"VIOLATED {res.expectation.describe()} in {len(res.violations)} cell(s): "
                  + ", ".join(c for c, _ in res.violations))
    run_info = payload["run"]
    print(f"{len(rows)} cells in {run_info['wall_s']:.1f} s ({run_info['cells_per_min']:.1f} cells/min); "
          f"wrote {out}/results.csv, results.json, report.md and {len(payload['_maps'])} map(s)")
    return int(payload["exit"])
