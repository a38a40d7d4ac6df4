"""Per-proposal inputs of the two branches: image crops and frustum point sets.

For each 2D proposal the camera branch gets the RoI crop resized to a fixed
size, and the LiDAR branch the points whose projection falls inside the box.
Following Frustum PointNets (Qi et al. 2018), the frustum is rotated about the
camera's y axis so that the ray through the box centre becomes the +z axis;
the regression then works in a frame where every object looks "straight
ahead", and :func:`frustum_to_camera` maps results back.

Frames: points arrive in the LiDAR frame (x fwd, y left, z up) and leave in
the rotated rectified camera frame (x right, y down, z along the frustum ray).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from detector.frames import Calibration
from detector.proposals.lidar import LidarProposalConfig, estimate_ground, near_clutter


def crop_rois(image: torch.Tensor, boxes: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear crops of (K, 4) pixel boxes ``l, t, r, b`` from one (3, H, W) image.

    Returns (K, 3, size, size): a torchvision-free ``roi_align``. Pixel edges
    are at integer coordinates, so a box ``(0, 0, W, H)`` samples the whole
    image; parts of a box outside the image read as black, so truncated
    objects keep their aspect ratio.
    """
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be (3, H, W), got {tuple(image.shape)}")
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes must be (K, 4), got {tuple(boxes.shape)}")
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    _, height, width = image.shape
    k = boxes.shape[0]
    if k == 0:
        return image.new_zeros((0, 3, size, size))
    steps = (torch.arange(size, dtype=image.dtype, device=image.device) + 0.5) / size  # (S,)
    left, top, right, bottom = boxes.to(image.dtype).unbind(dim=1)  # (K,) each
    xs = left[:, None] + (right - left)[:, None] * steps  # (K, S) pixel coordinates
    ys = top[:, None] + (bottom - top)[:, None] * steps
    grid_x = (2.0 * xs / width - 1.0)[:, None, :].expand(k, size, size)
    grid_y = (2.0 * ys / height - 1.0)[:, :, None].expand(k, size, size)
    grid = torch.stack([grid_x, grid_y], dim=-1)  # (K, S, S, 2)
    batch = image.unsqueeze(0).expand(k, -1, -1, -1)
    return F.grid_sample(batch, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class FrustumPoints(NamedTuple):
    """Fixed-size point sets, one per proposal.

    ``points`` (K, P, 4): x, y, z relative to ``centroid`` in the rotated
    camera frame (metres) and intensity; ``mask`` (K, P) True for real points;
    ``centroid`` (K, 3) the mean of the frustum's points in the rotated frame
    (the box-centre anchor; on the ray at ``default_depth_m`` when the frustum
    is empty); ``angle`` (K,) the frustum rotation (radians about camera y);
    ``point_count`` (K,) points in the frustum before sampling; ``extent``
    (K, 3), when asked for, the span of the sampled points between their 10th
    and 90th percentiles along each rotated axis (metres, 0 when empty),
    robust to a few background points.
    """

    points: np.ndarray
    mask: np.ndarray
    centroid: np.ndarray
    angle: np.ndarray
    point_count: np.ndarray
    extent: np.ndarray | None = None


def frustum_angle(boxes: np.ndarray, calib: Calibration) -> np.ndarray:
    """(K,) angle ``atan2(x, z)`` of the camera ray through each box centre."""
    u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    p2 = calib.P2
    # Direction of the ray through pixel u on the image's horizontal line.
    return np.arctan2(u - p2[0, 2], p2[0, 0])


def rotation_y(angle: np.ndarray) -> np.ndarray:
    """(K,) angles -> (K, 3, 3) rotations about the camera's y axis (KITTI's ry sense)."""
    c, s = np.cos(angle), np.sin(angle)
    zero, one = np.zeros_like(angle), np.ones_like(angle)
    return np.stack(
        [np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)],
        axis=-2,
    )


def frustum_points(
    points: np.ndarray,
    calib: Calibration,
    boxes: np.ndarray,
    num_points: int,
    rng: np.random.Generator | None = None,
    default_depth_m: float = 20.0,
    max_depth_m: float = 80.0,
    extents: bool = False,
) -> FrustumPoints:
    """Gather, rotate, centre and sample the points of every proposal's frustum.

    ``points`` (N, 4) LiDAR frame; ``boxes`` (K, 4) pixels. With ``rng`` the
    sample is random (training); without, evenly spaced in the frustum's
    depth order, so inference is deterministic. ``extents`` also measures the
    point spans (a percentile per proposal, ~0.1 ms each here, so only when
    a decoder reads them).
    """
    k = len(boxes)
    out_points = np.zeros((k, num_points, 4), np.float32)
    mask = np.zeros((k, num_points), bool)
    centroid = np.zeros((k, 3))
    count = np.zeros(k, np.int64)
    extent = np.zeros((k, 3)) if extents else None
    angle = frustum_angle(boxes, calib) if k else np.zeros(0)
    if k == 0:
        return FrustumPoints(out_points, mask, centroid, angle, count, extent)
    rect = calib.lidar_to_rect(points[:, :3])  # (N, 3)
    uv, depth = calib.rect_to_image(rect)
    valid = (depth > 0.1) & (depth < max_depth_m)
    # (K, N) membership; K and N are small enough (K <= ~50, N <= ~30k) for a dense mask.
    inside = (
        valid[None]
        & (uv[None, :, 0] >= boxes[:, 0, None])
        & (uv[None, :, 0] <= boxes[:, 2, None])
        & (uv[None, :, 1] >= boxes[:, 1, None])
        & (uv[None, :, 1] <= boxes[:, 3, None])
    )
    rotations = rotation_y(-angle)  # (K, 3, 3): the frustum ray -> +z
    for i in range(k):
        index = np.flatnonzero(inside[i])
        count[i] = len(index)
        if len(index) == 0:
            centroid[i] = (0.0, 0.0, default_depth_m)
            continue
        local = rect[index] @ rotations[i].T  # (n, 3)
        if len(index) > num_points:
            if rng is not None:
                pick = rng.choice(len(index), num_points, replace=False)
            else:
                pick = np.argsort(local[:, 2], kind="stable")[
                    np.linspace(0, len(index) - 1, num_points).round().astype(np.int64)
                ]
            index, local = index[pick], local[pick]
        n = len(index)
        centroid[i] = local.mean(axis=0)
        if extent is not None:
            low, high = np.percentile(local, [10.0, 90.0], axis=0)
            extent[i] = high - low
        out_points[i, :n, :3] = local - centroid[i]
        out_points[i, :n, 3] = points[index, 3]
        mask[i, :n] = True
    return FrustumPoints(out_points, mask, centroid, angle, count, extent)


def above_ground(points: np.ndarray, plane: np.ndarray, clearance_m: float) -> np.ndarray:
    """(N,) mask of LiDAR points more than ``clearance_m`` above ``z = a x + b y + c``."""
    a, b, c = plane
    return points[:, 2] - (a * points[:, 0] + b * points[:, 1] + c) > clearance_m


def non_ground_points(
    points: np.ndarray, config: LidarProposalConfig, ground: np.ndarray | None = None
) -> np.ndarray:
    """(N, 4) LiDAR points -> those above the road plane (``ground``, estimated when
    None), less the sparse clutter near the sensor (:func:`~detector.proposals.lidar.near_clutter`).

    The frustums of training and inference both go through here, so the LiDAR
    branch sees the same point sets in both.
    """
    plane = estimate_ground(points, config) if ground is None else ground
    above = points[above_ground(points, plane, config.ground_clearance_m)]
    return above[~near_clutter(above[:, 0], above[:, 1], above[:, 2], config)]


class RoiBatch(NamedTuple):
    """The model's input for B proposals (torch tensors).

    ``crops`` (B, 3, S, S) float RGB in [0, 1]; ``points`` (B, P, 4) and
    ``mask`` (B, P) from :func:`frustum_points`; ``geometry`` (B, 9), or
    (B, 12) with the point extents, the decoder's proposal features (see
    :data:`detector.model.decoder.GEOMETRY_FEATURES` and
    :data:`~detector.model.decoder.EXTENT_FEATURES`);
    ``centroid`` (B, 3) rotated-frame anchor, metres; ``angle`` (B,) radians.
    """

    crops: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor
    geometry: torch.Tensor
    centroid: torch.Tensor
    angle: torch.Tensor

    @property
    def size(self) -> int:
        """B, the number of proposals (``len`` stays the NamedTuple's field count)."""
        return int(self.angle.shape[0])

    def select(self, index: torch.Tensor) -> RoiBatch:
        return RoiBatch(*(t[index] for t in self))


# Rough scales of the rotated-frame centroid (lateral, height, depth) and of a
# car's point extents (width, height, length seen along the ray), metres.
_CENTROID_SCALE_M = np.array([2.0, 2.0, 40.0])
_EXTENT_SCALE_M = np.array([2.0, 2.0, 4.0])


def proposal_geometry(
    boxes: np.ndarray, image_hw: tuple[int, int], frustum: FrustumPoints
) -> np.ndarray:
    """(K, 9) decoder features: normalised box centre and size, scaled centroid,
    log point count and a has-points flag; (K, 12) with the scaled point
    extents last when ``frustum`` has them."""
    h, w = image_hw
    centre_u = 0.5 * (boxes[:, 0] + boxes[:, 2]) / w
    centre_v = 0.5 * (boxes[:, 1] + boxes[:, 3]) / h
    width = (boxes[:, 2] - boxes[:, 0]) / w
    height = (boxes[:, 3] - boxes[:, 1]) / h
    columns = [
        centre_u[:, None],
        centre_v[:, None],
        width[:, None],
        height[:, None],
        frustum.centroid / _CENTROID_SCALE_M,
        np.log1p(frustum.point_count)[:, None] / 5.0,
        (frustum.point_count > 0)[:, None].astype(np.float64),
    ]
    if frustum.extent is not None:
        columns.append(frustum.extent / _EXTENT_SCALE_M)
    return np.concatenate(columns, axis=1).astype(np.float32)


def build_roi_batch(
    image: np.ndarray,
    points: np.ndarray,
    calib: Calibration,
    boxes: np.ndarray,
    crop_size_px: int,
    num_points: int,
    rng: np.random.Generator | None = None,
    point_extents: bool = False,
) -> RoiBatch:
    """One frame's proposals -> :class:`RoiBatch`.

    ``image`` (H, W, 3) uint8; ``points`` (N, 4) LiDAR frame, ground already
    removed by the caller (see :func:`above_ground`); ``boxes`` (K, 4) pixels;
    ``point_extents`` adds the frustum extents to the geometry.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    tensor_image = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
    crops = crop_rois(tensor_image, torch.from_numpy(boxes).float(), crop_size_px)
    frustum = frustum_points(points, calib, boxes, num_points, rng, extents=point_extents)
    geometry = proposal_geometry(boxes, image.shape[:2], frustum)
    return RoiBatch(
        crops=crops,
        points=torch.from_numpy(frustum.points),
        mask=torch.from_numpy(frustum.mask),
        geometry=torch.from_numpy(geometry),
        centroid=torch.from_numpy(frustum.centroid).float(),
        angle=torch.from_numpy(frustum.angle).float(),
    )


def concatenate_batches(batches: list[RoiBatch]) -> RoiBatch:
    return RoiBatch(*(torch.cat(parts) for parts in zip(*batches, strict=True)))
