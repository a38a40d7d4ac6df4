"""KITTI object-benchmark average precision (docs/design.md §5).

A numpy re-implementation of the official devkit's ``cpp/evaluate_object.cpp``
as ported to Python in OpenPCDet / second.pytorch
(``kitti_object_eval_python/eval.py``), for one class at one IoU threshold:

- Ground truth per difficulty (``cleanData``): a row of the class is *valid*
  when ``occluded <= MAX_OCCLUSION``, ``truncated <= MAX_TRUNCATION`` and its
  2D box height ``>= MIN_HEIGHT_PX * image_scale`` (easy 40 px / 0, 0.15;
  moderate 25 px / 1, 0.30; hard 25 px / 2, 0.50); otherwise, and for the
  neighbouring class (``Van`` for ``Car``, ``Person_sitting`` for
  ``Pedestrian``), it is *ignored*: neither a miss nor does a detection
  matched to it count as a false positive. Other classes take no part.
- Detections of the class whose 2D box is lower than the scaled minimum height
  are ignored the same way; detections of other classes take no part.
- Matching (``computeStatistics``): ground truth in file order, each takes one
  unassigned detection with overlap ``> iou_threshold`` (strictly).  The first
  pass (all detections) takes the highest-scoring candidate and records the
  scores of true positives; ``get_thresholds`` picks from them the scores
  closest to the 41 recall positions ``0, 1/40, ..., 1``; the second pass,
  at each of those score thresholds, takes the candidate of greatest overlap.
- ``DontCare`` regions: in the 2D metric an unassigned detection covered by a
  DontCare box by more than the threshold (intersection over the detection's
  own area) is not a false positive. In BEV and 3D the devkit compares 3D
  boxes with the DontCare rows' dummy 3D boxes, which never overlap, so there
  (as in the devkit) DontCare regions swallow nothing.
- Precision is interpolated as ``max`` over higher recall positions;
  ``R40 = mean(precision[1:41])``, ``R11 = mean(precision[0:41:4])`` (the
  Python port's R11, which samples the 41-point curve), in percent.

A devkit property worth knowing: precision entry ``i`` sits at recall ``i/40``
only when there are enough true positives (about 40 or more valid ground truth
objects). With fewer, each true positive takes one entry and the AP is lower
than the area under the curve; the devkit does the same, so numbers stay
comparable with published ones. Differences from the C++ devkit: detection
heights are not truncated to integer pixels, and pixel thresholds scale with
the image height (``image_scale = height / 375``, 1.0 for KITTI).

The matching is vectorised across frames and thresholds (frames padded into
chunks of similar size); the only Python loop runs over ground-truth rows.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from detector.boxes.iou import iou_2d, iou_3d, iou_bev
from detector.errors import ConfigError
from detector.frames import ObjectLabels

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT_PX = (40.0, 25.0, 25.0)
"""Minimum 2D box height per difficulty at KITTI's 375 px image height."""
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)
N_SAMPLE_PTS = 41
METRICS = ("2d", "bev", "3d")
NEIGHBOUR_CLASS = {"car": "van", "pedestrian": "person_sitting"}
"""Ground truth of the neighbouring class is ignored, not missed (devkit)."""

_CHUNK_FRAMES = 128
"""Frames matched at once; chunks of similar size keep the padding small."""

OverlapFn = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
"""``(frame, det_rows, gt_rows) -> (len(det_rows), len(gt_rows))`` overlaps in [0, 1]."""


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    ``current_class``: the KITTI class name (case-insensitive match);
    ``iou_threshold``: minimum overlap in (0, 1) for a match (strictly above,
    as in the devkit; KITTI's value for cars is 0.7).
    """

    current_class: str = "Car"
    iou_threshold: float = 0.7

    def __post_init__(self) -> None:
        if not self.current_class or self.current_class.lower() == "dontcare":
            raise ConfigError(
                f"EvalConfig.current_class must name an object class, got {self.current_class!r}"
            )
        if not 0.0 < self.iou_threshold < 1.0:
            raise ConfigError(
                f"EvalConfig.iou_threshold must lie in (0, 1), got {self.iou_threshold}"
            )


@dataclass(frozen=True)
class MetricAP:
    """AP of one metric: arrays indexed by difficulty (easy, moderate, hard).

    ``ap_r40``, ``ap_r11`` (3,) percent; ``precision`` (3, 41) interpolated
    precision at the devkit's recall thresholds; ``recall`` (3, 41) the recall
    there (0 past the last threshold); ``num_gt`` (3,) valid ground truth.
    """

    ap_r40: np.ndarray
    ap_r11: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    num_gt: np.ndarray


@dataclass(frozen=True)
class EvalResult:
    """AP per metric name (``"2d"``, ``"bev"``, ``"3d"``, and e.g. ``"3d_unc"``)."""

    config: EvalConfig
    metrics: Mapping[str, MetricAP] = field(default_factory=dict)
    num_frames: int = 0

    def to_dict(self) -> dict[str, float]:
        """Keys like ``Car_3d/moderate_R40``, values in percent."""
        out: dict[str, float] = {}
        cls = self.config.current_class
        for name, ap in self.metrics.items():
            for d, difficulty in enumerate(DIFFICULTIES):
                out[f"{cls}_{name}/{difficulty}_R40"] = float(ap.ap_r40[d])
                out[f"{cls}_{name}/{difficulty}_R11"] = float(ap.ap_r11[d])
        return out

    def with_metric(self, name: str, ap: MetricAP) -> EvalResult:
        return EvalResult(self.config, {**self.metrics, name: ap}, self.num_frames)

    def table(self) -> str:
        """Fixed-width text table: metric x recall positions by difficulty."""
        header = f"{self.config.current_class} AP @ IoU {self.config.iou_threshold:.2f}"
        lines = [f"{header:<28}" + "".join(f"{d:>10}" for d in DIFFICULTIES)]
        for name, ap in self.metrics.items():
            for label, values in (("R40", ap.ap_r40), ("R11", ap.ap_r11)):
                row = f"  {name:<10} {label:<15}" + "".join(f"{v:>10.2f}" for v in values)
                lines.append(row)
        return "\n".join(lines)


# --- per-frame bookkeeping -------------------------------------------------------


@dataclass(frozen=True)
class _FrameRows:
    """Rows of one frame that take part, and their per-difficulty flags.

    ``gt_rows``/``det_rows`` index the frame's labels; ``ignored_gt`` and
    ``ignored_det`` are (3, n) with 0 valid, 1 ignored (devkit's convention;
    rows flagged -1 there are dropped here); ``dontcare`` (D, 4) image boxes.
    """

    gt_rows: np.ndarray
    det_rows: np.ndarray
    ignored_gt: np.ndarray
    ignored_det: np.ndarray
    dontcare: np.ndarray
    score: np.ndarray


def _scales(image_scale: float | Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    scales = np.broadcast_to(np.asarray(image_scale, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(scales) & (scales > 0)):
        raise ValueError(f"image_scale must be finite and > 0, got {image_scale}")
    return scales


def _clean_frame(gt: ObjectLabels, dt: ObjectLabels, scale: float, cls: str) -> _FrameRows:
    gt_type = np.char.lower(gt.type.astype(str))
    dt_type = np.char.lower(dt.type.astype(str))
    own = gt_type == cls
    neighbour = gt_type == NEIGHBOUR_CLASS.get(cls, "\0")
    gt_rows = np.flatnonzero(own | neighbour)
    height = gt.bbox[gt_rows, 3] - gt.bbox[gt_rows, 1]
    min_h = np.asarray(MIN_HEIGHT_PX)[:, None] * scale
    ignore = (
        (gt.occluded[gt_rows][None, :] > np.asarray(MAX_OCCLUSION)[:, None])
        | (gt.truncated[gt_rows][None, :] > np.asarray(MAX_TRUNCATION)[:, None])
        | (height[None, :] < min_h)
    )
    ignored_gt = (ignore | neighbour[gt_rows][None, :]).astype(np.int8)

    det_rows = np.flatnonzero(dt_type == cls)
    det_h = np.abs(dt.bbox[det_rows, 3] - dt.bbox[det_rows, 1])
    ignored_det = (det_h[None, :] < min_h).astype(np.int8)
    score = np.zeros(0) if dt.score is None else dt.score[det_rows]
    return _FrameRows(
        gt_rows=gt_rows,
        det_rows=det_rows,
        ignored_gt=ignored_gt,
        ignored_det=ignored_det,
        dontcare=gt.bbox[gt_type == "dontcare"],
        score=score,
    )


def _overlap_over_first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) image boxes -> (N, M) intersection over the area of ``a``."""
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0.0, None) * np.clip(ih, 0.0, None)
    area = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]))[:, None]
    out = np.zeros_like(inter)
    np.divide(inter, area, out=out, where=area > 0)
    return out


def get_thresholds(
    scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS
) -> np.ndarray:
    """Scores of true positives -> the devkit's score thresholds, descending.

    Walks the true positives by descending score and keeps the score whose
    recall ``(i + 1) / num_gt`` is the closer one to the next recall position
    ``k / (num_sample_pts - 1)``; the last score is always kept.
    """
    ordered = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    kept: list[float] = []
    current = 0.0
    n = len(ordered)
    for i, score in enumerate(ordered):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < n - 1 else left
        if (right - current) < (current - left) and i < n - 1:
            continue
        kept.append(float(score))
        current += 1.0 / (num_sample_pts - 1.0)
    return np.asarray(kept)


@dataclass(frozen=True)
class _Chunk:
    """Padded frames: overlaps (F, K, G); ignored flags -1 on padding."""

    overlap: np.ndarray
    ignored_gt: np.ndarray
    ignored_det: np.ndarray
    score: np.ndarray
    dontcare_hit: np.ndarray


def _pad_chunks(
    frames: list[_FrameRows],
    overlaps: list[np.ndarray],
    dontcare_hits: list[np.ndarray],
    difficulty: int,
) -> list[_Chunk]:
    sizes = np.array([(len(f.det_rows), len(f.gt_rows)) for f in frames]).reshape(-1, 2)
    order = np.lexsort((sizes[:, 1], sizes[:, 0]))
    chunks = []
    for start in range(0, len(order), _CHUNK_FRAMES):
        idx = order[start : start + _CHUNK_FRAMES]
        k = max(1, int(sizes[idx, 0].max()))
        g = max(1, int(sizes[idx, 1].max()))
        n = len(idx)
        overlap = np.zeros((n, k, g))
        ignored_gt = np.full((n, g), -1, dtype=np.int8)
        ignored_det = np.full((n, k), -1, dtype=np.int8)
        score = np.full((n, k), -np.inf)
        hit = np.zeros((n, k), dtype=bool)
        for row, i in enumerate(idx):
            f = frames[i]
            nk, ng = sizes[i]
            overlap[row, :nk, :ng] = overlaps[i]
            ignored_gt[row, :ng] = f.ignored_gt[difficulty]
            ignored_det[row, :nk] = f.ignored_det[difficulty]
            score[row, :nk] = f.score
            hit[row, :nk] = dontcare_hits[i]
        chunks.append(_Chunk(overlap, ignored_gt, ignored_det, score, hit))
    return chunks


def _true_positive_scores(chunk: _Chunk, threshold: float) -> np.ndarray:
    """First devkit pass: each gt takes its highest-scoring candidate; TP scores."""
    n, _, g = chunk.overlap.shape
    rows = np.arange(n)
    usable = chunk.ignored_det != -1
    assigned = np.zeros(usable.shape, dtype=bool)
    found_scores = []
    for j in range(g):
        cand = usable & ~assigned & (chunk.overlap[:, :, j] > threshold)
        best = np.argmax(np.where(cand, chunk.score, -np.inf), axis=1)
        found = cand[rows, best] & (chunk.ignored_gt[:, j] != -1)
        tp = found & (chunk.ignored_gt[:, j] == 0) & (chunk.ignored_det[rows, best] == 0)
        assigned[rows[found], best[found]] = True
        found_scores.append(chunk.score[rows[tp], best[tp]])
    return np.concatenate(found_scores) if found_scores else np.zeros(0)


def _counts_at_thresholds(
    chunk: _Chunk, thresholds: np.ndarray, threshold: float, use_dontcare: bool
) -> np.ndarray:
    """Second devkit pass at each score threshold -> (T, 3) summed tp, fp, fn."""
    n, k, g = chunk.overlap.shape
    t = len(thresholds)
    active = chunk.score[:, None, :] >= thresholds[None, :, None]  # (F, T, K)
    valid0 = (chunk.ignored_det == 0)[:, None, :] & active
    valid1 = (chunk.ignored_det == 1)[:, None, :] & active
    assigned = np.zeros((n, t, k), dtype=bool)
    tp = np.zeros((n, t), dtype=np.int64)
    fn = np.zeros((n, t), dtype=np.int64)
    for j in range(g):
        ov = chunk.overlap[:, None, :, j]  # (F, 1, K)
        close = ov > threshold
        cand0 = valid0 & ~assigned & close
        cand1 = valid1 & ~assigned & close
        # Devkit: the valid detection of greatest overlap (first on ties); an
        # ignored (too small) one only when no valid one overlaps.
        best0 = np.argmax(np.where(cand0, ov, -1.0), axis=-1)
        best1 = np.argmax(cand1, axis=-1)
        has0 = cand0.any(axis=-1)
        found = has0 | cand1.any(axis=-1)
        flag = chunk.ignored_gt[:, j][:, None]  # (F, 1)
        take = found & (flag != -1)
        best = np.where(has0, best0, best1)
        fi, ti = np.nonzero(take)
        assigned[fi, ti, best[fi, ti]] = True
        tp += take & has0 & (flag == 0)
        fn += ~found & (flag == 0)
    unassigned = valid0 & ~assigned
    fp = unassigned.sum(axis=-1)
    if use_dontcare:
        fp -= (unassigned & chunk.dontcare_hit[:, None, :]).sum(axis=-1)
    return np.stack([tp.sum(axis=0), fp.sum(axis=0), fn.sum(axis=0)], axis=1)


def _check_inputs(
    gt: Sequence[ObjectLabels], dt: Sequence[ObjectLabels]
) -> tuple[list[ObjectLabels], list[ObjectLabels]]:
    if len(gt) != len(dt):
        raise ValueError(f"need one detection set per frame: {len(gt)} gt vs {len(dt)} dt")
    dets = []
    for i, d in enumerate(dt):
        if d.score is None:
            if len(d):
                raise ValueError(f"detections of frame {i} carry no score")
            d = ObjectLabels.empty(with_score=True)
        dets.append(d)
    return list(gt), dets


def average_precision(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    overlap: OverlapFn,
    *,
    image_scale: float | Sequence[float] | np.ndarray = 1.0,
    config: EvalConfig | None = None,
    use_dontcare: bool = False,
) -> MetricAP:
    """Devkit AP for one metric given its overlap function.

    ``gt``/``dt`` hold one ``ObjectLabels`` per frame (detections with
    scores); ``overlap(frame, det_rows, gt_rows)`` returns the (K, G)
    overlaps of those rows; ``image_scale`` is one value or one per frame;
    ``use_dontcare`` applies DontCare regions (the 2D metric).
    """
    config = config or EvalConfig()
    gt, dt = _check_inputs(gt, dt)
    scales = _scales(image_scale, len(gt))
    cls = config.current_class.lower()
    frames = [_clean_frame(g, d, s, cls) for g, d, s in zip(gt, dt, scales, strict=True)]
    overlaps = []
    hits: list[np.ndarray] = []
    for i, f in enumerate(frames):
        if len(f.det_rows) and len(f.gt_rows):
            ov = np.asarray(overlap(i, f.det_rows, f.gt_rows), dtype=np.float64)
            if ov.shape != (len(f.det_rows), len(f.gt_rows)):
                raise ValueError(
                    f"overlap for frame {i} must be {(len(f.det_rows), len(f.gt_rows))}, "
                    f"got {ov.shape}"
                )
        else:
            ov = np.zeros((len(f.det_rows), len(f.gt_rows)))
        overlaps.append(ov)
        if use_dontcare and len(f.dontcare) and len(f.det_rows):
            dets_bbox = dt[i].bbox[f.det_rows]
            covered = _overlap_over_first(dets_bbox, f.dontcare) > config.iou_threshold
            hit = np.asarray(covered.any(axis=1))
        else:
            hit = np.zeros(len(f.det_rows), dtype=bool)
        hits.append(hit)

    precision = np.zeros((3, N_SAMPLE_PTS))
    recall = np.zeros((3, N_SAMPLE_PTS))
    num_gt = np.array([sum(int((f.ignored_gt[d] == 0).sum()) for f in frames) for d in range(3)])
    for d in range(3):
        if not frames:
            break
        chunks = _pad_chunks(frames, overlaps, hits, d)
        scores = np.concatenate([_true_positive_scores(c, config.iou_threshold) for c in chunks])
        if num_gt[d] == 0 or len(scores) == 0:
            continue
        thresholds = get_thresholds(scores, int(num_gt[d]))
        counts = np.sum(
            [
                _counts_at_thresholds(c, thresholds, config.iou_threshold, use_dontcare)
                for c in chunks
            ],
            axis=0,
        ).astype(np.float64)
        tp, fp, fn = counts[:, 0], counts[:, 1], counts[:, 2]
        t = len(thresholds)
        with np.errstate(invalid="ignore", divide="ignore"):
            precision[d, :t] = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
            recall[d, :t] = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
    # Interpolation: precision at a recall position is the best at any higher one.
    precision = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
    recall = np.maximum.accumulate(recall[:, ::-1], axis=1)[:, ::-1]
    return MetricAP(
        ap_r40=precision[:, 1:].sum(axis=1) / 40.0 * 100.0,
        ap_r11=precision[:, 0::4].sum(axis=1) / 11.0 * 100.0,
        precision=precision,
        recall=recall,
        num_gt=num_gt,
    )


def evaluate(
    gt: Sequence[ObjectLabels],
    dt: Sequence[ObjectLabels],
    *,
    image_scale: float | Sequence[float] | np.ndarray = 1.0,
    config: EvalConfig | None = None,
) -> EvalResult:
    """AP in 2D, BEV and 3D for per-frame ground truth and scored detections."""
    config = config or EvalConfig()
    gt, dt = _check_inputs(gt, dt)

    def by_rows(fn: Callable[[np.ndarray, np.ndarray], np.ndarray], column: str) -> OverlapFn:
        def overlap(i: int, det_rows: np.ndarray, gt_rows: np.ndarray) -> np.ndarray:
            a = getattr(dt[i], column)[det_rows]
            b = getattr(gt[i], column)[gt_rows]
            return fn(a, b)

        return overlap

    functions = {
        "2d": by_rows(iou_2d, "bbox"),
        "bev": by_rows(iou_bev, "boxes"),
        "3d": by_rows(iou_3d, "boxes"),
    }
    metrics = {
        name: average_precision(
            gt, dt, fn, image_scale=image_scale, config=config, use_dontcare=name == "2d"
        )
        for name, fn in functions.items()
    }
    return EvalResult(config=config, metrics=metrics, num_frames=len(gt))


# --- folders -----------------------------------------------------------------------


@dataclass(frozen=True)
class LoadedSplit:
    """A split's frames read from disk, in split order.

    ``gt``/``dt`` per-frame labels; ``image_scale`` (F,) from ``meta/<id>.json``
    when present (else 1.0); ``missing_predictions`` frame ids without a
    result file (read as no detections).
    """

    frame_ids: list[str]
    gt: list[ObjectLabels]
    dt: list[ObjectLabels]
    image_scale: np.ndarray
    missing_predictions: list[str]


def load_split(
    data_root: str | Path,
    pred_dir: str | Path,
    split: str = "test",
    frame_ids: Sequence[str] | None = None,
) -> LoadedSplit:
    """Read ``DIR/training/label_2``, ``DIR/ImageSets/<split>.txt`` and ``PRED/<id>.txt``.

    ``frame_ids``, when given, replaces the split list (a subset of it, e.g. one weather).
    """
    from detector.io import kitti as kitti_io

    frame_ids = list(kitti_io.read_split(data_root, split) if frame_ids is None else frame_ids)
    pred_dir = Path(pred_dir)
    gt, dt, scales, missing = [], [], [], []
    for frame_id in frame_ids:
        gt.append(kitti_io.read_labels(kitti_io.label_path(data_root, frame_id)))
        meta = kitti_io.meta_path(data_root, frame_id)
        scales.append(kitti_io.read_meta(meta).image_scale if meta.is_file() else 1.0)
        result = pred_dir / f"{frame_id}.txt"
        if result.is_file():
            labels = kitti_io.read_labels(result)
            dt.append(ObjectLabels.empty(with_score=True) if not len(labels) else labels)
        else:
            missing.append(frame_id)
            dt.append(ObjectLabels.empty(with_score=True))
    return LoadedSplit(frame_ids, gt, dt, np.asarray(scales, dtype=np.float64), missing)


def evaluate_folder(
    data_root: str | Path,
    pred_dir: str | Path,
    split: str = "test",
    config: EvalConfig | None = None,
) -> EvalResult:
    """AP of the result files in ``pred_dir`` against a KITTI-layout folder's split."""
    loaded = load_split(data_root, pred_dir, split)
    if loaded.missing_predictions:
        warnings.warn(
            f"{len(loaded.missing_predictions)} of {len(loaded.frame_ids)} frames have no "
            f"result file in {pred_dir}; counted as no detections",
            stacklevel=2,
        )
    return evaluate(loaded.gt, loaded.dt, image_scale=loaded.image_scale, config=config)
