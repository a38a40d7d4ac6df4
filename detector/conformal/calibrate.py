"""Split-conformal calibration of a checkpoint on held-out frames (docs/design.md §4).

``calibrate`` runs the detector *uncalibrated* (raw quantile corners) on the
frames of a calibration split, exactly as it runs at test time (same
proposals, score threshold and NMS), matches its detections to the
ground-truth cars and fits on the matched pairs ``(Q_l, Q_h, y = gt corners,
nmi)``:

- ``"coordinate"``: :class:`~detector.conformal.calibrators.CoordinateCQR` (each of the 24
  coordinates at level ``1 - alpha``, the paper's per-dimension bounds);
- ``"boxwise"``: :class:`~detector.conformal.calibrators.BoxwiseCQR` (all 24 at once);
- ``"normalized"`` / ``"normalized_coordinate"``:
  :class:`~detector.conformal.calibrators.NormalizedCQR` in boxwise / coordinate
  mode (the score divided by each box's own raw width, so that the
  correction grows where the model is unsure);
- ``"mondrian"``: :class:`~detector.conformal.calibrators.MondrianCQR` in coordinate mode
  with the fixed NMI bin edges ``nmi_edges`` (default (0.25, 0.5, 0.75)):
  fixed edges do not depend on the calibration set, which the per-bin
  guarantee needs.

Which population the guarantee is about (``match``): by default
(``"centre"``) every detection that the honest rule
(:func:`detector.boxes.matching.match_by_centre`: greedy by score, nearest
unmatched car with bird's-eye centre distance < ``max_distance_m``) gives a
car, however badly it fits; ``mcff detector eval`` measures its headline
coverage over the same population, so calibration and test objects are
exchangeable and the coverage there is in ``[1 - alpha, 1 - alpha + 1/(n +
1)]``. ``"iou"`` is the former rule, greedy at 3D IoU ``>= match_iou``
(:func:`detector.boxes.matching.match_detections`): it keeps only boxes that
already fit, so its guarantee is conditional on a good box and says nothing
about the wrong ones. Unmatched detections (false positives) get bounds
too, but no guarantee speaks about them.

Then (``clear_range=True``, the default) the certified clear range
(docs/design.md §4.5, :mod:`detector.conformal.clear_range`) is fitted on the
same frames by :func:`fit_clear_range`: the detector runs again, now with the
bounds just fitted (``clear_range_bounds``, coordinate by default), exactly as
at test time; per frame its visible (moderate) cars, the honest centre match
of each reported detection, containment of all 8 corners in the calibrated
bounds and the frame's condition features feed
:class:`~detector.conformal.clear_range.ClearRangeCalibrator` (score threshold,
then range). It is stored as ``calibrators["clear_range"]`` with its fit
summary in ``meta["clear_range"]``.

The calibrators' ``state_dict()``s go into the checkpoint's ``calibrators``
under those names, and the settings and counts into
``meta["calibration"]`` (with ``"match"``; a checkpoint calibrated before the
field existed was matched by IoU, which :func:`calibration_match` reads back);
every other entry is kept. The file is written atomically, in place unless
``out_path`` is given.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from detector.boxes.geometry import boxes_to_corners
from detector.boxes.matching import match_by_centre, match_detections
from detector.condition import CONDITION_FEATURES
from detector.conformal.calibrators import (
    BoxwiseCQR,
    CoordinateCQR,
    MondrianCQR,
    NormalizedCQR,
    SmallCalibrationSetWarning,
    min_calibration_size,
)
from detector.conformal.clear_range import (
    CHECKPOINT_KEY,
    ClearRangeCalibrator,
    ClearRangeConfig,
    ClearRangeEntry,
    FrameCars,
    frame_cars,
    stack_frames,
)
from detector.detect import DetectorConfig, MCFFDetector
from detector.frames import Frame
from detector.io.checkpoint import (
    config_to_dict,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)

DEFAULT_NMI_EDGES = (0.25, 0.5, 0.75)
"""Interior NMI bin edges of the Mondrian calibrator."""

MatchRule = Literal["centre", "iou"]
MATCH_RULES: tuple[str, ...] = ("centre", "iou")
"""How detections are matched to cars: the honest centre rule (default) or 3D IoU."""
DEFAULT_MAX_DISTANCE_M = 2.0
"""Bird's-eye centre distance (metres) below which the centre rule matches."""


def _check_match(match: str, match_iou: float, max_distance_m: float) -> None:
    if match not in MATCH_RULES:
        raise ValueError(f"match must be one of {MATCH_RULES}, got {match!r}")
    if not 0.0 <= match_iou <= 1.0:
        raise ValueError(f"match_iou must lie in [0, 1], got {match_iou}")
    if not (np.isfinite(max_distance_m) and max_distance_m > 0):
        raise ValueError(f"max_distance_m must be finite and > 0 (metres), got {max_distance_m}")


def match_to_cars(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    car_boxes: np.ndarray,
    match: str = "centre",
    match_iou: float = 0.7,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
) -> np.ndarray:
    """(K,) car row of each detection (-1: none) under rule ``match`` (module docstring)."""
    _check_match(match, match_iou, max_distance_m)
    if match == "centre":
        return match_by_centre(det_boxes, det_scores, car_boxes, max_distance_m)
    return match_detections(det_boxes, det_scores, car_boxes, match_iou)


def calibration_match(meta: Mapping[str, Any]) -> str:
    """The matching rule a checkpoint's ``meta`` says its calibrators were fitted on.

    Checkpoints calibrated before ``meta["calibration"]["match"]`` existed were
    all matched at 3D IoU, so a missing field reads ``"iou"``.
    """
    settings = meta.get("calibration", {}) or {}
    return str(settings.get("match", "iou"))


@dataclass(frozen=True)
class CalibrationSet:
    """Matched calibration objects: ``q_lo``, ``q_hi``, ``y`` (n, 8, 3) camera frame,
    metres (``y`` the ground-truth corners); ``nmi`` (n,) raw NMI."""

    q_lo: np.ndarray
    q_hi: np.ndarray
    y: np.ndarray
    nmi: np.ndarray
    num_detections: int = 0
    """Detections before matching (matched or not)."""
    num_gt: int = 0
    """Ground-truth cars in the frames."""

    def __len__(self) -> int:
        return len(self.nmi)


@dataclass(frozen=True)
class CalibrationSummary:
    """What ``calibrate`` did; ``n`` the objects per calibrator (per NMI bin for
    ``mondrian_bins``); ``warnings`` the small-set warnings raised."""

    checkpoint: Path
    split: str
    alpha: float
    match_iou: float
    num_frames: int
    num_detections: int
    num_gt: int
    n: dict[str, int]
    mondrian_bins: tuple[int, ...]
    nmi_edges: tuple[float, ...]
    raw_coverage: float
    warnings: tuple[str, ...] = field(default_factory=tuple)
    match: str = "centre"
    """``"centre"`` or ``"iou"``: the matching rule (``match_iou`` only counts for iou)."""
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M
    clear_range: dict[str, Any] | None = None
    """The clear range's fit summary (:func:`fit_clear_range`); None when not fitted."""

    def to_dict(self) -> dict[str, Any]:
        out = dict(vars(self))
        out["checkpoint"] = str(self.checkpoint)
        out["mondrian_bins"] = list(self.mondrian_bins)
        out["nmi_edges"] = list(self.nmi_edges)
        out["warnings"] = list(self.warnings)
        out["raw_coverage"] = self.raw_coverage if np.isfinite(self.raw_coverage) else None
        return out


def collect_calibration_set(
    detector: MCFFDetector,
    frames: Sequence[Frame] | Any,
    match_iou: float = 0.7,
    match: str = "centre",
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
) -> CalibrationSet:
    """Run ``detector`` (its calibration switched off) on labelled frames and keep
    the detections matched to a ground-truth car: by centre distance <
    ``max_distance_m`` (``match="centre"``) or at 3D IoU ``>= match_iou``
    (``match="iou"``)."""
    _check_match(match, match_iou, max_distance_m)
    raw = detector.with_config(replace(detector.config, calibration="none"))
    q_lo, q_hi, y, nmi = [], [], [], []
    n_det = n_gt = 0
    for frame in frames:
        if frame.labels is None:
            raise ValueError(f"frame {frame.frame_id} has no labels to calibrate on")
        cars = frame.labels.select(frame.labels.type == "Car")
        det = raw.detect(frame)
        n_det += len(det)
        n_gt += len(cars)
        rows = match_to_cars(det.boxes, det.score, cars.boxes, match, match_iou, max_distance_m)
        hit = rows >= 0
        q_lo.append(det.lower[hit])
        q_hi.append(det.upper[hit])
        y.append(boxes_to_corners(cars.boxes[rows[hit]]).reshape(-1, 8, 3))
        nmi.append(det.nmi[hit])

    def stack(parts: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(shape)

    return CalibrationSet(
        q_lo=stack(q_lo, (0, 8, 3)),
        q_hi=stack(q_hi, (0, 8, 3)),
        y=stack(y, (0, 8, 3)),
        nmi=stack(nmi, (0,)),
        num_detections=n_det,
        num_gt=n_gt,
    )


def nmi_quantile_edges(
    detector: MCFFDetector,
    frames: Sequence[Frame] | Any,
    match_iou: float,
    bins: int,
    match: str = "centre",
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
) -> tuple[float, ...]:
    """``bins - 1`` interior edges splitting the clipped NMI of the matched detections
    of ``frames`` into ``bins`` equal-count bins.

    For the Mondrian calibrator when NMI lies in a narrow band, where fixed edges
    would put every object in one bin. Take ``frames`` apart from the calibration
    split (e.g. the training split): edges drawn from the calibration objects
    themselves would make the bins depend on the data the guarantee is about.
    """
    if not (isinstance(bins, int) and bins >= 2):
        raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
    data = collect_calibration_set(detector, frames, match_iou, match, max_distance_m)
    nmi = np.clip(data.nmi, 0.0, 1.0)
    if len(nmi) < bins:
        rule = (
            f"centre distance < {max_distance_m} m"
            if match == "centre"
            else f"3D IoU >= {match_iou}"
        )
        raise ValueError(f"{len(nmi)} matched detections cannot give {bins} NMI bins ({rule})")
    edges = np.quantile(nmi, np.arange(1, bins) / bins)
    if np.any(np.diff(edges) <= 0):
        raise ValueError(f"NMI quantile edges {edges.tolist()} are not increasing: NMI is constant")
    return tuple(float(e) for e in edges)


def fit_calibrators(
    data: CalibrationSet, alpha: float, nmi_edges: Sequence[float] = DEFAULT_NMI_EDGES
) -> tuple[dict[str, dict[str, Any]], tuple[str, ...]]:
    """Fit the calibrators on ``data`` -> (their state dicts by name, warning messages).

    Raises ValueError when ``data`` is empty (nothing to calibrate on).
    """
    if len(data) == 0:
        raise ValueError(
            "no detection matched a ground-truth car: nothing to calibrate on (more "
            "calibration frames, centre matching or a better-trained checkpoint helps)"
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SmallCalibrationSetWarning)
        coordinate = CoordinateCQR(alpha=alpha).fit(data.q_lo, data.q_hi, data.y)
        boxwise = BoxwiseCQR(alpha=alpha).fit(data.q_lo, data.q_hi, data.y)
        normalized = NormalizedCQR(alpha=alpha, mode="boxwise").fit(data.q_lo, data.q_hi, data.y)
        normalized_coordinate = NormalizedCQR(alpha=alpha, mode="coordinate").fit(
            data.q_lo, data.q_hi, data.y
        )
        mondrian = MondrianCQR(alpha=alpha, bin_edges=tuple(nmi_edges)).fit(
            data.q_lo, data.q_hi, data.y, data.nmi
        )
    messages = tuple(
        str(w.message) for w in caught if issubclass(w.category, SmallCalibrationSetWarning)
    )
    states = {
        "coordinate": coordinate.state_dict(),
        "boxwise": boxwise.state_dict(),
        "normalized": normalized.state_dict(),
        "normalized_coordinate": normalized_coordinate.state_dict(),
        "mondrian": mondrian.state_dict(),
    }
    return states, messages


def without_clear_range(
    detector: MCFFDetector, bounds_states: Mapping[str, Mapping[str, Any]], bounds: str
) -> MCFFDetector:
    """``detector`` with the bounds calibrators ``bounds_states``, ``bounds`` as its
    calibration kind and no clear range: every detection at its configured threshold is
    reported, with the bounds a clear range fitted on them will be used with."""
    return detector.with_calibrators(
        {k: v for k, v in bounds_states.items() if k != CHECKPOINT_KEY},
        replace(detector.config, calibration=bounds),  # type: ignore[arg-type]
    )


def clear_range_inputs(detector: MCFFDetector, frame: Frame) -> tuple[FrameCars, np.ndarray]:
    """One labelled frame's inputs to the clear range: its visible cars with their honest
    matches among ``detector``'s detections (:func:`frame_cars`), and its (F,) condition
    features. A frame's image scale is ``meta.image_scale`` (1.0 without meta, as
    ``mcff detector eval`` reads it)."""
    if frame.labels is None:
        raise ValueError(f"frame {frame.frame_id} has no labels to calibrate on")
    det = detector.detect(frame)
    scale = frame.meta.image_scale if frame.meta is not None else 1.0
    cars = frame_cars(frame.labels, scale, det.corners, det.lower, det.upper, det.score)
    return cars, det.condition


def fit_clear_range(
    detector: MCFFDetector,
    frames: Sequence[Frame] | Any,
    bounds_states: Mapping[str, Mapping[str, Any]],
    config: ClearRangeConfig | None = None,
    bounds: str = "coordinate",
    seed: int = 0,
) -> tuple[ClearRangeEntry, dict[str, Any], tuple[str, ...]]:
    """Fit the certified clear range on labelled calibration frames (module docstring).

    ``detector`` runs with ``bounds_states`` (the freshly fitted bounds
    calibrators) as its calibrators and ``bounds`` as its calibration kind,
    with no clear range, so that each frame's reported detections, bounds and
    condition features are those of test time. A frame's image scale for the
    visibility rule is ``meta.image_scale`` (1.0 without meta, as
    ``mcff detector eval`` reads it). ``seed`` draws the split of the frames
    into the calibrator's parts. Returns (the checkpoint entry, its summary
    (JSON types), the messages of the warnings the fit raised, which are also
    re-raised in their own categories).
    """
    config = ClearRangeConfig() if config is None else config
    run = without_clear_range(detector, bounds_states, bounds)
    per_frame: list[FrameCars] = []
    phi: list[np.ndarray] = []
    for frame in frames:
        visible, condition = clear_range_inputs(run, frame)
        per_frame.append(visible)
        phi.append(condition)
    if not per_frame:
        raise ValueError("no calibration frames to fit the clear range on")
    cars = stack_frames(per_frame)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        calibrator = ClearRangeCalibrator(config).fit(
            cars,
            np.stack(phi),
            np.random.default_rng(seed),
            feature_names=CONDITION_FEATURES,
        )
    for w in caught:  # seen by the caller, in their own category
        warnings.warn(w.message, w.category, stacklevel=2)
    messages = tuple(str(w.message) for w in caught)
    entry = ClearRangeEntry(
        calibrator=calibrator,
        bounds=bounds,
        proposals=run.config.proposals,
        config_score_threshold=float(run.config.score_threshold),
    )
    threshold = entry.fitted_threshold
    ranges = calibrator.predict(np.stack(phi))  # (n, C) on the calibration frames themselves
    n_cars = len(cars)
    summary: dict[str, Any] = {
        "bounds": bounds,
        "proposals": entry.proposals,
        "alpha": config.alpha,
        "target_detected_share": config.target_detected_share,
        "threshold_rule": config.threshold_rule,
        "edges": list(config.edges),
        "horizon_m": config.horizon_m,
        "seed": int(seed),
        "num_frames": cars.n_frames,
        "num_visible_cars": n_cars,
        "part_sizes": list(calibrator.part_sizes_),
        "lambda": None if calibrator.score_threshold_ == -np.inf else calibrator.score_threshold_,
        "score_threshold": threshold,
        "detected_share_threshold_part": None
        if np.isnan(calibrator.detected_share_)
        else calibrator.detected_share_,
        "detected_share": float(cars.detected(threshold).mean()) if n_cars else None,
        "held_share": float(cars.held(threshold).mean()) if n_cars else None,
        "t": calibrator.t_.tolist() if calibrator.t_ is not None else None,
        "median_range_m": [float(v) for v in np.median(ranges, axis=0)],
        "warnings": list(messages),
    }
    return entry, summary, messages


def calibrate(
    checkpoint_path: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    split: str = "calib",
    alpha: float = 0.1,
    out_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
    match_iou: float = 0.7,
    nmi_edges: Sequence[float] = DEFAULT_NMI_EDGES,
    detector_config: DetectorConfig | None = None,
    nmi_bins: int | None = None,
    nmi_bins_split: str = "train",
    lidar_overrides: Mapping[str, Any] | None = None,
    match: str = "centre",
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
    clear_range: bool = True,
    clear_range_config: ClearRangeConfig | None = None,
    clear_range_bounds: str = "boxwise",
    clear_range_seed: int = 0,
) -> CalibrationSummary:
    """Fit and store the conformal calibrators of a checkpoint (module docstring).

    ``detector_config`` (its ``calibration`` is ignored) must be the one used
    at test time, so that the calibration objects are drawn like the test ones.
    Warns (``SmallCalibrationSetWarning``) when a calibrator has fewer than
    ``min_calibration_size(alpha)`` objects: its bounds are then infinite.
    ``nmi_bins``: instead of ``nmi_edges``, that many equal-count bins from the
    detections of split ``nmi_bins_split`` (``nmi_quantile_edges``; not ``split``).
    ``lidar_overrides`` (as in :meth:`MCFFDetector.from_checkpoint`) changes the
    LiDAR stage the calibration runs, and the written checkpoint stores it.
    ``match``: ``"centre"`` (default; centre distance < ``max_distance_m``) or
    ``"iou"`` (3D IoU ``>= match_iou``, the former rule), for the calibration
    objects and the NMI edges alike.
    ``clear_range``: also fit the clear range (:func:`fit_clear_range` with
    ``clear_range_config`` (default: ``ClearRangeConfig(alpha=alpha)``),
    ``clear_range_bounds``, ``clear_range_seed``); without it an older clear
    range in the checkpoint is dropped, since it was fitted for other bounds.
    """
    from tqdm.auto import tqdm

    from detector.io.kitti import KittiDataset

    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    _check_match(match, match_iou, max_distance_m)
    source = resolve_checkpoint(checkpoint_path)
    if str(checkpoint_path) == "default" and out_path is None:
        raise ValueError(
            "calibrating the shipped default checkpoint needs an out_path: it is not "
            "overwritten inside the installed package"
        )
    payload = load_checkpoint(checkpoint_path)
    config = replace(detector_config or DetectorConfig(), calibration="none")
    detector = MCFFDetector.from_checkpoint(checkpoint_path, config, lidar_overrides)
    dataset = KittiDataset(Path(data_dir))
    ids = dataset.ids(split)
    if not ids:
        raise ValueError(f"split {split!r} of {data_dir} lists no frames")
    edges_source = "fixed"
    if nmi_bins is not None:
        if nmi_bins_split == split:
            raise ValueError(
                f"nmi_bins_split {nmi_bins_split!r} is the calibration split: bins drawn "
                "from the calibration objects break the per-bin guarantee"
            )
        bin_frames = (dataset.frame(i) for i in dataset.ids(nmi_bins_split))
        nmi_edges = nmi_quantile_edges(
            detector, bin_frames, match_iou, nmi_bins, match, max_distance_m
        )
        edges_source = f"{nmi_bins} equal-count bins of split {nmi_bins_split!r}"
    frames = (dataset.frame(i) for i in ids)
    iterator = tqdm(frames, total=len(ids), desc="calibrate", disable=not progress)
    data = collect_calibration_set(detector, iterator, match_iou, match, max_distance_m)
    states, messages = fit_calibrators(data, alpha, nmi_edges)
    for message in messages:
        warnings.warn(message, SmallCalibrationSetWarning, stacklevel=2)
    counts = np.asarray(states["mondrian"]["counts"]).astype(int)
    raw_inside = (data.y >= data.q_lo) & (data.y <= data.q_hi)
    n = len(data)
    summary = CalibrationSummary(
        checkpoint=Path(out_path) if out_path is not None else source,
        split=split,
        alpha=float(alpha),
        match_iou=float(match_iou),
        num_frames=len(ids),
        num_detections=data.num_detections,
        num_gt=data.num_gt,
        n={
            **{name: n for name in states},
            "min_needed": min_calibration_size(alpha),
        },
        mondrian_bins=tuple(int(c) for c in counts),
        nmi_edges=tuple(float(e) for e in nmi_edges),
        raw_coverage=float(raw_inside.mean()),
        warnings=messages,
        match=match,
        max_distance_m=float(max_distance_m),
    )
    meta = dict(payload.get("meta", {}))
    meta["calibration"] = {
        "data": str(data_dir),
        "split": split,
        "alpha": float(alpha),
        "match": match,
        "match_iou": float(match_iou),
        "max_distance_m": float(max_distance_m),
        "nmi_edges": [float(e) for e in nmi_edges],
        "nmi_edges_source": edges_source,
        "n": n,
        "mondrian_bins": [int(c) for c in counts],
        "proposals": config.proposals,
        # How the RGB heatmap became proposals (None: its 3 x 3 maxima): the bounds and
        # the clear range hold for that decoding.
        "proposal_box_nms_iou": config.proposal_box_nms_iou,
        "lidar_overrides": dict(lidar_overrides or {}),
    }
    configs = dict(payload.get("configs", {}))
    if lidar_overrides:
        configs["lidar"] = config_to_dict(detector.lidar_config)
    calibrators = dict(payload.get("calibrators", {}))
    calibrators.update(states)
    # An older clear range was fitted for the bounds replaced here: never kept.
    calibrators.pop(CHECKPOINT_KEY, None)
    meta.pop(CHECKPOINT_KEY, None)
    if clear_range:
        cr_frames = (dataset.frame(i) for i in ids)
        entry, cr_summary, _ = fit_clear_range(
            detector,
            tqdm(cr_frames, total=len(ids), desc="clear range", disable=not progress),
            states,
            clear_range_config or ClearRangeConfig(alpha=alpha),
            clear_range_bounds,
            clear_range_seed,
        )
        calibrators[CHECKPOINT_KEY] = entry.to_dict()
        meta[CHECKPOINT_KEY] = cr_summary
        summary = replace(summary, clear_range=cr_summary)
    save_checkpoint(
        summary.checkpoint,
        configs=configs,
        models=payload.get("models", {}),
        calibrators=calibrators,
        training=payload.get("training", {}),
        meta=meta,
    )
    return summary
