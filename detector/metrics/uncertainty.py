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
- Coverage over detections matched to ground truth: per coordinate, the
  fraction of the matched boxes' 24 ground-truth coordinates inside
  ``[lower, upper]``; box-wise, the fraction of matched boxes with all 24
  inside. The headline matching is the honest rule
  (:func:`detector.boxes.matching.match_by_centre`: greedy by descending
  score, nearest free car with bird's-eye centre distance < 2 m), which
  never looks at how well the box fits, so the figure speaks about every
  reported car. Beside it, the coverage over detections matched at 3D IoU
  >= the threshold (``*_iou_conditional``): conditional on an already good
  box, and always labelled so. The centre-matched coverage is also split by
  the matched pair's 3D IoU (``IOU_BUCKETS``).
- Interval score (Gneiting & Raftery 2007, eq. 43) at level ``1 - alpha`` of
  each centre-matched coordinate, ``(u - l) + (2 / alpha)(l - y)_+ + (2 /
  alpha)(y - u)_+`` in metres, averaged over the coordinates: width and
  misses in one number, lower is better.
- Detected share: of the visible cars (KITTI's moderate rule with the
  pixel threshold scaled by the image height), the share that a detection
  is matched to by the centre rule.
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
from detector.boxes.matching import match_by_centre, match_detections
from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import (
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT_PX,
    EvalConfig,
    EvalResult,
    MetricAP,
    average_precision,
    evaluate,
)

MATCH_RULES: tuple[str, ...] = ("centre", "iou")
"""``"centre"``: the honest centre-distance rule; ``"iou"``: 3D IoU >= the threshold."""
MAX_CENTRE_DISTANCE_M = 2.0
"""Bird's-eye centre distance (metres) below which the centre rule matches."""
IOU_BUCKETS: tuple[tuple[str, float, float], ...] = (
    ("iou_ge_0.7", 0.7, np.inf),
    ("iou_0.5_0.7", 0.5, 0.7),
    ("iou_0.3_0.5", 0.3, 0.5),
    ("iou_lt_0.3", -np.inf, 0.3),
)
"""(name, low, high): centre-matched pairs with ``low <= 3D IoU < high``."""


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


def interval_score(
    gt_corners: np.ndarray, lower: np.ndarray, upper: np.ndarray, alpha: float
) -> np.ndarray:
    """Paired (M, 8, 3) arrays -> (M,) mean over the 24 coordinates of the interval score.

    ``(u - l) + (2 / alpha) max(l - y, 0) + (2 / alpha) max(y - u, 0)``, metres
    (Gneiting & Raftery 2007): the width plus ``2 / alpha`` times the distance
    by which the truth falls outside; ``alpha`` in (0, 1) the nominal miscoverage.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    lower, upper = _check_bounds(lower, upper)
    y = np.asarray(gt_corners, dtype=np.float64).reshape(lower.shape)
    miss = np.maximum(lower - y, 0.0) + np.maximum(y - upper, 0.0)
    score = (upper - lower) + (2.0 / alpha) * miss
    return score.reshape(len(lower), 24).mean(axis=1)


def _coverage_of(inside: np.ndarray) -> tuple[float, float]:
    """(M, 24) inside flags -> (per-coordinate, box-wise) coverage; NaN for M = 0."""
    if len(inside) == 0:
        return float("nan"), float("nan")
    return float(inside.mean()), float(inside.all(axis=1).mean())


@dataclass(frozen=True)
class BucketCoverage:
    """Coverage of the centre-matched detections whose 3D IoU with their car lies in a bucket.

    Fractions (NaN for ``num_matched = 0``); ``mau`` metres over those boxes.
    """

    coverage_coordinate: float
    coverage_box: float
    num_matched: int
    mau: float


@dataclass(frozen=True)
class UncertaintyResult:
    """Uncertainty metrics over a set of frames.

    ``mau`` metres over all ``num_detections`` boxes of the class;
    ``coverage_coordinate`` and ``coverage_box`` fractions over the
    ``num_matched`` detections matched by the ``match`` rule (the headline;
    NaN if none), ``interval_score`` metres the mean interval score at
    ``alpha`` over their coordinates; ``width_m`` (3,) mean interval width
    along camera x, y, z in metres; the ``*_iou_conditional`` figures over
    the ``num_matched_iou_conditional`` detections matched at 3D IoU >=
    ``iou_threshold`` (conditional on a good box); ``by_iou`` the headline
    coverage split by ``IOU_BUCKETS`` (filled for ``match="centre"``);
    ``detected_share`` of the ``num_visible`` visible (moderate) cars.
    """

    mau: float
    coverage_coordinate: float
    coverage_box: float
    width_m: np.ndarray
    num_detections: int
    num_matched: int
    iou_threshold: float
    match: str = "centre"
    interval_score: float = float("nan")
    alpha: float = 0.1
    coverage_coordinate_iou_conditional: float = float("nan")
    coverage_box_iou_conditional: float = float("nan")
    num_matched_iou_conditional: int = 0
    by_iou: dict[str, BucketCoverage] | None = None
    detected_share: float = float("nan")
    num_visible: int = 0

    def to_dict(self) -> dict[str, float]:
        out = {
            "MAU": self.mau,
            "coverage_coordinate": self.coverage_coordinate,
            "coverage_box": self.coverage_box,
            "interval_score": self.interval_score,
            "interval_score_alpha": self.alpha,
            "width_x_m": float(self.width_m[0]),
            "width_y_m": float(self.width_m[1]),
            "width_z_m": float(self.width_m[2]),
            "num_detections": float(self.num_detections),
            "num_matched": float(self.num_matched),
            "coverage_match_centre": float(self.match == "centre"),
            "coverage_iou": self.iou_threshold,
            "coverage_coordinate_iou_conditional": self.coverage_coordinate_iou_conditional,
            "coverage_box_iou_conditional": self.coverage_box_iou_conditional,
            "num_matched_iou_conditional": float(self.num_matched_iou_conditional),
            "detected_share_moderate": self.detected_share,
            "num_visible_moderate": float(self.num_visible),
        }
        for name, bucket in (self.by_iou or {}).items():
            out[f"coverage_coordinate_{name}"] = bucket.coverage_coordinate
            out[f"coverage_box_{name}"] = bucket.coverage_box
            out[f"num_matched_{name}"] = float(bucket.num_matched)
            out[f"MAU_{name}"] = bucket.mau
        return out

    def table(self) -> str:
        w = self.width_m
        rule = (
            f"by centre distance < {MAX_CENTRE_DISTANCE_M:g} m"
            if self.match == "centre"
            else f"at 3D IoU >= {self.iou_threshold:.2f}"
        )
        lines = [
            f"MAU {self.mau:.3f} m over {self.num_detections} detections",
            f"coverage over {self.num_matched} matched {rule}: per coordinate "
            f"{self.coverage_coordinate:.3f}, box-wise {self.coverage_box:.3f}; mean interval "
            f"score (alpha {self.alpha:g}) {self.interval_score:.3f} m",
            f"conditional on a good box, over {self.num_matched_iou_conditional} matched at 3D "
            f"IoU >= {self.iou_threshold:.2f}: per coordinate "
            f"{self.coverage_coordinate_iou_conditional:.3f}, box-wise "
            f"{self.coverage_box_iou_conditional:.3f}",
        ]
        for name, b in (self.by_iou or {}).items():
            lines.append(
                f"  {name:<12} {b.num_matched:5d} matched: per coordinate "
                f"{b.coverage_coordinate:.3f}, box-wise {b.coverage_box:.3f}, MAU {b.mau:.3f} m"
            )
        lines += [
            f"detected share of {self.num_visible} visible (moderate) cars "
            f"{self.detected_share:.3f} (centre rule)",
            f"mean interval width x {w[0]:.3f} m, y {w[1]:.3f} m, z {w[2]:.3f} m",
        ]
        return "\n".join(lines)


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
    match: str = "centre",
    alpha: float = 0.1,
    image_scale: float | Sequence[float] | np.ndarray = 1.0,
) -> UncertaintyResult:
    """MAU, coverage, interval score and widths for per-frame detections and their bounds.

    Rows of ``lower[i]``/``upper[i]`` (K, 8, 3) follow the rows of ``dt[i]``;
    only rows of ``config.current_class`` count, matched against ground truth
    of that class (any difficulty; ``Van`` and ``DontCare`` excluded) by
    ``match`` for the headline (module docstring) and at 3D IoU >=
    ``config.iou_threshold`` for the conditional figures. ``alpha`` the
    interval score's level; ``image_scale`` (per frame or one) scales the
    moderate rule's pixel threshold of the detected share.
    """
    config = config or EvalConfig()
    if match not in MATCH_RULES:
        raise ValueError(f"match must be one of {MATCH_RULES}, got {match!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    bounds = _frames(gt, dt, lower, upper)
    scales = np.broadcast_to(np.asarray(image_scale, dtype=np.float64), (len(gt),))
    if not np.all(np.isfinite(scales) & (scales > 0)):
        raise ValueError(f"image_scale must be finite and > 0, got {image_scale}")
    cls = config.current_class.lower()
    widths = [(up - lo)[d.of_class(cls)] for d, (lo, up) in zip(dt, bounds, strict=True)]
    all_widths = np.concatenate(widths) if widths else np.zeros((0, 8, 3))
    n_det = len(all_widths)
    mau = float(all_widths.mean()) if n_det else float("nan")
    width = all_widths.reshape(-1, 3).mean(axis=0) if n_det else np.full(3, np.nan)
    matched = _matched(gt, dt, bounds, cls, config.iou_threshold, match, alpha)
    cov_c, cov_b = matched.coverage()
    good = _matched(gt, dt, bounds, cls, config.iou_threshold, "iou", alpha)
    good_c, good_b = good.coverage()
    by_iou = None
    if match == "centre":
        assert matched.iou is not None
        by_iou = {}
        for name, low, high in IOU_BUCKETS:
            part = matched.select(np.flatnonzero((matched.iou >= low) & (matched.iou < high)))
            c, b = part.coverage()
            by_iou[name] = BucketCoverage(
                c, b, len(part), float(part.width.mean()) if len(part) else float("nan")
            )
    assert matched.interval_score is not None
    visible, detected = _visible_detected(gt, dt, cls, scales)
    return UncertaintyResult(
        mau=mau,
        coverage_coordinate=cov_c,
        coverage_box=cov_b,
        width_m=width,
        num_detections=n_det,
        num_matched=len(matched),
        iou_threshold=config.iou_threshold,
        match=match,
        interval_score=(float(matched.interval_score.mean()) if len(matched) else float("nan")),
        alpha=float(alpha),
        coverage_coordinate_iou_conditional=good_c,
        coverage_box_iou_conditional=good_b,
        num_matched_iou_conditional=len(good),
        by_iou=by_iou,
        detected_share=detected / visible if visible else float("nan"),
        num_visible=visible,
    )


def _visible_detected(
    gt: Sequence[ObjectLabels], dt: Sequence[ObjectLabels], cls: str, scales: np.ndarray
) -> tuple[int, int]:
    """(visible cars, of them matched by the centre rule) over the frames.

    Visible: ground truth of the class itself (not its neighbour) meeting
    KITTI's moderate rule (occlusion <= 1, truncation <= 0.30, 2D height >=
    25 px times the frame's image scale). The detections are matched against
    all the frame's ground truth of the class, as for coverage.
    """
    moderate = 1
    visible = detected = 0
    for g, d, scale in zip(gt, dt, scales, strict=True):
        gts = g.select(g.of_class(cls))
        if not len(gts):
            continue
        height = gts.bbox[:, 3] - gts.bbox[:, 1]
        shown = (
            (gts.occluded <= MAX_OCCLUSION[moderate])
            & (gts.truncated <= MAX_TRUNCATION[moderate])
            & (height >= MIN_HEIGHT_PX[moderate] * scale)
        )
        visible += int(shown.sum())
        keep = d.of_class(cls)
        if not keep.any():
            continue
        score = d.score[keep] if d.score is not None else np.zeros(int(keep.sum()))
        rows = match_by_centre(d.boxes[keep], score, gts.boxes, MAX_CENTRE_DISTANCE_M)
        hit = np.zeros(len(gts), dtype=bool)
        hit[rows[rows >= 0]] = True
        detected += int((hit & shown).sum())
    return visible, detected


@dataclass(frozen=True)
class MatchedObjects:
    """The ground-truth objects one detector matched, with its bounds on each.

    ``frame`` and ``gt_index`` (M,) name each object (its frame, its row among
    that frame's ground truth of the class); ``width`` (M,) the matched box's
    ``u`` in metres; ``inside`` (M, 24) whether each ground-truth coordinate
    lies in the box's interval; ``iou`` (M,) the pair's 3D IoU and
    ``interval_score`` (M,) the box's mean interval score (metres), where
    computed.
    """

    frame: np.ndarray
    gt_index: np.ndarray
    width: np.ndarray
    inside: np.ndarray
    iou: np.ndarray | None = None
    interval_score: np.ndarray | None = None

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
            self.frame[rows],
            self.gt_index[rows],
            self.width[rows],
            self.inside[rows],
            None if self.iou is None else self.iou[rows],
            None if self.interval_score is None else self.interval_score[rows],
        )


def matched_objects(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    lower: Sequence[np.ndarray],
    upper: Sequence[np.ndarray],
    *,
    config: EvalConfig | None = None,
    match: str = "centre",
    alpha: float = 0.1,
) -> MatchedObjects:
    """The objects of ``config.current_class`` matched as in ``evaluate_uncertainty``.

    Arguments as there; objects in frame order, within a frame in detection order.
    """
    config = config or EvalConfig()
    if match not in MATCH_RULES:
        raise ValueError(f"match must be one of {MATCH_RULES}, got {match!r}")
    bounds = _frames(gt, dt, lower, upper)
    return _matched(
        gt, dt, bounds, config.current_class.lower(), config.iou_threshold, match, alpha
    )


def _matched(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    bounds: list[tuple[np.ndarray, np.ndarray]],
    cls: str,
    iou_threshold: float,
    match: str = "centre",
    alpha: float = 0.1,
) -> MatchedObjects:
    """``matched_objects`` on bounds ``_frames`` has checked."""
    frame, gt_index, width, inside, ious, scores = [], [], [], [], [], []
    for i, (g, d, (lo, up)) in enumerate(zip(gt, dt, bounds, strict=True)):
        keep = d.of_class(cls)
        gts = g.select(g.of_class(cls))
        if not keep.any() or not len(gts):
            continue
        score = d.score[keep] if d.score is not None else np.zeros(int(keep.sum()))
        if match == "centre":
            rows = match_by_centre(d.boxes[keep], score, gts.boxes, MAX_CENTRE_DISTANCE_M)
        else:
            rows = match_detections(d.boxes[keep], score, gts.boxes, iou_threshold)
        hit = rows >= 0
        lo, up = lo[keep][hit], up[keep][hit]
        truth = gts.boxes[rows[hit]]
        truth_corners = boxes_to_corners(truth)
        frame.append(np.full(int(hit.sum()), i, dtype=np.int64))
        gt_index.append(rows[hit])
        width.append(box_uncertainty(lo, up))
        inside.append(_inside(truth_corners, lo, up))
        pair_iou = iou_3d(d.boxes[keep][hit], truth) if hit.any() else np.zeros((0, 0))
        ious.append(np.diagonal(pair_iou).copy())
        scores.append(interval_score(truth_corners, lo, up, alpha))
    if not frame:
        none = np.zeros(0, dtype=np.int64)
        return MatchedObjects(
            none, none, np.zeros(0), np.zeros((0, 24), dtype=bool), np.zeros(0), np.zeros(0)
        )
    return MatchedObjects(
        np.concatenate(frame),
        np.concatenate(gt_index),
        np.concatenate(width),
        np.concatenate(inside),
        np.concatenate(ious),
        np.concatenate(scores),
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
    match: str = "centre",
    alpha: float = 0.1,
) -> tuple[EvalResult, UncertaintyResult]:
    """Standard 2D/BEV/3D AP plus ``"3d_unc"`` beside them, and the uncertainty metrics
    (``match`` and ``alpha`` as in ``evaluate_uncertainty``)."""
    result = evaluate(gt, dt, image_scale=image_scale, config=config)
    unc_ap = uncertainty_aware_ap(
        gt, dt, lower, upper, image_scale=image_scale, config=result.config
    )
    return result.with_metric("3d_unc", unc_ap), evaluate_uncertainty(
        gt,
        dt,
        lower,
        upper,
        config=result.config,
        match=match,
        alpha=alpha,
        image_scale=image_scale,
    )
