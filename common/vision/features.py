"""Image features of chapter 5 and their Jacobians in the joint velocities (5.2)-(5.3).

All features are in pixels of a :class:`~.camera.PinholeCamera`. A camera pose is its
rotation ``R`` (columns x_c, y_c, z_c in the world) and origin ``o``; its world Jacobian
``J_c`` (6, n) maps joint velocities to (ȯ, ω) in the world, so the camera twist in
F_c is ``J_c^c q̇ = blockdiag(Rᵀ, Rᵀ) J_c q̇`` (5.2).

* Points fixed in the world (goal and occluder vertices): ``ṗ = L J_c^c q̇ = P_c q̇`` (5.2).
* The teleoperated tool point (5.3): ``ṗ_t = L [v_c − v_t^c; ω_c]`` with
  ``v_t^c = Rᵀ J_t q̇_t``, so ``P_t,t = L[:, :3] (−Rᵀ) J_t`` next to ``P_c,t = L J_c^c``.
* Polygon features (goal and occluder): area ``a`` and centroid ``p_com`` of the
  projected polygon. For a polygon these image moments are exact functions of its
  vertices (shoelace formulae), so their interaction matrices are the chain rule
  ``∂a/∂p_i · P_i`` through the vertices' own (the moments of [120] reduce to these
  for polygonal regions).
* The occluder's image region is the convex hull of its projected vertices (the
  silhouette of a convex solid), :func:`convex_hull`.
"""

from __future__ import annotations

import numpy as np

from .camera import PinholeCamera

try:  # numpy.einsum without its dispatch layer (what np.einsum calls when optimize=False)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - other numpy layouts
    _einsum = np.einsum
_ROLL: dict[int, tuple[np.ndarray, np.ndarray]] = {}
_EYE2_ROWS = np.eye(2)[:, None, :]


def _neighbours(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the next and the previous vertex of m: ``np.roll(a, -1 / +1, axis=0)``."""
    ix = _ROLL.get(m)
    if ix is None:
        ix = _ROLL[m] = (np.roll(np.arange(m), -1), np.roll(np.arange(m), 1))
    return ix

__all__ = ["camera_jacobian", "convex_hull", "own_image_velocity", "pixel_interaction", "polygon_moments", "polygon_features",
           "tool_point_features", "world_point_features"]


def camera_jacobian(R: np.ndarray, J_c: np.ndarray) -> np.ndarray:
    """J_c^c of (5.2): the world Jacobian (6, n) of (ȯ, ω) expressed in F_c."""
    out = np.empty_like(J_c, dtype=float)
    out[:3] = R.T @ J_c[:3]
    out[3:] = R.T @ J_c[3:]
    return out


def pixel_interaction(cam: PinholeCamera, P_c: np.ndarray) -> np.ndarray:
    """Pixel interaction matrices (m, 2, 6) of points (m, 3) in F_c [(v_c, ω_c) → (u̇, v̇)]."""
    P = np.atleast_2d(P_c)
    Z = P[:, 2]
    x, y = P[:, 0] / Z, P[:, 1] / Z
    fu, fv = cam.fu, cam.fv
    out = np.empty((P.shape[0], 2, 6))
    out[:, 0, 0] = fu * (-1.0 / Z)
    out[:, 0, 1] = fu * 0.0
    out[:, 0, 2] = fu * (x / Z)
    out[:, 0, 3] = fu * (x * y)
    out[:, 0, 4] = fu * -(1.0 + x * x)
    out[:, 0, 5] = fu * y
    out[:, 1, 0] = fv * 0.0
    out[:, 1, 1] = fv * (-1.0 / Z)
    out[:, 1, 2] = fv * (y / Z)
    out[:, 1, 3] = fv * (1.0 + y * y)
    out[:, 1, 4] = fv * (-x * y)
    out[:, 1, 5] = fv * -x
    return out


def own_image_velocity(cam: PinholeCamera, R: np.ndarray, o: np.ndarray, P_w: np.ndarray,
                       V_w: np.ndarray) -> np.ndarray:
    """Image velocities (m, 2) [px/s] of world points (m, 3) moving at V_w (m, 3) [m/s] seen
    by a still camera: ṗ = −L_v R^T V (the translational columns of (5.2), the motion
    the point's own, Sec. 5.3.1's −L_a [v_a^c 0])."""
    L = pixel_interaction(cam, (np.atleast_2d(P_w) - o) @ R)[:, :, :3]
    return -_einsum("kij,kj->ki", L, np.atleast_2d(V_w) @ R)


def world_point_features(cam: PinholeCamera, R: np.ndarray, o: np.ndarray, J_c: np.ndarray,
                         P_w: np.ndarray, J_cc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (m, 2), ``P_c = L J_c^c`` (m, 2, n) (5.2) and depths (m,) of world points (m, 3)
    (``J_cc``: :func:`camera_jacobian` of ``R, J_c`` if the caller has it)."""
    P_c = (np.atleast_2d(P_w) - o) @ R
    L = pixel_interaction(cam, P_c)
    return cam.project(P_c), L @ (camera_jacobian(R, J_c) if J_cc is None else J_cc), P_c[:, 2].copy()


def tool_point_features(cam: PinholeCamera, R: np.ndarray, o: np.ndarray, J_c: np.ndarray, P_t: np.ndarray,
                        J_t: np.ndarray, J_cc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The tool point of (5.3): pixel p_t (2,), P_c,t (2, n_c), P_t,t (2, n_t), depth.

    ``J_t`` (3, n_t) is the tool point's world translational Jacobian in the
    teleoperated arm's joints; ``ṗ_t = P_c,t q̇_c + P_t,t q̇_t`` (``J_cc``: as in
    :func:`world_point_features`).
    """
    P_c = (np.asarray(P_t, float) - o) @ R
    L = pixel_interaction(cam, P_c)[0]
    P_ct = L @ (camera_jacobian(R, J_c) if J_cc is None else J_cc)
    P_tt = L[:, :3] @ (-R.T @ J_t)
    return cam.project(P_c)[0], P_ct, P_tt, float(P_c[2])


def polygon_moments(p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Area, centroid and their gradients for a simple polygon with vertices ``p`` (m, 2).

    Shoelace: ``a = ½ Σ (u_i v_{i+1} − u_{i+1} v_i)`` (signed, taken positive), centroid
    ``c = (1/6a) Σ (p_i + p_{i+1}) cr_i`` with ``cr_i = u_i v_{i+1} − u_{i+1} v_i``.

    Returns:
        ``(a, c, da, dc)``: area [px²], centroid (2,), ``da`` (m, 2) = ∂a/∂p_i, ``dc``
        (2, m, 2) = ∂c/∂p_i.
    """
    p = np.asarray(p, float)
    m = len(p)
    nxt, prv = _neighbours(m)
    q = p[nxt]                                      # p_{i+1}
    cr = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    A2 = cr.sum()                                   # 2 a (signed)
    sgn = 1.0 if A2 >= 0 else -1.0
    a = 0.5 * abs(A2)
    S = ((p + q) * cr[:, None]).sum(axis=0)         # 6 a_signed c
    c = S / (3.0 * A2) if A2 != 0 else p.mean(axis=0)
    # ∂cr_i/∂p_i = (v_{i+1}, −u_{i+1}); ∂cr_{i−1}/∂p_i = (−v_{i−1}, u_{i−1})
    r = p[prv]                                      # p_{i−1}
    dcr_self = np.empty((m, 2))
    dcr_self[:, 0] = q[:, 1]
    dcr_self[:, 1] = -q[:, 0]
    dcr_prev = np.empty((m, 2))
    dcr_prev[:, 0] = -r[:, 1]
    dcr_prev[:, 1] = r[:, 0]
    dA2 = dcr_self + dcr_prev                       # ∂(2a_signed)/∂p_i
    da = 0.5 * sgn * dA2
    # S = Σ_j (p_j + p_{j+1}) cr_j: ∂S/∂p_i = (cr_i + cr_{i−1}) I + (p_i + p_{i+1}) ⊗ dcr_self
    #                                            + (p_{i−1} + p_i) ⊗ dcr_prev
    crp = cr[prv]
    dS = (_einsum("ij,ik->jik", p + q, dcr_self) + _einsum("ij,ik->jik", r + p, dcr_prev)
          + (cr + crp)[None, :, None] * _EYE2_ROWS)
    dc = (dS - S[:, None, None] * dA2[None, :, :] / A2) / (3.0 * A2) if A2 != 0 else np.zeros((2, m, 2))
    return a, c, da, dc


def polygon_features(p: np.ndarray, P: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Area and centroid of the polygon of vertices ``p`` (m, 2) with Jacobians ``P`` (m, 2, n).

    Returns ``(a, c, P_a (n,), P_com (2, n))``: ``ȧ = P_a q̇``, ``ċ = P_com q̇``.
    """
    a, c, da, dc = polygon_moments(p)
    return a, c, _einsum("ik,ikn->n", da, P), _einsum("jik,ikn->jn", dc, P)


def convex_hull(p: np.ndarray) -> np.ndarray:
    """Indices of the convex hull of points (m, 2), counter-clockwise (monotone chain)."""
    pts = np.asarray(p, float).tolist()           # Python floats: the same IEEE arithmetic, faster
    order = sorted(range(len(pts)), key=lambda i: (pts[i][0], pts[i][1]))

    def turn(o: int, a: int, b: int) -> float:
        po, pa, pb = pts[o], pts[a], pts[b]
        return (pa[0] - po[0]) * (pb[1] - po[1]) - (pa[1] - po[1]) * (pb[0] - po[0])

    lower: list[int] = []
    for i in order:
        while len(lower) >= 2 and turn(lower[-2], lower[-1], i) <= 0:
            lower.pop()
        lower.append(i)
    upper: list[int] = []
    for i in reversed(order):
        while len(upper) >= 2 and turn(upper[-2], upper[-1], i) <= 0:
            upper.pop()
        upper.append(i)
    return np.array(lower[:-1] + upper[:-1], dtype=int)


def clip_polygon(p: np.ndarray, P: np.ndarray, lo: tuple[float, float],
                 hi: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The convex polygon ``p`` (m, 2) with vertex Jacobians ``P`` (m, 2, n) clipped to the
    image rectangle [lo, hi] (Sutherland-Hodgman), the new vertices' Jacobians by the chain
    rule: on the edge a -> b cut by the line ``u_k = c``, ``x = a + s (b - a)`` with
    ``s = (c - a_k) / (b_k - a_k)``, ``ṡ = -(ȧ_k (b_k - a_k) + (c - a_k)(ḃ_k - ȧ_k)) / (b_k - a_k)²``.
    This is what a camera measures of the occluder: its area and centroid in the image
    (a silhouette reaching past the image, or nearly through the camera plane, otherwise
    has a huge, meaningless area). Returns (k, 2), (k, 2, n); k = 0 if nothing is inside."""
    p_arr = np.asarray(p, float)
    if len(p_arr) >= 3 and p_arr.ndim == 2 and bool(
            (p_arr[:, 0] >= lo[0]).all() and (p_arr[:, 0] <= hi[0]).all()
            and (p_arr[:, 1] >= lo[1]).all() and (p_arr[:, 1] <= hi[1]).all()):
        return p_arr.copy(), np.array(P, float)   # all inside: every pass keeps every vertex, in order
    pts = [np.asarray(v, float) for v in p]
    jac = [np.asarray(J, float) for J in P]
    for k, c, keep_above in ((0, lo[0], True), (0, hi[0], False), (1, lo[1], True), (1, hi[1], False)):
        if not pts:
            break
        out_p, out_J = [], []
        m = len(pts)
        for i in range(m):
            a, b = pts[i], pts[(i + 1) % m]
            Ja, Jb = jac[i], jac[(i + 1) % m]
            ina = a[k] >= c if keep_above else a[k] <= c
            inb = b[k] >= c if keep_above else b[k] <= c
            if ina:
                out_p.append(a); out_J.append(Ja)
            if ina != inb:
                d = b[k] - a[k]
                s = (c - a[k]) / d
                ds = -(Ja[k] * d + (c - a[k]) * (Jb[k] - Ja[k])) / d ** 2
                out_p.append(a + s * (b - a))
                out_J.append(Ja + s * (Jb - Ja) + np.outer(b - a, ds))
        pts, jac = out_p, out_J
    n = P.shape[2] if P.ndim == 3 else 0
    if len(pts) < 3:
        return np.zeros((0, 2)), np.zeros((0, 2, n))
    return np.array(pts), np.array(jac)
