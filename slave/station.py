"""Slave stations. ``ideal``: the slave impedance (4.10) with master acceleration (4.12).

The ideal slave is the impedance its local controller enforces on
``x~ = x_s - k_p x_m^d``: ``M_s x~'' + D_s x~' + K_s x~ = -F_e`` (4.10), with the
delayed master acceleration rebuilt from the master impedance (4.12)::

    x_m^d'' = -M_m^-1 (D_m x_m^d' + K_m x_m^d - F_h^d + k_f F_e^dd)

so that only positions, velocities and forces cross the channel ("three-plus-one").
Within a control period the reference moves with that acceleration from the
delivered state; the contact force (3.81) is evaluated at every sub-step, fine enough
(``substep``) for the stiffest wall whatever the control rate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from teleop.channel.schemes.base import SlaveReference, SlaveView
from teleop.common.runtime.registry import register_station_factory
from teleop.common.scenario.config import Scenario
from teleop.common.stations.base import SlaveStation, build_station
from teleop.slave.arm import ArmSlave
from teleop.slave.environment import Wall
from teleop.slave.dual_arm import DualArmSlave
from teleop.slave.position import PositionSlave

__all__ = ["IdealSlave", "SLAVE_STATIONS", "make_slave_station"]


class IdealSlave(SlaveStation):
    """The slave impedance (4.10)-(4.12) in contact with a wall."""

    #: the ideal station has no ``[slave.options]``; junk there is refused, not ignored
    takes_options = False

    def __init__(self, scenario: Scenario) -> None:
        imp = scenario.impedance
        self.dof = scenario.scenario.dof
        self.Ms, self.Ds, self.Ks, self.kp = imp.Ms, imp.Ds, imp.Ks, imp.kp
        self.Mm, self.Dm, self.Km, self.kf = imp.Mm, imp.Dm, imp.Km, imp.kf
        self.wall = Wall(scenario.slave.environment)
        self.n_sub = scenario.slave.substeps
        self.x = [0.0] * self.dof
        self.v = [0.0] * self.dof
        self.F = [0.0] * self.dof
        self.x_ref = [0.0] * self.dof
        self.t = 0.0

    def __repr__(self) -> str:
        return (f"IdealSlave(dof={self.dof}, Ms={self.Ms}, Ds={self.Ds}, Ks={self.Ks}, "
                f"kp={self.kp}, {self.wall!r}, substeps={self.n_sub})")

    def view(self) -> SlaveView:
        return SlaveView(np.array(self.x), np.array(self.v), np.array(self.F))

    def master_acceleration(self, ref: SlaveReference, k: int) -> float:
        """Delayed master acceleration of axis ``k`` rebuilt by (4.12) [m/s^2]."""
        return -(self.Dm * float(ref.v_md[k]) + self.Km * float(ref.x_md[k])
                 - float(ref.F_hd[k]) + self.kf * float(ref.F_edd[k])) / self.Mm

    def step(self, t: float, dt: float, ref: SlaveReference, extra_damping: float) -> None:
        n = self.n_sub
        h = dt / n
        Ms, Ds, Ks, kp = self.Ms, self.Ds, self.Ks, self.kp
        wall = self.wall
        for k in range(self.dof):
            x, v = self.x[k], self.v[k]
            x0, v0 = float(ref.x_md[k]), float(ref.v_md[k])
            a0 = self.master_acceleration(ref, k)
            contact = wall.enabled and k == wall.axis
            F = 0.0
            for i in range(n):
                s = i * h
                xr = kp * (x0 + v0 * s + 0.5 * a0 * s * s)
                vr = kp * (v0 + a0 * s)
                F = wall.force(x, v) if contact else 0.0
                acc = kp * a0 + (-Ds * (v - vr) - Ks * (x - xr) - F - extra_damping * v) / Ms
                v += acc * h
                x += v * h
            self.x[k], self.v[k] = x, v
            self.F[k] = wall.force(x, v) if contact else 0.0
            self.x_ref[k] = kp * (x0 + v0 * dt + 0.5 * a0 * dt * dt)
        self.t = t + dt

    def record(self) -> dict[str, Any]:
        w = self.wall
        contact = bool(w.enabled and self.x[w.axis] > w.x_e)
        return {"t": self.t, "x_s": list(self.x), "v_s": list(self.v), "F_e": list(self.F),
                "x_ref": list(self.x_ref), "contact": contact}


#: station kind -> class (``arm``: the MPSMC-driven 7-DoF arm of :mod:`teleop.slave.arm`;
#: ``position``: the position-controlled arm with virtual fixtures of :mod:`teleop.slave.position`;
#: ``dual_arm``: the visual-servoed dual-arm slave of chapter 5, :mod:`teleop.slave.dual_arm`)
SLAVE_STATIONS: dict[str, type[SlaveStation]] = {"ideal": IdealSlave, "arm": ArmSlave, "position": PositionSlave,
                                                 "dual_arm": DualArmSlave}


def make_slave_station(scenario: Scenario) -> SlaveStation:
    """The slave station the scenario names (``slave.kind``)."""
    return build_station("slave", SLAVE_STATIONS, scenario)


register_station_factory("slave", make_slave_station)
