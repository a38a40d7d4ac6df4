"""RoI training samples: labels, IoU rules, targets, determinism, config checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import alpha_from_box, boxes_to_corners, corners_to_bbox2d
from detector.boxes.iou import iou_2d
from detector.frames import Calibration, Frame, FrameMeta, ObjectLabels
from detector.model.camera_encoder import CameraEncoderConfig
from detector.model.mcff_net import ModelConfig
from detector.model.pointnet import PointNetConfig
from detector.model.roi import build_roi_batch, non_ground_points
from detector.proposals.lidar import LidarProposalConfig
from detector.training.roi_samples import (
    RoiSampleConfig,
    build_samples,
    jitter_boxes,
    lidar_hits,
    trained_rows,
)

HW = (128, 416)
MODEL = ModelConfig(
    camera=CameraEncoderConfig(crop_size_px=32), pointnet=PointNetConfig(num_points=32)
)
LIDAR = LidarProposalConfig()

# LiDAR (x fwd, y left, z up) at the camera's origin -> camera (x right, y down, z fwd).
CALIB = Calibration(
    P2=np.array([[200.0, 0, 208, 0], [0, 200.0, 64, 0], [0, 0, 1, 0]]),
    R0_rect=np.eye(3),
    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]),
)


def make_frame(
    boxes: np.ndarray,
    rng: np.random.Generator,
    types: list[str] | None = None,
    occluded: list[int] | None = None,
    points_per_car: int = 120,
    meta_hits: bool = True,
) -> Frame:
    """A frame with cars ``boxes`` (N, 7) on a flat road 1.73 m below the sensor."""
    n = len(boxes)
    corners = boxes_to_corners(boxes)
    bbox = corners_to_bbox2d(corners, CALIB.P2, HW)
    image = np.full((*HW, 3), 90, np.uint8)
    for i, (left, top, right, bottom) in enumerate(bbox.astype(int)):
        image[top : bottom + 1, left : right + 1] = (200, 40 + 50 * i, 40)
    # Ground points, then points inside each car (camera frame -> LiDAR frame).
    ground = np.c_[rng.uniform(2, 40, 3000), rng.uniform(-12, 12, 3000), np.full(3000, -1.73)]
    parts = [ground]
    for box in boxes:
        h, w, length, x, y, z, ry = box
        local = rng.uniform(-0.5, 0.5, (points_per_car, 3)) * [length, h, w]
        local[:, 1] -= 0.5 * h
        c, s = np.cos(ry), np.sin(ry)
        cam = np.c_[
            c * local[:, 0] + s * local[:, 2], local[:, 1], -s * local[:, 0] + c * local[:, 2]
        ]
        parts.append(CALIB.rect_to_lidar(cam + [x, y, z]))
    xyz = np.concatenate(parts)
    points = np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)
    labels = ObjectLabels(
        type=np.array(types or ["Car"] * n),
        truncated=np.zeros(n),
        occluded=np.array(occluded or [0] * n),
        alpha=alpha_from_box(boxes),
        bbox=bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
    )
    meta = FrameMeta(lidar_hits=(points_per_car,) * n) if meta_hits else None
    return Frame("000000", image, points, CALIB, labels, meta)


CARS = np.array(
    [
        [1.5, 1.6, 3.9, -3.0, 1.73, 12.0, 0.3],
        [1.5, 1.7, 4.2, 3.5, 1.73, 18.0, -1.2],
        [1.4, 1.6, 3.8, 0.5, 1.73, 25.0, 1.6],
    ]
)


def test_positives_overlap_their_gt_and_targets_are_its_corners() -> None:
    rng = np.random.default_rng(0)
    frames = [make_frame(CARS, rng), make_frame(CARS[:2] + [0, 0, 0, 0.5, 0, 3, 0], rng)]
    config = RoiSampleConfig(jitter_copies=5, negatives_per_frame=6)
    samples = build_samples(frames, MODEL, LIDAR, config, np.random.default_rng(1), False)
    for k, frame in enumerate(frames):
        assert frame.labels is not None
        rows = samples.frame_index == k
        pos = (rows & samples.positive).numpy()
        neg = (rows & ~samples.positive).numpy()
        assert pos.sum() == 5 * len(frame.labels)
        assert neg.sum() == 6
        iou = iou_2d(samples.boxes[pos].double().numpy(), frame.labels.bbox)
        best = iou.argmax(axis=1)
        assert np.all(iou.max(axis=1) >= 0.5 - 1e-6)
        np.testing.assert_allclose(samples.iou[pos].numpy(), iou.max(axis=1), atol=1e-5)
        # Not every copy is the exact box: the jitter is real.
        assert np.mean(iou.max(axis=1) < 0.999) > 0.5
        expected = boxes_to_corners(frame.labels.boxes)[best]
        np.testing.assert_allclose(samples.target_corners[pos].numpy(), expected, atol=1e-5)
        neg_iou = iou_2d(samples.boxes[neg].double().numpy(), frame.labels.bbox)
        assert np.all(neg_iou.max(axis=1) < 0.3)
        assert torch.all(samples.target_corners[neg] == 0)


def test_crops_are_the_float_crops_in_uint8() -> None:
    rng = np.random.default_rng(3)
    frame = make_frame(CARS, rng)
    config = RoiSampleConfig(jitter_copies=2, negatives_per_frame=2)
    samples = build_samples([frame], MODEL, LIDAR, config, np.random.default_rng(4), False)
    batch = samples.batch()
    assert batch.crops.dtype == torch.float32
    assert torch.equal(batch.crops, samples.rois.crops.float() / 255.0)
    reference = build_roi_batch(
        frame.image,
        non_ground_points(frame.points, LIDAR),
        frame.calib,
        samples.boxes.double().numpy(),
        32,
        32,
    )
    assert torch.max(torch.abs(batch.crops - reference.crops)) <= 0.5 / 255 + 1e-6
    # Geometry and frustum inputs go through unchanged.
    torch.testing.assert_close(batch.geometry[:, :4], reference.geometry[:, :4])
    sub = samples.batch(torch.tensor([1, 0]))
    assert torch.equal(sub.crops[0], batch.crops[1])


def test_same_rng_same_samples_and_different_rng_differs() -> None:
    frame = make_frame(CARS, np.random.default_rng(5))
    config = RoiSampleConfig()
    a = build_samples([frame], MODEL, LIDAR, config, np.random.default_rng(7), False)
    b = build_samples([frame], MODEL, LIDAR, config, np.random.default_rng(7), False)
    c = build_samples([frame], MODEL, LIDAR, config, np.random.default_rng(8), False)
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.rois.points, b.rois.points)
    assert torch.equal(a.rois.crops, b.rois.crops)
    assert not torch.equal(a.boxes, c.boxes)


def test_trained_rows_filter_type_size_and_visibility() -> None:
    boxes = np.array(
        [
            [1.5, 1.6, 3.9, -3.0, 1.73, 12.0, 0.0],  # near car: kept
            [1.5, 1.6, 3.9, 3.0, 1.73, 12.0, 0.0],  # a Van: not a trained class
            [1.5, 1.6, 3.9, 0.0, 1.73, 70.0, 0.0],  # 4 px high: too small
            [1.5, 1.6, 3.9, 0.0, 1.73, 20.0, 0.0],  # occluded (level 3) but LiDAR hits it
        ]
    )
    frame = make_frame(boxes, np.random.default_rng(0), ["Car", "Van", "Car", "Car"], [0, 0, 0, 3])
    config = RoiSampleConfig(min_box_height_px=20.0)
    assert trained_rows(frame, config).tolist() == [True, False, False, True]
    # Without LiDAR hits the occluded car is seen by no sensor.
    unseen = make_frame(boxes, np.random.default_rng(0), occluded=[0, 0, 0, 3], points_per_car=0)
    assert trained_rows(unseen, config).tolist() == [True, True, False, False]
    # A camera-visible car counts even without returns.
    assert trained_rows(unseen, RoiSampleConfig(min_box_height_px=0.0))[2]


def test_lidar_hits_fall_back_on_points_in_boxes() -> None:
    frame = make_frame(CARS, np.random.default_rng(2), points_per_car=50, meta_hits=False)
    assert frame.meta is None
    assert lidar_hits(frame).tolist() == [50, 50, 50]


def test_real_proposals_are_labelled_by_iou_and_ambiguous_ones_dropped() -> None:
    frame = make_frame(CARS[:1], np.random.default_rng(0))
    assert frame.labels is not None
    gt = frame.labels.bbox[0]
    width = gt[2] - gt[0]
    exact = gt
    far = np.array([5.0, 5.0, 25.0, 25.0])
    # Shifted by 0.55 of its width: IoU = 0.45 / 1.55 = 0.29 (negative) ...
    shifted_neg = gt + [0.55 * width, 0, 0.55 * width, 0]
    # ... by 0.4: IoU = 0.6 / 1.4 = 0.43 (ambiguous: dropped).
    ambiguous = gt + [0.4 * width, 0, 0.4 * width, 0]
    real = np.stack([exact, far, shifted_neg, ambiguous])
    config = RoiSampleConfig(jitter_copies=1, negatives_per_frame=0)
    samples = build_samples(
        [frame], MODEL, LIDAR, config, np.random.default_rng(0), False, proposer=lambda f: real
    )
    # One jittered copy, then the proposer's exact, far and shifted boxes.
    assert len(samples) == 4
    assert samples.positive.tolist() == [True, True, False, False]
    np.testing.assert_allclose(samples.boxes[1:].numpy(), real[:3], atol=1e-4)
    off = build_samples(
        [frame],
        MODEL,
        LIDAR,
        RoiSampleConfig(jitter_copies=1, negatives_per_frame=0, real_proposals=False),
        np.random.default_rng(0),
        False,
        proposer=lambda f: real,
    )
    assert len(off) == 1


def test_no_proposal_anywhere_raises() -> None:
    frame = make_frame(CARS[:0], np.random.default_rng(0))
    with pytest.raises(ValueError, match="no training proposals"):
        build_samples(
            [frame],
            MODEL,
            LIDAR,
            RoiSampleConfig(negatives_per_frame=0),
            np.random.default_rng(0),
            False,
        )


def test_unlabelled_frame_raises() -> None:
    frame = make_frame(CARS, np.random.default_rng(0))
    bare = Frame("000007", frame.image, frame.points, frame.calib)
    with pytest.raises(ValueError, match="000007 has no labels"):
        build_samples([bare], MODEL, LIDAR, RoiSampleConfig(), np.random.default_rng(0), False)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shift=st.floats(0.0, 1.0),
    scale=st.floats(0.0, 1.0),
    threshold=st.floats(0.3, 0.95),
)
def test_jittered_boxes_always_pass_the_threshold(
    seed: int, shift: float, scale: float, threshold: float
) -> None:
    rng = np.random.default_rng(seed)
    lt = rng.uniform([0, 0], [380, 110], (4, 2))
    gt = np.c_[lt, lt + rng.uniform(4, 60, (4, 2))]
    gt = np.clip(gt, 0, [416, 128, 416, 128])
    config = RoiSampleConfig(
        jitter_copies=3,
        jitter_shift_fraction=shift,
        jitter_scale_fraction=scale,
        positive_iou=threshold,
        negative_iou=0.2,
    )
    boxes, target, iou = jitter_boxes(gt, HW, config, rng)
    assert boxes.shape == (12, 4) and target.shape == iou.shape == (12,)
    full = iou_2d(boxes, gt)
    np.testing.assert_allclose(full[np.arange(12), target], iou, atol=1e-9)
    assert np.all(iou >= threshold)
    assert np.all(full.max(axis=1) <= iou + 1e-12)  # the target is the best-overlapping box
    assert np.all(boxes[:, [0, 1]] >= 0) and np.all(boxes[:, [2, 3]] <= [416, 128])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"jitter_copies": 0}, "jitter_copies"),
        ({"negatives_per_frame": -1}, "negatives_per_frame"),
        ({"jitter_shift_fraction": 1.5}, "jitter_shift_fraction"),
        ({"jitter_scale_fraction": -0.1}, "jitter_scale_fraction"),
        ({"positive_iou": 0.0}, "positive_iou"),
        ({"negative_iou": 0.6}, "negative_iou"),
        ({"classes": ()}, "classes"),
        ({"min_box_height_px": -1.0}, "min_box_height_px"),
        ({"min_lidar_hits": -1}, "min_lidar_hits"),
        ({"max_occlusion": 4}, "max_occlusion"),
        ({"jitter_attempts": 2.5}, "jitter_attempts"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=f"RoiSampleConfig.{field}"):
        RoiSampleConfig(**kwargs)  # type: ignore[arg-type]
