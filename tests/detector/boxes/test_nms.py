"""Greedy NMS: closed forms, a looped reference, bad thresholds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.iou import iou_2d
from detector.boxes.nms import nms_2d, nms_bev


def test_nms_keeps_the_highest_scored_of_overlapping_boxes() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [0.5, 0, 10.5, 10]])
    scores = np.array([0.5, 0.9, 0.3, 0.7])
    keep = nms_2d(boxes, scores, iou_threshold=0.5)
    np.testing.assert_array_equal(keep, [1, 2])
    # With a threshold above every overlap, nothing is suppressed: all, best first.
    np.testing.assert_array_equal(nms_2d(boxes, scores, iou_threshold=0.99), [1, 3, 0, 2])


def test_nms_of_nothing_is_nothing() -> None:
    keep = nms_2d(np.zeros((0, 4)), np.zeros(0), 0.5)
    assert keep.shape == (0,) and keep.dtype == np.int64


def _nms_reference(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        if all(iou_2d(boxes[i : i + 1], boxes[j : j + 1])[0, 0] <= threshold for j in keep):
            keep.append(i)
    return keep


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 12).flatmap(
        lambda n: st.tuples(
            st.lists(
                st.tuples(st.floats(0, 50), st.floats(0, 50), st.floats(1, 30), st.floats(1, 30)),
                min_size=n,
                max_size=n,
            ),
            st.lists(st.floats(0, 1), min_size=n, max_size=n),
        )
    ),
    st.floats(0.1, 0.9),
)
def test_nms_matches_the_greedy_reference(data: tuple[list, list], threshold: float) -> None:
    raw, score_list = data
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in raw]).reshape(-1, 4)
    scores = np.array(score_list)
    keep = nms_2d(boxes, scores, threshold)
    assert list(keep) == _nms_reference(boxes, scores, threshold)
    kept = boxes[keep]
    overlap = iou_2d(kept, kept) - np.eye(len(kept))
    assert np.all(overlap <= threshold)


def test_nms_bev_closed_forms():
    box = np.array([1.5, 1.6, 3.9, 0.0, 1.6, 20.0, 0.0])
    twin = box + np.array([0, 0, 0, 0.1, 0, 0, 0])  # BEV IoU ~ 0.94
    far = box + np.array([0, 0, 0, 10.0, 0, 0, 0])
    boxes = np.stack([box, twin, far])
    scores = np.array([0.5, 0.9, 0.7])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.5), [1, 2])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0), [1, 2, 0])
    assert len(nms_bev(np.zeros((0, 7)), np.zeros(0), 0.1)) == 0


@pytest.mark.parametrize("threshold", [-0.1, 1.5])
def test_bad_iou_threshold_raises(threshold: float) -> None:
    with pytest.raises(ValueError, match="iou_threshold"):
        nms_2d(np.zeros((0, 4)), np.zeros(0), threshold)
    with pytest.raises(ValueError, match="iou_threshold"):
        nms_bev(np.zeros((0, 7)), np.zeros(0), threshold)


def test_mismatched_scores_raise() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        nms_2d(np.zeros((2, 4)), np.zeros(3), 0.5)
