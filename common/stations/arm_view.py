"""Watching an ``arm`` station: MuJoCo's live viewer, or offscreen PNG frames.

Kept out of the control code: the station calls :meth:`ArmView.update` after each
physics period and nothing else. Both outputs are optional and never stop a run:

- ``options.viewer = true``: ``mujoco.viewer.launch_passive`` when a display exists
  (``$DISPLAY`` or ``$WAYLAND_DISPLAY``), synchronised at about 60 frames per second of
  simulated time; without a display a warning says so and the run goes on.
- ``options.render_dir = "DIR"``: ``ROLE_NNNNN.png`` frames at ``render_fps`` from
  MuJoCo's offscreen renderer (``mujoco.Renderer``). A headless machine needs an
  offscreen OpenGL: EGL (``MUJOCO_GL=egl``, which :func:`prepare_offscreen_gl` sets
  when nothing else is chosen and no display exists) or OSMesa (``MUJOCO_GL=osmesa``).
  If no context can be made a warning says so plainly, once, and no frame is written.
  Rendering costs milliseconds per frame (software EGL): use it in lockstep runs,
  not to judge real-time deadlines.

A short video can be made from the frames afterwards, e.g.
``ffmpeg -framerate 25 -i DIR/slave_%05d.png slave.mp4`` (ffmpeg is not a dependency).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["ArmView", "has_display", "prepare_offscreen_gl"]

log = logging.getLogger(__name__)


def has_display() -> bool:
    """Whether a graphical display is available to this process."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def prepare_offscreen_gl(render: bool) -> str:
    """Chooses EGL for offscreen rendering on a headless machine, before MuJoCo loads.

    MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; this sets it to
    ``egl`` only if rendering is asked for, no display exists, the variable is unset
    and MuJoCo is not imported yet.

    Returns:
        The ``MUJOCO_GL`` value in effect ("" for MuJoCo's default).
    """
    if render and not has_display() and "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = "egl"
    return os.environ.get("MUJOCO_GL", "")


class ArmView:
    """Live viewer and/or offscreen frames of one station's plant.

    Args:
        role: ``"master"`` or ``"slave"`` (frame names, messages).
        plant: the station's :class:`~teleop.common.sim.plants.mujoco_plant.MujocoPlant`.
        options: the station's :class:`~teleop.common.stations.arm.ArmOptions`.
        rate: control rate [Hz] (update calls per second of simulated time).
    """

    def __init__(self, role: str, plant: Any, options: Any, rate: int) -> None:
        self.role = role
        self.plant = plant
        self.options = options
        self.rate = rate
        self.render_dir = Path(options.render_dir) if options.render_dir else None
        self._every_frame = max(1, round(rate / options.render_fps))
        self._every_sync = max(1, round(rate / 60.0))
        self._k = 0
        self._started = False
        self._viewer: Any = None
        self._renderer: Any = None
        self._camera: Any = None
        self.frames = 0
        #: what happened, for logs and the user: "viewer: ...; frames: ..."
        self.status = "not started"

    def __repr__(self) -> str:
        return f"ArmView({self.role}, {self.status})"

    def _start(self) -> None:
        import mujoco

        self._started = True
        notes = []
        if self.options.viewer:
            if not has_display():
                notes.append("viewer: no display ($DISPLAY/$WAYLAND_DISPLAY unset), not opened")
                log.warning("%s: options.viewer = true but there is no display: no live viewer", self.role)
            else:
                try:
                    import mujoco.viewer

                    self._viewer = mujoco.viewer.launch_passive(self.plant.model, self.plant.data,
                                                                show_left_ui=False, show_right_ui=False)
                    notes.append("viewer: open")
                except Exception as exc:  # noqa: BLE001 - a viewer must never stop a run
                    notes.append(f"viewer: failed ({exc})")
                    log.warning("%s: MuJoCo viewer failed to open: %s", self.role, exc)
        if self.render_dir is not None:
            w, h = self.options.render_size
            try:
                m = self.plant.model
                m.vis.global_.offwidth = max(m.vis.global_.offwidth, w)
                m.vis.global_.offheight = max(m.vis.global_.offheight, h)
                self._renderer = mujoco.Renderer(m, h, w)
                cam = mujoco.MjvCamera()
                cam.lookat[:] = [0.3, 0.0, 0.35]
                cam.distance, cam.azimuth, cam.elevation = 1.6, 90.0, -12.0  # from the side: the slab edge-on
                self._camera = cam
                self.render_dir.mkdir(parents=True, exist_ok=True)
                notes.append(f"frames: {self.render_dir} (MUJOCO_GL={os.environ.get('MUJOCO_GL', '') or 'default'})")
            except Exception as exc:  # noqa: BLE001 - rendering is optional
                notes.append(f"frames: offscreen rendering unavailable ({exc})")
                log.warning("%s: no offscreen OpenGL context, no frames written (%s); on a headless machine "
                            "start with MUJOCO_GL=egl (or osmesa)", self.role, exc)
                self._renderer = None
        self.status = "; ".join(notes) or "nothing to show"

    def update(self, t: float) -> None:
        """Called after each control period; ``t`` is the simulated time [s]."""
        if not self._started:
            self._start()
        self._k += 1
        v = self._viewer
        if v is not None and self._k % self._every_sync == 0:
            if v.is_running():
                v.sync()
            else:
                self._viewer = None
        r = self._renderer
        if r is not None and self._k % self._every_frame == 0:
            import mujoco
            from PIL import Image

            mujoco.mj_forward(self.plant.model, self.plant.data)
            r.update_scene(self.plant.data, self._camera)
            Image.fromarray(r.render()).save(self.render_dir / f"{self.role}_{self.frames:05d}.png")
            self.frames += 1

    def close(self) -> None:
        """Closes the viewer and frees the renderer."""
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
