"""Box geometry against hand values, the devkit's matrix form, and round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import (
    alpha_from_box,
    boxes_camera_to_lidar,
    boxes_lidar_to_camera,
    boxes_to_corners,
    corners_to_bbox2d,
    corners_to_boxes,
    points_in_boxes,
    project_corners,
    wrap_angle,
)
from detector.frames import Calibration

# KITTI object benchmark, training/calib/000000.txt.
KITTI_P2 = np.array(
    [
        [7.215377e02, 0.000000e00, 6.095593e02, 4.485728e01],
        [0.000000e00, 7.215377e02, 1.728540e02, 2.163791e-01],
        [0.000000e00, 0.000000e00, 1.000000e00, 2.745884e-03],
    ]
)
KITTI_R0 = np.array(
    [
        [9.999239e-01, 9.837760e-03, -7.445048e-03],
        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
        [7.402527e-03, 4.351614e-03, 9.999631e-01],
    ]
)
KITTI_TR = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
        [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
        [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    ]
)
KITTI_CALIB = Calibration(P2=KITTI_P2, R0_rect=KITTI_R0, Tr_velo_to_cam=KITTI_TR)

# LiDAR x forward, y left, z up -> camera x right, y down, z forward.
_PERMUTATION = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def upright_calib(phi: float, shift: np.ndarray) -> Calibration:
    """LiDAR mounted turned by ``phi`` about its z axis and offset: camera y stays -z_lidar."""
    c, s = math.cos(phi), math.sin(phi)
    rot_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tr = np.concatenate([_PERMUTATION @ rot_z, shift[:, None]], axis=1)
    return Calibration(P2=KITTI_P2, R0_rect=np.eye(3), Tr_velo_to_cam=tr)


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    size = rng.uniform(0.3, 5.0, (n, 3))
    centre = rng.uniform([-20, -1, 2], [20, 3, 60], (n, 3))
    ry = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([size, centre, ry], axis=1)


def rot_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def lidar_corners(box: np.ndarray) -> np.ndarray:
    """(7,) LiDAR box -> (8, 3) corners in the LiDAR frame (any order)."""
    x, y, z, length, width, height, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for dl in (-0.5, 0.5):
        for dw in (-0.5, 0.5):
            for dh in (-0.5, 0.5):
                u, v = dl * length, dw * width
                out.append([x + c * u - s * v, y + s * u + c * v, z + dh * height])
    return np.array(out)


def same_point_sets(p: np.ndarray, q: np.ndarray, atol: float) -> None:
    distances = np.linalg.norm(p[:, None] - q[None], axis=-1)
    assert distances.min(axis=1).max() <= atol
    assert distances.min(axis=0).max() <= atol


# ---- corners ------------------------------------------------------------------


def test_corners_known_values():
    boxes = np.array(
        [[1.5, 2.0, 4.0, 1.0, 2.0, 10.0, 0.0], [1.5, 2.0, 4.0, 1.0, 2.0, 10.0, np.pi / 2]]
    )
    corners = boxes_to_corners(boxes)
    np.testing.assert_allclose(corners[0, 0], [3.0, 2.0, 11.0])
    np.testing.assert_allclose(corners[0, 2], [-1.0, 2.0, 9.0])
    np.testing.assert_allclose(corners[0, 4], [3.0, 0.5, 11.0])
    # ry = pi/2 turns the heading from +x to -z.
    np.testing.assert_allclose(corners[1, 0], [2.0, 2.0, 8.0], atol=1e-12)
    np.testing.assert_allclose(corners[1, 6], [0.0, 0.5, 12.0], atol=1e-12)


def test_corners_match_devkit_matrix_form():
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 10)
    got = boxes_to_corners(boxes)
    for box, corners in zip(boxes, got, strict=True):
        h, w, length, x, y, z, ry = box
        obj = np.array(
            [
                length / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1]),
                -h * np.array([0, 0, 0, 0, 1, 1, 1, 1]),
                w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1]),
            ]
        )
        np.testing.assert_allclose(corners, (rot_y(ry) @ obj).T + [x, y, z], atol=1e-12)


_box_strategy = st.tuples(
    st.floats(0.1, 5.0),
    st.floats(0.1, 5.0),
    st.floats(0.1, 8.0),
    st.floats(-50.0, 50.0),
    st.floats(-3.0, 3.0),
    st.floats(-50.0, 80.0),
    st.floats(-10.0, 10.0),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(_box_strategy, min_size=1, max_size=5))
def test_corners_box_corners_round_trip(rows):
    boxes = np.array(rows)
    corners = boxes_to_corners(boxes)
    fitted = corners_to_boxes(corners)
    np.testing.assert_allclose(fitted[:, :6], boxes[:, :6], atol=1e-9)
    assert np.all((fitted[:, 6] >= -np.pi) & (fitted[:, 6] < np.pi))
    dyaw = wrap_angle(fitted[:, 6] - boxes[:, 6])
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-9)
    np.testing.assert_allclose(boxes_to_corners(fitted), corners, atol=1e-9)


def test_fitting_is_close_under_small_noise():
    rng = np.random.default_rng(11)
    boxes = random_boxes(rng, 500)
    boxes[:, :3] = rng.uniform(1.0, 5.0, (500, 3))
    sigma = 0.02
    noisy = boxes_to_corners(boxes) + rng.normal(0.0, sigma, (500, 8, 3))
    fitted = corners_to_boxes(noisy)
    # Centre: mean of 8 corners, so its error is ~ sigma / sqrt(8).
    assert np.abs(fitted[:, [3, 5]] - boxes[:, [3, 5]]).max() < 6 * sigma / math.sqrt(8)
    assert np.abs(fitted[:, :3] - boxes[:, :3]).max() < 6 * sigma
    assert np.abs(wrap_angle(fitted[:, 6] - boxes[:, 6])).max() < 6 * sigma / 2.0
    # Averaging beats any one corner: the fitted corners are nearer the truth than the noisy ones.
    err_fit = np.linalg.norm(boxes_to_corners(fitted) - boxes_to_corners(boxes), axis=-1).mean()
    err_raw = np.linalg.norm(noisy - boxes_to_corners(boxes), axis=-1).mean()
    assert err_fit < 0.8 * err_raw


def test_yaw_wraps_to_half_open_interval():
    assert wrap_angle(np.pi) == -np.pi
    assert wrap_angle(-np.pi) == -np.pi
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    boxes = np.array([[1.5, 2.0, 4.0, 0.0, 1.0, 10.0, np.pi]])
    assert corners_to_boxes(boxes_to_corners(boxes))[0, 6] == pytest.approx(-np.pi)


# ---- LiDAR <-> camera -----------------------------------------------------------


def test_lidar_to_camera_with_exact_permutation_is_minus_yaw_minus_half_pi():
    calib = upright_calib(0.0, np.zeros(3))
    lidar = np.array([[10.0, 2.0, -0.8, 4.0, 1.8, 1.5, 0.3]])
    cam = boxes_lidar_to_camera(lidar, calib)
    np.testing.assert_allclose(cam[0, :3], [1.5, 1.8, 4.0])
    np.testing.assert_allclose(cam[0, 3:6], [-2.0, 0.8 + 0.75, 10.0])
    assert cam[0, 6] == pytest.approx(-0.3 - np.pi / 2)


@settings(max_examples=30, deadline=None)
@given(
    phi=st.floats(-math.pi, math.pi),
    shift=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    seed=st.integers(0, 2**32 - 1),
)
def test_lidar_camera_corners_agree_for_upright_calibration(phi, shift, seed):
    # A mounting turned about the vertical is exactly representable: same corners.
    calib = upright_calib(phi, np.array(shift))
    rng = np.random.default_rng(seed)
    lidar = np.concatenate(
        [rng.uniform(-30, 30, (4, 3)), rng.uniform(0.5, 5.0, (4, 3)), rng.uniform(-4, 4, (4, 1))],
        axis=1,
    )
    cam = boxes_lidar_to_camera(lidar, calib)
    for box_l, corners_c in zip(lidar, boxes_to_corners(cam), strict=True):
        same_point_sets(calib.lidar_to_rect(lidar_corners(box_l)), corners_c, atol=1e-9)
    back = boxes_camera_to_lidar(cam, calib)
    np.testing.assert_allclose(back[:, :6], lidar[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - lidar[:, 6]), 0.0, atol=1e-9)


def test_round_trip_through_kitti_calibration():
    rng = np.random.default_rng(5)
    boxes = random_boxes(rng, 200)
    lidar = boxes_camera_to_lidar(boxes, KITTI_CALIB)
    # A car 10 m ahead in the camera sits ~10 m ahead (+x) of the LiDAR.
    ahead = boxes_camera_to_lidar(np.array([[1.5, 1.6, 3.9, 0.0, 1.65, 10.0, 0.0]]), KITTI_CALIB)
    assert ahead[0, 0] == pytest.approx(10.27, abs=0.05)
    assert ahead[0, 6] == pytest.approx(-np.pi / 2, abs=0.02)  # ry = -yaw - pi/2
    back = boxes_lidar_to_camera(lidar, KITTI_CALIB)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    # Yaw loses only the second-order effect of the ~1e-2 rad tilt.
    np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6]), 0.0, atol=5e-4)
    # The tilt moves corners by at most ~tilt * size.
    for box_c, box_l in zip(boxes[:5], lidar[:5], strict=True):
        same_point_sets(
            KITTI_CALIB.lidar_to_rect(lidar_corners(box_l)),
            boxes_to_corners(box_c[None])[0],
            atol=0.02 * np.linalg.norm(box_c[:3]),
        )


def test_general_calibration_uses_transformed_heading():
    # The LiDAR turned 30 degrees left: a box at yaw 0 in the LiDAR frame is at
    # yaw 30 degrees in the vehicle frame, so ry = -(0 + 30 deg) - pi/2.
    calib = upright_calib(math.radians(30), np.zeros(3))
    cam = boxes_lidar_to_camera(np.array([[5.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]), calib)
    assert cam[0, 6] == pytest.approx(-math.radians(30) - np.pi / 2)


# ---- projection -----------------------------------------------------------------

_PINHOLE = np.array([[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def test_project_corners_pinhole_and_behind_camera():
    pts = np.array([[[1.0, 2.0, 10.0], [0.0, 0.0, -1.0]]])
    uv = project_corners(pts, _PINHOLE)
    np.testing.assert_allclose(uv[0, 0], [60.0, 60.0])
    assert np.all(np.isnan(uv[0, 1]))
    rng = np.random.default_rng(2)
    corners = boxes_to_corners(random_boxes(rng, 5))
    want, _ = KITTI_CALIB.rect_to_image(corners)
    np.testing.assert_allclose(project_corners(corners, KITTI_P2), want)


def test_bbox2d_of_box_in_front_is_corner_extent_and_clips():
    corners = boxes_to_corners(np.array([[1.0, 2.0, 2.0, 0.0, 1.0, 10.0, 0.0]]))
    # x [-1, 1], y [0, 1], z [9, 11]: extremes at the near face z = 9.
    want = [50 - 100 / 9, 40.0, 50 + 100 / 9, 40 + 100 / 9]
    np.testing.assert_allclose(corners_to_bbox2d(corners, _PINHOLE)[0], want)
    clipped = corners_to_bbox2d(corners, _PINHOLE, image_hw=(45, 55))[0]
    np.testing.assert_allclose(clipped, [50 - 100 / 9, 40.0, 54.0, 44.0])


def test_bbox2d_of_box_through_near_plane():
    # x [1, 2], y [0, 1], z [-1, 3]: the near plane z = 0.1 cuts it.
    box = np.array([[1.0, 1.0, 4.0, 1.5, 1.0, 1.0, -np.pi / 2]])
    corners = boxes_to_corners(box)
    assert corners[..., 2].min() == pytest.approx(-1.0)
    focal_one = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    got = corners_to_bbox2d(corners, focal_one, near_m=0.1)[0]
    np.testing.assert_allclose(got, [1 / 3, 0.0, 20.0, 10.0])
    behind = boxes_to_corners(np.array([[1.0, 1.0, 1.0, 0.0, 0.0, -5.0, 0.0]]))
    assert np.all(np.isnan(corners_to_bbox2d(behind, focal_one)))


# ---- points in boxes, alpha -----------------------------------------------------


def test_points_sampled_inside_are_inside():
    rng = np.random.default_rng(9)
    boxes = random_boxes(rng, 6)
    h, w, length, ry = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 6]
    for k in range(len(boxes)):
        unit = rng.uniform(-0.5, 0.5, (300, 3))
        obj = np.stack([unit[:, 0] * length[k], -(unit[:, 1] + 0.5) * h[k], unit[:, 2] * w[k]], 1)
        pts = obj @ rot_y(ry[k]).T + boxes[k, 3:6]
        inside = points_in_boxes(pts, boxes)
        assert inside[:, k].all()
        # Just outside each pair of faces: outside, unless a margin reaches them.
        half = np.array([0.5 * length[k], 0.5 * h[k], 0.5 * w[k]])
        for axis in range(3):
            out_obj = obj.copy()
            side = np.sign(unit[:, axis])
            out_obj[:, axis] = side * (half[axis] + 0.05)
            if axis == 1:  # object y spans [-h, 0]
                out_obj[:, 1] -= half[1]
            out_pts = out_obj @ rot_y(ry[k]).T + boxes[k, 3:6]
            assert not points_in_boxes(out_pts, boxes[k : k + 1]).any()
            assert points_in_boxes(out_pts, boxes[k : k + 1], margin_m=0.06).all()
    corners = boxes_to_corners(boxes).reshape(-1, 3)
    own = np.repeat(np.eye(len(boxes), dtype=bool), 8, axis=0)
    assert points_in_boxes(corners, boxes, margin_m=1e-9)[own].all()
    assert points_in_boxes(np.zeros((0, 3)), boxes).shape == (0, 6)


def test_alpha_known_values():
    boxes = np.array(
        [
            [1.5, 1.6, 3.9, 0.0, 1.6, 10.0, 0.4],
            [1.5, 1.6, 3.9, 10.0, 1.6, 10.0, 0.0],
            [1.5, 1.6, 3.9, -10.0, 1.6, 10.0, 3.0],
        ]
    )
    np.testing.assert_allclose(
        alpha_from_box(boxes), [0.4, -np.pi / 4, 3.0 + np.pi / 4 - 2 * np.pi]
    )


# ---- errors ---------------------------------------------------------------------


def test_bad_inputs_raise_naming_argument():
    with pytest.raises(ValueError, match=r"boxes must have shape \(N, 7\)"):
        boxes_to_corners(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="boxes sizes"):
        boxes_to_corners(np.array([[1.0, -1.0, 1.0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="corners must be finite"):
        corners_to_boxes(np.full((1, 8, 3), np.nan))
    with pytest.raises(ValueError, match="boxes_lidar sizes"):
        boxes_lidar_to_camera(np.array([[0, 0, 0, 1.0, 1.0, -1.0, 0]]), KITTI_CALIB)
    with pytest.raises(ValueError, match="P2 must have shape"):
        project_corners(np.zeros((1, 8, 3)), np.eye(3))
    assert boxes_to_corners(np.zeros((0, 7))).shape == (0, 8, 3)
    assert corners_to_boxes(np.zeros((0, 8, 3))).shape == (0, 7)
    assert corners_to_bbox2d(np.zeros((0, 8, 3)), KITTI_P2).shape == (0, 4)
