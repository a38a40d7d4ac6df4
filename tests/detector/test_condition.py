"""Sensor-condition features: known values on hand-built inputs, empty sets, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from detector.boxes.iou import iou_2d
from detector.condition import (
    CONDITION_FEATURES,
    EMPTY_AGREEMENT,
    ConditionConfig,
    condition_features,
    feature_names,
    image_statistics,
    lidar_band_counts,
    proposal_agreement,
)


def _points(xy: list[tuple[float, float]]) -> np.ndarray:
    out = np.zeros((len(xy), 4), dtype=np.float32)
    out[:, :2] = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
    return out


def test_lidar_band_counts_known_values() -> None:
    points = _points(
        [
            (5.0, 0.0),
            (5.0, 9.9),
            (0.0, -9.9),  # three in 0-10 m
            (10.0, 0.0),  # the band's lower edge belongs to it: 10-20 m
            (15.0, 1.0),
            (19.99, -3.0),  # three in 10-20 m
            (25.0, 0.0),  # one in 20-40 m
            (5.0, 12.0),  # too far to the side
            (5.0, -10.0),  # |y| < 10 is strict
            (80.0, 0.0),  # the last edge is outside
            (-1.0, 0.0),  # behind
        ]
    )
    counts = lidar_band_counts(points, (0.0, 10.0, 20.0, 40.0, 80.0), 10.0)
    assert counts.tolist() == [3, 3, 1, 0]
    assert lidar_band_counts(np.zeros((0, 4), np.float32), (0.0, 10.0), 10.0).tolist() == [0]


def test_uniform_image_has_no_contrast_and_no_edges() -> None:
    image = np.full((30, 40, 3), 200, dtype=np.uint8)
    mean, contrast, energy = image_statistics(image, stride=1)
    assert mean == pytest.approx(200 / 255, abs=1e-6)
    assert contrast == pytest.approx(0.0, abs=1e-6)
    assert energy == pytest.approx(0.0, abs=1e-6)


def test_checkerboard_statistics() -> None:
    yy, xx = np.mgrid[:20, :30]
    board = ((yy + xx) % 2).astype(np.uint8) * 255
    image = np.repeat(board[..., None], 3, axis=2)
    mean, contrast, energy = image_statistics(image, stride=1)
    assert mean == pytest.approx(0.5, abs=1e-6)
    assert contrast == pytest.approx(0.5, abs=1e-6)
    # Every interior pixel differs from its four neighbours by 1: |Laplacian| = 4.
    assert energy == pytest.approx(4.0, abs=1e-5)
    # A stride of 2 reads one colour of the board only: uniform.
    _, contrast2, energy2 = image_statistics(image, stride=2)
    assert contrast2 == pytest.approx(0.0, abs=1e-6)
    assert energy2 == pytest.approx(0.0, abs=1e-6)


def test_luminance_weights_and_fog_lowers_contrast() -> None:
    red = np.zeros((4, 4, 3), dtype=np.uint8)
    red[..., 0] = 255
    assert image_statistics(red)[0] == pytest.approx(0.299, abs=1e-6)
    rng = np.random.default_rng(0)
    clear = rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)
    fog = (0.3 * clear + 0.7 * 180).astype(np.uint8)
    assert image_statistics(fog)[1] < 0.5 * image_statistics(clear)[1]
    assert image_statistics(fog)[2] < 0.5 * image_statistics(clear)[2]


def test_tiny_image_has_zero_laplacian_energy() -> None:
    image = np.zeros((2, 5, 3), dtype=np.uint8)
    image[0] = 255
    mean, contrast, energy = image_statistics(image)
    assert mean == pytest.approx(0.5, abs=1e-6)
    assert contrast == pytest.approx(0.5, abs=1e-6)
    assert energy == 0.0


def test_box_iou_and_agreement_known_values() -> None:
    rgb = np.array([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 110.0, 110.0]])
    lidar = np.array([[0.0, 0.0, 10.0, 12.0]])
    iou = iou_2d(lidar, rgb)
    assert iou.shape == (1, 2)
    assert iou[0, 0] == pytest.approx(100.0 / 120.0)
    assert iou[0, 1] == 0.0
    assert proposal_agreement(rgb, lidar, 0.3) == (1.0, 0.5)
    # Above the overlap no box confirms another.
    assert proposal_agreement(rgb, lidar, 0.9) == (0.0, 0.0)


def test_agreement_of_empty_sets() -> None:
    box = np.array([[0.0, 0.0, 10.0, 10.0]])
    none = np.zeros((0, 4))
    assert EMPTY_AGREEMENT == 1.0
    # A blinded camera: the LiDAR boxes are unconfirmed, the (empty) RGB set vacuously agrees.
    assert proposal_agreement(none, box) == (0.0, EMPTY_AGREEMENT)
    assert proposal_agreement(box, none) == (EMPTY_AGREEMENT, 0.0)
    assert proposal_agreement(none, none) == (EMPTY_AGREEMENT, EMPTY_AGREEMENT)


def test_condition_vector_layout() -> None:
    points = _points([(5.0, 0.0), (15.0, 0.0), (15.0, 1.0)])
    image = np.full((10, 12, 3), 51, dtype=np.uint8)
    rgb = np.array([[0.0, 0.0, 10.0, 10.0]])
    lidar = np.zeros((0, 4))
    cond = condition_features(points, image, rgb, lidar)
    vector = cond.vector
    assert vector.dtype == np.float64
    assert vector.shape == (len(CONDITION_FEATURES),)
    assert len(set(CONDITION_FEATURES)) == len(CONDITION_FEATURES)
    values = dict(zip(CONDITION_FEATURES, vector.tolist(), strict=True))
    assert values["lidar_log1p_returns_0_10m"] == pytest.approx(math.log(2.0))
    assert values["lidar_log1p_returns_10_20m"] == pytest.approx(math.log(3.0))
    assert values["lidar_log1p_returns_40_80m"] == 0.0
    assert values["image_mean_luminance"] == pytest.approx(0.2, abs=1e-6)
    assert values["image_rms_contrast"] == pytest.approx(0.0, abs=1e-6)
    assert values["lidar_proposals_confirmed"] == EMPTY_AGREEMENT
    assert values["rgb_proposals_confirmed"] == 0.0
    assert values["log1p_rgb_proposals"] == pytest.approx(math.log(2.0))
    assert values["log1p_lidar_proposals"] == 0.0


def test_feature_names_follow_the_bands() -> None:
    names = feature_names(ConditionConfig(range_bands_m=(0.0, 30.0, 60.0)))
    assert names[:2] == ("lidar_log1p_returns_0_30m", "lidar_log1p_returns_30_60m")
    assert len(names) == 2 + 7


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"range_bands_m": (10.0,)}, "range_bands_m"),
        ({"range_bands_m": (0.0, 20.0, 10.0)}, "range_bands_m"),
        ({"lateral_half_width_m": 0.0}, "lateral_half_width_m"),
        ({"image_stride": 0}, "image_stride"),
        ({"image_stride": 1.5}, "image_stride"),
        ({"agreement_iou": 0.0}, "agreement_iou"),
        ({"agreement_iou": 1.5}, "agreement_iou"),
    ],
)
def test_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"ConditionConfig.{field}"):
        ConditionConfig(**kwargs)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="uint8"):
        image_statistics(np.zeros((4, 4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="points"):
        lidar_band_counts(np.zeros(5), (0.0, 10.0), 10.0)
    with pytest.raises(ValueError, match="rgb_boxes"):
        proposal_agreement(np.zeros((2, 3)), np.zeros((0, 4)))
