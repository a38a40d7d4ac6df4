"""The clear range through ``mcff detector calibrate / predict / eval``: the round trip on
a tiny sandbox set, the object-level table on a hand-built prediction folder, and the
one-line errors for bad prediction files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from detector.bench import synthetic_calibration
from detector.boxes.geometry import boxes_to_corners
from detector.condition import CONDITION_FEATURES
from detector.conformal.clear_range import CHECKPOINT_KEY
from detector.detect import MCFFDetector
from detector.frames import Detections, FrameMeta, ObjectLabels
from detector.io import kitti as kitti_io
from detector.io.checkpoint import load_checkpoint
from mcff.detector_commands import main


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, write_untrained_checkpoint):
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    return write_untrained_checkpoint(path, small=True)


@pytest.mark.filterwarnings("ignore::detector.conformal.calibrators.SmallCalibrationSetWarning")
@pytest.mark.filterwarnings("ignore:choose_score_threshold:UserWarning")
def test_calibrate_predict_eval_carry_the_clear_range(tmp_path, data, checkpoint, capsys):
    calibrated, cal_json = tmp_path / "cal.pt", tmp_path / "cal.json"
    calibrate = ["detector", "calibrate", "--data", str(data), "--match-iou", "0", "--no-progress"]
    args = [*calibrate, "--checkpoint", str(checkpoint), "--out", str(calibrated)]
    assert main([*args, "--json", str(cal_json)]) == 0
    assert "clear range at alpha 0.1 on boxwise bounds" in capsys.readouterr().out
    fit = json.loads(cal_json.read_text())["clear_range"]
    assert fit["num_frames"] == 3 and sum(fit["part_sizes"]) == 3
    payload = load_checkpoint(calibrated)
    assert CHECKPOINT_KEY in payload["calibrators"] and payload["meta"][CHECKPOINT_KEY] == fit
    assert MCFFDetector.from_checkpoint(calibrated).active_clear_range() is not None

    pred = tmp_path / "pred"
    predict = ["detector", "predict", "--data", str(data), "--split", "test", "--no-progress"]
    assert main([*predict, "--checkpoint", str(calibrated), "--out", str(pred)]) == 0
    ids = kitti_io.read_split(data, "test")
    for frame_id in ids:
        field = kitti_io.read_clear_range(pred / f"{frame_id}.npz")
        assert field is not None
        assert field.clear_range_m.shape == (5,) and field.corridor_edges_m.shape == (6,)
        assert field.condition.shape == (len(CONDITION_FEATURES),)
        score = kitti_io.read_labels(pred / f"{frame_id}.txt").score
        assert score is not None and np.all(score >= fit["score_threshold"])
    out = tmp_path / "eval.json"
    ev = ["detector", "eval", "--data", str(data), "--pred", str(pred), "--json", str(out)]
    assert main(ev) == 0
    assert "object level:" in capsys.readouterr().out
    level = json.loads(out.read_text())["object_level"]
    assert level["n_frames"] == len(ids) and level["ego_corridor"] == 2

    # --no-clear-range drops the old one (it was fitted for the bounds it replaces).
    plain = tmp_path / "plain.pt"
    args = [*calibrate, "--checkpoint", str(calibrated), "--out", str(plain), "--no-clear-range"]
    assert main(args) == 0
    payload = load_checkpoint(plain)
    assert CHECKPOINT_KEY not in payload["calibrators"] and CHECKPOINT_KEY not in payload["meta"]


@pytest.mark.filterwarnings("ignore::detector.conformal.calibrators.SmallCalibrationSetWarning")
@pytest.mark.filterwarnings("ignore:choose_score_threshold:UserWarning")
def test_calibrate_fits_condition_groups_and_refuses_bad_ones_first(
    tmp_path, data, checkpoint, capsys
):
    calibrate = ["detector", "calibrate", "--data", str(data), "--match-iou", "0", "--no-progress"]
    out = tmp_path / "groups.pt"
    args = [*calibrate, "--checkpoint", str(checkpoint), "--out", str(out)]
    assert main([*args, "--clear-range-mondrian", "condition", "--clear-range-bins", "2"]) == 0
    state = load_checkpoint(out)["calibrators"][CHECKPOINT_KEY]["calibrator"]
    assert state["config"]["mondrian_by"] == "condition" and state["config"]["mondrian_bins"] == 2
    assert np.shape(state["group_centres"]) == (2, len(CONDITION_FEATURES))
    share = tmp_path / "share.pt"
    args = [*calibrate, "--checkpoint", str(checkpoint), "--out", str(share)]
    assert main([*args, "--clear-range-detected-share", "0.6"]) == 0
    state = load_checkpoint(share)["calibrators"][CHECKPOINT_KEY]["calibrator"]
    assert state["config"]["target_detected_share"] == 0.6
    capsys.readouterr()
    for bad, flag in (
        (["--clear-range-bins", "0"], "--clear-range-bins"),
        (["--clear-range-detected-share", "1.5"], "--clear-range-detected-share"),
        (["--no-clear-range", "--clear-range-detected-share", "0.9"], "--clear-range"),
        (["--no-clear-range", "--clear-range-mondrian", "condition"], "--clear-range"),
    ):
        never = tmp_path / "never.pt"
        argv = [*calibrate, "--checkpoint", str(checkpoint), "--out", str(never), *bad]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert flag in err and len(err.splitlines()) == 1 and not never.exists()


def test_predictions_of_a_detector_without_clear_range_hold_empty_fields(tmp_path):
    condition = np.arange(len(CONDITION_FEATURES), dtype=np.float64)
    det = Detections.empty(condition=condition)
    kitti_io.write_predictions(tmp_path, "000000", det, synthetic_calibration())
    with np.load(tmp_path / "000000.npz") as npz:
        assert npz["clear_range_m"].shape == (0,) and npz["corridor_edges_m"].shape == (0,)
        np.testing.assert_array_equal(npz["condition"], condition)
    assert kitti_io.read_clear_range(tmp_path / "000000.npz") is None
    ranges, edges = np.array([5.0, 7.5]), np.array([-6.0, 0.0, 6.0])
    det = Detections.empty(clear_range_m=ranges, corridor_edges_m=edges, condition=condition)
    kitti_io.write_predictions(tmp_path, "000001", det, synthetic_calibration())
    field = kitti_io.read_clear_range(tmp_path / "000001.npz")
    assert field is not None
    np.testing.assert_array_equal(field.clear_range_m, ranges)
    np.testing.assert_array_equal(field.corridor_edges_m, edges)


# --------------------------------------------------------------------------- #
# A hand-built prediction folder with a known accounted share
# --------------------------------------------------------------------------- #

EDGES = np.array([-10.0, -6.0, -2.0, 2.0, 6.0, 10.0])


def _labels(rows: list[tuple[str, float, float, int]], score: list[float] | None = None):
    """Cars (type, x, z, occluded) 1.5 x 1.6 x 3.9 m, 40 px tall boxes."""
    n = len(rows)
    return ObjectLabels(
        type=np.array([r[0] for r in rows]),
        truncated=np.zeros(n),
        occluded=np.array([r[3] for r in rows], dtype=np.int64),
        alpha=np.zeros(n),
        bbox=np.tile([100.0, 100.0, 160.0, 140.0], (n, 1)),
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.array([[r[1], 1.6, r[2]] for r in rows]).reshape(n, 3),
        rotation_y=np.zeros(n),
        score=None if score is None else np.asarray(score),
    )


def _write_npz(path: Path, labels: ObjectLabels, widen: list[float], ranges, **extra) -> None:
    """Bounds around the result rows' corners, ``widen`` metres each side (negative:
    shifted 0.3 m along x and zero-width, so they contain no car)."""
    corners = boxes_to_corners(labels.boxes).reshape(-1, 8, 3)
    lower, upper = corners.copy(), corners.copy()
    for i, w in enumerate(widen):
        if w >= 0:
            lower[i] -= w
            upper[i] += w
        else:
            lower[i, :, 0] += 0.3
            upper[i, :, 0] += 0.3
    arrays = {
        "corners": corners,
        "lower": lower,
        "upper": upper,
        "nmi": np.zeros(len(labels)),
        "mau": (upper - lower).reshape(len(labels), 24).mean(axis=1),
        "clear_range_m": np.asarray(ranges, dtype=np.float64),
        "corridor_edges_m": EDGES,
        "condition": np.zeros(len(CONDITION_FEATURES)),
    }
    arrays.update(extra)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


@pytest.fixture()
def hand_built(tmp_path):
    """Two frames. Visible cars: A (0, 10) held; B (0, 30) missed, beyond the ego range 20;
    C (4, 5) missed inside its corridor's range 10; D (-4, 15) matched but not contained,
    at its corridor's range 15 (beyond counts z >= range). Not visible: E occluded 2, a Van.
    Accounted 3/4, detected 2/4, held 1/4, median ego range (20 + 40) / 2 = 30 m."""
    root, pred = tmp_path / "data", tmp_path / "pred"
    pred.mkdir()
    gt = [
        _labels([("Car", 0.0, 10.0, 0), ("Car", 0.0, 30.0, 0), ("Car", 4.0, 5.0, 1)]),
        _labels([("Car", -4.0, 15.0, 0), ("Car", 0.5, 8.0, 2), ("Van", 0.0, 12.0, 0)]),
    ]
    det = [
        _labels([("Car", 0.1, 10.2, 0)], score=[0.9]),
        _labels([("Car", -4.2, 15.0, 0)], score=[0.8]),
    ]
    ranges = [[0.0, 0.0, 20.0, 10.0, 0.0], [0.0, 15.0, 40.0, 0.0, 0.0]]
    widen = [[0.5], [-1.0]]
    ids = ["000000", "000001"]
    for i, frame_id in enumerate(ids):
        kitti_io.write_labels(kitti_io.label_path(root, frame_id), gt[i])
        kitti_io.write_meta(kitti_io.meta_path(root, frame_id), FrameMeta(image_scale=1.0))
        kitti_io.write_labels(pred / f"{frame_id}.txt", det[i])
        _write_npz(pred / f"{frame_id}.npz", det[i], widen[i], ranges[i])
    kitti_io.write_split(root, "test", ids)
    return root, pred, det, widen, ranges


def test_eval_reports_the_known_accounted_share(tmp_path, hand_built, capsys):
    root, pred, *_ = hand_built
    out = tmp_path / "eval.json"
    assert (
        main(["detector", "eval", "--data", str(root), "--pred", str(pred), "--json", str(out)])
        == 0
    )
    level = json.loads(out.read_text())["object_level"]
    assert level["n_cars"] == 4 and level["n_frames"] == 2
    assert level["accounted_share"] == pytest.approx(3 / 4)
    assert level["detected_share"] == pytest.approx(2 / 4)
    assert level["held_share"] == pytest.approx(1 / 4)
    assert level["beyond_share"] == pytest.approx(2 / 4)
    assert level["median_ego_range_m"] == pytest.approx(30.0)
    # Per corridor: frame 0 breaks corridor 3 (C at 5 m < 10 m), nothing else breaks.
    assert level["clear_event_rate"] == [1.0, 1.0, 1.0, 0.5, 1.0]
    assert "accounted 0.750" in capsys.readouterr().out


def _bad(path: Path, det, widen, ranges, case: str) -> None:
    if case == "no edges":
        _write_npz(path, det, widen, ranges, corridor_edges_m=None)
    elif case == "short edges":
        _write_npz(path, det, widen, ranges, corridor_edges_m=EDGES[:-1])
    elif case == "decreasing edges":
        _write_npz(path, det, widen, ranges, corridor_edges_m=EDGES[::-1].copy())
    elif case == "nan range":
        _write_npz(path, det, widen, [np.nan, 0.0, 1.0, 0.0, 0.0])
    elif case == "negative range":
        _write_npz(path, det, widen, [-1.0, 0.0, 1.0, 0.0, 0.0])
    elif case == "2-D range":
        _write_npz(path, det, widen, np.zeros((5, 1)))
    elif case == "other edges":
        _write_npz(path, det, widen, ranges, corridor_edges_m=EDGES * 1.5)
    elif case == "no clear range":
        _write_npz(path, det, widen, np.zeros(0), corridor_edges_m=np.zeros(0))
    elif case == "corrupt":
        path.write_bytes(b"not a zip file")


@pytest.mark.parametrize(
    "case",
    [
        "no edges",
        "short edges",
        "decreasing edges",
        "nan range",
        "negative range",
        "2-D range",
        "other edges",
        "no clear range",
        "corrupt",
    ],
)
def test_bad_prediction_fields_fail_eval_in_one_line_naming_the_file(hand_built, case, capsys):
    root, pred, det, widen, ranges = hand_built
    path = pred / "000001.npz"
    _bad(path, det[1], widen[1], ranges[1], case)
    assert main(["detector", "eval", "--data", str(root), "--pred", str(pred)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(path) in err, err


def test_read_clear_range_of_old_files_is_none(tmp_path):
    path = tmp_path / "old.npz"
    np.savez(path, corners=np.zeros((0, 8, 3)))
    assert kitti_io.read_clear_range(path) is None
