"""Ground truth against closed forms and an independent ray-casting reference (no pybullet)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.frames import Calibration
from mcff_gym.world.ground_truth import (
    MIN_VISIBLE_PX,
    clip_polygons_near,
    difficulty_level,
    geometric_view,
    ground_truth,
    occlusion_level,
    part_corners,
    project_polygons,
    project_vehicle,
    rasterise_polygons,
    silhouette_window,
    tight_box,
    truncation,
    world_from_vehicle,
)
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import car_parts

H, W = 100, 200
F = 150.0
CAM_HEIGHT = 1.65
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
CALIB = Calibration(
    P2=np.hstack([K, np.zeros((3, 1))]),
    R0_rect=np.eye(3),
    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]),
)
# World (x forward, y left, z up) -> camera (x right, y down, z forward), camera at
# (0, 0, CAM_HEIGHT) looking along +x.
CAMERA_FROM_WORLD = np.array([[0.0, -1, 0, 0], [0, 0, -1, CAM_HEIGHT], [1, 0, 0, 0], [0, 0, 0, 1]])


def make_state(
    positions: list[tuple[float, float]], headings: list[float], size=(4.5, 1.8, 1.5)
) -> TrafficState:
    """Row 0 is the ego at the origin; the others at ``positions`` (world frame)."""
    n = len(positions) + 1
    poses = np.column_stack([np.array([(0.0, 0.0), *positions]).reshape(n, 2), [0.0, *headings]])
    return TrafficState.placed(
        poses, np.tile(size, (n, 1)), ids=np.arange(10, 10 + n), speeds_mps=np.full(n, 20.0)
    )


def full_mask(state: TrafficState, rows: list[int]) -> np.ndarray:
    """Id mask painted with each listed vehicle's exact silhouette, later rows on top."""
    mask = np.full((H, W), -1, dtype=np.int32)
    for row in rows:
        parts = car_parts(
            float(state.length_m[row]), float(state.width_m[row]), float(state.height_m[row])
        )
        rect = (
            CAMERA_FROM_WORLD
            @ world_from_vehicle(state.position_m[row : row + 1], state.heading_rad[row : row + 1])[
                0
            ]
        )
        corners = part_corners(parts) @ rect[:3, :3].T + rect[:3, 3]
        projection = project_vehicle(corners, CALIB.P2, 0.05)
        assert projection is not None
        r, c, sil = silhouette_window(projection.polygons, projection.extent, (H, W))
        window = mask[r[0] : r[-1] + 1, c[0] : c[-1] + 1]
        window[sil] = state.ids[row]
    return mask


def ray_box_mask(
    centre: np.ndarray, half: np.ndarray, rotation: np.ndarray, near: float
) -> np.ndarray:
    """Reference: pixel centres whose camera ray meets the box (camera frame) beyond ``near``.

    Slab test in the box frame; ``rotation`` (3, 3) box axes -> camera axes.
    """
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], axis=-1)  # z = 1
    d_box = d @ rotation  # (H, W, 3) in box axes
    o_box = -centre @ rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o_box) / d_box
        t2 = (half - o_box) / d_box
    inside_slab = np.abs(o_box) <= half
    t_lo = np.where(d_box == 0, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(d_box == 0, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    enter = np.maximum(t_lo.max(axis=-1), near)  # t is the depth z along the ray
    return enter <= t_hi.min(axis=-1)


def edge_distance_px(points: np.ndarray, polygons: np.ndarray) -> np.ndarray:
    """(N,) distance of (N, 2) pixel points to the nearest edge of (F, K, 2) polygons."""
    a = polygons.reshape(-1, 2)
    b = np.roll(polygons, -1, axis=1).reshape(-1, 2)
    ab = b - a  # (E, 2); repeated vertices give zero-length edges, i.e. points
    ap = points[:, None, :] - a[None]  # (N, E, 2)
    length2 = np.sum(ab**2, axis=-1)
    t = np.clip(np.sum(ap * ab, axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.min(np.linalg.norm(ap - t[..., None] * ab, axis=-1), axis=1)


# --- pure pieces ---------------------------------------------------------------------


def test_occlusion_levels_follow_the_visible_fraction_thresholds():
    fractions = np.array([1.0, 0.81, 0.8, 0.41, 0.4, 0.11, 0.1, 0.0])
    np.testing.assert_array_equal(occlusion_level(fractions), [0, 0, 1, 1, 2, 2, 3, 3])


@pytest.mark.parametrize(
    ("height", "occ", "trunc", "image_h", "expected"),
    [
        (40.0, 0, 0.15, 375, 0),
        (39.9, 0, 0.0, 375, 1),
        (40.0, 0, 0.16, 375, 1),
        (25.0, 1, 0.30, 375, 1),
        (25.0, 2, 0.30, 375, 2),
        (25.0, 1, 0.31, 375, 2),
        (25.0, 2, 0.50, 375, 2),
        (24.9, 0, 0.0, 375, -1),
        (100.0, 3, 0.0, 375, -1),
        (100.0, 0, 0.51, 375, -1),
        # 128 px tall images: thresholds 40 * 128 / 375 = 13.65 and 25 * 128 / 375 = 8.53.
        (13.7, 0, 0.0, 128, 0),
        (13.6, 0, 0.0, 128, 1),
        (8.6, 2, 0.0, 128, 2),
        (8.5, 0, 0.0, 128, -1),
    ],
)
def test_difficulty_levels_with_scaled_pixel_thresholds(height, occ, trunc, image_h, expected):
    got = difficulty_level(np.array([height]), np.array([occ]), np.array([trunc]), image_h)
    assert got.tolist() == [expected]


@given(
    st.floats(0, 200),
    st.integers(0, 3),
    st.floats(0, 1),
    st.floats(0, 200),
    st.integers(0, 3),
    st.floats(0, 1),
)
def test_difficulty_is_monotone_in_each_criterion(h1, o1, t1, h2, o2, t2):
    # An object at least as tall, as visible and as untruncated is never harder.
    worse = difficulty_level(np.array([h1]), np.array([o1]), np.array([t1]), 375)[0]
    better = difficulty_level(
        np.array([max(h1, h2)]), np.array([min(o1, o2)]), np.array([min(t1, t2)]), 375
    )[0]
    rank = {0: 0, 1: 1, 2: 2, -1: 3}
    assert rank[int(better)] <= rank[int(worse)]


def test_truncation_is_the_area_fraction_outside_the_image():
    # Image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
    extents = np.array(
        [
            [10.0, 10.0, 20.0, 20.0],  # inside
            [-50.5, 10.0, 49.5, 20.0],  # half its width outside the left border
            [-50.5, -50.5, 49.5, 49.5],  # half of each axis: 3/4 of the area outside
            [W + 1.0, 0.0, W + 5.0, 10.0],  # entirely right of the image
        ]
    )
    np.testing.assert_allclose(truncation(extents, (H, W)), [0.0, 0.5, 0.75, 1.0])


def test_tight_box_of_the_car_parts_is_the_vehicle_size():
    bottom, size = tight_box(car_parts(4.2, 1.7, 1.45))
    np.testing.assert_allclose(size, [4.2, 1.7, 1.45], atol=1e-9)
    np.testing.assert_allclose(bottom, [0.0, 0.0, 0.0], atol=1e-9)


def test_near_plane_clipping_of_a_square_keeps_the_front_part():
    # Unit square in the x-z plane from z = -0.5 to 0.5 (homogeneous depth = z): clipped
    # at z = 0.1 it keeps the strip z in [0.1, 0.5], width 1 and depth 0.4.
    square = np.array([[[-0.5, 0.0, -0.5], [0.5, 0.0, -0.5], [0.5, 0.0, 0.5], [-0.5, 0.0, 0.5]]])
    points, valid = clip_polygons_near(square, near=0.1)
    kept = points[0][valid[0]]
    assert np.all(kept[:, 2] >= 0.1 - 1e-12)
    x, z = kept[:, 0], kept[:, 2]
    area = 0.5 * abs(np.sum(x * np.roll(z, -1) - z * np.roll(x, -1)))
    assert area == pytest.approx(0.4)


def test_rasterising_a_rectangle_counts_the_pixel_centres_inside():
    # Rectangle u in [2.5, 7.2], v in [1.0, 4.0] holds centres u = 3..7, v = 1..4.
    hom = np.array([[[2.5, 1.0, 1.0], [7.2, 1.0, 1.0], [7.2, 4.0, 1.0], [2.5, 4.0, 1.0]]])
    clipped, valid = clip_polygons_near(hom, near=0.5)
    polygons, any_valid = project_polygons(clipped, valid)
    assert any_valid.all()
    out = rasterise_polygons(polygons, np.arange(10), np.arange(12))
    expected = np.zeros((10, 12), dtype=bool)
    expected[1:5, 3:8] = True
    np.testing.assert_array_equal(out, expected)


def half_plane_raster(polygons: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Reference for ``rasterise_polygons``: every centre against every edge, (F, R, C) at once."""
    edge = np.roll(polygons, -1, axis=1) - polygons
    area2 = np.sum(polygons[..., 0] * np.roll(polygons[..., 1], -1, axis=1), axis=1) - np.sum(
        polygons[..., 1] * np.roll(polygons[..., 0], -1, axis=1), axis=1
    )
    faces = np.flatnonzero(np.abs(area2) > 1e-9)
    out = np.zeros((len(rows), len(cols)), dtype=bool)
    if len(faces) == 0:
        return out
    polygons, edge, orient = polygons[faces], edge[faces], np.sign(area2[faces])
    u = cols.astype(np.float64)[None, None, :]
    v = rows.astype(np.float64)[None, :, None]
    inside = np.ones((len(faces), len(rows), len(cols)), dtype=bool)
    for k in range(polygons.shape[1]):
        pu, pv = polygons[:, k, 0, None, None], polygons[:, k, 1, None, None]
        eu, ev = edge[:, k, 0, None, None], edge[:, k, 1, None, None]
        inside &= orient[:, None, None] * (eu * (v - pv) - ev * (u - pu)) >= -1e-9
    return np.any(inside, axis=0)


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    faces=st.integers(1, 40),
    snap=st.booleans(),
)
def test_scanline_raster_equals_the_half_plane_test(seed, faces, snap):
    # Random convex quads (sorted angles on an ellipse), some thin to
    # degenerate, some with vertices snapped to integer and half-integer pixel
    # positions, where centres fall exactly on edges.
    rng = np.random.default_rng(seed)
    polygons = []
    for _ in range(faces):
        angles = np.sort(rng.uniform(0.0, 2 * np.pi, size=4))
        axes = rng.uniform(0.0, 20.0, size=2) * rng.choice([1.0, 1.0, 1e-12], size=2)
        turn = rng.uniform(0.0, np.pi)
        ellipse = np.column_stack([axes[0] * np.cos(angles), axes[1] * np.sin(angles)])
        rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        pts = ellipse @ rotation.T + rng.uniform(-5.0, 45.0, size=2)
        if snap:
            pts = np.round(pts * 2.0) / 2.0
        polygons.append(pts)
    polygons_arr = np.array(polygons)
    rows, cols = np.arange(-2, 37), np.arange(3, 51)
    np.testing.assert_array_equal(
        rasterise_polygons(polygons_arr, rows, cols), half_plane_raster(polygons_arr, rows, cols)
    )


@settings(max_examples=25, deadline=None)
# A box whose front face's left edge runs exactly along pixel column 152's centres.
@example(x=0.27, y=0.0, z=0.0, yaw=0.0, half=(0.2, 1.0, 0.2))
@given(
    x=st.floats(-6.0, 6.0),
    y=st.floats(-0.5, 2.5),
    z=st.floats(-2.0, 40.0),
    yaw=st.floats(-np.pi, np.pi),
    half=st.tuples(st.floats(0.2, 2.5), st.floats(0.2, 1.0), st.floats(0.2, 1.0)),
)
def test_box_silhouette_matches_ray_casting(x, y, z, yaw, half):
    # The union of a box's clipped, projected faces against a per-pixel ray-box slab test,
    # including boxes that straddle the near plane or sit behind the camera.
    near = 0.05
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    centre = np.array([x, y, z])
    half_arr = np.array(half)
    corners_box = part_corners(np.array([[np.zeros(3), half_arr]]))  # (1, 8, 3)
    corners = corners_box @ rotation.T + centre
    reference = ray_box_mask(centre, half_arr, rotation, near)
    projection = project_vehicle(corners, CALIB.P2, near)
    if projection is None:
        assert not reference.any()
        return
    rows, cols, sil = silhouette_window(projection.polygons, projection.extent, (H, W))
    ours = np.zeros((H, W), dtype=bool)
    if len(rows) and len(cols):
        ours[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = sil
    # A centre on an edge, to rounding, may go either way (a whole column of them when an
    # edge runs along one); every other centre must agree.
    r, c = np.nonzero(ours != reference)
    if len(r):
        centres = np.column_stack([c, r]).astype(np.float64)
        assert edge_distance_px(centres, projection.polygons).max() < 1e-6


def test_edge_distance_is_the_distance_to_the_nearest_segment():
    square = np.array([[[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]])
    points = np.array([[2.0, 1.0], [5.0, 5.0], [2.0, 0.0], [-3.0, 2.0]])
    np.testing.assert_allclose(edge_distance_px(points, square), [1.0, np.sqrt(2.0), 0.0, 3.0])


# --- the frame's labels --------------------------------------------------------------


def test_car_ahead_gets_closed_form_label():
    state = make_state([(20.0, 0.0)], [0.0])
    mask = full_mask(state, [1])
    lidar_ids = np.array([-1, 11, 11, 11, -1, 10], dtype=np.int32)
    gt = ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask, lidar_ids)
    assert len(gt) == 1
    labels = gt.labels
    assert labels.type.tolist() == ["Car"]
    np.testing.assert_allclose(labels.dimensions[0], [1.5, 1.8, 4.5], atol=1e-9)
    np.testing.assert_allclose(labels.location[0], [0.0, CAM_HEIGHT, 20.0], atol=1e-9)
    # Driving away from the camera is ry = -pi/2 in KITTI; straight ahead alpha = ry.
    assert labels.rotation_y[0] == pytest.approx(-np.pi / 2)
    assert labels.alpha[0] == pytest.approx(-np.pi / 2)
    np.testing.assert_allclose(gt.corners, boxes_to_corners(labels.boxes))
    rows, cols = np.nonzero(mask == 11)
    np.testing.assert_array_equal(labels.bbox[0], [cols.min(), rows.min(), cols.max(), rows.max()])
    assert gt.visible_fraction[0] == pytest.approx(1.0)
    assert labels.occluded[0] == 0
    assert labels.truncated[0] == pytest.approx(0.0)
    assert gt.lidar_hits.tolist() == [3]
    assert gt.vehicle_ids.tolist() == [11]
    # The box's 2D height, about 150 * 1.65 / 17.75 = 13.9 px from the rear bottom edge up
    # to the horizon, passes the easy threshold 40 * 100 / 375 = 10.7 px at H = 100.
    assert labels.bbox[0, 3] - labels.bbox[0, 1] >= 40 * H / 375
    assert gt.difficulty.tolist() == [0]


def test_lateral_car_heading_left_has_ry_zero_or_pi():
    # Heading +y (world left) is camera -x: ry = atan2(0, -1) = -pi (wrapped to [-pi, pi)).
    state = make_state([(15.0, 0.0)], [np.pi / 2])
    gt = ground_truth(state, CAMERA_FROM_WORLD, CALIB, full_mask(state, [1]), np.zeros(0))
    assert gt.labels.rotation_y[0] == pytest.approx(-np.pi)


def test_occluded_car_gets_visible_fraction_and_level():
    # The far car (row 1) is hidden behind the near one (row 2) in the mask.
    state = make_state([(30.0, 0.0), (12.0, 0.0)], [0.0, 0.0])
    mask = full_mask(state, [1, 2])
    gt = ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask, np.zeros(0))
    far_only = full_mask(state, [1])
    shown = np.sum(mask == 11) / np.sum(far_only == 11)
    if np.sum(mask == 11) >= MIN_VISIBLE_PX:
        row = gt.vehicle_ids.tolist().index(11)
        assert gt.visible_fraction[row] == pytest.approx(shown)
        assert gt.labels.occluded[row] == occlusion_level(np.array([shown]))[0]
    near_row = gt.vehicle_ids.tolist().index(12)
    assert gt.labels.occluded[near_row] == 0
    # Half of the near car's pixels hidden: visible fraction 0.5, level 1.
    mask2 = full_mask(state, [2])
    r, c = np.nonzero(mask2 == 12)
    mask2[r[: len(r) // 2], c[: len(c) // 2]] = -1
    gt2 = ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask2, np.zeros(0))
    row2 = gt2.vehicle_ids.tolist().index(12)
    assert gt2.visible_fraction[row2] == pytest.approx((len(r) - len(r) // 2) / len(r))
    assert gt2.labels.occluded[row2] == 1


def test_car_cut_by_the_image_border_is_truncated():
    # 8 m ahead, 5 m to the right: the car's projection spills over the right border.
    state = make_state([(8.0, -5.0)], [0.0])
    mask = full_mask(state, [1])
    assert mask[:, -1].max() == 11
    gt = ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask, np.zeros(0))
    assert 0.0 < gt.labels.truncated[0] < 1.0
    assert gt.labels.bbox[0, 2] == W - 1


def test_no_label_for_empty_scene_behind_camera_or_too_few_pixels():
    empty = make_state([], [])
    gt = ground_truth(empty, CAMERA_FROM_WORLD, CALIB, np.full((H, W), -1), np.zeros(0))
    assert len(gt) == 0 and gt.corners.shape == (0, 8, 3) and len(gt.labels) == 0
    behind = make_state([(-20.0, 0.0)], [0.0])
    gt = ground_truth(behind, CAMERA_FROM_WORLD, CALIB, np.full((H, W), -1), np.zeros(0))
    assert len(gt) == 0
    ahead = make_state([(20.0, 0.0)], [0.0])
    mask = np.full((H, W), -1, dtype=np.int32)
    mask[50, 100 : 100 + MIN_VISIBLE_PX - 1] = 11
    assert len(ground_truth(ahead, CAMERA_FROM_WORLD, CALIB, mask, np.zeros(0))) == 0
    mask[50, 100 : 100 + MIN_VISIBLE_PX] = 11
    assert len(ground_truth(ahead, CAMERA_FROM_WORLD, CALIB, mask, np.zeros(0))) == 1


def test_bad_arguments_raise_value_errors():
    state = make_state([(20.0, 0.0)], [0.0])
    with pytest.raises(ValueError, match="min_visible_px"):
        ground_truth(state, CAMERA_FROM_WORLD, CALIB, np.full((H, W), -1), np.zeros(0), 0)
    with pytest.raises(ValueError, match="vehicle_id_mask"):
        ground_truth(state, CAMERA_FROM_WORLD, CALIB, np.full(H, -1), np.zeros(0))
    with pytest.raises(ValueError, match="camera_from_world"):
        ground_truth(state, np.eye(3), CALIB, np.full((H, W), -1), np.zeros(0))


# --- the pixel-free view -------------------------------------------------------------


def test_geometric_view_paints_the_nearer_car_over_the_farther():
    # Row 1 far, row 2 near in the same lane; rows are listed near-first so that the
    # depth sort, not the row order, must put the near car on top.
    state = make_state([(12.0, 0.0), (30.0, 0.0), (45.0, 3.5)], [0.0, 0.0, 0.0])
    view = geometric_view(state, CAMERA_FROM_WORLD, CALIB, (H, W))
    np.testing.assert_array_equal(view.vehicle_id_mask, full_mask(state, [3, 2, 1]))
    assert (view.vehicle_id_mask == 11).any() and (view.vehicle_id_mask == 12).any()
    for row in (1, 2, 3):
        extent, pixels = view.silhouettes[row]
        alone = full_mask(state, [row])
        assert pixels == np.sum(alone == state.ids[row])
        r, c = np.nonzero(alone == state.ids[row])
        assert extent[0] <= c.min() and extent[2] >= c.max()
        assert extent[1] <= r.min() and extent[3] >= r.max()


def test_geometric_view_labels_equal_the_labels_of_the_painted_mask():
    state = make_state([(12.0, 0.5), (30.0, 0.0), (8.0, -5.0)], [0.0, 0.1, 0.0])
    view = geometric_view(state, CAMERA_FROM_WORLD, CALIB, (H, W))
    reused = ground_truth(
        state, CAMERA_FROM_WORLD, CALIB, view.vehicle_id_mask, None, silhouettes=view.silhouettes
    )
    fresh = ground_truth(state, CAMERA_FROM_WORLD, CALIB, view.vehicle_id_mask, None)
    np.testing.assert_array_equal(reused.vehicle_ids, fresh.vehicle_ids)
    np.testing.assert_allclose(reused.labels.truncated, fresh.labels.truncated)
    np.testing.assert_allclose(reused.visible_fraction, fresh.visible_fraction)
    np.testing.assert_array_equal(reused.labels.bbox, fresh.labels.bbox)
    assert reused.lidar_hits.tolist() == [-1] * len(reused)


def test_geometric_view_skips_cars_behind_or_beyond_the_far_plane():
    state = make_state([(-20.0, 0.0), (60.0, 0.0)], [0.0, 0.0])
    view = geometric_view(state, CAMERA_FROM_WORLD, CALIB, (H, W), far_m=50.0)
    assert (view.vehicle_id_mask == -1).all() and view.silhouettes == {}
    near_enough = geometric_view(state, CAMERA_FROM_WORLD, CALIB, (H, W), far_m=70.0)
    assert set(np.unique(near_enough.vehicle_id_mask)) == {-1, 12}
    empty = geometric_view(make_state([], []), CAMERA_FROM_WORLD, CALIB, (H, W))
    assert (empty.vehicle_id_mask == -1).all()
