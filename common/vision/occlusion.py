"""The occlusion avoidance constraint (5.7)-(5.18) and its robust form (5.19)-(5.30).

A feature point p_t (the tool, or the goal's centroid) must not enter the image region
of a convex occluder that lies in front of it. For each edge (p_a, p_b) of the
occluder's polygon, with p_s = p_a + s (p_b − p_a) (5.7), the minimum-distance
criterion (5.8) asks, for every s in [0, 1],

    (p_t − p_s)ᵀ(p_t − p_s) − t_b (p_t − p_s)ᵀ(ṗ_s − ṗ_t) >= 0,

i.e. the squared distance may shrink at most exponentially with time constant t_b/2,
so it never reaches zero. Writing e(s) = p_s − p_t = e_a + s d (e_a = p_a − p_t,
d = p_b − p_a) the left side is the parabola (5.9)-(5.11) ``|e|² + t_b eᵀė``; with the
feature rates ``ṗ = P q̇`` it is linear in q̇ at its minimising s̄ (5.14)-(5.17):

    t_b e(s̄)ᵀ [(P_a − P_t) + s̄ (P_b − P_a)] q̇ >= −|e(s̄)|²,

whose camera and tool columns are (5.15) and (5.16) (P_a, P_b have zero tool columns;
P_t = [P_c,t  P_t,t] of (5.3)).

Robust form (5.19)-(5.22): the criterion must hold for every relative position error
|Δ_p| <= ``noise`` [px] and rate error |Δ_ṗ| <= ``rate_noise`` [px/s]. Both enter
through e + Δ_p and ė + Δ_ṗ; the worst case shortens e towards the edge
(Δ_p = −ρ_p ê, ê = e(s_0)/|e(s_0)| at the nominal closest point s_0) and points Δ_ṗ
against the separation (Δ_ṗ = −ρ_v ê), then s̄ minimises the perturbed parabola. The
terms (5.23)-(5.28) follow: the gradient row uses e_a + Δ_p, the bound gains
−t_b Δ_ṗᵀ e(s̄) — a state-dependent tightening, not a constant margin. (Derived here:
(5.22) as printed has ``2 t_b Δ_ṗᵀ d s̄`` and ``(p_a − p_t)ᵀ d`` without Δ_p in its
middle term, which do not follow from expanding (5.19); the expansion gives
``t_b Δ_ṗᵀ d s̄`` and ``2 (p_a − p_t + Δ_p)ᵀ d s̄``, used here.)

Acceleration level (5.18): with f = A q̇ − b, the Grönwall form ``ḟ + δ f >= 0`` is
``A q̈ >= −δ f − (Ȧ q̇ − ḃ)``, :func:`gronwall_row`; the caller supplies the drift
``Ȧ q̇ − ḃ`` (the rate of f at q̈ = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["EdgeRow", "closing_speed", "edge_row", "gronwall_row", "inside_convex", "occlusion_row_block", "occlusion_rows",
           "polygon_distance", "segment_crosses_polygon"]

try:  # numpy.einsum without its dispatch layer (what np.einsum calls when optimize=False)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - other numpy layouts
    _einsum = np.einsum
_NEXT: dict[int, np.ndarray] = {}


def _next(m: int) -> np.ndarray:
    """Indices ``[1, ..., m−1, 0]``: ``a[_next(m)]`` is ``np.roll(a, -1, axis=0)`` (the next
    vertex), cached."""
    ix = _NEXT.get(m)
    if ix is None:
        ix = _NEXT[m] = np.roll(np.arange(m), -1)
    return ix


def _dot_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise dot products ``einsum("ij,ij->i", x, y)``."""
    return _einsum("ij,ij->i", x, y)


def _norm_rows(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=1)`` by the same operations (sqrt of the reduced squares)."""
    return np.sqrt(np.add.reduce(x * x, axis=1))


@dataclass(frozen=True)
class EdgeRow:
    """One edge's constraint ``A q̇ >= b`` (5.14) and where it stands."""

    A: np.ndarray
    b: float
    s: float
    #: f = A q̇ − b at the q̇ it was built with (>= 0: satisfied; ~0: active)
    value: float


def _parabola_min(c2: float, c1: float, c0: float) -> float:
    """argmin over [0, 1] of c2 s² + c1 s + c0 (5.11): the vertex if convex, else an end."""
    cands = [0.0, 1.0]
    if c2 > 1e-12:
        s = -c1 / (2.0 * c2)
        if 0.0 < s < 1.0:
            cands.append(s)
    return min(cands, key=lambda s: c2 * s * s + c1 * s + c0)


def edge_row(p_t: np.ndarray, P_t: np.ndarray, p_a: np.ndarray, P_a: np.ndarray, p_b: np.ndarray,
             P_b: np.ndarray, qdot: np.ndarray, t_b: float, noise: float = 0.0, rate_noise: float = 0.0,
             drift_t: np.ndarray | None = None, drift_a: np.ndarray | None = None,
             drift_b: np.ndarray | None = None, s_fixed: float | None = None) -> EdgeRow:
    """The constraint of one edge (p_a, p_b) against p_t, (5.14)-(5.17) or robust (5.20)-(5.22).

    Args:
        p_t, p_a, p_b: pixels (2,); P_t, P_a, P_b: their Jacobians (2, n) in q̇.
        qdot: the current joint velocities (they select s̄, (5.11)).
        t_b: the braking time of (5.8) [s].
        noise, rate_noise: the bounds ρ_p [px], ρ_v [px/s] of Δ_p, Δ_ṗ (5.19).
        drift_*: known feature rates not caused by q̇ (a moving object's own motion,
            Sec. 5.3.1), added to ṗ; None: zero.
    """
    z = np.zeros(2)
    dt_, da_, db_ = (z if v is None else np.asarray(v, float) for v in (drift_t, drift_a, drift_b))
    e_a = p_a - p_t
    d = p_b - p_a
    de_a_P = P_a - P_t
    dd_P = P_b - P_a
    ed_a = de_a_P @ qdot + da_ - dt_
    dd = dd_P @ qdot + db_ - da_
    dd2 = float(d @ d)
    s0 = 0.0 if dd2 <= 0 else float(np.clip(-(e_a @ d) / dd2, 0.0, 1.0))
    e0 = e_a + s0 * d
    n0 = float(np.linalg.norm(e0))
    u = e0 / n0 if n0 > 1e-12 else np.zeros(2)
    dp = -noise * u                                  # Δ_p: towards the edge
    dv = -rate_noise * u                             # Δ_ṗ: closing in
    et = e_a + dp
    c2 = dd2 + t_b * float(d @ dd)
    c1 = 2.0 * float(et @ d) + t_b * (float(et @ dd) + float(d @ (ed_a + dv)))
    c0 = float(et @ et) + t_b * float(et @ (ed_a + dv))
    s = _parabola_min(c2, c1, c0) if s_fixed is None else float(s_fixed)
    es = et + s * d
    A = t_b * (es @ (de_a_P + s * dd_P))
    extra = (da_ - dt_) + s * (db_ - da_) + dv      # rates not through q̇ (+ the worst Δ_ṗ)
    b = -(float(es @ es) + t_b * float(es @ extra))
    return EdgeRow(A=A, b=b, s=s, value=float(A @ qdot) - b)


def occlusion_row_block(p_t: np.ndarray, P_t: np.ndarray, poly: np.ndarray, P_poly: np.ndarray, qdot: np.ndarray,
                        t_b: float, noise: float = 0.0, rate_noise: float = 0.0,
                        drift_t: np.ndarray | None = None, drift_poly: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows ``A q̇ >= b`` of every edge of the polygon ``poly`` (m, 2) (Jacobians (m, 2, n)),
    stacked: ``(A (k, n), b (k,), s (k,), value (k,))``, value = A q̇ − b.

    Per edge, the row at the parabola's minimum s̄ (5.11) and, where it differs, the row
    at the edge point closest to p_t, in that order. Both are instances of the "for all s" of (5.8),
    so the second only adds a valid row; it does not depend on q̇, which keeps the row
    set from chattering when q̇ (hence s̄) jumps between ticks of a discrete controller.
    All edges at once (the same arithmetic as :func:`edge_row`, which is its reference).
    """
    poly = np.asarray(poly, float)
    m = len(poly)
    nx = _next(m)
    a, b = poly, poly[nx]
    Pa, Pb = P_poly, P_poly[nx]
    dt_ = np.zeros(2) if drift_t is None else np.asarray(drift_t, float)
    if drift_poly is None:
        da_ = db_ = np.zeros((m, 2))
    else:
        da_ = np.asarray(drift_poly, float)
        db_ = da_[nx]
    e_a = a - p_t
    d = b - a
    de_P = Pa - P_t[None]
    dd_P = Pb - Pa
    ed_a = de_P @ qdot + da_ - dt_
    dd = dd_P @ qdot + db_ - da_
    dd2 = _dot_rows(d, d)
    safe = np.where(dd2 > 0, dd2, 1.0)
    s0 = np.where(dd2 > 0, np.clip(-_dot_rows(e_a, d) / safe, 0.0, 1.0), 0.0)
    e0 = e_a + s0[:, None] * d
    n0 = _norm_rows(e0)
    u = np.where(n0[:, None] > 1e-12, e0 / np.where(n0 > 1e-12, n0, 1.0)[:, None], 0.0)
    dp, dv = -noise * u, -rate_noise * u
    et = e_a + dp
    c2 = dd2 + t_b * _dot_rows(d, dd)
    edv = ed_a + dv
    c1 = 2.0 * _dot_rows(et, d) + t_b * (_dot_rows(et, dd) + _dot_rows(d, edv))
    c0 = _dot_rows(et, et) + t_b * _dot_rows(et, edv)
    vert = np.where(c2 > 1e-12, -c1 / np.where(c2 > 1e-12, 2.0 * c2, 1.0), -1.0)
    inside = (c2 > 1e-12) & (vert > 0.0) & (vert < 1.0)
    cand = np.empty((m, 3))
    cand[:, 0] = 0.0
    cand[:, 1] = 1.0
    cand[:, 2] = np.where(inside, vert, 0.0)
    val = c2[:, None] * cand ** 2 + c1[:, None] * cand + c0[:, None]
    val[:, 2] = np.where(inside, val[:, 2], np.inf)
    sbar = cand[np.arange(m), np.argmin(val, axis=1)]
    both = np.concatenate([sbar, s0])
    es = np.concatenate([et, et]) + both[:, None] * np.concatenate([d, d])
    A = t_b * _einsum("ik,ikn->in", es, np.concatenate([de_P, de_P]) + both[:, None, None] * np.concatenate([dd_P, dd_P]))
    extra = np.concatenate([da_ - dt_, da_ - dt_]) + both[:, None] * np.concatenate([db_ - da_, db_ - da_]) \
        + np.concatenate([dv, dv])
    bb = -(_dot_rows(es, es) + t_b * _dot_rows(es, extra))
    f = A @ qdot - bb
    # edge i's s̄ row, then its s_0 row where that differs
    keep = np.empty(2 * m, dtype=bool)
    keep[0::2] = True
    keep[1::2] = np.abs(s0 - sbar) > 1e-6
    order = np.arange(2 * m).reshape(2, m).T.reshape(-1)[keep]
    return A[order], bb[order], both[order], f[order]


def occlusion_rows(p_t: np.ndarray, P_t: np.ndarray, poly: np.ndarray, P_poly: np.ndarray, qdot: np.ndarray,
                   t_b: float, noise: float = 0.0, rate_noise: float = 0.0,
                   drift_t: np.ndarray | None = None, drift_poly: np.ndarray | None = None) -> list[EdgeRow]:
    """:func:`occlusion_row_block` as one :class:`EdgeRow` per row."""
    A, b, s, f = occlusion_row_block(p_t, P_t, poly, P_poly, qdot, t_b, noise, rate_noise, drift_t, drift_poly)
    return [EdgeRow(A=A[i], b=float(b[i]), s=float(s[i]), value=float(f[i])) for i in range(len(b))]


def gronwall_row(A: np.ndarray, b: float, qdot: np.ndarray, drift: float, delta: float) -> tuple[np.ndarray, float]:
    """(5.18): ``A q̈ >= −δ (A q̇ − b) − drift`` with drift = Ȧ q̇ − ḃ; returns (A, b')."""
    return A, -delta * (float(A @ qdot) - b) - drift


def inside_convex(p: np.ndarray, poly: np.ndarray, margin: float = 0.0) -> bool:
    """Whether p lies inside the convex polygon (either orientation), by ``margin`` [px] at least."""
    poly = np.asarray(poly, float)
    q = poly[_next(len(poly))]
    e = q - poly
    cr = e[:, 0] * (p[1] - poly[:, 1]) - e[:, 1] * (p[0] - poly[:, 0])
    ln = _norm_rows(e)
    dist = cr / np.where(ln > 0, ln, 1.0)
    return bool(np.all(dist > margin) or np.all(dist < -margin))


def polygon_distance(p: np.ndarray, poly: np.ndarray) -> float:
    """Image distance [px] from p to the convex polygon (0 inside it): the nearest point of
    its edges, min over s of |p_s − p| (5.7)."""
    poly = np.asarray(poly, float)
    if len(poly) >= 3 and inside_convex(p, poly):
        return 0.0
    a = poly
    d = poly[_next(len(poly))] - a
    dd = _dot_rows(d, d)
    s = np.clip(_dot_rows(np.asarray(p, float) - a, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return float(np.min(_norm_rows(a + s[:, None] * d - p)))


def closing_speed(p: np.ndarray, poly: np.ndarray, vel: np.ndarray) -> float:
    """How fast [px/s] the convex polygon ``poly`` (m, 2), its vertices moving at ``vel``
    (m, 2) [px/s], closes in on the still point p: the rate of decrease of |p − p_s̄| at
    its nearest point p_s̄ = p_a + s̄ (p_b − p_a) (5.7), whose velocity is
    (1 − s̄) ṗ_a + s̄ ṗ_b, projected on the unit vector from p_s̄ to p (negative: moving
    away; +inf with p inside)."""
    poly, vel = np.asarray(poly, float), np.asarray(vel, float)
    p = np.asarray(p, float)
    if len(poly) >= 3 and inside_convex(p, poly):
        return math.inf
    nx = _next(len(poly))
    a, d = poly, poly[nx] - poly
    dd = _dot_rows(d, d)
    s = np.clip(_dot_rows(p - a, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    near = a + s[:, None] * d
    i = int(np.argmin(_norm_rows(near - p)))
    r = p - near[i]
    n = math.sqrt(float(r.dot(r)))                 # np.linalg.norm's operations
    if n < 1e-12:
        return math.inf
    v = (1.0 - s[i]) * vel[i] + s[i] * vel[nx[i]]
    return float(v @ r / n)


def segment_crosses_polygon(p0: np.ndarray, p1: np.ndarray, poly: np.ndarray) -> bool:
    """Whether the straight image path p0 → p1 passes through the convex polygon's interior
    (S_O exit, Sec. 5.4.4): Cyrus-Beck clipping of the segment against the edges."""
    poly = np.asarray(poly, float)
    q = poly[_next(len(poly))]
    e = q - poly
    c = poly.mean(axis=0)
    # inward normals (either orientation)
    nrm = np.empty_like(e)
    nrm[:, 0] = -e[:, 1]
    nrm[:, 1] = e[:, 0]
    flip = _dot_rows(nrm, c - poly) < 0
    nrm[flip] *= -1.0
    d = np.asarray(p1, float) - np.asarray(p0, float)
    num = _dot_rows(nrm, np.asarray(p0, float) - poly)   # >= 0 inside that edge
    den = nrm @ d
    lo, hi = 0.0, 1.0
    for nu, de in zip(num.tolist(), den.tolist()):
        if abs(de) < 1e-12:
            if nu <= 0:
                return False
            continue
        s = -nu / de
        if de > 0:
            lo = max(lo, s)
        else:
            hi = min(hi, s)
        if lo >= hi:
            return False
    return hi - lo > 1e-9
