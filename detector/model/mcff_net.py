"""The MCFF network: two Gaussian encoders, their product, and the box decoder.

Paper Sec. III, restated in docs/design.md §2: the camera branch (MobileNetV2-style, on
the RoI crop) and the LiDAR branch (PointNet, on the frustum points) each emit
a 4D Gaussian latent; :func:`detector.model.fusion.gaussian_product` fuses them
(eq. 1) and gives MI / NMI in bits (eqs. 2-4); the decoder maps the latent
``z`` (a sample in training, the mean at inference) and the proposal geometry
to mean and quantile corners.

``modalities`` selects the ablations: ``"camera"`` or ``"lidar"``
use one branch (the joint is that branch; MI = NMI = 0).

:meth:`MCFFNet.frozen` is the inference copy the detector runs: the branches and
the decoder as frozen TorchScript graphs (:mod:`detector.model.frozen`), the fusion
eager (its eigenvalue fallback is data-dependent control flow).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import torch
from torch import nn

from detector.errors import ConfigError
from detector.model.camera_encoder import CameraEncoder, CameraEncoderConfig
from detector.model.decoder import BoxDecoder, DecoderConfig, DecoderOutput
from detector.model.frozen import FrozenBranch, freeze
from detector.model.fusion import FusionOutput, GaussianLatent, gaussian_product, sample_latent
from detector.model.pointnet import PointNet, PointNetConfig
from detector.model.roi import RoiBatch

Modalities = Literal["fusion", "camera", "lidar"]
MODALITIES: tuple[str, ...] = ("fusion", "camera", "lidar")


@dataclass(frozen=True)
class ModelConfig:
    """The whole network."""

    camera: CameraEncoderConfig = field(default_factory=CameraEncoderConfig)
    pointnet: PointNetConfig = field(default_factory=PointNetConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    modalities: Modalities = "fusion"
    """Which branches feed the latent: ``"fusion"``, ``"camera"`` or ``"lidar"``."""

    def __post_init__(self) -> None:
        if self.modalities not in MODALITIES:
            raise ConfigError(
                f"ModelConfig.modalities must be one of {MODALITIES}, got {self.modalities!r}"
            )


class MCFFOutput(NamedTuple):
    """``decoder`` the boxes and quantile corners; ``fusion`` the joint latent
    and its information terms; ``z`` (B, 4) the latent the decoder saw."""

    decoder: DecoderOutput
    fusion: FusionOutput
    z: torch.Tensor


class MCFFNet(nn.Module):
    """:class:`RoiBatch` -> :class:`MCFFOutput`."""

    # nn.Module, not the eager classes: frozen() puts graphs in their place.
    camera: nn.Module
    lidar: nn.Module
    decoder: nn.Module

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.camera = CameraEncoder(self.config.camera)
        self.lidar = PointNet(self.config.pointnet)
        self.decoder = BoxDecoder(self.config.decoder)

    def forward(self, batch: RoiBatch, generator: torch.Generator | None = None) -> MCFFOutput:
        latents = []
        if self.config.modalities in ("fusion", "camera"):
            latents.append(self.camera(batch.crops))
        if self.config.modalities in ("fusion", "lidar"):
            latents.append(self.lidar(batch.points, batch.mask))
        fusion = gaussian_product(latents)
        z = sample_latent(fusion, generator=generator, training=self.training)  # (B, 4)
        decoded = self.decoder(z, batch.geometry, batch.centroid, batch.angle)
        return MCFFOutput(decoded, fusion, z)

    def frozen(self) -> MCFFNet:
        """An eval-mode copy whose used branches and decoder run as frozen graphs.

        Bit-identical outputs on CPU, less dispatch per frame; for inference only
        (the copy does not follow later changes to ``self``). Raises
        :class:`~detector.model.frozen.FreezeError` where a graph cannot be made.
        """
        copy = MCFFNet(self.config)
        copy.load_state_dict(self.state_dict())
        copy.eval()
        cfg = self.config
        # Two example objects, the second with an empty frustum; values from a
        # private generator (the trace is of the ops, not of these numbers).
        gen = torch.Generator().manual_seed(0)
        crop, n = cfg.camera.crop_size_px, cfg.pointnet.num_points
        mask = torch.rand(2, n, generator=gen) < 0.5
        mask[1] = False
        if cfg.modalities in ("fusion", "camera"):
            crops = torch.rand(2, 3, crop, crop, generator=gen)
            copy.camera = FrozenBranch(freeze(copy.camera, (crops,)), GaussianLatent)
        if cfg.modalities in ("fusion", "lidar"):
            points = torch.randn(2, n, cfg.pointnet.in_channels, generator=gen)
            copy.lidar = FrozenBranch(freeze(copy.lidar, (points, mask)), GaussianLatent)
        decoder_inputs = (
            torch.rand(2, cfg.camera.latent_dim, generator=gen) * 2.0,
            torch.randn(2, cfg.decoder.geometry_features, generator=gen),
            torch.randn(2, 3, generator=gen),
            torch.randn(2, generator=gen),
        )
        copy.decoder = FrozenBranch(freeze(copy.decoder, decoder_inputs), DecoderOutput)
        return copy
