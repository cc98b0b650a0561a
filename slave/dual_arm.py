"""Slave station ``dual_arm``: occlusion-free visual-servoed teleoperation (chapter 5).

Two position-controlled pandas on a common base (:mod:`teleop.common.sim.dual_arm`):
the *camera arm* carries a 640x480 eye-in-hand camera on its ``panda_hand_tcp``, the
*tool arm* is teleoperated. Each 250 Hz tick one QP over all 14 joint velocities
(:class:`~teleop.common.vision.servo.VisualServo`) runs the controller of the current
state of the four-state machine (:class:`~teleop.common.vision.servo_fsm.ServoFsm`).
Teleoperation (Sec. 5.5): the master's position x_m^d [m] maps to the tool's velocity
in the camera frame, ``v_t^c = k_v x_m^d`` (``velocity_scale`` k_v [1/s]); it is
enabled from the first switch out of S_S (in S_S the system places tool and goal
autonomously, Sec. 5.4.1).

Vision, ``camera.mode``: ``"geometric"`` (default): the features are the projections
(5.1) of the known goal and occluder models and of the tool point (kinematics), every
tick, plus bounded uniform noise ``camera.noise`` [px]. ``"render"``: every 50 ms (20 Hz,
on the scenario clock: ticks 0, 13, 25, 38, ... at 250 Hz) MuJoCo renders the 640x480
eye-in-hand image offscreen (EGL on a headless machine), OpenCV segments the goal
(orange) and the occluder (green) by colour and ``cv2.solvePnP`` on each box's known
corners gives its pose, hence the vertex depths of the interaction matrices
(:mod:`~teleop.common.vision.pnp`); between frames the controller holds the last
measured poses (world frame, reprojected with the camera arm's kinematics; the log's
``frame`` and ``vision_age_s`` say which frame and how old), a frame that misses an
object keeps its pose before (``goal_seen``, ``occluder_seen``). The tool point comes
from the tool arm's kinematics projected into the image, every tick; ``camera.noise`` is
not added (the image is the measurement).

Options (``[slave.options]``): ``camera_roll`` [deg] (the camera's mounting about its
optical axis: 90 = sideways, Fig. 5.11; 180 = upside down, Fig. 5.12), ``camera_base``, ``tool_base`` [m] (3), ``q0`` (14) [rad]
(camera arm, then tool arm), ``velocity_scale`` [1/s], ``goal`` {center, size},
``occluder`` {center, size, path = [[t, x, y, z], ...] (piecewise-linear, Fig. 5.9)},
``camera`` {width, height, focal, noise, mode}, ``occlusion`` (bool, default true: the
occlusion rows; false shows what they do), ``t_b`` [s], ``feature_noise`` ρ_p [px],
``rate_noise`` ρ_v [px/s] (5.19; the render mode adds its measurement model's terms, ``detector_error``
ε [px], :meth:`DualArmSlave._robust_bounds`), ``rate_source`` ("bound", default | "estimate": the
render mode's ρ_v,0 adds the occluder's filtered image speed where it exceeds ``rate_gate`` σ_v (default 3),
held with a ``rate_hold`` [s] decay (default 1; 0: none), :meth:`DualArmSlave._rate_excess`), ``clearance`` (bool, default true: the servo's
clearance rows of the camera and the tool from the occluder, :mod:`~teleop.common.vision.servo`;
in the render mode from the PnP estimate, grown by its error bound, :meth:`DualArmSlave._robust_bounds`), ``occluder_quadrant`` ("auto" | "tl" | "tr" | "bl" |
"br": where S_O pushes the occluder's centroid; "auto", the default: the free quadrant on
the table's side of the image, :meth:`DualArmSlave._table_quadrant`), ``goal_radius`` [m] (reached when the
tool is this close to the goal's top), ``solver`` (the servo QP's solver: "piqp", the default, or "daqp"
(DAQP's active-set solver through qpsolvers, about a third of PIQP's time; not the golden
logs' solver), or another solver qpsolvers finds), ``operator`` ("script" | "image", below).

The simulated operator, ``operator``: ``"script"`` (default) maps the master's scripted
displacement as it is (open loop: the script is written for one run, a camera moved
otherwise than planned takes the tool elsewhere). ``"image"``: the simulated person
steers from what the camera shows, closed loop, as a person at the screen would: the
master's script gives only how hard they push (the speed ``k_v |x_m^d|``, and when),
the direction is from the tool point towards the goal's top in the image, in depth
towards the goal's (its estimated depth: the person judges it from the goal's known
size), slowing within ``approach_slowdown`` [m] of it; a way that would run into the
occluder goes round it (past the corner of its footprint, 5 cm off, of the shorter way).
The person does not know the occlusion constraint: they go straight at the goal, behind
the occluder if it lies across the image, which is what the thesis's operator tries
(Figs. 5.6b, 5.10). ``operator_behind`` = [[t0, t1], ...] [s] (image operator only): in
those windows the person aims at the occluder's centroid seen in the image (at the tool's
own depth) instead of at the goal, trying to bring the tool behind it once more, as the
thesis's user does in configuration A ("the user tries again", Fig. 5.10).

Logged: ``/vision`` each tick (state, features, the mj_ray judge of occlusion,
camera-frame master and tool velocities), read by the summary's ``vision`` block.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from teleop.channel.schemes.base import SlaveReference, SlaveView
from teleop.common.errors import ConfigError
from teleop.common.scenario.config import Scenario
from teleop.common.stations.base import SlaveStation
from teleop.common.validate import choice, number

__all__ = ["DualArmSlave", "VISION_FIELDS"]

#: q0 of the camera arm (looking down) and of the tool arm
CAMERA_Q0 = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
TOOL_Q0 = (0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785398)

VISION_FIELDS: dict[str, str] = {
    "t": "number",
    "state": "string",           # S_S | S_A | S_C | S_O
    "p_t": "array",              # tool point feature [px] (measured)
    "p_g": "array",              # goal centroid [px]
    "a_g": "number",             # goal area [px^2]
    "p_o": "array",              # occluder centroid [px]
    "a_o": "number",             # occluder area [px^2]
    "occluder": "array",         # occluder silhouette vertices (8, 2) flattened [px], the last repeated
    "occluder_n": "integer",     # how many of them are distinct
    "p_t_ref": "array",
    "p_g_ref": "array",
    "p_o_ref": "array",          # S_O's reference for the occluder's centroid (its free quadrant) [px]
    "occlusion_active": "boolean",
    "fov_active": "boolean",
    "hidden_tool": "boolean",    # mj_ray: the occluder hides the tool point
    "hidden_goal": "boolean",    # mj_ray: the occluder hides the goal's top centre
    "in_fov": "boolean",         # tool point and goal centroid inside the image (true geometry)
    "v_m_c": "array",            # commanded tool velocity, camera frame [m/s]
    "v_s_c": "array",            # tool velocity, camera frame [m/s]
    "goal_distance": "number",   # |tool - goal top| [m]
    "goal_reached": "boolean",   # goal_distance <= goal_radius
    "status": "string",          # QP status
    # render mode (geometric: frame -1, age 0, seen true): the camera frame the features
    # come from, its age (the controller holds the last measurement between frames), and
    # whether the frame measured the goal / the occluder (else the pose before is kept)
    "frame": "integer",
    "vision_age_s": "number",
    "goal_seen": "boolean",
    "occluder_seen": "boolean",
    # the robust occlusion rows' bounds in use (5.19): ρ_v [px/s] and ρ_p [px] (render
    # mode: from its measurement model, DualArmSlave._robust_bounds)
    "rate_bound": "number",
    "noise_bound": "number",
}
#: the points along a segment the simulated operator checks against the occluder's footprint
_SAMPLES = np.linspace(0.0, 1.0, 25)[:, None]
#: the render mode's camera period [s] (20 Hz: every 12.5 ticks at 250 Hz, on this clock)
FRAME_PERIOD = 0.05
#: the occluder's velocity track is stale after this long without a fix [s] (out of view)
TRACK_GAP = 2.5 * FRAME_PERIOD

TIMING_FIELDS: dict[str, str] = {"t": "number", "control": "number", "plant": "number"}


def _vec(v: Any, n: int, key: str) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(key, f"needs {n} numbers, got {v!r}")
    return np.array([number(x, f"{key}[{i}]") for i, x in enumerate(v)])


def _windows(v: Any, key: str) -> np.ndarray:
    """``[[t0, t1], ...]`` with 0 <= t0 < t1, in increasing order, as an (m, 2) array."""
    if not isinstance(v, (list, tuple)):
        raise ConfigError(key, f"must be a list of [t0, t1] windows [s], got {v!r}")
    arr = np.array([_vec(w, 2, f"{key}[{i}]") for i, w in enumerate(v)]).reshape(-1, 2)
    if np.any(arr[:, 0] < 0.0) or np.any(arr[:, 1] <= arr[:, 0]) or np.any(arr[1:, 0] < arr[:-1, 1]):
        raise ConfigError(key, f"windows need 0 <= t0 < t1, in order and apart, got {v!r}")
    return arr


def _table(opts: Mapping[str, Any], name: str, key: str) -> Mapping[str, Any]:
    t = opts.get(name, {})
    if not isinstance(t, Mapping):
        raise ConfigError(f"{key}.{name}", "must be a table")
    return t


def _pad8(poly: np.ndarray) -> np.ndarray:
    """The silhouette (k <= 8, 2) as 16 numbers, the last vertex repeated (fixed-size log rows)."""
    out = np.repeat(poly[-1:], 8, axis=0)
    out[:len(poly)] = poly[:8]
    return out.ravel()


_KNOWN = {"camera_roll", "camera_base", "tool_base", "q0", "velocity_scale", "goal", "occluder", "camera", "occlusion", "t_b",
          "feature_noise", "rate_noise", "occluder_quadrant", "goal_radius", "solver", "operator",
          "approach_slowdown", "clearance", "detector_error", "rate_source", "rate_gate", "rate_hold", "operator_behind"}


def _servo_solvers() -> tuple[str, ...]:
    """The names ``slave.options.solver`` takes: PIQP (called directly) and every solver
    qpsolvers finds installed (``"daqp"`` among them: a dependency)."""
    import qpsolvers

    return tuple(dict.fromkeys(("piqp", *qpsolvers.available_solvers)))


class DualArmSlave(SlaveStation):
    """The chapter-5 slave (module docstring).

    Raises:
        ConfigError: naming the key (``scenario.dof``, ``slave.options.<key>``, ``slave.rate``).
    """

    def __init__(self, scenario: Scenario) -> None:
        if scenario.scenario.dof != 3:
            raise ConfigError("scenario.dof", f"the dual-arm slave teleoperates a 3-D tool velocity: needs dof = 3, "
                                              f"got {scenario.scenario.dof}")
        from teleop.common.sim.dual_arm import Box, DualArmScene
        from teleop.common.vision.camera import PinholeCamera
        from teleop.common.vision.servo import ServoGains, VisualServo
        from teleop.common.vision.servo_fsm import ServoFsm, quadrant_references

        st = scenario.slave
        key = "slave.options"
        o = st.options
        for k in o:
            if k not in _KNOWN:
                raise ConfigError(f"{key}.{k}", f"unknown option of a dual_arm slave; known: {', '.join(sorted(_KNOWN))}")
        self.dof = 3
        self.dt = dt = st.period_ns * 1e-9
        cb = _vec(o.get("camera_base", [0.0, -0.35, 0.0]), 3, f"{key}.camera_base")
        tb = _vec(o.get("tool_base", [0.0, 0.35, 0.0]), 3, f"{key}.tool_base")
        q0 = _vec(o.get("q0", list(CAMERA_Q0 + TOOL_Q0)), 14, f"{key}.q0")
        self.k_v = number(o.get("velocity_scale", 1.0), f"{key}.velocity_scale", lo=0.0)

        def box(name: str) -> tuple[Box, Mapping[str, Any]]:
            t = _table(o, name, key)
            for k in t:
                if k not in ("center", "size") + (("path",) if name == "occluder" else ()):
                    raise ConfigError(f"{key}.{name}.{k}", "unknown key; known: center, size"
                                      + (", path" if name == "occluder" else ""))
            if "center" not in t:
                raise ConfigError(f"{key}.{name}.center", "missing: the object's centre [m]")
            c = _vec(t["center"], 3, f"{key}.{name}.center")
            s = _vec(t.get("size", [0.06, 0.06, 0.04]), 3, f"{key}.{name}.size")
            if np.any(s <= 0):
                raise ConfigError(f"{key}.{name}.size", "extents must be > 0")
            return Box(tuple(c), tuple(s)), t

        self.goal, _ = box("goal")
        self.occluder, occ_t = box("occluder")
        self.path = None
        if "path" in occ_t:
            p = occ_t["path"]
            if not isinstance(p, (list, tuple)) or not p:
                raise ConfigError(f"{key}.occluder.path", "must be a list of [t, x, y, z]")
            rows = [_vec(r, 4, f"{key}.occluder.path[{i}]") for i, r in enumerate(p)]
            arr = np.array(rows)
            if np.any(np.diff(arr[:, 0]) <= 0):
                raise ConfigError(f"{key}.occluder.path", "times must increase")
            self.path = arr
        cam_t = _table(o, "camera", key)
        for k in cam_t:
            if k not in ("width", "height", "focal", "noise", "mode", "worker"):
                raise ConfigError(f"{key}.camera.{k}", "unknown camera key; known: focal, height, mode, noise, width, "
                                                       "worker")
        w = int(number(cam_t.get("width", 640), f"{key}.camera.width", lo=16))
        h = int(number(cam_t.get("height", 480), f"{key}.camera.height", lo=16))
        f = number(cam_t.get("focal", 500.0), f"{key}.camera.focal", lo=1.0)
        self.noise = number(cam_t.get("noise", 0.0), f"{key}.camera.noise", lo=0.0)
        self.mode = choice(cam_t.get("mode", "geometric"), f"{key}.camera.mode", ("geometric", "render"))
        use_worker = cam_t.get("worker", scenario.scenario.clock == "realtime")
        if not isinstance(use_worker, bool):
            raise ConfigError(f"{key}.camera.worker", f"must be true or false, got {use_worker!r}")
        if self.mode == "render":
            from teleop.common.stations.arm_view import prepare_offscreen_gl

            prepare_offscreen_gl(True)
        self.cam = PinholeCamera(w, h, f, f, w / 2.0, h / 2.0)
        clearance = o.get("clearance", True)
        if not isinstance(clearance, bool):
            raise ConfigError(f"{key}.clearance", f"must be true or false, got {clearance!r}")
        occlusion = o.get("occlusion", True)
        if not isinstance(occlusion, bool):
            raise ConfigError(f"{key}.occlusion", f"must be true or false, got {occlusion!r}")
        gains = ServoGains(t_b=number(o.get("t_b", 0.3), f"{key}.t_b", lo=0.0, lo_open=True),
                           noise=number(o.get("feature_noise", 2.0), f"{key}.feature_noise", lo=0.0),
                           rate_noise=number(o.get("rate_noise", 20.0), f"{key}.rate_noise", lo=0.0),
                           occlusion=occlusion, fov_upper=(w - 32.0, h - 24.0), clearance=clearance)
        self.quadrant = choice(o.get("occluder_quadrant", "auto"), f"{key}.occluder_quadrant",
                               ("auto", "tl", "tr", "bl", "br"))
        #: render mode: the PnP estimate's image error bound ε [px] of the robust rows (_robust_bounds)
        self.detector_error = number(o.get("detector_error", 4.0), f"{key}.detector_error", lo=0.0)
        #: render mode: ρ_v,0 from the hand-set bound alone ("bound") or plus the filtered
        #: estimate's image speed beyond its noise ("estimate", _robust_bounds)
        self.rate_source = choice(o.get("rate_source", "bound"), f"{key}.rate_source", ("bound", "estimate"))
        #: the gate k: image speeds below k σ_v (the filter's velocity noise) read as no motion
        self.rate_gate = number(o.get("rate_gate", 3.0), f"{key}.rate_gate", lo=0.0)
        #: the time constant [s] the bound's estimate term decays with from its last peak (0: none)
        self.rate_hold = number(o.get("rate_hold", 1.0), f"{key}.rate_hold", lo=0.0)
        self._rate_held = (0.0, 0.0)
        self.goal_radius = number(o.get("goal_radius", 0.04), f"{key}.goal_radius", lo=0.0, lo_open=True)
        solver = choice(o.get("solver", "piqp"), f"{key}.solver", _servo_solvers())
        self.operator = choice(o.get("operator", "script"), f"{key}.operator", ("script", "image"))
        self.slowdown = number(o.get("approach_slowdown", 0.05), f"{key}.approach_slowdown", lo=0.0, lo_open=True)
        #: [[t0, t1], ...]: when the image operator tries to bring the tool behind the occluder
        self.behind = _windows(o.get("operator_behind", []), f"{key}.operator_behind")
        if len(self.behind) and self.operator != "image":
            raise ConfigError(f"{key}.operator_behind", 'steers the image operator: needs operator = "image"')
        roll = number(o.get("camera_roll", 0.0), f"{key}.camera_roll", lo=-180.0, hi=180.0)
        self.scene = DualArmScene(cb, tb, self.goal, self.occluder, q0, dt, st.substep,
                                  fovy_deg=float(np.degrees(2 * np.arctan(h / (2 * f)))),
                                  camera_roll=float(np.radians(roll)), image_size=(h, w))
        if np.any(q0 < self.scene.lower) or np.any(q0 > self.scene.upper):
            raise ConfigError(f"{key}.q0", "outside the joint range")
        self.servo = VisualServo(self.cam, 14, gains=gains, solver=solver)
        self.fsm = ServoFsm()
        self.q0 = q0
        self.rng = np.random.default_rng(scenario.scenario.seed * 31 + 7)
        k = self.scene.kinematics(q0)
        self.R0 = k["R_c"]
        P = (k["p_tool"] - k["o_c"]) @ k["R_c"]
        self.p_t_ref, self.p_g_ref = quadrant_references(self.cam.project(P)[0], w, h)
        self.tool0 = k["p_tool"].copy()
        #: the references S_A and S_C regulate to: the tool point's and the goal centroid's
        #: (Fig. 5.5, S_S's; from S_O's exit on, the view S_O left, :meth:`_retake`) and the
        #: orientation the roll φ is measured from (q0's)
        self._sa_ref = (self.p_t_ref, self.p_g_ref, self.R0)
        self.qd = np.zeros(14)
        self.t = 0.0
        self.v_m_c = np.zeros(3)
        self.extra_topics = {"/vision": VISION_FIELDS, "/loop/dual_arm": TIMING_FIELDS}
        self._records: list[tuple[str, Mapping[str, Any]]] = []
        self._last = None
        #: render mode: the camera's frame count and the time of the last frame
        self.frame, self.frame_t = -1, 0.0
        #: the next 20 Hz frame instant's index
        self._slot = 0
        #: real time: frame instants passed without a capture (the worker busy throughout)
        self.frames_skipped = 0
        self._gains0 = gains
        #: the quadrant S_O pushes the occluder to, and its reference [px] (_o_ref)
        self._o_quadrant: str | None = None
        self._o_quadrant_prev: str | None = None
        self._p_o_ref = np.array([w / 2.0, h / 2.0])
        #: the occluder's last measured pose (time, vertices) and its velocity estimate
        self._occ_prev: tuple[float, np.ndarray] | None = None
        self._occ_vel = np.zeros((8, 3))
        self.trackers = None
        self.worker = None
        from teleop.common.vision.track import AlphaBeta

        #: render mode: the occluder's velocity, filtered from its PnP poses (track module)
        self._occ_filter = AlphaBeta()
        if self.mode == "render":
            from teleop.common.vision.pnp import GOAL_HUE, OCCLUDER_HUE, BoxTracker

            # priors: the scenario's placements (the occluder's path is unknown to the camera)
            self.trackers = (BoxTracker(self.cam, np.array(self.goal.size), GOAL_HUE, np.array(self.goal.center)),
                             BoxTracker(self.cam, np.array(self.occluder.size), OCCLUDER_HUE,
                                        np.array(self.occluder.center)))
            #: the measurement in use: the boxes' corners and whether the frame saw each
            self._boxes = (self.trackers[0].vertices(), self.trackers[1].vertices())
            self._seen = (False, False)
            if use_worker:
                from teleop.slave.dual_arm_vision import VisionWorker

                self.worker = VisionWorker(self.scene.plant.model, (h, w), self.trackers)
        self._measure()

    def __repr__(self) -> str:
        return (f"DualArmSlave(2 pandas, {self.cam.width}x{self.cam.height} px, k_v={self.k_v:g} 1/s, "
                f"occlusion={'on' if self.servo.g.occlusion else 'off'})")

    # ---------------------------------------------------------------- helpers
    def _occluder_at(self, t: float) -> np.ndarray:
        if self.path is None:
            return np.asarray(self.occluder.center, float)
        P = self.path
        return np.array([np.interp(t, P[:, 0], P[:, i]) for i in (1, 2, 3)])

    def _o_ref(self, k: Mapping[str, np.ndarray]) -> np.ndarray:
        """S_O's reference for the occluder's centroid (Sec. 5.4.4): a quadrant free of the
        tool's and the goal's references (Fig. 5.5), the named one or, ``"auto"``, the one
        the camera can reach (:meth:`_table_quadrant`), chosen at S_O's first tick and held
        while the episode lasts (the camera's turn can bring world down's image onto the
        diagonal between the two free quadrants, where a choice made every tick would
        flip between them)."""
        w, h = self.cam.width, self.cam.height
        lo, hi = np.array([32.0 + 80.0, 24.0 + 60.0]), np.array([w - 32.0 - 80.0, h - 24.0 - 60.0])
        corners = {"tl": np.array([lo[0], lo[1]]), "tr": np.array([hi[0], lo[1]]),
                   "bl": np.array([lo[0], hi[1]]), "br": np.array([hi[0], hi[1]])}
        if self.quadrant != "auto":
            return corners[self.quadrant]
        if self.fsm.state != "S_O":
            self._o_quadrant = None
        elif self._o_quadrant is None:
            self._o_quadrant = self._o_quadrant_prev = self._table_quadrant(k)
        return corners[self._o_quadrant or self._table_quadrant(k)]

    def _free_quadrants(self) -> list[str]:
        """The two quadrants (of "tl", "tr", "bl", "br") holding neither the tool's nor the goal's reference."""
        w, h = self.cam.width, self.cam.height
        used = {("b" if p[1] > h / 2 else "t") + ("r" if p[0] > w / 2 else "l") for p in (self.p_t_ref, self.p_g_ref)}
        return [q for q in ("tl", "tr", "bl", "br") if q not in used]

    def _table_quadrant(self, k: Mapping[str, np.ndarray]) -> str:
        """The free quadrant the occluder can be pushed to: the one on the side of the image
        where the table (world down, −z) lies.

        Sec. 5.4.4: "either of the remaining free quadrants is a possible choice. Instead,
        if the camera motion is restricted in one way (e.g. by a table), the positioning is
        naturally forced to the remaining region"; Sec. 5.5: the occluder pushed to the
        lower right, "pushing [it] in the upper left corner would [...] have collided with
        the table" (A, B), to the top right with the camera upside down (C). With p_t and
        p_g held still (5.38a) the occluder, nearer to the camera than they are, moves in
        the image against the camera's translation (parallax), so sending it towards the
        image of world down takes the camera up, away from the table, and above the object
        as the thesis's camera goes ("one upward", Sec. 5.5). The direction is world down's
        in the image plane (its x_c, y_c components: the camera's tilt, at the principal
        point); under 0.1 (a camera looking within ~6 deg of straight down) neither side is
        forced and the free quadrant nearer the occluder is taken. A later S_O episode keeps
        the quadrant of the one before unless the other free one is clearly on the table's
        side (its score (±1, ±1)·down by 0.1 more): zooming in the camera comes to look
        down, and world down's image shrinks towards the diagonal between the two
        (measured in the render-mode moving occluder: |down| 0.125 at 5.16 s, scores
        ±0.012; taking the other quadrant there ended in an infeasible QP from 9.2 s).
        """
        w, h = self.cam.width, self.cam.height
        free = self._free_quadrants()
        centre = np.array([w / 2.0, h / 2.0])
        p_o = self._last.p_o if self._last is not None else centre
        down = (k["R_c"].T @ np.array([0.0, 0.0, -1.0]))[:2]    # world down, image plane
        sign = {"tl": (-1, -1), "tr": (1, -1), "bl": (-1, 1), "br": (1, 1)}
        score = {q: float(np.dot(sign[q], down)) for q in free}
        best = max(free, key=lambda q: score[q])
        prev = self._o_quadrant_prev
        if prev in free and (float(np.linalg.norm(down)) < 0.1 or score[best] - score[prev] < 0.1):
            best = prev    # no side told apart (looking down, or world down near the diagonal): as before
        elif float(np.linalg.norm(down)) < 0.1:
            best = min(free, key=lambda q: float(np.linalg.norm(centre + np.array(sign[q]) * centre / 2 - p_o)))
        return best

    def _image_operator(self, speed: float, k: Mapping[str, np.ndarray], goal_v: np.ndarray, t: float) -> np.ndarray:
        """The tool velocity [m/s, camera frame] a person steering by the image asks for
        (``operator = "image"``, module docstring): at ``speed``, from the tool point seen
        in the last image towards the goal's top seen there, each back-projected at its
        depth (the tool's from the arm, the goal's from its estimate). Within an
        ``operator_behind`` window the aim is the occluder's centroid seen in the image,
        at the tool's own depth: the person tries to bring the tool behind it (Fig. 5.10)."""
        out = self._last
        if out is None or speed <= 0.0:
            return np.zeros(3)
        if len(self.behind) and bool(np.any((self.behind[:, 0] <= t) & (t < self.behind[:, 1]))):
            Zt = float((k["p_tool"] - k["o_c"]) @ k["R_c"][:, 2])
            if Zt <= 1e-3 or not np.all(np.isfinite(out.p_o)):
                return np.zeros(3)
            x_t = np.append(self.cam.normalised(out.p_t)[0], 1.0) * Zt
            d = np.append(self.cam.normalised(out.p_o)[0], 1.0) * Zt - x_t
            dist = float(np.linalg.norm(d))
            return np.zeros(3) if dist < 1e-6 else speed * d / dist
        top = goal_v[goal_v[:, 2] >= goal_v[:, 2].max() - 1e-9].mean(axis=0)
        Zg = float((top - k["o_c"]) @ k["R_c"][:, 2])
        Zt = float((k["p_tool"] - k["o_c"]) @ k["R_c"][:, 2])
        if Zg <= 1e-3 or Zt <= 1e-3:
            return np.zeros(3)
        p_top = self.cam.project(((top - k["o_c"]) @ k["R_c"])[None])[0]
        # what the person sees: the tool point measured (with its noise) and the goal's top
        x_t = np.append(self.cam.normalised(out.p_t)[0], 1.0) * Zt
        x_g = np.append(self.cam.normalised(p_top)[0], 1.0) * Zg
        d = x_g - x_t
        dist = float(np.linalg.norm(d))
        if dist < 1e-6:
            return np.zeros(3)
        aim = self._around_occluder(k["o_c"] + k["R_c"] @ x_t, k["o_c"] + k["R_c"] @ x_g)
        if aim is not None:
            # a person does not drive the tool into the object: past the nearer side of it
            d = k["R_c"].T @ aim
            return speed * d / max(float(np.linalg.norm(d)), 1e-9)
        return speed * min(1.0, dist / self.slowdown) * d / dist

    def _around_occluder(self, tool: np.ndarray, goal: np.ndarray, margin: float = 0.05) -> np.ndarray | None:
        """World direction past the occluder when the straight way from ``tool`` to ``goal``
        crosses its footprint (grown by ``margin``) below its top, else None: towards the
        first corner of the shortest way round (the footprint's corners, a little further
        out, through one or two of them)."""
        occ = self._boxes[1] if self.trackers is not None else self.occluder.vertices(self.scene.occluder_center)
        lo, hi = occ.min(axis=0)[:2] - margin, occ.max(axis=0)[:2] + margin
        top = float(occ[:, 2].max()) + margin

        def crosses(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            # segments a[i] -> b[i] (k, 2), each sampled at _SAMPLES: does one sample lie inside?
            seg = a[:, None, :] + _SAMPLES[None] * (b - a)[:, None, :]
            return np.any(np.all((seg > lo) & (seg < hi), axis=2), axis=1)

        t2, g2 = tool[:2], goal[:2]
        if tool[2] >= top or not crosses(t2[None], g2[None])[0]:
            return None
        m = 0.2 * margin
        corners = [np.array([x, y]) for x, y in ((lo[0] - m, lo[1] - m), (hi[0] + m, lo[1] - m),
                                                  (hi[0] + m, hi[1] + m), (lo[0] - m, hi[1] + m))]
        C = np.array(corners)
        blocked = crosses(np.repeat(t2[None], 4, axis=0), C)  # tool -> corner i
        to_goal = crosses(C, np.repeat(g2[None], 4, axis=0))  # corner i -> goal
        d_t = [float(np.linalg.norm(c - t2)) for c in corners]
        d_g = [float(np.linalg.norm(g2 - c)) for c in corners]
        best, first = np.inf, None
        for i, c in enumerate(corners):
            if d_t[i] < 0.01 or blocked[i]:
                continue
            for path in ((i,), (i, (i + 1) % 4), (i, (i - 1) % 4)):
                if to_goal[path[-1]]:
                    continue
                # the way's length in the order t2, corners, g2 (the sum's order kept)
                L = 0 + d_t[i]
                if len(path) == 2:
                    L += float(np.linalg.norm(corners[path[1]] - c))
                L += d_g[path[-1]]
                if L < best:
                    best, first = L, c
        if first is None:
            # at a corner already: on to the next one towards the goal
            here = min(range(4), key=lambda i: float(np.linalg.norm(corners[i] - t2)))
            nxt = min((corners[(here + 1) % 4], corners[(here - 1) % 4]), key=lambda c: float(np.linalg.norm(g2 - c)))
            first = nxt
        return np.array([first[0] - tool[0], first[1] - tool[1], 0.0])

    # ------------------------------------------------------------------ station
    def view(self) -> SlaveView:
        k = self._kin
        return SlaveView(k["p_tool"] - self.tool0, k["J_tool"] @ self.scene.v, np.zeros(3))

    def step(self, t: float, dt: float, ref: SlaveReference, extra_damping: float) -> None:
        from teleop.common.vision.servo import ServoInputs

        c0 = time.perf_counter()
        self.scene.move_occluder(self._occluder_at(t))
        if self.trackers is not None:
            if t >= self._slot * FRAME_PERIOD - 1e-9:
                if self.worker is None:
                    self.camera_frame(t)
                    self._slot += 1
                elif self._submit_frame(t):
                    # the next instant after this capture (a worker busy at an instant defers
                    # it to its first free tick: dual_arm_vision module docstring)
                    nxt = int(t / FRAME_PERIOD + 1e-9) + 1
                    self.frames_skipped += nxt - self._slot - 1
                    self._slot = nxt
            if self.worker is not None:
                self._use_latest()
        k = self.scene.kinematics(self.scene.q_ref)
        tele = self.fsm.state != "S_S"
        if self.trackers is not None:
            goal_v, occ_v = self._boxes
        else:
            goal_v, occ_v = self.goal.vertices(), self.occluder.vertices(self.scene.occluder_center)
        self.v_m_c = self.k_v * np.asarray(ref.x_md, float) if tele else np.zeros(3)
        if tele and self.operator == "image":
            self.v_m_c = self._image_operator(float(np.linalg.norm(self.v_m_c)), k, goal_v, t)
        v_tele = k["R_c"] @ self.v_m_c
        self._p_o_ref = self._o_ref(k)
        # the occluder's own velocity, for S_O's exit (5.39) only: geometric mode, from its
        # successive poses; render mode, the alpha-beta filter of its PnP poses (raw frame
        # differences are mostly PnP error: fed to the exit they kept S_O from ending), none
        # while the occluder is out of view (no fix for 2.5 frame periods)
        if self.trackers is None:
            occ_vel = self._occluder_velocity(t, occ_v)
        elif self._track_live(t):
            occ_vel = np.repeat(self._occ_filter.v[None], len(occ_v), axis=0)
        else:
            occ_vel = None
        noise = None
        if self.noise > 0 and self.trackers is None:
            noise = self.rng.uniform(-self.noise, self.noise, (1 + 8 + 8, 2))
        x = ServoInputs(R_c=k["R_c"], o_c=k["o_c"], J_c=k["J_c"], p_tool=k["p_tool"], J_tool=k["J_tool"],
                        goal=goal_v, occluder=occ_v,
                        q=self.scene.q_ref, qd=self.qd, q_lower=self.scene.lower, q_upper=self.scene.upper,
                        q0=self.q0, v_tele=v_tele, R0_c=self._sa_ref[2], p_t_ref=self._sa_ref[0], p_g_ref=self._sa_ref[1],
                        p_o_ref=self._p_o_ref, noise_px=noise,
                        occluder_velocity=occ_vel)
        if self.trackers is not None:
            self._robust_bounds(t, k, occ_v)
        out = self.servo.step(self.fsm.state, x)
        self._last = out
        prev = self.fsm.state
        self.fsm.step(t, self._exit_probe(t, out.fsm_inputs, x))
        if self.fsm.state != prev:
            self._retake(prev, out)
        c1 = time.perf_counter()
        self.qd = out.qd
        self.scene.step(out.qd)
        self.t = t + dt
        self._measure()
        self._timing = {"t": t, "control": c1 - c0, "plant": time.perf_counter() - c1}

    def _retake(self, prev: str, out: Any) -> None:
        """On S_O's exit (5.39): S_A and S_C regulate the tool point and the goal centroid
        to where S_O left them (the features measured at the exit tick), not back to S_S's
        references. Sec. 5.4.4: S_O puts the system "in a configuration that makes the
        reactivation of the constraint unlikely"; S_A regulating back to S_S's references
        (Sec. 5.4.2, written for its start after S_S) undoes the camera's evasive motion
        and brings the occluder back over the tool (geometric moving occluder, its old
        open-loop operator: 6 S_O entries with S_S's references, 2 with these; the nominal
        reach and A, B, C keep their state sequences and goal times). The roll φ keeps
        q0's reference (re-taking it too gave configuration A a second S_O and no S_C)."""
        if prev == "S_O":
            self._sa_ref = (out.p_t.copy(), out.p_g.copy(), self._sa_ref[2])

    def _exit_probe(self, t: float, fin: Any, x: Any) -> Any:
        """S_O's exit (5.39) asks that no occlusion constraint be active: in S_O, once the rest of
        (5.39) holds, the rows are also checked under the controller of the state it would
        switch to (S_A's (5.33) or S_C's (5.35), the same tick's inputs). S_O's own QP moves the
        camera so as to push the occluder away, so its rows being slack says nothing of the
        next state's: leaving while that one's row binds is re-entering S_O at once (render-mode
        moving occluder: 11 S_O entries, 4 with this check). The check is made on this tick's
        inputs (one extra QP on those ticks) and, on the tick S_O would leave (the dwell
        complete), on those predicted one ``exit_dwell`` ahead under that controller (one
        more; binding there restarts the dwell)."""
        if self.fsm.state != "S_O" or not self.fsm.exit_ready(fin):
            return fin
        nxt = self.fsm.exit_target(fin)
        o2 = self.servo.step(nxt, x)
        if o2.occlusion_active:
            return replace(fin, occlusion_active=True)
        if not self.fsm.dwell_complete(t):
            return fin
        # ... and, leaving now, one dwell ahead: the joints moved by that controller's q̇ for exit_dwell H,
        # the occluder by its measured velocity; a row binding there would end the next
        # state within the time S_O's exit was asked to hold (geometric moving occluder: a
        # second S_O at 5.91 s, as the tool passed the occluder, without it)
        H = self.fsm.params.exit_dwell
        q2 = x.q + H * o2.qd
        k2 = self.scene.kinematics(q2)
        occ2 = x.occluder if x.occluder_velocity is None else x.occluder + H * np.asarray(x.occluder_velocity)
        x2 = replace(x, R_c=k2["R_c"], o_c=k2["o_c"], J_c=k2["J_c"], p_tool=k2["p_tool"], J_tool=k2["J_tool"],
                     q=q2, qd=o2.qd, occluder=occ2, v_tele=k2["R_c"] @ self.v_m_c)
        if self.servo.step(nxt, x2).occlusion_active:
            return replace(fin, occlusion_active=True)
        return fin

    def camera_frame(self, t: float) -> tuple[bool, bool]:
        """One image of the ``render`` mode: MuJoCo's offscreen render at the plant's state,
        colour segmentation and solvePnP of the goal and the occluder (:mod:`~teleop.common.vision.pnp`).
        Returns whether each was measured (else its last estimate stays)."""
        import cv2

        assert self.trackers is not None
        sc = self.scene
        k = sc.kinematics(sc.q)
        hsv = cv2.cvtColor(sc.render(), cv2.COLOR_RGB2HSV)
        self.frame = self._slot
        self.frame_t = t
        seen = tuple(tr.update(hsv, k["R_c"], k["o_c"]) for tr in self.trackers)
        self._new_measurement(t, (self.trackers[0].vertices(), self.trackers[1].vertices()), seen,  # type: ignore[arg-type]
                              self.trackers[1].coarse)
        return self._seen

    def _submit_frame(self, t: float) -> bool:
        """Real time: hands this tick's plant snapshot to the vision worker; False while it is
        busy (the frame is then tried again next tick)."""
        assert self.worker is not None
        if not self.worker.ready():  # busy: no snapshot taken
            return False
        sc = self.scene
        k = sc.kinematics(sc.q)
        d = sc.plant.data
        return self.worker.submit(self._slot, t, np.asarray(d.qpos), np.asarray(d.mocap_pos), k["R_c"], k["o_c"])

    def _use_latest(self) -> None:
        """Real time: the worker's latest measurement, if newer than the one in use."""
        assert self.worker is not None
        m = self.worker.poll()
        if self.worker.error is not None:
            raise RuntimeError(f"dual_arm vision worker failed: {self.worker.error}")
        if m is not None and m.frame != self.frame:
            self.frame, self.frame_t = m.frame, m.t
            self._new_measurement(m.t, (m.goal, m.occluder), (m.goal_seen, m.occluder_seen), m.occluder_coarse)

    def _new_measurement(self, t: float, boxes: tuple[np.ndarray, np.ndarray], seen: tuple[bool, bool],
                         coarse: bool = False) -> None:
        """Takes a frame's measurement (render mode), and filters the occluder's velocity.
        A one-corner re-acquisition (``coarse``: the box entering across an image corner)
        gives the rows its silhouette but not the filter its centre: that centre is
        centimetres off along the view (fed to the filter, the rate bound reached 750 px/s
        as the occluder left the view in the moving-occluder run, and S_O lasted 5.4 s)."""
        self._boxes, self._seen = boxes, seen
        # the occluder's velocity estimate (its centre's fixes, alpha-beta filter, track module)
        if seen[1] and not coarse:
            f = self._occ_filter
            if not self._track_live(t):
                f.reset(t, boxes[1].mean(axis=0))       # a new track: the occluder (re-)entered the view
            else:
                f.update(t, boxes[1].mean(axis=0))

    def _track_live(self, t: float) -> bool:
        """Whether the occluder's velocity track has a fix within :data:`TRACK_GAP` of ``t``."""
        f = self._occ_filter
        return f.x is not None and t - f.t <= TRACK_GAP

    def _occluder_velocity(self, t: float, occ_v: np.ndarray) -> np.ndarray:
        """The occluder's own velocity (per vertex, world [m/s]) from its two latest pose
        measurements (the geometric mode's, every tick). S_O's exit reads it
        (:class:`~teleop.common.vision.servo_fsm.FsmInputs`)."""
        prev = self._occ_prev
        if prev is None:
            self._occ_vel = np.zeros_like(occ_v)
        elif t > prev[0]:
            self._occ_vel = (occ_v - prev[1]) / (t - prev[0])
        self._occ_prev = (t, occ_v.copy())
        return self._occ_vel

    def _robust_bounds(self, t: float, k: Mapping[str, np.ndarray], occ_v: np.ndarray) -> None:
        """ρ_v and ρ_p of the robust occlusion rows (5.19) in the render mode, from its
        measurement model instead of a hand-set bound.

        Between frames the controller holds the last estimate X̂_i(k) of the occluder's
        corners fixed in the world and reprojects it with the camera's pose, so the
        modelled feature rate is the camera's alone. With p_i the true feature, ε_k the
        PnP estimate's image error at frame k (|ε_k| <= ε, ``detector_error`` [px]) and
        v_i the object's own image velocity (|v_i| <= ρ_v,0, the scenario's ``rate_noise``),
        the feature in use at the age a = t − t_k <= T (T = 50 ms, 20 Hz) is

            p̂_i(t) = p_i(t) + ε_k − v_i a,

        so its error has the rate −v_i between frames and the jump ε_{k+1} − ε_k at a
        frame, spread over the period T it replaces: the unmodelled rate is bounded by

            ρ_v = ρ_v,0 + ε / T,

        and the position error by ρ_p = ρ_p,0 + ε + ρ_v,0 · a(t) (the estimate's error,
        and the feature has moved by its velocity times the held measurement's age;
        ρ_p,0 the scenario's ``feature_noise``, the pixel noise). With ``rate_source =
        "estimate"``, ρ_v,0 = ``rate_noise`` + :meth:`_rate_excess` (the measured occluder
        speed beyond its noise) in both. The scenario's ``detector_error`` ε [px] (default 4) bounds
        both |ε_k| and the frame-to-frame change |ε_{k+1} − ε_k| that ε / T stands for
        (a change of 2ε would need the error to flip sign between two frames; consecutive
        frames see the same border cut and corner matching). Measured against the MuJoCo
        scene over the moving-occluder run (``benchmarks/pnp_error.py``; corners in front
        and in the image): |ε_k| 2.4 px at p50, 5.2 at p90, 28.4 at most (the occluder
        close to the camera, at rest); per-corner |ε_{k+1} − ε_k| / T 13.5 px/s at p50,
        40 at p90, 156 at p99, 594 at most; while the occluder moves (3.2-5.2 s) 53.5 at
        p90 and 137 at most. So ε / T = 80 px/s covers the error rate to between p90 and
        p99, not its largest frames: a bound on the typical detector, not a worst case.
        The clearance rows (servo module docstring) keep the camera and the tool off the
        estimated box: the estimate's corners are off by up to ε in the image, ε Z / f in
        the world at depth Z, so both clearances grow by ε Z_max / f (Z_max the farthest
        estimated corner's depth, f the focal length): 1.6-4 mm at 0.2-0.5 m.
        The QP is otherwise unchanged; ``_new_measurement`` only takes the frame.
        """
        g0 = self._gains0
        age = max(0.0, t - self.frame_t)
        rate0 = g0.rate_noise + (self._rate_excess(t, k) if self.rate_source == "estimate" else 0.0)
        z_max = float(np.max((occ_v - k["o_c"]) @ k["R_c"][:, 2]))
        inflate = self.detector_error * max(z_max, 0.0) / self.cam.fu
        self.servo.g = replace(g0, rate_noise=rate0 + self.detector_error / FRAME_PERIOD,
                               noise=g0.noise + self.detector_error + rate0 * age,
                               clearance_camera=g0.clearance_camera + inflate,
                               clearance_tool=g0.clearance_tool + inflate)

    def _rate_excess(self, t: float, k: Mapping[str, np.ndarray]) -> float:
        """The occluder's measured image speed, where it exceeds its noise [px/s] (``rate_source = "estimate"``).

        The alpha-beta filter's velocity v̂ (world, the occluder's own motion) mapped into
        the image by the point's interaction matrix at the filtered centre (camera frame
        X, Y, Z): u̇ = f (Ẋ/Z − X Ż/Z²), v̇ = f (Ẏ/Z − Y Ż/Z²). Its noise at rest is Kalata's
        σ_v (:meth:`~teleop.common.vision.track.AlphaBeta.velocity_noise`) of fixes ε px
        off: 0.198 ε / T = 16 px/s at ε = 4 px. A detection gate: a speed below
        ``rate_gate`` σ_v (3: 47 px/s) reads as no motion (0), one above it counts whole;
        the term is held from its last peak with an exp(−Δt / ``rate_hold``) decay (the
        estimate lags the slide's end by ~3 frames and S_O's exit reads ρ_v; the at-rest
        noise peaks are kept under the gate, not smoothed). 0 while there is no fresh fix
        (2.5 frame periods) or the centre is behind the camera.

        Measured (lockstep, render, the moving occluder, ``rate_noise`` 20): the filtered
        image speed 3.5 px/s at p50, 12 at p90, 42 at most at rest; while the occluder
        slides (3.5-5.2 s) the term is 123 px/s at p50 against the true 129, so
        ``rate_noise`` + the term covers the true image speed on 88 % of those ticks (97 %
        with ε/T). Variants, S_O entries (render moving occluder / render nominal): the hand-set
        bound alone 1 / 1 (``rate_noise`` 60); max(0, |v̂| − 3σ_v) without a hold 2 with
        ``rate_noise`` 20 (1 with 60); |v̂| + 3σ_v once above the gate, no hold, 2; this
        (gate, hold 1 s) 1 / 1; the raw estimate (max(60, |v̂|), earlier) 1 / 2.
        """
        f = self._occ_filter
        if not self._track_live(t):
            return 0.0
        c = k["R_c"].T @ (f.x - k["o_c"])
        if c[2] <= 0.0:
            return 0.0
        vc = k["R_c"].T @ f.v
        J = np.array([[self.cam.fu / c[2], 0.0, -self.cam.fu * c[0] / c[2] ** 2],
                      [0.0, self.cam.fv / c[2], -self.cam.fv * c[1] / c[2] ** 2]])
        speed = float(np.linalg.norm(J @ vc))
        self._rate_speed = speed
        gate = self.rate_gate * f.velocity_noise(self.detector_error, FRAME_PERIOD)
        held = self._rate_held[0] * float(np.exp(-(t - self._rate_held[1]) / self.rate_hold)) if self.rate_hold > 0 else 0.0
        self._rate_held = (max(speed if speed > gate else 0.0, held), t)
        return self._rate_held[0]

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None

    def _measure(self) -> None:
        sc = self.scene
        k = sc.kinematics(sc.q)
        self._kin = k
        out = self._last
        goal_top = self.goal.top()
        P = (np.array([k["p_tool"], self.goal.vertices().mean(axis=0)]) - k["o_c"]) @ k["R_c"]
        pix = self.cam.project(P)
        in_fov = bool(np.all(P[:, 2] > 0) and np.all(pix >= 0) and np.all(pix[:, 0] <= self.cam.width)
                      and np.all(pix[:, 1] <= self.cam.height))
        v_s = k["R_c"].T @ (k["J_tool"] @ sc.v)
        z2 = np.zeros(2)
        self._records = [("/vision", {
            "t": self.t, "state": self.fsm.state,
            "p_t": z2 if out is None else out.p_t, "p_g": z2 if out is None else out.p_g,
            "a_g": 0.0 if out is None else out.a_g, "p_o": z2 if out is None else out.p_o,
            "a_o": 0.0 if out is None else out.a_o,
            "occluder": np.zeros(16) if out is None else _pad8(out.occluder_poly),
            "occluder_n": 0 if out is None else len(out.occluder_poly),
            "p_t_ref": self._sa_ref[0], "p_g_ref": self._sa_ref[1], "p_o_ref": self._p_o_ref,
            "occlusion_active": bool(out is not None and out.occlusion_active),
            "fov_active": bool(out is not None and out.fov_active),
            "hidden_tool": sc.hidden(k["o_c"], k["p_tool"]), "hidden_goal": sc.hidden(k["o_c"], goal_top),
            "in_fov": in_fov, "v_m_c": self.v_m_c.copy(), "v_s_c": v_s,
            "goal_distance": float(np.linalg.norm(k["p_tool"] - goal_top)),
            "goal_reached": bool(np.linalg.norm(k["p_tool"] - goal_top) <= self.goal_radius),
            "status": "init" if out is None else out.status,
            "frame": self.frame, "vision_age_s": 0.0 if self.trackers is None else self.t - self.frame_t,
            "goal_seen": self.trackers is None or self._seen[0],
            "occluder_seen": self.trackers is None or self._seen[1],
            "rate_bound": self.servo.g.rate_noise, "noise_bound": self.servo.g.noise})]

    def record(self) -> dict[str, Any]:
        k = self._kin
        return {"t": self.t, "x_s": (k["p_tool"] - self.tool0).tolist(),
                "v_s": (k["J_tool"] @ self.scene.v).tolist(), "F_e": [0.0, 0.0, 0.0],
                "x_ref": (k["p_tool"] - self.tool0).tolist(), "contact": False}

    def extra_records(self) -> list[tuple[str, Mapping[str, Any]]]:
        recs = list(self._records)
        if hasattr(self, "_timing"):
            recs.append(("/loop/dual_arm", self._timing))
        return recs
