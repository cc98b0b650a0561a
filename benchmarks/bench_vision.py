"""Chapter 5 timings: the dual-arm controller step (14 joints, all constraints: FoV,
joint limits, robust occlusion rows, one QP) and the station tick, over the nominal
lockstep run of ``sec5_5_occlusion.toml``. Prints p50/p99 [ms] against the issue's
targets (controller p99 < 2 ms; a vision step < 50 ms for 20 Hz). The ``geometric``
vision mode projects known models inside the controller step; a second run in the
``render`` mode times the vision step of each 20 Hz frame (MuJoCo offscreen render,
then HSV segmentation + solvePnP of the goal and the occluder) and the ticks again.
Last, the render mode in real time: ticks paced at 250 Hz on the wall clock, the vision
in its worker process (``camera.worker``, the default on the real-time clock) against the
same paced run with the vision on the control thread: the controller tick p50/p99, the
ticks over the 4 ms period, frames done / skipped / deferred and the age of the measurement used.

The controller-step run is repeated per ``--solvers`` entry (default ``piqp,daqp``: the
servo QP on PIQP, the default, and on DAQP's active-set solver), side by side.

    .venv/bin/python benchmarks/bench_vision.py [--duration 8] [--solvers piqp,daqp]   # EGL is chosen when headless
"""

from __future__ import annotations

from teleop.common.stations.arm_view import prepare_offscreen_gl

prepare_offscreen_gl(True)  # before MuJoCo loads

import argparse  # noqa: E402
import time
from pathlib import Path

import numpy as np

from teleop.channel.schemes.base import SlaveReference
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.dual_arm import DualArmSlave

SCEN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec5_5_occlusion.toml"


def _pct(v: list[float] | np.ndarray) -> str:
    v = np.asarray(v) * 1e3
    return f"p50 {np.percentile(v, 50):.2f} ms, p99 {np.percentile(v, 99):.2f} ms"


def _drive(s: DualArmSlave, wp: np.ndarray, duration: float) -> list[float]:
    tick = []
    for k in range(int(round(duration / s.dt))):
        t = k * s.dt
        xm = np.array([np.interp(t, wp[:, 0], wp[:, i]) for i in (1, 2, 3)])
        t0 = time.perf_counter()
        s.step(t, s.dt, SlaveReference(xm, np.zeros(3), np.zeros(3), np.zeros(3)), 0.0)
        tick.append(time.perf_counter() - t0)
    return tick


def bench_render(duration: float) -> None:
    import cv2

    sc = load_scenario(SCEN, ["scenario.clock=lockstep", 'slave.options.camera.mode="render"'])
    s = DualArmSlave(sc)
    render, frame = [], []
    scene_render = s.scene.render

    def timed_render():
        t0 = time.perf_counter()
        img = scene_render()
        render.append(time.perf_counter() - t0)
        return img

    s.scene.render = timed_render  # type: ignore[method-assign]
    cam_frame = s.camera_frame

    def timed_frame(t):
        t0 = time.perf_counter()
        out = cam_frame(t)
        frame.append(time.perf_counter() - t0)
        return out

    s.camera_frame = timed_frame  # type: ignore[method-assign]
    tick = _drive(s, np.array(sc.master.operator.waypoints), duration)
    fr = np.array(frame[1:])  # the first frame opens the GL context
    det = fr - np.array(render[1:])
    p99 = np.percentile(fr, 99) * 1e3
    print(f"vision step (render mode: render + segmentation + PnP, {fr.size} frames at 20 Hz, "
          f"OpenCV {cv2.__version__}, MUJOCO_GL={__import__('os').environ.get('MUJOCO_GL', '') or 'default'}): "
          f"{_pct(fr)} (target < 50 ms: {'met' if p99 < 50 else 'NOT met'})")
    print(f"  offscreen render 640x480: {_pct(render[1:])}; segmentation + solvePnP (both boxes): {_pct(det)}")
    print(f"  first frame (GL context): {frame[0] * 1e3:.1f} ms")
    print(f"station tick in render mode: {_pct(tick)} (a frame tick every 12.5 ticks)")


def bench_realtime(duration: float, worker: bool) -> None:
    sc = load_scenario(SCEN, ["scenario.clock=realtime", 'slave.options.camera.mode="render"',
                              f"slave.options.camera.worker={'true' if worker else 'false'}"])
    s = DualArmSlave(sc)
    wp = np.array(sc.master.operator.waypoints)
    tick, age = [], []
    n = int(round(duration / s.dt))
    start = time.perf_counter() + 0.2
    late = 0
    for k in range(n):
        deadline = start + k * s.dt
        now = time.perf_counter()
        if now < deadline:
            time.sleep(deadline - now)
        elif now > deadline + s.dt:
            late += 1
        t = k * s.dt
        xm = np.array([np.interp(t, wp[:, 0], wp[:, i]) for i in (1, 2, 3)])
        t0 = time.perf_counter()
        s.step(t, s.dt, SlaveReference(xm, np.zeros(3), np.zeros(3), np.zeros(3)), 0.0)
        tick.append(time.perf_counter() - t0)
        age.append(s.extra_records()[0][1]["vision_age_s"])
    tk = np.array(tick[250:])  # after the first second (GL context, first frames)
    over = int((tk > s.dt).sum())
    where = "worker process" if worker else "control thread"
    extra = (f", frames done {s.worker.done}, skipped {s.frames_skipped}, ticks deferred (worker busy) "
             f"{s.worker.deferred}" if s.worker is not None
             else f", frames {s.frame + 1}")
    print(f"real time, render mode, vision on the {where}: controller tick {_pct(tk)}, {over} of {tk.size} ticks "
          f"over the {s.dt * 1e3:.0f} ms period, {late} started a period late{extra}; "
          f"vision_age_s p50 {np.percentile(age, 50) * 1e3:.0f} ms, max {max(age) * 1e3:.0f} ms")
    s.close()


def bench_controller(duration: float, solver: str) -> None:
    """The controller step per state and the station tick, geometric mode, lockstep."""
    sc = load_scenario(SCEN, ["scenario.clock=lockstep", f'slave.options.solver="{solver}"'])
    s = DualArmSlave(sc)
    wp = np.array(sc.master.operator.waypoints)
    servo_step = s.servo.step
    ctl: dict[str, list[float]] = {}

    def timed(state, x):
        t0 = time.perf_counter()
        out = servo_step(state, x)
        ctl.setdefault(state, []).append(time.perf_counter() - t0)
        return out

    s.servo.step = timed  # type: ignore[method-assign]
    tick = []
    n = int(round(duration / s.dt))
    for k in range(n):
        t = k * s.dt
        xm = np.array([np.interp(t, wp[:, 0], wp[:, i]) for i in (1, 2, 3)])
        t0 = time.perf_counter()
        s.step(t, s.dt, SlaveReference(xm, np.zeros(3), np.zeros(3), np.zeros(3)), 0.0)
        tick.append(time.perf_counter() - t0)
    allc = np.concatenate([np.array(v) for v in ctl.values()]) * 1e3
    print(f"controller step (features + QP, 14 DoF, servo QP solver {solver!r}), {allc.size} ticks: p50 "
          f"{np.percentile(allc, 50):.2f} ms, p99 {np.percentile(allc, 99):.2f} ms "
          f"(target p99 < 2 ms: {'met' if np.percentile(allc, 99) < 2 else 'NOT met'})")
    for st, v in ctl.items():
        v = np.array(v) * 1e3
        print(f"  in {st}: {v.size} ticks, p50 {np.percentile(v, 50):.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    tk = np.array(tick) * 1e3
    print(f"station tick (controller + plant + mj_ray judge + logs): p50 {np.percentile(tk, 50):.2f} ms, "
          f"p99 {np.percentile(tk, 99):.2f} ms (period {s.dt * 1e3:.0f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--realtime-only", action="store_true", help="only the real-time render-mode runs")
    ap.add_argument("--solvers", default="piqp,daqp",
                    help="servo QP solvers (slave.options.solver) of the controller-step runs, side by side")
    a = ap.parse_args()
    if a.realtime_only:
        bench_realtime(a.duration, worker=True)
        bench_realtime(a.duration, worker=False)
        return
    for solver in [x for x in a.solvers.split(",") if x]:
        bench_controller(a.duration, solver)
    bench_render(a.duration)
    bench_realtime(a.duration, worker=True)
    bench_realtime(a.duration, worker=False)


if __name__ == "__main__":
    main()
