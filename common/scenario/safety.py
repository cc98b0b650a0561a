"""The safety envelope of a scenario: workspace, speed and force limits, clock windows.

Nothing received from the network may take a station outside this envelope. The
limits come from ``[limits]`` and the stations' ``max_force``; a ``[limits]`` value
of 0 (the default) is *derived* from the scenario:

- ``workspace``: half-width of the box around the start pose (every station's
  positions start at 0), in master coordinates (the slave's box is ``kp`` times it)
  = 1.5 x the operator's reach + 5 cm. The reach is the
  largest ``|x_r|`` of the operator's script: ``press`` goes to the wall (0.1 m
  without one) plus ``depth``, ``waypoints`` to its largest coordinate, ``free``
  swings 5 cm. Default scenario: 1.5 x 0.2 + 0.05 = 0.35 m.
- ``velocity``: 10 x the operator reference's peak speed + 1 m/s. A minimum-jerk
  move of ``a`` metres in ``T`` seconds peaks at 1.875 a / T; ``free`` at 0.157 m/s.
  Default: 10 x 1.875 x 0.2 / 1.5 + 1 = 3.5 m/s (a genuine run peaks at 0.26 m/s;
  an unstable unfiltered loop on a 6e5 N/m wall reaches 6 m/s with a 0.75 m/s
  operator: 8.5 m/s). What keeps the slave slow near a wall is its own reflex
  (:mod:`teleop.common.runtime.node`), not this bound.
- ``force``: magnitude bound of received forces = 10 x the larger station
  ``max_force`` (default 200 N; a genuine run peaks at 7.4 N, the unfiltered one at
  23 N, the unfiltered one on the 6e5 N/m wall of Fig. 4.5 at 476 N).

``[master] max_force`` is the haptic device's force limit (the master clamps the force
it renders to it) and ``[slave] max_force`` the slave's contact-force limit (above it
the slave yields); 0 (the default) derives them from the genuine impact: a slave
reaching a wall of stiffness Ke at speed v peaks near ``v sqrt(Ke Ms)`` (the undamped
contact oscillation), so with ``v`` the operator's peak speed times ``kp``::

    impact      = 1.5 v sqrt(Ke Ms)                       (0 without a wall)
    static      = kp b / (1 / Ks + kp kf / K_h)           (the hold force, springs in series)
    slave_force = max(15 N, impact, 1.5 static)
    master_force = max(20 N, 1.33 kf slave_force)

with ``b`` how far the operator's reference goes past the wall (its whole reach when
the scenario has no wall: virtual fixtures may stop it anywhere). Default scenario:
impact 13 N, hold 3.5 N, so 15 N and 20 N (a genuine run peaks at 7.4 N); the 6e5 N/m
wall of Fig. 4.5: 130 N and 173 N (its unfiltered loop reaches 476 N); the fixture
wall of Sec. 2.5.1: 126 N and 84 N (genuine 25 N and 10 N).

Clock windows (:class:`SafetyLimits.lead_ns` / ``lag_ns``): a received stamp may be
ahead of the receiver's clock by at most ``clock_skew`` (plus a period of each side in
lockstep, where the peer runs up to one step ahead) and behind it by at most
``max_latency + clock_skew``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from teleop.common.scenario.config import Scenario

__all__ = ["SafetyLimits", "operator_reach", "safety_limits"]

#: a minimum-jerk move of ``a`` in ``T`` peaks at this times ``a / T``
_MIN_JERK_PEAK = 1.875


def operator_reach(sc: Scenario) -> tuple[float, float]:
    """(largest |x_r| [m], peak |x_r'| [m/s]) of the operator's script."""
    op, env = sc.master.operator, sc.slave.environment
    if op.script == "waypoints":
        rows = op.waypoints
        reach = max(abs(x) for row in rows for x in row[1:])
        speed = 0.0
        for a, b in zip(rows, rows[1:]):
            step = max(abs(xb - xa) for xa, xb in zip(a[1:], b[1:]))
            speed = max(speed, _MIN_JERK_PEAK * step / (b[0] - a[0]))
        return reach, speed
    if op.script == "free":
        return 0.05, 0.05 * 2 * math.pi * 0.5
    target = (env.position if env.kind == "wall" else 0.1) + op.depth
    return abs(target), _MIN_JERK_PEAK * abs(target) / min(op.approach_time, op.release_time)


@dataclass(frozen=True)
class SafetyLimits:
    """The resolved envelope (every value > 0).

    Attributes:
        workspace: half-width of the box around the start pose, per axis [m].
        velocity: speed limit of a received state and of any implied motion [m/s].
        force: magnitude bound of received forces [N].
        master_force: the master's device force limit [N].
        slave_force: the slave's contact-force limit [N].
        clock_skew: how far apart the stations' clocks may be [s].
        max_latency: the oldest a received packet may be [s].
    """

    workspace: float
    velocity: float
    force: float
    master_force: float
    slave_force: float
    clock_skew: float
    max_latency: float

    def lead_ns(self, sc: Scenario) -> int:
        """How far ahead of the receiver's clock a stamp may be [ns]."""
        lead = round(self.clock_skew * 1e9)
        if sc.scenario.clock == "lockstep":
            lead += 2 * (sc.master.period_ns + sc.slave.period_ns)
        return lead

    def lag_ns(self, sc: Scenario) -> int:
        """How far behind the receiver's clock a stamp may be [ns]."""
        return round((self.max_latency + self.clock_skew) * 1e9) + 2 * (sc.master.period_ns + sc.slave.period_ns)


def safety_limits(sc: Scenario) -> SafetyLimits:
    """The scenario's envelope, derived where ``[limits]`` leaves a value at 0."""
    lim = sc.limits
    reach, speed = operator_reach(sc)
    workspace = lim.workspace or 1.5 * reach + 0.05
    velocity = lim.velocity or 10.0 * speed + 1.0
    env, imp = sc.slave.environment, sc.impedance
    impact = 0.0
    beyond = reach  # how far the reference goes past the obstacle (none known: past the start)
    if env.kind == "wall":
        impact = 1.5 * speed * imp.kp * math.sqrt(env.stiffness * imp.Ms)
        beyond = max(0.0, reach - abs(env.position) / imp.kp)
    op = sc.master.operator
    static = 0.0
    if imp.Ks > 0 and op.stiffness > 0:
        static = imp.kp * beyond / (1.0 / imp.Ks + imp.kp * imp.kf / op.stiffness)
    sf = sc.slave.max_force or max(15.0, impact, 1.5 * static)
    mf = sc.master.max_force or max(20.0, 1.33 * imp.kf * sf)
    force = lim.force or 10.0 * max(mf, sf)
    return SafetyLimits(workspace, velocity, force, mf, sf, lim.clock_skew, lim.max_latency)
