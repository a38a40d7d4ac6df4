"""LiDAR branch: a PointNet on a proposal's frustum points (docs/design.md §2).

Qi et al. 2017: a shared per-point MLP (a 1 x 1 convolution over the points,
written as ``nn.Linear`` on the channel axis of (B, N, C), which is the same
operation), a symmetric max pool over the points, then a small MLP and the
:class:`~detector.model.fusion.GaussianHead`.

Frustums come padded to a fixed count with a validity mask (B, N): only the
valid points pass through the per-point MLP and the max, so the padding cannot
change the output. The per-point normalisation is LayerNorm over each point's
channels - a norm across points (BatchNorm / GroupNorm over N) would let the
padding leak into the valid points' features. The valid-point count over
``num_points`` enters the post-pool MLP (a max pool cannot count, and point
density is what tells a far or fogged object from a near, clear one). An
all-empty frustum takes a learned "no points" feature in place of the pool,
never a NaN or an -inf.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from detector.errors import ConfigError
from detector.model.fusion import GaussianHead, GaussianLatent, LatentHeadConfig


@dataclass(frozen=True)
class PointNetConfig:
    """PointNet hyper-parameters."""

    num_points: int = 256
    """Points per frustum after sampling / padding, in [1, 4096]."""
    in_channels: int = 4
    """Channels per point, ``x, y, z, intensity`` (more allowed), in [3, 16]."""
    mlp_channels: tuple[int, ...] = (32, 64, 128)
    """Widths of the shared per-point MLP, each in [1, 1024]."""
    head_channels: tuple[int, ...] = (128,)
    """Widths of the MLP after the pool, each in [1, 1024] (may be empty)."""
    head: LatentHeadConfig = field(default_factory=LatentHeadConfig)
    """The Gaussian head (latent dimension 4, Cholesky floor, off-diagonal bound)."""

    def __post_init__(self) -> None:
        if not 1 <= self.num_points <= 4096:
            raise ConfigError(
                f"PointNetConfig.num_points must lie in [1, 4096], got {self.num_points}"
            )
        if not 3 <= self.in_channels <= 16:
            raise ConfigError(
                f"PointNetConfig.in_channels must lie in [3, 16], got {self.in_channels}"
            )
        if len(self.mlp_channels) == 0:
            raise ConfigError("PointNetConfig.mlp_channels must hold at least one width")
        for name in ("mlp_channels", "head_channels"):
            for width in getattr(self, name):
                if not 1 <= width <= 1024:
                    raise ConfigError(
                        f"PointNetConfig.{name} widths must lie in [1, 1024], got {width}"
                    )

    @property
    def latent_dim(self) -> int:
        return self.head.latent_dim


class PointNet(nn.Module):
    """Frustum points (B, N, C) + validity mask (B, N) bool -> :class:`GaussianLatent`.

    Points are expected centred (see :func:`detector.model.roi.frustum_points`), metres in
    the LiDAR frame, intensity in [0, 1].
    """

    def __init__(self, config: PointNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PointNetConfig()
        cfg = self.config
        layers: list[nn.Module] = []
        c_in = cfg.in_channels
        for width in cfg.mlp_channels:
            layers += [nn.Linear(c_in, width), nn.LayerNorm(width), nn.ReLU(inplace=True)]
            c_in = width
        self.point_mlp = nn.Sequential(*layers)
        self.empty_feature = nn.Parameter(torch.zeros(c_in))
        head_layers: list[nn.Module] = []
        c_in += 1  # + the valid-point count over num_points
        for width in cfg.head_channels:
            head_layers += [nn.Linear(c_in, width), nn.ReLU(inplace=True)]
            c_in = width
        self.global_mlp = nn.Sequential(*head_layers)
        self.head = GaussianHead(c_in, cfg.head)

    def forward(self, points: Tensor, mask: Tensor) -> GaussianLatent:
        c = self.config.in_channels
        if points.ndim != 3 or points.shape[2] != c:
            raise ValueError(f"points must be (B, N, {c}), got {tuple(points.shape)}")
        if mask.shape != points.shape[:2]:
            raise ValueError(
                f"mask must be (B, N) = {tuple(points.shape[:2])}, got {tuple(mask.shape)}"
            )
        mask = mask.to(torch.bool)
        # Only the valid points go through the per-point MLP (often under half of
        # the N slots: a far car's frustum is mostly padding), so padding - even
        # NaN - never reaches the output or its gradient.
        owner, slot = mask.nonzero(as_tuple=True)  # (M,) each: M valid points of the batch
        feats = self.point_mlp(points[owner, slot])  # (M, F)
        pooled = feats.new_full((points.shape[0], feats.shape[1]), float("-inf"))
        pooled = pooled.scatter_reduce(
            0, owner[:, None].expand_as(feats), feats, reduce="amax"
        )  # (B, F), -inf where a frustum is empty
        count = mask.sum(dim=1, keepdim=True)  # (B, 1) valid points per frustum
        pooled = torch.where(count > 0, pooled, self.empty_feature.expand_as(pooled))
        # Against the configured count, not N: extra padding must change nothing.
        fraction = count.to(pooled.dtype) / self.config.num_points
        x = self.global_mlp(torch.cat((pooled, fraction), dim=1))  # (B, H)
        return self.head(x)
