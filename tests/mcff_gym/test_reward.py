"""Reward, cost and time-to-collision against closed forms."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mcff_gym.reward import RewardConfig, cost, reward, time_to_collision

CONFIG = RewardConfig()


def test_constant_slower_scores_below_fast_driving_per_step() -> None:
    steps = 40
    # Always SLOWER ends at the lowest target speed (10 m/s by default, 20 m/s with
    # highway-env's speeds); either way, even on the rightmost lane (the lane bonus), it
    # earns less per step than 30 m/s on the leftmost lane.
    for floor in (10.0, 20.0):
        low = reward(
            np.full(steps, floor), np.zeros(steps, bool), np.full(steps, 2), 3, True, CONFIG
        )
        assert low.sum() == pytest.approx(steps * 0.1)
    slow = reward(np.full(steps, 20.0), np.zeros(steps, bool), np.full(steps, 2), 3, True, CONFIG)
    fast = reward(np.full(steps, 30.0), np.zeros(steps, bool), np.zeros(steps), 3, True, CONFIG)
    assert np.all(slow < fast)
    assert slow.sum() == pytest.approx(steps * 0.1)
    assert fast.sum() == pytest.approx(steps * 1.0)
    # IDLE at the middle target speed sits in between.
    idle = reward(np.full(steps, 25.0), np.zeros(steps, bool), np.ones(steps), 3, True, CONFIG)
    assert np.all((slow < idle) & (idle < fast))


def test_known_values_and_collision() -> None:
    assert float(reward(25.0, False, 1, 3, True, CONFIG)) == pytest.approx(0.5 + 0.05)
    assert float(reward(25.0, True, 1, 3, True, CONFIG)) == pytest.approx(0.55 - 5.0)
    assert float(reward(35.0, False, 0, 1, True, CONFIG)) == pytest.approx(1.0)  # clipped
    assert float(reward(10.0, False, 0, 3, True, CONFIG)) == 0.0  # clipped, no survival bonus
    assert float(reward(30.0, False, 2, 3, False, CONFIG)) == 0.0  # off road: nothing


@given(st.floats(0.0, 40.0), st.floats(0.0, 40.0))
def test_reward_is_monotone_in_speed(v1: float, v2: float) -> None:
    lo, hi = sorted((v1, v2))
    assert float(reward(lo, False, 0, 3, True, CONFIG)) <= float(
        reward(hi, False, 0, 3, True, CONFIG)
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [("speed_weight", -1.0), ("collision_weight", 1.0), ("speed_range_mps", (30.0, 20.0))],
)
def test_reward_config_rejects_bad_values(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=field):
        RewardConfig(**{field: value})


def test_cost_convention() -> None:
    np.testing.assert_array_equal(
        cost(np.array([False, True, False, False]), np.array([5.0, 5.0, 1.0, math.inf]), 2.0),
        [0.0, 1.0, 1.0, 0.0],
    )


def _ttc(positions, headings, speeds, lengths=None, widths=None) -> float:
    n = len(positions)
    return time_to_collision(
        np.array(positions, dtype=float),
        np.array(headings, dtype=float),
        np.array(speeds, dtype=float),
        np.full(n, 4.0) if lengths is None else np.array(lengths),
        np.full(n, 1.8) if widths is None else np.array(widths),
    )


def test_ttc_closed_form() -> None:
    # Gap 50 - 4 = 46 m, closing at 30 - 20 = 10 m/s: 4.6 s.
    assert _ttc([[0, 0], [50, 0]], [0, 0], [30, 20]) == pytest.approx(4.6)
    # The smallest TTC in the corridor wins (76 / 20 before 26 / 5); one behind is ignored.
    assert _ttc([[0, 0], [80, 0.5], [30, -0.5], [-10, 0]], [0] * 4, [30, 10, 25, 40]) == (
        pytest.approx(76 / 20)
    )
    assert _ttc([[0, 0], [50, 4.0]], [0, 0], [30, 20]) == math.inf  # next lane
    assert _ttc([[0, 0], [50, 0]], [0, 0], [20, 30]) == math.inf  # pulling away
    assert _ttc([[0, 0], [3, 0]], [0, 0], [20, 30]) == 0.0  # overlapping
    assert _ttc([[0, 0]], [0], [30]) == math.inf


@given(st.floats(-math.pi, math.pi), st.floats(-100, 100), st.floats(-100, 100))
def test_ttc_is_invariant_to_rigid_motion_of_the_world(angle: float, tx: float, ty: float) -> None:
    positions = np.array([[0.0, 0.0], [40.0, 0.3], [25.0, 4.0]])
    headings = np.array([0.0, 0.02, 0.0])
    speeds = np.array([30.0, 22.0, 10.0])
    c, s = math.cos(angle), math.sin(angle)
    moved = positions @ np.array([[c, s], [-s, c]]) + [tx, ty]
    expected = _ttc(positions, headings, speeds)
    assert _ttc(moved, headings + angle, speeds) == pytest.approx(expected, rel=1e-9)
