"""The chapter-5 dual-arm slave in lockstep: the occlusion rows keep the tool and the goal
visible (judged by mj_ray in the MuJoCo scene); without them the tool gets hidden."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import pytest

from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess
from teleop.summary import vision_summary

SCEN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec5_5_occlusion.toml"
MOVING = SCEN.with_name("sec5_5_moving_occluder.toml")
#: long enough for the operator to bring the tool behind the occluder (hidden at ~5.2 s
#: without the constraint)
DURATION = "6.0"


def _run(extra, path=SCEN, duration=DURATION):
    sc = load_scenario(path, ["scenario.clock=lockstep", f"scenario.duration={duration}", *extra])
    run = run_inprocess(sc)
    rec = run.slave.recorder
    cols = {k: rec.columns(k) for k in rec._rows}
    return vision_summary(cols)["vision"], cols


@pytest.fixture(scope="module")
def runs():
    # the nominal reach to the goal (reached at ~12.4 s); without the rows only until the tool is hidden
    return {"on": _run([], duration="13.5"), "off": _run(["slave.options.occlusion=false"])}


def test_nominal_reach_is_occlusion_free_and_reaches_the_goal(runs):
    v, cols = runs["on"]
    assert v["occluded_frames"] == 0
    assert v["fov_violations"] == 0
    # setup, approach, the occlusion state when a row binds, back to approach, conclusion
    assert v["states_visited"] == ["S_S", "S_A", "S_O", "S_A", "S_C"]
    assert cols["/vision"]["occlusion_active"].any()
    assert v["goal_reached"] and v["time_to_goal_s"] > v["transitions"][-1][0]
    assert v["min_goal_distance_m"] < 0.02
    # the camera zoomed in: the goal's area reached the S_C threshold of Table 5.1
    assert cols["/vision"]["a_g"].max() >= 14025.0


def test_without_the_occlusion_rows_the_tool_gets_hidden(runs):
    v, cols = runs["off"]
    assert v["occluded_frames"] > 50
    assert "S_O" not in v["states_visited"]
    # the two runs share the path up to the first binding occlusion row
    on = runs["on"][1]["/vision"]
    t_first = on["t"][on["occlusion_active"].argmax()]
    same = cols["/vision"]["t"] < t_first - 0.01
    assert same.sum() > 500
    # (inactive rows move the interior-point solution by solver tolerance only)
    n = int(same.sum())
    assert abs(cols["/vision"]["p_t"][:n] - on["p_t"][:n]).max() < 0.05


def test_moving_occluder_is_pushed_away_from_the_tool():
    """Fig. 5.9: the occluder slides into the tool's line of sight (3.2-5.2 s, unknown to
    the controller); the robust rows (rate_noise) and S_O keep the tool in view."""
    on, cols = _run([], MOVING, "13.5")            # the goal at ~13.0 s
    off, _ = _run(["slave.options.occlusion=false"], MOVING, "5.0")
    assert off["occluded_frames"] > 50          # the motion would hide the tool ...
    assert on["occluded_frames"] == 0           # ... the camera moves it away instead
    assert on["fov_violations"] == 0
    assert on["states_visited"][:3] == ["S_S", "S_A", "S_O"]
    # ... and the reach resumes as in the nominal run
    assert on["states_visited"][-1] == "S_C" and on["goal_reached"]
    # one S_O episode, through the slide (3.2-5.2 s), as the thesis shows: S_O is not left
    # while the occluder closes in on the tool faster than the rows' rate bound ρ_v
    # (FsmInputs.occluder_closing), nor where the next state's rows would bind one exit dwell
    # ahead (DualArmSlave._exit_probe), and S_A regulates to the view S_O left
    # (DualArmSlave._retake) (6 entries with none of the three)
    entries = [tr for tr in on["transitions"] if tr[2] == "S_O"]
    assert len(entries) == 1, on["transitions"]
    first_exit = next(tr[0] for tr in on["transitions"] if tr[1] == "S_O")
    assert entries[0][0] < 3.6 and first_exit > 5.2, on["transitions"]


@pytest.mark.parametrize("override, key", [
    ("slave.options.bogus=1", "slave.options.bogus"),
    ("slave.options.q0=[0,0,0]", "slave.options.q0"),
    ("slave.options.occluder.size=[0.1,0,0.1]", "slave.options.occluder.size"),
    ("slave.options.camera.mode=\"photo\"", "slave.options.camera.mode"),
    ("slave.options.occlusion=3", "slave.options.occlusion"),
    ("slave.options.rate_source=\"guess\"", "slave.options.rate_source"),
    ("slave.options.rate_gate=-1", "slave.options.rate_gate"),
    ("slave.options.rate_hold=-0.5", "slave.options.rate_hold"),
])
def test_bad_options_name_their_key(override, key):
    from teleop.slave.dual_arm import DualArmSlave

    with pytest.raises(ConfigError) as e:
        DualArmSlave(load_scenario(SCEN, [override]))
    assert e.value.key == key


def test_plot_writes_fig_5_8_and_camera_frames(tmp_path):
    from PIL import Image

    from teleop.plot import _plot

    sc = load_scenario(SCEN, ["scenario.clock=lockstep", "scenario.duration=2.0"])
    run_inprocess(sc, log_dir=tmp_path)
    written = _plot([tmp_path / "master.mcap", tmp_path / "slave.mcap"], tmp_path / "plot.png")
    names = {p.name for p in written}
    assert {"plot.png", "plot_vision.png", "camera.gif"} <= names
    frames = sorted((tmp_path / "plot_frames").glob("frame_*.png"))
    assert len(frames) == 8                                # every 0.25 s, 0 ... 1.75 s
    img = Image.open(frames[7])
    assert img.size == (640, 480)
    # the tool point (in view from ~1.4 s) is drawn in blue where the log says it is
    from teleop.common.runtime.mcaplog import read_arrays

    v = read_arrays(tmp_path / "slave.mcap")["/vision"]
    x, y = np.round(v["p_t"][int(np.searchsorted(v["t"], 1.75))]).astype(int)
    assert 0 <= x < 640 and 0 <= y < 480
    r, g, b = img.getpixel((int(x), int(y)))
    assert b > 150 and r < 100


def test_camera_roll_rotates_the_image():
    """``camera_roll`` mounts the camera about its optical axis: 180 deg turns the image
    about its centre (Fig. 5.12's upside-down camera)."""
    from teleop.slave.dual_arm import DualArmSlave

    def tool_pixel(roll):
        s = DualArmSlave(load_scenario(SCEN, [f"slave.options.camera_roll={roll}"]))
        k = s.scene.kinematics(s.scene.q)
        return s.cam.project((s.goal.vertices() - k["o_c"]) @ k["R_c"]), s.p_t_ref

    p0, ref0 = tool_pixel(0.0)
    p1, ref1 = tool_pixel(180.0)
    np.testing.assert_allclose(p1, np.array([640.0, 480.0]) - p0, atol=1e-6)
    np.testing.assert_allclose(ref1, np.array([640.0, 480.0]) - ref0, atol=1e-9)
