"""Colour segmentation and solvePnP of the known boxes (the dual-arm slave's ``render`` mode).

Each object has a colour (the goal orange, the occluder green): its pixels are those of
that hue band with enough saturation (the floor and the arms are grey; the dark side
faces keep their hue). The silhouette's outer contour is simplified (convex hull, ``approxPolyDP`` to 2 px)
into its corner pixels; each corner is matched to the nearest predicted silhouette
vertex (the box's known corners at the last estimated pose, projected with the camera's
pose from the kinematics, shifted onto the measured silhouette's centroid), and ``cv2.solvePnP`` (iterative, from that prediction) gives
the box's pose in the camera frame, hence every vertex's depth Z for the interaction
matrices (5.2). A silhouette touching the image border, too small, or with fewer than
four matched corners gives no measurement (the caller keeps its last one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import PinholeCamera

__all__ = ["BoxTracker", "ColourBox", "GOAL_HUE", "OCCLUDER_HUE", "estimate_pose", "segment"]

#: OpenCV hue bands (0..180) of the scene's colours (dual_arm scene: goal rgba (1, .5, 0), occluder (.1, .7, .2))
GOAL_HUE = (5, 30)
OCCLUDER_HUE = (45, 80)


@dataclass(frozen=True)
class ColourBox:
    """A box's model: its 8 corners in its own frame (8, 3) [m] and its hue band."""

    corners: np.ndarray
    hue: tuple[int, int]


def segment(hsv: np.ndarray, hue: tuple[int, int], min_area: float = 40.0) -> np.ndarray | None:
    """The silhouette's corner pixels (k, 2) of the largest blob in the hue band, or None."""
    import cv2

    mask = cv2.inRange(hsv, np.array([hue[0], 80, 15], np.uint8), np.array([hue[1], 255, 255], np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < min_area:
        return None
    x, y, w, h = cv2.boundingRect(c)
    H, W = mask.shape
    if x <= 0 or y <= 0 or x + w >= W or y + h >= H:
        return None  # cut by the image border: the silhouette is not the box's
    hull = cv2.convexHull(c)
    poly = cv2.approxPolyDP(hull, 2.0, True)
    return poly.reshape(-1, 2).astype(float)


def estimate_pose(cam: PinholeCamera, box: ColourBox, corners_px: np.ndarray, R_co: np.ndarray,
                  t_co: np.ndarray, match_px: float = 12.0) -> tuple[np.ndarray, np.ndarray] | None:
    """solvePnP of ``box`` from its silhouette corners, starting at the predicted pose
    (R_co, t_co) (object in the camera frame). Returns the new (R_co, t_co) or None."""
    import cv2

    K = cam.matrix
    X = np.asarray(box.corners, float)
    Pc = X @ R_co.T + t_co
    if np.any(Pc[:, 2] <= 1e-3):
        return None
    pred = cam.project(Pc)
    # the prior may be off by more than the matching radius: first shift the prediction so
    # that its silhouette's centroid is the measured one's
    hull = cv2.convexHull(pred.astype(np.float32))
    pred = pred + (_area_centroid(corners_px.astype(np.float32)) - _area_centroid(hull))
    d = np.linalg.norm(corners_px[:, None, :] - pred[None, :, :], axis=2)
    obj, img, used = [], [], set()
    for i in np.argsort(d.min(axis=1)):
        j = int(d[i].argmin())
        if d[i, j] <= match_px and j not in used:
            used.add(j)
            obj.append(X[j]); img.append(corners_px[i])
    if len(obj) < 4:
        return None
    rvec, _ = cv2.Rodrigues(R_co)
    ok, rvec, tvec = cv2.solvePnP(np.array(obj), np.array(img), K, None, rvec.copy(), np.asarray(t_co, float).reshape(3, 1).copy(),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel()


def _area_centroid(poly: np.ndarray) -> np.ndarray:
    import cv2

    m = cv2.moments(poly.reshape(-1, 1, 2))
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


class BoxTracker:
    """The world pose of one known box, measured at each camera frame (segment + PnP) and
    held between frames; starts at a prior pose (the scenario's placement)."""

    def __init__(self, cam: PinholeCamera, size: np.ndarray, hue: tuple[int, int], center: np.ndarray) -> None:
        h = 0.5 * np.asarray(size, float)
        corners = np.array([h * np.array([sx, sy, sz]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        self.cam, self.box = cam, ColourBox(corners, hue)
        self.R_wo = np.eye(3)
        self.c_w = np.asarray(center, float).copy()
        #: whether the last frame measured the box
        self.seen = False

    def vertices(self) -> np.ndarray:
        """The box's corners (8, 3), world frame, at the last estimate."""
        return self.box.corners @ self.R_wo.T + self.c_w

    def depths(self, R_c: np.ndarray, o_c: np.ndarray) -> np.ndarray:
        """Camera-frame depths Z (8,) of the estimated corners."""
        return (self.vertices() - o_c) @ R_c[:, 2]

    def update(self, hsv: np.ndarray, R_c: np.ndarray, o_c: np.ndarray) -> bool:
        """One frame: ``hsv`` the image (OpenCV HSV), (R_c, o_c) the camera pose when it was taken."""
        px = segment(hsv, self.box.hue)
        est = None
        if px is not None:
            est = estimate_pose(self.cam, self.box, px, R_c.T @ self.R_wo, R_c.T @ (self.c_w - o_c))
        self.seen = est is not None
        if est is not None:
            R_co, t_co = est
            self.R_wo, self.c_w = R_c @ R_co, R_c @ t_co + o_c
        return self.seen
