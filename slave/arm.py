"""Slave station ``arm``: a 7-DoF arm pressing a slab, MPSMC-driven (Secs. 4.3.2, 4.7).

The MPSMC (:class:`~teleop.common.stations.arm.ArmCore`) enforces the slave impedance
(4.10)-(4.11) on ``x~ = x_s - k_p x_m^d`` (task frame x_s = p - p(0))::

    M_s x~'' + D_s x~' + K_s x~ = -F_e

with the three-plus-one channels: the reference ``k_p x_m^d``, its velocity
``k_p x_m^d'`` and the delayed master acceleration rebuilt from the master impedance
(4.12), ``x_m^d'' = -M_m^-1 (D_m x_m^d' + K_m x_m^d - F_h^d + k_f F_e^dd)``. F_e is the
force the slave exerts *on* the environment, so the external force on the robot is
-F_e (the MPSMC's ``f_ext``). The watchdog's hold damping enters as a virtual force
``-D_hold x_s'``.

The slab is the wall of :mod:`teleop.slave.environment` (3.81) on axis ``axis`` at
``x_e``, applied along its normal at the TCP at every physics step with the scenario's
K_e, D_e; the contact force is measured at the end effector at each tick (the applied
wall force plus the configured noise, or a momentum observer's estimate).

At T_s = 4 ms the contact-force loop is sampled: the force measured at a tick acts on
the desired impedance for the whole period, which behaves like a negative damping of
about K_e T_s / 2 against D_s. With the Sec. 4.7 tuning (D_s = 10 Ns/m) a slab of
1000 N/m settles, one of 3000 N/m keeps losing contact at 250 Hz and settles at 1 kHz
(measured; the ideal stations have no such loop).

Ports: the node publishes ``slave/state`` (x_s, x_s', F_e) from :meth:`view`. Logged:
``/slave/state`` (:meth:`record`), ``/arm`` and, in real time, ``/loop/arm``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from teleop.channel.schemes.base import SlaveReference, SlaveView
from teleop.common.scenario.config import Scenario
from teleop.common.stations.base import SlaveStation
from teleop.slave.environment import Wall

__all__ = ["ArmSlave"]


def _floats(a) -> list[float]:
    """A vector's entries as Python floats (float64 values, unchanged)."""
    return np.asarray(a, dtype=float).tolist()


class ArmSlave(SlaveStation):
    """The slave arm: panda + MPSMC enforcing (4.10)-(4.12), in contact with a slab.

    Args:
        scenario: validated scenario; ``scenario.dof`` must be 3, ``[slave.options]``
            holds the arm options (:class:`~teleop.common.stations.arm.ArmOptions`).

    Raises:
        ConfigError: naming the key (``scenario.dof``, ``slave.substep``,
            ``slave.options.<key>``).
    """

    def __init__(self, scenario: Scenario) -> None:
        from teleop.common.stations.arm_view import prepare_offscreen_gl

        prepare_offscreen_gl(bool(scenario.slave.options.get("render_dir")))
        from teleop.common.stations.arm import (
            ARM_FIELDS,
            ARM_TIMING_FIELDS,
            ArmCore,
            ArmOptions,
            check_arm_scenario,
        )

        check_arm_scenario(scenario, "slave")
        imp = scenario.impedance
        self.dof = 3
        self.Ms, self.Ds, self.Ks, self.kp = imp.Ms, imp.Ds, imp.Ks, imp.kp
        self.Mm, self.Dm, self.Km, self.kf = imp.Mm, imp.Dm, imp.Km, imp.kf
        self.wall = Wall(scenario.slave.environment)
        options = ArmOptions.from_table(scenario.slave.options, "slave.options")
        self.extra_topics: Mapping[str, Mapping[str, str]] = {"/arm": ARM_FIELDS, "/loop/arm": ARM_TIMING_FIELDS}
        w = self.wall
        # the compiled plant period evaluates the slab itself (force_on_robot's bits)
        slab = (1, int(w.axis), float(w.x_e), float(w.Ke), float(w.De)) if w.enabled else None
        self.core = ArmCore("slave", scenario, (imp.Ms, imp.Ds, imp.Ks), options, self.force_on_robot,
                            wall=(w.axis, w.x_e) if w.enabled else None, native_law=slab)
        self.t = 0.0
        self.x, self.v = self.core.tcp()
        self.F = -self.core.measure(self.force_on_robot(0.0, self.x, self.v))
        self.x_ref = np.zeros(3)

    def __repr__(self) -> str:
        return (f"ArmSlave(Ms={self.Ms}, Ds={self.Ds}, Ks={self.Ks}, kp={self.kp}, "
                f"{self.wall!r}, {self.core!r})")

    def contact_force(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Force the TCP exerts on the slab (3.81) [N], (3,), along the wall normal."""
        F = np.zeros(3)
        w = self.wall
        if w.enabled:
            F[w.axis] = w.force(float(x[w.axis]), float(v[w.axis]))
        return F

    def force_on_robot(self, t: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The slab's reaction on the arm, -F_e [N], (3,) (a physics-step force law)."""
        return -self.contact_force(x, v)

    def view(self) -> SlaveView:
        return SlaveView(self.x.copy(), self.v.copy(), self.F.copy())

    def master_acceleration(self, ref: SlaveReference) -> np.ndarray:
        """Delayed master acceleration rebuilt by (4.12) [m/s^2], (3,)."""
        return np.array(self._master_acceleration(ref))

    def _master_acceleration(self, ref: SlaveReference) -> list[float]:
        """(4.12) per axis on Python floats: the same IEEE operations, in the same
        order, as on float64 arrays (so the same bits), without a dozen array calls."""
        Dm, Km, kf, Mm = self.Dm, self.Km, self.kf, self.Mm
        return [-(Dm * v + Km * x - F + kf * Fe) / Mm
                for v, x, F, Fe in zip(_floats(ref.v_md), _floats(ref.x_md), _floats(ref.F_hd), _floats(ref.F_edd))]

    def step(self, t: float, dt: float, ref: SlaveReference, extra_damping: float) -> None:
        kp = self.kp
        x0, v0 = _floats(ref.x_md), _floats(ref.v_md)
        a0 = self._master_acceleration(ref)
        self.core.set_reference(np.array([kp * x for x in x0]), np.array([kp * v for v in v0]),
                                np.array([kp * a for a in a0]), t)
        self.core.step(t, -self.F, -extra_damping * self.v)
        self.t = t + dt
        self.x, self.v = self.core.tcp()
        self.F = -self.core.measure(self.force_on_robot(self.t, self.x, self.v))
        # kp (x0 + v0 dt + a0 dt^2 / 2), evaluated as on arrays: ((0.5 a0) dt) dt
        self.x_ref = np.array([kp * (x + v * dt + 0.5 * a * dt * dt) for x, v, a in zip(x0, v0, a0)])

    def record(self) -> dict[str, Any]:
        w = self.wall
        contact = bool(w.enabled and self.x[w.axis] > w.x_e)
        return {"t": self.t, "x_s": self.x.tolist(), "v_s": self.v.tolist(), "F_e": self.F.tolist(),
                "x_ref": self.x_ref.tolist(), "contact": contact}

    def extra_records(self) -> list[tuple[str, Mapping[str, Any]]]:
        """This step's ``/arm`` and ``/loop/arm`` records."""
        return [("/arm", self.core.record), ("/loop/arm", self.core.timing)]

    def close(self) -> None:
        """Closes the viewer/renderer, if any."""
        self.core.close()
