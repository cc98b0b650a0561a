"""Tests of ``teleop tune`` (apps/tune.py): tuning, --check, outputs, bad input."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from teleop.cli import main
from teleop.common.analysis.llewellyn import ImpedanceParams, critical_stiffness
from teleop.common.analysis.llewellyn_tuning import TuningProblem, tune
from teleop.tune import load_tuning_toml, tuning_toml_text

TUNE_46 = ["tune", "--round-trip-delay", "0.4", "--Dm-max", "20", "--Ms-min", "0.2"]
SEC47 = ImpedanceParams(Mm=3.0, Dm=10.0, Km=0.0, Ms=3.0, Ds=10.0, Ks=8.33, tau=0.3464)


def _write_toml(path: Path, params: ImpedanceParams, delay: float | None = 0.4) -> Path:
    text = tuning_toml_text(params, 0.4 if delay is None else delay)
    if delay is None:
        text = "\n".join(line for line in text.splitlines() if not line.startswith("round_trip"))
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "out"
    rc = main([*TUNE_46, "--out", str(out)])
    return rc, out


def test_tune_writes_consistent_outputs(tuned, capsys) -> None:
    rc, out = tuned
    assert rc == 0
    names = {"summary.json", "tuning.toml", "lambda.png", "sensitivity.png", "transparency.png"}
    assert {p.name for p in out.iterdir()} == names
    for png in ("lambda.png", "sensitivity.png", "transparency.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    toml = tomllib.loads((out / "tuning.toml").read_text())
    expected = tune(TuningProblem(round_trip_delay=0.4, Dm_max=20.0, Ms_min=0.2))
    assert summary["tuning"]["params"] == expected.params.as_dict()
    for key in ("Mm", "Dm", "Km", "Ms", "Ds", "Ks", "kp", "kf"):
        assert toml["impedance"][key] == getattr(expected.params, key)
    assert toml["scheme"] == {"name": "llewellyn", "tau": expected.params.tau,
                              "round_trip_delay": 0.4}
    cert = summary["certificate"]
    assert cert["ok"] is True and cert["failures"] == []
    assert cert["K_c_tau"] == pytest.approx(critical_stiffness(expected.params, 0.4))
    assert summary["tuning"]["omega_0"] == pytest.approx(expected.omega_0)
    assert sorted(summary["files"]) == sorted(names)


def test_tune_prints_tuning_and_certificate(capsys) -> None:
    assert main(TUNE_46) == 0
    text = capsys.readouterr().out
    assert "Tuning (4.31)" in text and "SAFE" in text and "w_0 =" in text
    assert "K_c,tau" in text


def test_check_round_trips_the_tuning(tuned, capsys) -> None:
    _, out = tuned
    assert main(["tune", "--check", str(out / "tuning.toml")]) == 0
    assert "SAFE" in capsys.readouterr().out


def test_check_unsafe_exits_1_naming_the_condition(tmp_path, capsys) -> None:
    path = _write_toml(tmp_path / "x3.toml", SEC47.scaled_slave(3.0))
    assert main(["tune", "--check", str(path)]) == 1
    text = capsys.readouterr().out
    tau_c = 9.0 * math.sqrt(1.0 / (10.0 * 30.0))
    assert "UNSAFE" in text
    assert "FAIL filter (4.30)" in text
    assert f"below tau_c = {tau_c:.6g} s by {100 * (1 - 0.3464 / tau_c):.3g} %" in text
    # stiffness violation, and a delay override on the command line
    stiff = _write_toml(tmp_path / "stiff.toml", SEC47.replace(Ks=30.0), delay=None)
    assert main(["tune", "--check", str(stiff), "--round-trip-delay", "0.4"]) == 1
    assert "FAIL stiffness (4.29)" in capsys.readouterr().out
    assert main(["tune", "--check", str(_write_toml(tmp_path / "ok.toml", SEC47))]) == 0


def test_check_with_out_writes_summary(tmp_path) -> None:
    path = _write_toml(tmp_path / "x3.toml", SEC47.scaled_slave(3.0))
    out = tmp_path / "out"
    assert main(["tune", "--check", str(path), "--out", str(out)]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["certificate"]["ok"] is False
    assert "filter" in summary["certificate"]["failures"]


@pytest.mark.parametrize("args,parameter", [
    (["tune", "--round-trip-delay", "-0.1", "--Dm-max", "20", "--Ms-min", "0.2"], "round_trip_delay"),
    (["tune", "--Dm-max", "20", "--Ms-min", "0.2"], "round_trip_delay"),
    (["tune", "--round-trip-delay", "0.4", "--Dm-max", "-1", "--Ms-min", "0.2"], "Dm_max"),
    (["tune", "--round-trip-delay", "0.4", "--Dm-max", "20", "--Ms-min", "0"], "Ms_min"),
    (["tune", "--round-trip-delay", "0.4", "--Ms-min", "0.2"], "Dm_max"),
    ([*TUNE_46, "--margin", "2"], "margin"),
    ([*TUNE_46, "--kp", "0"], "kp"),
    ([*TUNE_46, "--Mm", "-1"], "Mm"),
    ([*TUNE_46, "--Ks-min", "500"], "Ks_min"),
    ([*TUNE_46, "--sensitivity", "150"], "sensitivity"),
])
def test_bad_tune_input_exits_2_and_writes_nothing(tmp_path, capsys, args, parameter) -> None:
    out = tmp_path / "out"
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"teleop tune: error: {parameter}: ")
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("mutate,parameter", [
    (lambda t: t.replace("Ms = 3.0", "Ms = 0.0"), "impedance.Ms"),
    (lambda t: t.replace("Ds = 10.0", "Ds = -1.0"), "impedance.Ds"),
    (lambda t: t.replace("Ks = 8.33", "Kss = 8.33"), "impedance.Kss"),
    (lambda t: t.replace('name = "llewellyn"', 'name = "tdp"'), "scheme.name"),
    (lambda t: t.replace("round_trip_delay = 0.4", "round_trip_delay = -1.0"),
     "scheme.round_trip_delay"),
    (lambda t: "\n".join(x for x in t.splitlines() if not x.startswith("round_trip")),
     "scheme.round_trip_delay"),
    (lambda t: t.replace("tau = 0.3464", "tau = -0.3"), "scheme.tau"),
    (lambda t: t.replace("Ks = 8.33", 'Ks = "8.33"'), "impedance.Ks"),
    (lambda t: t.replace("[impedance]", "[impedance"), "file"),
])
def test_bad_check_file_exits_2(tmp_path, capsys, mutate, parameter) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(mutate(tuning_toml_text(SEC47, 0.4)))
    out = tmp_path / "out"
    assert main(["tune", "--check", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"teleop tune: error: {parameter}: "), err
    assert not out.exists()


def test_missing_check_file(tmp_path, capsys) -> None:
    assert main(["tune", "--check", str(tmp_path / "nope.toml")]) == 2
    assert "file: cannot read" in capsys.readouterr().err


def test_toml_round_trip_is_exact(tmp_path) -> None:
    p = SEC47.replace(Ds=7.499999763613989, tau=0.1 + 0.2)
    params, delay = load_tuning_toml(_write_toml(tmp_path / "t.toml", p, delay=0.123))
    assert params == p and delay == 0.123
    _, override = load_tuning_toml(tmp_path / "t.toml", round_trip_delay=0.5)
    assert override == 0.5


def test_real_subprocess(tmp_path) -> None:
    """The installed entry point (or ``python -m teleop``) gives the same exit codes."""
    script = Path(sys.executable).with_name("teleop")
    exe = [str(script)] if script.exists() else (
        [shutil.which("teleop")] if shutil.which("teleop") else [sys.executable, "-m", "teleop"])
    bad = _write_toml(tmp_path / "x3.toml", SEC47.scaled_slave(3.0))
    proc = subprocess.run([*exe, "tune", "--check", str(bad)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert "FAIL filter (4.30)" in proc.stdout
    proc = subprocess.run([*exe, "tune", "--round-trip-delay", "0.4", "--Dm-max", "20",
                           "--Ms-min", "0.2"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "SAFE" in proc.stdout
