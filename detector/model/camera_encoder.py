"""Camera branch: a MobileNetV2-style encoder on fixed-size RoI crops (docs/design.md §2).

Sandler et al. 2018 ("MobileNetV2: Inverted Residuals and Linear Bottlenecks"):
a strided 3 x 3 stem, then inverted residual blocks (1 x 1 expansion, ReLU6,
depthwise 3 x 3, ReLU6, linear 1 x 1 projection; identity shortcut where the
stride is 1 and the channels match), a 1 x 1 conv, global average pooling and
the :class:`~detector.model.fusion.GaussianHead`. Trained from scratch (no weights
can be downloaded), so the default stage list is cut to suit 64 x 64 crops.

Normalisation is GroupNorm, not BatchNorm: a training batch is the objects of
a few frames (small, correlated, of varying size) and inference runs K = 1-10
crops, so batch statistics would be noisy in training and would couple one
object's latent - hence its NMI and bounds - to its neighbours'. GroupNorm
acts per sample, identically in train and eval mode, and works at B = 1. Its
price, no folding into the convolutions at inference, is small at this size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from torch import Tensor, nn

from detector.errors import ConfigError
from detector.model.fusion import GaussianHead, GaussianLatent, LatentHeadConfig

DEFAULT_BLOCKS: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 1, 2),
    (6, 32, 1, 2),
    (6, 64, 1, 2),
    (6, 96, 1, 1),
)
"""MobileNetV2 stages ``(expansion t, channels c, repeats n, first stride s)``
before the width multiplier: MobileNetV2's table truncated after the
96-channel stage (a 3 x 3 map for a 48 px crop) with one block per stage. On
CPU a depthwise convolution costs about 0.1 ms of fixed overhead per call
whatever its size, so the block count, not the MACs, sets the latency."""


def make_divisible(channels: float, divisor: int = 8) -> int:
    """MobileNetV2's channel rounding: nearest multiple of ``divisor``, never
    below ``divisor`` nor more than 10 % below ``channels``."""
    rounded = max(divisor, int(channels + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * channels:
        rounded += divisor
    return rounded


@dataclass(frozen=True)
class CameraEncoderConfig:
    """Camera encoder hyper-parameters."""

    crop_size_px: int = 48
    """Side of the square RoI crop fed to the encoder, pixels, in [16, 256]."""
    width_multiplier: float = 0.5
    """MobileNetV2 width multiplier on every stage's channels, in (0, 2]."""
    stem_channels: int = 32
    """Stem channels before the multiplier, in [8, 128]."""
    last_channels: int = 256
    """Channels of the final 1 x 1 conv (not scaled down), in [16, 2048]."""
    blocks: tuple[tuple[int, int, int, int], ...] = DEFAULT_BLOCKS
    """Stages ``(t, c, n, s)``: expansion >= 1, channels >= 1, repeats >= 1, stride 1 or 2."""
    norm_groups: int = 8
    """GroupNorm groups (reduced to a divisor of each layer's channels), in [1, 64]."""
    head: LatentHeadConfig = field(default_factory=LatentHeadConfig)
    """The Gaussian head (latent dimension 4, Cholesky floor, off-diagonal bound)."""

    def __post_init__(self) -> None:
        if not 16 <= self.crop_size_px <= 256:
            raise ConfigError(
                f"CameraEncoderConfig.crop_size_px must lie in [16, 256], got {self.crop_size_px}"
            )
        if not 0.0 < self.width_multiplier <= 2.0:
            raise ConfigError(
                "CameraEncoderConfig.width_multiplier must lie in (0, 2], "
                f"got {self.width_multiplier}"
            )
        if not 8 <= self.stem_channels <= 128:
            raise ConfigError(
                f"CameraEncoderConfig.stem_channels must lie in [8, 128], got {self.stem_channels}"
            )
        if not 16 <= self.last_channels <= 2048:
            raise ConfigError(
                "CameraEncoderConfig.last_channels must lie in [16, 2048], "
                f"got {self.last_channels}"
            )
        if not 1 <= self.norm_groups <= 64:
            raise ConfigError(
                f"CameraEncoderConfig.norm_groups must lie in [1, 64], got {self.norm_groups}"
            )
        if len(self.blocks) == 0:
            raise ConfigError("CameraEncoderConfig.blocks must hold at least one stage")
        for stage in self.blocks:
            if len(stage) != 4:
                raise ConfigError(
                    f"CameraEncoderConfig.blocks stages must be (t, c, n, s), got {stage}"
                )
            t, c, n, s = stage
            if t < 1 or c < 1 or n < 1 or s not in (1, 2):
                raise ConfigError(
                    "CameraEncoderConfig.blocks stage needs t >= 1, c >= 1, n >= 1, "
                    f"s in {{1, 2}}, got {stage}"
                )
        strides = 2 * math.prod(s for *_, s in self.blocks)
        if self.crop_size_px < strides:
            raise ConfigError(
                f"CameraEncoderConfig.crop_size_px must be >= the total stride {strides}, "
                f"got {self.crop_size_px}"
            )

    @property
    def latent_dim(self) -> int:
        return self.head.latent_dim


def _group_norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(groups, channels), channels)


def _conv_norm_act(
    c_in: int, c_out: int, kernel: int, stride: int, groups: int, norm_groups: int
) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, groups=groups, bias=False),
        _group_norm(c_out, norm_groups),
        nn.ReLU6(inplace=True),
    )


class InvertedResidual(nn.Module):
    """(B, c_in, H, W) -> (B, c_out, H / stride, W / stride)."""

    def __init__(self, c_in: int, c_out: int, stride: int, expansion: int, norm_groups: int):
        super().__init__()
        hidden = c_in * expansion
        self.use_residual = stride == 1 and c_in == c_out
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(_conv_norm_act(c_in, hidden, 1, 1, 1, norm_groups))
        layers.append(_conv_norm_act(hidden, hidden, 3, stride, hidden, norm_groups))
        # Linear bottleneck: no activation after the projection (Sandler et al. Sec. 3.2).
        project_norm = _group_norm(c_out, norm_groups)
        layers += [nn.Conv2d(hidden, c_out, 1, bias=False), project_norm]
        self.body = nn.Sequential(*layers)
        if self.use_residual:
            # Zero-init the last norm's scale so a fresh residual block is the
            # identity: trains stably from scratch without pretrained weights.
            nn.init.zeros_(project_norm.weight)

    def forward(self, x: Tensor) -> Tensor:
        out = self.body(x)
        return x + out if self.use_residual else out


class CameraEncoder(nn.Module):
    """RoI crops (B, 3, S, S), RGB in [0, 1] -> :class:`GaussianLatent`
    (``mu`` (B, 4), ``chol`` (B, 4, 4))."""

    def __init__(self, config: CameraEncoderConfig | None = None) -> None:
        super().__init__()
        self.config = config or CameraEncoderConfig()
        cfg = self.config
        width = cfg.width_multiplier
        c_in = make_divisible(cfg.stem_channels * width)
        layers: list[nn.Module] = [_conv_norm_act(3, c_in, 3, 2, 1, cfg.norm_groups)]
        for t, c, n, s in cfg.blocks:
            c_out = make_divisible(c * width)
            for i in range(n):
                layers.append(InvertedResidual(c_in, c_out, s if i == 0 else 1, t, cfg.norm_groups))
                c_in = c_out
        layers.append(_conv_norm_act(c_in, cfg.last_channels, 1, 1, 1, cfg.norm_groups))
        self.features = nn.Sequential(*layers)
        self.head = GaussianHead(cfg.last_channels, cfg.head)

    def forward(self, crops: Tensor) -> GaussianLatent:
        s = self.config.crop_size_px
        if crops.ndim != 4 or crops.shape[1:] != (3, s, s):
            raise ValueError(f"crops must be (B, 3, {s}, {s}), got {tuple(crops.shape)}")
        x = (crops - 0.5) * 4.0  # (B, 3, S, S), about unit scale for the stem
        x = self.features(x)  # (B, C_last, S/16, S/16)
        x = x.mean(dim=(2, 3))  # (B, C_last)
        return self.head(x)
