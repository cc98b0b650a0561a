"""The dual-arm slave's ``render`` vision mode: MuJoCo offscreen images (EGL) at 20 Hz,
colour segmentation and solvePnP of the goal and the occluder. Each check runs in a
fresh interpreter so that the station picks the GL backend before MuJoCo is imported."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCEN = "deploy/scenarios/sec5_5_occlusion.toml"

NOMINAL = f"""
import json, os
import numpy as np
from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess
from teleop.summary import vision_summary
sc = load_scenario("{SCEN}", ["scenario.clock=lockstep", "scenario.duration=13.5", 'slave.options.camera.mode="render"'])
run = run_inprocess(sc)
rec = run.slave.recorder
cols = {{k: rec.columns(k) for k in rec._rows}}
v = vision_summary(cols)["vision"]
vis = cols["/vision"]
t = vis["t"]
rate_rest = [float(vis["rate_bound"][t < 3.2].max()), float(vis["rate_bound"].min())]
rate_slide = float(np.median(vis["rate_bound"][(t >= 3.5) & (t < 5.2)]))
print(json.dumps({{"gl": os.environ.get("MUJOCO_GL", ""), "rate_rest": rate_rest, "rate_slide": rate_slide, "occluded": v["occluded_frames"], "fov": v["fov_violations"],
                  "states": v["states_visited"], "reached": v["goal_reached"], "t_end": float(vis["t"][-1]),
                  "frames": int(vis["frame"].max()) + 1, "age_max": float(vis["vision_age_s"].max()),
                  "age_min": float(vis["vision_age_s"].min()),
                  "occluder_seen": int(vis["occluder_seen"].sum()), "goal_missed": int((~vis["goal_seen"]).sum()),
                  "not_ok": int(sum(1 for s in vis["status"] if s != "ok"))}}))
"""

#: PnP from a prior 1.5 cm off: the goal where the scenario puts it, the occluder moved
#: into view (its top 0.2 m from the camera)
DEPTHS = f"""
import json, numpy as np
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave
from teleop.common.vision.pnp import GOAL_HUE, OCCLUDER_HUE, BoxTracker
import cv2
s = DualArmSlave(load_scenario("{SCEN}", ['slave.options.camera.mode="render"']))
sc = s.scene
k = sc.kinematics(sc.q)
R, o = k["R_c"], k["o_c"]
ray = R @ np.array([(200 - 320) / 500, (300 - 240) / 500, 1.0])
c_occ = o + ray * (0.14 - o[2]) / ray[2]
sc.move_occluder(c_occ)
hsv = cv2.cvtColor(sc.render(), cv2.COLOR_RGB2HSV)
out = {{}}
for name, box, c, hue in (("goal", s.goal, np.array(s.goal.center), GOAL_HUE), ("occluder", s.occluder, c_occ, OCCLUDER_HUE)):
    tr = BoxTracker(s.cam, np.array(box.size), hue, c + np.array([0.01, -0.01, 0.005]))
    prior = np.abs(tr.depths(R, o) - (box.vertices(c) - o) @ R[:, 2]).max()
    seen = tr.update(hsv, R, o)
    true = (box.vertices(c) - o) @ R[:, 2]
    out[name] = {{"seen": seen, "rel_err": float((np.abs(tr.depths(R, o) - true) / true).max()), "prior_err": float(prior),
                  "z": true.tolist()}}
# lost: a prior 8 cm off (the matching fails) is found again by the overlap hypotheses
from teleop.common.vision.pnp import estimate_pose, segment
tr = BoxTracker(s.cam, np.array(s.occluder.size), OCCLUDER_HUE, c_occ + np.array([0.06, -0.05, 0.0]))
sg = segment(hsv, OCCLUDER_HUE)
direct = estimate_pose(s.cam, tr.box, sg[0], R.T, R.T @ (tr.c_w - o), cut=sg[1])
seen = tr.update(hsv, R, o)
true = (s.occluder.vertices(c_occ) - o) @ R[:, 2]
out["lost"] = {{"seen": seen, "rel_err": float((np.abs(tr.depths(R, o) - true) / true).max()),
               "c_err": float(np.linalg.norm(tr.c_w - c_occ)), "direct_failed": direct is None}}
print(json.dumps(out))
"""


#: a frame of a real-time moving-occluder run: the occluder entering across the image's
#: corner (a blob of ~5000 px with one corner of its own), the tracker holding the pose it
#: had when the box left the view (4 cm off)
ONE_CORNER = f"""
import json, numpy as np, cv2
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave
from teleop.common.vision.pnp import OCCLUDER_HUE, ONE_CORNER_MIN_AREA, BoxTracker, estimate_pose, reacquire, segment
s = DualArmSlave(load_scenario("deploy/scenarios/sec5_5_moving_occluder.toml", ['slave.options.camera.mode="render"']))
sc = s.scene
q = np.array([-0.061912, -1.714544, 1.293873, -1.968469, 0.496051, 1.528451, 1.674754,
              -0.120918, 0.326523, -0.12012, -1.928271, -0.017265, 2.350485, 0.785398])
sc.plant.data.qpos[:] = q
c_true = np.array([0.41995, 0.2233, 0.14])
sc.move_occluder(c_true)
k = sc.kinematics(q)
R, o = k["R_c"], k["o_c"]
hsv = cv2.cvtColor(sc.render(), cv2.COLOR_RGB2HSV)
held = np.array([0.405513, 0.261218, 0.123198])
blob = []
corners, cut = segment(hsv, OCCLUDER_HUE, mask_out=blob)
tr = BoxTracker(s.cam, np.array(s.occluder.size), OCCLUDER_HUE, held)
direct = estimate_pose(s.cam, tr.box, corners, R.T, R.T @ (held - o), cut=cut)
seen = tr.update(hsv, R, o)
coarse = tr.coarse

def mask(vertices):
    m = np.zeros(hsv.shape[:2], np.uint8)
    P = (vertices - o) @ R
    cv2.fillConvexPoly(m, cv2.convexHull(np.clip(s.cam.project(P), -1e4, 1e4).astype(np.int32)), 255)
    return m > 0

est, true = mask(tr.vertices()), mask(s.occluder.vertices(c_true))
iou = float((est & true).sum() / (est | true).sum())
held_iou = float((mask(s.occluder.vertices(held)) & true).sum() / (mask(s.occluder.vertices(held)) | true).sum())
sliver = blob[0].copy()
ys, xs = np.nonzero(sliver)
keep = np.argsort(ys)[: int(ONE_CORNER_MIN_AREA) - 100]      # the blob's top rows only, under the minimum
sliver[:] = 0
sliver[ys[keep], xs[keep]] = 255
small = reacquire(s.cam, tr.box, corners, sliver, R.T, t_co=R.T @ (held - o))
moved = bool(np.linalg.norm(tr.c_w - held) > 0.01)
# the box then out of view: it is held at the last full estimate (here the prior), not the coarse pose
sc.move_occluder(c_true + np.array([0.0, 1.0, 0.0]))
lost = not tr.update(cv2.cvtColor(sc.render(), cv2.COLOR_RGB2HSV), R, o)
print(json.dumps({{"n_corners": int(len(corners)), "cut": bool(cut), "area": float((blob[0] > 0).sum()),
                  "direct_failed": direct is None, "seen": bool(seen), "coarse": bool(coarse),
                  "iou": iou, "held_iou": held_iou, "small_none": small is None, "moved": moved, "lost": lost,
                  "held_again": bool(np.array_equal(tr.c_w, held))}}))
"""


#: the worker busy at frame instants: each tick at (or after) an instant hands over a snapshot
#: only once the worker is free; a capture late past the next instant skips that one
DEFER = f"""
import json, numpy as np
from teleop.channel.schemes.base import SlaveReference
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave
z = np.zeros(3)
ref = SlaveReference(z, z, z, z)
s = DualArmSlave(load_scenario("{SCEN}", ['slave.options.camera.mode="render"', "slave.options.camera.worker=true"]))
dt = s.dt
log = []
def tick(t, wait=False):
    if wait:
        assert s.worker.wait_idle(60.0)
    s.step(t, dt, ref, 0.0)
    log.append([t, s._slot, s.frames_skipped, s.worker.deferred])
tick(0.0)                     # frame 0 handed over
tick(0.052)                   # instant 1, one tick later: the worker still on frame 0 (render + PnP,
                              # ~15 ms with a software GL, against a ~2 ms tick): deferred
busy_at_1 = s.worker.deferred
tick(0.056, wait=True)        # free: frame 1 captured now, late
tick(0.100)                   # instant 2: busy again
tick(0.168, wait=True)        # captured past instant 3: instant 3 skipped, the next is 4
assert s.worker.wait_idle(60.0)
s._use_latest()
out = {{"log": log, "busy_at_1": busy_at_1, "frame": s.frame, "frame_t": s.frame_t, "done": s.worker.done}}
s.close()
print(json.dumps(out))
"""


def _run(script: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_pnp_depths_match_the_true_depths():
    """Tolerance: 2.5 % of the true depth (silhouette corners are whole pixels: at 0.47 m
    the 6 cm goal spans ~65 px, one pixel ~1.5 % of its depth)."""
    r = _run(DEPTHS)
    for name in ("goal", "occluder"):
        assert r[name]["seen"], name
        assert r[name]["rel_err"] < 0.025, (name, r[name])
        assert r[name]["prior_err"] >= 0.005           # the estimate moved from the prior
    assert min(r["occluder"]["z"]) < 0.25 < max(r["goal"]["z"])    # two depth ranges
    assert r["lost"]["direct_failed"]                  # the nearest-corner matching alone loses it
    assert r["lost"]["seen"] and r["lost"]["rel_err"] < 0.025 and r["lost"]["c_err"] < 0.01, r["lost"]


def test_a_box_entering_across_the_image_corner_is_found_from_one_corner():
    """The blob is thousands of pixels but has one corner of its own (the rest lie on the
    border): the held pose's matching fails, two-corner hypotheses cannot be made, and the
    box stayed unmeasured until most of it was in view (real-time moving occluder: found
    3 frames later than in lockstep, the tool then hidden). reacquire places each model
    corner on the one measured at depths about the held one and keeps the best overlap
    (scored on polygons: the blob's hull and each silhouette clipped to the image)."""
    r = _run(ONE_CORNER)
    assert r["n_corners"] == 1 and r["cut"] and r["area"] > 4000, r
    assert r["direct_failed"], r
    assert r["seen"] and r["coarse"], r
    assert r["iou"] > 0.8 > r["held_iou"] + 0.2, r     # the estimate's silhouette is the box's, the held one is not
    assert r["small_none"], r                           # a sliver under ONE_CORNER_MIN_AREA: left unmeasured
    # the next frame is matched from the coarse pose; a box lost after it is held at the last
    # full estimate (a coarse pose held out of view is off along the view by centimetres)
    assert r["moved"] and r["lost"] and r["held_again"], r


def test_nominal_reach_in_render_mode_is_occlusion_free():
    r = _run(NOMINAL)
    assert r["gl"] == "egl"
    assert r["occluded"] == 0 and r["fov"] == 0
    assert r["states"] == ["S_S", "S_A", "S_O", "S_A", "S_C"] and r["reached"]
    # rate_source = "estimate": the resting occluder's filtered speed stays under the gate
    # 3 σ_v (47 px/s), so ρ_v is rate_noise + ε/T = 20 + 80 px/s throughout
    assert r["rate_rest"] == [100.0, 100.0] and r["rate_slide"] == 100.0
    # 20 Hz: one frame per 50 ms, the controller between frames on a measurement <= 52 ms old
    assert abs(r["frames"] - r["t_end"] / 0.05) <= 1
    # (logged after the tick: the frame is one period, 4 ms, old at its own record)
    assert r["age_min"] < 0.0041 and 0.048 <= r["age_max"] <= 0.0521
    # the occluder is measured once in view (it starts out of the image)
    assert r["occluder_seen"] > 1000 and r["goal_missed"] < 50
    # the clearance rows on, from the PnP estimate (grown by its error bound): every QP solved as it is
    assert r["not_ok"] == 0


WORKER = f"""
import json, numpy as np
from teleop.channel.schemes.base import SlaveReference
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave
z = np.zeros(3)
ref = SlaveReference(z, z, z, z)
out = {{}}
for worker in (False, True):
    s = DualArmSlave(load_scenario("{SCEN}", ['slave.options.camera.mode="render"',
                                              f"slave.options.camera.worker={{'true' if worker else 'false'}}"]))
    s.step(0.0, s.dt, ref, 0.0)
    rec0 = s.extra_records()[0][1]
    if worker:
        assert s.worker.wait_idle(60.0)
        s._use_latest()
    out[str(worker)] = {{"boxes": [b.tolist() for b in s._boxes], "seen": list(s._seen), "frame": s.frame,
                        "frame0": rec0["frame"], "has_worker": s.worker is not None}}
    s.close()
print(json.dumps(out))
"""


def test_vision_worker_measures_what_the_synchronous_frame_does():
    """Real time puts render + segmentation + PnP in a worker process (``camera.worker``):
    its measurement of a plant snapshot is the synchronous frame's, and the tick that
    hands the snapshot over goes on with the measurement before (frame -1: the priors)."""
    out = _run(WORKER)
    sync, asyn = out["False"], out["True"]
    assert not sync["has_worker"] and asyn["has_worker"]
    assert sync["frame0"] == 0 and asyn["frame0"] == -1
    assert asyn["frame"] == 0 and asyn["seen"] == sync["seen"] and sync["seen"][0]   # the goal (the occluder may be out of view)
    np.testing.assert_allclose(np.array(asyn["boxes"]), np.array(sync["boxes"]), atol=1e-9)


def test_a_busy_worker_defers_the_frame_to_its_first_free_tick():
    """Real time: a frame instant that finds the vision worker busy is not dropped (that aged
    the measurement a whole period): the first tick that finds it free hands over its own
    snapshot, and the next instant is the first after that capture."""
    r = _run(DEFER)
    log = {round(t, 3): (slot, skipped, deferred) for t, slot, skipped, deferred in r["log"]}
    assert log[0.0][0] == 1
    assert r["busy_at_1"] >= 1 and log[0.052][0] == 1            # deferred, not skipped
    assert log[0.056][0] == 2 and log[0.056][1] == 0              # captured at 0.056 s
    assert log[0.1][0] == 2 and log[0.168][0] == 4 and log[0.168][1] == 1   # instant 3 passed: skipped
    assert r["frame"] == 2 and abs(r["frame_t"] - 0.168) < 1e-12 and r["done"] == 3, r


def test_moving_occluder_in_render_mode_with_the_derived_robust_bounds():
    """Fig. 5.9 measured from the images, the shipped scenario as it is: the occluder enters
    cut by the image border (PnP a few px off) and is seen every 50 ms; the render mode
    derives the robust rows' bounds (5.19) from its measurement model (ρ_v = ρ_v,0
    + detector_error / T, ρ_p = feature_noise + detector_error + ρ_v,0 · age, ρ_v,0 =
    rate_noise + the gated, held speed estimate) and it never hides the tool."""
    script = NOMINAL.replace(SCEN, "deploy/scenarios/sec5_5_moving_occluder.toml").replace(
        'print(json.dumps({', 'print(json.dumps({"rate": [float(vis["rate_bound"].min()), float(vis["rate_bound"].max())], '
        '"so_entries": sum(1 for tr in v["transitions"] if tr[2] == "S_O"), "transitions": v["transitions"], '
        '"noise": [float(vis["noise_bound"].min()), float(vis["noise_bound"].max())], ')
    assert "rate_noise" not in script and "moving_occluder" in script
    r = _run(script)
    # ρ_v: 20 px/s + 4 px / 50 ms, plus (rate_source = "estimate") the occluder's filtered
    # image speed where it exceeds 3 σ_v (47 px/s), held with a 1 s decay: none at rest
    # before the slide, ~120 px/s (true ~130) while it slides (3.2-5.2 s)
    assert r["rate"][0] == 100.0 and r["rate_rest"] == [100.0, 100.0]
    assert 190.0 < r["rate_slide"] < 260.0 and r["rate"][1] < 300.0, r
    # ρ_p: 2 px + 4 px + ρ_v,0 x the age (<= 52 ms in lockstep)
    assert 6.0 <= r["noise"][0] < 6.3 and 6.9 <= r["noise"][1] <= 6.0 + (r["rate"][1] - 80.0) * 0.0521 + 1e-9
    assert r["occluded"] == 0 and r["fov"] == 0
    assert r["not_ok"] == 0                    # the clearance rows on, from the estimate
    assert r["states"][:3] == ["S_S", "S_A", "S_O"] and r["states"][-1] == "S_C" and r["reached"]
    # S_O is left only when the next state's own rows would not bind, now and one exit dwell
    # ahead (DualArmSlave._exit_probe), not while the occluder, its velocity filtered from the PnP poses (track.AlphaBeta), closes
    # in faster than ρ_v, and S_A then regulates to the view S_O left (DualArmSlave._retake):
    # one S_O episode, through the slide (3.2-5.2 s), as the thesis shows (11 entries without
    # the first check, 4 without the other two and the image operator)
    assert r["so_entries"] == 1, r["transitions"]
    exits = [tr[0] for tr in r["transitions"] if tr[1] == "S_O"]
    assert exits and exits[0] > 5.2, r["transitions"]


def test_detector_error_is_validated():
    """A negative ``detector_error`` is a ConfigError naming the key, before anything starts."""
    r = _run('''
import json
from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave
try:
    DualArmSlave(load_scenario("deploy/scenarios/sec5_5_moving_occluder.toml", ["slave.options.detector_error=-1"]))
    print(json.dumps({"key": None}))
except ConfigError as e:
    print(json.dumps({"key": e.key}))
''')
    assert r["key"] == "slave.options.detector_error"
