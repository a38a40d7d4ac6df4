"""The detector checkpoint shipped in the package loads and finds cars in sandbox frames."""

from __future__ import annotations

import numpy as np

from detector.boxes.iou import iou_2d
from detector.detect import DetectorConfig, MCFFDetector
from detector.io.checkpoint import default_checkpoint_path, load_checkpoint
from mcff_gym.sandbox import SandboxConfig, iter_frames


def test_the_default_checkpoint_ships_small_and_calibrated():
    path = default_checkpoint_path()
    assert path.is_file(), f"no shipped checkpoint at {path}"
    assert path.stat().st_size < 10 * 2**20
    payload = load_checkpoint("default")
    assert {"coordinate", "boxwise", "mondrian"} <= set(payload["calibrators"])
    assert "command" in payload["meta"] or "calibration" in payload["meta"]


def test_the_default_checkpoint_detects_cars_in_generated_frames():
    detector = MCFFDetector.from_checkpoint("default", DetectorConfig(num_threads=1))
    # Clear weather, a fresh seed (never a training seed): cars near enough to label.
    frames = [c.frame for c in iter_frames(SandboxConfig(frames=4, seed=777, weather="clear"))]
    matched = gt_total = 0
    for frame in frames:
        det = detector.detect(frame)
        assert np.isfinite(det.corners).all() and np.isfinite(det.lower).all()
        assert (det.lower <= det.corners).all() and (det.corners <= det.upper).all()
        assert frame.labels is not None
        near = frame.labels.select((frame.labels.bbox[:, 3] - frame.labels.bbox[:, 1]) >= 15)
        gt_total += len(near)
        if len(det) and len(near):
            matched += int((iou_2d(near.bbox, det.bbox).max(axis=1) >= 0.5).sum())
    assert gt_total > 0
    # An untrained network finds essentially none of them; the shipped one most.
    assert matched >= 0.5 * gt_total, (matched, gt_total)


# Measured when shipping (2026-12-24, the second and the third round's files alike) on the
# frames below: accounted 0.972 of 36 visible cars (35 held). The floor leaves room for
# platform float drift, not for a worse calibration.
ACCOUNTED_FLOOR = 0.85


def test_the_default_checkpoint_accounts_for_the_visible_cars_of_a_small_mix():
    """Object level: each visible (moderate) car is held by its bounds or beyond its
    corridor's certified clear range, on fresh mix frames (docs/design.md §5)."""
    from detector.conformal.clear_range import evaluate_accounted, frame_cars

    detector = MCFFDetector.from_checkpoint("default", DetectorConfig(num_threads=1))
    assert detector.active_clear_range() is not None, "the shipped defaults carry a clear range"
    config = SandboxConfig(frames=24, seed=4999, weather="mix")
    per_frame, ranges = [], []
    for captured in iter_frames(config):
        frame = captured.frame
        det = detector.detect(frame)
        assert det.clear_range_m.shape == (5,) and det.corridor_edges_m.shape == (6,)
        assert np.all((det.clear_range_m >= 0) & (det.clear_range_m <= 80.0))
        assert frame.labels is not None
        scale = frame.meta.image_scale if frame.meta is not None else 1.0
        per_frame.append(
            frame_cars(frame.labels, scale, det.corners, det.lower, det.upper, det.score)
        )
        ranges.append(det.clear_range_m)
    table = evaluate_accounted(
        per_frame, np.stack(ranges), detector.active_clear_range().calibrator.edges
    )
    summary = table.share.summary
    assert summary.n_cars >= 30, summary
    assert summary.accounted_share >= ACCOUNTED_FLOOR, summary
