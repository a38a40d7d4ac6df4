"""The clear range in the detector's life cycle: matching, visibility, the checkpoint
entry and detect() (untrained checkpoint, synthetic frames). The calibration end to
end is in tests/mcff/test_cli_clear_range.py."""

from __future__ import annotations

import numpy as np
import pytest

from detector.bench import synthetic_frame
from detector.boxes.geometry import boxes_to_corners
from detector.condition import CONDITION_FEATURES
from detector.conformal.clear_range import (
    CHECKPOINT_KEY,
    ClearRangeCalibrator,
    ClearRangeConfig,
    ClearRangeEntry,
    VisibleCars,
    match_cars,
    visible_cars,
)
from detector.detect import DetectorConfig, MCFFDetector
from detector.frames import ObjectLabels
from detector.io.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def _box_corners(x: float, z: float) -> np.ndarray:
    return boxes_to_corners(np.array([[1.5, 1.6, 3.9, x, 1.6, z, 0.0]]))[0]


def _entry(threshold: float, bounds: str = "boxwise", seed: int = 0) -> ClearRangeEntry:
    """A clear range fitted on random frames with the detector's feature count."""
    rng = np.random.default_rng(seed)
    n, f = 60, len(CONDITION_FEATURES)
    cars = VisibleCars(
        frame=np.arange(n, dtype=np.int64),
        x=rng.uniform(-9.0, 9.0, n),
        z=rng.uniform(5.0, 60.0, n),
        match_score=np.full(n, -np.inf),
        contained=np.zeros(n, dtype=bool),
        n_frames=n,
    )
    calibrator = ClearRangeCalibrator(ClearRangeConfig(alpha=0.2, mondrian_bins=1)).fit(
        cars,
        rng.normal(size=(n, f)),
        rng,
        score_threshold=threshold,
        feature_names=CONDITION_FEATURES,
    )
    return ClearRangeEntry(calibrator, bounds, "merged", 0.05)


# --------------------------------------------------------------------------- #
# Matching and visibility
# --------------------------------------------------------------------------- #


def test_match_cars_is_strict_at_two_metres_and_greedy_by_score():
    car = _box_corners(0.0, 20.0)
    at_limit = car + np.array([2.0, 0.0, 0.0])
    just_inside = car + np.array([1.999, 0.0, 0.0])
    # The centres (corner means) lie exactly 2 m apart: the rule's limit, not a match.
    assert at_limit.mean(axis=0)[0] - car.mean(axis=0)[0] == 2.0
    for det, expected in ((at_limit, -1), (just_inside, 0)):
        match = match_cars(det[None], det[None] - 1, det[None] + 1, np.ones(1), car[None])
        assert match.detection.tolist() == [expected]
    # Two detections near one car: the higher-scored one takes it, though farther.
    dets = np.stack([car + [0.2, 0, 0], car + [1.0, 0, 0]])
    match = match_cars(dets, dets - 3, dets + 3, np.array([0.2, 0.9]), car[None])
    assert match.detection.tolist() == [1] and match.score.tolist() == [0.9]
    assert match.contained.tolist() == [True]


def test_visible_cars_follow_the_moderate_rule_with_scaled_heights():
    scale = 0.5  # 25 px at KITTI's height is 12.5 px here
    heights = np.array([12.5, 12.4, 30.0, 30.0, 30.0, 30.0])
    labels = ObjectLabels(
        type=np.array(["Car", "Car", "car", "Van", "Car", "Car"]),
        truncated=np.array([0.0, 0.0, 0.30, 0.0, 0.31, 0.0]),
        occluded=np.array([1, 0, 0, 0, 0, 2]),
        alpha=np.zeros(6),
        bbox=np.stack([np.zeros(6), np.zeros(6), np.full(6, 40.0), heights], axis=1),
        dimensions=np.tile([1.5, 1.6, 3.9], (6, 1)),
        location=np.tile([0.0, 1.6, 20.0], (6, 1)),
        rotation_y=np.zeros(6),
    )
    assert visible_cars(labels, scale).tolist() == [True, False, True, False, False, False]


# --------------------------------------------------------------------------- #
# The checkpoint entry and detect()
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, write_untrained_checkpoint):
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    return write_untrained_checkpoint(path, small=True, calibrators=("coordinate", "boxwise"))


@pytest.fixture(scope="module")
def detector(checkpoint) -> MCFFDetector:
    return MCFFDetector.from_checkpoint(checkpoint)


@pytest.fixture(scope="module")
def frame():
    return synthetic_frame(4, np.random.default_rng(3))


def test_entry_round_trip_and_when_it_applies():
    entry = _entry(0.3)
    again = ClearRangeEntry.from_dict(entry.to_dict())
    phi = np.random.default_rng(1).normal(size=len(CONDITION_FEATURES))
    np.testing.assert_array_equal(again.calibrator.predict(phi), entry.calibrator.predict(phi))
    assert again.fitted_threshold == 0.3
    assert entry.applies("boxwise", "merged", 0.05) and entry.applies("boxwise", "merged", 0.3)
    assert not entry.applies("coordinate", "merged", 0.05)
    assert not entry.applies("boxwise", "rgb", 0.05)
    assert not entry.applies("boxwise", "merged", 0.31)
    with pytest.raises(ValueError, match="kind"):
        ClearRangeEntry.from_dict({"kind": "coordinate"})


def test_old_checkpoint_has_no_clear_range_but_measures_the_condition(detector, frame):
    assert detector.clear_range is None
    result = detector.detect_timed(frame)
    det = result.detections
    assert det.clear_range_m.shape == (0,) and det.corridor_edges_m.shape == (0,)
    assert det.condition.shape == (len(CONDITION_FEATURES),)
    assert np.all(np.isfinite(det.condition))
    assert result.timings.condition_ms > 0.0


def test_detect_reports_the_clear_range_at_its_fitted_threshold(detector, frame):
    base = detector.with_config(DetectorConfig(score_threshold=0.0))
    all_det = base.detect(frame)
    assert len(all_det) >= 2, "the synthetic frame must give detections to threshold"
    threshold = float(np.median(all_det.score))
    entry = _entry(threshold)
    states = {**detector.calibrators, CHECKPOINT_KEY: entry.to_dict()}
    with_range = detector.with_calibrators(states)
    det = with_range.detect(frame)
    # Exactly the detections scoring >= the fitted threshold, the per-frame fields filled.
    np.testing.assert_array_equal(
        np.sort(det.score), np.sort(all_det.score[all_det.score >= threshold])
    )
    np.testing.assert_allclose(det.clear_range_m, entry.calibrator.predict(det.condition))
    np.testing.assert_array_equal(det.corridor_edges_m, entry.calibrator.edges)
    np.testing.assert_array_equal(det.condition, all_det.condition)
    # Another bounds kind, or a threshold above the fitted one: no clear range, own threshold.
    for config in (
        DetectorConfig(calibration="coordinate"),
        DetectorConfig(score_threshold=min(1.0, threshold + 0.01)),
    ):
        other = with_range.with_config(config).detect(frame)
        assert other.clear_range_m.shape == (0,)
        assert len(other.condition) == len(CONDITION_FEATURES)
    low = with_range.with_config(DetectorConfig(calibration="coordinate", score_threshold=0.0))
    assert len(low.detect(frame)) == len(all_det)


def test_a_frame_without_proposals_still_gets_its_clear_range(detector, frame):
    entry = _entry(0.2)
    with_range = detector.with_calibrators(
        {**detector.calibrators, CHECKPOINT_KEY: entry.to_dict()}
    )
    blind = type(frame)(frame.frame_id, np.zeros_like(frame.image), frame.points[:0], frame.calib)
    det = with_range.detect(blind)
    assert len(det) == 0 and det.clear_range_m.shape == (entry.calibrator.n_corridors,)
    np.testing.assert_allclose(det.clear_range_m, entry.calibrator.predict(det.condition))


def test_a_bad_clear_range_in_the_checkpoint_is_a_checkpoint_error(tmp_path, checkpoint):
    payload = load_checkpoint(checkpoint)
    state = _entry(0.2).to_dict()
    state["calibrator"]["feature_names"] = ["a", "b"]
    bad = tmp_path / "bad.pt"
    save_checkpoint(
        bad,
        configs=payload["configs"],
        models=payload["models"],
        calibrators={**payload["calibrators"], CHECKPOINT_KEY: state},
    )
    with pytest.raises(CheckpointError, match=r"bad\.pt.*condition features"):
        MCFFDetector.from_checkpoint(bad)
