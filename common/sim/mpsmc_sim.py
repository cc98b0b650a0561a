"""Sec. 3.7 reproduction: the 4-DoF planar arm under the MPSMC, scenario registry.

Each :class:`Scenario` of :data:`SCENARIOS` is one subsection of thesis Sec. 3.7 and
runs a few :class:`Variant` s of the controller on the same simulated arm (TRUE
parameters in MuJoCo; the controller knows only the ESTIMATES, see
:mod:`teleop.common.sim.plants.planar4`). Errors are measured, as in the thesis, against
the evolution of the exact desired dynamics (:class:`~teleop.common.control.mpsmc.DesiredDynamics`)
driven by the same reference and measured force.

This module computes only (no files, no plotting); ``teleop sim`` (:mod:`teleop.sim`)
writes the plots, ``summary.json`` and the MCAP log.

Tasks (Table 3.2): T0 end-effector position, M = I, D = 4 I, K = 4 I, (0.897, -0.518) ->
(2, 3) m; T1 last-link orientation, M = 1, K_d = 4, K_p = 4, -1.833 -> 0 rad; T2 third
joint position, M = I, K_d = 10 I, K_p = 10 I, (0, 2.828) -> (-1, 2.5) m. Super-twisting
k1 = 15, k2 = 50, ε = 1e-3, T_s = 4 ms. Tracking: trapezoidal velocity profile 0.6 m/s,
0.3 m/s².
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from teleop.common.control.mpsmc import (
    MPSMC,
    DesiredDynamics,
    ForbiddenBox,
    Impedance,
    JointPositionLimit,
    Limit,
    MPSMCConfig,
    OrientationTask,
    PositionTask,
    TorqueLimit,
)
from teleop.common.errors import ConfigError
from teleop.common.sim.plants.contact import Wall
from teleop.common.sim.plants.planar4 import (
    EE_FRAME,
    JOINT3_FRAME,
    Q0,
    planar4_friction_estimate,
    planar4_model,
    planar4_plant,
)

__all__ = [
    "JOINT3_TARGET",
    "Claim",
    "ORIENTATION_TARGET",
    "SCENARIOS",
    "TARGET",
    "RunResult",
    "Scenario",
    "Variant",
    "compare_with_thesis",
    "get_scenario",
    "run_scenario",
    "run_variant",
    "trapezoid",
    "two_level_controller",
]

TS = 0.004  #: controller period T_s [s]
TARGET = np.array([2.0, 3.0])  #: Task 0 target [m]
ORIENTATION_TARGET = 0.0  #: Task 1 target [rad]
JOINT3_TARGET = np.array([-1.0, 2.5])  #: Task 2 target [m]
VMAX, AMAX = 0.6, 0.3  #: trapezoidal profile [m/s], [m/s²]


def two_level_controller(config: MPSMCConfig | None = None) -> MPSMC:
    """The 4-DoF two-level set-up of the benches and tests, on the joint manifold (3.46):
    T0 the end effector's xy at :data:`TARGET`, then T1 (its z orientation at 0) with T2
    (the third joint's xy at (-1, 2.5)), 500 N m torque limits, the friction estimate.
    About a tenth of its closed-loop ticks from :data:`Q0` need the QP."""
    t0 = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy", name="T0")
    t1 = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z", name="T1")
    t2 = PositionTask(JOINT3_FRAME, Impedance(1.0, 10.0, 10.0, dim=2), "xy", name="T2")
    t0.set_reference(TARGET)
    t1.set_reference(OrientationTask.planar(ORIENTATION_TARGET))
    t2.set_reference(JOINT3_TARGET)
    return MPSMC(planar4_model(), config or MPSMCConfig(), [t0, [t1, t2]], [TorqueLimit.symmetric(500.0, 4)],
                 friction=planar4_friction_estimate())


def trapezoid(start: np.ndarray, goal: np.ndarray, vmax: float = VMAX, amax: float = AMAX) -> Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Straight-line trapezoidal-velocity reference start -> goal.

    Returns:
        t [s] -> (x_r, ẋ_r, ẍ_r), each shape like ``start``.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    L = float(np.linalg.norm(goal - start))
    u = (goal - start) / L if L > 0 else np.zeros_like(start)
    ta = vmax / amax
    if amax * ta * ta > L:  # triangular profile
        ta = np.sqrt(L / amax)
        vmax = amax * ta
    tc = (L - amax * ta * ta) / vmax
    T = 2 * ta + tc

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if t <= 0:
            s, sd, sdd = 0.0, 0.0, 0.0
        elif t < ta:
            s, sd, sdd = 0.5 * amax * t * t, amax * t, amax
        elif t < ta + tc:
            s, sd, sdd = 0.5 * amax * ta * ta + vmax * (t - ta), vmax, 0.0
        elif t < T:
            r = T - t
            s, sd, sdd = L - 0.5 * amax * r * r, amax * r, -amax
        else:
            s, sd, sdd = L, 0.0, 0.0
        return start + s * u, sd * u, sdd * u

    ref.duration = T  # type: ignore[attr-defined]
    return ref


@dataclass(frozen=True)
class Variant:
    """One controller variant of a scenario.

    Attributes:
        name: label in plots and ``summary.json``.
        config: overrides of the scenario's base :class:`MPSMCConfig` (a named
            comparison variant is in ``preset``).
        preset: name in :data:`~teleop.common.control.mpsmc.VARIANTS` applied first.
        torque_limit: |τ| bound [N m] of a :class:`TorqueLimit` (None: none).
        sliding_share: count τ_smc in the torque limit (3.68).
        joint_limits: (lower, upper) [rad] of a :class:`JointPositionLimit` (None: none).
        plant_delay: actuation delay of the simulated plant [periods].
        tracking: override the scenario's reference type (None: keep).
    """

    name: str
    preset: str = "mpsmc"
    config: dict[str, object] = field(default_factory=dict)
    torque_limit: float | None = None
    sliding_share: bool = True
    joint_limits: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    plant_delay: int = 0
    tracking: bool | None = None


@dataclass(frozen=True)
class Claim:
    """A number or statement of the thesis about a scenario, set beside a metric.

    Attributes:
        text: what the thesis says (figure and words).
        variant: the variant measured.
        metric: the :func:`run_variant` metric measured.
        thesis: the thesis's number, when it gives one (None: qualitative).
    """

    text: str
    variant: str
    metric: str
    thesis: float | None = None


@dataclass(frozen=True)
class Scenario:
    """A subsection of Sec. 3.7.

    Attributes:
        name: registry key (``"3.7.1-regulation"`` ...).
        description: one line for ``--help`` and the summary.
        variants: the compared controllers.
        tracking: trapezoidal reference (True) or set-point regulation (False).
        duration: default simulated time [s].
        wall: add the compliant wall of Sec. 3.7.2 (K_e = 100, D_e = 350, (3.81)).
        forbidden: add the forbidden box of Sec. 3.7.2 on joints 3 and 4.
    """

    name: str
    description: str
    variants: tuple[Variant, ...]
    tracking: bool = False
    duration: float = 8.0
    wall: bool = False
    forbidden: bool = False
    thesis: tuple[Claim, ...] = ()


# Contact scenario geometry (chosen so that T0 must touch the wall to approach its target
# and the redundant joints must slide around the forbidden box, as in Fig. 3.7).
WALL_Y = 2.6  #: the wall is the half-plane y >= WALL_Y (normal +y into the wall) [m]
FORBIDDEN_LO = (-4.0, -1.0, -1.0)  #: forbidden box lower corner [m]
FORBIDDEN_HI = (-1.5, 2.55, 1.0)  #: forbidden box upper corner [m]
BOX_HORIZON = 0.3  #: look-ahead of the forbidden-box constraint [s]
#: Joint limits of 3.7.3 [rad]: upper bounds on q1, q2, q3 that the unconstrained
#: motion crosses on its way (it peaks at q1 = 2.855 at 2.0 s, q3 = -1.391 at 2.4 s, and
#: ends at q2 = -0.938), with the end-effector target still reachable inside them
#: (redundancy: the orientation task T1 gives way). The earlier bounds (q2 <= -1.3,
#: q3 <= -1.25, q4 <= -0.5) left the target out of reach (206 mm final error).
JOINT_LIMITS = ((-np.inf, -np.inf, -np.inf, -np.inf), (2.75, -1.2, -1.5, np.inf))

_FULL = "mpsmc"
SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "3.7.1-regulation",
            "set-point regulation: standard impedance control vs MPSMC without ISM, without null-space sliding, full",
            (Variant("impedance", "impedance"), Variant("mpsmc-no-ism", "mpsmc-no-ism"),
             Variant("mpsmc-no-null-space", "mpsmc-no-null-space"), Variant("mpsmc", _FULL)),
            duration=8.0,
            thesis=(
                Claim("Fig. 3.3: standard impedance control keeps a steady-state error", "impedance", "ee_target_final"),
                Claim("Fig. 3.3: the MPSMC reaches the target with the desired dynamics", "mpsmc", "ee_err_final", 0.0),
                Claim("Fig. 3.6: without ISM a reaching phase (error while it lasts)", "mpsmc-no-ism", "ee_err_max"),
                Claim("Fig. 3.3: without null-space sliding an orientation error at steady state",
                      "mpsmc-no-null-space", "phi_err_final"),
            ),
        ),
        Scenario(
            "3.7.1-tracking",
            "trapezoidal tracking (0.6 m/s, 0.3 m/s^2): the same four controllers",
            (Variant("impedance", "impedance"), Variant("mpsmc-no-ism", "mpsmc-no-ism"),
             Variant("mpsmc-no-null-space", "mpsmc-no-null-space"), Variant("mpsmc", _FULL)),
            tracking=True,
            duration=10.0,
            thesis=(
                Claim("Fig. 3.5: small tracking error with the MPSMC", "mpsmc", "ee_err_max"),
                Claim("Fig. 3.5: larger error with standard impedance control", "impedance", "ee_err_max"),
            ),
        ),
        Scenario(
            "3.7.2-contact",
            "wall K_e = 100 N/m, D_e = 350 (3.81) before the target, forbidden box for joints 3-4",
            (Variant("regulation", _FULL, tracking=False), Variant("tracking", _FULL, tracking=True)),
            duration=10.0,
            wall=True,
            forbidden=True,
            thesis=(
                Claim("Fig. 3.7: the forbidden region is never entered", "regulation", "forbidden_violation", 0.0),
                Claim("Fig. 3.8: small error to the desired dynamics in contact (regulation)", "regulation",
                      "ee_err_final"),
                Claim("Fig. 3.9: small error to the desired dynamics in contact (tracking)", "tracking",
                      "ee_err_final"),
            ),
        ),
        Scenario(
            "3.7.3-saturation",
            "torque saturation at 500 N m without / with the sliding-mode share (3.68)",
            (Variant("no-share", _FULL, torque_limit=500.0, sliding_share=False, config={"clip_torque": False}),
             Variant("share", _FULL, torque_limit=500.0, sliding_share=True, config={"clip_torque": False})),
            duration=5.0,
            thesis=(
                Claim("Fig. 3.10: with the share of (3.68) the torque stays within 500 N m", "share",
                      "tau_req_max", 500.0),
                Claim("Fig. 3.10: without it the request goes far beyond the bound", "no-share", "tau_req_max"),
                Claim("Fig. 3.10: the price is an error to the unsaturated dynamics", "share", "ee_err_max"),
            ),
        ),
        Scenario(
            "3.7.3-joint-limits",
            "joint limits without / with manifold adaptation (3.69)-(3.71)",
            (Variant("no-adaptation", _FULL, config={"adaptation": False}, joint_limits=JOINT_LIMITS),
             Variant("adaptation", _FULL, config={"adaptation": True}, joint_limits=JOINT_LIMITS)),
            duration=8.0,
            thesis=(
                Claim("Fig. 3.11: with adaptation the limits hold", "adaptation", "joint_limit_violation", 0.0),
                Claim("Fig. 3.11: ... with a small impedance error (end effector at its target)", "adaptation",
                      "ee_target_final"),
                Claim("Fig. 3.11: without it erratic motion and constraint violations", "no-adaptation",
                      "joint_limit_violation"),
            ),
        ),
        Scenario(
            "3.7.4-delay",
            "two-step (8 ms) actuation delay, tracking: no delay / delay without / with prediction (3.72)-(3.77)",
            (Variant("no-delay", _FULL),
             Variant("delay", _FULL, config={"delay_steps": 2, "predict_delay": False}, plant_delay=2),
             Variant("delay-prediction", _FULL, config={"delay_steps": 2, "predict_delay": True}, plant_delay=2)),
            tracking=True,
            duration=10.0,
            thesis=(
                Claim("Fig. 3.12: without prediction a limit cycle of about +-20 N against the desired impedance",
                      "delay", "impedance_err_p2p_late", 40.0),
                Claim("Fig. 3.12: with prediction remarkably less oscillation", "delay-prediction",
                      "impedance_err_p2p_late"),
                Claim("Fig. 3.12: no delay, for comparison", "no-delay", "impedance_err_p2p_late"),
            ),
        ),
        Scenario(
            "3.7.4-delay-contact",
            "two-step (8 ms) actuation delay, regulation against the 3.7.2 wall and forbidden box: "
            "without / with prediction (Fig. 3.13)",
            (Variant("no-delay", _FULL),
             Variant("delay", _FULL, config={"delay_steps": 2, "predict_delay": False}, plant_delay=2),
             Variant("delay-prediction", _FULL, config={"delay_steps": 2, "predict_delay": True}, plant_delay=2)),
            tracking=False,
            duration=10.0,
            wall=True,
            forbidden=True,
            thesis=(
                Claim("Fig. 3.13: with prediction the contact is established robustly", "delay-prediction",
                      "force_max"),
                Claim("Fig. 3.13: ... with some deterioration of position error", "delay-prediction",
                      "ee_err_max"),
                Claim("Fig. 3.13: ... and of orientation error", "delay-prediction", "phi_err_max"),
                Claim("without prediction (for comparison)", "delay", "ee_err_max"),
                Claim("no delay (for comparison)", "no-delay", "ee_err_max"),
            ),
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    """Scenario by name.

    Raises:
        ConfigError: unknown name; the message lists the known ones.
    """
    if name not in SCENARIOS:
        raise ConfigError("scenario", f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


@dataclass
class RunResult:
    """Time series and metrics of one variant.

    Attributes:
        name: variant name.
        series: name -> array with the time (first axis) as in ``series["t"]``.
        metrics: scalar measurements (see :func:`run_variant`).
        statuses: tick counts per controller status.
        controller: ``repr`` of the controller that ran.
    """

    name: str
    series: dict[str, np.ndarray]
    metrics: dict[str, float]
    statuses: dict[str, int]
    controller: str


def _angle(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def build_controller(scenario: Scenario, variant: Variant, *, kernel: str = "numpy",
                     hierarchy: str = "cascade") -> tuple[MPSMC, PositionTask, OrientationTask, PositionTask]:
    """The controller of a variant, on the ESTIMATED model (tasks T0, T1, T2 of Table 3.2).

    ``kernel`` and ``hierarchy`` are :class:`MPSMCConfig`'s (the compiled tick, the QP
    hierarchy in one DAQP call); a bad value, or a controller the native kernel does not
    implement, is a :class:`ConfigError` on that key here.
    """
    base = MPSMCConfig(dt=TS, k1=15.0, k2=50.0, unit_eps=1e-3, fallback_damping=50.0)
    cfg = replace(base.with_variant(variant.preset), **variant.config, kernel=kernel, hierarchy=hierarchy)
    model = planar4_model()
    t0 = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy", name="T0:ee")
    t1 = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z", name="T1:phi")
    t2 = PositionTask(JOINT3_FRAME, Impedance(1.0, 10.0, 10.0, dim=2), "xy", name="T2:joint3")
    t1.set_reference(OrientationTask.planar(ORIENTATION_TARGET))
    t2.set_reference(JOINT3_TARGET)
    limits: list[Limit] = []
    if variant.torque_limit is not None:
        limits.append(TorqueLimit.symmetric(variant.torque_limit, model.nv, sliding_share=variant.sliding_share))
    if variant.joint_limits is not None:
        limits.append(JointPositionLimit(*variant.joint_limits, horizon=0.1))
    if scenario.forbidden:
        limits.append(ForbiddenBox([JOINT3_FRAME], FORBIDDEN_LO, FORBIDDEN_HI, horizon=BOX_HORIZON))
    ctrl = MPSMC(model, cfg, [t0, t1, t2], limits, friction=planar4_friction_estimate())
    return ctrl, t0, t1, t2


def run_variant(scenario: Scenario, variant: Variant, duration: float | None = None, *, kernel: str = "numpy",
                hierarchy: str = "cascade") -> RunResult:
    """Simulate one variant (``kernel``, ``hierarchy``: as :func:`build_controller`).

    Metrics (errors to the exact desired dynamics unless "target"):
        ``ee_err_max`` / ``ee_err_rms`` / ``ee_err_final`` [m]: |x - x_d| over the run,
        and its mean over the last second; ``ee_target_final`` [m]: |x - x_target| at
        the end; ``phi_err_max`` / ``phi_err_final`` [rad]: orientation to its desired
        dynamics; ``j3_err_final`` [m]; ``tau_max`` [N m]: max |τ| applied;
        ``joint_limit_violation`` [rad]; ``forbidden_violation`` [m]; ``force_max``
        [N]; ``impedance_err_rms`` / ``impedance_err_p2p_late`` [N]: the impedance
        equation M ë + D ė + K e - F of the *actual* motion (finite differences),
        RMS over the run and peak-to-peak over the second half; ``sigma_rms`` [rad/s]:
        RMS of |Σ_q| after the first second and ``sigma_max_late`` its maximum over
        the second half (the limit cycle of Sec. 3.7.4); ``step_time_p50`` /
        ``step_time_p99`` [s] of the controller.
    """
    T = scenario.duration if duration is None else float(duration)
    n = round(T / TS)
    walls = [Wall(EE_FRAME, (0.0, WALL_Y, 0.0), (0.0, 1.0, 0.0), 100.0, 350.0)] if scenario.wall else []
    plant = planar4_plant(TS, delay_steps=variant.plant_delay, walls=walls)
    plant.reset(Q0)
    ctrl, t0, t1, t2 = build_controller(scenario, variant, kernel=kernel, hierarchy=hierarchy)
    x_start = plant.site_position(EE_FRAME)[:2]
    tracking = scenario.tracking if variant.tracking is None else variant.tracking
    traj = trapezoid(x_start, TARGET) if tracking else None
    if traj is not None:
        t0.set_trajectory(traj)
    t0.set_reference(TARGET)
    d0 = DesiredDynamics(t0.impedance, x_start)
    d1 = DesiredDynamics(t1.impedance, [_angle(plant.site_rotation(EE_FRAME))])
    d2 = DesiredDynamics(t2.impedance, plant.site_position(JOINT3_FRAME)[:2])
    keys = ("t", "q", "v", "tau", "tau_req", "x", "xd", "x_des", "x_ref", "xd_ref", "xdd_ref", "phi", "phi_des", "j3", "j3_des",
            "force", "v0", "vsmc", "sigma_q", "sigma0", "residual0", "step_time")
    S: dict[str, list] = {k: [] for k in keys}
    box = ForbiddenBox([JOINT3_FRAME], FORBIDDEN_LO, FORBIDDEN_HI)
    lim = variant.joint_limits
    viol_j, viol_box = 0.0, 0.0
    statuses: dict[str, int] = {}
    for k in range(n):
        t = k * TS
        q, v = plant.q, plant.v
        f = walls[0].force[:2].copy() if walls else np.zeros(2)
        out = ctrl.step(q, v, f_ext=f, t=t)
        statuses[out.status] = statuses.get(out.status, 0) + 1
        if k == 0 and variant.plant_delay:
            plant.prime_delay(out.tau)
        x = plant.site_position(EE_FRAME)[:2]
        xr = traj(t) if traj is not None else (TARGET, np.zeros(2), np.zeros(2))
        phi = _angle(plant.site_rotation(EE_FRAME))
        j3 = plant.site_position(JOINT3_FRAME)[:2]
        for key, val in (("t", t), ("q", q), ("v", v), ("tau", plant.applied_torque if variant.plant_delay else out.tau),
                         ("tau_req", out.tau_requested), ("x", x), ("xd", plant.site_velocity(EE_FRAME)[:2]),
                         ("x_des", d0.x.copy()), ("x_ref", xr[0]), ("xd_ref", xr[1]), ("xdd_ref", xr[2]), ("phi", phi), ("phi_des", d1.x[0]), ("j3", j3),
                         ("j3_des", d2.x.copy()), ("force", f), ("v0", out.v0), ("vsmc", out.v_smc),
                         ("sigma_q", out.sigma_q), ("sigma0", out.task_sigma[0] if out.task_sigma else np.zeros(2)),
                         ("residual0", out.task_residual[0]), ("step_time", out.timings["total"])):
            S[key].append(np.array(val, dtype=float))
        if lim is not None:
            viol_j = max(viol_j, float(np.max(np.maximum(np.asarray(lim[0]) - q, q - np.asarray(lim[1])))))
        if scenario.forbidden:
            viol_box = max(viol_box, -box.signed_distance(np.r_[j3, 0.0])[0])
        plant.step(out.tau)
        d0.step(TS, *xr, force=f)
        d1.step(TS, [ORIENTATION_TARGET])
        d2.step(TS, JOINT3_TARGET)
    series = {k: np.array(vs) for k, vs in S.items()}
    # atan2 wraps the orientation into (-pi, pi]: unwrap it over time so that figures
    # and errors follow the link through a full turn instead of jumping by 2 pi
    series["phi"] = np.unwrap(series["phi"])
    return RunResult(variant.name, series, _metrics(series, variant, scenario, viol_j, viol_box), statuses, repr(ctrl))


def _metrics(s: dict[str, np.ndarray], variant: Variant, scenario: Scenario, viol_j: float, viol_box: float) -> dict[str, float]:
    t = s["t"]
    late = t >= t[-1] - 1.0
    half = t >= t[-1] / 2
    e = np.linalg.norm(s["x"] - s["x_des"], axis=1)
    ephi = np.abs(s["phi"] - s["phi_des"])
    # impedance equation of the actual motion, I = M ë + D ė + K e - F (M = 1, D = K = 4)
    xd = s["xd"]
    acc = np.gradient(xd, TS, axis=0)
    I = (acc - s["xdd_ref"]) + 4.0 * (xd - s["xd_ref"]) + 4.0 * (s["x"] - s["x_ref"]) - s["force"]
    In = np.linalg.norm(I, axis=1)
    settled = t >= min(1.0, t[-1] / 2)
    sig = np.linalg.norm(s["sigma_q"], axis=1)
    st = s["step_time"]
    return {
        "ee_err_max": float(e.max()),
        "ee_err_rms": float(np.sqrt(np.mean(e**2))),
        "ee_err_final": float(e[late].mean()),
        "ee_target_final": float(np.linalg.norm(s["x"][-1] - TARGET)),
        "phi_err_max": float(ephi.max()),
        "phi_err_final": float(ephi[late].mean()),
        "phi_final": float(s["phi"][-1]),
        "j3_err_final": float(np.linalg.norm(s["j3"][late] - s["j3_des"][late], axis=1).mean()),
        "tau_max": float(np.abs(s["tau"]).max()),
        "tau_req_max": float(np.abs(s["tau_req"]).max()),
        "joint_limit_violation": float(max(viol_j, 0.0)),
        "forbidden_violation": float(max(viol_box, 0.0)),
        "force_max": float(np.linalg.norm(s["force"], axis=1).max()),
        "impedance_err_rms": float(np.sqrt(np.mean(In[5:-5] ** 2))) if len(In) > 10 else float("nan"),
        "impedance_err_p2p_late": float(np.ptp(I[half][5:-5], axis=0).max()) if half.sum() > 10 else float("nan"),
        "sigma_rms": float(np.sqrt(np.mean(sig[settled] ** 2))),
        "sigma_max_late": float(sig[half].max()),
        "step_time_p50": float(np.percentile(st, 50)),
        "step_time_p99": float(np.percentile(st, 99)),
    }


def run_scenario(name: str, duration: float | None = None, variants: tuple[str, ...] | None = None, *,
                 kernel: str = "numpy", hierarchy: str = "cascade") -> dict[str, RunResult]:
    """Run every (or the named) variant(s) of a scenario; name -> :class:`RunResult`.

    ``kernel``, ``hierarchy``: as :func:`build_controller`; every controller is built (and
    so checked) before the first variant runs.
    """
    sc = get_scenario(name)
    chosen = [v for v in sc.variants if variants is None or v.name in variants]
    for v in chosen:  # a bad kernel or hierarchy fails before anything runs
        build_controller(sc, v, kernel=kernel, hierarchy=hierarchy)
    out = {}
    for v in chosen:
        out[v.name] = run_variant(sc, v, duration, kernel=kernel, hierarchy=hierarchy)
    if variants is not None and not out:
        raise ConfigError("variants", f"none of {variants} in {name}; known: {[v.name for v in sc.variants]}")
    return out


def compare_with_thesis(scenario: Scenario, results: dict[str, RunResult]) -> list[dict[str, object]]:
    """The scenario's :class:`Claim` s with the measured metric beside each (the ones
    whose variant ran), for ``summary.json``."""
    out: list[dict[str, object]] = []
    for c in scenario.thesis:
        if c.variant in results:
            out.append({"thesis_says": c.text, "variant": c.variant, "metric": c.metric,
                        "thesis": c.thesis, "measured": results[c.variant].metrics[c.metric]})
    return out
