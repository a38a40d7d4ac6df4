"""MAU, coverage, widths, matching and uncertainty-aware AP against hand values."""

from __future__ import annotations

import numpy as np
import pytest

from detector.boxes.geometry import boxes_to_corners
from detector.boxes.iou import iou_3d
from detector.frames import ObjectLabels
from detector.metrics.kitti_eval import EvalConfig, evaluate
from detector.metrics.uncertainty import (
    MatchedObjects,
    box_uncertainty,
    compare_on_shared_objects,
    coverage,
    evaluate_uncertainty,
    evaluate_with_uncertainty,
    interval_score,
    matched_objects,
    mean_absolute_uncertainty,
    uncertainty_aware_ap,
    uncertainty_aware_overlap,
)


def cars(x: list[float], score: list[float] | None = None) -> ObjectLabels:
    n = len(x)
    return ObjectLabels(
        type=np.array(["Car"] * n),
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=np.zeros(n),
        bbox=np.tile([100.0, 100.0, 200.0, 180.0], (n, 1)),
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.array([[xi, 1.6, 20.0] for xi in x]).reshape(n, 3),
        rotation_y=np.zeros(n),
        score=None if score is None else np.asarray(score, dtype=np.float64),
    )


def two_box_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Box A: every interval 0.2 wide. Box B: x intervals 0.9, y and z 0.3."""
    lower = np.zeros((2, 8, 3))
    upper = np.zeros((2, 8, 3))
    upper[0] = 0.2
    upper[1, :, 0] = 0.9
    upper[1, :, 1:] = 0.3
    return lower, upper


def test_mau_by_hand():
    lower, upper = two_box_bounds()
    # u_A = 0.2; u_B = (8*0.9 + 16*0.3) / 24 = 0.5; MAU = 0.35.
    np.testing.assert_allclose(box_uncertainty(lower, upper), [0.2, 0.5])
    assert mean_absolute_uncertainty(lower, upper) == pytest.approx(0.35)
    assert np.isnan(mean_absolute_uncertainty(np.zeros((0, 8, 3)), np.zeros((0, 8, 3))))


def test_bounds_are_validated():
    lower, upper = two_box_bounds()
    with pytest.raises(ValueError, match="must not exceed"):
        box_uncertainty(upper, lower)
    with pytest.raises(ValueError, match="shape"):
        box_uncertainty(lower[:, :4], upper[:, :4])


def test_coverage_by_hand():
    gt = np.zeros((2, 8, 3))
    lower = np.full((2, 8, 3), -1.0)
    upper = np.full((2, 8, 3), 1.0)
    # Box 1 misses 3 coordinates (one below, two above); the closed interval
    # counts a coordinate on its bound as inside.
    gt[1, 0, 0] = -1.5
    gt[1, 3, 2] = 1.01
    gt[1, 7, 1] = 2.0
    gt[0, 5, 1] = 1.0
    per_coord, box = coverage(gt, lower, upper)
    assert per_coord == pytest.approx(45 / 48)
    assert box == pytest.approx(1 / 2)


def hand_frames(
    second_gt: list[float],
) -> tuple[list[ObjectLabels], list[ObjectLabels], list[np.ndarray], list[np.ndarray]]:
    """Two frames of detections and bounds; ``second_gt`` the cars of frame 1.

    Frame 0: matched det covered everywhere (width 0.4), unmatched det width 2.
    Frame 1: matched det with zero width, covered (closed interval) at 23 of
    its 24 coordinates: its box is the gt's, one coordinate pushed off it.
    """
    gt = [cars([0.0]), cars(second_gt)]
    dt = [cars([0.0, 30.0], score=[0.9, 0.8]), cars([0.0], score=[0.7])]
    corners = [boxes_to_corners(d.boxes) for d in dt]
    lower = [corners[0] - np.array([0.2, 1.0])[:, None, None], corners[1].copy()]
    upper = [corners[0] + np.array([0.2, 1.0])[:, None, None], corners[1].copy()]
    lower[1][0, 0, 0] += 0.05
    upper[1][0, 0, 0] += 0.05
    return gt, dt, lower, upper


def test_evaluate_uncertainty_by_hand():
    result = evaluate_uncertainty(*hand_frames([0.0]))
    assert result.num_detections == 3
    assert result.num_matched == 2
    # MAU = (0.4 + 2.0 + 0.0) / 3; widths equal on all axes here.
    assert result.mau == pytest.approx(0.8)
    np.testing.assert_allclose(result.width_m, [0.8, 0.8, 0.8])
    assert result.coverage_coordinate == pytest.approx(47 / 48)
    assert result.coverage_box == pytest.approx(1 / 2)
    assert set(result.to_dict()) >= {"MAU", "coverage_coordinate", "coverage_box", "width_x_m"}


def test_matched_objects_by_hand():
    # Frame 1 holds a second car first, which no detection reaches.
    matched = matched_objects(*hand_frames([30.0, 0.0]))
    np.testing.assert_array_equal(matched.frame, [0, 1])
    np.testing.assert_array_equal(matched.gt_index, [0, 1])
    np.testing.assert_allclose(matched.width, [0.4, 0.0])
    assert matched.inside[0].all()
    assert matched.inside[1].sum() == 23 and not matched.inside[1, 0]
    assert matched.keys() == [(0, 0), (1, 1)]


def objects(keys: list[tuple[int, int]], width: list[float], covered: list[bool]) -> MatchedObjects:
    """Matched objects with every coordinate of an object inside or none."""
    frame, gt_index = np.array(keys, dtype=np.int64).reshape(-1, 2).T
    inside = np.repeat(np.asarray(covered, dtype=bool)[:, None], 24, axis=1)
    return MatchedObjects(frame, gt_index, np.asarray(width, dtype=np.float64), inside)


def test_comparison_uses_only_the_shared_objects():
    a = objects([(0, 0), (0, 1), (1, 0)], [9.0, 1.0, 2.0], [False, True, True])
    b = objects([(2, 0), (1, 0), (0, 1)], [5.0, 3.0, 1.5], [True, False, True])
    result = compare_on_shared_objects(a, b, np.random.default_rng(0), resamples=200)
    assert (result.num_objects, result.num_frames) == (2, 2)
    assert result.mau_a == pytest.approx(1.5)  # (1 + 2) / 2: A's 9 m box has no partner
    assert result.mau_b == pytest.approx(2.25)
    assert result.difference == pytest.approx(-0.75)
    assert result.fraction_a_narrower == 1.0
    assert (result.coverage_box_a, result.coverage_box_b) == (1.0, 0.5)
    assert result.coverage_coordinate_b == 0.5


def test_comparison_weights_objects_not_frames():
    # Frame 0: three objects 1 m wider under A; frame 1: one of equal width.
    keys = [(0, 0), (0, 1), (0, 2), (1, 0)]
    a = objects(keys, [2.0, 2.0, 2.0, 1.0], [True] * 4)
    b = objects(keys, [1.0, 1.0, 1.0, 1.0], [True] * 4)
    result = compare_on_shared_objects(a, b, np.random.default_rng(0), resamples=200)
    assert result.difference == pytest.approx(0.75)
    assert result.fraction_a_narrower == 0.0


def test_bootstrap_over_two_frames_spans_their_differences():
    # One object a frame, differences 0 and 1: a resample's mean is 0, 0.5 or 1
    # with probabilities 1/4, 1/2, 1/4, so the 95 % interval is [0, 1].
    a = objects([(0, 0), (1, 0)], [1.0, 2.0], [True, True])
    b = objects([(0, 0), (1, 0)], [1.0, 1.0], [True, True])
    result = compare_on_shared_objects(a, b, np.random.default_rng(3), resamples=4000)
    assert (result.difference_low, result.difference_high) == (0.0, 1.0)
    narrow = compare_on_shared_objects(
        a, b, np.random.default_rng(3), resamples=4000, confidence=0.4
    )
    assert narrow.difference_low == narrow.difference_high == 0.5


def test_comparison_does_not_depend_on_row_order():
    rng = np.random.default_rng(5)
    keys = [(f, g) for f in range(6) for g in range(3)]
    a = objects(keys, list(rng.uniform(0, 2, 18)), list(rng.uniform(size=18) < 0.9))
    b = objects(keys, list(rng.uniform(0, 2, 18)), list(rng.uniform(size=18) < 0.9))
    shuffled = b.select(rng.permutation(18))
    first = compare_on_shared_objects(a, b, np.random.default_rng(1))
    again = compare_on_shared_objects(a, shuffled, np.random.default_rng(1))
    for key, value in first.to_dict().items():
        assert again.to_dict()[key] == pytest.approx(value), key
    assert first.difference_low <= first.difference <= first.difference_high
    itself = compare_on_shared_objects(a, a, np.random.default_rng(1))
    assert itself.difference == itself.difference_low == itself.difference_high == 0.0


def test_comparison_without_shared_objects_and_refusals():
    a = objects([(0, 0)], [1.0], [True])
    b = objects([(0, 1)], [1.0], [True])
    result = compare_on_shared_objects(a, b, np.random.default_rng(0))
    assert result.num_objects == 0 and np.isnan(result.difference) and np.isnan(result.mau_a)
    with pytest.raises(ValueError, match="resamples"):
        compare_on_shared_objects(a, a, np.random.default_rng(0), resamples=0)
    with pytest.raises(ValueError, match="confidence"):
        compare_on_shared_objects(a, a, np.random.default_rng(0), confidence=1.0)


def test_widths_average_to_mau():
    rng = np.random.default_rng(3)
    lower = -rng.uniform(0, 1, (5, 8, 3))
    upper = rng.uniform(0, 2, (5, 8, 3))
    gt = [cars([0.0])]
    dt = [cars(list(rng.uniform(-20, 20, 5)), score=list(rng.uniform(size=5)))]
    result = evaluate_uncertainty(gt, dt, [lower], [upper])
    assert result.width_m.mean() == pytest.approx(result.mau)
    assert result.mau == pytest.approx(mean_absolute_uncertainty(lower, upper))


def test_uncertainty_aware_overlap_recovers_gt_inside_bounds():
    gt = cars([0.0]).boxes
    det = cars([1.0]).boxes  # 1 m along its length: IoU 2.9 / 4.9
    c = boxes_to_corners(det)
    wide = uncertainty_aware_overlap(det, c - 1.5, c + 1.5, gt)
    zero = uncertainty_aware_overlap(det, c, c, gt)
    assert zero[0, 0] == pytest.approx(2.9 / 4.9)
    # The gt corners lie inside the bounds: the fitted box is the gt itself.
    assert wide[0, 0] == pytest.approx(1.0)


def _shifted_frames(rng: np.random.Generator, n: int = 80):
    gt = [cars([0.0]) for _ in range(n)]
    shifts = rng.uniform(0.0, 1.2, n)  # IoU > 0.7 for shifts below ~0.69 m
    dt = [cars([s], score=[rng.uniform()]) for s in shifts]
    corners = [boxes_to_corners(d.boxes) for d in dt]
    return gt, dt, corners


def test_uncertainty_aware_ap_equals_ap3d_for_zero_width_bounds():
    gt, dt, corners = _shifted_frames(np.random.default_rng(0))
    standard = evaluate(gt, dt).metrics["3d"]
    unc = uncertainty_aware_ap(gt, dt, corners, corners)
    assert 0.0 < standard.ap_r40[1] < 100.0
    np.testing.assert_allclose(unc.ap_r40, standard.ap_r40)
    np.testing.assert_allclose(unc.ap_r11, standard.ap_r11)


def test_uncertainty_aware_ap_at_least_ap3d_and_beside_it():
    gt, dt, corners = _shifted_frames(np.random.default_rng(1))
    half = [np.full((1, 8, 3), 0.5)] * len(dt)
    lower = [c - h for c, h in zip(corners, half, strict=True)]
    upper = [c + h for c, h in zip(corners, half, strict=True)]
    result, unc = evaluate_with_uncertainty(gt, dt, lower, upper)
    values = result.to_dict()
    standard = evaluate(gt, dt).to_dict()
    for key, value in standard.items():
        assert values[key] == pytest.approx(value), key
    for d in ("easy", "moderate", "hard"):
        for r in ("R40", "R11"):
            assert values[f"Car_3d_unc/{d}_{r}"] >= values[f"Car_3d/{d}_{r}"]
    # Bounds of +-0.5 m hold every shifted gt up to 0.5 m plus the 0.7-IoU slack.
    assert values["Car_3d_unc/moderate_R40"] > values["Car_3d/moderate_R40"]
    assert unc.mau == pytest.approx(1.0)


def test_frame_count_and_rows_must_agree():
    gt, dt, corners = _shifted_frames(np.random.default_rng(2), n=3)
    with pytest.raises(ValueError, match="one entry per frame"):
        evaluate_uncertainty(gt, dt, corners[:2], corners[:2])
    with pytest.raises(ValueError, match="bounds rows"):
        evaluate_uncertainty(gt, dt, [np.zeros((2, 8, 3))] * 3, [np.zeros((2, 8, 3))] * 3)
    with pytest.raises(ValueError, match="iou_threshold"):
        evaluate_uncertainty(gt, dt, corners, corners, config=EvalConfig(iou_threshold=0.0))


def test_interval_score_closed_form():
    lower, upper = np.zeros((1, 8, 3)), np.full((1, 8, 3), 0.2)
    y = np.full((1, 8, 3), 0.1)
    np.testing.assert_allclose(interval_score(y, lower, upper, 0.1), [0.2])
    # One coordinate 0.3 above its interval: 0.2 + (2 / 0.1) 0.3 = 6.2 there.
    y[0, 3, 1] = 0.5
    np.testing.assert_allclose(interval_score(y, lower, upper, 0.1), [(23 * 0.2 + 6.2) / 24])
    with pytest.raises(ValueError, match="alpha"):
        interval_score(y, lower, upper, 1.0)


def honest_frame() -> tuple[
    list[ObjectLabels], list[ObjectLabels], list[np.ndarray], list[np.ndarray]
]:
    """One frame: cars at x = 0, 10, -10 (visible, 80 px) and -20 (10 px high).

    Det A (0.9) fits the car at 0; det B (0.8) sits 0.5 m from the car at 10,
    turned across it (3D IoU 0.258): IoU 0.7 rejects it, the centre rule
    keeps it. Both have bounds +-0.1 m around their own corners, so A covers
    its car and B only the 8 y coordinates (same height and ground).
    """
    g = cars([0.0, 10.0, -10.0, -20.0])
    g.bbox[3] = [100.0, 100.0, 120.0, 110.0]
    d = cars([0.0, 10.5], score=[0.9, 0.8])
    d.rotation_y[1] = np.pi / 2
    corners = boxes_to_corners(d.boxes)
    return [g], [d], [corners - 0.1], [corners + 0.1]


def test_headline_coverage_is_over_every_centre_matched_box():
    gt, dt, lower, upper = honest_frame()
    assert float(iou_3d(dt[0].boxes[1:], gt[0].boxes[1:2])[0, 0]) == pytest.approx(2.56 / 9.92)
    result = evaluate_uncertainty(gt, dt, lower, upper)
    assert result.match == "centre" and result.num_matched == 2
    assert result.coverage_coordinate == pytest.approx((24 + 8) / 48)
    assert result.coverage_box == pytest.approx(1 / 2)
    # Conditional on a good box (IoU >= 0.7) only A counts, and it is covered.
    assert result.num_matched_iou_conditional == 1
    assert result.coverage_coordinate_iou_conditional == 1.0
    assert result.coverage_box_iou_conditional == 1.0
    assert result.by_iou is not None
    good, bad = result.by_iou["iou_ge_0.7"], result.by_iou["iou_lt_0.3"]
    assert (good.num_matched, good.coverage_box, good.mau) == (1, 1.0, pytest.approx(0.2))
    assert (bad.num_matched, bad.coverage_box) == (1, 0.0)
    assert bad.coverage_coordinate == pytest.approx(8 / 24)
    assert result.by_iou["iou_0.5_0.7"].num_matched == 0
    assert np.isnan(result.by_iou["iou_0.3_0.5"].coverage_coordinate)
    # A scores its width, B its width plus 20 x its misses: far more.
    scores = matched_objects(gt, dt, lower, upper).interval_score
    assert scores is not None and scores[0] == pytest.approx(0.2) and scores[1] > 5.0
    assert result.interval_score == pytest.approx(scores.mean())
    # Three of the cars are visible (moderate), two of them detected.
    assert (result.num_visible, result.detected_share) == (3, pytest.approx(2 / 3))
    figures = result.to_dict()
    assert figures["coverage_box_iou_conditional"] == 1.0
    assert figures["num_matched_iou_lt_0.3"] == 1.0
    assert figures["detected_share_moderate"] == pytest.approx(2 / 3)
    assert "centre distance < 2 m" in result.table() and "conditional" in result.table()
    # The former rule, on request, reports only the good box.
    old = evaluate_uncertainty(gt, dt, lower, upper, match="iou")
    assert (old.num_matched, old.coverage_box, old.by_iou) == (1, 1.0, None)
    # At 4x KITTI's image height, 80 px is below the scaled 25 px: nothing is visible.
    tall = evaluate_uncertainty(gt, dt, lower, upper, image_scale=4.0)
    assert tall.num_visible == 0 and np.isnan(tall.detected_share)
    with pytest.raises(ValueError, match="match must be one of"):
        evaluate_uncertainty(gt, dt, lower, upper, match="nearest")
