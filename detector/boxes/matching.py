"""Greedy one-to-one matching of scored detections to ground truth.

Detections in descending score (stable on ties) each take the free ground
truth of highest affinity, if that affinity reaches the threshold. With 3D
IoU as the affinity this is the matching of coverage and calibration
(``match_detections``); ``box_errors`` uses the negated
bird's-eye centre distance, so that a box too far off for IoU 0.7 still
finds its car.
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
