"""One cell of a test matrix: run a scenario over a transport, measure it, one row out.

A :class:`CellJob` is everything a worker process needs (picklable, no live objects):
the cell's label and axis labels, its scenario *document* (the plain data that
:func:`~teleop.common.scenario.config.scenario_from_dict` validates) and where to keep logs.
:func:`run_cell` never raises for a cell that fails: the row then has
``status = "failed"``, the error and its traceback.

Transports (both run the cell's scenario in lockstep, so both give the same numbers):

- ``inproc``: :func:`teleop.runner.run_inprocess`, both stations in the worker,
  metrics from the in-memory columns;
- ``zenoh``: two real processes, ``python -m teleop master|slave -s scenario.toml``,
  on a free loopback port under a key prefix of their own (so parallel cells never
  meet), metrics read back from their MCAP logs and reports.

Row columns (:data:`COLUMNS`, after ``cell`` and one column per axis), each defined:

- ``status``: ``ok`` or ``failed`` (an exception; the traceback is in
  ``results.json``) or ``crashed`` (the worker process died).
- ``scheme_name``, ``Ke`` [N/m], ``De`` [Ns/m^2]: the cell's scheme and wall.
- ``delay_rt_min``, ``delay_rt_max`` [s]: the sum over both directions of the delay
  models' lower and upper bounds (``delay_rt_max`` is the round trip the Llewellyn
  check uses); ``loss_rate``: the mean of the two directions' expected loss rates.
- ``certified``: whether the scheme's start-up certificate holds for
  ``delay_rt_max`` (``llewellyn``: absolute stability of the tuning, thesis
  (4.20)-(4.30)); empty (n/a) for a scheme without one. Cells run with
  ``scenario.allow_unstable = true`` so uncertified tunings are measured too.
- ``stable`` and ``finite``, ``contact_losses``, ``force_envelope``,
  ``hold_force_mean`` [N], ``fidelity_hold`` (also as ``force_fidelity``),
  ``max_contact_force`` [N], ``rms_contact_force`` [N], ``free_motion_tracking_rms``
  [m], ``drift`` [m], ``energy_min``, ``energy_final`` [J]: as defined in
  :mod:`teleop.common.analysis.metrics`, on windows derived from the operator script
  (stable: every value finite, no contact loss in the hold window and a force
  envelope below :data:`~teleop.common.analysis.metrics.ENVELOPE_LIMIT`; hold
  fidelity, the master-side criterion: mean |F_fb| / mean |F_e| in the hold
  window). A metric whose window the run does not cover is empty (n/a): a cell
  shorter than its operator script has no hold metrics and ``stable`` n/a, which
  the report does not count as stable and which violates ``stable = true``.
- ``dissipation`` [J]: energy the passivity controllers dissipated over the run
  (:func:`teleop.common.analysis.metrics.dissipated_energy`); empty (n/a) for a scheme
  without a passivity controller.
- ``sent_m2s``, ``received_m2s``, ``delivered_m2s``, ``dropped_m2s``,
  ``superseded_m2s``, ``rejected_m2s`` and the ``_s2m`` ones: packets of each
  direction sent by its sender, and as counted by its receiver: received, delivered
  to the station, dropped by the loss model, superseded (due, but a newer one was
  delivered in the same step) and rejected by validation. ``dropped`` and
  ``rejected`` are the sums of both directions; ``watchdog_trips`` of both stations.
- ``deadline_misses``: steps of both stations that ended after their period (0 in
  lockstep, where simulated time waits for the computation).
- ``wall_s`` [s]: wall time of the cell (run plus metrics; for ``zenoh`` the two
  processes from start to exit); ``transport``. Neither is part of the cell's
  deterministic result (:data:`DETERMINISTIC`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import traceback
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from teleop.common.errors import TeleopError
from teleop.common.runtime.scenario import scenario_from_dict
from teleop.common.scenario.config import Scenario

__all__ = [
    "COLUMNS",
    "DETERMINISTIC",
    "CellError",
    "CellJob",
    "Column",
    "failed_row",
    "run_cell",
    "scenario_toml",
]


@dataclass(frozen=True)
class Column:
    """One metric column of a matrix row.

    Attributes:
        name: column name (CSV header, JSON key).
        kind: ``"str"``, ``"bool"``, ``"int"`` or ``"float"``.
        unit: unit, ``""`` when none.
        doc: one-line definition.
        deterministic: identical between reruns of a cell and between transports.
    """

    name: str
    kind: Literal["str", "bool", "int", "float"]
    unit: str
    doc: str
    deterministic: bool = True


#: Columns of a row after ``cell`` and the axis labels, in CSV order.
COLUMNS: tuple[Column, ...] = (
    Column("status", "str", "", "ok, failed or crashed"),
    Column("scheme_name", "str", "", "stability scheme of the cell"),
    Column("Ke", "float", "N/m", "wall stiffness"),
    Column("De", "float", "Ns/m^2", "wall damping of (3.81)"),
    Column("delay_rt_min", "float", "s", "round-trip delay lower bound (sum of both directions)"),
    Column("delay_rt_max", "float", "s", "round-trip delay upper bound (sum of both directions)"),
    Column("loss_rate", "float", "", "mean expected loss rate of the two directions"),
    Column("certified", "bool", "", "scheme's start-up certificate holds (n/a: none)"),
    Column("stable", "bool", "", "finite, no contact loss, force envelope below the limit "
           "(n/a: no hold window, not counted stable)"),
    Column("finite", "bool", "", "every logged position and force finite"),
    Column("contact_losses", "int", "", "contact -> free transitions in the hold window"),
    Column("force_envelope", "float", "", "(max - min) / mean F_e in the hold window"),
    Column("hold_force_mean", "float", "N", "mean F_e in the hold window"),
    Column("fidelity_hold", "float", "", "master side: mean |F_fb| / mean |F_e| in the hold window"),
    Column("force_fidelity", "float", "", "the same as fidelity_hold (older name)"),
    Column("max_contact_force", "float", "N", "max |F_e| over the run"),
    Column("rms_contact_force", "float", "N", "RMS F_e while in contact"),
    Column("free_motion_tracking_rms", "float", "m", "RMS x_s - k_p x_m^d out of contact"),
    Column("drift", "float", "m", "mean |x_s - k_p x_m| after the release (n/a: run ends first)"),
    Column("energy_min", "float", "J", "minimum of the total energy (4.38)"),
    Column("energy_final", "float", "J", "final total energy (4.38)"),
    Column("dissipation", "float", "J", "energy dissipated by passivity controllers (n/a: none)"),
    *(c for tag, way in (("m2s", "master->slave"), ("s2m", "slave->master")) for c in (
        Column(f"sent_{tag}", "int", "", f"{way} packets sent"),
        Column(f"received_{tag}", "int", "", f"{way} packets that reached the receiver (the last "
               "ones in flight at the end depend on the transport)", deterministic=False),
        Column(f"delivered_{tag}", "int", "", f"{way} packets delivered"),
        Column(f"dropped_{tag}", "int", "", f"{way} packets dropped by the loss model"),
        Column(f"superseded_{tag}", "int", "", f"{way} packets due but overtaken by a newer one"),
        Column(f"rejected_{tag}", "int", "", f"{way} packets rejected by validation"),
    )),
    Column("dropped", "int", "", "packets dropped, both directions"),
    Column("rejected", "int", "", "packets rejected, both directions"),
    Column("watchdog_trips", "int", "", "watchdog trips, both stations"),
    Column("deadline_misses", "int", "", "steps that overran their period (0 in lockstep)"),
    Column("transport", "str", "", "inproc or zenoh", deterministic=False),
    Column("wall_s", "float", "s", "wall time of the cell", deterministic=False),
)

#: Names of the columns a rerun of a cell, over either transport, reproduces exactly.
DETERMINISTIC: tuple[str, ...] = tuple(c.name for c in COLUMNS if c.deterministic)

#: The master-side direction of each role's link (a station's link receives it).
_INCOMING = {"master": "s2m", "slave": "m2s"}


class CellError(TeleopError, RuntimeError):
    """A cell's run failed (a station process exited with an error, a timeout).

    Attributes:
        output: the stations' captured output (tail), the evidence.
    """

    def __init__(self, message: str, output: str = "") -> None:
        self.output = output
        super().__init__(message + (f"\n{output}" if output else ""))


@dataclass(frozen=True)
class CellJob:
    """Everything a worker needs to run one cell.

    Attributes:
        index: position of the cell in the expanded matrix.
        label: the cell's label (axis value labels joined by ``__``).
        axes: axis name -> value label.
        data: the scenario document (plain TOML data, paths absolute).
        base_dir: directory relative paths of the scenario are taken from.
        transport: ``"inproc"`` or ``"zenoh"``.
        log_dir: keep the cell's files (MCAP logs, scenario.toml, reports) here; None
            keeps none (``zenoh`` then works in a temporary directory).
        timeout_s: wall-time limit of a ``zenoh`` cell's processes [s].
    """

    index: int
    label: str
    axes: Mapping[str, str]
    data: Mapping[str, Any]
    base_dir: str = "."
    transport: Literal["inproc", "zenoh"] = "inproc"
    log_dir: str | None = None
    timeout_s: float = 600.0


# ---------------------------------------------------------------------------------------
# Scenario documents as TOML (the zenoh stations load the cell's scenario from a file).

def _toml_key(k: str) -> str:
    ok = k and all(c.isalnum() or c in "-_" for c in k) and k.isascii()
    return k if ok else json.dumps(k)


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr: reads back bit for bit
    if isinstance(v, str):
        return json.dumps(v)  # a valid TOML basic string (\uXXXX escapes)
    if isinstance(v, Mapping):
        inner = ", ".join(f"{_toml_key(str(k))} = {_toml_value(x, f'{where}.{k}')}" for k, x in v.items())
        return "{ " + inner + " }" if inner else "{}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    raise TypeError(f"{where}: cannot write {type(v).__name__} {v!r} as TOML")


def scenario_toml(data: Mapping[str, Any], header: str = "") -> str:
    """A scenario document as TOML text that reads back to the same data.

    Top-level tables become ``[table]`` sections, deeper tables inline tables;
    floats are written with their shortest round-trip repr.

    Args:
        data: scenario document (tables of plain values).
        header: comment lines put first (without the ``#``).
    """
    lines = [f"# {h}" for h in header.splitlines()]
    scalars = {k: v for k, v in data.items() if not isinstance(v, Mapping)}
    for k, v in scalars.items():
        lines.append(f"{_toml_key(k)} = {_toml_value(v, k)}")
    for k, v in data.items():
        if isinstance(v, Mapping):
            lines.append(f"\n[{_toml_key(k)}]")
            for kk, vv in v.items():
                lines.append(f"{_toml_key(str(kk))} = {_toml_value(vv, f'{k}.{kk}')}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# Rows.

def failed_row(job: CellJob, status: str, error: str, tb: str = "") -> dict[str, Any]:
    """The row of a cell that did not produce metrics.

    Args:
        job: the cell.
        status: ``"failed"`` or ``"crashed"``.
        error: one-line description.
        tb: the traceback (kept in ``results.json``).
    """
    row: dict[str, Any] = {"cell": job.label, **dict(job.axes)}
    for c in COLUMNS:
        row[c.name] = None
    row.update(status=status, transport=job.transport, error=error, traceback=tb)
    return row


def _cell_info(sc: Scenario) -> dict[str, Any]:
    """Scheme, wall and channel figures of a scenario (row columns)."""
    from teleop.channel.delay import make_delay_model
    from teleop.channel.loss import make_loss_model

    env = sc.slave.environment
    lo = hi = 0.0
    rates = []
    for direction in ("master_to_slave", "slave_to_master"):
        d = getattr(sc.channel, direction)
        b = make_delay_model(d.delay, seed=0, key=f"channel.{direction}.delay",
                             base_dir=Path(sc.base_dir)).bounds
        lo, hi = lo + b[0], hi + b[1]
        rates.append(make_loss_model(d.loss, seed=0, key=f"channel.{direction}.loss").expected_rate)
    return {"scheme_name": sc.scheme_name,
            "Ke": env.stiffness if env.kind == "wall" else 0.0,
            "De": env.damping if env.kind == "wall" else 0.0,
            "delay_rt_min": float(lo), "delay_rt_max": float(hi),
            "loss_rate": float(np.mean(rates))}


def _dissipation_fields(port: Any) -> tuple[str, ...]:
    """The ``/scheme`` fields in which a scheme port logs its cumulative dissipated
    energy: its ``dissipation_fields`` if it declares them, else internal fields
    whose name says so (``E_diss*``, ``*dissipated*``)."""
    declared = getattr(port, "dissipation_fields", None)
    if declared is not None:
        return tuple(declared)
    return tuple(f for f in getattr(port, "internal_fields", ())
                 if f.startswith("E_diss") or "dissipat" in f.lower())


def _build_row(job: CellJob, sc: Scenario, master: Mapping[str, np.ndarray],
               slave: Mapping[str, np.ndarray], scheme_cols: Mapping[str, Mapping[str, np.ndarray]],
               diss_fields: Mapping[str, Sequence[str]], counters: Mapping[str, Mapping[str, Any]],
               deadline_misses: int, certificate: Any, wall_s: float) -> dict[str, Any]:
    from teleop.common.analysis.metrics import dissipated_energy, run_metrics

    m = run_metrics(sc, master, slave)
    row: dict[str, Any] = {"cell": job.label, **dict(job.axes), "status": "ok"}
    row.update(_cell_info(sc))
    row["certified"] = None if certificate is None else bool(certificate.ok)
    for name in ("stable", "finite", "contact_losses", "force_envelope", "hold_force_mean",
                 "fidelity_hold", "force_fidelity", "max_contact_force", "rms_contact_force",
                 "free_motion_tracking_rms", "drift", "energy_min", "energy_final"):
        row[name] = m[name]
    row["dissipation"] = dissipated_energy(scheme_cols, diss_fields)
    for role, tag in _INCOMING.items():
        c = counters[role]
        peer = counters["slave" if role == "master" else "master"]
        row[f"sent_{tag}"] = int(peer["sent"])
        for key in ("received", "delivered", "dropped", "superseded", "rejected"):
            row[f"{key}_{tag}"] = int(c[key])
    row["dropped"] = row["dropped_m2s"] + row["dropped_s2m"]
    row["rejected"] = row["rejected_m2s"] + row["rejected_s2m"]
    row["watchdog_trips"] = int(counters["master"]["watchdog_trips"] + counters["slave"]["watchdog_trips"])
    row["deadline_misses"] = int(deadline_misses)
    row["transport"] = job.transport
    row["wall_s"] = float(wall_s)
    row["error"] = ""
    row["traceback"] = ""
    return row


# ---------------------------------------------------------------------------------------
# Runners.

def _scenario(job: CellJob) -> Scenario:
    return scenario_from_dict(job.data, base_dir=job.base_dir,
                              source=scenario_toml(job.data, header=f"matrix cell {job.label}"))


def _run_inproc(job: CellJob) -> dict[str, Any]:
    from teleop.runner import run_inprocess

    t0 = time.perf_counter()
    sc = _scenario(job)
    if job.log_dir is not None:
        Path(job.log_dir).mkdir(parents=True, exist_ok=True)
        (Path(job.log_dir) / "scenario.toml").write_text(sc.source)
    run = run_inprocess(sc, log_dir=job.log_dir, memory=True)
    nodes = {"master": run.master, "slave": run.slave}
    master = run.master.recorder.columns("/master/state")
    slave = run.slave.recorder.columns("/slave/state")
    scheme_cols = {r: n.recorder.columns("/scheme") for r, n in nodes.items()}
    diss = {r: _dissipation_fields(n.port) for r, n in nodes.items()}
    counters = {r: n.counters() for r, n in nodes.items()}
    cert = getattr(run.master.scheme, "certificate", None)
    return _build_row(job, sc, master, slave, scheme_cols, diss, counters, 0, cert,
                      time.perf_counter() - t0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _zenoh_data(job: CellJob, port: int) -> dict[str, Any]:
    """The cell's document with a transport of its own: peer mode on ``port``, a
    unique key prefix, no Zenoh config file (lockstep timeouts kept)."""
    data = dict(job.data)
    tr = dict(data.get("transport", {}))
    ep = [f"tcp/127.0.0.1:{port}"]
    tr.update(key_prefix=f"teleop/matrix/{uuid.uuid4().hex[:12]}/{job.index}", mode="peer",
              master_listen=ep, master_connect=[], slave_listen=[], slave_connect=ep,
              zenoh_config="")
    data["transport"] = tr
    return data


def _tail(path: Path, n: int = 4000) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return text[-n:]


def _run_stations(cell_dir: Path, timeout_s: float) -> dict[str, int]:
    """Starts ``teleop master`` and ``teleop slave`` on ``cell_dir/scenario.toml``
    and waits for both; a station that fails stops its peer.

    Returns:
        Exit code of each role.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: dict[str, subprocess.Popen[bytes]] = {}
    files = {}
    try:
        for role in ("master", "slave"):
            files[role] = open(cell_dir / f"{role}.log", "wb")  # noqa: SIM115 - closed below
            procs[role] = subprocess.Popen(
                [sys.executable, "-m", "teleop", role, "-s", str(cell_dir / "scenario.toml"),
                 "-o", str(cell_dir), "-q"],
                stdout=files[role], stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + timeout_s
        while any(p.poll() is None for p in procs.values()):
            if any(p.returncode not in (None, 0) for p in procs.values()):
                break
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for f in files.values():
            f.close()
    return {role: p.returncode for role, p in procs.items()}


def _run_zenoh(job: CellJob) -> dict[str, Any]:
    from teleop.channel.schemes import make_scheme
    from teleop.common.runtime.mcaplog import read_arrays

    t0 = time.perf_counter()
    sc = _scenario(job)  # validates here, before any process starts
    tmp = None
    if job.log_dir is None:
        tmp = tempfile.mkdtemp(prefix="teleop-matrix-")
        cell_dir = Path(tmp)
    else:
        cell_dir = Path(job.log_dir)
        cell_dir.mkdir(parents=True, exist_ok=True)
    try:
        for attempt in range(2):
            data = _zenoh_data(job, _free_port())
            (cell_dir / "scenario.toml").write_text(scenario_toml(data, header=f"matrix cell {job.label}"))
            rc = _run_stations(cell_dir, job.timeout_s)
            if all(code == 0 for code in rc.values()):
                break
            out = "\n".join(f"--- {r} (exit {rc[r]}):\n{_tail(cell_dir / f'{r}.log')}" for r in rc)
            if attempt == 0 and "ddress already in use" in out:
                continue  # the free port was taken in between: once more on another
            raise CellError(f"station processes failed: master exit {rc['master']}, "
                            f"slave exit {rc['slave']}", out)
        wall = time.perf_counter() - t0
        logs = {r: read_arrays(cell_dir / f"{r}.mcap", [f"/{r}/state", "/scheme"])
                for r in ("master", "slave")}
        reports = {r: json.loads((cell_dir / f"{r}.json").read_text()) for r in ("master", "slave")}
        scheme = make_scheme(sc)
        dof = sc.scenario.dof
        ports = {"master": scheme.master_port(dof, sc.master.period_ns * 1e-9),
                 "slave": scheme.slave_port(dof, sc.slave.period_ns * 1e-9)}
        scheme_cols = {r: logs[r].get("/scheme", {}) for r in logs}
        diss = {r: _dissipation_fields(p) for r, p in ports.items()}
        counters = {r: reports[r]["channel"] for r in reports}
        misses = sum(int(reports[r]["loop"]["deadline_misses"]) for r in reports)
        row = _build_row(job, sc, logs["master"]["/master/state"], logs["slave"]["/slave/state"],
                         scheme_cols, diss, counters, misses, getattr(scheme, "certificate", None), wall)
        row["wall_s"] = float(wall)
        return row
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def run_cell(job: CellJob) -> dict[str, Any]:
    """Runs one cell and returns its row (see the module docstring for the columns).

    Never raises for a failing cell (KeyboardInterrupt and SystemExit excepted): the
    row then has ``status = "failed"``, ``error`` and ``traceback``.
    """
    try:
        if job.transport == "zenoh":
            return _run_zenoh(job)
        return _run_inproc(job)
    except Exception as exc:  # noqa: BLE001 - a failed cell is a result, not the end of the matrix
        first = str(exc).splitlines()[0] if str(exc) else ""
        return failed_row(job, "failed", f"{type(exc).__name__}: {first}", traceback.format_exc())
