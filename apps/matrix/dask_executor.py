"""The matrix's Dask executor: cells as tasks of a Dask distributed cluster.

``teleop matrix ... --executor dask`` runs each cell as one task, on an in-process
:class:`distributed.LocalCluster` (one single-threaded worker process per job, bound to
loopback, no dashboard) or, with ``--scheduler tcp://HOST:PORT``, on an existing
cluster. A task runs the same cell function as the process pool
(:func:`teleop.matrix.cell.run_cell`), so the rows are the same (the cells are
deterministic). Crash isolation: a worker that dies makes the scheduler fail the
tasks it held (:class:`distributed.KilledWorker`, after
``distributed.scheduler.allowed-failures`` retries: none on the LocalCluster, 3 by
default on a cluster of one's own); each such cell is submitted once more, since a
worker holds more than the task that killed it, and a cell whose second try dies too
is reported ``crashed``. The other cells go on. The LocalCluster gives each worker one
task at a time (``worker-saturation = 1``), so that only the culprit is held.

Needs the optional extra ``teleop[dask]`` (``dask[distributed]``); ``./dev`` installs it.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Sequence
from typing import Any

from teleop.common.errors import ConfigError
from teleop.matrix.cell import CellJob, failed_row

__all__ = ["CONNECT_TIMEOUT_S", "run_cells"]

#: How long to wait for a ``--scheduler`` to answer [s].
CONNECT_TIMEOUT_S = 20.0


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - the extra is installed by ./dev
        raise ConfigError("--executor", "dask needs the optional extra: pip install 'teleop[dask]'") from exc
    return distributed


def run_cells(jobs: Sequence[CellJob], *, n_jobs: int, scheduler: str | None,
              cell_fn: Callable[[CellJob], dict[str, Any]],
              done: Callable[[CellJob, dict[str, Any]], None]) -> None:
    """Runs every job as a Dask task and calls ``done(job, row)`` as each finishes.

    Args:
        jobs: the cells.
        n_jobs: worker processes of the local cluster (ignored with ``scheduler``).
        scheduler: address of an existing scheduler, or ``None`` for a LocalCluster.
        cell_fn: the function a task runs (module level, importable by the workers).
        done: called in this process with each cell's row, in completion order.
    """
    distributed = _import_distributed()
    import dask

    cluster = None
    if scheduler is None:
        with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                              "distributed.scheduler.worker-saturation": 1.0}):
            cluster = distributed.LocalCluster(n_workers=max(1, min(n_jobs, len(jobs))), threads_per_worker=1,
                                               processes=True, host="127.0.0.1", dashboard_address=None)
        client = distributed.Client(cluster)
    else:
        try:
            client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            raise ConfigError("--scheduler", f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    try:
        def submit(job: CellJob, attempt: int) -> Any:
            fut = client.submit(cell_fn, job, key=f"teleop-cell-{job.index}-{job.label}-{attempt}", pure=False)
            futs[fut] = (job, attempt)
            return fut

        futs: dict[Any, tuple[CellJob, int]] = {}
        pending = distributed.as_completed([submit(j, 0) for j in jobs])
        for fut in pending:
            job, attempt = futs.pop(fut)
            try:
                row = fut.result()
            except distributed.KilledWorker as exc:
                if attempt == 0:  # perhaps only held by the worker that another cell killed
                    fut.release()
                    pending.add(submit(job, 1))
                    continue
                row = failed_row(job, "crashed", f"worker process died while running the cell (twice; {exc})")
            except Exception as exc:  # noqa: BLE001 - e.g. a row or a job that cannot be pickled
                row = failed_row(job, "failed", f"{type(exc).__name__}: {exc}", traceback.format_exc())
            done(job, row)
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
