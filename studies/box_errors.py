"""Where a detector's boxes miss: the errors of the cars it found, and oracle AP.

AP3D at IoU 0.7 counts a car found with a box 0.4 m short the same as a car
not found at all. Here detections are matched to the ground-truth objects of
their class by bird's-eye centre distance (camera ``x`` and ``z``), greedily
by score up to ``max_distance_m`` (nuScenes' 2 m), so a box too far off for
IoU 0.7 still finds its car, and each match's error is measured component by
component (``MatchedBoxes``). ``fix_matched`` gives every matched detection
its car's value of one component; the AP of the result minus the AP as
predicted is what that error costs (the fix-one-error analysis of TIDE,
Bolya et al., ECCV 2020). Unmatched detections and duplicates stay false
positives, and cars no detection came near stay missed.

Boxes are (N, 7) ``h, w, l, x, y, z, ry`` in the rectified camera frame,
metres and radians; ``y`` points down, so a positive ``y`` error is a box
placed too low. Errors are detection minus ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from detector.boxes.geometry import wrap_angle
from detector.boxes.iou import iou_3d
from detector.boxes.matching import bev_centre_distance, greedy_match
from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import EvalConfig

FIXES: dict[str, tuple[int, ...]] = {
    "location": (3, 4, 5),
    "location_x": (3,),
    "location_y": (4,),
    "location_z": (5,),
    "dimensions": (0, 1, 2),
    "rotation_y": (6,),
    "box": (0, 1, 2, 3, 4, 5, 6),
}
"""Box columns each oracle replaces, named for the KITTI label fields."""

DEFAULT_MAX_DISTANCE_M = 2.0
"""nuScenes' centre-distance threshold of a true positive for its error metrics."""


def aligned_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, 3) paired sizes ``h, w, l`` -> (M,) 3D IoU of each pair sharing centre and heading."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    inter = np.minimum(a, b).prod(axis=1)
    return inter / (a.prod(axis=1) + b.prod(axis=1) - inter)


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two (M,) arrays; NaN for M < 2 or a constant one."""
    if len(a) < 2 or np.ptp(a) == 0.0 or np.ptp(b) == 0.0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


@dataclass(frozen=True)
class MatchedBoxes:
    """Detections matched to ground truth by centre distance, over a set of frames.

    Per match (M,): ``frame``; ``gt_index`` and ``det_index``, rows of that
    frame's ground truth and detections (all classes counted in the row
    numbers); ``gt_boxes``/``det_boxes`` (M, 7); ``iou`` their 3D IoU.
    ``num_gt``/``num_detections``: the objects and detections of the class;
    ``max_distance_m`` the matching distance.
    """

    frame: np.ndarray
    gt_index: np.ndarray
    det_index: np.ndarray
    gt_boxes: np.ndarray
    det_boxes: np.ndarray
    iou: np.ndarray
    num_gt: int
    num_detections: int
    max_distance_m: float

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def location_error(self) -> np.ndarray:
        """(M, 3) detection minus ground truth ``x, y, z`` (bottom-face centre), metres."""
        return self.det_boxes[:, 3:6] - self.gt_boxes[:, 3:6]

    @property
    def dimension_error(self) -> np.ndarray:
        """(M, 3) detection minus ground truth ``h, w, l``, metres."""
        return self.det_boxes[:, 0:3] - self.gt_boxes[:, 0:3]

    @property
    def rotation_error(self) -> np.ndarray:
        """(M,) absolute heading difference in [0, pi], radians."""
        return np.abs(wrap_angle(self.det_boxes[:, 6] - self.gt_boxes[:, 6]))

    @property
    def scale_error(self) -> np.ndarray:
        """(M,) ``1 - aligned_iou`` of the sizes (nuScenes' ASE per match)."""
        return 1.0 - aligned_iou(self.det_boxes[:, 0:3], self.gt_boxes[:, 0:3])

    def select(self, rows: np.ndarray) -> MatchedBoxes:
        """The matches at ``rows`` (a mask or an index) with the same counts."""
        return replace(
            self,
            frame=self.frame[rows],
            gt_index=self.gt_index[rows],
            det_index=self.det_index[rows],
            gt_boxes=self.gt_boxes[rows],
            det_boxes=self.det_boxes[rows],
            iou=self.iou[rows],
        )

    def summary(self, iou_threshold: float = 0.7) -> dict[str, float]:
        """Counts, the share found, and the mean errors (NaN where nothing matched).

        ``recall``: matches over ``num_gt``; ``above_iou``: the share of the
        matches with 3D IoU ``>= iou_threshold``; ``*_abs`` mean absolute and
        ``*_bias`` mean signed errors in metres; ``dimension_*_corr`` the
        Pearson correlation of predicted and true size over the matches (NaN
        if either is constant) and ``dimension_*_abs_at_mean`` the mean
        absolute error a constant size (the matched cars' mean) would make,
        which together tell whether the detector estimates a car's size at
        all; ``centre_distance`` the mean bird's-eye centre distance
        (nuScenes' ATE); ``scale_error`` nuScenes' ASE;
        ``rotation_error_deg`` its AOE in degrees; ``flipped`` the share of
        matches heading more than 90 degrees off.
        """
        n = len(self)
        out: dict[str, float] = {
            "num_gt": float(self.num_gt),
            "num_detections": float(self.num_detections),
            "num_matched": float(n),
            "recall": n / self.num_gt if self.num_gt else float("nan"),
        }

        def mean(values: np.ndarray) -> float:
            return float(values.mean()) if n else float("nan")

        out["above_iou"] = mean(self.iou >= iou_threshold)
        loc, dim = self.location_error, self.dimension_error
        for i, axis in enumerate("xyz"):
            out[f"location_{axis}_abs"] = mean(np.abs(loc[:, i]))
            out[f"location_{axis}_bias"] = mean(loc[:, i])
        for i, name in enumerate("hwl"):
            true = self.gt_boxes[:, i]
            out[f"dimension_{name}_abs"] = mean(np.abs(dim[:, i]))
            out[f"dimension_{name}_bias"] = mean(dim[:, i])
            out[f"dimension_{name}_corr"] = _correlation(self.det_boxes[:, i], true)
            # With no match ``true`` is empty and its mean would warn; ``mean`` gives NaN.
            constant = true.mean() if n else 0.0
            out[f"dimension_{name}_abs_at_mean"] = mean(np.abs(true - constant))
        out["centre_distance"] = mean(np.hypot(loc[:, 0], loc[:, 2]))
        out["scale_error"] = mean(self.scale_error)
        out["rotation_error_deg"] = mean(np.degrees(self.rotation_error))
        out["flipped"] = mean(self.rotation_error > np.pi / 2)
        return out


def match_boxes(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    *,
    config: EvalConfig | None = None,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
) -> MatchedBoxes:
    """Per-frame ground truth and scored detections of ``config.current_class`` -> their matches.

    Ground truth of the class at any difficulty counts (as for coverage in
    ``detector.metrics.uncertainty``); a detection takes the free car of nearest
    centre within ``max_distance_m``, in descending score.
    """
    config = config or EvalConfig()
    if not np.isfinite(max_distance_m) or max_distance_m <= 0.0:
        raise ValueError(
            f"max_distance_m must be a positive number of metres, got {max_distance_m}"
        )
    if len(gt) != len(dt):
        raise ValueError(f"need one entry per frame in gt and dt; got {len(gt)}, {len(dt)}")
    cls = config.current_class.lower()
    parts: list[tuple[np.ndarray, ...]] = []
    num_gt = num_det = 0
    for i, (g, d) in enumerate(zip(gt, dt, strict=True)):
        gt_rows = np.flatnonzero(g.of_class(cls))
        det_rows = np.flatnonzero(d.of_class(cls))
        num_gt += len(gt_rows)
        num_det += len(det_rows)
        if not len(gt_rows) or not len(det_rows):
            continue
        gb, db = g.boxes[gt_rows], d.boxes[det_rows]
        score = d.score[det_rows] if d.score is not None else np.zeros(len(det_rows))
        match = greedy_match(-bev_centre_distance(db, gb), score, -max_distance_m)
        hit = np.flatnonzero(match >= 0)
        if not len(hit):
            continue
        gb, db = gb[match[hit]], db[hit]
        iou = np.diagonal(iou_3d(db, gb)).copy()
        frame = np.full(len(hit), i, dtype=np.int64)
        parts.append((frame, gt_rows[match[hit]], det_rows[hit], gb, db, iou))
    if not parts:
        none = np.zeros(0, dtype=np.int64)
        parts.append((none, none, none, np.zeros((0, 7)), np.zeros((0, 7)), np.zeros(0)))
    frame, gt_index, det_index, gt_boxes, det_boxes, iou = (
        np.concatenate(column) for column in zip(*parts, strict=True)
    )
    return MatchedBoxes(
        frame=frame,
        gt_index=gt_index,
        det_index=det_index,
        gt_boxes=gt_boxes,
        det_boxes=det_boxes,
        iou=iou,
        num_gt=num_gt,
        num_detections=num_det,
        max_distance_m=max_distance_m,
    )


def fix_matched(dt: Sequence[ObjectLabels], matched: MatchedBoxes, fix: str) -> list[ObjectLabels]:
    """``dt`` with the ``FIXES[fix]`` columns of every matched detection set to its car's.

    Scores, image boxes and unmatched rows are kept, so the AP of the result
    differs from the AP of ``dt`` only through that one error.
    """
    if fix not in FIXES:
        raise ValueError(f"fix must be one of {sorted(FIXES)}, got {fix!r}")
    columns = list(FIXES[fix])
    out = []
    for i, d in enumerate(dt):
        here = matched.frame == i
        if not here.any():
            out.append(d)
            continue
        boxes = d.boxes.copy()
        rows = matched.det_index[here]
        boxes[np.ix_(rows, columns)] = matched.gt_boxes[here][:, columns]
        out.append(
            replace(d, dimensions=boxes[:, 0:3], location=boxes[:, 3:6], rotation_y=boxes[:, 6])
        )
    return out
