"""Tests of ``teleop matrix --executor dask`` (apps/matrix/dask_executor.py): the small
matrix on an in-process LocalCluster and on a scheduler and a worker started as
separate processes on loopback give the process pool's results.csv; a cell that kills
its worker is reported crashed while the others complete."""

from __future__ import annotations

import csv
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="the dask extra (./dev installs it)")

from teleop.cli import main  # noqa: E402
from teleop.matrix import execute  # noqa: E402
from teleop.matrix.cell import DETERMINISTIC, CellJob, run_cell  # noqa: E402
from teleop.matrix.spec import load_matrix  # noqa: E402

SMALL = Path(__file__).parent / "data" / "matrix_small.toml"


def _csv(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="") as f:
        return {r["cell"]: r for r in csv.DictReader(f)}


def _differences(a: dict[str, dict[str, str]], b: dict[str, dict[str, str]]) -> list[str]:
    """Cells and deterministic columns where two results.csv differ."""
    out = [f"cells {sorted(set(a) ^ set(b))}"] if set(a) != set(b) else []
    for cell in sorted(set(a) & set(b)):
        out += [f"{cell}.{k}: {a[cell].get(k)!r} != {b[cell].get(k)!r}"
                for k in ("cell", *DETERMINISTIC) if a[cell].get(k) != b[cell].get(k)]
    return out


@pytest.fixture(scope="module")
def pool_csv(tmp_path_factory) -> dict[str, dict[str, str]]:
    out = tmp_path_factory.mktemp("pool") / "out"
    assert main(["matrix", str(SMALL), "--out", str(out), "--no-progress", "--jobs", "2"]) == 0
    rows = _csv(out / "results.csv")
    assert len(rows) == 12 and {r["status"] for r in rows.values()} == {"ok"}
    return rows


def test_local_cluster_gives_the_pool_results(pool_csv, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    rc = main(["matrix", str(SMALL), "--out", str(out), "--executor", "dask", "--jobs", "2"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "12/12" in err  # the progress bar ran to the end
    assert _differences(pool_csv, _csv(out / "results.csv")) == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_separate_scheduler_and_worker_give_the_pool_results(pool_csv, tmp_path) -> None:
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask, "the dask CLI of the dask extra"
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    log = open(tmp_path / "cluster.log", "w")
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=log, stderr=subprocess.STDOUT)
    worker = None
    try:
        worker = subprocess.Popen([dask, "worker", addr, "--host", "127.0.0.1", "--nworkers", "2",
                                   "--nthreads", "1", "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT)
        out = tmp_path / "out"
        t0 = time.monotonic()
        rc = main(["matrix", str(SMALL), "--out", str(out), "--executor", "dask", "--scheduler", addr,
                   "--no-progress"])
        assert rc == 0, (tmp_path / "cluster.log").read_text()[-3000:]
        assert time.monotonic() - t0 < 600
        assert _differences(pool_csv, _csv(out / "results.csv")) == []
    finally:
        for p in (worker, sched):
            if p is not None:
                _stop(p)
        log.close()


def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr("teleop.matrix.dask_executor.CONNECT_TIMEOUT_S", 2.0)
    rc = main(["matrix", str(SMALL), "--out", str(tmp_path / "o"), "--executor", "dask",
               "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--no-progress"])
    assert rc == 2
    assert "--scheduler" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.csv").exists()


def test_scheduler_needs_the_dask_executor(tmp_path, capsys) -> None:
    rc = main(["matrix", str(SMALL), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:1"])
    assert rc == 2 and "needs --executor dask" in capsys.readouterr().err


def crash_one(job: CellJob) -> dict:
    """A cell function whose worker process dies on one cell (module level: importable)."""
    if job.label == "none__d50__Ke600":
        os._exit(3)
    return run_cell(job)


def test_crashed_worker_is_reported_and_the_others_complete() -> None:
    m = load_matrix(SMALL)
    labels = ["none__d50__Ke600", "none__d50__Ke6e3", "llewellyn__d50__Ke600"]
    cells = {c.label: c for c in m.cells}
    jobs = [CellJob(index=cells[lab].index, label=lab, axes=dict(cells[lab].axes), data=cells[lab].data,
                    base_dir=str(m.base_dir)) for lab in labels]
    rows = execute(jobs, n_jobs=2, progress=False, cell_fn=crash_one, executor="dask")
    by = {r["cell"]: r for r in rows}
    assert by["none__d50__Ke600"]["status"] == "crashed"
    assert "worker process died" in by["none__d50__Ke600"]["error"]
    assert all(by[lab]["status"] == "ok" for lab in labels[1:]), [by[lab].get("error") for lab in labels[1:]]
