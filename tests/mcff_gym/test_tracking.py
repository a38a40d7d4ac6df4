"""Frame-to-frame association: relative velocities against constant-velocity motion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcff_gym.tracking import Tracker, TrackerConfig, greedy_match, rotate_2d


def ego_frame(points_world: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    return rotate_2d(points_world - ego_xy, -ego_yaw)


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-0.3, 0.3),  # ego yaw rate, rad/s
    st.floats(15.0, 30.0),  # ego speed
    st.lists(st.floats(-6.0, 6.0), min_size=2, max_size=2),  # relative velocity of car 1
)
def test_velocity_is_relative_velocity_in_current_ego_axes(yaw_rate, ego_speed, rel) -> None:
    dt = 1.0
    cars0 = np.array([[20.0, 0.0], [40.0, 4.0], [60.0, -4.0]])
    v_world = np.array([[ego_speed + rel[0], rel[1]], [ego_speed, 0.0], [ego_speed - 5.0, 0.0]])
    ego0, yaw0 = np.zeros(2), 0.0
    ego1 = ego0 + dt * ego_speed * np.array([1.0, 0.0])
    yaw1 = yaw0 + yaw_rate * dt
    tracker = Tracker()
    assert np.all(tracker.update(ego_frame(cars0, ego0, yaw0), yaw0, dt) == 0.0)  # new tracks
    v = tracker.update(ego_frame(cars0 + dt * v_world, ego1, yaw1), yaw1, dt)
    ego_v = np.array([ego_speed, 0.0])
    expected = rotate_2d((v_world - ego_v) * 1.0, -yaw1)
    np.testing.assert_allclose(v, expected, atol=1e-9)


def test_unmatched_detections_start_at_zero_and_order_does_not_matter() -> None:
    tracker = Tracker(TrackerConfig(gate_m=3.0, newborn_speed_mps=5.0))
    tracker.update(np.array([[10.0, 0.0], [30.0, 4.0]]), 0.0, 1.0)
    # Car 0 moved 2 m (within the 3 + 5 m newborn gate); the far one is new.
    v = tracker.update(np.array([[80.0, 0.0], [12.0, 0.0], [29.0, 4.0]]), 0.0, 1.0)
    np.testing.assert_allclose(v, [[0.0, 0.0], [2.0, 0.0], [-1.0, 0.0]])
    # Predicted with the velocity estimate now: car 0 expected at 14, seen at 14.5.
    v = tracker.update(np.array([[28.0, 4.0], [14.5, 0.0]]), 0.0, 1.0)
    np.testing.assert_allclose(v, [[-1.0, 0.0], [2.5, 0.0]])


def test_gate_rejects_far_jumps() -> None:
    tracker = Tracker(TrackerConfig(gate_m=3.0, newborn_speed_mps=0.0))
    tracker.update(np.array([[10.0, 0.0]]), 0.0, 1.0)
    assert np.all(tracker.update(np.array([[14.0, 0.0]]), 0.0, 1.0) == 0.0)


def test_greedy_match_takes_nearest_pairs_first() -> None:
    distance = np.array([[1.0, 0.5], [0.6, 5.0]])
    np.testing.assert_array_equal(greedy_match(distance, np.array([2.0, 2.0])), [1, 0])
    np.testing.assert_array_equal(greedy_match(distance, np.array([0.4, 2.0])), [1, -1])
    assert greedy_match(np.zeros((0, 3)), np.zeros(0)).tolist() == [-1, -1, -1]


def test_reset_and_validation() -> None:
    tracker = Tracker()
    tracker.update(np.array([[10.0, 0.0]]), 0.0, 1.0)
    tracker.reset()
    assert np.all(tracker.update(np.array([[11.0, 0.0]]), 0.0, 1.0) == 0.0)
    with pytest.raises(ValueError, match="dt_s"):
        tracker.update(np.array([[11.5, 0.0]]), 0.0, 0.0)
    with pytest.raises(ValueError, match="gate_m"):
        TrackerConfig(gate_m=-1.0)
    with pytest.raises(ValueError, match="finite"):
        tracker.update(np.array([[math.nan, 0.0]]), 0.0, 1.0)
