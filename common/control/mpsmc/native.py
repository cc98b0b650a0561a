"""The opt-in compiled closed-form tick of the MPSMC (``MPSMCConfig.kernel = "native"``).

The numpy path of :meth:`MPSMC.step <teleop.common.control.mpsmc.controller.MPSMC.step>`
spends about 150 numpy calls of 1-5 µs per tick after the pinocchio snapshot. This
module packs the controller once into the C kernel ``_kernel.c`` (built by
``pip install -e .``) and calls it once per tick with the snapshot's arrays. The
kernel fuses:

* the task terms A_i = M_i J_i, b_i = M_i (ẍ_r - J̇_i q̇) - D_i ė_i - K_i e_i + F_i (3.59)/(3.79);
* the sliding variable: Σ_q = q̇ - q̇_0 (3.46)/(4.3) on the joint manifold (the stations'
  controller), or on the task manifold of Sec. 3.7 each Σ_i += M_i J_i Δδ and Σ_q from the
  levels' null-space recursion (3.61)-(3.62) (:func:`~.sliding.null_space_sum`, one SVD per
  level); then the super-twisting law (3.55)/(4.4) with (3.80);
* the friction estimate (3.78) and the bias n̂ + τ̂_f - J_0ᵀ F̂ of (3.2);
* the closed-form hierarchy (3.64)/(2.1), one LAPACK ``dgesdd`` per level (the routine
  and workspace of the numpy path's :func:`~teleop.common.control.hqp._svd`);
* the torque (3.65b)/(3.68), joint-range (3.65c) and forbidden-box rows checked on that v_0;
* τ = B̂ (v_0 + v_smc) + bias (3.2), clipped, and the state updates.

What stays in Python: pinocchio's algorithms (:meth:`RobotModel.compute_views`: the same
``computeAllTerms`` as :meth:`RobotModel.compute`, with B(q), n(q, q̇) and the frame terms
handed to the kernel as views into pinocchio's data, no snapshot copied; the kernel makes
B(q) symmetric from its upper triangle as ``compute()`` does), the task references,
``log3`` of the orientation error (pinocchio), the delay prediction (3.72)-(3.77), and
every tick whose closed form fails a limit row: the kernel then changes nothing and the
numpy tick runs the QP cascade (3.65)-(3.67) from :meth:`RobotModel.snapshot` of the same
terms. With ``hierarchy = "daqp"`` such a tick stays here instead: the kernel
writes the lifted hierarchy of :mod:`~teleop.common.control.lexqp` (the limit rows of
``inequality()``, each level's objective rows and lower-task damping) into the arrays
bound with ``bind_qp``, one DAQP call solves it, and ``finish(v_0)`` completes the tick
(torque, residuals, state); only a hierarchy DAQP reports infeasible or unsolved, or
whose answer fails the check of :meth:`~teleop.common.control.lexqp.LexicographicHQP.run`,
goes to the numpy tick (and its slack-relaxed retry). Results equal the numpy path to rounding (tests/test_native_kernel.py),
not bit for bit: the default stays ``"numpy"``, which the lockstep golden digests pin.

Supported: tasks :class:`PositionTask`, :class:`OrientationTask`, :class:`JointTask`
(exact types), limits :class:`TorqueLimit`, :class:`JointPositionLimit` and
:class:`ForbiddenBox` (exact types; the box's row per frame is its separating face's),
manifold ``"joint"`` or ``"task"`` (Sec. 3.7's, with or without ISM, adaptation and
null-space sliding), either super-twisting law, with or without sliding, friction and
delay prediction. Anything else raises :class:`ConfigError` on ``kernel``. Tasks,
impedances, weights and limits are packed when the controller is built (and again when
``config`` or ``limits`` is replaced); references and forces are read every tick.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
from teleop.common.control.mpsmc.controller import ControlOutput
from teleop.common.control.mpsmc.controller import log as _log
from teleop.common.control.mpsmc.limits import ForbiddenBox, JointPositionLimit, TorqueLimit
from teleop.common.control.mpsmc.tasks import JointTask, OrientationTask, PositionTask
from teleop.common.control.robot_model import RobotModel
from teleop.common.errors import ConfigError

__all__ = ["NativeKernel", "available"]

_KINDS = {PositionTask: 0, OrientationTask: 1, JointTask: 2}
_LIMITS = {TorqueLimit: 0, JointPositionLimit: 1, ForbiddenBox: 2}
_MAXBF = 4  # frames of one forbidden box
_MAXNV, _MAXM, _MAXT, _MAXL, _MAXLIM = 12, 12, 6, 4, 4


def _module():
    """The compiled module, or ConfigError("kernel") saying how to build it."""
    try:
        from teleop.common.control.mpsmc import _kernel
    except ImportError as exc:
        raise ConfigError(
            "kernel",
            "'native' needs the compiled MPSMC tick teleop.common.control.mpsmc._kernel, which is not built "
            f"in this installation ({exc}); build it with `pip install -e .` (or ./dev setup), which compiles "
            "common/control/mpsmc/_kernel.c with the C compiler, or use kernel = 'numpy'",
        ) from exc
    return _kernel


def available() -> bool:
    """Whether the compiled kernel can be imported here."""
    try:
        _module()
    except ConfigError:
        return False
    return True


class NativeKernel:
    """One controller packed for the compiled kernel.

    Args:
        ctrl: the :class:`~teleop.common.control.mpsmc.controller.MPSMC` it serves.

    Raises:
        ConfigError: ``kernel``: the module is not built, or the controller uses
            something the kernel does not implement (named in the message).
    """

    def __init__(self, ctrl) -> None:
        mod = _module()
        cfg = ctrl.config
        nv = ctrl.nv
        why = []
        if cfg.manifold not in ("joint", "task"):
            why.append(f"manifold {cfg.manifold!r} (only 'joint' and 'task')")
        if not isinstance(ctrl.model, RobotModel):
            why.append(f"model {type(ctrl.model).__name__} (only RobotModel)")
        if ctrl.model.nq != nv:
            why.append("nq != nv")
        if nv > _MAXNV:
            why.append(f"nv = {nv} > {_MAXNV}")
        if len(ctrl.tasks) > _MAXT or len(ctrl.levels) > _MAXL:
            why.append(f"{len(ctrl.tasks)} tasks in {len(ctrl.levels)} levels (at most {_MAXT} in {_MAXL})")
        for t in ctrl.tasks:
            if type(t) not in _KINDS:
                why.append(f"task {t.name!r} of type {type(t).__name__}")
            elif t.dim > _MAXM:
                why.append(f"task {t.name!r} of dimension {t.dim} > {_MAXM}")
        if len(ctrl.limits) > _MAXLIM:
            why.append(f"{len(ctrl.limits)} limits (at most {_MAXLIM})")
        for lim in ctrl.limits:
            if type(lim) not in _LIMITS:
                why.append(f"limit {lim.name!r} of type {type(lim).__name__}")
            elif type(lim) is JointPositionLimit and lim.lower.shape != (nv,):
                why.append(f"limit {lim.name!r} with bounds of shape {lim.lower.shape}")
            elif type(lim) is ForbiddenBox and not 1 <= len(lim.frames) <= _MAXBF:
                why.append(f"limit {lim.name!r} on {len(lim.frames)} frames (1 to {_MAXBF})")
        if why:
            raise ConfigError("kernel", "the native kernel does not implement: " + "; ".join(why) + "; use kernel = 'numpy'")
        ip: list[int] = [nv, len(ctrl.tasks), len(ctrl.levels), int(cfg.sliding),
                         0 if cfg.smc_law == "unit_vector" else 1, int(cfg.clip_torque), int(ctrl.friction is not None),
                         len(ctrl.limits)]
        dp: list[float] = [cfg.qp_regularization, cfg.dt, cfg.unit_eps, cfg.lower_task_damping]
        sta = ctrl._sta
        for a in (sta.k1, sta.k2, ctrl._tau_lo, ctrl._tau_hi):
            dp += np.asarray(a, dtype=float).tolist()
        fr = ctrl.friction
        if fr is not None:
            dp.append(float(fr.smoothing))
            for a in (fr.viscous, fr.coulomb, fr._drop, fr._neg_alpha):
                dp += np.asarray(a, dtype=float).tolist()
        out_len = 5 * nv  # the outputs: 5 vectors of nv, 3 of each task's dimension
        for li, group in enumerate(ctrl.levels):
            for t in group:
                kind = _KINDS[type(t)]
                idx = t.joints if kind == 2 else t.axes
                ip += [kind, t.dim, li, *[int(i) for i in idx]]
                dp.append(t.weight)
                for X in (t.impedance.M, t.impedance.D, t.impedance.K):
                    dp += np.asarray(X, dtype=float).ravel().tolist()
                out_len += 3 * t.dim
        for lim in ctrl.limits:
            if type(lim) is TorqueLimit:
                ip += [0, int(lim.sliding_share)]
                dp.append(0.0)
            elif type(lim) is ForbiddenBox:
                ip += [2, len(lim.frames)]
                dp.append(lim.horizon)
            else:
                ip += [1, 0]
                dp.append(lim.horizon)
            dp += np.asarray(lim.lower, dtype=float).tolist() + np.asarray(lim.upper, dtype=float).tolist()
        #: the task manifold (3.61)-(3.62): its state (ctrl._delta_prev, ctrl._sigma_int) is
        #: handed to every step and finish
        self._tman = cfg.manifold == "task"
        self._ism = bool(cfg.ism)
        ip += [int(self._tman), int(cfg.null_space_sliding), int(cfg.ism), int(cfg.adaptation)]
        dp.append(cfg.pinv_rcond)
        if self._tman:
            for group in ctrl.levels:
                for t in group:
                    dp += np.asarray(t.impedance.M_inv, dtype=float).ravel().tolist()
                    out_len += t.dim
        self._k = mod.Kernel(np.array(ip, dtype=np.int32), np.array(dp, dtype=np.float64))
        if self._k.out_len != out_len:  # pragma: no cover - layout mismatch between the two sides
            raise ConfigError("kernel", f"native layout mismatch: {self._k.out_len} != {out_len}")
        self.out_len = out_len
        self.config = cfg
        self.limits = ctrl.limits
        self._tasks = tuple((t, _KINDS[type(t)]) for t in ctrl.tasks)
        # the frames the tasks read, each once (RobotModel.compute_views), and each task's index
        model = ctrl.model
        box_frames = [f for lim in ctrl.limits if type(lim) is ForbiddenBox for f in lim.frames]
        fids = list(dict.fromkeys([model.frame_id(t.frame) for t, kind in self._tasks if kind != 2]
                                  + [model.frame_id(f) for f in box_frames]))
        self._model = model
        self._fids = tuple(fids)
        self._frame_of = tuple(fids.index(model.frame_id(t.frame)) if kind != 2 else -1 for t, kind in self._tasks)
        #: the forbidden boxes' frames, in limit order, as indices into the frames read
        self._box_frames = tuple(fids.index(model.frame_id(f)) for f in box_frames)
        self._dims = tuple(t.dim for t in ctrl.tasks)
        #: ticks this kernel computed (the others ran the numpy tick)
        self.ticks = 0
        #: of those, ticks whose closed form failed a limit row, solved by DAQP
        self.qp_ticks = 0
        self._lex = self._lay = None
        if cfg.hierarchy == "daqp":
            from teleop.common.control.lexqp import LiftedLayout

            self._lex = ctrl._lexqp()
            damp = nv if cfg.lower_task_damping > 0 else 0
            sizes = tuple((sum(t.dim for t in g) + (damp if li > 0 else 0), 0) for li, g in enumerate(ctrl.levels))
            m_in = sum(len(lim.frames) if type(lim) is ForbiddenBox else 2 * nv for lim in ctrl.limits)
            self._lay = LiftedLayout(nv, 0, m_in, sizes)
            self._k.bind_qp(self._lay.A, self._lay.bu, self._lay.bl)
            if self._k.qp_rows != self._lay.m_in + sum(a for a, _ in sizes):  # pragma: no cover - layout mismatch
                raise ConfigError("kernel", f"native QP layout mismatch: {self._k.qp_rows} rows")
            self._names = tuple("+".join(t.name for t in g) for g in ctrl.levels)

    def tick(self, ctrl, qe_in, ve_in, v_sigma, t_eval, f_meas, t_start):
        """One closed-form tick at the (measured or predicted) state ``qe_in``, ``ve_in``.

        Computes the model's terms (:meth:`RobotModel.compute_views`: pinocchio's data read
        in place, no snapshot) and runs the kernel on them. Returns ``(ControlOutput,
        None)``, having advanced the controller's clock, status counts and predictor as
        ``_tick`` does; or ``(None, kin)`` to run the numpy tick on ``kin``, the snapshot
        of the same terms (the kernel has changed no state).

        Raises:
            ModelError: non-finite or mis-shaped state.
        """
        model = self._model
        qe, ve, M, h, frames = model.compute_views(qe_in, ve_in, self._fids)
        t_k = time.perf_counter()
        args = [M, h, qe, ve, v_sigma, f_meas, ctrl._nominal.value, ctrl._sta.integral]
        res_int = ctrl._res_int
        frame_of = self._frame_of
        for k, (task, kind) in enumerate(self._tasks):
            ref = task._reference_at(t_eval)
            if kind == 0:
                _, p, J, a, pd = frames[frame_of[k]]
                args += (res_int[k], p, J, a, pd, ref[0], ref[1], ref[2], task._force)
            elif kind == 1:
                R, _, J, a, w = frames[frame_of[k]]
                args += (res_int[k], pin.log3(R @ ref[0].T), J, a, w, ref[1], ref[2], task._force)
            else:
                args += (res_int[k], ref[0], ref[1], ref[2], task._force)
        manifold = (ctrl._delta_prev, *ctrl._sigma_int) if self._tman else ()
        args += manifold
        if self._tman and not self._ism:  # sigma_0(t_0); None: this (first) tick's
            args.append(ctrl._sigma0[0] if ctrl._sigma0 else None)
        for i in self._box_frames:  # p, J, J v, Jdot_qdot of each forbidden-box frame
            _, p, J, a, w = frames[i]
            args += (p, J, w, a)
        r = self._k.step(*args)
        qp = None
        qp_status = ctrl._closed_form_status
        if r == 2 and self._lay is not None:  # a limit row fails: the lifted hierarchy is filled
            z, flag, iters = self._lex.run(self._lay)
            if flag != 1 and flag != 2:  # infeasible, unsolved or unverified (lexqp.run)
                return None, model.snapshot(qe, ve)  # the numpy tick (relaxed retry, the cascade, fallback)
            r = self._k.finish(z[: ctrl.nv], ctrl._nominal.value, ctrl._sta.integral, *res_int, *manifold)
            qp = self._lex.result(self._lay, self._names, z, iters, t_k)
            qp_status = ("optimal",) * len(self._names)
            self.qp_ticks += 1
        elif type(r) is int:  # 1: closed form not finite, 2: a limit row fails
            return None, model.snapshot(qe, ve)
        t_qp = time.perf_counter()
        cfg = ctrl.config
        saturated, tau, tau_req, v0, v_smc, s, res, err, s0, task_sigma = r
        if not ctrl._sigma0:
            ctrl._sigma0 = [x.copy() for x in s0]
        if ctrl._predictor is not None:
            ctrl._predictor.push(v0, v0 + v_smc)
        ctrl._t += cfg.dt
        ctrl.status_counts["ok"] += 1
        self.ticks += 1
        if ctrl._last_status != "ok":
            _log.info("MPSMC status %s -> %s at t=%.3f s%s", ctrl._last_status, "ok", ctrl._t - cfg.dt, "")
            ctrl._last_status = "ok"
        t_end = time.perf_counter()
        return ControlOutput(
            tau=tau, tau_requested=tau_req, status="ok", v0=v0, v_smc=v_smc, sigma_q=s, task_sigma=task_sigma,
            task_residual=res, task_error=err, qp_status=qp_status,
            saturated=saturated, qp=qp,
            # the kernel fuses the sliding mode and the closed form: both are under "qp"
            timings={"model": t_k - t_start, "sliding": 0.0, "qp": t_qp - t_k, "total": t_end - t_start},
            message="",
        ), None
