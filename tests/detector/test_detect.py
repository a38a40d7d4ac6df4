"""``MCFFDetector``: the detection contract on synthetic frames, with an untrained checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.bench import synthetic_frame
from detector.boxes.geometry import boxes_to_corners
from detector.detect import DetectorConfig, MCFFDetector, finalise_bounds
from detector.frames import Detections, Frame
from detector.io.checkpoint import CheckpointError
from detector.proposals.proposal_set import Proposals


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, write_untrained_checkpoint):
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    write_untrained_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def detector(checkpoint) -> MCFFDetector:
    return MCFFDetector.from_checkpoint(checkpoint, DetectorConfig(calibration="none"))


@pytest.fixture(scope="module")
def frame() -> Frame:
    return synthetic_frame(4, np.random.default_rng(3))


def check_valid(det: Detections) -> None:
    k = len(det)
    assert det.boxes.shape == (k, 7) and det.corners.shape == (k, 8, 3)
    assert det.bbox.shape == (k, 4) and det.nmi.shape == (k,) and det.mau.shape == (k,)
    for name in ("boxes", "corners", "lower", "upper", "bbox", "score", "nmi", "mau"):
        assert np.all(np.isfinite(getattr(det, name))), name
    assert np.all(det.lower <= det.corners) and np.all(det.corners <= det.upper)
    assert np.all((det.score >= 0) & (det.score <= 1))
    np.testing.assert_allclose(det.mau, (det.upper - det.lower).reshape(k, 24).mean(axis=1))


def test_oracle_gives_one_detection_per_gt_box_before_nms(detector, frame):
    oracle = detector.with_config(
        DetectorConfig(proposals="oracle", calibration="none", nms_iou_bev=1.0, score_threshold=0)
    )
    det = oracle.detect(frame)
    assert len(det) == len(frame.labels)
    check_valid(det)
    # Rows keep the proposal's 2D box: the oracle boxes, in score (all 1) order.
    np.testing.assert_allclose(np.sort(det.bbox, axis=0), np.sort(frame.labels.bbox, axis=0))


def test_detect_is_valid_deterministic_and_leaves_the_frame_alone(detector, frame):
    image, points = frame.image.copy(), frame.points.copy()
    first = detector.detect(frame)
    second = detector.detect(frame)
    check_valid(first)
    np.testing.assert_array_equal(frame.image, image)
    np.testing.assert_array_equal(frame.points, points)
    np.testing.assert_array_equal(first.corners, second.corners)
    timings = detector.last_timings
    assert timings.total_ms >= timings.network_ms >= 0
    assert timings.num_proposals >= len(first)


def test_black_image_gives_finite_detections_from_lidar(detector, frame):
    black = Frame("black", np.zeros_like(frame.image), frame.points, frame.calib, frame.labels)
    det = detector.detect(black)
    check_valid(det)
    # The RGB proposal net sees nothing on a constant image; LiDAR alone proposes.
    assert len(detector.rgb_proposals(black)) == 0
    assert len(detector.lidar_proposals(black)) > 0


def test_empty_point_cloud_and_empty_frustums_stay_finite(detector, frame):
    empty = Frame("empty", frame.image, np.zeros((0, 4), np.float32), frame.calib, frame.labels)
    check_valid(detector.detect(empty))
    oracle = detector.with_config(
        DetectorConfig(proposals="oracle", calibration="none", nms_iou_bev=1.0, score_threshold=0)
    )
    det = oracle.detect(empty)  # every frustum is empty
    assert len(det) == len(frame.labels)
    check_valid(det)


def test_no_proposals_gives_empty_detections(detector, frame):
    black = Frame("black", np.zeros_like(frame.image), frame.points, frame.calib)
    rgb_only = detector.with_config(DetectorConfig(proposals="rgb", calibration="none"))
    det = rgb_only.detect(black)
    assert len(det) == 0
    check_valid(det)
    assert len(detector.detect_timed(frame, proposals=Proposals.empty()).detections) == 0


def test_raw_gives_one_row_per_box(detector, frame):
    raw = detector.raw(frame, frame.labels.bbox)
    assert raw.corners.shape == (len(frame.labels), 8, 3)
    assert np.all(raw.q_lo <= raw.corners) and np.all(raw.corners <= raw.q_hi)
    assert len(detector.raw(frame, np.zeros((0, 4))).boxes) == 0


def test_oracle_without_labels_is_an_error(detector, frame):
    oracle = detector.with_config(DetectorConfig(proposals="oracle", calibration="none"))
    with pytest.raises(ValueError, match="labels"):
        oracle.detect(Frame("x", frame.image, frame.points, frame.calib))


def test_finalise_bounds_contains_the_mean_and_caps_infinities():
    corners = boxes_to_corners(np.array([[1.5, 1.6, 3.9, 0.0, 1.6, 20.0, 0.3]]))
    lower = np.full_like(corners, -np.inf)
    upper = corners - 0.2  # shrunk past the mean corners by a negative offset
    lo, hi = finalise_bounds(corners, lower, upper, max_half_width_m=7.0)
    np.testing.assert_allclose(lo, corners - 7.0)
    np.testing.assert_allclose(hi, corners)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("proposals", "yolo"),
        ("calibration", "isotonic"),
        ("score_threshold", 1.5),
        ("nms_iou_bev", -0.1),
        ("max_proposals", 0),
        ("proposal_box_nms_iou", 1.5),
        ("proposal_box_nms_iou", "0.5"),
        ("num_threads", 0),
        ("max_half_width_m", float("inf")),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"DetectorConfig.{field}"):
        DetectorConfig(**{field: value})


def test_missing_calibrator_names_the_checkpoint(checkpoint):
    with pytest.raises(CheckpointError, match=str(checkpoint)):
        MCFFDetector.from_checkpoint(checkpoint)  # default calibration "coordinate"


def test_num_threads_is_restored(detector, frame):
    before = torch.get_num_threads()
    one = detector.with_config(DetectorConfig(calibration="none", num_threads=1))
    one.detect(frame)
    assert torch.get_num_threads() == before


def _with_recorded_decoding(source, path, recorded) -> None:
    """``source`` rewritten with a calibration record of RGB decoding ``recorded``."""
    from detector.io.checkpoint import load_checkpoint, save_checkpoint

    payload = load_checkpoint(source)
    meta = dict(payload.get("meta", {}))
    meta["calibration"] = {"split": "val"}
    if recorded != "absent":
        meta["calibration"]["proposal_box_nms_iou"] = recorded
    save_checkpoint(
        path,
        configs=payload["configs"],
        models=payload["models"],
        calibrators=payload.get("calibrators", {}),
        meta=meta,
    )


@pytest.mark.parametrize(
    ("recorded", "wanted", "warns"),
    [
        (0.5, 0.5, False),
        (0.5, 0.7, True),
        (0.5, None, True),
        (None, None, False),
        (None, 0.5, True),
        ("absent", 0.5, True),  # calibrated before the box NMS: the 3 x 3 peaks
        ("absent", None, False),
    ],
)
def test_a_decoding_other_than_the_calibrated_one_warns(
    untrained_checkpoint, tmp_path, recwarn, recorded, wanted, warns
):
    path = tmp_path / "recorded.pt"
    _with_recorded_decoding(untrained_checkpoint, path, recorded)
    config = DetectorConfig(calibration="coordinate", proposal_box_nms_iou=wanted)
    detector = MCFFDetector.from_checkpoint(path, config)
    hits = [w for w in recwarn if "calibrated with RGB decoding" in str(w.message)]
    assert len(hits) == int(warns)
    if warns:
        assert str(path) in str(hits[0].message)
    # Uncalibrated runs (as `calibrate` loads) and a switch back are not warned about.
    recwarn.clear()
    detector.with_config(DetectorConfig(calibration="none", proposal_box_nms_iou=wanted))
    assert not [w for w in recwarn if "calibrated with RGB decoding" in str(w.message)]


def test_a_checkpoint_without_a_calibration_record_is_not_checked(untrained_checkpoint, recwarn):
    MCFFDetector.from_checkpoint(
        untrained_checkpoint, DetectorConfig(calibration="coordinate", proposal_box_nms_iou=None)
    )
    assert not [w for w in recwarn if "calibrated with RGB decoding" in str(w.message)]


def test_the_shipped_checkpoint_runs_with_the_decoding_it_was_calibrated_with(recwarn):
    from detector.io.checkpoint import load_checkpoint

    record = load_checkpoint("default")["meta"]["calibration"]
    assert record["proposal_box_nms_iou"] == DetectorConfig().proposal_box_nms_iou
    MCFFDetector.from_checkpoint("default")
    assert not [w for w in recwarn if "calibrated with RGB decoding" in str(w.message)]
