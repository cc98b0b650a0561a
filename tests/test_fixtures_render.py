"""The ``render`` camera mode: MuJoCo offscreen images (EGL), OpenCV square detection at 20 Hz,
the image band kept with the detector's noise. Runs in a fresh interpreter so that the
station picks the GL backend before MuJoCo is imported."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
SCRIPT = r"""
import json, numpy as np
from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess
TRACK = "deploy/scenarios/sec2_5_2_tracking.toml"
WP = "[[0,0,0,0],[0.3,0,0,0],[2.8,0,0.09,0],[3.3,0,0.09,0]]"
sc = load_scenario(TRACK, ["scenario.clock=lockstep", "scenario.duration=3.3", f"master.operator.waypoints={WP}",
                           'slave.options.camera.mode="render"'])
run = run_inprocess(sc)
import os
st = run.slave.station
cam = st.camera
# detector against the projection at a few poses along the run
from teleop.common.vision.detect import detect_square
errs = []
pos = run.slave.recorder.columns("/position")
for i in range(0, len(pos["t"]), 200):
    kin = st.robot.compute(pos["q"][i], np.zeros(7))
    p, _ = cam.project(kin)
    d = detect_square(cam.renderer.render(kin), p)
    errs.append(float(np.abs(d - p).max()) if d is not None else 1e9)
fov = run.slave.recorder.columns("/fixture/fov")
p = fov["value"].reshape(-1, 4, 2)
print(json.dumps({"gl": os.environ.get("MUJOCO_GL", ""), "detect_err": errs, "frames": len(pos["t"]),
                  "u": [float(p[..., 0].min()), float(p[..., 0].max())], "v": [float(p[..., 1].min()), float(p[..., 1].max())],
                  "violation": float(fov["violation"].max()), "active_s": float(fov["active"].sum() / 250)}))
"""


def test_render_mode_keeps_the_band_with_detection_noise() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["gl"] == "egl"  # chosen by the station on a headless machine
    # the detector is a real, noisy measurement (pixel edges, sub-pixel refinement), within 2 px
    assert max(r["detect_err"]) < 2.0 and max(r["detect_err"]) > 0.05
    # the operator drove the object to the band's edge; the band held it (true features)
    assert r["v"][1] > 370.0 and r["v"][1] <= 384.0 and r["u"][0] >= 32.0
    assert r["violation"] == 0.0 and r["active_s"] > 0.5
