"""RoI crops and frustum point sets against hand-built scenes."""

from __future__ import annotations

import numpy as np
import torch

from detector.frames import Calibration
from detector.model.roi import build_roi_batch, crop_rois, frustum_angle, frustum_points, rotation_y


def pinhole_calib(f: float = 100.0, cx: float = 80.0, cy: float = 30.0) -> Calibration:
    # LiDAR x fwd, y left, z up -> camera x right, y down, z fwd, same origin.
    velo_to_cam = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
    p2 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    return Calibration(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=velo_to_cam)


def test_crop_of_the_whole_image_is_a_resize():
    image = torch.rand(3, 8, 8)
    crop = crop_rois(image, torch.tensor([[0.0, 0.0, 8.0, 8.0]]), size=8)
    torch.testing.assert_close(crop[0], image)


def test_crop_of_a_uniform_patch_has_its_colour():
    image = torch.zeros(3, 40, 60)
    image[:, 10:30, 20:50] = torch.tensor([0.2, 0.5, 0.9])[:, None, None]
    crop = crop_rois(image, torch.tensor([[22.0, 12.0, 48.0, 28.0]]), size=6)
    torch.testing.assert_close(
        crop[0], torch.tensor([0.2, 0.5, 0.9])[:, None, None].expand(3, 6, 6)
    )


def test_no_boxes_give_no_crops():
    assert crop_rois(torch.rand(3, 8, 8), torch.zeros(0, 4), size=4).shape == (0, 3, 4, 4)


def test_rotation_takes_the_frustum_ray_to_the_z_axis():
    calib = pinhole_calib()
    boxes = np.array([[150.0, 10.0, 170.0, 50.0]])  # centre u = 160: ray x/z = 0.8
    angle = frustum_angle(boxes, calib)
    np.testing.assert_allclose(angle, np.arctan2(0.8, 1.0))
    ray = np.array([0.8, 0.0, 1.0]) / np.hypot(0.8, 1.0)
    np.testing.assert_allclose(rotation_y(-angle)[0] @ ray, [0, 0, 1], atol=1e-12)


def test_frustum_keeps_only_points_projecting_inside_the_box():
    calib = pinhole_calib()
    rng = np.random.default_rng(0)
    # A cluster 10 m ahead, straight on (projects around u = 80), and one off to the side.
    ahead = np.c_[
        rng.uniform(9.5, 10.5, 50), rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.5, 0.5, 50)
    ]
    aside = ahead + np.array([0.0, 8.0, 0.0])  # 8 m to the left: u ~ 0, outside the box
    points = np.c_[np.r_[ahead, aside], np.full(100, 0.5)].astype(np.float32)
    box = np.array([[70.0, 20.0, 90.0, 40.0]])
    out = frustum_points(points, calib, box, num_points=64)
    assert out.point_count[0] == 50 and out.mask[0].sum() == 50
    # The centroid sits ~10 m down the (nearly straight) ray; points are centred on it.
    assert abs(out.centroid[0, 2] - ahead[:, 0].mean()) < 1e-5
    np.testing.assert_allclose(out.points[0, :50, :3].mean(axis=0), 0.0, atol=1e-5)
    assert np.all(out.points[0, 50:] == 0)
    np.testing.assert_allclose(out.points[0, :50, 3], 0.5)


def test_sampling_caps_the_count_and_is_deterministic_without_rng():
    calib = pinhole_calib()
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(9, 11, 500), rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.3, 0.3, 500)]
    points = np.c_[pts, np.zeros(500)].astype(np.float32)
    box = np.array([[60.0, 10.0, 100.0, 50.0]])
    a = frustum_points(points, calib, box, num_points=32)
    b = frustum_points(points, calib, box, num_points=32)
    assert a.point_count[0] == 500 and a.mask[0].all()
    np.testing.assert_array_equal(a.points, b.points)
    c = frustum_points(points, calib, box, num_points=32, rng=np.random.default_rng(5))
    assert c.mask[0].all() and not np.array_equal(a.points, c.points)


def test_an_empty_frustum_anchors_on_the_ray():
    out = frustum_points(
        np.zeros((0, 4), np.float32), pinhole_calib(), np.array([[0.0, 0, 10, 10]]), 16
    )
    assert out.point_count[0] == 0 and not out.mask.any()
    np.testing.assert_allclose(out.centroid[0], [0, 0, 20.0])
    assert np.isfinite(out.points).all()


def test_extent_is_the_inner_percentile_span_of_the_frustum_points():
    calib = pinhole_calib()
    # 11 x 3 points straight ahead: depth 10..15 m in 0.5 m steps, lateral -0.4, 0, 0.4 m,
    # all 0.1 m below the camera. The first box is centred on the principal point, so
    # its frustum frame is the camera frame and the spans are those of the grid.
    depth, lateral = np.meshgrid(np.linspace(10.0, 15.0, 11), [-0.4, 0.0, 0.4])
    lidar = np.c_[depth.ravel(), -lateral.ravel(), np.full(33, -0.1), np.full(33, 0.5)]
    box = np.array([[60.0, 0.0, 100.0, 60.0], [150.0, 0.0, 160.0, 5.0]])  # the second is empty
    out = frustum_points(lidar.astype(np.float32), calib, box, num_points=64, extents=True)
    assert out.point_count.tolist() == [33, 0]
    # 10th to 90th percentile of 11 evenly spaced depths: 10.5 to 14.5 m; of three
    # laterals repeated 11 times: -0.4 to 0.4 m; a constant height spans 0.
    np.testing.assert_allclose(out.extent[0], [0.8, 0.0, 4.0], atol=1e-5)
    np.testing.assert_array_equal(out.extent[1], [0.0, 0.0, 0.0])
    # Not asked for, they are not measured; the decoder geometry then has 9 columns.
    assert frustum_points(lidar.astype(np.float32), calib, box, num_points=64).extent is None
    image = np.zeros((60, 160, 3), np.uint8)
    plain = build_roi_batch(image, lidar.astype(np.float32), calib, box, 8, 64)
    wide = build_roi_batch(image, lidar.astype(np.float32), calib, box, 8, 64, point_extents=True)
    assert plain.geometry.shape == (2, 9) and wide.geometry.shape == (2, 12)
    torch.testing.assert_close(wide.geometry[:, :9], plain.geometry)
    expected = np.array([[0.8 / 2.0, 0.0, 4.0 / 4.0], [0.0, 0.0, 0.0]], dtype=np.float32)
    np.testing.assert_allclose(wide.geometry[:, 9:].numpy(), expected, atol=1e-5)
