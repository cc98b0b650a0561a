"""Chapter 2 fixtures and the two-stage controller: rows, barrier, KKT of the rendered force."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers

from teleop.common.control.fixtures import (
    CoordinationGains,
    FixtureContext,
    HalfSpace,
    TickState,
    TwoStageController,
    build_fixtures,
)
from teleop.common.control.fixtures.barrier import barrier_rows
from teleop.common.control.fixtures.base import FixtureParams
from teleop.common.control.fixtures.halfspace import point_terms
from teleop.common.control.mapping import BubbleMapping
from teleop.common.errors import ConfigError
from teleop.common.control.robot_model import RobotModel

READY = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
TCP = "panda_hand_tcp"


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.panda(extra_frames=["panda_link4"])


def test_point_terms_match_finite_differences(robot: RobotModel) -> None:
    rng = np.random.default_rng(3)
    q, v, a = READY + rng.normal(0, 0.2, 7), rng.normal(0, 0.5, 7), rng.normal(0, 2.0, 7)
    r = np.array([0.03, -0.02, 0.05])
    h = 1e-6
    p0, v0, J, drift = point_terms(TickState(robot.compute(q, v), 0.004), "panda_link4", r)
    # velocity: J v; acceleration: J a + drift (second-order finite difference of p along q(t))
    def p_at(s: float) -> np.ndarray:
        qs = q + v * s + 0.5 * a * s * s
        return point_terms(TickState(robot.compute(qs, v + a * s), 0.004), "panda_link4", r)[0]
    np.testing.assert_allclose(v0, J @ v, atol=1e-12)
    np.testing.assert_allclose((p_at(h) - p_at(-h)) / (2 * h), v0, atol=1e-7)
    acc = (p_at(1e-4) - 2 * p0 + p_at(-1e-4)) / 1e-8
    np.testing.assert_allclose(acc, J @ a + drift, atol=2e-4)


def test_barrier_keeps_a_double_integrator_out_of_the_wall() -> None:
    dt, lam = 0.004, 20.0
    h, hd = 0.05, -0.8  # approaching fast, from inside the safe set (hd + lam h >= 0 fails: 1 - 0.8 > 0 ok)
    hd = -0.9
    assert hd + lam * h >= 0
    speeds = []
    for _ in range(500):
        G, g = barrier_rows(np.array([[1.0]]), np.array([0.0]), np.array([h]), np.array([hd]), dt, lam)
        u = min(-50.0, g[0] / G[0, 0])  # the operator pushes at -50 m/s^2; the row clips it
        u = max(u, -g[0])  # G = -1: -u <= g  <=>  u >= -g
        h, hd = h + hd * dt + 0.5 * u * dt * dt, hd + u * dt
        assert h >= -1e-12
        speeds.append(-hd)
    assert max(speeds) > 0.9 and speeds[-1] < 1e-3  # it braked before the wall


def _controller(fixtures: list, Q: float = 0.5) -> TwoStageController:
    return TwoStageController(fixtures, CoordinationGains(Q, 1000.0, 126.5), TCP, posture_damping=0.0)


def _hs(name: str, normal, offset: float, *, hard: bool = True, weight: float = 1.0, frame: str = TCP,
        point=(0.0, 0.0, 0.0)) -> HalfSpace:
    n = np.asarray(normal, float)
    return HalfSpace(FixtureParams(name, "halfspace", hard, weight, 20.0), frame, np.asarray(point, float),
                     n / np.linalg.norm(n), offset)


def test_free_motion_renders_exactly_zero(robot: RobotModel) -> None:
    kin = robot.compute(READY, np.zeros(7))
    p = kin.pose()[1]
    c = _controller([_hs("wall", [-1, 0, 0], -(p[0] + 0.1)), _hs("soft", [0, 0, 1], p[2] - 0.2, hard=False)])
    res = c.step(TickState(kin, 0.004), p + np.array([0.01, 0.0, 0.0]), np.zeros(3))
    assert res.status == "ok"
    assert not any(o.active for o in res.fixtures.values())
    assert np.all(res.force == 0.0)


def test_hard_wall_force_is_the_coordination_force_it_blocks(robot: RobotModel) -> None:
    """At rest on the wall, (2.15): F_v = K_s (x_m − x_s) along the normal (M_s ẍ_s = 0)."""
    kin = robot.compute(READY, np.zeros(7))
    p = kin.pose()[1]
    c = _controller([_hs("wall", [-1, 0, 0], -p[0])])
    res = c.step(TickState(kin, 0.004), p + np.array([0.01, 0.0, 0.0]), np.zeros(3))
    F = res.fixtures["wall"].force
    assert res.fixtures["wall"].active
    np.testing.assert_allclose(F, [1000.0 * 0.01, 0.0, 0.0], rtol=1e-4, atol=1e-6)


def test_soft_fixture_feedback_opposes_its_violation(robot: RobotModel) -> None:
    """A soft wall the slave enters: F points into the wall, as a hard one (rendering.py on the sign)."""
    kin = robot.compute(READY, np.array([0.0, 0.3, 0.0, 0.2, 0.0, 0.3, 0.0]))
    p = kin.pose()[1]
    c = _controller([_hs("soft_wall", [-1, 0, 0], -p[0], hard=False, weight=2.0)])
    res = c.step(TickState(kin, 0.004), p + np.array([0.02, 0.0, 0.0]), np.zeros(3))
    out = res.fixtures["soft_wall"]
    assert out.active and out.slack.max() > 0
    assert out.force[0] > 0 and abs(out.force[0]) > 10 * np.abs(out.force[1:]).max()
    # K_S w* along the row: F = J^{T+} a^T (2 Q_S w)
    G, _ = out.rows
    np.testing.assert_allclose(out.force, res.Jtp @ (G.T @ (2 * 2.0 * out.slack)), rtol=1e-5, atol=1e-8)


def _independent(J, b, Q, hard, soft, eps=1e-8):
    """Both stages solved again with quadprog: (q̈1, z_H1), (w, z_H2, y_s2)."""
    nv = J.shape[1]
    GH = np.vstack([G for G, _ in hard.values()]) if hard else np.zeros((0, nv))
    gH = np.concatenate([g for _, g in hard.values()]) if hard else np.zeros(0)
    P = 2 * Q * J.T @ J + 2 * eps * np.eye(nv)
    s1 = qpsolvers.solve_problem(qpsolvers.Problem(P, -2 * Q * J.T @ b, GH, gH), solver="quadprog")
    assert s1.found
    q1, z1 = s1.x, s1.z
    GS = np.vstack([np.sqrt(w) * G for G, _, w in soft.values()])
    gS = np.concatenate([np.sqrt(w) * g for _, g, w in soft.values()])
    ms = GS.shape[0]
    P2 = np.zeros((nv + ms, nv + ms))
    P2[:nv, :nv] = 2 * eps * np.eye(nv)
    P2[nv:, nv:] = 2 * np.eye(ms)
    G2 = np.block([[GH, np.zeros((GH.shape[0], ms))], [GS, -np.eye(ms)]])
    h2 = np.concatenate([gH + 1e-9 * (1 + np.abs(gH)), gS])  # q̈1's rounding on its active rows
    A2 = np.hstack([J, np.zeros((3, ms))])
    s2 = qpsolvers.solve_problem(qpsolvers.Problem(P2, np.zeros(nv + ms), G2, h2, A2, J @ q1), solver="quadprog")
    assert s2.found
    return q1, z1, s2.x[nv:], s2.z[: GH.shape[0]], s2.y


@pytest.mark.parametrize("seed", range(6))
def test_rendered_force_matches_an_independent_kkt_solve(robot: RobotModel, seed: int) -> None:
    """(2.16) per hard fixture and (2.18) of stage 2, against quadprog on random states."""
    rng = np.random.default_rng(seed)
    q = READY + rng.normal(0, 0.25, 7)
    v = rng.normal(0, 0.05, 7)
    kin = robot.compute(q, v)
    p = kin.pose()[1]
    elbow = kin.pose("panda_link4")[1]
    n1, n2, n3 = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    n1, n2, n3 = (n / np.linalg.norm(n) for n in (n1, n2, n3))
    fixtures = [
        _hs("wall", n1, float(n1 @ p) - 0.002),                         # close: binds
        _hs("elbow", n2, float(n2 @ elbow) - 0.001, frame="panda_link4"),
        _hs("soft", n3, float(n3 @ p) + 0.01, hard=False, weight=0.7),  # violated
    ]
    c = _controller(fixtures)
    x_m = p - 0.1 * n1 + rng.normal(0, 0.02, 3)  # the master pulls through the wall
    s = TickState(kin, 0.004)
    res = c.step(s, x_m, rng.normal(0, 0.1, 3))
    assert res.status == "ok"
    J = kin.jacobian()[:3]
    lv = c.last_levels[0].objectives[0]
    b = lv.b / np.sqrt(0.5)
    hard = {f.name: res.fixtures[f.name].rows for f in fixtures if f.hard}
    soft = {f.name: (*res.fixtures[f.name].rows, f.params.weight) for f in fixtures if not f.hard}
    q1, z1, w, zH2, y2 = _independent(J, b, 0.5, hard, soft)
    # the stage-1 optimum is unique in task space (the rest only by the tiny ε)
    np.testing.assert_allclose(J @ res.qdd1, J @ q1, atol=1e-5 * (1 + np.abs(J @ q1).max()))
    Jtp = np.linalg.pinv(J.T)
    r = 0
    F_hard_total = np.zeros(3)
    for name, (G, _) in hard.items():
        m = G.shape[0]
        F = Jtp @ (G.T @ z1[r:r + m])
        r += m
        F_hard_total += F
        np.testing.assert_allclose(res.fixtures[name].force, F, atol=1e-4 * (1 + np.linalg.norm(F)))
    assert np.linalg.norm(F_hard_total) > 0.1  # the wall does bind on these states
    # (2.18): J^{T+} [A_H^T J^T] [λ_H2; λ_s2], with the sign of rendering.py
    GH = np.vstack([G for G, _ in hard.values()])
    F218 = -(Jtp @ (GH.T @ zH2 + J.T @ y2))
    F_soft = res.fixtures["soft"].force
    assert np.linalg.norm(F218) > 1e-3
    np.testing.assert_allclose(F_soft, F218, atol=1e-4 * (1 + np.linalg.norm(F218)))
    np.testing.assert_allclose(res.force, sum(o.force for o in res.fixtures.values()), atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_first_term_of_2_17(robot: RobotModel, seed: int) -> None:
    """Fig. 2.6's rendering: only −J^{T+} A_H^T λ_H,2, against quadprog. Unique when the binding
    hard rows are independent of J_s's (on the elbow here; not for a wall on the TCP itself).

    A soft fixture asks the elbow to move along n (violated by 5 mm); a hard one at the
    elbow forbids it: the soft one stays violated because of the hard one."""
    rng = np.random.default_rng(100 + seed)
    q = READY + rng.normal(0, 0.25, 7)
    kin = robot.compute(q, np.zeros(7))
    p, elbow = kin.pose()[1], kin.pose("panda_link4")[1]
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    fixtures = [_hs("elbow", -n, float(-n @ elbow), frame="panda_link4"),
                _hs("soft", n, float(n @ elbow) + 0.005, hard=False, weight=0.7, frame="panda_link4")]
    s = TickState(kin, 0.004)
    x_m = p + rng.normal(0, 0.02, 3)
    c = TwoStageController(fixtures, CoordinationGains(0.5, 1000.0, 126.5), TCP, posture_damping=0.0,
                           soft_feedback="hard_term")
    res = c.step(s, x_m, np.zeros(3))
    J = kin.jacobian()[:3]
    b = c.last_levels[0].objectives[0].b / np.sqrt(0.5)
    hard = {"elbow": res.fixtures["elbow"].rows}
    soft = {"soft": (*res.fixtures["soft"].rows, 0.7)}
    _, _, w, zH2, _ = _independent(J, b, 0.5, hard, soft)
    assert w.max() > 1.0 and zH2.max() > 1.0  # the conflict is real
    expected = -(np.linalg.pinv(J.T) @ (hard["elbow"][0].T @ zH2))
    assert np.linalg.norm(expected) > 1e-2
    np.testing.assert_allclose(res.fixtures["soft"].force, expected, atol=1e-4 * (1 + np.linalg.norm(expected)))


def test_fixture_tables_are_validated(robot: RobotModel) -> None:
    ctx = FixtureContext(TCP, robot.lower, robot.upper)
    fx = build_fixtures([{"name": "wall", "kind": "halfspace", "axis": "x", "max": 0.4},
                         {"name": "joints", "kind": "joint_limits"}], "slave.fixtures", ctx)
    assert [f.name for f in fx] == ["wall", "joints"] and fx[0].hard
    np.testing.assert_allclose(fx[0].normal, [-1, 0, 0])
    bad = [
        ([{"name": "w", "kind": "cylinder"}], "slave.fixtures[0].kind"),
        ([{"name": "w", "kind": "halfspace", "axis": "q", "min": 0}], "slave.fixtures[0].axis"),
        ([{"name": "w", "kind": "halfspace", "axis": "x"}], "slave.fixtures[0].axis"),
        ([{"name": "w", "kind": "halfspace", "normal": [0, 0, 0], "offset": 1}], "slave.fixtures[0].normal"),
        ([{"name": "w", "kind": "halfspace", "axis": "x", "min": 0, "colour": 1}], "slave.fixtures[0].colour"),
        ([{"name": "w", "kind": "joint_limits", "rate": -1}], "slave.fixtures[0].rate"),
        ([{"name": "w", "kind": "joint_limits"}, {"name": "w", "kind": "joint_limits"}], "slave.fixtures[1].name"),
        ([{"kind": "joint_limits"}], "slave.fixtures[0].name"),
    ]
    for tables, key in bad:
        with pytest.raises(ConfigError) as exc:
            build_fixtures(tables, "slave.fixtures", ctx)
        assert exc.value.key == key, (tables, exc.value)


def test_bubble_mapping_position_inside_rate_outside() -> None:
    m = BubbleMapping(2.0, np.array([0.05, np.inf, 0.05]), rate_gain=3.0)
    x, v = m(np.array([0.02, 0.3, -0.01]), np.array([0.1, 0.1, 0.1]), 0.01)
    np.testing.assert_allclose(x, [0.04, 0.6, -0.02])
    np.testing.assert_allclose(v, [0.2, 0.2, 0.2])
    # outside on x: position saturates at k_p r, the origin drifts at k_v (x_m - r)
    for _ in range(100):
        x, v = m(np.array([0.07, 0.0, 0.0]), np.zeros(3), 0.01)
    np.testing.assert_allclose(v[0], 3.0 * 0.02)
    np.testing.assert_allclose(x[0], 2.0 * 0.05 + 99 * 0.01 * 3.0 * 0.02)


def test_feature_terms_match_interaction_matrix_and_finite_differences(robot: RobotModel) -> None:
    from teleop.common.vision import PinholeCamera, interaction_matrix, point_feature_terms

    cam = PinholeCamera()
    rng = np.random.default_rng(1)
    q0 = np.array([0.0, 0.5, 0.0, -1.6, 0.0, 2.1, 0.785398])
    v, a = rng.normal(0, 0.3, 7), rng.normal(0, 1.0, 7)
    P = np.array([[0.62, 0.03, 0.0], [0.6, -0.03, 0.0], [0.7, 0.05, 0.02]])

    def terms(q, qd):
        k = robot.compute(q, qd)
        R, o = k.pose()
        tw, J, dd = k.velocity(), k.jacobian(), k.jdot_qdot()
        return point_feature_terms(cam, R, o, tw[:3], tw[3:], J[:3], J[3:], dd[:3], dd[3:], P), k

    (p, pd, A, c, Z), kin = terms(q0, v)
    at = lambda s: terms(q0 + v * s + 0.5 * a * s * s, v + a * s)[0][0]
    np.testing.assert_allclose((at(1e-5) - at(-1e-5)) / 2e-5, pd, atol=1e-6)
    np.testing.assert_allclose((at(1e-4) - 2 * p + at(-1e-4)) / 1e-8, A @ a + c, atol=1e-3 * (1 + np.abs(A @ a + c).max()))
    # (2.33): ṗ = L J_c^c q̇ with the pixel-scaled interaction matrix (5.2)
    R, _ = kin.pose()
    twist_c = np.concatenate([R.T @ kin.velocity()[:3], R.T @ kin.velocity()[3:]])
    for i in range(P.shape[0]):
        x, y = cam.normalised(p[i])[0]
        np.testing.assert_allclose(np.diag([cam.fu, cam.fv]) @ interaction_matrix(x, y, Z[i]) @ twist_c, pd[i],
                                   atol=1e-9)


def test_euler_rates_matrix() -> None:
    from teleop.common.control.fixtures.orientation import euler_rates_matrix, euler_xyz
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    phi, dphi, ddphi = rng.normal(0, 0.5, 3), rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    R = lambda f: Rotation.from_euler("XYZ", f).as_matrix()
    np.testing.assert_allclose(euler_xyz(R(phi)), phi, atol=1e-12)
    E, EdPd = euler_rates_matrix(phi, dphi)
    h = 1e-6
    W = (R(phi + h * dphi) @ R(phi - h * dphi).T - np.eye(3)) / (2 * h)
    np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], E @ dphi, atol=1e-4)  # O(h |ω|²) of the difference
    # ω̇ = E Φ̈ + Ė Φ̇
    w_at = lambda s: euler_rates_matrix(phi + dphi * s + 0.5 * ddphi * s * s)[0] @ (dphi + ddphi * s)
    np.testing.assert_allclose((w_at(h) - w_at(-h)) / (2 * h), E @ ddphi + EdPd, atol=1e-5)
