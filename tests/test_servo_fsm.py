"""The four-state machine of Sec. 5.4 on hand-made feature sequences."""

from __future__ import annotations

import numpy as np
import pytest

from teleop.common.vision.servo_fsm import STATE_TASKS, FsmInputs, FsmParams, ServoFsm, quadrant_references


def _x(**kw):
    base = dict(e_t=50.0, e_g_com=50.0, a_g=5000.0, a_o=20000.0, fov_active=False, occlusion_active=False,
                path_clear=True)
    base.update(kw)
    return FsmInputs(**base)


def test_nominal_reach_visits_setup_approach_occlusion_conclusion():
    fsm = ServoFsm(FsmParams(exit_dwell=0.0))
    seq = [
        _x(),                                             # regulating: stays in S_S
        _x(e_t=4.0, e_g_com=6.0),                         # goal not yet there
        _x(e_t=4.0, e_g_com=4.9),                         # (5.32) -> S_A
        _x(e_t=3.0, e_g_com=3.0, a_g=9000.0),             # zooming in
        _x(e_t=3.0, a_g=9500.0, occlusion_active=True),   # (5.37) -> S_O
        _x(e_t=20.0, a_g=9500.0, path_clear=False),       # path still blocked
        _x(e_t=20.0, a_g=9500.0, a_o=70000.0),            # occluder too large still
        _x(e_t=20.0, a_g=9500.0, a_o=30000.0),            # (5.39) -> S_A (a_g small)
        _x(e_t=6.0, a_g=15000.0),                         # error above e_thr
        _x(e_t=4.0, a_g=15000.0),                         # (5.34) -> S_C
        _x(e_t=80.0, a_g=16400.0),                        # tool free to move in S_C
    ]
    states = [fsm.step(0.1 * k, x) for k, x in enumerate(seq)]
    assert states == ["S_S", "S_S", "S_A", "S_A", "S_O", "S_O", "S_O", "S_A", "S_A", "S_C", "S_C"]
    assert fsm.visited == ["S_S", "S_A", "S_O", "S_A", "S_C"]
    assert [(f, t) for _, f, t in fsm.transitions] == [("S_S", "S_A"), ("S_A", "S_O"), ("S_O", "S_A"),
                                                        ("S_A", "S_C")]
    assert fsm.transitions[0][0] == pytest.approx(0.2)


def test_occlusion_exits_to_conclusion_with_a_large_goal_and_abort_returns_to_setup():
    fsm = ServoFsm(FsmParams(exit_dwell=0.0), state="S_C")
    assert fsm.step(0.0, _x(a_g=15000.0, occlusion_active=True)) == "S_O"
    # the constraint still binds: stay
    assert fsm.step(0.1, _x(a_g=15000.0, occlusion_active=True)) == "S_O"
    assert fsm.step(0.2, _x(a_g=15000.0)) == "S_C"
    # (5.36) the user leaves the FoV
    assert fsm.step(0.3, _x(a_g=15000.0, fov_active=True)) == "S_S"
    # FoV activity alone does not leave S_A, nor occlusion activity S_S
    fsm2 = ServoFsm(state="S_A")
    assert fsm2.step(0.0, _x(fov_active=True)) == "S_A"
    fsm3 = ServoFsm()
    assert fsm3.step(0.0, _x(occlusion_active=True)) == "S_S"


def test_thresholds_are_table_5_1():
    p = FsmParams()
    assert (p.e_thr, p.a_g_thr, p.a_o_thr, p.a_g_ref) == (5.0, 14025.0, 62500.0, 16500.0)
    assert p.Q_t == pytest.approx(1 / 1600) and p.Q_c_z == pytest.approx(40.0)
    assert "occlusion" not in STATE_TASKS["S_S"]["constraints"]
    assert "e_phi" not in STATE_TASKS["S_O"]["cost"] and "e_t" not in STATE_TASKS["S_C"]["cost"]


def test_quadrant_references_follow_the_tool():
    t, g = quadrant_references(np.array([100.0, 100.0]))
    np.testing.assert_allclose(t, [112.0, 84.0])
    np.testing.assert_allclose(g, [432.0, 324.0])
    t, g = quadrant_references(np.array([600.0, 400.0]))
    np.testing.assert_allclose(t, [528.0, 396.0])
    np.testing.assert_allclose(g, [208.0, 156.0])
    # goal in the opposite quadrant
    assert (t[0] > 320) != (g[0] > 320) and (t[1] > 240) != (g[1] > 240)


def test_occlusion_exit_waits_for_the_dwell():
    fsm = ServoFsm(FsmParams(exit_dwell=0.2), state="S_A")
    assert fsm.step(0.0, _x(occlusion_active=True)) == "S_O"
    assert fsm.step(0.1, _x()) == "S_O"                          # clear since 0.1
    assert fsm.step(0.2, _x(occlusion_active=True)) == "S_O"     # binds again: restart
    assert fsm.step(0.3, _x()) == "S_O"
    assert fsm.step(0.45, _x()) == "S_O"
    assert fsm.step(0.5, _x()) == "S_A"                          # clear for 0.2 s


def test_occlusion_exit_waits_outside_the_error_band():
    """(5.39) with the robust rows' band: S_O is not left while the tool point (or the goal
    centroid) is within ρ_p + t_b (ρ_v + v_o) of the occluder's silhouette, where its row
    at rest could bind on the bounded error alone; it is left once it is beyond."""
    fsm = ServoFsm(FsmParams(exit_dwell=0.0), state="S_A")
    assert fsm.step(0.0, _x(occlusion_active=True)) == "S_O"
    assert fsm.step(0.1, _x(occluder_distance=30.0, exit_distance=49.0)) == "S_O"   # clear, but in the band
    assert fsm.step(0.2, _x(occluder_distance=48.9, exit_distance=49.0)) == "S_O"
    assert fsm.step(0.3, _x(occluder_distance=49.0, exit_distance=49.0)) == "S_A"
    # the band's default (no occluder in front of either point): no check
    fsm2 = ServoFsm(FsmParams(exit_dwell=0.0), state="S_O")
    assert fsm2.step(0.0, _x()) == "S_A"


def test_exit_band_is_the_robust_rows_at_rest_boundary():
    """The band's edge d* = ρ_p + t_b (ρ_v + v_o) is where the robust row (5.19) of a point at
    rest beside an occluder edge moving towards it at v_o turns from satisfied to violated."""
    from teleop.common.vision.occlusion import edge_row, polygon_distance

    rho_p, rho_v, t_b, v_o = 7.0, 140.0, 0.3, 25.0
    d_star = rho_p + t_b * (rho_v + v_o)
    P0 = np.zeros((2, 1))
    for d, ok in ((d_star + 0.5, True), (d_star - 0.5, False)):
        p_t = np.array([0.0, 0.0])
        a, b = np.array([-50.0, d]), np.array([50.0, d])         # the edge, d above p_t
        drift = np.array([0.0, -v_o])                             # moving towards it
        r = edge_row(p_t, P0, a, P0, b, P0, np.zeros(1), t_b, rho_p, rho_v, drift_a=drift, drift_b=drift)
        assert (r.value >= 0.0) == ok, (d, r.value)
        assert polygon_distance(p_t, np.array([a, b, b + [0, 40.0], a + [0, 40.0]])) == pytest.approx(d)
    assert polygon_distance(np.array([0.0, 60.0]), np.array([[-50.0, 50.0], [50.0, 50.0], [50, 90.0], [-50, 90.0]])) == 0.0


def test_occlusion_exit_waits_while_the_occluder_closes_in_faster_than_the_rate_bound():
    """S_O is not left while the occluder's own image motion towards the point exceeds ρ_v,
    the unmodelled rate the robust rows (5.19) cover; at or below it (or moving away) it is."""
    fsm = ServoFsm(FsmParams(exit_dwell=0.0), state="S_A")
    assert fsm.step(0.0, _x(occlusion_active=True)) == "S_O"
    assert fsm.step(0.1, _x(occluder_closing=150.0, closing_bound=140.0)) == "S_O"
    assert fsm.step(0.2, _x(occluder_closing=140.0, closing_bound=140.0)) == "S_A"
    fsm2 = ServoFsm(FsmParams(exit_dwell=0.0), state="S_O")
    assert fsm2.step(0.0, _x(occluder_closing=-300.0, closing_bound=20.0)) == "S_A"


def test_closing_speed_of_a_moving_polygon():
    """closing_speed: the velocity of the silhouette's point nearest p along the direction to p."""
    from teleop.common.vision.occlusion import closing_speed

    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    p = np.array([5.0, 30.0])                                   # above the edge y = 10
    v = np.tile([0.0, 7.0], (4, 1))                             # translating towards p
    assert closing_speed(p, sq, v) == pytest.approx(7.0)
    assert closing_speed(p, sq, -v) == pytest.approx(-7.0)
    assert closing_speed(p, sq, np.tile([3.0, 0.0], (4, 1))) == pytest.approx(0.0)   # sliding past
    # a corner nearest: its own velocity, projected on the direction to p
    q = np.array([20.0, 20.0])
    w = np.zeros((4, 2)); w[2] = [4.0, 4.0]
    assert closing_speed(q, sq, w) == pytest.approx(4.0 * np.sqrt(2.0))
    # vertices moving differently: the nearest point's velocity interpolated at s̄ = 0.5 of its edge
    rot = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])   # per-vertex velocities
    assert closing_speed(p, sq, rot) == pytest.approx(0.5 * rot[2, 1] + 0.5 * rot[3, 1])
    assert closing_speed(np.array([5.0, 5.0]), sq, v) == np.inf      # inside


def test_dwell_complete_says_when_s_o_would_leave():
    """``dwell_complete(t)``: (5.39) holding at t would end S_O now (the dwell since it began holding)."""
    fsm = ServoFsm(FsmParams(exit_dwell=0.2), state="S_A")
    assert not fsm.dwell_complete(0.0)                           # not in S_O
    fsm.step(0.0, _x(occlusion_active=True))
    assert not fsm.dwell_complete(0.1)                           # would only start the dwell
    fsm.step(0.1, _x())                                          # holding since 0.1
    assert not fsm.dwell_complete(0.25) and fsm.dwell_complete(0.3)
    assert fsm.step(0.3, _x()) == "S_A"
    assert ServoFsm(FsmParams(exit_dwell=0.0), state="S_O").dwell_complete(5.0)
