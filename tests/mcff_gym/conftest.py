"""Shared fixtures of the MCFFDrive-v0 tests: an untrained detector checkpoint.

Until a trained default checkpoint ships, the detector-in-the-loop tests run
an untrained MCFF network (small, seeded) with a coordinate-wise calibrator
fitted on synthetic intervals, written with ``detector.checkpoint.save_checkpoint``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="session")
def untrained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of a small untrained MCFF checkpoint with a ``"coordinate"`` calibrator."""
    import torch

    from detector.camera_encoder import CameraEncoderConfig
    from detector.checkpoint import save_checkpoint
    from detector.conformal import BoxwiseCQR, CoordinateCQR
    from detector.lidar_proposals import LidarProposalConfig
    from detector.model import MCFFNet, ModelConfig
    from detector.pointnet import PointNetConfig
    from detector.proposal_net import ProposalNet, ProposalNetConfig

    torch.manual_seed(0)  # a test entry point: the untrained weights are fixed
    model_config = ModelConfig(
        camera=CameraEncoderConfig(crop_size_px=32, width_multiplier=0.25, last_channels=64),
        pointnet=PointNetConfig(num_points=64, mlp_channels=(16, 32), head_channels=(32,)),
    )
    proposal_config = ProposalNetConfig(widths=(8, 8, 16, 16))
    rng = np.random.default_rng(0)
    y = rng.normal(size=(60, 8, 3))
    lower, upper = y - rng.uniform(0.1, 1.0, y.shape), y + rng.uniform(0.1, 1.0, y.shape)
    calibrators = {
        "coordinate": CoordinateCQR(alpha=0.1).fit(lower, upper, y).state_dict(),
        "boxwise": BoxwiseCQR(alpha=0.1).fit(lower, upper, y).state_dict(),
    }
    path = tmp_path_factory.mktemp("checkpoint") / "untrained.pt"
    save_checkpoint(
        path,
        configs={
            "model": model_config,
            "proposal_net": proposal_config,
            "lidar": LidarProposalConfig(),
        },
        models={
            "mcff": MCFFNet(model_config).state_dict(),
            "proposal_net": ProposalNet(proposal_config).state_dict(),
        },
        calibrators=calibrators,
        meta={"note": "untrained, for tests"},
    )
    return path
