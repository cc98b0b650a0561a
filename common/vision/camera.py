"""Pinhole camera (5.1), interaction matrices of points (5.2) and the eye-in-hand camera.

Pinhole (5.1): a point P = (x^c, y^c, z^c) in the camera frame F_c projects to
``u = f_u x^c / z^c + o_u``, ``v = f_v y^c / z^c + o_v`` with ``f_u = λ / d_u``,
``f_v = λ / d_v`` [px] (focal length over pixel size). Optical axis z_c, image u along
x_c, v along y_c.

Interaction matrix of a point (5.2): with normalised coordinates x = x^c/z^c,
y = y^c/z^c and the camera twist (v_c, ω_c) in F_c, ``ṡ = L (v_c; ω_c)``::

    L = [[−1/Z, 0, x/Z, x y, −(1 + x²), y],
         [0, −1/Z, y/Z, 1 + y², −x y, −x]]

scaled by (f_u, f_v) per row for pixel features; ``ṗ = L J_c^c(q) q̇`` (2.33).

Second order (for the acceleration-level band fixture (2.34)): a point fixed in the
world at d = P_w − o from the camera origin o has ``P_c = Rᵀ d``,
``Ṗ_c = Rᵀ (−ȯ − ω × d)`` and ``P̈_c = Rᵀ (−ö − ω̇ × d + 2 ω × ȯ + ω × (ω × d))``, linear
in q̈ through ö = J_v q̈ + a_v, ω̇ = J_ω q̈ + a_ω. Then
``ü = f_u (Ẍ/Z − 2 Ẋ Ż/Z² − X Z̈/Z² + 2 X Ż²/Z³)`` (and v alike):
:func:`point_feature_terms` returns u, u̇, ∂ü/∂q̈ and the drift.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from teleop.common.errors import ConfigError
from teleop.common.control.robot_model import Kinematics
from teleop.common.validate import choice, number

__all__ = ["EyeInHandCamera", "PinholeCamera", "interaction_matrix", "point_feature_terms"]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of (5.1): image size [px], focal lengths f_u, f_v [px], principal point."""

    width: int = 640
    height: int = 480
    fu: float = 500.0
    fv: float = 500.0
    ou: float = 320.0
    ov: float = 240.0

    def project(self, P_c: np.ndarray) -> np.ndarray:
        """Pixels (m, 2) of points (m, 3) in the camera frame (5.1)."""
        P = np.atleast_2d(P_c)
        out = np.empty((P.shape[0], 2))
        out[:, 0] = self.fu * P[:, 0] / P[:, 2] + self.ou
        out[:, 1] = self.fv * P[:, 1] / P[:, 2] + self.ov
        return out

    def normalised(self, p: np.ndarray) -> np.ndarray:
        """Normalised coordinates (x, y) of pixels (m, 2)."""
        p = np.atleast_2d(p)
        out = np.empty((p.shape[0], 2))
        out[:, 0] = (p[:, 0] - self.ou) / self.fu
        out[:, 1] = (p[:, 1] - self.ov) / self.fv
        return out

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K (OpenCV convention)."""
        return np.array([[self.fu, 0.0, self.ou], [0.0, self.fv, self.ov], [0.0, 0.0, 1.0]])


def interaction_matrix(x: float, y: float, Z: float) -> np.ndarray:
    """L of a point in normalised coordinates (5.2), shape (2, 6) [(v_c, ω_c) → (ẋ, ẏ)]."""
    return np.array([[-1.0 / Z, 0.0, x / Z, x * y, -(1.0 + x * x), y],
                     [0.0, -1.0 / Z, y / Z, 1.0 + y * y, -x * y, -x]])


def point_feature_terms(cam: PinholeCamera, R: np.ndarray, o: np.ndarray, o_dot: np.ndarray, w: np.ndarray,
                        J_o: np.ndarray, J_w: np.ndarray, a_o: np.ndarray, a_w: np.ndarray, P_w: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Image features of world points and their first and second derivatives.

    Args:
        cam: intrinsics.
        R, o: camera rotation (columns x_c, y_c, z_c in the world) and origin.
        o_dot, w: camera origin velocity and angular velocity (world).
        J_o, J_w: their Jacobians (3, nv); a_o, a_w: their drifts (q̈ = 0).
        P_w: world points (m, 3).

    Returns:
        ``(p, p_dot, A, c, Z)``: pixels (m, 2), their rates (m, 2), ∂p̈/∂q̈ (m, 2, nv),
        drifts (m, 2) with ``p̈ = A q̈ + c``, and depths (m,).
    """
    P_w = np.atleast_2d(P_w)
    d = P_w - o                                         # (m, 3), world
    Rt = R.T
    P = d @ R                                           # rows: R^T d
    Pd = (-o_dot - _cross(w, d)) @ R                    # Ṗ_c
    D = (-a_o + _cross(d, a_w) + 2.0 * _cross(w, o_dot) + _cross(w, _cross(w, d))) @ R
    # M_i = R^T (-J_o + [d_i]x J_w) = R^T (-J_o) + R^T (d_i x J_w columns), (m, 3, nv)
    dxJ = _cross(d[:, None, :], J_w.T[None, :, :])          # (m, nv, 3): d_i x (J_w e_k)
    M = (Rt @ -J_o)[None, :, :] + np.einsum("ij,mkj->mik", Rt, dxJ)
    X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
    Xd, Yd, Zd = Pd[:, 0], Pd[:, 1], Pd[:, 2]
    p = np.column_stack([cam.fu * X / Z + cam.ou, cam.fv * Y / Z + cam.ov])
    pd = np.column_stack([cam.fu * (Xd / Z - X * Zd / Z**2), cam.fv * (Yd / Z - Y * Zd / Z**2)])
    Zc = Z[:, None]
    A = np.stack([cam.fu * (M[:, 0] / Zc - (X / Z**2)[:, None] * M[:, 2]),
                  cam.fv * (M[:, 1] / Zc - (Y / Z**2)[:, None] * M[:, 2])], axis=1)
    c = np.column_stack([
        cam.fu * (D[:, 0] / Z - 2 * Xd * Zd / Z**2 - X * D[:, 2] / Z**2 + 2 * X * Zd**2 / Z**3),
        cam.fv * (D[:, 1] / Z - 2 * Yd * Zd / Z**2 - Y * D[:, 2] / Z**2 + 2 * Y * Zd**2 / Z**3)])
    return p, pd, A, c, Z.copy()


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (m, 3) and/or (3,) arrays (numpy.cross without its overhead)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _skews(d: np.ndarray) -> np.ndarray:
    """[d_i]x for rows of d, (m, 3, 3)."""
    z = np.zeros(d.shape[0])
    return np.stack([np.column_stack([z, -d[:, 2], d[:, 1]]), np.column_stack([d[:, 2], z, -d[:, 0]]),
                     np.column_stack([-d[:, 1], d[:, 0], z])], axis=1)


class EyeInHandCamera:
    """The slave's camera and the square object it watches (Sec. 2.5.2).

    ``[slave.options.camera]``: ``frame`` (default ``panda_hand_tcp``; optical axis its
    z), ``width``, ``height`` [px], ``focal`` [px] (f_u = f_v), ``mode``
    (``"geometric"``: projection of the known object plus white pixel noise ``noise``
    [px]; ``"render"``: MuJoCo's offscreen image at ``render_rate`` [Hz], OpenCV
    detects the square), ``noise`` [px]. ``[slave.options.object]``: ``center`` (3)
    [m], ``size`` (side [m]) — a square lying flat (normal +z); its four corners are
    the features, in the order (−,−), (+,−), (+,+), (−,+) of (x, y).
    """

    def __init__(self, intrinsics: PinholeCamera, frame: str, corners: np.ndarray, mode: str, noise: float,
                 render_rate: float, dt: float, seed: int) -> None:
        self.cam, self.frame, self.corners = intrinsics, frame, np.asarray(corners, float)
        self.mode, self.noise, self.render_rate, self.dt = mode, float(noise), float(render_rate), float(dt)
        self.rng = np.random.default_rng(seed * 16 + 5)
        self.renderer: Any = None
        #: builds the renderer of the ``render`` mode from the camera (set by the station:
        #: the simulated scene is not this layer's, see teleop.common.sim.camera_render)
        self.renderer_factory: Any = None
        self._held: np.ndarray | None = None
        self._next_frame = 0.0

    def __repr__(self) -> str:
        return (f"EyeInHandCamera({self.cam.width}x{self.cam.height}, f={self.cam.fu:g} px, frame={self.frame!r}, "
                f"mode={self.mode!r}, noise={self.noise:g} px, {len(self.corners)} features)")

    @classmethod
    def from_tables(cls, camera: Mapping[str, Any], obj: Mapping[str, Any] | None, key: str, dt: float,
                    seed: int) -> EyeInHandCamera:
        known = {"frame", "width", "height", "focal", "mode", "noise", "render_rate"}
        for k in camera:
            if k not in known:
                raise ConfigError(f"{key}.camera.{k}", f"unknown camera key; known: {', '.join(sorted(known))}")
        frame = camera.get("frame", "panda_hand_tcp")
        w = int(number(camera.get("width", 640), f"{key}.camera.width", lo=16, hi=4096))
        h = int(number(camera.get("height", 480), f"{key}.camera.height", lo=16, hi=4096))
        f = number(camera.get("focal", 500.0), f"{key}.camera.focal", lo=1.0)
        mode = choice(camera.get("mode", "geometric"), f"{key}.camera.mode", ("geometric", "render"))
        noise = number(camera.get("noise", 0.0), f"{key}.camera.noise", lo=0.0)
        rate = number(camera.get("render_rate", 20.0), f"{key}.camera.render_rate", lo=0.1, hi=1000.0)
        if obj is None:
            raise ConfigError(f"{key}.object", "a camera needs the object it watches (center, size)")
        for k in obj:
            if k not in ("center", "size"):
                raise ConfigError(f"{key}.object.{k}", "unknown object key; known: center, size")
        cen = obj.get("center")
        if not isinstance(cen, (list, tuple)) or len(cen) != 3:
            raise ConfigError(f"{key}.object.center", f"must be 3 numbers [m], got {cen!r}")
        c = np.array([number(x, f"{key}.object.center[{i}]") for i, x in enumerate(cen)])
        s = 0.5 * number(obj.get("size", 0.06), f"{key}.object.size", lo=0.0, lo_open=True)
        corners = c + np.array([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
        return cls(PinholeCamera(w, h, f, f, w / 2.0, h / 2.0), frame, corners, mode, noise, rate, dt, seed)

    # ----------------------------------------------------------------- geometry
    def terms(self, kin: Kinematics) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`point_feature_terms` of the object's corners at a kinematic state."""
        R, o = kin.pose(self.frame)
        J = kin.jacobian(self.frame)
        a = kin.jdot_qdot(self.frame)
        tw = kin.velocity(self.frame)
        return point_feature_terms(self.cam, R, o, tw[:3], tw[3:], J[:3], J[3:], a[:3], a[3:], self.corners)

    def project(self, kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """True features (m, 2) [px] and depths (m,) [m] at a state."""
        R, o = kin.pose(self.frame)
        P_c = (self.corners - o) @ R
        return self.cam.project(P_c), P_c[:, 2].copy()

    def measure(self, t: float, kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """What the camera measures at tick ``t``: features (m, 2) [px], depths (m,) [m].

        ``geometric``: the projection plus white noise every tick. ``render``: a new
        image every 1/render_rate s, the square detected in it (:mod:`.detect`), held
        in between (the depths are the model's: the object is known).
        """
        p, Z = self.project(kin)
        if self.mode == "geometric":
            if self.noise > 0:
                p = p + self.rng.normal(0.0, self.noise, p.shape)
            return p, Z
        if self._held is None or t >= self._next_frame - 1e-9:
            from .detect import detect_square

            if self.renderer is None:
                if self.renderer_factory is None:
                    raise ConfigError("slave.options.camera.mode", "render mode needs a renderer from the station")
                self.renderer = self.renderer_factory(self)
            img = self.renderer.render(kin)
            found = detect_square(img, p)
            # between frames the detection is carried along by the arm's own motion
            # (the model's feature flow since the frame): a 20 Hz detector, not a stale one
            self._held = (found - p) if found is not None else (self._held if self._held is not None else 0.0 * p)
            self._next_frame = t + 1.0 / self.render_rate
        return p + self._held, Z

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
