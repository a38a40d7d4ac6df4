"""The MCFF network: two Gaussian encoders, their product, and the box decoder.

Paper Sec. III, restated in SPEC 2: the camera branch (MobileNetV2-style, on
the RoI crop) and the LiDAR branch (PointNet, on the frustum points) each emit
a 4D Gaussian latent; :func:`detector.fusion.gaussian_product` fuses them
(eq. 1) and gives MI / NMI in bits (eqs. 2-4); the decoder maps the latent
``z`` (a sample in training, the mean at inference) and the proposal geometry
to mean and quantile corners.

``modalities`` selects the ablations of issue 4: ``"camera"`` or ``"lidar"``
use one branch (the joint is that branch; MI = NMI = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import torch
from torch import nn

from detector.camera_encoder import CameraEncoder, CameraEncoderConfig
from detector.decoder import BoxDecoder, DecoderConfig, DecoderOutput
from detector.fusion import FusionOutput, gaussian_product, sample_latent
from detector.pointnet import PointNet, PointNetConfig
from detector.roi import RoiBatch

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
            raise ValueError(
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
