"""Chapter 6 through ``teleop demo``: the hands-on experiment file, and the intent-based
assistance at a teleoperation master (``[master.assist]``), lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleop.cli import main as cli_main
from teleop.common.errors import ConfigError
from teleop.common.intent.models_stub import FixedEstimate
from teleop.common.runtime.scenario import load_scenario
from teleop.common.scenario.config import read_scenario
from teleop.master.arm import ArmMaster
from teleop.master.assist import MasterAssist, fit_workspace
from teleop.master.station import IdealMaster, make_master_station

ROOT = Path(__file__).resolve().parents[1]
HANDS_ON = ROOT / "deploy" / "scenarios" / "sec6_4_assist.toml"
TELEOP = ROOT / "deploy" / "scenarios" / "sec6_4_teleop_assist.toml"


def run_cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop", *args], capture_output=True, text=True, timeout=timeout)


def test_demo_runs_the_hands_on_experiment_and_plot_redraws_its_figures(tmp_path: Path) -> None:
    out = tmp_path / "assist"
    p = run_cli("demo", "-s", str(HANDS_ON), "--no-plot", "--out", str(out), "--set", "experiment.subjects=2",
                "--set", 'experiment.sequence=["G1", "N1"]')
    assert p.returncode == 0, p.stderr
    assert "energy per unit length reduction" in p.stdout and "lockstep" in p.stdout
    s = json.loads((out / "summary.json").read_text())
    a = s["assistance"]
    assert s["clock"] == "lockstep" and a["subjects"] == 2 and len(a["per_subject"]) == 2
    for row in a["per_subject"]:
        for tag in ("with", "without"):
            assert row[tag]["energy_per_length"] > 0 and row[tag]["path"] > 0.1
    w0 = np.array([r["without"]["energy_per_length"] for r in a["per_subject"]])
    w1 = np.array([r["with"]["energy_per_length"] for r in a["per_subject"]])
    assert a["reduction_percent"] == pytest.approx(list(100 * (1 - w1 / w0)), abs=1e-3)
    assert a["ci95"][0] < a["mean_reduction_percent"] < a["ci95"][1] and 0 < a["wilcoxon_p"] <= 1
    assert not list(out.glob("*.png"))  # --no-plot
    assert cli_main(["plot", str(out)]) == 0  # `teleop plot DIR`, in this process
    assert sorted(f.name for f in out.glob("fig6_1[123]_*.png")) == [
        "fig6_11_velocity.png", "fig6_12_probabilities.png", "fig6_13_energy.png"]


def test_demo_teleop_assist_writes_energies_with_and_without(tmp_path: Path) -> None:
    out = tmp_path / "teleop"
    p = run_cli("demo", "-s", str(TELEOP), "--clock", "lockstep", "--duration", "3", "--no-plot", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "assistance at the master" in p.stdout
    a = json.loads((out / "summary.json").read_text())["assistance"]
    for tag in ("with", "without"):
        assert a[tag]["path"] > 0.05 and a[tag]["energy"] > 0
    e1, e0 = a["with"]["energy_per_length"], a["without"]["energy_per_length"]
    assert a["reduction_percent"] == pytest.approx(100 * (1 - e1 / e0), abs=1e-3)
    assert a["max_assist_force"] > 0 and (out / "without_assist" / "master.mcap").is_file()
    assert cli_main(["plot", str(out / "master.mcap"), str(out / "slave.mcap")]) == 0
    assert (out / "plot_assist.png").is_file()


def _scenario(*overrides: str):
    # the operator reaches two thirds of the way to G1 and then pulls back towards the start
    wp = "[[0, 0, 0, 0], [0.2, 0, 0, 0], [1.2, -0.08, -0.053, -0.067], [1.5, -0.08, -0.053, -0.067], [2.3, 0, 0, 0], [3, 0, 0, 0]]"
    return load_scenario(str(TELEOP), [f"master.operator.waypoints={wp}", "scenario.duration=3.0", *overrides])


def _run(master: IdealMaster | ArmMaster, seconds: float, dt: float = 1e-3) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {"x": [], "F_h": [], "v_a": [], "F_a": [], "alpha": [], "goal": [], "f_virtual": []}
    for k in range(round(seconds / dt)):
        master.step(k * dt, dt, np.zeros(3))
        rec = master.record()
        rows["x"].append(rec["x_m"])
        rows["F_h"].append(rec["F_h"])
        extra = dict(master.extra_records())
        if "/master/assist" in extra:
            for key in ("v_a", "F_a", "alpha", "goal"):
                rows[key].append(extra["/master/assist"][key])
        if "/arm" in extra:
            rows["f_virtual"].append(extra["/arm"]["f_virtual"])
    master.close()
    return {k: np.array(v) for k, v in rows.items()}


def test_confident_goal_pulls_the_master_and_pulling_away_makes_it_vanish() -> None:
    sc = _scenario()
    g1 = np.array(sc.master.assist.goals[0]) / sc.impedance.kp
    sure = np.array([0.02, 0.94, 0.02, 0.02])  # G1, well above the threshold, all along
    assisted = _run(IdealMaster(sc, assist=MasterAssist.from_scenario(sc, estimator=FixedEstimate(sure))), 3.0)
    off = _scenario("master.assist.enabled=false")  # the same estimates, nothing rendered
    plain = _run(IdealMaster(off, assist=MasterAssist.from_scenario(off, estimator=FixedEstimate(sure))), 3.0)
    assert np.all(plain["F_a"] == 0.0)
    x, F_a, v_a = assisted["x"], assisted["F_a"], assisted["v_a"]
    # The approach: the assistance velocity (6.9) points at G1 (its force too, but for the
    # rate-limited braking term Mm x''_a), and the master leads its unassisted twin.
    approach = slice(400, 1200)
    to_goal = g1 - x[approach]
    on = np.linalg.norm(v_a[approach], axis=1) > 1e-4
    assert on.mean() > 0.9 and np.all(np.einsum("ij,ij->i", v_a[approach], to_goal)[on] > 0)
    assert np.mean(np.einsum("ij,ij->i", F_a[approach], to_goal)) > 0
    k = 1000
    assert np.linalg.norm(x[k] - g1) < np.linalg.norm(plain["x"][k] - g1) - 0.002
    # The operator needs less force along the reach with the assistance.
    n = (g1 / np.linalg.norm(g1))
    assert np.mean(assisted["F_h"][approach] @ n) < 0.8 * np.mean(plain["F_h"][approach] @ n)
    # Pulling away (the reference goes back from 1.5 s): (6.10) zeroes x'_max, the
    # assistance vanishes although G1 stays confident (alpha high, goal 1).
    away = slice(1700, 2300)
    assert np.all(assisted["goal"][away] == 1) and np.all(assisted["alpha"][away] > 0.5)
    assert np.all(v_a[away] == 0.0) and np.all(F_a[away] == 0.0)
    assert np.linalg.norm(v_a[1100]) > 0.0  # it was not zero before


#: the 7-DoF arm master of Sec. 4.7 (250 Hz, 0.5 ms physics, 20 % inertial model error)
ARM = ['master.kind="arm"', "master.rate=250", "master.substep=5e-4", "master.options.model_error=0.2"]


def test_arm_master_renders_the_assistance_in_its_impedance_task() -> None:
    """The same assistance at the MPSMC-driven arm master: F_a enters its impedance task
    as a virtual force in the operator's (task-frame) units, the TCP leads its unassisted
    twin towards the confident goal and the operator pushes less along the reach."""
    dt = 0.004
    sure = np.array([0.02, 0.94, 0.02, 0.02])
    sc, off = _scenario(*ARM), _scenario(*ARM, "master.assist.enabled=false")
    g1 = np.array(sc.master.assist.goals[0]) / sc.impedance.kp
    master = ArmMaster(sc, assist=MasterAssist.from_scenario(sc, estimator=FixedEstimate(sure)))
    assert "/master/assist" in master.extra_topics and "/arm" in master.extra_topics
    assisted = _run(master, 3.0, dt)
    plain = _run(ArmMaster(off, assist=MasterAssist.from_scenario(off, estimator=FixedEstimate(sure))), 3.0, dt)
    assert np.all(plain["F_a"] == 0.0)
    # F_a is what the impedance task got on top of the (zero) feedback -k_f F_e^d
    assert np.array_equal(assisted["f_virtual"], assisted["F_a"]) and np.abs(assisted["F_a"]).max() > 0.5
    approach = slice(round(0.4 / dt), round(1.2 / dt))
    to_goal = g1 - assisted["x"][approach]
    assert np.mean(np.einsum("ij,ij->i", assisted["F_a"][approach], to_goal)) > 0
    k = round(1.0 / dt)
    assert np.linalg.norm(assisted["x"][k] - g1) < np.linalg.norm(plain["x"][k] - g1) - 0.002
    n = g1 / np.linalg.norm(g1)
    assert np.mean(assisted["F_h"][approach] @ n) < 0.8 * np.mean(plain["F_h"][approach] @ n)
    away = slice(round(1.7 / dt), round(2.3 / dt))  # pulling away: it vanishes here too
    assert np.all(assisted["F_a"][away] == 0.0)


def test_arm_master_builds_its_assistance_from_the_scenario() -> None:
    m = make_master_station(_scenario(*ARM, "scenario.duration=0.1"))
    try:
        assert isinstance(m, ArmMaster) and isinstance(m.assist, MasterAssist)
        assert m.assist.rate_ticks == 50 and m.assist.Mm == 0.2 and m.assist.Dm == 20.0  # 250 Hz / 5 Hz; [impedance]
    finally:
        m.close()


@pytest.mark.parametrize("overrides, key", [
    (['master.kind="bogus"'], "master.assist"),  # a master that renders no assistance
    ([*ARM, "master.assist.latency=50"], "master.assist.latency"),  # one network period at 250 Hz
    ([*ARM, "master.assist.network_rate=3.0"], "master.assist.network_rate"),  # does not divide 250 Hz
])
def test_bad_arm_master_assist_is_a_config_error(overrides: list[str], key: str) -> None:
    with pytest.raises(ConfigError) as e:
        read_scenario(TELEOP, overrides)
    assert e.value.key == key


def test_lockstep_master_assist_is_reproducible_with_the_networks() -> None:
    """The shipped networks off the control thread: the first estimate is used exactly
    `latency` ticks after its sample, and lockstep runs give identical assistance whether
    the networks run on a thread or in a process of their own."""
    runs = []
    for worker in ("thread", "process"):
        sc = _scenario("scenario.duration=1.5", f'master.assist.worker="{worker}"')
        m = IdealMaster(sc)
        rows = []
        for k in range(1500):
            m.step(k * 1e-3, 1e-3, np.zeros(3))
            rows.append(dict(m.extra_records())["/master/assist"])
        m.close()
        runs.append(rows)
    est = [r["estimated"] for r in runs[0]]
    assert est.index(True) == sc.master.assist.latency
    for key in ("F_a", "p", "alpha", "x_pred"):
        assert [r[key] for r in runs[0]] == [r[key] for r in runs[1]]
    assert max(max(r["p"]) for r in runs[0]) > 0.0


@pytest.mark.parametrize("override, key", [
    ("master.assist.treshold=0.5", "master.assist.treshold"),
    ("master.assist.threshold=1.5", "master.assist.threshold"),
    ("master.assist.network_rate=7.0", "master.assist.network_rate"),
    ("master.assist.goals=[[0, 0, 0], [0.1, 0, 0]]", "master.assist.goals"),
    ("slave.assist.threshold=0.5", "slave.assist"),
    ("scenario.dof=2", "master.assist"),
])
def test_bad_master_assist_is_a_config_error(override: str, key: str) -> None:
    overrides = [override]
    if override == "scenario.dof=2":  # keep the waypoints right so that the assist check is what fails
        overrides.append("master.operator.waypoints=[[0, 0, 0]]")
    with pytest.raises(ConfigError) as e:
        read_scenario(TELEOP, overrides)
    assert e.value.key == key


def test_bad_master_assist_fails_before_anything_starts(tmp_path: Path) -> None:
    out = tmp_path / "bad"
    p = run_cli("demo", "-s", str(TELEOP), "--clock", "lockstep", "--out", str(out),
                "--set", "master.assist.treshold=0.5", timeout=60)
    assert p.returncode == 2 and "master.assist.treshold" in p.stderr
    assert not (out / "master.mcap").exists()
    # goals not laid out like the networks' own: refused by the station, still before start
    p = run_cli("demo", "-s", str(TELEOP), "--clock", "lockstep", "--out", str(out),
                "--set", "master.assist.goals=[[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]", timeout=60)
    assert p.returncode == 2 and "master.assist.goals" in p.stderr and "nearest such layout" in p.stderr
    assert not (out / "master.mcap").exists()


def test_workspace_fit_recovers_a_scaled_shifted_cube() -> None:
    from teleop.common.intent.data import DEFAULT_GOALS

    G = np.array(DEFAULT_GOALS)
    wmap, misfit = fit_workspace(np.array([-0.1, 0.2, 0.05]) + 0.3 * G)
    assert wmap.size == pytest.approx(0.3) and np.allclose(wmap.origin, [-0.1, 0.2, 0.05]) and misfit < 1e-12


def test_bad_hands_on_key_fails_before_the_experiment_starts(tmp_path: Path) -> None:
    out = tmp_path / "bad"
    p = run_cli("demo", "-s", str(HANDS_ON), "--out", str(out), "--set", "assist.bogus=1", timeout=60)
    assert p.returncode == 2 and "assist.bogus" in p.stderr
    assert "hands-on assistance" not in p.stdout and not (out / "summary.json").exists()
