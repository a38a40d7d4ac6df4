"""Greedy matching by score, with IoU and with an arbitrary affinity."""

from __future__ import annotations

import numpy as np
import pytest

from detector.boxes.iou import iou_3d
from detector.boxes.matching import (
    bev_centre_distance,
    greedy_match,
    match_by_centre,
    match_detections,
)


def boxes(x: list[float]) -> np.ndarray:
    """(N, 7) cars 20 m ahead, side by side at lateral offsets ``x`` (m)."""
    return np.array([[1.5, 1.6, 3.9, xi, 1.6, 20.0, 0.0] for xi in x]).reshape(len(x), 7)


def test_matching_is_greedy_by_score():
    gt = boxes([0.0, 10.0])
    # Det 0 (score 0.6) sits exactly on gt 0; det 1 (0.9) is 0.3 m off it and
    # takes it first; det 0 then finds gt 0 taken and gt 1 too far.
    dets = boxes([0.0, 0.3, 30.0])
    match = match_detections(dets, [0.6, 0.9, 0.8], gt, 0.7)
    np.testing.assert_array_equal(match, [-1, 0, -1])
    # IoU >= threshold is inclusive: a pair matches at exactly its own IoU.
    iou = float(iou_3d(dets[1:2], gt[:1])[0, 0])
    assert iou == pytest.approx(3.6 / 4.2)
    np.testing.assert_array_equal(match_detections(dets[1:2], [1.0], gt, iou), [0])
    above = np.nextafter(iou, 1.0)
    np.testing.assert_array_equal(match_detections(dets[1:2], [1.0], gt, above), [-1])


def test_no_detections_or_no_ground_truth_match_nothing():
    assert match_detections(np.zeros((0, 7)), [], boxes([0.0]), 0.5).shape == (0,)
    no_gt = np.zeros((0, 7))
    np.testing.assert_array_equal(match_detections(boxes([0.0]), [1.0], no_gt, 0.5), [-1])


def test_greedy_match_takes_the_best_free_row_and_ties_keep_the_lower_index():
    # Scores tie for detections 0 and 2: the stable order lets detection 0 go
    # first. It takes column 1 (affinity 5); detection 2 then gets column 0,
    # and detection 1 finds only column 2, below the threshold.
    affinity = np.array([[1.0, 5.0, 0.0], [0.0, 4.0, 0.5], [3.0, 6.0, 0.0]])
    np.testing.assert_array_equal(greedy_match(affinity, [0.5, 0.1, 0.5], 1.0), [1, -1, 0])
    # A negative threshold accepts negated distances.
    distance = np.array([[1.5], [0.5]])
    np.testing.assert_array_equal(greedy_match(-distance, [0.9, 0.1], -2.0), [0, -1])


def test_greedy_match_refuses_an_affinity_of_the_wrong_shape():
    with pytest.raises(ValueError, match="affinity"):
        greedy_match(np.zeros((3, 2)), [1.0, 2.0], 0.5)


def at(xz: list[tuple[float, float]], ry: float = 0.0, y: float = 1.6) -> np.ndarray:
    """(N, 7) cars with bottom-face centres at camera ``(x, z)`` pairs (m)."""
    return np.array([[1.5, 1.6, 3.9, x, y, z, ry] for x, z in xz]).reshape(len(xz), 7)


def test_centre_matching_is_greedy_by_score_to_the_nearest_free_car():
    gt = at([(0.0, 20.0), (3.0, 20.0)])
    # Det 1 (0.9) is nearest gt 1 (0.5 m) and goes first; det 0 (0.8) is 1.0 m
    # from gt 0 and 2.0 m from gt 1; det 2 (0.1) finds both taken.
    dets = at([(1.0, 20.0), (2.5, 20.0), (0.2, 20.0)])
    np.testing.assert_array_equal(match_by_centre(dets, [0.8, 0.9, 0.1], gt), [0, 1, -1])
    # With det 2 scored highest it takes gt 0 (0.2 m), det 1 takes gt 1, and
    # det 0 finds both taken.
    np.testing.assert_array_equal(match_by_centre(dets, [0.5, 0.6, 0.9], gt), [-1, 1, 0])
    np.testing.assert_allclose(bev_centre_distance(dets[:1], gt), [[1.0, 2.0]])


def test_centre_matching_bound_is_strict():
    gt = at([(0.0, 20.0)])
    # x offsets that are exact in binary: 2.0 m is out, the float below it in.
    inside = float(np.nextafter(2.0, 0.0))
    assert match_by_centre(at([(2.0, 20.0)]), [1.0], gt)[0] == -1
    assert match_by_centre(at([(inside, 20.0)]), [1.0], gt)[0] == 0
    assert match_by_centre(at([(0.0, 21.0)]), [1.0], gt, max_distance_m=1.0)[0] == -1
    assert match_by_centre(at([(0.0, 21.0)]), [1.0], gt, max_distance_m=1.5)[0] == 0
    # The camera y of the centre takes no part: bird's-eye distance only.
    assert match_by_centre(at([(0.0, 20.0)], y=9.0), [1.0], gt)[0] == 0
    with pytest.raises(ValueError, match="max_distance_m"):
        match_by_centre(gt, [1.0], gt, max_distance_m=0.0)


def test_centre_matching_ties_keep_score_order_and_the_lower_car():
    gt = at([(-1.0, 20.0), (1.0, 20.0)])
    # Det 0 sits midway: both cars at 1 m, the lower row wins. Det 1 ties det 0
    # in score and comes after it (stable order), so it gets the other car.
    dets = at([(0.0, 20.0), (0.0, 20.0)])
    np.testing.assert_array_equal(match_by_centre(dets, [0.5, 0.5], gt), [0, 1])
    np.testing.assert_array_equal(match_by_centre(dets[::-1], [0.4, 0.5], gt), [1, 0])


def test_centre_matching_accepts_a_box_that_iou_rejects():
    gt = at([(0.0, 20.0)])
    # Same centre, turned 90 degrees and half the size: a bad box of the right car.
    bad = np.array([[0.8, 0.8, 2.0, 0.5, 1.6, 20.5, np.pi / 2]])
    assert float(iou_3d(bad, gt)[0, 0]) < 0.3
    assert match_detections(bad, [1.0], gt, 0.7)[0] == -1
    assert match_by_centre(bad, [1.0], gt)[0] == 0
    # Nothing to match against, or nothing to match.
    assert match_by_centre(np.zeros((0, 7)), [], gt).shape == (0,)
    np.testing.assert_array_equal(match_by_centre(bad, [1.0], np.zeros((0, 7))), [-1])
