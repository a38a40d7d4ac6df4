"""2D proposals: the container, greedy NMS, the RGB + LiDAR merge and oracle boxes.

A proposal is an image box ``left, top, right, bottom`` in pixels of the RGB
image (camera 2) with a score in [0, 1] and the source that produced it. The
detector runs its camera and LiDAR branches on each proposal (docs/design.md §2);
merging the LiDAR cluster proposals into the RGB ones keeps objects coming out
when the camera fails.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from detector.boxes.iou import iou_2d
from detector.boxes.nms import check_iou_threshold
from detector.frames import ObjectLabels

SOURCE_RGB = 0
"""Proposal from the RGB proposal network alone."""
SOURCE_LIDAR = 1
"""Proposal from a LiDAR cluster that no RGB proposal overlaps."""
SOURCE_BOTH = 2
"""RGB proposal confirmed by an overlapping LiDAR cluster."""
SOURCE_ORACLE = 3
"""Ground-truth box (ablations only)."""


@dataclass(frozen=True)
class Proposals:
    """K image proposals.

    ``boxes`` (K, 4) float64 ``left, top, right, bottom`` in pixels (right >=
    left, bottom >= top); ``scores`` (K,) float64 in [0, 1]; ``source`` (K,)
    int8, one of ``SOURCE_RGB``, ``SOURCE_LIDAR``, ``SOURCE_BOTH``,
    ``SOURCE_ORACLE``.
    """

    boxes: np.ndarray
    scores: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64)
        if boxes.size == 0:
            boxes = boxes.reshape(0, 4)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"Proposals.boxes must have shape (K, 4), got {boxes.shape}")
        k = len(boxes)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if scores.shape != (k,):
            raise ValueError(f"Proposals.scores must have shape {(k,)}, got {scores.shape}")
        source = np.asarray(self.source).reshape(-1)
        if source.shape != (k,):
            raise ValueError(f"Proposals.source must have shape {(k,)}, got {source.shape}")
        if not np.all(np.isfinite(boxes)):
            raise ValueError("Proposals.boxes must be finite")
        if np.any(boxes[:, 2] < boxes[:, 0]) or np.any(boxes[:, 3] < boxes[:, 1]):
            raise ValueError("Proposals.boxes needs right >= left and bottom >= top")
        if np.any(~(scores >= 0.0)) or np.any(~(scores <= 1.0)):
            raise ValueError("Proposals.scores must lie in [0, 1]")
        if np.any((source < SOURCE_RGB) | (source > SOURCE_ORACLE)):
            raise ValueError(
                f"Proposals.source must lie in [{SOURCE_RGB}, {SOURCE_ORACLE}], got {source}"
            )
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "source", source.astype(np.int8))

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> Proposals:
        return cls(boxes=np.zeros((0, 4)), scores=np.zeros(0), source=np.zeros(0, dtype=np.int8))

    def select(self, index: np.ndarray) -> Proposals:
        """Rows picked by a boolean mask or an integer index array."""
        return Proposals(
            boxes=self.boxes[index], scores=self.scores[index], source=self.source[index]
        )

    @classmethod
    def concatenate(cls, parts: Sequence[Proposals]) -> Proposals:
        if not parts:
            return cls.empty()
        return cls(
            boxes=np.concatenate([p.boxes for p in parts]),
            scores=np.concatenate([p.scores for p in parts]),
            source=np.concatenate([p.source for p in parts]),
        )


def merge_proposals(rgb: Proposals, lidar: Proposals, iou_threshold: float = 0.5) -> Proposals:
    """Union of RGB and LiDAR proposals, RGB boxes first.

    Every RGB proposal is kept with its box. A LiDAR proposal whose best IoU
    with an RGB proposal exceeds ``iou_threshold`` confirms that RGB proposal:
    it is dropped, and the RGB row is marked ``SOURCE_BOTH`` with the larger of
    the two scores (a LiDAR cluster where the camera sees an object should not
    lower its confidence). The other LiDAR proposals are appended as
    ``SOURCE_LIDAR`` with their own (LiDAR-derived) scores, so that a camera
    blackout still yields the objects the LiDAR sees.
    """
    check_iou_threshold(iou_threshold)
    if len(rgb) == 0 or len(lidar) == 0:
        return Proposals.concatenate([rgb, lidar])
    iou = iou_2d(lidar.boxes, rgb.boxes)  # (L, R)
    best = iou.argmax(axis=1)
    matched = iou[np.arange(len(lidar)), best] > iou_threshold
    scores = rgb.scores.copy()
    source = rgb.source.copy()
    np.maximum.at(scores, best[matched], lidar.scores[matched])
    source[best[matched]] = SOURCE_BOTH
    merged_rgb = Proposals(boxes=rgb.boxes, scores=scores, source=source)
    return Proposals.concatenate([merged_rgb, lidar.select(~matched)])


def oracle_proposals(labels: ObjectLabels, classes: Sequence[str] | None = ("Car",)) -> Proposals:
    """Ground-truth image boxes as proposals with score 1 (ablations only).

    ``classes`` keeps the label rows of those types (``None`` keeps every row,
    ``DontCare`` included).
    """
    index = (
        np.ones(len(labels), dtype=bool) if classes is None else np.isin(labels.type, list(classes))
    )
    boxes = labels.bbox[index]
    return Proposals(
        boxes=boxes,
        scores=np.ones(len(boxes)),
        source=np.full(len(boxes), SOURCE_ORACLE, dtype=np.int8),
    )
