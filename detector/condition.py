"""Sensor-condition features the detector measures on its own inputs (docs/design.md §4).

The certified clear range adapts to how well the sensors see. It may only
use what the detector itself can measure on a frame, never the simulator's
weather label, so that the same features exist on a real car. This module
turns one frame's LiDAR points, RGB image and 2D proposals into a small
feature vector ``phi`` (float64, fixed length and order):

- LiDAR returns per forward range band: ``log1p`` of the number of points
  with ``x`` in ``[b_j, b_{j+1})`` and ``|y| < lateral_half_width_m``, in the
  LiDAR frame (x forward, y left, z up, metres; see :mod:`detector.frames`).
  Fog and rain thin the far bands and may add backscatter to the near one; a
  dropped-out LiDAR empties all of them.
- Image statistics of the luminance ``Y = (0.299 R + 0.587 G + 0.114 B) / 255``
  (in [0, 1]) of every ``image_stride``-th row and column: its mean (dark
  frames), its RMS contrast (the standard deviation of ``Y``; fog flattens
  it) and its high-frequency energy, the mean absolute 4-neighbour
  Laplacian ``|4 Y(i, j) - Y(i-1, j) - Y(i+1, j) - Y(i, j-1) - Y(i, j+1)|``
  over the interior of the subsampled grid (blur, fog and darkness lower
  it, sensor noise raises it).
- Cross-modal agreement of the proposals: the share of LiDAR proposals that
  some RGB proposal overlaps at 2D IoU ``>= agreement_iou``, the converse
  share of RGB proposals overlapped by a LiDAR proposal, and ``log1p`` of the
  two proposal counts. A share over an empty set is ``EMPTY_AGREEMENT``
  (= 1: no proposal of that modality is left unconfirmed), so a blinded
  camera shows as a LiDAR share of 0 with an RGB count of 0, and an empty
  road as full agreement with both counts 0.

Boxes are plain ``(N, 4)`` arrays ``left, top, right, bottom`` in pixels of
the RGB image, so that any proposal source can be passed.

All features are bounded or logarithmic, so a linear model on them (the
clear range's nominal range model) is well conditioned without rescaling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.boxes.iou import iou_2d
from detector.errors import ConfigError

__all__ = [
    "CONDITION_FEATURES",
    "EMPTY_AGREEMENT",
    "Condition",
    "ConditionConfig",
    "condition_features",
    "feature_names",
    "image_statistics",
    "lidar_band_counts",
    "proposal_agreement",
]

EMPTY_AGREEMENT = 1.0
"""Agreement share of an empty proposal set: nothing in it disagrees."""

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32) / np.float32(255.0)


@dataclass(frozen=True)
class ConditionConfig:
    """What :func:`condition_features` measures (LiDAR frame metres, image pixels)."""

    range_bands_m: tuple[float, ...] = (0.0, 10.0, 20.0, 40.0, 80.0)
    """Edges of the forward (LiDAR x) bands whose returns are counted, strictly
    increasing, finite, at least two (one band); the last is the farthest counted."""
    lateral_half_width_m: float = 10.0
    """Returns count only with ``|y| <`` this, metres, > 0."""
    image_stride: int = 2
    """Every how many rows and columns the image statistics read, int >= 1 (2 keeps
    the features under a millisecond on a KITTI-sized image)."""
    agreement_iou: float = 0.3
    """2D IoU at which a proposal of one modality confirms one of the other, in (0, 1]."""

    def __post_init__(self) -> None:
        bands = tuple(float(b) for b in self.range_bands_m)
        object.__setattr__(self, "range_bands_m", bands)
        edges = np.asarray(bands)
        if edges.size < 2 or not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
            raise ConfigError(
                "ConditionConfig.range_bands_m must hold at least two finite, strictly "
                f"increasing edges (metres), got {self.range_bands_m}"
            )
        if not (np.isfinite(self.lateral_half_width_m) and self.lateral_half_width_m > 0):
            raise ConfigError(
                "ConditionConfig.lateral_half_width_m must be finite and > 0 (metres), "
                f"got {self.lateral_half_width_m}"
            )
        if (
            isinstance(self.image_stride, bool)
            or not isinstance(self.image_stride, (int, np.integer))
            or self.image_stride < 1
        ):
            raise ConfigError(
                f"ConditionConfig.image_stride must be an int >= 1, got {self.image_stride!r}"
            )
        if not 0.0 < self.agreement_iou <= 1.0:
            raise ConfigError(
                f"ConditionConfig.agreement_iou must lie in (0, 1], got {self.agreement_iou}"
            )


def feature_names(config: ConditionConfig | None = None) -> tuple[str, ...]:
    """Names of the entries of :attr:`Condition.vector` under ``config``, in order."""
    bands = (config or ConditionConfig()).range_bands_m
    lidar = tuple(
        f"lidar_log1p_returns_{lo:g}_{hi:g}m" for lo, hi in zip(bands[:-1], bands[1:], strict=True)
    )
    return (
        *lidar,
        "image_mean_luminance",
        "image_rms_contrast",
        "image_laplacian_energy",
        "lidar_proposals_confirmed",
        "rgb_proposals_confirmed",
        "log1p_rgb_proposals",
        "log1p_lidar_proposals",
    )


CONDITION_FEATURES: tuple[str, ...] = feature_names()
"""Feature names of the default :class:`ConditionConfig`, the order of ``Condition.vector``."""


@dataclass(frozen=True)
class Condition:
    """One frame's sensor-condition features.

    ``lidar_log_counts`` (B,) ``log1p`` returns per range band; luminance
    statistics in luminance units (``Y`` in [0, 1]); agreement shares in
    [0, 1]; proposal counts as ints.
    """

    lidar_log_counts: np.ndarray
    mean_luminance: float
    rms_contrast: float
    laplacian_energy: float
    lidar_confirmed: float
    rgb_confirmed: float
    n_rgb: int
    n_lidar: int

    @property
    def vector(self) -> np.ndarray:
        """(F,) float64 in the order of :func:`feature_names` (``CONDITION_FEATURES``)."""
        return np.concatenate(
            [
                np.asarray(self.lidar_log_counts, dtype=np.float64),
                [
                    self.mean_luminance,
                    self.rms_contrast,
                    self.laplacian_energy,
                    self.lidar_confirmed,
                    self.rgb_confirmed,
                    np.log1p(self.n_rgb),
                    np.log1p(self.n_lidar),
                ],
            ]
        )


def lidar_band_counts(
    points: np.ndarray, range_bands_m: tuple[float, ...], lateral_half_width_m: float
) -> np.ndarray:
    """(N, >=2) LiDAR points -> (B,) int64 returns per forward band, ``|y| <`` half width.

    Band ``j`` holds ``range_bands_m[j] <= x < range_bands_m[j + 1]``.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(
            f"points must have shape (N, >=2) (LiDAR frame x, y, ...), got {pts.shape}"
        )
    edges = np.asarray(range_bands_m, dtype=pts.dtype if pts.dtype.kind == "f" else np.float64)
    x = pts[:, 0]
    keep = np.abs(pts[:, 1]) < lateral_half_width_m
    keep &= (x >= edges[0]) & (x < edges[-1])
    # searchsorted on the kept x only: cheaper than a histogram over all points.
    band = np.searchsorted(edges, x[keep], side="right") - 1
    return np.bincount(band, minlength=len(edges) - 1).astype(np.int64)


def image_statistics(image: np.ndarray, stride: int = 1) -> tuple[float, float, float]:
    """(H, W, 3) uint8 RGB -> (mean luminance, RMS contrast, mean |Laplacian|), luminance units.

    Read on every ``stride``-th row and column. An image with fewer than 3
    subsampled rows or columns has no interior: its Laplacian energy is 0.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"image must have at least one pixel, got {img.shape}")
    sub = img[::stride, ::stride] if stride > 1 else img
    # Channel by channel: a matmul over the strided uint8 array is three times slower.
    luma = sub[..., 0] * _LUMA[0] + sub[..., 1] * _LUMA[1] + sub[..., 2] * _LUMA[2]
    mean = float(luma.mean())
    centred = (luma - np.float32(mean)).ravel()
    contrast = float(np.sqrt(np.dot(centred, centred) / centred.size))
    if luma.shape[0] < 3 or luma.shape[1] < 3:
        return mean, contrast, 0.0
    centre = luma[1:-1, 1:-1]
    lap = 4.0 * centre
    lap -= luma[:-2, 1:-1]
    lap -= luma[2:, 1:-1]
    lap -= luma[1:-1, :-2]
    lap -= luma[1:-1, 2:]
    np.abs(lap, out=lap)
    energy = float(lap.mean())
    return mean, contrast, energy


def _boxes(name: str, boxes: np.ndarray) -> np.ndarray:
    array = np.asarray(boxes, dtype=np.float64)
    if array.size == 0:
        return array.reshape(0, 4)
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(
            f"{name} must have shape (N, 4) (left, top, right, bottom), got {array.shape}"
        )
    return array


def proposal_agreement(
    rgb_boxes: np.ndarray, lidar_boxes: np.ndarray, iou_threshold: float = 0.3
) -> tuple[float, float]:
    """(share of LiDAR boxes confirmed by an RGB box, share of RGB boxes confirmed by a LiDAR box).

    A box is confirmed when some box of the other modality overlaps it at 2D
    IoU ``>= iou_threshold``. A share over an empty set is ``EMPTY_AGREEMENT``.
    """
    rgb = _boxes("rgb_boxes", rgb_boxes)
    lidar = _boxes("lidar_boxes", lidar_boxes)
    if len(rgb) == 0 or len(lidar) == 0:
        lidar_share = EMPTY_AGREEMENT if len(lidar) == 0 else 0.0
        rgb_share = EMPTY_AGREEMENT if len(rgb) == 0 else 0.0
        return lidar_share, rgb_share
    hit = iou_2d(lidar, rgb) >= iou_threshold  # (L, R)
    return float(hit.any(axis=1).mean()), float(hit.any(axis=0).mean())


def condition_features(
    points: np.ndarray,
    image: np.ndarray,
    rgb_boxes: np.ndarray,
    lidar_boxes: np.ndarray,
    config: ConditionConfig | None = None,
) -> Condition:
    """One frame's :class:`Condition` from its sensors and proposals.

    ``points`` (N, 4) LiDAR frame ``x, y, z, intensity``; ``image`` (H, W, 3)
    uint8 RGB; ``rgb_boxes`` / ``lidar_boxes`` (N, 4) proposal boxes in pixels
    (the RGB network's and the LiDAR clusters' before merging).
    """
    config = config or ConditionConfig()
    counts = lidar_band_counts(points, config.range_bands_m, config.lateral_half_width_m)
    mean, contrast, energy = image_statistics(image, config.image_stride)
    rgb = _boxes("rgb_boxes", rgb_boxes)
    lidar = _boxes("lidar_boxes", lidar_boxes)
    lidar_share, rgb_share = proposal_agreement(rgb, lidar, config.agreement_iou)
    return Condition(
        lidar_log_counts=np.log1p(counts.astype(np.float64)),
        mean_luminance=mean,
        rms_contrast=contrast,
        laplacian_energy=energy,
        lidar_confirmed=lidar_share,
        rgb_confirmed=rgb_share,
        n_rgb=len(rgb),
        n_lidar=len(lidar),
    )
