"""Proposal container, the RGB + LiDAR merge, oracle boxes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.iou import iou_2d
from detector.frames import ObjectLabels
from detector.proposals.proposal_set import (
    SOURCE_BOTH,
    SOURCE_LIDAR,
    SOURCE_ORACLE,
    SOURCE_RGB,
    Proposals,
    merge_proposals,
    oracle_proposals,
)


def make(boxes: list[list[float]], scores: list[float], source: int) -> Proposals:
    return Proposals(
        boxes=np.array(boxes, dtype=np.float64).reshape(-1, 4),
        scores=np.array(scores),
        source=np.full(len(scores), source, dtype=np.int8),
    )


def test_camera_blackout_still_returns_the_lidar_proposals() -> None:
    lidar = make([[10, 10, 50, 40], [100, 20, 130, 60]], [0.8, 0.6], SOURCE_LIDAR)
    merged = merge_proposals(Proposals.empty(), lidar, iou_threshold=0.5)
    np.testing.assert_array_equal(merged.boxes, lidar.boxes)
    np.testing.assert_array_equal(merged.scores, lidar.scores)
    np.testing.assert_array_equal(merged.source, [SOURCE_LIDAR, SOURCE_LIDAR])


def test_lidar_blackout_returns_the_rgb_proposals() -> None:
    rgb = make([[10, 10, 50, 40]], [0.7], SOURCE_RGB)
    merged = merge_proposals(rgb, Proposals.empty(), iou_threshold=0.5)
    np.testing.assert_array_equal(merged.boxes, rgb.boxes)
    np.testing.assert_array_equal(merged.source, [SOURCE_RGB])


def test_duplicates_are_merged_and_marked_both() -> None:
    rgb = make([[10, 10, 50, 40], [200, 10, 240, 40]], [0.6, 0.9], SOURCE_RGB)
    lidar = make(
        [[11, 11, 51, 41], [300, 10, 340, 40], [201, 10, 241, 40]], [0.8, 0.5, 0.4], SOURCE_LIDAR
    )
    merged = merge_proposals(rgb, lidar, iou_threshold=0.5)
    # Every RGB proposal keeps its box; the lone LiDAR one is appended.
    np.testing.assert_array_equal(merged.boxes, np.r_[rgb.boxes, lidar.boxes[1:2]])
    np.testing.assert_array_equal(merged.source, [SOURCE_BOTH, SOURCE_BOTH, SOURCE_LIDAR])
    # A LiDAR confirmation never lowers the RGB score: the larger of the two.
    np.testing.assert_allclose(merged.scores, [0.8, 0.9, 0.5])


def test_merge_threshold_decides_what_counts_as_a_duplicate() -> None:
    rgb = make([[0, 0, 10, 10]], [0.5], SOURCE_RGB)
    lidar = make([[0, 0, 10, 5]], [0.9], SOURCE_LIDAR)  # IoU 0.5 exactly
    assert len(merge_proposals(rgb, lidar, iou_threshold=0.49)) == 1
    loose = merge_proposals(rgb, lidar, iou_threshold=0.5)
    np.testing.assert_array_equal(loose.source, [SOURCE_RGB, SOURCE_LIDAR])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 6), st.integers(0, 6), st.integers(0, 2**31 - 1))
def test_merge_keeps_all_rgb_and_adds_only_unmatched_lidar(n_rgb: int, n_lidar: int, seed: int):
    rng = np.random.default_rng(seed)

    def random_boxes(n: int) -> np.ndarray:
        corner = rng.uniform(0, 100, (n, 2))
        return np.c_[corner, corner + rng.uniform(5, 40, (n, 2))]

    rgb = Proposals(random_boxes(n_rgb), rng.uniform(0, 1, n_rgb), np.zeros(n_rgb, np.int8))
    lidar = Proposals(random_boxes(n_lidar), rng.uniform(0, 1, n_lidar), np.ones(n_lidar, np.int8))
    merged = merge_proposals(rgb, lidar, iou_threshold=0.3)
    np.testing.assert_array_equal(merged.boxes[:n_rgb], rgb.boxes)
    assert np.all(merged.scores[:n_rgb] >= rgb.scores)
    matched = (iou_2d(lidar.boxes, rgb.boxes) > 0.3).any(axis=1) if n_rgb else np.zeros(n_lidar)
    assert len(merged) == n_rgb + int((~matched.astype(bool)).sum())
    assert np.all(merged.source[n_rgb:] == SOURCE_LIDAR)


def test_oracle_proposals_are_the_car_boxes() -> None:
    labels = ObjectLabels(
        type=np.array(["Car", "DontCare", "Car", "Pedestrian"]),
        truncated=np.zeros(4),
        occluded=np.zeros(4, dtype=np.int64),
        alpha=np.zeros(4),
        bbox=np.array([[0, 0, 10, 10], [5, 5, 9, 9], [20, 20, 40, 30], [1, 1, 2, 3]]),
        dimensions=np.ones((4, 3)),
        location=np.ones((4, 3)),
        rotation_y=np.zeros(4),
    )
    oracle = oracle_proposals(labels)
    np.testing.assert_array_equal(oracle.boxes, labels.bbox[[0, 2]])
    np.testing.assert_array_equal(oracle.scores, [1.0, 1.0])
    np.testing.assert_array_equal(oracle.source, [SOURCE_ORACLE, SOURCE_ORACLE])
    assert len(oracle_proposals(labels, classes=None)) == 4
    assert len(oracle_proposals(ObjectLabels.empty())) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"boxes": np.zeros((2, 3)), "scores": np.zeros(2), "source": np.zeros(2)}, "boxes"),
        ({"boxes": np.zeros((2, 4)), "scores": np.zeros(3), "source": np.zeros(2)}, "scores"),
        ({"boxes": np.zeros((1, 4)), "scores": [1.5], "source": [0]}, "scores"),
        ({"boxes": np.zeros((1, 4)), "scores": [0.5], "source": [7]}, "source"),
        ({"boxes": [[10, 0, 5, 5]], "scores": [0.5], "source": [0]}, "right"),
        ({"boxes": [[np.nan, 0, 5, 5]], "scores": [0.5], "source": [0]}, "finite"),
    ],
)
def test_bad_proposals_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Proposals(**kwargs)


@pytest.mark.parametrize("threshold", [-0.1, 1.5])
def test_bad_iou_threshold_raises(threshold: float) -> None:
    with pytest.raises(ValueError, match="iou_threshold"):
        merge_proposals(Proposals.empty(), Proposals.empty(), threshold)
