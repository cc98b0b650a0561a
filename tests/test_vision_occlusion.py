"""Chapter 5 geometry: feature Jacobians (5.2)-(5.3) against finite differences, the
occlusion constraint (5.7)-(5.18) and its robust form (5.19)-(5.30) in closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from qpsolvers import solve_qp
from scipy.spatial.transform import Rotation

from teleop.common.vision.camera import PinholeCamera
from teleop.common.vision.features import (convex_hull, polygon_features, polygon_moments, tool_point_features,
                                           world_point_features)
from teleop.common.vision.occlusion import edge_row, inside_convex, occlusion_rows

CAM = PinholeCamera(640, 480, 500.0, 500.0, 320.0, 240.0)


def _pose(rng):
    R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    o = rng.normal(0, 0.1, 3)
    return R, o


def _advance(R, o, J_c, qd, h):
    tw = J_c @ qd
    return Rotation.from_rotvec(tw[3:] * h).as_matrix() @ R, o + tw[:3] * h


def test_tool_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(5):
        R, o = _pose(rng)
        J_c, J_t = rng.normal(size=(6, 7)), rng.normal(size=(3, 7))
        P_t = o + R @ np.array([0.05, -0.04, 0.6])
        qc, qt = rng.normal(size=7), rng.normal(size=7)
        p, P_ct, P_tt, Z = tool_point_features(CAM, R, o, J_c, P_t, J_t)
        h = 1e-6
        R2, o2 = _advance(R, o, J_c, qc, h)
        p2 = tool_point_features(CAM, R2, o2, J_c, P_t + h * J_t @ qt, J_t)[0]
        R0, o0 = _advance(R, o, J_c, qc, -h)
        p0 = tool_point_features(CAM, R0, o0, J_c, P_t - h * J_t @ qt, J_t)[0]
        fd = (p2 - p0) / (2 * h)
        np.testing.assert_allclose(P_ct @ qc + P_tt @ qt, fd, rtol=1e-5, atol=1e-4)
        # the tool's own motion matters: without P_t,t the rate is wrong
        assert np.linalg.norm(P_tt @ qt) > 1.0


def test_polygon_area_centroid_jacobians_match_finite_differences():
    rng = np.random.default_rng(2)
    R, o = _pose(rng)
    J_c = rng.normal(size=(6, 7))
    centre = o + R @ np.array([0.0, 0.0, 0.8])
    pts = centre + np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0.01]])
    qd = rng.normal(size=7)
    p, P, Z = world_point_features(CAM, R, o, J_c, pts)
    a, c, P_a, P_com = polygon_features(p, P)
    h = 1e-6
    R2, o2 = _advance(R, o, J_c, qd, h)
    R0, o0 = _advance(R, o, J_c, qd, -h)
    p2 = world_point_features(CAM, R2, o2, J_c, pts)[0]
    p0 = world_point_features(CAM, R0, o0, J_c, pts)[0]
    np.testing.assert_allclose(P @ qd, (p2 - p0) / (2 * h), rtol=1e-5, atol=1e-4)
    a2, c2 = polygon_moments(p2)[:2]
    a0, c0 = polygon_moments(p0)[:2]
    assert P_a @ qd == pytest.approx((a2 - a0) / (2 * h), rel=1e-5, abs=1e-3)
    np.testing.assert_allclose(P_com @ qd, (c2 - c0) / (2 * h), rtol=1e-5, atol=1e-4)
    # the moments themselves: a unit square
    a1, c1 = polygon_moments(np.array([[0, 0], [2, 0], [2, 2], [0, 2.0]]))[:2]
    assert a1 == pytest.approx(4.0) and np.allclose(c1, [1, 1])


def test_convex_hull_is_the_silhouette_of_a_box():
    rng = np.random.default_rng(3)
    R, o = _pose(rng)
    c = o + R @ np.array([0.02, 0.01, 0.7])
    box = c + np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.04, 0.04) for z in (-0.03, 0.03)])
    p = CAM.project((box - o) @ R)
    hull = convex_hull(p)
    assert 4 <= len(hull) <= 6
    assert polygon_moments(p[hull])[0] > 0
    for i in set(range(8)) - set(hull):                      # the others project inside
        assert inside_convex(p[i], p[hull], margin=-1e-9)


def _square(center, half):
    return center + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])


def _run_image_plane(noise_bound, use_constraint, robust, tell_motion, seed=0, steps=500):
    """The tool point p_t (integrator ṗ_t = u) is driven through a square moving at 80 px/s
    towards it; the QP keeps u close to the command subject to the occlusion rows."""
    rng = np.random.default_rng(seed)
    dt, t_b = 0.004, 0.1
    p = np.array([100.0, 240.0])
    center, vel = np.array([300.0, 240.0]), np.array([-80.0, 0.0])
    u_cmd = np.array([150.0, 0.0])
    u = np.zeros(2)
    inside = 0
    dmin = np.inf
    for _ in range(steps):
        poly = _square(center, 40.0)
        pm = p + rng.uniform(-noise_bound, noise_bound, 2)
        polym = poly + rng.uniform(-noise_bound, noise_bound, poly.shape)
        if use_constraint:
            rows = occlusion_rows(pm, np.eye(2), polym, np.zeros((4, 2, 2)), u, t_b,
                                  noise=2 * noise_bound if robust else 0.0,
                                  rate_noise=150.0 if robust else 0.0,
                                  drift_poly=np.tile(vel, (4, 1)) if tell_motion else None)
            G = -np.array([r.A for r in rows])  # A u >= b  ->  -A u <= -b
            h = -np.array([r.b for r in rows])
            u = solve_qp(np.eye(2), -u_cmd, G, h, solver="piqp")
            assert u is not None
        else:
            u = u_cmd
        p = p + dt * u
        center = center + dt * vel
        inside += inside_convex(p, _square(center, 40.0))
        dmin = min(dmin, _dist(p, _square(center, 40.0)))
    return inside, dmin


def _dist(p, poly):
    q = np.roll(poly, -1, axis=0)
    best = np.inf
    for a, b in zip(poly, q):
        d = b - a
        s = np.clip((p - a) @ d / (d @ d), 0, 1)
        best = min(best, float(np.linalg.norm(a + s * d - p)))
    return -best if inside_convex(p, poly) else best


def test_constraint_keeps_point_outside_moving_polygon():
    # without the constraint the command drives the point through the square
    assert _run_image_plane(0.0, use_constraint=False, robust=False, tell_motion=False)[0] > 0
    # the nominal rows let the distance decay at most exponentially (time constant t_b/2):
    # the point slides along towards the edge without crossing it
    inside, dmin = _run_image_plane(0.0, use_constraint=True, robust=False, tell_motion=True, steps=300)
    assert inside == 0 and dmin > 0.0


def test_robust_constraint_under_noise_and_unmodelled_motion():
    # the nominal rows, blind to the square's motion and fed noisy features, let it in
    assert _run_image_plane(1.0, use_constraint=True, robust=False, tell_motion=False)[0] > 0
    for seed in range(3):
        inside, dmin = _run_image_plane(1.0, use_constraint=True, robust=True, tell_motion=False, seed=seed)
        assert inside == 0 and dmin > 0.0


def test_edge_row_is_the_criterion_it_states():
    """A q̇ − b equals the left side of (5.8) at s̄, and s̄ minimises it over [0, 1]."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        p_t, p_a, p_b = rng.uniform(0, 400, (3, 2))
        P_t, P_a, P_b = rng.normal(size=(3, 2, 5))
        qd = rng.normal(size=5)
        t_b = 0.2
        r = edge_row(p_t, P_t, p_a, P_a, p_b, P_b, qd, t_b)

        def crit(s):
            ps = p_a + s * (p_b - p_a)
            vs = P_a @ qd + s * (P_b @ qd - P_a @ qd)
            return (p_t - ps) @ (p_t - ps) - t_b * (p_t - ps) @ (vs - P_t @ qd)

        assert r.value == pytest.approx(crit(r.s), rel=1e-9, abs=1e-6)
        assert r.value <= min(crit(s) for s in np.linspace(0, 1, 201)) + 1e-6


def test_straight_path_test_against_the_polygon():
    from teleop.common.vision.occlusion import segment_crosses_polygon

    sq = _square(np.array([0.0, 0.0]), 1.0)
    assert segment_crosses_polygon(np.array([-3.0, 0.0]), np.array([3.0, 0.2]), sq)
    assert not segment_crosses_polygon(np.array([-3.0, 1.5]), np.array([3.0, 1.2]), sq)
    assert not segment_crosses_polygon(np.array([-3.0, 0.0]), np.array([-1.5, 0.0]), sq)
    assert segment_crosses_polygon(np.array([-3.0, 0.0]), np.array([0.0, 0.0]), sq[::-1])


def test_all_edges_at_once_equal_the_edge_rows():
    from teleop.common.vision.occlusion import edge_row

    rng = np.random.default_rng(5)
    for _ in range(10):
        m, n = 6, 9
        poly = rng.uniform(100, 400, (m, 2))
        P = rng.normal(size=(m, 2, n))
        p_t, P_t, qd = rng.uniform(0, 500, 2), rng.normal(size=(2, n)), rng.normal(size=n) * 20
        drift = rng.normal(size=(m, 2))
        rows = occlusion_rows(p_t, P_t, poly, P, qd, 0.3, 2.0, 20.0, drift_t=np.ones(2), drift_poly=drift)
        ref = []
        for i in range(m):
            j = (i + 1) % m
            args = (p_t, P_t, poly[i], P[i], poly[j], P[j], qd, 0.3, 2.0, 20.0, np.ones(2), drift[i], drift[j])
            r = edge_row(*args)
            ref.append(r)
            d = poly[j] - poly[i]
            s0 = float(np.clip((p_t - poly[i]) @ d / (d @ d), 0, 1))
            if abs(s0 - r.s) > 1e-6:
                ref.append(edge_row(*args, s_fixed=s0))
        assert len(rows) == len(ref)
        for a, b in zip(rows, ref):
            assert a.s == pytest.approx(b.s, abs=1e-12) and a.b == pytest.approx(b.b, rel=1e-9, abs=1e-6)
            np.testing.assert_allclose(a.A, b.A, rtol=1e-9, atol=1e-9)


def test_clip_polygon_to_the_image_keeps_area_and_centroid_jacobians():
    """The occluder's image area/centroid (the silhouette clipped to the image): the clipped
    polygon's Jacobians match finite differences; a polygon inside is unchanged."""
    import numpy as np

    from teleop.common.vision.features import clip_polygon, polygon_features

    rng = np.random.default_rng(0)
    p = np.array([[-50.0, 10.0], [100.0, -30.0], [200.0, 100.0], [20.0, 700.0]])
    P = rng.normal(size=(4, 2, 3))
    cp, cP = clip_polygon(p, P, (0.0, 0.0), (640.0, 480.0))
    assert cp[:, 0].min() >= 0.0 and cp[:, 1].max() <= 480.0 and len(cp) > len(p)
    a, c, Pa, Pc = polygon_features(cp, cP)
    assert a < polygon_features(p, P)[0]
    dq = rng.normal(size=3) * 1e-6
    cp2, _ = clip_polygon(p + np.einsum("ikn,n->ik", P, dq), P, (0.0, 0.0), (640.0, 480.0))
    a2, c2, _, _ = polygon_features(cp2, cP)
    assert abs((a2 - a) - Pa @ dq) < 1e-3 * abs(Pa @ dq)
    np.testing.assert_allclose(c2 - c, Pc @ dq, rtol=1e-3)
    inside = np.array([[10.0, 10.0], [100.0, 10.0], [50.0, 90.0]])
    q, _ = clip_polygon(inside, P[:3], (0.0, 0.0), (640.0, 480.0))
    np.testing.assert_allclose(q, inside)
    assert len(clip_polygon(inside + 1000.0, P[:3], (0.0, 0.0), (640.0, 480.0))[0]) == 0


def test_own_image_velocity_is_the_projections_rate():
    """A world point moving at V under a still camera: −L_v R^T V against finite differences
    of the projection (5.1)."""
    from teleop.common.vision.features import own_image_velocity

    cam = PinholeCamera(640, 480, 500.0, 500.0, 320.0, 240.0)
    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    o = np.array([0.1, -0.2, 0.5])
    P = o + np.array([[0.05, -0.03, 0.4], [-0.1, 0.08, 0.25]]) @ R.T      # in front of the camera
    V = rng.normal(size=(2, 3)) * 0.2
    h = 1e-6
    fd = (cam.project((P + h * V - o) @ R) - cam.project((P - h * V - o) @ R)) / (2 * h)
    np.testing.assert_allclose(own_image_velocity(cam, R, o, P, V), fd, rtol=1e-6, atol=1e-5)


def test_the_servo_qp_gives_the_same_optimum_on_piqp_and_daqp() -> None:
    """``solve_servo_qp``: DAQP (through qpsolvers) agrees with PIQP on a QP with a binding
    row, a binding bound and an infinite bound, and reports an infeasible one as unsolved."""
    from teleop.common.vision.servo import solve_servo_qp

    H, f = np.diag([1.0, 2.0, 1.0]), np.array([-1.0, -1.0, 3.0])
    G, h = np.array([[1.0, 1.0, 0.0]]), np.array([1.0])
    lb, ub = np.array([-np.inf, -1.0, -0.5]), np.array([np.inf, 0.2, 0.5])
    xp, xd = (solve_servo_qp(H, f, G, h, lb, ub, s) for s in ("piqp", "daqp"))
    # min ½ xᵀHx + fᵀx: x2 at its bound 0.2, x1 + x2 <= 1 binding, x3 = -3 clipped to -0.5
    assert np.allclose(xd, [0.8, 0.2, -0.5], atol=1e-9)
    assert np.allclose(xp, xd, atol=1e-6)
    assert solve_servo_qp(H, f, np.array([[1.0, 0, 0], [-1.0, 0, 0]]), np.array([-1.0, -1.0]), lb, ub, "daqp") is None
