"""Checkpoint round trips and the errors that name the file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    config_from_dict,
    config_to_dict,
    load_checkpoint,
    save_checkpoint,
)
from detector.conformal import CoordinateCQR, load_calibrator
from detector.model import MCFFNet, ModelConfig
from detector.pointnet import PointNetConfig


def test_configs_round_trip_through_dicts_with_nested_dataclasses():
    config = ModelConfig(
        pointnet=PointNetConfig(num_points=64, mlp_channels=(8, 16)), modalities="lidar"
    )
    again = config_from_dict(ModelConfig, config_to_dict(config))
    assert again == config
    # Lists (e.g. from JSON) become the tuples the dataclass declares.
    data = config_to_dict(config)
    data["pointnet"]["mlp_channels"] = [8, 16]
    assert config_from_dict(ModelConfig, data) == config


def test_unknown_config_fields_are_rejected_by_name():
    data = config_to_dict(ModelConfig())
    data["decoder"]["hiden"] = 3
    with pytest.raises(CheckpointError, match="hiden"):
        config_from_dict(ModelConfig, data)


def test_model_and_calibrator_round_trip(tmp_path):
    torch.manual_seed(0)
    model = MCFFNet()
    rng = np.random.default_rng(0)
    lower = rng.normal(size=(50, 24))
    y = lower + rng.uniform(0, 2, (50, 24))
    calibrator = CoordinateCQR(alpha=0.1).fit(lower, lower + 1, y)
    path = save_checkpoint(
        tmp_path / "c.pt",
        configs={"model": ModelConfig()},
        models={"mcff": model.state_dict()},
        calibrators={"coordinate": calibrator.state_dict()},
        meta={"seed": 0},
    )
    payload = load_checkpoint(path)
    again = MCFFNet(config_from_dict(ModelConfig, payload["configs"]["model"]))
    again.load_state_dict(payload["models"]["mcff"])
    for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    restored = load_calibrator(payload["calibrators"]["coordinate"])
    np.testing.assert_array_equal(
        restored.apply(lower, lower + 1)[0], calibrator.apply(lower, lower + 1)[0]
    )


def test_missing_corrupt_and_incompatible_files_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="nothere.pt"):
        load_checkpoint(tmp_path / "nothere.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt.*corrupt"):
        load_checkpoint(bad)
    old = tmp_path / "old.pt"
    save_checkpoint(old, configs={}, models={})
    payload = torch.load(old, weights_only=True)
    payload["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, old)
    with pytest.raises(CheckpointError, match="old.pt.*version"):
        load_checkpoint(old)
    other = tmp_path / "other.pt"
    torch.save({"state": 1}, other)
    with pytest.raises(CheckpointError, match="not an MCFF"):
        load_checkpoint(other)
