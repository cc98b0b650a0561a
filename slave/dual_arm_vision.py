"""The dual-arm slave's ``render`` vision off the control thread (real time).

A 640x480 offscreen render, colour segmentation and solvePnP of both boxes take tens of
ms, several 4 ms control periods. In real time :class:`VisionWorker` does them in a
process of its own: at each 20 Hz frame instant the control thread hands it a snapshot of
the plant (joint positions, the occluder's pose, the camera's pose from the kinematics)
and goes on; the worker renders that state with a MuJoCo data of its own (its own GL
context), runs the trackers and publishes the measurement; the
controller uses the latest one published (its capture time gives the log's
``vision_age_s``: the frame's age, processing included). A frame instant that finds the
worker still busy is deferred to the first tick that finds it free (the snapshot is that
tick's; :attr:`VisionWorker.deferred` counts the ticks refused), and the next frame instant
is the first one after the capture: a frame period whose instant the capture has passed is
skipped (``DualArmSlave.frames_skipped``). The control tick never waits. (Skipping every
instant that found the worker busy aged the measurement by a whole period each time: with
the slave loop behind its deadlines, a scenario-clock period passes in less wall time than
a frame takes.)

Lockstep keeps the synchronous frame of :meth:`~teleop.slave.dual_arm.DualArmSlave.camera_frame`
(the measurement is used from the tick it is taken: deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Measurement", "VisionWorker"]

#: the worker's niceness increment (lower priority than the control loop)
_NICE = 10


@dataclass(frozen=True)
class Measurement:
    """One camera frame's result: the boxes' estimated corners (world frame)."""

    frame: int
    t: float                      # capture time [s] (scenario clock)
    goal: np.ndarray              # (8, 3)
    occluder: np.ndarray          # (8, 3)
    goal_seen: bool
    occluder_seen: bool
    occluder_coarse: bool = False  # a one-corner re-acquisition (BoxTracker.coarse)


class VisionWorker:
    """Render + segmentation + PnP of snapshots in a worker process (module docstring).

    A process, not a thread: MuJoCo's render call holds the interpreter lock for its
    whole duration (tens of ms with a software GL), which would stall the control thread
    as much as rendering on it. It runs at a lower priority (nice +10) than the control
    loop, and a software GL (llvmpipe) renders on one thread. The worker is started (``spawn``) and its GL context made
    before the constructor returns, so the run starts with it ready.

    Args:
        model: the scene's ``mujoco.MjModel`` (a copy is sent to the worker).
        image_size: (height, width) [px].
        trackers: the goal's and the occluder's
            :class:`~teleop.common.vision.pnp.BoxTracker` at their priors (copied to the worker).
    """

    def __init__(self, model: Any, image_size: tuple[int, int], trackers: tuple[Any, Any],
                 start_timeout: float = 60.0) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, model, image_size, trackers), name="dual-arm-vision",
                                 daemon=True)
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout):
            self._proc.kill()
            raise RuntimeError("dual_arm vision worker did not start")
        msg = self._conn.recv()
        if msg[0] != "ready":
            raise RuntimeError(f"dual_arm vision worker failed to start: {msg[1]}")
        self._busy = False
        #: the latest measurement
        self.latest: Measurement | None = None
        #: submissions refused because the worker was busy; frames done
        self.deferred = 0
        self.done = 0
        self.error: str | None = None

    def _poll(self) -> None:
        while self._busy and self._conn.poll():
            msg = self._conn.recv()
            self._busy = False
            if msg[0] == "error":
                self.error = msg[1]
            else:
                self.latest = msg[1]
                self.done += 1

    def submit(self, frame: int, t: float, qpos: np.ndarray, mocap_pos: np.ndarray,
               R_c: np.ndarray, o_c: np.ndarray) -> bool:
        """Hands over the snapshot of one frame instant; False (deferred) while busy."""
        if not self.ready():
            return False
        self._conn.send(("frame", frame, float(t), np.array(qpos), np.array(mocap_pos), np.array(R_c), np.array(o_c)))
        self._busy = True
        return True

    def ready(self) -> bool:
        """Whether the worker takes a snapshot now (reads what it has sent); a False is
        counted in :attr:`deferred` (the caller tries again next tick)."""
        self._poll()
        if self._busy:
            self.deferred += 1
        return not self._busy

    def poll(self) -> Measurement | None:
        """The latest measurement (reads what the worker has sent, never waits)."""
        self._poll()
        return self.latest

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Blocks until the worker has answered the last snapshot (tests, benchmarks)."""
        if self._busy and self._conn.poll(timeout):
            self._poll()
        return not self._busy

    def close(self) -> None:
        try:
            self._conn.send(("stop",))
        except (OSError, EOFError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()


def _serve(conn: Any, model: Any, image_size: tuple[int, int], trackers: tuple[Any, Any]) -> None:
    """The worker process: renders each snapshot received and sends back the measurement."""
    try:
        import os

        # the vision yields to the control loop where both share a core; a software GL
        # (Mesa llvmpipe, no GPU) renders on one thread, not one per core
        os.nice(_NICE)
        os.environ.setdefault("LP_NUM_THREADS", "1")
        import cv2
        import mujoco

        data = mujoco.MjData(model)
        renderer = mujoco.Renderer(model, *image_size)
        conn.send(("ready",))
    except BaseException as e:  # noqa: BLE001
        conn.send(("error", repr(e)))
        return
    g, o = trackers
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg[0] == "stop":
            break
        try:
            _, frame, t, qpos, mocap, R_c, o_c = msg
            data.qpos[:] = qpos
            data.mocap_pos[:] = mocap
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, camera="eye")
            hsv = cv2.cvtColor(renderer.render(), cv2.COLOR_RGB2HSV)
            seen = (g.update(hsv, R_c, o_c), o.update(hsv, R_c, o_c))
            conn.send(("ok", Measurement(frame, t, g.vertices(), o.vertices(), *seen, o.coarse)))
        except BaseException as e:  # noqa: BLE001 (reported to the control side)
            conn.send(("error", repr(e)))
            break
    renderer.close()
