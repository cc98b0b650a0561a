"""Ideal stations: the impedances (4.5), (4.10) and the acceleration rebuild (4.12)."""

from __future__ import annotations

import numpy as np
import pytest
from _support import make_scenario
from teleop.channel.schemes.base import SlaveReference
from teleop.master.station import IdealMaster
from teleop.slave.environment import Wall
from teleop.slave.station import IdealSlave


def test_wall_contact_law_3_81() -> None:
    sc = make_scenario("slave.environment.stiffness=1000", "slave.environment.damping=50")
    w = Wall(sc.slave.environment)
    assert w.force(0.09, 1.0) == 0.0
    assert w.force(0.11, -1.0) == pytest.approx(1000 * 0.01)  # withdrawing: spring only
    assert w.force(0.11, 2.0) == pytest.approx(1000 * 0.01 + 50 * 0.01 * 2.0)  # pressing: + De d d'


def test_slave_steady_contact_is_the_spring_chain() -> None:
    # Holding x_m^d = 0.2 against the wall at 0.1: K_s (x_s - k_p x_m) = -K_e (x_s - x_e).
    sc = make_scenario("slave.environment.stiffness=600")
    s = IdealSlave(sc)
    x = np.array([0.2])
    zero = np.zeros(1)
    ref = SlaveReference(x, zero, zero, zero)  # Km = 0: a standing master has F_h = 0
    for _ in range(2000):
        s.step(0.0, 0.004, ref, 0.0)
    xs = (40 * 0.2 + 600 * 0.1) / 640
    assert s.x[0] == pytest.approx(xs, abs=1e-6)
    assert s.F[0] == pytest.approx(600 * (xs - 0.1), rel=1e-5)


def test_acceleration_rebuild_matches_the_master() -> None:
    # Without delay, (4.12) from the master's logged signals equals its actual acceleration.
    sc = make_scenario("master.operator.mass=0.05")
    m = IdealMaster(sc)
    s = IdealSlave(sc)
    dt = 1e-3
    F_ed = np.array([0.7])
    vs, acc_rebuilt = [], []
    for k in range(1500):
        m.step(k * dt, dt, F_ed)
        view = m.view()
        vs.append(view.v[0])
        acc_rebuilt.append(s.master_acceleration(SlaveReference(view.x, view.v, view.F_h, view.F_ed), 0))
    acc_fd = np.gradient(np.array(vs), dt)
    err = np.abs(acc_fd[5:-5] - np.array(acc_rebuilt)[5:-5])
    assert err.max() < 0.02 * np.abs(acc_fd).max()
    assert np.abs(acc_fd).max() > 0.05  # the master did move


def test_master_impedance_against_constant_feedback() -> None:
    # Operator holds the reference at 0 (script 'waypoints' with one row):
    # steady state K_h x = -k_f F  ->  x = -F / K_h (Km = 0).
    sc = make_scenario('master.operator.script="waypoints"', "master.operator.waypoints=[[0.0, 0.0]]")
    m = IdealMaster(sc)
    for k in range(3000):
        m.step(k * 1e-3, 1e-3, np.array([3.0]))
    assert m.x[0] == pytest.approx(-3.0 / 300.0, rel=1e-4)
    assert m.F_h[0] == pytest.approx(3.0, rel=1e-3)  # the operator feels the force


def test_operator_reference_at_gives_each_axis_blend() -> None:
    """Reference.at (the arm master's grip, once per physics step) gives each axis's
    minimum-jerk blend of the segment holding t, searched from scratch here: before, inside
    every segment, on the knots, after, and going back in time (its cached segment);
    FreeMotion.at is axis() of every axis."""
    from teleop.master.operator import FreeMotion, Reference, _min_jerk

    rows = [[0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0], [1.1, 0.2, -0.1, 0.05], [2.0, 0.2, -0.1, 0.05],
            [2.7, 0.0, 0.3, 0.0]]
    ref = Reference(rows)
    free = FreeMotion(3, 0.25)
    ts = [-1.0, 0.0, 0.3, 1.1, 2.0, 2.7, 5.0, *np.linspace(0.0, 3.0, 997).tolist(), 0.5, 0.1, 2.2]
    for t in ts:
        if t <= rows[0][0] or t >= rows[-1][0]:
            want = [(x, 0.0) for x in (rows[0] if t <= rows[0][0] else rows[-1])[1:]]
        else:
            i = max(j for j in range(len(rows) - 1) if rows[j][0] <= t)
            (t0, *a), (t1, *b) = rows[i], rows[i + 1]
            p, dp = _min_jerk((t - t0) / (t1 - t0))
            want = [(a[k] + (b[k] - a[k]) * p, (b[k] - a[k]) * dp / (t1 - t0)) for k in range(3)]
        got = ref.at(t)
        assert got == want and [ref.axis(t, k) for k in range(3)] == want, (t, got, want)
        assert free.at(t) == [free.axis(t, k) for k in range(3)], t
