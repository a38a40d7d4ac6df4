"""LiDAR cluster proposals on synthetic clouds: ground plane, clusters, projection."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.frames import Calibration
from detector.model.roi import non_ground_points
from detector.proposals.lidar import (
    LidarProposalConfig,
    cluster_points,
    estimate_ground,
    extent_corners,
    grid_components,
    lidar_proposals,
    near_clutter,
)
from detector.proposals.proposal_set import SOURCE_LIDAR

IMAGE_HW = (128, 416)
SENSOR_HEIGHT_M = 1.73


def pinhole(f_px: float = 250.0) -> Calibration:
    """Camera at the LiDAR origin looking along LiDAR +x (x right = -y, y down = -z)."""
    height, width = IMAGE_HW
    P2 = np.array([[f_px, 0, width / 2, 0], [0, f_px, height / 2, 0], [0, 0, 1, 0]])
    velo_to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0.0]])
    return Calibration(P2=P2, R0_rect=np.eye(3), Tr_velo_to_cam=velo_to_cam)


def ground_points(
    rng: np.random.Generator, n: int = 15000, slope_x: float = 0.0, noise_m: float = 0.02
) -> np.ndarray:
    x = rng.uniform(-30, 70, n)
    y = rng.uniform(-30, 30, n)
    z = -SENSOR_HEIGHT_M + slope_x * x + rng.normal(0, noise_m, n)
    return np.c_[x, y, z, rng.uniform(0, 1, n)].astype(np.float32)


def car_points(
    rng: np.random.Generator,
    centre_xy: tuple[float, float],
    size_lwh: tuple[float, float, float] = (4.2, 1.8, 1.5),
    n: int = 400,
) -> np.ndarray:
    """Points on the faces of a box standing 0.2 m above the road (its wheels are ground)."""
    extent = np.asarray(size_lwh)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * extent
    face = rng.integers(0, 3, n)
    rows = np.arange(n)
    u[rows, face] = np.where(u[rows, face] >= 0, 0.5, -0.5) * extent[face]
    centre = np.array([centre_xy[0], centre_xy[1], -SENSOR_HEIGHT_M + 0.2 + size_lwh[2] / 2])
    return np.c_[u + centre, np.ones(n)].astype(np.float32)


def projected_extent(points: np.ndarray, calib: Calibration) -> np.ndarray:
    uv, _ = calib.rect_to_image(calib.lidar_to_rect(points[:, :3]))
    return np.r_[uv.min(axis=0), uv.max(axis=0)]


def test_two_cars_give_two_proposals_containing_their_points() -> None:
    rng = np.random.default_rng(0)
    calib = pinhole()
    cars = [car_points(rng, (15.0, 2.0)), car_points(rng, (25.0, -4.0))]
    points = np.concatenate([ground_points(rng), *cars])
    proposals = lidar_proposals(points, calib, IMAGE_HW)
    assert len(proposals) == 2
    assert np.all(proposals.source == SOURCE_LIDAR)
    assert np.all((proposals.scores > 0) & (proposals.scores < 1))
    for car in cars:
        left, top, right, bottom = projected_extent(car, calib)
        inside = (
            (proposals.boxes[:, 0] <= left + 1e-6)
            & (proposals.boxes[:, 1] <= top + 1e-6)
            & (proposals.boxes[:, 2] >= right - 1e-6)
            & (proposals.boxes[:, 3] >= bottom - 1e-6)
        )
        assert inside.sum() == 1
    # The box reaches down to the road under the nearer car's rear face (x = 12.9 m),
    # where the ground band cut its lowest 0.45 m of points off.
    road_v = 250.0 * SENSOR_HEIGHT_M / 12.9 + IMAGE_HW[0] / 2
    assert proposals.boxes[:, 3].max() == pytest.approx(road_v, abs=1.0)


def backscatter(rng: np.random.Generator, n: int = 1600) -> np.ndarray:
    """Dense fog's clutter as the sandbox makes it: ``1 + Exp(2)`` m out along ``n``
    random rays of the sandbox LiDAR's field (90 x 26.8 degrees; 1600 is a tenth of its rays)."""
    azimuth = rng.uniform(-np.pi / 4, np.pi / 4, n)
    elevation = np.radians(rng.uniform(-24.8, 2.0, n))
    direction = np.c_[
        np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)
    ]
    xyz = direction * (1.0 + rng.exponential(2.0, n))[:, None]
    return np.c_[xyz, rng.uniform(0, 0.1, n)].astype(np.float32)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    slope=st.floats(-0.03, 0.03),
    cars=st.integers(0, 4),
    clutter_bar=st.sampled_from([0.0, 60.0, 500.0]),
)
def test_clusters_of_the_non_ground_points_equal_those_of_the_whole_cloud(
    seed: int, slope: float, cars: int, clutter_bar: float
) -> None:
    # The detector removes the ground and the near clutter once per frame and
    # clusters what is left; that must give exactly the clusters of the whole cloud.
    rng = np.random.default_rng(seed)
    parts = [ground_points(rng, slope_x=slope), backscatter(rng)]
    parts += [car_points(rng, (rng.uniform(3, 50), rng.uniform(-12, 12))) for _ in range(cars)]
    points = np.concatenate(parts)
    config = LidarProposalConfig(near_clutter_points_1m=clutter_bar)
    ground = estimate_ground(points, config)
    above = non_ground_points(points, config, ground)
    assert len(above) < len(points)
    # What is left holds no clutter: the test keeps what it kept.
    np.testing.assert_array_equal(non_ground_points(above, config, ground), above)
    whole, part = cluster_points(points, config, ground), cluster_points(above, config, ground)
    for a, b in zip(whole, part, strict=True):
        np.testing.assert_array_equal(a, b)
    # The detector tells the clustering that its input is that part already.
    for a, b in zip(
        whole, cluster_points(above, config, ground, clutter_removed=True), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    calib = pinhole()
    whole_boxes = lidar_proposals(points, calib, IMAGE_HW, config, ground)
    part_boxes = lidar_proposals(above, calib, IMAGE_HW, config, ground)
    np.testing.assert_array_equal(whole_boxes.boxes, part_boxes.boxes)
    np.testing.assert_array_equal(whole_boxes.scores, part_boxes.scores)


def test_ground_alone_gives_no_proposals_even_on_a_slope() -> None:
    rng = np.random.default_rng(1)
    calib = pinhole()
    for slope in (0.0, 0.03):
        assert len(lidar_proposals(ground_points(rng, slope_x=slope), calib, IMAGE_HW)) == 0


def test_ground_plane_is_recovered() -> None:
    rng = np.random.default_rng(2)
    points = np.concatenate([ground_points(rng, slope_x=0.02), car_points(rng, (10.0, 0.0))])
    a, b, c = estimate_ground(points, LidarProposalConfig())
    assert a == pytest.approx(0.02, abs=3e-3)
    assert b == pytest.approx(0.0, abs=3e-3)
    # The 10th percentile of 2 cm noise sits ~2.6 cm under the surface.
    assert c == pytest.approx(-SENSOR_HEIGHT_M, abs=0.06)


def test_too_few_points_fall_back_to_the_nominal_road() -> None:
    plane = estimate_ground(np.zeros((0, 4), np.float32), LidarProposalConfig(sensor_height_m=2.0))
    np.testing.assert_array_equal(plane, [0.0, 0.0, -2.0])


def test_empty_cloud_gives_no_proposals() -> None:
    for empty in (np.zeros((0, 4), np.float32), np.zeros(0, np.float32)):
        proposals = lidar_proposals(empty, pinhole(), IMAGE_HW)
        assert len(proposals) == 0
        assert proposals.boxes.shape == (0, 4)


def test_cluster_behind_or_beside_the_camera_gives_none() -> None:
    rng = np.random.default_rng(3)
    calib = pinhole()
    ground = ground_points(rng)
    # A region reaching behind the camera, so that the cluster reaches the projection.
    config = LidarProposalConfig(x_range_m=(-30.0, 70.0))
    behind = np.concatenate([ground, car_points(rng, (-15.0, 0.0))])
    assert len(lidar_proposals(behind, calib, IMAGE_HW, config)) == 0
    # In front but 60 degrees off the optical axis: outside the ~80 degree field of view.
    beside = np.concatenate([ground, car_points(rng, (10.0, 17.0))])
    assert len(lidar_proposals(beside, calib, IMAGE_HW, config)) == 0
    # The same scenes do contain a car-sized cluster: the projection dropped it.
    assert len(cluster_points(behind, config).counts) == 1
    assert len(cluster_points(beside, config).counts) == 1


def test_car_crossing_the_image_plane_is_clipped_not_dropped() -> None:
    rng = np.random.default_rng(4)
    calib = pinhole()
    # As densely hit as a real car this near (~600 points a square metre).
    points = np.concatenate([ground_points(rng), car_points(rng, (0.5, -2.5), n=20000)])
    proposals = lidar_proposals(points, calib, IMAGE_HW)
    assert len(proposals) == 1
    left, top, right, bottom = proposals.boxes[0]
    # Partly behind the camera, on its right: the box runs to the image's right edge.
    assert right == pytest.approx(IMAGE_HW[1] - 1)
    assert 0 <= left < right and 0 <= top < bottom <= IMAGE_HW[0] - 1


def test_walls_and_small_clutter_are_filtered_out() -> None:
    rng = np.random.default_rng(5)
    calib = pinhole()
    wall = car_points(rng, (30.0, 6.0), size_lwh=(20.0, 0.3, 1.0), n=2000)
    clutter = car_points(rng, (12.0, -1.0), size_lwh=(0.3, 0.3, 0.3), n=50)
    points = np.concatenate([ground_points(rng), wall, clutter])
    assert len(lidar_proposals(points, calib, IMAGE_HW)) == 0


def test_near_clutter_is_dropped_and_a_near_car_kept() -> None:
    rng = np.random.default_rng(7)
    calib = pinhole()
    road, clutter = ground_points(rng), backscatter(rng)
    # A car whose rear is 3 m ahead, hit as densely as a real one (~600 points a m^2).
    car = car_points(rng, (5.1, 0.0), n=20000)
    config, keep_all = LidarProposalConfig(), LidarProposalConfig(near_clutter_points_1m=0.0)
    foggy = np.concatenate([road, clutter])
    left = non_ground_points(foggy, config)
    # A few cells pass 3-8 m out (past sqrt(60) = 7.7 m a lone point does); none nearer.
    assert np.linalg.norm(left[:, :3], axis=1).min() > 3.0
    assert len(left) < 0.05 * len(clutter)
    assert len(non_ground_points(foggy, keep_all)) > 0.9 * len(clutter)
    # Only cells the car's faces graze, with a sliver of points, fail.
    near_car = np.concatenate([road, car])
    car_kept = len(non_ground_points(near_car, config))
    assert 0.995 * len(non_ground_points(near_car, keep_all)) < car_kept
    # Together: the car's one proposal; with the clutter kept, car and clutter
    # join in one cluster too large for a car, and the car is lost.
    both = np.concatenate([road, clutter, car])
    assert len(lidar_proposals(both, calib, IMAGE_HW, config)) == 1
    assert len(lidar_proposals(both, calib, IMAGE_HW, keep_all)) == 0


@pytest.mark.parametrize("cell", [(10, 0, 0), (4, -3, 2), (20, 5, -1)])
def test_a_near_cell_is_kept_from_bar_over_range_squared_points(
    cell: tuple[int, int, int],
) -> None:
    config = LidarProposalConfig()
    side, bar = config.near_clutter_cell_m, config.near_clutter_points_1m
    centre = (np.asarray(cell) + 0.5) * side
    needed = int(np.ceil(bar / (centre @ centre)))
    rng = np.random.default_rng(8)
    for n, clutter in ((needed, False), (needed - 1, True)):
        xyz = (centre + rng.uniform(-0.45, 0.45, (n, 3)) * side).astype(np.float32)
        mask = near_clutter(xyz[:, 0], xyz[:, 1], xyz[:, 2], config)
        assert mask.shape == (n,)
        assert np.all(mask == clutter), (n, needed)


def test_score_grows_with_point_count() -> None:
    rng = np.random.default_rng(6)
    calib = pinhole()
    config = LidarProposalConfig(points_half_score=100.0)
    sparse = np.concatenate([ground_points(rng), car_points(rng, (15.0, 3.0), n=100)])
    dense = np.concatenate([ground_points(rng), car_points(rng, (15.0, 3.0), n=900)])
    s_sparse = lidar_proposals(sparse, calib, IMAGE_HW, config).scores
    s_dense = lidar_proposals(dense, calib, IMAGE_HW, config).scores
    n = cluster_points(sparse, config).counts
    np.testing.assert_allclose(s_sparse, n / (n + 100.0))
    assert 50 < n[0] <= 100
    assert s_dense[0] > s_sparse[0]


def test_extent_corners_follow_the_kitti_layout() -> None:
    corners = extent_corners(np.array([[0.0, 0.0, 0.0]]), np.array([[4.0, 2.0, 1.0]]))[0]
    assert corners.shape == (8, 3)
    np.testing.assert_array_equal(corners[4:, :2], corners[:4, :2])
    np.testing.assert_array_equal(corners[:4, 2], 0.0)
    np.testing.assert_array_equal(corners[4:, 2], 1.0)
    # Consecutive bottom corners differ in exactly one coordinate: a cycle around the face.
    steps = np.abs(np.diff(np.r_[corners[:4], corners[:1]], axis=0))[:, :2]
    np.testing.assert_array_equal((steps > 0).sum(axis=1), 1)


def _bfs_components(grid: np.ndarray) -> np.ndarray:
    labels = np.full(grid.shape, -1)
    count = 0
    for start in zip(*np.nonzero(grid), strict=True):
        if labels[start] >= 0:
            continue
        labels[start] = count
        queue = deque([start])
        while queue:
            i, j = queue.popleft()
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    inside = 0 <= a < grid.shape[0] and 0 <= b < grid.shape[1]
                    if inside and grid[a, b] and labels[a, b] < 0:
                        labels[a, b] = count
                        queue.append((a, b))
        count += 1
    return labels


def test_grid_components_known_grid() -> None:
    grid = np.array(
        [
            [1, 1, 0, 0, 1],
            [0, 0, 1, 0, 1],
            [0, 0, 0, 0, 0],
            [1, 0, 0, 1, 1],
        ],
        dtype=bool,
    )
    expected = np.array(
        [
            [0, 0, -1, -1, 1],
            [-1, -1, 0, -1, 1],
            [-1, -1, -1, -1, -1],
            [2, -1, -1, 3, 3],
        ]
    )
    np.testing.assert_array_equal(grid_components(grid), expected)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 12).flatmap(
        lambda nx: st.integers(1, 12).flatmap(
            lambda ny: st.lists(st.booleans(), min_size=nx * ny, max_size=nx * ny).map(
                lambda cells: np.array(cells, dtype=bool).reshape(nx, ny)
            )
        )
    )
)
def test_grid_components_match_breadth_first_search(grid: np.ndarray) -> None:
    np.testing.assert_array_equal(grid_components(grid), _bfs_components(grid))


def test_long_snake_is_one_component() -> None:
    # A serpentine path has a diameter of ~half the grid: a slow case for label propagation.
    grid = np.zeros((21, 40), dtype=bool)
    grid[::2] = True
    grid[1::4, -1] = True
    grid[3::4, 0] = True
    labels = grid_components(grid)
    assert set(np.unique(labels[grid])) == {0}


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("x_range_m", (10.0, 5.0)),
        ("cell_m", 0.0),
        ("ground_percentile", 101.0),
        ("min_points", 0),
        ("ground_stride", 0),
        ("min_footprint_m", 8.0),
        ("min_height_m", -1.0),
        ("near_clutter_cell_m", 0.0),
        ("near_clutter_points_1m", -1.0),
        ("max_point_height_m", 0.1),
    ],
)
def test_bad_config_raises_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        LidarProposalConfig(**{field: value})  # type: ignore[arg-type]


def test_bad_image_size_raises() -> None:
    with pytest.raises(ValueError, match="image_hw"):
        lidar_proposals(np.zeros((0, 4)), pinhole(), (0, 416))
