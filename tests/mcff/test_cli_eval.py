"""``mcff detector eval`` on tiny folders written here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from detector.boxes.geometry import boxes_to_corners
from detector.frames import FrameMeta, ObjectLabels
from detector.io import kitti as kitti_io
from mcff.detector_commands import main

N_FRAMES = 50


def car_rows(x: np.ndarray, score: np.ndarray | None = None) -> ObjectLabels:
    n = len(x)
    return ObjectLabels(
        type=np.array(["Car"] * n),
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=np.zeros(n),
        bbox=np.tile([100.0, 100.0, 200.0, 180.0], (n, 1)),
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.stack([x, np.full(n, 1.6), np.full(n, 20.0)], axis=1),
        rotation_y=np.zeros(n),
        score=score,
    )


def write_dataset(root, pred, with_bounds: bool, skip_pred: int = 0) -> list[str]:
    ids = [kitti_io.format_frame_id(i) for i in range(N_FRAMES)]
    pred.mkdir(parents=True, exist_ok=True)
    for i, frame_id in enumerate(ids):
        path = kitti_io.label_path(root, frame_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        kitti_io.write_labels(path, car_rows(np.array([0.0])))
        if i < skip_pred:
            continue
        dt = car_rows(np.array([0.0]), score=np.array([0.5 + 0.001 * i]))
        kitti_io.write_labels(pred / f"{frame_id}.txt", dt)
        if with_bounds:
            corners = boxes_to_corners(dt.boxes)
            kitti_io.write_bounds(
                pred / f"{frame_id}.npz",
                kitti_io.PredictionBounds(
                    corners=corners,
                    lower=corners - 0.1,
                    upper=corners + 0.1,
                    nmi=np.array([0.5]),
                    mau=np.array([0.2]),
                ),
            )
    kitti_io.write_split(root, "test", ids)
    return ids


def run(tmp_path, *extra: str) -> int:
    return main(
        ["detector", "eval", "--data", str(tmp_path / "data"), "--pred", str(tmp_path / "pred")]
        + list(extra)
    )


def test_eval_writes_json_with_ap_and_uncertainty(tmp_path, capsys):
    write_dataset(tmp_path / "data", tmp_path / "pred", with_bounds=True)
    out = tmp_path / "out" / "eval.json"
    assert run(tmp_path, "--json", str(out)) == 0
    figures = json.loads(out.read_text())
    for metric in ("2d", "bev", "3d", "3d_unc"):
        for d in ("easy", "moderate", "hard"):
            for r in ("R40", "R11"):
                key = f"Car_{metric}/{d}_{r}"
                # 50 perfect detections: 100 everywhere (>= 41 recall entries).
                assert figures[key] == pytest.approx(100.0), key
    assert figures["MAU"] == pytest.approx(0.2)
    assert figures["coverage_coordinate"] == pytest.approx(1.0)
    assert figures["coverage_box"] == pytest.approx(1.0)
    assert figures["width_y_m"] == pytest.approx(0.2)
    assert figures["num_frames"] == N_FRAMES
    printed = capsys.readouterr().out
    assert "moderate" in printed and "MAU" in printed
    assert "centre distance" in printed and "conditional" in printed


def test_eval_headline_coverage_counts_the_badly_fitting_boxes(tmp_path, capsys):
    # Frames 0-9: the box is turned across its car (same centre, IoU < 0.3), so its
    # +-0.1 m bounds miss the car's x and z corners; frames 10-49 are perfect.
    data, pred = tmp_path / "data", tmp_path / "pred"
    ids = write_dataset(data, pred, with_bounds=True)
    for frame_id in ids[:10]:
        dt = kitti_io.read_labels(pred / f"{frame_id}.txt")
        dt.rotation_y[:] = np.pi / 2
        kitti_io.write_labels(pred / f"{frame_id}.txt", dt)
        corners = boxes_to_corners(dt.boxes)
        kitti_io.write_bounds(
            pred / f"{frame_id}.npz",
            kitti_io.PredictionBounds(
                corners=corners,
                lower=corners - 0.1,
                upper=corners + 0.1,
                nmi=np.array([0.5]),
                mau=np.array([0.2]),
            ),
        )
    out = tmp_path / "eval.json"
    assert run(tmp_path, "--json", str(out), "--alpha", "0.2") == 0
    f = json.loads(out.read_text())
    assert f["num_matched"] == N_FRAMES and f["coverage_match_centre"] == 1.0
    assert f["coverage_box"] == pytest.approx(40 / 50)
    assert f["num_matched_iou_conditional"] == 40 and f["coverage_box_iou_conditional"] == 1.0
    assert (f["num_matched_iou_ge_0.7"], f["num_matched_iou_lt_0.3"]) == (40, 10)
    assert f["coverage_box_iou_lt_0.3"] == 0.0 and f["coverage_box_iou_ge_0.7"] == 1.0
    # Null where a bucket is empty (JSON has no NaN).
    assert f["coverage_box_iou_0.5_0.7"] is None
    assert f["detected_share_moderate"] == 1.0 and f["num_visible_moderate"] == N_FRAMES
    assert f["interval_score_alpha"] == 0.2 and f["interval_score"] > 0.2
    with pytest.raises(SystemExit):
        run(tmp_path, "--alpha", "1.5")
    assert "--alpha" in capsys.readouterr().err


def test_eval_without_bounds_and_missing_predictions(tmp_path, capsys):
    write_dataset(tmp_path / "data", tmp_path / "pred", with_bounds=False, skip_pred=10)
    out = tmp_path / "eval.json"
    assert run(tmp_path, "--json", str(out), "--split", "test") == 0
    figures = json.loads(out.read_text())
    assert "MAU" not in figures and "Car_3d_unc/easy_R40" not in figures
    assert figures["missing_predictions"] == 10
    # 40 of 50 found, all at precision 1: recall reaches 0.8 = 32/40, so curve
    # entries 0..32 are 1 and the rest 0: R40 = 32/40, R11 = 9/11 (0, 4, ..., 32).
    assert figures["Car_3d/moderate_R40"] == pytest.approx(100 * 32 / 40)
    assert figures["Car_3d/moderate_R11"] == pytest.approx(100 * 9 / 11)
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "10 of 50" in err


def test_eval_of_one_weather_keeps_only_its_frames(tmp_path, capsys):
    # The first 10 frames are fog and have no predictions; the other 40 are clear and perfect.
    ids = write_dataset(tmp_path / "data", tmp_path / "pred", with_bounds=False, skip_pred=10)
    out = tmp_path / "eval.json"
    assert run(tmp_path, "--weather", "clear") == 2  # no meta files yet: nothing to read
    assert "no meta file" in capsys.readouterr().err
    for i, frame_id in enumerate(ids):
        weather = "fog" if i < 10 else "clear"
        kitti_io.write_meta(kitti_io.meta_path(tmp_path / "data", frame_id), FrameMeta(weather))
    assert run(tmp_path, "--weather", "clear", "--json", str(out)) == 0
    figures = json.loads(out.read_text())
    assert figures["num_frames"] == 40 and figures["missing_predictions"] == 0
    assert figures["weather"] == "clear"
    # 40 perfect detections of 40 cars: KITTI's threshold sampling (41 points over
    # recall, as in the devkit) reaches 39 of the 40 R40 positions with so few objects.
    assert figures["Car_3d/moderate_R40"] == pytest.approx(100.0 * 39 / 40)
    assert run(tmp_path, "--weather", "fog", "--json", str(out)) == 0
    figures = json.loads(out.read_text())
    assert figures["num_frames"] == 10 and figures["missing_predictions"] == 10
    assert figures["Car_3d/moderate_R40"] == pytest.approx(0.0)
    capsys.readouterr()
    assert run(tmp_path, "--weather", "snow") == 2
    assert "the split has clear, fog" in capsys.readouterr().err


def test_missing_folders_and_files_exit_2(tmp_path, capsys):
    assert run(tmp_path) == 2
    assert "no such folder" in capsys.readouterr().err
    ids = write_dataset(tmp_path / "data", tmp_path / "pred", with_bounds=False)
    assert run(tmp_path, "--split", "val") == 2
    assert "no split list" in capsys.readouterr().err
    kitti_io.write_split(tmp_path / "data", "test", ids + ["999999"])
    assert run(tmp_path) == 2
    assert "no label file" in capsys.readouterr().err
    assert (
        main(["detector", "eval", "--data", str(tmp_path / "data"), "--pred", str(tmp_path / "x")])
        == 2
    )


def test_partial_bounds_and_bad_rows_exit_2(tmp_path, capsys):
    ids = write_dataset(tmp_path / "data", tmp_path / "pred", with_bounds=True)
    (tmp_path / "pred" / f"{ids[3]}.npz").unlink()
    assert run(tmp_path) == 2
    assert "give all or none" in capsys.readouterr().err
    corners = np.zeros((2, 8, 3))
    kitti_io.write_bounds(
        tmp_path / "pred" / f"{ids[3]}.npz",
        kitti_io.PredictionBounds(corners, corners, corners, np.zeros(2), np.zeros(2)),
    )
    assert run(tmp_path) == 2
    assert "bounds rows" in capsys.readouterr().err


def test_bad_iou_is_an_argparse_error(tmp_path):
    with pytest.raises(SystemExit) as exc:
        run(tmp_path, "--iou", "1.5")
    assert exc.value.code == 2
