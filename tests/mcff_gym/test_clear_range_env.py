"""The env's clear-range and sensor-condition observation per perception mode, and its rendering."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from mcff_gym.observation import (
    CLEAR_LANE_OFFSETS,
    CLEAR_RANGE_HORIZON_M,
    EGO_LANE,
    lane_clear_range_m,
)
from mcff_gym.rendering import CLEAR_RGB
from mcff_gym.sensing.camera import CameraConfig
from mcff_gym.sensing.lidar import LidarConfig

SMALL: dict[str, Any] = {
    "vehicles_count": 3,
    "lanes_count": 3,
    "initial_lane_id": 0,
    "camera": CameraConfig(width_px=208, height_px=64),
    "lidar": LidarConfig(beams=16, azimuth_steps=100),
}
EDGES = np.array([-10.0, -6.0, -2.0, 2.0, 6.0, 10.0])
RANGES = np.array([11.0, 22.0, 33.0, 44.0, 55.0])
CONDITION = np.linspace(0.05, 0.5, 11)


def _inner(env: Any) -> Any:
    """The MCFFDriveEnv under gym.make's wrappers (its attributes, untyped)."""
    return env.unwrapped


def _lanes_on_road(obs: dict[str, np.ndarray], lanes: int) -> np.ndarray:
    lane = round(float(obs["ego"][EGO_LANE]) * (lanes - 1))
    index = lane - np.asarray(CLEAR_LANE_OFFSETS)
    return (index >= 0) & (index < lanes)


def test_the_oracle_is_clear_to_the_horizon_on_the_road_and_renders_the_bands() -> None:
    env = gym.make("MCFFDriveOracle-v0", render_mode="rgb_array", **SMALL)
    try:
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
        on_road = _lanes_on_road(obs, 3)
        # The leftmost of three lanes: the ego lane and two to its right.
        np.testing.assert_array_equal(on_road, [False, False, True, True, True])
        np.testing.assert_array_equal(obs["clear_range"], np.where(on_road, 1.0, 0.0))
        np.testing.assert_array_equal(obs["sensor_condition"], 0.0)
        frame: Any = env.render()
        # The same step drawn with nothing certified: only the bands' pixels differ.
        _inner(env)._last_clear_range_m = np.zeros(len(CLEAR_LANE_OFFSETS))
        bare: Any = env.render()
        assert frame is not None and bare is not None and frame.shape == bare.shape
        changed = np.any(frame != bare, axis=2)
        band = np.all(frame == CLEAR_RGB, axis=2)
        assert band.sum() > 100 and not np.all(bare == CLEAR_RGB, axis=2).any()
        assert np.all(changed[band])
        # In the bird's-eye panel, right of the (twice enlarged) camera image.
        assert np.nonzero(band)[1].min() >= 2 * SMALL["camera"].width_px
    finally:
        env.close()


@pytest.mark.parametrize("perception", ["mcff", "blind"])
def test_the_detectors_clear_range_reaches_the_observation(
    perception: str, untrained_checkpoint: Path
) -> None:
    env = gym.make(
        "MCFFDrive-v0",
        perception=perception,
        detector_checkpoint=str(untrained_checkpoint),
        **SMALL,
    )
    try:
        perceive = _inner(env).perception
        obs, _ = env.reset(seed=3)
        # The checkpoint has no clear-range calibration: unknown, so nothing certified; the
        # detector still measures the sensors' condition on every frame (blind hides it).
        assert len(_inner(env).last_perception.detections.clear_range_m) == 0
        assert not obs["clear_range"].any()
        assert obs["sensor_condition"].any() == (perception == "mcff")

        detect = perceive.detect

        def with_clear_range(frame: Any) -> Any:
            detections, timings = detect(frame)
            return (
                replace(
                    detections, clear_range_m=RANGES, corridor_edges_m=EDGES, condition=CONDITION
                ),
                timings,
            )

        perceive.detect = with_clear_range
        obs, *_ = env.step(1)
        assert env.observation_space.contains(obs)
        if perception == "blind":
            assert not obs["clear_range"].any() and not obs["sensor_condition"].any()
            return
        unwrapped = _inner(env)
        expected = lane_clear_range_m(
            unwrapped.last_perception.detections,
            unwrapped._last_ego,
            unwrapped.sensors.calib,
            unwrapped.config.rig,
        )
        np.testing.assert_allclose(obs["clear_range"], expected / CLEAR_RANGE_HORIZON_M, rtol=1e-6)
        # Leftmost lane (no lanes to its left); the ego and the right lanes get their corridors'.
        on_road = _lanes_on_road(obs, 3)
        assert not obs["clear_range"][~on_road].any()
        assert set(np.round(expected[on_road])) <= set(RANGES)
        assert obs["sensor_condition"].any()
    finally:
        env.close()
