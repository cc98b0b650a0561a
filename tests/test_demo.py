"""`teleop demo` end to end: two processes, summary.json, plot.png; bad input fails first."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop", *args], capture_output=True, text=True, timeout=timeout)


def test_demo_writes_logs_summary_and_plot(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    p = run_cli("demo", "--clock", "lockstep", "--duration", "3", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "contact:" in p.stdout and "deadline misses" in p.stdout
    for name in ("master.mcap", "slave.mcap", "master.json", "slave.json", "summary.json", "plot.png"):
        assert (out / name).is_file(), name
    assert (out / "plot.png").read_bytes()[:4] == b"\x89PNG"
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == {"master": 3000, "slave": 750}
    assert s["packets"]["master_to_slave"]["sent"] == 3001
    assert s["packets"]["master_to_slave"]["delivered"] > 600
    d = s["delay"]["master_to_slave"]["injected_delay"]
    assert 0.02 <= d["min"] <= d["max"] <= 0.2
    assert s["max_contact_force_N"] > 1.0  # reached the wall
    assert 0 < s["free_motion_tracking_rms_m"] < 0.02
    assert s["metrics"]["finite"]
    assert "hold fidelity n/a" in p.stdout  # 3 s end before the hold does
    # One machine, one clock: the estimated offset is 0 within its bound; lockstep logs
    # keep simulated (run) times.
    tb = s["time_base"]
    assert tb["exchanges"] >= 8 and abs(tb["offset_s"]) <= tb["uncertainty_s"] < 1e-3
    assert tb["log_time"] == "run time" and "clock offset" in p.stdout


@pytest.mark.parametrize(("args", "words"), [
    (["--set", "slave.environment.stiffnes=5"], "slave.environment.stiffnes: unknown key"),
    (["--set", 'scheme={name="magic"}'], "scheme.name: unknown scheme"),
    (["--scenario", "/nonexistent.toml"], "scenario file not found"),
])
def test_bad_scenario_fails_before_any_process(tmp_path: Path, args: list[str], words: str) -> None:
    out = tmp_path / "bad"
    p = run_cli("demo", *args, "--out", str(out), timeout=60)
    assert p.returncode == 2
    assert words in p.stderr
    assert not out.exists(), "nothing is written for a bad scenario"


@pytest.mark.parametrize("cmd", ["master", "slave", "demo", "plot", "tune", "sim", "matrix"])
def test_every_command_has_help(cmd: str) -> None:
    p = run_cli(cmd, "--help", timeout=60)
    assert p.returncode == 0 and "usage: teleop" in p.stdout


def test_default_demo_length_prints_every_metric(tmp_path: Path) -> None:
    """The default scenario's full run (the one `./dev demo` runs, here in lockstep): the
    hold window exists, so every metric of the printed summary is a number."""
    out = tmp_path / "demo"
    p = run_cli("demo", "--clock", "lockstep", "--no-plot", "--out", str(out))
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if "contact:" in ln)
    assert "contact losses 0," in line and "hold fidelity n/a" not in line and "stable True" in line, line
    s = json.loads((out / "summary.json").read_text())
    assert s["metrics"]["stable"] is True and s["metrics"]["contact_losses"] == 0
