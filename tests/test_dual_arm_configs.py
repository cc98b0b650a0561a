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
    # an occlusion row bound, S_O moved the camera, the reach ended in S_C
    assert v["states_visited"][:3] == ["S_S", "S_A", "S_O"] and v["states_visited"][-1] == "S_C", name
    assert vis["occlusion_active"].any(), name


def test_config_without_the_rows_gets_the_tool_hidden(config):
    name, _, (v, _) = config
    assert v["occluded_frames"] > 0, name
    assert "S_O" not in v["states_visited"], name


@pytest.mark.parametrize("seed", [2, 3])
def test_nominal_reach_with_the_image_operator_is_robust_to_the_seed(seed):
    """The nominal reach (seed 1 in test_dual_arm.py) with other feature-noise draws: the
    simulated operator steers by the image (``operator = "image"``), so a camera that
    moved otherwise than in another run does not take the tool elsewhere."""
    v, _ = _run(SCEN / "sec5_5_occlusion.toml", [f"scenario.seed={seed}", "scenario.duration=13.5"])
    assert v["occluded_frames"] == 0 and v["fov_violations"] == 0
    assert v["states_visited"] == ["S_S", "S_A", "S_O", "S_A", "S_C"]
    assert v["goal_reached"] and v["min_goal_distance_m"] < 0.02


@pytest.mark.parametrize("override, key", [
    ('slave.options.operator="eyes"', "slave.options.operator"),
    ("slave.options.approach_slowdown=0", "slave.options.approach_slowdown"),
    ("slave.options.clearance=2", "slave.options.clearance"),
    ("slave.options.camera.worker=1", "slave.options.camera.worker"),
])
def test_bad_new_options_name_their_key(override, key):
    from teleop.common.errors import ConfigError
    from teleop.slave.dual_arm import DualArmSlave

    with pytest.raises(ConfigError) as e:
        DualArmSlave(load_scenario(SCEN / "sec5_5_config_b.toml", [override]))
    assert e.value.key == key
