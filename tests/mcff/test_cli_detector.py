"""``mcff detector calibrate / predict / bench / plot / train``: round trips and exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from detector import detect
from detector.conformal.calibrate import collect_calibration_set
from detector.io import kitti as kitti_io
from detector.io.checkpoint import load_checkpoint
from detector.model import mcff_net as model
from mcff.detector_commands import CALIBRATION_KINDS, MODALITIES, PROPOSAL_SOURCES, main


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, write_untrained_checkpoint):
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    write_untrained_checkpoint(path)
    return path


def test_choices_match_the_library():
    assert PROPOSAL_SOURCES == detect.PROPOSAL_SOURCES
    assert CALIBRATION_KINDS == detect.CALIBRATION_KINDS
    assert MODALITIES == model.MODALITIES


@pytest.mark.filterwarnings("ignore::detector.conformal.calibrators.SmallCalibrationSetWarning")
def test_calibrate_predict_eval_round_trip(tmp_path, data, checkpoint, capsys):
    calibrated = tmp_path / "calibrated.pt"
    cal_json = tmp_path / "cal.json"
    status = main(
        [
            "detector", "calibrate", "--data", str(data), "--checkpoint", str(checkpoint),
            "--out", str(calibrated), "--split", "calib", "--match", "iou", "--match-iou", "0",
            "--proposals", "oracle", "--no-progress", "--json", str(cal_json),
        ]
    )  # fmt: skip
    assert status == 0
    cal = json.loads(cal_json.read_text())
    assert cal["n"]["coordinate"] > 0 and cal["match_iou"] == 0.0 and cal["match"] == "iou"

    pred = tmp_path / "pred"
    args = ["detector", "predict", "--data", str(data), "--split", "test"]
    args += ["--checkpoint", str(calibrated), "--out", str(pred), "--no-progress"]
    assert main(args) == 0
    ids = kitti_io.read_split(data, "test")
    for frame_id in ids:
        labels = kitti_io.read_labels(pred / f"{frame_id}.txt")
        bounds = kitti_io.read_bounds(pred / f"{frame_id}.npz")
        assert len(labels) == len(bounds)
        assert labels.score is not None and np.all(labels.score >= 0)
        assert np.all(bounds.lower <= bounds.corners) and np.all(bounds.corners <= bounds.upper)
        np.testing.assert_allclose(
            bounds.mau, (bounds.upper - bounds.lower).reshape(len(bounds), 24).mean(axis=1)
        )

    # A non-empty prediction folder is refused without --overwrite.
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--calibration", "mondrian"]) == 0

    out = tmp_path / "eval.json"
    ev = ["detector", "eval", "--data", str(data), "--pred", str(pred), "--json", str(out)]
    assert main(ev) == 0
    figures = json.loads(out.read_text())
    assert figures["num_frames"] == len(ids)
    for key in ("MAU", "coverage_coordinate", "coverage_box", "num_matched"):
        assert key in figures
    # MAU over all boxes is the mean of the per-object widths written beside them.
    maus = np.concatenate([kitti_io.read_bounds(pred / f"{i}.npz").mau for i in ids])
    if len(maus):
        assert figures["MAU"] == pytest.approx(float(maus.mean()))
        assert figures["num_detections"] == len(maus)
    assert any(k.startswith("Car_3d_unc") for k in figures)


def test_bench_writes_every_stage(tmp_path, checkpoint, data):
    out = tmp_path / "bench.json"
    status = main(
        [
            "detector", "bench", "--checkpoint", str(checkpoint), "--data", str(data),
            "--objects", "1,3", "--threads", "1", "--repeats", "2", "--warmup", "1",
            "--frames", "1", "--json", str(out),
        ]
    )  # fmt: skip
    assert status == 0
    payload = json.loads(out.read_text())
    rows = payload["latency_ms"]
    assert {(r["objects"], r["stage"]) for r in rows} == {
        (k, s) for k in (1, 3) for s in detect.STAGES
    }
    for r in rows:
        assert 0 <= r["median_ms"] <= r["p90_ms"] and r["samples"] == 2
    total = {r["objects"]: r["median_ms"] for r in rows if r["stage"] == "total"}
    network = {r["objects"]: r["median_ms"] for r in rows if r["stage"] == "network"}
    assert all(total[k] >= network[k] for k in total)
    assert payload["networks"] == "frozen"


def test_bench_eager_times_the_eager_networks(tmp_path, checkpoint, monkeypatch):
    from detector import bench

    seen = []
    real = bench.load_bench_detector

    def spy(*args, **kwargs):
        detector = real(*args, **kwargs)
        seen.append(detector.config.frozen_graphs)
        return detector

    monkeypatch.setattr(bench, "load_bench_detector", spy)
    out = tmp_path / "bench.json"
    args = ["detector", "bench", "--checkpoint", str(checkpoint), "--objects", "1"]
    args += ["--threads", "1", "--repeats", "1", "--warmup", "0", "--frames", "1"]
    assert main([*args, "--eager", "--json", str(out)]) == 0
    assert seen == [False] and json.loads(out.read_text())["networks"] == "eager"


@pytest.mark.parametrize("command", ["calibrate", "predict"])
def test_missing_data_exits_2(tmp_path, checkpoint, command, capsys):
    args = ["detector", command, "--data", str(tmp_path / "nowhere")]
    args += ["--checkpoint", str(checkpoint)]
    if command == "predict":
        args += ["--out", str(tmp_path / "pred"), "--calibration", "none"]
    assert main(args) == 2
    assert "nowhere" in capsys.readouterr().err
    assert not (tmp_path / "pred").exists()


@pytest.mark.parametrize("command", ["calibrate", "predict", "bench"])
def test_missing_and_corrupt_checkpoints_exit_2_naming_the_file(tmp_path, data, command, capsys):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    for path in (tmp_path / "missing.pt", corrupt):
        args = ["detector", command, "--checkpoint", str(path)]
        if command != "bench":
            args += ["--data", str(data)]
        if command == "predict":
            args += ["--out", str(tmp_path / "pred")]
        assert main(args) == 2
        assert str(path) in capsys.readouterr().err


def test_uncalibrated_checkpoint_is_refused_for_calibrated_predictions(
    tmp_path, data, checkpoint, capsys
):
    args = ["detector", "predict", "--data", str(data), "--checkpoint", str(checkpoint)]
    assert main([*args, "--out", str(tmp_path / "pred")]) == 2
    assert "calibrate" in capsys.readouterr().err


def test_bad_choices_exit_2(tmp_path, checkpoint):
    with pytest.raises(SystemExit) as exc:
        main(["detector", "predict", "--data", ".", "--out", "x", "--calibration", "magic"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["detector", "calibrate", "--data", ".", "--checkpoint", "c", "--alpha", "1.5"])
    assert exc.value.code == 2


@pytest.mark.parametrize("value", ["1.5", "box", "-0.1"])
@pytest.mark.parametrize("command", ["predict", "calibrate"])
def test_a_bad_proposal_box_nms_iou_exits_2_naming_the_choices(tmp_path, capsys, command, value):
    argv = ["detector", command, "--data", ".", "--checkpoint", "default", "--out", "x"]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--proposal-box-nms-iou", value])
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--proposal-box-nms-iou: an IoU in [0, 1] or 'peaks'" in last


def test_train_and_plot_check_their_input(tmp_path, capsys):
    out = tmp_path / "model.pt"
    assert main(["detector", "train", "--data", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert not out.exists()
    png = tmp_path / "fig.png"
    assert main(["detector", "plot", "--log", str(tmp_path / "none.csv"), "--out", str(png)]) == 2
    assert not png.exists()


def test_train_takes_the_proposal_stride(tmp_path, data):
    out = tmp_path / "stride4.pt"
    args = ["detector", "train", "--data", str(data), "--out", str(out), "--no-progress"]
    args += ["--epochs", "1", "--proposal-epochs", "1", "--batch-size", "8"]
    with pytest.raises(SystemExit):  # only the strides the network supports
        main([*args, "--proposal-stride", "2"])
    assert main([*args, "--proposal-stride", "4"]) == 0
    configs = load_checkpoint(out)["configs"]
    assert configs["proposal_net"]["stride"] == 4
    assert configs["train"]["proposal_net"]["stride"] == 4
    # The detector built from it proposes at that stride.
    assert (
        detect.MCFFDetector.from_checkpoint(
            out, detect.DetectorConfig(calibration="none")
        ).proposal_net.config.stride
        == 4
    )


def test_train_sets_any_config_field_and_the_detector_is_built_from_it(tmp_path, data, capsys):
    out = tmp_path / "small.pt"
    args = ["detector", "train", "--data", str(data), "--out", str(out), "--no-progress"]
    args += ["--epochs", "1", "--proposal-epochs", "1", "--batch-size", "8"]
    blocks = "[[1,16,1,1],[6,24,1,2],[6,32,1,2],[6,64,1,2]]"
    for bad, message in [
        ("model.camera.crop=32", "has no field 'crop'"),
        ("model.camera.crop_size_px=8", "crop_size_px must lie in [16, 256]"),
        ("proposal_net.widths=wide", "widths must be a list"),
    ]:
        assert main([*args, "--set", bad]) == 2
        assert message in capsys.readouterr().err
    assert main([*args, "--set", "seed=1", "--set", "seed=2"]) == 2
    assert "--set seed given more than once" in capsys.readouterr().err
    assert not out.exists()  # refused before any work

    sets = ["model.camera.crop_size_px=32", f"model.camera.blocks={blocks}"]
    sets += ["proposal_net.widths=[8,16,24,32]"]
    assert main([*args, *(a for s in sets for a in ("--set", s))]) == 0
    configs = load_checkpoint(out)["configs"]
    assert configs["train"]["model"]["camera"]["crop_size_px"] == 32
    built = detect.MCFFDetector.from_checkpoint(out, detect.DetectorConfig(calibration="none"))
    assert built.model.config.camera.crop_size_px == 32
    assert len(built.model.config.camera.blocks) == 4
    assert built.proposal_net.config.widths == (8, 16, 24, 32)
    frame = kitti_io.KittiDataset(data).frame(kitti_io.read_split(data, "test")[0])
    # The smaller crops flow through RoI extraction and the network.
    assert np.isfinite(built.raw(frame, frame.labels.bbox[:2]).boxes).all()


@pytest.mark.filterwarnings("ignore::detector.conformal.calibrators.SmallCalibrationSetWarning")
def test_calibrate_places_equal_count_nmi_bins_from_another_split(tmp_path, data, checkpoint):
    out = tmp_path / "binned.pt"
    base = ["detector", "calibrate", "--data", str(data), "--checkpoint", str(checkpoint)]
    base += ["--split", "calib", "--match-iou", "0", "--proposals", "oracle", "--no-progress"]
    assert main([*base, "--out", str(out), "--nmi-bins", "3", "--nmi-bins-split", "train"]) == 0
    meta = load_checkpoint(out)["meta"]["calibration"]
    edges = meta["nmi_edges"]
    assert len(edges) == 2 and edges[0] < edges[1]
    assert meta["nmi_edges_source"] == "3 equal-count bins of split 'train'"
    # The train split lists the same frames here: its clipped NMIs fall a third per bin.
    config = detect.DetectorConfig(proposals="oracle", calibration="none")
    detector = detect.MCFFDetector.from_checkpoint(checkpoint, config)
    frames = [kitti_io.KittiDataset(data).frame(i) for i in kitti_io.read_split(data, "train")]
    nmi = np.clip(collect_calibration_set(detector, frames, 0.0).nmi, 0.0, 1.0)
    counts = np.bincount(np.searchsorted(edges, nmi, side="right"), minlength=3)
    assert counts.max() - counts.min() <= 1, counts
    assert sum(meta["mondrian_bins"]) == len(nmi)
    # Bins from the calibration split itself, or both options at once, are refused.
    assert main([*base, "--out", str(out), "--nmi-bins", "3", "--nmi-bins-split", "calib"]) == 2
    assert main([*base, "--out", str(out), "--nmi-bins", "3", "--nmi-edges", "0.5"]) == 2
    assert main([*base, "--out", str(out), "--nmi-bins", "1"]) == 2


@pytest.mark.filterwarnings("ignore::detector.conformal.calibrators.SmallCalibrationSetWarning")
def test_lidar_set_replaces_the_lidar_stage_and_calibrate_stores_it(
    tmp_path, data, checkpoint, capsys
):
    base = ["detector", "calibrate", "--data", str(data), "--checkpoint", str(checkpoint)]
    base += ["--split", "calib", "--match-iou", "0", "--proposals", "oracle", "--no-progress"]
    out = tmp_path / "no_clutter_test.pt"
    assert main([*base, "--out", str(out), "--lidar-set", "near_clutter_points_1m=0"]) == 0
    saved = load_checkpoint(out)
    assert saved["configs"]["lidar"]["near_clutter_points_1m"] == 0.0
    assert saved["meta"]["calibration"]["lidar_overrides"] == {"near_clutter_points_1m": 0}
    uncalibrated = detect.DetectorConfig(calibration="none")
    for path, bar in ((out, 0.0), (checkpoint, 60.0)):
        loaded = detect.MCFFDetector.from_checkpoint(path, uncalibrated)
        assert loaded.lidar_config.near_clutter_points_1m == bar

    pred, pred_json = tmp_path / "pred", tmp_path / "pred.json"
    args = ["detector", "predict", "--data", str(data), "--checkpoint", str(checkpoint)]
    args += ["--calibration", "none", "--out", str(pred), "--no-progress", "--json", str(pred_json)]
    assert main([*args, "--lidar-set", "near_clutter_points_1m=500"]) == 0
    assert json.loads(pred_json.read_text())["lidar_overrides"] == {"near_clutter_points_1m": 500}

    # A name that is no field, a value out of range or a field given twice: exit 2
    # naming it, before anything is written.
    bad_out = tmp_path / "bad.pt"
    for bad, named in (
        (["--lidar-set", "no_such_field=1"], "no_such_field"),
        (["--lidar-set", "near_clutter_points_1m=-1"], "near_clutter_points_1m"),
        (["--lidar-set", "cell_m=0.5", "--lidar-set", "cell_m=0.6"], "cell_m"),
    ):
        assert main([*base, "--out", str(bad_out), *bad]) == 2
        assert named in capsys.readouterr().err
        assert not bad_out.exists()
        assert main([*args, "--out", str(tmp_path / "bad_pred"), *bad]) == 2
        assert named in capsys.readouterr().err
        assert not (tmp_path / "bad_pred").exists()


def test_the_lidar_overrides_reach_the_frustums(data, checkpoint):
    frame = kitti_io.KittiDataset(data).frame(kitti_io.read_split(data, "test")[0])
    boxes = np.array([[0.0, 0.0, frame.image.shape[1] - 1.0, frame.image.shape[0] - 1.0]])
    counts = []
    for bar in (0.0, 1e6):  # a bar of 10^6: every cell within 1 km holds too few points
        detector = detect.MCFFDetector.from_checkpoint(
            checkpoint,
            detect.DetectorConfig(calibration="none"),
            lidar_overrides={"near_clutter_points_1m": bar},
        )
        counts.append(detector.raw(frame, boxes).point_count[0])
    assert counts[0] > 0 and counts[1] == 0
