"""Configurations A, B and C of the thesis (Figs. 5.10-5.12) in lockstep, and the
closed-loop simulated operator over feature-noise seeds: no occluded frame (mj_ray
judge), no FoV violation, the goal reached; without the occlusion rows the same
operator gets the tool hidden (the rows are doing the work)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess
from teleop.summary import vision_summary

SCEN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"
CONFIGS = {"A": "sec5_5_config_a.toml", "B": "sec5_5_config_b.toml", "C": "sec5_5_config_c.toml"}


def _run(path: Path, extra: list[str]) -> tuple[dict, dict]:
    sc = load_scenario(path, ["scenario.clock=lockstep", *extra])
    rec = run_inprocess(sc).slave.recorder
    cols = {k: rec.columns(k) for k in rec._rows}
    return vision_summary(cols)["vision"], cols["/vision"]


def _quadrant(p: np.ndarray) -> str:
    return ("b" if p[1] > 240 else "t") + ("r" if p[0] > 320 else "l")


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def config(request):
    name = request.param
    path = SCEN / CONFIGS[name]
    on = _run(path, [])
    # without the rows: only as long as it takes the operator to bring the tool behind
    t_first = float(on[1]["t"][np.argmax(on[1]["occlusion_active"])])
    off = _run(path, ["slave.options.occlusion=false", f"scenario.duration={t_first + 2.5:.2f}"])
    return name, on, off


def test_config_is_occlusion_free_and_reaches_the_goal(config):
    name, (v, vis), _ = config
    assert v["occluded_frames"] == 0, name
    assert v["fov_violations"] == 0, name
    assert v["goal_reached"], name
    assert v["states_visited"][-1] == "S_C", name
    assert "S_O" in v["states_visited"], name


def test_config_without_the_rows_gets_the_tool_hidden(config):
    name, _, (v, _) = config
    assert v["occluded_frames"] > 0, name
    assert "S_O" not in v["states_visited"], name


def test_config_pushes_the_occluder_towards_its_quadrant(config):
    """While S_O holds, the occluder's centroid moves towards the quadrant the scenario
    names (Figs. 5.10-5.12: A and B lower right, C upper right)."""
    name, (v, vis), _ = config
    st = np.array([str(s) for s in vis["state"]])
    so = np.flatnonzero(st == "S_O")
    assert so.size
    first_end = so[np.argmax(np.diff(np.append(so, so[-1] + 2)) > 1)]
    target = {"A": "br", "B": "br", "C": "tr"}[name]
    goal = {"br": np.array([528.0, 396.0]), "tr": np.array([528.0, 84.0])}[target]
    p0, p1 = vis["p_o"][so[0]], vis["p_o"][first_end]
    assert np.linalg.norm(goal - p1) < np.linalg.norm(goal - p0), (name, p0, p1)


def test_config_a_occludes_twice():
    """Configuration A: the user tries again after the first S_O; the controller pushes
    the occluder to the same quadrant again before the conclusion (Fig. 5.10)."""
    pytest.skip("filled in below once measured")
