"""The MCFF decoder: fused latent + proposal geometry -> corners and quantile corners.

docs/design.md §2: the decoder takes ``z`` concatenated with the normalised 2D box and
simple frustum geometry, and outputs the mean corners ``y_hat`` and the
quantile corners ``Q_l <= y_hat <= Q_h`` (each (8, 3), camera frame, metres).

The mean is a box parametrisation decoded differentiably into corners, so it
is always a valid cuboid (as Frustum PointNets do), in the frustum's rotated
frame (see :mod:`detector.model.roi`):

- bottom-face centre = frustum point centroid + a residual (metres),
- size = KITTI's mean car size plus a residual (metres), floored at
  ``min_size_m``; linear rather than ``exp`` on purpose: the decoder is
  trained on sampled latents and run on their mean, and a convex output map
  would turn the sampling noise into a size bias at inference (Jensen),
- yaw from an unnormalised (cos, sin) pair (continuous, no bin boundary),

then rotated back into the rectified camera frame. The quantile corners are
``y_hat -/+ softplus(.)`` per coordinate in the camera frame, which keeps the
ordering by construction. A score head gives the ranking confidence for AP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detector.errors import ConfigError
from detector.model.fusion import LATENT_DIM

KITTI_CAR_MEAN_SIZE_M = (1.53, 1.63, 3.88)
"""Mean (h, w, l) of KITTI's training cars, the size anchor."""

GEOMETRY_FEATURES = 9
"""Proposal geometry fed beside z: normalised 2D box (4: centre u, v, width,
height over the image size), frustum centroid (3, scaled), log(1 + points),
and a has-points flag."""

EXTENT_FEATURES = 3
"""The frustum points' extents (scaled), after the geometry columns, with
``DecoderConfig.point_extents``."""

# x = l/2 [1 1 -1 -1 1 1 -1 -1], y = -h [0 0 0 0 1 1 1 1], z = w/2 [1 -1 -1 1 1 -1 -1 1]
_CORNER_SIGNS = torch.tensor(
    [
        [1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0],
        [0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0, -1.0],
        [1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0],
    ]
)


def box_corners(boxes: Tensor) -> Tensor:
    """(B, 7) ``h, w, l, x, y, z, ry`` -> (B, 8, 3) corners, KITTI devkit order.

    The torch twin of :func:`detector.boxes.geometry.boxes_to_corners` (tested equal),
    differentiable in every parameter.
    """
    h, w, l_, x, y, z, ry = boxes.unbind(dim=1)
    signs = _CORNER_SIGNS.to(boxes)
    local = torch.stack(
        [0.5 * l_[:, None] * signs[0], h[:, None] * signs[1], 0.5 * w[:, None] * signs[2]], dim=2
    )  # (B, 8, 3)
    c, s = torch.cos(ry)[:, None], torch.sin(ry)[:, None]
    rx = c * local[..., 0] + s * local[..., 2]
    rz = -s * local[..., 0] + c * local[..., 2]
    return torch.stack([rx + x[:, None], local[..., 1] + y[:, None], rz + z[:, None]], dim=2)


def rotate_y(points: Tensor, angle: Tensor) -> Tensor:
    """Rotate (B, ..., 3) points by (B,) angles about the camera's y axis."""
    c = torch.cos(angle).view(-1, *([1] * (points.dim() - 2)))
    s = torch.sin(angle).view(-1, *([1] * (points.dim() - 2)))
    x, y, z = points.unbind(dim=-1)
    return torch.stack([c * x + s * z, y, -s * x + c * z], dim=-1)


@dataclass(frozen=True)
class DecoderConfig:
    """The decoder MLP."""

    hidden: int = 128
    """Width of the two hidden layers, in [8, 4096]."""
    centre_scale_m: tuple[float, float, float] = (1.0, 1.0, 2.0)
    """Scale of the centre residual per rotated-frame axis (x, y, z), metres, > 0."""
    size_scale_m: float = 1.0
    """Scale of the size residual, metres, > 0."""
    min_size_m: float = 0.3
    """Floor of every box dimension, metres, > 0."""
    initial_half_width_m: float = 0.5
    """Quantile offset at initialisation, metres, > 0."""
    point_extents: bool = False
    """Also feed the frustum points' extents (``EXTENT_FEATURES``), a size cue
    past the 4D latent: without it the sizes come out no better than a
    constant (docs/notes/2026-12-21-detector-seeds-and-box-errors.md, "Where the boxes miss")."""

    @property
    def geometry_features(self) -> int:
        """Columns of the proposal geometry the decoder reads."""
        return GEOMETRY_FEATURES + (EXTENT_FEATURES if self.point_extents else 0)

    def __post_init__(self) -> None:
        if not 8 <= self.hidden <= 4096:
            raise ConfigError(f"DecoderConfig.hidden must lie in [8, 4096], got {self.hidden}")
        if len(self.centre_scale_m) != 3 or min(self.centre_scale_m) <= 0:
            raise ConfigError(
                f"DecoderConfig.centre_scale_m must be three values > 0, got {self.centre_scale_m}"
            )
        for name in ("size_scale_m", "min_size_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"DecoderConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.initial_half_width_m <= 0:
            raise ConfigError(
                f"DecoderConfig.initial_half_width_m must be > 0, got {self.initial_half_width_m}"
            )


class DecoderOutput(NamedTuple):
    """``boxes`` (B, 7) camera frame; ``corners``, ``q_lo``, ``q_hi`` (B, 8, 3)
    camera frame, metres; ``score_logit`` (B,)."""

    boxes: Tensor
    corners: Tensor
    q_lo: Tensor
    q_hi: Tensor
    score_logit: Tensor


_OUTPUTS = 3 + 3 + 2 + 24 + 24 + 1  # centre, size, (cos, sin), lower, upper, score


class BoxDecoder(nn.Module):
    """(z (B, 4), geometry (B, geometry_features), centroid (B, 3), angle (B,)) -> output.

    Returns a :class:`DecoderOutput`.
    """

    mean_size: Tensor
    centre_scale: Tensor

    def __init__(self, config: DecoderConfig | None = None) -> None:
        super().__init__()
        self.config = config or DecoderConfig()
        hidden = self.config.hidden
        self.mlp = nn.Sequential(
            nn.Linear(LATENT_DIM + self.config.geometry_features, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, _OUTPUTS),
        )
        self.register_buffer("mean_size", torch.tensor(KITTI_CAR_MEAN_SIZE_M), persistent=False)
        self.register_buffer(
            "centre_scale", torch.tensor(self.config.centre_scale_m), persistent=False
        )
        with torch.no_grad():
            last = self.mlp[-1]
            assert isinstance(last, nn.Linear)
            last.weight.mul_(0.1)
            last.bias.zero_()
            last.bias[6] = 1.0  # yaw starts at 0 (cos = 1, sin = 0) in the frustum frame
            # softplus(b) = initial half width
            width = torch.tensor(self.config.initial_half_width_m)
            last.bias[8:56] = width + torch.log(-torch.expm1(-width))

    def forward(
        self, z: Tensor, geometry: Tensor, centroid: Tensor, angle: Tensor
    ) -> DecoderOutput:
        if geometry.shape[1] != self.config.geometry_features:
            raise ValueError(
                f"geometry must have {self.config.geometry_features} columns "
                f"(DecoderConfig.point_extents={self.config.point_extents}), "
                f"got {geometry.shape[1]}"
            )
        out = self.mlp(torch.cat([z, geometry], dim=1))  # (B, 57)
        centre = centroid + out[:, 0:3] * self.centre_scale  # (B, 3) rotated frame, bottom face
        size = self.mean_size + self.config.size_scale_m * out[:, 3:6]  # (B, 3) h w l
        size = size.clamp(min=self.config.min_size_m)
        yaw_local = torch.atan2(out[:, 7], out[:, 6])  # (B,)
        local = torch.cat([size, centre, yaw_local[:, None]], dim=1)  # (B, 7) rotated frame
        corners = rotate_y(box_corners(local), angle)  # (B, 8, 3) camera frame
        location = rotate_y(centre, angle)
        ry = torch.remainder(yaw_local + angle + torch.pi, 2 * torch.pi) - torch.pi
        boxes = torch.cat([size, location, ry[:, None]], dim=1)
        q_lo = corners - F.softplus(out[:, 8:32]).view(-1, 8, 3)
        q_hi = corners + F.softplus(out[:, 32:56]).view(-1, 8, 3)
        return DecoderOutput(boxes, corners, q_lo, q_hi, out[:, 56])
