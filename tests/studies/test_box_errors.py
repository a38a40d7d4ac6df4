"""Errors of the matched boxes and the fix-one-error oracle against hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from box_errors import (
    FIXES,
    aligned_iou,
    bev_centre_distance,
    fix_matched,
    match_boxes,
)

from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import evaluate


def labels(rows: list[list[float]], types: list[str] | None = None, scores=None) -> ObjectLabels:
    """Objects from rows ``h, w, l, x, y, z, ry`` (camera frame), cars unless ``types`` says."""
    boxes = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    return ObjectLabels(
        type=np.array(types or ["Car"] * n),
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=np.zeros(n),
        bbox=np.tile([100.0, 100.0, 200.0, 180.0], (n, 1)),
        dimensions=boxes[:, 0:3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
        score=None if scores is None else np.asarray(scores, dtype=np.float64),
    )


CAR = [1.5, 1.6, 3.9]


def test_centre_distance_is_bird_s_eye_only():
    a = np.array([[*CAR, 0.0, 1.6, 20.0, 0.0]])
    b = np.array([[*CAR, 3.0, -5.0, 24.0, 1.0], [*CAR, 0.0, 1.6, 20.0, 0.0]])
    np.testing.assert_allclose(bev_centre_distance(a, b), [[5.0, 0.0]])


def test_aligned_iou_of_sizes():
    # Same box: 1. Half the length: the smaller inside the larger, 4 / 8.
    np.testing.assert_allclose(
        aligned_iou([[1, 2, 4], [1, 2, 4]], [[1, 2, 4], [1, 2, 2]]), [1, 0.5]
    )
    # Crossed sizes: intersection 1 x 1 x 2 = 2 over 4 + 4 - 2.
    np.testing.assert_allclose(aligned_iou([[1, 2, 2]], [[2, 1, 2]]), [2 / 6])


def frames() -> tuple[list[ObjectLabels], list[ObjectLabels]]:
    """Two frames; the second's ground truth includes a van, its detections a pedestrian."""
    gt = [
        labels([[*CAR, 0.0, 1.6, 20.0, 0.0], [*CAR, 10.0, 1.6, 20.0, 0.0]]),
        labels(
            [[1.8, 1.9, 5.0, 0.0, 1.6, 30.0, 0.0], [1.5, 1.7, 4.2, 5.0, 1.6, 30.0, math.pi - 0.1]],
            types=["Van", "Car"],
        ),
    ]
    dt = [
        # 1.5 m deep of car 0 (IoU below 0.7, but within 2 m), and 3 m beside car 1 (too far).
        labels([[*CAR, 0.0, 1.6, 21.5, 0.0], [*CAR, 13.0, 1.6, 20.0, 0.0]], scores=[0.9, 0.8]),
        # A pedestrian (other class), then car 1 with the wrong size, heading across the wrap.
        labels(
            [[1.7, 0.6, 0.8, 5.0, 1.6, 30.0, 0.0], [1.4, 1.8, 4.0, 5.2, 1.7, 30.1, -math.pi + 0.1]],
            types=["Pedestrian", "Car"],
            scores=[0.95, 0.7],
        ),
    ]
    return gt, dt


def test_matches_by_centre_distance_and_their_errors():
    gt, dt = frames()
    m = match_boxes(gt, dt)
    assert (m.num_gt, m.num_detections, len(m)) == (3, 3, 2)
    np.testing.assert_array_equal(m.frame, [0, 1])
    np.testing.assert_array_equal(m.gt_index, [0, 1])  # rows of the frame, the van counted
    np.testing.assert_array_equal(m.det_index, [0, 1])  # the pedestrian counted
    np.testing.assert_allclose(m.location_error, [[0.0, 0.0, 1.5], [0.2, 0.1, 0.1]], atol=1e-12)
    np.testing.assert_allclose(m.dimension_error, [[0, 0, 0], [-0.1, 0.1, -0.2]], atol=1e-12)
    # pi - 0.1 against -pi + 0.1 is 0.2 apart across the wrap, not 2 pi - 0.2.
    np.testing.assert_allclose(m.rotation_error, [0.0, 0.2], atol=1e-12)
    np.testing.assert_allclose(m.scale_error[0], 0.0, atol=1e-12)
    # At ry = 0 a car's length runs along camera x, so car 0's 1.5 m depth error
    # is across its 1.6 m width: the boxes overlap 0.1 m of it.
    assert m.iou[0] == pytest.approx(0.1 / (2 * 1.6 - 0.1))
    assert m.iou[1] == pytest.approx(0.61, abs=0.01)
    assert m.summary(iou_threshold=0.7)["above_iou"] == 0.0
    s = m.summary(iou_threshold=0.6)
    assert s["recall"] == pytest.approx(2 / 3)
    assert s["above_iou"] == 0.5  # car 1's box overlaps by 0.61, car 0's by 0.03
    assert s["location_z_abs"] == pytest.approx(0.8)
    assert s["location_z_bias"] == pytest.approx(0.8)
    assert s["location_x_bias"] == pytest.approx(0.1)
    assert s["dimension_l_bias"] == pytest.approx(-0.1)
    assert s["centre_distance"] == pytest.approx((1.5 + math.hypot(0.2, 0.1)) / 2)
    assert s["rotation_error_deg"] == pytest.approx(math.degrees(0.1))
    assert s["flipped"] == 0.0
    # Sizes over the two matches: the true lengths 3.9 and 4.2, predicted 3.9 and 4.0,
    # rise together; the true heights 1.5 and 1.5 are constant, so no correlation.
    assert s["dimension_l_corr"] == pytest.approx(1.0)
    assert math.isnan(s["dimension_h_corr"])
    # A constant length of 4.05 m, the two cars' mean, would be 0.15 m off each.
    assert s["dimension_l_abs_at_mean"] == pytest.approx(0.15)
    assert s["dimension_h_abs_at_mean"] == 0.0


def test_a_detection_beyond_the_distance_is_not_matched_and_the_closest_free_car_wins():
    gt, dt = frames()
    assert len(match_boxes(gt, dt, max_distance_m=1.0)) == 1  # car 0's 1.5 m miss is dropped
    # Two detections of one car: the higher score takes it, even though it is farther.
    two = [labels([[*CAR, 0.0, 1.6, 20.5, 0.0], [*CAR, 0.0, 1.6, 20.1, 0.0]], scores=[0.9, 0.5])]
    m = match_boxes(gt[:1], two)
    np.testing.assert_array_equal(m.det_index, [0])


def test_heading_flips_count_as_flipped():
    gt = [labels([[*CAR, 0.0, 1.6, 20.0, 0.0]])]
    dt = [labels([[*CAR, 0.0, 1.6, 20.0, math.pi]], scores=[1.0])]
    s = match_boxes(gt, dt).summary()
    assert s["flipped"] == 1.0 and s["rotation_error_deg"] == pytest.approx(180.0)


def test_no_match_gives_nan_summaries():
    gt, _ = frames()
    s = match_boxes(gt, [labels([]), labels([])]).summary()
    assert s["num_matched"] == 0 and s["recall"] == 0.0
    assert math.isnan(s["location_x_abs"]) and math.isnan(s["above_iou"])
    assert math.isnan(match_boxes([labels([])], [labels([])]).summary()["recall"])


def test_fix_replaces_only_the_named_columns_of_matched_rows():
    gt, dt = frames()
    m = match_boxes(gt, dt)
    fixed = fix_matched(dt, m, "dimensions")
    # Frame 1: the pedestrian is untouched; the matched car takes car 1's size only.
    np.testing.assert_array_equal(fixed[1].boxes[0], dt[1].boxes[0])
    np.testing.assert_allclose(fixed[1].dimensions[1], gt[1].dimensions[1])
    np.testing.assert_allclose(fixed[1].location[1], dt[1].location[1])
    np.testing.assert_array_equal(fixed[1].score, dt[1].score)
    # Frame 0: the unmatched detection keeps its box.
    np.testing.assert_array_equal(fixed[0].boxes[1], dt[0].boxes[1])
    z = fix_matched(dt, m, "location_z")
    assert z[0].location[0, 2] == 20.0 and z[1].location[1].tolist() == pytest.approx(
        [5.2, 1.7, 30]
    )
    # The input is not modified.
    assert dt[0].location[0, 2] == 21.5
    with pytest.raises(ValueError, match="fix must be one of"):
        fix_matched(dt, m, "yaw")


def test_the_box_oracle_makes_matched_cars_perfect():
    # 21 frames of two cars: the devkit's 41 recall positions need more than 40
    # ground truths for a perfect detector to reach 100.
    gt = [labels([[*CAR, 0.0, 1.6, 20.0, 0.0], [*CAR, 10.0, 1.6, 25.0, 0.0]])] * 21
    # Both cars found, each a little off: below IoU 0.7, so AP3D is 0 as predicted.
    off = [[*CAR, 0.0, 1.6, 21.3, 0.3], [*CAR, 10.6, 1.6, 25.8, 0.0]]
    dt = [labels(off, scores=[0.9, 0.8])] * 21
    before = evaluate(gt, dt).to_dict()["Car_3d/moderate_R40"]
    after = evaluate(gt, fix_matched(dt, match_boxes(gt, dt), "box")).to_dict()
    assert before == 0.0
    assert after["Car_3d/moderate_R40"] == pytest.approx(100.0)
    assert set(FIXES) >= {"location", "dimensions", "rotation_y", "box"}


def test_bad_input_is_refused():
    gt, dt = frames()
    with pytest.raises(ValueError, match="max_distance_m"):
        match_boxes(gt, dt, max_distance_m=0.0)
    with pytest.raises(ValueError, match="one entry per frame"):
        match_boxes(gt, dt[:1])
