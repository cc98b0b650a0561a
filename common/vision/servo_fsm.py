"""The four-state machine of the visual-servoed teleoperation (Sec. 5.4, Fig. 5.4).

States: ``S_S`` setup (5.31), ``S_A`` approach (5.33), ``S_C`` conclusion (5.35),
``S_O`` occlusion (5.38). Transitions, as the thesis states them:

* S_S → S_A (5.32): ‖e_t‖ <= e_thr and ‖e_g,com‖ <= e_thr;
* S_A → S_C (5.34): ‖e_t‖ <= e_thr and a_g >= a_g,thr;
* S_C → S_S (5.36): a FoV constraint is active;
* S_A → S_O, S_C → S_O (5.37): an occlusion constraint is active;
* S_O → S_A / S_C (5.39): a straight image path from p_t to p_g exists, a_o < a_o,thr,
  no occlusion constraint is active (S_O's, and the dual-arm station also solves the next
  state's QP on those ticks: none of its rows may bind, ``DualArmSlave._exit_probe``),
  and none would bind again at once (the tool point
  and the goal centroid beyond the band ``exit_distance`` of :class:`FsmInputs` around
  the occluder's silhouette, and the occluder, by its measured motion, not closing in on
  them faster than the rows' rate bound ρ_v: ``occluder_closing``); all for ``exit_dwell``
  s, see :class:`FsmParams`,
  and a_g < a_g,thr (→ S_A) or >= (→ S_C) (the
  printed (5.39) is cut after its S_A branch; the S_C branch is its complement in a_g,
  as the text before it says "depending on the goal area").

Each state's controller is the set of tasks and weights of :data:`STATE_TASKS` (Table
5.1 weights, by name); the station builds the QP rows. References (Fig. 5.5, Sec. 5.5):
the FoV bounds sit 32/24 px inside the image, the tool's reference 80/60 px from the
FoV corner of its nearest quadrant, the goal's 400/300 px from the same corner (the
opposite quadrant), the goal's area reference a_g* = 16500 px².
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FsmInputs", "FsmParams", "STATES", "STATE_TASKS", "ServoFsm", "quadrant_references"]

STATES = ("S_S", "S_A", "S_C", "S_O")

#: tasks of each state's cost ((5.31a), (5.33a), (5.35a), (5.38a)) and its constraints
STATE_TASKS: dict[str, dict[str, tuple[str, ...]]] = {
    "S_S": {"cost": ("e_t", "e_g_com"), "constraints": ("joint_limits", "fov_goal")},
    "S_A": {"cost": ("e_t", "e_g_com", "tele", "e_phi"),
            "constraints": ("joint_limits", "fov_goal", "fov_tool", "occlusion")},
    "S_C": {"cost": ("e_g_com", "tele", "e_g_area", "e_phi"),
            "constraints": ("joint_limits", "fov_goal", "fov_tool", "occlusion")},
    "S_O": {"cost": ("pdot_t", "pdot_g_com", "tele", "e_o_com", "a_o", "v_cz"),
            "constraints": ("joint_limits", "fov_goal", "fov_tool", "occlusion")},
}


@dataclass(frozen=True)
class FsmParams:
    """Table 5.1 (weights are the normalised Q's; thresholds in px, px²)."""

    Q_t: float = 40.0 ** -2                   # px⁻² s² (times I_2)
    Q_g_com: float = 40.0 ** -2               # px⁻² s² (times I_2)
    Q_tele: float = 0.05 ** -2                # m⁻² s² (times I_3); printed 1·0.05, read as 0.05⁻² like Q_c,z
    Q_o_com: tuple[float, float] = (0.8 / 640.0 ** 2, 0.8 / 480.0 ** 2)   # px⁻²
    Q_o_area: float = 62500.0 ** -2           # px⁻⁴
    Q_c_z: float = 0.1 * 0.05 ** -2           # m⁻² s²
    #: the angle φ about z_c and the goal area have no Table 5.1 entry: chosen here
    Q_phi: float = 1.0
    Q_g_area: float = 16500.0 ** -2
    e_thr: float = 5.0                        # px
    a_g_thr: float = 14025.0                  # px²
    a_o_thr: float = 62500.0                  # px²
    a_g_ref: float = 16500.0                  # px² (Sec. 5.5)
    #: S_O is left only after (5.39) has held this long [s]. Not in the thesis: at 250 Hz
    #: the row that bound in S_A may not bind under S_O's cost, and without a dwell the
    #: machine chatters S_A <-> S_O every tick.
    exit_dwell: float = 0.2


@dataclass(frozen=True)
class FsmInputs:
    """What one transition check reads (features measured at this tick)."""

    e_t: float                # ‖p_t* − p_t‖ [px]
    e_g_com: float            # ‖p_g,com* − p_g,com‖ [px]
    a_g: float                # goal area [px²]
    a_o: float                # occluder area [px²]
    fov_active: bool          # a tool or goal FoV row binds
    occlusion_active: bool    # an occlusion row binds
    path_clear: bool          # a straight image path p_t → p_g misses the occluder
    #: image distance [px] from p_t and p_g,com (those the occluder is in front of) to its
    #: silhouette, the smaller; inf when none is (VisualServo fills it, occluder_closing and
    #: exit_distance's v_o in S_O only, and there only on ticks where the rest of (5.39)
    #: holds: only its exit reads them, after the other conditions)
    occluder_distance: float = float("inf")
    #: ρ_p + t_b (ρ_v + v_o) [px]: within it the robust row (5.19) of a point held still in
    #: the image (S_A's regulation) binds on the bounded error and the occluder's own
    #: image speed v_o (measured from successive poses) alone: the row
    #: (d − ρ_p)² − t_b (d − ρ_p)(v_o + ρ_v) >= 0 holds iff d >= ρ_p + t_b (ρ_v + v_o). S_O is
    #: not left inside it: a hysteresis between (5.37)'s entry (a row binds) and (5.39)'s
    #: exit derived from the bounds, not tuned (0: no such check)
    exit_distance: float = 0.0
    #: the occluder's own image speed [px/s] towards p_t or p_g,com (those it is in front
    #: of; the faster), from its measured motion (:func:`~.occlusion.closing_speed`), and
    #: the robust rows' rate bound ρ_v it is held to: S_O is not left while the occluder
    #: closes in faster than the rows' (5.19) unmodelled-rate bound covers (−inf, inf: no check)
    occluder_closing: float = float("-inf")
    closing_bound: float = float("inf")


@dataclass
class ServoFsm:
    """The state machine of Fig. 5.4, started in S_S; :meth:`step` returns the new state."""

    params: FsmParams = field(default_factory=FsmParams)
    state: str = "S_S"
    #: (t, from, to) of every switch
    transitions: list[tuple[float, str, str]] = field(default_factory=list)
    visited: list[str] = field(default_factory=lambda: ["S_S"])
    _clear_since: float | None = None

    def next_state(self, x: FsmInputs, t: float = 0.0) -> str:
        """The state after this tick's inputs (5.32), (5.34), (5.36), (5.37), (5.39)."""
        p, s = self.params, self.state
        if s == "S_S":
            return "S_A" if x.e_t <= p.e_thr and x.e_g_com <= p.e_thr else s
        if s in ("S_A", "S_C") and x.occlusion_active:
            return "S_O"
        if s == "S_A":
            return "S_C" if x.e_t <= p.e_thr and x.a_g >= p.a_g_thr else s
        if s == "S_C":
            return "S_S" if x.fov_active else s
        # S_O
        if self.exit_ready(x):
            if self._clear_since is None:
                self._clear_since = t
            if t - self._clear_since >= p.exit_dwell - 1e-9:
                return self.exit_target(x)
        else:
            self._clear_since = None
        return s

    def exit_ready(self, x: FsmInputs) -> bool:
        """(5.39): a straight path p_t → p_g, a_o < a_o,thr, no occlusion row binding, the
        points beyond the band ``exit_distance``."""
        return (x.path_clear and x.a_o < self.params.a_o_thr and not x.occlusion_active
                and x.occluder_distance >= x.exit_distance and x.occluder_closing <= x.closing_bound)

    def dwell_complete(self, t: float) -> bool:
        """In S_O: whether (5.39) holding at ``t`` completes ``exit_dwell`` (the machine would leave now)."""
        t0 = t if self._clear_since is None else self._clear_since
        return self.state == "S_O" and t - t0 >= self.params.exit_dwell - 1e-9

    def exit_target(self, x: FsmInputs) -> str:
        """The state S_O leaves to, by the goal's area (5.39)."""
        return "S_A" if x.a_g < self.params.a_g_thr else "S_C"

    def step(self, t: float, x: FsmInputs) -> str:
        new = self.next_state(x, t)
        if new != self.state:
            self._clear_since = None
            self.transitions.append((float(t), self.state, new))
            self.state = new
            if self.visited[-1] != new:
                self.visited.append(new)
        return self.state


def quadrant_references(p_t: np.ndarray, width: int = 640, height: int = 480,
                        margin: tuple[float, float] = (32.0, 24.0), tool_offset: tuple[float, float] = (80.0, 60.0),
                        goal_offset: tuple[float, float] = (400.0, 300.0)) -> tuple[np.ndarray, np.ndarray]:
    """Tool and goal references (Fig. 5.5): the tool's in the quadrant nearest ``p_t``.

    Offsets are from the FoV corner (``margin`` inside the image) of the tool's
    quadrant; with the defaults the goal's falls in the opposite quadrant.
    """
    lo = np.array(margin, float)
    hi = np.array([width, height], float) - lo
    right = p_t[0] > width / 2.0
    down = p_t[1] > height / 2.0
    corner = np.array([hi[0] if right else lo[0], hi[1] if down else lo[1]])
    sign = np.array([-1.0 if right else 1.0, -1.0 if down else 1.0])
    return corner + sign * np.array(tool_offset), corner + sign * np.array(goal_offset)
