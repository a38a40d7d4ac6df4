"""The observation builder: frames, scales, ordering, clipping and the declared space."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.boxes.geometry import boxes_to_corners
from detector.condition import CONDITION_FEATURES
from detector.frames import Detections
from mcff_gym.drive_config import DriveConfig
from mcff_gym.observation import (
    CLEAR_EGO,
    CLEAR_LANES,
    CLEAR_RANGE_HORIZON_M,
    CONDITION_FEATURE_COUNT,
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
    condition_observation,
    detections_in_ego,
    lane_centres_camera_x,
    lane_clear_range_m,
    lane_corridors,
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


# --- clear range and sensor condition ----------------------------------------------------

EDGES = np.array([-10.0, -6.0, -2.0, 2.0, 6.0, 10.0])
"""The detector's default corridors: five 4 m bands of camera x, the ego lane central."""


def with_clear_range(ranges: np.ndarray, condition: np.ndarray | None = None) -> Detections:
    return Detections.empty(
        clear_range_m=np.asarray(ranges, dtype=np.float64),
        corridor_edges_m=EDGES,
        condition=np.zeros(0) if condition is None else condition,
    )


def ego_at(lane: int, lanes: int, offset_m: float, heading: float = 0.0) -> EgoState:
    return EgoState(25.0, heading, lane, lanes, offset_m, 4.0, 1.0)


def test_lane_centres_land_in_the_corridors_that_hold_them() -> None:
    # Centred in the middle of five lanes: lane centres at camera x -8, -4, 0, 4, 8.
    ego = ego_at(2, 5, 0.0)
    np.testing.assert_allclose(lane_centres_camera_x(ego, CALIB, RIG), [-8, -4, 0, 4, 8], atol=1e-9)
    np.testing.assert_array_equal(lane_corridors(ego, EDGES, CALIB, RIG), [0, 1, 2, 3, 4])
    # 1.9 m left of the lane centre: the ego lane's centre is 1.9 m right of the camera
    # (still corridor 2), the left lane's 2.1 m left of it (corridor 1).
    ego = ego_at(2, 5, 1.9)
    np.testing.assert_allclose(
        lane_centres_camera_x(ego, CALIB, RIG), [-6.1, -2.1, 1.9, 5.9, 9.9], atol=1e-9
    )
    np.testing.assert_array_equal(lane_corridors(ego, EDGES, CALIB, RIG), [0, 1, 2, 3, 4])
    # 2.1 m left (past the corridor edge) the ego lane's centre falls in corridor 3 and
    # the right-right lane's (at camera x 10.1) in none.
    np.testing.assert_array_equal(
        lane_corridors(ego_at(2, 5, 2.1), EDGES, CALIB, RIG), [1, 2, 3, 4, -1]
    )


def test_the_cameras_mounting_and_the_heading_move_the_lanes_across_corridors() -> None:
    # A camera mounted 1 m left of the footprint centre sees the ego lane's centre
    # (1.5 m right of the ego) 2.5 m to its right: corridor 3, not 2.
    rig = RigConfig(camera_position_m=(0.27, 1.0, 1.65))
    calib = calibration(CameraConfig(), rig)
    ego = ego_at(2, 5, 1.5)
    np.testing.assert_allclose(
        lane_centres_camera_x(ego, calib, rig), [-5.5, -1.5, 2.5, 6.5, 10.5], atol=1e-9
    )
    np.testing.assert_array_equal(lane_corridors(ego, EDGES, calib, rig), [1, 2, 3, 4, -1])
    # Heading h: the lane point abeam of the ego is (d sin h, d cos h) in the ego frame,
    # so its camera x is -d cos h (camera on the footprint's centre line).
    h = 0.3
    x = lane_centres_camera_x(ego_at(2, 5, 0.0, heading=h), CALIB, RIG)
    np.testing.assert_allclose(x, -np.array([8.0, 4.0, 0.0, -4.0, -8.0]) * np.cos(h), atol=1e-9)


def test_clear_range_per_lane_missing_lanes_and_unknown_ranges() -> None:
    dets = with_clear_range(np.array([10.0, 20.0, 30.0, 40.0, 50.0]))
    # Leftmost of three lanes: no lanes to the left, none beyond the right neighbour but one.
    ego = ego_at(0, 3, 0.0)
    np.testing.assert_array_equal(lane_corridors(ego, EDGES, CALIB, RIG), [-1, -1, 2, 3, 4])
    ranges = lane_clear_range_m(dets, ego, CALIB, RIG)
    np.testing.assert_array_equal(ranges, [0.0, 0.0, 30.0, 40.0, 50.0])
    obs = build_observation(
        ego,
        detections_in_ego(dets, CALIB, RIG),
        np.zeros((0, 2)),
        DriveConfig(),
        clear_range_m=ranges,
    )
    np.testing.assert_allclose(obs["clear_range"], ranges / CLEAR_RANGE_HORIZON_M, rtol=1e-6)
    assert obs["clear_range"][CLEAR_EGO] == pytest.approx(30.0 / 80.0)
    # The detector without a clear-range calibration: unknown, so nothing certified.
    np.testing.assert_array_equal(lane_clear_range_m(Detections.empty(), ego, CALIB, RIG), 0.0)
    # The oracle misses nothing: the horizon in every lane on the road, 0 off it.
    np.testing.assert_array_equal(
        lane_clear_range_m(Detections.empty(), ego, CALIB, RIG, oracle=True),
        [0.0, 0.0, 80.0, 80.0, 80.0],
    )
    # Ranges beyond the horizon (a calibrator with a longer one) are clipped to 1.
    far = build_observation(
        ego,
        detections_in_ego(dets, CALIB, RIG),
        np.zeros((0, 2)),
        DriveConfig(),
        clear_range_m=np.full(CLEAR_LANES, 500.0),
    )
    np.testing.assert_array_equal(far["clear_range"], 1.0)


def test_sensor_condition_is_scaled_per_feature_and_zero_when_unmeasured() -> None:
    config = DriveConfig()
    assert len(CONDITION_FEATURES) == CONDITION_FEATURE_COUNT == 11
    raw = np.array(
        [np.log1p(config.lidar.rays), 0.0, 0.0, 0.0, 0.5, 0.25, 0.05, 1.0, 0.5, np.log1p(100), 0.0]
    )
    out = condition_observation(raw, config)
    np.testing.assert_allclose(out, [1, 0, 0, 0, 0.5, 0.5, 0.2, 1, 0.5, 1, 0], rtol=1e-6)
    # Beyond the scales: clipped into [0, 1].
    np.testing.assert_array_equal(condition_observation(np.full(11, 1e3), config), 1.0)
    np.testing.assert_array_equal(condition_observation(None, config), 0.0)
    np.testing.assert_array_equal(condition_observation(np.zeros(0), config), 0.0)
    with pytest.raises(ValueError, match="11 features"):
        condition_observation(np.zeros(7), config)
    dets = with_clear_range(np.full(5, 40.0), condition=raw)
    obs = build_observation(
        EGO,
        detections_in_ego(dets, CALIB, RIG),
        np.zeros((0, 2)),
        config,
        condition=dets.condition,
    )
    np.testing.assert_array_equal(obs["sensor_condition"], out)


def test_blind_zeroes_the_clear_range_and_the_condition() -> None:
    dets = with_clear_range(np.full(5, 40.0), condition=np.full(11, 0.5))
    ranges = lane_clear_range_m(dets, EGO, CALIB, RIG)
    args = (EGO, detections_in_ego(dets, CALIB, RIG), np.zeros((0, 2)))
    seen = build_observation(*args, DriveConfig(), clear_range_m=ranges, condition=dets.condition)
    blind = build_observation(
        *args, DriveConfig(perception="blind"), clear_range_m=ranges, condition=dets.condition
    )
    assert seen["clear_range"][1:4].all() and seen["sensor_condition"].all()  # lanes 0-2 of 3
    assert not blind["clear_range"].any() and not blind["sensor_condition"].any()
    stripped = without_uncertainty(seen)
    for key in blind:
        np.testing.assert_array_equal(stripped[key], blind[key])
    # An observation of the older layout (no such keys) is stripped as before.
    old = {k: v for k, v in seen.items() if k not in ("clear_range", "sensor_condition")}
    assert set(without_uncertainty(old)) == set(old)


def test_the_space_declares_the_new_keys() -> None:
    space = observation_space(DriveConfig())
    assert space["clear_range"].shape == (CLEAR_LANES,) == (5,)
    assert space["sensor_condition"].shape == (11,)
    for key in ("clear_range", "sensor_condition"):
        box = space[key]
        assert isinstance(box, spaces.Box)
        assert float(box.low.min()) == 0.0 and float(box.high.max()) == 1.0
