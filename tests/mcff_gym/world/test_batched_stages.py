"""The batched ground truth, LiDAR azimuth index and camera's downward rays equal the
per-vehicle / per-frame code they replaced, bit for bit, on random scenes (no pybullet)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import alpha_from_box, boxes_to_corners, wrap_angle
from detector.frames import Calibration
from mcff_gym.sensing.raycast import azimuth_index, cast_rays, yaw_rotations
from mcff_gym.sensing.road_image import downward_rays, road_surface, road_surface_of
from mcff_gym.world.ground_truth import (
    difficulty_level,
    geometric_view,
    ground_truth,
    occlusion_level,
    part_corners,
    project_vehicle,
    silhouette_window,
    tight_box,
    truncation,
    world_from_vehicle,
)
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import car_parts

H, W = 60, 180
F = 110.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
CALIB = Calibration(
    P2=np.hstack([K, np.zeros((3, 1))]),
    R0_rect=np.eye(3),
    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]),
)
# Camera 1.65 m up at the world origin, looking along +x (camera x right, y down, z forward).
CAMERA_FROM_WORLD = np.array([[0.0, -1, 0, 0], [0, 0, -1, 1.65], [1, 0, 0, 0], [0, 0, 0, 1]])


def reference_ground_truth(state, camera_from_world, calib, mask, lidar_ids, min_px=4, near=0.05):
    """The former ground truth: one full-image scan and one projection per vehicle."""
    shown, shown_px = np.unique(mask[mask >= 0], return_counts=True)
    hit_ids, hit_counts = np.unique(lidar_ids[lidar_ids >= 0], return_counts=True)

    def count(values, counts, key):
        at = int(np.searchsorted(values, key))
        return int(counts[at]) if at < len(values) and values[at] == key else 0

    rect_from_world = np.eye(4)
    rect_from_world[:3, :3] = calib.R0_rect
    rect_from_world = rect_from_world @ camera_from_world
    poses = world_from_vehicle(state.position_m, state.heading_rad)
    all_parts = np.asarray(car_parts(state.length_m, state.width_m, state.height_m))
    out = {k: [] for k in ("vid", "bbox", "box", "extent", "visible", "hits")}
    for row in range(1, len(state.ids)):
        vid = int(state.ids[row])
        n_px = count(shown, shown_px, vid)
        if n_px < min_px:
            continue
        parts = all_parts[row]
        rect_from_vehicle = rect_from_world @ poses[row]
        corners = part_corners(parts) @ rect_from_vehicle[:3, :3].T + rect_from_vehicle[:3, 3]
        projection = project_vehicle(corners, calib.P2, near)
        if projection is None:
            continue
        _, _, silhouette = silhouette_window(projection.polygons, projection.extent, mask.shape)
        full_px = int(silhouette.sum())
        r, c = np.nonzero(mask == vid)
        bottom, size = tight_box(parts)
        location = rect_from_vehicle[:3, :3] @ bottom + rect_from_vehicle[:3, 3]
        heading = rect_from_vehicle[:3, 0]
        out["vid"].append(vid)
        out["bbox"].append((float(c.min()), float(r.min()), float(c.max()), float(r.max())))
        ry = float(wrap_angle(np.arctan2(-heading[2], heading[0])))
        out["box"].append(np.array([size[2], size[1], size[0], *location, ry]))
        out["extent"].append(projection.extent)
        out["visible"].append(min(1.0, n_px / full_px) if full_px > 0 else 1.0)
        out["hits"].append(count(hit_ids, hit_counts, vid))
    if not out["vid"]:
        return None
    boxes = np.stack(out["box"])
    bbox = np.array(out["bbox"])
    visible = np.array(out["visible"])
    truncated = truncation(np.stack(out["extent"]), mask.shape)
    occluded = occlusion_level(visible)
    return {
        "vehicle_ids": np.array(out["vid"], dtype=np.int64),
        "lidar_hits": np.array(out["hits"], dtype=np.int64),
        "visible_fraction": visible,
        "corners": boxes_to_corners(boxes),
        "bbox": bbox,
        "truncated": truncated,
        "occluded": occluded,
        "alpha": alpha_from_box(boxes),
        "dimensions": boxes[:, :3],
        "location": boxes[:, 3:6],
        "rotation_y": boxes[:, 6],
        "difficulty": difficulty_level(bbox[:, 3] - bbox[:, 1], occluded, truncated, H),
    }


def random_state(rng: np.random.Generator, n: int) -> TrafficState:
    """Ego at the origin and ``n`` cars around it: ahead, beside, across the near plane, behind."""
    xy = np.column_stack([rng.uniform(-8.0, 60.0, n), rng.uniform(-12.0, 12.0, n)])
    poses = np.column_stack([np.vstack([[0.0, 0.0], xy]), [0.0, *rng.uniform(-0.6, 0.6, n)]])
    sizes = np.column_stack(
        [rng.uniform(3.5, 12.0, n + 1), rng.uniform(1.5, 2.6, n + 1), rng.uniform(1.2, 3.5, n + 1)]
    )
    ids = rng.permutation(np.arange(100, 100 + 3 * (n + 1)))[: n + 1]
    return TrafficState.placed(poses, sizes, ids=ids, speeds_mps=np.full(n + 1, 20.0))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 14), painted=st.booleans())
def test_batched_ground_truth_equals_the_per_vehicle_loop(seed, n, painted):
    rng = np.random.default_rng(seed)
    state = random_state(rng, n)
    if painted:  # the exact silhouettes, far to near (occlusions, cut-offs, the near plane)
        mask = geometric_view(state, CAMERA_FROM_WORLD, CALIB, (H, W)).vehicle_id_mask
    else:  # blobs of random ids, some of them no vehicle's, some too small
        mask = np.full((H, W), -1, dtype=np.int64)
        for vid in rng.choice(np.append(state.ids, [7, 8]), size=2 * n):
            r, c = rng.integers(0, H), rng.integers(0, W)
            mask[r : r + rng.integers(1, 20), c : c + rng.integers(1, 40)] = vid
    lidar = rng.choice(np.append(state.ids, [-1, -1, 5]), size=300).astype(np.int32)
    truth = ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask, lidar)
    expected = reference_ground_truth(state, CAMERA_FROM_WORLD, CALIB, mask, lidar)
    if expected is None:
        assert len(truth) == 0
        return
    got = {
        "vehicle_ids": truth.vehicle_ids,
        "lidar_hits": truth.lidar_hits,
        "visible_fraction": truth.visible_fraction,
        "corners": truth.corners,
        "difficulty": truth.difficulty,
        **{k: getattr(truth.labels, k) for k in expected if hasattr(truth.labels, k)},
    }
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key].dtype == value.dtype, key
        np.testing.assert_array_equal(got[key], value, err_msg=key, strict=True)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), yaw=st.floats(-3.5, 3.5), count=st.integers(1, 12))
def test_cast_with_a_yawed_azimuth_index_gives_the_same_hits(seed, yaw, count):
    rng = np.random.default_rng(seed)
    elevation = np.radians(np.linspace(2.0, -24.8, 16))[:, None]
    azimuth = np.radians(np.linspace(-180.0, 180.0, 200, endpoint=False))[None, :]
    local = np.stack(
        np.broadcast_arrays(
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ),
        axis=-1,
    ).reshape(-1, 3)
    world = local @ yaw_rotations(np.array(yaw)).T
    parts = car_parts(rng.uniform(3.5, 12.0, count), rng.uniform(1.5, 2.6, count), 1.6)
    headings = rng.uniform(-np.pi, np.pi, count)
    centres = np.einsum("nij,npj->npi", yaw_rotations(headings), parts[..., 0, :])
    centres[..., :2] += rng.uniform(-40.0, 40.0, (count, 1, 2))
    origin = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 1.73])
    args = (origin, world, 80.0, centres, parts[..., 1, :], headings)
    plain = cast_rays(*args)
    indexed = cast_rays(*args, index=azimuth_index(local, yaw_rad=yaw))
    for name in ("distance_m", "target", "normal"):
        np.testing.assert_array_equal(getattr(indexed, name), getattr(plain, name), strict=True)


@settings(max_examples=10, deadline=None)
@given(yaw=st.floats(-3.2, 3.2), x=st.floats(-500.0, 500.0), y=st.floats(-8.0, 8.0))
def test_road_from_the_kept_downward_rays_equals_the_full_cast(yaw, x, y):
    from mcff_gym.sensing.camera import Camera
    from mcff_gym.sensing.rig import world_from_camera
    from mcff_gym.world.scene import SceneConfig

    camera = Camera()
    layout, _ = camera.road(SceneConfig())
    pose = world_from_camera(np.array([x, y, yaw]), camera.rig)
    # Kept from another pose of the same (level) camera.
    down = downward_rays(camera._rays, world_from_camera(np.zeros(3), camera.rig))
    rays = camera._rays.reshape(-1, 3)[down] @ pose[:3, :3].T
    shape = camera._rays.shape[:2]
    expected = road_surface(layout, camera._rays, pose, 0.0, 150.0)
    got = road_surface_of(layout, rays, down, shape, pose, 0.0, 150.0)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b, strict=True)
