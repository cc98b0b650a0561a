"""Colour segmentation and solvePnP of the known boxes (the dual-arm slave's ``render`` mode).

Each object has a colour (the goal orange, the occluder green): its pixels are those of
that hue band with enough saturation (the floor and the arms are grey; the dark side
faces keep their hue). The silhouette's outer contour is simplified (convex hull, ``approxPolyDP`` to 2 px)
into its corner pixels; each corner is matched to the nearest predicted silhouette
vertex (the box's known corners at the last estimated pose, projected with the camera's
pose from the kinematics, shifted onto the measured silhouette's centroid), and ``cv2.solvePnP`` (iterative, from that prediction) gives
the box's pose in the camera frame, hence every vertex's depth Z for the interaction
matrices (5.2). Where the image border cuts the silhouette only its corners off the
border are used (the tall occluder enters the image that way, and is tracked from its
known resting place as it does). A silhouette too small or with fewer than four matched
corners (two for the translation alone) gives no measurement (the caller keeps its last one). With two or three matched corners
only the translation is estimated (the orientation kept, a linear least squares on
(5.1)); a cut silhouette is first matched at four times the radius, a translation step
taken, and matched again. A box lost that way is found again by :func:`reacquire`
(hypotheses from two corners, scored by the overlap of silhouettes; from one corner and
depths about the held one where the box enters across an image corner, a blob of
thousands of pixels with a single corner of its own: ``BoxTracker.coarse`` marks such a
measurement, whose depth is centimetres off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import PinholeCamera

__all__ = ["BoxTracker", "ColourBox", "GOAL_HUE", "OCCLUDER_HUE", "estimate_pose", "reacquire", "segment"]

#: OpenCV hue bands (0..180) of the scene's colours (dual_arm scene: goal rgba (1, .5, 0), occluder (.1, .7, .2))
GOAL_HUE = (5, 30)
OCCLUDER_HUE = (45, 80)


@dataclass(frozen=True)
class ColourBox:
    """A box's model: its 8 corners in its own frame (8, 3) [m] and its hue band."""

    corners: np.ndarray
    hue: tuple[int, int]


def segment(hsv: np.ndarray, hue: tuple[int, int], min_area: float = 40.0,
            mask_out: list | None = None) -> tuple[np.ndarray, bool] | None:
    """The silhouette's corner pixels (k, 2) of the largest blob in the hue band and whether
    the image border cuts it (its corners on the border are then dropped: they are not
    the box's), or None. ``mask_out`` receives the blob's mask."""
    import cv2

    mask = cv2.inRange(hsv, np.array([hue[0], 80, 15], np.uint8), np.array([hue[1], 255, 255], np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < min_area:
        return None
    if mask_out is not None:
        blob = np.zeros_like(mask)
        cv2.drawContours(blob, [c], -1, 255, cv2.FILLED)
        mask_out.append(blob)
    hull = cv2.convexHull(c)
    poly = cv2.approxPolyDP(hull, 2.0, True).reshape(-1, 2).astype(float)
    H, W = mask.shape
    inside = (poly[:, 0] > 2) & (poly[:, 1] > 2) & (poly[:, 0] < W - 3) & (poly[:, 1] < H - 3)
    return poly[inside], bool(not inside.all())


def estimate_pose(cam: PinholeCamera, box: ColourBox, corners_px: np.ndarray, R_co: np.ndarray,
                  t_co: np.ndarray, match_px: float = 12.0, cut: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """solvePnP of ``box`` from its silhouette corners, starting at the predicted pose
    (R_co, t_co) (object in the camera frame); ``cut``: the image border cuts the
    silhouette (no centroid alignment then). Returns the new (R_co, t_co) or None."""
    import cv2

    K = cam.matrix
    X = np.asarray(box.corners, float)
    Pc = X @ R_co.T + t_co
    if np.any(Pc[:, 2] <= 1e-3):
        return None
    pred = cam.project(Pc)
    # the prior may be off by more than the matching radius: first shift the prediction so
    # that its silhouette's centroid is the measured one's
    if not cut and len(corners_px) >= 3:
        hull = cv2.convexHull(pred.astype(np.float32))
        pred = pred + (_area_centroid(corners_px.astype(np.float32)) - _area_centroid(hull))
    obj, img = _match(corners_px, pred, X, 4.0 * match_px if cut else match_px)
    t_co = np.asarray(t_co, float)
    if cut and len(obj) >= 2:
        # the prediction may be far off where the box enters the image: a translation
        # step (orientation kept), then match again at the normal radius
        t_co = _translation(cam, R_co, obj, img)
        if np.any(X @ R_co.T @ np.array([0.0, 0.0, 1.0]) + t_co[2] <= 1e-3):
            return None
        obj, img = _match(corners_px, cam.project(X @ R_co.T + t_co), X, match_px)
    if len(obj) < 2:
        return None
    if len(obj) < 4:
        # too few corners for a full pose: the box's translation, its orientation kept
        t = _translation(cam, R_co, obj, img)
        if t[2] <= 1e-3 or np.abs(cam.project((obj @ R_co.T + t)) - img).max() > 3.0:
            return None
        return R_co, t
    rvec, _ = cv2.Rodrigues(R_co)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec.copy(), t_co.reshape(3, 1).copy(),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel()


def _match(corners_px: np.ndarray, pred: np.ndarray, X: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Each measured corner to its nearest predicted vertex within ``radius`` [px], one-to-one."""
    d = np.linalg.norm(corners_px[:, None, :] - pred[None, :, :], axis=2)
    obj, img, used = [], [], set()
    for i in np.argsort(d.min(axis=1)):
        j = int(d[i].argmin())
        if d[i, j] <= radius and j not in used:
            used.add(j)
            obj.append(X[j]); img.append(corners_px[i])
    return np.array(obj).reshape(-1, 3), np.array(img).reshape(-1, 2)


def _translation(cam: PinholeCamera, R_co: np.ndarray, obj: np.ndarray, img: np.ndarray) -> np.ndarray:
    """Least-squares translation t of the box (orientation R_co known) from >= 2 corners:
    (5.1) ``u = f_u (r_1·X + t_x) / (r_3·X + t_z) + o_u`` is linear in t."""
    P = obj @ R_co.T
    rows, rhs = [], []
    for (x, y, z), (u, v) in zip(P, img):
        rows.append([cam.fu, 0.0, cam.ou - u]); rhs.append((u - cam.ou) * z - cam.fu * x)
        rows.append([0.0, cam.fv, cam.ov - v]); rhs.append((v - cam.ov) * z - cam.fv * y)
    return np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]


#: depth factors tried by :func:`reacquire` from one corner (the held estimate's depth of
#: that corner times these: the estimate held while the box was out of view is off by a
#: few cm at 0.3-0.6 m, under 20 %)
_ONE_CORNER_DEPTHS = np.linspace(0.8, 1.2, 9)
#: the smallest blob [px] :func:`reacquire` fixes from one corner: a sliver along the border
#: fits boxes of many depths equally (their silhouettes off the image then differ widely)
ONE_CORNER_MIN_AREA = 2000.0


def _iou(cam: PinholeCamera, P: np.ndarray, blob: np.ndarray, area: float, canvas: np.ndarray) -> float:
    """Overlap (IoU) of the box's projected silhouette (camera-frame corners ``P``, clipped to
    the image) with the blob mask."""
    import cv2

    pr = np.clip(cam.project(P), -1e4, 1e4)
    canvas[:] = 0
    cv2.fillConvexPoly(canvas, cv2.convexHull(pr.astype(np.int32)), 255)
    inter = float(((canvas > 0) & (blob > 0)).sum())
    union = area + float((canvas > 0).sum()) - inter
    return inter / union if union > 0 else 0.0


def reacquire(cam: PinholeCamera, box: ColourBox, corners_px: np.ndarray, blob: np.ndarray,
              R_co: np.ndarray, min_iou: float = 0.8, t_co: np.ndarray | None = None) -> np.ndarray | None:
    """The box's translation (orientation ``R_co`` kept) when the prediction is lost (e.g.
    it re-enters the image cut by the border): the two measured corners farthest apart
    against every ordered pair of model corners (56 hypotheses, :func:`_translation`), the
    hypothesis whose projected silhouette best overlaps the blob (IoU >= ``min_iou``).

    With one corner off the border (a box entering across an image corner: a blob of
    thousands of pixels with a single corner of its own) the corner fixes the box up to
    its depth: each model corner placed on it (5.1) at the held estimate ``t_co``'s depth
    of that corner times :data:`_ONE_CORNER_DEPTHS` (72 hypotheses), scored by the overlap
    of polygons (the blob's hull and each silhouette clipped to the image); None without
    ``t_co`` or for a blob under :data:`ONE_CORNER_MIN_AREA`."""
    import cv2

    X = np.asarray(box.corners, float)
    area = float((blob > 0).sum())
    best, best_t = min_iou, None
    if len(corners_px) == 1:
        if t_co is None or area < ONE_CORNER_MIN_AREA:
            return None
        # scored on polygons (the blob's hull against each silhouette clipped to the image:
        # convex, cv2.intersectConvexConvex), not rasters: 4.4 ms for the 72, against ~24 ms
        contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        blob_hull = cv2.convexHull(max(contours, key=cv2.contourArea)).reshape(-1, 2).astype(np.float32)
        blob_area = float(cv2.contourArea(blob_hull))
        H, W = blob.shape[:2]
        frame = np.array([[0, 0], [W, 0], [W, H], [0, H]], np.float32)
        ray = np.array([(corners_px[0, 0] - cam.ou) / cam.fu, (corners_px[0, 1] - cam.ov) / cam.fv, 1.0])
        RX = X @ R_co.T
        for a in range(8):
            z_held = float(RX[a, 2] + t_co[2])
            if z_held <= 1e-3:
                continue
            for s in _ONE_CORNER_DEPTHS:
                t = s * z_held * ray - RX[a]
                P = RX + t
                if np.any(P[:, 2] <= 1e-3):
                    continue
                sil = cv2.convexHull(np.clip(cam.project(P), -1e4, 1e4).astype(np.float32)).reshape(-1, 2)
                a_in, inside = cv2.intersectConvexConvex(sil, frame)
                if a_in <= 0 or inside is None:
                    continue
                inter, _ = cv2.intersectConvexConvex(inside.reshape(-1, 2), blob_hull)
                iou = inter / (blob_area + a_in - inter)
                if iou > best:
                    best, best_t = iou, t
        return best_t
    d = np.linalg.norm(corners_px[:, None] - corners_px[None], axis=2)
    i, j = np.unravel_index(int(d.argmax()), d.shape)
    canvas = np.zeros_like(blob)
    for a in range(8):
        for b in range(8):
            if a == b:
                continue
            t = _translation(cam, R_co, X[[a, b]], corners_px[[i, j]])
            P = X @ R_co.T + t
            if np.any(P[:, 2] <= 1e-3):
                continue
            iou = _iou(cam, P, blob, area, canvas)
            if iou > best:
                best, best_t = iou, t
    return best_t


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
        #: whether that measurement is a one-corner re-acquisition (:func:`reacquire`): its
        #: silhouette overlaps the blob, its depth is coarse (centimetres off). The next
        #: frame is matched from it (the held full estimate may be several cm off as the
        #: box enters), but a box lost after coarse frames is held at the last full
        #: estimate: a box leaving across an image corner, held at its last coarse pose, is
        #: a phantom off its true place along the view
        self.coarse = False
        self._full: tuple[np.ndarray, np.ndarray] = (self.R_wo, self.c_w)

    def vertices(self) -> np.ndarray:
        """The box's corners (8, 3), world frame, at the last estimate."""
        return self.box.corners @ self.R_wo.T + self.c_w

    def depths(self, R_c: np.ndarray, o_c: np.ndarray) -> np.ndarray:
        """Camera-frame depths Z (8,) of the estimated corners."""
        return (self.vertices() - o_c) @ R_c[:, 2]

    def update(self, hsv: np.ndarray, R_c: np.ndarray, o_c: np.ndarray) -> bool:
        """One frame: ``hsv`` the image (OpenCV HSV), (R_c, o_c) the camera pose when it was taken."""
        blob: list = []
        seg = segment(hsv, self.box.hue, mask_out=blob)
        est = None
        prev_coarse, self.coarse = self.coarse, False
        if seg is not None:
            R_co = R_c.T @ self.R_wo
            est = estimate_pose(self.cam, self.box, seg[0], R_co, R_c.T @ (self.c_w - o_c), cut=seg[1])
            if est is None and len(seg[0]) >= 1:
                t = reacquire(self.cam, self.box, seg[0], blob[0], R_co, t_co=R_c.T @ (self.c_w - o_c))
                if t is not None:
                    refined = estimate_pose(self.cam, self.box, seg[0], R_co, t, cut=seg[1])
                    self.coarse = refined is None and len(seg[0]) == 1
                    est = refined or (R_co, t)
        self.seen = est is not None
        if est is not None:
            R_co, t_co = est
            self.R_wo, self.c_w = R_c @ R_co, R_c @ t_co + o_c
            if not self.coarse:
                self._full = (self.R_wo, self.c_w)
        elif prev_coarse:
            self.R_wo, self.c_w = self._full   # lost after coarse frames: the last full estimate
        return self.seen
