"""Master station ``arm``: a 7-DoF arm held at the wrist, MPSMC-driven (Secs. 4.3.1, 4.7).

The operator model of :mod:`teleop.master.operator` holds the arm's end effector
through its grip, a spring-damper to the scripted reference::

    F_h = K_h (x_r - x_m) + D_h (x_r' - x_m')

applied at the TCP at every physics step as an external force on the plant, and read
back at each control tick as a wrist force measurement (the applied force, plus the
configured noise, or a momentum observer's estimate). The MPSMC
(:class:`~teleop.common.stations.arm.ArmCore`) enforces the master impedance (4.5)-(4.7)
on the TCP position in the task frame (x_m = p - p(0))::

    M_m x_m'' + D_m x_m' + K_m x_m = F_h - k_f F_e^d

with F_h the measured (external) force, cancelled by the inverse dynamics, and the
haptic feedback -k_f F_e^d a *virtual* force (``f_virtual``) that enters the desired
impedance only. The hand mass M_h of the ideal master is not modelled here (a wrist
sensor would measure it): ``master.operator.mass`` must be 0.

With ``[master.assist]`` (chapter 6) the intent-based assistance force
F_a = M_m x_a'' + D_m x_a' of :mod:`teleop.master.assist`, computed at each tick from
x_m, x_m' and the measured F_h, is a virtual force too, added to the haptic feedback in
the same (world-aligned, task-frame) units as F_h, so that the impedance task renders
``M_m x_m'' + D_m x_m' + K_m x_m = F_h - k_f F_e^d + F_a``; logged on ``/master/assist``.

Ports: the node publishes ``master/state`` (x_m, x_m', F_h, F_e^d) from :meth:`view`.
Logged: ``/master/state`` (:meth:`record`), ``/arm`` (joint and Cartesian state,
torques, sliding variable, QP statuses: :data:`~teleop.common.stations.arm.ARM_FIELDS`)
and, in real time, ``/loop/arm`` (control and plant time per step).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.channel.schemes.base import MasterView
from teleop.common.errors import ConfigError
from teleop.common.scenario.config import Scenario
from teleop.common.stations.base import MasterStation
from teleop.master.assist import ASSIST_FIELDS, MasterAssist
from teleop.master.operator import make_reference

__all__ = ["ArmMaster"]


class ArmMaster(MasterStation):
    """The master arm: panda + MPSMC enforcing (4.5), driven by the operator's grip.

    Args:
        scenario: validated scenario; ``scenario.dof`` must be 3, ``[master.options]``
            holds the arm options (:class:`~teleop.common.stations.arm.ArmOptions`).
        assist: the assistance to render (default: that of ``[master.assist]``, if any).

    Raises:
        ConfigError: naming the key (``scenario.dof``, ``master.substep``,
            ``master.operator.mass``, ``master.options.<key>``).
    """

    def __init__(self, scenario: Scenario, assist: MasterAssist | None = None) -> None:
        from teleop.common.stations.arm_view import prepare_offscreen_gl

        prepare_offscreen_gl(bool(scenario.master.options.get("render_dir")))
        from teleop.common.stations.arm import (
            ARM_FIELDS,
            ARM_TIMING_FIELDS,
            ArmCore,
            ArmOptions,
            check_arm_scenario,
        )

        check_arm_scenario(scenario, "master")
        imp, op = scenario.impedance, scenario.master.operator
        if op.mass != 0.0:
            raise ConfigError("master.operator.mass", f"the arm station does not model the hand mass (its wrist "
                                                      f"sensor would measure it): use 0, got {op.mass:g} kg")
        self.dof = 3
        self.Mm, self.Dm, self.Km, self.kf = imp.Mm, imp.Dm, imp.Km, imp.kf
        self.Kh, self.Dh = op.stiffness, op.damping
        self.reference = make_reference(op, scenario.slave.environment, 3)
        self._ref_cache: tuple[float, list[tuple[float, float]]] | None = None
        options = ArmOptions.from_table(scenario.master.options, "master.options")
        self.extra_topics: Mapping[str, Mapping[str, str]] = {"/arm": ARM_FIELDS, "/loop/arm": ARM_TIMING_FIELDS}
        self.core = ArmCore("master", scenario, (imp.Mm, imp.Dm, imp.Km), options, self.grip,
                            native_law=self._grip_of_period)
        self.t = 0.0
        self.x, self.v = self.core.tcp()
        self.F_h = self.core.measure(self.grip(0.0, self.x, self.v))
        self.F_ed = np.zeros(3)
        self.x_r = self._reference(0.0)
        #: the assistance of ``[master.assist]`` (chapter 6), or None; built last (its
        #: worker thread starts) once everything that can refuse the scenario has
        self.assist = assist if assist is not None else (
            MasterAssist.from_scenario(scenario) if scenario.master.assist.active else None)
        self.F_a = np.zeros(3)
        if self.assist is not None:
            self.extra_topics = {**self.extra_topics, "/master/assist": ASSIST_FIELDS}

    def __repr__(self) -> str:
        return (f"ArmMaster(Mm={self.Mm}, Dm={self.Dm}, Km={self.Km}, kf={self.kf}, "
                f"grip=(K={self.Kh}, D={self.Dh}), {self.reference!r}, {self.core!r}"
                + ("" if self.assist is None else f", {self.assist!r}") + ")")

    def _reference_at(self, t: float) -> list[tuple[float, float]]:
        """The operator's reference (x_r, x_r') of each axis at ``t``, kept for the
        last ``t`` asked (the grip at the tick's end and the logged reference share it)."""
        cached = self._ref_cache
        if cached is not None and cached[0] == t:
            return cached[1]
        axes = self.reference.at(t)
        self._ref_cache = (t, axes)
        return axes

    def _reference(self, t: float) -> np.ndarray:
        return np.array([a[0] for a in self._reference_at(t)])

    def grip(self, t: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The operator's force on the arm [N], (3,), at time ``t`` [s] for TCP state x, v."""
        Kh, Dh = self.Kh, self.Dh
        # Python floats: the same IEEE operations as on the array's float64 entries
        xs, vs = np.asarray(x, dtype=float).tolist(), np.asarray(v, dtype=float).tolist()
        return np.array([Kh * (xr - xs[k]) + Dh * (vr - vs[k]) for k, (xr, vr) in enumerate(self._reference_at(t))])

    def _grip_of_period(self, t0: float, ts: float, n: int) -> tuple[int, float, float, np.ndarray]:
        """:meth:`grip` for the compiled plant period (``ForceAtTcp.native_law``): the
        references (x_r, x_r') at the n physics-step times t0, t0 + ts, ... (summed as the
        period sums them), for ``F = K_h (x_r - x) + D_h (x_r' - v)`` (grip's bits)."""
        at = self.reference.at
        rows = []
        t = t0
        for _ in range(n):
            axes = at(t)
            rows += [a[0] for a in axes]
            rows += [a[1] for a in axes]
            t += ts
        return 2, self.Kh, self.Dh, np.array(rows)

    def view(self) -> MasterView:
        return MasterView(self.x.copy(), self.v.copy(), self.F_h.copy(), self.F_ed.copy())

    def step(self, t: float, dt: float, F_ed: np.ndarray) -> None:
        F_ed = np.array(F_ed, dtype=float).reshape(3)
        f_virtual = -self.kf * F_ed
        if self.assist is not None:  # from the state and measured force at the tick's start
            self.F_a = self.assist.force(round(t / dt), self.x, self.v, self.F_h)
            f_virtual = f_virtual + self.F_a  # (only then: -0.0 + 0.0 would change the logged bits)
        self.core.step(t, self.F_h, f_virtual)
        self.t = t + dt
        self.x, self.v = self.core.tcp()
        self.F_h = self.core.measure(self.grip(self.t, self.x, self.v))
        self.F_ed = F_ed
        self.x_r = self._reference(self.t)

    def record(self) -> dict[str, Any]:
        return {"t": self.t, "x_m": self.x.tolist(), "v_m": self.v.tolist(), "F_h": self.F_h.tolist(),
                "F_fb": (self.kf * self.F_ed).tolist(), "x_ref": self.x_r.tolist()}

    def extra_records(self) -> list[tuple[str, Mapping[str, Any]]]:
        """This step's ``/arm`` and ``/loop/arm`` records (and ``/master/assist``)."""
        out: list[tuple[str, Mapping[str, Any]]] = [("/arm", self.core.record), ("/loop/arm", self.core.timing)]
        if self.assist is not None:
            out.append(("/master/assist", self.assist.record(self.t, self.x)))
        return out

    def close(self) -> None:
        """Closes the viewer/renderer, if any, and the assistance's worker."""
        if self.assist is not None:
            self.assist.close()
        self.core.close()
