"""Master stations. ``ideal``: the master impedance (4.5) with the operator's grip.

The ideal master is the impedance its local controller enforces,
``M_m x_m'' + D_m x_m' + K_m x_m = F_h - k_f F_e^d`` (4.5), with the operator
(:mod:`teleop.master.operator`) holding it::

    (M_m + M_h) x_m'' = K_h (x_r - x_m) + D_h (x_r' - x_m') - D_m x_m' - K_m x_m - k_f F_e^d

integrated per axis by semi-implicit Euler with ``substep`` sub-steps; F_e^d is held
over the control period and the (smooth) operator reference interpolated linearly
between its values at both ends of the period.

With ``[master.assist]`` the master also renders the intent-based assistance force F_a
of :mod:`teleop.master.assist` (chapter 6), held over the period, on the right-hand side,
and logs it on ``/master/assist``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from teleop.channel.schemes.base import MasterView
from teleop.common.runtime.registry import register_station_factory
from teleop.common.scenario.config import Scenario
from teleop.common.stations.base import MasterStation, build_station
from teleop.master.arm import ArmMaster
from teleop.master.assist import ASSIST_FIELDS, MasterAssist
from teleop.master.operator import make_reference

__all__ = ["IdealMaster", "MASTER_STATIONS", "make_master_station"]


class IdealMaster(MasterStation):
    """The master impedance (4.5) driven by the operator model."""

    #: the ideal station has no ``[master.options]``; junk there is refused, not ignored
    takes_options = False

    def __init__(self, scenario: Scenario, assist: MasterAssist | None = None) -> None:
        imp, op = scenario.impedance, scenario.master.operator
        self.dof = scenario.scenario.dof
        self.Mm, self.Dm, self.Km, self.kf = imp.Mm, imp.Dm, imp.Km, imp.kf
        self.Kh, self.Dh, self.Mh = op.stiffness, op.damping, op.mass
        self.reference = make_reference(op, scenario.slave.environment, self.dof)
        self.n_sub = scenario.master.substeps
        self.x = [0.0] * self.dof
        self.v = [0.0] * self.dof
        self.F_h = [0.0] * self.dof
        self.F_ed = [0.0] * self.dof
        self.x_r = [0.0] * self.dof
        self.t = 0.0
        #: the assistance of ``[master.assist]`` (chapter 6), or None
        self.assist = assist if assist is not None else (
            MasterAssist.from_scenario(scenario) if scenario.master.assist.active else None)
        self.F_a = [0.0] * self.dof
        if self.assist is not None:
            self.extra_topics = {"/master/assist": ASSIST_FIELDS}

    def extra_records(self) -> list[tuple[str, dict[str, Any]]]:
        return [] if self.assist is None else [("/master/assist", self.assist.record(self.t, np.array(self.x)))]

    def close(self) -> None:
        if self.assist is not None:
            self.assist.close()

    def __repr__(self) -> str:
        return (f"IdealMaster(dof={self.dof}, Mm={self.Mm}, Dm={self.Dm}, Km={self.Km}, "
                f"kf={self.kf}, grip=(K={self.Kh}, D={self.Dh}, M={self.Mh}), {self.reference!r}"
                + ("" if self.assist is None else f", {self.assist!r}") + ")")

    def view(self) -> MasterView:
        return MasterView(np.array(self.x), np.array(self.v), np.array(self.F_h), np.array(self.F_ed))

    def step(self, t: float, dt: float, F_ed: np.ndarray) -> None:
        n = self.n_sub
        h = dt / n
        m_tot = self.Mm + self.Mh
        Kh, Dh, Mh, Dm, Km = self.Kh, self.Dh, self.Mh, self.Dm, self.Km
        ref = self.reference.axis
        if self.assist is not None:
            self.F_a = list(self.assist.force(round(t / dt), np.array(self.x), np.array(self.v), np.array(self.F_h)))
        for k in range(self.dof):
            x, v = self.x[k], self.v[k]
            fb = self.kf * float(F_ed[k]) - self.F_a[k]  # the assistance pushes (its sign is F_h's)
            a = 0.0
            grip = 0.0
            # The operator's reference is smooth (minimum jerk): evaluated at both ends
            # of the period and interpolated linearly over the sub-steps.
            xr0, vr0 = ref(t, k)
            xr1, vr1 = ref(t + dt, k)
            dx, dv = (xr1 - xr0) / n, (vr1 - vr0) / n
            for i in range(n):
                grip = Kh * (xr0 + i * dx - x) + Dh * (vr0 + i * dv - v)
                a = (grip - Dm * v - Km * x - fb) / m_tot
                v += a * h
                x += v * h
            xr, vr = xr1, vr1
            grip = Kh * (xr - x) + Dh * (vr - v)
            a = (grip - Dm * v - Km * x - fb) / m_tot
            self.x[k], self.v[k] = x, v
            self.F_h[k] = grip - Mh * a  # force measured at the handle
            self.F_ed[k] = float(F_ed[k])
            self.x_r[k] = xr
        self.t = t + dt

    def record(self) -> dict[str, Any]:
        return {"t": self.t, "x_m": list(self.x), "v_m": list(self.v), "F_h": list(self.F_h),
                "F_fb": [self.kf * f for f in self.F_ed], "x_ref": list(self.x_r)}


#: station kind -> class (``arm``: the MPSMC-driven 7-DoF arm of :mod:`teleop.master.arm`)
MASTER_STATIONS: dict[str, type[MasterStation]] = {"ideal": IdealMaster, "arm": ArmMaster}


def make_master_station(scenario: Scenario) -> MasterStation:
    """The master station the scenario names (``master.kind``)."""
    return build_station("master", MASTER_STATIONS, scenario)


register_station_factory("master", make_master_station)
