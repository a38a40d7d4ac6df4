"""Uncertainty metrics of boxes with corner bounds (docs/design.md §5).

All corner arrays are (K, 8, 3) in the rectified camera frame, metres, in
the KITTI devkit corner order (``detector.boxes.geometry``); ``lower <= upper``
element-wise. Ground-truth corners come from ``boxes_to_corners`` of the
label boxes, so a coordinate is "covered" when the same corner of the
predicted box's interval contains it (a box predicted heading backwards
permutes its corners and is not covered, as the paper's corner regression
implies).

- MAU (paper Sec. IV): per box ``u = mean over the 24 coordinates of
  (upper - lower)``; MAU is the mean of ``u`` over all detected boxes.
- Coverage over detections matched to ground truth (3D IoU >= threshold,
  greedy by descending score): per coordinate, the fraction of the matched
  boxes' 24 ground-truth coordinates inside ``[lower, upper]``; box-wise, the
  fraction of matched boxes with all 24 inside.
- Interval width per camera axis (x, y, z): mean of ``upper - lower`` over all
  detected boxes and their 8 corners; the three average to the MAU.
- Uncertainty-aware AP (docs/design.md §5's reading of the paper's Table I, second
  row): a detection also matches a ground truth when the box fitted
  (``corners_to_boxes``) to the ground-truth corners clipped into the
  detection's ``[lower, upper]`` overlaps it by the threshold. Its overlap is
  the larger of the two, fed to the same devkit matching as standard AP3D; it
  is reported as metric ``"3d_unc"`` beside ``"3d"``, never in its place.
  With zero-width bounds the clipped corners are the detection's own, so it
  equals AP3D.
- Two detectors on the objects both matched (``matched_objects``,
  ``compare_on_shared_objects``): MAU and coverage of each over the same
  ground-truth boxes, so "narrower at equal coverage" is judged object by
  object, with a bootstrap over frames for the difference of the MAUs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from detector import frames
from detector.boxes.geometry import boxes_to_corners, corners_to_boxes
from detector.boxes.iou import iou_3d
from detector.boxes.matching import match_detections
from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import (
    EvalConfig,
    EvalResult,
    MetricAP,
    average_precision,
    evaluate,
)


def _check_bounds(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if lower.size == 0:
        lower = lower.reshape(0, 8, 3)
    if upper.size == 0:
        upper = upper.reshape(0, 8, 3)
    if lower.ndim != 3 or lower.shape[1:] != (8, 3) or lower.shape != upper.shape:
        raise ValueError(
            f"lower and upper must both have shape (K, 8, 3), got {lower.shape}, {upper.shape}"
        )
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("lower and upper must be finite")
    if np.any(lower > upper):
        raise ValueError("lower must not exceed upper")
    return lower, upper


def box_uncertainty(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(K, 8, 3) bounds -> (K,) mean interval width ``u`` over the 24 coordinates, metres."""
    return frames.box_uncertainty(*_check_bounds(lower, upper))


def mean_absolute_uncertainty(lower: np.ndarray, upper: np.ndarray) -> float:
    """MAU of (K, 8, 3) bounds: mean of ``box_uncertainty`` over the K boxes (NaN if K = 0)."""
    u = box_uncertainty(lower, upper)
    return float(u.mean()) if len(u) else float("nan")


def coverage(gt_corners: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[float, float]:
    """Paired (M, 8, 3) arrays -> (per-coordinate, box-wise) fraction inside ``[lower, upper]``.

    Bounds are closed intervals. NaN for M = 0.
    """
    lower, upper = _check_bounds(lower, upper)
    gt_corners = np.asarray(gt_corners, dtype=np.float64).reshape(lower.shape)
    return _coverage_of(_inside(gt_corners, lower, upper))


def _inside(gt_corners: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Paired (M, 8, 3) arrays -> (M, 24) whether each coordinate lies in its closed interval."""
    return ((gt_corners >= lower) & (gt_corners <= upper)).reshape(len(lower), 24)


def _coverage_of(inside: np.ndarray) -> tuple[float, float]:
    """(M, 24) inside flags -> (per-coordinate, box-wise) coverage; NaN for M = 0."""
    if len(inside) == 0:
        return float("nan"), float("nan")
    return float(inside.mean()), float(inside.all(axis=1).mean())


@dataclass(frozen=True)
class UncertaintyResult:
    """Uncertainty metrics over a set of frames.

    ``mau`` metres over all ``num_detections`` boxes of the class;
    ``coverage_coordinate`` and ``coverage_box`` fractions over the
    ``num_matched`` matched ones (NaN if none); ``width_m`` (3,) mean interval
    width along camera x, y, z in metres; ``iou_threshold`` of the matching.
    """

    mau: float
    coverage_coordinate: float
    coverage_box: float
    width_m: np.ndarray
    num_detections: int
    num_matched: int
    iou_threshold: float

    def to_dict(self) -> dict[str, float]:
        return {
            "MAU": self.mau,
            "coverage_coordinate": self.coverage_coordinate,
            "coverage_box": self.coverage_box,
            "width_x_m": float(self.width_m[0]),
            "width_y_m": float(self.width_m[1]),
            "width_z_m": float(self.width_m[2]),
            "num_detections": float(self.num_detections),
            "num_matched": float(self.num_matched),
            "coverage_iou": self.iou_threshold,
        }

    def table(self) -> str:
        w = self.width_m
        return "\n".join(
            [
                f"MAU {self.mau:.3f} m over {self.num_detections} detections",
                f"coverage over {self.num_matched} matched (3D IoU >= {self.iou_threshold:.2f}): "
                f"per coordinate {self.coverage_coordinate:.3f}, box-wise {self.coverage_box:.3f}",
                f"mean interval width x {w[0]:.3f} m, y {w[1]:.3f} m, z {w[2]:.3f} m",
            ]
        )


def _frames(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
) -> list[tuple[np.ndarray, np.ndarray]]:
    if not len(gt) == len(dt) == len(lower) == len(upper):
        raise ValueError(
            f"need one entry per frame in gt, dt, lower, upper; got "
            f"{len(gt)}, {len(dt)}, {len(lower)}, {len(upper)}"
        )
    out = []
    for i, (d, lo, up) in enumerate(zip(dt, lower, upper, strict=True)):
        lo, up = _check_bounds(lo, up)
        if len(lo) != len(d):
            raise ValueError(f"frame {i}: {len(d)} detections but {len(lo)} bounds rows")
        out.append((lo, up))
    return out


def evaluate_uncertainty(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
    *,
    config: EvalConfig | None = None,
) -> UncertaintyResult:
    """MAU, coverage and widths for per-frame detections and their (K, 8, 3) bounds.

    Rows of ``lower[i]``/``upper[i]`` follow the rows of ``dt[i]``; only rows
    of ``config.current_class`` count, matched against ground truth of that
    class (any difficulty; ``Van`` and ``DontCare`` excluded).
    """
    config = config or EvalConfig()
    bounds = _frames(gt, dt, lower, upper)
    cls = config.current_class.lower()
    widths = [(up - lo)[d.of_class(cls)] for d, (lo, up) in zip(dt, bounds, strict=True)]
    all_widths = np.concatenate(widths) if widths else np.zeros((0, 8, 3))
    n_det = len(all_widths)
    mau = float(all_widths.mean()) if n_det else float("nan")
    width = all_widths.reshape(-1, 3).mean(axis=0) if n_det else np.full(3, np.nan)
    matched = _matched(gt, dt, bounds, cls, config.iou_threshold)
    cov_c, cov_b = matched.coverage()
    return UncertaintyResult(
        mau=mau,
        coverage_coordinate=cov_c,
        coverage_box=cov_b,
        width_m=width,
        num_detections=n_det,
        num_matched=len(matched),
        iou_threshold=config.iou_threshold,
    )


@dataclass(frozen=True)
class MatchedObjects:
    """The ground-truth objects one detector matched, with its bounds on each.

    ``frame`` and ``gt_index`` (M,) name each object (its frame, its row among
    that frame's ground truth of the class); ``width`` (M,) the matched box's
    ``u`` in metres; ``inside`` (M, 24) whether each ground-truth coordinate
    lies in the box's interval.
    """

    frame: np.ndarray
    gt_index: np.ndarray
    width: np.ndarray
    inside: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    def keys(self) -> list[tuple[int, int]]:
        """``(frame, gt_index)`` of each object, the identity two detectors share."""
        return list(zip(self.frame.tolist(), self.gt_index.tolist(), strict=True))

    def coverage(self) -> tuple[float, float]:
        """(per-coordinate, box-wise) fraction covered; NaN for no object."""
        return _coverage_of(self.inside)

    def select(self, rows: np.ndarray) -> MatchedObjects:
        """The objects at ``rows`` (M',) of this set."""
        return MatchedObjects(
            self.frame[rows], self.gt_index[rows], self.width[rows], self.inside[rows]
        )


def matched_objects(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
    *,
    config: EvalConfig | None = None,
) -> MatchedObjects:
    """The objects of ``config.current_class`` matched as in ``evaluate_uncertainty``.

    Arguments as there; objects in frame order, within a frame in detection order.
    """
    config = config or EvalConfig()
    bounds = _frames(gt, dt, lower, upper)
    return _matched(gt, dt, bounds, config.current_class.lower(), config.iou_threshold)


def _matched(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    bounds: list[tuple[np.ndarray, np.ndarray]],
    cls: str,
    iou_threshold: float,
) -> MatchedObjects:
    """``matched_objects`` on bounds ``_frames`` has checked."""
    frame, gt_index, width, inside = [], [], [], []
    for i, (g, d, (lo, up)) in enumerate(zip(gt, dt, bounds, strict=True)):
        keep = d.of_class(cls)
        gts = g.select(g.of_class(cls))
        if not keep.any() or not len(gts):
            continue
        score = d.score[keep] if d.score is not None else np.zeros(int(keep.sum()))
        match = match_detections(d.boxes[keep], score, gts.boxes, iou_threshold)
        hit = match >= 0
        lo, up = lo[keep][hit], up[keep][hit]
        frame.append(np.full(int(hit.sum()), i, dtype=np.int64))
        gt_index.append(match[hit])
        width.append(box_uncertainty(lo, up))
        inside.append(_inside(boxes_to_corners(gts.boxes[match[hit]]), lo, up))
    if not frame:
        none = np.zeros(0, dtype=np.int64)
        return MatchedObjects(none, none, np.zeros(0), np.zeros((0, 24), dtype=bool))
    return MatchedObjects(
        np.concatenate(frame),
        np.concatenate(gt_index),
        np.concatenate(width),
        np.concatenate(inside),
    )


@dataclass(frozen=True)
class SharedComparison:
    """Detectors A and B on the ground-truth objects both matched.

    ``mau_a``/``mau_b`` metres, the mean ``u`` of each one's boxes on the
    ``num_objects`` shared objects (in ``num_frames`` frames); coverages are
    fractions on the same objects; ``difference`` = ``mau_a - mau_b`` with its
    bootstrap interval ``difference_low``/``difference_high`` at
    ``confidence``, frames resampled with replacement (the objects of one
    frame are not independent); ``fraction_a_narrower`` of the objects where
    A's box is strictly narrower. NaN where no object is shared.
    """

    num_objects: int
    num_frames: int
    mau_a: float
    mau_b: float
    coverage_coordinate_a: float
    coverage_coordinate_b: float
    coverage_box_a: float
    coverage_box_b: float
    difference: float
    difference_low: float
    difference_high: float
    fraction_a_narrower: float
    confidence: float
    resamples: int

    def to_dict(self) -> dict[str, float]:
        return {key: float(value) for key, value in vars(self).items()}


def compare_on_shared_objects(
    a: MatchedObjects,
    b: MatchedObjects,
    rng: np.random.Generator,
    *,
    resamples: int = 2000,
    confidence: float = 0.95,
) -> SharedComparison:
    """MAU and coverage of A and B on the objects both matched (same frame and ground truth)."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    row_of_a = {key: i for i, key in enumerate(a.keys())}
    pairs = [(row_of_a[key], j) for j, key in enumerate(b.keys()) if key in row_of_a]
    if not pairs:
        nan = float("nan")
        return SharedComparison(
            0, 0, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, confidence, resamples
        )
    rows = np.asarray(pairs, dtype=np.int64)
    sa, sb = a.select(rows[:, 0]), b.select(rows[:, 1])
    (cov_c_a, cov_b_a), (cov_c_b, cov_b_b) = sa.coverage(), sb.coverage()
    frames, frame_of_object = np.unique(sa.frame, return_inverse=True)
    # Per frame the summed width difference and the object count: a resample of
    # frames then gives its mean difference without revisiting the objects.
    diff_sum = np.bincount(frame_of_object, weights=sa.width - sb.width, minlength=len(frames))
    count = np.bincount(frame_of_object, minlength=len(frames)).astype(np.float64)
    draws = rng.integers(0, len(frames), size=(resamples, len(frames)))
    boot = diff_sum[draws].sum(axis=1) / count[draws].sum(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, [tail, 1.0 - tail])
    return SharedComparison(
        num_objects=len(rows),
        num_frames=len(frames),
        mau_a=float(sa.width.mean()),
        mau_b=float(sb.width.mean()),
        coverage_coordinate_a=cov_c_a,
        coverage_coordinate_b=cov_c_b,
        coverage_box_a=cov_b_a,
        coverage_box_b=cov_b_b,
        difference=float((sa.width - sb.width).mean()),
        difference_low=float(low),
        difference_high=float(high),
        fraction_a_narrower=float((sa.width < sb.width).mean()),
        confidence=confidence,
        resamples=resamples,
    )


def uncertainty_aware_overlap(
    det_boxes: np.ndarray, lower: np.ndarray, upper: np.ndarray, gt_boxes: np.ndarray
) -> np.ndarray:
    """(K, 7) boxes with (K, 8, 3) bounds vs (G, 7) gt -> (K, G) overlap.

    ``max(IoU3D(det, gt), IoU3D(fit(clip(gt corners, lower, upper)), gt))``.
    """
    lower, upper = _check_bounds(lower, upper)
    k, g = len(det_boxes), len(gt_boxes)
    standard = iou_3d(det_boxes, gt_boxes)
    if k == 0 or g == 0:
        return standard
    corners = boxes_to_corners(gt_boxes)  # (G, 8, 3)
    clipped = np.clip(corners[None], lower[:, None], upper[:, None])  # (K, G, 8, 3)
    fitted = corners_to_boxes(clipped.reshape(k * g, 8, 3))
    # Each fitted box is compared with its own gt only: the (K*G, G) diagonal blocks.
    dense = iou_3d(fitted, gt_boxes).reshape(k, g, g)
    clipped_iou = dense[:, np.arange(g), np.arange(g)]
    return np.maximum(standard, clipped_iou)


def uncertainty_aware_ap(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
    *,
    image_scale: float | Sequence[float] | np.ndarray = 1.0,
    config: EvalConfig | None = None,
) -> MetricAP:
    """Devkit AP3D with ``uncertainty_aware_overlap`` in place of plain 3D IoU."""
    bounds = _frames(gt, dt, lower, upper)

    def overlap(i: int, det_rows: np.ndarray, gt_rows: np.ndarray) -> np.ndarray:
        lo, up = bounds[i]
        return uncertainty_aware_overlap(
            dt[i].boxes[det_rows], lo[det_rows], up[det_rows], gt[i].boxes[gt_rows]
        )

    return average_precision(gt, dt, overlap, image_scale=image_scale, config=config)


def evaluate_with_uncertainty(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
    *,
    image_scale: float | Sequence[float] | np.ndarray = 1.0,
    config: EvalConfig | None = None,
) -> tuple[EvalResult, UncertaintyResult]:
    """Standard 2D/BEV/3D AP plus ``"3d_unc"`` beside them, and the uncertainty metrics."""
    result = evaluate(gt, dt, image_scale=image_scale, config=config)
    unc_ap = uncertainty_aware_ap(
        gt, dt, lower, upper, image_scale=image_scale, config=result.config
    )
    return result.with_metric("3d_unc", unc_ap), evaluate_uncertainty(
        gt, dt, lower, upper, config=result.config
    )
