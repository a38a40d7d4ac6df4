"""Camera: intrinsics, OpenGL matrices, and rendered pixels against analytic geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mcff_gym.sensing.camera import (
    Camera,
    CameraConfig,
    calibration,
    intrinsics,
    linearize_depth,
    projection_matrix,
    rgb_with_sky,
    view_matrix,
)
from mcff_gym.sensing.rig import (
    RigConfig,
    rigid_inverse,
    world_from_camera,
    world_from_ego,
    world_from_lidar,
)
from mcff_gym.world.scene import Scene
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import car_parts


def make_state(poses, sizes, ids=None, colors=None) -> TrafficState:
    """Ego first: poses (N, 3) x, y, yaw; sizes (N, 3) l, w, h; light grey by default."""
    n = len(np.asarray(poses).reshape(-1, 3))
    return TrafficState.placed(
        poses, sizes, ids, np.full((n, 3), 0.6) if colors is None else colors
    )


def box_corners(lo, hi) -> np.ndarray:
    """(..., 3) min and max corners -> (..., 8, 3) corners of the axis-aligned box."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    pick = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    return np.where(pick, hi[..., None, :], lo[..., None, :])


def project(points_cam: np.ndarray, k: np.ndarray) -> np.ndarray:
    uvw = points_cam @ k.T
    return uvw[..., :2] / uvw[..., 2:3]


def ray_box_depth(origins, dirs, centre, half) -> np.ndarray:
    """Slab test: parameter t of the first hit of rays o + t d on a box (inf when missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (centre - half - origins) / dirs
        t2 = (centre + half - origins) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)


# -- configuration and pure functions -------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("width_px", 0),
        ("height_px", -128),
        ("width_px", 41.5),
        ("horizontal_fov_deg", 0.0),
        ("horizontal_fov_deg", 180.0),
        ("near_m", 0.0),
        ("far_m", 0.1),
        ("ambient", 1.5),
        ("sky_rgb", (0, 0, 300)),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        CameraConfig(**{field: value})


def test_intrinsics_closed_form():
    k = intrinsics(CameraConfig(width_px=400, height_px=100, horizontal_fov_deg=90.0))
    np.testing.assert_allclose(k, [[200.0, 0, 199.5], [0, 200.0, 49.5], [0, 0, 1]])
    # The default keeps KITTI's focal length relative to the image width.
    k = intrinsics(CameraConfig())
    assert k[0, 0] / 416 == pytest.approx(721.5377 / 1242, rel=1e-6)


def test_opengl_matrices_reproduce_the_pinhole_projection():
    cfg = CameraConfig()
    rng = np.random.default_rng(0)
    pose = np.array([12.0, -3.0, 0.4])
    world_from_cam = world_from_camera(pose, RigConfig())
    # Points in front of the camera, spread over (and beyond) the image.
    pts_cam = np.column_stack(
        [rng.uniform(-30, 30, 500), rng.uniform(-8, 8, 500), rng.uniform(1, 140, 500)]
    )
    pts_world = pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    clip = (
        np.column_stack([pts_world, np.ones(500)])
        @ (projection_matrix(cfg) @ view_matrix(world_from_cam)).T
    )
    ndc = clip[:, :3] / clip[:, 3:4]
    # TinyRenderer's viewport: NDC onto [0, W] x [0, H] from the bottom-left,
    # pixel (u, v) sampled at the window point (u, H - 1 - v).
    u = (ndc[:, 0] + 1) / 2 * cfg.width_px
    v = cfg.height_px - 1 - (ndc[:, 1] + 1) / 2 * cfg.height_px
    uv = project(pts_cam, intrinsics(cfg))
    assert np.max(np.abs(np.column_stack([u, v]) - uv)) < 0.5
    np.testing.assert_allclose(np.column_stack([u, v]), uv, atol=1e-6)
    # The depth buffer value maps back to the depth along the optical axis.
    np.testing.assert_allclose(
        linearize_depth((ndc[:, 2] + 1) / 2, cfg.near_m, cfg.far_m), pts_cam[:, 2], rtol=1e-4
    )


def test_calibration_agrees_with_rig_transforms():
    cam_cfg, rig = CameraConfig(), RigConfig()
    calib = calibration(cam_cfg, rig)
    np.testing.assert_allclose(calib.P2[:, :3], intrinsics(cam_cfg))
    np.testing.assert_allclose(calib.P2[:, 3], 0.0)
    np.testing.assert_allclose(calib.R0_rect, np.eye(3))
    pose = np.array([5.0, 2.0, -0.7])
    rng = np.random.default_rng(1)
    pts_world = rng.uniform(-20, 20, (50, 3))
    lidar = (
        pts_world @ rigid_inverse(world_from_lidar(pose, rig))[:3, :3].T
        + rigid_inverse(world_from_lidar(pose, rig))[:3, 3]
    )
    inv_cam = rigid_inverse(world_from_camera(pose, rig))
    cam = pts_world @ inv_cam[:3, :3].T + inv_cam[:3, 3]
    np.testing.assert_allclose(calib.lidar_to_rect(lidar), cam, atol=1e-9)
    # KITTI's geometry: the LiDAR is 0.27 m behind and 0.08 m above the camera.
    np.testing.assert_allclose(calib.Tr_velo_to_cam[:, 3], [0.0, -0.08, -0.27], atol=1e-12)
    # Camera axes: x right = -y_ego, y down = -z_ego, z forward = +x_ego.
    ego = world_from_ego(pose)
    wfc = world_from_camera(pose, rig)
    np.testing.assert_allclose(wfc[:3, 2], ego[:3, 0], atol=1e-12)
    np.testing.assert_allclose(wfc[:3, 0], -ego[:3, 1], atol=1e-12)
    np.testing.assert_allclose(wfc[:3, 1], [0, 0, -1], atol=1e-12)


# -- rendering ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rendered():
    ego_pose = (100.0, -4.0, 0.05)
    car_pose = (114.0, -2.5, 0.35)
    car_size = (4.3, 1.8, 1.5)
    state = make_state([ego_pose, car_pose], [(4.0, 1.7, 1.5), car_size], ids=[0, 7])
    cfg = CameraConfig()
    camera = Camera(cfg, RigConfig())
    with Scene() as scene:
        scene.sync(state)
        image = camera.render(scene, state)
    return state, camera, image, car_pose, car_size


def _car_in_camera(camera, state, car_pose, car_size):
    """The car's parts as boxes in the car frame, plus camera_from_car."""
    parts = car_parts(*car_size)
    cam_from_world = rigid_inverse(world_from_camera(state.ego_pose, camera.rig))
    cam_from_car = cam_from_world @ world_from_ego(np.asarray(car_pose))
    return parts, cam_from_car


def test_render_outputs(rendered):
    state, camera, image, _, _ = rendered
    h, w = camera.config.height_px, camera.config.width_px
    assert image.rgb.shape == (h, w, 3) and image.rgb.dtype == np.uint8
    assert image.depth_m.shape == (h, w) and image.depth_m.dtype == np.float32
    assert image.vehicle_id.shape == (h, w) and image.vehicle_id.dtype == np.int32
    assert set(np.unique(image.vehicle_id).tolist()) == {-1, 7}
    # Sky (top rows) reads the far plane and the sky colour.
    assert image.depth_m[0].min() == pytest.approx(camera.config.far_m, rel=1e-5)
    np.testing.assert_array_equal(image.rgb[0, 0], camera.config.sky_rgb)


def test_car_projects_where_the_id_mask_shows_it(rendered):
    state, camera, image, car_pose, car_size = rendered
    parts, cam_from_car = _car_in_camera(camera, state, car_pose, car_size)
    corners = box_corners(parts[:, 0] - parts[:, 1], parts[:, 0] + parts[:, 1])  # (P, 8, 3)
    corners_cam = corners @ cam_from_car[:3, :3].T + cam_from_car[:3, 3]
    uv = project(corners_cam.reshape(-1, 3), camera.intrinsics)
    rows, cols = np.nonzero(image.vehicle_id == 7)
    # A pixel is drawn when its centre is inside the projected shape, so the
    # mask's bounding box is the projected one rounded inwards.
    mask_box = np.array([cols.min(), rows.min(), cols.max(), rows.max()])
    projected_box = np.array([*uv.min(axis=0), *uv.max(axis=0)])
    np.testing.assert_array_equal(
        mask_box, [*np.ceil(projected_box[:2]), *np.floor(projected_box[2:])]
    )
    assert len(rows) > 200


def test_depth_at_car_pixels_matches_ray_casting(rendered):
    state, camera, image, car_pose, car_size = rendered
    parts, cam_from_car = _car_in_camera(camera, state, car_pose, car_size)
    rows, cols = np.nonzero(image.vehicle_id == 7)
    # Rays through pixel centres in the camera frame, with unit z: t is the depth.
    dirs_cam = (
        np.column_stack([cols, rows, np.ones_like(cols)]) @ np.linalg.inv(camera.intrinsics).T
    )
    car_from_cam = rigid_inverse(cam_from_car)
    dirs = dirs_cam @ car_from_cam[:3, :3].T
    origin = np.broadcast_to(car_from_cam[:3, 3], dirs.shape)
    t = np.min(
        [ray_box_depth(origin, dirs, c, h) for c, h in zip(parts[:, 0], parts[:, 1], strict=True)],
        axis=0,
    )
    hit = np.isfinite(t)
    # Pixels on silhouette edges may fall just outside the exact shape.
    assert hit.mean() > 0.95
    err = np.abs(image.depth_m[rows, cols][hit] - t[hit])
    assert np.median(err) < 0.02
    assert np.quantile(err, 0.95) < 0.1


def test_depth_on_road_matches_the_ground_plane(rendered):
    state, camera, image, _, _ = rendered
    h, w = camera.config.height_px, camera.config.width_px
    rows, cols = np.mgrid[h - 20 : h, 0:w]
    keep = image.vehicle_id[rows, cols] == -1
    rows, cols = rows[keep], cols[keep]
    wfc = world_from_camera(state.ego_pose, camera.rig)
    dirs = np.column_stack([cols, rows, np.ones_like(cols)]) @ np.linalg.inv(camera.intrinsics).T
    dz = dirs @ wfc[2, :3]
    depth = -wfc[2, 3] / dz  # z_world = 0 (asphalt top) along rays with unit camera z
    np.testing.assert_allclose(image.depth_m[rows, cols], depth, rtol=0.01, atol=0.02)
    assert math.isclose(wfc[2, 3], 1.65)


@pytest.mark.parametrize("ego_x_m", [0.0, 37.0, 812.5])
def test_road_and_verge_keep_their_colours_wherever_the_treadmill_is(ego_x_m):
    # Regression: the LiDAR's collision-only ground slab, drawn white by TinyRenderer,
    # won the depth test against the asphalt and the verge once the road had moved.
    config = CameraConfig()
    with Scene() as scene:
        state = make_state([(ego_x_m, 0.0, 0.0)], [(4.5, 1.8, 1.5)])
        scene.sync(state)
        rgb = Camera(config, RigConfig()).render(scene, state).rgb.astype(float) / 255.0
    cfg = scene.config
    # The bottom centre of the image is asphalt right ahead of the ego, the bottom
    # corners the verge beside the road: neither may be the white of a bare shape.
    road = rgb[-3:, config.width_px // 2 - 2 : config.width_px // 2 + 2].reshape(-1, 3).mean(0)
    verge = rgb[-3:, :3].reshape(-1, 3).mean(0)
    assert np.all(road < 0.6), road
    assert np.all(verge < 0.7), verge
    assert abs(road[0] - road[2]) < 0.1  # grey asphalt, not a tinted surface
    assert verge[1] > verge[2]  # the green verge (ground_rgb) rather than white
    assert cfg.ground_rgb[1] > cfg.ground_rgb[2]


@given(st.integers(1, 9), st.integers(1, 9), st.integers(0, 2**32 - 1))
def test_sky_fill_equals_a_masked_assignment(height, width, seed):
    rng = np.random.default_rng(seed)
    rgba = rng.integers(0, 256, size=(height, width, 4), dtype=np.uint8)
    sky = rng.random((height, width)) < 0.5
    sky_rgb = rng.integers(0, 256, size=3, dtype=np.uint8)
    expected = rgba[..., :3].copy()
    expected[sky] = sky_rgb
    rgb = rgb_with_sky(rgba, sky, sky_rgb)
    assert rgb.dtype == np.uint8 and rgb.shape == (height, width, 3)
    assert rgb.flags.c_contiguous and not np.shares_memory(rgb, rgba)
    np.testing.assert_array_equal(rgb, expected)
