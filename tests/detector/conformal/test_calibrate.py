"""Conformal calibration: fitted on synthetic arrays, and stored into a checkpoint."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from detector.bench import synthetic_frame
from detector.boxes.geometry import boxes_to_corners
from detector.conformal.calibrate import (
    DEFAULT_NMI_EDGES,
    CalibrationSet,
    calibrate,
    calibration_match,
    collect_calibration_set,
    fit_calibrators,
    nmi_quantile_edges,
)
from detector.conformal.calibrators import (
    BoxwiseCQR,
    CoordinateCQR,
    MondrianCQR,
    NormalizedCQR,
    SmallCalibrationSetWarning,
    load_calibrator,
)
from detector.detect import DetectorConfig, MCFFDetector
from detector.io import kitti as kitti_io
from detector.io.checkpoint import load_checkpoint

ALPHA = 0.1
STORED = {"coordinate", "boxwise", "normalized", "normalized_coordinate", "mondrian"}


def synthetic_set(n: int, rng: np.random.Generator) -> CalibrationSet:
    """Raw quantiles too narrow (half width 0.3 m) for noise whose spread grows as NMI falls."""
    nmi = rng.uniform(0.0, 1.0, n)
    y_hat = rng.normal(0.0, 5.0, (n, 8, 3))
    sigma = 0.2 + 1.5 * (1.0 - nmi)
    y = y_hat + rng.normal(0.0, 1.0, (n, 8, 3)) * sigma[:, None, None]
    return CalibrationSet(q_lo=y_hat - 0.3, q_hi=y_hat + 0.3, y=y, nmi=nmi)


def inside(data: CalibrationSet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    return (data.y >= lower) & (data.y <= upper)


def test_fitted_calibrators_reach_the_coverage_on_held_out_data():
    rng = np.random.default_rng(0)
    n = 800
    cal, test = synthetic_set(n, rng), synthetic_set(4000, rng)
    states, messages = fit_calibrators(cal, ALPHA)
    assert messages == ()
    raw = inside(test, test.q_lo, test.q_hi).mean()
    assert raw < 0.5  # the calibration has work to do

    coordinate = load_calibrator(states["coordinate"])
    assert isinstance(coordinate, CoordinateCQR)
    covered = inside(test, *coordinate.apply(test.q_lo, test.q_hi))
    # Per coordinate in [1 - alpha, 1 - alpha + 1/(n + 1)], with a sampling tolerance.
    per_coordinate = covered.reshape(len(test), 24).mean(axis=0)
    assert np.all(per_coordinate >= 1 - ALPHA - 0.025)
    assert np.all(per_coordinate <= 1 - ALPHA + 1 / (n + 1) + 0.025)

    boxwise = load_calibrator(states["boxwise"])
    assert isinstance(boxwise, BoxwiseCQR)
    box = inside(test, *boxwise.apply(test.q_lo, test.q_hi)).reshape(len(test), 24).all(axis=1)
    assert abs(box.mean() - (1 - ALPHA)) < 0.025

    for name, mode in (("normalized", "boxwise"), ("normalized_coordinate", "coordinate")):
        normalized = load_calibrator(states[name])
        assert isinstance(normalized, NormalizedCQR) and normalized.mode == mode
        hit = inside(test, *normalized.apply(test.q_lo, test.q_hi)).reshape(len(test), 24)
        got = hit.all(axis=1).mean() if mode == "boxwise" else hit.mean(axis=0)
        assert np.all(np.abs(got - (1 - ALPHA)) < 0.03), name

    mondrian = load_calibrator(states["mondrian"])
    assert isinstance(mondrian, MondrianCQR)
    assert mondrian.bin_edges == DEFAULT_NMI_EDGES
    lower, upper = mondrian.apply(test.q_lo, test.q_hi, test.nmi)
    bins = mondrian.bin_index(test.nmi)
    covered = inside(test, lower, upper).reshape(len(test), 24).mean(axis=1)
    width = (upper - lower).reshape(len(test), 24).mean(axis=1)
    for b in range(mondrian.n_bins):
        assert abs(covered[bins == b].mean() - (1 - ALPHA)) < 0.04, b
    # Low-NMI objects err more here, so their bin gets wider bounds.
    assert width[bins == 0].mean() > width[bins == mondrian.n_bins - 1].mean()


def test_fit_refuses_an_empty_set_and_reports_small_ones():
    rng = np.random.default_rng(1)
    empty = synthetic_set(0, rng)
    with pytest.raises(ValueError, match="nothing to calibrate"):
        fit_calibrators(empty, ALPHA)
    _, messages = fit_calibrators(synthetic_set(5, rng), ALPHA)
    assert any("CoordinateCQR" in m for m in messages)
    assert any("BoxwiseCQR" in m for m in messages)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(5)
    ids = [kitti_io.format_frame_id(i) for i in range(4)]
    for i, frame_id in enumerate(ids):
        frame = synthetic_frame(2 + i, rng, frame_id=frame_id)
        kitti_io.write_frame(root, frame)
    kitti_io.write_split(root, "calib", ids)
    return root


@pytest.mark.filterwarnings("ignore:choose_score_threshold:UserWarning")  # untrained: misses
def test_calibrate_writes_a_checkpoint_with_all_three_calibrators(
    tmp_path, dataset, write_untrained_checkpoint
):
    path = tmp_path / "model.pt"
    write_untrained_checkpoint(path)
    before = load_checkpoint(path)
    oracle = DetectorConfig(proposals="oracle", nms_iou_bev=1.0, score_threshold=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SmallCalibrationSetWarning)
        # An untrained network matches nothing at IoU 0.7; IoU 0 pairs every detection.
        summary = calibrate(
            path,
            dataset,
            alpha=ALPHA,
            progress=False,
            match="iou",
            match_iou=0.0,
            detector_config=oracle,
        )
    assert summary.checkpoint == path  # in place by default
    assert summary.num_frames == 4
    assert summary.n["coordinate"] == summary.num_detections == summary.num_gt == 2 + 3 + 4 + 5
    assert sum(summary.mondrian_bins) == summary.n["mondrian"]
    after = load_checkpoint(path)
    assert set(after["calibrators"]) == STORED | {"clear_range"}
    assert after["meta"]["calibration"]["match"] == "iou" == summary.match
    assert after["configs"] == before["configs"]
    for name, state in before["models"]["mcff"].items():
        assert np.array_equal(after["models"]["mcff"][name].numpy(), state.numpy()), name
    assert after["meta"]["calibration"]["n"] == summary.n["coordinate"]
    frame = kitti_io.KittiDataset(dataset).frame("000000")
    for kind in sorted(STORED):
        det = MCFFDetector.from_checkpoint(path, DetectorConfig(calibration=kind)).detect(frame)
        assert np.all(np.isfinite(det.lower)) and np.all(det.lower <= det.corners)


def test_calibrate_to_another_file_leaves_the_input(tmp_path, dataset, write_untrained_checkpoint):
    path, out = tmp_path / "model.pt", tmp_path / "calibrated.pt"
    write_untrained_checkpoint(path)
    oracle = DetectorConfig(proposals="oracle", nms_iou_bev=1.0, score_threshold=0.0)
    with pytest.warns(SmallCalibrationSetWarning):
        # 14 objects over 4 NMI bins: some bins are too small for alpha = 0.1.
        summary = calibrate(
            path, dataset, progress=False, out_path=out, detector_config=oracle, clear_range=False
        )
    assert load_checkpoint(path)["calibrators"] == {}
    assert set(load_checkpoint(out)["calibrators"]) == STORED
    # Centre matching is the default, stored with its distance.
    meta = load_checkpoint(out)["meta"]
    assert summary.match == "centre" == calibration_match(meta)
    assert meta["calibration"]["max_distance_m"] == 2.0
    assert summary.to_dict()["match"] == "centre"


def test_a_checkpoint_calibrated_before_the_match_field_reads_as_iou():
    # The shipped checkpoint is calibrated by the centre rule (2026-12-24).
    assert calibration_match(load_checkpoint("default")["meta"]) == "centre"
    assert calibration_match({"calibration": {"match_iou": 0.7}}) == "iou"
    assert calibration_match({}) == "iou"
    assert calibration_match({"calibration": {"match": "centre"}}) == "centre"


@dataclass
class _Det:
    """What ``collect_calibration_set`` reads of a detector's output."""

    boxes: np.ndarray
    score: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    nmi: np.ndarray

    def __len__(self) -> int:
        return len(self.score)


class _StubDetector:
    """Returns fixed boxes per frame, whatever its config (calibration is switched off)."""

    def __init__(self, boxes: np.ndarray) -> None:
        self.config = DetectorConfig(calibration="none")
        self.boxes = boxes

    def with_config(self, config: DetectorConfig) -> _StubDetector:
        assert config.calibration == "none"
        return self

    def detect(self, frame: object) -> _Det:
        corners = boxes_to_corners(self.boxes)
        k = len(self.boxes)
        return _Det(self.boxes, np.linspace(0.9, 0.5, k), corners - 0.1, corners + 0.1, np.ones(k))


def test_centre_matching_keeps_the_badly_fitting_boxes_that_iou_drops():
    frame = synthetic_frame(3, np.random.default_rng(2), frame_id="000000")
    assert frame.labels is not None
    cars = frame.labels.boxes.copy()
    dets = cars.copy()
    dets[1, 6] += np.pi / 2  # the right car, turned across: IoU far below 0.7
    dets[2, 3] += 3.0  # 3 m to the side: no car within 2 m
    stub = _StubDetector(dets)
    centre = collect_calibration_set(stub, [frame])  # type: ignore[arg-type]
    iou = collect_calibration_set(stub, [frame], match="iou")  # type: ignore[arg-type]
    assert (centre.num_detections, centre.num_gt, len(centre), len(iou)) == (3, 3, 2, 1)
    np.testing.assert_allclose(centre.y, boxes_to_corners(cars[:2]))
    np.testing.assert_allclose(iou.y, boxes_to_corners(cars[:1]))
    # The same rule places the NMI edges; two objects cannot fill three bins.
    with pytest.raises(ValueError, match="2 matched detections cannot give 3 NMI bins"):
        nmi_quantile_edges(stub, [frame], 0.7, 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="match must be one of"):
        collect_calibration_set(stub, [frame], match="nearest")  # type: ignore[arg-type]
    unused = SimpleNamespace(labels=None, frame_id="x")
    with pytest.raises(ValueError, match="no labels"):
        collect_calibration_set(stub, [unused])  # type: ignore[arg-type]
