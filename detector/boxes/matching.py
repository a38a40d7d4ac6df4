"""Greedy one-to-one matching of scored detections to ground truth.

Detections in descending score (stable on ties) each take the free ground
truth of highest affinity, if that affinity reaches the threshold.

- ``match_by_centre``: the honest rule of calibration and coverage
  (docs/design.md §5): each detection takes the nearest free car whose
  bird's-eye centre (camera ``x``, ``z``) lies strictly within 2 m. It never
  looks at how well the box fits, so a badly sized or rotated box still
  finds its car and the guarantee speaks about it too.
- ``match_detections``: greedy at 3D IoU ``>= threshold``. Matching at IoU
  0.7 keeps only boxes that are already good, so a coverage measured on it
  is conditional on a good box; it is kept for that side figure and for the
  old calibration (``match="iou"``).
"""

from __future__ import annotations

import numpy as np

from detector.boxes.iou import iou_3d


def greedy_match(affinity: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """(K, G) affinity (higher is better), (K,) scores -> (K,) gt row of each detection, -1 if none.

    A pair matches when its affinity is ``>= threshold``; each ground truth
    is taken at most once.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    affinity = np.asarray(affinity, dtype=np.float64)
    match = np.full(len(scores), -1, dtype=np.int64)
    if affinity.ndim != 2 or len(affinity) != len(scores):
        raise ValueError(
            f"affinity must have shape (K, G) with K = {len(scores)} scores, got {affinity.shape}"
        )
    if len(scores) == 0 or affinity.shape[1] == 0:
        return match
    free = np.ones(affinity.shape[1], dtype=bool)
    for k in np.argsort(-scores, kind="stable"):
        row = np.where(free, affinity[k], -np.inf)
        best = int(np.argmax(row))
        if row[best] >= threshold:
            match[k] = best
            free[best] = False
    return match


def bev_centre_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 7), (G, 7) camera boxes -> (K, G) distance of their centres in camera ``x, z``, metres.

    A camera box is ``h, w, l, x, y, z, ry`` with ``(x, y, z)`` its bottom-face
    centre, whose ``x`` and ``z`` are those of the box's centre.
    """
    a_xz = np.asarray(a, dtype=np.float64).reshape(-1, 7)[:, [3, 5]]
    b_xz = np.asarray(b, dtype=np.float64).reshape(-1, 7)[:, [3, 5]]
    return centre_distance_xz(a_xz, b_xz)


def centre_distance_xz(a_xz: np.ndarray, b_xz: np.ndarray) -> np.ndarray:
    """(K, 2), (G, 2) bird's-eye centres (camera ``x, z``) -> (K, G) distances, metres."""
    a_xz = np.asarray(a_xz, dtype=np.float64).reshape(-1, 2)
    b_xz = np.asarray(b_xz, dtype=np.float64).reshape(-1, 2)
    return np.linalg.norm(a_xz[:, None, :] - b_xz[None, :, :], axis=-1)


def match_by_centre_xz(
    det_xz: np.ndarray,
    det_scores: np.ndarray,
    gt_xz: np.ndarray,
    max_distance_m: float = 2.0,
) -> np.ndarray:
    """(K,) gt row of each detection, -1 if none: the honest centre-distance rule.

    Detections in descending score (stable on ties) each take the nearest
    unmatched car (the lower row on a tie of distances) whose bird's-eye
    centre distance is strictly below ``max_distance_m`` (metres, finite and
    > 0). ``det_xz`` (K, 2), ``gt_xz`` (G, 2) centres in camera ``x, z``.
    """
    if not (np.isfinite(max_distance_m) and max_distance_m > 0):
        raise ValueError(f"max_distance_m must be finite and > 0 (metres), got {max_distance_m}")
    det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
    distance = centre_distance_xz(det_xz, gt_xz)  # (K, G)
    if distance.size == 0:
        return np.full(len(det_scores), -1, dtype=np.int64)
    # greedy_match accepts affinity >= threshold; the next float above
    # -max_distance_m turns that into the strict distance < max_distance_m.
    threshold = float(np.nextafter(-float(max_distance_m), 0.0))
    return greedy_match(-distance, det_scores, threshold)


def match_by_centre(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    gt_boxes: np.ndarray,
    max_distance_m: float = 2.0,
) -> np.ndarray:
    """:func:`match_by_centre_xz` of (K, 7) detected and (G, 7) ground-truth camera boxes
    (``h, w, l, x, y, z, ry``: a box's bottom-face ``x, z`` are its centre's)."""
    det = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)[:, [3, 5]]
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)[:, [3, 5]]
    return match_by_centre_xz(det, det_scores, gt, max_distance_m)


def match_detections(
    det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray, iou_threshold: float
) -> np.ndarray:
    """(K,) gt row of each detection, -1 if none, matched greedily at 3D IoU ``>= iou_threshold``.

    ``det_boxes`` (K, 7), ``gt_boxes`` (G, 7) camera boxes.
    """
    det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
    if len(det_scores) == 0 or len(gt_boxes) == 0:
        return np.full(len(det_scores), -1, dtype=np.int64)
    return greedy_match(iou_3d(det_boxes, gt_boxes), det_scores, iou_threshold)
