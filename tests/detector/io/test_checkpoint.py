"""Checkpoint round trips and the errors that name the file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from detector.conformal.calibrators import CoordinateCQR, load_calibrator
from detector.io.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    config_from_dict,
    config_to_dict,
    config_with,
    load_checkpoint,
    save_checkpoint,
)
from detector.model.mcff_net import MCFFNet, ModelConfig
from detector.model.pointnet import PointNetConfig
from detector.training.train import TrainConfig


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


def test_config_with_replaces_nested_fields_and_leaves_the_original():
    base = TrainConfig()
    blocks = [[1, 16, 1, 1], [6, 24, 1, 2], [6, 32, 1, 2]]
    changed = config_with(
        base,
        {
            "model.camera.crop_size_px": 32,
            "model.camera": {"blocks": blocks},  # a dict stands for the paths below it
            "proposal_net.widths": [8, 16, 24, 32],
            "learning_rate": 1,  # an int where a float is declared
        },
    )
    assert changed.model.camera.crop_size_px == 32
    assert changed.model.camera.blocks == ((1, 16, 1, 1), (6, 24, 1, 2), (6, 32, 1, 2))
    assert changed.proposal_net.widths == (8, 16, 24, 32)
    assert changed.learning_rate == 1.0 and isinstance(changed.learning_rate, float)
    # Everything else is the base's, and the base is untouched.
    assert changed.model.pointnet == base.model.pointnet
    assert (
        dataclasses.replace(
            changed,
            model=base.model,
            proposal_net=base.proposal_net,
            learning_rate=base.learning_rate,
        )
        == base
    )
    assert base.model.camera.crop_size_px == 48
    assert config_with(base, {}) == base


def test_config_with_checks_related_fields_together():
    # Deeper blocks (total stride 32) need a crop of at least 32 px: from a 16 px
    # crop, both changes must reach __post_init__ at once.
    small = config_with(TrainConfig(), {"model.camera.crop_size_px": 16})
    deeper = [list(b) for b in small.model.camera.blocks] + [[6, 128, 1, 2]]
    config = config_with(small, {"model.camera.blocks": deeper, "model.camera.crop_size_px": 32})
    assert config.model.camera.crop_size_px == 32 and len(config.model.camera.blocks) == 6
    with pytest.raises(ValueError, match="crop_size_px must be >= the total stride 32, got 16"):
        config_with(small, {"model.camera.blocks": deeper})


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"model.camera.crop": 32}, r"model.camera has no field 'crop' \(fields: blocks, "),
        ({"model.camera.crop_size_px": 8}, r"crop_size_px must lie in \[16, 256\], got 8"),
        ({"model.camera.crop_size_px": "big"}, "crop_size_px must be of type int, got 'big'"),
        ({"model.camera.crop_size_px": 32.0}, "crop_size_px must be of type int, got 32.0"),
        ({"model.camera.crop_size_px": True}, "crop_size_px must be of type int, got True"),
        ({"tensorboard": 1}, "tensorboard must be of type bool, got 1"),
        ({"model.modalities": "radar"}, r"modalities must be one of \('fusion', "),
        ({"model.camera.blocks": 5}, "blocks must be a list, got 5"),
        ({"epochs.value": 3}, "TrainConfig.epochs is not a config"),
        ({"model.camera": 3}, "model.camera is a config: set its fields"),
        ({"epochs": 3, "": 1}, "TrainConfig has no field ''"),
        ({"seed": 1, "model": {"modalities": "lidar"}, "model.modalities": "camera"}, "twice"),
    ],
)
def test_config_with_rejects_bad_overrides_by_name(overrides, message):
    with pytest.raises(ValueError, match=message):
        config_with(TrainConfig(), overrides)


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
