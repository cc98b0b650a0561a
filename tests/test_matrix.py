"""Tests of ``teleop matrix`` (apps/matrix*.py): thesis expectations on a small matrix,
determinism (rerun, Zenoh against in-process), malformed files, failed and crashed
cells."""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import pytest
from teleop.cli import main
from teleop.matrix import execute, run_matrix
from teleop.matrix.cell import DETERMINISTIC, CellJob, run_cell, scenario_toml
from teleop.matrix.spec import MatrixError, load_matrix

DATA = Path(__file__).parent / "data"
SMALL = DATA / "matrix_small.toml"


def _same(a: dict, b: dict) -> list[str]:
    """Deterministic columns where two rows differ (NaN equal to NaN)."""
    out = []
    for k in DETERMINISTIC:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            out.append(f"{k}: {x!r} != {y!r}")
    return out


def _job(matrix, label: str, **kw) -> CellJob:
    c = next(c for c in matrix.cells if c.label == label)
    return CellJob(index=c.index, label=c.label, axes=dict(c.axes), data=c.data,
                   base_dir=str(matrix.base_dir), **kw)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("matrix") / "out"
    rc = main(["matrix", str(SMALL), "--out", str(out), "--no-progress", "--jobs", "2"])
    with open(out / "results.csv", newline="") as f:
        rows = {r["cell"]: r for r in csv.DictReader(f)}
    return rc, out, rows


# ---------------------------------------------------------------------------------------
# The small matrix against the thesis (Sec. 4.6, Fig. 4.4).

def test_small_matrix_follows_the_thesis(small_run) -> None:
    rc, out, rows = small_run
    assert rc == 0, (out / "report.md").read_text()
    assert len(rows) == 12
    assert {r["status"] for r in rows.values()} == {"ok"}
    # Ke = 6000: unfiltered unstable, llewellyn stable, at variable 20-200 ms each way.
    none6, llw6 = rows["none__var20-200__Ke6e3"], rows["llewellyn__var20-200__Ke6e3"]
    assert none6["stable"] == "false" and int(none6["contact_losses"]) > 5
    assert llw6["stable"] == "true" and int(llw6["contact_losses"]) == 0
    assert float(llw6["force_envelope"]) < 0.05 < float(none6["force_envelope"])
    assert llw6["certified"] == "true" and none6["certified"] == ""  # n/a for `none`
    assert float(llw6["delay_rt_max"]) == pytest.approx(0.4)
    # Ke = 600: both stable, reflecting the force well.
    for scheme in ("none", "llewellyn"):
        r = rows[f"{scheme}__var20-200__Ke600"]
        assert r["stable"] == "true"
        assert float(r["force_fidelity"]) == pytest.approx(1.0, abs=0.05)
    # Unstable force spikes: the unfiltered stiff wall pushes back much harder.
    assert float(none6["max_contact_force"]) > 1.3 * float(llw6["max_contact_force"])
    # Lockstep, no loss: nothing dropped, rejected or late; schemes without a PC: n/a.
    for r in rows.values():
        assert (r["dropped"], r["rejected"], r["deadline_misses"]) == ("0", "0", "0")
        assert r["dissipation"] == ""


def test_outputs_are_consistent(small_run) -> None:
    _, out, rows = small_run
    res = json.loads((out / "results.json").read_text())
    assert [c["cell"] for c in res["cells"]] == list(rows)
    assert res["matrix"]["axes"]["env"] == ["Ke600", "Ke6e3", "Ke6e5"]
    assert all(e["ok"] and e["checked"] > 0 for e in res["expectations"])
    for c in res["cells"]:
        assert c["max_contact_force"] == float(rows[c["cell"]]["max_contact_force"])
    report = (out / "report.md").read_text()
    assert "**none**: stable in 2/6" in report and "**llewellyn**: stable in 6/6" in report
    assert "unstable exactly when env is Ke6e3, Ke6e5" in report
    png = (out / "stability_map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_violated_expectation_exits_nonzero_and_names_cells(tmp_path, capsys) -> None:
    text = SMALL.read_text().replace(
        'where = { scheme = "none", env = "Ke6e3" }\nstable = false',
        'where = { scheme = "none", env = "Ke6e3" }\nstable = true')
    bad = tmp_path / "m.toml"
    bad.write_text(text)
    matrix = load_matrix(bad)
    # run only the four cells the expectation is about and its comparison
    keep = {"none__d50__Ke6e3", "none__var20-200__Ke6e3", "llewellyn__var20-200__Ke6e3"}
    matrix.cells = [c for c in matrix.cells if c.label in keep]
    matrix.cells = [type(c)(i, c.label, c.axes, c.data, c.scenario) for i, c in enumerate(matrix.cells)]
    payload = run_matrix(matrix, tmp_path / "out", n_jobs=2, progress=False)
    assert payload["exit"] == 1
    bad_exp = [e for e in payload["expectations"] if not e["ok"]]
    assert len(bad_exp) == 1
    assert {v["cell"] for v in bad_exp[0]["violations"]} == {"none__d50__Ke6e3", "none__var20-200__Ke6e3"}
    assert "VIOLATED" in (tmp_path / "out" / "report.md").read_text()


# ---------------------------------------------------------------------------------------
# Determinism.

def test_same_cell_twice_gives_identical_metrics() -> None:
    matrix = load_matrix(SMALL)
    job = _job(matrix, "llewellyn__var20-200__Ke6e5")
    a, b = run_cell(job), run_cell(job)
    assert a["status"] == "ok" and b["status"] == "ok"
    assert _same(a, b) == []
    assert a["wall_s"] > 0


def test_zenoh_and_inproc_give_identical_metrics(tmp_path) -> None:
    matrix = load_matrix(SMALL)
    label = "none__var20-200__Ke6e3"  # unstable: the most sensitive to any difference
    inproc = run_cell(_job(matrix, label))
    zenoh = run_cell(_job(matrix, label, transport="zenoh", log_dir=str(tmp_path / label), timeout_s=120))
    assert zenoh["status"] == "ok", zenoh["traceback"]
    assert zenoh["transport"] == "zenoh" and inproc["transport"] == "inproc"
    assert _same(inproc, zenoh) == []
    assert inproc["stable"] is False and inproc["delivered_m2s"] > 500
    assert (tmp_path / label / "master.mcap").stat().st_size > 0
    assert (tmp_path / label / "slave.json").is_file()


def test_only_reruns_one_cell_bit_for_bit(small_run, capsys) -> None:
    _, out, rows = small_run
    label = "none__d50__Ke6e5"
    rc2 = main(["matrix", str(SMALL), "--out", str(out), "--only", label, "--no-progress"])
    assert rc2 == 0
    text = capsys.readouterr().out
    assert "identical to" in text
    cell_dir = out / "cells" / label
    assert (cell_dir / "master.mcap").stat().st_size > 0 and (cell_dir / "slave.mcap").is_file()
    again = json.loads((cell_dir / "result.json").read_text())
    assert again["max_contact_force"] == float(rows[label]["max_contact_force"])
    # the scenario written for the cell loads back to the same scenario
    from teleop.common.runtime.scenario import load_scenario

    c = next(c for c in load_matrix(SMALL).cells if c.label == label)
    assert load_scenario(cell_dir / "scenario.toml") == c.scenario


def test_scenario_toml_round_trips_floats() -> None:
    import tomllib

    data = {"scenario": {"duration": 0.1 + 0.2, "seed": 3, "allow_unstable": True},
            "channel": {"master_to_slave": {"delay": {"kind": "jitter", "max": float("inf"), "mean": 1e-3}}},
            "master": {"operator": {"waypoints": [[0.0, 0.1], [1.5, 0.2]]}}}
    back = tomllib.loads(scenario_toml(data))
    assert back == data


# ---------------------------------------------------------------------------------------
# Malformed matrix files fail before any cell runs, naming the problem.

def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = SMALL.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(("old", "new", "words"), [
    ("[[axis.env]]", "[[axis.wall]]", ["axis.wall", "unknown axis", "scheme, delay, loss, env"]),
    ('name = "llewellyn", tau', 'name = "llewelyn", tau', ["axis.scheme[1] 'llewellyn'", "scheme.name",
                                                            "unknown scheme 'llewelyn'"]),
    ('{ kind = "constant", d = 0.05 }', '{ kind = "trace", path = "no/such.csv" }',
     ["axis.delay[0] 'd50'", "channel.master_to_slave.delay", "no/such.csv"]),
    ('{ stiffness = 600.0, damping = 50.0 }', '{ stiffnes = 600.0, damping = 50.0 }',
     ["axis.env[0] 'Ke600'", "slave.environment.stiffnes", "unknown key"]),
    ('"slave.environment" = { stiffness = 6e5', '"slave.environment" = { stiffness = -6e5',
     ["axis.env[2] 'Ke6e5'", "slave.environment.stiffness"]),
    ('set = { "slave.environment" = { stiffness = 600.0',
     'set = { "master.operator.depth" = 0.1, "slave.environment" = { stiffness = 600.0',
     ["axis.env[0]", "master.operator.depth is not for axis 'env'"]),
    ('where = { env = "Ke600" }', 'where = { env = "Ke601" }', ["expect[0].where.env", "Ke601"]),
    ("stable = false", "stable_below = 1", ["expect[1].stable_below", "unknown condition"]),
    ('label = "d50"', 'label = "d 50"', ["axis.delay[0].label"]),
])
def test_malformed_matrix_fails_before_running(tmp_path, capsys, monkeypatch, old, new, words) -> None:
    import teleop.matrix as mx

    def boom(*a, **k):  # nothing may run
        raise AssertionError("a cell ran")

    monkeypatch.setattr(mx, "execute", boom)
    p = _variant(tmp_path, old, new)
    rc = main(["matrix", str(p), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    for w in words:
        assert w in err, err
    assert not (tmp_path / "out").exists()


def test_empty_axis_and_missing_reason(tmp_path) -> None:
    p = tmp_path / "m.toml"
    p.write_text('[matrix]\nduration = 1.0\naxis = {}\n')
    with pytest.raises(MatrixError, match="unknown key"):
        load_matrix(p)
    p.write_text('[axis]\nscheme = []\n')
    with pytest.raises(MatrixError, match=r"axis\.scheme: empty axis"):
        load_matrix(p)
    p.write_text('[[axis.scheme]]\nlabel = "a"\nset = { scheme = { name = "none" } }\n'
                 '[[exclude]]\nwhere = { scheme = "a" }\n')
    with pytest.raises(MatrixError, match=r"exclude\[0\]\.reason"):
        load_matrix(p)


def test_two_axes_may_not_set_the_same_key(tmp_path) -> None:
    p = tmp_path / "m.toml"
    p.write_text('[[axis.delay]]\nlabel = "a"\nset = { "channel.delay" = { kind = "constant", d = 0.0 } }\n'
                 '[[axis.loss]]\nlabel = "b"\nset = { "channel.master_to_slave" = { delay = { kind = "constant", d = 0.1 } } }\n')
    with pytest.raises(MatrixError, match="not for axis 'loss'"):
        load_matrix(p)


def test_exclusions_optional_schemes_and_seed(tmp_path) -> None:
    p = tmp_path / "m.toml"
    p.write_text(SMALL.read_text() + '''
[[axis.scheme]]
label = "future"
set = { scheme = { name = "not-written-yet" } }
optional = true

[[exclude]]
where = { scheme = "none", delay = "d50" }
reason = "covered by the variable-delay cells"
''')
    m = load_matrix(p)
    assert len(m.cells) == 12 - 3
    assert {e[2] for e in m.excluded} == {"covered by the variable-delay cells"}
    assert m.missing_schemes == ["not-written-yet"]
    assert all(c.scenario.scenario.seed == 1 and c.scenario.scenario.clock == "lockstep" for c in m.cells)
    assert all(c.scenario.scenario.allow_unstable for c in m.cells)
    # the same file without optional = true: an unknown scheme is an error
    p.write_text(p.read_text().replace("optional = true\n", ""))
    with pytest.raises(MatrixError, match="axis.scheme\\[2\\] 'future'.*unknown scheme"):
        load_matrix(p)


# ---------------------------------------------------------------------------------------
# Failing cells are reported while the others complete.

def crash_one(job: CellJob) -> dict:
    """A cell function whose worker process dies on one cell (module level: picklable)."""
    if job.label == "none__d50__Ke600":
        os._exit(3)
    return run_cell(job)


def test_cell_that_raises_is_reported_with_traceback(tmp_path) -> None:
    trace = tmp_path / "trace.csv"
    trace.write_text("t,delay\n0,0.05\n10,0.1\n")
    p = tmp_path / "m.toml"
    p.write_text(SMALL.read_text().replace(
        '[[axis.delay]]\nlabel = "var20-200"',
        '[[axis.delay]]\nlabel = "trace"\nset = { "channel.delay" = { kind = "trace", path = "trace.csv" } }\n\n'
        '[[axis.delay]]\nlabel = "var20-200"'))
    m = load_matrix(p)  # valid: the trace file is there when the matrix is loaded
    m.cells = [c for c in m.cells if c.axes["env"] == "Ke600" and c.axes["scheme"] == "llewellyn"]
    m.cells = [type(c)(i, c.label, c.axes, c.data, c.scenario) for i, c in enumerate(m.cells)]
    trace.unlink()  # ... and gone when the cells run (a network share went away)
    payload = run_matrix(m, tmp_path / "out", n_jobs=2, progress=False)
    rows = {r["cell"]: r for r in payload["cells"]}
    bad = rows["llewellyn__trace__Ke600"]
    assert bad["status"] == "failed"
    assert "ConfigError" in bad["error"] and "trace.csv" in bad["error"]
    assert "Traceback (most recent call last)" in bad["traceback"] and "scenario_from_dict" in bad["traceback"]
    assert rows["llewellyn__d50__Ke600"]["status"] == "ok" and rows["llewellyn__d50__Ke600"]["stable"]
    assert rows["llewellyn__var20-200__Ke600"]["status"] == "ok"
    assert payload["exit"] == 1 and payload["failed"] == ["llewellyn__trace__Ke600"]
    assert "llewellyn__trace__Ke600" in (tmp_path / "out" / "report.md").read_text()


def test_crashed_worker_is_pinned_on_its_cell(tmp_path) -> None:
    m = load_matrix(SMALL)
    labels = ["none__d50__Ke600", "none__d50__Ke6e3", "llewellyn__d50__Ke600", "llewellyn__d50__Ke6e3"]
    jobs = [_job(m, lab) for lab in labels]
    rows = execute(jobs, n_jobs=2, progress=False, cell_fn=crash_one)
    by = {r["cell"]: r for r in rows}
    assert by["none__d50__Ke600"]["status"] == "crashed"
    assert "exit code 3" in by["none__d50__Ke600"]["error"]
    assert all(by[lab]["status"] == "ok" for lab in labels[1:]), [by[lab]["error"] for lab in labels[1:]]


def test_list_and_only_errors(capsys, tmp_path) -> None:
    assert main(["matrix", str(SMALL), "--list"]) == 0
    out = capsys.readouterr().out.split()
    assert len(out) == 12 and "llewellyn__var20-200__Ke6e3" in out
    assert main(["matrix", str(SMALL), "--only", "llewelyn__var20-200__Ke6e3", "--out", str(tmp_path)]) == 2
    assert "did you mean llewellyn__var20-200__Ke6e3" in capsys.readouterr().err


def test_default_matrix_is_valid() -> None:
    root = Path(__file__).parents[1]
    m = load_matrix(root / "deploy" / "matrix_default.toml")
    n_schemes = len(m.axes["scheme"]) - len(m.missing_schemes)
    assert len(m.cells) == n_schemes * 4 * 4 * 3
    assert {c.scenario.scenario.duration for c in m.cells} == {10.0}
    ke = sorted({c.scenario.slave.environment.stiffness for c in m.cells})
    assert ke == [600.0, 6000.0, 6e5]


# ---------------------------------------------------------------------------------------
# Issue 11: honest metrics, a report that explains.

def test_cell_shorter_than_the_operator_script_is_not_stable(tmp_path, small_run) -> None:
    """A 3 s cell of a press that releases at 3.5 s has no hold window: its hold
    metrics are n/a, `stable` is n/a and not counted stable, `stable = true` is
    violated, and report.md says why; the packet counts carry their denominators."""
    p = tmp_path / "short.toml"
    p.write_text(SMALL.read_text().replace("duration = 4.5", "duration = 3.0", 1)
                 + '\n[[expect]]\nwhere = { scheme = "llewellyn" }\nstable = true\n')
    m = load_matrix(p)
    m.cells = [c for c in m.cells if c.label == "llewellyn__d50__Ke600"]
    m.cells = [type(c)(0, c.label, c.axes, c.data, c.scenario) for c in m.cells]
    payload = run_matrix(m, tmp_path / "out", n_jobs=1, progress=False)
    row = payload["cells"][0]
    assert row["status"] == "ok" and row["finite"] is True
    assert row["stable"] is None
    for key in ("contact_losses", "force_envelope", "hold_force_mean", "fidelity_hold", "drift"):
        assert row[key] is None, key
    assert payload["exit"] == 1  # the expectation is violated, not met
    report = (tmp_path / "out" / "report.md").read_text()
    assert "stable in 0/1" in report and "no hold window" in report
    assert "## Why cells failed" in report
    # the same cell over its whole script (the small matrix) is stable, with its hold metrics
    _, _, rows = small_run
    ok = rows["llewellyn__d50__Ke600"]
    assert ok["stable"] == "true" and float(ok["fidelity_hold"]) == pytest.approx(1.0, abs=0.05)
    # packets: what was sent, what arrived and what became of it
    for tag in ("m2s", "s2m"):
        sent, got = int(ok[f"sent_{tag}"]), int(ok[f"received_{tag}"])
        assert 0 <= sent - got <= 60  # no loss on this cell; the last 50 ms still in flight
        assert int(ok[f"delivered_{tag}"]) + int(ok[f"superseded_{tag}"]) + int(ok[f"dropped_{tag}"]) <= got
    assert int(ok["superseded_m2s"]) > 0  # 1 kHz master into a 250 Hz slave: most are superseded


def test_failure_reasons_name_the_metrics() -> None:
    from teleop.matrix.report import failure_reasons

    row = {"stable": False, "finite": True, "contact_losses": 7, "force_envelope": 2.5,
           "hold_force_mean": 3.1, "max_contact_force": 80.0, "watchdog_trips": 2,
           "energy_min": -1.5, "fidelity_hold": 0.4}
    text = "; ".join(failure_reasons(row))
    for words in ("7 contact loss", "force envelope 2.5 >= 0.5", "2 watchdog trip", "-1.5 J", "hold fidelity 0.4"):
        assert words in text, (words, text)
    assert failure_reasons({**row, "stable": True, "contact_losses": 0, "force_envelope": 0.01}) == []


def test_list_into_a_closed_pipe_is_not_an_error() -> None:
    import subprocess
    import sys

    cmd = f'"{sys.executable}" -m teleop.cli matrix "{SMALL}" --list | true'
    res = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert "BrokenPipeError" not in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert res.returncode == 0
