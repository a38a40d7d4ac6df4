"""Reward, safety cost and time-to-collision of MCFFDrive-v0, from the simulator's ground truth.

Reward per step (highway-env's terms without its survival-like normalisation)::

    r = on_road * (w_speed * clip((v - v_low) / (v_high - v_low), 0, 1)
                   + w_lane * lane_index / max(1, lanes - 1))
        + w_collision * crashed

There is no constant per-step bonus: on highway-fast-v0's default reward,
merely surviving earns most of the reward, so always braking scores near a
trained agent. Here a step at ``v <= v_low`` earns at most ``w_lane`` (on the
rightmost lane), a step at ``v >= v_high`` earns ``w_speed`` plus the lane
term, so caution has to pay through avoided collisions, not by itself.

Cost per step (Safety-Gymnasium convention, 0 or 1): 1 if the ego crashed or
its time-to-collision with the vehicle ahead is below the threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from detector.errors import ConfigError


@dataclass(frozen=True)
class RewardConfig:
    """Weights and ranges of ``reward``."""

    speed_weight: float = 1.0
    """``w_speed`` of the normalised speed term, >= 0."""
    speed_range_mps: tuple[float, float] = (20.0, 30.0)
    """``(v_low, v_high)`` mapped to speed terms 0 and 1 (m/s), ``v_low < v_high``;
    highway-env's discrete meta-actions hold 20, 25 or 30 m/s."""
    right_lane_weight: float = 0.1
    """``w_lane``: reward for the rightmost lane, scaled by lane / (lanes - 1), >= 0."""
    collision_weight: float = -5.0
    """``w_collision`` added on the step the ego crashes, <= 0 (the episode then ends)."""

    def __post_init__(self) -> None:
        for name in ("speed_weight", "right_lane_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"RewardConfig.{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.collision_weight) and self.collision_weight <= 0):
            raise ConfigError(
                f"RewardConfig.collision_weight must be finite and <= 0, "
                f"got {self.collision_weight!r}"
            )
        low, high = (float(v) for v in self.speed_range_mps)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ConfigError(
                "RewardConfig.speed_range_mps must be (v_low, v_high) finite with v_low < v_high, "
                f"got {self.speed_range_mps!r}"
            )
        object.__setattr__(self, "speed_range_mps", (low, high))


def reward(
    speed_mps: np.ndarray | float,
    crashed: np.ndarray | bool,
    lane_index: np.ndarray | int,
    lanes_count: int,
    on_road: np.ndarray | bool,
    config: RewardConfig,
) -> np.ndarray:
    """Per-step reward (module docstring); broadcasts over steps, returns float64 array.

    ``speed_mps`` the ego's speed; ``lane_index`` highway-env's lane (0 = leftmost);
    ``crashed`` / ``on_road`` the ego's flags.
    """
    if lanes_count < 1:
        raise ValueError(f"lanes_count must be >= 1, got {lanes_count}")
    low, high = config.speed_range_mps
    speed = np.asarray(speed_mps, dtype=np.float64)
    speed_term = np.clip((speed - low) / (high - low), 0.0, 1.0)
    lane_term = np.asarray(lane_index, dtype=np.float64) / max(1, lanes_count - 1)
    driving = config.speed_weight * speed_term + config.right_lane_weight * lane_term
    road = np.asarray(on_road, dtype=np.float64)
    return road * driving + config.collision_weight * np.asarray(crashed, dtype=np.float64)


def cost(crashed: np.ndarray | bool, ttc_s: np.ndarray | float, threshold_s: float) -> np.ndarray:
    """Safety cost per step: 1.0 if crashed or ``ttc_s < threshold_s``, else 0.0 (float64)."""
    unsafe = np.asarray(crashed, dtype=bool) | (np.asarray(ttc_s, dtype=np.float64) < threshold_s)
    return unsafe.astype(np.float64)


def time_to_collision(
    position_m: np.ndarray,
    heading_rad: np.ndarray,
    speed_mps: np.ndarray,
    length_m: np.ndarray,
    width_m: np.ndarray,
) -> float:
    """Seconds until the ego (row 0) reaches the nearest vehicle ahead in its corridor.

    World-frame arrays (``TrafficState``'s): ``position_m`` (N, 2), the rest (N,).
    A vehicle is in the corridor when its centre, in the ego frame (x forward,
    y left), has ``dx > 0`` and ``|dy| < (w_ego + w_other) / 2``. Bumper gap
    ``g = dx - (l_ego + l_other) / 2`` and closing speed ``c = v_ego - v_other
    cos(yaw_other - yaw_ego)``; TTC = ``max(g, 0) / c`` for ``c > 0``; the
    minimum over the corridor; ``inf`` when nothing closes in (0 if overlapping).
    """
    position = np.asarray(position_m, dtype=np.float64).reshape(-1, 2)
    heading = np.asarray(heading_rad, dtype=np.float64).reshape(-1)
    speed = np.asarray(speed_mps, dtype=np.float64).reshape(-1)
    length = np.asarray(length_m, dtype=np.float64).reshape(-1)
    width = np.asarray(width_m, dtype=np.float64).reshape(-1)
    if len(position) <= 1:
        return math.inf
    c, s = math.cos(heading[0]), math.sin(heading[0])
    rel = position[1:] - position[0]
    dx = c * rel[:, 0] + s * rel[:, 1]
    dy = -s * rel[:, 0] + c * rel[:, 1]
    ahead = (dx > 0) & (np.abs(dy) < 0.5 * (width[0] + width[1:]))
    gap = dx - 0.5 * (length[0] + length[1:])
    closing = speed[0] - speed[1:] * np.cos(heading[1:] - heading[0])
    overlapping = ahead & (gap <= 0)
    if overlapping.any():
        return 0.0
    closing_in = ahead & (closing > 0)
    if not closing_in.any():
        return math.inf
    return float(np.min(gap[closing_in] / closing[closing_in]))
