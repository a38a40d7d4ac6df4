"""The observation builder: frames, scales, ordering, clipping and the declared space."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.frames import Detections
from mcff_gym.drive_config import DriveConfig
from mcff_gym.observation import (
    MAX_HALF_WIDTH_M,
    OBJ_DX,
    OBJ_DY,
    OBJ_HALF_X,
    OBJ_HALF_Y,
    OBJ_HALF_Z,
    OBJ_LENGTH,
    OBJ_MAU,
    OBJ_NMI,
    OBJ_VX,
    OBJ_YAW_COS,
    OBJ_YAW_SIN,
    OBJECT_FEATURES,
    UNCERTAINTY_FEATURES,
    EgoState,
    boxes_camera_to_ego,
    build_observation,
    detections_in_ego,
    observation_space,
    without_uncertainty,
)
from mcff_gym.sensing.camera import CameraConfig, calibration
from mcff_gym.sensing.rig import RigConfig

RIG = RigConfig()
CALIB = calibration(CameraConfig(), RIG)
EGO = EgoState(
    speed_mps=25.0,
    heading_rad=0.1,
    lane_index=1,
    lanes_count=3,
    lateral_offset_m=0.5,
    lane_width_m=4.0,
    time_remaining=0.75,
)


def detections(boxes: np.ndarray, half: np.ndarray, nmi: np.ndarray) -> Detections:
    """Camera boxes with bounds ``corners -/+ half`` (half (N, 3) per camera axis)."""
    corners = boxes_to_corners(boxes)
    lower, upper = corners - half[:, None, :], corners + half[:, None, :]
    n = len(boxes)
    return Detections(
        boxes=boxes,
        corners=corners,
        lower=lower,
        upper=upper,
        bbox=np.zeros((n, 4)),
        score=np.linspace(0.9, 0.5, n),
        nmi=nmi,
        mau=(upper - lower).reshape(n, 24).mean(axis=1),
    )


def test_camera_box_lands_at_the_expected_ego_position() -> None:
    # h, w, l, x (right), y (down, bottom face), z (forward), ry: a car 10 m ahead of
    # the camera, 2 m to its right, bottom face on the road (1.65 m below the camera).
    box = np.array([[1.5, 1.8, 4.0, 2.0, 1.65, 10.0, 0.0]])
    ego = boxes_camera_to_ego(box, CALIB, RIG)
    # Ego frame: x forward (+0.27 m camera offset), y left, z up at the box centre.
    np.testing.assert_allclose(ego[0, :3], [10.27, -2.0, 0.75], atol=1e-9)
    np.testing.assert_allclose(ego[0, 3:6], [4.0, 1.8, 1.5])
    # ry = 0 points the length along camera +x (to the right): ego yaw -90 degrees.
    assert ego[0, 6] == pytest.approx(-np.pi / 2)


def test_half_widths_are_rotated_into_ego_axes() -> None:
    box = np.array([[1.5, 1.8, 4.0, 0.0, 1.65, 20.0, np.pi / 2]])
    dets = detections_in_ego(
        detections(box, np.array([[0.1, 0.2, 0.3]]), np.array([0.4])), CALIB, RIG
    )
    # Camera (x right, y down, z forward) -> ego (x = z, y = -x, z = -y) as absolute values.
    np.testing.assert_allclose(dets.half_width_m, [[0.3, 0.1, 0.2]], atol=1e-12)
    assert dets.mau_m[0] == pytest.approx(2 * (0.1 + 0.2 + 0.3) / 3)


def test_objects_are_nearest_first_masked_and_scaled() -> None:
    config = DriveConfig(max_objects=2, perception="oracle")
    boxes = np.array(
        [
            [1.5, 1.8, 4.0, 0.0, 1.65, 40.0, np.pi / 2],
            [1.5, 1.8, 4.0, 4.0, 1.65, 10.0, np.pi / 2],
            [1.5, 1.8, 4.0, -4.0, 1.65, 25.0, np.pi / 2],
        ]
    )
    dets = detections_in_ego(
        detections(boxes, np.full((3, 3), 0.5), np.array([0.2, 1.5, -0.3])), CALIB, RIG
    )
    velocities = np.array([[-2.0, 0.0], [4.0, 0.0], [0.0, 0.0]])
    obs = build_observation(EGO, dets, velocities, config)
    objects = obs["objects"]
    assert objects.shape == (2, OBJECT_FEATURES)
    np.testing.assert_array_equal(obs["mask"], [1.0, 1.0])
    np.testing.assert_allclose(objects[:, OBJ_DX], [10.27 / 100, 25.27 / 100], rtol=1e-6)
    np.testing.assert_allclose(objects[:, OBJ_DY], [-4.0 / 20, 4.0 / 20], rtol=1e-6)
    np.testing.assert_allclose(objects[:, OBJ_LENGTH], 0.4, rtol=1e-6)
    # ry = pi / 2: heading (cos ry, 0, -sin ry) is camera -z, i.e. backwards (ego yaw pi).
    np.testing.assert_allclose(objects[:, OBJ_YAW_COS], -1.0, atol=1e-6)
    np.testing.assert_allclose(objects[:, OBJ_YAW_SIN], 0.0, atol=1e-6)
    np.testing.assert_allclose(objects[:, OBJ_NMI], [1.0, 0.0])  # clipped raw NMI
    np.testing.assert_allclose(objects[:, OBJ_VX], [0.1, 0.0])
    np.testing.assert_allclose(objects[:, [OBJ_HALF_X, OBJ_HALF_Y, OBJ_HALF_Z]], 0.5 / 20)
    # The scene summary covers all three detections, not only the two shown.
    np.testing.assert_allclose(obs["scene"], [1.0 / 20, (0.2 + 1.0 + 0.0) / 3, 1.0], rtol=1e-6)
    np.testing.assert_allclose(
        obs["ego"], [25 / 40, np.sin(0.1), np.cos(0.1), 0.5, 0.125, 0.75], rtol=1e-6
    )
    assert observation_space(config).contains(obs)


def test_blind_zeroes_uncertainty_and_empty_frames_are_zeros() -> None:
    boxes = np.array([[1.5, 1.8, 4.0, 0.0, 1.65, 20.0, 0.0]])
    dets = detections_in_ego(detections(boxes, np.full((1, 3), 1.0), np.array([0.7])), CALIB, RIG)
    blind = build_observation(EGO, dets, np.zeros((1, 2)), DriveConfig(perception="blind"))
    assert np.all(blind["objects"][:, list(UNCERTAINTY_FEATURES)] == 0.0)
    assert np.all(blind["scene"][:2] == 0.0) and blind["scene"][2] == pytest.approx(0.1)
    assert blind["objects"][0, OBJ_DX] > 0
    empty = detections_in_ego(Detections.empty(), CALIB, RIG)
    obs = build_observation(EGO, empty, np.zeros((0, 2)), DriveConfig())
    assert not obs["objects"].any() and not obs["mask"].any() and not obs["scene"].any()


def test_without_uncertainty_is_the_blind_observation_batched_or_not() -> None:
    boxes = np.array([[1.5, 1.8, 4.0, 0.0, 1.65, 20.0, 0.0], [1.5, 1.7, 4.2, 3.0, 1.65, 35.0, 0.1]])
    dets = detections_in_ego(
        detections(boxes, np.full((2, 3), 1.0), np.array([0.7, 0.4])), CALIB, RIG
    )
    seen = build_observation(EGO, dets, np.zeros((2, 2)), DriveConfig())
    blind = build_observation(EGO, dets, np.zeros((2, 2)), DriveConfig(perception="blind"))
    assert seen["objects"][:, list(UNCERTAINTY_FEATURES)].any() and seen["scene"][:2].all()
    stripped = without_uncertainty(seen)
    for key in blind:
        np.testing.assert_array_equal(stripped[key], blind[key])
    assert seen["scene"][:2].all()  # a copy: the input keeps its uncertainty
    batched = without_uncertainty({k: np.stack([v, v]) for k, v in seen.items()})
    for key in blind:
        np.testing.assert_array_equal(batched[key], np.stack([blind[key]] * 2))


@settings(max_examples=25, deadline=None)
@given(
    st.integers(0, 15),
    st.floats(0.0, 1e6) | st.just(np.inf),
    st.floats(-5.0, 5.0),
    st.integers(0, 2**31),
)
def test_observation_is_always_inside_its_space(n: int, half: float, nmi: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack(
        [
            rng.uniform(1, 3, (n, 3)),
            rng.uniform(-300, 300, n),
            rng.uniform(0, 3, n),
            rng.uniform(-300, 300, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    dets = detections_in_ego(detections(boxes, np.full((n, 3), half), np.full(n, nmi)), CALIB, RIG)
    config = DriveConfig(max_objects=5, include_raw_sensors=True, camera=CameraConfig(64, 32))
    points = rng.uniform(-500, 500, (config.max_lidar_points + 10, 4)).astype(np.float32)
    rgb = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    ego = EgoState(80.0, 4.0, 2, 3, -9.0, 4.0, 1.5)
    obs = build_observation(ego, dets, rng.uniform(-100, 100, (n, 2)), config, rgb, points)
    assert observation_space(config).contains(obs)
    assert all(np.isfinite(v.astype(np.float64)).all() for v in obs.values())
    assert obs["lidar_count"][0] == config.max_lidar_points
    if n:
        assert np.all(obs["objects"][: min(n, 5), OBJ_MAU] <= 1.0)
        assert obs["objects"][0, OBJ_HALF_X] == pytest.approx(min(half, MAX_HALF_WIDTH_M) / 20)


def test_observations_are_fresh_arrays() -> None:
    boxes = np.array([[1.5, 1.8, 4.0, 0.0, 1.65, 20.0, 0.0]])
    dets = detections_in_ego(detections(boxes, np.full((1, 3), 0.2), np.array([0.5])), CALIB, RIG)
    config = DriveConfig()
    a = build_observation(EGO, dets, np.zeros((1, 2)), config)
    b = build_observation(EGO, dets, np.zeros((1, 2)), config)
    for key in a:
        assert not np.shares_memory(a[key], b[key]), key
