"""The model predictive sliding mode controller (MPSMC) of thesis chapter 3.

Per tick (Fig. 3.1):

1. Kinematics snapshot of the estimated model at the measured state, or at the state
   predicted d periods ahead when an actuation delay is compensated (3.72)-(3.77).
2. Sliding variable Σ_q ((3.46), or (3.61)-(3.62) for task manifolds) and the
   super-twisting correction v_smc (3.55)/(4.4) with (3.80).
3. MPC layer (3.65)-(3.67): a hierarchy of QP levels on the nominal control v_0, the
   impedance task first (its unconstrained optimum is v_eq, (3.15)), then the lower
   tasks, each keeping the optimum of the levels above (3.66c); the first level holds
   the limits: torque with the sliding-mode share (3.68), joint range (3.65c), regions
   and general ``A v_0 <= b`` (3.65d). Fast path: the hierarchy is first computed in
   closed form (3.64); if that satisfies every limit row it *is* the cascade's
   solution ("in absence of constraint activation, this procedure provides the same
   result found via the standard projection approach (3.64)", Sec. 3.6.1) and no QP
   is solved.
4. Inverse dynamics (3.2): τ = B̂ (v_0 + v_smc) + n̂ + τ̂_f - Jᵀ F̂.

Safety: a tick whose first QP level cannot be solved (even after relaxing the
relaxable limits) still returns a torque, the safe command of :meth:`MPSMC.safe_command`
(estimated gravity compensation plus joint damping), with ``status="fallback"``; the
sliding manifold then restarts (new t_0) at the next good tick. Status changes are
logged on ``logging.getLogger("teleop.common.control.mpsmc.controller")``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from teleop.common.control.hqp import (
    HierarchyResult,
    Inequality,
    LeastSquares,
    Level,
    _finite,
    _svd,
    solve_hierarchy,
)
from teleop.common.control.mpsmc.config import MPSMCConfig
from teleop.common.control.mpsmc.friction import StribeckFriction
from teleop.common.control.mpsmc.limits import ControlContext, Limit, TorqueLimit
from teleop.common.control.mpsmc.prediction import DelayPredictor
from teleop.common.control.mpsmc.sliding import (
    NominalVelocity,
    SuperTwisting,
    null_space_sum,
)
from teleop.common.control.mpsmc.tasks import JointTask, Task, TaskTerms
from teleop.common.control.robot_model import Kinematics
from teleop.common.errors import ConfigError, QPError

__all__ = ["MPSMC", "STATUSES", "ControlOutput"]

log = logging.getLogger(__name__)

#: Tick statuses, best first.
STATUSES = ("ok", "degraded", "relaxed", "fallback")


@dataclass
class ControlOutput:
    """Everything one tick produced.

    Attributes:
        tau: torque to apply, shape (nv,) [N m] (clipped if ``clip_torque``).
        tau_requested: torque before clipping, shape (nv,) [N m].
        status: ``"ok"``; ``"degraded"`` (a lower-priority level failed, v_0 of the
            last good level); ``"relaxed"`` (the limits were infeasible together and
            were slack-relaxed); ``"fallback"`` (no usable QP solution: safe command).
        v0: nominal control, shape (nv,) [rad/s²].
        v_smc: sliding-mode control, shape (nv,) [rad/s²].
        sigma_q: joint sliding variable Σ_q, shape (nv,) [rad/s].
        task_sigma: Σ_i of each task (task coordinates; empty for the joint manifold
            unless requested), one array per task.
        task_residual: nominal impedance error I_i(v_0) = σ̇_i of each task (the QP
            residual; impedance equation error of Fig. 3.6), one array per task.
        task_error: e_i = x_i - x_{r,i} of each task at the evaluation state.
        qp_status: status of each QP level, in order (``"closed-form"`` for every
            level when the fast path of :meth:`MPSMC._closed_form` was used).
        qp: the :class:`~teleop.common.control.hqp.HierarchyResult` of the cascade (primal,
            per-level statuses, multipliers keyed by limit/task name), or None when the
            closed-form fast path was used (then no limit is active: every inequality
            multiplier is zero).
        saturated: whether clipping changed the torque.
        timings: seconds spent in ``model``, ``sliding``, ``qp`` and ``total``.
        message: reason of a non-ok status.
    """

    tau: np.ndarray
    tau_requested: np.ndarray
    status: str
    v0: np.ndarray
    v_smc: np.ndarray
    sigma_q: np.ndarray
    task_sigma: tuple[np.ndarray, ...]
    task_residual: tuple[np.ndarray, ...]
    task_error: tuple[np.ndarray, ...]
    qp_status: tuple[str, ...]
    saturated: bool
    qp: HierarchyResult | None = None
    timings: dict[str, float] = field(default_factory=dict)
    message: str = ""


class MPSMC:
    """Model predictive sliding mode controller on an estimated :class:`RobotModel`.

    Args:
        model: the controller's *estimated* model (never the plant's true one).
        config: validated :class:`MPSMCConfig`.
        tasks: hierarchy levels, highest priority first. Each element is a task or a
            sequence of tasks sharing one QP level (weighted by their ``weight``). The
            first task of the first level is the impedance task: it receives the
            external force of :meth:`step`.
        limits: constraints of the first level (torque, joint range, regions, A v_0 <= b).
        friction: estimated joint friction added to n̂ (None: no friction model).

    Raises:
        ConfigError: inconsistent tasks/limits/gains with the model, unknown solver.
    """

    def __init__(
        self,
        model,
        config: MPSMCConfig,
        tasks: Sequence[Task | Sequence[Task]],
        limits: Sequence[Limit] = (),
        friction: StribeckFriction | None = None,
    ) -> None:
        if not isinstance(config, MPSMCConfig):
            raise ConfigError("config", f"must be an MPSMCConfig, got {type(config).__name__}")
        self.model = model
        self.config = config
        nv = model.nv
        self.nv = nv
        levels: list[tuple[Task, ...]] = []
        for k, lv in enumerate(tasks):
            group = (lv,) if isinstance(lv, Task) else tuple(lv)
            if not group or not all(isinstance(t, Task) for t in group):
                raise ConfigError(f"tasks[{k}]", "each level must be a Task or a non-empty sequence of Tasks")
            levels.append(group)
        if not levels:
            raise ConfigError("tasks", "need at least the impedance task")
        self.levels: tuple[tuple[Task, ...], ...] = tuple(levels)
        self.tasks: tuple[Task, ...] = tuple(t for g in levels for t in g)
        self.impedance_task: Task = self.tasks[0]
        self.limits: tuple[Limit, ...] = tuple(limits)
        for lim in self.limits:
            if not isinstance(lim, Limit):
                raise ConfigError("limits", f"not a Limit: {lim!r}")
        names = [t.name for t in self.tasks] + [lim.name for lim in self.limits]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError("tasks", f"task and limit names must be unique (QP multiplier keys); repeated: {dup}")
        for t_ in self.tasks:
            if isinstance(t_, JointTask) and t_._S.shape[1] != nv:
                raise ConfigError(t_.name, f"joint task built for nv={t_._S.shape[1]}, model has nv={nv}")
        if friction is not None and friction.n != nv:
            raise ConfigError("friction", f"has {friction.n} joints, model has nv={nv}")
        self.friction = friction
        for key in ("k1", "k2", "fallback_damping"):
            g = getattr(config, key)
            if isinstance(g, tuple) and len(g) != nv:
                raise ConfigError(key, f"has {len(g)} entries, model has nv={nv}")
        try:
            from teleop.common.control.qp_backends import get_backend

            get_backend(config.qp_solver)
        except QPError as exc:
            raise ConfigError("qp_solver", str(exc)) from exc
        except ImportError:  # pragma: no cover - registry module absent
            pass
        self._lex = None
        if config.hierarchy == "daqp":  # fail here, not at the first QP tick
            self._lexqp()
        self._sta = SuperTwisting(config.k1, config.k2, nv, config.dt, config.unit_eps, config.smc_law)
        self._nominal = NominalVelocity(nv, config.dt)
        self._predictor = (
            DelayPredictor(nv, config.delay_steps, config.dt) if config.predict_delay else None
        )
        # bounds used by the clip and the safe command
        lo = -np.asarray(model.effort, dtype=float)
        hi = np.asarray(model.effort, dtype=float)
        for lim in self.limits:
            if isinstance(lim, TorqueLimit):
                lo, hi = np.maximum(lo, lim.lower), np.minimum(hi, lim.upper)
        self._tau_lo, self._tau_hi = lo, hi
        self._damping = np.broadcast_to(np.asarray(config.fallback_damping, dtype=float), (nv,)).copy()
        lam = config.lower_task_damping
        self._damping_A = lam * np.eye(nv) if lam > 0 else None
        self._zeros = np.zeros(nv)
        self._zeros.flags.writeable = False
        self._eye = np.eye(nv)
        self._closed_form_status = ("closed-form",) * len(self.levels)
        self._started = False
        self._restart = False
        self._t = 0.0
        self._sigma0: list[np.ndarray] = []
        self._res_int: list[np.ndarray] = []
        self._sigma_int: list[np.ndarray] = []
        self._delta_prev = np.zeros(nv)
        self._last_status = "ok"
        self.status_counts: dict[str, int] = {s: 0 for s in STATUSES}
        self._native = None
        if config.kernel == "native":  # fail here, not at the first tick
            from teleop.common.control.mpsmc.native import NativeKernel

            self._native = NativeKernel(self)

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, v: np.ndarray, t: float = 0.0) -> None:
        """Start (or restart) the controller at the measured state: t_0 := t.

        Σ_q(t_0) = 0, the super-twisting integral and the adaptation integrals are
        zeroed, σ_i(t_0) are taken at the next :meth:`step`, commands in flight are
        forgotten.
        """
        self._nominal.reset(np.asarray(v, dtype=float))
        self._sta.reset()
        if self._predictor is not None:
            self._predictor.reset()
        self._sigma0 = []
        self._res_int = [np.zeros(t_.dim) for t_ in self.tasks]
        self._sigma_int = [np.zeros(t_.dim) for t_ in self.tasks]
        self._delta_prev = np.zeros(self.nv)
        self._t = float(t)
        self._started = True
        self._restart = False

    @property
    def time(self) -> float:
        """Controller clock [s] (t_0 + ticks · T_s unless :meth:`step` is given t)."""
        return self._t

    def safe_command(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The fallback torque: ĝ(q) - D_safe q̇, clipped to the torque bounds.

        Gravity compensation from the *estimated* model plus joint damping
        (``fallback_damping``): the arm is held up and brakes, with no task, no
        sliding mode and no QP. Shape (nv,) [N m].
        """
        kin = self.model.compute(q, v)
        tau = np.asarray(kin.g) - self._damping * np.asarray(v, dtype=float)
        return np.clip(tau, self._tau_lo, self._tau_hi)

    # ------------------------------------------------------------------- tick
    def step(
        self,
        q: np.ndarray,
        v: np.ndarray,
        f_ext: np.ndarray | None = None,
        t: float | None = None,
        f_virtual: np.ndarray | None = None,
    ) -> ControlOutput:
        """Compute the torque of one tick.

        Args:
            q: measured joint positions, shape (nq,) [rad].
            v: measured joint velocities, shape (nv,) [rad/s].
            f_ext: external force on the robot at the impedance task's frame, in that
                task's coordinates, shape (m_0,) [N] (e.g. F_h of (4.5)); None = 0.
                It enters the desired impedance and is cancelled by the inverse
                dynamics (3.2).
            t: time of the measurement [s]; default: previous + T_s.
            f_virtual: a force that enters the desired impedance only, in the same
                coordinates, shape (m_0,) [N]: it does not act on the arm, so it is not
                cancelled by (3.2) (e.g. the haptic feedback -k_f F_e^d of the master
                impedance (4.5)); None = 0.

        Returns:
            :class:`ControlOutput`.

        Raises:
            ModelError: non-finite or mis-shaped state.
            ConfigError: bad force shape.
        """
        cfg = self.config
        t_start = time.perf_counter()
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        if not self._started or self._restart:
            self.reset(q, v, self._t if t is None else t)
        if t is not None:
            self._t = float(t)
        self.impedance_task.set_force(f_ext)
        f_meas = self.impedance_task.force.copy()
        if f_virtual is not None:
            self.impedance_task.set_force(f_meas + np.asarray(f_virtual, dtype=float).reshape(-1))

        # 1. snapshot (measured or predicted, (3.74))
        if self._predictor is not None:
            qe, ve, v_sigma = self._predictor.predict(q, v)
            t_eval = self._t + cfg.delay_steps * cfg.dt
        else:
            qe, ve, v_sigma = q, v, v
            t_eval = self._t
        if cfg.kernel == "native" and cfg.closed_form_fast_path:
            out, kin = self._native_tick(qe, ve, v_sigma, t_eval, f_meas, t_start)
            if out is not None:
                return out
        else:
            kin = self.model.compute(qe, ve)
        return self._tick(q, v, ve, v_sigma, t_eval, kin, f_meas, t_start)

    def _tick(
        self, q: np.ndarray, v: np.ndarray, ve: np.ndarray, v_sigma: np.ndarray, t_eval: float, kin,
        f_meas: np.ndarray, t_start: float,
    ) -> ControlOutput:
        """Steps 1 (task terms) to 4 of :meth:`step` on the numpy path, from the snapshot."""
        cfg = self.config
        terms: list[list[TaskTerms]] = [[task.terms(kin, t_eval) for task in g] for g in self.levels]
        flat = [tt for g in terms for tt in g]
        if not self._sigma0:
            self._sigma0 = [tt.sigma0_rate.copy() for tt in flat]
        t_model = time.perf_counter()

        # 2. sliding variable and v_smc
        delta = v_sigma - self._nominal.value
        task_sigma: tuple[np.ndarray, ...] = ()
        if not cfg.sliding:
            s = np.zeros(self.nv)
            v_smc = np.zeros(self.nv)
        elif cfg.manifold == "joint":
            s = delta
            v_smc = self._sta.control(s)
        else:
            s, task_sigma = self._task_manifold(terms, delta)
            v_smc = self._sta.control(s)
        t_sliding = time.perf_counter()

        # 3. MPC layer
        B = kin.M
        bias = kin.h if self.friction is None else kin.h + self.friction.torque(ve)
        bias = bias - flat[0].J.T @ f_meas
        tau_smc = B @ v_smc
        ctx = ControlContext(kin, cfg.dt, B, bias, tau_smc)
        v0, qp_status, status, message, qp_result = self._solve(terms, ctx)
        t_qp = time.perf_counter()

        if status == "fallback":
            tau_req = self.safe_command(q, v)
            tau = tau_req
            v_out = np.zeros(self.nv)
            v_smc_out = np.zeros(self.nv)
            v0_out = np.zeros(self.nv)
            residuals = tuple(np.zeros(t_.dim) for t_ in self.tasks)
            self._restart = True
        else:
            v_out = v0 + v_smc
            tau_req = B @ v_out + bias
            # np.clip(tau_req, lo, hi) without its Python wrapper (same ufuncs, same result)
            tau = np.minimum(np.maximum(tau_req, self._tau_lo), self._tau_hi) if cfg.clip_torque else tau_req
            v0_out, v_smc_out = v0, v_smc
            residuals = tuple(tt.residual(v0) for tt in flat)
            for k, r in enumerate(residuals):
                self._res_int[k] += cfg.dt * r
            self._nominal.advance(v0)
            if cfg.sliding:
                self._sta._advance_controlled(s)  # u(s) of control(s) above
            if self._predictor is not None:
                self._predictor.push(v0, v_out)
        self._t += cfg.dt
        self.status_counts[status] += 1
        if status != self._last_status:
            (log.info if status == "ok" else log.warning)(
                "MPSMC status %s -> %s at t=%.3f s%s", self._last_status, status, self._t - cfg.dt,
                f": {message}" if message else "",
            )
            self._last_status = status
        t_end = time.perf_counter()
        return ControlOutput(
            tau=tau,
            tau_requested=tau_req,
            status=status,
            v0=v0_out,
            v_smc=v_smc_out,
            sigma_q=s,
            task_sigma=task_sigma,
            task_residual=residuals,
            task_error=tuple(tt.e for tt in flat),
            qp_status=qp_status,
            saturated=bool((tau != tau_req).any()),
            qp=qp_result,
            timings={
                "model": t_model - t_start,
                "sliding": t_sliding - t_model,
                "qp": t_qp - t_sliding,
                "total": t_end - t_start,
            },
            message=message,
        )

    def _native_tick(
        self, qe: np.ndarray, ve: np.ndarray, v_sigma: np.ndarray, t_eval: float, f_meas: np.ndarray,
        t_start: float,
    ) -> tuple[ControlOutput | None, Kinematics | None]:
        """The closed-form tick in one compiled call (``kernel = "native"``), from the model's
        terms at (qe, ve): ``(output, None)``, or ``(None, kin)`` when the closed form is not
        finite or fails a limit row that DAQP did not settle (then :meth:`_tick` runs the QP
        cascade from ``kin``, the snapshot of the same terms; the kernel has changed no state)."""
        nat = self._native
        if nat is None or nat.config is not self.config or nat.limits is not self.limits:
            from teleop.common.control.mpsmc.native import NativeKernel

            nat = self._native = NativeKernel(self)
        return nat.tick(self, qe, ve, v_sigma, t_eval, f_meas, t_start)

    # ---------------------------------------------------------------- helpers
    def _task_manifold(self, terms: list[list[TaskTerms]], delta: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Σ_q of (3.61)-(3.62) from the task manifolds (see :mod:`.sliding`).

        Each task keeps the full integral manifold Σ_i = ∫ M_i J_i (q̈ - v_0) dτ,
        accumulated as Σ_i += M_i J_i Δδ with Δδ the change of δ = q̇ - q̇_0 over the
        last period (zero for the nominal plant, whatever J does inside the period).
        The impedance manifold then adds [no ISM] σ_0(t_0) + [no adaptation] ∫ I_0(v_0).
        """
        cfg = self.config
        d_delta = delta - self._delta_prev
        self._delta_prev = delta
        Js, ws, sig = [], [], []
        k = 0
        for li, (group, gterms) in enumerate(zip(self.levels, terms)):
            Jl, wl = [], []
            for task, tt in zip(group, gterms):
                self._sigma_int[k] += task.impedance.M @ (tt.J @ d_delta)
                Sigma = self._sigma_int[k].copy()
                if k == 0:
                    if not cfg.ism:
                        Sigma = Sigma + self._sigma0[0]
                    if not cfg.adaptation:
                        Sigma = Sigma + self._res_int[0]
                sig.append(Sigma)
                Jl.append(tt.J)
                wl.append(task.impedance.M_inv @ Sigma)
                k += 1
            if li == 0 or cfg.null_space_sliding:
                Js.append(np.vstack(Jl) if len(Jl) > 1 else Jl[0])
                ws.append(np.concatenate(wl) if len(wl) > 1 else wl[0])
        return null_space_sum(Js, ws, cfg.pinv_rcond), tuple(sig)

    def _levels(self, terms: list[list[TaskTerms]], ineqs: list[Inequality], soft: list[Inequality]) -> list[Level]:
        out = []
        if soft:
            hard = [i for i in ineqs]
            out.append(Level(objectives=[], constraints=hard, soft=soft, name="relaxed-limits"))
            ineqs = []
        for li, (group, gterms) in enumerate(zip(self.levels, terms)):
            objs = [task.objective(tt) for task, tt in zip(group, gterms)]
            if li > 0 and self._damping_A is not None:
                objs.append(LeastSquares(self._damping_A, self._zeros, 1.0, f"{objs[0].name}.damping"))
            out.append(
                Level(
                    objectives=objs,
                    constraints=list(ineqs) if li == 0 else [],
                    soft=[],
                    name="+".join(t_.name for t_ in group),
                )
            )
        return out

    def _hqp(self, levels: list[Level]) -> HierarchyResult:
        if self.config.hierarchy == "daqp":
            return self._lexqp().solve(levels, self.nv)
        return solve_hierarchy(levels, self.nv, solver=self.config.qp_solver, regularization=self.config.qp_regularization)

    def _lexqp(self):
        """The DAQP hierarchy solver of ``hierarchy = "daqp"``, made on first use (also for a
        config replaced after construction); ConfigError("hierarchy") without daqp."""
        if self._lex is None:
            from teleop.common.control.lexqp import LexicographicHQP

            try:
                self._lex = LexicographicHQP()
            except QPError as exc:
                raise ConfigError("hierarchy", str(exc)) from exc
        return self._lex

    def _closed_form(self, terms: list[list[TaskTerms]]) -> np.ndarray:
        """The hierarchy without inequalities, in closed form (3.64)/(2.1).

        Level by level, v ← v + (Ā P)⁺_ε (b̄ - Ā v), P ← P - (Ā P)⁺ (Ā P), with Ā, b̄ the
        level's objectives stacked with their weights (and the lower-task damping
        rows) and ⁺_ε the same ε-regularised least squares as the QP levels. When this v
        satisfies every limit row it is the optimum of every level of the cascade
        (3.65)-(3.67) too (a feasible point that attains each level's unconstrained
        optimum), which is the thesis's remark after (3.67).
        """
        eps = self.config.qp_regularization
        v = P = None  # v = 0 and P = I before the first level
        last = len(self.levels) - 1
        damping = self._damping_A
        for li, (group, gterms) in enumerate(zip(self.levels, terms)):
            rows, rhs = [], []
            for task, tt in zip(group, gterms):
                w = task.weight
                if w == 1.0:
                    rows.append(tt.A)
                    rhs.append(tt.b)
                else:
                    sw = math.sqrt(w)
                    rows.append(sw * tt.A)
                    rhs.append(sw * tt.b)
            if li > 0 and damping is not None:
                rows.append(damping)
                rhs.append(self._zeros)
            A = np.concatenate(rows) if len(rows) > 1 else rows[0]
            b = np.concatenate(rhs) if len(rhs) > 1 else rhs[0]
            AP = A if P is None else A @ P
            # one SVD gives both the ε-regularised step and the new null space
            U, S, Vt = _svd(AP, full_matrices=False)
            if not (S.size and S[-1] > 1e-9 * S[0]):  # S is descending: else full rank
                r = int(np.count_nonzero(S > 1e-9 * S[0])) if S.size and S[0] > 0 else 0
                U, S, Vt = U[:, :r], S[:r], Vt[:r]  # directions of numerical rank only
            V = Vt.T
            if v is None:
                v = V @ ((S / (S * S + eps)) * (U.T @ b))
            else:
                v = v + V @ ((S / (S * S + eps)) * (U.T @ (b - A @ v)))
            if li < last:
                P = (self._eye if P is None else P) - V @ Vt
        return v

    def _solve(
        self, terms: list[list[TaskTerms]], ctx: ControlContext
    ) -> tuple[np.ndarray, tuple[str, ...], str, str, HierarchyResult | None]:
        """Run the hierarchy; return (v_0, level statuses, tick status, message, QP result)."""
        built: dict[int, Inequality | None] = {}
        if self.config.closed_form_fast_path:
            v = self._closed_form(terms)
            if _finite(v):
                for k, lim in enumerate(self.limits):
                    ok = lim._satisfied(ctx, v)  # the usual limits check v without rows
                    if ok is None:
                        ineq = built[k] = lim.inequality(ctx)
                        ok = ineq is None or bool((ineq.G @ v <= ineq.h).all())
                    if not ok:
                        break
                else:
                    return v, self._closed_form_status, "ok", "", None
        hard, relaxable = [], []
        for k, lim in enumerate(self.limits):
            ineq = built[k] if k in built else lim.inequality(ctx)
            if ineq is None:
                continue
            (relaxable if lim.relaxable else hard).append(ineq)
        res = self._hqp(self._levels(terms, hard + relaxable, []))
        statuses = tuple(lv.status for lv in res.levels)
        first_ok = bool(res.levels) and res.levels[0].status == "optimal"
        x_ok = res.x is not None and np.all(np.isfinite(res.x))
        if first_ok and x_ok:
            if all(s_ == "optimal" for s_ in statuses):
                return np.asarray(res.x, dtype=float), statuses, "ok", "", res
            bad = [f"{lv.name}: {lv.status}" for lv in res.levels if lv.status != "optimal"]
            return np.asarray(res.x, dtype=float), statuses, "degraded", "; ".join(bad), res
        why = f"level 0 {res.levels[0].status if res.levels else 'missing'}"
        if self.config.relax_infeasible and relaxable:
            res2 = self._hqp(self._levels(terms, hard, relaxable))
            st2 = tuple(lv.status for lv in res2.levels)
            if len(res2.levels) > 1 and all(s_ == "optimal" for s_ in st2[:2]) and res2.x is not None and np.all(np.isfinite(res2.x)):
                return np.asarray(res2.x, dtype=float), st2, "relaxed", why + "; limits slack-relaxed", res2
            why += f"; relaxed retry: {st2}"
        return np.zeros(self.nv), statuses, "fallback", why, res

    def __repr__(self) -> str:
        return (
            f"MPSMC(model={self.model!r}, config={self.config!r}, "
            f"levels={[[t.name for t in g] for g in self.levels]}, limits={list(self.limits)!r}, "
            f"friction={self.friction!r})"
        )
