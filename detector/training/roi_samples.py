"""Training samples of the MCFF network: labelled 2D proposals and their branch inputs.

Each labelled frame gives three kinds of proposal, all boxes ``left, top,
right, bottom`` in pixels of the RGB image:

- **Jittered ground truth** (positives): ``jitter_copies`` copies of every
  trained object's 2D box, centre shifted by up to ``jitter_shift_fraction``
  of the box size and each side scaled by ``exp(U(-s, s))`` with ``s =
  jitter_scale_fraction``, clipped to the image, kept when their best 2D IoU
  with a trained object is at least ``positive_iou`` (rejection sampling; the
  exact box fills any copy that no draw passed). This teaches the regression
  the imprecise boxes the proposal stage will hand it.
- **Random negatives**: ``negatives_per_frame`` boxes whose IoU with *every*
  labelled box (any type, DontCare included) is below ``negative_iou``: half
  are object-sized boxes displaced from a labelled one (near misses), half
  random boxes anywhere in the image. They train only the score head.
- **Real proposals** (optional): boxes from a ``proposer`` (the trained
  proposal network merged with the LiDAR proposals), labelled positive at IoU
  >= ``positive_iou`` with a trained object, negative below ``negative_iou``
  with every labelled box, and dropped in between (ambiguous).

Which label rows are trained on (the *trained objects*): type in ``classes``,
2D box height at least ``min_box_height_px`` KITTI pixels (scaled by the image
height over 375 px, as the difficulty thresholds are), and seen by at least
one sensor: ``min_lidar_hits`` LiDAR returns (``FrameMeta.lidar_hits`` when
the frame has it, else the points of the frame's cloud inside the 3D box) or
KITTI occlusion level at most ``max_occlusion`` (level 2 = more than 10% of
the object visible). Other Car rows are neither positives nor negatives.

Regression targets are the objects' 8 x 3 corners in the rectified camera
frame (:func:`detector.boxes.geometry.boxes_to_corners`, metres); negatives carry
zeros there. Crops are kept as uint8 (4x less memory than float; the rounding,
at most 1/510, is below the camera's own quantisation).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from detector.boxes.geometry import boxes_to_corners, points_in_boxes
from detector.boxes.iou import iou_2d
from detector.errors import ConfigError
from detector.frames import Frame
from detector.model.mcff_net import ModelConfig
from detector.model.roi import RoiBatch, build_roi_batch, concatenate_batches, non_ground_points
from detector.proposals.lidar import LidarProposalConfig

Proposer = Callable[[Frame], np.ndarray]
"""A frame -> (K, 4) pixel proposal boxes."""


@dataclass(frozen=True)
class RoiSampleConfig:
    """How proposals are drawn and labelled for training (see the module docstring)."""

    jitter_copies: int = 4
    """Jittered proposals per trained object, in [1, 64]."""
    jitter_shift_fraction: float = 0.15
    """Largest centre shift as a fraction of the box width / height, in [0, 1]."""
    jitter_scale_fraction: float = 0.2
    """Half-range ``s`` of the log-scale factor ``exp(U(-s, s))`` per side, in [0, 1]."""
    jitter_attempts: int = 8
    """Candidate draws per wanted copy before the exact box fills in, in [1, 100]."""
    negatives_per_frame: int = 4
    """Random negative proposals per frame, in [0, 256]."""
    positive_iou: float = 0.5
    """2D IoU with a trained object from which a proposal is a positive, in (0, 1]."""
    negative_iou: float = 0.3
    """2D IoU with every labelled box below which a proposal is a negative, in
    (0, positive_iou]."""
    classes: tuple[str, ...] = ("Car",)
    """Label types trained on (non-empty)."""
    min_box_height_px: float = 20.0
    """Smallest trained 2D box height in KITTI pixels (scaled by image height / 375), >= 0."""
    min_lidar_hits: int = 1
    """LiDAR returns that make an object seen, >= 0 (0: every object is seen)."""
    max_occlusion: int = 2
    """Highest KITTI occlusion level that makes an object seen by the camera, in [-1, 3]
    (-1: the camera alone never qualifies)."""
    real_proposals: bool = True
    """Add the proposer's boxes (when ``build_samples`` is given one)."""
    max_real_proposals: int = 20
    """At most this many of the proposer's boxes per frame, in [0, 256]."""

    def __post_init__(self) -> None:
        ranges_int = {
            "jitter_copies": (1, 64),
            "jitter_attempts": (1, 100),
            "negatives_per_frame": (0, 256),
            "max_real_proposals": (0, 256),
            "max_occlusion": (-1, 3),
        }
        for name, (lo, hi) in ranges_int.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"RoiSampleConfig.{name} must be an integer, got {value!r}")
            if not lo <= value <= hi:
                raise ConfigError(f"RoiSampleConfig.{name} must lie in [{lo}, {hi}], got {value}")
        for name in ("jitter_shift_fraction", "jitter_scale_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"RoiSampleConfig.{name} must lie in [0, 1], got {value}")
        if not 0.0 < self.positive_iou <= 1.0:
            raise ConfigError(
                f"RoiSampleConfig.positive_iou must lie in (0, 1], got {self.positive_iou}"
            )
        if not 0.0 < self.negative_iou <= self.positive_iou:
            raise ConfigError(
                f"RoiSampleConfig.negative_iou must lie in (0, positive_iou={self.positive_iou}], "
                f"got {self.negative_iou}"
            )
        if not self.classes:
            raise ConfigError("RoiSampleConfig.classes must name at least one label type")
        if not self.min_box_height_px >= 0:
            raise ConfigError(
                f"RoiSampleConfig.min_box_height_px must be >= 0, got {self.min_box_height_px}"
            )
        if isinstance(self.min_lidar_hits, bool) or self.min_lidar_hits < 0:
            raise ConfigError(
                f"RoiSampleConfig.min_lidar_hits must be an integer >= 0, "
                f"got {self.min_lidar_hits!r}"
            )


@dataclass(frozen=True)
class RoiSamples:
    """M training proposals with their branch inputs and labels.

    ``rois`` holds the :class:`RoiBatch` of all proposals except that its
    ``crops`` are uint8 (M, 3, S, S) in 0..255 (use :meth:`batch` for model
    input); ``target_corners`` (M, 8, 3) float32, camera frame, metres, zeros
    for negatives; ``positive`` (M,) bool; ``frame_index`` (M,) int64, the
    frame's position in the iterable given to :func:`build_samples`; ``iou``
    (M,) float32, the best 2D IoU with a trained object (0 if none); ``boxes``
    (M, 4) float32 the proposals ``left, top, right, bottom`` in pixels.
    """

    rois: RoiBatch
    target_corners: torch.Tensor
    positive: torch.Tensor
    frame_index: torch.Tensor
    iou: torch.Tensor
    boxes: torch.Tensor

    def __post_init__(self) -> None:
        m = self.rois.size
        assert self.rois.crops.dtype == torch.uint8
        assert self.target_corners.shape == (m, 8, 3)
        assert self.positive.shape == self.frame_index.shape == self.iou.shape == (m,)
        assert self.boxes.shape == (m, 4)

    def __len__(self) -> int:
        return self.rois.size

    @property
    def num_positive(self) -> int:
        return int(self.positive.sum())

    def batch(self, index: torch.Tensor | None = None) -> RoiBatch:
        """The model's input for rows ``index`` (all when None), crops float in [0, 1]."""
        rois = self.rois if index is None else self.rois.select(index)
        return rois._replace(crops=rois.crops.float().div_(255.0))

    def select(self, index: torch.Tensor) -> RoiSamples:
        return RoiSamples(
            rois=self.rois.select(index),
            target_corners=self.target_corners[index],
            positive=self.positive[index],
            frame_index=self.frame_index[index],
            iou=self.iou[index],
            boxes=self.boxes[index],
        )


def trained_rows(frame: Frame, config: RoiSampleConfig) -> np.ndarray:
    """(N,) bool over ``frame.labels``: the rows trained on (see the module docstring)."""
    labels = frame.labels
    if labels is None:
        raise ValueError(f"frame {frame.frame_id} has no labels to train on")
    if len(labels) == 0:
        return np.zeros(0, dtype=bool)
    height = labels.bbox[:, 3] - labels.bbox[:, 1]
    keep = np.isin(labels.type, list(config.classes))
    keep &= height >= config.min_box_height_px * frame.image_scale
    hits = lidar_hits(frame)
    seen = (hits >= config.min_lidar_hits) | (labels.occluded <= config.max_occlusion)
    return keep & seen


def lidar_hits(frame: Frame) -> np.ndarray:
    """(N,) LiDAR returns per label row: the sandbox's ground truth when present, else
    the frame's points inside each 3D box (real KITTI)."""
    labels = frame.labels
    assert labels is not None
    if frame.meta is not None and len(frame.meta.lidar_hits) == len(labels):
        return np.asarray(frame.meta.lidar_hits, dtype=np.int64)
    if len(labels) == 0 or len(frame.points) == 0:
        return np.zeros(len(labels), dtype=np.int64)
    sized = labels.dimensions.min(axis=1) > 0  # DontCare rows carry -1 sizes
    hits = np.zeros(len(labels), dtype=np.int64)
    if sized.any():
        rect = frame.calib.lidar_to_rect(frame.points[:, :3])
        hits[sized] = points_in_boxes(rect, labels.boxes[sized]).sum(axis=0)
    return hits


def _clip_boxes(boxes: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    height, width = image_hw
    return np.clip(boxes, 0.0, np.array([width, height, width, height], dtype=np.float64))


def _valid(boxes: np.ndarray) -> np.ndarray:
    return (boxes[:, 2] - boxes[:, 0] >= 1.0) & (boxes[:, 3] - boxes[:, 1] >= 1.0)


def _boxes_from_centre(cx: np.ndarray, cy: np.ndarray, w: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], axis=-1)


def jitter_boxes(
    gt: np.ndarray,
    image_hw: tuple[int, int],
    config: RoiSampleConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jittered copies of (N, 4) trained boxes -> ``(boxes (N c, 4), target (N c,), iou (N c,))``.

    ``target`` indexes ``gt`` (the best-overlapping trained box, at IoU >=
    ``positive_iou``); copies come object by object, ``c = jitter_copies``.
    """
    n, copies, attempts = len(gt), config.jitter_copies, config.jitter_attempts
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64), np.zeros(0)
    w = gt[:, 2] - gt[:, 0]
    h = gt[:, 3] - gt[:, 1]
    cx = 0.5 * (gt[:, 0] + gt[:, 2])
    cy = 0.5 * (gt[:, 1] + gt[:, 3])
    draws = copies * attempts
    shift = config.jitter_shift_fraction * rng.uniform(-1.0, 1.0, size=(n, draws, 2))
    scale = np.exp(config.jitter_scale_fraction * rng.uniform(-1.0, 1.0, size=(n, draws, 2)))
    cand = _boxes_from_centre(
        cx[:, None] + shift[..., 0] * w[:, None],
        cy[:, None] + shift[..., 1] * h[:, None],
        w[:, None] * scale[..., 0],
        h[:, None] * scale[..., 1],
    )  # (N, D, 4)
    cand = _clip_boxes(cand.reshape(-1, 4), image_hw)
    iou = iou_2d(cand, gt)  # (N D, N)
    best = iou.argmax(axis=1)
    best_iou = iou[np.arange(len(cand)), best]
    ok = (best_iou >= config.positive_iou) & _valid(cand)
    ok, best, best_iou = ok.reshape(n, draws), best.reshape(n, draws), best_iou.reshape(n, draws)
    cand = cand.reshape(n, draws, 4)
    # The first `copies` accepted draws of each object, then its exact box for any shortfall.
    rank = np.cumsum(ok, axis=1) - 1
    out = np.repeat(gt[:, None], copies, axis=1)  # (N, c, 4)
    target = np.repeat(np.arange(n)[:, None], copies, axis=1)
    out_iou = np.ones((n, copies))
    rows, cols = np.nonzero(ok & (rank < copies))
    out[rows, rank[rows, cols]] = cand[rows, cols]
    target[rows, rank[rows, cols]] = best[rows, cols]
    out_iou[rows, rank[rows, cols]] = best_iou[rows, cols]
    return out.reshape(-1, 4), target.reshape(-1), out_iou.reshape(-1)


def random_negatives(
    labelled: np.ndarray,
    image_hw: tuple[int, int],
    count: int,
    config: RoiSampleConfig,
    rng: np.random.Generator,
    scale: float,
) -> np.ndarray:
    """(<= count, 4) boxes with IoU < ``negative_iou`` against every (L, 4) labelled box.

    Half near misses (a labelled box's size, displaced by 0.6-2 of its size),
    half random boxes (height log-uniform from ``min_box_height_px * scale`` to
    half the image, width / height in [0.7, 3]); drawn ``jitter_attempts``
    times over and the first that pass kept.
    """
    if count == 0:
        return np.zeros((0, 4))
    height, width = image_hw
    draws = count * config.jitter_attempts
    near = draws // 2 if len(labelled) else 0
    parts = []
    if near:
        src = labelled[rng.integers(0, len(labelled), near)]
        w = np.maximum(src[:, 2] - src[:, 0], 2.0)
        h = np.maximum(src[:, 3] - src[:, 1], 2.0)
        angle = rng.uniform(0.0, 2.0 * np.pi, near)
        dist = rng.uniform(0.6, 2.0, near)
        cx = 0.5 * (src[:, 0] + src[:, 2]) + dist * np.cos(angle) * w
        cy = 0.5 * (src[:, 1] + src[:, 3]) + dist * np.sin(angle) * h
        parts.append(_boxes_from_centre(cx, cy, w, h))
    far = draws - near
    lo = max(config.min_box_height_px * scale, 4.0)
    hi = max(0.5 * height, lo + 1.0)
    h = np.exp(rng.uniform(np.log(lo), np.log(hi), far))
    w = h * rng.uniform(0.7, 3.0, far)
    cx = rng.uniform(0.0, width, far)
    cy = rng.uniform(0.0, height, far)
    parts.append(_boxes_from_centre(cx, cy, w, h))
    cand = _clip_boxes(np.concatenate(parts), image_hw)
    ok = _valid(cand)
    if len(labelled):
        ok &= iou_2d(cand, labelled).max(axis=1) < config.negative_iou
    # Interleave near and far draws so a shortfall of either kind still leaves a mix.
    order = np.argsort(np.r_[np.arange(near) * 2, np.arange(far) * 2 + 1], kind="stable")
    cand, ok = cand[order], ok[order]
    return cand[ok][:count]


def label_proposals(
    boxes: np.ndarray, trained: np.ndarray, labelled: np.ndarray, config: RoiSampleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(K, 4) proposals vs (T, 4) trained and (L, 4) labelled boxes ->
    ``(keep (K,) bool, positive (K,) bool, target (K,) into trained, iou (K,))``."""
    k = len(boxes)
    if len(trained):
        iou = iou_2d(boxes, trained)
        target = iou.argmax(axis=1)
        best = iou[np.arange(k), target]
    else:
        target, best = np.zeros(k, dtype=np.int64), np.zeros(k)
    positive = best >= config.positive_iou
    any_iou = iou_2d(boxes, labelled).max(axis=1) if len(labelled) else np.zeros(k)
    negative = any_iou < config.negative_iou
    keep = (positive | negative) & _valid(boxes)
    return keep, positive, target, best


def frame_samples(
    frame: Frame,
    frame_index: int,
    model_config: ModelConfig,
    lidar_config: LidarProposalConfig,
    config: RoiSampleConfig,
    rng: np.random.Generator,
    proposals: np.ndarray | None = None,
) -> RoiSamples | None:
    """One frame's :class:`RoiSamples` (None when it yields no proposal)."""
    labels = frame.labels
    if labels is None:
        raise ValueError(f"frame {frame.frame_id} has no labels to train on")
    image_hw = (int(frame.image.shape[0]), int(frame.image.shape[1]))
    keep_rows = trained_rows(frame, config)
    trained = labels.bbox[keep_rows]
    corners = boxes_to_corners(labels.boxes[keep_rows]) if keep_rows.any() else np.zeros((0, 8, 3))
    labelled = labels.bbox

    pos_boxes, pos_target, pos_iou = jitter_boxes(trained, image_hw, config, rng)
    neg_boxes = random_negatives(
        labelled, image_hw, config.negatives_per_frame, config, rng, frame.image_scale
    )
    boxes = [pos_boxes, neg_boxes]
    positive = [np.ones(len(pos_boxes), bool), np.zeros(len(neg_boxes), bool)]
    target = [pos_target, np.zeros(len(neg_boxes), np.int64)]
    ious = [pos_iou, np.zeros(len(neg_boxes))]
    if proposals is not None and config.real_proposals and config.max_real_proposals:
        real = _clip_boxes(np.asarray(proposals, np.float64).reshape(-1, 4), image_hw)
        real = real[: config.max_real_proposals]
        keep, pos, tgt, best = label_proposals(real, trained, labelled, config)
        boxes.append(real[keep])
        positive.append(pos[keep])
        target.append(tgt[keep])
        ious.append(best[keep])
    all_boxes = np.concatenate(boxes)
    if len(all_boxes) == 0:
        return None
    is_pos = np.concatenate(positive)
    tgt_index = np.concatenate(target)
    targets = np.zeros((len(all_boxes), 8, 3), np.float32)
    targets[is_pos] = corners[tgt_index[is_pos]]

    points = non_ground_points(frame.points, lidar_config)
    rois = build_roi_batch(
        frame.image,
        points,
        frame.calib,
        all_boxes,
        model_config.camera.crop_size_px,
        model_config.pointnet.num_points,
        rng,
        point_extents=model_config.decoder.point_extents,
    )
    crops = rois.crops.mul(255.0).round_().clamp_(0.0, 255.0).to(torch.uint8)
    return RoiSamples(
        rois=RoiBatch(crops, *rois[1:]),
        target_corners=torch.from_numpy(targets),
        positive=torch.from_numpy(is_pos),
        frame_index=torch.full((len(all_boxes),), frame_index, dtype=torch.int64),
        iou=torch.from_numpy(np.concatenate(ious).astype(np.float32)),
        boxes=torch.from_numpy(all_boxes.astype(np.float32)),
    )


def concatenate_samples(parts: list[RoiSamples]) -> RoiSamples:
    if not parts:
        raise ValueError("no samples to concatenate")
    return RoiSamples(
        rois=concatenate_batches([p.rois for p in parts]),
        target_corners=torch.cat([p.target_corners for p in parts]),
        positive=torch.cat([p.positive for p in parts]),
        frame_index=torch.cat([p.frame_index for p in parts]),
        iou=torch.cat([p.iou for p in parts]),
        boxes=torch.cat([p.boxes for p in parts]),
    )


def build_samples(
    frames: Iterable[Frame],
    model_config: ModelConfig,
    lidar_config: LidarProposalConfig,
    sample_config: RoiSampleConfig,
    rng: np.random.Generator,
    progress: bool = True,
    proposer: Proposer | None = None,
    total: int | None = None,
) -> RoiSamples:
    """Labelled frames -> all their training proposals (see the module docstring).

    ``proposer`` gives each frame's real proposals (used when
    ``sample_config.real_proposals``); ``total`` sizes the progress bar.
    Deterministic for the state of ``rng``. Raises ValueError when a frame has
    no labels or no frame yields a proposal.
    """
    parts = []
    bar = tqdm(frames, total=total, desc="RoI samples", unit="frame", disable=not progress)
    for index, frame in enumerate(bar):
        real = proposer(frame) if proposer is not None and sample_config.real_proposals else None
        part = frame_samples(frame, index, model_config, lidar_config, sample_config, rng, real)
        if part is not None:
            parts.append(part)
    if not parts:
        raise ValueError("the frames yield no training proposals (no labelled objects?)")
    return concatenate_samples(parts)
