"""Greedy non-maximum suppression of image boxes (by 2D IoU) and camera boxes (by BEV IoU)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from detector.boxes.iou import iou_2d, iou_bev

PROPOSAL_BOX_NMS_IOU = 0.5
"""The 2D IoU of the RGB proposals' box NMS (``DetectorConfig.proposal_box_nms_iou``),
chosen on validation: 0.5 kept more of the cars than 0.3 (docs/detector.md)."""


def check_iou_threshold(iou_threshold: float) -> None:
    """Raise ValueError unless ``iou_threshold`` lies in [0, 1]."""
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must lie in [0, 1], got {iou_threshold}")


def greedy_nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float,
    pairwise_iou: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> np.ndarray:
    """Kept row indices (int64), highest score first, of (K, D) ``boxes`` with (K,) ``scores``.

    A box is suppressed when its ``pairwise_iou`` with a higher-scored kept box
    exceeds ``iou_threshold`` in [0, 1] (so 1 keeps everything); ties in score
    keep the lower index. The IoU matrix is computed once; the loop runs over
    kept boxes only.
    """
    check_iou_threshold(iou_threshold)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    boxes = np.asarray(boxes, dtype=np.float64)
    if len(boxes) != len(scores):
        raise ValueError(f"boxes ({len(boxes)}) and scores ({len(scores)}) differ in length")
    order = np.argsort(-scores, kind="stable")
    if len(order) <= 1 or iou_threshold >= 1.0:
        return order.astype(np.int64)
    overlap = pairwise_iou(boxes[order], boxes[order]) > iou_threshold
    alive = np.ones(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if alive[i]:
            keep.append(i)
            alive &= ~overlap[i]
    return order[np.asarray(keep, dtype=np.int64)]


def nms_2d(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of (K, 4) image boxes ``x1 y1 x2 y2`` (px) by 2D IoU -> kept indices."""
    return greedy_nms(np.asarray(boxes).reshape(-1, 4), scores, iou_threshold, iou_2d)


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of (K, 7) camera boxes ``h w l x y z ry`` by BEV IoU -> kept indices."""
    return greedy_nms(np.asarray(boxes).reshape(-1, 7), scores, iou_threshold, iou_bev)
