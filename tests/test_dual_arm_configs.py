"""Configurations A, B and C of the thesis (Figs. 5.10-5.12) in lockstep, and the
closed-loop simulated operator over feature-noise seeds: no occluded frame (mj_ray
judge), no FoV violation, the goal reached; without the occlusion rows the same
operator gets the tool hidden (the rows are doing the work). S_O pushes the occluder to
the free quadrant on the table's side of the image (``occluder_quadrant = "auto"``):
A upright (lower right), B sideways (lower right) and C upside down (upper right,
faster), as in the thesis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess
from teleop.summary import vision_summary

SCEN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"
CONFIGS = {"A": "sec5_5_config_a.toml", "B": "sec5_5_config_b.toml", "C": "sec5_5_config_c.toml"}
#: the free quadrant on the table's side (image signs of u − 320, v − 240), the thesis's:
#: A lower right, B lower right, C upper right
QUADRANT = {"A": (1, 1), "B": (1, 1), "C": (1, -1)}
#: the states each configuration visits: in A the operator tries again once back in S_A
#: (``operator_behind``) and S_O comes back, as in the thesis's Fig. 5.10
STATES = {"A": ["S_S", "S_A", "S_O", "S_A", "S_O", "S_A", "S_C"],
          "B": ["S_S", "S_A", "S_O", "S_A", "S_C"], "C": ["S_S", "S_A", "S_O", "S_A", "S_C"]}


def _run(path: Path, extra: list[str]) -> tuple[dict, dict]:
    sc = load_scenario(path, ["scenario.clock=lockstep", *extra])
    rec = run_inprocess(sc).slave.recorder
    cols = {k: rec.columns(k) for k in rec._rows}
    return vision_summary(cols)["vision"], cols["/vision"]


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in sorted(CONFIGS):
        path = SCEN / CONFIGS[name]
        on = _run(path, [])
        # without the rows: only as long as it takes the operator to bring the tool behind
        # (hidden 0.3-0.35 s after the first binding row of the run with them)
        t_first = float(on[1]["t"][np.argmax(on[1]["occlusion_active"])])
        off = _run(path, ["slave.options.occlusion=false", f"scenario.duration={t_first + 1.0:.2f}"])
        out[name] = (on, off)
    return out


def _s_o_episodes(vis: dict) -> list[np.ndarray]:
    """Indices of the ticks of each S_O episode, in order."""
    so = np.flatnonzero([s == "S_O" for s in vis["state"]])
    return np.split(so, np.flatnonzero(np.diff(so) > 1) + 1) if so.size else []


def _first_s_o(vis: dict) -> np.ndarray:
    """Indices of the ticks of the first S_O episode."""
    return _s_o_episodes(vis)[0]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_is_occlusion_free_and_reaches_the_goal(runs, name):
    (v, vis), _ = runs[name]
    assert v["occluded_frames"] == 0, name
    assert v["fov_violations"] == 0, name
    assert v["goal_reached"], name
    # an occlusion row bound, S_O moved the camera, back to the approach, the reach ended in S_C
    assert v["states_visited"] == STATES[name], name
    assert vis["occlusion_active"].any(), name


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_s_o_pushes_the_occluder_to_the_table_side_quadrant(runs, name):
    """The reference of S_O (its ``auto`` quadrant) is the table side's free quadrant all
    through the episode, and the occluder's centroid moves towards it (both image axes)."""
    (_, vis), _ = runs[name]
    idx = _first_s_o(vis)
    sign = np.array(QUADRANT[name])
    centre = np.array([320.0, 240.0])
    assert np.all(np.sign(vis["p_o_ref"][idx[1:]] - centre) == sign), name  # (row 0: chosen the tick before)
    move = vis["p_o"][idx[-1]] - vis["p_o"][idx[0]]
    assert np.all(sign * move > 10.0), (name, move)
    # the free quadrant: neither the tool's nor the goal's reference is in it
    for ref in ("p_t_ref", "p_g_ref"):
        assert not np.all(np.sign(vis[ref][0] - centre) == sign), (name, ref)


def test_a_second_try_in_a_brings_s_o_back_to_the_same_quadrant(runs):
    """Fig. 5.10: back in S_A "the user tries again to bring the TCP behind the object
    [...], the controller solves the occlusion risk by pushing the object in the same
    quadrant as before, and then enters the Conclusion phase". The second S_O starts
    within the operator's try (``operator_behind``), pushes the occluder further into the
    lower right (measured: +56 px right, +4 px down), and S_C follows."""
    (v, vis), _ = runs["A"]
    first, second = _s_o_episodes(vis)
    t0, t1 = (float(x) for x in load_scenario(SCEN / CONFIGS["A"], []).slave.options["operator_behind"][0])
    assert vis["t"][first[-1]] < t0 <= vis["t"][second[0]] < t1, (vis["t"][first[-1]], vis["t"][second[0]])
    sign = np.array(QUADRANT["A"])
    centre = np.array([320.0, 240.0])
    assert np.all(np.sign(vis["p_o_ref"][second] - centre) == sign)
    assert np.all(vis["p_o_ref"][second] == vis["p_o_ref"][first[-1]])   # the quadrant of the first episode
    move = sign * (vis["p_o"][second[-1]] - vis["p_o"][second[0]])
    assert move[0] > 10.0 and move[1] >= 0.0, move
    assert [tr[2] for tr in v["transitions"]][-1] == "S_C"


def test_the_closer_upside_down_camera_moves_the_occluder_faster(runs):
    """Fig. 5.12: "Since the camera is closer to the object, the movement is faster": the
    occluder's mean image speed over the first S_O (measured 28 px/s in A, 73 in B, 86 in C)."""
    speed = {}
    for name, ((_, vis), _) in runs.items():
        idx = _first_s_o(vis)
        dt = float(vis["t"][idx[-1]] - vis["t"][idx[0]])
        speed[name] = float(np.linalg.norm(vis["p_o"][idx[-1]] - vis["p_o"][idx[0]])) / dt
    assert speed["C"] > max(speed["A"], speed["B"]), speed


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_without_the_rows_gets_the_tool_hidden(runs, name):
    _, (v, _) = runs[name]
    assert v["occluded_frames"] > 0, name
    assert "S_O" not in v["states_visited"], name


def test_table_quadrant_follows_world_down_in_the_image():
    """The ``auto`` rule on a hand-made camera: looking along world x, upright (image down
    = world down) it picks the lower free quadrant, upside down the upper one, sideways the
    one on world down's side; looking straight down neither side is forced (the nearer)."""
    from teleop.slave.dual_arm import DualArmSlave

    s = DualArmSlave(load_scenario(SCEN / CONFIGS["A"], []))
    z = np.array([1.0, 0.0, 0.0])
    upright = np.column_stack([np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0]), z])
    flip = np.diag([-1.0, -1.0, 1.0])
    side = np.column_stack([np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]), z])   # world down = image right
    s._last = None
    for (t_ref, g_ref), cases in ((((528.0, 84.0), (208.0, 324.0)), ((upright, "br"), (upright @ flip, "tl"), (side, "br"))),
                                  (((112.0, 84.0), (432.0, 324.0)), ((upright, "bl"), (upright @ flip, "tr"), (side, "tr")))):
        s.p_t_ref, s.p_g_ref = np.array(t_ref), np.array(g_ref)
        for R, want in cases:
            assert s._table_quadrant({"R_c": R}) == want, (t_ref, want)
    down = np.column_stack([np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0])])
    from types import SimpleNamespace
    s._last = SimpleNamespace(p_o=np.array([600.0, 100.0]))
    assert s._table_quadrant({"R_c": down}) == "tr"
    # a later episode keeps the quadrant of the one before while the sides are not told
    # apart (world down's image under 0.1, or the two scores within 0.1), else it switches
    s.p_t_ref, s.p_g_ref = np.array([528.0, 84.0]), np.array([208.0, 324.0])     # free: tl, br

    def cam(dx, dy):
        """A camera whose world down has the image-plane components (dx, dy): R_cᵀ (0, 0, −1)."""
        r3 = -np.array([dx, dy, -np.sqrt(1.0 - dx * dx - dy * dy)])
        r1 = np.cross(r3, [0.0, 1.0, 0.0])
        r1 /= np.linalg.norm(r1)
        return {"R_c": np.array([r1, np.cross(r3, r1), r3])}

    s._o_quadrant_prev = "tl"
    assert s._table_quadrant(cam(0.06, 0.05)) == "tl"      # nearly straight down
    assert s._table_quadrant(cam(0.30, -0.27)) == "tl"     # scores +-0.03
    assert s._table_quadrant(cam(0.30, 0.25)) == "br"      # clearly the lower right
    s._o_quadrant_prev = None
    assert s._table_quadrant(cam(0.30, -0.27)) == "br"     # first episode: the larger score


def test_config_b_with_the_daqp_servo_solver_takes_the_same_course(runs):
    """``solver = "daqp"`` (DAQP's active-set solver called directly, not the golden logs'
    PIQP): the same states, no occluded frame, the goal at the same time (measured: the
    same to the millisecond, the closest distance to the goal within 1e-7 m)."""
    (v_p, vis_p), _ = runs["B"]
    v, vis = _run(SCEN / CONFIGS["B"], ['slave.options.solver="daqp"'])
    assert v["states_visited"] == STATES["B"]
    assert v["occluded_frames"] == 0 and v["fov_violations"] == 0 and v["goal_reached"]
    assert abs(v["time_to_goal_s"] - v_p["time_to_goal_s"]) <= 0.02
    assert abs(v["min_goal_distance_m"] - v_p["min_goal_distance_m"]) <= 1e-4
    assert not np.array_equal(vis["goal_distance"], vis_p["goal_distance"])  # another solver did run: other bits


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
    ('slave.options.occluder_quadrant="up"', "slave.options.occluder_quadrant"),
    ("slave.options.operator_behind=[[2.0,1.0]]", "slave.options.operator_behind"),
    ("slave.options.operator_behind=[[1.0,3.0],[2.0,4.0]]", "slave.options.operator_behind"),
    ("slave.options.operator_behind=[1.0,2.0]", "slave.options.operator_behind[0]"),
    ('slave.options.solver="cplex"', "slave.options.solver"),
])
def test_bad_new_options_name_their_key(override, key):
    from teleop.common.errors import ConfigError
    from teleop.slave.dual_arm import DualArmSlave

    with pytest.raises(ConfigError) as e:
        DualArmSlave(load_scenario(SCEN / "sec5_5_config_b.toml", [override]))
    assert e.value.key == key


def test_operator_behind_needs_the_image_operator():
    from teleop.common.errors import ConfigError
    from teleop.slave.dual_arm import DualArmSlave

    with pytest.raises(ConfigError) as e:
        DualArmSlave(load_scenario(SCEN / CONFIGS["A"], ['slave.options.operator="script"']))
    assert e.value.key == "slave.options.operator_behind" and "image" in str(e.value)
