"""Training: overfitting a tiny set, determinism, bitwise resume, logs, input checks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import detector.training.train as train_module
from detector.boxes.geometry import alpha_from_box, boxes_to_corners, corners_to_bbox2d
from detector.frames import Calibration, Frame, FrameMeta, ObjectLabels
from detector.io.checkpoint import config_from_dict, load_checkpoint
from detector.io.kitti import write_frame, write_split
from detector.model.camera_encoder import CameraEncoderConfig
from detector.model.decoder import DecoderConfig
from detector.model.mcff_net import ModelConfig
from detector.model.pointnet import PointNetConfig
from detector.proposals.proposal_net import ProposalNetConfig
from detector.training.loss import LossConfig
from detector.training.roi_samples import RoiSampleConfig
from detector.training.train import DataFolderError, TrainConfig, train
from detector.training.training_log import LOG_COLUMNS, read_log

HW = (96, 320)
CALIB = Calibration(
    P2=np.array([[160.0, 0, 160, 0], [0, 160.0, 48, 0], [0, 0, 1, 0]]),
    R0_rect=np.eye(3),
    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]),
)


def synthetic_frame(frame_id: str, rng: np.random.Generator) -> Frame:
    """Two or three cars on a flat road: coloured 2D boxes and points inside the 3D boxes."""
    n = int(rng.integers(2, 4))
    boxes = np.c_[
        rng.uniform(1.4, 1.6, n),
        rng.uniform(1.5, 1.8, n),
        rng.uniform(3.6, 4.4, n),
        np.linspace(-4.0, 4.0, n) + rng.uniform(-0.5, 0.5, n),
        np.full(n, 1.73),
        rng.uniform(8.0, 22.0, n),
        rng.uniform(-np.pi, np.pi, n),
    ]
    bbox = corners_to_bbox2d(boxes_to_corners(boxes), CALIB.P2, HW)
    image = rng.integers(60, 100, (*HW, 3)).astype(np.uint8)
    for i, (left, top, right, bottom) in enumerate(bbox.astype(int)):
        image[top : bottom + 1, left : right + 1] = (220, 60 + 60 * i, 50)
    parts = [np.c_[rng.uniform(2, 30, 1500), rng.uniform(-10, 10, 1500), np.full(1500, -1.73)]]
    for h, w, length, x, y, z, ry in boxes:
        local = rng.uniform(-0.5, 0.5, (80, 3)) * [length, h, w] - [0, 0.5 * h, 0]
        c, s = np.cos(ry), np.sin(ry)
        cam = np.c_[
            c * local[:, 0] + s * local[:, 2], local[:, 1], -s * local[:, 0] + c * local[:, 2]
        ]
        parts.append(CALIB.rect_to_lidar(cam + [x, y, z]))
    xyz = np.concatenate(parts)
    labels = ObjectLabels(
        type=np.array(["Car"] * n),
        truncated=np.zeros(n),
        occluded=np.zeros(n, np.int64),
        alpha=alpha_from_box(boxes),
        bbox=bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
    )
    points = np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)
    meta = FrameMeta(lidar_hits=(80,) * n, image_scale=HW[0] / 375)
    return Frame(frame_id, image, points, CALIB, labels, meta)


def write_dataset(root: Path, frames: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    ids = [f"{i:06d}" for i in range(frames)]
    for frame_id in ids:
        write_frame(root, synthetic_frame(frame_id, rng))
    write_split(root, "train", ids)
    write_split(root, "calib", [])
    write_split(root, "test", [])
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data"), frames=4)


TINY = TrainConfig(
    epochs=3,
    batch_size=16,
    learning_rate=3e-3,
    proposal_epochs=1,
    num_threads=1,
    tensorboard=False,
    model=ModelConfig(
        camera=CameraEncoderConfig(
            crop_size_px=16,
            width_multiplier=0.25,
            stem_channels=8,
            last_channels=16,
            blocks=((1, 8, 1, 1), (2, 16, 1, 2)),
            norm_groups=4,
        ),
        pointnet=PointNetConfig(num_points=16, mlp_channels=(16, 32), head_channels=(32,)),
        decoder=DecoderConfig(hidden=32),
    ),
    proposal_net=ProposalNetConfig(widths=(8, 8, 8, 8), batch_size=4),
    samples=RoiSampleConfig(jitter_copies=3, negatives_per_frame=3),
)


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["models"]["mcff"]


def assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_overfit_drives_the_loss_down_and_coverage_up(data: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, epochs=14, batch_size=8, learning_rate=5e-3)
    summary = train(data, tmp_path / "fit.pt", config, progress=False)
    rows = read_log(summary.log_csv)
    assert [r["epoch"] for r in rows] == list(range(1, 15))
    first, last = rows[0], rows[-1]
    assert last["total"] < 0.5 * first["total"]
    assert last["smooth_l1"] < 0.85 * first["smooth_l1"]
    assert min(r["score_bce"] for r in rows[-3:]) < first["score_bce"] - 0.1
    # Coverage starts far below the target and approaches it.
    target = config.loss.p
    assert first["interval_coverage"] < 0.4
    assert abs(last["interval_coverage"] - target) < 0.1
    assert summary.final == pytest.approx(rows[-1], rel=1e-12)
    assert summary.epochs_run == 14


def test_resume_after_interruption_equals_an_uninterrupted_run(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    full = train(data, tmp_path / "full.pt", TINY, progress=False)

    saves = []
    real_save = train_module.save_checkpoint

    def save_then_stop(*args: object, **kwargs: object) -> Path:
        path = real_save(*args, **kwargs)  # type: ignore[arg-type]
        saves.append(path)
        if len(saves) == 2:  # after the proposal stage (epoch 0) and epoch 1
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(train_module, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "cut.pt", TINY, progress=False)
    monkeypatch.setattr(train_module, "save_checkpoint", real_save)
    assert load_checkpoint(tmp_path / "cut.pt")["training"]["epoch"] == 1

    resumed = train(data, tmp_path / "cut.pt", TINY, resume=True, progress=False)
    assert resumed.epochs_run == 2
    assert_same_weights(weights(full.checkpoint), weights(resumed.checkpoint))
    a, b = read_log(full.log_csv), read_log(resumed.log_csv)
    timing = {"seconds", "samples_per_s"}
    assert [{k: v for k, v in r.items() if k not in timing} for r in a] == [
        {k: v for k, v in r.items() if k not in timing} for r in b
    ]
    # A finished run resumes to nothing.
    again = train(data, tmp_path / "cut.pt", TINY, resume=True, progress=False)
    assert again.epochs_run == 0
    assert_same_weights(weights(full.checkpoint), weights(again.checkpoint))


def test_same_seed_same_weights_other_seed_differs(data: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, epochs=1)
    before = torch.random.get_rng_state()
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    a = train(data, tmp_path / "a.pt", config, progress=False)
    b = train(data, tmp_path / "b.pt", config, progress=False)
    c = train(data, tmp_path / "c.pt", dataclasses.replace(config, seed=1), progress=False)
    assert_same_weights(weights(a.checkpoint), weights(b.checkpoint))
    wa, wc = weights(a.checkpoint), weights(c.checkpoint)
    assert any(not torch.equal(wa[k], wc[k]) for k in wa)
    # The caller's global torch state is left as it was.
    assert torch.equal(torch.random.get_rng_state(), before)
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic


def test_checkpoint_and_csv_contents(data: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(
        TINY,
        epochs=2,
        model=dataclasses.replace(TINY.model, modalities="lidar"),
        loss=LossConfig(nmi_override=0.5),
        tensorboard=True,
    )
    summary = train(data, tmp_path / "run" / "model.pt", config, progress=False)
    assert summary.log_csv == tmp_path / "run" / "model_log.csv"
    header = summary.log_csv.read_text().splitlines()[0].split(",")
    assert tuple(header) == LOG_COLUMNS
    rows = read_log(summary.log_csv)
    assert len(rows) == 2
    # LiDAR only: one branch, so MI and NMI are 0 whatever the override.
    assert all(r["nmi_mean"] == 0.0 for r in rows)
    assert all(0.0 <= r["interval_coverage"] <= 1.0 for r in rows)
    state = load_checkpoint(summary.checkpoint)
    assert set(state["configs"]) == {"model", "proposal_net", "lidar", "loss", "train"}
    assert set(state["models"]) == {"mcff", "proposal_net"}
    assert set(state["training"]) >= {
        "epoch",
        "optimizer",
        "torch_rng_state",
        "history",
        "proposal_history",
    }
    assert {"command", "seed", "data_dir", "package_version"} <= set(state["meta"])
    assert state["training"]["epoch"] == 2
    assert config_from_dict(TrainConfig, state["configs"]["train"]) == config
    assert config_from_dict(ModelConfig, state["configs"]["model"]).modalities == "lidar"
    assert list((tmp_path / "run" / "model_tb").glob("events.out.tfevents.*"))


def test_resume_with_another_config_names_the_difference(data: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, epochs=1)
    train(data, tmp_path / "r.pt", config, progress=False)
    with pytest.raises(ValueError, match="learning_rate"):
        train(
            data,
            tmp_path / "r.pt",
            dataclasses.replace(config, learning_rate=1e-4),
            resume=True,
            progress=False,
        )


def test_bad_data_folders_fail_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "out.pt"
    with pytest.raises(DataFolderError, match="does not exist"):
        train(tmp_path / "missing", out, TINY, progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFolderError, match="no training/"):
        train(tmp_path / "empty", out, TINY, progress=False)
    root = write_dataset(tmp_path / "d", frames=1)
    (root / "ImageSets" / "train.txt").unlink()
    with pytest.raises(DataFolderError, match="train.txt"):
        train(root, out, TINY, progress=False)
    write_split(root, "train", [])
    with pytest.raises(DataFolderError, match="split is empty"):
        train(root, out, TINY, progress=False)
    write_split(root, "train", ["000000"])
    (root / "training" / "label_2" / "000000.txt").unlink()
    with pytest.raises(DataFolderError, match="000000 lacks"):
        train(root, out, TINY, progress=False)
    assert not out.exists()


def test_unwritable_out_path_is_refused(data: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="cannot create its folder"):
        train(data, blocker / "model.pt", TINY, progress=False)
    with pytest.raises(ValueError, match="is a folder"):
        train(data, tmp_path, TINY, progress=False)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"epochs": 0}, "epochs"),
        ({"batch_size": 1}, "batch_size"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"weight_decay": -1.0}, "weight_decay"),
        ({"score_weight": float("nan")}, "score_weight"),
        ({"proposal_epochs": 0}, "proposal_epochs"),
        ({"num_threads": 0}, "num_threads"),
        ({"seed": -1}, "seed"),
        ({"grad_clip_norm": 0.0}, "grad_clip_norm"),
        ({"min_lr_fraction": 2.0}, "min_lr_fraction"),
        ({"epochs": 2.5}, "epochs"),
        ({"model": "fusion"}, "model"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
        TrainConfig(**kwargs)  # type: ignore[arg-type]


def test_cli_style_construction() -> None:
    config = TrainConfig(
        epochs=5,
        seed=3,
        model=ModelConfig(modalities="camera"),
        loss=LossConfig(nmi_override=0.5),
    )
    assert config.model.modalities == "camera" and config.loss.nmi_override == 0.5


def test_learning_rate_schedule_closed_form() -> None:
    config = TrainConfig(learning_rate=1e-3, min_lr_fraction=0.1)
    assert train_module.learning_rate(config, 0, 100) == pytest.approx(1e-3)
    assert train_module.learning_rate(config, 50, 100) == pytest.approx(1e-3 * 0.55)
    assert train_module.learning_rate(config, 100, 100) == pytest.approx(1e-4)
