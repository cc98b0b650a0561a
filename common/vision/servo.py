"""The visual-servo controllers of the four states (5.31)-(5.38) as one QP over all joints.

The decision variable is the joint velocity q̇ of both arms (camera arm and
teleoperated arm stacked, 14 for two 7-DoF arms): the controller emits velocity
references that the position-controlled arms integrate. (The thesis writes the same
tasks at acceleration level on the integrator chain (3.32) and turns the constraints
into (5.18) by Grönwall's lemma; at velocity level the constraint is (5.14) itself
and each regulation task is the first-order error dynamics ``ṡ = k (s* − s)`` (5.4).)

Cost: ``Σ_i ||A_i q̇ − b_i||²_{Q_i}`` over the state's tasks (:data:`~.servo_fsm.STATE_TASKS`)
with Table 5.1's normalised weights. The weights stated on feature *rates*
(Q_t, Q_g,com, Q_t,tele, Q_c,z; units with s²) weigh the rate residual directly; those
stated on feature *values* (Q_o,com, Q_o,area) weigh the value's error, so on the rate
residual ``P q̇ − k e`` they enter as Q / k² (one unit of rate error buys 1/k of value).
Q_t,tele is printed ``1 · 0.05 I_3 m⁻² s²``; read, like Q_c,z, as 0.05⁻² (a 0.05 m/s
normalisation: the superscript is lost in the print). A small posture term keeps the
self-motion of both arms from drifting.

Constraints: joint position limits as velocity bounds, the FoV band ``p_lo <= p <= p_hi``
for the tool point and the goal's centroid (first-order barriers), and the robust
occlusion rows (5.20)-(5.22) of :mod:`.occlusion` for the tool point and the goal
centroid against the occluder's silhouette whenever the occluder is nearer to the
camera than the point. Not in the thesis's (5.31)-(5.38), which had the real robot's
collision checks beside it ("the camera arm would have collided with the table", Sec.
5.5): clearance rows keep the camera's optical centre and the tool point out of the
occluder (its estimated corners' bounding box grown by ``clearance_camera`` /
``clearance_tool``), ``n^T J q̇ >= -k_clear (d - d_min)`` with n the unit vector from the
box's nearest point, and every occluder corner within ``front_radius`` of the optical
axis at a depth Z >= ``z_front`` in front of the camera; without them the camera, zooming in beside a tall occluder, ends on it or
below its top (a silhouette filling the image, an infeasible QP).

For S_O's exit (5.39) the output's :class:`~.servo_fsm.FsmInputs` carry the image distance
of the tool point and the goal centroid to the occluder's silhouette and the band
ρ_p + t_b (ρ_v + v_o) within which the robust row of a point at rest binds (v_o: the
occluder's own image speed from ``ServoInputs.occluder_velocity``, its measured motion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .camera import PinholeCamera
from .features import (camera_jacobian, clip_polygon, convex_hull, own_image_velocity, polygon_features,
                       tool_point_features, world_point_features)
from .occlusion import closing_speed, occlusion_row_block, polygon_distance, segment_crosses_polygon
from .servo_fsm import STATE_TASKS, FsmInputs, FsmParams

__all__ = ["ServoGains", "ServoInputs", "ServoOutput", "VisualServo"]


def solve_servo_qp(H: np.ndarray, f: np.ndarray, G: np.ndarray | None, h: np.ndarray | None, lb: np.ndarray,
                   ub: np.ndarray, solver: str) -> np.ndarray | None:
    """``qpsolvers.solve_qp(H, f, G, h, lb=lb, ub=ub, solver=solver)``: min ½ q̇ᵀHq̇ + fᵀq̇,
    G q̇ <= h, lb <= q̇ <= ub; None when not solved. ``"piqp"`` calls PIQP's dense solver
    as qpsolvers does (the same setup, settings and status test: the same solution) without
    its per-call checks and wrappers (about 100 us of a 14-variable QP). Any other name goes
    through qpsolvers. ``"daqp"`` (DAQP's dual active-set solver) on the QPs of config A:
    45 us against PIQP's 155 us at p50 (side by side), the same solution to 1.4e-6 relative
    at p50 (PIQP's interior-point tolerance); qpsolvers' wrapper adds about 1 us to DAQP's
    own call (29 against 30 us side by side, the same bits), so there is no direct path."""
    if solver != "piqp":
        from qpsolvers import solve_qp

        return solve_qp(H, f, G, h, lb=lb, ub=ub, solver=solver)
    import piqp

    n = f.shape[0]
    qp = piqp.DenseSolver()
    qp.settings.verbose = False
    qp.setup(H, f, np.zeros((0, n)), np.zeros((0,)), np.zeros((0, n)) if G is None else G, None,
             np.zeros((0,)) if h is None else h, lb, ub)
    return qp.result.x if qp.solve() == piqp.PIQP_SOLVED else None


@dataclass(frozen=True)
class ServoGains:
    """Gains and bounds of the velocity-level tasks and constraints."""

    k_feature: float = 2.0          # [1/s] image features (5.4)
    k_area: float = 1.0             # [1/s] areas
    k_phi: float = 2.0              # [1/s] camera roll
    k_fov: float = 5.0              # [1/s] FoV barrier
    k_limit: float = 5.0            # [1/s] joint-limit barrier
    qd_max: float = 1.5             # [rad/s]
    t_b: float = 0.3                # [s] braking time of (5.8)
    noise: float = 2.0              # ρ_p [px] (5.19)
    rate_noise: float = 20.0        # ρ_v [px/s] (5.19)
    fov_lower: tuple[float, float] = (32.0, 24.0)
    fov_upper: tuple[float, float] = (608.0, 456.0)
    posture: float = 1e-4           # weight of q̇ = k (q0 − q)
    k_posture: float = 0.5
    occlusion: bool = True          # the occlusion rows (off: to show what they do)
    phi_weight: float = 100.0       # Q_φ [s²/rad²] (no Table 5.1 entry)
    area_weight: float = 2000.0 ** -2   # Q_g,area on the rate [s²/px⁴] (no Table 5.1 entry)
    #: Q_t,tele multiplier: at velocity level S_O's eight image tasks outnumber the camera's
    #: six d.o.f. and, at Table 5.1's weight, would slow the tool (the thesis keeps tracking)
    tele_factor: float = 10.0
    #: clearance rows (module docstring): on/off; camera centre and tool point from the occluder's box [m]
    clearance: bool = True
    clearance_camera: float = 0.08
    clearance_tool: float = 0.02
    k_clear: float = 2.0            # [1/s]
    z_front: float = 0.05           # [m] the occluder's corners at least this far in front of the camera ...
    front_radius: float = 0.15      # [m] ... those within this distance of its optical axis
    #: Q_o,com and Q_o,area multiplier (on the value-to-rate conversion Q / k²): at Table
    #: 5.1's weight the occluder's push loses to keeping p_t, p_g still and S_O never ends
    occluder_factor: float = 20.0


@dataclass
class ServoInputs:
    """One tick's geometry (world frame) and references."""

    R_c: np.ndarray                 # camera rotation (3, 3)
    o_c: np.ndarray                 # camera origin (3,)
    J_c: np.ndarray                 # camera Jacobian (6, n), zero on the tool arm's columns
    p_tool: np.ndarray              # tool point (3,)
    J_tool: np.ndarray              # its translational Jacobian (3, n), zero on the camera arm's
    goal: np.ndarray                # goal vertices (m, 3)
    occluder: np.ndarray            # occluder vertices (k, 3)
    q: np.ndarray
    qd: np.ndarray
    q_lower: np.ndarray
    q_upper: np.ndarray
    q0: np.ndarray
    v_tele: np.ndarray              # tool velocity the master asks for, world (3,) [m/s]
    R0_c: np.ndarray = field(default_factory=lambda: np.eye(3))   # camera orientation of the roll reference
    p_t_ref: np.ndarray = field(default_factory=lambda: np.array([112.0, 84.0]))
    p_g_ref: np.ndarray = field(default_factory=lambda: np.array([432.0, 324.0]))
    p_o_ref: np.ndarray = field(default_factory=lambda: np.array([432.0, 84.0]))
    a_g_ref: float = 16500.0
    noise_px: np.ndarray | None = None  # measurement noise added to all features (m+k+1, 2), or None
    #: the occluder's own velocity (world, per vertex (k, 3) [m/s]) from successive
    #: measurements of its pose, or None (unknown: taken as zero); only S_O's exit reads it
    occluder_velocity: np.ndarray | None = None


@dataclass
class ServoOutput:
    qd: np.ndarray
    status: str
    p_t: np.ndarray
    p_g: np.ndarray
    a_g: float
    p_o: np.ndarray
    a_o: float
    occluder_poly: np.ndarray
    occlusion_active: bool
    fov_active: bool
    path_clear: bool
    min_occlusion_value: float
    fsm_inputs: FsmInputs
    #: kinds of the inequality rows that bind ("fov", "occ", "clear")
    binding: tuple[str, ...] = ()


def camera_roll(R0: np.ndarray, R: np.ndarray) -> float:
    """The camera's angle φ about its optical axis from the start orientation ``R0``:
    with R = R0 R_z(φ) R', φ̇ = ω_z^c (to first order)."""
    Rr = R0.T @ R
    return float(math.atan2(Rr[1, 0] - Rr[0, 1], Rr[0, 0] + Rr[1, 1]))


class VisualServo:
    """Builds and solves the QP of the current state (module docstring)."""

    def __init__(self, cam: PinholeCamera, n: int, params: FsmParams | None = None,
                 gains: ServoGains | None = None, solver: str = "piqp") -> None:
        self.cam, self.n = cam, n
        self.p = params or FsmParams()
        self.g = gains or ServoGains()
        self.solver = solver

    def step(self, state: str, x: ServoInputs) -> ServoOutput:
        cam, g, p, n = self.cam, self.g, self.p, self.n
        noise = x.noise_px
        m = len(x.goal)
        Jcc = camera_jacobian(x.R_c, x.J_c)
        p_t, P_t = self._tool(x, Jcc)
        pg_v, Pg_v, Zg = world_point_features(cam, x.R_c, x.o_c, x.J_c, x.goal, Jcc)
        po_v, Po_v, Zo = world_point_features(cam, x.R_c, x.o_c, x.J_c, x.occluder, Jcc)
        if noise is not None:
            p_t = p_t + noise[0]
            pg_v = pg_v + noise[1:1 + m]
            po_v = po_v + noise[1 + m:1 + m + len(po_v)]
        hg = convex_hull(pg_v)
        a_g, c_g, Pa_g, Pc_g = polygon_features(pg_v[hg], Pg_v[hg])
        # corners at or behind the image plane have no projection (a camera gone down
        # beside the occluder): its silhouette is that of the corners in front, and with
        # fewer than three of those it is out of view
        front = Zo > 0.5 * g.z_front
        occ_in_view = int(front.sum()) >= 3
        if not occ_in_view:
            front[:] = True
        ho_idx = np.flatnonzero(front)
        ho = ho_idx[convex_hull(po_v[ho_idx])]
        poly, Ppoly = po_v[ho], Po_v[ho]
        # the occluder's area and centroid as the image shows them (clipped to it); the
        # occlusion rows keep the whole silhouette
        cp, cP = clip_polygon(poly, Ppoly, (0.0, 0.0), (float(cam.width), float(cam.height)))
        a_o, c_o, Pa_o, Pc_o = polygon_features(cp, cP) if len(cp) else polygon_features(poly, Ppoly)
        if not len(cp) or not occ_in_view:
            a_o, Pa_o = 0.0, np.zeros_like(Pa_o)
        tasks: list[tuple[np.ndarray, np.ndarray, float]] = []
        names = STATE_TASKS[state]["cost"]
        kf = g.k_feature
        e_t = x.p_t_ref - p_t
        e_g = x.p_g_ref - c_g
        for name in names:
            if name == "e_t":
                tasks.append((P_t, kf * e_t, p.Q_t))
            elif name == "e_g_com":
                tasks.append((Pc_g, kf * e_g, p.Q_g_com))
            elif name == "tele":
                tasks.append((x.J_tool, x.v_tele, p.Q_tele * g.tele_factor))
            elif name == "e_phi":
                phi = camera_roll(x.R0_c, x.R_c)
                tasks.append((Jcc[5:6], np.array([-g.k_phi * phi]), g.phi_weight))
            elif name == "e_g_area":
                tasks.append((Pa_g[None, :], np.array([g.k_area * (x.a_g_ref - a_g)]), g.area_weight))
            elif name == "pdot_t":
                tasks.append((P_t, np.zeros(2), p.Q_t))
            elif name == "pdot_g_com":
                tasks.append((Pc_g, np.zeros(2), p.Q_g_com))
            elif name == "e_o_com":
                w = g.occluder_factor * np.array(p.Q_o_com) / kf ** 2
                tasks.append((np.sqrt(w)[:, None] * Pc_o, np.sqrt(w) * kf * (x.p_o_ref - c_o), 1.0))
            elif name == "a_o":
                tasks.append((Pa_o[None, :], np.array([-g.k_area * a_o]), g.occluder_factor * p.Q_o_area / g.k_area ** 2))
            elif name == "v_cz":
                tasks.append((Jcc[2:3], np.zeros(1), p.Q_c_z))
        # ½ q̇ᵀ H q̇ + fᵀ q̇ = ½ Σ w ||A q̇ − b||² (+ const)
        H = g.posture * np.eye(n)
        f = -g.posture * g.k_posture * (x.q0 - x.q)
        for A, b, w in tasks:
            H += w * A.T @ A
            f -= w * A.T @ b
        # inequality rows G q̇ <= h
        G: list[np.ndarray] = []
        h: list[float] = []
        kinds: list[str] = []
        lo, hi = np.array(g.fov_lower), np.array(g.fov_upper)
        fov_pts = [("tool", p_t, P_t)] if "fov_tool" in STATE_TASKS[state]["constraints"] else []
        fov_pts.append(("goal", c_g, Pc_g))
        for _, pt, Pm in fov_pts:
            for k in range(2):
                G.append(-Pm[k]); h.append(g.k_fov * (pt[k] - lo[k])); kinds.append("fov")
                G.append(Pm[k]); h.append(g.k_fov * (hi[k] - pt[k])); kinds.append("fov")
        occ_blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        occ_dist = math.inf
        closing = -math.inf
        # the points the occluder lies in front of (its rows, and S_O's exit terms)
        behind_pts: list[np.ndarray] = []
        if occ_in_view:
            z_occ = float(Zo[front].min())
            z_t = float((x.p_tool - x.o_c) @ x.R_c[:, 2])
            rows_on = g.occlusion and "occlusion" in STATE_TASKS[state]["constraints"]
            for pt, Pm, behind in ((p_t, P_t, z_occ < z_t), (c_g, Pc_g, z_occ < float(Zg.mean()))):
                if not behind:
                    continue
                behind_pts.append(pt)
                if rows_on:
                    occ_blocks.append(occlusion_row_block(pt, Pm, poly, Ppoly, x.qd, g.t_b, g.noise, g.rate_noise))
        for A_o, b_o, _, _ in occ_blocks:   # A q̇ >= b as −A q̇ <= −b
            G.extend(-A_o); h.extend((-b_o).tolist()); kinds.extend(["occ"] * len(b_o))
        lo_b, hi_b = x.occluder.min(axis=0), x.occluder.max(axis=0)
        for pt, J, d_min in ((x.o_c, x.J_c[:3], g.clearance_camera), (x.p_tool, x.J_tool, g.clearance_tool)):
            if not g.clearance or d_min <= 0:
                continue
            near = np.clip(pt, lo_b, hi_b)
            dv = pt - near
            d = float(np.linalg.norm(dv))
            if d < 1e-9 or d > d_min + 0.1:
                continue  # inside (nothing sensible to push along) or far: no row
            G.append(-(dv / d) @ J); h.append(g.k_clear * (d - d_min)); kinds.append("clear")
        # the occluder in front of the camera: every corner's depth Z >= z_front (a corner
        # behind the image plane has no projection: the silhouette would be unbounded);
        # Z = (P - o_c)·z_c, Ż = -z_c·v_c + (z_c × (P - o_c))·ω_c
        zc = x.R_c[:, 2]
        # corners clearly deeper than the band (by far more than rounding) need no exact test
        near_front = ((x.occluder - x.o_c) @ zc <= g.z_front + 0.1 + 1e-6).nonzero()[0] if g.clearance else ()
        for P in x.occluder[near_front] if g.clearance else ():
            r = P - x.o_c
            Z = float(r @ zc)
            if Z > g.z_front + 0.1 or float(np.linalg.norm(r - Z * zc)) > g.front_radius:
                continue  # far in front, or off to the side (the camera may go down beside it)
            row = np.concatenate([-zc, np.cross(zc, r)]) @ x.J_c
            G.append(-row); h.append(g.k_clear * (Z - g.z_front)); kinds.append("clear")
        lb = np.maximum(-g.qd_max, g.k_limit * (x.q_lower - x.q))
        ub = np.minimum(g.qd_max, g.k_limit * (x.q_upper - x.q))
        Gm = np.array(G) if G else None
        hm = np.array(h) if h else None
        if Gm is not None:
            # unit rows: the same feasible set, but the occlusion rows of a silhouette vertex
            # near the camera plane reach 1e10 and the interior-point solver then fails
            nrm = np.sqrt(np.add.reduce(Gm * Gm, axis=1))   # np.linalg.norm(Gm, axis=1)'s operations
            nrm[nrm < 1e-12] = 1.0
            Gm, hm = Gm / nrm[:, None], hm / nrm
        sol = solve_servo_qp(H, f, Gm, hm, lb, np.maximum(ub, lb), self.solver)
        status = "ok"
        if sol is None and Gm is not None:
            # infeasible (rows that conflict: FoV, occlusion, clearance near the occluder):
            # the same QP with every row softened by a slack, the FoV rows cheapest to give
            sol, status = self._relaxed(H, f, Gm, hm, lb, np.maximum(ub, lb), kinds), "relaxed"
        if sol is None:
            # still nothing: hold still, say so
            sol, status = np.zeros(n), "infeasible"
        occ_active = fov_active = False
        bound: tuple[str, ...] = ()
        min_occ = math.inf
        if Gm is not None:
            slack = hm - Gm @ sol
            scale = 1.0 + np.abs(hm) + np.sqrt(np.add.reduce(Gm * Gm, axis=1)) * (1.0 + math.sqrt(float(sol.dot(sol))))
            binding = slack <= 1e-6 * scale
            kinds_a = np.array(kinds)
            bound = tuple(sorted(set(kinds_a[binding].tolist())))
            occ_active = bool(np.any(binding & (kinds_a == "occ")))
            fov_active = bool(np.any(binding & (kinds_a == "fov")))
            values = [blk[3] for blk in occ_blocks if len(blk[3])]
            if values:
                min_occ = min(float(v.min()) for v in values)
        clear = not occ_in_view or not segment_crosses_polygon(p_t, c_g, poly)
        # S_O's exit terms: only its exit (5.39) reads them, and only once the rest of it
        # holds (FsmInputs, ServoFsm.exit_ready), so they are computed in S_O then alone
        v_own = 0.0
        if state == "S_O" and clear and a_o < p.a_o_thr and not occ_active:
            own = None
            if x.occluder_velocity is not None and occ_in_view:
                # the occluder's own image velocity (its silhouette's corners, camera still):
                # ṗ_i = −L_v,i R_cᵀ V_i; v_own its fastest corner's speed
                own = own_image_velocity(cam, x.R_c, x.o_c, x.occluder[ho], np.asarray(x.occluder_velocity, float)[ho])
                v_own = float(np.linalg.norm(own, axis=1).max())
            for pt in behind_pts:
                occ_dist = min(occ_dist, polygon_distance(pt, poly))
                if own is not None:
                    closing = max(closing, closing_speed(pt, poly, own))
        fin = FsmInputs(e_t=float(np.linalg.norm(e_t)), e_g_com=float(np.linalg.norm(e_g)), a_g=float(a_g),
                        a_o=float(a_o), fov_active=fov_active, occlusion_active=occ_active, path_clear=clear,
                        occluder_distance=occ_dist, exit_distance=g.noise + g.t_b * (g.rate_noise + v_own),
                        occluder_closing=closing, closing_bound=g.rate_noise)
        return ServoOutput(qd=np.asarray(sol, float), status=status, p_t=p_t, p_g=c_g, a_g=float(a_g), p_o=c_o,
                           a_o=float(a_o), occluder_poly=poly, occlusion_active=occ_active, fov_active=fov_active,
                           path_clear=clear, min_occlusion_value=min_occ, fsm_inputs=fin, binding=bound)

    #: slack weights of the relaxed QP per row kind (a FoV band gives way before an
    #: occlusion or a clearance row)
    SLACK_WEIGHT = {"fov": 1e2, "occ": 1e6, "clear": 1e6}

    def _relaxed(self, H: np.ndarray, f: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray,
                 ub: np.ndarray, kinds: list[str]) -> np.ndarray | None:
        """min ½ q̇ᵀHq̇ + fᵀq̇ + ½ Σ w_k s_k² s.t. G q̇ − s <= h, s >= 0, lb <= q̇ <= ub."""
        n, m = len(f), len(h)
        w = np.array([self.SLACK_WEIGHT[k] for k in kinds])
        Ha = np.zeros((n + m, n + m))
        Ha[:n, :n] = H
        Ha[n:, n:] = np.diag(w)
        fa = np.concatenate([f, np.zeros(m)])
        Ga = np.hstack([G, -np.eye(m)])
        la = np.concatenate([lb, np.zeros(m)])
        ua = np.concatenate([ub, np.full(m, 1e9)])
        sol = solve_servo_qp(Ha, fa, Ga, h, la, ua, self.solver)
        return None if sol is None else np.asarray(sol[:n], float)

    def _tool(self, x: ServoInputs, J_cc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        p_t, P_ct, P_tt, _ = tool_point_features(self.cam, x.R_c, x.o_c, x.J_c, x.p_tool, x.J_tool, J_cc)
        return p_t, P_ct + P_tt
