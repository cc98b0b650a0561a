"""Square detection in the rendered camera image with OpenCV (the ``render`` mode's features).

Dark pixels (gray < 100) are segmented, the largest external contour is approximated by
a polygon (``approxPolyDP``, 3 % of the perimeter); a quadrilateral's corners are refined
to sub-pixel accuracy (``cornerSubPix``) and matched to the predicted features by the
permutation with the least squared distance, so the feature order is the object's.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

__all__ = ["detect_square"]


def detect_square(img: np.ndarray, predicted: np.ndarray) -> np.ndarray | None:
    """The square's corners (4, 2) [px] in the order of ``predicted``, or None if not found."""
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    _, mask = cv2.threshold(gray, 100, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < 30.0:
        return None
    poly = cv2.approxPolyDP(c, 0.03 * cv2.arcLength(c, True), True)
    if len(poly) != 4:
        return None
    pts = poly.reshape(4, 1, 2).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    pts = cv2.cornerSubPix(gray, pts, (5, 5), (-1, -1), crit).reshape(4, 2).astype(float)
    pred = np.asarray(predicted, dtype=float)
    best = min(permutations(range(4)), key=lambda p: float(((pts[list(p)] - pred) ** 2).sum()))
    return pts[list(best)]
