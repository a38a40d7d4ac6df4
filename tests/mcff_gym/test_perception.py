"""Perception modes, coverage against ground truth, and online calibration (ACI)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import detector.io.checkpoint
from detector.boxes.geometry import boxes_to_corners
from detector.conformal.calibrators import aci_error_bound
from detector.frames import Detections, Frame, ObjectLabels
from detector.io.checkpoint import CheckpointError
from mcff_gym.drive_config import DriveConfig
from mcff_gym.perception import Perception, oracle_detections
from mcff_gym.sensing.camera import CameraConfig, calibration
from mcff_gym.sensing.rig import RigConfig

CALIB = calibration(CameraConfig(), RigConfig())


def labels(boxes: np.ndarray) -> ObjectLabels:
    n = len(boxes)
    return ObjectLabels(
        type=np.full(n, "Car"),
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=np.zeros(n),
        bbox=np.tile([10.0, 20.0, 60.0, 50.0], (n, 1)),
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
    )


BOXES = np.array(
    [
        [1.5, 1.8, 4.0, 0.0, 1.65, 15.0, 1.5],
        [1.6, 1.7, 4.2, 4.0, 1.65, 30.0, 1.6],
        [1.4, 1.9, 3.9, -4.0, 1.65, 45.0, 1.5],
    ]
)
FRAME = Frame(
    frame_id="000000",
    image=np.zeros((128, 416, 3), dtype=np.uint8),
    points=np.zeros((0, 4), dtype=np.float32),
    calib=CALIB,
    labels=labels(BOXES),
)


def test_oracle_detections_are_the_ground_truth_with_zero_width_bounds() -> None:
    assert FRAME.labels is not None
    dets = oracle_detections(FRAME.labels)
    np.testing.assert_array_equal(dets.boxes, BOXES)
    np.testing.assert_array_equal(dets.lower, dets.corners)
    np.testing.assert_array_equal(dets.upper, dets.corners)
    np.testing.assert_array_equal(dets.nmi, 1.0)
    np.testing.assert_array_equal(dets.mau, 0.0)
    assert len(oracle_detections(ObjectLabels.empty())) == 0


def test_oracle_perception_covers_its_own_ground_truth() -> None:
    perception = Perception(DriveConfig(perception="oracle"))
    result = perception.perceive(FRAME, boxes_to_corners(BOXES))
    np.testing.assert_array_equal(result.match, [0, 1, 2])
    assert result.coverage == 1.0 and perception.running_coverage == 1.0
    # Ground truth shifted by 1 cm leaves zero-width bounds uncovered.
    result = perception.perceive(FRAME, boxes_to_corners(BOXES) + 0.01)
    assert result.coverage == 0.0 and perception.running_coverage == 0.5
    perception.reset()
    assert perception.running_coverage is None


class NoisyPerception(Perception):
    """Detections at the ground-truth boxes with fixed +-0.5 m bounds."""

    def detect(self, frame: Frame) -> tuple[Detections, dict[str, float]]:
        assert frame.labels is not None, "the env's frames carry their ground truth"
        dets = oracle_detections(frame.labels)
        return (
            Detections(
                boxes=dets.boxes,
                corners=dets.corners,
                lower=dets.corners - 0.5,
                upper=dets.corners + 0.5,
                bbox=dets.bbox,
                score=dets.score,
                nmi=dets.nmi,
                mau=np.ones(len(dets)),
            ),
            {},
        )


def test_aci_tracks_the_target_miscoverage_while_noise_drifts() -> None:
    alpha, gamma, steps = 0.1, 0.05, 400
    perception = NoisyPerception(
        DriveConfig(perception="oracle", online_calibration=True, aci_alpha=alpha, aci_gamma=gamma)
    )
    rng = np.random.default_rng(0)
    truth = boxes_to_corners(BOXES)
    alphas = []
    for t in range(steps):
        sigma = 0.1 if t < steps // 2 else 0.6  # the weather worsens half-way
        result = perception.perceive(FRAME, truth + rng.normal(0.0, sigma, truth.shape))
        alphas.append(result.alpha_t)
        assert np.all(np.isfinite(result.detections.lower))
    aci = perception._aci
    assert aci is not None
    # Gibbs & Candes' bound holds for any sequence, counted from the fit (after warm-up).
    assert abs(aci.error_rate - alpha) <= aci_error_bound(alpha, gamma, aci.n_steps)
    assert abs(aci.error_rate - alpha) < 0.05
    assert alphas[0] is None  # warm-up: 3 objects a step, 9 needed
    # Bounds widen (alpha_t falls) after the shift; the final MAU exceeds the raw 1 m.
    assert result.detections.mau.mean() > 1.0
    perception.reset()
    assert perception._aci is None


def test_missing_default_checkpoint_fails_at_construction_naming_the_file(
    tmp_path, monkeypatch
) -> None:
    missing = tmp_path / "mcff_default.pt"
    monkeypatch.setattr(detector.io.checkpoint, "default_checkpoint_path", lambda: missing)
    with pytest.raises(CheckpointError, match=str(missing)):
        Perception(DriveConfig(perception="mcff", detector_checkpoint="default"))


def test_untrained_detector_gives_finite_detections(untrained_checkpoint: Path) -> None:
    perception = Perception(
        DriveConfig(perception="mcff", detector_checkpoint=str(untrained_checkpoint))
    )
    rng = np.random.default_rng(1)
    frame = Frame(
        frame_id="000001",
        image=rng.integers(0, 256, (128, 416, 3), dtype=np.uint8),
        points=np.column_stack([rng.uniform(2, 40, (500, 3)), rng.uniform(0, 1, 500)]).astype(
            np.float32
        ),
        calib=CALIB,
        labels=labels(BOXES),
    )
    result = perception.perceive(frame, boxes_to_corners(BOXES))
    dets = result.detections
    for name in ("boxes", "corners", "lower", "upper", "score", "nmi", "mau"):
        assert np.all(np.isfinite(getattr(dets, name))), name
    assert set(result.timings_ms) == {"detector", "coverage"}


def test_detector_lidar_replaces_the_checkpoints_lidar_stage(untrained_checkpoint: Path) -> None:
    config = DriveConfig(perception="mcff", detector_checkpoint=str(untrained_checkpoint))
    stored = Perception(config).detector
    assert stored is not None and stored.lidar_config.near_clutter_points_1m == 60.0
    replaced = Perception(
        DriveConfig(
            perception="mcff",
            detector_checkpoint=str(untrained_checkpoint),
            detector_lidar={"near_clutter_points_1m": 0},
        )
    ).detector
    assert replaced is not None and replaced.lidar_config.near_clutter_points_1m == 0.0
    # Bad names and values fail when the config is built, naming the field.
    for bad, named in (
        ({"near_clutter": 0}, "near_clutter"),
        ({"near_clutter_points_1m": -1}, "near_clutter_points_1m"),
        ([("near_clutter_points_1m", 0)], "dict"),
    ):
        with pytest.raises(ValueError, match=named):
            DriveConfig(detector_lidar=bad)  # type: ignore[arg-type]
