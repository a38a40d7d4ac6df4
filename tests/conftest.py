"""Fixtures shared by every test package: untrained detector checkpoints.

The detector-in-the-loop tests (inference, calibration, the CLI, the env,
the demo) need a checkpoint but not a trained one: an untrained, seeded MCFF
network written with ``detector.io.checkpoint.save_checkpoint`` exercises the
same code paths in a fraction of the time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

WriteCheckpoint = Callable[..., Path]


def _write_untrained(path: Path, *, small: bool = False, calibrators: Sequence[str] = ()) -> Path:
    import torch

    from detector.conformal.calibrators import BoxwiseCQR, CoordinateCQR
    from detector.io.checkpoint import save_checkpoint
    from detector.model.camera_encoder import CameraEncoderConfig
    from detector.model.mcff_net import MCFFNet, ModelConfig
    from detector.model.pointnet import PointNetConfig
    from detector.proposals.lidar import LidarProposalConfig
    from detector.proposals.proposal_net import ProposalNet, ProposalNetConfig

    model_config, proposal_config = ModelConfig(), ProposalNetConfig()
    if small:
        model_config = ModelConfig(
            camera=CameraEncoderConfig(crop_size_px=32, width_multiplier=0.25, last_channels=64),
            pointnet=PointNetConfig(num_points=64, mlp_channels=(16, 32), head_channels=(32,)),
        )
        proposal_config = ProposalNetConfig(widths=(8, 8, 16, 16))
    rng = np.random.default_rng(0)
    y = rng.normal(size=(60, 8, 3))
    lower, upper = y - rng.uniform(0.1, 1.0, y.shape), y + rng.uniform(0.1, 1.0, y.shape)
    kinds = {"coordinate": CoordinateCQR, "boxwise": BoxwiseCQR}
    torch.manual_seed(0)  # a test is an entry point: module initialisation uses the global RNG
    save_checkpoint(
        path,
        configs={
            "model": model_config,
            "proposal_net": proposal_config,
            "lidar": LidarProposalConfig(),
        },
        models={
            "mcff": MCFFNet(model_config).state_dict(),
            "proposal_net": ProposalNet(
                proposal_config, generator=torch.Generator().manual_seed(0)
            ).state_dict(),
        },
        calibrators={k: kinds[k](alpha=0.1).fit(lower, upper, y).state_dict() for k in calibrators},
        meta={"note": "untrained, for tests"},
    )
    return path


@pytest.fixture(scope="session")
def write_untrained_checkpoint() -> WriteCheckpoint:
    """``write(path, small=False, calibrators=()) -> path``: an untrained checkpoint."""
    return _write_untrained


@pytest.fixture(scope="session")
def untrained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small untrained checkpoint with ``coordinate`` and ``boxwise`` calibrators."""
    path = tmp_path_factory.mktemp("checkpoint") / "untrained.pt"
    return _write_untrained(path, small=True, calibrators=("coordinate", "boxwise"))
