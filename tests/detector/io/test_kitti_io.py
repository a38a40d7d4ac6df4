"""KITTI layout I/O: exact round trips, real KITTI text, atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.errors import DataError
from detector.frames import Frame, FrameMeta, ObjectLabels
from detector.io import kitti as kitti_io

# KITTI object benchmark, training/calib/000000.txt, verbatim.
KITTI_000000_CALIB = (Path(__file__).parents[2] / "data" / "kitti_000000_calib.txt").read_text()

KITTI_000000_LABEL = (
    "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01\n"
)


def _labels(n: int, rng: np.random.Generator, with_score: bool = False) -> ObjectLabels:
    corners = rng.uniform(0, 400, (n, 2, 2))
    # A valid 2D box: left <= right, top <= bottom (parse_labels refuses inverted ones).
    bbox = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)
    return ObjectLabels(
        type=np.array(["Car"] * n),
        truncated=rng.uniform(0, 1, n),
        occluded=rng.integers(0, 4, n),
        alpha=rng.uniform(-np.pi, np.pi, n),
        bbox=bbox,
        dimensions=rng.uniform(1, 5, (n, 3)),
        location=rng.normal(0, 20, (n, 3)),
        rotation_y=rng.uniform(-np.pi, np.pi, n),
        score=rng.uniform(0, 1, n) if with_score else None,
    )


def test_reads_real_kitti_calibration(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text(KITTI_000000_CALIB)
    calib = kitti_io.read_calib(path)
    assert calib.P2[0, 0] == pytest.approx(707.0493)
    assert calib.R0_rect.shape == (3, 3)
    # A point 10 m ahead of the LiDAR lies ~9.67 m ahead of camera 0 (the LiDAR
    # sits 0.27 m behind and 0.08 m above it in KITTI's rig).
    rect = calib.lidar_to_rect(np.array([[10.0, 0.0, 0.0]]))
    assert rect[0, 2] == pytest.approx(9.668, abs=0.01)
    back = calib.rect_to_lidar(rect)
    np.testing.assert_allclose(back, [[10.0, 0.0, 0.0]], atol=1e-9)
    # Straight ahead projects next to the principal point of camera 2.
    uv, depth = calib.rect_to_image(np.array([[0.0, 0.0, 50.0]]))
    assert uv[0, 0] == pytest.approx((604.0814 * 50 + 45.75831) / (50 + 0.004981016))
    assert depth[0] == 50.0


def test_points_behind_the_camera_do_not_project(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(KITTI_000000_CALIB)
    uv, _ = kitti_io.read_calib(path).rect_to_image(np.array([[0.0, 0.0, -5.0]]))
    assert np.isnan(uv).all()


def test_calibration_round_trip_is_exact(tmp_path):
    src = tmp_path / "a.txt"
    src.write_text(KITTI_000000_CALIB)
    calib = kitti_io.read_calib(src)
    kitti_io.write_calib(tmp_path / "b.txt", calib)
    again = kitti_io.read_calib(tmp_path / "b.txt")
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(again, key), getattr(calib, key))


def test_calibration_missing_matrix_names_it(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("P2: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(ValueError, match="R0_rect"):
        kitti_io.read_calib(path)


def test_reads_real_kitti_label_line(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text(KITTI_000000_LABEL)
    labels = kitti_io.read_labels(path)
    assert len(labels) == 1 and labels.type[0] == "Pedestrian" and labels.score is None
    np.testing.assert_allclose(labels.boxes[0], [1.89, 0.48, 1.20, 1.84, 1.47, 8.41, 0.01])
    np.testing.assert_allclose(labels.bbox[0], [712.40, 143.00, 810.73, 307.92])


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 6), seed=st.integers(0, 2**31 - 1), with_score=st.booleans())
def test_label_round_trip_is_exact(tmp_path_factory, n, seed, with_score):
    labels = _labels(n, np.random.default_rng(seed), with_score)
    path = tmp_path_factory.mktemp("labels") / "x.txt"
    kitti_io.write_labels(path, labels)
    again = kitti_io.read_labels(path)
    assert len(again) == n
    np.testing.assert_array_equal(again.boxes, labels.boxes)
    np.testing.assert_array_equal(again.bbox, labels.bbox)
    np.testing.assert_array_equal(again.alpha, labels.alpha)
    np.testing.assert_array_equal(again.truncated, labels.truncated)
    np.testing.assert_array_equal(again.occluded, labels.occluded)
    if with_score:
        np.testing.assert_array_equal(again.score, labels.score)
    else:
        assert again.score is None


def test_mixed_field_counts_are_rejected(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text(KITTI_000000_LABEL + KITTI_000000_LABEL.strip() + " 0.5\n")
    with pytest.raises(ValueError, match="fields"):
        kitti_io.read_labels(path)


def test_empty_label_file_gives_no_objects(tmp_path):
    path = tmp_path / "x.txt"
    kitti_io.write_labels(path, ObjectLabels.empty())
    assert path.read_text() == ""
    assert len(kitti_io.read_labels(path)) == 0


def test_frame_round_trip_through_dataset(tmp_path):
    rng = np.random.default_rng(0)
    calib_path = tmp_path / "c.txt"
    calib_path.write_text(KITTI_000000_CALIB)
    frame = Frame(
        frame_id=kitti_io.format_frame_id(7),
        image=rng.integers(0, 256, (16, 40, 3), dtype=np.uint8),
        points=rng.normal(0, 10, (100, 4)).astype(np.float32),
        calib=kitti_io.read_calib(calib_path),
        labels=_labels(3, rng),
        meta=FrameMeta(
            weather="fog", severity=0.5, seed=3, image_scale=16 / 375, lidar_hits=(1, 2, 3)
        ),
    )
    root = tmp_path / "set"
    kitti_io.write_frame(root, frame)
    kitti_io.write_split(root, "test", [frame.frame_id])
    dataset = kitti_io.KittiDataset(root)
    assert dataset.ids("test") == ["000007"] == dataset.ids()
    again = dataset.frame("000007")
    np.testing.assert_array_equal(again.image, frame.image)
    np.testing.assert_array_equal(again.points, frame.points)
    np.testing.assert_array_equal(again.calib.P2, frame.calib.P2)
    assert again.labels is not None and frame.labels is not None
    np.testing.assert_array_equal(again.labels.boxes, frame.labels.boxes)
    assert again.meta == frame.meta


def test_dataset_rejects_a_folder_without_kitti_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match="training"):
        kitti_io.KittiDataset(tmp_path)


def test_bounds_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    corners = rng.normal(size=(4, 8, 3))
    bounds = kitti_io.PredictionBounds(
        corners=corners,
        lower=corners - 1,
        upper=corners + 1,
        nmi=rng.uniform(size=4),
        mau=np.full(4, 2.0),
    )
    kitti_io.write_bounds(tmp_path / "b.npz", bounds)
    again = kitti_io.read_bounds(tmp_path / "b.npz")
    for key in ("corners", "lower", "upper", "nmi", "mau"):
        np.testing.assert_array_equal(getattr(again, key), getattr(bounds, key))


def test_split_bounds_follow_the_result_rows(tmp_path):
    rng = np.random.default_rng(2)
    corners = rng.normal(size=(2, 8, 3))
    bounds = kitti_io.PredictionBounds(corners, corners - 1, corners + 1, np.ones(2), np.ones(2))
    kitti_io.write_bounds(tmp_path / "000000.npz", bounds)
    labels = kitti_io.parse_labels(
        "Car 0 0 0 0 0 10 10 1.5 1.6 3.9 0 1.6 20 0 0.9\n" * 2, "two cars"
    )
    none = ObjectLabels.empty(with_score=True)
    # A frame without detections needs no bounds file; it gets no rows.
    lower, upper = kitti_io.read_split_bounds(tmp_path, ["000000", "000001"], [labels, none])
    np.testing.assert_array_equal(lower[0], corners - 1)
    np.testing.assert_array_equal(upper[0], corners + 1)
    assert lower[1].shape == upper[1].shape == (0, 8, 3)
    with pytest.raises(ValueError, match="000001.npz: no bounds file"):
        kitti_io.read_split_bounds(tmp_path, ["000001"], [labels])
    with pytest.raises(ValueError, match="2 bounds rows but 1 result rows"):
        kitti_io.read_split_bounds(tmp_path, ["000000"], [labels.select(np.array([True, False]))])


def test_failed_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "pts.bin"
    kitti_io.write_velodyne(path, np.ones((3, 4), np.float32))
    with pytest.raises(ValueError):
        kitti_io.write_velodyne(path, np.ones((3, 5), np.float32))
    np.testing.assert_array_equal(kitti_io.read_velodyne(path), np.ones((3, 4), np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["pts.bin"]  # no temp files left


def test_meta_rejects_unknown_keys(tmp_path):
    path = tmp_path / "m.json"
    path.write_text('{"weather": "fog", "sevrity": 0.2}')
    with pytest.raises(ValueError, match="sevrity"):
        kitti_io.read_meta(path)


def test_frame_ids_are_six_digits():
    assert kitti_io.format_frame_id(12) == "000012"
    with pytest.raises(ValueError):
        kitti_io.format_frame_id(-1)


RESULT_LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({15: "nan"}, "NaN or infinite"),
        ({15: "inf"}, "NaN or infinite"),
        ({4: "nan"}, "NaN or infinite"),
        ({8: "-1.65"}, "negative 3D size"),
        ({10: "-3.64"}, "negative 3D size"),
        ({4: "700", 6: "600"}, "inverted 2D box"),
        ({5: "300"}, "inverted 2D box"),
    ],
)
def test_bad_result_values_are_refused_naming_file_and_line(tmp_path, fields, reason):
    row = (RESULT_LINE + " 0.9").split()
    for index, value in fields.items():
        row[index] = value
    path = tmp_path / "000007.txt"
    path.write_text(RESULT_LINE + " 0.5\n\n" + " ".join(row) + "\n")
    with pytest.raises(DataError, match=reason) as exc:
        kitti_io.read_labels(path)
    assert f"{path}, line 3" in str(exc.value)


def test_dont_care_keeps_kittis_placeholder_sizes():
    line = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
    labels = kitti_io.parse_labels(line)
    assert len(labels) == 1 and labels.dimensions[0, 0] == -1
