"""Tests of teleop.common.control.robot_model: derivatives by finite differences, dynamics
against closed forms and independent pinocchio algorithms, perturbation, snapshot."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from teleop.common.control.robot_model import Kinematics, RobotModel, panda_urdf_path
from teleop.common.errors import ModelError

G0 = 9.81
# planar 2R arm, links along x, joints about z, gravity along -y (as thesis Sec. 3.7)
L1, LC1, LC2, M1, M2, I1, I2 = 2.0, 1.0, 0.8, 10.0, 6.0, 3.0, 2.0


def planar_model() -> pin.Model:
    model = pin.Model()
    model.name = "planar2r"
    parent = 0
    for k, (mass, lc, izz, offset) in enumerate(((M1, LC1, I1, 0.0), (M2, LC2, I2, L1))):
        placement = pin.SE3(np.eye(3), np.array([offset, 0.0, 0.0]))
        jid = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{k + 1}")
        inertia = pin.Inertia(mass, np.array([lc, 0.0, 0.0]), np.diag([izz / 2, izz / 2, izz]))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        jframe = model.addJointFrame(jid, -1)
        model.addBodyFrame(f"link{k + 1}", jid, pin.SE3.Identity(), jframe)
        parent = jid
    tip = pin.SE3(np.eye(3), np.array([1.5, 0.0, 0.0]))
    model.addFrame(pin.Frame("tip", parent, model.getFrameId("link2"), tip, pin.FrameType.OP_FRAME))
    model.gravity = pin.Motion(np.array([0.0, -G0, 0.0]), np.zeros(3))
    model.lowerPositionLimit = np.full(2, -np.pi)
    model.upperPositionLimit = np.full(2, np.pi)
    return model


@pytest.fixture(scope="module")
def panda() -> RobotModel:
    return RobotModel.panda(extra_frames=("panda_link4",))


@pytest.fixture(scope="module")
def planar() -> RobotModel:
    return RobotModel.from_pinocchio(planar_model(), "tip", extra_frames=("link2",))


def _states(robot: RobotModel, seed: int, count: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    return [(rng.uniform(lo, hi), rng.uniform(-1.5, 1.5, robot.nv)) for _ in range(count)]


@pytest.fixture(params=["panda", "planar"])
def robot(request: pytest.FixtureRequest, panda: RobotModel, planar: RobotModel) -> RobotModel:
    return panda if request.param == "panda" else planar


# ------------------------------------------------------------------ kinematics
@pytest.mark.parametrize("frame", [None, "extra"])
def test_jacobian_matches_finite_differences_of_pose(robot: RobotModel, frame: str | None) -> None:
    name = None if frame is None else robot.extra_frames[0]
    eps = 1e-6
    for q, v in _states(robot, 1):
        J = robot.compute(q, v).jacobian(name)
        J_fd = np.zeros_like(J)
        for i in range(robot.nv):
            dq = np.zeros(robot.nv)
            dq[i] = eps
            Rp, pp = robot.compute(q + dq, v).pose(name)
            Rm, pm = robot.compute(q - dq, v).pose(name)
            J_fd[:3, i] = (pp - pm) / (2 * eps)
            J_fd[3:, i] = pin.log3(Rp @ Rm.T) / (2 * eps)  # world-frame angular rate
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


def test_velocity_is_jacobian_times_v(robot: RobotModel) -> None:
    for q, v in _states(robot, 2):
        k = robot.compute(q, v)
        np.testing.assert_allclose(k.velocity(), k.jacobian() @ v, atol=1e-12)
        # and it is the time derivative of the pose along q + v t
        dt = 1e-6
        Rp, pp = robot.compute(q + v * dt, v).pose()
        Rm, pm = robot.compute(q - v * dt, v).pose()
        np.testing.assert_allclose(k.velocity()[:3], (pp - pm) / (2 * dt), atol=1e-7)
        np.testing.assert_allclose(k.velocity()[3:], pin.log3(Rp @ Rm.T) / (2 * dt), atol=1e-7)


@pytest.mark.parametrize("frame", [None, "extra"])
def test_jdot_qdot_matches_finite_differences(robot: RobotModel, frame: str | None) -> None:
    name = None if frame is None else robot.extra_frames[0]
    dt = 1e-6
    for q, v in _states(robot, 3):
        a = robot.compute(q, v).jdot_qdot(name)
        Jp = robot.compute(q + v * dt, v).jacobian(name)
        Jm = robot.compute(q - v * dt, v).jacobian(name)
        np.testing.assert_allclose(a, (Jp - Jm) @ v / (2 * dt), atol=1e-6)
        assert np.linalg.norm(a) > 1e-3  # the check is not vacuous


def test_lazy_frame_matches_precomputed(panda: RobotModel) -> None:
    q, v = _states(panda, 4, 1)[0]
    k = panda.compute(q, v)
    other = RobotModel.panda(extra_frames=("panda_link6",)).compute(q, v)
    assert "panda_link6" not in k.frames
    np.testing.assert_allclose(k.jacobian("panda_link6"), other.jacobian("panda_link6"), atol=1e-12)
    np.testing.assert_allclose(k.jdot_qdot("panda_link6"), other.jdot_qdot("panda_link6"), atol=1e-12)
    with pytest.raises(ModelError, match="nope"):
        k.pose("nope")


def test_snapshot_is_read_only_and_survives_later_compute(panda: RobotModel) -> None:
    (q1, v1), (q2, v2) = _states(panda, 5, 2)
    k1 = panda.compute(q1, v1)
    p1, M1 = k1.pose()[1].copy(), k1.M.copy()
    with pytest.raises(AttributeError):
        k1.q = q2  # type: ignore[misc]
    with pytest.raises(ValueError):
        k1.M[0, 0] = 0.0
    k2 = panda.compute(q2, v2)
    np.testing.assert_array_equal(k1.pose()[1], p1)
    np.testing.assert_array_equal(k1.M, M1)
    # a frame first asked for after a newer compute() is still that of k1's state
    fresh = RobotModel.panda().compute(q1, v1)
    np.testing.assert_allclose(k1.jacobian("panda_link3"), fresh.jacobian("panda_link3"), atol=1e-12)
    assert not np.allclose(k2.jacobian("panda_link3"), fresh.jacobian("panda_link3"))
    assert isinstance(k1, Kinematics) and "panda" in repr(k1)


def test_frame_pose_jacobian_is_compute_without_dynamics(robot: RobotModel) -> None:
    """The kinematics-only path (the dual-arm scene's) gives compute()'s bits, for the
    ee, an extra and a not-precomputed frame, and leaves compute()'s snapshot alone."""
    frames = [robot.ee_frame, *robot.extra_frames, "panda_link3" if robot.nq == 7 else "link1"]
    for q, v in _states(robot, 11, 5):
        k = robot.compute(q, v)
        for f in frames:
            R, p, J = robot.frame_pose_jacobian(q, f)
            np.testing.assert_array_equal(R, k.pose(f)[0])
            np.testing.assert_array_equal(p, k.pose(f)[1])
            np.testing.assert_array_equal(J, k.jacobian(f))
    # a frame k first computes after a frame_pose_jacobian at another q is still k's state's
    lazy = "panda_link5" if robot.nq == 7 else "link1"
    k = robot.compute(q, v)
    robot.frame_pose_jacobian(_states(robot, 12, 1)[0][0], lazy)
    np.testing.assert_array_equal(k.jacobian(lazy), robot.frame_pose_jacobian(q, lazy)[2])
    with pytest.raises(ModelError, match="nope"):
        robot.frame_pose_jacobian(q, "nope")
    with pytest.raises(ModelError, match="q"):
        robot.frame_pose_jacobian(np.full(robot.nq, np.nan), robot.ee_frame)


def test_compute_views_are_compute_read_in_place(robot: RobotModel) -> None:
    """The native tick's path: pinocchio's data read in place gives compute()'s bits (B(q)
    from its upper triangle), and snapshot() right after is the snapshot compute() gives."""
    frames = [robot.ee_frame, *robot.extra_frames]
    fids = tuple(robot.frame_id(f) for f in frames)
    assert robot.frame_id(None) == fids[0]
    for q, v in _states(robot, 13, 4):
        k = robot.compute(q, v)
        qv, vv, M, h, views = robot.compute_views(q, v, fids)
        assert qv is not q and vv is not v
        np.testing.assert_array_equal(qv, q)
        upper = np.triu(np.asarray(M))
        np.testing.assert_array_equal(upper + np.triu(upper, 1).T, k.M)
        np.testing.assert_array_equal(h, k.h)
        for f, (R, p, J, a, w) in zip(frames, views, strict=True):
            for x, y in zip((R, p, J, a, w), k._frame(f), strict=True):
                np.testing.assert_array_equal(x, y)
        s = robot.snapshot(qv, vv)
        for name in ("q", "v", "M", "h", "g"):
            np.testing.assert_array_equal(getattr(s, name), getattr(k, name))
        assert s.frames == k.frames
        for f in frames:
            for x, y in zip(s._frame(f), k._frame(f), strict=True):
                np.testing.assert_array_equal(x, y)
    with pytest.raises(ModelError, match="v"):
        robot.compute_views(q, np.full(robot.nv, np.inf), fids)
    with pytest.raises(ModelError, match="nope"):
        robot.frame_id("nope")


# -------------------------------------------------------------------- dynamics
def test_mass_matrix_symmetric_positive_definite(robot: RobotModel) -> None:
    for q, v in _states(robot, 6):
        M = robot.compute(q, v).M
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 1e-6


def test_bias_minus_gravity_is_coriolis_times_v(robot: RobotModel) -> None:
    model = robot.pin_model
    data = model.createData()
    for q, v in _states(robot, 7):
        k = robot.compute(q, v)
        C = pin.computeCoriolisMatrix(model, data, q, v)  # independent algorithm
        np.testing.assert_allclose(k.h - k.g, C @ v, atol=1e-9)
        np.testing.assert_allclose(k.h - k.g, pin.rnea(model, data, q, v, np.zeros(robot.nv)) - k.g, atol=1e-9)
        np.testing.assert_allclose(k.g, pin.rnea(model, data, q, np.zeros(robot.nv), np.zeros(robot.nv)), atol=1e-9)


def test_forward_dynamics_inverts_m_and_h(robot: RobotModel) -> None:
    rng = np.random.default_rng(8)
    for q, v in _states(robot, 8):
        tau = rng.uniform(-5, 5, robot.nv)
        k = robot.compute(q, v)
        a = robot.forward_dynamics(q, v, tau)
        np.testing.assert_allclose(k.M @ a + k.h, tau, atol=1e-8)
        np.testing.assert_allclose(robot.inverse_dynamics(q, v, a), tau, atol=1e-8)


def test_planar_dynamics_match_closed_form(planar: RobotModel) -> None:
    # textbook 2R arm with CoM on the link axis (Siciliano et al., Sec. 7.3.2)
    for q, v in _states(planar, 9):
        k = planar.compute(q, v)
        c2 = np.cos(q[1])
        m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2)
        m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
        M = np.array([[m11, m12], [m12, I2 + M2 * LC2**2]])
        g2 = M2 * G0 * LC2 * np.cos(q[0] + q[1])
        g = np.array([(M1 * LC1 + M2 * L1) * G0 * np.cos(q[0]) + g2, g2])
        hh = -M2 * L1 * LC2 * np.sin(q[1])
        Cv = np.array([hh * (2 * v[0] * v[1] + v[1] ** 2), -hh * v[0] ** 2])
        np.testing.assert_allclose(k.M, M, atol=1e-10)
        np.testing.assert_allclose(k.g, g, atol=1e-10)
        np.testing.assert_allclose(k.h, Cv + g, atol=1e-10)
        # tip: 1.5 m along link 2
        p = np.array([L1 * np.cos(q[0]) + 1.5 * np.cos(q[0] + q[1]), L1 * np.sin(q[0]) + 1.5 * np.sin(q[0] + q[1]), 0])
        np.testing.assert_allclose(k.pose()[1], p, atol=1e-12)


# ------------------------------------------------------------------ perturbed
def test_perturbed_scales_inertial_parameters_within_bounds(panda: RobotModel) -> None:
    est = panda.perturbed(0.2, seed=3)
    ratio = est.masses / panda.masses
    assert np.all((ratio >= 0.8) & (ratio <= 1.2))
    assert np.ptp(ratio) > 0.05  # factors differ per body
    lever = np.linalg.norm(est.coms, axis=1) / np.linalg.norm(panda.coms, axis=1)
    assert np.all((lever >= 0.8 - 1e-12) & (lever <= 1.2 + 1e-12))
    for I in est.rotational_inertias:
        ev = np.linalg.eigvalsh(I)
        assert ev[0] > 0 and ev[0] + ev[1] >= ev[2] - 1e-12
    q, v = _states(panda, 10, 1)[0]
    k0, k1 = panda.compute(q, v), est.compute(q, v)
    np.testing.assert_array_equal(k0.jacobian(), k1.jacobian())
    np.testing.assert_array_equal(k0.pose()[1], k1.pose()[1])
    assert not np.allclose(k0.M, k1.M, rtol=1e-3)
    assert not np.allclose(k0.g, k1.g, rtol=1e-3)
    np.testing.assert_array_equal(est.lower, panda.lower)
    np.testing.assert_array_equal(est.effort, panda.effort)


def test_perturbed_is_deterministic_per_seed(panda: RobotModel) -> None:
    a, b, c = panda.perturbed(0.2, 11), panda.perturbed(0.2, 11), panda.perturbed(0.2, 12)
    np.testing.assert_array_equal(a.masses, b.masses)
    np.testing.assert_array_equal(a.rotational_inertias, b.rotational_inertias)
    assert not np.allclose(a.masses, c.masses)
    np.testing.assert_array_equal(panda.perturbed(0.0, 5).masses, panda.masses)


def test_scaled_applies_given_factors(planar: RobotModel) -> None:
    est = planar.scaled(mass=[1.2, 0.8], com=[1.2, 0.8], inertia=1.2)
    np.testing.assert_allclose(est.masses, [12.0, 4.8])
    np.testing.assert_allclose(est.coms[:, 0], [1.2, 0.64])
    np.testing.assert_allclose(est.rotational_inertias[:, 2, 2], [3.6, 2.4])
    with pytest.raises(ModelError, match="mass"):
        planar.scaled(mass=[1.0, -1.0])
    with pytest.raises(ModelError, match="shape"):
        planar.scaled(inertia=[1.0, 1.0, 1.0])


# -------------------------------------------------------------------- builders
def test_panda_model_shape_and_limits(panda: RobotModel) -> None:
    assert (panda.nq, panda.nv) == (7, 7)
    np.testing.assert_allclose(panda.effort, [87, 87, 87, 87, 12, 12, 12])
    assert panda.lower[3] == pytest.approx(-3.0718) and panda.upper[5] == pytest.approx(3.7525)
    assert panda_urdf_path().name == "panda.urdf"
    full = RobotModel.from_urdf(panda_urdf_path(), "panda_hand_tcp")
    assert full.nq == 9  # fingers not locked


def test_bad_inputs_raise_model_error(panda: RobotModel, tmp_path) -> None:
    with pytest.raises(ModelError, match="no_such_frame"):
        RobotModel.from_urdf(panda_urdf_path(), "no_such_frame")
    with pytest.raises(ModelError, match="not found"):
        RobotModel.from_urdf(tmp_path / "missing.urdf", "x")
    with pytest.raises(ModelError, match="no_joint"):
        RobotModel.from_urdf(panda_urdf_path(), "panda_hand", locked_joints=("no_joint",))
    with pytest.raises(ModelError, match=r"q must have shape \(7,\)"):
        panda.compute(np.zeros(6), np.zeros(7))
    with pytest.raises(ModelError, match="non-finite"):
        panda.compute(np.full(7, np.nan), np.zeros(7))
    with pytest.raises(ModelError, match="rel_error"):
        panda.perturbed(1.5, 0)
